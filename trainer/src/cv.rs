//! K-fold cross-validation by episode over MVSA-Net, its baselines and ablations, with the
//! robustness study, written as a report (JSON and markdown) beside the paper's figures.
//!
//! Resumable: every (variant, fold) result is a JSON file under `<out>/results/`; a rerun skips
//! those that exist, so a report can be regenerated in pieces.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use burn::module::Module;
use mvsa_domain::{Dataset, DomainSpec};
use mvsa_model::manifest::Variant;
use serde::{Deserialize, Serialize};

use crate::data::{self, DataError};
use crate::train::{self, Degrade, Scores, TrainConfig, TrainError, TrainStats};
use crate::variants::{VariantError, setup};

/// Why cross-validation failed.
#[derive(Debug, thiserror::Error)]
pub enum CvError {
    #[error(transparent)]
    Variant(#[from] VariantError),
    #[error(transparent)]
    Data(#[from] DataError),
    #[error(transparent)]
    Train(#[from] TrainError),
    #[error(
        "{folds}-fold cross-validation needs at least {folds} episodes, the dataset has {episodes}"
    )]
    TooFewEpisodes { folds: usize, episodes: usize },
    #[error("a cross-validation worker thread panicked")]
    Thread,
    #[error("cannot read or write a result: {reason}: {}", .path.display())]
    Io { path: PathBuf, reason: String },
}

/// What to run.
#[derive(Debug, Clone)]
pub struct CvConfig {
    pub folds: usize,
    pub variants: Vec<Variant>,
    pub train: TrainConfig,
    pub depth_clip_m: f32,
    /// Run the robustness study (every view noisy, overexposed, dead) on MVSA-Net.
    pub robustness: bool,
    pub progress: bool,
    /// The command line that regenerates the report (written into it).
    pub command: String,
    /// Folds trained at once (one thread each).
    pub jobs: usize,
}

/// One (variant, fold) result, as stored.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FoldResult {
    pub variant: String,
    pub fold: usize,
    pub test_episodes: Vec<String>,
    pub train: TrainStats,
    pub clean: Scores,
    /// By condition, e.g. `front:noise`.
    pub robustness: BTreeMap<String, Scores>,
}

/// Mean and standard deviation (over folds) of each head's accuracy, in percent.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Row {
    pub name: String,
    /// Per state variable (spec order), then the action.
    pub mean: Vec<f64>,
    pub std: Vec<f64>,
    pub folds: usize,
}

/// The whole report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Report {
    pub domain: String,
    pub spec_digest: String,
    /// State variable names, then `action`.
    pub heads: Vec<String>,
    pub rows: Vec<Row>,
    pub robustness: Vec<Row>,
    /// The paper's table for this domain (percent), by row name.
    pub paper: Vec<Row>,
    pub seconds: f64,
    pub command: String,
    pub notes: Vec<String>,
}

/// Trains and scores one fold of one variant.
fn run_fold(
    variant: &Variant,
    s: &crate::variants::Setup,
    data: &crate::data::Loaded,
    fold: usize,
    test: &[usize],
    cfg: &CvConfig,
    progress: bool,
) -> Result<FoldResult, CvError> {
    let test_eps = data.select(|source| test.contains(&source));
    let train_eps = data.select(|source| !test.contains(&source));
    let mut tc = cfg.train.clone();
    tc.seed = cfg.train.seed.wrapping_add(fold as u64);
    tracing::info!(variant = %variant, fold, "training");
    let (net, stats) = train::train(&s.net, data, &train_eps, &tc, progress)?;
    let valid = net.valid();
    let clean = train::evaluate(&valid, &s.net, data, &test_eps, None, tc.seed)?;
    let mut robustness = BTreeMap::new();
    if cfg.robustness && *variant == Variant::Mvsa {
        for (v, view) in s.view_names.iter().enumerate() {
            for (name, kind) in DEGRADATIONS {
                let scores =
                    train::evaluate(&valid, &s.net, data, &test_eps, Some((v, kind)), tc.seed)?;
                robustness.insert(format!("{view}:{name}"), scores);
            }
        }
    }
    tracing::info!(variant = %variant, fold, action = clean.action, "scored");
    Ok(FoldResult {
        variant: variant.to_string(),
        fold,
        test_episodes: test_eps
            .iter()
            .map(|&e| data.episodes[e].id.clone())
            .collect(),
        train: stats,
        clean,
        robustness,
    })
}

/// Test episodes of each fold: episode `e` is in fold `e % folds`.
pub fn folds(episodes: usize, folds: usize) -> Vec<Vec<usize>> {
    (0..folds)
        .map(|f| (0..episodes).filter(|e| e % folds == f).collect())
        .collect()
}

const DEGRADATIONS: [(&str, Degrade); 3] = [
    ("noise", Degrade::Noise { sigma: 0.1 }),
    ("overexpose", Degrade::Overexpose),
    ("dead", Degrade::Dead),
];

fn io_err(path: &Path, e: impl std::fmt::Display) -> CvError {
    CvError::Io {
        path: path.to_owned(),
        reason: e.to_string(),
    }
}

/// Runs (or resumes) the cross-validation and writes `report.json` and `report.md` into `out`.
pub fn run(
    spec: &DomainSpec,
    dataset: &Dataset,
    cfg: &CvConfig,
    out: &Path,
) -> Result<Report, CvError> {
    let started = std::time::Instant::now();
    let n = dataset.episodes().len();
    if n < cfg.folds || cfg.folds < 2 {
        return Err(CvError::TooFewEpisodes {
            folds: cfg.folds,
            episodes: n,
        });
    }
    let splits = folds(n, cfg.folds);
    let mut results: BTreeMap<String, Vec<FoldResult>> = BTreeMap::new();
    for variant in &cfg.variants {
        let s = setup(spec, variant, cfg.depth_clip_m)?;
        let dir = out
            .join("results")
            .join(variant.to_string().replace(':', "_"));
        let mut pending = Vec::new();
        for fold in 0..splits.len() {
            let path = dir.join(format!("fold{fold}.json"));
            match std::fs::read_to_string(&path) {
                Ok(text) => {
                    let r: FoldResult =
                        serde_json::from_str(&text).map_err(|e| io_err(&path, e))?;
                    results.entry(variant.to_string()).or_default().push(r);
                }
                Err(_) => pending.push(fold),
            }
        }
        if pending.is_empty() {
            continue;
        }
        let data = data::load(dataset, spec, &s.views, &s.preprocessing)?;
        std::fs::create_dir_all(&dir).map_err(|e| io_err(&dir, e))?;
        // Folds train in parallel, one thread each: burn's CPU backend keeps about one core busy
        // at these sizes, so `jobs` folds at once use `jobs` cores.
        for group in pending.chunks(cfg.jobs.max(1)) {
            let done: Vec<Result<FoldResult, CvError>> = std::thread::scope(|scope| {
                let handles: Vec<_> = group
                    .iter()
                    .map(|&fold| {
                        let (s, data, test) = (&s, &data, &splits[fold]);
                        let progress = cfg.progress && group.len() == 1;
                        scope.spawn(move || run_fold(variant, s, data, fold, test, cfg, progress))
                    })
                    .collect();
                handles
                    .into_iter()
                    .map(|h| h.join().unwrap_or(Err(CvError::Thread)))
                    .collect()
            });
            for r in done {
                let r = r?;
                let path = dir.join(format!("fold{}.json", r.fold));
                let text = serde_json::to_string_pretty(&r).map_err(|e| io_err(&path, e))?;
                std::fs::write(&path, text).map_err(|e| io_err(&path, e))?;
                results.entry(variant.to_string()).or_default().push(r);
            }
        }
        if let Some(v) = results.get_mut(&variant.to_string()) {
            v.sort_by_key(|r| r.fold);
        }
    }
    let mut report = aggregate(
        spec,
        &cfg.variants,
        &results,
        started.elapsed().as_secs_f64(),
    );
    report.command = cfg.command.clone();
    std::fs::create_dir_all(out).map_err(|e| io_err(out, e))?;
    let json = out.join("report.json");
    let text = serde_json::to_string_pretty(&report).map_err(|e| io_err(&json, e))?;
    std::fs::write(&json, text).map_err(|e| io_err(&json, e))?;
    let md = out.join("report.md");
    std::fs::write(&md, markdown(&report)).map_err(|e| io_err(&md, e))?;
    Ok(report)
}

fn percent(scores: &Scores) -> Vec<f64> {
    scores
        .state
        .iter()
        .chain(std::iter::once(&scores.action))
        .map(|a| a * 100.0)
        .collect()
}

fn row(name: String, per_fold: &[Vec<f64>]) -> Row {
    let heads = per_fold.first().map(Vec::len).unwrap_or(0);
    let k = per_fold.len().max(1) as f64;
    let mean: Vec<f64> = (0..heads)
        .map(|h| per_fold.iter().map(|f| f[h]).sum::<f64>() / k)
        .collect();
    let std = (0..heads)
        .map(|h| {
            let var = per_fold
                .iter()
                .map(|f| (f[h] - mean[h]).powi(2))
                .sum::<f64>()
                / k;
            var.sqrt()
        })
        .collect();
    Row {
        name,
        mean,
        std,
        folds: per_fold.len(),
    }
}

fn display_name(variant: &str) -> String {
    match variant {
        "mvsa" => "MVSA-Net".into(),
        "no_gating" => "MVSA-Net without gating".into(),
        "no_depth" => "MVSA-Net without depth".into(),
        "no_state_action" => "MVSA-Net without state -> action".into(),
        other => match other.strip_prefix("single_view:") {
            Some(view) => format!("single-view SA-Net ({view})"),
            None => other.into(),
        },
    }
}

/// Aggregates stored fold results into the report's tables.
pub fn aggregate(
    spec: &DomainSpec,
    variants: &[Variant],
    results: &BTreeMap<String, Vec<FoldResult>>,
    seconds: f64,
) -> Report {
    let mut rows = Vec::new();
    let mut robustness = Vec::new();
    for variant in variants {
        let key = variant.to_string();
        let Some(folds) = results.get(&key) else {
            continue;
        };
        let clean: Vec<Vec<f64>> = folds.iter().map(|f| percent(&f.clean)).collect();
        rows.push(row(display_name(&key), &clean));
        let conditions: Vec<String> = folds
            .first()
            .map(|f| f.robustness.keys().cloned().collect())
            .unwrap_or_default();
        for cond in conditions {
            let per: Vec<Vec<f64>> = folds
                .iter()
                .filter_map(|f| f.robustness.get(&cond).map(percent))
                .collect();
            robustness.push(row(format!("{}, {cond}", display_name(&key)), &per));
        }
    }
    let mut heads: Vec<String> = spec.state.iter().map(|s| s.name.clone()).collect();
    heads.push("action".into());
    let mut notes = vec![
        "Robustness: one view degraded at test time only (Gaussian noise sigma 0.1 on all input \
         channels; overexposure min(1, 0.4 + 2x) on RGB; dead = the view is absent)."
            .to_owned(),
    ];
    if spec.n_experts() > 1 {
        notes.push(format!(
            "Masking paradigm: one masked frame per expert ({}), masked with the simulator's \
             ground-truth boxes (the detector is not integrated yet); each expert is one sample.",
            spec.experts.names.join(", ")
        ));
    }
    Report {
        domain: spec.name.clone(),
        spec_digest: spec.digest(),
        heads,
        rows,
        robustness,
        paper: paper_rows(&spec.name),
        seconds,
        command: String::new(),
        notes,
    }
}

/// The paper's Tables I and II (percent; standard deviations as published).
fn paper_rows(domain: &str) -> Vec<Row> {
    let r = |name: &str, mean: [f64; 4], std: [f64; 4]| Row {
        name: name.into(),
        mean: mean.to_vec(),
        std: std.to_vec(),
        folds: 5,
    };
    match domain {
        "onion_sorting" => vec![
            r("MVSA-Net (paper)", [89.84, 95.68, 68.21, 97.67], [0.0; 4]),
            r(
                "best single view (paper)",
                [86.24, 91.02, 59.27, 93.70],
                [0.0; 4],
            ),
            r(
                "MVSA-Net without gating (paper)",
                [87.15, 92.11, 64.24, 95.66],
                [0.1, 0.1, 0.2, 0.1],
            ),
        ],
        "patrol" => vec![
            r("MVSA-Net (paper)", [94.66, 97.03, 97.88, 96.72], [0.0; 4]),
            r(
                "best single view (paper)",
                [59.87, 67.04, 64.60, 65.93],
                [0.0; 4],
            ),
            r(
                "MVSA-Net without gating (paper)",
                [90.48, 92.91, 93.12, 93.09],
                [0.1, 0.2, 0.2, 0.2],
            ),
        ],
        _ => Vec::new(),
    }
}

fn table(heads: &[String], rows: &[Row]) -> String {
    let mut s = format!("| model | {} |\n", heads.join(" | "));
    s.push_str(&format!("| --- |{}\n", " --- |".repeat(heads.len())));
    for r in rows {
        let cells: Vec<String> = r
            .mean
            .iter()
            .zip(&r.std)
            .map(|(m, sd)| format!("{m:.2} ± {sd:.2}"))
            .collect();
        s.push_str(&format!("| {} | {} |\n", r.name, cells.join(" | ")));
    }
    s
}

/// The report as markdown.
pub fn markdown(report: &Report) -> String {
    let mut s = format!(
        "# MVSA-Net evaluation: {}\n\nDomain spec digest `{}`. Accuracy in percent, mean ± standard deviation over {} folds \
         (cross-validation by episode). Computed in {:.0} s on this machine (resumed results count the time of this run only).\n\n",
        report.domain,
        report.spec_digest,
        report.rows.first().map(|r| r.folds).unwrap_or(0),
        report.seconds
    );
    if !report.command.is_empty() {
        s.push_str(&format!(
            "Regenerate with:\n\n```sh\n{}\n```\n\n",
            report.command
        ));
    }
    for note in &report.notes {
        s.push_str(&format!("{note}\n\n"));
    }
    s.push_str("## Ours\n\n");
    s.push_str(&table(&report.heads, &report.rows));
    if !report.robustness.is_empty() {
        s.push_str("\n## Robustness: one view degraded at test time\n\n");
        s.push_str(&table(&report.heads, &report.robustness));
    }
    if !report.paper.is_empty() {
        s.push_str("\n## The paper's figures\n\n");
        s.push_str(&table(&report.heads, &report.paper));
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn folds_split_by_episode_and_cover_everything_once() {
        let f = folds(7, 3);
        assert_eq!(f, vec![vec![0, 3, 6], vec![1, 4], vec![2, 5]]);
        let mut all: Vec<usize> = f.concat();
        all.sort();
        assert_eq!(all, (0..7).collect::<Vec<_>>());
    }

    #[test]
    fn rows_average_over_folds() {
        let r = row("x".into(), &[vec![80.0, 90.0], vec![60.0, 90.0]]);
        assert_eq!(r.mean, vec![70.0, 90.0]);
        assert_eq!(r.std, vec![10.0, 0.0]);
        let md = table(&["a".into(), "b".into()], &[r]);
        assert!(md.contains("| x | 70.00 ± 10.00 | 90.00 ± 0.00 |"), "{md}");
    }
}
