//! The edge agent against a real Zenoh router on loopback.

// Outside #[test] functions too, a test or benchmark should stop loudly at the first surprise.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::BTreeMap;
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use clap::Parser as _;
use mvsa_edge_agent::encode::decode_pixels;
use mvsa_edge_agent::{Args, Config, Snapshot, run};
use mvsa_proto::CameraId;
use mvsa_proto::keys::CamPrefix;
use mvsa_sim::{World, WorldParams};
use mvsa_tests::{
    STEP_TIMEOUT, TestRouter, close_session, collect_frames, eventually, init_tracing, try_within,
    wait_for_subscriber, within,
};
use zenoh::sample::SampleKind;

fn agent_args(router: &TestRouter, extra: &[&str]) -> Args {
    let mut args =
        Args::try_parse_from(std::iter::once("edge-agent").chain(extra.iter().copied())).unwrap();
    args.zenoh = router.client_args();
    args
}

/// Runs an in-process agent to completion (it stops after --max-frames).
async fn run_agent(args: Args) -> anyhow::Result<Snapshot> {
    let config = Config::from_args(&args)?;
    Ok(within(
        Duration::from_secs(60),
        "agent run",
        run(config, std::future::pending()),
    )
    .await??)
}

fn world(seed: u64, w: u32, h: u32) -> World {
    World::from_name(
        "onion_sorting",
        seed,
        WorldParams {
            width: w,
            height: h,
            ..WorldParams::default()
        },
    )
    .unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sim_frames_arrive_in_order_with_the_rendered_pixels() -> anyhow::Result<()> {
    init_tracing();
    let router = TestRouter::start().await?;
    let receiver = router.client().await?;
    let (sub, frames) = collect_frames(&receiver).await?;
    // The subscription reaches the router before the agent's first frame.
    wait_for_subscriber(&router, "cams/probe/probe").await?;

    let summary = run_agent(agent_args(
        &router,
        &[
            "--camera",
            "side",
            "--seed",
            "5",
            "--fps",
            "20",
            "--max-frames",
            "60",
            "--rgb-encoding",
            "png",
        ],
    ))
    .await?;
    assert_eq!(summary.captured, 60);
    // Give the last frames time to arrive.
    eventually(STEP_TIMEOUT, "last frame", || {
        (frames.lock().unwrap().frames.len() as u64 >= summary.published.min(57)).then_some(())
    })
    .await?;
    tokio::time::sleep(Duration::from_millis(200)).await;

    let frames = {
        let collected = frames.lock().unwrap();
        assert_eq!(collected.undecodable, 0);
        collected.frames.clone()
    };
    assert!(
        frames.len() as f64 >= 0.95 * summary.captured as f64,
        "received {} of {} frames ({summary:?})",
        frames.len(),
        summary.captured
    );
    assert!(
        frames
            .windows(2)
            .all(|w| w[0].seq < w[1].seq && w[0].capture_ns < w[1].capture_ns)
    );
    // Lossless PNG: every pixel is exactly what the simulator renders for the stamped instant.
    let world = world(5, 160, 96);
    let cam = world.camera_index("side")?;
    let mut expected = world.new_frame();
    for frame in frames.iter().step_by(7) {
        assert_eq!(frame.camera.as_str(), "side");
        world.render(cam, frame.capture_ns as i64, &mut expected)?;
        assert_eq!(decode_pixels(frame)?, expected, "frame {}", frame.seq);
    }

    drop(sub);
    close_session(receiver).await?;
    router.close().await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn jpeg_frames_are_within_tolerance() -> anyhow::Result<()> {
    init_tracing();
    let router = TestRouter::start().await?;
    let receiver = router.client().await?;
    let (sub, frames) = collect_frames(&receiver).await?;
    wait_for_subscriber(&router, "cams/probe/probe").await?;
    let summary = run_agent(agent_args(
        &router,
        &[
            "--camera",
            "top",
            "--fps",
            "20",
            "--max-frames",
            "20",
            "--jpeg-quality",
            "90",
        ],
    ))
    .await?;
    eventually(STEP_TIMEOUT, "frames", || {
        (frames.lock().unwrap().frames.len() as u64 >= summary.published).then_some(())
    })
    .await?;

    let world = world(1, 160, 96);
    let cam = world.camera_index("top")?;
    let mut expected = world.new_frame();
    let frames = {
        let collected = frames.lock().unwrap();
        assert_eq!(collected.undecodable, 0);
        collected.frames.clone()
    };
    assert!(frames.len() as u64 <= summary.published);
    for frame in &frames {
        world.render(cam, frame.capture_ns as i64, &mut expected)?;
        let got = decode_pixels(frame)?;
        assert_eq!(got.depth, expected.depth, "depth is lossless");
        let mean_err = got
            .rgb
            .iter()
            .zip(&expected.rgb)
            .map(|(a, b)| f64::from(a.abs_diff(*b)))
            .sum::<f64>()
            / got.rgb.len() as f64;
        assert!(
            mean_err < 6.0,
            "frame {}: mean abs rgb error {mean_err:.2}",
            frame.seq
        );
    }
    drop(sub);
    close_session(receiver).await?;
    router.close().await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_flags_are_refused_with_their_name() {
    let router = TestRouter::start().await.unwrap();
    for (extra, flag) in [
        (&["--camera", "a/b"][..], "--camera"),
        (&["--camera", "nosuchcam"][..], "--camera"),
        (
            &["--camera", "front", "--domain", "nosuchdomain"][..],
            "--domain",
        ),
        (&["--camera", "front", "--fps", "0"][..], "--fps"),
        (
            &["--camera", "front", "--max-frames", "0"][..],
            "--max-frames",
        ),
        (&["--camera", "front", "--queue", "0"][..], "--queue"),
        // Once a panic (`Duration::from_secs_f64`) and an abort (a queue's room allocated up
        // front).
        (
            &["--camera", "front", "--stats-interval-s", "1e30"][..],
            "--stats-interval-s",
        ),
        (
            &["--camera", "front", "--queue", "100000000000000"][..],
            "--queue",
        ),
        (
            &["--camera", "front", "--degrade", "melt@1s"][..],
            "--degrade",
        ),
        (
            &["--camera", "front", "--source", "replay"][..],
            "--dataset",
        ),
        // A simulated camera is never unplugged.
        (
            &["--camera", "front", "--reopen-after-s", "2"][..],
            "--reopen-after-s",
        ),
        (
            &[
                "--camera",
                "front",
                "--source",
                "realsense",
                "--reopen-after-s",
                "0.5",
            ][..],
            "--reopen-after-s",
        ),
        (
            &[
                "--camera",
                "front",
                "--source",
                "realsense",
                "--reopen-after-s",
                "NaN",
            ][..],
            "--reopen-after-s",
        ),
        (
            &[
                "--camera",
                "front",
                "--source",
                "realsense",
                "--reopen-after-s",
                "1e30",
            ][..],
            "--reopen-after-s",
        ),
    ] {
        let err = Config::from_args(&agent_args(&router, extra))
            .unwrap_err()
            .to_string();
        assert!(err.starts_with(flag), "{extra:?}: {err}");
    }
    router.close().await.unwrap();
}

/// A camera device is reopened after 2 s without a frame unless told otherwise; 0 turns it off.
#[cfg(feature = "realsense")]
#[test]
fn reopen_after_defaults_to_two_seconds_and_zero_turns_it_off() {
    let parse = |extra: &[&str]| {
        let args = Args::try_parse_from(
            ["edge-agent", "--camera", "front", "--source", "realsense"]
                .into_iter()
                .chain(extra.iter().copied()),
        )
        .unwrap();
        Config::from_args(&args).unwrap().reopen_after
    };
    assert_eq!(parse(&[]), Some(mvsa_edge_agent::DEFAULT_REOPEN_AFTER));
    assert_eq!(parse(&["--reopen-after-s", "0"]), None);
    assert_eq!(
        parse(&["--reopen-after-s", "7.5"]),
        Some(Duration::from_millis(7500))
    );
    let sim = Args::try_parse_from(["edge-agent", "--camera", "front"]).unwrap();
    assert_eq!(Config::from_args(&sim).unwrap().reopen_after, None);
}

struct Agent(Child);

impl Agent {
    fn spawn(router_endpoint: &str, camera: &str) -> Self {
        let child = Command::new(env!("CARGO_BIN_EXE_edge-agent"))
            .args([
                "--camera",
                camera,
                "-m",
                "client",
                "-e",
                router_endpoint,
                "--no-multicast-scouting",
            ])
            .env("RUST_LOG", "warn")
            .stdout(Stdio::null())
            .stderr(Stdio::inherit())
            .spawn()
            .unwrap();
        Self(child)
    }
}

impl Drop for Agent {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn liveliness_follows_the_process_and_frames_survive_a_router_restart() -> anyhow::Result<()>
{
    init_tracing();
    let mut router = TestRouter::start_tcp().await?;
    let mut agent = Agent::spawn(router.endpoint(), "front");
    let prefix = CamPrefix::default();
    let camera = CameraId::new("front")?;

    let watcher = router.client().await?;
    let alive = watcher
        .liveliness()
        .declare_subscriber(prefix.all_liveliness())
        .history(true)
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let up = try_within(STEP_TIMEOUT, "token appears", alive.recv_async()).await?;
    assert_eq!(
        (up.kind(), prefix.parse_liveliness(up.key_expr().as_str())?),
        (SampleKind::Put, camera.clone())
    );
    drop(alive);
    close_session(watcher).await?;

    // The router goes away and comes back on the same endpoint; the agent is not restarted.
    router.stop().await?;
    tokio::time::sleep(Duration::from_millis(500)).await;
    router.restart().await?;
    let receiver = router.client().await?;
    let (sub, frames) = collect_frames(&receiver).await?;
    eventually(
        Duration::from_secs(30),
        "frames after the router restart",
        || (frames.lock().unwrap().frames.len() >= 5).then_some(()),
    )
    .await?;
    let seqs: BTreeMap<u64, ()> = frames
        .lock()
        .unwrap()
        .frames
        .iter()
        .map(|f| (f.seq, ()))
        .collect();
    assert!(seqs.len() >= 5);

    // A killed host (no clean shutdown) loses its token within the session lease.
    let alive = receiver
        .liveliness()
        .declare_subscriber(prefix.all_liveliness())
        .history(true)
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let up = try_within(STEP_TIMEOUT, "token after restart", alive.recv_async()).await?;
    assert_eq!(up.kind(), SampleKind::Put);
    agent.0.kill()?;
    agent.0.wait()?;
    let gone = try_within(
        Duration::from_secs(20),
        "token withdrawn after kill",
        alive.recv_async(),
    )
    .await?;
    assert_eq!(
        (
            gone.kind(),
            prefix.parse_liveliness(gone.key_expr().as_str())?
        ),
        (SampleKind::Delete, camera)
    );

    drop(alive);
    drop(sub);
    close_session(receiver).await?;
    router.close().await
}
