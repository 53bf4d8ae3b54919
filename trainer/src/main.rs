//! The `mvsa-trainer` command: train, evaluate and export MVSA-Net.

use std::process::ExitCode;

use clap::Parser as _;
use mvsa_trainer::cli::{Cli, run};

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .init();
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", mvsa_domain::error_chain(e.as_ref()));
            ExitCode::FAILURE
        }
    }
}
