//! The arc-length parameterised reference `p_ref(s)` of one gear segment, and the horizon
//! reference `s_k = s_{k-1} + Ts * v_k` of eq. (mpc).
//!
//! The segment is the polyline through its points; `p_ref(s)` interpolates linearly in
//! position and in heading (along the wrapped heading difference), and saturates at both ends.
//! Near the segment's end the reference speed ramps down, `v_k = min(|v_ref|, sqrt(2 b (L - s_{k-1})))`
//! with `b = stop_decel`, and `s_k` saturates at `L`, so the reference comes to rest exactly at the
//! end point. `scripts/mpc_reference/mpc_ipopt.py` implements the same rules.

use crate::classical::reference_path::PathPoint;
use rstp_proto::pose::wrap_angle;
use rstp_proto::Pose;

/// A gear segment with its cumulative arc length.
#[derive(Debug, Clone, PartialEq)]
pub struct ArcPath {
    poses: Vec<Pose>,
    cum: Vec<f64>,
}

/// Why a segment cannot be a reference.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ArcPathError {
    #[error("the reference segment has no points")]
    Empty,
    #[error("reference point {0} is not finite")]
    NotFinite(usize),
}

impl ArcPath {
    pub fn new(points: &[PathPoint]) -> Result<Self, ArcPathError> {
        Self::from_poses(points.iter().map(PathPoint::pose).collect())
    }

    pub fn from_poses(poses: Vec<Pose>) -> Result<Self, ArcPathError> {
        if poses.is_empty() {
            return Err(ArcPathError::Empty);
        }
        if let Some(i) = poses.iter().position(|p| !p.is_finite()) {
            return Err(ArcPathError::NotFinite(i));
        }
        let mut cum = Vec::with_capacity(poses.len());
        let mut s = 0.0;
        cum.push(0.0);
        for w in poses.windows(2) {
            s += (w[1].x - w[0].x).hypot(w[1].y - w[0].y);
            cum.push(s);
        }
        Ok(Self { poses, cum })
    }

    /// Total length L (m).
    pub fn length(&self) -> f64 {
        self.cum.last().copied().unwrap_or(0.0)
    }

    /// First and last pose.
    pub fn start(&self) -> Pose {
        self.poses[0]
    }
    pub fn end(&self) -> Pose {
        self.poses[self.poses.len() - 1]
    }

    /// `p_ref(s)`, `s` clamped to `[0, L]`.
    pub fn pose_at(&self, s: f64) -> Pose {
        let n = self.poses.len();
        if n == 1 {
            return self.poses[0];
        }
        let s = s.clamp(0.0, self.length());
        // Last piece whose start is <= s.
        let i = self
            .cum
            .partition_point(|&c| c <= s)
            .saturating_sub(1)
            .min(n - 2);
        let (a, b) = (self.poses[i], self.poses[i + 1]);
        let len = self.cum[i + 1] - self.cum[i];
        if len <= 1e-12 {
            return b;
        }
        let t = ((s - self.cum[i]) / len).clamp(0.0, 1.0);
        Pose::new(
            a.x + t * (b.x - a.x),
            a.y + t * (b.y - a.y),
            a.yaw + t * wrap_angle(b.yaw - a.yaw),
        )
    }

    /// Arc length of the point of the polyline nearest to `(x, y)`. With `hint` (the previous
    /// `s_cur`) only the pieces overlapping `[hint - back, hint + ahead]` are searched, so a
    /// segment that comes back near itself cannot make the index jump. Ties go to the smaller `s`.
    pub fn project(&self, x: f64, y: f64, hint: Option<(f64, f64, f64)>) -> f64 {
        let n = self.poses.len();
        if n == 1 {
            return 0.0;
        }
        let (lo, hi) = match hint {
            Some((h, back, ahead)) => (h - back, h + ahead),
            None => (f64::NEG_INFINITY, f64::INFINITY),
        };
        let mut best = (f64::INFINITY, 0.0);
        for i in 0..n - 1 {
            if self.cum[i + 1] < lo || self.cum[i] > hi {
                continue;
            }
            let (a, b) = (self.poses[i], self.poses[i + 1]);
            let (dx, dy) = (b.x - a.x, b.y - a.y);
            let len2 = dx * dx + dy * dy;
            let t = if len2 <= 1e-24 {
                0.0
            } else {
                (((x - a.x) * dx + (y - a.y) * dy) / len2).clamp(0.0, 1.0)
            };
            let (px, py) = (a.x + t * dx, a.y + t * dy);
            let d2 = (x - px).powi(2) + (y - py).powi(2);
            if d2 < best.0 {
                best = (d2, self.cum[i] + t * (self.cum[i + 1] - self.cum[i]));
            }
        }
        if best.0.is_finite() {
            best.1
        } else {
            // The window missed every piece (hint outside the path): search everything.
            self.project(x, y, None)
        }
    }

    /// The horizon reference: `n` arc lengths `s_1..s_n` from `s_0 = s_cur` and the reference
    /// speeds `v_1..v_n` (unsigned) that produced them.
    pub fn horizon(
        &self,
        s_cur: f64,
        speed: f64,
        ts: f64,
        n: usize,
        stop_decel: f64,
    ) -> (Vec<f64>, Vec<f64>) {
        let l = self.length();
        let mut s = s_cur.clamp(0.0, l);
        let mut ss = Vec::with_capacity(n);
        let mut vs = Vec::with_capacity(n);
        for _ in 0..n {
            let v = speed
                .abs()
                .min((2.0 * stop_decel * (l - s).max(0.0)).sqrt());
            s = (s + ts * v).min(l);
            ss.push(s);
            vs.push(v);
        }
        (ss, vs)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::classical::reference_path::Gear;

    fn line(n: usize, step: f64) -> Vec<PathPoint> {
        (0..n)
            .map(|i| PathPoint {
                x: i as f64 * step,
                y: 0.0,
                yaw: 0.0,
                gear: Gear::Forward,
            })
            .collect()
    }

    #[test]
    fn interpolation_and_projection() {
        let p = ArcPath::new(&line(11, 0.1)).unwrap();
        assert!((p.length() - 1.0).abs() < 1e-12);
        let q = p.pose_at(0.35);
        assert!((q.x - 0.35).abs() < 1e-12 && q.y == 0.0);
        assert_eq!(p.pose_at(5.0), p.end());
        assert_eq!(p.pose_at(-1.0), p.start());
        assert!((p.project(0.42, 0.3, None) - 0.42).abs() < 1e-12);
        assert!((p.project(0.42, 0.3, Some((0.4, 0.1, 0.1))) - 0.42).abs() < 1e-12);
        assert!((p.project(2.0, 0.0, None) - 1.0).abs() < 1e-12);
    }

    #[test]
    fn heading_interpolates_across_the_wrap() {
        let pts = vec![
            PathPoint {
                x: 0.0,
                y: 0.0,
                yaw: 3.1,
                gear: Gear::Forward,
            },
            PathPoint {
                x: -0.1,
                y: 0.0,
                yaw: -3.1,
                gear: Gear::Forward,
            },
        ];
        let p = ArcPath::new(&pts).unwrap();
        let mid = p.pose_at(0.05);
        assert!(
            (wrap_angle(mid.yaw) - std::f64::consts::PI).abs() < 1e-9,
            "{}",
            mid.yaw
        );
    }

    #[test]
    fn horizon_comes_to_rest_at_the_end() {
        let p = ArcPath::new(&line(11, 0.1)).unwrap();
        let (s, v) = p.horizon(0.0, 1.1, 0.1, 20, 1.0);
        assert_eq!(s.len(), 20);
        assert!((v[0] - 1.1).abs() < 1e-12);
        assert!(s.windows(2).all(|w| w[1] >= w[0]));
        assert!((s[19] - 1.0).abs() < 1e-12);
        assert_eq!(*v.last().unwrap(), 0.0);
    }
}
