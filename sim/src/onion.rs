//! The onion-sorting world: conveyor, bin, onions (some blemished), a human expert whose right
//! hand is the end-effector, and a scripted sorting behaviour per episode.
//!
//! World frame: metres, z up; the expert stands at y = -0.15 facing +y, the conveyor runs along
//! x in front of them, the bin stands on the floor to their right (+x).

use crate::math::{Mat3, Vec3, bezier, smoothstep, v3};
use crate::render::{ObjectKind, Scene, Shape, Texture};
use crate::rng::{Rng, stream};

/// Location classes in spec order (`onion_loc`, `eef_loc`).
pub const LOCATIONS: [&str; 4] = ["at_home", "on_conveyor", "in_front", "at_bin"];
/// Status classes in spec order.
pub const STATUSES: [&str; 3] = ["blemished", "unblemished", "unknown"];
/// Action classes in spec order.
pub const ACTIONS: [&str; 4] = ["claim", "inspect", "place_in_bin", "place_on_conveyor"];

/// Most onions on the belt in one episode.
pub const MAX_ONIONS: usize = 9;

pub const AT_HOME: usize = 0;
pub const ON_CONVEYOR: usize = 1;
pub const IN_FRONT: usize = 2;
pub const AT_BIN: usize = 3;
pub const BLEMISHED: usize = 0;
pub const UNBLEMISHED: usize = 1;
pub const UNKNOWN: usize = 2;
pub const CLAIM: usize = 0;
pub const INSPECT: usize = 1;
pub const PLACE_IN_BIN: usize = 2;
pub const PLACE_ON_CONVEYOR: usize = 3;

const BELT_TOP_Z: f32 = 0.80;
const BELT_Y: f32 = 0.5;
const BIN_C: Vec3 = v3(0.78, -0.2, 0.0);
const BIN_HALF: f32 = 0.2;
const BIN_H: f32 = 0.5;
const BODY_Y: f32 = -0.15;
const HOME: Vec3 = v3(0.26, 0.02, 0.98);
const FRONT: Vec3 = v3(0.03, 0.16, 1.33);
/// Held onion centre relative to the hand centre: below and to the left of the palm, so that
/// neither hides the other from every view.
const HOLD_OFFSET: Vec3 = v3(-0.04, 0.02, -0.065);
/// Centre of the task, the point occluders hide from each camera.
pub const TASK_CENTER: Vec3 = v3(0.1, 0.25, 1.05);

/// A world region used for the location labels: an axis-aligned box.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Region {
    pub class: usize,
    pub lo: Vec3,
    pub hi: Vec3,
}

/// The four location regions. A point inside none of them takes the class of the nearest
/// region (distance to the box), so every frame has a label while the hand moves between them.
pub const REGIONS: [Region; 4] = [
    Region {
        class: ON_CONVEYOR,
        lo: v3(-1.6, 0.22, 0.75),
        hi: v3(1.6, 0.8, 1.12),
    },
    Region {
        class: IN_FRONT,
        lo: v3(-0.4, -0.1, 1.12),
        hi: v3(0.45, 0.42, 1.7),
    },
    Region {
        class: AT_BIN,
        lo: v3(0.5, -0.5, 0.0),
        hi: v3(1.06, 0.1, 0.85),
    },
    Region {
        class: AT_HOME,
        lo: v3(-0.1, -0.35, 0.75),
        hi: v3(0.5, 0.22, 1.12),
    },
];

/// Location class of a world point.
pub fn region_of(p: Vec3) -> usize {
    let mut best = (f32::MAX, AT_HOME);
    for r in &REGIONS {
        let q = p.max(r.lo).min(r.hi);
        let d = (p - q).length();
        if d == 0.0 {
            return r.class;
        }
        if d < best.0 {
            best = (d, r.class);
        }
    }
    best.1
}

#[derive(Debug, Clone, PartialEq)]
pub struct OnionInit {
    pub position: Vec3,
    pub radius: f32,
    pub rot: Mat3,
    pub blemished: bool,
    /// Blemish centre direction in the onion's frame.
    pub blemish_dir: Vec3,
    pub blemish_cos: f32,
}

/// One stretch of hand motion.
#[derive(Debug, Clone, PartialEq)]
struct Segment {
    t0: f64,
    t1: f64,
    from: Vec3,
    ctrl: Vec3,
    to: Vec3,
    action: usize,
    /// Radians the held onion spins about `spin_axis` over the segment (inspection).
    spin: f32,
    spin_axis: Vec3,
}

/// One onion's handling: claim .. place.
#[derive(Debug, Clone, PartialEq)]
pub struct Cycle {
    pub onion: usize,
    pub start_s: f64,
    pub grasp_s: f64,
    pub inspect_s: f64,
    pub place_s: f64,
    pub release_s: f64,
    pub end_s: f64,
    pub to_bin: bool,
    /// Where the onion comes to rest after release.
    pub rest: Vec3,
}

/// A scripted episode, derived from (seed, episode index) only.
#[derive(Debug, Clone, PartialEq)]
pub struct OnionEpisode {
    pub onions: Vec<OnionInit>,
    pub cycles: Vec<Cycle>,
    segments: Vec<Segment>,
    pub duration_s: f64,
}

/// Everything that moves, at one instant.
#[derive(Debug, Clone, PartialEq)]
pub struct OnionPose {
    pub hand: Vec3,
    pub body_x: f32,
    /// Position and rotation of each onion (the first `OnionEpisode::onions.len()` entries);
    /// a fixed array so that rendering a frame does not allocate.
    pub onions: [(Vec3, Mat3); MAX_ONIONS],
    pub action: usize,
    /// Index into `cycles` of the current cycle.
    pub cycle: usize,
}

fn random_rot(rng: &mut Rng) -> Mat3 {
    let a = rng.rangef(0.0, std::f32::consts::TAU);
    let b = rng.rangef(-1.2, 1.2);
    let c = rng.rangef(0.0, std::f32::consts::TAU);
    Mat3::rot_z(a)
        .mul_mat(&Mat3::rot_x(b))
        .mul_mat(&Mat3::rot_z(c))
}

fn jitter(rng: &mut Rng, p: Vec3, s: f32) -> Vec3 {
    p + v3(
        rng.rangef(-s, s),
        rng.rangef(-s, s),
        rng.rangef(-s * 0.5, s * 0.5),
    )
}

impl OnionEpisode {
    /// The script of episode `episode` of the world with `seed`, lasting `duration_s`.
    pub fn generate(seed: u64, episode: u64, duration_s: f64) -> Self {
        let mut rng = Rng::new(&[seed, stream::EPISODE, episode]);
        let n_cycles = ((duration_s / 9.5).round() as usize).max(1);
        let n_onions = (n_cycles + 1 + rng.below(2) as usize).min(MAX_ONIONS);
        // Onions spread along the belt within reach.
        let mut onions = Vec::with_capacity(n_onions);
        let span = 1.15f32;
        for i in 0..n_onions {
            let x = -0.6 + span * (i as f32 + 0.5) / n_onions as f32 + rng.rangef(-0.03, 0.03);
            let radius = rng.rangef(0.048, 0.06);
            let blemished = rng.chance(0.5);
            let phi = rng.rangef(0.0, std::f32::consts::TAU);
            let zc = rng.rangef(-0.5, 0.5);
            let s = (1.0 - zc * zc).sqrt();
            onions.push(OnionInit {
                position: v3(x, BELT_Y + rng.rangef(-0.09, 0.09), BELT_TOP_Z + radius),
                radius,
                rot: random_rot(&mut rng),
                blemished,
                blemish_dir: v3(s * phi.cos(), s * phi.sin(), zc),
                blemish_cos: rng.rangef(0.84, 0.9),
            });
        }
        // Order of handling: mostly nearest-first from the bin side, sometimes shuffled.
        let mut order: Vec<usize> = (0..n_onions).rev().collect();
        if rng.chance(0.5) {
            for i in (1..order.len()).rev() {
                let j = rng.below(i as u64 + 1) as usize;
                order.swap(i, j);
            }
        }
        // Every episode sorts both kinds when it handles two or more onions.
        let handled: Vec<usize> = order.iter().take(n_cycles).copied().collect();
        if handled.len() >= 2
            && handled
                .iter()
                .all(|&i| onions[i].blemished == onions[handled[0]].blemished)
        {
            let j = handled[rng.below(handled.len() as u64) as usize];
            onions[j].blemished = !onions[j].blemished;
        }
        let mut segments = Vec::new();
        let mut cycles = Vec::new();
        let mut t = 0.0f64;
        let mut hand = HOME;
        let mut returned = 0usize;
        let mut binned = 0usize;
        for &oi in order.iter().take(n_cycles) {
            let o = &onions[oi];
            let start = t;
            let mut seg = |t: &mut f64,
                           dur: f64,
                           from: Vec3,
                           to: Vec3,
                           lift: f32,
                           action: usize,
                           spin: f32,
                           axis: Vec3| {
                let mid = (from + to) * 0.5 + v3(0.0, 0.0, lift);
                segments.push(Segment {
                    t0: *t,
                    t1: *t + dur,
                    from,
                    ctrl: mid,
                    to,
                    action,
                    spin,
                    spin_axis: axis,
                });
                *t += dur;
            };
            // claim: pause, reach, grasp, lift home.
            let pause = rng.range(0.0, 0.6);
            seg(
                &mut t,
                pause.max(0.05),
                hand,
                hand,
                0.0,
                CLAIM,
                0.0,
                Vec3::Z,
            );
            let grasp = o.position - HOLD_OFFSET;
            let lift = rng.rangef(0.03, 0.14);
            seg(
                &mut t,
                rng.range(1.0, 1.8),
                hand,
                grasp,
                lift,
                CLAIM,
                0.0,
                Vec3::Z,
            );
            seg(
                &mut t,
                rng.range(0.25, 0.6),
                grasp,
                grasp,
                0.0,
                CLAIM,
                0.0,
                Vec3::Z,
            );
            let grasp_s = t;
            let home = jitter(&mut rng, HOME, 0.04);
            seg(
                &mut t,
                rng.range(0.8, 1.4),
                grasp,
                home,
                rng.rangef(0.05, 0.15),
                CLAIM,
                0.0,
                Vec3::Z,
            );
            // inspect: bring in front, rotate.
            let inspect_s = t;
            let front = jitter(&mut rng, FRONT, 0.05);
            seg(
                &mut t,
                rng.range(0.7, 1.2),
                home,
                front,
                rng.rangef(0.0, 0.08),
                INSPECT,
                0.0,
                Vec3::Z,
            );
            let turns = rng.rangef(0.8, 1.6) * std::f32::consts::TAU;
            let axis = v3(rng.rangef(-0.4, 0.4), rng.rangef(-0.4, 0.4), 1.0).normalize();
            let front2 = jitter(&mut rng, front, 0.03);
            seg(
                &mut t,
                rng.range(1.6, 3.0),
                front,
                front2,
                0.0,
                INSPECT,
                turns,
                axis,
            );
            // place.
            let place_s = t;
            let to_bin = o.blemished;
            let (action, drop_at, rest) = if to_bin {
                let inside = v3(rng.rangef(-0.1, 0.1), rng.rangef(-0.1, 0.1), 0.0);
                let above = BIN_C + inside + v3(0.0, 0.0, BIN_H + rng.rangef(0.1, 0.2));
                let stack = (binned % 3) as f32 * 0.03;
                binned += 1;
                (
                    PLACE_IN_BIN,
                    above,
                    BIN_C + inside + v3(0.0, 0.0, 0.03 + o.radius + stack),
                )
            } else {
                let k = returned;
                returned += 1;
                let spot = v3(
                    0.72 + 0.12 * (k % 3) as f32,
                    BELT_Y - 0.1 + 0.1 * ((k / 3) % 3) as f32,
                    BELT_TOP_Z + o.radius,
                );
                (PLACE_ON_CONVEYOR, spot - HOLD_OFFSET, spot)
            };
            seg(
                &mut t,
                rng.range(0.9, 1.6),
                front2,
                drop_at,
                rng.rangef(0.02, 0.12),
                action,
                0.0,
                Vec3::Z,
            );
            let release_s = t;
            seg(
                &mut t,
                rng.range(0.2, 0.4),
                drop_at,
                drop_at,
                0.0,
                action,
                0.0,
                Vec3::Z,
            );
            let back = jitter(&mut rng, HOME, 0.04);
            seg(
                &mut t,
                rng.range(0.8, 1.3),
                drop_at,
                back,
                rng.rangef(0.02, 0.1),
                action,
                0.0,
                Vec3::Z,
            );
            hand = back;
            cycles.push(Cycle {
                onion: oi,
                start_s: start,
                grasp_s,
                inspect_s,
                place_s,
                release_s,
                end_s: t,
                to_bin,
                rest,
            });
        }
        // Stretch or squeeze time so the episode lasts exactly `duration_s`.
        let scale = duration_s / t.max(1e-6);
        for s in &mut segments {
            s.t0 *= scale;
            s.t1 *= scale;
        }
        for c in &mut cycles {
            c.start_s *= scale;
            c.grasp_s *= scale;
            c.inspect_s *= scale;
            c.place_s *= scale;
            c.release_s *= scale;
            c.end_s *= scale;
        }
        OnionEpisode {
            onions,
            cycles,
            segments,
            duration_s,
        }
    }

    fn segment_at(&self, t: f64) -> usize {
        // Segments are contiguous and sorted.
        let i = self.segments.partition_point(|s| s.t1 <= t);
        i.min(self.segments.len().saturating_sub(1))
    }

    fn hand_at(&self, t: f64) -> (Vec3, usize) {
        let Some(s) = self.segments.get(self.segment_at(t)) else {
            return (HOME, CLAIM);
        };
        let u = smoothstep(((t - s.t0) / (s.t1 - s.t0).max(1e-9)) as f32);
        (bezier(s.from, s.ctrl, s.to, u), s.action)
    }

    /// Rotation accumulated by a held onion up to `t` (the spins of inspection segments).
    fn spin_until(&self, from_s: f64, t: f64) -> Mat3 {
        let mut m = Mat3::IDENTITY;
        for s in &self.segments {
            if s.spin == 0.0 || s.t1 <= from_s || s.t0 >= t {
                continue;
            }
            let u = smoothstep(((t.min(s.t1) - s.t0) / (s.t1 - s.t0).max(1e-9)) as f32);
            let r = Mat3::z_towards(s.spin_axis);
            let spin = r.mul_mat(&Mat3::rot_z(s.spin * u)).mul_mat(&r.transpose());
            m = spin.mul_mat(&m);
        }
        m
    }

    /// Index of the cycle running at `t`.
    pub fn cycle_at(&self, t: f64) -> usize {
        let i = self.cycles.partition_point(|c| c.end_s <= t);
        i.min(self.cycles.len().saturating_sub(1))
    }

    /// Poses of everything at episode time `t` seconds.
    pub fn pose_at(&self, t: f64) -> OnionPose {
        let (hand, action) = self.hand_at(t);
        let mut onions = [(Vec3::ZERO, Mat3::IDENTITY); MAX_ONIONS];
        for (slot, o) in onions.iter_mut().zip(&self.onions) {
            *slot = (o.position, o.rot);
        }
        for c in &self.cycles {
            if t < c.grasp_s {
                continue;
            }
            let o = &self.onions[c.onion];
            let offset = HOLD_OFFSET;
            let held_rot = |tt: f64| self.spin_until(c.grasp_s, tt).mul_mat(&o.rot);
            onions[c.onion] = if t < c.release_s {
                (hand + offset, held_rot(t))
            } else {
                let rot = held_rot(c.release_s);
                let (release_pos, _) = self.hand_at(c.release_s);
                let released = release_pos + offset;
                let fall = 0.35;
                let u = ((t - c.release_s) / fall).min(1.0) as f32;
                (released.lerp(c.rest, u * u), rot)
            };
        }
        let body_x = (hand.x * 0.35 - 0.02).clamp(-0.25, 0.3);
        OnionPose {
            hand,
            body_x,
            onions,
            action,
            cycle: self.cycle_at(t),
        }
    }

    /// Ground-truth class indices (onion_loc, eef_loc, status) and action at `t`.
    pub fn labels_at(&self, t: f64) -> ([usize; 3], usize, OnionPose) {
        let pose = self.pose_at(t);
        let Some(c) = self.cycles.get(pose.cycle) else {
            return ([ON_CONVEYOR, AT_HOME, UNKNOWN], CLAIM, pose);
        };
        let onion_pos = pose.onions[c.onion].0;
        // The status is known once inspection starts (the expert's own knowledge, as in the
        // IRL model): unknown while claiming.
        let status = if t < c.inspect_s {
            UNKNOWN
        } else if self.onions[c.onion].blemished {
            BLEMISHED
        } else {
            UNBLEMISHED
        };
        let onion_loc = region_of(onion_pos);
        let eef_loc = region_of(pose.hand);
        ([onion_loc, eef_loc, status], pose.action, pose)
    }

    /// Adds the world at `pose` to a scene; returns the hand's object id.
    pub fn add_to_scene(&self, pose: &OnionPose, scene: &mut Scene) -> u8 {
        scene.background = v3(0.55, 0.58, 0.62);
        scene.push(
            Shape::Plane {
                p: Vec3::ZERO,
                n: Vec3::Z,
            },
            v3(0.55, 0.52, 0.47),
            Texture::Checker {
                size: 0.5,
                contrast: 0.06,
            },
            0,
        );
        scene.push(
            Shape::Plane {
                p: v3(0.0, -1.6, 0.0),
                n: v3(0.0, 1.0, 0.0),
            },
            v3(0.72, 0.74, 0.7),
            Texture::Plain,
            0,
        );
        scene.push(
            Shape::Plane {
                p: v3(2.6, 0.0, 0.0),
                n: v3(-1.0, 0.0, 0.0),
            },
            v3(0.68, 0.7, 0.74),
            Texture::Plain,
            0,
        );
        // Conveyor: frame, belt, rails.
        scene.aabb(
            v3(-1.6, BELT_Y - 0.22, 0.0),
            v3(1.6, BELT_Y + 0.22, BELT_TOP_Z - 0.06),
            v3(0.3, 0.32, 0.35),
            0,
        );
        scene.push(
            Shape::Box {
                c: v3(0.0, BELT_Y, BELT_TOP_Z - 0.03),
                half: v3(1.6, 0.25, 0.03),
                rot: Mat3::IDENTITY,
            },
            v3(0.16, 0.17, 0.18),
            Texture::Stripes {
                axis: v3(1.0, 0.0, 0.0),
                period: 0.12,
                contrast: 0.25,
            },
            0,
        );
        for y in [BELT_Y - 0.27, BELT_Y + 0.27] {
            scene.aabb(
                v3(-1.6, y - 0.02, BELT_TOP_Z - 0.06),
                v3(1.6, y + 0.02, BELT_TOP_Z + 0.05),
                v3(0.7, 0.72, 0.75),
                0,
            );
        }
        // Bin: four walls and a bottom.
        let (c, hh, t) = (BIN_C, BIN_HALF, 0.02);
        let blue = v3(0.15, 0.33, 0.72);
        scene.aabb(c + v3(-hh, -hh, 0.0), c + v3(hh, hh, 0.03), blue * 0.8, 0);
        scene.aabb(c + v3(-hh, -hh, 0.0), c + v3(-hh + t, hh, BIN_H), blue, 0);
        scene.aabb(c + v3(hh - t, -hh, 0.0), c + v3(hh, hh, BIN_H), blue, 0);
        scene.aabb(c + v3(-hh, -hh, 0.0), c + v3(hh, -hh + t, BIN_H), blue, 0);
        scene.aabb(c + v3(-hh, hh - t, 0.0), c + v3(hh, hh, BIN_H), blue, 0);
        // The expert.
        let body = scene.object(ObjectKind::ExpertBody);
        let bx = pose.body_x;
        let lean = ((pose.hand.y - 0.15) * 0.25).clamp(0.0, 0.12);
        let hips = v3(bx, BODY_Y, 0.95);
        let neck = v3(bx, BODY_Y + lean, 1.42);
        let shirt = v3(0.86, 0.86, 0.84);
        let apron = v3(0.2, 0.45, 0.33);
        for s in [-0.09f32, 0.09] {
            scene.capsule(
                v3(bx + s, BODY_Y, 0.06),
                v3(bx + s, BODY_Y, 0.88),
                0.075,
                v3(0.22, 0.24, 0.32),
                body,
            );
        }
        scene.capsule(hips, neck, 0.17, apron, body);
        scene.sphere(
            neck + v3(0.0, 0.02, 0.23),
            0.105,
            v3(0.82, 0.64, 0.52),
            body,
        );
        scene.sphere(neck + v3(0.0, 0.0, 0.29), 0.095, v3(0.95, 0.95, 0.97), body); // hairnet
        let l_sh = neck + v3(-0.2, 0.0, -0.02);
        let l_el = l_sh + v3(-0.04, 0.06, -0.3);
        scene.capsule(l_sh, l_el, 0.048, shirt, body);
        scene.capsule(l_el, l_el + v3(0.06, 0.18, -0.12), 0.042, shirt, body);
        let r_sh = neck + v3(0.2, 0.0, -0.02);
        let hand = pose.hand;
        let (l1, l2) = (0.34f32, 0.34f32);
        let d = hand - r_sh;
        let dist = d.length();
        let elbow = if dist >= l1 + l2 - 1e-3 {
            r_sh + d * 0.5
        } else {
            let a = (dist * dist + l1 * l1 - l2 * l2) / (2.0 * dist);
            let h = (l1 * l1 - a * a).max(0.0).sqrt();
            let dn = d * (1.0 / dist);
            let pref = v3(0.45, -0.2, -1.0);
            let perp = (pref - dn * pref.dot(dn)).normalize();
            r_sh + dn * a + perp * h
        };
        scene.capsule(r_sh, elbow, 0.048, shirt, body);
        scene.capsule(elbow, hand, 0.042, shirt, body);
        let hand_id = scene.object(ObjectKind::Hand);
        let glove = v3(0.35, 0.3, 0.85);
        scene.sphere(hand, 0.05, glove, hand_id);
        scene.capsule(
            hand + v3(0.0, 0.02, 0.0),
            hand + HOLD_OFFSET * 0.6 + v3(0.0, 0.03, 0.0),
            0.022,
            glove,
            hand_id,
        );
        // Onions.
        for (i, (o, (p, rot))) in self.onions.iter().zip(&pose.onions).enumerate() {
            let id = scene.object(ObjectKind::Onion {
                index: i as u8,
                blemished: o.blemished,
            });
            scene.push(
                Shape::Sphere { c: *p, r: o.radius },
                v3(0.8, 0.6, 0.32),
                Texture::Onion {
                    rot: *rot,
                    blemish_dir: o.blemish_dir,
                    blemish_cos: o.blemish_cos,
                    blemished: o.blemished,
                },
                id,
            );
        }
        hand_id
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn regions_classify_the_script_waypoints() {
        assert_eq!(region_of(HOME), AT_HOME);
        assert_eq!(region_of(FRONT), IN_FRONT);
        assert_eq!(region_of(v3(0.0, BELT_Y, BELT_TOP_Z + 0.05)), ON_CONVEYOR);
        assert_eq!(region_of(BIN_C + v3(0.0, 0.0, 0.1)), AT_BIN);
        assert_eq!(region_of(BIN_C + v3(0.0, 0.0, BIN_H + 0.15)), AT_BIN);
    }

    #[test]
    fn episodes_fill_their_duration_and_are_reproducible() {
        for ep in 0..20 {
            let e = OnionEpisode::generate(3, ep, 40.0);
            assert_eq!(e, OnionEpisode::generate(3, ep, 40.0));
            assert!(!e.cycles.is_empty());
            let last = e.cycles.last().unwrap();
            assert!((last.end_s - 40.0).abs() < 1e-6);
            assert!(e.onions.len() > e.cycles.len());
        }
        assert_ne!(
            OnionEpisode::generate(3, 0, 40.0),
            OnionEpisode::generate(3, 1, 40.0)
        );
    }

    #[test]
    fn held_onion_follows_the_hand_and_released_onion_rests() {
        let e = OnionEpisode::generate(1, 0, 40.0);
        let c = &e.cycles[0];
        let mid = (c.inspect_s + c.place_s) * 0.5;
        let p = e.pose_at(mid);
        assert!((p.onions[c.onion].0 - p.hand).length() < 0.08);
        let after = e.pose_at(c.end_s - 0.01);
        assert!((after.onions[c.onion].0 - c.rest).length() < 1e-4);
    }
}
