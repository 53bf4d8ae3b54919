//! Step store benchmark: `cargo bench --profile dev -p mvsa-fusion-server --bench store`
//! (`-- --days 0.5,1,2` for the store sizes, in days of one expert at 10 Hz). Figures go in
//! the crate README.
//!
//! For each size it writes an onion-sorting expert's log of that many steps (3 state
//! variables, 3 views, as the server stores them; fsync once a second, to build it quickly),
//! closes it and measures what a restart pays: `StepStore::open` (the server serves nothing
//! until it returns), the resident memory it leaves (RSS after minus before), and one query of 1000 steps from
//! the middle of the history (a disk read) and one of the newest (from memory). Then the
//! scrub's own pace, unthrottled: one pass over every closed segment (`scrub::pass`, as the
//! server's scrub thread runs it, with no rate limit), MiB per second, which its default rate
//! limit (`scrub::SCRUB_RATE`) must stay under. Last, `mvsa verify-store`'s audit of the whole
//! store (`audit::audit`, every segment the newest included), MiB per second.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::time::{Duration, Instant};

use mvsa_fusion_server::audit;
use mvsa_fusion_server::scrub::{self, Scrub, ScrubConfig};
use mvsa_fusion_server::store::{Durability, Range, ReadPlan, StepStore, StoreConfig};
use mvsa_proto::{ExpertId, Prediction, Step, ViewContribution};

/// Steps per day of one expert at the domain's 10 Hz.
const STEPS_PER_DAY: f64 = 864_000.0;
const PERIOD_NS: u64 = 100_000_000;
const T0_NS: u64 = 1_798_000_000_000_000_000;

fn step(seq: u64) -> Step {
    let prediction = |name: &str, label: &str, index: u32| Prediction {
        name: name.into(),
        label: label.into(),
        index: Some(index),
        prob: 0.87,
    };
    let time_ns = T0_NS + seq * PERIOD_NS;
    Step {
        expert: ExpertId::new("sorter").unwrap(),
        seq,
        time_ns,
        span_ns: 4_000_000,
        states: vec![
            prediction("onion_loc", "on_conveyor", (seq % 4) as u32),
            prediction("eef_loc", "at_home", (seq % 3) as u32),
            prediction("status", "unknown", (seq % 2) as u32),
        ],
        action: prediction("action", "pick", (seq % 5) as u32),
        views: ["front", "side", "top"]
            .iter()
            .map(|v| ViewContribution {
                view: (*v).into(),
                present: true,
                state_weight: 0.33,
                action_weight: 0.33,
                capture_ns: Some(time_ns - 2_000_000),
            })
            .collect(),
        model_id: "4f6a0c1e9b2d7a35".into(),
    }
}

/// The resident set (VmRSS) of this process, MiB.
fn rss_mib() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmRSS:"))?
                .split_whitespace()
                .nth(1)?
                .parse::<f64>()
                .ok()
        })
        .map_or(f64::NAN, |kib| kib / 1024.0)
}

fn read(plan: ReadPlan) -> (usize, Duration) {
    let t = Instant::now();
    let page = plan.read();
    (page.steps.len(), t.elapsed())
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    if args.iter().any(|a| a == "--help") {
        println!(
            "store bench: --days D1,D2,... (store sizes in days of one expert at 10 Hz; default 0.25,1,3)"
        );
        return;
    }
    let days: Vec<f64> = args
        .iter()
        .position(|a| a == "--days")
        .and_then(|i| args.get(i + 1))
        .map_or_else(
            || vec![0.25, 1.0, 3.0],
            |v| v.split(',').filter_map(|d| d.trim().parse().ok()).collect(),
        );
    println!(
        "days    steps      MiB   write s   open s   open RSS +MiB   1000 old ms   1000 newest ms   scrub MiB/s   verify-store MiB/s"
    );
    for d in days {
        let n = (d * STEPS_PER_DAY) as u64;
        let dir = tempfile::tempdir().unwrap();
        let mut config = StoreConfig::new(dir.path());
        config.durability = Durability::Interval(Duration::from_secs(1));
        let t = Instant::now();
        {
            let mut store = StepStore::open(config.clone()).unwrap();
            for seq in 0..n {
                store.append(&step(seq)).unwrap();
            }
        }
        let write_s = t.elapsed().as_secs_f64();
        let bytes: u64 = std::fs::read_dir(dir.path().join("steps/sorter"))
            .unwrap()
            .map(|e| e.unwrap().metadata().unwrap().len())
            .sum();
        let rss_before = rss_mib();
        let t = Instant::now();
        let store = StepStore::open(config).unwrap();
        let open_s = t.elapsed().as_secs_f64();
        let rss_growth = rss_mib() - rss_before;
        assert_eq!(store.len("sorter"), n);
        let mid = T0_NS + n / 2 * PERIOD_NS;
        let old = store.plan(
            "sorter",
            Range {
                since_ns: mid,
                until_ns: u64::MAX,
                from_seq: 0,
                limit: 1000,
            },
        );
        let (got_old, old_t) = read(old);
        let newest = store.plan(
            "sorter",
            Range {
                since_ns: T0_NS + n.saturating_sub(1000) * PERIOD_NS,
                until_ns: u64::MAX,
                from_seq: 0,
                limit: 1000,
            },
        );
        let (got_new, new_t) = read(newest);
        assert_eq!((got_old, got_new), (1000, 1000));
        let unthrottled = ScrubConfig {
            rate_bytes_per_s: u64::MAX,
            ..ScrubConfig::default()
        };
        let state = Scrub::new(&unthrottled, None);
        let stop = std::sync::atomic::AtomicBool::new(false);
        let closed = store.closed_segments();
        let t = Instant::now();
        let pass = scrub::pass(&closed, unthrottled, &state, None, &stop).unwrap();
        let scrub_mib_s = pass.bytes as f64 / f64::from(1 << 20) / t.elapsed().as_secs_f64();
        assert!(pass.corrupt.is_empty(), "{:?}", pass.corrupt);
        assert_eq!(pass.segments, closed.len() as u64);
        let t = Instant::now();
        let found = audit::audit(dir.path()).unwrap();
        let audit_mib_s = bytes as f64 / f64::from(1 << 20) / t.elapsed().as_secs_f64();
        assert_eq!((found.faults(), found.notes()), (0, 0), "{found:?}");
        assert_eq!(found.experts[0].steps, n);
        println!(
            "{d:<6} {n:>8} {:>8.0} {write_s:>9.1} {open_s:>8.2} {rss_growth:>15.1} {:>13.2} {:>16.2} {scrub_mib_s:>13.0} {audit_mib_s:>20.0}",
            bytes as f64 / (1 << 20) as f64,
            old_t.as_secs_f64() * 1e3,
            new_t.as_secs_f64() * 1e3,
        );
    }
}
