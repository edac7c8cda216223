//! A track of one's own: a map_server map (YAML + PGM from slam_toolbox or Cartographer) and a goal
//! turned into a folder with everything the planner needs, by `rstp-server track new` (docs/tracks.md).
//!
//! * [`layout`] — where each artefact lies in a track folder, and `--track DIR` for `plan`,
//!   `serve`, `demo` and `eval`;
//! * [`profile`] — the quick, full (CPU-sized) and paper (GPU-sized) profiles: counts and steps;
//! * [`check`] — the checks of the map, the goal and the route before any long job;
//! * [`stamp`] — each step's inputs hashed into a stamp file, so that a rerun skips what is up to date;
//! * [`python`] — the Python side (`rstp_learn`: training, ONNX export, the reference sampler);
//! * [`build`] — the steps in their order;
//! * [`readme`] — the track's README with its figures and pictures.
//!
//! May use `crate::data`, `crate::eval`, `crate::pipeline` and `crate::model`.

pub mod build;
pub mod check;
pub mod layout;
pub mod profile;
pub mod python;
pub mod readme;
pub mod stamp;

pub use layout::Track;

/// Why a track could not be made or opened; every message says what to fix.
#[derive(Debug, thiserror::Error)]
pub enum TrackError {
    #[error("{0}")]
    Input(String),
    #[error("map {path}: {why}")]
    Map { path: String, why: String },
    #[error("goal {goal}: {why}")]
    Goal { goal: String, why: String },
    #[error("no route to the goal: {0}")]
    NoRoute(String),
    #[error("python: {0}")]
    Python(String),
    #[error("{path}: {why}")]
    Io { path: String, why: String },
    #[error("step {step}: {why}")]
    Step { step: String, why: String },
    #[error("track {path}: {why}")]
    Open { path: String, why: String },
}

impl TrackError {
    /// An I/O error on `path`.
    pub fn io(path: &std::path::Path, e: impl std::fmt::Display) -> Self {
        Self::Io { path: path.display().to_string(), why: e.to_string() }
    }

    /// A failed step.
    pub fn step(step: &str, e: impl std::fmt::Display) -> Self {
        Self::Step { step: step.to_string(), why: e.to_string() }
    }
}

/// `rstp-server track ...`.
#[derive(Debug, Clone, clap::Subcommand)]
pub enum TrackCommand {
    /// From a map_server map (YAML + PGM) and a goal to a served planner: the scene, the start
    /// sets, the demonstrations, StM and DyM trained and exported, the quality gate, an eval and
    /// the README, in tracks/NAME. A rerun skips what is done and up to date, and resumes training.
    New(build::NewArgs),
}

/// Runs a `track` subcommand; returns the text to print.
pub fn run_cli(cmd: &TrackCommand) -> Result<String, TrackError> {
    match cmd {
        TrackCommand::New(args) => {
            let outcome = build::run(args)?;
            let list = |v: &[String]| if v.is_empty() { "none".to_string() } else { v.join(", ") };
            Ok(format!(
                "track {} is ready: {}\n  steps run: {}\n  up to date, skipped: {}\n  use it: rstp-server demo --track {}",
                args.out.display(),
                Track::at(&args.out).readme().display(),
                list(&outcome.ran),
                list(&outcome.skipped),
                args.out.display()
            ))
        }
    }
}
