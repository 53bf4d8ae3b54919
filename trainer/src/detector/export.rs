//! Export of the detector to one ONNX graph: input `images` `[1, 3, H, W]`, output `output0`
//! `[1, 4 + C, N]` (the names ultralytics gives its exports).

use burn::module::Module;
use burn::tensor::{Device, Tensor};
use burn_onnx::export::OnnxExporter;

use super::net::{DetectorArch, DetectorNet};
use crate::export::{ExportError, rename_io};

/// Name of the graph input.
pub const INPUT_NAME: &str = "images";
/// Name of the graph output.
pub const OUTPUT_NAME: &str = "output0";

/// The ONNX bytes of `net` (exported from its validation copy: batch norm uses the running
/// statistics) at batch 1.
pub fn export_onnx(net: &DetectorNet, arch: &DetectorArch) -> Result<Vec<u8>, ExportError> {
    let device = Device::default();
    let net = net.valid();
    let [h, w] = arch.input;
    let sample = Tensor::<4>::zeros([1, 3, h, w], &device);
    let onnx = OnnxExporter::new()
        .export(&net, sample, |m: &DetectorNet, x| m.predict(x))
        .map_err(|source| ExportError::Onnx {
            graph: "detector",
            source,
        })?;
    rename_io(onnx.as_bytes(), "detector", &[INPUT_NAME], &[OUTPUT_NAME])
}
