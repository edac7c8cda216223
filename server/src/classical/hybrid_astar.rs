//! Hybrid A* (Dolgov, Thrun, Montemerlo & Diebel 2008) on the static map of a scene: the reference
//! planner of the demonstrations and the paper's "BLM" baseline.
//!
//! * **Lattice**: `(x, y, yaw)` cells of [`HybridAStarConfig::xy_resolution`] and
//!   [`HybridAStarConfig::yaw_resolution`]; each cell keeps the cheapest continuous pose that
//!   reached it.
//! * **Motion primitives**: arcs of `step_length` at `steer_samples` steering angles evenly spread
//!   over `[-max_steer, max_steer]`, forwards and in reverse, integrated exactly.
//! * **Cost**: length (reverse times `reverse_penalty`), `gear_switch_cost` per change of
//!   direction, `steer_cost * |delta| / max_steer` per metre and
//!   `steer_change_cost * |delta change| / max_steer` per primitive.
//! * **Heuristic**: `max(Reeds–Shepp length ignoring obstacles, holonomic distance with obstacles)`;
//!   the latter is a Dijkstra search from the goal over a grid of rear-axle positions that keep the
//!   inner radius of the footprint plus the safety margin away from the obstacles (computed once
//!   per goal; cells that cannot reach the goal prune the search, soundly).
//! * **Analytic expansion**: every `analytic_every` expansions, and at every expansion once the
//!   holonomic distance is below `analytic_radius`, the cheapest `analytic_candidates`
//!   Reeds–Shepp words to the goal are tried and the first collision-free one ends the search, so
//!   paths end exactly at the goal.
//! * **Collision**: every sample of every primitive and shot (at most `collision_step` apart, the
//!   same samples that make up the returned path) keeps the footprint at least `safety_margin` from
//!   the map ([`StaticWorld::clearance`]) and the rear axle inside `scene.bounds`. A distance field
//!   with a circle cover of the footprint decides most poses without calling parry; only poses it
//!   cannot decide are checked exactly. With 2 cm samples and a 3 cm margin the footprint stays
//!   clear between samples too.
//! * **Awkward starts**: a start closer than the margin to the map (but not touching it) relaxes
//!   the margin to half its clearance for the first `start_escape` metres; a start wedged so
//!   tightly that no primitive fits makes the search exhaust the lattice at once, and it is repeated
//!   on a lattice of half the resolutions and step (`refine_below`).
//! * **Result**: a [`ReferencePath`] from the start pose to exactly the goal, points at most
//!   `collision_step` apart, each labelled with the gear that reaches it (the first with the gear
//!   of the first motion); headings are continuous (unwrapped), so the last heading equals the
//!   goal's up to a multiple of 2 pi. Every path passes a final check (start, goal, spacing,
//!   collision) before it is returned; a failed search returns an error, never a path.
//!
//! A [`HybridAStar`] is built once per scene and goal (the distance field and the Dijkstra
//! heuristic are the costly parts) and is `Send + Sync`: [`HybridAStar::plan`] takes `&self`.

use crate::classical::reeds_shepp::{self, RsPath};
use crate::classical::reference_path::{Gear, PathPoint, ReferencePath};
use rstp_proto::geometry::{GeometryError, StaticWorld};
use rstp_proto::map::StaticMap;
use rstp_proto::pose::wrap_angle;
use rstp_proto::scene::Bounds;
use rstp_proto::{Pose, Scene, Vehicle};
use serde::{Deserialize, Serialize};
use std::cmp::Ordering;
use std::collections::BinaryHeap;
use std::f64::consts::{PI, SQRT_2, TAU};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tracing::{debug, trace};

/// Settings of the search. Distances in metres, angles in radians, costs in metres of driving.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct HybridAStarConfig {
    /// Size of a lattice cell in x and y (m).
    pub xy_resolution: f64,
    /// Size of a lattice cell in heading (rad).
    pub yaw_resolution: f64,
    /// Number of steering angles of the primitives, evenly spread over [-max, max] (odd numbers
    /// include driving straight).
    pub steer_samples: usize,
    /// Arc length of one primitive (m); at least the cell diagonal, so a primitive leaves its cell.
    pub step_length: f64,
    /// Largest spacing of the collision-checked samples, which are also the path's points (m).
    pub collision_step: f64,
    /// Smallest allowed distance between the footprint and the map (m).
    pub safety_margin: f64,
    /// Cost factor of reverse driving (1 = as cheap as forwards).
    pub reverse_penalty: f64,
    /// Cost of each change of direction (m).
    pub gear_switch_cost: f64,
    /// Cost per metre of full-lock steering (scaled by |delta| / max_steer).
    pub steer_cost: f64,
    /// Cost per primitive of a steering change, times |delta change| / max_steer (so a change
    /// from full left to full right costs twice this).
    pub steer_change_cost: f64,
    /// Weight of the heuristic (1 = A*, larger is greedier and faster).
    pub heuristic_weight: f64,
    /// Grid size of the holonomic Dijkstra heuristic (m).
    pub heuristic_resolution: f64,
    /// Try a Reeds–Shepp shot to the goal every this many expansions (0 = only near the goal).
    pub analytic_every: usize,
    /// Try a shot at every expansion whose holonomic distance to the goal is below this (m).
    pub analytic_radius: f64,
    /// How many Reeds–Shepp words (cheapest first, by the search's cost) one shot tries.
    pub analytic_candidates: usize,
    /// When the start itself is closer than `safety_margin` to the map (but not touching it), the
    /// margin is relaxed to half the start's clearance for the first this many metres of the
    /// path, so the car can drive away from the wall; 0 reports such starts as in collision.
    pub start_escape: f64,
    /// When the search exhausts the lattice within this many expansions (typically a start wedged
    /// between walls, where every primitive is too long to wiggle out), it is repeated once on a
    /// lattice of half the cell sizes and half the step. 0 disables the retry.
    pub refine_below: usize,
    /// Give up after this many expansions (both lattices together).
    pub max_expansions: usize,
    /// Give up after this much wall-clock time (s); non-positive or infinite: no limit.
    pub time_limit_s: f64,
}

impl Default for HybridAStarConfig {
    fn default() -> Self {
        Self {
            xy_resolution: 0.1,
            yaw_resolution: 5f64.to_radians(),
            steer_samples: 5,
            step_length: 0.15,
            collision_step: 0.02,
            safety_margin: 0.03,
            reverse_penalty: 2.0,
            gear_switch_cost: 1.0,
            steer_cost: 0.1,
            steer_change_cost: 0.2,
            heuristic_weight: 1.5,
            heuristic_resolution: 0.05,
            analytic_every: 10,
            analytic_radius: 3.0,
            analytic_candidates: 4,
            start_escape: 0.5,
            refine_below: 300,
            max_expansions: 200_000,
            time_limit_s: 2.0,
        }
    }
}

impl HybridAStarConfig {
    /// Check that every setting is usable; the message names the bad one.
    pub fn validate(&self) -> Result<(), String> {
        let positive = [
            ("xy_resolution", self.xy_resolution),
            ("yaw_resolution", self.yaw_resolution),
            ("step_length", self.step_length),
            ("collision_step", self.collision_step),
            ("heuristic_resolution", self.heuristic_resolution),
            ("heuristic_weight", self.heuristic_weight),
        ];
        for (name, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!("{name} must be a positive number, got {v}"));
            }
        }
        let non_negative = [
            ("safety_margin", self.safety_margin),
            ("gear_switch_cost", self.gear_switch_cost),
            ("steer_cost", self.steer_cost),
            ("steer_change_cost", self.steer_change_cost),
            ("analytic_radius", self.analytic_radius),
            ("start_escape", self.start_escape),
        ];
        for (name, v) in non_negative {
            if !(v.is_finite() && v >= 0.0) {
                return Err(format!("{name} must be >= 0, got {v}"));
            }
        }
        if !(self.reverse_penalty.is_finite() && self.reverse_penalty >= 1.0) {
            return Err(format!("reverse_penalty must be >= 1, got {}", self.reverse_penalty));
        }
        if self.steer_samples == 0 || self.steer_samples > 64 {
            return Err(format!("steer_samples must be 1 ..= 64, got {}", self.steer_samples));
        }
        if self.analytic_candidates == 0 {
            return Err("analytic_candidates must be at least 1 (shots are how the search ends)".into());
        }
        if self.yaw_resolution > PI {
            return Err(format!("yaw_resolution must be at most pi, got {}", self.yaw_resolution));
        }
        if self.step_length < self.xy_resolution * SQRT_2 {
            return Err(format!(
                "step_length {} is shorter than the cell diagonal {:.4}: primitives would not leave their cell",
                self.step_length,
                self.xy_resolution * SQRT_2
            ));
        }
        if self.time_limit_s.is_nan() {
            return Err("time_limit_s is NaN".into());
        }
        Ok(())
    }

    fn time_limit(&self) -> Option<Duration> {
        (self.time_limit_s.is_finite() && self.time_limit_s > 0.0).then(|| Duration::from_secs_f64(self.time_limit_s))
    }
}

/// Why no path was returned. A failed search never returns a path.
#[derive(Debug, thiserror::Error)]
pub enum HybridAStarError {
    #[error("invalid Hybrid A* configuration: {0}")]
    InvalidConfig(String),
    #[error("the map cannot be turned into collision shapes: {0}")]
    Geometry(#[from] GeometryError),
    #[error("start {pose:?} is in collision (closer than the safety margin to the map)")]
    StartInCollision { pose: Pose },
    #[error("goal {pose:?} is in collision (closer than the safety margin to the map)")]
    GoalInCollision { pose: Pose },
    #[error("start {pose:?} lies outside the planning bounds")]
    StartOutOfBounds { pose: Pose },
    #[error("goal {pose:?} lies outside the planning bounds")]
    GoalOutOfBounds { pose: Pose },
    #[error("start or goal pose is not finite")]
    NotFinite,
    #[error("no path: the search space is exhausted after {expanded} expansions")]
    NoPath { expanded: usize },
    #[error("time limit reached after {expanded} expansions ({elapsed:?})")]
    Timeout { expanded: usize, elapsed: Duration },
    #[error("expansion limit reached ({expanded} expansions)")]
    ExpansionLimit { expanded: usize },
    #[error("stopped by its caller after {expanded} expansions")]
    Stopped { expanded: usize },
    #[error("internal error: the found path failed its final check ({0})")]
    InvalidPath(String),
}

impl HybridAStarError {
    /// A short machine-readable name of the variant.
    pub fn kind(&self) -> &'static str {
        match self {
            Self::InvalidConfig(_) => "invalid_config",
            Self::Geometry(_) => "geometry",
            Self::StartInCollision { .. } => "start_in_collision",
            Self::GoalInCollision { .. } => "goal_in_collision",
            Self::StartOutOfBounds { .. } => "start_out_of_bounds",
            Self::GoalOutOfBounds { .. } => "goal_out_of_bounds",
            Self::NotFinite => "not_finite",
            Self::NoPath { .. } => "no_path",
            Self::Timeout { .. } => "timeout",
            Self::ExpansionLimit { .. } => "expansion_limit",
            Self::Stopped { .. } => "stopped",
            Self::InvalidPath(_) => "invalid_path",
        }
    }
}

/// What a search did.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct SearchStats {
    /// Lattice cells expanded.
    pub expanded: usize,
    /// Successor nodes pushed onto the open list.
    pub generated: usize,
    /// Reeds–Shepp words tried as shots.
    pub analytic_attempts: usize,
    /// Length of the final Reeds–Shepp shot (m).
    pub analytic_length: f64,
    /// Cost of the path by the search's cost model.
    pub cost: f64,
    /// Wall-clock time of the search (ms).
    pub elapsed_ms: f64,
    /// The path was found on the refined lattice (see [`HybridAStarConfig::refine_below`]).
    pub refined: bool,
}

/// A found path and how it was found.
#[derive(Debug, Clone)]
pub struct HybridAStarResult {
    pub path: ReferencePath,
    pub stats: SearchStats,
}

// ---------------------------------------------------------------------------------------------
// Geometry helpers: exact point-polygon distances, a distance field and the circle cover.

fn point_segment_distance(p: [f64; 2], a: [f64; 2], b: [f64; 2]) -> f64 {
    let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
    let len2 = dx * dx + dy * dy;
    let t = if len2 > 0.0 { (((p[0] - a[0]) * dx + (p[1] - a[1]) * dy) / len2).clamp(0.0, 1.0) } else { 0.0 };
    (p[0] - a[0] - t * dx).hypot(p[1] - a[1] - t * dy)
}

fn point_in_polygon(p: [f64; 2], poly: &[[f64; 2]]) -> bool {
    let n = poly.len();
    let mut inside = false;
    let mut j = n.wrapping_sub(1);
    for i in 0..n {
        let (a, b) = (poly[i], poly[j]);
        if (a[1] > p[1]) != (b[1] > p[1]) && p[0] < (b[0] - a[0]) * (p[1] - a[1]) / (b[1] - a[1]) + a[0] {
            inside = !inside;
        }
        j = i;
    }
    inside
}

/// The polygons with their bounding boxes, for exact point distances.
struct Polygons {
    polys: Vec<(Vec<[f64; 2]>, [f64; 4])>,
}

impl Polygons {
    fn new(map: &StaticMap) -> Self {
        let polys = map
            .polygons
            .iter()
            .filter(|p| p.len() >= 3)
            .map(|p| {
                let mut bb = [f64::INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY];
                for v in p {
                    bb = [bb[0].min(v[0]), bb[1].min(v[1]), bb[2].max(v[0]), bb[3].max(v[1])];
                }
                (p.clone(), bb)
            })
            .collect();
        Self { polys }
    }

    /// Distance from a point to the nearest polygon (0 inside one), capped at `cap`.
    fn distance(&self, p: [f64; 2], cap: f64) -> f64 {
        Self::distance_among(&self.polys, p, cap)
    }

    /// [`Self::distance`] among `polys` (polygons with their bounding boxes).
    fn distance_among(polys: &[(Vec<[f64; 2]>, [f64; 4])], p: [f64; 2], cap: f64) -> f64 {
        let mut best = cap;
        for (poly, bb) in polys {
            let dx = (bb[0] - p[0]).max(0.0).max(p[0] - bb[2]);
            let dy = (bb[1] - p[1]).max(0.0).max(p[1] - bb[3]);
            if dx.hypot(dy) >= best {
                continue;
            }
            if point_in_polygon(p, poly) {
                return 0.0;
            }
            let n = poly.len();
            for i in 0..n {
                best = best.min(point_segment_distance(p, poly[i], poly[(i + 1) % n]));
            }
        }
        best
    }
}

/// Exact distances to the map at the nodes of a fine grid. At any point the true distance lies
/// within `err` of the value at the nearest node (distance is 1-Lipschitz).
#[derive(Clone)]
struct DistanceField {
    x0: f64,
    y0: f64,
    res: f64,
    nx: usize,
    ny: usize,
    err: f64,
    d: Vec<f32>,
}

impl DistanceField {
    fn new(polys: &Polygons, x_range: (f64, f64), y_range: (f64, f64), res: f64, cap: f64) -> Self {
        let nx = ((x_range.1 - x_range.0) / res).ceil() as usize + 1;
        let ny = ((y_range.1 - y_range.0) / res).ceil() as usize + 1;
        // Half the cell diagonal plus the f32 rounding slack.
        let err = res * SQRT_2 / 2.0 + 1e-6;
        // Nodes farther than `cap` from every polygon hold `cap` (as f32, rounded down).
        let far = cap as f32;
        let far = if (far as f64) > cap { f32_prev(far) } else { far };
        let mut field = Self { x0: x_range.0, y0: y_range.0, res, nx, ny, err, d: vec![far; nx * ny] };
        field.lower_to(polys, cap);
        field
    }

    /// Each node's value lowered to its distance to `polys` (capped at `cap`) where that is
    /// nearer: the field of the union of the polygons it had and `polys`.
    ///
    /// Only the nodes within `cap` of a polygon's bounding box can change (every stored distance is
    /// capped at `cap` already), so each polygon visits those alone: a box of 0.5 m costs a few
    /// thousand nodes, not the whole grid.
    fn lower_to(&mut self, polys: &Polygons, cap: f64) {
        if self.nx == 0 || self.ny == 0 {
            return;
        }
        // The node index range [lo, hi] (clamped to the grid) covering [a, b] on an axis from `o`.
        let range = |a: f64, b: f64, o: f64, n: usize| -> Option<(usize, usize)> {
            let lo = ((a - o) / self.res).floor().max(0.0);
            let hi = ((b - o) / self.res).ceil().min((n - 1) as f64);
            (lo.is_finite() && hi.is_finite() && lo <= hi).then_some((lo as usize, hi as usize))
        };
        for entry in &polys.polys {
            let bb = entry.1;
            let (Some((i0, i1)), Some((j0, j1))) = (range(bb[0] - cap, bb[2] + cap, self.x0, self.nx), range(bb[1] - cap, bb[3] + cap, self.y0, self.ny)) else {
                continue;
            };
            for j in j0..=j1 {
                for i in i0..=i1 {
                    let p = [self.x0 + i as f64 * self.res, self.y0 + j as f64 * self.res];
                    // Stored as f32 rounded down, so the stored value never exceeds the true one.
                    let exact = Polygons::distance_among(std::slice::from_ref(entry), p, cap);
                    let v = exact as f32;
                    let v = if (v as f64) > exact { f32_prev(v) } else { v };
                    let d = &mut self.d[j * self.nx + i];
                    *d = d.min(v);
                }
            }
        }
    }

    /// Lower and upper bounds on the distance at (x, y), or `None` outside the grid.
    #[inline]
    fn bounds_at(&self, x: f64, y: f64) -> Option<(f64, f64)> {
        // Nearest node: truncation of the non-negative coordinate + 0.5 (cheaper than `round`).
        let fi = (x - self.x0) / self.res + 0.5;
        let fj = (y - self.y0) / self.res + 0.5;
        if !(fi >= 0.0 && fj >= 0.0) {
            return None;
        }
        let (i, j) = (fi as usize, fj as usize);
        if i >= self.nx || j >= self.ny {
            return None;
        }
        let v = self.d[j * self.nx + i] as f64;
        Some((v - self.err, v + self.err))
    }
}

fn f32_prev(v: f32) -> f32 {
    if v > 0.0 {
        f32::from_bits(v.to_bits() - 1)
    } else {
        v
    }
}

/// The map-dependent part of the planner, shared by the planners of different goals.
struct MapData {
    vehicle: Vehicle,
    bounds: Bounds,
    world: StaticWorld,
    polys: Polygons,
    field: DistanceField,
    margin: f64,
    /// Circle centres along the footprint's axis (offsets from the rear axle, m) and their radius.
    circle_offsets: Vec<f64>,
    circle_radius: f64,
    /// Points of the footprint in the car frame (corners and axis points) for the quick reject.
    probe_points: Vec<[f64; 2]>,
    /// Distance from the rear axle to the footprint's boundary (m).
    inner_radius: f64,
    /// The holonomic heuristic's open cells per grid resolution (they depend on the map alone, and
    /// the splicer plans a manoeuvre to a new goal for every join: [`Holonomic::new`]).
    open_cells: std::sync::Mutex<Vec<(u64, Arc<Vec<bool>>)>>,
}

/// The outcome of the quick test of one pose.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Quick {
    Free,
    Blocked,
    Unknown,
}

/// Distance fields of static maps ([`MapData::with_walls`]), keyed by the map, the bounds, the
/// vehicle's cover and the cap: the route guide plans on the same map with other walls (the
/// standing boxes) in every request, and the map's field is most of a planner's cost to build.
static MAP_FIELDS: std::sync::Mutex<Vec<(u64, Arc<DistanceField>)>> = std::sync::Mutex::new(Vec::new());

/// Maps whose fields [`MAP_FIELDS`] keeps (the oldest goes first).
const MAP_FIELDS_KEPT: usize = 4;

fn map_field_key(map: &StaticMap, bounds: &Bounds, numbers: &[f64]) -> u64 {
    use std::hash::{Hash, Hasher};
    let mut h = std::collections::hash_map::DefaultHasher::new();
    for poly in &map.polygons {
        poly.len().hash(&mut h);
        for v in poly {
            v[0].to_bits().hash(&mut h);
            v[1].to_bits().hash(&mut h);
        }
    }
    for v in [bounds.x_min, bounds.x_max, bounds.y_min, bounds.y_max].iter().chain(numbers) {
        v.to_bits().hash(&mut h);
    }
    h.finish()
}

impl MapData {
    #[cfg(test)]
    fn new(scene: &Scene, margin: f64) -> Result<Self, HybridAStarError> {
        Self::with_walls(scene, &[], margin)
    }

    /// The map data of `scene`'s map with `walls` added as polygons. With walls, the map's own
    /// distance field comes from [`MAP_FIELDS`] (computed once) and only the walls' distances
    /// are computed; the field is the same as that of one map holding both.
    fn with_walls(scene: &Scene, walls: &[Vec<[f64; 2]>], margin: f64) -> Result<Self, HybridAStarError> {
        let vehicle = scene.vehicle.clone();
        let mut map = scene.map.clone();
        map.polygons.extend(walls.iter().cloned());
        let world = StaticWorld::new(&map)?;
        let polys = Polygons::new(&map);
        let (front, rear, hw) =
            (vehicle.wheelbase + vehicle.front_overhang, vehicle.rear_overhang, vehicle.width / 2.0);
        let length = front + rear;
        let n = ((length / vehicle.width) * 1.5).ceil().clamp(1.0, 16.0) as usize;
        let half = length / (2.0 * n as f64);
        let circle_offsets: Vec<f64> = (0..n).map(|k| -rear + half * (2 * k + 1) as f64).collect();
        let circle_radius = half.hypot(hw);
        let mut probe_points = vec![[-rear, -hw], [front, -hw], [front, hw], [-rear, hw], [0.0, 0.0]];
        probe_points.extend(circle_offsets.iter().map(|&c| [c, 0.0]));
        let reach = front.hypot(hw).max(rear.hypot(hw));
        let b = scene.bounds;
        let field_res = 0.02;
        let cap = (circle_radius + margin + 4.0 * field_res).max(0.25);
        let x_range = (b.x_min - reach - field_res, b.x_max + reach + field_res);
        let y_range = (b.y_min - reach - field_res, b.y_max + reach + field_res);
        let field = if walls.is_empty() {
            DistanceField::new(&polys, x_range, y_range, field_res, cap)
        } else {
            let key = map_field_key(&scene.map, &b, &[reach, field_res, cap]);
            // A poisoned lock only means another thread panicked while holding it; the list holds
            // whole entries (each pushed complete), so it is used as it is.
            let cached = MAP_FIELDS.lock().unwrap_or_else(std::sync::PoisonError::into_inner).iter().find(|(k, _)| *k == key).map(|(_, f)| Arc::clone(f));
            let base = match cached {
                Some(f) => f,
                None => {
                    let f = Arc::new(DistanceField::new(&Polygons::new(&scene.map), x_range, y_range, field_res, cap));
                    let mut list = MAP_FIELDS.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
                    // Another planning thread may have kept the same map meanwhile: one entry each.
                    if !list.iter().any(|(k, _)| *k == key) {
                        if list.len() >= MAP_FIELDS_KEPT {
                            list.remove(0);
                        }
                        list.push((key, Arc::clone(&f)));
                    }
                    f
                }
            };
            let mut field = (*base).clone();
            field.lower_to(&Polygons::new(&StaticMap { polygons: walls.to_vec() }), cap);
            field
        };
        let inner_radius = hw.min(rear).min(front).max(0.0);
        Ok(Self {
            vehicle,
            bounds: b,
            world,
            polys,
            field,
            margin,
            circle_offsets,
            circle_radius,
            probe_points,
            inner_radius,
            open_cells: std::sync::Mutex::new(Vec::new()),
        })
    }

    /// The cells of the `nx` x `ny` grid of resolution `res` from the bounds' lower corner whose
    /// centre is at least `need` from the map (see [`Holonomic`]), computed once per resolution.
    fn open_cells(&self, res: f64, nx: usize, ny: usize, need: f64) -> Arc<Vec<bool>> {
        let key = res.to_bits();
        let cached = |list: &Vec<(u64, Arc<Vec<bool>>)>| list.iter().find(|(k, _)| *k == key).map(|(_, v)| Arc::clone(v));
        // A poisoned lock only means another thread panicked while holding it; the list is
        // still whole (entries are pushed complete), so it is used as it is.
        if let Some(v) = cached(&self.open_cells.lock().unwrap_or_else(std::sync::PoisonError::into_inner)) {
            return v;
        }
        let b = self.bounds;
        let mut open = vec![false; nx * ny];
        for j in 0..ny {
            for i in 0..nx {
                let p = [b.x_min + (i as f64 + 0.5) * res, b.y_min + (j as f64 + 0.5) * res];
                open[j * nx + i] = need <= 0.0 || self.polys.distance(p, need + 1e-9) >= need;
            }
        }
        let open = Arc::new(open);
        let mut list = self.open_cells.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        if let Some(v) = cached(&list) {
            return v;
        }
        list.push((key, Arc::clone(&open)));
        open
    }

    #[inline]
    fn quick(&self, p: &Pose) -> Quick {
        let (s, c) = p.yaw.sin_cos();
        let need = self.circle_radius + self.margin;
        let mut all_free = true;
        for &o in &self.circle_offsets {
            match self.field.bounds_at(p.x + c * o, p.y + s * o) {
                Some((lo, _)) if lo >= need => {}
                Some(_) => {
                    all_free = false;
                    break;
                }
                None => return Quick::Unknown,
            }
        }
        if all_free {
            return Quick::Free;
        }
        for q in &self.probe_points {
            let (x, y) = (p.x + c * q[0] - s * q[1], p.y + s * q[0] + c * q[1]);
            if let Some((_, hi)) = self.field.bounds_at(x, y) {
                if hi < self.margin {
                    return Quick::Blocked;
                }
            }
        }
        Quick::Unknown
    }

    /// True when the footprint at `p` keeps the safety margin from the map and the rear axle lies
    /// inside the bounds.
    #[inline]
    fn free(&self, p: &Pose) -> bool {
        if !self.bounds.contains(p.x, p.y) {
            return false;
        }
        match self.quick(p) {
            Quick::Free => true,
            Quick::Blocked => false,
            Quick::Unknown => self.exact_free(p),
        }
    }

    fn exact_free(&self, p: &Pose) -> bool {
        self.exact_free_with(p, self.margin)
    }

    fn exact_free_with(&self, p: &Pose, margin: f64) -> bool {
        let cap = margin.max(1e-6);
        let c = self.world.clearance(&self.vehicle, p, cap);
        c > 0.0 && c >= margin
    }
}

// ---------------------------------------------------------------------------------------------
// The holonomic heuristic.

#[derive(Clone, Copy, PartialEq)]
struct Keyed(f64, u32);

impl Eq for Keyed {}
impl PartialOrd for Keyed {
    fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
        Some(self.cmp(other))
    }
}
impl Ord for Keyed {
    /// Reversed, so `BinaryHeap` pops the smallest key.
    fn cmp(&self, other: &Self) -> Ordering {
        other.0.total_cmp(&self.0).then_with(|| other.1.cmp(&self.1))
    }
}

/// Dijkstra distances from the goal over the grid of rear-axle positions that can be collision
/// free: a cell is open when its centre is at least `inner_radius + margin - res / sqrt(2)` from
/// the map, so every pose with the margin lies in an open cell and every path of such poses in a
/// connected set of open cells (8-connected).
struct Holonomic {
    x0: f64,
    y0: f64,
    res: f64,
    nx: usize,
    ny: usize,
    dist: Vec<f32>,
}

impl Holonomic {
    fn new(map: &MapData, goal: &Pose, res: f64) -> Self {
        let b = map.bounds;
        let nx = ((b.x_max - b.x_min) / res).ceil().max(1.0) as usize;
        let ny = ((b.y_max - b.y_min) / res).ceil().max(1.0) as usize;
        let need = map.inner_radius + map.margin - res / SQRT_2;
        let open = map.open_cells(res, nx, ny, need);
        let mut dist = vec![f64::INFINITY; nx * ny];
        let mut this = Self { x0: b.x_min, y0: b.y_min, res, nx, ny, dist: Vec::new() };
        if let Some(g) = this.cell(goal.x, goal.y) {
            let mut heap = BinaryHeap::new();
            dist[g] = 0.0;
            heap.push(Keyed(0.0, g as u32));
            let steps: [(i64, i64, f64); 8] = [
                (1, 0, 1.0),
                (-1, 0, 1.0),
                (0, 1, 1.0),
                (0, -1, 1.0),
                (1, 1, SQRT_2),
                (1, -1, SQRT_2),
                (-1, 1, SQRT_2),
                (-1, -1, SQRT_2),
            ];
            while let Some(Keyed(d, k)) = heap.pop() {
                let k = k as usize;
                if d > dist[k] {
                    continue;
                }
                let (i, j) = ((k % nx) as i64, (k / nx) as i64);
                for (di, dj, w) in steps {
                    let (ni, nj) = (i + di, j + dj);
                    if ni < 0 || nj < 0 || ni >= nx as i64 || nj >= ny as i64 {
                        continue;
                    }
                    let nk = nj as usize * nx + ni as usize;
                    if !open[nk] {
                        continue;
                    }
                    let nd = d + w * res;
                    if nd < dist[nk] {
                        dist[nk] = nd;
                        heap.push(Keyed(nd, nk as u32));
                    }
                }
            }
        }
        this.dist = dist.into_iter().map(|d| d as f32).collect();
        this
    }

    fn cell(&self, x: f64, y: f64) -> Option<usize> {
        let fi = ((x - self.x0) / self.res).floor();
        let fj = ((y - self.y0) / self.res).floor();
        if !(fi >= 0.0 && fj >= 0.0) {
            return None;
        }
        let (i, j) = (fi as usize, fj as usize);
        (i < self.nx && j < self.ny).then_some(j * self.nx + i)
    }

    /// Grid distance to the goal (m), infinite when the goal cannot be reached.
    fn at(&self, x: f64, y: f64) -> f64 {
        self.cell(x, y).map(|k| self.dist[k] as f64).unwrap_or(f64::INFINITY)
    }
}

// ---------------------------------------------------------------------------------------------
// The search.

#[derive(Debug, Clone, Copy)]
struct Primitive {
    curvature: f64,
    steer_frac: f64,
    dir: i8,
}

/// The relaxed margin near a start that is closer than the margin to the map.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Relief {
    margin: f64,
    length: f64,
}

#[derive(Debug, Clone, Copy)]
struct Node {
    pose: Pose,
    g: f64,
    /// Arc length driven from the start (m).
    s: f64,
    /// The open-list key includes the Reeds–Shepp part of the heuristic (it is added lazily, when
    /// the node is first popped).
    full_h: bool,
    parent: u32,
    /// Index into the primitives of the primitive that reached this node (`u16::MAX` at the start).
    prim: u16,
}

const NONE: u32 = u32::MAX;

/// Drive signed arc length `s` with curvature `k` from `p` (exact).
#[inline]
fn arc(p: &Pose, k: f64, s: f64) -> Pose {
    if k.abs() < 1e-12 {
        Pose::new(p.x + s * p.yaw.cos(), p.y + s * p.yaw.sin(), p.yaw)
    } else {
        let yaw = p.yaw + k * s;
        Pose::new(p.x + (yaw.sin() - p.yaw.sin()) / k, p.y - (yaw.cos() - p.yaw.cos()) / k, yaw)
    }
}

/// The discretisation of one search: cell sizes, primitive length and the lattice's extent.
#[derive(Debug, Clone, Copy)]
struct Lattice {
    xy: f64,
    yaw: f64,
    step: f64,
    /// Samples (collision checks, path points) per primitive.
    samples: usize,
    nx: usize,
    ny: usize,
    nyaw: usize,
}

impl Lattice {
    fn new(b: &Bounds, xy: f64, yaw: f64, step: f64, collision_step: f64) -> Result<Self, HybridAStarError> {
        let nx = ((b.x_max - b.x_min) / xy).ceil().max(1.0) as usize + 1;
        let ny = ((b.y_max - b.y_min) / xy).ceil().max(1.0) as usize + 1;
        let nyaw = (TAU / yaw).ceil().max(1.0) as usize;
        if nx.saturating_mul(ny).saturating_mul(nyaw) > 50_000_000 {
            return Err(HybridAStarError::InvalidConfig(format!(
                "the lattice would have {nx} x {ny} x {nyaw} cells; use coarser resolutions"
            )));
        }
        let samples = (step / collision_step).ceil().max(1.0) as usize;
        Ok(Self { xy, yaw, step, samples, nx, ny, nyaw })
    }

    fn cells(&self) -> usize {
        self.nx * self.ny * self.nyaw
    }

    fn cell(&self, b: &Bounds, p: &Pose) -> Option<usize> {
        let fi = ((p.x - b.x_min) / self.xy).floor();
        let fj = ((p.y - b.y_min) / self.xy).floor();
        if !(fi >= 0.0 && fj >= 0.0) {
            return None;
        }
        let (i, j) = (fi as usize, fj as usize);
        if i >= self.nx || j >= self.ny {
            return None;
        }
        let a = (wrap_angle(p.yaw) + PI) / self.yaw;
        let k = (a.floor().max(0.0) as usize) % self.nyaw;
        Some((k * self.ny + j) * self.nx + i)
    }
}

/// Hybrid A* for one scene and goal. Build once, query from any number of threads.
pub struct HybridAStar {
    map: Arc<MapData>,
    config: HybridAStarConfig,
    goal: Pose,
    heuristic: Holonomic,
    radius: f64,
    primitives: Vec<Primitive>,
    lattice: Lattice,
    /// The refined lattice of the retry (`None` when disabled or too large).
    fine: Option<Lattice>,
}

impl std::fmt::Debug for HybridAStar {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("HybridAStar").field("goal", &self.goal).field("config", &self.config).finish_non_exhaustive()
    }
}

impl HybridAStar {
    /// A planner to the scene's goal.
    pub fn new(scene: &Scene, config: HybridAStarConfig) -> Result<Self, HybridAStarError> {
        Self::with_goal(scene, scene.goal, config)
    }

    /// A planner to `goal` in `scene`'s static map.
    pub fn with_goal(scene: &Scene, goal: Pose, config: HybridAStarConfig) -> Result<Self, HybridAStarError> {
        Self::on_map(scene, &[], goal, config)
    }

    /// A planner to the scene's goal on its map with `walls` added as polygons (the route guide's
    /// standing boxes). The map's own distance field is computed once per map and kept for the
    /// next call, so that a request pays for its walls alone.
    pub fn with_walls(scene: &Scene, walls: &[Vec<[f64; 2]>], config: HybridAStarConfig) -> Result<Self, HybridAStarError> {
        Self::on_map(scene, walls, scene.goal, config)
    }

    fn on_map(scene: &Scene, walls: &[Vec<[f64; 2]>], goal: Pose, config: HybridAStarConfig) -> Result<Self, HybridAStarError> {
        config.validate().map_err(HybridAStarError::InvalidConfig)?;
        scene.vehicle.validate().map_err(HybridAStarError::InvalidConfig)?;
        let b = scene.bounds;
        if !(b.x_min < b.x_max && b.y_min < b.y_max) {
            return Err(HybridAStarError::InvalidConfig(format!("scene bounds are empty: {b:?}")));
        }
        let started = Instant::now();
        let map = Arc::new(MapData::with_walls(scene, walls, config.safety_margin)?);
        debug!(elapsed_ms = started.elapsed().as_secs_f64() * 1e3, walls = walls.len(), "hybrid A*: distance field built");
        Self::build(map, goal, config)
    }

    /// A planner to another goal on the same map, sharing the map data (only the heuristic is
    /// recomputed).
    pub fn for_goal(&self, goal: Pose) -> Result<Self, HybridAStarError> {
        Self::build(Arc::clone(&self.map), goal, self.config.clone())
    }

    fn build(map: Arc<MapData>, goal: Pose, config: HybridAStarConfig) -> Result<Self, HybridAStarError> {
        if !goal.is_finite() {
            return Err(HybridAStarError::NotFinite);
        }
        if !map.bounds.contains(goal.x, goal.y) {
            return Err(HybridAStarError::GoalOutOfBounds { pose: goal });
        }
        if !map.free(&goal) {
            return Err(HybridAStarError::GoalInCollision { pose: goal });
        }
        let started = Instant::now();
        let heuristic = Holonomic::new(&map, &goal, config.heuristic_resolution);
        debug!(elapsed_ms = started.elapsed().as_secs_f64() * 1e3, "hybrid A*: holonomic heuristic built");
        let v = &map.vehicle;
        let radius = v.min_turning_radius();
        let n = config.steer_samples;
        let mut primitives = Vec::with_capacity(2 * n);
        for dir in [1i8, -1] {
            for i in 0..n {
                let frac = if n == 1 { 0.0 } else { -1.0 + 2.0 * i as f64 / (n - 1) as f64 };
                let delta = frac * v.max_steer;
                primitives.push(Primitive { curvature: delta.tan() / v.wheelbase, steer_frac: frac, dir });
            }
        }
        let b = map.bounds;
        let cs = config.collision_step;
        let lattice = Lattice::new(&b, config.xy_resolution, config.yaw_resolution, config.step_length, cs)?;
        let fine = if config.refine_below > 0 {
            Lattice::new(&b, config.xy_resolution / 2.0, config.yaw_resolution / 2.0, config.step_length / 2.0, cs).ok()
        } else {
            None
        };
        Ok(Self { map, config, goal, heuristic, radius, primitives, lattice, fine })
    }

    pub fn goal(&self) -> Pose {
        self.goal
    }

    pub fn config(&self) -> &HybridAStarConfig {
        &self.config
    }

    pub fn vehicle(&self) -> &Vehicle {
        &self.map.vehicle
    }

    /// The turning radius of the primitives and Reeds–Shepp shots (m).
    pub fn turning_radius(&self) -> f64 {
        self.radius
    }

    /// The planning bounds (rear-axle positions).
    pub fn bounds(&self) -> Bounds {
        self.map.bounds
    }

    /// True when the planner accepts `pose`: rear axle inside the bounds and the footprint at
    /// least the safety margin away from the map.
    pub fn is_free(&self, pose: &Pose) -> bool {
        pose.is_finite() && self.map.free(pose)
    }

    /// Holonomic distance (m) from (x, y) to the goal around the obstacles, `None` when the goal
    /// cannot be reached from there even ignoring the heading.
    pub fn holonomic_distance(&self, x: f64, y: f64) -> Option<f64> {
        let d = self.heuristic.at(x, y);
        d.is_finite().then_some(d)
    }

    /// The heuristic: the larger of the holonomic distance and the Reeds–Shepp length to the goal,
    /// infinite where the holonomic grid rules the pose out, except inside the relaxed zone near
    /// the start, where such a pose (the grid assumes the full margin) gets the Reeds–Shepp length.
    fn node_heuristic(&self, p: &Pose, s: f64, relief: Option<&Relief>) -> f64 {
        self.node_heuristic_and_words(p, s, relief).0
    }

    /// [`Self::node_heuristic`], and the Reeds–Shepp words from `p` to the goal where it
    /// enumerated them (the search's shot from the same node then need not enumerate them again).
    fn node_heuristic_and_words(&self, p: &Pose, s: f64, relief: Option<&Relief>) -> (f64, Option<Vec<RsPath>>) {
        let hol = self.heuristic.at(p.x, p.y);
        if !hol.is_finite() && !relief.is_some_and(|r| s <= r.length) {
            return (f64::INFINITY, None);
        }
        let (words, rs) = reeds_shepp::candidates_and_shortest_length(p, &self.goal, self.radius);
        let h = if hol.is_finite() { hol.max(rs) } else { rs };
        (h, Some(words))
    }

    /// The pose `p`, reached after driving `s` metres from the start, is acceptable.
    #[inline]
    fn ok(&self, p: &Pose, s: f64, relief: Option<&Relief>) -> bool {
        match relief {
            Some(r) if s <= r.length => self.map.bounds.contains(p.x, p.y) && self.map.exact_free_with(p, r.margin),
            _ => self.map.free(p),
        }
    }

    /// Every sample of a primitive from `p` (reached after `s0` metres) is free; returns the end
    /// pose.
    fn drive(&self, lat: &Lattice, p: &Pose, s0: f64, prim: &Primitive, relief: Option<&Relief>) -> Option<Pose> {
        let n = lat.samples;
        let len = lat.step;
        let s = len * prim.dir as f64;
        let end = arc(p, prim.curvature, s);
        if !self.ok(&end, s0 + len, relief) {
            return None;
        }
        for k in 1..n {
            let f = k as f64 / n as f64;
            if !self.ok(&arc(p, prim.curvature, s * f), s0 + len * f, relief) {
                return None;
            }
        }
        Some(end)
    }

    fn prim_cost(&self, lat: &Lattice, prim: &Primitive, prev: Option<&Primitive>) -> f64 {
        let c = &self.config;
        let len = lat.step;
        let mut cost = if prim.dir < 0 { len * c.reverse_penalty } else { len };
        cost += c.steer_cost * prim.steer_frac.abs() * len;
        if let Some(q) = prev {
            // steer_frac spans [-1, 1]: a change of 2 is a full-range change; scale to |delta| / max.
            cost += c.steer_change_cost * (prim.steer_frac - q.steer_frac).abs();
            if q.dir != prim.dir {
                cost += c.gear_switch_cost;
            }
        }
        cost
    }

    /// Cost of a Reeds–Shepp path by the search's cost model, continuing from a node last driven
    /// in direction `prev_dir` (0 at the start).
    fn rs_cost(&self, path: &RsPath, prev_dir: i8) -> f64 {
        let c = &self.config;
        let mut cost = 0.0;
        let mut dir = prev_dir;
        let mut steer: Option<f64> = None;
        for seg in path.driven_segments(1e-9) {
            let l = seg.length.abs();
            let d = if seg.length < 0.0 { -1 } else { 1 };
            cost += if d < 0 { l * c.reverse_penalty } else { l };
            let frac = seg.steer.sign();
            cost += c.steer_cost * frac.abs() * l;
            if let Some(s) = steer {
                cost += c.steer_change_cost * (frac - s).abs();
            }
            if dir != 0 && dir != d {
                cost += c.gear_switch_cost;
            }
            dir = d;
            steer = Some(frac);
        }
        cost
    }

    /// Try the cheapest Reeds–Shepp words from `p` to the goal; the first collision-free one wins.
    fn shot(
        &self,
        p: &Pose,
        s0: f64,
        prev_dir: i8,
        relief: Option<&Relief>,
        words: Option<Vec<RsPath>>,
        attempts: &mut usize,
    ) -> Option<(RsPath, Vec<PathPoint>, f64)> {
        let mut cands: Vec<(f64, RsPath)> = words
            .unwrap_or_else(|| reeds_shepp::candidates(p, &self.goal, self.radius))
            .into_iter()
            .map(|c| (self.rs_cost(&c, prev_dir), c))
            .collect();
        cands.sort_by(|a, b| a.0.total_cmp(&b.0));
        for (cost, c) in cands.into_iter().take(self.config.analytic_candidates) {
            *attempts += 1;
            let ok = if relief.is_some_and(|r| s0 <= r.length) {
                let pts = c.sample(p, self.config.collision_step);
                let mut s = s0;
                pts.windows(2).all(|w| {
                    s += (w[1].x - w[0].x).hypot(w[1].y - w[0].y);
                    self.ok(&w[1].pose(), s, relief)
                })
            } else {
                self.rs_free(p, &c)
            };
            if ok {
                let pts = c.sample(p, self.config.collision_step);
                trace!(word = %c, "hybrid A*: shot accepted");
                return Some((c, pts, cost));
            }
        }
        None
    }

    /// Every sample of `path` from `p` (the very points [`RsPath::sample`] yields, computed the
    /// same way) is free. Checks a coarse subset from the far end first (collisions near the goal
    /// are the common failure), then the rest, without allocating.
    fn rs_free(&self, p: &Pose, path: &RsPath) -> bool {
        let step = self.config.collision_step;
        let mut segs: [(Pose, reeds_shepp::Segment, usize); 5] = [(*p, path.segments()[0], 0); 5];
        let mut m = 0;
        let mut q = *p;
        for seg in path.driven_segments(1e-9) {
            let n = (seg.length.abs() / step).ceil().max(1.0) as usize;
            segs[m] = (q, *seg, n);
            m += 1;
            q = reeds_shepp::advance(&q, seg.steer, seg.length, path.radius);
        }
        let sample = |i: usize, k: usize| {
            let (start, seg, n) = segs[i];
            reeds_shepp::advance(&start, seg.steer, seg.length * k as f64 / n as f64, path.radius)
        };
        // Pass `off` checks the samples k = n - off, n - off - STRIDE, ... of every segment.
        const STRIDE: usize = 6;
        for off in 0..STRIDE {
            for i in (0..m).rev() {
                let n = segs[i].2;
                if n <= off {
                    continue;
                }
                for k in (1..=n - off).rev().step_by(STRIDE) {
                    if !self.map.free(&sample(i, k)) {
                        return false;
                    }
                }
            }
        }
        true
    }

    /// Plan from `start` to the planner's goal (see the module documentation for what the path
    /// guarantees).
    pub fn plan(&self, start: &Pose) -> Result<HybridAStarResult, HybridAStarError> {
        self.plan_while(start, &|| true)
    }

    /// [`HybridAStar::plan`] asking `go_on` as often as the time limit is checked (every 32
    /// expansions): once it answers false, the search ends with [`HybridAStarError::Stopped`]
    /// (a caller that runs searches side by side stops the ones it no longer needs).
    pub fn plan_while(&self, start: &Pose, go_on: &(dyn Fn() -> bool + Sync)) -> Result<HybridAStarResult, HybridAStarError> {
        let started = Instant::now();
        if !start.is_finite() {
            return Err(HybridAStarError::NotFinite);
        }
        if !self.map.bounds.contains(start.x, start.y) {
            return Err(HybridAStarError::StartOutOfBounds { pose: *start });
        }
        let c = &self.config;
        let relief = if self.map.free(start) {
            None
        } else {
            let clearance = self.map.world.clearance(&self.map.vehicle, start, self.map.margin);
            if clearance <= 0.0 || c.start_escape <= 0.0 {
                return Err(HybridAStarError::StartInCollision { pose: *start });
            }
            debug!(clearance, "hybrid A*: start closer than the margin; relaxing it near the start");
            Some(Relief { margin: clearance / 2.0, length: c.start_escape })
        };
        let relief = relief.as_ref();
        let h0 = self.node_heuristic(start, 0.0, relief);
        if !h0.is_finite() {
            debug!(?start, "hybrid A*: goal unreachable in the holonomic grid");
            return Err(HybridAStarError::NoPath { expanded: 0 });
        }
        match self.search(&self.lattice, start, h0, relief, started, 0, go_on) {
            Err(HybridAStarError::NoPath { expanded }) if expanded > 0 && expanded < c.refine_below => {
                let Some(fine) = &self.fine else { return Err(HybridAStarError::NoPath { expanded }) };
                debug!(expanded, "hybrid A*: lattice exhausted early; retrying on the refined lattice");
                let mut res = self.search(fine, start, h0, relief, started, expanded, go_on)?;
                res.stats.refined = true;
                Ok(res)
            }
            other => other,
        }
    }

    /// One A* search on lattice `lat`; `prior` expansions were spent before (they count towards
    /// the limit). `go_on`: [`HybridAStar::plan_while`].
    #[allow(clippy::too_many_arguments)]
    fn search(
        &self,
        lat: &Lattice,
        start: &Pose,
        h0: f64,
        relief: Option<&Relief>,
        started: Instant,
        prior: usize,
        go_on: &(dyn Fn() -> bool + Sync),
    ) -> Result<HybridAStarResult, HybridAStarError> {
        let c = &self.config;
        let b = &self.map.bounds;
        let time_limit = c.time_limit();
        let w = c.heuristic_weight;
        let mut stats = SearchStats { expanded: prior, ..SearchStats::default() };
        let mut next_time_check = prior;
        let mut until_shot = 0usize;
        let ncells = lat.cells();
        let mut cell_node = vec![NONE; ncells];
        let mut closed = vec![0u64; ncells.div_ceil(64)];
        let mut nodes: Vec<Node> = Vec::with_capacity(4096);
        let mut open = BinaryHeap::with_capacity(4096);
        let Some(start_cell) = lat.cell(b, start) else {
            return Err(HybridAStarError::StartOutOfBounds { pose: *start });
        };
        nodes.push(Node { pose: *start, g: 0.0, s: 0.0, full_h: true, parent: NONE, prim: u16::MAX });
        cell_node[start_cell] = 0;
        open.push(Keyed(w * h0, 0));

        while let Some(Keyed(key, idx)) = open.pop() {
            let node = nodes[idx as usize];
            let Some(cell) = lat.cell(b, &node.pose) else { continue };
            if closed[cell / 64] & (1 << (cell % 64)) != 0 || cell_node[cell] != idx {
                continue;
            }
            // The Reeds–Shepp words from this node to the goal, where the lazy heuristic below
            // enumerated them and the node is expanded now (the shot takes them).
            let mut words = None;
            if !node.full_h {
                // Lazy heuristic: the node was queued with the holonomic part only (a lower bound
                // of the full heuristic); add the Reeds–Shepp part now and requeue if it grew.
                nodes[idx as usize].full_h = true;
                let (h, w_rs) = self.node_heuristic_and_words(&node.pose, node.s, relief);
                let full = node.g + w * h;
                if !full.is_finite() {
                    continue;
                }
                if full > key + 1e-9 {
                    open.push(Keyed(full, idx));
                    continue;
                }
                words = w_rs;
            }
            closed[cell / 64] |= 1 << (cell % 64);
            if stats.expanded >= next_time_check {
                next_time_check = stats.expanded + 32;
                if let Some(limit) = time_limit {
                    let elapsed = started.elapsed();
                    if elapsed > limit {
                        debug!(expanded = stats.expanded, "hybrid A*: time limit");
                        return Err(HybridAStarError::Timeout { expanded: stats.expanded, elapsed });
                    }
                }
                if !go_on() {
                    debug!(expanded = stats.expanded, "hybrid A*: stopped by its caller");
                    return Err(HybridAStarError::Stopped { expanded: stats.expanded });
                }
            }
            if stats.expanded >= c.max_expansions {
                debug!(expanded = stats.expanded, "hybrid A*: expansion limit");
                return Err(HybridAStarError::ExpansionLimit { expanded: stats.expanded });
            }
            stats.expanded += 1;
            let prev = (node.prim != u16::MAX).then(|| self.primitives[node.prim as usize]);
            let prev_dir = prev.map(|p| p.dir).unwrap_or(0);

            let near = self.heuristic.at(node.pose.x, node.pose.y) <= c.analytic_radius;
            // A shot at the first expansion and then every `analytic_every`.
            let periodic = c.analytic_every > 0 && until_shot == 0;
            until_shot = if periodic { c.analytic_every - 1 } else { until_shot.saturating_sub(1) };
            if near || periodic {
                if let Some((rs, pts, rs_cost)) =
                    self.shot(&node.pose, node.s, prev_dir, relief, words.take(), &mut stats.analytic_attempts)
                {
                    stats.analytic_length = rs.length();
                    stats.cost = node.g + rs_cost;
                    let path = self.reconstruct(lat, &nodes, idx, pts);
                    self.verify(&path, start, relief)?;
                    stats.elapsed_ms = started.elapsed().as_secs_f64() * 1e3;
                    debug!(
                        expanded = stats.expanded,
                        length = path.length(),
                        shifts = path.gear_shifts(),
                        ms = stats.elapsed_ms,
                        "hybrid A*: path found"
                    );
                    return Ok(HybridAStarResult { path, stats });
                }
            }

            for (pi, prim) in self.primitives.iter().enumerate() {
                let s = lat.step * prim.dir as f64;
                let end = arc(&node.pose, prim.curvature, s);
                let Some(ncell) = lat.cell(b, &end) else { continue };
                if closed[ncell / 64] & (1 << (ncell % 64)) != 0 {
                    continue;
                }
                let g = node.g + self.prim_cost(lat, prim, prev.as_ref());
                let other = cell_node[ncell];
                if other != NONE && nodes[other as usize].g <= g {
                    continue;
                }
                let s_end = node.s + lat.step;
                let hol = self.heuristic.at(end.x, end.y);
                let in_relief = relief.is_some_and(|r| s_end <= r.length);
                if !in_relief && !hol.is_finite() {
                    continue;
                }
                let Some(end) = self.drive(lat, &node.pose, node.s, prim, relief) else { continue };
                // Queue with the cheap holonomic part; the Reeds–Shepp part is added on the first pop.
                let (h, full_h) = if hol.is_finite() {
                    (hol, false)
                } else {
                    (reeds_shepp::shortest_length(&end, &self.goal, self.radius), true)
                };
                let Ok(new_idx) = u32::try_from(nodes.len()) else { continue };
                nodes.push(Node { pose: end, g, s: s_end, full_h, parent: idx, prim: pi as u16 });
                cell_node[ncell] = new_idx;
                open.push(Keyed(g + w * h, new_idx));
                stats.generated += 1;
            }
        }
        debug!(expanded = stats.expanded, "hybrid A*: open list exhausted");
        Err(HybridAStarError::NoPath { expanded: stats.expanded })
    }

    /// The path from the start through the nodes to `last` and then along the shot.
    fn reconstruct(&self, lat: &Lattice, nodes: &[Node], last: u32, shot: Vec<PathPoint>) -> ReferencePath {
        let mut chain = Vec::new();
        let mut i = last;
        while i != NONE {
            chain.push(i);
            i = nodes[i as usize].parent;
        }
        chain.reverse();
        let n = lat.samples;
        let mut points: Vec<PathPoint> = Vec::with_capacity(chain.len() * n + shot.len());
        // chain[0] is the start node.
        let first = nodes[chain[0] as usize].pose;
        points.push(PathPoint { x: first.x, y: first.y, yaw: first.yaw, gear: Gear::Forward });
        for w in chain.windows(2) {
            let (parent, child) = (&nodes[w[0] as usize], &nodes[w[1] as usize]);
            let prim = &self.primitives[child.prim as usize];
            let gear = if prim.dir < 0 { Gear::Reverse } else { Gear::Forward };
            let s = lat.step * prim.dir as f64;
            for k in 1..=n {
                let q = if k == n { child.pose } else { arc(&parent.pose, prim.curvature, s * k as f64 / n as f64) };
                points.push(PathPoint { x: q.x, y: q.y, yaw: q.yaw, gear });
            }
        }
        points.extend(shot.into_iter().skip(1));
        // The start point carries the gear of the first motion.
        if points.len() > 1 {
            points[0].gear = points[1].gear;
        }
        crate::classical::reeds_shepp::unwrap_headings(&mut points);
        if let Some(last) = points.last_mut() {
            last.x = self.goal.x;
            last.y = self.goal.y;
            last.yaw += wrap_angle(self.goal.yaw - last.yaw);
        }
        ReferencePath { points }
    }

    /// The final guard: a path is returned only if it starts at the start, ends at the goal, and
    /// every point is free and within one collision step of the previous one.
    fn verify(&self, path: &ReferencePath, start: &Pose, relief: Option<&Relief>) -> Result<(), HybridAStarError> {
        let bad = |m: String| Err(HybridAStarError::InvalidPath(m));
        let (Some(first), Some(last)) = (path.points.first(), path.points.last()) else {
            return bad("empty path".into());
        };
        if first.pose().distance(start) > 1e-9 || wrap_angle(first.yaw - start.yaw).abs() > 1e-9 {
            return bad(format!("starts at {:?}, not at the start {start:?}", first.pose()));
        }
        if last.pose().distance(&self.goal) > 1e-9 || wrap_angle(last.yaw - self.goal.yaw).abs() > 1e-9 {
            return bad(format!("ends at {:?}, not at the goal {:?}", last.pose(), self.goal));
        }
        let step = self.config.collision_step * (1.0 + 1e-6) + 1e-6;
        for (i, w) in path.points.windows(2).enumerate() {
            let d = (w[1].x - w[0].x).hypot(w[1].y - w[0].y);
            if d > step {
                return bad(format!("points {i} and {} are {d:.4} m apart", i + 1));
            }
        }
        let mut s = 0.0;
        for (i, p) in path.points.iter().enumerate() {
            if i > 0 {
                s += (p.x - path.points[i - 1].x).hypot(p.y - path.points[i - 1].y);
            }
            // A relaxed start is closer than the margin by definition.
            let exempt = i == 0 && relief.is_some();
            if exempt || self.ok(&p.pose(), s, relief) {
                continue;
            }
            return bad(format!("point {i} {:?} is not free", p.pose()));
        }
        Ok(())
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use std::path::Path;

    /// A scene from polygons, written as a TPCAP CSV and a scene TOML and loaded as the CLI would.
    pub(crate) fn scene_from_polygons(dir: &Path, polys: &[Vec<[f64; 2]>], goal: Pose, bounds: [f64; 4]) -> Scene {
        let mut nums: Vec<String> = vec!["0", "0", "0", "1", "1", "0"].into_iter().map(String::from).collect();
        nums.push(polys.len().to_string());
        nums.extend(polys.iter().map(|p| p.len().to_string()));
        for p in polys {
            for v in p {
                nums.push(v[0].to_string());
                nums.push(v[1].to_string());
            }
        }
        std::fs::write(dir.join("map.csv"), nums.join(",")).unwrap();
        let toml = format!(
            "name = \"test\"\nvehicle = \"f1tenth\"\n[map]\nformat = \"tpcap\"\nfile = \"map.csv\"\n\
             [goal]\nx = {}\ny = {}\nyaw = {}\n[bounds]\nx_min = {}\ny_min = {}\nx_max = {}\ny_max = {}\n",
            goal.x, goal.y, goal.yaw, bounds[0], bounds[1], bounds[2], bounds[3]
        );
        let path = dir.join("scene.toml");
        std::fs::write(&path, toml).unwrap();
        Scene::load(&path).unwrap()
    }

    fn rect(x0: f64, y0: f64, x1: f64, y1: f64) -> Vec<[f64; 2]> {
        vec![[x0, y0], [x1, y0], [x1, y1], [x0, y1]]
    }

    pub(crate) const LAB_GOAL: Pose = Pose::new(2.791950225830078, 3.3725085258483887, -0.08930157590531652);

    /// The lab scene: `scenes/ss.toml` when it exists, else built from the map CSV.
    pub(crate) fn lab_scene() -> Scene {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
        let ss = root.join("scenes/ss.toml");
        if let Ok(s) = Scene::load(&ss) {
            if s.goal.distance(&LAB_GOAL) < 1e-9 {
                return s;
            }
        }
        let map = root.join("maps/map414diffuser.csv").canonicalize().unwrap();
        let toml = format!(
            "name = \"lab\"\nvehicle = \"f1tenth\"\n[map]\nformat = \"tpcap\"\nfile = {:?}\n\
             [goal]\nx = {}\ny = {}\nyaw = {}\n",
            map.display().to_string(),
            LAB_GOAL.x,
            LAB_GOAL.y,
            LAB_GOAL.yaw
        );
        Scene::from_toml(&toml, &root.join("scenes/lab_test.toml")).unwrap()
    }

    /// Everything a returned path must satisfy, checked independently of the planner's own
    /// collision code: starts at the start, ends exactly at the goal, points at most
    /// `collision_step` apart, each step moves along the heading in its labelled gear with at most
    /// the vehicle's curvature, every point in bounds and at least the margin from the map.
    pub(crate) fn assert_valid_path(
        scene: &Scene,
        cfg: &HybridAStarConfig,
        path: &ReferencePath,
        start: &Pose,
        goal: &Pose,
    ) {
        let world = scene.static_world().unwrap();
        let v = &scene.vehicle;
        let p = &path.points;
        assert!(p.len() >= 2, "path has {} points", p.len());
        assert!(p[0].pose().distance(start) < 1e-12 && wrap_angle(p[0].yaw - start.yaw).abs() < 1e-12);
        let last = p[p.len() - 1];
        assert!(last.x == goal.x && last.y == goal.y, "ends at {:?}, goal {goal:?}", last.pose());
        assert!(wrap_angle(last.yaw - goal.yaw).abs() < 1e-12);
        let kmax = v.max_steer.tan() / v.wheelbase;
        for (i, w) in p.windows(2).enumerate() {
            let (dx, dy) = (w[1].x - w[0].x, w[1].y - w[0].y);
            let d = dx.hypot(dy);
            assert!(d <= cfg.collision_step + 1e-9, "step {i}: {d}");
            assert!((w[1].yaw - w[0].yaw).abs() <= kmax * d * 1.001 + 1e-9, "step {i}: turns too sharply");
            if d > 1e-6 {
                let along = dx * w[0].yaw.cos() + dy * w[0].yaw.sin();
                assert!(
                    (along > 0.0) == (w[1].gear == Gear::Forward),
                    "step {i}: gear {:?} but moves {along}",
                    w[1].gear
                );
                assert!(along.abs() > 0.99 * d, "step {i}: sideways motion");
            }
        }
        // A start closer than the margin relaxes it to half its clearance for `start_escape` m.
        let c0 = world.clearance(v, start, 1.0);
        let mut s = 0.0;
        for (i, q) in p.iter().enumerate() {
            if i > 0 {
                s += (q.x - p[i - 1].x).hypot(q.y - p[i - 1].y);
            }
            assert!(scene.bounds.contains(q.x, q.y), "point {i} out of bounds");
            let c = world.clearance(v, &q.pose(), 1.0);
            let need = if c0 < cfg.safety_margin && s <= cfg.start_escape { c0 / 2.0 } else { cfg.safety_margin };
            assert!(c > 0.0 && c >= need - 1e-9, "point {i} {:?}: clearance {c}", q.pose());
        }
    }

    fn has_reverse(path: &ReferencePath) -> bool {
        path.points.iter().any(|p| p.gear == Gear::Reverse)
    }

    /// A 0.6 m wide corridor along +x closed at x = 4, opening on the left into a free room.
    fn dead_end(dir: &Path, goal: Pose) -> Scene {
        let polys = vec![rect(0.0, -0.5, 4.2, -0.3), rect(0.0, 0.3, 4.2, 0.5), rect(4.0, -0.3, 4.2, 0.3)];
        scene_from_polygons(dir, &polys, goal, [-2.5, -2.0, 4.5, 2.0])
    }

    #[test]
    fn dead_end_corridor_needs_reverse() {
        let dir = tempfile::tempdir().unwrap();
        let goal = Pose::new(-1.2, 0.9, PI / 2.0);
        let scene = dead_end(dir.path(), goal);
        let cfg = HybridAStarConfig::default();
        let planner = HybridAStar::new(&scene, cfg.clone()).unwrap();
        // Facing the end wall deep inside the corridor: forwards only leads into the wall.
        let start = Pose::new(3.0, 0.0, 0.0);
        let res = planner.plan(&start).unwrap();
        assert_valid_path(&scene, &cfg, &res.path, &start, &goal);
        assert!(has_reverse(&res.path), "the car must back out of the corridor");
        // It leaves the corridor backwards: the first motion is in reverse.
        assert_eq!(res.path.points[1].gear, Gear::Reverse);
        assert!(res.stats.expanded > 0);
    }

    #[test]
    fn turning_around_in_a_narrow_room_takes_gear_shifts() {
        // A closed 4 m x 1.2 m room: too narrow for a U-turn (that needs about 2 x 0.76 m + the
        // car's width), so the car must shunt back and forth.
        let dir = tempfile::tempdir().unwrap();
        let polys = vec![
            rect(-0.2, -0.8, 4.2, -0.6),
            rect(-0.2, 0.6, 4.2, 0.8),
            rect(-0.2, -0.6, 0.0, 0.6),
            rect(4.0, -0.6, 4.2, 0.6),
        ];
        let goal = Pose::new(2.3, 0.0, PI);
        let scene = scene_from_polygons(dir.path(), &polys, goal, [-0.5, -1.0, 4.5, 1.0]);
        let cfg = HybridAStarConfig::default();
        let planner = HybridAStar::new(&scene, cfg.clone()).unwrap();
        let start = Pose::new(1.7, 0.0, 0.0);
        let res = planner.plan(&start).unwrap();
        assert_valid_path(&scene, &cfg, &res.path, &start, &goal);
        assert!(has_reverse(&res.path));
        assert!(res.path.gear_shifts() >= 2, "{} shifts", res.path.gear_shifts());
    }

    #[test]
    fn enclosed_goal_is_reported_unreachable() {
        let dir = tempfile::tempdir().unwrap();
        // A 1.6 m square box around the goal.
        let polys = vec![
            rect(1.0, 1.0, 2.8, 1.2),
            rect(1.0, 2.6, 2.8, 2.8),
            rect(1.0, 1.2, 1.2, 2.6),
            rect(2.6, 1.2, 2.8, 2.6),
        ];
        let goal = Pose::new(1.7, 1.9, 0.0);
        let scene = scene_from_polygons(dir.path(), &polys, goal, [-1.0, -1.0, 4.0, 4.0]);
        let planner = HybridAStar::new(&scene, HybridAStarConfig::default()).unwrap();
        let err = planner.plan(&Pose::new(0.0, 0.0, 0.0)).unwrap_err();
        assert!(matches!(err, HybridAStarError::NoPath { .. }), "{err}");
        // From inside the box it is reachable.
        let start = Pose::new(1.5, 1.7, 0.0);
        let res = planner.plan(&start).unwrap();
        assert_valid_path(&scene, planner.config(), &res.path, &start, &goal);
    }

    #[test]
    fn kinematically_unreachable_goal_exhausts_the_search() {
        // A closed tube 0.5 m wide: the car can only slide along it, never turn around, so a goal
        // facing the other way is reachable for a point (the Dijkstra heuristic) but not for the car.
        let dir = tempfile::tempdir().unwrap();
        let polys = vec![
            rect(-0.2, -0.45, 3.2, -0.25),
            rect(-0.2, 0.25, 3.2, 0.45),
            rect(-0.2, -0.25, 0.0, 0.25),
            rect(3.0, -0.25, 3.2, 0.25),
        ];
        let goal = Pose::new(2.0, 0.0, PI);
        let scene = scene_from_polygons(dir.path(), &polys, goal, [-0.5, -0.6, 3.5, 0.6]);
        let cfg = HybridAStarConfig::default();
        let planner = HybridAStar::new(&scene, cfg).unwrap();
        let err = planner.plan(&Pose::new(0.8, 0.0, 0.0)).unwrap_err();
        assert!(matches!(err, HybridAStarError::NoPath { expanded } if expanded > 0), "{err}");
    }

    #[test]
    fn start_and_goal_checks() {
        let dir = tempfile::tempdir().unwrap();
        let scene = dead_end(dir.path(), Pose::new(-1.2, 0.9, PI / 2.0));
        let planner = HybridAStar::new(&scene, HybridAStarConfig::default()).unwrap();
        // Rear axle on the corridor wall.
        let err = planner.plan(&Pose::new(2.0, 0.4, 0.0)).unwrap_err();
        assert!(matches!(err, HybridAStarError::StartInCollision { .. }), "{err}");
        // Overlapping the end wall with the bumper.
        let err = planner.plan(&Pose::new(4.0 - 0.449 + 0.01, 0.0, 0.0)).unwrap_err();
        assert!(matches!(err, HybridAStarError::StartInCollision { .. }), "{err}");
        // 1 cm from the end wall, inside the 3 cm margin: refused without the start escape ...
        let near = Pose::new(4.0 - 0.449 - 0.01, 0.0, 0.0);
        let strict = HybridAStarConfig { start_escape: 0.0, ..HybridAStarConfig::default() };
        let err = HybridAStar::new(&scene, strict).unwrap().plan(&near).unwrap_err();
        assert!(matches!(err, HybridAStarError::StartInCollision { .. }), "{err}");
        // ... and planned with it: the margin is relaxed only near the start.
        let res = planner.plan(&near).unwrap();
        assert_valid_path(&scene, planner.config(), &res.path, &near, &planner.goal());
        let err = planner.plan(&Pose::new(10.0, 0.0, 0.0)).unwrap_err();
        assert!(matches!(err, HybridAStarError::StartOutOfBounds { .. }), "{err}");
        let err = planner.plan(&Pose::new(f64::NAN, 0.0, 0.0)).unwrap_err();
        assert!(matches!(err, HybridAStarError::NotFinite), "{err}");
        let err = planner.for_goal(Pose::new(2.0, 0.35, 0.0)).unwrap_err();
        assert!(matches!(err, HybridAStarError::GoalInCollision { .. }), "{err}");
        let err = planner.for_goal(Pose::new(-9.0, 0.0, 0.0)).unwrap_err();
        assert!(matches!(err, HybridAStarError::GoalOutOfBounds { .. }), "{err}");
        let bad = HybridAStarConfig { step_length: 0.05, ..HybridAStarConfig::default() };
        assert!(matches!(HybridAStar::new(&scene, bad), Err(HybridAStarError::InvalidConfig(_))));
    }

    #[test]
    fn budgets_end_the_search_without_a_path() {
        let dir = tempfile::tempdir().unwrap();
        let scene = dead_end(dir.path(), Pose::new(-1.2, 0.9, PI / 2.0));
        let start = Pose::new(3.0, 0.0, 0.0);
        let cfg = HybridAStarConfig { max_expansions: 3, ..HybridAStarConfig::default() };
        let err = HybridAStar::new(&scene, cfg).unwrap().plan(&start).unwrap_err();
        assert!(matches!(err, HybridAStarError::ExpansionLimit { expanded: 3 }), "{err}");
        let cfg = HybridAStarConfig { time_limit_s: 1e-9, ..HybridAStarConfig::default() };
        let err = HybridAStar::new(&scene, cfg).unwrap().plan(&start).unwrap_err();
        assert!(matches!(err, HybridAStarError::Timeout { .. }), "{err}");
        // A caller that no longer needs the search stops it at its next check (32 expansions).
        let planner = HybridAStar::new(&scene, HybridAStarConfig::default()).unwrap();
        let asked = std::sync::atomic::AtomicUsize::new(0);
        let go_on = || asked.fetch_add(1, std::sync::atomic::Ordering::Relaxed) < 2;
        let err = planner.plan_while(&start, &go_on).unwrap_err();
        assert!(matches!(err, HybridAStarError::Stopped { expanded } if expanded <= 3 * 32 + 1), "{err}");
        assert_eq!(err.kind(), "stopped");
        // Left to go on, the same search finds its way.
        assert!(planner.plan_while(&start, &|| true).is_ok());
    }

    #[test]
    fn walls_on_the_kept_map_field_plan_as_a_map_that_holds_them() {
        let scene = lab_scene();
        let walls = vec![vec![[1.9, 1.0], [2.3, 1.0], [2.3, 1.3], [1.9, 1.3]], vec![[0.4, 0.0], [0.8, 0.0], [0.8, 0.3], [0.4, 0.3]]];
        let mut merged = scene.clone();
        merged.map.polygons.extend(walls.iter().cloned());
        for margin in [0.14, 0.03] {
            let one = MapData::new(&merged, margin).unwrap();
            // Twice: the map's field computed, then taken from the kept ones.
            for _ in 0..2 {
                let kept = MapData::with_walls(&scene, &walls, margin).unwrap();
                assert_eq!(one.field.d, kept.field.d, "margin {margin}");
                assert_eq!((one.field.nx, one.field.ny), (kept.field.nx, kept.field.ny));
            }
        }
        // Each node holds its distance to the nearest polygon (capped, as f32 rounded down), as
        // the brute force over every node and every polygon gives it, though each polygon only
        // visits the nodes near it.
        let field = MapData::with_walls(&scene, &walls, 0.03).unwrap().field;
        let polys = Polygons::new(&merged.map);
        let cap = field.d.iter().copied().fold(0.0f32, f32::max) as f64;
        for j in (0..field.ny).step_by(3) {
            for i in (0..field.nx).step_by(3) {
                let exact = polys.distance([field.x0 + i as f64 * field.res, field.y0 + j as f64 * field.res], cap);
                let stored = field.d[j * field.nx + i] as f64;
                assert!(stored <= exact && exact - stored < 1e-6, "node ({i}, {j}): {stored} against {exact}");
            }
        }
        let cfg = HybridAStarConfig { safety_margin: 0.08, ..HybridAStarConfig::default() };
        let start = Pose::new(0.5, 1.5, 0.0);
        let a = HybridAStar::new(&merged, cfg.clone()).unwrap().plan(&start).unwrap();
        let b = HybridAStar::with_walls(&scene, &walls, cfg).unwrap().plan(&start).unwrap();
        assert_eq!(a.stats.expanded, b.stats.expanded);
        assert_eq!(a.path.points.len(), b.path.points.len());
    }

    #[test]
    fn quick_collision_test_agrees_with_parry() {
        let scene = lab_scene();
        let map = MapData::new(&scene, 0.03).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let (mut free, mut blocked, mut unknown) = (0, 0, 0);
        for _ in 0..20_000 {
            let p = Pose::new(rng.random_range(-1.0..4.6), rng.random_range(-0.9..4.5), rng.random_range(-PI..PI));
            let exact = map.exact_free(&p);
            match map.quick(&p) {
                Quick::Free => {
                    free += 1;
                    assert!(exact, "{p:?} judged free but parry disagrees");
                }
                Quick::Blocked => {
                    blocked += 1;
                    assert!(!exact, "{p:?} judged blocked but parry disagrees");
                }
                Quick::Unknown => unknown += 1,
            }
        }
        // The quick test decides most poses.
        assert!(free + blocked > 4 * unknown, "free {free} blocked {blocked} unknown {unknown}");
        // Exact distances of the helper agree with parry's for a point-sized probe.
        let tiny =
            Vehicle { wheelbase: 1e-4, front_overhang: 0.0, rear_overhang: 0.0, width: 1e-4, ..Vehicle::f1tenth() };
        for _ in 0..500 {
            let (x, y) = (rng.random_range(-1.0..4.6), rng.random_range(-0.9..4.5));
            let d = map.polys.distance([x, y], 10.0);
            let c = map.world.clearance(&tiny, &Pose::new(x, y, 0.0), 10.0);
            assert!((d - c).abs() < 2e-4 || (d == 0.0 && c == 0.0), "({x}, {y}): {d} vs {c}");
        }
    }

    #[test]
    fn holonomic_heuristic_follows_the_free_space() {
        let dir = tempfile::tempdir().unwrap();
        let goal = Pose::new(-1.2, 0.9, PI / 2.0);
        let scene = dead_end(dir.path(), goal);
        let planner = HybridAStar::new(&scene, HybridAStarConfig::default()).unwrap();
        // In the open room it is close to the straight-line distance (8-connected grid: <= 8 %).
        let d = planner.holonomic_distance(-1.2, -1.0).unwrap();
        assert!((1.9 - 0.1..=1.9 * 1.09 + 0.1).contains(&d), "{d}");
        // From inside the corridor the way out is around the corridor's end at x = 0.
        let d = planner.holonomic_distance(3.0, 0.0).unwrap();
        let around = 3.0 + (1.2f64).hypot(0.9);
        assert!(d >= around - 0.15, "{d} < {around}");
        // Inside a wall there is no way.
        assert!(planner.holonomic_distance(2.0, 0.4).is_none());
    }

    #[test]
    fn lab_map_paths_from_the_bottom_corridor() {
        let scene = lab_scene();
        let cfg = HybridAStarConfig::default();
        let planner = HybridAStar::new(&scene, cfg.clone()).unwrap();
        for start in [Pose::new(0.86, 0.03, 0.0), Pose::new(3.03, -0.07, 0.0), Pose::new(2.73, 0.32, PI)] {
            let res = planner.plan(&start).unwrap_or_else(|e| panic!("from {start:?}: {e}"));
            assert_valid_path(&scene, &cfg, &res.path, &start, &LAB_GOAL);
            assert!(res.path.length() > 5.0, "{}", res.path.length());
        }
    }

    #[test]
    fn wedged_start_is_freed_on_the_refined_lattice() {
        // Crossways in the bottom corridor with about 0.1 m to spare at either end: every 0.15 m
        // primitive collides, the 7.5 cm primitives of the refined lattice wiggle out.
        let scene = lab_scene();
        let start = Pose::new(0.28014985599020514, 0.199124474450882, -1.2676801189406763);
        let cfg = HybridAStarConfig::default();
        let res = HybridAStar::new(&scene, cfg.clone()).unwrap().plan(&start).unwrap();
        assert!(res.stats.refined);
        assert_valid_path(&scene, &cfg, &res.path, &start, &LAB_GOAL);
        let strict = HybridAStarConfig { refine_below: 0, ..cfg };
        let err = HybridAStar::new(&scene, strict).unwrap().plan(&start).unwrap_err();
        assert!(matches!(err, HybridAStarError::NoPath { expanded: 1 }), "{err}");
    }

    #[test]
    fn planner_is_shared_between_threads() {
        fn assert_send_sync<T: Send + Sync>() {}
        assert_send_sync::<HybridAStar>();
        let scene = lab_scene();
        let planner = HybridAStar::new(&scene, HybridAStarConfig::default()).unwrap();
        let starts = [Pose::new(0.86, 0.03, 0.0), Pose::new(3.03, -0.07, 0.0)];
        let lengths: Vec<f64> = std::thread::scope(|s| {
            let hs: Vec<_> = starts.iter().map(|st| s.spawn(|| planner.plan(st).map(|r| r.path.length()))).collect();
            hs.into_iter().map(|h| h.join().unwrap().unwrap()).collect()
        });
        // Same answers as sequential queries (the search is deterministic).
        for (st, l) in starts.iter().zip(&lengths) {
            assert_eq!(planner.plan(st).unwrap().path.length(), *l);
        }
    }

    /// Success rate and timing over random free starts in the lab (run in release:
    /// `cargo test --release -p rstp-server --lib success_rate -- --ignored --nocapture`).
    #[test]
    #[ignore]
    fn success_rate_on_random_lab_starts() {
        let scene = lab_scene();
        let cfg = HybridAStarConfig::default();
        let planner = HybridAStar::new(&scene, cfg.clone()).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(2024);
        let b = scene.bounds;
        let mut times = Vec::new();
        let mut failures = Vec::new();
        let n = 50;
        let mut tried = 0;
        while tried < n {
            let p = Pose::new(
                rng.random_range(b.x_min..b.x_max),
                rng.random_range(b.y_min..b.y_max),
                rng.random_range(-PI..PI),
            );
            // Free starts inside the room (reachable from the goal when ignoring the heading).
            if !planner.is_free(&p) || planner.holonomic_distance(p.x, p.y).is_none() {
                continue;
            }
            tried += 1;
            let t = Instant::now();
            let r = planner.plan(&p);
            let ms = t.elapsed().as_secs_f64() * 1e3;
            match r {
                Ok(res) => {
                    assert_valid_path(&scene, &cfg, &res.path, &p, &LAB_GOAL);
                    times.push(ms);
                }
                Err(e) => failures.push(format!("{p:?}: {e} ({ms:.1} ms)")),
            }
        }
        times.sort_by(f64::total_cmp);
        let mean = times.iter().sum::<f64>() / times.len().max(1) as f64;
        println!(
            "success {}/{n}; time ms: mean {mean:.1}, median {:.1}, p90 {:.1}, max {:.1}",
            times.len(),
            times.get(times.len() / 2).copied().unwrap_or(f64::NAN),
            times.get(times.len() * 9 / 10).copied().unwrap_or(f64::NAN),
            times.last().copied().unwrap_or(f64::NAN)
        );
        for f in &failures {
            println!("failed: {f}");
        }
        assert!(times.len() * 10 >= n * 9, "success rate below 90 %");
    }
}
