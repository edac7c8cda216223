//! `rstp-server plan`: one planning cycle of RSTP (paper §III), from a start pose to the scene's goal.
//!
//! [`RstpPlanner`] loads the model bundles (`energy::EnergyModel::load`) and, per request:
//! 1. builds the composition of eq. (compose) ([`compose::Composition`]): the base model (StM,
//!    bundle `stm`) gives the one shared unconditional prediction, and every moving obstacle of the
//!    scene adds one conditional term of the obstacle model (DyM, bundle `dym`), conditioned on the
//!    obstacle's constant-velocity prediction from its state at `t0` (`MovingBox::pose_at(t0)`,
//!    `velocity_at(t0)`, then `Sampler::condition`, i.e. `ddim::predict_constant_velocity`);
//! 2. samples batches of candidates with the 8-step DDIM sampler ([`ddim::Sampler`], 8 candidates,
//!    start and goal inpainted, x0 anchored onto them: `DdimConfig::anchor`), batch `k` from the
//!    noise seed `seed + k` (so retries draw new noise), with the x0 prediction of every step but
//!    the last pushed off the map and the boxes ([`crate::model::guidance`], ours: `PlanSettings::guidance`,
//!    0 rounds = the paper's sampler), and smooths each candidate ([`crate::pipeline::smoothing`], ours:
//!    `PlanSettings::smoothing` passes, 0 = the paper's pipeline), repairs its clearance
//!    ([`crate::pipeline::repair`], ours: `PlanSettings::repair`) and settles its hovering tail onto the goal
//!    ([`crate::pipeline::settle`], ours: `PlanSettings::settle`, radius 0 = the paper's pipeline), then adds
//!    each candidate's kinematic fit, the nearest trajectory the car can drive, to the batch beside
//!    it ([`crate::pipeline::kinematic_fit`], ours: `PlanSettings::fit`, off = the paper's pipeline);
//! 3. runs the safety filter (Algorithm 1, `safety_filter::run_filter_extended` with
//!    `SafetyFilterSettings::rstp(vehicle)`: the paper's checks, the least-cost candidate among those
//!    that pass the yaw check, and the tracking check) against the scene's static world and its moving boxes
//!    at `t0 + j dt`; a batch without an acceptable candidate is extended once, before the next
//!    batch is drawn, by the retimings of its samples and fits that meet a moving box (the same path,
//!    a speed profile that lets the box pass: [`crate::pipeline::retime`], ours: `PlanSettings::retime`, off =
//!    not retimed). With the filter disabled (RSTP-NSF) the first candidate of the first batch is
//!    taken as it is.
//!
//! **Weights.** [`Weights::base`] is `nu_base` and [`Weights::obstacle`] the `nu_i` of every
//! obstacle term. Default 1 and 0.3 (the paper's best weight with StM as the base, Table III;
//! [`Weights::default`]). As in `scripts/rstp_learn/diffusion.py` `composed_eps`, the base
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

use std::cell::RefCell;
use std::path::{Path, PathBuf};
use std::time::Instant;

use rayon::prelude::*;

use rstp_proto::geometry::Obstacles;
use rstp_proto::picture::{Picture, PictureError, TrajStyle};
use rstp_proto::trajectory::TrajectoryError;
use rstp_proto::{Pose, Scene, Trajectory};
use serde::Serialize;

use crate::model::compose::{Composition, ModelId, ModelSet, Rule};
use crate::model::ddim::{DdimConfig, DdimError, Noise, ObstacleState, Sampler};
use crate::model::energy::{EnergyError, EnergyModel, LoadOptions};
use crate::pipeline::safety_filter::{
    self, BatchVerdict, CandidateCosts, FilterOutcome, SafetyFilterSettings,
};

/// Bundle name of the static unconditional model (StM).
pub const BASE_BUNDLE: &str = "stm";
/// Bundle name of the obstacle-conditioned model (DyM).
pub const OBSTACLE_BUNDLE: &str = "dym";
/// The default models folder (relative to the working directory).
pub const DEFAULT_MODELS_DIR: &str = "models";

/// How trained bundles are produced (appended to "model not found" errors).
pub const HOW_TO_MAKE_MODELS: &str = "train the models with `bash scripts/train-models.sh`, then export them with \
`PYTHONPATH=scripts .venv/bin/python -m rstp_learn.export --checkpoint out/runs/stm --out models/stm` \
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
    /// nu_i of every obstacle term. Default 1.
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
    /// `N_retry`, the batches drawn at most (overrides the filter's `n_retry`); `None`: the
    /// filter's ([`crate::pipeline::safety_filter::DEFAULT_N_RETRY`] by default).
    pub batches: Option<usize>,
    /// Wall-clock budget of one planning call: once spent, no rejected batch is extended and no
    /// further batch drawn (batch 0 always is), and the request stops with that reason. The
    /// server sets it (`serve --budget-ms`): a plan later than the car's lead and deadline is
    /// refused as stale anyway. `None` (default; `plan`, `eval`, `tables`): no budget, so the
    /// results do not depend on the machine's speed.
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
            batches: None,
            budget: None,
        }
    }
}

impl PlanSettings {
    /// The safety-filter settings a request runs with: `filter`, or else the planner's default
    /// ([`SafetyFilterSettings::rstp`]) at the models' time step `dt`; disabled for `no_filter`;
    /// `batches` as its `n_retry` when set.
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
        f
    }
}

/// "ok": a trajectory was chosen; "stop": every batch was rejected, the plan is empty.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum PlanStatus {
    Ok,
    Stop,
}

/// Timing breakdown (ms).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct TimingMs {
    /// DDIM sampling of every batch drawn (ONNX Runtime calls, the step arithmetic and the
    /// clearance guidance).
    pub inference: f64,
    /// The safety filter's evaluation of every batch (cost terms, clearances, decision).
    pub filter: f64,
    /// The whole request (conditions, sampling, filter, trajectory).
    pub total: f64,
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
    /// Every candidate of every batch drawn (poses every `dt`), for pictures.
    pub candidates: Vec<Vec<Vec<Pose>>>,
    /// Per batch and candidate (as `candidates`): the sampled candidate whose kinematic fit it is,
    /// `None` for the samples themselves.
    pub fit_of: Vec<Vec<Option<usize>>>,
    /// Per batch and candidate (as `candidates`): the candidate whose retiming it is ([`crate::pipeline::retime`]),
    /// `None` for the others.
    pub retime_of: Vec<Vec<Option<usize>>>,
    /// Per batch and candidate (as `candidates`): the candidate whose start splice it is
    /// ([`crate::pipeline::splice`]), `None` for the others.
    pub splice_of: Vec<Vec<Option<usize>>>,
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
        match (&self.escape, &self.wait) {
            (Some(e), _) if batch >= e.first_batch => e.duration_s,
            (_, Some(w)) if batch >= w.first_batch => w.wait_s,
            _ => 0.0,
        }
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
}

/// Every batch drawn in one request, with each candidate's origin (see [`PlanResult`]).
#[derive(Default)]
struct Drawn {
    candidates: Vec<Vec<Vec<Pose>>>,
    fit_of: Vec<Vec<Option<usize>>>,
    retime_of: Vec<Vec<Option<usize>>>,
    splice_of: Vec<Vec<Option<usize>>>,
}

impl Drawn {
    /// A new batch: the samples and their fits (`fit_of`), nothing retimed or spliced yet.
    fn push(&mut self, poses: Vec<Vec<Pose>>, fit_of: Vec<Option<usize>>) {
        self.retime_of.push(vec![None; poses.len()]);
        self.splice_of.push(vec![None; poses.len()]);
        self.candidates.push(poses);
        self.fit_of.push(fit_of);
    }

    /// The last batch's extension: `(i, poses)`, the retiming of its candidate `i`, then
    /// `(i, poses)`, the start splice of its candidate `i`.
    fn extend(&mut self, retimed: &[(usize, Vec<Pose>)], spliced: &[(usize, Vec<Pose>)]) {
        let (Some(c), Some(f), Some(r), Some(sp)) =
            (self.candidates.last_mut(), self.fit_of.last_mut(), self.retime_of.last_mut(), self.splice_of.last_mut())
        else {
            return;
        };
        for (is_splice, (i, poses)) in retimed.iter().map(|x| (false, x)).chain(spliced.iter().map(|x| (true, x))) {
            f.push(f.get(*i).copied().flatten());
            r.push((!is_splice).then_some(*i));
            sp.push(is_splice.then_some(*i));
            c.push(poses.clone());
        }
    }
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
    sampler: Sampler,
    base: ModelId,
    obstacle: Option<ModelId>,
    paths: ModelPaths,
    /// The start splicer of the last scene planned in (its distance field is built once per map).
    splicer: Option<CachedSplicer>,
}

/// A splicer with what it was built for.
#[derive(Debug)]
struct CachedSplicer {
    map: rstp_proto::map::StaticMap,
    vehicle: rstp_proto::Vehicle,
    bounds: rstp_proto::scene::Bounds,
    splicer: crate::pipeline::splice::Splicer,
}

/// The start splicer for `scene` with `settings` from `cache` (built on first use and kept while
/// the map, the vehicle, the bounds and the settings stay the same); `None` when splicing is off
/// or Hybrid A* cannot be set up on the map (logged: the plan goes on without splices).
fn cached_splicer<'a>(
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

    /// The composition for the scene's moving obstacles at `t0`.
    pub fn composition(
        &self,
        scene: &Scene,
        settings: &PlanSettings,
    ) -> Result<Composition, PlanError> {
        let w = settings.weights;
        w.check(settings.rule).map_err(PlanError::BadInput)?;
        let mut comp = Composition::base(self.base).with_rule(settings.rule);
        comp.base_weight = w.base;
        if scene.obstacles.is_empty() {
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
        for o in &scene.obstacles {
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

    /// One planning cycle from `start` to the scene's goal. Never panics; bad input is an error,
    /// a plan without an acceptable candidate is `status = Stop`. Where a moving box reaches the
    /// car standing at the start within the plan's horizon ([`crate::pipeline::escape::standing_threat`]),
    /// the escape is tried once the batches drawn from the start were all rejected
    /// ([`crate::pipeline::escape`]: a drive to a refuge and the plan from there, the whole of it through the
    /// tracking check): after the first [`crate::pipeline::escape::EscapeSettings::after_batches`] of them
    /// where the box comes within [`crate::pipeline::escape::EscapeSettings::imminent_s`] (then the rest of
    /// the N_retry batches from the start, if no escape helps), after all of them otherwise. Where
    /// no box reaches the standing car and all N_retry batches were rejected, the waits are tried
    /// ([`crate::pipeline::wait`]: the plan from the start a little later, the car standing until then).
    pub fn plan(
        &mut self,
        scene: &Scene,
        start: &Pose,
        settings: &PlanSettings,
    ) -> Result<PlanResult, PlanError> {
        let t_all = Instant::now();
        if settings.escape.enabled {
            settings.escape.validate().map_err(PlanError::BadInput)?;
        }
        if settings.wait.enabled {
            settings.wait.validate().map_err(PlanError::BadInput)?;
        }
        let dt = self.sampler.dt();
        let filter = settings.filter_settings(&scene.vehicle, dt);
        let spent = |now: Instant| settings.budget.is_some_and(|b| now.duration_since(t_all) >= b);
        // A box that reaches the car standing at the start within the plan's horizon: the escape
        // is tried after the first `escape.after_batches` rejected batches, before the rest; no
        // such box: the waits after all of them. (A bad start is refused by `plan_once`, whichever
        // way the request goes.)
        if !((settings.escape.enabled || settings.wait.enabled) && filter.enabled) || scene.obstacles.is_empty() {
            return self.plan_once(scene, start, settings);
        }
        let world = scene.static_world().map_err(|e| PlanError::Scene { scene: scene.name.clone(), what: e.to_string() })?;
        let obstacles = Obstacles::new(&world, &scene.obstacles);
        let horizon_s = self.sampler.horizon().saturating_sub(1) as f64 * dt;
        let threat = crate::pipeline::escape::standing_threat(&obstacles, &scene.vehicle, start, settings.t0, 0.0).filter(|&t| t <= horizon_s);
        // No box reaches the standing car: all N_retry batches from the start, then the waits.
        let Some(threat) = threat else {
            let first = self.plan_once(scene, start, settings)?;
            if first.status == PlanStatus::Ok || !settings.wait.enabled || spent(Instant::now()) {
                return Ok(first);
            }
            return self.wait(scene, start, settings, &filter, first, t_all);
        };
        if !settings.escape.enabled {
            return self.plan_once(scene, start, settings);
        }
        let n = filter.n_retry.max(1);
        let before = if threat <= settings.escape.imminent_s { settings.escape.after_batches.clamp(1, n) } else { n };
        let first = self.plan_once(scene, start, &PlanSettings { batches: Some(before), ..settings.clone() })?;
        if first.status == PlanStatus::Ok || spent(Instant::now()) {
            return Ok(first);
        }
        let escaped = self.escape(scene, &obstacles, start, settings, &filter, threat, first.batches, t_all)?;
        let (first, why) = match escaped {
            Ok((esc, report, then)) => {
                let mut all = append(first, then, t_all);
                all.trajectory = Some(safety_filter::to_trajectory(&esc, dt)?);
                all.escape = Some(report);
                return Ok(all);
            }
            Err(why) => (first, why),
        };
        // No escape: the rest of the batches from the start, as without one.
        let mut out = if before < n && !spent(Instant::now()) {
            let rest = PlanSettings {
                seed: settings.seed.wrapping_add(before as u64),
                batches: Some(n - before),
                budget: settings.budget.map(|b| b.saturating_sub(t_all.elapsed())),
                ..settings.clone()
            };
            let then = self.plan_once(scene, start, &rest)?;
            append(first, then, t_all)
        } else {
            first
        };
        if out.status == PlanStatus::Stop {
            out.escape_failure = Some(format!("a box reaches the car standing at the start after {threat:.2} s, and no escape was found: {why}"));
        }
        Ok(out)
    }

    /// The waits at `start` ([`crate::pipeline::wait`]) after `first`, the rejected batches drawn from there:
    /// for each wait in turn, the plan from `start` at `t0 + wait`, the car standing there until
    /// then; the first whose whole trajectory passes the tracking check is the plan, else `first`
    /// stops with `wait_failure` saying so.
    fn wait(
        &mut self,
        scene: &Scene,
        start: &Pose,
        settings: &PlanSettings,
        filter: &SafetyFilterSettings,
        first: PlanResult,
        t_all: Instant,
    ) -> Result<PlanResult, PlanError> {
        let spent = |now: Instant| settings.budget.is_some_and(|b| now.duration_since(t_all) >= b);
        let dt = self.sampler.dt();
        let batches = settings.wait.batches.min(filter.n_retry.max(1));
        // Fresh noise after every wait: the seeds after those drawn from the start.
        let mut seed = settings.seed.wrapping_add(first.batches as u64);
        let last_move = crate::pipeline::wait::scene_rests_at(&scene.obstacles);
        let mut tried = Vec::new();
        for steps in crate::pipeline::wait::steps(&settings.wait.waits_s, settings.t0, dt, last_move) {
            if spent(Instant::now()) {
                break;
            }
            let wait_s = steps as f64 * dt;
            tried.push(format!("{wait_s:.1}"));
            // The car standing at the start, a pose every step until the wait ends.
            let found = self.plan_after(scene, settings, filter, &vec![*start; steps + 1], seed, batches, t_all)?;
            seed = seed.wrapping_add(batches as u64);
            let Some((poses, then)) = found else { continue };
            tracing::info!(wait_s, "planned after waiting at the start");
            let report = WaitReport { wait_s, waits_tried: tried.len() - 1, first_batch: first.batches };
            let mut all = append(first, then, t_all);
            all.trajectory = Some(safety_filter::to_trajectory(&poses, dt)?);
            all.wait = Some(report);
            return Ok(all);
        }
        let mut out = first;
        out.timing_ms.total = t_all.elapsed().as_secs_f64() * 1e3;
        if !tried.is_empty() {
            out.wait_failure = Some(format!(
                "no box reaches the car standing at the start, and waiting there {} s gave no plan that passes the tracking check",
                tried.join(" / ")
            ));
        }
        Ok(out)
    }

    /// The request planned again from the last pose of `prefix` (poses every `dt` from the start,
    /// the car at rest at its end) at the scene time it ends, with at most `batches` batches from
    /// noise `seed`, and joined onto it: `Some((poses, plan))` (the whole trajectory from the start,
    /// and that plan) where the plan is ok and the whole of it passes the tracking check; `None`
    /// otherwise (an error of that request included: it is logged, and the caller tries on).
    #[allow(clippy::too_many_arguments)]
    fn plan_after(
        &mut self,
        scene: &Scene,
        settings: &PlanSettings,
        filter: &SafetyFilterSettings,
        prefix: &[Pose],
        seed: u64,
        batches: usize,
        t_all: Instant,
    ) -> Result<Option<(Vec<Pose>, PlanResult)>, PlanError> {
        let dt = self.sampler.dt();
        let Some(from) = prefix.last() else { return Ok(None) };
        let then_settings = PlanSettings {
            t0: settings.t0 + (prefix.len() - 1) as f64 * dt,
            seed,
            batches: Some(batches),
            budget: settings.budget.map(|b| b.saturating_sub(t_all.elapsed())),
            ..settings.clone()
        };
        let then = match self.plan_once(scene, from, &then_settings) {
            Ok(r) => r,
            Err(e) => {
                tracing::debug!(from = ?from, t0 = then_settings.t0, error = %e, "no plan from there");
                return Ok(None);
            }
        };
        let Some(route) = then.trajectory.as_ref().filter(|_| then.status == PlanStatus::Ok) else { return Ok(None) };
        let mut poses = prefix.to_vec();
        poses.extend(route.points.iter().skip(1).map(|p| Pose::new(p.x, p.y, p.yaw)));
        if let Err(why) = safety_filter::tracking_check(scene, settings.t0, &poses, dt, filter.tracking_margin.unwrap_or(0.0)) {
            tracing::debug!(from = ?from, t0 = then_settings.t0, why, "the way there and the plan from there fail the tracking check");
            return Ok(None);
        }
        Ok(Some((poses, then)))
    }

    /// The escape of a car standing at `start` in a moving box's way ([`crate::pipeline::escape`]): for each
    /// margin tier and each refuge, the plan from the refuge at the time of arrival; the first
    /// whose escape and plan together pass the tracking check gives `Ok((poses, report, plan))`
    /// (the poses of the whole trajectory, from the start), else `Err(why)`. `first_batch`: the
    /// batches already drawn from the start.
    #[allow(clippy::type_complexity, clippy::too_many_arguments)]
    fn escape(
        &mut self,
        scene: &Scene,
        obstacles: &Obstacles<'_>,
        start: &Pose,
        settings: &PlanSettings,
        filter: &SafetyFilterSettings,
        threat: f64,
        first_batch: usize,
        t_all: Instant,
    ) -> Result<Result<(Vec<Pose>, EscapeReport, PlanResult), String>, PlanError> {
        let spent = |now: Instant| settings.budget.is_some_and(|b| now.duration_since(t_all) >= b);
        let dt = self.sampler.dt();
        let mut search_ms = 0.0;
        let mut tried = 0usize;
        for tier in &settings.escape.tiers {
            if spent(Instant::now()) || tried >= settings.escape.max_plans {
                break;
            }
            let t_search = Instant::now();
            let escapes = crate::pipeline::escape::search(obstacles, &scene.vehicle, start, settings.t0, dt, &settings.escape, tier);
            search_ms += t_search.elapsed().as_secs_f64() * 1e3;
            tracing::info!(threat_s = threat, margin = tier.margin, refuges = escapes.len(), search_ms, "a box reaches the standing car: escape search");
            for esc in &escapes {
                if spent(Instant::now()) || tried >= settings.escape.max_plans {
                    break;
                }
                tried += 1;
                let batches = settings.escape.refuge_batches.min(filter.n_retry.max(1));
                let Some((poses, then)) = self.plan_after(scene, settings, filter, &esc.poses, settings.seed, batches, t_all)? else { continue };
                let report = EscapeReport {
                    refuge: esc.refuge,
                    duration_s: esc.duration_s,
                    threat_s: threat,
                    margin: tier.margin,
                    search_ms,
                    refuges_tried: tried - 1,
                    first_batch,
                };
                return Ok(Ok((poses, report, then)));
            }
        }
        Ok(Err(if tried == 0 {
            "every drive the escape search holds meets a wall or a box".to_string()
        } else {
            format!("the plans from its {tried} refuge(s) were empty or failed the tracking check")
        }))
    }

    /// One planning cycle from `start` at `settings.t0` (the module docs' steps 1-3), without the
    /// escape.
    fn plan_once(
        &mut self,
        scene: &Scene,
        start: &Pose,
        settings: &PlanSettings,
    ) -> Result<PlanResult, PlanError> {
        let t_all = Instant::now();
        check_start(scene, start, settings.t0)?;
        if !(settings.settle.is_finite() && settings.settle >= 0.0) {
            return Err(PlanError::BadInput(format!(
                "the goal-settling radius must be a finite number >= 0 m, got {}",
                settings.settle
            )));
        }
        if settings.ddim != *self.sampler.config() {
            return Err(PlanError::BadInput(format!(
                "the planner was loaded with {:?}, the request asks for {:?}",
                self.sampler.config(),
                settings.ddim
            )));
        }
        let comp = self.composition(scene, settings)?;
        let dt = self.sampler.dt();
        if settings.filter.is_none() {
            let default_dt = SafetyFilterSettings::rstp(&scene.vehicle).dt;
            if (default_dt - dt).abs() > 1e-12 {
                tracing::warn!(
                    filter_dt = default_dt,
                    model_dt = dt,
                    "the models' dt differs from the filter's default; using the models'"
                );
            }
        }
        let filter = settings.filter_settings(&scene.vehicle, dt);
        let world = scene.static_world().map_err(|e| PlanError::Scene {
            scene: scene.name.clone(),
            what: e.to_string(),
        })?;
        let obstacles = Obstacles::new(&world, &scene.obstacles);
        let t0 = settings.t0;
        let goal = scene.goal;
        let seed = settings.seed;
        let smoothing = settings.smoothing;
        let repair = settings.repair;
        let settle = settings.settle;
        // Without the filter (RSTP-NSF) the first candidate is taken as sampled: no fits to add.
        let fit = crate::pipeline::kinematic_fit::FitSettings { enabled: settings.fit.enabled && filter.enabled, ..settings.fit };
        let retime = crate::pipeline::retime::RetimeSettings { enabled: settings.retime.enabled && filter.enabled, ..settings.retime };
        let retime_limits = crate::pipeline::retime::Limits { max_yaw_step: filter.r_max * filter.dt, dt };
        // Splices are timed with the retiming's grid and limits, whether retiming is on or not.
        let splice_timing = crate::pipeline::retime::RetimeSettings { enabled: true, ..settings.retime };
        let splice = crate::pipeline::splice::SpliceSettings { enabled: settings.splice.enabled && filter.enabled, ..settings.splice.clone() };
        let splicer = cached_splicer(&mut self.splicer, scene, &splice);
        let norm = *self.sampler.normalisation();
        let horizon = self.sampler.horizon();
        let guide = crate::model::guidance::ClearanceGuide {
            obstacles: &obstacles,
            vehicle: &scene.vehicle,
            norm: &norm,
            t0,
            dt,
            settings: settings.guidance,
        };

        // Every batch's candidates with their origins, shared by the sampling and the extension.
        let drawn: RefCell<Drawn> = RefCell::new(Drawn::default());
        let mut inference_ms = 0.0;
        let sampler = &mut self.sampler;
        let t_cycle = Instant::now();
        let margin = filter.tracking_margin.unwrap_or(0.0);
        let outcome = safety_filter::run_filter_extended(
            |k| -> Result<Vec<Vec<Pose>>, DdimError> {
                let mut push = |i: usize, n: usize, x0: &mut [f32]| guide.apply(i, n, x0, horizon);
                let c = sampler.sample_guided(
                    &comp,
                    start,
                    &goal,
                    Noise::Seed(seed.wrapping_add(k as u64)),
                    false,
                    guide.settings.enabled().then_some(&mut push as crate::model::ddim::X0Guide<'_>),
                )?;
                inference_ms += c.timings.total_ms;
                // Each candidate on its own (in parallel, the results in the batch's order):
                // smoothed, repaired, settled, and its kinematic fit.
                let processed: Vec<(Vec<Pose>, crate::pipeline::kinematic_fit::Fit)> = c
                    .poses
                    .par_iter()
                    .map(|p| {
                        let smoothed = crate::pipeline::smoothing::smooth(p, smoothing);
                        let repaired =
                            crate::pipeline::repair::repair(&smoothed, t0, dt, &obstacles, &scene.vehicle, &repair);
                        let settled = crate::pipeline::settle::settle(&repaired, settle);
                        let fitted = crate::pipeline::kinematic_fit::fit(&settled, &scene.vehicle, dt, &fit);
                        (settled, fitted)
                    })
                    .collect();
                // The fits join the batch after the candidates they were fitted to (a fit that
                // was dropped is not added: its candidate is already there).
                let (mut poses, fits): (Vec<Vec<Pose>>, Vec<crate::pipeline::kinematic_fit::Fit>) = processed.into_iter().unzip();
                let mut origin: Vec<Option<usize>> = vec![None; poses.len()];
                for (i, f) in fits.into_iter().enumerate().filter(|(_, f)| f.used) {
                    poses.push(f.poses);
                    origin.push(Some(i));
                }
                drawn.borrow_mut().push(poses.clone(), origin);
                Ok(poses)
            },
            // A batch without an acceptable candidate gets a second chance before the next one is
            // drawn: the retimings of its samples and fits that meet a box (in parallel, in the
            // batch's order; each names its candidate, and a retimed fit keeps its sample).
            // Then their start splices: a drivable start manoeuvre joined onto each one's path.
            |_, batch: &[Vec<Pose>]| {
                let retimed: Vec<(usize, Vec<Pose>)> = batch
                    .par_iter()
                    .enumerate()
                    .filter_map(|(i, p)| {
                        crate::pipeline::retime::retime(p, t0, &obstacles, &scene.vehicle, &retime_limits, &retime).map(|r| (i, r))
                    })
                    .collect();
                let spliced: Vec<(usize, Vec<Pose>)> = match splicer {
                    Some(sp) => {
                        let mut all: Vec<(usize, Vec<Pose>)> = batch
                            .par_iter()
                            .enumerate()
                            .flat_map_iter(|(i, p)| {
                                sp.splices(p, t0, &obstacles, &scene.vehicle, &retime_limits, &splice_timing)
                                    .into_iter()
                                    .map(move |r| (i, r))
                            })
                            .collect();
                        // And the retimings' bends the car cannot make (their push off where a
                        // box comes to rest can tighten a bend).
                        let bends: Vec<(usize, Vec<Pose>)> = retimed
                            .par_iter()
                            .filter_map(|(i, r)| {
                                sp.bend_splice(r, t0, &obstacles, &scene.vehicle, &retime_limits, &splice_timing).map(|b| (*i, b))
                            })
                            .collect();
                        all.extend(bends);
                        all
                    }
                    None => Vec::new(),
                };
                drawn.borrow_mut().extend(&retimed, &spliced);
                retimed.into_iter().chain(spliced).map(|(_, r)| r).collect()
            },
            |poses: &[Pose]| safety_filter::tracking_check(scene, t0, poses, dt, margin),
            t0,
            &obstacles,
            &scene.vehicle,
            &filter,
            settings.budget.map(|b| t_all + b),
        )?;
        let Drawn { candidates, fit_of, retime_of, splice_of } = drawn.into_inner();
        let cycle_ms = t_cycle.elapsed().as_secs_f64() * 1e3;
        let mut filter_ms = (cycle_ms - inference_ms).max(0.0);

        let (status, trajectory, costs, chosen, rejections) = match outcome {
            FilterOutcome::Accepted {
                batch,
                index,
                verdict,
                poses,
            } => {
                let mut costs = verdict.costs.get(index).cloned();
                if costs.is_none() {
                    // RSTP-NSF: the filter did not evaluate; compute the chosen candidate's terms for
                    // the report only (within its batch).
                    let t = Instant::now();
                    let report = SafetyFilterSettings {
                        enabled: true,
                        ..filter.clone()
                    };
                    if let Some(b) = candidates.get(batch) {
                        let v = safety_filter::evaluate_batch(
                            b,
                            t0,
                            &obstacles,
                            &scene.vehicle,
                            &report,
                        );
                        costs = v.costs.get(index).cloned();
                    }
                    filter_ms += t.elapsed().as_secs_f64() * 1e3;
                }
                let traj = safety_filter::to_trajectory(&poses, dt)?;
                (
                    PlanStatus::Ok,
                    Some(traj),
                    costs,
                    Some(Chosen {
                        batch,
                        index,
                        fit_of: fit_of.get(batch).and_then(|o| o.get(index).copied().flatten()),
                        retime_of: retime_of.get(batch).and_then(|o| o.get(index).copied().flatten()),
                        splice_of: splice_of.get(batch).and_then(|o| o.get(index).copied().flatten()),
                    }),
                    Vec::new(),
                )
            }
            FilterOutcome::Stop { batches } => {
                let reasons = batches
                    .iter()
                    .map(|b: &BatchVerdict| b.reason.clone().unwrap_or_default())
                    .collect();
                (PlanStatus::Stop, None, None, None, reasons)
            }
        };
        let batches = candidates.len();
        let timing_ms = TimingMs {
            inference: inference_ms,
            filter: filter_ms,
            total: t_all.elapsed().as_secs_f64() * 1e3,
        };
        tracing::info!(
            status = ?status,
            batches,
            obstacles = comp.terms.len(),
            inference_ms = timing_ms.inference,
            filter_ms = timing_ms.filter,
            total_ms = timing_ms.total,
            "plan"
        );
        Ok(PlanResult {
            status,
            trajectory,
            costs,
            chosen,
            batches,
            retries: batches.saturating_sub(1),
            rejections,
            candidates,
            fit_of,
            retime_of,
            splice_of,
            timing_ms,
            obstacle_terms: comp.terms.len(),
            dt,
            escape: None,
            escape_failure: None,
            wait: None,
            wait_failure: None,
        })
    }
}

/// `a` followed by `b`, a later request of the same planning call: `b`'s batches after `a`'s (its
/// chosen batch renumbered), `b`'s outcome, both timings (the total from `t_all`). An escape
/// report of `b`'s is not kept.
fn append(mut a: PlanResult, b: PlanResult, t_all: Instant) -> PlanResult {
    let offset = a.batches;
    a.candidates.extend(b.candidates);
    a.fit_of.extend(b.fit_of);
    a.retime_of.extend(b.retime_of);
    a.splice_of.extend(b.splice_of);
    a.rejections.extend(b.rejections);
    a.batches += b.batches;
    a.retries = a.batches.saturating_sub(1);
    a.status = b.status;
    a.trajectory = b.trajectory;
    a.costs = b.costs;
    a.chosen = b.chosen.map(|c| Chosen { batch: c.batch + offset, ..c });
    a.timing_ms = TimingMs {
        inference: a.timing_ms.inference + b.timing_ms.inference,
        filter: a.timing_ms.filter + b.timing_ms.filter,
        total: t_all.elapsed().as_secs_f64() * 1e3,
    };
    a.escape_failure = b.escape_failure;
    a.wait_failure = b.wait_failure;
    a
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
    };
    pic.title(&format!(
        "{}: RSTP plan at t0 = {t0:.1} s ({status}, {} batch(es))",
        scene.name, r.batches
    ));
    let horizon_s = r
        .candidates
        .first()
        .and_then(|b| b.first())
        .map_or(0, Vec::len) as f64
        * r.dt;
    let ghosts: Vec<f64> = (0..)
        .map(|k| t0 + 2.0 * k as f64)
        // over the horizon, and not long after the last box has stopped (they would pile up)
        .take_while(|t| *t <= (t0 + horizon_s).min(scene.obstacles_end_time().max(t0) + 2.0) + 1e-9)
        .collect();
    pic.obstacle_ghosts(&ghosts);
    let mut first = true;
    for batch in &r.candidates {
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
        assert_eq!(a.chosen, Some(Chosen { batch: 0, index: 0, fit_of: None, retime_of: None, splice_of: None }));
        assert_eq!(
            (
                a.batches,
                a.retries,
                a.candidates.len(),
                a.candidates[0].len()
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
            .zip(&a.candidates[0][0])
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
        assert_ne!(r.candidates[0], r.candidates[1]);
        assert_ne!(r.candidates[1], r.candidates[2]);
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
}
