//! Confirming the trajectory a car is driving (ours, beyond the paper; the service's side of
//! `PlanRequest::tracked`, docs/protocol.md "Confirmation").
//!
//! The paper replans from scratch every cycle. On two CPU cores a composed plan takes 0.3-1.3 s,
//! longer than the car's 0.5 s plan deadline, so a car that waits for fresh plans drives
//! stop-and-go; and a car that switches at speed to each new plan (each planned from rest) cuts
//! corners. A request may therefore carry the rest of the trajectory the car drives, timed from
//! the request's start. [`confirm`] re-checks it against what the request knows now: the map and
//! the moving boxes predicted afresh from the request's observations. When it is still clear
//! (with [`ConfirmSettings::box_margin`] to every box, as the observations may be off), still ends
//! at the goal and is drivable, the service answers with that trajectory (`PlanMsg::confirms`) in
//! about a millisecond, and plans anew only when the check fails.
//!
//! The check works on the trajectory resampled every `dt` (the safety filter's step), like the
//! safety filter's clearance, plus its last point.

use rstp_proto::geometry::{Obstacles, StaticWorld};
use rstp_proto::pose::wrap_angle;
use rstp_proto::{Pose, Scene, Trajectory};

/// What [`confirm`] requires of a tracked trajectory.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ConfirmSettings {
    /// Least clearance to every moving box at its predicted place (m). Default 0.05 m: the
    /// car drives within about 0.1 m of its schedule (the onboard only offers a trajectory it
    /// follows that closely) and the boxes' predictions move between requests.
    pub box_margin: f64,
    /// The trajectory's end must lie this close to the goal (m, rad): it still leads to the
    /// request's goal. Defaults 0.15 m and 20 deg, the car's own goal tolerance.
    pub goal_tolerance_m: f64,
    pub goal_tolerance_rad: f64,
    /// Resampling step (s). Default 0.1 s (the safety filter's `dt`).
    pub dt: f64,
    /// Fastest step allowed (m/s). Default the vehicle's top speed (the safety filter's).
    pub speed_limit: f64,
    /// Cap of the clearance computation (m). Default 1 m.
    pub clearance_cap: f64,
}

impl ConfirmSettings {
    /// The defaults for `scene`'s vehicle.
    pub fn new(scene: &Scene) -> Self {
        let v = &scene.vehicle;
        Self {
            box_margin: 0.05,
            goal_tolerance_m: 0.15,
            goal_tolerance_rad: 20f64.to_radians(),
            dt: 0.1,
            speed_limit: v.max_speed.max(-v.min_speed),
            clearance_cap: 1.0,
        }
    }
}

/// A confirmed trajectory's clearances (m, capped at the settings' cap).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Confirmed {
    /// To the map and the boxes.
    pub clearance: f64,
    /// To the boxes alone.
    pub box_clearance: f64,
}

/// Why a trajectory cannot be kept.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{why}")]
pub struct NotConfirmed {
    pub why: String,
    /// When (trajectory time, s) it first comes too close to an obstacle, if that is the reason.
    pub conflict_at: Option<f64>,
}

impl From<String> for NotConfirmed {
    fn from(why: String) -> Self {
        Self {
            why,
            conflict_at: None,
        }
    }
}

/// Checks `traj` (time 0 = scene time 0) in `scene` (its map as `world`, its goal, its moving
/// boxes); `Err` says why it cannot be kept.
pub fn confirm(
    world: &StaticWorld,
    scene: &Scene,
    traj: &Trajectory,
    s: &ConfirmSettings,
) -> Result<Confirmed, NotConfirmed> {
    traj.validate()
        .map_err(|e| format!("not a trajectory: {e}"))?;
    let (first, last) = match (traj.points.first(), traj.points.last()) {
        (Some(a), Some(b)) => (a, b),
        _ => return Err("empty trajectory".to_string().into()),
    };
    let goal = scene.goal;
    let off = last.pose().distance(&goal);
    let turn = wrap_angle(last.yaw - goal.yaw).abs();
    if off > s.goal_tolerance_m || turn > s.goal_tolerance_rad {
        return Err(format!(
            "it ends {off:.3} m and {:.1} deg from the goal",
            turn.to_degrees()
        )
        .into());
    }
    let n = ((last.t - first.t) / s.dt).ceil().max(1.0) as usize;
    let times: Vec<f64> = (0..=n)
        .map(|k| (first.t + k as f64 * s.dt).min(last.t))
        .collect();
    let poses: Vec<Pose> = times
        .iter()
        .filter_map(|&t| traj.sample(t))
        .map(|p| p.pose())
        .collect();
    for (k, w) in poses.windows(2).enumerate() {
        let step = times[k + 1] - times[k];
        if step > 0.0 && w[1].distance(&w[0]) / step > s.speed_limit + 1e-9 {
            return Err(format!(
                "it moves faster than {:.2} m/s at t = {:.2} s",
                s.speed_limit, times[k]
            )
            .into());
        }
    }
    let obstacles = Obstacles::new(world, &scene.obstacles);
    let vehicle = &scene.vehicle;
    let mut out = Confirmed {
        clearance: s.clearance_cap,
        box_clearance: s.clearance_cap,
    };
    for (p, &t) in poses.iter().zip(&times) {
        let c = obstacles.clearance(vehicle, p, t, s.clearance_cap);
        if c <= 0.0 {
            return Err(NotConfirmed {
                why: format!("it collides at t = {t:.2} s at ({:.2}, {:.2})", p.x, p.y),
                conflict_at: Some(t),
            });
        }
        let b = obstacles.box_clearance(vehicle, p, t, s.clearance_cap);
        if b < s.box_margin {
            return Err(NotConfirmed {
                why: format!(
                    "it comes {b:.3} m from a moving box at t = {t:.2} s (margin {} m)",
                    s.box_margin
                ),
                conflict_at: Some(t),
            });
        }
        out.clearance = out.clearance.min(c);
        out.box_clearance = out.box_clearance.min(b);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rstp_proto::{MovingBox, TrajPoint};

    fn scene() -> Scene {
        Scene::load(&std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenes/ss.toml"))
            .unwrap()
    }

    /// The lab's south corridor, driven east at 0.5 m/s from the SS start for 2 s, with the goal
    /// moved to its end.
    fn corridor(scene: &mut Scene) -> Trajectory {
        let s = scene.start.unwrap();
        let pts: Vec<TrajPoint> = (0..=20)
            .map(|k| TrajPoint {
                t: k as f64 * 0.1,
                x: s.x + 0.05 * k as f64,
                y: s.y,
                yaw: 0.0,
                v: 0.5,
            })
            .collect();
        scene.goal = pts[20].pose();
        Trajectory::new(pts)
    }

    #[test]
    fn a_clear_trajectory_is_confirmed_and_a_box_now_predicted_on_it_or_a_moved_goal_is_not() {
        let mut sc = scene();
        let traj = corridor(&mut sc);
        let world = StaticWorld::new(&sc.map).unwrap();
        let s = ConfirmSettings::new(&sc);
        // The static map alone: confirmed, no box nearby.
        let c = confirm(&world, &sc, &traj, &s).unwrap();
        assert!(
            c.clearance > 0.0 && c.box_clearance == s.clearance_cap,
            "{c:?}"
        );
        // A box coming the other way down the corridor meets the car at t = 1 s: refused.
        let meet = traj.sample(1.0).unwrap();
        // A 0.4 m x 0.2 m box driving west at 0.8 m/s, `dy` beside the path.
        let oncoming = |dy: f64| vec![MovingBox::constant_velocity(meet.x + 0.8, meet.y + dy, -0.8, 0.0, None, 0.4, 0.2, 0.0, 5.0)];
        sc.obstacles = oncoming(0.0);
        let e = confirm(&world, &sc, &traj, &s).unwrap_err();
        assert!(
            e.why.contains("collides") || e.why.contains("moving box"),
            "{e}"
        );
        // It says when: about 1 s in, where the box meets the car.
        let at = e.conflict_at.unwrap();
        assert!((0.3..=1.0).contains(&at), "{at}");
        // The same box passing 0.4 m beside the path: kept, and its clearance is reported.
        sc.obstacles = oncoming(0.6);
        match confirm(&world, &sc, &traj, &s) {
            Ok(c) => assert!(
                c.box_clearance < s.clearance_cap && c.box_clearance >= s.box_margin,
                "{c:?}"
            ),
            Err(e) => assert!(
                e.why.contains("collides at"),
                "the corridor wall, not the box: {e}"
            ),
        }
        // Closer than the margin but not touching: refused.
        let tight = ConfirmSettings {
            box_margin: 10.0,
            ..s
        };
        assert!(confirm(&world, &sc, &traj, &tight)
            .unwrap_err()
            .why
            .contains("moving box"));
        // The request's goal moved: the trajectory no longer ends there.
        sc.obstacles.clear();
        sc.goal = Pose::new(sc.goal.x + 0.3, sc.goal.y, 0.0);
        assert!(confirm(&world, &sc, &traj, &s)
            .unwrap_err()
            .why
            .contains("from the goal"));
    }

    #[test]
    fn a_trajectory_through_a_wall_or_faster_than_the_car_is_not_confirmed() {
        let mut sc = scene();
        let mut traj = corridor(&mut sc);
        let world = StaticWorld::new(&sc.map).unwrap();
        let s = ConfirmSettings::new(&sc);
        // Swerve into the corridor's wall in the middle (the nearest lateral offset that touches
        // the map), slowly enough for the speed check.
        let mid = traj.points[10].pose();
        let side = (1..40)
            .flat_map(|k| [0.025 * k as f64, -0.025 * k as f64])
            .find(|dy| world.collides(&sc.vehicle, &Pose::new(mid.x, mid.y + dy, 0.0)))
            .unwrap();
        let mut wall = traj.clone();
        for (k, f) in [(8, 0.3), (9, 0.7), (10, 1.0), (11, 0.7), (12, 0.3)] {
            wall.points[k].y += f * side;
        }
        assert!(confirm(&world, &sc, &wall, &s)
            .unwrap_err()
            .why
            .contains("collides"));
        // Ten times the schedule's speed.
        for p in &mut traj.points {
            p.t /= 10.0;
        }
        assert!(confirm(&world, &sc, &traj, &s)
            .unwrap_err()
            .why
            .contains("faster than"));
    }
}
