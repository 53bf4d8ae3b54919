//! The `mvsa-trainer` command line: arguments and what each subcommand does.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::Context as _;
use burn::module::Module;
use burn::tensor::Device;
use clap::{Parser, Subcommand};
use mvsa_domain::{Dataset, DomainSpec};
use mvsa_model::health::HealthLimits;
use mvsa_model::manifest::{TrainingInfo, Variant};

use crate::data;
use crate::export::{ExportInfo, export_model_dir};
use crate::nets::NetConfig;
use crate::train::{self, Degrade, TrainConfig};
use crate::variants::{Setup, parse_variant, setup};

#[derive(Debug, Parser)]
#[command(
    name = "mvsa-trainer",
    version,
    about = "Train, evaluate and export MVSA-Net"
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Train one variant on a dataset, score it on held-out episodes, export a model directory.
    Train(TrainArgs),
    /// Cross-validate MVSA-Net, baselines and ablations by episode; write report.md/.json.
    /// Resumable: finished (variant, fold) results under `<out>/results` are reused.
    Evaluate(EvaluateArgs),
    /// Export a checkpoint written by `train --checkpoint` to a model directory.
    Export(ExportArgs),
    /// Score a checkpoint written by `train --checkpoint` on a dataset's held-out episodes:
    /// clean, then with one view degraded at a time (the report's robustness conditions), with
    /// the gated experts' own accuracies and gating weights. Prints JSON.
    Score(ScoreArgs),
    /// Train the object detector on the dataset's ground-truth boxes, export `<out>/detector.onnx`
    /// (YOLOv8 layout), score mAP@0.5 per class on held-out episodes, write `<out>/detector.json`.
    Detector(DetectorArgs),
    /// Measure each expert's reference colour on the dataset's labelled boxes and write it into
    /// a detector card as its recommended tracker configuration (the appearance rule).
    ExpertColours(ExpertColoursArgs),
    /// Onion status from the detector by the paper's rules against the ground truth and beside
    /// the classifier head's held-out accuracy; writes `<out>/status_rules.json` and .md.
    OnionStatus(OnionStatusArgs),
}

#[derive(Debug, clap::Args)]
pub struct ExpertColoursArgs {
    /// Built-in domain (patrol) or a domain spec file.
    #[arg(long)]
    pub domain: String,
    /// Dataset directory (as written by `mvsa-sim generate`).
    #[arg(long)]
    pub data: PathBuf,
    /// Detector directory whose detector.json gets the colours.
    #[arg(long)]
    pub detector: PathBuf,
    /// Measure on every episode but every K-th (1-based), scored on those; 0 uses all.
    #[arg(long, default_value_t = 5)]
    pub holdout_every: usize,
}

#[derive(Debug, clap::Args)]
pub struct OnionStatusArgs {
    /// Onion-sorting dataset directory (as written by `mvsa-sim generate`).
    #[arg(long)]
    pub data: PathBuf,
    /// Detector directory (detector.onnx, detector.json).
    #[arg(long)]
    pub detector: PathBuf,
    /// MVSA-Net model directory whose manifest holds the status head's `test/status`.
    #[arg(long)]
    pub models: PathBuf,
    /// Report directory (status_rules.json, status_rules.md).
    #[arg(long)]
    pub out: PathBuf,
    /// Comma-separated episode ids (default: the detector card's held-out episodes, else every
    /// 5th).
    #[arg(long, value_delimiter = ',')]
    pub episodes: Option<Vec<String>>,
    /// JSON `OnionStatusConfig` for the rules (default: the simulated cameras' conveyor ends;
    /// class indices always come from the detector card).
    #[arg(long)]
    pub config: Option<PathBuf>,
}

#[derive(Debug, clap::Args)]
pub struct DetectorArgs {
    /// Built-in domain (onion_sorting, patrol) or a domain spec file.
    #[arg(long)]
    pub domain: String,
    /// Dataset directory (as written by `mvsa-sim generate`).
    #[arg(long)]
    pub data: PathBuf,
    /// Output directory (detector.onnx, detector.json).
    #[arg(long)]
    pub out: PathBuf,
    /// Adam steps.
    #[arg(long, default_value_t = crate::detector::train::DEFAULT_STEPS, value_parser = parse_count)]
    pub steps: usize,
    /// Images per step.
    #[arg(long, default_value_t = crate::detector::train::DEFAULT_BATCH, value_parser = parse_count)]
    pub batch: usize,
    /// Peak learning rate (cosine decay to 5 % of it).
    #[arg(long, default_value_t = crate::detector::train::DEFAULT_LEARNING_RATE,
          value_parser = parse_rate)]
    pub learning_rate: f64,
    #[arg(long, default_value_t = 1e-4, value_parser = parse_weight::<f64>)]
    pub weight_decay: f64,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Hold out every K-th episode (1-based K-th, 2K-th, ...) for scoring; 0 holds out none.
    #[arg(long, default_value_t = 5)]
    pub holdout_every: usize,
    /// Comma-separated classes in output order (default: the domain's built-in list).
    #[arg(long, value_delimiter = ',')]
    pub classes: Option<Vec<String>>,
    /// Network input WIDTHxHEIGHT, multiples of 8 (default: the first camera's size rounded up).
    #[arg(long, value_parser = parse_size)]
    pub input: Option<[usize; 2]>,
    /// Hide the progress bar even on a terminal.
    #[arg(long)]
    pub quiet: bool,
}

fn parse_size(s: &str) -> Result<[usize; 2], String> {
    let (w, h) = s
        .split_once('x')
        .ok_or_else(|| format!("{s:?} is not WIDTHxHEIGHT"))?;
    let num = |v: &str| {
        v.trim()
            .parse::<usize>()
            .map_err(|e| format!("{s:?} is not WIDTHxHEIGHT: {e}"))
    };
    Ok([num(w)?, num(h)?])
}

#[derive(Debug, clap::Args)]
pub struct ExportArgs {
    /// Built-in domain (onion_sorting, patrol) or a domain spec file.
    #[arg(long)]
    pub domain: String,
    /// Checkpoint path (without extension: `<path>.bpk` and `<path>.json` are read).
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// Model directory to write.
    #[arg(long)]
    pub out: PathBuf,
    /// Fixed batch size of the exported graphs.
    #[arg(long, default_value_t = 1, value_parser = parse_count)]
    pub batch: usize,
}

#[derive(Debug, clap::Args)]
pub struct EvaluateArgs {
    /// Built-in domain (onion_sorting, patrol) or a domain spec file.
    #[arg(long)]
    pub domain: String,
    /// Dataset directory (as written by `mvsa-sim generate`).
    #[arg(long)]
    pub data: PathBuf,
    /// Report directory.
    #[arg(long)]
    pub out: PathBuf,
    /// Cross-validation folds (at least 2; the dataset needs at least as many episodes).
    #[arg(long, default_value_t = 5, value_parser = parse_folds)]
    pub folds: usize,
    /// Comma-separated variants; `all` = mvsa, every single view, no_gating, no_depth,
    /// no_state_action.
    #[arg(long, default_value = "all")]
    pub variants: String,
    #[command(flatten)]
    pub training: TrainingFlags,
    /// Skip the robustness study.
    #[arg(long)]
    pub no_robustness: bool,
    /// Folds trained at once, one thread each (at least 1).
    #[arg(long, default_value_t = 2, value_parser = parse_count)]
    pub jobs: usize,
    #[arg(long)]
    pub quiet: bool,
}

#[derive(Debug, clap::Args)]
pub struct ScoreArgs {
    /// Built-in domain (onion_sorting, patrol) or a domain spec file.
    #[arg(long)]
    pub domain: String,
    /// Checkpoint path as given to `train --checkpoint` (without .bpk/.json).
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// Dataset directory (as written by `mvsa-sim generate`).
    #[arg(long)]
    pub data: PathBuf,
    /// Score every K-th episode (1-based), the ones `train --holdout-every K` held out; 1
    /// scores every episode.
    #[arg(long, default_value_t = 5)]
    pub holdout_every: usize,
    /// Clean only, no degraded view.
    #[arg(long)]
    pub no_robustness: bool,
    /// Degrade each view in turn with these instead of the report's conditions (repeatable):
    /// `noise:SIGMA`, `exposure:OFFSET,GAIN` (RGB through `min(1, OFFSET + GAIN x)`),
    /// `overexpose` (`exposure:0.4,2`) or `dead`. Results are keyed `view:SPEC`.
    #[arg(long = "degrade", value_name = "SPEC", value_parser = parse_degrade)]
    pub degrade: Vec<(String, Degrade)>,
    /// Diagnosis: before scoring, re-estimate the batch norms' running statistics on the
    /// episodes not scored (the training episodes), as `train --recalibrate-bn` does.
    #[arg(long)]
    pub recalibrate_bn: bool,
    /// With --recalibrate-bn: this many passes instead of the checkpoint's training's.
    #[arg(long, requires = "recalibrate_bn", value_parser = clap::value_parser!(u16).range(1..))]
    pub bn_passes: Option<u16>,
    /// Multi-expert domains: mask with this detector, as in training (see `train --detector`).
    #[arg(long)]
    pub detector: Option<PathBuf>,
    #[arg(long, default_value = mvsa_model::experts::DEFAULT_EXPERT_CLASS, requires = "detector")]
    pub expert_class: String,
    /// Experimental: how the gating logits weight the views. `softmax` is what exported models
    /// and the fusion server use; `probability` weighs each view by the probability the
    /// correctness-trained gate gives it of being right (sigmoid of its logit) instead of by
    /// the odds; `temperature:T` is the softmax of the logits over T; `uniform` averages the
    /// present experts equally (a diagnosis).
    #[arg(long, default_value = "softmax", value_parser = parse_gate_rule)]
    pub gate_rule: mvsa_model::decision::GateRule,
    /// The view-health check's saturation test, as the fusion server's flag of the same name: a
    /// frame with more than this fraction of its pixels clipped to white is an absent view; 1
    /// turns the test off.
    #[arg(long, default_value_t = HealthLimits::default().max_saturated_fraction,
          value_parser = mvsa_model::health::parse_limit)]
    pub max_saturated_fraction: f32,
    /// The view-health check's flatness test, as the fusion server's flag of the same name: a
    /// frame whose RGB standard deviation (0..1 units) is below this is an absent view; 0 turns
    /// the test off.
    #[arg(long, default_value_t = HealthLimits::default().min_rgb_std,
          value_parser = mvsa_model::health::parse_limit)]
    pub min_rgb_std: f32,
    /// Also write every scored sample's outcome here, one JSON line per condition and sample:
    /// `condition` (`clean` or `view:SPEC`), `episode`, `step`, the views `present` in the
    /// decision, the `truth` and `predicted` class of each head and its fused class
    /// probabilities `probs`, in the spec's class order (null: no view at all).
    #[arg(long, value_name = "PATH")]
    pub samples: Option<PathBuf>,
}

fn parse_gate_rule(s: &str) -> Result<mvsa_model::decision::GateRule, String> {
    s.parse()
}

#[derive(Debug, clap::Args)]
pub struct TrainArgs {
    /// Built-in domain (onion_sorting, patrol) or a domain spec file.
    #[arg(long)]
    pub domain: String,
    /// Dataset directory (as written by `mvsa-sim generate`).
    #[arg(long)]
    pub data: PathBuf,
    /// Model directory to write.
    #[arg(long)]
    pub out: PathBuf,
    /// mvsa, no_gating, no_depth, no_state_action or `single_view:<view>`.
    #[arg(long, default_value = "mvsa")]
    pub variant: String,
    #[command(flatten)]
    pub training: TrainingFlags,
    /// Hold out every K-th episode (1-based K-th, 2K-th, ...) for scoring; 0 holds out none.
    #[arg(long, default_value_t = 5)]
    pub holdout_every: usize,
    /// Fixed batch size of the exported graphs.
    #[arg(long, default_value_t = 1)]
    pub export_batch: usize,
    /// Also save the trained weights here (`<path>.bpk` + `<path>.json`), for `export`.
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// Hide the progress bar even on a terminal.
    #[arg(long)]
    pub quiet: bool,
}

/// The training flags `train` and `evaluate` share.
#[derive(Debug, clap::Args)]
pub struct TrainingFlags {
    #[arg(long, default_value_t = train::DEFAULT_STEPS, value_parser = parse_count)]
    pub steps: usize,
    #[arg(long, default_value_t = train::DEFAULT_RUNS_PER_STEP, value_parser = parse_count)]
    pub runs_per_step: usize,
    #[arg(long, default_value_t = train::DEFAULT_SAMPLES_PER_RUN, value_parser = parse_count)]
    pub samples_per_run: usize,
    #[arg(long, default_value_t = train::DEFAULT_LEARNING_RATE, value_parser = parse_rate)]
    pub learning_rate: f64,
    #[arg(long, default_value_t = 1e-4, value_parser = parse_weight::<f64>)]
    pub weight_decay: f64,
    /// Probability of dropping each view of a training sample (at least one view stays).
    #[arg(long, default_value_t = 0.25, value_parser = parse_probability)]
    pub view_dropout: f64,
    #[arg(long, default_value_t = 0.3, value_parser = parse_weight::<f32>)]
    pub aux_weight: f32,
    /// Probability that a training run has one view degraded (noise or exposure).
    #[arg(long, default_value_t = train::DEFAULT_DEGRADE_PROB, value_parser = parse_probability)]
    pub degrade_prob: f64,
    /// Experimental, not exportable: one state gating head per state variable (gated
    /// variants) instead of one shared by every variable. `train` then needs `--checkpoint`
    /// (for `score`) and writes no model directory.
    #[arg(long)]
    pub per_variable_gating: bool,
    /// The state features also hold per-channel statistics of the frame (mean, deviation,
    /// neighbour difference), so classifiers and gating see exposure and noise. On by default;
    /// `--quality-features false` turns it off.
    #[arg(long, default_value_t = true, num_args = 0..=1, default_missing_value = "true",
          action = clap::ArgAction::Set)]
    pub quality_features: bool,
    /// Experimental: the first state convolution's stride (default: 1 below 48 input rows, 2
    /// below 180, 3 above). Stride 1 at 60x100 keeps a far robot several cells wide past the
    /// first pool, at about three times the state branch's cost.
    #[arg(long, value_parser = clap::value_parser!(u8).range(1..=4))]
    pub state_conv1_stride: Option<u8>,
    /// Experimental: batch norm after each of the state convolutions 1-4 too, not only after
    /// conv 5 (the paper's).
    #[arg(long)]
    pub state_bn_every_conv: bool,
    /// Experimental (gated variants): the fused loss trains only the gates; each view's
    /// classifier learns from its own loss at full weight (replaces --aux-weight).
    #[arg(long)]
    pub independent_experts: bool,
    /// Gated variants: train each gating output as the probability that its view's expert is
    /// right (binary cross-entropy), not through the fused loss; the experts learn from their
    /// own loss alone, as with --independent-experts. On by default; `--correctness-gate false`
    /// trains the gates through the fused loss.
    #[arg(long, default_value_t = true, num_args = 0..=1, default_missing_value = "true",
          action = clap::ArgAction::Set)]
    pub correctness_gate: bool,
    /// Experimental (with --degrade-prob): a view degraded in a training run trains only the
    /// gate there, not its expert.
    #[arg(long)]
    pub clean_experts: bool,
    /// Experimental (gated variants): a view that view dropout takes away from a training
    /// sample still trains its own expert; dropout acts on the gate and the fused output only.
    #[arg(long)]
    pub experts_see_dropped_views: bool,
    /// Experimental (with the correctness gate): this fraction of the training episodes' 6 s
    /// blocks trains only the gates and the rest only the experts, so the gates learn how often
    /// each expert is right on frames it has not fitted.
    #[arg(long, default_value_t = 0.0, value_parser = parse_fraction_below_one)]
    pub gate_holdout: f64,
    /// After training, re-estimate the batch norms' running statistics on clean training
    /// windows (the statistics evaluation and serving use). On by default;
    /// `--recalibrate-bn false` keeps the running averages of the training batches.
    #[arg(long, default_value_t = true, num_args = 0..=1, default_missing_value = "true",
          action = clap::ArgAction::Set)]
    pub recalibrate_bn: bool,
    /// The learning rate decays along a cosine from --learning-rate to 5 % of it by the last
    /// step. On by default; `--cosine-lr false` keeps it constant.
    #[arg(long, default_value_t = true, num_args = 0..=1, default_missing_value = "true",
          action = clap::ArgAction::Set)]
    pub cosine_lr: bool,
    /// Per step, this many more frames per view, from places where the view delivered a
    /// frame, train that view's own state classifier alone (the experts with gating, a
    /// single-view network's classifier). 0: none.
    #[arg(long, default_value_t = train::DEFAULT_STATE_EXTRA_SAMPLES)]
    pub state_extra_samples: usize,
    /// The largest noise sigma of training's degradations (the view degraded in a fraction
    /// --degrade-prob of the runs gets noise of sigma from 0.03 up to this).
    #[arg(long, value_parser = parse_noise_sigma_max,
          default_value_t = train::DEFAULT_NOISE_SIGMA_MAX)]
    pub noise_sigma_max: f32,
    /// Passes of the batch-norm re-estimate after training (each over 32 clean windows).
    #[arg(long, default_value_t = train::DEFAULT_BN_PASSES as u16,
          value_parser = clap::value_parser!(u16).range(1..))]
    pub bn_passes: u16,
    /// Training seed (`evaluate`: fold k trains with seed + k).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Depth beyond this many metres is clipped.
    #[arg(long, default_value_t = 4.0, value_parser = parse_metres)]
    pub depth_clip_m: f32,
    /// Multi-expert domains: mask each expert with this detector (a directory with
    /// detector.onnx and detector.json) and one tracker per view, as the fusion server does,
    /// instead of the simulator's ground-truth boxes.
    #[arg(long)]
    pub detector: Option<PathBuf>,
    /// The detector class of an expert (with --detector).
    #[arg(long, default_value = mvsa_model::experts::DEFAULT_EXPERT_CLASS, requires = "detector")]
    pub expert_class: String,
}

impl TrainingFlags {
    pub fn config(&self) -> TrainConfig {
        TrainConfig {
            steps: self.steps,
            runs_per_step: self.runs_per_step,
            samples_per_run: self.samples_per_run,
            learning_rate: self.learning_rate,
            weight_decay: self.weight_decay,
            view_dropout: self.view_dropout,
            aux_weight: self.aux_weight,
            degrade_prob: self.degrade_prob,
            per_variable_gating: self.per_variable_gating,
            quality_features: self.quality_features,
            state_conv1_stride: self.state_conv1_stride.map(usize::from),
            state_bn_every_conv: self.state_bn_every_conv,
            independent_experts: self.independent_experts,
            correctness_gate: self.correctness_gate,
            clean_experts: self.clean_experts,
            experts_see_dropped_views: self.experts_see_dropped_views,
            gate_holdout: self.gate_holdout,
            recalibrate_bn: self.recalibrate_bn,
            cosine_lr: self.cosine_lr,
            state_extra_samples: self.state_extra_samples,
            noise_sigma_max: Some(self.noise_sigma_max),
            bn_passes: Some(usize::from(self.bn_passes)),
            seed: self.seed,
        }
    }

    pub fn masking(&self) -> data::Masking {
        masking_with(self.detector.as_ref(), &self.expert_class)
    }
}

/// `--detector DIR` (with its `--expert-class`) or, without it, the ground-truth boxes.
fn masking_with(detector: Option<&PathBuf>, expert_class: &str) -> data::Masking {
    match detector {
        Some(dir) => {
            let mut c = mvsa_model::experts::ExpertsConfig::new(dir.clone());
            c.class = expert_class.to_owned();
            data::Masking::Detector(c)
        }
        None => data::Masking::GroundTruth,
    }
}

/// This process's command line, the program named `mvsa-trainer` whatever path started it.
fn command_line() -> String {
    let mut args: Vec<String> = std::env::args().collect();
    if let Some(first) = args.first_mut() {
        *first = "mvsa-trainer".into();
    }
    args.join(" ")
}

/// The dataset's path, generator and size, for reports and manifests.
fn describe(path: &std::path::Path, dataset: &Dataset) -> String {
    let meta = dataset.meta();
    let generator: Vec<String> = meta
        .generator
        .iter()
        .map(|(k, v)| format!("{k}={v}"))
        .collect();
    let camera = meta
        .cameras
        .first()
        .map(|c| format!(", cameras {}x{}", c.width, c.height))
        .unwrap_or_default();
    format!(
        "{} ({}{}{camera}; {} episodes, {} steps)",
        path.display(),
        meta.created_by,
        if generator.is_empty() {
            String::new()
        } else {
            format!(" {}", generator.join(" "))
        },
        dataset.episodes().len(),
        dataset.n_steps(),
    )
}

/// Runs a parsed command line.
pub fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Train(args) => train_command(&args),
        Command::Evaluate(args) => evaluate_command(&args),
        Command::Export(args) => export_command(&args),
        Command::Score(args) => score_command(&args),
        Command::Detector(args) => detector_command(&args),
        Command::OnionStatus(args) => onion_status_command(&args),
        Command::ExpertColours(args) => expert_colours_command(&args),
    }
}

fn onion_status_command(args: &OnionStatusArgs) -> anyhow::Result<()> {
    let dataset = open_dataset(&args.data)?;
    let (rules, rules_source) = match &args.config {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("--config: cannot read {}", path.display()))?;
            let config = serde_json::from_str(&text).with_context(|| {
                format!(
                    "--config: not an onion status configuration: {}",
                    path.display()
                )
            })?;
            (Some(config), path.display().to_string())
        }
        None => (
            None,
            "built-in for the simulated cameras, mvsa_trainer::detector::status::sim_config".into(),
        ),
    };
    let cfg = crate::detector::status::StatusRunConfig {
        episodes: args.episodes.clone(),
        rules,
        rules_source,
        command: command_line(),
        dataset: describe(&args.data, &dataset),
    };
    let _held = crate::lock_output(&args.out)?;
    let report =
        crate::detector::status::run(&dataset, &args.detector, &args.models, &cfg, &args.out)?;
    println!(
        "{}",
        serde_json::to_string_pretty(&serde_json::json!({
            "out": args.out.display().to_string(),
            "episodes": report.episodes,
            "steps": report.scored.steps,
            "rules_accuracy": report.scored.accuracy(),
            "head_accuracy": report.classifier.accuracy,
            "same_steps": report.classifier.same_steps,
        }))?
    );
    Ok(())
}

fn expert_colours_command(args: &ExpertColoursArgs) -> anyhow::Result<()> {
    let spec = DomainSpec::builtin_or_path(&args.domain).context("--domain")?;
    let dataset = open_dataset(&args.data)?;
    anyhow::ensure!(
        dataset.spec().digest() == spec.digest(),
        "the dataset is for domain {:?}, --domain is {:?}",
        dataset.spec().name,
        spec.name
    );
    let n = dataset.episodes().len();
    let (held_out, train): (Vec<usize>, Vec<usize>) =
        (0..n).partition(|&e| args.holdout_every > 0 && (e + 1).is_multiple_of(args.holdout_every));
    let report = crate::detector::identity::measure(&dataset, &spec, &train, &held_out)?;
    crate::detector::identity::write_into_card(&args.detector, &report)?;
    println!("{}", serde_json::to_string_pretty(&report)?);
    Ok(())
}

fn detector_command(args: &DetectorArgs) -> anyhow::Result<()> {
    let spec = DomainSpec::builtin_or_path(&args.domain).context("--domain")?;
    let dataset = open_dataset(&args.data)?;
    let cfg = crate::detector::DetectorRunConfig {
        classes: args.classes.clone(),
        input: args.input,
        train: crate::detector::train::DetTrainConfig {
            steps: args.steps,
            batch: args.batch,
            learning_rate: args.learning_rate,
            weight_decay: args.weight_decay,
            seed: args.seed,
        },
        holdout_every: args.holdout_every,
        progress: !args.quiet,
        command: command_line(),
        dataset: describe(&args.data, &dataset),
    };
    let _held = crate::lock_output(&args.out)?;
    let card = crate::detector::run(&spec, &dataset, &cfg, &args.out)?;
    println!(
        "{}",
        serde_json::to_string_pretty(&serde_json::json!({
            "out": args.out.display().to_string(),
            "classes": card.classes,
            "metrics": card.metrics,
            "train": card.training.stats,
        }))?
    );
    Ok(())
}

/// A checkpoint of `spec`'s domain, refused if it was trained for another spec.
fn load_checkpoint_for(
    spec: &DomainSpec,
    path: &std::path::Path,
) -> anyhow::Result<(crate::nets::MvsaNet, crate::checkpoint::CheckpointMeta)> {
    let (net, meta) = crate::checkpoint::load(path)?;
    anyhow::ensure!(
        meta.spec_digest == spec.digest(),
        "the checkpoint was trained for another domain spec (digest {}, --domain has {})",
        meta.spec_digest,
        spec.digest()
    );
    Ok((net, meta))
}

/// How `score --recalibrate-bn` re-estimates a checkpoint's batch norms: as its training did
/// (with extra state frames in the proportion it drew them, [`train::Recalibration::for_training`]),
/// or over the windows alone for a checkpoint that does not record its training configuration.
fn recalibration_of(meta: &crate::checkpoint::CheckpointMeta) -> train::Recalibration {
    match &meta.train {
        Some(tc) => train::Recalibration::for_training(tc),
        None => {
            tracing::warn!(
                "the checkpoint does not record its training configuration: the batch norms are \
                 re-estimated over the windows alone, without extra state frames"
            );
            train::Recalibration::DEFAULT
        }
    }
}

fn export_command(args: &ExportArgs) -> anyhow::Result<()> {
    let spec = DomainSpec::builtin_or_path(&args.domain).context("--domain")?;
    let (net, meta) = load_checkpoint_for(&spec, &args.checkpoint)?;
    let info = ExportInfo {
        variant: meta.variant.clone(),
        views: meta.views.clone(),
        seed: meta.seed,
        training: meta.training.clone(),
        metrics: meta.metrics.clone(),
        depth_clip_m: meta.depth_clip_m,
        batch: args.batch,
    };
    let model = export_model_dir(&net, &meta.config, &spec, &info, &args.out)?;
    println!("{} {}", model.manifest.model_id, args.out.display());
    Ok(())
}

/// The dataset directory a command was given, or an error naming it.
fn open_dataset(path: &Path) -> anyhow::Result<Dataset> {
    Dataset::open(path).with_context(|| format!("cannot open the dataset: {}", path.display()))
}

/// Every episode of `dataset`, preprocessed for a variant's `setup` and masked by `masking`.
fn load_for(
    dataset: &Dataset,
    spec: &DomainSpec,
    setup: &Setup,
    masking: &data::Masking,
) -> anyhow::Result<data::Loaded> {
    Ok(data::load(
        dataset,
        spec,
        &setup.views,
        &setup.preprocessing,
        masking,
    )?)
}

/// `--steps`, `--runs-per-step`, `--samples-per-run`, `detector --batch`: at least 1 (0 would
/// train nothing and still write a model); `evaluate --jobs` (0 was silently 1).
fn parse_count(text: &str) -> Result<usize, String> {
    match text.parse::<usize>() {
        Ok(0) => Err("must be at least 1".into()),
        Ok(n) => Ok(n),
        Err(_) => Err(format!("{text:?} is not a whole number")),
    }
}

/// `evaluate --folds`: at least 2 (one fold would have no training episodes).
fn parse_folds(text: &str) -> Result<usize, String> {
    match text.parse::<usize>() {
        Ok(n) if n >= 2 => Ok(n),
        Ok(n) => Err(format!("cross-validation needs at least 2 folds, got {n}")),
        Err(_) => Err(format!("{text:?} is not a whole number")),
    }
}

/// A finite number that `ok` accepts; otherwise "must {what}, got X".
fn parse_number<T>(text: &str, ok: fn(f64) -> bool, what: &str) -> Result<T, String>
where
    T: std::str::FromStr + Into<f64> + Copy + std::fmt::Display,
{
    let x: T = text
        .parse()
        .map_err(|_| format!("{text:?} is not a number"))?;
    let v: f64 = x.into();
    if !v.is_finite() {
        Err(format!("must be finite, got {x}"))
    } else if ok(v) {
        Ok(x)
    } else {
        Err(format!("must {what}, got {x}"))
    }
}

/// `--learning-rate`: finite and above 0.
fn parse_rate(text: &str) -> Result<f64, String> {
    parse_number(text, |x| x > 0.0, "be above 0")
}

/// `--weight-decay`, `--aux-weight`: finite and not negative.
fn parse_weight<T>(text: &str) -> Result<T, String>
where
    T: std::str::FromStr + Into<f64> + Copy + std::fmt::Display,
{
    parse_number(text, |x| x >= 0.0, "not be negative")
}

/// `--view-dropout`, `--degrade-prob`: a probability, 0 to 1.
fn parse_probability(text: &str) -> Result<f64, String> {
    parse_number(
        text,
        |x| (0.0..=1.0).contains(&x),
        "be a probability from 0 to 1",
    )
}

/// `--gate-holdout`: a fraction in [0, 1) (1 would leave the experts nothing to learn from).
fn parse_fraction_below_one(text: &str) -> Result<f64, String> {
    parse_number(
        text,
        |x| (0.0..1.0).contains(&x),
        "be at least 0 and below 1",
    )
}

/// `--depth-clip-m`: finite and above 0.
fn parse_metres(text: &str) -> Result<f32, String> {
    parse_number(text, |x| x > 0.0, "be above 0 metres")
}

/// `--noise-sigma-max`: above training's smallest sigma (0.03), at most 1 (inputs are 0..1).
fn parse_noise_sigma_max(text: &str) -> Result<f32, String> {
    match text.parse::<f32>() {
        Ok(x) if x > 0.03 && x <= 1.0 => Ok(x),
        Ok(x) => Err(format!("must be above 0.03 and at most 1, got {x}")),
        Err(_) => Err(format!("{text:?} is not a number")),
    }
}

/// `score --degrade`'s value: the text as given (its results' key) and the degradation.
pub fn parse_degrade(text: &str) -> Result<(String, Degrade), String> {
    let number = |t: &str, what: &str| -> Result<f32, String> {
        let x: f32 = t
            .trim()
            .parse()
            .map_err(|_| format!("{what} {t:?} is not a number"))?;
        if x.is_finite() && x >= 0.0 {
            Ok(x)
        } else {
            Err(format!("{what} must be finite and not negative, got {x}"))
        }
    };
    let (kind, params) = text.split_once(':').unwrap_or((text, ""));
    let degrade = match (kind, params) {
        ("dead", "") => Degrade::Dead,
        ("overexpose", "") => Degrade::Overexpose,
        ("noise", sigma) if !sigma.is_empty() => Degrade::Noise {
            sigma: number(sigma, "noise sigma")?,
        },
        ("exposure", params) => {
            let Some((offset, gain)) = params.split_once(',') else {
                return Err(format!("expected exposure:OFFSET,GAIN, got {text:?}"));
            };
            Degrade::Exposure {
                offset: number(offset, "exposure offset")?,
                gain: number(gain, "exposure gain")?,
            }
        }
        _ => {
            return Err(format!(
                "unknown degradation {text:?}: expected noise:SIGMA, exposure:OFFSET,GAIN, \
                 overexpose or dead"
            ));
        }
    };
    Ok((text.to_string(), degrade))
}

fn score_command(args: &ScoreArgs) -> anyhow::Result<()> {
    let (weights, json) = crate::checkpoint::paths(&args.checkpoint);
    let mut files = vec![json, weights];
    files.extend(args.samples.clone());
    refuse_stdout_into(&files)?;
    println!("{}", serde_json::to_string_pretty(&score(args)?)?);
    Ok(())
}

/// Writes `score --samples`: one JSON line per condition and sample, with class names, to
/// `path` through a temporary file beside it, so that a failed write leaves no partial file.
fn write_samples(
    path: &Path,
    spec: &DomainSpec,
    views: &[String],
    samples: &BTreeMap<String, Vec<train::SampleOutcome>>,
) -> anyhow::Result<()> {
    use std::io::Write as _;
    let classes: Vec<(&str, &[String])> = spec
        .state
        .iter()
        .map(|v| (v.name.as_str(), v.classes.as_slice()))
        .chain(std::iter::once(("action", spec.action.classes.as_slice())))
        .collect();
    // The whole name and a suffix: two runs writing `s_0.3.jsonl` and `s_0.5.jsonl` at once
    // must not share a temporary file.
    let tmp = crate::with_suffix(path, ".partial");
    let mut out = std::io::BufWriter::new(std::fs::File::create(&tmp)?);
    for (condition, outcomes) in samples {
        for o in outcomes {
            let present: Vec<&str> = views
                .iter()
                .zip(&o.present)
                .filter(|(_, p)| **p)
                .map(|(v, _)| v.as_str())
                .collect();
            // Per head: its true and predicted class names and its probabilities.
            let mut truth = serde_json::Map::new();
            let mut predicted = serde_json::Map::new();
            let mut probs = serde_json::Map::new();
            for (h, (head, names)) in classes.iter().enumerate() {
                let name = |c: Option<usize>| serde_json::json!(c.and_then(|c| names.get(c)));
                let p = o.probs.get(h).filter(|p| !p.is_empty());
                truth.insert(head.to_string(), name(o.truth.get(h).copied()));
                predicted.insert(
                    head.to_string(),
                    name(o.predicted.get(h).copied().flatten()),
                );
                probs.insert(head.to_string(), serde_json::json!(p));
            }
            let line = serde_json::json!({
                "condition": condition,
                "episode": o.episode,
                "step": o.step,
                "present": present,
                "truth": truth,
                "predicted": predicted,
                "probs": probs,
            });
            serde_json::to_writer(&mut out, &line)?;
            out.write_all(b"\n")?;
        }
    }
    out.into_inner().map_err(|e| e.into_error())?.sync_all()?;
    std::fs::rename(&tmp, path)?;
    Ok(())
}

/// What `score` prints: the checkpoint's scores on the held-out episodes, clean and under
/// each one-view degradation (`robustness`, keyed `view:kind`), as [`train::Scores`].
pub fn score(args: &ScoreArgs) -> anyhow::Result<serde_json::Value> {
    anyhow::ensure!(args.holdout_every > 0, "--holdout-every must be at least 1");
    let spec = DomainSpec::builtin_or_path(&args.domain).context("--domain")?;
    let (net, meta) = load_checkpoint_for(&spec, &args.checkpoint)?;
    let setup = setup(&spec, &meta.variant, meta.depth_clip_m)?;
    let dataset = open_dataset(&args.data)?;
    let masking = masking_with(args.detector.as_ref(), &args.expert_class);
    let loaded = load_for(&dataset, &spec, &setup, &masking)?;
    let scored = |e: usize| (e + 1).is_multiple_of(args.holdout_every);
    let episodes = loaded.select(scored);
    anyhow::ensure!(
        !episodes.is_empty(),
        "no episode to score: the dataset has {} episodes and --holdout-every is {}",
        dataset.episodes().len(),
        args.holdout_every
    );
    let net = if args.recalibrate_bn {
        let recalibration = recalibration_of(&meta);
        let training = loaded.select(|e| !scored(e));
        let net = net.to_device(&Device::default().autodiff()).train();
        let net = train::recalibrate_batch_norm(
            net,
            &meta.config,
            &loaded,
            &training,
            meta.seed,
            train::Recalibration {
                passes: args.bn_passes.map_or(recalibration.passes, usize::from),
                ..recalibration
            },
        )?;
        net.valid()
    } else {
        net
    };
    // Clean and each view under each degradation, in one pass.
    let kinds: Vec<(String, Degrade)> = if args.no_robustness {
        Vec::new()
    } else if args.degrade.is_empty() {
        crate::cv::DEGRADATIONS
            .iter()
            .map(|(name, kind)| (name.to_string(), *kind))
            .collect()
    } else {
        args.degrade.clone()
    };
    let health = HealthLimits {
        max_saturated_fraction: args.max_saturated_fraction,
        min_rgb_std: args.min_rgb_std,
    };
    let crate::cv::StudyScores {
        clean,
        robustness,
        samples,
    } = crate::cv::study(
        &net,
        &meta.config,
        &loaded,
        &episodes,
        &meta.views,
        &kinds,
        meta.seed,
        &train::Scoring {
            rule: args.gate_rule,
            health,
        },
    )?;
    if let Some(path) = &args.samples {
        write_samples(path, &spec, &meta.views, &samples)
            .with_context(|| format!("--samples {}", path.display()))?;
    }
    let heads: Vec<&str> = spec
        .state
        .iter()
        .map(|v| v.name.as_str())
        .chain(std::iter::once("action"))
        .collect();
    let ids: Vec<&str> = episodes
        .iter()
        .map(|&e| loaded.episodes[e].id.as_str())
        .collect();
    Ok(serde_json::json!({
        "checkpoint": args.checkpoint.display().to_string(),
        "variant": meta.variant.to_string(),
        "views": meta.views,
        "heads": heads,
        "episodes": ids,
        "gate_rule": args.gate_rule.to_string(),
        "health": health,
        "clean": clean,
        "robustness": robustness,
    }))
}

fn evaluate_command(args: &EvaluateArgs) -> anyhow::Result<()> {
    let spec = DomainSpec::builtin_or_path(&args.domain).context("--domain")?;
    let variants: Vec<_> = if args.variants == "all" {
        crate::variants::all_variants(&spec)
    } else {
        args.variants
            .split(',')
            .map(|t| parse_variant(t.trim()))
            .collect::<Result<_, _>>()
            .context("--variants")?
    };
    // A variant named twice was trained twice, both runs writing the same fold results.
    if let Some((i, _)) = variants
        .iter()
        .enumerate()
        .find(|(i, v)| variants[..*i].contains(v))
    {
        let name = args.variants.split(',').nth(i).unwrap_or_default().trim();
        anyhow::bail!("--variants: {name} is named twice");
    }
    let dataset = open_dataset(&args.data)?;
    let _held = crate::lock_output(&args.out)?;
    let cfg = crate::cv::CvConfig {
        folds: args.folds,
        variants,
        train: args.training.config(),
        masking: args.training.masking(),
        depth_clip_m: args.training.depth_clip_m,
        robustness: !args.no_robustness,
        progress: !args.quiet,
        command: command_line(),
        jobs: args.jobs,
        dataset: describe(&args.data, &dataset),
    };
    let report = crate::cv::run(&spec, &dataset, &cfg, &args.out)?;
    println!("{}", crate::cv::markdown(&report));
    Ok(())
}

/// What `train` writes, decided before any training: a model directory, or (with a
/// configuration the graphs cannot carry) only the checkpoint, which it then needs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum TrainOutput {
    ModelDir,
    CheckpointOnly,
}

/// The setup `train` trains: the variant's, with the training flags that shape the network.
fn train_setup(args: &TrainArgs) -> anyhow::Result<(DomainSpec, Variant, Setup)> {
    let spec = DomainSpec::builtin_or_path(&args.domain).context("--domain")?;
    let variant = parse_variant(&args.variant).context("--variant")?;
    let setup =
        setup(&spec, &variant, args.training.depth_clip_m)?.shaped_by(&args.training.config())?;
    Ok((spec, variant, setup))
}

/// A network the graphs cannot carry ([`crate::export::exportable`]) is trained only into a
/// checkpoint, which `train` then needs.
fn train_output(net: &NetConfig, checkpoint: Option<&Path>) -> anyhow::Result<TrainOutput> {
    match crate::export::exportable(net) {
        Ok(()) => Ok(TrainOutput::ModelDir),
        Err(e) => {
            anyhow::ensure!(
                checkpoint.is_some(),
                "this network cannot be exported ({e}): give --checkpoint PATH to keep the \
                 trained weights for `score`"
            );
            Ok(TrainOutput::CheckpointOnly)
        }
    }
}

/// Refuses a run whose standard output is redirected into one of `files`. With
/// `train --checkpoint P > P.json` the printed summary would mix with the checkpoint train
/// writes there; with `score --checkpoint P > P.json` the shell has already emptied the
/// checkpoint score is about to read. The shell opens a redirect before the process starts, so
/// such a file exists by now.
fn refuse_stdout_into(files: &[PathBuf]) -> anyhow::Result<()> {
    use std::os::unix::fs::MetadataExt as _;
    let Ok(stdout) = std::fs::metadata("/proc/self/fd/1") else {
        return Ok(());
    };
    if !stdout.is_file() {
        return Ok(());
    }
    for file in files {
        if let Ok(m) = std::fs::metadata(file)
            && (m.dev(), m.ino()) == (stdout.dev(), stdout.ino())
        {
            anyhow::bail!(
                "standard output is redirected into {}, a file this command reads or writes: \
                 redirect it to another file",
                file.display()
            );
        }
    }
    Ok(())
}

fn train_command(args: &TrainArgs) -> anyhow::Result<()> {
    let mut written = vec![args.out.join("manifest.json")];
    if let Some(checkpoint) = &args.checkpoint {
        let (weights, json) = crate::checkpoint::paths(checkpoint);
        written.extend([json, weights]);
    }
    refuse_stdout_into(&written)?;
    let (spec, variant, setup) = train_setup(args)?;
    // Before the data is loaded, so a run that could not be kept never starts.
    let output = train_output(&setup.net, args.checkpoint.as_deref())?;
    let dataset = open_dataset(&args.data)?;
    let masking = args.training.masking();
    let loaded = load_for(&dataset, &spec, &setup, &masking)?;
    let n = dataset.episodes().len();
    let held_out = |e: usize| args.holdout_every > 0 && (e + 1).is_multiple_of(args.holdout_every);
    let train_eps = loaded.select(|e| !held_out(e));
    let test_eps = loaded.select(held_out);
    anyhow::ensure!(
        !train_eps.is_empty(),
        "no training episodes left after holding out every {}th of {n}; lower --holdout-every",
        args.holdout_every
    );
    let tc = args.training.config();
    tracing::info!(variant = %variant, episodes = n, steps = tc.steps, "training");
    let (net, stats) = train::train(&setup.net, &loaded, &train_eps, &tc, !args.quiet)?;
    let valid = net.valid();
    let mut metrics = BTreeMap::new();
    metrics.insert("train/first_loss".into(), f64::from(stats.first_loss));
    metrics.insert("train/last_loss".into(), f64::from(stats.last_loss));
    metrics.insert("train/seconds".into(), stats.seconds);
    if spec.n_experts() > 1 {
        let m = loaded.masking;
        for (k, v) in [
            ("frames", m.frames),
            ("truth", m.truth),
            ("found", m.found),
            ("correct", m.correct),
            ("swapped", m.swapped),
            ("errors", m.errors),
        ] {
            metrics.insert(format!("masking/{k}"), v as f64);
        }
    }
    if !test_eps.is_empty() {
        let scores = train::evaluate(&valid, &setup.net, &loaded, &test_eps, None, tc.seed)?;
        for (var, acc) in spec.state.iter().zip(&scores.state) {
            metrics.insert(format!("test/{}", var.name), *acc);
        }
        metrics.insert("test/action".into(), scores.action);
        metrics.insert("test/samples".into(), scores.samples as f64);
        // The gated mixture's experts: each view's own classifier and its mean gating weight.
        let heads: Vec<&str> = spec
            .state
            .iter()
            .map(|v| v.name.as_str())
            .chain(std::iter::once("action"))
            .collect();
        for (view, vs) in setup.view_names.iter().zip(&scores.views) {
            for (h, head) in heads.iter().enumerate() {
                let (acc, gate) = (vs.accuracy.get(h), vs.gate.get(h));
                if let (Some(acc), Some(gate)) = (acc, gate) {
                    metrics.insert(format!("test/view/{view}/{head}"), *acc);
                    metrics.insert(format!("test/gate/{view}/{head}"), *gate);
                }
            }
        }
    }
    let info = ExportInfo {
        variant,
        views: setup.view_names.clone(),
        seed: tc.seed,
        training: TrainingInfo {
            data: format!(
                "{}; held out every {}th episode for test{}",
                describe(&args.data, &dataset),
                args.holdout_every,
                if spec.n_experts() > 1 {
                    format!("; experts masked with {}", masking.describe())
                } else {
                    String::new()
                }
            ),
            episodes: train_eps.len(),
            frames: train_eps.iter().map(|&e| loaded.episodes[e].len()).sum(),
            epochs: 0,
            steps: stats.steps,
            batch_size: tc.runs_per_step * tc.samples_per_run,
            learning_rate: tc.learning_rate,
            weight_decay: tc.weight_decay,
            view_dropout: tc.view_dropout,
            command: command_line(),
            options: Some(serde_json::to_value(&tc)?),
            machine: Some(crate::cv::Machine::this().describe()),
        },
        metrics: metrics.clone(),
        depth_clip_m: args.training.depth_clip_m,
        batch: args.export_batch,
    };
    if let Some(path) = &args.checkpoint {
        let meta = crate::checkpoint::CheckpointMeta {
            spec_digest: spec.digest(),
            config: setup.net.clone(),
            variant: info.variant.clone(),
            views: info.views.clone(),
            seed: info.seed,
            depth_clip_m: info.depth_clip_m,
            training: info.training.clone(),
            metrics: info.metrics.clone(),
            train: Some(tc.clone()),
        };
        crate::checkpoint::save(&valid, &meta, path)?;
    }
    let (model_dir, model_id) = match output {
        TrainOutput::ModelDir => {
            let model = export_model_dir(&net, &setup.net, &spec, &info, &args.out)?;
            (
                Some(args.out.display().to_string()),
                Some(model.manifest.model_id),
            )
        }
        TrainOutput::CheckpointOnly => {
            tracing::warn!(
                out = %args.out.display(),
                "per-variable gating: no model directory written (the checkpoint and the \
                 metrics below are the run's output)"
            );
            (None, None)
        }
    };
    println!(
        "{}",
        serde_json::to_string_pretty(&serde_json::json!({
            "model_dir": model_dir,
            "model_id": model_id,
            "checkpoint": args.checkpoint.as_ref().map(|p| p.display().to_string()),
            "train": stats,
            "metrics": metrics,
        }))?
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(extra: &[&str]) -> Result<Cli, clap::Error> {
        let mut args = vec![
            "mvsa-trainer",
            "train",
            "--domain",
            "onion_sorting",
            "--data",
            "d",
            "--out",
            "o",
        ];
        args.extend_from_slice(extra);
        Cli::try_parse_from(args)
    }

    fn training(extra: &[&str]) -> TrainConfig {
        match parse(extra).unwrap().command {
            Command::Train(t) => t.training.config(),
            other => panic!("parsed as {other:?}"),
        }
    }

    /// `--noise-sigma-max` reaches the training configuration and refuses sigmas training
    /// cannot draw from.
    #[test]
    fn noise_sigma_max_is_passed_on_and_checked() {
        assert_eq!(
            training(&[]).noise_sigma_max,
            Some(train::DEFAULT_NOISE_SIGMA_MAX)
        );
        assert_eq!(
            training(&["--noise-sigma-max", "0.6"]).noise_sigma_max,
            Some(0.6)
        );
        for bad in ["0.02", "1.5", "x"] {
            assert!(parse(&["--noise-sigma-max", bad]).is_err(), "{bad}");
        }
    }

    /// Training settings that would train nothing, diverge at once or mean nothing are refused
    /// when parsed: `--steps 0` and `--runs-per-step 0` wrote an untrained model, and
    /// `--learning-rate nan` a manifest the loader then refused.
    #[test]
    fn training_settings_outside_their_range_are_refused() {
        let tc = training(&[
            "--steps",
            "3",
            "--runs-per-step",
            "2",
            "--samples-per-run",
            "4",
            "--learning-rate",
            "1e-3",
            "--weight-decay",
            "0",
            "--view-dropout",
            "1",
            "--aux-weight",
            "0",
            "--degrade-prob",
            "0",
            "--gate-holdout",
            "0.5",
        ]);
        assert_eq!((tc.steps, tc.runs_per_step, tc.samples_per_run), (3, 2, 4));
        assert_eq!((tc.learning_rate, tc.weight_decay), (1e-3, 0.0));
        assert_eq!(
            (tc.view_dropout, tc.aux_weight, tc.degrade_prob),
            (1.0, 0.0, 0.0)
        );
        assert_eq!(tc.gate_holdout, 0.5);
        for (flag, bad) in [
            ("--steps", "0"),
            ("--steps", "-1"),
            ("--runs-per-step", "0"),
            ("--samples-per-run", "0"),
            ("--learning-rate", "0"),
            ("--learning-rate", "-1e-3"),
            ("--learning-rate", "nan"),
            ("--learning-rate", "inf"),
            ("--weight-decay", "-1"),
            ("--weight-decay", "nan"),
            ("--view-dropout", "1.5"),
            ("--view-dropout", "-0.1"),
            ("--aux-weight", "-1"),
            ("--aux-weight", "inf"),
            ("--degrade-prob", "2"),
            ("--degrade-prob", "nan"),
            ("--gate-holdout", "1"),
            ("--depth-clip-m", "0"),
            ("--depth-clip-m", "nan"),
        ] {
            let err = parse(&[&format!("{flag}={bad}")]).unwrap_err().to_string();
            assert!(
                err.contains(&format!("invalid value '{bad}' for '{flag}")),
                "{flag} {bad}: {err}"
            );
        }
        let evaluate = |extra: &[&str]| {
            let mut args = vec!["mvsa-trainer", "evaluate", "--domain", "onion_sorting"];
            args.extend_from_slice(&["--data", "d", "--out", "o"]);
            args.extend_from_slice(extra);
            Cli::try_parse_from(args)
        };
        assert!(evaluate(&["--folds", "2"]).is_ok());
        for bad in ["0", "1"] {
            let err = evaluate(&["--folds", bad]).unwrap_err().to_string();
            assert!(err.contains("at least 2 folds"), "{bad}: {err}");
        }
        let err = evaluate(&["--jobs", "0"]).unwrap_err().to_string();
        assert!(err.contains("must be at least 1"), "{err}");
        // Refused before the dataset is opened (there is none here).
        let twice = evaluate(&["--variants", "mvsa,no_depth, mvsa"]).unwrap();
        let err = run(twice).unwrap_err().to_string();
        assert_eq!(err, "--variants: mvsa is named twice");
        let detector = |extra: &[&str]| {
            let mut args = vec!["mvsa-trainer", "detector", "--domain", "patrol"];
            args.extend_from_slice(&["--data", "d", "--out", "o"]);
            args.extend_from_slice(extra);
            Cli::try_parse_from(args)
        };
        assert!(detector(&[]).is_ok());
        for (flag, bad) in [
            ("--steps", "0"),
            ("--batch", "0"),
            ("--learning-rate", "nan"),
        ] {
            assert!(detector(&[flag, bad]).is_err(), "detector {flag} {bad}");
        }
        // `export --batch 0` reached burn-onnx, which failed on an empty tensor.
        let export = |batch: &str| {
            Cli::try_parse_from([
                "mvsa-trainer",
                "export",
                "--domain",
                "onion_sorting",
                "--checkpoint",
                "c",
                "--out",
                "o",
                "--batch",
                batch,
            ])
        };
        assert!(export("2").is_ok());
        let err = export("0").unwrap_err().to_string();
        assert!(err.contains("must be at least 1"), "{err}");
    }

    /// `--bn-passes` reaches the training configuration and its re-estimate; 0 is refused.
    #[test]
    fn bn_passes_are_passed_on_and_checked() {
        assert_eq!(training(&[]).bn_passes, Some(train::DEFAULT_BN_PASSES));
        let tc = training(&["--bn-passes", "3"]);
        assert_eq!(tc.bn_passes, Some(3));
        assert_eq!(train::Recalibration::for_training(&tc).passes, 3);
        // A configuration stored before the field existed re-estimated over 40 passes.
        let stored = TrainConfig {
            bn_passes: None,
            ..tc
        };
        assert_eq!(
            train::Recalibration::for_training(&stored).passes,
            train::BN_RECALIBRATION_PASSES
        );
        for bad in ["0", "-1", "x"] {
            assert!(parse(&["--bn-passes", bad]).is_err(), "{bad}");
        }
    }

    /// `mvsa-trainer score` with its required flags and `extra`.
    fn parse_score(extra: &[&str]) -> Result<ScoreArgs, clap::Error> {
        let mut args = vec![
            "mvsa-trainer",
            "score",
            "--domain",
            "onion_sorting",
            "--checkpoint",
            "ck",
            "--data",
            "d",
        ];
        args.extend_from_slice(extra);
        Cli::try_parse_from(args).map(|c| match c.command {
            Command::Score(s) => s,
            other => panic!("parsed as {other:?}"),
        })
    }

    /// `score`'s view-health limits default to the fusion server's and refuse a value outside
    /// 0..=1.
    #[test]
    fn score_health_limits_default_to_the_servers_and_are_checked() {
        let score =
            |extra: &[&str]| parse_score(extra).map(|s| (s.max_saturated_fraction, s.min_rgb_std));
        let d = HealthLimits::default();
        assert_eq!(
            score(&[]).unwrap(),
            (d.max_saturated_fraction, d.min_rgb_std)
        );
        assert_eq!(
            score(&["--max-saturated-fraction", "1", "--min-rgb-std", "0"]).unwrap(),
            (1.0, 0.0)
        );
        for (bad, says) in [
            ("--max-saturated-fraction=1.5", "1.5 is not in 0..=1"),
            ("--max-saturated-fraction=x", "not a number"),
            ("--min-rgb-std=-0.1", "-0.1 is not in 0..=1"),
        ] {
            let err = score(&[bad]).unwrap_err().to_string();
            let flag = bad.split('=').next().unwrap();
            assert!(err.contains(flag) && err.contains(says), "{bad}: {err}");
        }
    }

    /// `score --degrade` reads each kind with its parameters and refuses what it cannot use,
    /// saying what it expected.
    #[test]
    fn score_degradations_parse_with_their_parameters() {
        let score = |extra: &[&str]| parse_score(extra).map(|s| s.degrade);
        assert_eq!(score(&[]).unwrap(), Vec::new());
        let given = score(&[
            "--degrade",
            "exposure:0.2,1.5",
            "--degrade",
            "noise:0.05",
            "--degrade",
            "overexpose",
            "--degrade",
            "dead",
        ])
        .unwrap();
        let kinds: Vec<Degrade> = given.iter().map(|(_, k)| *k).collect();
        assert_eq!(
            kinds,
            [
                Degrade::Exposure {
                    offset: 0.2,
                    gain: 1.5
                },
                Degrade::Noise { sigma: 0.05 },
                Degrade::Overexpose,
                Degrade::Dead,
            ]
        );
        assert_eq!(given[0].0, "exposure:0.2,1.5");
        for (bad, says) in [
            ("exposure:0.2", "OFFSET,GAIN"),
            ("exposure:x,1", "not a number"),
            ("noise:-0.1", "not negative"),
            ("noise:", "unknown degradation"),
            ("dead:1", "unknown degradation"),
            ("blur", "unknown degradation"),
        ] {
            let err = score(&["--degrade", bad]).unwrap_err().to_string();
            assert!(err.contains(says), "{bad}: {err}");
        }
    }

    /// A configuration the graphs cannot carry is refused before training unless the weights
    /// are kept in a checkpoint, and then no model directory is written.
    #[test]
    fn per_variable_gating_needs_a_checkpoint_and_writes_no_model_dir() {
        let args = |extra: &[&str]| match parse(extra).unwrap().command {
            Command::Train(t) => t,
            other => panic!("parsed as {other:?}"),
        };
        let output = |extra: &[&str]| {
            let args = args(extra);
            let (_, _, setup) = train_setup(&args).unwrap();
            train_output(&setup.net, args.checkpoint.as_deref())
        };
        assert_eq!(output(&[]).unwrap(), TrainOutput::ModelDir);
        let err = output(&["--per-variable-gating"]).unwrap_err().to_string();
        assert!(err.contains("--checkpoint"), "{err}");
        assert!(err.contains("per-variable gating"), "{err}");
        assert_eq!(
            output(&["--per-variable-gating", "--checkpoint", "ck"]).unwrap(),
            TrainOutput::CheckpointOnly
        );
    }

    /// The command line's defaults are the library's, and the options that are on by default
    /// can be turned off by value, while the bare flag that older commands (the committed
    /// experiments' manifests) spell still means on.
    #[test]
    fn defaults_match_the_library_and_default_on_flags_take_a_value() {
        assert_eq!(training(&[]), TrainConfig::default());
        let d = TrainConfig::default();
        assert!(d.correctness_gate && d.quality_features && d.recalibrate_bn && d.cosine_lr);
        let bare = training(&[
            "--correctness-gate",
            "--quality-features",
            "--recalibrate-bn",
            "--cosine-lr",
        ]);
        assert_eq!(bare, d);
        let off = training(&[
            "--correctness-gate",
            "false",
            "--quality-features",
            "false",
            "--recalibrate-bn",
            "false",
            "--cosine-lr",
            "false",
        ]);
        assert!(!off.correctness_gate && !off.quality_features && !off.recalibrate_bn);
        assert!(!off.cosine_lr);
        let err = parse(&["--recalibrate-bn", "maybe"])
            .unwrap_err()
            .to_string();
        assert!(err.contains("maybe"), "{err}");
    }

    /// `--state-conv1-stride` reaches the trained network's architecture, and a stride the
    /// network cannot take is refused by the parser.
    #[test]
    fn the_first_state_stride_shapes_the_network() {
        let setup = |extra: &[&str]| match parse(extra).unwrap().command {
            Command::Train(t) => train_setup(&t).unwrap().2,
            other => panic!("parsed as {other:?}"),
        };
        assert_eq!(training(&[]).state_conv1_stride, None);
        assert_eq!(setup(&[]).net.arch.state_convs[0].stride, [2, 2]);
        let s1 = setup(&["--state-conv1-stride", "1"]).net.arch;
        assert_eq!(s1.state_convs[0].stride, [1, 1]);
        assert!(s1.quality_features, "the other shaping flags still apply");
        for bad in ["0", "5", "two"] {
            let err = parse(&["--state-conv1-stride", bad])
                .unwrap_err()
                .to_string();
            assert!(err.contains(bad), "{err}");
        }
    }
}
