//! Settings of the data-generating MPC, with the authors' values as defaults
//! (`/work/shared/maps/README.md`, "The authors' data-generation settings").

use serde::{Deserialize, Serialize};

/// Which collisions end a closed-loop run (both clearances are always recorded per step).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CollisionCheck {
    /// Record clearances only; never abort.
    None,
    /// Abort when the footprint touches the static map (static-scene data).
    StaticMap,
    /// Abort when the footprint touches a moving box (dynamic-scene data: the paper lets the MPC
    /// ignore static obstacles there).
    MovingBoxes,
    /// Abort on either.
    Both,
}

impl CollisionCheck {
    pub fn static_map(self) -> bool {
        matches!(self, CollisionCheck::StaticMap | CollisionCheck::Both)
    }
    pub fn moving_boxes(self) -> bool {
        matches!(self, CollisionCheck::MovingBoxes | CollisionCheck::Both)
    }
}

/// Settings of the numerical solver (`optimization_engine`: PANOC inside an augmented
/// Lagrangian for the state bounds).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SolverSettings {
    /// Tolerance of the plain PANOC solve: on the fixed-point residual
    /// `||u - Pi_U(u - gamma grad J(u))||` (step units, as `optimization_engine` defines it).
    pub tolerance: f64,
    /// L-BFGS memory of PANOC.
    pub lbfgs_memory: usize,
    /// Tolerance of the ALM's inner PANOC solves (gradient units, the AKKT residual), used only
    /// when a state bound is active. Tighter than `tolerance`: with the penalty term the inner
    /// problems are worse conditioned.
    pub alm_tolerance: f64,
    /// Cap on PANOC iterations per (inner) solve. A solve that hits it still returns its best
    /// iterate (flagged `converged = false`); the closed loop applies it, as real-time MPC does.
    pub max_inner_iterations: usize,
    /// Cap on ALM outer iterations (only used when a state bound is active).
    pub max_outer_iterations: usize,
    /// Largest violation of a state bound (m for x, y; m/s for v) accepted at a solution.
    /// Solutions beyond it are an error ([`super::MpcError::ConstraintViolation`]).
    pub constraint_tolerance: f64,
    /// Initial ALM penalty parameter.
    pub initial_penalty: f64,
    /// ALM penalty growth factor (> 1).
    pub penalty_update_factor: f64,
}

impl Default for SolverSettings {
    fn default() -> Self {
        Self {
            tolerance: 1e-5,
            alm_tolerance: 1e-6,
            lbfgs_memory: 10,
            max_inner_iterations: 200,
            max_outer_iterations: 12,
            constraint_tolerance: 1e-5,
            initial_penalty: 1000.0,
            penalty_update_factor: 5.0,
        }
    }
}

/// Everything the MPC of eq. (mpc) and its closed loop need. `static_scene()` and
/// `dynamic_scene()` give the authors' values.
///
/// Cost (inputs `u_k = (delta_k, a_k)`, `k = 1..Np`, states `zeta_k = (x, y, phi, v)`):
///
/// ```text
/// J = gamma * alpha * sum_{k=1}^{Np} sum_i 1 / sqrt(|p_k - o_i(t_k)|^2 + eps^2)
///   + sum_{k=1}^{Np} [ q1x ex_k^2 + q1y ey_k^2 + q1phi * 2 (1 - cos ephi_k) + q_speed (v_k - vref_k)^2 ]
///   + sum_{k=1}^{M}  [ r1 . (u_k - u_{k-1})^2 + r2 . u_k^2 ]      (u_0 = previously applied input)
///   + q2x ex_Np^2 + q2y ey_Np^2 + q2phi * 2 (1 - cos ephi_Np)
/// ```
///
/// where `e_k = A zeta_k - p_ref(s_k)` and `M = Np` (or `Np - 1` with
/// `weight_last_input = false`, the literal upper index of the paper's sum).
/// The heading error enters as `2 (1 - cos e)`: equal to `e^2` to fourth order, smooth and
/// 2 pi-periodic, so no wrapping of `phi` or of the reference heading is needed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MpcSettings {
    /// Sampling time Ts (s). Authors: 0.1.
    pub ts: f64,
    /// Prediction horizon Np (steps). Authors: 20.
    pub horizon: usize,
    /// Steps over which moving obstacles are predicted; their predicted position is held after
    /// that. Authors: 10.
    pub obstacle_horizon: usize,
    /// Scene switch gamma of eq. (mpc): 0 static scene, 1 dynamic scene.
    pub gamma: f64,
    /// Weight alpha of `J_dynamic = alpha sum 1 / distance`. Authors: 10.
    pub alpha: f64,
    /// Smooth guard of the obstacle term: `1 / sqrt(d^2 + eps^2)` (m), finite at d = 0.
    /// Ours (not in the authors' settings).
    pub obstacle_distance_epsilon: f64,
    /// Q1 = diag(x, y, phi) stage tracking weights. Authors: (10, 10, 10) static, (5, 5, 5) dynamic.
    pub q1: [f64; 3],
    /// Q2 = diag(x, y, phi) terminal weights. Authors: terminal *position* weight 1 static,
    /// 5 dynamic, hence (1, 1, 0) and (5, 5, 0).
    pub q2: [f64; 3],
    /// R1 = diag(delta, a) input-change weights. Authors: (0.1, 0.1).
    pub r1: [f64; 2],
    /// R2 = diag(delta, a) input weights. Authors: (0.01, 0.5).
    pub r2: [f64; 2],
    /// Optional speed-tracking weight on `(v_k - vref_k)^2` (not in eq. (mpc); 0 by default).
    pub q_speed: f64,
    /// Include `u_Np` in the input sums (`M = Np`). The paper's sums stop at `Np - 1`, which
    /// leaves the last input unweighted (only bounded); we weight it by default so the problem
    /// is well conditioned. `false` gives the literal form.
    pub weight_last_input: bool,
    /// Deceleration (m/s^2) of the reference near a segment end: the reference speed is
    /// `min(|v_ref|, sqrt(2 stop_decel (L - s)))`, so the reference comes to rest at the segment's
    /// end point. Ours (the authors' code is not public on this point).
    pub stop_decel: f64,
    /// First reference speed of the authors' speed schedule (m/s). Authors: 1.1.
    pub v_ref_start: f64,
    /// Decrease of the reference speed per failed attempt (m/s). Authors: 0.1.
    pub v_ref_step: f64,
    /// Lowest reference speed tried (m/s). Authors: 0.8.
    pub v_ref_min: f64,
    /// A gear segment is finished when the rear axle is this close to its end point (m).
    pub segment_end_tolerance: f64,
    /// ... and |v| is below this (m/s).
    pub rest_speed: f64,
    /// Goal test: position tolerance (m). Authors: 0.15.
    pub goal_position_tolerance: f64,
    /// Goal test: heading tolerance (rad). Authors: 20 degrees.
    pub goal_yaw_tolerance: f64,
    /// Goal test: |v| tolerance (m/s) (the goal is reached at zero speed).
    pub goal_speed_tolerance: f64,
    /// Consecutive steps the car may stand at rest (|v| <= `rest_speed`) without finishing its
    /// segment before the run fails: `GoalNotReached` when it stands at the path's end point,
    /// `Stalled` elsewhere (a tracking MPC cannot, e.g., remove a lateral offset from rest).
    pub stall_steps: usize,
    /// Which collisions abort a run.
    pub collision_check: CollisionCheck,
    /// Clearances are computed up to this cap (m).
    pub clearance_cap: f64,
    /// Numerical solver settings.
    pub solver: SolverSettings,
}

impl MpcSettings {
    /// Whether `s` has arrived at `goal`: within the position and yaw tolerances, at the goal speed.
    pub fn at_goal(&self, s: &rstp_proto::State, goal: &rstp_proto::Pose) -> bool {
        (s.x - goal.x).hypot(s.y - goal.y) <= self.goal_position_tolerance
            && rstp_proto::pose::wrap_angle(s.yaw - goal.yaw).abs() <= self.goal_yaw_tolerance
            && s.v.abs() <= self.goal_speed_tolerance
    }

    /// The authors' static-scene settings (gamma = 0, Q1 = diag(10, 10, 10), terminal position
    /// weight 1).
    pub fn static_scene() -> Self {
        Self {
            ts: 0.1,
            horizon: 20,
            obstacle_horizon: 10,
            gamma: 0.0,
            alpha: 10.0,
            obstacle_distance_epsilon: 0.05,
            q1: [10.0, 10.0, 10.0],
            q2: [1.0, 1.0, 0.0],
            r1: [0.1, 0.1],
            r2: [0.01, 0.5],
            q_speed: 0.0,
            weight_last_input: true,
            stop_decel: 1.0,
            v_ref_start: 1.1,
            v_ref_step: 0.1,
            v_ref_min: 0.8,
            segment_end_tolerance: 0.1,
            rest_speed: 0.05,
            goal_position_tolerance: 0.15,
            goal_yaw_tolerance: 20f64.to_radians(),
            goal_speed_tolerance: 0.05,
            stall_steps: 20,
            collision_check: CollisionCheck::StaticMap,
            clearance_cap: 0.5,
            solver: SolverSettings::default(),
        }
    }

    /// The authors' dynamic-scene settings (gamma = 1, alpha = 10, Q1 = diag(5, 5, 5), terminal
    /// position weight 5); collisions are checked against the moving boxes only.
    pub fn dynamic_scene() -> Self {
        Self {
            gamma: 1.0,
            q1: [5.0, 5.0, 5.0],
            q2: [5.0, 5.0, 0.0],
            collision_check: CollisionCheck::MovingBoxes,
            ..Self::static_scene()
        }
    }

    /// The reference speeds of the authors' schedule: `v_ref_start, v_ref_start - v_ref_step, …`
    /// down to `v_ref_min` (inclusive, with a 1e-9 slack against rounding).
    pub fn v_ref_schedule(&self) -> Vec<f64> {
        let mut out = Vec::new();
        if self.v_ref_step <= 0.0 {
            out.push(self.v_ref_start);
            return out;
        }
        let n = ((self.v_ref_start - self.v_ref_min) / self.v_ref_step + 1e-9)
            .floor()
            .max(0.0) as usize;
        for i in 0..=n {
            // Round to 1e-12 so 1.1 - 3 * 0.1 prints as 0.8.
            let v = self.v_ref_start - i as f64 * self.v_ref_step;
            out.push((v * 1e12).round() / 1e12);
        }
        out
    }

    /// Check every field; the message says what to fix.
    pub fn validate(&self) -> Result<(), String> {
        let positive = [
            ("ts", self.ts),
            ("obstacle_distance_epsilon", self.obstacle_distance_epsilon),
            ("stop_decel", self.stop_decel),
            ("v_ref_start", self.v_ref_start),
            ("v_ref_min", self.v_ref_min),
            ("segment_end_tolerance", self.segment_end_tolerance),
            ("rest_speed", self.rest_speed),
            ("goal_position_tolerance", self.goal_position_tolerance),
            ("goal_yaw_tolerance", self.goal_yaw_tolerance),
            ("goal_speed_tolerance", self.goal_speed_tolerance),
            ("clearance_cap", self.clearance_cap),
            ("solver.tolerance", self.solver.tolerance),
            ("solver.alm_tolerance", self.solver.alm_tolerance),
            (
                "solver.constraint_tolerance",
                self.solver.constraint_tolerance,
            ),
            ("solver.initial_penalty", self.solver.initial_penalty),
        ];
        for (name, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!(
                    "mpc settings: {name} must be a positive number, got {v}"
                ));
            }
        }
        let weights = [
            self.gamma,
            self.alpha,
            self.q1[0],
            self.q1[1],
            self.q1[2],
            self.q2[0],
            self.q2[1],
            self.q2[2],
            self.r1[0],
            self.r1[1],
            self.r2[0],
            self.r2[1],
            self.q_speed,
            self.v_ref_step,
        ];
        if !weights.iter().all(|w| w.is_finite() && *w >= 0.0) {
            return Err("mpc settings: gamma, alpha, q1, q2, r1, r2, q_speed and v_ref_step must be finite and >= 0".into());
        }
        if self.horizon == 0 {
            return Err("mpc settings: horizon must be at least 1".into());
        }
        if self.horizon == 1 && !self.weight_last_input {
            // Fine numerically (the single input is bounded), but almost certainly a mistake.
            return Err("mpc settings: horizon 1 with weight_last_input = false leaves the only input unweighted".into());
        }
        if self.v_ref_min > self.v_ref_start {
            return Err(format!(
                "mpc settings: v_ref_min {} is above v_ref_start {}",
                self.v_ref_min, self.v_ref_start
            ));
        }
        if self.solver.lbfgs_memory == 0
            || self.solver.max_inner_iterations == 0
            || self.solver.max_outer_iterations == 0
        {
            return Err("mpc settings: solver.lbfgs_memory, max_inner_iterations and max_outer_iterations must be >= 1".into());
        }
        if !(self.solver.penalty_update_factor.is_finite()
            && self.solver.penalty_update_factor > 1.0 + 1e-9)
        {
            return Err("mpc settings: solver.penalty_update_factor must be > 1".into());
        }
        Ok(())
    }
}

impl Default for MpcSettings {
    fn default() -> Self {
        Self::static_scene()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_the_authors() {
        let s = MpcSettings::static_scene();
        assert_eq!((s.ts, s.horizon, s.obstacle_horizon), (0.1, 20, 10));
        assert_eq!(s.q1, [10.0; 3]);
        assert_eq!(s.q2, [1.0, 1.0, 0.0]);
        assert_eq!(s.r1, [0.1, 0.1]);
        assert_eq!(s.r2, [0.01, 0.5]);
        assert_eq!(s.gamma, 0.0);
        let d = MpcSettings::dynamic_scene();
        assert_eq!((d.gamma, d.alpha), (1.0, 10.0));
        assert_eq!(d.q1, [5.0; 3]);
        assert_eq!(d.q2, [5.0, 5.0, 0.0]);
        assert!(s.validate().is_ok() && d.validate().is_ok());
        assert_eq!(s.v_ref_schedule(), vec![1.1, 1.0, 0.9, 0.8]);
    }

    #[test]
    fn validation_names_the_field() {
        let mut s = MpcSettings::static_scene();
        s.ts = 0.0;
        assert!(s.validate().unwrap_err().contains("ts"));
        let mut s = MpcSettings::static_scene();
        s.solver.penalty_update_factor = 1.0;
        assert!(s.validate().unwrap_err().contains("penalty_update_factor"));
    }
}
