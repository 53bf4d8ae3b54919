//! The client side of `mvsa/trajectory`, for Rust callers (the demo, tests): every stored step,
//! paging with `from_seq` until a page is not truncated.

use std::time::Duration;

use anyhow::{Result, anyhow};
use mvsa_proto::{Step, TrajectoryPage};

/// Every step served on `key` (`mvsa/trajectory` or `mvsa/trajectory/<expert>`), oldest first.
pub async fn fetch_trajectory(session: &zenoh::Session, key: &str) -> Result<Vec<Step>> {
    let mut steps: Vec<Step> = Vec::new();
    let mut from_seq = 0u64;
    loop {
        let selector = format!(
            "{key}?from_seq={from_seq};limit={}",
            crate::query::MAX_LIMIT
        );
        let replies = session
            .get(selector.as_str())
            .timeout(Duration::from_secs(10))
            .await
            .map_err(|e| anyhow!("{selector}: {e}"))?;
        let reply = replies
            .recv_async()
            .await
            .map_err(|_| anyhow!("no reply to {selector}"))?;
        let sample = reply.result().map_err(|e| {
            anyhow!(
                "{selector}: {}",
                e.payload().try_to_string().unwrap_or_default()
            )
        })?;
        let page: TrajectoryPage = serde_json::from_slice(&sample.payload().to_bytes())?;
        let Some(last) = page.steps.last() else {
            return Ok(steps);
        };
        from_seq = last.seq + 1;
        steps.extend(page.steps);
        if !page.truncated {
            return Ok(steps);
        }
    }
}
