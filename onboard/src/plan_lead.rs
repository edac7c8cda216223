//! Latency compensation of plan requests: how far ahead of its pose a request starts its plan.
//!
//! Planning takes time (a composed RSTP plan about 0.3-2 s on two CPU cores, Hybrid A* tens of
//! milliseconds), and the plan then travels back through the broker. A plan that starts at the
//! pose it was asked from arrives that much too late: the car has moved on (or, at rest, it
//! starts the plan late against the moving boxes the plan avoids). So each request names a
//! start a *lead* ahead (`start_stamp = stamp + lead`) from its measured pose; the server
//! predicts the boxes for that time, and a car at rest (waiting for its first plan, or after a
//! stop) waits for the start and drives the plan on schedule (`run`); a plan more than the plan
//! deadline after its start is stale. A moving car is already past the plan's first pose: it
//! drives a plan that replaces its trajectory from its arrival, where it is, as without a lead. Predicting the moving car's pose a lead ahead was tried: along the
//! driven trajectory it misses where the car really is after frequent plan switches (plans
//! start from rest, the car has momentum), and the plans then started up to 0.5 m off the car
//! and cut corners into the walls (4 collisions in 21 SS demo runs against 0 in 12 without).
//!
//! [`PlanLead::Auto`] sets the lead from the car's own measurements: a high quantile of the
//! recent round trips (request stamp to plan arrival, queueing at the server included) plus a
//! margin, so that most plans arrive before their start whatever the server's hardware.

use std::collections::VecDeque;

/// The lead of a request before any plan came back (s).
pub const INITIAL_LEAD_S: f64 = 0.3;
/// [`PlanLead::Auto`] never leads by more than this (s): a server slower than that is better met
/// by the plan deadline's stop than by plans for a far future.
pub const MAX_AUTO_LEAD_S: f64 = 2.0;
/// Round trips remembered.
pub const WINDOW: usize = 20;
/// Quantile of the remembered round trips that the lead covers.
pub const QUANTILE: f64 = 0.9;
/// Added to the quantile (s): the request's own way to the server and the tick it waits for.
pub const MARGIN_S: f64 = 0.05;

/// How a car chooses its requests' lead.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PlanLead {
    /// Always this many seconds (0: plans start at the pose's stamp, no compensation).
    Fixed(f64),
    /// From the measured round trips ([`LeadEstimator`]).
    Auto,
}

impl PlanLead {
    /// Parses `auto` or a lead in milliseconds (the `--plan-lead-ms` argument).
    pub fn parse_ms(s: &str) -> Result<Self, String> {
        if s.trim().eq_ignore_ascii_case("auto") {
            return Ok(PlanLead::Auto);
        }
        let ms: f64 = s.trim().parse().map_err(|_| format!("expected `auto` or milliseconds, got {s:?}"))?;
        let max_ms = rstp_proto::wire::MAX_PLAN_LEAD_S * 1e3;
        if !(ms.is_finite() && (0.0..=max_ms).contains(&ms)) {
            return Err(format!("the plan lead must be 0 to {max_ms} ms, got {ms}"));
        }
        Ok(PlanLead::Fixed(ms / 1e3))
    }
}

/// The recent round trips of one car's requests and the lead they call for.
#[derive(Debug, Clone, Default)]
pub struct LeadEstimator {
    round_trips: VecDeque<f64>,
}

impl LeadEstimator {
    /// Remembers one round trip (s: the request's stamp to the plan's arrival, car clock).
    /// Non-finite or negative values (a clock step) are ignored.
    pub fn record(&mut self, round_trip_s: f64) {
        if !(round_trip_s.is_finite() && round_trip_s >= 0.0) {
            return;
        }
        if self.round_trips.len() == WINDOW {
            self.round_trips.pop_front();
        }
        self.round_trips.push_back(round_trip_s);
    }

    /// The lead the next request takes under `mode` (s).
    pub fn lead(&self, mode: PlanLead) -> f64 {
        match mode {
            PlanLead::Fixed(s) => s,
            PlanLead::Auto if self.round_trips.is_empty() => INITIAL_LEAD_S,
            PlanLead::Auto => {
                let v: Vec<f64> = self.round_trips.iter().copied().collect();
                (rstp_proto::stats::quantile(&v, QUANTILE) + MARGIN_S).clamp(0.0, MAX_AUTO_LEAD_S)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn auto_lead_covers_most_recent_round_trips_and_forgets_old_ones() {
        let mut e = LeadEstimator::default();
        assert_eq!(e.lead(PlanLead::Auto), INITIAL_LEAD_S);
        assert_eq!(e.lead(PlanLead::Fixed(0.0)), 0.0);
        // Ten round trips 0.1 .. 1.0 s: the 90 % quantile is 0.9 s.
        for i in 1..=10 {
            e.record(i as f64 * 0.1);
        }
        assert!((e.lead(PlanLead::Auto) - (0.9 + MARGIN_S)).abs() < 1e-12);
        // A fast server afterwards: once the slow ones leave the window the lead shrinks.
        for _ in 0..WINDOW {
            e.record(0.04);
        }
        assert!((e.lead(PlanLead::Auto) - (0.04 + MARGIN_S)).abs() < 1e-12);
        // A very slow one is capped; garbage is ignored.
        for _ in 0..WINDOW {
            e.record(30.0);
        }
        e.record(f64::NAN);
        e.record(-1.0);
        assert_eq!(e.lead(PlanLead::Auto), MAX_AUTO_LEAD_S);
        assert_eq!(e.lead(PlanLead::Fixed(0.25)), 0.25);
    }

    #[test]
    fn the_lead_argument_is_auto_or_milliseconds_in_range() {
        assert_eq!(PlanLead::parse_ms("auto"), Ok(PlanLead::Auto));
        assert_eq!(PlanLead::parse_ms("250"), Ok(PlanLead::Fixed(0.25)));
        assert_eq!(PlanLead::parse_ms("0"), Ok(PlanLead::Fixed(0.0)));
        for bad in ["-1", "NaN", "soon", "9000"] {
            assert!(PlanLead::parse_ms(bad).is_err(), "{bad}");
        }
    }
}
