//! The `mvsa-sim` command: generate simulated datasets, preview them as contact sheets, print their statistics.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context as _;
use clap::{Parser, Subcommand};
use mvsa_domain::{Dataset, RgbFormat};
use mvsa_sim::generate::{self, GenerateConfig};
use mvsa_sim::preview::{self, PreviewConfig};
use mvsa_sim::{Degradation, World, WorldParams};

#[derive(Debug, Parser)]
#[command(
    name = "mvsa-sim",
    version,
    about = "Simulated multi-camera RGB-D worlds for MVSA"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Generate a dataset.
    Generate(GenerateArgs),
    /// Write a PNG contact sheet of one episode (rows = time, columns = views).
    Preview(PreviewArgs),
    /// Print per-view occlusion / out-of-view and blemish-visibility fractions.
    Stats {
        #[arg(long)]
        dataset: PathBuf,
    },
}

#[derive(Debug, clap::Args)]
struct GenerateArgs {
    /// Built-in domain (onion_sorting, patrol) or a domain spec file.
    #[arg(long)]
    domain: String,
    #[arg(long, default_value_t = 1)]
    episodes: u64,
    /// World episode index of the first episode.
    #[arg(long, default_value_t = 0)]
    first_episode: u64,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Camera resolution.
    #[arg(long, default_value_t = 160)]
    width: u32,
    #[arg(long, default_value_t = 96)]
    height: u32,
    /// Fraction of time each view of the task is blocked (default: domain's, onion 0.22, patrol 0.1).
    #[arg(long)]
    occlusion_rate: Option<f64>,
    /// Episode length in seconds (default: domain's, onion 40, patrol 60).
    #[arg(long)]
    episode_s: Option<f64>,
    /// CAMERA:KIND[=VALUE]@TIME, repeatable; KIND: noise, overexpose, dead, drop, jitter, freeze;
    /// TIME world time (5s, 500ms) or +OFFSET into every episode.
    #[arg(long = "degrade")]
    degrade: Vec<String>,
    /// Exact images: no sensor noise, no depth noise, no holes.
    #[arg(long)]
    clean: bool,
    /// Store RGB as JPEG instead of PNG.
    #[arg(long)]
    jpeg: bool,
    #[arg(long, default_value_t = 2)]
    threads: usize,
    #[arg(long)]
    out: PathBuf,
}

#[derive(Debug, clap::Args)]
struct PreviewArgs {
    #[arg(long)]
    dataset: PathBuf,
    #[arg(long, default_value_t = 0)]
    episode: usize,
    #[arg(long, default_value_t = 8)]
    rows: usize,
    /// Leave out the depth images.
    #[arg(long)]
    no_depth: bool,
    #[arg(long)]
    out: PathBuf,
}

fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Generate(a) => {
            let degradations = a
                .degrade
                .iter()
                .map(|s| s.parse::<Degradation>())
                .collect::<Result<Vec<_>, _>>()
                .context("bad --degrade")?;
            let mut params = if a.clean {
                WorldParams::clean(a.width, a.height)
            } else {
                WorldParams {
                    width: a.width,
                    height: a.height,
                    ..WorldParams::default()
                }
            };
            params.occlusion_rate = a.occlusion_rate;
            params.episode_s = a.episode_s;
            params.degradations = degradations;
            let world =
                World::from_name(&a.domain, a.seed, params).context("bad world parameters")?;
            let cfg = GenerateConfig {
                episodes: a.episodes,
                first_episode: a.first_episode,
                rgb_format: if a.jpeg {
                    RgbFormat::Jpeg
                } else {
                    RgbFormat::Png
                },
                threads: a.threads,
            };
            let meta = generate::generate(&world, &a.out, &cfg).context("generation failed")?;
            println!(
                "wrote {} episodes of {} ({} cameras) to {}",
                meta.episodes.len(),
                meta.domain,
                meta.cameras.len(),
                a.out.display()
            );
        }
        Command::Preview(a) => {
            let ds = Dataset::open(&a.dataset)?;
            let cfg = PreviewConfig {
                episode: a.episode,
                rows: a.rows,
                depth: !a.no_depth,
                boxes: true,
            };
            preview::contact_sheet(&ds, &a.out, &cfg)?;
            println!("wrote {}", a.out.display());
        }
        Command::Stats { dataset } => {
            let ds = Dataset::open(&dataset)?;
            print!("{}", generate::stats(&ds));
        }
    }
    Ok(())
}

fn main() -> ExitCode {
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", mvsa_domain::error_chain(e.as_ref()));
            ExitCode::FAILURE
        }
    }
}
