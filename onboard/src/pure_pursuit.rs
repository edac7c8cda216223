//! Pure pursuit with reverse gear, tracking a timed [`Trajectory`] (as the paper's car does).
//!
//! ## Segments
//! The trajectory is split at its direction changes (cusps) into segments, each driven forward or
//! in reverse. The speed `v_j` of point `j` is the speed on the edge from point `j` to `j + 1`
//! (the convention of [`Trajectory::from_states`]), so edge `j` takes the gear of `sign(v_j)`.
//! Edges with `|v| < cusp_speed_eps` (standing, or the slow crawl around a cusp) take the gear of
//! the edge before them (the first ones: of the first moving edge). Segments shorter than
//! `min_segment_length` (sign jitter at a cusp) are merged into their neighbour. Consecutive
//! segments share their boundary point, the cusp.
//!
//! ## Steering
//! On the current segment the controller keeps a progress `s` (arc length of the closest point),
//! searched only ahead of the previous progress, so it never goes backwards along the segment.
//! The look-ahead distance is `Ld = clamp(k |v| + ld_min, ld_min, ld_max)` with `v` the measured
//! speed; the look-ahead point lies `Ld` further along the segment. Beyond the segment's end it
//! lies on an extension that starts along the direction of motion at the end (the last edge
//! that points the way the gear drives: the edge across a cusp may point backwards) and continues
//! the path's end curvature for up to a quarter turn, then goes straight; so the steering stays
//! calm while stopping, and a segment that ends on an arc is driven on that arc to its end and
//! the car reaches the cusp with the planned heading. With `alpha` the
//! angle from the direction of travel to the look-ahead point and `d` the distance to it:
//!
//! * forward: the direction of travel is the heading `phi`; the rear-axle arc through the point
//!   has curvature `2 sin(alpha) / d`, and `tan(delta) / L` is the curvature, so
//!   `delta = atan(2 L sin(alpha) / d)`;
//! * reverse: the direction of travel is `phi + pi`. Seen as a car facing `phi + pi` driving
//!   forward at `|v|`, its heading rate must be `|v| * 2 sin(alpha) / d`; the model gives
//!   `d phi / dt = v tan(delta) / L = -|v| tan(delta) / L`, hence
//!   `delta = -atan(2 L sin(alpha) / d)`: the steering sign flips.
//!
//! `delta` is clamped to `±max_steer`.
//!
//! ## Speed
//! The reference is time-indexed: at tracking time `tau` (time since the first `control` call)
//! the trajectory is at arc length `s_ref(tau)` of the current segment (clamped to the segment)
//! with speed `|v(tau)|` (0 outside the segment's time span). The command is
//! `|v(tau)| + k_s (s_ref - s)` (the along-track error, clamped to `±max_speed_correction`), never
//! against the gear, at most the vehicle's limit and at most `sqrt(2 stop_decel (s_end - s))` so
//! the car comes to rest at the segment end; when behind schedule it creeps at least at
//! `creep_speed`. At the end of a segment (within `stop_tolerance`, or past it) it commands 0;
//! once at rest within `shift_tolerance` it shifts to the next segment. Ahead of schedule at a
//! cusp it waits there until the trajectory moves on.
//!
//! ## Done
//! On the last segment, [`PurePursuit::is_done`] becomes true once the car is at rest within
//! `goal_tolerance` of the trajectory's last point, or once the trajectory's time is over and the
//! car is at rest within `near_end_tolerance` of it.

use crate::sim::Command;
use rstp_proto::pose::wrap_angle;
use rstp_proto::{Pose, State, Trajectory, Vehicle};
use serde::{Deserialize, Serialize};

/// Settings of the tracker; [`Default`] gives the documented defaults.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct PurePursuitConfig {
    /// Look-ahead gain `k` (s): `Ld = clamp(k |v| + ld_min, ld_min, ld_max)`. Default 0.2 (with
    /// 0.6 s and 0.25 m the car cuts a full-lock S-curve at 1.2 m/s by 0.21 m; with 0.3 s and
    /// 0.2 m by 0.08 m, see the tests). Measured on the lab map (`rstp-server eval --tracker
    /// pure-pursuit`, Hybrid A* plans on SS, 100 D_A starts): 0.2 s and 0.15 m collide in 3 runs
    /// (8 with 0.01 m / 0.01 rad localisation noise), 0.3 s and 0.2 m in 13 (15): the plans turn
    /// at full lock a few centimetres from the walls, and the longer look-ahead cuts into the
    /// curvature changes and leaves the car outside a full-lock arc, which it cannot get back to.
    pub lookahead_gain: f64,
    /// Minimum look-ahead distance (m). Default 0.15 (see `lookahead_gain`).
    pub ld_min: f64,
    /// Maximum look-ahead distance (m). Default 1.0.
    pub ld_max: f64,
    /// Gain on the along-track error (1/s): m/s added per metre behind schedule. Default 1.0.
    pub speed_gain: f64,
    /// Largest speed correction from the along-track error (m/s). Default 0.5.
    pub max_speed_correction: f64,
    /// Deceleration the stopping profile at a segment end assumes (m/s^2); at most the vehicle's
    /// `max_accel` is used. Default 1.0.
    pub stop_decel: f64,
    /// Least speed while behind schedule and not yet at the segment end (m/s). Default 0.05.
    pub creep_speed: f64,
    /// Below this |speed| the car counts as at rest (m/s). Default 0.05.
    pub stop_speed: f64,
    /// Edges slower than this take the neighbouring gear (m/s). Default 0.03.
    pub cusp_speed_eps: f64,
    /// Segments shorter than this are merged into a neighbour (m). Default 0.05.
    pub min_segment_length: f64,
    /// Within this along-track distance of a segment end the command is 0 (m). Default 0.02.
    pub stop_tolerance: f64,
    /// At rest within this along-track distance of a segment end, shift to the next (m).
    /// Default 0.05.
    pub shift_tolerance: f64,
    /// At rest within this distance of the last point: done (m). Default 0.1.
    pub goal_tolerance: f64,
    /// After the trajectory's time, at rest within this distance of the last point: done (m).
    /// Default 0.3.
    pub near_end_tolerance: f64,
    /// How far ahead of the progress the closest point is searched (m), on top of `ld_max`.
    /// Default 0.5.
    pub search_ahead: f64,
}

impl Default for PurePursuitConfig {
    fn default() -> Self {
        Self {
            lookahead_gain: 0.2,
            ld_min: 0.15,
            ld_max: 1.0,
            speed_gain: 1.0,
            max_speed_correction: 0.5,
            stop_decel: 1.0,
            creep_speed: 0.05,
            stop_speed: 0.05,
            cusp_speed_eps: 0.03,
            min_segment_length: 0.05,
            stop_tolerance: 0.02,
            shift_tolerance: 0.05,
            goal_tolerance: 0.1,
            near_end_tolerance: 0.3,
            search_ahead: 0.5,
        }
    }
}

impl PurePursuitConfig {
    /// Look-ahead distance at speed `v` (m).
    pub fn lookahead(&self, v: f64) -> f64 {
        (self.lookahead_gain * v.abs() + self.ld_min).clamp(self.ld_min, self.ld_max.max(self.ld_min))
    }
}

/// Gear of a segment (the shared type of `rstp_proto`).
pub use rstp_proto::Gear;

/// Arc length over which a segment's end curvature is measured (m).
const END_CURVATURE_SPAN: f64 = 0.15;
/// Vertex spacing of the arc part of a segment's extension (m).
const EXTENSION_STEP: f64 = 0.02;

/// One single-gear piece of the trajectory: points `first ..= last`.
#[derive(Debug, Clone, PartialEq)]
pub struct Segment {
    pub gear: Gear,
    pub first: usize,
    pub last: usize,
    /// Path length (m).
    pub length: f64,
    /// Polyline: the points, then the extension beyond the end (see [`Segment::new`]).
    pts: Vec<[f64; 2]>,
    /// How many of `pts` are the segment's own points (the rest is the extension).
    n_path: usize,
    /// Arc length at each polyline vertex.
    cum: Vec<f64>,
}

impl Segment {
    fn new(traj: &Trajectory, gear: Gear, first: usize, last: usize, extension: f64) -> Self {
        let p = &traj.points;
        let mut pts: Vec<[f64; 2]> = p[first..=last].iter().map(|q| [q.x, q.y]).collect();
        let mut cum = Vec::with_capacity(pts.len() + 1);
        let mut s = 0.0;
        cum.push(0.0);
        for w in pts.windows(2) {
            s += (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1]);
            cum.push(s);
        }
        // Direction of motion at the end: the last edge that has a length and points the way the
        // gear drives (the last edge of a segment often straddles the cusp: sampled every dt, its
        // net displacement can point backwards, and an extension along it would fold back onto
        // the segment, where the projection would then jump past the segment's end), else the
        // heading.
        let end = pts[pts.len() - 1];
        let heading = [gear.sign() * p[last].yaw.cos(), gear.sign() * p[last].yaw.sin()];
        let dir = pts
            .windows(2)
            .rev()
            .map(|w| [w[1][0] - w[0][0], w[1][1] - w[0][1]])
            .find(|d| d[0].hypot(d[1]) > 1e-4 && d[0] * heading[0] + d[1] * heading[1] > 0.5 * d[0].hypot(d[1]))
            .map(|d| {
                let n = d[0].hypot(d[1]);
                [d[0] / n, d[1] / n]
            })
            .unwrap_or(heading);
        // The heading along the segment, unwrapped.
        let mut psi: Vec<f64> = Vec::with_capacity(pts.len());
        for q in &p[first..=last] {
            let yaw = match psi.last() {
                Some(&prev) => prev + wrap_angle(q.yaw - prev),
                None => q.yaw,
            };
            psi.push(yaw);
        }
        // The extension continues the path's curvature at the end (heading change per metre over
        // the last `END_CURVATURE_SPAN` m) for at most a quarter turn, then goes straight: a
        // segment that ends on an arc (a cusp or the goal at full lock, as Reeds-Shepp paths do)
        // keeps the look-ahead point on that arc while the car brakes to the end, so the car
        // arrives with the planned heading; along a straight extension pure pursuit would open
        // the steering early and reach the cusp with a heading error that the next full-lock
        // arc cannot take out.
        let n = pts.len();
        let j = (0..n).rev().find(|&j| s - cum[j] >= END_CURVATURE_SPAN).unwrap_or(0);
        let kappa = if s - cum[j] > 1e-3 { (psi[n - 1] - psi[j]) / (s - cum[j]) } else { 0.0 };
        let arc = if kappa.abs() > 1e-6 { extension.min(std::f64::consts::FRAC_PI_2 / kappa.abs()) } else { 0.0 };
        let steps = (arc / EXTENSION_STEP).ceil() as usize;
        let theta0 = dir[1].atan2(dir[0]);
        let (mut x, mut y) = (end[0], end[1]);
        let (mut acc, mut ext_s) = (s, 0.0);
        for k in 1..=steps {
            let ds = arc / steps as f64;
            // Chord of the arc step: along the heading at mid-step.
            let th = theta0 + kappa * (ext_s + 0.5 * ds);
            x += ds * th.cos();
            y += ds * th.sin();
            ext_s = arc * k as f64 / steps as f64;
            acc = s + ext_s;
            pts.push([x, y]);
            cum.push(acc);
        }
        let th = theta0 + kappa * arc;
        let rest = (extension - arc).max(0.0);
        pts.push([x + rest * th.cos(), y + rest * th.sin()]);
        cum.push(acc + rest);
        Self { gear, first, last, length: s, pts, n_path: n, cum }
    }

    /// Point at arc length `s` on the extended polyline (clamped).
    fn point_at(&self, s: f64) -> [f64; 2] {
        let s = s.clamp(0.0, self.cum[self.cum.len() - 1]);
        let i = self.cum.partition_point(|&c| c <= s).saturating_sub(1).min(self.pts.len() - 2);
        let len = self.cum[i + 1] - self.cum[i];
        let f = if len > 1e-12 { (s - self.cum[i]) / len } else { 0.0 };
        let (a, b) = (self.pts[i], self.pts[i + 1]);
        [a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1])]
    }

    /// Closest point to `(x, y)` among the edges overlapping arc lengths `[s_from, s_to]`, as
    /// `(arc length, distance)`; the arc length is at least `s_from`.
    fn project(&self, x: f64, y: f64, s_from: f64, s_to: f64) -> (f64, f64) {
        let mut best = (s_from, f64::INFINITY);
        for i in 0..self.pts.len() - 1 {
            if self.cum[i + 1] < s_from {
                continue;
            }
            if self.cum[i] > s_to {
                break;
            }
            let (a, b) = (self.pts[i], self.pts[i + 1]);
            let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
            let l2 = dx * dx + dy * dy;
            let len = self.cum[i + 1] - self.cum[i];
            let mut f = if l2 > 1e-18 { ((x - a[0]) * dx + (y - a[1]) * dy) / l2 } else { 0.0 };
            // Keep the projection within [s_from, edge end].
            let f_min = if len > 1e-12 { ((s_from - self.cum[i]) / len).max(0.0) } else { 0.0 };
            f = f.clamp(f_min, 1.0);
            let (px, py) = (a[0] + f * dx, a[1] + f * dy);
            // Squared distances in the loop, one square root at the end (hypot per edge cost half
            // of a simulated tracking run).
            let d2 = (x - px) * (x - px) + (y - py) * (y - py);
            if d2 < best.1 {
                best = (self.cum[i] + f * len, d2);
            }
        }
        if best.1.is_infinite() {
            let p = self.point_at(s_from);
            return (s_from, (x - p[0]).hypot(y - p[1]));
        }
        (best.0, best.1.sqrt())
    }

    /// Distance from `(x, y)` to the segment itself (without the extension).
    fn distance(&self, x: f64, y: f64) -> f64 {
        polyline_distance(&self.pts[..self.n_path], x, y)
    }
}

/// Distance from a point to a polyline (a single vertex counts as a point).
pub fn polyline_distance(pts: &[[f64; 2]], x: f64, y: f64) -> f64 {
    match pts {
        [] => f64::INFINITY,
        [p] => (x - p[0]).hypot(y - p[1]),
        _ => pts
            .windows(2)
            .map(|w| {
                let (a, b) = (w[0], w[1]);
                let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
                let l2 = dx * dx + dy * dy;
                let f = if l2 > 1e-18 { (((x - a[0]) * dx + (y - a[1]) * dy) / l2).clamp(0.0, 1.0) } else { 0.0 };
                let (ex, ey) = (x - a[0] - f * dx, y - a[1] - f * dy);
                ex * ex + ey * ey
            })
            .fold(f64::INFINITY, f64::min)
            .sqrt(),
    }
}

/// Split a trajectory into single-gear segments (see the module docs). Returns at least one
/// segment for a trajectory of at least one point; none for an empty one.
pub fn split_segments(traj: &Trajectory, cfg: &PurePursuitConfig) -> Vec<Segment> {
    let p = &traj.points;
    if p.is_empty() {
        return vec![];
    }
    let extension = cfg.ld_max.max(cfg.ld_min) + 1.0;
    if p.len() == 1 {
        return vec![Segment::new(traj, Gear::Forward, 0, 0, extension)];
    }
    let edges = p.len() - 1;
    // Gear of each edge; slow edges take the previous gear, leading slow ones the first gear.
    let raw: Vec<Option<Gear>> = p[..edges]
        .iter()
        .map(|q| {
            if q.v.abs() < cfg.cusp_speed_eps {
                None
            } else if q.v > 0.0 {
                Some(Gear::Forward)
            } else {
                Some(Gear::Reverse)
            }
        })
        .collect();
    let first_gear = raw.iter().flatten().next().copied().unwrap_or(Gear::Forward);
    let mut gears = Vec::with_capacity(edges);
    let mut cur = first_gear;
    for g in raw {
        cur = g.unwrap_or(cur);
        gears.push(cur);
    }
    let edge_len: Vec<f64> = p.windows(2).map(|w| (w[1].x - w[0].x).hypot(w[1].y - w[0].y)).collect();
    // Runs of equal gear: (gear, first edge, last edge, length).
    let mut runs: Vec<(Gear, usize, usize, f64)> = vec![];
    for (e, &g) in gears.iter().enumerate() {
        match runs.last_mut() {
            Some(r) if r.0 == g => {
                r.2 = e;
                r.3 += edge_len[e];
            }
            _ => runs.push((g, e, e, edge_len[e])),
        }
    }
    // Merge too-short runs into a neighbour, shortest first, then coalesce equal gears.
    loop {
        if runs.len() < 2 {
            break;
        }
        let Some((k, _)) = runs
            .iter()
            .enumerate()
            .filter(|(_, r)| r.3 < cfg.min_segment_length)
            .min_by(|a, b| a.1 .3.total_cmp(&b.1 .3))
        else {
            break;
        };
        runs[k].0 = if k > 0 { runs[k - 1].0 } else { runs[k + 1].0 };
        let mut merged: Vec<(Gear, usize, usize, f64)> = Vec::with_capacity(runs.len());
        for r in runs {
            match merged.last_mut() {
                Some(m) if m.0 == r.0 => {
                    m.2 = r.2;
                    m.3 += r.3;
                }
                _ => merged.push(r),
            }
        }
        runs = merged;
    }
    runs.into_iter().map(|(g, e0, e1, _)| Segment::new(traj, g, e0, e1 + 1, extension)).collect()
}

/// What the tracker did on its last [`PurePursuit::control`] call (for logs and tests).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
pub struct TrackerStatus {
    /// Index of the current segment.
    pub segment: usize,
    /// Progress along the current segment (m).
    pub progress: f64,
    /// Along-track error `s_ref - s` (m, positive = behind schedule).
    pub along_track_error: f64,
    /// Distance from the measured pose to the closest point found (m).
    pub cross_track_error: f64,
    /// Look-ahead distance used (m).
    pub lookahead: f64,
    /// Look-ahead point.
    pub target: [f64; 2],
}

/// The pure-pursuit tracker of one trajectory.
pub struct PurePursuit {
    traj: Trajectory,
    vehicle: Vehicle,
    cfg: PurePursuitConfig,
    segments: Vec<Segment>,
    seg: usize,
    progress: f64,
    t0: Option<f64>,
    done: bool,
    last: Command,
    status: TrackerStatus,
}

impl PurePursuit {
    /// A tracker for `traj` (at least one point; an empty trajectory is done at once).
    pub fn new(traj: Trajectory, vehicle: Vehicle, cfg: PurePursuitConfig) -> Self {
        let segments = split_segments(&traj, &cfg);
        tracing::debug!(
            segments = segments.len(),
            gears = ?segments.iter().map(|s| s.gear).collect::<Vec<_>>(),
            "trajectory split"
        );
        let done = segments.is_empty();
        Self { traj, vehicle, cfg, segments, seg: 0, progress: 0.0, t0: None, done, last: Command::STOP, status: TrackerStatus::default() }
    }

    /// Tracks on an absolute clock: tracking time 0 (the trajectory's first point) is `t0` on the
    /// clock of [`control`](Self::control), not its first call. Before `t0` the reference stands
    /// at the start (the car waits there); after it, a car that started late is behind schedule
    /// and catches up.
    pub fn starting_at(mut self, t0: f64) -> Self {
        self.t0 = Some(t0);
        self
    }

    /// When tracking time 0 is (None until the first control call, unless set by
    /// [`starting_at`](Self::starting_at)).
    pub fn start_time(&self) -> Option<f64> {
        self.t0
    }

    pub fn segments(&self) -> &[Segment] {
        &self.segments
    }

    pub fn trajectory(&self) -> &Trajectory {
        &self.traj
    }

    pub fn config(&self) -> &PurePursuitConfig {
        &self.cfg
    }

    /// Index of the segment being tracked.
    pub fn current_segment(&self) -> usize {
        self.seg
    }

    /// What the last control call did.
    pub fn status(&self) -> TrackerStatus {
        self.status
    }

    /// True once the car is at rest at the end of the trajectory (see the module docs).
    pub fn is_done(&self) -> bool {
        self.done
    }

    /// Arc length of the time-indexed reference on segment `seg` at tracking time `tau`, and the
    /// trajectory's |v| there (0 outside the segment's time span).
    fn reference(&self, seg: &Segment, tau: f64) -> (f64, f64) {
        let p = &self.traj.points;
        let t = p[0].t + tau;
        if t < p[seg.first].t {
            return (0.0, 0.0);
        }
        if t >= p[seg.last].t {
            return (seg.length, 0.0);
        }
        let i = p.partition_point(|q| q.t <= t).saturating_sub(1).clamp(seg.first, seg.last - 1);
        let f = ((t - p[i].t) / (p[i + 1].t - p[i].t)).clamp(0.0, 1.0);
        let k = i - seg.first;
        (seg.cum[k] + f * (seg.cum[k + 1] - seg.cum[k]), p[i].v.abs())
    }

    /// The command for measured state `state` at time `t` (s, any clock; tracking time is
    /// measured from the first call, or from the time given to [`starting_at`](Self::starting_at)).
    pub fn control(&mut self, t: f64, state: &State) -> Command {
        let tau = t - *self.t0.get_or_insert(t);
        if self.done || self.segments.is_empty() {
            self.done = true;
            self.last = Command { speed: 0.0, steer: self.last.steer };
            return self.last;
        }
        let cfg = self.cfg;
        let speed = state.v.abs();
        let at_rest = speed < cfg.stop_speed;
        let ld = cfg.lookahead(state.v);

        // Progress along the segment, and a possible shift to the next one.
        let (mut s, mut cross) = self.locate(state, ld);
        loop {
            let seg = &self.segments[self.seg];
            let to_end = seg.length - s;
            let last_segment = self.seg + 1 == self.segments.len();
            if last_segment {
                let end = self.traj.points[seg.last];
                let dist = (state.x - end.x).hypot(state.y - end.y);
                let time_over = tau >= self.traj.duration();
                if at_rest && (dist <= cfg.goal_tolerance || (time_over && dist <= cfg.near_end_tolerance)) {
                    tracing::debug!(t, dist, "trajectory done");
                    self.done = true;
                    self.last = Command { speed: 0.0, steer: self.last.steer };
                    return self.last;
                }
                break;
            }
            if at_rest && to_end <= cfg.shift_tolerance {
                self.seg += 1;
                self.progress = 0.0;
                tracing::debug!(t, segment = self.seg, gear = ?self.segments[self.seg].gear, "gear shift");
                (s, cross) = self.locate(state, ld);
                continue;
            }
            break;
        }
        let seg = &self.segments[self.seg];
        let sign = seg.gear.sign();

        // Steering: pure pursuit on the look-ahead point, from the direction of travel.
        let target = seg.point_at(s + ld);
        let (dx, dy) = (target[0] - state.x, target[1] - state.y);
        let d = dx.hypot(dy).max(1e-3);
        let travel = match seg.gear {
            Gear::Forward => state.yaw,
            Gear::Reverse => state.yaw + std::f64::consts::PI,
        };
        let alpha = wrap_angle(dy.atan2(dx) - travel);
        let max_steer = self.vehicle.max_steer;
        let steer = (sign * (2.0 * self.vehicle.wheelbase * alpha.sin() / d).atan()).clamp(-max_steer, max_steer);

        // Speed: time-indexed reference plus along-track feedback, stopping at the segment end.
        let (s_ref, v_ff) = self.reference(seg, tau);
        let e = s_ref - s;
        let to_end = seg.length - s;
        let limit = if sign > 0.0 { self.vehicle.max_speed } else { -self.vehicle.min_speed };
        let decel = cfg.stop_decel.min(self.vehicle.max_accel).max(1e-3);
        let mut v = v_ff + (cfg.speed_gain * e).clamp(-cfg.max_speed_correction, cfg.max_speed_correction);
        if e > 0.0 {
            // Behind schedule: at least creep; when the reference already stands at the segment
            // end, close the gap at the correction speed (the stopping profile below still
            // brings the car to rest there) rather than exponentially.
            let floor = if s_ref >= seg.length - 1e-9 { cfg.max_speed_correction } else { cfg.creep_speed };
            v = v.max(floor);
        }
        v = v.clamp(0.0, limit).min((2.0 * decel * to_end.max(0.0)).sqrt());
        if to_end <= cfg.stop_tolerance {
            v = 0.0;
        }
        self.status = TrackerStatus { segment: self.seg, progress: s, along_track_error: e, cross_track_error: cross, lookahead: ld, target };
        self.last = Command { speed: sign * v, steer };
        self.last
    }

    /// Update the progress on the current segment from `state`; returns (progress, distance).
    fn locate(&mut self, state: &State, ld: f64) -> (f64, f64) {
        let seg = &self.segments[self.seg];
        let window = self.progress + ld.max(self.cfg.ld_max) + self.cfg.search_ahead;
        let (s, d) = seg.project(state.x, state.y, self.progress, window);
        self.progress = self.progress.max(s);
        (self.progress, d)
    }

    /// Cross-track error: distance from `pose` to the polyline of the segment being tracked (m).
    /// Evaluated on the current segment so that another, crossing, part of the trajectory does
    /// not hide a deviation.
    pub fn tracking_error(&self, pose: &Pose) -> f64 {
        match self.segments.get(self.seg) {
            Some(seg) => seg.distance(pose.x, pose.y),
            None => polyline_distance(&self.traj.points.iter().map(|p| [p.x, p.y]).collect::<Vec<_>>(), pose.x, pose.y),
        }
    }

    /// Distance from `pose` to the whole trajectory polyline (m).
    pub fn distance_to_trajectory(&self, pose: &Pose) -> f64 {
        polyline_distance(&self.traj.points.iter().map(|p| [p.x, p.y]).collect::<Vec<_>>(), pose.x, pose.y)
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::sim::tests::empty_scene;
    use crate::sim::{NoiseConfig, SimCar, SimConfig};
    use rstp_proto::kinematics::{rollout, Control};

    /// A trajectory from the kinematic model: `phases` of (duration s, steer rad, accel m/s^2),
    /// integrated at dt 0.1 from `start` and written in the planner's format
    /// ([`Trajectory::from_states`]).
    pub(crate) fn model_trajectory(start: State, phases: &[(f64, f64, f64)]) -> Trajectory {
        let dt = 0.1;
        let mut controls = vec![];
        for &(dur, steer, accel) in phases {
            for _ in 0..(dur / dt).round() as usize {
                controls.push(Control { steer, accel });
            }
        }
        let states = rollout(&start, &controls, dt, Vehicle::f1tenth().wheelbase);
        let x: Vec<f64> = states.iter().map(|s| s.x).collect();
        let y: Vec<f64> = states.iter().map(|s| s.y).collect();
        let c: Vec<f64> = states.iter().map(|s| s.yaw.cos()).collect();
        let sn: Vec<f64> = states.iter().map(|s| s.yaw.sin()).collect();
        Trajectory::from_states(&x, &y, &c, &sn, dt)
    }

    /// Forward along a left arc, stop, reverse along a right-steered arc, stop, forward again
    /// along a straight: a loop with a reverse segment and two gear shifts.
    pub(crate) fn loop_with_reverse() -> Trajectory {
        model_trajectory(
            State::new(0.0, 0.0, 0.0, 0.0),
            &[
                (0.8, 0.25, 1.0),  // accelerate to 0.8 m/s on a left arc
                (2.0, 0.25, 0.0),  // cruise on the arc
                (0.8, 0.25, -1.0), // stop on the arc
                (0.5, 0.0, 0.0),   // stand (the cusp)
                (0.6, -0.2, -1.0), // reverse, accelerating to -0.6 m/s
                (1.5, -0.2, 0.0),
                (0.6, -0.2, 1.0), // stop
                (0.5, 0.0, 0.0),  // stand
                (0.5, 0.0, 1.0),  // forward again, straight
                (0.5, 0.0, -1.0),
                (0.3, 0.0, 0.0),
            ],
        )
    }

    pub(crate) struct Run {
        pub max_err: f64,
        pub mean_err: f64,
        pub end_dist: f64,
        pub done: bool,
        pub t: f64,
        pub shifts: usize,
        pub max_speed: f64,
    }

    /// Track `traj` in the sim car on an empty map, starting at its first point at rest.
    pub(crate) fn run(traj: &Trajectory, noise: NoiseConfig, timeout: f64) -> Run {
        let scene = empty_scene();
        let p0 = traj.points[0];
        let cfg = SimConfig { noise, seed: 3, ..SimConfig::default() };
        let mut car = SimCar::new(&scene, State::from_pose(p0.pose(), 0.0), cfg).unwrap();
        let mut pp = PurePursuit::new(traj.clone(), scene.vehicle.clone(), PurePursuitConfig::default());
        let (mut max_err, mut sum, mut n, mut shifts, mut max_speed) = (0.0f64, 0.0, 0usize, 0, 0.0f64);
        let mut seg = 0;
        while !pp.is_done() && car.time() < timeout {
            let m = car.measured_state();
            let cmd = pp.control(car.time(), &m);
            if pp.current_segment() != seg {
                shifts += 1;
                seg = pp.current_segment();
            }
            car.step(cmd);
            let e = pp.tracking_error(&car.true_state().pose());
            max_err = max_err.max(e);
            sum += e;
            n += 1;
            max_speed = max_speed.max(car.true_state().v.abs());
        }
        let end = traj.points[traj.len() - 1];
        let s = car.true_state();
        Run {
            max_err,
            mean_err: sum / n.max(1) as f64,
            end_dist: (s.x - end.x).hypot(s.y - end.y),
            done: pp.is_done(),
            t: car.time(),
            shifts,
            max_speed,
        }
    }

    #[test]
    fn splits_at_cusps_and_absorbs_standing_points() {
        let traj = loop_with_reverse();
        let segs = split_segments(&traj, &PurePursuitConfig::default());
        let gears: Vec<Gear> = segs.iter().map(|s| s.gear).collect();
        assert_eq!(gears, vec![Gear::Forward, Gear::Reverse, Gear::Forward]);
        // Segments share their boundary (the cusp) and cover the whole trajectory.
        assert_eq!(segs[0].first, 0);
        assert_eq!(segs[0].last, segs[1].first);
        assert_eq!(segs[1].last, segs[2].first);
        assert_eq!(segs[2].last, traj.len() - 1);
        // Every moving edge of a segment has the segment's sign.
        for s in &segs {
            for j in s.first..s.last {
                let v = traj.points[j].v;
                assert!(v.abs() < 0.03 || v.signum() == s.gear.sign(), "edge {j} v {v} in a {:?} segment", s.gear);
            }
        }
        let total: f64 = segs.iter().map(|s| s.length).sum();
        assert!((total - traj.path_length()).abs() < 1e-9);
    }

    #[test]
    fn a_tracker_on_an_absolute_clock_waits_for_its_start_and_catches_up_when_started_late() {
        let traj = model_trajectory(State::new(0.0, 0.0, 0.0, 0.0), &[(1.0, 0.0, 1.0), (2.0, 0.0, 0.0), (1.0, 0.0, -1.0)]);
        let scene = empty_scene();
        let drive = |start: f64, from: f64, until: f64| {
            let mut car = SimCar::new(&scene, State::from_pose(traj.points[0].pose(), 0.0), SimConfig::default()).unwrap();
            let mut pp = PurePursuit::new(traj.clone(), scene.vehicle.clone(), PurePursuitConfig::default()).starting_at(start);
            assert_eq!(pp.start_time(), Some(start));
            let mut cmds = vec![];
            while car.time() + from < until {
                let cmd = pp.control(car.time() + from, &car.measured_state());
                cmds.push((car.time() + from, cmd.speed));
                car.step(cmd);
            }
            (cmds, car.true_state())
        };
        // Starts at t = 1: stands still until then, then drives.
        let (cmds, _) = drive(1.0, 0.0, 2.0);
        assert!(cmds.iter().filter(|(t, _)| *t < 1.0).all(|(_, v)| *v == 0.0));
        assert!(cmds.iter().any(|(t, v)| *t > 1.2 && *v > 0.1));
        // Adopted 0.4 s after its start: behind schedule, so it drives faster than the
        // reference for a while and is closer to where the schedule wants it than a car that
        // simply started the trajectory 0.4 s late.
        let (_, late) = drive(0.0, 0.4, 2.5);
        let (_, shifted) = drive(0.4, 0.4, 2.5);
        let want = traj.sample(traj.points[0].t + 2.5).unwrap();
        let gap = |s: State| (s.x - want.x).hypot(s.y - want.y);
        assert!(gap(late) < gap(shifted) - 0.1, "late {} shifted {}", gap(late), gap(shifted));
    }

    #[test]
    fn tiny_sign_jitter_does_not_make_a_segment() {
        // Forward 1 m, one 1 cm backward wobble, forward again.
        let mut pts = vec![];
        let mut x: f64 = 0.0;
        for j in 0..25 {
            let v = if j == 10 { -0.1 } else { 0.5 };
            pts.push(rstp_proto::TrajPoint { t: j as f64 * 0.1, x, y: 0.0, yaw: 0.0, v });
            x += v * 0.1;
        }
        let segs = split_segments(&Trajectory::new(pts), &PurePursuitConfig::default());
        assert_eq!(segs.len(), 1);
        assert_eq!(segs[0].gear, Gear::Forward);
    }

    #[test]
    fn lookahead_is_speed_dependent_and_clamped() {
        let c = PurePursuitConfig::default();
        assert_eq!(c.lookahead(0.0), 0.15);
        assert!((c.lookahead(-1.0) - 0.35).abs() < 1e-12);
        assert!((c.lookahead(2.5) - 0.65).abs() < 1e-12);
        let c = PurePursuitConfig { lookahead_gain: 0.6, ld_min: 0.25, ld_max: 1.0, ..c };
        assert!((c.lookahead(-1.0) - 0.85).abs() < 1e-12);
        assert_eq!(c.lookahead(2.5), 1.0);
    }

    #[test]
    fn reverse_steering_sign() {
        // A straight reverse path along -x; the car stands beside it at y = +0.2, facing +x.
        // Backing up, its rear (pointing at -x) must swing towards -y, i.e. the heading must turn
        // counter-clockwise: yaw rate = v tan(delta) / L > 0 with v < 0 needs delta < 0.
        let pts: Vec<_> = (0..20)
            .map(|j| rstp_proto::TrajPoint { t: j as f64 * 0.1, x: -0.05 * j as f64, y: 0.0, yaw: 0.0, v: -0.5 })
            .collect();
        let traj = Trajectory::new(pts);
        let mut pp = PurePursuit::new(traj.clone(), Vehicle::f1tenth(), PurePursuitConfig::default());
        assert_eq!(pp.segments()[0].gear, Gear::Reverse);
        let cmd = pp.control(0.0, &State::new(0.0, 0.2, 0.0, -0.5));
        assert!(cmd.steer < 0.0, "steer {}", cmd.steer);
        assert!(cmd.speed < 0.0, "reverse gear must command a negative speed, got {}", cmd.speed);
        // Mirror: to the right of the path, steer left.
        let mut pp = PurePursuit::new(traj.clone(), Vehicle::f1tenth(), PurePursuitConfig::default());
        assert!(pp.control(0.0, &State::new(0.0, -0.2, 0.0, -0.5)).steer > 0.0);
        // And the same offset driving forward steers the other way (towards the path).
        let fwd: Vec<_> = (0..20)
            .map(|j| rstp_proto::TrajPoint { t: j as f64 * 0.1, x: 0.05 * j as f64, y: 0.0, yaw: 0.0, v: 0.5 })
            .collect();
        let mut pp = PurePursuit::new(Trajectory::new(fwd), Vehicle::f1tenth(), PurePursuitConfig::default());
        assert!(pp.control(0.0, &State::new(0.0, 0.2, 0.0, 0.5)).steer < 0.0);
        // Closed form: forward, look-ahead point at (Ld, 0) from (0, 0.2): alpha = atan2(-0.2, Ld).
        let ld = PurePursuitConfig::default().lookahead(0.5);
        let mut pp = PurePursuit::new(
            Trajectory::new(
                (0..40)
                    .map(|j| rstp_proto::TrajPoint { t: j as f64 * 0.1, x: 0.05 * j as f64, y: 0.0, yaw: 0.0, v: 0.5 })
                    .collect(),
            ),
            Vehicle::f1tenth(),
            PurePursuitConfig::default(),
        );
        let cmd = pp.control(0.0, &State::new(0.0, 0.2, 0.0, 0.5));
        // The projection of (0, 0.2) is s = 0, the look-ahead point (ld, 0).
        let d = ld.hypot(0.2);
        let alpha = (-0.2f64).atan2(ld);
        let expect = (2.0 * 0.319 * alpha.sin() / d).atan().clamp(-0.4, 0.4);
        assert!((cmd.steer - expect).abs() < 1e-9, "steer {} expected {expect}", cmd.steer);
    }

    #[test]
    fn tracks_reverse_arcs_steered_left_and_right() {
        // Reverse at 0.6 m/s with the wheels at +0.25 rad (steered left: the heading turns
        // clockwise) and at -0.25 rad (the mirror image).
        for steer in [0.25, -0.25] {
            let traj = model_trajectory(
                State::new(0.0, 0.0, 0.3, 0.0),
                &[(0.6, steer, -1.0), (3.0, steer, 0.0), (0.6, steer, 1.0), (0.3, 0.0, 0.0)],
            );
            assert!(traj.points.iter().all(|p| p.v <= 1e-12));
            let turned = traj.points[traj.len() - 1].yaw - 0.3;
            assert!(turned * steer < 0.0 && turned.abs() > 1.0, "the reference turns against the steering: {turned}");
            let r = run(&traj, NoiseConfig::OFF, traj.duration() + 10.0);
            eprintln!(
                "reverse arc, steer {steer}: max err {:.4} m, mean {:.4} m, end {:.4} m, t {:.2} s of {:.2} s",
                r.max_err,
                r.mean_err,
                r.end_dist,
                r.t,
                traj.duration()
            );
            assert!(r.done, "not done after {} s", r.t);
            assert!(r.max_err < 0.02, "max cross-track error {} m", r.max_err);
            assert!(r.end_dist < 0.05, "ended {} m from the end", r.end_dist);
        }
    }

    #[test]
    fn tracks_a_tight_fast_s_curve() {
        // 1.2 m/s, near full lock left then right: the curvature jumps, pure pursuit cuts in.
        let traj = model_trajectory(
            State::new(0.0, 0.0, 0.0, 0.0),
            &[(1.2, 0.0, 1.0), (1.5, 0.38, 0.0), (1.5, -0.38, 0.0), (0.5, 0.0, 0.0), (1.2, 0.0, -1.0), (0.2, 0.0, 0.0)],
        );
        let r = run(&traj, NoiseConfig::OFF, traj.duration() + 10.0);
        eprintln!(
            "s-curve: max err {:.4} m, mean {:.4} m, end {:.4} m, t {:.2} s of {:.2} s",
            r.max_err,
            r.mean_err,
            r.end_dist,
            r.t,
            traj.duration()
        );
        assert!(r.done);
        assert!(r.max_err < 0.10, "max cross-track error {} m", r.max_err);
        assert!(r.end_dist < 0.15);
    }

    #[test]
    fn tracks_a_loop_with_a_reverse_segment() {
        let traj = loop_with_reverse();
        let r = run(&traj, NoiseConfig::OFF, traj.duration() + 10.0);
        eprintln!(
            "loop: max err {:.4} m, mean {:.4} m, end {:.4} m, t {:.2} s of {:.2} s, shifts {}",
            r.max_err,
            r.mean_err,
            r.end_dist,
            r.t,
            traj.duration(),
            r.shifts
        );
        assert!(r.done, "not done after {} s", r.t);
        assert_eq!(r.shifts, 2, "two gear shifts expected");
        // The brief asks for < 0.10 m; measured 0.006 m, so regressions show well before that.
        assert!(r.max_err < 0.03, "max cross-track error {} m", r.max_err);
        assert!(r.end_dist < 0.05, "ended {} m from the end", r.end_dist);
        // On schedule: done within 0.5 s of the trajectory's end (it ends standing 0.3 s).
        assert!((r.t - traj.duration()).abs() < 0.5, "took {} s for a {} s trajectory", r.t, traj.duration());
        assert!(r.max_speed <= 2.5);
    }

    #[test]
    fn tracks_the_loop_under_localisation_noise() {
        let traj = loop_with_reverse();
        let noise = NoiseConfig { sigma_xy: 0.03, sigma_yaw: 0.03 };
        let r = run(&traj, noise, traj.duration() + 10.0);
        eprintln!("loop, noise 0.03: max err {:.4} m, mean {:.4} m, end {:.4} m", r.max_err, r.mean_err, r.end_dist);
        assert!(r.done);
        assert!(r.max_err < 0.03, "max cross-track error {} m", r.max_err);
        assert!(r.end_dist < 0.15);
    }

    #[test]
    fn recovers_from_a_lateral_offset_without_oscillating() {
        // Straight along +x at 1 m/s; the car starts 0.3 m to the left of it.
        let traj = model_trajectory(State::default(), &[(1.0, 0.0, 1.0), (4.0, 0.0, 0.0), (1.0, 0.0, -1.0)]);
        let scene = empty_scene();
        let mut car = SimCar::new(&scene, State::new(0.0, 0.3, 0.0, 0.0), SimConfig::default()).unwrap();
        let mut pp = PurePursuit::new(traj.clone(), scene.vehicle.clone(), PurePursuitConfig::default());
        let (mut min_y, mut late_max) = (f64::INFINITY, 0.0f64);
        while !pp.is_done() && car.time() < 20.0 {
            let cmd = pp.control(car.time(), &car.true_state());
            car.step(cmd);
            let y = car.true_state().y;
            min_y = min_y.min(y);
            if car.time() > 3.0 {
                late_max = late_max.max(y.abs());
            }
        }
        eprintln!("offset recovery: overshoot {:.4} m, error after 3 s {:.4} m", -min_y, late_max);
        assert!(pp.is_done());
        assert!(min_y > -0.03, "overshot to y = {min_y}");
        assert!(late_max < 0.01, "still {late_max} m off after 3 s");
    }

    #[test]
    fn brakes_in_time_for_an_abrupt_cusp() {
        // A planner-like profile without ramps: 0.8 m/s forward for 1.2 m, then at once 0.8 m/s
        // in reverse back to the start. The car (2 m/s^2) cannot follow the jumps: it must brake
        // ahead of the cusp on its own, not overshoot by v^2 / 2a = 0.16 m.
        let pts: Vec<_> = (0..=30)
            .map(|j| {
                let (x, v) = if j <= 15 { (0.08 * j as f64, if j < 15 { 0.8 } else { -0.8 }) } else { (1.2 - 0.08 * (j - 15) as f64, -0.8) };
                rstp_proto::TrajPoint { t: j as f64 * 0.1, x, y: 0.0, yaw: 0.0, v: if j == 30 { 0.0 } else { v } }
            })
            .collect();
        let traj = Trajectory::new(pts);
        let scene = empty_scene();
        let mut car = SimCar::new(&scene, State::default(), SimConfig::default()).unwrap();
        let mut pp = PurePursuit::new(traj.clone(), scene.vehicle.clone(), PurePursuitConfig::default());
        assert_eq!(pp.segments().len(), 2);
        let mut max_x = 0.0f64;
        while !pp.is_done() && car.time() < 15.0 {
            let cmd = pp.control(car.time(), &car.true_state());
            car.step(cmd);
            max_x = max_x.max(car.true_state().x);
        }
        eprintln!("abrupt cusp: overshoot {:.4} m, done at {:.2} s of {:.2} s", max_x - 1.2, car.time(), traj.duration());
        assert!(pp.is_done());
        assert!(car.time() < traj.duration() + 1.5, "late: {} s", car.time());
        assert!(max_x - 1.2 < 0.03, "overshot the cusp by {} m", max_x - 1.2);
        assert!(max_x - 1.2 > -0.05, "stopped {} m short of the cusp", 1.2 - max_x);
        assert!(car.true_state().x.abs() < 0.1);
    }

    #[test]
    fn waits_at_the_start_of_a_delayed_trajectory() {
        // The trajectory stands for 2 s, then drives 1 m straight: the car must not leave early.
        let traj = model_trajectory(State::new(0.0, 0.0, 0.0, 0.0), &[(2.0, 0.0, 0.0), (1.0, 0.0, 1.0), (1.0, 0.0, -1.0)]);
        let scene = empty_scene();
        let mut car = SimCar::new(&scene, State::default(), SimConfig::default()).unwrap();
        let mut pp = PurePursuit::new(traj.clone(), scene.vehicle.clone(), PurePursuitConfig::default());
        while car.time() < 1.9 {
            let cmd = pp.control(car.time(), &car.true_state());
            car.step(cmd);
        }
        assert!(car.true_state().x.abs() < 1e-9, "left early: x = {}", car.true_state().x);
        while !pp.is_done() && car.time() < 15.0 {
            let cmd = pp.control(car.time(), &car.true_state());
            car.step(cmd);
        }
        assert!(pp.is_done());
        assert!((car.true_state().x - 1.0).abs() < 0.1, "x = {}", car.true_state().x);
    }

    #[test]
    fn done_commands_stop() {
        let traj = Trajectory::new(vec![
            rstp_proto::TrajPoint { t: 0.0, x: 0.0, y: 0.0, yaw: 0.0, v: 0.0 },
            rstp_proto::TrajPoint { t: 0.1, x: 0.0, y: 0.0, yaw: 0.0, v: 0.0 },
        ]);
        let mut pp = PurePursuit::new(traj, Vehicle::f1tenth(), PurePursuitConfig::default());
        let cmd = pp.control(0.0, &State::default());
        assert!(pp.is_done());
        assert_eq!(cmd.speed, 0.0);
        // Not done when far from the end.
        let traj = model_trajectory(State::default(), &[(1.0, 0.0, 1.0), (1.0, 0.0, -1.0)]);
        let mut pp = PurePursuit::new(traj, Vehicle::f1tenth(), PurePursuitConfig::default());
        let cmd = pp.control(0.0, &State::default());
        assert!(!pp.is_done());
        assert!(cmd.speed > 0.0);
    }

    #[test]
    fn tracking_error_is_the_distance_to_the_polyline() {
        let traj = model_trajectory(State::default(), &[(1.0, 0.0, 1.0), (1.0, 0.0, -1.0)]);
        let pp = PurePursuit::new(traj, Vehicle::f1tenth(), PurePursuitConfig::default());
        assert!((pp.tracking_error(&Pose::new(0.5, 0.3, 0.0)) - 0.3).abs() < 1e-9);
        assert!((pp.tracking_error(&Pose::new(-0.4, 0.3, 0.0)) - 0.5).abs() < 1e-9);
    }

    /// A planner-style trajectory (as `rstp-server`'s trapezoidal speed profile writes one): a
    /// chain of constant-steering pieces `(gear sign, steer rad, length m)`, each single-gear run
    /// driven with a trapezoid (accelerate at 1 m/s^2 to 0.8 m/s, brake to rest at its end, no
    /// standing at a cusp), sampled every 0.1 s with the instantaneous signed speed. The samples
    /// do not fall on the cusps, so the edge across a cusp carries the old gear's sign while it
    /// moves the new gear's way, and the segments end and start on full-lock arcs.
    pub(crate) fn planner_trajectory(start: Pose, pieces: &[(f64, f64, f64)]) -> Trajectory {
        let (a, vmax, dt): (f64, f64, f64) = (1.0, 0.8, 0.1);
        let wheelbase = Vehicle::f1tenth().wheelbase;
        // Pose after driving `d` m (signed) on a piece of steering `steer` from `p`.
        let drive = |p: Pose, sign: f64, steer: f64, d: f64| -> Pose {
            let k = steer.tan() / wheelbase;
            let ds = sign * d;
            if k.abs() < 1e-9 {
                return Pose::new(p.x + ds * p.yaw.cos(), p.y + ds * p.yaw.sin(), p.yaw);
            }
            let yaw = p.yaw + k * ds;
            Pose::new(p.x + (yaw.sin() - p.yaw.sin()) / k, p.y - (yaw.cos() - p.yaw.cos()) / k, yaw)
        };
        // Runs of equal gear: (sign, pieces).
        let mut runs: Vec<(f64, Vec<(f64, f64)>)> = vec![];
        for &(sign, steer, len) in pieces {
            match runs.last_mut() {
                Some(r) if r.0 == sign => r.1.push((steer, len)),
                _ => runs.push((sign, vec![(steer, len)])),
            }
        }
        let mut pts = vec![];
        let (mut t_run, mut pose) = (0.0, start);
        let mut next_sample = 0.0f64;
        for (sign, run) in &runs {
            let length: f64 = run.iter().map(|r| r.1).sum();
            let peak = vmax.min((a * length).sqrt());
            let (t_acc, t_cruise) = (peak / a, ((length - peak * peak / a) / peak).max(0.0));
            let duration = 2.0 * t_acc + t_cruise;
            let at = |tau: f64| -> (f64, f64) {
                if tau <= t_acc {
                    (0.5 * a * tau * tau, a * tau)
                } else if tau <= t_acc + t_cruise {
                    (0.5 * peak * t_acc + peak * (tau - t_acc), peak)
                } else {
                    let left = (duration - tau).max(0.0);
                    (length - 0.5 * a * left * left, a * left)
                }
            };
            let pose_at = |d: f64| -> Pose {
                let (mut p, mut rest) = (pose, d);
                for &(steer, len) in run {
                    let step = rest.min(len);
                    p = drive(p, *sign, steer, step);
                    rest -= step;
                    if rest <= 0.0 {
                        break;
                    }
                }
                p
            };
            while next_sample < t_run + duration - 1e-9 {
                let (d, v) = at(next_sample - t_run);
                let p = pose_at(d);
                pts.push(rstp_proto::TrajPoint { t: next_sample, x: p.x, y: p.y, yaw: p.yaw, v: sign * v });
                next_sample += dt;
            }
            pose = pose_at(length);
            t_run += duration;
        }
        pts.push(rstp_proto::TrajPoint { t: t_run, x: pose.x, y: pose.y, yaw: pose.yaw, v: 0.0 });
        Trajectory::new(pts)
    }

    /// Track `traj` from its first point at rest; returns (max cross-track error to the whole
    /// trajectory, per segment boundary the distance and heading error of the car to the cusp
    /// when the tracker shifted, done).
    fn run_through_cusps(traj: &Trajectory) -> (f64, Vec<(f64, f64)>, bool) {
        let scene = empty_scene();
        let p0 = traj.points[0];
        let mut car = SimCar::new(&scene, State::from_pose(p0.pose(), 0.0), SimConfig::default()).unwrap();
        let mut pp = PurePursuit::new(traj.clone(), scene.vehicle.clone(), PurePursuitConfig::default());
        let (mut max_err, mut shifts, mut seg) = (0.0f64, vec![], 0);
        while !pp.is_done() && car.time() < traj.duration() + 10.0 {
            let s = car.true_state();
            let cmd = pp.control(car.time(), &s);
            if pp.current_segment() != seg {
                seg = pp.current_segment();
                let cusp = traj.points[pp.segments()[seg].first];
                shifts.push(((s.x - cusp.x).hypot(s.y - cusp.y), wrap_angle(s.yaw - cusp.yaw).abs()));
            }
            car.step(cmd);
            max_err = max_err.max(pp.distance_to_trajectory(&car.true_state().pose()));
        }
        (max_err, shifts, pp.is_done())
    }

    #[test]
    fn the_extension_never_folds_back_at_a_sampled_cusp() {
        // Reverse 0.45 m at full lock, then forward: the last edge of the reverse segment goes
        // across the cusp and points forward. The extension must leave the segment end the way
        // the reverse gear drives (away from the segment), else the projection jumps onto it.
        let traj = planner_trajectory(Pose::new(0.0, 0.0, 0.0), &[(-1.0, 0.4, 0.45), (1.0, -0.4, 1.5)]);
        let segs = split_segments(&traj, &PurePursuitConfig::default());
        assert_eq!(segs.len(), 2);
        let s0 = &segs[0];
        let (e, x) = (s0.pts[s0.n_path - 1], s0.pts[s0.n_path]);
        let q = traj.points[s0.last];
        let backwards = [-(q.yaw.cos()), -(q.yaw.sin())];
        let along = ((x[0] - e[0]) * backwards[0] + (x[1] - e[1]) * backwards[1]) / (x[0] - e[0]).hypot(x[1] - e[1]);
        assert!(along > 0.9, "the extension of the reverse segment points {along} along the reverse direction");
    }

    #[test]
    fn three_point_turn_at_full_lock_stays_on_the_path() {
        // The lab map's tight corners: Hybrid A* answers with Reeds-Shepp manoeuvres at full
        // lock, a few centimetres from the walls (docs/results.md). Forward at full lock left,
        // reverse at full lock right, forward at full lock left: the car must reach each cusp
        // where and as the plan does (an outward heading error on a full-lock arc can never be
        // steered out) and stay within 3 cm of the path. (Measured: 1.5-2.5 cm, within 1 cm and
        // 0.02 rad of the cusps; with the former straight extension the car stopped 0.1-0.25 m
        // short of the cusps, 0.6-1.0 rad off, and left the path by 0.9 m.)
        for (l1, l2) in [(1.2, 0.45), (0.9, 0.8), (1.5, 0.6)] {
            let traj = planner_trajectory(Pose::new(0.0, 0.0, 0.0), &[(1.0, 0.4, l1), (-1.0, -0.4, l2), (1.0, 0.4, 1.5)]);
            let (max_err, shifts, done) = run_through_cusps(&traj);
            eprintln!("three-point turn {l1}/{l2}: max err {max_err:.4} m, at the cusps (distance m, heading rad) {shifts:.3?}");
            assert!(done);
            assert_eq!(shifts.len(), 2);
            for (d, yaw) in &shifts {
                assert!(*d < 0.04, "shifted {d} m from the cusp");
                assert!(*yaw < 0.03, "heading {yaw} rad off the plan's at the cusp");
            }
            assert!(max_err < 0.03, "max cross-track error {max_err} m");
        }
    }

    #[test]
    fn tight_ninety_degree_turn_is_not_cut() {
        // Straight 1 m, a 90-degree turn at full lock (radius 0.75 m), straight 1 m, at the
        // planner's 0.8 m/s: pure pursuit cuts into the turn by about Ld^2 / (8 R); the default
        // look-ahead keeps that within 2.5 cm (measured 1.9 cm; the former 0.3 s / 0.2 m: 2.9 cm).
        let r = Vehicle::f1tenth().wheelbase / 0.4f64.tan();
        let traj = planner_trajectory(
            Pose::new(0.0, 0.0, 0.0),
            &[(1.0, 0.0, 1.0), (1.0, 0.4, r * std::f64::consts::FRAC_PI_2), (1.0, 0.0, 1.0)],
        );
        let end = traj.points[traj.len() - 1];
        assert!((end.yaw - std::f64::consts::FRAC_PI_2).abs() < 1e-9);
        let (max_err, _, done) = run_through_cusps(&traj);
        eprintln!("90-degree turn: max err {max_err:.4} m");
        assert!(done);
        assert!(max_err < 0.025, "max cross-track error {max_err} m");
    }

    #[test]
    fn polyline_distance_matches_parry2ds_polyline_distance() {
        use parry2d_f64::math::{Pose as Iso, Vector};
        use parry2d_f64::shape::Polyline;
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        for _ in 0..200 {
            let n = rng.random_range(2..12);
            let pts: Vec<[f64; 2]> = (0..n).map(|_| [rng.random_range(-2.0..2.0), rng.random_range(-2.0..2.0)]).collect();
            let line = Polyline::new(pts.iter().map(|p| Vector::new(p[0], p[1])).collect(), None);
            let (x, y) = (rng.random_range(-3.0..3.0), rng.random_range(-3.0..3.0));
            let reference = parry2d_f64::query::PointQuery::distance_to_point(&line, &Iso::IDENTITY, Vector::new(x, y), true);
            let d = polyline_distance(&pts, x, y);
            assert!((d - reference).abs() < 1e-9, "{d} vs parry2d {reference} for ({x}, {y}) and {pts:?}");
        }
    }
}
