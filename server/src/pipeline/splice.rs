//! Start splice (ours, not in the paper): a candidate whose route is right but whose first metre
//! the car cannot drive gets a drivable start manoeuvre from the Hybrid A* planner, joined onto
//! the candidate's own path, and a new time law; the safety filter sees it beside the candidate.
//!
//! Where RSTP stops, the start is usually the reason: the car stands close to a wall, across the
//! bottom corridor or facing it, and the samples turn on the spot or slide sideways out of it
//! (on 2026-12-18, commit 917f1b3: in the composed scenes' failed requests three in four retimed
//! candidates that the tracking check vetoed hit the map near the start). The kinematic fit ([`crate::pipeline::kinematic_fit`])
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
//! 2. Hybrid A* ([`crate::classical::hybrid_astar`], the BLM baseline's planner with its Reeds–Shepp shots,
//!    forward and reverse, for the car at [`MANOEUVRE_CURVATURE`] of its tightest curvature)
//!    plans from `p_0` to `p_k` in the static map, keeping [`SpliceSettings::manoeuvre_margin`],
//!    within [`SpliceSettings::max_expansions`], once more on the half lattice when the first
//!    search exhausts its lattice within [`REFINE_BELOW`] expansions (see "Corner starts");
//! 3. the path `manoeuvre + p_{k+1}, ..., p_{n-1}` gets a time law ([`crate::pipeline::retime::time_along`]:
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
//! **Bend splices** (since 2026-12-20, commit 67e071e; [`SpliceSettings::bend`], `--bend off` drops
//! them). They are part of the splice stage: [`Splicer::splices`] returns them after the start
//! splices, and the planner asks [`Splicer::bend_splice`] for the retimings' own (none with
//! `--splice off`). The tracking check vetoed most of CS_1's remaining candidates at the west end
//! of the middle corridor, where the route turns north round the box's resting place: there the
//! samples' yaw changes by 2.0-2.2 rad per metre of path against the car's 1.32 (measured over
//! 0.2 m of path), mostly after the retiming's push off the parked box, and every fit and start splice
//! inherits that bend. Pure pursuit comes out of it wide, cannot turn back in time and meets the
//! outer wall at the north-west bend (0.3, 2.7). Hybrid A*'s own manoeuvres, at full lock all the
//! way, left the car no steering to correct with. So for each sample, fit, start splice and
//! retiming of a rejected batch, its first stretch at least the first join distance along that
//! turns more than [`BEND_CURVATURE_FACTOR`] times the car's tightest curvature is replaced by a
//! manoeuvre from the pose [`BEND_REACH_M`] before it (or the start) to the first joinable pose
//! [`BEND_REACH_M`] after it (or the goal), planned by the splicer's Hybrid A* for the car at
//! [`MANOEUVRE_CURVATURE`] of its tightest turn (the one planner of every manoeuvre, see "Corner
//! starts"); the next tight stretch of the result is spliced the same way, up to [`MAX_BENDS`] in
//! all, and the last result that gets a time law is the bend splice. It is timed like a start
//! splice: the candidate's own timing up to the manoeuvre, after it shifted by what the manoeuvre
//! costs.
//!
//! Measured (2026-12-20, commit 67e071e; `rstp-server eval --scene scenes/cs1.toml|cs2.toml
//! --starts data/test_sets/d_c.json --planner rstp --tracker pure-pursuit --seed 0 --bend on|off`,
//! back to back on one machine): CS_1 failures 14 -> **6**, CS_2 4 -> **3** of 79, no start newly
//! failing, no tracked collision, every tracked plan at the goal; all 1045 D_A starts: the same 7
//! stops. A first version (one bend, not of the retimings, at the car's full curvature) failed 13
//! of CS_1's starts; the retimings' bends, up to three bends and the manoeuvres' 0.8 of the
//! curvature brought it to 6. The steps on the way and the settings tried:
//! `docs/results-history.md` ("From the module docs").
//!
//! **Corner starts** (since 2026-12-20, commit 66dcdbc). SS's bottom-left corner (x < 0.45 m, y < 0.21 m, the car
//! facing a wall) held five of the seven D_A starts that still stopped: there every start splice
//! failed at once, in about 2 ms, because the manoeuvre's search ran out of lattice (every 0.15 m
//! primitive from the start touches a wall) and, unlike the BLM baseline, the splicer did not
//! retry on the half lattice; and the splices that the retry then found, at the car's full lock
//! and 0.05 m from the map, the car's pure pursuit tracked into the bottom wall when it reversed
//! out of the corner. Now every manoeuvre, start and bend alike, is planned by one Hybrid A* for
//! the car at 0.8 of its curvature (as the bends were), keeping the baseline's 0.03 m from the map
//! (the join pose keeps 0.05 m), with the baseline's half-lattice retry below 300 expansions.
//! On those seven starts (`eval --starts` of a file of the seven, seed 0) only the three together
//! planned all seven. Measured with all three (`rstp-server eval --planner rstp --tracker
//! pure-pursuit --seed 0`): **all 1045 D_A starts plan** (7 stops before), every tracked plan
//! reaches the goal, none comes closer than 0.020 m to the map; D_C failures CS_1 6 -> **5**, CS_2
//! 3 -> **2** of 79, no start newly failing, no tracked collision, every tracked plan at the goal.
//! Each change alone, the timings and the benches of that day: `docs/results-history.md` ("From
//! the module docs").
//!
//! **In the planner** ([`crate::pipeline::plan`]) splices are made only when a batch has no acceptable
//! candidate, together with the retimings (`safety_filter::run_filter_extended`), for the batch's
//! samples and fits. [`SpliceSettings::enabled`] false (`--splice off`) is the pipeline without it.
//! The splicer is built once per map (Hybrid A*'s distance field, `splice/build` 40 ms on
//! 2026-12-20, commit 94e8155) and kept by the planner; one candidate's splices on the lab map take
//! 5.8-6.0 ms (`splice/turn_on_the_spot`, `splice/corner`), a bend splice 1.6 ms (`splice/bend`;
//! 2026-12-21, commit 6a03a33, `cargo bench -p rstp-server --bench splice`).
//!
//! **Measured** (2026-12-18, commit 69a3851; `rstp-server eval --planner rstp --tracker
//! pure-pursuit --seed 0 [--splice off]`, the shipped models of that day, shared rule at nu 0.3,
//! N_retry 5, idle 2-core machine): D_C failures CS_1 22 -> **14**, CS_2 11 -> **4** of 79; D_A 9
//! -> **6** of 1045. No tracked collision in any of them, and no start that planned without
//! splices stops with them. The median computation time hardly moves; the mean and the maximum
//! rise, because the requests that used to stop after five batches now plan late in them and
//! those that still stop make splices in all five. Of the sets of join distances tried, all three
//! of 1, 2 and 3 m did best. The full table, the rerun with the tracking check's goal criterion and
//! the variants tried: `docs/results-history.md` ("From the module docs").

use crate::classical::hybrid_astar::{HybridAStar, HybridAStarConfig, HybridAStarError};
use crate::classical::reference_path::PathPoint;
use crate::pipeline::retime::{arc_length, Limits, RetimeSettings};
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
    /// Clearance (m) of the join pose from the map.
    pub margin: f64,
    /// Clearance (m) that Hybrid A* keeps along the manoeuvre (the BLM baseline's own 0.03).
    pub manoeuvre_margin: f64,
    /// Hybrid A* gives up on one manoeuvre after this many expansions.
    pub max_expansions: usize,
    /// Bend splices too: a stretch further along that turns tighter than the car can
    /// ([`BEND_CURVATURE_FACTOR`] times its tightest curvature) is replaced by a manoeuvre.
    pub bend: bool,
}

impl Default for SpliceSettings {
    fn default() -> Self {
        Self { enabled: true, join_m: vec![1.0, 2.0, 3.0], margin: 0.05, manoeuvre_margin: 0.03, max_expansions: 4000, bend: true }
    }
}

/// A stretch of a candidate whose yaw changes by more than this factor times the car's tightest
/// curvature (`tan(max_steer) / wheelbase`) per metre gets a bend splice. Above 1: Hybrid A*'s
/// own full-lock arcs and the kinematic fits never count, only turns the car cannot make.
pub const BEND_CURVATURE_FACTOR: f64 = 1.1;

/// Path length (m) over which the curvature at a pose is measured (centred on it).
pub const BEND_WINDOW_M: f64 = 0.2;

/// The bend manoeuvre starts at least this far (m) along the path before the tight stretch and
/// joins the candidate again at least this far after it.
pub const BEND_REACH_M: f64 = 0.6;

/// At most this many bends of one candidate are spliced.
pub const MAX_BENDS: usize = 3;

/// A manoeuvre (start or bend) turns at most this fraction of the car's tightest curvature.
pub const MANOEUVRE_CURVATURE: f64 = 0.8;

/// A manoeuvre search that exhausts its lattice within this many expansions (a start wedged in a
/// corner, where every 0.15 m primitive touches a wall) is repeated once on the half lattice
/// ([`HybridAStarConfig::refine_below`], the BLM baseline's own 300).
pub const REFINE_BELOW: usize = 300;

/// Tight stretches closer than this (m) along the path are one stretch.
const BEND_GAP_M: f64 = 0.3;

/// The yaw change per metre of path around each pose (rad/m), over [`BEND_WINDOW_M`] of path
/// centred on it; 0 where less path than 90 % of the window lies around it (a car that stands).
fn path_curvature(poses: &[Pose], s: &[f64]) -> Vec<f64> {
    let n = poses.len();
    let half = BEND_WINDOW_M / 2.0;
    (0..n)
        .map(|j| {
            let i = (0..=j).rev().find(|&i| s[j] - s[i] >= half).unwrap_or(0);
            let k = (j..n).find(|&k| s[k] - s[j] >= half).unwrap_or(n - 1);
            let len = s[k] - s[i];
            if len < 0.9 * BEND_WINDOW_M {
                0.0
            } else {
                rstp_proto::pose::wrap_angle(poses[k].yaw - poses[i].yaw).abs() / len
            }
        })
        .collect()
}

/// The first stretch `(j0, j1)` (pose indices) that starts at least `from` along the path and
/// whose curvature exceeds `limit` (stretches less than [`BEND_GAP_M`] apart merged).
fn tight_stretch(kappa: &[f64], s: &[f64], from: f64, limit: f64) -> Option<(usize, usize)> {
    let j0 = (0..kappa.len()).find(|&j| s[j] >= from && kappa[j] > limit)?;
    let mut j1 = j0;
    for j in j0..kappa.len() {
        if s[j] - s[j1] > BEND_GAP_M {
            break;
        }
        if kappa[j] > limit {
            j1 = j;
        }
    }
    Some((j0, j1))
}

impl SpliceSettings {
    /// The default splice, on or off.
    pub fn switched(on: bool) -> Self {
        Self { enabled: on, ..Self::default() }
    }
}

/// The splicer of one scene's static map (the distance field of Hybrid A* is built once).
pub struct Splicer {
    /// The manoeuvres' planner: the car with [`MANOEUVRE_CURVATURE`] of its tightest curvature.
    astar: HybridAStar,
    settings: SpliceSettings,
}

impl std::fmt::Debug for Splicer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Splicer").field("settings", &self.settings).finish_non_exhaustive()
    }
}

/// The Hybrid A* search every manoeuvre is planned with: `scene` with its car at
/// [`MANOEUVRE_CURVATURE`] of its tightest turn, and the search's configuration.
fn manoeuvre_search(scene: &Scene, settings: &SpliceSettings) -> (Scene, HybridAStarConfig) {
    let config = HybridAStarConfig {
        safety_margin: settings.manoeuvre_margin,
        max_expansions: settings.max_expansions,
        // One manoeuvre must not hold up the request: the expansions bound it, not the clock.
        time_limit_s: 0.0,
        refine_below: REFINE_BELOW,
        // A manoeuvre of a few metres: a coarser holonomic grid than the planner's (0.05 m)
        // is a quarter of the cost per join and guides the search as well.
        heuristic_resolution: 0.1,
        ..HybridAStarConfig::default()
    };
    // The manoeuvres keep below the car's tightest turn, so its pure pursuit has steering
    // left to correct with where the car came out of a bend a little wide or started a
    // reverse turn out of a corner late.
    let mut gentle = scene.clone();
    gentle.vehicle.max_steer = (MANOEUVRE_CURVATURE * scene.vehicle.max_steer.tan()).atan();
    (gentle, config)
}

/// One candidate of [`Splicer::splices`].
#[derive(Debug, Clone, PartialEq)]
pub struct Spliced {
    /// A bend splice (else a start splice).
    pub bend: bool,
    /// For a bend splice: of the start splice with this index among the start splices (`None`:
    /// of the candidate itself).
    pub of_start: Option<usize>,
    pub poses: Vec<Pose>,
}

impl Splicer {
    /// A splicer for `scene`'s static map and vehicle.
    pub fn new(scene: &Scene, settings: SpliceSettings) -> Result<Self, HybridAStarError> {
        let (gentle, config) = manoeuvre_search(scene, &settings);
        Ok(Self { astar: HybridAStar::new(&gentle, config)?, settings })
    }

    pub fn settings(&self) -> &SpliceSettings {
        &self.settings
    }

    /// The spliced candidates of `poses` (pose `j` at scene time `t0 + j dt`), each saying what it
    /// is: one start splice per join distance that gives one, shortest join first, then (with
    /// [`SpliceSettings::bend`]) the bend splices of `poses` and of each start splice
    /// ([`Self::bend_splice`]). Empty when splicing is off, no join pose works, Hybrid A* finds no
    /// manoeuvre, or no time law fits the horizon (see the module docs).
    pub fn splices(
        &self,
        poses: &[Pose],
        t0: f64,
        obstacles: &Obstacles<'_>,
        vehicle: &Vehicle,
        limits: &Limits,
        timing: &RetimeSettings,
    ) -> Vec<Spliced> {
        let n = poses.len();
        let mut out = Vec::new();
        if !self.settings.enabled || n < 3 || !poses.iter().all(Pose::is_finite) {
            return Vec::new();
        }
        let s = arc_length(poses);
        let joinable = self.joinable(poses, obstacles.world(), vehicle);
        let mut tried = Vec::new();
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
            let Some((mut path, l_man)) = self.manoeuvre(&poses[0], poses[k]) else { continue };
            // The manoeuvre ends on the join pose; the candidate's path goes on from there.
            path.extend_from_slice(&poses[k + 1..]);
            // The candidate's own timing from the join on, shifted by the manoeuvre's length.
            let s_ref: Vec<f64> = (0..n).map(|j| if j <= k { l_man * j as f64 / k as f64 } else { l_man + s[j] - s[k] }).collect();
            match crate::pipeline::retime::time_along(&path, &s_ref, t0, obstacles, vehicle, limits, timing) {
                Some(timed) => out.push(timed),
                None => tracing::debug!(k, "not spliced: no time law for the spliced path"),
            }
        }
        let mut all: Vec<Spliced> = Vec::new();
        if self.settings.bend {
            // The candidate's and its start splices' first bend the car cannot make.
            all.extend(
                std::iter::once((None, poses))
                    .chain(out.iter().enumerate().map(|(k, p)| (Some(k), p.as_slice())))
                    .filter_map(|(of_start, p)| {
                        self.bend_splice(p, t0, obstacles, vehicle, limits, timing).map(|poses| Spliced { bend: true, of_start, poses })
                    }),
            );
        }
        let starts = out.into_iter().map(|poses| Spliced { bend: false, of_start: None, poses });
        starts.chain(all).collect()
    }

    /// Whether the manoeuvre may join `poses` at pose `k`: its footprint keeps the margin from
    /// the map, and the path from there on is clear of the map.
    fn joinable<'a>(&self, poses: &'a [Pose], world: &'a rstp_proto::geometry::StaticWorld, vehicle: &'a Vehicle) -> impl Fn(usize) -> bool + 'a {
        let n = poses.len();
        // clear_from[k]: the poses from k on are all clear of the map.
        let mut clear_from = vec![true; n + 1];
        for k in (0..n).rev() {
            clear_from[k] = clear_from[k + 1] && !world.collides(vehicle, &poses[k]);
        }
        let margin = self.settings.margin;
        move |k: usize| clear_from[k] && world.clearance(vehicle, &poses[k], margin + 1e-3) >= margin
    }

    /// Hybrid A*'s manoeuvre from `from` to `to` in the static map, thinned, ending exactly on
    /// `to`, with its length (m).
    fn manoeuvre(&self, from: &Pose, to: Pose) -> Option<(Vec<Pose>, f64)> {
        let planner = self.astar.for_goal(to).ok()?;
        let Ok(found) = planner.plan(from) else {
            tracing::debug!(?from, ?to, "not spliced: no manoeuvre to the join pose");
            return None;
        };
        let mut path = thin(&found.path.points, MANOEUVRE_SPACING_M);
        if path.len() < 2 {
            return None;
        }
        if let Some(last) = path.last_mut() {
            *last = to;
        }
        Some((path, found.path.length()))
    }

    /// The bend splice of `poses` (pose `j` at scene time `t0 + j dt`): its first stretch at least
    /// the first join distance along that turns tighter than the car can (more than
    /// [`BEND_CURVATURE_FACTOR`] times its tightest curvature per metre, measured over
    /// [`BEND_WINDOW_M`]) is replaced by a Hybrid A* manoeuvre from the pose [`BEND_REACH_M`]
    /// before it (or the start) to the first joinable pose [`BEND_REACH_M`] after it (or the
    /// goal), timed like a start splice: the candidate's own timing before the manoeuvre, and
    /// after it shifted by what the manoeuvre costs. `None` when no stretch is too tight, no join
    /// works, Hybrid A* finds no manoeuvre or no time law fits.
    pub fn bend_splice(
        &self,
        poses: &[Pose],
        t0: f64,
        obstacles: &Obstacles<'_>,
        vehicle: &Vehicle,
        limits: &Limits,
        timing: &RetimeSettings,
    ) -> Option<Vec<Pose>> {
        // One bend after the other: each splice's next tight stretch (the manoeuvres themselves
        // keep to the car's curvature), as long as one gives a time law.
        let mut out = self.one_bend(poses, t0, obstacles, vehicle, limits, timing)?;
        for _ in 1..MAX_BENDS {
            match self.one_bend(&out, t0, obstacles, vehicle, limits, timing) {
                Some(next) => out = next,
                None => break,
            }
        }
        Some(out)
    }

    /// One bend splice (see [`Self::bend_splice`]).
    fn one_bend(
        &self,
        poses: &[Pose],
        t0: f64,
        obstacles: &Obstacles<'_>,
        vehicle: &Vehicle,
        limits: &Limits,
        timing: &RetimeSettings,
    ) -> Option<Vec<Pose>> {
        let n = poses.len();
        if !self.settings.enabled || !self.settings.bend || n < 3 || !poses.iter().all(Pose::is_finite) {
            return None;
        }
        let s = arc_length(poses);
        let kappa = path_curvature(poses, &s);
        let kappa_max = vehicle.max_steer.tan() / vehicle.wheelbase;
        let from = self.settings.join_m.first().copied().unwrap_or(0.0);
        let (j0, j1) = tight_stretch(&kappa, &s, from, BEND_CURVATURE_FACTOR * kappa_max)?;
        tracing::debug!(j0, j1, s0 = s[j0], s1 = s[j1], kappa = kappa[j0..=j1].iter().fold(0.0_f64, |m, &k| m.max(k)), "tight bend");
        let world = obstacles.world();
        let margin = self.settings.margin;
        let keeps_margin = |k: usize| world.clearance(vehicle, &poses[k], margin + 1e-3) >= margin;
        let a = (0..=j0).rev().find(|&k| s[j0] - s[k] >= BEND_REACH_M && keeps_margin(k)).unwrap_or(0);
        let joinable = self.joinable(poses, world, vehicle);
        let Some(b) = (j1..n - 1).find(|&k| s[k] - s[j1] >= BEND_REACH_M && joinable(k)).or_else(|| joinable(n - 1).then_some(n - 1)) else {
            tracing::debug!(j1, "no bend splice: no join pose after the bend");
            return None;
        };
        if b <= a {
            return None;
        }
        let (manoeuvre, l_man) = self.manoeuvre(&poses[a], poses[b])?;
        let mut path = poses[..a].to_vec();
        path.extend(manoeuvre);
        path.extend_from_slice(&poses[b + 1..]);
        let s_ref: Vec<f64> = (0..n)
            .map(|j| match j {
                j if j <= a => s[j],
                j if j <= b => s[a] + l_man * (j - a) as f64 / (b - a) as f64,
                j => s[a] + l_man + s[j] - s[b],
            })
            .collect();
        let timed = crate::pipeline::retime::time_along(&path, &s_ref, t0, obstacles, vehicle, limits, timing);
        if timed.is_none() {
            tracing::debug!(a, b, "no bend splice: no time law for the spliced path");
        }
        timed
    }

}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::safety_filter::{tracking_check, RSTP_TRACKING_MARGIN};
    use rstp_proto::pose::wrap_angle;
    use std::f64::consts::PI;
    use std::path::Path;

    fn lab() -> Scene {
        Scene::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenes/ss.toml")).unwrap()
    }

    fn limits() -> Limits {
        Limits { max_yaw_step: 0.1531, dt: 0.1 }
    }

    /// `p` held at its last pose up to the planner's horizon of 128 poses (a candidate that
    /// arrives early stands on the goal).
    fn standing_to_the_horizon(mut p: Vec<Pose>) -> Vec<Pose> {
        let last = p[p.len() - 1];
        p.resize(128, last);
        p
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
        standing_to_the_horizon(p)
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
        let all: Vec<Vec<Pose>> = splicer.splices(&cand, 0.0, &obstacles, v, &limits(), &timing).into_iter().map(|s| s.poses).collect();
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

    /// D_A start 390 of SS, in the bottom-left corner facing its north-west wall (0.07 m clear),
    /// and a candidate that slides sideways and turns on the spot into the bottom corridor, then
    /// backs east along it (facing west) and stands, as that start's samples do.
    fn out_of_the_corner() -> Vec<Pose> {
        let start = Pose::new(0.0670, -0.0799, 2.0491);
        let turned = Pose::new(0.6, 0.03, PI);
        let mut p = Vec::new();
        for j in 0..12 {
            let f = j as f64 / 11.0;
            p.push(Pose::new(start.x + f * (turned.x - start.x), start.y + f * (turned.y - start.y), start.yaw + f * (PI - start.yaw)));
        }
        for j in 1..=28 {
            p.push(Pose::new(turned.x + 0.05 * j as f64, turned.y, PI));
        }
        standing_to_the_horizon(p)
    }

    #[test]
    fn a_start_wedged_in_a_corner_gets_a_manoeuvre_out_of_it() {
        let mut scene = lab();
        let cand = out_of_the_corner();
        scene.goal = cand[127];
        let world = scene.static_world().unwrap();
        let obstacles = Obstacles::new(&world, &scene.obstacles);
        let v = &scene.vehicle;
        assert!(cand[12..].iter().all(|p| !world.collides(v, p)), "the route along the corridor is clear");
        assert!(tracking_check(&scene, 0.0, &cand, 0.1, RSTP_TRACKING_MARGIN).is_err(), "the car cannot follow the turn");
        // The manoeuvre's search runs out of lattice from this start at once (every 0.15 m
        // primitive touches a wall); without the half-lattice retry there is no manoeuvre.
        let settings = SpliceSettings::default();
        let (gentle, refining) = manoeuvre_search(&scene, &settings);
        assert_eq!(refining.refine_below, REFINE_BELOW);
        let coarse = HybridAStarConfig { refine_below: 0, ..refining.clone() };
        let join = cand[(1..127).find(|&k| world.clearance(v, &cand[k], 0.051) >= 0.05 && k >= 12).unwrap()];
        let astar = HybridAStar::new(&gentle, coarse.clone()).unwrap();
        assert!(astar.for_goal(join).unwrap().plan(&cand[0]).is_err(), "the coarse lattice alone finds no way out");
        let refined = HybridAStar::new(&gentle, refining).unwrap();
        assert!(refined.for_goal(join).unwrap().plan(&cand[0]).is_ok(), "the half lattice does");

        let splicer = Splicer::new(&scene, settings).unwrap();
        let timing = RetimeSettings::default();
        let all: Vec<Vec<Pose>> = splicer.splices(&cand, 0.0, &obstacles, v, &limits(), &timing).into_iter().map(|s| s.poses).collect();
        assert!(!all.is_empty(), "a splice");
        for out in &all {
            assert!(out[0].distance(&cand[0]) < 1e-9 && wrap_angle(out[0].yaw - cand[0].yaw).abs() < 1e-9);
            let (a, b) = (out[out.len() - 1], cand[cand.len() - 1]);
            assert!(a.distance(&b) < 1e-9 && wrap_angle(a.yaw - b.yaw).abs() < 1e-9, "it ends where the candidate ends");
            assert!(out.iter().all(|p| !world.collides(v, p)), "clear of the map");
        }
        assert!(
            all.iter().any(|out| tracking_check(&scene, 0.0, out, 0.1, RSTP_TRACKING_MARGIN).is_ok()),
            "the car's pure pursuit drives one of them out of the corner"
        );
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
        let all: Vec<Vec<Pose>> = splicer.splices(&cand, 0.0, &obstacles, v, &limits(), &timing).into_iter().map(|s| s.poses).collect();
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
        use crate::classical::reference_path::Gear;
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
        assert!(off.splices(&cand, 0.0, &obstacles, v, &limits(), &timing).is_empty());
        // A route that runs south through the bottom wall after the start: no join pose has a
        // clear path beyond it.
        let mut blocked = cand.clone();
        for (j, p) in blocked.iter_mut().enumerate().skip(10) {
            *p = Pose::new(0.85, 0.14 - 0.04 * (j - 9) as f64, -1.62);
        }
        let on = Splicer::new(&scene, SpliceSettings::default()).unwrap();
        assert!(on.splices(&blocked, 0.0, &obstacles, v, &limits(), &timing).is_empty());
        // NaN poses are refused.
        let mut nan = cand;
        nan[5].x = f64::NAN;
        assert!(on.splices(&nan, 0.0, &obstacles, v, &limits(), &timing).is_empty());
    }

    #[test]
    fn path_curvature_measures_the_yaw_change_per_metre() {
        // An arc of radius 0.5 m at 5 cm spacing: 2 /m inside; a straight line: 0; a car that
        // stands or turns on the spot: 0 (no path to measure it over).
        let arc: Vec<Pose> = (0..40).map(|j| {
            let th = 0.1 * j as f64;
            Pose::new(0.5 * th.sin(), 0.5 * (1.0 - th.cos()), th)
        }).collect();
        let k = path_curvature(&arc, &arc_length(&arc));
        for &kj in &k[3..37] {
            assert!((kj - 2.0).abs() < 0.01, "{kj}");
        }
        let line: Vec<Pose> = (0..40).map(|j| Pose::new(0.05 * j as f64, 0.0, 0.0)).collect();
        assert!(path_curvature(&line, &arc_length(&line)).iter().all(|&k| k == 0.0));
        let spot: Vec<Pose> = (0..40).map(|j| Pose::new(1.0, 1.0, 0.1 * j as f64)).collect();
        assert!(path_curvature(&spot, &arc_length(&spot)).iter().all(|&k| k == 0.0));
        // The first tight stretch from a given arc length on, gaps under 0.3 m merged.
        let kappa = [0.0, 3.0, 0.0, 3.0, 0.0, 0.0, 0.0, 0.0, 3.0];
        let s: Vec<f64> = (0..9).map(|j| 0.1 * j as f64).collect();
        assert_eq!(tight_stretch(&kappa, &s, 0.0, 1.0), Some((1, 3)));
        assert_eq!(tight_stretch(&kappa, &s, 0.25, 1.0), Some((3, 3)));
        assert_eq!(tight_stretch(&kappa, &s, 0.0, 5.0), None);
    }

    /// East along the lab map's middle corridor (y 1.2), a lane change of 0.3 m over 0.4 m (far
    /// tighter than the car can turn), on east, and standing at the end.
    fn jog() -> Vec<Pose> {
        let mut p = Vec::new();
        let (x0, y0, h, l): (f64, f64, f64, f64) = (0.9, 1.2, 0.3, 0.4);
        let mut x = x0;
        while p.len() < 60 {
            let u = ((x - (x0 + 1.2)) / l).clamp(0.0, 1.0);
            let y = y0 + h * (3.0 * u * u - 2.0 * u * u * u);
            let slope = if (0.0..1.0).contains(&u) { h * (6.0 * u - 6.0 * u * u) / l } else { 0.0 };
            p.push(Pose::new(x, y, slope.atan()));
            x += 0.04;
        }
        standing_to_the_horizon(p)
    }

    #[test]
    fn a_bend_tighter_than_the_car_can_turn_gets_a_gentler_manoeuvre() {
        let mut scene = lab();
        let cand = jog();
        scene.goal = cand[127];
        let world = scene.static_world().unwrap();
        let obstacles = Obstacles::new(&world, &scene.obstacles);
        let v = &scene.vehicle;
        let hit = cand.iter().find(|p| world.collides(v, p));
        assert!(hit.is_none(), "the candidate itself is clear of the map: {hit:?}");
        let kappa_max = v.max_steer.tan() / v.wheelbase;
        let peak = |p: &[Pose]| path_curvature(p, &arc_length(p)).into_iter().fold(0.0_f64, f64::max);
        assert!(peak(&cand) > 2.0 * kappa_max, "the lane change is far too tight: {}", peak(&cand));

        let splicer = Splicer::new(&scene, SpliceSettings::default()).unwrap();
        let timing = RetimeSettings::default();
        let out = splicer.bend_splice(&cand, 0.0, &obstacles, v, &limits(), &timing).expect("a bend splice");
        assert_eq!(out.len(), cand.len());
        assert!(out[0].distance(&cand[0]) < 1e-9 && wrap_angle(out[0].yaw - cand[0].yaw).abs() < 1e-9, "it starts at the start");
        let (a, b) = (out[127], cand[127]);
        assert!(a.distance(&b) < 1e-9 && wrap_angle(a.yaw - b.yaw).abs() < 1e-9, "it ends at the goal");
        assert!(peak(&out) <= BEND_CURVATURE_FACTOR * kappa_max, "no bend tighter than the car's: {}", peak(&out));
        for w in out.windows(2) {
            assert!(w[0].distance(&w[1]) / 0.1 <= timing.max_speed + 1e-6, "top speed");
            assert!(wrap_angle(w[1].yaw - w[0].yaw).abs() <= limits().max_yaw_step + 1e-9, "yaw increments");
        }
        assert!(out.iter().all(|p| !world.collides(v, p)), "clear of the map");
        // The lane change still happens: the splice ends 0.3 m north of where it set out.
        assert!(out.iter().any(|p| p.y > 1.45) && out[0].y < 1.21);
        assert_eq!(tracking_check(&scene, 0.0, &out, 0.1, RSTP_TRACKING_MARGIN), Ok(()), "the car's pure pursuit drives it");
        // The candidate's splices carry the bend splice (after the start splices, which may get
        // bend splices of their own); without bends there is none.
        let all: Vec<Vec<Pose>> = splicer.splices(&cand, 0.0, &obstacles, v, &limits(), &timing).into_iter().map(|s| s.poses).collect();
        assert!(all.contains(&out), "the bend splice is among the splices");
        let no_bend = Splicer::new(&scene, SpliceSettings { bend: false, ..SpliceSettings::default() }).unwrap();
        assert_eq!(no_bend.bend_splice(&cand, 0.0, &obstacles, v, &limits(), &timing), None);
        let starts: Vec<Vec<Pose>> = no_bend.splices(&cand, 0.0, &obstacles, v, &limits(), &timing).into_iter().map(|s| s.poses).collect();
        assert!(!starts.contains(&out) && all.starts_with(&starts), "{} of {}", starts.len(), all.len());
        // A candidate without a tight bend gets none.
        assert_eq!(splicer.bend_splice(&out, 0.0, &obstacles, v, &limits(), &timing), None);
    }
}
