//! # The data-generating MPC of the paper's eq. (mpc)
//!
//! State `zeta = (x, y, phi, v)` (rear axle), input `u = (delta, a)`, dynamics
//! [`rstp_proto::kinematics::step`] (improved Euler, exactly the paper's), horizon `Np`, cost
//!
//! ```text
//! J = gamma J_dynamic + sum_{k=1}^{Np} ||A zeta_k - p_ref(s_k)||^2_Q1
//!   + sum_k (||Delta u_k||^2_R1 + ||u_k||^2_R2) + ||A zeta_Np - p_ref(s_Np)||^2_Q2
//! ```
//!
//! with `s_0 = s_cur`, `s_k = s_{k-1} + Ts v_k` along one gear segment (see [`reference`]), box
//! bounds on `x, y` (scene bounds), `v` (vehicle speed range), `|delta| <= max_steer`,
//! `|a| <= max_accel`, and for dynamic scenes (`gamma = 1`)
//! `J_dynamic = alpha sum_k sum_i 1 / sqrt(|p_k - o_i(t_k)|^2 + eps^2)` over the moving
//! obstacles' predicted centres (`p_k` = rear-axle position, as the state holds it). The exact
//! terms, and the two places where we had to choose (heading error `2 (1 - cos e)`, the last
//! input weighted) are documented on [`MpcSettings`].
//!
//! ## Solver
//!
//! `optimization_engine` 0.12 (pure Rust): single shooting over the `2 Np` inputs, the input box
//! being PANOC's constraint set (projection is exact, so input bounds hold to machine
//! precision). The state box goes through the augmented Lagrangian (ALM, `F1(u) = (x_k, y_k, v_k)
//! in C`). Cost and gradient are exact (adjoint through the improved-Euler step, checked against
//! finite differences). Because the state bounds are rarely active, each solve first runs plain
//! PANOC (a solution that already meets the state bounds is a KKT point of the full problem with
//! zero multipliers) and only then, if some bound is violated by more than
//! `solver.constraint_tolerance`, the ALM warm-started from it. A solution still violating the
//! state bounds by more than `solver.constraint_tolerance` (1e-5 m, m/s) is an error.
//! Cross-checked against CasADi + IPOPT on fixed problems (`scripts/mpc_reference/`): optimal
//! costs agree to 1e-5 relative with the default settings.
//!
//! ## A property of the paper's obstacle term
//!
//! `alpha / d` has unlimited range, so an obstacle that stops at distance `d` from where the car
//! should come to rest shifts the rest point by about `alpha Np / ((2 Np q1 + 2 q2) d^2)`
//! (~0.95 m / d^2 with the dynamic settings): 0.1 m at 3 m (the paper's scenes), 0.24 m at 2 m,
//! which fails the 0.15 m goal test. Likewise a detour can leave a lateral offset that a tracking
//! MPC cannot remove from rest; such runs end as `Stalled` instead of running into the timeout.
//!
//! ## Closed loop
//!
//! [`run_closed_loop`] drives a [`ReferencePath`](crate::classical::reference_path::ReferencePath) gear
//! segment by gear segment with the authors' speed schedule and reports a [`Demonstration`] or a
//! [`DemoFailure`].
//!
//! May use `rstp_proto` and `crate::classical` (the reference paths it tracks); the data generator
//! (`crate::data::datagen`) and the evaluation's MPC tracker use it.

mod closed_loop;
pub(crate) mod ocp;
pub mod reference;
mod settings;

#[cfg(test)]
mod ipopt_check;
#[cfg(test)]
mod tests;

pub use closed_loop::{
    drive, predict_obstacles, run_closed_loop, run_closed_loop_at, CollisionWith, DemoFailure, Drive,
    Demonstration,
};
pub use reference::{ArcPath, ArcPathError};
pub use settings::{CollisionCheck, MpcSettings, SolverSettings};

use crate::classical::reference_path::PathPoint;
use ocp::{Ocp, Weights};
use optimization_engine::alm::{AlmCache, AlmOptimizer, AlmProblem, NO_MAPPING};
use optimization_engine::constraints::{BallInf, Rectangle};
use optimization_engine::core::ExitStatus;
use optimization_engine::panoc::{PANOCCache, PANOCOptimizer};
use optimization_engine::{Problem, SolverError};
use rstp_proto::scene::Bounds;
use rstp_proto::{Control, Pose, State, Vehicle};
use serde::{Deserialize, Serialize};
use std::time::{Duration, Instant};

/// Predicted centre of one moving obstacle over the horizon: `positions[k - 1] = o(t_k)`,
/// `k = 1..Np`. A shorter list is held at its last entry; an empty one is ignored.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ObstaclePrediction {
    pub positions: Vec<[f64; 2]>,
}

/// One MPC problem: where the car is, what it tracks.
#[derive(Debug, Clone, Copy)]
pub struct MpcProblem<'a> {
    /// Current state `zeta_cur = zeta_0`.
    pub state: State,
    /// The previously applied input (`Delta u_1 = u_1 - previous_control`).
    pub previous_control: Control,
    /// One gear segment of the reference path.
    pub reference: &'a [PathPoint],
    /// Arc length along `reference` of the point nearest the car (`s_0`).
    pub s_cur: f64,
    /// Signed reference speed: `+v_ref` on forward segments, `-v_ref` on reverse ones. Only its
    /// magnitude sets the arc-length increments; the sign enters the optional speed term.
    pub v_ref: f64,
    /// Moving obstacles' predicted centres (used when `gamma > 0`).
    pub obstacles: &'a [ObstaclePrediction],
}

/// The optimum of one MPC problem.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MpcSolution {
    /// `u_1..u_Np`.
    pub controls: Vec<Control>,
    /// `zeta_0..zeta_Np` (the current state first).
    pub states: Vec<State>,
    /// `p_ref(s_1..s_Np)`.
    pub reference: Vec<Pose>,
    /// `J` at the solution (without any penalty term).
    pub cost: f64,
    /// PANOC iterations, all phases.
    pub iterations: usize,
    /// ALM outer iterations (0 when plain PANOC sufficed).
    pub outer_iterations: usize,
    /// All phases converged to the tolerances (false: an iteration cap was hit).
    pub converged: bool,
    /// Largest state-bound violation (m or m/s), `<= solver.constraint_tolerance`.
    pub max_violation: f64,
    /// Wall-clock time of the solve.
    pub solve_time: Duration,
}

/// Why an MPC problem could not be solved.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MpcError {
    #[error("invalid MPC settings: {0}")]
    Settings(String),
    #[error("invalid MPC problem: {0}")]
    Problem(String),
    #[error(transparent)]
    Reference(#[from] ArcPathError),
    #[error("solver failed: {0}")]
    Solver(String),
    #[error("the solution is not finite")]
    NotFinite,
    #[error("the solution violates a state bound by {violation:.3e} (tolerance {tolerance:.1e})")]
    ConstraintViolation { violation: f64, tolerance: f64 },
}

impl From<SolverError> for MpcError {
    fn from(e: SolverError) -> Self {
        MpcError::Solver(e.to_string())
    }
}

/// Resolved horizon data of one problem.
struct OcpData {
    ref_poses: Vec<Pose>,
    refs: Vec<[f64; 3]>,
    v_refs: Vec<f64>,
    obstacles: Vec<Vec<[f64; 2]>>,
}

/// The MPC: settings, vehicle limits, state bounds and the solver's memory.
pub struct Mpc {
    settings: MpcSettings,
    wheelbase: f64,
    u_lo: Vec<f64>,
    u_hi: Vec<f64>,
    c_lo: Vec<f64>,
    c_hi: Vec<f64>,
    state_lo: [f64; 3],
    state_hi: [f64; 3],
    panoc_cache: PANOCCache,
    alm_cache: AlmCache,
}

impl std::fmt::Debug for Mpc {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Mpc")
            .field("settings", &self.settings)
            .field("wheelbase", &self.wheelbase)
            .finish_non_exhaustive()
    }
}

impl Mpc {
    /// An MPC for `vehicle` in the planning `bounds` (the x, y state box).
    pub fn new(settings: MpcSettings, vehicle: &Vehicle, bounds: Bounds) -> Result<Self, MpcError> {
        settings.validate().map_err(MpcError::Settings)?;
        vehicle.validate().map_err(MpcError::Settings)?;
        let b = [bounds.x_min, bounds.x_max, bounds.y_min, bounds.y_max];
        if !b.iter().all(|v| v.is_finite())
            || bounds.x_min >= bounds.x_max
            || bounds.y_min >= bounds.y_max
        {
            return Err(MpcError::Settings(format!(
                "state bounds must be finite and non-empty, got {bounds:?}"
            )));
        }
        let n = settings.horizon;
        let u_lo = (0..n)
            .flat_map(|_| [-vehicle.max_steer, -vehicle.max_accel])
            .collect();
        let u_hi = (0..n)
            .flat_map(|_| [vehicle.max_steer, vehicle.max_accel])
            .collect();
        let state_lo = [bounds.x_min, bounds.y_min, vehicle.min_speed];
        let state_hi = [bounds.x_max, bounds.y_max, vehicle.max_speed];
        let c_lo = (0..n).flat_map(|_| state_lo).collect();
        let c_hi = (0..n).flat_map(|_| state_hi).collect();
        let sol = &settings.solver;
        let panoc_cache = PANOCCache::new(2 * n, sol.tolerance, sol.lbfgs_memory);
        let alm_cache = AlmCache::new(
            PANOCCache::new(2 * n, sol.alm_tolerance, sol.lbfgs_memory),
            3 * n,
            0,
        );
        Ok(Self {
            wheelbase: vehicle.wheelbase,
            settings,
            u_lo,
            u_hi,
            c_lo,
            c_hi,
            state_lo,
            state_hi,
            panoc_cache,
            alm_cache,
        })
    }

    pub fn settings(&self) -> &MpcSettings {
        &self.settings
    }

    /// The horizon reference of a problem: `p_ref(s_1..s_Np)` and the signed reference speeds.
    pub fn horizon_reference(
        &self,
        problem: &MpcProblem<'_>,
    ) -> Result<(Vec<Pose>, Vec<f64>), MpcError> {
        let path = ArcPath::new(problem.reference)?;
        Ok(self.horizon_reference_on(&path, problem))
    }

    fn horizon_reference_on(
        &self,
        path: &ArcPath,
        problem: &MpcProblem<'_>,
    ) -> (Vec<Pose>, Vec<f64>) {
        let st = &self.settings;
        let (s, v) = path.horizon(
            problem.s_cur,
            problem.v_ref,
            st.ts,
            st.horizon,
            st.stop_decel,
        );
        let sign = if problem.v_ref < 0.0 { -1.0 } else { 1.0 };
        (
            s.iter().map(|&sk| path.pose_at(sk)).collect(),
            v.iter().map(|vk| sign * vk).collect(),
        )
    }

    /// Resolve the horizon data of a problem: references, reference speeds, held obstacle
    /// predictions.
    fn data(&self, problem: &MpcProblem<'_>) -> Result<OcpData, MpcError> {
        let st = &self.settings;
        let n = st.horizon;
        let path = ArcPath::new(problem.reference)?;
        let (ref_poses, v_refs) = self.horizon_reference_on(&path, problem);
        let refs = ref_poses.iter().map(|p| [p.x, p.y, p.yaw]).collect();
        let mut obstacles = Vec::new();
        if st.gamma > 0.0 && st.alpha > 0.0 {
            for (i, o) in problem.obstacles.iter().enumerate() {
                let Some(last) = o.positions.last().copied() else {
                    continue;
                };
                if !o.positions.iter().flatten().all(|v| v.is_finite()) {
                    return Err(MpcError::Problem(format!(
                        "obstacle prediction {i} is not finite"
                    )));
                }
                obstacles.push(
                    (0..n)
                        .map(|k| o.positions.get(k).copied().unwrap_or(last))
                        .collect(),
                );
            }
        }
        Ok(OcpData {
            ref_poses,
            refs,
            v_refs,
            obstacles,
        })
    }

    fn ocp<'d>(&self, problem: &MpcProblem<'_>, data: &'d OcpData) -> Ocp<'d> {
        let st = &self.settings;
        let n = st.horizon;
        Ocp {
            ts: st.ts,
            wheelbase: self.wheelbase,
            x0: problem.state,
            u_prev: [
                problem.previous_control.steer,
                problem.previous_control.accel,
            ],
            refs: &data.refs,
            v_refs: &data.v_refs,
            obstacles: &data.obstacles,
            w: Weights {
                q1: st.q1,
                q2: st.q2,
                r1: st.r1,
                r2: st.r2,
                q_speed: st.q_speed,
                obstacle: st.gamma * st.alpha,
                eps2: st.obstacle_distance_epsilon * st.obstacle_distance_epsilon,
                n_input_terms: if st.weight_last_input { n } else { n - 1 },
            },
            lo: self.state_lo,
            hi: self.state_hi,
        }
    }

    /// Solve one problem. `warm_start` (e.g. the previous solution shifted by one step) is the
    /// initial guess; a shorter one is padded with its last input, none means "hold the previous
    /// input". The guess is projected onto the input box.
    pub fn solve(
        &mut self,
        problem: &MpcProblem<'_>,
        warm_start: Option<&[Control]>,
    ) -> Result<MpcSolution, MpcError> {
        let tic = Instant::now();
        let st = &self.settings;
        let n = st.horizon;
        let x0 = problem.state;
        if !x0.to_array().iter().all(|v| v.is_finite()) {
            return Err(MpcError::Problem(format!("state is not finite: {x0:?}")));
        }
        let pc = problem.previous_control;
        if !(pc.steer.is_finite()
            && pc.accel.is_finite()
            && problem.s_cur.is_finite()
            && problem.v_ref.is_finite())
        {
            return Err(MpcError::Problem(
                "previous control, s_cur and v_ref must be finite".into(),
            ));
        }
        let data = self.data(problem)?;
        let ocp = self.ocp(problem, &data);

        // Initial guess.
        let mut u = vec![0.0; 2 * n];
        for k in 0..n {
            let c = match warm_start {
                Some(ws) if !ws.is_empty() => ws[k.min(ws.len() - 1)],
                _ => pc,
            };
            u[2 * k] = if c.steer.is_finite() { c.steer } else { 0.0 };
            u[2 * k + 1] = if c.accel.is_finite() { c.accel } else { 0.0 };
        }
        for ((ui, lo), hi) in u.iter_mut().zip(&self.u_lo).zip(&self.u_hi) {
            *ui = ui.clamp(*lo, *hi);
        }

        let sol = &st.solver;
        let input_box = Rectangle::new(Some(&self.u_lo), Some(&self.u_hi));

        // Phase 1: PANOC on the input box, state bounds ignored.
        let cost_fn = |u: &[f64], c: &mut f64| -> Result<(), SolverError> {
            *c = ocp.cost(u, None);
            Ok(())
        };
        let grad_fn = |u: &[f64], g: &mut [f64]| -> Result<(), SolverError> {
            ocp.gradient(u, None, g);
            Ok(())
        };
        self.panoc_cache.reset();
        let status = {
            let problem = Problem::new(&input_box, grad_fn, cost_fn);
            let mut panoc = PANOCOptimizer::new(problem, &mut self.panoc_cache)
                .with_tolerance(sol.tolerance)
                .with_max_iter(sol.max_inner_iterations);
            panoc.solve(&mut u)?
        };
        let mut iterations = status.iterations();
        let mut converged = status.exit_status() == ExitStatus::Converged;
        let mut outer_iterations = 0;
        let mut states = ocp.rollout(&u);
        let mut violation = ocp.max_violation(&states);

        // Phase 2: ALM for the state bounds, only when they bind.
        if violation > sol.constraint_tolerance {
            tracing::debug!(
                violation,
                "state bound active: running the augmented Lagrangian"
            );
            let set_c = Rectangle::new(Some(&self.c_lo), Some(&self.c_hi));
            let set_y = BallInf::new(None, 1e8);
            let psi = |u: &[f64], xi: &[f64], c: &mut f64| -> Result<(), SolverError> {
                *c = ocp.cost(u, xi.split_first().map(|(c, y)| (*c, y)));
                Ok(())
            };
            let d_psi = |u: &[f64], xi: &[f64], g: &mut [f64]| -> Result<(), SolverError> {
                ocp.gradient(u, xi.split_first().map(|(c, y)| (*c, y)), g);
                Ok(())
            };
            let f1 = |u: &[f64], out: &mut [f64]| -> Result<(), SolverError> {
                Ocp::state_bound_map(&ocp.rollout(u), out);
                Ok(())
            };
            let alm_problem = AlmProblem::new(
                input_box,
                Some(set_c),
                Some(set_y),
                psi,
                d_psi,
                Some(f1),
                NO_MAPPING,
                3 * n,
                0,
            );
            let mut alm = AlmOptimizer::new(&mut self.alm_cache, alm_problem)
                .with_max_outer_iterations(sol.max_outer_iterations)
                .with_max_inner_iterations(sol.max_inner_iterations)
                .with_epsilon_tolerance(sol.alm_tolerance)
                .with_initial_inner_tolerance(sol.alm_tolerance)
                .with_delta_tolerance(sol.constraint_tolerance)
                .with_initial_penalty(sol.initial_penalty)
                .with_penalty_update_factor(sol.penalty_update_factor);
            let r = alm.solve(&mut u)?;
            iterations += r.num_inner_iterations();
            outer_iterations = r.num_outer_iterations();
            converged = r.exit_status() == ExitStatus::Converged;
            states = ocp.rollout(&u);
            violation = ocp.max_violation(&states);
        }
        let cost = ocp.cost(&u, None);
        if !cost.is_finite() || !u.iter().all(|v| v.is_finite()) {
            return Err(MpcError::NotFinite);
        }
        if violation > sol.constraint_tolerance {
            return Err(MpcError::ConstraintViolation {
                violation,
                tolerance: sol.constraint_tolerance,
            });
        }
        let controls = u
            .chunks_exact(2)
            .map(|c| Control {
                steer: c[0],
                accel: c[1],
            })
            .collect();
        let solve_time = tic.elapsed();
        tracing::trace!(
            cost,
            iterations,
            outer_iterations,
            converged,
            ?solve_time,
            "mpc solve"
        );
        Ok(MpcSolution {
            controls,
            states,
            reference: data.ref_poses,
            cost,
            iterations,
            outer_iterations,
            converged,
            max_violation: violation.max(0.0),
            solve_time,
        })
    }

    /// The cost `J` of given inputs for a problem (no optimisation): for comparisons with other
    /// solvers' optima.
    pub fn evaluate(
        &self,
        problem: &MpcProblem<'_>,
        controls: &[Control],
    ) -> Result<(f64, Vec<State>), MpcError> {
        let st = &self.settings;
        let n = st.horizon;
        if controls.len() != n {
            return Err(MpcError::Problem(format!(
                "expected {n} controls, got {}",
                controls.len()
            )));
        }
        let data = self.data(problem)?;
        let ocp = self.ocp(problem, &data);
        let u: Vec<f64> = controls.iter().flat_map(|c| [c.steer, c.accel]).collect();
        Ok((ocp.cost(&u, None), ocp.rollout(&u)))
    }

    /// Input bounds (|delta|, |a|) and state bounds ((x, y, v) low, high), for checks.
    pub fn bounds(&self) -> ([f64; 2], [f64; 3], [f64; 3]) {
        let ub = if self.u_hi.len() >= 2 {
            [self.u_hi[0], self.u_hi[1]]
        } else {
            [0.0, 0.0]
        };
        (ub, self.state_lo, self.state_hi)
    }
}
