//! `rstp-server eval`: the paper's section IV metrics for one planner over a start set.
//!
//! For every start of the set (D_A or D_C, optionally a seeded subset), the planner plans to the
//! scene goal (planning runs one start at a time, so the timings are not disturbed by the
//! tracking), then the plan is tracked in closed loop (in parallel over the starts):
//!
//! * **F.Rate** = N_f / N: planning failures: the planner returned no plan (an error, "stop", no
//!   path within its budget, MPPI not reaching the goal), or the planned trajectory is not
//!   geometrically collision-free (the footprint at each planned point against the static map and
//!   the moving boxes at that point's time);
//! * **C.Rate** = (N_f + N_c) / N with N_c the tracked plans that collide (static map or moving
//!   box) during closed-loop tracking;
//! * **computation time** (s, every start, failures included) max / min / mean / var; for RSTP
//!   it includes the retries (replanning) of the safety filter;
//! * **tracking error** (m): per tracked plan the mean cross-track distance of the executed states
//!   to the plan's polyline; max / min / mean / var over the tracked plans;
//! * **M.RP** relative to the Hybrid A* baseline (BLM): (BLM − X) / BLM for the mean computation
//!   time and the mean tracking error ([`m_rp`]; the Markdown tables fill it in when the BLM row is
//!   given).
//!
//! Trackers ([`Tracker`]): `mpc`, the paper's MPC of eq. (mpc) in reference-tracking form
//! (gamma = 0, the static-scene weights, one reference speed, see [`mpc_track`]), on the exact
//! model — the paper's kinematic-feasibility check; `pure-pursuit`, the onboard tracker in the
//! simulated car (50 Hz, actuator limits, optional localization noise) — what the real car runs.
//! Variances are population variances; an empty sample gives null.
//!
//! Also here: [`quality_gate`] (how often the models' raw samples pass, `rstp-server gate`),
//! [`tables`] (the paper's Tables II-IV), [`family`] (`eval --scenes DIR`: a scene family per scene
//! and overall) and [`cli`]. [`build_planner`] builds every planner by
//! name (the service builds its planner with it too). May use everything but `crate::service`.

pub mod mpc_track;
pub mod cli;
pub mod tables;
pub mod quality_gate;
pub mod family;

use crate::classical::astar::{AStarConfig, AStarPlanner};
use crate::classical::hybrid_astar::HybridAStarConfig;
use crate::mpc::MpcSettings;
use crate::classical::mppi::{MppiConfig, MppiPlanner};
use crate::classical::ompl::{OmplConfig, OmplKind, OmplPlanner};
use crate::pipeline::plan::{ModelPaths, PlanSettings};
use crate::classical::planner::{HybridAStarPlanner, PlanOutcome, PlanQuery, Planner, SpeedProfile};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use rstp_onboard::track::{run_tracking, TrackOptions};
use rstp_onboard::NoiseConfig;
use rstp_proto::geometry::{Obstacles, StaticWorld};
use rstp_proto::{Pose, Scene, TrajPoint, Trajectory};
use serde::{Deserialize, Serialize};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::str::FromStr;

/// Errors of setting up an evaluation.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error("unknown planner {0:?}: use one of hybrid-astar, astar, mppi, rrtstar, bitstar, rstp, rstp-nsf, diffuser")]
    UnknownPlanner(String),
    #[error("unknown tracker {0:?}: use mpc or pure-pursuit")]
    UnknownTracker(String),
    #[error("planner {planner}: {why}")]
    Planner { planner: String, why: String },
    #[error("scene: {0}")]
    Scene(String),
    #[error("{path}: {why}")]
    Io { path: String, why: String },
    #[error("the start set is empty")]
    NoStarts,
}

/// The planners of the evaluation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum PlannerName {
    #[value(name = "hybrid-astar", alias = "blm", alias = "hybrid_astar")]
    HybridAStar,
    #[value(name = "astar")]
    AStar,
    Mppi,
    #[value(name = "rrtstar")]
    RrtStar,
    #[value(name = "bitstar")]
    BitStar,
    Rstp,
    RstpNsf,
    Diffuser,
}

impl PlannerName {
    pub const ALL: [PlannerName; 8] = [
        PlannerName::HybridAStar,
        PlannerName::AStar,
        PlannerName::Mppi,
        PlannerName::RrtStar,
        PlannerName::BitStar,
        PlannerName::Rstp,
        PlannerName::RstpNsf,
        PlannerName::Diffuser,
    ];

    /// The CLI name.
    pub fn name(self) -> &'static str {
        match self {
            PlannerName::HybridAStar => "hybrid-astar",
            PlannerName::AStar => "astar",
            PlannerName::Mppi => "mppi",
            PlannerName::RrtStar => "rrtstar",
            PlannerName::BitStar => "bitstar",
            PlannerName::Rstp => "rstp",
            PlannerName::RstpNsf => "rstp-nsf",
            PlannerName::Diffuser => "diffuser",
        }
    }

    /// The row label of the tables.
    pub fn label(self) -> &'static str {
        match self {
            PlannerName::HybridAStar => "Hybrid A* (BLM)",
            PlannerName::AStar => "A*",
            PlannerName::Mppi => "MPPI",
            PlannerName::RrtStar => "OMPL RS-RRT*",
            PlannerName::BitStar => "OMPL RS-BIT*",
            PlannerName::Rstp => "RSTP",
            PlannerName::RstpNsf => "RSTP-NSF",
            PlannerName::Diffuser => "Diffuser",
        }
    }
}

impl FromStr for PlannerName {
    type Err = EvalError;
    fn from_str(s: &str) -> Result<Self, EvalError> {
        let norm = s.trim().to_ascii_lowercase().replace('_', "-");
        PlannerName::ALL
            .into_iter()
            .find(|p| p.name() == norm || (norm == "blm" && *p == PlannerName::HybridAStar))
            .ok_or_else(|| EvalError::UnknownPlanner(s.to_string()))
    }
}

/// The closed-loop tracker.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Tracker {
    Mpc,
    #[value(alias = "pure_pursuit", alias = "pp")]
    PurePursuit,
}

impl Tracker {
    pub fn name(self) -> &'static str {
        match self {
            Tracker::Mpc => "mpc",
            Tracker::PurePursuit => "pure-pursuit",
        }
    }
}

impl FromStr for Tracker {
    type Err = EvalError;
    fn from_str(s: &str) -> Result<Self, EvalError> {
        match s.trim() {
            "mpc" => Ok(Tracker::Mpc),
            "pure-pursuit" | "pure_pursuit" | "pp" => Ok(Tracker::PurePursuit),
            _ => Err(EvalError::UnknownTracker(s.to_string())),
        }
    }
}

/// Where the learned models are (for rstp, rstp-nsf, diffuser).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ModelSources {
    /// StM (+ DyM) bundles for RSTP / RSTP-NSF.
    pub rstp: Option<ModelPaths>,
    /// The plain Diffuser's bundle.
    pub diffuser: Option<PathBuf>,
    /// ONNX Runtime threads per call.
    pub intra_threads: usize,
    /// ONNX Runtime sessions per model (`None`: the machine's cores, at most 8).
    pub sessions: Option<usize>,
}

/// Settings of a run.
#[derive(Debug, Clone)]
pub struct EvalConfig {
    pub planner: PlannerName,
    pub tracker: Tracker,
    pub profile: SpeedProfile,
    pub hybrid_astar: HybridAStarConfig,
    pub astar: AStarConfig,
    pub mppi: MppiConfig,
    pub ompl: OmplConfig,
    pub plan: PlanSettings,
    pub models: ModelSources,
    /// Localization noise of the pure-pursuit run's simulated car (m and rad).
    pub noise: f64,
    pub seed: u64,
    /// The MPC tracker's reference speed (m/s).
    pub mpc_v_ref: f64,
    /// Tracking threads (0: all cores).
    pub threads: usize,
    /// Requests per start (`eval --requests K`, default 1): where a request stops, the car,
    /// standing at the start, asks again [`REQUEST_PERIOD_S`] later (or when the answer came, if
    /// that is later) from the scene time it has then reached, as the car does under `serve`'s
    /// budget; a start fails when all K stop. The plan tracked stands still until its request.
    pub requests: usize,
    /// Record the run (`eval --record FILE.mcap`, [`crate::record`]): every request as `plan
    /// --record` records one and the tracked run of the car, start k of the run on its own span
    /// of the recording's clock ([`RECORD_SPAN_S`]). It changes no result. None: not recorded.
    pub record: Option<rstp_proto::record::Recorder>,
}

/// The span of each start in an `eval --record` recording (s): start k (of the starts evaluated,
/// in order) at k × `RECORD_SPAN_S` after the recording's first message, its requests at that
/// origin + their scene time `t0`, its tracked run at the origin + the run's time (cut at the span).
pub const RECORD_SPAN_S: f64 = 60.0;

/// The car's request period (s): it asks at 5 Hz (`rstp_onboard::run::RunOptions::replan_hz`).
pub const REQUEST_PERIOD_S: f64 = 0.2;

impl EvalConfig {
    pub fn new(planner: PlannerName, tracker: Tracker) -> Self {
        Self {
            planner,
            tracker,
            profile: SpeedProfile::default(),
            hybrid_astar: HybridAStarConfig::default(),
            astar: AStarConfig::default(),
            mppi: MppiConfig::default(),
            ompl: OmplConfig::default(),
            plan: PlanSettings::default(),
            models: ModelSources { intra_threads: 1, ..ModelSources::default() },
            noise: 0.0,
            seed: 0,
            mpc_v_ref: 0.8,
            threads: 0,
            requests: 1,
            record: None,
        }
    }
}

/// Build the planner of `cfg` for `scene`.
pub fn build_planner(scene: &Scene, cfg: &EvalConfig) -> Result<Box<dyn Planner>, EvalError> {
    let name = cfg.planner;
    let err = |why: String| EvalError::Planner { planner: name.name().into(), why };
    Ok(match name {
        PlannerName::HybridAStar => {
            Box::new(HybridAStarPlanner::new(scene, cfg.hybrid_astar.clone(), cfg.profile).map_err(|e| err(e.to_string()))?)
        }
        PlannerName::AStar => Box::new(AStarPlanner::new(scene, cfg.astar.clone(), cfg.profile).map_err(|e| err(e.to_string()))?),
        PlannerName::Mppi => {
            let mppi = MppiConfig { seed: cfg.seed, ..cfg.mppi.clone() };
            let astar = AStarConfig { clearance_weight: MppiPlanner::warm_start_astar().clearance_weight, ..cfg.astar.clone() };
            Box::new(MppiPlanner::new(scene, mppi, astar).map_err(|e| err(e.to_string()))?)
        }
        PlannerName::RrtStar | PlannerName::BitStar => {
            let kind = if name == PlannerName::RrtStar { OmplKind::RrtStar } else { OmplKind::BitStar };
            let ompl = OmplConfig { seed: cfg.seed, ..cfg.ompl.clone() };
            Box::new(
                OmplPlanner::new(scene, kind, ompl, cfg.profile, crate::classical::ompl::default_python(), crate::classical::ompl::default_script())
                    .map_err(|e| err(e.to_string()))?,
            )
        }
        PlannerName::Rstp | PlannerName::RstpNsf | PlannerName::Diffuser => {
            let opts = crate::model::energy::LoadOptions { intra_threads: cfg.models.intra_threads, sessions: cfg.models.sessions.unwrap_or_else(crate::model::energy::default_sessions), ..Default::default() };
            let (paths, variant) = match name {
                PlannerName::Diffuser => {
                    let base = cfg.models.diffuser.clone().ok_or_else(|| {
                        err("no Diffuser bundle: pass --diffuser FILE (the plain model's manifest; models/diffuser/ when exported)".into())
                    })?;
                    (ModelPaths { base, obstacle: None, obstacle_looked: Vec::new() }, crate::pipeline::planner::Variant::Diffuser)
                }
                _ => {
                    let paths = cfg.models.rstp.clone().ok_or_else(|| err("no model bundles (pass --models DIR or --base/--obstacle-model)".into()))?;
                    (paths, if name == PlannerName::Rstp { crate::pipeline::planner::Variant::Rstp } else { crate::pipeline::planner::Variant::Nsf })
                }
            };
            let settings = PlanSettings { seed: cfg.seed, ..cfg.plan.clone() };
            let planner = crate::pipeline::planner::RstpAdapter::load(scene, &paths, &opts, settings, variant).map_err(|e| err(e.to_string()))?;
            // Under a budget, the first request must find the sampler as `serve` has it: warm,
            // and knowing its own speed.
            if cfg.plan.budget.is_some() {
                planner.warm_up();
            }
            Box::new(planner)
        }
    })
}

/// A start of the set (its index in the file and the pose).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Start {
    pub index: usize,
    pub pose: Pose,
}

/// All starts, or `limit` of them drawn with `seed` (in file order).
pub fn select_starts(poses: &[Pose], limit: Option<usize>, seed: u64) -> Vec<Start> {
    let mut idx: Vec<usize> = (0..poses.len()).collect();
    if let Some(n) = limit.filter(|&n| n < poses.len()) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        idx.shuffle(&mut rng);
        idx.truncate(n);
        idx.sort_unstable();
    }
    idx.into_iter().map(|index| Start { index, pose: poses[index] }).collect()
}

/// One start's result (a CSV row).
#[derive(Debug, Clone, Serialize)]
pub struct StartRecord {
    pub index: usize,
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
    /// A collision-free plan came back.
    pub planned: bool,
    /// Why not (planner failure, or "plan collides ...").
    pub failure: Option<String>,
    pub ct_s: f64,
    /// The warm start's share of `ct_s` (MPPI: A*), if any.
    pub ws_s: Option<f64>,
    pub plan_points: usize,
    pub plan_duration_s: f64,
    pub plan_length_m: f64,
    pub plan_gear_shifts: usize,
    /// Minimum footprint clearance along the plan (m, capped at 1).
    pub plan_min_clearance_m: f64,
    pub tracked: bool,
    pub tracking_collision: bool,
    pub tracking_outcome: String,
    pub tracking_error_mean_m: f64,
    pub tracking_error_max_m: f64,
    pub reached_goal: bool,
    pub tracking_min_clearance_m: f64,
    /// Where the tracked run ended: distance (m) and heading error (deg) to the scene goal (NaN
    /// when not tracked).
    pub tracking_goal_distance_m: f64,
    pub tracking_goal_yaw_error_deg: f64,
    /// The plan is the kinematic fit of a sample, not a sample (RSTP, `crate::pipeline::kinematic_fit`).
    pub plan_from_fit: bool,
    /// The plan is a retiming of a sample or fit (RSTP, `crate::pipeline::retime`).
    pub plan_from_retime: bool,
    /// The plan is a start splice of a sample or fit (RSTP, `crate::pipeline::splice`).
    pub plan_from_splice: bool,
    /// The plan begins with an escape from a moving box's way (RSTP, `crate::pipeline::escape`).
    pub plan_from_escape: bool,
    /// The plan begins with a wait at the start (RSTP, `crate::pipeline::wait`).
    pub plan_from_wait: bool,
    /// The plan is or descends from a sample warm-started from a route guide (RSTP,
    /// `crate::pipeline::route`).
    #[serde(default)]
    pub plan_from_route: bool,
    /// The plan is the tracking compensation of a candidate (RSTP, `crate::pipeline::compensate`):
    /// its source is that candidate's.
    #[serde(default)]
    pub plan_compensated: bool,
    /// When a moving box first touches the car standing at its start (s after the plan's start,
    /// [`box_reaches_standing`]; NaN when none ever does): how long a start in a box's way has
    /// to get out of it, whatever the planner.
    pub box_reaches_start_s: f64,
    /// Why each batch of a failed request was rejected (RSTP: the safety filter's reasons).
    #[serde(skip)]
    pub batch_rejections: Vec<String>,
}

/// max / min / mean / var of a sample (null when empty).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Stats {
    pub max: Option<f64>,
    pub min: Option<f64>,
    pub mean: Option<f64>,
    pub var: Option<f64>,
}

impl Stats {
    pub fn of(values: &[f64]) -> Self {
        let v: Vec<f64> = values.iter().copied().filter(|x| x.is_finite()).collect();
        if v.is_empty() {
            return Self { max: None, min: None, mean: None, var: None };
        }
        let n = v.len() as f64;
        let mean = v.iter().sum::<f64>() / n;
        let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n;
        Self {
            max: Some(v.iter().copied().fold(f64::MIN, f64::max)),
            min: Some(v.iter().copied().fold(f64::MAX, f64::min)),
            mean: Some(mean),
            var: Some(var),
        }
    }
}

/// The `--json` summary.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Summary {
    pub planner: String,
    pub label: String,
    pub scene: String,
    pub starts: String,
    pub tracker: String,
    pub n: usize,
    pub failures: usize,
    pub collisions: usize,
    pub f_rate: f64,
    pub c_rate: f64,
    pub ct_s: Stats,
    /// Mean warm-start time (s), for planners that have one.
    pub ws_mean_s: Option<f64>,
    pub tracking_error_m: Stats,
    /// Tracked plans that reached the goal.
    pub reached_goal: usize,
    pub tracked: usize,
    /// Planned starts whose plan is the kinematic fit of a sample (RSTP).
    pub plans_from_fits: usize,
    /// Planned starts whose plan is a retiming (RSTP).
    pub plans_from_retimes: usize,
    /// Planned starts whose plan is a start splice (RSTP).
    pub plans_from_splices: usize,
    /// Planned starts whose plan begins with an escape from a moving box's way (RSTP).
    #[serde(default)]
    pub plans_from_escapes: usize,
    /// Planned starts whose plan begins with a wait at the start (RSTP).
    #[serde(default)]
    pub plans_from_waits: usize,
    /// Failed starts that a moving box reaches while the car stands there, and the times (s)
    /// at which it does, soonest first ([`StartRecord::box_reaches_start_s`]).
    #[serde(default)]
    pub failures_box_reaches_start_s: Vec<f64>,
    pub seed: u64,
    pub limit: Option<usize>,
    /// How the failures split by reason (first words of the message).
    pub failure_reasons: std::collections::BTreeMap<String, usize>,
    /// How the rejected batches of the failed requests split by reason (RSTP's safety filter:
    /// first words of each batch's reason).
    #[serde(default)]
    pub batch_rejections: std::collections::BTreeMap<String, usize>,
    pub tracking_outcomes: std::collections::BTreeMap<String, usize>,
}

/// (BLM − X) / BLM.
pub fn m_rp(blm: Option<f64>, x: Option<f64>) -> Option<f64> {
    match (blm, x) {
        (Some(b), Some(x)) if b != 0.0 => Some((b - x) / b),
        _ => None,
    }
}

/// Minimum footprint clearance (capped at `cap`) of a trajectory against the static map and the
/// moving boxes at each point's time.
pub fn plan_min_clearance(scene: &Scene, world: &StaticWorld, traj: &Trajectory, cap: f64) -> f64 {
    let obstacles = Obstacles::new(world, &scene.obstacles);
    traj.points.iter().map(|p| obstacles.clearance(&scene.vehicle, &p.pose(), p.t, cap)).fold(cap, f64::min)
}

/// Changes of the sign of the speed along a trajectory (stops in between ignored).
pub fn gear_shifts(traj: &Trajectory) -> usize {
    let mut last = 0.0f64;
    let mut shifts = 0;
    for p in &traj.points {
        if p.v.abs() > 1e-6 {
            if last != 0.0 && p.v.signum() != last {
                shifts += 1;
            }
            last = p.v.signum();
        }
    }
    shifts
}

/// The planned part of one start (before tracking).
struct Planned {
    record: StartRecord,
    traj: Option<Trajectory>,
}

/// Step (s) of the scan of [`box_reaches_standing`].
pub const BOX_REACH_STEP_S: f64 = crate::pipeline::escape::STANDING_SCAN_S;

/// The first time (s, a multiple of [`BOX_REACH_STEP_S`] from scene time 0) at which one of
/// `scene`'s moving boxes touches the footprint of the car standing at `pose`, scanned until the
/// last box has come to rest; `None` when none ever does ([`crate::pipeline::escape::standing_threat`]).
pub fn box_reaches_standing(scene: &Scene, world: &StaticWorld, pose: &Pose) -> Option<f64> {
    crate::pipeline::escape::standing_threat(&Obstacles::new(world, &scene.obstacles), &scene.vehicle, pose, 0.0, 0.0)
}

/// One start's place in an `eval --record` recording: the start's frame (`start<index>`, the
/// vehicle of its plan events) and the origin of its span (the stamp of its scene time 0).
struct RecordAt<'a> {
    rec: &'a rstp_proto::record::Recorder,
    vehicle: String,
    origin: f64,
}

impl RecordAt<'_> {
    /// One request and the planner's answer: the plan (cleared by a failure), the plan event
    /// (`planner`, the start, the attempt, the query's `t0`, the outcome) and, where the planner
    /// kept a trace, the candidates, boxes, timings and stages as `plan --record` has them.
    fn request(&self, scene: &Scene, planner: &dyn Planner, start: &Start, q: &PlanQuery, out: &PlanOutcome, trace: Option<crate::classical::planner::PlanTrace>) {
        let points = match (&out.failure, &out.trajectory) {
            (None, Some(t)) => t.points.clone(),
            _ => Vec::new(),
        };
        let event = serde_json::json!({
            "vehicle": self.vehicle,
            "request_id": q.attempt,
            "planner": planner.name(),
            "start": start.index,
            "attempt": q.attempt,
            "t0": q.t0,
            "status": if points.is_empty() { "stop" } else { "ok" },
            "reason": out.failure,
            "planning_ms": out.planning_time.as_secs_f64() * 1e3,
            "stats": out.stats,
            "trajectory": crate::classical::planner::rebase(points.clone()),
        });
        let planned = trace.map(|t| crate::record::Planned { scene: scene.clone(), settings: t.settings, result: t.result });
        let key = crate::record::request_key(&self.vehicle, u64::from(q.attempt));
        crate::record::evaluated(self.rec, &key, event, &points, &scene.obstacles, planned, (self.origin, q.t0));
    }
}

/// Plans from `start`, asking up to `requests` times ([`EvalConfig::requests`]): the last answer
/// (its trajectory from the scene time of its request) and the time from the first request to it
/// (s). With `rec`, every request is recorded (the planner asked for its trace).
fn plan_requests(scene: &Scene, planner: &dyn Planner, start: &Start, requests: usize, rec: Option<&RecordAt>) -> (PlanOutcome, f64) {
    let ask = |q: PlanQuery| match rec {
        None => planner.plan(&q),
        Some(r) => {
            let (out, trace) = planner.plan_traced(&q);
            r.request(scene, planner, start, &q, &out, trace);
            out
        }
    };
    let mut waited = 0.0;
    let mut out = ask(PlanQuery { start: start.pose, goal: scene.goal, t0: 0.0, attempt: 0 });
    for attempt in 1..requests.max(1) {
        if out.failure.is_none() && out.trajectory.is_some() {
            break;
        }
        waited += out.planning_time.as_secs_f64().max(REQUEST_PERIOD_S);
        let attempt = u32::try_from(attempt).unwrap_or(u32::MAX);
        out = ask(PlanQuery { start: start.pose, goal: scene.goal, t0: waited, attempt });
    }
    let ct = waited + out.planning_time.as_secs_f64();
    (out, ct)
}

/// `traj` (scene times from its request's `t0`) after the car stood at its first pose from scene
/// time 0: standing points every 0.1 s before it (none for a plan from time 0).
fn after_standing(traj: Trajectory) -> Trajectory {
    let Some(first) = traj.points.first().copied().filter(|p| p.t > 1e-9) else { return traj };
    let standing = (0..).map(|k| k as f64 * 0.1).take_while(|&t| t < first.t - 1e-9).map(|t| TrajPoint { t, v: 0.0, ..first });
    Trajectory::new(standing.chain(traj.points.iter().copied()).collect())
}

fn plan_one(scene: &Scene, world: &StaticWorld, planner: &dyn Planner, start: &Start, requests: usize, rec: Option<&RecordAt>) -> Planned {
    let (out, ct) = plan_requests(scene, planner, start, requests, rec);
    let ws = out.stats.get("warm_start_s").and_then(|v| v.as_f64());
    let mut record = StartRecord {
        index: start.index,
        x: start.pose.x,
        y: start.pose.y,
        yaw: start.pose.yaw,
        planned: false,
        failure: None,
        ct_s: ct,
        ws_s: ws,
        plan_points: 0,
        plan_duration_s: f64::NAN,
        plan_length_m: f64::NAN,
        plan_gear_shifts: 0,
        plan_min_clearance_m: f64::NAN,
        tracked: false,
        tracking_collision: false,
        tracking_outcome: String::new(),
        tracking_error_mean_m: f64::NAN,
        tracking_error_max_m: f64::NAN,
        reached_goal: false,
        tracking_min_clearance_m: f64::NAN,
        tracking_goal_distance_m: f64::NAN,
        tracking_goal_yaw_error_deg: f64::NAN,
        plan_from_fit: out.stats.get("chosen_fit").and_then(|v| v.as_bool()).unwrap_or(false),
        plan_from_retime: out.stats.get("chosen_retime").and_then(|v| v.as_bool()).unwrap_or(false),
        plan_from_splice: out.stats.get("chosen_splice").and_then(|v| v.as_bool()).unwrap_or(false),
        plan_from_escape: out.stats.get("escape").is_some_and(|v| !v.is_null()),
        plan_from_wait: out.stats.get("wait").is_some_and(|v| !v.is_null()),
        plan_from_route: out.stats.get("chosen_route").and_then(|v| v.as_bool()).unwrap_or(false),
        plan_compensated: out.stats.get("chosen_compensated").and_then(|v| v.as_bool()).unwrap_or(false),
        box_reaches_start_s: box_reaches_standing(scene, world, &start.pose).unwrap_or(f64::NAN),
        batch_rejections: out
            .stats
            .get("rejections")
            .and_then(|v| v.as_array())
            .map(|a| a.iter().filter_map(|m| m.as_str().map(str::to_string)).collect())
            .unwrap_or_default(),
    };
    let traj = match (out.failure, out.trajectory) {
        (Some(f), _) => {
            record.failure = Some(f);
            None
        }
        (None, None) => {
            record.failure = Some("empty plan".into());
            None
        }
        (None, Some(t)) if t.len() < 2 || t.validate().is_err() => {
            record.failure = Some(format!("invalid plan: {:?}", t.validate().err()));
            None
        }
        (None, Some(t)) => Some(after_standing(t)),
    };
    let Some(traj) = traj else { return Planned { record, traj: None } };
    let clearance = plan_min_clearance(scene, world, &traj, 1.0);
    record.plan_points = traj.len();
    record.plan_duration_s = traj.duration();
    record.plan_length_m = traj.path_length();
    record.plan_gear_shifts = gear_shifts(&traj);
    record.plan_min_clearance_m = clearance;
    if clearance <= 0.0 {
        record.failure = Some("plan collides (footprint touches the map or a moving box)".into());
        return Planned { record, traj: None };
    }
    record.planned = true;
    Planned { record, traj: Some(traj) }
}

/// Tracks `traj` with the run's tracker into `rec`; with `keep`, returns the car's run (its poses
/// and speeds every 0.1 s or more, times from the plan's first point) for a recording.
fn track_one(scene: &Scene, world: &StaticWorld, cfg: &EvalConfig, rec: &mut StartRecord, traj: &Trajectory, keep: bool) -> Vec<TrajPoint> {
    let mut driven = Vec::new();
    rec.tracked = true;
    match cfg.tracker {
        Tracker::Mpc => {
            let mut settings = MpcSettings::static_scene();
            settings.collision_check = crate::mpc::CollisionCheck::Both;
            let max_time = traj.duration() + 20.0;
            let run = mpc_track::track(scene, world, traj, &settings, cfg.mpc_v_ref, max_time);
            let errors = mpc_track::cross_track_errors(traj, &run.states[1.min(run.states.len())..]);
            let e = Stats::of(&errors);
            rec.tracking_error_mean_m = e.mean.unwrap_or(0.0);
            rec.tracking_error_max_m = e.max.unwrap_or(0.0);
            rec.tracking_collision = run.outcome.is_collision();
            rec.reached_goal = run.outcome == mpc_track::MpcOutcome::Goal;
            rec.tracking_outcome = serde_json::to_value(run.outcome).ok().and_then(|v| v.as_str().map(String::from)).unwrap_or_default();
            rec.tracking_min_clearance_m = run.min_clearance;
            if let Some(last) = run.states.last() {
                rec.tracking_goal_distance_m = last.pose().distance(&scene.goal);
                rec.tracking_goal_yaw_error_deg = rstp_proto::pose::wrap_angle(last.yaw - scene.goal.yaw).abs().to_degrees();
            }
            if keep {
                let points = run.states.iter().enumerate().map(|(i, s)| TrajPoint { t: i as f64 * run.ts, x: s.x, y: s.y, yaw: s.yaw, v: s.v });
                driven = thin(points);
            }
        }
        Tracker::PurePursuit => {
            let mut opts = TrackOptions::default();
            opts.sim.noise = NoiseConfig { sigma_xy: cfg.noise, sigma_yaw: cfg.noise };
            opts.sim.seed = cfg.seed.wrapping_add(rec.index as u64);
            match run_tracking(scene, traj, &opts) {
                Ok(r) => {
                    rec.tracking_error_mean_m = r.tracking_error_m.mean;
                    rec.tracking_error_max_m = r.tracking_error_m.max;
                    rec.tracking_collision = r.collision.is_some();
                    rec.reached_goal = r.reached_goal;
                    rec.tracking_outcome = serde_json::to_value(r.outcome).ok().and_then(|v| v.as_str().map(String::from)).unwrap_or_default();
                    rec.tracking_min_clearance_m = r.min_clearance_m;
                    rec.tracking_goal_distance_m = r.goal_distance_m;
                    rec.tracking_goal_yaw_error_deg = r.goal_yaw_error_deg;
                    if keep {
                        driven = thin(r.executed.points.into_iter());
                    }
                }
                Err(e) => {
                    rec.tracked = false;
                    rec.tracking_outcome = format!("error: {e}");
                }
            }
        }
    }
    driven
}

/// A run's points every 0.1 s or more (the last one kept), inside its recording span.
fn thin(points: impl Iterator<Item = TrajPoint>) -> Vec<TrajPoint> {
    let mut out: Vec<TrajPoint> = Vec::new();
    let mut last = None;
    for p in points.take_while(|p| p.t < RECORD_SPAN_S) {
        if out.last().is_none_or(|q| p.t - q.t >= 0.1 - 1e-9) {
            out.push(p);
            last = None;
        } else {
            last = Some(p);
        }
    }
    out.extend(last);
    out
}

/// Plan from every start (one at a time), then track the plans (in parallel); `progress` is
/// called with the number of starts done in each phase.
pub fn run(
    scene: &Scene,
    starts: &[Start],
    planner: &dyn Planner,
    cfg: &EvalConfig,
    progress: &(dyn Fn(&str, usize) + Sync),
) -> Result<Vec<StartRecord>, EvalError> {
    if starts.is_empty() {
        return Err(EvalError::NoStarts);
    }
    let world = scene.static_world().map_err(|e| EvalError::Scene(e.to_string()))?;
    // The recording's clock: the map and goal at `base`, start k from `base + k × span`.
    let base = rstp_proto::wire::now_stamp().floor();
    if let Some(rec) = &cfg.record {
        rec.scene(scene, base);
    }
    let record_at = |k: usize, s: &Start| {
        let rec = cfg.record.as_ref()?;
        Some(RecordAt { rec, vehicle: format!("start{}", s.index), origin: base + k as f64 * RECORD_SPAN_S })
    };
    let mut planned = Vec::with_capacity(starts.len());
    for (k, s) in starts.iter().enumerate() {
        let at = record_at(k, s);
        if let Some(at) = &at {
            at.rec.car_pose(&at.vehicle, &scene.vehicle, s.pose, 0.0, at.origin);
        }
        planned.push(plan_one(scene, &world, planner, s, cfg.requests, at.as_ref()));
        progress("plan", k + 1);
    }
    let done = std::sync::atomic::AtomicUsize::new(0);
    let track_all = || {
        planned
            .into_par_iter()
            .zip(starts.par_iter().enumerate())
            .map(|(mut p, (k, s))| {
                if let Some(t) = &p.traj {
                    let at = record_at(k, s);
                    let driven = track_one(scene, &world, cfg, &mut p.record, t, at.is_some());
                    if let Some(at) = at {
                        at.rec.car_run(&at.vehicle, &scene.vehicle, driven, at.origin);
                    }
                }
                let n = done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
                progress("track", n);
                p.record
            })
            .collect::<Vec<_>>()
    };
    let records = if cfg.threads > 0 {
        match rayon::ThreadPoolBuilder::new().num_threads(cfg.threads).build() {
            Ok(pool) => pool.install(track_all),
            Err(_) => track_all(),
        }
    } else {
        track_all()
    };
    Ok(records)
}

/// A failure message without its numbers and parenthesised details, for counting reasons.
pub(crate) fn reason_key(msg: &str) -> String {
    let head = msg.split('(').next().unwrap_or(msg);
    let words: Vec<&str> = head
        .split_whitespace()
        .filter(|w| !w.trim_matches(|c: char| c == ',' || c == ':' || c == '.').chars().any(|c| c.is_ascii_digit()))
        .take(10)
        .collect();
    words.join(" ").trim_end_matches([':', ',', '.']).to_string()
}

/// Summarise the records of one run.
pub fn summarize(records: &[StartRecord], planner: PlannerName, scene: &str, starts: &str, cfg: &EvalConfig, limit: Option<usize>) -> Summary {
    let n = records.len();
    let failures = records.iter().filter(|r| !r.planned).count();
    let collisions = records.iter().filter(|r| r.planned && r.tracking_collision).count();
    let ct: Vec<f64> = records.iter().map(|r| r.ct_s).collect();
    let ws: Vec<f64> = records.iter().filter_map(|r| r.ws_s).collect();
    let te: Vec<f64> = records.iter().filter(|r| r.tracked).map(|r| r.tracking_error_mean_m).collect();
    let mut failure_reasons = std::collections::BTreeMap::new();
    for r in records.iter().filter(|r| !r.planned) {
        *failure_reasons.entry(reason_key(r.failure.as_deref().unwrap_or("unknown"))).or_insert(0) += 1;
    }
    let mut batch_rejections = std::collections::BTreeMap::new();
    for m in records.iter().filter(|r| !r.planned).flat_map(|r| &r.batch_rejections) {
        *batch_rejections.entry(reason_key(m)).or_insert(0) += 1;
    }
    let mut failures_box_reaches_start_s: Vec<f64> =
        records.iter().filter(|r| !r.planned && r.box_reaches_start_s.is_finite()).map(|r| r.box_reaches_start_s).collect();
    failures_box_reaches_start_s.sort_by(f64::total_cmp);
    let mut tracking_outcomes = std::collections::BTreeMap::new();
    for r in records.iter().filter(|r| r.tracked) {
        *tracking_outcomes.entry(r.tracking_outcome.clone()).or_insert(0) += 1;
    }
    let frac = |k: usize| if n > 0 { k as f64 / n as f64 } else { f64::NAN };
    Summary {
        planner: planner.name().into(),
        label: planner.label().into(),
        scene: scene.into(),
        starts: starts.into(),
        tracker: cfg.tracker.name().into(),
        n,
        failures,
        collisions,
        f_rate: frac(failures),
        c_rate: frac(failures + collisions),
        ct_s: Stats::of(&ct),
        ws_mean_s: Stats::of(&ws).mean,
        tracking_error_m: Stats::of(&te),
        reached_goal: records.iter().filter(|r| r.tracked && r.reached_goal).count(),
        tracked: te.len(),
        plans_from_fits: records.iter().filter(|r| r.planned && r.plan_from_fit).count(),
        plans_from_retimes: records.iter().filter(|r| r.planned && r.plan_from_retime).count(),
        plans_from_splices: records.iter().filter(|r| r.planned && r.plan_from_splice).count(),
        plans_from_escapes: records.iter().filter(|r| r.planned && r.plan_from_escape).count(),
        plans_from_waits: records.iter().filter(|r| r.planned && r.plan_from_wait).count(),
        failures_box_reaches_start_s,
        seed: cfg.seed,
        limit,
        failure_reasons,
        batch_rejections,
        tracking_outcomes,
    }
}

pub(crate) fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

fn num(v: f64) -> String {
    if v.is_finite() {
        format!("{v}")
    } else {
        String::new()
    }
}

/// The per-start CSV (header + one row per start).
pub fn to_csv(planner: &str, records: &[StartRecord]) -> String {
    let mut out = String::from(
        "planner,index,x,y,yaw,planned,failure,ct_s,ws_s,plan_points,plan_duration_s,plan_length_m,plan_gear_shifts,\
         plan_min_clearance_m,tracked,tracking_collision,tracking_outcome,tracking_error_mean_m,tracking_error_max_m,\
         reached_goal,tracking_min_clearance_m,tracking_goal_distance_m,tracking_goal_yaw_error_deg,plan_from_fit,plan_from_retime,plan_from_splice,\
         box_reaches_start_s,plan_from_escape,plan_from_wait,plan_from_route,plan_compensated\n",
    );
    for r in records {
        let _ = writeln!(
            out,
            "{planner},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}",
            r.index,
            r.x,
            r.y,
            r.yaw,
            r.planned,
            csv_field(r.failure.as_deref().unwrap_or("")),
            r.ct_s,
            r.ws_s.map(num).unwrap_or_default(),
            r.plan_points,
            num(r.plan_duration_s),
            num(r.plan_length_m),
            r.plan_gear_shifts,
            num(r.plan_min_clearance_m),
            r.tracked,
            r.tracking_collision,
            csv_field(&r.tracking_outcome),
            num(r.tracking_error_mean_m),
            num(r.tracking_error_max_m),
            r.reached_goal,
            num(r.tracking_min_clearance_m),
            num(r.tracking_goal_distance_m),
            num(r.tracking_goal_yaw_error_deg),
            r.plan_from_fit,
            r.plan_from_retime,
            r.plan_from_splice,
            num(r.box_reaches_start_s),
            r.plan_from_escape,
            r.plan_from_wait,
            r.plan_from_route,
            r.plan_compensated,
        );
    }
    out
}

fn fmt_opt(v: Option<f64>, digits: usize) -> String {
    match v {
        Some(x) if x.is_finite() => {
            if x != 0.0 && (x.abs() < 1e-3 || x.abs() >= 1e4) {
                format!("{x:.2e}")
            } else {
                format!("{x:.digits$}")
            }
        }
        _ => "–".into(),
    }
}

fn pct(v: Option<f64>) -> String {
    match v {
        Some(x) if x.is_finite() => format!("{:.2}%", 100.0 * x),
        _ => "–".into(),
    }
}

/// The Table II style Markdown table of several summaries; M.RP against `blm` when given.
pub fn table_markdown(rows: &[Summary], blm: Option<&Summary>) -> String {
    let mut out = String::new();
    out.push_str(
        "| Method | N | F.Rate | C.Rate | C.T max (s) | C.T min | C.T mean | C.T M.RP | C.T var | WS mean (s) | T.E max (m) | T.E min | T.E mean | T.E M.RP | T.E var |\n",
    );
    out.push_str("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n");
    for s in rows {
        let is_blm = blm.is_some_and(|b| b.planner == s.planner);
        let rp_ct = if is_blm { None } else { m_rp(blm.and_then(|b| b.ct_s.mean), s.ct_s.mean) };
        let rp_te = if is_blm { None } else { m_rp(blm.and_then(|b| b.tracking_error_m.mean), s.tracking_error_m.mean) };
        let _ = writeln!(
            out,
            "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |",
            s.label,
            s.n,
            pct(Some(s.f_rate)),
            pct(Some(s.c_rate)),
            fmt_opt(s.ct_s.max, 3),
            fmt_opt(s.ct_s.min, 3),
            fmt_opt(s.ct_s.mean, 3),
            if is_blm { "–".into() } else { pct(rp_ct) },
            fmt_opt(s.ct_s.var, 4),
            fmt_opt(s.ws_mean_s, 3),
            fmt_opt(s.tracking_error_m.max, 3),
            fmt_opt(s.tracking_error_m.min, 3),
            fmt_opt(s.tracking_error_m.mean, 3),
            if is_blm { "–".into() } else { pct(rp_te) },
            fmt_opt(s.tracking_error_m.var, 3),
        );
    }
    out
}

/// The Markdown report of one run: the summary row plus failure reasons and tracking outcomes.
pub fn summary_markdown(s: &Summary, blm: Option<&Summary>) -> String {
    let mut out = format!(
        "## {} on {} ({}, {} starts, tracker {})\n\n",
        s.label, s.scene, s.starts, s.n, s.tracker
    );
    out.push_str(&table_markdown(std::slice::from_ref(s), blm));
    let _ = writeln!(out, "\nTracked plans: {}, of which reached the goal: {}.", s.tracked, s.reached_goal);
    if s.plans_from_fits > 0 {
        let _ = writeln!(out, "\nPlans that are a sample's kinematic fit: {} of {}.", s.plans_from_fits, s.n - s.failures);
    }
    if s.plans_from_retimes > 0 {
        let _ = writeln!(out, "\nPlans that are a retimed sample or fit: {} of {}.", s.plans_from_retimes, s.n - s.failures);
    }
    if s.plans_from_splices > 0 {
        let _ = writeln!(out, "\nPlans that are a start splice of a sample or fit: {} of {}.", s.plans_from_splices, s.n - s.failures);
    }
    if s.plans_from_escapes > 0 {
        let _ = writeln!(
            out,
            "\nPlans that begin with an escape from a moving box's way: {} of {}.",
            s.plans_from_escapes,
            s.n - s.failures
        );
    }
    if s.plans_from_waits > 0 {
        let _ = writeln!(out, "\nPlans that begin with a wait at the start: {} of {}.", s.plans_from_waits, s.n - s.failures);
    }
    if !s.failures_box_reaches_start_s.is_empty() {
        let times: Vec<String> = s.failures_box_reaches_start_s.iter().map(|t| format!("{t:.2}")).collect();
        let _ = writeln!(
            out,
            "\nFailed starts that a moving box reaches while the car stands there: {} of {} (after {} s).",
            times.len(),
            s.failures,
            times.join(", ")
        );
    }
    for (title, counts) in [
        ("Planning failures by reason", &s.failure_reasons),
        ("Rejected batches of the failed requests by reason", &s.batch_rejections),
        ("Tracking outcomes", &s.tracking_outcomes),
    ] {
        if !counts.is_empty() {
            let _ = writeln!(out, "\n{title}:\n");
            for (k, v) in counts {
                let _ = writeln!(out, "- {k}: {v}");
            }
        }
    }
    out
}

/// Write `text` to `path`, creating the folder.
pub fn write_file(path: &Path, text: &str) -> Result<(), EvalError> {
    let io = |e: std::io::Error| EvalError::Io { path: path.display().to_string(), why: e.to_string() };
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(io)?;
    }
    std::fs::write(path, text).map_err(io)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::classical::hybrid_astar::tests::lab_scene;

    /// Stops every request before scene time `ready`, then plans a 1 s drive east; records the
    /// times it was asked for and the attempt numbers.
    struct Ready {
        ready: f64,
        asked: std::sync::Mutex<Vec<f64>>,
        attempts: std::sync::Mutex<Vec<u32>>,
    }

    impl Planner for Ready {
        fn name(&self) -> &str {
            "ready"
        }
        fn plan(&self, q: &PlanQuery) -> PlanOutcome {
            self.asked.lock().unwrap().push(q.t0);
            self.attempts.lock().unwrap().push(q.attempt);
            let planning_time = std::time::Duration::from_millis(50);
            let stats = serde_json::json!({ "planner": "ready" });
            if q.t0 < self.ready {
                return PlanOutcome { path: None, trajectory: None, planning_time, failure: Some("stop: not yet".into()), stats };
            }
            let points = (0..=10).map(|k| TrajPoint { t: q.t0 + 0.1 * k as f64, x: q.start.x + 0.05 * k as f64, y: q.start.y, yaw: 0.0, v: 0.5 }).collect();
            PlanOutcome { path: None, trajectory: Some(Trajectory::new(points)), planning_time, failure: None, stats }
        }
    }

    #[test]
    fn a_stopped_request_is_asked_again_a_request_period_later_and_the_car_stands_until_then() {
        let scene = Scene::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenes/ss.toml")).unwrap();
        let start = Start { index: 0, pose: scene.start.unwrap() };
        let p = Ready { ready: 0.5, asked: Default::default(), attempts: Default::default() };
        // One request (the default): it stops.
        let (out, ct) = plan_requests(&scene, &p, &start, 1, None);
        assert!(out.failure.is_some());
        assert_eq!(p.asked.lock().unwrap().clone(), vec![0.0]);
        assert!((ct - 0.05).abs() < 1e-9);
        // Five: asked at 0, 0.2, 0.4 and 0.6 s (each answer came within the period); planned then.
        p.asked.lock().unwrap().clear();
        let (out, ct) = plan_requests(&scene, &p, &start, 5, None);
        assert!(out.failure.is_none());
        let asked = p.asked.lock().unwrap().clone();
        assert_eq!(asked.len(), 4);
        assert!(asked.iter().zip([0.0, 0.2, 0.4, 0.6]).all(|(a, b)| (a - b).abs() < 1e-9), "{asked:?}");
        // Each request after the first is a new attempt (the RSTP planner draws other noise).
        assert_eq!(p.attempts.lock().unwrap()[1..], [0, 1, 2, 3]);
        assert!((ct - 0.65).abs() < 1e-9, "{ct}");
        // The plan tracked stands at the start until 0.6 s, then drives as planned.
        let t = after_standing(out.trajectory.unwrap());
        assert_eq!(t.points[0].t, 0.0);
        assert!(t.points.iter().take_while(|q| q.t < 0.6 - 1e-9).all(|q| q.v == 0.0 && q.x == start.pose.x));
        assert!(t.validate().is_ok());
        assert!((t.points.last().unwrap().t - 1.6).abs() < 1e-9);
        // Three are not enough: it stops, asked at 0, 0.2 and 0.4 s.
        p.asked.lock().unwrap().clear();
        assert!(plan_requests(&scene, &p, &start, 3, None).0.failure.is_some());
        assert_eq!(p.asked.lock().unwrap().len(), 3);
    }

    #[test]
    fn a_start_in_a_box_way_is_reached_when_the_box_touches_the_standing_car() {
        let scene = Scene::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenes/cs1.toml")).unwrap();
        let world = scene.static_world().unwrap();
        // CS_1's box (0.6 x 0.4 m, from (3.5, 1.2) west at 0.4 m/s): D_C start 72 stands across its
        // lane facing south, 0.2 m west of the box's front; the scene's own start is far off.
        let t = box_reaches_standing(&scene, &world, &Pose::new(3.0062, 1.5064, -1.5585)).unwrap();
        assert!((0.1..0.3).contains(&t), "{t}");
        assert_eq!(box_reaches_standing(&scene, &world, &scene.start.unwrap()), None);
        // Across the lane (facing south, its east side 0.875 m west of the box's front), the box
        // arrives after 0.875 m / 0.4 m/s.
        let t = box_reaches_standing(&scene, &world, &Pose::new(2.2, 1.2, -std::f64::consts::FRAC_PI_2)).unwrap();
        let gap = 3.2 - (2.2 + scene.vehicle.width / 2.0);
        assert!((t - gap / 0.4).abs() <= 2.0 * BOX_REACH_STEP_S + 1e-9, "{t} vs {}", gap / 0.4);
        // A start the box parks on is reached no later than the box's last move.
        assert!(box_reaches_standing(&scene, &world, &Pose::new(0.66, 1.2, 0.0)).unwrap() <= 7.1 + 1e-9);
    }

    #[test]
    fn names_round_trip() {
        for p in PlannerName::ALL {
            assert_eq!(p.name().parse::<PlannerName>().unwrap(), p);
        }
        assert_eq!("BLM".parse::<PlannerName>().unwrap(), PlannerName::HybridAStar);
        assert!("rrt".parse::<PlannerName>().is_err());
        assert_eq!("pure-pursuit".parse::<Tracker>().unwrap(), Tracker::PurePursuit);
    }

    #[test]
    fn a_recorded_run_keeps_a_pose_every_tenth_of_a_second_and_its_last_inside_the_span() {
        let at = |t: f64| TrajPoint { t, x: t, y: 0.0, yaw: 0.0, v: 1.0 };
        let kept: Vec<f64> = thin((0..=26).map(|k| at(k as f64 * 0.02))).iter().map(|p| p.t).collect();
        assert_eq!(kept.len(), 7);
        assert!((kept[5] - 0.5).abs() < 1e-9 && (kept[6] - 0.5).abs() > 1e-9);
        let long = thin((0..1000).map(|k| at(k as f64 * 0.1)));
        assert!(long.last().is_some_and(|p| p.t < RECORD_SPAN_S));
    }

    #[test]
    fn failure_reasons_group_without_numbers() {
        assert_eq!(reason_key("OMPL rrtstar: no exact solution within 1 s"), "OMPL rrtstar: no exact solution within s");
        assert_eq!(reason_key("stop: no acceptable candidate in 3 batch(es)"), "stop: no acceptable candidate in batch");
        assert_eq!(
            reason_key("MPPI stalled: no progress along the A* guide for 10 s (at 12.3 s)"),
            "MPPI stalled: no progress along the A* guide for s"
        );
    }

    #[test]
    fn stats_and_m_rp() {
        let s = Stats::of(&[1.0, 2.0, 3.0, f64::NAN]);
        assert_eq!((s.max, s.min, s.mean), (Some(3.0), Some(1.0), Some(2.0)));
        assert!((s.var.unwrap() - 2.0 / 3.0).abs() < 1e-12);
        assert_eq!(Stats::of(&[]).mean, None);
        assert_eq!(m_rp(Some(2.0), Some(0.5)), Some(0.75));
        assert_eq!(m_rp(Some(2.0), Some(4.0)), Some(-1.0));
        assert_eq!(m_rp(None, Some(1.0)), None);
    }

    #[test]
    fn seeded_subsets_are_stable_and_ordered() {
        let poses: Vec<Pose> = (0..50).map(|k| Pose::new(k as f64, 0.0, 0.0)).collect();
        let a = select_starts(&poses, Some(10), 7);
        assert_eq!(a, select_starts(&poses, Some(10), 7));
        assert_eq!(a.len(), 10);
        assert!(a.windows(2).all(|w| w[0].index < w[1].index));
        assert_ne!(a, select_starts(&poses, Some(10), 8));
        assert_eq!(select_starts(&poses, None, 0).len(), 50);
        assert_eq!(select_starts(&poses, Some(99), 0).len(), 50);
    }

    #[test]
    fn astar_on_lab_starts_with_both_trackers() {
        let scene = lab_scene();
        let starts = [Start { index: 0, pose: Pose::new(0.86, 0.03, 0.0) }, Start { index: 1, pose: Pose::new(0.3, 0.2, 0.0) }];
        // A start inside an obstacle is a planning failure, not an error.
        let blocked = Start { index: 2, pose: Pose::new(-0.7, -0.6, 0.0) };
        for tracker in [Tracker::Mpc, Tracker::PurePursuit] {
            let cfg = EvalConfig::new(PlannerName::AStar, tracker);
            let planner = build_planner(&scene, &cfg).unwrap();
            let all = [starts[0], starts[1], blocked];
            let records = run(&scene, &all, planner.as_ref(), &cfg, &|_, _| {}).unwrap();
            assert_eq!(records.len(), 3);
            let s = summarize(&records, PlannerName::AStar, "SS", "test", &cfg, None);
            assert_eq!(s.n, 3);
            assert!(s.failures >= 1, "{s:?}");
            assert!(!records[2].planned && records[2].failure.is_some());
            // A* gives no batch reasons; RSTP's filter does, and they are counted by their first words.
            assert!(s.batch_rejections.is_empty());
            let mut with_reasons = records.clone();
            with_reasons[2].batch_rejections = vec![
                "least-cost candidate 3 collides at pose 12 (t = 1.200 s): J_safe = V_inf".into(),
                "least-cost candidate 5 collides at pose 30 (t = 3.000 s): J_safe = V_inf".into(),
                "the tracking check vetoed 2 candidates first (candidate 1: ...); then the least-cost ...".into(),
            ];
            let s2 = summarize(&with_reasons, PlannerName::AStar, "SS", "test", &cfg, None);
            assert_eq!(s2.batch_rejections.get("least-cost candidate collides at pose"), Some(&2));
            assert_eq!(s2.batch_rejections.get("the tracking check vetoed candidates first"), Some(&1));
            assert!(summary_markdown(&s2, None).contains("- the tracking check vetoed candidates first: 1"));
            assert!(s.c_rate >= s.f_rate);
            for r in records.iter().filter(|r| r.planned) {
                assert!(r.tracked && r.tracking_error_mean_m.is_finite() && r.tracking_error_mean_m >= 0.0, "{r:?}");
                assert!(r.ct_s > 0.0 && r.plan_min_clearance_m > 0.0);
                // Where the run ended, whichever tracker: what tells a goal miss by position from
                // one by heading.
                let (d, yaw) = (r.tracking_goal_distance_m, r.tracking_goal_yaw_error_deg);
                assert!(d.is_finite() && d >= 0.0 && (0.0..=180.0).contains(&yaw), "{r:?}");
                if r.reached_goal {
                    assert!(d <= 0.15 && yaw <= 20.0, "{r:?}");
                }
            }
            assert!(records[2].tracking_goal_distance_m.is_nan() && records[2].tracking_goal_yaw_error_deg.is_nan());
            let csv = to_csv("astar", &records);
            assert_eq!(csv.lines().count(), 4);
            let columns = |l: &str| l.split(',').count();
            let header = csv.lines().next().unwrap_or_default();
            assert!(
                header.ends_with(",tracking_goal_distance_m,tracking_goal_yaw_error_deg,plan_from_fit,plan_from_retime,plan_from_splice,box_reaches_start_s,plan_from_escape,plan_from_wait,plan_from_route,plan_compensated"),
                "{header}"
            );
            // SS has no moving box: no start is in one's way.
            assert!(records.iter().all(|r| r.box_reaches_start_s.is_nan()) && s.failures_box_reaches_start_s.is_empty());
            // A* makes no kinematic fits, no retimings and no splices.
            assert!(records.iter().all(|r| !r.plan_from_fit) && s.plans_from_fits == 0);
            assert!(records.iter().all(|r| !r.plan_from_retime) && s.plans_from_retimes == 0);
            assert!(records.iter().all(|r| !r.plan_from_splice) && s.plans_from_splices == 0);
            // The planned starts' rows (the blocked start's failure text is quoted and has commas).
            assert!(csv.lines().skip(1).take(2).all(|l| columns(l) == columns(header)), "{csv}");
            let json = serde_json::to_value(&s).unwrap();
            for key in ["f_rate", "c_rate", "ct_s", "tracking_error_m", "n", "plans_from_fits", "plans_from_retimes", "plans_from_splices"] {
                assert!(json.get(key).is_some(), "{key}");
            }
            for key in ["max", "min", "mean", "var"] {
                assert!(json["ct_s"].get(key).is_some() && json["tracking_error_m"].get(key).is_some());
            }
            let md = table_markdown(std::slice::from_ref(&s), Some(&s));
            assert!(md.contains("| A* | 3 |"));
        }
    }
}
