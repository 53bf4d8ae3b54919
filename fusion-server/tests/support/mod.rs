//! Shared pieces of the fusion server's integration tests: in-process sim agents, the server
//! on a test router, queries, ground truth.

#![allow(dead_code)]

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{Context, Result, anyhow, bail};
use mvsa_domain::DomainSpec;
use mvsa_fusion_server::{Config, Server};
use mvsa_proto::Step;
use mvsa_sim::{World, WorldParams};
use mvsa_tests::TestRouter;
use tokio::sync::oneshot;
use tokio::task::JoinHandle;

/// The shipped onion-sorting model (or `MVSA_TEST_MODELS`).
pub fn models() -> PathBuf {
    std::env::var_os("MVSA_TEST_MODELS").map_or_else(
        || PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../models/onion_sorting"),
        PathBuf::from,
    )
}

pub const SEED: u64 = 11;

/// World time zero for this test process: every agent and the scoring share it, so each run
/// watches the same episodes from their start (the default epoch, 1970, would make the content
/// depend on the wall clock).
pub fn epoch_ns() -> u64 {
    static EPOCH: std::sync::OnceLock<u64> = std::sync::OnceLock::new();
    *EPOCH.get_or_init(mvsa_fusion_server::server::unix_now_ns)
}

pub fn spec() -> DomainSpec {
    DomainSpec::builtin("onion_sorting").unwrap()
}

/// The episode length of the shipped model's training data (`scripts/reproduce-models.sh`):
/// live accuracy is compared with the held-out figure on episodes of the same kind.
pub fn episode_s(domain: &str) -> f64 {
    mvsa_sim::shipped_episode_s(domain)
}

pub fn world() -> World {
    let params = WorldParams {
        episode_s: Some(episode_s("onion_sorting")),
        ..WorldParams::default()
    };
    World::from_name("onion_sorting", SEED, params).unwrap()
}

/// A running in-process sim edge agent.
pub struct Agent {
    pub camera: String,
    stop: Option<oneshot::Sender<()>>,
    task: JoinHandle<Result<mvsa_edge_agent::Snapshot>>,
}

impl Agent {
    pub fn start(router: &TestRouter, camera: &str) -> Result<Self> {
        Self::start_in(router, "onion_sorting", camera)
    }

    /// An agent of `domain`'s simulated world (same seed, epoch and episode length).
    pub fn start_in(router: &TestRouter, domain: &str, camera: &str) -> Result<Self> {
        Self::start_world(router, domain, camera, SEED, epoch_ns())
    }

    /// An agent of the world `(domain, seed)` whose time zero is `epoch_ns`.
    pub fn start_world(
        router: &TestRouter,
        domain: &str,
        camera: &str,
        seed: u64,
        epoch_ns: u64,
    ) -> Result<Self> {
        Self::start_full(router, domain, camera, seed, epoch_ns, 10.0, &[])
    }

    /// An onion-sorting agent capturing at `fps` instead of the domain's 10 Hz.
    pub fn start_at(router: &TestRouter, camera: &str, fps: f64) -> Result<Self> {
        Self::start_full(router, "onion_sorting", camera, SEED, epoch_ns(), fps, &[])
    }

    /// An onion-sorting agent whose camera the simulator degrades (`--degrade`, e.g.
    /// `freeze@2s`, world time from [`epoch_ns`]).
    pub fn start_degraded(router: &TestRouter, camera: &str, degrade: &str) -> Result<Self> {
        let degrade = [degrade.to_owned()];
        Self::start_full(
            router,
            "onion_sorting",
            camera,
            SEED,
            epoch_ns(),
            10.0,
            &degrade,
        )
    }

    fn start_full(
        router: &TestRouter,
        domain: &str,
        camera: &str,
        seed: u64,
        epoch_ns: u64,
        fps: f64,
        degrade: &[String],
    ) -> Result<Self> {
        let mut args = mvsa_edge_agent::Args::sim_client(camera, router.endpoint())?;
        args.domain = domain.to_owned();
        args.zenoh = router.client_args();
        args.seed = seed;
        args.epoch_ns = epoch_ns;
        args.episode_s = Some(episode_s(domain));
        args.fps = Some(fps);
        args.stats_interval_s = 0.0;
        args.degrade = degrade.to_vec();
        // Lossless, as the training datasets are stored (the demo does the same).
        args.rgb_encoding = mvsa_edge_agent::encode::RgbCodec::Png;
        let config = mvsa_edge_agent::Config::from_args(&args)?;
        let (tx, rx) = oneshot::channel::<()>();
        let task = tokio::spawn(async move {
            Ok(mvsa_edge_agent::run(config, async {
                let _ = rx.await;
            })
            .await?)
        });
        Ok(Self {
            camera: camera.to_owned(),
            stop: Some(tx),
            task,
        })
    }

    /// Clean shutdown: the agent withdraws its liveliness token.
    pub async fn stop(mut self) -> Result<mvsa_edge_agent::Snapshot> {
        if let Some(tx) = self.stop.take() {
            let _ = tx.send(());
        }
        mvsa_tests::within(Duration::from_secs(20), "agent stop", self.task).await??
    }
}

pub fn agents(router: &TestRouter, cameras: &[&str]) -> Result<Vec<Agent>> {
    cameras.iter().map(|c| Agent::start(router, c)).collect()
}

pub fn server_config(router: &TestRouter, data_dir: &std::path::Path) -> Result<Config> {
    // As the binary does: keep retrying the router, so a router restart is survived.
    let mut zenoh = router.client_args().to_config()?;
    mvsa_transport::keep_retrying(&mut zenoh)?;
    Ok(Config::new(spec(), models(), data_dir.to_owned(), zenoh))
}

pub async fn start_server(router: &TestRouter, data_dir: &std::path::Path) -> Result<Server> {
    Server::start(server_config(router, data_dir)?)
        .await
        .with_context(|| format!("starting the server with models {}", models().display()))
}

/// One query; `Ok(Ok(body))` for a reply, `Ok(Err(body))` for an error reply.
pub async fn get(
    session: &zenoh::Session,
    selector: &str,
) -> Result<std::result::Result<(Vec<u8>, String), String>> {
    let replies = session
        .get(selector)
        .timeout(Duration::from_secs(10))
        .await
        .map_err(|e| anyhow!("get {selector}: {e}"))?;
    let reply = replies
        .recv_async()
        .await
        .map_err(|_| anyhow!("no reply to {selector}"))?;
    Ok(match reply.result() {
        Ok(sample) => Ok((
            sample.payload().to_bytes().into_owned(),
            sample.encoding().to_string(),
        )),
        Err(err) => Err(err
            .payload()
            .try_to_string()
            .map_or_else(|_| "<binary>".to_owned(), |s| s.into_owned())),
    })
}

/// `camera`'s entry in a `mvsa/status` document.
pub fn camera_status(status: &serde_json::Value, camera: &str) -> Option<serde_json::Value> {
    status["cameras"]
        .as_array()?
        .iter()
        .find(|c| c["camera"] == camera)
        .cloned()
}

pub async fn get_json(session: &zenoh::Session, selector: &str) -> Result<serde_json::Value> {
    match get(session, selector).await? {
        Ok((body, _)) => Ok(serde_json::from_slice(&body)?),
        Err(e) => bail!("error reply to {selector}: {e}"),
    }
}

/// The Prometheus text of `mvsa/metrics`.
pub async fn get_metrics(session: &zenoh::Session) -> Result<String> {
    match get(session, "mvsa/metrics").await? {
        Ok((body, _)) => Ok(String::from_utf8(body)?),
        Err(e) => bail!("error reply to mvsa/metrics: {e}"),
    }
}

/// Every stored step, paging with `since`.
pub async fn all_steps(session: &zenoh::Session) -> Result<Vec<Step>> {
    mvsa_fusion_server::client::fetch_trajectory(session, "mvsa/trajectory").await
}

/// Per state variable and the action: (correct, scored) against the simulator's truth for
/// expert `k`, in a world whose time zero is `epoch_ns`. As the trainer scores: every step
/// counts for every head, and `unknown` (no view found the expert, or no full action window
/// yet) counts wrong.
pub fn score_at(world: &World, steps: &[Step], k: usize, epoch_ns: u64) -> Vec<(u64, u64)> {
    let spec = world.spec().clone();
    let mut tally = vec![(0u64, 0u64); spec.state.len() + 1];
    for step in steps {
        // The sim cameras tick on the world's frame grid (capture a fraction of a ms after
        // each grid instant): the truth is the grid instant's, as in the recorded datasets.
        let period = spec.frame_period_ns().max(1);
        let t = step.time_ns.saturating_sub(epoch_ns);
        let truth = world.labels_at(((t + period / 2) / period * period) as i64);
        let expert = &truth.experts[k];
        for (v, p) in step.states.iter().enumerate() {
            tally[v].1 += 1;
            tally[v].0 += u64::from(p.index == Some(expert.state[v] as u32));
        }
        let a = spec.state.len();
        tally[a].1 += 1;
        tally[a].0 += u64::from(step.action.index == Some(expert.action as u32));
    }
    tally
}

/// One report row per head, `"<label><head>: live x % of n, held-out y %<note>"`, and those of
/// them that fail: no step scored, or live accuracy more than `points` from the held-out
/// figure (only below it when `below_only`).
pub fn compare_with_held_out(
    label: &str,
    held: &[(String, f64)],
    tally: &[(u64, u64)],
    points: &[f64],
    below_only: bool,
    note: &str,
) -> (Vec<String>, Vec<String>) {
    let mut rows = Vec::new();
    let mut failed = Vec::new();
    for (((name, held), (correct, n)), &points) in held.iter().zip(tally).zip(points) {
        let live = *correct as f64 / (*n).max(1) as f64;
        let row = format!(
            "{label}{name}: live {:.1} % of {n}, held-out {:.1} %{note}",
            live * 100.0,
            held * 100.0
        );
        let off = if below_only {
            held - live
        } else {
            (live - held).abs()
        };
        if *n == 0 || off * 100.0 > points {
            failed.push(row.clone());
        }
        rows.push(row);
    }
    (rows, failed)
}

/// The held-out accuracy the trainer recorded in the model's manifest, per head.
pub fn held_out() -> Result<Vec<(String, f64)>> {
    held_out_in(&models(), &spec())
}

/// [`held_out`] of any model directory.
pub fn held_out_in(models: &std::path::Path, spec: &DomainSpec) -> Result<Vec<(String, f64)>> {
    let manifest = mvsa_model::manifest::Manifest::read(&models.join("manifest.json"))?;
    spec.state
        .iter()
        .map(|v| v.name.clone())
        .chain(std::iter::once("action".to_owned()))
        .map(|name| {
            let key = format!("test/{name}");
            manifest
                .metrics
                .get(&key)
                .map(|a| (name, *a))
                .ok_or_else(|| anyhow!("manifest has no metric {key}"))
        })
        .collect()
}
