//! The object detector: a YOLO-format ONNX model, letterbox preprocessing and its inverse,
//! decoding and class-aware non-maximum suppression.
//!
//! Two output layouts are read, the ones users get from their own YOLO exports:
//! - YOLOv5, `[1, N, 5 + C]`: per candidate `cx, cy, w, h, objectness, C class scores`; the
//!   confidence of class `c` is `objectness * score_c`.
//! - YOLOv8, `[1, 4 + C, N]`: per channel `cx, cy, w, h, C class scores` over the `N` candidates;
//!   no objectness, the confidence is the class score.
//!
//! The layout is read from the output shape (see [`OutputShape::infer`]) unless the configuration
//! names it. Boxes are in the network's input pixels; [`Letterbox`] maps them back to the
//! original image. Post-processing follows ultralytics (`non_max_suppression`, single label per
//! box): a candidate keeps its best class when that confidence is strictly above the confidence
//! threshold; a box is suppressed by a higher-scoring box of the same class whose IoU with it is
//! strictly above the IoU threshold.
//!
//! Everything but [`Detector`] is a pure function on slices, so it is tested on hand-built
//! tensors without ONNX Runtime.

use std::path::Path;

use ort::environment::Environment;
use ort::session::Session;
use ort::value::{TensorElementType, TensorRef, ValueType};
use serde::{Deserialize, Serialize};

use crate::runtime::{RuntimeError, SessionOptions, open_session};

/// Ultralytics' default confidence threshold.
pub const DEFAULT_CONFIDENCE_THRESHOLD: f32 = 0.25;
/// Ultralytics' default IoU threshold for non-maximum suppression.
pub const DEFAULT_IOU_THRESHOLD: f32 = 0.45;
/// Ultralytics' default cap on detections per image.
pub const DEFAULT_MAX_DETECTIONS: usize = 300;
/// Gray level of the letterbox padding, as ultralytics pads.
pub const LETTERBOX_PAD: u8 = 114;

/// Why detection failed or a detector was refused.
#[derive(Debug, thiserror::Error)]
pub enum DetectError {
    #[error(
        "detector output has shape {shape:?}, which is neither [1, N, 5 + classes] (YOLOv5) nor [1, 4 + classes, N] (YOLOv8): {reason}"
    )]
    OutputShape { shape: Vec<i64>, reason: String },
    #[error(
        "detector output shape {shape:?} fits both the YOLOv5 and the YOLOv8 layout; set `layout` in the detector configuration"
    )]
    AmbiguousLayout { shape: Vec<i64> },
    #[error("detector output {name:?} has element type {found}; expected f32")]
    OutputType { name: String, found: String },
    #[error("detector output has {got} values, its shape {shape:?} needs {expected}")]
    OutputLength {
        got: usize,
        expected: usize,
        shape: Vec<i64>,
    },
    #[error("detector model does not fit the detector contract: {reason}: {}", .path.display())]
    Contract {
        path: std::path::PathBuf,
        reason: String,
    },
    #[error("image buffer has {got} bytes, expected {expected} for {width}x{height} RGB")]
    ImageSize {
        got: usize,
        expected: usize,
        width: u32,
        height: u32,
    },
    #[error(
        "letterbox sizes must be positive, got image {src_width}x{src_height} into {dst_width}x{dst_height}"
    )]
    EmptyLetterbox {
        src_width: u32,
        src_height: u32,
        dst_width: u32,
        dst_height: u32,
    },
    #[error("detector configuration: {field} must be {requirement}, got {value}")]
    Config {
        field: &'static str,
        requirement: &'static str,
        value: String,
    },
    #[error(transparent)]
    Runtime(#[from] RuntimeError),
    #[error("onnx runtime failed to run the detector: {0}")]
    Run(String),
}

/// The two YOLO output layouts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum OutputLayout {
    /// `[1, N, 5 + C]`, with objectness.
    Yolov5,
    /// `[1, 4 + C, N]`, without objectness.
    Yolov8,
}

/// A detector output's layout and sizes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct OutputShape {
    pub layout: OutputLayout,
    /// `N`, the number of candidate boxes.
    pub candidates: usize,
    /// `C`, the number of classes.
    pub classes: usize,
}

impl OutputShape {
    /// Reads the layout from an output shape.
    ///
    /// `layout` forces one layout (the shape must still fit it); `classes`, when known, keeps
    /// only the layout whose channel count matches. Otherwise the smaller of the two non-batch
    /// dimensions is taken as the channel axis, since real detectors have far more candidates
    /// (8400 or 25200 at 640x640) than channels; a square shape is refused as ambiguous.
    pub fn infer(
        shape: &[i64],
        layout: Option<OutputLayout>,
        classes: Option<usize>,
    ) -> Result<Self, DetectError> {
        let bad = |reason: String| DetectError::OutputShape {
            shape: shape.to_vec(),
            reason,
        };
        let &[batch, a, b] = shape else {
            return Err(bad(format!("it has rank {}, not 3", shape.len())));
        };
        if batch != 1 {
            return Err(bad(format!("the batch dimension is {batch}, not 1")));
        }
        if a <= 0 || b <= 0 {
            return Err(bad("a dimension is not fixed and positive".into()));
        }
        let (a, b) = (a as usize, b as usize);
        let v5 = OutputShape {
            layout: OutputLayout::Yolov5,
            candidates: a,
            classes: b.saturating_sub(5),
        };
        let v8 = OutputShape {
            layout: OutputLayout::Yolov8,
            candidates: b,
            classes: a.saturating_sub(4),
        };
        let fits = |s: &OutputShape| s.classes >= 1 && classes.is_none_or(|c| c == s.classes);
        let class_note = match classes {
            Some(c) => format!(" with {c} classes"),
            None => String::new(),
        };
        match layout {
            Some(OutputLayout::Yolov5) if fits(&v5) => Ok(v5),
            Some(OutputLayout::Yolov8) if fits(&v8) => Ok(v8),
            Some(l) => Err(bad(format!(
                "it does not fit the configured {l:?} layout{class_note}"
            ))),
            None => match (fits(&v5), fits(&v8)) {
                (true, false) => Ok(v5),
                (false, true) => Ok(v8),
                (false, false) => Err(bad(format!("it fits no layout{class_note}"))),
                (true, true) if classes.is_some() || a == b => Err(DetectError::AmbiguousLayout {
                    shape: shape.to_vec(),
                }),
                (true, true) if a < b => Ok(v8),
                (true, true) => Ok(v5),
            },
        }
    }

    /// Values in the output tensor.
    pub fn len(&self) -> usize {
        let per = match self.layout {
            OutputLayout::Yolov5 => 5 + self.classes,
            OutputLayout::Yolov8 => 4 + self.classes,
        };
        per * self.candidates
    }

    pub fn is_empty(&self) -> bool {
        self.candidates == 0
    }

    fn dims(&self) -> Vec<i64> {
        match self.layout {
            OutputLayout::Yolov5 => vec![1, self.candidates as i64, 5 + self.classes as i64],
            OutputLayout::Yolov8 => vec![1, 4 + self.classes as i64, self.candidates as i64],
        }
    }
}

/// One detected object.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Detection {
    /// Class index of the detector.
    pub class: usize,
    /// Confidence in `[0, 1]` (objectness x class score for YOLOv5).
    pub score: f32,
    /// `[x0, y0, x1, y1]`, in original image pixels once post-processed (network pixels out of
    /// [`decode`]).
    pub bbox: [f32; 4],
}

impl Detection {
    /// Centre of the box, `[x, y]`.
    pub fn centre(&self) -> [f32; 2] {
        centre(&self.bbox)
    }
}

/// Centre of an `[x0, y0, x1, y1]` box.
pub fn centre(b: &[f32; 4]) -> [f32; 2] {
    [(b[0] + b[2]) * 0.5, (b[1] + b[3]) * 0.5]
}

/// Area of a box; zero for an inverted one.
pub fn area(b: &[f32; 4]) -> f32 {
    (b[2] - b[0]).max(0.0) * (b[3] - b[1]).max(0.0)
}

/// Intersection over union of two `[x0, y0, x1, y1]` boxes.
///
/// The intersection's width and height are clamped at zero, so disjoint boxes have IoU 0 (the
/// ort YOLOv8 example multiplies two negative extents into a positive "intersection"). Two
/// empty boxes have IoU 0.
pub fn iou(a: &[f32; 4], b: &[f32; 4]) -> f32 {
    let w = (a[2].min(b[2]) - a[0].max(b[0])).max(0.0);
    let h = (a[3].min(b[3]) - a[1].max(b[1])).max(0.0);
    let inter = w * h;
    let union = area(a) + area(b) - inter;
    if union > 0.0 { inter / union } else { 0.0 }
}

/// Thresholds and layout choices of the detector; every field has the ultralytics default.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DetectConfig {
    /// Candidates whose confidence is not strictly above this are dropped.
    pub confidence_threshold: f32,
    /// A box is suppressed by a better box of its class with IoU strictly above this.
    pub iou_threshold: f32,
    /// Keep at most this many detections per image (best first); `None` keeps all.
    pub max_detections: Option<usize>,
    /// Force an output layout; `None` reads it from the output shape.
    pub layout: Option<OutputLayout>,
    /// The detector's class count, when known: checked against the model and used to tell the
    /// layouts apart.
    pub classes: Option<usize>,
    /// Network input `[width, height]` for a model whose input size is not fixed.
    pub input_size: Option<[u32; 2]>,
}

impl Default for DetectConfig {
    fn default() -> Self {
        Self {
            confidence_threshold: DEFAULT_CONFIDENCE_THRESHOLD,
            iou_threshold: DEFAULT_IOU_THRESHOLD,
            max_detections: Some(DEFAULT_MAX_DETECTIONS),
            layout: None,
            classes: None,
            input_size: None,
        }
    }
}

impl DetectConfig {
    /// Refuses thresholds outside `[0, 1]` and zero sizes.
    pub fn validate(&self) -> Result<(), DetectError> {
        let unit = |field: &'static str, v: f32| {
            if (0.0..=1.0).contains(&v) {
                Ok(())
            } else {
                Err(DetectError::Config {
                    field,
                    requirement: "within 0..=1",
                    value: v.to_string(),
                })
            }
        };
        unit("confidence_threshold", self.confidence_threshold)?;
        unit("iou_threshold", self.iou_threshold)?;
        if self.classes == Some(0) {
            return Err(DetectError::Config {
                field: "classes",
                requirement: "at least 1",
                value: "0".into(),
            });
        }
        if let Some([w, h]) = self.input_size
            && (w == 0 || h == 0)
        {
            return Err(DetectError::Config {
                field: "input_size",
                requirement: "positive",
                value: format!("{w}x{h}"),
            });
        }
        Ok(())
    }
}

/// Decodes a raw output tensor into candidates in network pixels: per candidate its best class,
/// kept when that confidence is strictly above `confidence_threshold`.
///
/// Candidates with a non-finite value, or a box without positive width and height, are skipped.
pub fn decode(
    output: &[f32],
    shape: OutputShape,
    confidence_threshold: f32,
) -> Result<Vec<Detection>, DetectError> {
    if output.len() != shape.len() {
        return Err(DetectError::OutputLength {
            got: output.len(),
            expected: shape.len(),
            shape: shape.dims(),
        });
    }
    let n = shape.candidates;
    let c = shape.classes;
    let (first_class, stride_value, stride_candidate) = match shape.layout {
        OutputLayout::Yolov5 => (5, 1, 5 + c),
        OutputLayout::Yolov8 => (4, n, 1),
    };
    let at = |i: usize, k: usize| output[i * stride_candidate + k * stride_value];
    let mut out = Vec::new();
    for i in 0..n {
        let objectness = match shape.layout {
            OutputLayout::Yolov5 => {
                let o = at(i, 4);
                // Ultralytics prefilters on objectness alone; a score is at most objectness.
                if o.is_nan() || o <= confidence_threshold {
                    continue;
                }
                o
            }
            OutputLayout::Yolov8 => 1.0,
        };
        let mut best: Option<(usize, f32)> = None;
        for k in 0..c {
            let s = at(i, first_class + k) * objectness;
            if !s.is_nan() && best.is_none_or(|(_, b)| s > b) {
                best = Some((k, s));
            }
        }
        let Some((class, score)) = best else { continue };
        if !score.is_finite() || score <= confidence_threshold {
            continue;
        }
        let [cx, cy, w, h] = [at(i, 0), at(i, 1), at(i, 2), at(i, 3)];
        if ![cx, cy, w, h].iter().all(|v| v.is_finite()) || w <= 0.0 || h <= 0.0 {
            continue;
        }
        out.push(Detection {
            class,
            score,
            bbox: [cx - w * 0.5, cy - h * 0.5, cx + w * 0.5, cy + h * 0.5],
        });
    }
    Ok(out)
}

/// Class-aware non-maximum suppression: best score first, a box is dropped when a kept box of
/// the same class overlaps it with IoU strictly above `iou_threshold`; at most `max_detections`
/// are kept. Ties in score keep the input order.
///
/// Boxes of different classes never suppress each other. Ultralytics gets this by offsetting
/// each class's boxes by `class * 7680` pixels and running class-agnostic NMS; comparing classes
/// directly is the same result without the offsets' loss of float precision.
pub fn nms(
    mut detections: Vec<Detection>,
    iou_threshold: f32,
    max_detections: Option<usize>,
) -> Vec<Detection> {
    detections.sort_by(|a, b| b.score.total_cmp(&a.score));
    let cap = max_detections.unwrap_or(usize::MAX);
    let mut kept: Vec<Detection> = Vec::new();
    for d in detections {
        if kept.len() >= cap {
            break;
        }
        let suppressed = kept
            .iter()
            .any(|k| k.class == d.class && iou(&k.bbox, &d.bbox) > iou_threshold);
        if !suppressed {
            kept.push(d);
        }
    }
    kept
}

/// Decode, NMS in network pixels (as ultralytics does), then boxes mapped back to the original
/// image and clamped to it. A box that ends up with no area inside the image is dropped.
pub fn postprocess(
    output: &[f32],
    shape: OutputShape,
    letterbox: &Letterbox,
    config: &DetectConfig,
) -> Result<Vec<Detection>, DetectError> {
    let candidates = decode(output, shape, config.confidence_threshold)?;
    Ok(nms(candidates, config.iou_threshold, config.max_detections)
        .into_iter()
        .map(|d| Detection {
            bbox: letterbox.to_image(d.bbox),
            ..d
        })
        .filter(|d| area(&d.bbox) > 0.0)
        .collect())
}

/// The letterbox transform between an image and the network input: resize keeping the aspect
/// ratio, centre, pad with [`LETTERBOX_PAD`] gray (ultralytics `LetterBox(auto=False)`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Letterbox {
    pub src_width: u32,
    pub src_height: u32,
    pub dst_width: u32,
    pub dst_height: u32,
    /// Size of the resized image inside the network input.
    pub resized_width: u32,
    pub resized_height: u32,
    /// Padding on the left and on the top, in network pixels.
    pub pad_left: u32,
    pub pad_top: u32,
}

impl Letterbox {
    /// The transform of a `src_width x src_height` image into a `dst_width x dst_height` input.
    ///
    /// Sizes and padding are rounded as ultralytics rounds them (`round(dw - 0.1)` on the left
    /// and top), so the padding matches an ultralytics export pixel for pixel.
    pub fn new(
        src_width: u32,
        src_height: u32,
        dst_width: u32,
        dst_height: u32,
    ) -> Result<Self, DetectError> {
        if src_width == 0 || src_height == 0 || dst_width == 0 || dst_height == 0 {
            return Err(DetectError::EmptyLetterbox {
                src_width,
                src_height,
                dst_width,
                dst_height,
            });
        }
        let (sw, sh) = (f64::from(src_width), f64::from(src_height));
        let (dw, dh) = (f64::from(dst_width), f64::from(dst_height));
        let r = (dw / sw).min(dh / sh);
        let resized_width = ((sw * r).round() as u32).clamp(1, dst_width);
        let resized_height = ((sh * r).round() as u32).clamp(1, dst_height);
        let pad = |dst: u32, resized: u32| {
            let half = f64::from(dst - resized) / 2.0;
            ((half - 0.1).round().max(0.0)) as u32
        };
        Ok(Self {
            src_width,
            src_height,
            dst_width,
            dst_height,
            resized_width,
            resized_height,
            pad_left: pad(dst_width, resized_width),
            pad_top: pad(dst_height, resized_height),
        })
    }

    /// Horizontal and vertical scale from image to network pixels. They differ slightly when the
    /// resized size was rounded; using each axis's own scale makes the inverse exact.
    pub fn scale(&self) -> [f32; 2] {
        [
            self.resized_width as f32 / self.src_width as f32,
            self.resized_height as f32 / self.src_height as f32,
        ]
    }

    /// Image pixels to network pixels.
    pub fn to_network(&self, b: [f32; 4]) -> [f32; 4] {
        let [sx, sy] = self.scale();
        let (px, py) = (self.pad_left as f32, self.pad_top as f32);
        [
            b[0] * sx + px,
            b[1] * sy + py,
            b[2] * sx + px,
            b[3] * sy + py,
        ]
    }

    /// Network pixels to image pixels, clamped to the image.
    pub fn to_image(&self, b: [f32; 4]) -> [f32; 4] {
        let [sx, sy] = self.scale();
        let (px, py) = (self.pad_left as f32, self.pad_top as f32);
        let (w, h) = (self.src_width as f32, self.src_height as f32);
        [
            ((b[0] - px) / sx).clamp(0.0, w),
            ((b[1] - py) / sy).clamp(0.0, h),
            ((b[2] - px) / sx).clamp(0.0, w),
            ((b[3] - py) / sy).clamp(0.0, h),
        ]
    }

    /// Values of the network input: `3 * dst_height * dst_width`.
    pub fn input_len(&self) -> usize {
        3 * self.dst_width as usize * self.dst_height as usize
    }

    /// Writes the network input for an RGB8 row-major image into `out` (NCHW without the batch
    /// axis, RGB order, values `/ 255`): bilinear resize with pixel centres aligned (OpenCV's
    /// `INTER_LINEAR`), padding `114 / 255`. Values stay in float rather than being rounded
    /// back to bytes between the resize and the scaling.
    pub fn apply(&self, rgb: &[u8], out: &mut [f32]) -> Result<(), DetectError> {
        let (sw, sh) = (self.src_width as usize, self.src_height as usize);
        let expected = sw * sh * 3;
        if rgb.len() != expected {
            return Err(DetectError::ImageSize {
                got: rgb.len(),
                expected,
                width: self.src_width,
                height: self.src_height,
            });
        }
        if out.len() != self.input_len() {
            return Err(DetectError::Config {
                field: "network input buffer",
                requirement: "3 x height x width values",
                value: out.len().to_string(),
            });
        }
        let (dw, dh) = (self.dst_width as usize, self.dst_height as usize);
        let plane = dw * dh;
        out.fill(f32::from(LETTERBOX_PAD) / 255.0);
        let [sx, sy] = self.scale();
        // Source coordinate and weight of each destination column/row, computed once.
        let taps = |n: usize, scale: f32, len: usize| -> Vec<(usize, usize, f32)> {
            (0..n)
                .map(|d| {
                    let s = ((d as f32 + 0.5) / scale - 0.5).clamp(0.0, (len - 1) as f32);
                    let i0 = s.floor() as usize;
                    let i1 = (i0 + 1).min(len - 1);
                    (i0, i1, s - i0 as f32)
                })
                .collect()
        };
        let cols = taps(self.resized_width as usize, sx, sw);
        let rows = taps(self.resized_height as usize, sy, sh);
        let (left, top) = (self.pad_left as usize, self.pad_top as usize);
        for (ry, &(y0, y1, fy)) in rows.iter().enumerate() {
            let y = top + ry;
            for (rx, &(x0, x1, fx)) in cols.iter().enumerate() {
                let x = left + rx;
                for c in 0..3 {
                    let p = |xx: usize, yy: usize| f32::from(rgb[(yy * sw + xx) * 3 + c]);
                    let top_row = p(x0, y0) * (1.0 - fx) + p(x1, y0) * fx;
                    let bottom_row = p(x0, y1) * (1.0 - fx) + p(x1, y1) * fx;
                    let v = top_row * (1.0 - fy) + bottom_row * fy;
                    out[c * plane + y * dw + x] = v / 255.0;
                }
            }
        }
        Ok(())
    }
}

/// A YOLO-format ONNX detector opened on ONNX Runtime.
///
/// Contract: one f32 input `[1 (or symbolic), 3, H, W]` (H and W fixed, or given by
/// [`DetectConfig::input_size`]), one f32 output in either layout. The first output is read.
#[derive(Debug)]
pub struct Detector {
    session: Session,
    output_name: String,
    input_width: u32,
    input_height: u32,
    config: DetectConfig,
    /// The output layout, when the model declares a fixed output shape; otherwise read from
    /// each run's output.
    shape: Option<OutputShape>,
    input: Vec<f32>,
}

impl Detector {
    /// Opens a detector model and checks it against the contract before any frame arrives.
    pub fn open(
        env: &Environment,
        model: &Path,
        options: SessionOptions,
        config: DetectConfig,
    ) -> Result<Self, DetectError> {
        config.validate()?;
        let session = open_session(env, model, options)?;
        Self::from_session(session, model, config)
    }

    /// [`Detector::open`] on a session opened elsewhere; `model` names it in errors.
    pub fn from_session(
        session: Session,
        model: &Path,
        config: DetectConfig,
    ) -> Result<Self, DetectError> {
        config.validate()?;
        let contract = |reason: String| DetectError::Contract {
            path: model.to_path_buf(),
            reason,
        };
        let [input] = session.inputs() else {
            return Err(contract(format!(
                "it has {} inputs, a detector has one image input",
                session.inputs().len()
            )));
        };
        let Some(output) = session.outputs().first() else {
            return Err(contract("it has no output".into()));
        };
        let (ty, dims) = tensor_type(input.dtype())
            .ok_or_else(|| contract(format!("input {:?} is not a tensor", input.name())))?;
        if ty != TensorElementType::Float32 {
            return Err(contract(format!(
                "input {:?} has element type {ty:?}, expected f32",
                input.name()
            )));
        }
        let (input_width, input_height) = match (dims.as_slice(), config.input_size) {
            ([b, 3, h, w], size) if *b == 1 || *b < 0 => {
                let fixed = (*h > 0 && *w > 0).then_some([*w as u32, *h as u32]);
                match (fixed, size) {
                    (Some(f), Some(s)) if f != s => {
                        return Err(contract(format!(
                            "input is {}x{} but the configuration says {}x{}",
                            f[0], f[1], s[0], s[1]
                        )));
                    }
                    (Some([w, h]), _) | (None, Some([w, h])) => (w, h),
                    (None, None) => {
                        return Err(contract(
                            "its input size is not fixed; set `input_size` in the detector configuration"
                                .into(),
                        ));
                    }
                }
            }
            _ => {
                return Err(contract(format!(
                    "input {:?} has shape {dims:?}, expected [1, 3, height, width]",
                    input.name()
                )));
            }
        };
        let (ty, out_dims) = tensor_type(output.dtype())
            .ok_or_else(|| contract(format!("output {:?} is not a tensor", output.name())))?;
        if ty != TensorElementType::Float32 {
            return Err(DetectError::OutputType {
                name: output.name().to_owned(),
                found: format!("{ty:?}"),
            });
        }
        // A declared fixed shape is checked now; a symbolic one waits for the first run.
        let shape = if out_dims.len() == 3 && out_dims.iter().all(|d| *d > 0) {
            Some(OutputShape::infer(
                &out_dims,
                config.layout,
                config.classes,
            )?)
        } else if out_dims.len() != 3 {
            return Err(DetectError::OutputShape {
                shape: out_dims,
                reason: "the model declares an output that is not rank 3".into(),
            });
        } else {
            None
        };
        let output_name = output.name().to_owned();
        let input = vec![0.0; 3 * input_width as usize * input_height as usize];
        Ok(Self {
            session,
            output_name,
            input_width,
            input_height,
            config,
            shape,
            input,
        })
    }

    /// Network input `[width, height]`.
    pub fn input_size(&self) -> [u32; 2] {
        [self.input_width, self.input_height]
    }

    /// The output layout, when known before the first run.
    pub fn output_shape(&self) -> Option<OutputShape> {
        self.shape
    }

    pub fn config(&self) -> &DetectConfig {
        &self.config
    }

    /// Detects objects in an RGB8 row-major image; boxes in the image's pixels, best first.
    pub fn detect(
        &mut self,
        rgb: &[u8],
        width: u32,
        height: u32,
    ) -> Result<Vec<Detection>, DetectError> {
        let letterbox = Letterbox::new(width, height, self.input_width, self.input_height)?;
        letterbox.apply(rgb, &mut self.input)?;
        let dims = [
            1usize,
            3,
            self.input_height as usize,
            self.input_width as usize,
        ];
        let tensor = TensorRef::from_array_view((dims, &self.input[..]))
            .map_err(|e| DetectError::Run(e.to_string()))?;
        let outputs = self
            .session
            .run(ort::inputs![tensor])
            .map_err(|e| DetectError::Run(e.to_string()))?;
        let value = outputs
            .get(&self.output_name)
            .ok_or_else(|| DetectError::Run(format!("no output named {:?}", self.output_name)))?;
        let (shape, data) =
            value
                .try_extract_tensor::<f32>()
                .map_err(|_| DetectError::OutputType {
                    name: self.output_name.clone(),
                    found: format!("{:?}", value.dtype()),
                })?;
        let inferred = OutputShape::infer(
            shape,
            self.config.layout.or(self.shape.map(|s| s.layout)),
            self.config.classes,
        )?;
        postprocess(data, inferred, &letterbox, &self.config)
    }

    /// [`Detector::detect`] on the colour part of an RGB-D frame.
    pub fn detect_frame(
        &mut self,
        frame: &mvsa_domain::RgbdFrame,
    ) -> Result<Vec<Detection>, DetectError> {
        self.detect(&frame.rgb, frame.width, frame.height)
    }
}

fn tensor_type(ty: &ValueType) -> Option<(TensorElementType, Vec<i64>)> {
    match ty {
        ValueType::Tensor { ty, shape, .. } => Some((*ty, shape.iter().copied().collect())),
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A YOLOv8 output `[1, 4 + C, N]` from per-candidate rows `[cx, cy, w, h, scores...]`.
    fn v8(rows: &[Vec<f32>]) -> (Vec<f32>, OutputShape) {
        let n = rows.len();
        let ch = rows[0].len();
        let mut out = vec![0.0; n * ch];
        for (i, row) in rows.iter().enumerate() {
            for (k, v) in row.iter().enumerate() {
                out[k * n + i] = *v;
            }
        }
        let shape = OutputShape::infer(&[1, ch as i64, n as i64], None, Some(ch - 4)).unwrap();
        (out, shape)
    }

    /// A YOLOv5 output `[1, N, 5 + C]` from rows `[cx, cy, w, h, obj, scores...]`.
    fn v5(rows: &[Vec<f32>]) -> (Vec<f32>, OutputShape) {
        let ch = rows[0].len();
        let shape =
            OutputShape::infer(&[1, rows.len() as i64, ch as i64], None, Some(ch - 5)).unwrap();
        (rows.concat(), shape)
    }

    fn close(a: f32, b: f32) -> bool {
        (a - b).abs() < 1e-4
    }

    fn close_box(a: [f32; 4], b: [f32; 4]) -> bool {
        a.iter().zip(&b).all(|(x, y)| (x - y).abs() < 1e-3)
    }

    #[test]
    fn layout_is_read_from_the_shape() {
        let s = OutputShape::infer(&[1, 25200, 85], None, None).unwrap();
        assert_eq!(
            s,
            OutputShape {
                layout: OutputLayout::Yolov5,
                candidates: 25200,
                classes: 80
            }
        );
        let s = OutputShape::infer(&[1, 84, 8400], None, None).unwrap();
        assert_eq!(
            s,
            OutputShape {
                layout: OutputLayout::Yolov8,
                candidates: 8400,
                classes: 80
            }
        );
        // Tiny test shapes, where the candidate count is small, are told apart by the classes.
        let s = OutputShape::infer(&[1, 6, 3], None, Some(2)).unwrap();
        assert_eq!(s.layout, OutputLayout::Yolov8);
        let s = OutputShape::infer(&[1, 3, 7], None, Some(2)).unwrap();
        assert_eq!(s.layout, OutputLayout::Yolov5);
    }

    #[test]
    fn layout_override_wins_but_must_fit() {
        let s = OutputShape::infer(&[1, 84, 8400], Some(OutputLayout::Yolov5), None).unwrap();
        assert_eq!((s.candidates, s.classes), (84, 8395));
        let err = OutputShape::infer(&[1, 4, 8400], Some(OutputLayout::Yolov8), None).unwrap_err();
        assert!(matches!(err, DetectError::OutputShape { .. }), "{err}");
        let err = OutputShape::infer(&[1, 84, 8400], Some(OutputLayout::Yolov8), Some(3))
            .unwrap_err()
            .to_string();
        assert!(err.contains("Yolov8") && err.contains("3 classes"), "{err}");
    }

    #[test]
    fn other_shapes_are_refused_with_a_reason() {
        for (shape, want) in [
            (vec![84i64, 8400], "rank 2"),
            (vec![2, 84, 8400], "batch dimension is 2"),
            (vec![1, -1, 8400], "not fixed"),
            (vec![1, 4, 5], "fits no layout"),
        ] {
            let err = OutputShape::infer(&shape, None, None)
                .unwrap_err()
                .to_string();
            assert!(err.contains(want), "{shape:?}: {err}");
        }
        let err = OutputShape::infer(&[1, 7, 7], None, None).unwrap_err();
        assert!(matches!(err, DetectError::AmbiguousLayout { .. }), "{err}");
        // [1, 6, 7] with 2 classes is 7 YOLOv8 candidates or 6 YOLOv5 candidates.
        let err = OutputShape::infer(&[1, 6, 7], None, Some(2)).unwrap_err();
        assert!(matches!(err, DetectError::AmbiguousLayout { .. }), "{err}");
        assert!(OutputShape::infer(&[1, 6, 7], Some(OutputLayout::Yolov5), Some(2)).is_ok());
    }

    #[test]
    fn decodes_yolov8_boxes_and_best_class() {
        let (out, shape) = v8(&[
            vec![50.0, 40.0, 20.0, 10.0, 0.1, 0.9],
            vec![10.0, 10.0, 4.0, 4.0, 0.2, 0.1],
        ]);
        let d = decode(&out, shape, 0.25).unwrap();
        assert_eq!(d.len(), 1);
        assert_eq!(d[0].class, 1);
        assert!(close(d[0].score, 0.9));
        assert_eq!(d[0].bbox, [40.0, 35.0, 60.0, 45.0]);
    }

    #[test]
    fn decodes_yolov5_with_objectness_times_class_score() {
        let (out, shape) = v5(&[
            // obj 0.8 x 0.5 = 0.4 for class 0; class 1 0.25 x 0.8 = 0.2.
            vec![50.0, 40.0, 20.0, 10.0, 0.8, 0.5, 0.25],
            // High class score but low objectness: 0.3 x 0.9 = 0.27 > 0.25, kept.
            vec![10.0, 10.0, 4.0, 4.0, 0.3, 0.0, 0.9],
            // Objectness below the threshold: dropped before the classes are looked at.
            vec![10.0, 10.0, 4.0, 4.0, 0.2, 1.0, 1.0],
            // Objectness passes, product does not: 0.5 x 0.4 = 0.2.
            vec![10.0, 10.0, 4.0, 4.0, 0.5, 0.4, 0.0],
        ]);
        assert_eq!(shape.layout, OutputLayout::Yolov5);
        let d = decode(&out, shape, 0.25).unwrap();
        assert_eq!(d.len(), 2, "{d:?}");
        assert_eq!(d[0].class, 0);
        assert!(close(d[0].score, 0.4));
        assert_eq!(d[0].bbox, [40.0, 35.0, 60.0, 45.0]);
        assert_eq!(d[1].class, 1);
        assert!(close(d[1].score, 0.27));
    }

    #[test]
    fn both_layouts_decode_the_same_boxes() {
        let rows8 = vec![
            vec![30.0, 30.0, 10.0, 20.0, 0.6, 0.3, 0.1],
            vec![70.0, 20.0, 8.0, 8.0, 0.0, 0.1, 0.95],
        ];
        let rows5: Vec<Vec<f32>> = rows8
            .iter()
            .map(|r| [&r[..4], &[1.0][..], &r[4..]].concat())
            .collect();
        let (o8, s8) = v8(&rows8);
        let (o5, s5) = v5(&rows5);
        assert_eq!(
            decode(&o8, s8, 0.25).unwrap(),
            decode(&o5, s5, 0.25).unwrap()
        );
    }

    #[test]
    fn confidence_threshold_is_strict() {
        let (out, shape) = v8(&[
            vec![10.0, 10.0, 4.0, 4.0, 0.25],
            vec![20.0, 10.0, 4.0, 4.0, 0.2501],
        ]);
        let d = decode(&out, shape, 0.25).unwrap();
        assert_eq!(d.len(), 1);
        assert!(close(d[0].score, 0.2501));
        assert_eq!(decode(&out, shape, 0.0).unwrap().len(), 2);
        assert!(decode(&out, shape, 1.0).unwrap().is_empty());
    }

    #[test]
    fn bad_candidates_are_skipped_and_bad_lengths_refused() {
        let (out, shape) = v8(&[
            vec![f32::NAN, 10.0, 4.0, 4.0, 0.9],
            vec![10.0, 10.0, 0.0, 4.0, 0.9],
            vec![10.0, 10.0, 4.0, 4.0, f32::NAN],
            vec![10.0, 10.0, 4.0, 4.0, f32::INFINITY],
            vec![10.0, 10.0, 4.0, 4.0, 0.9],
        ]);
        let d = decode(&out, shape, 0.25).unwrap();
        assert_eq!(d.len(), 1);
        let err = decode(&out[1..], shape, 0.25).unwrap_err();
        assert!(
            matches!(
                err,
                DetectError::OutputLength {
                    got: 24,
                    expected: 25,
                    ..
                }
            ),
            "{err}"
        );
    }

    #[test]
    fn disjoint_boxes_have_zero_iou() {
        // Apart in both axes: the naive product of two negative extents would be positive.
        assert_eq!(iou(&[0.0, 0.0, 10.0, 10.0], &[20.0, 20.0, 30.0, 30.0]), 0.0);
        // Apart in one axis only.
        assert_eq!(iou(&[0.0, 0.0, 10.0, 10.0], &[20.0, 0.0, 30.0, 10.0]), 0.0);
        // Touching edges.
        assert_eq!(iou(&[0.0, 0.0, 10.0, 10.0], &[10.0, 0.0, 20.0, 10.0]), 0.0);
        assert_eq!(iou(&[0.0, 0.0, 0.0, 0.0], &[0.0, 0.0, 0.0, 0.0]), 0.0);
        assert!(close(
            iou(&[0.0, 0.0, 10.0, 10.0], &[5.0, 0.0, 15.0, 10.0]),
            1.0 / 3.0
        ));
        assert!(close(
            iou(&[0.0, 0.0, 10.0, 10.0], &[0.0, 0.0, 10.0, 10.0]),
            1.0
        ));
    }

    fn det(class: usize, score: f32, bbox: [f32; 4]) -> Detection {
        Detection { class, score, bbox }
    }

    #[test]
    fn disjoint_boxes_of_one_class_all_survive_nms() {
        let dets = vec![
            det(0, 0.9, [0.0, 0.0, 10.0, 10.0]),
            det(0, 0.8, [20.0, 20.0, 30.0, 30.0]),
            det(0, 0.7, [40.0, 0.0, 50.0, 10.0]),
        ];
        assert_eq!(nms(dets, 0.0, None).len(), 3);
    }

    #[test]
    fn overlapping_boxes_of_one_class_are_suppressed() {
        let dets = vec![
            det(0, 0.6, [1.0, 0.0, 11.0, 10.0]),
            det(0, 0.9, [0.0, 0.0, 10.0, 10.0]),
        ];
        let kept = nms(dets, 0.45, None);
        assert_eq!(kept.len(), 1);
        assert!(close(kept[0].score, 0.9));
    }

    #[test]
    fn overlapping_boxes_of_different_classes_are_kept() {
        let dets = vec![
            det(0, 0.9, [0.0, 0.0, 10.0, 10.0]),
            det(1, 0.8, [0.0, 0.0, 10.0, 10.0]),
            det(0, 0.7, [0.5, 0.0, 10.5, 10.0]),
        ];
        let kept = nms(dets, 0.45, None);
        assert_eq!(kept.iter().map(|d| d.class).collect::<Vec<_>>(), vec![0, 1]);
    }

    #[test]
    fn iou_threshold_is_strict_and_max_detections_caps() {
        // IoU exactly 1/3 (overlap of half a box).
        let a = det(0, 0.9, [0.0, 0.0, 10.0, 10.0]);
        let b = det(0, 0.8, [5.0, 0.0, 15.0, 10.0]);
        let third = iou(&a.bbox, &b.bbox);
        assert_eq!(nms(vec![a, b], third, None).len(), 2);
        assert_eq!(nms(vec![a, b], third - 1e-3, None).len(), 1);
        let many: Vec<Detection> = (0..10)
            .map(|i| {
                det(
                    0,
                    i as f32 / 10.0,
                    [20.0 * i as f32, 0.0, 20.0 * i as f32 + 10.0, 10.0],
                )
            })
            .collect();
        let kept = nms(many.clone(), 0.45, Some(3));
        assert_eq!(kept.len(), 3);
        assert!(close(kept[0].score, 0.9) && close(kept[2].score, 0.7));
        assert_eq!(nms(many, 0.45, None).len(), 10);
    }

    #[test]
    fn letterbox_pads_like_ultralytics() {
        // 640x480 into 640x640: scale 1, 80 rows of padding above and below.
        let lb = Letterbox::new(640, 480, 640, 640).unwrap();
        assert_eq!((lb.resized_width, lb.resized_height), (640, 480));
        assert_eq!((lb.pad_left, lb.pad_top), (0, 80));
        // 1280x720 into 640x640: 640x360, (640-360)/2 = 140.
        let lb = Letterbox::new(1280, 720, 640, 640).unwrap();
        assert_eq!(
            (lb.resized_width, lb.resized_height, lb.pad_top),
            (640, 360, 140)
        );
        // An odd padding total puts the extra row at the bottom: 160x95 into 160x160 -> 65 rows,
        // round(32.5 - 0.1) = 32 on top.
        let lb = Letterbox::new(160, 95, 160, 160).unwrap();
        assert_eq!((lb.resized_height, lb.pad_top), (95, 32));
        assert!(Letterbox::new(0, 10, 64, 64).is_err());
    }

    #[test]
    fn letterbox_round_trips_boxes_for_several_aspect_ratios() {
        let cases = [
            (640, 480, 640, 640),
            (480, 640, 640, 640),
            (160, 96, 64, 64),
            (100, 60, 320, 320),
            (1920, 1080, 640, 384),
            (333, 777, 256, 320),
            (64, 64, 64, 64),
        ];
        for (sw, sh, dw, dh) in cases {
            let lb = Letterbox::new(sw, sh, dw, dh).unwrap();
            let (w, h) = (sw as f32, sh as f32);
            for b in [
                [0.0, 0.0, w, h],
                [w * 0.1, h * 0.2, w * 0.5, h * 0.9],
                [w * 0.7, h * 0.05, w * 0.71, h * 0.06],
            ] {
                let n = lb.to_network(b);
                assert!(
                    n[0] >= 0.0
                        && n[2] <= dw as f32 + 1e-3
                        && n[1] >= 0.0
                        && n[3] <= dh as f32 + 1e-3,
                    "{sw}x{sh}->{dw}x{dh}: {n:?}"
                );
                let back = lb.to_image(n);
                assert!(
                    close_box(back, b),
                    "{sw}x{sh}->{dw}x{dh}: {b:?} -> {n:?} -> {back:?}"
                );
            }
            // The whole image lands exactly on the unpadded area.
            let n = lb.to_network([0.0, 0.0, w, h]);
            assert!(close_box(
                n,
                [
                    lb.pad_left as f32,
                    lb.pad_top as f32,
                    (lb.pad_left + lb.resized_width) as f32,
                    (lb.pad_top + lb.resized_height) as f32
                ]
            ));
        }
    }

    #[test]
    fn inverse_clamps_to_the_image() {
        let lb = Letterbox::new(200, 100, 100, 100).unwrap();
        // Scale 0.5, 25 rows of padding on top.
        assert_eq!(lb.pad_top, 25);
        let b = lb.to_image([-10.0, 0.0, 110.0, 60.0]);
        assert_eq!(b, [0.0, 0.0, 200.0, 70.0]);
    }

    #[test]
    fn letterbox_image_is_nchw_rgb_scaled_and_padded_with_gray() {
        // 4x2 image into 4x4: scale 1, one row of padding above and below.
        let (w, h) = (4u32, 2u32);
        let rgb: Vec<u8> = (0..w * h)
            .flat_map(|i| [i as u8 * 10, 100 + i as u8, 255 - i as u8])
            .collect();
        let lb = Letterbox::new(w, h, 4, 4).unwrap();
        let mut out = vec![0.0; lb.input_len()];
        lb.apply(&rgb, &mut out).unwrap();
        let plane = 16;
        let gray = 114.0 / 255.0;
        for x in 0..4 {
            for c in 0..3 {
                assert!(close(out[c * plane + x], gray));
                assert!(close(out[c * plane + 12 + x], gray));
            }
        }
        for y in 0..2usize {
            for x in 0..4usize {
                let i = y * 4 + x;
                for c in 0..3 {
                    let want = f32::from(rgb[i * 3 + c]) / 255.0;
                    assert!(close(out[c * plane + (y + 1) * 4 + x], want), "{x},{y},{c}");
                }
            }
        }
        let err = lb.apply(&rgb[1..], &mut out).unwrap_err();
        assert!(matches!(err, DetectError::ImageSize { .. }), "{err}");
    }

    #[test]
    fn letterbox_resize_is_bilinear_on_pixel_centres() {
        // A 2x1 horizontal ramp (0, 255) upscaled to 4x2: columns at source x = -0.25 (clamped
        // to 0), 0.25, 0.75, 1.25 (clamped to 1).
        let rgb = [0u8, 0, 0, 255, 255, 255];
        let lb = Letterbox::new(2, 1, 4, 4).unwrap();
        assert_eq!((lb.resized_width, lb.resized_height, lb.pad_top), (4, 2, 1));
        let mut out = vec![0.0; lb.input_len()];
        lb.apply(&rgb, &mut out).unwrap();
        let row: Vec<f32> = out[4..8].to_vec();
        let want = [0.0, 0.25, 0.75, 1.0];
        assert!(row.iter().zip(&want).all(|(a, b)| close(*a, *b)), "{row:?}");
    }

    #[test]
    fn postprocess_maps_boxes_back_and_applies_every_threshold() {
        // 200x100 image into a 100x100 network: scale 0.5, pad_top 25.
        let lb = Letterbox::new(200, 100, 100, 100).unwrap();
        let (out, shape) = v8(&[
            vec![25.0, 50.0, 10.0, 20.0, 0.9, 0.0],
            vec![26.0, 50.0, 10.0, 20.0, 0.8, 0.0],
            vec![26.0, 50.0, 10.0, 20.0, 0.0, 0.7],
            // Entirely in the padding: no area left in the image.
            vec![50.0, 5.0, 10.0, 6.0, 0.0, 0.95],
        ]);
        let d = postprocess(&out, shape, &lb, &DetectConfig::default()).unwrap();
        assert_eq!(d.len(), 2, "{d:?}");
        assert_eq!(d[0].class, 0);
        assert!(close_box(d[0].bbox, [40.0, 30.0, 60.0, 70.0]), "{:?}", d[0]);
        assert_eq!(d[1].class, 1);
    }

    #[test]
    fn config_defaults_are_ultralytics_and_bad_values_are_named() {
        let c: DetectConfig = serde_json::from_str("{}").unwrap();
        assert_eq!(c, DetectConfig::default());
        assert_eq!((c.confidence_threshold, c.iou_threshold), (0.25, 0.45));
        assert_eq!(c.max_detections, Some(300));
        let c: DetectConfig =
            serde_json::from_str(r#"{"layout": "yolov5", "max_detections": null}"#).unwrap();
        assert_eq!(c.layout, Some(OutputLayout::Yolov5));
        assert_eq!(c.max_detections, None);
        let bad = DetectConfig {
            iou_threshold: 1.5,
            ..DetectConfig::default()
        };
        let err = bad.validate().unwrap_err().to_string();
        assert!(
            err.contains("iou_threshold") && err.contains("1.5"),
            "{err}"
        );
        assert!(serde_json::from_str::<DetectConfig>(r#"{"conf": 0.5}"#).is_err());
    }
}
