//! Start splice (ours, not in the paper): a candidate whose route is right but whose first metre
//! the car cannot drive gets a drivable start manoeuvre from the Hybrid A* planner, joined onto
//! the candidate's own path, and a new time law; the safety filter sees it beside the candidate.
//!
//! Where RSTP stops, the start is usually the reason: the car stands close to a wall, across the
//! bottom corridor or facing it, and the samples turn on the spot or slide sideways out of it
//! (session 19: in the composed scenes' failed requests three in four retimed candidates that the
//! tracking check vetoed hit the map near the start). The kinematic fit ([`crate::kinematic_fit`])
//! follows such a sample as closely as the steering allows and so cuts into the wall it turned
//! away from. The rest of the sample, the route through the map, is usually fine.
//!
//! **The splice.** For a candidate `p_0, ..., p_{n-1}` and each join distance `d` in
//! [`SpliceSettings::join_m`] (shortest first):
//! 1. the join pose `p_k` is the first pose at least `d` along the candidate's path from the start
//!    (not the goal) whose footprint keeps [`SpliceSettings::margin`] from the map, and the
//!    candidate's path from `p_k` on must be clear of the map; on a candidate shorter than `d`
//!    the join pose is its last one, the goal (the car next to the goal with the wrong heading,
//!    where the samples turn on the spot: the manoeuvre is the whole plan);
//! 2. Hybrid A* ([`crate::hybrid_astar`], the BLM baseline's planner with its Reeds–Shepp shots,
//!    the car's turning radius, forward and reverse) plans from `p_0` to `p_k` in the static map,
//!    keeping `margin`, within [`SpliceSettings::max_expansions`];
//! 3. the path `manoeuvre + p_{k+1}, ..., p_{n-1}` gets a time law ([`crate::retime::time_along`]:
//!    the car's speed and acceleration limits, a stop at every cusp and at the goal, the filter's
//!    yaw-increment bound, the margin from every moving box over a time window, a path through a
//!    box's resting place pushed clear first) that follows the candidate's own timing from `p_k`
//!    on, shifted by what the manoeuvre costs.
//!
//! Every join distance that gives a time law gives one splice (different joins keep more or less
//! of the sample's own start). Each is an ordinary candidate of `n` poses at the model's `dt`;
//! nothing is taken on trust: the filter checks it like any other (clearance, speed, yaw
//! increments, the tracking check).
//!
//! **In the planner** ([`crate::plan`]) splices are made only when a batch has no acceptable
//! candidate, together with the retimings (`safety_filter::run_filter_extended`), for the batch's
//! samples and fits. [`SpliceSettings::enabled`] false (`--splice off`) is the pipeline without it.
//! The splicer is built once per map (Hybrid A*'s distance field, 21.3 ms) and kept by the
//! planner; one candidate's splices on the lab map take 6.1 ms for two joins (`cargo bench -p
//! rstp-server --bench splice`; 10.2 ms before the manoeuvre was thinned to 10 cm poses, the rest
//! repair limited to the stretch near the parked box and the map culling freed of `hypot`).
//!
//! **Measured** (session 20; `rstp-server eval --planner rstp --tracker pure-pursuit --seed 0
//! [--splice off]`, shipped models, shared rule at nu 0.3, N_retry 5, idle 2-core machine):
//!
//! | | `--splice off` | splice (default) |
//! |---|---|---|
//! | CS_1, 79 D_C starts: failures | 22 | **14** |
//! | CS_2, 79 D_C starts: failures | 11 | **4** |
//! | CS_1 / CS_2: tracked plans that reach the goal | 55 / 64 | 63 / 71 |
//! | CS_1 / CS_2: C.T mean (median, max) | 0.60 (0.25, 1.49) / 0.45 (0.23, 1.38) s | 0.76 (0.28, 3.54) / 0.49 (0.25, 2.54) s |
//! | SS, all 1045 D_A starts: failures | 9 (sessions 18-19) | **6** (0.57 %) |
//! | SS: C.T mean (max) | 0.167 s (session 18) | 0.135 (0.83) s |
//!
//! Session 21 (the tracking check's goal criterion, the goal join; a machine about 2.3x slower):
//! the same 14 / 4 D_C failures, every tracked plan at the goal (CS_1 65 of 65, CS_2 75 of 75), and
//! 7 D_A stops (start 154's splices end 30-39 degrees off the goal heading under pure pursuit).
//!
//! No tracked collision in any of them, and no start that planned without splices stops with
//! them. The median computation time hardly moves; the mean and the maximum rise because the
//! requests that used to stop after five batches now plan late in them, and the requests that
//! still stop make splices in all five (a stop takes up to 3.5 s; the car has stopped long before,
//! its plan being older than the deadline). 15 / 18 of the CS plans and 22 of SS's 1039 are
//! splices. Closed loop
//! (`rstp-server demo --scene scenes/cs1.toml|cs2.toml --seed 0|1|2`): all six runs reach the goal
//! without a collision.
//!
//! Tried on the way (same command, CS_1 / CS_2 failures): join distances 0.6 and 1.2 m, the first
//! that works only (17 / 6); 0.4 and 1.0 m (17 / 8); 0.6, 1.2 and 2.0 m (16 / 4); 1, 2 and 3 m, the
//! first only (15 / 4); a top speed of 1.0 or 1.2 m/s for the spliced time law instead of the
//! retiming's 1.6 (20 / 8, 19 / 7: the manoeuvre makes the car late, and a slower car cannot make
//! up for it before the box arrives); a kinematic fit of every splice beside it (no change). What
//! still fails: the tracking check vetoes the splices further on, mostly at the north-west bend
//! (0.3, 2.7) where the samples turn tighter than pure pursuit follows at speed, and SS's six stops
//! are starts in the bottom-left corner or facing the bottom wall where no sample's route is clear.

use crate::hybrid_astar::{HybridAStar, HybridAStarConfig, HybridAStarError};
use crate::reference_path::PathPoint;
use crate::retime::{Limits, RetimeSettings};
use rstp_proto::geometry::Obstacles;
use rstp_proto::{Pose, Scene, Vehicle};

/// Spacing (m) of the manoeuvre's poses in the spliced path. Hybrid A* samples its path every
/// 2 cm; the time law interpolates between poses anyway, and on the car's tightest arc (0.76 m)
/// a 10 cm chord is 1.6 mm off the arc, so fewer poses make the same path at a fifth of the cost
/// of the rest repair and the time law's gridding.
pub const MANOEUVRE_SPACING_M: f64 = 0.1;

/// `points` thinned to poses at least `spacing` apart along the path, keeping the first and the
/// last point and every gear change (a cusp stays exactly where it is).
fn thin(points: &[PathPoint], spacing: f64) -> Vec<Pose> {
    let mut out: Vec<Pose> = Vec::with_capacity(points.len());
    let mut since = 0.0;
    for (i, p) in points.iter().enumerate() {
        if i > 0 {
            let q = &points[i - 1];
            since += (p.x - q.x).hypot(p.y - q.y);
        }
        let last = i + 1 == points.len();
        let cusp = i > 0 && !last && points[i + 1].gear != p.gear;
        if i == 0 || last || cusp || since >= spacing - 1e-9 {
            out.push(p.pose());
            since = 0.0;
        }
    }
    out
}

/// Where and how a start manoeuvre is planned.
#[derive(Debug, Clone, PartialEq)]
pub struct SpliceSettings {
    /// Off: no candidate is spliced.
    pub enabled: bool,
    /// Arc lengths (m) along the candidate at which the manoeuvre may join it, tried in order.
    pub join_m: Vec<f64>,
    /// Clearance (m) of the manoeuvre and of the join pose from the map.
    pub margin: f64,
    /// Hybrid A* gives up on one manoeuvre after this many expansions.
    pub max_expansions: usize,
}

impl Default for SpliceSettings {
    fn default() -> Self {
        Self { enabled: true, join_m: vec![1.0, 2.0, 3.0], margin: 0.05, max_expansions: 4000 }
    }
}

impl SpliceSettings {
    /// The default splice, on or off.
    pub fn switched(on: bool) -> Self {
        Self { enabled: on, ..Self::default() }
    }
}

/// The splicer of one scene's static map (the distance field of Hybrid A* is built once).
pub struct Splicer {
    astar: HybridAStar,
    settings: SpliceSettings,
}

impl std::fmt::Debug for Splicer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Splicer").field("settings", &self.settings).finish_non_exhaustive()
    }
}

impl Splicer {
    /// A splicer for `scene`'s static map and vehicle.
    pub fn new(scene: &Scene, settings: SpliceSettings) -> Result<Self, HybridAStarError> {
        let config = HybridAStarConfig {
            safety_margin: settings.margin,
            max_expansions: settings.max_expansions,
            // One manoeuvre must not hold up the request: the expansions bound it, not the clock.
            time_limit_s: 0.0,
            refine_below: 0,
            // A manoeuvre of a few metres: a coarser holonomic grid than the planner's (0.05 m)
            // is a quarter of the cost per join and guides the search as well.
            heuristic_resolution: 0.1,
            ..HybridAStarConfig::default()
        };
        Ok(Self { astar: HybridAStar::new(scene, config)?, settings })
    }

    pub fn settings(&self) -> &SpliceSettings {
        &self.settings
    }

    /// The spliced candidates of `poses` (pose `j` at scene time `t0 + j dt`), one per join
    /// distance that gives one, shortest join first. Empty when
    /// splicing is off, no join pose works, Hybrid A* finds no manoeuvre, or no time law fits the
    /// horizon (see the module docs).
    pub fn splices(
        &self,
        poses: &[Pose],
        t0: f64,
        obstacles: &Obstacles<'_>,
        vehicle: &Vehicle,
        limits: &Limits,
        timing: &RetimeSettings,
    ) -> Vec<Vec<Pose>> {
        let n = poses.len();
        let mut out = Vec::new();
        if !self.settings.enabled || n < 3 || !poses.iter().all(Pose::is_finite) {
            return out;
        }
        let world = obstacles.world();
        // Arc length along the candidate.
        let mut s = Vec::with_capacity(n);
        s.push(0.0);
        for w in poses.windows(2) {
            s.push(s[s.len() - 1] + w[0].distance(&w[1]));
        }
        // clear_from[k]: the candidate's poses from k on are all clear of the map.
        let mut clear_from = vec![true; n + 1];
        for k in (0..n).rev() {
            clear_from[k] = clear_from[k + 1] && !world.collides(vehicle, &poses[k]);
        }
        let margin = self.settings.margin;
        let mut tried = Vec::new();
        let joinable = |k: usize| clear_from[k] && world.clearance(vehicle, &poses[k], margin + 1e-3) >= margin;
        for &d in &self.settings.join_m {
            // A candidate shorter than `d` joins at its last pose, the goal: the manoeuvre is the
            // whole plan (the car next to the goal with the wrong heading, where the samples turn
            // on the spot).
            let join = (1..n - 1).find(|&k| s[k] >= d && joinable(k));
            let Some(k) = join.or_else(|| (s[n - 1] < d && joinable(n - 1)).then_some(n - 1)) else {
                continue;
            };
            if tried.contains(&k) {
                continue;
            }
            tried.push(k);
            let Ok(planner) = self.astar.for_goal(poses[k]) else { continue };
            let Ok(found) = planner.plan(&poses[0]) else {
                tracing::debug!(k, "not spliced: no manoeuvre to the join pose");
                continue;
            };
            let mut path = thin(&found.path.points, MANOEUVRE_SPACING_M);
            if path.len() < 2 {
                continue;
            }
            // The manoeuvre ends on the join pose; the candidate's path goes on from there.
            if let Some(last) = path.last_mut() {
                *last = poses[k];
            }
            path.extend_from_slice(&poses[k + 1..]);
            // The candidate's own timing from the join on, shifted by the manoeuvre's length.
            let l_man = found.path.length();
            let s_ref: Vec<f64> = (0..n).map(|j| if j <= k { l_man * j as f64 / k as f64 } else { l_man + s[j] - s[k] }).collect();
            match crate::retime::time_along(&path, &s_ref, t0, obstacles, vehicle, limits, timing) {
                Some(timed) => out.push(timed),
                None => tracing::debug!(k, "not spliced: no time law for the spliced path"),
            }
        }
        out
    }

}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::safety_filter::{tracking_check, RSTP_TRACKING_MARGIN};
    use rstp_proto::pose::wrap_angle;
    use std::path::Path;

    fn lab() -> Scene {
        Scene::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenes/ss.toml")).unwrap()
    }

    fn limits() -> Limits {
        Limits { max_yaw_step: 0.1531, dt: 0.1 }
    }

    /// The car parked across the lab map's bottom corridor, its nose 0.15 m from the south wall,
    /// and a candidate that turns on the spot to face east, then drives 1.4 m along the corridor
    /// and stands: the route is fine, the turn is one the car cannot make.
    fn turn_on_the_spot() -> Vec<Pose> {
        let start = Pose::new(0.85, 0.14, -1.62);
        let mut p = Vec::new();
        for j in 0..10 {
            p.push(Pose::new(start.x, start.y, start.yaw + (0.0 - start.yaw) * j as f64 / 9.0));
        }
        for j in 1..=28 {
            p.push(Pose::new(start.x + 0.05 * j as f64, start.y, 0.0));
        }
        let last = p[p.len() - 1];
        p.resize(128, last);
        p
    }

    #[test]
    fn a_start_the_car_cannot_drive_gets_a_manoeuvre_it_can() {
        let mut scene = lab();
        // The candidate's end is the goal, as in the planner (inpainted).
        scene.goal = turn_on_the_spot()[127];
        let world = scene.static_world().unwrap();
        let obstacles = Obstacles::new(&world, &scene.obstacles);
        let v = &scene.vehicle;
        let cand = turn_on_the_spot();
        assert!(cand.iter().all(|p| !world.collides(v, p)), "the candidate itself is clear of the map");
        assert!(tracking_check(&scene, 0.0, &cand, 0.1, RSTP_TRACKING_MARGIN).is_err(), "but the car cannot follow it");

        let splicer = Splicer::new(&scene, SpliceSettings::default()).unwrap();
        let timing = RetimeSettings::default();
        let all = splicer.splices(&cand, 0.0, &obstacles, v, &limits(), &timing);
        assert!(!all.is_empty(), "a splice");
        for out in &all {
            assert_eq!(out.len(), cand.len());
            assert!(out[0].distance(&cand[0]) < 1e-9 && wrap_angle(out[0].yaw - cand[0].yaw).abs() < 1e-9);
            let (a, b) = (out[out.len() - 1], cand[cand.len() - 1]);
            assert!(a.distance(&b) < 1e-9 && wrap_angle(a.yaw - b.yaw).abs() < 1e-9, "it ends where the candidate ends");
            for w in out.windows(2) {
                assert!(w[0].distance(&w[1]) / 0.1 <= timing.max_speed + 1e-6, "top speed");
                assert!(wrap_angle(w[1].yaw - w[0].yaw).abs() <= limits().max_yaw_step + 1e-9, "yaw increments");
            }
            assert!(out.iter().all(|p| !world.collides(v, p)), "clear of the map");
            assert_eq!(tracking_check(&scene, 0.0, out, 0.1, RSTP_TRACKING_MARGIN), Ok(()), "the car's pure pursuit drives it");
            // It reverses out of the wall's way first: the spliced plan backs up before it turns.
            let backs_up = out.windows(2).any(|w| {
                let d = (w[1].x - w[0].x) * w[0].yaw.cos() + (w[1].y - w[0].y) * w[0].yaw.sin();
                d < -1e-3
            });
            assert!(backs_up);
        }
    }

    #[test]
    fn a_car_at_the_goal_with_the_wrong_heading_gets_a_manoeuvre_onto_it() {
        // Where a CI run's car stood for 40 s (CS_2 at seed 1): 4.5 cm from the goal, 22 degrees
        // off its heading (the car's tolerance is 20). The samples turn on the spot; the candidate
        // is shorter than every join distance, so the splice joins at the goal itself.
        let scene = lab();
        let world = scene.static_world().unwrap();
        let obstacles = Obstacles::new(&world, &scene.obstacles);
        let v = &scene.vehicle;
        let goal = scene.goal;
        let start = Pose::new(2.751, 3.393, -0.47);
        let mut cand: Vec<Pose> = (0..10)
            .map(|j| {
                let a = j as f64 / 9.0;
                Pose::new(start.x + (goal.x - start.x) * a, start.y + (goal.y - start.y) * a, start.yaw + (goal.yaw - start.yaw) * a)
            })
            .collect();
        cand.resize(48, goal);
        assert!(tracking_check(&scene, 0.0, &cand, 0.1, RSTP_TRACKING_MARGIN).is_err(), "the car cannot turn on the spot");

        let splicer = Splicer::new(&scene, SpliceSettings::default()).unwrap();
        let timing = RetimeSettings::default();
        let all = splicer.splices(&cand, 0.0, &obstacles, v, &limits(), &timing);
        assert_eq!(all.len(), 1, "one join, the goal, whatever the join distance");
        let out = &all[0];
        assert_eq!(out.len(), cand.len());
        assert!(out[0].distance(&start) < 1e-9 && wrap_angle(out[0].yaw - start.yaw).abs() < 1e-9);
        let end = out[out.len() - 1];
        assert!(end.distance(&goal) < 1e-9 && wrap_angle(end.yaw - goal.yaw).abs() < 1e-9, "it ends on the goal");
        for w in out.windows(2) {
            assert!(wrap_angle(w[1].yaw - w[0].yaw).abs() <= limits().max_yaw_step + 1e-9, "yaw increments");
        }
        assert!(out.iter().all(|p| !world.collides(v, p)), "clear of the map");
        // The car's own pure pursuit drives it clear of the map and ends within its goal tolerances.
        assert_eq!(tracking_check(&scene, 0.0, out, 0.1, RSTP_TRACKING_MARGIN), Ok(()));
    }

    #[test]
    fn thinning_keeps_the_ends_and_the_cusps() {
        use crate::reference_path::Gear;
        // 1 m forward every 2 cm, then 0.5 m back: the cusp at x = 1 must stay.
        let mut pts: Vec<PathPoint> =
            (0..=50).map(|i| PathPoint { x: 0.02 * i as f64, y: 0.0, yaw: 0.0, gear: Gear::Forward }).collect();
        pts.extend((1..=25).map(|i| PathPoint { x: 1.0 - 0.02 * i as f64, y: 0.0, yaw: 0.0, gear: Gear::Reverse }));
        let t = thin(&pts, 0.1);
        assert_eq!(t[0].x, 0.0);
        assert!((t[t.len() - 1].x - 0.5).abs() < 1e-12);
        assert!(t.iter().any(|p| (p.x - 1.0).abs() < 1e-12), "the cusp: {t:?}");
        for w in t.windows(2) {
            let d = w[0].distance(&w[1]);
            assert!(d <= 0.1 + 1e-9 && d > 0.02, "{d}");
        }
        assert!(t.len() <= 17, "{}", t.len());
    }

    #[test]
    fn no_splice_when_off_or_when_the_route_itself_is_blocked() {
        let scene = lab();
        let world = scene.static_world().unwrap();
        let obstacles = Obstacles::new(&world, &scene.obstacles);
        let v = &scene.vehicle;
        let timing = RetimeSettings::default();
        let cand = turn_on_the_spot();
        let off = Splicer::new(&scene, SpliceSettings::switched(false)).unwrap();
        assert_eq!(off.splices(&cand, 0.0, &obstacles, v, &limits(), &timing), Vec::<Vec<Pose>>::new());
        // A route that runs south through the bottom wall after the start: no join pose has a
        // clear path beyond it.
        let mut blocked = cand.clone();
        for (j, p) in blocked.iter_mut().enumerate().skip(10) {
            *p = Pose::new(0.85, 0.14 - 0.04 * (j - 9) as f64, -1.62);
        }
        let on = Splicer::new(&scene, SpliceSettings::default()).unwrap();
        assert_eq!(on.splices(&blocked, 0.0, &obstacles, v, &limits(), &timing), Vec::<Vec<Pose>>::new());
        // NaN poses are refused.
        let mut nan = cand;
        nan[5].x = f64::NAN;
        assert_eq!(on.splices(&nan, 0.0, &obstacles, v, &limits(), &timing), Vec::<Vec<Pose>>::new());
    }
}
