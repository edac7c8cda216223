//! `rstp-server demo --scene FILE`: the main job, end to end in one process.
//!
//! Today: plan from the scene's start with the Hybrid A* planner (the paper's BLM baseline, the
//! only planner built so far), track the plan with pure pursuit in the simulated car (50 Hz,
//! actuator limits, localization noise, the scene's moving boxes), and summarise the run.
//! The learned, composed planner and the MQTT deployment replace the planner and the in-process
//! link in later issues; the summary keys stay.

use crate::hybrid_astar::HybridAStarConfig;
use crate::planner::{HybridAStarPlanner, PlanQuery, Planner, SpeedProfile};
use rstp_onboard::track::{run_tracking, write_svg, TrackOptions};
use rstp_onboard::NoiseConfig;
use rstp_proto::Scene;
use serde::Serialize;
use std::path::PathBuf;

/// Settings of a demo run.
#[derive(Debug, Clone)]
pub struct DemoOptions {
    /// Localization noise of the simulated car (m and rad, standard deviation).
    pub noise: f64,
    pub seed: u64,
    /// Where to write the SVG of the run (None: no picture).
    pub svg: Option<PathBuf>,
}

/// Planning-time statistics (ms).
#[derive(Debug, Clone, Serialize)]
pub struct PlanningMs {
    pub median: f64,
    pub p99: f64,
}

/// The demo's summary (the `--json` object).
#[derive(Debug, Clone, Serialize)]
pub struct DemoSummary {
    pub scene: String,
    pub planner: String,
    pub reached_goal: bool,
    pub collisions: usize,
    pub min_clearance_m: f64,
    pub plans: usize,
    pub planning_ms: PlanningMs,
    pub stops: usize,
    pub tracking_error_m: f64,
    pub duration_s: f64,
    pub svg: Option<String>,
    /// Why the run ended early, if it did.
    pub failure: Option<String>,
}

#[derive(Debug, thiserror::Error)]
pub enum DemoError {
    #[error("scene {0} has no [start] pose; add one to run the demo")]
    NoStart(String),
    #[error("planner: {0}")]
    Planner(String),
    #[error("tracking: {0}")]
    Track(String),
}

/// Percentile of a non-empty sample (nearest rank).
pub fn percentile(values: &[f64], p: f64) -> f64 {
    if values.is_empty() {
        return f64::NAN;
    }
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    let rank = ((p / 100.0) * v.len() as f64).ceil() as usize;
    v[rank.clamp(1, v.len()) - 1]
}

/// Run the demo on a scene.
pub fn run_demo(scene: &Scene, opts: &DemoOptions) -> Result<DemoSummary, DemoError> {
    let start = scene.start.ok_or_else(|| DemoError::NoStart(scene.name.clone()))?;
    let planner = HybridAStarPlanner::new(scene, HybridAStarConfig::default(), SpeedProfile::default())
        .map_err(|e| DemoError::Planner(e.to_string()))?;
    let outcome = planner.plan(&PlanQuery { start, goal: scene.goal, t0: 0.0 });
    let plan_ms = [outcome.planning_time.as_secs_f64() * 1e3];
    let planning_ms = PlanningMs { median: percentile(&plan_ms, 50.0), p99: percentile(&plan_ms, 99.0) };
    let Some(traj) = outcome.trajectory.filter(|_| outcome.failure.is_none()) else {
        // No plan: the car stays where it is (an empty plan means stop).
        return Ok(DemoSummary {
            scene: scene.name.clone(),
            planner: planner.name().into(),
            reached_goal: false,
            collisions: 0,
            min_clearance_m: f64::NAN,
            plans: 0,
            planning_ms,
            stops: 1,
            tracking_error_m: 0.0,
            duration_s: 0.0,
            svg: None,
            failure: outcome.failure,
        });
    };
    let mut track = TrackOptions::default();
    track.sim.noise = NoiseConfig { sigma_xy: opts.noise, sigma_yaw: opts.noise };
    track.sim.seed = opts.seed;
    let report = run_tracking(scene, &traj, &track).map_err(|e| DemoError::Track(e.to_string()))?;
    let svg = match &opts.svg {
        Some(p) => {
            if let Some(dir) = p.parent() {
                std::fs::create_dir_all(dir).map_err(|e| DemoError::Track(format!("{}: {e}", dir.display())))?;
            }
            write_svg(scene, &traj, &report, p).map_err(|e| DemoError::Track(e.to_string()))?;
            Some(p.display().to_string())
        }
        None => None,
    };
    Ok(DemoSummary {
        scene: scene.name.clone(),
        planner: planner.name().into(),
        reached_goal: report.reached_goal,
        collisions: usize::from(report.collision.is_some()),
        min_clearance_m: report.min_clearance_m,
        plans: 1,
        planning_ms,
        stops: 0,
        tracking_error_m: report.tracking_error_m.mean,
        duration_s: report.duration_s,
        svg,
        failure: report.collision.map(|c| format!("collision at t = {:.2} s at ({:.2}, {:.2})", c.t, c.x, c.y)),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles() {
        let v = [5.0, 1.0, 3.0, 2.0, 4.0];
        assert_eq!(percentile(&v, 50.0), 3.0);
        assert_eq!(percentile(&v, 99.0), 5.0);
        assert_eq!(percentile(&v, 0.0), 1.0);
        assert!(percentile(&[], 50.0).is_nan());
    }

    #[test]
    fn static_scene_demo_reaches_the_goal_without_collision() {
        let scene = Scene::load(&std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenes/ss.toml")).unwrap();
        let s = run_demo(&scene, &DemoOptions { noise: 0.01, seed: 1, svg: None }).unwrap();
        assert!(s.reached_goal, "{s:?}");
        assert_eq!(s.collisions, 0);
        assert!(s.min_clearance_m > 0.0);
    }
}
