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
use support::{Agent, EPISODE_S, SEED, get, get_json, held_out_in, score_expert};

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
    let agents: Vec<Agent> = ["cam1", "cam2"]
        .iter()
        .map(|c| Agent::start_in(&router, "patrol", c))
        .collect::<anyhow::Result<_>>()?;
    let seconds: u64 = std::env::var("MVSA_ACCURACY_SECONDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(40);
    let stored = |status: &serde_json::Value| -> Vec<u64> {
        status["experts"]
            .as_array()
            .map(|e| {
                e.iter()
                    .map(|e| e["stored"].as_u64().unwrap_or(0))
                    .collect()
            })
            .unwrap_or_default()
    };
    eventually_async(
        Duration::from_secs(seconds + 60),
        "steps of both robots",
        || async {
            let status = get_json(&client, "mvsa/status").await.ok()?;
            let stored = stored(&status);
            (stored.len() == 2 && stored.iter().all(|n| *n >= seconds * 10)).then_some(())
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

    let world = World::from_name(
        "patrol",
        SEED,
        WorldParams {
            episode_s: Some(EPISODE_S),
            ..WorldParams::default()
        },
    )?;
    let held = held_out_in(&models, &spec)?;
    let mut report = Vec::new();
    let mut per_expert = Vec::new();
    for (k, expert) in spec.experts.names.iter().enumerate() {
        let key = format!("mvsa/trajectory/{expert}");
        let steps = mvsa_fusion_server::client::fetch_trajectory(&client, &key).await?;
        assert!(
            steps.len() as u64 >= seconds * 10,
            "{key}: {} steps",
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
        let tally = score_expert(&world, &steps, k);
        for ((name, held), (correct, n)) in held.iter().zip(&tally) {
            report.push(format!(
                "{expert} {name}: live {:.1} % of {n}, held-out {:.1} %",
                *correct as f64 * 100.0 / (*n).max(1) as f64,
                held * 100.0
            ));
        }
        report.push(format!(
            "{expert}: {} steps, {unknown} with the robot found by no view",
            steps.len()
        ));
        per_expert.push((steps, tally));
    }
    println!("{}", report.join("\n"));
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
    // Each robot's position is recognised far above chance (12 x and 8 y cells): the detector
    // found it, the tracker kept its identity, and the masked frames carried it.
    let points: f64 = std::env::var("MVSA_ACCURACY_POINTS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(25.0);
    let mut failed = Vec::new();
    for (k, (_, tally)) in per_expert.iter().enumerate() {
        for ((name, held), (correct, n)) in held.iter().zip(tally) {
            let live = *correct as f64 / (*n).max(1) as f64;
            if *n == 0 || (held - live) * 100.0 > points {
                failed.push(format!(
                    "{} {name}: {live:.3} vs {held:.3}",
                    spec.experts.names[k]
                ));
            }
        }
    }
    assert!(
        failed.is_empty(),
        "more than {points} points below held-out: {failed:?}\n{}",
        report.join("\n")
    );
    server.stop().await?;
    close_session(client).await?;
    router.close().await
}
