//! Property tests: mixed-radix state ids are a bijection, and the dataset reader returns an
//! error (never panics) whatever bytes its files hold.
// Helpers outside #[test] functions are not covered by clippy.toml's allow-unwrap-in-tests.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::BTreeMap;

use mvsa_domain::{
    CameraMeta, CameraStep, Dataset, DatasetWriter, DomainSpec, RgbFormat, RgbdFrame, StateVar,
    StepRecord,
};
use proptest::prelude::*;

fn spec_with(counts: &[usize]) -> DomainSpec {
    let mut spec = DomainSpec::builtin("onion_sorting").unwrap();
    spec.state = counts
        .iter()
        .enumerate()
        .map(|(i, &n)| StateVar {
            name: format!("v{i}"),
            classes: (0..n).map(|c| format!("c{c}")).collect(),
        })
        .collect();
    spec.validate().unwrap();
    spec
}

proptest! {
    #[test]
    fn state_id_is_a_bijection(counts in prop::collection::vec(1usize..6, 1..5)) {
        let spec = spec_with(&counts);
        let n = spec.n_states();
        let mut seen = vec![false; n];
        for (id, was_seen) in seen.iter_mut().enumerate() {
            let classes = spec.state_classes(id).unwrap();
            prop_assert_eq!(spec.state_id(&classes).unwrap(), id);
            prop_assert!(!*was_seen);
            *was_seen = true;
        }
        prop_assert!(spec.state_classes(n).is_err());
    }
}

fn small_dataset(root: &std::path::Path) {
    let spec = DomainSpec::builtin("patrol").unwrap();
    let cams = spec
        .views
        .iter()
        .map(|v| CameraMeta {
            view: v.name.clone(),
            camera: v.camera.clone(),
            width: 3,
            height: 2,
            depth_units_per_m: 1000,
            rgb_format: RgbFormat::Png,
            intrinsics: None,
            world_from_cam: None,
        })
        .collect();
    let w = DatasetWriter::create(root, &spec, cams, toml::Table::new(), "t").unwrap();
    let mut ep = w.episode("e0").unwrap();
    let f = RgbdFrame::new(3, 2, 1000);
    for s in 0..2u64 {
        for v in &spec.views {
            ep.write_frame(&v.camera, s, s as i64, &f).unwrap();
        }
        let cameras: BTreeMap<String, CameraStep> = spec
            .views
            .iter()
            .map(|v| {
                (
                    v.camera.clone(),
                    CameraStep {
                        frame: Some(s),
                        capture_ns: Some(s as i64),
                        ..CameraStep::default()
                    },
                )
            })
            .collect();
        ep.write_step(&StepRecord {
            step: s,
            t_ns: s as i64,
            cameras,
            experts: mvsa_domain::unlabelled_experts(&spec),
        })
        .unwrap();
    }
    ep.finish().unwrap();
    w.finish().unwrap();
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 48, ..ProptestConfig::default() })]
    #[test]
    fn reader_never_panics_on_corrupt_files(
        which in 0usize..5,
        bytes in prop::collection::vec(any::<u8>(), 0..200),
        keep in 0usize..400,
    ) {
        let dir = tempfile::tempdir().unwrap();
        small_dataset(dir.path());
        let files = [
            "dataset.toml",
            "episodes/e0/labels.jsonl",
            "episodes/e0/cam1/index.csv",
            "episodes/e0/cam2/rgb/000001.png",
            "episodes/e0/cam1/depth/000000.png",
        ];
        let path = dir.path().join(files[which]);
        // Either a truncated original followed by garbage, or garbage alone.
        let mut content = std::fs::read(&path).unwrap();
        content.truncate(keep.min(content.len()));
        content.extend_from_slice(&bytes);
        std::fs::write(&path, &content).unwrap();
        if let Ok(ds) = Dataset::open(dir.path()) {
            for e in 0..ds.episodes().len() {
                for step in ds.steps(e) {
                    let _ = step;
                }
            }
        }
    }
}
