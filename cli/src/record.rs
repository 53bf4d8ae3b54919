//! `mvsa record`: the first step of learning from observation (record, annotate, train).
//! Subscribes to every camera of a domain, synchronizes their frames with the fusion server's
//! synchronizer and writes the sets as a dataset in the project's format, with an empty labels
//! template for annotators; the trainer reads it back as it reads simulated datasets.

use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;
use std::time::Duration;

use anyhow::{Context, Result, anyhow, bail};
use mvsa_domain::DomainSpec;
use mvsa_domain::dataset::{
    CameraMeta, CameraStep, DatasetWriter, RgbFormat, StepRecord, unlabelled_experts,
};
use mvsa_edge_agent::encode::decode_pixels;
use mvsa_fusion_server::intake::FreezeWatch;
use mvsa_fusion_server::metrics::LogLimiter;
use mvsa_fusion_server::server::{
    CLOCK_PROBE_EVERY, FROZEN_AFTER_S, frozen_after_frames, query_clocks,
};
use mvsa_fusion_server::sync::{
    ClockChange, ClockReading, ClockWatch, Pacer, ProbeChange, SyncConfig, Synchronizer,
};
use mvsa_proto::clock::decode_clock_reading;
use mvsa_proto::keys::CamPrefix;
use mvsa_proto::{DecodeLimits, Frame, decode_frame};
use mvsa_transport::ZenohArgs;

/// Flags of `mvsa record`.
#[derive(Debug, Clone, clap::Args)]
pub struct RecordArgs {
    /// The domain whose views to record: a built-in name or a spec file.
    #[arg(long, default_value = "onion_sorting")]
    pub domain: String,
    /// The new dataset folder (must not exist or be empty).
    #[arg(long)]
    pub out: PathBuf,
    /// Stop after this many seconds (default: until Ctrl-C).
    #[arg(long, value_parser = crate::parse_seconds)]
    pub seconds: Option<f64>,
    /// How long to wait for the first frame of every camera.
    #[arg(long, default_value_t = 10.0, value_parser = crate::parse_seconds)]
    pub wait_s: f64,
    /// Store RGB as JPEG (quality 90) instead of lossless PNG.
    #[arg(long)]
    pub jpeg: bool,
    #[arg(long, default_value = "cams")]
    pub cams_prefix: String,
    /// Query every camera host's clock (`<cams>/*/clock`) every N seconds, as the fusion server
    /// does (1 to 86400).
    #[arg(long, default_value_t = CLOCK_PROBE_EVERY.as_secs(),
          value_parser = clap::value_parser!(u64).range(1..=86_400))]
    pub clock_query_s: u64,
    #[command(flatten)]
    pub zenoh: ZenohArgs,
}

/// What a recording wrote.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RecordSummary {
    pub steps: u64,
    pub partial_steps: u64,
    /// Frames written, by camera.
    pub frames: BTreeMap<String, u64>,
    /// Frames refused (undecodable, unknown camera, wrong size, out of order), by cause.
    pub rejected: BTreeMap<String, u64>,
    /// Frames left out, by camera, to record a camera faster than the domain's frame rate at
    /// that rate (the rate the dataset declares and the networks train at; see [`Pacer`]).
    pub thinned: BTreeMap<String, u64>,
    /// Frames not written, by camera, because its picture had stayed the same bit for bit for
    /// a second (a frozen stream, as the fusion server judges it): their steps record the
    /// camera as giving no frame, so no network trains on a picture of an instant gone by.
    pub frozen: BTreeMap<String, u64>,
    /// Cameras whose capture delay was further from the others' than the sync tolerance (their
    /// host clock is off, or their frames slow to arrive; see [`ClockWatch`]), with the offset
    /// in ms when first judged off. One behind misses the steps its frames are too late for.
    pub clock_suspects: BTreeMap<String, f64>,
    /// Cameras left out of the recording for a time, their stamps ahead of the other cameras'
    /// (`ClockWatch::left_out`: they would set every step's time, and the others' frames would
    /// miss it): while left out, their view is absent from the steps.
    pub clock_left_out: BTreeSet<String>,
    /// Each camera host's clock minus this host's (ms), as queried (`<cams>/<camera>/clock`),
    /// for the hosts that answer.
    pub clock_offsets_ms: BTreeMap<String, f64>,
    /// Cameras whose host gave no clock reading to the last queries (at least
    /// [`ClockWatch::UNANSWERED_WARN`] in a row when the recording ended), with how many: their
    /// clock was not checked.
    pub clock_unanswered: BTreeMap<String, u32>,
}

/// Records until `stop` resolves or `--seconds` pass.
pub async fn run(args: RecordArgs, stop: impl Future<Output = ()>) -> Result<RecordSummary> {
    let spec = DomainSpec::builtin_or_path(&args.domain)
        .with_context(|| format!("--domain {}", args.domain))?;
    let prefix = CamPrefix::new(&args.cams_prefix).context("--cams-prefix")?;
    let cameras: Vec<String> = spec.views.iter().map(|v| v.camera.clone()).collect();
    // Before waiting for the cameras: a recording with nowhere to go is refused at once.
    DatasetWriter::check_root(&args.out)
        .with_context(|| format!("--out {}", args.out.display()))?;
    let session = zenoh::open(args.zenoh.to_config()?)
        .await
        .map_err(|e| anyhow!("zenoh: {e}"))?;
    let sub = session
        .declare_subscriber(prefix.all())
        .await
        .map_err(|e| anyhow!("zenoh: {e}"))?;
    let mut summary = RecordSummary::default();
    let limits = DecodeLimits::default();

    // The dataset declares each camera's size: learn it from the first frame of each.
    let mut first: BTreeMap<usize, Frame> = BTreeMap::new();
    let deadline = tokio::time::Instant::now() + Duration::from_secs_f64(args.wait_s.max(0.0));
    while first.len() < cameras.len() {
        let sample = match tokio::time::timeout_at(deadline, sub.recv_async()).await {
            Ok(Ok(s)) => s,
            Ok(Err(e)) => bail!("zenoh: {e}"),
            Err(_) => {
                let missing: Vec<&str> = (0..cameras.len())
                    .filter(|i| !first.contains_key(i))
                    .map(|i| cameras[i].as_str())
                    .collect();
                bail!(
                    "no frames from camera(s) {} within {} s on {}",
                    missing.join(", "),
                    args.wait_s,
                    prefix.all()
                );
            }
        };
        match classify(&prefix, &cameras, &sample, &limits) {
            Ok((view, frame)) => {
                first.entry(view).or_insert(frame);
            }
            Err(cause) => reject(&mut summary, cause),
        }
    }
    let metas: Vec<CameraMeta> = spec
        .views
        .iter()
        .enumerate()
        .map(|(i, view)| {
            let f = &first[&i];
            CameraMeta {
                view: view.name.clone(),
                camera: view.camera.clone(),
                width: f.width,
                height: f.height,
                depth_units_per_m: f
                    .depth
                    .as_ref()
                    .map_or(spec.depth_units_per_m, |d| d.units_per_m.round() as u32),
                rgb_format: if args.jpeg {
                    RgbFormat::Jpeg
                } else {
                    RgbFormat::Png
                },
                intrinsics: f.intrinsics.map(|k| mvsa_domain::dataset::Intrinsics {
                    fx: f64::from(k.fx),
                    fy: f64::from(k.fy),
                    cx: f64::from(k.cx),
                    cy: f64::from(k.cy),
                }),
                world_from_cam: None,
            }
        })
        .collect();
    let mut generator = toml::Table::new();
    generator.insert(
        "source".into(),
        toml::Value::String(format!("zenoh {}", prefix.all())),
    );
    let writer = DatasetWriter::create(
        &args.out,
        &spec,
        metas.clone(),
        generator,
        concat!("mvsa record ", env!("CARGO_PKG_VERSION")),
    )?;
    let mut episode = writer.episode("ep000000")?;

    let mut sync = Synchronizer::new(cameras.len(), SyncConfig::for_rate(spec.frame_rate_hz));
    // A camera sending once a second or less goes silent and back every time: logged at most
    // every 10 s per camera and kind, as the server does.
    let warn_log = LogLimiter::new(Duration::from_secs(10));
    let mut freeze = vec![FreezeWatch::default(); cameras.len()];
    let frozen_after = frozen_after_frames(FROZEN_AFTER_S, spec.frame_rate_hz);
    let mut pacers = vec![Pacer::default(); cameras.len()];
    let mut clocks = ClockWatch::new(cameras.len(), sync.config().tolerance_ns);
    // The camera hosts' clocks, queried as the fusion server does: the clock warning then says
    // whether a camera's clock is off or its frames are slow to arrive.
    // (A reading the loop has no room for is one of many, dropped.)
    // Readings and the end of each query go down one channel, so a query's end follows its
    // readings.
    let (readings_tx, mut readings) = tokio::sync::mpsc::channel(64);
    let clock_every = Duration::from_secs(args.clock_query_s);
    let probe = {
        let (prefix, cameras) = (prefix.clone(), cameras.clone());
        let done_tx = readings_tx.clone();
        tokio::spawn(query_clocks(
            session.clone(),
            prefix.all_clocks(),
            clock_every,
            move |key, payload, sent_ns, received_ns| {
                let reading = prefix
                    .parse_clock(key)
                    .ok()
                    .and_then(|c| cameras.iter().position(|name| name == c.as_str()))
                    .ok_or("unknown_camera")
                    .and_then(|view| {
                        let camera_ns =
                            decode_clock_reading(payload).map_err(|_| "clock_reading")?;
                        Ok((view, ClockReading::new(sent_ns, received_ns, camera_ns)))
                    });
                let _ = readings_tx.try_send(ClockEvent::Reading(reading));
            },
            move |sent_ns| {
                let _ = done_tx.try_send(ClockEvent::Done(sent_ns));
            },
        ))
    };
    let now_ns = mvsa_edge_agent::unix_now_ns;
    for (view, frame) in std::mem::take(&mut first) {
        let (t, seq) = (frame.capture_ns, frame.seq);
        pacers[view].admit(t, seq, spec.frame_rate_hz);
        // The first frames are in order per camera by construction.
        let _ = sync.push(view, t, seq, now_ns(), frame);
    }
    let until = args
        .seconds
        .map(|s| tokio::time::Instant::now() + Duration::from_secs_f64(s.max(0.0)));
    tokio::pin!(stop);
    let mut tick = tokio::time::interval(Duration::from_millis(20));
    let mut step = 0u64;
    let mut epoch_ns: Option<u64> = None;
    // The first error stops the recording; what was written before it is kept, finished and
    // listed in dataset.toml (every step and frame is whole or absent, see DatasetWriter).
    let mut stopped: Option<anyhow::Error> = None;
    'record: loop {
        tokio::select! {
            () = &mut stop => break,
            Some(event) = readings.recv() => match event {
                ClockEvent::Reading(Ok((view, reading))) => {
                    if let Some(offset_ms) = clocks.probed(view, reading) {
                        tracing::warn!("{}", clocks.own_clock_warning(offset_ms));
                    }
                    leave_out(&mut sync, &cameras, &mut summary, clocks.left_out_changes());
                }
                ClockEvent::Reading(Err(cause)) => reject(&mut summary, cause),
                // Every camera is taken as up: the recording waited for each at the start.
                ClockEvent::Done(sent_ns) => {
                    for change in clocks.query_done(sent_ns, clock_every, &vec![true; cameras.len()]) {
                        if let ProbeChange::Unanswered { camera, queries } = change {
                            let name = cameras[camera].as_str();
                            tracing::warn!(
                                camera = name,
                                "camera {name}'s host has given no clock reading to the last \
                                 {queries} clock queries: its clock is not checked"
                            );
                        }
                    }
                }
            },
            () = async { match until { Some(u) => tokio::time::sleep_until(u).await, None => std::future::pending().await } } => break,
            sample = sub.recv_async() => {
                let sample = match sample {
                    Ok(sample) => sample,
                    Err(e) => {
                        stopped = Some(anyhow!("zenoh: {e}"));
                        break;
                    }
                };
                match classify(&prefix, &cameras, &sample, &limits) {
                    Ok((view, frame)) if (frame.width, frame.height) != (metas[view].width, metas[view].height) => {
                        drop(frame);
                        reject(&mut summary, "size_change");
                    }
                    Ok((view, frame)) => {
                        let (t, seq) = (frame.capture_ns, frame.seq);
                        for change in clocks.observe(view, now_ns(), t, seq) {
                            if let ClockChange::Off { camera, off_ms } = change {
                                let name = cameras[camera].as_str();
                                tracing::warn!(camera = name, "{}", clocks.warning(camera, off_ms));
                                summary.clock_suspects.entry(name.to_owned()).or_insert(off_ms);
                            }
                        }
                        leave_out(&mut sync, &cameras, &mut summary, clocks.left_out_changes());
                        if !pacers[view].admit(t, seq, spec.frame_rate_hz) {
                            sync.skip(view, seq, now_ns());
                            *summary.thinned.entry(cameras[view].clone()).or_default() += 1;
                        } else if sync.push(view, t, seq, now_ns(), frame).is_err() {
                            reject(&mut summary, "out_of_order_or_late");
                        }
                    }
                    Err(cause) => reject(&mut summary, cause),
                }
            }
            _ = tick.tick() => {}
        }
        while let Some(set) = sync.poll(now_ns()) {
            let epoch = *epoch_ns.get_or_insert(set.time_ns);
            let mut cams = BTreeMap::new();
            for (view, slot) in set.frames.iter().enumerate() {
                let mut cs = CameraStep::default();
                if let Some((t, frame)) = slot {
                    match decode_pixels(frame) {
                        Ok(pixels) if freeze[view].frozen(&pixels.rgb, frozen_after).is_some() => {
                            let camera = cameras[view].as_str();
                            *summary.frozen.entry(camera.to_owned()).or_default() += 1;
                            if let Some(suppressed) = warn_log.check(&format!("frozen/{camera}")) {
                                tracing::warn!(
                                    suppressed,
                                    camera,
                                    "camera {camera}'s picture has not changed, bit for bit, for \
                                     {frozen_after} frames (a frozen camera or driver): its frames \
                                     are not recorded until it changes"
                                );
                            }
                        }
                        Ok(pixels) => {
                            if let Err(e) =
                                episode.write_frame(&cameras[view], frame.seq, *t as i64, &pixels)
                            {
                                stopped = Some(e.into());
                                break 'record;
                            }
                            cs.frame = Some(frame.seq);
                            cs.capture_ns = Some(*t as i64);
                            *summary.frames.entry(cameras[view].clone()).or_default() += 1;
                        }
                        Err(_) => reject(&mut summary, "bad_image"),
                    }
                }
                cams.insert(cameras[view].clone(), cs);
            }
            let written = episode.write_step(&StepRecord {
                step,
                t_ns: set.time_ns.saturating_sub(epoch) as i64,
                cameras: cams,
                experts: unlabelled_experts(&spec),
            });
            if let Err(e) = written {
                stopped = Some(e.into());
                break 'record;
            }
            step += 1;
            summary.partial_steps += u64::from(set.partial);
        }
        for (view, silent) in sync.take_silence_changes() {
            let camera = cameras[view].as_str();
            let kind = if silent { "silent" } else { "heard" };
            let Some(suppressed) = warn_log.check(&format!("{kind}/{camera}")) else {
                continue;
            };
            if silent {
                tracing::warn!(
                    suppressed,
                    camera,
                    "nothing arrived from camera {camera} for {:.0} ms: steps are recorded \
                     without it until it sends again",
                    sync.config().silent_after_ns as f64 * 1e-6
                );
            } else {
                tracing::info!(suppressed, camera, "camera {camera} sends again");
            }
        }
        // The clock watch saw each step as it observed the frame, and started over.
        for clock_step in sync.take_clock_steps() {
            let camera = cameras[clock_step.camera].as_str();
            tracing::warn!(
                camera,
                "camera {camera}'s capture clock went back {:.3} s (its sequence runs on): \
                 recorded on from its new stamps; the steps after it are earlier than those \
                 before",
                clock_step.back_ns as f64 * 1e-9
            );
        }
    }
    summary.steps = step;
    probe.abort();
    summary.clock_offsets_ms = (0..cameras.len())
        .filter_map(|view| Some((cameras[view].clone(), clocks.reading(view)?.offset_ms)))
        .collect();
    summary.clock_unanswered = (0..cameras.len())
        .map(|view| (cameras[view].clone(), clocks.unanswered(view)))
        .filter(|&(_, n)| n >= ClockWatch::UNANSWERED_WARN)
        .collect();
    let finished = episode.finish().and_then(|()| writer.finish());
    drop(sub);
    let closed = session.close().await.map_err(|e| anyhow!("zenoh: {e}"));
    let out = args.out.display();
    match (stopped, finished) {
        (None, Ok(_)) => closed.map(|()| summary),
        (Some(e), Ok(_)) => Err(e.context(format!(
            "recording stopped after {step} steps; {out} holds them, a dataset as it stands"
        ))),
        (Some(e), Err(f)) => Err(e.context(format!(
            "recording stopped after {step} steps, and {out} could not be finished ({f})"
        ))),
        (None, Err(f)) => Err(anyhow::Error::from(f).context(format!("finishing {out}"))),
    }
}

/// What the clock query task hands the recording loop.
enum ClockEvent {
    /// A host's answer: the view and its reading, or why it is refused.
    Reading(Result<(usize, ClockReading), &'static str>),
    /// A query (sent at this time) is done: every host answered or it timed out.
    Done(u64),
}

/// As the fusion server does: a camera whose stamps are ahead of the others' does not set the
/// sets' time (see `ClockWatch::left_out`).
fn leave_out<T>(
    sync: &mut Synchronizer<T>,
    cameras: &[String],
    summary: &mut RecordSummary,
    changes: Vec<(usize, bool)>,
) {
    for (camera, out) in changes {
        sync.set_clock_suspect(camera, out);
        let name = cameras[camera].as_str();
        if out {
            summary.clock_left_out.insert(name.to_owned());
            tracing::warn!(
                camera = name,
                "camera {name} left out of the recording: its stamps are ahead of the other \
                 cameras'; its frames are not recorded until its clock agrees with theirs"
            );
        } else {
            tracing::info!(camera = name, "camera {name} is recorded again");
        }
    }
}

fn reject(summary: &mut RecordSummary, cause: &str) {
    *summary.rejected.entry(cause.to_owned()).or_default() += 1;
}

/// The view and decoded frame of a sample, or why it is refused.
fn classify(
    prefix: &CamPrefix,
    cameras: &[String],
    sample: &zenoh::sample::Sample,
    limits: &DecodeLimits,
) -> Result<(usize, Frame), &'static str> {
    let camera = prefix
        .parse_frame(sample.key_expr().as_str())
        .map_err(|_| "foreign_key")?;
    let view = cameras
        .iter()
        .position(|c| c == camera.as_str())
        .ok_or("unknown_camera")?;
    let frame = decode_frame(&sample.payload().to_bytes(), limits).map_err(|e| e.cause())?;
    if frame.camera != camera {
        return Err("camera_mismatch");
    }
    Ok((view, frame))
}
