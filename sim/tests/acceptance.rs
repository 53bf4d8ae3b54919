//! Acceptance tests of issue 3: determinism, label consistency, occlusion, dataset round trip.
// Helpers outside #[test] functions are not covered by clippy.toml's allow-unwrap-in-tests.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;

use mvsa_domain::Dataset;
use mvsa_sim::generate::{self, GenerateConfig, flags};
use mvsa_sim::onion::{self, AT_BIN, CLAIM, INSPECT, PLACE_IN_BIN, PLACE_ON_CONVEYOR, UNKNOWN};
use mvsa_sim::render::ObjectKind;
use mvsa_sim::{BoxClass, World, WorldParams};

const SEC: i64 = 1_000_000_000;
const STEP: i64 = 100_000_000;

fn onion_world(seed: u64, params: WorldParams) -> World {
    World::from_name("onion_sorting", seed, params).unwrap()
}

#[test]
fn same_seed_gives_identical_frames_and_one_camera_alone_equals_all() {
    for domain in ["onion_sorting", "patrol"] {
        let a = World::from_name(domain, 11, WorldParams::default()).unwrap();
        let b = World::from_name(domain, 11, WorldParams::default()).unwrap();
        let other = World::from_name(domain, 12, WorldParams::default()).unwrap();
        let n = a.cameras().len();
        for t in [0, 3 * SEC + 7, 41 * SEC, 97 * SEC + 123_456] {
            // World `a` renders every camera in turn; world `b` renders only the last one, at
            // this time only (like a separate edge agent).
            let mut fa = a.new_frame();
            for c in 0..n {
                a.render(c, t, &mut fa).unwrap();
            }
            let mut fb = b.new_frame();
            b.render(n - 1, t, &mut fb).unwrap();
            assert_eq!(fa, fb, "{domain} t={t}");
            let mut fo = other.new_frame();
            other.render(n - 1, t, &mut fo).unwrap();
            assert_ne!(fa.rgb, fo.rgb, "another seed gives another world");
            // Labelled rendering produces the same pixels as plain rendering.
            let mut fl = a.new_frame();
            a.render_labelled(n - 1, t, &mut fl).unwrap();
            assert_eq!(fl, fb);
            assert_eq!(a.labels_at(t), b.labels_at(t));
        }
    }
}

fn files(root: &Path) -> Vec<(String, Vec<u8>)> {
    let mut out = Vec::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                let rel = p.strip_prefix(root).unwrap().display().to_string();
                out.push((rel, std::fs::read(&p).unwrap()));
            }
        }
    }
    out.sort();
    out
}

fn small_params() -> WorldParams {
    WorldParams {
        width: 80,
        height: 48,
        episode_s: Some(6.0),
        ..WorldParams::default()
    }
}

#[test]
fn generated_datasets_are_byte_identical_and_read_back() {
    let dirs = [tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap()];
    let params = WorldParams {
        degradations: vec![
            "side:drop=0.3@0s".parse().unwrap(),
            "top:jitter=20@0s".parse().unwrap(),
        ],
        ..small_params()
    };
    let world = onion_world(5, params);
    let cfg = GenerateConfig {
        episodes: 2,
        first_episode: 3,
        ..GenerateConfig::default()
    };
    for d in &dirs {
        let out = d.path().join("ds");
        generate::generate(&world, &out, &cfg).unwrap();
    }
    let (a, b) = (
        files(&dirs[0].path().join("ds")),
        files(&dirs[1].path().join("ds")),
    );
    assert!(a.len() > 300);
    assert_eq!(a, b);

    // Round trip: every decoded frame equals a fresh render at its capture time.
    let ds = Dataset::open(&dirs[0].path().join("ds")).unwrap();
    assert_eq!(ds.episodes().len(), 2);
    assert_eq!(ds.episodes()[0].id, "ep000003");
    assert_eq!(ds.spec().digest(), world.spec().digest());
    let mut frame = world.new_frame();
    let mut dropped = 0;
    for (ei, ep) in ds.episodes().iter().enumerate() {
        assert_eq!(ep.steps.len(), 60);
        for step in ds.steps(ei) {
            let step = step.unwrap();
            let rec = step.record;
            assert_eq!(
                rec.t_ns,
                world.episode_start_ns(3 + ei as u64) + rec.step as i64 * STEP
            );
            let truth = world.labels_at(rec.t_ns);
            let classes = rec.classes(ds.spec()).unwrap();
            assert_eq!(
                classes[0].state.as_deref(),
                Some(&truth.experts[0].state[..])
            );
            assert_eq!(classes[0].action, Some(truth.experts[0].action));
            for (c, f) in step.frames.iter().enumerate() {
                let cam = &world.camera_names()[c];
                let cs = &rec.cameras[*cam];
                match f {
                    None => {
                        dropped += 1;
                        assert!(cs.capture_ns.is_none());
                    }
                    Some(f) => {
                        let t = cs.capture_ns.unwrap();
                        if c == 2 {
                            assert!((t - rec.t_ns).abs() <= 20_000_000);
                        } else {
                            assert_eq!(t, rec.t_ns);
                        }
                        world.render(c, t, &mut frame).unwrap();
                        assert_eq!(f, &frame);
                    }
                }
            }
        }
    }
    assert!(dropped > 10, "{dropped}");
}

#[test]
fn action_sequence_follows_the_script_grammar() {
    let world = onion_world(2, WorldParams::default());
    let ep_ns = world.episode_duration_ns();
    for k in 0..12u64 {
        let mut runs: Vec<(usize, usize)> = Vec::new(); // (action, status at the run's end)
        let mut t = world.episode_start_ns(k);
        while t < world.episode_start_ns(k) + ep_ns {
            let l = world.labels_at(t);
            let (a, s) = (l.experts[0].action, l.experts[0].state[2]);
            // The status is unknown exactly while claiming.
            assert_eq!(s == UNKNOWN, a == CLAIM, "episode {k} t={t}");
            match runs.last_mut() {
                Some(r) if r.0 == a => r.1 = s,
                _ => runs.push((a, s)),
            }
            t += STEP;
        }
        assert_eq!(runs[0].0, CLAIM);
        for (i, w) in runs.windows(2).enumerate() {
            let ok = match w[0].0 {
                CLAIM => w[1].0 == INSPECT,
                INSPECT => {
                    // Blemished onions go to the bin, the others back on the conveyor.
                    let want = if w[0].1 == onion::BLEMISHED {
                        PLACE_IN_BIN
                    } else {
                        PLACE_ON_CONVEYOR
                    };
                    w[1].0 == want
                }
                _ => w[1].0 == CLAIM,
            };
            assert!(ok, "episode {k}: run {i}: {:?} -> {:?}", w[0], w[1]);
        }
    }
}

#[test]
fn an_onion_is_at_bin_only_after_place_in_bin() {
    let world = onion_world(4, WorldParams::default());
    let mut binned = 0;
    for k in 0..10u64 {
        let mut placed_in_bin_this_cycle = false;
        let mut cycle = usize::MAX;
        let start = world.episode_start_ns(k);
        let mut t = start;
        while t < start + world.episode_duration_ns() {
            let l = world.labels_at(t);
            let o = l.onion.as_ref().unwrap();
            if o.cycle != cycle {
                cycle = o.cycle;
                placed_in_bin_this_cycle = false;
            }
            let e = &l.experts[0];
            if e.action == PLACE_IN_BIN {
                placed_in_bin_this_cycle = true;
            }
            if e.state[0] == AT_BIN {
                assert!(
                    placed_in_bin_this_cycle,
                    "episode {k} t={t}: onion at_bin before place_in_bin"
                );
                assert!(o.target_blemished);
                binned += 1;
            }
            t += STEP;
        }
    }
    assert!(binned > 50, "{binned}");
}

#[test]
fn boxes_lie_inside_the_image_and_on_the_objects_pixels() {
    for domain in ["onion_sorting", "patrol"] {
        let world = World::from_name(domain, 8, WorldParams::clean(96, 64)).unwrap();
        let mut frame = world.new_frame();
        let mut checked = 0;
        for i in 0..6 {
            let t = i * 7 * SEC + 300 * STEP / 7;
            for c in 0..world.cameras().len() {
                let labels = world.render_labelled(c, t, &mut frame).unwrap();
                // Object id of every pixel, from an independent per-pixel ray cast.
                let mut ids = vec![None; 96 * 64];
                for y in 0..64 {
                    for x in 0..96 {
                        ids[y * 96 + x] = world
                            .pick(c, t, x as f32 + 0.5, y as f32 + 0.5)
                            .unwrap()
                            .map(|p| p.0);
                    }
                }
                for b in &labels.boxes {
                    let [x0, y0, x1, y1] = b.bbox;
                    assert!(x0 < x1 && y0 < y1 && x1 <= 96 && y1 <= 64, "{b:?}");
                    let is_obj = |k: &Option<ObjectKind>| match (b.class, k) {
                        (BoxClass::Hand, Some(ObjectKind::Hand)) => true,
                        (BoxClass::Robot, Some(ObjectKind::Robot { index })) => {
                            b.id.as_deref()
                                == world
                                    .spec()
                                    .experts
                                    .names
                                    .get(*index as usize)
                                    .map(|s| s.as_str())
                        }
                        (
                            BoxClass::OnionBlemished,
                            Some(ObjectKind::Onion {
                                index,
                                blemished: true,
                            }),
                        )
                        | (
                            BoxClass::OnionUnblemished,
                            Some(ObjectKind::Onion {
                                index,
                                blemished: false,
                            }),
                        ) => b.id.as_deref() == Some(format!("onion{index}").as_str()),
                        _ => false,
                    };
                    let mut inside = 0;
                    for y in 0..64u32 {
                        for x in 0..96u32 {
                            if is_obj(&ids[(y * 96 + x) as usize]) {
                                let within = x >= x0 && x < x1 && y >= y0 && y < y1;
                                assert!(
                                    within,
                                    "{domain}: pixel ({x},{y}) of {b:?} outside its box"
                                );
                                inside += 1;
                            }
                        }
                    }
                    // The box is tight: each edge row/column holds an object pixel.
                    assert_eq!(inside, b.visible_px, "{domain}: {b:?}");
                    assert!((x0..x1).any(|x| is_obj(&ids[(y0 * 96 + x) as usize])));
                    assert!((y0..y1).any(|y| is_obj(&ids[(y * 96 + x1 - 1) as usize])));
                    checked += 1;
                }
            }
        }
        assert!(checked > 10, "{domain}: {checked}");
    }
}

#[test]
fn an_occluder_hides_the_expert_from_its_camera_but_not_from_another() {
    let world = onion_world(3, WorldParams::clean(160, 96));
    let mut frame = world.new_frame();
    let mut found = 0;
    for cam in 0..2usize {
        let mut t = 0;
        while t < 400 * SEC && found <= cam {
            t += STEP;
            if world.occluder_at(cam, t).is_none() {
                continue;
            }
            let hand = world.labels_at(t).experts[0].position;
            let Some((u, v, hand_z)) = world.cameras()[cam].camera.project(hand) else {
                continue;
            };
            if u < 0.0 || v < 0.0 || u >= 160.0 || v >= 96.0 {
                continue;
            }
            let Some((ObjectKind::Occluder { camera }, occ_z)) = world
                .pick(cam, t, u.floor() + 0.5, v.floor() + 0.5)
                .unwrap()
            else {
                continue;
            };
            assert_eq!(camera as usize, cam);
            let labels = world.render_labelled(cam, t, &mut frame).unwrap();
            assert!(labels.occluder_active);
            // The depth at the expert's hand is the occluder's, well in front of the hand.
            let d = frame.depth_m(u as u32, v as u32).unwrap();
            assert!((d - occ_z).abs() < 0.002, "depth {d} vs occluder {occ_z}");
            assert!(d < hand_z - 0.3, "depth {d} vs hand {hand_z}");
            // Another camera still sees the hand.
            let seen_elsewhere = (0..3).filter(|&c| c != cam).any(|c| {
                let l = world.render_labelled(c, t, &mut frame).unwrap();
                l.visible[0]
            });
            if seen_elsewhere {
                found += 1;
            }
        }
        assert_eq!(
            found,
            cam + 1,
            "no occlusion of camera {cam} seen by another camera"
        );
    }
}

#[test]
fn views_differ_in_what_they_see() {
    let dir = tempfile::tempdir().unwrap();
    // Onion: about a minute of frames; patrol: camera 1 sees less of the route than camera 2.
    let onion = onion_world(
        1,
        WorldParams {
            width: 96,
            height: 64,
            episode_s: Some(30.0),
            ..WorldParams::default()
        },
    );
    let cfg = GenerateConfig {
        episodes: 2,
        ..GenerateConfig::default()
    };
    generate::generate(&onion, &dir.path().join("onion"), &cfg).unwrap();
    let s = generate::stats(&Dataset::open(&dir.path().join("onion")).unwrap());
    for c in &s.cameras {
        let occ = c.occluder as f64 / c.delivered as f64;
        assert!(occ > 0.05 && occ < 0.7, "{}: occluder {occ}", c.camera);
        let hidden = (c.eef_occluded + c.eef_out_of_view) as f64 / c.delivered as f64;
        assert!(hidden > 0.02, "{}: end-effector always seen", c.camera);
        assert!(
            c.blemish_visible < c.blemished_frames,
            "{}: blemish always visible",
            c.camera
        );
    }
    let patrol = World::from_name(
        "patrol",
        1,
        WorldParams {
            width: 96,
            height: 64,
            episode_s: Some(30.0),
            ..WorldParams::default()
        },
    )
    .unwrap();
    generate::generate(&patrol, &dir.path().join("patrol"), &cfg).unwrap();
    let ds = Dataset::open(&dir.path().join("patrol")).unwrap();
    let s = generate::stats(&ds);
    let seen = |c: usize| s.cameras[c].expert_visible.iter().sum::<usize>();
    assert!(seen(0) < seen(1), "cam1 {} vs cam2 {}", seen(0), seen(1));
    // Per-robot labels: both robots, with per-camera visibility and robot boxes carrying ids.
    let rec = &ds.episodes()[0].steps[10];
    assert_eq!(rec.experts.len(), 2);
    assert!(
        rec.experts
            .iter()
            .all(|e| e.visible.len() == 2 && e.state.len() == 3)
    );
    let boxes = ds.episodes()[0]
        .steps
        .iter()
        .flat_map(|r| r.cameras["cam2"].boxes.iter());
    assert!(
        boxes
            .clone()
            .any(|b| b.class == "robot" && b.id.as_deref() == Some("robot_b"))
    );
    assert!(!rec.cameras["cam1"].flags.contains_key(flags::EEF_VISIBLE));
}

#[test]
fn degradations_show_in_frames_and_datasets() {
    let params = WorldParams {
        degradations: vec![
            "front:noise=40@2s".parse().unwrap(),
            "side:overexpose=3@2s".parse().unwrap(),
            "top:dead@+3s".parse().unwrap(),
        ],
        ..small_params()
    };
    let world = onion_world(6, params);
    let plain = onion_world(6, small_params());
    let (mut a, mut b) = (world.new_frame(), plain.new_frame());
    let mean = |f: &mvsa_domain::RgbdFrame| {
        f.rgb.iter().map(|&x| f64::from(x)).sum::<f64>() / f.rgb.len() as f64
    };
    for t in [SEC, 4 * SEC] {
        world.render(1, t, &mut a).unwrap();
        plain.render(1, t, &mut b).unwrap();
        if t < 2 * SEC {
            assert_eq!(a, b);
        } else {
            assert!(mean(&a) > mean(&b) + 40.0, "overexposure brightens");
        }
        world.render(0, t, &mut a).unwrap();
        plain.render(0, t, &mut b).unwrap();
        let diff = a
            .rgb
            .iter()
            .zip(&b.rgb)
            .map(|(x, y)| (f64::from(*x) - f64::from(*y)).abs())
            .sum::<f64>()
            / a.rgb.len() as f64;
        if t < 2 * SEC {
            assert_eq!(diff, 0.0);
        } else {
            assert!(diff > 15.0, "noise {diff}");
        }
    }
    let dir = tempfile::tempdir().unwrap();
    generate::generate(&world, &dir.path().join("ds"), &GenerateConfig::default()).unwrap();
    let ds = Dataset::open(&dir.path().join("ds")).unwrap();
    let top = &ds.episodes()[0].frames[2];
    assert_eq!(top.len(), 30, "the top camera dies 3 s into the episode");
    assert!(top.iter().all(|f| f.capture_ns < 3 * SEC));
}

#[test]
fn corrupt_generated_dataset_is_refused_with_the_file_named() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("ds");
    generate::generate(
        &onion_world(1, small_params()),
        &out,
        &GenerateConfig::default(),
    )
    .unwrap();
    let victim = out.join("episodes/ep000000/side/depth/000007.png");
    std::fs::write(&victim, b"\x89PNG garbage").unwrap();
    let ds = Dataset::open(&out).unwrap();
    let err = ds
        .steps(0)
        .find_map(Result::err)
        .expect("corrupt depth accepted");
    assert!(err.to_string().contains("side/depth/000007.png"), "{err}");
    std::fs::remove_file(out.join("episodes/ep000000/top/rgb/000003.png")).unwrap();
    let err = Dataset::open(&out).unwrap_err();
    assert!(err.to_string().contains("top/rgb/000003.png"), "{err}");
}

#[test]
fn long_running_time_never_runs_out_of_world() {
    let world = onion_world(9, small_params());
    let t = 1000 * 3600 * SEC; // 1000 hours in
    let (k, off) = world.episode_of(t);
    assert_eq!(world.episode_start_ns(k) + off, t);
    let l = world.labels_at(t);
    assert_eq!(l.episode, k);
    let mut f = world.new_frame();
    world.render(0, t, &mut f).unwrap();
    assert!(f.depth.iter().any(|&d| d > 0));
}
