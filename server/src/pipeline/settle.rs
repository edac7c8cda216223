//! Goal settling (ours, not in the paper): the end of each candidate, where it hovers around the
//! goal, is replaced by one straight, monotone creep onto the goal before the safety filter sees it.
//!
//! The horizon is fixed (128 states, 12.7 s), so a candidate that reaches the goal early spends its
//! remaining states on the goal, as the demonstrations do (they are padded with the goal state). The
//! models reproduce that tail with millimetre-to-centimetre jitter: the positions wander a few
//! centimetres around the goal, sideways as often as along the heading, with the velocity's sign
//! flipping. A car cannot move sideways; pure pursuit drives that jitter as a string of tiny forward
//! and reverse segments, steering hard towards look-ahead points beside it, and the car turns on
//! the spot while it creeps. The open-loop tracking showed the effect (2026-12-18, commit 917c1f3;
//! `rstp-server eval --tracker pure-pursuit`, 100 D_A starts): 33 of the 43 tracked plans that
//! missed the goal stopped 1.4 cm (median) from it but 22-40 deg off its heading; the plans' own
//! headings on that tail are the goal's within a degree.
//!
//! The settling: let `k` be the first state from which every later state lies within `radius` of
//! the goal position (the last state, inpainted). States `k + 1 .. n - 1` are replaced by the
//! straight line from state `k` to the goal, with the smoothstep `3 u^2 - 2 u^3` of the time
//! fraction `u` as the progress (at rest at both ends) and the heading turned from state `k`'s to
//! the goal's by the same fraction (as unit vectors). So the tail is a single segment that pure
//! pursuit drives without a gear change, and the car is at rest within `radius` of the goal when it
//! gets there. States before `k`, the start and the goal never move; a candidate that is not within
//! `radius` of the goal before its last state is returned unchanged.
//!
//! **Measured** (2026-12-18, commit 0eaa2fc; `rstp-server eval --planner rstp --tracker
//! pure-pursuit --seed 0`, no settling against the 0.1 m radius, the shipped models of that day,
//! every other setting the default; "arrived" = the tracked run ends within 0.15 m and 20 deg of
//! the goal): SS, 100 D_A starts (`--limit 100`), 94 tracked plans: 51 -> **80** arrive, and the
//! plans' gear changes fall from a median of 5 (mean 6.1) to 1 (mean 1.0); CS_1 / CS_2, all 79 D_C
//! starts: 38 -> 40 of 47 and 43 -> 45 of 54 tracked plans arrive. The F.Rate and the C.Rate are
//! the same with and without, and no tracked run collides. The other radii and the misses left:
//! `docs/results-history.md` ("From the module docs").
//!
//! Nothing is taken on trust: the filter evaluates, and the car receives, the settled candidate, so
//! every check (clearance, speed, yaw increments, the tracking check) is made on what is driven.
//! `radius = 0` is the paper's pipeline.

use rstp_proto::Pose;

/// Default settling radius (m) of the planner ([`crate::pipeline::plan::PlanSettings::settle`]): pure
/// pursuit's goal tolerance (`PurePursuitConfig::goal_tolerance`, 0.1 m), the region in which the
/// car counts as arrived once at rest, so no hovering inside it is driven (measured: module docs).
pub const DEFAULT_RADIUS: f64 = 0.1;

/// The index `k` of the first state from which every state up to the last lies within `radius` of
/// the last state's position, or `None` when only the last state does (or `radius <= 0`, or fewer
/// than 3 states).
pub fn settle_index(poses: &[Pose], radius: f64) -> Option<usize> {
    let n = poses.len();
    if n < 3 || radius.is_nan() || radius <= 0.0 {
        return None;
    }
    let g = poses[n - 1];
    let mut k = n - 1;
    while k > 0 {
        let p = poses[k - 1];
        if (p.x - g.x).hypot(p.y - g.y) > radius {
            break;
        }
        k -= 1;
    }
    (k < n - 2).then_some(k)
}

/// `poses` with the tail from [`settle_index`] on replaced by a monotone creep onto the last state
/// (see the module docs). Returned unchanged when there is no such tail.
pub fn settle(poses: &[Pose], radius: f64) -> Vec<Pose> {
    let mut out = poses.to_vec();
    let Some(k) = settle_index(poses, radius) else {
        return out;
    };
    let n = poses.len();
    let (a, g) = (poses[k], poses[n - 1]);
    let steps = (n - 1 - k) as f64;
    let (ca, sa, cg, sg) = (a.yaw.cos(), a.yaw.sin(), g.yaw.cos(), g.yaw.sin());
    for (j, p) in out.iter_mut().enumerate().take(n - 1).skip(k + 1) {
        let u = (j - k) as f64 / steps;
        let w = u * u * (3.0 - 2.0 * u);
        let (c, s) = (ca + w * (cg - ca), sa + w * (sg - sa));
        // Opposite headings at both ends cannot come from a candidate whose tail lies within a few
        // centimetres of the goal; keep the start heading then rather than divide by zero.
        let yaw = if c.hypot(s) > 1e-9 { s.atan2(c) } else { a.yaw };
        *p = Pose::new(a.x + w * (g.x - a.x), a.y + w * (g.y - a.y), yaw);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use rstp_proto::pose::wrap_angle;

    /// A route along +x that reaches the goal at state 20 and then hovers around it with a
    /// +-2 cm sideways zig-zag until the last state, which is the goal.
    fn hovering() -> Vec<Pose> {
        let goal = Pose::new(1.0, 0.5, 0.1);
        let mut p: Vec<Pose> = (0..20).map(|j| Pose::new(1.0 - 0.05 * (20 - j) as f64, 0.5, 0.1)).collect();
        for j in 20..39 {
            let s = if j % 2 == 0 { 1.0 } else { -1.0 };
            p.push(Pose::new(1.0 + 0.005 * s, 0.5 + 0.02 * s, 0.1 + 0.01 * s));
        }
        p.push(goal);
        p
    }

    #[test]
    fn the_hovering_tail_becomes_one_monotone_creep_onto_the_goal() {
        let p = hovering();
        let n = p.len();
        // State 19 is 5 cm before the goal: within the radius, and everything after it too.
        assert_eq!(settle_index(&p, 0.051), Some(19));
        assert_eq!(settle_index(&p, 0.03), Some(20), "the route state 19 is outside 3 cm");
        let s = settle(&p, 0.051);
        assert_eq!(s.len(), n);
        assert_eq!(&s[..20], &p[..20], "states up to k never move");
        assert_eq!(s[n - 1], p[n - 1], "the goal never moves");
        // Monotone along x towards the goal, on the straight line y = 0.5, never sideways.
        for w in s[19..].windows(2) {
            assert!(w[1].x >= w[0].x - 1e-12, "{w:?}");
            assert!((w[1].y - 0.5).abs() < 1e-12);
            assert!(wrap_angle(w[1].yaw - 0.1).abs() < 1e-12);
        }
        // At rest at both ends of the creep (smoothstep): the first and last steps are the smallest.
        let d: Vec<f64> = s[19..].windows(2).map(|w| w[1].x - w[0].x).collect();
        let mid = d[d.len() / 2];
        assert!(d[0] < 0.1 * mid && d[d.len() - 1] < 0.1 * mid, "{d:?}");
    }

    #[test]
    fn candidates_without_a_tail_at_the_goal_are_left_alone() {
        // A route that only reaches the goal with its last state.
        let line: Vec<Pose> = (0..30).map(|j| Pose::new(0.1 * j as f64, 0.0, 0.0)).collect();
        assert_eq!(settle_index(&line, 0.05), None);
        assert_eq!(settle(&line, 0.05), line);
        // Radius 0: off.
        let p = hovering();
        assert_eq!(settle(&p, 0.0), p);
        // A candidate that comes within the radius and leaves again settles only from its final
        // arrival on.
        let mut away = hovering();
        away[30] = Pose::new(0.8, 0.5, 0.1);
        assert_eq!(settle_index(&away, 0.051), Some(31));
        let s = settle(&away, 0.051);
        assert_eq!(&s[..32], &away[..32]);
        // Short inputs are returned as they are.
        assert_eq!(settle(&p[..2], 0.05), p[..2].to_vec());
    }

    #[test]
    fn headings_turn_smoothly_from_the_arrival_to_the_goal_heading() {
        let mut p = hovering();
        let n = p.len();
        p[19].yaw = 0.3; // arrives 0.2 rad off the goal heading
        let s = settle(&p, 0.051);
        let yaws: Vec<f64> = s[19..].iter().map(|q| q.yaw).collect();
        assert!((yaws[0] - 0.3).abs() < 1e-12 && (yaws[yaws.len() - 1] - 0.1).abs() < 1e-12);
        for w in yaws.windows(2) {
            assert!(w[1] <= w[0] + 1e-12, "monotone turn: {yaws:?}");
            // 0.2 rad over 20 steps with smoothstep: at most 1.5 x the mean step (plus the
            // unit-vector interpolation's 1/cos(0.1) at the middle).
            assert!(w[0] - w[1] <= 1.6 * 0.2 / (n - 1 - 19) as f64, "{yaws:?}");
        }
    }
}
