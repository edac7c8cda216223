//! Tracking a plan with the paper's MPC (server::mpc, eq. (mpc) with gamma = 0: reference
//! tracking), for the kinematic-feasibility metric.
//!
//! The demonstrations' receding-horizon loop (`mpc::drive`: one reference speed, gear segment by
//! gear segment, the same stall and goal tests), which keeps the executed states whatever the
//! outcome, so a run that stalls or collides still gives a tracking error. The plan's
//! trajectory becomes a [`ReferencePath`] with the gear of each point taken from the direction of
//! motion that reaches it.

use crate::mpc::{drive, CollisionWith, DemoFailure, MpcSettings};
use crate::classical::reference_path::{Gear, PathPoint, ReferencePath};
use rstp_proto::geometry::StaticWorld;
use rstp_proto::{Scene, State, Trajectory};
use serde::Serialize;

/// How an MPC tracking run ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum MpcOutcome {
    /// At rest at the scene goal (0.15 m, 20 degrees).
    Goal,
    /// At rest at the path's end but not at the goal.
    EndNotGoal,
    CollisionStatic,
    CollisionMoving,
    Stalled,
    Timeout,
    SolverFailed,
    Invalid,
}

impl MpcOutcome {
    pub fn is_collision(self) -> bool {
        matches!(self, MpcOutcome::CollisionStatic | MpcOutcome::CollisionMoving)
    }
}

/// The executed run.
#[derive(Debug, Clone)]
pub struct MpcTrack {
    pub outcome: MpcOutcome,
    /// True states every `ts` from the plan's first point.
    pub states: Vec<State>,
    pub ts: f64,
    /// Minimum footprint clearance to the static map and the boxes over the run (m, capped).
    pub min_clearance: f64,
}

/// The plan as a gear-labelled path (consecutive duplicates dropped).
pub fn trajectory_to_path(traj: &Trajectory) -> ReferencePath {
    let mut points: Vec<PathPoint> = Vec::with_capacity(traj.len());
    let mut gear = Gear::Forward;
    // The first motion's gear labels the first point.
    for w in traj.points.windows(2) {
        let (dx, dy) = (w[1].x - w[0].x, w[1].y - w[0].y);
        if dx.hypot(dy) > 1e-6 {
            gear = if dx * w[0].yaw.cos() + dy * w[0].yaw.sin() >= 0.0 { Gear::Forward } else { Gear::Reverse };
            break;
        }
    }
    for (k, p) in traj.points.iter().enumerate() {
        if let Some(prev) = points.last() {
            let (dx, dy) = (p.x - prev.x, p.y - prev.y);
            if dx.hypot(dy) <= 1e-6 {
                continue;
            }
            let yaw = traj.points[k - 1].yaw;
            gear = if dx * yaw.cos() + dy * yaw.sin() >= 0.0 { Gear::Forward } else { Gear::Reverse };
        }
        points.push(PathPoint { x: p.x, y: p.y, yaw: p.yaw, gear });
    }
    ReferencePath { points }
}

/// Track `traj` from its first point at rest with the MPC at reference speed `v_ref`
/// (`mpc::drive`, the demonstrations' loop; collisions checked per `settings.collision_check`).
pub fn track(scene: &Scene, world: &StaticWorld, traj: &Trajectory, settings: &MpcSettings, v_ref: f64, max_time: f64) -> MpcTrack {
    let ts = settings.ts;
    let Some(first) = traj.points.first() else {
        return MpcTrack { outcome: MpcOutcome::Invalid, states: Vec::new(), ts, min_clearance: f64::NAN };
    };
    let start = State::from_pose(first.pose(), 0.0);
    let path = trajectory_to_path(traj);
    if path.points.len() < 2 {
        return MpcTrack { outcome: MpcOutcome::Invalid, states: vec![start], ts, min_clearance: f64::NAN };
    }
    let run = drive(scene, world, start, &path, settings, &scene.obstacles, max_time, v_ref);
    let outcome = match &run.result {
        Ok(()) => MpcOutcome::Goal,
        Err(DemoFailure::Collision { with: CollisionWith::StaticMap, .. }) => MpcOutcome::CollisionStatic,
        Err(DemoFailure::Collision { with: CollisionWith::MovingBox, .. }) => MpcOutcome::CollisionMoving,
        Err(DemoFailure::GoalNotReached { .. }) => MpcOutcome::EndNotGoal,
        Err(DemoFailure::Stalled { .. }) => MpcOutcome::Stalled,
        Err(DemoFailure::Timeout { .. }) => MpcOutcome::Timeout,
        Err(DemoFailure::SolverFailed { .. }) => MpcOutcome::SolverFailed,
        Err(DemoFailure::Invalid(_)) => MpcOutcome::Invalid,
    };
    // No state checked (refused before the start): no clearance.
    let min_clearance = if run.run.static_clearance.is_empty() { f64::NAN } else { run.min_clearance() };
    MpcTrack { outcome, min_clearance, states: run.run.states, ts }
}

/// Cross-track error of each state to the polyline of `traj` (m): the distance to the nearest
/// segment, searched in a window that moves with the progress (so a path that comes back near
/// itself is not short-cut).
pub fn cross_track_errors(traj: &Trajectory, states: &[State]) -> Vec<f64> {
    let pts: Vec<[f64; 2]> = traj.points.iter().map(|p| [p.x, p.y]).collect();
    if pts.is_empty() {
        return Vec::new();
    }
    let seg_dist = |i: usize, x: f64, y: f64| -> f64 {
        let a = pts[i];
        let b = pts[(i + 1).min(pts.len() - 1)];
        let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
        let l2 = dx * dx + dy * dy;
        let f = if l2 > 0.0 { (((x - a[0]) * dx + (y - a[1]) * dy) / l2).clamp(0.0, 1.0) } else { 0.0 };
        (a[0] + f * dx - x).hypot(a[1] + f * dy - y)
    };
    let mut idx = 0usize;
    states
        .iter()
        .map(|s| {
            let lo = idx.saturating_sub(20);
            let hi = (idx + 60).min(pts.len());
            let (mut best_i, mut best) = (idx, f64::INFINITY);
            for i in lo..hi {
                let d = seg_dist(i, s.x, s.y);
                if d < best {
                    (best_i, best) = (i, d);
                }
            }
            // Lost the window (far off the plan): the global nearest.
            if best > 0.5 {
                for i in 0..pts.len() {
                    let d = seg_dist(i, s.x, s.y);
                    if d < best {
                        (best_i, best) = (i, d);
                    }
                }
            }
            idx = best_i;
            best
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rstp_proto::TrajPoint;

    #[test]
    fn gears_follow_the_direction_of_motion() {
        let p = |t: f64, x: f64, v: f64| TrajPoint { t, x, y: 0.0, yaw: 0.0, v };
        let traj = Trajectory::new(vec![p(0.0, 0.0, 0.0), p(0.1, 0.1, 1.0), p(0.2, 0.2, 0.0), p(0.3, 0.2, 0.0), p(0.4, 0.1, -1.0), p(0.5, 0.0, 0.0)]);
        let path = trajectory_to_path(&traj);
        let gears: Vec<Gear> = path.points.iter().map(|q| q.gear).collect();
        assert_eq!(gears, [Gear::Forward, Gear::Forward, Gear::Forward, Gear::Reverse, Gear::Reverse]);
        assert_eq!(path.gear_shifts(), 1);
    }

    #[test]
    fn cross_track_error_is_the_distance_to_the_polyline() {
        let p = |t: f64, x: f64| TrajPoint { t, x, y: 0.0, yaw: 0.0, v: 1.0 };
        let traj = Trajectory::new(vec![p(0.0, 0.0), p(1.0, 1.0), p(2.0, 2.0)]);
        let s = |x: f64, y: f64| State { x, y, yaw: 0.0, v: 0.0 };
        let e = cross_track_errors(&traj, &[s(0.5, 0.2), s(1.5, -0.3), s(2.5, 0.0)]);
        assert!((e[0] - 0.2).abs() < 1e-12 && (e[1] - 0.3).abs() < 1e-12 && (e[2] - 0.5).abs() < 1e-12);
    }
}
