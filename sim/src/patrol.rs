//! The patrolling world: an L-shaped hallway of 1 m cells and two robots following patrol
//! routes with random stops, watched from the attacker's two vantage points.
//!
//! Map: the long hallway is cells x 0..12, y 0..2 (x east); the short hallway cells x 10..12,
//! y 2..8 (y north). Robot A patrols the long hallway on the lane y = 0.5; robot B comes down
//! the short hallway on x = 10.5, then patrols west along y = 1.5 and back.

use std::f32::consts::{FRAC_PI_2, PI};

use crate::math::{Mat3, Vec3, v3};
use crate::render::{ObjectKind, Scene, Shape, Texture};
use crate::rng::{Rng, stream};

pub const HEADINGS: [&str; 4] = ["north", "south", "east", "west"];
pub const ACTIONS: [&str; 4] = ["move_forward", "turn_left", "turn_right", "stop"];
pub const NORTH: usize = 0;
pub const SOUTH: usize = 1;
pub const EAST: usize = 2;
pub const WEST: usize = 3;
pub const MOVE_FORWARD: usize = 0;
pub const TURN_LEFT: usize = 1;
pub const TURN_RIGHT: usize = 2;
pub const STOP: usize = 3;
pub const GRID_X: usize = 12;
pub const GRID_Y: usize = 8;
const WALL_H: f32 = 1.4;

/// Robot routes as cycles of waypoints (cell centres).
fn route(robot: usize) -> &'static [(f32, f32)] {
    match robot {
        0 => &[(1.5, 0.5), (11.5, 0.5)],
        _ => &[(10.5, 7.5), (10.5, 1.5), (3.5, 1.5), (10.5, 1.5)],
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Motion {
    Move { from: Vec3, to: Vec3 },
    Turn { from_yaw: f32, to_yaw: f32 },
    Stop,
}

#[derive(Debug, Clone, Copy, PartialEq)]
struct Seg {
    t0: f64,
    t1: f64,
    motion: Motion,
    pos: Vec3,
    yaw: f32,
}

/// One robot's script for one episode.
#[derive(Debug, Clone, PartialEq)]
pub struct RobotScript {
    segs: Vec<Seg>,
}

/// A robot's continuous pose and discrete labels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RobotPose {
    pub position: Vec3,
    /// Radians, 0 = east, counter-clockwise.
    pub yaw: f32,
    /// Class indices (x, y, heading) and action.
    pub state: [usize; 3],
    pub action: usize,
}

fn heading_of(yaw: f32) -> usize {
    let q = ((yaw / FRAC_PI_2).round() as i64).rem_euclid(4);
    match q {
        0 => EAST,
        1 => NORTH,
        2 => WEST,
        _ => SOUTH,
    }
}

fn yaw_towards(d: Vec3) -> f32 {
    d.y.atan2(d.x)
}

fn wrap(a: f32) -> f32 {
    let mut a = a % (2.0 * PI);
    if a > PI {
        a -= 2.0 * PI;
    }
    if a < -PI {
        a += 2.0 * PI;
    }
    a
}

impl RobotScript {
    /// Script of `robot` in episode `episode`, covering at least `duration_s`.
    pub fn generate(seed: u64, episode: u64, robot: usize, duration_s: f64) -> Self {
        let mut rng = Rng::new(&[seed, stream::ROBOT, episode, robot as u64]);
        let wps = route(robot);
        let speed = rng.range(0.35, 0.55);
        let turn_s = rng.range(1.0, 1.5);
        let stop_p = rng.range(0.04, 0.12);
        let mut k = rng.below(wps.len() as u64) as usize;
        let start = wps[k];
        let next = wps[(k + 1) % wps.len()];
        let mut pos = v3(start.0, start.1, 0.0);
        let mut yaw = yaw_towards(v3(next.0 - start.0, next.1 - start.1, 0.0));
        let mut t = 0.0;
        let mut segs = Vec::new();
        let mut push = |t: &mut f64, dur: f64, motion: Motion, pos: Vec3, yaw: f32| {
            segs.push(Seg {
                t0: *t,
                t1: *t + dur,
                motion,
                pos,
                yaw,
            });
            *t += dur;
        };
        if rng.chance(0.5) {
            push(&mut t, rng.range(0.5, 3.0), Motion::Stop, pos, yaw);
        }
        while t < duration_s {
            let target = wps[(k + 1) % wps.len()];
            let target = v3(target.0, target.1, 0.0);
            let dir = yaw_towards(target - pos);
            let dyaw = wrap(dir - yaw);
            if dyaw.abs() > 0.1 {
                // Turn on the spot in 90 degree steps; a half turn goes either way.
                let steps = (dyaw.abs() / FRAC_PI_2).round().max(1.0) as i32;
                let sign = if steps == 2 {
                    if rng.chance(0.5) { 1.0 } else { -1.0 }
                } else {
                    dyaw.signum()
                };
                for _ in 0..steps {
                    let to = yaw + sign * FRAC_PI_2;
                    push(
                        &mut t,
                        turn_s * rng.range(0.85, 1.15),
                        Motion::Turn {
                            from_yaw: yaw,
                            to_yaw: to,
                        },
                        pos,
                        yaw,
                    );
                    yaw = wrap(to);
                }
            }
            // Move cell by cell, sometimes stopping at a cell centre.
            let cells = (target - pos).length().round() as i32;
            let step = (target - pos) * (1.0 / cells.max(1) as f32);
            for _ in 0..cells {
                let to = pos + step;
                push(
                    &mut t,
                    1.0 / speed * rng.range(0.9, 1.1),
                    Motion::Move { from: pos, to },
                    pos,
                    yaw,
                );
                pos = to;
                if rng.chance(stop_p) {
                    push(&mut t, rng.range(0.6, 2.5), Motion::Stop, pos, yaw);
                }
            }
            k = (k + 1) % wps.len();
        }
        RobotScript { segs }
    }

    /// Pose and labels at episode time `t` seconds.
    pub fn pose_at(&self, t: f64) -> RobotPose {
        let i = self
            .segs
            .partition_point(|s| s.t1 <= t)
            .min(self.segs.len().saturating_sub(1));
        let Some(s) = self.segs.get(i) else {
            return RobotPose {
                position: Vec3::ZERO,
                yaw: 0.0,
                state: [0, 0, EAST],
                action: STOP,
            };
        };
        let u = (((t - s.t0) / (s.t1 - s.t0).max(1e-9)) as f32).clamp(0.0, 1.0);
        let (position, yaw, action) = match s.motion {
            Motion::Move { from, to } => (from.lerp(to, u), s.yaw, MOVE_FORWARD),
            Motion::Turn { from_yaw, to_yaw } => {
                let a = if to_yaw > from_yaw {
                    TURN_LEFT
                } else {
                    TURN_RIGHT
                };
                (s.pos, from_yaw + (to_yaw - from_yaw) * u, a)
            }
            Motion::Stop => (s.pos, s.yaw, STOP),
        };
        let x = (position.x.floor().max(0.0) as usize).min(GRID_X - 1);
        let y = (position.y.floor().max(0.0) as usize).min(GRID_Y - 1);
        RobotPose {
            position,
            yaw,
            state: [x, y, heading_of(yaw)],
            action,
        }
    }
}

/// Adds the hallway to a scene.
pub fn add_map(scene: &mut Scene) {
    scene.background = v3(0.78, 0.8, 0.84);
    scene.push(
        Shape::Plane {
            p: Vec3::ZERO,
            n: Vec3::Z,
        },
        v3(0.6, 0.58, 0.55),
        Texture::Checker {
            size: 0.5,
            contrast: 0.08,
        },
        0,
    );
    let wall = v3(0.85, 0.82, 0.72);
    let t = 0.1;
    // Long hallway: south wall, west end, north wall with the doorway of camera 1.
    scene.aabb(v3(-t, -t, 0.0), v3(12.0 + t, 0.0, WALL_H), wall, 0);
    scene.aabb(v3(-t, 0.0, 0.0), v3(0.0, 2.0, WALL_H), wall * 0.95, 0);
    scene.aabb(v3(-t, 2.0, 0.0), v3(4.1, 2.0 + t, WALL_H), wall, 0);
    scene.aabb(v3(4.9, 2.0, 0.0), v3(10.0, 2.0 + t, WALL_H), wall, 0);
    // Short hallway.
    scene.aabb(
        v3(12.0, -t, 0.0),
        v3(12.0 + t, 8.0 + t, WALL_H),
        wall * 0.92,
        0,
    );
    scene.aabb(
        v3(10.0 - t, 2.0, 0.0),
        v3(10.0, 8.0, WALL_H),
        wall * 0.97,
        0,
    );
    scene.aabb(v3(10.0, 8.0, 0.0), v3(12.0, 8.0 + t, WALL_H), wall * 0.9, 0);
    // Doors as landmarks.
    let door = v3(0.42, 0.3, 0.22);
    for x in [1.5f32, 7.0] {
        scene.aabb(v3(x, 0.0, 0.0), v3(x + 0.9, 0.03, 1.2), door, 0);
    }
    scene.aabb(v3(8.0, 1.97, 0.0), v3(8.9, 2.0, 1.2), door, 0);
    scene.aabb(v3(11.97, 4.0, 0.0), v3(12.0, 4.9, 1.2), door * 1.2, 0);
    scene.aabb(v3(10.0, 6.0, 0.0), v3(10.03, 6.9, 1.2), door * 0.8, 0);
}

/// Adds a robot (a TurtleBot-like base, mast and camera) to a scene.
///
/// The heading is visible from any side: the base and the top plate are split across the
/// robot's axis into a light front half and a dark rear half of the robot's own hue (so the
/// tracker's colour identity still tells the two robots apart), the sensor bar sits on the
/// rear half and a yellow camera ball on the front. A camera sees a robot coming towards it
/// light, going away dark, and crossing with its light half leading.
pub fn add_robot(scene: &mut Scene, index: usize, pose: &RobotPose) -> u8 {
    let id = scene.object(ObjectKind::Robot { index: index as u8 });
    let color = if index == 0 {
        v3(0.8, 0.2, 0.18)
    } else {
        v3(0.2, 0.35, 0.85)
    };
    // Brighter and darker in the same proportions on R, G and B, so the hue stays.
    let front_color = color * 1.25;
    let rear_color = color * 0.45;
    let rot = Mat3::rot_z(pose.yaw);
    let p = pose.position;
    let fwd = rot.mul_vec(v3(1.0, 0.0, 0.0));
    // Two halves along the robot's axis: base (half height 0.055 at 0.075) and top plate
    // (half height 0.012 at 0.33).
    for (z, half_len, half_h, scale) in [(0.075, 0.17, 0.055, 1.0), (0.33, 0.15, 0.012, 1.15)] {
        for (side, c) in [(1.0f32, front_color), (-1.0, rear_color)] {
            scene.push(
                Shape::Box {
                    c: p + fwd * (side * half_len * 0.5) + v3(0.0, 0.0, z),
                    half: v3(half_len * 0.5, half_len, half_h),
                    rot,
                },
                c * scale,
                Texture::Plain,
                id,
            );
        }
    }
    scene.capsule(
        p + v3(0.0, 0.0, 0.13),
        p + v3(0.0, 0.0, 0.33),
        0.03,
        v3(0.7, 0.7, 0.72),
        id,
    );
    scene.push(
        Shape::Box {
            c: p - fwd * 0.08 + v3(0.0, 0.0, 0.37),
            half: v3(0.03, 0.13, 0.025),
            rot,
        },
        v3(0.08, 0.08, 0.08),
        Texture::Plain,
        id,
    );
    scene.sphere(
        p + fwd * 0.17 + v3(0.0, 0.0, 0.1),
        0.035,
        v3(0.95, 0.85, 0.1),
        id,
    );
    id
}

#[cfg(test)]
mod tests {
    use mvsa_domain::RgbdFrame;

    use super::*;
    use crate::render::{Camera, RenderOpts, pick, render};

    #[test]
    fn robots_stay_in_the_hallway_and_headings_follow_motion() {
        for robot in 0..2 {
            let s = RobotScript::generate(5, 0, robot, 60.0);
            let mut t = 0.0;
            while t < 60.0 {
                let p = s.pose_at(t);
                let in_long = p.position.y >= 0.0
                    && p.position.y <= 2.0
                    && p.position.x >= 0.0
                    && p.position.x <= 12.0;
                let in_short = p.position.x >= 10.0
                    && p.position.x <= 12.0
                    && p.position.y >= 0.0
                    && p.position.y <= 8.0;
                assert!(in_long || in_short, "{:?}", p.position);
                if p.action == MOVE_FORWARD {
                    let q = s.pose_at(t + 0.05);
                    if q.action == MOVE_FORWARD {
                        let d = q.position - p.position;
                        let expected = match p.state[2] {
                            NORTH => d.y > 0.0,
                            SOUTH => d.y < 0.0,
                            EAST => d.x > 0.0,
                            _ => d.x < 0.0,
                        };
                        assert!(expected, "heading {} but moving {:?}", p.state[2], d);
                    }
                }
                t += 0.1;
            }
        }
    }

    /// Robot A at the origin heading `yaw`, seen from `eye`: the mean RGB of its pixels, and
    /// how far (in columns) its light pixels lean from its centre (the luma-weighted mean column
    /// minus the mean column), with the camera.
    fn robot_pixels(yaw: f32, eye: Vec3) -> (Vec3, f32, Camera) {
        let pose = RobotPose {
            position: Vec3::ZERO,
            yaw,
            state: [0, 0, heading_of(yaw)],
            action: STOP,
        };
        let mut scene = Scene::new();
        let id = add_robot(&mut scene, 0, &pose);
        let cam = Camera::look_at(eye, v3(0.0, 0.0, 0.2), 30.0, 160, 96);
        let mut frame = RgbdFrame::new(160, 96, 1000);
        render(&scene, &cam, &RenderOpts::default(), &mut frame);
        let (mut rgb_sum, mut n, mut u_sum, mut lu_sum, mut l_sum) =
            (Vec3::ZERO, 0.0, 0.0, 0.0, 0.0);
        for v in 0..96 {
            for u in 0..160 {
                let centre = (u as f32 + 0.5, v as f32 + 0.5);
                if pick(&scene, &cam, centre.0, centre.1).map(|(o, _)| o) != Some(id) {
                    continue;
                }
                let o = (v * 160 + u) * 3;
                let c = v3(
                    frame.rgb[o] as f32,
                    frame.rgb[o + 1] as f32,
                    frame.rgb[o + 2] as f32,
                ) * (1.0 / 255.0);
                let luma = (c.x + c.y + c.z) / 3.0;
                rgb_sum = rgb_sum + c;
                n += 1.0;
                u_sum += centre.0;
                lu_sum += luma * centre.0;
                l_sum += luma;
            }
        }
        assert!(n > 100.0, "the robot covers {n} pixels");
        (rgb_sum * (1.0 / n), lu_sum / l_sum - u_sum / n, cam)
    }

    #[test]
    fn a_robots_heading_shows_in_its_colours_from_any_side() {
        let luma = |c: Vec3| (c.x + c.y + c.z) / 3.0;
        // From a low camera like cam2's, 2.5 m away: coming towards it the robot is light,
        // going away dark, and both keep robot A's red hue (the tracker's identity colour).
        let eye = v3(2.5, 0.0, 0.6);
        let (towards, _, _) = robot_pixels(0.0, eye);
        let (away, _, _) = robot_pixels(PI, eye);
        assert!(
            luma(towards) > 1.5 * luma(away),
            "towards {towards:?}, away {away:?}"
        );
        for c in [towards, away] {
            assert!(c.x > c.y && c.x > c.z, "not red: {c:?}");
        }
        // Crossing the view, seen from the north: the light pixels lean to the front's side
        // of the image, and turned round, to the other side.
        let eye = v3(0.0, 2.5, 0.6);
        let (_, lean_east, cam) = robot_pixels(0.0, eye);
        let (_, lean_west, _) = robot_pixels(PI, eye);
        let east_u = cam.project(v3(0.3, 0.0, 0.2)).unwrap().0;
        let west_u = cam.project(v3(-0.3, 0.0, 0.2)).unwrap().0;
        let east_side = (east_u - west_u).signum();
        assert!(
            lean_east * east_side > 1.0,
            "heading east, light pixels lean {lean_east} px"
        );
        assert!(
            lean_west * east_side < -1.0,
            "heading west, light pixels lean {lean_west} px"
        );
    }

    #[test]
    fn all_actions_occur() {
        let mut seen = [false; 4];
        for ep in 0..4 {
            for robot in 0..2 {
                let s = RobotScript::generate(9, ep, robot, 60.0);
                for i in 0..600 {
                    seen[s.pose_at(i as f64 * 0.1).action] = true;
                }
            }
        }
        assert_eq!(seen, [true; 4]);
    }
}
