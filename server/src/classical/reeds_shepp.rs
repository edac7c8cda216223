//! Reeds–Shepp curves: shortest paths of a car that drives forwards and backwards with a bounded
//! turning radius `r` (Reeds & Shepp 1990), in the formulation of OMPL's `ReedsSheppStateSpace`
//! (which fixes the paper's typos in formulas 8.3/8.4 and 8.11).
//!
//! The 48 words of the paper come in nine families; each is evaluated from a few base formulas
//! with the *timeflip* (drive the word backwards: `(x, y, phi) -> (-x, y, -phi)`, all lengths
//! negated), *reflect* (mirror: `(x, y, phi) -> (x, -y, -phi)`, left and right swapped) and
//! *backwards* (read the word in reverse order) symmetries:
//!
//! | family | words | formula |
//! |---|---|---|
//! | C S C (same and opposite turns) | 8 | 8.1, 8.2 |
//! | C\|C\|C, C\|C C, C C\|C | 12 | 8.3, 8.4 (one formula, the sign of the last arc picks the word) |
//! | C C_u\|C_u C, C\|C_u C_u\|C | 8 | 8.7, 8.8 |
//! | C\|C_{pi/2} S C, C S C_{pi/2}\|C | 16 | 8.9, 8.10 |
//! | C\|C_{pi/2} S C_{pi/2}\|C | 4 | 8.11 |
//!
//! [`candidates`] returns every feasible word for a pair of poses, [`shortest_path`] the shortest.
//! Lengths are in metres; a segment's length is negative when it is driven in reverse.

use crate::classical::reference_path::{Gear, PathPoint};
use rstp_proto::pose::wrap_angle;
use rstp_proto::Pose;
use std::f64::consts::{FRAC_PI_2, PI, TAU};
use std::fmt;

/// Tolerance of the sign tests on the unit-radius parameters (as in OMPL).
const ZERO: f64 = 10.0 * f64::EPSILON;

/// The steering of one segment.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Steer {
    /// Full lock to the left (counter-clockwise when driving forwards).
    Left,
    Straight,
    /// Full lock to the right.
    Right,
}

impl Steer {
    /// Curvature sign: +1 left, 0 straight, -1 right.
    pub fn sign(self) -> f64 {
        match self {
            Steer::Left => 1.0,
            Steer::Straight => 0.0,
            Steer::Right => -1.0,
        }
    }

    fn letter(self) -> char {
        match self {
            Steer::Left => 'L',
            Steer::Straight => 'S',
            Steer::Right => 'R',
        }
    }

    fn mirrored(self) -> Self {
        match self {
            Steer::Left => Steer::Right,
            Steer::Straight => Steer::Straight,
            Steer::Right => Steer::Left,
        }
    }
}

/// One segment of a Reeds–Shepp path: an arc of radius `r` or a straight line.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Segment {
    pub steer: Steer,
    /// Signed arc length (m): negative in reverse.
    pub length: f64,
}

impl Segment {
    pub fn gear(&self) -> Gear {
        if self.length < 0.0 {
            Gear::Reverse
        } else {
            Gear::Forward
        }
    }
}

/// The family a word belongs to (the column "formula" of the module table).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Family {
    Csc,
    Ccc,
    Cccc,
    Ccsc,
    Ccscc,
}

/// A Reeds–Shepp path: up to five segments driven one after the other with turning radius
/// `radius`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RsPath {
    segments: [Segment; 5],
    len: usize,
    pub family: Family,
    pub radius: f64,
}

impl RsPath {
    fn new(family: Family, steers: &[Steer], params: &[f64], radius: f64) -> Self {
        let mut segments = [Segment { steer: Steer::Straight, length: 0.0 }; 5];
        let len = steers.len().min(params.len()).min(5);
        for i in 0..len {
            segments[i] = Segment { steer: steers[i], length: params[i] * radius };
        }
        Self { segments, len, family, radius }
    }

    /// The segments (zero-length ones included, as the formulas produce them).
    pub fn segments(&self) -> &[Segment] {
        &self.segments[..self.len]
    }

    /// Total length (m).
    pub fn length(&self) -> f64 {
        self.segments().iter().map(|s| s.length.abs()).sum()
    }

    /// Length driven in reverse (m).
    pub fn reverse_length(&self) -> f64 {
        self.segments().iter().filter(|s| s.length < 0.0).map(|s| -s.length).sum()
    }

    /// Segments longer than `eps` metres (the ones actually driven).
    pub fn driven_segments(&self, eps: f64) -> impl Iterator<Item = &Segment> {
        self.segments().iter().filter(move |s| s.length.abs() > eps)
    }

    /// Gear of the first driven segment (forward for an empty path).
    pub fn first_gear(&self) -> Gear {
        self.driven_segments(1e-9).next().map(Segment::gear).unwrap_or(Gear::Forward)
    }

    /// Number of changes of direction between consecutive driven segments.
    pub fn gear_shifts(&self) -> usize {
        let gears: Vec<Gear> = self.driven_segments(1e-9).map(Segment::gear).collect();
        gears.windows(2).filter(|w| w[0] != w[1]).count()
    }

    /// The word with the direction of each segment, e.g. `L+R-S-L-` (zero-length segments keep
    /// the sign the formula gave them: `+` for exactly zero).
    pub fn word(&self) -> String {
        let mut s = String::new();
        for seg in self.segments() {
            s.push(seg.steer.letter());
            s.push(if seg.length < 0.0 { '-' } else { '+' });
        }
        s
    }

    /// The pose after driving the path from `start`.
    pub fn end_pose(&self, start: &Pose) -> Pose {
        self.segments().iter().fold(*start, |p, s| advance(&p, s.steer, s.length, self.radius))
    }

    /// The pose after driving arc length `s` (m, `0 ..= length()`) along the path from `start`.
    pub fn pose_at(&self, start: &Pose, s: f64) -> Pose {
        let mut left = s.max(0.0);
        let mut p = *start;
        for seg in self.segments() {
            let l = seg.length.abs();
            if left <= l {
                return advance(&p, seg.steer, left * seg.length.signum(), self.radius);
            }
            p = advance(&p, seg.steer, seg.length, self.radius);
            left -= l;
        }
        p
    }

    /// Sample the path from `start` into poses at most `step` metres of arc apart, each labelled
    /// with the gear that reaches it (the first with the gear of the first driven segment). Every
    /// segment's end point is included (so gear shifts are points of their own) and the last
    /// point is the end of the path. Headings are continuous (not wrapped).
    pub fn sample(&self, start: &Pose, step: f64) -> Vec<PathPoint> {
        let step = if step.is_finite() && step > 1e-6 { step } else { 0.02 };
        let mut out = Vec::with_capacity((self.length() / step) as usize + self.len + 2);
        out.push(PathPoint { x: start.x, y: start.y, yaw: start.yaw, gear: self.first_gear() });
        let mut p = *start;
        for seg in self.driven_segments(1e-9) {
            let n = (seg.length.abs() / step).ceil().max(1.0) as usize;
            let gear = seg.gear();
            for k in 1..=n {
                let q = advance(&p, seg.steer, seg.length * k as f64 / n as f64, self.radius);
                out.push(PathPoint { x: q.x, y: q.y, yaw: q.yaw, gear });
            }
            p = advance(&p, seg.steer, seg.length, self.radius);
        }
        out
    }
}

impl fmt::Display for RsPath {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{} (", self.word())?;
        for (i, s) in self.segments().iter().enumerate() {
            if i > 0 {
                write!(f, ", ")?;
            }
            write!(f, "{:.4}", s.length)?;
        }
        write!(f, "; {:.4} m)", self.length())
    }
}

/// Drive `length` metres (signed) with steering `steer` at turning radius `r` from `p`
/// (closed form; the heading is not wrapped).
pub fn advance(p: &Pose, steer: Steer, length: f64, r: f64) -> Pose {
    match steer {
        Steer::Straight => Pose::new(p.x + length * p.yaw.cos(), p.y + length * p.yaw.sin(), p.yaw),
        Steer::Left => {
            let a = length / r;
            let yaw = p.yaw + a;
            Pose::new(p.x + r * (yaw.sin() - p.yaw.sin()), p.y + r * (p.yaw.cos() - yaw.cos()), yaw)
        }
        Steer::Right => {
            let a = length / r;
            let yaw = p.yaw - a;
            Pose::new(p.x + r * (p.yaw.sin() - yaw.sin()), p.y + r * (yaw.cos() - p.yaw.cos()), yaw)
        }
    }
}

// ---------------------------------------------------------------------------------------------
// The formulas (unit turning radius; (x, y, phi) is the goal in the start's frame).

/// Angle into [-pi, pi] (OMPL's `mod2pi`).
fn mod2pi(x: f64) -> f64 {
    let v = x % TAU;
    if v < -PI {
        v + TAU
    } else if v > PI {
        v - TAU
    } else {
        v
    }
}

fn polar(x: f64, y: f64) -> (f64, f64) {
    (x.hypot(y), y.atan2(x))
}

fn tau_omega(u: f64, v: f64, xi: f64, eta: f64, phi: f64) -> (f64, f64) {
    let delta = mod2pi(u - v);
    let a = u.sin() - delta.sin();
    let b = u.cos() - delta.cos() - 1.0;
    let t1 = (eta * a - xi * b).atan2(xi * a + eta * b);
    let t2 = 2.0 * (delta.cos() - v.cos() - u.cos()) + 3.0;
    let tau = if t2 < 0.0 { mod2pi(t1 + PI) } else { mod2pi(t1) };
    let omega = mod2pi(tau - u + v - phi);
    (tau, omega)
}

/// An angle with its sine and cosine, computed once for all the formulas.
#[derive(Clone, Copy)]
struct Angle {
    a: f64,
    s: f64,
    c: f64,
}

impl Angle {
    fn new(a: f64) -> Self {
        Self { a, s: a.sin(), c: a.cos() }
    }
}

/// 8.1: L+ S+ L+.
fn lp_sp_lp(x: f64, y: f64, ph: &Angle) -> Option<(f64, f64, f64)> {
    let (phi, sphi, cphi) = (ph.a, ph.s, ph.c);
    let (u, t) = polar(x - sphi, y - 1.0 + cphi);
    if t >= -ZERO {
        let v = mod2pi(phi - t);
        if v >= -ZERO {
            return Some((t, u, v));
        }
    }
    None
}

/// 8.2: L+ S+ R+.
fn lp_sp_rp(x: f64, y: f64, ph: &Angle) -> Option<(f64, f64, f64)> {
    let (phi, sphi, cphi) = (ph.a, ph.s, ph.c);
    let (u1, t1) = polar(x + sphi, y - 1.0 - cphi);
    let u1 = u1 * u1;
    if u1 >= 4.0 {
        let u = (u1 - 4.0).sqrt();
        let theta = 2.0f64.atan2(u);
        let t = mod2pi(t1 + theta);
        let v = mod2pi(t - phi);
        if t >= -ZERO && v >= -ZERO {
            return Some((t, u, v));
        }
    }
    None
}

/// 8.3 / 8.4: L+ R- L (the last arc either way).
fn lp_rm_l(x: f64, y: f64, ph: &Angle) -> Option<(f64, f64, f64)> {
    let (phi, sphi, cphi) = (ph.a, ph.s, ph.c);
    let (xi, eta) = (x - sphi, y - 1.0 + cphi);
    let (u1, theta) = polar(xi, eta);
    if u1 <= 4.0 {
        let u = -2.0 * (0.25 * u1).asin();
        let t = mod2pi(theta + 0.5 * u + PI);
        let v = mod2pi(phi - t + u);
        if t >= -ZERO && u <= ZERO {
            return Some((t, u, v));
        }
    }
    None
}

/// 8.7: L+ R+_u L-_u R-.
fn lp_rup_lum_rm(x: f64, y: f64, ph: &Angle) -> Option<(f64, f64, f64)> {
    let (phi, sphi, cphi) = (ph.a, ph.s, ph.c);
    let (xi, eta) = (x + sphi, y - 1.0 - cphi);
    let rho = 0.25 * (2.0 + xi.hypot(eta));
    if rho <= 1.0 {
        let u = rho.acos();
        let (t, v) = tau_omega(u, -u, xi, eta, phi);
        if t >= -ZERO && v <= ZERO {
            return Some((t, u, v));
        }
    }
    None
}

/// 8.8: L+ R-_u L-_u R+.
fn lp_rum_lum_rp(x: f64, y: f64, ph: &Angle) -> Option<(f64, f64, f64)> {
    let (phi, sphi, cphi) = (ph.a, ph.s, ph.c);
    let (xi, eta) = (x + sphi, y - 1.0 - cphi);
    let rho = (20.0 - xi * xi - eta * eta) / 16.0;
    if (0.0..=1.0).contains(&rho) {
        let u = -rho.acos();
        if u >= -0.5 * PI {
            let (t, v) = tau_omega(u, u, xi, eta, phi);
            if t >= -ZERO && v >= -ZERO {
                return Some((t, u, v));
            }
        }
    }
    None
}

/// 8.9: L+ R-_{pi/2} S- L-.
fn lp_rm_sm_lm(x: f64, y: f64, ph: &Angle) -> Option<(f64, f64, f64)> {
    let (phi, sphi, cphi) = (ph.a, ph.s, ph.c);
    let (xi, eta) = (x - sphi, y - 1.0 + cphi);
    let (rho, theta) = polar(xi, eta);
    if rho >= 2.0 {
        let r = (rho * rho - 4.0).sqrt();
        let u = 2.0 - r;
        let t = mod2pi(theta + r.atan2(-2.0));
        let v = mod2pi(phi - 0.5 * PI - t);
        if t >= -ZERO && u <= ZERO && v <= ZERO {
            return Some((t, u, v));
        }
    }
    None
}

/// 8.10: L+ R-_{pi/2} S- R-.
fn lp_rm_sm_rm(x: f64, y: f64, ph: &Angle) -> Option<(f64, f64, f64)> {
    let (phi, sphi, cphi) = (ph.a, ph.s, ph.c);
    let (xi, eta) = (x + sphi, y - 1.0 - cphi);
    let (rho, theta) = polar(-eta, xi);
    if rho >= 2.0 {
        let t = theta;
        let u = 2.0 - rho;
        let v = mod2pi(t + 0.5 * PI - phi);
        if t >= -ZERO && u <= ZERO && v <= ZERO {
            return Some((t, u, v));
        }
    }
    None
}

/// 8.11: L+ R-_{pi/2} S- L-_{pi/2} R+.
fn lp_rm_slm_rp(x: f64, y: f64, ph: &Angle) -> Option<(f64, f64, f64)> {
    let (phi, sphi, cphi) = (ph.a, ph.s, ph.c);
    let (xi, eta) = (x + sphi, y - 1.0 - cphi);
    let (rho, _) = polar(xi, eta);
    if rho >= 2.0 {
        let u = 4.0 - (rho * rho - 4.0).sqrt();
        if u <= ZERO {
            let t = mod2pi(((4.0 - u) * xi - 2.0 * eta).atan2(-2.0 * xi + (u - 4.0) * eta));
            let v = mod2pi(t - phi);
            if t >= -ZERO && v >= -ZERO {
                return Some((t, u, v));
            }
        }
    }
    None
}

use Steer::{Left as L, Right as R, Straight as S};

type Formula = fn(f64, f64, &Angle) -> Option<(f64, f64, f64)>;

/// Evaluate a base formula under the four symmetries (identity, timeflip, reflect, both) and report
/// each feasible word with its unit-radius parameters. `build` turns `(t, u, v)` into the
/// segment parameters of the base word; `steers` is the base word (reflection swaps L and R).
fn four_ways(
    x: f64,
    y: f64,
    phi: &[Angle; 2],
    f: Formula,
    steers: &[Steer],
    build: impl Fn(f64, f64, f64) -> [f64; 5],
    emit: &mut impl FnMut(&[Steer], &[f64]),
) {
    let n = steers.len();
    let mut mirrored = [S; 5];
    for (m, s) in mirrored.iter_mut().zip(steers) {
        *m = s.mirrored();
    }
    let cases: [(f64, f64, &Angle, bool, bool); 4] =
        [(x, y, &phi[0], false, false), (-x, y, &phi[1], true, false), (x, -y, &phi[1], false, true), (-x, -y, &phi[0], true, true)];
    for (cx, cy, cphi, flip, reflect) in cases {
        if let Some((t, u, v)) = f(cx, cy, cphi) {
            let mut p = build(t, u, v);
            if flip {
                for q in &mut p {
                    *q = -*q;
                }
            }
            let word = if reflect { &mirrored[..n] } else { steers };
            emit(word, &p[..n]);
        }
    }
}

/// Every feasible word for the unit-radius problem: calls `emit(family, steers, params)`.
fn enumerate(x: f64, y: f64, phi: f64, emit: &mut impl FnMut(Family, &[Steer], &[f64])) {
    let h = FRAC_PI_2;
    // Backwards: the goal seen from the goal's frame with time reversed.
    // The formulas see phi and -phi (the symmetries): their sines and cosines once.
    let phi = &[Angle::new(phi), Angle::new(-phi)];
    let (c, s) = (phi[0].c, phi[0].s);
    let (xb, yb) = (x * c + y * s, x * s - y * c);

    {
        let mut em = |st: &[Steer], p: &[f64]| emit(Family::Csc, st, p);
        four_ways(x, y, phi, lp_sp_lp, &[L, S, L], |t, u, v| [t, u, v, 0.0, 0.0], &mut em);
        four_ways(x, y, phi, lp_sp_rp, &[L, S, R], |t, u, v| [t, u, v, 0.0, 0.0], &mut em);
    }
    {
        let mut em = |st: &[Steer], p: &[f64]| emit(Family::Ccc, st, p);
        four_ways(x, y, phi, lp_rm_l, &[L, R, L], |t, u, v| [t, u, v, 0.0, 0.0], &mut em);
        four_ways(xb, yb, phi, lp_rm_l, &[L, R, L], |t, u, v| [v, u, t, 0.0, 0.0], &mut em);
    }
    {
        let mut em = |st: &[Steer], p: &[f64]| emit(Family::Cccc, st, p);
        four_ways(x, y, phi, lp_rup_lum_rm, &[L, R, L, R], |t, u, v| [t, u, -u, v, 0.0], &mut em);
        four_ways(x, y, phi, lp_rum_lum_rp, &[L, R, L, R], |t, u, v| [t, u, u, v, 0.0], &mut em);
    }
    {
        let mut em = |st: &[Steer], p: &[f64]| emit(Family::Ccsc, st, p);
        four_ways(x, y, phi, lp_rm_sm_lm, &[L, R, S, L], |t, u, v| [t, -h, u, v, 0.0], &mut em);
        four_ways(x, y, phi, lp_rm_sm_rm, &[L, R, S, R], |t, u, v| [t, -h, u, v, 0.0], &mut em);
        four_ways(xb, yb, phi, lp_rm_sm_lm, &[L, S, R, L], |t, u, v| [v, u, -h, t, 0.0], &mut em);
        four_ways(xb, yb, phi, lp_rm_sm_rm, &[R, S, R, L], |t, u, v| [v, u, -h, t, 0.0], &mut em);
    }
    {
        let mut em = |st: &[Steer], p: &[f64]| emit(Family::Ccscc, st, p);
        four_ways(x, y, phi, lp_rm_slm_rp, &[L, R, S, L, R], |t, u, v| [t, -h, u, -h, v], &mut em);
    }
}

/// The goal in the start's frame, scaled to a unit turning radius.
fn relative(start: &Pose, goal: &Pose, r: f64) -> (f64, f64, f64) {
    let (dx, dy) = (goal.x - start.x, goal.y - start.y);
    let (s, c) = start.yaw.sin_cos();
    ((c * dx + s * dy) / r, (-s * dx + c * dy) / r, goal.yaw - start.yaw)
}

fn valid_radius(r: f64) -> bool {
    r.is_finite() && r > 0.0
}

/// Every feasible Reeds–Shepp word from `start` to `goal` at turning radius `r` (m), each with its
/// segment lengths (44 formula evaluations covering the 48 words; a word can appear more than once
/// when the formulas overlap). Empty for a non-positive or non-finite radius or poses.
pub fn candidates(start: &Pose, goal: &Pose, r: f64) -> Vec<RsPath> {
    let mut out = Vec::with_capacity(24);
    if !valid_radius(r) || !start.is_finite() || !goal.is_finite() {
        return out;
    }
    let (x, y, phi) = relative(start, goal, r);
    enumerate(x, y, phi, &mut |fam, st, p| out.push(RsPath::new(fam, st, p, r)));
    out
}

/// [`candidates`] and [`shortest_length`] of the same two poses from one enumeration of the words
/// (each exactly what its own function gives).
pub fn candidates_and_shortest_length(start: &Pose, goal: &Pose, r: f64) -> (Vec<RsPath>, f64) {
    let mut out = Vec::with_capacity(24);
    if !valid_radius(r) || !start.is_finite() || !goal.is_finite() {
        return (out, f64::INFINITY);
    }
    let (x, y, phi) = relative(start, goal, r);
    let mut best = f64::INFINITY;
    enumerate(x, y, phi, &mut |fam, st, p| {
        let l: f64 = p.iter().map(|q| q.abs()).sum();
        best = best.min(l);
        out.push(RsPath::new(fam, st, p, r));
    });
    (out, best * r)
}

/// The shortest Reeds–Shepp path from `start` to `goal` at turning radius `r` (m). `None` only
/// for a non-positive or non-finite radius or poses (some word always exists otherwise).
pub fn shortest_path(start: &Pose, goal: &Pose, r: f64) -> Option<RsPath> {
    if !valid_radius(r) || !start.is_finite() || !goal.is_finite() {
        return None;
    }
    let (x, y, phi) = relative(start, goal, r);
    let mut best: Option<(f64, RsPath)> = None;
    enumerate(x, y, phi, &mut |fam, st, p| {
        let l: f64 = p.iter().map(|q| q.abs()).sum();
        if best.as_ref().is_none_or(|b| l < b.0) {
            best = Some((l, RsPath::new(fam, st, p, r)));
        }
    });
    best.map(|(_, path)| path)
}

/// Length (m) of the shortest Reeds–Shepp path (`f64::INFINITY` for invalid input).
pub fn shortest_length(start: &Pose, goal: &Pose, r: f64) -> f64 {
    if !valid_radius(r) || !start.is_finite() || !goal.is_finite() {
        return f64::INFINITY;
    }
    let (x, y, phi) = relative(start, goal, r);
    let mut best = f64::INFINITY;
    enumerate(x, y, phi, &mut |_, _, p| {
        let l: f64 = p.iter().map(|q| q.abs()).sum();
        best = best.min(l);
    });
    best * r
}

/// Headings along a sampled path made continuous (each differs from the previous by less than pi).
pub fn unwrap_headings(points: &mut [PathPoint]) {
    for i in 1..points.len() {
        let prev = points[i - 1].yaw;
        points[i].yaw = prev + wrap_angle(points[i].yaw - prev);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use std::collections::HashSet;

    fn close(a: &Pose, b: &Pose, tol: f64) -> bool {
        (a.x - b.x).abs() < tol && (a.y - b.y).abs() < tol && wrap_angle(a.yaw - b.yaw).abs() < tol
    }

    fn random_pose(rng: &mut ChaCha8Rng, span: f64) -> Pose {
        Pose::new(rng.random_range(-span..span), rng.random_range(-span..span), rng.random_range(-PI..PI))
    }

    #[test]
    fn mod2pi_range() {
        for k in -20..20 {
            let a = k as f64 * 0.77;
            let m = mod2pi(a);
            assert!((-PI..=PI).contains(&m));
            assert!(wrap_angle(m - a).abs() < 1e-9);
        }
    }

    #[test]
    fn every_candidate_lands_on_the_goal_and_the_shortest_is_the_minimum() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for _ in 0..3000 {
            let start = random_pose(&mut rng, 3.0);
            let goal = random_pose(&mut rng, 3.0);
            let r = rng.random_range(0.3..2.0);
            let all = candidates(&start, &goal, r);
            assert!(!all.is_empty());
            for c in &all {
                let end = c.end_pose(&start);
                assert!(close(&end, &goal, 1e-7), "{c} from {start:?} ends at {end:?}, not {goal:?}");
            }
            // One enumeration gives both, bit for bit (the planner's lazy heuristic and its shot).
            let (words, shortest) = candidates_and_shortest_length(&start, &goal, r);
            assert_eq!(words, all);
            assert_eq!(shortest.to_bits(), shortest_length(&start, &goal, r).to_bits());
            let best = shortest_path(&start, &goal, r).unwrap();
            let min = all.iter().map(RsPath::length).fold(f64::INFINITY, f64::min);
            assert!((best.length() - min).abs() < 1e-12, "shortest {} vs min {min}", best.length());
            assert!((shortest_length(&start, &goal, r) - min).abs() < 1e-9);
            assert!(close(&best.end_pose(&start), &goal, 1e-7));
        }
    }

    #[test]
    fn all_48_words_occur() {
        // Classify every candidate whose segments are all clearly non-zero by its signed word.
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let mut words = HashSet::new();
        for _ in 0..40_000 {
            let goal = random_pose(&mut rng, 6.0);
            for c in candidates(&Pose::default(), &goal, 1.0) {
                if c.segments().iter().all(|s| s.length.abs() > 1e-3) {
                    words.insert(c.word());
                }
            }
        }
        // The nine families of the paper, 48 words.
        let mut expected = HashSet::new();
        let base: &[&str] = &[
            "L+R-L+",
            "L+R-L-",
            "L-R-L+", // C|C|C, C|CC, CC|C
            "L+S+L+",
            "L+S+R+", // CSC
            "L+R+L-R-",
            "L+R-L-R+", // CC_u|C_uC, C|C_uC_u|C
            "L+R-S-L-",
            "L+R-S-R-",
            "L-S-R-L+",
            "R-S-R-L+",   // C|C_{pi/2}SC, CSC_{pi/2}|C
            "L+R-S-L-R+", // C|C_{pi/2}SC_{pi/2}|C
        ];
        let flip = |w: &str| {
            w.chars()
                .map(|c| match c {
                    '+' => '-',
                    '-' => '+',
                    o => o,
                })
                .collect::<String>()
        };
        let mirror = |w: &str| {
            w.chars()
                .map(|c| match c {
                    'L' => 'R',
                    'R' => 'L',
                    o => o,
                })
                .collect::<String>()
        };
        for w in base {
            for v in [w.to_string(), flip(w), mirror(w), mirror(&flip(w))] {
                expected.insert(v);
            }
        }
        assert_eq!(expected.len(), 48);
        let missing: Vec<_> = expected.difference(&words).collect();
        let extra: Vec<_> = words.difference(&expected).collect();
        assert!(missing.is_empty(), "words never produced: {missing:?}");
        assert!(extra.is_empty(), "words outside the 48: {extra:?}");
    }

    /// Random paths of the 48 words (random segment lengths, the constrained arcs honoured):
    /// the shortest Reeds–Shepp path to where such a path ends can never be longer than it.
    /// Near-optimal random paths occur often enough that a missing or wrong family fails this.
    #[test]
    fn never_longer_than_a_random_path_to_the_same_pose() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let h = FRAC_PI_2;
        let mut tight = 0;
        for i in 0..40_000 {
            let a = rng.random_range(0.0..PI);
            let b = rng.random_range(0.0..PI);
            let u = rng.random_range(0.0..FRAC_PI_2);
            let s = rng.random_range(0.0..3.0);
            let (word, params): (Vec<Steer>, Vec<f64>) = match i % 9 {
                0 => (vec![L, S, L], vec![a, s, b]),
                1 => (vec![L, S, R], vec![a, s, b]),
                2 => (vec![L, R, L], vec![a, -b, rng.random_range(0.0..PI)]),
                3 => (vec![L, R, L], vec![a, -b, -rng.random_range(0.0..PI)]),
                4 => (vec![L, R, L, R], vec![a, u, -u, -b]),
                5 => (vec![L, R, L, R], vec![a, -u, -u, b]),
                6 => (vec![L, R, S, L], vec![a, -h, -s, -b]),
                7 => (vec![L, R, S, R], vec![a, -h, -s, -b]),
                _ => (vec![L, R, S, L, R], vec![a, -h, -s, -h, b]),
            };
            let mut params = params;
            let mut word = word;
            if rng.random_bool(0.5) {
                params.iter_mut().for_each(|p| *p = -*p);
            }
            if rng.random_bool(0.5) {
                word.iter_mut().for_each(|w| *w = w.mirrored());
            }
            if rng.random_bool(0.5) {
                word.reverse();
                params.reverse();
            }
            let r = 0.75;
            let path = RsPath::new(Family::Csc, &word, &params, r);
            let start = random_pose(&mut rng, 2.0);
            let goal = path.end_pose(&start);
            let best = shortest_length(&start, &goal, r);
            assert!(best <= path.length() + 1e-7, "{path}: shortest found {best}");
            if best > path.length() - 1e-6 {
                tight += 1;
            }
        }
        // Many random paths are themselves optimal: the bound is attained, not vacuous.
        assert!(tight > 2000, "only {tight} tight cases");
    }

    #[test]
    fn symmetries() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        for _ in 0..2000 {
            let a = random_pose(&mut rng, 3.0);
            let b = random_pose(&mut rng, 3.0);
            let r = 0.756;
            let l = shortest_length(&a, &b, r);
            // Driving the path backwards in time goes from b to a with the same length.
            assert!((shortest_length(&b, &a, r) - l).abs() < 1e-9);
            // Rigid motions do not change the length.
            let (th, tx, ty) = (rng.random_range(-PI..PI), rng.random_range(-5.0..5.0), rng.random_range(-5.0..5.0));
            let move_pose = |p: &Pose| {
                let (s, c) = th.sin_cos();
                Pose::new(c * p.x - s * p.y + tx, s * p.x + c * p.y + ty, p.yaw + th)
            };
            assert!((shortest_length(&move_pose(&a), &move_pose(&b), r) - l).abs() < 1e-9);
            // Mirror image.
            let mirror = |p: &Pose| Pose::new(p.x, -p.y, -p.yaw);
            assert!((shortest_length(&mirror(&a), &mirror(&b), r) - l).abs() < 1e-9);
            // Scaling space and radius together scales the length.
            let scale = |p: &Pose| Pose::new(2.0 * p.x, 2.0 * p.y, p.yaw);
            assert!((shortest_length(&scale(&a), &scale(&b), 2.0 * r) - 2.0 * l).abs() < 1e-8);
            // Always at least the straight-line distance.
            assert!(l >= a.distance(&b) - 1e-9);
        }
    }

    #[test]
    fn known_lengths() {
        let o = Pose::default();
        let r = 0.5;
        // Straight ahead and straight back.
        let p = shortest_path(&o, &Pose::new(2.0, 0.0, 0.0), r).unwrap();
        assert!((p.length() - 2.0).abs() < 1e-12 && p.reverse_length() < 1e-12);
        let p = shortest_path(&o, &Pose::new(-1.5, 0.0, 0.0), r).unwrap();
        assert!((p.length() - 1.5).abs() < 1e-12 && (p.reverse_length() - 1.5).abs() < 1e-12);
        // A quarter circle to the left.
        let p = shortest_path(&o, &Pose::new(r, r, FRAC_PI_2), r).unwrap();
        assert!((p.length() - FRAC_PI_2 * r).abs() < 1e-12, "{p}");
        // A half circle to the right.
        let p = shortest_path(&o, &Pose::new(0.0, -2.0 * r, PI), r).unwrap();
        assert!((p.length() - PI * r).abs() < 1e-12, "{p}");
        // Quarter circle left then 1 m straight.
        let p = shortest_path(&o, &Pose::new(r, r + 1.0, FRAC_PI_2), r).unwrap();
        assert!((p.length() - (FRAC_PI_2 * r + 1.0)).abs() < 1e-12, "{p}");
        // A reverse quarter circle: backing up with full left lock from heading 0 ends at
        // (-r, r, -pi/2).
        let p = shortest_path(&o, &Pose::new(-r, r, -FRAC_PI_2), r).unwrap();
        assert!((p.length() - FRAC_PI_2 * r).abs() < 1e-12 && p.gear_shifts() == 0, "{p}");
        assert!((p.reverse_length() - FRAC_PI_2 * r).abs() < 1e-12);
        // Identical poses: zero length.
        assert!(shortest_length(&o, &o, r) < 1e-12);
        // Invalid input.
        assert!(shortest_path(&o, &o, 0.0).is_none());
        assert!(shortest_length(&o, &Pose::new(f64::NAN, 0.0, 0.0), 1.0).is_infinite());
    }

    #[test]
    fn sampling_is_dense_gear_labelled_and_ends_on_the_path_end() {
        let start = Pose::new(1.0, -0.5, 0.3);
        let goal = Pose::new(1.2, 0.4, 2.9);
        let p = shortest_path(&start, &goal, 0.756).unwrap();
        let pts = p.sample(&start, 0.02);
        assert_eq!((pts[0].x, pts[0].y, pts[0].yaw), (start.x, start.y, start.yaw));
        let last = pts[pts.len() - 1].pose();
        assert!(close(&last, &goal, 1e-9));
        for w in pts.windows(2) {
            let d = (w[1].x - w[0].x).hypot(w[1].y - w[0].y);
            assert!(d <= 0.02 + 1e-9, "{d}");
            // The displacement points along the heading for forward, against it for reverse.
            let along = (w[1].x - w[0].x) * w[0].yaw.cos() + (w[1].y - w[0].y) * w[0].yaw.sin();
            if d > 1e-6 {
                assert_eq!(along > 0.0, w[1].gear == Gear::Forward, "{w:?}");
            }
        }
        let shifts = pts.windows(2).filter(|w| w[0].gear != w[1].gear).count();
        assert_eq!(shifts, p.gear_shifts());
        // pose_at agrees with the samples at the ends.
        assert!(close(&p.pose_at(&start, p.length()), &goal, 1e-9));
        assert!(close(&p.pose_at(&start, 0.0), &start, 1e-12));
    }
}
