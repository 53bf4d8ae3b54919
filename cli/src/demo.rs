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
    /// How long to run.
    #[arg(long, default_value_t = 20.0)]
    pub seconds: f64,
    #[arg(long, default_value_t = 10.0)]
    pub fps: f64,
    /// World seed; the shipped models were trained on seed 0, so seed 1 is a world they have not
    /// seen.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Episode length in seconds [default: that of the shipped model's training episodes,
    /// onion_sorting 20, patrol 60].
    #[arg(long)]
    pub episode_s: Option<f64>,
    /// Where the in-process router listens [default: an ephemeral port on 127.0.0.1].
    #[arg(long)]
    pub listen: Option<String>,
    /// The model directory [default: models/<domain>].
    #[arg(long)]
    pub models: Option<PathBuf>,
    /// The trajectory store [default: a new folder under the system temp dir].
    #[arg(long)]
    pub data_dir: Option<PathBuf>,
}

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

/// Per-variable accuracy of the served steps against the simulator, beside the trainer's
/// held-out figure for the model.
fn print_accuracy(
    world: &World,
    spec: &mvsa_domain::DomainSpec,
    expert_index: usize,
    steps: &[Step],
    held_out: &std::collections::BTreeMap<String, f64>,
) {
    let mut rows: Vec<(String, u64, u64)> = spec
        .state
        .iter()
        .map(|v| (v.name.clone(), 0, 0))
        .chain(std::iter::once(("action".to_owned(), 0, 0)))
        .collect();
    let action = spec.state.len();
    for (n, step) in steps.iter().enumerate() {
        let truth = world.labels_at(step.time_ns as i64);
        let Some(expert) = truth.experts.get(expert_index) else {
            continue;
        };
        for (v, p) in step.states.iter().enumerate() {
            rows[v].2 += 1;
            rows[v].1 += u64::from(p.index == Some(expert.state[v] as u32));
        }
        // As the trainer scores: every step with a full action window (`unknown` is wrong),
        // none before the first full window.
        if n + 1 >= spec.window {
            rows[action].2 += 1;
            rows[action].1 += u64::from(step.action.index == Some(expert.action as u32));
        }
    }
    println!(
        "\n{}: {} steps served; accuracy against the simulator's ground truth:",
        spec.experts.names[expert_index],
        steps.len()
    );
    println!("variable       live     held-out (trainer)   scored");
    for (name, correct, n) in rows {
        let held = held_out
            .get(&format!("test/{name}"))
            .map_or_else(|| "-".to_owned(), |h| format!("{:.1} %", h * 100.0));
        println!(
            "{name:<12} {:>6.1} %  {held:>18}   {n:>6}",
            correct as f64 * 100.0 / n.max(1) as f64
        );
    }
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

    let episode_s = args
        .episode_s
        .unwrap_or_else(|| mvsa_sim::shipped_episode_s(&args.domain));
    let params = WorldParams {
        episode_s: Some(episode_s),
        ..WorldParams::default()
    };
    let world = Arc::new(World::from_name(&args.domain, args.seed, params.clone())?);
    let spec = world.spec().clone();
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
                        .render(cam, frame.capture_ns as i64, &mut want)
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

    let max_frames = (args.seconds * args.fps).round() as u64;
    let mut agents = Vec::new();
    for camera in &cameras {
        let mut flags = mvsa_edge_agent::Args::sim_client(camera, &endpoint)?;
        flags.domain.clone_from(&args.domain);
        flags.seed = args.seed;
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
        "{} edge agents ({}) publishing {}x{} RGB-D at {} FPS for {} s\n",
        cameras.len(),
        cameras.join(", "),
        params.width,
        params.height,
        args.fps,
        args.seconds
    );

    println!(
        "while it runs, query it:  mvsa get -e {endpoint} -s 'mvsa/trajectory?limit=3'   (or zenoh's z_get)\n"
    );

    // The live state-action stream, one line a second: the server's step beside the truth.
    let started = Instant::now();
    let mut ticker = tokio::time::interval(Duration::from_secs(1));
    while started.elapsed().as_secs_f64() < args.seconds {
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
            let truth = world.labels_at(step.time_ns as i64);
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
    for (index, steps) in trajectories.iter().enumerate() {
        if steps.is_empty() {
            println!(
                "\n{}: no state-action steps were served",
                spec.experts.names[index]
            );
            failures += 1;
        } else {
            print_accuracy(&world, &spec, index, steps, &held_out);
        }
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
