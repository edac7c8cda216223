//! Clearance guidance (ours, not in the paper): the clearance repair applied to the sampler's x0
//! prediction at the DDIM steps, so that the remaining steps denoise a route that already keeps
//! off the map and the moving boxes.
//!
//! [`crate::repair`] pushes the finished candidates' states out of the obstacles' reach. It cannot
//! change a candidate's route: a sample that drives through the moving box, or squeezes between
//! the box and a wall, is pushed a few centimetres and still collides (session 9: 16 of 18 batch
//! rejections on CS_2's first 20 D_C starts). Early in the sampling, though, the x0 prediction is
//! a blurred route, and the model re-draws the details at every later step. Guidance applies the
//! same elastic-band push ([`crate::repair::repair`], contact normals of the map's convex pieces
//! and of each box where it is at the state's time) to that x0, between the model's prediction and
//! the DDIM update, at every step but the last:
//!
//! `x0 = c1 x - c2 eps` (clamped, anchored) -> **push x0's positions** -> `eps' = (x - c3 x0) c4`,
//! `x = c5 x0 + c6 eps'`.
//!
//! so the update stays the DDIM update of the pushed x0 (the eps it implies is recomputed from it,
//! as for the clamp), the model then sees a noisy version of a route that keeps clear and refines
//! it. The headings and the inpainted start and goal are not touched (as in the repair), and the
//! result is clamped to the normalised bounds again. The last step's x0 is the sample itself; the
//! planner repairs and filters that as before, so nothing is taken on trust.
//!
//! It is a form of guidance by an energy outside the models (the clearance penalty), like the cost
//! guidance of the diffusion planners the paper compares with, applied as a projection of x0 rather
//! than as a gradient on x_t; the composition of the learned terms is unchanged.
//!
//! **Measured** (`rstp-server eval --planner rstp --tracker pure-pursuit --guidance N`, the default
//! models and pipeline otherwise, D_C with the start margin; F.Rate, every failure a "stop", no
//! tracked collision; `--guidance 0` -> 4 rounds per step, paired: the same seed draws the same
//! noise): CS_1 48.1 -> **45.6 %** (seed 0), 57.0 -> 54.4 % (seed 1); CS_2 45.6 -> **41.8 %**
//! (seed 0), 48.1 -> 40.5 % (seed 1); SS, 200 D_A starts: 10.5 -> 10.5 %. Computation time per
//! plan: CS_2 0.86 -> 0.87 s mean (fewer retries pay for the pushes); one step's push of a batch of
//! 8 x 128 costs 2.5-3.0 ms on one core (`cargo bench -p rstp-server --bench safety_filter --
//! guidance`), about 20 ms per batch over its 7 steps. Wider settings (margin
//! 0.2 m, pushes up to 0.2 m, 10 rounds) give the same on CS_2 (40.5-41.8 %) and 12.0 % on SS.
//! Tried with it and dropped: retiming a rejected batch's paths (waiting at the start, or driving
//! up to twice as fast where the yaw bound allows) so that the box passes first: CS_2 -1 to -2.5
//! points, at nearly twice the computation time (every retimed candidate the tracking check vetoes
//! costs a simulated run).

use rstp_proto::geometry::Obstacles;
use rstp_proto::Vehicle;

use crate::ddim::row_poses;
use crate::energy::Normalisation;
use crate::repair::{repair, RepairSettings};

/// Default rounds of the push per DDIM step.
pub const DEFAULT_ROUNDS: usize = 4;

/// Settings of the guidance. [`GuidanceSettings::default`] is the planner's.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GuidanceSettings {
    /// The push of each step: [`RepairSettings`] (its `iterations` are the rounds per step; 0 = off).
    pub push: RepairSettings,
}

impl Default for GuidanceSettings {
    fn default() -> Self {
        Self::with_rounds(DEFAULT_ROUNDS)
    }
}

impl GuidanceSettings {
    /// `rounds` rounds per step (0: off), with a wider margin and a larger step than the final
    /// repair: the blurred early x0 needs to be moved further, and later steps drift back a little.
    pub fn with_rounds(rounds: usize) -> Self {
        Self {
            push: RepairSettings { iterations: rounds, margin: 0.10, step: 0.5, max_step: 0.10, spread: 16 },
        }
    }
    pub fn enabled(&self) -> bool {
        self.push.iterations > 0
    }
}

/// The guidance of one request: where the obstacles are and how the states are timed.
#[derive(Clone, Copy)]
pub struct ClearanceGuide<'a> {
    pub obstacles: &'a Obstacles<'a>,
    pub vehicle: &'a Vehicle,
    pub norm: &'a Normalisation,
    /// Scene time of state 0 (s) and the states' spacing (s).
    pub t0: f64,
    pub dt: f64,
    pub settings: GuidanceSettings,
}

impl ClearanceGuide<'_> {
    /// Pushes the positions of `x0` ([B, 4, L] normalised, rows x, y, cos, sin) at DDIM step
    /// `step` of `steps`; the last step and disabled settings leave `x0` as it is.
    pub fn apply(&self, step: usize, steps: usize, x0: &mut [f32], l: usize) {
        if !self.settings.enabled() || step + 1 >= steps || l < 3 {
            return;
        }
        let row = 4 * l;
        for cand in x0.chunks_exact_mut(row) {
            let poses = row_poses(cand, l, self.norm);
            let pushed = repair(&poses, self.t0, self.dt, self.obstacles, self.vehicle, &self.settings.push);
            for (j, (p, q)) in poses.iter().zip(&pushed).enumerate() {
                if p.x != q.x || p.y != q.y {
                    let (xn, yn) = self.norm.normalise(q.x, q.y);
                    cand[j] = (xn as f32).clamp(-1.0, 1.0);
                    cand[l + j] = (yn as f32).clamp(-1.0, 1.0);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rstp_proto::geometry::StaticWorld;
    use rstp_proto::map::StaticMap;
    use rstp_proto::{MovingBox, Pose};

    const L: usize = 41;

    fn norm() -> Normalisation {
        Normalisation { x: [-2.0, 2.0], y: [-2.0, 2.0] }
    }

    /// x0 of one candidate: the car along y = 0 heading +x from x = -1 to 1 (normalised).
    fn straight_x0() -> Vec<f32> {
        let n = norm();
        let mut x0 = vec![0.0f32; 4 * L];
        for j in 0..L {
            let (xn, yn) = n.normalise(-1.0 + 0.05 * j as f64, 0.0);
            x0[j] = xn as f32;
            x0[L + j] = yn as f32;
            x0[2 * L + j] = 1.0;
        }
        x0
    }

    #[test]
    fn x0_is_pushed_off_a_box_crossing_its_path_except_at_the_last_step() {
        let v = Vehicle::f1tenth();
        let world = StaticWorld::new(&StaticMap::default()).unwrap();
        // A box parked just above the route's middle, overlapping the car's side by 2 cm.
        let b = MovingBox { length: 0.4, width: 0.3, x: 0.0, y: v.width / 2.0 + 0.15 - 0.02, yaw: 0.0, speed: 0.0, t_start: 0.0, t_end: 10.0 };
        let boxes = [b];
        let obs = Obstacles::new(&world, &boxes);
        let n = norm();
        let guide = ClearanceGuide { obstacles: &obs, vehicle: &v, norm: &n, t0: 0.0, dt: 0.1, settings: GuidanceSettings::default() };
        let before = straight_x0();
        let mut x0 = before.clone();
        guide.apply(0, 8, &mut x0, L);
        let pose = |x: &[f32], j: usize| {
            let (px, py) = n.denormalise(f64::from(x[j]), f64::from(x[L + j]));
            Pose::new(px, py, 0.0)
        };
        let clear = |x: &[f32]| (0..L).map(|j| obs.clearance(&v, &pose(x, j), 0.0, 1.0)).fold(f64::INFINITY, f64::min);
        assert_eq!(clear(&before), 0.0);
        assert!(clear(&x0) > 0.0, "{}", clear(&x0));
        // Away from the box (down), ends and headings untouched.
        assert!((0..L).all(|j| x0[L + j] <= before[L + j]));
        assert!(x0[L + 20] < before[L + 20]);
        assert_eq!((x0[0], x0[L - 1], x0[L], x0[2 * L - 1]), (before[0], before[L - 1], before[L], before[2 * L - 1]));
        assert_eq!(x0[2 * L..], before[2 * L..]);
        // The last step's x0 is the sample: left to the planner's repair and filter.
        let mut last = before.clone();
        guide.apply(7, 8, &mut last, L);
        assert_eq!(last, before);
        // Off: unchanged.
        let off = ClearanceGuide { settings: GuidanceSettings::with_rounds(0), ..guide };
        let mut same = before.clone();
        off.apply(0, 8, &mut same, L);
        assert_eq!(same, before);
    }
}
