//! The `mvsa` command's subcommands: the end-to-end demo, `record`, `get` (a z_get for MVSA's
//! queryables), `health` (the containers' healthcheck) and `verify-store` (the offline check of
//! a step store).

pub mod demo;
pub mod get;
pub mod health;
pub mod record;
pub mod verify_store;

/// A `--seconds`-like flag: a positive, finite number of seconds that a `Duration` can hold
/// (`Duration::from_secs_f64` panics past about 1.8e19 s).
pub fn parse_seconds(text: &str) -> Result<f64, String> {
    let s: f64 = text
        .trim()
        .parse()
        .map_err(|_| format!("{text:?} is not a number of seconds"))?;
    if !(s.is_finite() && s > 0.0) {
        return Err(format!("must be a positive number of seconds, not {s}"));
    }
    std::time::Duration::try_from_secs_f64(s)
        .map(|_| s)
        .map_err(|_| format!("{s} s is longer than a duration can be"))
}
