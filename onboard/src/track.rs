//! `rstp-onboard track`: drive a planned trajectory with pure pursuit in the simulated car.
//!
//! [`run_tracking`] starts the [`SimCar`] at the trajectory's first point at rest (sim time 0),
//! runs [`PurePursuit`] at the sim's rate on the measured (noised) pose until the tracker is done,
//! the car collides, or the timeout (trajectory duration + `timeout_margin_s`, unless given) runs
//! out, and reports: whether the scene goal was reached (within `goal_tolerance_m` and
//! `goal_yaw_tolerance_deg`, at rest, no collision), the first collision, the minimum clearance
//! (capped at the sim's `clearance_cap`), the cross-track error of the true pose (mean and max over
//! the ticks) and the duration. [`track_command`] is the CLI around it.

use crate::pure_pursuit::{PurePursuit, PurePursuitConfig};
use crate::sim::{NoiseConfig, SimCar, SimConfig, SimError};
use rstp_proto::pose::wrap_angle;
use rstp_proto::scene::SceneError;
use rstp_proto::trajectory::TrajectoryError;
use rstp_proto::{Pose, Scene, State, TrajPoint, Trajectory};
use serde::Serialize;
use std::path::PathBuf;

/// Settings of a tracking run; [`Default`] gives the documented defaults.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackOptions {
    /// The simulated car (rate 50 Hz, noise off, seed 0, clearance cap 2 m).
    pub sim: SimConfig,
    /// The tracker.
    pub pure_pursuit: PurePursuitConfig,
    /// Give up after this much sim time (s); `None`: trajectory duration + `timeout_margin_s`.
    pub timeout_s: Option<f64>,
    /// Default 10 s.
    pub timeout_margin_s: f64,
    /// Goal reached within this distance of the scene goal (m). Default 0.15.
    pub goal_tolerance_m: f64,
    /// … and this heading difference (degrees). Default 20.
    pub goal_yaw_tolerance_deg: f64,
    /// … at a speed below this (m/s). Default 0.05.
    pub stopped_speed: f64,
    /// The trajectory's first point may lie at most this far outside the scene bounds (m).
    /// Default 1.
    pub start_bounds_margin_m: f64,
    /// Measure the cross-track error at every tick (default true). A caller that only needs the
    /// outcome and the clearance (the planner's tracking check) turns it off: it is a distance to
    /// the whole segment's polyline per tick, a quarter of the run's cost.
    pub measure_tracking_error: bool,
}

impl Default for TrackOptions {
    fn default() -> Self {
        Self {
            sim: SimConfig::default(),
            pure_pursuit: PurePursuitConfig::default(),
            timeout_s: None,
            timeout_margin_s: 10.0,
            goal_tolerance_m: 0.15,
            goal_yaw_tolerance_deg: 20.0,
            stopped_speed: 0.05,
            start_bounds_margin_m: 1.0,
            measure_tracking_error: true,
        }
    }
}

/// How a run ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Outcome {
    /// The tracker came to rest at the end of the trajectory.
    Finished,
    /// The car touched an obstacle (the run stops there).
    Collision,
    /// The timeout ran out first.
    Timeout,
}

/// Where and when the car first touched an obstacle.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct CollisionReport {
    pub t: f64,
    pub x: f64,
    pub y: f64,
}

/// Mean and maximum of an error (m).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Default)]
pub struct ErrorStats {
    pub mean: f64,
    pub max: f64,
}

/// The result of a tracking run (serialised by `track --json`).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TrackReport {
    /// Within the goal tolerances of the scene goal, at rest, without a collision.
    pub reached_goal: bool,
    /// The first collision, or null.
    pub collision: Option<CollisionReport>,
    /// Minimum clearance over the run (m, capped).
    pub min_clearance_m: f64,
    /// Clearance of the car standing at the trajectory's first pose, before it moves (m, capped):
    /// `min_clearance_m` is never above it.
    pub start_clearance_m: f64,
    /// Cross-track error of the true pose to the trajectory (m).
    pub tracking_error_m: ErrorStats,
    /// Sim time when the run ended (s).
    pub duration_s: f64,
    pub outcome: Outcome,
    /// Final true pose and speed.
    pub final_pose: Pose,
    pub final_speed_mps: f64,
    /// Distance and heading difference of the final pose to the scene goal.
    pub goal_distance_m: f64,
    pub goal_yaw_error_deg: f64,
    /// Distance of the final pose to the trajectory's last point (m).
    pub end_distance_m: f64,
    pub trajectory_duration_s: f64,
    pub noise: NoiseConfig,
    pub seed: u64,
    /// The executed true states, one per tick from t = 0 (not serialised).
    #[serde(skip)]
    pub executed: Trajectory,
}

/// Why a run could not be started; every message says what is wrong.
#[derive(Debug, thiserror::Error)]
pub enum TrackError {
    #[error(transparent)]
    Scene(#[from] SceneError),
    #[error(transparent)]
    Trajectory(#[from] TrajectoryError),
    #[error(
        "the trajectory starts at ({x:.3}, {y:.3}), more than {margin} m outside the scene bounds \
         x [{x_min:.3}, {x_max:.3}], y [{y_min:.3}, {y_max:.3}]: is it for this scene?"
    )]
    StartOutsideBounds { x: f64, y: f64, margin: f64, x_min: f64, x_max: f64, y_min: f64, y_max: f64 },
    #[error(transparent)]
    Sim(#[from] SimError),
    #[error("invalid option: {0}")]
    Options(String),
    #[error("cannot write {path}: {source}")]
    Write { path: String, source: std::io::Error },
    #[error(transparent)]
    Picture(#[from] rstp_proto::picture::PictureError),
}

/// Track `traj` in `scene` with the simulated car (see the module docs).
pub fn run_tracking(scene: &Scene, traj: &Trajectory, opts: &TrackOptions) -> Result<TrackReport, TrackError> {
    traj.validate()?;
    let first = traj.points[0];
    let (b, m) = (&scene.bounds, opts.start_bounds_margin_m);
    if !(first.x >= b.x_min - m && first.x <= b.x_max + m && first.y >= b.y_min - m && first.y <= b.y_max + m) {
        return Err(TrackError::StartOutsideBounds {
            x: first.x,
            y: first.y,
            margin: m,
            x_min: b.x_min,
            x_max: b.x_max,
            y_min: b.y_min,
            y_max: b.y_max,
        });
    }
    let timeout = opts.timeout_s.unwrap_or(traj.duration() + opts.timeout_margin_s);
    if !(timeout.is_finite() && timeout > 0.0) {
        return Err(TrackError::Options(format!("the timeout must be a positive number of seconds, got {timeout}")));
    }
    let mut car = SimCar::new(scene, State::from_pose(first.pose(), 0.0), opts.sim)?;
    let start_clearance = car.clearance();
    let mut pp = PurePursuit::new(traj.clone(), scene.vehicle.clone(), opts.pure_pursuit);
    tracing::debug!(
        scene = %scene.name,
        points = traj.len(),
        duration = traj.duration(),
        segments = pp.segments().len(),
        timeout,
        "tracking"
    );
    let record = |car: &SimCar, out: &mut Vec<TrajPoint>| {
        let s = car.true_state();
        out.push(TrajPoint { t: car.time(), x: s.x, y: s.y, yaw: s.yaw, v: s.v });
    };
    let mut executed = Vec::with_capacity(((timeout * opts.sim.rate_hz).ceil() as usize).min(1 << 20) + 1);
    record(&car, &mut executed);
    let (mut err_sum, mut err_max, mut n) = (0.0, 0.0f64, 0usize);
    let outcome = loop {
        if car.collision().is_some() {
            break Outcome::Collision;
        }
        if pp.is_done() {
            break Outcome::Finished;
        }
        if car.time() >= timeout - 1e-9 {
            break Outcome::Timeout;
        }
        let measured = car.measured_state();
        let cmd = pp.control(car.time(), &measured);
        if pp.is_done() {
            // Done: the car is nearly at rest; hold the brake until it stands (a few ticks).
            while car.true_state().v.abs() > 1e-6 && car.collision().is_none() && car.time() < timeout - 1e-9 {
                car.step(cmd);
                record(&car, &mut executed);
            }
            continue;
        }
        car.step(cmd);
        record(&car, &mut executed);
        if opts.measure_tracking_error {
            let e = pp.tracking_error(&car.true_state().pose());
            err_sum += e;
            err_max = err_max.max(e);
            n += 1;
        }
    };
    let s = car.true_state();
    let goal = scene.goal;
    let goal_distance = s.pose().distance(&goal);
    let goal_yaw_error = wrap_angle(s.yaw - goal.yaw).abs().to_degrees();
    let end = traj.points[traj.len() - 1];
    let collision = car.collision().map(|c| CollisionReport { t: c.t, x: c.pose.x, y: c.pose.y });
    let reached_goal = collision.is_none()
        && goal_distance <= opts.goal_tolerance_m
        && goal_yaw_error <= opts.goal_yaw_tolerance_deg
        && s.v.abs() < opts.stopped_speed;
    let report = TrackReport {
        reached_goal,
        collision,
        min_clearance_m: car.min_clearance(),
        start_clearance_m: start_clearance,
        tracking_error_m: ErrorStats { mean: if n > 0 { err_sum / n as f64 } else { 0.0 }, max: err_max },
        duration_s: car.time(),
        outcome,
        final_pose: s.pose(),
        final_speed_mps: s.v,
        goal_distance_m: goal_distance,
        goal_yaw_error_deg: goal_yaw_error,
        end_distance_m: (s.x - end.x).hypot(s.y - end.y),
        trajectory_duration_s: traj.duration(),
        noise: opts.sim.noise,
        seed: opts.sim.seed,
        executed: Trajectory::new(executed),
    };
    tracing::debug!(?outcome, reached_goal, duration = report.duration_s, "tracking ended");
    Ok(report)
}

/// Arguments of `rstp-onboard track`.
#[derive(Debug, Clone, clap::Args)]
pub struct TrackArgs {
    /// Scene file (TOML, see docs/scenes.md).
    #[arg(long)]
    pub scene: PathBuf,
    /// Trajectory JSON: a list of {t, x, y, yaw, v} or an object with a "trajectory" list (the
    /// output of `rstp-server plan --json`).
    #[arg(long)]
    pub trajectory: PathBuf,
    /// Localisation noise: standard deviation of x and y in metres AND of the heading in radians
    /// (the same number for both). 0 = off.
    #[arg(long, default_value_t = 0.0)]
    pub noise: f64,
    /// Seed of the localisation noise.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Write an SVG picture of the scene, the plan and the executed path.
    #[arg(long, value_name = "OUT")]
    pub svg: Option<PathBuf>,
    /// Print one JSON object instead of the text report.
    #[arg(long)]
    pub json: bool,
    /// Stop after S seconds of sim time (default: trajectory duration + 10 s).
    #[arg(long, value_name = "S")]
    pub timeout: Option<f64>,
}

impl TrackArgs {
    /// The run options these arguments ask for.
    pub fn options(&self) -> Result<TrackOptions, TrackError> {
        if !(self.noise.is_finite() && self.noise >= 0.0) {
            return Err(TrackError::Options(format!("--noise must be a number >= 0, got {}", self.noise)));
        }
        if let Some(t) = self.timeout {
            if !(t.is_finite() && t > 0.0) {
                return Err(TrackError::Options(format!("--timeout must be a positive number of seconds, got {t}")));
            }
        }
        if let Some(svg) = &self.svg {
            let ext = svg.extension().and_then(|e| e.to_str()).unwrap_or("").to_ascii_lowercase();
            if ext != "svg" {
                return Err(TrackError::Options(format!(
                    "--svg {}: the picture is SVG, give a file name ending in .svg",
                    svg.display()
                )));
            }
        }
        let mut o = TrackOptions::default();
        o.sim.noise = NoiseConfig { sigma_xy: self.noise, sigma_yaw: self.noise };
        o.sim.seed = self.seed;
        o.timeout_s = self.timeout;
        Ok(o)
    }
}

/// Run `track`: load, track, write the picture if asked; returns the report and the text to print
/// (JSON or the human-readable report).
pub fn track_command(args: &TrackArgs) -> Result<(TrackReport, String), TrackError> {
    let opts = args.options()?;
    let scene = Scene::load(&args.scene)?;
    let traj = Trajectory::load(&args.trajectory)?;
    let report = run_tracking(&scene, &traj, &opts)?;
    if let Some(path) = &args.svg {
        write_svg(&scene, &traj, &report, path)?;
    }
    let text = if args.json { report_json(&report) } else { report_text(&scene, &report) };
    Ok((report, text))
}

/// The JSON object of `track --json`.
pub fn report_json(report: &TrackReport) -> String {
    // Plain numbers, options and strings: serialisation cannot fail (NaN would become null).
    serde_json::to_string_pretty(report).unwrap_or_else(|e| format!("{{\"error\": \"{e}\"}}"))
}

/// The human-readable report of `track`.
pub fn report_text(scene: &Scene, r: &TrackReport) -> String {
    let mut out = String::new();
    out.push_str(&format!("scene: {}\n", scene.name));
    out.push_str(&format!(
        "outcome: {}\n",
        match r.outcome {
            Outcome::Finished => "finished (the tracker came to rest at the end of the trajectory)",
            Outcome::Collision => "stopped by a collision",
            Outcome::Timeout => "timed out before the tracker finished",
        }
    ));
    out.push_str(&format!(
        "reached goal: {} ({:.3} m and {:.1} deg from the scene goal, speed {:.3} m/s)\n",
        if r.reached_goal { "yes" } else { "NO" },
        r.goal_distance_m,
        r.goal_yaw_error_deg,
        r.final_speed_mps
    ));
    match r.collision {
        Some(c) => out.push_str(&format!("collision: at t = {:.2} s, at ({:.3}, {:.3})\n", c.t, c.x, c.y)),
        None => out.push_str("collision: none\n"),
    }
    out.push_str(&format!("minimum clearance: {:.3} m\n", r.min_clearance_m));
    out.push_str(&format!(
        "tracking error: mean {:.3} m, max {:.3} m\n",
        r.tracking_error_m.mean, r.tracking_error_m.max
    ));
    out.push_str(&format!("duration: {:.2} s (trajectory {:.2} s)\n", r.duration_s, r.trajectory_duration_s));
    out
}

/// The picture of a run: the scene, the plan (reference style), the executed path (every 0.1 s at
/// 50 Hz), the final footprint, the moving boxes at a few times and a marker at a collision.
/// The file name must end in `.svg`.
pub fn write_svg(scene: &Scene, traj: &Trajectory, report: &TrackReport, path: &std::path::Path) -> Result<(), TrackError> {
    use rstp_proto::picture::{Picture, TrajStyle};
    let poses = report.executed.poses();
    let every = ((0.1 * report.executed.len() as f64 / report.duration_s.max(1e-9)).round() as usize).max(1);
    let mut thin: Vec<Pose> = poses.iter().step_by(every).copied().collect();
    if let Some(last) = poses.last() {
        if thin.last() != Some(last) {
            thin.push(*last);
        }
    }
    let mut pic = Picture::new(scene);
    let verdict = match (report.collision, report.reached_goal) {
        (Some(_), _) => "collision",
        (None, true) => "goal reached",
        (None, false) => "goal not reached",
    };
    pic.title(&format!("{}: pure pursuit, {verdict}, {:.1} s", scene.name, report.duration_s));
    if !scene.obstacles.is_empty() {
        let n = 5;
        let times: Vec<f64> = (0..=n).map(|k| report.duration_s * k as f64 / n as f64).collect();
        pic.obstacle_ghosts(&times);
    }
    pic.trajectory(traj, TrajStyle::Reference, Some("plan"));
    pic.poses(&thin, TrajStyle::Executed, Some("executed"));
    pic.footprints(&[report.final_pose], 1, "#d62728");
    if let Some(c) = report.collision {
        pic.marker(c.x, c.y, "#000000", &format!("collision at t = {:.2} s", c.t));
    }
    pic.save(path)?;
    tracing::info!(path = %path.display(), "picture written");
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pure_pursuit::tests::model_trajectory;
    use std::path::Path;

    /// A scene file with a TPCAP map (one wall with its near face at x = 3) in `dir`.
    fn wall_scene(dir: &Path) -> PathBuf {
        std::fs::write(dir.join("wall.csv"), "0,0,0,1,0,0,1,4,3,-2,3.5,-2,3.5,2,3,2\n").unwrap();
        let toml = r#"
name = "wall"
vehicle = "f1tenth"
[map]
format = "tpcap"
file = "wall.csv"
[goal]
x = 1.5
y = 0.0
yaw = 0.0
[bounds]
x_min = -2.0
y_min = -2.0
x_max = 5.0
y_max = 2.0
"#;
        let p = dir.join("wall.toml");
        std::fs::write(&p, toml).unwrap();
        p
    }

    fn write_traj(dir: &Path, traj: &Trajectory) -> PathBuf {
        let p = dir.join("traj.json");
        std::fs::write(&p, traj.to_json()).unwrap();
        p
    }

    fn args(scene: PathBuf, trajectory: PathBuf) -> TrackArgs {
        TrackArgs { scene, trajectory, noise: 0.0, seed: 0, svg: None, json: true, timeout: None }
    }

    /// 1.5 m straight ahead from the origin: 1 s accelerating at 1, 0.5 s cruising, 1 s braking.
    fn straight() -> Trajectory {
        model_trajectory(State::default(), &[(1.0, 0.0, 1.0), (0.5, 0.0, 0.0), (1.0, 0.0, -1.0)])
    }

    #[test]
    fn json_report_has_the_keys_and_reaches_the_goal() {
        let dir = tempfile::tempdir().unwrap();
        let scene = wall_scene(dir.path());
        let traj = straight();
        let (report, text) = track_command(&args(scene, write_traj(dir.path(), &traj))).unwrap();
        let v: serde_json::Value = serde_json::from_str(&text).unwrap();
        for key in ["reached_goal", "collision", "min_clearance_m", "tracking_error_m", "duration_s"] {
            assert!(v.get(key).is_some(), "missing key {key} in {text}");
        }
        assert!(v["tracking_error_m"]["mean"].is_number() && v["tracking_error_m"]["max"].is_number());
        assert!(v["collision"].is_null());
        assert_eq!(v["reached_goal"], serde_json::Value::Bool(true), "{text}");
        assert_eq!(report.outcome, Outcome::Finished);
        assert!(report.tracking_error_m.max < 0.01);
        // The bumper stops at 1.5 + 0.449 from a wall at 3: clearance about 1.05 m.
        assert!((report.min_clearance_m - 1.051).abs() < 0.1, "{}", report.min_clearance_m);
        assert!(
            report.duration_s >= traj.duration() - 0.3 && report.duration_s < traj.duration() + 1.0,
            "took {} s for a {} s trajectory",
            report.duration_s,
            traj.duration()
        );
        assert_eq!(report.executed.points[0].t, 0.0);
        // The text report says the same.
        let text = report_text(&Scene::load(&dir.path().join("wall.toml")).unwrap(), &report);
        assert!(text.contains("reached goal: yes") && text.contains("collision: none"), "{text}");
    }

    #[test]
    fn driving_into_the_wall_is_a_collision_in_the_report() {
        let dir = tempfile::tempdir().unwrap();
        let scene = wall_scene(dir.path());
        // 4 m straight: through the wall at x = 3.
        let traj = model_trajectory(State::default(), &[(1.0, 0.0, 1.0), (3.0, 0.0, 0.0), (1.0, 0.0, -1.0)]);
        let (report, text) = track_command(&args(scene, write_traj(dir.path(), &traj))).unwrap();
        let v: serde_json::Value = serde_json::from_str(&text).unwrap();
        assert!(!report.reached_goal);
        assert_eq!(report.outcome, Outcome::Collision);
        let c = report.collision.unwrap();
        // Bumper at the wall: rear axle at 3 - 0.449, within one tick at 1 m/s.
        assert!((c.x - 2.551).abs() < 0.03, "{c:?}");
        assert!((v["collision"]["t"].as_f64().unwrap() - c.t).abs() < 1e-12);
        assert_eq!(report.min_clearance_m, 0.0);
        assert!((report.duration_s - c.t).abs() < 1e-12, "the run stops at the collision");
    }

    #[test]
    fn svg_picture_is_written() {
        let dir = tempfile::tempdir().unwrap();
        let traj = model_trajectory(State::default(), &[(1.0, 0.0, 1.0), (3.0, 0.0, 0.0), (1.0, 0.0, -1.0)]);
        let mut a = args(wall_scene(dir.path()), write_traj(dir.path(), &traj));
        let out = dir.path().join("run.svg");
        a.svg = Some(out.clone());
        let (report, _) = track_command(&a).unwrap();
        assert!(report.collision.is_some());
        let svg = std::fs::read_to_string(&out).unwrap();
        assert!(svg.starts_with("<?xml") || svg.starts_with("<svg"), "{}", &svg[..svg.len().min(100)]);
        for needle in ["traj-reference", "traj-executed", "collision at t", "footprint"] {
            assert!(svg.contains(needle), "no {needle} in the picture");
        }
        a.svg = Some(dir.path().join("run.png"));
        assert!(matches!(track_command(&a), Err(TrackError::Options(_))));
    }

    #[test]
    fn bad_input_is_a_clear_error() {
        let dir = tempfile::tempdir().unwrap();
        let scene = wall_scene(dir.path());
        let missing = args(scene.clone(), dir.path().join("nope.json"));
        let e = track_command(&missing).unwrap_err();
        assert!(matches!(e, TrackError::Trajectory(TrajectoryError::Io { .. })), "{e}");
        assert!(e.to_string().contains("nope.json"));
        let bad = dir.path().join("bad.json");
        std::fs::write(&bad, "[{\"t\": 0, \"x\": 1").unwrap();
        let e = track_command(&args(scene.clone(), bad)).unwrap_err();
        assert!(matches!(e, TrackError::Trajectory(TrajectoryError::Json(_))), "{e}");
        let e = track_command(&args(dir.path().join("none.toml"), write_traj(dir.path(), &straight()))).unwrap_err();
        assert!(matches!(e, TrackError::Scene(_)), "{e}");
        // A trajectory starting 100 m away from the bounds.
        let far = model_trajectory(State::new(100.0, 0.0, 0.0, 0.0), &[(1.0, 0.0, 1.0)]);
        let e = track_command(&args(scene.clone(), write_traj(dir.path(), &far))).unwrap_err();
        assert!(matches!(e, TrackError::StartOutsideBounds { .. }), "{e}");
        assert!(e.to_string().contains("outside the scene bounds"));
        let mut a = args(scene, write_traj(dir.path(), &straight()));
        a.noise = -1.0;
        assert!(matches!(track_command(&a), Err(TrackError::Options(_))));
    }

    #[test]
    fn timeout_ends_the_run() {
        let dir = tempfile::tempdir().unwrap();
        let mut a = args(wall_scene(dir.path()), write_traj(dir.path(), &straight()));
        a.timeout = Some(1.0);
        let (report, _) = track_command(&a).unwrap();
        assert_eq!(report.outcome, Outcome::Timeout);
        assert!(!report.reached_goal);
        assert!((report.duration_s - 1.0).abs() < 0.021);
    }

    #[test]
    fn noise_runs_are_reproducible() {
        let dir = tempfile::tempdir().unwrap();
        let mut a = args(wall_scene(dir.path()), write_traj(dir.path(), &straight()));
        a.noise = 0.02;
        a.seed = 5;
        let (r1, t1) = track_command(&a).unwrap();
        let (_, t2) = track_command(&a).unwrap();
        assert_eq!(t1, t2);
        a.seed = 6;
        let (r3, _) = track_command(&a).unwrap();
        assert_ne!(r1.tracking_error_m, r3.tracking_error_m);
        assert_eq!(r1.noise.sigma_yaw, 0.02);
    }

    #[test]
    fn tracks_in_the_lab_scene() {
        // The lab scene SS, when present: 0.8 m straight ahead from its demo start along the
        // bottom corridor.
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenes/ss.toml");
        if !path.is_file() {
            eprintln!("skipping: {} is missing", path.display());
            return;
        }
        let scene = Scene::load(&path).unwrap();
        let start = scene.start.unwrap_or(Pose::new(0.86, 0.03, 0.0));
        let traj = model_trajectory(State::from_pose(start, 0.0), &[(0.9, 0.0, 1.0), (0.9, 0.0, -1.0)]);
        let report = run_tracking(&scene, &traj, &TrackOptions::default()).unwrap();
        assert_eq!(report.outcome, Outcome::Finished, "{report:?}");
        assert!(report.collision.is_none());
        assert!(!report.reached_goal, "the scene goal is far away");
        assert!(report.min_clearance_m > 0.0 && report.min_clearance_m <= 2.0);
        assert!(report.end_distance_m < 0.1);
    }
}
