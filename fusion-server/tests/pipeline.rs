//! The fusion server end to end on loopback: three sim edge agents -> a real Zenoh router ->
//! the server with the shipped model -> `mvsa/trajectory`, with a camera lost and back and a
//! server restart.

// Outside #[test] functions too, a test should stop loudly at the first surprise.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod support;

use std::time::{Duration, Instant};

use mvsa_proto::Step;
use mvsa_tests::{TestRouter, close_session, eventually_async, init_tracing};
use support::*;

const CAMERAS: [&str; 3] = ["front", "side", "top"];

async fn stored(session: &zenoh::Session) -> u64 {
    get_json(session, "mvsa/status")
        .await
        .map_or(0, |s| s["steps"]["stored"].as_u64().unwrap_or(0))
}

fn view_present(step: &Step, view: &str) -> bool {
    step.views.iter().any(|v| v.view == view && v.present)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn steps_flow_survive_a_lost_camera_and_a_server_restart() -> anyhow::Result<()> {
    init_tracing();
    let router = TestRouter::start().await?;
    let data = tempfile::tempdir()?;
    let server = start_server(&router, data.path()).await?;
    let client = router.client().await?;
    let mut agents = agents(&router, &CAMERAS)?;

    // Steps flow, with every view present.
    eventually_async(Duration::from_secs(30), "40 steps stored", || async {
        (stored(&client).await >= 40).then_some(())
    })
    .await?;
    let steps = all_steps(&client).await?;
    assert!(
        steps
            .windows(2)
            .all(|w| w[1].seq == w[0].seq + 1 && w[1].time_ns > w[0].time_ns),
        "seqs contiguous, times increasing"
    );
    let complete = steps
        .iter()
        .filter(|s| s.views.iter().all(|v| v.present))
        .count();
    assert!(
        complete * 10 >= steps.len() * 9,
        "{complete} of {} steps had all three views",
        steps.len()
    );
    let status = get_json(&client, "mvsa/status").await?;
    for cam in status["cameras"].as_array().unwrap() {
        assert_eq!(cam["alive"], true, "{cam}");
        assert!(cam["last_frame_age_ms"].as_f64().unwrap() < 1000.0, "{cam}");
        // The agents capture at the domain's 10 Hz, measured from the frames' stamps.
        let hz = cam["frame_rate_hz"].as_f64().unwrap();
        assert!((9.5..10.5).contains(&hz), "{cam}");
    }

    // Lose the top camera: steps keep coming, without it, within the max wait.
    let top = agents.pop().unwrap();
    assert_eq!(top.camera, "top");
    top.stop().await?;
    let lost_at = Instant::now();
    let before = stored(&client).await;
    eventually_async(
        Duration::from_secs(10),
        "steps without the top view",
        || async {
            let steps = all_steps(&client).await.ok()?;
            let fresh: Vec<&Step> = steps.iter().filter(|s| s.seq >= before).collect();
            (fresh.len() >= 5 && fresh.iter().rev().take(3).all(|s| !view_present(s, "top")))
                .then_some(())
        },
    )
    .await?;
    let detect = lost_at.elapsed();
    let status = get_json(&client, "mvsa/status").await?;
    let top_status = camera_status(&status, "top").unwrap();
    assert_eq!(top_status["alive"], false, "{top_status}");
    let steps = all_steps(&client).await?;
    let without: Vec<&Step> = steps.iter().filter(|s| !view_present(s, "top")).collect();
    let last = without.last().unwrap();
    assert_eq!(
        last.views
            .iter()
            .find(|v| v.view == "top")
            .unwrap()
            .state_weight,
        0.0
    );
    let weights: f32 = last.views.iter().map(|v| v.state_weight).sum();
    assert!(
        (weights - 1.0).abs() < 1e-4,
        "present views' weights sum to 1: {weights}"
    );

    // Bring it back: it rejoins.
    agents.push(Agent::start(&router, "top")?);
    let back_at = Instant::now();
    let before = stored(&client).await;
    eventually_async(
        Duration::from_secs(15),
        "the top view back in the steps",
        || async {
            let steps = all_steps(&client).await.ok()?;
            let fresh: Vec<&Step> = steps.iter().filter(|s| s.seq >= before).collect();
            (fresh.len() >= 3 && fresh.iter().rev().take(3).all(|s| view_present(s, "top")))
                .then_some(())
        },
    )
    .await?;
    println!(
        "camera lost: absent in steps after {:.2} s; rejoined after {:.2} s",
        detect.as_secs_f64(),
        back_at.elapsed().as_secs_f64()
    );

    // Restart the server: every step served before is still served, and new ones follow.
    let served = all_steps(&client).await?;
    let summary = server.stop().await?;
    assert!(summary.stored >= served.len() as u64);
    let server = start_server(&router, data.path()).await?;
    // Its queryable takes a moment to reach the router.
    let after_restart = eventually_async(
        Duration::from_secs(10),
        "the restarted server answers",
        || async { all_steps(&client).await.ok() },
    )
    .await?;
    assert!(after_restart.len() >= served.len());
    assert_eq!(
        &after_restart[..served.len()],
        &served[..],
        "steps served before the restart"
    );
    let last_seq = after_restart.last().unwrap().seq;
    eventually_async(
        Duration::from_secs(15),
        "new steps after the restart",
        || async {
            let steps = all_steps(&client).await.ok()?;
            (steps.last()?.seq >= last_seq + 10).then_some(())
        },
    )
    .await?;
    let steps = all_steps(&client).await?;
    assert!(
        steps.windows(2).all(|w| w[1].seq == w[0].seq + 1),
        "seq continues"
    );

    for a in agents {
        a.stop().await?;
    }
    server.stop().await?;
    close_session(client).await?;
    router.close().await
}

/// The episode `mvsa-trainer train` held out of the shipped model and the world its dataset was
/// rendered from (60 s episodes, the default cameras and noise).
const HELD_OUT_EPISODE: u64 = mvsa_sim::SHIPPED_HELD_OUT_EPISODE;
const TRAINING_SEED: u64 = mvsa_sim::SHIPPED_SEED;

/// The live pipeline scores what the trainer scored: the simulated cameras play the held-out
/// episode itself (the renderer is a pure function of world, camera and time), live through
/// the router and the server, and the accuracy of the stored steps over that episode is
/// compared with the manifest's held-out figure (the same 196 windows, up to the cameras'
/// capture phase and the synchronizer's choice of frames).
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn live_accuracy_matches_the_trainers_held_out_figure() -> anyhow::Result<()> {
    init_tracing();
    let router = TestRouter::start().await?;
    let data = tempfile::tempdir()?;
    let server = start_server(&router, data.path()).await?;
    let client = router.client().await?;
    let live_steps = std::sync::Arc::new(std::sync::Mutex::new(Vec::<Step>::new()));
    let sink = live_steps.clone();
    let live = client
        .declare_subscriber("mvsa/state_action/sorter")
        .callback(move |sample| {
            if let Ok(step) = serde_json::from_slice::<Step>(&sample.payload().to_bytes()) {
                sink.lock().unwrap().push(step);
            }
        })
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    mvsa_tests::wait_for_subscriber(&router, "cams/probe/probe").await?;
    mvsa_tests::wait_for_subscriber(&router, "mvsa/state_action/sorter").await?;

    let world = mvsa_sim::World::from_name(
        "onion_sorting",
        TRAINING_SEED,
        mvsa_sim::WorldParams {
            episode_s: Some(episode_s("onion_sorting")),
            ..mvsa_sim::WorldParams::default()
        },
    )?;
    let period = world.spec().frame_period_ns();
    let window = world.spec().window as u64;
    let start = world.episode_start_ns(HELD_OUT_EPISODE) as u64;
    let end = world.episode_start_ns(HELD_OUT_EPISODE + 1) as u64;
    // World time `start` is 2 s from now: the cameras start in the episode before it.
    let lead = 2_000_000_000;
    let epoch = mvsa_fusion_server::server::unix_now_ns() + lead - start;
    let agents: Vec<Agent> = CAMERAS
        .iter()
        .map(|c| Agent::start_world(&router, "onion_sorting", c, TRAINING_SEED, epoch))
        .collect::<anyhow::Result<_>>()?;
    let last_needed = epoch + end;
    eventually_async(
        Duration::from_secs((lead + end - start) / 1_000_000_000 + 30),
        "steps past the end of the held-out episode",
        || async {
            let steps = all_steps(&client).await.ok()?;
            (steps.last()?.time_ns + period >= last_needed).then_some(())
        },
    )
    .await?;
    for a in agents {
        a.stop().await?;
    }
    // A step is stored before it is published, so the store may be a step or two ahead of what
    // the subscriber has received: with the cameras stopped, wait until the two agree (a step
    // stored and never published would time this out), then stop listening.
    let steps = eventually_async(
        Duration::from_secs(10),
        "every stored step received live",
        || {
            let client = &client;
            let live_steps = &live_steps;
            async move {
                let steps = all_steps(client).await.ok()?;
                (live_steps.lock().unwrap().len() == steps.len()).then_some(steps)
            }
        },
    )
    .await?;
    drop(live);
    let live_steps = live_steps.lock().unwrap().clone();
    // Every stored step was published live, in order, as stored.
    assert_eq!(live_steps.len(), steps.len(), "live steps received");
    for (live, stored) in live_steps.iter().zip(&steps) {
        assert_eq!(live, stored, "live step {} is the stored one", live.seq);
    }

    // The trainer scores the windows t = 4.. of the episode (to its last step): steps whose set
    // time is in the episode, at least a window's length from its start.
    let scored: Vec<Step> = steps
        .iter()
        .filter(|s| {
            let t = s.time_ns.saturating_sub(epoch);
            t + period / 2 >= start + (window - 1) * period && t < end
        })
        .cloned()
        .collect();
    let expected = ((end - start) / period - (window - 1)) as usize;
    // A frame one camera lost costs its view, not the step; only an instant every camera lost
    // (or the episode's edges, by capture phase) can be missing.
    if scored.len() + 2 < expected {
        let status = get_json(&client, "mvsa/status").await?;
        panic!(
            "{} of the episode's {expected} windows became steps; sync {}, cameras {}",
            scored.len(),
            status["sync"],
            status["cameras"]
        );
    }
    // A loaded machine can make the server miss a frame: that step then has a view absent, and
    // so have the action windows holding it. Each such step or window may go either way, so it
    // widens the 2-point bound by its share (on an idle machine there are none).
    let is_partial = |s: &Step| s.views.iter().any(|v| !v.present);
    let partial = scored.iter().filter(|s| is_partial(s)).count();
    let span = (window - 1) * period + period / 2;
    let windows_partial = scored
        .iter()
        .filter(|s| {
            steps
                .iter()
                .any(|o| is_partial(o) && o.time_ns <= s.time_ns && o.time_ns + span >= s.time_ns)
        })
        .count();
    println!(
        "{} steps scored, {partial} with a view absent, {windows_partial} action windows holding one",
        scored.len()
    );
    let tally = score_at(&world, &scored, 0, epoch);
    let held = held_out()?;
    let n = scored.len().max(1) as f64;
    let points: Vec<f64> = (0..held.len())
        .map(|h| {
            let affected = if h + 1 == held.len() {
                windows_partial
            } else {
                partial
            };
            2.0 + 100.0 * affected as f64 / n
        })
        .collect();
    let (report, failed) = compare_with_held_out("", &held, &tally, &points, false, "");
    println!("{}", report.join("\n"));
    assert!(
        failed.is_empty(),
        "more than {points:?} points from held-out: {failed:?}\n{}",
        report.join("\n")
    );
    server.stop().await?;
    close_session(client).await?;
    router.close().await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn cameras_faster_than_the_domain_are_paced_to_its_rate() -> anyhow::Result<()> {
    init_tracing();
    let router = TestRouter::start().await?;
    let data = tempfile::tempdir()?;
    let server = start_server(&router, data.path()).await?;
    let client = router.client().await?;
    // 30 FPS cameras of the 10 Hz domain: steps still come 100 ms apart, so the 5-frame action
    // window spans the half second it was trained on.
    let agents: Vec<Agent> = CAMERAS
        .iter()
        .map(|c| Agent::start_at(&router, c, 30.0))
        .collect::<anyhow::Result<_>>()?;
    let steps = eventually_async(Duration::from_secs(30), "40 steps stored", || async {
        let steps = all_steps(&client).await.ok()?;
        (steps.len() >= 40).then_some(steps)
    })
    .await?;
    for a in agents {
        a.stop().await?;
    }
    // Once the server has taken every frame received: each was accepted or left out.
    let taken = |cam: &serde_json::Value| {
        let n = |k: &str| cam[k].as_u64().unwrap_or(0);
        n("frames_accepted") + n("frames_thinned") + n("intake_dropped") == n("frames_received")
    };
    let status = eventually_async(Duration::from_secs(10), "every frame taken", || async {
        let status = get_json(&client, "mvsa/status").await.ok()?;
        status["cameras"]
            .as_array()?
            .iter()
            .all(taken)
            .then_some(status)
    })
    .await?;
    let metrics = get_metrics(&client).await?;
    server.stop().await?;
    // From the first step on: a camera plainly faster is thinned from its second frame, before
    // its rate is measured (it used to keep its first five, making steps 33 ms apart).
    let gaps_ms: Vec<f64> = steps
        .windows(2)
        .map(|w| (w[1].time_ns - w[0].time_ns) as f64 * 1e-6)
        .collect();
    let mean = gaps_ms.iter().sum::<f64>() / gaps_ms.len() as f64;
    assert!(
        (95.0..105.0).contains(&mean),
        "mean step {mean:.1} ms: {gaps_ms:?}"
    );
    assert!(gaps_ms.iter().all(|&g| g >= 50.0), "{gaps_ms:?}");
    let complete = steps[10..]
        .iter()
        .filter(|s| s.views.iter().all(|v| v.present))
        .count();
    assert!(
        complete * 10 >= (steps.len() - 10) * 9,
        "{complete} complete: {status}"
    );
    let mut thinned_total = 0;
    for cam in status["cameras"].as_array().unwrap() {
        let hz = cam["frame_rate_hz"].as_f64().unwrap();
        assert!((28.5..31.5).contains(&hz), "{cam}");
        // Two of every three frames left out (not decoded).
        let (received, thinned) = (
            cam["frames_received"].as_u64().unwrap(),
            cam["frames_thinned"].as_u64().unwrap(),
        );
        assert!(thinned * 10 >= received * 6, "{cam}");
        let camera = cam["camera"].as_str().unwrap();
        let row = format!("mvsa_frames_thinned_total{{camera=\"{camera}\"}} ");
        let counted: u64 = metrics
            .lines()
            .find_map(|l| l.strip_prefix(row.as_str())?.parse().ok())
            .unwrap_or_else(|| panic!("no {row}in {metrics}"));
        assert_eq!(counted, thinned, "{camera}: {metrics}");
        thinned_total += thinned;
    }
    // A frame left out is no gap in its camera's sequence.
    let gaps = status["sync"]["seq_gaps"].as_u64().unwrap();
    assert!(gaps * 20 < thinned_total, "{gaps} gaps: {status}");
    assert!(
        status["rejected"].as_object().unwrap().is_empty(),
        "{status}"
    );
    Ok(())
}
