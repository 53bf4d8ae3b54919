//! The view-health check: is a view's preprocessed frame worth giving to the networks at all?
//!
//! A camera that is blown out (nearly all the picture clipped to white) or that delivers a
//! constant picture (a lens cap, a black or frozen grey sensor) carries next to nothing about
//! the scene, yet the gating network can still give it weight. Measured on the onion-sorting
//! cross-validation before this check existed: an overexposed front view cost MVSA-Net 5.5 /
//! 8.5 points on eef_loc / status, a dead one 3.1 / 4.2. So such a frame is treated as an absent
//! view, exactly as a dead camera: zero gating weight, the other views renormalised
//! ([`crate::decision`]). This module is the only copy of the rule: the trainer's scoring applies
//! it to every frame it scores (after its degradations), the fusion server to every frame it
//! receives, and counts what it flags per camera. Training does not: its degraded frames stay
//! present so the gate learns to weight down those short of the limits.
//!
//! The statistics are over the RGB planes of the network input (`rgb_scale` makes them 0..1;
//! depth is not judged: a depth plane of zeros is a legal "no return everywhere").
//!
//! Masked inputs (domains with several experts, [`Preprocessing::expert_mask_margin_px`]) are
//! not judged: everything outside the expert's box is zeroed, so the statistics would describe
//! the mask rather than the camera. Judging such a camera needs its frame before masking; see
//! the trainer's README.

use crate::manifest::{Channel, Preprocessing};

/// An RGB value at or above this (in 0..1) counts as clipped: 250 of 255, so JPEG ringing
/// around a blown-out area still counts.
pub const SATURATED_LEVEL: f32 = 250.0 / 255.0;

/// When a frame is unhealthy.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct HealthLimits {
    /// A frame with more than this fraction of its pixels clipped on all of R, G and B is
    /// saturated. 1 turns the test off.
    pub max_saturated_fraction: f32,
    /// A frame whose RGB values have a standard deviation below this (0..1 units) is flat.
    /// 0 turns the test off.
    pub min_rgb_std: f32,
}

impl Default for HealthLimits {
    /// Nine tenths of the picture clipped; a standard deviation of half a grey level. Clean
    /// simulated frames are far from both (the trainer README has the measured distributions).
    /// The saturation limit was 0.5 until 2026-12-22; 0.9 was chosen on onion-sorting episodes
    /// that no cross-validation fold trained or was tested on: today's networks decide better
    /// with a mostly clipped frame than without it (`reports/experiments/onion-saturation-limit`).
    fn default() -> Self {
        Self {
            max_saturated_fraction: 0.9,
            min_rgb_std: 0.5 / 255.0,
        }
    }
}

/// Reads one of the limits from a command line: both are in 0..=1 (a fraction of the pixels,
/// a standard deviation of values scaled to 0..1). The value parser of the fusion server's and
/// the trainer's `--max-saturated-fraction` and `--min-rgb-std`, so both refuse the same values
/// with the same words.
pub fn parse_limit(s: &str) -> Result<f32, String> {
    match s.parse::<f32>() {
        Ok(v) if (0.0..=1.0).contains(&v) => Ok(v),
        Ok(v) => Err(format!("{v} is not in 0..=1")),
        Err(e) => Err(format!("{s:?} is not a number: {e}")),
    }
}

/// Why a frame was judged unfit.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum Unhealthy {
    #[error("{:.0} % of the pixels are clipped to white (limit {:.0} %)", fraction * 100.0, limit * 100.0)]
    Saturated { fraction: f32, limit: f32 },
    #[error("the picture is flat: rgb standard deviation {std:.5} (limit {limit:.5})")]
    Flat { std: f32, limit: f32 },
}

impl Unhealthy {
    /// A short label for counters and logs.
    pub fn cause(&self) -> &'static str {
        match self {
            Unhealthy::Saturated { .. } => "saturated",
            Unhealthy::Flat { .. } => "flat",
        }
    }
}

/// The statistics the check judges by.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameStats {
    /// Fraction of the pixels clipped on all of R, G and B ([`SATURATED_LEVEL`]).
    pub saturated_fraction: f32,
    /// Standard deviation of all RGB values (0..1 units).
    pub rgb_std: f32,
}

/// Measures one preprocessed frame (`pre.frame_len()` values, planar as `pre.channels`).
///
/// `None` when the frame is not judged: a masked input, a frame of the wrong length, or one
/// without all of R, G and B.
pub fn measure(frame: &[f32], pre: &Preprocessing) -> Option<FrameStats> {
    let plane = pre.height as usize * pre.width as usize;
    if pre.expert_mask_margin_px.is_some() || plane == 0 || frame.len() != pre.frame_len() {
        return None;
    }
    let index = |c: Channel| pre.channels.iter().position(|&x| x == c);
    let [r, g, b] = [index(Channel::R)?, index(Channel::G)?, index(Channel::B)?]
        .map(|c| &frame[c * plane..(c + 1) * plane]);
    let mut saturated = 0usize;
    let (mut sum, mut sum_sq) = (0.0f64, 0.0f64);
    for ((&r, &g), &b) in r.iter().zip(g).zip(b) {
        let px = [r, g, b];
        if px.iter().all(|&v| v >= SATURATED_LEVEL) {
            saturated += 1;
        }
        for v in px {
            sum += f64::from(v);
            sum_sq += f64::from(v) * f64::from(v);
        }
    }
    let n = (3 * plane) as f64;
    let mean = sum / n;
    Some(FrameStats {
        saturated_fraction: saturated as f32 / plane as f32,
        rgb_std: (sum_sq / n - mean * mean).max(0.0).sqrt() as f32,
    })
}

/// Judges one preprocessed frame: `None` is healthy (or not judged, see [`measure`]): the
/// check can only take a view away, never invent one.
pub fn assess(frame: &[f32], pre: &Preprocessing, limits: &HealthLimits) -> Option<Unhealthy> {
    let stats = measure(frame, pre)?;
    if stats.saturated_fraction > limits.max_saturated_fraction {
        return Some(Unhealthy::Saturated {
            fraction: stats.saturated_fraction,
            limit: limits.max_saturated_fraction,
        });
    }
    if stats.rgb_std < limits.min_rgb_std {
        return Some(Unhealthy::Flat {
            std: stats.rgb_std,
            limit: limits.min_rgb_std,
        });
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pre(masked: bool) -> Preprocessing {
        Preprocessing {
            height: 4,
            width: 5,
            layout: "nchw".into(),
            channels: vec![Channel::R, Channel::G, Channel::B, Channel::Depth],
            resize: "nearest".into(),
            rgb_scale: 1.0 / 255.0,
            depth_scale: 0.001,
            depth_clip_m: 4.0,
            expert_mask_margin_px: masked.then_some(2),
        }
    }

    /// A textured frame: values spread over 0.1..0.6 on every channel.
    fn textured(p: &Preprocessing) -> Vec<f32> {
        (0..p.frame_len())
            .map(|i| 0.1 + 0.5 * ((i * 7919) % 101) as f32 / 100.0)
            .collect()
    }

    /// Sets pixels `0..n` of the RGB planes to white.
    fn whiten(frame: &mut [f32], p: &Preprocessing, n: usize) {
        let plane = (p.height * p.width) as usize;
        for c in 0..3 {
            frame[c * plane..c * plane + n].fill(1.0);
        }
    }

    #[test]
    fn a_textured_frame_is_healthy() {
        let p = pre(false);
        assert_eq!(assess(&textured(&p), &p, &HealthLimits::default()), None);
    }

    #[test]
    fn a_frame_clipped_past_the_limit_is_saturated_and_one_at_it_is_not() {
        let p = pre(false);
        for limit in [HealthLimits::default().max_saturated_fraction, 0.5] {
            let limits = HealthLimits {
                max_saturated_fraction: limit,
                ..HealthLimits::default()
            };
            // Of 20 pixels, exactly the limit's share: not above it.
            let at = (limit * 20.0).round() as usize;
            let mut frame = textured(&p);
            whiten(&mut frame, &p, at);
            assert_eq!(assess(&frame, &p, &limits), None, "limit {limit}");
            whiten(&mut frame, &p, at + 1);
            let got = assess(&frame, &p, &limits);
            assert_eq!(
                got,
                Some(Unhealthy::Saturated {
                    fraction: (at + 1) as f32 / 20.0,
                    limit
                })
            );
            assert_eq!(got.map(|u| u.cause()), Some("saturated"));
        }
    }

    #[test]
    fn a_pixel_is_clipped_only_when_all_three_colours_are() {
        let p = pre(false);
        let plane = (p.height * p.width) as usize;
        let mut frame = textured(&p);
        // Red and green blown out everywhere, blue not: a colour cast, not a white-out.
        frame[..2 * plane].fill(1.0);
        assert_eq!(assess(&frame, &p, &HealthLimits::default()), None);
    }

    #[test]
    fn constant_frames_are_flat_whatever_their_level_and_depth() {
        let p = pre(false);
        let plane = (p.height * p.width) as usize;
        for level in [0.0, 0.5] {
            let mut frame = vec![level; p.frame_len()];
            // The depth plane does not count.
            for (i, v) in frame[3 * plane..].iter_mut().enumerate() {
                *v = i as f32 / plane as f32;
            }
            let got = assess(&frame, &p, &HealthLimits::default());
            assert!(
                matches!(got, Some(Unhealthy::Flat { std, .. }) if std < 1e-6),
                "level {level}: {got:?}"
            );
        }
        // An all-white frame is saturated first.
        let white = vec![1.0; p.frame_len()];
        assert_eq!(
            assess(&white, &p, &HealthLimits::default()).map(|u| u.cause()),
            Some("saturated")
        );
    }

    #[test]
    fn limits_at_their_extremes_turn_the_tests_off() {
        let p = pre(false);
        let off = HealthLimits {
            max_saturated_fraction: 1.0,
            min_rgb_std: 0.0,
        };
        assert_eq!(assess(&vec![1.0; p.frame_len()], &p, &off), None);
        assert_eq!(assess(&vec![0.0; p.frame_len()], &p, &off), None);
    }

    #[test]
    fn masked_inputs_short_frames_and_frames_without_rgb_are_not_judged() {
        let limits = HealthLimits::default();
        let masked = pre(true);
        assert_eq!(
            assess(&vec![1.0; masked.frame_len()], &masked, &limits),
            None
        );
        let p = pre(false);
        assert_eq!(assess(&vec![1.0; p.frame_len() - 1], &p, &limits), None);
        let mut depth_only = pre(false);
        depth_only.channels = vec![Channel::Depth];
        assert_eq!(
            assess(&vec![0.0; depth_only.frame_len()], &depth_only, &limits),
            None
        );
    }
}
