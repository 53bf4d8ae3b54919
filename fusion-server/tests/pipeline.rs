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
    let top_status = status["cameras"]
        .as_array()
        .unwrap()
        .iter()
        .find(|c| c["camera"] == "top")
        .unwrap()
        .clone();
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
    let agents = agents(&router, &CAMERAS)?;
    let seconds: u64 = std::env::var("MVSA_ACCURACY_SECONDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(40);
    eventually_async(
        Duration::from_secs(seconds + 30),
        "steps for the accuracy run",
        || async { (stored(&client).await >= seconds * 10).then_some(()) },
    )
    .await?;
    for a in agents {
        a.stop().await?;
    }
    // A step is stored before it is published: every live step received so far is in the
    // store, so stop listening first, then fetch.
    drop(live);
    let live_steps = live_steps.lock().unwrap().clone();
    let steps = all_steps(&client).await?;
    // Live publications are the stored steps.
    assert!(
        live_steps.len() * 10 >= steps.len() * 9,
        "{} live of {}",
        live_steps.len(),
        steps.len()
    );
    for s in &live_steps {
        assert_eq!(
            &steps[s.seq as usize], s,
            "live step {} is the stored one",
            s.seq
        );
    }

    let world = world();
    let tally = score(&world, &steps);
    let held = held_out()?;
    // A 40 s live run is a small, strongly autocorrelated sample of one world: the CI bound
    // is loose (15 points); `MVSA_ACCURACY_SECONDS=600` with `MVSA_ACCURACY_POINTS=2` checks
    // the acceptance bound (see the crate README for the figures).
    let points: f64 = std::env::var("MVSA_ACCURACY_POINTS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(15.0);
    let mut report = Vec::new();
    let mut failed = Vec::new();
    for ((name, held), (correct, n)) in held.iter().zip(&tally) {
        let live = *correct as f64 / (*n).max(1) as f64;
        let row = format!(
            "{name}: live {:.1} % of {n}, held-out {:.1} %",
            live * 100.0,
            held * 100.0
        );
        if *n == 0 || ((live - held).abs() * 100.0 > points && live < *held) {
            failed.push(row.clone());
        }
        report.push(row);
    }
    println!("{}", report.join("\n"));
    assert!(
        failed.is_empty(),
        "more than {points} points below held-out: {failed:?}\n{}",
        report.join("\n")
    );
    server.stop().await?;
    close_session(client).await?;
    router.close().await
}
