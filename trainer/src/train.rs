//! The training loop (contiguous runs, random view dropout, fused NLL, Adam) and evaluation
//! (accuracy per state variable and for the action, decided by `mvsa_model::decision`).

use std::io::IsTerminal as _;

use burn::module::Module as _;
use burn::optim::decay::WeightDecayConfig;
use burn::optim::{AdamConfig, GradientsParams};
use burn::tensor::{Device, Int, Tensor, TensorData};
use mvsa_model::decision::{DecisionError, GateRule, HeadShape, Presence, argmax, fuse_batch};
use mvsa_model::health::{self, HealthLimits};
use serde::{Deserialize, Serialize};

use crate::data::Loaded;
use crate::nets::{MvsaNet, NetConfig};
use crate::run::{
    RunOut, ViewFeatures, forward_from_views, forward_run, forward_runs_with_extras, fused_nll,
    gate_correctness_bce, per_view_nll, view_features,
};
use crate::seeding::SeededInit;

/// Why training or evaluation failed.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error(
        "no run of {len} frames with labelled samples in the training episodes; use longer episodes or fewer samples per run"
    )]
    NoRuns { len: usize },
    #[error("the loss became {value} at step {step}; lower the learning rate")]
    Diverged { step: usize, value: f32 },
    #[error("cannot read a tensor: {0}")]
    Tensor(String),
    #[error(transparent)]
    Decision(#[from] DecisionError),
    #[error("the gate's held-out fraction (--gate-holdout) must be in [0, 1), got {0}")]
    GateHoldout(f64),
    #[error(
        "--gate-holdout {0} needs the correctness-trained gate (it was turned off with --correctness-gate false)"
    )]
    GateHoldoutWithoutCorrectness(f64),
    #[error("view {view} cannot be degraded: the network has {views} views")]
    NoSuchView { view: usize, views: usize },
}

/// Hyper-parameters of one training run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    /// Optimiser steps.
    pub steps: usize,
    /// Contiguous runs per step, forwarded as one batch (the loss is the mean over all their
    /// samples).
    pub runs_per_step: usize,
    /// Samples (action windows) per run; a run is `samples + window - 1` frames.
    pub samples_per_run: usize,
    pub learning_rate: f64,
    pub weight_decay: f64,
    /// Probability of dropping each view of a training sample (at least one view stays).
    pub view_dropout: f64,
    /// Weight of the per-view auxiliary NLL (gated variants).
    pub aux_weight: f32,
    /// Probability that one view of a training run is degraded throughout the run (random
    /// Gaussian noise or exposure, see [`training_degradation`]), so the gating learns to
    /// weight a corrupted view down as view dropout teaches it to do without an absent one.
    #[serde(default)]
    pub degrade_prob: f64,
    /// Experimental: one state gating head per state variable ([`NetConfig::gate_per_variable`]).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub per_variable_gating: bool,
    /// Frame statistics in `f_n` ([`crate::arch::Arch::quality_features`]). On by default
    /// (this and [`Self::correctness_gate`] and [`Self::recalibrate_bn`] since 2026-12-17): a
    /// stored configuration without the field is one written before, and had it off.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub quality_features: bool,
    /// Experimental: the first state convolution's stride instead of the resolution's rule
    /// ([`crate::arch::Arch::for_input_with`]); a smaller stride keeps small objects (the
    /// patrol robots in a far view) several cells wide past the first pool, at about three
    /// times the state branch's cost for stride 1 against 2.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub state_conv1_stride: Option<usize>,
    /// Experimental: batch norm after every state convolution
    /// ([`crate::arch::Arch::state_bn_every_conv`]).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub state_bn_every_conv: bool,
    /// Experimental (gated variants): the fused loss trains only the gating networks (the
    /// experts' logits enter it detached) and each view's classifier learns from its own NLL at
    /// full weight, as a single-view SA-Net would, instead of `aux_weight`. Against the
    /// mixture's collapse onto one expert, whose rivals then get no gradient.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub independent_experts: bool,
    /// Gated variants, on by default: each gating logit is trained as the log-odds that its
    /// view's expert predicts the target (binary cross-entropy against `argmax == target`, the
    /// paper's "probability of each view making a correct prediction") instead of through the
    /// fused NLL. Implies [`Self::independent_experts`]' expert terms: the experts learn from
    /// their own NLL alone.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub correctness_gate: bool,
    /// Experimental (with [`Self::degrade_prob`]): a view degraded in a training run gives its
    /// expert no loss there, only the gate learns from it: the experts learn clean views, and
    /// the gate learns how they fail on degraded ones (instead of from experts that have fitted
    /// the training set's degraded frames too).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub clean_experts: bool,
    /// Experimental (gated variants): a view that view dropout takes away still trains its own
    /// expert (whose classifier reads its features unmasked); dropout then acts on the gate and
    /// the fused output only, so each expert learns from every frame its camera delivered
    /// instead of `1 - view_dropout` of them.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub experts_see_dropped_views: bool,
    /// Experimental (gated variants with [`Self::correctness_gate`]): this fraction of the
    /// training episodes' time blocks ([`GATE_BLOCK_STEPS`] steps each, spread evenly) trains
    /// only the gates, the rest only the experts (stacking). On the frames an expert has fitted
    /// it is nearly always right, so a gate trained there learns that every view is reliable,
    /// degraded or not; on held-out blocks it learns how often each expert is right on frames it
    /// has not seen. Variants without gating train on every block. 0 (the default) trains the
    /// gates and the experts on every sample.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub gate_holdout: f64,
    /// After training, re-estimate every batch norm's running statistics on clean training
    /// windows ([`recalibrate_batch_norm`]). On by default.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub recalibrate_bn: bool,
    /// The learning rate decays along a cosine from `learning_rate` at the first step to 5 % of
    /// it at the last ([`cosine_learning_rate`], as the detector trains) instead of staying
    /// constant. On by default; a stored configuration without the field (every one written
    /// before it was) trained at a constant rate and reads as off.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub cosine_lr: bool,
    /// Experimental: per step, this many more frames per view, each from a place of the
    /// training set where the view delivered a frame, train that view's own state classifier
    /// alone (each expert with gating, the one classifier of a single-view network; a
    /// multi-view network without gating has none). The runs' 12 state frames per step are a
    /// small part of a step's cost (the action branch encodes 60 frames per view), and a slowly
    /// learnt state variable (the patrol heading) gets more frames for little more time. They
    /// share the batch norms' batch with the runs' frames, and the recalibration draws them in
    /// the same proportion ([`recalibrate_batch_norm`]). [`DEFAULT_STATE_EXTRA_SAMPLES`] by
    /// default; a stored configuration without the field had none.
    #[serde(default, skip_serializing_if = "is_zero_count")]
    pub state_extra_samples: usize,
    /// The largest noise sigma of training's degradations ([`training_degradation`]):
    /// [`DEFAULT_NOISE_SIGMA_MAX`] by default. `None`, a stored configuration without the
    /// field, is [`LEGACY_NOISE_SIGMA_MAX`], what every configuration written before it had.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub noise_sigma_max: Option<f32>,
    /// Passes of the batch-norm re-estimate after training ([`Recalibration`]):
    /// [`DEFAULT_BN_PASSES`] by default. `None`, a stored configuration without the field, is
    /// [`BN_RECALIBRATION_PASSES`], what every configuration written before it had.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bn_passes: Option<usize>,
    pub seed: u64,
}

impl TrainConfig {
    /// The learning rate of step `step` (0-based).
    pub fn learning_rate_at(&self, step: usize) -> f64 {
        if self.cosine_lr {
            cosine_learning_rate(self.learning_rate, step, self.steps)
        } else {
            self.learning_rate
        }
    }

    /// The largest noise sigma of training's degradations.
    pub fn noise_sigma_max(&self) -> f32 {
        self.noise_sigma_max.unwrap_or(LEGACY_NOISE_SIGMA_MAX)
    }

    /// Whether a gated variant's experts learn from their own NLL at full weight (with
    /// [`Self::independent_experts`] or [`Self::correctness_gate`]) rather than through the
    /// fused loss plus `aux_weight`.
    pub fn experts_on_own_loss(&self) -> bool {
        self.independent_experts || self.correctness_gate
    }
}

/// The learning rate at `step` of `steps`: cosine from `peak` down to 5 % of it.
pub fn cosine_learning_rate(peak: f64, step: usize, steps: usize) -> f64 {
    let t = step as f64 / steps.saturating_sub(1).max(1) as f64;
    let floor = 0.05;
    peak * (floor + (1.0 - floor) * 0.5 * (1.0 + (std::f64::consts::PI * t).cos()))
}

fn is_zero(x: &f64) -> bool {
    *x == 0.0
}

fn is_zero_count(x: &usize) -> bool {
    *x == 0
}

/// Steps per time block of [`TrainConfig::gate_holdout`]'s split (6 s at the simulated 10 Hz).
pub const GATE_BLOCK_STEPS: usize = 60;

/// What one training sample trains under [`TrainConfig::gate_holdout`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SampleRole {
    /// No held-out split: experts and gates.
    Both,
    Experts,
    Gate,
    /// Near the edge of a gate block: nothing, so that no gate sample's frames are within
    /// `window` frames of an expert sample's (consecutive frames are near duplicates).
    Neither,
}

impl SampleRole {
    /// The role of the sample whose window ends at frame `t` of an episode. Block
    /// `b = t / GATE_BLOCK_STEPS` is a gate block when `floor((b + 1) f) > floor(b f)`, which
    /// spreads a fraction `f` of the blocks evenly over every episode.
    pub fn of(t: usize, window: usize, fraction: f64) -> Self {
        if fraction <= 0.0 {
            return Self::Both;
        }
        let b = t / GATE_BLOCK_STEPS;
        let gate_block = ((b + 1) as f64 * fraction).floor() > (b as f64 * fraction).floor();
        if !gate_block {
            return Self::Experts;
        }
        // The window is frames t+1-window..=t, and an expert sample's window may reach
        // `window - 1` frames into the block from either side: keep `window` frames clear of
        // that.
        let into = t % GATE_BLOCK_STEPS;
        let gap = 2 * window;
        if into + 1 >= gap && into + gap <= GATE_BLOCK_STEPS {
            Self::Gate
        } else {
            Self::Neither
        }
    }

    fn trains_gate(self) -> bool {
        matches!(self, Self::Both | Self::Gate)
    }

    fn trains_experts(self) -> bool {
        matches!(self, Self::Both | Self::Experts)
    }
}

/// The default training configuration of the simulated domains: 400 Adam steps with the
/// learning rate decaying along a cosine. At a constant rate 400 steps left a side-view
/// overexposure costing up to 31 points and 600 held 35 of the 36 robustness limits, but 600
/// put the full 5-fold evaluation at an estimated 3.5 hours per domain on this 2-core machine,
/// over the 2. With the decay, 400 steps keep the robustness (2 or 3 of 36 limits
/// exceeded, each by at most 2.7 points, on three seeds) at two thirds of the cost (trainer
/// README, "Cosine learning-rate decay").
pub const DEFAULT_STEPS: usize = 400;
/// Twelve runs of one sample: twelve samples from twelve places of the training set per step.
/// Consecutive frames are near duplicates, and a batch of a few runs of several samples each
/// gives every batch norm statistics that jump from step to step; the running averages that
/// evaluation and serving use then misrepresent the network, and an expert can collapse to one
/// class in evaluation mode (trainer README, "Batch norm, held-out gates, more degradation").
/// Every cost of a step is proportional to the runs (12 x 5 encoded frames per view, 12 state
/// frames, 12 temporal heads). The cross-validation's budget needs 8 (`scripts/
/// reproduce-models.sh` passes `--runs-per-step 8` to `evaluate`), which costs MVSA-Net 2-4
/// points on average over 4 onion folds (trainer README, "The defaults of 2026-12-18"); a
/// trained model keeps 12.
pub const DEFAULT_RUNS_PER_STEP: usize = 12;
pub const DEFAULT_SAMPLES_PER_RUN: usize = 1;
/// A third of the training runs have one view degraded (noise or exposure), so the gates learn
/// how each expert fails on a degraded view.
pub const DEFAULT_DEGRADE_PROB: f64 = 0.3;
/// Adam's learning rate; 1e-3 reached a lower training loss than SA-Net's 3e-4 in a 100-step
/// probe (README), and a budget of a few dozen steps needs the larger steps.
pub const DEFAULT_LEARNING_RATE: f64 = 1e-3;

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            steps: DEFAULT_STEPS,
            runs_per_step: DEFAULT_RUNS_PER_STEP,
            samples_per_run: DEFAULT_SAMPLES_PER_RUN,
            learning_rate: DEFAULT_LEARNING_RATE,
            weight_decay: 1e-4,
            view_dropout: 0.25,
            aux_weight: 0.3,
            degrade_prob: DEFAULT_DEGRADE_PROB,
            per_variable_gating: false,
            quality_features: true,
            state_conv1_stride: None,
            state_bn_every_conv: false,
            independent_experts: false,
            correctness_gate: true,
            clean_experts: false,
            experts_see_dropped_views: false,
            gate_holdout: 0.0,
            recalibrate_bn: true,
            cosine_lr: true,
            state_extra_samples: DEFAULT_STATE_EXTRA_SAMPLES,
            noise_sigma_max: Some(DEFAULT_NOISE_SIGMA_MAX),
            bn_passes: Some(DEFAULT_BN_PASSES),
            seed: 0,
        }
    }
}

/// SplitMix64: small, seedable, good enough to pick runs and drop views.
#[derive(Debug, Clone)]
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Self {
        Self(seed ^ 0x9E37_79B9_7F4A_7C15)
    }

    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in `[0, 1)`.
    pub fn unit(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    pub fn below(&mut self, n: usize) -> usize {
        (self.next_u64() % n.max(1) as u64) as usize
    }

    /// Standard normal (Box-Muller).
    pub fn normal(&mut self) -> f32 {
        let u1 = self.unit().max(1e-12);
        let u2 = self.unit();
        ((-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()) as f32
    }
}

/// A degradation of one view's stream at evaluation time (the robustness study).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Degrade {
    /// Gaussian noise of this standard deviation on every input channel (inputs are in [0, 1]).
    Noise { sigma: f32 },
    /// RGB pushed towards white: `min(1, 0.4 + 2 x)`.
    Overexpose,
    /// RGB through `min(1, offset + gain x)` (training's family of exposures; [`Degrade::Overexpose`]
    /// is offset 0.4, gain 2).
    Exposure { offset: f32, gain: f32 },
    /// The camera delivers nothing: the view is absent.
    Dead,
}

/// Builds the tensors of one run: frames `[start, start + len)` of every view. With `health`
/// (scoring), a view whose frame the view-health check ([`mvsa_model::health`]) judges unfit is
/// absent at that step, as the fusion server treats it; the action uses the step's mask like
/// the states. Training passes `None`: its degraded frames stay present, so the gate also
/// learns to weight down frames short of the limits (trainer README, "The view-health check").
struct RunInputs {
    frames: Vec<Tensor<4>>,
    /// `[samples * views]`, 1 present.
    mask: Vec<f32>,
    /// `[samples * views]`, 1 where the view delivered a frame (judged fit, with `health`),
    /// whatever `mask_fn` (view dropout) decided.
    delivered: Vec<f32>,
    samples: usize,
}

#[allow(clippy::too_many_arguments)] // Private; the training and evaluation loops are its only callers.
fn run_inputs(
    data: &Loaded,
    episode: usize,
    start: usize,
    len: usize,
    window: usize,
    device: &Device,
    mut mask_fn: impl FnMut(usize, usize, bool) -> bool,
    degrade: Option<(usize, Degrade, &mut Rng)>,
    health: Option<&HealthLimits>,
) -> RunInputs {
    let ep = &data.episodes[episode];
    let p = &data.preprocessing;
    let fl = data.frame_len();
    let shape = [len, p.channels.len(), p.height as usize, p.width as usize];
    let mut degrade = degrade;
    // Per view, per frame of the run: judged unfit by the view-health check (after the
    // degradation, as the server judges what it receives), so absent at that step. The frame is
    // left as it is: an absent view's features are zeroed by the mask in the networks.
    let mut unfit = vec![vec![false; len]; ep.frames.len()];
    let frames = ep
        .frames
        .iter()
        .enumerate()
        .map(|(v, all)| {
            let mut values = all[start * fl..(start + len) * fl].to_vec();
            if let Some((dv, kind, rng)) = degrade.as_mut()
                && *dv == v
            {
                apply_degrade(&mut values, *kind, p.channels.len(), fl, rng);
            }
            if let Some(limits) = health {
                for (i, frame) in values.chunks(fl).enumerate() {
                    unfit[v][i] = health::assess(frame, p, limits).is_some();
                }
            }
            Tensor::from_data(TensorData::new(values, shape), device)
        })
        .collect();
    let samples = len + 1 - window;
    let views = ep.frames.len();
    let dead = match degrade {
        Some((dv, Degrade::Dead, _)) => Some(dv),
        _ => None,
    };
    let mut mask = Vec::with_capacity(samples * views);
    let mut delivered_mask = Vec::with_capacity(samples * views);
    for s in 0..samples {
        let t = start + window - 1 + s;
        for (v, unfit) in unfit.iter().enumerate() {
            let delivered = ep.present[t][v] && dead != Some(v);
            let healthy = delivered && !unfit[window - 1 + s];
            // `mask_fn` (view dropout) sees what the camera delivered, so its random stream
            // does not depend on the check; the check then takes the unfit view away.
            let kept = mask_fn(s, v, delivered) && healthy;
            mask.push(if kept { 1.0 } else { 0.0 });
            delivered_mask.push(if healthy { 1.0 } else { 0.0 });
        }
    }
    RunInputs {
        frames,
        mask,
        delivered: delivered_mask,
        samples,
    }
}

/// Applies `kind` to `values`, whole preprocessed frames of `frame_len` values with `channels`
/// planes each (R, G, B first), as the robustness study and training's degradations do.
pub fn apply_degrade(
    values: &mut [f32],
    kind: Degrade,
    channels: usize,
    frame_len: usize,
    rng: &mut Rng,
) {
    match kind {
        Degrade::Noise { sigma } => {
            for v in values.iter_mut() {
                *v = (*v + sigma * rng.normal()).clamp(0.0, 1.0);
            }
        }
        Degrade::Overexpose => apply_degrade(
            values,
            Degrade::Exposure {
                offset: 0.4,
                gain: 2.0,
            },
            channels,
            frame_len,
            rng,
        ),
        Degrade::Exposure { offset, gain } => {
            // The first three planes of each frame are R, G, B.
            let rgb = frame_len / channels.max(1) * channels.min(3);
            for frame in values.chunks_mut(frame_len) {
                for v in frame.iter_mut().take(rgb) {
                    *v = (offset + gain * *v).clamp(0.0, 1.0);
                }
            }
        }
        Degrade::Dead => values.fill(0.0),
    }
}

/// The largest noise sigma of [`training_degradation`] by default. Up to
/// [`LEGACY_NOISE_SIGMA_MAX`], the gates weighted a view with the paper's noise (about sigma
/// 0.5 here) up instead of down, and MVSA-Net lost up to 7 points; trained up to 0.6 every drop
/// at sigma 0.5 stayed within 3, at a cost of about 1 point clean (trainer README, "Scoring in
/// one pass; the study's severities against the paper's").
pub const DEFAULT_NOISE_SIGMA_MAX: f32 = 0.6;
/// The largest noise sigma of training's degradations before [`DEFAULT_NOISE_SIGMA_MAX`]
/// (2026-12-21): what a stored configuration without `noise_sigma_max` trained with.
pub const LEGACY_NOISE_SIGMA_MAX: f32 = 0.2;
/// Extra state frames per view per step by default ([`TrainConfig::state_extra_samples`]):
/// 12 raised MVSA-Net's onion states by about 6 points on the mean over 5 folds and kept the
/// robustness (trainer README, "Extra state frames: cost and count (session 21)").
pub const DEFAULT_STATE_EXTRA_SAMPLES: usize = 12;

/// A random degradation of the training family: Gaussian noise of sigma in [0.03,
/// `noise_sigma_max`] ([`DEFAULT_NOISE_SIGMA_MAX`] by default), or an exposure change
/// `offset + gain x` with offset in [0.1, 0.6] and gain in [1.2, 2.8] (brighter) or offset 0 and
/// gain in [0.2, 0.6] (darker). The robustness study's conditions ([`crate::cv`]) lie inside
/// these ranges; it tests other episodes than it trains on.
pub fn training_degradation(rng: &mut Rng, noise_sigma_max: f32) -> Degrade {
    let u = |rng: &mut Rng, lo: f64, hi: f64| (lo + (hi - lo) * rng.unit()) as f32;
    match rng.below(3) {
        0 => Degrade::Noise {
            sigma: u(rng, 0.03, f64::from(noise_sigma_max)),
        },
        1 => Degrade::Exposure {
            offset: u(rng, 0.1, 0.6),
            gain: u(rng, 1.2, 2.8),
        },
        _ => Degrade::Exposure {
            offset: 0.0,
            gain: u(rng, 0.2, 0.6),
        },
    }
}

fn targets(values: Vec<i64>, device: &Device) -> Tensor<1, Int> {
    let n = values.len();
    Tensor::from_data(TensorData::new(values, [n]), device)
}

/// What happened during training.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct TrainStats {
    pub steps: usize,
    /// Mean loss over the first and last tenth of the steps.
    pub first_loss: f32,
    pub last_loss: f32,
    pub seconds: f64,
    pub samples: usize,
}

/// Trains a fresh network of `cfg` on `episodes` of `data`.
pub fn train(
    cfg: &NetConfig,
    data: &Loaded,
    episodes: &[usize],
    tc: &TrainConfig,
    progress: bool,
) -> Result<(MvsaNet, TrainStats), TrainError> {
    let window = cfg.arch.window;
    let len = tc.samples_per_run + window - 1;
    let runs = training_runs(data, episodes, window, tc.samples_per_run);
    if runs.is_empty() {
        return Err(TrainError::NoRuns { len });
    }
    if !(0.0..1.0).contains(&tc.gate_holdout) {
        return Err(TrainError::GateHoldout(tc.gate_holdout));
    }
    if tc.gate_holdout > 0.0 && !tc.correctness_gate {
        return Err(TrainError::GateHoldoutWithoutCorrectness(tc.gate_holdout));
    }
    // Only a correctness-trained gate can leave samples out (the fused NLL has no per-sample
    // mask), and only a gated variant has a gate: the others train on every sample.
    let holdout = if tc.correctness_gate && cfg.has_gating() {
        tc.gate_holdout
    } else {
        0.0
    };
    let device = Device::default().autodiff();
    // Held until the first forward pass has drawn the initial weights (`seeding`).
    let mut init = Some(SeededInit::new(&device, tc.seed));
    let mut rng = Rng::new(tc.seed);
    let mut net = MvsaNet::new(cfg, &device);
    let mut optim = AdamConfig::new()
        .with_weight_decay(Some(WeightDecayConfig::new(tc.weight_decay as f32)))
        .init();
    let bar = progress_bar(tc.steps as u64, progress);
    let started = std::time::Instant::now();
    let mut losses = Vec::with_capacity(tc.steps);
    let mut samples = 0;
    let mut extra = ExtraStates::new(cfg, &net, data, episodes, tc, holdout);
    for step in 0..tc.steps {
        let views = cfg.views;
        let mut frames: Vec<Vec<Tensor<4>>> = vec![Vec::new(); views];
        let mut mask_all = Vec::with_capacity(tc.runs_per_step * tc.samples_per_run * views);
        let mut expert_mask_all = Vec::with_capacity(mask_all.capacity());
        let mut gate_mask_all = Vec::with_capacity(mask_all.capacity());
        let mut labels = Vec::with_capacity(tc.runs_per_step * tc.samples_per_run);
        for _ in 0..tc.runs_per_step {
            let (e, start) = runs[rng.below(runs.len())];
            // Without augmentation the random stream is exactly what it was before it existed,
            // so results computed then are reproduced.
            let augment = tc.degrade_prob > 0.0;
            let degrade = (augment && rng.unit() < tc.degrade_prob).then(|| {
                let view = rng.below(cfg.views);
                (view, training_degradation(&mut rng, tc.noise_sigma_max()))
            });
            let mut noise_rng = Rng::new(if augment { rng.next_u64() } else { 0 });
            let mut drop_rng = rng.clone();
            let inputs = run_inputs(
                data,
                e,
                start,
                len,
                window,
                &device,
                |_, _, present| present && drop_rng.unit() >= tc.view_dropout,
                degrade.map(|(v, kind)| (v, kind, &mut noise_rng)),
                None,
            );
            rng = drop_rng;
            let mut mask = inputs.mask;
            // Keep at least one view per sample: the first present one.
            for s in 0..inputs.samples {
                let row = &mut mask[s * views..(s + 1) * views];
                if row.iter().all(|m| *m == 0.0) {
                    let ep = &data.episodes[e];
                    let t = start + window - 1 + s;
                    if let Some(v) = (0..views).find(|&v| ep.present[t][v]) {
                        row[v] = 1.0;
                    }
                }
            }
            samples += inputs.samples;
            let degraded = degrade.filter(|_| tc.clean_experts).map(|(v, _)| v);
            let experts_from = if tc.experts_see_dropped_views {
                &inputs.delivered
            } else {
                &mask
            };
            let (experts, gate) =
                run_loss_masks(&mask, experts_from, views, degraded, start, window, holdout);
            expert_mask_all.extend(experts);
            gate_mask_all.extend(gate);
            mask_all.extend(mask);
            labels.extend((0..inputs.samples).map(|s| (e, start + window - 1 + s)));
            for (v, f) in inputs.frames.into_iter().enumerate() {
                frames[v].push(f);
            }
        }
        if labels.is_empty() {
            break;
        }
        let frames: Vec<Tensor<4>> = frames.into_iter().map(|f| Tensor::cat(f, 0)).collect();
        let mask = Tensor::from_data(TensorData::new(mask_all, [labels.len(), views]), &device);
        let expert_mask = Tensor::from_data(
            TensorData::new(expert_mask_all, [labels.len(), views]),
            &device,
        );
        let drawn = extra.draw(data, &device);
        let (out, extra_logits) =
            forward_runs_with_extras(&net, frames, len, mask, window, drawn.frames);
        if let Some(init) = init.take() {
            init.finish(&net);
        }
        let masks = LossMasks {
            gate: Tensor::from_data(
                TensorData::new(gate_mask_all, [labels.len(), views]),
                &device,
            ),
            experts: expert_mask,
        };
        let mut loss = run_loss(cfg, data, &labels, out, &masks, tc, &device);
        if let Some(term) =
            extra_state_loss(data, &drawn.places, extra_logits, extra.weight, &device)
        {
            loss = loss + term;
        }
        let value = scalar(&loss)?;
        if !value.is_finite() {
            return Err(TrainError::Diverged { step, value });
        }
        losses.push(value);
        let grads = GradientsParams::from_grads(loss.backward(), &net);
        net = optim.step(tc.learning_rate_at(step), net, grads);
        bar.set_message(format!("loss {value:.3}"));
        bar.inc(1);
    }
    bar.finish_and_clear();
    if tc.recalibrate_bn {
        net = recalibrate_batch_norm(
            net,
            cfg,
            data,
            episodes,
            tc.seed,
            Recalibration::for_training(tc),
        )?;
    }
    let tenth = (losses.len() / 10).max(1);
    let mean = |xs: &[f32]| xs.iter().sum::<f32>() / xs.len().max(1) as f32;
    let stats = TrainStats {
        steps: losses.len(),
        first_loss: mean(&losses[..tenth.min(losses.len())]),
        last_loss: mean(&losses[losses.len().saturating_sub(tenth)..]),
        seconds: started.elapsed().as_secs_f64(),
        samples,
    };
    Ok((net, stats))
}

fn scalar(t: &Tensor<1>) -> Result<f32, TrainError> {
    t.clone()
        .into_data()
        .try_to_vec::<f32>()
        .map_err(|e| TrainError::Tensor(format!("{e:?}")))?
        .first()
        .copied()
        .ok_or_else(|| TrainError::Tensor("empty loss".into()))
}

/// Windows per pass of [`recalibrate_batch_norm`] in training and `score`.
pub const BN_RECALIBRATION_BATCH: usize = 32;
/// Its passes before [`DEFAULT_BN_PASSES`] (2026-12-21): the running statistics were the
/// average over 40 batches of 32 windows. A stored configuration without `bn_passes`, and
/// `score` on a checkpoint without its training configuration, use it.
pub const BN_RECALIBRATION_PASSES: usize = 40;
/// Its passes by default: 320 windows from as many places of the training set. On one onion
/// model the 64 figures of its robustness study (clean and 15 conditions, 4 heads) moved by
/// 0.26 points on average and at most 1.34 from 40 passes' (20 passes: 0.16 and 0.84), and the
/// training took 140 s less of 1,770 (trainer README, "The defaults of 2026-12-21").
pub const DEFAULT_BN_PASSES: usize = 10;

/// What the passes of [`recalibrate_batch_norm`] draw.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Recalibration {
    /// Windows per pass.
    pub batch: usize,
    pub passes: usize,
    /// Extra state frames per view per pass ([`TrainConfig::state_extra_samples`]).
    pub extra_states: usize,
}

impl Recalibration {
    /// [`BN_RECALIBRATION_BATCH`] windows per pass, [`BN_RECALIBRATION_PASSES`] passes (what a
    /// checkpoint without its training configuration was re-estimated with), no extra state
    /// frames.
    pub const DEFAULT: Self = Self {
        batch: BN_RECALIBRATION_BATCH,
        passes: BN_RECALIBRATION_PASSES,
        extra_states: 0,
    };

    /// The default, with extra state frames in the proportion to the windows that `tc`'s
    /// training steps had.
    pub fn for_training(tc: &TrainConfig) -> Self {
        Self {
            extra_states: (tc.state_extra_samples * BN_RECALIBRATION_BATCH)
                .div_ceil(tc.runs_per_step.max(1)),
            passes: tc.bn_passes.unwrap_or(BN_RECALIBRATION_PASSES),
            ..Self::DEFAULT
        }
    }
}

/// Re-estimates every batch norm's running statistics ("precise batch norm"): `how.passes`
/// forward passes in training mode, without a backward pass, over `how.batch` windows each drawn from
/// distinct places of `episodes`, clean and with every view present, at momentum `1 / k` on
/// pass `k` so that the running statistics end up the plain average of the passes' batch
/// statistics, whatever they were before ([`Recalibration::DEFAULT`]'s in training and
/// `score`). No more passes than it takes to draw
/// as many windows as `episodes` hold.
///
/// Training batches hold a few runs of near-identical consecutive frames, some with a degraded
/// view, so their batch statistics are noisy and the running averages (momentum 0.1) that
/// evaluation and serving use follow the last few of them; an expert can then score far below
/// its training-mode self. `net` must be on an autodiff device (as [`train`] returns it); the
/// weights are unchanged and the momentum is restored.
///
/// With `how.extra_states` > 0, each pass also takes that many frames per view for its state
/// classifier alone, as training with [`TrainConfig::state_extra_samples`] does (in the same
/// proportion to the windows), so the statistics are those of the batches it trained on.
///
/// The passes run with every parameter's gradient off (burn's `no_grad`, which keeps batch
/// norm in training mode): a tracked forward pass that is never followed by a backward pass
/// leaves its autodiff graph behind, and the 41 passes then held 16 GB (measured on the onion
/// domain; about 1 GB without the graphs). Gradients are on again in the network returned.
pub fn recalibrate_batch_norm(
    net: MvsaNet,
    cfg: &NetConfig,
    data: &Loaded,
    episodes: &[usize],
    seed: u64,
    how: Recalibration,
) -> Result<MvsaNet, TrainError> {
    let Recalibration {
        batch,
        passes,
        extra_states,
    } = how;
    let window = cfg.arch.window;
    let runs = training_runs(data, episodes, window, 1);
    if runs.is_empty() {
        return Err(TrainError::NoRuns { len: window });
    }
    // Windows drawn beyond the number of distinct ones only repeat them: on a small training
    // set fewer passes give the same statistics (a tiny test dataset of ~100 windows gets 4).
    let passes = passes.min(runs.len().div_ceil(batch)).max(1);
    let device = Device::default().autodiff();
    let mut net = net.no_grad();
    let mut rng = Rng::new(seed ^ 0x6261_7463_686e_6f72);
    let momentum: Vec<f64> = net.batch_norms_mut().iter().map(|b| b.momentum).collect();
    let mut extra = ExtraStates::for_recalibration(cfg, &net, data, episodes, extra_states, seed);
    // Pass k (1-based) at momentum 1/k; a last pass at momentum 0 moves the last update into
    // the value evaluation reads (burn's running state lags one update behind).
    for k in 1..=passes + 1 {
        let m = if k > passes { 0.0 } else { 1.0 / k as f64 };
        for b in net.batch_norms_mut() {
            b.momentum = m;
        }
        let places: Vec<(usize, usize)> = (0..batch).map(|_| runs[rng.below(runs.len())]).collect();
        let (frames, mask) = clean_windows(data, &places, window, &device);
        let drawn = extra.draw(data, &device);
        // The outputs are dropped; the forward pass has updated the running statistics.
        let _ = forward_runs_with_extras(&net, frames, window, mask, window, drawn.frames);
    }
    for (b, m) in net.batch_norms_mut().into_iter().zip(momentum) {
        b.momentum = m;
    }
    Ok(net.set_require_grad(true))
}

/// Where and how [`TrainConfig::state_extra_samples`] draws its frames.
struct ExtraStates {
    /// Per view: the (episode, frame) places to draw from; empty for a view whose classifier
    /// does not read it alone, and for every view when there are no extras.
    places: Vec<Vec<(usize, usize)>>,
    per_view: usize,
    /// Probability that one extra frame is degraded (as a training run's view is).
    degrade_prob: f64,
    /// [`TrainConfig::noise_sigma_max`].
    noise_sigma_max: f32,
    /// The weight of their loss: the experts' term's with gating, 1 for a single view.
    weight: f32,
    rng: Rng,
}

/// One step's extra frames: per view, `[n, C, H, W]` (`None` without) and their places.
struct DrawnExtras {
    frames: Vec<Option<Tensor<4>>>,
    places: Vec<Vec<(usize, usize)>>,
}

impl ExtraStates {
    /// For training: the frames of `episodes` that each view delivered, whose sample trains
    /// the experts (under `holdout`, [`TrainConfig::gate_holdout`]), with a window behind them.
    fn new(
        cfg: &NetConfig,
        net: &MvsaNet,
        data: &Loaded,
        episodes: &[usize],
        tc: &TrainConfig,
        holdout: f64,
    ) -> Self {
        let per_view = tc.state_extra_samples;
        Self {
            places: Self::places_of(cfg, net, data, episodes, per_view, |t| {
                SampleRole::of(t, cfg.arch.window, holdout).trains_experts()
            }),
            per_view,
            degrade_prob: if tc.clean_experts {
                0.0
            } else {
                tc.degrade_prob / cfg.views.max(1) as f64
            },
            noise_sigma_max: tc.noise_sigma_max(),
            weight: if cfg.has_gating() {
                LossTerms::of(cfg, tc).expert_weight
            } else {
                1.0
            },
            // Its own stream: the runs' draws are those of training without extras.
            rng: Rng::new(tc.seed ^ 0x7374_6174_6578_7472),
        }
    }

    /// For [`recalibrate_batch_norm`]: clean frames from every delivered place.
    fn for_recalibration(
        cfg: &NetConfig,
        net: &MvsaNet,
        data: &Loaded,
        episodes: &[usize],
        per_view: usize,
        seed: u64,
    ) -> Self {
        Self {
            places: Self::places_of(cfg, net, data, episodes, per_view, |_| true),
            per_view,
            degrade_prob: 0.0,
            // Recalibration draws clean frames (`degrade_prob` 0).
            noise_sigma_max: DEFAULT_NOISE_SIGMA_MAX,
            // Recalibration computes no loss.
            weight: 0.0,
            rng: Rng::new(seed ^ 0x7265_6361_6c65_7874),
        }
    }

    /// Per view, the ends `t` (kept by `keep`) of the training windows where the view
    /// delivered its frame; every list is empty when `per_view` is 0.
    fn places_of(
        cfg: &NetConfig,
        net: &MvsaNet,
        data: &Loaded,
        episodes: &[usize],
        per_view: usize,
        keep: impl Fn(usize) -> bool,
    ) -> Vec<Vec<(usize, usize)>> {
        let window = cfg.arch.window;
        let mut places = vec![Vec::new(); cfg.views];
        if per_view > 0 {
            let ends: Vec<(usize, usize)> = training_runs(data, episodes, window, 1)
                .into_iter()
                .map(|(e, s)| (e, s + window - 1))
                .filter(|&(_, t)| keep(t))
                .collect();
            for v in net.state.single_view_classifiers() {
                places[v] = ends
                    .iter()
                    .copied()
                    .filter(|&(e, t)| data.episodes[e].present[t][v])
                    .collect();
            }
        }
        places
    }

    fn draw(&mut self, data: &Loaded, device: &Device) -> DrawnExtras {
        let p = &data.preprocessing;
        let fl = data.frame_len();
        let channels = p.channels.len();
        let rng = &mut self.rng;
        let mut frames = Vec::with_capacity(self.places.len());
        let mut drawn = Vec::with_capacity(self.places.len());
        for (v, places) in self.places.iter().enumerate() {
            if places.is_empty() {
                frames.push(None);
                drawn.push(Vec::new());
                continue;
            }
            let picked: Vec<(usize, usize)> = (0..self.per_view)
                .map(|_| places[rng.below(places.len())])
                .collect();
            let mut values = Vec::with_capacity(picked.len() * fl);
            for &(e, t) in &picked {
                let start = values.len();
                values.extend_from_slice(&data.episodes[e].frames[v][t * fl..(t + 1) * fl]);
                if self.degrade_prob > 0.0 && rng.unit() < self.degrade_prob {
                    let kind = training_degradation(rng, self.noise_sigma_max);
                    apply_degrade(&mut values[start..], kind, channels, fl, rng);
                }
            }
            let shape = [picked.len(), channels, p.height as usize, p.width as usize];
            frames.push(Some(Tensor::from_data(
                TensorData::new(values, shape),
                device,
            )));
            drawn.push(picked);
        }
        DrawnExtras {
            frames,
            places: drawn,
        }
    }
}

/// The loss of the extra frames ([`TrainConfig::state_extra_samples`]): per state variable,
/// the NLL of each view's classifier on its extras, averaged over every view's extras, summed
/// over the variables (as the runs' heads are), times `weight`. `None` without extras.
fn extra_state_loss(
    data: &Loaded,
    places: &[Vec<(usize, usize)>],
    logits: Vec<Option<Vec<Tensor<2>>>>,
    weight: f32,
    device: &Device,
) -> Option<Tensor<1>> {
    let total: usize = places.iter().map(Vec::len).sum();
    if total == 0 || weight == 0.0 {
        return None;
    }
    let mut loss: Option<Tensor<1>> = None;
    for (places, heads) in places.iter().zip(logits) {
        let Some(heads) = heads else { continue };
        let n = places.len();
        let share = weight * n as f32 / total as f32;
        for (k, h) in heads.into_iter().enumerate() {
            let classes = h.dims()[1];
            let y = state_targets(data, places, k, device);
            let ones = Tensor::ones([n, 1], device);
            let term = per_view_nll(h.reshape([n, 1, classes]), ones, y).mul_scalar(share);
            loss = Some(match loss {
                Some(l) => l + term,
                None => term,
            });
        }
    }
    loss
}

/// One batch of single windows, clean and with the views that are there: `places` are
/// (episode, first frame); returns the frames per view, `[places * window, C, H, W]` in place
/// order (as [`forward_runs`] takes them), and the `[places, views]` mask.
fn clean_windows(
    data: &Loaded,
    places: &[(usize, usize)],
    window: usize,
    device: &Device,
) -> (Vec<Tensor<4>>, Tensor<2>) {
    let views = data.views.len();
    let mut frames: Vec<Vec<Tensor<4>>> = vec![Vec::new(); views];
    let mut mask = Vec::with_capacity(places.len() * views);
    for &(e, start) in places {
        let inputs = run_inputs(
            data,
            e,
            start,
            window,
            window,
            device,
            |_, _, p| p,
            None,
            None,
        );
        mask.extend(inputs.mask);
        for (v, f) in inputs.frames.into_iter().enumerate() {
            frames[v].push(f);
        }
    }
    let frames = frames.into_iter().map(|f| Tensor::cat(f, 0)).collect();
    let mask = Tensor::from_data(TensorData::new(mask, [places.len(), views]), device);
    (frames, mask)
}

/// Every run of `samples + window - 1` frames of `episodes` whose samples are all labelled,
/// as (episode, first frame).
fn training_runs(
    data: &Loaded,
    episodes: &[usize],
    window: usize,
    samples: usize,
) -> Vec<(usize, usize)> {
    let len = samples + window - 1;
    episodes
        .iter()
        .flat_map(|&e| {
            let ep = &data.episodes[e];
            (0..(ep.len() + 1).saturating_sub(len))
                .filter(move |&s| ep.labelled(s + window - 1, samples))
                .map(move |s| (e, s))
        })
        .collect()
}

/// The experts' rows of one run's `mask` (`[samples * views]`, row-major): `degraded`'s
/// column zeroed ([`TrainConfig::clean_experts`]), the rest as they are.
fn expert_mask(mask: &[f32], views: usize, degraded: Option<usize>) -> Vec<f32> {
    mask.iter()
        .enumerate()
        .map(|(i, &m)| if Some(i % views) == degraded { 0.0 } else { m })
        .collect()
}

/// The experts' and the gate's loss rows of one run starting at frame `start` whose present
/// views are `mask` (`[samples * views]`): the gate's are `mask`, the experts' are
/// [`expert_mask`] of `experts_from` (`mask`, or every delivered view with
/// [`TrainConfig::experts_see_dropped_views`]), then the samples [`TrainConfig::gate_holdout`]
/// gives to the other side zeroed.
fn run_loss_masks(
    mask: &[f32],
    experts_from: &[f32],
    views: usize,
    degraded: Option<usize>,
    start: usize,
    window: usize,
    holdout: f64,
) -> (Vec<f32>, Vec<f32>) {
    let mut experts = expert_mask(experts_from, views, degraded);
    let mut gate = mask.to_vec();
    for s in 0..mask.len() / views.max(1) {
        let role = SampleRole::of(start + window - 1 + s, window, holdout);
        let rows = s * views..(s + 1) * views;
        if !role.trains_gate() {
            gate[rows.clone()].fill(0.0);
        }
        if !role.trains_experts() {
            experts[rows].fill(0.0);
        }
    }
    (experts, gate)
}

/// Which views of each sample count in the loss: `[b, views]`, 1 counted.
#[derive(Debug, Clone)]
pub struct LossMasks {
    /// The views present in the sample: the gate's term (and the fused output); all zero in a
    /// sample held out from the gate ([`TrainConfig::gate_holdout`]).
    pub gate: Tensor<2>,
    /// The views whose experts learn from the sample: `gate` without the views degraded in
    /// training with [`TrainConfig::clean_experts`], else equal to it.
    pub experts: Tensor<2>,
}

/// State variable `k`'s class at each (episode, frame) of `places` (0 where unlabelled: the
/// training places are all labelled).
fn state_targets(
    data: &Loaded,
    places: &[(usize, usize)],
    k: usize,
    device: &Device,
) -> Tensor<1, Int> {
    targets(
        places
            .iter()
            .map(|&(e, t)| {
                data.episodes[e].state[t]
                    .as_ref()
                    .and_then(|s| s.get(k))
                    .copied()
                    .unwrap_or(0) as i64
            })
            .collect(),
        device,
    )
}

/// The training loss of one step: `labels[i]` = (episode, frame) of sample `i` of `out`.
fn run_loss(
    cfg: &NetConfig,
    data: &Loaded,
    labels: &[(usize, usize)],
    out: RunOut,
    masks: &LossMasks,
    tc: &TrainConfig,
    device: &Device,
) -> Tensor<1> {
    let terms = LossTerms::of(cfg, tc);
    let action = targets(
        labels
            .iter()
            .map(|&(e, t)| data.episodes[e].action[t].unwrap_or(0) as i64)
            .collect(),
        device,
    );
    let mut loss = terms.head(out.action.logits, out.action.gating, masks, action);
    let gates: Vec<Option<Tensor<2>>> = (0..out.state.logits.len())
        .map(|k| out.state.gate(k))
        .collect();
    for ((k, logits), gate) in out.state.logits.into_iter().enumerate().zip(gates) {
        let y = state_targets(data, labels, k, device);
        loss = loss + terms.head(logits, gate, masks, y);
    }
    loss
}

/// How one head's loss is made of the gate's term and the per-view (expert) NLL.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LossTerms {
    /// Weight of the per-view NLL; 0 without gating.
    pub expert_weight: f32,
    /// The experts' logits enter the gate's term detached, so it trains only the gate
    /// ([`TrainConfig::independent_experts`]).
    pub detach_experts: bool,
    /// What trains the gate (with gating).
    pub gate: GateLoss,
}

/// The gate's loss term of one head.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GateLoss {
    /// The fused NLL ([`fused_nll`]); without gating, the plain NLL of the one classifier.
    FusedNll,
    /// Per view, binary cross-entropy of the gating logit against whether the view's expert
    /// predicts the target ([`gate_correctness_bce`]; [`TrainConfig::correctness_gate`]).
    Correctness,
}

impl LossTerms {
    pub fn of(cfg: &NetConfig, tc: &TrainConfig) -> Self {
        let gated = cfg.has_gating();
        let correctness = tc.correctness_gate && gated;
        let independent = tc.experts_on_own_loss() && gated;
        Self {
            expert_weight: match (gated, independent) {
                (false, _) => 0.0,
                (true, true) => 1.0,
                (true, false) => tc.aux_weight,
            },
            detach_experts: independent,
            gate: if correctness {
                GateLoss::Correctness
            } else {
                GateLoss::FusedNll
            },
        }
    }

    /// One head's loss: the gate's term (the fused NLL by default) plus, with gating, the
    /// weighted per-view NLL. `logits`: `[b, v, classes]`; `gating`: `[b, v]` (None with one
    /// logit view).
    pub fn head(
        &self,
        logits: Tensor<3>,
        gating: Option<Tensor<2>>,
        masks: &LossMasks,
        y: Tensor<1, Int>,
    ) -> Tensor<1> {
        let mask = &masks.gate;
        let gate_input = if self.detach_experts {
            logits.clone().detach()
        } else {
            logits.clone()
        };
        let gate_term = match (self.gate, gating) {
            (GateLoss::Correctness, Some(g)) => {
                gate_correctness_bce(gate_input, g, mask.clone(), y.clone())
            }
            (_, gating) => fused_nll(gate_input, gating, mask.clone(), y.clone()),
        };
        if self.expert_weight > 0.0 {
            gate_term
                + per_view_nll(logits, masks.experts.clone(), y).mul_scalar(self.expert_weight)
        } else {
            gate_term
        }
    }
}

/// A progress bar on stderr when it is a terminal and `enabled`; hidden otherwise.
pub(crate) fn progress_bar(len: u64, enabled: bool) -> indicatif::ProgressBar {
    if !enabled || !std::io::stderr().is_terminal() {
        return indicatif::ProgressBar::hidden();
    }
    let bar = indicatif::ProgressBar::new(len);
    if let Ok(style) = indicatif::ProgressStyle::with_template(
        "{elapsed_precise} [{bar:30}] {pos}/{len} {msg} (eta {eta})",
    ) {
        bar.set_style(style.progress_chars("=> "));
    }
    bar
}

/// Accuracies of one evaluation.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Scores {
    /// Per state variable, in spec order.
    pub state: Vec<f64>,
    pub action: f64,
    pub samples: usize,
    /// Gated variants only (empty otherwise), per view in spec order: how its own classifier
    /// scores alone and what weight the gating gives it. A diagnosis of the mixture: a fused
    /// head below its best view's classifier means the gate picks the wrong expert.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub views: Vec<ViewScores>,
}

/// One view's expert in a gated evaluation. Heads are the state variables in spec order, then
/// the action.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ViewScores {
    /// Accuracy of the view's own classifier (its argmax) over the samples it is present in.
    pub accuracy: Vec<f64>,
    /// Mean gating weight of the view over the same samples.
    pub gate: Vec<f64>,
    /// Samples in which the view is present.
    pub present: usize,
}

/// Running sums for [`ViewScores`].
#[derive(Debug, Clone, Default)]
struct ViewTally {
    correct: Vec<usize>,
    gate: Vec<f64>,
    present: usize,
}

/// One scored sample of an evaluation: what the network decided and what was true, for an
/// analysis of which samples a condition costs (`score --samples`). Heads are the state
/// variables in spec order, then the action.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SampleOutcome {
    /// The episode's id in the dataset.
    pub episode: String,
    /// The step the sample decides (the window's last frame).
    pub step: usize,
    /// Per view in spec order: present in the decision (delivered, judged fit, not dropped).
    pub present: Vec<bool>,
    pub truth: Vec<usize>,
    /// `None` where the sample had no view at all (it counts as wrong).
    pub predicted: Vec<Option<usize>>,
    /// The fused class probabilities of each head (empty where it had no view at all).
    pub probs: Vec<Vec<f32>>,
}

/// Running sums of one evaluation.
#[derive(Debug, Clone)]
struct Tally {
    correct_state: Vec<usize>,
    correct_action: usize,
    counted: usize,
    /// Every counted sample, in the order counted.
    outcomes: Vec<SampleOutcome>,
    /// Gated variants only (empty otherwise), per view.
    views: Vec<ViewTally>,
    /// How the gating logits weight the views.
    rule: GateRule,
}

impl Tally {
    fn new(cfg: &NetConfig, rule: GateRule) -> Self {
        let vars = cfg.state_classes.len();
        Self {
            rule,
            correct_state: vec![0; vars],
            correct_action: 0,
            counted: 0,
            outcomes: Vec::new(),
            views: vec![
                ViewTally {
                    correct: vec![0; vars + 1],
                    gate: vec![0.0; vars + 1],
                    present: 0,
                };
                if cfg.has_gating() { cfg.views } else { 0 }
            ],
        }
    }

    /// Counts the `samples` samples of episode `ep` from step `first` on: the network's outputs
    /// `out` for them and their `mask` (`[samples * views]`, 1 present).
    fn add(
        &mut self,
        cfg: &NetConfig,
        ep: &crate::data::EpisodeData,
        (first, samples): (usize, usize),
        out: RunOut,
        mask: &[f32],
    ) -> Result<(), TrainError> {
        let views = cfg.views;
        let present: Vec<bool> = mask.iter().map(|m| *m > 0.5).collect();
        // Per sample: the fused label, and with gating each view's own label and weight.
        let decide = |logits: Tensor<3>,
                      gating: &Option<Tensor<2>>,
                      classes: usize|
         -> Result<Vec<Option<Decided>>, TrainError> {
            let lv = logits.dims()[1];
            let l = to_vec(logits)?;
            let g = match gating {
                Some(g) => self.rule.logits(&to_vec(g.clone())?),
                None => vec![0.0; samples * lv],
            };
            let shape = HeadShape {
                batch: 1,
                views: lv,
                classes,
            };
            (0..samples)
                .map(|s| {
                    let row = &present[s * views..(s + 1) * views];
                    // Without gating the single classifier sees whatever is present.
                    let presence = if lv == views {
                        Presence::Shared(row)
                    } else if row.iter().any(|p| *p) {
                        Presence::All
                    } else {
                        return Ok(None);
                    };
                    let logits = &l[s * lv * classes..(s + 1) * lv * classes];
                    match fuse_batch(logits, &g[s * lv..(s + 1) * lv], presence, shape) {
                        Ok(f) => Ok(f.first().map(|f| Decided {
                            label: f.label,
                            probs: f.probs.clone(),
                            views: if lv == views {
                                (0..lv)
                                    .map(|n| {
                                        let own = &logits[n * classes..(n + 1) * classes];
                                        (argmax(own), f.weights.get(n).copied().unwrap_or(0.0))
                                    })
                                    .collect()
                            } else {
                                Vec::new()
                            },
                        })),
                        // A sample with no view at all has no decision; it counts as wrong.
                        Err(DecisionError::NoViewPresent) => Ok(None),
                        Err(other) => Err(other.into()),
                    }
                })
                .collect()
        };
        let action = decide(out.action.logits, &out.action.gating, cfg.action_classes)?;
        let gates: Vec<Option<Tensor<2>>> = (0..out.state.logits.len())
            .map(|k| out.state.gate(k))
            .collect();
        let state: Vec<Vec<Option<Decided>>> = out
            .state
            .logits
            .into_iter()
            .zip(&cfg.state_classes)
            .zip(&gates)
            .map(|((l, &c), g)| decide(l, g, c))
            .collect::<Result<_, _>>()?;
        for s in 0..samples {
            let t = first + s;
            let (Some(truth_state), Some(truth_action)) = (&ep.state[t], ep.action[t]) else {
                continue;
            };
            self.counted += 1;
            let row = &present[s * views..(s + 1) * views];
            let (predicted, probs): (Vec<Option<usize>>, Vec<Vec<f32>>) = state
                .iter()
                .chain(std::iter::once(&action))
                .map(|head| match &head[s] {
                    Some(d) => (Some(d.label), d.probs.clone()),
                    None => (None, Vec::new()),
                })
                .unzip();
            let truth: Vec<usize> = truth_state
                .iter()
                .copied()
                .chain(std::iter::once(truth_action))
                .collect();
            if predicted.last().copied().flatten() == Some(truth_action) {
                self.correct_action += 1;
            }
            for ((correct, p), t) in self
                .correct_state
                .iter_mut()
                .zip(&predicted)
                .zip(truth_state)
            {
                *correct += usize::from(*p == Some(*t));
            }
            self.outcomes.push(SampleOutcome {
                episode: ep.id.clone(),
                step: t,
                present: row.to_vec(),
                truth,
                predicted,
                probs,
            });
            for (n, tally) in self.views.iter_mut().enumerate() {
                if !row[n] {
                    continue;
                }
                tally.present += 1;
                let heads = state
                    .iter()
                    .map(|h| &h[s])
                    .zip(truth_state.iter().copied())
                    .chain(std::iter::once((&action[s], truth_action)));
                for (h, (decided, truth)) in heads.enumerate() {
                    if let Some((label, weight)) = decided.as_ref().and_then(|d| d.views.get(n)) {
                        tally.correct[h] += usize::from(*label == Some(truth));
                        tally.gate[h] += f64::from(*weight);
                    }
                }
            }
        }
        Ok(())
    }

    fn scores(self) -> Scores {
        self.finish().0
    }

    /// The scores, and every counted sample's outcome.
    fn finish(self) -> (Scores, Vec<SampleOutcome>) {
        let counted = self.counted;
        let acc = |c: usize| {
            if counted == 0 {
                0.0
            } else {
                c as f64 / counted as f64
            }
        };
        let views = self
            .views
            .into_iter()
            .map(|t| {
                let over = |x: f64| {
                    if t.present == 0 {
                        0.0
                    } else {
                        x / t.present as f64
                    }
                };
                ViewScores {
                    accuracy: t.correct.iter().map(|&c| over(c as f64)).collect(),
                    gate: t.gate.iter().map(|&g| over(g)).collect(),
                    present: t.present,
                }
            })
            .collect();
        let scores = Scores {
            state: self.correct_state.into_iter().map(acc).collect(),
            action: acc(self.correct_action),
            samples: counted,
            views,
        };
        (scores, self.outcomes)
    }
}

/// Samples per forward pass in scoring.
const SCORE_CHUNK: usize = 32;

/// The chunks scoring cuts an episode of `len` steps into: `(first, samples)`, the samples at
/// steps `first..first + samples`, every step with a full window behind it.
fn score_chunks(len: usize, window: usize) -> impl Iterator<Item = (usize, usize)> {
    let mut first = window - 1;
    std::iter::from_fn(move || {
        (first < len).then(|| {
            let samples = SCORE_CHUNK.min(len - first);
            let chunk = (first, samples);
            first += samples;
            chunk
        })
    })
}

/// How scoring turns the networks' outputs into decisions: the gate rule, and the view-health
/// limits by which a frame counts as an absent view. The default is what exported models and
/// the fusion server use (softmax, [`HealthLimits::default`]).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Scoring {
    pub rule: GateRule,
    pub health: HealthLimits,
}

/// Scoring's inputs for one chunk: every view's frames behind the samples, view `v` degraded by
/// `degrade`, each frame judged by the view-health check by `health` as the fusion server judges
/// it (unfit frames are absent views).
fn score_inputs(
    data: &Loaded,
    episode: usize,
    (first, samples): (usize, usize),
    window: usize,
    degrade: Option<(usize, Degrade, &mut Rng)>,
    health: &HealthLimits,
) -> RunInputs {
    run_inputs(
        data,
        episode,
        first + 1 - window,
        samples + window - 1,
        window,
        &Device::default(),
        |_, _, present| present,
        degrade,
        Some(health),
    )
}

fn mask_tensor(inputs: &RunInputs, views: usize) -> Tensor<2> {
    Tensor::from_data(
        TensorData::new(inputs.mask.clone(), [inputs.samples, views]),
        &Device::default(),
    )
}

/// Scores `net` (a validation module) on every labelled sample with a full window of `episodes`,
/// with view `v` degraded by `kind` when `degrade` is `Some((v, kind))`; the whole network runs
/// on each chunk's frames.
pub fn evaluate(
    net: &MvsaNet,
    cfg: &NetConfig,
    data: &Loaded,
    episodes: &[usize],
    degrade: Option<(usize, Degrade)>,
    seed: u64,
) -> Result<Scores, TrainError> {
    let window = cfg.arch.window;
    let mut rng = Rng::new(seed);
    let scoring = Scoring::default();
    let mut tally = Tally::new(cfg, scoring.rule);
    for &e in episodes {
        let ep = &data.episodes[e];
        for chunk in score_chunks(ep.len(), window) {
            let inputs = score_inputs(
                data,
                e,
                chunk,
                window,
                degrade.map(|(v, k)| (v, k, &mut rng)),
                &scoring.health,
            );
            let out = forward_run(
                net,
                inputs.frames.clone(),
                mask_tensor(&inputs, cfg.views),
                window,
            );
            tally.add(cfg, ep, chunk, out, &inputs.mask)?;
        }
    }
    Ok(tally.scores())
}

/// The robustness study's scores: clean, and under each degradation of one view.
#[derive(Debug, Clone, PartialEq)]
pub struct Study {
    pub clean: Scores,
    /// One per `degraded` condition given to [`evaluate_study`], in its order.
    pub degraded: Vec<Scores>,
    /// Every scored sample clean, in scoring order.
    pub clean_samples: Vec<SampleOutcome>,
    /// Every scored sample under each of `degraded`, in its order.
    pub degraded_samples: Vec<Vec<SampleOutcome>>,
}

/// [`evaluate`] clean and under each of `degraded` (`(view, kind)`), in one pass over the
/// samples, with the same figures as one [`evaluate`] per condition (each condition draws from
/// its own random stream of `seed`). Each view's [`ViewFeatures`] are computed once per chunk on
/// the clean frames, and a condition that degrades view `v` recomputes view `v`'s alone (a
/// view's features depend on its own frames only) before the classifiers and gatings run: the
/// study of 3 degradations on each of 3 views then costs about 4 passes of the encoders instead
/// of 10.
pub fn evaluate_study(
    net: &MvsaNet,
    cfg: &NetConfig,
    data: &Loaded,
    episodes: &[usize],
    degraded: &[(usize, Degrade)],
    seed: u64,
    scoring: &Scoring,
) -> Result<Study, TrainError> {
    let window = cfg.arch.window;
    let views = cfg.views;
    if let Some(&(view, _)) = degraded.iter().find(|(v, _)| *v >= views) {
        return Err(TrainError::NoSuchView { view, views });
    }
    let mut clean = Tally::new(cfg, scoring.rule);
    let mut each: Vec<(Tally, Rng)> = degraded
        .iter()
        .map(|_| (Tally::new(cfg, scoring.rule), Rng::new(seed)))
        .collect();
    for &e in episodes {
        let ep = &data.episodes[e];
        for chunk in score_chunks(ep.len(), window) {
            let inputs = score_inputs(data, e, chunk, window, None, &scoring.health);
            let features: Vec<ViewFeatures> = (0..views)
                .map(|n| view_features(net, n, inputs.frames[n].clone(), window))
                .collect();
            let out = forward_from_views(net, features.clone(), mask_tensor(&inputs, views));
            clean.add(cfg, ep, chunk, out, &inputs.mask)?;
            for (&(v, kind), (tally, rng)) in degraded.iter().zip(&mut each) {
                let inputs = score_inputs(
                    data,
                    e,
                    chunk,
                    window,
                    Some((v, kind, rng)),
                    &scoring.health,
                );
                let mut per_view = features.clone();
                per_view[v] = view_features(net, v, inputs.frames[v].clone(), window);
                let out = forward_from_views(net, per_view, mask_tensor(&inputs, views));
                tally.add(cfg, ep, chunk, out, &inputs.mask)?;
            }
        }
    }
    let (clean, clean_samples) = clean.finish();
    let (degraded, degraded_samples) = each.into_iter().map(|(t, _)| t.finish()).unzip();
    Ok(Study {
        clean,
        degraded,
        clean_samples,
        degraded_samples,
    })
}

/// One head's decision on one sample.
struct Decided {
    label: usize,
    /// The fused class probabilities.
    probs: Vec<f32>,
    /// Gated heads: each view's own argmax and its gating weight (absent views weigh 0).
    views: Vec<(Option<usize>, f32)>,
}

fn to_vec<const D: usize>(t: Tensor<D>) -> Result<Vec<f32>, TrainError> {
    t.into_data()
        .try_to_vec::<f32>()
        .map_err(|e| TrainError::Tensor(format!("{e:?}")))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::arch::Arch;
    use crate::nets::Fusion;
    use crate::run::forward_runs;
    use mvsa_model::manifest::Preprocessing;

    const B: usize = 2;
    const VIEWS: usize = 3;
    const CLASSES: usize = 4;

    /// A constant rate without `cosine_lr`; with it (the default), the peak at the first step,
    /// 5 % of it at the last, half-way between at the middle, and never rising.
    #[test]
    fn cosine_learning_rate_decays_from_the_peak_to_five_percent() {
        assert!(TrainConfig::default().cosine_lr);
        let constant = TrainConfig {
            cosine_lr: false,
            ..TrainConfig::default()
        };
        assert!((0..constant.steps).all(|s| constant.learning_rate_at(s) == DEFAULT_LEARNING_RATE));
        let tc = TrainConfig {
            steps: 101,
            learning_rate: 2e-3,
            cosine_lr: true,
            ..TrainConfig::default()
        };
        let rates: Vec<f64> = (0..tc.steps).map(|s| tc.learning_rate_at(s)).collect();
        assert!((rates[0] - 2e-3).abs() < 1e-15);
        assert!((rates[100] - 1e-4).abs() < 1e-15);
        assert!((rates[50] - 1.05e-3).abs() < 1e-15);
        assert!(rates.windows(2).all(|w| w[1] <= w[0]));
    }

    fn logits(device: &Device) -> Tensor<3> {
        let values: Vec<f32> = (0..B * VIEWS * CLASSES)
            .map(|i| ((i * 29) % 13) as f32 * 0.4 - 2.0)
            .collect();
        Tensor::from_data(TensorData::new(values, [B, VIEWS, CLASSES]), device).require_grad()
    }

    fn grad<const D: usize>(t: &Tensor<D>, grads: &burn::tensor::Gradients) -> Vec<f32> {
        t.grad(grads)
            .unwrap()
            .into_data()
            .try_to_vec::<f32>()
            .unwrap()
    }

    /// Gradients of one head's loss (fused + expert terms) with respect to the experts' logits
    /// and the gating logits.
    fn head_grads(terms: LossTerms) -> (Vec<f32>, Vec<f32>) {
        let device = Device::default().autodiff();
        let logits = logits(&device);
        let gating = Tensor::<2>::from_data(
            TensorData::new(vec![0.5f32, -0.3, 1.1, -0.7, 0.2, 0.9], [B, VIEWS]),
            &device,
        )
        .require_grad();
        let mask = Tensor::<2>::ones([B, VIEWS], &device);
        let y = targets(vec![1, 3], &device);
        let masks = LossMasks {
            gate: mask.clone(),
            experts: mask,
        };
        let grads = terms
            .head(logits.clone(), Some(gating.clone()), &masks, y)
            .backward();
        (grad(&logits, &grads), grad(&gating, &grads))
    }

    fn net_config(fusion: Fusion) -> NetConfig {
        NetConfig {
            arch: Arch::for_input(36, 60, 4).unwrap(),
            views: VIEWS,
            state_classes: vec![CLASSES],
            action_classes: CLASSES,
            fusion,
            state_to_action: true,
            gate_per_variable: false,
        }
    }

    /// Three views of random 36x60 frames, every step labelled and every view present.
    fn random_episode_data(steps: usize) -> Loaded {
        let spec = mvsa_domain::DomainSpec::builtin("onion_sorting").unwrap();
        let mut preprocessing = Preprocessing::for_spec(&spec, true, 4.0);
        (preprocessing.height, preprocessing.width) = (36, 60);
        let frame_len = preprocessing.frame_len();
        let mut rng = Rng::new(7);
        // Each step has its own brightness, so that samples differ by more than noise.
        let levels: Vec<f32> = (0..steps).map(|_| rng.unit() as f32).collect();
        let frames = (0..VIEWS)
            .map(|_| {
                (0..steps * frame_len)
                    .map(|i| 0.7 * levels[i / frame_len] + 0.3 * rng.unit() as f32)
                    .collect()
            })
            .collect();
        Loaded {
            preprocessing,
            views: (0..VIEWS).collect(),
            episodes: vec![crate::data::EpisodeData {
                id: "ep000000".into(),
                source: 0,
                frames,
                present: vec![vec![true; VIEWS]; steps],
                state: vec![Some(vec![0]); steps],
                action: vec![Some(0); steps],
            }],
            masking: Default::default(),
        }
    }

    /// State logits of windows `starts` (one window each) in the net's own mode: training mode
    /// (batch statistics) on an autodiff device, evaluation mode (running statistics) otherwise.
    fn window_logits(net: &MvsaNet, data: &Loaded, starts: &[usize], device: &Device) -> Vec<f32> {
        let window = net_config(Fusion::Gated).arch.window;
        let places: Vec<(usize, usize)> = starts.iter().map(|&s| (0, s)).collect();
        let (frames, mask) = clean_windows(data, &places, window, device);
        let out = forward_runs(net, frames, window, mask, window);
        out.state.logits[0]
            .clone()
            .into_data()
            .try_to_vec::<f32>()
            .unwrap()
    }

    /// The extra state frames come from where their view delivered a frame, never from a view
    /// the classifier does not read alone, and degraded at the rate a run's view is; their
    /// loss is finite, and training with them runs.
    #[test]
    fn extra_state_frames_come_from_delivered_frames_of_their_view() {
        let mut data = random_episode_data(40);
        // View 1 delivers every third frame only; view 2 none.
        for (t, present) in data.episodes[0].present.iter_mut().enumerate() {
            present[1] = t % 3 == 0;
            present[2] = false;
        }
        let cfg = net_config(Fusion::Gated);
        let device = Device::default();
        let net = MvsaNet::new(&cfg, &device);
        let tc = TrainConfig {
            state_extra_samples: 6,
            steps: 2,
            ..TrainConfig::default()
        };
        let mut extra = ExtraStates::new(&cfg, &net, &data, &[0], &tc, 0.0);
        assert_eq!(
            extra.weight, 1.0,
            "the correctness gate's experts learn at full weight"
        );
        assert!((extra.degrade_prob - 0.1).abs() < 1e-12);
        let window = cfg.arch.window;
        assert_eq!(extra.places[0].len(), 40 + 1 - window);
        assert!(
            extra.places[1]
                .iter()
                .all(|&(_, t)| t % 3 == 0 && t + 1 >= window)
        );
        assert!(!extra.places[1].is_empty());
        assert!(extra.places[2].is_empty());
        let drawn = extra.draw(&data, &device);
        assert_eq!(drawn.frames[0].as_ref().unwrap().dims(), [6, 4, 36, 60]);
        assert_eq!(drawn.places[1].len(), 6);
        assert!(drawn.frames[2].is_none() && drawn.places[2].is_empty());

        let no_gating = net_config(Fusion::Concat);
        let flat = MvsaNet::new(&no_gating, &device);
        let extra = ExtraStates::new(&no_gating, &flat, &data, &[0], &tc, 0.0);
        assert!(extra.places.iter().all(Vec::is_empty));

        let (_, stats) = train(&cfg, &data, &[0], &tc, false).unwrap();
        assert_eq!(stats.steps, 2);
        assert!(stats.last_loss.is_finite());
    }

    /// After recalibration the running statistics are the data's: evaluation mode gives what
    /// training mode gives on a batch of the same data, which a fresh network's initial
    /// statistics (mean 0, variance 1) do not. The weights are untouched: training mode, which
    /// ignores the running statistics, gives the same logits before and after.
    #[test]
    fn batch_norm_recalibration_makes_evaluation_mode_match_training_mode() {
        let cfg = net_config(Fusion::Gated);
        let data = random_episode_data(80);
        let autodiff = Device::default().autodiff();
        // Seeded: unseeded, the weights came from the process's generator and the ratio below
        // varied from run to run (it failed once in six suite runs at 0.404; seeds 1-7 give
        // 0.285-0.339, seed 5 0.296).
        let init = SeededInit::new(&autodiff, 5);
        let net = MvsaNet::new(&cfg, &autodiff);
        init.finish(&net);
        let starts: Vec<usize> = (0..32).map(|i| i * 2).collect();
        let distance = |net: &MvsaNet| {
            let train = window_logits(net, &data, &starts, &autodiff);
            let eval = window_logits(&net.valid(), &data, &starts, &Device::default());
            let d: f32 = train.iter().zip(&eval).map(|(a, b)| (a - b).abs()).sum();
            let mean = d / train.len() as f32;
            (train, mean)
        };
        let (train_before, before) = distance(&net);
        let mut net = recalibrate_batch_norm(
            net,
            &cfg,
            &data,
            &[0],
            3,
            Recalibration {
                batch: 16,
                passes: 8,
                extra_states: 0,
            },
        )
        .unwrap();
        let (train_after, after) = distance(&net);
        assert_eq!(train_before, train_after, "the weights changed");
        assert!(
            before > 0.05,
            "a fresh network's modes already agree: {before}"
        );
        // What remains is the difference between one batch's statistics and the average's.
        assert!(
            after < 0.4 * before,
            "mean |train - eval| {before} before, {after} after"
        );
        let norms = net.batch_norms_mut();
        assert_eq!(norms.len(), 3 + 2 * 3 + 2 + 3 + 2 * 3 + 2);
        assert!(
            norms.iter().all(|b| b.momentum == 0.1),
            "the momentum was not restored"
        );
        assert!(
            norms.iter().all(|b| b.gamma.val().is_require_grad()),
            "the gradients were left off"
        );
    }

    #[test]
    fn in_scoring_a_view_the_health_check_judges_unfit_is_absent_at_those_steps() {
        let data = random_episode_data(12);
        let device = Device::default();
        let (window, len) = (5, 12);
        let mut rng = Rng::new(1);
        let limits = HealthLimits::default();
        // The mask of one run with view 1 degraded by `kind`.
        let mut mask =
            |keep: fn(usize, usize, bool) -> bool, kind: Degrade, health: Option<&HealthLimits>| {
                let inputs = run_inputs(
                    &data,
                    0,
                    0,
                    len,
                    window,
                    &device,
                    keep,
                    Some((1, kind, &mut rng)),
                    health,
                );
                assert_eq!(inputs.samples, len + 1 - window);
                inputs.mask
            };
        // Blown out: every RGB value clipped to 1.
        let white = Degrade::Exposure {
            offset: 1.0,
            gain: 0.0,
        };
        let m = mask(|_, _, p| p, white, Some(&limits));
        for (s, row) in m.chunks(VIEWS).enumerate() {
            assert_eq!(row, &[1.0, 0.0, 1.0], "sample {s}");
        }
        // The same view only darker is healthy, so present.
        let dark = Degrade::Exposure {
            offset: 0.0,
            gain: 0.5,
        };
        assert!(
            mask(|_, _, p| p, dark, Some(&limits))
                .iter()
                .all(|m| *m == 1.0)
        );
        // Dropout (mask_fn) and the check both take views away.
        let m = mask(|_, v, p| p && v != 0, white, Some(&limits));
        for row in m.chunks(VIEWS) {
            assert_eq!(row, &[0.0, 0.0, 1.0]);
        }
        // Without the check (training), the blown-out view stays present.
        assert!(mask(|_, _, p| p, white, None).iter().all(|m| *m == 1.0));
    }

    /// Training's noise reaches the configured sigma and no further; the default family is
    /// drawn exactly as before the setting existed.
    #[test]
    fn training_noise_stays_within_its_configured_sigma() {
        let sigmas = |max: f32| -> Vec<f32> {
            let mut rng = Rng::new(5);
            (0..600)
                .filter_map(|_| match training_degradation(&mut rng, max) {
                    Degrade::Noise { sigma } => Some(sigma),
                    _ => None,
                })
                .collect()
        };
        let narrow = sigmas(LEGACY_NOISE_SIGMA_MAX);
        assert!(narrow.len() > 150);
        assert!(narrow.iter().all(|s| (0.03..=0.2).contains(s)));
        let wide = sigmas(DEFAULT_NOISE_SIGMA_MAX);
        assert!(wide.iter().all(|s| (0.03..=0.6).contains(s)));
        assert!(wide.iter().filter(|s| **s > 0.4).count() > 30);
        assert_eq!(
            TrainConfig::default().noise_sigma_max(),
            DEFAULT_NOISE_SIGMA_MAX
        );
        // A stored configuration without the field trained as every one before it did.
        let mut stored = serde_json::to_value(TrainConfig::default()).unwrap();
        stored.as_object_mut().unwrap().remove("noise_sigma_max");
        let stored: TrainConfig = serde_json::from_value(stored).unwrap();
        assert_eq!(stored.noise_sigma_max(), LEGACY_NOISE_SIGMA_MAX);
    }

    /// Scoring every condition in one pass, each view's features computed once on the clean
    /// frames and only the degraded view's again, gives exactly what scoring each condition
    /// with the whole network gives, with gating and without.
    #[test]
    fn the_study_in_one_pass_scores_as_each_condition_alone() {
        let mut data = random_episode_data(45);
        let ep = &mut data.episodes[0];
        for t in 0..45 {
            ep.state[t] = (t % 7 != 3).then(|| vec![(t * 5) % CLASSES]);
            ep.action[t] = Some((t * 3) % CLASSES);
            ep.present[t][2] = t % 4 != 1;
        }
        let device = Device::default();
        let degraded = [
            (0, Degrade::Noise { sigma: 0.1 }),
            (1, Degrade::Overexpose),
            (2, Degrade::Dead),
            (
                1,
                Degrade::Exposure {
                    offset: 1.0,
                    gain: 0.0,
                },
            ),
            (0, Degrade::Noise { sigma: 0.2 }),
        ];
        for fusion in [Fusion::Gated, Fusion::Concat] {
            let cfg = net_config(fusion);
            let net = MvsaNet::new(&cfg, &device);
            let study = evaluate_study(&net, &cfg, &data, &[0], &degraded, 11, &Scoring::default())
                .unwrap();
            // Steps 4..45 have a full window; 10, 17, 24, 31 and 38 are unlabelled.
            assert_eq!(study.clean.samples, 36);
            assert_eq!(
                study.clean,
                evaluate(&net, &cfg, &data, &[0], None, 11).unwrap(),
                "{fusion:?}"
            );
            assert_eq!(study.degraded.len(), degraded.len());
            for (&(v, kind), scores) in degraded.iter().zip(&study.degraded) {
                let alone = evaluate(&net, &cfg, &data, &[0], Some((v, kind)), 11).unwrap();
                assert_eq!(scores, &alone, "{fusion:?}: view {v} {kind:?}");
            }
            if fusion == Fusion::Gated {
                // The degraded view's features were recomputed: noise moves its gate, and a
                // blown-out or dead view is absent from every sample.
                assert_ne!(study.degraded[0].views[0], study.clean.views[0]);
                assert_eq!(study.degraded[2].views[2].present, 0);
                assert_eq!(study.degraded[3].views[1].present, 0);
            }
        }
        let cfg = net_config(Fusion::Gated);
        let net = MvsaNet::new(&cfg, &device);
        // Scoring's health limits are the caller's. A view lifted to 0.9 + 0.5 x is mostly
        // clipped (x >= 0.16 on all of R, G and B), and on this data's brighter steps clipped
        // everywhere, so flat too: absent in most samples at the default limits, present in
        // more with the saturation test off, and in every one with both tests off.
        let lifted = [(
            1,
            Degrade::Exposure {
                offset: 0.9,
                gain: 0.5,
            },
        )];
        let with = |max_saturated_fraction, min_rgb_std| Scoring {
            health: HealthLimits {
                max_saturated_fraction,
                min_rgb_std,
            },
            ..Scoring::default()
        };
        let defaults = HealthLimits::default();
        let present = |scoring: &Scoring| {
            let study = evaluate_study(&net, &cfg, &data, &[0], &lifted, 11, scoring).unwrap();
            (
                study.clean.views[1].present,
                study.degraded[0].views[1].present,
            )
        };
        let (clean, judged) = present(&Scoring::default());
        let (_, saturation_off) = present(&with(1.0, defaults.min_rgb_std));
        let (_, both_off) = present(&with(1.0, 0.0));
        assert!(judged < clean / 2, "{judged} of {clean}");
        assert!(saturation_off > judged, "{saturation_off} vs {judged}");
        assert!(saturation_off < clean, "{saturation_off} of {clean}");
        assert_eq!(both_off, clean);
        let err = evaluate_study(
            &net,
            &cfg,
            &data,
            &[0],
            &[(3, Degrade::Dead)],
            11,
            &Scoring::default(),
        )
        .unwrap_err();
        assert!(
            matches!(err, TrainError::NoSuchView { view: 3, views: 3 }),
            "{err}"
        );
    }

    #[test]
    fn a_degraded_view_is_left_out_of_its_experts_loss_only() {
        let mask = [1.0, 1.0, 0.0, 1.0, 0.0, 1.0];
        assert_eq!(expert_mask(&mask, 3, None), mask);
        assert_eq!(
            expert_mask(&mask, 3, Some(1)),
            [1.0, 0.0, 0.0, 1.0, 0.0, 1.0]
        );
        assert_eq!(
            expert_mask(&mask, 3, Some(2)),
            [1.0, 1.0, 0.0, 1.0, 0.0, 0.0]
        );
    }

    /// The held-out split gives every sample to the experts or to the gate, never both, keeps
    /// the gate's windows `window` frames away from every expert window, and gives the gate
    /// the asked fraction of the blocks.
    #[test]
    fn gate_holdout_splits_the_samples_between_experts_and_gate() {
        let window = 5;
        let len = 10 * GATE_BLOCK_STEPS;
        assert!((0..len).all(|t| SampleRole::of(t, window, 0.0) == SampleRole::Both));
        let roles: Vec<SampleRole> = (0..len).map(|t| SampleRole::of(t, window, 0.3)).collect();
        let blocks_with = |role| {
            (0..10)
                .filter(|b| roles[b * GATE_BLOCK_STEPS..(b + 1) * GATE_BLOCK_STEPS].contains(&role))
                .collect::<Vec<_>>()
        };
        assert_eq!(blocks_with(SampleRole::Gate), [3, 6, 9]);
        assert_eq!(blocks_with(SampleRole::Experts), [0, 1, 2, 4, 5, 7, 8]);
        // A sample's window is frames t+1-window..=t.
        let frames = |t: usize| (t + 1).saturating_sub(window)..t + 1;
        for (g, _) in roles
            .iter()
            .enumerate()
            .filter(|(_, r)| **r == SampleRole::Gate)
        {
            for (e, _) in roles
                .iter()
                .enumerate()
                .filter(|(_, r)| **r == SampleRole::Experts)
            {
                let (gf, ef) = (frames(g), frames(e));
                // Frames strictly between the two windows (negative when they overlap).
                let apart = gf.start.max(ef.start) as i64 - gf.end.min(ef.end) as i64;
                assert!(
                    apart >= window as i64,
                    "gate sample {g}, expert sample {e}: {apart}"
                );
            }
        }
        let gate = roles.iter().filter(|r| **r == SampleRole::Gate).count();
        assert_eq!(gate, 3 * (GATE_BLOCK_STEPS + 2 - 4 * window));

        // One run of 3 samples ending at frames 179..=181 (the edge of gate block 3), 2 views,
        // view 1 degraded with --clean-experts: the expert sample keeps view 0 only, the gate
        // gets nothing (the block's edge).
        let mask = [1.0, 1.0, 1.0, 0.0, 1.0, 1.0];
        let (experts, gate) = run_loss_masks(&mask, &mask, 2, Some(1), 175, window, 0.3);
        assert_eq!(experts, [1.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
        assert_eq!(gate, [0.0; 6]);
        // Well inside the gate block: the gate only, every present view.
        let (experts, gate) = run_loss_masks(&mask, &mask, 2, Some(1), 200, window, 0.3);
        assert_eq!(experts, [0.0; 6]);
        assert_eq!(gate, mask);
        // Without the split, as before.
        let (experts, gate) = run_loss_masks(&mask, &mask, 2, None, 200, window, 0.0);
        assert_eq!(
            (experts.as_slice(), gate.as_slice()),
            (&mask[..], &mask[..])
        );
        // --experts-see-dropped-views: view 1 of sample 1 was delivered but dropped; its
        // expert still learns from it, the gate does not see it.
        let delivered = [1.0; 6];
        let (experts, gate) = run_loss_masks(&mask, &delivered, 2, None, 200, window, 0.0);
        assert_eq!(
            (experts.as_slice(), gate.as_slice()),
            (&delivered[..], &mask[..])
        );
    }

    /// With independent experts the experts learn from their own loss alone (their gradient
    /// is the per-view NLL's) while the gate still learns from the fused loss; with neither
    /// them nor the correctness gate the fused loss reaches the experts too.
    #[test]
    fn independent_experts_take_no_gradient_from_the_fused_loss() {
        let tc = |independent_experts: bool| TrainConfig {
            independent_experts,
            correctness_gate: false,
            ..TrainConfig::default()
        };
        let gated = net_config(Fusion::Gated);
        let independent = LossTerms::of(&gated, &tc(true));
        assert_eq!(
            independent,
            LossTerms {
                expert_weight: 1.0,
                detach_experts: true,
                gate: GateLoss::FusedNll,
            }
        );
        let per_view_alone = {
            let device = Device::default().autodiff();
            let logits = logits(&device);
            let mask = Tensor::<2>::ones([B, VIEWS], &device);
            let loss = per_view_nll(logits.clone(), mask, targets(vec![1, 3], &device));
            grad(&logits, &loss.backward())
        };
        let (experts, gate) = head_grads(independent);
        for (a, b) in experts.iter().zip(&per_view_alone) {
            assert!(
                (a - b).abs() < 1e-6,
                "expert gradient {a} vs the per-view NLL's {b}"
            );
        }
        assert!(
            gate.iter().any(|g| g.abs() > 1e-4),
            "the gate learns: {gate:?}"
        );

        let (mixed, _) = head_grads(LossTerms {
            detach_experts: false,
            ..independent
        });
        let differs = mixed
            .iter()
            .zip(&per_view_alone)
            .any(|(a, b)| (a - b).abs() > 1e-4);
        assert!(
            differs,
            "without detaching, the fused loss reaches the experts"
        );

        // The fused gate loss keeps the auxiliary weight; without gating there is no expert
        // term.
        let default = LossTerms::of(&gated, &tc(false));
        assert_eq!(default.expert_weight, TrainConfig::default().aux_weight);
        assert!(!default.detach_experts);
        assert_eq!(
            LossTerms::of(&net_config(Fusion::Concat), &tc(true)).expert_weight,
            0.0
        );

        // The correctness gate trains its experts the same independent way: their gradient is
        // the per-view NLL's alone, and the gate still learns.
        let correctness_tc = TrainConfig {
            correctness_gate: true,
            ..TrainConfig::default()
        };
        let correctness = LossTerms::of(&gated, &correctness_tc);
        assert_eq!(
            correctness,
            LossTerms {
                gate: GateLoss::Correctness,
                ..independent
            }
        );
        let (experts, gate) = head_grads(correctness);
        for (a, b) in experts.iter().zip(&per_view_alone) {
            assert!((a - b).abs() < 1e-6, "expert gradient {a} vs {b}");
        }
        assert!(gate.iter().any(|g| g.abs() > 1e-4), "{gate:?}");
        // Without gating the flag changes nothing: one classifier, its plain NLL.
        assert_eq!(
            LossTerms::of(&net_config(Fusion::Concat), &correctness_tc),
            LossTerms {
                expert_weight: 0.0,
                detach_experts: false,
                gate: GateLoss::FusedNll,
            }
        );
    }
}
