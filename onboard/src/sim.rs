//! The simulated car and its world.
//!
//! [`SimCar`] is a kinematic bicycle (the same improved-Euler step the planner assumes,
//! [`rstp_proto::kinematics::step`]) driven by Ackermann [`Command`]s at `rate_hz`. Between the
//! command and the model sit the actuators of the real car:
//!
//! * the steering target is clamped to `±max_steer` and the steering angle moves towards it at
//!   most `steer_rate_limit` rad/s (the servo);
//! * the speed target is clamped to `[min_speed, max_speed]` and the speed moves towards it with
//!   an acceleration of at most `max_accel` (the motor controller).
//!
//! Every tick the footprint is checked against the static map and the moving boxes (where they
//! are at the sim time `t`, which starts at 0); the first collision is recorded and the running
//! minimum clearance is kept. The sim keeps integrating after a collision (it is kinematic); the
//! caller decides whether to stop.
//!
//! [`SimCar::measured_pose`] adds seeded Gaussian noise to the true pose, standing in for the
//! Cartographer localisation of the real car; [`SimCar::true_state`] is the truth.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use rstp_proto::geometry::{Obstacles, StaticWorld};
use rstp_proto::kinematics::{self, Control};
use rstp_proto::{MovingBox, Pose, Scene, State, Vehicle};
use serde::{Deserialize, Serialize};

/// An Ackermann drive command: target speed (m/s, signed, negative = reverse) and target
/// steering angle (rad, positive = left).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Command {
    pub speed: f64,
    pub steer: f64,
}

impl Command {
    /// Stand still with the wheels straight.
    pub const STOP: Command = Command { speed: 0.0, steer: 0.0 };
}

/// Localisation noise added by [`SimCar::measured_pose`]: independent zero-mean Gaussians on x and
/// y (standard deviation `sigma_xy`, m) and on the heading (`sigma_yaw`, rad). 0 turns a component
/// off.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct NoiseConfig {
    pub sigma_xy: f64,
    pub sigma_yaw: f64,
}

impl NoiseConfig {
    /// No noise.
    pub const OFF: NoiseConfig = NoiseConfig { sigma_xy: 0.0, sigma_yaw: 0.0 };
}

/// Settings of the simulated car.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SimConfig {
    /// Tick rate (Hz); one tick is `1 / rate_hz` s. Default 50.
    pub rate_hz: f64,
    /// Localisation noise. Default off.
    pub noise: NoiseConfig,
    /// Seed of the noise generator (ChaCha8). Default 0.
    pub seed: u64,
    /// Steering-rate limit (rad/s); `None` (the default) takes the vehicle's `max_steer_rate`.
    pub steer_rate_limit: Option<f64>,
    /// Clearances above this are reported as this (m). Default 2.
    pub clearance_cap: f64,
}

impl Default for SimConfig {
    fn default() -> Self {
        Self { rate_hz: 50.0, noise: NoiseConfig::OFF, seed: 0, steer_rate_limit: None, clearance_cap: 2.0 }
    }
}

/// The first contact of the footprint with an obstacle.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Collision {
    /// Sim time (s).
    pub t: f64,
    /// True rear-axle pose at that time.
    pub pose: Pose,
}

/// Why a simulation could not be set up.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error("invalid simulation setting: {0}")]
    Config(String),
    #[error("the scene's map cannot be turned into collision shapes: {0}")]
    Geometry(#[from] rstp_proto::geometry::GeometryError),
}

/// The simulated car in its world.
pub struct SimCar {
    vehicle: Vehicle,
    world: StaticWorld,
    boxes: Vec<MovingBox>,
    cfg: SimConfig,
    dt: f64,
    steer_rate: f64,
    state: State,
    /// Steering angle the servo currently holds (rad).
    steer: f64,
    t: f64,
    ticks: u64,
    rng: ChaCha8Rng,
    noise_xy: Option<Normal<f64>>,
    noise_yaw: Option<Normal<f64>>,
    collision: Option<Collision>,
    clearance: f64,
    min_clearance: f64,
}

fn normal(sigma: f64, what: &str) -> Result<Option<Normal<f64>>, SimError> {
    if !(sigma.is_finite() && sigma >= 0.0) {
        return Err(SimError::Config(format!("{what} must be a finite number >= 0, got {sigma}")));
    }
    if sigma == 0.0 {
        return Ok(None);
    }
    Normal::new(0.0, sigma).map(Some).map_err(|e| SimError::Config(format!("{what} = {sigma}: {e}")))
}

impl SimCar {
    /// A car of the scene's vehicle at `start` (its speed is clamped to the vehicle's limits), at
    /// sim time 0, with the wheels straight.
    pub fn new(scene: &Scene, start: State, cfg: SimConfig) -> Result<Self, SimError> {
        if !(cfg.rate_hz.is_finite() && cfg.rate_hz > 0.0) {
            return Err(SimError::Config(format!("rate_hz must be a positive number, got {}", cfg.rate_hz)));
        }
        if !(cfg.clearance_cap.is_finite() && cfg.clearance_cap > 0.0) {
            return Err(SimError::Config(format!("clearance_cap must be positive, got {}", cfg.clearance_cap)));
        }
        if ![start.x, start.y, start.yaw, start.v].iter().all(|v| v.is_finite()) {
            return Err(SimError::Config("start state is not finite".into()));
        }
        let vehicle = scene.vehicle.clone();
        vehicle.validate().map_err(SimError::Config)?;
        let steer_rate = cfg.steer_rate_limit.unwrap_or(vehicle.max_steer_rate);
        if !(steer_rate.is_finite() && steer_rate > 0.0) {
            return Err(SimError::Config(format!("steer_rate_limit must be positive, got {steer_rate}")));
        }
        let noise_xy = normal(cfg.noise.sigma_xy, "noise sigma_xy")?;
        let noise_yaw = normal(cfg.noise.sigma_yaw, "noise sigma_yaw")?;
        let world = scene.static_world()?;
        let mut state = start;
        state.v = state.v.clamp(vehicle.min_speed, vehicle.max_speed);
        let mut car = Self {
            vehicle,
            world,
            boxes: scene.obstacles.clone(),
            dt: 1.0 / cfg.rate_hz,
            steer_rate,
            state,
            steer: 0.0,
            t: 0.0,
            ticks: 0,
            rng: ChaCha8Rng::seed_from_u64(cfg.seed),
            noise_xy,
            noise_yaw,
            collision: None,
            clearance: cfg.clearance_cap,
            min_clearance: cfg.clearance_cap,
            cfg,
        };
        car.check_contact();
        Ok(car)
    }

    /// Advance one tick (`1 / rate_hz` s) under `cmd`, then check for contact.
    pub fn step(&mut self, cmd: Command) {
        let v = &self.vehicle;
        let dt = self.dt;
        // Servo: clamp the target, then move at most steer_rate * dt towards it.
        let target_steer = if cmd.steer.is_finite() { cmd.steer.clamp(-v.max_steer, v.max_steer) } else { self.steer };
        let max_dsteer = self.steer_rate * dt;
        self.steer += (target_steer - self.steer).clamp(-max_dsteer, max_dsteer);
        // Motor: clamp the target speed, accelerate towards it within ±max_accel.
        let target_speed = if cmd.speed.is_finite() { cmd.speed.clamp(v.min_speed, v.max_speed) } else { 0.0 };
        let accel = ((target_speed - self.state.v) / dt).clamp(-v.max_accel, v.max_accel);
        let u = Control { steer: self.steer, accel };
        let mut next = kinematics::step(&self.state, &u, dt, v.wheelbase);
        next.v = next.v.clamp(v.min_speed, v.max_speed);
        self.state = next;
        self.ticks += 1;
        // t = ticks * dt avoids the drift of summing dt.
        self.t = self.ticks as f64 * dt;
        self.check_contact();
    }

    fn check_contact(&mut self) {
        let obstacles = Obstacles::new(&self.world, &self.boxes);
        let pose = self.state.pose();
        let c = obstacles.clearance(&self.vehicle, &pose, self.t, self.cfg.clearance_cap);
        self.clearance = c;
        self.min_clearance = self.min_clearance.min(c);
        if c <= 0.0 && self.collision.is_none() {
            // DEBUG: the safety filter's tracking check runs this car on every candidate it
            // accepts or rejects; a run's own collision is reported by its caller.
            tracing::debug!(t = self.t, x = pose.x, y = pose.y, yaw = pose.yaw, "collision");
            self.collision = Some(Collision { t: self.t, pose });
        }
    }

    /// The true state (rear-axle pose and signed speed).
    pub fn true_state(&self) -> State {
        self.state
    }

    /// The true pose plus one fresh draw of the localisation noise (each call draws anew; the
    /// sequence is fixed by the seed).
    pub fn measured_pose(&mut self) -> Pose {
        let mut p = self.state.pose();
        if let Some(n) = &self.noise_xy {
            p.x += n.sample(&mut self.rng);
            p.y += n.sample(&mut self.rng);
        }
        if let Some(n) = &self.noise_yaw {
            p.yaw += n.sample(&mut self.rng);
        }
        p
    }

    /// What the onboard controller sees: [`Self::measured_pose`] with the true speed (the speed
    /// comes from wheel odometry, which is not noised here).
    pub fn measured_state(&mut self) -> State {
        State::from_pose(self.measured_pose(), self.state.v)
    }

    /// The steering angle the servo holds now (rad).
    pub fn steer(&self) -> f64 {
        self.steer
    }

    /// Sim time (s), 0 at construction.
    pub fn time(&self) -> f64 {
        self.t
    }

    /// Length of one tick (s).
    pub fn dt(&self) -> f64 {
        self.dt
    }

    pub fn vehicle(&self) -> &Vehicle {
        &self.vehicle
    }

    pub fn config(&self) -> &SimConfig {
        &self.cfg
    }

    /// The first collision, if any so far.
    pub fn collision(&self) -> Option<Collision> {
        self.collision
    }

    /// Clearance now (m, capped at `clearance_cap`, 0 in contact).
    pub fn clearance(&self) -> f64 {
        self.clearance
    }

    /// Minimum clearance over all ticks so far, the start included (m, capped).
    pub fn min_clearance(&self) -> f64 {
        self.min_clearance
    }

    /// Centre poses of the moving boxes now.
    pub fn obstacle_poses(&self) -> Vec<Pose> {
        self.boxes.iter().map(|b| b.pose_at(self.t)).collect()
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use rstp_proto::scene::Bounds;
    use rstp_proto::map::StaticMap;
    use std::path::PathBuf;

    /// A scene on `map` with the f1tenth car, wide bounds, no moving boxes.
    pub(crate) fn scene_with(map: StaticMap, obstacles: Vec<MovingBox>) -> Scene {
        Scene {
            name: "test".into(),
            description: String::new(),
            vehicle: Vehicle::f1tenth(),
            map,
            goal: Pose::new(0.0, 0.0, 0.0),
            start: None,
            bounds: Bounds { x_min: -20.0, y_min: -20.0, x_max: 20.0, y_max: 20.0 },
            obstacles,
            path: PathBuf::from("test.toml"),
            map_path: PathBuf::from("test.csv"),
            map_sha256: String::new(),
        }
    }

    pub(crate) fn empty_scene() -> Scene {
        scene_with(StaticMap::default(), vec![])
    }

    /// A wall whose near face is the line x = x0.
    fn wall_at(x0: f64) -> StaticMap {
        StaticMap { polygons: vec![vec![[x0, -3.0], [x0 + 0.5, -3.0], [x0 + 0.5, 3.0], [x0, 3.0]]] }
    }

    #[test]
    fn drives_straight_into_a_wall_and_reports_the_time() {
        let scene = scene_with(wall_at(3.0), vec![]);
        let front = scene.vehicle.wheelbase + scene.vehicle.front_overhang; // 0.449
        let mut car = SimCar::new(&scene, State::new(0.0, 0.0, 0.0, 1.0), SimConfig::default()).unwrap();
        assert!(car.collision().is_none());
        // At 1 m/s the bumper (x = 0.449) reaches x = 3 at t = 2.551 s.
        let t_contact = 3.0 - front;
        let mut reported = None;
        for _ in 0..400 {
            car.step(Command { speed: 1.0, steer: 0.0 });
            let s = car.true_state();
            if s.x + front < 3.0 - 1e-9 {
                assert!(car.collision().is_none(), "collision reported at t = {} before the bumper reached the wall", car.time());
            }
            if let Some(c) = car.collision() {
                reported = Some(c);
                break;
            }
        }
        let c = reported.expect("no collision reported");
        assert!(c.t >= t_contact - 1e-9 && c.t <= t_contact + car.dt() + 1e-9, "collision at t = {}", c.t);
        assert!(c.pose.x + front >= 3.0 && c.pose.x + front < 3.0 + 1.0 * car.dt() + 1e-9, "pose {:?}", c.pose);
        assert_eq!(car.min_clearance(), 0.0);
        // Further ticks keep the first collision.
        car.step(Command { speed: 1.0, steer: 0.0 });
        assert_eq!(car.collision(), Some(c));
    }

    #[test]
    fn collides_with_a_moving_box_at_the_right_time() {
        // A box driving towards the standing car along -x; near face starts at 4.7, car bumper at
        // 0.449: contact after (4.7 - 0.449) / 1 s.
        let b = MovingBox { length: 0.6, width: 0.4, x: 5.0, y: 0.0, yaw: std::f64::consts::PI, speed: 1.0, t_start: 0.0, t_end: 20.0 };
        let scene = scene_with(StaticMap::default(), vec![b]);
        let mut car = SimCar::new(&scene, State::default(), SimConfig::default()).unwrap();
        while car.collision().is_none() && car.time() < 10.0 {
            car.step(Command::STOP);
        }
        let c = car.collision().expect("no collision");
        let t_contact = 4.7 - 0.449;
        assert!(c.t >= t_contact - 1e-9 && c.t <= t_contact + car.dt() + 1e-9, "t = {}", c.t);
        assert!((car.obstacle_poses()[0].x - (5.0 - c.t)).abs() < 1e-9);
    }

    #[test]
    fn clearance_is_tracked_and_capped() {
        let scene = scene_with(wall_at(3.0), vec![]);
        let mut car = SimCar::new(&scene, State::new(0.0, 0.0, 0.0, 0.0), SimConfig::default()).unwrap();
        // Bumper 2.551 m from the wall: capped at 2.
        assert_eq!(car.min_clearance(), 2.0);
        for _ in 0..100 {
            car.step(Command { speed: 1.0, steer: 0.0 });
        }
        let x = car.true_state().x;
        assert!((car.clearance() - (3.0 - 0.449 - x)).abs() < 1e-6);
        assert!((car.min_clearance() - car.clearance()).abs() < 1e-12);
        assert!(car.collision().is_none());
    }

    #[test]
    fn steering_step_is_rate_limited_and_clamped() {
        let scene = empty_scene();
        let mut car = SimCar::new(&scene, State::new(0.0, 0.0, 0.0, 0.5), SimConfig::default()).unwrap();
        let rate = scene.vehicle.max_steer_rate; // 3.2 rad/s
        let dt = car.dt();
        let mut prev = car.steer();
        let mut ticks_to_full = None;
        for k in 1..=50 {
            car.step(Command { speed: 0.5, steer: 1.0 }); // beyond max_steer = 0.4
            let s = car.steer();
            assert!(s - prev <= rate * dt + 1e-12, "steering jumped {} in one tick", s - prev);
            assert!(s <= scene.vehicle.max_steer + 1e-12);
            if ticks_to_full.is_none() && (s - scene.vehicle.max_steer).abs() < 1e-12 {
                ticks_to_full = Some(k);
            }
            prev = s;
        }
        // 0.4 rad at 3.2 rad/s = 0.125 s = 6.25 ticks: full lock after 7 ticks, not after 1.
        assert_eq!(ticks_to_full, Some(7));
        // And back the other way.
        car.step(Command { speed: 0.5, steer: -1.0 });
        assert!((car.steer() - (0.4 - rate * dt)).abs() < 1e-12);
    }

    #[test]
    fn speed_is_accel_limited_and_clamped() {
        let scene = empty_scene();
        let v = scene.vehicle.clone();
        let mut car = SimCar::new(&scene, State::default(), SimConfig::default()).unwrap();
        let dt = car.dt();
        let mut prev = 0.0;
        for _ in 0..200 {
            car.step(Command { speed: 10.0, steer: 0.0 });
            let s = car.true_state().v;
            assert!(s <= v.max_speed + 1e-12, "speed {s} above the limit");
            assert!(s - prev <= v.max_accel * dt + 1e-12, "accelerated {} in one tick", (s - prev) / dt);
            prev = s;
        }
        assert!((prev - v.max_speed).abs() < 1e-12, "should reach max_speed, got {prev}");
        for _ in 0..400 {
            car.step(Command { speed: -10.0, steer: 0.0 });
            let s = car.true_state().v;
            assert!(s >= v.min_speed - 1e-12);
            assert!(prev - s <= v.max_accel * dt + 1e-12);
            prev = s;
        }
        assert!((prev - v.min_speed).abs() < 1e-12);
        // A reachable target is met exactly (no overshoot).
        car.step(Command { speed: v.min_speed + 0.01, steer: 0.0 });
        assert!((car.true_state().v - (v.min_speed + 0.01)).abs() < 1e-12);
        // 2.5 m/s reached from rest in 1.25 s at 2 m/s^2: the time was counted in ticks.
        assert!((car.time() - 601.0 * dt).abs() < 1e-9);
    }

    #[test]
    fn noise_is_seeded_and_has_the_configured_sigma() {
        let scene = empty_scene();
        let cfg = |seed| SimConfig { noise: NoiseConfig { sigma_xy: 0.05, sigma_yaw: 0.02 }, seed, ..SimConfig::default() };
        let start = State::new(1.0, 2.0, 0.5, 0.0);
        let draw = |seed: u64| {
            let mut car = SimCar::new(&scene, start, cfg(seed)).unwrap();
            (0..4000).map(|_| car.measured_pose()).collect::<Vec<_>>()
        };
        let a = draw(7);
        assert_eq!(a, draw(7), "same seed must give the same noise");
        let b = draw(8);
        assert_ne!(a, b, "different seeds must give different noise");
        let stats = |xs: Vec<f64>| {
            let n = xs.len() as f64;
            let m = xs.iter().sum::<f64>() / n;
            (m, (xs.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0)).sqrt())
        };
        let (mx, sx) = stats(a.iter().map(|p| p.x - 1.0).collect());
        let (my, sy) = stats(a.iter().map(|p| p.y - 2.0).collect());
        let (myaw, syaw) = stats(a.iter().map(|p| p.yaw - 0.5).collect());
        for (m, s, sigma) in [(mx, sx, 0.05), (my, sy, 0.05), (myaw, syaw, 0.02)] {
            assert!(m.abs() < 4.0 * sigma / (4000f64).sqrt(), "mean {m}");
            assert!((s / sigma - 1.0).abs() < 0.06, "sample sigma {s} vs {sigma}");
        }
        // The truth is untouched, and noise off means the measurement is the truth.
        let mut car = SimCar::new(&scene, start, SimConfig::default()).unwrap();
        assert_eq!(car.measured_pose(), start.pose());
        assert_eq!(car.true_state(), start);
    }

    #[test]
    fn rejects_bad_settings() {
        let scene = empty_scene();
        let bad_rate = SimConfig { rate_hz: 0.0, ..SimConfig::default() };
        assert!(matches!(SimCar::new(&scene, State::default(), bad_rate), Err(SimError::Config(_))));
        let bad_noise = SimConfig { noise: NoiseConfig { sigma_xy: -1.0, sigma_yaw: 0.0 }, ..SimConfig::default() };
        assert!(SimCar::new(&scene, State::default(), bad_noise).is_err());
        assert!(SimCar::new(&scene, State::new(f64::NAN, 0.0, 0.0, 0.0), SimConfig::default()).is_err());
    }
}
