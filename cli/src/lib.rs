//! The `mvsa` command's subcommands: the end-to-end demo, `record`, and `get` (a z_get for
//! MVSA's queryables).

pub mod demo;
pub mod get;
pub mod record;
