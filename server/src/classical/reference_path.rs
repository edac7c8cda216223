//! Reference paths: the geometric guides (from Hybrid A* with Reeds–Shepp expansions) that the MPC
//! of the paper's eq. (mpc) tracks when it generates demonstrations. A path is a sequence of poses
//! with the gear each is driven in; the gear changes are the gear-shift points.

use rstp_proto::Pose;
use serde::{Deserialize, Serialize};

/// Direction of travel (the shared type of `rstp_proto`).
pub use rstp_proto::Gear;

/// One pose of a reference path and the gear it is reached in.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PathPoint {
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
    pub gear: Gear,
}

impl PathPoint {
    pub fn pose(&self) -> Pose {
        Pose::new(self.x, self.y, self.yaw)
    }
}

/// A path from a start pose to a goal pose, densely sampled (a few centimetres apart).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct ReferencePath {
    pub points: Vec<PathPoint>,
}

impl ReferencePath {
    /// Total length (m).
    pub fn length(&self) -> f64 {
        self.points.windows(2).map(|w| (w[1].x - w[0].x).hypot(w[1].y - w[0].y)).sum()
    }

    /// Split at the gear shifts: each segment is driven in one gear. Consecutive segments share
    /// their boundary point (the shift point).
    pub fn segments(&self) -> Vec<&[PathPoint]> {
        let mut out = Vec::new();
        let mut start = 0;
        for i in 1..self.points.len() {
            if self.points[i].gear != self.points[i - 1].gear {
                // Points are labelled with the gear that reaches them: the shift happens at i - 1.
                out.push(&self.points[start..i]);
                start = i - 1;
            }
        }
        if self.points.len() > start + 1 || (self.points.len() == 1 && start == 0) {
            out.push(&self.points[start..]);
        }
        out
    }

    /// Number of gear shifts.
    pub fn gear_shifts(&self) -> usize {
        self.points.windows(2).filter(|w| w[0].gear != w[1].gear).count()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn segments_split_at_gear_changes() {
        let p = |x: f64, gear| PathPoint { x, y: 0.0, yaw: 0.0, gear };
        let path = ReferencePath {
            points: vec![
                p(0.0, Gear::Forward),
                p(0.1, Gear::Forward),
                p(0.2, Gear::Forward),
                p(0.1, Gear::Reverse),
                p(0.0, Gear::Reverse),
            ],
        };
        let s = path.segments();
        assert_eq!(s.len(), 2);
        assert_eq!(s[0].len(), 3);
        assert_eq!(s[1].len(), 3);
        assert_eq!(s[1][0].x, 0.2);
        assert_eq!(path.gear_shifts(), 1);
    }
}
