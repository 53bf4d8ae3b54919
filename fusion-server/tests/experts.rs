//! The masking paradigm end to end: the patrol domain's two simulated cameras -> router ->
//! fusion server with the shipped patrol model and the shipped detector (no ground-truth boxes
//! at run time) -> one trajectory per robot on `mvsa/trajectory/<expert>`.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod support;

use std::path::PathBuf;
use std::time::Duration;

use mvsa_domain::DomainSpec;
use mvsa_fusion_server::experts::ExpertsConfig;
use mvsa_fusion_server::{Config, Server};
use mvsa_sim::{World, WorldParams};
use mvsa_tests::{TestRouter, close_session, eventually_async, init_tracing};
use support::{Agent, compare_with_held_out, episode_s, get, get_json, held_out_in, score_at};

fn repo(path: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("..")
        .join(path)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn patrol_robots_get_separate_trajectories_from_detected_masks() -> anyhow::Result<()> {
    init_tracing();
    let spec = DomainSpec::builtin("patrol")?;
    let models = repo("models/patrol");
    let router = TestRouter::start().await?;
    let data = tempfile::tempdir()?;
    let mut zenoh = router.client_args().to_config()?;
    mvsa_transport::keep_retrying(&mut zenoh)?;
    let mut config = Config::new(spec.clone(), models.clone(), data.path().to_owned(), zenoh);

    // Without a detector a multi-expert domain is refused, naming what is missing.
    let err = Server::start(config.clone()).await.unwrap_err().to_string();
    assert!(err.contains("--detector"), "{err}");

    config.experts = Some(ExpertsConfig::new(repo("models/detectors/patrol")));
    let server = Server::start(config).await?;
    let client = router.client().await?;
    mvsa_tests::wait_for_subscriber(&router, "cams/probe/probe").await?;
    // The cameras play the episode the shipped patrol model held out (seed 0, `ep000004`), so
    // the live figures compare with the manifest's, which the trainer scored on frames masked by
    // the same detector and trackers (`mvsa_model::experts`).
    let world = World::from_name(
        "patrol",
        mvsa_sim::SHIPPED_SEED,
        WorldParams {
            episode_s: Some(episode_s("patrol")),
            ..WorldParams::default()
        },
    )?;
    let start = world.episode_start_ns(mvsa_sim::SHIPPED_HELD_OUT_EPISODE) as u64;
    let end = world.episode_start_ns(mvsa_sim::SHIPPED_HELD_OUT_EPISODE + 1) as u64;
    // The episode starts 300 ms from now, about when the agents' first frames go out: the
    // trackers start on this episode's robots, not on the previous episode's (the simulator
    // moves both robots to new start poses at an episode boundary, which no real scene does).
    let lead = 300_000_000;
    let epoch = mvsa_fusion_server::server::unix_now_ns() + lead - start;
    let agents: Vec<Agent> = ["cam1", "cam2"]
        .iter()
        .map(|c| Agent::start_world(&router, "patrol", c, mvsa_sim::SHIPPED_SEED, epoch))
        .collect::<anyhow::Result<_>>()?;
    let seconds = (lead + end - start) / 1_000_000_000;
    // Until both robots have a step past the end of the episode.
    let last_needed = epoch + end - world.spec().frame_period_ns();
    let newest = |status: &serde_json::Value| -> Vec<u64> {
        status["experts"]
            .as_array()
            .map(|e| {
                e.iter()
                    .map(|e| e["last_time_ns"].as_u64().unwrap_or(0))
                    .collect()
            })
            .unwrap_or_default()
    };
    eventually_async(
        Duration::from_secs(seconds + 60),
        "steps of both robots past the episode's end",
        || async {
            let status = get_json(&client, "mvsa/status").await.ok()?;
            let newest = newest(&status);
            (newest.len() == 2 && newest.iter().all(|t| *t >= last_needed)).then_some(())
        },
    )
    .await?;
    for a in agents {
        a.stop().await?;
    }

    // The undecorated key does not guess which robot is meant.
    let ambiguous = get(&client, "mvsa/trajectory").await?.unwrap_err();
    assert!(ambiguous.contains("ambiguous_expert"), "{ambiguous}");
    assert!(ambiguous.contains("mvsa/trajectory/robot_b"), "{ambiguous}");

    let held = held_out_in(&models, &spec)?;
    let mut report = Vec::new();
    let mut per_expert = Vec::new();
    for (k, expert) in spec.experts.names.iter().enumerate() {
        let key = format!("mvsa/trajectory/{expert}");
        let all = mvsa_fusion_server::client::fetch_trajectory(&client, &key).await?;
        let period = world.spec().frame_period_ns();
        let steps: Vec<_> = all
            .iter()
            .filter(|s| {
                let t = s.time_ns.saturating_sub(epoch);
                t + period / 2 >= start + 4 * period && t < end
            })
            .cloned()
            .collect();
        // The episode's scored windows (all but the first 4 steps), less a couple the capture
        // phase may cost.
        let windows = ((end - start) / period - 4) as usize;
        assert!(
            steps.len() + 2 >= windows,
            "{key}: {} steps of the episode's {windows} windows",
            steps.len()
        );
        assert!(steps.iter().all(|s| s.expert.as_str() == expert), "{key}");
        assert!(
            steps
                .windows(2)
                .all(|w| w[0].seq + 1 == w[1].seq && w[0].time_ns < w[1].time_ns)
        );
        let unknown = steps
            .iter()
            .filter(|s| s.states.iter().all(|p| p.label == "unknown"))
            .count();
        let tally = score_at(&world, &steps, k, epoch);
        // Per robot for the record; the check is on both together, below.
        let (rows, _) = compare_with_held_out(
            &format!("{expert} "),
            &held,
            &tally,
            &vec![0.0; held.len()],
            true,
            "",
        );
        report.extend(rows);
        report.push(format!(
            "{expert}: {} steps, {unknown} with the robot found by no view",
            steps.len()
        ));
        per_expert.push((steps, tally));
    }
    // The two robots' trajectories are recognised separately: they are not one stream copied.
    let (a, b) = (&per_expert[0].0, &per_expert[1].0);
    let differing = a
        .iter()
        .zip(b)
        .filter(|(x, y)| {
            x.states
                .iter()
                .zip(&y.states)
                .any(|(p, q)| p.label != q.label)
        })
        .count();
    assert!(
        differing * 2 > a.len().min(b.len()),
        "{differing} of {} steps differ",
        a.len()
    );
    // Both robots together against the manifest's held-out figure, scored on the same episode's
    // windows of both robots masked by the same detector and trackers: within 5 points either
    // way. (Measured: x, y and heading identical, the action 4 points below: live, the trackers
    // and action histories carry the 300 ms lead of the previous episode into this one, the
    // trainer starts them afresh.)
    let points = 5.0;
    let both: Vec<(u64, u64)> = (0..held.len())
        .map(|h| {
            per_expert
                .iter()
                .fold((0, 0), |(c, n), (_, t)| (c + t[h].0, n + t[h].1))
        })
        .collect();
    let (rows, failed) = compare_with_held_out(
        "both robots ",
        &held,
        &both,
        &vec![points; held.len()],
        false,
        " (detector masks)",
    );
    report.extend(rows);
    println!("{}", report.join("\n"));
    assert!(
        failed.is_empty(),
        "more than {points} points off held-out: {failed:?}\n{}",
        report.join("\n")
    );
    server.stop().await?;
    close_session(client).await?;
    router.close().await
}
