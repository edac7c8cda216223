//! Clearance repair (ours, not in the paper): push each candidate's states out of the obstacles'
//! reach before the safety filter sees it.
//!
//! The models' samples mostly follow a good route but graze a wall or the moving box in a few
//! states, and [`crate::pipeline::smoothing`] pulls routes a little into the inside of curves, towards the
//! walls. The filter rejects such a candidate outright (clearance 0). On CS_2's first 30 D_C starts
//! with the per-model rule at nu 0.8, 48 of 51 batch rejections were "the least-cost candidate
//! collides" (the diagnosis that led to the repair, 2026-12-17, commit 26613e3).
//!
//! The repair is an elastic-band step on the positions, in `iterations` rounds:
//! 1. for every interior state `j` (the inpainted start and goal never move), every obstacle piece
//!    within `margin` of the footprint at the state's time `t0 + j dt` (the static map's convex
//!    pieces, and the moving boxes where they are then: `Obstacles::contacts`) asks for a
//!    displacement `(margin - d) * (-n)`, where `d` is the signed distance and `n` the normal
//!    towards the piece; the state's request is the sum, capped at `max_step`;
//! 2. the requests are spread along the trajectory by `spread` passes of the binomial kernel
//!    `[1/4, 1/2, 1/4]` (with zero requests at both ends), so the neighbours move with a pushed
//!    state and the route bends smoothly around the obstacle instead of getting a kink;
//! 3. the positions move by `step` times the spread request; the headings stay as sampled.
//!
//! The rounds stop early when no state is within `margin` of anything; a candidate far from every
//! obstacle is returned unchanged, bit for bit. The displacements are a few centimetres spread
//! over several states, so the heading the sample gave each state still points along the route
//! within a few degrees, and the filter's yaw-increment check sees the sample's own headings.
//!
//! **Measured** (2026-12-17, commit 26613e3; `rstp-server eval --planner rstp --tracker
//! pure-pursuit`, no repair against 20 rounds, the models and settings of that day otherwise;
//! F.Rate, all failures are "stop" or start-pose refusals, C.Rate = F.Rate, no tracked collision):
//! all 1045 D_A starts 25.6 % -> **8.6 %**; CS_1, 79 D_C starts: 86.1 % -> **55.7 %**; CS_2:
//! 68.4 % -> **46.8 %**. Cost: 10-13 ms per batch of 8 x 128 on one core (`cargo bench -p
//! rstp-server --bench safety_filter -- repair`). Other rounds, margins and spreads, and a variant
//! that turned the headings too (worse): `docs/results-history.md` ("From the module docs").
//!
//! Nothing is taken on trust: the filter evaluates, and the car receives, the repaired candidate,
//! so every check (clearance against the map and the boxes, speed, yaw increments, the tracking
//! check) is made on what is driven. `iterations = 0` switches it off (the paper's pipeline, with
//! smoothing also off).

use rstp_proto::geometry::Obstacles;
use rstp_proto::{Pose, Vehicle};

/// Default [`RepairSettings::iterations`] of the planner.
pub const DEFAULT_ITERATIONS: usize = 20;

/// Settings of [`repair`]. [`RepairSettings::default`] is the planner's.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RepairSettings {
    /// Rounds (0: off). Default [`DEFAULT_ITERATIONS`].
    pub iterations: usize,
    /// Clearance the repair aims for (m). Default 0.06: three times the planner's tracking margin
    /// (`safety_filter::RSTP_TRACKING_MARGIN`), so the car's pure pursuit, which cuts corners by a
    /// few centimetres, keeps clear when it drives the repaired plan.
    pub margin: f64,
    /// Fraction of the spread request applied per round. Default 0.5.
    pub step: f64,
    /// Largest request of one state in one round (m). Default 0.05, so a state deep inside an
    /// obstacle is moved over several rounds rather than thrown across the corridor.
    pub max_step: f64,
    /// Binomial passes that spread the requests along the trajectory. Default 16 (a request moves
    /// its neighbours too, with weights of standard deviation about 2.8 states: the route bends
    /// over a car length or more rather than getting a kink).
    pub spread: usize,

}

impl Default for RepairSettings {
    fn default() -> Self {
        Self { iterations: DEFAULT_ITERATIONS, margin: 0.06, step: 0.5, max_step: 0.05, spread: 16 }
    }
}

impl RepairSettings {
    /// The settings with `iterations` rounds (0: off).
    pub fn with_iterations(iterations: usize) -> Self {
        Self { iterations, ..Self::default() }
    }
}

/// `poses` (state `j` at scene time `t0 + j dt`) with their states pushed out of the obstacles'
/// reach (see the module docs). Fewer than 3 poses, a non-finite pose or `iterations = 0` return
/// the poses unchanged.
pub fn repair(
    poses: &[Pose],
    t0: f64,
    dt: f64,
    obstacles: &Obstacles,
    vehicle: &Vehicle,
    settings: &RepairSettings,
) -> Vec<Pose> {
    let n = poses.len();
    let finite = poses.iter().all(Pose::is_finite);
    if settings.iterations == 0 || n < 3 || !finite || settings.margin.is_nan() || settings.margin <= 0.0 {
        return poses.to_vec();
    }
    let mut cur = poses.to_vec();
    let mut request = vec![[0.0f64; 2]; n];
    let mut spread = vec![[0.0f64; 2]; n];
    // Each state's own request (before the spreading) and whether it asks for a push; a state
    // that did not move in the last round asks for what it asked then (same pose, same time).
    let mut own = vec![([0.0f64; 2], false); n];
    let mut moved = vec![true; n];
    for _ in 0..settings.iterations {
        let mut any = false;
        for (j, r) in request.iter_mut().enumerate() {
            *r = [0.0, 0.0];
            if j == 0 || j == n - 1 {
                continue;
            }
            if moved[j] {
                let t = t0 + j as f64 * dt;
                let mut pushed = false;
                for c in obstacles.contacts(vehicle, &cur[j], t, settings.margin) {
                    let need = settings.margin - c.distance;
                    if need > 0.0 {
                        r[0] -= need * c.normal[0];
                        r[1] -= need * c.normal[1];
                        pushed = true;
                    }
                }
                let len = r[0].hypot(r[1]);
                if len > settings.max_step {
                    let s = settings.max_step / len;
                    *r = [r[0] * s, r[1] * s];
                }
                own[j] = (*r, pushed);
            } else {
                *r = own[j].0;
            }
            any |= own[j].1;
        }
        if !any {
            break;
        }
        spread_requests(&mut request, &mut spread, settings.spread);
        for j in 1..n - 1 {
            let (x, y) = (cur[j].x, cur[j].y);
            cur[j].x += settings.step * request[j][0];
            cur[j].y += settings.step * request[j][1];
            moved[j] = cur[j].x != x || cur[j].y != y;
        }
    }
    cur
}

/// `passes` passes of the binomial kernel `[1/4, 1/2, 1/4]` over `request` (zero at both ends, which
/// stay put), with `scratch` (same length) as the buffer: a state's request moves its neighbours
/// too, so the route bends over several states instead of getting a kink.
pub(crate) fn spread_requests(request: &mut Vec<[f64; 2]>, scratch: &mut Vec<[f64; 2]>, passes: usize) {
    let n = request.len();
    if n < 3 {
        return;
    }
    scratch.resize(n, [0.0, 0.0]);
    for _ in 0..passes {
        scratch[0] = [0.0, 0.0];
        scratch[n - 1] = [0.0, 0.0];
        for j in 1..n - 1 {
            for c in 0..2 {
                scratch[j][c] = 0.25 * request[j - 1][c] + 0.5 * request[j][c] + 0.25 * request[j + 1][c];
            }
        }
        std::mem::swap(request, scratch);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rstp_proto::geometry::StaticWorld;
    use rstp_proto::map::StaticMap;
    use rstp_proto::scene::MovingBox;

    fn car() -> Vehicle {
        Vehicle::f1tenth()
    }

    /// A wall whose lower face is the line y = y0, from x = -5 to 5.
    fn wall_above(y0: f64) -> StaticMap {
        StaticMap { polygons: vec![vec![[-5.0, y0], [5.0, y0], [5.0, y0 + 1.0], [-5.0, y0 + 1.0]]] }
    }

    /// 41 states along y = 0 heading +x at 0.05 m per step.
    fn straight() -> Vec<Pose> {
        (0..41).map(|j| Pose::new(-1.0 + 0.05 * j as f64, 0.0, 0.0)).collect()
    }

    fn min_clearance(obs: &Obstacles, poses: &[Pose], dt: f64) -> f64 {
        poses
            .iter()
            .enumerate()
            .map(|(j, p)| obs.clearance(&car(), p, j as f64 * dt, 1.0))
            .fold(f64::INFINITY, f64::min)
    }

    #[test]
    fn a_candidate_grazing_a_wall_is_pushed_clear_with_its_ends_kept() {
        let v = car();
        // The car's side is at y = w/2, the wall 7 cm above it; the route bulges 10 cm towards
        // it in the middle, 3 cm into the wall.
        let side = v.width / 2.0;
        let world = StaticWorld::new(&wall_above(side + 0.07)).unwrap();
        let obs = Obstacles::new(&world, &[]);
        let mut poses = straight();
        // y = 0.10 exp(-u^2), u = (j - 20) / 8, heading along the motion (dy/dx with dx = 0.05).
        for (j, p) in poses.iter_mut().enumerate() {
            let u = (j as f64 - 20.0) / 8.0;
            p.y = 0.10 * (-u * u).exp();
            p.yaw = (-2.0 * u * p.y / 8.0 / 0.05).atan();
        }
        let dt = 0.1;
        assert_eq!(min_clearance(&obs, &poses, dt), 0.0, "the candidate collides before the repair");
        let s = RepairSettings::default();
        let out = repair(&poses, 0.0, dt, &obs, &v, &s);
        assert_eq!((out[0], out[40]), (poses[0], poses[40]), "the inpainted start and goal never move");
        let after = min_clearance(&obs, &out, dt);
        assert!(after > 0.02, "repaired clearance {after}");
        // Every state moves only downwards (away from the wall), by less than the bulge plus the
        // margin, sideways not at all, and keeps its sampled heading.
        for (a, b) in out.iter().zip(&poses) {
            assert!(a.y <= b.y + 1e-12 && b.y - a.y < 0.10 + s.margin && (a.x - b.x).abs() < 1e-12, "{a:?} vs {b:?}");
            assert_eq!(a.yaw, b.yaw);
        }
        // The route is still smooth: no state's displacement jumps from its neighbours'.
        for j in 1..40 {
            let d = |k: usize| poses[k].y - out[k].y;
            assert!((d(j) - 0.5 * (d(j - 1) + d(j + 1))).abs() < 0.01, "kink at {j}");
        }
    }

    #[test]
    fn a_candidate_far_from_everything_is_returned_unchanged() {
        let world = StaticWorld::new(&wall_above(2.0)).unwrap();
        let boxes = [MovingBox { length: 0.5, width: 0.3, x: 0.0, y: -3.0, yaw: 0.0, speed: 0.5, t_start: 0.0, t_end: 5.0 }];
        let obs = Obstacles::new(&world, &boxes);
        let poses = straight();
        assert_eq!(repair(&poses, 0.0, 0.1, &obs, &car(), &RepairSettings::default()), poses);
        // Off, too short, or not finite: as given.
        let near = StaticWorld::new(&wall_above(0.0)).unwrap();
        let obs = Obstacles::new(&near, &[]);
        assert_eq!(repair(&poses, 0.0, 0.1, &obs, &car(), &RepairSettings::with_iterations(0)), poses);
        assert_eq!(repair(&poses[..2], 0.0, 0.1, &obs, &car(), &RepairSettings::default()), poses[..2].to_vec());
        let mut bad = poses.clone();
        bad[5].x = f64::NAN;
        let out = repair(&bad, 0.0, 0.1, &obs, &car(), &RepairSettings::default());
        assert!(out[5].x.is_nan() && out[6] == bad[6]);
    }

    #[test]
    fn the_moving_box_is_avoided_where_it_is_at_each_state_time() {
        let v = car();
        let world = StaticWorld::new(&StaticMap::default()).unwrap();
        // An oncoming box in the next lane (driving -x at 0.5 m/s) whose side overlaps the car's
        // by 2 cm; it meets the car at x = 0 at t = 2 s (state 20), when both centres are at x = 0.
        let half = v.width / 2.0;
        let (bl, bw, speed) = (0.4, 0.3, 0.5);
        let b = MovingBox { length: bl, width: bw, x: 2.0 * speed, y: half + bw / 2.0 - 0.02, yaw: std::f64::consts::PI, speed, t_start: 0.0, t_end: 10.0 };
        let boxes = [b];
        let obs = Obstacles::new(&world, &boxes);
        // Footprint centres along y = 0 at x = -1 + 0.05 j.
        let poses: Vec<Pose> = straight().into_iter().map(|p| Pose::new(p.x - v.center_offset(), p.y, p.yaw)).collect();
        let dt = 0.1;
        let times = |t0: f64| (0..41).map(move |j| t0 + j as f64 * dt);
        let clear = |p: &[Pose], t0: f64| p.iter().zip(times(t0)).map(|(p, t)| obs.clearance(&v, p, t, 1.0)).fold(f64::INFINITY, f64::min);
        assert_eq!(clear(&poses, 0.0), 0.0);
        let out = repair(&poses, 0.0, dt, &obs, &v, &RepairSettings::default());
        assert!(clear(&out, 0.0) > 0.02, "{}", clear(&out, 0.0));
        // Pushed down (away from the box), most at the state that meets it.
        let most = (0..41).max_by(|&a, &b| (-out[a].y).total_cmp(&-out[b].y)).unwrap();
        assert!(out.iter().all(|p| p.y <= 1e-12) && (18..=22).contains(&most), "{most}");
        // Planned at t0 = 2.5 s, the box is 1.25 m further on: the two meet at t = 3.25 s (state
        // 7.5, x = -0.625), and that is where the route now bends.
        assert!(clear(&poses, 2.5) == 0.0);
        let later = repair(&poses, 2.5, dt, &obs, &v, &RepairSettings::default());
        assert!(clear(&later, 2.5) > 0.02, "{}", clear(&later, 2.5));
        let most = (0..41).max_by(|&a, &b| (-later[a].y).total_cmp(&-later[b].y)).unwrap();
        assert!((6..=9).contains(&most), "{most}");
    }
}
