//! README command 1 runs: the `mvsa demo` binary end to end, briefly.

use std::process::Command;

#[test]
fn the_demo_runs_end_to_end_and_scores_the_served_trajectory() {
    let out = Command::new(env!("CARGO_BIN_EXE_mvsa"))
        .args(["demo", "--seconds", "4"])
        .output()
        .expect("run mvsa demo");
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "demo failed:\n{stdout}\n{stderr}");
    assert!(stdout.contains("matched the shared world"), "{stdout}");
    // By default the cameras show the episode behind the shipped model's held-out figure.
    assert!(
        stdout.contains("world seed 0, episode 4 (the shipped models' held-out episode)"),
        "{stdout}"
    );
    for camera in ["front", "side", "top"] {
        let row = stdout
            .lines()
            .find(|l| l.starts_with(camera))
            .unwrap_or_default();
        let frames: u64 = row
            .split_whitespace()
            .nth(1)
            .and_then(|v| v.parse().ok())
            .unwrap_or(0);
        assert!(frames >= 30, "{camera}: {row:?}\n{stdout}");
    }
    // The served trajectory came back through mvsa/trajectory and was scored per variable.
    let served: u64 = stdout
        .lines()
        .find_map(|l| {
            l.strip_suffix(" steps served; accuracy against the simulator's ground truth:")
        })
        // "<expert>: <n>"
        .and_then(|n| n.rsplit(' ').next()?.trim().parse().ok())
        .unwrap_or(0);
    assert!(served >= 25, "{stdout}");
    for var in ["onion_loc", "eef_loc", "status", "action"] {
        assert!(
            stdout
                .lines()
                .any(|l| l.starts_with(var) && l.contains('%')),
            "{var} scored:\n{stdout}"
        );
    }
}

#[test]
fn the_demo_refuses_a_stretch_it_cannot_run() {
    for (flags, message) in [
        (
            &["--seconds", "0"][..],
            "invalid value '0' for '--seconds <SECONDS>': must be a positive number of seconds, not 0",
        ),
        (
            &["--seconds", "NaN"][..],
            "'--seconds <SECONDS>': must be a positive number of seconds, not NaN",
        ),
        (
            &["--seconds", "1e30"][..],
            "'--seconds <SECONDS>': 1000000000000000000000000000000 s is longer than a duration can be",
        ),
        (
            &["--fps", "0"][..],
            "invalid value '0' for '--fps <FPS>': must be in (0, 1000], got 0",
        ),
        (
            &["--fps", "fast"][..],
            "'--fps <FPS>': \"fast\" is not a number of frames per second",
        ),
        (
            &["--episode-s", "0"][..],
            "episode_s: 0 is not within 5..=90 seconds for this domain",
        ),
        (
            &["--episode", "99999999999"][..],
            "--episode 99999999999 starts past the world's clock",
        ),
        (
            &["--episode", "100000000"][..],
            "--episode 100000000 starts too far from now for a clock epoch",
        ),
    ] {
        let out = Command::new(env!("CARGO_BIN_EXE_mvsa"))
            .arg("demo")
            .args(flags)
            .output()
            .expect("run mvsa demo");
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{flags:?} ran");
        assert!(stderr.contains(message), "{flags:?}: {stderr}");
        assert!(!stderr.contains("panicked"), "{flags:?}: {stderr}");
        // Refused before anything starts: no router, no server, no trajectory store.
        let stdout = String::from_utf8_lossy(&out.stdout);
        assert!(!stdout.contains("zenoh router"), "{flags:?}: {stdout}");
    }
}
