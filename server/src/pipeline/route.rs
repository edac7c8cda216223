//! Route warm start (ours): a batch drawn by the composed models around the way a box leaves open.
//!
//! The learned models know the routes of their demonstrations. Where a box stands in the corridor
//! such a route takes, every sample follows that route into it, and no push on the samples
//! (clearance guidance, the barrier energy) moves them to another corridor: the model's next step
//! pulls them back (docs/results-history.md, "the sampler's levers"). This stage gives the sampler
//! the other corridor and leaves the trajectory to it:
//! 1. [`guide`]: a Hybrid A* path from the start to the goal around the map **and the boxes that
//!    stand** over the models' horizon (a box at rest there, or one that comes to rest within it, at
//!    its resting pose), timed with the baseline's speed profile (a guide that would then end
//!    after the horizon, at up to the demonstrations' 1.1 m/s: [`fit_to_horizon`]) and resampled
//!    every `dt` over the horizon (held at the goal);
//! 2. the sampler noises that guide to the level of DDIM step [`RouteSettings::step`] (SDEdit,
//!    [`crate::model::ddim::Warm`]) with each candidate's own noise and denoises it from there with
//!    the same composition, guidance and inpainting as every batch; the refine stages, the fit
//!    and the filter then treat the candidates as samples.
//!
//! Two modes ([`RouteMode`]). [`RouteMode::Extend`]: the route samples join batch
//! [`RouteSettings::batch`] (0) where the safety filter rejected its samples, before its
//! retimings and splices: a request whose samples pass never searches a guide, and from the last
//! DDIM step the route samples cost one model step for the batch. [`RouteMode::Replace`]: they are
//! drawn in place of that batch's samples; at batch 0 the guide is searched before the batches, so
//! that under a budget the composition is sized for the time the search leaves (and for the
//! warm start's one step). Under a budget the search gets at most
//! [`super::runner::ROUTE_SHARE`] of the time left. The guide is searched at the route's margin
//! and at Hybrid A*'s own side by side, on two threads ([`guide`]): where a box leaves only a gap
//! narrower than the route's margin allows, the first search spends its time and the second finds
//! the way (under serve's budget that took the held-out family from 47-58 failures of 186 to 35-38).
//!
//! By default ([`RouteSwitch::Auto`], [`RouteMode::Auto`]) a request with a planning budget
//! (`serve`, `demo`) draws its batch 0 from the route, and one without (`plan` and `eval` by
//! default) draws none. Under serve's 300 ms budget that took the development family from 27
//! failures and 2 tracked collisions of 54 fair starts to 22 and 0, the held-out family from 72 and
//! 1 of 186 to 52 and 0, with C.T p95 0.35 -> 0.36 s and 0.37 -> 0.36 s (2026-12-24,
//! docs/results-history.md). Without a budget `--route on` helps too (every stage on, dev 16 -> 10
//! failures in extend mode), but the offline evaluation keeps the models' own plans by default, so
//! that its tables measure the composition; there extend beats replace (20 against 22 failures
//! with the fallbacks off) because the samples from the noise pass more often when time allows
//! them. Route candidates carry their own origin ([`super::candidate::Stage::Route`]), and the
//! evaluation counts them apart from the samples: the route is Hybrid A*'s, the trajectory the
//! models'.

use rstp_proto::{Pose, Scene};

use crate::classical::hybrid_astar::{HybridAStarConfig, HybridAStarError};
use crate::classical::planner::{time_parametrize, HybridAStarPlanner, PlanQuery, SpeedProfile};
use crate::classical::reference_path::ReferencePath;

/// When the route warm start runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum RouteSwitch {
    /// For a request with a planning budget (`serve`'s and `demo`'s default), off for one without
    /// (`plan`'s and `eval`'s default).
    Auto,
    On,
    Off,
}

/// How the route samples join a request.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum RouteMode {
    /// In place of the batch's samples for a request with a planning budget (there is no time for
    /// both: the guide is searched first and the batch sized for what it leaves), beside them for
    /// one without.
    Auto,
    /// They join batch `batch` where the filter rejected it, beside its samples (and before its
    /// retimings and splices): a request whose samples pass never searches a guide, and from step
    /// 7 of 8 the route samples cost one DDIM step.
    Extend,
    /// They replace the samples of batch `batch`.
    Replace,
}

/// Settings of the route warm start.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RouteSettings {
    pub switch: RouteSwitch,
    pub mode: RouteMode,
    /// The batch the route samples join or replace (0 = the first).
    pub batch: usize,
    /// The DDIM step the warm start begins at (0 = the noisiest; of 8 by default).
    pub step: usize,
    /// Hybrid A*'s expansions for the guide at most (a count, not a time: the guide does not
    /// depend on the machine's speed; the planning budget, where there is one, also limits the
    /// search's time).
    pub max_expansions: usize,
    /// Hybrid A*'s distance from the map and the standing boxes (m): room for the samples around
    /// the guide and for the car's tracking error.
    pub margin: f64,
}

/// Default first step of the warm start: the last of 8 (t = 12 of 100, alpha_bar 0.97). On the
/// development scene family with the classical fallbacks off (2026-12-24, docs/results-history.md),
/// with the tracking check's 2 noisy runs, 34 of 54 starts failed without it, 29, 29 and 26 with it
/// from step 5, 6 and 7; with 8 noisy runs 35 without it, 26 from step 7.
pub const DEFAULT_STEP: usize = 7;

/// Default distance of the guide from the map and the standing boxes (m). On the development family
/// (2026-12-24, docs/results-history.md), of 54 starts with the fallbacks off 26 failed at 0.08 m
/// and 24 at 0.14 m; with every stage on, 11 and 9. Planning the first 11 failures at 0.08 m
/// again, 0.14 m planned 3 of them and 0.2 m 2 (it closes gaps beside the boxes).
pub const DEFAULT_MARGIN: f64 = 0.14;

impl Default for RouteSettings {
    fn default() -> Self {
        Self { switch: RouteSwitch::Auto, mode: RouteMode::Auto, batch: 0, step: DEFAULT_STEP, max_expansions: 40_000, margin: DEFAULT_MARGIN }
    }
}

impl RouteSettings {
    pub fn switched(on: bool) -> Self {
        Self { switch: if on { RouteSwitch::On } else { RouteSwitch::Off }, ..Self::default() }
    }

    /// These settings for a request with (`budgeted`) or without a planning budget: the switch
    /// on or off and the mode extend or replace, never auto.
    pub fn for_request(&self, budgeted: bool) -> Self {
        let on = match self.switch {
            RouteSwitch::On => true,
            RouteSwitch::Off => false,
            RouteSwitch::Auto => budgeted,
        };
        let mode = match self.mode {
            RouteMode::Auto if budgeted => RouteMode::Replace,
            RouteMode::Auto => RouteMode::Extend,
            m => m,
        };
        Self { switch: if on { RouteSwitch::On } else { RouteSwitch::Off }, mode, ..*self }
    }

    /// On (after [`RouteSettings::for_request`]; an unresolved auto is off).
    pub fn enabled(&self) -> bool {
        self.switch == RouteSwitch::On
    }
}

/// The guide's Hybrid A* steering costs (per metre at full lock, and per full change; Hybrid A*'s
/// own: 0.1 and 0.2): a guide that turns less sharply and changes its steering less often is one
/// the car's pure pursuit tracks. Under serve's 300 ms budget (2026-12-24, docs/results-history.md)
/// the held-out family's failures went from 44-47 of 186 to 37 and 43, the development family's from
/// 19-21 of 54 to 15 and 19, with no tracked collision; 1.0 and 1.0 gave 46 and 23.
pub const GUIDE_STEER_COST: f64 = 0.4;
pub const GUIDE_STEER_CHANGE_COST: f64 = 0.6;

/// The guide's Hybrid A* settings at `margin` (m), its search ending after `time_limit_s` (0: no limit).
fn guide_config(settings: &RouteSettings, margin: f64, time_limit_s: f64) -> HybridAStarConfig {
    HybridAStarConfig {
        max_expansions: settings.max_expansions,
        time_limit_s,
        safety_margin: margin,
        steer_cost: GUIDE_STEER_COST,
        steer_change_cost: GUIDE_STEER_CHANGE_COST,
        ..HybridAStarConfig::default()
    }
}

/// The footprints of the boxes that stand between `t0` and `t0 + horizon_s` (at rest there or
/// moving only after it, or coming to rest within it: at their resting pose) as polygons, but for
/// a box that comes to rest within `margin` (m) of the car standing at `start`: the car leaves
/// before it arrives, or the request's retimings find that it cannot (as a wall it would close
/// every way from the start).
pub fn standing_boxes(scene: &Scene, start: &Pose, t0: f64, horizon_s: f64, margin: f64) -> Vec<Vec<[f64; 2]>> {
    let t1 = t0 + horizon_s;
    scene
        .obstacles
        .iter()
        .filter_map(|b| {
            // A box that moves within the horizon: one still moving at its end is the models' and
            // the retimings', one that comes to rest where the car stands is no wall either.
            let moves_within = b.moves() && b.t_start < t1;
            if moves_within && b.t_end > t1 {
                return None;
            }
            let rest = b.pose_at(t1);
            if moves_within && rstp_proto::geometry::footprint_box_clearance(&scene.vehicle, start, &rest, b.length, b.width) < margin {
                return None;
            }
            Some(rstp_proto::geometry::box_corners(&rest, b.length, b.width).to_vec())
        })
        .collect()
}

/// The fastest cruise speed of a guide (m/s): the demonstrations' first reference speed (the data
/// generator's MPC, [`crate::mpc::MpcSettings::static_scene`]), the speed the models drive
/// at and the safety filter's yaw-rate bound is taken at.
pub fn guide_top_speed() -> f64 {
    crate::mpc::MpcSettings::static_scene().v_ref_start
}

/// The guide's timing: `baseline` (the path timed with the baseline's speed profile) where it ends
/// within `horizon_s`, else the path timed at the lowest cruise speed up to [`guide_top_speed`] that
/// ends it within the horizon (at that speed where none does). The models' goal is inpainted at the
/// horizon's end: a guide that ends later makes the samples jump there. Under serve's 300 ms budget
/// (2026-12-24, docs/results-history.md) the held-out family's failures went from 121 and 116 of 549
/// to 112, the development family's from 61 to 58 of 199.
fn fit_to_horizon(path: &ReferencePath, baseline: rstp_proto::Trajectory, horizon_s: f64, dt: f64) -> rstp_proto::Trajectory {
    let slow = SpeedProfile { dt, ..SpeedProfile::default() };
    let top = guide_top_speed();
    if baseline.duration() <= horizon_s || top <= slow.cruise_speed {
        return baseline;
    }
    let timed = |v: f64| time_parametrize(path, &SpeedProfile { cruise_speed: v, ..slow }, 0.0);
    let fastest = timed(top);
    if fastest.duration() > horizon_s {
        return fastest;
    }
    // The duration falls as the cruise speed rises: bisect to 1 cm/s.
    let (mut lo, mut hi, mut best) = (slow.cruise_speed, top, fastest);
    while hi - lo > 0.01 {
        let mid = 0.5 * (lo + hi);
        let t = timed(mid);
        if t.duration() <= horizon_s {
            (hi, best) = (mid, t);
        } else {
            lo = mid;
        }
    }
    best
}

/// Why there is no guide.
#[derive(Debug, thiserror::Error)]
pub enum RouteError {
    #[error("no box stands on the way")]
    NoStandingBox,
    #[error("route guide: {0}")]
    Search(#[from] HybridAStarError),
    #[error("route guide: {0}")]
    Failed(String),
}

/// The guide of a request from `start` at scene time `t0`: `horizon` poses every `dt` (see the
/// module docs).
/// `time_left_s`: the planning budget's time left (None: no budget).
pub fn guide(scene: &Scene, start: &Pose, t0: f64, horizon: usize, dt: f64, settings: &RouteSettings, time_left_s: Option<f64>) -> Result<Vec<Pose>, RouteError> {
    let horizon_s = horizon.saturating_sub(1) as f64 * dt;
    let walls = standing_boxes(scene, start, t0, horizon_s, settings.margin);
    if walls.is_empty() {
        return Err(RouteError::NoStandingBox);
    }
    let started = std::time::Instant::now();
    // At the route's margin and at Hybrid A*'s own (for a start that stands closer than the margin
    // to a box, or a gap narrower than the car plus twice the margin), side by side: the first
    // where it finds a way, else the second. The second search ends once the first has found one;
    // under a budget the first ends once the second has found one and run as long again, so that a
    // first search that cannot find a way does not hold the time of a second one that did (the
    // results without a budget do not depend on the timing).
    let own = HybridAStarConfig::default().safety_margin;
    let search = |margin: f64, go_on: &(dyn Fn() -> bool + Sync)| -> Result<(ReferencePath, rstp_proto::Trajectory), RouteError> {
        let left = time_left_s.map(|t| t - started.elapsed().as_secs_f64());
        let config = guide_config(settings, margin, left.map_or(0.0, |t| t.max(1e-3)));
        let planner = HybridAStarPlanner::with_walls(scene, &walls, config, SpeedProfile { dt, ..SpeedProfile::default() })?;
        let out = planner.plan_while(&PlanQuery { start: *start, goal: scene.goal, t0: 0.0, attempt: 0 }, go_on);
        match (out.path, out.trajectory) {
            (Some(path), Some(traj)) => Ok((path, traj)),
            _ => Err(RouteError::Failed(format!("at margin {margin} m: {}", out.failure.unwrap_or_else(|| "no trajectory".into())))),
        }
    };
    let found = if settings.margin > own {
        use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
        let first_found = AtomicBool::new(false);
        // When the second search found its way (ns after `started`; 0: not yet).
        let second_found = AtomicU64::new(0);
        let budgeted = time_left_s.is_some();
        let (first, second) = std::thread::scope(|s| {
            let second = s.spawn(|| {
                let r = search(own, &|| !first_found.load(Ordering::Relaxed));
                if r.is_ok() {
                    second_found.store((started.elapsed().as_nanos() as u64).max(1), Ordering::Relaxed);
                }
                r
            });
            let first = search(settings.margin, &|| {
                let at = second_found.load(Ordering::Relaxed);
                !budgeted || at == 0 || (started.elapsed().as_nanos() as u64) < at.saturating_mul(2)
            });
            if first.is_ok() {
                first_found.store(true, Ordering::Relaxed);
            }
            let second = second.join().unwrap_or_else(|_| Err(RouteError::Failed("the search thread panicked".into())));
            (first, second)
        });
        match (first, second) {
            (Ok(t), _) => Ok(t),
            (Err(e), Ok(t)) => {
                tracing::debug!(margin = own, first = %e, "route guide at Hybrid A*'s own margin");
                Ok(t)
            }
            (Err(RouteError::Failed(a)), Err(RouteError::Failed(b))) => Err(RouteError::Failed(format!("{a}; {b}"))),
            (Err(e), Err(_)) => Err(e),
        }
    } else {
        search(settings.margin, &|| true)
    };
    let (path, baseline) = found?;
    let traj = fit_to_horizon(&path, baseline, horizon_s, dt);
    let t_first = traj.points.first().map_or(0.0, |p| p.t);
    tracing::debug!(duration_s = traj.duration(), horizon_s, within = traj.duration() <= horizon_s + 1e-9, "route guide found");
    let poses: Vec<Pose> = (0..horizon).filter_map(|j| traj.sample(t_first + j as f64 * dt).map(|p| p.pose())).collect();
    if poses.len() != horizon {
        return Err(RouteError::Failed("the guide's trajectory could not be resampled".into()));
    }
    Ok(poses)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rstp_proto::MovingBox;

    fn lab() -> Scene {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenes/ss.toml");
        Scene::load(&root).unwrap()
    }

    /// A start of the development family whose every sample takes the corridor a standing box
    /// closes (docs/results-history.md): the car must back out and pass above the box.
    #[test]
    fn a_route_warm_start_samples_past_a_box_that_closes_the_models_corridor() {
        use crate::model::ddim::DdimConfig;
        use crate::model::energy::LoadOptions;
        use crate::pipeline::candidate::Stage;
        use crate::pipeline::plan::{resolve_models, PlanSettings, PlanStatus, RstpPlanner};
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
        let scene = Scene::load(&root.join("scenes/random/dev/dev_008.toml")).unwrap();
        let paths = resolve_models(&root.join("models"), None, None).unwrap();
        let mut p = RstpPlanner::load(&paths, &LoadOptions::default(), DdimConfig::default()).unwrap();
        let start = Pose::new(3.34043, 1.21274, -2.1341);
        let off = PlanSettings {
            batches: Some(1),
            splice: crate::pipeline::splice::SpliceSettings::switched(false),
            escape: crate::pipeline::escape::EscapeSettings::switched(false),
            wait: crate::pipeline::wait::WaitSettings::switched(false),
            ..PlanSettings::default()
        };
        let plain = p.plan(&scene, &start, &off).unwrap();
        assert_eq!(plain.status, PlanStatus::Stop, "the models alone take the closed corridor (auto: no route without a budget)");
        assert!(plain.trace.iter().flat_map(|b| &b.candidates).all(|c| c.stage() != Stage::Route));
        // The route's samples take the other corridor: they pass above the box (y > 1.6 m at x = 2.2 m).
        let above = |c: &crate::pipeline::candidate::Candidate| {
            c.poses.iter().filter(|q| (q.x - 2.2).abs() < 0.1).map(|q| q.y).fold(f64::NAN, f64::max) > 1.6
        };
        // Auto, under a budget: the route in place of batch 0 (a budget this start never meets).
        // (Their noisy tracked runs pass within 0.003-0.02 m of the box, so the tracking check,
        // which asks the route's candidates to keep its margin there too, refuses them.)
        let budgeted = PlanSettings { budget: Some(std::time::Duration::from_secs(30)), ..off.clone() };
        let r = p.plan(&scene, &start, &budgeted).unwrap();
        let routed: Vec<_> = r.trace[0].candidates.iter().take(8).collect();
        assert!(routed.iter().all(|c| c.stage() == Stage::Route));
        assert!(routed.iter().all(|c| above(c)), "the route samples pass above the box");
        assert!(r.timing_ms.stages.route > 0.0, "the guide's search is timed");
        // `--route on`: beside the rejected samples of batch 0 (its mode without a budget), and in their place.
        for mode in [RouteMode::Extend, RouteMode::Replace] {
            let route = RouteSettings { batch: 0, mode, ..RouteSettings::switched(true) };
            let r = p.plan(&scene, &start, &PlanSettings { route, ..off.clone() }).unwrap();
            let first = if mode == RouteMode::Extend { Stage::Sample } else { Stage::Route };
            assert_eq!(r.trace[0].candidates[0].stage(), first, "{mode:?}");
            let routed: Vec<_> = r.trace[0].candidates.iter().filter(|c| c.stage() == Stage::Route).collect();
            assert_eq!(routed.len(), 8, "{mode:?}");
            assert!(routed.iter().all(|c| above(c)), "{mode:?}: the route samples pass above the box");
        }
    }

    #[test]
    fn auto_routes_the_requests_with_a_budget_in_place_of_their_batch() {
        let auto = RouteSettings { margin: 0.2, ..RouteSettings::default() };
        assert_eq!((auto.switch, auto.mode), (RouteSwitch::Auto, RouteMode::Auto), "the default");
        let budgeted = auto.for_request(true);
        assert!(budgeted.enabled());
        assert_eq!((budgeted.mode, budgeted.margin), (RouteMode::Replace, 0.2));
        assert!(!auto.for_request(false).enabled());
        assert_eq!(auto.for_request(false).mode, RouteMode::Extend);
        for budget in [true, false] {
            let on = RouteSettings { mode: RouteMode::Extend, ..RouteSettings::switched(true) }.for_request(budget);
            assert!(on.enabled() && on.mode == RouteMode::Extend, "explicit settings hold");
            assert!(!RouteSettings::switched(false).for_request(budget).enabled());
        }
    }

    /// A start of the held-out family where no way keeps the route's margin (the search spends
    /// its expansions) and one keeps Hybrid A*'s own: the guide is the second search's, from the
    /// start towards the goal.
    #[test]
    fn the_guide_keeps_the_smaller_margin_where_the_route_margin_closes_every_way() {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
        let scene = Scene::load(&root.join("scenes/random/heldout/heldout_000.toml")).unwrap();
        let start = scene.start.unwrap();
        let (horizon, dt) = (128, 0.1);
        let settings = RouteSettings::switched(true);
        let poses = guide(&scene, &start, 0.0, horizon, dt, &settings, None).unwrap();
        assert_eq!(poses.len(), horizon);
        assert!(poses[0].distance(&start) < 1e-6, "{:?}", poses[0]);
        // (A long way round: the guide ends where the horizon does, on the way to the goal.)
        let end = poses.last().unwrap();
        assert!(end.distance(&scene.goal) < 0.7 * start.distance(&scene.goal), "{end:?}");
        // At the route's margin alone there is none.
        let walls = standing_boxes(&scene, &start, 0.0, (horizon - 1) as f64 * dt, settings.margin);
        let config = guide_config(&settings, settings.margin, 0.0);
        let planner = HybridAStarPlanner::with_walls(&scene, &walls, config, SpeedProfile { dt, ..SpeedProfile::default() }).unwrap();
        let out = planner.plan_while(&PlanQuery { start, goal: scene.goal, t0: 0.0, attempt: 0 }, &|| true);
        assert!(out.trajectory.is_none(), "{:?}", out.stats);
    }

    /// A guide that the baseline's 0.8 m/s would end after the horizon is timed at the lowest cruise
    /// speed up to the demonstrations' that ends it within the horizon; a short one keeps the
    /// baseline's timing, and one too long for the top speed drives at it.
    #[test]
    fn a_guide_longer_than_the_horizon_is_timed_to_end_within_it() {
        use crate::classical::reference_path::{Gear, PathPoint};
        let straight = |length: f64| ReferencePath {
            points: (0..=(length / 0.02).round() as usize).map(|i| PathPoint { x: i as f64 * 0.02, y: 0.0, yaw: 0.0, gear: Gear::Forward }).collect(),
        };
        let (horizon_s, dt) = (12.7, 0.1);
        let slow = SpeedProfile { dt, ..SpeedProfile::default() };
        let top = guide_top_speed();
        assert!((top - 1.1).abs() < 1e-12, "{top}");
        let speed = |t: &rstp_proto::Trajectory| t.points.iter().map(|p| p.v.abs()).fold(0.0, f64::max);
        // 6 m: 8.3 s at 0.8 m/s, kept as it is.
        let short = straight(6.0);
        let base = time_parametrize(&short, &slow, 0.0);
        assert_eq!(fit_to_horizon(&short, base.clone(), horizon_s, dt), base);
        // 11 m: 14.55 s at 0.8 m/s, 11.1 s at 1.1 m/s; fitted, it ends within the horizon and
        // not 0.1 s (one dt) before it.
        let long = straight(11.0);
        let base = time_parametrize(&long, &slow, 0.0);
        assert!(base.duration() > horizon_s);
        let fitted = fit_to_horizon(&long, base, horizon_s, dt);
        assert!(fitted.duration() <= horizon_s && fitted.duration() > horizon_s - 0.2, "{}", fitted.duration());
        assert!(speed(&fitted) > 0.8 && speed(&fitted) <= top + 1e-9, "{}", speed(&fitted));
        let end = fitted.points.last().unwrap();
        assert!((end.x - 11.0).abs() < 1e-9 && end.v == 0.0, "it still ends at the path's end, at rest");
        // 16 m: over the horizon even at the top speed, driven at it.
        let longer = straight(16.0);
        let fitted = fit_to_horizon(&longer, time_parametrize(&longer, &slow, 0.0), horizon_s, dt);
        assert!((speed(&fitted) - top).abs() < 1e-9 && fitted.duration() > horizon_s, "{} {}", speed(&fitted), fitted.duration());
    }

    #[test]
    fn only_the_boxes_that_stand_over_the_horizon_become_walls() {
        let mut scene = lab();
        let start = Pose::new(0.5, 1.5, 0.0);
        assert!(standing_boxes(&scene, &start, 0.0, 12.7, DEFAULT_MARGIN).is_empty(), "no box: no walls");
        let standing = MovingBox { length: 0.4, width: 0.3, x: 1.0, y: 1.0, yaw: 0.0, speed: 0.0, t_start: 0.0, t_end: 100.0 };
        let passing = MovingBox { speed: 0.5, t_end: 100.0, ..standing };
        let parking = MovingBox { speed: 0.5, t_end: 2.0, ..standing };
        scene.obstacles = vec![standing, passing, parking];
        let walls = standing_boxes(&scene, &start, 0.0, 12.7, DEFAULT_MARGIN);
        assert_eq!(walls.len(), 2, "the passing box is the models' and the retiming's");
        // The parking box at its resting place, 1 m on.
        let last = walls.last().unwrap();
        let cx = last.iter().map(|p| p[0]).sum::<f64>() / 4.0;
        assert!((cx - 2.0).abs() < 1e-9, "{cx}");
        // A car that stands where the parking box comes to rest: that box is no wall (the car
        // leaves before it arrives, or the retimings find that it cannot) ...
        let beside = Pose::new(2.0, 1.3, 0.0);
        let walls = standing_boxes(&scene, &beside, 0.0, 12.7, DEFAULT_MARGIN);
        assert_eq!(walls.len(), 1, "{walls:?}");
        let cx = walls[0].iter().map(|p| p[0]).sum::<f64>() / 4.0;
        assert!((cx - 1.0).abs() < 1e-9, "the standing box stays: {cx}");
        // ... but a box that stands beside the car from the start is one.
        assert_eq!(standing_boxes(&scene, &Pose::new(1.0, 1.3, 0.0), 0.0, 12.7, DEFAULT_MARGIN).len(), 2);
    }
}
