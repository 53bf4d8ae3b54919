//! How every MVSA binary prints an error: one line, each cause named once.

/// `error` and its causes on one line, `outer: cause: cause`, leaving out a cause whose text
/// the line already holds: many messages embed their source (`cannot read X: No such file`)
/// and also expose it as `source()`, and printing the chain as is (anyhow's `{:#}`) named it
/// twice.
pub fn error_chain(error: &(dyn std::error::Error + 'static)) -> String {
    let mut line = error.to_string();
    let mut cause = error.source();
    while let Some(c) = cause {
        let text = c.to_string();
        if !line.contains(&text) {
            line.push_str(": ");
            line.push_str(&text);
        }
        cause = c.source();
    }
    line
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
}
