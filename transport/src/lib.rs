//! Zenoh connection flags shared by every MVSA binary, spelled as zenoh's own tools spell them,
//! and the session configurations the project uses (routers, clients, long-lived services).

use std::path::PathBuf;

use zenoh::Config;

/// Why the Zenoh flags do not make a configuration.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("--config: cannot load zenoh configuration: {reason}: {}", .path.display())]
    File { path: PathBuf, reason: String },
    #[error(
        "--cfg {arg:?}: expected KEY:VALUE with VALUE in JSON5, e.g. --cfg 'scouting/multicast/enabled:false'"
    )]
    CfgSyntax { arg: String },
    #[error("{flag} {value}: {reason}")]
    Rejected {
        flag: &'static str,
        value: String,
        reason: String,
    },
}

/// The Zenoh session mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Mode {
    Peer,
    Client,
    Router,
}

impl Mode {
    fn as_str(self) -> &'static str {
        match self {
            Self::Peer => "peer",
            Self::Client => "client",
            Self::Router => "router",
        }
    }
}

/// The flags zenoh's example tools take, flattened into every MVSA binary.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct ZenohArgs {
    /// The Zenoh session mode [default: peer, or what --config says].
    #[arg(short = 'm', long = "mode", value_enum)]
    pub mode: Option<Mode>,
    /// Endpoints to connect to, e.g. `tcp/192.168.1.10:7447` (repeatable).
    #[arg(short = 'e', long = "connect", value_name = "ENDPOINT")]
    pub connect: Vec<String>,
    /// Endpoints to listen on, e.g. `tcp/0.0.0.0:7447` (repeatable).
    #[arg(short = 'l', long = "listen", value_name = "ENDPOINT")]
    pub listen: Vec<String>,
    /// Disable multicast scouting (containers and most factory networks have no multicast).
    #[arg(long = "no-multicast-scouting")]
    pub no_multicast_scouting: bool,
    /// A zenoh configuration file (JSON5); the other flags override it.
    #[arg(short = 'c', long = "config", value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Any zenoh configuration key, as KEY:VALUE with VALUE in JSON5 (repeatable).
    #[arg(long = "cfg", value_name = "KEY:VALUE")]
    pub cfg: Vec<String>,
}

impl ZenohArgs {
    /// Flags for a client of the given endpoints with multicast scouting off.
    pub fn client_of(endpoints: &[String]) -> Self {
        Self {
            mode: Some(Mode::Client),
            connect: endpoints.to_vec(),
            no_multicast_scouting: true,
            ..Self::default()
        }
    }

    /// The zenoh configuration these flags describe, validated key by key.
    pub fn to_config(&self) -> Result<Config, ConfigError> {
        let mut config = match &self.config {
            Some(path) => Config::from_file(path).map_err(|e| ConfigError::File {
                path: path.clone(),
                reason: e.to_string(),
            })?,
            None => Config::default(),
        };
        if let Some(mode) = self.mode {
            insert(&mut config, "--mode", "mode", &json_string(mode.as_str()))?;
        }
        if !self.connect.is_empty() {
            insert(
                &mut config,
                "--connect",
                "connect/endpoints",
                &json_list(&self.connect),
            )?;
        }
        if !self.listen.is_empty() {
            insert(
                &mut config,
                "--listen",
                "listen/endpoints",
                &json_list(&self.listen),
            )?;
        }
        if self.no_multicast_scouting {
            insert(
                &mut config,
                "--no-multicast-scouting",
                "scouting/multicast/enabled",
                "false",
            )?;
        }
        for arg in &self.cfg {
            let (key, value) = arg
                .split_once(':')
                .filter(|(k, v)| !k.is_empty() && !v.is_empty())
                .ok_or_else(|| ConfigError::CfgSyntax { arg: arg.clone() })?;
            insert(&mut config, "--cfg", key, value)?;
        }
        Ok(config)
    }
}

/// Makes a client or peer keep trying its endpoints instead of failing when none answers at
/// start, so a service may start before its router and outlive router restarts.
pub fn keep_retrying(config: &mut Config) -> Result<(), ConfigError> {
    insert(
        config,
        "(service defaults)",
        "connect/exit_on_failure",
        "false",
    )?;
    insert(config, "(service defaults)", "connect/timeout_ms", "0")
}

/// A router listening on `listen`, multicast scouting off: what tests and the demo run in-process.
pub fn router_config(listen: &[String]) -> Result<Config, ConfigError> {
    ZenohArgs {
        mode: Some(Mode::Router),
        listen: listen.to_vec(),
        no_multicast_scouting: true,
        ..ZenohArgs::default()
    }
    .to_config()
}

fn insert(
    config: &mut Config,
    flag: &'static str,
    key: &str,
    value: &str,
) -> Result<(), ConfigError> {
    config
        .insert_json5(key, value)
        .map_err(|e| ConfigError::Rejected {
            flag,
            value: format!("{key}:{value}"),
            reason: config_reason(&e.to_string()),
        })
}

/// The message inside zenoh's configuration errors, which print as Rust debug output
/// (`Json5Err(Message { msg: "unknown variant ...", location: ... })`, `Str("unknown key")`).
fn config_reason(text: &str) -> String {
    let inner = if let Some((_, msg)) = text.split_once("msg: \"") {
        msg.split_once("\", location:").map_or(msg, |(m, _)| m)
    } else if let Some(s) = text.strip_prefix("Str(\"") {
        s.split_once("\")").map_or(s, |(m, _)| m)
    } else {
        text
    };
    inner.replace("\\\"", "\"").replace("\\\\", "\\")
}

fn json_string(s: &str) -> String {
    serde_json::Value::String(s.to_owned()).to_string()
}

fn json_list(items: &[String]) -> String {
    serde_json::Value::Array(
        items
            .iter()
            .cloned()
            .map(serde_json::Value::String)
            .collect(),
    )
    .to_string()
}

#[cfg(test)]
mod tests {
    use clap::Parser;

    use super::*;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        zenoh: ZenohArgs,
    }

    fn parse(args: &[&str]) -> ZenohArgs {
        Cli::try_parse_from(std::iter::once("bin").chain(args.iter().copied()))
            .unwrap()
            .zenoh
    }

    #[test]
    fn flags_spelled_like_zenoh_tools() {
        let args = parse(&[
            "-m",
            "client",
            "-e",
            "tcp/127.0.0.1:7447",
            "--connect",
            "tcp/127.0.0.1:7448",
            "-l",
            "tcp/127.0.0.1:0",
            "--no-multicast-scouting",
            "--cfg",
            "scouting/gossip/enabled:false",
        ]);
        let config = args.to_config().unwrap();
        assert_eq!(config.get_json("mode").unwrap(), "\"client\"");
        assert_eq!(
            config.get_json("connect/endpoints").unwrap(),
            r#"["tcp/127.0.0.1:7447","tcp/127.0.0.1:7448"]"#
        );
        assert_eq!(
            config.get_json("scouting/multicast/enabled").unwrap(),
            "false"
        );
        assert_eq!(config.get_json("scouting/gossip/enabled").unwrap(), "false");
    }

    #[test]
    fn bad_values_name_the_flag() {
        let err = parse(&["-e", "nonsense"])
            .to_config()
            .unwrap_err()
            .to_string();
        assert!(err.starts_with("--connect"), "{err}");
        let err = parse(&["--cfg", "novalue"])
            .to_config()
            .unwrap_err()
            .to_string();
        assert!(err.starts_with("--cfg \"novalue\""), "{err}");
        let err = parse(&["--cfg", "no/such/key:1"])
            .to_config()
            .unwrap_err()
            .to_string();
        assert!(err.starts_with("--cfg"), "{err}");
        // zenoh's message, not its debug output (`Str("unknown key")`, `Json5Err(Message ...`).
        assert!(err.contains(": unknown key"), "{err}");
        let err = parse(&["--cfg", "mode:\"bogus\""])
            .to_config()
            .unwrap_err()
            .to_string();
        assert!(
            err.contains(": unknown variant `bogus`, expected one of `router`, `peer`, `client`")
                && !err.contains("Json5Err"),
            "{err}"
        );
        let err = parse(&["-c", "/nonexistent.json5"])
            .to_config()
            .unwrap_err()
            .to_string();
        assert!(
            err.starts_with("--config") && err.ends_with("/nonexistent.json5"),
            "{err}"
        );
        assert!(Cli::try_parse_from(["bin", "-m", "bogus"]).is_err());
    }

    #[test]
    fn router_and_service_configs() {
        let mut config = router_config(&["tcp/127.0.0.1:0".into()]).unwrap();
        assert_eq!(config.get_json("mode").unwrap(), "\"router\"");
        keep_retrying(&mut config).unwrap();
        assert_eq!(config.get_json("connect/exit_on_failure").unwrap(), "false");
    }
}
