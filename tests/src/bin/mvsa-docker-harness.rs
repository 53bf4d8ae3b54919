//! The fault harness behind `docker/harness.sh`: brings up `docker/docker-compose.yml`, waits
//! until trajectories flow, then injects the faults a factory floor does (a camera host killed,
//! cut off, frozen; the fusion server recreated and killed, the router restarted) and checks
//! from outside the containers, with a Zenoh client session through the router's published
//! port, that MVSA detects each one, recovers by itself and loses no step it had already served.
//! Then `mvsa verify-store` must find the store sound beside the running server, and a second
//! fusion server on its volume must be refused. Prints one table row per fault and check; exits
//! 1 on any failure.
//!
//! Started by `docker/harness.sh` (which checks the engine and builds the images); run it
//! directly only with the images built:
//! `target/debug/mvsa-docker-harness --compose docker-compose`.

use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;
use std::process::{Command, ExitCode, Stdio};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use anyhow::{Context as _, Result, anyhow, bail};
use serde_json::Value;

/// Camera view -> its compose service.
const CAMERAS: [(&str, &str); 3] = [
    ("front", "cam-front"),
    ("side", "cam-side"),
    ("top", "cam-top"),
];
const SERVICES: [&str; 5] = ["router", "cam-front", "cam-side", "cam-top", "fusion"];

fn log(msg: &str) {
    let secs = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    let (h, m, s) = ((secs / 3600) % 24, (secs / 60) % 60, secs % 60);
    println!("[{h:02}:{m:02}:{s:02}] {msg}");
}

fn now_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX))
}

struct Args {
    compose: Vec<String>,
    compose_file: PathBuf,
    project: String,
    port: u16,
    lease_s: f64,
    keep: bool,
}

const USAGE: &str = "usage: mvsa-docker-harness [--compose CMD] [--compose-file FILE] [--project NAME] [--port N] [--lease-s S] [--keep]";

impl Args {
    fn parse() -> Result<Self> {
        let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..");
        let mut args = Self {
            compose: vec!["docker-compose".into()],
            compose_file: root.join("docker").join("docker-compose.yml"),
            project: "mvsa-harness".into(),
            port: 0,
            lease_s: 10.0,
            keep: false,
        };
        let mut it = std::env::args().skip(1);
        while let Some(flag) = it.next() {
            let mut value = || {
                it.next()
                    .ok_or_else(|| anyhow!("{flag} needs a value\n{USAGE}"))
            };
            match flag.as_str() {
                "--compose" => {
                    args.compose = value()?.split_whitespace().map(str::to_owned).collect();
                }
                "--compose-file" => args.compose_file = PathBuf::from(value()?),
                "--project" => args.project = value()?,
                "--port" => args.port = value()?.parse().context("--port")?,
                "--lease-s" => args.lease_s = value()?.parse().context("--lease-s")?,
                "--keep" => args.keep = true,
                "-h" | "--help" => {
                    println!("{USAGE}");
                    std::process::exit(0);
                }
                other => bail!("unknown argument {other:?}\n{USAGE}"),
            }
        }
        if args.compose.is_empty() {
            bail!("--compose is empty\n{USAGE}");
        }
        // The fault deadlines are a lease plus seconds: a lease that is no time refuses here,
        // not as a panic in `Duration::from_secs_f64` mid-run.
        if !(args.lease_s.is_finite() && args.lease_s > 0.0 && args.lease_s <= 3600.0) {
            bail!(
                "--lease-s must be the compose file's lease, over 0 and at most 3600 s, got {}\n{USAGE}",
                args.lease_s
            );
        }
        Ok(args)
    }
}

/// The compose stack, docker, and queries from the host.
struct Stack {
    compose: Vec<String>,
    port: u16,
    endpoint: String,
    ids: BTreeMap<String, String>,
    rt: tokio::runtime::Runtime,
}

struct Output {
    ok: bool,
    stdout: String,
    stderr: String,
}

/// Steps by (expert, seq).
type Steps = BTreeMap<(String, u64), Value>;

impl Stack {
    fn new(args: &Args) -> Result<Self> {
        let port = if args.port == 0 {
            mvsa_tests::free_tcp_port()?
        } else {
            args.port
        };
        let mut compose = args.compose.clone();
        compose.extend([
            "-f".into(),
            args.compose_file.display().to_string(),
            "-p".into(),
            args.project.clone(),
        ]);
        Ok(Self {
            compose,
            port,
            endpoint: format!("tcp/127.0.0.1:{port}"),
            ids: BTreeMap::new(),
            rt: tokio::runtime::Builder::new_multi_thread()
                .worker_threads(2)
                .enable_all()
                .build()?,
        })
    }

    fn run(&self, cmd: &[String], check: bool) -> Result<Output> {
        let (program, rest) = cmd.split_first().ok_or_else(|| anyhow!("empty command"))?;
        let out = Command::new(program)
            .args(rest)
            .env("MVSA_ROUTER_PORT", self.port.to_string())
            .stdin(Stdio::null())
            .output()
            .with_context(|| format!("cannot run {}", cmd.join(" ")))?;
        let out = Output {
            ok: out.status.success(),
            stdout: String::from_utf8_lossy(&out.stdout).into_owned(),
            stderr: String::from_utf8_lossy(&out.stderr).into_owned(),
        };
        if check && !out.ok {
            let why = if out.stderr.trim().is_empty() {
                out.stdout.trim()
            } else {
                out.stderr.trim()
            };
            bail!("{} failed: {why}", cmd.join(" "));
        }
        Ok(out)
    }

    fn dc(&self, args: &[&str], check: bool) -> Result<Output> {
        let mut cmd = self.compose.clone();
        cmd.extend(args.iter().map(|a| (*a).to_owned()));
        self.run(&cmd, check)
    }

    fn docker(&self, args: &[&str]) -> Result<Output> {
        let mut cmd = vec!["docker".to_owned()];
        cmd.extend(args.iter().map(|a| (*a).to_owned()));
        self.run(&cmd, true)
    }

    fn container(&mut self, service: &str) -> Result<String> {
        if let Some(id) = self.ids.get(service) {
            return Ok(id.clone());
        }
        let id = self
            .dc(&["ps", "-q", service], true)?
            .stdout
            .trim()
            .to_owned();
        if id.is_empty() {
            bail!("no container for service {service}");
        }
        self.ids.insert(service.to_owned(), id.clone());
        Ok(id)
    }

    /// The compose network a service's container is on.
    fn network(&mut self, service: &str) -> Result<String> {
        let id = self.container(service)?;
        let out = self.docker(&[
            "inspect",
            "-f",
            "{{range $k, $v := .NetworkSettings.Networks}}{{$k}} {{end}}",
            &id,
        ])?;
        let names: Vec<&str> = out.stdout.split_whitespace().collect();
        match names.as_slice() {
            [one] => Ok((*one).to_owned()),
            _ => bail!("{service} is on networks {names:?}, expected one"),
        }
    }

    fn health(&mut self, service: &str) -> String {
        let Ok(id) = self.container(service) else {
            return String::new();
        };
        let cmd: Vec<String> = [
            "docker",
            "inspect",
            "-f",
            "{{if .State.Health}}{{.State.Health.Status}}{{end}}",
            &id,
        ]
        .iter()
        .map(|s| (*s).to_owned())
        .collect();
        self.run(&cmd, false)
            .map(|o| o.stdout.trim().to_owned())
            .unwrap_or_default()
    }

    fn all_healthy(&mut self) -> bool {
        SERVICES.iter().all(|s| self.health(s) == "healthy")
    }

    /// The OK replies' payloads of one query from a fresh client session (as an outside client
    /// would make it); `None` when the router or the queryable does not answer.
    fn get(&self, selector: &str, timeout: Duration) -> Option<Vec<String>> {
        let config = mvsa_transport::ZenohArgs::client_of(std::slice::from_ref(&self.endpoint))
            .to_config()
            .ok()?;
        self.rt.block_on(async {
            let session = tokio::time::timeout(Duration::from_secs(5), zenoh::open(config))
                .await
                .ok()?
                .ok()?;
            let replies = session.get(selector).timeout(timeout).await.ok()?;
            let mut out = Vec::new();
            while let Ok(reply) = replies.recv_async().await {
                if let Ok(sample) = reply.result() {
                    out.push(sample.payload().try_to_string().ok()?.into_owned());
                }
            }
            let _ = session.close().await;
            (!out.is_empty()).then_some(out)
        })
    }

    fn status(&self) -> Result<Option<Value>> {
        let Some(replies) = self.get("mvsa/status", Duration::from_secs(4)) else {
            return Ok(None);
        };
        let text = &replies[0];
        serde_json::from_str(text)
            .map(Some)
            .map_err(|e| anyhow!("mvsa/status is not JSON ({e}): {}", head(text)))
    }

    /// Every step since `since_ns`, following `truncated` pages; `None` if unreachable.
    fn steps(&self, since_ns: u64) -> Result<Option<Steps>> {
        let mut out = Steps::new();
        let mut since = since_ns;
        for _ in 0..1000 {
            let selector = format!("mvsa/trajectory?since={since};limit=5000;format=json");
            let Some(replies) = self.get(&selector, Duration::from_secs(15)) else {
                return Ok(None);
            };
            let page: Value = serde_json::from_str(&replies[0])
                .map_err(|e| anyhow!("mvsa/trajectory is not JSON ({e}): {}", head(&replies[0])))?;
            let steps = page["steps"].as_array().cloned().unwrap_or_default();
            let mut new = 0;
            for step in &steps {
                let key = (
                    step["expert"].as_str().unwrap_or_default().to_owned(),
                    step["seq"].as_u64().unwrap_or(u64::MAX),
                );
                if let std::collections::btree_map::Entry::Vacant(e) = out.entry(key) {
                    e.insert(step.clone());
                    new += 1;
                }
            }
            let Some(last) = steps.last() else { break };
            if !page["truncated"].as_bool().unwrap_or(false) {
                break;
            }
            let last = last["time_ns"].as_u64().unwrap_or(0);
            // `since` may be inclusive: step past a page of steps all at one time.
            since = if new > 0 { last } else { last + 1 };
        }
        Ok(Some(out))
    }
}

fn head(text: &str) -> &str {
    let end = text.char_indices().nth(200).map_or(text.len(), |(i, _)| i);
    &text[..end]
}

fn camera_state<'a>(status: &'a Value, camera: &str) -> Option<&'a Value> {
    status["cameras"]
        .as_array()?
        .iter()
        .find(|c| c["camera"].as_str() == Some(camera))
}

fn camera_alive(status: Option<&Value>, camera: &str) -> Option<bool> {
    camera_state(status?, camera)?["alive"].as_bool()
}

/// The camera's token is up but nothing arrives from it: the server no longer waits for it.
fn camera_silent(status: Option<&Value>, camera: &str) -> Option<bool> {
    camera_state(status?, camera)?["silent"].as_bool()
}

fn view_present(step: &Value, view: &str) -> bool {
    step["views"].as_array().is_some_and(|views| {
        views
            .iter()
            .any(|v| v["view"].as_str() == Some(view) && v["present"].as_bool() == Some(true))
    })
}

fn time_ns(step: &Value) -> u64 {
    step["time_ns"].as_u64().unwrap_or(0)
}

/// Polls `check` until it returns `Some`; the value and the seconds waited.
fn wait_for<T>(
    what: &str,
    limit_s: f64,
    every: Duration,
    mut check: impl FnMut() -> Result<Option<T>>,
) -> Result<(T, f64)> {
    let start = Instant::now();
    loop {
        if let Some(v) = check()? {
            return Ok((v, start.elapsed().as_secs_f64()));
        }
        if start.elapsed().as_secs_f64() > limit_s {
            bail!("timed out after {limit_s:.0} s waiting for {what}");
        }
        std::thread::sleep(every);
    }
}

const POLL: Duration = Duration::from_millis(250);

fn max_gap_ms<'a>(steps: impl Iterator<Item = &'a Value>, t0: u64, t1: u64) -> Option<f64> {
    let mut times: Vec<u64> = steps
        .map(time_ns)
        .filter(|t| (t0..=t1).contains(t))
        .collect();
    times.sort_unstable();
    times
        .windows(2)
        .map(|w| w[1] - w[0])
        .max()
        .map(|g| g as f64 / 1e6)
}

fn fmt_ms(v: Option<f64>) -> String {
    v.map_or_else(|| "n/a".to_owned(), |v| format!("{v:.0} ms"))
}

struct Row {
    name: String,
    detect_s: f64,
    recover_s: f64,
    lost: usize,
    note: String,
    ok: bool,
}

/// How [`Harness::service_restart`] takes a service down and up.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Bounce {
    /// A new container (`rm` then `up`): only the named volume carries over.
    Recreate,
    /// `docker restart`: SIGTERM, then a start.
    Restart,
    /// `docker kill` (SIGKILL), then a start.
    Kill,
}

/// What a fault left behind, for [`Harness::finish`].
#[derive(Default)]
struct Observed {
    after: Option<Steps>,
    gap_ms: Option<f64>,
    absent: Option<usize>,
}

struct Harness {
    s: Stack,
    lease_s: f64,
    rows: Vec<Row>,
    max_wait_ms: Option<f64>,
    /// Camera service -> its view, as the server reports it.
    views: BTreeMap<String, String>,
}

impl Harness {
    fn all_alive(status: Option<&Value>) -> bool {
        CAMERAS
            .iter()
            .all(|(c, _)| camera_alive(status, c) == Some(true))
    }

    fn view(&self, camera: &str) -> String {
        self.views
            .get(camera)
            .cloned()
            .unwrap_or_else(|| camera.to_owned())
    }

    /// A step after `t_ns` with these views present, from a fresh query.
    fn flowing_since(&self, t_ns: u64, need: &[String]) -> Result<Option<Value>> {
        let Some(steps) = self.s.steps(t_ns)? else {
            return Ok(None);
        };
        Ok(steps
            .into_values()
            .find(|st| time_ns(st) >= t_ns && need.iter().all(|v| view_present(st, v))))
    }

    fn up(&mut self) -> Result<()> {
        log(&format!("compose up (router on {})", self.s.endpoint));
        self.s.dc(&["down", "-v", "--remove-orphans"], false)?;
        self.s.dc(&["up", "-d"], true)?;
        let (_, t) = wait_for(
            "every service healthy",
            120.0,
            Duration::from_secs(1),
            || Ok(self.s.all_healthy().then_some(())),
        )?;
        log(&format!("all services healthy after {t:.1} s"));
        let (status, _) = wait_for("mvsa/status with every camera alive", 60.0, POLL, || {
            let st = self.s.status()?;
            Ok(st.filter(|st| Self::all_alive(Some(st))))
        })?;
        for (camera, _) in CAMERAS {
            let view = camera_state(&status, camera)
                .and_then(|c| c["view"].as_str())
                .unwrap_or(camera)
                .to_owned();
            self.views.insert(camera.to_owned(), view);
        }
        let views: Vec<String> = self.views.values().cloned().collect();
        let t0 = now_ns();
        let (_, t) = wait_for("steps with every view present", 60.0, POLL, || {
            self.flowing_since(t0, &views)
        })?;
        let sync = &status["sync"];
        if let Some(v) = sync["max_wait_ms"].as_f64() {
            self.max_wait_ms = Some(v);
        } else if let Some(v) = sync["max_wait_ns"].as_f64() {
            self.max_wait_ms = Some(v * 1e-6);
        }
        log(&format!(
            "trajectories flow ({t:.1} s); status: domain={} steps={} max_wait_ms={:?}",
            status["domain"], status["steps"], self.max_wait_ms
        ));
        for cam in status["cameras"].as_array().into_iter().flatten() {
            log(&format!("  camera {cam}"));
        }
        // The fusion server queries every camera host's clock through the router (every 5 s):
        // each container answers, with the one kernel clock they all share, and none is
        // flagged.
        let (offsets, t) = wait_for("every camera host's clock queried", 20.0, POLL, || {
            let Some(st) = self.s.status()? else {
                return Ok(None);
            };
            let offsets: Option<Vec<(String, f64, f64)>> = CAMERAS
                .iter()
                .map(|(camera, _)| {
                    let cam = camera_state(&st, camera)?;
                    let offset = cam["clock_offset_ms"].as_f64()?;
                    let trip = cam["clock_round_trip_ms"].as_f64()?;
                    (cam["clock_suspect"] == false).then(|| ((*camera).to_owned(), offset, trip))
                })
                .collect();
            Ok(offsets)
        })?;
        for (camera, offset, trip) in &offsets {
            if offset.abs() > 20.0 {
                bail!("{camera}: host clock {offset} ms off the fusion server's, one kernel clock");
            }
            log(&format!(
                "  {camera}: host clock {offset:+.1} ms from the server's (round trip {trip:.1} ms), \
                 queried after {t:.1} s"
            ));
        }
        let steps = self.s.steps(0)?.unwrap_or_default();
        if let Some(last) = steps.values().max_by_key(|st| st["seq"].as_u64()) {
            log(&format!(
                "mvsa/trajectory: {} steps; last: {}",
                steps.len(),
                head(&last.to_string())
            ));
        }
        Ok(())
    }

    fn gap_limit_ms(&self) -> f64 {
        // A step waits at most max_wait for a missing camera; allow a frame period and slack
        // (queries, container scheduling on a loaded 2-core machine).
        self.max_wait_ms.unwrap_or(1000.0) + 1500.0
    }

    #[allow(clippy::too_many_arguments)] // One call per camera fault in `run_faults`.
    fn camera_fault(
        &mut self,
        name: &str,
        camera: &str,
        inject: &[&str],
        restore: &[&str],
        hold_s: f64,
        detect_limit_s: f64,
        recover_limit_s: f64,
    ) -> Result<()> {
        let view = self.view(camera);
        let before = self
            .s
            .steps(0)?
            .ok_or_else(|| anyhow!("mvsa/trajectory unreachable before the fault"))?;
        log(&format!("{name}: {} steps served before", before.len()));
        let t_fault = now_ns();
        let fault_at = Instant::now();
        self.s.docker(inject)?;
        // Until its token goes (at once, or after the session lease), a camera that sends
        // nothing is marked silent and not waited for.
        let mut silent_s = None;
        let (_, detect_s) = wait_for(
            &format!("status to show {camera} down"),
            detect_limit_s,
            POLL,
            || {
                let status = self.s.status()?;
                if silent_s.is_none() && camera_silent(status.as_ref(), camera) == Some(true) {
                    silent_s = Some(fault_at.elapsed().as_secs_f64());
                }
                Ok((camera_alive(status.as_ref(), camera) == Some(false)).then_some(()))
            },
        )?;
        log(&format!(
            "{name}: status shows {camera} down after {detect_s:.1} s (silent after {})",
            silent_s.map_or_else(|| "-".to_owned(), |s| format!("{s:.1} s"))
        ));
        if detect_s > 3.0 && silent_s.is_none_or(|s| s > 3.0) {
            bail!(
                "{name}: {camera}'s token stayed {detect_s:.1} s, and the server did not mark it \
                 silent within 3 s (every step waited out the max wait for it)"
            );
        }
        // Steps go on without the view.
        wait_for(&format!("steps without view {view}"), 10.0, POLL, || {
            let steps = self.s.steps(t_fault)?.unwrap_or_default();
            Ok(steps
                .values()
                .any(|st| !view_present(st, &view) && time_ns(st) >= t_fault)
                .then_some(()))
        })?;
        std::thread::sleep(Duration::from_secs_f64(hold_s));
        // From a second before the fault, so the gap the fault opened is measured too.
        let since = t_fault.saturating_sub(1_000_000_000);
        let during = self.s.steps(since)?.unwrap_or_default();
        let absent = during
            .values()
            .filter(|st| !view_present(st, &view) && time_ns(st) >= t_fault)
            .count();
        let t_restore = now_ns();
        let gap = max_gap_ms(during.values(), since, t_restore);
        self.s.docker(restore)?;
        let need = [view.clone()];
        let (_, recover_s) = wait_for(
            &format!("{camera} alive again with its view in new steps"),
            recover_limit_s,
            POLL,
            || {
                if camera_alive(self.s.status()?.as_ref(), camera) != Some(true) {
                    return Ok(None);
                }
                self.flowing_since(t_restore, &need)
            },
        )?;
        log(&format!(
            "{name}: {camera} back in the steps after {recover_s:.1} s"
        ));
        let silent = silent_s.map_or_else(String::new, |s| format!(", silent after {s:.1} s"));
        let note = format!(
            "{absent} steps without {view}, max gap {}{silent}",
            fmt_ms(gap)
        );
        self.finish(
            name,
            &before,
            detect_s,
            recover_s,
            note,
            Observed {
                after: None,
                gap_ms: gap,
                absent: Some(absent),
            },
        )
    }

    fn service_restart(&mut self, name: &str, service: &str, how: Bounce) -> Result<()> {
        let before = self
            .s
            .steps(0)?
            .ok_or_else(|| anyhow!("mvsa/trajectory unreachable before the fault"))?;
        let last_seq = before.keys().map(|k| k.1).max();
        log(&format!(
            "{name}: {} steps served before (last seq {last_seq:?})",
            before.len()
        ));
        let t_fault = Instant::now();
        // A new container (only the named volume carries the store over), or the same one
        // restarted. Both return once it runs again, so poll while they run.
        let child = if how == Bounce::Recreate {
            // `rm -v` drops the container's anonymous volumes: only the named one remains.
            let quoted: Vec<String> = self.s.compose.iter().map(|a| shell_quote(a)).collect();
            let compose = quoted.join(" ");
            self.s.ids.remove(service);
            Command::new("sh")
                .arg("-c")
                .arg(format!(
                    "{compose} rm -s -f -v {service} && {compose} up -d --no-deps {service}"
                ))
                .env("MVSA_ROUTER_PORT", self.s.port.to_string())
                .stdout(Stdio::null())
                .stderr(Stdio::piped())
                .spawn()?
        } else if how == Bounce::Kill {
            // SIGKILL: no chance to close anything (a crash, an OOM kill, a power cut to the
            // process), then started again; the restart policy may start it first, and a
            // `start` of a running container does nothing.
            let id = self.s.container(service)?;
            Command::new("sh")
                .arg("-c")
                .arg(format!("docker kill {id} && docker start {id}"))
                .stdout(Stdio::null())
                .stderr(Stdio::piped())
                .spawn()?
        } else {
            let id = self.s.container(service)?;
            Command::new("docker")
                .args(["restart", "-t", "10", &id])
                .stdout(Stdio::null())
                .stderr(Stdio::piped())
                .spawn()?
        };
        let (_, detect_s) = wait_for(
            &format!("{service} to stop answering"),
            30.0,
            Duration::from_millis(100),
            || Ok(self.s.status()?.is_none().then_some(())),
        )?;
        let out = child.wait_with_output()?;
        if !out.status.success() {
            bail!(
                "restarting {service} failed: {}",
                String::from_utf8_lossy(&out.stderr).trim()
            );
        }
        let t_restore = now_ns();
        let views: Vec<String> = self.views.values().cloned().collect();
        wait_for(
            &format!("{name}: status back with every camera alive"),
            60.0,
            POLL,
            || Ok(Self::all_alive(self.s.status()?.as_ref()).then_some(())),
        )?;
        let (step, _) = wait_for(
            &format!("{name}: new steps with every view"),
            60.0,
            POLL,
            || self.flowing_since(t_restore, &views),
        )?;
        let recover_s = t_fault.elapsed().as_secs_f64();
        let first_new = step["seq"].as_u64().unwrap_or(0);
        log(&format!(
            "{name}: steps resume after {recover_s:.1} s (first new seq {first_new})"
        ));
        let after = self.s.steps(0)?.unwrap_or_default();
        if let Some(last) = last_seq
            && after.keys().any(|k| !before.contains_key(k) && k.1 <= last)
        {
            bail!("{name}: new steps reuse seq numbers at or below {last}");
        }
        let note = format!(
            "seq {} -> {first_new}",
            last_seq.map_or_else(|| "-".to_owned(), |s| s.to_string())
        );
        self.finish(
            name,
            &before,
            detect_s,
            recover_s,
            note,
            Observed {
                after: Some(after),
                ..Observed::default()
            },
        )
    }

    fn finish(
        &mut self,
        name: &str,
        before: &Steps,
        detect_s: f64,
        recover_s: f64,
        note: String,
        seen: Observed,
    ) -> Result<()> {
        let after = match seen.after {
            Some(a) => a,
            None => self
                .s
                .steps(0)?
                .ok_or_else(|| anyhow!("{name}: mvsa/trajectory unreachable after recovery"))?,
        };
        // A step is lost when it is gone, or when its number now names another step.
        let lost: Vec<&(String, u64)> = before
            .iter()
            .filter(|(k, st)| after.get(*k).is_none_or(|a| time_ns(a) != time_ns(st)))
            .map(|(k, _)| k)
            .collect();
        let mut why = Vec::new();
        if !lost.is_empty() {
            why.push(format!(
                "{} steps served before the fault are gone, e.g. {:?}",
                lost.len(),
                &lost[..lost.len().min(3)]
            ));
        }
        if seen.absent == Some(0) {
            why.push("no step was served without the faulty view".to_owned());
        }
        let limit = self.gap_limit_ms();
        if let Some(gap) = seen.gap_ms
            && gap > limit
        {
            why.push(format!("steps stalled {gap:.0} ms (limit {limit:.0} ms)"));
        }
        for w in &why {
            log(&format!("{name}: FAIL: {w}"));
        }
        self.rows.push(Row {
            name: name.to_owned(),
            detect_s,
            recover_s,
            lost: lost.len(),
            note,
            ok: why.is_empty(),
        });
        // The next fault starts from a healthy stack.
        wait_for(
            "every service healthy again",
            60.0,
            Duration::from_secs(1),
            || Ok(self.s.all_healthy().then_some(())),
        )?;
        Ok(())
    }

    fn run_faults(&mut self) -> Result<()> {
        let lease = self.lease_s;
        let c = self.s.container("cam-front")?;
        self.camera_fault(
            "kill camera",
            "front",
            &["kill", &c],
            &["start", &c],
            3.0,
            5.0,
            15.0,
        )?;
        let c = self.s.container("cam-side")?;
        let net = self.s.network("cam-side")?;
        self.camera_fault(
            "cut camera network",
            "side",
            &["network", "disconnect", &net, &c],
            &["network", "connect", "--alias", "cam-side", &net, &c],
            3.0,
            lease + 10.0,
            lease + 10.0,
        )?;
        self.service_restart("recreate fusion server", "fusion", Bounce::Recreate)?;
        self.service_restart("kill fusion server", "fusion", Bounce::Kill)?;
        self.service_restart("restart router", "router", Bounce::Restart)?;
        let c = self.s.container("cam-top")?;
        self.camera_fault(
            "pause camera past lease",
            "top",
            &["kill", "-s", "STOP", &c],
            &["kill", "-s", "CONT", &c],
            3.0,
            lease + 10.0,
            lease + 10.0,
        )
    }

    /// The store the faults left, checked beside the running server: `mvsa verify-store` in a
    /// container of its own on the same volume must find it sound and see the server's lock
    /// (one kernel: a lock taken in one container holds in another), and a second fusion
    /// server on the volume must be refused.
    fn check_store(&mut self) -> Result<()> {
        let t = Instant::now();
        let out = self.s.dc(
            &[
                "run",
                "--rm",
                "--no-deps",
                "-T",
                "--entrypoint",
                "/usr/local/bin/mvsa",
                "fusion",
                "verify-store",
                "--data-dir",
                "/data",
            ],
            false,
        )?;
        let took = t.elapsed().as_secs_f64();
        for line in out.stdout.lines() {
            log(&format!("verify-store: {line}"));
        }
        let verdict = out.stdout.lines().last().unwrap_or("").to_owned();
        let mut why = Vec::new();
        if !out.ok || !verdict.starts_with("sound: 0 faults") {
            why.push(format!("verify-store: {verdict} {}", out.stderr.trim()));
        }
        if !out
            .stdout
            .lines()
            .next()
            .unwrap_or("")
            .contains("open in a server")
        {
            why.push("verify-store did not see the running server's lock".to_owned());
        }
        for w in &why {
            log(&format!("verify store: FAIL: {w}"));
        }
        self.rows.push(Row {
            name: "verify store, server running".to_owned(),
            detect_s: took,
            recover_s: 0.0,
            lost: 0,
            note: verdict,
            ok: why.is_empty(),
        });

        let t = Instant::now();
        let out = self
            .s
            .dc(&["run", "--rm", "--no-deps", "-T", "fusion"], false)?;
        let took = t.elapsed().as_secs_f64();
        let refused = out
            .stderr
            .lines()
            .chain(out.stdout.lines())
            .find(|l| l.contains("in use by another process"))
            .map(str::to_owned);
        if refused.is_none() {
            log(&format!(
                "second fusion server: FAIL: not refused (exit ok {}): {}",
                out.ok,
                head(&out.stderr)
            ));
        }
        let note = refused
            .as_deref()
            .and_then(|l| l.find("(pid").map(|i| &l[i..]))
            .and_then(|l| l.split(',').next())
            .map_or_else(
                || "not refused".to_owned(),
                |p| format!("refused, in use {p})"),
            );
        self.rows.push(Row {
            name: "second fusion server".to_owned(),
            detect_s: took,
            recover_s: 0.0,
            lost: 0,
            note,
            ok: !out.ok && refused.is_some(),
        });
        Ok(())
    }

    /// Every sequence number from the first to the last step is still served.
    fn final_check(&self) -> Result<()> {
        let steps = self
            .s
            .steps(0)?
            .ok_or_else(|| anyhow!("mvsa/trajectory unreachable at the end"))?;
        let experts: BTreeSet<&String> = steps.keys().map(|k| &k.0).collect();
        for expert in experts {
            let seqs: Vec<u64> = steps
                .keys()
                .filter(|k| &k.0 == expert)
                .map(|k| k.1)
                .collect();
            let (Some(first), Some(last)) = (seqs.first(), seqs.last()) else {
                continue;
            };
            let missing = (last - first + 1) - seqs.len() as u64;
            log(&format!(
                "trajectory of {expert}: {} steps, seq {first}..{last}, {missing} missing",
                seqs.len()
            ));
            if missing > 0 {
                bail!("{missing} sequence numbers of {expert} are missing from the store");
            }
        }
        Ok(())
    }

    fn table(&self) -> String {
        let head = [
            "fault",
            "time to detect",
            "time to recover",
            "steps lost",
            "during the fault",
            "result",
        ];
        let mut rows: Vec<[String; 6]> = vec![head.map(str::to_owned)];
        for r in &self.rows {
            rows.push([
                r.name.clone(),
                format!("{:.1} s", r.detect_s),
                format!("{:.1} s", r.recover_s),
                r.lost.to_string(),
                r.note.clone(),
                if r.ok { "ok" } else { "FAIL" }.to_owned(),
            ]);
        }
        let widths: Vec<usize> = (0..head.len())
            .map(|i| rows.iter().map(|r| r[i].len()).max().unwrap_or(0))
            .collect();
        let line = |r: &[String; 6]| {
            let cells: Vec<String> = r
                .iter()
                .zip(&widths)
                .map(|(c, w)| format!("{c:<w$}"))
                .collect();
            format!("| {} |", cells.join(" | "))
        };
        let mut lines: Vec<String> = rows.iter().map(line).collect();
        let rule: Vec<String> = widths.iter().map(|w| "-".repeat(*w)).collect();
        lines.insert(1, format!("| {} |", rule.join(" | ")));
        lines.join("\n")
    }
}

fn shell_quote(s: &str) -> String {
    if s.chars()
        .all(|c| c.is_ascii_alphanumeric() || "-_./=:".contains(c))
    {
        s.to_owned()
    } else {
        format!("'{}'", s.replace('\'', "'\\''"))
    }
}

fn main() -> ExitCode {
    let args = match Args::parse() {
        Ok(a) => a,
        Err(e) => {
            eprintln!("error: {e:#}");
            return ExitCode::from(2);
        }
    };
    let stack = match Stack::new(&args) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("error: {e:#}");
            return ExitCode::from(2);
        }
    };
    let mut h = Harness {
        s: stack,
        lease_s: args.lease_s,
        rows: Vec::new(),
        max_wait_ms: None,
        views: BTreeMap::new(),
    };
    let started = Instant::now();
    let result = h
        .up()
        .and_then(|()| h.run_faults())
        .and_then(|()| h.final_check())
        .and_then(|()| h.check_store());
    let failed = result.err().map(|e| format!("{e:#}"));
    if let Some(e) = &failed {
        log(&format!("FAIL: {e}"));
        if let Ok(logs) = h.s.dc(&["logs", "--no-color", "--tail", "40"], false) {
            let tail = &logs.stdout[logs.stdout.len().saturating_sub(12_000)..];
            eprintln!("{tail}");
        }
    }
    if !args.keep {
        let _ = h.s.dc(&["down", "-v", "--remove-orphans"], false);
    }
    let cores = std::thread::available_parallelism().map_or(0, std::num::NonZero::get);
    println!(
        "\ndocker harness, {} UTC, {cores} cores, {:.0} s",
        utc_minute(),
        started.elapsed().as_secs_f64()
    );
    println!("{}", h.table());
    let bad = h.rows.iter().any(|r| !r.ok);
    if failed.is_some() || bad || h.rows.len() < 8 {
        println!(
            "docker harness: FAILED{}",
            failed.map(|e| format!(": {e}")).unwrap_or_default()
        );
        return ExitCode::FAILURE;
    }
    println!("docker harness: passed");
    ExitCode::SUCCESS
}

/// `YYYY-MM-DD HH:MM` of now, UTC (civil-from-days, no date crate needed).
fn utc_minute() -> String {
    let secs = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    let days = (secs / 86_400) as i64;
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!(
        "{y:04}-{m:02}-{d:02} {:02}:{:02}",
        (secs / 3600) % 24,
        (secs / 60) % 60
    )
}
