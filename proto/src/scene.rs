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

    fn validate(&self, i: usize) -> Result<(), String> {
        let all = [self.length, self.width, self.x, self.y, self.yaw, self.speed, self.t_start, self.t_end];
        if !all.iter().all(|v| v.is_finite()) {
            return Err(format!("obstacle {i}: every field must be a finite number"));
        }
        if self.length <= 0.0 || self.width <= 0.0 {
            return Err(format!("obstacle {i}: length and width must be positive"));
        }
        if self.speed < 0.0 {
            return Err(format!("obstacle {i}: speed must be >= 0 (point the heading the other way instead)"));
        }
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
        if b.x_min >= b.x_max || b.y_min >= b.y_max {
            return Err(format!(
                "bounds are empty: x [{}, {}], y [{}, {}] (need x_min < x_max and y_min < y_max)",
                b.x_min, b.x_max, b.y_min, b.y_max
            ));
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
        for (i, o) in self.obstacles.iter().enumerate() {
            o.validate(i)?;
        }
        if let Some(start) = self.start {
            let obs = Obstacles::new(&world, &self.obstacles);
            if obs.box_clearance(&self.vehicle, &start, 0.0, 1e-6) <= 0.0 {
                return Err("start pose overlaps a moving obstacle at t = 0".into());
            }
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
}
