//! `mvsa demo`: the main job end to end on an embedded default.
//!
//! An in-process Zenoh router, one simulated edge agent per camera of the domain (each renders
//! only its own camera of one shared world), and a watcher that receives every camera's frames
//! over Zenoh, checks each against the simulator's own rendering of that instant, measures
//! capture-to-receive latency; the fusion server with the shipped model turns the streams into
//! state-action steps, printed live beside the simulator's ground truth, and at the end the
//! whole trajectory is fetched through `mvsa/trajectory` and scored against that truth.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{Result, anyhow};
use mvsa_edge_agent::encode::decode_pixels;
use mvsa_proto::keys::CamPrefix;
use mvsa_proto::{DecodeLimits, Step, decode_frame};
use mvsa_sim::{World, WorldParams};

/// Flags of `mvsa demo`.
#[derive(Debug, Clone, clap::Args)]
pub struct DemoArgs {
    /// Simulated domain: onion_sorting (3 cameras) or patrol (2).
    #[arg(long, default_value = "onion_sorting")]
    pub domain: String,
    /// How long to run, in seconds of the world from the start of `--episode` [default: one
    /// episode, so that the whole held-out episode is scored].
    #[arg(long, value_parser = crate::parse_seconds)]
    pub seconds: Option<f64>,
    /// The cameras' capture rate.
    #[arg(long, default_value_t = mvsa_edge_agent::DEFAULT_FPS, value_parser = parse_fps)]
    pub fps: f64,
    /// World seed. The shipped models were trained on episodes 0-3 of seed 0's world and
    /// scored on its episode 4 (the manifest's held-out figure).
    #[arg(long, default_value_t = mvsa_sim::SHIPPED_SEED)]
    pub seed: u64,
    /// The episode of the world the cameras start at. The default is the shipped models'
    /// held-out episode, which no model trained on: with seed 0, the live accuracy is then
    /// measured on the very episode behind the trainer's held-out figure.
    #[arg(long, default_value_t = mvsa_sim::SHIPPED_HELD_OUT_EPISODE)]
    pub episode: u64,
    /// Episode length in seconds [default: that of the shipped model's training episodes,
    /// 60 s for both simulated domains].
    #[arg(long)]
    pub episode_s: Option<f64>,
    /// Where the in-process router listens [default: an ephemeral port on 127.0.0.1].
    #[arg(long)]
    pub listen: Option<String>,
    /// The model directory (default: `models/<domain>`).
    #[arg(long)]
    pub models: Option<PathBuf>,
    /// The trajectory store [default: a new folder under the system temp dir].
    #[arg(long)]
    pub data_dir: Option<PathBuf>,
}

/// `--fps`, refused when parsed (before a router or server starts) by the agents' own rule.
fn parse_fps(text: &str) -> Result<f64, String> {
    let fps: f64 = text
        .trim()
        .parse()
        .map_err(|_| format!("{text:?} is not a number of frames per second"))?;
    mvsa_edge_agent::check_fps(fps)
}

/// World time that leads the scored episode: the cameras start this far before its first step,
/// so that every camera has caught up by then (those frames are shown but not scored).
const LEAD_NS: u64 = 1_000_000_000;

/// `models/<domain>` under the working directory, else under the source tree.
fn default_models(domain: &str) -> PathBuf {
    let here = PathBuf::from("models").join(domain);
    if here.join("manifest.json").is_file() {
        return here;
    }
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../models")
        .join(domain)
}

/// Per variable (the state variables, then the action): its name, the steps scored right and
/// the steps scored, against the simulator's truth for expert `expert_index`.
type Tally = Vec<(String, u64, u64)>;

/// Nothing scored yet, for every variable of `spec`.
fn empty_tally(spec: &mvsa_domain::DomainSpec) -> Tally {
    spec.state
        .iter()
        .map(|v| (v.name.clone(), 0, 0))
        .chain(std::iter::once(("action".to_owned(), 0, 0)))
        .collect()
}

/// Scores one expert's steps (those of the scored stretch, in order) as the trainer does.
fn tally_accuracy(
    world: &World,
    spec: &mvsa_domain::DomainSpec,
    expert_index: usize,
    steps: &[Step],
    epoch_ns: u64,
) -> Tally {
    let mut rows = empty_tally(spec);
    let action = spec.state.len();
    // As the trainer scores: one sample per step with a full window of the stretch (its 5th
    // step on), states and action alike (an `unknown` action is wrong).
    for step in steps.iter().skip(spec.window.saturating_sub(1)) {
        let truth = world.labels_at(world_ns(step.time_ns, epoch_ns));
        let Some(expert) = truth.experts.get(expert_index) else {
            continue;
        };
        for (v, p) in step.states.iter().enumerate() {
            rows[v].2 += 1;
            rows[v].1 += u64::from(p.index == Some(expert.state[v] as u32));
        }
        rows[action].2 += 1;
        rows[action].1 += u64::from(step.action.index == Some(expert.action as u32));
    }
    rows
}

/// A tally beside the trainer's held-out figure for the model, under `title`.
fn print_accuracy(title: &str, rows: &Tally, held_out: &BTreeMap<String, f64>) {
    println!("\n{title}");
    println!("variable       live     held-out (trainer)   scored");
    for (name, correct, n) in rows {
        let (correct, n) = (*correct, *n);
        let held = held_out
            .get(&format!("test/{name}"))
            .map_or_else(|| "-".to_owned(), |h| format!("{:.1} %", h * 100.0));
        println!(
            "{name:<12} {:>6.1} %  {held:>18}   {n:>6}",
            correct as f64 * 100.0 / n.max(1) as f64
        );
    }
}

/// World time of a host-clock instant, the agents' epoch being `epoch_ns`.
fn world_ns(host_ns: u64, epoch_ns: u64) -> i64 {
    (i128::from(host_ns) - i128::from(epoch_ns)) as i64
}

#[derive(Default)]
struct CameraTally {
    received: u64,
    gaps: u64,
    last_seq: Option<u64>,
    checked: u64,
    mismatched: u64,
    latencies_us: Vec<u64>,
}

pub async fn run(args: DemoArgs) -> Result<()> {
    // The fusion server needs ONNX Runtime: fail now, with the fix, if it is not set up.
    mvsa_model::runtime::environment(None)?;
    let ort = mvsa_model::runtime::locate(None)?;
    println!(
        "onnx runtime {}: {}",
        mvsa_model::runtime::ORT_VERSION,
        ort.display()
    );

    let episode_s = args
        .episode_s
        .unwrap_or_else(|| mvsa_sim::shipped_episode_s(&args.domain));
    let params = WorldParams {
        episode_s: Some(episode_s),
        ..WorldParams::default()
    };
    // The world checks --episode-s; --seconds, when given, was checked when parsed.
    let world = Arc::new(World::from_name(&args.domain, args.seed, params.clone())?);
    let seconds = args.seconds.unwrap_or(episode_s);
    let spec = world.spec().clone();
    // World time of the chosen episode's start (episode k starts at k episode lengths).
    let start_ns = world
        .checked_episode_start_ns(args.episode)
        .ok_or_else(|| anyhow!("--episode {} starts past the world's clock", args.episode))?;
    // The agents' epoch (below) is the host-clock instant of world time zero: it must not fall
    // before the Unix epoch.
    if i128::from(start_ns) > i128::from(mvsa_edge_agent::unix_now_ns()) {
        return Err(anyhow!(
            "--episode {} starts too far from now for a clock epoch",
            args.episode
        ));
    }
    let endpoint = match &args.listen {
        Some(e) => e.clone(),
        None => {
            let port = std::net::TcpListener::bind("127.0.0.1:0")?
                .local_addr()?
                .port();
            format!("tcp/127.0.0.1:{port}")
        }
    };
    let router = zenoh::open(mvsa_transport::router_config(std::slice::from_ref(
        &endpoint,
    ))?)
    .await
    .map_err(|e| anyhow!("router on {endpoint}: {e}"))?;
    println!("zenoh router: {endpoint}");

    let cameras: Vec<String> = world
        .camera_names()
        .iter()
        .map(|s| (*s).to_owned())
        .collect();

    // The watcher: every frame of every camera, decoded and checked against the simulator.
    let watcher = zenoh::open(
        mvsa_transport::ZenohArgs::client_of(std::slice::from_ref(&endpoint)).to_config()?,
    )
    .await
    .map_err(|e| anyhow!("{e}"))?;
    let tallies: Arc<Mutex<BTreeMap<String, CameraTally>>> = Arc::default();
    let sink = tallies.clone();
    let checker = world.clone();
    // Default FIFO handler, drained on a thread of our own: checking frames in zenoh's
    // callback would hold up its receive path.
    let sub = watcher
        .declare_subscriber(CamPrefix::default().all())
        .await
        .map_err(|e| anyhow!("{e}"))?;

    // The fusion server, on the shipped model of the domain.
    let models = args
        .models
        .clone()
        .unwrap_or_else(|| default_models(&spec.name));
    let data_dir = match &args.data_dir {
        Some(d) => d.clone(),
        None => std::env::temp_dir().join(format!("mvsa-demo-{}", std::process::id())),
    };
    let mut server_config = mvsa_fusion_server::Config::new(
        spec.clone(),
        models.clone(),
        data_dir.clone(),
        mvsa_transport::ZenohArgs::client_of(std::slice::from_ref(&endpoint)).to_config()?,
    );
    if spec.n_experts() > 1 {
        // The shipped detector beside the shipped models (models/detectors/<domain>).
        let detector = models
            .parent()
            .map_or_else(|| PathBuf::from("detectors"), |p| p.join("detectors"))
            .join(&spec.name);
        println!("detector: {}", detector.display());
        server_config.experts = Some(mvsa_fusion_server::experts::ExpertsConfig::new(detector));
    }
    let server = mvsa_fusion_server::Server::start(server_config).await?;
    let held_out = mvsa_model::manifest::Manifest::read(&models.join("manifest.json"))?.metrics;
    println!(
        "fusion server: models {}, trajectory store {}",
        models.display(),
        data_dir.display()
    );
    let live: Arc<Mutex<Vec<Step>>> = Arc::default();
    let live_sink = live.clone();
    let live_sub = watcher
        .declare_subscriber("mvsa/state_action/*")
        .callback(move |sample| {
            if let Ok(step) = serde_json::from_slice::<Step>(&sample.payload().to_bytes()) {
                live_sink
                    .lock()
                    .unwrap_or_else(std::sync::PoisonError::into_inner)
                    .push(step);
            }
        })
        .await
        .map_err(|e| anyhow!("{e}"))?;

    // World time: the agents' epoch puts the start of the chosen episode LEAD_NS from now.
    let epoch_ns = (i128::from(mvsa_edge_agent::unix_now_ns()) + i128::from(LEAD_NS)
        - i128::from(start_ns))
    .try_into()
    .map_err(|_| {
        anyhow!(
            "--episode {} starts too far from now for a clock epoch",
            args.episode
        )
    })?;
    let run_s = seconds + LEAD_NS as f64 * 1e-9;
    let receiver = sub.handler().clone();
    let check_thread = std::thread::spawn(move || {
        while let Ok(sample) = receiver.recv() {
            let received_ns = mvsa_edge_agent::unix_now_ns();
            let Ok(frame) = decode_frame(&sample.payload().to_bytes(), &DecodeLimits::default())
            else {
                continue;
            };
            // Spot-check one frame in ten: lossless PNG must equal the simulator's rendering.
            let mismatch = (frame.seq % 10 == 0)
                .then(|| {
                    let cam = checker.camera_index(frame.camera.as_str()).ok()?;
                    let got = decode_pixels(&frame).ok()?;
                    let mut want = checker.new_frame();
                    checker
                        .render(cam, world_ns(frame.capture_ns, epoch_ns), &mut want)
                        .ok()?;
                    Some(got != want)
                })
                .flatten();
            let mut tallies = sink
                .lock()
                .unwrap_or_else(std::sync::PoisonError::into_inner);
            let t = tallies.entry(frame.camera.to_string()).or_default();
            t.received += 1;
            if let Some(last) = t.last_seq {
                t.gaps += frame.seq.saturating_sub(last + 1);
            }
            t.last_seq = Some(frame.seq);
            t.latencies_us
                .push(received_ns.saturating_sub(frame.capture_ns) / 1000);
            if let Some(mismatch) = mismatch {
                t.checked += 1;
                t.mismatched += u64::from(mismatch);
            }
        }
    });

    let max_frames = (run_s * args.fps).round() as u64;
    let mut agents = Vec::new();
    for camera in &cameras {
        let mut flags = mvsa_edge_agent::Args::sim_client(camera, &endpoint)?;
        flags.domain.clone_from(&args.domain);
        flags.seed = args.seed;
        flags.epoch_ns = epoch_ns;
        flags.episode_s = Some(episode_s);
        flags.fps = Some(args.fps);
        flags.max_frames = Some(max_frames);
        flags.rgb_encoding = mvsa_edge_agent::encode::RgbCodec::Png;
        flags.stats_interval_s = 0.0;
        let config = mvsa_edge_agent::Config::from_args(&flags)?;
        agents.push(tokio::spawn(mvsa_edge_agent::run(
            config,
            std::future::pending(),
        )));
    }
    println!(
        "{} edge agents ({}) publishing {}x{} RGB-D at {} FPS for {:.0} s: world seed {}, episode {}{}, \
         scored from its start for {} s",
        cameras.len(),
        cameras.join(", "),
        params.width,
        params.height,
        args.fps,
        run_s,
        args.seed,
        args.episode,
        if args.seed != mvsa_sim::SHIPPED_SEED || args.episode > mvsa_sim::SHIPPED_HELD_OUT_EPISODE
        {
            " (one no shipped model has seen)"
        } else if args.episode == mvsa_sim::SHIPPED_HELD_OUT_EPISODE {
            " (the shipped models' held-out episode)"
        } else {
            " (one the shipped models were trained on)"
        },
        seconds
    );
    println!();

    println!(
        "while it runs, query it:  mvsa get -e {endpoint} -s 'mvsa/trajectory?limit=3'   (or zenoh's z_get)\n"
    );

    // The live state-action stream, one line a second: the server's step beside the truth.
    let started = Instant::now();
    let mut ticker = tokio::time::interval(Duration::from_secs(1));
    while started.elapsed().as_secs_f64() < run_s {
        ticker.tick().await;
        // The newest step of each expert.
        let latest: Vec<Step> = {
            let live = live
                .lock()
                .unwrap_or_else(std::sync::PoisonError::into_inner);
            spec.experts
                .names
                .iter()
                .filter_map(|name| live.iter().rev().find(|s| s.expert.as_str() == name))
                .cloned()
                .collect()
        };
        if latest.is_empty() {
            println!(
                "[{:5.1}s] waiting for the first step",
                started.elapsed().as_secs_f64()
            );
            continue;
        }
        for step in latest {
            let truth = world.labels_at(world_ns(step.time_ns, epoch_ns));
            let Some(expert) = spec
                .experts
                .names
                .iter()
                .position(|n| n == step.expert.as_str())
                .and_then(|i| truth.experts.get(i))
            else {
                continue;
            };
            let mark = |ok: bool| if ok { "" } else { "(x)" };
            let states: Vec<String> = step
                .states
                .iter()
                .zip(&expert.state)
                .map(|(p, &t)| format!("{}={}{}", p.name, p.label, mark(p.index == Some(t as u32))))
                .collect();
            let views: Vec<&str> = step
                .views
                .iter()
                .filter(|v| v.present)
                .map(|v| v.view.as_str())
                .collect();
            let who = if spec.n_experts() > 1 {
                format!("{} ", step.expert.as_str())
            } else {
                String::new()
            };
            println!(
                "[{:5.1}s] {who}step {:>4} {} action={}{}  views {}",
                started.elapsed().as_secs_f64(),
                step.seq,
                states.join(" "),
                step.action.label,
                mark(step.action.index == Some(expert.action as u32)),
                views.join(",")
            );
        }
    }

    for agent in agents {
        agent.await??;
    }
    tokio::time::sleep(Duration::from_millis(500)).await;
    drop(sub);
    let _ = check_thread.join();

    // The whole trajectory of each expert, through the queryable, scored against the
    // simulator's truth.
    let mut trajectories = Vec::new();
    for name in &spec.experts.names {
        let key = if spec.n_experts() > 1 {
            format!("mvsa/trajectory/{name}")
        } else {
            "mvsa/trajectory".to_owned()
        };
        trajectories.push(mvsa_fusion_server::client::fetch_trajectory(&watcher, &key).await?);
    }
    drop(live_sub);
    let summary = server.stop().await?;
    watcher.close().await.map_err(|e| anyhow!("{e}"))?;
    router.close().await.map_err(|e| anyhow!("{e}"))?;
    let mut failures = 0;
    let mut pooled = empty_tally(&spec);
    for (index, steps) in trajectories.iter().enumerate() {
        if steps.is_empty() {
            println!(
                "\n{}: no state-action steps were served",
                spec.experts.names[index]
            );
            failures += 1;
        } else {
            // The steps of the scored stretch: from the episode's start, as the trainer scores
            // it (the lead's steps are the episode before).
            let end_ns = start_ns.saturating_add((seconds * 1e9) as i64);
            let scored: Vec<Step> = steps
                .iter()
                .filter(|s| (start_ns..end_ns).contains(&world_ns(s.time_ns, epoch_ns)))
                .cloned()
                .collect();
            let rows = tally_accuracy(&world, &spec, index, &scored, epoch_ns);
            // The trainer's figure pools the experts: beside one of several it would mislead.
            let beside = if spec.n_experts() > 1 {
                BTreeMap::new()
            } else {
                held_out.clone()
            };
            print_accuracy(
                &format!(
                    "{}: {} steps served; accuracy against the simulator's ground truth:",
                    spec.experts.names[index],
                    steps.len()
                ),
                &rows,
                &beside,
            );
            for (sum, row) in pooled.iter_mut().zip(&rows) {
                sum.1 += row.1;
                sum.2 += row.2;
            }
        }
    }
    if spec.n_experts() > 1 {
        // The trainer's held-out figure pools the experts (one sample per expert and step).
        print_accuracy(
            &format!(
                "all {} experts together, as the trainer scores them:",
                spec.n_experts()
            ),
            &pooled,
            &held_out,
        );
    }
    println!(
        "sets {} ({} with a view absent), frames refused {:?}",
        summary.sync.sets, summary.sync.partial_sets, summary.rejected
    );

    println!("\ncamera   frames  lost  p50 ms  p99 ms  pixel-checked  mismatched");
    let tallies = tallies
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    for camera in &cameras {
        let Some(t) = tallies.get(camera) else {
            println!("{camera:<8} no frames");
            failures += 1;
            continue;
        };
        let mut lat = t.latencies_us.clone();
        lat.sort_unstable();
        let pct = |p: f64| {
            lat.get(((lat.len() as f64 - 1.0) * p).round() as usize)
                .map_or(0.0, |v| *v as f64 / 1e3)
        };
        println!(
            "{camera:<8} {:>6}  {:>4}  {:>6.2}  {:>6.2}  {:>13}  {:>10}",
            t.received,
            t.gaps,
            pct(0.5),
            pct(0.99),
            t.checked,
            t.mismatched
        );
        failures += usize::from(t.mismatched > 0 || t.received == 0);
    }
    if failures > 0 {
        return Err(anyhow!("{failures} camera(s) failed the end-to-end check"));
    }
    println!("\nevery camera's frames crossed the router intact and matched the shared world");
    Ok(())
}
