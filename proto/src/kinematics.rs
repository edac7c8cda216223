//! The kinematic bicycle model and its improved-Euler (midpoint) discretisation — the dynamics
//! constraint of the paper's eq. (mpc):
//!
//! `zeta_k = zeta_{k-1} + Ts * f(zeta_{k-1} + Ts/2 * f(zeta_{k-1}, u_k), u_k)`
//!
//! with state `zeta = [x, y, phi, v]` (rear-axle centre), input `u = [delta, a]` and
//! `f = [v cos phi, v sin phi, v tan(delta) / l_w, a]`.

use crate::pose::Pose;
use serde::{Deserialize, Serialize};

/// Vehicle state: rear-axle position, heading and signed speed (negative = reverse gear).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
pub struct State {
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
    pub v: f64,
}

/// Control input: steering angle (rad) and longitudinal acceleration (m/s^2).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
pub struct Control {
    pub steer: f64,
    pub accel: f64,
}

impl State {
    pub const fn new(x: f64, y: f64, yaw: f64, v: f64) -> Self {
        Self { x, y, yaw, v }
    }

    pub fn from_pose(p: Pose, v: f64) -> Self {
        Self::new(p.x, p.y, p.yaw, v)
    }

    pub fn pose(&self) -> Pose {
        Pose::new(self.x, self.y, self.yaw)
    }

    pub fn to_array(&self) -> [f64; 4] {
        [self.x, self.y, self.yaw, self.v]
    }

    pub fn from_array(a: [f64; 4]) -> Self {
        Self::new(a[0], a[1], a[2], a[3])
    }
}

/// Continuous-time kinematic bicycle `f(zeta, u)`.
pub fn derivative(s: &State, u: &Control, wheelbase: f64) -> [f64; 4] {
    let (sin, cos) = s.yaw.sin_cos();
    [s.v * cos, s.v * sin, s.v * u.steer.tan() / wheelbase, u.accel]
}

/// One improved-Euler (midpoint) step of length `dt`, exactly the paper's eq. (mpc):
/// `x+ = x + dt (v + dt/2 a) cos(phi + dt/2 v tan(delta)/l_w)`, likewise `y`,
/// `phi+ = phi + dt (v + dt/2 a) tan(delta)/l_w`, `v+ = v + dt a`.
/// The heading is not wrapped (trajectories keep it continuous).
pub fn step(s: &State, u: &Control, dt: f64, wheelbase: f64) -> State {
    let k1 = derivative(s, u, wheelbase);
    let mid = State::new(
        s.x + 0.5 * dt * k1[0],
        s.y + 0.5 * dt * k1[1],
        s.yaw + 0.5 * dt * k1[2],
        s.v + 0.5 * dt * k1[3],
    );
    let k2 = derivative(&mid, u, wheelbase);
    State::new(s.x + dt * k2[0], s.y + dt * k2[1], s.yaw + dt * k2[2], s.v + dt * k2[3])
}

/// Roll the model forward over a control sequence, returning `controls.len() + 1` states
/// (the initial one first).
pub fn rollout(s0: &State, controls: &[Control], dt: f64, wheelbase: f64) -> Vec<State> {
    let mut out = Vec::with_capacity(controls.len() + 1);
    out.push(*s0);
    let mut s = *s0;
    for u in controls {
        s = step(&s, u, dt, wheelbase);
        out.push(s);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    const L: f64 = 0.319;

    #[test]
    fn straight_line_is_exact() {
        // Constant acceleration along a straight line: x = v0 t + a t^2 / 2 exactly (midpoint rule
        // integrates a linear speed exactly).
        let mut s = State::new(1.0, 2.0, 0.3, 0.5);
        let u = Control { steer: 0.0, accel: 1.2 };
        let dt = 0.1;
        for _ in 0..20 {
            s = step(&s, &u, dt, L);
        }
        let t: f64 = 2.0;
        let d = 0.5 * t + 0.5 * 1.2 * t * t;
        assert!((s.x - (1.0 + d * 0.3f64.cos())).abs() < 1e-12);
        assert!((s.y - (2.0 + d * 0.3f64.sin())).abs() < 1e-12);
        assert!((s.v - (0.5 + 1.2 * t)).abs() < 1e-12);
        assert!((s.yaw - 0.3).abs() < 1e-15);
    }

    /// Closed-form circle: constant speed and steering turn the rear axle on a circle of radius
    /// R = l_w / tan(delta) at yaw rate omega = v / R.
    fn circle(t: f64, v: f64, delta: f64) -> State {
        let r = L / delta.tan();
        let w = v / r;
        State::new(r * (w * t).sin(), r * (1.0 - (w * t).cos()), w * t, v)
    }

    #[test]
    fn circle_matches_closed_form_with_second_order_convergence() {
        let (v, delta, t_end) = (1.0, 0.3, 3.0);
        let exact = circle(t_end, v, delta);
        let mut errs = vec![];
        for &dt in &[0.1, 0.05, 0.025] {
            let n = (t_end / dt).round() as usize;
            let controls = vec![Control { steer: delta, accel: 0.0 }; n];
            let s = *rollout(&State::new(0.0, 0.0, 0.0, v), &controls, dt, L).last().unwrap();
            // Heading is exact for constant speed; position error is O(dt^2) globally.
            assert!((s.yaw - exact.yaw).abs() < 1e-12);
            errs.push((s.x - exact.x).hypot(s.y - exact.y));
        }
        assert!(errs[0] < 5e-3, "error at dt=0.1: {}", errs[0]);
        for w in errs.windows(2) {
            let order = (w[0] / w[1]).log2();
            assert!((order - 2.0).abs() < 0.2, "observed order {order}");
        }
    }

    #[test]
    fn reverse_gear_moves_backwards() {
        let s = step(&State::new(0.0, 0.0, 0.0, -1.0), &Control { steer: 0.2, accel: 0.0 }, 0.1, L);
        assert!(s.x < 0.0);
        // Reversing with left steering turns the heading clockwise.
        assert!(s.yaw < 0.0);
    }
}
