//! An offline check of a data directory's step store (`mvsa verify-store`): before a server
//! is started on a restored backup, after a disk was replaced, or as a cron job beside a
//! running server. It only reads: it opens no segment for writing, takes no lock, cuts
//! nothing (the server's own open cuts a torn tail, so it cannot be the check).
//!
//! What it reads, for every expert: every segment whole, record by record (length, CRC-32,
//! decoding, the expert, seqs ascending), reading past a bad record as the store does
//! (`store::parse_records`); each segment's first seq against its name; each closed segment's
//! summary against its records (a start trusts the summary); the seqs from one segment to the
//! next (a segment file missing from a restored backup shows as steps no segment holds); and
//! files in the store that are not its own; and the format the store records (`store.json`):
//! a store of a format this build does not read is not audited, as a server would not open it.
//! A finding is a [`Severity::Fault`] (steps lost,
//! hidden, or described wrongly to the server) or a [`Severity::Note`] (what a start will do:
//! cut a torn write, scan a segment without a summary; files it ignores).

use std::fs::{self, File};
use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::store::{self, FORMAT_FILE, LOCK_FILE, SegmentSummary, StoreError, StoreFormat};

/// What [`audit`] found in a data directory.
#[derive(Debug, Clone, Serialize)]
pub struct Audit {
    pub dir: PathBuf,
    /// The process holding the store open (`pid N`), if one does: its newest segments may be
    /// mid-write.
    pub in_use_by: Option<String>,
    /// The format the store records ([`FORMAT_FILE`]); `None` when it records none (written
    /// before stores did, or the file does not read: a finding says which).
    pub format: Option<StoreFormat>,
    pub experts: Vec<ExpertAudit>,
}

impl Audit {
    pub fn faults(&self) -> usize {
        self.findings(Severity::Fault)
    }

    pub fn notes(&self) -> usize {
        self.findings(Severity::Note)
    }

    fn findings(&self, severity: Severity) -> usize {
        self.experts
            .iter()
            .flat_map(|e| &e.findings)
            .filter(|f| f.severity == severity)
            .count()
    }
}

/// One expert's log.
#[derive(Debug, Clone, Default, Serialize)]
pub struct ExpertAudit {
    pub expert: String,
    pub segments: u64,
    pub bytes: u64,
    /// Steps that read.
    pub steps: u64,
    pub first_seq: Option<u64>,
    pub last_seq: Option<u64>,
    pub first_time_ns: Option<u64>,
    pub last_time_ns: Option<u64>,
    /// Seqs between the first and the last that no record that reads holds.
    pub steps_lost: u64,
    pub findings: Vec<Finding>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Severity {
    Fault,
    Note,
}

#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct Finding {
    pub severity: Severity,
    pub path: PathBuf,
    pub at_byte: Option<u64>,
    pub what: String,
}

/// Reads the step store under `data_dir`. An error only when there is no store to read (no
/// `steps` folder, or one that cannot be listed) or one this build does not read (its format
/// file records another format); everything wrong inside it is a finding.
pub fn audit(data_dir: &Path) -> std::io::Result<Audit> {
    let format_path = data_dir.join(FORMAT_FILE);
    let (format, format_finding) = match store::read_format(data_dir) {
        Ok(Some(found)) if !found.readable() => {
            let refused = StoreError::Format {
                dir: data_dir.to_owned(),
                found,
            };
            return Err(std::io::Error::other(refused.to_string()));
        }
        Ok(Some(found)) => (Some(found), None),
        Ok(None) => (
            None,
            Some(note(
                &format_path,
                None,
                format!(
                    "absent: a store written before stores recorded their format (or none \
                     yet), read as {}, the only one there was; the next start records it",
                    StoreFormat::this_build()
                ),
            )),
        ),
        Err(StoreError::FormatFile { reason, .. }) => (
            None,
            Some(fault(
                &format_path,
                None,
                format!(
                    "does not read ({reason}): a server refuses to start until it is restored, \
                     or removed if this build wrote the store; the steps were read as {}",
                    StoreFormat::this_build()
                ),
            )),
        ),
        Err(e) => (
            None,
            Some(fault(
                &format_path,
                None,
                format!("cannot be read ({e}): a server refuses to start"),
            )),
        ),
    };
    let root = data_dir.join("steps");
    let entries = fs::read_dir(&root).map_err(|e| {
        std::io::Error::new(
            e.kind(),
            format!(
                "{}: {e} (a data directory holds its steps in a `steps` folder)",
                root.display()
            ),
        )
    })?;
    let mut experts = Vec::new();
    let mut strays = Vec::new();
    for entry in entries {
        let path = entry?.path();
        match path.file_name().and_then(|n| n.to_str()) {
            Some(name) if path.is_dir() => experts.push((name.to_owned(), path)),
            _ => strays.push(path),
        }
    }
    experts.sort();
    let mut audit = Audit {
        dir: data_dir.to_owned(),
        in_use_by: holder(data_dir),
        format,
        experts: experts
            .iter()
            .map(|(name, dir)| audit_expert(name, dir))
            .collect(),
    };
    // What is not an expert's (the format file, a file beside the experts' folders) is
    // counted on the first expert, or on an empty entry when there is none. A missing format
    // file is noted only where there are steps it would have described.
    strays.sort();
    let mut store_findings: Vec<Finding> = strays
        .iter()
        .map(|path| note(path, None, "not the store's: ignored"))
        .collect();
    if let Some(finding) = format_finding
        && (finding.severity == Severity::Fault || audit.experts.iter().any(|e| e.segments > 0))
    {
        store_findings.insert(0, finding);
    }
    if !store_findings.is_empty() {
        if audit.experts.is_empty() {
            audit.experts.push(ExpertAudit::default());
        }
        audit.experts[0].findings.splice(0..0, store_findings);
    }
    Ok(audit)
}

/// Who holds the data directory's lock, if anyone (a shared lock tried and let go at once).
fn holder(data_dir: &Path) -> Option<String> {
    let mut file = File::open(data_dir.join(LOCK_FILE)).ok()?;
    match file.try_lock_shared() {
        Ok(()) => {
            let _ = file.unlock();
            None
        }
        Err(_) => Some(store::lock_holder(&mut file)),
    }
}

fn fault(path: &Path, at_byte: Option<u64>, what: impl Into<String>) -> Finding {
    Finding {
        severity: Severity::Fault,
        path: path.to_owned(),
        at_byte,
        what: what.into(),
    }
}

fn note(path: &Path, at_byte: Option<u64>, what: impl Into<String>) -> Finding {
    Finding {
        severity: Severity::Note,
        path: path.to_owned(),
        at_byte,
        what: what.into(),
    }
}

/// `n` steps, or `1 step`.
fn n_steps(n: u64) -> String {
    if n == 1 {
        "1 step".to_owned()
    } else {
        format!("{n} steps")
    }
}

/// Seqs `a..b` as the text of a finding.
fn seqs(a: u64, b: u64) -> String {
    if b == a + 1 {
        format!("{} (seq {a})", n_steps(1))
    } else {
        format!("{} (seqs {a}..={})", n_steps(b - a), b - 1)
    }
}

fn audit_expert(expert: &str, dir: &Path) -> ExpertAudit {
    let mut out = ExpertAudit {
        expert: expert.to_owned(),
        ..ExpertAudit::default()
    };
    let mut segments: Vec<(u64, PathBuf)> = Vec::new();
    let mut summaries: Vec<(u64, PathBuf)> = Vec::new();
    let listing = match fs::read_dir(dir) {
        Ok(listing) => listing,
        Err(e) => {
            out.findings
                .push(fault(dir, None, format!("cannot be listed: {e}")));
            return out;
        }
    };
    let mut strays = Vec::new();
    for entry in listing {
        let path = match entry {
            Ok(entry) => entry.path(),
            Err(e) => {
                out.findings
                    .push(fault(dir, None, format!("cannot be listed: {e}")));
                continue;
            }
        };
        let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("");
        if let Some(first) = store::first_seq_in_name(name, "log") {
            segments.push((first, path));
        } else if let Some(first) = store::first_seq_in_name(name, "idx") {
            summaries.push((first, path));
        } else {
            strays.push(path);
        }
    }
    segments.sort();
    strays.sort();
    for (first, path) in &summaries {
        if !segments.iter().any(|(f, _)| f == first) {
            out.findings.push(note(
                path,
                None,
                "a summary without its segment (retention deleted the segment and not it): \
                 ignored",
            ));
        }
    }
    for path in &strays {
        let what = if path.to_string_lossy().ends_with(".tmp") {
            "a summary being written when the server stopped: ignored, written again"
        } else {
            "not the store's: ignored"
        };
        out.findings.push(note(path, None, what));
    }
    out.segments = segments.len() as u64;
    // The seq the next segment should start at: the one after the last step of the one before.
    let mut due: Option<u64> = None;
    let newest = segments.len().saturating_sub(1);
    for (i, (first_seq, path)) in segments.iter().enumerate() {
        let data = match fs::read(path) {
            Ok(data) => data,
            // Listed, then gone: a running server's retention deleted it meanwhile.
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                out.findings.push(note(
                    path,
                    None,
                    "deleted while it was being checked (by a running server's retention)",
                ));
                due = None;
                continue;
            }
            Err(e) => {
                out.findings
                    .push(fault(path, None, format!("cannot be read: {e}")));
                due = None;
                continue;
            }
        };
        out.bytes += data.len() as u64;
        if let Some(due) = due {
            if *first_seq > due {
                out.steps_lost += first_seq - due;
                out.findings.push(fault(
                    path,
                    None,
                    format!(
                        "{} before it are in no segment (a segment file missing?)",
                        seqs(due, *first_seq)
                    ),
                ));
            } else if *first_seq < due {
                out.findings.push(fault(
                    path,
                    None,
                    format!(
                        "it starts at seq {first_seq}, inside the segment before it (which ends \
                         at seq {}): the store reads only one of them",
                        due - 1
                    ),
                ));
            }
        }
        let parsed = store::parse_records(&data, None);
        audit_records(expert, path, *first_seq, &parsed, &mut out);
        if data.len() > parsed.end {
            let tail = (data.len() - parsed.end) as u64;
            let at = Some(parsed.end as u64);
            if i == newest && tail > store::TORN_WRITE_MAX_BYTES {
                let next = if parsed.steps.is_empty() {
                    "and no step reads: a server refuses to start on it"
                } else {
                    "the next start keeps them (the segment counted corrupt) and goes on in a \
                     new segment"
                };
                out.findings.push(fault(
                    path,
                    at,
                    format!(
                        "{tail} bytes after the last step that reads, more than a torn write \
                         leaves (at most {}): {next}",
                        store::TORN_WRITE_MAX_BYTES
                    ),
                ));
            } else if i == newest {
                out.findings.push(note(
                    path,
                    at,
                    format!(
                        "{tail} bytes after the last step that reads (a torn write, or one under \
                         way if the store is open): the server cuts them at its next start"
                    ),
                ));
            } else {
                out.findings.push(fault(
                    path,
                    at,
                    format!("{tail} bytes after the last step that do not read"),
                ));
            }
        }
        if i < newest {
            audit_summary(path, &data, &parsed, &mut out);
        }
        due = Some(parsed.steps.last().map_or(*first_seq, |s| s.seq + 1));
    }
    out
}

/// The records of one segment: its steps counted into `out`, and every fault in them.
fn audit_records(
    expert: &str,
    path: &Path,
    first_seq: u64,
    parsed: &store::Parsed,
    out: &mut ExpertAudit,
) {
    let steps = &parsed.steps;
    out.steps += steps.len() as u64;
    if let (Some(first), Some(last)) = (steps.first(), steps.last()) {
        out.first_seq = Some(out.first_seq.map_or(first.seq, |s| s.min(first.seq)));
        out.last_seq = Some(out.last_seq.map_or(last.seq, |s| s.max(last.seq)));
        for s in steps {
            out.first_time_ns = Some(out.first_time_ns.map_or(s.time_ns, |t| t.min(s.time_ns)));
            out.last_time_ns = Some(out.last_time_ns.map_or(s.time_ns, |t| t.max(s.time_ns)));
        }
    }
    for hole in &parsed.holes {
        let before = hole
            .next
            .checked_sub(1)
            .map_or(first_seq, |i| steps[i].seq + 1);
        let after = steps[hole.next].seq;
        let lost = after.saturating_sub(before);
        out.steps_lost += lost;
        out.findings.push(fault(
            path,
            Some(hole.at as u64),
            format!(
                "{} bytes that do not read: {} lost, the steps around them are served",
                hole.len,
                if lost == 0 {
                    "no step".to_owned()
                } else {
                    seqs(before, after)
                }
            ),
        ));
    }
    let holes_before: Vec<usize> = parsed.holes.iter().map(|h| h.next).collect();
    let offsets = &parsed.offsets;
    if let Some(first) = steps.first()
        && first.seq != first_seq
        && !holes_before.contains(&0)
    {
        out.findings.push(fault(
            path,
            Some(0),
            format!(
                "its first step is seq {} where its name says {first_seq}",
                first.seq
            ),
        ));
    }
    for (i, pair) in steps.windows(2).enumerate() {
        let (a, b) = (pair[0].seq, pair[1].seq);
        if b != a + 1 && !holes_before.contains(&(i + 1)) {
            out.steps_lost += b - a - 1;
            out.findings.push(fault(
                path,
                Some(offsets[i + 1] as u64),
                format!(
                    "{} missing between sound records (written by something other than the \
                     store?)",
                    seqs(a + 1, b)
                ),
            ));
        }
    }
    if let Some((i, s)) = steps
        .iter()
        .enumerate()
        .find(|(_, s)| s.expert.as_str() != expert)
    {
        out.findings.push(fault(
            path,
            Some(offsets[i] as u64),
            format!(
                "step {} is of expert {}, in the folder of {expert} (a file copied into the \
                 wrong folder?)",
                s.seq,
                s.expert.as_str()
            ),
        ));
    }
}

/// A closed segment's summary against its records: a start trusts a summary that records the
/// file's size, and serves what it says.
fn audit_summary(path: &Path, data: &[u8], parsed: &store::Parsed, out: &mut ExpertAudit) {
    let summary_path = store::summary_path(path);
    let scanned = "the server's next start scans the segment instead";
    let text = match fs::read(&summary_path) {
        Ok(text) => text,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            if parsed.holes.is_empty() && data.len() == parsed.end {
                out.findings.push(note(
                    path,
                    None,
                    "no summary (a store written before summaries): the server's next start \
                     scans the segment and writes one",
                ));
            }
            return;
        }
        Err(e) => {
            out.findings.push(note(
                &summary_path,
                None,
                format!("its summary cannot be read ({e}): {scanned}"),
            ));
            return;
        }
    };
    let summary: SegmentSummary = match serde_json::from_slice(&text) {
        Ok(s) => s,
        Err(e) => {
            out.findings.push(note(
                &summary_path,
                None,
                format!("its summary does not parse ({e}): {scanned}"),
            ));
            return;
        }
    };
    if summary.version != SegmentSummary::VERSION || summary.bytes != data.len() as u64 {
        out.findings.push(note(
            &summary_path,
            None,
            format!(
                "its summary is of another file (version {}, {} bytes, the file is {}): \
                 {scanned}",
                summary.version,
                summary.bytes,
                data.len()
            ),
        ));
        return;
    }
    let steps = &parsed.steps;
    let held = (
        steps.len() as u64,
        steps.iter().map(|s| s.time_ns).min().unwrap_or(u64::MAX),
        steps.iter().map(|s| s.time_ns).max().unwrap_or(0),
    );
    let said = (summary.count, summary.first_time_ns, summary.last_time_ns);
    // A segment with holes is described wrongly by its summary either way (the holes are
    // findings already): only a sound one's summary is compared.
    if parsed.holes.is_empty() && data.len() == parsed.end && held != said {
        out.findings.push(fault(
            &summary_path,
            None,
            format!(
                "its summary says {} at {}..{} ns where the segment holds {} at {}..{} ns; a \
                 start trusts the summary (delete it and the next start scans the segment)",
                n_steps(said.0),
                said.1,
                said.2,
                n_steps(held.0),
                held.1,
                held.2
            ),
        ));
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::store::tests::{forty_steps_in_small_segments, snapshot};
    use crate::store::{StepStore, StoreConfig};
    use std::io::Write;

    /// The segment files of `sorter` in `dir`, by first seq.
    fn segments(dir: &Path) -> Vec<(u64, PathBuf)> {
        let mut out: Vec<(u64, PathBuf)> = fs::read_dir(dir.join("steps/sorter"))
            .unwrap()
            .filter_map(|e| {
                let path = e.unwrap().path();
                let name = path.file_name()?.to_str()?.to_owned();
                Some((store::first_seq_in_name(&name, "log")?, path))
            })
            .collect();
        out.sort();
        out
    }

    #[test]
    fn a_sound_store_has_no_finding_and_every_step_is_counted() {
        let (dir, config) = forty_steps_in_small_segments();
        let before = snapshot(dir.path());
        let audit = super::audit(dir.path()).unwrap();
        assert_eq!(before, snapshot(dir.path()), "the audit wrote");
        assert_eq!((audit.faults(), audit.notes()), (0, 0), "{audit:?}");
        assert_eq!(audit.in_use_by, None);
        let [e] = &audit.experts[..] else {
            panic!("{audit:?}")
        };
        assert_eq!(e.expert, "sorter");
        assert_eq!(
            (e.steps, e.first_seq, e.last_seq, e.steps_lost),
            (40, Some(0), Some(39), 0)
        );
        assert_eq!(e.segments, segments(dir.path()).len() as u64);
        // A server holding it open is named (its newest segment may be mid-write).
        let store = StepStore::open(config).unwrap();
        let audit = super::audit(dir.path()).unwrap();
        assert_eq!(audit.in_use_by, Some(format!("pid {}", std::process::id())));
        assert_eq!(audit.faults(), 0);
        drop(store);
        assert_eq!(super::audit(dir.path()).unwrap().in_use_by, None);
    }

    #[test]
    fn no_store_is_an_error_naming_the_folder() {
        let dir = tempfile::tempdir().unwrap();
        let err = super::audit(dir.path()).unwrap_err().to_string();
        assert!(err.contains("steps"), "{err}");
        assert!(err.contains("a data directory holds its steps"), "{err}");
    }

    /// The format the store records: this build's is read and shown; none (a store written
    /// before stores recorded it) is a note; one that does not read is a fault, the steps read
    /// as this build's; another format is not audited, naming it.
    #[test]
    fn the_stores_format_is_checked_before_its_steps() {
        let (dir, _config) = forty_steps_in_small_segments();
        let format_file = dir.path().join(FORMAT_FILE);
        let audit = super::audit(dir.path()).unwrap();
        assert_eq!(audit.format, Some(StoreFormat::this_build()));
        assert_eq!((audit.faults(), audit.notes()), (0, 0));

        fs::remove_file(&format_file).unwrap();
        let audit = super::audit(dir.path()).unwrap();
        assert_eq!(audit.format, None);
        assert_eq!(
            (audit.faults(), audit.notes(), audit.experts[0].steps),
            (0, 1, 40)
        );
        let finding = &audit.experts[0].findings[0];
        assert_eq!(finding.path, format_file);
        assert!(
            finding.what.contains("read as layout 1, step record 1"),
            "{finding:?}"
        );

        fs::write(&format_file, b"{\"layout\": 1, \"step_rec").unwrap();
        let before = snapshot(dir.path());
        let audit = super::audit(dir.path()).unwrap();
        assert_eq!(before, snapshot(dir.path()), "the audit wrote");
        assert_eq!((audit.faults(), audit.experts[0].steps), (1, 40));
        let [(None, what)] = &faults_of(&audit, &format_file)[..] else {
            panic!("{audit:?}")
        };
        assert!(what.contains("a server refuses to start"), "{what}");

        fs::write(
            &format_file,
            b"{\"layout\": 1, \"step_record\": 2, \"written_by\": \"mvsa-fusion-server 9.1.0\"}",
        )
        .unwrap();
        let err = super::audit(dir.path()).unwrap_err().to_string();
        assert!(err.contains("stored in layout 1, step record 2"), "{err}");
        assert!(
            err.contains("this build reads layout 1, step record 1 only"),
            "{err}"
        );
        assert_eq!(before.len(), snapshot(dir.path()).len());
    }

    /// More bytes after the newest segment's last step than a torn write leaves is a fault,
    /// saying what the next start does with them.
    #[test]
    fn a_newest_tail_longer_than_a_torn_write_is_a_fault() {
        let (dir, _config) = forty_steps_in_small_segments();
        let segs = segments(dir.path());
        let newest = &segs[segs.len() - 1].1;
        let stored = fs::read(newest).unwrap();
        let junk = vec![0x5a; store::TORN_WRITE_MAX_BYTES as usize + 1];
        fs::write(newest, [&stored[..], &junk].concat()).unwrap();
        let audit = super::audit(dir.path()).unwrap();
        let [(Some(at), what)] = &faults_of(&audit, newest)[..] else {
            panic!("{audit:?}")
        };
        assert_eq!(*at, stored.len() as u64);
        assert!(what.contains("more than a torn write leaves"), "{what}");
        assert!(what.contains("goes on in a new segment"), "{what}");
        fs::write(newest, &junk).unwrap();
        let audit = super::audit(dir.path()).unwrap();
        let [(Some(0), what)] = &faults_of(&audit, newest)[..] else {
            panic!("{audit:?}")
        };
        assert!(what.contains("a server refuses to start on it"), "{what}");
    }

    fn faults_of(audit: &Audit, path: &Path) -> Vec<(Option<u64>, String)> {
        audit.experts[0]
            .findings
            .iter()
            .filter(|f| f.severity == Severity::Fault && f.path == path)
            .map(|f| (f.at_byte, f.what.clone()))
            .collect()
    }

    #[test]
    fn each_fault_is_named_where_it_is_with_the_steps_it_costs() {
        let (dir, _config) = forty_steps_in_small_segments();
        let segs = segments(dir.path());
        assert!(segs.len() >= 7, "{segs:?}");
        // A bad byte in segment 1's second record.
        let (first1, ref seg1) = segs[1];
        let mut bytes = fs::read(seg1).unwrap();
        let second = 8 + u32::from_le_bytes(bytes[..4].try_into().unwrap()) as usize;
        bytes[second + 12] ^= 0x10;
        fs::write(seg1, &bytes).unwrap();
        // Segment 3 lost (a backup restored without it).
        let (first3, ref seg3) = segs[3];
        let (first4, ref seg4) = segs[4];
        fs::remove_file(seg3).unwrap();
        fs::remove_file(store::summary_path(seg3)).unwrap();
        // Junk after segment 5's last record.
        let seg5 = &segs[5].1;
        let len5 = fs::metadata(seg5).unwrap().len();
        fs::OpenOptions::new()
            .append(true)
            .open(seg5)
            .unwrap()
            .write_all(b"junk")
            .unwrap();
        // Segment 2's summary says one step fewer.
        let idx2 = store::summary_path(&segs[2].1);
        let mut summary: SegmentSummary =
            serde_json::from_slice(&fs::read(&idx2).unwrap()).unwrap();
        summary.count -= 1;
        fs::write(&idx2, serde_json::to_vec(&summary).unwrap()).unwrap();
        // A torn write at the newest's end, and a file that is not the store's.
        let newest = &segs[segs.len() - 1].1;
        let newest_len = fs::metadata(newest).unwrap().len();
        fs::OpenOptions::new()
            .append(true)
            .open(newest)
            .unwrap()
            .write_all(&[50, 0, 0])
            .unwrap();
        fs::write(dir.path().join("steps/sorter/notes.txt"), "hi").unwrap();
        let before = snapshot(dir.path());

        let audit = super::audit(dir.path()).unwrap();
        assert_eq!(before, snapshot(dir.path()), "the audit wrote");
        let e = &audit.experts[0];
        let f1 = faults_of(&audit, seg1);
        assert_eq!(f1.len(), 1, "{f1:?}");
        assert_eq!(f1[0].0, Some(second as u64));
        assert!(
            f1[0]
                .1
                .contains(&format!("1 step (seq {}) lost", first1 + 1)),
            "{f1:?}"
        );
        let f4 = faults_of(&audit, seg4);
        assert_eq!(f4.len(), 1, "{f4:?}");
        assert!(
            f4[0].1.starts_with(&format!(
                "{} steps (seqs {first3}..={}) before it are in no segment",
                first4 - first3,
                first4 - 1
            )),
            "{f4:?}"
        );
        let f5 = faults_of(&audit, seg5);
        assert_eq!(
            f5,
            vec![(
                Some(len5),
                "4 bytes after the last step that do not read".into()
            )]
        );
        let f2 = faults_of(&audit, &idx2);
        assert_eq!(f2.len(), 1, "{f2:?}");
        assert!(f2[0].1.contains("a start trusts the summary"), "{f2:?}");
        assert_eq!(audit.faults(), 4, "{audit:#?}");
        let notes: Vec<&Finding> = e
            .findings
            .iter()
            .filter(|f| f.severity == Severity::Note)
            .collect();
        assert_eq!(notes.len(), 3, "{notes:?}");
        // Grown, segment 5 no longer matches its summary: the next start scans it.
        assert!(notes.iter().any(|n| {
            n.path == store::summary_path(seg5)
                && n.what
                    .contains("the server's next start scans the segment instead")
        }));
        assert!(notes.iter().any(|n| n.path == *newest
            && n.at_byte == Some(newest_len)
            && n.what.contains("the server cuts them at its next start")));
        assert!(notes.iter().any(|n| n.path.ends_with("notes.txt")));
        assert_eq!(e.steps_lost, 1 + (first4 - first3));
        assert_eq!(e.steps, 40 - e.steps_lost);
    }

    /// Each expert's log is read on its own: a fault is named under its expert, a file beside
    /// the experts' folders under the first, and the other expert stays sound.
    #[test]
    fn findings_go_to_their_expert() {
        let dir = tempfile::tempdir().unwrap();
        let mut store = StepStore::open(StoreConfig::new(dir.path())).unwrap();
        for seq in 0..4 {
            for expert in ["robot_a", "robot_b"] {
                store
                    .append(&crate::store::tests::step(expert, seq))
                    .unwrap();
            }
        }
        drop(store);
        let seg = dir
            .path()
            .join("steps/robot_b/seg-00000000000000000000.log");
        let mut bytes = fs::read(&seg).unwrap();
        bytes[12] ^= 0x10;
        fs::write(&seg, &bytes).unwrap();
        fs::write(dir.path().join("steps/README"), "kept by hand").unwrap();
        let audit = super::audit(dir.path()).unwrap();
        let names: Vec<&str> = audit.experts.iter().map(|e| e.expert.as_str()).collect();
        assert_eq!(names, ["robot_a", "robot_b"]);
        let [a, b] = &audit.experts[..] else { panic!() };
        assert_eq!((a.steps, a.steps_lost), (4, 0));
        assert_eq!((b.steps, b.steps_lost), (3, 1));
        assert_eq!(
            a.findings.iter().map(|f| f.severity).collect::<Vec<_>>(),
            [Severity::Note],
            "{a:?}"
        );
        assert!(a.findings[0].path.ends_with("steps/README"));
        let [fault] = &b.findings[..] else {
            panic!("{b:?}")
        };
        assert_eq!((fault.severity, fault.at_byte), (Severity::Fault, Some(0)));
        assert!(fault.what.contains("1 step (seq 0) lost"), "{fault:?}");
    }

    /// The store as the server leaves it after a restart over a bad record inside its newest
    /// segment: the audit and the store agree on what is lost.
    #[test]
    fn the_audit_and_the_store_agree_on_a_bad_record() {
        let dir = tempfile::tempdir().unwrap();
        let config = StoreConfig::new(dir.path());
        let mut store = StepStore::open(config.clone()).unwrap();
        for seq in 0..5 {
            store
                .append(&crate::store::tests::step("sorter", seq))
                .unwrap();
        }
        drop(store);
        let seg = dir.path().join("steps/sorter/seg-00000000000000000000.log");
        let mut bytes = fs::read(&seg).unwrap();
        let second = 8 + u32::from_le_bytes(bytes[..4].try_into().unwrap()) as usize;
        bytes[second + 12] ^= 0x10;
        fs::write(&seg, &bytes).unwrap();
        let store = StepStore::open(config).unwrap();
        let audit = super::audit(dir.path()).unwrap();
        let e = &audit.experts[0];
        assert_eq!((e.steps, e.steps_lost), (store.len("sorter"), 1));
        assert_eq!(audit.faults(), 1);
    }
}
