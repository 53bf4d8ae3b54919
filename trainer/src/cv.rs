//! K-fold cross-validation by episode over MVSA-Net, its baselines and ablations, with the
//! robustness study, written as a report (JSON and markdown) beside the paper's figures.
//!
//! Resumable: every (variant, fold) result is a JSON file under `<out>/results/`; a rerun skips
//! those that exist, so a report can be regenerated in pieces.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use burn::module::Module;
use mvsa_domain::{Dataset, DomainSpec};
use mvsa_model::health::HealthLimits;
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
    #[error("cannot start a cross-validation worker's thread pool: {0}")]
    ThreadPool(String),
    #[error("cannot read or write a result: {reason}: {}", .path.display())]
    Io { path: PathBuf, reason: String },
    #[error(
        "{} was computed with another configuration (it differs in {differs}: {stored}), this run's is {current}; delete it (or the whole results directory) to recompute it",
        .path.display()
    )]
    Stale {
        path: PathBuf,
        /// The setup's fields that differ, e.g. `health`.
        differs: String,
        stored: String,
        current: String,
    },
    #[error(
        "{} was scored by an earlier robustness study, without {missing}; delete it to recompute it",
        .path.display()
    )]
    StudyChanged { path: PathBuf, missing: String },
}

/// What to run.
#[derive(Debug, Clone)]
pub struct CvConfig {
    pub folds: usize,
    pub variants: Vec<Variant>,
    pub train: TrainConfig,
    /// Where a multi-expert domain's per-expert boxes come from.
    pub masking: data::Masking,
    pub depth_clip_m: f32,
    /// Run the robustness study (every view noisy, overexposed, dead) on MVSA-Net.
    pub robustness: bool,
    pub progress: bool,
    /// The command line that regenerates the report (written into it).
    pub command: String,
    /// Folds trained at once (one thread each).
    pub jobs: usize,
    /// What the dataset is (written into the report).
    pub dataset: String,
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
    /// Wall time of this fold: training and every scoring pass.
    #[serde(default)]
    pub seconds: f64,
    /// The `evaluate` run that computed it: its [`RunLog::id`] in `results/runs.json`. Absent
    /// in results written before it was recorded (2026-12-18).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub run: Option<u64>,
    /// What it was computed with; a resumed run refuses a result whose setup differs from its
    /// own. Absent in results written before it was recorded (those are reused with a warning).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub setup: Option<FoldSetup>,
}

/// The configuration a fold result depends on (the fold's own seed is `train.seed + fold`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FoldSetup {
    pub train: TrainConfig,
    pub depth_clip_m: f32,
    /// [`data::Masking::describe`]; empty for single-expert domains.
    pub masking: String,
    /// [`dataset_identity`]: a regenerated dataset keeps its episode names, so without it a
    /// resumed run would mix results of two datasets. Empty in results written before it was
    /// recorded (those are reused with a warning).
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub dataset: String,
    /// The view-health limits scoring judged each frame by ([`train::Scoring`]); `None` for
    /// multi-expert domains, whose masked inputs are not judged. Absent in results written
    /// before it was recorded (2026-12-22), which were scored at [`HEALTH_BEFORE_RECORDED`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub health: Option<HealthLimits>,
}

/// The view-health limits of every fold result written before [`FoldSetup::health`] was
/// recorded: the defaults from the check's introduction (session 16) to 2026-12-22.
pub const HEALTH_BEFORE_RECORDED: HealthLimits = HealthLimits {
    max_saturated_fraction: 0.5,
    min_rgb_std: 0.5 / 255.0,
};

/// What a dataset is, independent of where it lies: its generator and its size.
pub fn dataset_identity(dataset: &Dataset) -> String {
    let meta = dataset.meta();
    let generator: Vec<String> = meta
        .generator
        .iter()
        .map(|(k, v)| format!("{k}={v}"))
        .collect();
    format!(
        "{} {}; {} episodes, {} steps",
        meta.created_by,
        generator.join(" "),
        dataset.episodes().len(),
        dataset.n_steps()
    )
}

impl FoldSetup {
    /// Equal, except that a stored setup without a dataset matches any (results from before
    /// it was recorded), and one without health limits was scored at
    /// [`HEALTH_BEFORE_RECORDED`] (single-expert domains; multi-expert ones are not judged).
    fn matches(&self, current: &FoldSetup) -> bool {
        self.differences(current).is_empty()
    }

    /// The names of the fields in which `self` does not match `current`.
    fn differences(&self, current: &FoldSetup) -> Vec<&'static str> {
        [
            ("train", self.train != current.train),
            ("depth_clip_m", self.depth_clip_m != current.depth_clip_m),
            ("masking", self.masking != current.masking),
            (
                "dataset",
                !self.dataset.is_empty() && self.dataset != current.dataset,
            ),
            ("health", self.scored_health() != current.health),
        ]
        .into_iter()
        .filter_map(|(name, differs)| differs.then_some(name))
        .collect()
    }

    fn scored_health(&self) -> Option<HealthLimits> {
        self.health
            .or_else(|| self.masking.is_empty().then_some(HEALTH_BEFORE_RECORDED))
    }

    fn of(spec: &DomainSpec, cfg: &CvConfig, dataset: &Dataset) -> Self {
        let masked = spec.n_experts() > 1;
        Self {
            dataset: dataset_identity(dataset),
            train: cfg.train.clone(),
            depth_clip_m: cfg.depth_clip_m,
            masking: if masked {
                cfg.masking.describe()
            } else {
                String::new()
            },
            health: (!masked).then_some(train::Scoring::default().health),
        }
    }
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

/// A row of the paper's tables (percent); `None` where the paper has no figure.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PaperRow {
    pub name: String,
    /// The row of ours it corresponds to (by name), if any.
    pub ours: Option<String>,
    pub mean: Vec<Option<f64>>,
    pub std: Vec<Option<f64>>,
}

/// One acceptance check of the issue: `value` against `limit` for one head.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Check {
    /// What is compared, e.g. `MVSA-Net - single-view SA-Net (front)`.
    pub what: String,
    pub head: String,
    /// Percentage points: the margin over the baseline, or the drop under a degradation.
    pub value: f64,
    /// Margins must be `> limit`, drops `<= limit`.
    pub limit: f64,
    pub pass: bool,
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
    /// Gated variants, clean: each view's own classifier (accuracy %) and its mean gating
    /// weight (%), from the fold results that record them.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub experts: Vec<Row>,
    /// The paper's Tables I-IV for this domain (percent).
    pub paper: Vec<PaperRow>,
    /// The issue's acceptance margins, computed from `rows` and `robustness`.
    pub acceptance: Vec<Check>,
    /// Wall time of the run that wrote the report (fold results it reused not included).
    pub seconds: f64,
    /// Wall time of every run that computed the stored fold results (`results/runs.json`).
    #[serde(default)]
    pub wall_seconds: f64,
    /// Those runs (`results/runs.json`).
    #[serde(default)]
    pub runs: Vec<RunLog>,
    /// Per entry of `runs`, how many of the stored fold results it computed (a run's other
    /// results were recomputed and replaced by a later run).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub stored_by_run: Vec<usize>,
    /// Stored fold results whose run is not in `runs` (written before a result recorded its
    /// run, or by a run whose entry is gone).
    #[serde(default)]
    pub stored_unattributed: usize,
    /// Of the stored fold results counted in `stored_by_run` and `stored_unattributed`, those of
    /// variants a partial report leaves out: the runs computed them too, so the accounting of
    /// what was recomputed counts every variant in `results/`.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub stored_elsewhere: usize,
    /// Labels-only reference: the training folds' majority class per head.
    #[serde(default)]
    pub reference: Option<Row>,
    /// Masking domains: percent of the scored expert steps no camera has a box for (no view is
    /// present, so every network counts them wrong; the majority reference does not).
    #[serde(default)]
    pub unseen_percent: Option<f64>,
    /// Masking domains: how the per-expert boxes (every view, every episode) compare with the
    /// ground truth (`results/masking.json`).
    #[serde(default)]
    pub masking: Option<StoredMasking>,
    /// Sum of the stored folds' own wall times (training + scoring), whichever run made them.
    pub fold_seconds: f64,
    /// Folds trained at once.
    pub jobs: usize,
    /// Training hyper-parameters of every fold (the fold's seed is `seed + fold`).
    pub train: TrainConfig,
    /// Cross-validation: folds, dataset.
    pub folds: usize,
    pub dataset: String,
    pub command: String,
    pub notes: Vec<String>,
}

/// The masking statistics of a multi-expert dataset, as stored in `results/masking.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StoredMasking {
    /// [`data::Masking::describe`].
    pub masking: String,
    pub stats: data::MaskingStats,
}

/// The masking statistics over every view: from a loaded copy with every view, else stored,
/// else measured by loading the dataset once more.
fn masking_stats(
    spec: &DomainSpec,
    dataset: &Dataset,
    cfg: &CvConfig,
    out: &Path,
    loaded: &[data::Loaded],
) -> Result<Option<StoredMasking>, CvError> {
    if spec.n_experts() < 2 {
        return Ok(None);
    }
    let all: Vec<usize> = (0..spec.views.len()).collect();
    let path = out.join("results").join("masking.json");
    let masking = cfg.masking.describe();
    let stats = match loaded.iter().find(|l| l.views == all) {
        Some(l) => l.masking,
        None => {
            if let Ok(text) = std::fs::read_to_string(&path) {
                let stored: StoredMasking =
                    serde_json::from_str(&text).map_err(|e| io_err(&path, e))?;
                if stored.masking == masking {
                    return Ok(Some(stored));
                }
            }
            let s = setup(spec, &Variant::Mvsa, cfg.depth_clip_m)?;
            data::load(dataset, spec, &s.views, &s.preprocessing, &cfg.masking)?.masking
        }
    };
    let stored = StoredMasking { masking, stats };
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(|e| io_err(dir, e))?;
    }
    let text = serde_json::to_string_pretty(&stored).map_err(|e| io_err(&path, e))?;
    crate::write_atomic(&path, text.as_bytes()).map_err(|e| io_err(&path, e))?;
    Ok(Some(stored))
}

/// Trains and scores one fold of one variant.
#[allow(clippy::too_many_arguments)] // Private; `run`'s workers are its only caller.
fn run_fold(
    variant: &Variant,
    s: &crate::variants::Setup,
    data: &crate::data::Loaded,
    fold: usize,
    test: &[usize],
    cfg: &CvConfig,
    current: &FoldSetup,
    progress: bool,
) -> Result<FoldResult, CvError> {
    let test_eps = data.select(|source| test.contains(&source));
    let train_eps = data.select(|source| !test.contains(&source));
    let fold_started = std::time::Instant::now();
    let mut tc = cfg.train.clone();
    tc.seed = cfg.train.seed.wrapping_add(fold as u64);
    tracing::info!(variant = %variant, fold, "training");
    let (net, stats) = train::train(&s.net, data, &train_eps, &tc, progress)?;
    let valid = net.valid();
    // Clean and (MVSA-Net, with the study) each view under each degradation, in one pass.
    let kinds: &[(&str, Degrade)] = if cfg.robustness && *variant == Variant::Mvsa {
        &DEGRADATIONS
    } else {
        &[]
    };
    let StudyScores {
        clean, robustness, ..
    } = study(
        &valid,
        &s.net,
        data,
        &test_eps,
        &s.view_names,
        kinds,
        tc.seed,
        &train::Scoring::default(),
    )?;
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
        seconds: fold_started.elapsed().as_secs_f64(),
        run: None,
        setup: Some(current.clone()),
    })
}

/// What [`study`] measured: the clean scores, the degraded ones keyed `view:name` (as the fold
/// results and `score` store them), and every scored sample's outcome under each condition,
/// keyed `clean` and `view:name`.
pub(crate) struct StudyScores {
    pub clean: Scores,
    pub robustness: BTreeMap<String, Scores>,
    pub samples: BTreeMap<String, Vec<train::SampleOutcome>>,
}

/// Scores `net` clean and with each of `views` degraded by each of `kinds` (`(name, kind)`) in
/// one pass ([`train::evaluate_study`]).
#[allow(clippy::too_many_arguments)] // Crate-private; `run_fold` and `score` call it.
pub(crate) fn study<N: AsRef<str>>(
    net: &crate::nets::MvsaNet,
    cfg: &crate::nets::NetConfig,
    data: &crate::data::Loaded,
    episodes: &[usize],
    views: &[String],
    kinds: &[(N, Degrade)],
    seed: u64,
    scoring: &train::Scoring,
) -> Result<StudyScores, TrainError> {
    let degraded: Vec<(usize, Degrade)> = (0..views.len())
        .flat_map(|v| kinds.iter().map(move |(_, kind)| (v, *kind)))
        .collect();
    let study = train::evaluate_study(net, cfg, data, episodes, &degraded, seed, scoring)?;
    let keys = study_keys(views, kinds);
    let samples = std::iter::once(("clean".to_string(), study.clean_samples))
        .chain(keys.iter().cloned().zip(study.degraded_samples))
        .collect();
    Ok(StudyScores {
        clean: study.clean,
        robustness: keys.into_iter().zip(study.degraded).collect(),
        samples,
    })
}

/// The keys of [`study`]'s degraded scores, `view:name`, view by view.
fn study_keys<N: AsRef<str>>(views: &[String], kinds: &[(N, Degrade)]) -> Vec<String> {
    views
        .iter()
        .flat_map(|view| {
            kinds
                .iter()
                .map(move |(name, _)| format!("{view}:{}", name.as_ref()))
        })
        .collect()
}

/// Test episodes of each fold: episode `e` is in fold `e % folds`.
pub fn folds(episodes: usize, folds: usize) -> Vec<Vec<usize>> {
    (0..folds)
        .map(|f| (0..episodes).filter(|e| e % folds == f).collect())
        .collect()
}

/// The robustness study's conditions, each applied to one view at a time at test time only.
/// `noise` and `overexpose` are the study's first two; `strong_noise` and `bad_lighting` are the
/// severities nearest the paper's own (its Table III against Table I: noise costs its front-view
/// SA-Net 25 points on the mean, bad lighting 3.7; here sigma 0.5 costs a front-view SA-Net 22.9
/// and `0.2 + 1.5x` 1.9, trainer README, "Scoring in one pass; the study's severities against the
/// paper's"). `overexpose` is much harsher: it clips most of a view's pixels to white (the front
/// view's about two thirds, under the view-health check's limit since 2026-12-22).
pub(crate) const DEGRADATIONS: [(&str, Degrade); 5] = [
    ("noise", Degrade::Noise { sigma: 0.1 }),
    ("strong_noise", Degrade::Noise { sigma: 0.5 }),
    ("overexpose", Degrade::Overexpose),
    (
        "bad_lighting",
        Degrade::Exposure {
            offset: 0.2,
            gain: 1.5,
        },
    ),
    ("dead", Degrade::Dead),
];

fn io_err(path: &Path, e: impl std::fmt::Display) -> CvError {
    CvError::Io {
        path: path.to_owned(),
        reason: e.to_string(),
    }
}

/// Runs (or resumes) the cross-validation and writes `report.json` and `report.md` into `out`.
///
/// Every pending (variant, fold) pair goes into one queue that `jobs` worker threads drain, so
/// all cores stay busy to the end (a per-variant split of 5 folds over 2 workers would leave one
/// idle a third of the time). Each result is written as soon as it is done, so an interrupted
/// run loses only the folds in flight.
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
    let current = FoldSetup::of(spec, cfg, dataset);
    let mut results: BTreeMap<String, Vec<FoldResult>> = BTreeMap::new();
    let mut setups = Vec::with_capacity(cfg.variants.len());
    let mut tasks: Vec<(usize, usize)> = Vec::new();
    for (i, variant) in cfg.variants.iter().enumerate() {
        let s = setup(spec, variant, cfg.depth_clip_m)?.shaped_by(&cfg.train)?;
        let dir = result_dir(out, variant);
        for fold in 0..splits.len() {
            let path = dir.join(format!("fold{fold}.json"));
            match std::fs::read_to_string(&path) {
                Ok(text) => {
                    let r: FoldResult =
                        serde_json::from_str(&text).map_err(|e| io_err(&path, e))?;
                    match &r.setup {
                        Some(stored) if !stored.matches(&current) => {
                            return Err(CvError::Stale {
                                path,
                                differs: stored.differences(&current).join(", "),
                                stored: serde_json::to_string(stored).unwrap_or_default(),
                                current: serde_json::to_string(&current).unwrap_or_default(),
                            });
                        }
                        Some(stored) if stored.dataset.is_empty() => tracing::warn!(
                            path = %path.display(),
                            "reusing a fold result that does not record its dataset"
                        ),
                        Some(_) => {}
                        None => tracing::warn!(
                            path = %path.display(),
                            "reusing a fold result that does not record its configuration"
                        ),
                    }
                    if cfg.robustness && *variant == Variant::Mvsa {
                        let missing: Vec<String> = study_keys(&s.view_names, &DEGRADATIONS)
                            .into_iter()
                            .filter(|k| !r.robustness.contains_key(k))
                            .collect();
                        if !missing.is_empty() {
                            return Err(CvError::StudyChanged {
                                path,
                                missing: missing.join(", "),
                            });
                        }
                    }
                    results.entry(variant.to_string()).or_default().push(r);
                }
                Err(_) => tasks.push((i, fold)),
            }
        }
        setups.push(s);
    }
    // Longest first: a fold's cost grows with its view count (a single view costs about a third
    // of a 3-view network), so the queue's tail, where a worker may run alone while the other
    // has nothing left, holds the cheapest folds. The sort is stable, so the rest keep variant
    // then fold order; each result depends only on its (variant, fold), never on the order.
    tasks.sort_by_key(|&(i, _)| std::cmp::Reverse(setups[i].views.len()));
    // One loaded copy per distinct (views, preprocessing): MVSA-Net, no_gating and
    // no_state_action share theirs.
    let mut loaded: Vec<crate::data::Loaded> = Vec::new();
    let mut data_of = vec![usize::MAX; setups.len()];
    for &(i, _) in &tasks {
        if data_of[i] != usize::MAX {
            continue;
        }
        let s = &setups[i];
        data_of[i] = match loaded
            .iter()
            .position(|l| l.views == s.views && l.preprocessing == s.preprocessing)
        {
            Some(k) => k,
            None => {
                loaded.push(data::load(
                    dataset,
                    spec,
                    &s.views,
                    &s.preprocessing,
                    &cfg.masking,
                )?);
                loaded.len() - 1
            }
        };
        let dir = result_dir(out, &cfg.variants[i]);
        std::fs::create_dir_all(&dir).map_err(|e| io_err(&dir, e))?;
    }
    // This run's entry in runs.json is written before the first fold and updated after each,
    // so a run stopped before its end still states the wall time of the results it stored.
    let runs_path = out.join("results").join("runs.json");
    let mut runs: Vec<RunLog> = match std::fs::read_to_string(&runs_path) {
        Ok(text) => serde_json::from_str(&text).map_err(|e| io_err(&runs_path, e))?,
        Err(_) => Vec::new(),
    };
    let this_run = unix_now_ns();
    if !tasks.is_empty() {
        runs.push(RunLog {
            id: this_run,
            finished_unix_s: unix_now(),
            seconds: 0.0,
            folds_computed: 0,
            jobs: cfg.jobs,
            in_progress: true,
            machine: Some(Machine::this()),
        });
        write_runs(&runs_path, &runs)?;
    }
    let log = std::sync::Mutex::new(runs);
    let workers = cfg.jobs.max(1).min(tasks.len());
    let next = std::sync::atomic::AtomicUsize::new(0);
    let failed = std::sync::atomic::AtomicBool::new(false);
    let done: std::sync::Mutex<Vec<Result<FoldResult, CvError>>> =
        std::sync::Mutex::new(Vec::new());
    // burn-flex runs its kernels on rayon's global pool (one thread per core). Folds trained at
    // once on that one pool hand work to each other's threads and leave cores idle (2 folds on
    // 2 cores kept 1.77 of them busy), so each worker runs its folds on a pool of its own share
    // of the cores (one thread each for 2 folds on 2 cores). One worker keeps the global pool.
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let pools = if workers > 1 {
        (0..workers)
            .map(|k| {
                rayon::ThreadPoolBuilder::new()
                    .num_threads((cores / workers).max(1))
                    .thread_name(move |t| format!("cv-worker-{k}-{t}"))
                    .build()
                    .map(Some)
                    .map_err(|e| CvError::ThreadPool(e.to_string()))
            })
            .collect::<Result<Vec<_>, _>>()?
    } else {
        vec![None]
    };
    std::thread::scope(|scope| {
        for pool in &pools {
            let work = || {
                use std::sync::atomic::Ordering;
                while !failed.load(Ordering::SeqCst) {
                    let Some(&(i, fold)) = tasks.get(next.fetch_add(1, Ordering::SeqCst)) else {
                        break;
                    };
                    let variant = &cfg.variants[i];
                    let progress = cfg.progress && workers == 1;
                    let r = run_fold(
                        variant,
                        &setups[i],
                        &loaded[data_of[i]],
                        fold,
                        &splits[fold],
                        cfg,
                        &current,
                        progress,
                    )
                    .and_then(|mut r| {
                        r.run = Some(this_run);
                        let path = result_dir(out, variant).join(format!("fold{fold}.json"));
                        let text =
                            serde_json::to_string_pretty(&r).map_err(|e| io_err(&path, e))?;
                        crate::write_atomic(&path, text.as_bytes())
                            .map_err(|e| io_err(&path, e))?;
                        log_run(&log, &runs_path, started, 1, true)?;
                        Ok(r)
                    });
                    if r.is_err() {
                        failed.store(true, Ordering::SeqCst);
                    }
                    done.lock().unwrap_or_else(|p| p.into_inner()).push(r);
                }
            };
            scope.spawn(move || match pool {
                Some(pool) => pool.install(work),
                None => work(),
            });
        }
    });
    for r in done.into_inner().unwrap_or_else(|p| p.into_inner()) {
        let r = r?;
        results.entry(r.variant.clone()).or_default().push(r);
    }
    for v in results.values_mut() {
        v.sort_by_key(|r| r.fold);
    }
    let seconds = started.elapsed().as_secs_f64();
    if !tasks.is_empty() {
        log_run(&log, &runs_path, started, 0, false)?;
    }
    let runs = log.into_inner().unwrap_or_else(|p| p.into_inner());
    let mut report = aggregate(spec, cfg, &results, seconds);
    report.wall_seconds = runs.iter().fold(0.0, |acc, r| acc + r.seconds);
    report.stored_by_run = vec![0; runs.len()];
    let elsewhere = runs_of_other_variants(out, &cfg.variants);
    report.stored_elsewhere = elsewhere.len();
    let reported = cfg
        .variants
        .iter()
        .filter_map(|v| results.get(&v.to_string()))
        .flatten()
        .map(|r| r.run);
    for run in reported.chain(elsewhere) {
        let k = run.and_then(|id| runs.iter().position(|l| l.id != 0 && l.id == id));
        match k.and_then(|k| report.stored_by_run.get_mut(k)) {
            Some(n) => *n += 1,
            None => report.stored_unattributed += 1,
        }
    }
    report.runs = runs;
    report.reference = majority(spec, dataset, &splits, spec.window)?;
    report.unseen_percent = unseen(spec, dataset, spec.window);
    report.masking = masking_stats(spec, dataset, cfg, out, &loaded)?;
    report.command = cfg.command.clone();
    std::fs::create_dir_all(out).map_err(|e| io_err(out, e))?;
    let json = out.join("report.json");
    let text = serde_json::to_string_pretty(&report).map_err(|e| io_err(&json, e))?;
    crate::write_atomic(&json, text.as_bytes()).map_err(|e| io_err(&json, e))?;
    let md = out.join("report.md");
    let text = markdown(&report) + &status_rules_section(out);
    crate::write_atomic(&md, text.as_bytes()).map_err(|e| io_err(&md, e))?;
    Ok(report)
}

/// The onion-status comparison `mvsa-trainer onion-status` wrote into `out`, as a report
/// section; empty when there is none (a file that does not parse is left out with a warning).
fn status_rules_section(out: &Path) -> String {
    use crate::detector::status;
    if !out.join(status::JSON_FILE).is_file() {
        return String::new();
    }
    match status::read(out) {
        Ok(r) => format!(
            "\n## Onion status: detector rules against the classifier head\n\n{}",
            r.summary_markdown()
        ),
        Err(e) => {
            tracing::warn!(error = %e, "the onion-status comparison is left out of report.md");
            String::new()
        }
    }
}

/// One `evaluate` run that computed fold results (`<out>/results/runs.json`), so a report
/// assembled from several resumed runs still states the wall time they took together.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunLog {
    /// When the run started (unix nanoseconds), naming it in the fold results it computed
    /// ([`FoldResult::run`]); 0 in entries written before it was recorded.
    #[serde(default)]
    pub id: u64,
    /// When the entry was last written (the run's end, or its last finished fold result).
    pub finished_unix_s: u64,
    /// Wall time from the run's start to its end, or to its last finished fold result.
    pub seconds: f64,
    pub folds_computed: usize,
    pub jobs: usize,
    /// The run has not reached its end (it is running, or it was stopped or failed): its
    /// `seconds` run to its last finished fold result, and work in flight after that is not
    /// counted (a later run redoes it). Entries written before this field read as complete.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub in_progress: bool,
    /// The machine the run ran on; `None` in entries written before it was recorded.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub machine: Option<Machine>,
}

/// What a run can see of the machine it runs on, so a report's times say where they were
/// measured. It cannot see what else shared the cores.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Machine {
    /// The CPU's model name (`/proc/cpuinfo`), or "unknown CPU".
    pub cpu: String,
    /// The cores the process may use.
    pub cores: usize,
    /// The process's nice value, when the system reports it.
    pub nice: Option<i32>,
    /// The CPU's family, model and stepping and which of the vector extensions that decide the
    /// float kernels it has (`/proc/cpuinfo`), e.g. "family 25 model 1 stepping 1, avx2 fma":
    /// two machines of one model name can differ here. `None` in entries written before it was
    /// recorded (2026-12-22) or where the system does not report it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cpu_detail: Option<String>,
}

impl Machine {
    pub fn this() -> Machine {
        let cpuinfo = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
        let first = first_processor(&cpuinfo);
        let cpu = cpuinfo_field(first, "model name")
            .filter(|name| !name.is_empty())
            .unwrap_or_else(|| "unknown CPU".to_owned());
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        let nice = std::fs::read_to_string("/proc/self/stat")
            .ok()
            .and_then(|stat| nice_from_stat(&stat));
        let cpu_detail = cpu_detail_from_cpuinfo(&cpuinfo);
        Machine {
            cpu,
            cores,
            nice,
            cpu_detail,
        }
    }

    /// One line: "AMD EPYC (family 25 model 1 stepping 1, avx2 fma), 2 cores, nice 0".
    pub fn describe(&self) -> String {
        let cores = if self.cores == 1 { "core" } else { "cores" };
        let cpu = match &self.cpu_detail {
            Some(detail) => format!("{} ({detail})", self.cpu),
            None => self.cpu.clone(),
        };
        match self.nice {
            Some(nice) => format!("{cpu}, {} {cores}, nice {nice}", self.cores),
            None => format!("{cpu}, {} {cores}", self.cores),
        }
    }
}

/// The vector extensions [`Machine::cpu_detail`] lists when the CPU has them.
const CPU_FLAGS: [&str; 5] = ["avx2", "fma", "avx512f", "avx512_bf16", "amx_tile"];

/// The first processor's family, model and stepping and its [`CPU_FLAGS`] in a
/// `/proc/cpuinfo` text; `None` without any of them (another architecture's format).
fn cpu_detail_from_cpuinfo(text: &str) -> Option<String> {
    let first = first_processor(text);
    let field = |name: &str| cpuinfo_field(first, name);
    let ids: Vec<String> = [
        ("family", "cpu family"),
        ("model", "model"),
        ("stepping", "stepping"),
    ]
    .iter()
    .filter_map(|(label, key)| field(key).map(|v| format!("{label} {v}")))
    .collect();
    let flags: Vec<&str> = field("flags").map_or_else(Vec::new, |line| {
        let have: Vec<&str> = line.split_whitespace().collect();
        CPU_FLAGS
            .iter()
            .copied()
            .filter(|f| have.contains(f))
            .collect()
    });
    match (ids.is_empty(), flags.is_empty()) {
        (true, true) => None,
        (false, true) => Some(ids.join(" ")),
        (true, false) => Some(flags.join(" ")),
        (false, false) => Some(format!("{}, {}", ids.join(" "), flags.join(" "))),
    }
}

/// The first processor's block of a `/proc/cpuinfo` text (blocks are separated by a blank line).
fn first_processor(cpuinfo: &str) -> &str {
    cpuinfo.split("\n\n").next().unwrap_or_default()
}

/// The value of the line `name : value` in one processor's block, trimmed.
fn cpuinfo_field(block: &str, name: &str) -> Option<String> {
    block.lines().find_map(|l| {
        let (key, value) = l.split_once(':')?;
        (key.trim() == name).then(|| value.trim().to_owned())
    })
}

/// The nice value in a `/proc/<pid>/stat` line: the 19th field, the 17th after the command
/// name (which is in parentheses and may hold spaces).
fn nice_from_stat(stat: &str) -> Option<i32> {
    let (_, rest) = stat.rsplit_once(')')?;
    rest.split_whitespace().nth(16)?.parse().ok()
}

/// Where the runs ran, for the report's time line: "on <machine>" when one machine ran them
/// all, else each machine with the runs (numbered from 1) that ran there.
fn machines_line(runs: &[RunLog]) -> String {
    let mut groups: Vec<(Option<&Machine>, Vec<usize>)> = Vec::new();
    for (k, run) in runs.iter().enumerate() {
        match groups.iter_mut().find(|(m, _)| *m == run.machine.as_ref()) {
            Some((_, ks)) => ks.push(k + 1),
            None => groups.push((run.machine.as_ref(), vec![k + 1])),
        }
    }
    match groups.as_slice() {
        [] => "no run recorded".to_owned(),
        [(None, _)] => "machine not recorded".to_owned(),
        [(Some(m), _)] => format!("on {}", m.describe()),
        _ => {
            let each: Vec<String> = groups
                .iter()
                .map(|(m, ks)| {
                    let ks: Vec<String> = ks.iter().map(usize::to_string).collect();
                    let runs = if ks.len() == 1 { "run" } else { "runs" };
                    let m = m.map_or_else(|| "not recorded".to_owned(), Machine::describe);
                    format!("{m} ({runs} {})", ks.join(", "))
                })
                .collect();
            format!("machines: {}", each.join("; "))
        }
    }
}

fn unix_now_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}

fn unix_now() -> u64 {
    unix_now_ns() / 1_000_000_000
}

fn write_runs(path: &Path, runs: &[RunLog]) -> Result<(), CvError> {
    let text = serde_json::to_string_pretty(runs).map_err(|e| io_err(path, e))?;
    crate::write_atomic(path, text.as_bytes()).map_err(|e| io_err(path, e))
}

/// Brings this run's entry (the last) up to date: `computed` more fold results, the wall time
/// since `started`, and whether the run is still short of its end.
fn log_run(
    runs: &std::sync::Mutex<Vec<RunLog>>,
    path: &Path,
    started: std::time::Instant,
    computed: usize,
    in_progress: bool,
) -> Result<(), CvError> {
    let mut runs = runs.lock().unwrap_or_else(|p| p.into_inner());
    if let Some(run) = runs.last_mut() {
        run.folds_computed += computed;
        run.seconds = started.elapsed().as_secs_f64();
        run.finished_unix_s = unix_now();
        run.in_progress = in_progress;
    }
    write_runs(path, &runs)
}

/// The reference row "majority class of the training folds": per fold and head, the most
/// frequent class among the training episodes' scored steps, predicted for every scored test
/// step (labels only; what an accuracy means against the class balance).
pub fn majority(
    spec: &DomainSpec,
    dataset: &Dataset,
    splits: &[Vec<usize>],
    window: usize,
) -> Result<Option<Row>, CvError> {
    let classes: Vec<usize> = spec
        .state
        .iter()
        .map(|s| s.classes.len())
        .chain(std::iter::once(spec.action.classes.len()))
        .collect();
    let heads = classes.len();
    // Per episode: the scored steps' classes per head (state variables, then the action).
    let mut labels: Vec<Vec<Vec<usize>>> = Vec::new();
    for episode in dataset.episodes() {
        let mut per = Vec::new();
        for record in episode.steps.iter().skip(window.saturating_sub(1)) {
            let experts = record.classes(spec).map_err(|reason| CvError::Io {
                path: dataset.root().join("episodes").join(&episode.id),
                reason,
            })?;
            for e in experts {
                if let (Some(mut row), Some(action)) = (e.state, e.action) {
                    row.push(action);
                    per.push(row);
                }
            }
        }
        labels.push(per);
    }
    let mut per_fold = Vec::new();
    for test in splits {
        let mut counts: Vec<Vec<usize>> = classes.iter().map(|&c| vec![0; c]).collect();
        for (e, per) in labels.iter().enumerate() {
            if test.contains(&e) {
                continue;
            }
            for row in per {
                for (h, &c) in row.iter().enumerate().take(heads) {
                    if let Some(n) = counts[h].get_mut(c) {
                        *n += 1;
                    }
                }
            }
        }
        let guess: Vec<usize> = counts
            .iter()
            .map(|c| {
                c.iter()
                    .enumerate()
                    .max_by_key(|(_, n)| **n)
                    .map(|(k, _)| k)
                    .unwrap_or(0)
            })
            .collect();
        let test_rows: Vec<&Vec<usize>> = test.iter().flat_map(|&e| &labels[e]).collect();
        if test_rows.is_empty() {
            continue;
        }
        per_fold.push(
            (0..heads)
                .map(|h| {
                    let hit = test_rows.iter().filter(|r| r[h] == guess[h]).count();
                    100.0 * hit as f64 / test_rows.len() as f64
                })
                .collect::<Vec<f64>>(),
        );
    }
    Ok((!per_fold.is_empty()).then(|| {
        row(
            "majority class of the training folds (reference)".into(),
            &per_fold,
        )
    }))
}

/// Percent of scored expert steps without a box for the expert in any camera (masking domains).
fn unseen(spec: &DomainSpec, dataset: &Dataset, window: usize) -> Option<f64> {
    if spec.n_experts() < 2 {
        return None;
    }
    let (mut total, mut none) = (0usize, 0usize);
    for episode in dataset.episodes() {
        for record in episode.steps.iter().skip(window.saturating_sub(1)) {
            let Ok(classes) = record.classes(spec) else {
                continue;
            };
            for (name, c) in spec.experts.names.iter().zip(&classes) {
                if c.state.is_none() || c.action.is_none() {
                    continue;
                }
                total += 1;
                let seen = record.cameras.values().any(|c| {
                    c.boxes
                        .iter()
                        .any(|b| b.id.as_deref() == Some(name.as_str()))
                });
                if !seen {
                    none += 1;
                }
            }
        }
    }
    (total > 0).then(|| 100.0 * none as f64 / total as f64)
}

/// The run each stored fold result of a variant not in `reported` names (`None`: it names
/// none, or it cannot be read, which is logged). A partial report's runs computed those too.
fn runs_of_other_variants(out: &Path, reported: &[Variant]) -> Vec<Option<u64>> {
    #[derive(Deserialize)]
    struct RunOf {
        #[serde(default)]
        run: Option<u64>,
    }
    let reported: Vec<PathBuf> = reported.iter().map(|v| result_dir(out, v)).collect();
    let Ok(dirs) = std::fs::read_dir(out.join("results")) else {
        return Vec::new();
    };
    let mut paths: Vec<PathBuf> = dirs
        .flatten()
        .map(|d| d.path())
        .filter(|d| d.is_dir() && !reported.contains(d))
        .filter_map(|d| std::fs::read_dir(d).ok())
        .flatten()
        .flatten()
        .map(|f| f.path())
        .filter(|f| {
            f.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with("fold") && n.ends_with(".json"))
        })
        .collect();
    paths.sort();
    paths
        .iter()
        .map(|path| {
            let run = std::fs::read_to_string(path)
                .map_err(|e| e.to_string())
                .and_then(|t| serde_json::from_str::<RunOf>(&t).map_err(|e| e.to_string()));
            match run {
                Ok(r) => r.run,
                Err(e) => {
                    tracing::warn!(path = %path.display(), error = %e, "stored fold result not read for the run accounting");
                    None
                }
            }
        })
        .collect()
}

fn is_zero(n: &usize) -> bool {
    *n == 0
}

fn result_dir(out: &Path, variant: &Variant) -> PathBuf {
    out.join("results")
        .join(variant.to_string().replace(':', "_"))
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
    cfg: &CvConfig,
    results: &BTreeMap<String, Vec<FoldResult>>,
    seconds: f64,
) -> Report {
    let mut rows = Vec::new();
    let mut robustness = Vec::new();
    let mut experts = Vec::new();
    let mut fold_seconds = 0.0;
    for variant in &cfg.variants {
        let key = variant.to_string();
        let Some(folds) = results.get(&key) else {
            continue;
        };
        fold_seconds += folds.iter().map(|f| f.seconds).sum::<f64>();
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
        experts.extend(expert_rows(spec, variant, folds));
    }
    let mut heads: Vec<String> = spec.state.iter().map(|s| s.name.clone()).collect();
    heads.push("action".into());
    let mut notes = vec![
        "Robustness: one view degraded at test time only. noise: Gaussian noise of sigma 0.1 on \
         all input channels (inputs in [0, 1]); strong_noise: sigma 0.5 (it costs a front-view \
         SA-Net here about what the paper's noise costs its own, 23 points on the mean of the \
         heads against 25); \
         overexpose: min(1, 0.4 + 2x) on RGB, which clips most of a view's pixels to white; \
         bad_lighting: min(1, 0.2 + 1.5x) on RGB (near the paper's bad \
         lighting, which costs its front-view SA-Net 3.7 points on the mean); dead: the view is \
         absent."
            .to_owned(),
        if spec.n_experts() > 1 {
            "The view-health check (mvsa_model::health) is off here: the inputs are masked per \
             expert, so a view's frame is not judged."
                .to_owned()
        } else {
            let limits = train::Scoring::default().health;
            format!(
                "A frame the view-health check (mvsa_model::health) judges unfit, more than {:.0} % \
                 of its pixels clipped to white on R, G and B or its RGB flat (standard deviation \
                 under {:.5}), is an absent view in scoring (after the degradation), as in the \
                 fusion server; training keeps its degraded frames.",
                100.0 * limits.max_saturated_fraction,
                limits.min_rgb_std
            )
        },
        "Not implemented: the paper's two-stream VGG-Net action baseline (Tables I and II). It \
         needs optical-flow input and a VGG-16 per stream; neither a flow pipeline nor a VGG-sized \
         network fits this CPU-only training budget (one VGG-16 forward pass at 224x224 is about \
         15 GMAC, some 300 times the cost of an MVSA-Net view here), so its rows are the paper's \
         only."
            .to_owned(),
    ];
    let missing: Vec<String> = crate::variants::all_variants(spec)
        .iter()
        .filter(|v| !results.contains_key(&v.to_string()))
        .map(|v| display_name(&v.to_string()))
        .collect();
    if !missing.is_empty() {
        notes.push(format!(
            "Partial report: it has no rows for {} (not requested with `--variants`, or no fold \
             result stored yet); their margins are not checked. The full report is the one \
             `scripts/reproduce-models.sh` writes.",
            missing.join(", ")
        ));
    }
    if spec.n_experts() > 1 {
        notes.push(format!(
            "Masking paradigm: one masked frame per expert ({}), masked with {} in training \
             and in scoring; each expert is one sample, and a step where no camera has a box for \
             the expert has no view present and counts as wrong.",
            spec.experts.names.join(", "),
            cfg.masking.describe()
        ));
        if let data::Masking::Detector(experts) = &cfg.masking {
            // What it was trained on, from its card (a card this trainer did not write may
            // lack it: then the note says so).
            let trained_on = crate::detector::DetectorCard::read(&experts.detector).map_or_else(
                |e| format!("(its card does not say: {e})"),
                |card| {
                    format!(
                        "on the episodes {} of {}",
                        card.training.episodes.join(", "),
                        card.training.dataset
                    )
                },
            );
            notes.push(format!(
                "The detector is trained once, not per fold, {trained_on}: a fold's test episode \
                 may be among its training images where those episodes overlap this dataset's \
                 (boxes only; it never sees a state or action label). The trackers start afresh \
                 at every episode."
            ));
        }
    }
    // Stored folds are reused as they are: say so if any was trained with another step count.
    let mut other_steps: Vec<String> = results
        .iter()
        .flat_map(|(v, folds)| folds.iter().map(move |f| (v, f)))
        .filter(|(_, f)| f.train.steps != cfg.train.steps)
        .map(|(v, f)| format!("{v} fold {} ({} steps)", f.fold, f.train.steps))
        .collect();
    if !other_steps.is_empty() {
        other_steps.sort();
        notes.push(format!(
            "Warning: these stored fold results were trained with another step count than the \
             {} above: {}.",
            cfg.train.steps,
            other_steps.join(", ")
        ));
    }
    let acceptance = acceptance(&heads, &rows, &robustness);
    Report {
        domain: spec.name.clone(),
        spec_digest: spec.digest(),
        heads,
        rows,
        robustness,
        experts,
        paper: paper_rows(&spec.name),
        acceptance,
        seconds,
        wall_seconds: 0.0,
        runs: Vec::new(),
        stored_by_run: Vec::new(),
        stored_unattributed: 0,
        stored_elsewhere: 0,
        reference: None,
        unseen_percent: None,
        masking: None,
        fold_seconds,
        jobs: cfg.jobs,
        train: cfg.train.clone(),
        folds: cfg.folds,
        dataset: cfg.dataset.clone(),
        command: String::new(),
        notes,
    }
}

/// A gated variant's experts over the folds that record them: per view, its own classifier's
/// accuracy and its mean gating weight (both %).
fn expert_rows(spec: &DomainSpec, variant: &Variant, folds: &[FoldResult]) -> Vec<Row> {
    let recorded: Vec<&FoldResult> = folds.iter().filter(|f| !f.clean.views.is_empty()).collect();
    let Some(first) = recorded.first() else {
        return Vec::new();
    };
    // Only gated variants record experts, and those have every view of the spec.
    let name = display_name(&variant.to_string());
    let mut out = Vec::new();
    for (n, view) in spec
        .views
        .iter()
        .map(|v| &v.name)
        .enumerate()
        .take(first.clean.views.len())
    {
        let of = |pick: fn(&train::ViewScores) -> &Vec<f64>| -> Vec<Vec<f64>> {
            recorded
                .iter()
                .filter_map(|f| f.clean.views.get(n))
                .map(|v| pick(v).iter().map(|x| 100.0 * x).collect())
                .collect()
        };
        out.push(row(format!("{name}: {view} alone"), &of(|v| &v.accuracy)));
        out.push(row(
            format!("{name}: {view} gating weight"),
            &of(|v| &v.gate),
        ));
    }
    out
}

/// The issue's acceptance margins: MVSA-Net above every single view and the no-gating ablation
/// on every head; with one view noisy or overexposed at most 3 points lost on any head, with one
/// view dead at most 5.
pub fn acceptance(heads: &[String], rows: &[Row], robustness: &[Row]) -> Vec<Check> {
    let mvsa_name = display_name("mvsa");
    let Some(mvsa) = rows.iter().find(|r| r.name == mvsa_name) else {
        return Vec::new();
    };
    let mut checks = Vec::new();
    let baseline_names = [display_name("no_gating")];
    for base in rows
        .iter()
        .filter(|r| r.name.starts_with("single-view SA-Net") || baseline_names.contains(&r.name))
    {
        for (h, head) in heads.iter().enumerate() {
            let value = mvsa.mean[h] - base.mean[h];
            checks.push(Check {
                what: format!("{} - {}", mvsa.name, base.name),
                head: head.clone(),
                value,
                limit: 0.0,
                pass: value > 0.0,
            });
        }
    }
    let prefix = format!("{mvsa_name}, ");
    for r in robustness {
        let Some(cond) = r.name.strip_prefix(&prefix) else {
            continue;
        };
        let limit = if cond.ends_with(":dead") { 5.0 } else { 3.0 };
        for (h, head) in heads.iter().enumerate() {
            let value = mvsa.mean[h] - r.mean[h];
            checks.push(Check {
                what: format!("drop with {cond}"),
                head: head.clone(),
                value,
                limit,
                pass: value <= limit,
            });
        }
    }
    checks
}

/// Means and standard deviations of one paper row, `None` where the paper has no figure.
type Figures = ([Option<f64>; 4], [Option<f64>; 4]);

/// The paper's Tables I-IV (percent; standard deviations as published).
fn paper_rows(domain: &str) -> Vec<PaperRow> {
    let r =
        |name: &str, ours: Option<&str>, mean: [Option<f64>; 4], std: [Option<f64>; 4]| PaperRow {
            name: name.into(),
            ours: ours.map(display_name),
            mean: mean.to_vec(),
            std: std.to_vec(),
        };
    let all = |m: [f64; 4], s: [f64; 4]| (m.map(Some), s.map(Some));
    let action = |m: f64, s: f64| ([None, None, None, Some(m)], [None, None, None, Some(s)]);
    let rows: Vec<(&str, Option<&str>, Figures)> = match domain {
        "onion_sorting" => vec![
            (
                "Single-view SA-Net (front view)",
                Some("single_view:front"),
                all([85.70, 91.02, 40.06, 93.70], [0.1, 0.1, 0.2, 0.1]),
            ),
            (
                "Single-view SA-Net (side view)",
                Some("single_view:side"),
                all([86.24, 90.83, 39.40, 91.44], [0.1, 0.1, 0.2, 0.1]),
            ),
            (
                "Single-view SA-Net (top-down view)",
                Some("single_view:top"),
                all([72.09, 72.76, 59.27, 80.07], [0.3, 0.3, 0.7, 0.2]),
            ),
            ("Two-Stream VGG-Net (front view)", None, action(80.92, 0.1)),
            ("Two-Stream VGG-Net (side view)", None, action(76.26, 0.2)),
            (
                "Two-Stream VGG-Net (top-down view)",
                None,
                action(69.51, 0.2),
            ),
            ("Two-Stream VGG-Net (multi-view)", None, action(80.92, 0.1)),
            (
                "MVSA-Net without gating network",
                Some("no_gating"),
                all([87.15, 92.11, 64.24, 95.66], [0.1, 0.1, 0.2, 0.1]),
            ),
            (
                "MVSA-Net",
                Some("mvsa"),
                all([89.84, 95.68, 68.21, 97.67], [0.1, 0.1, 0.2, 0.1]),
            ),
            (
                "MVSA-Net w/o connection between state & action networks",
                Some("no_state_action"),
                all([89.84, 95.68, 68.21, 93.20], [0.1, 0.2, 0.3, 0.1]),
            ),
            (
                "MVSA-Net w/o depth channel",
                Some("no_depth"),
                all([83.96, 87.90, 68.21, 89.78], [0.7, 0.9, 1.0, 0.7]),
            ),
            (
                "SA-Net w/ noise (front view)",
                None,
                all([62.79, 68.44, 0.0, 79.23], [1.5, 1.2, 0.0, 1.1]),
            ),
            (
                "Multi-view ablation w/ noise",
                None,
                all([86.05, 87.71, 62.58, 90.87], [0.3, 0.3, 0.4, 0.2]),
            ),
            (
                "MVSA-Net w/ noise",
                None,
                all([88.70, 89.69, 65.23, 92.97], [0.2, 0.3, 0.3, 0.2]),
            ),
            (
                "SA-Net w/ bad lighting (front view)",
                None,
                all([84.17, 89.20, 31.79, 90.51], [0.1, 0.2, 1.5, 0.2]),
            ),
            (
                "MVSA-Net without gating network w/ bad lighting",
                None,
                all([86.36, 90.02, 68.02, 92.88], [0.1, 0.2, 0.2, 0.2]),
            ),
            (
                "MVSA-Net w/ bad lighting",
                None,
                all([89.04, 90.70, 68.02, 92.88], [0.1, 0.1, 0.2, 0.2]),
            ),
        ],
        "patrol" => vec![
            (
                "Single-view SA-Net (Cam 1)",
                Some("single_view:cam1"),
                all([19.72, 16.58, 18.29, 18.37], [0.1, 0.1, 0.6, 0.1]),
            ),
            (
                "Single-view SA-Net (Cam 2)",
                Some("single_view:cam2"),
                all([59.87, 67.04, 64.60, 65.93], [0.3, 0.3, 0.5, 0.2]),
            ),
            ("Two-Stream VGG-Net (Cam 1)", None, action(14.18, 0.4)),
            ("Two-Stream VGG-Net (Cam 2)", None, action(52.95, 0.9)),
            ("Two-Stream VGG-Net (multi-view)", None, action(84.86, 0.4)),
            (
                "MVSA-Net without gating network",
                Some("no_gating"),
                all([90.48, 92.91, 93.12, 93.09], [0.1, 0.2, 0.2, 0.2]),
            ),
            (
                "MVSA-Net",
                Some("mvsa"),
                all([94.66, 97.03, 97.88, 96.72], [0.1, 0.1, 0.2, 0.1]),
            ),
            (
                "MVSA-Net w/o connection between state & action networks",
                Some("no_state_action"),
                all([94.66, 97.03, 97.88, 91.72], [0.2, 0.3, 0.2, 0.3]),
            ),
            (
                "MVSA-Net w/o depth channel",
                Some("no_depth"),
                all([86.49, 90.81, 92.33, 90.26], [0.7, 0.7, 1.8, 1.0]),
            ),
            (
                "SA-Net w/ noise (Cam 1)",
                None,
                all([14.45, 12.64, 14.90, 15.53], [1.0, 0.8, 2.1, 1.9]),
            ),
            (
                "Multi-view ablation w/ noise",
                None,
                all([88.29, 89.87, 92.33, 90.45], [0.5, 0.5, 0.9, 1.2]),
            ),
            (
                "MVSA-Net w/ noise",
                None,
                all([90.36, 92.83, 95.13, 93.08], [0.5, 0.3, 0.9, 0.9]),
            ),
            (
                "SA-Net w/ bad lighting (Cam 1)",
                None,
                all([19.04, 15.78, 16.98, 16.94], [1.2, 1.1, 1.9, 1.7]),
            ),
            (
                "MVSA-Net without gating network w/ bad lighting",
                None,
                all([89.90, 90.52, 92.66, 92.07], [0.4, 0.3, 0.7, 0.9]),
            ),
            (
                "MVSA-Net w/ bad lighting",
                None,
                all([92.85, 95.11, 96.29, 94.05], [0.4, 0.3, 0.4, 0.7]),
            ),
        ],
        _ => Vec::new(),
    };
    rows.into_iter()
        .map(|(name, ours, (mean, std))| r(name, ours, mean, std))
        .collect()
}

fn cell(mean: f64, std: f64) -> String {
    format!("{mean:.2} ± {std:.2}")
}

fn table(heads: &[String], rows: &[Row]) -> String {
    let mut s = header("model", heads);
    for r in rows {
        let cells: Vec<String> = r
            .mean
            .iter()
            .zip(&r.std)
            .map(|(m, sd)| cell(*m, *sd))
            .collect();
        s.push_str(&format!("| {} | {} |\n", r.name, cells.join(" | ")));
    }
    s
}

/// A markdown table's header row (`first`, then one column per head) and its rule.
fn header(first: &str, heads: &[String]) -> String {
    format!(
        "| {first} | {} |\n| --- |{}\n",
        heads.join(" | "),
        " --- |".repeat(heads.len())
    )
}

fn paper_table(heads: &[String], rows: &[PaperRow]) -> String {
    let mut s = header("model (paper)", heads);
    for r in rows {
        let cells: Vec<String> = r
            .mean
            .iter()
            .zip(&r.std)
            .map(|(m, sd)| match (m, sd) {
                (Some(m), Some(sd)) => cell(*m, *sd),
                _ => "-".into(),
            })
            .collect();
        s.push_str(&format!("| {} | {} |\n", r.name, cells.join(" | ")));
    }
    s
}

/// Our rows with the paper's matching figure beside each cell.
fn side_by_side(heads: &[String], rows: &[Row], paper: &[PaperRow]) -> String {
    let mut s = header("model", heads);
    for r in rows {
        let theirs = paper.iter().find(|p| p.ours.as_deref() == Some(&r.name));
        let cells: Vec<String> = (0..heads.len())
            .map(|h| {
                let paper = theirs
                    .and_then(|p| p.mean.get(h).copied().flatten())
                    .map(|p| format!("{p:.2}"))
                    .unwrap_or_else(|| "-".into());
                format!("{:.2} / {paper}", r.mean[h])
            })
            .collect();
        s.push_str(&format!("| {} | {} |\n", r.name, cells.join(" | ")));
    }
    s
}

fn deltas(heads: &[String], rows: &[Row], robustness: &[Row]) -> String {
    let Some(mvsa) = rows.iter().find(|r| r.name == display_name("mvsa")) else {
        return String::new();
    };
    let mut s = header("condition", heads);
    for r in robustness {
        let cells: Vec<String> = (0..heads.len())
            .map(|h| format!("{:+.2}", r.mean[h] - mvsa.mean[h]))
            .collect();
        s.push_str(&format!("| {} | {} |\n", r.name, cells.join(" | ")));
    }
    s
}

/// The paper's degraded MVSA-Net rows (`MVSA-Net w/ ...`) against its clean MVSA-Net row, as
/// [`deltas`] gives ours; empty when the paper has no such rows for the domain.
fn paper_deltas(heads: &[String], paper: &[PaperRow]) -> String {
    let Some(clean) = paper
        .iter()
        .find(|p| p.ours.as_deref() == Some(display_name("mvsa").as_str()))
    else {
        return String::new();
    };
    let degraded: Vec<&PaperRow> = paper
        .iter()
        .filter(|p| p.ours.is_none() && p.name.starts_with("MVSA-Net w/ "))
        .collect();
    if degraded.is_empty() {
        return String::new();
    }
    let mut s = header("condition (paper)", heads);
    for r in degraded {
        let cells: Vec<String> = (0..heads.len())
            .map(|h| {
                match (
                    r.mean.get(h).copied().flatten(),
                    clean.mean.get(h).copied().flatten(),
                ) {
                    (Some(d), Some(c)) => format!("{:+.2}", d - c),
                    _ => "-".into(),
                }
            })
            .collect();
        s.push_str(&format!("| {} | {} |\n", r.name, cells.join(" | ")));
    }
    s
}

/// Which runs computed the stored fold results, when there is more than one run or a stored
/// result does not say: a result recomputed by a later run has its work counted twice in the
/// runs' wall time, so the paragraph also bounds what a regeneration from nothing takes.
fn run_accounting(report: &Report) -> String {
    let unattributed = report.stored_unattributed;
    if report.runs.len() <= 1 && unattributed == 0 {
        return String::new();
    }
    let mut s = String::new();
    // Listed when some stored result names its run (all of them, but for old results).
    let attributed = report.stored_by_run.len() == report.runs.len()
        && report.stored_by_run.iter().any(|&n| n > 0);
    if attributed {
        let per_run: Vec<String> = report
            .runs
            .iter()
            .zip(&report.stored_by_run)
            .enumerate()
            .map(|(k, (r, stored))| {
                format!(
                    "{} {}, {} computed, {stored} stored",
                    k + 1,
                    hms(r.seconds),
                    r.folds_computed
                )
            })
            .collect();
        s.push_str(&format!("By run: {}.", per_run.join("; ")));
    }
    if unattributed > 0 {
        s.push_str(&format!(
            "{}{unattributed} stored fold result{} no run in `results/runs.json` (written before \
             a result recorded its run, or by a run whose entry is gone).",
            if s.is_empty() { "" } else { " " },
            if unattributed == 1 {
                " names"
            } else {
                "s name"
            },
        ));
    }
    if report.stored_elsewhere > 0 {
        s.push_str(&format!(
            " The stored results counted include {} of variants this report leaves out.",
            report.stored_elsewhere
        ));
    }
    let computed: usize = report.runs.iter().map(|r| r.folds_computed).sum();
    let stored: usize = report.stored_by_run.iter().sum::<usize>() + unattributed;
    if computed > stored {
        s.push_str(&format!(
            " At least {} of the fold results the runs computed were recomputed by a later run, \
             so the wall time above counts their work twice.",
            computed - stored
        ));
    }
    if report.jobs > 0 {
        s.push_str(&format!(
            " A regeneration from nothing, {} folds at once, takes at least the stored folds' \
             own wall times over {}: {}.",
            report.jobs,
            report.jobs,
            hms(report.fold_seconds / report.jobs as f64)
        ));
    }
    s.trim_start().to_owned() + "\n\n"
}

fn hms(seconds: f64) -> String {
    let s = seconds.round() as u64;
    format!("{}h {:02}m {:02}s", s / 3600, s / 60 % 60, s % 60)
}

/// The report as markdown.
pub fn markdown(report: &Report) -> String {
    let t = &report.train;
    let mut s = format!(
        "# MVSA-Net evaluation: {}\n\nDomain spec digest `{}`. Accuracy in percent, mean ± standard deviation over {} folds \
         (cross-validation by episode: episode `e` is tested in fold `e % {}`).\n\n",
        report.domain,
        report.spec_digest,
        report.rows.first().map(|r| r.folds).unwrap_or(0),
        report.folds,
    );
    let expert_loss = if t.experts_on_own_loss() {
        "gated experts on their own loss at full weight".to_owned()
    } else {
        format!("auxiliary per-view loss weight {}", t.aux_weight)
    };
    s.push_str(&format!(
        "Dataset: {}. Training per fold: {} Adam steps of {} runs x {} samples, lr {}, \
         weight decay {}, view dropout {}, {expert_loss}, one view degraded (noise of sigma \
         0.03-{}, or exposure) in a fraction {} of the training runs, seed {} + fold.\n\n",
        report.dataset,
        t.steps,
        t.runs_per_step,
        t.samples_per_run,
        t.learning_rate,
        t.weight_decay,
        t.view_dropout,
        t.noise_sigma_max(),
        t.degrade_prob,
        t.seed,
    ));
    let mut options: Vec<String> = [
        (
            t.independent_experts,
            "independent experts (the fused loss trains only the gates)",
        ),
        (
            t.correctness_gate,
            "gates trained on each expert's correctness (binary cross-entropy)",
        ),
        (
            t.clean_experts,
            "views degraded in training train only the gate, not their experts",
        ),
        (
            t.experts_see_dropped_views,
            "views taken away by view dropout still train their own experts",
        ),
        (t.per_variable_gating, "one state gate per variable"),
        (t.quality_features, "frame statistics in the features"),
        (
            t.state_bn_every_conv,
            "batch norm after every state convolution",
        ),
        (
            t.recalibrate_bn,
            "batch norm statistics re-estimated on clean training windows after training",
        ),
        (
            t.cosine_lr,
            "learning rate decayed along a cosine to 5 % of it",
        ),
    ]
    .into_iter()
    .filter(|(on, _)| *on)
    .map(|(_, what)| what.to_owned())
    .collect();
    if t.gate_holdout > 0.0 {
        options.push(format!(
            "gates trained on {:.0} % of the time blocks of {} steps, experts on the rest",
            100.0 * t.gate_holdout,
            train::GATE_BLOCK_STEPS
        ));
    }
    if let Some(stride) = t.state_conv1_stride {
        options.push(format!("first state convolution at stride {stride}"));
    }
    if t.state_extra_samples > 0 {
        options.push(format!(
            "{} extra frames per view per step train each view's own state classifier",
            t.state_extra_samples
        ));
    }
    if let (true, Some(passes)) = (t.recalibrate_bn, t.bn_passes) {
        options.push(format!("{passes} passes of the batch norm re-estimate"));
    }
    if !options.is_empty() {
        s.push_str(&format!("Training options: {}.\n\n", options.join("; ")));
    }
    let jobs: Vec<String> = report.runs.iter().map(|r| r.jobs.to_string()).collect();
    let logged: usize = report.runs.iter().map(|r| r.folds_computed).sum();
    // A run stopped before its end stores the folds it finished but not its wall time.
    let stored: usize = report.rows.iter().map(|r| r.folds).sum();
    let stopped = report.runs.iter().filter(|r| r.in_progress).count();
    let stopped = match stopped {
        0 => String::new(),
        1 => "; 1 run stopped before its end, timed to its last stored result".to_owned(),
        n => format!("; {n} runs stopped before their end, timed to their last stored results"),
    };
    let unlogged = if stored > logged {
        format!(
            "; at least {} of the {} stored results were computed by runs stopped before their \
             end, whose wall time is not recorded",
            stored - logged,
            stored
        )
    } else {
        String::new()
    };
    s.push_str(&format!(
        "Time ({}; whether other work shared the cores is not recorded): \
         {} of wall time ({:.0} s) in {} run{} of `evaluate`, which computed {} fold result{} \
         ({} fold{} at once){stopped}{unlogged}; the folds' own wall times (training + scoring) sum to {} \
         ({:.0} s).\n\n",
        machines_line(&report.runs),
        hms(report.wall_seconds),
        report.wall_seconds,
        report.runs.len(),
        if report.runs.len() == 1 { "" } else { "s" },
        logged,
        if logged == 1 { "" } else { "s" },
        if jobs.is_empty() {
            "-".to_owned()
        } else {
            jobs.join(", ")
        },
        if jobs.len() == 1 && jobs[0] == "1" {
            ""
        } else {
            "s"
        },
        hms(report.fold_seconds),
        report.fold_seconds,
    ));
    s.push_str(&run_accounting(report));
    if !report.command.is_empty() {
        s.push_str(&format!(
            "Written by:\n\n```sh\n{}\n```\n\nRegenerate the full reports with \
             `scripts/reproduce-models.sh` (datasets, shipped models and both reports); it runs \
             `evaluate` with every variant.\n\n",
            report.command
        ));
    }
    for note in &report.notes {
        s.push_str(&format!("{note}\n\n"));
    }
    if let Some(p) = report.unseen_percent {
        s.push_str(&format!(
            "The simulator's ground truth has no box for the expert in any camera in {p:.2} % \
             of the scored expert steps. A step with no box in any view has no view present and \
             every network counts it wrong, while the labels-only majority reference row scores \
             it, so the networks' reachable accuracy is about {:.1} % (with a detector, its \
             misses and false boxes move this a little).\n\n",
            100.0 - p
        ));
    }
    if let Some(m) = &report.masking {
        let st = &m.stats;
        let pct = |n: usize, of: usize| 100.0 * n as f64 / of.max(1) as f64;
        s.push_str(&format!(
            "Masking with {}: of {} (expert, step, view) frames, the ground truth has the expert \
             in {} ({:.1} %); the expert was found in {} ({:.1} % of the ground truth's), with \
             the box on the right expert in {} ({:.1} % of those found) and on the other expert \
             (an identity swap) in {} ({:.1} %); {} detector errors.\n\n",
            m.masking,
            st.frames,
            st.truth,
            pct(st.truth, st.frames),
            st.found,
            pct(st.found, st.truth),
            st.correct,
            pct(st.correct, st.found),
            st.swapped,
            pct(st.swapped, st.found),
            st.errors
        ));
    }
    s.push_str("## Ours\n\n");
    let mut rows = report.rows.clone();
    rows.extend(report.reference.clone());
    s.push_str(&table(&report.heads, &rows));
    if !report.paper.is_empty() {
        s.push_str("\n## Ours beside the paper (ours / paper, mean accuracy %)\n\n");
        s.push_str(&side_by_side(&report.heads, &report.rows, &report.paper));
    }
    if !report.robustness.is_empty() {
        s.push_str("\n## Robustness: one view degraded at test time\n\n");
        s.push_str(&table(&report.heads, &report.robustness));
        s.push_str("\nChange against clean MVSA-Net (percentage points):\n\n");
        s.push_str(&deltas(&report.heads, &report.rows, &report.robustness));
        let theirs = paper_deltas(&report.heads, &report.paper);
        if !theirs.is_empty() {
            s.push_str(
                "\nThe paper's MVSA-Net under its own robustness study (one stream noisy or \
                 badly lit; it has no dead camera), change against its clean MVSA-Net \
                 (percentage points, from Tables III and IV):\n\n",
            );
            s.push_str(&theirs);
        }
    }
    if !report.experts.is_empty() {
        s.push_str(
            "\n## The gated mixture's experts (clean)\n\nEach view's own classifier scored alone \
             (accuracy %) and the mean weight the gating network gives it (%): a fused head \
             below its best expert means the gate weights the wrong view.\n\n",
        );
        s.push_str(&table(&report.heads, &report.experts));
    }
    if !report.acceptance.is_empty() {
        let failed: Vec<&Check> = report.acceptance.iter().filter(|c| !c.pass).collect();
        s.push_str(&format!(
            "\n## Acceptance margins\n\nMVSA-Net must beat every single view and the no-gating \
             ablation on every head (margin > 0), and lose at most 3 points with one view noisy \
             or overexposed, at most 5 with one view dead. {} of {} checks pass.\n\n",
            report.acceptance.len() - failed.len(),
            report.acceptance.len()
        ));
        let mvsa = report.rows.iter().find(|r| r.name == display_name("mvsa"));
        if let (Some(m), Some(reference)) = (mvsa, &report.reference) {
            let unlearned: Vec<&str> = report
                .heads
                .iter()
                .enumerate()
                .filter(|(h, _)| m.mean[*h] < reference.mean[*h] + 5.0)
                .map(|(_, head)| head.as_str())
                .collect();
            if !unlearned.is_empty() {
                s.push_str(&format!(
                    "Caution: clean MVSA-Net is below or within 5 points of the labels-only \
                     majority reference on {}: it has not learned {}, so a degradation check \
                     that passes there says nothing about robustness.\n\n",
                    unlearned.join(", "),
                    if unlearned.len() == 1 { "it" } else { "them" },
                ));
            }
        }
        if failed.is_empty() {
            s.push_str("All hold.\n");
        } else {
            s.push_str(
                "| failing check | head | value (points) | limit |\n| --- | --- | --- | --- |\n",
            );
            for c in failed {
                let rel = if c.what.starts_with("drop") {
                    "<="
                } else {
                    ">"
                };
                s.push_str(&format!(
                    "| {} | {} | {:+.2} | {rel} {:.0} |\n",
                    c.what, c.head, c.value, c.limit
                ));
            }
        }
    }
    if !report.paper.is_empty() {
        s.push_str("\n## The paper's figures (Tables I-IV)\n\n");
        s.push_str(&paper_table(&report.heads, &report.paper));
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A stored fold result scored at other view-health limits than this run's is stale; one
    /// written before the limits were recorded was scored at [`HEALTH_BEFORE_RECORDED`]; a
    /// multi-expert domain's (not judged) records none.
    #[test]
    fn a_fold_result_scored_at_other_health_limits_is_stale() {
        let current = FoldSetup {
            train: TrainConfig::default(),
            depth_clip_m: 4.0,
            masking: String::new(),
            dataset: "d".into(),
            health: Some(HealthLimits {
                max_saturated_fraction: 0.9,
                ..HEALTH_BEFORE_RECORDED
            }),
        };
        assert!(current.matches(&current));
        let other = FoldSetup {
            health: Some(HEALTH_BEFORE_RECORDED),
            ..current.clone()
        };
        assert!(!other.matches(&current) && !current.matches(&other));
        assert_eq!(other.differences(&current), ["health"]);
        let elsewhere = FoldSetup {
            dataset: "e".into(),
            depth_clip_m: 3.0,
            ..other.clone()
        };
        assert_eq!(
            elsewhere.differences(&current),
            ["depth_clip_m", "dataset", "health"]
        );
        let text = serde_json::to_string(&other).unwrap();
        assert!(text.contains("\"max_saturated_fraction\":0.5"), "{text}");
        let mut value: serde_json::Value = serde_json::from_str(&text).unwrap();
        value.as_object_mut().unwrap().remove("health");
        let before: FoldSetup = serde_json::from_value(value).unwrap();
        assert_eq!(before.health, None);
        assert!(before.matches(&other));
        assert!(!before.matches(&current));
        let masked = FoldSetup {
            masking: "the detector d".into(),
            health: None,
            ..current.clone()
        };
        assert!(masked.matches(&masked));
        assert!(!serde_json::to_string(&masked).unwrap().contains("health"));
    }

    /// The nice value is read past the command name, which may hold spaces and parentheses.
    #[test]
    fn the_nice_value_is_read_from_proc_stat() {
        let stat = "4242 (mvsa (x) y) R 1 4242 4242 0 -1 4194304 100 0 0 0 5 1 0 0 35 15 1 0";
        assert_eq!(nice_from_stat(stat), Some(15));
        assert_eq!(nice_from_stat("4242 (short) R 1 2"), None);
        assert_eq!(nice_from_stat("no parentheses"), None);
        let here = Machine::this();
        assert!(here.cores >= 1);
        assert!(!here.cpu.is_empty());
    }

    /// Family, model, stepping and the listed vector extensions of the first processor only.
    #[test]
    fn the_cpu_detail_is_read_from_the_first_processor() {
        let info = "processor\t: 0\nvendor_id\t: AuthenticAMD\ncpu family\t: 25\nmodel\t\t: 1\n\
                    model name\t: AMD EPYC\nstepping\t: 1\nflags\t\t: fpu sse2 fma avx2 bmi2\n\n\
                    processor\t: 1\ncpu family\t: 6\nflags\t\t: avx512f\n";
        assert_eq!(
            cpu_detail_from_cpuinfo(info).as_deref(),
            Some("family 25 model 1 stepping 1, avx2 fma")
        );
        assert_eq!(
            cpu_detail_from_cpuinfo("processor : 0\nBogoMIPS : 50\n"),
            None
        );
        // The entries of session 25 have no detail; they still read.
        let old: Machine =
            serde_json::from_str(r#"{"cpu":"AMD EPYC","cores":2,"nice":0}"#).unwrap();
        assert_eq!(old.cpu_detail, None);
        assert_eq!(old.describe(), "AMD EPYC, 2 cores, nice 0");
    }

    /// The time line names the machine of each run, and runs from before machines were
    /// recorded as not recorded, never as this machine.
    #[test]
    fn the_time_line_names_each_runs_machine() {
        let run = |machine: Option<Machine>| RunLog {
            id: 1,
            finished_unix_s: 1,
            seconds: 1.0,
            folds_computed: 1,
            jobs: 1,
            in_progress: false,
            machine,
        };
        let amd = Machine {
            cpu: "AMD EPYC".to_owned(),
            cores: 2,
            nice: Some(0),
            cpu_detail: None,
        };
        let intel = Machine {
            cpu: "Intel Xeon".to_owned(),
            cores: 2,
            nice: None,
            cpu_detail: Some("family 6 model 85 stepping 7, avx2 fma avx512f".to_owned()),
        };
        assert_eq!(machines_line(&[]), "no run recorded");
        assert_eq!(
            machines_line(&[run(Some(amd.clone())), run(Some(amd.clone()))]),
            "on AMD EPYC, 2 cores, nice 0"
        );
        assert_eq!(machines_line(&[run(None)]), "machine not recorded");
        assert_eq!(
            machines_line(&[
                run(None),
                run(Some(amd.clone())),
                run(Some(intel)),
                run(Some(amd))
            ]),
            "machines: not recorded (run 1); AMD EPYC, 2 cores, nice 0 (runs 2, 4); \
             Intel Xeon (family 6 model 85 stepping 7, avx2 fma avx512f), 2 cores (run 3)"
        );
        // Old entries without the field still read.
        let old: RunLog = serde_json::from_str(
            r#"{"id":1,"finished_unix_s":1,"seconds":1.0,"folds_computed":1,"jobs":1}"#,
        )
        .unwrap();
        assert_eq!(old.machine, None);
    }

    /// A run's entry in runs.json counts each stored result as it is written and stays marked
    /// in progress until the run's end, so a run stopped midway still records its time.
    #[test]
    fn the_run_log_is_kept_up_to_date_fold_by_fold() {
        let tmp = tempfile::tempdir().unwrap();
        let path = tmp.path().join("runs.json");
        let earlier = RunLog {
            id: 7,
            finished_unix_s: 1,
            seconds: 100.0,
            folds_computed: 3,
            jobs: 2,
            in_progress: false,
            machine: None,
        };
        let this = RunLog {
            id: 8,
            seconds: 0.0,
            folds_computed: 0,
            in_progress: true,
            ..earlier.clone()
        };
        let log = std::sync::Mutex::new(vec![earlier.clone(), this]);
        let started = std::time::Instant::now();
        let read = || -> Vec<RunLog> {
            serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap()
        };
        log_run(&log, &path, started, 1, true).unwrap();
        log_run(&log, &path, started, 1, true).unwrap();
        let mid = read();
        assert_eq!(mid[0], earlier);
        assert_eq!((mid[1].folds_computed, mid[1].in_progress), (2, true));
        let text = std::fs::read_to_string(&path).unwrap();
        assert_eq!(text.matches("in_progress").count(), 1, "{text}");
        log_run(&log, &path, started, 0, false).unwrap();
        let end = read();
        assert_eq!((end[1].folds_computed, end[1].in_progress), (2, false));
        assert!(end[1].seconds >= mid[1].seconds);
        // An entry written before the field existed reads as a complete run.
        let old: RunLog = serde_json::from_str(
            r#"{"finished_unix_s": 5, "seconds": 9.5, "folds_computed": 4, "jobs": 2}"#,
        )
        .unwrap();
        assert!(!old.in_progress);
        assert_eq!(old.id, 0);
    }

    #[test]
    fn folds_split_by_episode_and_cover_everything_once() {
        let f = folds(7, 3);
        assert_eq!(f, vec![vec![0, 3, 6], vec![1, 4], vec![2, 5]]);
        let mut all: Vec<usize> = f.concat();
        all.sort();
        assert_eq!(all, (0..7).collect::<Vec<_>>());
    }

    #[test]
    fn acceptance_compares_mvsa_with_baselines_and_degradations() {
        let heads = vec!["a".to_owned(), "action".to_owned()];
        let r = |name: &str, mean: [f64; 2]| Row {
            name: name.into(),
            mean: mean.to_vec(),
            std: vec![0.0; 2],
            folds: 5,
        };
        let rows = [
            r("MVSA-Net", [80.0, 90.0]),
            r("single-view SA-Net (front)", [70.0, 91.0]),
            r("MVSA-Net without gating", [79.0, 89.0]),
            r("MVSA-Net without depth", [99.0, 99.0]),
        ];
        let robustness = [
            r("MVSA-Net, front:noise", [77.5, 90.0]),
            r("MVSA-Net, front:dead", [75.5, 84.0]),
        ];
        let checks = acceptance(&heads, &rows, &robustness);
        // Two baselines (no_depth is not one) and two conditions, two heads each.
        assert_eq!(checks.len(), 8);
        let failed: Vec<(&str, &str)> = checks
            .iter()
            .filter(|c| !c.pass)
            .map(|c| (c.what.as_str(), c.head.as_str()))
            .collect();
        assert_eq!(
            failed,
            vec![
                ("MVSA-Net - single-view SA-Net (front)", "action"),
                ("drop with front:dead", "action"),
            ]
        );
    }

    #[test]
    fn the_papers_robustness_drops_are_its_degraded_rows_minus_its_clean_row() {
        let heads: Vec<String> = ["onion_loc", "eef_loc", "status", "action"]
            .map(String::from)
            .to_vec();
        let t = paper_deltas(&heads, &paper_rows("onion_sorting"));
        // Table III against Table I: noise 88.70 - 89.84, 89.69 - 95.68, 65.23 - 68.21,
        // 92.97 - 97.67; bad lighting 89.04 - 89.84, ...
        assert!(
            t.contains("| MVSA-Net w/ noise | -1.14 | -5.99 | -2.98 | -4.70 |"),
            "{t}"
        );
        assert!(
            t.contains("| MVSA-Net w/ bad lighting | -0.80 | -4.98 | -0.19 | -4.79 |"),
            "{t}"
        );
        assert_eq!(t.lines().count(), 4, "a header, a rule and two rows: {t}");
        assert!(paper_deltas(&heads, &paper_rows("unknown")).is_empty());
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
