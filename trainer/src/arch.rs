//! Layer hyper-parameters of MVSA-Net and the tensor shapes they produce.
//!
//! The paper's layer types, counts, filter numbers and kernel shapes are kept. Its strides
//! (3x3 on four 3x9 convolutions, 2x2 on the fifth, between 4x4/3, 2x2/3 and 2x2/2 pools)
//! collapse any practical input to 1x1 before the last pool, so the strides and paddings are
//! adapted to the input resolution by [`Arch::for_input`]; see the trainer README for the
//! resulting shapes.

use serde::{Deserialize, Serialize};

/// One convolution: kernel, stride and symmetric zero padding, `[height, width]` each.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct ConvSpec {
    pub kernel: [usize; 2],
    pub stride: [usize; 2],
    pub padding: [usize; 2],
}

impl ConvSpec {
    /// Output size of one axis; `None` when the kernel does not fit.
    fn out(&self, size: [usize; 2]) -> Option<[usize; 2]> {
        let axis = |i: usize| {
            let padded = size[i] + 2 * self.padding[i];
            (padded >= self.kernel[i]).then(|| (padded - self.kernel[i]) / self.stride[i] + 1)
        };
        Some([axis(0)?, axis(1)?])
    }
}

/// One max-pool ('valid', floor): kernel and stride, `[height, width]` each.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct PoolSpec {
    pub kernel: [usize; 2],
    pub stride: [usize; 2],
}

impl PoolSpec {
    fn out(&self, size: [usize; 2]) -> Option<[usize; 2]> {
        let axis = |i: usize| {
            (size[i] >= self.kernel[i]).then(|| (size[i] - self.kernel[i]) / self.stride[i] + 1)
        };
        Some([axis(0)?, axis(1)?])
    }
}

/// Why an architecture cannot be built for an input.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ArchError {
    #[error(
        "input {height}x{width} is too small for the {stage} (it needs at least {min}x{min} there, got {got_h}x{got_w})"
    )]
    TooSmall {
        height: usize,
        width: usize,
        stage: &'static str,
        min: usize,
        got_h: usize,
        got_w: usize,
    },
}

/// All hyper-parameters of the networks; serialised into the model manifest.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Arch {
    /// Model input `[height, width]`.
    pub input: [usize; 2],
    /// 4 (RGB-D) or 3 (RGB, the no-depth ablation).
    pub in_channels: usize,
    /// Filters of every convolution (state and action branches, ConvGRU kernels).
    pub filters: usize,
    /// The five state convolutions.
    pub state_convs: [ConvSpec; 5],
    /// Pools after state convolutions 1, 3 and 5.
    pub state_pools: [PoolSpec; 3],
    /// Hidden widths of every classifier and gating MLP (two hidden layers).
    pub hidden: [usize; 2],
    /// The two time-distributed action convolutions.
    pub action_convs: [ConvSpec; 2],
    /// The time-distributed pool after them.
    pub action_pool: PoolSpec,
    /// Input convolutions of the two ConvGRU layers (the hidden convolutions are 3x3, stride 1,
    /// padding 1, so the hidden state keeps the input's size).
    pub gru_convs: [ConvSpec; 2],
    /// Negative slope of every LeakyReLU.
    pub leaky_slope: f64,
    /// Frames per action window.
    pub window: usize,
    /// Experimental (`--quality-features`): `f_n` also holds three statistics of each input
    /// channel of the view's frame (mean, mean absolute deviation, mean absolute difference of
    /// horizontal neighbours), so the classifiers and the gating see exposure and noise.
    #[serde(default)]
    pub quality_features: bool,
    /// Experimental (`--state-bn-every-conv`): batch norm after each of the state convolutions
    /// 1-4 too, not only after conv 5 (the paper's), before its LeakyReLU.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub state_bn_every_conv: bool,
}

/// Tensor shapes (per sample, channels first) that an [`Arch`] produces.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Shapes {
    /// `[channels, h, w]` after each state layer, named.
    pub state_layers: Vec<(String, [usize; 3])>,
    /// Length of the flattened state features `f_n`.
    pub state_features: usize,
    /// `[channels, h, w]` after each action layer, named.
    pub action_layers: Vec<(String, [usize; 3])>,
    /// `[channels, h, w]` of one encoded frame (the action encoder's output).
    pub encoding: [usize; 3],
    /// Length of the flattened ConvGRU features.
    pub action_features: usize,
}

const KERNEL_3X9: [usize; 2] = [3, 9];
/// Padding that keeps a 3x9 convolution's output at `ceil(size / stride)`.
const PAD_3X9: [usize; 2] = [1, 4];

/// Frame statistics per input channel with [`Arch::quality_features`].
pub const QUALITY_STATS: usize = 3;

impl Arch {
    /// The architecture for an input resolution.
    ///
    /// The rules: every convolution is zero-padded ('same'-like) instead of 'valid'; the first
    /// state convolution strides 1 below 48 rows, 2 below 180 rows and 3 (the paper's value, e.g.
    /// at 360x640) above, both ways; convolutions 2-4 stride 1; the fifth strides 2 (the
    /// paper's value) only if its input is at least 12x12; the pools are the paper's 4x4/3,
    /// 2x2/3, 2x2/2 except that the second strides 2 when its input is under 12 rows or columns.
    /// The first convolution's stride is what training cost decides: at stride 1 on 60x100 it
    /// alone costs more than the rest of the network. In the action branch the time-distributed
    /// convolutions keep the paper's 3x3/2 (padded) and pool 4x4/3; each ConvGRU input
    /// convolution strides 2 (the paper's value) only if its input is at least 12x12, else 1.
    pub fn for_input(height: usize, width: usize, in_channels: usize) -> Result<Self, ArchError> {
        Self::for_input_with(height, width, in_channels, None)
    }

    /// [`Self::for_input`], with the first state convolution's stride given (`None`: the rule
    /// above); the strides that depend on the map reaching them follow from it.
    pub fn for_input_with(
        height: usize,
        width: usize,
        in_channels: usize,
        state_conv1_stride: Option<usize>,
    ) -> Result<Self, ArchError> {
        let s1 = state_conv1_stride.unwrap_or(match height {
            0..48 => 1,
            48..180 => 2,
            _ => 3,
        });
        let conv = |stride: usize| ConvSpec {
            kernel: KERNEL_3X9,
            stride: [stride, stride],
            padding: PAD_3X9,
        };
        let pools = [
            PoolSpec {
                kernel: [4, 4],
                stride: [3, 3],
            },
            PoolSpec {
                kernel: [2, 2],
                stride: [3, 3],
            },
            PoolSpec {
                kernel: [2, 2],
                stride: [2, 2],
            },
        ];
        let td = ConvSpec {
            kernel: [3, 3],
            stride: [2, 2],
            padding: [1, 1],
        };
        let mut arch = Arch {
            input: [height, width],
            in_channels,
            filters: 32,
            state_convs: [conv(s1), conv(1), conv(1), conv(1), conv(1)],
            state_pools: pools,
            hidden: [128, 64],
            action_convs: [td, td],
            action_pool: PoolSpec {
                kernel: [4, 4],
                stride: [3, 3],
            },
            gru_convs: [td, td],
            leaky_slope: 0.01,
            window: 5,
            quality_features: false,
            state_bn_every_conv: false,
        };
        // Decide the strides that depend on the map reaching them, then check the whole thing.
        let before_pool2 = arch.state_map_before_pool2()?;
        if before_pool2[0] < 12 || before_pool2[1] < 12 {
            arch.state_pools[1].stride = [2, 2];
        }
        let before_conv5 = arch.state_map_before_conv5()?;
        if before_conv5[0] >= 12 && before_conv5[1] >= 12 {
            arch.state_convs[4] = conv(2);
        }
        let mut map = arch.encoding_map()?;
        for i in 0..2 {
            let stride = if map[0] >= 12 && map[1] >= 12 { 2 } else { 1 };
            arch.gru_convs[i].stride = [stride, stride];
            map = arch.gru_convs[i].out(map).unwrap_or(map);
        }
        arch.shapes()?;
        Ok(arch)
    }

    fn too_small(&self, stage: &'static str, min: usize, got: [usize; 2]) -> ArchError {
        ArchError::TooSmall {
            height: self.input[0],
            width: self.input[1],
            stage,
            min,
            got_h: got[0],
            got_w: got[1],
        }
    }

    fn conv(
        &self,
        spec: &ConvSpec,
        map: [usize; 2],
        stage: &'static str,
    ) -> Result<[usize; 2], ArchError> {
        spec.out(map)
            .ok_or_else(|| self.too_small(stage, spec.kernel[0].max(spec.kernel[1]), map))
    }

    fn pool(
        &self,
        spec: &PoolSpec,
        map: [usize; 2],
        stage: &'static str,
    ) -> Result<[usize; 2], ArchError> {
        spec.out(map)
            .ok_or_else(|| self.too_small(stage, spec.kernel[0].max(spec.kernel[1]), map))
    }

    fn state_map_before_pool2(&self) -> Result<[usize; 2], ArchError> {
        let mut map = self.input;
        map = self.conv(&self.state_convs[0], map, "state conv 1")?;
        map = self.pool(&self.state_pools[0], map, "state pool 1")?;
        map = self.conv(&self.state_convs[1], map, "state conv 2")?;
        self.conv(&self.state_convs[2], map, "state conv 3")
    }

    fn state_map_before_conv5(&self) -> Result<[usize; 2], ArchError> {
        let mut map = self.state_map_before_pool2()?;
        map = self.pool(&self.state_pools[1], map, "state pool 2")?;
        self.conv(&self.state_convs[3], map, "state conv 4")
    }

    fn encoding_map(&self) -> Result<[usize; 2], ArchError> {
        let mut map = self.input;
        map = self.conv(&self.action_convs[0], map, "action conv 1")?;
        map = self.conv(&self.action_convs[1], map, "action conv 2")?;
        self.pool(&self.action_pool, map, "action pool")
    }

    /// Every intermediate shape; an error if some layer gets an empty map.
    pub fn shapes(&self) -> Result<Shapes, ArchError> {
        let c = self.filters;
        let mut state_layers = Vec::new();
        let mut map = self.input;
        let push = |name: &str, map: [usize; 2], layers: &mut Vec<(String, [usize; 3])>| {
            layers.push((name.to_owned(), [c, map[0], map[1]]));
        };
        let stages: [(&'static str, Option<usize>, Option<usize>); 8] = [
            ("conv1", Some(0), None),
            ("pool1", None, Some(0)),
            ("conv2", Some(1), None),
            ("conv3", Some(2), None),
            ("pool2", None, Some(1)),
            ("conv4", Some(3), None),
            ("conv5+bn", Some(4), None),
            ("pool3", None, Some(2)),
        ];
        for (name, conv, pool) in stages {
            if let Some(i) = conv {
                map = self.conv(&self.state_convs[i], map, "state branch")?;
            }
            if let Some(i) = pool {
                map = self.pool(&self.state_pools[i], map, "state branch")?;
            }
            push(name, map, &mut state_layers);
        }
        let state_features = c * map[0] * map[1]
            + if self.quality_features {
                QUALITY_STATS * self.in_channels
            } else {
                0
            };
        let mut action_layers = Vec::new();
        let mut map = self.input;
        map = self.conv(&self.action_convs[0], map, "action branch")?;
        push("td_conv1", map, &mut action_layers);
        map = self.conv(&self.action_convs[1], map, "action branch")?;
        push("td_conv2", map, &mut action_layers);
        map = self.pool(&self.action_pool, map, "action branch")?;
        push("td_pool", map, &mut action_layers);
        let encoding = [c, map[0], map[1]];
        map = self.conv(&self.gru_convs[0], map, "action branch")?;
        push("conv_gru1", map, &mut action_layers);
        map = self.conv(&self.gru_convs[1], map, "action branch")?;
        push("conv_gru2+bn", map, &mut action_layers);
        Ok(Shapes {
            state_layers,
            state_features,
            action_layers,
            encoding,
            action_features: c * map[0] * map[1],
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_resolution_keeps_a_spatial_map() {
        let arch = Arch::for_input(60, 100, 4).unwrap();
        let s = arch.shapes().unwrap();
        assert_eq!(arch.state_convs[0].stride, [2, 2]);
        assert_eq!(arch.state_pools[1].stride, [2, 2]);
        assert_eq!(s.state_layers.last().unwrap().1, [32, 2, 4]);
        assert_eq!(s.state_features, 256);
        assert_eq!(s.encoding, [32, 4, 8]);
        assert_eq!(s.action_features, 32 * 4 * 8);
    }

    #[test]
    fn full_resolution_uses_the_papers_strides_where_they_fit() {
        let arch = Arch::for_input(360, 640, 4).unwrap();
        assert_eq!(arch.state_convs[0].stride, [3, 3]);
        assert_eq!(arch.state_pools[1].stride, [3, 3]);
        assert_eq!(arch.state_convs[4].stride, [2, 2]);
        assert_eq!(arch.gru_convs[0].stride, [2, 2]);
        let s = arch.shapes().unwrap();
        assert_eq!(s.state_layers.last().unwrap().1, [32, 3, 6]);
        assert_eq!(s.encoding, [32, 29, 53]);
        assert_eq!(s.action_features, 32 * 8 * 14);
    }

    #[test]
    fn a_given_first_stride_sets_the_strides_that_follow_from_it() {
        let arch = Arch::for_input_with(60, 100, 4, Some(1)).unwrap();
        assert_eq!(arch.state_convs[0].stride, [1, 1]);
        // pool 1 leaves 19x33, so pool 2 keeps the paper's stride 3 (6x11), conv 5 stays at 1
        assert_eq!(arch.state_pools[1].stride, [3, 3]);
        assert_eq!(arch.state_convs[4].stride, [1, 1]);
        let s = arch.shapes().unwrap();
        assert_eq!(s.state_layers.last().unwrap().1, [32, 3, 5]);
        assert_eq!(s.state_features, 32 * 3 * 5);
        assert_eq!(
            Arch::for_input_with(60, 100, 4, None).unwrap(),
            Arch::for_input(60, 100, 4).unwrap()
        );
    }

    #[test]
    fn tiny_inputs_are_refused_with_the_stage() {
        let err = Arch::for_input(8, 8, 4).unwrap_err();
        assert!(err.to_string().contains("too small"), "{err}");
        assert!(Arch::for_input(36, 60, 4).is_ok());
    }
}
