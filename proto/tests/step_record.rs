//! The bincode encoding of a [`Step`], as the fusion server's step store keeps it on disk:
//! golden bytes pinned to [`STEP_RECORD_VERSION`].

// Outside #[test] functions too, a test should stop loudly at the first surprise.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use mvsa_proto::{
    ExpertId, Prediction, STEP_RECORD_VERSION, Step, TRAJECTORY_PAGE_BINCODE_ENCODING,
    ViewContribution,
};

fn step() -> Step {
    Step {
        expert: ExpertId::new("sorter").unwrap(),
        seq: 300,
        time_ns: 1_700_000_000_123_456_789,
        span_ns: 2_000_000,
        states: vec![Prediction {
            name: "onion_loc".into(),
            label: "at_home".into(),
            index: Some(2),
            prob: 0.5,
        }],
        action: Prediction {
            name: "action".into(),
            label: "unknown".into(),
            index: None,
            prob: 1.0,
        },
        views: vec![ViewContribution {
            view: "front".into(),
            present: true,
            state_weight: 0.25,
            action_weight: 0.0,
            capture_ns: Some(1_700_000_000_120_000_000),
        }],
        model_id: "m1".into(),
    }
}

/// The step above in version 1. Should this test fail, `Step`'s encoding changed: every step
/// store on disk was written in the old one. Bump [`STEP_RECORD_VERSION`] (the store then
/// refuses old data directories by name instead of reading their steps as damaged), give the
/// store a way to read the old version, and pin the new bytes here.
const GOLDEN_V1: &str = "06736f72746572\
fb2c01\
fd15cd853dfe9c9717\
fc80841e00\
01\
096f6e696f6e5f6c6f63\
0761745f686f6d65\
0102\
0000003f\
06616374696f6e\
07756e6b6e6f776e\
00\
0000803f\
01\
0566726f6e74\
01\
0000803e\
00000000\
01fd000e513dfe9c9717\
026d31";

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

#[test]
fn a_steps_encoding_is_pinned_to_its_record_version() {
    assert_eq!(STEP_RECORD_VERSION, 1, "pin the new version's bytes below");
    let bytes = bincode::serde::encode_to_vec(step(), bincode::config::standard()).unwrap();
    assert_eq!(hex(&bytes), GOLDEN_V1);
    let (back, read): (Step, usize) =
        bincode::serde::decode_from_slice(&bytes, bincode::config::standard()).unwrap();
    assert_eq!((back, read), (step(), bytes.len()));
}

#[test]
fn the_bincode_replys_encoding_names_the_step_record_version() {
    let (_, version) = TRAJECTORY_PAGE_BINCODE_ENCODING.rsplit_once(".v").unwrap();
    assert_eq!(version.parse::<u32>().unwrap(), STEP_RECORD_VERSION);
    assert!(TRAJECTORY_PAGE_BINCODE_ENCODING.starts_with("application/octet-stream;"));
}
