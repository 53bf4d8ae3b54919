//! `mvsa verify-store`: the offline check of a fusion server's step store
//! ([`mvsa_fusion_server::audit`]). It only reads, so it can run on a restored backup before a
//! server starts on it, or beside a running server. Exit 0 when nothing is lost or hidden, 1
//! when a fault was found, 2 when there is no store to read or one of a format this build
//! does not read.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use mvsa_fusion_server::audit::{self, Audit, Severity};

/// Flags of `mvsa verify-store`.
#[derive(Debug, Clone, clap::Args)]
pub struct VerifyStoreArgs {
    /// The fusion server's data directory (its `--data-dir`).
    #[arg(long, value_name = "DIR")]
    pub data_dir: PathBuf,
    /// Print the whole audit as JSON instead of text.
    #[arg(long)]
    pub json: bool,
}

/// Audits the store and prints what it found; `Ok(true)` when it found no fault.
pub fn run(args: &VerifyStoreArgs) -> Result<bool> {
    let audit = audit::audit(&args.data_dir)
        .with_context(|| format!("cannot check a step store in {}", args.data_dir.display()))?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&audit)?);
    } else {
        print!("{}", render(&audit));
    }
    Ok(audit.faults() == 0)
}

/// `path` as the text shows it: inside the data directory, relative to it.
fn short<'a>(path: &'a Path, dir: &Path) -> std::borrow::Cow<'a, str> {
    path.strip_prefix(dir).unwrap_or(path).to_string_lossy()
}

/// The audit as text: a line per expert, one per finding, a verdict.
pub fn render(audit: &Audit) -> String {
    let mut out = String::new();
    let _ = write!(out, "step store {}", audit.dir.display());
    if let Some(format) = &audit.format {
        let _ = write!(out, " ({format})");
    }
    if let Some(holder) = &audit.in_use_by {
        let _ = write!(
            out,
            " (open in a server, {holder}: its newest segments may be mid-write)"
        );
    }
    out.push('\n');
    for e in &audit.experts {
        if !e.expert.is_empty() {
            let _ = write!(
                out,
                "{}: {} segments, {} bytes, {} steps",
                e.expert, e.segments, e.bytes, e.steps
            );
            if let (Some(a), Some(b)) = (e.first_seq, e.last_seq) {
                let _ = write!(out, ", seqs {a}..={b}");
            }
            if let (Some(a), Some(b)) = (e.first_time_ns, e.last_time_ns) {
                let _ = write!(out, ", over {:.1} s", (b - a) as f64 / 1e9);
            }
            if e.steps_lost > 0 {
                let _ = write!(out, ", {} lost", e.steps_lost);
            }
            out.push('\n');
        }
        for f in &e.findings {
            let label = match f.severity {
                Severity::Fault => "FAULT",
                Severity::Note => "note ",
            };
            let _ = write!(out, "  {label} {}", short(&f.path, &audit.dir));
            if let Some(at) = f.at_byte {
                let _ = write!(out, " at byte {at}");
            }
            let _ = writeln!(out, ": {}", f.what);
        }
    }
    let (faults, notes) = (audit.faults(), audit.notes());
    let _ = writeln!(
        out,
        "{}: {faults} fault{}, {notes} note{}",
        if faults == 0 { "sound" } else { "NOT SOUND" },
        if faults == 1 { "" } else { "s" },
        if notes == 1 { "" } else { "s" },
    );
    out
}
