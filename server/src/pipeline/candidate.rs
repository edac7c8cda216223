//! A candidate trajectory with its origin, and the trace of one request: every batch the pipeline
//! drew, what the safety filter made of each candidate, and which the tracking check was asked
//! about. `rstp-server plan --explain` ([`super::explain`]) renders the trace; the golden test and
//! the evaluation read the chosen candidate's origin from it.

use rstp_proto::Pose;
use serde::Serialize;

use super::safety_filter::BatchVerdict;

/// The stages of the pipeline, in the order a request meets them (docs/pipeline.md).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Stage {
    /// The DDIM sampler over the composed models (the clearance guidance and slip reduction of
    /// its x0 predictions included).
    Sample,
    Smoothing,
    Repair,
    Settle,
    /// The kinematic fit, added beside each sample.
    Fit,
    /// The safety filter's cost terms and decision (Algorithm 1).
    Filter,
    /// The tracking check of the filter's choice.
    Tracking,
    Retime,
    /// The tracking compensation of a candidate: moved against the car's tracking error
    /// ([`super::compensate`]).
    Compensate,
    /// The start splice (a Hybrid A* start manoeuvre joined onto a candidate).
    Splice,
    /// The bend splice (a gentler manoeuvre in place of a bend the car cannot make).
    Bend,
    Escape,
    Wait,
    /// The trajectory the car drives, offered with its request (a replan's warm start).
    Previous,
    /// A sample warm-started from a Hybrid A* route around the standing boxes
    /// ([`super::route`]).
    Route,
}

impl Stage {
    /// The name used in switches, timings and reports.
    pub fn name(self) -> &'static str {
        match self {
            Stage::Sample => "sample",
            Stage::Smoothing => "smoothing",
            Stage::Repair => "repair",
            Stage::Settle => "settle",
            Stage::Fit => "fit",
            Stage::Filter => "filter",
            Stage::Tracking => "tracking",
            Stage::Retime => "retime",
            Stage::Compensate => "compensate",
            Stage::Splice => "splice",
            Stage::Bend => "bend",
            Stage::Escape => "escape",
            Stage::Wait => "wait",
            Stage::Previous => "previous",
            Stage::Route => "route",
        }
    }
}

/// Where a candidate came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Origin {
    /// Drawn by the sampler (and refined).
    Sample,
    /// Made by `stage` from candidate `of` of the same batch (an earlier index).
    Derived { stage: Stage, of: usize },
    /// The trajectory the car drives, from the request (`PlanSettings::previous`).
    Previous,
    /// Drawn by the sampler warm-started from a route guide ([`super::route`]), and refined.
    Route,
}

/// One candidate: poses every `dt` from the request's start, and its origin.
#[derive(Debug, Clone, PartialEq)]
pub struct Candidate {
    pub poses: Vec<Pose>,
    pub origin: Origin,
}

impl Candidate {
    pub fn sample(poses: Vec<Pose>) -> Self {
        Self { poses, origin: Origin::Sample }
    }

    /// The stage that made it (`Sample` for a sample).
    pub fn stage(&self) -> Stage {
        match self.origin {
            Origin::Sample => Stage::Sample,
            Origin::Previous => Stage::Previous,
            Origin::Route => Stage::Route,
            Origin::Derived { stage, .. } => stage,
        }
    }
}

/// The lineage of candidate `index` of `batch` in the report's terms: the sample whose kinematic
/// fit it is or descends from, the candidate whose retiming it is, and the candidate whose splice
/// (start or bend) it is. A bend splice of a start splice or of a retiming names the candidate
/// those were made from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Lineage {
    pub fit_of: Option<usize>,
    pub retime_of: Option<usize>,
    pub splice_of: Option<usize>,
    /// It is or descends from a sample of the route warm start ([`Origin::Route`]).
    pub route: bool,
    /// It is the tracking compensation of its candidate ([`Stage::Compensate`]), whose lineage the
    /// other fields give.
    pub compensated: bool,
}

pub fn lineage(batch: &[Candidate], index: usize) -> Lineage {
    // A compensation names its candidate, with an earlier index, and keeps its lineage.
    if let Some(Origin::Derived { stage: Stage::Compensate, of }) = batch.get(index).map(|c| c.origin) {
        if of < index {
            return Lineage { compensated: true, ..lineage(batch, of) };
        }
    }
    let origin = |i: usize| batch.get(i).map_or(Origin::Sample, |c| c.origin);
    let fit_of = |i: usize| -> Option<usize> {
        // A fit names its sample; a retiming or splice keeps its candidate's.
        let mut i = i;
        loop {
            match origin(i) {
                Origin::Sample | Origin::Previous | Origin::Route => return None,
                Origin::Derived { stage: Stage::Fit, of } => return Some(of),
                Origin::Derived { of, .. } => i = of,
            }
        }
    };
    let route = {
        let mut i = index;
        loop {
            match origin(i) {
                Origin::Route => break true,
                Origin::Sample | Origin::Previous => break false,
                // A parent always has an earlier index.
                Origin::Derived { of, .. } if of < i => i = of,
                Origin::Derived { .. } => break false,
            }
        }
    };
    let mut l = match origin(index) {
        Origin::Sample | Origin::Previous | Origin::Route => Lineage::default(),
        Origin::Derived { stage: Stage::Fit, of } => Lineage { fit_of: Some(of), ..Lineage::default() },
        Origin::Derived { stage: Stage::Retime, of } => Lineage { fit_of: fit_of(of), retime_of: Some(of), ..Lineage::default() },
        Origin::Derived { stage: Stage::Bend, of } => {
            let base = match origin(of) {
                Origin::Derived { stage: Stage::Splice | Stage::Retime, of: base } => base,
                _ => of,
            };
            Lineage { fit_of: fit_of(base), splice_of: Some(base), ..Lineage::default() }
        }
        Origin::Derived { of, .. } => Lineage { fit_of: fit_of(of), splice_of: Some(of), ..Lineage::default() },
    };
    l.route = route;
    l
}

/// One batch of a request as the pipeline left it.
#[derive(Debug, Clone, PartialEq)]
pub struct BatchTrace {
    /// Every candidate: the samples, their fits, then (for a batch without an acceptable candidate)
    /// the retimings and splices.
    pub candidates: Vec<Candidate>,
    /// The safety filter's last verdict on the batch: its cost terms for every candidate (empty
    /// with the filter off) and the tracking check's verdicts (`checks`, where it has one).
    pub verdict: BatchVerdict,
    /// When the batch's candidates start (s after the request's `t0`): where an escape reaches
    /// its refuge or a wait ends, for the batches drawn from there; 0 for the others.
    pub start_s: f64,
}

#[cfg(test)]
mod tests {
    use super::*;

    fn derived(stage: Stage, of: usize) -> Candidate {
        Candidate { poses: Vec::new(), origin: Origin::Derived { stage, of } }
    }

    #[test]
    fn a_compensation_keeps_the_lineage_of_its_candidate() {
        let batch = vec![
            Candidate { poses: Vec::new(), origin: Origin::Route },
            derived(Stage::Fit, 0),
            derived(Stage::Retime, 1),
            derived(Stage::Compensate, 2),
            derived(Stage::Compensate, 0),
        ];
        let retimed = lineage(&batch, 2);
        assert_eq!(lineage(&batch, 3), Lineage { compensated: true, ..retimed });
        assert_eq!((retimed.fit_of, retimed.retime_of, retimed.route, retimed.compensated), (Some(0), Some(1), true, false));
        assert_eq!(lineage(&batch, 4), Lineage { route: true, compensated: true, ..Lineage::default() });
    }
}
