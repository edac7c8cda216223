//! The planner interface the paper's planners share: a query (start, goal, start time) in, a
//! reference path and/or a timed trajectory out, with the planner's own timing and statistics.
//!
//! [`HybridAStarPlanner`] is the paper's "BLM" baseline: [`HybridAStar`] for the geometry, then a
//! trapezoidal speed profile per gear segment ([`time_parametrize`]) for the timing.

use crate::classical::hybrid_astar::{HybridAStar, HybridAStarConfig, HybridAStarError};
use crate::classical::reference_path::ReferencePath;
use rstp_proto::pose::wrap_angle;
use rstp_proto::{Pose, Scene, TrajPoint, Trajectory};
use serde::{Deserialize, Serialize};
use serde_json::json;
use std::time::{Duration, Instant};
use tracing::debug;

/// What to plan: from `start` to `goal` (reached at rest), starting at scene time `t0` (s).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PlanQuery {
    pub start: Pose,
    pub goal: Pose,
    pub t0: f64,
    /// How many requests for this start came before this one (0: the first). A sampling planner
    /// draws other noise for each, as `serve` does (its noise seed is the request id).
    #[serde(default)]
    pub attempt: u32,
}

/// What a planner returned. On failure `path` and `trajectory` are `None` and `failure` says why.
#[derive(Debug, Clone, PartialEq)]
pub struct PlanOutcome {
    /// The geometric path (gear labelled), for planners that make one.
    pub path: Option<ReferencePath>,
    /// The timed trajectory; its times are scene times, starting at the query's `t0`.
    pub trajectory: Option<Trajectory>,
    /// Wall-clock time the planner took for this query.
    pub planning_time: Duration,
    pub failure: Option<String>,
    /// Planner-specific numbers (expansions, lengths, ...), always with a `"planner"` name.
    pub stats: serde_json::Value,
}

impl PlanOutcome {
    pub fn is_success(&self) -> bool {
        self.failure.is_none() && (self.path.is_some() || self.trajectory.is_some())
    }
}

/// What a planner made of one request of the planning service.
#[derive(Debug, Clone, PartialEq)]
pub enum Served {
    /// The trajectory, times from 0 at its first point.
    Ok(Vec<TrajPoint>),
    /// No plan: the car stops, for this reason.
    Stop(String),
    /// The request cannot be planned (bad start, bad weights): it gets no plan.
    Refused(String),
}

/// What a planner that keeps a trace made of one query ([`Planner::plan_traced`]): the settings
/// it planned with (the query's `t0`, the attempt's noise seed) and its result.
#[derive(Debug, Clone)]
pub struct PlanTrace {
    pub settings: crate::pipeline::plan::PlanSettings,
    pub result: crate::pipeline::plan::PlanResult,
}

/// A planner: built once per scene, queried many times, shareable between threads. The
/// evaluation asks it [`Planner::plan`]; the planning service asks it [`Planner::serve`].
pub trait Planner: Send + Sync {
    fn name(&self) -> &str;
    /// How its stop reasons name it (default: its name).
    fn label(&self) -> &str {
        self.name()
    }
    fn plan(&self, query: &PlanQuery) -> PlanOutcome;
    /// Makes the first request as fast as the later ones (the server calls it once at start):
    /// RSTP samples one batch, so ONNX Runtime has run and the sampler knows its speed for the
    /// planning budget. Default: nothing to do.
    fn warm_up(&self) {}
    /// [`Planner::plan`] and, for a planner that keeps one, the query's trace (the settings it
    /// planned with, every batch's candidates and the filter's verdicts), for a recording
    /// (`eval --record`, `crate::record`). The outcome is the one `plan` returns. Default: no trace.
    fn plan_traced(&self, query: &PlanQuery) -> (PlanOutcome, Option<PlanTrace>) {
        (self.plan(query), None)
    }
    /// [`Planner::serve`] and, for a planner that keeps one, the request's trace (every batch's
    /// candidates and the filter's verdicts), for a recording (`crate::record`). Default: no trace.
    fn serve_traced(&self, scene: &Scene, start: &Pose, settings: &crate::pipeline::plan::PlanSettings) -> (Served, Option<crate::pipeline::plan::PlanResult>) {
        (self.serve(scene, start, settings), None)
    }
    /// One request of the planning service: from `start` to the goal of `scene` (the server's
    /// map, the request's goal and its moving boxes) with `settings` (the request's noise seed,
    /// composition and budget over the server's pipeline). The default plans the query from
    /// `start` to the request's goal at time 0 in the planner's own scene: a planner built for one
    /// scene does not see the request's moving boxes, nor the settings of the learned pipeline.
    fn serve(&self, scene: &Scene, start: &Pose, settings: &crate::pipeline::plan::PlanSettings) -> Served {
        let _ = settings;
        let out = self.plan(&PlanQuery { start: *start, goal: scene.goal, t0: 0.0, attempt: 0 });
        match (out.trajectory, out.failure) {
            (Some(t), None) if t.len() >= 2 => Served::Ok(rebase(t.points)),
            (_, Some(f)) => Served::Stop(format!("{}: {f}", self.label())),
            _ => Served::Stop(format!("{}: no trajectory", self.label())),
        }
    }
}

/// Times from 0 at the first point.
pub fn rebase(mut pts: Vec<TrajPoint>) -> Vec<TrajPoint> {
    if let Some(t0) = pts.first().map(|p| p.t) {
        for p in &mut pts {
            p.t -= t0;
        }
    }
    pts
}

/// The speed profile that turns a path into a trajectory: per gear segment, accelerate at
/// `accel` to `cruise_speed`, cruise, brake at `accel` to a stop at the segment's end (every gear
/// shift is a stop), sampled every `dt`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SpeedProfile {
    /// Cruise speed |v| (m/s).
    pub cruise_speed: f64,
    /// |acceleration| (m/s^2).
    pub accel: f64,
    /// Sampling time (s).
    pub dt: f64,
}

impl Default for SpeedProfile {
    fn default() -> Self {
        Self { cruise_speed: 0.8, accel: 1.0, dt: 0.1 }
    }
}

impl SpeedProfile {
    pub fn validate(&self) -> Result<(), String> {
        for (name, v) in [("cruise_speed", self.cruise_speed), ("accel", self.accel), ("dt", self.dt)] {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!("speed profile: {name} must be a positive number, got {v}"));
            }
        }
        Ok(())
    }
}

/// One gear segment on the time axis.
struct TimedSegment<'a> {
    points: &'a [crate::classical::reference_path::PathPoint],
    /// Cumulative arc length at each point (m).
    s: Vec<f64>,
    length: f64,
    sign: f64,
    peak: f64,
    t_acc: f64,
    t_cruise: f64,
    t_start: f64,
    duration: f64,
}

impl TimedSegment<'_> {
    /// Arc length and speed (>= 0) at time `tau` after the segment's start.
    fn at(&self, tau: f64, a: f64) -> (f64, f64) {
        let tau = tau.clamp(0.0, self.duration);
        let s_acc = 0.5 * a * self.t_acc * self.t_acc;
        if tau <= self.t_acc {
            (0.5 * a * tau * tau, a * tau)
        } else if tau <= self.t_acc + self.t_cruise {
            (s_acc + self.peak * (tau - self.t_acc), self.peak)
        } else {
            let left = (self.duration - tau).max(0.0);
            ((self.length - 0.5 * a * left * left).max(0.0), a * left)
        }
    }

    /// Pose at arc length `s` along the segment's polyline.
    fn pose_at(&self, s: f64) -> Pose {
        let n = self.points.len();
        let i = self.s.partition_point(|&x| x <= s).clamp(1, n.max(2) - 1);
        let (a, b) = (&self.points[i - 1], &self.points[i.min(n - 1)]);
        let span = self.s[i.min(n - 1)] - self.s[i - 1];
        let f = if span > 0.0 { ((s - self.s[i - 1]) / span).clamp(0.0, 1.0) } else { 1.0 };
        Pose::new(a.x + f * (b.x - a.x), a.y + f * (b.y - a.y), a.yaw + f * wrap_angle(b.yaw - a.yaw))
    }
}

/// Time a path with `profile` (see [`SpeedProfile`]): points every `dt` from `t0`, plus the final
/// point (the path's end, at rest); `v` is signed (negative in reverse). A path of zero length
/// gives two points at rest. An empty path gives an empty trajectory.
pub fn time_parametrize(path: &ReferencePath, profile: &SpeedProfile, t0: f64) -> Trajectory {
    let (a, vmax, dt) = (profile.accel, profile.cruise_speed, profile.dt);
    let Some(first) = path.points.first() else { return Trajectory::default() };
    let mut segs: Vec<TimedSegment> = Vec::new();
    let mut t = 0.0;
    for pts in path.segments() {
        let mut s = Vec::with_capacity(pts.len());
        let mut acc = 0.0;
        for (i, p) in pts.iter().enumerate() {
            if i > 0 {
                acc += (p.x - pts[i - 1].x).hypot(p.y - pts[i - 1].y);
            }
            s.push(acc);
        }
        if acc < 1e-9 {
            continue;
        }
        let peak = vmax.min((a * acc).sqrt());
        let t_acc = peak / a;
        let t_cruise = ((acc - peak * t_acc) / peak).max(0.0);
        let duration = 2.0 * t_acc + t_cruise;
        let sign = pts.last().map(|p| p.gear.sign()).unwrap_or(1.0);
        segs.push(TimedSegment { points: pts, s, length: acc, sign, peak, t_acc, t_cruise, t_start: t, duration });
        t += duration;
    }
    let total = t;
    if segs.is_empty() {
        let p = path.points.last().unwrap_or(first);
        return Trajectory::new(vec![
            TrajPoint { t: t0, x: p.x, y: p.y, yaw: p.yaw, v: 0.0 },
            TrajPoint { t: t0 + dt, x: p.x, y: p.y, yaw: p.yaw, v: 0.0 },
        ]);
    }
    let mut times: Vec<f64> = (0..).map(|k| k as f64 * dt).take_while(|&x| x < total - 1e-9).collect();
    times.push(total);
    let mut points = Vec::with_capacity(times.len());
    let mut k = 0;
    for tt in times {
        while k + 1 < segs.len() && tt >= segs[k + 1].t_start {
            k += 1;
        }
        let seg = &segs[k];
        let (s, v) = seg.at(tt - seg.t_start, a);
        let p = seg.pose_at(s);
        points.push(TrajPoint { t: t0 + tt, x: p.x, y: p.y, yaw: p.yaw, v: seg.sign * v });
    }
    // The path ends exactly where the trajectory ends.
    if let (Some(last), Some(end)) = (points.last_mut(), path.points.last()) {
        (last.x, last.y, last.yaw, last.v) = (end.x, end.y, end.yaw, 0.0);
    }
    Trajectory::new(points)
}

/// Hybrid A* behind the [`Planner`] interface (the paper's BLM baseline).
pub struct HybridAStarPlanner {
    planner: HybridAStar,
    profile: SpeedProfile,
}

impl HybridAStarPlanner {
    /// Build the planner for the scene's goal (queries to other goals work too, but pay for their
    /// own heuristic).
    pub fn new(scene: &Scene, config: HybridAStarConfig, profile: SpeedProfile) -> Result<Self, HybridAStarError> {
        Self::with_walls(scene, &[], config, profile)
    }

    /// [`HybridAStar::with_walls`]: the scene's map with `walls` added.
    pub fn with_walls(scene: &Scene, walls: &[Vec<[f64; 2]>], config: HybridAStarConfig, profile: SpeedProfile) -> Result<Self, HybridAStarError> {
        profile.validate().map_err(HybridAStarError::InvalidConfig)?;
        Ok(Self { planner: HybridAStar::with_walls(scene, walls, config)?, profile })
    }

    pub fn from_planner(planner: HybridAStar, profile: SpeedProfile) -> Result<Self, HybridAStarError> {
        profile.validate().map_err(HybridAStarError::InvalidConfig)?;
        Ok(Self { planner, profile })
    }

    pub fn inner(&self) -> &HybridAStar {
        &self.planner
    }

    pub fn profile(&self) -> &SpeedProfile {
        &self.profile
    }
}

fn same_pose(a: &Pose, b: &Pose) -> bool {
    a.distance(b) < 1e-9 && wrap_angle(a.yaw - b.yaw).abs() < 1e-9
}

impl Planner for HybridAStarPlanner {
    fn name(&self) -> &str {
        "hybrid_astar"
    }

    fn label(&self) -> &str {
        "hybrid A*"
    }

    fn plan(&self, query: &PlanQuery) -> PlanOutcome {
        self.plan_while(query, &|| true)
    }
}

impl HybridAStarPlanner {
    /// [`Planner::plan`] through [`HybridAStar::plan_while`]: the search ends once `go_on`
    /// answers false.
    pub fn plan_while(&self, query: &PlanQuery, go_on: &(dyn Fn() -> bool + Sync)) -> PlanOutcome {
        let started = Instant::now();
        let cached = same_pose(&query.goal, &self.planner.goal());
        let other;
        let planner = if cached {
            &self.planner
        } else {
            match self.planner.for_goal(query.goal) {
                Ok(p) => {
                    other = p;
                    &other
                }
                Err(e) => return failure(self.name(), &e, started.elapsed(), cached),
            }
        };
        match planner.plan_while(&query.start, go_on) {
            Ok(res) => {
                let trajectory = time_parametrize(&res.path, &self.profile, query.t0);
                let planning_time = started.elapsed();
                let st = &res.stats;
                let stats = json!({
                    "planner": self.name(),
                    "goal_cached": cached,
                    "expanded": st.expanded,
                    "generated": st.generated,
                    "analytic_attempts": st.analytic_attempts,
                    "analytic_length": st.analytic_length,
                    "cost": st.cost,
                    "search_ms": st.elapsed_ms,
                    "path_length": res.path.length(),
                    "gear_shifts": res.path.gear_shifts(),
                    "path_points": res.path.points.len(),
                    "duration_s": trajectory.duration(),
                });
                debug!(ms = planning_time.as_secs_f64() * 1e3, "hybrid A* planner: success");
                PlanOutcome { path: Some(res.path), trajectory: Some(trajectory), planning_time, failure: None, stats }
            }
            Err(e) => failure(self.name(), &e, started.elapsed(), cached),
        }
    }
}

fn failure(name: &str, e: &HybridAStarError, planning_time: Duration, cached: bool) -> PlanOutcome {
    let expanded = match e {
        HybridAStarError::NoPath { expanded }
        | HybridAStarError::Timeout { expanded, .. }
        | HybridAStarError::ExpansionLimit { expanded }
        | HybridAStarError::Stopped { expanded } => Some(*expanded),
        _ => None,
    };
    debug!(error = %e, "hybrid A* planner: failure");
    PlanOutcome {
        path: None,
        trajectory: None,
        planning_time,
        failure: Some(e.to_string()),
        stats: json!({ "planner": name, "goal_cached": cached, "error_kind": e.kind(), "expanded": expanded }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::classical::hybrid_astar::tests::{assert_valid_path, lab_scene, scene_from_polygons, LAB_GOAL};
    use crate::classical::reference_path::{Gear, PathPoint};
    use std::f64::consts::PI;

    fn straight(x0: f64, x1: f64, gear: Gear, step: f64) -> Vec<PathPoint> {
        let n = ((x1 - x0).abs() / step).round() as usize;
        (0..=n).map(|k| PathPoint { x: x0 + (x1 - x0) * k as f64 / n as f64, y: 0.0, yaw: 0.0, gear }).collect()
    }

    #[test]
    fn trapezoid_per_gear_segment() {
        // 2 m forwards, then 1 m back, then 0.2 m forwards (too short to reach cruise speed).
        let mut pts = straight(0.0, 2.0, Gear::Forward, 0.02);
        pts.extend(straight(2.0, 1.0, Gear::Reverse, 0.02).into_iter().skip(1));
        pts.extend(straight(1.0, 1.2, Gear::Forward, 0.02).into_iter().skip(1));
        let path = ReferencePath { points: pts };
        let prof = SpeedProfile::default();
        let traj = time_parametrize(&path, &prof, 5.0);
        traj.validate().unwrap();
        // Durations by hand: 2 m: 0.8 s up, 0.8 s down, 1.36 m at 0.8 m/s = 1.7 s -> 3.3 s;
        // 1 m: 1.6 s + 0.36 / 0.8 = 2.05 s; 0.2 m: peak sqrt(0.2) -> 2 sqrt(0.2) s.
        let expected = 3.3 + 2.05 + 2.0 * 0.2f64.sqrt();
        assert!((traj.duration() - expected).abs() < 1e-9, "{}", traj.duration());
        let p = &traj.points;
        assert_eq!(p[0].t, 5.0);
        assert_eq!(p[0].v, 0.0);
        let last = p[p.len() - 1];
        assert_eq!((last.x, last.v), (1.2, 0.0));
        for w in p.windows(2) {
            let dt = w[1].t - w[0].t;
            assert!(dt <= 0.1 + 1e-9 && dt > 0.0);
            assert!(w[1].v.abs() <= 0.8 + 1e-12);
            assert!((w[1].v - w[0].v).abs() <= 1.0 * dt + 1e-9, "accel at t {}", w[0].t);
        }
        // Positions follow the profile: at t = 0.4 s, s = a t^2 / 2 = 0.08 m.
        assert!((p[4].x - 0.08).abs() < 1e-9 && (p[4].v - 0.4).abs() < 1e-9);
        // Stopped at the first shift point at t = 3.3 s, reversing right after.
        let at = |t: f64| p.iter().find(|q| (q.t - 5.0 - t).abs() < 1e-9).copied().unwrap();
        let shift = at(3.3);
        assert!((shift.x - 2.0).abs() < 1e-9 && shift.v.abs() < 1e-9);
        assert!(at(3.5).v < 0.0 && at(3.5).x < 2.0);
        // The last leg is forwards again.
        assert!(at(5.5).v > 0.0);
    }

    #[test]
    fn degenerate_paths() {
        let prof = SpeedProfile::default();
        assert!(time_parametrize(&ReferencePath::default(), &prof, 0.0).is_empty());
        let one = ReferencePath { points: vec![PathPoint { x: 1.0, y: 2.0, yaw: 0.5, gear: Gear::Forward }; 2] };
        let t = time_parametrize(&one, &prof, 1.0);
        t.validate().unwrap();
        assert_eq!(t.len(), 2);
        assert!(t.points.iter().all(|p| p.v == 0.0 && p.x == 1.0));
        assert!(SpeedProfile { dt: 0.0, ..prof }.validate().is_err());
    }

    fn rect(x0: f64, y0: f64, x1: f64, y1: f64) -> Vec<[f64; 2]> {
        vec![[x0, y0], [x1, y0], [x1, y1], [x0, y1]]
    }

    #[test]
    fn hybrid_astar_planner_outcomes() {
        let dir = tempfile::tempdir().unwrap();
        let polys = vec![rect(0.0, -0.5, 4.2, -0.3), rect(0.0, 0.3, 4.2, 0.5), rect(4.0, -0.3, 4.2, 0.3)];
        let goal = Pose::new(-1.2, 0.9, PI / 2.0);
        let scene = scene_from_polygons(dir.path(), &polys, goal, [-2.5, -2.0, 4.5, 2.0]);
        let cfg = HybridAStarConfig::default();
        let planner: Box<dyn Planner> =
            Box::new(HybridAStarPlanner::new(&scene, cfg.clone(), SpeedProfile::default()).unwrap());
        assert_eq!(planner.name(), "hybrid_astar");

        let start = Pose::new(3.0, 0.0, 0.0);
        let out = planner.plan(&PlanQuery { start, goal, t0: 0.0, attempt: 0 });
        assert!(out.is_success(), "{:?}", out.failure);
        let path = out.path.as_ref().unwrap();
        assert_valid_path(&scene, &cfg, path, &start, &goal);
        let traj = out.trajectory.as_ref().unwrap();
        traj.validate().unwrap();
        let (a, b) = (traj.points[0], traj.points[traj.len() - 1]);
        assert!(a.pose().distance(&start) < 1e-12 && b.pose().distance(&goal) < 1e-12 && b.v == 0.0);
        // Backing out of the corridor: negative speeds.
        assert!(traj.points.iter().any(|p| p.v < -0.1));
        assert!(out.planning_time > Duration::ZERO);
        assert_eq!(out.stats["planner"], "hybrid_astar");
        assert_eq!(out.stats["goal_cached"], true);
        assert!(out.stats["expanded"].as_u64().unwrap() > 0);
        assert_eq!(out.stats["gear_shifts"].as_u64().unwrap() as usize, path.gear_shifts());

        // Another goal than the planner was built for.
        let goal2 = Pose::new(-1.5, -1.0, 0.0);
        let out = planner.plan(&PlanQuery { start, goal: goal2, t0: 2.0, attempt: 0 });
        assert!(out.is_success(), "{:?}", out.failure);
        assert_valid_path(&scene, &cfg, out.path.as_ref().unwrap(), &start, &goal2);
        assert_eq!(out.trajectory.as_ref().unwrap().points[0].t, 2.0);
        assert_eq!(out.stats["goal_cached"], false);

        // Failures: no path, no trajectory, a reason.
        let out = planner.plan(&PlanQuery { start: Pose::new(2.0, 0.4, 0.0), goal, t0: 0.0, attempt: 0 });
        assert!(!out.is_success() && out.path.is_none() && out.trajectory.is_none());
        assert_eq!(out.stats["error_kind"], "start_in_collision");
        assert!(out.failure.unwrap().contains("collision"));
        let out = planner.plan(&PlanQuery { start, goal: Pose::new(2.0, 0.36, 0.0), t0: 0.0, attempt: 0 });
        assert_eq!(out.stats["error_kind"], "goal_in_collision");
    }

    #[test]
    fn lab_trajectory_respects_the_profile() {
        let scene = lab_scene();
        let planner = HybridAStarPlanner::new(&scene, HybridAStarConfig::default(), SpeedProfile::default()).unwrap();
        let start = Pose::new(0.86, 0.03, 0.0);
        let out = planner.plan(&PlanQuery { start, goal: LAB_GOAL, t0: 0.0, attempt: 0 });
        let traj = out.trajectory.unwrap();
        traj.validate().unwrap();
        for w in traj.points.windows(2) {
            assert!(w[1].v.abs() <= 0.8 + 1e-12);
            // Average speed between samples matches the profile's speeds (a polyline of 2 cm
            // chords of arcs: the distance is the arc length up to a tiny chord error).
            let d = (w[1].x - w[0].x).hypot(w[1].y - w[0].y);
            let mean = 0.5 * (w[0].v.abs() + w[1].v.abs()) * (w[1].t - w[0].t);
            assert!(d <= mean + 0.01, "moves {d} but the profile allows {mean}");
        }
        let path_len = out.path.unwrap().length();
        assert!((traj.path_length() - path_len).abs() < 0.05 * path_len);
    }
}
