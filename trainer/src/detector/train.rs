//! Training the detector (random images, Adam with a cosine learning-rate decay) and running it
//! (burn's forward pass or the exported ONNX graph, both through the same post-processing).

use std::path::Path;

use burn::optim::decay::WeightDecayConfig;
use burn::optim::{AdamConfig, GradientsParams};
use burn::tensor::{Device, Tensor, TensorData};
use mvsa_model::detect::{DetectConfig, Detection, Detector, Letterbox, OutputShape, postprocess};
use mvsa_model::runtime::SessionOptions;
use serde::{Deserialize, Serialize};

use super::DetectorError;
use super::data::DetImage;
use super::map::{GroundTruth, ImageResult};
use super::net::{DetectorArch, DetectorNet, loss, targets};
use crate::train::Rng;
use crate::train::cosine_learning_rate;

/// Hyper-parameters of a detector training run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DetTrainConfig {
    /// Adam steps.
    pub steps: usize,
    /// Images per step.
    pub batch: usize,
    /// Peak learning rate; it decays along a cosine to 5 % of this by the last step.
    pub learning_rate: f64,
    pub weight_decay: f64,
    pub seed: u64,
}

/// Default Adam steps of `mvsa-trainer detector`: about 5 minutes on one shared core here
/// (README "Detector").
pub const DEFAULT_STEPS: usize = 1000;
pub const DEFAULT_BATCH: usize = 16;
pub const DEFAULT_LEARNING_RATE: f64 = 2e-3;

impl Default for DetTrainConfig {
    fn default() -> Self {
        Self {
            steps: DEFAULT_STEPS,
            batch: DEFAULT_BATCH,
            learning_rate: DEFAULT_LEARNING_RATE,
            weight_decay: 1e-4,
            seed: 0,
        }
    }
}

/// What happened during training.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct DetTrainStats {
    pub steps: usize,
    /// Mean loss (class + box) over the first and the last tenth of the steps.
    pub first_loss: f32,
    pub last_loss: f32,
    /// The two terms over the last tenth.
    pub last_class_loss: f32,
    pub last_box_loss: f32,
    pub seconds: f64,
    pub images: usize,
}

/// The network input of an image and its ground truth mapped into network pixels.
pub fn network_input(
    arch: &DetectorArch,
    image: &DetImage,
    out: &mut [f32],
) -> Result<Vec<GroundTruth>, DetectorError> {
    let [h, w] = arch.input;
    let lb = Letterbox::new(image.width, image.height, w as u32, h as u32)?;
    lb.apply(&image.rgb, out)?;
    Ok(image
        .truth
        .iter()
        .map(|g| GroundTruth {
            bbox: lb.to_network(g.bbox),
            ..*g
        })
        .collect())
}

fn scalar(t: Tensor<1>) -> Result<f32, DetectorError> {
    t.into_data()
        .try_to_vec::<f32>()
        .map_err(|e| DetectorError::Tensor(format!("{e:?}")))?
        .first()
        .copied()
        .ok_or_else(|| DetectorError::Tensor("empty loss".into()))
}

/// Trains a fresh detector of `arch` on `images`.
pub fn train(
    arch: &DetectorArch,
    images: &[DetImage],
    tc: &DetTrainConfig,
    progress: bool,
) -> Result<(DetectorNet, DetTrainStats), DetectorError> {
    arch.validate()?;
    if images.is_empty() {
        return Err(DetectorError::NoImages);
    }
    if tc.batch == 0 {
        return Err(DetectorError::Config {
            field: "batch",
            reason: "must be at least 1".into(),
        });
    }
    if !(tc.learning_rate.is_finite() && tc.learning_rate > 0.0) {
        return Err(DetectorError::Config {
            field: "learning rate",
            reason: format!("must be positive, got {}", tc.learning_rate),
        });
    }
    if !(tc.weight_decay.is_finite() && tc.weight_decay >= 0.0) {
        return Err(DetectorError::Config {
            field: "weight decay",
            reason: format!("must be zero or positive, got {}", tc.weight_decay),
        });
    }
    let device = Device::default().autodiff();
    // Held until the first forward pass has drawn the initial weights (`crate::seeding`).
    let mut init = Some(crate::seeding::SeededInit::new(&device, tc.seed));
    let mut rng = Rng::new(tc.seed);
    let mut net = DetectorNet::new(arch, &device);
    let mut optim = AdamConfig::new()
        .with_weight_decay(Some(WeightDecayConfig::new(tc.weight_decay as f32)))
        .init();
    let [h, w] = arch.input;
    let plane = 3 * h * w;
    let bar = crate::train::progress_bar(tc.steps as u64, progress);
    let started = std::time::Instant::now();
    let mut losses: Vec<(f32, f32)> = Vec::with_capacity(tc.steps);
    let mut input = vec![0.0f32; tc.batch * plane];
    for step in 0..tc.steps {
        let mut truth = Vec::with_capacity(tc.batch);
        for slot in input.chunks_mut(plane) {
            let image = &images[rng.below(images.len())];
            truth.push(network_input(arch, image, slot)?);
        }
        let x =
            Tensor::<4>::from_data(TensorData::new(input.clone(), [tc.batch, 3, h, w]), &device);
        let t = targets(arch, &truth);
        let prediction = net.forward(x);
        if let Some(init) = init.take() {
            init.finish(&net);
        }
        let parts = loss(prediction, &t, &device);
        let total = parts.total();
        let (c, b) = (scalar(parts.class)?, scalar(parts.boxes)?);
        if !(c + b).is_finite() {
            return Err(DetectorError::Diverged { step, value: c + b });
        }
        losses.push((c, b));
        let grads = GradientsParams::from_grads(total.backward(), &net);
        net = optim.step(
            cosine_learning_rate(tc.learning_rate, step, tc.steps),
            net,
            grads,
        );
        bar.set_message(format!("loss {:.3} (class {c:.3}, box {b:.3})", c + b));
        bar.inc(1);
    }
    bar.finish_and_clear();
    let tenth = (losses.len() / 10).max(1);
    let mean = |xs: &[(f32, f32)], f: fn(&(f32, f32)) -> f32| {
        xs.iter().map(f).sum::<f32>() / xs.len().max(1) as f32
    };
    let first = &losses[..tenth.min(losses.len())];
    let last = &losses[losses.len().saturating_sub(tenth)..];
    let stats = DetTrainStats {
        steps: losses.len(),
        first_loss: mean(first, |(c, b)| c + b),
        last_loss: mean(last, |(c, b)| c + b),
        last_class_loss: mean(last, |(c, _)| *c),
        last_box_loss: mean(last, |(_, b)| *b),
        seconds: started.elapsed().as_secs_f64(),
        images: losses.len() * tc.batch,
    };
    Ok((net, stats))
}

/// Detections of `net` (a validation module, see `Module::valid`) on every image, in image
/// pixels: burn's forward pass and `mvsa_model::detect::postprocess`, as the ONNX detector does.
pub fn detect_burn(
    net: &DetectorNet,
    arch: &DetectorArch,
    images: &[DetImage],
    config: &DetectConfig,
) -> Result<Vec<Vec<Detection>>, DetectorError> {
    let device = Device::default();
    let [h, w] = arch.input;
    let plane = 3 * h * w;
    let shape = OutputShape::infer(
        &[1, arch.channels() as i64, arch.candidates() as i64],
        Some(mvsa_model::detect::OutputLayout::Yolov8),
        Some(arch.classes),
    )?;
    let per = arch.channels() * arch.candidates();
    let mut out = Vec::with_capacity(images.len());
    for chunk in images.chunks(16) {
        let mut input = vec![0.0f32; chunk.len() * plane];
        for (image, slot) in chunk.iter().zip(input.chunks_mut(plane)) {
            network_input(arch, image, slot)?;
        }
        let x = Tensor::<4>::from_data(TensorData::new(input, [chunk.len(), 3, h, w]), &device);
        let y = net
            .predict(x)
            .into_data()
            .try_to_vec::<f32>()
            .map_err(|e| DetectorError::Tensor(format!("{e:?}")))?;
        for (image, values) in chunk.iter().zip(y.chunks(per)) {
            let lb = Letterbox::new(image.width, image.height, w as u32, h as u32)?;
            out.push(postprocess(values, shape, &lb, config)?);
        }
    }
    Ok(out)
}

/// Detections of the exported graph at `model` on every image, through
/// `mvsa_model::detect::Detector` (what ships).
pub fn detect_onnx(
    model: &Path,
    images: &[DetImage],
    config: &DetectConfig,
    options: SessionOptions,
) -> Result<Vec<Vec<Detection>>, DetectorError> {
    let env =
        mvsa_model::runtime::environment(None).map_err(mvsa_model::detect::DetectError::from)?;
    let mut detector = Detector::open(env, model, options, config.clone())?;
    images
        .iter()
        .map(|im| Ok(detector.detect(&im.rgb, im.width, im.height)?))
        .collect()
}

/// Pairs detections with the images' ground truth for [`super::map::average_precision`].
pub fn results(images: &[DetImage], detections: Vec<Vec<Detection>>) -> Vec<ImageResult> {
    images
        .iter()
        .zip(detections)
        .map(|(im, d)| ImageResult {
            detections: d,
            truth: im.truth.clone(),
        })
        .collect()
}
