//! How every MVSA binary prints an error: one line, each cause named once.

/// `error` and its causes on one line, `outer: cause: cause`, leaving out a cause whose text
/// the line already holds: many messages embed their source (`cannot read X: No such file`)
/// and also expose it as `source()`, and printing the chain as is (anyhow's `{:#}`) named it
/// twice.
///
/// The Rust source locations some dependencies append to their messages (zenoh's
/// `... at /root/.cargo/registry/src/.../orchestrator.rs:447.`) are left out: they name the
/// library's code, not the user's problem (`RUST_LOG` logs keep them).
pub fn error_chain(error: &(dyn std::error::Error + 'static)) -> String {
    let mut line = without_source_locations(&error.to_string());
    let mut cause = error.source();
    while let Some(c) = cause {
        let text = without_source_locations(&c.to_string());
        if !line.contains(&text) {
            line.push_str(": ");
            line.push_str(&text);
        }
        cause = c.source();
    }
    line
}

/// `text` without its ` at FILE.rs:LINE` source locations (and the period after one).
fn without_source_locations(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    let mut rest = text;
    while let Some(i) = rest.find(" at ") {
        let after = &rest[i + 4..];
        match source_location_len(after) {
            Some(n) => {
                out.push_str(rest[..i].trim_end());
                rest = &after[n..];
            }
            None => {
                out.push_str(&rest[..i + 4]);
                rest = after;
            }
        }
    }
    out.push_str(rest);
    out
}

/// The length of the `FILE.rs:LINE` (and a period after it) that `text` starts with, if it
/// does: a path with no whitespace, `.rs:`, digits.
fn source_location_len(text: &str) -> Option<usize> {
    let token = &text[..text.find(char::is_whitespace).unwrap_or(text.len())];
    let rs = token.find(".rs:")?;
    let digits = token[rs + 4..]
        .bytes()
        .take_while(u8::is_ascii_digit)
        .count();
    if rs == 0 || digits == 0 {
        return None;
    }
    let end = rs + 4 + digits;
    Some(end + usize::from(token[end..].starts_with('.')))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, thiserror::Error)]
    enum Outer {
        #[error("cannot read x: {source}")]
        Embeds { source: std::io::Error },
        #[error("cannot read y")]
        Names {
            #[source]
            source: std::io::Error,
        },
    }

    #[test]
    fn each_cause_is_named_once() {
        let io = || std::io::Error::new(std::io::ErrorKind::NotFound, "no such file");
        let embeds = Outer::Embeds { source: io() };
        assert_eq!(error_chain(&embeds), "cannot read x: no such file");
        let names = Outer::Names { source: io() };
        assert_eq!(error_chain(&names), "cannot read y: no such file");
    }

    #[test]
    fn dependencies_source_locations_are_left_out() {
        for (text, shown) in [
            (
                "Unable to connect to any of [Single(tcp/127.0.0.1:1)]!  at /root/.cargo/registry/src/index.crates.io-1949cf8c6b5b557f/zenoh-1.10.2/src/net/runtime/orchestrator.rs:447.",
                "Unable to connect to any of [Single(tcp/127.0.0.1:1)]!",
            ),
            (
                "cannot load zenoh configuration: Unsupported file type at /r/zenoh-config-1.10.2/src/lib.rs:1504.: /etc/passwd",
                "cannot load zenoh configuration: Unsupported file type: /etc/passwd",
            ),
            ("a at b at x.rs:1. c at y.rs:22", "a at b c"),
            // Not locations: kept as they are.
            ("stopped at step 3", "stopped at step 3"),
            ("look at main.rs: it is fine", "look at main.rs: it is fine"),
            ("at .rs:5", "at .rs:5"),
        ] {
            let e = std::io::Error::other(text);
            assert_eq!(error_chain(&e), shown, "{text}");
        }
    }
}
