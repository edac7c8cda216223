//! Command-line pieces shared by the subcommands: the planning pipeline's flags ([`pipeline`]),
//! one set for `plan`, `eval`, `serve` and `demo`.
//!
//! May use `crate::pipeline` and `crate::model` (the settings the flags give).

pub mod pipeline;
