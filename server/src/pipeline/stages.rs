//! The pipeline's phases as small interfaces, and the stages that implement them.
//!
//! A request draws batches of candidates from the sampler, then, batch by batch:
//! 1. **refine** ([`Refine`]): each sample in place — smoothing, clearance repair, goal settling;
//! 2. **expand** ([`Expand`]): new candidates derived from the batch's — the kinematic fit beside
//!    every sample ([`When::EveryBatch`]); for a batch the safety filter rejected, once, the
//!    retimings, their tracking compensations and the start and bend splices ([`When::Rejected`]);
//! 3. the **safety filter** (Algorithm 1, fixed: [`super::safety_filter`]) chooses, and a
//!    **verifier** ([`Verify`]: the tracking check) may veto its choice;
//! 4. a **fallback** ([`Fallback`]: escape, wait) where every batch from the start was rejected.
//!
//! [`Stages::build`] reads the ordered lists from the request's settings; the runner
//! ([`super::runner`]) runs them, owns the time budget and records each stage's time.
//! Every stage is a pure function of its inputs: the results do not depend on the machine.

use rayon::prelude::*;
use rstp_proto::geometry::Obstacles;
use rstp_proto::{Pose, Scene, Vehicle};

use super::candidate::{Candidate, Origin, Stage};
use super::plan::PlanSettings;
use super::safety_filter::SafetyFilterSettings;
use super::splice::{Spliced, Splicer};

/// What every stage of one request (or of its part from an escape's refuge or after a wait) sees.
pub struct Context<'a> {
    pub scene: &'a Scene,
    pub obstacles: &'a Obstacles<'a>,
    pub vehicle: &'a Vehicle,
    /// Scene time of the candidates' first pose (s).
    pub t0: f64,
    /// The models' time step (s).
    pub dt: f64,
    pub filter: &'a SafetyFilterSettings,
    /// The request's planning budget: the expansions of a rejected batch derive nothing from a
    /// candidate they come to after it is spent.
    pub budget: super::runner::Budget,
}

/// Changes one sample in place (its poses in, its poses out, as many).
pub trait Refine: Send + Sync {
    fn stage(&self) -> Stage;
    fn refine(&self, cx: &Context<'_>, poses: &[Pose]) -> Vec<Pose>;
}

/// When an expansion runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum When {
    /// On every batch, before the filter sees it.
    EveryBatch,
    /// Once on a batch without an acceptable candidate, before the next batch is drawn.
    Rejected,
}

/// A candidate an expansion derives: `of` names its parent, a candidate of the batch
/// ([`Parent::Batch`]) or an earlier entry of the same expansion's output ([`Parent::New`]).
pub struct Derivation {
    pub stage: Stage,
    pub of: Parent,
    pub poses: Vec<Pose>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Parent {
    Batch(usize),
    New(usize),
}

/// Derives new candidates from the batch as it stands (the earlier expansions' output included).
pub trait Expand: Send + Sync {
    fn stage(&self) -> Stage;
    fn when(&self) -> When;
    fn expand(&self, cx: &Context<'_>, batch: &[Candidate]) -> Vec<Derivation>;
}

/// A second opinion on the filter's choice: `Err(why)` vetoes it, and the filter chooses again.
pub trait Verify: Send + Sync {
    fn stage(&self) -> Stage;
    /// `route`: the candidate descends from the route's samples ([`super::candidate::lineage`]).
    fn verify(&self, cx: &Context<'_>, poses: &[Pose], route: bool) -> Result<(), String>;
}

/// Smoothing passes ([`super::smoothing`]).
pub struct Smoothing(pub usize);

impl Refine for Smoothing {
    fn stage(&self) -> Stage {
        Stage::Smoothing
    }
    fn refine(&self, _: &Context<'_>, poses: &[Pose]) -> Vec<Pose> {
        super::smoothing::smooth(poses, self.0)
    }
}

/// Clearance repair ([`super::repair`]).
pub struct Repair(pub super::repair::RepairSettings);

impl Refine for Repair {
    fn stage(&self) -> Stage {
        Stage::Repair
    }
    fn refine(&self, cx: &Context<'_>, poses: &[Pose]) -> Vec<Pose> {
        super::repair::repair(poses, cx.t0, cx.dt, cx.obstacles, cx.vehicle, &self.0)
    }
}

/// Goal settling within a radius (m, [`super::settle`]).
pub struct Settle(pub f64);

impl Refine for Settle {
    fn stage(&self) -> Stage {
        Stage::Settle
    }
    fn refine(&self, _: &Context<'_>, poses: &[Pose]) -> Vec<Pose> {
        super::settle::settle(poses, self.0)
    }
}

/// The kinematic fit of every sample, added after the samples ([`super::kinematic_fit`]); a fit
/// that was dropped adds nothing (its sample is there already).
pub struct Fit(pub super::kinematic_fit::FitSettings);

impl Expand for Fit {
    fn stage(&self) -> Stage {
        Stage::Fit
    }
    fn when(&self) -> When {
        When::EveryBatch
    }
    fn expand(&self, cx: &Context<'_>, batch: &[Candidate]) -> Vec<Derivation> {
        let fits: Vec<Option<Derivation>> = batch
            .par_iter()
            .enumerate()
            .map(|(i, c)| {
                if !matches!(c.origin, Origin::Sample | Origin::Route) {
                    return None;
                }
                let f = super::kinematic_fit::fit(&c.poses, cx.vehicle, cx.dt, &self.0);
                f.used.then_some(Derivation { stage: Stage::Fit, of: Parent::Batch(i), poses: f.poses })
            })
            .collect();
        fits.into_iter().flatten().collect()
    }
}

/// The samples, fits and the car's previous trajectory a rejected batch's expansions work on.
fn drawn(c: &Candidate) -> bool {
    matches!(c.stage(), Stage::Sample | Stage::Fit | Stage::Previous | Stage::Route)
}

/// The retiming limits of a request: the filter's yaw bound per step, the models' step.
fn limits(cx: &Context<'_>) -> super::retime::Limits {
    super::retime::Limits { max_yaw_step: cx.filter.r_max * cx.filter.dt, dt: cx.dt }
}

/// The retimings of the samples and fits that meet a moving box ([`super::retime`]).
pub struct Retime(pub super::retime::RetimeSettings);

impl Expand for Retime {
    fn stage(&self) -> Stage {
        Stage::Retime
    }
    fn when(&self) -> When {
        When::Rejected
    }
    fn expand(&self, cx: &Context<'_>, batch: &[Candidate]) -> Vec<Derivation> {
        let limits = limits(cx);
        batch
            .par_iter()
            .enumerate()
            .filter(|(_, c)| drawn(c) && !cx.budget.spent())
            .filter_map(|(i, c)| {
                super::retime::retime(&c.poses, cx.t0, cx.obstacles, cx.vehicle, &limits, &self.0)
                    .map(|poses| Derivation { stage: Stage::Retime, of: Parent::Batch(i), poses })
            })
            .collect()
    }
}

/// The tracking compensations of the samples, fits and retimings ([`super::compensate`]).
pub struct Compensate(pub super::compensate::CompensateSettings);

impl Expand for Compensate {
    fn stage(&self) -> Stage {
        Stage::Compensate
    }
    fn when(&self) -> When {
        When::Rejected
    }
    fn expand(&self, cx: &Context<'_>, batch: &[Candidate]) -> Vec<Derivation> {
        let world = super::compensate::empty_world(cx.scene);
        batch
            .par_iter()
            .enumerate()
            .filter(|(_, c)| (drawn(c) || c.stage() == Stage::Retime) && !cx.budget.spent())
            .filter_map(|(i, c)| {
                super::compensate::compensate(&c.poses, &world, cx.dt, &self.0)
                    .map(|poses| Derivation { stage: Stage::Compensate, of: Parent::Batch(i), poses })
            })
            .collect()
    }
}

/// The start splices of the samples and fits, with (where the splicer's settings have bends on)
/// their bend splices and those of their start splices, candidate by candidate; then the bend
/// splices of the retimings ([`super::splice`]: a retiming's push off where a box comes to rest
/// can tighten a bend). Splices are timed with the retiming's grid and limits, whether retiming is
/// on or not (`timing`).
pub struct Splice<'a> {
    pub splicer: &'a Splicer,
    pub timing: super::retime::RetimeSettings,
}

impl Expand for Splice<'_> {
    fn stage(&self) -> Stage {
        Stage::Splice
    }
    fn when(&self) -> When {
        When::Rejected
    }
    fn expand(&self, cx: &Context<'_>, batch: &[Candidate]) -> Vec<Derivation> {
        let limits = limits(cx);
        let per: Vec<Vec<(usize, Spliced)>> = batch
            .par_iter()
            .enumerate()
            .map(|(i, c)| {
                if cx.budget.spent() {
                    Vec::new()
                } else if drawn(c) {
                    self.splicer.splices(&c.poses, cx.t0, cx.obstacles, cx.vehicle, &limits, &self.timing).into_iter().map(|s| (i, s)).collect()
                } else if c.stage() == Stage::Retime {
                    self.splicer
                        .bend_splice(&c.poses, cx.t0, cx.obstacles, cx.vehicle, &limits, &self.timing)
                        .map(|poses| vec![(i, Spliced { bend: true, of_start: None, poses })])
                        .unwrap_or_default()
                } else {
                    Vec::new()
                }
            })
            .collect();
        // The samples' and fits' splices first, in the batch's order, then the retimings' bends.
        let (retimed, own): (Vec<_>, Vec<_>) = per.into_iter().flatten().partition(|(i, _)| batch[*i].stage() == Stage::Retime);
        let mut out: Vec<Derivation> = Vec::with_capacity(own.len() + retimed.len());
        // Where each start splice of the current candidate went in `out`.
        let mut starts: Vec<usize> = Vec::new();
        let mut current = None;
        for (i, s) in own.into_iter().chain(retimed) {
            if current != Some(i) {
                current = Some(i);
                starts.clear();
            }
            let of = match s.of_start.and_then(|k| starts.get(k).copied()) {
                Some(j) => Parent::New(j),
                None => Parent::Batch(i),
            };
            if !s.bend {
                starts.push(out.len());
            }
            out.push(Derivation { stage: if s.bend { Stage::Bend } else { Stage::Splice }, of, poses: s.poses });
        }
        out
    }
}

/// The tracking check: the car's pure pursuit drives the candidate in the simulated car, clean and
/// under localization noise ([`super::safety_filter::TrackingCheck`]).
pub struct Tracking(pub super::safety_filter::TrackingCheck);

impl Verify for Tracking {
    fn stage(&self) -> Stage {
        Stage::Tracking
    }
    fn verify(&self, cx: &Context<'_>, poses: &[Pose], route: bool) -> Result<(), String> {
        // The route's candidates keep the margin in the noisy runs too (`TrackingCheck::noisy_margin`).
        let check = super::safety_filter::TrackingCheck { noisy_margin: self.0.noisy_margin || route, ..self.0 };
        check.run(cx.scene, cx.t0, poses, cx.dt)
    }
}

/// The ordered stage lists of one request.
pub struct Stages<'a> {
    pub refine: Vec<Box<dyn Refine + 'a>>,
    pub expand: Vec<Box<dyn Expand + 'a>>,
    pub verify: Option<Box<dyn Verify + 'a>>,
}

impl<'a> Stages<'a> {
    /// The lists `settings` switch on. Without the filter (RSTP-NSF) the first candidate is taken
    /// as sampled and refined: nothing is added to a batch and nothing verified. `splicer`: the
    /// start splicer of the scene, where splicing is on and Hybrid A* could be set up there.
    pub fn build(settings: &PlanSettings, filter: &SafetyFilterSettings, splicer: Option<&'a Splicer>) -> Self {
        let mut refine: Vec<Box<dyn Refine + 'a>> = Vec::new();
        if settings.smoothing > 0 {
            refine.push(Box::new(Smoothing(settings.smoothing)));
        }
        if settings.repair.iterations > 0 {
            refine.push(Box::new(Repair(settings.repair)));
        }
        if settings.settle > 0.0 {
            refine.push(Box::new(Settle(settings.settle)));
        }
        let mut expand: Vec<Box<dyn Expand + 'a>> = Vec::new();
        let mut verify: Option<Box<dyn Verify + 'a>> = None;
        if filter.enabled {
            if settings.fit.enabled {
                expand.push(Box::new(Fit(settings.fit)));
            }
            if settings.retime.enabled {
                expand.push(Box::new(Retime(settings.retime)));
            }
            if settings.compensate.enabled {
                expand.push(Box::new(Compensate(settings.compensate)));
            }
            if let Some(splicer) = splicer.filter(|_| settings.splice.enabled) {
                let timing = super::retime::RetimeSettings { enabled: true, ..settings.retime };
                expand.push(Box::new(Splice { splicer, timing }));
            }
            verify = filter.tracking().map(|check| Box::new(Tracking(check)) as Box<dyn Verify + 'a>);
        }
        Self { refine, expand, verify }
    }

    /// Every stage's name, in order (for logs and the report).
    pub fn names(&self) -> Vec<&'static str> {
        let mut v: Vec<&'static str> = vec![Stage::Sample.name()];
        v.extend(self.refine.iter().map(|s| s.stage().name()));
        v.extend(self.expand.iter().filter(|s| s.when() == When::EveryBatch).map(|s| s.stage().name()));
        v.push(Stage::Filter.name());
        v.extend(self.verify.iter().map(|s| s.stage().name()));
        v.extend(self.expand.iter().filter(|s| s.when() == When::Rejected).map(|s| s.stage().name()));
        v
    }
}
