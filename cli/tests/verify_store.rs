//! `mvsa verify-store` as an operator runs it: the binary over a store the fusion server's
//! own store code wrote, sound and then with a record gone bad; its text, JSON and exit codes.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;
use std::process::{Command, Output};

use mvsa_fusion_server::store::{StepStore, StoreConfig};
use mvsa_tests::stored_step;

fn verify(data_dir: &Path, flags: &[&str]) -> (Option<i32>, String, String) {
    let Output {
        status,
        stdout,
        stderr,
    } = Command::new(env!("CARGO_BIN_EXE_mvsa"))
        .arg("verify-store")
        .arg("--data-dir")
        .arg(data_dir)
        .args(flags)
        .output()
        .unwrap();
    (
        status.code(),
        String::from_utf8(stdout).unwrap(),
        String::from_utf8(stderr).unwrap(),
    )
}

#[test]
fn verify_store_tells_a_sound_store_from_one_with_a_bad_record() {
    let dir = tempfile::tempdir().unwrap();
    let mut config = StoreConfig::new(dir.path());
    config.segment_max_bytes = 300;
    let mut store = StepStore::open(config).unwrap();
    for seq in 0..20 {
        store.append(&stored_step(seq).unwrap()).unwrap();
    }
    drop(store);

    let (code, out, err) = verify(dir.path(), &[]);
    assert_eq!(code, Some(0), "{out}{err}");
    assert!(
        out.starts_with(&format!(
            "step store {} (layout 1, step record 1)\n",
            dir.path().display()
        )),
        "{out}"
    );
    assert!(out.contains("sorter: "), "{out}");
    assert!(out.contains("20 steps, seqs 0..=19, over 1.9 s"), "{out}");
    assert!(out.ends_with("sound: 0 faults, 0 notes\n"), "{out}");

    // A bit flips in the first segment's second record.
    let seg = dir.path().join("steps/sorter/seg-00000000000000000000.log");
    let mut bytes = std::fs::read(&seg).unwrap();
    let second = 8 + u32::from_le_bytes(bytes[..4].try_into().unwrap()) as usize;
    bytes[second + 12] ^= 0x01;
    std::fs::write(&seg, &bytes).unwrap();
    let (code, out, err) = verify(dir.path(), &[]);
    assert_eq!(code, Some(1), "{out}{err}");
    assert!(
        out.contains(&format!(
            "FAULT steps/sorter/seg-00000000000000000000.log at byte {second}: "
        )),
        "{out}"
    );
    assert!(out.contains("1 step (seq 1) lost"), "{out}");
    assert!(out.ends_with("NOT SOUND: 1 fault, 0 notes\n"), "{out}");
    let (code, json, _) = verify(dir.path(), &["--json"]);
    assert_eq!(code, Some(1));
    let audit: serde_json::Value = serde_json::from_str(&json).unwrap();
    let sorter = &audit["experts"][0];
    assert_eq!(sorter["steps"], 19, "{json}");
    assert_eq!(sorter["steps_lost"], 1, "{json}");
    assert_eq!(sorter["findings"][0]["severity"], "fault", "{json}");
    assert_eq!(sorter["findings"][0]["at_byte"], second, "{json}");
    // Read only: the file is as it was.
    assert_eq!(std::fs::read(&seg).unwrap(), bytes);

    // No store there: exit 2, saying why.
    let empty = tempfile::tempdir().unwrap();
    let (code, out, err) = verify(empty.path(), &[]);
    assert_eq!(code, Some(2), "{out}{err}");
    assert!(err.contains("cannot check a step store in"), "{err}");
    assert!(
        err.contains("a data directory holds its steps in a `steps` folder"),
        "{err}"
    );

    // A store of a format this build does not read: exit 2, naming it, the files untouched.
    let format_file = dir.path().join("store.json");
    std::fs::write(
        &format_file,
        r#"{"layout": 1, "step_record": 2, "written_by": "mvsa-fusion-server 9.1.0"}"#,
    )
    .unwrap();
    let (code, out, err) = verify(dir.path(), &[]);
    assert_eq!(code, Some(2), "{out}{err}");
    assert!(
        err.contains("its steps are stored in layout 1, step record 2"),
        "{err}"
    );
    assert!(err.contains("written by mvsa-fusion-server 9.1.0"), "{err}");
    assert_eq!(std::fs::read(&seg).unwrap(), bytes);
}
