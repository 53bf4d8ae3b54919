//! Edge-agent cost and latency on loopback: CPU time per frame for capture + encode + publish,
//! and publish -> receive latency, with a real router and the real `edge-agent` binary.
//!
//! `cargo bench --profile dev -p mvsa-edge-agent --bench pipeline` (figures in edge-agent/README.md).
//! Capture is a preloaded replay (a memory copy, like a camera driver's), so the figures are
//! the agent's own cost, not the simulator's rendering.

// Outside #[test] functions too, a test or benchmark should stop loudly at the first surprise.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::process::{Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use mvsa_proto::keys::CamPrefix;
use mvsa_proto::{DecodeLimits, decode_frame};
use mvsa_sim::generate::{GenerateConfig, generate};
use mvsa_sim::{World, WorldParams};
use mvsa_tests::TestRouter;

struct Case {
    width: u32,
    height: u32,
    fps: u32,
    rgb: &'static str,
}

fn clock_ticks_per_s() -> f64 {
    Command::new("getconf")
        .arg("CLK_TCK")
        .output()
        .ok()
        .and_then(|o| String::from_utf8(o.stdout).ok())
        .and_then(|s| s.trim().parse().ok())
        .unwrap_or(100.0)
}

/// utime + stime of a process, in seconds.
fn cpu_s(pid: u32, ticks: f64) -> f64 {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap_or_default();
    // Fields after the parenthesised command name; utime and stime are the 12th and 13th.
    let rest = stat.rsplit_once(')').map_or("", |(_, r)| r);
    let fields: Vec<&str> = rest.split_whitespace().collect();
    let field = |i: usize| {
        fields
            .get(i)
            .and_then(|v| v.parse::<f64>().ok())
            .unwrap_or(0.0)
    };
    (field(11) + field(12)) / ticks
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

#[tokio::main(flavor = "multi_thread", worker_threads = 2)]
async fn main() -> anyhow::Result<()> {
    let ticks = clock_ticks_per_s();
    let cases = [
        Case {
            width: 640,
            height: 480,
            fps: 30,
            rgb: "jpeg",
        },
        Case {
            width: 640,
            height: 480,
            fps: 30,
            rgb: "png",
        },
        Case {
            width: 160,
            height: 96,
            fps: 30,
            rgb: "jpeg",
        },
        Case {
            width: 160,
            height: 96,
            fps: 30,
            rgb: "png",
        },
    ];
    let warmup = Duration::from_secs(3);
    let measure = Duration::from_secs(12);
    println!(
        "| resolution | rgb / depth | FPS | CPU (% of one core) | CPU ms / frame | frames received / expected | latency p50 ms | p99 ms |"
    );
    println!("| --- | --- | --- | --- | --- | --- | --- | --- |");
    for case in &cases {
        let dir = tempfile::tempdir()?;
        let root = dir.path().join("ds");
        let params = WorldParams {
            width: case.width,
            height: case.height,
            episode_s: Some(5.0),
            ..WorldParams::default()
        };
        generate(
            &World::from_name("onion_sorting", 1, params)?,
            &root,
            &GenerateConfig::default(),
        )?;

        let router = TestRouter::start_tcp().await?;
        let receiver = router.client().await?;
        let latencies = Arc::new(Mutex::new(Vec::<f64>::new()));
        let measuring = Arc::new(std::sync::atomic::AtomicBool::new(false));
        let (sink, on) = (latencies.clone(), measuring.clone());
        let sub = receiver
            .declare_subscriber(CamPrefix::default().all())
            .callback(move |s| {
                let now = mvsa_edge_agent::unix_now_ns();
                if let Ok(f) = decode_frame(&s.payload().to_bytes(), &DecodeLimits::default())
                    && on.load(std::sync::atomic::Ordering::Relaxed)
                {
                    sink.lock()
                        .unwrap()
                        .push(now.saturating_sub(f.capture_ns) as f64 / 1e6);
                }
            })
            .await
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        let mut agent = Command::new(env!("CARGO_BIN_EXE_edge-agent"))
            .args([
                "--camera",
                "front",
                "--source",
                "replay",
                "--preload",
                "--loop",
            ])
            .args(["--dataset", root.to_str().unwrap_or_default()])
            .args([
                "--fps",
                &case.fps.to_string(),
                "--rgb-encoding",
                case.rgb,
                "--stats-interval-s",
                "0",
            ])
            .args(router.client_flags())
            .env("RUST_LOG", "warn")
            .stdout(Stdio::null())
            .spawn()?;
        tokio::time::sleep(warmup).await;
        measuring.store(true, std::sync::atomic::Ordering::Relaxed);
        let (cpu0, t0) = (cpu_s(agent.id(), ticks), Instant::now());
        tokio::time::sleep(measure).await;
        let (cpu1, wall) = (cpu_s(agent.id(), ticks), t0.elapsed().as_secs_f64());
        measuring.store(false, std::sync::atomic::Ordering::Relaxed);
        agent.kill()?;
        agent.wait()?;
        drop(sub);
        receiver.close().await.map_err(|e| anyhow::anyhow!("{e}"))?;
        router.close().await?;

        let mut lat = latencies.lock().unwrap().clone();
        lat.sort_by(f64::total_cmp);
        let expected = (wall * f64::from(case.fps)).round();
        let cpu = cpu1 - cpu0;
        println!(
            "| {}x{} | {} / png16 | {} | {:.1} | {:.2} | {} / {} | {:.2} | {:.2} |",
            case.width,
            case.height,
            case.rgb,
            case.fps,
            100.0 * cpu / wall,
            1e3 * cpu / (lat.len().max(1) as f64),
            lat.len(),
            expected,
            percentile(&lat, 0.5),
            percentile(&lat, 0.99),
        );
    }
    Ok(())
}
