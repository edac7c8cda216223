//! Why a plan request ended as it did, candidate by candidate (ours, not in the paper):
//! `rstp-server plan --explain`.
//!
//! The safety filter reports one reason per rejected batch (the least-cost candidate's fault, or
//! that the tracking check vetoed the ones before it). That tells an operator that the car
//! stopped, not what the sampler produced. [`explain`] classifies every candidate of every batch
//! the filter saw, in the filter's own order of tests:
//!
//! 1. [`Class::Invalid`]: the filter cannot evaluate it (NaN, too short);
//! 2. [`Class::TooFast`]: a step faster than the filter's speed limit (counts as colliding);
//! 3. [`Class::Map`], [`Class::Box`], [`Class::MapAndBox`]: as planned, the footprint touches the
//!    static map, a moving box (where the box is at the pose's time), or both; the first time of
//!    each contact is given;
//! 4. [`Class::Yaw`]: clear, but a yaw increment breaks `|dphi| <= r_max dt`;
//! 5. [`Class::Tracking`]: clear and within the yaw bound, but the car's pure pursuit, driving it
//!    in the simulated car, collides or comes closer than the tracking margin
//!    ([`crate::pipeline::safety_filter::tracking_check`]; only when the filter has a tracking margin);
//! 6. [`Class::Passes`]: the filter could accept it.
//!
//! It reads the request's trace ([`crate::pipeline::candidate::BatchTrace`]): each batch's
//! candidates with their origins, the filter's cost terms of them and the tracking check's
//! verdicts, as the pipeline recorded them. The filter runs the tracking check lazily, in cost
//! order, until one candidate passes; here every other clear candidate is driven too, so a batch
//! shows all the candidates that would have passed. With the planner's filter
//! ([`crate::pipeline::safety_filter::SafetyFilterSettings::rstp`]: the argmin among the
//! candidates within the yaw bound) a request stops exactly when no candidate `Passes`, and the
//! chosen one is the least-cost candidate that `Passes` in its batch (tested below against the
//! planner on the real models and map).

use rstp_proto::geometry::Obstacles;
use rstp_proto::{Pose, Scene};
use serde::Serialize;

use super::candidate::{lineage, Stage};
use super::plan::{PlanError, PlanResult, PlanSettings};
use super::safety_filter::{self, CandidateCosts, Check};

/// What became of one candidate (see the module docs for the order of the tests).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Class {
    Invalid,
    TooFast,
    Map,
    Box,
    MapAndBox,
    Yaw,
    Tracking,
    Passes,
}

impl Class {
    /// The classes in the order of the tests.
    pub const ALL: [Class; 8] = [
        Class::Invalid,
        Class::TooFast,
        Class::Map,
        Class::Box,
        Class::MapAndBox,
        Class::Yaw,
        Class::Tracking,
        Class::Passes,
    ];

    /// A short name for the text report.
    pub fn label(self) -> &'static str {
        match self {
            Class::Invalid => "invalid",
            Class::TooFast => "too fast",
            Class::Map => "touches the map",
            Class::Box => "touches a box",
            Class::MapAndBox => "touches map and box",
            Class::Yaw => "yaw-rate limit",
            Class::Tracking => "tracking check",
            Class::Passes => "passes",
        }
    }
}

/// One candidate's diagnosis.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CandidateExplain {
    /// Batch (0-based; batch k was drawn from seed + k).
    pub batch: usize,
    /// Candidate within the batch.
    pub index: usize,
    /// The sampled candidate whose kinematic fit it is (`crate::pipeline::kinematic_fit`); `None`: a sample.
    pub fit_of: Option<usize>,
    /// The candidate whose retiming it is (`crate::pipeline::retime`); `None`: not retimed.
    pub retime_of: Option<usize>,
    /// The candidate whose start splice it is (`crate::pipeline::splice`); `None`: not spliced.
    pub splice_of: Option<usize>,
    /// The stage that made it ([`Stage::Sample`] for a sample).
    pub stage: Stage,
    pub class: Class,
    /// The filter's total cost `J_i` (`null` in JSON when infinite).
    pub cost: f64,
    /// Least clearance as planned (m, against map and boxes, capped as in the filter; 0 when touching).
    pub clearance: f64,
    /// Time (s after the start) of the first pose touching the static map.
    pub map_contact_s: Option<f64>,
    /// Time (s after the candidate's start: for the batches drawn from an escape's refuge, after the
    /// arrival there; after a wait, after its end) of the first pose touching a moving box.
    pub box_contact_s: Option<f64>,
    /// Largest yaw increment (rad) against the bound `r_max dt`.
    pub max_yaw_step: f64,
    /// Why it is invalid, too fast or vetoed by the tracking check.
    pub why: Option<String>,
    /// The planner chose it.
    pub chosen: bool,
    /// The candidate as the filter saw it: `[x, y, yaw]` of pose `j` at `j dt` after the start
    /// (JSON only, so that an operator can draw or drive a vetoed candidate).
    pub poses: Vec<[f64; 3]>,
}

/// Every candidate of a request, with the counts per class.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Explanation {
    pub candidates: Vec<CandidateExplain>,
    /// `[class, count]` for every class, in the order of the tests.
    pub counts: Vec<(Class, usize)>,
    /// The yaw bound `r_max dt` (rad).
    pub yaw_bound: f64,
    /// The filter's `V_inf` (the cost of a collision or a yaw violation).
    pub v_inf: f64,
    /// The tracking check's margin (m); `None`: no tracking check (the paper's filter).
    pub tracking_margin: Option<f64>,
}

impl Explanation {
    /// How many candidates fell into `class`.
    pub fn count(&self, class: Class) -> usize {
        self.candidates.iter().filter(|c| c.class == class).count()
    }

    /// The text report: the counts, then one line per candidate.
    pub fn to_text(&self) -> String {
        use std::fmt::Write as _;
        let mut s = String::new();
        let counts: Vec<String> =
            self.counts.iter().filter(|(_, n)| *n > 0).map(|(c, n)| format!("{n} {}", c.label())).collect();
        let _ = writeln!(
            s,
            "  explain:     {} candidates: {} (yaw bound {:.4} rad; tracking margin {})",
            self.candidates.len(),
            counts.join(", "),
            self.yaw_bound,
            self.tracking_margin.map_or("none".to_string(), |m| format!("{m} m"))
        );
        let _ = writeln!(s, "    batch cand  fit of  retime of  splice of  cost        clearance  map at   box at   yaw step  class");
        for c in &self.candidates {
            let at = |t: Option<f64>| t.map_or("-".to_string(), |t| format!("{t:.1} s"));
            let _ = writeln!(
                s,
                "    {:>5} {:>4}  {:>6}  {:>9}  {:>9}  {:<10}  {:>7.3} m  {:>7}  {:>7}  {:>6.4}    {}{}{}",
                c.batch,
                c.index,
                c.fit_of.map_or("-".to_string(), |i| i.to_string()),
                c.retime_of.map_or("-".to_string(), |i| i.to_string()),
                c.splice_of.map_or("-".to_string(), |i| i.to_string()),
                if c.cost < self.v_inf { format!("{:.4}", c.cost) } else { ">= V_inf".to_string() },
                c.clearance,
                at(c.map_contact_s),
                at(c.box_contact_s),
                c.max_yaw_step,
                c.class.label(),
                c.why.as_ref().map_or(String::new(), |w| format!(": {w}")),
                if c.chosen { "  <- chosen" } else { "" }
            );
        }
        s
    }
}

/// First time (s after the start) at which `touches(j, pose_j)` holds.
fn first_contact(poses: &[Pose], dt: f64, touches: impl Fn(usize, &Pose) -> bool) -> Option<f64> {
    poses.iter().enumerate().find(|(j, p)| touches(*j, p)).map(|(j, _)| j as f64 * dt)
}

/// Classifies every candidate of `result`, planned on `scene` with `settings` (see the module
/// docs), from the request's trace: the filter's cost terms of each batch and the tracking check's
/// verdicts as the runner recorded them. Only what the filter did not look at is computed here:
/// the first contact times, the cost terms with the filter off (RSTP-NSF), and the tracking check
/// of the clear candidates the filter never asked about (it stops at the first that passes).
pub fn explain(scene: &Scene, settings: &PlanSettings, result: &PlanResult) -> Result<Explanation, PlanError> {
    classify(scene, settings, result, true)
}

/// [`explain`], driving the clear candidates the filter never asked the tracking check about only
/// with `drive` (without, they count as [`Class::Passes`]: what the filter itself knows; a
/// recording's classes, `crate::record`, are these, at a fraction of the cost).
pub fn classify(scene: &Scene, settings: &PlanSettings, result: &PlanResult, drive: bool) -> Result<Explanation, PlanError> {
    let dt = result.dt;
    let filter = settings.filter_settings(&scene.vehicle, dt);
    let world = scene
        .static_world()
        .map_err(|e| PlanError::Scene { scene: scene.name.clone(), what: e.to_string() })?;
    let obstacles = Obstacles::new(&world, &scene.obstacles);
    let vehicle = &scene.vehicle;
    // The costs as the filter computes them (enabled for the report, as for RSTP-NSF's chosen one).
    let costing = safety_filter::SafetyFilterSettings { enabled: true, ..filter.clone() };
    let tracking = if filter.enabled { filter.tracking() } else { None };
    let mut out = Vec::new();
    for (b, batch) in result.trace.iter().enumerate() {
        // The batches drawn from an escape's refuge start where the escape ends, those after a
        // wait where it ends.
        let t0 = settings.t0 + batch.start_s;
        let poses: Vec<Vec<Pose>> = batch.candidates.iter().map(|c| c.poses.clone()).collect();
        let evaluated;
        let verdict = if batch.verdict.costs.len() == poses.len() {
            &batch.verdict
        } else {
            evaluated = safety_filter::evaluate_batch(&poses, t0, &obstacles, vehicle, &costing);
            &evaluated
        };
        for (i, poses) in poses.iter().enumerate() {
            let c: Option<&CandidateCosts> = verdict.costs.get(i);
            let map_contact_s = first_contact(poses, dt, |_, p| world.collides(vehicle, p));
            let box_contact_s =
                first_contact(poses, dt, |j, p| obstacles.box_clearance(vehicle, p, t0 + j as f64 * dt, 1e-6) <= 0.0);
            let mut why = None;
            let class = match c {
                None => {
                    why = verdict.reason.clone();
                    Class::Invalid
                }
                Some(c) if !c.valid => {
                    why = c.invalid.clone();
                    Class::Invalid
                }
                Some(c) if c.too_fast => {
                    why = Some(format!("{:.2} m/s between two poses", c.max_speed));
                    Class::TooFast
                }
                Some(_) if map_contact_s.is_some() || box_contact_s.is_some() => {
                    match (map_contact_s.is_some(), box_contact_s.is_some()) {
                        (true, true) => Class::MapAndBox,
                        (true, false) => Class::Map,
                        _ => Class::Box,
                    }
                }
                Some(c) if c.yaw_penalty >= filter.v_inf => Class::Yaw,
                Some(_) => {
                    let check = match (tracking, batch.verdict.checks.get(i)) {
                        (None, _) => Check::Passed,
                        (Some(_), Some(c)) if *c != Check::NotAsked => c.clone(),
                        (Some(_), _) if !drive => Check::NotAsked,
                        (Some(c), _) => match c.run(scene, t0, poses, dt) {
                            Ok(()) => Check::Passed,
                            Err(e) => Check::Vetoed(e),
                        },
                    };
                    match check {
                        Check::Vetoed(e) => {
                            why = Some(e);
                            Class::Tracking
                        }
                        _ => Class::Passes,
                    }
                }
            };
            let lineage = lineage(&batch.candidates, i);
            out.push(CandidateExplain {
                batch: b,
                index: i,
                fit_of: lineage.fit_of,
                retime_of: lineage.retime_of,
                splice_of: lineage.splice_of,
                stage: batch.candidates[i].stage(),
                class,
                cost: c.map_or(f64::INFINITY, |c| c.total),
                clearance: c.map_or(0.0, |c| c.clearance),
                map_contact_s,
                box_contact_s,
                max_yaw_step: c.map_or(f64::NAN, |c| c.max_yaw_step),
                why,
                chosen: result.chosen.is_some_and(|ch| ch.batch == b && ch.index == i),
                poses: poses.iter().map(|p| [p.x, p.y, p.yaw]).collect(),
            });
        }
    }
    let mut e = Explanation {
        candidates: out,
        counts: Vec::new(),
        yaw_bound: filter.r_max * filter.dt,
        v_inf: filter.v_inf,
        tracking_margin: tracking.map(|c| c.margin),
    };
    e.counts = Class::ALL.iter().map(|&k| (k, e.count(k))).collect();
    Ok(e)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::energy::LoadOptions;
    use crate::pipeline::plan::{resolve_models, PlanStatus, RstpPlanner};
    use std::path::Path;

    fn root() -> &'static Path {
        Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/.."))
    }

    #[test]
    fn the_explanation_agrees_with_the_filter_on_the_shipped_models_and_the_lab_map() {
        let scene = Scene::load(&root().join("scenes/cs1.toml")).unwrap();
        let starts = crate::data::test_sets::load_poses(&root().join("data/test_sets/d_c.json")).unwrap();
        let paths = resolve_models(&root().join("models"), None, None).unwrap();
        let settings = PlanSettings::default();
        let mut planner = RstpPlanner::load(&paths, &LoadOptions::default(), settings.ddim).unwrap();
        let world = scene.static_world().unwrap();
        let obstacles = Obstacles::new(&world, &scene.obstacles);
        let (mut stops, mut oks, mut vetoes, mut splices, mut escapes) = (0, 0, 0, 0, 0);
        // D_C starts 2, 3, 4, 10 and 72 of CS_1: with seed 0 they plan after tracking vetoes, start
        // 4 (parked across the bottom corridor, facing its wall) with start splices, start 10 (in
        // the box's way) after an escape (`escape`), whose batches from the refuge are classified
        // at the scene time of arrival; start 72 stops (the box reaches it before any escape).
        for k in [2, 3, 4, 10, 72] {
            let start = starts[k];
            let r = planner.plan(&scene, &start, &settings).unwrap();
            escapes += usize::from(r.escape.is_some());
            let e = explain(&scene, &settings, &r).unwrap();
            assert_eq!(e.candidates.len(), r.trace.iter().map(|b| b.candidates.len()).sum::<usize>());
            assert_eq!(e.counts.iter().map(|(_, n)| n).sum::<usize>(), e.candidates.len());
            assert_eq!(e.tracking_margin, Some(safety_filter::RSTP_TRACKING_MARGIN));
            let sampled = settings.ddim.candidates;
            for c in &e.candidates {
                let poses = &r.trace[c.batch].candidates[c.index].poses;
                let at = |t: f64| (t / r.dt).round() as usize;
                // The batch's samples come first, then the kinematic fits, each naming its sample,
                // which it starts with and ends near (the fit's goal tolerance), then the
                // retimings and the start splices, each naming an earlier candidate with the same
                // start and goal (and the same sample, for a retimed or spliced fit).
                match (c.fit_of, c.retime_of.or(c.splice_of)) {
                    (None, None) => assert!(c.index < sampled, "{k}: {c:?}"),
                    (Some(i), None) => {
                        assert!(c.index >= sampled && i < sampled, "{k}: {c:?}");
                        let sample = &r.trace[c.batch].candidates[i].poses;
                        assert_eq!(poses[0], sample[0]);
                        let (a, b) = (poses[poses.len() - 1], sample[sample.len() - 1]);
                        assert!(a.distance(&b) <= 0.03 + 1e-9, "{k}: {c:?}");
                    }
                    (fit, Some(o)) => {
                        assert!(c.index >= sampled && o < c.index, "{k}: {c:?}");
                        let of = e.candidates.iter().find(|x| x.batch == c.batch && x.index == o).unwrap();
                        assert!(c.retime_of.is_none() || c.splice_of.is_none(), "{k}: {c:?}");
                        assert_eq!((of.fit_of, of.retime_of, of.splice_of), (fit, None, None), "{k}: {c:?}");
                        let orig = &r.trace[c.batch].candidates[o].poses;
                        assert_eq!((poses[0], poses[poses.len() - 1]), (orig[0], orig[orig.len() - 1]), "{k}");
                    }
                }
                // A contact is a real one, at the stated time; a clear class is clear all along.
                if let Some(t) = c.map_contact_s {
                    assert!(world.collides(&scene.vehicle, &poses[at(t)]), "{k}: {c:?}");
                }
                if let Some(t) = c.box_contact_s {
                    // (from the candidate's own start: an escape's refuge is reached later)
                    let t_start = r.batch_start_s(c.batch);
                    assert!(obstacles.box_clearance(&scene.vehicle, &poses[at(t)], t_start + t, 1e-6) <= 0.0, "{k}: {c:?}");
                }
                let touches = c.map_contact_s.is_some() || c.box_contact_s.is_some();
                match c.class {
                    Class::Map | Class::Box | Class::MapAndBox => assert!(touches && c.clearance == 0.0),
                    Class::Yaw => assert!(!touches && c.max_yaw_step > e.yaw_bound),
                    Class::Tracking => {
                        assert!(!touches && c.clearance > 0.0 && c.max_yaw_step <= e.yaw_bound);
                        assert!(c.why.as_ref().is_some_and(|w| w.contains("pure pursuit")), "{c:?}");
                    }
                    Class::Passes => assert!(!touches && c.clearance > 0.0 && c.cost.is_finite()),
                    Class::Invalid | Class::TooFast => {}
                }
                vetoes += usize::from(c.class == Class::Tracking);
                splices += usize::from(c.splice_of.is_some());
            }
            let passes = |b: usize| e.candidates.iter().filter(move |c| c.batch == b && c.class == Class::Passes);
            match r.status {
                PlanStatus::Refused => panic!("{k}: the planner refused"),
                // Stop: no candidate of any batch could be accepted.
                PlanStatus::Stop => {
                    stops += 1;
                    assert!(e.candidates.iter().all(|c| c.class != Class::Passes && !c.chosen), "{k}");
                }
                // Ok: the chosen one is the least-cost candidate that passes, in the first batch
                // that has one; every cheaper candidate within the yaw bound was vetoed.
                PlanStatus::Ok => {
                    oks += 1;
                    let chosen = r.chosen.unwrap();
                    assert!((0..chosen.batch).all(|b| passes(b).next().is_none()), "{k}");
                    let c = e.candidates.iter().find(|c| c.chosen).unwrap();
                    assert_eq!((c.batch, c.index, c.class), (chosen.batch, chosen.index, Class::Passes));
                    assert!(passes(chosen.batch).all(|p| p.cost >= c.cost));
                    for o in e.candidates.iter().filter(|o| o.batch == c.batch && o.cost < c.cost) {
                        assert!(matches!(o.class, Class::Tracking | Class::Yaw), "{k}: {o:?}");
                    }
                    assert_eq!(e.candidates.iter().filter(|c| c.chosen).count(), 1);
                }
            }
            let text = e.to_text();
            assert_eq!(text.lines().count(), 2 + e.candidates.len(), "{text}");
            assert!(text.contains(&format!("{} candidates", e.candidates.len())));
            let v = serde_json::to_value(&e).unwrap();
            assert_eq!(v["candidates"].as_array().unwrap().len(), e.candidates.len());
            // Each candidate's poses are in the JSON as [x, y, yaw], as the filter saw them.
            for (c, j) in e.candidates.iter().zip(v["candidates"].as_array().unwrap()) {
                let poses = &r.trace[c.batch].candidates[c.index].poses;
                assert_eq!(j["poses"].as_array().unwrap().len(), poses.len());
                assert_eq!(j["poses"][3][1].as_f64(), Some(poses[3].y));
            }
        }
        assert!(
            stops >= 1 && oks >= 1 && vetoes >= 1 && splices >= 1 && escapes >= 1,
            "stops {stops}, oks {oks}, tracking vetoes {vetoes}, splices {splices}, escapes {escapes}"
        );
    }

    #[test]
    fn without_a_tracking_margin_nothing_is_driven() {
        // The paper's filter: no tracking check, so a clear candidate within the yaw bound passes.
        let scene = Scene::load(&root().join("scenes/ss.toml")).unwrap();
        let paths = resolve_models(&root().join("models"), None, None).unwrap();
        let mut planner = RstpPlanner::load(&paths, &LoadOptions::default(), Default::default()).unwrap();
        let mut filter = safety_filter::SafetyFilterSettings::paper(&scene.vehicle);
        filter.dt = planner.dt();
        let settings = PlanSettings { filter: Some(filter), ..PlanSettings::default() };
        let start = scene.start.unwrap();
        let r = planner.plan(&scene, &start, &settings).unwrap();
        let e = explain(&scene, &settings, &r).unwrap();
        assert_eq!(e.tracking_margin, None);
        assert_eq!(e.count(Class::Tracking), 0);
        assert!(e.candidates.iter().all(|c| c.why.is_none() || c.class != Class::Passes));
        // RSTP-NSF: the filter is off, so nothing is driven either.
        let nsf = PlanSettings { no_filter: true, ..PlanSettings::default() };
        let r = planner.plan(&scene, &start, &nsf).unwrap();
        let e = explain(&scene, &nsf, &r).unwrap();
        assert_eq!((e.tracking_margin, e.count(Class::Tracking)), (None, 0));
        assert_eq!(e.candidates.iter().filter(|c| c.chosen).count(), 1);
    }
}
