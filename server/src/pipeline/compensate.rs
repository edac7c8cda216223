//! Tracking compensation (ours, not in the paper): a candidate's positions moved against the car's
//! own tracking error, so that the car's pure pursuit drives the path the candidate meant.
//!
//! The tracking check ([`super::safety_filter::TrackingCheck`]) drives the filter's choice with the
//! car's pure pursuit in the simulated car and vetoes it where the car would touch something. On
//! the development scene family with the route warm start (2026-12-24, docs/results-history.md),
//! most vetoed candidates were ones whose own clearance the filter had accepted (4–8 cm), but which
//! bend tighter than the car's turning circle (0.75 m at its 0.4 rad steering bound): the car, its
//! steering at the bound, swings out of the bend, in one start by 0.27 m. On bends it can make the
//! car's pure pursuit keeps within a few millimetres of the path, cusps included.
//!
//! The compensation is iterative learning control on the path, in `rounds` rounds:
//! 1. the car's pure pursuit drives the reference (at first the candidate itself) in the simulated
//!    car, clean, in the scene's bounds without the map and the boxes (nothing ends the run early);
//! 2. for every interior state `j`, the executed path's signed distance `e_j` from the candidate's
//!    state along the state's normal: from the executed position nearest to the state among those
//!    within `window_s` of the state's time (a lag along the path is not a lateral error);
//! 3. the reference's state `j` moves by `-gain * e_{j + lead}` along that normal (a state moves by
//!    the error of a later one, so that the car begins to turn before the bend); the moves are
//!    spread along the trajectory by `spread` binomial passes ([`super::repair::spread_requests`])
//!    and capped at `max_shift` from the candidate. The start and the goal never move; the headings
//!    stay.
//!
//! The rounds stop when every `|e_j|` is below `tolerance`. The reference is kept where its largest
//! error is smaller than the candidate's by at least `tolerance`. It joins a rejected batch beside
//! its candidate ([`super::candidate::Stage::Compensate`]); the safety filter judges it and the
//! tracking check drives it, with the map, the boxes and the noise, like any other candidate: what
//! the car receives is checked, not what it was meant to do.

use rstp_onboard::track::{run_tracking, TrackOptions};
use rstp_proto::map::StaticMap;
use rstp_proto::{Pose, Scene, TrajPoint};

/// Settings of [`compensate`]. [`CompensateSettings::default`] is the planner's.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CompensateSettings {
    pub enabled: bool,
    /// Rounds of drive-and-correct at most. Default 3.
    pub rounds: usize,
    /// Fraction of the error corrected per round. Default 1.
    pub gain: f64,
    /// Largest move of a state from the candidate (m). Default 0.3.
    pub max_shift: f64,
    /// Binomial passes that spread the moves along the trajectory. Default 2.
    pub spread: usize,
    /// The executed positions a state is compared with: those within this time of its own (s).
    /// Default 1.
    pub window_s: f64,
    /// Errors below this are not corrected (m). Default 0.01.
    pub tolerance: f64,
    /// The states by which a correction leads its error: the car turns late (it reaches its
    /// steering angle at a bounded rate, and at the bound it turns no tighter), so a state moves by
    /// the error of the state `lead` later, and the car begins to turn before the bend. Default 8
    /// (0.8 s at the models' 0.1 s): on a bend of radius 0.4 m at 0.5 m/s, tighter than the car's
    /// 0.75 m, the car swung 0.26 m out; driving the compensation with a lead of 0, 4, 8 and 12
    /// states, 0.26 (no gain), 0.21, 0.09 and 0.16 m.
    pub lead: usize,
}

impl Default for CompensateSettings {
    fn default() -> Self {
        Self { enabled: false, rounds: 3, gain: 1.0, max_shift: 0.3, spread: 2, window_s: 1.0, tolerance: 0.01, lead: 8 }
    }
}

impl CompensateSettings {
    pub fn switched(on: bool) -> Self {
        Self { enabled: on, ..Self::default() }
    }
}

/// The world the compensation drives in: `scene`'s vehicle, bounds and goal, no map, no boxes.
pub fn empty_world(scene: &Scene) -> Scene {
    Scene {
        name: scene.name.clone(),
        description: String::new(),
        vehicle: scene.vehicle.clone(),
        map: StaticMap { polygons: Vec::new() },
        goal: scene.goal,
        start: scene.start,
        bounds: scene.bounds,
        obstacles: Vec::new(),
        path: scene.path.clone(),
        map_path: scene.map_path.clone(),
        map_sha256: scene.map_sha256.clone(),
    }
}

/// The car's executed path when its pure pursuit drives `poses` (pose `j` at `j dt`) in `world`
/// (clean, from rest at the first pose, as the tracking check drives); None where it cannot.
fn drive(world: &Scene, poses: &[Pose], dt: f64) -> Option<Vec<TrajPoint>> {
    let traj = super::safety_filter::to_trajectory(poses, dt).ok()?;
    // Nothing is near in the empty world: any clearance cap measures the same run.
    let opts = super::safety_filter::check_run_options(TrackOptions::default().sim.clearance_cap);
    run_tracking(world, &traj, &opts).ok().map(|r| r.executed.points)
}

/// `e_j` of the module docs for every state of `target` (0 at both ends and where no executed
/// position lies within the window). `executed` is in time order.
fn lateral_errors(target: &[Pose], executed: &[TrajPoint], dt: f64, window_s: f64) -> Vec<f64> {
    let n = target.len();
    let mut e = vec![0.0; n];
    for (j, p) in target.iter().enumerate().take(n.saturating_sub(1)).skip(1) {
        let t = j as f64 * dt;
        let from = executed.partition_point(|q| q.t < t - window_s);
        let nearest = executed[from..]
            .iter()
            .take_while(|q| q.t <= t + window_s)
            .min_by(|a, b| (a.x - p.x).hypot(a.y - p.y).total_cmp(&(b.x - p.x).hypot(b.y - p.y)));
        if let Some(q) = nearest {
            e[j] = (q.x - p.x) * -p.yaw.sin() + (q.y - p.y) * p.yaw.cos();
        }
    }
    e
}

fn largest(e: &[f64]) -> f64 {
    e.iter().fold(0.0f64, |m, v| m.max(v.abs()))
}

/// The compensated reference of `poses` (see the module docs), or None where the car already
/// drives it within the tolerance, it cannot drive it, or no round made the error smaller.
/// `world`: [`empty_world`] of the request's scene.
pub fn compensate(poses: &[Pose], world: &Scene, dt: f64, settings: &CompensateSettings) -> Option<Vec<Pose>> {
    let n = poses.len();
    if !settings.enabled || settings.rounds == 0 || n < 3 || !poses.iter().all(Pose::is_finite) {
        return None;
    }
    let first = lateral_errors(poses, &drive(world, poses, dt)?, dt, settings.window_s);
    let mut error = largest(&first);
    if error < settings.tolerance {
        return None;
    }
    let before = error;
    let (mut e, mut best) = (first, None);
    // The offset of each state from the candidate along its normal.
    let mut offset = vec![0.0f64; n];
    let mut request = vec![[0.0f64; 2]; n];
    let mut scratch = Vec::with_capacity(n);
    for _ in 0..settings.rounds {
        for (j, r) in request.iter_mut().enumerate() {
            *r = [-settings.gain * e.get(j + settings.lead).or(e.last()).copied().unwrap_or(0.0), 0.0];
        }
        super::repair::spread_requests(&mut request, &mut scratch, settings.spread);
        for (o, r) in offset.iter_mut().zip(&request) {
            *o = (*o + r[0]).clamp(-settings.max_shift, settings.max_shift);
        }
        let reference: Vec<Pose> = poses
            .iter()
            .zip(&offset)
            .map(|(p, o)| Pose { x: p.x - o * p.yaw.sin(), y: p.y + o * p.yaw.cos(), yaw: p.yaw })
            .collect();
        let Some(executed) = drive(world, &reference, dt) else { break };
        e = lateral_errors(poses, &executed, dt, settings.window_s);
        let now = largest(&e);
        if now < error {
            error = now;
            best = Some(reference);
        }
        if now < settings.tolerance {
            break;
        }
    }
    best.filter(|_| error <= before - settings.tolerance)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lab() -> Scene {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenes/ss.toml");
        Scene::load(&root).unwrap()
    }

    /// A left arc of radius `r` at speed `v` from the origin heading +x, `n` states every `dt`,
    /// then standing.
    fn arc(r: f64, v: f64, n: usize, moving: usize, dt: f64) -> Vec<Pose> {
        (0..n)
            .map(|j| {
                let th = v * (j.min(moving) as f64) * dt / r;
                Pose::new(1.0 + r * th.sin(), r * (1.0 - th.cos()), th)
            })
            .collect()
    }

    /// Reverse `back` states along -x at `v`, then forward on a left arc of radius `r`.
    fn cusp(r: f64, v: f64, back: usize, fwd: usize, hold: usize, dt: f64) -> Vec<Pose> {
        let mut out: Vec<Pose> = (0..=back).map(|j| Pose::new(2.0 - v * dt * j as f64, 0.0, 0.0)).collect();
        let x0 = out[back].x;
        for j in 1..=fwd + hold {
            let th = v * (j.min(fwd) as f64) * dt / r;
            out.push(Pose::new(x0 + r * th.sin(), r * (1.0 - th.cos()), th));
        }
        out
    }

    /// Along +x for `a` m, a left quarter circle of radius `r`, then along +y: every `v dt` metres,
    /// then standing `hold` states.
    fn corner(a: f64, r: f64, v: f64, hold: usize, dt: f64) -> Vec<Pose> {
        let quarter = std::f64::consts::FRAC_PI_2 * r;
        let total = a + quarter + a;
        let n = (total / (v * dt)).ceil() as usize;
        (0..=n + hold)
            .map(|j| {
                let s = (v * dt * j as f64).min(total);
                if s <= a {
                    Pose::new(1.0 + s, 0.0, 0.0)
                } else if s <= a + quarter {
                    let th = (s - a) / r;
                    Pose::new(1.0 + a + r * th.sin(), r * (1.0 - th.cos()), th)
                } else {
                    Pose::new(1.0 + a + r, r + (s - a - quarter), std::f64::consts::FRAC_PI_2)
                }
            })
            .collect()
    }

    fn error_of(world: &Scene, target: &[Pose], reference: &[Pose], dt: f64) -> f64 {
        largest(&lateral_errors(target, &drive(world, reference, dt).unwrap(), dt, 1.0))
    }

    /// The car cannot make a bend tighter than its turning circle and swings out of it; driving
    /// the compensated reference, it begins to turn before the bend and keeps several times closer
    /// to it.
    #[test]
    fn the_car_keeps_closer_to_a_bend_it_cannot_make() {
        let world = empty_world(&lab());
        let dt = 0.1;
        let target = corner(1.0, 0.4, 0.5, 10, dt);
        let plain = error_of(&world, &target, &target, dt);
        assert!(plain > 0.2, "the car should swing out of the bend: {plain}");
        let s = CompensateSettings::switched(true);
        let reference = compensate(&target, &world, dt, &s).expect("a compensation");
        let compensated = error_of(&world, &target, &reference, dt);
        assert!(compensated < plain / 2.0, "{compensated} vs {plain}");
        // The start and the goal stay; no state moved farther than the cap.
        let n = target.len();
        assert_eq!((reference[0], reference[n - 1]), (target[0], target[n - 1]));
        for (a, b) in reference.iter().zip(&target) {
            assert!(a.distance(b) <= s.max_shift + 1e-9);
        }
    }

    #[test]
    fn a_path_the_car_already_drives_or_a_switched_off_stage_gives_nothing() {
        let world = empty_world(&lab());
        // Pure pursuit drives an arc the car can make within 2 mm, and a cusp onto one.
        for driven in [arc(1.0, 0.8, 60, 50, 0.1), cusp(0.8, 0.5, 10, 40, 10, 0.1)] {
            assert!(compensate(&driven, &world, 0.1, &CompensateSettings::switched(true)).is_none());
        }
        let target = corner(1.0, 0.4, 0.5, 10, 0.1);
        assert!(compensate(&target, &world, 0.1, &CompensateSettings::default()).is_none(), "off by default");
        let mut bad = target.clone();
        bad[3].x = f64::NAN;
        assert!(compensate(&bad, &world, 0.1, &CompensateSettings::switched(true)).is_none());
    }
}
