//! # rstp-server — the planning side of rstp
//!
//! The folders follow the paper and the deployment (ARCHITECTURE.md maps the paper's sections
//! and equations to modules):
//! * [`model`] — the learned model: energy bundles, composition, DDIM, the sampler's guidance;
//! * [`pipeline`] — one planning request: the stages around the sampler, the safety filter,
//!   the fallbacks, the report and `plan --explain`;
//! * [`classical`] — reference paths, Reeds–Shepp, Hybrid A*, the baselines, the planner interface;
//! * [`mpc`] — the data-generating MPC of eq. (mpc);
//! * [`data`] — demonstrations, start sets, scene checks;
//! * [`eval`] — the paper's tables and the quality gate;
//! * [`service`] — the MQTT planning service and the one-process demo;
//! * [`cli`] — the command-line flags the subcommands share;
//! * [`track`] — a track of one's own: from a SLAM map and a goal to served models (`track new`).

pub mod model;
pub mod pipeline;
pub mod classical;
pub mod mpc;
pub mod data;
pub mod eval;
pub mod service;
pub mod cli;
pub mod track;
pub mod record;
pub mod render;
