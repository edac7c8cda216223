//! Guidance of the sampler's x0 prediction at the DDIM steps (ours, not in the paper): a slip
//! reduction ([`reduce_slip`]) that pulls the sample towards motion a car can make, then the
//! clearance repair, so that the remaining steps denoise a route that already keeps off the map
//! and the moving boxes.
//!
//! **Slip reduction** (2026-12-18, commit 16d472a; off by default, [`DEFAULT_SLIP_ROUNDS`]). At
//! the starts where RSTP failed, the samples often slide: the positions drift across a corridor
//! while the headings point along it, which the bicycle model cannot do and the tracking check
//! rightly vetoes (`models/training/README.md`, "What limits SS and the composed scenes"). At
//! every step but the last, before the clearance push, [`reduce_slip`] moves each inner state of
//! x0 a share of the way towards zero sideways displacement (positions along the edges' normals,
//! headings towards the edges' lines of motion, forward or reverse, weighted down on short edges,
//! where the line of motion of a standing sample is its jitter; start and goal fixed). The model
//! then denoises a sample that moves along its headings.
//!
//! Why it is off by default: with 4 rounds per step (`rstp-server eval --planner rstp --tracker
//! pure-pursuit --seed 0`, against none; the models of 2026-12-18, N_retry 5, before the kinematic
//! fit existed) it saved a quarter of SS's hardest starts (D_A failures 34 -> **26** of 1045, most
//! of them the car parked across the bottom corridor) but not the composed scenes', where the box,
//! not the slip, is the obstacle (CS_1 / CS_2 27 / 19 -> 29 / 20 of 79 D_C), and its plans ended on
//! the goal less exactly in open loop (821 -> 791 tracked plans at the goal on the 1007 starts both
//! plan; the closed loop replans). It stays off until a closed-loop check says the trade is worth
//! it. The full table and the variants that did worse are in `docs/results-history.md` ("From the
//! module docs", `model::guidance`).
//!
//! [`crate::pipeline::repair`] pushes the finished candidates' states out of the obstacles' reach. It cannot
//! change a candidate's route: a sample that drives through the moving box, or squeezes between
//! the box and a wall, is pushed a few centimetres and still collides (on 2026-12-17, commit
//! e36cd2a, 16 of 18 batch rejections on CS_2's first 20 D_C starts). Early in the sampling,
//! though, the x0 prediction is a blurred route, and the model re-draws the details at every later
//! step. Guidance applies the
//! same elastic-band push ([`crate::pipeline::repair::repair`], contact normals of the map's convex pieces
//! and of each box where it is at the state's time) to that x0, between the model's prediction and
//! the DDIM update, at every step but the last:
//!
//! `x0 = c1 x - c2 eps` (clamped, anchored) -> **push x0's positions** -> `eps' = (x - c3 x0) c4`,
//! `x = c5 x0 + c6 eps'`.
//!
//! so the update stays the DDIM update of the pushed x0 (the eps it implies is recomputed from it,
//! as for the clamp), the model then sees a noisy version of a route that keeps clear and refines
//! it. The push does not touch the headings (the slip reduction does) nor the inpainted start and
//! goal (as in the repair), and the result is clamped to the normalised bounds again. The last step's x0 is the sample itself; the
//! planner repairs and filters that as before, so nothing is taken on trust.
//!
//! It is a form of guidance by an energy outside the models (the clearance penalty), like the cost
//! guidance of the diffusion planners the paper compares with, applied as a projection of x0 rather
//! than as a gradient on x_t; the composition of the learned terms is unchanged.
//!
//! **Measured** (2026-12-17, commit e36cd2a; `rstp-server eval --planner rstp --tracker
//! pure-pursuit --seed 0`, 4 rounds per step against none, the models and pipeline of that day, D_C
//! with the start margin; every failure a "stop", no tracked collision): F.Rate CS_1 48.1 ->
//! **45.6 %**, CS_2 45.6 -> **41.8 %**; SS (200 D_A starts) unchanged at 10.5 %. One step's push of
//! a batch of 8 x 128 costs 2.5-3.0 ms on one core (`cargo bench -p rstp-server --bench
//! safety_filter -- guidance`), about 20 ms per batch over its 7 steps. The second seed, wider
//! settings and the variants dropped: `docs/results-history.md` ("From the module docs").

//!
//! **Barrier and side energies** (2026-12-23; off by default: `--barrier on`, `--sides on`). Two
//! energies outside the models composed into the steps like the push, strongest at the first step
//! and down to `1 / steps` at the last guided one. [`barrier_push`] is the gradient of a smooth barrier
//! (softplus of the margin minus the distance) of every box where it is at the state's time and of the
//! map. [`side_push`] sends candidate `k` of a batch past standing box `b` on the side given by bit `b`
//! of `k` ([`side_of`]), so that a batch from a model that never saw the box holds routes past both
//! sides of it. Measured on the development scene family (54 fair starts, fallbacks off; the lever
//! table is in `docs/results-history.md`, "Scene families"), each changes at most 3 of the 54 starts,
//! and so does the push. The model's next step pulls a pushed sample back to its static route, and
//! no push moves a sample into another corridor.

use rstp_proto::geometry::Obstacles;
use rstp_proto::{Pose, Vehicle};

use crate::model::ddim::row_poses;
use crate::model::energy::Normalisation;
use crate::pipeline::repair::{repair, RepairSettings};

/// Default rounds of the push per DDIM step.
pub const DEFAULT_ROUNDS: usize = 4;

/// Default rounds of the slip reduction per DDIM step ([`reduce_slip`]): off (see the module docs
/// for why); 4 rounds is the setting measured there (`--slip on`).
pub const DEFAULT_SLIP_ROUNDS: usize = 0;

/// Settings of the guidance. [`GuidanceSettings::default`] is the planner's.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GuidanceSettings {
    /// The push of each step: [`RepairSettings`] (its `iterations` are the rounds per step; 0 = off).
    pub push: RepairSettings,
    /// The slip reduction of each step, before the push ([`reduce_slip`]; `rounds = 0`: off).
    pub slip: SlipSettings,
    /// The barrier energy of the boxes and the map, composed at every step but the last
    /// ([`barrier_push`]; `weight = 0`: off).
    pub barrier: BarrierSettings,
    /// The side energy: each candidate of a batch passes each standing box on its own side
    /// ([`side_push`]; `weight = 0`: off).
    pub sides: SideSettings,
}

impl Default for GuidanceSettings {
    fn default() -> Self {
        Self::with_rounds(DEFAULT_ROUNDS)
    }
}

impl GuidanceSettings {
    /// `rounds` rounds of the push per step (0: off), with a wider margin and a larger step than
    /// the final repair: the blurred early x0 needs to be moved further, and later steps drift
    /// back a little. The slip reduction at its default.
    pub fn with_rounds(rounds: usize) -> Self {
        Self {
            push: RepairSettings { iterations: rounds, margin: 0.10, step: 0.5, max_step: 0.10, spread: 16 },
            slip: SlipSettings::with_rounds(DEFAULT_SLIP_ROUNDS),
            barrier: BarrierSettings::off(),
            sides: SideSettings::off(),
        }
    }
    /// These settings with the side energy `sides`.
    pub fn with_sides(self, sides: SideSettings) -> Self {
        Self { sides, ..self }
    }
    /// These settings with the barrier energy `barrier`.
    pub fn with_barrier(self, barrier: BarrierSettings) -> Self {
        Self { barrier, ..self }
    }
    /// [`Self::with_rounds`] with `slip_rounds` rounds of the slip reduction (0: off).
    pub fn with_slip(self, slip_rounds: usize) -> Self {
        Self { slip: SlipSettings::with_rounds(slip_rounds), ..self }
    }
    pub fn enabled(&self) -> bool {
        self.push.iterations > 0 || self.slip.rounds > 0 || self.barrier.enabled() || self.sides.enabled()
    }
}

/// Settings of the barrier energy ([`barrier_push`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BarrierSettings {
    /// Largest displacement (m) one obstacle asks of one state at the first step; later steps ask
    /// less, linearly down to `1 / steps` of it at the last guided step. 0: off.
    pub weight: f64,
    /// Clearance (m) below which the barrier pushes with at least half its weight.
    pub margin: f64,
    /// Width (m) of the barrier's smooth edge: the push is `weight * sigmoid((margin - d) / softness)`.
    pub softness: f64,
    /// Share of the map's pushes (the boxes' are 1): the base model already keeps to the map.
    pub map_share: f64,
    /// Binomial passes that spread the pushes along the trajectory.
    pub spread: usize,
    /// Largest displacement (m) of one state in one step.
    pub max_step: f64,
}

impl BarrierSettings {
    pub fn off() -> Self {
        Self { weight: 0.0, ..Self::default() }
    }
    pub fn enabled(&self) -> bool {
        weighted(self.weight)
    }
}

/// An energy's weight switches it on when it is a positive number.
fn weighted(weight: f64) -> bool {
    weight > 0.0 && weight.is_finite()
}

impl Default for BarrierSettings {
    fn default() -> Self {
        Self { weight: 0.15, margin: 0.25, softness: 0.05, map_share: 1.0, spread: 16, max_step: 0.3 }
    }
}

/// Moves the inner `poses` by `request`, spread along the trajectory by `spread` passes of the
/// repair's kernel and capped at `max_step` per state (the energies' common last step).
fn apply_requests(poses: &mut [Pose], mut request: Vec<[f64; 2]>, spread: usize, max_step: f64) {
    let n = poses.len();
    let mut scratch = Vec::new();
    crate::pipeline::repair::spread_requests(&mut request, &mut scratch, spread);
    for (p, r) in poses.iter_mut().zip(&request).take(n.saturating_sub(1)).skip(1) {
        let len = r[0].hypot(r[1]);
        let k = if len > max_step { max_step / len } else { 1.0 };
        p.x += k * r[0];
        p.y += k * r[1];
    }
}

/// One step of the barrier energy's gradient on `poses` (state `j` at scene time `t0 + j dt`),
/// scaled by `scale` (the step's share of the weight). The energy of a state is
/// `sum_c softness * weight_c * softplus((margin - d_c) / softness)` over the obstacle pieces `c`
/// within `margin + 6 softness` of its footprint (the map's convex pieces, weighted by
/// `map_share`, and each box where it is at the state's time), `d_c` the signed distance; its
/// negative gradient moves the state along `-n_c` by `weight_c * sigmoid((margin - d_c) /
/// softness)`. The moves are spread along the trajectory ([`crate::pipeline::repair`]'s kernel)
/// and capped at `max_step`; the first and last pose stay, the headings are left to the model.
pub fn barrier_push(poses: &mut [Pose], t0: f64, dt: f64, obstacles: &Obstacles, vehicle: &Vehicle, settings: &BarrierSettings, scale: f64) {
    let n = poses.len();
    if n < 3 || !settings.enabled() || scale.is_nan() || scale <= 0.0 || settings.softness.is_nan() || settings.softness <= 0.0 {
        return;
    }
    let reach = settings.margin + 6.0 * settings.softness;
    let Ok(empty) = rstp_proto::geometry::StaticWorld::new(&rstp_proto::map::StaticMap { polygons: vec![] }) else { return };
    let (map, boxes) = (Obstacles::new(obstacles.world, &[]), Obstacles::new(&empty, obstacles.boxes));
    let mut request = vec![[0.0f64; 2]; n];
    let mut any = false;
    for (j, r) in request.iter_mut().enumerate().take(n - 1).skip(1) {
        let t = t0 + j as f64 * dt;
        let pose = poses[j];
        if !pose.is_finite() {
            continue;
        }
        let on_map = if settings.map_share > 0.0 { map.contacts(vehicle, &pose, t, reach) } else { Vec::new() };
        let on_boxes = boxes.contacts(vehicle, &pose, t, reach);
        for (share, c) in on_map.iter().map(|c| (settings.map_share, c)).chain(on_boxes.iter().map(|c| (1.0, c))) {
            let w = share * settings.weight * scale / (1.0 + (-(settings.margin - c.distance) / settings.softness).exp());
            r[0] -= w * c.normal[0];
            r[1] -= w * c.normal[1];
            any = true;
        }
    }
    if any {
        apply_requests(poses, request, settings.spread, settings.max_step);
    }
}

/// Edge length (m) at which [`reduce_slip`] turns a heading with half weight (`d^2 / (d^2 + this^2)`):
/// 1 cm per 0.1 s state is 0.1 m/s.
pub const SLIP_HEADING_LENGTH: f64 = 0.01;

/// Settings of [`reduce_slip`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SlipSettings {
    /// Rounds per DDIM step (0: off).
    pub rounds: usize,
    /// Share of an edge's sideways displacement removed per round, half from each end (the start
    /// and the goal stay). Default 0.5.
    pub position_rate: f64,
    /// Share of the angle between an edge's mean heading and its line of motion turned per round,
    /// half at each end. Default 0.3.
    pub heading_rate: f64,
}

impl SlipSettings {
    /// `rounds` rounds (0: off) at the default rates.
    pub fn with_rounds(rounds: usize) -> Self {
        Self { rounds, position_rate: 0.5, heading_rate: 0.3 }
    }
}

/// The sideways displacement (m) of the edge from `a` to `b`: its component along the left normal
/// of the edge's mean heading. A car cannot slide, so a drivable edge has none (to first order).
pub fn edge_slip(a: &Pose, b: &Pose) -> f64 {
    edge_motion(a, b).slip
}

/// An edge's displacement in the frame of its mean heading.
struct EdgeMotion {
    /// cos and sin of the mean heading.
    c: f64,
    s: f64,
    /// Component along the left normal (the slip) and along the heading (m).
    slip: f64,
    along: f64,
    /// Squared length of the edge (m^2).
    d2: f64,
}

fn edge_motion(a: &Pose, b: &Pose) -> EdgeMotion {
    let ph = (a.yaw.sin() + b.yaw.sin()).atan2(a.yaw.cos() + b.yaw.cos());
    let (c, s) = (ph.cos(), ph.sin());
    let (ex, ey) = (b.x - a.x, b.y - a.y);
    EdgeMotion { c, s, slip: -s * ex + c * ey, along: c * ex + s * ey, d2: ex * ex + ey * ey }
}

/// Reduces the sideways slip of a pose sequence (ours): `settings.rounds` rounds, each computing
/// every edge's slip and line of motion from the same poses, then moving each inner pose by
///
/// * `position_rate` times half the slip of each of its two edges along those edges' normals,
///   towards a displacement along the heading, and
/// * `heading_rate` times half of each edge's angle between its mean heading and its line of
///   motion (forward, or backward for a reversing edge), towards that line, weighted by
///   `d^2 / (d^2 + SLIP_HEADING_LENGTH^2)` for an edge of length `d`.
///
/// The first and the last pose (the inpainted start and goal) stay. A sample whose positions drift
/// sideways while its headings point elsewhere (the car "slides" across a corridor) is pulled
/// towards a motion the bicycle model can make; an edge that already moves along its heading is
/// left alone.
pub fn reduce_slip(p: &mut [Pose], settings: &SlipSettings) {
    let n = p.len();
    if n < 3 {
        return;
    }
    let (eta_p, eta_h) = (settings.position_rate, settings.heading_rate);
    let mut dx = vec![0.0; n];
    let mut dy = vec![0.0; n];
    let mut dh = vec![0.0; n];
    for _ in 0..settings.rounds {
        dx.iter_mut().chain(dy.iter_mut()).chain(dh.iter_mut()).for_each(|v| *v = 0.0);
        for j in 0..n - 1 {
            let EdgeMotion { c, s, slip, along, d2 } = edge_motion(&p[j], &p[j + 1]);
            // Half the slip off each end: b moves back along the normal, a forward.
            dx[j + 1] += 0.5 * slip * s;
            dy[j + 1] -= 0.5 * slip * c;
            dx[j] -= 0.5 * slip * s;
            dy[j] += 0.5 * slip * c;
            // The angle from the heading to the line of motion (for a reversing edge, to the
            // line behind the car), weighted down on short edges: standing or crawling, the line
            // of motion is the samples' jitter, not a direction.
            let weight = d2 / (d2 + SLIP_HEADING_LENGTH * SLIP_HEADING_LENGTH);
            let sign = if along >= 0.0 { 1.0 } else { -1.0 };
            let turn = weight * (slip * sign).atan2(along.abs());
            dh[j] += 0.5 * turn;
            dh[j + 1] += 0.5 * turn;
        }
        for j in 1..n - 1 {
            p[j].x += eta_p * dx[j];
            p[j].y += eta_p * dy[j];
            p[j].yaw = rstp_proto::pose::wrap_angle(p[j].yaw + eta_h * dh[j]);
        }
    }
}

/// Settings of the side energy ([`side_push`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SideSettings {
    /// Largest displacement (m) the energy asks of one state at the first step; later steps ask
    /// less, linearly down to `1 / steps` of it at the last guided step. 0: off.
    pub weight: f64,
    /// Clearance (m) the car's side keeps from the box's on the chosen side.
    pub margin: f64,
    /// Width (m) of the energy's smooth edge.
    pub softness: f64,
    /// States farther than this (m) beyond the wanted offset, on the wrong side, are left alone:
    /// a route in another corridor is not dragged through the walls.
    pub reach: f64,
    /// Binomial passes that spread the pushes along the trajectory.
    pub spread: usize,
    /// Largest displacement (m) of one state in one step.
    pub max_step: f64,
}

impl SideSettings {
    pub fn off() -> Self {
        Self { weight: 0.0, ..Self::default() }
    }
    pub fn enabled(&self) -> bool {
        weighted(self.weight)
    }
}

impl Default for SideSettings {
    fn default() -> Self {
        Self { weight: 0.15, margin: 0.12, softness: 0.05, reach: 0.8, spread: 16, max_step: 0.3 }
    }
}

/// The side candidate `candidate` of a batch passes box `b` on: +1 with the box on its right
/// (the car passes to the box's left, seen along the car's motion), -1 the other way. Bit `b % 3`
/// of the candidate's index, so that a batch of 8 holds every choice for up to 3 boxes.
pub fn side_of(candidate: usize, b: usize) -> f64 {
    if (candidate >> (b % 3)) & 1 == 0 {
        1.0
    } else {
        -1.0
    }
}

/// One step of the side energy's gradient on `poses` of candidate `candidate`, scaled by `scale`.
/// For every box standing at a state's time (speed 0, or before it starts, or after it stops),
/// with `u` the car's direction of travel there and `n` its left normal, the state alongside the
/// box (its offset along `u` from the box's centre within the box's and half the car's extent)
/// has the lateral offset `lambda = (p - c) . n`; the candidate's side `s` ([`side_of`]) wants
/// `s lambda >= D`, `D` the box's and the car's half extents across `u` plus `margin`. The energy
/// `softness * softplus((D - s lambda) / softness)` pushes the state along `s n` by
/// `weight * scale * sigmoid((D - s lambda) / softness)`; states beyond `reach` on the wrong side
/// are left alone. The pushes are spread along the trajectory and capped at `max_step`; the
/// first and last pose stay. This is how a batch of samples from a model that never saw the box
/// comes to hold routes past either side of it, so that the filter can choose the side with room.
#[allow(clippy::too_many_arguments)]
pub fn side_push(poses: &mut [Pose], t0: f64, dt: f64, boxes: &[rstp_proto::MovingBox], vehicle: &Vehicle, settings: &SideSettings, scale: f64, candidate: usize) {
    let n = poses.len();
    if n < 3 || !settings.enabled() || scale.is_nan() || scale <= 0.0 || settings.softness.is_nan() || settings.softness <= 0.0 || boxes.is_empty() {
        return;
    }
    let half_length = (vehicle.wheelbase + vehicle.front_overhang + vehicle.rear_overhang) / 2.0;
    let half_width = vehicle.width / 2.0;
    let mut request = vec![[0.0f64; 2]; n];
    let mut any = false;
    for j in 1..n - 1 {
        let (a, b) = (poses[j - 1], poses[j + 1]);
        let (dx, dy) = (b.x - a.x, b.y - a.y);
        let len = dx.hypot(dy);
        // A standing state has no direction of travel: its heading gives it (reverse alike).
        let u = if len > 1e-3 { [dx / len, dy / len] } else { [poses[j].yaw.cos(), poses[j].yaw.sin()] };
        let nrm = [-u[1], u[0]];
        let t = t0 + j as f64 * dt;
        for (k, bx) in boxes.iter().enumerate() {
            if bx.velocity_at(t) != (0.0, 0.0) {
                continue;
            }
            let c = bx.pose_at(t);
            let (rx, ry) = (poses[j].x - c.x, poses[j].y - c.y);
            let (cb, sb) = (c.yaw.cos(), c.yaw.sin());
            // Half extents of the box along the car's direction and across it.
            let along_ext = (bx.length / 2.0 * (cb * u[0] + sb * u[1])).abs() + (bx.width / 2.0 * (-sb * u[0] + cb * u[1])).abs();
            let across_ext = (bx.length / 2.0 * (cb * nrm[0] + sb * nrm[1])).abs() + (bx.width / 2.0 * (-sb * nrm[0] + cb * nrm[1])).abs();
            let along = rx * u[0] + ry * u[1];
            if along.abs() > along_ext + half_length + settings.margin {
                continue;
            }
            let side = side_of(candidate, k);
            let want = across_ext + half_width + settings.margin;
            let lambda = side * (rx * nrm[0] + ry * nrm[1]);
            if lambda < -(want + settings.reach) || lambda >= want + 6.0 * settings.softness {
                continue;
            }
            let w = settings.weight * scale / (1.0 + (-(want - lambda) / settings.softness).exp());
            request[j][0] += w * side * nrm[0];
            request[j][1] += w * side * nrm[1];
            any = true;
        }
    }
    if any {
        apply_requests(poses, request, settings.spread, settings.max_step);
    }
}

/// The guidance of one request: where the obstacles are and how the states are timed.
#[derive(Clone, Copy)]
pub struct ClearanceGuide<'a> {
    pub obstacles: &'a Obstacles<'a>,
    pub vehicle: &'a Vehicle,
    pub norm: &'a Normalisation,
    /// Scene time of state 0 (s) and the states' spacing (s).
    pub t0: f64,
    pub dt: f64,
    pub settings: GuidanceSettings,
}

impl ClearanceGuide<'_> {
    /// Pushes the positions of `x0` ([B, 4, L] normalised, rows x, y, cos, sin) at DDIM step
    /// `step` of `steps`; the last step and disabled settings leave `x0` as it is.
    pub fn apply(&self, step: usize, steps: usize, x0: &mut [f32], l: usize) {
        if !self.settings.enabled() || step + 1 >= steps || l < 3 {
            return;
        }
        let row = 4 * l;
        for (k, cand) in x0.chunks_exact_mut(row).enumerate() {
            let orig = row_poses(cand, l, self.norm);
            let mut poses = orig.clone();
            reduce_slip(&mut poses, &self.settings.slip);
            if self.settings.sides.enabled() {
                let scale = 1.0 - step as f64 / steps as f64;
                side_push(&mut poses, self.t0, self.dt, self.obstacles.boxes, self.vehicle, &self.settings.sides, scale, k);
            }
            if self.settings.barrier.enabled() {
                let scale = 1.0 - step as f64 / steps as f64;
                barrier_push(&mut poses, self.t0, self.dt, self.obstacles, self.vehicle, &self.settings.barrier, scale);
            }
            let pushed = if self.settings.push.iterations > 0 {
                repair(&poses, self.t0, self.dt, self.obstacles, self.vehicle, &self.settings.push)
            } else {
                poses
            };
            for (j, (p, q)) in orig.iter().zip(&pushed).enumerate() {
                if p.x != q.x || p.y != q.y {
                    let (xn, yn) = self.norm.normalise(q.x, q.y);
                    cand[j] = (xn as f32).clamp(-1.0, 1.0);
                    cand[l + j] = (yn as f32).clamp(-1.0, 1.0);
                }
                if p.yaw != q.yaw {
                    cand[2 * l + j] = q.yaw.cos() as f32;
                    cand[3 * l + j] = q.yaw.sin() as f32;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rstp_proto::geometry::StaticWorld;
    use std::f64::consts::FRAC_PI_2;
    use rstp_proto::map::StaticMap;
    use rstp_proto::MovingBox;

    const L: usize = 41;

    fn norm() -> Normalisation {
        Normalisation { x: [-2.0, 2.0], y: [-2.0, 2.0] }
    }

    /// x0 of one candidate: the car along y = 0 heading +x from x = -1 to 1 (normalised).
    fn straight_x0() -> Vec<f32> {
        let n = norm();
        let mut x0 = vec![0.0f32; 4 * L];
        for j in 0..L {
            let (xn, yn) = n.normalise(-1.0 + 0.05 * j as f64, 0.0);
            x0[j] = xn as f32;
            x0[L + j] = yn as f32;
            x0[2 * L + j] = 1.0;
        }
        x0
    }

    fn slip_energy(p: &[Pose]) -> f64 {
        p.windows(2).map(|w| edge_slip(&w[0], &w[1]).powi(2)).sum()
    }

    #[test]
    fn slip_reduction_leaves_drivable_motion_alone() {
        // A forward arc of radius 1 m with tangent headings, and a straight reverse: no slip.
        let arc: Vec<Pose> = (0..30)
            .map(|j| {
                let a = 0.05 * j as f64;
                Pose::new(a.sin(), 1.0 - a.cos(), a)
            })
            .collect();
        let reverse: Vec<Pose> = (0..30).map(|j| Pose::new(-0.04 * j as f64, 0.0, 0.0)).collect();
        for path in [arc, reverse] {
            assert!(slip_energy(&path) < 1e-20);
            let mut p = path.clone();
            reduce_slip(&mut p, &SlipSettings::with_rounds(8));
            for (a, b) in p.iter().zip(&path) {
                assert!((a.x - b.x).abs() < 1e-12 && (a.y - b.y).abs() < 1e-12 && (a.yaw - b.yaw).abs() < 1e-9);
            }
        }
    }

    #[test]
    fn a_sliding_sample_is_pulled_towards_a_motion_the_car_can_make() {
        // Facing south (-pi/2) while the positions drift 2 cm east per state: pure slip to the
        // car's left; then 20 states of driving south.
        let mut path: Vec<Pose> = (0..20).map(|j| Pose::new(0.02 * j as f64, 0.0, -FRAC_PI_2)).collect();
        path.extend((1..=20).map(|j| Pose::new(0.38, -0.03 * j as f64, -FRAC_PI_2)));
        let (first, last) = (path[0], *path.last().unwrap());
        let e0 = slip_energy(&path);
        let mut energies = vec![e0];
        for rounds in [1, 2, 4, 8] {
            let mut p = path.clone();
            reduce_slip(&mut p, &SlipSettings::with_rounds(rounds));
            assert_eq!((p[0], *p.last().unwrap()), (first, last), "start and goal stay");
            energies.push(slip_energy(&p));
            // The sliding part's headings turn left (towards east, where it moves), never right.
            assert!(p[1..19].iter().all(|q| q.yaw > -FRAC_PI_2 && q.yaw < FRAC_PI_2), "{rounds}: {:?}", &p[1..19]);
        }
        assert!(energies.windows(2).all(|w| w[1] < w[0]), "{energies:?}");
        assert!(energies[4] < 0.25 * e0, "{energies:?}");
        // A reversing edge that drifts to the car's left: the heading turns right, so that the
        // motion lies behind the car.
        let mut back: Vec<Pose> = (0..10).map(|j| Pose::new(-0.05 * j as f64, 0.01 * j as f64, 0.0)).collect();
        reduce_slip(&mut back, &SlipSettings::with_rounds(4));
        assert!(back[1..9].iter().all(|q| q.yaw < 0.0 && q.yaw > -0.2), "{back:?}");
        // Off: nothing moves.
        let mut same = path.clone();
        reduce_slip(&mut same, &SlipSettings::with_rounds(0));
        assert_eq!(same, path);
    }

    #[test]
    fn slip_guidance_turns_x0_headings_except_at_the_last_step() {
        // x0 slides along +x while facing +y; no obstacles, the clearance push off.
        let v = Vehicle::f1tenth();
        let world = StaticWorld::new(&StaticMap::default()).unwrap();
        let obs = Obstacles::new(&world, &[]);
        let n = norm();
        let mut before = straight_x0();
        for j in 0..L {
            before[2 * L + j] = 0.0;
            before[3 * L + j] = 1.0;
        }
        let settings = GuidanceSettings::with_rounds(0).with_slip(4);
        assert!(settings.enabled() && !GuidanceSettings::with_rounds(0).enabled());
        let guide = ClearanceGuide { obstacles: &obs, vehicle: &v, norm: &n, t0: 0.0, dt: 0.1, settings };
        let slip = |x: &[f32]| slip_energy(&row_poses(x, L, &n));
        let mut x0 = before.clone();
        guide.apply(0, 8, &mut x0, L);
        assert!(slip(&x0) < 0.5 * slip(&before), "{} -> {}", slip(&before), slip(&x0));
        // Headings turned towards +x (cos up), unit length kept; start and goal as they were.
        assert!((1..L - 1).all(|j| x0[2 * L + j] > 0.0 && (x0[2 * L + j].hypot(x0[3 * L + j]) - 1.0).abs() < 1e-5));
        for c in 0..4 {
            assert_eq!((x0[c * L], x0[c * L + L - 1]), (before[c * L], before[c * L + L - 1]));
        }
        let mut last = before.clone();
        guide.apply(7, 8, &mut last, L);
        assert_eq!(last, before);
    }

    #[test]
    fn x0_is_pushed_off_a_box_crossing_its_path_except_at_the_last_step() {
        let v = Vehicle::f1tenth();
        let world = StaticWorld::new(&StaticMap::default()).unwrap();
        // A box parked just above the route's middle, overlapping the car's side by 2 cm.
        let b = MovingBox { length: 0.4, width: 0.3, x: 0.0, y: v.width / 2.0 + 0.15 - 0.02, yaw: 0.0, speed: 0.0, t_start: 0.0, t_end: 10.0 };
        let boxes = [b];
        let obs = Obstacles::new(&world, &boxes);
        let n = norm();
        let guide = ClearanceGuide { obstacles: &obs, vehicle: &v, norm: &n, t0: 0.0, dt: 0.1, settings: GuidanceSettings::default() };
        let before = straight_x0();
        let mut x0 = before.clone();
        guide.apply(0, 8, &mut x0, L);
        let pose = |x: &[f32], j: usize| {
            let (px, py) = n.denormalise(f64::from(x[j]), f64::from(x[L + j]));
            Pose::new(px, py, 0.0)
        };
        let clear = |x: &[f32]| (0..L).map(|j| obs.clearance(&v, &pose(x, j), 0.0, 1.0)).fold(f64::INFINITY, f64::min);
        assert_eq!(clear(&before), 0.0);
        assert!(clear(&x0) > 0.0, "{}", clear(&x0));
        // Away from the box (down), ends and headings untouched.
        assert!((0..L).all(|j| x0[L + j] <= before[L + j]));
        assert!(x0[L + 20] < before[L + 20]);
        assert_eq!((x0[0], x0[L - 1], x0[L], x0[2 * L - 1]), (before[0], before[L - 1], before[L], before[2 * L - 1]));
        assert_eq!(x0[2 * L..], before[2 * L..]);
        // The last step's x0 is the sample: left to the planner's repair and filter.
        let mut last = before.clone();
        guide.apply(7, 8, &mut last, L);
        assert_eq!(last, before);
        // Off: unchanged.
        let off = ClearanceGuide { settings: GuidanceSettings::with_rounds(0), ..guide };
        let mut same = before.clone();
        off.apply(0, 8, &mut same, L);
        assert_eq!(same, before);
    }

    /// 41 states along y = 0 heading +x, 0.05 m apart, and a standing box centred on the path.
    fn past_a_standing_box() -> (Vec<Pose>, [MovingBox; 1]) {
        let path: Vec<Pose> = (0..41).map(|j| Pose::new(-1.0 + 0.05 * j as f64, 0.0, 0.0)).collect();
        (path, [MovingBox { length: 0.4, width: 0.4, x: 0.0, y: 0.0, yaw: 0.3, speed: 0.0, t_start: 0.0, t_end: 0.0 }])
    }

    #[test]
    fn the_side_energy_sends_candidates_past_either_side_of_a_standing_box() {
        let v = Vehicle::f1tenth();
        let (path, boxes) = past_a_standing_box();
        let s = SideSettings { weight: 0.3, ..SideSettings::default() };
        let (mut left, mut right) = (path.clone(), path.clone());
        side_push(&mut left, 0.0, 0.1, &boxes, &v, &s, 1.0, 0);
        side_push(&mut right, 0.0, 0.1, &boxes, &v, &s, 1.0, 1);
        assert_eq!((side_of(0, 0), side_of(1, 0)), (1.0, -1.0));
        // Candidate 0 moves to the left of its motion (+y), candidate 1 to the right, most where
        // the box is; the start and the goal stay, and so do states far from the box.
        assert!(left[20].y > 0.1 && right[20].y < -0.1, "{} {}", left[20].y, right[20].y);
        assert!(left.iter().all(|p| p.y >= 0.0) && right.iter().all(|p| p.y <= 0.0));
        assert_eq!((left[0], left[40], right[0], right[40]), (path[0], path[40], path[0], path[40]));
        assert!(left[2].y < 0.2 * left[20].y && left[38].y < 0.2 * left[20].y);
        // A moving box is the retiming's and the push's: no side push while it moves.
        let moving = [MovingBox { speed: 0.5, t_end: 10.0, ..boxes[0] }];
        let mut same = path.clone();
        side_push(&mut same, 0.0, 0.1, &moving, &v, &s, 1.0, 0);
        assert_eq!(same, path);
        // A path already passing on its side, far enough, is left alone.
        let beside: Vec<Pose> = path.iter().map(|p| Pose::new(p.x, 0.8, 0.0)).collect();
        let mut kept = beside.clone();
        side_push(&mut kept, 0.0, 0.1, &boxes, &v, &s, 1.0, 0);
        assert!(kept.iter().zip(&beside).all(|(a, b)| (a.y - b.y).abs() < 1e-6));
    }

    #[test]
    fn the_barrier_pushes_states_away_from_a_box_and_leaves_far_ones() {
        let v = Vehicle::f1tenth();
        let (path, boxes) = past_a_standing_box();
        // The box 0.3 m above the path: the barrier pushes the path down, near the box only.
        let above = [MovingBox { y: 0.45, ..boxes[0] }];
        let world = StaticWorld::new(&StaticMap { polygons: vec![] }).unwrap();
        let obs = Obstacles::new(&world, &above);
        let mut p = path.clone();
        barrier_push(&mut p, 0.0, 0.1, &obs, &v, &BarrierSettings::default(), 1.0);
        assert!(p[20].y < -0.02, "{}", p[20].y);
        assert!(p.iter().all(|q| q.y <= 1e-12));
        assert_eq!((p[0], p[40]), (path[0], path[40]));
        assert!(p[1].y.abs() < 0.2 * p[20].y.abs());
        let mut off = path.clone();
        barrier_push(&mut off, 0.0, 0.1, &obs, &v, &BarrierSettings::off(), 1.0);
        assert_eq!(off, path);
    }
}
