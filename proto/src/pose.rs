//! Planar poses in the world frame (metres, radians) and angle helpers.

use serde::{Deserialize, Serialize};
use std::f64::consts::PI;

/// A planar pose: position of the rear-axle centre and heading.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
pub struct Pose {
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
}

impl Pose {
    pub const fn new(x: f64, y: f64, yaw: f64) -> Self {
        Self { x, y, yaw }
    }

    /// True when every component is a finite number.
    pub fn is_finite(&self) -> bool {
        self.x.is_finite() && self.y.is_finite() && self.yaw.is_finite()
    }

    /// Euclidean distance between the positions.
    pub fn distance(&self, other: &Pose) -> f64 {
        (self.x - other.x).hypot(self.y - other.y)
    }

    /// Absolute heading difference in [0, pi].
    pub fn yaw_error(&self, other: &Pose) -> f64 {
        wrap_angle(self.yaw - other.yaw).abs()
    }

    /// Parse "X,Y,YAW" (as the CLIs take it).
    pub fn parse_csv(s: &str) -> Result<Pose, String> {
        let parts: Vec<&str> = s.split(',').map(str::trim).collect();
        if parts.len() != 3 {
            return Err(format!("expected X,Y,YAW, got {s:?}"));
        }
        let mut v = [0.0; 3];
        for (slot, p) in v.iter_mut().zip(&parts) {
            *slot = p.parse::<f64>().map_err(|e| format!("{p:?} in {s:?} is not a number: {e}"))?;
        }
        let pose = Pose::new(v[0], v[1], v[2]);
        if !pose.is_finite() {
            return Err(format!("pose {s:?} is not finite"));
        }
        crate::limits::check_pose("pose", &pose).map_err(|e| format!("{s:?}: {e}"))?;
        Ok(pose)
    }
}

/// Wrap an angle into (-pi, pi].
pub fn wrap_angle(a: f64) -> f64 {
    let mut r = (a + PI).rem_euclid(2.0 * PI) - PI;
    if r <= -PI {
        r += 2.0 * PI;
    }
    r
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wrap_angle_range() {
        assert!((wrap_angle(3.0 * PI) - PI).abs() < 1e-12);
        assert!((wrap_angle(-PI) - PI).abs() < 1e-12);
        assert!((wrap_angle(0.5) - 0.5).abs() < 1e-12);
        assert!((wrap_angle(-7.0) - (-7.0 + 2.0 * PI)).abs() < 1e-12);
    }

    #[test]
    fn parse_pose() {
        let p = Pose::parse_csv("1.5, -2,0.25").unwrap();
        assert_eq!(p, Pose::new(1.5, -2.0, 0.25));
        assert!(Pose::parse_csv("1,2").is_err());
        assert!(Pose::parse_csv("1,2,nan").is_err());
        assert!(Pose::parse_csv("1,x,0").is_err());
        // In range (a start yaw of 1e308 was accepted).
        assert_eq!(Pose::parse_csv("0.86,0.03,1e308").unwrap_err(), "\"0.86,0.03,1e308\": pose.yaw = 1e308 is out of range: allowed -100 ..= 100 rad");
        assert!(Pose::parse_csv("2e4,0,0").unwrap_err().contains("pose.x = 20000"));
    }
}
