//! Scene files: the map, the goal (reached at zero speed), the planning bounds, the vehicle and the
//! moving obstacles. The TOML format is documented in `docs/scenes.md`.
//!
//! ```toml
//! name = "CS_1"
//! vehicle = "f1tenth"                       # a known vehicle, or a [vehicle] table
//! [map]
//! format = "tpcap"                          # "tpcap" (CSV polygons) or "ros" (map_server YAML)
//! file = "../maps/map414diffuser.csv"       # relative to the scene file
//! [goal]
//! x = 2.791950225830078
//! y = 3.3725085258483887
//! yaw = -0.08930157590531652
//! [start]                                   # optional: the demo's start pose
//! x = 0.86
//! y = 0.03
//! yaw = 0.0
//! [bounds]                                  # optional for tpcap maps (the authors' rule is used)
//! x_min = -1.44
//! y_min = -1.49
//! x_max = 5.01
//! y_max = 5.86
//! [[obstacles]]                             # moving boxes, straight-line motion
//! length = 0.6
//! width = 0.4
//! x = 3.5
//! y = 1.2
//! yaw = 3.141592653589793
//! speed = 0.4
//! t_start = 0.0
//! t_end = 7.1
//! ```

use crate::geometry::{Obstacles, StaticWorld};
use crate::limits::{self, MAX_OBSTACLE_SIZE, MAX_SPEED, MIN_OBSTACLE_SIZE};
use crate::map::{ros, tpcap, MapError, StaticMap};
use crate::pose::Pose;
use crate::vehicle::Vehicle;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::path::{Path, PathBuf};

/// A moving obstacle: a `length` x `width` box whose centre starts at (`x`, `y`) with heading
/// `yaw`. It stands still until `t_start`, drives straight along its heading at `speed` until
/// `t_end`, and stands at its final pose afterwards.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MovingBox {
    pub length: f64,
    pub width: f64,
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
    pub speed: f64,
    #[serde(default)]
    pub t_start: f64,
    pub t_end: f64,
}

impl MovingBox {
    /// Whether it moves at all: a speed above 0 over a time span. A box that does not stands at
    /// its centre from start to end, however late its `t_end`.
    pub fn moves(&self) -> bool {
        self.speed > 0.0 && self.t_end > self.t_start
    }

    /// A box moving at constant velocity (`vx`, `vy`) from centre (`x`, `y`) at `t_start` until
    /// `t_end` (an obstacle observation turned into a prediction). The heading is the velocity's
    /// direction; a standing box (speed below 1e-6 m/s) takes `yaw` (default 0).
    #[allow(clippy::too_many_arguments)]
    pub fn constant_velocity(x: f64, y: f64, vx: f64, vy: f64, yaw: Option<f64>, length: f64, width: f64, t_start: f64, t_end: f64) -> Self {
        let speed = vx.hypot(vy);
        let yaw = if speed > 1e-6 { vy.atan2(vx) } else { yaw.unwrap_or(0.0) };
        Self { length, width, x, y, yaw, speed: if speed > 1e-6 { speed } else { 0.0 }, t_start, t_end }
    }

    /// Centre pose at time `t` (s, from the start of the scene).
    pub fn pose_at(&self, t: f64) -> Pose {
        let moving = (t.clamp(self.t_start, self.t_end.max(self.t_start)) - self.t_start).max(0.0);
        let d = self.speed * moving;
        Pose::new(self.x + d * self.yaw.cos(), self.y + d * self.yaw.sin(), self.yaw)
    }

    /// Velocity (vx, vy) at time `t`.
    pub fn velocity_at(&self, t: f64) -> (f64, f64) {
        if t >= self.t_start && t < self.t_end {
            (self.speed * self.yaw.cos(), self.speed * self.yaw.sin())
        } else {
            (0.0, 0.0)
        }
    }

    /// Radius of the circle about the centre that holds the box.
    pub fn radius(&self) -> f64 {
        (self.length / 2.0).hypot(self.width / 2.0)
    }

    /// Every field finite and within [`crate::limits`]: size [`MIN_OBSTACLE_SIZE`] ..=
    /// [`MAX_OBSTACLE_SIZE`], centre and heading as a pose's, speed 0 ..= [`MAX_SPEED`], times
    /// within [`MAX_SCENE_TIME_S`] and `t_end >= t_start`.
    pub fn validate(&self, i: usize) -> Result<(), String> {
        let f = |n: &str| format!("obstacle {i}: {n}");
        let e = |e: limits::RangeError| e.to_string();
        for (n, v) in [("length", self.length), ("width", self.width), ("speed", self.speed)] {
            if !v.is_finite() {
                return Err(format!("obstacle {i}: every field must be a finite number ({n} = {v})"));
            }
        }
        if self.length <= 0.0 || self.width <= 0.0 {
            return Err(format!("obstacle {i}: length and width must be positive"));
        }
        if self.speed < 0.0 {
            return Err(format!("obstacle {i}: speed must be >= 0 (point the heading the other way instead)"));
        }
        limits::check(&f("length"), self.length, MIN_OBSTACLE_SIZE, MAX_OBSTACLE_SIZE, "m").map_err(e)?;
        limits::check(&f("width"), self.width, MIN_OBSTACLE_SIZE, MAX_OBSTACLE_SIZE, "m").map_err(e)?;
        limits::check_pose(&format!("obstacle {i}"), &Pose::new(self.x, self.y, self.yaw)).map_err(e)?;
        limits::check(&f("speed"), self.speed, 0.0, MAX_SPEED, "m/s").map_err(e)?;
        limits::check_scene_time(&f("t_start"), self.t_start).map_err(e)?;
        limits::check_scene_time(&f("t_end"), self.t_end).map_err(e)?;
        if self.t_end < self.t_start {
            return Err(format!("obstacle {i}: t_end {} is before t_start {}", self.t_end, self.t_start));
        }
        Ok(())
    }
}

/// Planning bounds (m).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Bounds {
    pub x_min: f64,
    pub y_min: f64,
    pub x_max: f64,
    pub y_max: f64,
}

impl Bounds {
    pub fn contains(&self, x: f64, y: f64) -> bool {
        x >= self.x_min && x <= self.x_max && y >= self.y_min && y <= self.y_max
    }
    pub fn width(&self) -> f64 {
        self.x_max - self.x_min
    }
    pub fn height(&self) -> f64 {
        self.y_max - self.y_min
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum MapFormat {
    Tpcap,
    Ros,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct MapSpec {
    format: MapFormat,
    file: PathBuf,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(untagged)]
enum VehicleSpec {
    Named(String),
    Inline(Vehicle),
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct SceneFile {
    name: String,
    #[serde(default)]
    description: String,
    vehicle: VehicleSpec,
    map: MapSpec,
    goal: Pose,
    start: Option<Pose>,
    bounds: Option<Bounds>,
    #[serde(default)]
    obstacles: Vec<MovingBox>,
}

/// Why a scene is unusable; every message says what to fix.
#[derive(Debug, thiserror::Error)]
pub enum SceneError {
    #[error("cannot read scene file {path}: {source}")]
    Io { path: String, source: std::io::Error },
    #[error("scene file {path} is not valid: {msg}")]
    Parse { path: String, msg: String },
    #[error("scene {path}: map file {map} does not exist (paths are relative to the scene file)")]
    MissingMap { path: String, map: String },
    #[error("scene {path}: map file {map} is a directory, not a file (name the map's .csv or map_server .yaml)")]
    MapIsDirectory { path: String, map: String },
    #[error("scene {path}: {source}")]
    Map { path: String, source: MapError },
    #[error("scene {path}: unknown vehicle {name:?} (known: {known})")]
    UnknownVehicle { path: String, name: String, known: String },
    #[error("scene {path}: {msg}")]
    Invalid { path: String, msg: String },
}

/// A loaded, validated scene.
#[derive(Debug, Clone)]
pub struct Scene {
    pub name: String,
    pub description: String,
    pub vehicle: Vehicle,
    pub map: StaticMap,
    pub goal: Pose,
    pub start: Option<Pose>,
    pub bounds: Bounds,
    pub obstacles: Vec<MovingBox>,
    /// The scene file it was loaded from.
    pub path: PathBuf,
    /// The map file.
    pub map_path: PathBuf,
    /// SHA-256 of the map file's bytes (hex), for manifests.
    pub map_sha256: String,
}

impl Scene {
    /// Load a scene file, its map, and validate everything (see [`Scene::check`]).
    pub fn load(path: &Path) -> Result<Self, SceneError> {
        let p = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|source| SceneError::Io { path: p.clone(), source })?;
        Self::from_toml(&text, path)
    }

    /// Parse scene TOML; `path` locates the map file and labels errors.
    pub fn from_toml(text: &str, path: &Path) -> Result<Self, SceneError> {
        let p = path.display().to_string();
        let file: SceneFile =
            toml::from_str(text).map_err(|e| SceneError::Parse { path: p.clone(), msg: e.to_string() })?;
        let vehicle = match file.vehicle {
            VehicleSpec::Named(name) => Vehicle::by_name(&name).ok_or_else(|| SceneError::UnknownVehicle {
                path: p.clone(),
                name,
                known: Vehicle::KNOWN.join(", "),
            })?,
            VehicleSpec::Inline(v) => v,
        };
        vehicle.validate().map_err(|msg| SceneError::Invalid { path: p.clone(), msg })?;
        let base = path.parent().unwrap_or(Path::new("."));
        let map_path = base.join(&file.map.file);
        if map_path.is_dir() {
            return Err(SceneError::MapIsDirectory { path: p, map: map_path.display().to_string() });
        }
        if !map_path.is_file() {
            return Err(SceneError::MissingMap { path: p, map: map_path.display().to_string() });
        }
        let bytes = std::fs::read(&map_path).map_err(|source| SceneError::Io { path: map_path.display().to_string(), source })?;
        let map_sha256 = hex::encode(Sha256::digest(&bytes));
        let map_err = |source| SceneError::Map { path: p.clone(), source };
        let (map, default_bounds) = match file.map.format {
            MapFormat::Tpcap => {
                let m = tpcap::load(&map_path).map_err(map_err)?;
                let b = m.authors_bounds();
                (m.map, Some(Bounds { x_min: b[0], y_min: b[1], x_max: b[2], y_max: b[3] }))
            }
            MapFormat::Ros => {
                let m = ros::load(&map_path).map_err(map_err)?;
                let e = m.extent();
                (m.obstacles, Some(Bounds { x_min: e[0], y_min: e[1], x_max: e[2], y_max: e[3] }))
            }
        };
        let bounds = file.bounds.or(default_bounds).ok_or_else(|| SceneError::Invalid {
            path: p.clone(),
            msg: "no [bounds] given and the map has none".into(),
        })?;
        let scene = Scene {
            name: file.name,
            description: file.description,
            vehicle,
            map,
            goal: file.goal,
            start: file.start,
            bounds,
            obstacles: file.obstacles,
            path: path.to_path_buf(),
            map_path,
            map_sha256,
        };
        scene.check().map_err(|msg| SceneError::Invalid { path: p, msg })?;
        Ok(scene)
    }

    /// Semantic checks: bounds not empty, goal (and start) finite, inside the bounds and free of the
    /// map for the vehicle footprint, polygons closed, obstacles well formed.
    pub fn check(&self) -> Result<(), String> {
        let b = &self.bounds;
        if ![b.x_min, b.x_max, b.y_min, b.y_max].iter().all(|v| v.is_finite()) {
            return Err("bounds must be finite".into());
        }
        for (n, v) in [("x_min", b.x_min), ("x_max", b.x_max), ("y_min", b.y_min), ("y_max", b.y_max)] {
            limits::check_coord(&format!("bounds.{n}"), v).map_err(|e| e.to_string())?;
        }
        if b.x_min >= b.x_max || b.y_min >= b.y_max {
            return Err(format!(
                "bounds are empty: x [{}, {}], y [{}, {}] (need x_min < x_max and y_min < y_max)",
                b.x_min, b.x_max, b.y_min, b.y_max
            ));
        }
        self.vehicle.validate()?;
        for (what, pose) in [("goal", Some(self.goal)), ("start", self.start)] {
            if let Some(pose) = pose.filter(|p| p.is_finite()) {
                limits::check_pose(what, &pose).map_err(|e| e.to_string())?;
            }
        }
        if self.obstacles.len() > crate::wire::MAX_OBSTACLES {
            return Err(format!("{} moving obstacles, at most {} are accepted", self.obstacles.len(), crate::wire::MAX_OBSTACLES));
        }
        for (i, o) in self.obstacles.iter().enumerate() {
            o.validate(i)?;
        }
        self.map.validate().map_err(|e| e.to_string())?;
        let world = StaticWorld::new(&self.map).map_err(|e| e.to_string())?;
        for (what, pose) in [("goal", Some(self.goal)), ("start", self.start)] {
            let Some(pose) = pose else { continue };
            if !pose.is_finite() {
                return Err(format!("{what} pose is not finite"));
            }
            if !b.contains(pose.x, pose.y) {
                return Err(format!("{what} ({:.3}, {:.3}) lies outside the bounds", pose.x, pose.y));
            }
            if world.collides(&self.vehicle, &pose) {
                return Err(format!(
                    "{what} ({:.3}, {:.3}, {:.3}) is inside an obstacle: the vehicle footprint there overlaps the map",
                    pose.x, pose.y, pose.yaw
                ));
            }
        }
        if let Some(start) = self.start {
            let obs = Obstacles::new(&world, &self.obstacles);
            if obs.box_clearance(&self.vehicle, &start, 0.0, 1e-6) <= 0.0 {
                return Err("start pose overlaps a moving obstacle at t = 0".into());
            }
        }
        Ok(())
    }

    /// Whether the car can be at `pose` at scene time `t`: the pose in range
    /// ([`limits::check_pose`]), inside the bounds, its footprint clear of the map and of the
    /// moving boxes where they are at `t`. `what` names the pose in the error (`--start`).
    pub fn check_pose_free(&self, what: &str, pose: &Pose, t: f64) -> Result<(), String> {
        limits::check_pose(what, pose).map_err(|e| e.to_string())?;
        limits::check_scene_time("t", t).map_err(|e| e.to_string())?;
        let b = &self.bounds;
        if !b.contains(pose.x, pose.y) {
            return Err(format!(
                "{what} ({:.3}, {:.3}) lies outside the bounds of scene {} (x [{:.3}, {:.3}], y [{:.3}, {:.3}])",
                pose.x, pose.y, self.name, b.x_min, b.x_max, b.y_min, b.y_max
            ));
        }
        let world = self.static_world().map_err(|e| e.to_string())?;
        if world.collides(&self.vehicle, pose) {
            return Err(format!(
                "{what} ({:.3}, {:.3}, {:.3}) is inside an obstacle: the vehicle footprint there overlaps the map",
                pose.x, pose.y, pose.yaw
            ));
        }
        if Obstacles::new(&world, &self.obstacles).box_clearance(&self.vehicle, pose, t, 1e-6) <= 0.0 {
            return Err(format!("{what} ({:.3}, {:.3}, {:.3}) overlaps a moving obstacle at t = {t} s", pose.x, pose.y, pose.yaw));
        }
        Ok(())
    }

    /// The collision shapes of the static map.
    pub fn static_world(&self) -> Result<StaticWorld, crate::geometry::GeometryError> {
        StaticWorld::new(&self.map)
    }

    /// Latest time any moving obstacle moves (0 for a static scene).
    pub fn obstacles_end_time(&self) -> f64 {
        self.obstacles.iter().map(|o| o.t_end).fold(0.0, f64::max)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn moving_box_motion() {
        let b = MovingBox { length: 0.6, width: 0.4, x: 1.0, y: 2.0, yaw: 0.0, speed: 0.5, t_start: 1.0, t_end: 3.0 };
        assert_eq!(b.pose_at(0.0), Pose::new(1.0, 2.0, 0.0));
        assert!((b.pose_at(2.0).x - 1.5).abs() < 1e-12);
        assert!((b.pose_at(10.0).x - 2.0).abs() < 1e-12);
        assert_eq!(b.velocity_at(0.5), (0.0, 0.0));
        assert_eq!(b.velocity_at(2.0), (0.5, 0.0));
    }

    const CS1: &str = include_str!("../../scenes/cs1.toml");

    /// CS_1 with `edit` applied to its text, loaded as if it were `scenes/x.toml`.
    fn cs1_with(edit: impl Fn(&str) -> String) -> Result<Scene, String> {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenes/x.toml");
        Scene::from_toml(&edit(CS1), &path).map_err(|e| e.to_string())
    }

    #[test]
    fn a_box_with_an_absurd_time_is_refused_at_once() {
        // A standing box until t_end = 1e308: `scene check` and `plan` ran for ever.
        let t = std::time::Instant::now();
        let e = cs1_with(|s| s.replace("speed = 0.4", "speed = 0.0").replace("t_end = 7.1", "t_end = 1e308")).unwrap_err();
        assert!(e.contains("obstacle 0: t_end = 1e308 is out of range: allowed -3600 ..= 3600 s"), "{e}");
        let e = cs1_with(|s| s.replace("t_start = 0.0", "t_start = -1e9")).unwrap_err();
        assert!(e.contains("obstacle 0: t_start = -1e9 is out of range"), "{e}");
        assert!(t.elapsed().as_secs_f64() < 1.0);
        assert!(cs1_with(|s| s.replace("t_end = 7.1", "t_end = 3600")).is_ok());
    }

    #[test]
    fn absurd_numbers_in_a_scene_are_refused_with_the_field_the_value_and_the_range() {
        type Edit<'a> = &'a dyn Fn(&str) -> String;
        let cases: [(Edit, &str); 6] = [
            (&|s| s.replace("length = 0.6", "length = 1e308"), "obstacle 0: length = 1e308 is out of range: allowed 0.001 ..= 20 m"),
            (&|s| s.replace("speed = 0.4", "speed = 1e9"), "obstacle 0: speed = 1e9 is out of range: allowed 0 ..= 20 m/s"),
            (&|s| s.replace("x = 3.5", "x = -1e300"), "obstacle 0.x = -1e300 is out of range"),
            (&|s| s.replacen("yaw = 0.0", "yaw = 1e308", 1), "start.yaw = 1e308 is out of range: allowed -100 ..= 100 rad"),
            (&|s| s.replace("x = 2.791950225830078", "x = 1e308"), "goal.x = 1e308 is out of range"),
            (
                &|s| {
                    s.replace(
                        "vehicle = \"f1tenth\"",
                        "[vehicle]\nname = \"big\"\nwheelbase = 1e200\nfront_overhang = 0.13\nrear_overhang = 0.15\nwidth = 0.25\nmax_steer = 0.4\nmax_steer_rate = 3.2\nmax_accel = 2.0\nmin_speed = -2.5\nmax_speed = 2.5\n",
                    )
                },
                "vehicle big: wheelbase = 1e200 is out of range: allowed 0.001 ..= 20 m",
            ),
        ];
        for (edit, expected) in cases {
            let e = cs1_with(edit).unwrap_err();
            assert!(e.contains(expected), "expected {expected:?} in {e:?}");
        }
    }

    #[test]
    fn a_map_that_is_a_directory_or_has_a_nan_header_is_named_as_such() {
        let e = cs1_with(|s| s.replace("../maps/map414diffuser.csv", "../maps")).unwrap_err();
        assert!(e.contains("is a directory, not a file"), "{e}");
        let dir = std::env::temp_dir().join(format!("rstp-scene-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let lab = std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("../maps/map414diffuser.csv")).unwrap();
        let (_, rest) = lab.split_once(',').unwrap();
        for (head, expected) in [("NaN", "header field x0 is not a finite number"), ("1e308", "header field x0 = 1e308 is out of range")] {
            std::fs::write(dir.join("m.csv"), format!("{head},{rest}")).unwrap();
            let text = CS1.replace("../maps/map414diffuser.csv", "m.csv");
            let e = Scene::from_toml(&text, &dir.join("s.toml")).unwrap_err().to_string();
            assert!(e.contains(expected) && !e.contains("start"), "{e}");
        }
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn a_pose_is_free_when_in_range_in_the_bounds_and_clear_of_the_map_and_the_boxes() {
        let s = cs1_with(|s| s.to_string()).unwrap();
        let start = s.start.unwrap();
        assert_eq!(s.check_pose_free("--start", &start, 0.0), Ok(()));
        let e = s.check_pose_free("--start", &Pose::new(1.0, 3.2, 0.0), 0.0).unwrap_err();
        assert!(e.contains("--start (1.000, 3.200, 0.000) is inside an obstacle"), "{e}");
        let e = s.check_pose_free("--start", &Pose::new(50.0, 0.0, 0.0), 0.0).unwrap_err();
        assert!(e.contains("outside the bounds"), "{e}");
        let e = s.check_pose_free("--start", &Pose::new(1e308, 0.0, 0.0), 0.0).unwrap_err();
        assert!(e.contains("--start.x = 1e308 is out of range"), "{e}");
        let b = s.obstacles[0].pose_at(0.0);
        let e = s.check_pose_free("--start", &Pose::new(b.x - 0.1, b.y, 0.0), 0.0).unwrap_err();
        assert!(e.contains("overlaps a moving obstacle"), "{e}");
    }
}
