//! Forward passes over contiguous runs of an episode and the fused negative log likelihood.
//!
//! A run of `L` consecutive frames per view yields `L - window + 1` samples (one per action
//! window). Each frame is encoded once by the action encoder and the windows slide over the
//! encodings, so the encoder costs one pass per frame instead of `window` passes per sample.

use burn::tensor::activation::{log_sigmoid, log_softmax};
use burn::tensor::{Int, Tensor};

use crate::nets::{ActionOut, MvsaNet, StateOut};

/// Outputs for the windows of one run (or several runs concatenated along the batch axis).
#[derive(Debug, Clone)]
pub struct RunOut {
    pub state: StateOut,
    pub action: ActionOut,
}

/// `frames[n]`: `[L, C, H, W]` of view n, consecutive; `mask`: `[L - window + 1, views]` for
/// the samples (frames `window-1..L`). Returns the outputs of those samples.
pub fn forward_run(
    net: &MvsaNet,
    frames: Vec<Tensor<4>>,
    mask: Tensor<2>,
    window: usize,
) -> RunOut {
    let len = frames.first().map(|f| f.dims()[0]).unwrap_or(0);
    forward_runs(net, frames, len, mask, window)
}

/// Several runs of `len` frames each, concatenated along the batch axis: `frames[n]` is
/// `[R * len, C, H, W]` (run r's frames at rows `r*len..(r+1)*len`), `mask` is
/// `[R * (len - window + 1), views]` in the same run order. One forward pass for all runs, so
/// every batch norm sees the samples of all R places of the training set at once: normalising
/// over one run's near-identical consecutive frames would remove the very signal the
/// classifiers need (and make the running statistics the evaluation uses meaningless).
pub fn forward_runs(
    net: &MvsaNet,
    frames: Vec<Tensor<4>>,
    len: usize,
    mask: Tensor<2>,
    window: usize,
) -> RunOut {
    let views = frames.len();
    forward_runs_with_extras(net, frames, len, mask, window, vec![None; views]).0
}

/// [`forward_runs`], plus extra single frames per view for its state classifier alone
/// ([`crate::nets::StateNet::forward_with_extras`], which says what comes back).
pub fn forward_runs_with_extras(
    net: &MvsaNet,
    frames: Vec<Tensor<4>>,
    len: usize,
    mask: Tensor<2>,
    window: usize,
    extras: Vec<Option<Tensor<4>>>,
) -> (RunOut, Vec<Option<Vec<Tensor<2>>>>) {
    let total = frames.first().map(|f| f.dims()[0]).unwrap_or(0);
    let runs = total.checked_div(len).unwrap_or(0);
    let samples = (len + 1).saturating_sub(window);
    // Rows `offset..offset + samples` of every run, concatenated in run order.
    let pick = |t: &Tensor<4>, offset: usize| -> Tensor<4> {
        let parts: Vec<Tensor<4>> = (0..runs)
            .map(|r| t.clone().narrow(0, r * len + offset, samples))
            .collect();
        if parts.len() == 1 {
            parts.into_iter().next().unwrap_or_else(|| t.clone())
        } else {
            Tensor::cat(parts, 0)
        }
    };
    let encodings = net.action.encode(frames.clone());
    let windows: Vec<Vec<Tensor<4>>> = encodings
        .iter()
        .map(|e| (0..window).map(|k| pick(e, k)).collect())
        .collect();
    let latest: Vec<Tensor<4>> = frames.iter().map(|f| pick(f, window - 1)).collect();
    let (state, extra) = net.state.forward_with_extras(latest, mask.clone(), extras);
    let action = net.action.head(windows, state.features.clone(), mask);
    (RunOut { state, action }, extra)
}

/// What one view contributes to the heads of a run: its state features of each sample's
/// latest frame and its temporal head's output over each sample's window. They depend on that
/// view's frames alone, so scoring with one view degraded recomputes that view's and reuses the
/// others' ([`crate::train::evaluate_study`]).
#[derive(Debug, Clone)]
pub struct ViewFeatures {
    /// `[samples, state_features]`.
    pub state: Tensor<2>,
    /// `[samples, action_features]`.
    pub temporal: Tensor<2>,
}

/// View `n`'s [`ViewFeatures`] for one run of consecutive frames `[L, C, H, W]`: the samples
/// are frames `window-1..L`, as in [`forward_run`].
pub fn view_features(net: &MvsaNet, n: usize, frames: Tensor<4>, window: usize) -> ViewFeatures {
    let len = frames.dims()[0];
    let samples = (len + 1).saturating_sub(window);
    let encodings = net.action.encode_view(n, frames.clone());
    let positions = (0..window)
        .map(|k| encodings.clone().narrow(0, k, samples))
        .collect();
    ViewFeatures {
        state: net
            .state
            .encode_view(n, frames.narrow(0, window - 1, samples)),
        temporal: net.action.temporal(n, positions),
    }
}

/// [`forward_run`]'s outputs from every view's [`ViewFeatures`] (in view order) and the
/// samples' `mask`: the classifiers and gatings.
pub fn forward_from_views(net: &MvsaNet, views: Vec<ViewFeatures>, mask: Tensor<2>) -> RunOut {
    let (features, temporal): (Vec<Tensor<2>>, Vec<Tensor<2>>) =
        views.into_iter().map(|v| (v.state, v.temporal)).unzip();
    let state = net.state.forward_features(features, mask.clone());
    let action = net.action.fuse(temporal, state.features.clone(), mask);
    RunOut { state, action }
}

/// Added to absent views' gating logits so their weight is zero in the loss; finite so the
/// gradient stays defined.
const ABSENT: f32 = -1.0e4;

/// `-mean_b log sum_n w_n softmax(l_n)[y_b]`, the negative log likelihood of the fused output,
/// with `w = softmax over present views of the gating logits` (as `mvsa_model::decision`).
///
/// `logits`: `[b, v, classes]`; `gating`: `[b, v]` or `None` when `v == 1`; `mask`: `[b, views]`;
/// `targets`: `[b]`.
pub fn fused_nll(
    logits: Tensor<3>,
    gating: Option<Tensor<2>>,
    mask: Tensor<2>,
    targets: Tensor<1, Int>,
) -> Tensor<1> {
    let [b, v, _] = logits.dims();
    let index = targets.reshape([b, 1, 1]).repeat_dim(1, v);
    let picked = log_softmax(logits, 2).gather(2, index).reshape([b, v]);
    let joint = match gating {
        Some(g) => {
            let g = g + (mask.neg().add_scalar(1.0)).mul_scalar(ABSENT);
            picked + log_softmax(g, 1)
        }
        None => picked,
    };
    let max = joint.clone().max_dim(1).detach();
    let lse = (joint - max.clone()).exp().sum_dim(1).log() + max;
    lse.neg().mean()
}

/// Mean per-view NLL over present views (an auxiliary term that keeps every view's classifier
/// a usable expert on its own); `logits`: `[b, v, classes]` with `v == views`.
pub fn per_view_nll(logits: Tensor<3>, mask: Tensor<2>, targets: Tensor<1, Int>) -> Tensor<1> {
    let [b, v, _] = logits.dims();
    let index = targets.reshape([b, 1, 1]).repeat_dim(1, v);
    let picked = log_softmax(logits, 2).gather(2, index).reshape([b, v]);
    let present = mask.clone().sum().add_scalar(1e-6);
    (picked * mask).sum().neg() / present
}

/// The gate trained as the paper describes it, "the probability of each view making a correct
/// prediction": per present view, the binary cross-entropy of `sigmoid(g_n)` against
/// `argmax l_n == y`, mean over present views. Serving turns the logits into weights by the
/// softmax over present views (`mvsa_model::decision`), which makes each weight proportional
/// to the view's odds of being right, whatever the other views are.
///
/// `logits`: `[b, v, classes]` (pass them detached: the target is a label, not a path for
/// gradients); `gating`: `[b, v]`; `mask`: `[b, v]`; `targets`: `[b]`.
pub fn gate_correctness_bce(
    logits: Tensor<3>,
    gating: Tensor<2>,
    mask: Tensor<2>,
    targets: Tensor<1, Int>,
) -> Tensor<1> {
    let [b, v, _] = logits.dims();
    let predicted = logits.argmax(2).reshape([b, v]);
    let correct = predicted
        .equal(targets.reshape([b, 1]).repeat_dim(1, v))
        .float();
    let wrong = correct.clone().neg().add_scalar(1.0);
    let log_likelihood = correct * log_sigmoid(gating.clone()) + wrong * log_sigmoid(gating.neg());
    let present = mask.clone().sum().add_scalar(1e-6);
    (log_likelihood * mask).sum().neg() / present
}

#[cfg(test)]
mod tests {
    use burn::tensor::{Device, TensorData};
    use mvsa_model::decision::fuse;

    use super::*;

    /// The loss optimises exactly what the decision module decides with: `exp(-nll)` of one
    /// sample is the fused probability `decision::fuse` gives its target class.
    #[test]
    fn fused_nll_is_minus_log_of_the_decision_probability() {
        let device = Device::default();
        let (views, classes) = (3, 4);
        let logits: Vec<f32> = (0..views * classes)
            .map(|i| ((i * 37) % 11) as f32 * 0.7 - 3.0)
            .collect();
        let gating = [0.3f32, -1.2, 2.0];
        for (mask, target) in [
            ([1.0f32, 1.0, 1.0], 2usize),
            ([1.0, 0.0, 1.0], 0),
            ([0.0, 1.0, 0.0], 3),
        ] {
            let nll = fused_nll(
                Tensor::from_data(
                    TensorData::new(logits.clone(), [1, views, classes]),
                    &device,
                ),
                Some(Tensor::from_data(
                    TensorData::new(gating.to_vec(), [1, views]),
                    &device,
                )),
                Tensor::from_data(TensorData::new(mask.to_vec(), [1, views]), &device),
                Tensor::from_data(TensorData::new(vec![target as i64], [1]), &device),
            );
            let nll = nll.into_data().try_to_vec::<f32>().unwrap()[0];
            let present: Vec<bool> = mask.iter().map(|m| *m > 0.5).collect();
            let fused = fuse(&logits, classes, &gating, &present).unwrap();
            let p = fused.probs[target];
            assert!(
                ((-nll).exp() - p).abs() < 1e-5,
                "{mask:?}: exp(-nll) {} vs {p}",
                (-nll).exp()
            );
        }
    }

    /// The gating logits' gradient is `(sigmoid(g) - correct) / present` on present views and
    /// zero on absent ones, where `correct` says whether the view's argmax is the target.
    #[test]
    fn correctness_gate_is_binary_cross_entropy_on_each_present_view() {
        let device = Device::default().autodiff();
        // View 0 predicts class 2, view 1 class 0, view 2 class 1; the target is class 2.
        let logits = Tensor::<3>::from_data(
            TensorData::new(
                vec![0.0f32, 0.5, 3.0, 2.0, 1.0, 0.0, 0.1, 1.5, 0.2],
                [1, 3, 3],
            ),
            &device,
        );
        let g = [0.4f32, -0.8, 1.3];
        let gating =
            Tensor::<2>::from_data(TensorData::new(g.to_vec(), [1, 3]), &device).require_grad();
        let mask = Tensor::<2>::from_data(TensorData::new(vec![1.0f32, 1.0, 0.0], [1, 3]), &device);
        let y = Tensor::<1, Int>::from_data(TensorData::new(vec![2i64], [1]), &device);
        let loss = gate_correctness_bce(logits, gating.clone(), mask, y);
        let value = loss.clone().into_data().try_to_vec::<f32>().unwrap()[0];
        let sigmoid = |x: f32| 1.0 / (1.0 + (-x).exp());
        let expected = -(sigmoid(g[0]).ln() + (1.0 - sigmoid(g[1])).ln()) / 2.0;
        assert!((value - expected).abs() < 1e-5, "{value} vs {expected}");
        let grads = loss.backward();
        let grad = gating
            .grad(&grads)
            .unwrap()
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        let want = [(sigmoid(g[0]) - 1.0) / 2.0, sigmoid(g[1]) / 2.0, 0.0];
        for (a, b) in grad.iter().zip(want) {
            assert!((a - b).abs() < 1e-5, "gradient {grad:?} vs {want:?}");
        }
    }

    #[test]
    fn without_gating_the_loss_is_plain_cross_entropy() {
        let device = Device::default();
        let logits = vec![1.0f32, 2.0, 0.5];
        let nll = fused_nll(
            Tensor::from_data(TensorData::new(logits.clone(), [1, 1, 3]), &device),
            None,
            Tensor::from_data(TensorData::new(vec![1.0f32, 0.0], [1, 2]), &device),
            Tensor::from_data(TensorData::new(vec![1i64], [1]), &device),
        );
        let nll = nll.into_data().try_to_vec::<f32>().unwrap()[0];
        let p = mvsa_model::decision::softmax(&logits)[1];
        assert!((nll - -p.ln()).abs() < 1e-5);
    }
}
