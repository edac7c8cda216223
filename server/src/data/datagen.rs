//! `rstp-server datagen`: demonstrations for training, from the paper's MPC (§III-C) tracking
//! Hybrid A* reference paths on the lab map.
//!
//! * **static** mode: start poses uniform over the navigable area (position and heading), the scene's
//!   fixed goal, the MPC with gamma = 0; a demonstration must not touch the static map.
//! * **dynamic** mode: additionally one moving box (0.6 m x 0.4 m) with random heading, speed
//!   (0 … 0.6 m/s, standing boxes included), start time and duration, placed so that it meets the
//!   car's route (it is at a random point of the reference path, with a lateral offset, when the car
//!   is expected there); the MPC with gamma = 1 (moving-obstacle penalty, static map left out as the
//!   paper does); a demonstration must not touch the box. Boxes like the ones of the composed scenes
//!   CS_1 and CS_2 are excluded, so the learned model has to generalise to them.
//! * **scene-box** mode: as dynamic, but the box is the scene file's own moving box, exactly as the
//!   scene moves it (the paper's data for DyM1 / DyM2, "the model trained on this trajectory",
//!   §IV-A): start poses uniform over the navigable area, those that touch the box at t = 0 (or
//!   lie within `boxes.min_start_clearance` of it) rejected.
//! * **yield** (`--yield`, ours, with dynamic or scene-box boxes): the car yields to the box instead
//!   of dodging it. The static MPC's map-clear run is kept as it is when it keeps a margin from the
//!   box, else retimed against the box along its own path ([`crate::pipeline::retime::time_along`]), or,
//!   where the box parks on the route, driven along a detour around the resting place and timed
//!   likewise ([`DatagenConfig::with_yield`]).
//!
//! Determinism: attempt `i` draws everything from a ChaCha8 stream `(seed, i)`, attempts run in
//! parallel in fixed-size waves and are collected in index order, and the first `count` successes
//! are kept — so the same seed gives the same files on any number of cores.

use crate::classical::hybrid_astar::{HybridAStar, HybridAStarConfig};
use crate::mpc::{self, CollisionCheck, Demonstration, MpcSettings};
use crate::data::navigable::Navigable;
use crate::data::npz::{Array, NpzError, NpzWriter};
use crate::classical::reference_path::ReferencePath;
use crate::pipeline::retime::RetimeSettings;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use rstp_proto::pose::wrap_angle;
use rstp_proto::geometry::{Obstacles, StaticWorld};
use rstp_proto::{Control, MovingBox, Pose, Scene, State};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Which kind of demonstrations.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Mode {
    Static,
    Dynamic,
    /// The scene file's one moving box, as the scene moves it.
    #[value(name = "scene-box")]
    #[serde(rename = "scene-box")]
    SceneBox,
}

impl Mode {
    /// Whether the demonstrations of this mode have a moving box (MPC gamma = 1, box arrays).
    pub fn has_box(self) -> bool {
        matches!(self, Mode::Dynamic | Mode::SceneBox)
    }
}

/// How moving boxes are drawn in dynamic mode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BoxSampling {
    pub length: f64,
    pub width: f64,
    /// Speed range (m/s); 0 included (standing boxes).
    pub speed: [f64; 2],
    /// Start-time range (s).
    pub t_start: [f64; 2],
    /// Where on the reference path (fraction of its length) the box meets the car.
    pub encounter_fraction: [f64; 2],
    /// Nominal car speed used to estimate when the car reaches the encounter point (m/s).
    pub nominal_speed: f64,
    /// Standard deviation of the encounter time estimate (s).
    pub encounter_time_sigma: f64,
    /// Standard deviation of the box's lateral offset from the path at the encounter (m).
    pub lateral_sigma: f64,
    /// The box keeps moving this long after the encounter (range, s).
    pub after_encounter: [f64; 2],
    /// Smallest clearance between the box and the car's start footprint at t = 0 (m).
    pub min_start_clearance: f64,
    /// Smallest distance between the box's resting place (after `t_end`) and the goal and every
    /// gear-shift point of the route (m): the paper's 1/d penalty has unlimited range, so a box
    /// parked near the place the car must come to rest pulls it off that place and the run stalls.
    pub min_rest_distance: f64,
    /// Boxes within this distance (m), heading (rad) and speed (m/s) of a composed scene's box are
    /// redrawn.
    pub exclude_radius: f64,
    pub exclude_heading: f64,
    pub exclude_speed: f64,
}

impl Default for BoxSampling {
    fn default() -> Self {
        Self {
            length: 0.6,
            width: 0.4,
            speed: [0.0, 0.6],
            t_start: [0.0, 3.0],
            encounter_fraction: [0.1, 0.75],
            nominal_speed: 0.8,
            encounter_time_sigma: 1.0,
            lateral_sigma: 0.15,
            after_encounter: [0.5, 4.0],
            min_start_clearance: 0.3,
            min_rest_distance: 2.5,
            exclude_radius: 0.5,
            exclude_heading: 30f64.to_radians(),
            exclude_speed: 0.15,
        }
    }
}

/// The boxes of CS_1 and CS_2 (scenes/cs1.toml, scenes/cs2.toml), which training must not contain.
pub fn composed_scene_boxes() -> [MovingBox; 2] {
    [
        MovingBox { length: 0.6, width: 0.4, x: 3.5, y: 1.2, yaw: std::f64::consts::PI, speed: 0.4, t_start: 0.0, t_end: 7.1 },
        MovingBox { length: 0.6, width: 0.4, x: 3.5, y: 2.0, yaw: -(std::f64::consts::PI - 0.40), speed: 0.4, t_start: 0.0, t_end: 5.3 },
    ]
}

/// Settings of a dataset run (all recorded in the manifest).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct DatagenConfig {
    pub mode: Mode,
    pub count: usize,
    pub seed: u64,
    /// Trajectory horizon L (states).
    pub horizon: usize,
    /// Time step of the demonstrations (s); equals the MPC's Ts.
    pub dt: f64,
    /// Give up after this many attempts per requested demonstration.
    pub max_attempts_per_demo: usize,
    /// Footprint clearance of sampled start poses from the map (m).
    pub start_margin: f64,
    /// Simulated-time limit of one closed-loop run (s).
    pub max_time: f64,
    pub hybrid_astar: HybridAStarConfig,
    pub mpc: MpcSettings,
    pub boxes: BoxSampling,
    /// Attempts per parallel wave.
    pub wave: usize,
    /// With a moving box: also reject demonstrations that touch the static map, so that a model
    /// trained on them knows the map as well as the box (the paper's dynamic data leaves the map out
    /// of the acceptance, and nearly all of it touches the map). See [`DatagenConfig::with_map_clear`].
    #[serde(default)]
    pub map_clear: bool,
    /// With a moving box: demonstrations that *yield* to it instead of dodging it (see
    /// [`DatagenConfig::with_yield`]); `None`: the MPC with the box penalty (the paper's).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub yield_to_box: Option<YieldSettings>,
}

/// How a yielding demonstration is timed against its box ([`DatagenConfig::with_yield`]): the
/// retiming's time law ([`crate::pipeline::retime::time_along`]) with this margin and timing slack.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct YieldSettings {
    /// Footprint clearance (m) every pose keeps from the box, also `early_s` before and `late_s`
    /// after its time.
    pub box_margin: f64,
    pub early_s: f64,
    pub late_s: f64,
    /// The time law's arc-length cell (m) and acceleration limit (m/s^2). The grid moves a cell onto
    /// each cusp and cuts the last cell short at the goal, so a speed change there can exceed the
    /// limit by up to a cell per step: 1 m/s^2 on 0.01 m cells (one cell per step, 0.1 m/s) keeps
    /// every change within the car's 2 m/s^2 (`check_demonstration`).
    pub ds: f64,
    pub max_accel: f64,
    /// Top speed of the time law (m/s): a little above the MPC's first reference speed (1.1 m/s),
    /// so a car that waited catches up no faster than the static demonstrations drive.
    pub max_speed: f64,
    /// When no time law works along the run (the box comes to rest on the route): try a detour
    /// around the box's resting place.
    pub detour: bool,
}

impl Default for YieldSettings {
    fn default() -> Self {
        Self { box_margin: 0.1, early_s: 0.2, late_s: 0.5, ds: 0.01, max_accel: 1.0, max_speed: 1.2, detour: true }
    }
}

impl YieldSettings {
    fn retime(&self) -> RetimeSettings {
        RetimeSettings { box_margin: self.box_margin, early_s: self.early_s, late_s: self.late_s, ds: self.ds, max_speed: self.max_speed, ..RetimeSettings::default() }
    }
}

impl DatagenConfig {
    /// The defaults of a mode: the authors' MPC settings of that mode.
    pub fn new(mode: Mode, count: usize, seed: u64) -> Self {
        let mut mpc = if mode.has_box() { MpcSettings::dynamic_scene() } else { MpcSettings::static_scene() };
        mpc.collision_check = if mode.has_box() { CollisionCheck::MovingBoxes } else { CollisionCheck::StaticMap };
        // No wall-clock limit: the expansion limit bounds the search, so a loaded machine gives the
        // same dataset as an idle one.
        let hybrid_astar = HybridAStarConfig { time_limit_s: 0.0, ..HybridAStarConfig::default() };
        Self {
            mode,
            count,
            seed,
            horizon: 128,
            dt: mpc.ts,
            max_attempts_per_demo: 20,
            start_margin: 0.05,
            max_time: 25.0,
            hybrid_astar,
            mpc,
            boxes: BoxSampling::default(),
            wave: 64,
            map_clear: false,
            yield_to_box: None,
        }
    }

    /// Map-clear demonstrations with a moving box: kept only when clear of the map as well as of
    /// the box. The MPC still has no map term, but it tracks the (map-clear) Hybrid A* reference
    /// with the static scene's weights (Q1 = diag(10, 10, 10), terminal position weight 1) and a
    /// gentler box penalty (alpha 2 instead of 10), and a run ends at its first contact with either.
    /// Measured on SS, seed 2, 60 demonstrations each: the paper's dynamic settings keep 40 of 4,000
    /// attempts (2.4 % of the runs clear of the box are clear of the map too); Q1 10 with alpha 10
    /// keeps 6.9 % of the attempts, alpha 4 11.7 %, alpha 2 13.5 % (mean closest box clearance
    /// 0.15 m, 85 % of the runs within 0.3 m of the box), alpha 0.5 12.4 % (the box is hit more).
    pub fn with_map_clear(mut self) -> Self {
        let s = MpcSettings::static_scene();
        self.map_clear = true;
        self.mpc.q1 = s.q1;
        self.mpc.q2 = s.q2;
        self.mpc.alpha = 2.0;
        self.mpc.collision_check = CollisionCheck::Both;
        self
    }

    /// Yielding demonstrations with a moving box: the car keeps to a map-clear path and lets the
    /// box pass by slowing down or waiting, as the planner's retiming does at run time
    /// ([`crate::pipeline::retime`], the path-velocity decomposition). Each attempt drives the static scene's
    /// MPC (no box term) along the Hybrid A* reference and checks it as a static demonstration; a run
    /// that keeps `box_margin` from the box at every state is kept as it is, any other one gets the
    /// time law along its own path that stays nearest its own timing while keeping the margin
    /// (arriving within the horizon). Where no time law works (the box comes to rest on the route)
    /// the same is tried along a detour around the box's resting place (`YieldSettings::detour`),
    /// else the attempt is rejected. Every kept run is checked against the map and the box
    /// (`map_clear`). In narrow corridors dodging mostly means
    /// leaving the corridor, so map-clear dodging demonstrations are the runs the box did not
    /// disturb (the map-aware DyM of 2026-12-21, commit 38d5095, in `models/training/README.md`);
    /// timing is what the obstacle condition can teach there.
    pub fn with_yield(mut self, settings: YieldSettings) -> Self {
        let mut mpc = MpcSettings::static_scene();
        mpc.collision_check = CollisionCheck::StaticMap;
        self.mpc = mpc;
        self.map_clear = true;
        self.yield_to_box = Some(settings);
        self
    }
}

/// Errors of a dataset run.
#[derive(Debug, thiserror::Error)]
pub enum DatagenError {
    #[error("scene: {0}")]
    Scene(String),
    #[error("output: {0}")]
    Io(String),
    #[error(transparent)]
    Npz(#[from] NpzError),
    #[error("only {got} of {want} demonstrations after {attempts} attempts; see the failure counts: {failures:?}")]
    TooFewSuccesses { got: usize, want: usize, attempts: usize, failures: BTreeMap<String, usize> },
}

/// One kept demonstration with what it was made from.
#[derive(Debug, Clone)]
pub struct Sample {
    pub attempt: usize,
    pub start: Pose,
    pub demo: Demonstration,
    pub obstacle: Option<MovingBox>,
    pub path_length: f64,
    pub gear_shifts: usize,
    /// How a yielding demonstration ([`DatagenConfig::with_yield`]) avoids its box.
    pub yielded: Yielded,
}

/// How a demonstration avoids its box in yield mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Yielded {
    /// Not a yielding demonstration, or the static MPC's run already keeps clear of the box.
    No,
    /// Retimed along the static MPC's run.
    Retimed,
    /// Along a detour around the place where the box comes to rest (and retimed if needed).
    Detoured,
}

/// The Hybrid A* planner of a detour around where `bx` comes to rest: the scene's map with the
/// box's resting footprint, grown by the yield margin on every side, as one more polygon.
fn detour_planner(scene: &Scene, bx: &MovingBox, y: &YieldSettings, config: &HybridAStarConfig) -> Result<HybridAStar, crate::classical::hybrid_astar::HybridAStarError> {
    let rest = bx.pose_at(bx.t_end.max(bx.t_start));
    let mut with_box = scene.clone();
    let grown = rstp_proto::geometry::box_corners(&rest, bx.length + 2.0 * y.box_margin, bx.width + 2.0 * y.box_margin);
    with_box.map.polygons.push(grown.to_vec());
    HybridAStar::new(&with_box, config.clone())
}

/// The outcome of one attempt.
type Attempt = Result<Sample, String>;

/// Everything the attempts share (read-only, `Sync`).
pub struct Generator<'a> {
    pub scene: &'a Scene,
    pub config: DatagenConfig,
    planner: HybridAStar,
    navigable: Navigable,
    world: StaticWorld,
    /// Scene-box mode with yielding: the detour planner around the scene box's resting place.
    detour: Option<HybridAStar>,
    exclude: Vec<Pose>,
}

impl<'a> Generator<'a> {
    /// Prepare a run. `exclude` holds poses (the test sets) that must not be used as starts.
    pub fn new(scene: &'a Scene, config: DatagenConfig, exclude: Vec<Pose>) -> Result<Self, DatagenError> {
        if config.mode == Mode::SceneBox && scene.obstacles.len() != 1 {
            return Err(DatagenError::Scene(format!(
                "scene-box mode needs a scene with exactly one moving box; {} has {}",
                scene.path.display(),
                scene.obstacles.len()
            )));
        }
        let planner = HybridAStar::new(scene, config.hybrid_astar.clone()).map_err(|e| DatagenError::Scene(e.to_string()))?;
        let navigable = Navigable::new(scene, 0.05, config.start_margin).map_err(|e| DatagenError::Scene(e.to_string()))?;
        let world = StaticWorld::new(&scene.map).map_err(|e| DatagenError::Scene(e.to_string()))?;
        let detour = match (config.mode, &config.yield_to_box, scene.obstacles.first()) {
            (Mode::SceneBox, Some(y), Some(bx)) if y.detour => {
                Some(detour_planner(scene, bx, y, &config.hybrid_astar).map_err(|e| DatagenError::Scene(format!("detour planner: {e}")))?)
            }
            _ => None,
        };
        Ok(Self { scene, config, planner, navigable, world, detour, exclude })
    }

    /// The random stream of attempt `i`.
    fn rng(&self, i: usize) -> ChaCha8Rng {
        let mut rng = ChaCha8Rng::seed_from_u64(self.config.seed);
        rng.set_stream(i as u64 + 1);
        rng
    }

    /// Run attempt `i`.
    pub fn attempt(&self, i: usize) -> Attempt {
        let mut rng = self.rng(i);
        let start = self.navigable.sample(&mut rng).map_err(|_| "start_sampling".to_string())?;
        if self.exclude.iter().any(|p| p.distance(&start) < 1e-6 && p.yaw_error(&start) < 1e-6) {
            return Err("start_in_test_set".into());
        }
        let path = self.planner.plan(&start).map_err(|e| format!("reference_{}", e.kind()))?.path;
        let obstacle = match self.config.mode {
            Mode::Static => None,
            Mode::Dynamic => Some(self.sample_box(&mut rng, &start, &path)?),
            Mode::SceneBox => Some(self.scene_box(&start)?),
        };
        let (demo, yielded) = match (&self.config.yield_to_box, &obstacle) {
            (Some(y), Some(bx)) => self.yielding(start, &path, bx, y)?,
            _ => {
                let obstacles: Vec<MovingBox> = obstacle.into_iter().collect();
                let demo = mpc::run_closed_loop(self.scene, State::from_pose(start, 0.0), &path, &self.config.mpc, &obstacles, self.config.max_time)
                    .map_err(|e| e.reason().to_string())?;
                (demo, Yielded::No)
            }
        };
        check_demonstration(self.scene, &demo, self.config.mode, self.config.map_clear)?;
        Ok(Sample { attempt: i, start, demo, obstacle, path_length: path.length(), gear_shifts: path.gear_shifts(), yielded })
    }

    /// A yielding demonstration ([`DatagenConfig::with_yield`]): the static MPC's run along `path`,
    /// retimed against `bx` when it comes within the margin of it; when no time law works (the box
    /// comes to rest on the route), the same along a detour: the Hybrid A* path around the place
    /// where the box rests (its footprint grown by the margin, added to the map).
    fn yielding(&self, start: Pose, path: &ReferencePath, bx: &MovingBox, y: &YieldSettings) -> Result<(Demonstration, Yielded), String> {
        match self.drive_and_time(start, path, bx, y) {
            Ok(d) => Ok(d),
            Err(_) if y.detour => {
                let detour = match &self.detour {
                    Some(planner) => planner.plan(&start),
                    None => detour_planner(self.scene, bx, y, &self.config.hybrid_astar).map_err(|e| format!("detour_reference_{}", e.kind()))?.plan(&start),
                };
                let detour = detour.map_err(|e| format!("detour_reference_{}", e.kind()))?.path;
                match self.drive_and_time(start, &detour, bx, y) {
                    Ok((demo, _)) => Ok((demo, Yielded::Detoured)),
                    Err(e) => Err(format!("detour_{e}")),
                }
            }
            Err(e) => Err(e),
        }
    }

    /// The static MPC's run along `path`, kept as it is when it keeps the margin from `bx`, else
    /// retimed.
    fn drive_and_time(&self, start: Pose, path: &ReferencePath, bx: &MovingBox, y: &YieldSettings) -> Result<(Demonstration, Yielded), String> {
        let run = mpc::run_closed_loop(self.scene, State::from_pose(start, 0.0), path, &self.config.mpc, &[], self.config.max_time)
            .map_err(|e| e.reason().to_string())?;
        check_demonstration(self.scene, &run, Mode::Static, false)?;
        let boxes = [*bx];
        let obstacles = Obstacles::new(&self.world, &boxes);
        let vehicle = &self.scene.vehicle;
        let dt = run.ts;
        let cap = self.config.mpc.clearance_cap;
        let poses: Vec<Pose> = run.states.iter().map(State::pose).collect();
        let box_clearance: Vec<f64> = poses.iter().enumerate().map(|(j, p)| obstacles.box_clearance(vehicle, p, j as f64 * dt, cap)).collect();
        if box_clearance.iter().all(|&c| c >= y.box_margin) {
            return Ok((Demonstration { box_clearance, ..run }, Yielded::No));
        }
        let poses = {
            let mut s_ref = crate::pipeline::retime::arc_length(&poses);
            let total = s_ref.last().copied().unwrap_or(0.0);
            s_ref.resize(self.config.horizon.max(s_ref.len()), total);
            let limits = crate::pipeline::retime::Limits { max_yaw_step: vehicle.max_yaw_rate(self.config.mpc.v_ref_start) * dt, dt };
            let timing = rstp_proto::Vehicle { max_accel: y.max_accel.min(vehicle.max_accel), ..vehicle.clone() };
            let timed = crate::pipeline::retime::time_along(&poses, &s_ref, 0.0, &obstacles, &timing, &limits, &y.retime()).ok_or("yield_no_time_law")?;
            // Drop the poses held at the goal after the arrival.
            let end = timed.iter().rposition(|p| p.distance(&timed[timed.len() - 1]) > 1e-9 || p.yaw_error(&timed[timed.len() - 1]) > 1e-9);
            timed[..end.map_or(1, |k| k + 2).min(timed.len())].to_vec()
        };
        let demo = demonstration_along(&poses, &run, &self.world, &obstacles, vehicle, cap).ok_or("yield_off_path")?;
        Ok((demo, Yielded::Retimed))
    }

    /// Footprint clearance of the car at `start` from the box where it is at t = 0.
    fn start_gap(&self, start: &Pose, bx: &MovingBox) -> f64 {
        rstp_proto::geometry::footprint_box_clearance(&self.scene.vehicle, start, &bx.pose_at(0.0), bx.length, bx.width)
    }

    /// The scene's own box, unless the start is too close to where it begins.
    fn scene_box(&self, start: &Pose) -> Result<MovingBox, String> {
        let bx = *self.scene.obstacles.first().ok_or("scene_box_missing")?;
        if self.start_gap(start, &bx) < self.config.boxes.min_start_clearance {
            return Err("start_at_box".into());
        }
        Ok(bx)
    }

    fn sample_box(&self, rng: &mut ChaCha8Rng, start: &Pose, path: &ReferencePath) -> Result<MovingBox, String> {
        let b = &self.config.boxes;
        let length = path.length();
        for _ in 0..200 {
            let frac = rng.random_range(b.encounter_fraction[0]..b.encounter_fraction[1]);
            let s_e = frac * length;
            let Some(p) = point_at_arc_length(path, s_e) else { continue };
            let lateral: f64 = b.lateral_sigma * standard_normal(rng);
            let px = p.x - lateral * p.yaw.sin();
            let py = p.y + lateral * p.yaw.cos();
            let t_e = (s_e / b.nominal_speed + b.encounter_time_sigma * standard_normal(rng)).max(0.5);
            let speed = rng.random_range(b.speed[0]..=b.speed[1]);
            let yaw = rng.random_range(-std::f64::consts::PI..std::f64::consts::PI);
            let t_start = rng.random_range(b.t_start[0]..=b.t_start[1]).min(t_e);
            let t_end = t_e + rng.random_range(b.after_encounter[0]..=b.after_encounter[1]);
            // Back-propagate: the box is at (px, py) at t_e.
            let back = speed * (t_e - t_start);
            let bx = MovingBox {
                length: b.length,
                width: b.width,
                x: px - back * yaw.cos(),
                y: py - back * yaw.sin(),
                yaw,
                speed,
                t_start,
                t_end,
            };
            let end = bx.pose_at(bx.t_end);
            if !self.scene.bounds.contains(bx.x, bx.y) || !self.scene.bounds.contains(end.x, end.y) {
                continue;
            }
            if self.start_gap(start, &bx) < b.min_start_clearance {
                continue;
            }
            let rest_points = path.points.windows(2).filter(|w| w[0].gear != w[1].gear).map(|w| w[0].pose());
            let too_close = std::iter::once(self.scene.goal)
                .chain(rest_points)
                .any(|p| (p.x - end.x).hypot(p.y - end.y) < b.min_rest_distance);
            if too_close {
                continue;
            }
            if is_like_composed_scene_box(&bx, b) {
                continue;
            }
            return Ok(bx);
        }
        Err("box_sampling".into())
    }
}

/// The demonstration that drives `poses` (one every `run.ts`, the last at rest) along `run`'s own
/// path: each pose is located on the run's path (the retiming interpolates between its states), so
/// its speed is the arc length it advances per step in the gear of the run's step there, its
/// steering the run's steering on that stretch (the kinematic bicycle's path curvature depends on the
/// steering alone), its acceleration the speed change per step; the clearances are recomputed.
/// `None` when a pose is off the run's path (the retiming's rest repair moved it).
fn demonstration_along(poses: &[Pose], run: &Demonstration, world: &StaticWorld, obstacles: &Obstacles<'_>, vehicle: &rstp_proto::Vehicle, cap: f64) -> Option<Demonstration> {
    const ON_PATH_M: f64 = 1e-6;
    let dt = run.ts;
    let path: Vec<Pose> = run.states.iter().map(State::pose).collect();
    let s_path = crate::pipeline::retime::arc_length(&path);
    // (arc length, run step) of each pose, found in driving order.
    let mut at = Vec::with_capacity(poses.len());
    let mut j = 0;
    for q in poses {
        let found = (j..path.len().saturating_sub(1)).find_map(|k| {
            let (a, b) = (path[k], path[k + 1]);
            let d2 = (b.x - a.x).powi(2) + (b.y - a.y).powi(2);
            let f = if d2 > 1e-16 { (((q.x - a.x) * (b.x - a.x) + (q.y - a.y) * (b.y - a.y)) / d2).clamp(0.0, 1.0) } else { 0.0 };
            let (px, py) = (a.x + f * (b.x - a.x), a.y + f * (b.y - a.y));
            ((px - q.x).hypot(py - q.y) < ON_PATH_M).then(|| (s_path[k] + f * d2.sqrt(), k))
        });
        let (s, k) = match (found, path.len()) {
            (Some(x), _) => x,
            // A one-state run: every pose is its start.
            (None, 1) if q.distance(&path[0]) < ON_PATH_M => (0.0, 0),
            _ => return None,
        };
        at.push((s, k));
        j = k;
    }
    // The gear of a step: its motion along the mean heading.
    let gear = |a: &Pose, b: &Pose| {
        let mid = a.yaw + 0.5 * wrap_angle(b.yaw - a.yaw);
        if (b.x - a.x) * mid.cos() + (b.y - a.y) * mid.sin() >= 0.0 { 1.0 } else { -1.0 }
    };
    let mut v: Vec<f64> = (0..at.len().saturating_sub(1)).map(|k| gear(&poses[k], &poses[k + 1]) * (at[k + 1].0 - at[k].0) / dt).collect();
    v.push(0.0);
    let states: Vec<State> = poses.iter().zip(&v).map(|(p, &v)| State::new(p.x, p.y, p.yaw, v)).collect();
    let steer_on = |k: usize| run.controls.get(k).map_or(0.0, |u| u.steer);
    let controls: Vec<Control> = (0..poses.len().saturating_sub(1)).map(|k| Control { steer: steer_on(at[k].1), accel: (v[k + 1] - v[k]) / dt }).collect();
    let segment_ends = (1..v.len())
        .filter(|&k| k + 1 == v.len() || (v[k] != 0.0 && v[k - 1] != 0.0 && v[k].signum() != v[k - 1].signum()))
        .collect();
    Some(Demonstration {
        static_clearance: poses.iter().map(|p| world.clearance(vehicle, p, cap)).collect(),
        box_clearance: poses.iter().enumerate().map(|(j, p)| obstacles.box_clearance(vehicle, p, j as f64 * dt, cap)).collect(),
        states,
        controls,
        segment_ends,
        ..run.clone()
    })
}

fn standard_normal<R: Rng + ?Sized>(rng: &mut R) -> f64 {
    rand_distr::Distribution::sample(&rand_distr::StandardNormal, rng)
}

/// Pose of the reference path at arc length `s`.
fn point_at_arc_length(path: &ReferencePath, s: f64) -> Option<Pose> {
    let mut acc = 0.0;
    for w in path.points.windows(2) {
        let d = (w[1].x - w[0].x).hypot(w[1].y - w[0].y);
        if acc + d >= s {
            return Some(w[1].pose());
        }
        acc += d;
    }
    path.points.last().map(|p| p.pose())
}

/// True when a box is close to one of the composed scenes' boxes in start, heading and speed.
pub fn is_like_composed_scene_box(b: &MovingBox, s: &BoxSampling) -> bool {
    composed_scene_boxes().iter().any(|c| {
        (b.x - c.x).hypot(b.y - c.y) < s.exclude_radius
            && wrap_angle(b.yaw - c.yaw).abs() < s.exclude_heading
            && (b.speed - c.speed).abs() < s.exclude_speed
    })
}

/// The acceptance test of a demonstration: goal reached (0.15 m, 20 degrees, at rest), no collision
/// (the static map in static mode, the box in dynamic mode, and also the map there with
/// `map_clear`), speed, steering and yaw-rate limits.
pub fn check_demonstration(scene: &Scene, demo: &Demonstration, mode: Mode, map_clear: bool) -> Result<(), String> {
    let v = &scene.vehicle;
    let last = demo.states.last().ok_or("check_empty")?;
    if last.pose().distance(&scene.goal) > 0.15 || last.pose().yaw_error(&scene.goal) > 20f64.to_radians() {
        return Err("check_goal".into());
    }
    if last.v.abs() > 0.05 {
        return Err("check_goal_speed".into());
    }
    let collisions = if mode.has_box() { &demo.box_clearance } else { &demo.static_clearance };
    if collisions.iter().any(|&c| c <= 0.0) {
        return Err("check_collision".into());
    }
    if map_clear && mode.has_box() && demo.static_clearance.iter().any(|&c| c <= 0.0) {
        return Err("check_collision_static".into());
    }
    const TOL: f64 = 1e-6;
    for s in &demo.states {
        if s.v < v.min_speed - TOL || s.v > v.max_speed + TOL {
            return Err("check_speed".into());
        }
    }
    for (k, u) in demo.controls.iter().enumerate() {
        if u.steer.abs() > v.max_steer + TOL {
            return Err("check_steering".into());
        }
        if u.accel.abs() > v.max_accel + TOL {
            return Err("check_acceleration".into());
        }
        let (a, b) = (demo.states[k], demo.states[k + 1]);
        let yaw_rate = (b.yaw - a.yaw).abs() / demo.ts;
        let v_mean = a.v.abs().max(b.v.abs());
        if yaw_rate > v.max_yaw_rate(v_mean) + 1e-3 {
            return Err("check_yaw_rate".into());
        }
    }
    Ok(())
}

/// The result of a run, before it is written.
pub struct Dataset {
    pub samples: Vec<Sample>,
    pub attempts: usize,
    pub failures: BTreeMap<String, usize>,
    pub wall_time_s: f64,
    /// The commit of the code that generated it (taken at the start; `-dirty` when the working
    /// tree had uncommitted changes).
    pub git_commit: Option<String>,
}

/// [`generate`] under a progress bar (hidden without a terminal: then a log line every 5 %).
pub fn generate_with_bar(generator: &Generator<'_>) -> Result<Dataset, DatagenError> {
    let count = generator.config.count;
    let bar = indicatif::ProgressBar::new(count as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{elapsed_precise} [{bar:40}] {pos}/{len} demos ({per_sec}, eta {eta})")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let logged = std::sync::atomic::AtomicUsize::new(0);
    let step = (count / 20).max(1);
    let data = generate(generator, &|n| {
        bar.set_position(n as u64);
        if bar.is_hidden() && n >= logged.load(std::sync::atomic::Ordering::Relaxed) + step {
            logged.store(n, std::sync::atomic::Ordering::Relaxed);
            tracing::info!(kept = n, of = count, elapsed_s = bar.elapsed().as_secs(), "datagen progress");
        }
    })?;
    bar.finish();
    Ok(data)
}

/// Run attempts until `count` demonstrations are kept. `progress` is told the number kept so far.
pub fn generate(generator: &Generator<'_>, progress: &dyn Fn(usize)) -> Result<Dataset, DatagenError> {
    let cfg = &generator.config;
    let tic = Instant::now();
    let commit = git_commit();
    let max_attempts = cfg.count.saturating_mul(cfg.max_attempts_per_demo).max(cfg.wave);
    let mut samples = Vec::with_capacity(cfg.count);
    let mut failures: BTreeMap<String, usize> = BTreeMap::new();
    let mut next = 0;
    let mut attempts = 0;
    while samples.len() < cfg.count && next < max_attempts {
        let wave: Vec<Attempt> = (next..(next + cfg.wave).min(max_attempts)).into_par_iter().map(|i| generator.attempt(i)).collect();
        next += wave.len();
        for a in wave {
            if samples.len() >= cfg.count {
                break;
            }
            attempts += 1;
            match a {
                Ok(s) => samples.push(s),
                Err(reason) => *failures.entry(reason).or_default() += 1,
            }
        }
        progress(samples.len());
    }
    if samples.len() < cfg.count {
        return Err(DatagenError::TooFewSuccesses { got: samples.len(), want: cfg.count, attempts, failures });
    }
    Ok(Dataset { samples, attempts, failures, wall_time_s: tic.elapsed().as_secs_f64(), git_commit: commit })
}

/// Arrays of the dataset file (C order), see [`write`].
pub struct Arrays {
    pub tau: Vec<f32>,
    pub speed: Vec<f32>,
    pub controls: Vec<f32>,
    pub obstacle: Vec<f32>,
    pub obstacle_box: Vec<f64>,
    pub start: Vec<f64>,
    pub length: Vec<i64>,
    pub v_ref: Vec<f64>,
}

/// Lay the samples out as fixed-horizon arrays: shorter runs padded with the last state (speed and
/// controls 0), longer ones truncated.
pub fn to_arrays(samples: &[Sample], horizon: usize, dt: f64) -> Arrays {
    let n = samples.len();
    let l = horizon;
    let mut a = Arrays {
        tau: vec![0.0; n * 4 * l],
        speed: vec![0.0; n * l],
        controls: vec![0.0; n * 2 * l],
        obstacle: vec![0.0; n * 2 * l],
        obstacle_box: vec![0.0; n * 8],
        start: vec![0.0; n * 3],
        length: vec![0; n],
        v_ref: vec![0.0; n],
    };
    for (i, s) in samples.iter().enumerate() {
        let states = &s.demo.states;
        let last = states.len().saturating_sub(1);
        for j in 0..l {
            let st = states[j.min(last)];
            let base = i * 4 * l;
            a.tau[base + j] = st.x as f32;
            a.tau[base + l + j] = st.y as f32;
            a.tau[base + 2 * l + j] = st.yaw.cos() as f32;
            a.tau[base + 3 * l + j] = st.yaw.sin() as f32;
            a.speed[i * l + j] = if j <= last { st.v as f32 } else { 0.0 };
            if let Some(u) = s.demo.controls.get(j) {
                a.controls[i * 2 * l + j] = u.steer as f32;
                a.controls[i * 2 * l + l + j] = u.accel as f32;
            }
            if let Some(b) = &s.obstacle {
                let p = b.pose_at(j as f64 * dt);
                a.obstacle[i * 2 * l + j] = p.x as f32;
                a.obstacle[i * 2 * l + l + j] = p.y as f32;
            }
        }
        if let Some(b) = &s.obstacle {
            a.obstacle_box[i * 8..i * 8 + 8].copy_from_slice(&[b.length, b.width, b.x, b.y, b.yaw, b.speed, b.t_start, b.t_end]);
        }
        a.start[i * 3..i * 3 + 3].copy_from_slice(&[s.start.x, s.start.y, s.start.yaw]);
        a.length[i] = states.len() as i64;
        a.v_ref[i] = s.demo.v_ref;
    }
    a
}

/// The manifest written next to the arrays.
#[derive(Debug, Serialize)]
pub struct Manifest {
    pub format: &'static str,
    pub file: String,
    pub file_sha256: String,
    pub mode: Mode,
    pub dt: f64,
    pub horizon: usize,
    pub count: usize,
    pub seed: u64,
    pub scene: String,
    pub scene_file: String,
    pub scene_sha256: String,
    pub map_sha256: String,
    pub vehicle: rstp_proto::Vehicle,
    pub generator: DatagenConfig,
    pub attempts: usize,
    pub successes: usize,
    pub failures: BTreeMap<String, usize>,
    pub truncated: usize,
    pub arrays: BTreeMap<&'static str, String>,
    pub stats: BTreeMap<&'static str, f64>,
    pub git_commit: Option<String>,
    pub command: String,
}

fn sha256_file(path: &Path) -> Result<String, DatagenError> {
    let bytes = std::fs::read(path).map_err(|e| DatagenError::Io(format!("{}: {e}", path.display())))?;
    Ok(hex::encode(Sha256::digest(&bytes)))
}

/// The commit of the working tree, if it is a git checkout, with `-dirty` when tracked files have
/// uncommitted changes.
pub fn git_commit() -> Option<String> {
    let out = std::process::Command::new("git").args(["rev-parse", "HEAD"]).output().ok()?;
    let head = out.status.success().then(|| String::from_utf8_lossy(&out.stdout).trim().to_string())?;
    let dirty = std::process::Command::new("git")
        .args(["status", "--porcelain", "--untracked-files=no"])
        .output()
        .map(|o| !o.stdout.is_empty())
        .unwrap_or(false);
    Some(if dirty { format!("{head}-dirty") } else { head })
}

/// Write `DIR/demos.npz` and `DIR/manifest.json`; returns the manifest.
pub fn write(dir: &Path, scene: &Scene, cfg: &DatagenConfig, data: &Dataset, command: &str) -> Result<Manifest, DatagenError> {
    std::fs::create_dir_all(dir).map_err(|e| DatagenError::Io(format!("{}: {e}", dir.display())))?;
    let (n, l) = (data.samples.len() as u64, cfg.horizon as u64);
    let a = to_arrays(&data.samples, cfg.horizon, cfg.dt);
    let npz_path: PathBuf = dir.join("demos.npz");
    let mut w = NpzWriter::create(&npz_path)?;
    w.add("tau", &[n, 4, l], Array::F16(&a.tau))?;
    w.add("speed", &[n, l], Array::F16(&a.speed))?;
    w.add("controls", &[n, 2, l], Array::F16(&a.controls))?;
    if cfg.mode.has_box() {
        w.add("obstacle", &[n, 2, l], Array::F16(&a.obstacle))?;
        w.add("obstacle_box", &[n, 8], Array::F64(&a.obstacle_box))?;
    }
    w.add("start", &[n, 3], Array::F64(&a.start))?;
    w.add("length", &[n], Array::I64(&a.length))?;
    w.add("v_ref", &[n], Array::F64(&a.v_ref))?;
    w.finish()?;
    let mut arrays = BTreeMap::new();
    arrays.insert("tau", format!("float16 [N, 4, {l}]: x, y (m), cos yaw, sin yaw of the rear axle every dt; padded with the last state"));
    arrays.insert("speed", format!("float16 [N, {l}]: signed speed (m/s), 0 after the end"));
    arrays.insert("controls", format!("float16 [N, 2, {l}]: steering (rad), acceleration (m/s^2) applied after each state, 0 after the end"));
    if cfg.mode.has_box() {
        arrays.insert("obstacle", format!("float16 [N, 2, {l}]: the moving box's centre x, y every dt"));
        arrays.insert("obstacle_box", "float64 [N, 8]: length, width, x, y, yaw, speed, t_start, t_end of the box".into());
    }
    arrays.insert("start", "float64 [N, 3]: start pose x, y, yaw".into());
    arrays.insert("length", "int64 [N]: number of states of the run before padding/truncation (> L means truncated)".into());
    arrays.insert("v_ref", "float64 [N]: reference speed of the successful MPC attempt".into());
    let steps: usize = data.samples.iter().map(|s| s.demo.controls.len()).sum();
    let mean_solve = if steps > 0 {
        data.samples.iter().map(|s| s.demo.mean_solve_time * s.demo.controls.len() as f64).sum::<f64>() / steps as f64
    } else {
        0.0
    };
    let mut stats = BTreeMap::new();
    stats.insert("wall_time_s", data.wall_time_s);
    stats.insert("demos_per_minute", data.samples.len() as f64 / (data.wall_time_s / 60.0).max(1e-9));
    stats.insert("mean_mpc_solve_ms", mean_solve * 1e3);
    stats.insert("kept_share", data.samples.len() as f64 / data.attempts.max(1) as f64);
    stats.insert("mean_duration_s", data.samples.iter().map(|s| s.demo.duration()).sum::<f64>() / n.max(1) as f64);
    stats.insert("mean_gear_shifts", data.samples.iter().map(|s| s.gear_shifts as f64).sum::<f64>() / n.max(1) as f64);
    stats.insert("threads", rayon::current_num_threads() as f64);
    if cfg.mode.has_box() {
        // How much the boxes interact: the closest approach of the car to its box per demonstration.
        let closest: Vec<f64> =
            data.samples.iter().map(|s| s.demo.box_clearance.iter().copied().fold(f64::INFINITY, f64::min)).collect();
        let share = |d: f64| closest.iter().filter(|&&c| c < d).count() as f64 / closest.len().max(1) as f64;
        stats.insert("share_box_closer_than_0.3m", share(0.3));
        stats.insert("share_box_closer_than_0.5m", share(0.5));
        stats.insert("mean_closest_box_clearance_m", closest.iter().sum::<f64>() / closest.len().max(1) as f64);
    }
    if cfg.yield_to_box.is_some() {
        let share = |k: Yielded| data.samples.iter().filter(|s| s.yielded == k).count() as f64 / n.max(1) as f64;
        stats.insert("retimed_share", share(Yielded::Retimed));
        stats.insert("detoured_share", share(Yielded::Detoured));
    }
    let manifest = Manifest {
        format: "rstp-demonstrations/1",
        file: "demos.npz".into(),
        file_sha256: sha256_file(&npz_path)?,
        mode: cfg.mode,
        dt: cfg.dt,
        horizon: cfg.horizon,
        count: data.samples.len(),
        seed: cfg.seed,
        scene: scene.name.clone(),
        scene_file: scene.path.display().to_string(),
        scene_sha256: sha256_file(&scene.path)?,
        map_sha256: scene.map_sha256.clone(),
        vehicle: scene.vehicle.clone(),
        generator: cfg.clone(),
        attempts: data.attempts,
        successes: data.samples.len(),
        failures: data.failures.clone(),
        truncated: data.samples.iter().filter(|s| s.demo.states.len() > cfg.horizon).count(),
        arrays,
        stats,
        git_commit: data.git_commit.clone(),
        command: command.to_string(),
    };
    let json = serde_json::to_string_pretty(&manifest).map_err(|e| DatagenError::Io(e.to_string()))?;
    std::fs::write(dir.join("manifest.json"), json).map_err(|e| DatagenError::Io(e.to_string()))?;
    Ok(manifest)
}

/// Draw up to `max` demonstrations over the map (and the boxes' paths in dynamic mode).
pub fn picture(scene: &Scene, samples: &[Sample], max: usize) -> rstp_proto::picture::Picture {
    use rstp_proto::picture::{Picture, TrajStyle};
    let mut pic = Picture::new(scene);
    let step = (samples.len() / max.max(1)).max(1);
    for s in samples.iter().step_by(step).take(max) {
        let poses: Vec<Pose> = s.demo.states.iter().map(|st| st.pose()).collect();
        pic.poses(&poses, TrajStyle::Candidate, None);
        if let Some(b) = &s.obstacle {
            let track: Vec<Pose> = (0..=20).map(|k| b.pose_at(b.t_start + (b.t_end - b.t_start) * k as f64 / 20.0)).collect();
            pic.poses(&track, TrajStyle::Custom { color: "#d62728".into(), width: 0.02, opacity: 0.5 }, None);
            let c = b.pose_at(0.0);
            pic.marker(c.x, c.y, "#d62728", "");
        }
        pic.marker(s.start.x, s.start.y, "#1f77b4", "");
    }
    pic.title(&format!("{} demonstrations on {} (every {step}th of {})", samples.len().min(max), scene.name, samples.len()));
    pic
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ss() -> Scene {
        Scene::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenes/ss.toml")).unwrap()
    }

    fn run(scene: &Scene, mode: Mode, count: usize, seed: u64, dir: &Path) -> (Dataset, Manifest) {
        let mut cfg = DatagenConfig::new(mode, count, seed);
        cfg.wave = 4;
        let g = Generator::new(scene, cfg.clone(), vec![]).unwrap();
        let data = generate(&g, &|_| {}).unwrap();
        let m = write(dir, scene, &cfg, &data, "test").unwrap();
        (data, m)
    }

    #[test]
    fn tiny_static_run_is_deterministic_and_every_demo_passes_the_checks() {
        let scene = ss();
        let (d1, d2) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
        let (data, m1) = run(&scene, Mode::Static, 3, 11, d1.path());
        let (_, m2) = run(&scene, Mode::Static, 3, 11, d2.path());
        assert_eq!(m1.file_sha256, m2.file_sha256, "same seed, same bytes");
        assert_eq!(std::fs::read(d1.path().join("demos.npz")).unwrap(), std::fs::read(d2.path().join("demos.npz")).unwrap());
        assert_eq!(m1.successes, 3);
        assert_eq!(m1.attempts, m1.successes + m1.failures.values().sum::<usize>());
        let world = scene.static_world().unwrap();
        for s in &data.samples {
            assert!(check_demonstration(&scene, &s.demo, Mode::Static, false).is_ok());
            for st in &s.demo.states {
                assert!(!world.collides(&scene.vehicle, &st.pose()), "demo touches the map");
            }
        }
        // The file holds what the manifest says, padded to the horizon.
        let mut r = crate::data::npz::NpzReader::open(&d1.path().join("demos.npz")).unwrap();
        let (shape, tau) = r.read("tau").unwrap();
        assert_eq!(shape, vec![3, 4, 128]);
        let (_, len) = r.read("length").unwrap();
        for i in 0..3 {
            let n = (len[i] as usize).min(128);
            let last = data.samples[i].demo.states[n - 1];
            // Padded with the last state (float16: about 1e-3 m at these magnitudes).
            assert!((tau[i * 512 + 127] - last.x).abs() < 5e-3);
            assert!((tau[i * 512 + 128 + 127] - last.y).abs() < 5e-3);
            let (c, s) = (tau[i * 512 + 256 + 127], tau[i * 512 + 384 + 127]);
            assert!((c * c + s * s - 1.0).abs() < 5e-3);
        }
        // A different seed gives different demonstrations.
        let d3 = tempfile::tempdir().unwrap();
        let (_, m3) = run(&scene, Mode::Static, 3, 12, d3.path());
        assert_ne!(m1.file_sha256, m3.file_sha256);
    }

    #[test]
    fn dynamic_demos_avoid_their_box_and_never_use_the_composed_scenes_boxes() {
        let scene = ss();
        let dir = tempfile::tempdir().unwrap();
        let (data, m) = run(&scene, Mode::Dynamic, 2, 5, dir.path());
        assert_eq!(m.successes, 2);
        for s in &data.samples {
            let b = s.obstacle.expect("dynamic demos have a box");
            assert!(!is_like_composed_scene_box(&b, &BoxSampling::default()));
            assert!((0.0..=0.6).contains(&b.speed));
            for (k, st) in s.demo.states.iter().enumerate() {
                let c = b.pose_at(k as f64 * s.demo.ts);
                assert!(rstp_proto::geometry::footprint_box_clearance(&scene.vehicle, &st.pose(), &c, b.length, b.width) > 0.0);
            }
        }
        let mut r = crate::data::npz::NpzReader::open(&dir.path().join("demos.npz")).unwrap();
        assert_eq!(r.read("obstacle").unwrap().0, vec![2, 2, 128]);
    }

    #[test]
    fn map_clear_dynamic_demos_keep_off_the_map_and_the_box() {
        let scene = ss();
        let mut cfg = DatagenConfig::new(Mode::Dynamic, 3, 5).with_map_clear();
        cfg.wave = 4;
        let g = Generator::new(&scene, cfg, vec![]).unwrap();
        let data = generate(&g, &|_| {}).unwrap();
        assert_eq!(data.samples.len(), 3);
        let world = scene.static_world().unwrap();
        for s in &data.samples {
            let b = s.obstacle.expect("dynamic demos have a box");
            for (k, st) in s.demo.states.iter().enumerate() {
                assert!(world.clearance(&scene.vehicle, &st.pose(), 1.0) > 0.0, "state {k} touches the map");
                let c = b.pose_at(k as f64 * s.demo.ts);
                assert!(rstp_proto::geometry::footprint_box_clearance(&scene.vehicle, &st.pose(), &c, b.length, b.width) > 0.0);
            }
        }
        // The acceptance test itself: a run into a wall passes the plain dynamic test (the box is all
        // it looks at) and fails the map-clear one.
        let mut demo = data.samples[0].demo.clone();
        demo.static_clearance[5] = 0.0;
        assert!(check_demonstration(&scene, &demo, Mode::Dynamic, false).is_ok());
        assert_eq!(check_demonstration(&scene, &demo, Mode::Dynamic, true), Err("check_collision_static".to_string()));
    }

    /// Every state of a kept yielding demonstration is clear of the map and keeps the yield margin
    /// from its box at the state's time.
    fn assert_yields(scene: &Scene, data: &Dataset, margin: f64) {
        let world = scene.static_world().unwrap();
        for s in &data.samples {
            check_demonstration(scene, &s.demo, Mode::Dynamic, true).unwrap();
            let b = s.obstacle.expect("yielding demos have a box");
            for (k, st) in s.demo.states.iter().enumerate() {
                assert!(world.clearance(&scene.vehicle, &st.pose(), 1.0) > 0.0, "attempt {}: state {k} touches the map", s.attempt);
                let c = b.pose_at(k as f64 * s.demo.ts);
                let gap = rstp_proto::geometry::footprint_box_clearance(&scene.vehicle, &st.pose(), &c, b.length, b.width);
                assert!(gap >= margin - 1e-9, "attempt {}: state {k} is {gap} m from the box", s.attempt);
            }
        }
    }

    #[test]
    fn yielding_demos_wait_for_the_box_along_the_static_run() {
        let scene = ss();
        let y = YieldSettings::default();
        let mut cfg = DatagenConfig::new(Mode::Dynamic, 6, 8).with_yield(y);
        cfg.wave = 8;
        let g = Generator::new(&scene, cfg.clone(), vec![]).unwrap();
        let data = generate(&g, &|_| {}).unwrap();
        assert_eq!(data.samples.len(), 6);
        assert_yields(&scene, &data, y.box_margin);
        let s = data.samples.iter().find(|s| s.yielded == Yielded::Retimed).expect("a retimed demonstration among 6");
        // The static MPC's own run along the same reference meets the box: the box changed the timing,
        // not the path (every pose of the demonstration lies on the run's path).
        let path = g.planner.plan(&s.start).unwrap().path;
        let run = mpc::run_closed_loop(&scene, State::from_pose(s.start, 0.0), &path, &cfg.mpc, &[], cfg.max_time).unwrap();
        let b = s.obstacle.unwrap();
        let closest = run
            .states
            .iter()
            .enumerate()
            .map(|(k, st)| rstp_proto::geometry::footprint_box_clearance(&scene.vehicle, &st.pose(), &b.pose_at(k as f64 * run.ts), b.length, b.width))
            .fold(f64::INFINITY, f64::min);
        assert!(closest < y.box_margin, "the unretimed run keeps {closest} m from the box");
        let on_run = |p: &Pose| {
            run.states.windows(2).any(|w| {
                let (a, c) = (w[0].pose(), w[1].pose());
                let d2 = (c.x - a.x).powi(2) + (c.y - a.y).powi(2);
                let f = if d2 > 0.0 { (((p.x - a.x) * (c.x - a.x) + (p.y - a.y) * (c.y - a.y)) / d2).clamp(0.0, 1.0) } else { 0.0 };
                (a.x + f * (c.x - a.x) - p.x).hypot(a.y + f * (c.y - a.y) - p.y) < 1e-6
            })
        };
        assert!(s.demo.states.iter().all(|st| on_run(&st.pose())));
        assert!(s.demo.states.last().unwrap().pose().distance(&run.states.last().unwrap().pose()) < 1e-9);
    }

    #[test]
    fn yielding_demos_go_around_where_the_box_comes_to_rest() {
        let cs1 = Scene::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenes/cs1.toml")).unwrap();
        let y = YieldSettings::default();
        let mut cfg = DatagenConfig::new(Mode::SceneBox, 12, 9).with_yield(y);
        cfg.wave = 12;
        let g = Generator::new(&cs1, cfg, vec![]).unwrap();
        let data = generate(&g, &|_| {}).unwrap();
        assert_yields(&cs1, &data, y.box_margin);
        let s = data.samples.iter().find(|s| s.yielded == Yielded::Detoured).expect("a detour among 12 CS_1 demonstrations");
        // Along the first route no time law keeps clear of the box: CS_1's box parks on it.
        let path = g.planner.plan(&s.start).unwrap().path;
        let first = g.drive_and_time(s.start, &path, &cs1.obstacles[0], &y);
        let why = first.as_ref().err().map(String::as_str);
        assert!(matches!(why, Some("yield_no_time_law" | "yield_off_path")), "{why:?}");
    }

    #[test]
    fn scene_box_demos_avoid_the_scenes_own_box_and_need_one() {
        let scenes = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenes");
        let cs1 = Scene::load(&scenes.join("cs1.toml")).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let (data, m) = run(&cs1, Mode::SceneBox, 2, 3, dir.path());
        assert_eq!(m.successes, 2);
        for s in &data.samples {
            let b = s.obstacle.expect("scene-box demos have a box");
            assert_eq!(b, cs1.obstacles[0]);
            for (k, st) in s.demo.states.iter().enumerate() {
                let c = b.pose_at(k as f64 * s.demo.ts);
                assert!(rstp_proto::geometry::footprint_box_clearance(&cs1.vehicle, &st.pose(), &c, b.length, b.width) > 0.0);
            }
        }
        let mut r = crate::data::npz::NpzReader::open(&dir.path().join("demos.npz")).unwrap();
        assert_eq!(r.read("obstacle").unwrap().0, vec![2, 2, 128]);
        let json: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(dir.path().join("manifest.json")).unwrap()).unwrap();
        assert_eq!(json["mode"], "scene-box");
        // SS has no moving box: refused with a message naming the file.
        let ss = ss();
        let err = Generator::new(&ss, DatagenConfig::new(Mode::SceneBox, 1, 0), vec![]).err().unwrap();
        assert!(err.to_string().contains("exactly one moving box"), "{err}");
    }

    #[test]
    fn composed_scene_boxes_are_recognised() {
        let s = BoxSampling::default();
        for b in composed_scene_boxes() {
            assert!(is_like_composed_scene_box(&b, &s));
            let moved = MovingBox { x: b.x + 1.0, ..b };
            assert!(!is_like_composed_scene_box(&moved, &s));
        }
        // The shipped scene files hold exactly these boxes.
        for (i, f) in ["cs1.toml", "cs2.toml"].iter().enumerate() {
            let sc = Scene::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenes").join(f)).unwrap();
            let (a, b) = (sc.obstacles[0], composed_scene_boxes()[i]);
            assert!((a.x - b.x).abs() < 1e-12 && (a.y - b.y).abs() < 1e-12 && (a.yaw - b.yaw).abs() < 1e-9);
        }
    }
}
