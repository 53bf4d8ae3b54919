//! From a domain spec and a variant (MVSA-Net or one of the paper's baselines and ablations) to
//! the network configuration, the views it consumes and its preprocessing.

use mvsa_domain::DomainSpec;
use mvsa_model::manifest::{Preprocessing, Variant};

use crate::arch::{Arch, ArchError};
use crate::nets::{Fusion, NetConfig};

/// Why a variant cannot be built for a domain.
#[derive(Debug, thiserror::Error)]
pub enum VariantError {
    #[error(
        "unknown variant {0:?}; use mvsa, no_gating, no_depth, no_state_action or single_view:<view>"
    )]
    Unknown(String),
    #[error("view {view:?} is not a view of domain {domain:?} (views: {known})")]
    NoSuchView {
        view: String,
        domain: String,
        known: String,
    },
    #[error(transparent)]
    Arch(#[from] ArchError),
}

/// Parses `mvsa`, `no_gating`, `no_depth`, `no_state_action` or `single_view:<view>`.
pub fn parse_variant(text: &str) -> Result<Variant, VariantError> {
    Ok(match text {
        "mvsa" => Variant::Mvsa,
        "no_gating" => Variant::NoGating,
        "no_depth" => Variant::NoDepth,
        "no_state_action" => Variant::NoStateAction,
        other => match other.strip_prefix("single_view:") {
            Some(view) if !view.is_empty() => Variant::SingleView {
                view: view.to_owned(),
            },
            _ => return Err(VariantError::Unknown(other.to_owned())),
        },
    })
}

/// Every variant the paper's evaluation has for `spec` (`evaluate --variants all`): MVSA-Net,
/// each single view, then the ablations.
pub fn all_variants(spec: &DomainSpec) -> Vec<Variant> {
    let mut v = vec![Variant::Mvsa];
    v.extend(spec.views.iter().map(|view| Variant::SingleView {
        view: view.name.clone(),
    }));
    v.extend([Variant::NoGating, Variant::NoDepth, Variant::NoStateAction]);
    v
}

/// Everything needed to build, train and export one variant for one domain.
#[derive(Debug, Clone)]
pub struct Setup {
    pub net: NetConfig,
    /// Indices into the domain's views, in the model's view order.
    pub views: Vec<usize>,
    pub view_names: Vec<String>,
    pub preprocessing: Preprocessing,
}

impl Setup {
    /// This setup with the training options that change the network's shape (one state gate
    /// per variable, the quality features, the first state convolution's stride) applied:
    /// what `train` and `evaluate` train.
    pub fn shaped_by(mut self, train: &crate::train::TrainConfig) -> Result<Self, VariantError> {
        if let Some(stride) = train.state_conv1_stride {
            let arch = &self.net.arch;
            let window = arch.window;
            self.net.arch =
                Arch::for_input_with(arch.input[0], arch.input[1], arch.in_channels, Some(stride))?;
            // `setup` sets the domain's window after `Arch::for_input`; keep it.
            self.net.arch.window = window;
        }
        self.net.gate_per_variable = train.per_variable_gating;
        self.net.arch.quality_features = train.quality_features;
        self.net.arch.state_bn_every_conv = train.state_bn_every_conv;
        Ok(self)
    }
}

/// The setup of `variant` for `spec`; depth beyond `depth_clip_m` metres is clipped.
pub fn setup(
    spec: &DomainSpec,
    variant: &Variant,
    depth_clip_m: f32,
) -> Result<Setup, VariantError> {
    let views: Vec<usize> = match variant {
        Variant::SingleView { view } => vec![spec.view_index(view).ok_or_else(|| {
            VariantError::NoSuchView {
                view: view.clone(),
                domain: spec.name.clone(),
                known: spec
                    .views
                    .iter()
                    .map(|v| v.name.as_str())
                    .collect::<Vec<_>>()
                    .join(", "),
            }
        })?],
        _ => (0..spec.views.len()).collect(),
    };
    let with_depth = variant.uses_depth();
    let mut arch = Arch::for_input(
        spec.input.height as usize,
        spec.input.width as usize,
        if with_depth { 4 } else { 3 },
    )?;
    arch.window = spec.window;
    let net = NetConfig {
        arch,
        views: views.len(),
        state_classes: spec.state.iter().map(|s| s.classes.len()).collect(),
        action_classes: spec.action.classes.len(),
        fusion: if variant.has_gating() {
            Fusion::Gated
        } else {
            Fusion::Concat
        },
        state_to_action: !matches!(variant, Variant::NoStateAction),
        gate_per_variable: false,
    };
    Ok(Setup {
        net,
        view_names: views.iter().map(|&v| spec.views[v].name.clone()).collect(),
        views,
        preprocessing: Preprocessing::for_spec(spec, with_depth, depth_clip_m),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn variants_shape_the_network() {
        let spec = DomainSpec::builtin("onion_sorting").unwrap();
        let mvsa = setup(&spec, &Variant::Mvsa, 4.0).unwrap();
        assert_eq!((mvsa.net.views, mvsa.net.fusion), (3, Fusion::Gated));
        let single = setup(&spec, &parse_variant("single_view:top").unwrap(), 4.0).unwrap();
        assert_eq!(single.views, vec![2]);
        assert_eq!(single.net.fusion, Fusion::Concat);
        let rgb = setup(&spec, &Variant::NoDepth, 4.0).unwrap();
        assert_eq!(rgb.net.arch.in_channels, 3);
        assert_eq!(rgb.preprocessing.channels.len(), 3);
        assert!(
            !setup(&spec, &Variant::NoStateAction, 4.0)
                .unwrap()
                .net
                .state_to_action
        );
        assert!(matches!(
            setup(&spec, &parse_variant("single_view:roof").unwrap(), 4.0),
            Err(VariantError::NoSuchView { .. })
        ));
        assert!(matches!(
            parse_variant("best"),
            Err(VariantError::Unknown(_))
        ));
    }
}
