//! Kinematic fit (ours, not in the paper): for each candidate, the nearest trajectory the car can
//! drive, which the safety filter sees beside the candidate.
//!
//! The diffusion model draws positions and headings as four free channels. Nothing ties them
//! together, and where the model is unsure (the bottom corridor of the lab map with the car across
//! it, the composed scenes' dodges) a sample slides sideways or turns tighter than the steering
//! allows: on 2026-12-18 the candidates that the tracking check vetoed had a median peak path
//! curvature of 3.3 /m, against the car's 1.32 /m (commit 62b1a83), and all 34 of SS's stops were
//! tracking-check vetoes of samples like that (commit 2c5ab55; both in
//! `models/training/README.md`). Pure pursuit cannot follow such a path and runs
//! into the wall beside it.
//!
//! The fit: the kinematic bicycle of the paper's MPC ([`rstp_proto::kinematics::step`], improved
//! Euler, rear axle), started at rest at the candidate's first pose, driven by one input
//! `(delta_k, a_k)` per step `dt` inside the car's limits (`|delta| <= max_steer`,
//! `|a| <= max_accel`, hard), chooses the inputs that minimise
//!
//! ```text
//! sum_k q_pos |p_k - p~_k|^2 + q_yaw 2 (1 - cos(phi_k - phi~_k))
//!   + (q_goal_pos |p_n - p~_n|^2 + q_goal_yaw 2 (1 - cos(phi_n - phi~_n)))
//!   + sum_k r_steer (delta_k - delta_{k-1})^2 + r_accel (a_k - a_{k-1})^2
//! ```
//!
//! over the candidate's states `p~_k, phi~_k` (time-indexed, so the fit keeps the candidate's
//! timing). This is the cost of the MPC's single-shooting problem ([`crate::mpc`], `Ocp::cost`)
//! over the whole horizon at once, with the candidate as the reference. It is solved by
//! box-constrained iLQR (Gauss-Newton Riccati recursion on the state augmented with the previous
//! input, each stage's feed-forward an exact 2-input box QP, a backtracking line search): about
//! 3 ms for 127 steps (`cargo bench -p rstp-server --bench kinematic_fit`: 3.3 ms for a sliding
//! sample, 3.0 ms for a noisy S-curve, 16-25 iterations), where PANOC, the MPC's solver, needs
//! hundreds of iterations (20-25 ms) for the same problem from the same start (the single-shooting problem is badly conditioned over a
//! 12.7 s horizon). The tests check iLQR's optimum against PANOC run to a tight tolerance. The
//! result is a trajectory the car can drive by construction. A fit that does not end within
//! `goal_tolerance` of the candidate's last pose (the inpainted goal) is dropped.
//!
//! **In the planner** ([`crate::pipeline::plan`]) each candidate's fit joins the batch *beside* it (the batch
//! of 8 becomes up to 16): the filter picks the least-cost candidate that passes its checks among
//! both, so a fit that cuts into a wall or a box costs nothing (its candidate is still there), and
//! one that the car can follow where its candidate cannot rescues the batch. Nothing is taken on
//! trust: the filter checks a fit like any candidate (clearance against the map and the boxes at
//! their times, speed, yaw increments, the tracking check), and the car receives what was checked.
//!
//! **Measured** (2026-12-18, commit 685ec32; `rstp-server eval --planner rstp --tracker
//! pure-pursuit --seed 0 --fit on|off`, the shipped models of that day, N_retry 5, idle 2-core
//! machine): SS, all 1045 D_A starts: failures 34 -> **9** (F.Rate 3.25 % -> 0.86 %; the paper
//! 0.57 %), no tracked collision either way; CS_1 / CS_2, 79 D_C starts: 27 -> 27 and 19 -> 16
//! failures (there the fits mostly meet the box: the composed samples dodge it by timing, and a fit
//! that cannot turn as sharply lags it). The fit joins the batch beside its candidate because
//! replacing each candidate by its fit (tried first) was worse in the composed scenes (CS_1 27 ->
//! 34). The rest of that run and a variant with the MPC's moving-box term in the cost (not kept):
//! `docs/results-history.md` ("From the module docs").
//! [`FitSettings::enabled`] false (`--fit off`) is the paper's pipeline.

use crate::mpc::ocp::{Ocp, Weights};
use rstp_proto::kinematics::step;
use rstp_proto::pose::wrap_angle;
use rstp_proto::{Control, Pose, State, Vehicle};

/// Weights and solver limits of the fit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FitSettings {
    /// Off: candidates pass unchanged (the paper's pipeline).
    pub enabled: bool,
    /// Weight of each state's position error (1/m^2).
    pub q_pos: f64,
    /// Weight of each state's heading error (`2 (1 - cos e)`).
    pub q_yaw: f64,
    /// Extra weight of the last state's position error (the goal).
    pub q_goal_pos: f64,
    /// Extra weight of the last state's heading error.
    pub q_goal_yaw: f64,
    /// Weight of the steering increments (1/rad^2).
    pub r_steer: f64,
    /// Weight of the acceleration increments (s^4/m^2).
    pub r_accel: f64,
    /// The fit must end this close to the candidate's last pose (m, rad), else it is dropped.
    pub goal_tolerance_m: f64,
    pub goal_tolerance_rad: f64,
    /// iLQR stops when an iteration lowers the cost by less than this fraction, or after
    /// `max_iterations`.
    pub tolerance: f64,
    pub max_iterations: usize,
}

impl Default for FitSettings {
    fn default() -> Self {
        Self {
            enabled: true,
            q_pos: 100.0,
            q_yaw: 2.0,
            q_goal_pos: 1.0e4,
            q_goal_yaw: 100.0,
            r_steer: 0.5,
            r_accel: 0.01,
            goal_tolerance_m: 0.03,
            goal_tolerance_rad: 0.1,
            tolerance: 1e-4,
            max_iterations: 30,
        }
    }
}

impl FitSettings {
    /// The default fit, on or off.
    pub fn switched(on: bool) -> Self {
        Self { enabled: on, ..Self::default() }
    }
}

/// What one fit did (for the plan's report and the tests).
#[derive(Debug, Clone, PartialEq)]
pub struct Fit {
    /// The fitted poses (as many as the candidate's), or the candidate when the fit was dropped.
    pub poses: Vec<Pose>,
    /// The fit was used.
    pub used: bool,
    /// Largest position distance between the fit and the candidate over the states (m).
    pub max_deviation_m: f64,
    /// iLQR iterations.
    pub iterations: usize,
}

/// The inputs that replay `poses` approximately (a warm start): the speed of each step from the
/// displacement along the mid heading, the acceleration that reaches the mean of the neighbouring
/// steps' speeds, the steering from the heading change. Clamped to the car's limits.
fn warm_start(poses: &[Pose], dt: f64, vehicle: &Vehicle) -> Vec<f64> {
    let n = poses.len() - 1;
    let seg: Vec<f64> = (0..n)
        .map(|k| {
            let (a, b) = (poses[k], poses[k + 1]);
            let mid = a.yaw + 0.5 * wrap_angle(b.yaw - a.yaw);
            ((b.x - a.x) * mid.cos() + (b.y - a.y) * mid.sin()) / dt
        })
        .collect();
    let mut u = vec![0.0; 2 * n];
    let mut v = 0.0;
    for k in 0..n {
        let target = if k + 1 < n { 0.5 * (seg[k] + seg[k + 1]) } else { 0.0 };
        let a = ((target - v) / dt).clamp(-vehicle.max_accel, vehicle.max_accel);
        let v_mid = v + 0.5 * dt * a;
        let rate = wrap_angle(poses[k + 1].yaw - poses[k].yaw) / dt;
        let steer = if v_mid.abs() > 0.05 { (vehicle.wheelbase * rate / v_mid).atan() } else { 0.0 };
        u[2 * k] = steer.clamp(-vehicle.max_steer, vehicle.max_steer);
        u[2 * k + 1] = a;
        v += dt * a;
    }
    u
}

/// The fit's problem: the reference states `refs[k - 1]` for `k = 1 ..= n` (x, y, continuous
/// heading), the start at rest, the weights. Its cost is [`Ocp::cost`] of the MPC (the same terms).
struct Problem<'a> {
    ocp: Ocp<'a>,
    max_steer: f64,
    max_accel: f64,
}

type V6 = nalgebra::SVector<f64, 6>;
type M6 = nalgebra::SMatrix<f64, 6, 6>;
type M62 = nalgebra::SMatrix<f64, 6, 2>;
type M26 = nalgebra::SMatrix<f64, 2, 6>;
type V2 = nalgebra::SVector<f64, 2>;
type M2 = nalgebra::SMatrix<f64, 2, 2>;

impl Problem<'_> {
    fn n(&self) -> usize {
        self.ocp.refs.len()
    }

    fn clamp(&self, u: V2) -> V2 {
        V2::new(u[0].clamp(-self.max_steer, self.max_steer), u[1].clamp(-self.max_accel, self.max_accel))
    }

    /// The augmented state `z = (x, y, phi, v, delta_prev, a_prev)` after input `u`.
    fn next(&self, z: &V6, u: &V2) -> V6 {
        let s = step(&State::new(z[0], z[1], z[2], z[3]), &Control { steer: u[0], accel: u[1] }, self.ocp.ts, self.ocp.wheelbase);
        V6::new(s.x, s.y, s.yaw, s.v, u[0], u[1])
    }

    /// Jacobians of [`Self::next`] by central differences (step 1e-6; the step is smooth).
    fn linearise(&self, z: &V6, u: &V2) -> (M6, M62) {
        const H: f64 = 1e-6;
        let mut a = M6::zeros();
        let mut b = M62::zeros();
        for j in 0..4 {
            let (mut zp, mut zm) = (*z, *z);
            zp[j] += H;
            zm[j] -= H;
            a.set_column(j, &((self.next(&zp, u) - self.next(&zm, u)) / (2.0 * H)));
        }
        for j in 0..2 {
            let (mut up, mut um) = (*u, *u);
            up[j] += H;
            um[j] -= H;
            b.set_column(j, &((self.next(z, &up) - self.next(z, &um)) / (2.0 * H)));
        }
        (a, b)
    }

    /// Gradient and Gauss-Newton Hessian of the state cost of `z_k` (k = 1 ..= n, `k1 = k - 1`).
    fn state_cost_derivatives(&self, k1: usize, z: &V6) -> (V6, M6) {
        let w = &self.ocp.w;
        let r = self.ocp.refs[k1];
        let last = k1 + 1 == self.n();
        let qp = w.q1[0] + if last { w.q2[0] } else { 0.0 };
        let qh = w.q1[2] + if last { w.q2[2] } else { 0.0 };
        let e = z[2] - r[2];
        let mut g = V6::zeros();
        let mut h = M6::zeros();
        g[0] = 2.0 * qp * (z[0] - r[0]);
        g[1] = 2.0 * qp * (z[1] - r[1]);
        g[2] = 2.0 * qh * e.sin();
        h[(0, 0)] = 2.0 * qp;
        h[(1, 1)] = 2.0 * qp;
        h[(2, 2)] = 2.0 * qh * e.cos().max(0.0);
        (g, h)
    }

    fn cost(&self, u: &[V2]) -> f64 {
        let flat: Vec<f64> = u.iter().flat_map(|c| [c[0], c[1]]).collect();
        self.ocp.cost(&flat, None)
    }

    fn rollout(&self, u: &[V2]) -> Vec<V6> {
        let x0 = self.ocp.x0;
        let mut z = vec![V6::new(x0.x, x0.y, x0.yaw, x0.v, 0.0, 0.0)];
        for c in u {
            let next = self.next(&z[z.len() - 1], c);
            z.push(next);
        }
        z
    }

    /// iLQR (Gauss-Newton Riccati recursion on the augmented state, the input-increment cost as
    /// `r (u_k - u_{k-1})^2` through `z`'s last two components) from `u`, the inputs clamped to
    /// the box in the forward pass (a clamped input's feedback row is dropped). Returns the inputs
    /// and the iterations.
    fn solve(&self, mut u: Vec<V2>, max_iterations: usize, tolerance: f64) -> (Vec<V2>, usize) {
        let n = self.n();
        let w = &self.ocp.w;
        let r = M2::from_diagonal(&V2::new(w.r1[0], w.r1[1]));
        for c in u.iter_mut() {
            *c = self.clamp(*c);
        }
        let mut z = self.rollout(&u);
        let mut cost = self.cost(&u);
        let mut mu = 1e-6;
        let mut iterations = 0;
        let mut gains = vec![(V2::zeros(), M26::zeros()); n];
        while iterations < max_iterations {
            iterations += 1;
            // Backward pass.
            let (mut vx, mut vxx) = self.state_cost_derivatives(n - 1, &z[n]);
            let mut ok = true;
            for k in (0..n).rev() {
                let (a, b) = self.linearise(&z[k], &u[k]);
                // Input-increment cost r |u - p|^2 with p = z[4..6].
                let du = u[k] - V2::new(z[k][4], z[k][5]);
                let lu = 2.0 * r * du;
                let luu = 2.0 * r;
                let mut lx = V6::zeros();
                let mut lxx = M6::zeros();
                let mut lux = M26::zeros();
                lx[4] = -lu[0];
                lx[5] = -lu[1];
                lxx[(4, 4)] = 2.0 * r[(0, 0)];
                lxx[(5, 5)] = 2.0 * r[(1, 1)];
                lux[(0, 4)] = -2.0 * r[(0, 0)];
                lux[(1, 5)] = -2.0 * r[(1, 1)];
                if k > 0 {
                    let (g, h) = self.state_cost_derivatives(k - 1, &z[k]);
                    lx += g;
                    lxx += h;
                }
                let qx = lx + a.transpose() * vx;
                let qu = lu + b.transpose() * vx;
                let qxx = lxx + a.transpose() * vxx * a;
                let quu = luu + b.transpose() * vxx * b + M2::identity() * mu;
                let qux = lux + b.transpose() * vxx * a;
                let Some((kff, kfb)) = box_step(&quu, &qu, &qux, u[k], [self.max_steer, self.max_accel]) else {
                    ok = false;
                    break;
                };
                vx = qx + kfb.transpose() * quu * kff + kfb.transpose() * qu + qux.transpose() * kff;
                vxx = qxx + kfb.transpose() * quu * kfb + kfb.transpose() * qux + qux.transpose() * kfb;
                vxx = 0.5 * (vxx + vxx.transpose());
                gains[k] = (kff, kfb);
            }
            if !ok {
                mu *= 10.0;
                if mu > 1e6 {
                    break;
                }
                continue;
            }
            // Forward pass with a backtracking line search.
            let mut improved = false;
            let mut alpha = 1.0;
            for _ in 0..8 {
                let mut zn = Vec::with_capacity(n + 1);
                zn.push(z[0]);
                let mut un = Vec::with_capacity(n);
                for k in 0..n {
                    let (kff, kfb) = &gains[k];
                    let c = self.clamp(u[k] + alpha * kff + kfb * (zn[k] - z[k]));
                    let next = self.next(&zn[k], &c);
                    un.push(c);
                    zn.push(next);
                }
                let c = self.cost(&un);
                if c.is_finite() && c < cost {
                    let gain = (cost - c) / cost.max(1e-12);
                    u = un;
                    z = zn;
                    cost = c;
                    improved = true;
                    mu = (mu * 0.1).max(1e-9);
                    if gain < tolerance {
                        return (u, iterations);
                    }
                    break;
                }
                alpha *= 0.5;
            }
            if !improved {
                mu *= 10.0;
                if mu > 1e6 {
                    break;
                }
            }
        }
        (u, iterations)
    }
}

/// The step of one stage of box-constrained DDP (Tassa, Mansard and Todorov 2014): the
/// feed-forward `kff` minimises `0.5 d^T Quu d + Qu^T d` over the box `|u + d| <= bounds`
/// (exactly: with two inputs every active set is tried), and the feedback `kfb` acts only on the
/// inputs left free (a clamped input's row is 0). `None` when `Quu` is not positive definite.
fn box_step(quu: &M2, qu: &V2, qux: &M26, u: V2, bounds: [f64; 2]) -> Option<(V2, M26)> {
    let chol = quu.cholesky()?;
    let lo = V2::new(-bounds[0] - u[0], -bounds[1] - u[1]);
    let hi = V2::new(bounds[0] - u[0], bounds[1] - u[1]);
    let inside = |d: &V2| (0..2).all(|j| d[j] >= lo[j] - 1e-12 && d[j] <= hi[j] + 1e-12);
    let value = |d: &V2| 0.5 * (d.transpose() * quu * d)[0] + qu.dot(d);
    let free = -chol.solve(qu);
    if inside(&free) {
        return Some((free, -chol.solve(qux)));
    }
    // One input at a bound, the other free (its 1-D minimiser, clamped), or both at bounds.
    let mut best: Option<(f64, V2, [bool; 2])> = None;
    let mut consider = |d: V2, clamped: [bool; 2]| {
        if inside(&d) {
            let v = value(&d);
            if best.as_ref().is_none_or(|b| v < b.0) {
                best = Some((v, d, clamped));
            }
        }
    };
    for j in 0..2 {
        let o = 1 - j;
        for bound in [lo[j], hi[j]] {
            let mut d = V2::zeros();
            d[j] = bound;
            d[o] = (-(qu[o] + quu[(o, j)] * bound) / quu[(o, o)]).clamp(lo[o], hi[o]);
            consider(d, [j == 0 || d[0] <= lo[0] || d[0] >= hi[0], j == 1 || d[1] <= lo[1] || d[1] >= hi[1]]);
        }
    }
    for a in [lo[0], hi[0]] {
        for b in [lo[1], hi[1]] {
            consider(V2::new(a, b), [true, true]);
        }
    }
    let (_, d, clamped) = best?;
    let mut kfb = M26::zeros();
    match clamped {
        [false, true] => kfb.set_row(0, &(-qux.row(0) / quu[(0, 0)])),
        [true, false] => kfb.set_row(1, &(-qux.row(1) / quu[(1, 1)])),
        _ => {}
    }
    Some((d, kfb))
}

/// The fit of one candidate (module docs). `poses[j]` is at time `j dt`; fewer than 3 poses, a
/// non-finite pose or a disabled fit return the candidate unchanged.
pub fn fit(poses: &[Pose], vehicle: &Vehicle, dt: f64, s: &FitSettings) -> Fit {
    let unchanged = |iterations| Fit { poses: poses.to_vec(), used: false, max_deviation_m: 0.0, iterations };
    if !s.enabled || poses.len() < 3 || dt.is_nan() || dt <= 0.0 {
        return unchanged(0);
    }
    if !poses.iter().all(Pose::is_finite) {
        return unchanged(0);
    }
    let n = poses.len() - 1;
    let refs = reference(poses);
    let v_refs = vec![0.0; n];
    let problem = Problem { ocp: ocp(poses, &refs, &v_refs, vehicle, dt, s), max_steer: vehicle.max_steer, max_accel: vehicle.max_accel };
    let u0: Vec<V2> = warm_start(poses, dt, vehicle).chunks_exact(2).map(|c| V2::new(c[0], c[1])).collect();
    let (u, iterations) = problem.solve(u0, s.max_iterations, s.tolerance);
    let z = problem.rollout(&u);
    let out: Vec<Pose> =
        std::iter::once(poses[0]).chain(z[1..].iter().map(|z| Pose::new(z[0], z[1], wrap_angle(z[2])))).collect();
    let (end, goal) = (out[n], poses[n]);
    if !out.iter().all(Pose::is_finite)
        || end.distance(&goal) > s.goal_tolerance_m
        || wrap_angle(end.yaw - goal.yaw).abs() > s.goal_tolerance_rad
    {
        return unchanged(iterations);
    }
    let max_deviation_m = out.iter().zip(poses).map(|(a, b)| a.distance(b)).fold(0.0, f64::max);
    Fit { poses: out, used: true, max_deviation_m, iterations }
}

/// The reference states `k = 1 ..= n` with continuous headings (the cost is periodic in the
/// heading, the dynamics are not wrapped).
fn reference(poses: &[Pose]) -> Vec<[f64; 3]> {
    let mut yaw = poses[0].yaw;
    (1..poses.len())
        .map(|k| {
            yaw += wrap_angle(poses[k].yaw - poses[k - 1].yaw);
            [poses[k].x, poses[k].y, yaw]
        })
        .collect()
}

/// The MPC's single-shooting problem with the fit's weights: the candidate as the reference, the
/// start at rest, no obstacle term, no state bounds.
fn ocp<'a>(poses: &[Pose], refs: &'a [[f64; 3]], v_refs: &'a [f64], vehicle: &Vehicle, dt: f64, s: &FitSettings) -> Ocp<'a> {
    Ocp {
        ts: dt,
        wheelbase: vehicle.wheelbase,
        x0: State::new(poses[0].x, poses[0].y, poses[0].yaw, 0.0),
        u_prev: [0.0, 0.0],
        refs,
        v_refs,
        obstacles: &[],
        w: Weights {
            q1: [s.q_pos, s.q_pos, s.q_yaw],
            q2: [s.q_goal_pos, s.q_goal_pos, s.q_goal_yaw],
            r1: [s.r_steer, s.r_accel],
            r2: [0.0, 0.0],
            q_speed: 0.0,
            obstacle: 0.0,
            eps2: 0.0,
            n_input_terms: refs.len(),
        },
        lo: [f64::NEG_INFINITY; 3],
        hi: [f64::INFINITY; 3],
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rstp_proto::kinematics::rollout;

    fn car() -> Vehicle {
        Vehicle::f1tenth()
    }

    /// The poses the bicycle model drives from rest at the origin under `controls`.
    fn driven(controls: &[Control]) -> Vec<Pose> {
        rollout(&State::new(0.2, -0.1, 0.3, 0.0), controls, 0.1, car().wheelbase)
            .iter()
            .map(|s| Pose::new(s.x, s.y, wrap_angle(s.yaw)))
            .collect()
    }

    /// Sideways speed of each step: the displacement across the mid heading over `dt` (m/s).
    fn slip(poses: &[Pose]) -> f64 {
        poses
            .windows(2)
            .map(|w| {
                let mid = w[0].yaw + 0.5 * wrap_angle(w[1].yaw - w[0].yaw);
                ((w[1].y - w[0].y) * mid.cos() - (w[1].x - w[0].x) * mid.sin()).abs() / 0.1
            })
            .fold(0.0, f64::max)
    }

    #[test]
    fn a_drivable_trajectory_is_kept_within_5_mm() {
        // Accelerate, turn left at part lock, reverse, stop: every input inside the limits. The
        // fit smooths the acceleration's 2 m/s^2 jumps (r_accel), which costs a few millimetres.
        let mut controls = Vec::new();
        for k in 0..60 {
            let accel = if k < 8 { 1.0 } else if k < 24 { -1.0 } else if k < 32 { 1.0 } else { 0.0 };
            controls.push(Control { steer: 0.25 * ((k as f64) * 0.1).sin(), accel });
        }
        let poses = driven(&controls);
        let f = fit(&poses, &car(), 0.1, &FitSettings::default());
        assert!(f.used);
        assert!(f.max_deviation_m < 5e-3, "deviation {} after {} iterations", f.max_deviation_m, f.iterations);
        assert_eq!(f.poses.len(), poses.len());
        assert_eq!(f.poses[0], poses[0]);
    }

    #[test]
    fn a_sideways_slide_becomes_a_drive_the_car_can_make() {
        // Facing north, the sample moves 0.6 m east and 1.5 m north: no car can slide like that.
        let n = 60;
        let poses: Vec<Pose> = (0..=n)
            .map(|k| {
                let u = k as f64 / n as f64;
                let s = u * u * (3.0 - 2.0 * u);
                Pose::new(0.6 * s, 1.5 * s, std::f64::consts::FRAC_PI_2)
            })
            .collect();
        assert!(slip(&poses) > 0.1);
        let f = fit(&poses, &car(), 0.1, &FitSettings::default());
        assert!(f.used, "the fit reaches the goal: {:?}", f.poses.last());
        // The fit moves along its heading (the model's kinematics, no slip; the mean of two
        // headings is the improved-Euler midpoint heading only up to dt^2 a tan(delta) / 4 l) ...
        assert!(slip(&f.poses) < 1e-2, "slip {}", slip(&f.poses));
        // ... within the steering limit: the heading change per metre at most tan(max_steer) / l.
        let kappa_max = car().max_steer.tan() / car().wheelbase;
        for w in f.poses.windows(2) {
            let ds = (w[1].x - w[0].x).hypot(w[1].y - w[0].y);
            assert!(wrap_angle(w[1].yaw - w[0].yaw).abs() <= kappa_max * ds * 1.05 + 1e-9);
        }
        // ... and ends on the goal.
        let (a, b) = (f.poses[n], poses[n]);
        assert!((a.x - b.x).hypot(a.y - b.y) <= 0.03 && wrap_angle(a.yaw - b.yaw).abs() <= 0.1);
    }

    /// The same problem solved by PANOC (the MPC's solver, `optimization_engine`) to a tight
    /// tolerance: the reference optimum of the fit's cost.
    fn panoc_cost(poses: &[Pose], s: &FitSettings) -> f64 {
        use optimization_engine::constraints::Rectangle;
        use optimization_engine::panoc::{PANOCCache, PANOCOptimizer};
        use optimization_engine::{Problem, SolverError};
        let (car, n) = (car(), poses.len() - 1);
        let refs = reference(poses);
        let v_refs = vec![0.0; n];
        let ocp = ocp(poses, &refs, &v_refs, &car, 0.1, s);
        let lo: Vec<f64> = (0..2 * n).map(|i| if i % 2 == 0 { -car.max_steer } else { -car.max_accel }).collect();
        let hi: Vec<f64> = lo.iter().map(|v| -v).collect();
        let bounds = Rectangle::new(Some(&lo), Some(&hi));
        let f = |u: &[f64], c: &mut f64| -> Result<(), SolverError> {
            *c = ocp.cost(u, None);
            Ok(())
        };
        let df = |u: &[f64], g: &mut [f64]| -> Result<(), SolverError> {
            ocp.gradient(u, None, g);
            Ok(())
        };
        let mut u = warm_start(poses, 0.1, &car);
        let mut cache = PANOCCache::new(2 * n, 1e-9, 20);
        let _ = PANOCOptimizer::new(Problem::new(&bounds, df, f), &mut cache)
            .with_tolerance(1e-9)
            .with_max_iter(20_000)
            .solve(&mut u);
        ocp.cost(&u, None)
    }

    /// The cost of a fit's poses under the fit's objective (its inputs replayed from the poses
    /// would be inexact, so the fit is solved again and its own inputs are costed).
    fn ilqr_cost(poses: &[Pose], s: &FitSettings) -> f64 {
        let (car, n) = (car(), poses.len() - 1);
        let refs = reference(poses);
        let v_refs = vec![0.0; n];
        let problem = Problem { ocp: ocp(poses, &refs, &v_refs, &car, 0.1, s), max_steer: car.max_steer, max_accel: car.max_accel };
        let u0: Vec<V2> = warm_start(poses, 0.1, &car).chunks_exact(2).map(|c| V2::new(c[0], c[1])).collect();
        let (u, _) = problem.solve(u0, s.max_iterations, s.tolerance);
        problem.cost(&u)
    }

    #[test]
    fn ilqr_reaches_the_optimum_panoc_finds() {
        let s = FitSettings::default();
        // A sliding sample (as above), and a drivable one with 3 cm of noise on its positions.
        let slide: Vec<Pose> = (0..=60)
            .map(|k| {
                let u = k as f64 / 60.0;
                let e = u * u * (3.0 - 2.0 * u);
                Pose::new(0.6 * e, 1.5 * e, std::f64::consts::FRAC_PI_2)
            })
            .collect();
        let controls: Vec<Control> = (0..80)
            .map(|k| Control { steer: 0.35 * ((k as f64) * 0.08).cos(), accel: if k < 10 { 1.5 } else if k < 70 { 0.0 } else { -1.5 } })
            .collect();
        let noisy: Vec<Pose> = driven(&controls)
            .iter()
            .enumerate()
            .map(|(k, p)| Pose::new(p.x + 0.03 * (k as f64 * 1.7).sin(), p.y + 0.03 * (k as f64 * 2.3).cos(), p.yaw))
            .collect();
        for (name, poses) in [("slide", slide), ("noisy", noisy)] {
            let (mine, reference) = (ilqr_cost(&poses, &s), panoc_cost(&poses, &s));

            assert!(mine <= reference * 1.001 + 1e-9, "{name}: iLQR cost {mine} vs PANOC {reference}");
        }
    }

    #[test]
    fn disabled_or_unusable_input_passes_unchanged() {
        let poses = driven(&[Control { steer: 0.1, accel: 1.0 }; 20]);
        let off = fit(&poses, &car(), 0.1, &FitSettings::switched(false));
        assert!(!off.used);
        assert_eq!(off.poses, poses);
        let mut bad = poses.clone();
        bad[5].x = f64::NAN;
        let f = fit(&bad, &car(), 0.1, &FitSettings::default());
        assert!(!f.used);
        assert!(f.poses[5].x.is_nan());
        // A goal no drive can reach in time (5 m in 0.2 s) is not faked: the candidate stays.
        let jump = vec![Pose::new(0.0, 0.0, 0.0), Pose::new(0.0, 0.0, 0.0), Pose::new(5.0, 0.0, 0.0)];
        let f = fit(&jump, &car(), 0.1, &FitSettings::default());
        assert!(!f.used);
        assert_eq!(f.poses, jump);
    }
}
