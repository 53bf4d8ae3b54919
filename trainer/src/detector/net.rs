//! The detector network in burn, its in-graph decoding to the YOLOv8 layout, target assignment
//! and loss.
//!
//! Backbone: 3x3 convolutions (zero-padded by 1), each followed by batch norm and ReLU, whose
//! strides multiply to the grid stride (8 by default: 96x160 -> 12x20 cells). Head: one 1x1
//! convolution giving per cell `tx, ty, tw, th` and one logit per class. Decoding (part of the
//! exported graph), for the cell in column `gx`, row `gy` with stride `s` and anchor `a`:
//!
//! * `cx = (2 sigmoid(tx) - 0.5 + gx) s`, `cy` likewise (YOLOv5's offsets: the centre may lie
//!   half a cell outside the cell, so neighbouring cells can predict it too);
//! * `w = a exp(tw)`, `h = a exp(th)`;
//! * class scores `sigmoid(logit)`, no objectness.
//!
//! The `[1, 4 + C, gh, gw]` map is reshaped to `[1, 4 + C, gh * gw]` (candidate `n = gy * gw +
//! gx`), which is the YOLOv8 layout `mvsa_model::detect` reads: no transpose is needed.
//!
//! Assignment: each non-difficult box is positive at the cell containing its centre and at the
//! nearer horizontal and the nearer vertical neighbour (YOLOv5), up to three cells. A cell
//! claimed by several boxes keeps the smallest box, and a centre cell beats a neighbour cell.
//! Loss per image batch: focal loss (alpha 0.25, gamma 2) on every cell's class scores, cells of
//! difficult boxes ignored for their class, plus L1 on `(2 sigmoid(t) - 0.5, tw, th)` against
//! the positives' offsets and log sizes; both sums divided by the number of positive cells.

use burn::module::{Module, Param};
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{BatchNorm, BatchNormConfig, PaddingConfig2d};
use burn::tensor::activation::{log_sigmoid, relu, sigmoid};
use burn::tensor::{Device, Tensor, TensorData};
use serde::{Deserialize, Serialize};

use super::DetectorError;
use super::map::GroundTruth;

/// Default backbone: `[out channels, stride]` of each 3x3 convolution (grid stride 8).
pub const DEFAULT_LAYERS: [[usize; 2]; 6] = [[16, 2], [32, 2], [32, 1], [64, 2], [64, 1], [64, 1]];

/// Grid stride of [`DEFAULT_LAYERS`].
pub fn default_stride() -> usize {
    DEFAULT_LAYERS.iter().map(|[_, s]| *s).product()
}

/// Focal loss parameters (RetinaNet's).
const FOCAL_ALPHA: f32 = 0.25;
/// Prior probability the class biases start at (RetinaNet's), so the first steps are not
/// swamped by the easy negatives.
const PRIOR: f64 = 0.01;

/// The network's shape; stored in `detector.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DetectorArch {
    /// Network input `[height, width]`, RGB.
    pub input: [usize; 2],
    pub classes: usize,
    /// `[out channels, stride]` of each 3x3 convolution.
    pub layers: Vec<[usize; 2]>,
    /// Box size at `tw = th = 0`, network pixels.
    pub anchor_px: f32,
}

impl DetectorArch {
    /// The default backbone for an input of `width x height` (each a multiple of the stride)
    /// and `classes` classes.
    pub fn new(width: usize, height: usize, classes: usize) -> Result<Self, DetectorError> {
        let arch = Self {
            input: [height, width],
            classes,
            layers: DEFAULT_LAYERS.to_vec(),
            anchor_px: 8.0,
        };
        arch.validate()?;
        Ok(arch)
    }

    pub fn validate(&self) -> Result<(), DetectorError> {
        let bad = |reason: String| DetectorError::Config {
            field: "architecture",
            reason,
        };
        if self.classes == 0 {
            return Err(bad("the detector needs at least one class".into()));
        }
        if self.layers.is_empty() || self.layers.iter().any(|[c, s]| *c == 0 || *s == 0) {
            return Err(bad("every layer needs positive channels and stride".into()));
        }
        let s = self.stride();
        let [h, w] = self.input;
        if h == 0 || w == 0 || h % s != 0 || w % s != 0 {
            return Err(bad(format!(
                "input {w}x{h} must be a positive multiple of the stride {s}"
            )));
        }
        if !(self.anchor_px.is_finite() && self.anchor_px > 0.0) {
            return Err(bad(format!(
                "anchor_px {} must be positive",
                self.anchor_px
            )));
        }
        Ok(())
    }

    /// Grid stride in network pixels.
    pub fn stride(&self) -> usize {
        self.layers.iter().map(|[_, s]| *s).product()
    }

    /// `[rows, columns]` of the grid.
    pub fn grid(&self) -> [usize; 2] {
        let s = self.stride();
        [self.input[0] / s, self.input[1] / s]
    }

    /// `N`, the candidates of the output.
    pub fn candidates(&self) -> usize {
        let [gh, gw] = self.grid();
        gh * gw
    }

    /// Output channels: 4 box values and one score per class.
    pub fn channels(&self) -> usize {
        4 + self.classes
    }
}

/// The detector.
#[derive(Module, Debug)]
pub struct DetectorNet {
    convs: Vec<Conv2d>,
    norms: Vec<BatchNorm>,
    head: Conv2d,
    classes: usize,
    stride: usize,
    anchor_px: f64,
}

impl DetectorNet {
    pub fn new(arch: &DetectorArch, device: &Device) -> Self {
        let mut convs = Vec::with_capacity(arch.layers.len());
        let mut norms = Vec::with_capacity(arch.layers.len());
        let mut c_in = 3;
        for &[c_out, stride] in &arch.layers {
            convs.push(
                Conv2dConfig::new([c_in, c_out], [3, 3])
                    .with_stride([stride, stride])
                    .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
                    .with_bias(false)
                    .init(device),
            );
            norms.push(BatchNormConfig::new(c_out).init(device));
            c_in = c_out;
        }
        let mut head = Conv2dConfig::new([c_in, arch.channels()], [1, 1]).init(device);
        let prior_logit = -((1.0 - PRIOR) / PRIOR).ln();
        let bias: Vec<f32> = (0..arch.channels())
            .map(|k| if k < 4 { 0.0 } else { prior_logit as f32 })
            .collect();
        head.bias = Some(Param::from_data(
            TensorData::new(bias, [arch.channels()]),
            device,
        ));
        Self {
            convs,
            norms,
            head,
            classes: arch.classes,
            stride: arch.stride(),
            anchor_px: f64::from(arch.anchor_px),
        }
    }

    /// `[b, 3, H, W]` (RGB / 255, letterboxed) -> raw head `[b, 4 + C, gh, gw]`.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let mut x = x;
        for (conv, norm) in self.convs.iter().zip(&self.norms) {
            x = relu(norm.forward(conv.forward(x)));
        }
        self.head.forward(x)
    }

    /// Raw head -> the YOLOv8 output `[b, 4 + C, gh * gw]`: boxes `cx, cy, w, h` in network
    /// pixels, then class scores in `[0, 1]`.
    pub fn decode(&self, raw: Tensor<4>) -> Tensor<3> {
        let [b, ch, gh, gw] = raw.dims();
        let device = raw.device();
        let s = self.stride as f32;
        // (g - 0.5) s per cell, x plane then y plane, so that cx = 2 s sigmoid(tx) + (gx - 0.5) s.
        let mut offsets = Vec::with_capacity(b * 2 * gh * gw);
        for _ in 0..b {
            for plane in 0..2 {
                for gy in 0..gh {
                    for gx in 0..gw {
                        let g = if plane == 0 { gx } else { gy };
                        offsets.push((g as f32 - 0.5) * s);
                    }
                }
            }
        }
        let offsets = Tensor::<4>::from_data(TensorData::new(offsets, [b, 2, gh, gw]), &device);
        let xy = sigmoid(raw.clone().narrow(1, 0, 2)).mul_scalar(2.0 * f64::from(s)) + offsets;
        let wh = raw.clone().narrow(1, 2, 2).exp().mul_scalar(self.anchor_px);
        let scores = sigmoid(raw.narrow(1, 4, ch - 4));
        Tensor::cat(vec![xy, wh, scores], 1).reshape([b, ch, gh * gw])
    }

    /// [`DetectorNet::forward`] then [`DetectorNet::decode`]: what the ONNX graph computes.
    pub fn predict(&self, x: Tensor<4>) -> Tensor<3> {
        self.decode(self.forward(x))
    }

    pub fn classes(&self) -> usize {
        self.classes
    }
}

/// Training targets of a batch, laid out like the raw head.
#[derive(Debug, Clone, PartialEq)]
pub struct Targets {
    pub batch: usize,
    pub grid: [usize; 2],
    pub classes: usize,
    /// `[b, C, gh, gw]`: 1 where the cell is positive for the class.
    pub class: Vec<f32>,
    /// `[b, C, gh, gw]`: 0 where the class is ignored at the cell (difficult boxes).
    pub class_weight: Vec<f32>,
    /// `[b, 4, gh, gw]`: offset x, offset y (cells, in `(-0.5, 1.5)`), `ln(w / a)`, `ln(h / a)`.
    pub boxes: Vec<f32>,
    /// `[b, 4, gh, gw]`: 1 at positive cells.
    pub box_weight: Vec<f32>,
    pub positives: usize,
}

/// Assigns the boxes of each image of a batch (network pixels) to grid cells.
pub fn targets(arch: &DetectorArch, images: &[Vec<GroundTruth>]) -> Targets {
    let [gh, gw] = arch.grid();
    let c = arch.classes;
    let s = arch.stride() as f32;
    let a = arch.anchor_px;
    let cells = gh * gw;
    let b = images.len();
    let mut t = Targets {
        batch: b,
        grid: [gh, gw],
        classes: c,
        class: vec![0.0; b * c * cells],
        class_weight: vec![1.0; b * c * cells],
        boxes: vec![0.0; b * 4 * cells],
        box_weight: vec![0.0; b * 4 * cells],
        positives: 0,
    };
    for (i, boxes) in images.iter().enumerate() {
        // The cell of a centre in grid units, clamped into the grid.
        let cell_of = |v: f32, n: usize| (v.floor().max(0.0) as usize).min(n - 1);
        for g in boxes.iter().filter(|g| g.difficult && g.class < c) {
            let [cx, cy] = mvsa_model::detect::centre(&g.bbox);
            let (x, y) = (cell_of(cx / s, gw), cell_of(cy / s, gh));
            t.class_weight[(i * c + g.class) * cells + y * gw + x] = 0.0;
        }
        let mut order: Vec<&GroundTruth> = boxes
            .iter()
            .filter(|g| !g.difficult && g.class < c && mvsa_model::detect::area(&g.bbox) > 0.0)
            .collect();
        // Largest first, so a smaller box overwrites a larger one at a shared cell.
        order.sort_by(|p, q| {
            mvsa_model::detect::area(&q.bbox).total_cmp(&mvsa_model::detect::area(&p.bbox))
        });
        let mut owner: Vec<Option<usize>> = vec![None; cells];
        for centre_pass in [false, true] {
            for (k, g) in order.iter().enumerate() {
                let [cx, cy] = mvsa_model::detect::centre(&g.bbox);
                let (gx, gy) = (cx / s, cy / s);
                let (x, y) = (cell_of(gx, gw), cell_of(gy, gh));
                if centre_pass {
                    owner[y * gw + x] = Some(k);
                    continue;
                }
                let (fx, fy) = (gx - x as f32, gy - y as f32);
                let nx = if fx < 0.5 {
                    x.checked_sub(1)
                } else {
                    Some(x + 1)
                };
                let ny = if fy < 0.5 {
                    y.checked_sub(1)
                } else {
                    Some(y + 1)
                };
                if let Some(nx) = nx.filter(|&v| v < gw) {
                    owner[y * gw + nx] = Some(k);
                }
                if let Some(ny) = ny.filter(|&v| v < gh) {
                    owner[ny * gw + x] = Some(k);
                }
            }
        }
        for (cell, k) in owner.iter().enumerate() {
            let Some(k) = *k else { continue };
            let g = order[k];
            let (x, y) = (cell % gw, cell / gw);
            let [cx, cy] = mvsa_model::detect::centre(&g.bbox);
            let w = (g.bbox[2] - g.bbox[0]).max(1e-3);
            let h = (g.bbox[3] - g.bbox[1]).max(1e-3);
            let values = [
                cx / s - x as f32,
                cy / s - y as f32,
                (w / a).ln(),
                (h / a).ln(),
            ];
            for (j, v) in values.into_iter().enumerate() {
                t.boxes[(i * 4 + j) * cells + cell] = v;
                t.box_weight[(i * 4 + j) * cells + cell] = 1.0;
            }
            let at = (i * c + g.class) * cells + cell;
            t.class[at] = 1.0;
            t.class_weight[at] = 1.0;
            t.positives += 1;
        }
    }
    t
}

/// The two loss terms of a batch.
#[derive(Debug, Clone)]
pub struct Loss {
    pub class: Tensor<1>,
    pub boxes: Tensor<1>,
}

impl Loss {
    pub fn total(&self) -> Tensor<1> {
        self.class.clone() + self.boxes.clone()
    }
}

/// Focal loss on the class scores and L1 on the positives' box values; see the module docs.
pub fn loss(raw: Tensor<4>, t: &Targets, device: &Device) -> Loss {
    let [b, ch, gh, gw] = raw.dims();
    let c = ch - 4;
    let norm = 1.0 / t.positives.max(1) as f64;
    let tensor = |v: &[f32], channels: usize| {
        Tensor::<4>::from_data(TensorData::new(v.to_vec(), [b, channels, gh, gw]), device)
    };
    let y = tensor(&t.class, c);
    let weight = tensor(&t.class_weight, c);
    let logits = raw.clone().narrow(1, 4, c);
    let p = sigmoid(logits.clone());
    let not_y = y.clone().neg().add_scalar(1.0);
    let ce = (y.clone() * log_sigmoid(logits.clone()) + not_y * log_sigmoid(logits.neg())).neg();
    // 1 - p_t = y + p - 2 y p; alpha_t = (1 - alpha) + y (2 alpha - 1).
    let one_minus_pt = y.clone() + p.clone() - (y.clone() * p).mul_scalar(2.0);
    let alpha_t = y
        .mul_scalar(2.0 * FOCAL_ALPHA - 1.0)
        .add_scalar(1.0 - FOCAL_ALPHA);
    let focal = alpha_t * one_minus_pt.clone() * one_minus_pt * ce * weight;
    let class = focal.sum().mul_scalar(norm);

    let xy = sigmoid(raw.clone().narrow(1, 0, 2))
        .mul_scalar(2.0)
        .sub_scalar(0.5);
    let wh = raw.narrow(1, 2, 2);
    let pred = Tensor::cat(vec![xy, wh], 1);
    let boxes = ((pred - tensor(&t.boxes, 4)).abs() * tensor(&t.box_weight, 4))
        .sum()
        .mul_scalar(norm);
    Loss { class, boxes }
}
