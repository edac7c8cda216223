//! `rstp-server plan`: one planning request of RSTP (paper §III), from a start pose to the scene's
//! goal: the planner, the request's settings, its result and its report.
//!
//! [`RstpPlanner`] loads the model bundles once (`energy::EnergyModel::load`). Per request it
//! builds the composition of eq. (compose) ([`RstpPlanner::composition`]): the base model (StM,
//! bundle `stm`) gives the one shared unconditional prediction, and every moving obstacle of the
//! scene adds one conditional term of the obstacle model (DyM, bundle `dym`), conditioned on the
//! obstacle's constant-velocity prediction from its state at `t0` (`MovingBox::pose_at(t0)`,
//! `velocity_at(t0)`, then `Sampler::condition`). The rest of the request is the pipeline
//! ([`super::runner`]): batches of 8 candidates from the 8-step DDIM sampler (start and goal
//! inpainted, batch `k` from the noise seed `seed + k`), the stages of [`super::stages`] around
//! the paper's safety filter (Algorithm 1, [`super::safety_filter`]), and the fallbacks of
//! [`super::fallback`]. Which stages run is [`PlanSettings`]'s (docs/pipeline.md); with every
//! stage off and the filter on it is the paper's pipeline, with the filter off (RSTP-NSF) the
//! first candidate of the first batch is taken as it is.
//!
//! **Weights.** [`Weights::base`] is `nu_base` and [`Weights::obstacle`] the `nu_i` of every
//! obstacle term. Default 1 and 0.3 (the paper's best weight with StM as the base, Table III;
//! [`Weights::default`]). As in `scripts/rstp_learn/compose.py` `composed_eps`, the base
//! weight enters only the `sum` rule (`eps = nu_base eps_u + sum_i nu_i eps_i`); the `shared` rule of
//! the paper (`eps = eps_u + sum_i nu_i (eps_i - eps_u)`) and `per_model` have no base weight, so a
//! base weight other than 1 with them is refused rather than ignored. The paper's Table III settings
//! (conditional weights 0.8 / 2.5 / 5 / 8 with unconditional weight 5) are e.g.
//! `--rule sum --weights 5,0.8`.
//!
//! **Times.** The trajectory's times start at 0 (`Trajectory::from_states` via
//! `safety_filter::to_trajectory`): point `j` is at scene time `t0 + j dt`. That is the form
//! `rstp-onboard track` reads.
//!
//! **Input checks.** The start must be finite, inside the scene's bounds, clear of the static map
//! and clear of the moving boxes at `t0`; `t0` and the weights must be finite. Violations are
//! [`PlanError::BadStart`] / [`PlanError::BadInput`] and nothing is sampled.

use std::path::{Path, PathBuf};

use rstp_proto::geometry::Obstacles;
use rstp_proto::picture::{Picture, PictureError, TrajStyle};
use rstp_proto::trajectory::TrajectoryError;
use rstp_proto::{Pose, Scene, Trajectory};
use serde::Serialize;

use crate::model::compose::{Composition, ModelId, ModelSet, Rule};
use crate::model::ddim::{DdimConfig, DdimError, ObstacleState, Sampler};
use crate::model::energy::{EnergyError, EnergyModel, LoadOptions};
use super::candidate::{BatchTrace, Stage};
use crate::pipeline::safety_filter::{CandidateCosts, SafetyFilterSettings};

/// Bundle name of the static unconditional model (StM).
pub const BASE_BUNDLE: &str = "stm";
/// Bundle name of the obstacle-conditioned model (DyM).
pub const OBSTACLE_BUNDLE: &str = "dym";
/// The default models folder (relative to the working directory).
pub const DEFAULT_MODELS_DIR: &str = "models";

/// How trained bundles are produced (appended to "model not found" errors).
pub const HOW_TO_MAKE_MODELS: &str = "train the models with `bash scripts/train-models.sh`, then export them with \
`.venv/bin/python -m rstp_learn.export --checkpoint out/runs/stm --out models/stm` \
(and likewise `out/runs/dym` -> `models/dym`), or pass --models DIR / --base PATH / --obstacle-model PATH";

/// Errors of planning. Model files are refused with the loader's message.
#[derive(Debug, thiserror::Error)]
pub enum PlanError {
    #[error("{what} model bundle not found: looked for {}; {HOW_TO_MAKE_MODELS}", looked.join(" and "))]
    ModelMissing { what: String, looked: Vec<String> },
    #[error("models folder {0} does not exist; {HOW_TO_MAKE_MODELS}")]
    ModelsDirMissing(String),
    #[error("scene {scene} has {count} moving obstacle(s) but no obstacle-conditioned model (DyM): looked for {}; {HOW_TO_MAKE_MODELS}", looked.join(" and "))]
    NoObstacleModel {
        scene: String,
        count: usize,
        looked: Vec<String>,
    },
    #[error("{path}: {what}")]
    WrongModel { path: String, what: String },
    #[error(transparent)]
    Model(#[from] EnergyError),
    #[error(transparent)]
    Sampler(#[from] DdimError),
    #[error("start pose {start}: {why}")]
    BadStart { start: String, why: String },
    #[error("{0}")]
    BadInput(String),
    #[error("scene {scene}: {what}")]
    Scene { scene: String, what: String },
    #[error("chosen trajectory: {0}")]
    Trajectory(#[from] TrajectoryError),
    #[error(transparent)]
    Picture(#[from] PictureError),
}

/// Where the two bundles are.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ModelPaths {
    /// The base (unconditional) bundle's manifest or ONNX file.
    pub base: PathBuf,
    /// The obstacle-conditioned bundle, if there is one.
    pub obstacle: Option<PathBuf>,
    /// Where the obstacle model was looked for (for the error when a scene needs it).
    pub obstacle_looked: Vec<String>,
}

/// `DIR/NAME.manifest.json` and `DIR/NAME/NAME.manifest.json` (the layout of
/// `rstp_learn.export --out models/NAME`).
fn bundle_candidates(dir: &Path, name: &str) -> [PathBuf; 2] {
    [
        dir.join(format!("{name}.manifest.json")),
        dir.join(name).join(format!("{name}.manifest.json")),
    ]
}

/// An explicit bundle path: it (or, for an `.onnx` / folder, its manifest) must exist.
fn explicit(path: &Path, what: &str) -> Result<PathBuf, PlanError> {
    let manifest = crate::model::energy::manifest_path_for(path).unwrap_or_else(|_| path.to_path_buf());
    if !path.exists() || (!path.is_dir() && !manifest.exists()) {
        return Err(PlanError::ModelMissing {
            what: what.into(),
            looked: vec![manifest.display().to_string()],
        });
    }
    Ok(path.to_path_buf())
}

/// Resolves the bundles: explicit paths win; otherwise `stm` (required) and `dym` (optional) in
/// `models_dir`, as `NAME.manifest.json` or `NAME/NAME.manifest.json`.
pub fn resolve_models(
    models_dir: &Path,
    base: Option<&Path>,
    obstacle: Option<&Path>,
) -> Result<ModelPaths, PlanError> {
    let need_dir = base.is_none() || obstacle.is_none();
    let dir_exists = models_dir.is_dir();
    let base = match base {
        Some(p) => explicit(p, "base (StM)")?,
        None => {
            if !dir_exists {
                return Err(PlanError::ModelsDirMissing(
                    models_dir.display().to_string(),
                ));
            }
            let c = bundle_candidates(models_dir, BASE_BUNDLE);
            c.iter()
                .find(|p| p.is_file())
                .cloned()
                .ok_or_else(|| PlanError::ModelMissing {
                    what: "base (StM)".into(),
                    looked: c.iter().map(|p| p.display().to_string()).collect(),
                })?
        }
    };
    let (obstacle, obstacle_looked) = match obstacle {
        Some(p) => (
            Some(explicit(p, "obstacle (DyM)")?),
            vec![p.display().to_string()],
        ),
        None => {
            let c = bundle_candidates(models_dir, OBSTACLE_BUNDLE);
            let looked = c.iter().map(|p| p.display().to_string()).collect();
            (
                if need_dir && dir_exists {
                    c.iter().find(|p| p.is_file()).cloned()
                } else {
                    None
                },
                looked,
            )
        }
    };
    Ok(ModelPaths {
        base,
        obstacle,
        obstacle_looked,
    })
}

/// The composition weights nu (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Weights {
    /// nu_base: used by the `sum` rule only. Default 1.
    pub base: f32,
    /// nu_i of every obstacle term. Default 0.3 ([`Weights::default`]).
    pub obstacle: f32,
}

/// [`Weights::default`] as `W_BASE,W_OBS` (the command lines' default).
pub const DEFAULT_WEIGHTS: &str = "1,0.3";

impl Default for Weights {
    /// nu_base 1 and nu_i 0.3: the paper's best setting with the static model's unconditional as
    /// the base (Table III: 0 % F.Rate at 0.3 in CS_1, 0.2 in CS_2). With the shared rule,
    /// `eps = 0.7 eps_StM + 0.3 eps_DyM(O)`: StM keeps the map, DyM adds the obstacle; nu_i = 1
    /// would be DyM's prediction alone.
    fn default() -> Self {
        Self {
            base: 1.0,
            obstacle: 0.3,
        }
    }
}

impl Weights {
    /// Refuses weights that are not finite, negative (the paper's nu_i >= 0) or larger than the
    /// wire protocol accepts, and a base weight other than 1 under a rule that has none.
    pub fn check(&self, rule: Rule) -> Result<(), String> {
        let max = rstp_proto::wire::MAX_COMPOSITION_WEIGHT as f32;
        for (what, w) in [("base", self.base), ("obstacle", self.obstacle)] {
            if !(w.is_finite() && (0.0..=max).contains(&w)) {
                return Err(format!("{what} weight must be a finite number in 0 ..= {max}, got {w}"));
            }
        }
        if rule != Rule::Sum && self.base != 1.0 {
            return Err(format!(
                "base weight {} has no effect under rule {} (eps = eps_u + sum nu_i (eps_i - eps_u) has none); \
                 use --rule sum for a weighted base, or base weight 1",
                self.base,
                rule_name(rule)
            ));
        }
        Ok(())
    }
}

impl std::str::FromStr for Weights {
    type Err = String;
    /// `"W_BASE,W_OBS"`.
    fn from_str(s: &str) -> Result<Self, String> {
        let parts: Vec<&str> = s.split(',').map(str::trim).collect();
        let [b, o] = parts.as_slice() else {
            return Err(format!(
                "weights must be W_BASE,W_OBS (two numbers), got {s:?}"
            ));
        };
        let num = |v: &str| -> Result<f32, String> {
            let x: f32 = v
                .parse()
                .map_err(|e| format!("weight {v:?} in {s:?} is not a number: {e}"))?;
            if x.is_finite() {
                Ok(x)
            } else {
                Err(format!("weight {v:?} in {s:?} is not finite"))
            }
        };
        Ok(Self {
            base: num(b)?,
            obstacle: num(o)?,
        })
    }
}

/// Settings of one planning request.
#[derive(Debug, Clone, PartialEq)]
pub struct PlanSettings {
    /// Scene time of the start (s); obstacles are predicted from their state at `t0`. Default 0.
    pub t0: f64,
    /// Seed of batch 0's noise; batch k uses `seed + k`. Default 0.
    pub seed: u64,
    pub rule: Rule,
    pub weights: Weights,
    /// DDIM steps and candidates per batch (default 8 and 8).
    pub ddim: DdimConfig,
    /// The safety filter; `None`: `SafetyFilterSettings::rstp(scene vehicle)` with its `dt` set to
    /// the models' `dt`. Set `enabled = false` for RSTP-NSF.
    pub filter: Option<SafetyFilterSettings>,
    /// RSTP-NSF: take the first candidate (overrides `filter.enabled`).
    pub no_filter: bool,
    /// Smoothing passes over each candidate before the filter ([`crate::pipeline::smoothing`]; ours).
    /// Default [`crate::pipeline::smoothing::DEFAULT_PASSES`]; 0 = the paper's pipeline.
    pub smoothing: usize,
    /// Clearance repair of each smoothed candidate before the filter ([`crate::pipeline::repair`]; ours).
    /// `iterations = 0`: off (the paper's pipeline).
    pub repair: crate::pipeline::repair::RepairSettings,
    /// Goal-settling radius (m) of each repaired candidate before the filter ([`crate::pipeline::settle`];
    /// ours). Default [`crate::pipeline::settle::DEFAULT_RADIUS`]; 0 = the paper's pipeline.
    pub settle: f64,
    /// Kinematic fit of each settled candidate before the filter ([`crate::pipeline::kinematic_fit`]; ours):
    /// the nearest trajectory the car can drive. `enabled = false`: the paper's pipeline.
    pub fit: crate::pipeline::kinematic_fit::FitSettings,
    /// Retiming of the samples and fits that meet a moving box, in a batch without an acceptable
    /// candidate ([`crate::pipeline::retime`]; ours): the same path with a speed profile that lets the box
    /// pass. `enabled = false`: not retimed.
    pub retime: crate::pipeline::retime::RetimeSettings,
    /// Start splice of the samples and fits in a batch without an acceptable candidate
    /// ([`crate::pipeline::splice`]; ours): a drivable start manoeuvre from Hybrid A* joined onto the
    /// candidate's path. `enabled = false`: not spliced.
    pub splice: crate::pipeline::splice::SpliceSettings,
    /// Clearance guidance of the sampler's x0 predictions ([`crate::model::guidance`]; ours).
    /// `push.iterations = 0`: off (the paper's sampler).
    pub guidance: crate::model::guidance::GuidanceSettings,
    /// Escape of a car standing in a moving box's way, where every batch was rejected
    /// ([`crate::pipeline::escape`]; ours): a drive to a refuge no box reaches, then the plan from there.
    /// `enabled = false`: the car stops.
    pub escape: crate::pipeline::escape::EscapeSettings,
    /// Waiting at the start where every batch was rejected and no box reaches the standing car
    /// ([`crate::pipeline::wait`]; ours): the plan from the start a little later, after standing there.
    /// `enabled = false`: the car stops.
    pub wait: crate::pipeline::wait::WaitSettings,
    /// The obstacle-conditioned terms of the composition, one DyM term per box (the paper's
    /// composition). `false`: the base model alone samples, and the boxes enter through the
    /// guidance, the stages after the sampler and the filter; each DDIM step then costs one
    /// model call of 8 rows however many boxes there are, instead of 8 x (1 + boxes). Default true.
    pub obstacle_terms: bool,
    /// At most this many DyM terms (`serve`/`plan`/`eval --dym-terms N`): the boxes that come
    /// nearest the straight line from the start to the goal within the models' horizon
    /// ([`relevant_obstacles`]); the others enter only through the guidance, the stages after
    /// the sampler and the filter. Each term costs one more model call per DDIM step. `None`
    /// (default): one term per box, the paper's composition.
    pub max_obstacle_terms: Option<usize>,
    /// The trajectory the car drives, timed from the request's start (`t = 0` at the start
    /// pose), where it failed its confirmation (`serve`, [`crate::service::confirm`]): the first
    /// batch gets it, resampled every `dt` over the models' horizon, as one more candidate
    /// (`Stage::Previous`) beside the samples and fits, so the filter may keep it and a
    /// rejected batch retimes and splices it like them (a warm start: the car's own path,
    /// slowed down to let a box pass, often does). None (default): no such candidate.
    pub previous: Option<rstp_proto::Trajectory>,
    /// The route warm start of one batch ([`crate::pipeline::route`]; ours, off by default).
    pub route: crate::pipeline::route::RouteSettings,
    /// The tracking compensation of a rejected batch's candidates ([`crate::pipeline::compensate`];
    /// ours, off by default).
    pub compensate: crate::pipeline::compensate::CompensateSettings,
    /// `N_retry`, the batches drawn at most (overrides the filter's `n_retry`); `None`: the
    /// filter's ([`crate::pipeline::safety_filter::DEFAULT_N_RETRY`] by default).
    pub batches: Option<usize>,
    /// The tracking check's noisy runs (overrides the filter's `tracking_noisy_runs`); `None`: the
    /// filter's ([`crate::pipeline::safety_filter::RSTP_TRACKING_NOISY_RUNS`] by default).
    pub noisy_runs: Option<usize>,
    /// Wall-clock budget of one planning call, a hard one: the composition keeps only the DyM
    /// terms whose first batch the sampler expects to finish in time
    /// ([`crate::pipeline::runner::BATCH_SHARE`]); no batch is started that the last one's time
    /// says would end after it; sampling stops before the next DDIM step once it has passed
    /// (an unfinished batch has no candidates); the expansions derive nothing more, no fallback
    /// is tried, and the request ends with the first acceptable plan found, or stop with that
    /// reason. The server sets it (`serve --budget-ms`, default
    /// [`crate::service::serve::DEFAULT_BUDGET_MS`]); `plan` and `eval` take `--budget-ms` to
    /// do as it does. `None` (default): no budget, so the results do not depend on the
    /// machine's speed.
    pub budget: Option<std::time::Duration>,
}

impl Default for PlanSettings {
    fn default() -> Self {
        Self {
            t0: 0.0,
            seed: 0,
            rule: Rule::Shared,
            weights: Weights::default(),
            ddim: DdimConfig::default(),
            filter: None,
            no_filter: false,
            smoothing: crate::pipeline::smoothing::DEFAULT_PASSES,
            repair: crate::pipeline::repair::RepairSettings::default(),
            settle: crate::pipeline::settle::DEFAULT_RADIUS,
            fit: crate::pipeline::kinematic_fit::FitSettings::default(),
            retime: crate::pipeline::retime::RetimeSettings::default(),
            splice: crate::pipeline::splice::SpliceSettings::default(),
            guidance: crate::model::guidance::GuidanceSettings::default(),
            escape: crate::pipeline::escape::EscapeSettings::default(),
            wait: crate::pipeline::wait::WaitSettings::default(),
            obstacle_terms: true,
            max_obstacle_terms: None,
            previous: None,
            route: crate::pipeline::route::RouteSettings::default(),
            compensate: crate::pipeline::compensate::CompensateSettings::default(),
            batches: None,
            noisy_runs: None,
            budget: None,
        }
    }
}

impl PlanSettings {
    /// The safety-filter settings a request runs with: `filter`, or else the planner's default
    /// ([`SafetyFilterSettings::rstp`]) at the models' time step `dt`; disabled for `no_filter`;
    /// `batches` as its `n_retry` and `noisy_runs` as its `tracking_noisy_runs` when set.
    pub fn filter_settings(&self, vehicle: &rstp_proto::Vehicle, dt: f64) -> SafetyFilterSettings {
        let mut f = match &self.filter {
            Some(f) => f.clone(),
            None => SafetyFilterSettings { dt, ..SafetyFilterSettings::rstp(vehicle) },
        };
        if self.no_filter {
            f.enabled = false;
        }
        if let Some(n) = self.batches {
            f.n_retry = n;
        }
        if let Some(n) = self.noisy_runs {
            f.tracking_noisy_runs = n;
        }
        f
    }
}

/// "ok": a trajectory was chosen; "stop": every batch was rejected, the plan is empty (the wire's
/// status of a plan message).
pub use rstp_proto::wire::PlanStatus;

/// Timing breakdown (ms).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct TimingMs {
    /// DDIM sampling of every batch drawn (ONNX Runtime calls, the step arithmetic and the
    /// clearance guidance).
    pub inference: f64,
    /// Everything of the batches but the sampling: the refine and expand stages, the safety
    /// filter's evaluation (cost terms, clearances, decision) and the tracking check.
    pub filter: f64,
    /// The whole request (conditions, sampling, filter, fallbacks, trajectory).
    pub total: f64,
    /// Per stage (wall time; a stage's parallel work counted once).
    pub stages: StageMs,
}

/// Wall time per stage (ms), [`Stage`] by [`Stage`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct StageMs {
    pub sample: f64,
    pub smoothing: f64,
    pub repair: f64,
    pub settle: f64,
    pub fit: f64,
    pub filter: f64,
    pub tracking: f64,
    pub retime: f64,
    pub compensate: f64,
    pub splice: f64,
    /// The route guide's search (`crate::pipeline::route`; its warm-started batch counts as sampling).
    pub route: f64,
    pub escape: f64,
    pub wait: f64,
}

impl StageMs {
    fn slot(&mut self, stage: Stage) -> &mut f64 {
        match stage {
            Stage::Sample => &mut self.sample,
            Stage::Smoothing => &mut self.smoothing,
            Stage::Repair => &mut self.repair,
            Stage::Settle => &mut self.settle,
            Stage::Fit => &mut self.fit,
            Stage::Filter => &mut self.filter,
            Stage::Tracking => &mut self.tracking,
            Stage::Retime => &mut self.retime,
            Stage::Compensate => &mut self.compensate,
            // Bend splices are made by the splice stage.
            Stage::Splice | Stage::Bend => &mut self.splice,
            Stage::Escape => &mut self.escape,
            Stage::Wait => &mut self.wait,
            // Resampling the car's trajectory takes microseconds: it counts with the sampling.
            Stage::Previous => &mut self.sample,
            Stage::Route => &mut self.route,
        }
    }

    pub fn add(&mut self, stage: Stage, ms: f64) {
        *self.slot(stage) += ms;
    }

    /// The time of `stage`.
    pub fn get(&self, stage: Stage) -> f64 {
        let mut copy = *self;
        *copy.slot(stage)
    }

    /// The stages of a batch (all but the fallbacks, which contain whole requests).
    pub fn sum(&self) -> f64 {
        Self::ORDER.iter().filter(|s| !matches!(s, Stage::Escape | Stage::Wait)).map(|&s| self.get(s)).sum()
    }

    /// Every stage's time with its name, in the pipeline's order.
    pub fn named(&self) -> [(&'static str, f64); 13] {
        Self::ORDER.map(|s| (s.name(), self.get(s)))
    }

    pub fn merge(&mut self, other: &StageMs) {
        for s in Self::ORDER {
            self.add(s, other.get(s));
        }
    }

    /// One stage per field, in the pipeline's order (bend splices count as the splice stage's).
    const ORDER: [Stage; 13] = [
        Stage::Route,
        Stage::Sample,
        Stage::Smoothing,
        Stage::Repair,
        Stage::Settle,
        Stage::Fit,
        Stage::Filter,
        Stage::Tracking,
        Stage::Retime,
        Stage::Compensate,
        Stage::Splice,
        Stage::Escape,
        Stage::Wait,
    ];
}

/// Which candidate was chosen.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Chosen {
    /// Batch (0-based; batch k was drawn from seed + k).
    pub batch: usize,
    /// Candidate within the batch.
    pub index: usize,
    /// The sampled candidate (index in the batch) whose kinematic fit it is; `None`: a sample.
    pub fit_of: Option<usize>,
    /// The candidate (index in the batch, a sample or a fit) whose retiming it is; `None`: not
    /// retimed.
    pub retime_of: Option<usize>,
    /// The candidate (index in the batch, a sample or a fit) whose start splice it is; `None`: not
    /// spliced.
    pub splice_of: Option<usize>,
    /// It is or descends from a sample of the route warm start ([`crate::pipeline::route`]);
    /// written only when true.
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub route: bool,
    /// It is the tracking compensation ([`crate::pipeline::compensate`]) of the candidate the
    /// other fields describe; written only when true.
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub compensated: bool,
}

/// The result of one planning request.
#[derive(Debug, Clone)]
pub struct PlanResult {
    pub status: PlanStatus,
    /// The chosen trajectory (times from 0, see the module docs); `None` on stop.
    pub trajectory: Option<Trajectory>,
    /// The chosen candidate's cost terms. With the filter disabled they are computed for the
    /// report only (candidate 0 within its batch); `None` on stop.
    pub costs: Option<CandidateCosts>,
    pub chosen: Option<Chosen>,
    /// Batches drawn.
    pub batches: usize,
    /// Extra batches drawn after the first (`batches - 1`).
    pub retries: usize,
    /// The filter's reason for each rejected batch.
    pub rejections: Vec<String>,
    /// Every batch drawn: its candidates (poses every `dt`) with their origins, the filter's
    /// verdict and the tracking check's ([`BatchTrace`]).
    pub trace: Vec<BatchTrace>,
    /// The stages the request ran, in order ([`super::stages::Stages::names`]).
    pub stages: Vec<&'static str>,
    pub timing_ms: TimingMs,
    /// Moving obstacles composed (one term each).
    pub obstacle_terms: usize,
    /// The models' time step (s).
    pub dt: f64,
    /// The escape the trajectory begins with ([`crate::pipeline::escape`]); `None`: planned from the start.
    pub escape: Option<EscapeReport>,
    /// On stop: why no escape helped, where one was tried (a box reaches the standing car).
    pub escape_failure: Option<String>,
    /// The wait at the start the trajectory begins with ([`crate::pipeline::wait`]); `None`: none.
    pub wait: Option<WaitReport>,
    /// On stop: the waits tried at the start, where they were (no box reaches the standing car).
    pub wait_failure: Option<String>,
}

impl PlanResult {
    /// When batch `batch`'s candidates start (s after the request's `t0`): where an escape's
    /// refuge is reached, or a wait ends, for the batches drawn from there; 0 for the others.
    pub fn batch_start_s(&self, batch: usize) -> f64 {
        self.trace.get(batch).map_or(0.0, |b| b.start_s)
    }

    /// Every batch's candidates' poses.
    pub fn candidates(&self) -> impl Iterator<Item = impl Iterator<Item = &Vec<Pose>>> {
        self.trace.iter().map(|b| b.candidates.iter().map(|c| &c.poses))
    }
}

/// The wait a plan begins with: the car stands at the start for `wait_s`, then follows the plan
/// made from there at scene time `t0 + wait_s` ([`crate::pipeline::wait`]).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct WaitReport {
    /// How long the car stands at the start (s, a whole number of the models' steps).
    pub wait_s: f64,
    /// Shorter waits tried before this one (their plans were empty or failed the tracking check).
    pub waits_tried: usize,
    /// The first batch drawn after the wait (the batches before it were drawn at `t0`).
    pub first_batch: usize,
}

/// The escape a plan begins with: the car drives to `refuge`, stands there, and follows the plan
/// made from there at scene time `t0 + duration_s`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct EscapeReport {
    pub refuge: Pose,
    /// Drive time to the refuge (s).
    pub duration_s: f64,
    /// How long the car could have stood at the start before a box reached it (s).
    pub threat_s: f64,
    /// The escape search's margin from the map and the boxes (m), [`crate::pipeline::escape::Margins`].
    pub margin: f64,
    /// The escape search's wall time (ms).
    pub search_ms: f64,
    /// Refuges tried before this one (their plans were empty or failed the tracking check).
    pub refuges_tried: usize,
    /// The first batch drawn from the refuge (the batches before it were drawn from the start).
    pub first_batch: usize,
    /// The plan ends at the refuge: nothing to the goal was found from it (or the budget was
    /// spent), and driving there beats standing in the box's way. The car asks again from there.
    pub refuge_only: bool,
}

/// Checks a start pose against the scene (finite, inside the bounds, clear of the map and of the
/// moving boxes at `t0`).
pub fn check_start(scene: &Scene, start: &Pose, t0: f64) -> Result<(), PlanError> {
    let bad = |why: String| PlanError::BadStart {
        start: format!("({}, {}, {})", start.x, start.y, start.yaw),
        why,
    };
    if !start.is_finite() {
        return Err(bad("not finite".into()));
    }
    if !t0.is_finite() {
        return Err(PlanError::BadInput(format!("t0 = {t0} is not finite")));
    }
    let b = &scene.bounds;
    if !b.contains(start.x, start.y) {
        return Err(bad(format!(
            "lies outside the bounds of scene {} (x [{:.3}, {:.3}], y [{:.3}, {:.3}])",
            scene.name, b.x_min, b.x_max, b.y_min, b.y_max
        )));
    }
    let world = scene.static_world().map_err(|e| PlanError::Scene {
        scene: scene.name.clone(),
        what: e.to_string(),
    })?;
    if world.collides(&scene.vehicle, start) {
        return Err(bad(
            "is inside an obstacle: the vehicle footprint there overlaps the map".into(),
        ));
    }
    let obs = Obstacles::new(&world, &scene.obstacles);
    if obs.box_clearance(&scene.vehicle, start, t0, 1e-6) <= 0.0 {
        return Err(bad(format!("overlaps a moving obstacle at t0 = {t0} s")));
    }
    Ok(())
}

/// The RSTP planner: StM as the base, DyM for the moving obstacles, DDIM, the safety filter.
#[derive(Debug)]
pub struct RstpPlanner {
    pub(super) sampler: Sampler,
    base: ModelId,
    obstacle: Option<ModelId>,
    paths: ModelPaths,
    /// The start splicer of the last scene planned in (its distance field is built once per map).
    pub(super) splicer: Option<CachedSplicer>,
}

/// A splicer with what it was built for.
#[derive(Debug)]
pub(super) struct CachedSplicer {
    map: rstp_proto::map::StaticMap,
    vehicle: rstp_proto::Vehicle,
    bounds: rstp_proto::scene::Bounds,
    splicer: crate::pipeline::splice::Splicer,
}

/// The start splicer for `scene` with `settings` from `cache` (built on first use and kept while
/// the map, the vehicle, the bounds and the settings stay the same); `None` when splicing is off
/// or Hybrid A* cannot be set up on the map (logged: the plan goes on without splices).
pub(super) fn cached_splicer<'a>(
    cache: &'a mut Option<CachedSplicer>,
    scene: &Scene,
    settings: &crate::pipeline::splice::SpliceSettings,
) -> Option<&'a crate::pipeline::splice::Splicer> {
    if !settings.enabled {
        return None;
    }
    let fresh = cache.as_ref().is_some_and(|c| {
        c.map == scene.map && c.vehicle == scene.vehicle && c.bounds == scene.bounds && c.splicer.settings() == settings
    });
    if !fresh {
        *cache = match crate::pipeline::splice::Splicer::new(scene, settings.clone()) {
            Ok(splicer) => Some(CachedSplicer { map: scene.map.clone(), vehicle: scene.vehicle.clone(), bounds: scene.bounds, splicer }),
            Err(e) => {
                tracing::warn!(error = %e, scene = %scene.name, "no start splices in this scene");
                None
            }
        };
    }
    cache.as_ref().map(|c| &c.splicer)
}

impl RstpPlanner {
    /// Loads the bundles (the loader refuses corrupt or mismatched files) with `opts`
    /// (`intra_threads`: ONNX Runtime threads per call).
    pub fn load(
        paths: &ModelPaths,
        opts: &LoadOptions,
        ddim: DdimConfig,
    ) -> Result<Self, PlanError> {
        let mut set = ModelSet::new();
        let base_model = EnergyModel::load(&paths.base, opts)?;
        tracing::info!(model = base_model.name(), kind = ?base_model.kind(), path = %base_model.manifest_path().display(), "base model loaded");
        let base = set.add(base_model);
        let same = |p: &std::path::Path| {
            let canon = |q: &std::path::Path| {
                crate::model::energy::manifest_path_for(q)
                    .ok()
                    .and_then(|m| m.canonicalize().ok())
            };
            canon(p).is_some() && canon(p) == canon(&paths.base)
        };
        let obstacle = match &paths.obstacle {
            // DyM as its own unconditional base (mask 0): one model, so one batched ONNX call per
            // step for the base and every term.
            Some(p) if same(p) => {
                if !set.get(base).is_some_and(|m| m.is_conditional()) {
                    return Err(PlanError::WrongModel {
                        path: p.display().to_string(),
                        what: "the base model is not obstacle-conditioned, so it cannot also be the obstacle model".into(),
                    });
                }
                Some(base)
            }
            Some(p) => {
                let m = EnergyModel::load(p, opts)?;
                if !m.is_conditional() {
                    return Err(PlanError::WrongModel {
                        path: m.manifest_path().display().to_string(),
                        what: format!(
                            "model {} is of kind {:?}, not an obstacle-conditioned model",
                            m.name(),
                            m.kind()
                        ),
                    });
                }
                tracing::info!(model = m.name(), path = %m.manifest_path().display(), "obstacle model loaded");
                Some(set.add(m))
            }
            None => None,
        };
        let sampler = Sampler::new(set, ddim)?;
        Ok(Self {
            sampler,
            base,
            obstacle,
            paths: paths.clone(),
            splicer: None,
        })
    }

    pub fn paths(&self) -> &ModelPaths {
        &self.paths
    }

    /// Manifest name of the base model.
    pub fn base_name(&self) -> &str {
        self.sampler
            .models()
            .get(self.base)
            .map(|m| m.name())
            .unwrap_or("")
    }

    /// Manifest name of the obstacle model, if loaded.
    pub fn obstacle_name(&self) -> Option<&str> {
        self.obstacle
            .and_then(|id| self.sampler.models().get(id))
            .map(|m| m.name())
    }

    /// The models' time step (s).
    pub fn dt(&self) -> f64 {
        self.sampler.dt()
    }

    /// Samples one batch of the base model from the scene's start (its goal where it has none)
    /// to its goal and drops it: ONNX Runtime's first calls are slow, and the sampler then knows
    /// its own speed ([`crate::model::ddim::Sampler::estimate_ms`]).
    pub fn warm_up(&mut self, scene: &Scene) -> Result<(), PlanError> {
        let start = scene.start.unwrap_or(scene.goal);
        let comp = Composition::base(self.base);
        self.sampler.sample(&comp, &start, &scene.goal, crate::model::ddim::Noise::Seed(0), false)?;
        Ok(())
    }

    /// The composition for the scene's moving obstacles at `t0`, from the scene's start (its goal
    /// where it has none; see [`Self::composition_for`]).
    pub fn composition(&self, scene: &Scene, settings: &PlanSettings) -> Result<Composition, PlanError> {
        self.composition_for(scene, &scene.start.unwrap_or(scene.goal), settings, settings.max_obstacle_terms)
    }

    /// The composition of a request from `start` at `settings.t0`: one DyM term per box, or for
    /// the `max_terms` boxes nearest its way ([`relevant_obstacles`]; the request's own
    /// `settings.max_obstacle_terms`, or fewer where the planning budget asks for fewer).
    pub fn composition_for(
        &self,
        scene: &Scene,
        start: &Pose,
        settings: &PlanSettings,
        max_terms: Option<usize>,
    ) -> Result<Composition, PlanError> {
        let w = settings.weights;
        w.check(settings.rule).map_err(PlanError::BadInput)?;
        let mut comp = Composition::base(self.base).with_rule(settings.rule);
        comp.base_weight = w.base;
        if scene.obstacles.is_empty() || !settings.obstacle_terms {
            return Ok(comp);
        }
        let Some(dym) = self.obstacle else {
            return Err(PlanError::NoObstacleModel {
                scene: scene.name.clone(),
                count: scene.obstacles.len(),
                looked: self.paths.obstacle_looked.clone(),
            });
        };
        let t0 = settings.t0;
        let horizon_s = self.sampler.horizon().saturating_sub(1) as f64 * self.sampler.dt();
        let chosen = relevant_obstacles(scene, start, t0, horizon_s, self.sampler.dt(), max_terms);
        for o in chosen.iter().filter_map(|&i| scene.obstacles.get(i)) {
            let p = o.pose_at(t0);
            let (vx, vy) = o.velocity_at(t0);
            let state = ObstacleState {
                x: p.x,
                y: p.y,
                vx,
                vy,
                stamp: t0,
            };
            comp = comp.with_term(dym, self.sampler.condition(&state, t0), w.obstacle);
        }
        Ok(comp)
    }
}

/// The indices of the scene's boxes that get a DyM term, at most `max` of them (`None`: all, in
/// the scene's order). A box's distance is the least, over the predicted poses from `t0` to
/// `t0 + horizon_s` every `dt`, between its centre and the segment from `start` to the scene's
/// goal: the boxes nearest the way the car has to go, nearest first (ties in the scene's order).
pub fn relevant_obstacles(scene: &Scene, start: &Pose, t0: f64, horizon_s: f64, dt: f64, max: Option<usize>) -> Vec<usize> {
    let n = scene.obstacles.len();
    let Some(max) = max.filter(|&m| m < n) else { return (0..n).collect() };
    let (a, b) = ((start.x, start.y), (scene.goal.x, scene.goal.y));
    let steps = if dt > 0.0 && horizon_s.is_finite() && horizon_s > 0.0 { (horizon_s / dt).ceil().min(1e4) as usize } else { 0 };
    let mut scored: Vec<(f64, usize)> = scene
        .obstacles
        .iter()
        .enumerate()
        .map(|(i, o)| {
            let d = (0..=steps)
                .map(|j| {
                    let p = o.pose_at(t0 + j as f64 * dt);
                    point_segment_distance((p.x, p.y), a, b)
                })
                .fold(f64::INFINITY, f64::min);
            (if d.is_nan() { f64::INFINITY } else { d }, i)
        })
        .collect();
    scored.sort_by(|x, y| x.0.total_cmp(&y.0).then(x.1.cmp(&y.1)));
    scored.into_iter().take(max).map(|(_, i)| i).collect()
}

/// Distance (m) from `p` to the segment `a`-`b`.
fn point_segment_distance(p: (f64, f64), a: (f64, f64), b: (f64, f64)) -> f64 {
    let (dx, dy) = (b.0 - a.0, b.1 - a.1);
    let len2 = dx * dx + dy * dy;
    let u = if len2 > 0.0 { (((p.0 - a.0) * dx + (p.1 - a.1) * dy) / len2).clamp(0.0, 1.0) } else { 0.0 };
    (p.0 - a.0 - u * dx).hypot(p.1 - a.1 - u * dy)
}

/// The `--json` object (keys `status`, `trajectory`, `costs`, `retries`, `timing_ms` are the
/// stable interface; the rest is context).
#[derive(Debug, Clone, Serialize)]
pub struct PlanReport {
    pub status: PlanStatus,
    /// `[{t, x, y, yaw, v}]`, times from 0; empty on stop.
    pub trajectory: Trajectory,
    /// The chosen candidate's cost terms (`null` on stop; NaN fields are `null`).
    pub costs: Option<CandidateCosts>,
    pub retries: usize,
    pub timing_ms: TimingMs,
    pub batches: usize,
    pub chosen: Option<Chosen>,
    /// Why each batch was rejected (empty when a candidate was chosen at once).
    pub rejections: Vec<String>,
    pub scene: String,
    pub start: Pose,
    pub goal: Pose,
    pub t0: f64,
    pub dt: f64,
    pub seed: u64,
    pub rule: Rule,
    pub weights: Weights,
    pub filter: bool,
    /// Smoothing passes over each candidate before the filter (0: the paper's pipeline).
    pub smoothing: usize,
    /// Clearance-repair rounds over each candidate before the filter (0: the paper's pipeline).
    pub repair: usize,
    /// Goal-settling radius of each candidate before the filter (m; 0: the paper's pipeline).
    pub settle: f64,
    /// Kinematic fit of each candidate before the filter (false: the paper's pipeline).
    pub fit: bool,
    /// Retiming of the candidates that meet a moving box (false: not retimed).
    pub retime: bool,
    /// Start splices of the candidates of a rejected batch (false: not spliced).
    pub splice: bool,
    /// Bend splices of them and of their retimings (false: none; always false without splices).
    pub bend: bool,
    /// Clearance-guidance rounds per DDIM step (0: the paper's sampler).
    pub guidance: usize,
    /// Slip-reduction rounds per DDIM step (0: the paper's sampler).
    pub slip: usize,
    pub obstacle_terms: usize,
    /// The escape the trajectory begins with (`null`: planned from the start; see `escape`).
    pub escape: Option<EscapeReport>,
    /// On stop: why no escape helped, where a box reaches the standing car (absent otherwise).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub escape_failure: Option<String>,
    /// The wait at the start the trajectory begins with (`null`: none; see `wait`).
    pub wait: Option<WaitReport>,
    /// On stop: the waits tried at the start, where no box reaches the standing car (absent
    /// otherwise).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub wait_failure: Option<String>,
    pub models: ReportModels,
    /// The stages the request ran, in order (docs/pipeline.md).
    pub stages: Vec<&'static str>,
    /// Every candidate's class (`plan --explain`, [`crate::pipeline::explain`]); absent otherwise.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub explain: Option<crate::pipeline::explain::Explanation>,
}

/// The bundles a report was planned with.
#[derive(Debug, Clone, Serialize)]
pub struct ReportModels {
    pub base: String,
    pub obstacle: Option<String>,
}

impl PlanReport {
    pub fn new(
        planner: &RstpPlanner,
        scene: &Scene,
        start: &Pose,
        settings: &PlanSettings,
        r: &PlanResult,
    ) -> Self {
        Self {
            status: r.status,
            trajectory: r.trajectory.clone().unwrap_or_default(),
            costs: r.costs.clone(),
            retries: r.retries,
            timing_ms: r.timing_ms,
            batches: r.batches,
            chosen: r.chosen,
            rejections: r.rejections.clone(),
            scene: scene.name.clone(),
            start: *start,
            goal: scene.goal,
            t0: settings.t0,
            dt: r.dt,
            seed: settings.seed,
            rule: settings.rule,
            weights: settings.weights,
            filter: !settings.no_filter && settings.filter.as_ref().is_none_or(|f| f.enabled),
            smoothing: settings.smoothing,
            repair: settings.repair.iterations,
            settle: settings.settle,
            fit: settings.fit.enabled,
            retime: settings.retime.enabled,
            splice: settings.splice.enabled,
            bend: settings.splice.enabled && settings.splice.bend,
            guidance: settings.guidance.push.iterations,
            slip: settings.guidance.slip.rounds,
            obstacle_terms: r.obstacle_terms,
            escape: r.escape,
            escape_failure: r.escape_failure.clone(),
            wait: r.wait,
            wait_failure: r.wait_failure.clone(),
            models: ReportModels {
                base: planner.paths().base.display().to_string(),
                obstacle: if r.obstacle_terms > 0 {
                    planner
                        .paths()
                        .obstacle
                        .as_ref()
                        .map(|p| p.display().to_string())
                } else {
                    None
                },
            },
            stages: r.stages.clone(),
            explain: None,
        }
    }

    /// The human-readable summary.
    pub fn to_text(&self) -> String {
        use std::fmt::Write as _;
        let mut s = String::new();
        let status = match self.status {
            PlanStatus::Ok => "ok",
            PlanStatus::Stop => "stop (empty plan: the car stops)",
            PlanStatus::Refused => "refused",
        };
        let _ = writeln!(
            s,
            "plan on scene {} from ({:.3}, {:.3}, {:.3}) at t0 = {:.2} s to ({:.3}, {:.3}, {:.3}): {status}",
            self.scene, self.start.x, self.start.y, self.start.yaw, self.t0, self.goal.x, self.goal.y, self.goal.yaw
        );
        let _ = writeln!(
            s,
            "  models:      base {}{}; rule {}, weights base {} obstacle {}; filter {}",
            self.models.base,
            match &self.models.obstacle {
                Some(o) => format!(", obstacle {o} x {} term(s)", self.obstacle_terms),
                None => String::new(),
            },
            rule_name(self.rule),
            self.weights.base,
            self.weights.obstacle,
            if self.filter { "on" } else { "off (RSTP-NSF)" }
        );
        if let (Some(c), Some(t)) = (self.chosen, self.trajectory.points.last()) {
            let _ = writeln!(
                s,
                "  chosen:      batch {} candidate {}: {} points, {:.1} s, {:.2} m",
                c.batch,
                c.index,
                self.trajectory.len(),
                t.t,
                self.trajectory.path_length()
            );
        }
        if let Some(c) = &self.costs {
            let _ = writeln!(
                s,
                "  costs:       J = {:.4} (length~ {:.3}, accel~ {:.3}, steer~ {:.3}, J_safe {:.3}); clearance {:.3} m at pose {}, max yaw step {:.4} rad",
                c.total, c.length_n, c.accel_n, c.steer_n, c.j_safe, c.clearance, c.clearance_step, c.max_yaw_step
            );
        }
        let _ = writeln!(
            s,
            "  retries:     {} ({} batch(es) drawn, seed {})",
            self.retries, self.batches, self.seed
        );
        for (k, r) in self.rejections.iter().enumerate() {
            let _ = writeln!(s, "  rejected:    batch {k}: {r}");
        }
        if let Some(e) = &self.escape {
            let _ = writeln!(
                s,
                "  escape:      a box reaches the car standing at the start after {:.2} s: {:.1} s drive to the refuge ({:.3}, {:.3}, {:.3}), margin {} m, {} refuge(s) tried before, search {:.1} ms; batches {}.. plan from there",
                e.threat_s, e.duration_s, e.refuge.x, e.refuge.y, e.refuge.yaw, e.margin, e.refuges_tried, e.search_ms, self.rejections.len()
            );
        }
        if let Some(why) = &self.escape_failure {
            let _ = writeln!(s, "  escape:      {why}");
        }
        if let Some(w) = &self.wait {
            let _ = writeln!(
                s,
                "  wait:        the car stands at the start for {:.1} s ({} shorter wait(s) tried before); batches {}.. plan from there",
                w.wait_s, w.waits_tried, w.first_batch
            );
        }
        if let Some(why) = &self.wait_failure {
            let _ = writeln!(s, "  wait:        {why}");
        }
        let _ = writeln!(
            s,
            "  timing:      inference {:.1} ms, filter {:.1} ms, total {:.1} ms",
            self.timing_ms.inference, self.timing_ms.filter, self.timing_ms.total
        );
        let stages: Vec<String> =
            self.timing_ms.stages.named().into_iter().filter(|(_, ms)| *ms > 0.0).map(|(name, ms)| format!("{name} {ms:.1}")).collect();
        if !stages.is_empty() {
            let _ = writeln!(s, "  stages:      {} ms ({})", stages.join(", "), self.stages.join(" > "));
        }
        if let Some(e) = &self.explain {
            s.push_str(&e.to_text());
        }
        s
    }
}

/// The CLI / JSON name of a rule.
pub fn rule_name(rule: Rule) -> &'static str {
    match rule {
        Rule::Shared => "shared",
        Rule::PerModel => "per_model",
        Rule::Sum => "sum",
    }
}

/// The picture of a plan: every candidate of every batch faint, the chosen one bold, the moving
/// obstacles every 2 s over the horizon (until shortly after they stop).
pub fn picture(scene: &Scene, start: &Pose, t0: f64, r: &PlanResult) -> Picture {
    let mut shown = scene.clone();
    shown.start = Some(*start);
    let mut pic = Picture::new(&shown);
    let status = match r.status {
        PlanStatus::Ok => "ok",
        PlanStatus::Stop => "stop",
        PlanStatus::Refused => "refused",
    };
    pic.title(&format!(
        "{}: RSTP plan at t0 = {t0:.1} s ({status}, {} batch(es))",
        scene.name, r.batches
    ));
    let horizon_s = r
        .trace
        .first()
        .and_then(|b| b.candidates.first())
        .map_or(0, |c| c.poses.len()) as f64
        * r.dt;
    let ghosts: Vec<f64> = (0..)
        .map(|k| t0 + 2.0 * k as f64)
        // over the horizon, and not long after the last box has stopped (they would pile up)
        .take_while(|t| *t <= (t0 + horizon_s).min(scene.obstacles_end_time().max(t0) + 2.0) + 1e-9)
        .collect();
    pic.obstacle_ghosts(&ghosts);
    let mut first = true;
    for batch in r.candidates() {
        for c in batch {
            pic.poses(c, TrajStyle::Candidate, first.then_some("candidates"));
            first = false;
        }
    }
    if let Some(t) = &r.trajectory {
        pic.trajectory(t, TrajStyle::Chosen, Some("chosen"));
    }
    pic
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::energy::tests::{dym_path, fixtures, stm_path};

    fn scene(name: &str) -> Scene {
        Scene::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("../scenes/{name}.toml")))
            .unwrap()
    }

    fn fixture_paths() -> ModelPaths {
        resolve_models(
            &fixtures().join("models"),
            Some(&stm_path()),
            Some(&dym_path()),
        )
        .unwrap()
    }

    #[test]
    fn dym_as_its_own_base_is_loaded_once_and_stm_cannot_be_an_obstacle_model() {
        let paths = ModelPaths { base: dym_path(), obstacle: Some(dym_path()), obstacle_looked: vec![] };
        let p = RstpPlanner::load(&paths, &LoadOptions::default(), DdimConfig::default()).unwrap();
        assert_eq!(p.sampler.models().len(), 1);
        assert_eq!(p.obstacle, Some(p.base));
        let mut cs = scene("cs1");
        cs.start = cs.start.or(Some(Pose::new(0.86, 0.03, 0.0)));
        let comp = p.composition(&cs, &PlanSettings::default()).unwrap();
        assert_eq!(comp.terms.len(), cs.obstacles.len());
        let paths = ModelPaths { base: stm_path(), obstacle: Some(stm_path()), obstacle_looked: vec![] };
        assert!(matches!(
            RstpPlanner::load(&paths, &LoadOptions::default(), DdimConfig::default()),
            Err(PlanError::WrongModel { .. })
        ));
    }

    fn planner() -> RstpPlanner {
        RstpPlanner::load(
            &fixture_paths(),
            &LoadOptions::default(),
            DdimConfig::default(),
        )
        .unwrap()
    }

    #[test]
    fn plan_resolves_bundles_and_names_missing_files() {
        let dir = tempfile::tempdir().unwrap();
        // no folder
        let e = resolve_models(&dir.path().join("nope"), None, None)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("nope")
                && e.contains("does not exist")
                && e.contains("scripts/train-models.sh"),
            "{e}"
        );
        // folder without stm
        let e = resolve_models(dir.path(), None, None)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("stm.manifest.json") && e.contains("rstp_learn.export"),
            "{e}"
        );
        // NAME/NAME.manifest.json layout; dym optional
        std::fs::create_dir(dir.path().join("stm")).unwrap();
        std::fs::write(dir.path().join("stm/stm.manifest.json"), "{}").unwrap();
        let p = resolve_models(dir.path(), None, None).unwrap();
        assert_eq!(p.base, dir.path().join("stm/stm.manifest.json"));
        assert_eq!(p.obstacle, None);
        std::fs::write(dir.path().join("dym.manifest.json"), "{}").unwrap();
        let p = resolve_models(dir.path(), None, None).unwrap();
        assert_eq!(p.obstacle, Some(dir.path().join("dym.manifest.json")));
        // explicit paths that do not exist
        let e = resolve_models(dir.path(), Some(&dir.path().join("x.onnx")), None)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("x.manifest.json") && e.contains("not found"),
            "{e}"
        );
        // the fixtures by explicit path
        let p = fixture_paths();
        assert_eq!((p.base, p.obstacle), (stm_path(), Some(dym_path())));
    }

    #[test]
    fn plan_parses_weights() {
        assert_eq!(DEFAULT_WEIGHTS.parse::<Weights>().unwrap(), Weights::default());
        assert_eq!(
            "5, 0.8".parse::<Weights>().unwrap(),
            Weights {
                base: 5.0,
                obstacle: 0.8
            }
        );
        for bad in ["1", "1,2,3", "a,1", "1,inf", "NaN,1", ""] {
            assert!(bad.parse::<Weights>().is_err(), "{bad}");
        }
    }

    #[test]
    fn plan_refuses_bad_starts() {
        let ss = scene("ss");
        let cs1 = scene("cs1");
        let ok = ss.start.unwrap();
        assert!(check_start(&ss, &ok, 0.0).is_ok());
        let e = check_start(&ss, &Pose::new(100.0, 0.0, 0.0), 0.0)
            .unwrap_err()
            .to_string();
        assert!(e.contains("outside the bounds"), "{e}");
        let e = check_start(&ss, &Pose::new(f64::NAN, 0.0, 0.0), 0.0)
            .unwrap_err()
            .to_string();
        assert!(e.contains("not finite"), "{e}");
        assert!(matches!(
            check_start(&ss, &ok, f64::INFINITY),
            Err(PlanError::BadInput(_))
        ));
        // a point inside a map polygon: the first polygon's vertex centroid is not guaranteed to be
        // inside, so search the bounds for a colliding pose
        let world = ss.static_world().unwrap();
        let b = ss.bounds;
        let inside = (0..40)
            .flat_map(|i| (0..40).map(move |j| (i, j)))
            .map(|(i, j)| {
                Pose::new(
                    b.x_min + b.width() * i as f64 / 39.0,
                    b.y_min + b.height() * j as f64 / 39.0,
                    0.0,
                )
            })
            .find(|p| world.collides(&ss.vehicle, p))
            .unwrap();
        let e = check_start(&ss, &inside, 0.0).unwrap_err().to_string();
        assert!(e.contains("inside an obstacle"), "{e}");
        // on the moving box of CS_1 at t0 = 0 (its centre)
        let o = cs1.obstacles[0];
        let on_box = Pose::new(o.x, o.y, 0.0);
        assert!(
            !world.collides(&cs1.vehicle, &on_box),
            "the box starts in free space"
        );
        let e = check_start(&cs1, &on_box, 0.0).unwrap_err().to_string();
        assert!(e.contains("moving obstacle"), "{e}");
        // ... and has left by t0 = 3 s (0.4 m/s west: 1.2 m away)
        assert!(check_start(&cs1, &on_box, 3.0).is_ok());
    }

    #[test]
    fn plan_composes_one_term_per_moving_obstacle() {
        let p = planner();
        let cs1 = scene("cs1");
        let s = PlanSettings::default();
        let comp = p.composition(&cs1, &s).unwrap();
        assert_eq!(comp.terms.len(), cs1.obstacles.len());
        assert_eq!(comp.rule, Rule::Shared);
        assert_eq!(comp.terms[0].weight, Weights::default().obstacle);
        // negative, non-finite or huge weights are refused before sampling
        for w in [-0.1, f32::NAN, 1e3] {
            let bad = PlanSettings { weights: Weights { base: 1.0, obstacle: w }, ..s.clone() };
            assert!(matches!(p.composition(&cs1, &bad), Err(PlanError::BadInput(_))), "{w}");
        }
        // the condition starts at the obstacle's position at t0 and moves at its velocity
        let t0 = 2.0;
        let comp = p
            .composition(&cs1, &PlanSettings { t0, ..s.clone() })
            .unwrap();
        let o = cs1.obstacles[0];
        let pos = o.pose_at(t0);
        let (vx, _) = o.velocity_at(t0);
        let n = p.sampler.normalisation();
        assert_eq!(comp.terms[0].cond[0], n.normalise(pos.x, pos.y).0 as f32);
        let l = p.sampler.horizon();
        let x_last = pos.x + vx * (l - 1) as f64 * p.dt();
        assert!((comp.terms[0].cond[l - 1] - n.normalise(x_last, pos.y).0 as f32).abs() < 1e-6);
        // static scene: the base alone; CS_3: one term per box, each on its own box
        assert!(p.composition(&scene("ss"), &s).unwrap().terms.is_empty());
        let cs3 = scene("cs3");
        let comp3 = p.composition(&cs3, &s).unwrap();
        assert_eq!(comp3.terms.len(), 3);
        for (term, b) in comp3.terms.iter().zip(&cs3.obstacles) {
            assert_eq!(term.cond[0], n.normalise(b.x, b.y).0 as f32);
            assert_eq!(term.weight, Weights::default().obstacle);
        }
        // a base weight means nothing under the shared rule; under sum it is nu_base
        let w = Weights {
            base: 5.0,
            obstacle: 0.8,
        };
        assert!(matches!(
            p.composition(
                &cs1,
                &PlanSettings {
                    weights: w,
                    ..s.clone()
                }
            ),
            Err(PlanError::BadInput(_))
        ));
        let comp = p
            .composition(
                &cs1,
                &PlanSettings {
                    weights: w,
                    rule: Rule::Sum,
                    ..s.clone()
                },
            )
            .unwrap();
        assert_eq!((comp.base_weight, comp.terms[0].weight), (5.0, 0.8));
        // without an obstacle model the composed scene is refused, naming what is missing
        let mut paths = fixture_paths();
        paths.obstacle = None;
        paths.obstacle_looked = vec!["somewhere/dym.manifest.json".into()];
        let p2 = RstpPlanner::load(&paths, &LoadOptions::default(), DdimConfig::default()).unwrap();
        let e = p2.composition(&cs1, &s).unwrap_err().to_string();
        assert!(
            e.contains("somewhere/dym.manifest.json") && e.contains("1 moving obstacle"),
            "{e}"
        );
    }

    #[test]
    fn plan_without_filter_takes_the_first_candidate_and_is_deterministic() {
        let mut p = planner();
        let ss = scene("ss");
        let start = ss.start.unwrap();
        let s = PlanSettings {
            no_filter: true,
            seed: 3,
            ..PlanSettings::default()
        };
        let a = p.plan(&ss, &start, &s).unwrap();
        assert_eq!(a.status, PlanStatus::Ok);
        assert_eq!(a.chosen, Some(Chosen { batch: 0, index: 0, fit_of: None, retime_of: None, splice_of: None, route: false, compensated: false }));
        assert_eq!(
            (
                a.batches,
                a.retries,
                a.trace.len(),
                a.trace[0].candidates.len()
            ),
            (1, 0, 1, 8)
        );
        let t = a.trajectory.as_ref().unwrap();
        assert_eq!(t.len(), 128);
        let (first, last) = (t.points[0], t.points[127]);
        assert_eq!(first.t, 0.0);
        assert!((last.t - 12.7).abs() < 1e-9);
        assert!(first.pose().distance(&start) < 1e-4 && first.pose().yaw_error(&start) < 1e-5);
        assert!(last.pose().distance(&ss.goal) < 1e-4 && last.pose().yaw_error(&ss.goal) < 1e-5);
        // the chosen trajectory is candidate 0 of batch 0
        assert!(t
            .points
            .iter()
            .zip(&a.trace[0].candidates[0].poses)
            .all(|(q, c)| q.x == c.x && q.y == c.y));
        // report-only costs exist
        assert!(a.costs.as_ref().is_some_and(|c| c.valid));
        assert!(a.timing_ms.inference > 0.0 && a.timing_ms.total >= a.timing_ms.inference);
        let b = p.plan(&ss, &start, &s).unwrap();
        assert_eq!(a.trajectory, b.trajectory);
        assert_eq!(a.costs, b.costs);
        let c = p.plan(&ss, &start, &PlanSettings { seed: 4, ..s }).unwrap();
        assert_ne!(a.trajectory, c.trajectory);
    }

    #[test]
    fn plan_stops_when_every_batch_is_rejected_and_retries_draw_new_noise() {
        // A parked box on the goal: every candidate ends there (inpainted), so every candidate
        // collides and every batch is rejected, whatever the models.
        let mut cs = scene("ss");
        let g = cs.goal;
        cs.obstacles = vec![rstp_proto::MovingBox {
            length: 0.3,
            width: 0.3,
            x: g.x,
            y: g.y,
            yaw: 0.0,
            speed: 0.0,
            t_start: 0.0,
            t_end: 100.0,
        }];
        let mut p = planner();
        let start = cs.start.unwrap();
        // The paper's filter (no speed check), so that the box decides, not the fixture models'
        // jumpy samples.
        let mut filter = crate::pipeline::safety_filter::SafetyFilterSettings::paper(&cs.vehicle);
        filter.speed_limit = None;
        filter.dt = p.dt();
        let settings = PlanSettings { filter: Some(filter), ..PlanSettings::default() };
        let r = p.plan(&cs, &start, &settings).unwrap();
        assert_eq!(r.status, PlanStatus::Stop);
        assert!(r.trajectory.is_none() && r.costs.is_none() && r.chosen.is_none());
        let n = crate::pipeline::safety_filter::DEFAULT_N_RETRY;
        assert_eq!((r.batches, r.retries), (n, n - 1));
        assert_eq!(r.rejections.len(), n);
        assert!(
            r.rejections.iter().all(|m| m.contains("collides")),
            "{:?}",
            r.rejections
        );
        assert_ne!(r.trace[0].candidates, r.trace[1].candidates);
        assert_ne!(r.trace[1].candidates, r.trace[2].candidates);
        let report = PlanReport::new(&p, &cs, &start, &settings, &r);
        let v = serde_json::to_value(&report).unwrap();
        assert_eq!(v["status"], "stop");
        assert_eq!(v["trajectory"], serde_json::json!([]));
        assert!(v["costs"].is_null());
        assert!(report.to_text().contains("stop"));
        // the SVG draws every candidate and no chosen trajectory
        let svg = picture(&cs, &start, 0.0, &r).to_svg();
        assert!(svg.matches("traj-candidate").count() >= 8 * n);
        assert!(!svg.contains("traj-chosen"));
    }

    #[test]
    fn at_most_n_dym_terms_go_to_the_boxes_nearest_the_way_to_the_goal() {
        // CS_3's three boxes: box 0 drives along the start's corridor (3 cm from the straight
        // way), box 2 crosses it near the goal (0.29 m), box 1 stays in the right passage (1.3 m).
        let cs3 = scene("cs3");
        let start = cs3.start.unwrap();
        let nearest = |max| relevant_obstacles(&cs3, &start, 0.0, 12.7, 0.1, max);
        assert_eq!(nearest(None), vec![0, 1, 2]);
        assert_eq!(nearest(Some(3)), vec![0, 1, 2]);
        assert_eq!(nearest(Some(9)), vec![0, 1, 2]);
        assert_eq!(nearest(Some(2)), vec![0, 2]);
        assert_eq!(nearest(Some(1)), vec![0]);
        assert!(nearest(Some(0)).is_empty());
        // From the right passage, box 1 is the nearest.
        let east = Pose::new(3.3, 1.0, std::f64::consts::FRAC_PI_2);
        assert_eq!(relevant_obstacles(&cs3, &east, 0.0, 12.7, 0.1, Some(1)), vec![1]);
        // The composition keeps exactly those terms, each on its own box.
        let p = planner();
        let s = PlanSettings { max_obstacle_terms: Some(2), ..PlanSettings::default() };
        let comp = p.composition_for(&cs3, &start, &s, s.max_obstacle_terms).unwrap();
        assert_eq!(comp.terms.len(), 2);
        let n = p.sampler.normalisation();
        for (term, b) in comp.terms.iter().zip([&cs3.obstacles[0], &cs3.obstacles[2]]) {
            assert_eq!(term.cond[0], n.normalise(b.x, b.y).0 as f32);
        }
        let none = PlanSettings { max_obstacle_terms: Some(0), ..PlanSettings::default() };
        assert!(p.composition_for(&cs3, &start, &none, none.max_obstacle_terms).unwrap().terms.is_empty());
    }

    #[test]
    fn a_spent_budget_ends_the_request_after_its_first_batch_and_says_why() {
        // A yaw-rate bound no candidate keeps: without a budget every batch is drawn.
        let mut p = planner();
        let cs1 = scene("cs1");
        let start = cs1.start.unwrap();
        let strict = SafetyFilterSettings { r_max: 1e-6, ..SafetyFilterSettings::rstp(&cs1.vehicle) };
        let base = PlanSettings { filter: Some(strict), ..PlanSettings::default() };
        let free = p.plan(&cs1, &start, &base).unwrap();
        assert_eq!(free.status, PlanStatus::Stop);
        assert!(free.batches > 1);
        // A spent budget: batch 0 is sampled whole and judged, nothing extended, no further
        // batch, no fallback; the reason says why.
        let s = PlanSettings { budget: Some(std::time::Duration::ZERO), ..base.clone() };
        let r = p.plan(&cs1, &start, &s).unwrap();
        assert_eq!((r.status, r.batches), (PlanStatus::Stop, 1));
        assert!(r.trajectory.is_none());
        assert_eq!(r.trace[0].candidates.len(), free.trace[0].candidates.len());
        assert!(r.trace[0].candidates.iter().all(|c| !matches!(c.stage(), Stage::Retime | Stage::Splice | Stage::Bend)));
        assert_eq!((r.escape.is_some(), r.wait.is_some()), (false, false));
        let why = r.rejections.join(" | ");
        assert!(why.contains("the planning budget was spent"), "{why}");
        // Batch 0's composition is sized to the budget: with the sampler's speed known, no time
        // left means the base model alone.
        let cs3 = scene("cs3");
        let r = p.plan(&cs3, &cs3.start.unwrap(), &s).unwrap();
        assert_eq!(r.obstacle_terms, 0);
        let r = p.plan(&cs3, &cs3.start.unwrap(), &PlanSettings { batches: Some(1), ..PlanSettings::default() }).unwrap();
        assert_eq!(r.obstacle_terms, 3);
    }

    #[test]
    fn a_car_in_a_boxs_way_drives_to_a_refuge_when_no_plan_to_the_goal_is_found() {
        // D_C start 72 of CS_2: the box reaches the standing car within 0.5 s, and escapes exist
        // (the escape's own tests). A yaw-rate bound no candidate keeps: nothing from the start,
        // and nothing from any refuge either, so the full escape finds no plan.
        let mut p = planner();
        let cs2 = scene("cs2");
        let start = Pose::new(crate::pipeline::escape::tests::START_72.0, crate::pipeline::escape::tests::START_72.1, crate::pipeline::escape::tests::START_72.2);
        let strict = SafetyFilterSettings { r_max: 1e-6, ..SafetyFilterSettings::rstp(&cs2.vehicle) };
        let world = cs2.static_world().unwrap();
        let obstacles = rstp_proto::geometry::Obstacles::new(&world, &cs2.obstacles);
        // The last resort's wall-time cap made generous: the test is about the drive, not the clock.
        let escape = crate::pipeline::escape::EscapeSettings { last_resort_ms: 60_000.0, ..Default::default() };
        for budget in [None, Some(std::time::Duration::ZERO)] {
            let s = PlanSettings { filter: Some(strict.clone()), budget, escape, ..PlanSettings::default() };
            let r = p.plan(&cs2, &start, &s).unwrap();
            // Not a stop in the box's way: the drive to a refuge, which ends at rest there.
            assert_eq!(r.status, PlanStatus::Ok, "budget {budget:?}: {:?}", r.rejections);
            let e = r.escape.unwrap();
            assert!(e.refuge_only && e.threat_s < 0.5, "{e:?}");
            assert!(r.chosen.is_none());
            let t = r.trajectory.as_ref().unwrap();
            assert!(t.validate().is_ok());
            let (first, last) = (t.points[0], *t.points.last().unwrap());
            assert_eq!((first.x, first.y), (start.x, start.y));
            assert!(Pose::new(last.x, last.y, last.yaw).distance(&e.refuge) < 1e-9 && last.v.abs() < 1e-9);
            // Clear of the map and the box all the way, and the box never comes to the car
            // standing at the refuge afterwards.
            assert!(t.points.iter().all(|q| obstacles.clearance(&cs2.vehicle, &Pose::new(q.x, q.y, q.yaw), q.t, 1.0) > 0.0));
            assert_eq!(crate::pipeline::escape::standing_threat(&obstacles, &cs2.vehicle, &e.refuge, last.t, 0.0), None);
            // The stop's reasons stay for the log.
            assert!(!r.rejections.is_empty());
        }
        // With the escape switched off the car still stops.
        let off = PlanSettings {
            filter: Some(strict),
            escape: crate::pipeline::escape::EscapeSettings::switched(false),
            ..PlanSettings::default()
        };
        assert_eq!(p.plan(&cs2, &start, &off).unwrap().status, PlanStatus::Stop);
    }

    #[test]
    fn the_cars_trajectory_is_one_more_candidate_of_the_first_batch_only() {
        let mut p = planner();
        let cs1 = scene("cs1");
        let start = cs1.start.unwrap();
        let strict = SafetyFilterSettings { r_max: 1e-6, ..SafetyFilterSettings::rstp(&cs1.vehicle) };
        // A trajectory the car drives: 3 s straight east at 0.5 m/s from the start.
        let points = (0..=30)
            .map(|j| {
                let t = j as f64 * 0.1;
                rstp_proto::trajectory::TrajPoint { t, x: start.x + 0.5 * t, y: start.y, yaw: 0.0, v: 0.5 }
            })
            .collect();
        let prev = rstp_proto::Trajectory::new(points);
        let s = PlanSettings { filter: Some(strict), previous: Some(prev.clone()), batches: Some(3), ..PlanSettings::default() };
        let r = p.plan(&cs1, &start, &s).unwrap();
        assert!(r.batches >= 2);
        let previous = |b: usize| r.trace[b].candidates.iter().filter(|c| c.origin == super::super::candidate::Origin::Previous).collect::<Vec<_>>();
        let first = previous(0);
        assert_eq!(first.len(), 1);
        assert!((1..r.batches).all(|b| previous(b).is_empty()));
        // Every dt over the horizon, held at its end.
        let poses = &first[0].poses;
        assert_eq!(poses.len(), p.sampler.horizon());
        let dt = p.dt();
        assert!((poses[10].x - (start.x + 0.5 * 10.0 * dt)).abs() < 1e-9, "{:?}", poses[10]);
        assert!((poses[poses.len() - 1].x - (start.x + 1.5)).abs() < 1e-9);
        // Without it, no such candidate.
        let r = p.plan(&cs1, &start, &PlanSettings { previous: None, ..s }).unwrap();
        assert!(r.trace.iter().all(|b| b.candidates.iter().all(|c| c.stage() != Stage::Previous)));
    }
}
