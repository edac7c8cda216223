//! The paper's A* baseline: grid A* over the map's occupancy, ignoring the vehicle's kinematics.
//!
//! * [`DistanceField`]: the distance from every cell centre of a regular grid over the scene bounds
//!   to the nearest static obstacle (the scene bounds count as walls), capped. Cells closer to an
//!   obstacle than the car's half width plus `inflation` are occupied: this is the car's inflated
//!   footprint for a planner that does not know the car's heading. The field also gives a fast,
//!   conservative footprint clearance (three circles along the car's axis) for MPPI.
//! * [`GridAStar`]: 8-connected A* of the footprint centre on that occupancy (octile heuristic),
//!   then line-of-sight shortcuts and a few passes of Laplacian smoothing that keep every point in
//!   free cells ("smoothed lightly").
//! * [`AStarPlanner`]: behind the [`Planner`] interface. The centre path becomes rear-axle poses
//!   with the heading of the path (the first pose is the start, the last the goal, so the heading
//!   jumps there: A* ignores kinematics, as the paper says), driven forwards only, then timed by
//!   [`time_parametrize`] with a [`SpeedProfile`].

use crate::classical::planner::{time_parametrize, PlanOutcome, PlanQuery, Planner, SpeedProfile};
use crate::classical::reference_path::{Gear, PathPoint, ReferencePath};
use rstp_proto::geometry::StaticWorld;
use rstp_proto::scene::Bounds;
use rstp_proto::{Pose, Scene, Vehicle};
use serde::{Deserialize, Serialize};
use serde_json::json;
use std::cmp::Ordering;
use std::collections::BinaryHeap;
use std::time::Instant;

/// Errors of building or running the grid planner.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum AStarError {
    #[error("invalid A* configuration: {0}")]
    InvalidConfig(String),
    #[error("scene geometry: {0}")]
    Geometry(String),
    #[error("the start ({x:.3}, {y:.3}) has no free grid cell within {radius} m")]
    StartBlocked { x: f64, y: f64, radius: f64 },
    #[error("the goal ({x:.3}, {y:.3}) has no free grid cell within {radius} m")]
    GoalBlocked { x: f64, y: f64, radius: f64 },
    #[error("no grid path: the goal is not connected to the start ({expanded} cells expanded)")]
    NoPath { expanded: usize },
}

impl AStarError {
    /// A short stable name of the reason.
    pub fn kind(&self) -> &'static str {
        match self {
            AStarError::InvalidConfig(_) => "invalid_config",
            AStarError::Geometry(_) => "geometry",
            AStarError::StartBlocked { .. } => "start_blocked",
            AStarError::GoalBlocked { .. } => "goal_blocked",
            AStarError::NoPath { .. } => "no_path",
        }
    }
}

/// Distances from grid cell centres to the nearest static obstacle or scene boundary (m, capped).
#[derive(Debug, Clone)]
pub struct DistanceField {
    origin: [f64; 2],
    resolution: f64,
    nx: usize,
    ny: usize,
    cap: f64,
    d: Vec<f64>,
}

impl DistanceField {
    /// Sample the field over `bounds` every `resolution` metres (cell centres), capped at `cap`.
    pub fn new(world: &StaticWorld, bounds: &Bounds, resolution: f64, cap: f64) -> Result<Self, AStarError> {
        if !(resolution.is_finite() && resolution > 0.0 && cap.is_finite() && cap > 0.0) {
            return Err(AStarError::InvalidConfig(format!(
                "distance field: resolution ({resolution}) and cap ({cap}) must be positive"
            )));
        }
        let nx = (bounds.width() / resolution).ceil().max(1.0) as usize;
        let ny = (bounds.height() / resolution).ceil().max(1.0) as usize;
        if nx.saturating_mul(ny) > 20_000_000 {
            return Err(AStarError::InvalidConfig(format!("distance field of {nx} x {ny} cells is too large")));
        }
        let origin = [bounds.x_min, bounds.y_min];
        let mut d = Vec::with_capacity(nx * ny);
        for j in 0..ny {
            for i in 0..nx {
                let x = origin[0] + (i as f64 + 0.5) * resolution;
                let y = origin[1] + (j as f64 + 0.5) * resolution;
                let wall = (x - bounds.x_min).min(bounds.x_max - x).min(y - bounds.y_min).min(bounds.y_max - y).max(0.0);
                d.push(world.point_distance(x, y, cap).min(wall));
            }
        }
        Ok(Self { origin, resolution, nx, ny, cap, d })
    }

    pub fn resolution(&self) -> f64 {
        self.resolution
    }

    pub fn dims(&self) -> (usize, usize) {
        (self.nx, self.ny)
    }

    pub fn origin(&self) -> [f64; 2] {
        self.origin
    }

    pub fn cap(&self) -> f64 {
        self.cap
    }

    /// Row-major values (`j * nx + i`).
    pub fn values(&self) -> &[f64] {
        &self.d
    }

    /// Cell of a point (None outside the grid).
    pub fn cell(&self, x: f64, y: f64) -> Option<(usize, usize)> {
        let fi = ((x - self.origin[0]) / self.resolution).floor();
        let fj = ((y - self.origin[1]) / self.resolution).floor();
        if fi < 0.0 || fj < 0.0 || !fi.is_finite() || !fj.is_finite() {
            return None;
        }
        let (i, j) = (fi as usize, fj as usize);
        (i < self.nx && j < self.ny).then_some((i, j))
    }

    pub fn center(&self, i: usize, j: usize) -> [f64; 2] {
        [self.origin[0] + (i as f64 + 0.5) * self.resolution, self.origin[1] + (j as f64 + 0.5) * self.resolution]
    }

    pub fn at_cell(&self, i: usize, j: usize) -> f64 {
        self.d[j * self.nx + i]
    }

    /// A lower bound of the distance from `(x, y)` to the nearest obstacle: the value of its cell
    /// less half the cell diagonal (the distance is 1-Lipschitz). 0 outside the grid.
    pub fn lower_bound(&self, x: f64, y: f64) -> f64 {
        match self.cell(x, y) {
            Some((i, j)) => {
                let c = self.center(i, j);
                (self.at_cell(i, j) - (x - c[0]).hypot(y - c[1])).max(0.0)
            }
            None => 0.0,
        }
    }

    /// A conservative clearance (m) of the car's footprint at a rear-axle pose: circles of
    /// radius `r` along the car's axis cover the rectangle; the clearance is the smallest circle
    /// centre's [`lower_bound`](Self::lower_bound) minus `r`. Negative: possibly in collision.
    pub fn footprint_clearance(&self, vehicle: &Vehicle, pose: &Pose) -> f64 {
        let shape = CircleCover::new(vehicle);
        shape.clearance(self, pose)
    }
}

/// Circles along the car's axis that cover its footprint rectangle (five: the radius is 14 mm
/// more than the half width for the F1TENTH).
#[derive(Debug, Clone, Copy)]
pub struct CircleCover {
    /// Offsets of the circle centres from the rear axle along the heading (m).
    pub offsets: [f64; CIRCLES],
    pub radius: f64,
}

/// Number of circles of a [`CircleCover`].
pub const CIRCLES: usize = 5;

impl CircleCover {
    pub fn new(vehicle: &Vehicle) -> Self {
        let c = vehicle.center_offset();
        let piece = vehicle.length() / CIRCLES as f64;
        let radius = (piece / 2.0).hypot(vehicle.width / 2.0);
        let offsets = std::array::from_fn(|k| c + (k as f64 - (CIRCLES as f64 - 1.0) / 2.0) * piece);
        Self { offsets, radius }
    }

    pub fn clearance(&self, field: &DistanceField, pose: &Pose) -> f64 {
        let (s, c) = pose.yaw.sin_cos();
        self.offsets
            .iter()
            .map(|o| field.lower_bound(pose.x + o * c, pose.y + o * s))
            .fold(f64::INFINITY, f64::min)
            - self.radius
    }
}

/// Settings of the grid planner.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AStarConfig {
    /// Grid cell size (m).
    pub resolution: f64,
    /// Margin beyond the car's half width that the footprint centre keeps from obstacles (m).
    pub inflation: f64,
    /// How far the start or goal may be moved to the nearest free cell (m).
    pub snap_radius: f64,
    /// Laplacian smoothing passes after the shortcuts (0: shortcuts only).
    pub smoothing_passes: usize,
    /// Spacing of the output path's points (m).
    pub sample_step: f64,
    /// Extra step cost near obstacles: a step into a cell at distance `d` costs
    /// `1 + clearance_weight * max(0, clearance_preferred - d) / clearance_preferred` times its
    /// length. 0 (the default): plain shortest paths, the paper's A*. MPPI's warm start uses 2.
    pub clearance_weight: f64,
    /// See `clearance_weight` (m).
    pub clearance_preferred: f64,
}

impl Default for AStarConfig {
    fn default() -> Self {
        Self { resolution: 0.05, inflation: 0.03, snap_radius: 0.3, smoothing_passes: 10, sample_step: 0.02, clearance_weight: 0.0, clearance_preferred: 0.4 }
    }
}

impl AStarConfig {
    pub fn validate(&self) -> Result<(), String> {
        for (name, v) in [("resolution", self.resolution), ("sample_step", self.sample_step)] {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!("{name} must be a positive number, got {v}"));
            }
        }
        if !(self.clearance_preferred.is_finite() && self.clearance_preferred > 0.0) {
            return Err(format!("clearance_preferred must be a positive number, got {}", self.clearance_preferred));
        }
        for (name, v) in [("inflation", self.inflation), ("snap_radius", self.snap_radius), ("clearance_weight", self.clearance_weight)] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(format!("{name} must be a number >= 0, got {v}"));
            }
        }
        Ok(())
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
struct Open {
    f: f64,
    g: f64,
    cell: usize,
}

impl Eq for Open {}

impl Ord for Open {
    fn cmp(&self, other: &Self) -> Ordering {
        // Min-heap on f, ties broken towards larger g (deeper nodes), then by cell for determinism.
        other.f.total_cmp(&self.f).then_with(|| self.g.total_cmp(&other.g)).then_with(|| other.cell.cmp(&self.cell))
    }
}

impl PartialOrd for Open {
    fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
        Some(self.cmp(other))
    }
}

/// The result of one grid search.
#[derive(Debug, Clone, PartialEq)]
pub struct GridPath {
    /// Cell centres from the start cell to the goal cell.
    pub cells: Vec<[f64; 2]>,
    /// Path cost (m) over the grid: the 8-connected length.
    pub cost: f64,
    pub expanded: usize,
}

/// Grid A* of the footprint centre over a [`DistanceField`].
#[derive(Debug, Clone)]
pub struct GridAStar {
    field: DistanceField,
    vehicle: Vehicle,
    config: AStarConfig,
    /// Required distance of the footprint centre from obstacles (half width + inflation).
    required: f64,
}

impl GridAStar {
    pub fn new(scene: &Scene, config: AStarConfig) -> Result<Self, AStarError> {
        config.validate().map_err(AStarError::InvalidConfig)?;
        let world = scene.static_world().map_err(|e| AStarError::Geometry(e.to_string()))?;
        let field = DistanceField::new(&world, &scene.bounds, config.resolution, 1.0)?;
        Ok(Self::from_field(field, scene.vehicle.clone(), config))
    }

    pub fn from_field(field: DistanceField, vehicle: Vehicle, config: AStarConfig) -> Self {
        let required = vehicle.width / 2.0 + config.inflation;
        Self { field, vehicle, config, required }
    }

    pub fn field(&self) -> &DistanceField {
        &self.field
    }

    pub fn vehicle(&self) -> &Vehicle {
        &self.vehicle
    }

    pub fn config(&self) -> &AStarConfig {
        &self.config
    }

    fn free(&self, i: usize, j: usize) -> bool {
        self.field.at_cell(i, j) >= self.required
    }

    /// A point is free when its lower-bound distance keeps the required margin.
    fn point_free(&self, p: [f64; 2]) -> bool {
        self.field.lower_bound(p[0], p[1]) >= self.required - 0.5 * self.field.resolution
    }

    /// The free cell nearest to `p` within `snap_radius`.
    fn snap(&self, p: [f64; 2]) -> Option<(usize, usize)> {
        let (ci, cj) = self.field.cell(p[0], p[1])?;
        if self.free(ci, cj) {
            return Some((ci, cj));
        }
        let r = (self.config.snap_radius / self.field.resolution).ceil() as i64;
        let (nx, ny) = self.field.dims();
        let mut best: Option<((usize, usize), f64)> = None;
        for dj in -r..=r {
            for di in -r..=r {
                let (i, j) = (ci as i64 + di, cj as i64 + dj);
                if i < 0 || j < 0 || i >= nx as i64 || j >= ny as i64 {
                    continue;
                }
                let (i, j) = (i as usize, j as usize);
                let c = self.field.center(i, j);
                let d = (c[0] - p[0]).hypot(c[1] - p[1]);
                if d <= self.config.snap_radius && self.free(i, j) && best.is_none_or(|(_, bd)| d < bd) {
                    best = Some(((i, j), d));
                }
            }
        }
        best.map(|(c, _)| c)
    }

    /// Shortest 8-connected path of free cells from the cell of `from` to the cell of `to`.
    pub fn search(&self, from: [f64; 2], to: [f64; 2]) -> Result<GridPath, AStarError> {
        let radius = self.config.snap_radius;
        let s = self.snap(from).ok_or(AStarError::StartBlocked { x: from[0], y: from[1], radius })?;
        let g = self.snap(to).ok_or(AStarError::GoalBlocked { x: to[0], y: to[1], radius })?;
        let (nx, ny) = self.field.dims();
        let res = self.field.resolution;
        let idx = |i: usize, j: usize| j * nx + i;
        let h = |i: usize, j: usize| {
            let dx = (i as f64 - g.0 as f64).abs();
            let dy = (j as f64 - g.1 as f64).abs();
            res * (dx.max(dy) + (std::f64::consts::SQRT_2 - 1.0) * dx.min(dy))
        };
        let mut cost = vec![f64::INFINITY; nx * ny];
        let mut parent = vec![usize::MAX; nx * ny];
        let mut closed = vec![false; nx * ny];
        let mut open = BinaryHeap::new();
        cost[idx(s.0, s.1)] = 0.0;
        open.push(Open { f: h(s.0, s.1), g: 0.0, cell: idx(s.0, s.1) });
        let mut expanded = 0;
        let goal = idx(g.0, g.1);
        while let Some(Open { g: gc, cell, .. }) = open.pop() {
            if closed[cell] {
                continue;
            }
            closed[cell] = true;
            expanded += 1;
            if cell == goal {
                let mut cells = Vec::new();
                let mut c = cell;
                while c != usize::MAX {
                    cells.push(self.field.center(c % nx, c / nx));
                    c = parent[c];
                }
                cells.reverse();
                return Ok(GridPath { cells, cost: gc, expanded });
            }
            let (ci, cj) = (cell % nx, cell / nx);
            for (di, dj) in [(1i64, 0i64), (-1, 0), (0, 1), (0, -1), (1, 1), (1, -1), (-1, 1), (-1, -1)] {
                let (i, j) = (ci as i64 + di, cj as i64 + dj);
                if i < 0 || j < 0 || i >= nx as i64 || j >= ny as i64 {
                    continue;
                }
                let (i, j) = (i as usize, j as usize);
                let n = idx(i, j);
                if closed[n] || !self.free(i, j) {
                    continue;
                }
                // No corner cutting past an occupied cell.
                if di != 0 && dj != 0 && !(self.free(ci, j) && self.free(i, cj)) {
                    continue;
                }
                let mut step = if di != 0 && dj != 0 { std::f64::consts::SQRT_2 * res } else { res };
                if self.config.clearance_weight > 0.0 {
                    let pref = self.config.clearance_preferred;
                    step *= 1.0 + self.config.clearance_weight * (pref - self.field.at_cell(i, j)).max(0.0) / pref;
                }
                let ng = gc + step;
                if ng < cost[n] {
                    cost[n] = ng;
                    parent[n] = cell;
                    open.push(Open { f: ng + h(i, j), g: ng, cell: n });
                }
            }
        }
        Err(AStarError::NoPath { expanded })
    }

    /// Every point of the segment `a`–`b` (sampled at a quarter cell) is free.
    fn line_free(&self, a: [f64; 2], b: [f64; 2]) -> bool {
        let len = (b[0] - a[0]).hypot(b[1] - a[1]);
        let n = (len / (0.25 * self.field.resolution)).ceil().max(1.0) as usize;
        (0..=n).all(|k| {
            let f = k as f64 / n as f64;
            self.point_free([a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1])])
        })
    }

    /// Shortcut (greedy line of sight), resample every `sample_step`, smooth lightly.
    pub fn smooth(&self, pts: &[[f64; 2]]) -> Vec<[f64; 2]> {
        if pts.len() < 3 {
            return pts.to_vec();
        }
        let mut short = vec![pts[0]];
        let mut i = 0;
        while i + 1 < pts.len() {
            let mut j = pts.len() - 1;
            while j > i + 1 && !self.line_free(pts[i], pts[j]) {
                j -= 1;
            }
            short.push(pts[j]);
            i = j;
        }
        let step = self.config.sample_step;
        let mut dense = vec![short[0]];
        for w in short.windows(2) {
            let len = (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1]);
            let n = (len / step).ceil().max(1.0) as usize;
            for k in 1..=n {
                let f = k as f64 / n as f64;
                dense.push([w[0][0] + f * (w[1][0] - w[0][0]), w[0][1] + f * (w[1][1] - w[0][1])]);
            }
        }
        for _ in 0..self.config.smoothing_passes {
            for k in 1..dense.len().saturating_sub(1) {
                let (a, b, c) = (dense[k - 1], dense[k], dense[k + 1]);
                let cand = [b[0] + 0.25 * (a[0] + c[0] - 2.0 * b[0]), b[1] + 0.25 * (a[1] + c[1] - 2.0 * b[1])];
                if self.point_free(cand) {
                    dense[k] = cand;
                }
            }
        }
        dense
    }

    /// The geometric path from `start` to `goal` (rear-axle poses, see the module docs).
    pub fn plan_path(&self, start: &Pose, goal: &Pose) -> Result<(ReferencePath, GridPath), AStarError> {
        let v = &self.vehicle;
        let (sc, gc) = (v.footprint_center(start), v.footprint_center(goal));
        let grid = self.search([sc.x, sc.y], [gc.x, gc.y])?;
        let mut pts = Vec::with_capacity(grid.cells.len() + 2);
        pts.push([sc.x, sc.y]);
        pts.extend(grid.cells.iter().copied());
        pts.push([gc.x, gc.y]);
        pts.dedup_by(|a, b| (a[0] - b[0]).hypot(a[1] - b[1]) < 1e-9);
        let centres = self.smooth(&pts);
        Ok((centres_to_path(v, &centres, start, goal), grid))
    }
}

/// Rear-axle poses along a path of footprint centres, heading along the path; the first and last
/// pose are `start` and `goal` exactly. Forward gear throughout.
fn centres_to_path(v: &Vehicle, centres: &[[f64; 2]], start: &Pose, goal: &Pose) -> ReferencePath {
    let c = v.center_offset();
    let n = centres.len();
    let mut points = Vec::with_capacity(n);
    points.push(PathPoint { x: start.x, y: start.y, yaw: start.yaw, gear: Gear::Forward });
    for k in 1..n.saturating_sub(1) {
        let (a, b) = (centres[k - 1], centres[k + 1]);
        let yaw = (b[1] - a[1]).atan2(b[0] - a[0]);
        let p = centres[k];
        points.push(PathPoint { x: p[0] - c * yaw.cos(), y: p[1] - c * yaw.sin(), yaw, gear: Gear::Forward });
    }
    points.push(PathPoint { x: goal.x, y: goal.y, yaw: goal.yaw, gear: Gear::Forward });
    ReferencePath { points }
}

/// Grid A* behind the [`Planner`] interface (see the module docs).
#[derive(Debug, Clone)]
pub struct AStarPlanner {
    astar: GridAStar,
    profile: SpeedProfile,
}

impl AStarPlanner {
    pub fn new(scene: &Scene, config: AStarConfig, profile: SpeedProfile) -> Result<Self, AStarError> {
        profile.validate().map_err(AStarError::InvalidConfig)?;
        Ok(Self { astar: GridAStar::new(scene, config)?, profile })
    }

    pub fn inner(&self) -> &GridAStar {
        &self.astar
    }

    pub fn profile(&self) -> &SpeedProfile {
        &self.profile
    }
}

impl Planner for AStarPlanner {
    fn name(&self) -> &str {
        "astar"
    }

    fn plan(&self, query: &PlanQuery) -> PlanOutcome {
        let started = Instant::now();
        match self.astar.plan_path(&query.start, &query.goal) {
            Ok((path, grid)) => {
                let trajectory = time_parametrize(&path, &self.profile, query.t0);
                let stats = json!({
                    "planner": self.name(),
                    "expanded": grid.expanded,
                    "grid_cost": grid.cost,
                    "path_length": path.length(),
                    "path_points": path.points.len(),
                    "duration_s": trajectory.duration(),
                });
                PlanOutcome { path: Some(path), trajectory: Some(trajectory), planning_time: started.elapsed(), failure: None, stats }
            }
            Err(e) => PlanOutcome {
                path: None,
                trajectory: None,
                planning_time: started.elapsed(),
                failure: Some(e.to_string()),
                stats: json!({ "planner": self.name(), "error_kind": e.kind() }),
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::classical::hybrid_astar::tests::{lab_scene, scene_from_polygons, LAB_GOAL};

    fn rect(x0: f64, y0: f64, x1: f64, y1: f64) -> Vec<[f64; 2]> {
        vec![[x0, y0], [x1, y0], [x1, y1], [x0, y1]]
    }

    #[test]
    fn open_space_path_has_the_octile_length() {
        let dir = tempfile::tempdir().unwrap();
        // A tiny obstacle far away (a map needs one polygon); bounds 4 m x 3 m.
        let scene = scene_from_polygons(dir.path(), &[rect(3.8, 2.8, 3.9, 2.9)], Pose::new(3.0, 2.0, 0.0), [0.0, 0.0, 4.0, 3.0]);
        let a = GridAStar::new(&scene, AStarConfig::default()).unwrap();
        // From cell (10, 10) to cell (30, 20): 10 diagonal and 10 straight steps.
        let from = a.field().center(10, 10);
        let to = a.field().center(30, 20);
        let p = a.search(from, to).unwrap();
        let expected = 0.05 * (10.0 * std::f64::consts::SQRT_2 + 10.0);
        assert!((p.cost - expected).abs() < 1e-9, "{} vs {expected}", p.cost);
        assert_eq!(p.cells.len(), 21);
        assert_eq!(p.cells[0], from);
        assert_eq!(p.cells[20], to);
        // Smoothing an obstacle-free grid path gives the straight line.
        let s = a.smooth(&p.cells);
        for q in &s {
            let f = (q[0] - from[0]) / (to[0] - from[0]);
            assert!((q[1] - (from[1] + f * (to[1] - from[1]))).abs() < 1e-9);
        }
    }

    #[test]
    fn a_wall_forces_the_shortest_detour() {
        let dir = tempfile::tempdir().unwrap();
        // A wall x in [1.9, 2.1] from y = 0 up to y = 2.0 in a 4 x 3 m box: the way round is above it.
        let scene = scene_from_polygons(dir.path(), &[rect(1.9, 0.0, 2.1, 2.0)], Pose::new(3.0, 0.5, 0.0), [0.0, 0.0, 4.0, 3.0]);
        let a = GridAStar::new(&scene, AStarConfig::default()).unwrap();
        let p = a.search([1.0, 0.5], [3.0, 0.5]).unwrap();
        let required = scene.vehicle.width / 2.0 + AStarConfig::default().inflation;
        // The path passes above the wall's top with the required margin.
        let top = p.cells.iter().map(|c| c[1]).fold(f64::MIN, f64::max);
        assert!(top >= 2.0 + required - 0.05 && top < 2.0 + required + 0.1, "top {top}");
        // Every cell keeps the margin, and the cost is at least the straight-line detour bound.
        assert!(p.cells.iter().all(|c| a.field().lower_bound(c[0], c[1]) >= required - 0.05));
        let lower = 2.0 * (1.0f64.hypot(2.0 + required - 0.5));
        assert!(p.cost >= lower - 0.1 && p.cost < lower + 0.6, "cost {} vs {lower}", p.cost);
        // A closed box has no path.
        let closed = scene_from_polygons(dir.path(), &[rect(1.9, 0.0, 2.1, 3.0)], Pose::new(3.0, 0.5, 0.0), [0.0, 0.0, 4.0, 3.0]);
        let a = GridAStar::new(&closed, AStarConfig::default()).unwrap();
        assert!(matches!(a.search([1.0, 0.5], [3.0, 0.5]), Err(AStarError::NoPath { .. })));
    }

    #[test]
    fn circle_cover_is_conservative() {
        let dir = tempfile::tempdir().unwrap();
        let scene = scene_from_polygons(dir.path(), &[rect(1.0, 1.0, 1.5, 1.5)], Pose::new(3.0, 0.5, 0.0), [0.0, 0.0, 4.0, 3.0]);
        let world = scene.static_world().unwrap();
        let field = DistanceField::new(&world, &scene.bounds, 0.05, 1.0).unwrap();
        for k in 0..200 {
            let pose = Pose::new(0.4 + 0.015 * k as f64, 0.6 + 0.005 * k as f64, 0.03 * k as f64);
            let exact = world.clearance(&scene.vehicle, &pose, 1.0);
            let approx = field.footprint_clearance(&scene.vehicle, &pose);
            assert!(approx <= exact + 1e-9, "pose {pose:?}: {approx} > {exact}");
        }
    }

    #[test]
    fn lab_plan_from_the_scene_start_is_collision_free() {
        let scene = lab_scene();
        let planner = AStarPlanner::new(&scene, AStarConfig::default(), SpeedProfile::default()).unwrap();
        let start = Pose::new(0.86, 0.03, 0.0);
        let out = planner.plan(&PlanQuery { start, goal: LAB_GOAL, t0: 0.0, attempt: 0 });
        assert!(out.is_success(), "{:?}", out.failure);
        let traj = out.trajectory.unwrap();
        traj.validate().unwrap();
        let (a, b) = (traj.points[0], traj.points[traj.len() - 1]);
        assert!(a.pose().distance(&start) < 1e-12 && b.pose().distance(&LAB_GOAL) < 1e-12);
        // The footprint centre keeps clear of the map all along (the heading along the path).
        let world = scene.static_world().unwrap();
        let path = out.path.unwrap();
        for p in &path.points[1..path.points.len() - 1] {
            let c = scene.vehicle.footprint_center(&p.pose());
            assert!(world.point_distance(c.x, c.y, 1.0) >= scene.vehicle.width / 2.0, "{p:?}");
        }
        assert!(traj.points.iter().all(|p| p.v >= 0.0), "A* drives forwards only");
    }
}
