//! README command 1 runs: the `mvsa demo` binary end to end, briefly.

use std::process::Command;

#[test]
fn the_demo_runs_end_to_end_and_checks_every_camera() {
    let out = Command::new(env!("CARGO_BIN_EXE_mvsa"))
        .args(["demo", "--seconds", "3", "--domain", "patrol"])
        .output()
        .expect("run mvsa demo");
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "demo failed:\n{stdout}\n{stderr}");
    assert!(stdout.contains("matched the shared world"), "{stdout}");
    for camera in ["cam1", "cam2"] {
        let row = stdout
            .lines()
            .find(|l| l.starts_with(camera))
            .unwrap_or_default();
        let frames: u64 = row
            .split_whitespace()
            .nth(1)
            .and_then(|v| v.parse().ok())
            .unwrap_or(0);
        assert!(frames >= 25, "{camera}: {row:?}\n{stdout}");
    }
}
