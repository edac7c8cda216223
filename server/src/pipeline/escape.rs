//! Escape (ours, not in the paper): a car standing in a moving box's way first drives to a
//! refuge, a standing pose that no box reaches, and plans its route to the goal from there.
//!
//! **Why.** RSTP plans from the start at rest, and every candidate starts from there at the pace
//! the demonstrations taught. Where a box reaches the standing car within a second or so (the D_C
//! starts are chosen where the boxes come by), the car has to get out of the way first, at once
//! and at the car's full acceleration, and no sampled route, retiming or splice does that: the
//! composed scenes' last planning failures were such starts (`box_reaches_start_s` in the eval's
//! CSV: 0.16-1.47 s on CS_1, 0.44-0.55 s on CS_2). Stopping there is not safe either: the box
//! hits the standing car.
//!
//! **The search.** [`search`] explores the car's bicycle model ([`rstp_proto::kinematics::step`],
//! the MPC's improved Euler) forward in time from the start at rest: each control period of the
//! models' `dt` holds one of three accelerations (full forward, none, full reverse; a speed that
//! would change sign stops at 0 instead, the car stands before it shifts gear) and one of five
//! steering angles (full lock each way, half lock each way, straight), integrated in
//! [`SUBSTEPS`] steps, every step's footprint kept [`Margins::margin`] from the map and
//! from every box where it is at that time. A layer of states per period is kept, one state per
//! cell of [`EscapeSettings::cell`] (x, y, yaw, speed), at most [`EscapeSettings::max_layer`]
//! of them (the first generated). A state at rest whose footprint no box comes within
//! [`Margins::refuge_margin`] of, from then until every box has come to rest, is a
//! refuge. The search ends at the first layer with a refuge (and takes the refuges of up to
//! [`EscapeSettings::extra_layers`] more), after [`EscapeSettings::max_time_s`], or when no state
//! is left: then every drive the lattice holds meets a wall or a box, and an empty result says
//! so. The search is breadth-first in time, so the refuges are reached as early as the lattice
//! allows. [`EscapeSettings::tiers`] gives the margins of one search after the other.
//!
//! **Use.** The planner (`plan::RstpPlanner::plan`, `PlanSettings::escape`) tries it only where
//! a box reaches the car standing at the start within the plan's horizon ([`standing_threat`])
//! and the batches drawn from the start were all rejected: the first
//! [`EscapeSettings::after_batches`] of them where the box comes within
//! [`EscapeSettings::imminent_s`] (then, if no escape helps, the rest of N_retry from the start),
//! all N_retry otherwise. For each refuge (at most [`EscapeSettings::max_plans`]) it plans again
//! from there, at the scene time of arrival, with at most [`EscapeSettings::refuge_batches`]
//! batches, and the plan is the escape followed by that plan. Nothing is taken on trust: the
//! whole of it passes the safety filter's tracking check (the car's pure pursuit from the start,
//! against the map and the moving boxes), or the car stops. Where no box reaches the standing car,
//! the planner waits at the start instead ([`crate::pipeline::wait`]).
//!
//! **Last resort.** Where the request still ends in a stop (the plans from every refuge failed, or
//! the planning budget was spent before the escape could plan from one), the plan is the drive to
//! the earliest refuge alone ([`crate::pipeline::fallback::Fallback::last_resort`],
//! `EscapeReport::refuge_only`), ending at rest there, if its whole way passes the tracking check
//! with the refuge as its goal: the car that stops there is safe, the car that stops at the start is
//! hit. Its searches stop after [`EscapeSettings::last_resort_ms`] of wall time (100 ms), so it
//! runs after the budget too. The full escape's searches stop at the budget's deadline
//! ([`search`]): one search with 20,000 states per layer took 12 s in a held-out family scene. `eval` counts such a request
//! as a planning failure (it plans no way to the goal); `serve` sends it, and the car asks again
//! from where it is.
//!
//! **Why after two batches where the box is imminent.** Tried only after all N_retry batches, the
//! escape saved the same starts, but a request in a box's way then spent 1.5-2.5 s on rejected
//! batches first, most of a 2.5 s budget; tried after two batches for every start a box
//! reaches within the horizon, it cost seconds on starts whose later batches plan. Hence
//! [`EscapeSettings::after_batches`] only within [`EscapeSettings::imminent_s`].
//!
//! **Measured** (2026-12-21, commits 672eecc and 27a5f90; `rstp-server eval --planner rstp
//! --tracker pure-pursuit --seed 0`, shipped models, all 79 starts, against `--escape off`): CS_1 on
//! D_C 4 -> **2** failures, CS_2 2 -> **1**, CS_3 on D_C3 5 -> **3**, no tracked collision, every
//! tracked plan at the goal; no start newly fails. A search takes 0.01-65 ms. What it cannot save:
//! a car whose nose stands in the box's lane a fraction of a second before the box arrives
//! (backing out of the lane takes 0.58 s at full acceleration: no search from rest finds a way out,
//! at any margin). The starts, the timings and the one failure left to the tracking:
//! `docs/results-history.md` ("From the module docs"). The search assumes the car at rest at the
//! start, as the planner does.

use std::collections::HashSet;
use std::time::Instant;

use rstp_proto::geometry::Obstacles;
use rstp_proto::kinematics::{step, Control, State};
use rstp_proto::{Pose, Vehicle};

/// Integration steps per control period.
pub const SUBSTEPS: usize = 2;

/// States expanded (or tested as refuges) between two looks at the clock of [`search`].
pub const DEADLINE_CHECK: usize = 64;

/// Step (s) of the scans of [`standing_threat`] and of the refuge test.
pub const STANDING_SCAN_S: f64 = 0.01;

/// Settings of the escape search.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct EscapeSettings {
    /// Off: a car in a box's way stops, as before (`--escape off`).
    pub enabled: bool,
    /// The margins searched with, in turn, until a refuge gives a plan: see [`Margins`]. Default
    /// 0.05 / 0.05 m, then 0.04 / 0.08 m, then 0.03 / 0.03 m (0.03 m: the manoeuvres' margin from
    /// the map, `splice`): wider margins leave the car's pure pursuit more room, narrower ones
    /// find refuges where the wider find none.
    pub tiers: [Margins; 3],
    /// Longest escape searched (s). Default 3.
    pub max_time_s: f64,
    /// States kept per layer. Default 20,000.
    pub max_layer: usize,
    /// Cell of one kept state: x and y (m), yaw (rad), speed (m/s). Default 0.02 m, 0.05 rad,
    /// 0.2 m/s.
    pub cell: [f64; 4],
    /// Largest change of the steering angle from one period to the next, as a share of full lock
    /// (the car's pure pursuit cannot follow a jump from lock to lock). Default 0.5.
    pub max_steer_step: f64,
    /// Batches drawn from the start before the escape is tried where the box reaches the standing
    /// car within [`EscapeSettings::imminent_s`] (the rest of N_retry after it, if it fails): the
    /// box is on its way, and every batch costs about 0.4 s. Default 2.
    pub after_batches: usize,
    /// A box that reaches the standing car within this time (s) is imminent: the escape is tried
    /// after [`EscapeSettings::after_batches`] batches; a later one only after all N_retry were
    /// rejected. Default 1.5.
    pub imminent_s: f64,
    /// Batches drawn at most from each refuge. Default 2.
    pub refuge_batches: usize,
    /// Refuges planned from at most, over all tiers. Default 6.
    pub max_plans: usize,
    /// Refuges returned at most, nearest in time first. Default 3.
    pub max_refuges: usize,
    /// Layers searched after the first with a refuge. Default 2.
    pub extra_layers: usize,
    /// Wall time (ms) of the last resort's searches, over all tiers (the drive to a refuge alone,
    /// after the planning budget too). Default 100: a search with 20,000 states per layer in a
    /// map with several boxes can take seconds.
    pub last_resort_ms: f64,
}

impl Default for EscapeSettings {
    fn default() -> Self {
        Self {
            enabled: true,
            tiers: [
                Margins { margin: 0.05, refuge_margin: 0.05 },
                Margins { margin: 0.04, refuge_margin: 0.08 },
                Margins { margin: 0.03, refuge_margin: 0.03 },
            ],
            max_time_s: 3.0,
            max_layer: 20_000,
            cell: [0.02, 0.02, 0.05, 0.2],
            max_steer_step: 0.5,
            after_batches: 2,
            imminent_s: 1.5,
            refuge_batches: 2,
            max_plans: 6,
            max_refuges: 3,
            extra_layers: 2,
            last_resort_ms: 100.0,
        }
    }
}

impl EscapeSettings {
    /// The defaults, on or off.
    pub fn switched(on: bool) -> Self {
        Self { enabled: on, ..Self::default() }
    }

    /// Every field in range.
    pub fn validate(&self) -> Result<(), String> {
        let positive = |v: f64| v.is_finite() && v > 0.0;
        for m in &self.tiers {
            if !(m.margin.is_finite() && m.margin >= 0.0 && m.refuge_margin.is_finite() && m.refuge_margin >= 0.0) {
                return Err(format!("escape margins must be finite and >= 0 m, got {} and {}", m.margin, m.refuge_margin));
            }
        }
        if !positive(self.last_resort_ms) {
            return Err(format!("escape: last_resort_ms must be a finite number > 0 (ms), got {}", self.last_resort_ms));
        }
        if !(self.imminent_s.is_finite() && self.imminent_s >= 0.0) {
            return Err(format!("escape: imminent_s must be a finite number >= 0 (s), got {}", self.imminent_s));
        }
        if !positive(self.max_time_s) || !positive(self.max_steer_step) || self.max_layer == 0 || self.refuge_batches == 0 || !self.cell.iter().all(|&c| positive(c)) {
            return Err("escape search: max_time_s, max_layer and every cell size must be > 0".into());
        }
        Ok(())
    }
}

/// The clearances of one escape search.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Margins {
    /// Clearance (m) every step keeps from the map and the boxes.
    pub margin: f64,
    /// Clearance (m) of a refuge from every box, from arrival until they are at rest.
    pub refuge_margin: f64,
}

/// One escape: the drive from the start to a refuge.
#[derive(Debug, Clone, PartialEq)]
pub struct Escape {
    /// Poses every `dt` from the start (first) to the refuge (last, at rest).
    pub poses: Vec<Pose>,
    /// The refuge.
    pub refuge: Pose,
    /// Drive time (s): `(poses.len() - 1) dt`.
    pub duration_s: f64,
}

/// The last time (s, scene time) at which a box of `obstacles` moves (a standing box's
/// `t_start`: it is where it is from the start, however late its `t_end`); `None` without boxes
/// or with a box that never stops.
fn last_move(obstacles: &Obstacles<'_>) -> Option<f64> {
    let t = obstacles
        .boxes
        .iter()
        .map(|b| if b.moves() { b.t_end } else { b.t_start })
        .fold(f64::NEG_INFINITY, f64::max);
    t.is_finite().then_some(t)
}

/// How long (s after scene time `t0`) the car can stand at `pose` before a moving box of
/// `obstacles` comes within `margin` of its footprint (scanned every [`STANDING_SCAN_S`] until
/// the last box has come to rest); `None` when none ever does.
pub fn standing_threat(obstacles: &Obstacles<'_>, vehicle: &Vehicle, pose: &Pose, t0: f64, margin: f64) -> Option<f64> {
    let end = last_move(obstacles)?;
    if !pose.is_finite() || !t0.is_finite() {
        return None;
    }
    let cap = margin + 1e-3;
    let steps = ((end - t0).max(0.0) / STANDING_SCAN_S).ceil() as usize;
    (0..=steps)
        .map(|i| i as f64 * STANDING_SCAN_S)
        .find(|&s| obstacles.box_clearance(vehicle, pose, t0 + s, cap) <= margin)
}

/// A state of the search: where the car is at the layer's time and how it got there.
#[derive(Debug, Clone, Copy)]
struct Node {
    state: State,
    /// The steering angle held over the period that ended here.
    steer: f64,
    parent: usize,
}

/// The acceleration that holds `a` for `h` seconds without changing the speed's sign (the car
/// stands before it shifts gear) and within the vehicle's speed range.
fn bounded_accel(v: f64, a: f64, h: f64, vehicle: &Vehicle) -> f64 {
    let next = v + a * h;
    let next = if (v > 0.0 && next < 0.0) || (v < 0.0 && next > 0.0) { 0.0 } else { next };
    (next.clamp(vehicle.min_speed, vehicle.max_speed) - v) / h
}

/// Escapes from `start` (the car at rest at scene time `t0`), nearest in time first: see the
/// module docs. `dt` is the control period and the spacing of the returned poses (the models'
/// `dt`), keeping `margins`. Empty when the lattice holds none within
/// [`EscapeSettings::max_time_s`]. With a `deadline` (wall clock) the search stops there, with the
/// refuges found by then (checked every [`DEADLINE_CHECK`] states and at every layer); None: no
/// deadline, the result does not depend on the machine's speed.
#[allow(clippy::too_many_arguments)]
pub fn search(
    obstacles: &Obstacles<'_>,
    vehicle: &Vehicle,
    start: &Pose,
    t0: f64,
    dt: f64,
    settings: &EscapeSettings,
    margins: &Margins,
    deadline: Option<Instant>,
) -> Vec<Escape> {
    let late = || deadline.is_some_and(|d| Instant::now() >= d);
    let searchable = settings.enabled && start.is_finite() && t0.is_finite() && dt.is_finite() && dt > 0.0;
    if last_move(obstacles).is_none() || !searchable || settings.validate().is_err() {
        return Vec::new();
    }
    let h = dt / SUBSTEPS as f64;
    let cap = margins.margin + 1e-3;
    let clear = |p: &Pose, t: f64| obstacles.clearance(vehicle, p, t, cap) > margins.margin;
    let refuge = |p: &Pose, t: f64| standing_threat(obstacles, vehicle, p, t, margins.refuge_margin).is_none();
    let accels = [vehicle.max_accel, 0.0, -vehicle.max_accel];
    let m = vehicle.max_steer;
    let steers = [m, 0.5 * m, 0.0, -0.5 * m, -m];
    let cell = settings.cell;
    let key = |s: &State, steer: f64| {
        [
            (s.x / cell[0]).round() as i64,
            (s.y / cell[1]).round() as i64,
            (s.yaw / cell[2]).round() as i64,
            (s.v / cell[3]).round() as i64,
            (steer / (0.5 * m)).round() as i64,
        ]
    };
    let max_steer_step = settings.max_steer_step * m + 1e-9;

    let mut nodes = vec![Node { state: State::from_pose(*start, 0.0), steer: 0.0, parent: usize::MAX }];
    let mut layer = vec![0usize];
    let mut found: Vec<(usize, usize)> = Vec::new(); // (node, layer index)
    let mut first_found: Option<usize> = None;
    let layers = (settings.max_time_s / dt).floor() as usize;
    'layers: for k in 1..=layers {
        if late() {
            break;
        }
        let t_prev = t0 + (k - 1) as f64 * dt;
        let mut seen: HashSet<[i64; 5]> = HashSet::new();
        let mut next = Vec::new();
        'expand: for (n, &i) in layer.iter().enumerate() {
            if n % DEADLINE_CHECK == DEADLINE_CHECK - 1 && late() {
                break 'layers;
            }
            let (s0, steer0) = (nodes[i].state, nodes[i].steer);
            for &a in &accels {
                for &steer in steers.iter().filter(|&&d| (d - steer0).abs() <= max_steer_step) {
                    let mut s = s0;
                    let mut ok = true;
                    for j in 1..=SUBSTEPS {
                        let u = Control { steer, accel: bounded_accel(s.v, a, h, vehicle) };
                        s = step(&s, &u, h, vehicle.wheelbase);
                        if s.v.abs() < 1e-9 {
                            s.v = 0.0;
                        }
                        if !clear(&s.pose(), t_prev + j as f64 * h) {
                            ok = false;
                            break;
                        }
                    }
                    if ok && seen.insert(key(&s, steer)) {
                        nodes.push(Node { state: s, steer, parent: i });
                        next.push(nodes.len() - 1);
                        if next.len() >= settings.max_layer {
                            break 'expand;
                        }
                    }
                }
            }
        }
        if next.is_empty() {
            break;
        }
        let t = t0 + k as f64 * dt;
        for (n, &i) in next.iter().enumerate() {
            if found.len() >= settings.max_refuges || (n % DEADLINE_CHECK == DEADLINE_CHECK - 1 && late()) {
                break;
            }
            let s = nodes[i].state;
            let p = s.pose();
            if s.v == 0.0 && found.iter().all(|&(f, _)| distinct(&nodes[f].state.pose(), &p)) && refuge(&p, t) {
                found.push((i, k));
                first_found.get_or_insert(k);
            }
        }
        if found.len() >= settings.max_refuges || first_found.is_some_and(|f| k >= f + settings.extra_layers) {
            break;
        }
        layer = next;
    }
    found
        .into_iter()
        .map(|(i, k)| {
            let mut poses = Vec::with_capacity(k + 1);
            let mut j = i;
            while j != usize::MAX {
                poses.push(nodes[j].state.pose());
                j = nodes[j].parent;
            }
            poses.reverse();
            let refuge = nodes[i].state.pose();
            Escape { poses, refuge, duration_s: k as f64 * dt }
        })
        .collect()
}

/// Two refuges count as one closer than 5 cm and 0.1 rad.
fn distinct(a: &Pose, b: &Pose) -> bool {
    a.distance(b) >= 0.05 || a.yaw_error(b) >= 0.1
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use rstp_proto::Scene;

    fn scene(name: &str) -> Scene {
        Scene::load(&std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("../scenes/{name}.toml"))).unwrap()
    }

    /// D_C's start 72: facing south with its nose across CS_1's lane (y 1.0 ... 1.4) and, in CS_2,
    /// where that box crosses 0.44 s later.
    pub(crate) const START_72: (f64, f64, f64) = (3.0061636208017957, 1.5064106373069774, -1.5584805904115626);

    fn start_72() -> Pose {
        Pose::new(START_72.0, START_72.1, START_72.2)
    }

    #[test]
    fn standing_threat_is_when_the_box_first_comes_within_the_margin() {
        let cs1 = scene("cs1");
        let world = cs1.static_world().unwrap();
        let obs = Obstacles::new(&world, &cs1.obstacles);
        let v = &cs1.vehicle;
        // The car across the box's lane, facing south, its side 3.2 - (2.2 + w/2) m west of the
        // box's front at t = 0; the box drives west at 0.4 m/s.
        let car = Pose::new(2.2, 1.2, -std::f64::consts::FRAC_PI_2);
        let gap = 3.2 - (2.2 + v.width / 2.0);
        let touch = standing_threat(&obs, v, &car, 0.0, 0.0).unwrap();
        assert!((touch - gap / 0.4).abs() <= 2.0 * STANDING_SCAN_S + 1e-9, "{touch} vs {}", gap / 0.4);
        // Within 5 cm of it 0.125 s sooner; and counted from a later t0, that much less.
        let near = standing_threat(&obs, v, &car, 0.0, 0.05).unwrap();
        assert!((touch - near - 0.05 / 0.4).abs() <= 2.0 * STANDING_SCAN_S + 1e-9, "{near}");
        let later = standing_threat(&obs, v, &car, 1.0, 0.0).unwrap();
        assert!((touch - 1.0 - later).abs() <= 2.0 * STANDING_SCAN_S + 1e-9, "{later}");
        // The scene's own start, in the bottom corridor, is never reached; SS has no box at all.
        assert_eq!(standing_threat(&obs, v, &cs1.start.unwrap(), 0.0, 0.0), None);
        let ss = scene("ss");
        let ss_world = ss.static_world().unwrap();
        assert_eq!(standing_threat(&Obstacles::new(&ss_world, &ss.obstacles), v, &car, 0.0, 0.0), None);
    }

    #[test]
    fn a_standing_box_is_scanned_once_however_late_its_t_end() {
        // CS_1's box, standing where the car stands across its lane, and another one far away
        // until t_end = 3600 s: the scan ends at their t_start (a scan every 10 ms to 3600 s
        // took seconds per request).
        let cs1 = scene("cs1");
        let world = cs1.static_world().unwrap();
        let v = &cs1.vehicle;
        let car = Pose::new(2.2, 1.2, -std::f64::consts::FRAC_PI_2);
        let far = rstp_proto::scene::MovingBox { x: 0.0, y: 0.0, speed: 0.0, t_start: 0.0, t_end: 3600.0, ..cs1.obstacles[0] };
        let boxes = [far];
        let obs = Obstacles::new(&world, &boxes);
        assert_eq!(last_move(&obs), Some(0.0));
        assert_eq!(standing_threat(&obs, v, &car, 0.0, 0.0), None);
        let on_car = rstp_proto::scene::MovingBox { x: 2.2, y: 1.2, ..far };
        let boxes = [far, on_car];
        assert_eq!(standing_threat(&Obstacles::new(&world, &boxes), v, &car, 0.0, 0.0), Some(0.0));
        // A moving box still counts until it comes to rest.
        let obs = Obstacles::new(&world, &cs1.obstacles);
        assert_eq!(last_move(&obs), Some(cs1.obstacles[0].t_end.max(cs1.obstacles[0].t_start)));
    }

    #[test]
    fn escapes_are_drives_of_the_car_that_end_at_rest_where_no_box_comes() {
        let cs2 = scene("cs2");
        let world = cs2.static_world().unwrap();
        let obs = Obstacles::new(&world, &cs2.obstacles);
        let v = &cs2.vehicle;
        let (start, dt) = (start_72(), 0.1);
        let settings = EscapeSettings::default();
        let threat = standing_threat(&obs, v, &start, 0.0, 0.0).unwrap();
        assert!(threat < 0.5, "the box reaches the standing car after {threat} s");
        for m in &settings.tiers {
            let escapes = search(&obs, v, &start, 0.0, dt, &settings, m, None);
            assert!(!escapes.is_empty() && escapes.len() <= settings.max_refuges, "margin {}: {}", m.margin, escapes.len());
            for e in &escapes {
                let n = e.poses.len();
                assert!(n >= 2 && ((n - 1) as f64 * dt - e.duration_s).abs() < 1e-9);
                assert!(e.duration_s <= settings.max_time_s + 1e-9);
                assert_eq!((e.poses[0], e.poses[n - 1]), (start, e.refuge));
                let curvature = v.max_steer.tan() / v.wheelbase;
                let mut speed = 0.0_f64; // mean speed of the period before (from rest)
                for (j, w) in e.poses.windows(2).enumerate() {
                    // Each period's chord: within the car's speed, acceleration and turning.
                    let ds = w[1].distance(&w[0]);
                    let avg = ds / dt;
                    assert!(avg <= v.max_speed + 1e-9, "pose {j}: {avg} m/s");
                    assert!((avg - speed).abs() <= v.max_accel * dt + 1e-3, "pose {j}: {speed} -> {avg} m/s"); // chords, not arcs
                    speed = avg;
                    let dyaw = w[1].yaw_error(&w[0]);
                    assert!(dyaw <= ds * curvature * 1.01 + 1e-9, "pose {j}: yaw step {dyaw} over {ds} m");
                    // Clear of the map and of the box where it is then, by the margin.
                    let t = (j + 1) as f64 * dt;
                    assert!(obs.clearance(v, &w[1], t, 1.0) > m.margin, "pose {} at {t} s", j + 1);
                }
                // At rest at the end: the last period brakes to 0 (at most a dt^2 / 2 of travel).
                let last = e.poses[n - 1].distance(&e.poses[n - 2]);
                assert!(last <= 0.5 * v.max_accel * dt * dt + 1e-9, "{last}");
                // And no box ever comes within the refuge margin of the car standing there.
                assert_eq!(standing_threat(&obs, v, &e.refuge, e.duration_s, m.refuge_margin), None, "{:?}", e.refuge);
            }
            // Breadth-first in time: the first refuge is the earliest.
            assert!(escapes.windows(2).all(|w| w[0].duration_s <= w[1].duration_s));
            assert_eq!(escapes, search(&obs, v, &start, 0.0, dt, &settings, m, None), "deterministic");
        }
    }

    #[test]
    fn no_escape_where_the_box_arrives_before_the_car_can_leave_its_lane() {
        // CS_1's box front reaches the nose of the car standing at start 72 after 0.16 s; backing
        // the nose out of the lane (0.34 m) takes sqrt(2 * 0.34 / 2) = 0.58 s at full acceleration,
        // and driving the whole car through it south, longer.
        let cs1 = scene("cs1");
        let world = cs1.static_world().unwrap();
        let obs = Obstacles::new(&world, &cs1.obstacles);
        let settings = EscapeSettings::default();
        let threat = standing_threat(&obs, &cs1.vehicle, &start_72(), 0.0, 0.0).unwrap();
        assert!(threat < 0.2, "{threat}");
        for m in &settings.tiers {
            assert!(search(&obs, &cs1.vehicle, &start_72(), 0.0, 0.1, &settings, m, None).is_empty());
        }
        // Off, or without boxes, there is nothing to search.
        let cs2 = scene("cs2");
        let w2 = cs2.static_world().unwrap();
        let o2 = Obstacles::new(&w2, &cs2.obstacles);
        let off = EscapeSettings::switched(false);
        assert!(search(&o2, &cs2.vehicle, &start_72(), 0.0, 0.1, &off, &off.tiers[0], None).is_empty());
        let none = Obstacles::new(&w2, &[]);
        assert!(search(&none, &cs2.vehicle, &start_72(), 0.0, 0.1, &settings, &settings.tiers[0], None).is_empty());
    }

    #[test]
    fn a_search_stops_at_its_deadline_with_what_it_found() {
        let cs2 = scene("cs2");
        let world = cs2.static_world().unwrap();
        let obs = Obstacles::new(&world, &cs2.obstacles);
        let settings = EscapeSettings::default();
        let m = &settings.tiers[0];
        let (v, start) = (&cs2.vehicle, start_72());
        // Without a deadline, or with one far off, the refuges; with one already past, none.
        let all = search(&obs, v, &start, 0.0, 0.1, &settings, m, None);
        assert!(!all.is_empty());
        let later = Instant::now() + std::time::Duration::from_secs(3600);
        assert_eq!(search(&obs, v, &start, 0.0, 0.1, &settings, m, Some(later)), all);
        assert!(search(&obs, v, &start, 0.0, 0.1, &settings, m, Some(Instant::now())).is_empty());
    }

    #[test]
    fn settings_refuse_what_cannot_be_searched() {
        assert!(EscapeSettings::default().validate().is_ok());
        let bad = |f: &dyn Fn(&mut EscapeSettings)| {
            let mut s = EscapeSettings::default();
            f(&mut s);
            s.validate().is_err()
        };
        assert!(bad(&|s| s.tiers[1].margin = f64::NAN));
        assert!(bad(&|s| s.tiers[0].refuge_margin = -0.1));
        assert!(bad(&|s| s.max_time_s = 0.0));
        assert!(bad(&|s| s.last_resort_ms = 0.0));
        assert!(bad(&|s| s.max_layer = 0));
        assert!(bad(&|s| s.cell[2] = 0.0));
        assert!(bad(&|s| s.max_steer_step = f64::INFINITY));
        assert!(bad(&|s| s.imminent_s = f64::NAN));
        assert!(bad(&|s| s.refuge_batches = 0));
    }
}
