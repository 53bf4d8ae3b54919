//! What the fusion server does with bad input: corrupt frames, unknown cameras, size changes,
//! clock skew, malformed queries, model directories that do not match. Each is refused with a
//! clear error and counted; the server keeps running and loses no accepted step.

// Outside #[test] functions too, a test should stop loudly at the first surprise.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod support;

use std::time::Duration;

use mvsa_fusion_server::Server;
use mvsa_proto::{CameraId, Step, TrajectoryPage, encode_frame};
use mvsa_tests::{
    TestRouter, close_session, eventually_async, init_tracing, serve_clock, stored_step,
};
use support::*;

fn frame(camera: &str, w: u32, h: u32, capture_ns: u64) -> Vec<u8> {
    mvsa_tests::uniform_frame(camera, w, h, capture_ns, 0, 100).unwrap()
}

fn counter(metrics: &str, cause: &str) -> u64 {
    counter_of(metrics, "mvsa_frames_rejected_total", cause)
}

fn counter_of(metrics: &str, name: &str, cause: &str) -> u64 {
    metrics
        .lines()
        .filter(|l| l.starts_with(name) && l.contains(&format!("cause=\"{cause}\"")))
        .filter_map(|l| l.rsplit(' ').next()?.parse::<u64>().ok())
        .sum()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn bad_frames_and_queries_are_refused_counted_and_harmless() -> anyhow::Result<()> {
    init_tracing();
    let router = TestRouter::start().await?;
    let data = tempfile::tempdir()?;
    let server = start_server(&router, data.path()).await?;
    let client = router.client().await?;
    let agents = agents(&router, &["front", "side", "top"])?;
    let status = || async { get_json(&client, "mvsa/status").await.ok() };
    eventually_async(Duration::from_secs(30), "steps flowing", || async {
        (status().await?["steps"]["stored"].as_u64()? >= 10).then_some(())
    })
    .await?;

    let now = || {
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .unwrap()
            .as_nanos() as u64
    };
    let put = |key: &'static str, bytes: Vec<u8>| {
        let client = client.clone();
        async move {
            client
                .put(key, bytes)
                .await
                .map_err(|e| anyhow::anyhow!("{e}"))
        }
    };
    // The intake keeps the freshest frames of each camera: on a loaded machine a bad frame can
    // be dropped (counted as an intake drop) before it is validated, so the batch is sent again
    // until every cause has been counted.
    let send_bad = || async {
        put("cams/front/rgbd", b"not a frame".to_vec()).await?;
        put(
            "cams/front/rgbd",
            frame("front", 160, 96, now())[..40].to_vec(),
        )
        .await?;
        put("cams/ghost/rgbd", frame("ghost", 160, 96, now())).await?;
        put("cams/side/rgbd", frame("front", 160, 96, now())).await?;
        put("cams/top/rgbd", frame("top", 320, 192, now())).await?;
        put(
            "cams/front/rgbd",
            frame("front", 160, 96, now() - 3_600_000_000_000),
        )
        .await
    };

    let metrics = || async {
        match get(&client, "mvsa/metrics").await.ok()? {
            Ok((body, encoding)) => {
                assert!(encoding.starts_with("text/plain"), "{encoding}");
                String::from_utf8(body).ok()
            }
            Err(_) => None,
        }
    };
    let text = eventually_async(Duration::from_secs(30), "every cause counted", || async {
        send_bad().await.ok()?;
        tokio::time::sleep(Duration::from_millis(200)).await;
        let text = metrics().await?;
        [
            "malformed",
            "unknown_camera",
            "camera_mismatch",
            "resolution",
            "clock_skew",
        ]
        .iter()
        .all(|c| counter(&text, c) >= 1)
        .then_some(text)
    })
    .await?;
    assert!(counter(&text, "malformed") >= 2, "{text}");

    // Still serving: new steps after all of it, and nothing lost.
    let before = status().await.unwrap()["steps"]["stored"].as_u64().unwrap();
    eventually_async(Duration::from_secs(10), "steps still flowing", || async {
        (status().await?["steps"]["stored"].as_u64()? >= before + 10).then_some(())
    })
    .await?;
    let steps = all_steps(&client).await?;
    assert!(steps.windows(2).all(|w| w[1].seq == w[0].seq + 1));
    assert_eq!(steps.first().unwrap().seq, 0);

    // Malformed queries: an error reply naming the valid parameters; counted.
    for selector in [
        "mvsa/trajectory?sinse=0",
        "mvsa/trajectory?limit=0",
        "mvsa/trajectory?format=xml",
        "mvsa/trajectory?since=yesterday",
    ] {
        let err = get(&client, selector).await?.unwrap_err();
        let body: serde_json::Value = serde_json::from_str(&err)?;
        assert!(body["error"].is_string(), "{selector}: {err}");
        for p in ["since", "until", "limit", "format"] {
            assert!(body["valid_parameters"][p].is_string(), "{selector}: {err}");
        }
    }
    let text = metrics().await.unwrap();
    assert!(text.contains("result=\"unknown_parameter\"} 1"), "{text}");

    // The formats agree with each other.
    let (json, enc) = get(&client, "mvsa/trajectory/sorter?limit=5")
        .await?
        .unwrap();
    assert_eq!(enc, "application/json");
    let page: TrajectoryPage = serde_json::from_slice(&json)?;
    assert_eq!(page.steps.len(), 5);
    assert!(page.truncated);
    let (bin, enc) = get(&client, "mvsa/trajectory/sorter?limit=5;format=bincode")
        .await?
        .unwrap();
    assert_eq!(enc, "application/octet-stream;mvsa.trajectory_page.v1");
    let (from_bin, _): (TrajectoryPage, usize) =
        bincode::serde::decode_from_slice(&bin, bincode::config::standard())?;
    assert_eq!(from_bin, page);
    let mdp = get_json(&client, "mvsa/trajectory?limit=5;format=mdp").await?;
    let spec = spec();
    for (row, step) in mdp["rows"].as_array().unwrap().iter().zip(&page.steps) {
        let classes: Vec<usize> = step
            .states
            .iter()
            .map(|p| p.index.unwrap() as usize)
            .collect();
        assert_eq!(row[0].as_u64(), Some(step.seq));
        assert_eq!(row[3].as_u64(), Some(spec.state_id(&classes)? as u64));
    }
    let t0 = page.steps[1].time_ns;
    let t1 = page.steps[3].time_ns;
    let ranged: TrajectoryPage = serde_json::from_slice(
        &get(&client, &format!("mvsa/trajectory?since={t0};until={t1}"))
            .await?
            .unwrap()
            .0,
    )?;
    assert_eq!(ranged.steps, page.steps[1..=3].to_vec());
    // Paging by seq: from the third step of the page on, two at a time.
    let from = page.steps[2].seq;
    let by_seq: TrajectoryPage = serde_json::from_slice(
        &get(&client, &format!("mvsa/trajectory?from_seq={from};limit=2"))
            .await?
            .unwrap()
            .0,
    )?;
    assert_eq!(by_seq.steps, page.steps[2..4].to_vec());
    assert!(by_seq.truncated);

    for a in agents {
        a.stop().await?;
    }
    let summary = server.stop().await?;
    assert!(summary.rejected.get("unknown_camera").copied().unwrap_or(0) >= 1);
    close_session(client).await?;
    router.close().await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn model_directories_that_do_not_match_are_refused_by_name() -> anyhow::Result<()> {
    init_tracing();
    let router = TestRouter::start().await?;
    let data = tempfile::tempdir()?;
    let copy = |edit: &dyn Fn(&std::path::Path)| -> anyhow::Result<tempfile::TempDir> {
        let dir = tempfile::tempdir()?;
        for entry in std::fs::read_dir(models())? {
            let entry = entry?;
            std::fs::copy(entry.path(), dir.path().join(entry.file_name()))?;
        }
        edit(dir.path());
        Ok(dir)
    };
    let start_with = |models: std::path::PathBuf, spec: mvsa_domain::DomainSpec| {
        let mut config = server_config(&router, data.path()).unwrap();
        config.models = models;
        config.spec = spec;
        async move {
            Server::start(config)
                .await
                .map(|_| ())
                .unwrap_err()
                .to_string()
        }
    };
    let chain = |e: anyhow::Error| format!("{e:#}");

    // A spec with another class list: the digest and the differing field are named.
    let mut other = spec();
    other.state[0].classes.push("on_the_floor".into());
    let mut config = server_config(&router, data.path())?;
    config.spec = other;
    let err = chain(Server::start(config).await.unwrap_err());
    assert!(err.contains("onion_loc"), "{err}");

    // A graph file that is not the one the manifest describes.
    let tampered = copy(&|d| std::fs::write(d.join("state.onnx"), b"not onnx").unwrap())?;
    let mut config = server_config(&router, data.path())?;
    config.models = tampered.path().to_owned();
    let err = chain(Server::start(config).await.unwrap_err());
    assert!(
        err.contains("state.onnx") && err.contains("sha256"),
        "{err}"
    );

    // A manifest edited by hand is refused (its id no longer matches its content) ...
    let edit_shape = |d: &std::path::Path| -> mvsa_model::manifest::Manifest {
        let path = d.join("manifest.json");
        let mut m: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        let graphs = m["graphs"].as_array_mut().unwrap();
        let state = graphs.iter_mut().find(|g| g["role"] == "state").unwrap();
        state["inputs"][0]["shape"][2] = serde_json::json!(61);
        std::fs::write(&path, serde_json::to_string_pretty(&m).unwrap()).unwrap();
        serde_json::from_value(m).unwrap()
    };
    let edited = copy(&|d| {
        edit_shape(d);
    })?;
    let mut config = server_config(&router, data.path())?;
    config.models = edited.path().to_owned();
    let err = chain(Server::start(config).await.unwrap_err());
    assert!(err.contains("edited after export"), "{err}");
    // ... and one re-issued with a shape the graph does not have is refused by the session check.
    let reshaped = copy(&|d| {
        edit_shape(d).write(d).unwrap();
    })?;
    let mut config = server_config(&router, data.path())?;
    config.models = reshaped.path().to_owned();
    let err = chain(Server::start(config).await.unwrap_err());
    assert!(err.contains("rgbd_front") && err.contains("61"), "{err}");

    // One camera for two views: `--camera front=side` leaves side's own camera to it as well.
    let mut config = server_config(&router, data.path())?;
    config.camera_overrides = vec![Some(mvsa_proto::CameraId::new("side")?), None, None];
    let err = chain(Server::start(config).await.unwrap_err());
    assert!(
        err.contains("camera side feeds both view front and view side"),
        "{err}"
    );

    // No model directory at all.
    let missing = start_with(data.path().join("nowhere"), spec()).await;
    assert!(
        missing.contains("nowhere") || missing.contains("manifest"),
        "{missing}"
    );
    router.close().await
}

/// A camera that delivers intact frames showing nothing (blown out, or one flat grey) is not
/// refused: its frames are accepted, judged unfit by the view-health check, counted per camera
/// and cause, and the steps go on from the other views with that view absent.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn frames_that_show_nothing_are_absent_views_counted_per_camera() -> anyhow::Result<()> {
    init_tracing();
    let router = TestRouter::start().await?;
    let data = tempfile::tempdir()?;
    let server = start_server(&router, data.path()).await?;
    let client = router.client().await?;
    let agents = agents(&router, &["side", "top"])?;
    // The front camera is this test: alternately blown out and flat, at the agents' 10 Hz.
    let front = {
        let client = client.clone();
        tokio::spawn(async move {
            for seq in 0u64.. {
                let now = mvsa_fusion_server::server::unix_now_ns();
                let level = if seq % 2 == 0 { 255 } else { 100 };
                let bytes = mvsa_tests::uniform_frame("front", 160, 96, now, seq, level).unwrap();
                if client.put("cams/front/rgbd", bytes).await.is_err() {
                    return;
                }
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
        })
    };
    let metrics = || async {
        let (body, _) = get(&client, "mvsa/metrics").await.ok()?.ok()?;
        String::from_utf8(body).ok()
    };
    let status = || async { get_json(&client, "mvsa/status").await.ok() };
    let name = "mvsa_frames_unfit_total{camera=\"front\"";
    let text = eventually_async(Duration::from_secs(30), "both causes counted", || async {
        let text = metrics().await?;
        let stored = status().await?["steps"]["stored"].as_u64()?;
        (counter_of(&text, name, "saturated") >= 3
            && counter_of(&text, name, "flat") >= 3
            && stored >= 10)
            .then_some(text)
    })
    .await?;
    front.abort();
    // Accepted, not refused.
    let refused: u64 = text
        .lines()
        .filter(|l| l.starts_with("mvsa_frames_rejected_total{camera=\"front\""))
        .filter_map(|l| l.rsplit(' ').next()?.parse::<u64>().ok())
        .sum();
    assert_eq!(refused, 0, "{text}");
    // The agents' paced 10 Hz, measured from their stamps, is a gauge per camera.
    for camera in ["side", "top"] {
        let gauge = format!("mvsa_camera_frame_rate_hz{{camera=\"{camera}\"}} ");
        let hz: f64 = text
            .lines()
            .find_map(|l| l.strip_prefix(gauge.as_str())?.parse().ok())
            .unwrap_or_else(|| panic!("no {gauge}in {text}"));
        assert!((9.5..10.5).contains(&hz), "{camera}: {hz}");
    }
    let st = status().await.unwrap();
    let cam = camera_status(&st, "front").unwrap();
    let unfit = cam["frames_unfit"]["saturated"].as_u64().unwrap()
        + cam["frames_unfit"]["flat"].as_u64().unwrap();
    assert!(unfit >= 6, "{cam}");
    assert!(cam["frames_accepted"].as_u64().unwrap() >= unfit, "{cam}");
    for side in ["side", "top"] {
        let c = camera_status(&st, side).unwrap();
        assert!(c["frames_unfit"].as_object().unwrap().is_empty(), "{c}");
    }
    // Every step has a decision from the other views and front absent, with no weight.
    let steps = all_steps(&client).await?;
    assert!(steps.len() >= 10);
    for step in &steps {
        let view = |name: &str| step.views.iter().find(|v| v.view == name).unwrap();
        assert!(
            !view("front").present && view("front").state_weight == 0.0,
            "{step:?}"
        );
        assert!(view("side").present || view("top").present, "{step:?}");
        assert!(step.states.iter().all(|p| p.index.is_some()), "{step:?}");
    }

    for a in agents {
        a.stop().await?;
    }
    server.stop().await?;
    close_session(client).await?;
    router.close().await
}

/// A camera whose stream freezes (its driver hands out the last picture again, newly stamped)
/// sends valid frames that show one instant: the views would go on classifying a scene that
/// is gone, and the action branch sees nothing move. After a second of pictures identical bit
/// for bit they are absent views (counted unfit `frozen`), and the steps go on from the other
/// two; frames of the still-live cameras, which carry sensor noise, never are.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_camera_whose_picture_freezes_is_an_absent_view_after_a_second() -> anyhow::Result<()> {
    init_tracing();
    let router = TestRouter::start().await?;
    let data = tempfile::tempdir()?;
    let server = start_server(&router, data.path()).await?;
    let client = router.client().await?;
    let mut agents = agents(&router, &["front", "side"])?;
    // Frozen from world time 0 (this test's start) on, whenever it starts.
    agents.push(Agent::start_degraded(&router, "top", "freeze@0s")?);
    let (status, top) = eventually_async(Duration::from_secs(30), "top frozen", || async {
        let status = get_json(&client, "mvsa/status").await.ok()?;
        let top = camera_status(&status, "top")?;
        (top["frames_unfit"]["frozen"].as_u64()? >= 20).then_some((status, top))
    })
    .await?;
    let frozen = top["frames_unfit"]["frozen"].as_u64().unwrap();
    // Accepted, every one of them: a second's worth (10 at 10 Hz) was used, the rest absent.
    let accepted = top["frames_accepted"].as_u64().unwrap();
    assert!(accepted >= frozen + 10, "{top}");
    // None refused (a frame late for its set under load is the one refusal that can happen
    // to any camera).
    assert!(
        status["rejected"]
            .as_object()
            .unwrap()
            .keys()
            .all(|cause| cause == "late"),
        "{}",
        status["rejected"]
    );
    for name in ["front", "side"] {
        let cam = camera_status(&status, name).unwrap();
        assert!(cam["frames_unfit"].as_object().unwrap().is_empty(), "{cam}");
    }
    let steps = all_steps(&client).await?;
    let view =
        |step: &Step, name: &str| step.views.iter().find(|v| v.view == name).unwrap().clone();
    let without_top: Vec<&Step> = steps.iter().filter(|s| !view(s, "top").present).collect();
    assert!(
        without_top.len() as u64 + 5 >= frozen,
        "{} of {frozen}",
        without_top.len()
    );
    for step in &without_top {
        assert_eq!(view(step, "top").state_weight, 0.0, "{step:?}");
        assert!(
            view(step, "front").present && view(step, "side").present,
            "{step:?}"
        );
        assert!(step.states.iter().all(|p| p.index.is_some()), "{step:?}");
    }
    // Once frozen, top stays absent: the newest 10 steps all go without it.
    assert!(
        steps.iter().rev().take(10).all(|s| !view(s, "top").present),
        "{:?}",
        steps
            .iter()
            .rev()
            .take(10)
            .map(|s| view(s, "top").present)
            .collect::<Vec<_>>()
    );
    let metrics = get_metrics(&client).await?;
    assert!(
        counter_of(&metrics, "mvsa_frames_unfit_total{camera=\"top\"", "frozen") >= frozen,
        "{metrics}"
    );

    for a in agents {
        a.stop().await?;
    }
    server.stop().await?;
    close_session(client).await?;
    router.close().await
}

/// The binary refuses a data directory or domain spec it cannot use with one line naming each
/// cause once: anyhow's chain printed the OS error and the TOML error of a message that embeds
/// its source twice (`mvsa_domain::error_chain` prints for every MVSA binary). A data
/// directory whose steps are stored in a format this build does not read is one of them.
#[test]
fn a_refused_start_names_each_cause_once() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("not-a-dir");
    std::fs::write(&file, "root:x:0:0\n").unwrap();
    let newer = dir.path().join("newer");
    std::fs::create_dir_all(newer.join("steps/sorter")).unwrap();
    let segment = newer.join("steps/sorter/seg-00000000000000000000.log");
    std::fs::write(&segment, b"a newer build's records").unwrap();
    std::fs::write(
        newer.join("store.json"),
        r#"{"layout": 1, "step_record": 2, "written_by": "mvsa-fusion-server 9.1.0"}"#,
    )
    .unwrap();
    for (flags, cause) in [
        (
            ["--data-dir", file.to_str().unwrap()],
            "Not a directory (os error 20)",
        ),
        (["--domain", file.to_str().unwrap()], "key with no value"),
        (
            ["--data-dir", newer.to_str().unwrap()],
            "its steps are stored in layout 1, step record 2",
        ),
    ] {
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_fusion-server"))
            .args(flags)
            .arg("--models")
            .arg(models())
            .args(["-m", "peer", "--no-multicast-scouting"])
            .env("RUST_LOG", "error")
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(1), "{flags:?}: {stderr}");
        assert!(stderr.starts_with("error: "), "{flags:?}: {stderr}");
        assert_eq!(stderr.matches(cause).count(), 1, "{flags:?}: {stderr}");
    }
    // Left as it was: not read as damaged records and cut.
    assert_eq!(std::fs::read(&segment).unwrap(), b"a newer build's records");
}

/// A camera whose host clock is 300 ms behind the others': every frame arrives, but its stamps
/// put it outside the sync tolerance, so its view is absent from the steps. The server says why
/// (`clock_suspect`, its capture delay against the others', a gauge, and its host clock as
/// queried), not only that sets are partial.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_camera_whose_clock_is_off_is_named() -> anyhow::Result<()> {
    let top = top_beside(&["front", "side"], Top::ClockBehind).await?;
    let offset = top["clock_offset_ms"].as_f64().unwrap();
    assert!((-320.0..-280.0).contains(&offset), "{top}");
    Ok(())
}

/// The same with the side camera dead: of the two cameras left, no majority says which clock is
/// off, and the server's own clock decides (front's frames arrive a normal time after their
/// stamps, top's 300 ms): top is named, front is not. The dead side host still answers the
/// clock query, with no reading: counted.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_camera_whose_clock_is_off_is_named_beside_one_other() -> anyhow::Result<()> {
    top_beside(&["front"], Top::ClockBehind).await?;
    Ok(())
}

/// A camera whose clock is right but whose frames arrive 300 ms after capture (a slow link):
/// flagged the same way (its view is absent just the same), and the clock query tells the two
/// apart: its host clock is within a few ms of the server's.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_camera_whose_frames_are_slow_to_arrive_is_told_from_one_whose_clock_is_off()
-> anyhow::Result<()> {
    let top = top_beside(&["front", "side"], Top::SlowLink).await?;
    let offset = top["clock_offset_ms"].as_f64().unwrap();
    assert!(offset.abs() < 20.0, "{top}");
    Ok(())
}

/// One camera of the test world, rendered and encoded as an edge agent does (the sim's
/// pictures, JPEG and PNG16), for tests that publish a camera's frames themselves.
struct SimCamera {
    camera: CameraId,
    world: mvsa_sim::World,
    index: usize,
    rendered: mvsa_sim::RgbdFrame,
    encoder: mvsa_edge_agent::encode::Encoder,
}

impl SimCamera {
    fn new(camera: &str) -> Self {
        let world = world();
        let index = world.camera_index(camera).unwrap();
        Self {
            camera: CameraId::new(camera).unwrap(),
            rendered: world.new_frame(),
            world,
            index,
            encoder: mvsa_edge_agent::encode::Encoder::default(),
        }
    }

    /// The wire bytes of frame `seq`, showing the world at `stamp` (host clock).
    fn frame(&mut self, seq: u64, stamp: u64) -> Vec<u8> {
        let world_ns = stamp.saturating_sub(epoch_ns()) as i64;
        self.world
            .render(self.index, world_ns, &mut self.rendered)
            .unwrap();
        let meta = mvsa_edge_agent::encode::FrameMeta {
            camera: self.camera.clone(),
            seq,
            capture_ns: stamp,
            depth_units_per_m: 1000.0,
            intrinsics: None,
        };
        encode_frame(&self.encoder.encode(&self.rendered, meta).unwrap()).unwrap()
    }
}

const CAMERAS: [&str; 3] = ["front", "side", "top"];

/// Publishes every camera of the test world from the test itself at 10 Hz, each frame stamped
/// with this host's clock plus `ahead(camera)` ns (a camera host whose clock is ahead, or
/// behind where negative) and sent `late(camera)` after its stamp (a slower link).
fn publish_cameras(
    client: &zenoh::Session,
    ahead: impl Fn(&str) -> i64 + Send + 'static,
    late: impl Fn(&str) -> Duration + Send + 'static,
) -> tokio::task::JoinHandle<()> {
    let client = client.clone();
    tokio::spawn(async move {
        let mut cameras: Vec<SimCamera> = CAMERAS.into_iter().map(SimCamera::new).collect();
        for seq in 0u64.. {
            let now = mvsa_fusion_server::server::unix_now_ns();
            for camera in &mut cameras {
                let name = camera.camera.as_str().to_owned();
                let bytes = camera.frame(seq, now.saturating_add_signed(ahead(&name)));
                let (client, late) = (client.clone(), late(&name));
                let send = async move { client.put(format!("cams/{name}/rgbd"), bytes).await };
                if late.is_zero() {
                    if send.await.is_err() {
                        return;
                    }
                } else {
                    tokio::spawn(async move {
                        tokio::time::sleep(late).await;
                        send.await
                    });
                }
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    })
}

/// Withdraws the test's cameras (`publisher`) and clock queryables, then stops the server,
/// the client's session and the router.
async fn stop_all(
    router: TestRouter,
    server: Server,
    client: zenoh::Session,
    publisher: tokio::task::JoinHandle<()>,
    clocks: Vec<tokio::task::JoinHandle<()>>,
) -> anyhow::Result<()> {
    publisher.abort();
    for c in clocks {
        c.abort();
    }
    server.stop().await?;
    close_session(client).await?;
    router.close().await
}

/// Whether `mvsa/status` shows a reading of each of `cameras`' host clocks.
fn clocks_read(status: &serde_json::Value, cameras: &[&str]) -> bool {
    cameras
        .iter()
        .all(|&c| camera_status(status, c).is_some_and(|c| c["clock_offset_ms"].is_f64()))
}

/// Every camera's host clock queryable, in `CAMERAS` order, each reading `ahead(camera)` ns
/// off this host's clock, answering at once.
async fn serve_clocks(
    client: &zenoh::Session,
    ahead: impl Fn(&str) -> i64 + Clone + Send + 'static,
) -> anyhow::Result<Vec<tokio::task::JoinHandle<()>>> {
    let mut clocks = Vec::new();
    for camera in CAMERAS {
        let ahead = ahead.clone();
        let answer = move |now: u64| now.saturating_add_signed(ahead(camera)).to_string();
        clocks.push(serve_clock(client, camera, Duration::ZERO, answer).await?);
    }
    Ok(clocks)
}

/// Which views are present (front, side, top) in the steps once top, stamping `top_ahead_ns`
/// off this host's clock (its clock queryable reading as far off), is judged off by the clock
/// watch and every camera's host clock is read; front's and side's frames are sent
/// `others_late` after their stamps. Also top's status and the metrics then.
async fn views_once_top_is_judged_off(
    top_ahead_ns: i64,
    others_late: Duration,
) -> anyhow::Result<(Vec<Vec<bool>>, serde_json::Value, String)> {
    init_tracing();
    let router = TestRouter::start().await?;
    let data = tempfile::tempdir()?;
    let server = start_server(&router, data.path()).await?;
    let client = router.client().await?;
    let ahead = move |camera: &str| if camera == "top" { top_ahead_ns } else { 0 };
    let clocks = serve_clocks(&client, ahead).await?;
    let late = move |camera: &str| {
        if camera == "top" {
            Duration::ZERO
        } else {
            others_late
        }
    };
    let publisher = publish_cameras(&client, ahead, late);
    let top = eventually_async(
        Duration::from_secs(30),
        "top judged off and every clock read",
        || async {
            let status = get_json(&client, "mvsa/status").await.ok()?;
            let read = clocks_read(&status, &CAMERAS);
            let top = camera_status(&status, "top")?;
            (top["clock_suspect"] == true && read).then(|| top.clone())
        },
    )
    .await?;
    let metrics = get_metrics(&client).await?;
    let judged = all_steps(&client).await?.len();
    let steps = eventually_async(Duration::from_secs(20), "10 steps after", || async {
        let steps = all_steps(&client).await.ok()?;
        (steps.len() >= judged + 10).then_some(steps)
    })
    .await?;
    stop_all(router, server, client, publisher, clocks).await?;
    let present = |s: &Step| -> Vec<bool> { s.views.iter().map(|v| v.present).collect() };
    Ok((
        steps[judged + 1..].iter().map(present).collect(),
        top,
        metrics,
    ))
}

/// One camera stamping 300 ms ahead of the other two: it used to set every set's time, and the
/// other two cameras' frames were all passed over, so every step held that camera alone. Once
/// the clock watch judges it off, the steps hold the other two and leave it out.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_camera_whose_clock_is_ahead_does_not_take_the_others_out_of_the_steps()
-> anyhow::Result<()> {
    let (after, top, metrics) = views_once_top_is_judged_off(300_000_000, Duration::ZERO).await?;
    assert!(
        after.iter().all(|p| p == &[true, true, false]),
        "front, side, top: {after:?}"
    );
    assert_eq!(top["clock_left_out"], true, "{top}");
    assert!(
        metrics.contains("mvsa_camera_clock_left_out{camera=\"top\"} 1\n")
            && metrics.contains("mvsa_camera_clock_left_out{camera=\"front\"} 0\n"),
        "{metrics}"
    );
    Ok(())
}

/// A camera 100 ms behind is judged off too, but is not left out: a camera behind (or whose
/// frames are slow to arrive) misses only the sets its frames are too late for, and its
/// frames still make the others'.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_camera_whose_clock_is_behind_is_judged_off_but_not_left_out() -> anyhow::Result<()> {
    let (after, top, _) = views_once_top_is_judged_off(-100_000_000, Duration::ZERO).await?;
    assert!(
        after.iter().all(|p| p == &[true, true, true]),
        "front, side, top: {after:?}"
    );
    assert_eq!(top["clock_left_out"], false, "{top}");
    Ok(())
}

/// Every clock right, but front's and side's frames sent 120 ms after capture (slower links
/// than top's): top's frames reach the server sooner after their stamps than the others' by
/// more than the tolerance, so it is judged ahead. Its host clock, queried, agrees with
/// theirs, so it is not left out: its stamps are as true as theirs, and the sets, waiting for
/// the late frames (within the max wait), hold all three views. It used to be left out, a good
/// view lost.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_camera_on_a_faster_link_than_the_others_is_judged_ahead_but_not_left_out()
-> anyhow::Result<()> {
    let (after, top, metrics) = views_once_top_is_judged_off(0, Duration::from_millis(120)).await?;
    assert!(
        top["capture_delay_ms"].as_f64().is_some_and(|d| d < 50.0),
        "{top}"
    );
    assert_eq!(top["clock_left_out"], false, "{top}");
    assert!(
        metrics.contains("mvsa_camera_clock_left_out{camera=\"top\"} 0\n"),
        "{metrics}"
    );
    assert!(
        after.iter().all(|p| p == &[true, true, true]),
        "front, side, top: {after:?}"
    );
    Ok(())
}

/// Top's host clock 300 ms ahead of the others', then stepped right by 300 ms (less than a
/// second: not a clock set back; ntpd steps any offset over 128 ms): left out while ahead, it
/// is back in the steps within seconds. Its clock readings of 300 ms ahead are forgotten as its
/// capture delay moves; kept, they held it out for as long as they were kept (8 queries, 40 s)
/// where no reading of the new clock came over a shorter round trip.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_camera_stepped_right_after_running_ahead_is_back_in_the_steps_within_seconds()
-> anyhow::Result<()> {
    use std::sync::Arc;
    use std::sync::atomic::{AtomicI64, Ordering};
    init_tracing();
    let router = TestRouter::start().await?;
    let data = tempfile::tempdir()?;
    let server = start_server(&router, data.path()).await?;
    let client = router.client().await?;
    let top_ahead = Arc::new(AtomicI64::new(300_000_000));
    let ahead = {
        let top_ahead = top_ahead.clone();
        move |camera: &str| {
            if camera == "top" {
                top_ahead.load(Ordering::SeqCst)
            } else {
                0
            }
        }
    };
    let mut clocks = serve_clocks(&client, ahead.clone()).await?;
    let publisher = publish_cameras(&client, ahead, |_| Duration::ZERO);
    eventually_async(Duration::from_secs(30), "top left out", || async {
        let status = get_json(&client, "mvsa/status").await.ok()?;
        (camera_status(&status, "top")?["clock_left_out"] == true).then_some(())
    })
    .await?;
    // Stay left out over a clock query or two (one every 5 s, the first a second in).
    tokio::time::sleep(Duration::from_secs(6)).await;
    top_ahead.store(0, Ordering::SeqCst);
    let stepped = std::time::Instant::now();
    // Its host now answers 20 ms late: its new readings, of a longer round trip than the old
    // ones' 2 ms, never take their place as the best (the old ones must be forgotten).
    clocks.pop().expect("top's clock").abort();
    let answer = |now: u64| now.to_string();
    clocks.push(serve_clock(&client, "top", Duration::from_millis(20), answer).await?);
    let last_before = all_steps(&client).await?.last().map_or(0, |s| s.seq);
    // Its delay is judged back with the others' in about 4 s.
    let back = eventually_async(Duration::from_secs(10), "top back in the steps", || async {
        let status = get_json(&client, "mvsa/status").await.ok()?;
        let top = camera_status(&status, "top")?;
        (top["clock_left_out"] == false && top["clock_suspect"] == false).then(|| top.clone())
    })
    .await?;
    let back_after = stepped.elapsed();
    let after = eventually_async(Duration::from_secs(10), "5 steps after", || async {
        let steps = all_steps(&client).await.ok()?;
        let new: Vec<Step> = steps.into_iter().filter(|s| s.seq > last_before).collect();
        let with_top = new
            .iter()
            .rev()
            .take_while(|s| s.views.iter().all(|v| v.present));
        (with_top.count() >= 5).then_some(())
    })
    .await;
    stop_all(router, server, client, publisher, clocks).await?;
    after?;
    println!("top back after {back_after:?}: {back}");
    Ok(())
}

/// Every camera host's clock set back together (3 s ahead, then corrected, as a correction of
/// their one time source does): the steps go on from the new timeline at once, where every
/// frame used to be refused as out of order until the new stamps passed the old ones (3 s of no
/// step at all). The steps after it are earlier than those before, and paging by seq gets
/// every one of them.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn cameras_whose_clocks_are_set_back_together_go_on_making_steps() -> anyhow::Result<()> {
    use std::sync::Arc;
    use std::sync::atomic::{AtomicU64, Ordering};
    init_tracing();
    let router = TestRouter::start().await?;
    let data = tempfile::tempdir()?;
    let server = start_server(&router, data.path()).await?;
    let client = router.client().await?;
    let now = mvsa_fusion_server::server::unix_now_ns;
    let ahead = Arc::new(AtomicU64::new(3_000_000_000));
    let publisher = {
        let ahead = ahead.clone();
        let ahead = move |_: &str| ahead.load(Ordering::SeqCst) as i64;
        publish_cameras(&client, ahead, |_| Duration::ZERO)
    };
    let before = eventually_async(Duration::from_secs(20), "20 steps, 3 s ahead", || async {
        let steps = all_steps(&client).await.ok()?;
        (steps.len() >= 20).then_some(steps)
    })
    .await?;
    let last_before = before.last().unwrap().seq;
    ahead.store(0, Ordering::SeqCst);
    let set_back_ns = now();
    // Steps of the new timeline: stamped within 2 s of the set back, which frames refused
    // until the new stamps passed the old ones (3 s on) could never make.
    let after = eventually_async(
        Duration::from_secs(10),
        "a step after the set back",
        || async {
            let steps = all_steps(&client).await.ok()?;
            let new: Vec<Step> = steps
                .into_iter()
                .filter(|s| s.seq > last_before && s.time_ns < set_back_ns + 2_000_000_000)
                .collect();
            (new.len() >= 5).then_some(new)
        },
    )
    .await?;
    // The first holds only the last camera to step back (the others' frames of that instant
    // were late, the sets not yet started over); the rest hold every view.
    let status = get_json(&client, "mvsa/status").await?;
    assert!(
        after[1..].iter().all(|s| s.views.iter().all(|v| v.present)),
        "{status}"
    );
    assert_eq!(status["sync"]["clock_steps"], 3, "{status}");
    assert_eq!(status["sync"]["out_of_order"], 0, "{status}");
    let metrics = get_metrics(&client).await?;
    assert!(
        metrics.contains("\nmvsa_sync_clock_steps_total 3\n"),
        "{metrics}"
    );
    assert!(
        metrics.contains("\nmvsa_store_time_regressions_total 1\n"),
        "{metrics}"
    );
    // Paged by seq, every step once, in seq order.
    let all = mvsa_fusion_server::client::fetch_trajectory(&client, "mvsa/trajectory").await?;
    let seqs: Vec<u64> = all.iter().map(|s| s.seq).collect();
    assert_eq!(seqs, (0..seqs.len() as u64).collect::<Vec<_>>());
    assert!(all.windows(2).any(|w| w[1].time_ns < w[0].time_ns));
    publisher.abort();
    server.stop().await?;
    close_session(client).await?;
    router.close().await
}

/// A camera whose liveliness token stays up while it sends nothing (unplugged, its source
/// stalled, or every frame refused before the synchronizer): the steps used to wait out the
/// max wait (200 ms at 10 Hz) for it, every one of them, for as long as it stayed so. Once it
/// has been silent for `silent_after` (500 ms) the steps go out as soon as the other views'
/// frames are in, status and metrics say it is silent, and when it sends again it is waited
/// for and present again.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_camera_that_sends_nothing_while_its_token_stays_is_not_waited_for() -> anyhow::Result<()>
{
    init_tracing();
    let router = TestRouter::start().await?;
    let data = tempfile::tempdir()?;
    let server = start_server(&router, data.path()).await?;
    let client = router.client().await?;
    let agents = agents(&router, &["front", "side"])?;
    let token = client
        .liveliness()
        .declare_token("cams/top/alive")
        .await
        .map_err(anyhow::Error::msg)?;
    // Every live step, with the time it was received.
    let received = std::sync::Arc::new(std::sync::Mutex::new(Vec::<(u64, Step)>::new()));
    let sink = received.clone();
    let live = client
        .declare_subscriber("mvsa/state_action/sorter")
        .callback(move |sample| {
            let now = mvsa_fusion_server::server::unix_now_ns();
            if let Ok(step) = serde_json::from_slice::<Step>(&sample.payload().to_bytes()) {
                sink.lock().unwrap().push((now, step));
            }
        })
        .await
        .map_err(anyhow::Error::msg)?;
    // The top camera is this test: 10 Hz while `sending`.
    let sending = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(true));
    let top = {
        let (client, sending) = (client.clone(), sending.clone());
        tokio::spawn(async move {
            let mut camera = SimCamera::new("top");
            for seq in 0u64.. {
                if sending.load(std::sync::atomic::Ordering::SeqCst) {
                    let bytes = camera.frame(seq, mvsa_fusion_server::server::unix_now_ns());
                    if client.put("cams/top/rgbd", bytes).await.is_err() {
                        return;
                    }
                }
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
        })
    };
    let top_present = |step: &Step| step.views.iter().any(|v| v.view == "top" && v.present);
    let status_of_top = || async {
        let status = get_json(&client, "mvsa/status").await.ok()?;
        let top = camera_status(&status, "top")?;
        Some((status, top))
    };
    let steps_with_top_since = |since: u64| {
        received
            .lock()
            .unwrap()
            .iter()
            .filter(|(at, step)| *at >= since && top_present(step))
            .count()
    };
    eventually_async(Duration::from_secs(30), "steps with top", || async {
        (steps_with_top_since(0) >= 5).then_some(())
    })
    .await?;
    // Top stops sending; its token stays.
    sending.store(false, std::sync::atomic::Ordering::SeqCst);
    let stopped = mvsa_fusion_server::server::unix_now_ns();
    let (status, silent) = eventually_async(Duration::from_secs(10), "top silent", || async {
        let (status, top) = status_of_top().await?;
        (top["silent"] == true).then_some((status, top))
    })
    .await?;
    let silent_at = mvsa_fusion_server::server::unix_now_ns();
    assert_eq!(silent["alive"], true, "{silent}");
    assert_eq!(
        status["sync"]["silent_after_ms"], 500.0,
        "{}",
        status["sync"]
    );
    assert!(
        silent_at - stopped < 3_000_000_000,
        "silent {} ms after it stopped",
        (silent_at - stopped) / 1_000_000
    );
    // Two seconds of steps without top: each out as soon as front's and side's frames are in.
    tokio::time::sleep(Duration::from_secs(2)).await;
    let mut latencies_ms: Vec<f64> = received
        .lock()
        .unwrap()
        .iter()
        .filter(|(at, _)| *at > silent_at)
        .map(|(at, step)| {
            assert!(!top_present(step), "{step:?}");
            at.saturating_sub(step.time_ns) as f64 * 1e-6
        })
        .collect();
    latencies_ms.sort_by(f64::total_cmp);
    assert!(latencies_ms.len() >= 15, "{latencies_ms:?}");
    // Waiting for top, each took the max wait (200 ms) and more.
    let p90 = latencies_ms[latencies_ms.len() * 9 / 10];
    println!(
        "latency without top, ms: median {:.1}, p90 {p90:.1}",
        latencies_ms[latencies_ms.len() / 2]
    );
    assert!(p90 < 120.0, "{latencies_ms:?}");
    let metrics = get_metrics(&client).await?;
    assert!(
        metrics.contains("mvsa_camera_silent{camera=\"top\"} 1\n")
            && metrics.contains("mvsa_camera_silent{camera=\"front\"} 0\n")
            && metrics.contains("mvsa_sync_silences_total 1\n"),
        "{metrics}"
    );
    // It sends again: waited for, and in the steps again.
    sending.store(true, std::sync::atomic::Ordering::SeqCst);
    let resumed = mvsa_fusion_server::server::unix_now_ns();
    eventually_async(Duration::from_secs(10), "top back in the steps", || async {
        let (_, top) = status_of_top().await?;
        (top["silent"] == false && steps_with_top_since(resumed) >= 5).then_some(())
    })
    .await?;

    top.abort();
    drop(live);
    token.undeclare().await.map_err(anyhow::Error::msg)?;
    for a in agents {
        a.stop().await?;
    }
    server.stop().await?;
    close_session(client).await?;
    router.close().await
}

/// What is wrong with the top camera of [`top_beside`].
#[derive(Debug, Clone, Copy, PartialEq)]
enum Top {
    /// Its host clock (stamps and clock readings) runs 300 ms behind.
    ClockBehind,
    /// Its clock is right; each frame is sent 300 ms after its capture.
    SlowLink,
}

/// Runs `honest` cameras (edge agents) and a top camera with `fault` (the test's own publisher
/// and clock queryable, the sim's pictures at 10 Hz); checks that top and only top is named,
/// with its capture delay, and returns top's status. Where side has no agent, a clock
/// queryable under its name answers with no reading.
async fn top_beside(honest: &[&str], fault: Top) -> anyhow::Result<serde_json::Value> {
    init_tracing();
    let router = TestRouter::start().await?;
    let data = tempfile::tempdir()?;
    let server = start_server(&router, data.path()).await?;
    let client = router.client().await?;
    let agents = agents(&router, honest)?;
    let behind_ns = if fault == Top::ClockBehind {
        300_000_000
    } else {
        0
    };
    let answer: fn(u64) -> String = if fault == Top::ClockBehind {
        |now| (now - 300_000_000).to_string()
    } else {
        |now| now.to_string()
    };
    let mut clocks = vec![serve_clock(&client, "top", Duration::ZERO, answer).await?];
    let side_dead = !honest.contains(&"side");
    if side_dead {
        // Slow to answer, too: the other hosts' readings must not wait for it.
        let slow = Duration::from_millis(800);
        clocks.push(serve_clock(&client, "side", slow, |_| "not a clock".to_owned()).await?);
    }
    let top = {
        let client = client.clone();
        tokio::spawn(async move {
            let mut camera = SimCamera::new("top");
            for seq in 0u64.. {
                let stamp = mvsa_fusion_server::server::unix_now_ns() - behind_ns;
                let bytes = camera.frame(seq, stamp);
                let client = client.clone();
                let send = async move { client.put("cams/top/rgbd", bytes).await.is_ok() };
                if fault == Top::SlowLink {
                    tokio::spawn(async move {
                        tokio::time::sleep(Duration::from_millis(300)).await;
                        send.await
                    });
                } else if !send.await {
                    return;
                }
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
        })
    };
    // Flagged, and every camera with a clock queryable measured (the first query goes out a
    // second after the server starts).
    let status = eventually_async(
        Duration::from_secs(30),
        "top flagged and measured",
        || async {
            let status = get_json(&client, "mvsa/status").await.ok()?;
            let measured = clocks_read(&status, honest) && clocks_read(&status, &["top"]);
            let flagged = camera_status(&status, "top")?["clock_suspect"] == true;
            let counted = !side_dead || status["rejected"]["clock_reading"].as_u64() >= Some(1);
            (flagged && measured && counted).then_some(status)
        },
    )
    .await?;
    let metrics = get_metrics(&client).await?;
    let steps = all_steps(&client).await?;
    top.abort();
    for c in clocks {
        c.abort();
    }
    for a in agents {
        a.stop().await?;
    }
    server.stop().await?;
    let top = camera_status(&status, "top").unwrap();
    let delay = top["capture_delay_ms"].as_f64().unwrap();
    assert!((280.0..450.0).contains(&delay), "{top}");
    for &name in honest {
        let cam = camera_status(&status, name).unwrap();
        assert_eq!(cam["clock_suspect"], false, "{cam}");
        assert!(cam["capture_delay_ms"].as_f64().unwrap() < 150.0, "{cam}");
        // The edge agents answer the clock query: the same host clock as the server's.
        assert!(
            cam["clock_offset_ms"].as_f64().unwrap().abs() < 20.0,
            "{cam}"
        );
        assert!(
            cam["clock_round_trip_ms"].as_f64().unwrap() < 400.0,
            "{cam}"
        );
    }
    assert!(
        metrics.contains("mvsa_camera_clock_suspect{camera=\"top\"} 1\n"),
        "{metrics}"
    );
    assert!(
        metrics.contains("mvsa_camera_clock_suspect{camera=\"front\"} 0\n"),
        "{metrics}"
    );
    assert!(
        metrics.contains("mvsa_camera_clock_offset_seconds{camera=\"top\"} "),
        "{metrics}"
    );
    // What it explains: the top frames arrive (some refused as late, the rest unmatched), yet
    // the view is absent.
    assert!(top["frames_received"].as_u64().unwrap() >= 20, "{top}");
    println!(
        "top {top}; sync {}; refused {}",
        status["sync"], status["rejected"]
    );
    let with_top = steps
        .iter()
        .filter(|s| s.views.iter().any(|v| v.view == "top" && v.present))
        .count();
    assert!(
        with_top * 10 <= steps.len(),
        "{with_top} of {} steps had top",
        steps.len()
    );
    Ok(top)
}

/// A record gone bad inside a closed segment keeps the file's size, so a restart trusts the
/// segment's summary and does not see it; the scrub reads every closed segment and names it in
/// `mvsa/status` and the metrics, keeps the finding across a restart, and changes nothing.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_closed_segment_gone_bad_on_disk_is_found_by_the_scrub_and_named() -> anyhow::Result<()> {
    use mvsa_fusion_server::store::{StepStore, StoreConfig};
    init_tracing();
    let data = tempfile::tempdir()?;
    // 60 steps in segments of about 512 bytes, written as an earlier server would have.
    let mut config = StoreConfig::new(data.path());
    config.segment_max_bytes = 512;
    let mut store = StepStore::open(config.clone())?;
    for seq in 0..60 {
        store.append(&stored_step(seq)?)?;
    }
    let closed = store.closed_segments();
    drop(store);
    assert!(closed.len() >= 5, "{} closed segments", closed.len());
    let bad = &closed[3];
    let mut bytes = std::fs::read(&bad.path)?;
    let second = 8 + u64::from(u32::from_le_bytes(bytes[..4].try_into()?));
    bytes[second as usize + 20] ^= 0x04;
    std::fs::write(&bad.path, &bytes)?;

    let router = TestRouter::start().await?;
    let client = router.client().await?;
    let server = Server::start(server_config(&router, data.path())?).await?;
    let status = eventually_async(Duration::from_secs(30), "a scrub pass", || async {
        let status = get_json(&client, "mvsa/status").await.ok()?;
        status["store_scrub"]["last_pass"]
            .is_object()
            .then_some(status)
    })
    .await?;
    let scrub = &status["store_scrub"];
    assert_eq!(scrub["passes"], 1, "{scrub}");
    assert_eq!(scrub["last_pass"]["segments"], closed.len(), "{scrub}");
    let corrupt = scrub["corrupt"].as_array().unwrap();
    assert_eq!(corrupt.len(), 1, "{scrub}");
    assert_eq!(corrupt[0]["path"], bad.path.display().to_string());
    assert_eq!(corrupt[0]["at_byte"], second);
    assert_eq!(corrupt[0]["expert"], "sorter");
    let metrics = get_metrics(&client).await?;
    assert!(
        metrics.contains("\nmvsa_store_scrub_corrupt_segments 1\n"),
        "{metrics}"
    );
    assert!(metrics.contains("\nmvsa_store_scrub_passes_total 1\n"));
    // Nothing changed: the file is as it was, and a query still gets every step but the bad
    // record's (the bad segment's second).
    assert_eq!(std::fs::read(&bad.path)?, bytes);
    let page: TrajectoryPage =
        serde_json::from_value(get_json(&client, "mvsa/trajectory?limit=1000").await?)?;
    let seqs: Vec<u64> = page.steps.iter().map(|s| s.seq).collect();
    let lost = bad.first_seq + 1;
    assert_eq!(seqs, (0..60).filter(|&q| q != lost).collect::<Vec<_>>());
    // A second server on the same data directory is refused, naming the first.
    let Err(rival) = Server::start(server_config(&router, data.path())?).await else {
        anyhow::bail!("a second server started on the same data directory");
    };
    let err = mvsa_domain::error_chain(rival.as_ref());
    assert!(
        err.contains(&format!(
            "in use by another process (pid {}",
            std::process::id()
        )),
        "{err}"
    );
    assert_eq!(
        status["store_open"]["corrupt_segments"], 0,
        "the summary stands for it"
    );
    server.stop().await?;

    // Restarted: the finding is there at once, from the kept pass, with no new pass due.
    // Without the bad segment's summary the open scans it too, and shows what it found.
    std::fs::remove_file(bad.path.with_extension("idx"))?;
    let server = Server::start(server_config(&router, data.path())?).await?;
    // (Its queryable reaches the client through the router a moment after the start.)
    let status = eventually_async(Duration::from_secs(10), "the restarted server", || async {
        get_json(&client, "mvsa/status").await.ok()
    })
    .await?;
    let scrub = &status["store_scrub"];
    assert_eq!(scrub["passes"], 0, "{scrub}");
    assert_eq!(scrub["corrupt"][0]["at_byte"], second, "{scrub}");
    assert!(scrub["last_pass"]["finished_unix_ms"].as_u64().unwrap() > 0);
    let open = &status["store_open"];
    assert_eq!(
        (
            &open["corrupt_segments"],
            &open["truncated_bytes"],
            &open["steps"]
        ),
        (
            &serde_json::json!(1),
            &serde_json::json!(0),
            &serde_json::json!(59)
        ),
        "{open}"
    );
    let metrics = get_metrics(&client).await?;
    assert!(
        metrics.contains("\nmvsa_store_open_corrupt_segments 1\n"),
        "{metrics}"
    );
    server.stop().await?;
    close_session(client).await?;
    router.close().await
}

/// A camera that is up (its token is) but whose host gives no clock reading: its clock cannot
/// be checked, which used to show only as a reading that never came (or, for a host that
/// stopped answering, an old reading shown as current). It is counted in a row, in status and
/// metrics, and starts over once the host answers.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_live_camera_whose_host_gives_no_clock_reading_is_counted() -> anyhow::Result<()> {
    init_tracing();
    let router = TestRouter::start().await?;
    let data = tempfile::tempdir()?;
    let mut config = server_config(&router, data.path())?;
    config.clock_probe_every = Some(Duration::from_secs(1));
    let server = Server::start(config).await?;
    let client = router.client().await?;
    let agents = agents(&router, &["front", "side"])?;
    let token = client
        .liveliness()
        .declare_token("cams/top/alive")
        .await
        .map_err(anyhow::Error::msg)?;
    let status = eventually_async(
        Duration::from_secs(30),
        "top unanswered 3 times",
        || async {
            let status = get_json(&client, "mvsa/status").await.ok()?;
            let top = camera_status(&status, "top")?;
            (top["clock_unanswered"].as_u64()? >= 3).then_some(status)
        },
    )
    .await?;
    let top = camera_status(&status, "top").unwrap();
    assert!(top["clock_offset_ms"].is_null(), "{top}");
    for camera in ["front", "side"] {
        let c = camera_status(&status, camera).unwrap();
        assert_eq!(c["clock_unanswered"], 0, "{c}");
        assert!(c["clock_offset_ms"].is_f64(), "{c}");
    }
    let metrics = get_metrics(&client).await?;
    let gauge = metrics
        .lines()
        .find_map(|l| l.strip_prefix("mvsa_camera_clock_unanswered_queries{camera=\"top\"} "))
        .and_then(|v| v.parse::<f64>().ok());
    assert!(gauge >= Some(3.0), "{metrics}");
    // The host answers: measured, and the count starts over.
    let clock = serve_clock(&client, "top", Duration::ZERO, |now| now.to_string()).await?;
    eventually_async(Duration::from_secs(30), "top answering", || async {
        let status = get_json(&client, "mvsa/status").await.ok()?;
        let top = camera_status(&status, "top")?;
        (top["clock_unanswered"] == 0 && top["clock_offset_ms"].is_f64()).then_some(())
    })
    .await?;
    clock.abort();
    token.undeclare().await.map_err(anyhow::Error::msg)?;
    for agent in agents {
        agent.stop().await?;
    }
    server.stop().await?;
    close_session(client).await?;
    router.close().await
}
