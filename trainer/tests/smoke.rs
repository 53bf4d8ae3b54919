//! End to end on a tiny generated dataset: train a few steps, score, export, and load the model
//! directory the way the fusion server does.

// Helpers outside `#[test]` functions panic on failure just like the tests that call them.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::BTreeMap;

use clap::Parser as _;
use mvsa_domain::{Dataset, DomainSpec};
use mvsa_model::manifest::{GraphRole, ModelDir, Variant};
use mvsa_model::runtime::{self, SessionOptions};
use mvsa_sim::generate::{GenerateConfig, generate};
use mvsa_sim::{World, WorldParams};
use mvsa_trainer::cli::{Cli, run};
use mvsa_trainer::data;
use mvsa_trainer::train::{self, Degrade, TrainConfig};
use mvsa_trainer::variants::setup;

fn tiny_dataset(dir: &std::path::Path, episodes: u64) -> DomainSpec {
    tiny_domain_dataset("onion_sorting", dir, episodes)
}

fn tiny_domain_dataset(domain: &str, dir: &std::path::Path, episodes: u64) -> DomainSpec {
    let spec = DomainSpec::builtin(domain).unwrap();
    let params = WorldParams {
        episode_s: Some(5.0),
        ..WorldParams::clean(spec.input.width, spec.input.height)
    };
    let world = World::new(spec.clone(), 7, params).unwrap();
    let cfg = GenerateConfig {
        episodes,
        ..GenerateConfig::default()
    };
    generate(&world, dir, &cfg).unwrap();
    spec
}

/// One 20 s episode of `domain` in `dir` as the dataset recipe records it: the simulator's
/// default cameras and sensor noise (the ones the shipped detector was trained on).
fn recipe_episode(domain: &str, seed: u64, dir: &std::path::Path) -> DomainSpec {
    let spec = DomainSpec::builtin(domain).unwrap();
    let params = WorldParams {
        episode_s: Some(20.0),
        ..WorldParams::default()
    };
    let world = World::new(spec.clone(), seed, params).unwrap();
    let cfg = GenerateConfig {
        episodes: 1,
        ..GenerateConfig::default()
    };
    generate(&world, dir, &cfg).unwrap();
    spec
}

/// A tiny onion dataset of `episodes` in `dir`, loaded for MVSA-Net with ground-truth masks.
fn tiny_mvsa_loaded(
    dir: &std::path::Path,
    episodes: u64,
) -> (DomainSpec, mvsa_trainer::variants::Setup, data::Loaded) {
    tiny_domain_loaded("onion_sorting", dir, episodes)
}

/// A tiny dataset of `domain` loaded for MVSA-Net with ground-truth masks.
fn tiny_domain_loaded(
    domain: &str,
    dir: &std::path::Path,
    episodes: u64,
) -> (DomainSpec, mvsa_trainer::variants::Setup, data::Loaded) {
    let spec = tiny_domain_dataset(domain, dir, episodes);
    let s = setup(&spec, &Variant::Mvsa, 4.0).unwrap();
    let ds = Dataset::open(dir).unwrap();
    let loaded = data::load(
        &ds,
        &spec,
        &s.views,
        &s.preprocessing,
        &data::Masking::GroundTruth,
    )
    .unwrap();
    (spec, s, loaded)
}

#[test]
fn train_evaluate_export_and_load() {
    let tmp = tempfile::tempdir().unwrap();
    let data_dir = tmp.path().join("data");
    let spec = tiny_dataset(&data_dir, 3);
    let out = tmp.path().join("model");
    // A dot in the name is part of it: the files are `mvsa_0.3.bpk` and `mvsa_0.3.json`.
    let ckpt = tmp.path().join("ckpt/mvsa_0.3");
    let args = [
        "mvsa-trainer",
        "train",
        "--domain",
        "onion_sorting",
        "--data",
        data_dir.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--steps",
        "2",
        "--samples-per-run",
        "4",
        "--state-extra-samples",
        "6",
        "--holdout-every",
        "3",
        "--checkpoint",
        ckpt.to_str().unwrap(),
        "--quiet",
    ];
    run(Cli::parse_from(args)).unwrap();
    let mut written: Vec<String> = std::fs::read_dir(tmp.path().join("ckpt"))
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .collect();
    written.sort();
    assert_eq!(written, ["mvsa_0.3.bpk", "mvsa_0.3.json"]);

    let model = ModelDir::open_for(&out, &spec).unwrap();
    let m = &model.manifest;
    assert_eq!(m.variant, Variant::Mvsa);
    assert_eq!(m.views, vec!["front", "side", "top"]);
    assert_eq!(m.training.steps, 2);
    // The manifest records every training option, the defaults included, as the run used them.
    let options = m.training.options.as_ref().expect("the training options");
    let recorded: TrainConfig = serde_json::from_value(options.clone()).unwrap();
    assert_eq!(recorded.state_extra_samples, 6);
    assert_eq!(recorded.samples_per_run, 4);
    assert_eq!(recorded.bn_passes, TrainConfig::default().bn_passes);
    assert_eq!(
        recorded.noise_sigma_max,
        TrainConfig::default().noise_sigma_max
    );
    let machine = m.training.machine.as_deref().expect("the machine");
    assert!(machine.contains(" core"), "{machine}");
    for key in [
        "test/onion_loc",
        "test/eef_loc",
        "test/status",
        "test/action",
    ] {
        let acc = m.metrics[key];
        assert!((0.0..=1.0).contains(&acc), "{key} = {acc}");
    }
    assert!(m.metrics["test/samples"] > 0.0);
    let env = runtime::environment(None).expect("run scripts/setup-ort.sh first");
    for role in [
        GraphRole::State,
        GraphRole::ActionEncoder,
        GraphRole::ActionHead,
    ] {
        let session = runtime::open_session(
            env,
            &model.graph_path(role).unwrap(),
            SessionOptions::default(),
        )
        .unwrap();
        m.graph(role).unwrap().verify_session(&session).unwrap();
    }
    // A model for this domain is refused for the other one, naming what differs.
    let patrol = DomainSpec::builtin("patrol").unwrap();
    let err = ModelDir::open_for(&out, &patrol).unwrap_err().to_string();
    assert!(err.contains("views: model has [front, side, top]"), "{err}");

    // The checkpoint's files were staged and renamed into place: none is left staged.
    let ckpt_dir = ckpt.parent().unwrap();
    let staged: Vec<_> = std::fs::read_dir(ckpt_dir)
        .unwrap()
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().ends_with(".partial"))
        .collect();
    assert!(staged.is_empty(), "{staged:?}");

    // `score` on the checkpoint reproduces the held-out figures train wrote, and scores each
    // view degraded; a dead view is present in no sample.
    let score_args = |domain: &str| mvsa_trainer::cli::ScoreArgs {
        domain: domain.into(),
        checkpoint: ckpt.clone(),
        data: data_dir.clone(),
        holdout_every: 3,
        no_robustness: false,
        degrade: Vec::new(),
        recalibrate_bn: false,
        bn_passes: None,
        detector: None,
        expert_class: mvsa_model::experts::DEFAULT_EXPERT_CLASS.into(),
        gate_rule: mvsa_model::decision::GateRule::Softmax,
        max_saturated_fraction: mvsa_model::health::HealthLimits::default().max_saturated_fraction,
        min_rgb_std: mvsa_model::health::HealthLimits::default().min_rgb_std,
        samples: None,
    };
    let scored = mvsa_trainer::cli::score(&score_args("onion_sorting")).unwrap();
    assert_eq!(scored["episodes"], serde_json::json!(["ep000002"]));
    // The manifest's figures went through JSON text, and serde_json (without its
    // `float_roundtrip` feature) may parse a number back one ulp off (19/46 came back as
    // 0.4130434782608696, not 0.41304347826086957). Accuracies on 46 samples differ by
    // multiples of 1/46, so 1e-12 tells a different count from a rounding.
    let same = |scored: &serde_json::Value, key: &str| {
        let (a, b) = (scored.as_f64().unwrap(), m.metrics[key]);
        assert!((a - b).abs() < 1e-12, "{key}: score {a}, train {b}");
    };
    for (k, key) in ["test/onion_loc", "test/eef_loc", "test/status"]
        .iter()
        .enumerate()
    {
        same(&scored["clean"]["state"][k], key);
    }
    same(&scored["clean"]["action"], "test/action");
    same(
        &scored["clean"]["views"][1]["accuracy"][3],
        "test/view/side/action",
    );
    let conditions = scored["robustness"].as_object().unwrap();
    assert_eq!(conditions.len(), 15, "{conditions:?}");
    assert_eq!(conditions["top:dead"]["views"][2]["present"], 0);
    // `--degrade` scores the conditions given instead, keyed as given: the report's overexposure
    // spelled as its exposure gives the same figures, view by view.
    let exposure = mvsa_trainer::cli::score(&mvsa_trainer::cli::ScoreArgs {
        degrade: vec![mvsa_trainer::cli::parse_degrade("exposure:0.4,2").unwrap()],
        ..score_args("onion_sorting")
    })
    .unwrap();
    let given = exposure["robustness"].as_object().unwrap();
    assert_eq!(given.len(), 3, "{given:?}");
    for view in ["front", "side", "top"] {
        assert_eq!(
            given[&format!("{view}:exposure:0.4,2")],
            conditions[&format!("{view}:overexpose")],
            "{view}"
        );
    }
    // Scored at half (`--max-saturated-fraction 0.5`) the health check takes overexposed views
    // away; with the saturation test off (1) only where they are flat too (blown out
    // everywhere), and with the flatness test off as well (`--min-rgb-std 0`) never; the limits
    // scored with are printed, the defaults when none is given.
    let overexposed = |max_saturated_fraction: f32, min_rgb_std: f32| {
        mvsa_trainer::cli::score(&mvsa_trainer::cli::ScoreArgs {
            degrade: vec![mvsa_trainer::cli::parse_degrade("overexpose").unwrap()],
            max_saturated_fraction,
            min_rgb_std,
            ..score_args("onion_sorting")
        })
        .unwrap()
    };
    let defaults = mvsa_model::health::HealthLimits::default();
    let half = overexposed(0.5, defaults.min_rgb_std);
    let saturation_off = overexposed(1.0, defaults.min_rgb_std);
    let both_off = overexposed(1.0, 0.0);
    assert_eq!(half["health"]["max_saturated_fraction"], 0.5);
    assert_eq!(saturation_off["health"]["max_saturated_fraction"], 1.0);
    assert_eq!(both_off["health"]["min_rgb_std"], 0.0);
    assert_eq!(
        exposure["health"]["max_saturated_fraction"],
        defaults.max_saturated_fraction
    );
    let present = |scored: &serde_json::Value, key: &str, v: usize| {
        scored["robustness"][key]["views"][v]["present"]
            .as_u64()
            .unwrap()
    };
    let (mut judged, mut kept) = (0, 0);
    for (v, view) in ["front", "side", "top"].iter().enumerate() {
        let key = format!("{view}:overexpose");
        let clean = scored["clean"]["views"][v]["present"].as_u64().unwrap();
        assert_eq!(present(&both_off, &key, v), clean, "{view}");
        assert!(
            present(&saturation_off, &key, v) >= present(&half, &key, v),
            "{view}"
        );
        judged += present(&half, &key, v);
        kept += present(&saturation_off, &key, v);
    }
    assert!(kept > judged, "{kept} vs {judged}");
    // `--gate-rule uniform` weighs the present experts equally and leaves their own accuracies
    // as they were: a third each clean, a half each beside a dead view.
    let samples_path = tmp.path().join("samples.jsonl");
    let uniform = mvsa_trainer::cli::score(&mvsa_trainer::cli::ScoreArgs {
        degrade: vec![mvsa_trainer::cli::parse_degrade("dead").unwrap()],
        gate_rule: mvsa_model::decision::GateRule::Uniform,
        samples: Some(samples_path.clone()),
        ..score_args("onion_sorting")
    })
    .unwrap();
    // `--samples` wrote every scored sample of every condition, and its lines give back the
    // printed accuracies; a dead view is in no sample's decision.
    let lines: Vec<serde_json::Value> = std::fs::read_to_string(&samples_path)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let n = uniform["clean"]["samples"].as_u64().unwrap() as usize;
    for condition in ["clean", "front:dead", "side:dead", "top:dead"] {
        let of: Vec<&serde_json::Value> = lines
            .iter()
            .filter(|l| l["condition"] == condition)
            .collect();
        assert_eq!(of.len(), n, "{condition}");
        let scores = if condition == "clean" {
            &uniform["clean"]
        } else {
            &uniform["robustness"][condition]
        };
        for (k, head) in ["onion_loc", "eef_loc", "status", "action"]
            .iter()
            .enumerate()
        {
            let right = of
                .iter()
                .filter(|l| l["predicted"][head] == l["truth"][head])
                .count();
            // The fused probabilities sum to 1 and their argmax is the prediction.
            for l in &of {
                let p: Vec<f64> = l["probs"][head]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|x| x.as_f64().unwrap())
                    .collect();
                assert!((p.iter().sum::<f64>() - 1.0).abs() < 1e-4, "{l}");
                let best = (0..p.len()).fold(0, |b, i| if p[i] > p[b] { i } else { b });
                let classes = match *head {
                    "action" => &spec.action.classes,
                    _ => &spec.state[k].classes,
                };
                assert_eq!(l["predicted"][head], classes[best].as_str(), "{l}");
            }
            let figure = if k < 3 {
                &scores["state"][k]
            } else {
                &scores["action"]
            };
            assert!(
                (right as f64 / n as f64 - figure.as_f64().unwrap()).abs() < 1e-12,
                "{condition} {head}: {right} of {n} against {figure}"
            );
        }
        let view = condition.strip_suffix(":dead");
        for l in &of {
            assert_eq!(l["episode"], "ep000002");
            let present: Vec<&str> = l["present"]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_str().unwrap())
                .collect();
            assert_eq!(present.len(), if view.is_some() { 2 } else { 3 }, "{l}");
            assert!(view.is_none_or(|v| !present.contains(&v)), "{l}");
        }
    }
    assert_eq!(uniform["gate_rule"], "uniform");
    for v in 0..3 {
        let (clean, ours) = (&scored["clean"]["views"][v], &uniform["clean"]["views"][v]);
        assert_eq!(clean["accuracy"], ours["accuracy"], "view {v}");
        for h in 0..4 {
            let gate = ours["gate"][h].as_f64().unwrap();
            assert!((gate - 1.0 / 3.0).abs() < 1e-6, "view {v} head {h}: {gate}");
            let beside = uniform["robustness"]["front:dead"]["views"][v]["gate"][h]
                .as_f64()
                .unwrap();
            let expected = if v == 0 { 0.0 } else { 0.5 };
            assert!(
                (beside - expected).abs() < 1e-6,
                "view {v} head {h}: {beside}"
            );
        }
    }
    let err = mvsa_trainer::cli::score(&score_args("patrol"))
        .unwrap_err()
        .to_string();
    assert!(err.contains("trained for another domain spec"), "{err}");

    // `score --recalibrate-bn` re-estimates the batch norms as training did, extra state frames
    // included (the checkpoint records the training configuration), so it reproduces the
    // held-out figures too, down to the mean gating weights that any change of the statistics
    // moves.
    let (_, meta) = mvsa_trainer::checkpoint::load(&ckpt).unwrap();
    let recorded = meta
        .train
        .as_ref()
        .expect("the checkpoint records its training");
    assert_eq!(recorded.state_extra_samples, 6);
    assert_eq!(
        train::Recalibration::for_training(recorded).extra_states,
        6 * train::BN_RECALIBRATION_BATCH / recorded.runs_per_step
    );
    let recalibrated = mvsa_trainer::cli::score(&mvsa_trainer::cli::ScoreArgs {
        recalibrate_bn: true,
        no_robustness: true,
        ..score_args("onion_sorting")
    })
    .unwrap();
    for (k, key) in ["test/onion_loc", "test/eef_loc", "test/status"]
        .iter()
        .enumerate()
    {
        same(&recalibrated["clean"]["state"][k], key);
    }
    same(&recalibrated["clean"]["action"], "test/action");
    for (v, view) in ["front", "side", "top"].iter().enumerate() {
        for (h, head) in [(0, "onion_loc"), (3, "action")] {
            same(
                &recalibrated["clean"]["views"][v]["gate"][h],
                &format!("test/gate/{view}/{head}"),
            );
        }
    }

    // `export` from the checkpoint, in this process, computes what the graphs train wrote compute
    // (the bytes differ: `a_checkpoint_exported_by_another_process_gives_the_same_bytes`).
    let again = tmp.path().join("model2");
    run(Cli::parse_from([
        "mvsa-trainer",
        "export",
        "--domain",
        "onion_sorting",
        "--checkpoint",
        ckpt.to_str().unwrap(),
        "--out",
        again.to_str().unwrap(),
    ]))
    .unwrap();
    let reexported = ModelDir::open_for(&again, &spec).unwrap();
    assert_eq!(reexported.manifest.graphs.len(), 3);
    // Same weights (batch norm statistics included): the state graphs compute the same.
    let outputs = |dir: &ModelDir| {
        let entry = dir.manifest.graph(GraphRole::State).unwrap();
        let mut session = runtime::open_session(
            env,
            &dir.graph_path(GraphRole::State).unwrap(),
            SessionOptions::default(),
        )
        .unwrap();
        let feed: Vec<(String, ort::value::DynTensor)> = entry
            .inputs
            .iter()
            .map(|t| {
                let data: Vec<f32> = (0..t.len())
                    .map(|i| ((i * 7919) % 255) as f32 / 255.0)
                    .collect();
                let v = ort::value::Tensor::from_array((t.shape.clone(), data)).unwrap();
                (t.name.clone(), v.upcast())
            })
            .collect();
        let out = session.run(feed).unwrap();
        let (_, logits) = out["state_logits_onion_loc"]
            .try_extract_tensor::<f32>()
            .unwrap();
        logits.to_vec()
    };
    let (a, b) = (outputs(&model), outputs(&reexported));
    assert_eq!(a.len(), b.len());
    for (x, y) in a.iter().zip(&b) {
        assert!((x - y).abs() < 1e-6, "{x} vs {y}");
    }
}

#[test]
fn evaluation_scores_degraded_streams() {
    let tmp = tempfile::tempdir().unwrap();
    let (spec, s, loaded) = tiny_mvsa_loaded(tmp.path(), 2);
    assert_eq!(loaded.episodes.len(), 2);
    assert!(loaded.episodes.iter().all(|e| e.len() >= spec.window));
    let tc = TrainConfig {
        steps: 1,
        samples_per_run: 4,
        ..TrainConfig::default()
    };
    let (net, stats) = train::train(&s.net, &loaded, &[0], &tc, false).unwrap();
    assert_eq!(stats.steps, 1);
    let valid = burn::module::Module::valid(&net);
    let mut seen = BTreeMap::new();
    for (name, degrade) in [
        ("clean", None),
        ("noise", Some((0, Degrade::Noise { sigma: 0.1 }))),
        ("overexpose", Some((1, Degrade::Overexpose))),
        ("dead", Some((2, Degrade::Dead))),
    ] {
        let scores = train::evaluate(&valid, &s.net, &loaded, &[1], degrade, 0).unwrap();
        assert_eq!(scores.state.len(), 3);
        assert_eq!(scores.samples, loaded.episodes[1].len() + 1 - spec.window);
        // Every view's expert is scored; the gating weights of the present views sum to one
        // per head, and a dead view is present in no sample.
        assert_eq!(scores.views.len(), 3, "{name}");
        let dead = matches!(degrade, Some((_, Degrade::Dead)));
        for (n, v) in scores.views.iter().enumerate() {
            let absent = dead && n == 2;
            let expected = if absent { 0 } else { scores.samples };
            assert_eq!(v.present, expected, "{name}: view {n}");
            assert_eq!((v.accuracy.len(), v.gate.len()), (4, 4), "{name}: view {n}");
            assert!(
                v.accuracy.iter().all(|a| (0.0..=1.0).contains(a)),
                "{name}: {v:?}"
            );
        }
        for h in 0..4 {
            let sum: f64 = scores.views.iter().map(|v| v.gate[h]).sum();
            assert!(
                (sum - 1.0).abs() < 1e-4,
                "{name}: head {h} gate weights sum to {sum}"
            );
        }
        seen.insert(name, scores);
    }
    assert_eq!(seen.len(), 4);
}

#[test]
fn cross_validation_writes_a_resumable_report() {
    let tmp = tempfile::tempdir().unwrap();
    let data_dir = tmp.path().join("data");
    tiny_dataset(&data_dir, 2);
    let out = tmp.path().join("report");
    let args = [
        "mvsa-trainer",
        "evaluate",
        "--domain",
        "onion_sorting",
        "--data",
        data_dir.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--folds",
        "2",
        "--variants",
        "mvsa,no_gating",
        "--steps",
        "1",
        "--samples-per-run",
        "4",
        "--quiet",
    ];
    // While another command writes the folder (a resume started while the first still runs)
    // the evaluation is refused before it trains anything. (The lock's release:
    // `mvsa_trainer::tests::an_output_folder_is_held_by_one_command_at_a_time`.)
    let held = mvsa_trainer::lock_output(&out).unwrap();
    let err = run(Cli::parse_from(args)).unwrap_err();
    assert!(
        err.to_string()
            .contains("is in use by another mvsa-trainer command (pid "),
        "{err:#}"
    );
    let written: Vec<_> = std::fs::read_dir(&out)
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(written, [mvsa_trainer::OUTPUT_LOCK], "nothing but the lock");
    drop(held);
    run(Cli::parse_from(args)).unwrap();
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    let rows = report["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 2);
    assert_eq!(rows[0]["folds"], 2);
    assert_eq!(rows[0]["mean"].as_array().unwrap().len(), 4);
    // Three views, five degradations each, for MVSA-Net only.
    assert_eq!(report["robustness"].as_array().unwrap().len(), 15);
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(md.contains("| MVSA-Net without gating |"), "{md}");
    assert!(md.contains("| MVSA-Net | 89.84 ± 0.10 |"), "{md}");
    assert!(md.contains(" / 89.84 |"), "{md}");
    assert!(md.contains("two-stream VGG-Net action baseline"), "{md}");
    assert!(md.contains("Written by:"), "{md}");
    assert!(md.contains("`scripts/reproduce-models.sh`"), "{md}");
    // The default configuration, as the report states it: the experts learn from their own
    // loss (no auxiliary weight), and the default-on options are listed.
    assert!(
        md.contains("gated experts on their own loss at full weight"),
        "{md}"
    );
    assert!(!md.contains("auxiliary per-view loss weight"), "{md}");
    assert!(
        md.contains("gates trained on each expert's correctness"),
        "{md}"
    );
    // Only two of the domain's seven variants were asked for: the report says it is partial.
    assert!(
        md.contains(
            "Partial report: it has no rows for single-view SA-Net (front), single-view SA-Net \
             (side), single-view SA-Net (top), MVSA-Net without depth, MVSA-Net without state -> \
             action"
        ),
        "{md}"
    );
    // MVSA-Net's three experts, each alone and its gating weight; no-gating has none.
    let experts: Vec<&str> = report["experts"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["name"].as_str().unwrap())
        .collect();
    assert_eq!(
        experts,
        [
            "MVSA-Net: front alone",
            "MVSA-Net: front gating weight",
            "MVSA-Net: side alone",
            "MVSA-Net: side gating weight",
            "MVSA-Net: top alone",
            "MVSA-Net: top gating weight"
        ]
    );
    assert!(
        md.contains("## The gated mixture's experts (clean)"),
        "{md}"
    );
    // Margins over no_gating (4 heads), drops under 15 conditions (4 heads each).
    assert_eq!(report["acceptance"].as_array().unwrap().len(), 4 + 15 * 4);
    assert!(
        md.contains("bad_lighting: min(1, 0.2 + 1.5x) on RGB"),
        "{md}"
    );
    assert!(
        md.contains("(noise of sigma 0.03-0.6, or exposure)"),
        "{md}"
    );

    // Resuming: a stored fold result is reused as is, a missing one is recomputed.
    let kept = out.join("results/mvsa/fold0.json");
    let mut stored: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&kept).unwrap()).unwrap();
    stored["clean"]["action"] = serde_json::json!(0.5);
    std::fs::write(&kept, stored.to_string()).unwrap();
    let redone = out.join("results/no_gating/fold1.json");
    std::fs::remove_file(&redone).unwrap();
    run(Cli::parse_from(args)).unwrap();
    assert!(redone.is_file());
    let stored: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&kept).unwrap()).unwrap();
    assert_eq!(stored["clean"]["action"], 0.5);
    assert_eq!(stored["setup"]["train"]["steps"], 1);
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(
        md.contains("in 2 runs of `evaluate`, which computed 5 fold results (2, 2 folds at once);"),
        "{md}"
    );
    // Each result names the run that computed it, so the report tells which runs' results are
    // still stored: the first run's no_gating fold 1 was recomputed by the second.
    let runs: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("results/runs.json")).unwrap())
            .unwrap();
    let run_of = |path: &std::path::Path| {
        let r: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
        r["run"].as_u64().unwrap()
    };
    let (first, second) = (
        runs[0]["id"].as_u64().unwrap(),
        runs[1]["id"].as_u64().unwrap(),
    );
    assert!(first > 0 && second > first, "{runs}");
    assert_eq!(run_of(&kept), first);
    assert_eq!(run_of(&redone), second);
    for needle in [
        ", 4 computed, 3 stored; 2 ",
        ", 1 computed, 1 stored.",
        "At least 1 of the fold results the runs computed were recomputed by a later run",
        "A regeneration from nothing, 2 folds at once, takes at least the stored folds' own wall \
         times over 2: ",
    ] {
        assert!(md.contains(needle), "{needle:?} not in {md}");
    }
    // A partial report of fewer variants than `results/` holds still accounts for every stored
    // result: no_gating's were the runs' work too, so none of them counts as recomputed.
    let mut mvsa_only = args.to_vec();
    let variants = mvsa_only.iter().position(|a| *a == "--variants").unwrap();
    mvsa_only[variants + 1] = "mvsa";
    run(Cli::parse_from(mvsa_only)).unwrap();
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    for needle in [
        ", 4 computed, 3 stored; 2 ",
        ", 1 computed, 1 stored.",
        "The stored results counted include 2 of variants this report leaves out.",
        "At least 1 of the fold results the runs computed were recomputed by a later run",
    ] {
        assert!(md.contains(needle), "{needle:?} not in {md}");
    }

    // A run stopped before its end leaves its entry marked in progress (cv::log_run, unit
    // test the_run_log_is_kept_up_to_date_fold_by_fold); the report says so.
    let runs_path = out.join("results/runs.json");
    let mut runs: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&runs_path).unwrap()).unwrap();
    assert_eq!(runs.as_array().unwrap().len(), 2);
    assert!(runs[1].get("in_progress").is_none(), "{runs}");
    runs[1]["in_progress"] = serde_json::json!(true);
    std::fs::write(&runs_path, runs.to_string()).unwrap();
    std::fs::remove_file(&redone).unwrap();
    run(Cli::parse_from(args)).unwrap();
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(
        md.contains(
            "in 3 runs of `evaluate`, which computed 6 fold results (2, 2, 2 folds at once); 1 run \
             stopped before its end, timed to its last stored result;"
        ),
        "{md}"
    );

    // Results from before runs.json was written (or with it deleted) have no entry at all.
    std::fs::remove_file(out.join("results/runs.json")).unwrap();
    std::fs::remove_file(&redone).unwrap();
    run(Cli::parse_from(args)).unwrap();
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(
        md.contains(
            "in 1 run of `evaluate`, which computed 1 fold result (2 folds at once); at least"
        ),
        "{md}"
    );
    assert!(
        md.contains(
            "at least 3 of the 4 stored results were computed by runs stopped before their end"
        ),
        "{md}"
    );
    assert!(
        md.contains("3 stored fold results name no run in `results/runs.json`"),
        "{md}"
    );

    // A resumed run with another configuration refuses the stored results, naming the file.
    let mut other = args.to_vec();
    let steps = other.iter().position(|a| *a == "--steps").unwrap();
    other[steps + 1] = "2";
    let err = run(Cli::parse_from(other)).unwrap_err().to_string();
    assert!(
        err.contains("was computed with another configuration"),
        "{err}"
    );
    assert!(err.contains("fold0.json"), "{err}");

    // So does a result scored at other view-health limits than this run's (the defaults),
    // and one written before the limits were recorded is read as scored at those of then.
    let original = std::fs::read_to_string(&kept).unwrap();
    let mut r: serde_json::Value = serde_json::from_str(&original).unwrap();
    let limits = &mut r["setup"]["health"];
    assert_eq!(
        limits["max_saturated_fraction"],
        mvsa_model::health::HealthLimits::default().max_saturated_fraction
    );
    limits["max_saturated_fraction"] = serde_json::json!(0.25);
    std::fs::write(&kept, r.to_string()).unwrap();
    let err = run(Cli::parse_from(args)).unwrap_err().to_string();
    assert!(
        err.contains("was computed with another configuration (it differs in health: ")
            && err.contains("\"max_saturated_fraction\":0.25"),
        "{err}"
    );
    r["setup"].as_object_mut().unwrap().remove("health");
    std::fs::write(&kept, r.to_string()).unwrap();
    let before = run(Cli::parse_from(args));
    let scored_then =
        mvsa_model::health::HealthLimits::default() == mvsa_trainer::cv::HEALTH_BEFORE_RECORDED;
    assert_eq!(before.is_ok(), scored_then, "{before:?}");
    std::fs::write(&kept, &original).unwrap();

    // So does a regenerated dataset, whose episodes keep their names (here one episode more).
    let data3 = tmp.path().join("data3");
    tiny_dataset(&data3, 3);
    let mut regenerated = args.to_vec();
    let data = regenerated.iter().position(|a| *a == "--data").unwrap();
    regenerated[data + 1] = data3.to_str().unwrap();
    let err = run(Cli::parse_from(regenerated.clone()))
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("was computed with another configuration") && err.contains("3 episodes"),
        "{err}"
    );
    // Results written before the dataset was recorded are still reused (with a warning).
    for path in [&kept, &out.join("results/no_gating/fold0.json")] {
        let mut r: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
        assert!(
            r["setup"]["dataset"]
                .as_str()
                .unwrap()
                .contains("2 episodes")
        );
        r["setup"].as_object_mut().unwrap().remove("dataset");
        std::fs::write(path, r.to_string()).unwrap();
    }
    for path in ["results/mvsa/fold1.json", "results/no_gating/fold1.json"] {
        std::fs::remove_file(out.join(path)).unwrap();
    }
    run(Cli::parse_from(regenerated.clone())).unwrap();
    let stored: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&kept).unwrap()).unwrap();
    assert_eq!(stored["clean"]["action"], 0.5);

    // An MVSA-Net result scored by an earlier study, without one of today's conditions, is
    // refused too, naming what it lacks.
    let mut r = stored;
    r["robustness"]
        .as_object_mut()
        .unwrap()
        .remove("side:bad_lighting");
    std::fs::write(&kept, r.to_string()).unwrap();
    let err = run(Cli::parse_from(regenerated)).unwrap_err().to_string();
    assert!(
        err.contains("was scored by an earlier robustness study, without side:bad_lighting")
            && err.contains("fold0.json"),
        "{err}"
    );
}

#[test]
fn patrol_masks_one_frame_per_robot() {
    let tmp = tempfile::tempdir().unwrap();
    let (_, s, loaded) = tiny_domain_loaded("patrol", tmp.path(), 2);
    assert!(s.preprocessing.expert_mask_margin_px.is_some());
    // One episode per robot per recording, kept together for cross-validation.
    let ids: Vec<&str> = loaded.episodes.iter().map(|e| e.id.as_str()).collect();
    assert_eq!(ids.len(), 4);
    assert!(
        ids[0].ends_with("/robot_a") && ids[1].ends_with("/robot_b"),
        "{ids:?}"
    );
    assert_eq!(loaded.select(|src| src == 0), vec![0, 1]);
    // Masked frames keep less of the image than the robots' union would.
    let fl = loaded.frame_len();
    let lit = |e: usize, v: usize, t: usize| {
        loaded.episodes[e].frames[v][t * fl..(t + 1) * fl]
            .iter()
            .filter(|x| **x != 0.0)
            .count()
    };
    let ep = &loaded.episodes[0];
    let views = ep.frames.len();
    let seen = (0..ep.len())
        .flat_map(|t| (0..views).map(move |v| (t, v)))
        .find(|&(t, v)| ep.present[t][v])
        .expect("robot_a is seen by some camera at some step");
    assert!(lit(0, seen.1, seen.0) > 0 && lit(0, seen.1, seen.0) < fl * 3 / 4);
    for t in 0..ep.len() {
        for v in 0..views {
            if !ep.present[t][v] {
                assert_eq!(lit(0, v, t), 0, "an absent view is all zeros");
            }
        }
    }
    let tc = TrainConfig {
        steps: 1,
        samples_per_run: 4,
        ..TrainConfig::default()
    };
    let (net, _) = train::train(&s.net, &loaded, &[0, 1], &tc, false).unwrap();
    let valid = burn::module::Module::valid(&net);
    let scores = train::evaluate(&valid, &s.net, &loaded, &[2, 3], None, 0).unwrap();
    assert_eq!(scores.state.len(), 3);
    assert!(scores.samples > 0);
}

/// Masking with the shipped patrol detector and the trackers (the fusion server's code) finds
/// the robots where the ground truth has them, on the right robot: the card's reference
/// colours keep identities (left to right assignment swapped them whenever a robot was alone).
#[test]
fn patrol_masks_with_the_shipped_detector_like_the_ground_truth() {
    let tmp = tempfile::tempdir().unwrap();
    let spec = recipe_episode("patrol", 3, tmp.path());
    let ds = Dataset::open(tmp.path()).unwrap();
    let s = setup(&spec, &Variant::Mvsa, 4.0).unwrap();
    let detector =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/detectors/patrol");
    let masking = data::Masking::Detector(mvsa_model::experts::ExpertsConfig::new(detector));
    let loaded = data::load(&ds, &spec, &s.views, &s.preprocessing, &masking).unwrap();
    let m = loaded.masking;
    assert_eq!(m.frames, 2 * 2 * 200, "{m:?}");
    assert!(m.truth > 100, "{m:?}");
    assert!(m.found as f64 >= 0.85 * m.truth as f64, "{m:?}");
    assert!(m.correct as f64 >= 0.95 * m.found as f64, "{m:?}");
    assert!(m.swapped as f64 <= 0.02 * m.found as f64, "{m:?}");
    assert_eq!(m.errors, 0);
    let truth = data::load(
        &ds,
        &spec,
        &s.views,
        &s.preprocessing,
        &data::Masking::GroundTruth,
    )
    .unwrap();
    assert_eq!(truth.masking.truth, m.truth);
    let agree = loaded
        .episodes
        .iter()
        .zip(&truth.episodes)
        .flat_map(|(d, t)| d.present.iter().flatten().zip(t.present.iter().flatten()))
        .filter(|(d, t)| d == t)
        .count();
    assert!(
        agree as f64 >= 0.9 * m.frames as f64,
        "{agree} of {}",
        m.frames
    );

    // A directory without a detector is named.
    let missing = data::Masking::Detector(mvsa_model::experts::ExpertsConfig::new(
        tmp.path().join("nothing"),
    ));
    let err = data::load(&ds, &spec, &s.views, &s.preprocessing, &missing)
        .unwrap_err()
        .to_string();
    assert!(err.contains("detector.json"), "{err}");
}

/// Training learns: on a small clean dataset the trained network fits its training episodes
/// far better than always answering the most frequent class. (Forwarding each run as its own
/// batch once made every batch norm normalise over a run's near-identical frames, and the
/// networks stayed at chance whatever the step count; this test fails in that case.)
#[test]
fn training_learns_beyond_the_majority_class() {
    let tmp = tempfile::tempdir().unwrap();
    let (spec, s, loaded) = tiny_mvsa_loaded(tmp.path(), 2);
    let tc = TrainConfig {
        steps: 60,
        view_dropout: 0.0,
        degrade_prob: 0.0,
        // At this size the outcome depends on the seed, the batch shape and the machine: the
        // matrix kernels dispatch on the CPU's vector instructions (AVX2, AVX-512), their float
        // sums differ in the last bits, and sixty steps amplify that. For one seed on one
        // machine training is deterministic; which heads learn best is not the same everywhere.
        seed: 0,
        ..TrainConfig::default()
    };
    let episodes = [0, 1];
    let (net, stats) = train::train(&s.net, &loaded, &episodes, &tc, false).unwrap();
    assert!(
        stats.last_loss < 0.8 * stats.first_loss,
        "loss {} -> {}",
        stats.first_loss,
        stats.last_loss
    );
    let valid = burn::module::Module::valid(&net);
    let scores = train::evaluate(&valid, &s.net, &loaded, &episodes, None, 0).unwrap();
    // The majority-class rate of each head over the same samples.
    let window = spec.window;
    // (state classes, action class) of every scored sample.
    type Labels = (Vec<usize>, usize);
    let mut labels: Vec<Labels> = Vec::new();
    for &e in &episodes {
        let ep = &loaded.episodes[e];
        for t in window - 1..ep.len() {
            if let (Some(state), Some(action)) = (&ep.state[t], ep.action[t]) {
                labels.push((state.clone(), action));
            }
        }
    }
    assert_eq!(labels.len(), scores.samples);
    let majority = |class_of: &dyn Fn(&Labels) -> usize| {
        let mut counts = BTreeMap::new();
        for l in &labels {
            *counts.entry(class_of(l)).or_insert(0usize) += 1;
        }
        counts.values().copied().max().unwrap_or(0) as f64 / labels.len() as f64
    };
    let mut report = Vec::new();
    for (k, var) in spec.state.iter().enumerate() {
        report.push((var.name.clone(), scores.state[k], majority(&|l| l.0[k])));
    }
    report.push(("action".into(), scores.action, majority(&|l| l.1)));
    // Sixty steps on 92 samples: on average over the heads the network beats the majority
    // class clearly. A network at chance scores about the majority rate or below on every head
    // (as the networks did under the batch-norm bug this test was written for). Per head the
    // margin varies from machine to machine (see above: measured +21/+12/0/+14 points on one
    // CPU, -2/-17/+24/+44 on another), so only the mean is bounded.
    println!("(head, accuracy, majority class): {report:?}");
    let mean_margin =
        report.iter().map(|(_, acc, base)| acc - base).sum::<f64>() / report.len() as f64;
    assert!(
        mean_margin >= 0.06,
        "mean margin over the majority class {mean_margin:.3} ({report:?})"
    );
}

/// Trainings on threads of one process (`evaluate --jobs 2`, this test harness) draw their
/// initial weights from burn's one per-process generator: each must still get its own seed's
/// weights, whatever the other does meanwhile (`mvsa_trainer::seeding`). Measured without the
/// lock: the concurrent seed-3 runs started from other weights than the one alone.
#[test]
fn concurrent_trainings_draw_the_weights_of_their_own_seed() {
    let tmp = tempfile::tempdir().unwrap();
    let (_, s, loaded) = tiny_mvsa_loaded(tmp.path(), 2);
    let run = |seed: u64| {
        let tc = TrainConfig {
            steps: 2,
            runs_per_step: 1,
            samples_per_run: 2,
            seed,
            ..TrainConfig::default()
        };
        let (_, stats) = train::train(&s.net, &loaded, &[0], &tc, false).unwrap();
        // The first step's loss is computed on the initial weights, the second's on the
        // weights one Adam step later: both are exact functions of the seed on one machine.
        (stats.first_loss.to_bits(), stats.last_loss.to_bits())
    };
    let alone = run(3);
    for round in 0..3 {
        let start = std::sync::Barrier::new(2);
        let (mine, other) = std::thread::scope(|scope| {
            let mine = scope.spawn(|| {
                start.wait();
                run(3)
            });
            let other = scope.spawn(|| {
                start.wait();
                run(4)
            });
            (mine.join().unwrap(), other.join().unwrap())
        });
        assert_eq!(mine, alone, "round {round}: seed 3 beside seed 4");
        assert_ne!(
            other, alone,
            "round {round}: seeds 3 and 4 gave the same weights"
        );
    }
}

/// The view-health check's limits against the simulator's frames as the robustness study sees
/// them (the dataset recipe's cameras and sensor noise, the spec's input): clean and noisy
/// frames are all healthy (far from both limits), and the study's overexposure clips most of the
/// front view's pixels, past the limit of before 2026-12-22 (half) but under today's, so every
/// frame stays in. Prints the distributions the trainer README quotes.
#[test]
fn the_view_health_check_keeps_clean_noisy_and_overexposed_frames() {
    use mvsa_model::health::{self, HealthLimits};
    let tmp = tempfile::tempdir().unwrap();
    let spec = recipe_episode("onion_sorting", 0, tmp.path());
    let s = setup(&spec, &Variant::Mvsa, 4.0).unwrap();
    let ds = Dataset::open(tmp.path()).unwrap();
    let loaded = data::load(
        &ds,
        &spec,
        &s.views,
        &s.preprocessing,
        &data::Masking::GroundTruth,
    )
    .unwrap();
    let pre = &loaded.preprocessing;
    let fl = loaded.frame_len();
    let limits = HealthLimits::default();
    let mut rng = train::Rng::new(3);
    let conditions = [
        ("clean", None),
        ("noise", Some(Degrade::Noise { sigma: 0.1 })),
        ("overexpose", Some(Degrade::Overexpose)),
    ];
    for (v, frames) in loaded.episodes[0].frames.iter().enumerate() {
        let view = &spec.views[s.views[v]].name;
        for (name, kind) in conditions {
            let mut values = frames.clone();
            if let Some(kind) = kind {
                train::apply_degrade(&mut values, kind, pre.channels.len(), fl, &mut rng);
            }
            let stats: Vec<_> = values
                .chunks(fl)
                .map(|f| health::measure(f, pre).unwrap())
                .collect();
            let unfit = values
                .chunks(fl)
                .filter(|f| health::assess(f, pre, &limits).is_some())
                .count();
            let range = |f: fn(&health::FrameStats) -> f32| {
                let xs: Vec<f32> = stats.iter().map(f).collect();
                let lo = xs.iter().copied().fold(f32::INFINITY, f32::min);
                let hi = xs.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                (lo, hi)
            };
            let mut sorted: Vec<f32> = stats.iter().map(|s| s.saturated_fraction).collect();
            sorted.sort_by(f32::total_cmp);
            let q = |p: f32| sorted[((sorted.len() - 1) as f32 * p) as usize];
            eprintln!(
                "  quartiles of the saturated fraction {:.3} {:.3} {:.3}",
                q(0.25),
                q(0.5),
                q(0.75)
            );
            let sat = range(|s| s.saturated_fraction);
            let std = range(|s| s.rgb_std);
            eprintln!(
                "{view} {name}: {unfit} of {} unfit; saturated fraction {:.3}..{:.3}, rgb std {:.4}..{:.4}",
                stats.len(),
                sat.0,
                sat.1,
                std.0,
                std.1
            );
            match name {
                // The study's overexposure, min(1, 0.4 + 2x), clips about two thirds of the
                // front view's pixels, a third of the side's and under half of the top's: the
                // limit of before (half) took most front frames away, today's none.
                // The top view sees bright parts of the scene that it blows out entirely: those
                // frames still go.
                "overexpose" if view == "top" => assert!(unfit > 0 && sat.1 > 0.99, "{sat:?}"),
                "overexpose" => {
                    assert_eq!(unfit, 0, "{view} {name}: {sat:?}");
                    if view == "front" {
                        assert!(q(0.5) > 0.5, "{view} {name}: median {}", q(0.5));
                    }
                }
                // Clean and noisy frames: nowhere near either limit.
                _ => {
                    assert_eq!(unfit, 0, "{view} {name}");
                    assert!(
                        sat.1 < 0.1 && std.0 > 0.02,
                        "{view} {name}: {sat:?} {std:?}"
                    );
                }
            }
        }
    }
}

/// `train --checkpoint P > P.json` and `score --checkpoint P > P.json` are refused before any
/// work, naming the file: the redirect would garble the checkpoint train writes, or has already
/// emptied the one score reads. Stdout into another file is not refused.
#[test]
fn stdout_redirected_into_the_checkpoint_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let ckpt = tmp.path().join("ck");
    let json = ckpt.with_extension("json");
    let run_with_stdout = |stdout: &std::path::Path, command: &str| {
        let mut args = vec![command, "--domain", "onion_sorting", "--data"];
        let missing = tmp.path().join("no-such-dataset");
        args.push(missing.to_str().unwrap());
        args.extend(["--checkpoint", ckpt.to_str().unwrap()]);
        let out = tmp.path().join("model");
        if command == "train" {
            args.extend(["--out", out.to_str().unwrap()]);
        }
        let output = std::process::Command::new(env!("CARGO_BIN_EXE_mvsa-trainer"))
            .args(&args)
            .stdout(std::fs::File::create(stdout).unwrap())
            .output()
            .unwrap();
        assert!(!output.status.success(), "{command} succeeded");
        String::from_utf8_lossy(&output.stderr).into_owned()
    };
    for command in ["train", "score"] {
        let err = run_with_stdout(&json, command);
        assert!(
            err.contains("standard output is redirected into") && err.contains("ck.json"),
            "{command}: {err}"
        );
        // Elsewhere, the same command gets as far as the missing dataset or checkpoint.
        let err = run_with_stdout(&tmp.path().join("elsewhere.json"), command);
        assert!(
            !err.contains("standard output is redirected"),
            "{command}: {err}"
        );
    }
}

/// A checkpoint exported by another process gives the very bytes `train` exported, so a model
/// retrained by its command has the same graph sha256s and model id. (burn-onnx numbers a
/// graph's tensors with a counter of its process: a second export within one process names
/// them differently, and `train_evaluate_export_and_load` checks what that one computes.)
#[test]
fn a_checkpoint_exported_by_another_process_gives_the_same_bytes() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    let spec = tiny_dataset(&data, 3);
    let (ckpt, trained, exported) = (
        tmp.path().join("ck"),
        tmp.path().join("trained"),
        tmp.path().join("exported"),
    );
    let trainer = |args: &[&std::ffi::OsStr]| {
        let output = std::process::Command::new(env!("CARGO_BIN_EXE_mvsa-trainer"))
            .args(args)
            .output()
            .unwrap();
        assert!(
            output.status.success(),
            "{args:?}: {}",
            String::from_utf8_lossy(&output.stderr)
        );
    };
    let os = |s: &'static str| std::ffi::OsStr::new(s);
    trainer(&[
        os("train"),
        os("--domain"),
        os("onion_sorting"),
        os("--data"),
        data.as_os_str(),
        os("--out"),
        trained.as_os_str(),
        os("--steps"),
        os("1"),
        os("--samples-per-run"),
        os("2"),
        os("--holdout-every"),
        os("3"),
        os("--checkpoint"),
        ckpt.as_os_str(),
        os("--quiet"),
    ]);
    trainer(&[
        os("export"),
        os("--domain"),
        os("onion_sorting"),
        os("--checkpoint"),
        ckpt.as_os_str(),
        os("--out"),
        exported.as_os_str(),
    ]);
    let a = ModelDir::open_for(&trained, &spec).unwrap();
    let b = ModelDir::open_for(&exported, &spec).unwrap();
    assert_eq!(a.manifest.graphs.len(), 3);
    for entry in &a.manifest.graphs {
        let role = entry.role;
        assert_eq!(
            b.manifest.graph(role).unwrap().sha256,
            entry.sha256,
            "{role}"
        );
        let bytes = |dir: &ModelDir| std::fs::read(dir.graph_path(role).unwrap()).unwrap();
        assert!(bytes(&a) == bytes(&b), "{role} graph");
    }
    assert_eq!(b.manifest.model_id, a.manifest.model_id);
}
