//! Waiting at the start (ours, not in the paper): where every batch drawn from the start was
//! rejected and no moving box reaches the car standing there, the car stands and plans from the
//! same pose a little later, once the boxes have moved on.
//!
//! **Why.** A planning request is answered for the scene at its time `t0`: the DyM terms are
//! conditioned on where the boxes are and go from then on. Where a box is about to cross the
//! car's way (it drives through the gap the car has to take, or comes towards it down a corridor),
//! the candidates that go at the demonstrations' pace meet it, and their retimings and splices do
//! not help where the same candidates also touch the map. A driver would wait until the box has
//! gone by. The car standing at the start is safe as long as no box reaches it
//! ([`crate::pipeline::escape::standing_threat`]); where one does, the escape ([`crate::pipeline::escape`]) drives to a
//! refuge instead.
//!
//! **Use.** The planner (`plan::RstpPlanner::plan`, `PlanSettings::wait`) tries it where the scene
//! has moving boxes, none reaches the standing car within the plan's horizon, and all N_retry
//! batches drawn from the start were rejected. For each wait `w` of [`WaitSettings::waits_s`] in
//! turn it plans again from the start at scene time `t0 + w` with at most
//! [`WaitSettings::batches`] batches, each with fresh noise (the seeds after those already drawn).
//! The trajectory is the car standing at the start for `w` followed by that plan,
//! and the whole of it must pass the safety filter's tracking check (the car's pure pursuit from
//! the start, against the map and the moving boxes at their times), or the next wait is tried; after
//! the last one the car stops. In a deployment the server replans every cycle anyway; the wait
//! makes the planner's answer a plan the car can follow (stand, then go) instead of a stop. A wait
//! that would begin after the last box has come to rest is not tried ([`steps`]): nothing changes
//! by then, and a parked box never moves.
//!
//! **Measured** (2026-12-21, commit f7e31e7; `rstp-server eval --planner rstp --tracker
//! pure-pursuit --seed 0`, shipped models, all 79 starts, against `--wait off`): CS_3 on D_C3 3 ->
//! **1** failure. Where the box term is strong the wait is what helps, more than the same number
//! of extra batches drawn at t0: CS_1 at `--weights 1,2.5` 13 -> **5** failures with the wait, 9
//! with `--wait off --batches 11`. Table III (`scripts/results.sh --learned-only`, commit 0ba9c17,
//! against the run of commit 8b65b8d) is unchanged at the paper's best weights (the failures left
//! there are starts a box reaches: the escape's) and lower in most other rows. The starts and rows:
//! `docs/results-history.md` ("From the module docs").

/// Settings of the waits at the start.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct WaitSettings {
    /// Off: a start whose batches were all rejected stops (`--wait off`).
    pub enabled: bool,
    /// The waits tried in turn (s), each rounded to a whole number of the models' steps. Default
    /// 1.5, 3 and 6 s: about how long a box at 0.3 m/s takes to drive past a car, twice that, and
    /// the time the composed scenes' boxes take to come to rest.
    pub waits_s: [f64; 3],
    /// Batches drawn at most after each wait. Default 2.
    pub batches: usize,
}

impl Default for WaitSettings {
    fn default() -> Self {
        Self { enabled: true, waits_s: [1.5, 3.0, 6.0], batches: 2 }
    }
}

impl WaitSettings {
    /// The defaults, on or off.
    pub fn switched(on: bool) -> Self {
        Self { enabled: on, ..Self::default() }
    }

    /// Every field in range: waits finite, > 0 and increasing; at least one batch.
    pub fn validate(&self) -> Result<(), String> {
        if !self.waits_s.iter().all(|w| w.is_finite() && *w > 0.0) || self.waits_s.windows(2).any(|w| w[1] <= w[0]) {
            return Err(format!("wait: the waits must be finite, > 0 s and increasing, got {:?}", self.waits_s));
        }
        if self.batches == 0 {
            return Err("wait: at least one batch per wait".into());
        }
        Ok(())
    }
}

/// When the last of `boxes` that moves comes to rest (scene time, s; `-inf` where none moves, a
/// parked box included); `None` where one never does.
pub fn scene_rests_at(boxes: &[rstp_proto::MovingBox]) -> Option<f64> {
    let moving = boxes.iter().filter(|b| b.speed != 0.0 && b.t_end > b.t_start);
    let t = moving.map(|b| b.t_end).fold(f64::NEG_INFINITY, f64::max);
    (t < f64::INFINITY).then_some(t)
}

/// The waits worth trying at scene time `t0`, in the models' steps `dt`: each of `waits_s`
/// rounded to the nearest step (at least one), but none that starts after the scene has stopped
/// changing. `last_move`: when the last box comes to rest ([`scene_rests_at`]); a wait
/// that would end after it ends then instead (the first step at or after it), and the waits
/// after that one are dropped (nothing moves any more, so waiting longer changes nothing).
pub fn steps(waits_s: &[f64], t0: f64, dt: f64, last_move: Option<f64>) -> Vec<usize> {
    let rest = last_move.map(|t| ((t - t0) / dt - 1e-9).ceil().max(0.0) as usize);
    let mut out: Vec<usize> = Vec::new();
    for &w in waits_s {
        let mut k = ((w / dt).round() as usize).max(1);
        if let Some(r) = rest {
            if out.last().is_some_and(|&prev| prev >= r) || r == 0 {
                break;
            }
            k = k.min(r);
        }
        if out.last().is_none_or(|&prev| k > prev) {
            out.push(k);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_waits_end_once_the_boxes_have_come_to_rest() {
        let waits = [1.5, 3.0, 6.0];
        // Boxes that move until 12 s (or forever): every wait, in steps of 0.1 s.
        assert_eq!(steps(&waits, 0.0, 0.1, Some(12.0)), vec![15, 30, 60]);
        assert_eq!(steps(&waits, 0.0, 0.1, None), vec![15, 30, 60]);
        // The last box rests at 4 s: the 3 s wait, then one until 4 s, and no longer one.
        assert_eq!(steps(&waits, 0.0, 0.1, Some(4.0)), vec![15, 30, 40]);
        // At t0 = 3.2 the rest is 0.8 s away: one wait, until then.
        assert_eq!(steps(&waits, 3.2, 0.1, Some(4.0)), vec![8]);
        // Everything is at rest already (a parked box): waiting changes nothing.
        assert!(steps(&waits, 5.0, 0.1, Some(4.0)).is_empty());
        assert!(steps(&waits, 4.0, 0.1, Some(4.0)).is_empty());
        assert!(steps(&waits, 0.0, 0.1, Some(f64::NEG_INFINITY)).is_empty());
        // Waits shorter than a step are one step.
        assert_eq!(steps(&[0.01, 0.02, 0.3], 0.0, 0.1, None), vec![1, 3]);
    }

    #[test]
    fn the_scene_rests_when_its_last_moving_box_stops() {
        let b = |speed: f64, t_start: f64, t_end: f64| rstp_proto::MovingBox { length: 0.6, width: 0.4, x: 0.0, y: 0.0, yaw: 0.0, speed, t_start, t_end };
        assert_eq!(scene_rests_at(&[b(0.3, 0.0, 4.0), b(0.35, 2.0, 6.0)]), Some(6.0));
        // A parked box (no speed, or no time to move) never changes the scene.
        assert_eq!(scene_rests_at(&[b(0.3, 0.0, 4.0), b(0.0, 0.0, 100.0), b(0.3, 5.0, 5.0)]), Some(4.0));
        assert_eq!(scene_rests_at(&[b(0.0, 0.0, 100.0)]), Some(f64::NEG_INFINITY));
        assert_eq!(scene_rests_at(&[]), Some(f64::NEG_INFINITY));
        assert_eq!(scene_rests_at(&[b(0.3, 0.0, f64::INFINITY)]), None);
    }

    #[test]
    fn the_settings_refuse_bad_waits() {
        assert!(WaitSettings::default().validate().is_ok());
        for waits_s in [[1.0, f64::NAN, 3.0], [0.0, 1.0, 2.0], [1.0, 3.0, 2.0], [1.0, 1.0, 2.0]] {
            let err = WaitSettings { waits_s, ..WaitSettings::default() }.validate();
            assert!(err.as_ref().is_err_and(|e| e.contains("waits")), "{waits_s:?}: {err:?}");
        }
        assert!(WaitSettings { batches: 0, ..WaitSettings::default() }.validate().is_err());
    }
}
