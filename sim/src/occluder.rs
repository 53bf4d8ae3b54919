//! Occluders (walking workers, carts, overhead crates) that pass between one camera and the
//! task at random times. Each camera has its own schedule, a pure function of
//! (seed, camera, time slot); the occluders are real world objects, seen by every camera.

use crate::math::{Vec3, v3};
use crate::render::{ObjectKind, Scene};
use crate::rng::{Rng, stream};

/// Length of one scheduling slot; at most one occluder event per camera per slot.
pub const SLOT_S: f64 = 10.0;
const CROSS_S: f64 = 1.4;
const LATERAL_M: f32 = 1.5;
const EVENT_PROB: f64 = 0.7;
/// Seconds of an event's crossing that, on average, also cover the target.
const CROSS_COVER_S: f64 = 0.5;

/// What kind of thing passes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OccluderKind {
    Walker,
    Cart,
    /// A crate on an overhead rail, for cameras mounted high.
    Overhead,
}

/// Where a camera's occluders pass: a stopping point on the line of sight to the task.
#[derive(Debug, Clone, PartialEq)]
pub struct OccluderPath {
    /// Stop point: on the floor below the line of sight (walker, cart) or in the air (overhead).
    pub anchor: Vec3,
    /// Unit horizontal direction across the line of sight along which occluders move.
    pub lateral: Vec3,
    pub kinds: Vec<OccluderKind>,
}

impl OccluderPath {
    /// A path crossing the line of sight from `camera` to `target` at `distance_m` (3D) from the
    /// camera.
    pub fn across(camera: Vec3, target: Vec3, distance_m: f32, kinds: Vec<OccluderKind>) -> Self {
        let los = (target - camera).normalize();
        let p = camera + los * distance_m;
        let flat = v3(los.x, los.y, 0.0).normalize();
        let lateral = v3(-flat.y, flat.x, 0.0);
        let overhead = kinds.iter().all(|k| *k == OccluderKind::Overhead);
        let anchor = if overhead { p } else { v3(p.x, p.y, 0.0) };
        OccluderPath {
            anchor,
            lateral,
            kinds,
        }
    }
}

/// An occluder at one instant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OccluderInstance {
    pub kind: OccluderKind,
    /// Reference point (floor point or crate centre).
    pub position: Vec3,
    /// Unit direction of motion.
    pub heading: Vec3,
    pub color: Vec3,
    /// Height of the cart's crate stack (carts only).
    pub height_m: f32,
}

/// The occluder of camera `camera` at world time `t_s`, if one is passing.
pub fn occluder_at(
    seed: u64,
    camera: usize,
    t_s: f64,
    rate: f64,
    path: &OccluderPath,
) -> Option<OccluderInstance> {
    if rate <= 0.0 || t_s < 0.0 || path.kinds.is_empty() {
        return None;
    }
    let slot = (t_s / SLOT_S).floor();
    let local = t_s - slot * SLOT_S;
    let mut rng = Rng::new(&[seed, stream::OCCLUDER, camera as u64, slot as u64]);
    let max_dwell = SLOT_S - 2.0 * CROSS_S - 0.2;
    let q = (rate * SLOT_S / (0.3 + CROSS_COVER_S)).clamp(0.0, EVENT_PROB);
    let mean_dwell = (rate * SLOT_S / q - CROSS_COVER_S).clamp(0.3, max_dwell);
    let active = rng.chance(q);
    let dwell = (mean_dwell * rng.range(0.5, 1.5)).min(max_dwell);
    let start = rng.range(0.0, SLOT_S - 2.0 * CROSS_S - dwell);
    let kind = path.kinds[rng.below(path.kinds.len() as u64) as usize];
    let stop = rng.rangef(-0.15, 0.15);
    let sway = rng.rangef(0.0, 0.1);
    let color = v3(
        rng.rangef(0.2, 0.9),
        rng.rangef(0.2, 0.8),
        rng.rangef(0.2, 0.9),
    );
    let height_m = rng.rangef(1.25, 1.6);
    let dir = if rng.chance(0.5) { 1.0 } else { -1.0 };
    if !active {
        return None;
    }
    let e = local - start;
    let total = 2.0 * CROSS_S + dwell;
    if e < 0.0 || e > total {
        return None;
    }
    let offset = if e < CROSS_S {
        let a = (e / CROSS_S) as f32;
        LATERAL_M + (stop - LATERAL_M) * a
    } else if e < CROSS_S + dwell {
        let u = ((e - CROSS_S) / dwell.max(1e-3)) as f32;
        stop + sway * (u * std::f32::consts::TAU).sin()
    } else {
        let a = ((e - CROSS_S - dwell) / CROSS_S) as f32;
        stop + (-LATERAL_M - stop) * a
    } * dir;
    Some(OccluderInstance {
        kind,
        position: path.anchor + path.lateral * offset,
        heading: path.lateral * -dir,
        color,
        height_m,
    })
}

/// Adds an occluder's primitives to a scene.
pub fn add_to_scene(scene: &mut Scene, camera: usize, occ: &OccluderInstance) {
    let id = scene.object(ObjectKind::Occluder {
        camera: camera as u8,
    });
    let p = occ.position;
    let side = v3(-occ.heading.y, occ.heading.x, 0.0);
    match occ.kind {
        OccluderKind::Walker => {
            let skin = v3(0.8, 0.62, 0.5);
            let trousers = v3(0.2, 0.22, 0.3);
            for s in [-0.09f32, 0.09] {
                scene.capsule(
                    p + side * s + v3(0.0, 0.0, 0.06),
                    p + side * s + v3(0.0, 0.0, 0.85),
                    0.07,
                    trousers,
                    id,
                );
            }
            scene.capsule(
                p + v3(0.0, 0.0, 0.95),
                p + v3(0.0, 0.0, 1.4),
                0.19,
                occ.color,
                id,
            );
            for s in [-0.25f32, 0.25] {
                scene.capsule(
                    p + side * s + v3(0.0, 0.0, 1.42),
                    p + side * (s * 1.1) + v3(0.0, 0.0, 0.92),
                    0.05,
                    occ.color,
                    id,
                );
            }
            scene.sphere(p + v3(0.0, 0.0, 1.64), 0.11, skin, id);
            if occ.height_m > 1.42 {
                // Carrying a box in front of the chest.
                let b = p + v3(0.0, 0.0, 1.15);
                scene.aabb(
                    b - v3(0.3, 0.3, 0.2),
                    b + v3(0.3, 0.3, 0.2),
                    v3(0.62, 0.48, 0.3),
                    id,
                );
            }
        }
        OccluderKind::Cart => {
            let h = occ.height_m;
            let c = p + v3(0.0, 0.0, 0.3);
            scene.aabb(
                c - v3(0.4, 0.4, 0.04),
                c + v3(0.4, 0.4, 0.04),
                v3(0.35, 0.35, 0.38),
                id,
            );
            for (dx, dy) in [(-0.3f32, -0.3f32), (0.3, -0.3), (-0.3, 0.3), (0.3, 0.3)] {
                scene.sphere(p + v3(dx, dy, 0.09), 0.09, v3(0.1, 0.1, 0.1), id);
            }
            scene.aabb(
                c + v3(-0.35, -0.35, 0.04),
                c + v3(0.35, 0.35, h - 0.3),
                occ.color,
                id,
            );
            scene.aabb(
                c + v3(-0.33, -0.33, h - 0.3),
                c + v3(0.33, 0.33, h - 0.2),
                occ.color * 0.7,
                id,
            );
        }
        OccluderKind::Overhead => {
            let half = v3(0.3, 0.3, 0.25);
            scene.aabb(p - half, p + half, occ.color, id);
            scene.capsule(
                p + v3(0.0, 0.0, 0.25),
                p + v3(0.0, 0.0, 1.5),
                0.025,
                v3(0.3, 0.3, 0.3),
                id,
            );
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn path() -> OccluderPath {
        OccluderPath::across(
            v3(0.0, 3.0, 1.5),
            v3(0.0, 0.0, 1.0),
            1.2,
            vec![OccluderKind::Walker, OccluderKind::Cart],
        )
    }

    #[test]
    fn schedule_is_a_pure_function_and_rate_is_roughly_honoured() {
        let p = path();
        for rate in [0.15, 0.3] {
            let n = 20_000;
            let mut near = 0;
            for i in 0..n {
                let t = i as f64 * 0.1;
                let a = occluder_at(7, 1, t, rate, &p);
                assert_eq!(a, occluder_at(7, 1, t, rate, &p));
                if a.is_some_and(|o| (o.position - p.anchor).length() < 0.4) {
                    near += 1;
                }
            }
            let frac = near as f64 / n as f64;
            assert!((frac - rate).abs() < 0.08, "rate {rate}: {frac}");
        }
        assert!(occluder_at(7, 1, 5.0, 0.0, &p).is_none());
    }

    #[test]
    fn cameras_have_independent_schedules() {
        let p = path();
        let diff = (0..2000)
            .filter(|i| {
                let t = *i as f64 * 0.1;
                occluder_at(7, 0, t, 0.3, &p).is_some() != occluder_at(7, 1, t, 0.3, &p).is_some()
            })
            .count();
        assert!(diff > 100, "{diff}");
    }
}
