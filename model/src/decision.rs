//! The decision module: per-view classifier logits and gating logits in, fused class
//! probabilities and the fused label out.
//!
//! MVSA-Net's fused prediction for one head (a state variable or the action) is
//! `argmax_c sum_n G_n(f) softmax(C_n(f_n))_c` (paper, Eq. 1). This module is the only
//! implementation of it: the trainer scores its networks with it and the fusion server decides
//! with it. The networks export logits only; softmax, gating weights and argmax happen here.
//!
//! Views that are absent (a dead camera, a frame that missed synchronisation) get zero weight and
//! the gating weights of the others are renormalised, which is the same as a softmax over the
//! present views' gating logits. With no view present there is no decision: an error, never NaN.
//!
//! Layout: everything is a flat, row-major `f32` slice, as `burn`'s `TensorData` and ONNX
//! Runtime's outputs both provide. Per-view logits of a batch are `[batch, views, classes]`,
//! gating logits `[batch, views]`, the present mask `[batch, views]` (or `[views]` for the whole
//! batch). Ties in the argmax go to the lowest class index.

/// Why a decision could not be made.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DecisionError {
    #[error("no view is present, so there is nothing to fuse")]
    NoViewPresent,
    #[error("a head needs at least one class")]
    NoClasses,
    #[error("a decision needs at least one view")]
    NoViews,
    #[error("{what} has {got} values, expected {expected} ({shape})")]
    Length {
        what: &'static str,
        got: usize,
        expected: usize,
        shape: String,
    },
    #[error("{what} holds a non-finite value ({value}) at index {index}")]
    NonFinite {
        what: &'static str,
        index: usize,
        value: f32,
    },
}

/// One fused prediction of one head.
#[derive(Debug, Clone, PartialEq)]
pub struct Fused {
    /// Fused class probabilities, summing to 1.
    pub probs: Vec<f32>,
    /// `argmax` of [`Fused::probs`], lowest index on ties.
    pub label: usize,
    /// The weight each view got (zero for absent views), summing to 1.
    pub weights: Vec<f32>,
}

impl Fused {
    /// Probability of the fused label.
    pub fn confidence(&self) -> f32 {
        self.probs.get(self.label).copied().unwrap_or(0.0)
    }
}

/// Sizes of one batched head output.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct HeadShape {
    pub batch: usize,
    pub views: usize,
    pub classes: usize,
}

impl HeadShape {
    fn describe(&self) -> String {
        format!(
            "batch {} x views {} x classes {}",
            self.batch, self.views, self.classes
        )
    }
}

/// Which views are present for a batch.
#[derive(Debug, Clone, Copy)]
pub enum Presence<'a> {
    /// Every view of every sample.
    All,
    /// The same mask for every sample: `[views]`.
    Shared(&'a [bool]),
    /// One mask per sample: `[batch, views]`.
    PerSample(&'a [bool]),
}

/// Numerically stable softmax (subtracts the maximum first).
///
/// Returns an empty vector for empty input. Non-finite inputs are the caller's business; the
/// checked entry points ([`fuse`], [`fuse_batch`]) refuse them.
pub fn softmax(logits: &[f32]) -> Vec<f32> {
    let max = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let exps: Vec<f32> = logits.iter().map(|&l| (l - max).exp()).collect();
    let sum: f32 = exps.iter().sum();
    exps.into_iter().map(|e| e / sum).collect()
}

/// Index of the largest value, lowest index on ties; `None` for an empty slice.
pub fn argmax(values: &[f32]) -> Option<usize> {
    let mut best: Option<(usize, f32)> = None;
    for (i, &v) in values.iter().enumerate() {
        match best {
            Some((_, b)) if v <= b => {}
            _ => best = Some((i, v)),
        }
    }
    best.map(|(i, _)| i)
}

/// How gating logits become view weights, before [`view_weights`]' softmax over the present
/// views. Experimental (trainer `score --gate-rule`); every exported model and the fusion
/// server use [`GateRule::Softmax`].
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum GateRule {
    /// Weights `exp(g_n)` over the present views (the softmax). With a gate trained on each
    /// expert's correctness (`sigmoid(g_n)` = the probability that view n is right) that is a
    /// weight proportional to the odds `p / (1 - p)`.
    #[default]
    Softmax,
    /// Weights proportional to `sigmoid(g_n)`, the probability a correctness-trained gate gives
    /// view n of being right (the paper's wording of the gate). Milder than the odds: views at
    /// 0.9 and 0.5 weigh 0.64 / 0.36 instead of 0.9 / 0.1.
    Probability,
    /// Equal weights over the present views, whatever the gate says (a diagnosis: what the
    /// gate adds to a plain average of the experts).
    Uniform,
    /// Weights `exp(g_n / T)`: the softmax at temperature `T` (finite, > 0), between the
    /// softmax (`T` = 1) and equal weights (`T` -> infinity).
    Temperature(f32),
}

impl std::fmt::Display for GateRule {
    /// `softmax`, `probability`, `uniform` or `temperature:T`, as [`str::parse`] reads them.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            GateRule::Softmax => f.write_str("softmax"),
            GateRule::Probability => f.write_str("probability"),
            GateRule::Uniform => f.write_str("uniform"),
            GateRule::Temperature(t) => write!(f, "temperature:{t}"),
        }
    }
}

impl std::str::FromStr for GateRule {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "softmax" => Ok(GateRule::Softmax),
            "probability" => Ok(GateRule::Probability),
            "uniform" => Ok(GateRule::Uniform),
            _ => match s.strip_prefix("temperature:").map(str::parse::<f32>) {
                Some(Ok(t)) if t.is_finite() && t > 0.0 => Ok(GateRule::Temperature(t)),
                Some(_) => Err(format!(
                    "{s:?}: a temperature must be a finite number above 0, as in temperature:2"
                )),
                None => Err(format!(
                    "{s:?}: expected softmax, probability, uniform or temperature:T"
                )),
            },
        }
    }
}

impl GateRule {
    /// Gating logits whose softmax gives this rule's weights: `log sigmoid(g)` for
    /// [`GateRule::Probability`], zeros for [`GateRule::Uniform`]. Non-finite inputs stay
    /// non-finite, so the checked entry points still refuse them.
    pub fn logits(&self, gating_logits: &[f32]) -> Vec<f32> {
        match self {
            GateRule::Softmax => gating_logits.to_vec(),
            // log sigmoid(g) = -softplus(-g), computed without overflow on either side.
            GateRule::Probability => gating_logits
                .iter()
                .map(|&g| {
                    if g >= 0.0 {
                        -(-g).exp().ln_1p()
                    } else {
                        g - g.exp().ln_1p()
                    }
                })
                .collect(),
            GateRule::Uniform => gating_logits
                .iter()
                .map(|&g| if g.is_finite() { 0.0 } else { g })
                .collect(),
            GateRule::Temperature(t) => gating_logits.iter().map(|&g| g / t).collect(),
        }
    }
}

/// Gating weights over views: a softmax over the present views' logits, zero for absent views.
pub fn view_weights(gating_logits: &[f32], present: &[bool]) -> Result<Vec<f32>, DecisionError> {
    if gating_logits.is_empty() {
        return Err(DecisionError::NoViews);
    }
    check_len("present mask", present.len(), gating_logits.len(), || {
        format!("one flag per view, {} views", gating_logits.len())
    })?;
    check_finite("gating logits", gating_logits)?;
    let max = gating_logits
        .iter()
        .zip(present)
        .filter(|(_, p)| **p)
        .map(|(l, _)| *l)
        .fold(f32::NEG_INFINITY, f32::max);
    if max == f32::NEG_INFINITY {
        return Err(DecisionError::NoViewPresent);
    }
    let exps: Vec<f32> = gating_logits
        .iter()
        .zip(present)
        .map(|(&l, &p)| if p { (l - max).exp() } else { 0.0 })
        .collect();
    // The largest present view contributes exp(0) = 1, so the sum is >= 1.
    let sum: f32 = exps.iter().sum();
    Ok(exps.into_iter().map(|e| e / sum).collect())
}

/// Fuses one head of one sample: `view_logits` is `[views, classes]`, `gating_logits` and
/// `present` are `[views]`.
pub fn fuse(
    view_logits: &[f32],
    classes: usize,
    gating_logits: &[f32],
    present: &[bool],
) -> Result<Fused, DecisionError> {
    let shape = HeadShape {
        batch: 1,
        views: gating_logits.len(),
        classes,
    };
    check_shape(&shape)?;
    check_len(
        "per-view logits",
        view_logits.len(),
        shape.views * classes,
        || shape.describe(),
    )?;
    check_finite("per-view logits", view_logits)?;
    let weights = view_weights(gating_logits, present)?;
    Ok(fuse_weighted(view_logits, classes, weights))
}

/// Fuses one head of a whole batch; see the module docs for the layouts.
pub fn fuse_batch(
    view_logits: &[f32],
    gating_logits: &[f32],
    present: Presence<'_>,
    shape: HeadShape,
) -> Result<Vec<Fused>, DecisionError> {
    check_shape(&shape)?;
    let HeadShape {
        batch,
        views,
        classes,
    } = shape;
    check_len(
        "per-view logits",
        view_logits.len(),
        batch * views * classes,
        || shape.describe(),
    )?;
    check_len("gating logits", gating_logits.len(), batch * views, || {
        shape.describe()
    })?;
    let all = vec![true; views];
    match present {
        Presence::All => {}
        Presence::Shared(mask) => {
            check_len("present mask", mask.len(), views, || shape.describe())?
        }
        Presence::PerSample(mask) => check_len("present mask", mask.len(), batch * views, || {
            shape.describe()
        })?,
    }
    check_finite("per-view logits", view_logits)?;
    (0..batch)
        .map(|b| {
            let mask = match present {
                Presence::All => &all[..],
                Presence::Shared(mask) => mask,
                Presence::PerSample(mask) => &mask[b * views..(b + 1) * views],
            };
            let weights = view_weights(&gating_logits[b * views..(b + 1) * views], mask)?;
            let logits = &view_logits[b * views * classes..(b + 1) * views * classes];
            Ok(fuse_weighted(logits, classes, weights))
        })
        .collect()
}

/// The weighted sum of per-view softmaxes; views with zero weight are skipped entirely, so an
/// absent view's (possibly garbage) logits cannot leak into the result.
fn fuse_weighted(view_logits: &[f32], classes: usize, weights: Vec<f32>) -> Fused {
    let mut probs = vec![0.0f32; classes];
    for (logits, &w) in view_logits.chunks_exact(classes).zip(&weights) {
        if w == 0.0 {
            continue;
        }
        for (p, q) in probs.iter_mut().zip(softmax(logits)) {
            *p += w * q;
        }
    }
    let label = argmax(&probs).unwrap_or(0);
    Fused {
        probs,
        label,
        weights,
    }
}

fn check_shape(shape: &HeadShape) -> Result<(), DecisionError> {
    if shape.classes == 0 {
        return Err(DecisionError::NoClasses);
    }
    if shape.views == 0 {
        return Err(DecisionError::NoViews);
    }
    Ok(())
}

fn check_len(
    what: &'static str,
    got: usize,
    expected: usize,
    shape: impl FnOnce() -> String,
) -> Result<(), DecisionError> {
    if got != expected {
        return Err(DecisionError::Length {
            what,
            got,
            expected,
            shape: shape(),
        });
    }
    Ok(())
}

fn check_finite(what: &'static str, values: &[f32]) -> Result<(), DecisionError> {
    match values.iter().position(|v| !v.is_finite()) {
        Some(index) => Err(DecisionError::NonFinite {
            what,
            index,
            value: values[index],
        }),
        None => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f32, b: f32) -> bool {
        (a - b).abs() < 1e-6
    }

    #[test]
    fn gate_rules_weigh_by_odds_probability_or_equally() {
        // sigmoid(g) = 0.9 and 0.5, the third view absent.
        let g = [9.0f32.ln(), 0.0, 5.0];
        let present = [true, true, false];
        let weights = |rule: GateRule| view_weights(&rule.logits(&g), &present).unwrap();
        let close = |a: &[f32], b: &[f32]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-6);
        assert!(close(&weights(GateRule::Softmax), &[0.9, 0.1, 0.0]));
        assert!(close(
            &weights(GateRule::Probability),
            &[0.9 / 1.4, 0.5 / 1.4, 0.0]
        ));
        assert!(close(&weights(GateRule::Uniform), &[0.5, 0.5, 0.0]));
        // Temperature 2: weights proportional to the square root of the odds, 3 : 1.
        assert!(close(
            &weights(GateRule::Temperature(2.0)),
            &[0.75, 0.25, 0.0]
        ));
        assert!(close(
            &weights(GateRule::Temperature(1.0)),
            &weights(GateRule::Softmax)
        ));
        for rule in [
            GateRule::Softmax,
            GateRule::Probability,
            GateRule::Uniform,
            GateRule::Temperature(2.5),
        ] {
            assert_eq!(rule.to_string().parse::<GateRule>(), Ok(rule));
        }
        for bad in [
            "temperature:0",
            "temperature:-1",
            "temperature:inf",
            "temperature:",
            "odds",
        ] {
            assert!(bad.parse::<GateRule>().is_err(), "{bad}");
        }
        // Large logits of either sign stay finite, and NaN is still refused.
        let far = GateRule::Probability.logits(&[200.0, -200.0]);
        assert!(far.iter().all(|v| v.is_finite()));
        assert!((far[0]).abs() < 1e-6 && (far[1] + 200.0).abs() < 1e-3);
        let nan = GateRule::Uniform.logits(&[f32::NAN, 1.0]);
        assert!(matches!(
            view_weights(&nan, &[true, true]),
            Err(DecisionError::NonFinite { .. })
        ));
    }

    #[test]
    fn softmax_sums_to_one_and_survives_huge_logits() {
        let p = softmax(&[1000.0, 1000.0, -1000.0]);
        assert!(
            close(p[0], 0.5) && close(p[1], 0.5) && close(p[2], 0.0),
            "{p:?}"
        );
        let p = softmax(&[-3.0e38, 3.0e38]);
        assert!(p.iter().all(|v| v.is_finite()));
        assert!(close(p[1], 1.0));
    }

    #[test]
    fn argmax_prefers_lowest_index_on_ties() {
        assert_eq!(argmax(&[0.2, 0.4, 0.4]), Some(1));
        assert_eq!(argmax(&[]), None);
        assert_eq!(argmax(&[f32::NEG_INFINITY, -1.0]), Some(1));
    }

    #[test]
    fn gating_weights_the_views_as_in_the_paper() {
        // Two views, gating 3:1 in favour of view 0; view 0 says class 1, view 1 says class 0.
        let g = [(3.0f32).ln(), 0.0];
        let logits = [0.0, 10.0, 10.0, 0.0];
        let fused = fuse(&logits, 2, &g, &[true, true]).unwrap();
        assert!(close(fused.weights[0], 0.75) && close(fused.weights[1], 0.25));
        assert_eq!(fused.label, 1);
        let s = softmax(&[0.0, 10.0]);
        assert!(close(fused.probs[1], 0.75 * s[1] + 0.25 * s[0]));
        assert!(close(fused.probs.iter().sum::<f32>(), 1.0));
    }

    #[test]
    fn absent_views_get_zero_weight_and_the_rest_renormalise() {
        let g = [5.0, 1.0, 1.0];
        let w = view_weights(&g, &[false, true, true]).unwrap();
        assert_eq!(w[0], 0.0);
        assert!(close(w[1], 0.5) && close(w[2], 0.5));
        // The absent view would win outright if it counted.
        let logits = [100.0, 0.0, 0.0, 1.0, 0.0, 1.0];
        let fused = fuse(&logits, 2, &g, &[false, true, true]).unwrap();
        assert_eq!(fused.label, 1);
        let with_all = fuse(&logits, 2, &g, &[true, true, true]).unwrap();
        assert_eq!(with_all.label, 0);
    }

    #[test]
    fn one_present_view_decides_alone() {
        let logits = [0.0, 2.0, 5.0, 0.0];
        let fused = fuse(&logits, 2, &[-50.0, 50.0], &[true, false]).unwrap();
        assert_eq!(fused.weights, vec![1.0, 0.0]);
        assert_eq!(fused.probs, softmax(&[0.0, 2.0]));
    }

    #[test]
    fn no_view_present_is_an_error_not_nan() {
        let err = fuse(&[0.0, 1.0, 1.0, 0.0], 2, &[0.0, 0.0], &[false, false]).unwrap_err();
        assert_eq!(err, DecisionError::NoViewPresent);
        assert_eq!(
            view_weights(&[1.0], &[false]).unwrap_err(),
            DecisionError::NoViewPresent
        );
    }

    #[test]
    fn absent_views_may_carry_garbage() {
        // Whatever an absent view's branch produced (even NaN gating) must not matter... except
        // that non-finite input is refused up front, so callers cannot pass NaN by accident.
        let logits = [0.0, 1.0, 1.0e30, -1.0e30];
        let fused = fuse(&logits, 2, &[0.0, 1.0e30], &[true, false]).unwrap();
        assert_eq!(fused.label, 1);
        assert_eq!(fused.weights, vec![1.0, 0.0]);
        let err = fuse(&[f32::NAN, 0.0], 2, &[0.0], &[true]).unwrap_err();
        assert!(matches!(err, DecisionError::NonFinite { index: 0, .. }));
    }

    #[test]
    fn large_logits_stay_finite() {
        let logits = [1.0e4, -1.0e4, 3.0e4, 2.9e4];
        let fused = fuse(&logits, 2, &[8.0e3, -8.0e3], &[true, true]).unwrap();
        assert!(fused.probs.iter().all(|p| p.is_finite()));
        assert!(fused.weights.iter().all(|w| w.is_finite()));
        assert_eq!(fused.label, 0);
        assert!(close(fused.probs.iter().sum::<f32>(), 1.0));
    }

    #[test]
    fn batch_matches_per_sample_fusion() {
        let shape = HeadShape {
            batch: 2,
            views: 2,
            classes: 3,
        };
        let logits: Vec<f32> = (0..12).map(|i| ((i * 7) % 5) as f32 - 2.0).collect();
        let gating = [0.5, -0.5, 2.0, 1.0];
        let mask = [true, true, false, true];
        let batch = fuse_batch(&logits, &gating, Presence::PerSample(&mask), shape).unwrap();
        for b in 0..2 {
            let one = fuse(
                &logits[b * 6..(b + 1) * 6],
                3,
                &gating[b * 2..(b + 1) * 2],
                &mask[b * 2..(b + 1) * 2],
            )
            .unwrap();
            assert_eq!(batch[b], one);
        }
        assert_eq!(batch[1].weights[0], 0.0);
        let shared = fuse_batch(&logits, &gating, Presence::Shared(&[true, false]), shape).unwrap();
        assert!(shared.iter().all(|f| f.weights == vec![1.0, 0.0]));
        let all = fuse_batch(&logits, &gating, Presence::All, shape).unwrap();
        assert!(all.iter().all(|f| f.weights.iter().all(|w| *w > 0.0)));
    }

    #[test]
    fn wrong_lengths_name_what_is_wrong() {
        let shape = HeadShape {
            batch: 2,
            views: 2,
            classes: 3,
        };
        let err = fuse_batch(&[0.0; 11], &[0.0; 4], Presence::All, shape).unwrap_err();
        assert!(
            matches!(
                err,
                DecisionError::Length {
                    what: "per-view logits",
                    got: 11,
                    expected: 12,
                    ..
                }
            ),
            "{err}"
        );
        let err = fuse_batch(&[0.0; 12], &[0.0; 3], Presence::All, shape).unwrap_err();
        assert!(matches!(
            err,
            DecisionError::Length {
                what: "gating logits",
                ..
            }
        ));
        let err = fuse_batch(&[0.0; 12], &[0.0; 4], Presence::Shared(&[true]), shape).unwrap_err();
        assert!(matches!(
            err,
            DecisionError::Length {
                what: "present mask",
                ..
            }
        ));
        assert_eq!(
            fuse(&[], 0, &[0.0], &[true]).unwrap_err(),
            DecisionError::NoClasses
        );
        assert_eq!(fuse(&[], 2, &[], &[]).unwrap_err(), DecisionError::NoViews);
    }
}
