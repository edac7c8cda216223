//! ROS map_server maps: a YAML file plus an occupancy image (PGM, P5 binary or P2 ASCII, or PNG),
//! as Cartographer's and nav2's map savers write them:
//!
//! ```yaml
//! image: small_room.pgm          # relative to the YAML file
//! resolution: 0.05               # m per cell
//! origin: [-1.0, -0.5, 0.0]      # world pose of the lower-left corner of the image: x, y, yaw
//! negate: 0                      # 0/1 (or false/true)
//! occupied_thresh: 0.65
//! free_thresh: 0.196
//! mode: trinary                  # optional: trinary (default), scale or raw
//! ```
//!
//! # Cell semantics (map_server's)
//! A pixel's value `c` is the mean of its colour channels (alpha ignored). With `negate: 0` the
//! occupancy probability is `p = (255 - c) / 255` (dark = occupied), with `negate: 1` it is
//! `p = c / 255`. A cell is *occupied* when `p > occupied_thresh`, *free* when
//! `p < free_thresh`, and *unknown* otherwise. In `raw` mode the value is the occupancy itself:
//! `0..=100` is compared as `p = c / 100` against the thresholds, anything else (255 is
//! map_server's "-1") is unknown.
//!
//! **Unknown cells are obstacles by default**: a car must not drive into space nobody has seen
//! (and Cartographer leaves everything outside the scanned area unknown). [`LoadOptions`] can turn
//! that off. In `scale` mode the in-between cells carry a probability rather than "unknown"; they
//! are treated the same way (not confidently free).
//!
//! # Geometry
//! Image row 0 is the *top* of the map: cell (col, row) covers `x in origin.x + col*res ..+res`,
//! `y in origin.y + (height-1-row)*res ..+res` in the grid frame, which is rotated by the origin yaw
//! about the origin point (map_server's convention; the yaw is almost always 0).
//!
//! Obstacle cells are merged into rectangles: horizontal runs of obstacle cells per row, then
//! vertically adjacent runs with the same columns greedily stacked into taller rectangles, so a
//! straight wall becomes one rectangle. Each rectangle is a 4-vertex counter-clockwise polygon of
//! the resulting [`StaticMap`].

use super::{MapError, StaticMap};
use crate::limits;
use serde::Deserialize;
use std::path::{Path, PathBuf};

/// A loaded occupancy-grid map turned into obstacle rectangles.
#[derive(Debug, Clone)]
pub struct RosMap {
    pub obstacles: StaticMap,
    pub resolution: f64,
    pub origin: [f64; 3],
    pub width: usize,
    pub height: usize,
    /// The image file the YAML names (resolved against the YAML's folder).
    pub image_path: PathBuf,
}

impl RosMap {
    /// World extent of the grid: [x_min, y_min, x_max, y_max] (the bounding box of the rotated
    /// grid when the origin yaw is not zero).
    pub fn extent(&self) -> [f64; 4] {
        let (w, h) = (self.width as f64 * self.resolution, self.height as f64 * self.resolution);
        let corners = [[0.0, 0.0], [w, 0.0], [w, h], [0.0, h]].map(|p| grid_to_world(&self.origin, p));
        let mut e = [f64::INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY];
        for [x, y] in corners {
            e = [e[0].min(x), e[1].min(y), e[2].max(x), e[3].max(y)];
        }
        e
    }
}

/// How the pixel values are read (map_server's `mode`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Mode {
    #[default]
    Trinary,
    Scale,
    Raw,
}

/// The state of one cell.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Cell {
    Free,
    Occupied,
    Unknown,
}

/// Options of [`load_with`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LoadOptions {
    /// Count unknown cells (neither free nor occupied) as obstacles. Default: true.
    pub unknown_is_obstacle: bool,
}

impl Default for LoadOptions {
    fn default() -> Self {
        Self { unknown_is_obstacle: true }
    }
}

/// `negate` is written as 0/1 by map savers, sometimes as a boolean by hand.
#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(untagged)]
enum Flag {
    Bool(bool),
    Int(i64),
}

/// The map_server YAML. Unknown keys are ignored, as map_server does.
#[derive(Debug, Clone, Deserialize)]
struct MapYaml {
    image: PathBuf,
    resolution: f64,
    origin: Vec<f64>,
    negate: Flag,
    occupied_thresh: f64,
    free_thresh: f64,
    #[serde(default)]
    mode: Mode,
}

/// The checked metadata of a map YAML.
#[derive(Debug, Clone, PartialEq)]
pub struct MapMeta {
    /// As written in the YAML (relative to the YAML's folder unless absolute).
    pub image: PathBuf,
    pub resolution: f64,
    pub origin: [f64; 3],
    pub negate: bool,
    pub occupied_thresh: f64,
    pub free_thresh: f64,
    pub mode: Mode,
}

impl MapMeta {
    /// Parse and check map_server YAML text.
    pub fn parse(text: &str) -> Result<Self, String> {
        let y: MapYaml = serde_yaml_ng::from_str(text).map_err(|e| format!("invalid map YAML: {e}"))?;
        let negate = match y.negate {
            Flag::Bool(b) => b,
            Flag::Int(0) => false,
            Flag::Int(1) => true,
            Flag::Int(n) => return Err(format!("negate must be 0 or 1, got {n}")),
        };
        if !(y.resolution.is_finite() && y.resolution > 0.0) {
            return Err(format!("resolution must be a positive number of metres per cell, got {}", y.resolution));
        }
        let origin: [f64; 3] = y
            .origin
            .as_slice()
            .try_into()
            .map_err(|_| format!("origin must be [x, y, yaw] (3 numbers), got {} numbers", y.origin.len()))?;
        if !origin.iter().all(|v| v.is_finite()) {
            return Err("origin must be finite".into());
        }
        // A 1e308 origin or cell size would put the map's rectangles beyond any float arithmetic.
        limits::check("resolution", y.resolution, 0.0, crate::limits::MAX_COORD, "m per cell").map_err(|e| e.to_string())?;
        limits::check_pose("origin", &crate::Pose::new(origin[0], origin[1], origin[2])).map_err(|e| e.to_string())?;
        for (name, v) in [("occupied_thresh", y.occupied_thresh), ("free_thresh", y.free_thresh)] {
            if !(0.0..=1.0).contains(&v) {
                return Err(format!("{name} must lie in [0, 1], got {v}"));
            }
        }
        if y.free_thresh > y.occupied_thresh {
            return Err(format!(
                "free_thresh {} is above occupied_thresh {} (cells would be free and occupied at once)",
                y.free_thresh, y.occupied_thresh
            ));
        }
        if y.image.as_os_str().is_empty() {
            return Err("image is empty".into());
        }
        Ok(Self {
            image: y.image,
            resolution: y.resolution,
            origin,
            negate,
            occupied_thresh: y.occupied_thresh,
            free_thresh: y.free_thresh,
            mode: y.mode,
        })
    }

    /// Classify a pixel value (mean of the colour channels, 0..=255).
    pub fn classify(&self, value: u8) -> Cell {
        let c = if self.negate { 255 - value } else { value };
        let p = match self.mode {
            Mode::Raw if c <= 100 => f64::from(c) / 100.0,
            Mode::Raw => return Cell::Unknown,
            Mode::Trinary | Mode::Scale => f64::from(255 - c) / 255.0,
        };
        if p > self.occupied_thresh {
            Cell::Occupied
        } else if p < self.free_thresh {
            Cell::Free
        } else {
            Cell::Unknown
        }
    }
}

/// An axis-aligned block of cells: columns `col0..col1`, image rows `row0..row1` (half-open).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub struct CellRect {
    pub col0: usize,
    pub col1: usize,
    pub row0: usize,
    pub row1: usize,
}

/// Merge the `true` cells of a row-major `width x height` grid into rectangles: horizontal runs per
/// row, then runs with identical columns in consecutive rows stacked greedily. Every `true` cell
/// lies in exactly one rectangle and no rectangle covers a `false` cell.
pub fn merge_cells(cells: &[bool], width: usize, height: usize) -> Vec<CellRect> {
    let mut done = Vec::new();
    // Rectangles still growing downwards, sorted by col0 (runs of one row never overlap).
    let mut open: Vec<CellRect> = Vec::new();
    for row in 0..height {
        let line = &cells[row * width..(row + 1) * width];
        let mut runs = Vec::new();
        let mut col = 0;
        while col < width {
            if line[col] {
                let start = col;
                while col < width && line[col] {
                    col += 1;
                }
                runs.push((start, col));
            } else {
                col += 1;
            }
        }
        let mut next = Vec::with_capacity(runs.len());
        let mut k = 0;
        for (c0, c1) in runs {
            // Close the open rectangles left of this run; both lists are sorted by column.
            while k < open.len() && open[k].col0 < c0 {
                done.push(open[k]);
                k += 1;
            }
            if k < open.len() && open[k].col0 == c0 && open[k].col1 == c1 {
                next.push(CellRect { row1: row + 1, ..open[k] });
                k += 1;
            } else {
                next.push(CellRect { col0: c0, col1: c1, row0: row, row1: row + 1 });
            }
        }
        done.extend_from_slice(&open[k..]);
        open = next;
    }
    done.extend(open);
    done.sort();
    done
}

/// A point of the grid frame (metres from the origin, x right, y up) in the world frame.
fn grid_to_world(origin: &[f64; 3], p: [f64; 2]) -> [f64; 2] {
    let (s, c) = origin[2].sin_cos();
    [origin[0] + c * p[0] - s * p[1], origin[1] + s * p[0] + c * p[1]]
}

/// The counter-clockwise world polygon of a block of cells.
fn rect_polygon(r: &CellRect, height: usize, resolution: f64, origin: &[f64; 3]) -> Vec<[f64; 2]> {
    let x0 = r.col0 as f64 * resolution;
    let x1 = r.col1 as f64 * resolution;
    let y0 = (height - r.row1) as f64 * resolution;
    let y1 = (height - r.row0) as f64 * resolution;
    [[x0, y0], [x1, y0], [x1, y1], [x0, y1]].map(|p| grid_to_world(origin, p)).to_vec()
}

/// Decode the map image into per-pixel values (mean of the colour channels, alpha ignored). The
/// format is guessed from the bytes; images above [`limits::MAX_MAP_PIXELS`] are refused from their
/// header.
fn read_image(bytes: &[u8]) -> Result<(Vec<u8>, usize, usize), String> {
    let mut reader = image::ImageReader::new(std::io::Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| format!("cannot read image: {e}"))?;
    let mut image_limits = image::Limits::default();
    // An RGBA image of the most pixels, and its RGB copy below.
    image_limits.max_alloc = Some(limits::MAX_MAP_PIXELS * 8);
    reader.limits(image_limits.clone());
    let (w, h) = reader.into_dimensions().map_err(|e| format!("malformed image: {e}"))?;
    if u64::from(w) * u64::from(h) > limits::MAX_MAP_PIXELS {
        return Err(format!("image is {w} x {h} pixels, more than the {} accepted", limits::MAX_MAP_PIXELS));
    }
    let mut reader = image::ImageReader::new(std::io::Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| format!("cannot read image: {e}"))?;
    reader.limits(image_limits);
    let img = reader.decode().map_err(|e| format!("malformed image: {e}"))?;
    let (w, h) = (img.width() as usize, img.height() as usize);
    if w == 0 || h == 0 {
        return Err(format!("image is empty ({w} x {h} pixels)"));
    }
    let values = match img {
        image::DynamicImage::ImageLuma8(g) => g.into_raw(),
        other => other
            .to_rgb8()
            .pixels()
            .map(|p| ((u16::from(p[0]) + u16::from(p[1]) + u16::from(p[2])) / 3) as u8)
            .collect(),
    };
    Ok((values, w, h))
}

/// Load a map_server YAML and its image with the default options (unknown cells are obstacles).
pub fn load(path: &Path) -> Result<RosMap, MapError> {
    load_with(path, &LoadOptions::default())
}

/// Load a map_server YAML and its image.
pub fn load_with(path: &Path, options: &LoadOptions) -> Result<RosMap, MapError> {
    let p = path.display().to_string();
    let fmt = |msg: String| MapError::Format { path: p.clone(), msg };
    let text = std::fs::read_to_string(path).map_err(|source| MapError::Io { path: p.clone(), source })?;
    let meta = MapMeta::parse(&text).map_err(fmt)?;
    let image_path = path.parent().unwrap_or(Path::new(".")).join(&meta.image);
    if !image_path.is_file() {
        return Err(fmt(format!(
            "image file {} does not exist (the `image:` path is relative to the YAML file)",
            image_path.display()
        )));
    }
    let bytes = std::fs::read(&image_path)
        .map_err(|source| MapError::Io { path: image_path.display().to_string(), source })?;
    from_parts(&meta, &bytes, image_path, options).map_err(|e| match e {
        MapError::Format { msg, .. } => fmt(msg),
        other => other,
    })
}

/// Build the map from checked metadata and the image file's bytes (`image_path` is only kept as
/// [`RosMap::image_path`] and named in errors).
pub fn from_parts(meta: &MapMeta, image: &[u8], image_path: PathBuf, options: &LoadOptions) -> Result<RosMap, MapError> {
    let (values, width, height) = read_image(image).map_err(|msg| MapError::Format {
        path: image_path.display().to_string(),
        msg: format!("image {}: {msg}", image_path.display()),
    })?;
    let cells: Vec<bool> = values
        .iter()
        .map(|&v| match meta.classify(v) {
            Cell::Occupied => true,
            Cell::Free => false,
            Cell::Unknown => options.unknown_is_obstacle,
        })
        .collect();
    let polygons = merge_cells(&cells, width, height)
        .iter()
        .map(|r| rect_polygon(r, height, meta.resolution, &meta.origin))
        .collect();
    let obstacles = StaticMap { polygons };
    obstacles.validate()?;
    Ok(RosMap { obstacles, resolution: meta.resolution, origin: meta.origin, width, height, image_path })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::map::signed_area;
    use std::io::Write;

    const W: usize = 20;
    const H: usize = 10;

    /// The test grid, image rows top to bottom: a wall along the top row (row 0), a 3 x 2 block at
    /// columns 5..8, rows 4..6, an unknown 2 x 2 patch (value 128) at columns 15..17, rows 7..9,
    /// and free space (254) elsewhere.
    fn test_pixels() -> Vec<u8> {
        let mut px = vec![254u8; W * H];
        px[..W].fill(0);
        for r in 4..6 {
            for c in 5..8 {
                px[r * W + c] = 0;
            }
        }
        for r in 7..9 {
            for c in 15..17 {
                px[r * W + c] = 128;
            }
        }
        px
    }

    fn write_p5(path: &Path, px: &[u8], w: usize, h: usize) {
        let mut f = std::fs::File::create(path).unwrap();
        write!(f, "P5\n# made by the test\n{w} {h}\n255\n").unwrap();
        f.write_all(px).unwrap();
    }

    fn write_yaml(dir: &Path, name: &str, image: &str, extra: &str) -> PathBuf {
        let path = dir.join(name);
        std::fs::write(
            &path,
            format!(
                "image: {image}\nresolution: 0.050000\norigin: [-1.000000, 2.000000, 0.000000]\n{extra}\
                 occupied_thresh: 0.65\nfree_thresh: 0.196\n"
            ),
        )
        .unwrap();
        path
    }

    fn inside(poly: &[[f64; 2]], x: f64, y: f64) -> bool {
        // Convex CCW polygon: the point is left of every edge.
        (0..poly.len()).all(|i| {
            let (a, b) = (poly[i], poly[(i + 1) % poly.len()]);
            (b[0] - a[0]) * (y - a[1]) - (b[1] - a[1]) * (x - a[0]) > 0.0
        })
    }

    fn covered(m: &StaticMap, x: f64, y: f64) -> bool {
        m.polygons.iter().any(|p| inside(p, x, y))
    }

    /// World centre of cell (col, row) for the test YAML (origin (-1, 2), 0.05 m).
    fn centre(col: usize, row: usize) -> (f64, f64) {
        (-1.0 + (col as f64 + 0.5) * 0.05, 2.0 + ((H - 1 - row) as f64 + 0.5) * 0.05)
    }

    fn setup(extra: &str) -> (tempfile::TempDir, PathBuf) {
        let dir = tempfile::tempdir().unwrap();
        write_p5(&dir.path().join("room.pgm"), &test_pixels(), W, H);
        let yaml = write_yaml(dir.path(), "room.yaml", "room.pgm", extra);
        (dir, yaml)
    }

    #[test]
    fn wall_block_and_unknown_become_three_rectangles() {
        let (_dir, yaml) = setup("negate: 0\n");
        let m = load(&yaml).unwrap();
        assert_eq!((m.width, m.height), (W, H));
        assert_eq!(m.origin, [-1.0, 2.0, 0.0]);
        let e = m.extent();
        for (a, b) in e.iter().zip([-1.0, 2.0, 0.0, 2.5]) {
            assert!((a - b).abs() < 1e-9, "{e:?}");
        }
        let polys = &m.obstacles.polygons;
        assert_eq!(polys.len(), 3, "{polys:?}");
        for p in polys {
            assert_eq!(p.len(), 4);
            assert!(signed_area(p) > 0.0, "not counter-clockwise: {p:?}");
        }
        // The wall: the whole top row, x in [-1, 0], y in [2.45, 2.5].
        let wall = m.obstacles.polygons.iter().find(|p| (signed_area(p) - 1.0 * 0.05).abs() < 1e-9).unwrap();
        let ex = StaticMap { polygons: vec![wall.clone()] }.extent().unwrap();
        for (a, b) in [ex.0, ex.1, ex.2, ex.3].iter().zip([-1.0, 2.45, 0.0, 2.5]) {
            assert!((a - b).abs() < 1e-9, "{ex:?}");
        }
        // The block: 3 x 2 cells = 0.15 x 0.1 m, rows 4..6 are y in [2.2, 2.3].
        assert!(polys.iter().any(|p| {
            let e = StaticMap { polygons: vec![p.clone()] }.extent().unwrap();
            (e.0 + 0.75).abs() < 1e-9 && (e.1 - 2.2).abs() < 1e-9 && (e.2 + 0.6).abs() < 1e-9 && (e.3 - 2.3).abs() < 1e-9
        }));
        let (x, y) = centre(6, 5);
        assert!(covered(&m.obstacles, x, y), "block cell centre ({x}, {y}) is not covered");
        let (x, y) = centre(10, 0);
        assert!(covered(&m.obstacles, x, y));
        // Unknown cells are obstacles by default.
        let (x, y) = centre(16, 8);
        assert!(covered(&m.obstacles, x, y));
        // Free cells are in no polygon.
        for (c, r) in [(0, 1), (10, 5), (4, 5), (8, 5), (19, 9), (14, 8)] {
            let (x, y) = centre(c, r);
            assert!(!covered(&m.obstacles, x, y), "free cell ({c}, {r}) is covered");
        }
        // Every cell centre agrees with the pixels.
        let px = test_pixels();
        for r in 0..H {
            for c in 0..W {
                let (x, y) = centre(c, r);
                assert_eq!(covered(&m.obstacles, x, y), px[r * W + c] != 254, "cell ({c}, {r})");
            }
        }
    }

    #[test]
    fn unknown_can_be_free_space() {
        let (_dir, yaml) = setup("negate: 0\n");
        let m = load_with(&yaml, &LoadOptions { unknown_is_obstacle: false }).unwrap();
        assert_eq!(m.obstacles.polygons.len(), 2);
        let (x, y) = centre(16, 8);
        assert!(!covered(&m.obstacles, x, y));
    }

    #[test]
    fn negate_inverts_the_image() {
        let (_dir, yaml) = setup("negate: 1\n");
        let m = load(&yaml).unwrap();
        // Now the 254 cells are occupied, the 0 cells free and the 128 cells still unknown.
        let (x, y) = centre(10, 5);
        assert!(covered(&m.obstacles, x, y));
        let (x, y) = centre(6, 5);
        assert!(!covered(&m.obstacles, x, y));
        let (x, y) = centre(10, 0);
        assert!(!covered(&m.obstacles, x, y));
        let (x, y) = centre(16, 8);
        assert!(covered(&m.obstacles, x, y));
        // A boolean flag works too.
        let (_dir, yaml) = setup("negate: true\n");
        assert_eq!(load(&yaml).unwrap().obstacles, m.obstacles);
    }

    #[test]
    fn origin_yaw_rotates_about_the_origin() {
        let dir = tempfile::tempdir().unwrap();
        write_p5(&dir.path().join("room.pgm"), &test_pixels(), W, H);
        let yaml = dir.path().join("rot.yaml");
        std::fs::write(
            &yaml,
            "image: room.pgm\nresolution: 0.05\norigin: [1.0, 2.0, 1.5707963267948966]\nnegate: 0\n\
             occupied_thresh: 0.65\nfree_thresh: 0.196\n",
        )
        .unwrap();
        let m = load(&yaml).unwrap();
        // Grid (gx, gy) maps to world (1 - gy, 2 + gx). The block cell (6, 5) has its centre at
        // grid (0.325, 0.225).
        assert!(covered(&m.obstacles, 1.0 - 0.225, 2.0 + 0.325));
        assert!(!covered(&m.obstacles, 1.0 - 0.225, 2.0 + 0.525));
        let e = m.extent();
        for (a, b) in e.iter().zip([0.5, 2.0, 1.0, 3.0]) {
            assert!((a - b).abs() < 1e-9, "{e:?}");
        }
        assert!(m.obstacles.polygons.iter().all(|p| signed_area(p) > 0.0));
    }

    #[test]
    fn ascii_pgm_and_png_are_read() {
        let dir = tempfile::tempdir().unwrap();
        // 3 x 2 ASCII PGM: top row occupied, bottom row free.
        std::fs::write(dir.path().join("a.pgm"), "P2\n3 2\n255\n0 0 0\n255 255 255\n").unwrap();
        let yaml = write_yaml(dir.path(), "a.yaml", "a.pgm", "negate: 0\n");
        let m = load(&yaml).unwrap();
        assert_eq!(m.obstacles.polygons.len(), 1);
        let e = m.obstacles.extent().unwrap();
        assert!((e.1 - 2.05).abs() < 1e-9 && (e.3 - 2.1).abs() < 1e-9 && (e.2 - (-0.85)).abs() < 1e-9, "{e:?}");
        // An RGB PNG: a red pixel averages to 85 -> p = 0.667 > 0.65: occupied.
        let mut img = image::RgbImage::from_pixel(2, 2, image::Rgb([255, 255, 255]));
        img.put_pixel(1, 1, image::Rgb([255, 0, 0]));
        img.save(dir.path().join("b.png")).unwrap();
        let yaml = write_yaml(dir.path(), "b.yaml", "b.png", "negate: 0\nmode: trinary\n");
        let m = load(&yaml).unwrap();
        assert_eq!(m.obstacles.polygons.len(), 1);
        // Bottom-right pixel: x in [-0.95, -0.9], y in [2.0, 2.05].
        assert!(covered(&m.obstacles, -0.925, 2.025));
        assert!(!covered(&m.obstacles, -0.975, 2.025));
    }

    #[test]
    fn raw_mode_reads_occupancy_values() {
        let meta = MapMeta::parse(
            "image: x.pgm\nresolution: 0.1\norigin: [0, 0, 0]\nnegate: 0\noccupied_thresh: 0.65\n\
             free_thresh: 0.2\nmode: raw\n",
        )
        .unwrap();
        assert_eq!(meta.mode, Mode::Raw);
        assert_eq!(meta.classify(0), Cell::Free);
        assert_eq!(meta.classify(100), Cell::Occupied);
        assert_eq!(meta.classify(50), Cell::Unknown);
        assert_eq!(meta.classify(255), Cell::Unknown);
        let tri = MapMeta { mode: Mode::Trinary, free_thresh: 0.196, ..meta };
        assert_eq!(tri.classify(0), Cell::Occupied);
        assert_eq!(tri.classify(255), Cell::Free);
        assert_eq!(tri.classify(205), Cell::Unknown); // map_server's unknown grey
    }

    #[test]
    fn merge_stacks_identical_runs_only() {
        // Rows: "##..", "##..", "###.", ".##." -> [0,2)x[0,2), [0,3)x[2,3), [1,3)x[3,4).
        let g: Vec<bool> = "##..##..###..##.".chars().map(|c| c == '#').collect();
        let r = merge_cells(&g, 4, 4);
        assert_eq!(
            r,
            vec![
                CellRect { col0: 0, col1: 2, row0: 0, row1: 2 },
                CellRect { col0: 0, col1: 3, row0: 2, row1: 3 },
                CellRect { col0: 1, col1: 3, row0: 3, row1: 4 },
            ]
        );
        // Two runs in one row continuing separately.
        let g: Vec<bool> = "#.##.#.##.".chars().map(|c| c == '#').collect();
        let r = merge_cells(&g, 5, 2);
        assert_eq!(r.len(), 2, "{r:?}");
        assert_eq!(r.iter().map(|c| (c.col1 - c.col0) * (c.row1 - c.row0)).sum::<usize>(), 6);
    }

    #[test]
    fn errors_name_the_problem() {
        let dir = tempfile::tempdir().unwrap();
        let yaml = write_yaml(dir.path(), "m.yaml", "nothere.pgm", "negate: 0\n");
        let e = load(&yaml).unwrap_err().to_string();
        assert!(e.contains("nothere.pgm") && e.contains("does not exist") && e.contains("m.yaml"), "{e}");

        let bad = dir.path().join("bad.yaml");
        std::fs::write(&bad, "image: [unclosed\nresolution: 0.05\n").unwrap();
        let e = load(&bad).unwrap_err();
        assert!(matches!(e, MapError::Format { .. }), "{e}");
        assert!(e.to_string().contains("invalid map YAML") && e.to_string().contains("bad.yaml"), "{e}");

        std::fs::write(&bad, "image: a.pgm\nresolution: 0.05\norigin: [0, 0, 0]\nnegate: 0\nfree_thresh: 0.2\n").unwrap();
        let e = load(&bad).unwrap_err().to_string();
        assert!(e.contains("occupied_thresh"), "{e}");

        let e = MapMeta::parse("image: a.pgm\nresolution: 0.05\norigin: [0, 0, 0]\nnegate: 0\noccupied_thresh: 0.2\nfree_thresh: 0.6\n")
            .unwrap_err();
        assert!(e.contains("free_thresh 0.6 is above"), "{e}");
        let e = MapMeta::parse("image: a.pgm\nresolution: 0.05\norigin: [0, 0, 0]\nnegate: 0\noccupied_thresh: 1.5\nfree_thresh: 0.1\n")
            .unwrap_err();
        assert!(e.contains("[0, 1]"), "{e}");
        let e = MapMeta::parse("image: a.pgm\nresolution: 0\norigin: [0, 0, 0]\nnegate: 0\noccupied_thresh: 0.6\nfree_thresh: 0.1\n")
            .unwrap_err();
        assert!(e.contains("resolution"), "{e}");
        let e = MapMeta::parse("image: a.pgm\nresolution: 0.05\norigin: [0, 0]\nnegate: 0\noccupied_thresh: 0.6\nfree_thresh: 0.1\n")
            .unwrap_err();
        assert!(e.contains("origin"), "{e}");
        let e = MapMeta::parse("image: a.pgm\nresolution: 0.05\norigin: [0, 0, 0]\nnegate: 2\noccupied_thresh: 0.6\nfree_thresh: 0.1\n")
            .unwrap_err();
        assert!(e.contains("negate"), "{e}");
        let e = MapMeta::parse("image: a.pgm\nresolution: 0.05\norigin: [0, 0, 0]\nnegate: 0\noccupied_thresh: 0.6\nfree_thresh: 0.1\nmode: fancy\n")
            .unwrap_err();
        assert!(e.contains("fancy"), "{e}");

        // A malformed image: a PGM header promising more bytes than there are.
        std::fs::write(dir.path().join("trunc.pgm"), b"P5\n20 10\n255\n\x00\x00").unwrap();
        let yaml = write_yaml(dir.path(), "t.yaml", "trunc.pgm", "negate: 0\n");
        let e = load(&yaml).unwrap_err().to_string();
        assert!(e.contains("trunc.pgm") && e.contains("malformed image"), "{e}");
        std::fs::write(dir.path().join("junk.pgm"), b"this is not an image").unwrap();
        let yaml = write_yaml(dir.path(), "j.yaml", "junk.pgm", "negate: 0\n");
        let e = load(&yaml).unwrap_err().to_string();
        assert!(e.contains("junk.pgm"), "{e}");

        assert!(matches!(load(&dir.path().join("none.yaml")), Err(MapError::Io { .. })));
    }

    #[test]
    fn example_ros_scene_loads() {
        let path = Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../scenes/example_ros.toml"));
        let scene = crate::Scene::load(path).unwrap();
        assert!(scene.map.polygons.len() >= 4, "{}", scene.map.polygons.len());
        let world = scene.static_world().unwrap();
        assert!(!world.collides(&scene.vehicle, &scene.goal));
        let start = scene.start.unwrap();
        assert!(!world.collides(&scene.vehicle, &start));
        // The default bounds are the grid's extent.
        let m = load(&scene.map_path).unwrap();
        let e = m.extent();
        assert_eq!([scene.bounds.x_min, scene.bounds.y_min, scene.bounds.x_max, scene.bounds.y_max], e);
        // The interior wall (x in [1.4, 1.5], up to y = 1.5), the box and the outer walls are
        // obstacles, the unknown strip on the right too; the room and the gap above the wall are free.
        for (x, y) in [(1.45, 0.5), (1.45, 1.45), (2.65, 1.95), (-0.45, 1.0), (1.0, 2.45), (3.45, 1.0)] {
            assert!(covered(&scene.map, x, y), "({x}, {y}) should be an obstacle");
        }
        for (x, y) in [(1.45, 1.55), (0.5, 1.0), (2.3, 1.0), (3.25, 1.0)] {
            assert!(!covered(&scene.map, x, y), "({x}, {y}) should be free");
        }
        // Walls merge into few rectangles: top and bottom walls (full width, the unknown strip
        // included), the left wall, the right wall merged with the unknown strip, the interior
        // wall and the box.
        assert_eq!(scene.map.polygons.len(), 6, "{:?}", scene.map.polygons);
    }

    /// A forged image header cannot make the loader allocate: a 100,000 x 100,000 PGM (10 GB of
    /// cells) is refused from its header, with the sizes in the message, and so is one just over
    /// the limit (which the decoder's own 512 MiB allocation cap would have let through).
    #[test]
    fn an_image_header_asking_for_gigabytes_is_refused_before_decoding() {
        let meta = MapMeta::parse("image: big.pgm\nresolution: 0.05\norigin: [0, 0, 0]\nnegate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n").unwrap();
        for (w, h) in [(100_000u64, 100_000u64), (10_000, 5_001)] {
            let mut bytes = format!("P5\n{w} {h}\n255\n").into_bytes();
            bytes.extend_from_slice(&[254; 64]);
            let err = from_parts(&meta, &bytes, PathBuf::from("big.pgm"), &LoadOptions::default()).unwrap_err().to_string();
            assert!(err.contains(&format!("{w} x {h} pixels")) && err.contains("50000000"), "{err}");
        }
    }
}
