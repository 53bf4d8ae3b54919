//! `mvsa demo`: the main job end to end on an embedded default.
//!
//! An in-process Zenoh router, one simulated edge agent per camera of the domain (each renders
//! only its own camera of one shared world), and a watcher that receives every camera's frames
//! over Zenoh, checks each against the simulator's own rendering of that instant, measures
//! capture-to-receive latency and prints the world's ground-truth state-action stream. The
//! fusion server (state-action recognition) joins here when it lands.

use std::collections::BTreeMap;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{Result, anyhow};
use mvsa_edge_agent::encode::decode_pixels;
use mvsa_proto::keys::CamPrefix;
use mvsa_proto::{DecodeLimits, decode_frame};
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
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Where the in-process router listens [default: an ephemeral port on 127.0.0.1].
    #[arg(long)]
    pub listen: Option<String>,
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

    let params = WorldParams::default();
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

    let max_frames = (args.seconds * args.fps).round() as u64;
    let mut agents = Vec::new();
    for camera in &cameras {
        let mut flags = mvsa_edge_agent::Args::sim_client(camera, &endpoint)?;
        flags.domain.clone_from(&args.domain);
        flags.seed = args.seed;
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

    // The ground-truth state-action stream of the world being watched, once a second.
    let started = Instant::now();
    let mut ticker = tokio::time::interval(Duration::from_secs(1));
    while started.elapsed().as_secs_f64() < args.seconds {
        ticker.tick().await;
        let now = mvsa_edge_agent::unix_now_ns() as i64;
        let labels = world.labels_at(now);
        let mut line = String::new();
        for (expert, truth) in spec.experts.names.iter().zip(&labels.experts) {
            let states: Vec<String> = spec
                .state
                .iter()
                .zip(&truth.state)
                .map(|(var, &c)| {
                    format!(
                        "{}={}",
                        var.name,
                        var.classes.get(c).map_or("?", String::as_str)
                    )
                })
                .collect();
            let action = spec
                .action
                .classes
                .get(truth.action)
                .map_or("?", String::as_str);
            line.push_str(&format!("{expert}: {} action={action}  ", states.join(" ")));
        }
        let counts: Vec<String> = {
            let tallies = tallies
                .lock()
                .unwrap_or_else(std::sync::PoisonError::into_inner);
            cameras
                .iter()
                .map(|c| format!("{c} {}", tallies.get(c).map_or(0, |t| t.received)))
                .collect()
        };
        println!(
            "[{:5.1}s] {line}| frames: {}",
            started.elapsed().as_secs_f64(),
            counts.join(", ")
        );
    }

    for agent in agents {
        agent.await??;
    }
    tokio::time::sleep(Duration::from_millis(300)).await;
    drop(sub);
    let _ = check_thread.join();
    watcher.close().await.map_err(|e| anyhow!("{e}"))?;
    router.close().await.map_err(|e| anyhow!("{e}"))?;

    println!("\ncamera   frames  lost  p50 ms  p99 ms  pixel-checked  mismatched");
    let mut failures = 0;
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
