//! `mvsa`: the end-to-end demo and a z_get for MVSA's queryables.

mod demo;
mod get;

use std::process::ExitCode;

use clap::Parser;

#[derive(Debug, Parser)]
#[command(name = "mvsa", version, about = "MVSA: multi-view state-action recognition over Zenoh")]
enum Command {
    /// Run the whole pipeline on a simulated world, in one process.
    Demo(demo::DemoArgs),
    /// Query a key expression and print the replies, like zenoh's z_get.
    Get(get::GetArgs),
}

#[tokio::main]
async fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "warn".into()),
        )
        .init();
    let result = match Command::parse() {
        Command::Demo(args) => demo::run(args).await,
        Command::Get(args) => get::run(args).await,
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
