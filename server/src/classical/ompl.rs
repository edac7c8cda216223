//! OMPL's Reeds–Shepp RRT* and BIT*: the planners a user would pick instead of RSTP, through the
//! PyPI `ompl` package (pinned in `scripts/requirements-eval.txt`).
//!
//! [`OmplPlanner`] runs `scripts/ompl_plan.py` as a subprocess per query (`.venv/bin/python` by
//! default; `RSTP_PYTHON` and `RSTP_OMPL_SCRIPT` override): the request carries the map as the
//! [`DistanceField`] of the A* baseline and the car as its [`CircleCover`] (a conservative
//! footprint test), the Reeds–Shepp turning radius, the time budget and the seed. OMPL's
//! geometric path comes back with gear labels and is timed by [`time_parametrize`] with a
//! [`SpeedProfile`]. Both planners are anytime: they spend the whole budget improving the path.
//! The planning time reported is OMPL's own (set-up, solve, interpolation), measured inside the
//! script; the subprocess' wall time (Python start-up and JSON included) is in the stats as
//! `process_s`.

use crate::classical::astar::{AStarConfig, CircleCover, DistanceField};
use crate::classical::planner::{time_parametrize, PlanOutcome, PlanQuery, Planner, SpeedProfile};
use crate::classical::reference_path::{PathPoint, ReferencePath};
use rstp_proto::{Pose, Scene, Vehicle};
use serde::{Deserialize, Serialize};
use serde_json::json;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// Which OMPL planner.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum OmplKind {
    RrtStar,
    BitStar,
}

impl OmplKind {
    pub fn name(self) -> &'static str {
        match self {
            OmplKind::RrtStar => "rrtstar",
            OmplKind::BitStar => "bitstar",
        }
    }
}

/// Settings of the OMPL planners.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OmplConfig {
    /// OMPL's solve time per query (s).
    pub time_budget_s: f64,
    pub seed: u64,
    /// Extra clearance of the circle cover (m).
    pub margin: f64,
    /// Reeds–Shepp distance at which the goal is reached (m).
    pub goal_threshold: f64,
    /// OMPL's motion-check resolution (fraction of the space's extent).
    pub check_resolution: f64,
    /// Spacing of the path's points (m).
    pub sample_step: f64,
    /// The subprocess is killed after budget + this (s).
    pub process_timeout_margin_s: f64,
}

impl Default for OmplConfig {
    fn default() -> Self {
        Self {
            time_budget_s: 1.0,
            seed: 0,
            margin: 0.0,
            goal_threshold: 0.05,
            check_resolution: 0.002,
            sample_step: 0.02,
            process_timeout_margin_s: 30.0,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum OmplError {
    #[error("invalid OMPL configuration: {0}")]
    InvalidConfig(String),
    #[error("the OMPL script {0} does not exist (set RSTP_OMPL_SCRIPT)")]
    NoScript(String),
    #[error("python {python} cannot import ompl ({why}); install it: .venv/bin/pip install -r scripts/requirements-eval.txt")]
    NoOmpl { python: String, why: String },
    #[error(transparent)]
    Grid(#[from] crate::classical::astar::AStarError),
}

/// The Python interpreter: `RSTP_PYTHON`, else `.venv/bin/python` (in the working directory or
/// the workspace), else `python3`.
pub fn default_python() -> PathBuf {
    if let Some(p) = std::env::var_os("RSTP_PYTHON") {
        return PathBuf::from(p);
    }
    for c in [PathBuf::from(".venv/bin/python"), Path::new(env!("CARGO_MANIFEST_DIR")).join("../.venv/bin/python")] {
        if c.is_file() {
            return c;
        }
    }
    PathBuf::from("python3")
}

/// The script: `RSTP_OMPL_SCRIPT`, else `scripts/ompl_plan.py` in the working directory or the
/// workspace.
pub fn default_script() -> PathBuf {
    if let Some(p) = std::env::var_os("RSTP_OMPL_SCRIPT") {
        return PathBuf::from(p);
    }
    let local = PathBuf::from("scripts/ompl_plan.py");
    if local.is_file() {
        return local;
    }
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../scripts/ompl_plan.py")
}

/// Whether `python` can import `ompl` (Err says why not).
pub fn check_ompl(python: &Path) -> Result<(), OmplError> {
    let out = Command::new(python)
        .args(["-c", "import os, ompl.base, ompl.geometric; os._exit(0)"])
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .output()
        .map_err(|e| OmplError::NoOmpl { python: python.display().to_string(), why: e.to_string() })?;
    if out.status.success() {
        Ok(())
    } else {
        let err = String::from_utf8_lossy(&out.stderr);
        let why = err.lines().last().unwrap_or("import failed").to_string();
        Err(OmplError::NoOmpl { python: python.display().to_string(), why })
    }
}

#[derive(Debug, Deserialize)]
struct Answer {
    status: String,
    #[serde(default)]
    reason: Option<String>,
    #[serde(default)]
    path: Vec<PathPoint>,
    #[serde(default)]
    length: Option<f64>,
    #[serde(default)]
    solve_s: Option<f64>,
    #[serde(default)]
    setup_s: Option<f64>,
}

/// OMPL RRT* or BIT* behind the [`Planner`] interface (see the module docs).
#[derive(Debug, Clone)]
pub struct OmplPlanner {
    kind: OmplKind,
    config: OmplConfig,
    profile: SpeedProfile,
    python: PathBuf,
    script: PathBuf,
    vehicle: Vehicle,
    bounds: [f64; 4],
    /// The request without start, goal (built once per scene).
    base_request: serde_json::Value,
}

impl OmplPlanner {
    /// Builds the request for `scene` and checks that `python` imports `ompl`.
    pub fn new(
        scene: &Scene,
        kind: OmplKind,
        config: OmplConfig,
        profile: SpeedProfile,
        python: PathBuf,
        script: PathBuf,
    ) -> Result<Self, OmplError> {
        profile.validate().map_err(OmplError::InvalidConfig)?;
        if !(config.time_budget_s.is_finite() && config.time_budget_s > 0.0) {
            return Err(OmplError::InvalidConfig(format!("time_budget_s must be positive, got {}", config.time_budget_s)));
        }
        if !script.is_file() {
            return Err(OmplError::NoScript(script.display().to_string()));
        }
        check_ompl(&python)?;
        let world = scene.static_world().map_err(|e| crate::classical::astar::AStarError::Geometry(e.to_string()))?;
        let res = AStarConfig::default().resolution;
        let field = DistanceField::new(&world, &scene.bounds, res, 1.0)?;
        let cover = CircleCover::new(&scene.vehicle);
        let b = &scene.bounds;
        let bounds = [b.x_min, b.y_min, b.x_max, b.y_max];
        let (nx, ny) = field.dims();
        let base_request = json!({
            "planner": kind.name(),
            "time_budget_s": config.time_budget_s,
            "turning_radius": scene.vehicle.min_turning_radius(),
            "bounds": bounds,
            "goal_threshold": config.goal_threshold,
            "field": { "origin": field.origin(), "resolution": field.resolution(), "nx": nx, "ny": ny, "values": field.values() },
            "cover": { "offsets": cover.offsets, "radius": cover.radius },
            "margin": config.margin,
            "check_resolution": config.check_resolution,
            "sample_step": config.sample_step,
        });
        Ok(Self { kind, config, profile, python, script, vehicle: scene.vehicle.clone(), bounds, base_request })
    }

    pub fn kind(&self) -> OmplKind {
        self.kind
    }

    pub fn vehicle(&self) -> &Vehicle {
        &self.vehicle
    }

    pub fn bounds(&self) -> [f64; 4] {
        self.bounds
    }

    /// Run the script on one request; returns the answer and the process' wall time.
    fn call(&self, start: &Pose, goal: &Pose, seed: u64) -> Result<(Answer, Duration), String> {
        let mut req = self.base_request.clone();
        req["start"] = json!({ "x": start.x, "y": start.y, "yaw": start.yaw });
        req["goal"] = json!({ "x": goal.x, "y": goal.y, "yaw": goal.yaw });
        req["seed"] = json!(seed);
        let text = serde_json::to_vec(&req).map_err(|e| e.to_string())?;
        let started = Instant::now();
        let mut child = Command::new(&self.python)
            .arg(&self.script)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .map_err(|e| format!("cannot start {}: {e}", self.python.display()))?;
        if let Some(mut stdin) = child.stdin.take() {
            stdin.write_all(&text).map_err(|e| format!("writing the request: {e}"))?;
        }
        // The script is bounded by its budget; a hung interpreter is killed by the wait below.
        let deadline = self.config.time_budget_s + self.config.process_timeout_margin_s;
        loop {
            match child.try_wait() {
                Ok(Some(_)) => break,
                Ok(None) if started.elapsed().as_secs_f64() > deadline => {
                    let _ = child.kill();
                    let _ = child.wait();
                    return Err(format!("the OMPL script ran past {deadline:.0} s and was killed"));
                }
                Ok(None) => std::thread::sleep(Duration::from_millis(5)),
                Err(e) => return Err(format!("waiting for the OMPL script: {e}")),
            }
        }
        let out = child.wait_with_output().map_err(|e| format!("reading the OMPL answer: {e}"))?;
        let wall = started.elapsed();
        let stdout = String::from_utf8_lossy(&out.stdout);
        let line = stdout.lines().rev().find(|l| l.trim_start().starts_with('{')).ok_or_else(|| {
            let err = String::from_utf8_lossy(&out.stderr);
            use std::os::unix::process::ExitStatusExt as _;
            let how = match (out.status.code(), out.status.signal()) {
                (Some(c), _) => format!("exit status {c}"),
                (None, Some(sig)) => format!("killed by signal {sig}"),
                _ => "unknown exit".into(),
            };
            format!("the OMPL script gave no answer ({how}): {}", err.lines().last().unwrap_or(""))
        })?;
        let ans: Answer = serde_json::from_str(line).map_err(|e| format!("bad answer from the OMPL script: {e}"))?;
        Ok((ans, wall))
    }
}

impl Planner for OmplPlanner {
    fn name(&self) -> &str {
        self.kind.name()
    }

    fn plan(&self, query: &PlanQuery) -> PlanOutcome {
        let started = Instant::now();
        let fail = |why: String, stats: serde_json::Value, t: Duration| PlanOutcome {
            path: None,
            trajectory: None,
            planning_time: t,
            failure: Some(why),
            stats,
        };
        match self.call(&query.start, &query.goal, self.config.seed) {
            Err(e) => fail(e, json!({ "planner": self.name(), "error_kind": "process" }), started.elapsed()),
            Ok((ans, wall)) => {
                let solver = Duration::from_secs_f64(ans.solve_s.unwrap_or(0.0) + ans.setup_s.unwrap_or(0.0));
                let stats = json!({
                    "planner": self.name(),
                    "solve_s": ans.solve_s,
                    "setup_s": ans.setup_s,
                    "process_s": wall.as_secs_f64(),
                    "length": ans.length,
                    "time_budget_s": self.config.time_budget_s,
                });
                if ans.status != "ok" || ans.path.len() < 2 {
                    let why = ans.reason.unwrap_or_else(|| "no path".into());
                    let mut stats = stats;
                    stats["error_kind"] = json!("no_path");
                    return fail(format!("OMPL {}: {why}", self.name()), stats, solver);
                }
                let mut points = ans.path;
                // The path ends exactly at the query's poses (OMPL's are within goal_threshold).
                if let Some(first) = points.first_mut() {
                    (first.x, first.y, first.yaw) = (query.start.x, query.start.y, query.start.yaw);
                }
                let path = ReferencePath { points };
                let trajectory = time_parametrize(&path, &self.profile, query.t0);
                let mut stats = stats;
                stats["gear_shifts"] = json!(path.gear_shifts());
                stats["path_points"] = json!(path.points.len());
                stats["duration_s"] = json!(trajectory.duration());
                PlanOutcome { path: Some(path), trajectory: Some(trajectory), planning_time: solver, failure: None, stats }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::classical::hybrid_astar::tests::scene_from_polygons;

    fn rect(x0: f64, y0: f64, x1: f64, y1: f64) -> Vec<[f64; 2]> {
        vec![[x0, y0], [x1, y0], [x1, y1], [x0, y1]]
    }

    /// Runs where the venv has `ompl` (scripts/install-deps.sh installs it); says so and passes
    /// elsewhere.
    #[test]
    fn rrtstar_and_bitstar_go_round_a_wall() {
        let python = default_python();
        if let Err(e) = check_ompl(&python) {
            eprintln!("skipping the OMPL test: {e}");
            return;
        }
        let dir = tempfile::tempdir().unwrap();
        let goal = Pose::new(4.2, 0.8, 0.0);
        let scene = scene_from_polygons(dir.path(), &[rect(2.0, 0.0, 2.4, 1.8)], goal, [0.0, 0.0, 5.0, 3.0]);
        let world = scene.static_world().unwrap();
        for kind in [OmplKind::RrtStar, OmplKind::BitStar] {
            let cfg = OmplConfig { time_budget_s: 0.5, seed: 3, ..OmplConfig::default() };
            let p = OmplPlanner::new(&scene, kind, cfg, SpeedProfile::default(), python.clone(), default_script()).unwrap();
            let start = Pose::new(0.6, 0.8, 0.0);
            let out = p.plan(&PlanQuery { start, goal, t0: 1.0, attempt: 0 });
            assert!(out.is_success(), "{kind:?}: {:?}", out.failure);
            assert!(out.planning_time.as_secs_f64() >= 0.4, "anytime planners use the budget");
            let traj = out.trajectory.unwrap();
            traj.validate().unwrap();
            assert_eq!(traj.points[0].t, 1.0);
            let last = traj.points[traj.len() - 1];
            assert!(last.pose().distance(&goal) < 0.06, "{kind:?} ends at {last:?}");
            for q in &traj.points {
                assert!(!world.collides(&scene.vehicle, &q.pose()), "{kind:?} collides at {q:?}");
            }
            // Over the wall's top (y > 1.8 + half width).
            assert!(traj.points.iter().any(|q| q.y > 1.9));
        }
        // A goal inside the wall is a failure with a reason.
        let p = OmplPlanner::new(&scene, OmplKind::BitStar, OmplConfig { time_budget_s: 0.2, ..OmplConfig::default() }, SpeedProfile::default(), python, default_script()).unwrap();
        let out = p.plan(&PlanQuery { start: Pose::new(0.6, 0.8, 0.0), goal: Pose::new(2.2, 1.0, 0.0), t0: 0.0, attempt: 0 });
        assert!(!out.is_success());
        assert!(out.failure.unwrap().contains("goal"));
    }
}
