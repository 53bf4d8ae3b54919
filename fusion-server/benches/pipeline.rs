//! Fusion server benchmark: `cargo bench --profile dev -p mvsa-fusion-server --bench pipeline`
//! (add `-- --help` for the knobs). Figures go in the crate README.
//!
//! 1. Inference-only bound: the shipped model on preprocessed simulator frames, no Zenoh,
//!    decode or sync, with the cached action encoder and with all 5 frames re-encoded.
//! 2. Live: three sim edge agents at 30 FPS (default sim resolution) -> router -> server with
//!    its defaults, so paced to the domain's 10 Hz: sets dropped, capture -> step latency
//!    p50/p99 (measured at a subscriber of the live steps), and the server's resident memory
//!    over the run (`--rss-minutes` for the long one).
//! 3. Ceiling: pre-encoded frames of three cameras pushed faster than the server can keep up,
//!    pacing off; the step rate it sustains against the inference-only bound, measured again
//!    right after it: on a shared machine the bound drifts by up to 2x between runs a minute
//!    apart, so the ratio is taken against the mean of the two and both are printed.

// A benchmark should stop loudly at the first surprise.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{Result, anyhow};
use mvsa_domain::DomainSpec;
use mvsa_fusion_server::engine::{EncoderMode, Engine};
use mvsa_fusion_server::sync::SyncConfig;
use mvsa_fusion_server::{Config, Server};
use mvsa_model::runtime::{self, SessionOptions};
use mvsa_proto::Step;
use mvsa_sim::{World, WorldParams};
use mvsa_tests::TestRouter;

fn models() -> PathBuf {
    std::env::var_os("MVSA_TEST_MODELS").map_or_else(
        || PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../models/onion_sorting"),
        PathBuf::from,
    )
}

fn flag(name: &str, default: f64) -> f64 {
    let args: Vec<String> = std::env::args().collect();
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1))
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

/// Preprocessed inputs of `n` consecutive 30 FPS sets of every view.
fn inputs(spec: &DomainSpec, engine: &Engine, n: usize) -> Vec<Vec<Option<Arc<[f32]>>>> {
    let world = World::from_name(&spec.name, 3, WorldParams::default()).unwrap();
    let pre = engine.manifest().preprocessing.clone();
    let mut frame = world.new_frame();
    (0..n)
        .map(|k| {
            engine
                .views()
                .iter()
                .map(|v| {
                    let cam = world.camera_index(v).unwrap();
                    world
                        .render(cam, k as i64 * 33_333_333, &mut frame)
                        .unwrap();
                    let mut x = vec![0.0; pre.frame_len()];
                    pre.apply(&frame, &mut x);
                    Some(Arc::from(x))
                })
                .collect()
        })
        .collect()
}

fn inference_only(spec: &DomainSpec, mode: EncoderMode, sets: usize) -> Result<f64> {
    let env = runtime::environment(None)?;
    let mut engine = Engine::load(&models(), spec, env, SessionOptions::default(), mode)?;
    let data = inputs(spec, &engine, 40);
    for set in data.iter().take(10) {
        engine.step(set)?;
    }
    let t = Instant::now();
    for k in 0..sets {
        engine.step(&data[k % data.len()])?;
    }
    Ok(sets as f64 / t.elapsed().as_secs_f64())
}

/// What the bench keeps of the live steps: counters and one latency per step, preallocated so
/// the bench's own memory does not grow during the run.
struct Live {
    steps: u64,
    complete: u64,
    latencies_ms: Vec<f32>,
}

async fn subscribe_live(
    session: &zenoh::Session,
    expected: usize,
) -> Result<(zenoh::pubsub::Subscriber<()>, Arc<Mutex<Live>>)> {
    let live = Arc::new(Mutex::new(Live {
        steps: 0,
        complete: 0,
        latencies_ms: Vec::with_capacity(expected + 1024),
    }));
    let sink = live.clone();
    let sub = session
        .declare_subscriber("mvsa/state_action/*")
        .callback(move |sample| {
            let now = mvsa_fusion_server::server::unix_now_ns();
            if let Ok(step) = serde_json::from_slice::<Step>(&sample.payload().to_bytes()) {
                let newest = step
                    .views
                    .iter()
                    .filter_map(|v| v.capture_ns)
                    .max()
                    .unwrap_or(step.time_ns);
                let mut l = sink.lock().unwrap();
                l.steps += 1;
                l.complete += u64::from(step.views.iter().all(|v| v.present));
                l.latencies_ms
                    .push((now.saturating_sub(newest) as f64 * 1e-6) as f32);
            }
        })
        .await
        .map_err(|e| anyhow!("{e}"))?;
    Ok((sub, live))
}

fn proc_rss_kib(pid: u32) -> u64 {
    std::fs::read_to_string(format!("/proc/{pid}/status"))
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmRSS:"))
                .and_then(|l| l.split_whitespace().nth(1)?.parse().ok())
        })
        .unwrap_or(0)
}

async fn status(client: &zenoh::Session) -> Result<serde_json::Value> {
    let replies = client
        .get("mvsa/status")
        .await
        .map_err(|e| anyhow!("{e}"))?;
    let r = replies.recv_async().await.map_err(|e| anyhow!("{e}"))?;
    let s = r.result().map_err(|_| anyhow!("status error"))?;
    Ok(serde_json::from_slice(&s.payload().to_bytes())?)
}

/// The server as its own process (the `fusion-server` binary), so its resident memory is its own.
async fn live_run(fps: f64, seconds: f64, rss_every: Duration) -> Result<()> {
    let router = TestRouter::start().await?;
    let data = tempfile::tempdir()?;
    let mut server = std::process::Command::new(env!("CARGO_BIN_EXE_fusion-server"))
        .args(["--domain", "onion_sorting", "--models"])
        .arg(models())
        .arg("--data-dir")
        .arg(data.path())
        .args(router.client_flags())
        .env("RUST_LOG", "warn")
        .spawn()?;
    let pid = server.id();
    let client = router.client().await?;
    mvsa_tests::eventually_async(Duration::from_secs(30), "server up", || async {
        status(&client).await.ok()
    })
    .await?;
    let frames = (seconds * fps).round() as u64;
    let (sub, live) = subscribe_live(&client, frames as usize).await?;
    // Both subscriptions (the server's on the cameras, ours on the live steps) are routed
    // before the first frame is captured, so a set missing below is the server's.
    mvsa_tests::wait_for_subscriber(&router, "cams/probe/probe").await?;
    mvsa_tests::wait_for_subscriber(&router, "mvsa/state_action/probe").await?;
    let mut agents = Vec::new();
    for cam in ["front", "side", "top"] {
        let mut args = mvsa_edge_agent::Args::sim_client(cam, router.endpoint())?;
        args.zenoh = router.client_args();
        args.fps = Some(fps);
        args.max_frames = Some(frames);
        args.stats_interval_s = 0.0;
        let c = mvsa_edge_agent::Config::from_args(&args)?;
        agents.push(tokio::spawn(mvsa_edge_agent::run(
            c,
            std::future::pending(),
        )));
    }
    let started = Instant::now();
    let mut rss = vec![(0.0, proc_rss_kib(pid))];
    while agents.iter().any(|a| !a.is_finished()) {
        tokio::time::sleep(rss_every.min(Duration::from_secs(1))).await;
        if started.elapsed().as_secs_f64() - rss.last().map_or(0.0, |r| r.0)
            >= rss_every.as_secs_f64()
        {
            rss.push((started.elapsed().as_secs_f64(), proc_rss_kib(pid)));
        }
    }
    let mut captured = 0;
    for a in agents {
        captured += a.await??.captured;
    }
    tokio::time::sleep(Duration::from_millis(500)).await;
    drop(sub);
    let status = status(&client).await?;
    // SIGTERM: the clean shutdown path.
    let _ = std::process::Command::new("kill")
        .args(["-TERM", &pid.to_string()])
        .status();
    let exit = tokio::task::spawn_blocking(move || server.wait()).await??;
    let (steps, complete, mut lat) = {
        let l = live.lock().unwrap();
        (l.steps, l.complete, l.latencies_ms.clone())
    };
    lat.sort_by(f32::total_cmp);
    let pct = |p: f64| -> f64 {
        lat.get(((lat.len().max(1) - 1) as f64 * p).round() as usize)
            .map_or(f64::NAN, |v| f64::from(*v))
    };
    let drops: Vec<u64> = status["cameras"]
        .as_array()
        .map(|c| {
            c.iter()
                .map(|c| c["intake_dropped"].as_u64().unwrap_or(0))
                .collect()
        })
        .unwrap_or_default();
    println!(
        "live {fps} FPS x 3 cameras, {seconds:.0} s: frames captured {captured} ({} per camera), steps received live {steps} (complete {complete}), stored {}, sync {}, intake drops {drops:?}, refused {}",
        captured / 3,
        status["steps"]["stored"],
        status["sync"],
        status["rejected"],
    );
    println!(
        "  capture -> step latency: p50 {:.1} ms, p99 {:.1} ms, max {:.1} ms",
        pct(0.5),
        pct(0.99),
        pct(1.0)
    );
    // Cameras faster than the domain's rate are paced to it: the frames left out make no step.
    let thinned = status["cameras"]
        .as_array()
        .and_then(|c| c.iter().filter_map(|c| c["frames_thinned"].as_u64()).min())
        .unwrap_or(0);
    let expected = (captured / 3).saturating_sub(thinned);
    println!(
        "  sets dropped (frames per camera, less the {thinned} thinned to the domain's rate, = {expected}, - steps): {}",
        expected.saturating_sub(steps)
    );
    let line: Vec<String> = rss
        .iter()
        .map(|(t, k)| format!("{t:.0}s {:.1}", *k as f64 / 1024.0))
        .collect();
    println!(
        "  fusion-server process RSS MiB: {}; exit {exit}",
        line.join(", ")
    );
    mvsa_tests::close_session(client).await?;
    router.close().await
}

/// Offers sets at 1.5 times `bound` for `seconds`; returns the sets per second served.
async fn ceiling(spec: &DomainSpec, seconds: f64, bound: f64) -> Result<f64> {
    let router = TestRouter::start().await?;
    let data = tempfile::tempdir()?;
    // Pre-encoded frames, as the agents send them (JPEG RGB + PNG depth).
    let world = World::from_name(&spec.name, 5, WorldParams::default())?;
    let encoder = mvsa_edge_agent::encode::Encoder::default();
    let mut frame = world.new_frame();
    let rate = bound * 1.5;
    let mut config = Config::new(
        spec.clone(),
        models(),
        data.path().to_owned(),
        router.client_args().to_config()?,
    );
    config.sync = SyncConfig::for_rate(rate);
    // Every set offered is inferred: not paced to the domain's rate.
    config.pace_hz = None;
    let server = Server::start(config).await?;
    let client = router.client().await?;
    let (sub, live) = subscribe_live(&client, 0).await?;
    let publishers: Vec<_> = {
        let mut p = Vec::new();
        for cam in ["front", "side", "top"] {
            p.push(
                client
                    .declare_publisher(format!("cams/{cam}/rgbd"))
                    .congestion_control(zenoh::qos::CongestionControl::Block)
                    .await
                    .map_err(|e| anyhow!("{e}"))?,
            );
        }
        p
    };
    let images: Vec<Vec<mvsa_proto::Frame>> = ["front", "side", "top"]
        .iter()
        .map(|cam| {
            let c = world.camera_index(cam).unwrap();
            (0..20)
                .map(|k| {
                    world.render(c, k * 100_000_000, &mut frame).unwrap();
                    encoder
                        .encode(
                            &frame,
                            mvsa_edge_agent::encode::FrameMeta {
                                camera: mvsa_proto::CameraId::new(*cam).unwrap(),
                                seq: 0,
                                capture_ns: 0,
                                depth_units_per_m: 1000.0,
                                intrinsics: None,
                            },
                        )
                        .unwrap()
                })
                .collect()
        })
        .collect();
    let period = Duration::from_secs_f64(1.0 / rate);
    let start = Instant::now();
    let mut next = start;
    let mut k = 0u64;
    while start.elapsed().as_secs_f64() < seconds {
        let now_ns = mvsa_fusion_server::server::unix_now_ns();
        for (c, p) in publishers.iter().enumerate() {
            let mut f = images[c][(k % 20) as usize].clone();
            f.seq = k;
            f.capture_ns = now_ns + c as u64 * 1000;
            p.put(mvsa_proto::encode_frame(&f)?)
                .await
                .map_err(|e| anyhow!("{e}"))?;
        }
        k += 1;
        next += period;
        tokio::time::sleep_until(next.into()).await;
    }
    let elapsed = start.elapsed().as_secs_f64();
    tokio::time::sleep(Duration::from_millis(500)).await;
    drop(sub);
    let summary = server.stop().await?;
    let steps = live.lock().unwrap().steps;
    let achieved = steps as f64 / elapsed;
    println!(
        "ceiling: offered {rate:.0} sets/s for {elapsed:.0} s ({k} sets), served {steps} steps = {achieved:.1} sets/s (intake/sync drops: unmatched {}, partial {})",
        summary.sync.unmatched, summary.sync.partial_sets
    );
    mvsa_tests::close_session(client).await?;
    router.close().await?;
    Ok(achieved)
}

#[tokio::main(flavor = "multi_thread", worker_threads = 2)]
async fn main() -> Result<()> {
    if std::env::args().any(|a| a == "--help") {
        println!(
            "pipeline bench: --seconds S (live run, 20) --rss-minutes M (long live run, 0 = off) --ceiling-seconds S (10) --sets N (inference-only, 300)"
        );
        return Ok(());
    }
    let spec = DomainSpec::builtin("onion_sorting")?;
    let sets = flag("--sets", 300.0) as usize;
    let cached = inference_only(&spec, EncoderMode::Cached, sets)?;
    let recompute = inference_only(&spec, EncoderMode::RecomputeWindow, sets / 3)?;
    println!(
        "inference only (3 views, batch 1, 1 intra-op thread): cached encoder {cached:.1} sets/s ({:.2} ms/set); re-encoding all 5 frames {recompute:.1} sets/s ({:.2} ms/set): cache speed-up x{:.2}",
        1e3 / cached,
        1e3 / recompute,
        cached / recompute
    );
    let rss_minutes = flag("--rss-minutes", 0.0);
    if rss_minutes > 0.0 {
        live_run(30.0, rss_minutes * 60.0, Duration::from_secs(60)).await?;
    } else {
        live_run(30.0, flag("--seconds", 20.0), Duration::from_secs(5)).await?;
    }
    let achieved = ceiling(&spec, flag("--ceiling-seconds", 10.0), cached).await?;
    let after = inference_only(&spec, EncoderMode::Cached, sets)?;
    let bound = (cached + after) / 2.0;
    println!(
        "ceiling ratio: {achieved:.1} sets/s served against the inference-only bound {bound:.1} sets/s (mean of {cached:.1} before and {after:.1} after): {:.2}",
        achieved / bound
    );
    Ok(())
}
