//! The fallbacks: where every batch drawn from the start was rejected, plan again from later poses
//! and join the way there onto the plan from there ([`super::escape`], [`super::wait`]).
//!
//! Which one applies depends on whether a moving box reaches the car standing at the start within
//! the plan's horizon (the threat, [`super::escape::standing_threat`]): the **escape** where one
//! does (a drive to a refuge no box reaches; tried after the first
//! [`super::escape::EscapeSettings::after_batches`] batches where the box comes within
//! [`super::escape::EscapeSettings::imminent_s`], then the rest of the batches from the start if no
//! escape helps; after all of them otherwise), the **wait** where none does (the plan from the
//! start a little later, the car standing until then; after all the batches). The whole
//! trajectory, the way there included, must pass the tracking check.

use std::time::Instant;

use rstp_proto::geometry::Obstacles;
use rstp_proto::{Pose, Scene};

use super::candidate::Stage;
use super::plan::{EscapeReport, PlanError, PlanResult, PlanSettings, PlanStatus, RstpPlanner, WaitReport};
use super::runner::Budget;
use super::safety_filter::SafetyFilterSettings;

/// What a fallback found.
pub enum FallbackOutcome {
    /// The whole trajectory from the start (`poses`, every `dt`), the plan from where the way
    /// there ends, and the report.
    Found { poses: Vec<Pose>, then: Box<PlanResult>, report: FallbackReport },
    /// Nothing: why (`None`: nothing was tried).
    NotFound(Option<String>),
}

/// The report of the fallback a plan begins with.
pub enum FallbackReport {
    Escape(EscapeReport),
    Wait(WaitReport),
}

impl FallbackReport {
    /// When the plan from there starts (s after the request's `t0`).
    pub fn start_s(&self) -> f64 {
        match self {
            FallbackReport::Escape(e) => e.duration_s,
            FallbackReport::Wait(w) => w.wait_s,
        }
    }
}

/// A fallback (see the module docs).
pub trait Fallback {
    fn stage(&self) -> Stage;
    /// Where it applies (`threat`: when a box reaches the car standing at the start, s after
    /// `t0`, within the horizon; `None`: none does), how many of the `n` batches from the start
    /// are drawn before it (`n` or more: all of them).
    fn batches_before(&self, threat: Option<f64>, n: usize) -> Option<usize>;
    /// Tries it after `first`, the rejected batches drawn from the start.
    fn run(&self, replan: &mut Replan<'_>, first: &PlanResult, threat: Option<f64>) -> Result<FallbackOutcome, PlanError>;
    /// Says in `out` (a stop) why it found nothing.
    fn report_failure(&self, out: &mut PlanResult, threat: Option<f64>, why: &str);
    /// Where the request ends in a stop: a trajectory that is still safer than standing at the
    /// start (poses every `dt` from it, and the report), without a plan to the goal. None here.
    fn last_resort(&self, _replan: &LastResort<'_>, _threat: Option<f64>) -> Option<(Vec<Pose>, FallbackReport)> {
        None
    }
}

/// What [`Fallback::last_resort`] may use: no planner, so no batch (it runs after the budget too).
pub struct LastResort<'a> {
    pub scene: &'a Scene,
    pub obstacles: &'a Obstacles<'a>,
    pub start: &'a Pose,
    pub t0: f64,
    pub dt: f64,
    pub filter: &'a SafetyFilterSettings,
}

/// The enabled fallbacks of `settings`, in order, their settings checked.
pub fn build(settings: &PlanSettings) -> Result<Vec<Box<dyn Fallback>>, String> {
    let mut v: Vec<Box<dyn Fallback>> = Vec::new();
    if settings.escape.enabled {
        settings.escape.validate()?;
        v.push(Box::new(Escape(settings.escape)));
    }
    if settings.wait.enabled {
        settings.wait.validate()?;
        v.push(Box::new(Wait(settings.wait)));
    }
    Ok(v)
}

/// Planning again from later poses, for a fallback.
pub struct Replan<'a> {
    pub(super) planner: &'a mut RstpPlanner,
    pub scene: &'a Scene,
    pub obstacles: &'a Obstacles<'a>,
    pub start: &'a Pose,
    pub settings: &'a PlanSettings,
    pub filter: &'a SafetyFilterSettings,
    pub budget: &'a Budget,
}

impl Replan<'_> {
    pub fn dt(&self) -> f64 {
        self.planner.dt()
    }

    /// The request planned again from the last pose of `prefix` (poses every `dt` from the start,
    /// the car at rest at its end) at the scene time it ends, with at most `batches` batches from
    /// noise `seed`, and joined onto it: `Some((poses, plan))` (the whole trajectory from the
    /// start, and that plan) where the plan is ok and the whole of it passes the tracking check;
    /// `None` otherwise (an error of that request included: it is logged, and the caller tries on).
    pub fn after(&mut self, prefix: &[Pose], seed: u64, batches: usize) -> Result<Option<(Vec<Pose>, PlanResult)>, PlanError> {
        let dt = self.dt();
        let Some(from) = prefix.last() else { return Ok(None) };
        let then_settings = PlanSettings { t0: self.settings.t0 + (prefix.len() - 1) as f64 * dt, seed, batches: Some(batches), ..self.settings.clone() };
        let then = match self.planner.plan_from(self.scene, from, &then_settings, self.budget) {
            Ok(r) => r,
            Err(e) => {
                tracing::debug!(from = ?from, t0 = then_settings.t0, error = %e, "no plan from there");
                return Ok(None);
            }
        };
        let Some(route) = then.trajectory.as_ref().filter(|_| then.status == PlanStatus::Ok) else { return Ok(None) };
        let mut poses = prefix.to_vec();
        poses.extend(route.points.iter().skip(1).map(|p| Pose::new(p.x, p.y, p.yaw)));
        // Without a tracking margin the way there is still driven, at margin 0.
        let check = self.filter.tracking_or_unmargined();
        if let Err(why) = check.run(self.scene, self.settings.t0, &poses, dt) {
            tracing::debug!(from = ?from, t0 = then_settings.t0, why, "the way there and the plan from there fail the tracking check");
            return Ok(None);
        }
        Ok(Some((poses, then)))
    }
}

/// The escape ([`super::escape`]).
pub struct Escape(pub super::escape::EscapeSettings);

impl Fallback for Escape {
    fn stage(&self) -> Stage {
        Stage::Escape
    }

    fn batches_before(&self, threat: Option<f64>, n: usize) -> Option<usize> {
        let threat = threat?;
        Some(if threat <= self.0.imminent_s { self.0.after_batches.clamp(1, n) } else { n })
    }

    /// For each margin tier and each refuge, the plan from the refuge at the time of arrival; the
    /// first whose escape and plan together pass the tracking check.
    fn run(&self, replan: &mut Replan<'_>, first: &PlanResult, threat: Option<f64>) -> Result<FallbackOutcome, PlanError> {
        let s = &self.0;
        let threat = threat.unwrap_or(f64::INFINITY);
        let dt = replan.dt();
        let (t0, seed) = (replan.settings.t0, replan.settings.seed);
        let mut search_ms = 0.0;
        let mut tried = 0usize;
        for tier in &s.tiers {
            if replan.budget.spent() || tried >= s.max_plans {
                break;
            }
            let t_search = Instant::now();
            let escapes = super::escape::search(replan.obstacles, &replan.scene.vehicle, replan.start, t0, dt, s, tier, replan.budget.deadline());
            search_ms += t_search.elapsed().as_secs_f64() * 1e3;
            tracing::info!(threat_s = threat, margin = tier.margin, refuges = escapes.len(), search_ms, "a box reaches the standing car: escape search");
            for esc in &escapes {
                if replan.budget.spent() || tried >= s.max_plans {
                    break;
                }
                tried += 1;
                let batches = s.refuge_batches.min(replan.filter.n_retry.max(1));
                let Some((poses, then)) = replan.after(&esc.poses, seed, batches)? else { continue };
                let report = EscapeReport { refuges_tried: tried - 1, first_batch: first.batches, ..escape_report(esc, threat, tier.margin, search_ms) };
                return Ok(FallbackOutcome::Found { poses, then: Box::new(then), report: FallbackReport::Escape(report) });
            }
        }
        Ok(FallbackOutcome::NotFound(Some(if tried == 0 {
            "every drive the escape search holds meets a wall or a box".to_string()
        } else {
            format!("the plans from its {tried} refuge(s) were empty or failed the tracking check")
        })))
    }

    fn report_failure(&self, out: &mut PlanResult, threat: Option<f64>, why: &str) {
        let threat = threat.unwrap_or(f64::INFINITY);
        out.escape_failure = Some(format!("a box reaches the car standing at the start after {threat:.2} s, and no escape was found: {why}"));
    }

    /// The drive to the earliest refuge alone, where its whole way passes the tracking check: a
    /// refuge is a standing pose no box comes near until every box rests, so the car that stops
    /// there is safe, where the car that stops at the start is hit. Its searches stop after
    /// [`super::escape::EscapeSettings::last_resort_ms`] of wall time, so it runs even after the
    /// planning budget is spent; nothing else does.
    fn last_resort(&self, r: &LastResort<'_>, threat: Option<f64>) -> Option<(Vec<Pose>, FallbackReport)> {
        let threat = threat?;
        let check = r.filter.tracking_or_unmargined();
        let t_search = Instant::now();
        let deadline = t_search + std::time::Duration::from_secs_f64(self.0.last_resort_ms.max(0.0) / 1e3);
        for tier in &self.0.tiers {
            // (A search that starts past the deadline returns nothing at once.)
            let escapes = super::escape::search(r.obstacles, &r.scene.vehicle, r.start, r.t0, r.dt, &self.0, tier, Some(deadline));
            for (tried, esc) in escapes.iter().enumerate() {
                if esc.poses.len() < 2 {
                    continue;
                }
                // The car's run must end at the refuge (the check's goal), clear of everything.
                let at_refuge = Scene { goal: esc.refuge, ..r.scene.clone() };
                if let Err(why) = check.run(&at_refuge, r.t0, &esc.poses, r.dt) {
                    tracing::debug!(refuge = ?esc.refuge, why, "the way to the refuge fails the tracking check");
                    continue;
                }
                let search_ms = t_search.elapsed().as_secs_f64() * 1e3;
                tracing::info!(threat_s = threat, refuge = ?esc.refuge, margin = tier.margin, search_ms, "no plan to the goal: the car drives to a refuge");
                let report = EscapeReport { refuges_tried: tried, refuge_only: true, ..escape_report(esc, threat, tier.margin, search_ms) };
                return Some((esc.poses.clone(), FallbackReport::Escape(report)));
            }
        }
        None
    }
}

/// The report of escape `esc` found at `margin` in `search_ms` (`threat`: when the box reaches the
/// standing car); no refuge tried before it, the first batch 0, a plan from the refuge follows.
fn escape_report(esc: &super::escape::Escape, threat: f64, margin: f64, search_ms: f64) -> EscapeReport {
    EscapeReport {
        refuge: esc.refuge,
        duration_s: esc.duration_s,
        threat_s: threat,
        margin,
        search_ms,
        refuges_tried: 0,
        first_batch: 0,
        refuge_only: false,
    }
}

/// The wait at the start ([`super::wait`]).
pub struct Wait(pub super::wait::WaitSettings);

impl Fallback for Wait {
    fn stage(&self) -> Stage {
        Stage::Wait
    }

    fn batches_before(&self, threat: Option<f64>, _n: usize) -> Option<usize> {
        threat.is_none().then_some(usize::MAX)
    }

    /// For each wait in turn, the plan from the start at `t0 + wait`, the car standing there until
    /// then; the first whose whole trajectory passes the tracking check. Fresh noise after every
    /// wait: the seeds after those drawn from the start.
    fn run(&self, replan: &mut Replan<'_>, first: &PlanResult, _threat: Option<f64>) -> Result<FallbackOutcome, PlanError> {
        let dt = replan.dt();
        let batches = self.0.batches.min(replan.filter.n_retry.max(1));
        let mut seed = replan.settings.seed.wrapping_add(first.batches as u64);
        let last_move = super::wait::scene_rests_at(&replan.scene.obstacles);
        let mut tried = Vec::new();
        for steps in super::wait::steps(&self.0.waits_s, replan.settings.t0, dt, last_move) {
            if replan.budget.spent() {
                break;
            }
            let wait_s = steps as f64 * dt;
            tried.push(format!("{wait_s:.1}"));
            // The car standing at the start, a pose every step until the wait ends.
            let found = replan.after(&vec![*replan.start; steps + 1], seed, batches)?;
            seed = seed.wrapping_add(batches as u64);
            let Some((poses, then)) = found else { continue };
            tracing::info!(wait_s, "planned after waiting at the start");
            let report = WaitReport { wait_s, waits_tried: tried.len() - 1, first_batch: first.batches };
            return Ok(FallbackOutcome::Found { poses, then: Box::new(then), report: FallbackReport::Wait(report) });
        }
        Ok(FallbackOutcome::NotFound((!tried.is_empty()).then(|| tried.join(" / "))))
    }

    fn report_failure(&self, out: &mut PlanResult, _threat: Option<f64>, why: &str) {
        out.wait_failure = Some(format!(
            "no box reaches the car standing at the start, and waiting there {why} s gave no plan that passes the tracking check"
        ));
    }
}
