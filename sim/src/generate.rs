//! Dataset generation from a [`World`] and dataset statistics (occlusion, blemish visibility).

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

use mvsa_domain::{
    BoxLabel, CameraMeta, CameraStep, Dataset, DatasetError, DatasetMeta, DatasetWriter,
    ExpertLabel, Intrinsics, Pose, RgbFormat, StepRecord,
};

use crate::world::{CameraLabels, Labels, SimError, World};

/// Why generation failed.
#[derive(Debug, thiserror::Error)]
pub enum GenerateError {
    #[error(transparent)]
    Dataset(#[from] DatasetError),
    #[error(transparent)]
    Sim(#[from] SimError),
    #[error("a generator thread panicked")]
    Thread,
    /// Generation failed after it began writing; what it wrote is gone, so the same command
    /// can run again (it refuses a folder that is not empty).
    #[error("{source} (the incomplete output was removed)")]
    Removed {
        #[source]
        source: Box<GenerateError>,
    },
    #[error("no episodes asked for: a dataset needs at least one")]
    NoEpisodes,
    #[error(
        "{episodes} episodes from index {first} end past the world clock \
         (its last episode index is {last})"
    )]
    EpisodeRange {
        first: u64,
        episodes: u64,
        last: u64,
    },
}

/// What to generate.
#[derive(Debug, Clone, PartialEq)]
pub struct GenerateConfig {
    pub episodes: u64,
    /// World episode index of the first episode (disjoint datasets from one seed).
    pub first_episode: u64,
    pub rgb_format: RgbFormat,
    /// Worker threads (episodes are rendered in parallel).
    pub threads: usize,
}

impl Default for GenerateConfig {
    fn default() -> Self {
        GenerateConfig {
            episodes: 1,
            first_episode: 0,
            rgb_format: RgbFormat::Png,
            threads: 2,
        }
    }
}

/// Flag names written per camera step.
pub mod flags {
    /// The end-effector projects inside the image.
    pub const EEF_IN_VIEW: &str = "eef_in_view";
    /// The end-effector is seen (>= 4 px and >= 30 % of its unoccluded extent).
    pub const EEF_VISIBLE: &str = "eef_visible";
    /// The target onion is blemished and its blemish shows (>= 2 px). Absent if unblemished.
    pub const BLEMISH_VISIBLE: &str = "blemish_visible";
    /// This camera's scheduled occluder is in the scene.
    pub const OCCLUDER: &str = "occluder";
    /// An occluder is what the camera sees at the end-effector's centre.
    pub const EEF_BEHIND_OCCLUDER: &str = "eef_behind_occluder";
}

fn camera_metas(world: &World, cfg: &GenerateConfig) -> Vec<CameraMeta> {
    world
        .spec()
        .views
        .iter()
        .zip(world.cameras())
        .map(|(v, rig)| {
            let c = &rig.camera;
            let r = c.rot;
            CameraMeta {
                view: v.name.clone(),
                camera: rig.name.clone(),
                width: c.width,
                height: c.height,
                depth_units_per_m: world.spec().depth_units_per_m,
                rgb_format: cfg.rgb_format,
                intrinsics: Some(Intrinsics {
                    fx: f64::from(c.fx),
                    fy: f64::from(c.fy),
                    cx: f64::from(c.cx),
                    cy: f64::from(c.cy),
                }),
                world_from_cam: Some(Pose {
                    position_m: [c.position.x, c.position.y, c.position.z].map(f64::from),
                    rotation: r.r.map(|row| [row.x, row.y, row.z].map(f64::from)),
                }),
            }
        })
        .collect()
}

fn generator_table(world: &World, cfg: &GenerateConfig) -> toml::Table {
    let p = world.params();
    let mut t = toml::Table::new();
    t.insert("program".into(), "mvsa-sim".into());
    t.insert("seed".into(), toml::Value::String(world.seed().to_string()));
    t.insert("first_episode".into(), (cfg.first_episode as i64).into());
    t.insert("episodes".into(), (cfg.episodes as i64).into());
    t.insert("width".into(), i64::from(p.width).into());
    t.insert("height".into(), i64::from(p.height).into());
    t.insert("occlusion_rate".into(), world.occlusion_rate().into());
    t.insert(
        "episode_s".into(),
        // Divided, not multiplied by 1e-9: 60e9 * 1e-9 is 60.00000000000001.
        (world.episode_duration_ns() as f64 / 1e9).into(),
    );
    t.insert(
        "rgb_noise_sigma".into(),
        f64::from(p.rgb_noise_sigma).into(),
    );
    t.insert("depth_noise".into(), p.depth_noise.into());
    t.insert("hole_rate".into(), f64::from(p.hole_rate).into());
    t.insert("edge_hole_rate".into(), f64::from(p.edge_hole_rate).into());
    let degr: Vec<toml::Value> = p
        .degradations
        .iter()
        .map(|d| format!("{d:?}").into())
        .collect();
    t.insert("degradations".into(), degr.into());
    t
}

/// Episode directory name of world episode `k`.
pub fn episode_id(k: u64) -> String {
    format!("ep{k:06}")
}

/// What one camera gave at one step: (frame seq, capture time) if delivered, and its labels.
pub type CameraOutcome = (Option<(u64, i64)>, Option<CameraLabels>);

/// Turns world and camera labels into a dataset step record.
pub fn step_record(
    world: &World,
    step: u64,
    labels: &Labels,
    cams: &[CameraOutcome],
) -> StepRecord {
    let spec = world.spec();
    let mut cameras = BTreeMap::new();
    let mut visible: Vec<BTreeMap<String, bool>> = vec![BTreeMap::new(); spec.experts.names.len()];
    for (rig, (frame, cl)) in world.cameras().iter().zip(cams) {
        let mut cs = CameraStep {
            frame: frame.map(|f| f.0),
            capture_ns: frame.map(|f| f.1),
            ..CameraStep::default()
        };
        if let Some(cl) = cl {
            cs.boxes = cl
                .boxes
                .iter()
                .map(|b| BoxLabel {
                    class: b.class.name().into(),
                    id: b.id.clone(),
                    x0: b.bbox[0],
                    y0: b.bbox[1],
                    x1: b.bbox[2],
                    y1: b.bbox[3],
                    visible_px: b.visible_px,
                    visible_fraction: if b.covered_px == 0 {
                        0.0
                    } else {
                        b.visible_px as f32 / b.covered_px as f32
                    },
                })
                .collect();
            cs.flags.insert(flags::OCCLUDER.into(), cl.occluder_active);
            if labels.onion.is_some() {
                cs.flags.insert(
                    flags::EEF_IN_VIEW.into(),
                    cl.in_view.first().copied().unwrap_or(false),
                );
                cs.flags.insert(
                    flags::EEF_VISIBLE.into(),
                    cl.visible.first().copied().unwrap_or(false),
                );
                cs.flags
                    .insert(flags::EEF_BEHIND_OCCLUDER.into(), cl.eef_behind_occluder);
                if let Some(b) = cl.blemish_visible {
                    cs.flags.insert(flags::BLEMISH_VISIBLE.into(), b);
                }
            }
            for (i, v) in cl.visible.iter().enumerate() {
                if let Some(m) = visible.get_mut(i) {
                    m.insert(rig.name.clone(), *v);
                }
            }
        }
        cameras.insert(rig.name.clone(), cs);
    }
    let experts = spec
        .experts
        .names
        .iter()
        .zip(&labels.experts)
        .zip(visible)
        .map(|((name, truth), visible)| ExpertLabel {
            name: name.clone(),
            state: spec
                .state
                .iter()
                .zip(&truth.state)
                .map(|(var, &c)| (var.name.clone(), var.classes[c].clone()))
                .collect(),
            action: Some(spec.action.classes[truth.action].clone()),
            visible,
        })
        .collect();
    StepRecord {
        step,
        t_ns: labels.t_ns,
        cameras,
        experts,
    }
}

fn write_episode(world: &World, writer: &DatasetWriter, k: u64) -> Result<(), GenerateError> {
    let mut ep = writer.episode(&episode_id(k))?;
    let period = world.spec().frame_period_ns() as i64;
    let start = world.episode_start_ns(k);
    let n_steps = world.episode_duration_ns() / period;
    let mut frame = world.new_frame();
    let names: Vec<String> = world.camera_names().iter().map(|s| s.to_string()).collect();
    for i in 0..n_steps {
        let t = start + i * period;
        let labels = world.labels_at(t);
        let mut cams = Vec::with_capacity(names.len());
        for (c, name) in names.iter().enumerate() {
            let cap = world.capture(c, t);
            if !cap.delivered() {
                cams.push((None, None));
                continue;
            }
            let cl = world.render_labelled(c, cap.capture_ns, &mut frame)?;
            ep.write_frame(name, i as u64, cap.capture_ns, &frame)?;
            cams.push((Some((i as u64, cap.capture_ns)), Some(cl)));
        }
        ep.write_step(&step_record(world, i as u64, &labels, &cams))?;
    }
    ep.finish()?;
    Ok(())
}

/// The world episode indices `cfg` asks for, refused (before anything is written) when empty
/// or when an episode would end past the world clock.
fn episode_range(
    world: &World,
    cfg: &GenerateConfig,
) -> Result<std::ops::Range<u64>, GenerateError> {
    if cfg.episodes == 0 {
        return Err(GenerateError::NoEpisodes);
    }
    // The end of the last episode is the start of the one after it.
    let end = cfg.first_episode.checked_add(cfg.episodes);
    match end.and_then(|end| world.checked_episode_start_ns(end).map(|_| end)) {
        Some(end) => Ok(cfg.first_episode..end),
        None => Err(GenerateError::EpisodeRange {
            first: cfg.first_episode,
            episodes: cfg.episodes,
            last: (i64::MAX / world.episode_duration_ns()) as u64 - 1,
        }),
    }
}

/// Writes `cfg.episodes` episodes of `world` to a new dataset at `out`.
pub fn generate(
    world: &World,
    out: &Path,
    cfg: &GenerateConfig,
) -> Result<DatasetMeta, GenerateError> {
    let episodes = episode_range(world, cfg)?;
    let existed = out.exists();
    let writer = DatasetWriter::create(
        out,
        world.spec(),
        camera_metas(world, cfg),
        generator_table(world, cfg),
        concat!("mvsa-sim ", env!("CARGO_PKG_VERSION")),
    )?;
    write_all(world, writer, episodes, cfg).map_err(|e| match remove_output(out, existed) {
        Ok(()) => GenerateError::Removed {
            source: Box::new(e),
        },
        Err(_) => e,
    })
}

/// Puts `out` back as `DatasetWriter::create` took it: absent, or (when it `existed`) empty.
fn remove_output(out: &Path, existed: bool) -> std::io::Result<()> {
    if !existed {
        return std::fs::remove_dir_all(out);
    }
    std::fs::remove_dir_all(out.join("episodes"))?;
    match std::fs::remove_file(out.join(mvsa_domain::dataset::MANIFEST)) {
        Err(e) if e.kind() != std::io::ErrorKind::NotFound => Err(e),
        _ => Ok(()),
    }
}

/// The episodes of `episodes` into `writer`, then its manifest.
fn write_all(
    world: &World,
    writer: DatasetWriter,
    episodes: std::ops::Range<u64>,
    cfg: &GenerateConfig,
) -> Result<DatasetMeta, GenerateError> {
    let threads = cfg.threads.clamp(1, 64);
    let results: Vec<Result<(), GenerateError>> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..threads)
            .map(|j| {
                let writer = &writer;
                let episodes = episodes.clone();
                s.spawn(move || -> Result<(), GenerateError> {
                    for k in episodes.skip(j).step_by(threads) {
                        write_episode(world, writer, k)?;
                    }
                    Ok(())
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().unwrap_or(Err(GenerateError::Thread)))
            .collect()
    });
    for r in results {
        r?;
    }
    Ok(writer.finish()?)
}

/// Per-camera fractions measured on a dataset's labels.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct CameraStats {
    pub camera: String,
    pub steps: usize,
    pub delivered: usize,
    /// Onion: frames whose end-effector is out of view / in view but occluded.
    pub eef_out_of_view: usize,
    pub eef_occluded: usize,
    /// Frames where this camera's occluder is in the scene.
    pub occluder: usize,
    /// Onion: frames where an occluder covers the end-effector.
    pub eef_behind_occluder: usize,
    /// Frames where the target onion is blemished / its blemish shows.
    pub blemished_frames: usize,
    pub blemish_visible: usize,
    /// Patrol: frames where each expert is seen.
    pub expert_visible: Vec<usize>,
}

/// Statistics of a dataset, per camera.
#[derive(Debug, Clone, PartialEq)]
pub struct DatasetStats {
    pub domain: String,
    pub steps: usize,
    pub experts: Vec<String>,
    pub cameras: Vec<CameraStats>,
    /// Steps by how many views see the end-effector (index = number of views).
    pub eef_seen_by: Vec<usize>,
    /// Steps with a blemished target / with its blemish visible in at least one view.
    pub blemished_steps: usize,
    pub blemish_seen_any: usize,
    /// Patrol: per expert, steps where no view sees it.
    pub expert_unseen: Vec<usize>,
}

/// Computes per-camera statistics from a dataset's labels (no image decoding).
pub fn stats(ds: &Dataset) -> DatasetStats {
    let spec = ds.spec();
    let mut cameras: Vec<CameraStats> = ds
        .meta()
        .cameras
        .iter()
        .map(|c| CameraStats {
            camera: c.camera.clone(),
            expert_visible: vec![0; spec.experts.names.len()],
            ..CameraStats::default()
        })
        .collect();
    let mut steps = 0;
    let mut eef_seen_by = vec![0; cameras.len() + 1];
    let (mut blemished_steps, mut blemish_seen_any) = (0, 0);
    let mut expert_unseen = vec![0; spec.experts.names.len()];
    for ep in ds.episodes() {
        for rec in &ep.steps {
            steps += 1;
            let flag_count = |name: &str| {
                rec.cameras
                    .values()
                    .filter(|c| c.frame.is_some() && c.flags.get(name) == Some(&true))
                    .count()
            };
            let has_flag = |name: &str| rec.cameras.values().any(|c| c.flags.contains_key(name));
            if has_flag(flags::EEF_VISIBLE) {
                eef_seen_by[flag_count(flags::EEF_VISIBLE).min(cameras.len())] += 1;
            }
            if has_flag(flags::BLEMISH_VISIBLE) {
                blemished_steps += 1;
                blemish_seen_any += usize::from(flag_count(flags::BLEMISH_VISIBLE) > 0);
            }
            for (i, e) in rec.experts.iter().enumerate() {
                if !e.visible.values().any(|v| *v)
                    && let Some(u) = expert_unseen.get_mut(i)
                {
                    *u += 1;
                }
            }
            for cs in cameras.iter_mut() {
                cs.steps += 1;
                let Some(c) = rec.cameras.get(&cs.camera) else {
                    continue;
                };
                if c.frame.is_none() {
                    continue;
                }
                cs.delivered += 1;
                let flag = |n: &str| c.flags.get(n).copied();
                if flag(flags::EEF_IN_VIEW) == Some(false) {
                    cs.eef_out_of_view += 1;
                } else if flag(flags::EEF_VISIBLE) == Some(false) {
                    cs.eef_occluded += 1;
                }
                if flag(flags::OCCLUDER) == Some(true) {
                    cs.occluder += 1;
                }
                if flag(flags::EEF_BEHIND_OCCLUDER) == Some(true) {
                    cs.eef_behind_occluder += 1;
                }
                if let Some(b) = flag(flags::BLEMISH_VISIBLE) {
                    cs.blemished_frames += 1;
                    cs.blemish_visible += usize::from(b);
                }
                for (i, e) in rec.experts.iter().enumerate() {
                    if e.visible.get(&cs.camera) == Some(&true)
                        && let Some(v) = cs.expert_visible.get_mut(i)
                    {
                        *v += 1;
                    }
                }
            }
        }
    }
    DatasetStats {
        domain: spec.name.clone(),
        steps,
        experts: spec.experts.names.clone(),
        cameras,
        eef_seen_by: if spec.name == "onion_sorting" {
            eef_seen_by
        } else {
            Vec::new()
        },
        blemished_steps,
        blemish_seen_any,
        expert_unseen,
    }
}

fn pct(n: usize, d: usize) -> String {
    if d == 0 {
        "-".into()
    } else {
        format!("{:.1} %", 100.0 * n as f64 / d as f64)
    }
}

impl std::fmt::Display for DatasetStats {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(
            f,
            "domain {}, {} synchronized steps",
            self.domain, self.steps
        )?;
        let onion = self.domain == "onion_sorting";
        let mut s = String::new();
        if onion {
            let _ = writeln!(
                s,
                "{:<8} {:>9} {:>12} {:>12} {:>14} {:>10} {:>14} {:>16}",
                "camera",
                "delivered",
                "eef_out_view",
                "eef_occluded",
                "eef_not_seen",
                "occluder",
                "eef_behind_occ",
                "blemish_visible"
            );
        } else {
            let _ = write!(s, "{:<8} {:>9} {:>10}", "camera", "delivered", "occluder");
            for e in &self.experts {
                let _ = write!(s, " {:>16}", format!("{e}_seen"));
            }
            let _ = writeln!(s);
        }
        for c in &self.cameras {
            if onion {
                let _ = writeln!(
                    s,
                    "{:<8} {:>9} {:>12} {:>12} {:>14} {:>10} {:>14} {:>16}",
                    c.camera,
                    pct(c.delivered, c.steps),
                    pct(c.eef_out_of_view, c.delivered),
                    pct(c.eef_occluded, c.delivered),
                    pct(c.eef_out_of_view + c.eef_occluded, c.delivered),
                    pct(c.occluder, c.delivered),
                    pct(c.eef_behind_occluder, c.delivered),
                    pct(c.blemish_visible, c.blemished_frames),
                );
            } else {
                let _ = write!(
                    s,
                    "{:<8} {:>9} {:>10}",
                    c.camera,
                    pct(c.delivered, c.steps),
                    pct(c.occluder, c.delivered)
                );
                for v in &c.expert_visible {
                    let _ = write!(s, " {:>16}", pct(*v, c.delivered));
                }
                let _ = writeln!(s);
            }
        }
        if onion {
            let counts: Vec<String> = self
                .eef_seen_by
                .iter()
                .enumerate()
                .map(|(n, c)| format!("{n} views {}", pct(*c, self.steps)))
                .collect();
            let _ = writeln!(s, "end-effector seen by: {}", counts.join(", "));
            let _ = writeln!(
                s,
                "blemish of a blemished target visible in at least one view: {}",
                pct(self.blemish_seen_any, self.blemished_steps)
            );
        } else {
            for (e, u) in self.experts.iter().zip(&self.expert_unseen) {
                let _ = writeln!(s, "{e} seen by no view: {}", pct(*u, self.steps));
            }
        }
        write!(f, "{s}")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::world::WorldParams;

    /// The recorded episode length is the one asked for, not its float product with 1e-9
    /// (60e9 * 1e-9 is 60.00000000000001, which reports and fold results then printed).
    #[test]
    fn the_generator_table_records_the_episode_length_exactly() {
        for (domain, seconds) in [
            ("patrol", 60.0),
            ("onion_sorting", 20.0),
            ("onion_sorting", 7.3),
        ] {
            let params = WorldParams {
                episode_s: Some(seconds),
                ..WorldParams::default()
            };
            let world = World::from_name(domain, 0, params).unwrap();
            let table = generator_table(&world, &GenerateConfig::default());
            assert_eq!(table["episode_s"].as_float(), Some(seconds), "{domain}");
        }
    }

    /// `--episodes 0` and an episode past the world clock are refused before the dataset
    /// directory is created; they were an empty dataset, an overflow panic in the episode
    /// range and one in a generator thread.
    #[test]
    fn an_episode_range_the_world_cannot_hold_is_refused_before_anything_is_written() {
        let world = World::from_name("onion_sorting", 0, WorldParams::default()).unwrap();
        let ep = world.episode_duration_ns();
        let last = (i64::MAX / ep) as u64 - 1;
        let cfg = |first_episode, episodes| GenerateConfig {
            first_episode,
            episodes,
            ..GenerateConfig::default()
        };
        assert_eq!(
            episode_range(&world, &cfg(last, 1)).unwrap(),
            last..last + 1
        );
        assert_eq!(episode_range(&world, &cfg(3, 2)).unwrap(), 3..5);
        let dir = tempfile::tempdir().unwrap();
        for (first, episodes) in [(last + 1, 1), (last, 2), (u64::MAX, 2), (0, u64::MAX)] {
            let out = dir.path().join(format!("{first}-{episodes}"));
            let err = generate(&world, &out, &cfg(first, episodes)).unwrap_err();
            assert!(
                matches!(err, GenerateError::EpisodeRange { last: l, .. } if l == last),
                "{first} + {episodes}: {err}"
            );
            assert!(err.to_string().contains("past the world clock"), "{err}");
            assert!(!out.exists(), "{first} + {episodes}: nothing is written");
        }
        let out = dir.path().join("none");
        let err = generate(&world, &out, &cfg(0, 0)).unwrap_err();
        assert!(matches!(err, GenerateError::NoEpisodes), "{err}");
        assert!(!out.exists());
    }
}
