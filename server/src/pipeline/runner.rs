//! The runner of the pipeline: one request from a start pose to the scene's goal, through the
//! stage lists of [`super::stages`], under one time budget.
//!
//! Per batch `k` (noise seed `seed + k`): the sampler draws the candidates, the refine stages
//! change each sample, the every-batch expansions add theirs (the fits), and the safety filter
//! (Algorithm 1, [`super::safety_filter::run_filter_with`]) chooses, asking the verifier (the
//! tracking check) about its choice; a rejected batch gets its rejected-batch expansions once
//! (retimings, splices) and the filter chooses again among them all. Where every batch from the
//! start was rejected, the first fallback that applies ([`super::fallback`]: the escape where a
//! box reaches the standing car, the wait where none does) plans again from later poses through
//! the same runner.
//!
//! The runner owns the [`Budget`]: once spent, no rejected batch is extended, no further batch
//! drawn (batch 0 always is) and no fallback tried. It records each stage's time
//! ([`super::plan::StageMs`]) and the [`super::candidate::BatchTrace`] of every batch, which
//! `plan --explain` renders.

use std::time::{Duration, Instant};

use rayon::prelude::*;
use rstp_proto::geometry::Obstacles;
use rstp_proto::{Pose, Scene};

use super::candidate::{BatchTrace, Candidate, Origin};
use super::fallback::{self, FallbackOutcome, FallbackReport, LastResort, Replan};
use super::plan::{Chosen, PlanError, PlanResult, PlanSettings, PlanStatus, RstpPlanner, StageMs, TimingMs};
use super::safety_filter::{self, BatchSource, FilterOutcome, SafetyFilterSettings};
use super::stages::{Context, Derivation, Parent, Stages, When};
use crate::model::ddim::{DdimError, Noise};

/// Under a budget, a request composes only as many DyM terms as let its first batch be sampled
/// in this share of the time left (the rest: its fits, the filter, the tracking check).
pub const BATCH_SHARE: f64 = 0.75;

/// Under a budget, the route guide's search ([`super::route::guide`]) gets at most this share of
/// the time left when it begins: the batch it warm-starts, the fits and the filter need the rest.
pub const ROUTE_SHARE: f64 = 0.4;

/// The wall-clock budget of one planning call (`PlanSettings::budget`), shared by every part of
/// it: the request from the start, the fallback's requests from later poses.
#[derive(Debug, Clone, Copy)]
pub struct Budget {
    deadline: Option<Instant>,
}

impl Budget {
    pub fn new(limit: Option<Duration>) -> Self {
        Self { deadline: limit.map(|l| Instant::now() + l) }
    }

    /// No budget: the results do not depend on the machine's speed.
    pub fn unlimited() -> Self {
        Self { deadline: None }
    }

    pub fn spent(&self) -> bool {
        self.deadline.is_some_and(|d| Instant::now() >= d)
    }

    pub fn deadline(&self) -> Option<Instant> {
        self.deadline
    }
}

impl RstpPlanner {
    /// One planning cycle from `start` to the scene's goal (see the module docs). Never panics;
    /// bad input is an error, a plan without an acceptable candidate is `status = Stop`.
    pub fn plan(&mut self, scene: &Scene, start: &Pose, settings: &PlanSettings) -> Result<PlanResult, PlanError> {
        let t_all = Instant::now();
        let budget = Budget::new(settings.budget);
        let fallbacks = fallback::build(settings).map_err(PlanError::BadInput)?;
        let dt = self.sampler.dt();
        let filter = settings.filter_settings(&scene.vehicle, dt);
        // (A bad start is refused by `plan_from`, whichever way the request goes.)
        if fallbacks.is_empty() || !filter.enabled || scene.obstacles.is_empty() {
            return self.plan_from(scene, start, settings, &budget);
        }
        let world = scene.static_world().map_err(|e| PlanError::Scene { scene: scene.name.clone(), what: e.to_string() })?;
        let obstacles = Obstacles::new(&world, &scene.obstacles);
        let horizon_s = self.sampler.horizon().saturating_sub(1) as f64 * dt;
        let threat = crate::pipeline::escape::standing_threat(&obstacles, &scene.vehicle, start, settings.t0, 0.0).filter(|&t| t <= horizon_s);
        let n = filter.n_retry.max(1);
        let Some((fb, before)) = fallbacks.iter().find_map(|f| f.batches_before(threat, n).map(|b| (f, b))) else {
            return self.plan_from(scene, start, settings, &budget);
        };
        let first_settings = if before >= n { settings.clone() } else { PlanSettings { batches: Some(before), ..settings.clone() } };
        let first = self.plan_from(scene, start, &first_settings, &budget)?;
        let last_resort = LastResort { scene, obstacles: &obstacles, start, t0: settings.t0, dt, filter: &filter };
        if first.status == PlanStatus::Ok {
            return Ok(first);
        }
        if budget.spent() {
            return at_refuge(first, fb.last_resort(&last_resort, threat), dt, t_all);
        }
        let t_fallback = Instant::now();
        // The fallbacks plan from later poses and times: the car's trajectory is not theirs.
        let settings = &PlanSettings { previous: None, ..settings.clone() };
        let outcome = {
            let mut replan = Replan { planner: self, scene, obstacles: &obstacles, start, settings, filter: &filter, budget: &budget };
            fb.run(&mut replan, &first, threat)?
        };
        let fallback_ms = t_fallback.elapsed().as_secs_f64() * 1e3;
        let why = match outcome {
            FallbackOutcome::Found { poses, then, report } => {
                let start_s = report.start_s();
                let mut all = append(first, *then, start_s, t_all);
                all.trajectory = Some(safety_filter::to_trajectory(&poses, dt)?);
                all.timing_ms.stages.add(fb.stage(), fallback_ms);
                match report {
                    FallbackReport::Escape(e) => all.escape = Some(e),
                    FallbackReport::Wait(w) => all.wait = Some(w),
                }
                return Ok(all);
            }
            FallbackOutcome::NotFound(why) => why,
        };
        // Nothing found: the rest of the batches from the start, as without a fallback.
        let mut out = if before < n && !budget.spent() {
            let rest = PlanSettings { seed: settings.seed.wrapping_add(before as u64), batches: Some(n - before), ..settings.clone() };
            let then = self.plan_from(scene, start, &rest, &budget)?;
            append(first, then, 0.0, t_all)
        } else {
            first
        };
        out.timing_ms.stages.add(fb.stage(), fallback_ms);
        out.timing_ms.total = t_all.elapsed().as_secs_f64() * 1e3;
        if out.status == PlanStatus::Stop {
            if let Some(why) = why {
                fb.report_failure(&mut out, threat, &why);
            }
            return at_refuge(out, fb.last_resort(&last_resort, threat), dt, t_all);
        }
        Ok(out)
    }

    /// Under a budget, the most DyM terms (at most `settings.max_obstacle_terms`) whose batch the
    /// sampler expects to finish in [`BATCH_SHARE`] of the time left, by its own measured speed
    /// ([`crate::model::ddim::Sampler::estimate_ms`]), the batch running the DDIM steps from
    /// `first_step` (a warm start's); at least 0, the base model alone. None: no budget, no
    /// obstacle terms, or no measurement yet (the request's settings hold).
    fn terms_that_fit(&self, scene: &Scene, settings: &PlanSettings, budget: &Budget, first_step: usize) -> Option<usize> {
        let left = budget.deadline()?.saturating_duration_since(Instant::now()).as_secs_f64() * 1e3;
        if !settings.obstacle_terms || scene.obstacles.is_empty() {
            return None;
        }
        let most = settings.max_obstacle_terms.unwrap_or(usize::MAX).min(scene.obstacles.len());
        let b = settings.ddim.candidates;
        self.sampler.estimate_ms(b, 0, first_step)?;
        let fits = (0..=most)
            .rev()
            .find(|&k| self.sampler.estimate_ms(b, k, first_step).is_some_and(|ms| ms <= BATCH_SHARE * left))
            .unwrap_or(0);
        if fits < most {
            tracing::debug!(terms = fits, of = most, left_ms = left, "DyM terms cut to fit the planning budget");
        }
        Some(fits)
    }

    /// One request from `start` at `settings.t0`, without a fallback: the batches, their stages and
    /// the safety filter.
    pub(super) fn plan_from(&mut self, scene: &Scene, start: &Pose, settings: &PlanSettings, budget: &Budget) -> Result<PlanResult, PlanError> {
        let t_all = Instant::now();
        super::plan::check_start(scene, start, settings.t0)?;
        if !(settings.settle.is_finite() && settings.settle >= 0.0) {
            return Err(PlanError::BadInput(format!("the goal-settling radius must be a finite number >= 0 m, got {}", settings.settle)));
        }
        if settings.ddim != *self.sampler.config() {
            return Err(PlanError::BadInput(format!(
                "the planner was loaded with {:?}, the request asks for {:?}",
                self.sampler.config(),
                settings.ddim
            )));
        }
        // The route in place of batch 0: its guide is searched first, so that batch 0's composition
        // is sized for the time the search leaves and for the DDIM steps from the warm start.
        let route = settings.route.for_request(budget.deadline().is_some());
        let t_route = Instant::now();
        let early_guide = (route.enabled() && route.mode == super::route::RouteMode::Replace && route.batch == 0)
            .then(|| search_guide(scene, start, settings.t0, self.sampler.horizon(), self.sampler.dt(), &route, budget));
        let mut ms = StageMs::default();
        if early_guide.is_some() {
            ms.add(super::candidate::Stage::Route, t_route.elapsed().as_secs_f64() * 1e3);
        }
        let first_step = if matches!(early_guide, Some(Some(_))) { route.step } else { 0 };
        let max_terms = self.terms_that_fit(scene, settings, budget, first_step).or(settings.max_obstacle_terms);
        let comp = self.composition_for(scene, start, settings, max_terms)?;
        let dt = self.sampler.dt();
        if settings.filter.is_none() {
            let default_dt = SafetyFilterSettings::rstp(&scene.vehicle).dt;
            if (default_dt - dt).abs() > 1e-12 {
                tracing::warn!(filter_dt = default_dt, model_dt = dt, "the models' dt differs from the filter's default; using the models'");
            }
        }
        let filter = settings.filter_settings(&scene.vehicle, dt);
        let world = scene.static_world().map_err(|e| PlanError::Scene { scene: scene.name.clone(), what: e.to_string() })?;
        let obstacles = Obstacles::new(&world, &scene.obstacles);
        let splice = crate::pipeline::splice::SpliceSettings { enabled: settings.splice.enabled && filter.enabled, ..settings.splice.clone() };
        let splicer = super::plan::cached_splicer(&mut self.splicer, scene, &splice);
        let stages = Stages::build(settings, &filter, splicer);
        let cx = Context { scene, obstacles: &obstacles, vehicle: &scene.vehicle, t0: settings.t0, dt, filter: &filter, budget: *budget };
        let norm = *self.sampler.normalisation();
        let guide = crate::model::guidance::ClearanceGuide {
            obstacles: &obstacles,
            vehicle: &scene.vehicle,
            norm: &norm,
            t0: settings.t0,
            dt,
            settings: settings.guidance,
        };
        let mut run = Run {
            sampler: &mut self.sampler,
            comp: &comp,
            start,
            goal: scene.goal,
            seed: settings.seed,
            guide: &guide,
            stages: &stages,
            cx: &cx,
            previous: settings.previous.as_ref(),
            route,
            early_guide,
            batches: Vec::new(),
            ms,
        };
        let t_cycle = Instant::now();
        let outcome = safety_filter::run_filter_with(&mut run, settings.t0, &obstacles, &scene.vehicle, &filter, budget.deadline())?;
        let Run { batches: drawn, mut ms, .. } = run;
        let cycle_ms = t_cycle.elapsed().as_secs_f64() * 1e3;
        let inference_ms = ms.sample;
        let mut filter_ms = (cycle_ms - inference_ms).max(0.0);
        ms.filter = (cycle_ms - ms.sum()).max(0.0);

        let (verdicts, accepted) = match outcome {
            FilterOutcome::Accepted { batch, index, verdict, poses, rejected } => {
                let mut v = rejected;
                v.push(verdict);
                (v, Some((batch, index, poses)))
            }
            FilterOutcome::Stop { batches } => (batches, None),
        };
        let trace: Vec<BatchTrace> = drawn
            .into_iter()
            .zip(verdicts.iter().cloned().map(Some).chain(std::iter::repeat(None)))
            .map(|(candidates, verdict)| {
                let verdict = verdict.unwrap_or_else(safety_filter::BatchVerdict::empty);
                BatchTrace { candidates, verdict, start_s: 0.0 }
            })
            .collect();
        let (status, trajectory, costs, chosen, rejections) = match accepted {
            Some((batch, index, poses)) => {
                let mut costs = trace.get(batch).and_then(|b| b.verdict.costs.get(index).cloned());
                if costs.is_none() {
                    // RSTP-NSF: the filter did not evaluate; compute the chosen candidate's terms for
                    // the report only (within its batch).
                    let t = Instant::now();
                    let report = SafetyFilterSettings { enabled: true, ..filter.clone() };
                    if let Some(b) = trace.get(batch) {
                        let poses: Vec<Vec<Pose>> = b.candidates.iter().map(|c| c.poses.clone()).collect();
                        let v = safety_filter::evaluate_batch(&poses, settings.t0, &obstacles, &scene.vehicle, &report);
                        costs = v.costs.get(index).cloned();
                    }
                    filter_ms += t.elapsed().as_secs_f64() * 1e3;
                }
                let traj = safety_filter::to_trajectory(&poses, dt)?;
                let lineage = trace.get(batch).map(|b| super::candidate::lineage(&b.candidates, index)).unwrap_or_default();
                let chosen = Chosen {
                    batch,
                    index,
                    fit_of: lineage.fit_of,
                    retime_of: lineage.retime_of,
                    splice_of: lineage.splice_of,
                    route: lineage.route,
                    compensated: lineage.compensated,
                };
                (PlanStatus::Ok, Some(traj), costs, Some(chosen), Vec::new())
            }
            None => {
                let reasons = verdicts.iter().map(|b| b.reason.clone().unwrap_or_default()).collect();
                (PlanStatus::Stop, None, None, None, reasons)
            }
        };
        let batches = trace.len();
        let timing_ms = TimingMs { inference: inference_ms, filter: filter_ms, total: t_all.elapsed().as_secs_f64() * 1e3, stages: ms };
        tracing::info!(
            status = ?status,
            batches,
            obstacles = comp.terms.len(),
            inference_ms = timing_ms.inference,
            filter_ms = timing_ms.filter,
            total_ms = timing_ms.total,
            "plan"
        );
        Ok(PlanResult {
            status,
            trajectory,
            costs,
            chosen,
            batches,
            retries: batches.saturating_sub(1),
            rejections,
            trace,
            timing_ms,
            obstacle_terms: comp.terms.len(),
            dt,
            stages: stages.names(),
            escape: None,
            escape_failure: None,
            wait: None,
            wait_failure: None,
        })
    }
}

/// The batches of one request as the filter asks for them (see the module docs).
struct Run<'r, 'a> {
    sampler: &'r mut crate::model::ddim::Sampler,
    comp: &'r crate::model::compose::Composition,
    start: &'r Pose,
    goal: Pose,
    seed: u64,
    guide: &'r crate::model::guidance::ClearanceGuide<'a>,
    stages: &'r Stages<'r>,
    cx: &'r Context<'a>,
    /// The car's trajectory, added to batch 0 (`PlanSettings::previous`).
    previous: Option<&'r rstp_proto::Trajectory>,
    /// The route warm start of one batch ([`super::route`]).
    route: super::route::RouteSettings,
    /// The route batch's guide where it was searched before the batches (in place of batch 0):
    /// `Some(None)` when none was found.
    early_guide: Option<Option<Vec<Pose>>>,
    /// Every batch drawn, with its candidates' origins.
    batches: Vec<Vec<Candidate>>,
    ms: StageMs,
}

/// The route guide of a request from `start` at `t0` ([`super::route::guide`]), its search given
/// [`ROUTE_SHARE`] of the budget's time left; None where there is none (no box stands, or the
/// search found no way in its time).
fn search_guide(scene: &Scene, start: &Pose, t0: f64, horizon: usize, dt: f64, route: &super::route::RouteSettings, budget: &Budget) -> Option<Vec<Pose>> {
    let left = budget.deadline().map(|d| d.saturating_duration_since(Instant::now()).as_secs_f64() * ROUTE_SHARE);
    match super::route::guide(scene, start, t0, horizon, dt, route, left) {
        Ok(poses) => Some(poses),
        Err(e) => {
            tracing::debug!(error = %e, "no route warm start");
            None
        }
    }
}

/// The car's trajectory as a candidate: its poses every `dt` from its start over `horizon` states
/// (held at its end when it is shorter); empty for a trajectory without points.
fn previous_poses(prev: &rstp_proto::Trajectory, horizon: usize, dt: f64) -> Vec<Pose> {
    (0..horizon).filter_map(|j| prev.sample(j as f64 * dt).map(|p| p.pose())).collect()
}

/// `derived` appended to `batch`, each naming its parent's index there.
fn append_derived(batch: &mut Vec<Candidate>, derived: Vec<Derivation>) -> Vec<Vec<Pose>> {
    let first = batch.len();
    let mut added = Vec::with_capacity(derived.len());
    for d in derived {
        let of = match d.of {
            Parent::Batch(i) => i,
            Parent::New(j) => first + j,
        };
        added.push(d.poses.clone());
        batch.push(Candidate { poses: d.poses, origin: Origin::Derived { stage: d.stage, of } });
    }
    added
}

impl Run<'_, '_> {
    /// Batch `k`'s warm start, where it is the route's batch and a guide was found: the guide's
    /// normalised states once per candidate ([B·4·L]).
    fn route_guide(&mut self, k: usize) -> Option<Vec<f32>> {
        if !self.route.enabled() || k != self.route.batch {
            return None;
        }
        let poses = match self.early_guide.take() {
            Some(found) => found?,
            None if self.cx.budget.spent() => return None,
            None => {
                let t = Instant::now();
                let found = search_guide(self.cx.scene, self.start, self.cx.t0, self.sampler.horizon(), self.cx.dt, &self.route, &self.cx.budget);
                self.ms.add(super::candidate::Stage::Route, t.elapsed().as_secs_f64() * 1e3);
                found?
            }
        };
        let row = crate::model::ddim::poses_row(&poses, self.sampler.normalisation());
        Some(row.repeat(self.sampler.config().candidates))
    }

    /// Batch `k`'s candidates from the composed models with the clearance guidance (seed
    /// `seed + k`): from the noise, or warm-started from the guide's rows `warm` at the route's
    /// step; sampling stops at `deadline`.
    fn sample(&mut self, k: usize, warm: Option<&[f32]>, deadline: Option<Instant>) -> Result<crate::model::ddim::Candidates, DdimError> {
        let horizon = self.sampler.horizon();
        let guide = self.guide;
        let mut push = |i: usize, n: usize, x0: &mut [f32]| guide.apply(i, n, x0, horizon);
        let hook = guide.settings.enabled().then_some(&mut push as crate::model::ddim::X0Guide<'_>);
        let noise = Noise::Seed(self.seed.wrapping_add(k as u64));
        self.sampler.set_deadline(deadline);
        let drawn = match warm {
            Some(x0) => {
                let warm = crate::model::ddim::Warm { x0, step: self.route.step };
                self.sampler.sample_warm(self.comp, self.start, &self.goal, noise, hook, warm)
            }
            None => self.sampler.sample_guided(self.comp, self.start, &self.goal, noise, false, hook),
        };
        self.sampler.set_deadline(None);
        drawn
    }

    /// `samples` through the refine stages, as candidates of `origin`, with their every-batch
    /// expansions (the fits) after them.
    fn refined(&mut self, mut samples: Vec<Vec<Pose>>, origin: Origin) -> Vec<Candidate> {
        for stage in &self.stages.refine {
            let t = Instant::now();
            samples = samples.par_iter().map(|p| stage.refine(self.cx, p)).collect();
            self.ms.add(stage.stage(), t.elapsed().as_secs_f64() * 1e3);
        }
        let mut batch: Vec<Candidate> = samples.into_iter().map(|poses| Candidate { poses, origin }).collect();
        for stage in self.stages.expand.iter().filter(|s| s.when() == When::EveryBatch) {
            let t = Instant::now();
            let derived = stage.expand(self.cx, &batch);
            append_derived(&mut batch, derived);
            self.ms.add(stage.stage(), t.elapsed().as_secs_f64() * 1e3);
        }
        batch
    }

    /// In [`super::route::RouteMode::Extend`], the route samples that join rejected batch `k`
    /// where it is the route's batch and a guide was found: drawn from the guide warm start with
    /// the batch's own noise (to the end of the DDIM steps, within the budget), refined, with their
    /// fits (parents' indices within the returned list).
    fn route_samples(&mut self, k: usize) -> Vec<Candidate> {
        let Some(x0) = self.route_guide(k) else { return Vec::new() };
        let t = Instant::now();
        match self.sample(k, Some(&x0), self.cx.budget.deadline()) {
            Ok(c) => {
                self.ms.sample += c.timings.total_ms;
                self.refined(c.poses, Origin::Route)
            }
            Err(e) => {
                tracing::debug!(error = %e, "no route samples");
                self.ms.sample += t.elapsed().as_secs_f64() * 1e3;
                Vec::new()
            }
        }
    }
}

impl BatchSource for Run<'_, '_> {
    type Error = DdimError;

    fn draw(&mut self, k: usize) -> Result<Vec<Vec<Pose>>, DdimError> {
        let horizon = self.sampler.horizon();
        let warm = if self.route.mode == super::route::RouteMode::Replace { self.route_guide(k) } else { None };
        let t = Instant::now();
        // Batch 0 always finishes (the composition was sized for it, [`RstpPlanner::terms_that_fit`]):
        // a late plan may still be in time at a car that leads its requests, no plan never is.
        // Later batches stop at the deadline.
        let deadline = if k == 0 { None } else { self.cx.budget.deadline() };
        let drawn = self.sample(k, warm.as_deref(), deadline);
        let c = match drawn {
            Ok(c) => c,
            // The budget ran out between two DDIM steps of a later batch: an empty batch, which
            // the filter rejects and, the budget being spent, neither extends nor follows.
            Err(DdimError::Deadline { steps_done, steps }) => {
                tracing::debug!(steps_done, steps, "the planning budget was spent while sampling");
                self.ms.sample += t.elapsed().as_secs_f64() * 1e3;
                self.batches.push(Vec::new());
                return Ok(Vec::new());
            }
            Err(e) => return Err(e),
        };
        self.ms.sample += c.timings.total_ms;
        let origin = if warm.is_some() { Origin::Route } else { Origin::Sample };
        let mut batch = self.refined(c.poses, origin);
        if let Some(prev) = self.previous.filter(|_| k == 0) {
            let poses = previous_poses(prev, horizon, self.cx.dt);
            if poses.len() == horizon {
                batch.push(Candidate { poses, origin: Origin::Previous });
            }
        }
        let poses = batch.iter().map(|c| c.poses.clone()).collect();
        self.batches.push(batch);
        Ok(poses)
    }

    fn extend(&mut self, k: usize, _batch: &[Vec<Pose>]) -> Vec<Vec<Pose>> {
        let route = if self.route.mode == super::route::RouteMode::Extend { self.route_samples(k) } else { Vec::new() };
        let Some(batch) = self.batches.last_mut() else { return Vec::new() };
        let mut added = Vec::new();
        // The route samples (and their fits) join the batch first: the expansions below work on
        // them too.
        let first = batch.len();
        for mut c in route {
            if let Origin::Derived { of, .. } = &mut c.origin {
                *of += first;
            }
            added.push(c.poses.clone());
            batch.push(c);
        }
        for stage in self.stages.expand.iter().filter(|s| s.when() == When::Rejected) {
            let t = Instant::now();
            let derived = stage.expand(self.cx, batch);
            added.extend(append_derived(batch, derived));
            self.ms.add(stage.stage(), t.elapsed().as_secs_f64() * 1e3);
        }
        added
    }

    fn verify(&mut self, index: usize, poses: &[Pose]) -> Result<(), String> {
        let Some(v) = &self.stages.verify else { return Ok(()) };
        let t = Instant::now();
        let route = self.batches.last().is_some_and(|b| super::candidate::lineage(b, index).route);
        let r = v.verify(self.cx, poses, route);
        self.ms.add(v.stage(), t.elapsed().as_secs_f64() * 1e3);
        r
    }

    fn verifies(&self) -> bool {
        self.stages.verify.is_some()
    }
}

/// `a` followed by `b`, a later request of the same planning call whose candidates start `start_s`
/// after `a`'s: `b`'s batches after `a`'s (its chosen batch renumbered), `b`'s outcome, both
/// timings (the total from `t_all`). A fallback report of `b`'s is not kept.
/// `out` (a stop) turned into the drive to a refuge, where [`Fallback::last_resort`] found one:
/// status ok, no chosen candidate, the escape report saying `refuge_only`; the stop's reasons stay.
fn at_refuge(mut out: PlanResult, found: Option<(Vec<Pose>, FallbackReport)>, dt: f64, t_all: Instant) -> Result<PlanResult, PlanError> {
    let Some((poses, FallbackReport::Escape(report))) = found else { return Ok(out) };
    out.trajectory = Some(safety_filter::to_trajectory(&poses, dt)?);
    out.status = PlanStatus::Ok;
    out.chosen = None;
    out.costs = None;
    out.escape = Some(report);
    out.timing_ms.total = t_all.elapsed().as_secs_f64() * 1e3;
    Ok(out)
}

pub(super) fn append(mut a: PlanResult, b: PlanResult, start_s: f64, t_all: Instant) -> PlanResult {
    let offset = a.batches;
    a.trace.extend(b.trace.into_iter().map(|mut t| {
        t.start_s += start_s;
        t
    }));
    a.rejections.extend(b.rejections);
    a.batches += b.batches;
    a.retries = a.batches.saturating_sub(1);
    a.status = b.status;
    a.trajectory = b.trajectory;
    a.costs = b.costs;
    a.chosen = b.chosen.map(|c| Chosen { batch: c.batch + offset, ..c });
    a.timing_ms.inference += b.timing_ms.inference;
    a.timing_ms.filter += b.timing_ms.filter;
    a.timing_ms.stages.merge(&b.timing_ms.stages);
    a.timing_ms.total = t_all.elapsed().as_secs_f64() * 1e3;
    a.escape_failure = b.escape_failure;
    a.wait_failure = b.wait_failure;
    a
}
