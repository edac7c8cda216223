//! The vehicle: F1TENTH parameters (from the authors' data generator, `../shared/maps/README.md`)
//! and its footprint, a rectangle about the rear-axle centre.

use crate::pose::Pose;
use serde::{Deserialize, Serialize};

/// Vehicle parameters. The reference point of every pose is the rear-axle centre.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Vehicle {
    /// Name, e.g. "f1tenth".
    pub name: String,
    /// Wheelbase l_w (m).
    pub wheelbase: f64,
    /// Front axle to front bumper (m).
    pub front_overhang: f64,
    /// Rear axle to rear bumper (m).
    pub rear_overhang: f64,
    /// Overall width (m).
    pub width: f64,
    /// Maximum steering angle |delta| (rad).
    pub max_steer: f64,
    /// Maximum steering rate |d delta / dt| (rad/s) of the actuator.
    pub max_steer_rate: f64,
    /// Maximum |acceleration| (m/s^2).
    pub max_accel: f64,
    /// Minimum (most negative, reverse) speed (m/s).
    pub min_speed: f64,
    /// Maximum forward speed (m/s).
    pub max_speed: f64,
}

impl Vehicle {
    /// The 1/10 F1TENTH car of the paper: wheelbase 0.319 m, overhangs 0.13 / 0.15 m, width 0.25 m,
    /// steering 0.4 rad, acceleration 2 m/s^2, speed -2.5 … 2.5 m/s. The steering-rate limit is not
    /// in the authors' settings; 3.2 rad/s is a typical F1TENTH servo (0.4 rad in 0.125 s).
    pub fn f1tenth() -> Self {
        Self {
            name: "f1tenth".into(),
            wheelbase: 0.319,
            front_overhang: 0.13,
            rear_overhang: 0.15,
            width: 0.25,
            max_steer: 0.4,
            max_steer_rate: 3.2,
            max_accel: 2.0,
            min_speed: -2.5,
            max_speed: 2.5,
        }
    }

    /// Look a vehicle up by name (the scene files name one).
    pub fn by_name(name: &str) -> Option<Self> {
        match name {
            "f1tenth" => Some(Self::f1tenth()),
            _ => None,
        }
    }

    /// Names accepted by [`Vehicle::by_name`].
    pub const KNOWN: &'static [&'static str] = &["f1tenth"];

    /// Length of the footprint (m).
    pub fn length(&self) -> f64 {
        self.rear_overhang + self.wheelbase + self.front_overhang
    }

    /// Distance from the rear axle to the footprint centre, along the heading (m).
    pub fn center_offset(&self) -> f64 {
        (self.wheelbase + self.front_overhang - self.rear_overhang) / 2.0
    }

    /// The centre of the footprint rectangle for a rear-axle pose.
    pub fn footprint_center(&self, pose: &Pose) -> Pose {
        let c = self.center_offset();
        Pose::new(pose.x + c * pose.yaw.cos(), pose.y + c * pose.yaw.sin(), pose.yaw)
    }

    /// The four corners of the footprint (counter-clockwise: rear-right, front-right, front-left,
    /// rear-left) for a rear-axle pose.
    pub fn footprint(&self, pose: &Pose) -> [[f64; 2]; 4] {
        let (s, c) = pose.yaw.sin_cos();
        let front = self.wheelbase + self.front_overhang;
        let rear = -self.rear_overhang;
        let hw = self.width / 2.0;
        let local = [[rear, -hw], [front, -hw], [front, hw], [rear, hw]];
        local.map(|[lx, ly]| [pose.x + c * lx - s * ly, pose.y + s * lx + c * ly])
    }

    /// Largest yaw rate the vehicle can reach at speed |v| (rad/s): |v| tan(delta_max) / l_w.
    pub fn max_yaw_rate(&self, speed: f64) -> f64 {
        speed.abs() * self.max_steer.tan() / self.wheelbase
    }

    /// Minimum turning radius of the rear axle (m).
    pub fn min_turning_radius(&self) -> f64 {
        self.wheelbase / self.max_steer.tan()
    }

    /// Check that the parameters are physically meaningful.
    pub fn validate(&self) -> Result<(), String> {
        let pos = [
            ("wheelbase", self.wheelbase),
            ("width", self.width),
            ("max_steer", self.max_steer),
            ("max_steer_rate", self.max_steer_rate),
            ("max_accel", self.max_accel),
            ("max_speed", self.max_speed),
        ];
        for (name, v) in pos {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!("vehicle {}: {name} must be a positive number, got {v}", self.name));
            }
        }
        for (name, v) in [("front_overhang", self.front_overhang), ("rear_overhang", self.rear_overhang)] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(format!("vehicle {}: {name} must be >= 0, got {v}", self.name));
            }
        }
        if !(self.min_speed.is_finite() && self.min_speed <= 0.0) {
            return Err(format!("vehicle {}: min_speed must be <= 0, got {}", self.name, self.min_speed));
        }
        if self.max_steer >= std::f64::consts::FRAC_PI_2 {
            return Err(format!("vehicle {}: max_steer must be below pi/2", self.name));
        }
        Ok(())
    }
}

impl Default for Vehicle {
    fn default() -> Self {
        Self::f1tenth()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn footprint_spans_the_documented_extent() {
        let v = Vehicle::f1tenth();
        let fp = v.footprint(&Pose::new(0.0, 0.0, 0.0));
        assert!((fp[0][0] + 0.15).abs() < 1e-12);
        assert!((fp[1][0] - 0.449).abs() < 1e-12);
        assert!((fp[2][1] - 0.125).abs() < 1e-12);
        assert!((v.length() - 0.599).abs() < 1e-12);
        // Rotated by 90 degrees the car points along +y.
        let fp = v.footprint(&Pose::new(1.0, 2.0, std::f64::consts::FRAC_PI_2));
        assert!((fp[1][1] - 2.449).abs() < 1e-9 && (fp[1][0] - 1.125).abs() < 1e-9);
        let c = v.footprint_center(&Pose::new(0.0, 0.0, 0.0));
        assert!((c.x - 0.1495).abs() < 1e-12);
    }

    #[test]
    fn known_vehicle_and_validation() {
        assert!(Vehicle::by_name("f1tenth").is_some());
        assert!(Vehicle::by_name("truck").is_none());
        let mut v = Vehicle::f1tenth();
        assert!(v.validate().is_ok());
        v.wheelbase = -1.0;
        assert!(v.validate().unwrap_err().contains("wheelbase"));
    }
}
