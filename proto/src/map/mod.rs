//! Static maps: a set of obstacle polygons in the world frame, loaded from
//! * [`tpcap`] — the TPCAP parking-benchmark CSV the lab map is stored in;
//! * [`ros`] — ROS map_server maps (YAML + PGM occupancy grid, as Cartographer saves them),
//!   whose occupied cells are merged into rectangles.

pub mod ros;
pub mod tpcap;

use crate::limits::{self, MAX_NONCONVEX_VERTICES, MAX_POLYGON_VERTICES};
use serde::{Deserialize, Serialize};

/// A simple polygon, vertices in order (either orientation), implicitly closed.
pub type Polygon = Vec<[f64; 2]>;

/// The static obstacles of a scene.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct StaticMap {
    pub polygons: Vec<Polygon>,
}

/// Why a map could not be loaded or is unusable.
#[derive(Debug, thiserror::Error)]
pub enum MapError {
    #[error("cannot read map file {path}: {source}")]
    Io { path: String, source: std::io::Error },
    #[error("map file {path}: {msg}")]
    Format { path: String, msg: String },
    #[error("map polygon {index} is open or degenerate: {msg}")]
    BadPolygon { index: usize, msg: String },
}

impl StaticMap {
    /// Axis-aligned bounding box of all vertices: (x_min, y_min, x_max, y_max).
    pub fn extent(&self) -> Option<(f64, f64, f64, f64)> {
        let mut it = self.polygons.iter().flatten();
        let first = it.next()?;
        let mut e = (first[0], first[1], first[0], first[1]);
        for p in it {
            e = (e.0.min(p[0]), e.1.min(p[1]), e.2.max(p[0]), e.3.max(p[1]));
        }
        Some(e)
    }

    /// Check every polygon: at least 3 vertices, finite, non-zero area, no repeated consecutive
    /// vertices, not self-intersecting.
    pub fn validate(&self) -> Result<(), MapError> {
        for (index, poly) in self.polygons.iter().enumerate() {
            validate_polygon(poly).map_err(|msg| MapError::BadPolygon { index, msg })?;
        }
        Ok(())
    }
}

/// Signed area (positive for counter-clockwise).
pub fn signed_area(poly: &[[f64; 2]]) -> f64 {
    let n = poly.len();
    (0..n)
        .map(|i| {
            let (a, b) = (poly[i], poly[(i + 1) % n]);
            a[0] * b[1] - b[0] * a[1]
        })
        .sum::<f64>()
        / 2.0
}

/// True when the polygon is convex (collinear vertices allowed).
pub fn is_convex(poly: &[[f64; 2]]) -> bool {
    let n = poly.len();
    if n < 3 {
        return false;
    }
    let mut sign = 0.0f64;
    for i in 0..n {
        let (a, b, c) = (poly[i], poly[(i + 1) % n], poly[(i + 2) % n]);
        let cross = (b[0] - a[0]) * (c[1] - b[1]) - (b[1] - a[1]) * (c[0] - b[0]);
        if cross.abs() < 1e-12 {
            continue;
        }
        if sign == 0.0 {
            sign = cross.signum();
        } else if cross.signum() != sign {
            return false;
        }
    }
    true
}

fn segments_cross(p1: [f64; 2], p2: [f64; 2], q1: [f64; 2], q2: [f64; 2]) -> bool {
    let orient = |a: [f64; 2], b: [f64; 2], c: [f64; 2]| (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]);
    let (d1, d2) = (orient(q1, q2, p1), orient(q1, q2, p2));
    let (d3, d4) = (orient(p1, p2, q1), orient(p1, p2, q2));
    d1 * d2 < 0.0 && d3 * d4 < 0.0
}

/// True when the polygon is convex ([`is_convex`]) and winds once around its inside (its turns
/// add up to one full turn): such a polygon is simple, without the quadratic test of every pair
/// of edges (a pentagram turns the same way at every vertex but winds twice).
fn is_simple_convex(poly: &[[f64; 2]]) -> bool {
    if !is_convex(poly) {
        return false;
    }
    let n = poly.len();
    let turning: f64 = (0..n)
        .map(|i| {
            let (a, b, c) = (poly[i], poly[(i + 1) % n], poly[(i + 2) % n]);
            let (u, v) = ([b[0] - a[0], b[1] - a[1]], [c[0] - b[0], c[1] - b[1]]);
            (u[0] * v[1] - u[1] * v[0]).atan2(u[0] * v[0] + u[1] * v[1])
        })
        .sum();
    (turning.abs() - std::f64::consts::TAU).abs() < 1e-6
}

/// Validate one polygon; the error says what is wrong. At most [`MAX_POLYGON_VERTICES`]
/// vertices, each within [`crate::limits::MAX_COORD`]; a convex polygon is checked in linear time,
/// a non-convex one (at most [`MAX_NONCONVEX_VERTICES`] vertices) edge pair by edge pair.
pub fn validate_polygon(poly: &[[f64; 2]]) -> Result<(), String> {
    let n = poly.len();
    if n < 3 {
        return Err(format!("{n} vertices (a closed polygon needs at least 3)"));
    }
    if n > MAX_POLYGON_VERTICES {
        return Err(format!("{n} vertices, at most {MAX_POLYGON_VERTICES} are accepted"));
    }
    if poly.iter().flatten().any(|v| !v.is_finite()) {
        return Err("non-finite vertex".into());
    }
    for (j, v) in poly.iter().enumerate() {
        limits::check_coord(&format!("vertex {j} x"), v[0]).map_err(|e| e.to_string())?;
        limits::check_coord(&format!("vertex {j} y"), v[1]).map_err(|e| e.to_string())?;
    }
    for i in 0..n {
        let (a, b) = (poly[i], poly[(i + 1) % n]);
        if (a[0] - b[0]).hypot(a[1] - b[1]) < 1e-9 {
            return Err(format!("vertices {i} and {} coincide", (i + 1) % n));
        }
    }
    if !is_simple_convex(poly) {
        if n > MAX_NONCONVEX_VERTICES {
            return Err(format!(
                "{n} vertices and not convex: a non-convex polygon may have at most {MAX_NONCONVEX_VERTICES} (split it into smaller ones)"
            ));
        }
        for i in 0..n {
            for j in (i + 2)..n {
                if i == 0 && j == n - 1 {
                    continue;
                }
                if segments_cross(poly[i], poly[(i + 1) % n], poly[j], poly[(j + 1) % n]) {
                    return Err(format!("edges {i} and {j} cross (self-intersecting)"));
                }
            }
        }
    }
    if signed_area(poly).abs() < 1e-9 {
        return Err("zero area".into());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn polygon_checks() {
        let sq = vec![[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]];
        assert!(validate_polygon(&sq).is_ok());
        assert!(is_convex(&sq));
        assert!((signed_area(&sq) - 1.0).abs() < 1e-12);
        assert!(validate_polygon(&sq[..2]).unwrap_err().contains("at least 3"));
        let bow = vec![[0.0, 0.0], [1.0, 1.0], [1.0, 0.0], [0.0, 1.0]];
        assert!(validate_polygon(&bow).unwrap_err().contains("self-intersecting"));
        let l = vec![[0.0, 0.0], [2.0, 0.0], [2.0, 1.0], [1.0, 1.0], [1.0, 2.0], [0.0, 2.0]];
        assert!(validate_polygon(&l).is_ok());
        assert!(!is_convex(&l));
        // A pentagram turns the same way at every vertex but winds twice: not simple.
        let star: Vec<[f64; 2]> = (0..5).map(|k| {
            let a = std::f64::consts::TAU * (2 * k) as f64 / 5.0;
            [a.cos(), a.sin()]
        }).collect();
        assert!(is_convex(&star) && !is_simple_convex(&star));
        assert!(validate_polygon(&star).unwrap_err().contains("self-intersecting"));
        let far = vec![[0.0, 0.0], [1e308, 0.0], [0.0, 1.0]];
        assert_eq!(validate_polygon(&far).unwrap_err(), "vertex 1 x = 1e308 is out of range: allowed -10000 ..= 10000 m");
    }

    /// A regular polygon of `n` vertices, radius `r`, centred at (`cx`, `cy`).
    fn circle(n: usize, r: f64, cx: f64, cy: f64) -> Vec<[f64; 2]> {
        (0..n).map(|k| {
            let a = std::f64::consts::TAU * k as f64 / n as f64;
            [cx + r * a.cos(), cy + r * a.sin()]
        }).collect()
    }

    #[test]
    fn a_large_convex_polygon_is_checked_in_linear_time_and_a_large_non_convex_one_is_refused_at_once() {
        // 99,999 vertices (the most a TPCAP file may give): accepted at once (it took 41 s of
        // edge-pair tests before, and was refused).
        let big = circle(99_999, 0.5, 2.0, 2.0);
        let t = std::time::Instant::now();
        assert_eq!(validate_polygon(&big), Ok(()));
        assert!(t.elapsed().as_secs_f64() < 2.0, "{:?}", t.elapsed());
        // Non-convex: one vertex pulled in; refused with the reason, without the quadratic test.
        let mut dent = big.clone();
        dent[10] = [2.0, 2.0];
        let t = std::time::Instant::now();
        let e = validate_polygon(&dent).unwrap_err();
        assert!(e.contains("not convex") && e.contains("at most 5000"), "{e}");
        assert!(t.elapsed().as_secs_f64() < 2.0, "{:?}", t.elapsed());
        assert!(validate_polygon(&circle(MAX_POLYGON_VERTICES + 1, 0.5, 0.0, 0.0)).unwrap_err().contains("at most 100000"));
    }
}
