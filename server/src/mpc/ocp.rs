//! The single-shooting optimal control problem: cost, state-bound mapping and their exact
//! gradients (adjoint / reverse-mode through the improved-Euler step).
//!
//! Decision vector `u = [delta_1, a_1, delta_2, a_2, …, delta_Np, a_Np]`; the states are
//! `zeta_k = step(zeta_{k-1}, u_k)` with [`rstp_proto::kinematics::step`].
//! The state bounds `F1(u) = (x_k, y_k, v_k)_{k=1..Np} in C` enter through the augmented
//! Lagrangian `psi(u; c, y) = J(u) + c/2 dist^2_C(F1(u) + y / max(1, c))` (the convention of
//! `optimization_engine::alm::AlmFactory`).

use rstp_proto::kinematics::step;
use rstp_proto::{Control, State};

/// Weights of the cost (see [`super::MpcSettings`]).
#[derive(Debug, Clone, Copy)]
pub(crate) struct Weights {
    pub q1: [f64; 3],
    pub q2: [f64; 3],
    pub r1: [f64; 2],
    pub r2: [f64; 2],
    pub q_speed: f64,
    /// gamma * alpha.
    pub obstacle: f64,
    /// eps^2 of the obstacle guard.
    pub eps2: f64,
    /// Number of inputs in the input sums (Np or Np - 1).
    pub n_input_terms: usize,
}

/// One fully specified horizon problem.
pub(crate) struct Ocp<'a> {
    pub ts: f64,
    pub wheelbase: f64,
    pub x0: State,
    pub u_prev: [f64; 2],
    /// `p_ref(s_k)`, k = 1..Np, as (x, y, phi).
    pub refs: &'a [[f64; 3]],
    /// Signed reference speed per step (only used by `q_speed`).
    pub v_refs: &'a [f64],
    /// Obstacle centre per obstacle and step: `obstacles[i][k - 1] = o_i(t_k)`.
    pub obstacles: &'a [Vec<[f64; 2]>],
    pub w: Weights,
    /// Lower / upper bounds on (x, y, v).
    pub lo: [f64; 3],
    pub hi: [f64; 3],
}

#[inline]
fn ctrl(u: &[f64], k: usize) -> Control {
    Control {
        steer: u[2 * k],
        accel: u[2 * k + 1],
    }
}

/// Penalty data `(c, y)` of the augmented Lagrangian; `None` is the plain cost.
pub(crate) type Penalty<'b> = Option<(f64, &'b [f64])>;

impl Ocp<'_> {
    pub fn horizon(&self) -> usize {
        self.refs.len()
    }

    /// The states `zeta_0..zeta_Np` for the inputs `u`.
    pub fn rollout(&self, u: &[f64]) -> Vec<State> {
        let n = self.horizon();
        let mut out = Vec::with_capacity(n + 1);
        let mut s = self.x0;
        out.push(s);
        for k in 0..n {
            s = step(&s, &ctrl(u, k), self.ts, self.wheelbase);
            out.push(s);
        }
        out
    }

    /// Stage cost at `zeta_k` (k = 1..Np, `k1 = k - 1`) and, with `grad`, its gradient w.r.t.
    /// (x, y, phi, v).
    fn stage(&self, k1: usize, s: &State, pen: Penalty<'_>, grad: Option<&mut [f64; 4]>) -> f64 {
        let n = self.horizon();
        let w = &self.w;
        let r = &self.refs[k1];
        let (ex, ey, eh) = (s.x - r[0], s.y - r[1], s.yaw - r[2]);
        let (sin_h, cos_h) = eh.sin_cos();
        let mut qx = w.q1[0];
        let mut qy = w.q1[1];
        let mut qh = w.q1[2];
        if k1 + 1 == n {
            qx += w.q2[0];
            qy += w.q2[1];
            qh += w.q2[2];
        }
        let ev = s.v - self.v_refs[k1];
        let mut j = qx * ex * ex + qy * ey * ey + qh * 2.0 * (1.0 - cos_h) + w.q_speed * ev * ev;
        let mut g = [
            2.0 * qx * ex,
            2.0 * qy * ey,
            2.0 * qh * sin_h,
            2.0 * w.q_speed * ev,
        ];
        if w.obstacle > 0.0 {
            for o in self.obstacles {
                let p = o[k1];
                let (dx, dy) = (s.x - p[0], s.y - p[1]);
                let d2 = dx * dx + dy * dy + w.eps2;
                let inv = 1.0 / d2.sqrt();
                j += w.obstacle * inv;
                let f = -w.obstacle * inv * inv * inv;
                g[0] += f * dx;
                g[1] += f * dy;
            }
        }
        if let Some((c, y)) = pen {
            let scale = c.max(1.0);
            let comps = [s.x, s.y, s.v];
            let slots = [0usize, 1, 3];
            for j3 in 0..3 {
                let t = comps[j3] + y[3 * k1 + j3] / scale;
                let d = t - t.clamp(self.lo[j3], self.hi[j3]);
                j += 0.5 * c * d * d;
                g[slots[j3]] += c * d;
            }
        }
        if let Some(out) = grad {
            *out = g;
        }
        j
    }

    /// Input terms of `J` and, with `grad`, their gradient added into `grad`.
    fn input_terms(&self, u: &[f64], mut grad: Option<&mut [f64]>) -> f64 {
        let w = &self.w;
        let m = w.n_input_terms.min(self.horizon());
        let mut j = 0.0;
        for k in 0..m {
            for c in 0..2 {
                let uk = u[2 * k + c];
                let prev = if k == 0 {
                    self.u_prev[c]
                } else {
                    u[2 * (k - 1) + c]
                };
                let du = uk - prev;
                j += w.r1[c] * du * du + w.r2[c] * uk * uk;
                if let Some(g) = grad.as_deref_mut() {
                    g[2 * k + c] += 2.0 * w.r1[c] * du + 2.0 * w.r2[c] * uk;
                    if k > 0 {
                        g[2 * (k - 1) + c] -= 2.0 * w.r1[c] * du;
                    }
                }
            }
        }
        j
    }

    /// `J(u)` (with `pen = None`) or the augmented Lagrangian `psi(u; c, y)`.
    pub fn cost(&self, u: &[f64], pen: Penalty<'_>) -> f64 {
        let n = self.horizon();
        let mut j = self.input_terms(u, None);
        let mut s = self.x0;
        for k in 0..n {
            s = step(&s, &ctrl(u, k), self.ts, self.wheelbase);
            j += self.stage(k, &s, pen, None);
        }
        j
    }

    /// Gradient of [`Self::cost`] by the adjoint method.
    pub fn gradient(&self, u: &[f64], pen: Penalty<'_>, grad: &mut [f64]) {
        let n = self.horizon();
        let (h, l) = (self.ts, self.wheelbase);
        let hm = 0.5 * h;
        grad.iter_mut().for_each(|g| *g = 0.0);
        self.input_terms(u, Some(grad));
        // Forward pass: states and stage gradients.
        let states = self.rollout(u);
        let mut stage_g = vec![[0.0; 4]; n];
        for k in 0..n {
            let mut g = [0.0; 4];
            self.stage(k, &states[k + 1], pen, Some(&mut g));
            stage_g[k] = g;
        }
        // Backward pass: lam = dJ / d zeta_{k+1}.
        let mut lam = stage_g[n - 1];
        for k in (0..n).rev() {
            let s = &states[k];
            let (delta, a) = (u[2 * k], u[2 * k + 1]);
            let t = delta.tan();
            let sec2 = 1.0 + t * t;
            let phi_m = s.yaw + hm * s.v * t / l;
            let v_m = s.v + hm * a;
            let (sm, cm) = phi_m.sin_cos();
            // Sensitivity of (x+, y+) to the midpoint heading, and to the midpoint speed.
            let g_phim = h * v_m * (lam[1] * cm - lam[0] * sm);
            let g_vm = h * (lam[0] * cm + lam[1] * sm);
            // Inputs.
            grad[2 * k] += g_phim * hm * s.v * sec2 / l + lam[2] * h * v_m * sec2 / l;
            grad[2 * k + 1] += g_vm * hm + lam[2] * h * hm * t / l + lam[3] * h;
            if k == 0 {
                break;
            }
            // Previous state: lam_k = A^T lam_{k+1} + d l_k / d zeta_k.
            let prev = [
                lam[0],
                lam[1],
                g_phim + lam[2],
                g_vm + g_phim * hm * t / l + lam[2] * h * t / l + lam[3],
            ];
            let sg = stage_g[k - 1];
            lam = [
                prev[0] + sg[0],
                prev[1] + sg[1],
                prev[2] + sg[2],
                prev[3] + sg[3],
            ];
        }
    }

    /// `F1(u) = (x_k, y_k, v_k)_{k=1..Np}`.
    pub fn state_bound_map(states: &[State], out: &mut [f64]) {
        for (k, s) in states.iter().skip(1).enumerate() {
            out[3 * k] = s.x;
            out[3 * k + 1] = s.y;
            out[3 * k + 2] = s.v;
        }
    }

    /// Largest violation of the state bounds over `zeta_1..zeta_Np`.
    pub fn max_violation(&self, states: &[State]) -> f64 {
        let mut worst: f64 = 0.0;
        for s in states.iter().skip(1) {
            for (j, v) in [s.x, s.y, s.v].into_iter().enumerate() {
                worst = worst.max(self.lo[j] - v).max(v - self.hi[j]);
            }
        }
        worst
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    type Fixture = (Vec<[f64; 3]>, Vec<f64>, Vec<Vec<[f64; 2]>>);

    fn fixture() -> Fixture {
        let n = 8;
        let refs = (1..=n)
            .map(|k| [0.1 * k as f64, 0.02 * k as f64, 0.3 + 0.05 * k as f64])
            .collect();
        let v = vec![1.0; n];
        let obs = vec![(1..=n).map(|k| [1.0 - 0.03 * k as f64, 0.2]).collect()];
        (refs, v, obs)
    }

    #[test]
    fn gradient_matches_finite_differences() {
        let (refs, v_refs, obs) = fixture();
        let n = refs.len();
        let w = Weights {
            q1: [10.0, 7.0, 3.0],
            q2: [1.0, 2.0, 0.5],
            r1: [0.1, 0.2],
            r2: [0.01, 0.5],
            q_speed: 0.3,
            obstacle: 10.0,
            eps2: 0.05 * 0.05,
            n_input_terms: n,
        };
        let ocp = Ocp {
            ts: 0.1,
            wheelbase: 0.319,
            x0: State::new(0.05, -0.1, 0.2, 0.4),
            u_prev: [0.05, 0.3],
            refs: &refs,
            v_refs: &v_refs,
            obstacles: &obs,
            w,
            lo: [-1.0, -1.0, -0.5],
            hi: [0.5, 0.05, 0.6],
        };
        let u: Vec<f64> = (0..2 * n).map(|i| 0.3 * ((i as f64) * 0.7).sin()).collect();
        let y: Vec<f64> = (0..3 * n).map(|i| 0.2 * ((i as f64) * 1.3).cos()).collect();
        for pen in [None, Some((50.0, y.as_slice())), Some((0.5, y.as_slice()))] {
            let mut g = vec![0.0; 2 * n];
            ocp.gradient(&u, pen, &mut g);
            for i in 0..2 * n {
                let hstep = 1e-6;
                let mut up = u.clone();
                up[i] += hstep;
                let mut dn = u.clone();
                dn[i] -= hstep;
                let fd = (ocp.cost(&up, pen) - ocp.cost(&dn, pen)) / (2.0 * hstep);
                assert!(
                    (fd - g[i]).abs() <= 1e-5 * (1.0 + fd.abs()),
                    "component {i}: fd {fd} vs adjoint {}",
                    g[i]
                );
            }
        }
        // The penalty vanishes on feasible states with y = 0.
        let zero = vec![0.0; 3 * n];
        let u0 = vec![0.0; 2 * n];
        let feasible = Ocp {
            lo: [-10.0; 3],
            hi: [10.0; 3],
            ..ocp
        };
        assert_eq!(
            feasible.cost(&u0, None),
            feasible.cost(&u0, Some((100.0, &zero)))
        );
    }
}
