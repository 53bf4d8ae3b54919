//! The `mvsa` command's subcommands: the end-to-end demo, `record`, `get` (a z_get for MVSA's
//! queryables) and `health` (the containers' healthcheck).

pub mod demo;
pub mod get;
pub mod health;
pub mod record;
