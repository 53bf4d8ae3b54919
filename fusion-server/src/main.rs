//! `fusion-server`: see `fusion-server --help` and the crate README.

use std::process::ExitCode;

use clap::Parser;
use mvsa_fusion_server::args::Args;

#[tokio::main]
async fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| "info,zenoh=warn".into()),
        )
        .init();
    let args = Args::parse();
    let result = async {
        let config = args.to_config()?;
        mvsa_fusion_server::run(config, shutdown()).await
    }
    .await;
    match result {
        Ok(summary) => {
            tracing::info!(
                steps = summary.steps,
                stored = summary.stored,
                sets = summary.sync.sets,
                partial = summary.sync.partial_sets,
                rejected = ?summary.rejected,
                "fusion server stopped"
            );
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("error: {}", mvsa_domain::error_chain(e.as_ref()));
            ExitCode::FAILURE
        }
    }
}

/// SIGINT or SIGTERM.
async fn shutdown() {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{SignalKind, signal};
        match signal(SignalKind::terminate()) {
            Ok(mut term) => {
                tokio::select! {
                    _ = tokio::signal::ctrl_c() => {}
                    _ = term.recv() => {}
                }
            }
            Err(_) => {
                let _ = tokio::signal::ctrl_c().await;
            }
        }
    }
    #[cfg(not(unix))]
    {
        let _ = tokio::signal::ctrl_c().await;
    }
}
