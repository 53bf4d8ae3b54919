//! `mvsa-trainer onion-status`: the counting on hand-built statuses, and the command end to end
//! on a tiny generated onion dataset with a detector and a model trained for 2 steps each, and
//! its table in the cross-validation report written beside it.

// Helpers outside `#[test]` functions panic on failure just like the tests that call them.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;

use clap::Parser as _;
use mvsa_domain::DomainSpec;
use mvsa_model::onion_status::{OnionStatus, Rule};
use mvsa_sim::generate::{GenerateConfig, generate};
use mvsa_sim::{World, WorldParams};
use mvsa_trainer::cli::{Cli, run};
use mvsa_trainer::detector::status::{self, JSON_FILE, MD_FILE, StatusCounts, Tally};

use OnionStatus::{Blemished as B, Unblemished as U, Unknown as X};

#[test]
fn counting_on_hand_built_statuses() {
    let views: Vec<String> = ["front", "side", "top"]
        .iter()
        .map(|s| (*s).to_owned())
        .collect();
    let mut tally = Tally::new(&views, 3);
    let at = |s| Some((s, Rule::AtEndEffector));
    let end = |s| Some((s, Rule::ClosestToConveyorEnd));
    let none = Some((X, Rule::NoOnion));
    // Steps 0 and 1 have no full window: counted in `all` only.
    assert_eq!(tally.record(0, Some(B), &[at(B), none, none]), B);
    assert_eq!(tally.record(1, Some(X), &[none, none, None]), X);
    // Scored from step 2 on.
    assert_eq!(tally.record(2, Some(U), &[at(U), end(B), none]), B);
    assert_eq!(tally.record(3, Some(U), &[end(U), None, none]), U);
    assert_eq!(tally.record(4, Some(X), &[end(U), end(U), end(U)]), U);
    assert_eq!(tally.record(5, None, &[at(B), at(B), at(B)]), B);
    assert_eq!(tally.record(6, Some(X), &[none, None, none]), X);

    assert_eq!(tally.unlabelled, 1);
    assert_eq!((tally.all.steps, tally.all.correct), (6, 4));
    let s = &tally.scored;
    assert_eq!((s.steps, s.correct), (4, 2));
    // Rows truth, columns predicted: blemished, unblemished, unknown.
    assert_eq!(s.confusion, [[0, 0, 0], [1, 1, 0], [0, 1, 1]]);
    assert_eq!(s.truth_totals(), [0, 2, 2]);
    assert_eq!(s.predicted_totals(), [1, 2, 1]);
    assert_eq!(s.accuracy(), Some(0.5));
    assert_eq!(s.known_truth_accuracy(), Some(0.5));
    assert_eq!(s.majority_accuracy(), Some(0.5));
    let front = &tally.rules[0].counts;
    assert_eq!(
        (
            front.no_onion,
            front.at_end_effector,
            front.closest_to_conveyor_end,
            front.no_frame
        ),
        (1, 1, 2, 0)
    );
    assert_eq!(front.status, [0, 3, 1]);
    let side = &tally.rules[1].counts;
    assert_eq!((side.no_frame, side.closest_to_conveyor_end), (2, 2));
    assert_eq!(side.status, [1, 1, 2]);
    for v in &tally.rules {
        let c = &v.counts;
        let rules = c.no_onion + c.at_end_effector + c.closest_to_conveyor_end + c.no_frame;
        assert_eq!(rules, s.steps, "{}", v.view);
        assert_eq!(c.status.iter().sum::<usize>(), s.steps, "{}", v.view);
    }

    let empty = StatusCounts::default();
    assert_eq!(
        (empty.accuracy(), empty.known_truth_accuracy()),
        (None, None)
    );
}

/// A tiny clean onion dataset with cameras of the spec's input size (100x60).
fn tiny_dataset(dir: &Path, episodes: u64) -> DomainSpec {
    let spec = DomainSpec::builtin("onion_sorting").unwrap();
    let params = WorldParams {
        episode_s: Some(5.0),
        ..WorldParams::clean(spec.input.width, spec.input.height)
    };
    let world = World::new(spec.clone(), 11, params).unwrap();
    let cfg = GenerateConfig {
        episodes,
        ..GenerateConfig::default()
    };
    generate(&world, dir, &cfg).unwrap();
    spec
}

fn cli(args: &[&str]) -> Cli {
    Cli::try_parse_from(std::iter::once("mvsa-trainer").chain(args.iter().copied())).unwrap()
}

#[test]
fn the_command_writes_consistent_counts_beside_the_head() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    let spec = tiny_dataset(&data, 2);
    let (data, det, model, out) = (
        data.to_str().unwrap().to_owned(),
        tmp.path().join("det"),
        tmp.path().join("model"),
        tmp.path().join("report"),
    );
    let (det, model, out) = (
        det.to_str().unwrap(),
        model.to_str().unwrap(),
        out.to_str().unwrap(),
    );
    // Both hold out ep000001 (every 2nd episode).
    #[rustfmt::skip]
    run(cli(&[
        "detector", "--domain", "onion_sorting", "--data", &data, "--out", det,
        "--steps", "2", "--batch", "2", "--holdout-every", "2", "--quiet",
    ]))
    .unwrap();
    #[rustfmt::skip]
    run(cli(&[
        "train", "--domain", "onion_sorting", "--data", &data, "--out", model,
        "--steps", "2", "--samples-per-run", "4", "--holdout-every", "2", "--quiet",
    ]))
    .unwrap();
    let report_args = |extra: &[&str]| {
        let mut v: Vec<&str> = vec![
            "onion-status",
            "--data",
            &data,
            "--detector",
            det,
            "--models",
            model,
            "--out",
            out,
        ];
        v.extend_from_slice(extra);
        cli(&v)
    };
    run(report_args(&[])).unwrap();

    let dir = Path::new(out);
    assert!(dir.join(MD_FILE).is_file());
    let r = status::read(dir).unwrap();
    assert_eq!(r.format, status::FORMAT);
    assert_eq!(r.episodes, ["ep000001"]);
    assert_eq!(r.window, spec.window);
    assert_eq!(r.statuses, ["blemished", "unblemished", "unknown"]);
    // 5 s at 10 Hz; the first window - 1 steps are not scored.
    assert_eq!(r.unlabelled, 0);
    assert_eq!(r.all.steps, 50);
    assert_eq!(r.scored.steps, 50 - (spec.window - 1));
    for c in [&r.all, &r.scored] {
        let total: usize = c.confusion.iter().flatten().sum();
        assert_eq!(total, c.steps);
        let diagonal: usize = (0..3).map(|i| c.confusion[i][i]).sum();
        assert_eq!(diagonal, c.correct);
    }
    assert_eq!(r.rules.len(), 3);
    for v in &r.rules {
        let c = &v.counts;
        let rules = c.no_onion + c.at_end_effector + c.closest_to_conveyor_end + c.no_frame;
        assert_eq!(rules, r.scored.steps, "{}", v.view);
        assert_eq!(c.status.iter().sum::<usize>(), r.scored.steps);
        // A view's `unknown` is exactly its no-onion and no-frame steps.
        assert_eq!(c.status[2], c.no_onion + c.no_frame);
    }
    // The same detections under the other conveyor ends, on the same steps.
    assert_eq!(r.sensitivity.len(), 2);
    assert!(r.sensitivity.iter().all(|a| a.steps == r.scored.steps));
    // The head: the manifest's figure, on the same episode and the same number of steps.
    let h = &r.classifier;
    assert_eq!(h.metric, "test/status");
    assert!((0.0..=1.0).contains(&h.accuracy.unwrap()));
    assert_eq!(h.held_out.as_deref(), Some(&["ep000001".to_owned()][..]));
    assert_eq!(h.samples, Some(r.scored.steps));
    assert!(h.same_steps);
    assert_eq!(r.config.eef_class, 2);
    assert!(r.command.starts_with("mvsa-trainer"));
    let md = std::fs::read_to_string(dir.join(MD_FILE)).unwrap();
    assert!(md.contains("| detector + the paper's rules |"), "{md}");
    assert!(md.contains("17-29 %"));
    assert!(r.summary_markdown().contains("| truth \\ predicted |"));

    // Other episodes: not the head's steps, and said so.
    run(report_args(&["--episodes", "ep000000"])).unwrap();
    let r0 = status::read(dir).unwrap();
    assert_eq!(r0.episodes, ["ep000000"]);
    assert!(!r0.classifier.same_steps);
    assert!(
        std::fs::read_to_string(dir.join(JSON_FILE))
            .unwrap()
            .contains("ep000000")
    );

    // Refusals name what is wrong.
    let err = run(report_args(&["--episodes", "ep000009"]))
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("ep000009") && err.contains("ep000001"),
        "{err}"
    );
    let bad = tmp.path().join("bad.json");
    std::fs::write(&bad, r#"{"min_onion_confidence": 3.0}"#).unwrap();
    let err = run(report_args(&["--config", bad.to_str().unwrap()]))
        .unwrap_err()
        .to_string();
    assert!(err.contains("min_onion_confidence"), "{err}");
    let err = format!(
        "{:#}",
        run(cli(&[
            "onion-status",
            "--data",
            &data,
            "--detector",
            model,
            "--models",
            model,
            "--out",
            out
        ]))
        .unwrap_err()
    );
    assert!(err.contains("detector.json"), "{err}");

    // The cross-validation report in the same directory takes the table in.
    #[rustfmt::skip]
    run(cli(&[
        "evaluate", "--domain", "onion_sorting", "--data", &data, "--out", out, "--folds", "2",
        "--variants", "mvsa", "--steps", "1", "--samples-per-run", "4", "--no-robustness",
        "--quiet",
    ]))
    .unwrap();
    let md = std::fs::read_to_string(dir.join("report.md")).unwrap();
    assert!(
        md.contains("## Onion status: detector rules against the classifier head"),
        "{md}"
    );
    assert!(md.contains("| detector + the paper's rules |"), "{md}");
}
