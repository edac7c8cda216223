//! The TPCAP parking-benchmark CSV format of the lab map (`maps/map414diffuser.csv`):
//! one line `x0, y0, theta0, xf, yf, thetaf, N, n_1 … n_N`, then for each obstacle `i` its `n_i`
//! vertices `x, y, x, y, …`.

use super::{MapError, StaticMap};
use crate::limits;
use crate::pose::Pose;
use std::path::Path;

/// A parsed TPCAP file: the start and goal stored in it and the obstacle polygons.
#[derive(Debug, Clone)]
pub struct TpcapMap {
    pub start: Pose,
    pub goal: Pose,
    pub map: StaticMap,
}

impl TpcapMap {
    /// The authors' planning bounds for this map, computed from the *stored* start and goal:
    /// `x in [min(x0,xf) - 1.5, max(x0,xf) + 2]`, `y in [min(y0,yf) - 1.5, max(y0,yf) + 2.5]`.
    pub fn authors_bounds(&self) -> [f64; 4] {
        let (s, g) = (self.start, self.goal);
        [s.x.min(g.x) - 1.5, s.y.min(g.y) - 1.5, s.x.max(g.x) + 2.0, s.y.max(g.y) + 2.5]
    }
}

/// Parse TPCAP CSV text. `path` only labels errors.
pub fn parse(text: &str, path: &str) -> Result<TpcapMap, MapError> {
    let err = |msg: String| MapError::Format { path: path.to_string(), msg };
    let nums: Vec<f64> = text
        .split(|c: char| c == ',' || c.is_whitespace())
        .filter(|s| !s.is_empty())
        .enumerate()
        .map(|(i, s)| s.parse::<f64>().map_err(|e| err(format!("field {i} ({s:?}) is not a number: {e}"))))
        .collect::<Result<_, _>>()?;
    if nums.len() < 7 {
        return Err(err(format!("{} fields; the header needs 7 (x0, y0, theta0, xf, yf, thetaf, N)", nums.len())));
    }
    // The stored start and goal set the authors' bounds: a NaN or 1e308 there would make the
    // bounds unusable (and be blamed on the scene's start).
    for (i, name) in ["x0", "y0", "theta0", "xf", "yf", "thetaf"].into_iter().enumerate() {
        let field = format!("header field {name}");
        let checked = if name.starts_with("theta") { limits::check_yaw(&field, nums[i]) } else { limits::check_coord(&field, nums[i]) };
        checked.map_err(|e| err(e.to_string()))?;
    }
    let start = Pose::new(nums[0], nums[1], nums[2]);
    let goal = Pose::new(nums[3], nums[4], nums[5]);
    let n = nums[6];
    if !(n >= 0.0 && n.fract() == 0.0 && n < 100_000.0) {
        return Err(err(format!("obstacle count N = {n} is not a non-negative integer")));
    }
    let n = n as usize;
    if nums.len() < 7 + n {
        return Err(err(format!("N = {n} obstacles but only {} vertex counts", nums.len() - 7)));
    }
    let counts: Vec<usize> = nums[7..7 + n]
        .iter()
        .enumerate()
        .map(|(i, &c)| {
            if c >= 0.0 && c.fract() == 0.0 && c < 100_000.0 {
                Ok(c as usize)
            } else {
                Err(err(format!("vertex count of obstacle {i} is {c}, not a non-negative integer")))
            }
        })
        .collect::<Result<_, _>>()?;
    let needed: usize = counts.iter().map(|c| 2 * c).sum();
    let coords = &nums[7 + n..];
    if coords.len() != needed {
        return Err(err(format!(
            "the vertex counts need {needed} coordinates but the file has {} (truncated or extra data)",
            coords.len()
        )));
    }
    let mut polygons = Vec::with_capacity(n);
    let mut k = 0;
    for c in counts {
        polygons.push((0..c).map(|j| [coords[k + 2 * j], coords[k + 2 * j + 1]]).collect());
        k += 2 * c;
    }
    let map = StaticMap { polygons };
    map.validate()?;
    Ok(TpcapMap { start, goal, map })
}

/// Read and parse a TPCAP CSV file.
pub fn load(path: &Path) -> Result<TpcapMap, MapError> {
    let text = std::fs::read_to_string(path)
        .map_err(|source| MapError::Io { path: path.display().to_string(), source })?;
    parse(&text, &path.display().to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lab_map() -> TpcapMap {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../maps/map414diffuser.csv");
        load(&path).unwrap()
    }

    #[test]
    fn lab_map_has_thirteen_obstacles() {
        let m = lab_map();
        assert_eq!(m.map.polygons.len(), 13);
        assert!(m.map.polygons[..12].iter().all(|p| p.len() == 4));
        assert_eq!(m.map.polygons[12].len(), 5);
        assert!((m.start.x - 0.06153).abs() < 1e-9);
        let b = m.authors_bounds();
        assert!((b[0] - (0.06153 - 1.5)).abs() < 1e-9);
        assert!((b[3] - (3.35574 + 2.5)).abs() < 1e-9);
    }

    #[test]
    fn malformed_files_are_rejected_with_a_reason() {
        let e = parse("0,0,0,1,1,0,1,4,0,0,1,0,1", "x.csv").unwrap_err().to_string();
        assert!(e.contains("truncated"), "{e}");
        let e = parse("0,0,0,1,1,0,1,2,0,0,1,0", "x.csv").unwrap_err().to_string();
        assert!(e.contains("open or degenerate"), "{e}");
        let e = parse("0,0,0,1,abc", "x.csv").unwrap_err().to_string();
        assert!(e.contains("not a number"), "{e}");
        let e = parse("0,0,0", "x.csv").unwrap_err().to_string();
        assert!(e.contains("header"), "{e}");
        // The header's start and goal: a NaN or an absurd number is named (it used to surface as
        // "start lies outside the bounds").
        let e = parse("NaN,0,0,1,1,0,0", "x.csv").unwrap_err().to_string();
        assert!(e.contains("header field x0 is not a finite number"), "{e}");
        let e = parse("0,0,0,1,1e308,0,0", "x.csv").unwrap_err().to_string();
        assert!(e.contains("header field yf = 1e308 is out of range: allowed -10000 ..= 10000 m"), "{e}");
        let e = parse("0,0,0,1,1,1e308,0", "x.csv").unwrap_err().to_string();
        assert!(e.contains("header field thetaf = 1e308"), "{e}");
        // A vertex out of range.
        let e = parse("0,0,0,1,1,0,1,3,0,0,1e308,0,0,1", "x.csv").unwrap_err().to_string();
        assert!(e.contains("vertex 1") && e.contains("1e308"), "{e}");
    }
}
