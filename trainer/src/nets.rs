//! The networks in burn: the state branch, the action branch (per-frame encoder and ConvGRU
//! temporal head) and the classifier / gating MLPs, for MVSA-Net and its ablations.
//!
//! Every forward pass uses only operations `burn-onnx` 0.22 exports (Conv, BatchNorm, MaxPool,
//! Linear, Relu, Sigmoid, Tanh, elementwise math, Slice, Concat, Reshape): LeakyReLU is written
//! as `a*x + (1-a)*relu(x)`, the ConvGRU cell by hand, and the networks output logits; softmax,
//! gating weights and argmax are `mvsa_model::decision`.

use burn::module::Module;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::pool::{MaxPool2d, MaxPool2dConfig};
use burn::nn::{BatchNorm, BatchNormConfig, Linear, LinearConfig, PaddingConfig2d};
use burn::tensor::activation::{relu, sigmoid, tanh};
use burn::tensor::{Device, Tensor};

use crate::arch::{Arch, ConvSpec, PoolSpec};

/// How the views' outputs are combined.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum Fusion {
    /// One classifier per view, weighted by a gating network (MVSA-Net).
    Gated,
    /// One classifier over the concatenated features of all views (the no-gating ablation, and
    /// single-view SA-Net with one view).
    Concat,
}

/// What to build: sizes from the domain, structure from the variant.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct NetConfig {
    pub arch: Arch,
    pub views: usize,
    /// Classes of each state variable, in spec order.
    pub state_classes: Vec<usize>,
    pub action_classes: usize,
    pub fusion: Fusion,
    /// Whether the action branch sees the state features of frame t.
    pub state_to_action: bool,
    /// Experimental (`--per-variable-gating`): the state gating network has one softmax head
    /// per state variable instead of one shared by all. Not exportable yet: the exported
    /// graphs and the fusion server have one state gate.
    #[serde(default)]
    pub gate_per_variable: bool,
}

impl NetConfig {
    /// Length of the logits' view axis: `views` with gating, 1 without.
    pub fn logit_views(&self) -> usize {
        match self.fusion {
            Fusion::Gated => self.views,
            Fusion::Concat => 1,
        }
    }

    pub fn has_gating(&self) -> bool {
        self.fusion == Fusion::Gated
    }
}

fn leaky(x: Tensor<4>, slope: f64) -> Tensor<4> {
    relu(x.clone()).mul_scalar(1.0 - slope) + x.mul_scalar(slope)
}

fn leaky2(x: Tensor<2>, slope: f64) -> Tensor<2> {
    relu(x.clone()).mul_scalar(1.0 - slope) + x.mul_scalar(slope)
}

fn conv(spec: &ConvSpec, channels: [usize; 2], bias: bool, device: &Device) -> Conv2d {
    let [ph, pw] = spec.padding;
    Conv2dConfig::new(channels, spec.kernel)
        .with_stride(spec.stride)
        .with_padding(PaddingConfig2d::Explicit(ph, pw, ph, pw))
        .with_bias(bias)
        .init(device)
}

fn pool(spec: &PoolSpec) -> MaxPool2d {
    MaxPool2dConfig::new(spec.kernel)
        .with_strides(spec.stride)
        .init()
}

/// Flattens `[b, c, h, w]` to `[b, c*h*w]`.
fn flatten(x: Tensor<4>) -> Tensor<2> {
    let [b, c, h, w] = x.dims();
    x.reshape([b, c * h * w])
}

/// Two hidden layers (Linear, BatchNorm, LeakyReLU) and one linear head per output.
#[derive(Module, Debug)]
pub struct Mlp {
    fc1: Linear,
    bn1: BatchNorm,
    fc2: Linear,
    bn2: BatchNorm,
    heads: Vec<Linear>,
    slope: f64,
}

impl Mlp {
    pub fn new(
        input: usize,
        hidden: [usize; 2],
        outputs: &[usize],
        slope: f64,
        device: &Device,
    ) -> Self {
        Self {
            fc1: LinearConfig::new(input, hidden[0]).init(device),
            bn1: BatchNormConfig::new(hidden[0]).init(device),
            fc2: LinearConfig::new(hidden[0], hidden[1]).init(device),
            bn2: BatchNormConfig::new(hidden[1]).init(device),
            heads: outputs
                .iter()
                .map(|&n| LinearConfig::new(hidden[1], n).init(device))
                .collect(),
            slope,
        }
    }

    fn batch_norms_mut(&mut self) -> [&mut BatchNorm; 2] {
        [&mut self.bn1, &mut self.bn2]
    }

    /// Logits of every head, `[b, classes]` each.
    pub fn forward(&self, x: Tensor<2>) -> Vec<Tensor<2>> {
        let x = leaky2(self.bn1.forward(self.fc1.forward(x)), self.slope);
        let x = leaky2(self.bn2.forward(self.fc2.forward(x)), self.slope);
        self.heads.iter().map(|h| h.forward(x.clone())).collect()
    }
}

/// The state branch of one view: five 3x9 convolutions, three pools, batch norm after conv 5.
#[derive(Module, Debug)]
pub struct StateBranch {
    convs: Vec<Conv2d>,
    pools: Vec<MaxPool2d>,
    bn: BatchNorm,
    /// After convolutions 1-4 with [`Arch::state_bn_every_conv`]; empty otherwise.
    bns: Vec<BatchNorm>,
    slope: f64,
    quality: bool,
}

impl StateBranch {
    pub fn new(arch: &Arch, device: &Device) -> Self {
        let f = arch.filters;
        let convs = arch
            .state_convs
            .iter()
            .enumerate()
            .map(|(i, spec)| {
                conv(
                    spec,
                    [if i == 0 { arch.in_channels } else { f }, f],
                    true,
                    device,
                )
            })
            .collect();
        Self {
            convs,
            pools: arch.state_pools.iter().map(pool).collect(),
            bn: BatchNormConfig::new(f).init(device),
            bns: if arch.state_bn_every_conv {
                (0..4)
                    .map(|_| BatchNormConfig::new(f).init(device))
                    .collect()
            } else {
                Vec::new()
            },
            slope: arch.leaky_slope,
            quality: arch.quality_features,
        }
    }

    /// Convolution `i` (0-based, 0-3), then its batch norm if there is one.
    fn conv_bn(&self, i: usize, x: Tensor<4>) -> Tensor<4> {
        let x = self.convs[i].forward(x);
        match self.bns.get(i) {
            Some(bn) => bn.forward(x),
            None => x,
        }
    }

    /// `[b, in_channels, H, W]` -> flattened features `f_n`, `[b, state_features]`.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<2> {
        let s = self.slope;
        let input = x.clone();
        let x = self.pools[0].forward(leaky(self.conv_bn(0, x), s));
        let x = leaky(self.conv_bn(1, x), s);
        let x = self.pools[1].forward(leaky(self.conv_bn(2, x), s));
        let x = leaky(self.conv_bn(3, x), s);
        let x = self.bn.forward(self.convs[4].forward(x));
        let f = flatten(self.pools[2].forward(leaky(x, s)));
        if self.quality {
            Tensor::cat(vec![f, frame_quality(input)], 1)
        } else {
            f
        }
    }
}

/// Per channel of `[b, c, h, w]`: mean, mean absolute deviation and mean absolute difference of
/// horizontal neighbours, `[b, 3c]` (sums, not means, because `mean_dim` does not export).
fn frame_quality(x: Tensor<4>) -> Tensor<2> {
    let [b, c, h, w] = x.dims();
    let mean_hw = |t: Tensor<4>, n: usize| t.sum_dim(3).sum_dim(2).mul_scalar(1.0 / n as f64);
    let mean = mean_hw(x.clone(), h * w);
    let mad = mean_hw((x.clone() - mean.clone()).abs(), h * w);
    let w1 = w.saturating_sub(1).max(1);
    let diff = x.clone().narrow(3, 1, w1) - x.narrow(3, 0, w1);
    let hf = mean_hw(diff.abs(), h * w1);
    Tensor::cat(vec![mean, mad, hf], 1).reshape([b, crate::arch::QUALITY_STATS * c])
}

/// `mask[:, n]` as `[b, 1]`, to zero an absent view's features.
fn view_column(mask: &Tensor<2>, n: usize) -> Tensor<2> {
    mask.clone().narrow(1, n, 1)
}

/// Per-view `[b, classes]` logits stacked into `[b, views, classes]`.
fn stack_views(per_view: Vec<Tensor<2>>) -> Tensor<3> {
    let stacked: Vec<Tensor<3>> = per_view
        .into_iter()
        .map(|t| {
            let [b, c] = t.dims();
            t.reshape([b, 1, c])
        })
        .collect();
    Tensor::cat(stacked, 1)
}

/// What the state network computes for a batch.
#[derive(Debug, Clone)]
pub struct StateOut {
    /// `f_n` per view, `[b, state_features]`.
    pub features: Vec<Tensor<2>>,
    /// Per state variable, `[b, logit_views, classes]`.
    pub logits: Vec<Tensor<3>>,
    /// `[b, views]` with gating (the head shared by every state variable).
    pub gating: Option<Tensor<2>>,
    /// With per-variable gating: one `[b, views]` per state variable (and `gating` is the first).
    pub gating_per_variable: Vec<Tensor<2>>,
}

impl StateOut {
    /// The gating logits that weight state variable `k`'s views.
    pub fn gate(&self, k: usize) -> Option<Tensor<2>> {
        self.gating_per_variable
            .get(k)
            .cloned()
            .or_else(|| self.gating.clone())
    }
}

/// The state side: one branch per view, classifiers, gating.
#[derive(Module, Debug)]
pub struct StateNet {
    branches: Vec<StateBranch>,
    classifiers: Vec<Mlp>,
    gating: Option<Mlp>,
}

impl StateNet {
    pub fn new(cfg: &NetConfig, device: &Device) -> Self {
        let arch = &cfg.arch;
        let features = arch.shapes().map(|s| s.state_features).unwrap_or(0);
        let branches = (0..cfg.views)
            .map(|_| StateBranch::new(arch, device))
            .collect();
        let (classifiers, gating) = match cfg.fusion {
            Fusion::Gated => (
                (0..cfg.views)
                    .map(|_| {
                        Mlp::new(
                            features,
                            arch.hidden,
                            &cfg.state_classes,
                            arch.leaky_slope,
                            device,
                        )
                    })
                    .collect(),
                Some(Mlp::new(
                    features * cfg.views,
                    arch.hidden,
                    &vec![
                        cfg.views;
                        if cfg.gate_per_variable {
                            cfg.state_classes.len()
                        } else {
                            1
                        }
                    ],
                    arch.leaky_slope,
                    device,
                )),
            ),
            Fusion::Concat => (
                vec![Mlp::new(
                    features * cfg.views,
                    arch.hidden,
                    &cfg.state_classes,
                    arch.leaky_slope,
                    device,
                )],
                None,
            ),
        };
        Self {
            branches,
            classifiers,
            gating,
        }
    }

    /// `frames[n]`: `[b, in_channels, H, W]` of view n; `mask`: `[b, views]`, 1 present, 0 absent.
    pub fn forward(&self, frames: Vec<Tensor<4>>, mask: Tensor<2>) -> StateOut {
        let views = frames.len();
        self.forward_with_extras(frames, mask, vec![None; views]).0
    }

    /// The views whose classifier reads that view's features alone, so that a frame of that
    /// view without the others can train it: every view with gating (its expert), the one view
    /// of a single-view network; none for a multi-view network without gating.
    pub fn single_view_classifiers(&self) -> Vec<usize> {
        match (&self.gating, self.branches.len()) {
            (Some(_), n) => (0..n).collect(),
            (None, 1) => vec![0],
            (None, _) => Vec::new(),
        }
    }

    /// [`Self::forward`], plus `extras[n]`: more frames of view n alone, `[e_n, C, H, W]`, for
    /// training its classifier (the views of [`Self::single_view_classifiers`]; others must be
    /// `None`). Each view's state branch and classifier run once on its frames and extras
    /// together, so their batch norms normalise both with one batch's statistics; the gating and
    /// the outputs see only `frames`. Returns, per view, its classifier's logits on the extras,
    /// one `[e_n, classes]` per state variable.
    pub fn forward_with_extras(
        &self,
        frames: Vec<Tensor<4>>,
        mask: Tensor<2>,
        extras: Vec<Option<Tensor<4>>>,
    ) -> (StateOut, Vec<Option<Vec<Tensor<2>>>>) {
        let b = frames.first().map(|f| f.dims()[0]).unwrap_or(0);
        let mut extras: Vec<Option<Tensor<4>>> = extras;
        extras.resize(frames.len(), None);
        // Per view: the main rows' features, and the extras' (if any).
        let (features, extra_features): (Vec<Tensor<2>>, Vec<Option<Tensor<2>>>) = self
            .branches
            .iter()
            .zip(frames)
            .zip(extras)
            .map(|((branch, x), extra)| match extra {
                Some(e) => {
                    let n = e.dims()[0];
                    let f = branch.forward(Tensor::cat(vec![x, e], 0));
                    (f.clone().narrow(0, 0, b), Some(f.narrow(0, b, n)))
                }
                None => (branch.forward(x), None),
            })
            .collect();
        self.heads(features, extra_features, mask)
    }

    /// View n's state features `f_n` for frames `[b, C, H, W]` of that view ([`Self::forward`]'s
    /// `features[n]`).
    pub fn encode_view(&self, n: usize, x: Tensor<4>) -> Tensor<2> {
        self.branches[n].forward(x)
    }

    /// [`Self::forward`] from the views' features ([`Self::encode_view`]): the classifiers and
    /// the gating.
    pub fn forward_features(&self, features: Vec<Tensor<2>>, mask: Tensor<2>) -> StateOut {
        let views = features.len();
        self.heads(features, vec![None; views], mask).0
    }

    /// The classifiers and gating of [`Self::forward_with_extras`] over the views' features and
    /// the extras' features.
    fn heads(
        &self,
        features: Vec<Tensor<2>>,
        extra_features: Vec<Option<Tensor<2>>>,
        mask: Tensor<2>,
    ) -> (StateOut, Vec<Option<Vec<Tensor<2>>>>) {
        let b = features.first().map(|f| f.dims()[0]).unwrap_or(0);
        // A classifier over `main` rows and, when `extra` is there, the extra rows in the same
        // batch: (the main rows' heads, the extra rows' heads).
        let classify = |c: &Mlp, main: Tensor<2>, extra: Option<Tensor<2>>| match extra {
            Some(e) => {
                let n = e.dims()[0];
                let heads = c.forward(Tensor::cat(vec![main, e], 0));
                let extra = heads.iter().map(|h| h.clone().narrow(0, b, n)).collect();
                let main = heads.into_iter().map(|h| h.narrow(0, 0, b)).collect();
                (main, Some(extra))
            }
            None => (c.forward(main), None),
        };
        let masked = || {
            let cols: Vec<Tensor<2>> = features
                .iter()
                .enumerate()
                .map(|(n, f)| f.clone() * view_column(&mask, n))
                .collect();
            Tensor::cat(cols, 1)
        };
        let mut extra_logits = vec![None; features.len()];
        let (logits, gates) = match &self.gating {
            Some(gating) => {
                let per_view: Vec<Vec<Tensor<2>>> = self
                    .classifiers
                    .iter()
                    .zip(&features)
                    .zip(extra_features)
                    .zip(&mut extra_logits)
                    .map(|(((c, f), e), out)| {
                        let (main, extra) = classify(c, f.clone(), e);
                        *out = extra;
                        main
                    })
                    .collect();
                let vars = per_view.first().map(Vec::len).unwrap_or(0);
                let logits = (0..vars)
                    .map(|v| stack_views(per_view.iter().map(|heads| heads[v].clone()).collect()))
                    .collect();
                (logits, gating.forward(masked()))
            }
            None => {
                // Only a single-view network's classifier reads one view's features alone.
                let extra = match extra_features.into_iter().next() {
                    Some(e) if features.len() == 1 => e,
                    _ => None,
                };
                let (heads, extra) = classify(&self.classifiers[0], masked(), extra);
                if let Some(slot) = extra_logits.first_mut() {
                    *slot = extra;
                }
                (
                    heads.into_iter().map(|h| stack_views(vec![h])).collect(),
                    Vec::new(),
                )
            }
        };
        (
            StateOut {
                features,
                gating: gates.first().cloned(),
                gating_per_variable: if gates.len() > 1 { gates } else { Vec::new() },
                logits,
            },
            extra_logits,
        )
    }
}

/// The per-frame part of one view's action branch: two time-distributed 3x3/2 convolutions and
/// a 4x4/3 max-pool. Run once per frame; its output is what the server caches.
#[derive(Module, Debug)]
pub struct FrameEncoder {
    conv1: Conv2d,
    conv2: Conv2d,
    pool: MaxPool2d,
    slope: f64,
}

impl FrameEncoder {
    pub fn new(arch: &Arch, device: &Device) -> Self {
        let f = arch.filters;
        Self {
            conv1: conv(&arch.action_convs[0], [arch.in_channels, f], true, device),
            conv2: conv(&arch.action_convs[1], [f, f], true, device),
            pool: pool(&arch.action_pool),
            slope: arch.leaky_slope,
        }
    }

    /// `[b, in_channels, H, W]` -> encoding `[b, filters, h, w]`.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let x = leaky(self.conv1.forward(x), self.slope);
        let x = leaky(self.conv2.forward(x), self.slope);
        self.pool.forward(x)
    }
}

/// A convolutional GRU layer, as in the public SA-Net code: the input convolution carries the
/// stride, the hidden convolution is 3x3 stride 1 padded; `r, z = sigmoid(Wx + Uh)`,
/// `n = tanh(W_n x + r * (U_n h))`, `h' = z*h + (1-z)*n`, the hidden state starts at zero.
#[derive(Module, Debug)]
pub struct ConvGru {
    input: Conv2d,
    hidden: Conv2d,
    channels: usize,
}

impl ConvGru {
    pub fn new(spec: &ConvSpec, channels: usize, device: &Device) -> Self {
        let hidden_spec = ConvSpec {
            kernel: [3, 3],
            stride: [1, 1],
            padding: [1, 1],
        };
        Self {
            input: conv(spec, [channels, 3 * channels], true, device),
            hidden: conv(&hidden_spec, [channels, 3 * channels], true, device),
            channels,
        }
    }

    /// Runs over a sequence of `[b, c, h, w]` maps and returns every hidden state.
    pub fn forward(&self, xs: Vec<Tensor<4>>) -> Vec<Tensor<4>> {
        let c = self.channels;
        let mut h: Option<Tensor<4>> = None;
        let mut out = Vec::with_capacity(xs.len());
        for x in xs {
            let wx = self.input.forward(x);
            let uh = match &h {
                Some(h) => self.hidden.forward(h.clone()),
                // U·0 is the bias alone; a zero map keeps the exported graph one shape.
                None => self.hidden.forward(wx.zeros_like().narrow(1, 0, c)),
            };
            let r = sigmoid(wx.clone().narrow(1, 0, c) + uh.clone().narrow(1, 0, c));
            let z = sigmoid(wx.clone().narrow(1, c, c) + uh.clone().narrow(1, c, c));
            let n = tanh(wx.narrow(1, 2 * c, c) + r * uh.narrow(1, 2 * c, c));
            let one_minus_z = z.clone().neg().add_scalar(1.0);
            let next = match &h {
                Some(h) => z * h.clone() + one_minus_z * n,
                None => one_minus_z * n,
            };
            out.push(next.clone());
            h = Some(next);
        }
        out
    }
}

/// The temporal part of one view's action branch: two ConvGRU layers over the window's
/// encodings, batch norm, flattened.
#[derive(Module, Debug)]
pub struct TemporalHead {
    gru1: ConvGru,
    gru2: ConvGru,
    bn: BatchNorm,
}

impl TemporalHead {
    pub fn new(arch: &Arch, device: &Device) -> Self {
        Self {
            gru1: ConvGru::new(&arch.gru_convs[0], arch.filters, device),
            gru2: ConvGru::new(&arch.gru_convs[1], arch.filters, device),
            bn: BatchNormConfig::new(arch.filters).init(device),
        }
    }

    /// `encodings[k]`: frame `t-window+1+k`, `[b, c, h, w]` -> `[b, action_features]`.
    pub fn forward(&self, encodings: Vec<Tensor<4>>) -> Tensor<2> {
        let h1 = self.gru1.forward(encodings);
        let h2 = self.gru2.forward(h1);
        let last = h2.into_iter().last();
        match last {
            Some(h) => flatten(self.bn.forward(h)),
            None => Tensor::zeros([0, 0], &self.bn.gamma.val().device()),
        }
    }
}

/// What the action head computes for a batch.
#[derive(Debug, Clone)]
pub struct ActionOut {
    /// `[b, logit_views, action_classes]`.
    pub logits: Tensor<3>,
    /// `[b, views]` with gating.
    pub gating: Option<Tensor<2>>,
}

/// The action side: per-view frame encoders and the action head.
#[derive(Module, Debug)]
pub struct ActionNet {
    pub encoders: Vec<FrameEncoder>,
    pub head: ActionHead,
}

/// The temporal part of the action side: per-view ConvGRU heads, classifiers, gating.
#[derive(Module, Debug)]
pub struct ActionHead {
    temporal: Vec<TemporalHead>,
    classifiers: Vec<Mlp>,
    gating: Option<Mlp>,
    state_to_action: bool,
}

impl ActionNet {
    pub fn new(cfg: &NetConfig, device: &Device) -> Self {
        let arch = &cfg.arch;
        let shapes = arch.shapes().ok();
        let action = shapes.as_ref().map(|s| s.action_features).unwrap_or(0);
        let state = shapes.as_ref().map(|s| s.state_features).unwrap_or(0);
        let per_view = action + if cfg.state_to_action { state } else { 0 };
        let slope = arch.leaky_slope;
        let classes = [cfg.action_classes];
        let (classifiers, gating) = match cfg.fusion {
            Fusion::Gated => (
                (0..cfg.views)
                    .map(|_| Mlp::new(per_view, arch.hidden, &classes, slope, device))
                    .collect(),
                Some(Mlp::new(
                    per_view * cfg.views,
                    arch.hidden,
                    &[cfg.views],
                    slope,
                    device,
                )),
            ),
            Fusion::Concat => (
                vec![Mlp::new(
                    per_view * cfg.views,
                    arch.hidden,
                    &classes,
                    slope,
                    device,
                )],
                None,
            ),
        };
        Self {
            encoders: (0..cfg.views)
                .map(|_| FrameEncoder::new(arch, device))
                .collect(),
            head: ActionHead {
                temporal: (0..cfg.views)
                    .map(|_| TemporalHead::new(arch, device))
                    .collect(),
                classifiers,
                gating,
                state_to_action: cfg.state_to_action,
            },
        }
    }

    /// Encodes one frame per view.
    pub fn encode(&self, frames: Vec<Tensor<4>>) -> Vec<Tensor<4>> {
        encode(&self.encoders, frames)
    }

    /// View n's per-frame encodings of frames `[b, C, H, W]` of that view ([`Self::encode`]'s
    /// `[n]`).
    pub fn encode_view(&self, n: usize, x: Tensor<4>) -> Tensor<4> {
        self.encoders[n].forward(x)
    }

    /// View n's temporal head over its window of encodings (`window[k]`: position k,
    /// `[b, c, h, w]`): `[b, action_features]`.
    pub fn temporal(&self, n: usize, window: Vec<Tensor<4>>) -> Tensor<2> {
        self.head.temporal[n].forward(window)
    }

    /// See [`ActionHead::fuse`].
    pub fn fuse(
        &self,
        temporal: Vec<Tensor<2>>,
        state_features: Vec<Tensor<2>>,
        mask: Tensor<2>,
    ) -> ActionOut {
        self.head.fuse(temporal, state_features, mask)
    }

    /// See [`ActionHead::forward`].
    pub fn head(
        &self,
        windows: Vec<Vec<Tensor<4>>>,
        state_features: Vec<Tensor<2>>,
        mask: Tensor<2>,
    ) -> ActionOut {
        self.head.forward(windows, state_features, mask)
    }
}

/// Encodes one frame per view with that view's encoder.
pub fn encode(encoders: &[FrameEncoder], frames: Vec<Tensor<4>>) -> Vec<Tensor<4>> {
    encoders
        .iter()
        .zip(frames)
        .map(|(e, x)| e.forward(x))
        .collect()
}

impl ActionHead {
    /// `windows[n][k]`: encoding of view n at window position k, `[b, c, h, w]`;
    /// `state_features[n]`: `f_n` of frame t (empty without the state -> action connection);
    /// `mask`: `[b, views]`.
    pub fn forward(
        &self,
        windows: Vec<Vec<Tensor<4>>>,
        state_features: Vec<Tensor<2>>,
        mask: Tensor<2>,
    ) -> ActionOut {
        let temporal = self
            .temporal
            .iter()
            .zip(windows)
            .map(|(t, w)| t.forward(w))
            .collect();
        self.fuse(temporal, state_features, mask)
    }

    /// The classifiers and gating over each view's temporal output (`temporal[n]`:
    /// `[b, action_features]`), joined to its state features with the state -> action
    /// connection.
    pub fn fuse(
        &self,
        temporal: Vec<Tensor<2>>,
        state_features: Vec<Tensor<2>>,
        mask: Tensor<2>,
    ) -> ActionOut {
        let mut state_features = state_features.into_iter();
        let per_view: Vec<Tensor<2>> = temporal
            .into_iter()
            .map(|a| match (self.state_to_action, state_features.next()) {
                (true, Some(f)) => Tensor::cat(vec![a, f], 1),
                _ => a,
            })
            .collect();
        let masked = || {
            let cols: Vec<Tensor<2>> = per_view
                .iter()
                .enumerate()
                .map(|(n, f)| f.clone() * view_column(&mask, n))
                .collect();
            Tensor::cat(cols, 1)
        };
        match &self.gating {
            Some(gating) => {
                let logits = self
                    .classifiers
                    .iter()
                    .zip(&per_view)
                    .filter_map(|(c, f)| c.forward(f.clone()).into_iter().next())
                    .collect();
                ActionOut {
                    logits: stack_views(logits),
                    gating: gating.forward(masked()).into_iter().next(),
                }
            }
            None => ActionOut {
                logits: stack_views(self.classifiers[0].forward(masked())),
                gating: None,
            },
        }
    }
}

/// The whole network of one variant.
#[derive(Module, Debug)]
pub struct MvsaNet {
    pub state: StateNet,
    pub action: ActionNet,
}

impl MvsaNet {
    pub fn new(cfg: &NetConfig, device: &Device) -> Self {
        Self {
            state: StateNet::new(cfg, device),
            action: ActionNet::new(cfg, device),
        }
    }

    /// Every batch norm of the network: the state branches', the temporal heads' and the
    /// classifiers' and gates' hidden layers.
    pub fn batch_norms_mut(&mut self) -> Vec<&mut BatchNorm> {
        let mlps = Mlp::batch_norms_mut;
        let state = &mut self.state;
        let head = &mut self.action.head;
        let mut all: Vec<&mut BatchNorm> = state
            .branches
            .iter_mut()
            .flat_map(|b| std::iter::once(&mut b.bn).chain(b.bns.iter_mut()))
            .collect();
        all.extend(state.classifiers.iter_mut().flat_map(mlps));
        all.extend(state.gating.iter_mut().flat_map(mlps));
        all.extend(head.temporal.iter_mut().map(|t| &mut t.bn));
        all.extend(head.classifiers.iter_mut().flat_map(mlps));
        all.extend(head.gating.iter_mut().flat_map(mlps));
        all
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::arch::QUALITY_STATS;
    use burn::tensor::TensorData;

    fn small(gate_per_variable: bool, quality_features: bool) -> NetConfig {
        let mut arch = Arch::for_input(36, 60, 4).unwrap();
        arch.quality_features = quality_features;
        NetConfig {
            arch,
            views: 2,
            state_classes: vec![3, 4, 2],
            action_classes: 4,
            fusion: Fusion::Gated,
            state_to_action: true,
            gate_per_variable,
        }
    }

    fn frames(b: usize, value: impl Fn(usize) -> f32) -> Vec<Tensor<4>> {
        let n = b * 4 * 36 * 60;
        (0..2)
            .map(|_| {
                let data: Vec<f32> = (0..n).map(&value).collect();
                Tensor::from_data(TensorData::new(data, [b, 4, 36, 60]), &Device::default())
            })
            .collect()
    }

    fn values(t: Tensor<2>) -> Vec<f32> {
        t.into_data().try_to_vec::<f32>().unwrap()
    }

    /// In evaluation mode (running statistics) a frame's outputs do not depend on its batch:
    /// the extras leave the main rows' logits as they were, and their own logits are what the
    /// classifier gives them as main rows. Gated networks take extras for every view, a
    /// single-view network for its view, a multi-view one without gating for none.
    #[test]
    fn extra_state_frames_are_classified_by_their_views_classifier() {
        let cfg = small(false, true);
        let net = MvsaNet::new(&cfg, &Device::default());
        assert_eq!(net.state.single_view_classifiers(), vec![0, 1]);
        let main = frames(3, |i| ((i * 7919) % 101) as f32 / 101.0);
        let extra = frames(2, |i| ((i * 104_729) % 97) as f32 / 97.0);
        let mask = Tensor::<2>::ones([3, 2], &Device::default());
        let plain = net.state.forward(main.clone(), mask.clone());
        let (with, extra_logits) =
            net.state
                .forward_with_extras(main, mask, vec![None, Some(extra[1].clone())]);
        let close = |a: &[f32], b: &[f32]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-4);
        for (a, b) in plain.logits.iter().zip(&with.logits) {
            let flat = |t: &Tensor<3>| t.clone().into_data().try_to_vec::<f32>().unwrap();
            assert!(
                close(&flat(a), &flat(b)),
                "the extras changed the main rows"
            );
        }
        assert!(extra_logits[0].is_none());
        let heads = extra_logits[1].as_ref().unwrap();
        assert_eq!(heads.len(), 3);
        let alone = net
            .state
            .forward(extra.clone(), Tensor::ones([2, 2], &Device::default()));
        for (k, h) in heads.iter().enumerate() {
            assert_eq!(h.dims(), [2, cfg.state_classes[k]]);
            // View 1's row of the logits' view axis.
            let expected = alone.logits[k]
                .clone()
                .narrow(1, 1, 1)
                .reshape([2, cfg.state_classes[k]]);
            let (got, expected) = (values(h.clone()), values(expected));
            assert!(close(&got, &expected), "{got:?} against {expected:?}");
        }

        let single = NetConfig {
            views: 1,
            fusion: Fusion::Concat,
            ..cfg.clone()
        };
        let net = MvsaNet::new(&single, &Device::default());
        assert_eq!(net.state.single_view_classifiers(), vec![0]);
        let no_gating = NetConfig {
            fusion: Fusion::Concat,
            ..cfg
        };
        let net = MvsaNet::new(&no_gating, &Device::default());
        assert!(net.state.single_view_classifiers().is_empty());
    }

    #[test]
    fn per_variable_gating_gives_each_state_variable_its_gate() {
        let device = Device::default();
        let mask = Tensor::<2>::ones([2, 2], &device);
        let x = frames(2, |i| (i % 7) as f32 / 7.0);
        let shared = StateNet::new(&small(false, false), &device).forward(x.clone(), mask.clone());
        assert!(shared.gating_per_variable.is_empty());
        assert!(shared.gate(2).is_some());
        let per = StateNet::new(&small(true, false), &device).forward(x, mask);
        assert_eq!(per.gating_per_variable.len(), 3);
        let gates: Vec<Vec<f32>> = (0..3)
            .map(|k| {
                per.gate(k)
                    .unwrap()
                    .into_data()
                    .try_to_vec::<f32>()
                    .unwrap()
            })
            .collect();
        assert!(gates.iter().all(|g| g.len() == 4));
        assert_ne!(gates[0], gates[1], "separate heads, separate weights");
    }

    #[test]
    fn batch_norm_after_every_state_convolution_keeps_the_features_shape() {
        let device = Device::default();
        let mask = Tensor::<2>::ones([2, 2], &device);
        let x = frames(2, |i| (i % 5) as f32 / 5.0);
        let mut cfg = small(false, false);
        let plain = StateNet::new(&cfg, &device).forward(x.clone(), mask.clone());
        cfg.arch.state_bn_every_conv = true;
        let mut net = MvsaNet::new(&cfg, &device);
        let before = MvsaNet::new(&small(false, false), &device)
            .batch_norms_mut()
            .len();
        assert_eq!(
            net.batch_norms_mut().len(),
            before + 2 * 4,
            "4 more per view"
        );
        let with = net.state.forward(x, mask);
        assert_eq!(with.features[0].dims(), plain.features[0].dims());
    }

    #[test]
    fn quality_features_measure_exposure_and_noise() {
        let arch = small(false, true).arch;
        let features = arch.shapes().unwrap().state_features;
        let plain = small(false, false).arch.shapes().unwrap().state_features;
        assert_eq!(features, plain + QUALITY_STATS * 4);
        // A flat frame at 0.9: mean 0.9, no deviation, no neighbour difference.
        let q = frame_quality(frames(1, |_| 0.9).remove(0));
        let q: Vec<f32> = q.into_data().try_to_vec::<f32>().unwrap();
        assert_eq!(q.len(), QUALITY_STATS * 4);
        assert!(q[..4].iter().all(|m| (m - 0.9).abs() < 1e-5), "{q:?}");
        assert!(q[4..].iter().all(|v| v.abs() < 1e-5), "{q:?}");
        // Alternating columns 0 / 1: mean 0.5, deviation 0.5, neighbour difference 1.
        let q = frame_quality(frames(1, |i| (i % 2) as f32).remove(0));
        let q: Vec<f32> = q.into_data().try_to_vec::<f32>().unwrap();
        let near = |a: f32, b: f32| (a - b).abs() < 1e-5;
        assert!(q[..4].iter().all(|&m| near(m, 0.5)), "{q:?}");
        assert!(q[4..8].iter().all(|&v| near(v, 0.5)), "{q:?}");
        assert!(q[8..].iter().all(|&v| near(v, 1.0)), "{q:?}");
    }
}
