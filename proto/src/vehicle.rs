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

    /// Check that the parameters are physically meaningful and within the ranges of
    /// [`crate::limits`] (a 1e200 m wheelbase would overflow the collision tests); the error names
    /// the field, its value and the allowed range.
    pub fn validate(&self) -> Result<(), String> {
        use crate::limits::{check, MAX_ACCEL, MAX_SPEED, MAX_STEER_RATE, MAX_VEHICLE_SIZE, MIN_VEHICLE_SIZE};
        let name = &self.name;
        let field = |f: &str| format!("vehicle {name}: {f}");
        let fields = [
            ("wheelbase", self.wheelbase, MIN_VEHICLE_SIZE, MAX_VEHICLE_SIZE, "m"),
            ("width", self.width, MIN_VEHICLE_SIZE, MAX_VEHICLE_SIZE, "m"),
            ("front_overhang", self.front_overhang, 0.0, MAX_VEHICLE_SIZE, "m"),
            ("rear_overhang", self.rear_overhang, 0.0, MAX_VEHICLE_SIZE, "m"),
            ("max_steer_rate", self.max_steer_rate, 0.0, MAX_STEER_RATE, "rad/s"),
            ("max_accel", self.max_accel, 0.0, MAX_ACCEL, "m/s^2"),
            ("max_speed", self.max_speed, 0.0, MAX_SPEED, "m/s"),
            ("min_speed", self.min_speed, -MAX_SPEED, 0.0, "m/s"),
            ("max_steer", self.max_steer, 0.0, std::f64::consts::FRAC_PI_2, "rad"),
        ];
        for (f, v, lo, hi, unit) in fields {
            check(&field(f), v, lo, hi, unit).map_err(|e| e.to_string())?;
        }
        for (f, v) in [
            ("max_steer", self.max_steer),
            ("max_steer_rate", self.max_steer_rate),
            ("max_accel", self.max_accel),
            ("max_speed", self.max_speed),
        ] {
            if v <= 0.0 {
                return Err(format!("vehicle {name}: {f} must be a positive number, got {v}"));
            }
        }
        if self.max_steer >= std::f64::consts::FRAC_PI_2 {
            return Err(format!("vehicle {name}: max_steer must be below pi/2, got {}", self.max_steer));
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
        // Absurd sizes are refused with the field, the value and the range (a 1e200 m wheelbase
        // overflowed the collision tests and passed).
        for wb in [1e200, 1e308, 21.0] {
            let e = Vehicle { wheelbase: wb, ..Vehicle::f1tenth() }.validate().unwrap_err();
            assert!(e.contains(&format!("wheelbase = {} is out of range", crate::limits::number(wb))) && e.contains("0.001 ..= 20 m"), "{e}");
        }
        let e = Vehicle { max_speed: 1e300, ..Vehicle::f1tenth() }.validate().unwrap_err();
        assert!(e.contains("max_speed = 1e300"), "{e}");
        let e = Vehicle { max_accel: 0.0, ..Vehicle::f1tenth() }.validate().unwrap_err();
        assert!(e.contains("max_accel must be a positive number"), "{e}");
    }
}
