//! The models' quality gate: how many **raw** samples (no safety filter) of the reference sampler
//! are usable plans.
//!
//! Three stages, so that the sampler measured is the Python reference sampler
//! (`scripts/rstp_learn/sample.py`) while scene semantics (moving boxes, map geometry) stay in one
//! place, here:
//! 1. [`prepare`] writes one planning problem per sample: seeded initial noise `x_T` [N, 4, L],
//!    per-sample `start` [N, 3] (each start repeated `per_start` times), `goal` [3], and the moving
//!    boxes' constant-velocity centre trajectories `obstacles` [K, 2, L] from their state at `t0`
//!    (exactly what [`crate::pipeline::plan::RstpPlanner`] conditions on);
//! 2. the reference sampler turns it into trajectories `tau` [N, 4, L] (metres; x, y, cos, sin);
//! 3. [`check`] scores every sample against the real map and the moving boxes at each point's time.
//!
//! A sample is **collision-free** when the car's footprint, at every point and at poses
//! interpolated between points (at most [`GateSettings::max_gap_m`] apart), touches neither the map
//! nor a moving box at that time. It **reaches the goal** when it is connected: no step between
//! consecutive points is longer than the fastest the car can drive in one `dt`
//! (`v_max · dt · (1 + step_tolerance)`), so the inpainted goal at the last index is reached by
//! driving, not by a jump. A sample **passes** when both hold.

use crate::model::energy::Manifest;
use crate::data::npz::{Array, NpzError, NpzReader, NpzWriter};
use rstp_proto::geometry::{GeometryError, Obstacles};
use rstp_proto::{Pose, Scene, Vehicle};
use serde::Serialize;
use std::path::Path;

#[derive(Debug, thiserror::Error)]
pub enum GateError {
    #[error("npz: {0}")]
    Npz(#[from] NpzError),
    #[error("geometry: {0}")]
    Geometry(#[from] GeometryError),
    #[error("{0}")]
    Bad(String),
}

/// Scoring settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct GateSettings {
    /// Largest distance between checked poses (m); longer steps are interpolated.
    pub max_gap_m: f64,
    /// Allowed excess of a step over `v_max · dt`.
    pub step_tolerance: f64,
    /// Scene time of the first point (s).
    pub t0: f64,
}

impl Default for GateSettings {
    fn default() -> Self {
        Self { max_gap_m: 0.05, step_tolerance: 0.2, t0: 0.0 }
    }
}

/// Writes the problem file of stage 1. Returns the number of samples.
#[allow(clippy::too_many_arguments)]
pub fn prepare(
    scene: &Scene,
    starts: &[Pose],
    per_start: usize,
    seed: u64,
    manifest: &Manifest,
    t0: f64,
    obstacle_weight: f64,
    out: &Path,
) -> Result<usize, GateError> {
    if starts.is_empty() || per_start == 0 {
        return Err(GateError::Bad("no starts or zero samples per start".into()));
    }
    if !(obstacle_weight.is_finite() && obstacle_weight >= 0.0) {
        return Err(GateError::Bad(format!("the obstacle weight must be a finite number >= 0, got {obstacle_weight}")));
    }
    let l = manifest.horizon;
    let dt = manifest.dt;
    let n = starts.len() * per_start;
    let x_t = crate::model::ddim::standard_normal(seed, n * 4 * l);
    let mut start = Vec::with_capacity(n * 3);
    let mut index = Vec::with_capacity(n);
    for (i, s) in starts.iter().enumerate() {
        for _ in 0..per_start {
            start.extend([s.x, s.y, s.yaw]);
            index.push(i as i64);
        }
    }
    let goal = [scene.goal.x, scene.goal.y, scene.goal.yaw];
    let mut obstacles = Vec::with_capacity(scene.obstacles.len() * 2 * l);
    for o in &scene.obstacles {
        let p = o.pose_at(t0);
        let (vx, vy) = o.velocity_at(t0);
        let state = crate::model::ddim::ObstacleState { x: p.x, y: p.y, vx, vy, stamp: t0 };
        let (xs, ys) = crate::model::ddim::predict_constant_velocity(&state, t0, dt, l);
        obstacles.extend(xs);
        obstacles.extend(ys);
    }
    if let Some(dir) = out.parent() {
        std::fs::create_dir_all(dir).map_err(|e| GateError::Bad(format!("{}: {e}", dir.display())))?;
    }
    let mut w = NpzWriter::create(out)?;
    w.add("x_T", &[n as u64, 4, l as u64], Array::F32(&x_t))?;
    w.add("start", &[n as u64, 3], Array::F64(&start))?;
    w.add("goal", &[3], Array::F64(&goal))?;
    w.add("start_index", &[n as u64], Array::I64(&index))?;
    if !scene.obstacles.is_empty() {
        w.add("obstacles", &[scene.obstacles.len() as u64, 2, l as u64], Array::F64(&obstacles))?;
        let weights = vec![obstacle_weight; scene.obstacles.len()];
        w.add("weights", &[scene.obstacles.len() as u64], Array::F64(&weights))?;
    }
    w.finish()?;
    Ok(n)
}

/// The verdict on one sample: its start and its [`Score`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct SampleVerdict {
    pub start_index: usize,
    #[serde(flatten)]
    pub score: Score,
}

impl SampleVerdict {
    pub fn passes(&self) -> bool {
        self.score.collision_free && self.score.reaches_goal
    }
}

/// Shares over all samples.
#[derive(Debug, Clone, Serialize)]
pub struct GateSummary {
    pub scene: String,
    pub samples: usize,
    pub starts: usize,
    pub collision_free: f64,
    /// Shares clear of the static map alone and of the moving boxes alone: which one a composed
    /// scene's samples fail on (the base model knows the map, the obstacle term the boxes).
    pub map_free: f64,
    pub boxes_free: f64,
    pub reaches_goal: f64,
    /// Collision-free and reaching the goal: the gate's number.
    pub pass: f64,
    /// Starts with at least one passing sample in their batch.
    pub starts_with_a_pass: f64,
    pub median_max_step_m: f64,
    pub settings: GateSettings,
}

/// Trajectories [N, 4, L] (x, y, cos, sin; metres) as poses per sample.
pub fn poses_of(tau: &[f64], n: usize, l: usize) -> Vec<Vec<Pose>> {
    (0..n)
        .map(|i| {
            let b = &tau[i * 4 * l..(i + 1) * 4 * l];
            (0..l).map(|j| Pose { x: b[j], y: b[l + j], yaw: b[3 * l + j].atan2(b[2 * l + j]) }).collect()
        })
        .collect()
}

/// The score of one sample's poses.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Score {
    /// Touches neither the static map nor a moving box (at each pose's time).
    pub collision_free: bool,
    /// Touches no static obstacle (the boxes left out).
    pub map_free: bool,
    /// Touches no moving box (the map left out).
    pub boxes_free: bool,
    /// Connected: no step longer than the top speed allows (plus the tolerance).
    pub reaches_goal: bool,
    /// Longest step between consecutive points (m).
    pub max_step_m: f64,
    /// Smallest clearance to map and boxes over the checked poses (m; 0 on contact).
    pub min_clearance_m: f64,
}

/// Scores one sample's poses (times `t0 + j·dt`).
pub fn score(obstacles: &Obstacles<'_>, vehicle: &Vehicle, poses: &[Pose], dt: f64, settings: &GateSettings) -> Score {
    let mut max_step: f64 = 0.0;
    let mut min_clear = f64::INFINITY;
    let (mut map_free, mut boxes_free) = (true, true);
    let mut test = |p: &Pose, t: f64| {
        map_free &= !obstacles.world().collides(vehicle, p);
        boxes_free &= obstacles.box_clearance(vehicle, p, t, 1e-6) > 0.0;
    };
    for j in 0..poses.len() {
        let p = poses[j];
        let t = settings.t0 + j as f64 * dt;
        let c = obstacles.clearance(vehicle, &p, t, 1.0);
        min_clear = min_clear.min(c);
        test(&p, t);
        if j + 1 < poses.len() {
            let q = poses[j + 1];
            let step = (q.x - p.x).hypot(q.y - p.y);
            max_step = max_step.max(step);
            let k = (step / settings.max_gap_m).ceil() as usize;
            for m in 1..k {
                let f = m as f64 / k as f64;
                let dyaw = rstp_proto::pose::wrap_angle(q.yaw - p.yaw);
                let pi = Pose { x: p.x + f * (q.x - p.x), y: p.y + f * (q.y - p.y), yaw: p.yaw + f * dyaw };
                test(&pi, t + f * dt);
            }
        }
    }
    let reaches_goal = max_step <= vehicle.max_speed.max(-vehicle.min_speed) * dt * (1.0 + settings.step_tolerance);
    Score {
        collision_free: map_free && boxes_free,
        map_free,
        boxes_free,
        reaches_goal,
        max_step_m: max_step,
        min_clearance_m: min_clear.max(0.0),
    }
}

/// What [`check`] gives: the summary, one verdict per sample, and the samples' poses.
pub type GateCheck = (GateSummary, Vec<SampleVerdict>, Vec<Vec<Pose>>);

/// Stage 3: scores the sampler's result against the scene.
pub fn check(
    scene: &Scene,
    problem: &Path,
    result: &Path,
    dt: f64,
    settings: &GateSettings,
) -> Result<GateCheck, GateError> {
    let (_, index) = NpzReader::open(problem)?.read("start_index")?;
    let (shape, tau) = NpzReader::open(result)?.read("tau")?;
    if shape.len() != 3 || shape[1] != 4 || shape[0] as usize != index.len() {
        return Err(GateError::Bad(format!(
            "tau has shape {shape:?}; the problem has {} samples of [4, L]",
            index.len()
        )));
    }
    let (n, l) = (shape[0] as usize, shape[2] as usize);
    let world = scene.static_world()?;
    let obstacles = Obstacles::new(&world, &scene.obstacles);
    let all = poses_of(&tau, n, l);
    let verdicts: Vec<SampleVerdict> = {
        use rayon::prelude::*;
        all.par_iter()
            .zip(index.par_iter())
            .map(|(poses, &i)| {
                SampleVerdict { start_index: i as usize, score: score(&obstacles, &scene.vehicle, poses, dt, settings) }
            })
            .collect()
    };
    let share = |f: &dyn Fn(&SampleVerdict) -> bool| verdicts.iter().filter(|v| f(v)).count() as f64 / n as f64;
    let n_starts = verdicts.iter().map(|v| v.start_index).max().map_or(0, |m| m + 1);
    let mut any_pass = vec![false; n_starts];
    for v in &verdicts {
        any_pass[v.start_index] |= v.passes();
    }
    let steps: Vec<f64> = verdicts.iter().map(|v| v.score.max_step_m).collect();
    let summary = GateSummary {
        scene: scene.name.clone(),
        samples: n,
        starts: n_starts,
        collision_free: share(&|v| v.score.collision_free),
        map_free: share(&|v| v.score.map_free),
        boxes_free: share(&|v| v.score.boxes_free),
        reaches_goal: share(&|v| v.score.reaches_goal),
        pass: share(&|v| v.passes()),
        starts_with_a_pass: any_pass.iter().filter(|&&b| b).count() as f64 / n_starts.max(1) as f64,
        median_max_step_m: rstp_proto::stats::percentile(&steps, 50.0),
        settings: *settings,
    };
    Ok((summary, verdicts, all))
}

/// A picture of the batches of the first `starts` starts (candidates drawn, passing ones as chosen).
pub fn picture(
    scene: &Scene,
    verdicts: &[SampleVerdict],
    poses: &[Vec<Pose>],
    starts: &[usize],
    title: &str,
) -> rstp_proto::picture::Picture {
    use rstp_proto::picture::{Picture, TrajStyle};
    let mut pic = Picture::new(scene);
    pic.title(title);
    for (v, p) in verdicts.iter().zip(poses) {
        if starts.contains(&v.start_index) {
            let style = if v.passes() { TrajStyle::Chosen } else { TrajStyle::Candidate };
            pic.poses(p, style, None);
        }
    }
    pic
}

/// `rstp-server gate prepare|check` (driven by `scripts/quality-gate.sh`).
#[derive(Debug, clap::Subcommand)]
pub enum GateCommand {
    /// Stage 1: write the problem file (seeded noise, starts, goal, obstacle predictions).
    Prepare {
        #[arg(long)]
        scene: std::path::PathBuf,
        /// Start set (data/test_sets/d_a.json or d_c.json).
        #[arg(long)]
        starts: std::path::PathBuf,
        /// Use a seeded random subset of this many starts (default: all).
        #[arg(long)]
        subset: Option<usize>,
        #[arg(long, default_value_t = 8)]
        per_start: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// A model manifest (horizon and dt come from it).
        #[arg(long)]
        model: std::path::PathBuf,
        #[arg(long, default_value_t = 0.0)]
        t0: f64,
        /// Composition weight nu_i of every obstacle term (default: the planner's, `plan::Weights`).
        #[arg(long, default_value_t = crate::pipeline::plan::Weights::default().obstacle as f64)]
        obstacle_weight: f64,
        #[arg(long)]
        out: std::path::PathBuf,
    },
    /// Stage 3: score the reference sampler's result.
    Check {
        #[arg(long)]
        scene: std::path::PathBuf,
        #[arg(long)]
        problem: std::path::PathBuf,
        #[arg(long)]
        result: std::path::PathBuf,
        #[arg(long)]
        model: std::path::PathBuf,
        #[arg(long, default_value_t = 0.0)]
        t0: f64,
        /// Summary JSON.
        #[arg(long)]
        json: Option<std::path::PathBuf>,
        /// Picture of the batches of the first 4 starts.
        #[arg(long)]
        svg: Option<std::path::PathBuf>,
    },
}

fn manifest_of(path: &Path) -> Result<Manifest, GateError> {
    let m = crate::model::energy::manifest_path_for(path).map_err(|e| GateError::Bad(e.to_string()))?;
    Manifest::read(&m).map_err(|e| GateError::Bad(e.to_string()))
}

/// Runs a gate subcommand; returns the text to print.
pub fn run_cli(cmd: &GateCommand) -> Result<String, GateError> {
    match cmd {
        GateCommand::Prepare { scene, starts, subset, per_start, seed, model, t0, obstacle_weight, out } => {
            use rand::seq::SliceRandom;
            use rand::SeedableRng;
            let scene = Scene::load(scene).map_err(|e| GateError::Bad(e.to_string()))?;
            let mut poses = crate::data::test_sets::load_poses(starts).map_err(|e| GateError::Bad(e.to_string()))?;
            if let Some(k) = subset {
                let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(*seed);
                poses.shuffle(&mut rng);
                poses.truncate(*k);
            }
            let n = prepare(&scene, &poses, *per_start, *seed, &manifest_of(model)?, *t0, *obstacle_weight, out)?;
            Ok(format!("{}: {n} samples ({} starts x {per_start})", out.display(), poses.len()))
        }
        GateCommand::Check { scene, problem, result, model, t0, json, svg } => {
            let scene = Scene::load(scene).map_err(|e| GateError::Bad(e.to_string()))?;
            let settings = GateSettings { t0: *t0, ..GateSettings::default() };
            let (summary, verdicts, poses) = check(&scene, problem, result, manifest_of(model)?.dt, &settings)?;
            let text = serde_json::to_string_pretty(&summary).map_err(|e| GateError::Bad(e.to_string()))?;
            if let Some(p) = json {
                std::fs::write(p, &text).map_err(|e| GateError::Bad(format!("{}: {e}", p.display())))?;
            }
            if let Some(p) = svg {
                let title = format!(
                    "{}: raw samples of 4 starts (bold: collision-free and connected), pass {:.1} %",
                    scene.name,
                    100.0 * summary.pass
                );
                picture(&scene, &verdicts, &poses, &[0, 1, 2, 3], &title)
                    .save(p)
                    .map_err(|e| GateError::Bad(e.to_string()))?;
            }
            Ok(text)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ss() -> Scene {
        Scene::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenes/ss.toml")).unwrap()
    }

    #[test]
    fn a_straight_drive_in_free_space_passes_and_a_jump_or_a_wall_fails() {
        let scene = ss();
        let world = scene.static_world().unwrap();
        let obs = Obstacles::new(&world, &scene.obstacles);
        let s = GateSettings::default();
        let start = scene.start.unwrap();
        // 10 points 0.1 m apart along the start heading from the scene's (free) start.
        let line = |step: f64| -> Vec<Pose> {
            (0..10)
                .map(|j| Pose {
                    x: start.x + j as f64 * step * start.yaw.cos(),
                    y: start.y + j as f64 * step * start.yaw.sin(),
                    yaw: start.yaw,
                })
                .collect()
        };
        let sc = score(&obs, &scene.vehicle, &line(0.02), 0.1, &s);
        assert!(sc.collision_free && sc.map_free && sc.boxes_free && sc.reaches_goal, "{sc:?}");
        // A step of 1 m per 0.1 s (10 m/s) is no drive.
        let mut jump = line(0.02);
        jump[9].x += 1.0;
        let sc = score(&obs, &scene.vehicle, &jump, 0.1, &s);
        assert!(!sc.reaches_goal && sc.max_step_m > 0.9);
        // Through the map: from the start to 20 m away crosses the map's boundary walls.
        let far: Vec<Pose> = (0..100).map(|j| Pose { x: start.x + 0.2 * j as f64, y: start.y, yaw: 0.0 }).collect();
        let sc = score(&obs, &scene.vehicle, &far, 0.1, &s);
        assert!(!sc.collision_free && !sc.map_free && sc.boxes_free && sc.min_clearance_m == 0.0, "{sc:?}");
    }

    #[test]
    fn the_score_tells_a_moving_box_from_the_map() {
        let scene = Scene::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenes/cs1.toml")).unwrap();
        let world = scene.static_world().unwrap();
        let obs = Obstacles::new(&world, &scene.obstacles);
        let b = &scene.obstacles[0];
        // Parked on the box's start at t = 0 (free space of the map): a box collision only. The same
        // poses 5 s later: the box has driven 2 m west and they are clear of everything.
        let poses: Vec<Pose> = (0..5).map(|_| Pose { x: b.x, y: b.y, yaw: 0.0 }).collect();
        let sc = score(&obs, &scene.vehicle, &poses, 0.1, &GateSettings::default());
        assert!(sc.map_free && !sc.boxes_free && !sc.collision_free, "{sc:?}");
        let later = GateSettings { t0: 5.0, ..GateSettings::default() };
        let sc = score(&obs, &scene.vehicle, &poses, 0.1, &later);
        assert!(sc.map_free && sc.boxes_free && sc.collision_free, "{sc:?}");
    }
}
