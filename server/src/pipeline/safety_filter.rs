//! The paper's safety filter (§III-B "Safety Filter: Test-Time Trajectory Selection", Algorithm 1):
//! from a batch of `N_filter` sampled candidates pick the one of least cost
//! `J_i = w1 L~_i + w2 ||a~_i||_2 + w3 ||delta~_i||_2 + w4 J_safe,i`, accept it when its cost and
//! its yaw-increment penalty are below `V_inf`, otherwise draw a new batch (at most `N_retry`
//! batches); when every batch fails the plan is empty and the car stops.
//!
//! Per candidate `i` with poses `q_ij = (x, y)`, headings `phi_ij`, `j = 0 .. L-1`, every `dt`:
//! * `d_ij = ||q_i,j+1 - q_ij||`, path length `L_i = sum_j d_ij`;
//! * speed `v_ij = d_ij / dt` (non-negative, as in the paper), acceleration
//!   `a_ij = (v_i,j+1 - v_ij) / dt` (`L - 2` values);
//! * yaw rate `r_ij = wrap(phi_i,j+1 - phi_ij) / dt` (heading differences wrapped into (-pi, pi], so
//!   a heading that crosses ±pi is a small step, not a 2 pi jump), steering
//!   `delta_ij = atan(l_w r_ij / v_ij)` (`L - 1` values), see "Steering at rest" below;
//! * batch-wise min-max normalisation of `L_i`, `||a_i||_2^2 = sum_j a_ij^2` and
//!   `||delta_i||_2^2 = sum_j delta_ij^2` over the candidates of the batch: `x~ = (x - min) / (max - min)`
//!   in [0, 1]; when `max == min` every candidate gets 0 (no candidate is better than another);
//! * clearance `rho_i = min_j` of the footprint clearance against the static map and the moving boxes
//!   where they are at the pose's time `t0 + j dt` (`rstp_proto::geometry::Obstacles`), capped at
//!   [`SafetyFilterSettings::clearance_cap`] (beyond the cap all candidates count as equally safe);
//! * `J_safe,i = 1 / (rho_i + eps_s)` when `rho_i > 0`, `V_inf` when `rho_i = 0` (touching counts);
//! * **speed check (ours, beyond the paper):** the clearance is only known at the sampled poses, so a
//!   candidate with a step longer than the car can drive in one `dt` (`v_ij > speed_limit`) could
//!   pass through a wall between two poses, and no controller can follow it: its `rho_i` is taken as
//!   0 (`J_safe = V_inf`), like a collision. Default limit: the vehicle's top speed (2.5 m/s for the
//!   F1TENTH car); [`SafetyFilterSettings::speed_limit`] = `None` is the paper's filter exactly;
//! * yaw-increment check `phi_i = 0` when every `|wrap(Delta phi_ij)| <= r_max dt`, `V_inf` otherwise.
//!   `phi_i` is not part of `J_i`: Algorithm 1 tests it separately, and only for `i*`.
//!
//! **How the norms of the cost are read.** The paper normalises the *squared norms* `||a_i||_2^2` and
//! `||delta_i||_2^2` (one number per candidate) and then writes `||a~_i||_2` and `||delta~_i||_2` in
//! `J_i`. Taken literally, the 2-norm of a scalar is its absolute value, and since the normalised
//! values lie in [0, 1], `||a~_i||_2 = a~_i`: the cost adds the normalised squared norms themselves.
//! That is what is implemented ([`CandidateCosts::accel_n`], [`CandidateCosts::steer_n`]).
//!
//! **Acceptance (Algorithm 1, lines 4-7).** `i* = argmin_i J_i` (first index on ties); the batch is
//! accepted when `J_i* < V_inf` and `phi_i* < V_inf`. With the default weights (all 1) a collision
//! gives `J >= V_inf` and a collision-free candidate `J <= 3 + 1 / eps_s < V_inf`, so the cost test
//! is exactly "no collision"; we also test `rho_i* > 0` explicitly, so that a weight `w4 < 1` cannot
//! let a colliding candidate through (with `w4 >= 1` this changes nothing).
//! [`SafetyFilterSettings::yaw_check_all`] (off in [`SafetyFilterSettings::paper`], on in
//! [`SafetyFilterSettings::rstp`], the planner's default) instead takes the argmin among the
//! candidates that pass the yaw check: the paper's rule throws a batch away when its cheapest
//! candidate turns too fast even if another one passes every check; ours takes that one. Every
//! accepted trajectory still passes the same checks, so this accepts more batches and none less safe.
//!
//! **Steering at rest.** The paper's `v` is a non-negative speed, so `delta` carries the sign of the
//! yaw rate and a reversing arc has the same steering as the forward one. `delta_ij` is computed as
//! `atan2(l_w r_ij, v_ij)`, which equals `atan(l_w r / v)` for `v > 0` and is its limit `±pi/2` for
//! `v = 0, r != 0` (turning on the spot: the largest steering there is). A step that moves less than
//! [`SafetyFilterSettings::rest_speed`] *and* turns less than [`SafetyFilterSettings::rest_yaw_rate`]
//! counts as standing still: `delta = 0` there (this removes `0 / 0` and the arbitrary angles of
//! `atan(noise / noise)` on a stationary tail; a near-zero speed with a real yaw change still gives
//! a steering close to ±pi/2).
//!
//! **Invalid candidates.** A candidate with fewer than 2 poses, a non-finite pose, or non-finite
//! metrics (e.g. coordinates so large that differences overflow) cannot be evaluated: it is marked
//! `valid = false`, its clearance is taken as 0 (it cannot be checked, so it counts as colliding),
//! its cost is `+inf`, it is left out of the min-max normalisation (it would poison the other
//! candidates' values) and it is never chosen. The clearance is not computed for it.
//!
//! Candidates of one batch normally have the same `L`; they need not: each is evaluated on its own
//! poses (pose `j` at `t0 + j dt`).
//!
//! **RSTP-NSF.** With [`SafetyFilterSettings::enabled`] = false (the paper's ablation "RSTP without
//! the safety filter") nothing is evaluated: the first candidate of the batch is taken as it is,
//! provided it is a usable pose sequence (2 or more poses, all finite; a NaN plan cannot be driven).
//!
//! **Tracking check (ours, beyond the paper).** With [`SafetyFilterSettings::tracking_margin`] =
//! `Some(m)` ([`SafetyFilterSettings::rstp`], the planner's default) the chosen candidate is also
//! driven, before it is accepted, by the car's own controller: `rstp_onboard`'s pure pursuit in the
//! simulated car (kinematic bicycle, steering-rate limit, 50 Hz, no noise), from rest at its first
//! pose, against the map and the moving boxes at their times ([`tracking_check`]). A candidate whose
//! tracked run comes closer than `m` to an obstacle (closer than it starts, where the car stands
//! closer than `m` already: it cannot do better than where it is), or that does not end within the car's goal
//! tolerances (0.15 m, 20 degrees, at rest: `rstp_onboard::track::TrackOptions`), is vetoed and the
//! next least-cost candidate that passes the checks is tried, then the next batch. Diffusion samples are not exactly kinematically
//! consistent (the heading and the motion disagree a little from pose to pose), and the car cuts and
//! overshoots them where they wiggle: plans with 0.08-0.16 m clearance collided when tracked. The
//! check costs one simulated run per tried candidate (`benches/safety_filter.rs`,
//! `tracking_check_128_cs1_box_parked_t0_8`: 5.5 ms with other jobs on both cores; the run measures
//! clearance only up to just above the margin and no cross-track error).
//!
//! Cost: the clearance dominates (8 x 128 poses on the lab map, see `benches/safety_filter.rs`);
//! everything else is one pass over the poses.

use crate::mpc::MpcSettings;
use rstp_proto::geometry::Obstacles;
use rstp_proto::Scene;
use rstp_proto::pose::wrap_angle;
use rstp_proto::trajectory::TrajectoryError;
use rstp_proto::{Pose, Trajectory, Vehicle};
use serde::{Deserialize, Serialize};

/// The paper's `V_inf`: "set to 10^6 in all experiments" (§III-B).
pub const PAPER_V_INF: f64 = 1e6;

/// Default `eps_s` of `J_safe = 1 / (rho + eps_s)` (m). The paper only says `eps_s > 0`; 0.01 m keeps
/// `J_safe` below 100 for every collision-free candidate, far below `V_inf`.
pub const DEFAULT_EPS_S: f64 = 0.01;

/// Default `N_retry`. The paper gives no number (Algorithm 1 leaves it an input); 5 batches are
/// our choice. A batch that fails costs one more sampling call (about 0.2 s in the paper, 0.14 s
/// for CS_1 on 2 CPU cores), and only requests that would otherwise stop pay it. Measured on
/// 2026-12-18 with the models shipped then (StM at step 64,000, DyM 40,200; models/README.md has
/// today's), that day's pipeline, seed 0, all 79 D_C starts (`rstp-server eval --planner rstp
/// --tracker pure-pursuit --batches 3|5`): CS_1 33 ->
/// 27 failures (computation time mean 0.46 -> 0.62 s), CS_2 27 -> 19, no tracked collision; on the
/// first 300 D_A starts 12 -> 11. Batches 4 and 5 each plan 3-5 of the D_C starts that 3 batches
/// fail; 8 batches plan 2 more on CS_1 at about twice the time.
pub const DEFAULT_N_RETRY: usize = 5;

/// How far the data generator's MPC overshoots its first reference speed `v_ref_start` (1.1 m/s) in
/// the demonstrations: at most 4.8 % (|v| up to 1.153 m/s in `data/demos/static`, 7 % of the states
/// above 1.1 m/s). [`SafetyFilterSettings::rstp`] takes `r_max` at `v_ref_start (1 + this)`; see there.
pub const RSTP_DEMO_SPEED_OVERSHOOT: f64 = 0.05;

/// [`SafetyFilterSettings::rstp`]'s tracking margin (m): the car's tracked run of an accepted plan
/// keeps at least this far from every obstacle.
pub const RSTP_TRACKING_MARGIN: f64 = 0.02;

/// [`SafetyFilterSettings::rstp`]'s localization noise of the tracking check (m and rad per
/// control tick): the noise the evaluation drives the car under (`eval --noise 0.02`). Without
/// it, 4 of 43 tracked plans on 54 starts of the development scene family collided under that
/// noise (2026-12-23), mostly Hybrid A* start splices that the car tracked 0.1-0.3 m off their
/// line; with noisy runs that had to keep the margin too, 1 of 36 (docs/results-families.md has
/// the collision-free rule's figures).
pub const RSTP_TRACKING_NOISE: f64 = 0.02;

/// [`SafetyFilterSettings::rstp`]'s noisy runs of the tracking check, after the clean one. Each
/// costs about a millisecond. With 2, plans that the car's pure pursuit drove into a box in one
/// run of 3 to 10 under the evaluation's noise got through (2026-12-24, both scene families with
/// the classical fallbacks off: 1 tracked collision in 186 held-out starts; with 8, none there and
/// none in the 54 development starts, for 1 more refused start in each; `eval --noisy-runs N`).
pub const RSTP_TRACKING_NOISY_RUNS: usize = 8;

/// A noisy run of the tracking check that comes closer than this to an obstacle (m; twice the
/// evaluation's noise) makes the check drive [`CLOSE_RUNS_FACTOR`] times its noisy runs in all.
/// The runs split where a plan passes close: of a plan whose 8 runs kept 0.023-0.033 m from the
/// wall, 41 of 200 runs hit it (a three-point turn by the wall, heldout_039, 2026-12-24); 8 runs
/// miss such a share one time in six, 32 one time in 1,300. Under serve's 300 ms budget, every start
/// of both scene families (2026-12-24, docs/results-history.md): tracked collisions 2 -> 0 of 549
/// held-out starts and 1 -> 0 of 199 development starts, for 112-114 -> 123 and 58 -> 68 failures
/// (the runs driven as many at a time as there are threads; one at a time, 129 and 72).
pub const CLOSE_RUN_M: f64 = 0.04;

/// See [`CLOSE_RUN_M`].
pub const CLOSE_RUNS_FACTOR: usize = 4;

/// The most noisy runs a tracking check may ask for.
pub const MAX_TRACKING_NOISY_RUNS: usize = 16;

/// The noise seed of the tracking check's noisy run `k` is this plus `k` (k = 1 ..= runs): far from
/// the seeds an evaluation drives its starts with (`eval --seed S`: `S + start index`), so that the
/// check never draws the very noise the car is then judged under.
pub const TRACKING_NOISE_SEED_BASE: u64 = 0x7472_6163_6b00_0000;

/// Default cap of the clearance computation (m): clearances beyond it are not distinguished. 1 m is
/// larger than the lab corridors' half-widths (0.35-0.55 m) and lets the bounding-box cull of
/// `rstp_proto::geometry` skip far obstacles.
pub const DEFAULT_CLEARANCE_CAP: f64 = 1.0;

/// Settings of the safety filter. [`SafetyFilterSettings::paper`] gives the defaults; each field says
/// where its default comes from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SafetyFilterSettings {
    /// `(w1, w2, w3, w4)` of `J_i`: path length, acceleration, steering, collision risk. The paper:
    /// "tunable weights", values not given; default equal weights `[1, 1, 1, 1]`.
    pub weights: [f64; 4],
    /// `eps_s` of `J_safe` (m). Default [`DEFAULT_EPS_S`] (ours; the paper only says `> 0`).
    pub eps_s: f64,
    /// `V_inf`, the penalty of a collision and of a yaw-increment violation. Default
    /// [`PAPER_V_INF`] = 1e6 (the paper).
    pub v_inf: f64,
    /// Maximum yaw rate `r_max` (rad/s) of the yaw-increment check `|Delta phi| <= r_max dt`. Default
    /// from the vehicle at the demonstrations' top speed: `1.1 m/s * tan(max_steer) / l_w`
    /// (the first speed of the data generator's schedule, `MpcSettings::v_ref_start`); for the
    /// F1TENTH car 1.458 rad/s, i.e. 0.146 rad per 0.1 s step ([`Self::paper`]; [`Self::rstp`] takes
    /// it at the demonstrations' measured top speed instead).
    pub r_max: f64,
    /// `N_retry`: batches drawn before giving up (the car stops). Default [`DEFAULT_N_RETRY`] (ours;
    /// the paper gives no number).
    pub n_retry: usize,
    /// Cap of the clearance computation (m). Default [`DEFAULT_CLEARANCE_CAP`].
    pub clearance_cap: f64,
    /// Time step between poses (s). Default the data generator's `Ts` (`MpcSettings::ts`, 0.1 s):
    /// the model's trajectories are demonstrations' states every `Ts`.
    pub dt: f64,
    /// `false` (default, the paper): Algorithm 1 checks the yaw increments of `i*` only and fails
    /// the batch when `i*` breaks them. `true`: `i*` is the argmin among the candidates that pass.
    pub yaw_check_all: bool,
    /// `true` (default): the filter. `false`: the paper's RSTP-NSF, the first candidate is taken.
    pub enabled: bool,
    /// Speed check (ours, not in the paper; see the module docs): a candidate with a step faster than
    /// this (m/s) counts as colliding. Default the vehicle's top speed; `None`: the paper's filter.
    #[serde(default)]
    pub speed_limit: Option<f64>,
    /// Steering guard (m/s): a step slower than this and turning slower than `rest_yaw_rate` counts as
    /// standing still (`delta = 0`). Default 0.05 m/s, the data generator's rest threshold
    /// (`MpcSettings::rest_speed`).
    pub rest_speed: f64,
    /// Steering guard (rad/s), see `rest_speed`. Default the yaw rate the vehicle can reach at
    /// `rest_speed` (`rest_speed * tan(max_steer) / l_w`, 0.066 rad/s for the F1TENTH car).
    pub rest_yaw_rate: f64,
    /// Tracking check (ours, see the module docs): `Some(m)`, the chosen candidate must keep at
    /// least `m` metres from every obstacle when the car's pure pursuit tracks it in the simulated
    /// car. `None` (the paper's filter): not checked. [`Self::rstp`]: [`RSTP_TRACKING_MARGIN`].
    #[serde(default)]
    pub tracking_margin: Option<f64>,
    /// Localization noise (m for x and y, rad for the heading; standard deviation per control
    /// tick) under which the tracking check drives the candidate again, `tracking_noisy_runs`
    /// times with fixed seeds, after the clean run: no noisy run may collide (the margin and the
    /// goal test are the clean run's). 0 or no runs: the clean run alone.
    /// [`Self::rstp`]: [`RSTP_TRACKING_NOISE`], [`RSTP_TRACKING_NOISY_RUNS`].
    #[serde(default)]
    pub tracking_noise: f64,
    #[serde(default)]
    pub tracking_noisy_runs: usize,
}

impl SafetyFilterSettings {
    /// The paper's filter for `vehicle` (see each field for its source).
    pub fn paper(vehicle: &Vehicle) -> Self {
        let demo = MpcSettings::static_scene();
        Self {
            weights: [1.0; 4],
            eps_s: DEFAULT_EPS_S,
            v_inf: PAPER_V_INF,
            r_max: vehicle.max_yaw_rate(demo.v_ref_start),
            n_retry: DEFAULT_N_RETRY,
            clearance_cap: DEFAULT_CLEARANCE_CAP,
            dt: demo.ts,
            yaw_check_all: false,
            enabled: true,
            speed_limit: Some(vehicle.max_speed.max(-vehicle.min_speed)),
            rest_speed: demo.rest_speed,
            rest_yaw_rate: vehicle.max_yaw_rate(demo.rest_speed),
            tracking_margin: None,
            tracking_noise: 0.0,
            tracking_noisy_runs: 0,
        }
    }

    /// The planner's default: [`Self::paper`] with
    /// * the tracking check at [`RSTP_TRACKING_MARGIN`] (see the module docs),
    /// * `yaw_check_all` on (the least-cost candidate among those that pass the yaw check; see the
    ///   module docs), and
    /// * `r_max` at the demonstrations' top speed, `v_ref_start (1 + RSTP_DEMO_SPEED_OVERSHOOT)`
    ///   (1.155 m/s: 1.531 rad/s, 0.153 rad per step, for the F1TENTH car), not at `v_ref_start`.
    ///   The paper's bound sits exactly at full lock at 1.1 m/s, but the MPC overshoots that speed,
    ///   so 62 % of the static demonstrations break it (largest increment 0.1527 rad > 0.1458): it
    ///   rejected a model for reproducing its kinematically feasible training data. Every static
    ///   demonstration passes this bound (tested on `data/demos/static`), and a step at it is
    ///   still full lock at 1.155 m/s, well inside the car's speed range (the dynamic
    ///   demonstrations dodge at up to 2.5 m/s and break both bounds; not changed here).
    pub fn rstp(vehicle: &Vehicle) -> Self {
        let demo = MpcSettings::static_scene();
        Self {
            yaw_check_all: true,
            r_max: vehicle.max_yaw_rate(demo.v_ref_start * (1.0 + RSTP_DEMO_SPEED_OVERSHOOT)),
            tracking_margin: Some(RSTP_TRACKING_MARGIN),
            tracking_noise: RSTP_TRACKING_NOISE,
            tracking_noisy_runs: RSTP_TRACKING_NOISY_RUNS,
            ..Self::paper(vehicle)
        }
    }

    /// Check the settings; the message names the field and what it must be.
    pub fn validate(&self) -> Result<(), String> {
        for (k, w) in self.weights.iter().enumerate() {
            if !(w.is_finite() && *w >= 0.0) {
                return Err(format!("weights[{k}] (w{}) must be a finite number >= 0, got {w}", k + 1));
            }
        }
        let positive = [
            ("eps_s", self.eps_s),
            ("v_inf", self.v_inf),
            ("r_max", self.r_max),
            ("clearance_cap", self.clearance_cap),
            ("dt", self.dt),
        ];
        for (name, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!("{name} must be a positive number, got {v}"));
            }
        }
        for (name, v) in [("rest_speed", self.rest_speed), ("rest_yaw_rate", self.rest_yaw_rate)] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(format!("{name} must be a finite number >= 0, got {v}"));
            }
        }
        if let Some(m) = self.tracking_margin {
            if !(m.is_finite() && m >= 0.0) {
                return Err(format!("tracking_margin must be a finite number >= 0 (m) or absent, got {m}"));
            }
        }
        if !(self.tracking_noise.is_finite() && self.tracking_noise >= 0.0) {
            return Err(format!("tracking_noise must be a finite number >= 0, got {}", self.tracking_noise));
        }
        if self.tracking_noisy_runs > MAX_TRACKING_NOISY_RUNS {
            return Err(format!("tracking_noisy_runs must be at most {MAX_TRACKING_NOISY_RUNS}, got {}", self.tracking_noisy_runs));
        }
        if let Some(v) = self.speed_limit {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!("speed_limit must be a positive number (m/s) or absent, got {v}"));
            }
        }
        if self.n_retry == 0 {
            return Err("n_retry must be at least 1 (the number of batches drawn)".into());
        }
        // The largest cost of a collision-free candidate: every normalised term at most 1 and
        // J_safe < 1 / eps_s. V_inf must lie above it, or `J < V_inf` would reject safe candidates.
        let [w1, w2, w3, w4] = self.weights;
        let safe_max = w1 + w2 + w3 + w4 / self.eps_s;
        if self.v_inf <= safe_max {
            return Err(format!(
                "v_inf ({}) must exceed the largest collision-free cost w1 + w2 + w3 + w4 / eps_s = {safe_max}",
                self.v_inf
            ));
        }
        Ok(())
    }
}

/// The filter's numbers for one candidate (serialisable for logs; NaN and infinities become `null`
/// in JSON).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CandidateCosts {
    /// `L_i` (m). NaN when the candidate is not valid.
    pub path_length: f64,
    /// `||a_i||_2^2` ((m/s^2)^2). NaN when not valid.
    pub accel_sq: f64,
    /// `||delta_i||_2^2` (rad^2). NaN when not valid.
    pub steer_sq: f64,
    /// Normalised `L~_i` in [0, 1] (1 when not valid).
    pub length_n: f64,
    /// Normalised `a~_i` in [0, 1]; the cost's `||a~_i||_2` (1 when not valid).
    pub accel_n: f64,
    /// Normalised `delta~_i` in [0, 1]; the cost's `||delta~_i||_2` (1 when not valid).
    pub steer_n: f64,
    /// `rho_i` (m), capped at `clearance_cap`; 0 when it touches an obstacle or is not valid.
    pub clearance: f64,
    /// Index of the (first) pose of least clearance.
    pub clearance_step: usize,
    /// `J_safe,i`.
    pub j_safe: f64,
    /// Largest `|wrap(Delta phi_ij)|` (rad). NaN when not valid.
    pub max_yaw_step: f64,
    /// Largest step speed `max_j v_ij` (m/s). NaN when not valid.
    pub max_speed: f64,
    /// True when `max_speed` exceeds the settings' `speed_limit` (then `clearance` is 0).
    pub too_fast: bool,
    /// `phi_i`: 0 or `V_inf`.
    pub yaw_penalty: f64,
    /// `J_i` (`+inf` when not valid).
    pub total: f64,
    /// False when the candidate could not be evaluated (see `invalid`).
    pub valid: bool,
    /// Why the candidate could not be evaluated.
    pub invalid: Option<String>,
}

/// The filter's decision on one batch.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct BatchVerdict {
    /// One entry per candidate (empty when the filter is disabled or the batch was not evaluated).
    pub costs: Vec<CandidateCosts>,
    /// The accepted candidate.
    pub chosen: Option<usize>,
    /// Why the batch was rejected (`None` when a candidate was chosen).
    pub reason: Option<String>,
    /// The tracking check's verdict on each candidate, where the filter has one (else empty).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub checks: Vec<Check>,
}

/// The tracking check's verdict on one candidate of a batch.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Check {
    /// Not asked: the filter chose another candidate first, or never this one.
    NotAsked,
    Passed,
    Vetoed(String),
}

impl BatchVerdict {
    fn rejected(costs: Vec<CandidateCosts>, reason: String) -> Self {
        Self { costs, chosen: None, reason: Some(reason), checks: Vec::new() }
    }

    fn chose(costs: Vec<CandidateCosts>, index: usize) -> Self {
        Self { costs, chosen: Some(index), reason: None, checks: Vec::new() }
    }

    /// No verdict: a batch the filter never evaluated.
    pub fn empty() -> Self {
        Self { costs: Vec::new(), chosen: None, reason: None, checks: Vec::new() }
    }
}

/// What one planning cycle of Algorithm 1 gives.
#[derive(Debug, Clone, PartialEq)]
pub enum FilterOutcome {
    /// Candidate `index` of batch `batch` (0-based) was accepted.
    Accepted {
        batch: usize,
        index: usize,
        verdict: BatchVerdict,
        /// The accepted candidate's poses (moved out of its batch).
        poses: Vec<Pose>,
        /// The verdicts of the batches drawn before it, all rejected.
        rejected: Vec<BatchVerdict>,
    },
    /// Every batch failed: the plan is empty and the car stops. One verdict per batch drawn.
    Stop { batches: Vec<BatchVerdict> },
}

/// The per-candidate quantities before normalisation.
struct Raw {
    path_length: f64,
    accel_sq: f64,
    steer_sq: f64,
    max_yaw_step: f64,
    max_speed: f64,
}

/// Why a pose sequence cannot be evaluated, if it cannot.
fn unusable(poses: &[Pose]) -> Option<String> {
    if poses.len() < 2 {
        return Some(format!("{} poses; at least 2 are needed", poses.len()));
    }
    poses.iter().position(|p| !p.is_finite()).map(|j| format!("pose {j} is not finite"))
}

/// `wrap_angle` into (-pi, pi], with a fast path for the differences of two wrapped headings
/// (which lie in (-2 pi, 2 pi)).
fn wrap_step(a: f64) -> f64 {
    use std::f64::consts::{PI, TAU};
    if a > -PI && a <= PI {
        a
    } else if a > PI && a < 3.0 * PI {
        a - TAU
    } else if a <= -PI && a > -3.0 * PI {
        a + TAU
    } else {
        wrap_angle(a)
    }
}

/// Path length, squared acceleration and steering norms, largest yaw increment (one pass).
fn raw_metrics(poses: &[Pose], vehicle: &Vehicle, s: &SafetyFilterSettings) -> Result<Raw, String> {
    if let Some(why) = unusable(poses) {
        return Err(why);
    }
    let mut path_length = 0.0;
    let mut accel_sq = 0.0;
    let mut steer_sq = 0.0;
    let mut max_yaw_step: f64 = 0.0;
    let mut max_speed: f64 = 0.0;
    let mut prev_v: Option<f64> = None;
    for w in poses.windows(2) {
        // sqrt, not hypot: an overflow gives inf, which the finiteness test below rejects.
        let (dx, dy) = (w[1].x - w[0].x, w[1].y - w[0].y);
        let d = (dx * dx + dy * dy).sqrt();
        let v = d / s.dt;
        let dphi = wrap_step(w[1].yaw - w[0].yaw);
        let r = dphi / s.dt;
        path_length += d;
        if let Some(pv) = prev_v {
            let a = (v - pv) / s.dt;
            accel_sq += a * a;
        }
        prev_v = Some(v);
        let delta = if v < s.rest_speed && r.abs() < s.rest_yaw_rate { 0.0 } else { (vehicle.wheelbase * r).atan2(v) };
        steer_sq += delta * delta;
        max_yaw_step = max_yaw_step.max(dphi.abs());
        max_speed = max_speed.max(v);
    }
    if ![path_length, accel_sq, steer_sq, max_yaw_step].iter().all(|v| v.is_finite()) {
        return Err("its metrics are not finite (coordinates too large)".into());
    }
    Ok(Raw { path_length, accel_sq, steer_sq, max_yaw_step, max_speed })
}

/// Min-max normalisation: `(x - lo) / (hi - lo)`, 0 for every candidate when `hi == lo`.
fn normalise(x: f64, lo: f64, hi: f64) -> f64 {
    if hi > lo {
        (x - lo) / (hi - lo)
    } else {
        0.0
    }
}

/// `(min, max)` of the values (`(inf, -inf)` for none).
fn range(values: impl Iterator<Item = f64>) -> (f64, f64) {
    values.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| (lo.min(v), hi.max(v)))
}

/// The RSTP-NSF decision: the first candidate, if it can be driven.
fn first_candidate(candidates: &[Vec<Pose>]) -> BatchVerdict {
    match candidates.first().map(|c| unusable(c)) {
        None => BatchVerdict::rejected(Vec::new(), "empty batch".into()),
        Some(Some(why)) => BatchVerdict::rejected(Vec::new(), format!("filter disabled: candidate 0 is unusable: {why}")),
        Some(None) => BatchVerdict::chose(Vec::new(), 0),
    }
}

/// Evaluate one batch (§III-B) and decide (Algorithm 1, lines 4-7). `candidates[i][j]` is pose `j`
/// of candidate `i`, at scene time `t0 + j dt`. Never panics: invalid settings, an invalid vehicle
/// or an empty batch give a rejected verdict with its reason.
pub fn evaluate_batch(
    candidates: &[Vec<Pose>],
    t0: f64,
    obstacles: &Obstacles<'_>,
    vehicle: &Vehicle,
    settings: &SafetyFilterSettings,
) -> BatchVerdict {
    if let Err(e) = settings.validate() {
        return BatchVerdict::rejected(Vec::new(), format!("invalid safety-filter settings: {e}"));
    }
    if !settings.enabled {
        return first_candidate(candidates);
    }
    if candidates.is_empty() {
        return BatchVerdict::rejected(Vec::new(), "empty batch".into());
    }
    if let Err(e) = vehicle.validate() {
        return BatchVerdict::rejected(Vec::new(), format!("invalid vehicle: {e}"));
    }
    if !t0.is_finite() {
        return BatchVerdict::rejected(Vec::new(), format!("start time t0 = {t0} is not finite"));
    }
    let s = settings;
    let raw: Vec<Result<Raw, String>> = candidates.iter().map(|c| raw_metrics(c, vehicle, s)).collect();
    let ok = || raw.iter().filter_map(|r| r.as_ref().ok());
    let (l_lo, l_hi) = range(ok().map(|r| r.path_length));
    let (a_lo, a_hi) = range(ok().map(|r| r.accel_sq));
    let (d_lo, d_hi) = range(ok().map(|r| r.steer_sq));
    let max_len = candidates.iter().map(Vec::len).max().unwrap_or(0);
    let times: Vec<f64> = (0..max_len).map(|j| t0 + j as f64 * s.dt).collect();
    let [w1, w2, w3, w4] = s.weights;

    let costs: Vec<CandidateCosts> = candidates
        .iter()
        .zip(raw)
        .map(|(poses, raw)| match raw {
            Err(why) => CandidateCosts {
                path_length: f64::NAN,
                accel_sq: f64::NAN,
                steer_sq: f64::NAN,
                length_n: 1.0,
                accel_n: 1.0,
                steer_n: 1.0,
                clearance: 0.0,
                clearance_step: 0,
                j_safe: s.v_inf,
                max_yaw_step: f64::NAN,
                max_speed: f64::NAN,
                too_fast: false,
                yaw_penalty: s.v_inf,
                total: f64::INFINITY,
                valid: false,
                invalid: Some(why),
            },
            Ok(r) => {
                let too_fast = s.speed_limit.is_some_and(|v| r.max_speed > v);
                let (clearance_step, clearance) = if too_fast {
                    // Not checkable between its poses: counts as touching (see the module docs).
                    (0, 0.0)
                } else {
                    obstacles
                        .batch_clearance(vehicle, poses, &times[..poses.len()], s.clearance_cap)
                        .iter()
                        .copied()
                        .enumerate()
                        // A NaN clearance (never seen; defensive) counts as touching, not as skipped.
                        .map(|(j, c)| (j, if c.is_nan() { 0.0 } else { c }))
                        .fold((0, f64::INFINITY), |best, (j, c)| if c < best.1 { (j, c) } else { best })
                };
                let j_safe = if clearance > 0.0 { 1.0 / (clearance + s.eps_s) } else { s.v_inf };
                let length_n = normalise(r.path_length, l_lo, l_hi);
                let accel_n = normalise(r.accel_sq, a_lo, a_hi);
                let steer_n = normalise(r.steer_sq, d_lo, d_hi);
                // ||x~||_2 of the scalar x~ in [0, 1] is x~ itself (see the module docs).
                let total = w1 * length_n + w2 * accel_n.abs() + w3 * steer_n.abs() + w4 * j_safe;
                let yaw_penalty = if r.max_yaw_step <= s.r_max * s.dt { 0.0 } else { s.v_inf };
                CandidateCosts {
                    path_length: r.path_length,
                    accel_sq: r.accel_sq,
                    steer_sq: r.steer_sq,
                    length_n,
                    accel_n,
                    steer_n,
                    clearance,
                    clearance_step,
                    j_safe,
                    max_yaw_step: r.max_yaw_step,
                    max_speed: r.max_speed,
                    too_fast,
                    yaw_penalty,
                    total,
                    valid: true,
                    invalid: None,
                }
            }
        })
        .collect();

    decide(costs, t0, s, &[])
}

/// Algorithm 1, lines 4-7, on a batch's costs: `i* = argmin J_i` (first on ties; with
/// `yaw_check_all` among the candidates passing the yaw check), skipping the candidates vetoed by
/// the tracking check (`vetoes[i] = Some(why)`), and the acceptance tests on `i*`.
fn decide(costs: Vec<CandidateCosts>, t0: f64, s: &SafetyFilterSettings, vetoes: &[Option<String>]) -> BatchVerdict {
    let vetoed = |i: usize| vetoes.get(i).is_some_and(Option::is_some);
    let first_veto = vetoes.iter().enumerate().find_map(|(i, v)| v.as_ref().map(|why| (i, why)));
    let eligible = |c: &CandidateCosts| !s.yaw_check_all || (c.valid && c.yaw_penalty < s.v_inf);
    let best = costs
        .iter()
        .enumerate()
        .filter(|(i, c)| eligible(c) && !vetoed(*i))
        .fold(None::<(usize, f64)>, |best, (i, c)| match best {
            Some((_, b)) if c.total >= b => best,
            _ => Some((i, c.total)),
        });
    let Some((i, _)) = best else {
        let reason = match first_veto {
            Some((i, why)) => format!("every candidate that passes the checks fails the tracking check (candidate {i}: {why})"),
            None => format!("no candidate passes the yaw-increment check |dphi| <= r_max dt = {:.4} rad", s.r_max * s.dt),
        };
        return BatchVerdict::rejected(costs, reason);
    };
    let c = &costs[i];
    let reason = if let Some(why) = &c.invalid {
        Some(format!("least-cost candidate {i} cannot be evaluated: {why}"))
    } else if c.too_fast {
        Some(format!(
            "least-cost candidate {i} moves at {:.2} m/s between two poses, faster than the speed limit {:.2} m/s",
            c.max_speed,
            s.speed_limit.unwrap_or(f64::NAN)
        ))
    } else if c.clearance <= 0.0 {
        Some(format!(
            "least-cost candidate {i} collides at pose {} (t = {:.3} s): J_safe = V_inf",
            c.clearance_step,
            t0 + c.clearance_step as f64 * s.dt
        ))
    } else if c.total >= s.v_inf {
        Some(format!("least-cost candidate {i} has J = {} >= V_inf", c.total))
    } else if c.yaw_penalty >= s.v_inf {
        Some(format!(
            "least-cost candidate {i} breaks the yaw-rate limit: |dphi| = {:.4} rad > r_max dt = {:.4} rad",
            c.max_yaw_step,
            s.r_max * s.dt
        ))
    } else {
        None
    };
    // The candidates the tracking check vetoed went first (they cost less); say so, or the
    // reason would blame the batch on a worse candidate than the ones that were tried.
    let reason = reason.map(|r| match first_veto {
        Some((k, why)) => {
            let n = vetoes.iter().filter(|v| v.is_some()).count();
            format!("the tracking check vetoed {n} candidates first (candidate {k}: {why}); then the {r}")
        }
        None => r,
    });
    match reason {
        Some(r) => BatchVerdict::rejected(costs, r),
        None => BatchVerdict::chose(costs, i),
    }
}

/// Algorithm 1: `sample_batch(k)` draws the k-th batch (`k = 0 .. n_retry`); returns the first
/// accepted candidate, or `Stop` (empty plan: the car stops) with every batch's verdict. A sampler
/// error ends the cycle with that error. Invalid settings give `Stop` without sampling. No
/// tracking check (it needs the scene: [`run_filter_verified`]).
pub fn run_filter<F, E>(
    sample_batch: F,
    t0: f64,
    obstacles: &Obstacles<'_>,
    vehicle: &Vehicle,
    settings: &SafetyFilterSettings,
) -> Result<FilterOutcome, E>
where
    F: FnMut(usize) -> Result<Vec<Vec<Pose>>, E>,
{
    run_filter_verified(sample_batch, |_: &[Pose]| Ok(()), t0, obstacles, vehicle, settings)
}

/// [`run_filter`] with a second opinion: `verify(poses)` is asked about each candidate the filter
/// would accept (when the filter is enabled and [`SafetyFilterSettings::tracking_margin`] is set);
/// `Err(why)` vetoes it and the next least-cost candidate of the batch that passes the checks is
/// tried, then the next batch. The planner passes [`tracking_check`].
pub fn run_filter_verified<F, V, E>(
    sample_batch: F,
    verify: V,
    t0: f64,
    obstacles: &Obstacles<'_>,
    vehicle: &Vehicle,
    settings: &SafetyFilterSettings,
) -> Result<FilterOutcome, E>
where
    F: FnMut(usize) -> Result<Vec<Vec<Pose>>, E>,
    V: FnMut(&[Pose]) -> Result<(), String>,
{
    run_filter_extended(sample_batch, |_: usize, _: &[Vec<Pose>]| Vec::new(), verify, t0, obstacles, vehicle, settings, None)
}

/// [`run_filter_verified`] with a second chance per batch: when batch `k` has no acceptable
/// candidate, `extend(k, batch)` may add candidates derived from it (the planner's retimings,
/// [`crate::pipeline::retime`]); the extended batch is evaluated again as one batch (the candidates the
/// tracking check vetoed stay vetoed, without being driven again) before the next batch is
/// drawn. An empty extension rejects the batch as before. The reported verdict of a rejected
/// batch is the extended batch's.
///
/// `deadline` (the server's planning budget): once it has passed, no batch is extended and no
/// further batch drawn (batch 0 is always drawn and evaluated); the cycle stops and the last
/// verdict's reason says so ("not extended" when the budget ran out before the extension of the
/// batch, "no further batch drawn" when batches were left).
#[allow(clippy::too_many_arguments)]
pub fn run_filter_extended<F, X, V, E>(
    sample_batch: F,
    extend: X,
    verify: V,
    t0: f64,
    obstacles: &Obstacles<'_>,
    vehicle: &Vehicle,
    settings: &SafetyFilterSettings,
    deadline: Option<std::time::Instant>,
) -> Result<FilterOutcome, E>
where
    F: FnMut(usize) -> Result<Vec<Vec<Pose>>, E>,
    X: FnMut(usize, &[Vec<Pose>]) -> Vec<Vec<Pose>>,
    V: FnMut(&[Pose]) -> Result<(), String>,
{
    let mut source = Closures { sample_batch, extend, verify, _e: std::marker::PhantomData };
    run_filter_with(&mut source, t0, obstacles, vehicle, settings, deadline)
}

/// Where the filter's batches come from: drawn, extended once when rejected, and a second
/// opinion on each choice (the planner's pipeline, [`crate::pipeline::runner`]).
pub trait BatchSource {
    type Error;
    /// The `k`-th batch (`k = 0 .. n_retry`).
    fn draw(&mut self, k: usize) -> Result<Vec<Vec<Pose>>, Self::Error>;
    /// The candidates to add to batch `k` (as it stands) when none of it is acceptable; empty:
    /// nothing to add.
    fn extend(&mut self, k: usize, batch: &[Vec<Pose>]) -> Vec<Vec<Pose>>;
    /// `Err(why)` vetoes the filter's choice, candidate `index` of the batch as it stands (asked
    /// only where [`Self::verifies`] and the settings have a tracking margin).
    fn verify(&mut self, index: usize, poses: &[Pose]) -> Result<(), String>;
    /// Whether it has a second opinion to give.
    fn verifies(&self) -> bool {
        true
    }
}

/// [`BatchSource`] of three closures ([`run_filter_extended`]).
struct Closures<F, X, V, E> {
    sample_batch: F,
    extend: X,
    verify: V,
    _e: std::marker::PhantomData<E>,
}

impl<F, X, V, E> BatchSource for Closures<F, X, V, E>
where
    F: FnMut(usize) -> Result<Vec<Vec<Pose>>, E>,
    X: FnMut(usize, &[Vec<Pose>]) -> Vec<Vec<Pose>>,
    V: FnMut(&[Pose]) -> Result<(), String>,
{
    type Error = E;
    fn draw(&mut self, k: usize) -> Result<Vec<Vec<Pose>>, E> {
        (self.sample_batch)(k)
    }
    fn extend(&mut self, k: usize, batch: &[Vec<Pose>]) -> Vec<Vec<Pose>> {
        (self.extend)(k, batch)
    }
    fn verify(&mut self, _index: usize, poses: &[Pose]) -> Result<(), String> {
        (self.verify)(poses)
    }
}

/// The tracking check's verdicts of one batch: `passed` the accepted candidate, `vetoes` the
/// others asked.
fn checks(n: usize, vetoes: &[Option<String>], passed: Option<usize>) -> Vec<Check> {
    (0..n)
        .map(|i| match vetoes.get(i).cloned().flatten() {
            Some(why) => Check::Vetoed(why),
            None if passed == Some(i) => Check::Passed,
            None => Check::NotAsked,
        })
        .collect()
}

/// Algorithm 1 over the batches of `source`, with a second chance per rejected batch and the
/// second opinion (see [`run_filter_extended`]); `deadline`: the planning budget's.
pub fn run_filter_with<S: BatchSource>(
    source: &mut S,
    t0: f64,
    obstacles: &Obstacles<'_>,
    vehicle: &Vehicle,
    settings: &SafetyFilterSettings,
    deadline: Option<std::time::Instant>,
) -> Result<FilterOutcome, S::Error> {
    if let Err(e) = settings.validate() {
        let v = BatchVerdict::rejected(Vec::new(), format!("invalid safety-filter settings: {e}"));
        return Ok(FilterOutcome::Stop { batches: vec![v] });
    }
    let checked = settings.enabled && settings.tracking_margin.is_some() && source.verifies();
    let spent = || deadline.is_some_and(|d| std::time::Instant::now() >= d);
    // The last verdict's reason, when the budget cut the cycle short (a batch not extended, or
    // no further batch drawn).
    let note_spent = |batches: &mut Vec<BatchVerdict>, what: &str| {
        if let Some(last) = batches.last_mut() {
            let why = last.reason.take().unwrap_or_default();
            last.reason = Some(format!("{why}; the planning budget was spent: {what}"));
        }
    };
    let mut batches: Vec<BatchVerdict> = Vec::with_capacity(settings.n_retry);
    // How long the last batch took to draw: a batch that would end after the deadline is not
    // started (its samples would be cut off before the last DDIM step and wasted).
    let mut last_draw: Option<std::time::Duration> = None;
    for k in 0..settings.n_retry {
        let left = deadline.map(|d| d.saturating_duration_since(std::time::Instant::now()));
        if k > 0 && spent() {
            note_spent(&mut batches, "no further batch drawn");
            break;
        }
        if k > 0 && left.zip(last_draw).is_some_and(|(left, took)| left < took) {
            note_spent(&mut batches, "no further batch drawn (it would end after the budget)");
            break;
        }
        let mut budget_cut = false;
        let t_draw = std::time::Instant::now();
        let mut batch = source.draw(k)?;
        last_draw = Some(t_draw.elapsed());
        let mut vetoes: Vec<Option<String>> = vec![None; batch.len()];
        let mut extended = false;
        loop {
            let mut verdict = evaluate_batch(&batch, t0, obstacles, vehicle, settings);
            if vetoes.iter().any(Option::is_some) {
                verdict = decide(verdict.costs, t0, settings, &vetoes);
            }
            while let Some(index) = verdict.chosen {
                let veto = if checked { source.verify(index, &batch[index]).err() } else { None };
                match veto {
                    None => {
                        if checked {
                            verdict.checks = checks(batch.len(), &vetoes, Some(index));
                        }
                        let poses = batch.swap_remove(index);
                        return Ok(FilterOutcome::Accepted { batch: k, index, verdict, poses, rejected: batches });
                    }
                    Some(why) => {
                        vetoes[index] = Some(why);
                        verdict = decide(verdict.costs, t0, settings, &vetoes);
                    }
                }
            }
            let more = if extended || !settings.enabled {
                Vec::new()
            } else if spent() {
                budget_cut = true;
                Vec::new()
            } else {
                source.extend(k, &batch)
            };
            extended = true;
            if more.is_empty() {
                if checked {
                    verdict.checks = checks(batch.len(), &vetoes, None);
                }
                batches.push(verdict);
                break;
            }
            batch.extend(more);
            vetoes.resize(batch.len(), None);
        }
        if budget_cut {
            let what = if k + 1 < settings.n_retry { "not extended, no further batch drawn" } else { "not extended" };
            note_spent(&mut batches, what);
            break;
        }
    }
    Ok(FilterOutcome::Stop { batches })
}

/// The tracking check of one candidate (see the module docs): `poses` (pose `j` at scene time
/// `t0 + j dt`) as a timed trajectory, driven by `rstp_onboard`'s pure pursuit in the simulated car
/// from rest at its first pose, against `scene`'s map and moving boxes (shifted so that the run's
/// time 0 is scene time `t0`). `Err` says why it fails: a collision, a clearance below `margin`
/// (below the start's own clearance, for a car that stands closer than `margin` to an obstacle),
/// a run that ends off the goal, or a trajectory the car cannot start.
pub fn tracking_check(scene: &Scene, t0: f64, poses: &[Pose], dt: f64, margin: f64) -> Result<(), String> {
    TrackingCheck::clean(margin).run(scene, t0, poses, dt)
}

/// What the tracking check asks of a candidate ([`SafetyFilterSettings::tracking`]): the clean run
/// keeps `margin` and ends on the goal ([`tracking_check`]), then `noisy_runs` more runs with
/// localization noise `noise` (seeds [`TRACKING_NOISE_SEED_BASE`] + 1 ..= runs, and on to
/// [`CLOSE_RUNS_FACTOR`] times as many where one of them comes closer than [`CLOSE_RUN_M`]) must
/// each be free of collisions. Asking the noisy
/// runs for the margin too refused 7 more of 54 starts of the development family for 3 fewer
/// collisions (2026-12-23).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackingCheck {
    pub margin: f64,
    pub noise: f64,
    pub noisy_runs: usize,
    /// The noisy runs keep the margin too. The planner asks it of the route's candidates
    /// ([`super::route`]): they follow Hybrid A*'s way, at its own 0.03 m margin where the route's
    /// closes every gap, and candidates that kept the clean margin and whose noisy runs were free
    /// of collisions there still collided in the evaluation's own noisy runs: under serve's budget
    /// 2 of 54 dev starts and 1 of 186 held-out starts (2026-12-24, 114def5; docs/results-history.md).
    pub noisy_margin: bool,
}

impl SafetyFilterSettings {
    /// The tracking check these settings ask for; `None` without a tracking margin.
    pub fn tracking(&self) -> Option<TrackingCheck> {
        self.tracking_margin.map(|margin| TrackingCheck { margin, noise: self.tracking_noise, noisy_runs: self.tracking_noisy_runs, noisy_margin: false })
    }

    /// The tracking check of a trajectory the fallbacks put together, which is always driven:
    /// [`SafetyFilterSettings::tracking`], or at margin 0 without a tracking margin.
    pub fn tracking_or_unmargined(&self) -> TrackingCheck {
        self.tracking().unwrap_or(TrackingCheck { margin: 0.0, noise: self.tracking_noise, noisy_runs: self.tracking_noisy_runs, noisy_margin: false })
    }
}

impl TrackingCheck {
    /// The clean run alone, at `margin`.
    pub fn clean(margin: f64) -> Self {
        Self { margin, noise: 0.0, noisy_runs: 0, noisy_margin: false }
    }

    /// Drives the candidate `poses` (pose `j` at scene time `t0 + j dt`); `Err` says why it is vetoed.
    pub fn run(&self, scene: &Scene, t0: f64, poses: &[Pose], dt: f64) -> Result<(), String> {
        use rstp_onboard::track::{run_tracking, TrackOptions};
        let (margin, noise, runs) = (self.margin, self.noise, self.noisy_runs);
        let traj = to_trajectory(poses, dt).map_err(|e| format!("not a trajectory: {e}"))?;
        let mut shifted = scene.clone();
        for b in &mut shifted.obstacles {
            b.t_start -= t0;
            b.t_end -= t0;
        }
        // Clearances above the margin do not change the verdict, so the simulated car measures them
        // only up to just above it (a small cap culls almost every map polygon per tick).
        let opts = check_run_options(margin + 0.05);
        let r = run_tracking(&shifted, &traj, &opts).map_err(|e| format!("the car cannot track it: {e}"))?;
        if let Some(c) = r.collision {
            return Err(format!("the car's pure pursuit collides at t = {:.2} s at ({:.2}, {:.2})", c.t, c.x, c.y));
        }
        // A car that stands closer than the margin already cannot keep it: it may not come closer
        // than it stands (the start is part of the run, so the run's minimum never exceeds it).
        let required = margin.min(r.start_clearance_m);
        // Why a run that comes `min` from an obstacle is vetoed, if it comes closer than that.
        let too_close = |min: f64| {
            (min < required).then(|| {
                let why = if required < margin {
                    format!("the car stands {:.3} m from an obstacle and comes closer", r.start_clearance_m)
                } else {
                    format!("margin {margin} m")
                };
                format!("it comes {min:.3} m from an obstacle ({why})")
            })
        };
        if let Some(why) = too_close(r.min_clearance_m) {
            return Err(format!("tracked by the car's pure pursuit {why}"));
        }
        // Every candidate ends on the goal (it is inpainted): a run that ends elsewhere, or off the
        // goal's heading, would leave the car short of it and the next request from about the same
        // pose (a sample that turns on the spot next to the goal is driven as standing still).
        if !r.reached_goal {
            return Err(format!(
                "tracked by the car's pure pursuit it ends {:.2} m and {:.0} deg from the goal (tolerances {} m, {} deg)",
                r.goal_distance_m, r.goal_yaw_error_deg, opts.goal_tolerance_m, opts.goal_yaw_tolerance_deg
            ));
        }
        if noise > 0.0 {
            // Where a run comes close, the runs go on: close passes are where the car's runs split
            // (a cusp taken a little late), and the runs that collide may be a few in ten.
            // The runs are driven as many at a time as there are threads (the verdict, the first
            // vetoed run's, does not depend on how many).
            use rayon::prelude::*;
            let drive = |run: u64| {
                let seed = TRACKING_NOISE_SEED_BASE.wrapping_add(run);
                let sim = rstp_onboard::sim::SimConfig { noise: rstp_onboard::sim::NoiseConfig { sigma_xy: noise, sigma_yaw: noise }, seed, ..opts.sim };
                run_tracking(&shifted, &traj, &TrackOptions { sim, ..opts })
            };
            let at_once = rayon::current_num_threads().max(1) as u64;
            let mut all = runs as u64;
            let mut done = 0u64;
            while done < all {
                let first = done + 1;
                done = all.min(done + at_once);
                for (run, rn) in (first..=done).into_par_iter().map(|run| (run, drive(run))).collect::<Vec<_>>() {
                    let rn = rn.map_err(|e| format!("the car cannot track it: {e}"))?;
                    if let Some(c) = rn.collision {
                        return Err(format!("the car's pure pursuit under {noise} localization noise (run {run}) collides at t = {:.2} s at ({:.2}, {:.2})", c.t, c.x, c.y));
                    }
                    if let Some(why) = too_close(rn.min_clearance_m).filter(|_| self.noisy_margin) {
                        return Err(format!("tracked by the car's pure pursuit under {noise} localization noise (run {run}) {why}"));
                    }
                    if rn.min_clearance_m < CLOSE_RUN_M {
                        all = (runs * CLOSE_RUNS_FACTOR) as u64;
                    }
                }
            }
        }
        Ok(())
    }
}

/// How the tracking check drives a candidate, and the tracking compensation
/// (`crate::pipeline::compensate`) with it: only the run matters, not the goal test, and 3 s past
/// the plan's end let the car settle; the cross-track error is not measured, and clearances only up
/// to `clearance_cap` (m).
pub fn check_run_options(clearance_cap: f64) -> rstp_onboard::track::TrackOptions {
    let defaults = rstp_onboard::track::TrackOptions::default();
    rstp_onboard::track::TrackOptions {
        timeout_margin_s: 3.0,
        measure_tracking_error: false,
        sim: rstp_onboard::sim::SimConfig { clearance_cap, ..defaults.sim },
        ..defaults
    }
}

/// The chosen pose sequence as a timed trajectory (times `j dt` from the plan's start): headings
/// unwrapped, signed speed = displacement to the next pose projected on the heading over `dt`
/// (negative in reverse), 0 at the last pose (see `Trajectory::from_states`).
pub fn to_trajectory(poses: &[Pose], dt: f64) -> Result<Trajectory, TrajectoryError> {
    let x: Vec<f64> = poses.iter().map(|p| p.x).collect();
    let y: Vec<f64> = poses.iter().map(|p| p.y).collect();
    let cos: Vec<f64> = poses.iter().map(|p| p.yaw.cos()).collect();
    let sin: Vec<f64> = poses.iter().map(|p| p.yaw.sin()).collect();
    let t = Trajectory::from_states(&x, &y, &cos, &sin, dt);
    t.validate()?;
    Ok(t)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rstp_proto::geometry::StaticWorld;

    /// The largest yaw increment of each demonstration in `data/demos/*/demos.npz` (cos/sin states,
    /// float16 as stored), over its `length` valid states.
    fn demo_max_yaw_steps(set: &str) -> Vec<f64> {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("../data/demos/{set}/demos.npz"));
        let mut r = crate::data::npz::NpzReader::open(&path).unwrap();
        let (shape, tau) = r.read("tau").unwrap();
        let (_, len) = r.read("length").unwrap();
        let (n, l) = (shape[0] as usize, shape[2] as usize);
        (0..n)
            .map(|i| {
                let yaw = |j: usize| tau[(i * 4 + 3) * l + j].atan2(tau[(i * 4 + 2) * l + j]);
                (1..(len[i] as usize).min(l)).map(|j| wrap_step(yaw(j) - yaw(j - 1)).abs()).fold(0.0, f64::max)
            })
            .collect()
    }

    #[test]
    fn the_planners_yaw_bound_accepts_every_demonstration_and_the_papers_does_not() {
        let v = Vehicle::f1tenth();
        let (paper, rstp) = (SafetyFilterSettings::paper(&v), SafetyFilterSettings::rstp(&v));
        // The static demonstrations (SS, StM's data). The dynamic ones dodge their box at up to the
        // car's top speed, 2.5 m/s (0.33 rad per step), and are not bounded by either.
        let set = "static";
        let steps = demo_max_yaw_steps(set);
        assert!(steps.len() > 1000, "{set}: {} demonstrations", steps.len());
        let worst = steps.iter().copied().fold(0.0, f64::max);
        assert!(worst <= rstp.r_max * rstp.dt, "{set}: a demonstration turns {worst} rad > {}", rstp.r_max * rstp.dt);
        let over_paper = steps.iter().filter(|&&d| d > paper.r_max * paper.dt).count();
        assert!(over_paper * 10 > steps.len(), "{set}: {over_paper} of {} above the paper's bound", steps.len());
        // Still the car's full lock, at a speed inside its range.
        assert!(rstp.r_max > paper.r_max && rstp.r_max < v.max_yaw_rate(1.2));
    }
    use rstp_proto::map::StaticMap;
    use rstp_proto::MovingBox;
    use std::f64::consts::{FRAC_PI_2, FRAC_PI_4, PI};

    /// Footprint 1 m x 0.5 m, x in [-0.25, 0.75] and y in [-0.25, 0.25] about the rear axle at yaw 0;
    /// wheelbase 0.5 m.
    fn car() -> Vehicle {
        Vehicle { wheelbase: 0.5, front_overhang: 0.25, rear_overhang: 0.25, width: 0.5, ..Vehicle::f1tenth() }
    }

    /// Settings with r_max = 1.5 rad/s (0.15 rad per step), the rest as the paper's (so without our
    /// speed check; it has its own test).
    fn settings() -> SafetyFilterSettings {
        SafetyFilterSettings { r_max: 1.5, speed_limit: None, ..SafetyFilterSettings::paper(&car()) }
    }

    fn line(xs: &[f64]) -> Vec<Pose> {
        xs.iter().map(|&x| Pose::new(x, 0.0, 0.0)).collect()
    }

    /// Left arc: 4 poses, heading +0.1 rad per step, on a circle whose chords are exactly 0.1 m.
    fn arc() -> Vec<Pose> {
        let dth: f64 = 0.1;
        let r = 0.05 / (dth / 2.0).sin();
        (0..4).map(|j| j as f64 * dth).map(|th| Pose::new(r * th.sin(), r * (1.0 - th.cos()), th)).collect()
    }

    /// A wall whose face is the line x = 1.25.
    fn wall() -> StaticWorld {
        let m = StaticMap { polygons: vec![vec![[1.25, -5.0], [2.25, -5.0], [2.25, 5.0], [1.25, 5.0]]] };
        StaticWorld::new(&m).unwrap()
    }

    fn empty() -> StaticWorld {
        StaticWorld::new(&StaticMap::default()).unwrap()
    }

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-9
    }

    /// P: 1 m/s straight. Q: decelerates 1 -> 0.5 m/s. B: accelerates 1, 2, 3 m/s into the wall.
    /// C: the left arc at 1 m/s, 1 rad/s.
    fn hand_batch() -> Vec<Vec<Pose>> {
        vec![line(&[0.0, 0.1, 0.2, 0.3]), line(&[0.0, 0.1, 0.15, 0.2]), line(&[0.0, 0.1, 0.3, 0.6]), arc()]
    }

    #[test]
    fn costs_match_the_hand_computation() {
        let w = wall();
        let obs = Obstacles::new(&w, &[]);
        let s = settings();
        let v = evaluate_batch(&hand_batch(), 0.0, &obs, &car(), &s);
        let c = &v.costs;
        assert_eq!(c.len(), 4);
        // Lengths 0.3, 0.2, 0.6, 0.3 -> normalised over [0.2, 0.6].
        for (k, (l, ln)) in [(0.3, 0.25), (0.2, 0.0), (0.6, 1.0), (0.3, 0.25)].into_iter().enumerate() {
            assert!(close(c[k].path_length, l), "L_{k} = {}", c[k].path_length);
            assert!(close(c[k].length_n, ln), "L~_{k} = {}", c[k].length_n);
        }
        // Accelerations: P 0; Q (0.5 - 1)/0.1 = -5 then 0 -> 25; B 10, 10 -> 200; C 0.
        for (k, (a, an)) in [(0.0, 0.0), (25.0, 0.125), (200.0, 1.0), (0.0, 0.0)].into_iter().enumerate() {
            assert!(close(c[k].accel_sq, a), "a_{k} = {}", c[k].accel_sq);
            assert!(close(c[k].accel_n, an), "a~_{k} = {}", c[k].accel_n);
        }
        // Steering: C has r = 1 rad/s at v = 1 m/s: delta = atan(l_w r / v) = atan(0.5), 3 steps.
        let d = 0.5f64.atan();
        assert!(close(c[3].steer_sq, 3.0 * d * d), "{}", c[3].steer_sq);
        for ck in &c[..3] {
            assert_eq!(ck.steer_sq, 0.0);
            assert_eq!(ck.steer_n, 0.0);
        }
        assert!(close(c[3].steer_n, 1.0));
        assert!(close(c[3].max_yaw_step, 0.1));
        // Clearance: wall face at 1.25, front bumper 0.75 ahead of the axle.
        assert!(close(c[0].clearance, 1.25 - 1.05) && c[0].clearance_step == 3);
        assert!(close(c[1].clearance, 1.25 - 0.95));
        assert_eq!(c[2].clearance, 0.0); // bumper at 1.35 at the last pose: overlaps
        assert_eq!(c[2].clearance_step, 3);
        // C: the front-right corner (0.75, -0.25) leads in x: x + 0.75 cos th + 0.25 sin th at pose 3.
        let p = arc()[3];
        let cx = p.x + 0.75 * p.yaw.cos() + 0.25 * p.yaw.sin();
        assert!(close(c[3].clearance, 1.25 - cx), "{} vs {}", c[3].clearance, 1.25 - cx);
        // J_safe and J.
        let js = |rho: f64| 1.0 / (rho + 0.01);
        assert!(close(c[0].j_safe, js(0.2)));
        assert_eq!(c[2].j_safe, 1e6);
        let expect = [
            0.25 + js(0.2),
            0.125 + js(0.3),
            1.0 + 1.0 + 1e6,
            0.25 + 1.0 + js(1.25 - cx),
        ];
        for k in 0..4 {
            assert!(close(c[k].total, expect[k]), "J_{k} = {} vs {}", c[k].total, expect[k]);
            assert_eq!(c[k].yaw_penalty, 0.0);
        }
        // The paper's cost picks Q (3.35 against 5.01, 7.0, 1e6).
        assert_eq!(v.chosen, Some(1));
        assert_eq!(v.reason, None);

        // Weights favouring smooth speed over clearance flip the choice to P:
        // P 0.25 + 0.1 / 0.21 = 0.726, Q 10 * 0.125 + 0.1 / 0.31 = 1.573.
        let s2 = SafetyFilterSettings { weights: [1.0, 10.0, 1.0, 0.1], ..s };
        let v2 = evaluate_batch(&hand_batch(), 0.0, &obs, &car(), &s2);
        assert!(close(v2.costs[0].total, 0.25 + 0.1 * js(0.2)));
        assert!(close(v2.costs[1].total, 1.25 + 0.1 * js(0.3)));
        assert_eq!(v2.chosen, Some(0));
    }

    #[test]
    fn equal_metrics_normalise_to_zero() {
        let w = empty();
        let obs = Obstacles::new(&w, &[]);
        let b = vec![line(&[0.0, 0.1, 0.2]), line(&[0.0, -0.1, -0.2])];
        let v = evaluate_batch(&b, 0.0, &obs, &car(), &settings());
        for c in &v.costs {
            assert_eq!((c.length_n, c.accel_n, c.steer_n), (0.0, 0.0, 0.0));
            assert_eq!(c.clearance, 1.0); // empty map: the cap
            assert!(close(c.total, 1.0 / 1.01));
        }
        assert_eq!(v.chosen, Some(0)); // ties: the first
    }

    #[test]
    fn steering_guard_at_rest_and_on_the_spot() {
        let s = settings();
        // Standing still: v = 0, r = 0 -> delta = 0, no NaN.
        let r = raw_metrics(&[Pose::new(1.0, 1.0, 0.3); 3], &car(), &s).unwrap();
        assert_eq!((r.path_length, r.accel_sq, r.steer_sq), (0.0, 0.0, 0.0));
        // Turning on the spot (v = 0, r = 1 rad/s > rest_yaw_rate): delta = pi/2, twice.
        let spot = [Pose::new(0.0, 0.0, 0.0), Pose::new(0.0, 0.0, 0.1), Pose::new(0.0, 0.0, 0.2)];
        let r = raw_metrics(&spot, &car(), &s).unwrap();
        assert!(close(r.steer_sq, 2.0 * FRAC_PI_2 * FRAC_PI_2), "{}", r.steer_sq);
        // Tiny jitter below both thresholds counts as rest.
        let jitter = [Pose::new(0.0, 0.0, 0.0), Pose::new(0.001, 0.0, 0.002)];
        assert_eq!(raw_metrics(&jitter, &car(), &s).unwrap().steer_sq, 0.0);
        // Right turn: negative steering, same magnitude; reversing: same as forward (v is a speed).
        let right: Vec<Pose> = arc().iter().map(|p| Pose::new(p.x, -p.y, -p.yaw)).collect();
        let d = 0.5f64.atan();
        assert!(close(raw_metrics(&right, &car(), &s).unwrap().steer_sq, 3.0 * d * d));
        let back: Vec<Pose> = arc().iter().map(|p| Pose::new(-p.x, p.y, -p.yaw)).collect();
        assert!(close(raw_metrics(&back, &car(), &s).unwrap().steer_sq, 3.0 * d * d));
        // r = 2 rad/s at v = 1 m/s: atan(0.5 * 2 / 1) = pi/4.
        let kink = [Pose::new(0.0, 0.0, 0.0), Pose::new(0.1, 0.0, 0.2)];
        assert!(close(raw_metrics(&kink, &car(), &s).unwrap().steer_sq, FRAC_PI_4 * FRAC_PI_4));
    }

    /// A 0.2 m box driving in -y at 5 m/s along x = 0.6 that crosses y = 0 at t = 2.3 s.
    fn crossing_box() -> MovingBox {
        MovingBox { length: 0.2, width: 0.2, x: 0.6, y: 11.5, yaw: -FRAC_PI_2, speed: 5.0, t_start: 0.0, t_end: 100.0 }
    }

    #[test]
    fn collision_with_a_moving_box_is_indexed_by_time() {
        let w = empty();
        let boxes = [crossing_box()];
        let obs = Obstacles::new(&w, &boxes);
        // K drives forward: at pose 3 (t = t0 + 0.3) its footprint spans x in [0.05, 1.05] and meets
        // the box there; at poses 2 and 4 the box is 0.5 m off the axis (0.15 m gap).
        // K2 reverses: at pose 3 its bumper is at x = 0.45, 0.05 m short of the box.
        let k: Vec<Pose> = line(&[0.0, 0.1, 0.2, 0.3, 0.4, 0.5]);
        let k2: Vec<Pose> = line(&[0.0, -0.1, -0.2, -0.3, -0.4, -0.5]);
        let b = vec![k, k2];
        let s = settings();
        let v = evaluate_batch(&b, 2.0, &obs, &car(), &s);
        assert_eq!(v.costs[0].clearance, 0.0);
        assert_eq!(v.costs[0].clearance_step, 3);
        assert_eq!(v.costs[0].j_safe, 1e6);
        assert!(v.costs[0].total >= 1e6);
        assert!(close(v.costs[1].clearance, 0.05), "{}", v.costs[1].clearance);
        assert_eq!(v.costs[1].clearance_step, 3);
        assert_eq!(v.chosen, Some(1));
        // The box passes y = 0 only at t = 2.3: starting at t0 = 0 nothing is near, both are capped
        // and the tie goes to K.
        let v0 = evaluate_batch(&b, 0.0, &obs, &car(), &s);
        assert_eq!(v0.costs[0].clearance, 1.0);
        assert_eq!(v0.chosen, Some(0));
        // Starting at t0 = 2.1 K meets the box at pose 2 (x = 0.2, footprint up to 0.95).
        let v1 = evaluate_batch(&b, 2.1, &obs, &car(), &s);
        assert_eq!((v1.costs[0].clearance, v1.costs[0].clearance_step), (0.0, 2));
        // Alone, the colliding candidate fails the batch even though it is the argmin.
        let alone = evaluate_batch(&b[..1], 2.0, &obs, &car(), &s);
        assert_eq!(alone.chosen, None);
        assert!(alone.reason.as_deref().unwrap_or("").contains("collides at pose 3"), "{:?}", alone.reason);
    }

    #[test]
    fn a_candidate_faster_than_the_car_counts_as_colliding() {
        // Free space. A: 1 m/s straight (0.1 m per step). J: the same, but one 0.5 m step (5 m/s),
        // which a wall between two poses could hide. With the
        // speed check on it is rejected (clearance 0), A is chosen; without it (the paper) both are
        // collision-free and the argmin decides.
        let w = empty();
        let obs = Obstacles::new(&w, &[]);
        let a = line(&[0.0, 0.1, 0.2, 0.3]);
        let j = line(&[0.0, 0.5, 0.6, 0.7]);
        let on = SafetyFilterSettings { speed_limit: Some(2.5), ..settings() };
        let v = evaluate_batch(&[j.clone(), a.clone()], 0.0, &obs, &car(), &on);
        assert!(v.costs[0].too_fast && v.costs[0].clearance == 0.0 && close(v.costs[0].max_speed, 5.0));
        assert!(!v.costs[1].too_fast && v.costs[1].clearance > 0.0);
        assert_eq!(v.chosen, Some(1));
        // Alone, J is rejected with a reason that names the speed.
        let v = evaluate_batch(std::slice::from_ref(&j), 0.0, &obs, &car(), &on);
        assert_eq!(v.chosen, None);
        assert!(v.reason.unwrap().contains("speed limit"));
        // The paper's filter has no such check.
        let v = evaluate_batch(&[j], 0.0, &obs, &car(), &settings());
        assert_eq!(v.chosen, Some(0));
        // A limit must be positive.
        assert!(SafetyFilterSettings { speed_limit: Some(0.0), ..settings() }.validate().is_err());
        assert_eq!(SafetyFilterSettings::paper(&Vehicle::f1tenth()).speed_limit, Some(2.5));
    }

    #[test]
    fn small_safety_weight_cannot_let_a_collision_through() {
        // w4 = 0.1: J of the colliding candidate is 1e5 < V_inf, yet it is rejected.
        let w = wall();
        let obs = Obstacles::new(&w, &[]);
        let s = SafetyFilterSettings { weights: [0.0, 0.0, 0.0, 0.1], ..settings() };
        let v = evaluate_batch(&[line(&[0.0, 0.3, 0.6])], 0.0, &obs, &car(), &s);
        assert!(v.costs[0].total < 1e6);
        assert_eq!(v.chosen, None);
    }

    /// Y: straight at 1 m/s with one heading jump of 0.2 rad (> 0.15 = r_max dt), steering
    /// atan(0.5 * 2) = pi/4 once: cheaper than the arc's 3 atan(0.5)^2 = 0.645 > pi^2/16 = 0.617.
    /// The third candidate (long, accelerating, straight) spreads the ranges, so that the
    /// rounding-level differences of Y's and the arc's lengths do not decide the normalisation:
    /// J_Y = 0.617 / 0.645 + 1 / 1.01 = 1.947, J_arc = 1 + 1 / 1.01 = 1.990, J_3 = 2 + 1 / 1.01.
    fn yaw_batch() -> Vec<Vec<Pose>> {
        let y = vec![Pose::new(0.0, 0.0, 0.0), Pose::new(0.1, 0.0, 0.0), Pose::new(0.2, 0.0, 0.2), Pose::new(0.3, 0.0, 0.2)];
        vec![y, arc(), line(&[0.0, 0.1, 0.3, 0.6])]
    }

    #[test]
    fn yaw_rate_violation_rejects_the_batch_when_it_is_the_argmin() {
        let w = empty();
        let obs = Obstacles::new(&w, &[]);
        let s = settings();
        let v = evaluate_batch(&yaw_batch(), 0.0, &obs, &car(), &s);
        assert!(close(v.costs[0].steer_sq, FRAC_PI_4 * FRAC_PI_4));
        assert_eq!(v.costs[0].yaw_penalty, 1e6);
        assert_eq!(v.costs[1].yaw_penalty, 0.0);
        let d = 0.5f64.atan();
        let steer_n = FRAC_PI_4 * FRAC_PI_4 / (3.0 * d * d);
        assert!((v.costs[0].total - (steer_n + 1.0 / 1.01)).abs() < 1e-9, "{}", v.costs[0].total);
        assert!((v.costs[1].total - (1.0 + 1.0 / 1.01)).abs() < 1e-9, "{}", v.costs[1].total);
        assert_eq!(v.chosen, None, "Algorithm 1 checks phi of i* only");
        assert!(v.reason.as_deref().unwrap_or("").contains("yaw-rate limit"), "{:?}", v.reason);
        // The variant: argmin among the candidates that pass.
        let all = SafetyFilterSettings { yaw_check_all: true, ..s.clone() };
        assert_eq!(evaluate_batch(&yaw_batch(), 0.0, &obs, &car(), &all).chosen, Some(1));
        // A generous r_max (3 rad/s: 0.3 rad per step) accepts Y.
        let loose = SafetyFilterSettings { r_max: 3.0, ..s.clone() };
        assert_eq!(evaluate_batch(&yaw_batch(), 0.0, &obs, &car(), &loose).chosen, Some(0));
        // A heading crossing +-pi (3.1 -> -3.1) is a 0.083 rad step, not 6.2 rad.
        let across: Vec<Pose> = [3.1, -3.1, -3.0].iter().enumerate().map(|(j, &h)| Pose::new(-0.1 * j as f64, 0.0, h)).collect();
        let v = evaluate_batch(&[across], 0.0, &obs, &car(), &s);
        assert!(close(v.costs[0].max_yaw_step, 0.1), "{}", v.costs[0].max_yaw_step);
        assert_eq!(v.chosen, Some(0));
        // Only the violating candidate and the variant on: no candidate passes.
        let v = evaluate_batch(&yaw_batch()[..1], 0.0, &obs, &car(), &all);
        assert_eq!(v.chosen, None);
        assert!(v.reason.as_deref().unwrap_or("").contains("no candidate passes"));
    }

    #[test]
    fn retries_then_stop_or_accept_from_the_second_batch() {
        let w = wall();
        let obs = Obstacles::new(&w, &[]);
        let s = settings();
        let bad = || vec![line(&[0.0, 0.3, 0.6]), line(&[0.0, 0.4, 0.8])]; // both hit the wall
        let mut calls = Vec::new();
        let out = run_filter(
            |k| {
                calls.push(k);
                Ok::<_, String>(bad())
            },
            0.0,
            &obs,
            &car(),
            &s,
        )
        .unwrap();
        assert_eq!(calls, (0..DEFAULT_N_RETRY).collect::<Vec<_>>());
        match out {
            FilterOutcome::Stop { batches } => {
                assert_eq!(batches.len(), DEFAULT_N_RETRY);
                assert!(batches.iter().all(|b| b.chosen.is_none() && b.reason.is_some() && b.costs.len() == 2));
            }
            other => panic!("expected Stop, got {other:?}"),
        }
        // Batch 1 (the second) holds a good candidate at index 1.
        let mut calls = 0;
        let good = line(&[0.0, 0.1, 0.2]);
        let out = run_filter(
            |k| {
                calls += 1;
                Ok::<_, String>(if k == 0 { bad() } else { vec![bad()[0].clone(), good.clone()] })
            },
            0.0,
            &obs,
            &car(),
            &s,
        )
        .unwrap();
        assert_eq!(calls, 2);
        match out {
            FilterOutcome::Accepted { batch, index, verdict, poses, .. } => {
                assert_eq!((batch, index), (1, 1));
                assert_eq!(verdict.chosen, Some(1));
                assert_eq!(poses, good);
            }
            other => panic!("expected Accepted, got {other:?}"),
        }
        // A sampler error ends the cycle with that error.
        let err = run_filter(|_| Err::<Vec<Vec<Pose>>, _>("no model"), 0.0, &obs, &car(), &s);
        assert_eq!(err, Err("no model"));
        // n_retry = 1: one call only.
        let one = SafetyFilterSettings { n_retry: 1, ..s };
        let mut calls = 0;
        let out = run_filter(
            |_| {
                calls += 1;
                Ok::<_, String>(bad())
            },
            0.0,
            &obs,
            &car(),
            &one,
        )
        .unwrap();
        assert_eq!(calls, 1);
        assert!(matches!(out, FilterOutcome::Stop { ref batches } if batches.len() == 1));
    }

    #[test]
    fn disabled_filter_takes_the_first_candidate() {
        let w = wall();
        let obs = Obstacles::new(&w, &[]);
        let s = SafetyFilterSettings { enabled: false, ..settings() };
        // The first candidate collides with the wall and is the costliest; RSTP-NSF takes it anyway.
        let b = vec![line(&[0.0, 0.3, 0.6]), line(&[0.0, 0.1, 0.2])];
        let v = evaluate_batch(&b, 0.0, &obs, &car(), &s);
        assert_eq!(v.chosen, Some(0));
        assert!(v.costs.is_empty());
        let out = run_filter(|_| Ok::<_, String>(b.clone()), 0.0, &obs, &car(), &s).unwrap();
        assert!(matches!(out, FilterOutcome::Accepted { batch: 0, index: 0, .. }));
        // ... but not a NaN plan, nor an empty batch.
        let nan = vec![vec![Pose::new(0.0, 0.0, 0.0), Pose::new(f64::NAN, 0.0, 0.0)]];
        assert_eq!(evaluate_batch(&nan, 0.0, &obs, &car(), &s).chosen, None);
        assert_eq!(evaluate_batch(&[], 0.0, &obs, &car(), &s).chosen, None);
    }

    #[test]
    fn nan_candidates_are_infeasible_not_a_panic() {
        let w = wall();
        let obs = Obstacles::new(&w, &[]);
        let s = settings();
        // A copy of the best candidate (Q) with a NaN pose, put first.
        let mut q_nan = hand_batch()[1].clone();
        q_nan[2].y = f64::NAN;
        let mut b = vec![q_nan];
        b.extend(hand_batch());
        let v = evaluate_batch(&b, 0.0, &obs, &car(), &s);
        assert!(!v.costs[0].valid);
        assert_eq!(v.costs[0].total, f64::INFINITY);
        assert_eq!(v.costs[0].clearance, 0.0);
        assert_eq!(v.chosen, Some(2)); // Q, now at index 2
        // The other candidates' numbers are those of the batch without it.
        let clean = evaluate_batch(&hand_batch(), 0.0, &obs, &car(), &s);
        assert_eq!(&v.costs[1..], &clean.costs[..]);
        // Only invalid candidates (NaN yaw, infinite x, a single pose): the batch fails.
        let bad = vec![
            vec![Pose::new(0.0, 0.0, f64::NAN), Pose::new(0.1, 0.0, 0.0)],
            vec![Pose::new(0.0, 0.0, 0.0), Pose::new(f64::INFINITY, 0.0, 0.0)],
            vec![Pose::new(0.0, 0.0, 0.0)],
            vec![Pose::new(-1e308, 0.0, 0.0), Pose::new(1e308, 0.0, 0.0)],
        ];
        let v = evaluate_batch(&bad, 0.0, &obs, &car(), &s);
        assert_eq!(v.chosen, None);
        assert!(v.costs.iter().all(|c| !c.valid && c.invalid.is_some()));
        assert!(v.reason.as_deref().unwrap_or("").contains("cannot be evaluated"));
        // JSON of a verdict with NaN fields works (NaN -> null).
        let json = serde_json::to_string(&v).unwrap();
        assert!(json.contains("\"path_length\":null"));
    }

    #[test]
    fn wrap_step_agrees_with_wrap_angle() {
        for k in -2000..=2000 {
            let a = k as f64 * 0.01;
            assert!((wrap_step(a) - wrap_angle(a)).abs() < 1e-12, "{a}");
            let w = wrap_step(a);
            assert!(w > -PI && w <= PI);
        }
        assert_eq!(wrap_step(PI), PI);
        assert!((wrap_step(-PI) - PI).abs() < 1e-12);
        assert!((wrap_step(3.0 * PI) - PI).abs() < 1e-12);
    }

    #[test]
    fn paper_settings_and_validation() {
        let f1 = Vehicle::f1tenth();
        let s = SafetyFilterSettings::paper(&f1);
        assert!(s.validate().is_ok());
        assert_eq!(s.weights, [1.0; 4]);
        assert_eq!((s.eps_s, s.v_inf, s.n_retry, s.clearance_cap, s.dt), (0.01, 1e6, 5, 1.0, 0.1));
        assert!((s.r_max - 1.1 * 0.4f64.tan() / 0.319).abs() < 1e-12);
        assert!((s.r_max - 1.4578).abs() < 1e-3);
        assert!(!s.yaw_check_all && s.enabled);
        assert_eq!(s.rest_speed, 0.05);
        let bad = [
            SafetyFilterSettings { eps_s: 0.0, ..s.clone() },
            SafetyFilterSettings { n_retry: 0, ..s.clone() },
            SafetyFilterSettings { weights: [1.0, -1.0, 1.0, 1.0], ..s.clone() },
            SafetyFilterSettings { dt: f64::NAN, ..s.clone() },
            SafetyFilterSettings { v_inf: 50.0, ..s.clone() }, // below 3 + 1 / 0.01
            SafetyFilterSettings { rest_speed: -1.0, ..s.clone() },
        ];
        for b in &bad {
            assert!(b.validate().is_err(), "{b:?}");
        }
        // Invalid settings: the batch is rejected and nothing is sampled.
        let w = empty();
        let obs = Obstacles::new(&w, &[]);
        let v = evaluate_batch(&[line(&[0.0, 0.1])], 0.0, &obs, &f1, &bad[0]);
        assert!(v.chosen.is_none() && v.reason.as_deref().unwrap_or("").contains("eps_s"));
        let mut calls = 0;
        let out = run_filter(
            |_| {
                calls += 1;
                Ok::<_, String>(vec![line(&[0.0, 0.1])])
            },
            0.0,
            &obs,
            &f1,
            &bad[1],
        )
        .unwrap();
        assert_eq!(calls, 0);
        assert!(matches!(out, FilterOutcome::Stop { .. }));
    }

    #[test]
    fn chosen_poses_become_a_signed_trajectory() {
        // Facing +x, moving to -x: reverse, -1 m/s; heading across pi is unwrapped.
        let poses = vec![Pose::new(0.0, 0.0, 0.0), Pose::new(-0.1, 0.0, 0.0), Pose::new(-0.2, 0.0, 0.0)];
        let t = to_trajectory(&poses, 0.1).unwrap();
        assert_eq!(t.len(), 3);
        assert!(close(t.points[0].v, -1.0) && close(t.points[1].v, -1.0));
        assert_eq!(t.points[2].v, 0.0);
        assert!(close(t.points[2].t, 0.2));
        let turn = vec![Pose::new(0.0, 0.0, 3.1), Pose::new(-0.1, 0.0, -3.1)];
        let t = to_trajectory(&turn, 0.1).unwrap();
        assert!(close(t.points[1].yaw, 2.0 * PI - 3.1));
        assert!(t.points[0].v > 0.0); // facing about -x, moving to -x: forward
        assert!(to_trajectory(&poses[..1], 0.1).is_err());
        assert!(to_trajectory(&[Pose::new(f64::NAN, 0.0, 0.0), Pose::new(0.0, 0.0, 0.0)], 0.1).is_err());
    }

    #[test]
    fn a_vetoed_candidate_gives_way_to_the_next_least_cost_one_then_to_the_next_batch() {
        let w = empty();
        let obs = Obstacles::new(&w, &[]);
        let s = SafetyFilterSettings { tracking_margin: Some(0.0), yaw_check_all: true, ..settings() };
        // The arc (cheapest passing the yaw check) is vetoed: the straight line is taken instead.
        let batch = yaw_batch();
        let not_the_arc = |p: &[Pose]| if p == arc().as_slice() { Err("cuts the corner".to_string()) } else { Ok(()) };
        let best = evaluate_batch(&batch, 0.0, &obs, &car(), &s).chosen;
        assert_eq!(best, Some(1));
        match run_filter_verified(|_| Ok::<_, String>(batch.clone()), not_the_arc, 0.0, &obs, &car(), &s).unwrap() {
            FilterOutcome::Accepted { batch: 0, index, poses, .. } => {
                assert_eq!(index, 2);
                assert_eq!(poses, batch[2]);
            }
            other => panic!("{other:?}"),
        }
        // Everything vetoed: each batch is rejected with the tracking reason, and all are drawn.
        let mut drawn = 0;
        let out = run_filter_verified(
            |_| {
                drawn += 1;
                Ok::<_, String>(batch.clone())
            },
            |_: &[Pose]| Err("collides".to_string()),
            0.0,
            &obs,
            &car(),
            &s,
        )
        .unwrap();
        let FilterOutcome::Stop { batches } = out else { panic!("{out:?}") };
        assert_eq!((drawn, batches.len()), (s.n_retry, s.n_retry));
        let why = batches[0].reason.clone().unwrap_or_default();
        assert!(why.contains("tracking check") && why.contains("collides"), "{why}");
        // Without a tracking margin (the paper's filter) and with the filter off, no one is asked.
        for off in [SafetyFilterSettings { tracking_margin: None, ..s.clone() }, SafetyFilterSettings { enabled: false, ..s.clone() }] {
            let out = run_filter_verified(|_| Ok::<_, String>(batch.clone()), |_: &[Pose]| -> Result<(), String> { panic!("asked") }, 0.0, &obs, &car(), &off);
            assert!(matches!(out, Ok(FilterOutcome::Accepted { .. })));
        }
        assert!(SafetyFilterSettings { tracking_margin: Some(-0.1), ..s.clone() }.validate().is_err());
        assert!(SafetyFilterSettings { tracking_margin: Some(f64::NAN), ..s }.validate().is_err());
    }

    #[test]
    fn a_rejected_batch_is_extended_once_before_the_next_batch_is_drawn() {
        // Batch: only the arc (vetoed). The extension adds the straight line, which is accepted
        // within the same batch; the vetoed arc is not driven again.
        let w = empty();
        let obs = Obstacles::new(&w, &[]);
        let s = SafetyFilterSettings { tracking_margin: Some(0.0), yaw_check_all: true, ..settings() };
        let (mut drawn, mut extended, mut driven) = (0, 0, Vec::new());
        let out = run_filter_extended(
            |_| {
                drawn += 1;
                Ok::<_, String>(vec![arc()])
            },
            |k, b: &[Vec<Pose>]| {
                extended += 1;
                assert_eq!((k, b.len()), (0, 1));
                vec![line(&[0.0, 0.1, 0.3, 0.6])]
            },
            |p: &[Pose]| {
                driven.push(p.to_vec());
                if p == arc().as_slice() { Err("cuts the corner".to_string()) } else { Ok(()) }
            },
            0.0,
            &obs,
            &car(),
            &s,
            None,
        )
        .unwrap();
        match out {
            FilterOutcome::Accepted { batch: 0, index: 1, poses, .. } => assert_eq!(poses, line(&[0.0, 0.1, 0.3, 0.6])),
            other => panic!("{other:?}"),
        }
        assert_eq!((drawn, extended), (1, 1));
        assert_eq!(driven, vec![arc(), line(&[0.0, 0.1, 0.3, 0.6])]);
        // An extension that does not help: every batch is extended once, then rejected.
        let (mut drawn, mut extended) = (0, 0);
        let out = run_filter_extended(
            |_| {
                drawn += 1;
                Ok::<_, String>(vec![arc()])
            },
            |_, _: &[Vec<Pose>]| {
                extended += 1;
                vec![arc()]
            },
            |_: &[Pose]| Err("collides".to_string()),
            0.0,
            &obs,
            &car(),
            &s,
            None,
        )
        .unwrap();
        let FilterOutcome::Stop { batches } = out else { panic!("{out:?}") };
        assert_eq!((drawn, extended, batches.len()), (s.n_retry, s.n_retry, s.n_retry));
        assert_eq!(batches[0].costs.len(), 2, "the rejected verdict is the extended batch's");
        // A spent planning budget: batch 0 is drawn and evaluated, neither extended nor followed
        // by another, and the reason says why the cycle ended early.
        let (mut drawn, mut extended) = (0, 0);
        let out = run_filter_extended(
            |_| {
                drawn += 1;
                Ok::<_, String>(vec![arc()])
            },
            |_, _: &[Vec<Pose>]| {
                extended += 1;
                vec![line(&[0.0, 0.1, 0.3, 0.6])]
            },
            |_: &[Pose]| Err("collides".to_string()),
            0.0,
            &obs,
            &car(),
            &s,
            Some(std::time::Instant::now()),
        )
        .unwrap();
        let FilterOutcome::Stop { batches } = out else { panic!("{out:?}") };
        assert_eq!((drawn, extended, batches.len()), (1, 0, 1));
        let why = batches[0].reason.clone().unwrap_or_default();
        assert!(why.starts_with("every candidate") && why.ends_with("the planning budget was spent: not extended, no further batch drawn"), "{why}");
        // Spent during the last batch: its extension is skipped, and the reason says so too.
        let one = SafetyFilterSettings { n_retry: 1, ..s.clone() };
        let out = run_filter_extended(|_| Ok::<_, String>(vec![arc()]), |_, _: &[Vec<Pose>]| vec![arc()], |_: &[Pose]| Err("x".into()), 0.0, &obs, &car(), &one, Some(std::time::Instant::now())).unwrap();
        let FilterOutcome::Stop { batches } = out else { panic!("{out:?}") };
        let why = batches[0].reason.clone().unwrap_or_default();
        assert!(why.ends_with("the planning budget was spent: not extended"), "{why}");
        // A batch that would end after the deadline is not started: batch 0 took 600 ms to draw
        // and about 400 ms are left of a 1 s budget, so batch 1 is never asked for.
        let deadline = std::time::Instant::now() + std::time::Duration::from_millis(1000);
        let mut drawn = 0;
        let out = run_filter_extended(
            |_| {
                drawn += 1;
                std::thread::sleep(std::time::Duration::from_millis(600));
                Ok::<_, String>(vec![arc()])
            },
            |_, _: &[Vec<Pose>]| Vec::new(),
            |_: &[Pose]| Err("x".into()),
            0.0,
            &obs,
            &car(),
            &s,
            Some(deadline),
        )
        .unwrap();
        let FilterOutcome::Stop { batches } = out else { panic!("{out:?}") };
        assert_eq!((drawn, batches.len()), (1, 1));
        let why = batches[0].reason.clone().unwrap_or_default();
        assert!(why.ends_with("no further batch drawn (it would end after the budget)"), "{why}");
        // A budget not yet spent changes nothing.
        let far = std::time::Instant::now() + std::time::Duration::from_secs(3600);
        let out = run_filter_extended(|_| Ok::<_, String>(vec![arc()]), |_, _: &[Vec<Pose>]| vec![arc()], |_: &[Pose]| Err("x".into()), 0.0, &obs, &car(), &s, Some(far)).unwrap();
        assert!(matches!(out, FilterOutcome::Stop { ref batches } if batches.len() == s.n_retry));
    }

    #[test]
    fn a_batch_rejected_after_vetoes_says_so_before_blaming_the_colliding_rest() {
        // Candidate 0 keeps clear of the wall but the tracking check vetoes it; candidate 1 drives
        // into the wall. The batch's reason names the veto first, then the collision.
        let w = wall();
        let obs = Obstacles::new(&w, &[]);
        let s = SafetyFilterSettings { tracking_margin: Some(0.0), yaw_check_all: true, ..settings() };
        let batch = vec![line(&[0.0, 0.1, 0.2, 0.3]), line(&[0.0, 0.3, 0.6])];
        let veto_clear = |p: &[Pose]| if p == batch[0].as_slice() { Err("cuts the corner".to_string()) } else { Ok(()) };
        let out = run_filter_verified(|_| Ok::<_, String>(batch.clone()), veto_clear, 0.0, &obs, &car(), &s).unwrap();
        let FilterOutcome::Stop { batches } = out else { panic!("{out:?}") };
        let why = batches[0].reason.clone().unwrap_or_default();
        assert!(why.starts_with("the tracking check vetoed 1 candidates first (candidate 0: cuts the corner)"), "{why}");
        assert!(why.contains("then the least-cost candidate 1 collides at pose"), "{why}");
        // Without a veto the reason is the collision alone, as before.
        let only_colliding = vec![batch[1].clone()];
        let v = evaluate_batch(&only_colliding, 0.0, &obs, &car(), &s);
        assert!(v.reason.unwrap_or_default().starts_with("least-cost candidate 0 collides"));
    }

    /// A plan of the held-out family (a three-point turn by the wall, 0.052 m from it) whose first 8
    /// noisy runs keep 0.02-0.04 m from the wall while about one run in five hits it: the close
    /// runs make the check drive on, and it finds a collision.
    #[test]
    fn a_plan_whose_noisy_runs_come_close_is_driven_until_its_collisions_show() {
        use rstp_onboard::track::run_tracking;
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
        let fixture: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(root.join("tests/fixtures/tracking/heldout_039_turn_by_the_wall.json")).unwrap()).unwrap();
        let scene = Scene::load(&root.join("..").join(fixture["scene"].as_str().unwrap())).unwrap();
        let dt = fixture["dt"].as_f64().unwrap();
        let poses: Vec<Pose> = fixture["poses"].as_array().unwrap().iter().map(|p| Pose::new(p[0].as_f64().unwrap(), p[1].as_f64().unwrap(), p[2].as_f64().unwrap())).collect();
        let traj = to_trajectory(&poses, dt).unwrap();
        let opts = check_run_options(RSTP_TRACKING_MARGIN + 0.05);
        let run = |seed: u64| {
            let sim = rstp_onboard::sim::SimConfig { noise: rstp_onboard::NoiseConfig { sigma_xy: RSTP_TRACKING_NOISE, sigma_yaw: RSTP_TRACKING_NOISE }, seed, ..opts.sim };
            run_tracking(&scene, &traj, &rstp_onboard::track::TrackOptions { sim, ..opts }).unwrap()
        };
        // The first RSTP_TRACKING_NOISY_RUNS runs: free of collisions, some closer than CLOSE_RUN_M.
        let first: Vec<_> = (1..=RSTP_TRACKING_NOISY_RUNS as u64).map(|k| run(TRACKING_NOISE_SEED_BASE + k)).collect();
        assert!(first.iter().all(|r| r.collision.is_none()), "{:?}", first.iter().map(|r| r.min_clearance_m).collect::<Vec<_>>());
        assert!(first.iter().any(|r| r.min_clearance_m < CLOSE_RUN_M));
        // Many runs: a share of them collide.
        let hits = (0..100u64).filter(|&k| run(k).collision.is_some()).count();
        assert!((5..=50).contains(&hits), "{hits} of 100");
        // The clean run keeps the margin; the check drives on and vetoes it.
        let check = SafetyFilterSettings::rstp(&scene.vehicle).tracking().unwrap();
        assert_eq!(check.noisy_runs, RSTP_TRACKING_NOISY_RUNS);
        assert!(TrackingCheck::clean(RSTP_TRACKING_MARGIN).run(&scene, 0.0, &poses, dt).is_ok());
        let e = check.run(&scene, 0.0, &poses, dt).unwrap_err();
        assert!(e.contains("localization noise") && e.contains("collides"), "{e}");
    }

    #[test]
    fn the_tracking_check_drives_the_plan_with_the_cars_pure_pursuit_against_boxes_at_their_times() {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
        let mut scene = rstp_proto::Scene::load(&root.join("scenes/ss.toml")).unwrap();
        // 1.5 m east along the bottom corridor from the scene's start at 0.5 m/s (0.05 m per 0.1 s).
        let start = scene.start.unwrap();
        let poses: Vec<Pose> = (0..31).map(|j| Pose::new(start.x + 0.05 * j as f64, start.y, 0.0)).collect();
        // It ends 1.5 m along, not on the scene's goal: the car would stop short of the goal.
        let e = tracking_check(&scene, 0.0, &poses, 0.1, RSTP_TRACKING_MARGIN).unwrap_err();
        assert!(e.contains("from the goal"), "{e}");
        // The plan's own end as the goal: driven there.
        scene.goal = poses[poses.len() - 1];
        assert_eq!(tracking_check(&scene, 0.0, &poses, 0.1, RSTP_TRACKING_MARGIN), Ok(()));
        // Ending on the goal's position but 30 degrees off its heading is not reaching it.
        let mut turned = scene.clone();
        turned.goal.yaw = 30f64.to_radians();
        let e = tracking_check(&turned, 0.0, &poses, 0.1, RSTP_TRACKING_MARGIN).unwrap_err();
        assert!(e.contains("30 deg from the goal"), "{e}");
        // A plan that drifts 0.2 m towards the corridor's south wall: with a margin between its
        // start's clearance and its end's, the car starts clear of the margin and then comes
        // closer than it: vetoed. With a margin wider than where the car stands, the car may not
        // come closer than it stands (it cannot do better than where it is): the straight run
        // passes, the drift does not.
        let drift: Vec<Pose> = (0..31)
            .map(|j| {
                let f = j as f64 / 30.0;
                let slope = -0.2 * (6.0 * f - 6.0 * f * f) / 1.5;
                Pose::new(start.x + 0.05 * j as f64, start.y - 0.2 * (3.0 * f * f - 2.0 * f * f * f), slope.atan())
            })
            .collect();
        let world = scene.static_world().unwrap();
        let clear = |p: &Pose| world.clearance(&scene.vehicle, p, 2.0);
        let (c0, c1) = (clear(&drift[0]), clear(&drift[30]));
        assert!(c0 - c1 > 0.1, "{c0} {c1}");
        let mut drifting = scene.clone();
        drifting.goal = drift[30];
        assert_eq!(tracking_check(&drifting, 0.0, &drift, 0.1, RSTP_TRACKING_MARGIN), Ok(()));
        let e = tracking_check(&drifting, 0.0, &drift, 0.1, 0.5 * (c0 + c1)).unwrap_err();
        assert!(e.contains("comes") && e.contains("margin"), "{e}");
        let e = tracking_check(&drifting, 0.0, &drift, 0.1, 0.6).unwrap_err();
        assert!(e.contains("comes") && e.contains("stands"), "{e}");
        assert_eq!(tracking_check(&scene, 0.0, &poses, 0.1, 0.6), Ok(()));
        // A box that comes down from 3 m north between scene times 7 and 10 s and then stands on
        // the path: a plan made at t0 = 0 is driven long before; the same plan made at t0 = 9.5 s
        // meets it (the run's time 0 is the scene's t0).
        let on_path = start.x + 1.2;
        let b = MovingBox { length: 0.3, width: 0.3, x: on_path, y: start.y + 3.0, yaw: -FRAC_PI_2, speed: 1.0, t_start: 7.0, t_end: 10.0 };
        scene.obstacles = vec![b];
        assert!((scene.obstacles[0].pose_at(10.0).y - start.y).abs() < 1e-9);
        assert_eq!(tracking_check(&scene, 0.0, &poses, 0.1, 0.0), Ok(()));
        let e = tracking_check(&scene, 9.5, &poses, 0.1, 0.0).unwrap_err();
        assert!(e.contains("collides") || e.contains("comes"), "{e}");
        // Not a trajectory: refused with the reason.
        assert!(tracking_check(&scene, 0.0, &poses[..1], 0.1, 0.0).unwrap_err().contains("not a trajectory"));
    }

    #[test]
    fn under_localization_noise_the_check_drives_the_plan_again_and_names_the_noisy_run() {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
        let mut scene = rstp_proto::Scene::load(&root.join("scenes/cs1.toml")).unwrap();
        // Along the bottom corridor at 0.5 m/s into the path of a box that comes down from the
        // north and stands on it from t = 1.6 s: the clean run is refused, and so is every run.
        let start = scene.start.unwrap();
        let poses: Vec<Pose> = (0..31).map(|j| Pose::new(start.x + 0.05 * j as f64, start.y, 0.0)).collect();
        scene.goal = poses[poses.len() - 1];
        let b = MovingBox { length: 0.3, width: 0.3, x: start.x + 1.2, y: start.y + 1.0, yaw: -FRAC_PI_2, speed: 1.0, t_start: 0.6, t_end: 1.6 };
        scene.obstacles = vec![];
        let noisy = TrackingCheck { margin: RSTP_TRACKING_MARGIN, noise: RSTP_TRACKING_NOISE, noisy_runs: 2, noisy_margin: false };
        let clear = noisy.run(&scene, 0.0, &poses, 0.1);
        assert_eq!(clear, Ok(()), "the straight run keeps clear of the map under the planner's noise");
        assert_eq!(clear, noisy.run(&scene, 0.0, &poses, 0.1), "seeded: the same verdict");
        scene.obstacles = vec![b];
        let e = noisy.run(&scene, 0.0, &poses, 0.1).unwrap_err();
        assert!(e.contains("collides") || e.contains("comes"), "{e}");
        // Noise 0 or no runs: the clean check alone.
        assert_eq!(TrackingCheck { noise: 0.0, ..noisy }.run(&scene, 0.0, &poses, 0.1), tracking_check(&scene, 0.0, &poses, 0.1, RSTP_TRACKING_MARGIN));
        let s = SafetyFilterSettings::rstp(&scene.vehicle);
        assert_eq!(s.tracking(), Some(TrackingCheck { noisy_runs: RSTP_TRACKING_NOISY_RUNS, ..noisy }));
        assert!(SafetyFilterSettings { tracking_noise: f64::NAN, ..s.clone() }.validate().is_err());
        assert!(SafetyFilterSettings { tracking_noise: -0.1, ..s.clone() }.validate().is_err());
        assert!(SafetyFilterSettings { tracking_noisy_runs: 17, ..s }.validate().is_err());
    }

    #[test]
    fn a_car_standing_closer_than_the_margin_may_drive_away_but_not_closer() {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
        let mut scene = rstp_proto::Scene::load(&root.join("scenes/cs1.toml")).unwrap();
        scene.obstacles.clear();
        // Table IV's second CS_1 start at heading 0: the front bumper's right corner stands 2 mm
        // from the diagonal wall at (3.55, -0.14), inside the margin before the car moves.
        let start = Pose::new(3.03, -0.07, 0.0);
        let world = scene.static_world().unwrap();
        let standing = world.clearance(&scene.vehicle, &start, 1.0);
        assert!(standing > 0.0 && standing < 0.005, "{standing}");
        // Backing straight out west, 0.4 m at 0.2 m/s, and standing there: the car only gets
        // further from the wall, so the check passes although the run starts inside the margin.
        let back: Vec<Pose> = (0..31).map(|j| Pose::new(start.x - 0.02 * j.min(20) as f64, start.y, 0.0)).collect();
        scene.goal = back[30];
        assert_eq!(tracking_check(&scene, 0.0, &back, 0.1, RSTP_TRACKING_MARGIN), Ok(()));
        // Creeping forward, towards the wall: vetoed (it collides).
        let on: Vec<Pose> = (0..21).map(|j| Pose::new(start.x + 0.01 * j.min(10) as f64, start.y, 0.0)).collect();
        scene.goal = on[20];
        let e = tracking_check(&scene, 0.0, &on, 0.1, RSTP_TRACKING_MARGIN).unwrap_err();
        assert!(e.contains("collides") || e.contains("comes"), "{e}");
    }
}
