//! A real external client: the PyPI `eclipse-zenoh` package (installed by
//! `scripts/setup-python-client.sh`, which `scripts/test.sh` runs) queries the server.

// Outside #[test] functions too, a test should stop loudly at the first surprise.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod support;

use std::path::PathBuf;
use std::time::Duration;

use mvsa_tests::{TestRouter, close_session, eventually_async, init_tracing};
use support::*;

fn python() -> Option<PathBuf> {
    if let Some(p) = std::env::var_os("MVSA_PYTHON") {
        return Some(PathBuf::from(p));
    }
    let cache = std::env::var_os("MVSA_CACHE_DIR").map_or_else(
        || PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../.cache"),
        PathBuf::from,
    );
    let p = cache.join("venv-zenoh/bin/python");
    p.is_file().then_some(p)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn the_pypi_zenoh_client_queries_the_trajectory() -> anyhow::Result<()> {
    init_tracing();
    let Some(python) = python() else {
        assert!(
            std::env::var_os("MVSA_REQUIRE_PYTHON_CLIENT").is_none(),
            "no Python Zenoh client: run `bash scripts/setup-python-client.sh`"
        );
        eprintln!("SKIPPED: no Python Zenoh client (run `bash scripts/setup-python-client.sh`)");
        return Ok(());
    };
    // The Python client speaks TCP; the Rust test sessions use the same router.
    let router = TestRouter::start_tcp().await?;
    let data = tempfile::tempdir()?;
    let server = start_server(&router, data.path()).await?;
    let client = router.client().await?;
    let agents = agents(&router, &["front", "side", "top"])?;
    eventually_async(Duration::from_secs(30), "20 steps", || async {
        let s = get_json(&client, "mvsa/status").await.ok()?;
        (s["steps"]["stored"].as_u64()? >= 20).then_some(())
    })
    .await?;
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/python/query_trajectory.py");
    let endpoint = router.endpoint().to_owned();
    let out = tokio::task::spawn_blocking(move || {
        std::process::Command::new(python)
            .arg(script)
            .arg(endpoint)
            .output()
    })
    .await??;
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success(),
        "python client failed:\n{stdout}\n{stderr}"
    );
    let summary: serde_json::Value = serde_json::from_str(stdout.trim())?;
    assert_eq!(summary["key"], "mvsa/trajectory");
    assert_eq!(summary["encoding"], "application/json");
    assert_eq!(summary["steps"], 20);
    assert_eq!(summary["mdp_rows"], 20);
    assert!(summary["error_reply"].as_str().unwrap().contains("color"));
    for a in agents {
        a.stop().await?;
    }
    server.stop().await?;
    close_session(client).await?;
    router.close().await
}
