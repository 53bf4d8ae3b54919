//! `mvsa get`: zenoh's `z_get` for MVSA's queryables (zenoh's example tools are not published).

use std::time::Duration;

use anyhow::{Context, Result, anyhow};
use mvsa_transport::ZenohArgs;
use zenoh::query::QueryTarget;

/// Flags of `mvsa get`, spelled as z_get spells them.
#[derive(Debug, Clone, clap::Args)]
pub struct GetArgs {
    /// The selector, e.g. `mvsa/trajectory?since=0;limit=10;format=mdp`.
    #[arg(short = 's', long = "selector", default_value = "mvsa/status")]
    pub selector: String,
    /// An optional payload to send with the query.
    #[arg(short = 'p', long = "payload")]
    pub payload: Option<String>,
    /// The target queryables of the query.
    #[arg(
        short = 't',
        long = "target",
        value_enum,
        default_value = "best-matching"
    )]
    pub target: Target,
    /// The query timeout in milliseconds.
    #[arg(short = 'o', long = "timeout", default_value_t = 10_000)]
    pub timeout_ms: u64,
    #[command(flatten)]
    pub zenoh: ZenohArgs,
}

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum Target {
    BestMatching,
    All,
    AllComplete,
}

/// Sends the query and prints each reply as z_get does; fails if no reply came.
pub async fn run(args: GetArgs) -> Result<()> {
    let config = args.zenoh.to_config()?;
    let session = zenoh::open(config)
        .await
        .map_err(|e| anyhow!("zenoh: {e}"))?;
    let target = match args.target {
        Target::BestMatching => QueryTarget::BestMatching,
        Target::All => QueryTarget::All,
        Target::AllComplete => QueryTarget::AllComplete,
    };
    let mut query = session
        .get(args.selector.as_str())
        .target(target)
        .timeout(Duration::from_millis(args.timeout_ms));
    if let Some(payload) = &args.payload {
        query = query.payload(payload.as_str());
    }
    let replies = query
        .await
        .map_err(|e| anyhow!("query {}: {e}", args.selector))?;
    let mut got = 0usize;
    while let Ok(reply) = replies.recv_async().await {
        got += 1;
        match reply.result() {
            Ok(sample) => {
                let payload = sample.payload().try_to_string().map_or_else(
                    |_| format!("<{} bytes of binary>", sample.payload().len()),
                    |s| s.into_owned(),
                );
                println!(">> Received ('{}': '{}')", sample.key_expr(), payload);
            }
            Err(err) => {
                let payload = err
                    .payload()
                    .try_to_string()
                    .map_or_else(|_| "<binary>".to_owned(), |s| s.into_owned());
                println!(">> Received (ERROR: '{payload}')");
            }
        }
    }
    session.close().await.map_err(|e| anyhow!("zenoh: {e}"))?;
    if got == 0 {
        return Err(anyhow!(
            "no reply to {} within {} ms",
            args.selector,
            args.timeout_ms
        ))
        .context("is the fusion server running and reachable (-e tcp/<host>:7447)?");
    }
    Ok(())
}
