//! Candidate smoothing (ours, not in the paper): a light low-pass over each sampled candidate
//! before the safety filter sees it.
//!
//! The under-trained models' samples carry a few centimetres of pose-to-pose jitter on top of a
//! good route: the heading channel jumps by more than the yaw-increment bound in single steps
//! and the positions zig-zag, so the filter rejected most candidates whose route was fine (on 48
//! D_A starts x 8 raw samples: 20 % pass the yaw check). `passes` rounds of the binomial kernel
//! `[1/4, 1/2, 1/4]` over the interior states (x, y and the heading as (cos, sin), renormalised)
//! remove that jitter: an alternating zig-zag vanishes in one pass, a straight line at constant
//! spacing and any linear motion are left exactly as they are, and the inpainted start and goal
//! (the first and last state) never move. Measured (2026-12-15, commit cf64ace, the early models
//! of that day): 8 passes raise the raw samples' yaw-check pass from 20 % to 66 %, and the
//! planner's F.Rate on 100 D_A starts (SS, filter with the tracking check, `rstp-server eval
//! --planner rstp --tracker pure-pursuit --seed 0`, with and without smoothing) falls from 78 % to
//! **37 %**, with no tracked collision. More passes pull the route into the inside of the curves
//! and the filter starts to reject it at the walls, hence 8 (the sweep over the passes:
//! `docs/results-history.md`, "From the module docs").
//!
//! Nothing is taken on trust: the filter evaluates, and the car receives, the smoothed candidate,
//! so every check (clearance against the map and the boxes, speed, yaw increments, the tracking
//! check) is made on what is driven. `passes = 0` is the paper's pipeline.

use rstp_proto::Pose;

/// Default smoothing passes of the planner ([`crate::pipeline::plan::PlanSettings::smoothing`]).
pub const DEFAULT_PASSES: usize = 8;

/// `poses` after `passes` rounds of `[1/4, 1/2, 1/4]` over the interior states (see the module
/// docs). The first and last pose are returned unchanged; fewer than 3 poses are returned as they
/// are. Headings are averaged as unit vectors, so a heading crossing ±pi is no jump.
pub fn smooth(poses: &[Pose], passes: usize) -> Vec<Pose> {
    let n = poses.len();
    if passes == 0 || n < 3 {
        return poses.to_vec();
    }
    let mut cur: Vec<[f64; 4]> = poses.iter().map(|p| [p.x, p.y, p.yaw.cos(), p.yaw.sin()]).collect();
    let mut next = cur.clone();
    for _ in 0..passes {
        for j in 1..n - 1 {
            for c in 0..4 {
                next[j][c] = 0.25 * cur[j - 1][c] + 0.5 * cur[j][c] + 0.25 * cur[j + 1][c];
            }
        }
        std::mem::swap(&mut cur, &mut next);
    }
    let mut out = Vec::with_capacity(n);
    out.push(poses[0]);
    for (j, s) in cur.iter().enumerate().take(n - 1).skip(1) {
        // Opposite headings averaging to (0, 0) cannot come from a sampled candidate's smooth
        // heading channel; keep the state's own heading then.
        let yaw = if s[2].hypot(s[3]) > 1e-9 { s[3].atan2(s[2]) } else { poses[j].yaw };
        out.push(Pose::new(s[0], s[1], yaw));
    }
    out.push(poses[n - 1]);
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use rstp_proto::pose::wrap_angle;

    #[test]
    fn endpoints_and_linear_motion_are_kept_and_a_zig_zag_vanishes() {
        // Linear motion (constant velocity, constant heading) is a fixed point.
        let line: Vec<Pose> = (0..20).map(|j| Pose::new(0.3 + 0.05 * j as f64, -1.0 + 0.02 * j as f64, 0.38)).collect();
        for (a, b) in smooth(&line, 4).iter().zip(&line) {
            assert!((a.x - b.x).abs() < 1e-12 && (a.y - b.y).abs() < 1e-12 && wrap_angle(a.yaw - b.yaw).abs() < 1e-12);
        }
        // A +-1 cm zig-zag across a straight line, with +-0.2 rad heading flips: gone in one pass
        // (interior states: the kernel maps (-1)^j to 0).
        let zig: Vec<Pose> = (0..11)
            .map(|j| {
                let s = if j % 2 == 0 { 1.0 } else { -1.0 };
                Pose::new(0.05 * j as f64, 0.01 * s, 0.2 * s)
            })
            .collect();
        let sm = smooth(&zig, 1);
        assert_eq!((sm[0], sm[10]), (zig[0], zig[10]), "the inpainted start and goal never move");
        for p in &sm[2..9] {
            assert!(p.y.abs() < 1e-12 && p.yaw.abs() < 1e-12, "{p:?}");
        }
        assert!(sm.windows(2).all(|w| w[1].x > w[0].x), "the route goes on forwards");
        assert_eq!(smooth(&zig, 0), zig);
        assert_eq!(smooth(&zig[..2], 3), zig[..2].to_vec());
    }

    #[test]
    fn headings_are_averaged_as_directions() {
        // Driving west (heading +-pi): the heading channel flips between 3.1 and -3.1 rad, i.e.
        // +-0.04 rad about pi; averaging the angles as numbers would give about 0 (due east).
        let west: Vec<Pose> = (0..9).map(|j| Pose::new(-0.05 * j as f64, 0.0, if j % 2 == 0 { 3.1 } else { -3.1 })).collect();
        for p in &smooth(&west, 2)[1..8] {
            assert!(wrap_angle(p.yaw - std::f64::consts::PI).abs() < 0.05, "{p:?}");
        }
    }

    #[test]
    fn agrees_with_the_matrix_form() {
        // Reference: one pass is x' = A x with A tridiagonal (1/4, 1/2, 1/4) on the interior rows
        // and identity rows at both ends; `passes` passes are A^passes x.
        let n = 7;
        let mut a = vec![vec![0.0; n]; n];
        a[0][0] = 1.0;
        a[n - 1][n - 1] = 1.0;
        for j in 1..n - 1 {
            (a[j][j - 1], a[j][j], a[j][j + 1]) = (0.25, 0.5, 0.25);
        }
        let xs = [0.0, 0.3, -0.2, 0.9, 0.4, 1.1, 2.0];
        let mut expect = xs.to_vec();
        for _ in 0..3 {
            expect = (0..n).map(|i| (0..n).map(|k| a[i][k] * expect[k]).sum()).collect();
        }
        let poses: Vec<Pose> = xs.iter().map(|&x| Pose::new(x, 2.0 * x, 0.1)).collect();
        for (p, e) in smooth(&poses, 3).iter().zip(expect.iter()) {
            assert!((p.x - e).abs() < 1e-12 && (p.y - 2.0 * e).abs() < 1e-12);
        }
    }
}
