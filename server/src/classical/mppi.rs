//! The paper's MPPI baseline: Model Predictive Path Integral control over the kinematic bicycle,
//! warm-started by the A* path (as in the paper), run in closed loop on the model to produce a
//! trajectory.
//!
//! Per control step (every `dt`): `samples` control sequences of `horizon` steps are drawn around
//! the nominal sequence (Gaussian noise on steering and acceleration, a seeded ChaCha RNG), rolled
//! out with [`rstp_proto::kinematics::step`] (improved Euler, input and speed limits applied),
//! and scored by
//!
//! ```text
//! S = sum_k [ w_path d_path(p_k)^2 + w_heading (1 - cos(phi_k - phi_path)) + w_speed (|v_k| - v_ref)^2
//!           + w_obstacle max(0, margin - c_k)^2 + w_collision [c_k <= 0] + w_effort (delta_k^2 + 0.1 a_k^2) ]
//!   - w_progress s(p_H) + w_goal |p_H - goal|
//! ```
//!
//! with `d_path` and `s` the distance to and the arc length along the A* path (nearest point in a
//! window ahead of the car's progress), and `c_k` the conservative footprint clearance of the
//! circle cover on the [`DistanceField`]. The nominal sequence becomes the softmin-weighted mean
//! (temperature `lambda`), its first input is applied, and it is shifted. The initial nominal
//! sequence follows the A* path with a pure-pursuit steering law (the warm start). Near the goal
//! (`goal_tolerance`) the car brakes to rest; not reaching it within `max_time_s` is a failure.
//! The output is the rolled-out states every `dt`.

use crate::classical::astar::{AStarConfig, AStarPlanner, CircleCover, DistanceField};
use crate::classical::planner::{PlanOutcome, PlanQuery, Planner, SpeedProfile};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use rstp_proto::kinematics::step;
use rstp_proto::pose::wrap_angle;
use rstp_proto::{Control, Pose, Scene, State, TrajPoint, Trajectory, Vehicle};
use serde::{Deserialize, Serialize};
use serde_json::json;
use std::time::Instant;

/// Settings of MPPI (see the module docs for the cost).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MppiConfig {
    pub samples: usize,
    pub horizon: usize,
    pub dt: f64,
    pub lambda: f64,
    pub sigma_steer: f64,
    pub sigma_accel: f64,
    pub v_ref: f64,
    pub w_path: f64,
    pub w_heading: f64,
    pub w_speed: f64,
    pub w_progress: f64,
    pub w_goal: f64,
    pub w_obstacle: f64,
    pub w_collision: f64,
    pub w_effort: f64,
    /// Clearance below which the obstacle term acts (m).
    pub margin: f64,
    /// Goal reached within this distance (m); then the car brakes to rest.
    pub goal_tolerance: f64,
    /// Simulated time limit (s).
    pub max_time_s: f64,
    /// Look-ahead of the warm-start pure-pursuit law (m).
    pub lookahead: f64,
    /// Give up when the progress along the guide grew less than 0.05 m in this long (s).
    pub stall_time_s: f64,
    pub seed: u64,
}

impl Default for MppiConfig {
    fn default() -> Self {
        Self {
            samples: 128,
            horizon: 30,
            dt: 0.1,
            lambda: 1.0,
            sigma_steer: 0.3,
            sigma_accel: 0.8,
            v_ref: 0.8,
            w_path: 5.0,
            w_heading: 2.0,
            w_speed: 1.0,
            w_progress: 10.0,
            w_goal: 5.0,
            w_obstacle: 200.0,
            w_collision: 1000.0,
            w_effort: 0.1,
            margin: 0.08,
            goal_tolerance: 0.15,
            max_time_s: 60.0,
            lookahead: 0.4,
            stall_time_s: 10.0,
            seed: 0,
        }
    }
}

impl MppiConfig {
    pub fn validate(&self) -> Result<(), String> {
        if self.samples == 0 || self.horizon == 0 {
            return Err("samples and horizon must be at least 1".into());
        }
        for (name, v) in [
            ("dt", self.dt),
            ("lambda", self.lambda),
            ("v_ref", self.v_ref),
            ("goal_tolerance", self.goal_tolerance),
            ("max_time_s", self.max_time_s),
            ("lookahead", self.lookahead),
            ("stall_time_s", self.stall_time_s),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!("{name} must be a positive number, got {v}"));
            }
        }
        Ok(())
    }
}

/// Errors of building the planner.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MppiError {
    #[error("invalid MPPI configuration: {0}")]
    InvalidConfig(String),
    #[error(transparent)]
    AStar(#[from] crate::classical::astar::AStarError),
}

/// The A* path as arc-length-indexed poses.
struct Guide {
    pts: Vec<[f64; 3]>,
    s: Vec<f64>,
}

impl Guide {
    fn new(poses: &[Pose]) -> Self {
        let mut s = Vec::with_capacity(poses.len());
        let mut acc = 0.0;
        for (i, p) in poses.iter().enumerate() {
            if i > 0 {
                acc += (p.x - poses[i - 1].x).hypot(p.y - poses[i - 1].y);
            }
            s.push(acc);
        }
        Self { pts: poses.iter().map(|p| [p.x, p.y, p.yaw]).collect(), s }
    }

    fn len(&self) -> f64 {
        self.s.last().copied().unwrap_or(0.0)
    }

    /// Nearest index in `[from, from + window)` and its squared distance.
    fn nearest(&self, x: f64, y: f64, from: usize, window: usize) -> (usize, f64) {
        let end = (from + window).min(self.pts.len());
        let mut best = (from.min(self.pts.len().saturating_sub(1)), f64::INFINITY);
        for (i, p) in self.pts.iter().enumerate().take(end).skip(from) {
            let d = (p[0] - x).powi(2) + (p[1] - y).powi(2);
            if d < best.1 {
                best = (i, d);
            }
        }
        best
    }

    /// Index at arc length `s` or beyond.
    fn index_at(&self, s: f64) -> usize {
        self.s.partition_point(|&v| v < s).min(self.pts.len().saturating_sub(1))
    }
}

/// MPPI behind the [`Planner`] interface (see the module docs).
#[derive(Debug, Clone)]
pub struct MppiPlanner {
    warm: AStarPlanner,
    config: MppiConfig,
}

impl MppiPlanner {
    /// The A* settings of the warm start: [`MppiPlanner::warm_start_astar`] is a good choice.
    pub fn new(scene: &Scene, config: MppiConfig, astar: AStarConfig) -> Result<Self, MppiError> {
        config.validate().map_err(MppiError::InvalidConfig)?;
        let warm = AStarPlanner::new(scene, astar, SpeedProfile::default())?;
        Ok(Self { warm, config })
    }

    /// The paper's A* with a preference for clearance (`clearance_weight` 2), so the guide keeps
    /// off the walls where it can.
    pub fn warm_start_astar() -> AStarConfig {
        AStarConfig { clearance_weight: 2.0, ..AStarConfig::default() }
    }

    pub fn config(&self) -> &MppiConfig {
        &self.config
    }

    fn field(&self) -> &DistanceField {
        self.warm.inner().field()
    }

    fn vehicle(&self) -> &Vehicle {
        self.warm.inner().vehicle()
    }

    /// Clamp a control to the vehicle's limits.
    fn clamp(&self, u: Control) -> Control {
        let v = self.vehicle();
        Control { steer: u.steer.clamp(-v.max_steer, v.max_steer), accel: u.accel.clamp(-v.max_accel, v.max_accel) }
    }

    /// One model step with the speed limit (|v| <= 1.25 v_ref, within the vehicle's range).
    fn advance(&self, s: &State, u: &Control) -> State {
        let v = self.vehicle();
        let mut n = step(s, u, self.config.dt, v.wheelbase);
        let vmax = (1.25 * self.config.v_ref).min(v.max_speed);
        let vmin = (-1.25 * self.config.v_ref).max(v.min_speed);
        n.v = n.v.clamp(vmin, vmax);
        n
    }

    /// The pure-pursuit warm start along the guide from `state` for `n` steps.
    fn warm_start(&self, guide: &Guide, state: State, progress: usize, n: usize) -> Vec<Control> {
        let c = &self.config;
        let veh = self.vehicle();
        let mut s = state;
        let mut idx = progress;
        let mut out = Vec::with_capacity(n);
        let window = self.window();
        for _ in 0..n {
            idx = guide.nearest(s.x, s.y, idx, window).0;
            let target = guide.pts[guide.index_at(guide.s[idx] + c.lookahead)];
            let (dx, dy) = (target[0] - s.x, target[1] - s.y);
            let alpha = wrap_angle(dy.atan2(dx) - s.yaw);
            let ld = dx.hypot(dy).max(1e-3);
            let steer = (2.0 * veh.wheelbase * alpha.sin() / ld).atan();
            let accel = (c.v_ref - s.v) / c.dt;
            let u = self.clamp(Control { steer, accel });
            out.push(u);
            s = self.advance(&s, &u);
        }
        out
    }

    fn window(&self) -> usize {
        // Guide points are about 2 cm apart; the horizon covers at most 1.25 v_ref H dt.
        let reach = 1.25 * self.config.v_ref * self.config.horizon as f64 * self.config.dt + 0.5;
        (reach / 0.01).ceil() as usize
    }

    /// Cost of one rollout from `s0` (see the module docs).
    fn rollout_cost(&self, guide: &Guide, goal: &Pose, s0: &State, u: &[Control], progress: usize, cover: &CircleCover) -> f64 {
        let c = &self.config;
        let window = self.window();
        let mut s = *s0;
        let mut cost = 0.0;
        let mut idx = progress;
        for uk in u {
            s = self.advance(&s, uk);
            let (i, d2) = guide.nearest(s.x, s.y, idx, window);
            idx = i;
            let heading = 1.0 - (s.yaw - guide.pts[i][2]).cos();
            let cl = cover.clearance(self.field(), &s.pose());
            let obstacle = if cl <= 0.0 { c.w_collision } else { c.w_obstacle * (c.margin - cl).max(0.0).powi(2) };
            cost += c.w_path * d2
                + c.w_heading * heading
                + c.w_speed * (s.v.abs() - c.v_ref).powi(2)
                + obstacle
                + c.w_effort * (uk.steer * uk.steer + 0.1 * uk.accel * uk.accel);
        }
        cost - c.w_progress * guide.s[idx] + c.w_goal * (s.x - goal.x).hypot(s.y - goal.y)
    }

    /// Run MPPI from `start` along the guide; returns the executed states, whether the goal was
    /// reached, the steps and whether it stalled.
    fn run(&self, guide: &Guide, start: &Pose, goal: &Pose) -> (Vec<State>, bool, usize, bool) {
        let c = &self.config;
        let cover = CircleCover::new(self.vehicle());
        let mut rng = ChaCha8Rng::seed_from_u64(c.seed);
        let mut state = State::from_pose(*start, 0.0);
        let mut states = vec![state];
        let mut progress = 0usize;
        let mut nominal = self.warm_start(guide, state, 0, c.horizon);
        let max_steps = (c.max_time_s / c.dt).ceil() as usize;
        let mut noise = vec![Control::default(); c.samples * c.horizon];
        let mut costs = vec![0.0; c.samples];
        let mut seq = vec![Control::default(); c.horizon];
        let window = self.window();
        let mut steps = 0;
        let stall_steps = (c.stall_time_s / c.dt).ceil() as usize;
        let (mut best_s, mut best_at) = (0.0f64, 0usize);
        while steps < max_steps {
            if guide.s[progress] > best_s + 0.05 {
                (best_s, best_at) = (guide.s[progress], steps);
            } else if steps - best_at > stall_steps {
                return (states, false, steps, true);
            }
            if (state.x - goal.x).hypot(state.y - goal.y) <= c.goal_tolerance
                && guide.s[progress] >= guide.len() - 2.0 * c.goal_tolerance
            {
                // Brake to rest.
                while state.v.abs() > 1e-3 && steps < max_steps {
                    let a = (-state.v / c.dt).clamp(-self.vehicle().max_accel, self.vehicle().max_accel);
                    state = self.advance(&state, &Control { steer: 0.0, accel: a });
                    state.v = if state.v.abs() < 1e-3 { 0.0 } else { state.v };
                    states.push(state);
                    steps += 1;
                }
                return (states, true, steps, false);
            }
            for k in 0..c.samples {
                for h in 0..c.horizon {
                    let e = if k == 0 {
                        Control::default()
                    } else {
                        let ns: f64 = StandardNormal.sample(&mut rng);
                        let na: f64 = StandardNormal.sample(&mut rng);
                        Control { steer: c.sigma_steer * ns, accel: c.sigma_accel * na }
                    };
                    let u = self.clamp(Control { steer: nominal[h].steer + e.steer, accel: nominal[h].accel + e.accel });
                    noise[k * c.horizon + h] = Control { steer: u.steer - nominal[h].steer, accel: u.accel - nominal[h].accel };
                    seq[h] = u;
                }
                costs[k] = self.rollout_cost(guide, goal, &state, &seq, progress, &cover);
            }
            let min = costs.iter().copied().fold(f64::INFINITY, f64::min);
            let weights: Vec<f64> = costs.iter().map(|&s| (-(s - min) / c.lambda).exp()).collect();
            let total: f64 = weights.iter().sum();
            for h in 0..c.horizon {
                let (mut ds, mut da) = (0.0, 0.0);
                for k in 0..c.samples {
                    let w = weights[k] / total;
                    ds += w * noise[k * c.horizon + h].steer;
                    da += w * noise[k * c.horizon + h].accel;
                }
                nominal[h] = self.clamp(Control { steer: nominal[h].steer + ds, accel: nominal[h].accel + da });
            }
            let u = nominal[0];
            state = self.advance(&state, &u);
            states.push(state);
            steps += 1;
            progress = guide.nearest(state.x, state.y, progress, window).0;
            nominal.rotate_left(1);
            // The new last input: the warm-start law from the end of the shifted sequence.
            let mut end = state;
            for uk in &nominal[..c.horizon - 1] {
                end = self.advance(&end, uk);
            }
            let idx_end = guide.nearest(end.x, end.y, progress, window).0;
            if let Some(last) = self.warm_start(guide, end, idx_end, 1).first() {
                nominal[c.horizon - 1] = *last;
            }
        }
        (states, false, steps, false)
    }
}

impl Planner for MppiPlanner {
    fn name(&self) -> &str {
        "mppi"
    }

    fn plan(&self, query: &PlanQuery) -> PlanOutcome {
        let started = Instant::now();
        let warm = self.warm.inner().plan_path(&query.start, &query.goal);
        let ws = started.elapsed();
        let path = match warm {
            Ok((path, _)) => path,
            Err(e) => {
                return PlanOutcome {
                    path: None,
                    trajectory: None,
                    planning_time: started.elapsed(),
                    failure: Some(format!("A* warm start: {e}")),
                    stats: json!({ "planner": self.name(), "error_kind": format!("warm_start_{}", e.kind()), "warm_start_s": ws.as_secs_f64() }),
                }
            }
        };
        let poses: Vec<Pose> = path.points.iter().map(|p| p.pose()).collect();
        let guide = Guide::new(&poses);
        let t_mppi = Instant::now();
        let (states, reached, steps, stalled) = self.run(&guide, &query.start, &query.goal);
        let mppi_s = t_mppi.elapsed().as_secs_f64();
        let dt = self.config.dt;
        let traj = Trajectory::new(
            states
                .iter()
                .enumerate()
                .map(|(k, s)| TrajPoint { t: query.t0 + k as f64 * dt, x: s.x, y: s.y, yaw: s.yaw, v: s.v })
                .collect(),
        );
        let gear_shifts = states.windows(2).filter(|w| w[0].v * w[1].v < 0.0).count();
        let stats = json!({
            "planner": self.name(),
            "warm_start_s": ws.as_secs_f64(),
            "mppi_s": mppi_s,
            "steps": steps,
            "reached_goal": reached,
            "stalled": stalled,
            "gear_shifts": gear_shifts,
            "duration_s": traj.duration(),
        });
        let failure = match (reached, stalled) {
            (true, _) => None,
            (false, true) => Some(format!(
                "MPPI stalled: no progress along the A* guide for {} s (at {:.1} s)",
                self.config.stall_time_s,
                steps as f64 * dt
            )),
            (false, false) => Some(format!("MPPI did not reach the goal within {} s", self.config.max_time_s)),
        };
        PlanOutcome { path: Some(path), trajectory: Some(traj).filter(|_| reached), planning_time: started.elapsed(), failure, stats }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::classical::hybrid_astar::tests::scene_from_polygons;

    fn rect(x0: f64, y0: f64, x1: f64, y1: f64) -> Vec<[f64; 2]> {
        vec![[x0, y0], [x1, y0], [x1, y1], [x0, y1]]
    }

    #[test]
    fn reaches_a_goal_in_free_space_deterministically() {
        let dir = tempfile::tempdir().unwrap();
        let goal = Pose::new(3.0, 1.5, 0.0);
        let scene = scene_from_polygons(dir.path(), &[rect(4.8, 2.8, 4.9, 2.9)], goal, [0.0, 0.0, 5.0, 3.0]);
        let planner = MppiPlanner::new(&scene, MppiConfig::default(), MppiPlanner::warm_start_astar()).unwrap();
        let q = PlanQuery { start: Pose::new(1.0, 1.0, 0.0), goal, t0: 2.0, attempt: 0 };
        let out = planner.plan(&q);
        assert!(out.is_success(), "{:?} {}", out.failure, out.stats);
        let traj = out.trajectory.clone().unwrap();
        traj.validate().unwrap();
        let last = traj.points[traj.len() - 1];
        assert!((last.x - goal.x).hypot(last.y - goal.y) <= 0.15 + 1e-9 && last.v.abs() < 1e-3);
        assert_eq!(traj.points[0].t, 2.0);
        // Kinematically consistent: speed and yaw rate within the vehicle's limits.
        let v = &scene.vehicle;
        for w in traj.points.windows(2) {
            assert!(w[1].v.abs() <= v.max_speed + 1e-9);
            assert!((w[1].v - w[0].v).abs() <= v.max_accel * 0.1 + 1e-9);
            let yaw_rate = wrap_angle(w[1].yaw - w[0].yaw).abs() / 0.1;
            assert!(yaw_rate <= v.max_yaw_rate(w[0].v.abs().max(w[1].v.abs())) + 1e-6);
        }
        // Same seed, same trajectory.
        let again = planner.plan(&q);
        assert_eq!(again.trajectory.unwrap(), traj);
    }

    #[test]
    fn goes_round_an_obstacle_without_collision() {
        let dir = tempfile::tempdir().unwrap();
        let goal = Pose::new(4.2, 1.5, 0.0);
        let scene = scene_from_polygons(dir.path(), &[rect(2.0, 1.0, 2.5, 2.0)], goal, [0.0, 0.0, 5.0, 3.0]);
        let planner = MppiPlanner::new(&scene, MppiConfig::default(), MppiPlanner::warm_start_astar()).unwrap();
        let out = planner.plan(&PlanQuery { start: Pose::new(0.6, 1.5, 0.0), goal, t0: 0.0, attempt: 0 });
        assert!(out.is_success(), "{:?} {}", out.failure, out.stats);
        let world = scene.static_world().unwrap();
        let traj = out.trajectory.unwrap();
        for p in &traj.points {
            assert!(!world.collides(&scene.vehicle, &p.pose()), "collision at {p:?}");
        }
        // It went round the box (above or below), not through it.
        assert!(traj.points.iter().any(|p| (p.y - 1.5).abs() > 0.6));
    }

    #[test]
    fn a_blocked_guide_is_a_failure_not_a_panic() {
        let dir = tempfile::tempdir().unwrap();
        let goal = Pose::new(4.2, 1.5, 0.0);
        let scene = scene_from_polygons(dir.path(), &[rect(2.0, 0.0, 2.5, 3.0)], goal, [0.0, 0.0, 5.0, 3.0]);
        let planner = MppiPlanner::new(&scene, MppiConfig::default(), MppiPlanner::warm_start_astar()).unwrap();
        let out = planner.plan(&PlanQuery { start: Pose::new(0.6, 1.5, 0.0), goal, t0: 0.0, attempt: 0 });
        assert!(!out.is_success() && out.trajectory.is_none());
        assert!(out.failure.unwrap().contains("warm start"));
    }
}
