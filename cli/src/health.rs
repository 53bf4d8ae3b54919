//! `mvsa health`: a container healthcheck (images built `FROM scratch` have no shell, so the
//! check is a binary). It opens a Zenoh session and checks that a router is connected, that the
//! named cameras' liveliness tokens are declared and that the named queryables answer; exit 0
//! when every check passes, 1 otherwise.

use std::time::Duration;

use anyhow::{Context, Result, anyhow, bail};
use mvsa_proto::CameraId;
use mvsa_proto::keys::CamPrefix;
use mvsa_transport::{Mode, ZenohArgs};
use zenoh::Session;

/// Flags of `mvsa health`.
#[derive(Debug, Clone, clap::Args)]
pub struct HealthArgs {
    /// A camera whose liveliness token `<cams>/<camera>/alive` must be declared (repeatable).
    #[arg(long = "camera", value_name = "ID")]
    pub cameras: Vec<String>,
    /// A selector that must get at least one successful reply, e.g. `mvsa/status` (repeatable).
    #[arg(short = 'q', long = "query", value_name = "SELECTOR")]
    pub queries: Vec<String>,
    /// Key prefix cameras publish under.
    #[arg(long, default_value = "cams")]
    pub cams_prefix: String,
    /// Bound on the whole check, session opening included, in milliseconds.
    #[arg(short = 'o', long = "timeout", default_value_t = 3_000)]
    pub timeout_ms: u64,
    /// The Zenoh flags; the mode defaults to client here, so the check opens in milliseconds.
    #[command(flatten)]
    pub zenoh: ZenohArgs,
}

/// Runs every check of `args`, printing one line per check that passed.
pub async fn run(mut args: HealthArgs) -> Result<()> {
    let prefix = CamPrefix::new(&args.cams_prefix).context("--cams-prefix")?;
    let tokens = args
        .cameras
        .iter()
        .map(|c| {
            CameraId::new(c)
                .map(|id| prefix.liveliness(&id))
                .with_context(|| format!("--camera {c}"))
        })
        .collect::<Result<Vec<_>>>()?;
    if args.zenoh.mode.is_none() {
        args.zenoh.mode = Some(Mode::Client);
    }
    let config = args.zenoh.to_config()?;
    let timeout = Duration::from_millis(args.timeout_ms);
    let deadline = tokio::time::Instant::now() + timeout;
    let session = tokio::time::timeout_at(deadline, zenoh::open(config))
        .await
        .map_err(|_| anyhow!("no zenoh session within {} ms", args.timeout_ms))?
        .map_err(|e| anyhow!("zenoh: {e}"))?;
    let outcome =
        tokio::time::timeout_at(deadline, checks(&session, &tokens, &args.queries, timeout))
            .await
            .unwrap_or_else(|_| Err(anyhow!("checks not done within {} ms", args.timeout_ms)));
    // The verdict is already known; a failed close changes nothing about it.
    let _ = session.close().await;
    outcome
}

async fn checks(
    session: &Session,
    tokens: &[String],
    queries: &[String],
    timeout: Duration,
) -> Result<()> {
    let routers = session.info().routers_zid().await.count();
    let peers = session.info().peers_zid().await.count();
    if routers + peers == 0 {
        bail!("not connected to any zenoh router or peer; check -e tcp/<router>:7447");
    }
    println!("ok: connected to {routers} router(s) and {peers} peer(s)");
    for token in tokens {
        let replies = session
            .liveliness()
            .get(token.as_str())
            .timeout(timeout)
            .await
            .map_err(|e| anyhow!("liveliness query {token}: {e}"))?;
        let mut alive = false;
        while let Ok(reply) = replies.recv_async().await {
            alive |= reply.result().is_ok();
        }
        if !alive {
            bail!("liveliness token {token} is not declared");
        }
        println!("ok: {token} alive");
    }
    for selector in queries {
        let replies = session
            .get(selector.as_str())
            .timeout(timeout)
            .await
            .map_err(|e| anyhow!("query {selector}: {e}"))?;
        let mut ok = 0usize;
        let mut errors = 0usize;
        while let Ok(reply) = replies.recv_async().await {
            match reply.result() {
                Ok(_) => ok += 1,
                Err(_) => errors += 1,
            }
        }
        if ok == 0 {
            bail!("no successful reply to {selector} ({errors} error replies)");
        }
        println!("ok: {selector} answered");
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use mvsa_tests::{TestRouter, close_session};
    use zenoh::Wait as _;

    use super::*;

    fn args(router: &TestRouter, cameras: &[&str], queries: &[&str]) -> HealthArgs {
        HealthArgs {
            cameras: cameras.iter().map(|c| (*c).to_owned()).collect(),
            queries: queries.iter().map(|q| (*q).to_owned()).collect(),
            cams_prefix: "cams".to_owned(),
            timeout_ms: 2_000,
            zenoh: router.client_args(),
        }
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn passes_only_while_the_token_and_the_queryable_are_there() -> Result<()> {
        let router = TestRouter::start().await?;
        run(args(&router, &[], &[])).await?;
        assert!(run(args(&router, &["front"], &[])).await.is_err());
        assert!(run(args(&router, &[], &["mvsa/status"])).await.is_err());

        let host = router.client().await?;
        let token = host
            .liveliness()
            .declare_token("cams/front/alive")
            .await
            .map_err(|e| anyhow!("{e}"))?;
        let queryable = host
            .declare_queryable("mvsa/status")
            .callback(|query| {
                let _ = query.reply("mvsa/status", "{}").wait();
            })
            .await
            .map_err(|e| anyhow!("{e}"))?;
        // The token and the queryable reach the router asynchronously: allow them a moment.
        mvsa_tests::eventually_async(
            std::time::Duration::from_secs(10),
            "health passes once the token and the queryable are there",
            || async { run(args(&router, &["front"], &["mvsa/status"])).await.ok() },
        )
        .await?;
        assert!(run(args(&router, &["front", "side"], &[])).await.is_err());
        assert!(run(args(&router, &["not/an/id"], &[])).await.is_err());

        drop(token);
        queryable.undeclare().await.map_err(|e| anyhow!("{e}"))?;
        close_session(host).await?;
        router.close().await
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 1)]
    async fn fails_without_a_router() {
        let mut args = HealthArgs {
            cameras: Vec::new(),
            queries: Vec::new(),
            cams_prefix: "cams".to_owned(),
            timeout_ms: 2_000,
            zenoh: ZenohArgs::client_of(&["tcp/127.0.0.1:1".to_owned()]),
        };
        assert!(run(args.clone()).await.is_err());
        args.cams_prefix = "bad prefix".to_owned();
        assert!(run(args).await.is_err());
    }
}
