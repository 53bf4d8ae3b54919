//! Replaying recorded folders (the project's dataset format and TUM RGB-D), including broken ones.

// Outside #[test] functions too, a test or benchmark should stop loudly at the first surprise.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;
use std::time::Duration;

use clap::Parser as _;
use mvsa_domain::dataset::Dataset;
use mvsa_edge_agent::encode::decode_pixels;
use mvsa_edge_agent::{Args, Config, run};
use mvsa_proto::Frame;
use mvsa_sim::generate::{GenerateConfig, generate};
use mvsa_sim::{World, WorldParams};
use mvsa_tests::{
    STEP_TIMEOUT, TestRouter, close_session, collect_frames, eventually, init_tracing,
    wait_for_subscriber, within,
};

fn make_dataset(dir: &Path) -> Dataset {
    let params = WorldParams {
        width: 64,
        height: 40,
        episode_s: Some(5.0),
        ..WorldParams::default()
    };
    let world = World::from_name("onion_sorting", 3, params).unwrap();
    generate(&world, dir, &GenerateConfig::default()).unwrap();
    Dataset::open(dir).unwrap()
}

fn replay_args(router: &TestRouter, dataset: &Path, extra: &[&str]) -> Args {
    let mut argv = vec![
        "edge-agent",
        "--source",
        "replay",
        "--dataset",
        dataset.to_str().unwrap(),
        "--camera",
        "front",
        "--fps",
        "40",
        "--rgb-encoding",
        "png",
    ];
    argv.extend_from_slice(extra);
    let mut args = Args::try_parse_from(argv).unwrap();
    args.zenoh = router.client_args();
    args
}

async fn replay(
    router: &TestRouter,
    args: Args,
) -> anyhow::Result<(mvsa_edge_agent::Snapshot, Vec<Frame>)> {
    let receiver = router.client().await?;
    let (sub, frames) = collect_frames(&receiver).await?;
    // The agent's first frames must find the subscription at the router already.
    wait_for_subscriber(router, "cams/front/probe").await?;
    let config = Config::from_args(&args)?;
    let summary = within(
        Duration::from_secs(60),
        "replay",
        run(config, std::future::pending()),
    )
    .await??;
    eventually(STEP_TIMEOUT, "replayed frames", || {
        (frames.lock().unwrap().frames.len() as u64 >= summary.published).then_some(())
    })
    .await?;
    drop(sub);
    close_session(receiver).await?;
    let frames = {
        let collected = frames.lock().unwrap();
        assert_eq!(collected.undecodable, 0);
        collected.frames.clone()
    };
    Ok((summary, frames))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn replays_a_dataset_exactly_and_skips_what_is_broken() -> anyhow::Result<()> {
    init_tracing();
    let dir = tempfile::tempdir()?;
    let root = dir.path().join("ds");
    let dataset = make_dataset(&root);
    let entries = dataset.episodes()[0].frames[0].clone();
    let n = entries.len() as u64;
    assert!(n >= 10, "{n} frames");
    let router = TestRouter::start().await?;

    // Intact: every frame, in order, with the recorded pixels. A loaded machine may make the
    // agent drop a frame from its queue (by design, and counted), so frames are matched by seq.
    let check = |frames: &[Frame]| -> anyhow::Result<()> {
        assert!(frames.windows(2).all(|w| w[0].seq < w[1].seq));
        for frame in frames {
            let entry = &entries[frame.seq as usize];
            assert_eq!(decode_pixels(frame)?, dataset.load_frame(entry, 0)?);
        }
        Ok(())
    };
    let (summary, frames) = replay(&router, replay_args(&router, &root, &[])).await?;
    assert_eq!(summary.captured, n);
    assert_eq!(
        frames.len() as u64 + summary.dropped_queue,
        n,
        "{summary:?}"
    );
    check(&frames)?;

    // Preloaded into memory: the same frames.
    let (summary, frames) = replay(&router, replay_args(&router, &root, &["--preload"])).await?;
    assert_eq!(summary.captured, n);
    assert_eq!(
        frames.len() as u64 + summary.dropped_queue,
        n,
        "{summary:?}"
    );
    check(&frames)?;

    // A corrupt image and one of another size are skipped and counted; the rest still flows.
    std::fs::write(&entries[2].rgb, b"\x89PNG\r\n\x1a\nbroken")?;
    image::RgbImage::new(10, 10).save(&entries[5].rgb)?;
    let (summary, frames) = replay(&router, replay_args(&router, &root, &[])).await?;
    assert_eq!(summary.skipped.get("bad_file"), Some(&1), "{summary:?}");
    assert_eq!(summary.skipped.get("size_change"), Some(&1), "{summary:?}");
    assert_eq!(
        frames.len() as u64 + summary.dropped_queue,
        n - 2,
        "{summary:?}"
    );
    // Skipped frames still use up their sequence numbers, so receivers see the gaps.
    let seqs: Vec<u64> = frames.iter().map(|f| f.seq).collect();
    assert!(!seqs.contains(&2) && !seqs.contains(&5));
    assert!(seqs.iter().all(|s| *s < n), "{seqs:?}");

    router.close().await
}

#[test]
fn a_broken_dataset_is_refused_at_start_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("ds");
    let dataset = make_dataset(&root);
    let open_with = |root: &Path, extra: &[&str]| {
        let mut argv = vec!["edge-agent", "--source", "replay", "--camera", "front"];
        argv.extend(["--dataset", root.to_str().unwrap()]);
        argv.extend_from_slice(extra);
        let args = Args::try_parse_from(argv).unwrap();
        Config::from_args(&args)
            .unwrap()
            .open_source()
            .map(|_| ())
            .unwrap_err()
            .to_string()
    };

    let open = |root: &Path| open_with(root, &[]);

    // An episode the dataset does not have is named as such, with the ones it has (it was
    // "no frames of camera front in episode ...").
    let ids: Vec<&str> = dataset.episodes().iter().map(|e| e.id.as_str()).collect();
    let err = open_with(&root, &["--episode", "nope"]);
    assert!(
        err.contains(&format!(
            "no episode \"nope\" in the dataset (it has {})",
            ids.join(", ")
        )),
        "{err}"
    );

    // A missing depth file.
    let depth = dataset.episodes()[0].frames[1][3].depth.clone().unwrap();
    std::fs::remove_file(&depth).unwrap();
    let err = open(&root);
    assert!(err.contains(&depth.display().to_string()), "{err}");

    // A broken index.
    let index = depth.parent().unwrap().parent().unwrap().join("index.csv");
    let text = std::fs::read_to_string(&index).unwrap();
    std::fs::write(&index, format!("{text}not,a,valid\n")).unwrap();
    let err = open(&root);
    assert!(err.contains("index.csv"), "{err}");

    // A camera the dataset does not have.
    let args = Args::try_parse_from([
        "edge-agent",
        "--source",
        "replay",
        "--camera",
        "nosuch",
        "--dataset",
        dir.path().join("nothing").to_str().unwrap(),
    ])
    .unwrap();
    let err = Config::from_args(&args)
        .unwrap()
        .open_source()
        .map(|_| ())
        .unwrap_err()
        .to_string();
    assert!(err.contains("nothing"), "{err}");
}

fn write_tum(dir: &Path, frames: usize) {
    std::fs::create_dir_all(dir.join("rgb")).unwrap();
    std::fs::create_dir_all(dir.join("depth")).unwrap();
    let mut rgb_list = String::from("# color images\n# file: 'test'\n# timestamp filename\n");
    let mut depth_list = String::from("# depth maps\n# file: 'test'\n# timestamp filename\n");
    for i in 0..frames {
        let t = 1305031102.175304 + i as f64 / 30.0;
        let rgb = image::RgbImage::from_fn(32, 24, |x, y| {
            image::Rgb([(x * 8) as u8, (y * 10) as u8, i as u8])
        });
        let depth = image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_fn(32, 24, |x, y| {
            image::Luma([5000 + (x + y * 32) as u16 + i as u16])
        });
        rgb.save(dir.join(format!("rgb/{t:.6}.png"))).unwrap();
        // Depth is stamped a few ms off, as the Kinect's was.
        depth
            .save(dir.join(format!("depth/{:.6}.png", t + 0.004)))
            .unwrap();
        rgb_list.push_str(&format!("{t:.6} rgb/{t:.6}.png\n"));
        depth_list.push_str(&format!("{:.6} depth/{:.6}.png\n", t + 0.004, t + 0.004));
    }
    std::fs::write(dir.join("rgb.txt"), rgb_list).unwrap();
    std::fs::write(dir.join("depth.txt"), depth_list).unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn replays_a_tum_folder_at_5000_units_per_metre() -> anyhow::Result<()> {
    init_tracing();
    let dir = tempfile::tempdir()?;
    write_tum(dir.path(), 8);
    let router = TestRouter::start().await?;
    let mut args = replay_args(&router, dir.path(), &[]);
    args.source = mvsa_edge_agent::SourceKind::Tum;
    args.fps = None; // The recorded 30 FPS.
    let (summary, frames) = replay(&router, args).await?;
    assert_eq!(summary.captured, 8);
    assert_eq!(frames.len(), 8);
    for (i, frame) in frames.iter().enumerate() {
        let depth = frame.depth.as_ref().unwrap();
        assert_eq!(depth.units_per_m, 5000.0);
        let px = decode_pixels(frame)?;
        assert_eq!(px.depth[33], 5000 + 33 + i as u16);
        assert_eq!(&px.rgb[..3], &[0, 0, i as u8]);
    }
    router.close().await
}

#[test]
fn a_broken_tum_list_is_refused_naming_file_and_line() {
    let dir = tempfile::tempdir().unwrap();
    write_tum(dir.path(), 2);
    let list = dir.path().join("rgb.txt");
    let text = std::fs::read_to_string(&list).unwrap();
    std::fs::write(&list, format!("{text}123.0\n")).unwrap();
    let args = Args::try_parse_from([
        "edge-agent",
        "--source",
        "tum",
        "--camera",
        "kinect",
        "--dataset",
        dir.path().to_str().unwrap(),
    ])
    .unwrap();
    let err = Config::from_args(&args)
        .unwrap()
        .open_source()
        .map(|_| ())
        .unwrap_err()
        .to_string();
    assert!(err.contains("line 6") && err.contains("rgb.txt"), "{err}");
}
