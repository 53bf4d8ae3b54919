//! `mvsa record` against real edge agents through a real router: the dataset it writes reads
//! back with the simulator's exact pixels and an empty labels template.

// Outside #[test] functions too, a test should stop loudly at the first surprise.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::BTreeSet;
use std::time::Duration;

use clap::Parser as _;
use mvsa_cli::record::{RecordArgs, run};
use mvsa_domain::dataset::Dataset;
use mvsa_sim::{World, WorldParams};
use mvsa_tests::{TestRouter, init_tracing, within};

const CAMERAS: [&str; 3] = ["front", "side", "top"];

#[derive(clap::Parser)]
struct Cli {
    #[command(flatten)]
    record: RecordArgs,
}

/// Records (with the `record` flags, `--seconds` among them) the sim agents of `cameras` (world
/// seed 9) capturing `frames` frames at `fps`, the sim degrading cameras as `degrade` says:
/// `(camera, --degrade value)`.
async fn record_agents(
    router: &TestRouter,
    out: &std::path::Path,
    cameras: &[&str],
    fps: f64,
    frames: u64,
    record: &[&str],
    degrade: &[(&str, &str)],
) -> anyhow::Result<mvsa_cli::record::RecordSummary> {
    let args = Cli::try_parse_from(
        [
            "record",
            "--domain",
            "onion_sorting",
            "--out",
            out.to_str().unwrap(),
            "-m",
            "client",
            "-e",
            router.endpoint(),
            "--no-multicast-scouting",
        ]
        .iter()
        .chain(record),
    )?
    .record;
    let recorder = tokio::spawn(run(args, std::future::pending()));
    tokio::time::sleep(Duration::from_millis(300)).await;

    let mut agents = Vec::new();
    for &camera in cameras {
        let mut flags = mvsa_edge_agent::Args::sim_client(camera, router.endpoint())?;
        flags.seed = 9;
        flags.fps = Some(fps);
        flags.max_frames = Some(frames);
        flags.rgb_encoding = mvsa_edge_agent::encode::RgbCodec::Png;
        flags.degrade = degrade
            .iter()
            .filter(|(c, _)| *c == camera)
            .map(|(_, d)| (*d).to_owned())
            .collect();
        let config = mvsa_edge_agent::Config::from_args(&flags)?;
        agents.push(tokio::spawn(mvsa_edge_agent::run(
            config,
            std::future::pending(),
        )));
    }
    let summary = within(Duration::from_secs(30), "recording", recorder).await???;
    for agent in agents {
        agent.await??;
    }
    Ok(summary)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn records_synchronized_sets_that_read_back_exactly() -> anyhow::Result<()> {
    init_tracing();
    let router = TestRouter::start().await?;
    let dir = tempfile::tempdir()?;
    let out = dir.path().join("recording");
    let summary = record_agents(
        &router,
        &out,
        &CAMERAS,
        10.0,
        45,
        &["--seconds", "3.0"],
        &[],
    )
    .await?;
    assert!(summary.steps >= 25, "{summary:?}");
    assert!(summary.rejected.is_empty(), "{summary:?}");

    let dataset = Dataset::open(&out)?;
    assert_eq!(dataset.n_steps() as u64, summary.steps);
    let world = World::from_name("onion_sorting", 9, WorldParams::default())?;
    let mut expected = world.new_frame();
    let (mut complete, mut checked) = (0, 0);
    let mut last_t = None;
    for step in dataset.steps(0) {
        let step = step?;
        assert!(
            step.record
                .experts
                .iter()
                .all(|e| e.action.is_none() && e.state.is_empty())
        );
        assert!(last_t < Some(step.record.t_ns), "steps in time order");
        last_t = Some(step.record.t_ns);
        complete += usize::from(step.frames.iter().all(Option::is_some));
        for (view, frame) in step.frames.iter().enumerate() {
            let camera = &dataset.meta().cameras[view].camera;
            let Some(frame) = frame else { continue };
            let capture_ns = step.record.cameras[camera].capture_ns.unwrap();
            world.render(world.camera_index(camera)?, capture_ns, &mut expected)?;
            assert_eq!(frame, &expected, "{camera} at step {}", step.record.step);
            checked += 1;
        }
    }
    // Three agents at 10 FPS each: nearly every set is complete.
    assert!(
        complete as u64 * 10 >= summary.steps * 9,
        "{complete} of {} complete",
        summary.steps
    );
    assert!(checked >= 75);
    router.close().await
}

/// Cameras at 30 FPS are recorded at the domain's 10 Hz, the rate the dataset declares and
/// the networks train at: two of every three frames are left out.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_camera_faster_than_the_domain_is_recorded_at_its_rate() -> anyhow::Result<()> {
    init_tracing();
    let router = TestRouter::start().await?;
    let dir = tempfile::tempdir()?;
    let out = dir.path().join("recording");
    let summary = record_agents(
        &router,
        &out,
        &CAMERAS,
        30.0,
        120,
        &["--seconds", "3.0"],
        &[],
    )
    .await?;
    assert!(summary.rejected.is_empty(), "{summary:?}");
    for camera in ["front", "side", "top"] {
        let written = summary.frames.get(camera).copied().unwrap_or(0);
        let thinned = summary.thinned.get(camera).copied().unwrap_or(0);
        assert!(written > 0 && thinned >= written * 3 / 2, "{summary:?}");
    }
    let dataset = Dataset::open(&out)?;
    let times: Vec<i64> = dataset
        .steps(0)
        .map(|s| s.map(|s| s.record.t_ns))
        .collect::<Result<_, _>>()?;
    // Steps a domain period apart from the first on (a camera plainly faster is thinned from
    // its second frame, before its rate is measured).
    let gaps_ms: Vec<f64> = times
        .windows(2)
        .map(|w| (w[1] - w[0]) as f64 * 1e-6)
        .collect();
    let mean = gaps_ms.iter().sum::<f64>() / gaps_ms.len() as f64;
    assert!(
        gaps_ms.len() >= 15 && (95.0..105.0).contains(&mean),
        "{gaps_ms:?}"
    );
    assert!(gaps_ms.iter().all(|&g| g >= 50.0), "{gaps_ms:?}");
    router.close().await
}

/// A camera whose stream freezes is recorded for a second (a still scene for all the recorder
/// knows), then its frames are left out and counted, as the fusion server treats them: no
/// network trains on a picture of an instant gone by. The other cameras are recorded whole.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_frozen_camera_is_not_recorded_after_a_second() -> anyhow::Result<()> {
    init_tracing();
    let router = TestRouter::start().await?;
    let dir = tempfile::tempdir()?;
    let out = dir.path().join("recording");
    let degrade = [("top", "freeze@0s")];
    let summary = record_agents(
        &router,
        &out,
        &CAMERAS,
        10.0,
        40,
        &["--seconds", "3.5"],
        &degrade,
    )
    .await?;
    assert!(summary.rejected.is_empty(), "{summary:?}");
    let frozen = summary.frozen.get("top").copied().unwrap_or(0);
    let top = summary.frames.get("top").copied().unwrap_or(0);
    assert!(frozen >= 10 && (10..=12).contains(&top), "{summary:?}");
    assert_eq!(summary.frozen.len(), 1, "{summary:?}");
    // Top's frames were in the sets, written or left out; front and side are in every step but
    // a partial one (under load a frame can miss its set).
    assert!(top + frozen <= summary.steps, "{summary:?}");
    for camera in ["front", "side"] {
        let written = summary.frames.get(camera).copied().unwrap_or(0);
        assert!(
            written + summary.partial_steps >= summary.steps,
            "{summary:?}"
        );
    }
    let dataset = Dataset::open(&out)?;
    let with_top: Vec<bool> = dataset
        .steps(0)
        .map(|s| s.map(|s| s.record.cameras["top"].frame.is_some()))
        .collect::<Result<_, _>>()?;
    // Recorded while it could still be a still scene, then not.
    let first_absent = with_top.iter().position(|&p| !p).unwrap();
    assert!(with_top[first_absent..].iter().all(|&p| !p), "{with_top:?}");
    router.close().await
}

/// The top camera, published by hand on `client`: 60 grey 160x96 frames at 10 Hz, stamped
/// `ahead_ns` off the host clock (behind where negative). The task hands the session back
/// when done.
fn publish_top(client: zenoh::Session, ahead_ns: i64) -> tokio::task::JoinHandle<zenoh::Session> {
    tokio::spawn(async move {
        for seq in 0u64..60 {
            let stamp = mvsa_edge_agent::unix_now_ns().saturating_add_signed(ahead_ns);
            let bytes = mvsa_tests::uniform_frame("top", 160, 96, stamp, seq, 90).unwrap();
            if client.put("cams/top/rgbd", bytes).await.is_err() {
                break;
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
        client
    })
}

/// Records 4 s of the front and side sim agents and of top, published by this test, its host
/// clock `top_ahead_ns` ahead of this host's (behind where negative), its stamps and its clock
/// queryable's readings alike.
async fn record_beside_top(
    router: &TestRouter,
    out: &std::path::Path,
    top_ahead_ns: i64,
) -> anyhow::Result<mvsa_cli::record::RecordSummary> {
    let client = router.client().await?;
    let answer = move |now: u64| now.saturating_add_signed(top_ahead_ns).to_string();
    let clock = mvsa_tests::serve_clock(&client, "top", Duration::ZERO, answer).await?;
    let top = publish_top(client, top_ahead_ns);
    let summary = record_agents(
        router,
        out,
        &["front", "side"],
        10.0,
        45,
        &["--seconds", "4.0"],
        &[],
    )
    .await?;
    clock.abort();
    mvsa_tests::close_session(top.await?).await?;
    Ok(summary)
}

/// A camera whose host clock is 300 ms behind the others' is named in the summary, with
/// that offset, while the recording goes on.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_camera_whose_clock_is_off_is_named() -> anyhow::Result<()> {
    init_tracing();
    let router = TestRouter::start().await?;
    let dir = tempfile::tempdir()?;
    let out = dir.path().join("recording");
    let summary = record_beside_top(&router, &out, -300_000_000).await?;
    // The clock query: top's host clock 300 ms behind, the edge agents' on this host's.
    let host = &summary.clock_offsets_ms;
    assert!(
        host.get("top")
            .is_some_and(|ms| (-320.0..-280.0).contains(ms)),
        "{summary:?}"
    );
    for camera in ["front", "side"] {
        assert!(
            host.get(camera).is_some_and(|ms| ms.abs() < 20.0),
            "{summary:?}"
        );
    }
    let off = summary.clock_suspects.get("top").copied();
    assert!(
        off.is_some_and(|ms| (250.0..400.0).contains(&ms)),
        "{summary:?}"
    );
    assert_eq!(summary.clock_suspects.len(), 1, "{summary:?}");
    // Behind: it misses the steps its frames are too late for, and is not left out.
    assert!(summary.clock_left_out.is_empty(), "{summary:?}");
    assert!(
        summary.frames.get("top").copied().unwrap_or(0) * 2 < summary.steps,
        "{summary:?}"
    );
    router.close().await
}

/// A camera whose host clock is 300 ms ahead of the others' is left out of the recording and
/// named (its stamps would set every step's time, and the others' frames would miss it): the
/// other two views are in the steps.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_camera_whose_clock_is_ahead_is_left_out_and_named() -> anyhow::Result<()> {
    init_tracing();
    let router = TestRouter::start().await?;
    let dir = tempfile::tempdir()?;
    let out = dir.path().join("recording");
    let summary = record_beside_top(&router, &out, 300_000_000).await?;
    let off = summary.clock_suspects.get("top").copied();
    assert!(
        off.is_some_and(|ms| (-400.0..-250.0).contains(&ms)),
        "{summary:?}"
    );
    assert_eq!(
        summary.clock_left_out,
        BTreeSet::from(["top".to_owned()]),
        "{summary:?}"
    );
    // Once left out (at the first clock query, a second in): the steps hold front and side,
    // not top. Before, top's stamps set every step's time and the steps held top alone.
    let dataset = Dataset::open(&out)?;
    let present: Vec<[bool; 3]> = dataset
        .steps(0)
        .map(|s| s.map(|s| CAMERAS.map(|c| s.record.cameras[c].frame.is_some())))
        .collect::<Result<_, _>>()?;
    assert!(present.len() >= 20, "{present:?}");
    let (before, after) = present.split_at(present.len() - 10);
    assert!(
        after.iter().all(|p| p == &[true, true, false]),
        "front, side, top: {after:?} (before: {before:?})"
    );
    router.close().await
}

/// A camera whose host gives no clock reading (here: no clock queryable): named in the
/// summary with the queries it left unanswered, its clock not checked; the agents' hosts are
/// read and not named.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_camera_whose_host_gives_no_clock_reading_is_named() -> anyhow::Result<()> {
    init_tracing();
    let router = TestRouter::start().await?;
    let dir = tempfile::tempdir()?;
    let out = dir.path().join("recording");
    let client = router.client().await?;
    let top = publish_top(client, 0);
    // Queries a second apart: 1, 2, 3 and 4 s in.
    let record = ["--seconds", "5", "--clock-query-s", "1"];
    let summary = record_agents(&router, &out, &["front", "side"], 10.0, 55, &record, &[]).await?;
    mvsa_tests::close_session(top.await?).await?;
    let unanswered = summary.clock_unanswered.get("top").copied();
    assert!(unanswered >= Some(3), "{summary:?}");
    assert_eq!(summary.clock_unanswered.len(), 1, "{summary:?}");
    assert!(!summary.clock_offsets_ms.contains_key("top"), "{summary:?}");
    for camera in ["front", "side"] {
        assert!(summary.clock_offsets_ms.contains_key(camera), "{summary:?}");
    }
    router.close().await
}

/// No camera answers: the error names them. An `--out` that is not empty is refused before
/// the wait (it was refused only once every camera had answered).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn names_the_cameras_it_never_heard_from() {
    let router = TestRouter::start().await.unwrap();
    let dir = tempfile::tempdir().unwrap();
    let record = |out: &std::path::Path| {
        let mut argv = vec!["record", "--domain", "patrol", "--wait-s", "0.5", "--out"];
        argv.push(out.to_str().unwrap());
        argv.extend(router.client_flags());
        run(
            Cli::try_parse_from(argv).unwrap().record,
            std::future::pending(),
        )
    };
    let err = record(&dir.path().join("r")).await.unwrap_err().to_string();
    assert!(err.contains("cam1, cam2"), "{err}");
    // Had it waited first, no camera answering, the error would name the cameras.
    std::fs::write(dir.path().join("taken"), "").unwrap();
    let err = format!("{:#}", record(dir.path()).await.unwrap_err());
    assert!(err.contains("--out") && err.contains("non-empty"), "{err}");
    router.close().await.unwrap();
}

/// `--seconds` and `--wait-s` that no recording can last are refused when parsed:
/// `--wait-s 1e30` was a panic in `Duration::from_secs_f64`, `--wait-s NaN` a wait of "NaN s".
#[test]
fn durations_no_recording_can_last_are_refused() {
    let parse = |flag: &str, value: &str| {
        Cli::try_parse_from(["record", "--out", "o", &format!("{flag}={value}")]).map(|c| c.record)
    };
    let ok = parse("--wait-s", "2.5").unwrap();
    assert_eq!(ok.wait_s, 2.5);
    assert_eq!(parse("--seconds", "3").unwrap().seconds, Some(3.0));
    for flag in ["--seconds", "--wait-s"] {
        for (bad, why) in [
            ("0", "must be a positive number of seconds, not 0"),
            ("-1", "must be a positive number of seconds, not -1"),
            ("NaN", "must be a positive number of seconds, not NaN"),
            ("inf", "must be a positive number of seconds, not inf"),
            ("1e30", "s is longer than a duration can be"),
            ("soon", "\"soon\" is not a number of seconds"),
        ] {
            let err = parse(flag, bad)
                .err()
                .map(|e| e.to_string())
                .unwrap_or_default();
            assert!(
                err.contains(&format!("invalid value '{bad}' for '{flag}")),
                "{flag} {bad}: {err}"
            );
            assert!(err.contains(why), "{flag} {bad}: {err}");
        }
    }
}

/// A disk that fills mid-recording (here a file size limit of 8 KB, the same short write and
/// error) stops `mvsa record` with an error naming the steps kept, and what it wrote is a
/// dataset that reads back: the line the disk refused is cut off, the manifest is written.
/// It used to return at the error with no manifest, so the whole recording was unreadable.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_full_disk_stops_the_recording_and_keeps_what_it_wrote() -> anyhow::Result<()> {
    init_tracing();
    let router = TestRouter::start().await?;
    let dir = tempfile::tempdir()?;
    let out = dir.path().join("recording");
    // 16 blocks of 512 bytes. Frames of 32x24 stay far below it: the labels file, a line a
    // step, reaches it first.
    let recorder = mvsa_tests::with_file_size_limit(16, env!("CARGO_BIN_EXE_mvsa"))
        .args(["record", "--seconds", "30", "--out"])
        .arg(&out)
        .args(router.client_flags())
        .env("RUST_LOG", "warn")
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()?;
    let (stop, stopped) = tokio::sync::watch::channel(false);
    let mut agents = Vec::new();
    for camera in ["front", "side", "top"] {
        let mut flags = mvsa_edge_agent::Args::sim_client(camera, router.endpoint())?;
        (flags.width, flags.height, flags.fps) = (32, 24, Some(10.0));
        flags.max_frames = Some(300);
        flags.rgb_encoding = mvsa_edge_agent::encode::RgbCodec::Png;
        let config = mvsa_edge_agent::Config::from_args(&flags)?;
        let mut stopped = stopped.clone();
        agents.push(tokio::spawn(mvsa_edge_agent::run(config, async move {
            let _ = stopped.wait_for(|&s| s).await;
        })));
    }
    let done = within(
        Duration::from_secs(25),
        "the recorder stopping at the limit",
        tokio::task::spawn_blocking(move || recorder.wait_with_output()),
    )
    .await???;
    stop.send(true)?;
    for agent in agents {
        agent.await??;
    }
    let stderr = String::from_utf8_lossy(&done.stderr);
    assert!(!done.status.success(), "it ran on past the limit: {stderr}");
    assert!(stderr.contains("os error 27"), "{stderr}");
    let kept: u64 = stderr
        .split("recording stopped after ")
        .nth(1)
        .and_then(|rest| rest.split(' ').next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no step count in: {stderr}"));
    assert!(kept >= 5, "{stderr}");

    let labels = out.join("episodes/ep000000/labels.jsonl");
    assert!(std::fs::metadata(&labels)?.len() <= 8192);
    let dataset = Dataset::open(&out)?;
    assert_eq!(dataset.n_steps() as u64, kept);
    let mut frames = 0;
    for (n, step) in dataset.steps(0).enumerate() {
        let step = step?;
        assert_eq!(step.record.step, n as u64);
        frames += step.frames.iter().flatten().count();
    }
    assert!(frames as u64 >= kept * 2, "{frames} frames in {kept} steps");
    router.close().await
}
