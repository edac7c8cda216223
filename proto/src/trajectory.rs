//! Timed trajectories.
//!
//! The JSON form (read by `rstp-onboard track`, written by `rstp-server plan`) is a list of points
//! `{"t": s, "x": m, "y": m, "yaw": rad, "v": m/s}` — `v` signed, negative in reverse gear — either
//! bare (`[...]`) or under a `"trajectory"` key (`{"trajectory": [...], ...}`, the `plan --json`
//! output), so the planner's output can be fed to the tracker as it is.

use crate::pose::{wrap_angle, Pose};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Direction of travel (gear) of a trajectory or path segment.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Gear {
    Forward,
    Reverse,
}

impl Gear {
    /// +1 forward, -1 reverse.
    pub fn sign(self) -> f64 {
        match self {
            Gear::Forward => 1.0,
            Gear::Reverse => -1.0,
        }
    }
}

/// One point of a trajectory.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct TrajPoint {
    /// Time from the start of the trajectory (s).
    pub t: f64,
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
    /// Signed speed (m/s), negative in reverse.
    pub v: f64,
}

impl TrajPoint {
    pub fn pose(&self) -> Pose {
        Pose::new(self.x, self.y, self.yaw)
    }
}

/// A timed trajectory with strictly increasing times.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(transparent)]
pub struct Trajectory {
    pub points: Vec<TrajPoint>,
}

/// Why a trajectory was rejected.
#[derive(Debug, thiserror::Error)]
pub enum TrajectoryError {
    #[error("cannot read trajectory file {path}: {source}")]
    Io { path: String, source: std::io::Error },
    #[error("trajectory JSON is malformed: {0} (expected a list of {{t, x, y, yaw, v}} or an object with a \"trajectory\" list)")]
    Json(#[from] serde_json::Error),
    #[error("trajectory has {0} points; at least 2 are needed")]
    TooShort(usize),
    #[error("trajectory point {0} has a non-finite value")]
    NotFinite(usize),
    #[error("trajectory times must increase strictly (point {0})")]
    TimeNotIncreasing(usize),
    #[error("trajectory point {index}: {source}")]
    OutOfRange { index: usize, source: crate::limits::RangeError },
}

#[derive(Deserialize)]
#[serde(untagged)]
enum TrajectoryFile {
    Bare(Vec<TrajPoint>),
    Wrapped { trajectory: Vec<TrajPoint> },
}

/// A point's numbers within [`crate::limits`] (those of the plan messages): t, x, y, yaw, v.
fn check_point(p: &TrajPoint) -> Result<(), crate::limits::RangeError> {
    use crate::limits::{check, check_coord, check_yaw, MAX_SPEED, MAX_TRAJECTORY_TIME_S};
    check("t", p.t, -MAX_TRAJECTORY_TIME_S, MAX_TRAJECTORY_TIME_S, "s")?;
    check_coord("x", p.x)?;
    check_coord("y", p.y)?;
    check_yaw("yaw", p.yaw)?;
    check("v", p.v, -MAX_SPEED, MAX_SPEED, "m/s")
}

impl Trajectory {
    pub fn new(points: Vec<TrajPoint>) -> Self {
        Self { points }
    }

    pub fn len(&self) -> usize {
        self.points.len()
    }

    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// Duration from the first to the last point (s).
    pub fn duration(&self) -> f64 {
        match (self.points.first(), self.points.last()) {
            (Some(a), Some(b)) => b.t - a.t,
            _ => 0.0,
        }
    }

    /// Check finiteness, length and time ordering.
    pub fn validate(&self) -> Result<(), TrajectoryError> {
        if self.points.len() < 2 {
            return Err(TrajectoryError::TooShort(self.points.len()));
        }
        for (i, p) in self.points.iter().enumerate() {
            if ![p.t, p.x, p.y, p.yaw, p.v].iter().all(|v| v.is_finite()) {
                return Err(TrajectoryError::NotFinite(i));
            }
            check_point(p).map_err(|source| TrajectoryError::OutOfRange { index: i, source })?;
            if i > 0 && p.t <= self.points[i - 1].t {
                return Err(TrajectoryError::TimeNotIncreasing(i));
            }
        }
        Ok(())
    }

    /// Parse the JSON form (bare list or `{"trajectory": [...]}`) and validate it.
    pub fn from_json(s: &str) -> Result<Self, TrajectoryError> {
        let file: TrajectoryFile = serde_json::from_str(s)?;
        let points = match file {
            TrajectoryFile::Bare(p) | TrajectoryFile::Wrapped { trajectory: p } => p,
        };
        let traj = Self { points };
        traj.validate()?;
        Ok(traj)
    }

    /// Read and validate a trajectory JSON file.
    pub fn load(path: &Path) -> Result<Self, TrajectoryError> {
        let s = std::fs::read_to_string(path)
            .map_err(|source| TrajectoryError::Io { path: path.display().to_string(), source })?;
        Self::from_json(&s)
    }

    /// The bare-list JSON form.
    pub fn to_json(&self) -> String {
        // Serialising plain f64 structs cannot fail; NaN becomes null, which `validate` rejects on read.
        serde_json::to_string_pretty(&self.points).unwrap_or_else(|_| "[]".into())
    }

    /// Build a trajectory from the model's state form `[x, y, cos phi, sin phi]` sampled every `dt`.
    /// The heading is `atan2(sin, cos)`, unwrapped to be continuous; the signed speed at point `j`
    /// is the displacement to point `j + 1` projected on the heading, over `dt` (the last point
    /// gets the speed 0: trajectories end at rest).
    pub fn from_states(x: &[f64], y: &[f64], cos: &[f64], sin: &[f64], dt: f64) -> Self {
        let n = x.len().min(y.len()).min(cos.len()).min(sin.len());
        let mut points = Vec::with_capacity(n);
        let mut prev_yaw: Option<f64> = None;
        for j in 0..n {
            let raw = sin[j].atan2(cos[j]);
            let yaw = match prev_yaw {
                Some(p) => p + wrap_angle(raw - p),
                None => raw,
            };
            prev_yaw = Some(yaw);
            let v = if j + 1 < n {
                let (dx, dy) = (x[j + 1] - x[j], y[j + 1] - y[j]);
                (dx * yaw.cos() + dy * yaw.sin()) / dt
            } else {
                0.0
            };
            points.push(TrajPoint { t: j as f64 * dt, x: x[j], y: y[j], yaw, v });
        }
        Self { points }
    }

    /// Poses of the points.
    pub fn poses(&self) -> Vec<Pose> {
        self.points.iter().map(TrajPoint::pose).collect()
    }

    /// Total path length (m).
    pub fn path_length(&self) -> f64 {
        self.points.windows(2).map(|w| (w[1].x - w[0].x).hypot(w[1].y - w[0].y)).sum()
    }

    /// Pose at time `t`, linearly interpolated (heading along the shorter arc), clamped to the ends.
    pub fn sample(&self, t: f64) -> Option<TrajPoint> {
        let first = self.points.first()?;
        let last = self.points.last()?;
        if t <= first.t {
            return Some(*first);
        }
        if t >= last.t {
            return Some(*last);
        }
        let i = self.points.partition_point(|p| p.t <= t).saturating_sub(1);
        let (a, b) = (self.points[i], self.points[(i + 1).min(self.points.len() - 1)]);
        let s = if b.t > a.t { (t - a.t) / (b.t - a.t) } else { 0.0 };
        Some(TrajPoint {
            t,
            x: a.x + s * (b.x - a.x),
            y: a.y + s * (b.y - a.y),
            yaw: a.yaw + s * wrap_angle(b.yaw - a.yaw),
            v: a.v + s * (b.v - a.v),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn json_roundtrip_bare_and_wrapped() {
        let t = Trajectory::from_states(&[0.0, 0.1, 0.2], &[0.0; 3], &[1.0; 3], &[0.0; 3], 0.1);
        let s = t.to_json();
        let back = Trajectory::from_json(&s).unwrap();
        assert_eq!(back, t);
        let wrapped = format!("{{\"status\": \"ok\", \"trajectory\": {s}}}");
        assert_eq!(Trajectory::from_json(&wrapped).unwrap(), t);
    }

    #[test]
    fn rejects_bad_trajectories() {
        assert!(matches!(Trajectory::from_json("{"), Err(TrajectoryError::Json(_))));
        assert!(matches!(
            Trajectory::from_json(r#"[{"t":0,"x":0,"y":0,"yaw":0,"v":0}]"#),
            Err(TrajectoryError::TooShort(1))
        ));
        assert!(matches!(
            Trajectory::from_json(r#"[{"t":0,"x":0,"y":0,"yaw":0,"v":0},{"t":0,"x":1,"y":0,"yaw":0,"v":0}]"#),
            Err(TrajectoryError::TimeNotIncreasing(1))
        ));
        assert!(matches!(
            Trajectory::from_json(r#"[{"t":0,"x":0,"y":0,"yaw":0,"v":0},{"t":1,"x":null,"y":0,"yaw":0,"v":0}]"#),
            Err(TrajectoryError::Json(_))
        ));
        // Absurd numbers are refused with the point, the field and the range (`rstp-onboard
        // track` drove a trajectory with x = 1e308).
        let e = Trajectory::from_json(r#"[{"t":0,"x":0,"y":0,"yaw":0,"v":0},{"t":1,"x":1e308,"y":0,"yaw":0,"v":0}]"#).unwrap_err();
        assert_eq!(e.to_string(), "trajectory point 1: x = 1e308 is out of range: allowed -10000 ..= 10000 m");
        let e = Trajectory::from_json(r#"[{"t":0,"x":0,"y":0,"yaw":0,"v":0},{"t":1,"x":0,"y":0,"yaw":0,"v":300}]"#).unwrap_err();
        assert!(e.to_string().contains("v = 300 is out of range"), "{e}");
    }

    #[test]
    fn from_states_signs_speed_and_unwraps_heading() {
        // Backing up along +x while facing -x... no: facing +x and moving to -x is reverse.
        let x = [0.0, -0.1, -0.2];
        let t = Trajectory::from_states(&x, &[0.0; 3], &[1.0; 3], &[0.0; 3], 0.1);
        assert!((t.points[0].v + 1.0).abs() < 1e-12);
        assert_eq!(t.points[2].v, 0.0);
        // Heading crossing pi stays continuous.
        let yaw = [3.1f64, 3.2, 3.3];
        let t = Trajectory::from_states(
            &[0.0; 3],
            &[0.0; 3],
            &yaw.map(f64::cos),
            &yaw.map(f64::sin),
            0.1,
        );
        assert!((t.points[2].yaw - 3.3).abs() < 1e-9);
    }

    #[test]
    fn sample_interpolates() {
        let t = Trajectory::from_states(&[0.0, 1.0], &[0.0, 2.0], &[1.0; 2], &[0.0; 2], 1.0);
        let p = t.sample(0.5).unwrap();
        assert!((p.x - 0.5).abs() < 1e-12 && (p.y - 1.0).abs() < 1e-12);
        assert_eq!(t.sample(5.0).unwrap().x, 1.0);
    }
}
