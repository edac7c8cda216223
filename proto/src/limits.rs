//! The ranges every number from outside is checked against: scene files, map files, trajectory
//! files and the command lines. The wire messages use the same limits ([`crate::wire`], listed in
//! `docs/protocol.md`); the scene and map files' table is in `docs/scenes.md`.
//!
//! The limits are far beyond any real scene (a lab room, a car park) yet small enough that no
//! computation on them overflows or runs for long: the collision tests square coordinates and
//! sizes, and the checks that follow a box's motion step through its time.

pub use crate::wire::{MAX_COORD, MAX_OBSTACLE_SIZE, MAX_SPEED};

/// Largest accepted |yaw| (rad) of a pose (any heading is within pi of one in this range).
pub const MAX_YAW: f64 = 100.0;
/// Smallest accepted length or width of a moving box (m).
pub const MIN_OBSTACLE_SIZE: f64 = 1.0e-3;
/// Largest accepted |time| (s, scene time) of a scene: a box's `t_start` and `t_end`, the
/// planner's `--t0`.
pub const MAX_SCENE_TIME_S: f64 = 3600.0;
/// Largest accepted |t| (s) of a trajectory point (as in the plan messages).
pub const MAX_TRAJECTORY_TIME_S: f64 = 1.0e4;
/// A vehicle's lengths (wheelbase, overhangs, width; m): the wheelbase and the width at least
/// [`MIN_VEHICLE_SIZE`], every one at most [`MAX_VEHICLE_SIZE`].
pub const MIN_VEHICLE_SIZE: f64 = 1.0e-3;
pub const MAX_VEHICLE_SIZE: f64 = 20.0;
/// Largest accepted steering rate of a vehicle (rad/s).
pub const MAX_STEER_RATE: f64 = 100.0;
/// Largest accepted acceleration of a vehicle (m/s^2).
pub const MAX_ACCEL: f64 = 100.0;
/// Most vertices of one map polygon. A convex polygon is checked in linear time; a non-convex one
/// is split into triangles, which takes quadratic time, so it may have at most
/// [`MAX_NONCONVEX_VERTICES`].
pub const MAX_POLYGON_VERTICES: usize = 100_000;
pub const MAX_NONCONVEX_VERTICES: usize = 5_000;
/// Most pixels of a map_server occupancy image (width x height): 50 million cells is a 350 m square
/// at 0.05 m per cell. The image decoder refuses larger images from their header, before it
/// allocates anything, so a forged header cannot ask for gigabytes.
pub const MAX_MAP_PIXELS: u64 = 50_000_000;

/// A number outside its allowed range; the message names the field, the value and the range.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RangeError {
    #[error("{field} is not a finite number ({value})")]
    NotFinite { field: String, value: f64 },
    #[error("{field} = {} is out of range: allowed {range}", number(*.value))]
    OutOfRange { field: String, value: f64, range: String },
}

/// `v` as a reader wants it in a message: 1e308 rather than 309 digits.
pub fn number(v: f64) -> String {
    if v != 0.0 && !(1e-4..1e6).contains(&v.abs()) {
        format!("{v:e}")
    } else {
        format!("{v}")
    }
}

/// Checks that `value` is finite and within `[lo, hi]`; `unit` is shown after the range.
pub fn check(field: &str, value: f64, lo: f64, hi: f64, unit: &str) -> Result<(), RangeError> {
    if !value.is_finite() {
        return Err(RangeError::NotFinite { field: field.into(), value });
    }
    if value < lo || value > hi {
        let unit = if unit.is_empty() { String::new() } else { format!(" {unit}") };
        return Err(RangeError::OutOfRange { field: field.into(), value, range: format!("{lo} ..= {hi}{unit}") });
    }
    Ok(())
}

/// A coordinate (m): |v| <= [`MAX_COORD`].
pub fn check_coord(field: &str, v: f64) -> Result<(), RangeError> {
    check(field, v, -MAX_COORD, MAX_COORD, "m")
}

/// A heading (rad): |v| <= [`MAX_YAW`].
pub fn check_yaw(field: &str, v: f64) -> Result<(), RangeError> {
    check(field, v, -MAX_YAW, MAX_YAW, "rad")
}

/// A scene time (s): |v| <= [`MAX_SCENE_TIME_S`].
pub fn check_scene_time(field: &str, v: f64) -> Result<(), RangeError> {
    check(field, v, -MAX_SCENE_TIME_S, MAX_SCENE_TIME_S, "s")
}

/// A pose: `{what}.x`, `{what}.y` coordinates and `{what}.yaw` a heading in range.
pub fn check_pose(what: &str, p: &crate::Pose) -> Result<(), RangeError> {
    check_coord(&format!("{what}.x"), p.x)?;
    check_coord(&format!("{what}.y"), p.y)?;
    check_yaw(&format!("{what}.yaw"), p.yaw)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn messages_name_the_field_the_value_and_the_range() {
        assert!(check_coord("goal.x", 3.0).is_ok());
        let e = check_coord("goal.x", 1e308).unwrap_err().to_string();
        assert_eq!(e, "goal.x = 1e308 is out of range: allowed -10000 ..= 10000 m");
        let e = check_yaw("start.yaw", f64::NAN).unwrap_err().to_string();
        assert_eq!(e, "start.yaw is not a finite number (NaN)");
        assert!(check_pose("start", &crate::Pose::new(1.0, 2.0, 1e308)).unwrap_err().to_string().contains("start.yaw = 1e308"));
        assert_eq!(number(-2.5e-7), "-2.5e-7");
        assert_eq!(number(0.86), "0.86");
        assert!(check_scene_time("--t0", 1e308).unwrap_err().to_string().contains("-3600 ..= 3600 s"));
    }
}
