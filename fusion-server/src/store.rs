//! The durable step store: one append-only log per expert under the data directory, in
//! segments, with only an index of the segments and the newest steps in memory.
//!
//! Layout: `<data-dir>/steps/<expert>/seg-<first seq, 20 digits>.log`. A record is
//! `[payload length: u32 LE][crc32 of payload: u32 LE][payload: bincode of proto::Step]`.
//!
//! Durability: [`Durability::EveryStep`] (the default) writes each step and `fdatasync`s it
//! before [`StepStore::append`] returns, and the server publishes or serves a step only after
//! that, so neither a process crash nor a power cut loses a step anyone was given.
//! [`Durability::Interval`] syncs at most once per interval: a power cut can then lose the
//! last interval's steps (a process crash still loses nothing written, the kernel has them).
//! A write the disk refuses (full, I/O error) is cut off again before `append` returns its
//! error, so a segment never holds torn bytes before a stored step.
//! At open, a torn record at the end of the newest segment (a crash mid-write) is cut off and
//! counted. A closed segment is not read at open: the summary written beside it when it closed
//! (`seg-<first seq>.idx`: steps, bytes, first and last time) stands for it while the file is
//! the size it records, so a restart costs the same at any history length. A closed segment
//! without a valid summary is scanned and summarised.
//!
//! A record that does not read (a flipped bit, a bad sector, unsynced writes landing out of
//! order in a power cut) costs its own step only: scans and reads find the next record that
//! reads past it, byte by byte (a record reads only with its length, CRC-32, exact decoding
//! and a seq after the last all right). Nothing is deleted but bytes after the newest
//! segment's last step that reads, and only as many as a torn write leaves
//! ([`TORN_WRITE_MAX_BYTES`]). A segment a scan finds such bytes in is counted
//! ([`Recovery::corrupt_segments`]) and never summarised, so each start reports it again; a
//! record that goes bad after its segment was summarised is found by the read over it
//! ([`Page::corrupt`]), and, before a query needs it, by the server's scrub (`crate::scrub`),
//! which reads every closed segment through [`verify_segment`] in the background.
//!
//! Retention ([`Retention`], off by default): whole closed segments are deleted, oldest first,
//! once their newest step is older than `max_age` behind the expert's newest step (capture
//! time, so no wall clock is involved), or while the expert's segments exceed `max_bytes`. The
//! segment being written is never deleted. Sequence numbers go on; a query that reaches back
//! past the oldest kept step simply starts there, and a read already planned over a segment
//! that is deleted meanwhile skips it.

use std::collections::{BTreeMap, VecDeque};
use std::fs::{self, File, OpenOptions};
use std::io::{self, BufReader, Read, Seek, Write};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use mvsa_proto::Step;

/// Largest record the store writes or accepts back.
const MAX_RECORD_BYTES: u32 = 1 << 20;

/// The most bytes a crash mid-write leaves after the newest segment's last step that reads: one
/// record, torn (every step before it was synced; a refused write's torn bytes are cut before
/// the next). A start cuts a tail up to this long; a longer one is not a torn write, and is
/// kept (see [`StepStore::open`]).
pub const TORN_WRITE_MAX_BYTES: u64 = 8 + MAX_RECORD_BYTES as u64;

/// When appended steps reach the disk.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Durability {
    /// `fdatasync` after every step.
    EveryStep,
    /// `fdatasync` at most once per interval (and at close).
    Interval(Duration),
}

/// Store settings.
#[derive(Debug, Clone)]
pub struct StoreConfig {
    pub dir: PathBuf,
    /// A segment is closed and a new one started past this size.
    pub segment_max_bytes: u64,
    /// Newest steps per expert kept in memory for queries near now.
    pub recent_steps: usize,
    pub durability: Durability,
    pub retention: Retention,
}

/// How much history each expert's log keeps; `None` fields do not limit.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Retention {
    /// Delete a closed segment whose newest step is older than this behind the newest step.
    pub max_age: Option<Duration>,
    /// Delete closed segments, oldest first, while the log is larger than this.
    pub max_bytes: Option<u64>,
}

/// What retention has deleted since the store opened.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Retired {
    pub segments: u64,
    pub steps: u64,
    pub bytes: u64,
    /// Deletions that failed: the segment is kept, still served, and tried again at the
    /// next retention pass (the next segment closed).
    pub failed: u64,
}

impl StoreConfig {
    pub fn new(dir: impl Into<PathBuf>) -> Self {
        Self {
            dir: dir.into(),
            segment_max_bytes: 8 << 20,
            recent_steps: 4096,
            durability: Durability::EveryStep,
            retention: Retention::default(),
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("step store {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: io::Error,
    },
    #[error("step store: cannot encode step {seq}: {reason}")]
    Encode { seq: u64, reason: String },
    #[error("step store: step for expert {expert:?} has seq {got}, expected {expected}")]
    Sequence {
        expert: String,
        got: u64,
        expected: u64,
    },
    #[error(
        "step store {}: in use by another process ({holder}, holding {}); one fusion server \
         per data directory: two would write the same files",
        dir.display(),
        dir.join(LOCK_FILE).display()
    )]
    InUse { dir: PathBuf, holder: String },
    #[error("step store: closed, step {seq} not stored")]
    Closed { seq: u64 },
    #[error(
        "step store {}: its steps are stored in {found} ({}, written by {}); this build reads \
         {} only. Nothing was read or changed: run a build that reads that format, or give \
         this one another data directory",
        dir.display(),
        dir.join(FORMAT_FILE).display(),
        if found.written_by.is_empty() { "a build that did not say" } else { &found.written_by },
        StoreFormat::this_build()
    )]
    Format { dir: PathBuf, found: StoreFormat },
    #[error(
        "step store: {} holds {bytes} bytes and no step that reads: not what a crash leaves (a \
         torn write is at most {TORN_WRITE_MAX_BYTES} bytes) but steps of another format (a \
         store.json removed?) or a file that is not the store's. Nothing was changed: restore \
         it, or move it away and the log goes on after the segment before it",
        path.display()
    )]
    NothingReads { path: PathBuf, bytes: u64 },
    #[error(
        "step store {}: {} does not read ({reason}); it records which format the steps are \
         stored in, so nothing was read or changed. Restore it with the store, or, if this \
         build wrote the store, remove it and the next start records this build's format",
        dir.display(),
        dir.join(FORMAT_FILE).display()
    )]
    FormatFile { dir: PathBuf, reason: String },
}

/// The file in the data directory that records which format its steps are stored in. A store
/// refuses to open over steps of another format ([`StoreError::Format`]): it would read every
/// one of them as a record that does not read, and cut the newest segment down to nothing.
pub const FORMAT_FILE: &str = "store.json";

/// Which format a data directory's steps are stored in ([`FORMAT_FILE`]).
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct StoreFormat {
    /// The store's own layout: `steps/<expert>/seg-<first seq>.log` segments of records
    /// `[length u32 LE][crc32 u32 LE][payload]`, each closed one summarised beside it.
    pub layout: u32,
    /// The payload's encoding: [`mvsa_proto::STEP_RECORD_VERSION`] of the build that wrote it.
    pub step_record: u32,
    /// The build that recorded the format (for the operator; not compared).
    #[serde(default)]
    pub written_by: String,
}

impl StoreFormat {
    /// The layout this build writes and the only one it reads.
    pub const LAYOUT: u32 = 1;

    /// The format this build writes and the only one it reads.
    pub fn this_build() -> Self {
        Self {
            layout: Self::LAYOUT,
            step_record: mvsa_proto::STEP_RECORD_VERSION,
            written_by: concat!("mvsa-fusion-server ", env!("CARGO_PKG_VERSION")).to_owned(),
        }
    }

    /// Whether this build reads steps stored in this format.
    pub fn readable(&self) -> bool {
        self.layout == Self::LAYOUT && self.step_record == mvsa_proto::STEP_RECORD_VERSION
    }
}

impl std::fmt::Display for StoreFormat {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "layout {}, step record {}",
            self.layout, self.step_record
        )
    }
}

/// What [`FORMAT_FILE`] in `dir` records; `None` when there is none (a new data directory, or
/// one written before stores recorded their format: its steps are in layout 1, step record 1,
/// the only format there was).
pub fn read_format(dir: &Path) -> Result<Option<StoreFormat>, StoreError> {
    let path = dir.join(FORMAT_FILE);
    let text = match fs::read(&path) {
        Ok(text) => text,
        Err(e) if e.kind() == io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(io_err(&path)(e)),
    };
    serde_json::from_slice(&text)
        .map(Some)
        .map_err(|e| StoreError::FormatFile {
            dir: dir.to_owned(),
            reason: e.to_string(),
        })
}

/// Refuses a data directory whose steps this build does not read; records this build's format
/// in one that has none yet.
fn check_format(dir: &Path) -> Result<(), StoreError> {
    match read_format(dir)? {
        Some(found) if found.readable() => Ok(()),
        Some(found) => Err(StoreError::Format {
            dir: dir.to_owned(),
            found,
        }),
        None => {
            let path = dir.join(FORMAT_FILE);
            let body = serde_json::to_vec_pretty(&StoreFormat::this_build())
                .map_err(|e| io_err(&path)(io::Error::other(e)))?;
            replace_file(&path, &body).map_err(io_err(&path))
        }
    }
}

/// Writes `body` to `path` through a temporary file renamed over it and synced, directory
/// included, so a crash leaves the old file or the new one, never half of one.
pub(crate) fn replace_file(path: &Path, body: &[u8]) -> io::Result<()> {
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".tmp");
    let tmp = PathBuf::from(tmp);
    let mut f = File::create(&tmp)?;
    f.write_all(body)?;
    f.sync_data()?;
    fs::rename(&tmp, path)?;
    match path.parent() {
        Some(dir) if !dir.as_os_str().is_empty() => File::open(dir)?.sync_all(),
        _ => Ok(()),
    }
}

/// The file in the data directory a store holds an exclusive lock on while it is open (the
/// kernel lets go of it when the process ends, however it ends). It holds the holder's pid.
pub const LOCK_FILE: &str = "lock";

/// Who holds the lock file `file`, as its holder wrote it: `pid N`.
pub(crate) fn lock_holder(file: &mut File) -> String {
    let mut pid = String::new();
    let _ = file.read_to_string(&mut pid);
    match pid.trim() {
        "" => "pid unknown".to_owned(),
        pid => format!("pid {pid}"),
    }
}

/// Takes the data directory's lock, or says who holds it.
fn take_lock(dir: &Path) -> Result<File, StoreError> {
    let path = dir.join(LOCK_FILE);
    let mut file = OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(false)
        .open(&path)
        .map_err(io_err(&path))?;
    match file.try_lock() {
        Ok(()) => {}
        Err(fs::TryLockError::WouldBlock) => {
            return Err(StoreError::InUse {
                dir: dir.to_owned(),
                holder: lock_holder(&mut file),
            });
        }
        Err(fs::TryLockError::Error(e)) => return Err(io_err(&path)(e)),
    }
    // Who holds it, for the next one refused (a courtesy: the lock is what counts).
    let written = file
        .set_len(0)
        .and_then(|()| writeln!(file, "{}", std::process::id()));
    if let Err(e) = written {
        tracing::warn!(path = %path.display(), "step store: lock file not written: {e}");
    }
    Ok(file)
}

fn io_err(path: &Path) -> impl FnOnce(io::Error) -> StoreError + '_ {
    move |source| StoreError::Io {
        path: path.to_owned(),
        source,
    }
}

/// What opening the store found and repaired.
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize)]
pub struct Recovery {
    /// Steps found on disk, all experts.
    pub steps: u64,
    /// Bytes of torn records cut from the end of newest segments.
    pub truncated_bytes: u64,
    /// Segments a scan found bytes in that do not read, between steps or (in a closed one)
    /// after the last: kept as they are, the steps around them served.
    pub corrupt_segments: u64,
}

#[derive(Debug, Clone)]
struct Segment {
    path: PathBuf,
    /// Seq of its first step (from its name).
    first_seq: u64,
    /// Valid bytes (readers never read past them).
    bytes: u64,
    count: u64,
    first_time_ns: u64,
    last_time_ns: u64,
    /// The seq after its last step (`first_seq` while it is empty).
    end_seq: u64,
    /// Runs of bytes between its steps that do not read (found by a scan: a segment with any
    /// is never summarised, so each start scans it again and reports it).
    holes: u64,
}

#[derive(Debug)]
struct ExpertLog {
    dir: PathBuf,
    segments: Vec<Segment>,
    file: Option<File>,
    recent: VecDeque<Step>,
    /// The latest time of any step older than `recent`'s (`None`: there is none), so a query
    /// by time knows when `recent` holds every step it wants, whatever order times came in.
    evicted_max_ns: Option<u64>,
    next_seq: u64,
    dirty: bool,
    last_sync: Instant,
    /// The newest segment may hold bytes past its `bytes`: a refused write whose cut failed
    /// too. They are cut before anything else is appended.
    torn: bool,
    /// The newest segment holds more bytes after its last step than a torn write leaves: they
    /// are kept, and the next step starts a new segment.
    sealed: bool,
}

impl ExpertLog {
    /// An expert's log in `dir` with no segment yet.
    fn new(dir: PathBuf) -> Self {
        Self {
            dir,
            segments: Vec::new(),
            file: None,
            recent: VecDeque::new(),
            evicted_max_ns: None,
            next_seq: 0,
            dirty: false,
            last_sync: Instant::now(),
            torn: false,
            sealed: false,
        }
    }
}

/// A page of steps read from the store.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Page {
    pub steps: Vec<Step>,
    /// More steps matched than `limit`.
    pub truncated: bool,
    /// Segments whose read met a record that does not read (bit rot, or a file changed under
    /// the store): the steps on both sides of it are in the page.
    pub corrupt: Vec<PathBuf>,
    /// Segments that could not be opened or read (an I/O error, say a bad sector), with the
    /// error: the steps read from them before it are in the page, the segments after them too.
    pub unreadable: Vec<(PathBuf, String)>,
}

/// Which steps a query wants: `since <= time_ns <= until` and `seq >= from_seq`, in seq order
/// (the order they were stored, which is time order unless the capture clocks went back
/// between runs: see [`StepStore::time_regressions`]), at most `limit`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Range {
    pub since_ns: u64,
    pub until_ns: u64,
    pub from_seq: u64,
    pub limit: usize,
}

impl Range {
    /// Every step, at most `limit`.
    pub fn all(limit: usize) -> Self {
        Self {
            since_ns: 0,
            until_ns: u64::MAX,
            from_seq: 0,
            limit,
        }
    }

    fn wants(&self, step: &Step) -> bool {
        step.seq >= self.from_seq && (self.since_ns..=self.until_ns).contains(&step.time_ns)
    }
}

/// The store. Appends take `&mut self`; [`StepStore::plan`] takes a cheap snapshot that
/// [`ReadPlan::read`] then reads without holding any lock the appender needs.
#[derive(Debug)]
pub struct StepStore {
    config: StoreConfig,
    experts: BTreeMap<String, ExpertLog>,
    recovery: Recovery,
    retired: Retired,
    /// Steps appended with an earlier time than the step stored before them.
    time_regressions: u64,
    /// The data directory's lock ([`LOCK_FILE`]), `None` once closed.
    lock: Option<File>,
}

impl StepStore {
    /// Opens (creating it if needed) the store and indexes what it holds. Refused
    /// ([`StoreError::InUse`]) while another store, in this process or another, has it open,
    /// and ([`StoreError::Format`]) over steps stored in a format this build does not read.
    ///
    /// A torn write (at most [`TORN_WRITE_MAX_BYTES`] after the newest segment's last step that
    /// reads) is cut. More than that is no torn write: it is kept as it is, the segment counted
    /// corrupt, and the next step starts a new segment; and a newest segment holding more than
    /// that and no step that reads at all refuses the open ([`StoreError::NothingReads`]), as
    /// steps of another format whose `store.json` is gone would.
    pub fn open(config: StoreConfig) -> Result<Self, StoreError> {
        let root = config.dir.join("steps");
        fs::create_dir_all(&root).map_err(io_err(&root))?;
        let lock = take_lock(&config.dir)?;
        // Before any segment is read, let alone cut.
        check_format(&config.dir)?;
        let mut store = Self {
            config,
            experts: BTreeMap::new(),
            recovery: Recovery::default(),
            retired: Retired::default(),
            time_regressions: 0,
            lock: Some(lock),
        };
        let entries = fs::read_dir(&root).map_err(io_err(&root))?;
        let mut dirs = Vec::new();
        for entry in entries {
            let entry = entry.map_err(io_err(&root))?;
            if entry.path().is_dir()
                && let Some(name) = entry.file_name().to_str()
            {
                dirs.push(name.to_owned());
            }
        }
        dirs.sort();
        for name in dirs {
            let mut log = store.open_expert(&root.join(&name))?;
            let retention = store.config.retention;
            retire(&mut log, retention, &mut store.retired);
            store.experts.insert(name, log);
        }
        Ok(store)
    }

    /// What retention has deleted since the store opened.
    pub fn retired(&self) -> Retired {
        self.retired
    }

    /// Steps appended since the store opened with an earlier time than the step stored before
    /// them: the cameras' clocks went back between runs (within a run the synchronizer emits
    /// sets in time order). They are stored in seq order like any other.
    pub fn time_regressions(&self) -> u64 {
        self.time_regressions
    }

    fn open_expert(&mut self, dir: &Path) -> Result<ExpertLog, StoreError> {
        let mut files: Vec<(u64, PathBuf)> = Vec::new();
        for entry in fs::read_dir(dir).map_err(io_err(dir))? {
            let path = entry.map_err(io_err(dir))?.path();
            let first = path
                .file_name()
                .and_then(|n| n.to_str())
                .and_then(|n| first_seq_in_name(n, "log"));
            if let Some(first) = first {
                files.push((first, path));
            }
        }
        files.sort();
        let mut log = ExpertLog::new(dir.to_owned());
        let newest = files.len().saturating_sub(1);
        let mut newest_steps = Vec::new();
        for (i, (first_seq, path)) in files.into_iter().enumerate() {
            // A closed segment never changes: its summary, written when it was closed, stands
            // for a scan as long as the file is the size it records (so a restart reads a few
            // bytes per segment, not every step ever stored).
            if i < newest
                && let Some(summary) = read_summary(&path)
            {
                self.recovery.steps += summary.count;
                log.segments.push(summary.segment(path, first_seq));
                continue;
            }
            let scan = scan_segment(&path)?;
            // Only bytes past the last step that reads are cut, and only from the newest
            // segment, and only as many as a crash mid-write leaves. Bytes that do not read
            // between steps that do are kept as they are, and the steps on both sides served.
            let sealed = i == newest && scan.bad_tail > TORN_WRITE_MAX_BYTES;
            if sealed && scan.steps.is_empty() {
                return Err(StoreError::NothingReads {
                    path,
                    bytes: scan.bad_tail,
                });
            }
            if sealed {
                tracing::error!(
                    path = %path.display(),
                    at_byte = scan.valid_bytes,
                    bytes = scan.bad_tail,
                    "step store: more bytes after the newest segment's last step that reads than \
                     a torn write leaves (at most {TORN_WRITE_MAX_BYTES}); kept as they are, not \
                     cut, and the next step starts a new segment"
                );
                log.sealed = true;
            } else if scan.bad_tail > 0 && i == newest {
                tracing::warn!(
                    path = %path.display(),
                    bytes = scan.bad_tail,
                    "step store: cutting a torn record off the newest segment (a crash mid-write)"
                );
                let f = OpenOptions::new()
                    .write(true)
                    .open(&path)
                    .map_err(io_err(&path))?;
                f.set_len(scan.valid_bytes).map_err(io_err(&path))?;
                f.sync_all().map_err(io_err(&path))?;
                self.recovery.truncated_bytes += scan.bad_tail;
            }
            let corrupt = !scan.holes.is_empty() || (scan.bad_tail > 0 && (i < newest || sealed));
            if corrupt {
                tracing::error!(
                    path = %path.display(),
                    at_byte = scan.holes.first().copied().unwrap_or(scan.valid_bytes),
                    holes = scan.holes.len(),
                    steps = scan.steps.len(),
                    "step store: records that do not read inside a segment; they are kept on \
                     disk as they are, and the steps around them served"
                );
                self.recovery.corrupt_segments += 1;
            }
            self.recovery.steps += scan.steps.len() as u64;
            let seg = Segment {
                path,
                first_seq,
                bytes: scan.valid_bytes,
                count: scan.steps.len() as u64,
                first_time_ns: scan.steps.first().map_or(u64::MAX, |s| s.time_ns),
                last_time_ns: scan.steps.last().map_or(0, |s| s.time_ns),
                end_seq: scan.steps.last().map_or(first_seq, |s| s.seq + 1),
                holes: scan.holes.len() as u64,
            };
            // A closed segment of a store written before summaries (or whose summary was
            // lost): summarised now, so the next start does not scan it again. Not a corrupt
            // one: that is reported at every start.
            if i < newest && !corrupt {
                write_summary(&seg);
            }
            if i == newest {
                newest_steps = scan.steps;
            }
            log.segments.push(seg);
        }
        // Steps within a segment follow its first one's seq without a gap (appends go in seq
        // order), so where the newest segment is empty the one before it tells the next seq.
        log.next_seq = match newest_steps.last() {
            Some(step) => step.seq + 1,
            None => log
                .segments
                .iter()
                .rev()
                .find(|s| s.count > 0)
                .map_or(0, |s| s.end_seq),
        };
        // The newest steps in memory: the newest segment's, then older ones' tails.
        let cap = self.config.recent_steps;
        let mut steps = newest_steps;
        let mut older = log.segments.len().saturating_sub(1);
        loop {
            let room = cap - log.recent.len().min(cap);
            let skip = steps.len().saturating_sub(room);
            let evicted = steps[..skip].iter().map(|s| s.time_ns).max();
            log.evicted_max_ns = log.evicted_max_ns.max(evicted);
            for step in steps.drain(..).skip(skip).rev() {
                log.recent.push_front(step);
            }
            if log.recent.len() >= cap || older == 0 {
                break;
            }
            older -= 1;
            let seg = &log.segments[older];
            steps = read_steps(&seg.path, seg.bytes)?;
        }
        // The segments before the last one read hold only older steps.
        let unread = log.segments[..older.min(log.segments.len())]
            .iter()
            .filter(|s| s.count > 0)
            .map(|s| s.last_time_ns)
            .max();
        log.evicted_max_ns = log.evicted_max_ns.max(unread);
        Ok(log)
    }

    pub fn recovery(&self) -> &Recovery {
        &self.recovery
    }

    /// The seq the next step of `expert` must carry.
    pub fn next_seq(&self, expert: &str) -> u64 {
        self.experts.get(expert).map_or(0, |l| l.next_seq)
    }

    /// Steps stored for `expert`.
    pub fn len(&self, expert: &str) -> u64 {
        self.experts
            .get(expert)
            .map_or(0, |l| l.segments.iter().map(|s| s.count).sum())
    }

    pub fn experts(&self) -> impl Iterator<Item = &str> {
        self.experts.keys().map(String::as_str)
    }

    /// The newest step of `expert`.
    pub fn last(&self, expert: &str) -> Option<&Step> {
        self.experts.get(expert).and_then(|l| l.recent.back())
    }

    /// Appends one step (its seq must be [`StepStore::next_seq`]) and makes it durable per the
    /// configured policy before returning.
    pub fn append(&mut self, step: &Step) -> Result<(), StoreError> {
        if self.lock.is_none() {
            return Err(StoreError::Closed { seq: step.seq });
        }
        let expert = step.expert.as_str().to_owned();
        let payload =
            bincode::serde::encode_to_vec(step, bincode::config::standard()).map_err(|e| {
                StoreError::Encode {
                    seq: step.seq,
                    reason: e.to_string(),
                }
            })?;
        if payload.len() > MAX_RECORD_BYTES as usize {
            return Err(StoreError::Encode {
                seq: step.seq,
                reason: format!("{} bytes, the limit is {MAX_RECORD_BYTES}", payload.len()),
            });
        }
        if !self.experts.contains_key(&expert) {
            let dir = self.config.dir.join("steps").join(&expert);
            fs::create_dir_all(&dir).map_err(io_err(&dir))?;
            // The expert's folder entry must survive a power cut as its first segment's does.
            if let Ok(d) = File::open(self.config.dir.join("steps")) {
                let _ = d.sync_all();
            }
            self.experts.insert(expert.clone(), ExpertLog::new(dir));
        }
        let config = self.config.clone();
        let Some(log) = self.experts.get_mut(&expert) else {
            return Ok(());
        };
        if step.seq != log.next_seq {
            return Err(StoreError::Sequence {
                expert,
                got: step.seq,
                expected: log.next_seq,
            });
        }
        if log.torn
            && let Some(seg) = log.segments.last()
        {
            let cut = OpenOptions::new()
                .write(true)
                .open(&seg.path)
                .and_then(|f| f.set_len(seg.bytes));
            cut.map_err(io_err(&seg.path))?;
        }
        log.torn = false;
        let record_len = 8 + payload.len() as u64;
        let rotate = log.sealed
            || log
                .segments
                .last()
                .is_none_or(|s| s.bytes > 0 && s.bytes + record_len > config.segment_max_bytes);
        if rotate {
            // Kept open until synced: a failed sync is tried again at the next append.
            if let Some(f) = &log.file {
                let path = log
                    .segments
                    .last()
                    .map(|s| s.path.clone())
                    .unwrap_or_default();
                f.sync_data().map_err(io_err(&path))?;
            }
            log.file = None;
            // Closed: summarised for the next start (its directory entry is synced below),
            // unless a scan found bytes in it that do not read.
            if let Some(closed) = log
                .segments
                .last()
                .filter(|s| s.count > 0 && s.holes == 0 && !log.sealed)
            {
                write_summary(closed);
            }
            log.sealed = false;
            let path = log.dir.join(format!("seg-{:020}.log", step.seq));
            // Created before the directory is synced: the new file's directory entry (and the
            // closed segment's summary) must survive a power cut too. (The sync used to come
            // before the file existed, leaving its entry to the file system's goodwill.)
            let f = OpenOptions::new()
                .create(true)
                .append(true)
                .open(&path)
                .map_err(io_err(&path))?;
            log.file = Some(f);
            log.segments.push(Segment {
                path,
                first_seq: step.seq,
                bytes: 0,
                count: 0,
                first_time_ns: u64::MAX,
                last_time_ns: 0,
                end_seq: step.seq,
                holes: 0,
            });
            if let Ok(d) = File::open(&log.dir) {
                let _ = d.sync_all();
            }
        }
        let Some(seg) = log.segments.last_mut() else {
            return Ok(());
        };
        if log.file.is_none() {
            let f = OpenOptions::new()
                .create(true)
                .append(true)
                .open(&seg.path)
                .map_err(io_err(&seg.path))?;
            log.file = Some(f);
        }
        let Some(file) = log.file.as_mut() else {
            return Ok(());
        };
        let mut record = Vec::with_capacity(record_len as usize);
        record.extend_from_slice(&(payload.len() as u32).to_le_bytes());
        record.extend_from_slice(&crc32fast::hash(&payload).to_le_bytes());
        record.extend_from_slice(&payload);
        let due = match config.durability {
            Durability::EveryStep => true,
            Durability::Interval(every) => log.last_sync.elapsed() >= every,
        };
        let written = file
            .write_all(&record)
            .and_then(|()| if due { file.sync_data() } else { Ok(()) });
        if let Err(e) = written {
            // A full disk writes part of the record before it refuses; a failed sync leaves
            // all of it unsure. Cut it, so the next record follows the last stored one (torn
            // bytes mid-segment would end the scan at the next open, and every step after
            // them with it).
            if file.set_len(seg.bytes).is_err() {
                // The steps before it that an interval policy has not synced yet are synced
                // now, the handle being dropped (if that fails too, the next sync or the
                // final flush tries again through a new handle; the torn tail goes at the next
                // append or start, where a torn tail of the newest segment is cut).
                if file.sync_data().is_ok() {
                    log.dirty = false;
                }
                log.file = None;
                log.torn = true;
            }
            return Err(io_err(&seg.path)(e));
        }
        log.dirty = !due;
        if due {
            log.last_sync = Instant::now();
        }
        seg.bytes += record_len;
        seg.count += 1;
        seg.first_time_ns = seg.first_time_ns.min(step.time_ns);
        seg.last_time_ns = seg.last_time_ns.max(step.time_ns);
        seg.end_seq = step.seq + 1;
        log.next_seq += 1;
        if let Some(prev) = log.recent.back()
            && step.time_ns < prev.time_ns
        {
            self.time_regressions += 1;
            if self.time_regressions.is_power_of_two() {
                tracing::warn!(
                    expert = %expert,
                    seq = step.seq,
                    behind_ms = (prev.time_ns - step.time_ns) / 1_000_000,
                    regressions = self.time_regressions,
                    "step store: a step earlier than the step stored before it (the cameras' \
                     clocks went back between runs): stored in seq order; queries by time \
                     still find it, but a reader paging with since = last time + 1 would pass \
                     it over: page with from_seq = last seq + 1"
                );
            }
        }
        if log.recent.len() == config.recent_steps
            && let Some(evicted) = log.recent.pop_front()
        {
            log.evicted_max_ns = log.evicted_max_ns.max(Some(evicted.time_ns));
        }
        log.recent.push_back(step.clone());
        if rotate {
            retire(log, config.retention, &mut self.retired);
        }
        Ok(())
    }

    /// Syncs what is unsynced, closes the segments and lets go of the data directory, so
    /// another store can open it at once (a handle still held elsewhere, say by a query
    /// finishing, no longer keeps it). Appends are refused after; reads go on.
    pub fn close(&mut self) -> Result<(), StoreError> {
        if self.lock.is_none() {
            return Ok(());
        }
        self.flush()?;
        for log in self.experts.values_mut() {
            log.file = None;
        }
        self.lock = None;
        Ok(())
    }

    /// Syncs whatever the interval policy left unsynced.
    pub fn flush(&mut self) -> Result<(), StoreError> {
        for log in self.experts.values_mut() {
            let Some(seg) = log.segments.last().filter(|_| log.dirty) else {
                continue;
            };
            // No handle: a refused write whose cut failed dropped it (see `torn`), and the
            // steps before that write are as unsynced as before.
            let synced = match &log.file {
                Some(f) => f.sync_data(),
                None => OpenOptions::new()
                    .write(true)
                    .open(&seg.path)
                    .and_then(|f| f.sync_data()),
            };
            synced.map_err(io_err(&seg.path))?;
            log.dirty = false;
            log.last_sync = Instant::now();
        }
        Ok(())
    }

    /// What a query over `expert` needs: served from memory when the newest steps cover the
    /// range, else a list of segment extents to read.
    pub fn plan(&self, expert: &str, range: Range) -> ReadPlan {
        let Some(log) = self.experts.get(expert) else {
            return ReadPlan::Memory(Page::default());
        };
        let total: u64 = log.segments.iter().map(|s| s.count).sum();
        // In memory when every step the range wants is: all of them are, or every older one
        // is before `from_seq` or before `since`.
        let covered = log.recent.len() as u64 == total
            || log.recent.front().is_some_and(|s| s.seq <= range.from_seq)
            || log.evicted_max_ns.is_some_and(|t| t < range.since_ns);
        if covered {
            return ReadPlan::Memory(select(log.recent.iter(), range));
        }
        // Segments' first and last times are their steps' earliest and latest.
        let extents = log
            .segments
            .iter()
            .filter(|s| {
                s.count > 0
                    && s.end_seq > range.from_seq
                    && s.last_time_ns >= range.since_ns
                    && s.first_time_ns <= range.until_ns
            })
            .map(|s| (s.path.clone(), s.bytes))
            .collect();
        ReadPlan::Disk { extents, range }
    }

    /// Every expert's closed segments (all but the one being written), as indexed, for
    /// [`verify_segment`] to read without the store's lock.
    pub fn closed_segments(&self) -> Vec<ClosedSegment> {
        self.experts
            .iter()
            .flat_map(|(expert, log)| {
                let closed = log.segments.len().saturating_sub(1);
                log.segments[..closed].iter().map(|s| ClosedSegment {
                    expert: expert.clone(),
                    path: s.path.clone(),
                    first_seq: s.first_seq,
                    bytes: s.bytes,
                    count: s.count,
                    first_time_ns: s.first_time_ns,
                    last_time_ns: s.last_time_ns,
                })
            })
            .collect()
    }
}

/// The first seq in a segment file's name, `seg-<first seq>.<ext>` (`log` for the segment,
/// `idx` for its summary).
pub(crate) fn first_seq_in_name(name: &str, ext: &str) -> Option<u64> {
    let digits = name
        .strip_prefix("seg-")?
        .strip_suffix(ext)?
        .strip_suffix('.')?;
    (!digits.is_empty() && digits.bytes().all(|b| b.is_ascii_digit()))
        .then(|| digits.parse().ok())
        .flatten()
}

/// A closed segment and what the store's index holds it to contain.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ClosedSegment {
    pub expert: String,
    pub path: PathBuf,
    pub first_seq: u64,
    /// The bytes a read covers.
    pub bytes: u64,
    pub count: u64,
    pub first_time_ns: u64,
    pub last_time_ns: u64,
}

/// What reading a closed segment whole found.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Verdict {
    /// Every record reads, and they are the steps the index says.
    Sound,
    /// Deleted (by retention) since it was listed.
    Gone,
    /// The first fault, `at_byte` into the file: the step there is lost, a read serves the
    /// steps on both sides of it.
    Corrupt { at_byte: u64, reason: String },
}

/// Reads the closed segment `seg` whole: each record's length, checksum and decoding, the
/// steps' expert and seqs (consecutive from the segment's first), and their count and times and
/// the file's size against the index. `pace` is told the bytes of each record read and
/// returns false to stop, and then `None` is returned. A file that cannot be opened or read
/// (an I/O error: a bad sector) is a fault like a bad record.
pub fn verify_segment(seg: &ClosedSegment, pace: &mut dyn FnMut(u64) -> bool) -> Option<Verdict> {
    let corrupt = |at_byte: u64, reason: String| Some(Verdict::Corrupt { at_byte, reason });
    let file = match File::open(&seg.path) {
        Ok(f) => f,
        Err(e) if e.kind() == io::ErrorKind::NotFound => return Some(Verdict::Gone),
        Err(e) => return corrupt(0, format!("cannot be opened: {e}")),
    };
    let len = match file.metadata() {
        Ok(m) => m.len(),
        Err(e) => return corrupt(0, format!("cannot be read: {e}")),
    };
    if len < seg.bytes {
        return corrupt(
            len,
            format!(
                "the file is {len} bytes, shorter than the {} the store holds",
                seg.bytes
            ),
        );
    }
    let mut reader = BufReader::with_capacity(1 << 16, file.take(seg.bytes));
    let (mut at, mut count) = (0u64, 0u64);
    let (mut first_ns, mut last_ns) = (u64::MAX, 0u64);
    while at < seg.bytes {
        let (step, used) = match read_record(&mut reader) {
            Ok(Some(record)) => record,
            Ok(None) => return corrupt(at, "a record cut short".into()),
            Err(e) if e.kind() == io::ErrorKind::UnexpectedEof => {
                return corrupt(at, "a record cut short".into());
            }
            Err(e) if e.kind() == io::ErrorKind::InvalidData => {
                return corrupt(at, format!("a record does not read ({e})"));
            }
            Err(e) => return corrupt(at, format!("cannot be read: {e}")),
        };
        let due = seg.first_seq + count;
        if step.seq != due || step.expert.as_str() != seg.expert {
            return corrupt(
                at,
                format!(
                    "a record holds step {} of expert {} where step {due} of {} was due",
                    step.seq,
                    step.expert.as_str(),
                    seg.expert
                ),
            );
        }
        count += 1;
        first_ns = first_ns.min(step.time_ns);
        last_ns = last_ns.max(step.time_ns);
        at += used;
        if !pace(used) {
            return None;
        }
    }
    if (count, first_ns, last_ns) != (seg.count, seg.first_time_ns, seg.last_time_ns) {
        return corrupt(
            seg.bytes,
            format!(
                "{count} steps at {first_ns}..{last_ns} ns where the store holds {} at {}..{} ns",
                seg.count, seg.first_time_ns, seg.last_time_ns
            ),
        );
    }
    if len > seg.bytes {
        return corrupt(
            seg.bytes,
            format!(
                "{} bytes past its last step that the store cannot read (a bad record found \
                 when it opened, or the file written to since)",
                len - seg.bytes
            ),
        );
    }
    Some(Verdict::Sound)
}

/// Deletes the closed segments `retention` no longer keeps, oldest first, with their summaries,
/// and forgets their steps (also from the in-memory window). A deletion that
/// fails is logged and counted and ends the pass there: that segment and the newer ones stay
/// indexed and served (they are still on disk), and the step being appended is stored either
/// way. (An error here used to fail the append of a step already stored, and dropped every
/// segment of the pass from the index, deleted or not.)
fn retire(log: &mut ExpertLog, retention: Retention, retired: &mut Retired) {
    if retention == Retention::default() {
        return;
    }
    let newest_ns = log
        .segments
        .iter()
        .filter(|s| s.count > 0)
        .map(|s| s.last_time_ns)
        .max()
        .unwrap_or(0);
    let mut total: u64 = log.segments.iter().map(|s| s.bytes).sum();
    let mut drop = 0;
    // The last segment is the one being written: never deleted.
    while drop + 1 < log.segments.len() {
        let seg = &log.segments[drop];
        let too_old = retention.max_age.is_some_and(|age| {
            let age_ns = u64::try_from(age.as_nanos()).unwrap_or(u64::MAX);
            seg.count == 0 || seg.last_time_ns < newest_ns.saturating_sub(age_ns)
        });
        let too_big = retention.max_bytes.is_some_and(|max| total > max);
        if !(too_old || too_big) {
            break;
        }
        total -= seg.bytes;
        drop += 1;
    }
    let mut deleted = 0;
    for seg in &log.segments[..drop] {
        match fs::remove_file(&seg.path) {
            Ok(()) => {}
            Err(e) if e.kind() == io::ErrorKind::NotFound => {}
            Err(e) => {
                retired.failed += 1;
                tracing::error!(
                    path = %seg.path.display(),
                    "step store: segment not deleted, kept and tried again later: {e}"
                );
                break;
            }
        }
        // Its summary after it (one left behind is never read: no segment goes with it).
        let _ = fs::remove_file(summary_path(&seg.path));
        deleted += 1;
        retired.segments += 1;
        retired.steps += seg.count;
        retired.bytes += seg.bytes;
        tracing::info!(
            path = %seg.path.display(),
            steps = seg.count,
            "step store: segment retired"
        );
    }
    log.segments.drain(..deleted);
    if deleted > 0 {
        if let Ok(d) = File::open(&log.dir) {
            let _ = d.sync_all();
        }
        let first_kept = log.segments.first().map_or(log.next_seq, |s| s.first_seq);
        while log.recent.front().is_some_and(|s| s.seq < first_kept) {
            log.recent.pop_front();
        }
    }
}

impl Drop for StepStore {
    fn drop(&mut self) {
        if let Err(e) = self.close() {
            tracing::error!("step store: final sync failed: {e}");
        }
    }
}

/// A query's read, detached from the store.
#[derive(Debug, Clone)]
pub enum ReadPlan {
    Memory(Page),
    Disk {
        extents: Vec<(PathBuf, u64)>,
        range: Range,
    },
}

impl ReadPlan {
    /// Reads the page (from disk for [`ReadPlan::Disk`]; only up to each extent's valid bytes).
    /// It cannot fail: a segment that cannot be opened or read (a bad sector: an I/O error) is
    /// named in [`Page::unreadable`] and the read goes on with the next, so one bad sector
    /// costs the steps of its segment from the fault on, not every query over it.
    pub fn read(self) -> Page {
        match self {
            ReadPlan::Memory(page) => page,
            ReadPlan::Disk { extents, range } => {
                let mut steps = Vec::new();
                let mut corrupt = Vec::new();
                let mut unreadable = Vec::new();
                for (path, bytes) in extents {
                    match read_extent(&path, bytes, range, &mut steps, &mut corrupt) {
                        Ok(true) => break,
                        Ok(false) => {}
                        Err(e) => unreadable.push((path, e.to_string())),
                    }
                }
                let mut page = cut(steps, range.limit, corrupt);
                page.unreadable = unreadable;
                page
            }
        }
    }
}

/// Reads the steps of `range` in the first `bytes` of the segment at `path` into `steps`; true
/// once the page is done. A record that does not read is named in `corrupt` and read past.
fn read_extent(
    path: &Path,
    bytes: u64,
    range: Range,
    steps: &mut Vec<Step>,
    corrupt: &mut Vec<PathBuf>,
) -> io::Result<bool> {
    let file = match File::open(path) {
        Ok(f) => f,
        // Retired by retention after the plan was made: its steps are gone.
        Err(e) if e.kind() == io::ErrorKind::NotFound => return Ok(false),
        Err(e) => return Err(e),
    };
    let mut reader = BufReader::new(file.take(bytes));
    let mut at = 0u64;
    let mut last = None;
    loop {
        let record = match read_record(&mut reader) {
            Ok(None) => return Ok(false),
            Ok(Some((step, used))) if last.is_none_or(|l| step.seq > l) => Some((step, used)),
            Ok(Some(_)) => None,
            Err(e)
                if matches!(
                    e.kind(),
                    io::ErrorKind::InvalidData | io::ErrorKind::UnexpectedEof
                ) =>
            {
                None
            }
            Err(e) => return Err(e),
        };
        // A record that went bad since the segment was indexed (a closed segment is not
        // scanned at open while its summary stands), or one a scan found: the rest of the
        // extent is read past it.
        let Some((step, used)) = record else {
            corrupt.push(path.to_owned());
            let rest = read_past_fault(path, at, bytes, last)?;
            return Ok(rest.steps.into_iter().any(|step| admit(steps, step, range)));
        };
        at += used;
        last = Some(step.seq);
        if admit(steps, step, range) {
            return Ok(true);
        }
    }
}

/// Adds `step` to a page of `range` being read in seq order; true once the page is done (one
/// step over `limit`). A step past `until` does not end the page: after a run whose capture
/// clocks were ahead, later steps can be earlier.
fn admit(steps: &mut Vec<Step>, step: Step, range: Range) -> bool {
    if range.wants(&step) {
        steps.push(step);
        return steps.len() > range.limit;
    }
    false
}

/// The steps of the segment at `path` from byte `from` (a record that does not read) to
/// `bytes`, found past it as the scan at open finds them.
fn read_past_fault(path: &Path, from: u64, bytes: u64, after: Option<u64>) -> io::Result<Parsed> {
    let mut data = Vec::new();
    let mut f = File::open(path)?;
    f.seek(io::SeekFrom::Start(from))?;
    f.take(bytes.saturating_sub(from)).read_to_end(&mut data)?;
    Ok(parse_records(&data, after))
}

fn cut(mut steps: Vec<Step>, limit: usize, corrupt: Vec<PathBuf>) -> Page {
    let truncated = steps.len() > limit;
    steps.truncate(limit);
    Page {
        steps,
        truncated,
        corrupt,
        unreadable: Vec::new(),
    }
}

fn select<'a>(steps: impl Iterator<Item = &'a Step>, range: Range) -> Page {
    let mut out = Vec::new();
    for s in steps.filter(|s| range.wants(s)) {
        if out.len() == range.limit {
            return Page {
                steps: out,
                truncated: true,
                ..Page::default()
            };
        }
        out.push(s.clone());
    }
    Page {
        steps: out,
        ..Page::default()
    }
}

struct Scan {
    steps: Vec<Step>,
    /// Where the last step that reads ends.
    valid_bytes: u64,
    /// Bytes past it.
    bad_tail: u64,
    /// Where each run of bytes that does not read, before a step that does, starts.
    holes: Vec<u64>,
}

/// What a closed segment holds, kept beside it as `seg-<first seq>.idx` (JSON) so that opening
/// the store need not scan it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub(crate) struct SegmentSummary {
    pub version: u32,
    pub bytes: u64,
    pub count: u64,
    pub first_time_ns: u64,
    pub last_time_ns: u64,
}

impl SegmentSummary {
    pub const VERSION: u32 = 1;

    fn of(seg: &Segment) -> Self {
        Self {
            version: Self::VERSION,
            bytes: seg.bytes,
            count: seg.count,
            first_time_ns: seg.first_time_ns,
            last_time_ns: seg.last_time_ns,
        }
    }

    fn segment(self, path: PathBuf, first_seq: u64) -> Segment {
        Segment {
            path,
            first_seq,
            bytes: self.bytes,
            count: self.count,
            first_time_ns: self.first_time_ns,
            last_time_ns: self.last_time_ns,
            // Only a segment without holes is summarised: its steps run on from the first.
            end_seq: first_seq + self.count,
            holes: 0,
        }
    }
}

/// The summary file of the segment at `segment`.
pub(crate) fn summary_path(segment: &Path) -> PathBuf {
    segment.with_extension("idx")
}

/// The summary of the closed segment at `segment`, if one was written for it, reads, and
/// records the size the file has.
fn read_summary(segment: &Path) -> Option<SegmentSummary> {
    let text = fs::read(summary_path(segment)).ok()?;
    let summary: SegmentSummary = serde_json::from_slice(&text).ok()?;
    let len = fs::metadata(segment).ok()?.len();
    (summary.version == SegmentSummary::VERSION && summary.bytes == len).then_some(summary)
}

/// Writes the summary of the closed segment `seg` (a temporary file renamed over, so a crash
/// leaves the old one or none, never half of one). A failure is logged and costs only a scan
/// of that segment at the next start.
fn write_summary(seg: &Segment) {
    let path = summary_path(&seg.path);
    let written = serde_json::to_vec(&SegmentSummary::of(seg))
        .map_err(io::Error::other)
        .and_then(|body| replace_file(&path, &body));
    if let Err(e) = written {
        tracing::warn!(
            path = %path.display(),
            "step store: segment summary not written (the next start scans the segment): {e}"
        );
    }
}

/// The steps that read in the first `bytes` of the segment at `path`.
fn read_steps(path: &Path, bytes: u64) -> Result<Vec<Step>, StoreError> {
    let mut data = Vec::new();
    File::open(path)
        .and_then(|f| f.take(bytes).read_to_end(&mut data))
        .map_err(io_err(path))?;
    Ok(parse_records(&data, None).steps)
}

/// What the records in a run of segment bytes hold.
#[derive(Debug, Default)]
pub(crate) struct Parsed {
    /// Every step that reads, in order.
    pub steps: Vec<Step>,
    /// Where each of them starts.
    pub offsets: Vec<usize>,
    /// Where the last of them ends: the bytes past it hold no record that reads (a torn
    /// write, or nothing).
    pub end: usize,
    /// The runs of bytes that do not read between two steps that do (or before the first).
    pub holes: Vec<Hole>,
}

/// A run of bytes that does not read, and the step that reads after it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Hole {
    pub at: usize,
    pub len: usize,
    /// Its index in [`Parsed::steps`].
    pub next: usize,
}

/// Reads the records of `data`. Past one that does not read (a flipped bit, a sector gone
/// bad, or writes an interval policy left unsynced landing out of order in a power cut) the
/// next that does is found byte by byte: a record only reads with its length, its CRC-32 and
/// an exact decoding right, and only if its seq follows the last step's (`after`, for the
/// first). So one bad record costs its own step, not every step stored after it: the scan at
/// open used to stop at the first, and cut the newest segment there, deleting the steps
/// after it that had been stored and served.
pub(crate) fn parse_records(data: &[u8], after: Option<u64>) -> Parsed {
    let mut parsed = Parsed::default();
    let mut last = after;
    let mut fault: Option<usize> = None;
    let mut at = 0usize;
    while at < data.len() {
        match parse_record(&data[at..]).filter(|(step, _)| last.is_none_or(|l| step.seq > l)) {
            Some((step, used)) => {
                if let Some(start) = fault.take() {
                    parsed.holes.push(Hole {
                        at: start,
                        len: at - start,
                        next: parsed.steps.len(),
                    });
                }
                last = Some(step.seq);
                parsed.steps.push(step);
                parsed.offsets.push(at);
                at += used;
                parsed.end = at;
            }
            None => {
                fault.get_or_insert(at);
                at += 1;
            }
        }
    }
    parsed
}

fn scan_segment(path: &Path) -> Result<Scan, StoreError> {
    let data = fs::read(path).map_err(io_err(path))?;
    let parsed = parse_records(&data, None);
    Ok(Scan {
        valid_bytes: parsed.end as u64,
        bad_tail: (data.len() - parsed.end) as u64,
        holes: parsed.holes.iter().map(|h| h.at as u64).collect(),
        steps: parsed.steps,
    })
}

/// One record from the front of `data`: the step and the bytes used, or `None` when the
/// record is short, fails its checksum or does not decode.
fn parse_record(data: &[u8]) -> Option<(Step, usize)> {
    let len = u32::from_le_bytes(data.get(0..4)?.try_into().ok()?);
    let crc = u32::from_le_bytes(data.get(4..8)?.try_into().ok()?);
    if len > MAX_RECORD_BYTES {
        return None;
    }
    let payload = data.get(8..8 + len as usize)?;
    if crc32fast::hash(payload) != crc {
        return None;
    }
    let (step, used): (Step, usize) =
        bincode::serde::decode_from_slice(payload, bincode::config::standard()).ok()?;
    (used == payload.len()).then_some((step, 8 + len as usize))
}

/// The next record from `reader`: its step and the bytes it took; `None` at the end (or
/// within the first 8 bytes of a record).
fn read_record(reader: &mut impl Read) -> io::Result<Option<(Step, u64)>> {
    let mut header = [0u8; 8];
    match reader.read_exact(&mut header) {
        Ok(()) => {}
        Err(e) if e.kind() == io::ErrorKind::UnexpectedEof => return Ok(None),
        Err(e) => return Err(e),
    }
    let len = u32::from_le_bytes([header[0], header[1], header[2], header[3]]);
    if len > MAX_RECORD_BYTES {
        return Err(io::Error::new(
            io::ErrorKind::InvalidData,
            format!("its length reads {len} bytes, over the {MAX_RECORD_BYTES} limit"),
        ));
    }
    let mut record = vec![0u8; 8 + len as usize];
    record[..8].copy_from_slice(&header);
    reader.read_exact(&mut record[8..])?;
    parse_record(&record)
        .map(|(s, used)| Some((s, used as u64)))
        .ok_or_else(|| {
            io::Error::new(
                io::ErrorKind::InvalidData,
                "it fails its checksum or does not decode",
            )
        })
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use mvsa_proto::{ExpertId, Prediction, ViewContribution};

    pub(crate) fn step(expert: &str, seq: u64) -> Step {
        Step {
            expert: ExpertId::new(expert).unwrap(),
            seq,
            time_ns: 1_000 + seq * 100,
            span_ns: 3,
            states: vec![Prediction {
                name: "onion_loc".into(),
                label: "at_home".into(),
                index: Some(0),
                prob: 0.9,
            }],
            action: Prediction {
                name: "action".into(),
                label: "claim".into(),
                index: Some(0),
                prob: 0.8,
            },
            views: vec![ViewContribution {
                view: "front".into(),
                present: true,
                state_weight: 1.0,
                action_weight: 1.0,
                capture_ns: Some(1_000 + seq * 100),
            }],
            model_id: "m".into(),
        }
    }

    /// A store of three steps of `sorter`, closed: its folder, config and only segment.
    fn three_steps_stored() -> (tempfile::TempDir, StoreConfig, PathBuf) {
        let dir = tempfile::tempdir().unwrap();
        let config = StoreConfig::new(dir.path());
        let mut store = StepStore::open(config.clone()).unwrap();
        for seq in 0..3 {
            store.append(&step("sorter", seq)).unwrap();
        }
        drop(store);
        let seg = dir.path().join("steps/sorter/seg-00000000000000000000.log");
        (dir, config, seg)
    }

    /// A store of 40 steps of `sorter` in segments of 600 bytes (two or three steps each) with
    /// the newest 5 in memory, closed: its folder and config.
    pub(crate) fn forty_steps_in_small_segments() -> (tempfile::TempDir, StoreConfig) {
        let dir = tempfile::tempdir().unwrap();
        let mut config = StoreConfig::new(dir.path());
        config.segment_max_bytes = 600;
        config.recent_steps = 5;
        let mut store = StepStore::open(config.clone()).unwrap();
        for seq in 0..40 {
            store.append(&step("sorter", seq)).unwrap();
        }
        drop(store);
        (dir, config)
    }

    fn all(range_limit: usize) -> Range {
        Range::all(range_limit)
    }

    #[test]
    fn steps_survive_reopen_across_segments_and_memory_window() {
        let (_dir, config) = forty_steps_in_small_segments();
        let store = StepStore::open(config).unwrap();
        assert_eq!(store.next_seq("sorter"), 40);
        assert_eq!(store.len("sorter"), 40);
        assert_eq!(store.recovery().steps, 40);
        let page = store.plan("sorter", all(1000)).read();
        let seqs: Vec<u64> = page.steps.iter().map(|s| s.seq).collect();
        assert_eq!(seqs, (0..40).collect::<Vec<_>>());
        assert!(!page.truncated);
        assert!(matches!(
            store.plan("sorter", all(10)),
            ReadPlan::Disk { .. }
        ));
        // The newest steps come from memory.
        let near = Range {
            since_ns: step("sorter", 37).time_ns,
            until_ns: u64::MAX,
            from_seq: 0,
            limit: 10,
        };
        assert!(matches!(store.plan("sorter", near), ReadPlan::Memory(_)));
        assert_eq!(store.plan("sorter", near).read().steps.len(), 3);
    }

    /// A restart used to scan every step ever stored (1.2 s per day of one expert at 10 Hz,
    /// `benches/store.rs`), before the server served anything. A closed segment's summary,
    /// written when it closed, now stands for it: proven here by a record gone bad inside a
    /// closed segment, which the open does not see and a read then stops at, serving the
    /// rest. Without summaries (a store written before them, or summaries lost) the open
    /// scans and writes them; one that does not match its segment's size is not used.
    #[test]
    fn a_restart_reads_closed_segments_summaries_not_their_steps() {
        let (dir, config) = forty_steps_in_small_segments();
        let segments = segment_files(dir.path(), "sorter");
        let summaries = files_ending(dir.path(), "sorter", ".idx");
        let firsts = |files: &[(u64, u64)]| files.iter().map(|f| f.0).collect::<Vec<_>>();
        assert!(segments.len() >= 5, "{segments:?}");
        assert_eq!(firsts(&summaries), firsts(&segments[..segments.len() - 1]));
        // A byte of the second segment's first record goes bad.
        let (bad_first, _) = segments[1];
        let (next_first, _) = segments[2];
        let bad = dir
            .path()
            .join(format!("steps/sorter/seg-{bad_first:020}.log"));
        let mut bytes = fs::read(&bad).unwrap();
        bytes[20] ^= 0xff;
        fs::write(&bad, bytes).unwrap();
        let store = StepStore::open(config.clone()).unwrap();
        assert_eq!(store.recovery().corrupt_segments, 0, "not scanned");
        assert_eq!(store.recovery().steps, 40);
        assert_eq!((store.len("sorter"), store.next_seq("sorter")), (40, 40));
        assert_eq!(store.last("sorter").unwrap().seq, 39);
        // The newest 5 steps are in memory, across the segments they are in.
        let recent: Vec<u64> = store.experts["sorter"]
            .recent
            .iter()
            .map(|s| s.seq)
            .collect();
        assert_eq!(recent, vec![35, 36, 37, 38, 39]);
        // The read loses the bad record's step only: it finds the next record past it.
        let page = store.plan("sorter", all(1000)).read();
        let seqs: Vec<u64> = page.steps.iter().map(|s| s.seq).collect();
        let expected: Vec<u64> = (0..40).filter(|&q| q != bad_first).collect();
        assert!(
            next_first > bad_first + 1,
            "the bad segment holds more steps"
        );
        assert_eq!(seqs, expected);
        assert_eq!(page.corrupt, vec![bad.clone()]);
        drop(store);
        // Without summaries: scanned (the bad segment is found and counted), and summarised
        // again, all but the bad one.
        for (first, _) in &summaries {
            fs::remove_file(dir.path().join(format!("steps/sorter/seg-{first:020}.idx"))).unwrap();
        }
        let store = StepStore::open(config.clone()).unwrap();
        assert_eq!(store.recovery().corrupt_segments, 1);
        assert_eq!(store.recovery().steps, expected.len() as u64);
        assert_eq!(store.next_seq("sorter"), 40);
        let again = firsts(&files_ending(dir.path(), "sorter", ".idx"));
        let closed_good: Vec<u64> = firsts(&segments[..segments.len() - 1])
            .into_iter()
            .filter(|&f| f != bad_first)
            .collect();
        assert_eq!(again, closed_good);
        drop(store);
        // A summary that does not match its segment's size is not used: scanned, rewritten.
        let (first, len) = segments[0];
        let idx = dir.path().join(format!("steps/sorter/seg-{first:020}.idx"));
        let good = fs::read_to_string(&idx).unwrap();
        let wrong = good.replace(
            &format!("\"bytes\":{len}"),
            &format!("\"bytes\":{}", len + 1),
        );
        assert_ne!(wrong, good);
        fs::write(&idx, &wrong).unwrap();
        let store = StepStore::open(config).unwrap();
        assert_eq!(store.recovery().steps, expected.len() as u64);
        assert_eq!(fs::read_to_string(&idx).unwrap(), good);
        assert_eq!(store.len("sorter"), expected.len() as u64);
    }

    #[test]
    fn range_and_limit_select_and_flag_truncation() {
        let dir = tempfile::tempdir().unwrap();
        let mut config = StoreConfig::new(dir.path());
        config.segment_max_bytes = 500;
        config.recent_steps = 2;
        let mut store = StepStore::open(config).unwrap();
        for seq in 0..30 {
            store.append(&step("sorter", seq)).unwrap();
        }
        let range = Range {
            since_ns: step("sorter", 5).time_ns,
            until_ns: step("sorter", 14).time_ns,
            from_seq: 0,
            limit: 4,
        };
        let page = store.plan("sorter", range).read();
        assert_eq!(
            page.steps.iter().map(|s| s.seq).collect::<Vec<_>>(),
            vec![5, 6, 7, 8]
        );
        assert!(page.truncated);
        let page = store
            .plan(
                "sorter",
                Range {
                    limit: 100,
                    ..range
                },
            )
            .read();
        assert_eq!(page.steps.len(), 10);
        assert!(!page.truncated);
    }

    #[test]
    fn torn_tail_is_cut_and_appends_continue() {
        let (_dir, config, seg) = three_steps_stored();
        let good = fs::metadata(&seg).unwrap().len();
        let mut f = OpenOptions::new().append(true).open(&seg).unwrap();
        f.write_all(&[9, 0, 0, 0, 1, 2]).unwrap();
        drop(f);
        let mut store = StepStore::open(config.clone()).unwrap();
        assert_eq!(store.recovery().truncated_bytes, 6);
        assert_eq!(fs::metadata(&seg).unwrap().len(), good);
        store.append(&step("sorter", 3)).unwrap();
        drop(store);
        let store = StepStore::open(config).unwrap();
        assert_eq!(store.len("sorter"), 4);
        assert_eq!(store.recovery().truncated_bytes, 0);
    }

    /// The environment variable that makes [`a_write_the_disk_refuses_midway_leaves_no_torn_record`]
    /// the child half: the store directory to fill.
    const FULL_DISK_CHILD: &str = "MVSA_STORE_FULL_DISK_CHILD";

    /// The child: under a file size limit, appends until the kernel refuses a write midway
    /// (EFBIG after a short write), then checks that the refused record left no bytes behind.
    fn fill_to_the_limit(dir: &Path) {
        let limit = mvsa_tests::file_size_limit().expect("a file size limit");
        let mut store = StepStore::open(StoreConfig::new(dir)).unwrap();
        let mut stored = 0;
        let err = loop {
            match store.append(&step("sorter", stored)) {
                Ok(()) => stored += 1,
                Err(e) => break e,
            }
            assert!(stored < 10_000, "the limit of {limit} bytes never bit");
        };
        assert!(err.to_string().contains("os error 27"), "{err}");
        let seg = dir.join("steps/sorter/seg-00000000000000000000.log");
        let on_disk = fs::metadata(&seg).unwrap().len();
        let kept = store.experts["sorter"].segments[0].bytes;
        // Short of the limit: part of the refused record was written, then cut off again.
        assert!(
            kept < limit,
            "records end exactly at the limit: nothing was torn"
        );
        assert_eq!(
            on_disk, kept,
            "the refused record's first bytes are still there"
        );
        // The same step again is refused the same way, and leaves nothing either.
        assert!(store.append(&step("sorter", stored)).is_err());
        assert_eq!(fs::metadata(&seg).unwrap().len(), kept);
        println!("stored={stored}");
    }

    /// A disk that fills up (here a file size limit, the same short write and error) refuses
    /// a record midway. The store cuts the part it wrote, so the steps appended once there is
    /// room again follow the stored ones directly: they once followed the torn bytes, and at
    /// the next open the scan stopped at those bytes and cut every step after them.
    #[test]
    fn a_write_the_disk_refuses_midway_leaves_no_torn_record() {
        if let Some(dir) = std::env::var_os(FULL_DISK_CHILD) {
            fill_to_the_limit(Path::new(&dir));
            return;
        }
        let dir = tempfile::tempdir().unwrap();
        let name = "store::tests::a_write_the_disk_refuses_midway_leaves_no_torn_record";
        // 2 blocks of 512 bytes: a handful of records.
        let out = mvsa_tests::with_file_size_limit(2, std::env::current_exe().unwrap())
            .args(["--exact", name, "--nocapture"])
            .env(FULL_DISK_CHILD, dir.path())
            .output()
            .unwrap();
        let stdout = String::from_utf8_lossy(&out.stdout);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(out.status.success(), "child failed:\n{stdout}\n{stderr}");
        let stored: u64 = stdout
            .lines()
            .find_map(|l| l.strip_prefix("stored="))
            .and_then(|n| n.trim().parse().ok())
            .unwrap_or_else(|| panic!("the child ran no fill:\n{stdout}\n{stderr}"));
        assert!(stored > 0);
        // Room again: the next steps are stored after the kept ones, and all of them survive
        // a reopen.
        let config = StoreConfig::new(dir.path());
        {
            let mut store = StepStore::open(config.clone()).unwrap();
            assert_eq!(store.recovery().truncated_bytes, 0);
            assert_eq!(store.next_seq("sorter"), stored);
            for seq in stored..stored + 3 {
                store.append(&step("sorter", seq)).unwrap();
            }
        }
        let store = StepStore::open(config).unwrap();
        assert_eq!(store.recovery().truncated_bytes, 0);
        let page = store.plan("sorter", all(1000)).read();
        let seqs: Vec<u64> = page.steps.iter().map(|s| s.seq).collect();
        assert_eq!(seqs, (0..stored + 3).collect::<Vec<_>>());
    }

    /// A refused write whose cut fails too drops the segment's handle with the steps before it
    /// unsynced (an interval policy): the final flush syncs them all the same, through a new
    /// handle, and the torn bytes go at the next append.
    #[test]
    fn steps_left_unsynced_by_a_failed_cut_are_synced_at_close() {
        let dir = tempfile::tempdir().unwrap();
        let mut config = StoreConfig::new(dir.path());
        config.durability = Durability::Interval(Duration::from_secs(3600));
        let mut store = StepStore::open(config.clone()).unwrap();
        for seq in 0..3 {
            store.append(&step("sorter", seq)).unwrap();
        }
        assert!(store.experts["sorter"].dirty);
        // The state `append` leaves when both the cut and the sync after a refused write
        // failed: the handle dropped, torn bytes past the stored records.
        let seg = dir.path().join("steps/sorter/seg-00000000000000000000.log");
        let kept = fs::metadata(&seg).unwrap().len();
        OpenOptions::new()
            .append(true)
            .open(&seg)
            .unwrap()
            .write_all(&[7; 5])
            .unwrap();
        let log = store.experts.get_mut("sorter").unwrap();
        log.file = None;
        log.torn = true;
        store.flush().unwrap();
        assert!(
            !store.experts["sorter"].dirty,
            "the unsynced steps were left so"
        );
        store.append(&step("sorter", 3)).unwrap();
        assert!(fs::metadata(&seg).unwrap().len() > kept);
        drop(store);
        let store = StepStore::open(config).unwrap();
        assert_eq!(store.recovery().truncated_bytes, 0);
        let page = store.plan("sorter", all(1000)).read();
        let seqs: Vec<u64> = page.steps.iter().map(|s| s.seq).collect();
        assert_eq!(seqs, vec![0, 1, 2, 3]);
    }

    #[test]
    fn flipped_byte_is_detected_by_checksum() {
        let (_dir, config, seg) = three_steps_stored();
        let mut bytes = fs::read(&seg).unwrap();
        let last = bytes.len() - 3;
        bytes[last] ^= 0xff;
        fs::write(&seg, bytes).unwrap();
        let store = StepStore::open(config).unwrap();
        assert_eq!(store.len("sorter"), 2);
        assert!(store.recovery().truncated_bytes > 0);
    }

    /// A record in the middle of the segment being written goes bad (bit rot): the start used
    /// to cut the file there, deleting the stored and served steps after it. Now only the bad
    /// record's step is lost; the file is kept as it is, counted at every start, and appends go
    /// on after the last step that reads. A torn write after them is still cut.
    #[test]
    fn a_bad_record_inside_the_newest_segment_costs_its_step_not_the_ones_after_it() {
        let (_dir, config, seg) = three_steps_stored();
        let mut bytes = fs::read(&seg).unwrap();
        bytes[12] ^= 0x10;
        let good_len = bytes.len() as u64;
        // And a torn record after the last.
        bytes.extend_from_slice(&[40, 0, 0, 0, 1, 2, 3]);
        fs::write(&seg, &bytes).unwrap();
        let mut store = StepStore::open(config.clone()).unwrap();
        let recovery = store.recovery().clone();
        assert_eq!(
            (
                recovery.steps,
                recovery.truncated_bytes,
                recovery.corrupt_segments
            ),
            (2, 7, 1)
        );
        assert_eq!(fs::read(&seg).unwrap(), bytes[..good_len as usize]);
        assert_eq!((store.len("sorter"), store.next_seq("sorter")), (2, 3));
        let seqs = |store: &StepStore| {
            let page = store.plan("sorter", all(1000)).read();
            page.steps.iter().map(|s| s.seq).collect::<Vec<_>>()
        };
        assert_eq!(seqs(&store), vec![1, 2]);
        store.append(&step("sorter", 3)).unwrap();
        drop(store);
        let store = StepStore::open(config).unwrap();
        assert_eq!(store.recovery().corrupt_segments, 1, "reported again");
        assert_eq!(store.recovery().truncated_bytes, 0);
        assert_eq!(seqs(&store), vec![1, 2, 3]);
        // Read from disk (no window), the bad record is met, named and read past.
        let (path, bytes) = (seg.clone(), fs::metadata(&seg).unwrap().len());
        let page = ReadPlan::Disk {
            extents: vec![(path, bytes)],
            range: all(1000),
        }
        .read();
        let read: Vec<u64> = page.steps.iter().map(|s| s.seq).collect();
        assert_eq!(read, vec![1, 2, 3]);
        assert_eq!(page.corrupt, vec![seg]);
    }

    /// The next seq after a restart whose newest segment is empty comes from the segment before
    /// it; if that one has a bad record it is its last step's seq + 1, not its first + its
    /// count (one short: the next step would have reused a seq stored before).
    #[test]
    fn the_next_seq_past_a_segment_with_a_bad_record_is_after_its_last_step() {
        let (dir, config) = forty_steps_in_small_segments();
        let segments = segment_files(dir.path(), "sorter");
        let path = |first: u64| dir.path().join(format!("steps/sorter/seg-{first:020}.log"));
        let (newest, _) = segments[segments.len() - 1];
        let (before, _) = segments[segments.len() - 2];
        // The segment before the newest: its summary gone, its first record bad.
        fs::remove_file(path(before).with_extension("idx")).unwrap();
        let mut bytes = fs::read(path(before)).unwrap();
        bytes[12] ^= 0x10;
        fs::write(path(before), &bytes).unwrap();
        // The newest: a torn first record only (cut at open, leaving it empty).
        fs::write(path(newest), [30, 0, 0, 0, 9]).unwrap();
        let mut store = StepStore::open(config.clone()).unwrap();
        assert_eq!(store.recovery().corrupt_segments, 1);
        assert_eq!(store.next_seq("sorter"), newest);
        store.append(&step("sorter", newest)).unwrap();
        drop(store);
        let store = StepStore::open(config).unwrap();
        let page = store.plan("sorter", all(1000)).read();
        let seqs: Vec<u64> = page.steps.iter().map(|s| s.seq).collect();
        let expected: Vec<u64> = (0..=newest).filter(|&q| q != before).collect();
        assert_eq!(seqs, expected);
    }

    /// Two stores on one data directory would write the same segments: the second is refused
    /// while the first is open, named by its pid, and opens once the first is closed (which
    /// then refuses appends, so nothing it still holds can write there).
    #[test]
    fn a_second_store_on_the_same_data_directory_is_refused_until_the_first_closes() {
        let (dir, config, _seg) = three_steps_stored();
        let mut first = StepStore::open(config.clone()).unwrap();
        let err = StepStore::open(config.clone()).unwrap_err();
        assert!(matches!(err, StoreError::InUse { .. }), "{err:?}");
        let text = err.to_string();
        assert!(
            text.contains(&format!("pid {}", std::process::id())),
            "{text}"
        );
        assert!(
            text.contains("one fusion server per data directory"),
            "{text}"
        );
        assert!(text.contains(&dir.path().join(LOCK_FILE).display().to_string()));
        first.close().unwrap();
        let mut second = StepStore::open(config).unwrap();
        assert!(matches!(
            first.append(&step("sorter", 3)),
            Err(StoreError::Closed { seq: 3 })
        ));
        // Reads go on after the close.
        assert_eq!(first.plan("sorter", all(10)).read().steps.len(), 3);
        second.append(&step("sorter", 3)).unwrap();
        drop(first);
        assert_eq!(second.len("sorter"), 4);
    }

    /// Every file under `dir` with its bytes, to show that nothing was written.
    pub(crate) fn snapshot(dir: &Path) -> Vec<(PathBuf, Vec<u8>)> {
        let mut out = Vec::new();
        let mut todo = vec![dir.to_owned()];
        while let Some(d) = todo.pop() {
            for entry in fs::read_dir(&d).unwrap() {
                let path = entry.unwrap().path();
                if path.is_dir() {
                    todo.push(path);
                } else {
                    let bytes = fs::read(&path).unwrap();
                    out.push((path, bytes));
                }
            }
        }
        out.sort();
        out
    }

    /// Every query of `store` over `sorter` answers as a filter over `steps` in seq order
    /// would: each time range from one step's time to another's (and one ns either side), each
    /// `from_seq`, a limit under and over the matches.
    fn answers_as_the_filter(store: &StepStore, steps: &[Step]) {
        let mut times: Vec<u64> = steps.iter().map(|s| s.time_ns).collect();
        times.extend(steps.iter().map(|s| s.time_ns + 1));
        times.extend(steps.iter().map(|s| s.time_ns - 1));
        times.sort();
        times.dedup();
        for (i, &since_ns) in times.iter().enumerate().step_by(3) {
            for &until_ns in times[i..].iter().step_by(5).chain([&u64::MAX]) {
                for from_seq in [0, 3, 17, 25, 38, 40] {
                    for limit in [4, 1000] {
                        let range = Range {
                            since_ns,
                            until_ns,
                            from_seq,
                            limit,
                        };
                        let want: Vec<u64> = steps
                            .iter()
                            .filter(|s| range.wants(s))
                            .map(|s| s.seq)
                            .collect();
                        let page = store.plan("sorter", range).read();
                        let got: Vec<u64> = page.steps.iter().map(|s| s.seq).collect();
                        let first = &want[..want.len().min(limit)];
                        assert_eq!(got, first, "{range:?}");
                        assert_eq!(page.truncated, want.len() > limit, "{range:?}");
                    }
                }
            }
        }
    }

    /// Pages by seq reach every step once; and after a restart whose cameras' clocks had gone
    /// back (the steps after it earlier than those before), queries by time still find every
    /// step in range, from memory and from disk, before and after another restart. Before,
    /// a read stopped at the first step past `until`, and the newest steps in memory were
    /// taken to hold every step after the oldest of them.
    #[test]
    fn queries_by_seq_and_by_time_find_every_step_whatever_order_the_times_came_in() {
        let (_dir, config) = forty_steps_in_small_segments();
        let store = StepStore::open(config.clone()).unwrap();
        let mut from_seq = 0;
        let mut seen = Vec::new();
        loop {
            let range = Range {
                from_seq,
                ..Range::all(7)
            };
            let page = store.plan("sorter", range).read();
            seen.extend(page.steps.iter().map(|s| s.seq));
            let Some(last) = page.steps.last() else { break };
            from_seq = last.seq + 1;
        }
        assert_eq!(seen, (0..40).collect::<Vec<_>>());
        assert!(matches!(
            store.plan(
                "sorter",
                Range {
                    from_seq: 36,
                    ..Range::all(10)
                }
            ),
            ReadPlan::Memory(_)
        ));
        let all_steps: Vec<Step> = (0..40).map(|q| step("sorter", q)).collect();
        answers_as_the_filter(&store, &all_steps);
        drop(store);

        // A second store whose steps 20.. are 1.7 s behind the ones before (a restart after
        // the cameras' clocks were set back): their times fall among those of steps 3..20.
        let dir = tempfile::tempdir().unwrap();
        let mut config = StoreConfig {
            dir: dir.path().to_owned(),
            ..config
        };
        config.recent_steps = 5;
        let timed = |seq: u64| {
            let mut s = step("sorter", seq);
            if seq >= 20 {
                s.time_ns -= 1_700 + 50;
            }
            s
        };
        let steps: Vec<Step> = (0..40).map(timed).collect();
        let mut store = StepStore::open(config.clone()).unwrap();
        for s in &steps[..20] {
            store.append(s).unwrap();
        }
        drop(store);
        let mut store = StepStore::open(config.clone()).unwrap();
        for s in &steps[20..] {
            store.append(s).unwrap();
        }
        assert_eq!(store.time_regressions(), 1);
        answers_as_the_filter(&store, &steps);
        drop(store);
        let store = StepStore::open(config).unwrap();
        assert_eq!(store.time_regressions(), 0);
        answers_as_the_filter(&store, &steps);
    }

    /// More bytes after the newest segment's last step than a torn write leaves are not one:
    /// they are kept (the segment counted corrupt, never cut) and the next step starts a new
    /// segment. A tail a torn write could leave is cut as before, up to the bound exactly.
    #[test]
    fn a_tail_longer_than_a_torn_write_is_kept_and_the_next_step_starts_a_new_segment() {
        let (dir, config, seg) = three_steps_stored();
        let stored = fs::read(&seg).unwrap();
        let torn = TORN_WRITE_MAX_BYTES as usize;
        // A tail of the largest torn write: cut.
        fs::write(&seg, [&stored[..], &vec![0x5a; torn]].concat()).unwrap();
        let store = StepStore::open(config.clone()).unwrap();
        assert_eq!(store.recovery().truncated_bytes, TORN_WRITE_MAX_BYTES);
        assert_eq!(store.recovery().corrupt_segments, 0);
        assert_eq!(fs::read(&seg).unwrap(), stored);
        drop(store);
        // One byte more: kept, counted, and the next step goes to a new segment.
        let long = [&stored[..], &vec![0x5a; torn + 1]].concat();
        fs::write(&seg, &long).unwrap();
        let mut store = StepStore::open(config.clone()).unwrap();
        assert_eq!(store.recovery().truncated_bytes, 0);
        assert_eq!(store.recovery().corrupt_segments, 1);
        assert_eq!((store.len("sorter"), store.next_seq("sorter")), (3, 3));
        store.append(&step("sorter", 3)).unwrap();
        store.append(&step("sorter", 4)).unwrap();
        assert_eq!(fs::read(&seg).unwrap(), long);
        let next = dir.path().join("steps/sorter/seg-00000000000000000003.log");
        assert_eq!(
            fs::read(&next).unwrap(),
            [record(&step("sorter", 3)), record(&step("sorter", 4))].concat()
        );
        assert!(!summary_path(&seg).exists());
        drop(store);
        // And so at every start after: the steps on both sides served, nothing cut.
        let store = StepStore::open(config).unwrap();
        assert_eq!(store.recovery().corrupt_segments, 1);
        let seqs: Vec<u64> = store
            .plan("sorter", all(10))
            .read()
            .steps
            .iter()
            .map(|s| s.seq)
            .collect();
        assert_eq!(seqs, [0, 1, 2, 3, 4]);
        assert_eq!(fs::read(&seg).unwrap(), long);
    }

    /// A newest segment with more bytes than a torn write and no step that reads (steps of
    /// another format whose `store.json` was removed, or a file that is not the store's) is
    /// not cut to nothing: the open is refused, naming it.
    #[test]
    fn a_newest_segment_where_nothing_reads_refuses_the_open() {
        let (dir, config, seg) = three_steps_stored();
        let junk = vec![0x5a; TORN_WRITE_MAX_BYTES as usize + 1];
        fs::write(&seg, &junk).unwrap();
        let before = snapshot(dir.path());
        let err = StepStore::open(config).unwrap_err();
        assert!(matches!(err, StoreError::NothingReads { .. }), "{err:?}");
        let text = err.to_string();
        assert!(text.contains(&seg.display().to_string()), "{text}");
        assert!(text.contains("no step that reads"), "{text}");
        assert_eq!(snapshot(dir.path()), before);
    }

    /// A store records the format of its steps; one written in a format this build does not
    /// read (a newer build's, say, after a rollback) is refused by name, and nothing in it is
    /// read or changed. Before, every step in it would have read as a damaged record and the
    /// start would have cut the newest segment down to nothing.
    #[test]
    fn a_store_of_another_format_is_refused_and_left_as_it_is() {
        let (dir, config, seg) = three_steps_stored();
        let format_file = dir.path().join(FORMAT_FILE);
        let recorded: StoreFormat =
            serde_json::from_slice(&fs::read(&format_file).unwrap()).unwrap();
        assert_eq!(recorded, StoreFormat::this_build());
        assert!(recorded.readable());
        for (layout, step_record, by) in [
            (1, 2, "\"written_by\": \"mvsa-fusion-server 9.1.0\""),
            (2, 1, "\"written_by\": \"\""),
        ] {
            fs::write(
                &format_file,
                format!("{{\"layout\": {layout}, \"step_record\": {step_record}, {by}}}"),
            )
            .unwrap();
            let before = snapshot(dir.path());
            let err = StepStore::open(config.clone()).unwrap_err();
            assert!(matches!(err, StoreError::Format { .. }), "{err:?}");
            let text = err.to_string();
            for part in [
                &format!("stored in layout {layout}, step record {step_record}"),
                "this build reads layout 1, step record 1 only",
                "Nothing was read or changed",
                &format_file.display().to_string(),
            ] {
                assert!(text.contains(part), "{part:?} in {text}");
            }
            let by = if layout == 1 {
                "mvsa-fusion-server 9.1.0"
            } else {
                "a build that did not say"
            };
            assert!(text.contains(&format!("written by {by}")), "{text}");
            assert_eq!(snapshot(dir.path()), before);
            assert_eq!(
                fs::read(&seg).unwrap().len(),
                3 * record(&step("sorter", 0)).len()
            );
        }
        // A format file that does not read is refused too, naming it.
        fs::write(&format_file, b"{\"layout\": 1, \"step_rec").unwrap();
        let before = snapshot(dir.path());
        let err = StepStore::open(config.clone()).unwrap_err();
        assert!(matches!(err, StoreError::FormatFile { .. }), "{err:?}");
        assert!(
            err.to_string().contains("store.json does not read"),
            "{err}"
        );
        assert_eq!(snapshot(dir.path()), before);
        // The lock was let go each time: a store of this format opens.
        fs::write(
            &format_file,
            serde_json::to_vec(&StoreFormat::this_build()).unwrap(),
        )
        .unwrap();
        assert_eq!(StepStore::open(config).unwrap().len("sorter"), 3);
    }

    /// A store written before stores recorded their format (layout 1, step record 1, the only
    /// one there was) opens as before, and its format is recorded then.
    #[test]
    fn a_store_written_before_formats_were_recorded_opens_and_records_its_format() {
        let (dir, config, _seg) = three_steps_stored();
        let format_file = dir.path().join(FORMAT_FILE);
        fs::remove_file(&format_file).unwrap();
        let mut store = StepStore::open(config).unwrap();
        assert_eq!(store.plan("sorter", all(10)).read().steps.len(), 3);
        store.append(&step("sorter", 3)).unwrap();
        let recorded: StoreFormat =
            serde_json::from_slice(&fs::read(&format_file).unwrap()).unwrap();
        assert_eq!(recorded, StoreFormat::this_build());
        assert!(!dir.path().join("store.json.tmp").exists());
    }

    /// A segment that cannot be read (an I/O error, as a bad sector gives; here a directory in
    /// its place, whose read fails with EISDIR) is named and the read goes on with the next
    /// segment; it used to fail the whole query, and every query over it after. A start over it
    /// is refused, naming the file (the operator decides: restore it or move it away).
    #[test]
    fn a_segment_that_cannot_be_read_is_named_and_the_read_goes_on() {
        let (_dir, config) = forty_steps_in_small_segments();
        let store = StepStore::open(config.clone()).unwrap();
        let bad = store.closed_segments()[2].clone();
        fs::remove_file(&bad.path).unwrap();
        fs::create_dir(&bad.path).unwrap();
        let page = store.plan("sorter", all(1000)).read();
        let seqs: Vec<u64> = page.steps.iter().map(|s| s.seq).collect();
        let lost = bad.first_seq..bad.first_seq + bad.count;
        assert_eq!(
            seqs,
            (0..40).filter(|q| !lost.contains(q)).collect::<Vec<_>>()
        );
        let [(path, error)] = &page.unreadable[..] else {
            panic!("{:?}", page.unreadable)
        };
        assert_eq!(path, &bad.path);
        assert!(error.contains("os error 21"), "{error}");
        assert!(page.corrupt.is_empty());
        drop(store);
        let err = StepStore::open(config).unwrap_err().to_string();
        assert!(err.contains(&bad.path.display().to_string()), "{err}");
    }

    /// `step` as the store writes it: `[len][crc][payload]`.
    fn record(step: &Step) -> Vec<u8> {
        let payload = bincode::serde::encode_to_vec(step, bincode::config::standard()).unwrap();
        let mut out = (payload.len() as u32).to_le_bytes().to_vec();
        out.extend_from_slice(&crc32fast::hash(&payload).to_le_bytes());
        out.extend_from_slice(&payload);
        out
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig { cases: 512, ..Default::default() })]

        /// Damage of any kind to the records of a segment costs exactly the steps whose bytes
        /// it touched: the read past it finds every record after it, and no record that is
        /// not one.
        #[test]
        fn damage_costs_exactly_the_records_it_touches(
            n in 2usize..16,
            at in 0usize..10_000,
            len in 1usize..200,
            kind in 0u8..3,
            fill in proptest::prelude::any::<u8>(),
        ) {
            let steps: Vec<Step> = (0..n as u64).map(|q| step("sorter", 10 + q)).collect();
            let records: Vec<Vec<u8>> = steps.iter().map(record).collect();
            let mut starts = vec![0usize];
            for r in &records {
                starts.push(starts.last().unwrap() + r.len());
            }
            let mut data: Vec<u8> = records.concat();
            let at = at % data.len();
            // Which records the damage touches, and the data after it.
            let touched = |from: usize, to: usize| -> Vec<usize> {
                (0..n).filter(|&k| starts[k] < to && from < starts[k + 1]).collect()
            };
            let lost = match kind {
                // One byte changed (a flipped bit, or another value).
                0 => {
                    data[at] ^= fill.max(1);
                    touched(at, at + 1)
                }
                // A run overwritten (a bad sector reads as zeros or junk).
                1 => {
                    let end = (at + len).min(data.len());
                    data[at..end].iter_mut().for_each(|b| *b = fill);
                    touched(at, end)
                        .into_iter()
                        .filter(|&k| records[k][..] != data[starts[k]..starts[k + 1]])
                        .collect()
                }
                // Junk inserted at a record's start (a torn write left mid-file).
                _ => {
                    let k = at % n;
                    data.splice(starts[k]..starts[k], std::iter::repeat_n(fill, len));
                    Vec::new()
                }
            };
            let parsed = parse_records(&data, None);
            let got: Vec<u64> = parsed.steps.iter().map(|s| s.seq).collect();
            let want: Vec<u64> = (0..n).filter(|k| !lost.contains(k)).map(|k| 10 + k as u64).collect();
            proptest::prop_assert_eq!(&got, &want, "lost {:?}", lost);
            // Holes only between steps that read; the tail past the last is the rest.
            proptest::prop_assert!(parsed.holes.iter().all(|h| h.next < parsed.steps.len()));
            proptest::prop_assert_eq!(parsed.offsets.len(), parsed.steps.len());
        }
    }

    /// Verifies `seg` to the end, returning the verdict and the bytes `pace` was told of.
    fn verify(seg: &ClosedSegment) -> (Verdict, u64) {
        let mut paced = 0;
        let verdict = verify_segment(seg, &mut |n| {
            paced += n;
            true
        });
        (verdict.unwrap(), paced)
    }

    #[test]
    fn the_scrub_finds_every_closed_segment_sound_and_reads_each_byte_once() {
        let (_dir, config) = forty_steps_in_small_segments();
        let store = StepStore::open(config).unwrap();
        let closed = store.closed_segments();
        let files = segment_files(&store.config.dir, "sorter");
        // Every segment but the newest, in order.
        assert_eq!(closed.len(), files.len() - 1);
        for (seg, (first, len)) in closed.iter().zip(&files) {
            assert_eq!((seg.first_seq, seg.bytes), (*first, *len));
            assert_eq!(verify(seg), (Verdict::Sound, *len), "{seg:?}");
        }
        for pair in closed.windows(2) {
            assert_eq!(pair[0].first_seq + pair[0].count, pair[1].first_seq);
        }
        assert!(closed.iter().map(|s| s.count).sum::<u64>() < 40);
    }

    #[test]
    fn the_scrub_names_where_a_closed_segment_went_bad() {
        let (dir, config) = forty_steps_in_small_segments();
        let closed = StepStore::open(config.clone()).unwrap().closed_segments();
        let seg = &closed[1];
        // A flipped byte in the second record: the size stays, so a restart trusts the summary
        // and only a read (or the scrub) finds it.
        let mut bytes = fs::read(&seg.path).unwrap();
        let second = 8 + u32::from_le_bytes(bytes[..4].try_into().unwrap()) as u64;
        bytes[second as usize + 12] ^= 0x01;
        fs::write(&seg.path, &bytes).unwrap();
        let store = StepStore::open(config.clone()).unwrap();
        assert_eq!(
            store.recovery().corrupt_segments,
            0,
            "the summary stands for it"
        );
        let (verdict, paced) = verify(&store.closed_segments()[1]);
        let Verdict::Corrupt { at_byte, reason } = verdict else {
            panic!("{verdict:?}");
        };
        assert_eq!(at_byte, second);
        assert_eq!(paced, second, "the first record, read before the bad one");
        assert!(reason.contains("does not read"), "{reason}");
        // The others are sound.
        assert_eq!(verify(&closed[0]).0, Verdict::Sound);
        assert_eq!(verify(&closed[2]).0, Verdict::Sound);

        // Cut short: the size no longer matches what the store holds.
        fs::write(&seg.path, &bytes[..bytes.len() - 5]).unwrap();
        let Verdict::Corrupt { at_byte, reason } = verify(seg).0 else {
            panic!()
        };
        assert_eq!(at_byte, bytes.len() as u64 - 5);
        assert!(reason.contains("shorter than the"), "{reason}");
        // Written to past its end.
        let mut grown = fs::read(&closed[2].path).unwrap();
        grown.extend_from_slice(b"junk");
        fs::write(&closed[2].path, &grown).unwrap();
        let Verdict::Corrupt { at_byte, reason } = verify(&closed[2]).0 else {
            panic!()
        };
        assert_eq!(at_byte, closed[2].bytes);
        assert!(reason.starts_with("4 bytes past its last step"), "{reason}");
        // Another segment's records in its place (sound records, the wrong steps).
        fs::copy(&closed[0].path, &closed[3].path).unwrap();
        let moved = ClosedSegment {
            bytes: closed[0].bytes,
            ..closed[3].clone()
        };
        let Verdict::Corrupt { at_byte, reason } = verify(&moved).0 else {
            panic!()
        };
        assert_eq!(at_byte, 0);
        assert!(
            reason.contains(&format!("step {} of sorter was due", closed[3].first_seq)),
            "{reason}"
        );
        // Deleted since it was listed (retention).
        fs::remove_file(&closed[4].path).unwrap();
        assert_eq!(verify(&closed[4]).0, Verdict::Gone);
        drop(dir);
    }

    #[test]
    fn the_scrub_stops_when_pace_says_so() {
        let (_dir, config) = forty_steps_in_small_segments();
        let closed = StepStore::open(config).unwrap().closed_segments();
        let mut records = 0;
        let verdict = verify_segment(&closed[0], &mut |_| {
            records += 1;
            false
        });
        assert_eq!((verdict, records), (None, 1));
    }

    #[test]
    fn out_of_sequence_append_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let mut store = StepStore::open(StoreConfig::new(dir.path())).unwrap();
        store.append(&step("sorter", 0)).unwrap();
        let err = store.append(&step("sorter", 5)).unwrap_err();
        assert!(err.to_string().contains("expected 1"), "{err}");
        assert_eq!(store.len("sorter"), 1);
    }

    #[test]
    fn experts_have_separate_logs() {
        let dir = tempfile::tempdir().unwrap();
        let config = StoreConfig::new(dir.path());
        {
            let mut store = StepStore::open(config.clone()).unwrap();
            store.append(&step("robot_a", 0)).unwrap();
            store.append(&step("robot_b", 0)).unwrap();
            store.append(&step("robot_b", 1)).unwrap();
        }
        let store = StepStore::open(config).unwrap();
        assert_eq!(
            store.experts().collect::<Vec<_>>(),
            vec!["robot_a", "robot_b"]
        );
        assert_eq!(store.next_seq("robot_b"), 2);
        assert_eq!(store.last("robot_b").unwrap().seq, 1);
    }

    /// (first seq, bytes) of each of `expert`'s files ending in `.log` (segments).
    fn segment_files(dir: &Path, expert: &str) -> Vec<(u64, u64)> {
        files_ending(dir, expert, ".log")
    }

    fn files_ending(dir: &Path, expert: &str, suffix: &str) -> Vec<(u64, u64)> {
        let mut out: Vec<(u64, u64)> = fs::read_dir(dir.join("steps").join(expert))
            .unwrap()
            .map(|e| e.unwrap())
            .filter(|e| e.file_name().to_str().unwrap().ends_with(suffix))
            .map(|e| {
                let name = e.file_name().into_string().unwrap();
                let first = name[4..24].parse().unwrap();
                (first, e.metadata().unwrap().len())
            })
            .collect();
        out.sort();
        out
    }

    #[test]
    fn retention_by_size_deletes_the_oldest_closed_segments() {
        let dir = tempfile::tempdir().unwrap();
        let mut config = StoreConfig::new(dir.path());
        config.segment_max_bytes = 600;
        config.recent_steps = 5;
        config.retention.max_bytes = Some(1500);
        let mut store = StepStore::open(config.clone()).unwrap();
        // A read planned now, over segments retention will delete before it runs.
        for seq in 0..10 {
            store.append(&step("sorter", seq)).unwrap();
        }
        let early = store.plan(
            "sorter",
            Range {
                since_ns: 0,
                until_ns: u64::MAX,
                from_seq: 0,
                limit: 3,
            },
        );
        assert!(matches!(early, ReadPlan::Disk { .. }));
        for seq in 10..200 {
            store.append(&step("sorter", seq)).unwrap();
        }
        let files = segment_files(dir.path(), "sorter");
        let bytes: u64 = files.iter().map(|f| f.1).sum();
        assert!(bytes <= 1500 + 600, "{bytes} bytes kept in {files:?}");
        assert!(files.len() >= 2, "{files:?}");
        let first_kept = files[0].0;
        assert!(first_kept > 100, "{files:?}");
        let retired = store.retired();
        assert_eq!(retired.steps, first_kept);
        assert!(retired.segments > 0 && retired.bytes > 0, "{retired:?}");
        // Sequence numbers go on; a query from the start begins at the oldest kept step.
        assert_eq!(store.next_seq("sorter"), 200);
        assert_eq!(store.len("sorter"), 200 - first_kept);
        let page = store.plan("sorter", all(1000)).read();
        assert_eq!(page.steps.first().unwrap().seq, first_kept);
        assert_eq!(page.steps.len() as u64, 200 - first_kept);
        // The early plan's segments are gone: it reads nothing rather than failing.
        assert!(early.read().steps.is_empty());
        // Their summaries went with them; every closed segment kept has its own.
        let summaries: Vec<u64> = files_ending(dir.path(), "sorter", ".idx")
            .iter()
            .map(|f| f.0)
            .collect();
        let closed: Vec<u64> = files[..files.len() - 1].iter().map(|f| f.0).collect();
        assert_eq!(summaries, closed);
        drop(store);
        // Reopened, the same steps are there and retention holds.
        let store = StepStore::open(config).unwrap();
        assert_eq!(store.len("sorter"), 200 - first_kept);
        assert_eq!(store.next_seq("sorter"), 200);
    }

    /// A segment retention cannot delete (here a directory where its file was: unlink fails,
    /// even for root) is kept and served, counted, and deleted by a later pass; the appends
    /// that ran the passes all succeed.
    #[test]
    fn a_segment_retention_cannot_delete_is_kept_and_tried_again() {
        let dir = tempfile::tempdir().unwrap();
        let mut config = StoreConfig::new(dir.path());
        config.segment_max_bytes = 600;
        config.retention.max_bytes = Some(1500);
        let mut store = StepStore::open(config).unwrap();
        for seq in 0..6 {
            store.append(&step("sorter", seq)).unwrap();
        }
        let (first, _) = segment_files(dir.path(), "sorter")[0];
        let path = dir.path().join(format!("steps/sorter/seg-{first:020}.log"));
        let aside = dir.path().join("aside.log");
        fs::rename(&path, &aside).unwrap();
        fs::create_dir(&path).unwrap();
        fs::write(path.join("pin"), b"").unwrap();
        let mut seq = 6;
        while store.retired().failed == 0 {
            store.append(&step("sorter", seq)).unwrap();
            seq += 1;
            assert!(seq < 200, "retention never reached the first segment");
        }
        assert_eq!(store.retired().segments, 0);
        assert_eq!(store.len("sorter"), seq, "every step still indexed");
        fs::remove_dir_all(&path).unwrap();
        fs::rename(&aside, &path).unwrap();
        let failed = store.retired().failed;
        for seq in seq..seq + 20 {
            store.append(&step("sorter", seq)).unwrap();
        }
        let retired = store.retired();
        assert_eq!(retired.failed, failed, "{retired:?}");
        assert!(retired.segments > 0 && !path.exists(), "{retired:?}");
        let page = store.plan("sorter", all(1000)).read();
        assert_eq!(page.steps.first().unwrap().seq, retired.steps);
    }

    #[test]
    fn retention_by_age_follows_capture_time() {
        let dir = tempfile::tempdir().unwrap();
        let mut config = StoreConfig::new(dir.path());
        config.segment_max_bytes = 600;
        // Steps are 100 ns apart (see `step`): keep 5 us of history.
        config.retention.max_age = Some(Duration::from_nanos(5_000));
        {
            let mut store = StepStore::open(config.clone()).unwrap();
            for seq in 0..300 {
                store.append(&step("sorter", seq)).unwrap();
            }
            let page = store.plan("sorter", all(1000)).read();
            let oldest = page.steps.first().unwrap().time_ns;
            let newest = page.steps.last().unwrap().time_ns;
            assert_eq!(page.steps.last().unwrap().seq, 299);
            // Whole segments go: at most one segment's span (under 10 steps) beyond the age.
            assert!(newest - oldest >= 5_000 - 100, "{oldest}..{newest}");
            assert!(newest - oldest <= 5_000 + 10 * 100, "{oldest}..{newest}");
        }
        // Without retention nothing more is deleted on reopen; with a tighter one, at open.
        let mut tighter = config.clone();
        tighter.retention.max_age = Some(Duration::from_nanos(2_000));
        let before = StepStore::open(StoreConfig {
            retention: Retention::default(),
            ..config
        })
        .unwrap()
        .len("sorter");
        let store = StepStore::open(tighter).unwrap();
        assert!(store.len("sorter") < before);
        assert!(store.retired().segments > 0);
        assert_eq!(store.next_seq("sorter"), 300);
    }
}
