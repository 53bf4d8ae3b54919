//! The `mvsa-sim` binary end to end: generate, preview, stats, and refusal of bad flags.
// Helpers outside #[test] functions are not covered by clippy.toml's allow-unwrap-in-tests.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::process::{Command, Output};

fn sim(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_mvsa-sim"))
        .args(args)
        .output()
        .unwrap()
}

#[test]
fn generate_preview_stats() {
    let dir = tempfile::tempdir().unwrap();
    let ds = dir.path().join("ds");
    let ds_s = ds.to_str().unwrap();
    let out = sim(&[
        "generate",
        "--domain",
        "patrol",
        "--episodes",
        "2",
        "--seed",
        "3",
        "--width",
        "64",
        "--height",
        "40",
        "--episode-s",
        "5",
        "--occlusion-rate",
        "0.3",
        "--degrade",
        "cam1:dead@+2s",
        "--degrade",
        "cam2:noise=30@0s",
        "--out",
        ds_s,
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let sheet = dir.path().join("sheet.png");
    let out = sim(&[
        "preview",
        "--dataset",
        ds_s,
        "--rows",
        "4",
        "--episode",
        "1",
        "--out",
        sheet.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let img = image::open(&sheet).unwrap();
    assert!(img.width() >= 4 * 64 && img.height() > 4 * 40);
    let out = sim(&["stats", "--dataset", ds_s]);
    assert!(out.status.success());
    let text = String::from_utf8(out.stdout).unwrap();
    assert!(
        text.contains("domain patrol, 100 synchronized steps"),
        "{text}"
    );
    // cam1 dies 2 s into each 5 s episode: it delivers 40 % of the frames.
    assert!(
        text.lines()
            .any(|l| l.starts_with("cam1") && l.contains("40.0 %")),
        "{text}"
    );
}

#[test]
fn bad_flags_fail_with_a_message() {
    let dir = tempfile::tempdir().unwrap();
    let out_dir = dir.path().join("x");
    let out = dir.path().join("x").to_str().unwrap().to_owned();
    let cases: [(&[&str], &str); 4] = [
        (
            &["generate", "--domain", "juggling", "--out", &out],
            "juggling",
        ),
        (
            &[
                "generate",
                "--domain",
                "onion_sorting",
                "--degrade",
                "front:melt@1s",
                "--out",
                &out,
            ],
            "--degrade",
        ),
        (
            &[
                "generate",
                "--domain",
                "onion_sorting",
                "--degrade",
                "back:dead",
                "--out",
                &out,
            ],
            "back",
        ),
        (
            &[
                "generate",
                "--domain",
                "onion_sorting",
                "--occlusion-rate",
                "2",
                "--out",
                &out,
            ],
            "occlusion_rate",
        ),
    ];
    for (args, needle) in cases {
        let o = sim(args);
        assert!(!o.status.success(), "{args:?}");
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains(needle), "{args:?}: {err}");
    }
    assert!(!out_dir.join("dataset.toml").exists());
    let o = sim(&[
        "stats",
        "--dataset",
        dir.path().join("missing").to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("no such dataset folder"), "{err}");
}

/// A generation the disk stops (here a 32 KB file size limit: the same short write and error)
/// removes what it wrote, so the same command runs again once there is room; the half-written
/// folder used to stay, and the rerun refused it as not empty.
#[test]
fn a_generation_the_disk_stops_leaves_nothing_to_clear() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("ds");
    let args = [
        "generate",
        "--domain",
        "onion_sorting",
        "--episodes",
        "2",
        "--episode-s",
        "10",
        "--out",
        out.to_str().unwrap(),
    ];
    let stopped = mvsa_tests::with_file_size_limit(64, env!("CARGO_BIN_EXE_mvsa-sim"))
        .args(args)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&stopped.stderr);
    assert!(!stopped.status.success(), "{stderr}");
    assert!(
        stderr.contains("os error 27") && stderr.contains("the incomplete output was removed"),
        "{stderr}"
    );
    assert!(!out.exists());
    let again = sim(&args);
    assert!(
        again.status.success(),
        "{}",
        String::from_utf8_lossy(&again.stderr)
    );
}
