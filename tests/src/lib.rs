//! Test support for MVSA's cross-process tests: an in-process Zenoh router on a unix socket or
//! an ephemeral TCP port, client sessions with multicast scouting off, every await under a
//! timeout, and teardown in a fixed order (clients, then the router).

use std::future::Future;
use std::net::TcpListener;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::{Context, Result, anyhow};
use mvsa_proto::keys::CamPrefix;
use mvsa_proto::{DecodeLimits, Frame, decode_frame};
use mvsa_transport::{ZenohArgs, router_config};
use zenoh::Session;
use zenoh::pubsub::Subscriber;

/// The wire bytes of a raw RGB-D frame of `camera` whose every RGB byte is `level` (100: flat
/// grey; 255: blown out), with zero depth: a valid frame for tests that need no picture.
pub fn uniform_frame(
    camera: &str,
    w: u32,
    h: u32,
    capture_ns: u64,
    seq: u64,
    level: u8,
) -> Result<Vec<u8>> {
    Ok(mvsa_proto::encode_frame(&Frame {
        camera: mvsa_proto::CameraId::new(camera)?,
        seq,
        capture_ns,
        width: w,
        height: h,
        rgb_encoding: mvsa_proto::RgbEncoding::RawRgb8,
        rgb: vec![level; (w * h * 3) as usize],
        depth: Some(mvsa_proto::Depth {
            encoding: mvsa_proto::DepthEncoding::RawU16,
            units_per_m: 1000.0,
            data: vec![0; (w * h * 2) as usize],
        }),
        intrinsics: None,
    })?)
}

/// Step `seq` of the onion domain's one expert, `sorter`, 100 ms after the one before from 1 s:
/// for a step store written by hand (no views, one state variable).
pub fn stored_step(seq: u64) -> Result<mvsa_proto::Step> {
    let prediction = |name: &str, label: &str| mvsa_proto::Prediction {
        name: name.into(),
        label: label.into(),
        index: Some(0),
        prob: 0.9,
    };
    Ok(mvsa_proto::Step {
        expert: mvsa_proto::ExpertId::new("sorter")?,
        seq,
        time_ns: 1_000_000_000 + seq * 100_000_000,
        span_ns: 3,
        states: vec![prediction("onion_loc", "at_home")],
        action: prediction("action", "claim"),
        views: Vec::new(),
        model_id: "earlier".into(),
    })
}

/// `program` run in a child whose files may grow to at most `blocks` blocks of 512 bytes
/// (`ulimit -f`, RLIMIT_FSIZE), with SIGXFSZ ignored: a write past the limit is cut short and
/// then fails with EFBIG (os error 27), as a write to a full disk is cut short and fails with
/// ENOSPC. Add the program's arguments to the returned command.
pub fn with_file_size_limit(
    blocks: u32,
    program: impl AsRef<std::ffi::OsStr>,
) -> std::process::Command {
    let mut command = std::process::Command::new("sh");
    command
        .arg("-c")
        .arg(format!(
            r#"trap '' XFSZ; ulimit -f {blocks} && exec "$0" "$@""#
        ))
        .arg(program);
    command
}

/// The process's file size limit in bytes (RLIMIT_FSIZE), from `/proc/self/limits`; `None`
/// when unlimited.
pub fn file_size_limit() -> Option<u64> {
    let limits = std::fs::read_to_string("/proc/self/limits").ok()?;
    let line = limits.lines().find(|l| l.starts_with("Max file size"))?;
    line.split_whitespace().nth(3)?.parse().ok()
}

/// The default bound on one await in a test.
pub const STEP_TIMEOUT: Duration = Duration::from_secs(10);

/// Awaits `fut`, failing with `what` if it takes longer than `limit`.
pub async fn within<T>(limit: Duration, what: &str, fut: impl Future<Output = T>) -> Result<T> {
    tokio::time::timeout(limit, fut)
        .await
        .map_err(|_| anyhow!("timed out after {limit:?}: {what}"))
}

/// Like [`within`] for fallible futures (zenoh's boxed errors included).
pub async fn try_within<T, E: std::fmt::Display>(
    limit: Duration,
    what: &str,
    fut: impl Future<Output = Result<T, E>>,
) -> Result<T> {
    within(limit, what, fut)
        .await?
        .map_err(|e| anyhow!("{what}: {e}"))
}

/// Polls `check` every 20 ms until it returns `Some`, for at most `limit`.
pub async fn eventually<T>(
    limit: Duration,
    what: &str,
    mut check: impl FnMut() -> Option<T>,
) -> Result<T> {
    within(limit, what, async {
        loop {
            if let Some(v) = check() {
                return v;
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    })
    .await
}

/// [`eventually`] for checks that must await (queries): polls every 100 ms.
pub async fn eventually_async<T, F, Fut>(limit: Duration, what: &str, mut check: F) -> Result<T>
where
    F: FnMut() -> Fut,
    Fut: Future<Output = Option<T>>,
{
    within(limit, what, async {
        loop {
            if let Some(v) = check().await {
                return v;
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    })
    .await
}

/// The default filter: warnings, except zenoh 1.10's for every client session on a unix socket
/// (its link code warns that a client socket has no path name, which none has, then connects
/// normally).
const QUIET: &str = "warn,zenoh_link_unixsock_stream::unicast=error";

/// Sets up `tracing` once for a test binary, honouring `RUST_LOG` (default: `QUIET`).
pub fn init_tracing() {
    let _ = tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| QUIET.into()),
        )
        .with_test_writer()
        .try_init();
}

/// A port on 127.0.0.1 that was free a moment ago.
pub fn free_tcp_port() -> Result<u16> {
    let listener = TcpListener::bind("127.0.0.1:0").context("binding an ephemeral port")?;
    Ok(listener.local_addr()?.port())
}

/// An in-process Zenoh router. Close it with [`TestRouter::close`] after its clients.
pub struct TestRouter {
    session: Option<Session>,
    endpoint: String,
    // Holds the socket's directory for the router's lifetime.
    _dir: Option<tempfile::TempDir>,
}

impl std::fmt::Debug for TestRouter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TestRouter")
            .field("endpoint", &self.endpoint)
            .finish()
    }
}

impl TestRouter {
    /// A router on a unix socket in a fresh temporary directory: no port to collide on.
    pub async fn start() -> Result<Self> {
        let dir = tempfile::tempdir()?;
        let endpoint = format!(
            "unixsock-stream/{}",
            dir.path().join("router.sock").display()
        );
        let session = open_router(&endpoint).await?;
        Ok(Self {
            session: Some(session),
            endpoint,
            _dir: Some(dir),
        })
    }

    /// A router on an ephemeral TCP port of 127.0.0.1, for clients that only speak TCP.
    pub async fn start_tcp() -> Result<Self> {
        let mut last = None;
        // Another process may take the port between probing and binding it: try a few.
        for _ in 0..5 {
            let endpoint = format!("tcp/127.0.0.1:{}", free_tcp_port()?);
            match open_router(&endpoint).await {
                Ok(session) => {
                    return Ok(Self {
                        session: Some(session),
                        endpoint,
                        _dir: None,
                    });
                }
                Err(e) => last = Some(e),
            }
        }
        Err(last.unwrap_or_else(|| anyhow!("no port found")))
    }

    /// A router on exactly `endpoint`, e.g. to restart one where clients expect it.
    pub async fn start_at(endpoint: &str) -> Result<Self> {
        Ok(Self {
            session: Some(open_router(endpoint).await?),
            endpoint: endpoint.to_owned(),
            _dir: None,
        })
    }

    pub fn endpoint(&self) -> &str {
        &self.endpoint
    }

    /// The command-line flags of a client of this router, for a binary under test.
    pub fn client_flags(&self) -> [&str; 5] {
        [
            "-m",
            "client",
            "-e",
            &self.endpoint,
            "--no-multicast-scouting",
        ]
    }

    /// Flags for a client of this router, as a binary under test would be given them.
    pub fn client_args(&self) -> ZenohArgs {
        ZenohArgs::client_of(std::slice::from_ref(&self.endpoint))
    }

    /// A client session connected to this router.
    pub async fn client(&self) -> Result<Session> {
        let config = self.client_args().to_config()?;
        try_within(STEP_TIMEOUT, "opening a client session", async {
            zenoh::open(config).await.map_err(|e| anyhow!("{e}"))
        })
        .await
    }

    /// Closes the router. Close its clients first.
    pub async fn close(mut self) -> Result<()> {
        if let Some(session) = self.session.take() {
            close_session(session).await?;
        }
        Ok(())
    }

    /// Stops the router but keeps its socket directory, so [`TestRouter::restart`] can listen
    /// on the same endpoint again.
    pub async fn stop(&mut self) -> Result<()> {
        if let Some(session) = self.session.take() {
            close_session(session).await?;
        }
        Ok(())
    }

    /// Starts the router again on the same endpoint after [`TestRouter::stop`].
    pub async fn restart(&mut self) -> Result<()> {
        if self.session.is_none() {
            if let Some(path) = self.endpoint.strip_prefix("unixsock-stream/") {
                // A closed router may leave its socket file behind.
                let _ = std::fs::remove_file(PathBuf::from(path));
            }
            self.session = Some(open_router(&self.endpoint).await?);
        }
        Ok(())
    }
}

/// Frames collected by [`collect_frames`], in arrival order; undecodable samples are counted.
#[derive(Debug, Default)]
pub struct Collected {
    pub frames: Vec<Frame>,
    pub undecodable: u64,
}

/// Subscribes `session` to every camera under the default prefix and decodes what arrives.
/// Keep the subscriber alive for as long as frames should be collected.
pub async fn collect_frames(session: &Session) -> Result<(Subscriber<()>, Arc<Mutex<Collected>>)> {
    let collected = Arc::new(Mutex::new(Collected::default()));
    let sink = collected.clone();
    let sub = session
        .declare_subscriber(CamPrefix::default().all())
        .callback(move |sample| {
            let decoded = decode_frame(&sample.payload().to_bytes(), &DecodeLimits::default());
            let mut sink = sink
                .lock()
                .unwrap_or_else(std::sync::PoisonError::into_inner);
            match decoded {
                Ok(frame) => sink.frames.push(frame),
                Err(_) => sink.undecodable += 1,
            }
        })
        .await
        .map_err(|e| anyhow!("subscribing to frames: {e}"))?;
    Ok((sub, collected))
}

/// Waits until a subscriber on `key` is known to `router`: a probe publisher on `key`, in a
/// session of its own, reports a match only once the subscriber's declaration has been routed,
/// so a publisher that connects afterwards reaches it from its first sample (a fixed sleep does
/// not guarantee that on a loaded machine).
pub async fn wait_for_subscriber(router: &TestRouter, key: &str) -> Result<()> {
    let session = router.client().await?;
    let probe = try_within(STEP_TIMEOUT, "declaring a probe publisher", async {
        session.declare_publisher(key.to_owned()).await
    })
    .await?;
    eventually_async(
        STEP_TIMEOUT,
        &format!("a subscriber matching {key}"),
        || async {
            match probe.matching_status().await {
                Ok(status) if status.matching() => Some(()),
                _ => None,
            }
        },
    )
    .await?;
    try_within(STEP_TIMEOUT, "undeclaring the probe publisher", async {
        probe.undeclare().await
    })
    .await?;
    close_session(session).await
}

/// A camera host's clock queryable (`cams/<camera>/clock`) on `session`, as the edge agent
/// declares it, answering `answer(now)` (this host's clock, ns) after `after`; abort the
/// handle to withdraw it. For tests of a host whose clock is off or that answers badly.
pub async fn serve_clock(
    session: &Session,
    camera: &str,
    after: Duration,
    answer: impl Fn(u64) -> String + Send + 'static,
) -> Result<tokio::task::JoinHandle<()>> {
    let key = format!("cams/{camera}/clock");
    let queryable = session
        .declare_queryable(key.as_str())
        .await
        .map_err(|e| anyhow!("zenoh: {e}"))?;
    Ok(tokio::spawn(async move {
        while let Ok(q) = queryable.recv_async().await {
            tokio::time::sleep(after).await;
            let now = std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(0, |d| d.as_nanos() as u64);
            let _ = q.reply(key.as_str(), answer(now)).await;
        }
    }))
}

/// Closes a session under the step timeout.
pub async fn close_session(session: Session) -> Result<()> {
    try_within(STEP_TIMEOUT, "closing a zenoh session", async {
        session.close().await
    })
    .await
}

async fn open_router(endpoint: &str) -> Result<Session> {
    let config = router_config(&[endpoint.to_owned()])?;
    try_within(STEP_TIMEOUT, "opening the test router", async {
        zenoh::open(config).await
    })
    .await
    .with_context(|| format!("router on {endpoint}"))
}
