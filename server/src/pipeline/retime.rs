//! Retiming (ours, not in the paper): a candidate whose path is clear of the map but meets a
//! moving box at the wrong moment gets a new speed profile along the *same path*, one that lets
//! the box pass (or slips by it first), which the safety filter then sees beside the candidate.
//!
//! This is the path-velocity decomposition of motion planning among moving obstacles (Kant and
//! Zucker, 1986): the path fixes where the car goes, a time law `s(t)` (arc length along the path
//! at each of the trajectory's times) fixes when. In the composed scenes most candidates that the
//! filter rejects cut the moving box's sweep at the wrong time: on 2026-12-18 (commit cbaef14)
//! `plan --explain` over the 27 CS_1 starts that stopped found 282 of 2,170 candidates (117 samples
//! and 165 kinematic fits) clear of the map and touching only the box.
//!
//! **The time law.** Arc length is cut into cells `ds` apart (a cusp of the path, where the gear
//! changes, gets a cell of its own); the trajectory's pose `j` (time `t0 + j dt`) sits on cell
//! `c_j`, so its speed is `(c_{j+1} - c_j) ds / dt`. A dynamic programme over (time, cell, last
//! step) finds the `c_0 = 0, ..., c_{n-1} = last cell` that minimises
//!
//! ```text
//! sum_j (s(c_j) - s~_j)^2 + w_accel (v_j - v_{j-1})^2
//! ```
//!
//! (`s~_j`: the candidate's own arc length at pose `j`, so the retimed trajectory keeps as close to
//! the candidate's timing as the box allows) subject to
//! * the car's acceleration, `|v_j - v_{j-1}| <= max_accel dt` (a gear change counts both sides'
//!   speeds: the car stops at a cusp), starting at rest, and arriving at the goal at most one
//!   acceleration step from rest;
//! * a top speed `max_speed`, and near every stop (cusp, goal) the speed from which the car can
//!   still brake there, `sqrt(2 max_accel d) + max_accel dt`;
//! * the filter's yaw-increment bound `|dphi| <= r_max dt` between consecutive poses;
//! * every pose at least `box_margin` from every moving box at its time.
//!
//! The cells lie on the candidate's path (positions interpolated linearly between its poses, the
//! heading along the shorter arc), so the map clearance is the path's own: a path that touches the
//! map anywhere is not retimed. With `ds = 0.02 m` and `dt = 0.1 s` speeds come in steps of
//! 0.2 m/s and one step of 0.2 m/s per 0.1 s is the F1TENTH car's 2 m/s^2; a 10 m path has about
//! 500 cells and the programme visits at most `n x cells x speeds` states (tested against brute
//! force on small grids). One retiming of a 6 m path takes 1.8 ms, 4.3 ms with the rest repair
//! below (2026-12-21, commit 6a03a33; `cargo bench -p rstp-server --bench retime`:
//! `retime/crossing_box`, `retime/box_parks_beside_the_path`).
//!
//! **Where a box comes to rest.** A box that stops (after `t_end`, or where it is at the horizon's
//! end) blocks its resting place for good, and waiting only makes the car arrive later. A first
//! version (2026-12-18, commit cbaef14) found that 515 of 533 attempts on CS_1's failed starts ran
//! into exactly that: the samples turn north at the corridor's west end, where CS_1's box parks at
//! 7.1 s. So a path that passes
//! closer than `box_margin` to a box's resting place is first pushed clear of it by the clearance
//! repair ([`crate::pipeline::repair`], against the map and the boxes parked there, `rest_repair`), then
//! retimed. A path that cannot be pushed clear is timed as it is (since 2026-12-20, commit
//! 04be6b2): the programme knows when each box gets to its resting place, so a car that passes
//! there before the box arrives keeps its time law (before, such a path was given up; in CS_3,
//! whose three boxes all park on the car's routes, 101 of the 143 logged retimings and splices of
//! one failed start ended there).
//!
//! **Timing slack.** The car never runs exactly on time (tracking lag, the plan's latency), and a
//! time law that slips past the box by the margin at the planned instant is one a late car meets.
//! So every retimed pose keeps the margin from `early_s` before its time to `late_s` after it.
//!
//! **In the planner** ([`crate::pipeline::plan`]) a batch that has no acceptable candidate is extended, before
//! the next batch is drawn, by the retimings of its samples and kinematic fits that meet a box
//! (`safety_filter::run_filter_extended`), and the filter chooses again among them all. A batch
//! that already has an acceptable candidate is not retimed: the retimings are for the requests
//! that would otherwise stop, and a plan timed close behind the box is not preferred over one that
//! keeps clear of it anyway. As with the fits nothing is taken on trust: the filter checks a
//! retimed candidate like any other (clearance, speed, yaw increments, the tracking check). Scenes
//! without moving boxes never retime. [`RetimeSettings::enabled`] false (`--retime off`) is the
//! pipeline without it.
//!
//! **Measured** (2026-12-18, commit edb7546; `rstp-server eval --scene scenes/cs1.toml|cs2.toml
//! --starts data/test_sets/d_c.json --planner rstp --tracker pure-pursuit --seed 0 [--retime off]`,
//! the shipped models of that day, shared rule at nu 0.3, N_retry 5, idle 2-core machine, back to
//! back): failures over the 79 D_C starts CS_1 27 -> **23**, CS_2 16 -> **11**, no tracked
//! collision either way. Timing a path that no push clears (2026-12-20, commit 04be6b2; the same
//! command on `scenes/cs3.toml` and `data/test_sets/d_c3.json`): CS_3's failures 25 -> **5** of 79,
//! CS_1 and CS_2 unchanged. Retiming every batch (eager) instead of only the rejected ones gave the
//! same failure counts, but the filter then chose a retimed plan that crosses just behind the box,
//! which the late car met in the closed-loop demo: hence the lazy extension and the timing slack.
//! The rest of those runs and the settings tried: `docs/results-history.md` ("From the module
//! docs").

use crate::pipeline::repair::RepairSettings;
use rstp_proto::geometry::{Footprint, Obstacles};
use rstp_proto::pose::wrap_angle;
use rstp_proto::{MovingBox, Pose, Vehicle};

/// Grid and limits of the retiming.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RetimeSettings {
    /// Off: no candidate is retimed.
    pub enabled: bool,
    /// Arc-length cell size (m); speeds are whole multiples of `ds / dt`.
    pub ds: f64,
    /// Clearance (m) that every retimed pose keeps from every moving box at its time.
    pub box_margin: f64,
    /// Top speed along the path (m/s); the car's own top speed caps it.
    pub max_speed: f64,
    /// Weight of the speed increments ((m/s)^-2) against the timing deviation (m^-2).
    pub w_accel: f64,
    /// Each retimed pose keeps `box_margin` from the boxes also this long (s) before its time ...
    pub early_s: f64,
    /// ... and this long after it: a car that runs late by up to `late_s` (tracking lag, the
    /// plan's latency) or early by up to `early_s` still keeps the margin.
    pub late_s: f64,
    /// The clearance repair ([`crate::pipeline::repair`]) of a path that passes where a box stands at the
    /// horizon's end, against the map and the boxes parked there, aiming for `box_margin +`
    /// [`REST_REPAIR_EXTRA_M`]; `iterations = 0`: such a path is not retimed.
    pub rest_repair: RepairSettings,
}

/// The rest repair works on the poses within this distance (m) of a parked box (and the repair's
/// spread either side of them).
pub const REST_REACH_M: f64 = 0.5;

/// How much further than `box_margin` the repair of a path through a box's resting place pushes
/// (m), so that the repaired path keeps the margin after the repair's last partial step.
pub const REST_REPAIR_EXTRA_M: f64 = 0.02;

impl Default for RetimeSettings {
    fn default() -> Self {
        Self { enabled: true, ds: 0.02, box_margin: 0.06, max_speed: 1.6, w_accel: 1.0, early_s: 0.2, late_s: 0.5, rest_repair: RepairSettings::with_iterations(100) }
    }
}

impl RetimeSettings {
    /// The default retiming, on or off.
    pub fn switched(on: bool) -> Self {
        Self { enabled: on, ..Self::default() }
    }
}

/// The limits the retimed trajectory must keep besides the boxes: the filter's yaw-increment bound
/// per step (`r_max dt`, rad) and the step `dt` (s).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Limits {
    pub max_yaw_step: f64,
    pub dt: f64,
}

/// Whole steps of `dt` in `s` seconds (0 for a non-positive or non-finite `s`).
fn steps_of(s: f64, dt: f64) -> usize {
    if s.is_finite() && s > 0.0 {
        (s / dt).round() as usize
    } else {
        0
    }
}

/// Motion shorter than this (m) between two poses counts as standing still.
const REST_STEP_M: f64 = 1e-4;

/// Arc length along `poses` at each pose (m): 0 at the first, the path's length at the last.
pub(crate) fn arc_length(poses: &[Pose]) -> Vec<f64> {
    let mut s = Vec::with_capacity(poses.len());
    if poses.is_empty() {
        return s;
    }
    s.push(0.0);
    for w in poses.windows(2) {
        s.push(s[s.len() - 1] + w[0].distance(&w[1]));
    }
    s
}

/// The candidate's path: cumulative arc length at each pose and the gear of each step.
struct Path<'a> {
    poses: &'a [Pose],
    /// `s[j]`: arc length at pose `j` (non-decreasing, `s[0] = 0`).
    s: Vec<f64>,
    /// Gear of the step `j -> j + 1`: +1 forward, -1 reverse, 0 standing still.
    gear: Vec<i8>,
}

impl<'a> Path<'a> {
    fn new(poses: &'a [Pose]) -> Self {
        let gear = poses
            .windows(2)
            .map(|w| {
                let (a, b) = (w[0], w[1]);
                let mid = a.yaw + 0.5 * wrap_angle(b.yaw - a.yaw);
                let along = (b.x - a.x) * mid.cos() + (b.y - a.y) * mid.sin();
                if a.distance(&b) < REST_STEP_M { 0 } else if along >= 0.0 { 1 } else { -1 }
            })
            .collect();
        Self { poses, s: arc_length(poses), gear }
    }

    fn length(&self) -> f64 {
        self.s.last().copied().unwrap_or(0.0)
    }

    /// Arc lengths where the gear changes (between two moving steps, standing still between them
    /// or not).
    fn cusps(&self) -> Vec<f64> {
        let mut out = Vec::new();
        let mut last: i8 = 0;
        for (j, &g) in self.gear.iter().enumerate() {
            if g == 0 {
                continue;
            }
            if last != 0 && g != last {
                out.push(self.s[j]);
            }
            last = g;
        }
        out
    }

    /// The pose at arc length `s`: on the moving step that contains it, positions linear and the
    /// heading along the shorter arc; the first pose at 0 and the last at the end.
    fn at(&self, s: f64) -> Pose {
        let n = self.poses.len();
        if s <= 0.0 {
            return self.poses[0];
        }
        if s >= self.length() {
            return self.poses[n - 1];
        }
        // The step j with s[j] <= s < s[j + 1] (zero-length steps are skipped by construction).
        let j = self.s.partition_point(|&x| x <= s).saturating_sub(1).min(n - 2);
        let (a, b) = (self.poses[j], self.poses[j + 1]);
        let f = ((s - self.s[j]) / (self.s[j + 1] - self.s[j])).clamp(0.0, 1.0);
        Pose::new(a.x + f * (b.x - a.x), a.y + f * (b.y - a.y), a.yaw + f * wrap_angle(b.yaw - a.yaw))
    }
}

/// The time law's box test: `clear(p, t)` when the footprint at `p` keeps `box_margin` from every
/// moving box at time `t`, and how many steps before (`early`) and after (`late`) its own time a
/// pose must keep it: the car that runs early or late by that much still keeps the margin.
fn box_test<'a>(
    obstacles: &'a Obstacles<'a>,
    vehicle: &'a Vehicle,
    settings: &RetimeSettings,
    dt: f64,
) -> (impl Fn(&Pose, f64) -> bool + 'a, usize, usize) {
    let margin = settings.box_margin;
    let cap = margin + 1e-3;
    let clear = move |p: &Pose, t: f64| obstacles.box_clearance(vehicle, p, t, cap) >= margin;
    (clear, steps_of(settings.early_s, dt), steps_of(settings.late_s, dt))
}

/// The retimed trajectory of `poses` (pose `j` at scene time `t0 + j dt`), or `None` when there is
/// nothing to retime or no time law works: retiming is off, there are no moving boxes, the
/// candidate already keeps `box_margin` from them, its path touches the map, or no speed profile
/// within the limits avoids the boxes and reaches the goal in time.
pub fn retime(
    poses: &[Pose],
    t0: f64,
    obstacles: &Obstacles<'_>,
    vehicle: &Vehicle,
    limits: &Limits,
    settings: &RetimeSettings,
) -> Option<Vec<Pose>> {
    let dt = limits.dt;
    // The grid's own preconditions are `time_along`'s.
    let ok = settings.enabled && !obstacles.boxes.is_empty() && t0.is_finite() && poses.iter().all(Pose::is_finite);
    if !ok {
        return None;
    }
    let (box_clear, early, late) = box_test(obstacles, vehicle, settings, dt);
    let window = |j: usize| j.saturating_sub(early)..=j + late;
    let clear_around = |p: &Pose, j: usize| window(j).all(|k| box_clear(p, t0 + k as f64 * dt));
    if poses.iter().enumerate().all(|(j, p)| clear_around(p, j)) {
        return None;
    }
    time_along(poses, &Path::new(poses).s, t0, obstacles, vehicle, limits, settings)
}

/// A time law along the path `poses` (in driving order, any spacing, the first one the start
/// and the last one the goal): `s_ref.len()` poses at scene times `t0 + j dt`, the arc length at
/// pose `j` as close to `s_ref[j]` as the limits and the boxes allow (see the module docs; the
/// path is first pushed clear of where a box comes to rest). `None` when no time law works or the
/// path touches the map. Unlike [`retime`] it does not look at `settings.enabled`, nor whether the
/// path already keeps clear of the boxes: [`crate::pipeline::splice`] times new paths with it.
pub fn time_along(
    poses: &[Pose],
    s_ref: &[f64],
    t0: f64,
    obstacles: &Obstacles<'_>,
    vehicle: &Vehicle,
    limits: &Limits,
    settings: &RetimeSettings,
) -> Option<Vec<Pose>> {
    let n = s_ref.len();
    let dt = limits.dt;
    let ok = n >= 2
        && poses.len() >= 2
        && settings.ds > 0.0
        && settings.box_margin >= 0.0
        && dt > 0.0
        && t0.is_finite()
        && poses.iter().all(Pose::is_finite)
        && s_ref.iter().all(|s| s.is_finite());
    if !ok {
        return None;
    }
    let margin = settings.box_margin;
    let cap = margin + 1e-3;
    let (early, late) = (steps_of(settings.early_s, dt), steps_of(settings.late_s, dt));

    // Where each box stands at the horizon's end: a path through there is blocked for good once
    // the box has arrived, and waiting only makes the car arrive later. Such a path is first
    // pushed clear of those places (the clearance repair against the map and the parked boxes).
    let t_last = t0 + (n - 1) as f64 * dt;
    let parked: Vec<MovingBox> = obstacles
        .boxes
        .iter()
        .map(|b| {
            let p = b.pose_at(t_last);
            MovingBox { x: p.x, y: p.y, yaw: p.yaw, speed: 0.0, t_start: t0, t_end: t0, ..*b }
        })
        .collect();
    let at_rest = Obstacles::new(obstacles.world(), &parked);
    let blocked = |p: &[Pose]| p.iter().any(|q| at_rest.box_clearance(vehicle, q, t_last, cap) < margin);
    let pushed;
    let poses = if blocked(poses) {
        if settings.rest_repair.iterations == 0 {
            return None;
        }
        let r = RepairSettings { margin: margin + REST_REPAIR_EXTRA_M, ..settings.rest_repair };
        // Only the stretch that passes the parked boxes is repaired (within REST_REACH_M of one,
        // and as many poses again either side as the repair spreads a push over); the rest of the
        // path stays as it is, and the stretch's two ends stay fixed.
        let near = |p: &Pose| at_rest.box_clearance(vehicle, p, t_last, REST_REACH_M) < REST_REACH_M;
        let (Some(first), Some(last)) = (poses.iter().position(near), poses.iter().rposition(near)) else {
            return None; // unreachable: a blocked pose is near
        };
        let pad = r.spread + 4;
        let (lo, hi) = (first.saturating_sub(pad), (last + pad).min(poses.len() - 1));
        let mut v = poses.to_vec();
        let part = crate::pipeline::repair::repair(&poses[lo..=hi], t0 + lo as f64 * dt, dt, &at_rest, vehicle, &r);
        v[lo..=hi].copy_from_slice(&part);
        pushed = v;
        if blocked(&pushed) {
            // Still the path itself: the programme below knows when each box gets to its resting
            // place, so it finds the time laws that pass there before the box arrives.
            tracing::debug!("the path keeps passing where a box stands at the end: timed to pass before it arrives");
            poses
        } else {
            &pushed[..]
        }
    } else {
        poses
    };
    let path = Path::new(poses);
    let length = path.length();
    let a = vehicle.max_accel;
    let v_top = settings.max_speed.min(vehicle.max_speed.max(-vehicle.min_speed));
    let per_step = dt / settings.ds;
    let kmax = ((v_top * per_step) + 1e-9).floor().max(1.0) as usize;
    // Cells every ds, the last one at the goal; each cusp moves its nearest cell onto it. A path
    // longer than the top speed covers in the horizon has no time law (and is not gridded).
    let cells = ((length / settings.ds).ceil() as usize).max(1) + 1;
    let cusps = path.cusps();
    if !(a > 0.0 && v_top > 0.0) || cells - 1 > (n - 1) * kmax || (cells < 3 && !cusps.is_empty()) {
        return None;
    }
    let mut cell_s: Vec<f64> = (0..cells).map(|i| (i as f64 * settings.ds).min(length)).collect();
    let mut cusp = vec![false; cells];
    for c in cusps {
        let i = ((c / settings.ds).round() as usize).clamp(1, cells - 2);
        cell_s[i] = c;
        cusp[i] = true;
    }
    if cell_s.windows(2).any(|w| w[1] < w[0]) {
        tracing::debug!("not retimed: two cusps closer than a cell");
        return None; // two cusps closer than a cell: not representable on this grid
    }
    let cell_pose: Vec<Pose> = cell_s.iter().map(|&s| path.at(s)).collect();
    let world = obstacles.world();
    if cell_pose.iter().any(|p| world.clearance(vehicle, p, 1e-6) <= 0.0) {
        tracing::debug!("not retimed: the path touches the map");
        return None;
    }

    // Speed limit of each cell in whole cells per step: the top speed, and near a stop the speed
    // from which the car still brakes there.
    let dk = ((a * dt * per_step) + 1e-9).floor().max(1.0) as usize;
    // The car stops at every cusp and at the goal (the last cell).
    let stops: Vec<f64> = (0..cells).filter(|&i| cusp[i] || i == cells - 1).map(|i| cell_s[i]).collect();
    let vlim: Vec<usize> = cell_s
        .iter()
        .map(|&s| {
            let d = stops.iter().map(|&c| (c - s).abs()).fold(f64::INFINITY, f64::min);
            let v = v_top.min((2.0 * a * d).sqrt() + a * dt);
            ((v * per_step) + 1e-9).floor() as usize
        })
        .collect();
    // cusps_below[i]: cusp cells with index < i (a step must not run through a cusp).
    let mut cusps_below = vec![0usize; cells + 1];
    for i in 0..cells {
        cusps_below[i + 1] = cusps_below[i] + usize::from(cusp[i]);
    }
    // step_ok(i, k): the step of k cells from cell i keeps the speed limits of both cells, does not
    // run through a cusp, and keeps the yaw-increment bound (a table: the programme asks often).
    let nk = kmax + 1;
    let ok_table: Vec<bool> = (0..cells * nk)
        .map(|x| {
            let (i, k) = (x / nk, x % nk);
            let i2 = i + k;
            k == 0
                || (i2 < cells
                    && k <= vlim[i]
                    && k <= vlim[i2]
                    && cusps_below[i2] - cusps_below[i + 1] == 0
                    && wrap_angle(cell_pose[i2].yaw - cell_pose[i].yaw).abs() <= limits.max_yaw_step)
        })
        .collect();
    let step_ok = |i: usize, k: usize| ok_table[i * nk + k];
    let next_steps = |i: usize, k: usize| {
        if cusp[i] {
            // Through a gear change the speed goes from +k ds/dt to -k2 ds/dt.
            if k > dk {
                std::ops::RangeInclusive::new(1, 0) // empty
            } else {
                0..=(dk - k).min(kmax)
            }
        } else {
            k.saturating_sub(dk)..=(k + dk).min(kmax)
        }
    };
    // free(j, i): cell i clear of every box over the window around time j. The boxes are checked
    // once per (time, cell) and the windows read off a running count of the blocked times.
    // (The footprint is placed at each cell once, and the boxes once per time: the test is
    // `box_test`'s, with nothing computed twice.)
    let times = n + late;
    let footprint = Footprint::new(vehicle);
    let placed: Vec<_> = cell_pose.iter().map(|p| footprint.place(p)).collect();
    // A cell whose footprint is `far` beyond the boxes' reach is clear, and so are the cells after
    // it up to `far / hop` of them (`hop`: the farthest the footprint's centre moves from one cell
    // to the next), with a slack far above rounding: those are not measured.
    const SLACK: f64 = 1e-9;
    let hop = placed.windows(2).map(|w| w[0].centre_distance(&w[1])).fold(0.0, f64::max) + SLACK;
    let mut blocked_before = vec![0u16; (times + 1) * cells];
    for k in 0..times {
        let boxes = obstacles.boxes_at(t0 + k as f64 * dt);
        let mut i = 0;
        while i < cells {
            let far = boxes.beyond(&placed[i], cap);
            if far > SLACK {
                let last = (i + ((far - SLACK) / hop).floor().min(cells as f64) as usize).min(cells - 1);
                for c in i..=last {
                    blocked_before[(k + 1) * cells + c] = blocked_before[k * cells + c];
                }
                i = last + 1;
                continue;
            }
            let clear = boxes.clearance(&placed[i], cap);
            let b = u16::from(clear.is_nan() || clear < margin);
            blocked_before[(k + 1) * cells + i] = blocked_before[k * cells + i] + b;
            i += 1;
        }
    }
    let mut free = |j: usize, i: usize| {
        let (lo, hi) = (j.saturating_sub(early), (j + late).min(times - 1));
        blocked_before[(hi + 1) * cells + i] == blocked_before[lo * cells + i]
    };
    let dv = settings.ds / dt;
    // The cost of arriving at cell i at time j with step k after step k_prev:
    // (s_i - s_ref_j)^2 + w_accel ((k - k_prev) dv)^2, its two terms apart.
    let position_cost = |j: usize, i: usize| {
        let e = cell_s[i] - s_ref[j];
        e * e
    };
    let step_cost = |k_prev: usize, k: usize| {
        let acc = (k as f64 - k_prev as f64) * dv;
        settings.w_accel * acc * acc
    };
    let grid = Grid { steps: n, cells, kmax, end_k: dk };
    let Some(plan) = solve(&grid, &mut free, &step_ok, &next_steps, &position_cost, &step_cost) else {
        tracing::debug!(cells, kmax, length, "not retimed: no time law avoids the boxes");
        return None;
    };
    Some(plan.into_iter().map(|i| cell_pose[i]).collect())
}

/// The time-law grid: `steps` poses, `cells` arc-length cells, steps of at most `kmax` cells, and
/// the last step into the final cell at most `end_k` cells.
struct Grid {
    steps: usize,
    cells: usize,
    kmax: usize,
    end_k: usize,
}

/// The dynamic programme: the least-cost cell sequence `c_0 = 0, c_1, ..., c_{steps-1} = cells-1`
/// with steps `k_j = c_j - c_{j-1}` (`k_0 = 0`: from rest), each `k_j` in `next_steps(c_{j-1},
/// k_{j-1})`, `step_ok(c_{j-1}, k_j)`, `free(j, c_j)`, the last step at most `end_k`, minimising
/// `sum_j (position_cost(j, c_j) + step_cost(k_{j-1}, k_j))` over `j >= 1`. `None` when no sequence
/// exists. (The step costs are tabled once, and each time's free cells and position costs once
/// per time: the programme's inner loop only reads.)
fn solve<F, S, N, P, Q>(
    g: &Grid,
    free: &mut F,
    step_ok: &S,
    next_steps: &N,
    position_cost: &P,
    step_cost: &Q,
) -> Option<Vec<usize>>
where
    F: FnMut(usize, usize) -> bool,
    S: Fn(usize, usize) -> bool,
    N: Fn(usize, usize) -> std::ops::RangeInclusive<usize>,
    P: Fn(usize, usize) -> f64,
    Q: Fn(usize, usize) -> f64,
{
    let (n, cells, nk) = (g.steps, g.cells, g.kmax + 1);
    if n < 2 || cells == 0 || (cells - 1) > (n - 1) * g.kmax {
        return None;
    }
    let idx = |i: usize, k: usize| i * nk + k;
    let mut cur = vec![f64::INFINITY; cells * nk];
    let mut next = vec![f64::INFINITY; cells * nk];
    // parent[j][i][k]: the step before arriving at cell i at time j with step k.
    let mut parent = vec![u8::MAX; n * cells * nk];
    if !free(0, 0) {
        return None;
    }
    let step_table: Vec<f64> = (0..nk * nk).map(|x| step_cost(x / nk, x % nk)).collect();
    // Time j + 1's cells: free or not, and (where free) their position cost.
    let mut row_free = vec![false; cells];
    let mut row_cost = vec![0.0f64; cells];
    cur[idx(0, 0)] = 0.0;
    for j in 0..n - 1 {
        next.fill(f64::INFINITY);
        let left = n - 1 - (j + 1); // steps left after this one
        // Only cells reachable from the start in j steps and from which the goal stays reachable.
        let (lo, hi) = ((cells - 1).saturating_sub((left + 1) * g.kmax), (j * g.kmax).min(cells - 1));
        for i2 in lo..=(hi + g.kmax).min(cells - 1) {
            row_free[i2] = free(j + 1, i2);
            if row_free[i2] {
                row_cost[i2] = position_cost(j + 1, i2);
            }
        }
        for i in lo..=hi {
            for k in 0..nk {
                let c0 = cur[idx(i, k)];
                if !c0.is_finite() {
                    continue;
                }
                let steps_from_k = &step_table[k * nk..(k + 1) * nk];
                for k2 in next_steps(i, k) {
                    let i2 = i + k2;
                    if i2 >= cells {
                        break;
                    }
                    // The goal must stay reachable in the steps left.
                    if (cells - 1 - i2) > left * g.kmax {
                        continue;
                    }
                    if !step_ok(i, k2) || !row_free[i2] {
                        continue;
                    }
                    let c = c0 + (row_cost[i2] + steps_from_k[k2]);
                    let slot = idx(i2, k2);
                    if c < next[slot] {
                        next[slot] = c;
                        parent[(j + 1) * cells * nk + slot] = k as u8;
                    }
                }
            }
        }
        std::mem::swap(&mut cur, &mut next);
    }
    let last = cells - 1;
    let (mut k, best) = (0..=g.end_k.min(g.kmax))
        .map(|k| (k, cur[idx(last, k)]))
        .fold((0, f64::INFINITY), |b, x| if x.1 < b.1 { x } else { b });
    if !best.is_finite() {
        return None;
    }
    let mut out = vec![0usize; n];
    let mut i = last;
    for j in (1..n).rev() {
        out[j] = i;
        let p = parent[j * cells * nk + idx(i, k)] as usize;
        i -= k;
        k = p;
    }
    out[0] = i;
    debug_assert_eq!(i, 0);
    Some(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rstp_proto::geometry::{footprint_box_clearance, StaticWorld};
    use rstp_proto::map::StaticMap;


    /// Every sequence the programme may choose from, by brute force (tiny grids only).
    #[allow(clippy::too_many_arguments)]
    fn brute<F, S, N, C>(g: &Grid, free: &F, step_ok: &S, next_steps: &N, cost: &C, j: usize, i: usize, k: usize, acc: f64, best: &mut f64)
    where
        F: Fn(usize, usize) -> bool,
        S: Fn(usize, usize) -> bool,
        N: Fn(usize, usize) -> std::ops::RangeInclusive<usize>,
        C: Fn(usize, usize, usize, usize) -> f64,
    {
        if j == g.steps - 1 {
            if i == g.cells - 1 && k <= g.end_k && acc < *best {
                *best = acc;
            }
            return;
        }
        for k2 in next_steps(i, k) {
            let i2 = i + k2;
            if i2 < g.cells && step_ok(i, k2) && free(j + 1, i2) {
                brute(g, free, step_ok, next_steps, cost, j + 1, i2, k2, acc + cost(j + 1, i2, k, k2), best);
            }
        }
    }

    #[test]
    fn dynamic_programme_matches_brute_force() {
        // Pseudo-random blocked cells and costs on small grids; the DP's optimum must equal the
        // exhaustive search's, and its sequence must be feasible and cost exactly that.
        let mut seed = 12345u64;
        let mut rnd = move || {
            seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (seed >> 33) as f64 / (1u64 << 31) as f64
        };
        let mut feasible = 0;
        for case in 0..40 {
            let g = Grid { steps: 9, cells: 7 + case % 4, kmax: 3, end_k: 1 };
            let blocked: Vec<bool> = (0..g.steps * g.cells).map(|_| rnd() < 0.15).collect();
            let weights: Vec<f64> = (0..g.steps * g.cells).map(|_| rnd()).collect();
            let cusp = 4;
            let free = |j: usize, i: usize| !blocked[j * g.cells + i] || (j == 0 && i == 0);
            let step_ok = |i: usize, k: usize| k == 0 || !(i < cusp && i + k > cusp);
            let next_steps = |i: usize, k: usize| {
                if i == cusp {
                    if k > 1 {
                        std::ops::RangeInclusive::new(1, 0) // empty
                    } else {
                        0..=(1 - k)
                    }
                } else {
                    k.saturating_sub(1)..=(k + 1).min(g.kmax)
                }
            };
            let position_cost = |j: usize, i: usize| weights[j * g.cells + i];
            let step_cost = |kp: usize, k: usize| 0.3 * (k as f64 - kp as f64).powi(2);
            let cost = |j: usize, i: usize, kp: usize, k: usize| position_cost(j, i) + step_cost(kp, k);
            let mut best = f64::INFINITY;
            brute(&g, &free, &step_ok, &next_steps, &cost, 0, 0, 0, 0.0, &mut best);
            let mut f = free;
            let got = solve(&g, &mut f, &step_ok, &next_steps, &position_cost, &step_cost);
            match got {
                None => assert!(best.is_infinite(), "case {case}: brute force found {best}"),
                Some(seq) => {
                    feasible += 1;
                    assert_eq!(seq[0], 0);
                    assert_eq!(*seq.last().unwrap(), g.cells - 1);
                    let mut total = 0.0;
                    let mut k = 0;
                    for j in 1..g.steps {
                        let k2 = seq[j] - seq[j - 1];
                        assert!(next_steps(seq[j - 1], k).contains(&k2), "case {case}");
                        assert!(step_ok(seq[j - 1], k2) && free(j, seq[j]), "case {case}");
                        total += cost(j, seq[j], k, k2);
                        k = k2;
                    }
                    assert!(k <= g.end_k);
                    assert!((total - best).abs() < 1e-9, "case {case}: DP {total}, brute force {best}");
                }
            }
        }
        assert!(feasible >= 10, "only {feasible} feasible cases: the test exercises too little");
    }

    fn open_world() -> StaticWorld {
        StaticWorld::new(&StaticMap::default()).unwrap()
    }

    /// A straight run east from (0, 0) at `v` m/s for `n` poses every 0.1 s, then standing.
    fn straight(v: f64, moving: usize, n: usize) -> Vec<Pose> {
        (0..n).map(|j| Pose::new(v * 0.1 * j.min(moving) as f64, 0.0, 0.0)).collect()
    }

    fn limits() -> Limits {
        Limits { max_yaw_step: 0.153, dt: 0.1 }
    }

    /// The least clearance to the boxes along `p` (pose `j` at `j * 0.1` s), capped at 10 m.
    fn least_box_clearance(obs: &Obstacles<'_>, v: &Vehicle, p: &[Pose]) -> f64 {
        p.iter().enumerate().map(|(j, q)| obs.box_clearance(v, q, j as f64 * 0.1, 10.0)).fold(f64::INFINITY, f64::min)
    }

    /// Distance from `p` to the polyline through `poses`.
    fn off_path(p: &Pose, poses: &[Pose]) -> f64 {
        poses
            .windows(2)
            .map(|w| {
                let (a, b) = (w[0], w[1]);
                let (dx, dy) = (b.x - a.x, b.y - a.y);
                let l2 = dx * dx + dy * dy;
                let f = if l2 > 0.0 { (((p.x - a.x) * dx + (p.y - a.y) * dy) / l2).clamp(0.0, 1.0) } else { 0.0 };
                (p.x - a.x - f * dx).hypot(p.y - a.y - f * dy)
            })
            .fold(f64::INFINITY, f64::min)
    }

    #[test]
    fn a_box_crossing_the_path_is_let_through() {
        // The car drives 6 m east at 1 m/s in 6 s; a box crosses its path northwards at x = 3 m
        // just when the car gets there (t = 3 s).
        let v = Vehicle::f1tenth();
        let poses = straight(1.0, 60, 128);
        let world = open_world();
        let boxes = [MovingBox { length: 0.6, width: 0.4, x: 3.2, y: -2.0, yaw: std::f64::consts::FRAC_PI_2, speed: 0.5, t_start: 0.0, t_end: 12.7 }];
        let obs = Obstacles::new(&world, &boxes);
        let s = RetimeSettings::default();
        let min_box = |p: &[Pose]| least_box_clearance(&obs, &v, p);
        assert_eq!(min_box(&poses), 0.0, "the fixture must collide");
        let r = retime(&poses, 0.0, &obs, &v, &limits(), &s).expect("a time law exists: wait or go first");
        assert_eq!(r.len(), poses.len());
        assert_eq!(r[0], poses[0]);
        assert_eq!(*r.last().unwrap(), *poses.last().unwrap());
        assert!(min_box(&r) >= s.box_margin - 1e-9, "box clearance {}", min_box(&r));
        let mut prev_v = 0.0;
        for (j, w) in r.windows(2).enumerate() {
            assert!(off_path(&w[1], &poses) < 1e-9, "pose {j} leaves the path");
            let speed = w[0].distance(&w[1]) / 0.1;
            assert!(speed <= s.max_speed + 1e-9, "step {j}: {speed} m/s");
            assert!((speed - prev_v).abs() <= v.max_accel * 0.1 + 1e-9, "step {j}: {prev_v} -> {speed} m/s");
            assert!(w[1].x >= w[0].x - 1e-12, "step {j} goes backwards");
            prev_v = speed;
        }
    }

    #[test]
    fn nothing_to_do_or_nothing_possible_gives_none() {
        let v = Vehicle::f1tenth();
        let poses = straight(1.0, 60, 128);
        let world = open_world();
        // No boxes.
        let none: [MovingBox; 0] = [];
        assert!(retime(&poses, 0.0, &Obstacles::new(&world, &none), &v, &limits(), &RetimeSettings::default()).is_none());
        // A box far away.
        let far = [MovingBox { length: 0.6, width: 0.4, x: 3.0, y: 5.0, yaw: 0.0, speed: 0.4, t_start: 0.0, t_end: 7.0 }];
        assert!(retime(&poses, 0.0, &Obstacles::new(&world, &far), &v, &limits(), &RetimeSettings::default()).is_none());
        // A box parked on the path for good: no timing gets past it.
        let parked = [MovingBox { length: 0.6, width: 0.4, x: 3.0, y: 0.0, yaw: 0.0, speed: 0.0, t_start: 0.0, t_end: 0.0 }];
        assert!(retime(&poses, 0.0, &Obstacles::new(&world, &parked), &v, &limits(), &RetimeSettings::default()).is_none());
        // Off.
        let crossing = [MovingBox { length: 0.6, width: 0.4, x: 3.2, y: -2.0, yaw: std::f64::consts::FRAC_PI_2, speed: 0.5, t_start: 0.0, t_end: 12.7 }];
        assert!(retime(&poses, 0.0, &Obstacles::new(&world, &crossing), &v, &limits(), &RetimeSettings::switched(false)).is_none());
        // A path through a wall is not retimed.
        let wall = StaticMap { polygons: vec![vec![[4.5, -1.0], [5.0, -1.0], [5.0, 1.0], [4.5, 1.0]]] };
        let walled = StaticWorld::new(&wall).unwrap();
        assert!(retime(&poses, 0.0, &Obstacles::new(&walled, &crossing), &v, &limits(), &RetimeSettings::default()).is_none());
        // Degenerate paths meeting a box: 1 cm forward and back (a cusp within one cell), and a
        // path longer than the top speed covers in the horizon.
        let jitter: Vec<Pose> = (0..128).map(|j| Pose::new(if j == 1 { 0.01 } else { 0.0 }, 0.0, 0.0)).collect();
        let onto = [MovingBox { length: 0.6, width: 0.4, x: 1.0, y: 0.0, yaw: std::f64::consts::PI, speed: 0.5, t_start: 0.0, t_end: 12.7 }];
        assert!(retime(&jitter, 0.0, &Obstacles::new(&world, &onto), &v, &limits(), &RetimeSettings::default()).is_none());
        let far: Vec<Pose> = (0..128).map(|j| Pose::new(0.5 * j as f64, 0.0, 0.0)).collect();
        let mid = [MovingBox { length: 0.6, width: 0.4, x: 30.0, y: -2.0, yaw: std::f64::consts::FRAC_PI_2, speed: 0.5, t_start: 0.0, t_end: 12.7 }];
        assert!(retime(&far, 0.0, &Obstacles::new(&world, &mid), &v, &limits(), &RetimeSettings::default()).is_none());
    }

    #[test]
    fn a_path_past_where_a_box_comes_to_rest_is_pushed_clear_first() {
        // The box drives north and parks 0.45 m south of the straight path at x = 3 m at t = 3 s,
        // 0.025 m from the car's footprint there: no timing keeps 0.06 m from it, so the path is
        // pushed north first and then retimed against the moving box.
        let v = Vehicle::f1tenth();
        let poses = straight(1.0, 60, 128);
        let world = open_world();
        let boxes = [MovingBox { length: 0.6, width: 0.4, x: 3.0, y: -1.95, yaw: std::f64::consts::FRAC_PI_2, speed: 0.5, t_start: 0.0, t_end: 3.0 }];
        let obs = Obstacles::new(&world, &boxes);
        let s = RetimeSettings::default();
        let clear = |p: &[Pose]| least_box_clearance(&obs, &v, p);
        assert!(clear(&poses) < s.box_margin);
        let without = RetimeSettings { rest_repair: RepairSettings::with_iterations(0), ..s };
        assert!(retime(&poses, 0.0, &obs, &v, &limits(), &without).is_none(), "without the repair the path stays blocked");
        let r = retime(&poses, 0.0, &obs, &v, &limits(), &s).expect("pushed clear, then retimed");
        assert!(clear(&r) >= s.box_margin - 1e-9, "{}", clear(&r));
        assert_eq!((r[0], r[r.len() - 1]), (poses[0], poses[poses.len() - 1]));
        let north = r.iter().map(|p| p.y).fold(f64::NEG_INFINITY, f64::max);
        assert!(north > 0.02 && north < 0.3, "pushed {north} m north");
    }

    #[test]
    fn a_path_through_where_a_box_comes_to_rest_is_timed_to_pass_before_it_arrives() {
        // A corridor 0.7 m wide with a side door at x = 4 m: a box comes in through the door from
        // the south and parks across the corridor at t = 6 s, where no push can take the path
        // round it. The car's candidate, 6 m east at 0.5 m/s, gets to the door at 8 s; a car that
        // drives faster is past it before the box comes in (before 2026-12-20, commit 04be6b2,
        // such a path was given up: no push clears it).
        let v = Vehicle::f1tenth();
        let poses = straight(0.5, 120, 128);
        let corridor = StaticMap {
            polygons: vec![
                vec![[-1.0, 0.35], [10.0, 0.35], [10.0, 1.0], [-1.0, 1.0]],
                vec![[-1.0, -1.0], [3.6, -1.0], [3.6, -0.35], [-1.0, -0.35]],
                vec![[4.4, -1.0], [10.0, -1.0], [10.0, -0.35], [4.4, -0.35]],
            ],
        };
        let world = StaticWorld::new(&corridor).unwrap();
        let boxes = [MovingBox { length: 0.6, width: 0.4, x: 4.0, y: -3.0, yaw: std::f64::consts::FRAC_PI_2, speed: 0.5, t_start: 0.0, t_end: 6.0 }];
        let obs = Obstacles::new(&world, &boxes);
        let s = RetimeSettings::default();
        // The box at rest blocks the corridor: the path passes through it.
        let rest = boxes[0].pose_at(100.0);
        assert!(poses.iter().any(|p| footprint_box_clearance(&v, p, &rest, 0.6, 0.4) <= 0.0));
        assert_eq!(least_box_clearance(&obs, &v, &poses), 0.0, "the candidate meets the box");
        let r = retime(&poses, 0.0, &obs, &v, &limits(), &s).expect("pass before the box arrives");
        let clear = least_box_clearance(&obs, &v, &r);
        assert!(clear >= s.box_margin - 1e-9, "{clear}");
        assert!(r.iter().all(|p| off_path(p, &poses) < 1e-9), "the path itself, not pushed");
        // The car's footprint is past the door, by the margin, before the box comes in (5.0 s).
        let j = r.iter().position(|p| p.x > 4.2 + v.rear_overhang + s.box_margin).expect("past the door");
        assert!((j as f64) * 0.1 < 5.0, "past at {} s", j as f64 * 0.1);
    }

    #[test]
    fn the_car_stops_at_a_cusp() {
        // 2 m east, then 1.5 m back west in reverse (heading east throughout), a box crossing the
        // first leg when the car is there.
        let v = Vehicle::f1tenth();
        let mut poses: Vec<Pose> = (0..=20).map(|j| Pose::new(0.1 * j as f64, 0.0, 0.0)).collect();
        poses.extend((1..=15).map(|j| Pose::new(2.0 - 0.1 * j as f64, 0.0, 0.0)));
        while poses.len() < 128 {
            poses.push(*poses.last().unwrap());
        }
        let world = open_world();
        let boxes = [MovingBox { length: 0.6, width: 0.4, x: 1.0, y: -1.5, yaw: std::f64::consts::FRAC_PI_2, speed: 0.5, t_start: 0.0, t_end: 12.7 }];
        let obs = Obstacles::new(&world, &boxes);
        let r = retime(&poses, 0.0, &obs, &v, &limits(), &RetimeSettings::default()).expect("waiting works");
        // Signed speeds along the heading: where the sign flips, both sides are within one
        // acceleration step of each other (the car passes through rest).
        let speeds: Vec<f64> = r.windows(2).map(|w| (w[1].x - w[0].x) / 0.1).collect();
        for w in speeds.windows(2) {
            assert!((w[1] - w[0]).abs() <= v.max_accel * 0.1 + 1e-9, "{} -> {} m/s", w[0], w[1]);
        }
        assert!(speeds.iter().any(|&s| s < -0.05), "the reverse leg is driven");
        assert!((r.last().unwrap().x - 0.5).abs() < 1e-9);
    }
}
