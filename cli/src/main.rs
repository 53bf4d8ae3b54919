//! `mvsa`: the end-to-end demo, the recorder and a z_get for MVSA's queryables.

use std::process::ExitCode;

use clap::Parser;
use mvsa_cli::{demo, get, health, record, verify_store};

#[derive(Debug, Parser)]
#[command(
    name = "mvsa",
    version,
    about = "MVSA: multi-view state-action recognition over Zenoh"
)]
enum Command {
    /// Run the whole pipeline on a simulated world, in one process.
    Demo(demo::DemoArgs),
    /// Record every camera of a domain into a dataset with an empty labels template.
    Record(record::RecordArgs),
    /// Query a key expression and print the replies, like zenoh's z_get.
    Get(get::GetArgs),
    /// Check that a router, cameras or queryables answer (exit 0/1): a container healthcheck.
    Health(health::HealthArgs),
    /// Check a fusion server's step store offline, reading only: exit 0 sound, 1 a fault found
    /// (steps lost or hidden), 2 no store to read (or one of a format this build does not read).
    VerifyStore(verify_store::VerifyStoreArgs),
}

#[tokio::main]
async fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "warn".into()),
        )
        .init();
    let result = match Command::parse() {
        Command::VerifyStore(args) => {
            return match verify_store::run(&args) {
                Ok(true) => ExitCode::SUCCESS,
                Ok(false) => ExitCode::from(1),
                Err(e) => {
                    eprintln!("error: {}", mvsa_domain::error_chain(e.as_ref()));
                    ExitCode::from(2)
                }
            };
        }
        Command::Demo(args) => demo::run(args).await,
        Command::Get(args) => get::run(args).await,
        Command::Health(args) => health::run(args).await,
        Command::Record(args) => record::run(args, async {
            let _ = tokio::signal::ctrl_c().await;
        })
        .await
        .map(|s| {
            let mut line = format!(
                "recorded {} steps ({} partial); frames {:?}; rejected {:?}; thinned {:?}",
                s.steps, s.partial_steps, s.frames, s.rejected, s.thinned,
            );
            if !s.frozen.is_empty() {
                line += &format!("; frozen, not recorded {:?}", s.frozen);
            }
            if !s.clock_suspects.is_empty() {
                line += &format!(
                    "; clock off (ms) {:?}, host clocks as queried (ms) {:?}",
                    s.clock_suspects, s.clock_offsets_ms
                );
            }
            if !s.clock_left_out.is_empty() {
                line += &format!(
                    "; left out for a time, stamps ahead of the other cameras' {:?}",
                    s.clock_left_out
                );
            }
            if !s.clock_unanswered.is_empty() {
                line += &format!(
                    "; host clocks not checked, clock queries unanswered in a row {:?}",
                    s.clock_unanswered
                );
            }
            println!("{line}");
        }),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", mvsa_domain::error_chain(e.as_ref()));
            ExitCode::FAILURE
        }
    }
}
