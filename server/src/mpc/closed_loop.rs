//! The receding-horizon closed loop that turns a reference path into a demonstration.
//!
//! Every `Ts` the MPC is solved from the true state, its first input is applied and the true
//! state is advanced with the same improved-Euler model. The path is driven gear segment by gear
//! segment ([`ReferencePath::segments`]); a segment is finished when the car is at rest near its
//! end (`segment_end_tolerance`, `rest_speed`), and the run succeeds when the car is at rest at the
//! scene goal (the authors' test: 0.15 m, 20 degrees). The authors' speed schedule is applied:
//! `v_ref = 1.1` first, and on failure `1.0, 0.9, 0.8`.

use super::reference::ArcPath;
use super::{Mpc, MpcError, MpcProblem, MpcSettings, ObstaclePrediction};
use crate::classical::reference_path::{Gear, ReferencePath};
use rstp_proto::geometry::{Obstacles, StaticWorld};
use rstp_proto::kinematics::step;
use rstp_proto::pose::wrap_angle;
use rstp_proto::{Control, MovingBox, Scene, State};
use serde::{Deserialize, Serialize};

/// A successful closed-loop run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Demonstration {
    /// The true states every `ts`, starting with the start state.
    pub states: Vec<State>,
    /// The applied inputs, `controls[k]` takes `states[k]` to `states[k + 1]`.
    pub controls: Vec<Control>,
    /// Sampling time (s).
    pub ts: f64,
    /// The reference speed of the successful attempt (m/s).
    pub v_ref: f64,
    /// Number of attempts of the speed schedule used (1 = the first speed worked).
    pub attempts: usize,
    /// Index into `states` where each gear segment was finished.
    pub segment_ends: Vec<usize>,
    /// Clearance (m, capped at `clearance_cap`) of the footprint to the static map, per state.
    pub static_clearance: Vec<f64>,
    /// Clearance (m, capped) to the moving boxes at the state's time, per state.
    pub box_clearance: Vec<f64>,
    /// Mean / max wall-clock time of one MPC solve in the successful attempt (s).
    pub mean_solve_time: f64,
    pub max_solve_time: f64,
    /// Mean PANOC iterations per solve.
    pub mean_iterations: f64,
    /// Solves that hit an iteration cap.
    pub unconverged_solves: usize,
    /// Largest state-bound violation over every solve (m or m/s).
    pub max_constraint_violation: f64,
    /// Wall-clock time of all attempts together (s).
    pub total_time: f64,
}

impl Demonstration {
    /// Duration of the demonstration (s).
    pub fn duration(&self) -> f64 {
        self.controls.len() as f64 * self.ts
    }
}

/// Which obstacles a collision was with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CollisionWith {
    StaticMap,
    MovingBox,
}

/// Why a closed-loop run failed (the last attempt's reason when the speed schedule is exhausted).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DemoFailure {
    #[error("collision with the {with:?} at t = {t:.1} s")]
    Collision { t: f64, with: CollisionWith },
    #[error("timeout: the goal was not reached within {t:.1} s")]
    Timeout { t: f64 },
    #[error("MPC failed at t = {t:.1} s: {error}")]
    SolverFailed { t: f64, error: MpcError },
    #[error(
        "stalled at rest at t = {t:.1} s, {distance:.3} m from the end of gear segment {segment}"
    )]
    Stalled {
        t: f64,
        segment: usize,
        distance: f64,
    },
    #[error("stopped at the path's end {distance:.3} m / {yaw_error:.3} rad from the goal (speed {speed:.3})")]
    GoalNotReached {
        distance: f64,
        yaw_error: f64,
        speed: f64,
    },
    #[error("invalid input: {0}")]
    Invalid(String),
}

impl DemoFailure {
    /// A short stable name of the reason, for counting failures.
    pub fn reason(&self) -> &'static str {
        match self {
            DemoFailure::Collision {
                with: CollisionWith::StaticMap,
                ..
            } => "collision_static",
            DemoFailure::Collision {
                with: CollisionWith::MovingBox,
                ..
            } => "collision_moving",
            DemoFailure::Timeout { .. } => "timeout",
            DemoFailure::SolverFailed { .. } => "solver_failed",
            DemoFailure::GoalNotReached { .. } => "goal_not_reached",
            DemoFailure::Stalled { .. } => "stalled",
            DemoFailure::Invalid(_) => "invalid",
        }
    }
}

/// Predicted centres of the moving boxes at `t_k = t + min(k, obstacle_horizon) Ts`,
/// `k = 1..Np` (held after the obstacle horizon).
pub fn predict_obstacles(
    obstacles: &[MovingBox],
    t: f64,
    settings: &MpcSettings,
) -> Vec<ObstaclePrediction> {
    let m = settings.obstacle_horizon.max(1);
    obstacles
        .iter()
        .map(|o| ObstaclePrediction {
            positions: (1..=settings.horizon)
                .map(|k| {
                    let p = o.pose_at(t + k.min(m) as f64 * settings.ts);
                    [p.x, p.y]
                })
                .collect(),
        })
        .collect()
}

/// Run the closed loop with the authors' speed schedule (`settings.v_ref_schedule()`), returning
/// the first successful demonstration or the last attempt's failure. `max_time` bounds each
/// attempt (simulated seconds). `obstacles` are the moving boxes: predicted into the cost when
/// `gamma > 0`, and collision-checked per `settings.collision_check`.
pub fn run_closed_loop(
    scene: &Scene,
    start: State,
    path: &ReferencePath,
    settings: &MpcSettings,
    obstacles: &[MovingBox],
    max_time: f64,
) -> Result<Demonstration, DemoFailure> {
    let tic = std::time::Instant::now();
    let schedule = settings.v_ref_schedule();
    let mut last = DemoFailure::Invalid("empty speed schedule".into());
    for (i, &v_ref) in schedule.iter().enumerate() {
        match run_closed_loop_at(scene, start, path, settings, obstacles, max_time, v_ref) {
            Ok(mut demo) => {
                demo.attempts = i + 1;
                demo.total_time = tic.elapsed().as_secs_f64();
                return Ok(demo);
            }
            Err(e @ DemoFailure::Invalid(_)) => return Err(e),
            Err(e) => {
                tracing::debug!(
                    v_ref,
                    reason = e.reason(),
                    "closed-loop attempt failed: {e}"
                );
                last = e;
            }
        }
    }
    Err(last)
}

/// One attempt of the closed loop at reference speed `v_ref` (> 0).
pub fn run_closed_loop_at(
    scene: &Scene,
    start: State,
    path: &ReferencePath,
    settings: &MpcSettings,
    obstacles: &[MovingBox],
    max_time: f64,
    v_ref: f64,
) -> Result<Demonstration, DemoFailure> {
    let world = StaticWorld::new(&scene.map).map_err(|e| DemoFailure::Invalid(e.to_string()))?;
    let Drive { result, run } = drive(scene, &world, start, path, settings, obstacles, max_time, v_ref);
    result.map(|()| run)
}

/// One drive along a path, whatever its outcome: the executed states are kept when the run fails
/// (the evaluation's tracking error needs them, `eval::mpc_track`).
#[derive(Debug, Clone)]
pub struct Drive {
    /// `Ok` when the car came to rest at the scene goal.
    pub result: Result<(), DemoFailure>,
    /// What was executed, up to the failure if there was one (`attempts` = 1; the clearances of
    /// the states checked).
    pub run: Demonstration,
}

impl Drive {
    /// The smallest clearance to the map or a box over the states checked (m, capped; infinite
    /// when none was checked).
    pub fn min_clearance(&self) -> f64 {
        let r = &self.run;
        r.static_clearance.iter().chain(&r.box_clearance).fold(f64::INFINITY, |a, &b| a.min(b))
    }
}

/// The receding-horizon loop at reference speed `v_ref`, gear segment by gear segment, from
/// `start` on `path`. `obstacles` are predicted into the cost when `gamma > 0` and collision-checked
/// per `settings.collision_check`; `max_time` bounds the run (simulated seconds).
#[allow(clippy::too_many_arguments)]
pub fn drive(
    scene: &Scene,
    world: &StaticWorld,
    start: State,
    path: &ReferencePath,
    settings: &MpcSettings,
    obstacles: &[MovingBox],
    max_time: f64,
    v_ref: f64,
) -> Drive {
    let tic = std::time::Instant::now();
    let mut rec = Recorder {
        settings,
        vehicle: &scene.vehicle,
        world,
        boxes: obstacles,
        run: Demonstration {
            states: vec![start],
            controls: Vec::new(),
            ts: settings.ts,
            v_ref,
            attempts: 1,
            segment_ends: Vec::new(),
            static_clearance: Vec::new(),
            box_clearance: Vec::new(),
            mean_solve_time: 0.0,
            max_solve_time: 0.0,
            mean_iterations: 0.0,
            unconverged_solves: 0,
            max_constraint_violation: 0.0,
            total_time: 0.0,
        },
        solves: 0,
        solve_time_sum: 0.0,
        iterations: 0,
    };
    let result = drive_into(scene, path, max_time, v_ref, &mut rec);
    let Recorder { mut run, solves, solve_time_sum, iterations, .. } = rec;
    let n = solves.max(1) as f64;
    run.mean_solve_time = solve_time_sum / n;
    run.mean_iterations = iterations as f64 / n;
    run.total_time = tic.elapsed().as_secs_f64();
    Drive { result, run }
}

/// The loop of [`drive`], from the recorder's first state with its settings and boxes.
fn drive_into(
    scene: &Scene,
    path: &ReferencePath,
    max_time: f64,
    v_ref: f64,
    rec: &mut Recorder<'_>,
) -> Result<(), DemoFailure> {
    let (settings, obstacles, start) = (rec.settings, rec.boxes, rec.run.states[0]);
    if !(v_ref.is_finite() && v_ref > 0.0) {
        return Err(DemoFailure::Invalid(format!(
            "v_ref must be positive, got {v_ref}"
        )));
    }
    if !start.to_array().iter().all(|v| v.is_finite()) {
        return Err(DemoFailure::Invalid(format!(
            "start state is not finite: {start:?}"
        )));
    }
    let segments = path.segments();
    if segments.is_empty() {
        return Err(DemoFailure::Invalid("the reference path is empty".into()));
    }
    let vehicle = &scene.vehicle;
    let mut mpc = Mpc::new(settings.clone(), vehicle, scene.bounds)
        .map_err(|e| DemoFailure::Invalid(e.to_string()))?;
    let ts = settings.ts;
    let n_steps_max = (max_time / ts).ceil().max(0.0) as usize;
    rec.check(0)?;

    let mut state = start;
    let mut prev_u = Control::default();
    let goal = scene.goal;
    let goal_test = |s: &State| settings.at_goal(s, &goal);

    for (si, seg) in segments.iter().enumerate() {
        let last_segment = si + 1 == segments.len();
        let arc = ArcPath::new(seg).map_err(|e| DemoFailure::Invalid(e.to_string()))?;
        // Points are labelled with the gear that reaches them; the first point of a later segment
        // is the shift point, labelled with the previous gear.
        let gear = seg.last().map(|p| p.gear).unwrap_or(Gear::Forward);
        let v_signed = gear.sign() * v_ref;
        let end = arc.end();
        let mut hint: Option<f64> = None;
        let mut warm: Option<Vec<Control>> = None;
        let mut stalled = 0usize;
        loop {
            let to_end = (state.x - end.x).hypot(state.y - end.y);
            let at_rest = state.v.abs() <= settings.rest_speed;
            let at_end = to_end <= settings.segment_end_tolerance && at_rest;
            if last_segment && goal_test(&state) {
                rec.run.segment_ends.push(rec.run.states.len() - 1);
                return Ok(());
            }
            if at_end && !last_segment {
                rec.run.segment_ends.push(rec.run.states.len() - 1);
                break;
            }
            stalled = if at_rest { stalled + 1 } else { 0 };
            if stalled > settings.stall_steps {
                if at_end {
                    return Err(DemoFailure::GoalNotReached {
                        distance: (state.x - goal.x).hypot(state.y - goal.y),
                        yaw_error: wrap_angle(state.yaw - goal.yaw).abs(),
                        speed: state.v.abs(),
                    });
                }
                return Err(DemoFailure::Stalled {
                    t: rec.run.controls.len() as f64 * ts,
                    segment: si,
                    distance: to_end,
                });
            }
            let k = rec.run.controls.len();
            if k >= n_steps_max {
                return Err(DemoFailure::Timeout { t: k as f64 * ts });
            }
            let t = k as f64 * ts;
            let s_cur = arc.project(state.x, state.y, hint.map(|h| (h, 0.5, 1.0)));
            hint = Some(s_cur);
            let preds = if settings.gamma > 0.0 {
                predict_obstacles(obstacles, t, settings)
            } else {
                Vec::new()
            };
            let problem = MpcProblem {
                state,
                previous_control: prev_u,
                reference: seg,
                s_cur,
                v_ref: v_signed,
                obstacles: &preds,
            };
            let sol = mpc
                .solve(&problem, warm.as_deref())
                .map_err(|error| DemoFailure::SolverFailed { t, error })?;
            let secs = sol.solve_time.as_secs_f64();
            rec.solves += 1;
            rec.solve_time_sum += secs;
            rec.iterations += sol.iterations;
            let r = &mut rec.run;
            r.max_solve_time = r.max_solve_time.max(secs);
            r.unconverged_solves += usize::from(!sol.converged);
            r.max_constraint_violation = r.max_constraint_violation.max(sol.max_violation);
            let Some(&u) = sol.controls.first() else {
                return Err(DemoFailure::SolverFailed {
                    t,
                    error: MpcError::Solver("no controls returned".into()),
                });
            };
            state = step(&state, &u, ts, vehicle.wheelbase);
            prev_u = u;
            let mut shifted: Vec<Control> = sol.controls[1..].to_vec();
            shifted.push(*sol.controls.last().unwrap_or(&u));
            warm = Some(shifted);
            tracing::trace!(
                t = t + ts,
                segment = si,
                x = state.x,
                y = state.y,
                yaw = state.yaw,
                v = state.v,
                s_cur,
                cost = sol.cost,
                "closed-loop step"
            );
            rec.run.states.push(state);
            rec.run.controls.push(u);
            rec.check(k + 1)?;
        }
    }
    // Unreachable in practice: the last segment ends only at the goal or with a failure.
    Err(DemoFailure::GoalNotReached {
        distance: (state.x - goal.x).hypot(state.y - goal.y),
        yaw_error: wrap_angle(state.yaw - goal.yaw).abs(),
        speed: state.v.abs(),
    })
}

/// Records states and checks collisions per step.
struct Recorder<'a> {
    settings: &'a MpcSettings,
    vehicle: &'a rstp_proto::Vehicle,
    world: &'a StaticWorld,
    boxes: &'a [MovingBox],
    /// The run so far; its means are filled in at the end from the sums below.
    run: Demonstration,
    solves: usize,
    solve_time_sum: f64,
    iterations: usize,
}

impl Recorder<'_> {
    /// Clearances of `states[k]` at `t = k Ts`; a collision the settings care about ends the run.
    fn check(&mut self, k: usize) -> Result<(), DemoFailure> {
        let pose = self.run.states[k].pose();
        let t = k as f64 * self.settings.ts;
        let cap = self.settings.clearance_cap;
        let sc = self.world.clearance(self.vehicle, &pose, cap);
        let bc = Obstacles::new(self.world, self.boxes).box_clearance(self.vehicle, &pose, t, cap);
        self.run.static_clearance.push(sc);
        self.run.box_clearance.push(bc);
        let cc = self.settings.collision_check;
        if cc.static_map() && sc <= 0.0 {
            return Err(DemoFailure::Collision {
                t,
                with: CollisionWith::StaticMap,
            });
        }
        if cc.moving_boxes() && bc <= 0.0 {
            return Err(DemoFailure::Collision {
                t,
                with: CollisionWith::MovingBox,
            });
        }
        Ok(())
    }
}
