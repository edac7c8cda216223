//! Scene families (`rstp-server scene random`): random box layouts on a base scene's map, to
//! measure honestly how the composed models generalise to scenes none of the shipped ones has.
//!
//! A family is a folder of scene files `NAME.toml`, each with its start set `NAME.starts.json`
//! beside it (a [`TestSet`]), and a `manifest.json` that records how it was drawn. Every draw
//! comes from the seed: the same command writes the same files.
//!
//! **Boxes.** Each scene gets `boxes` boxes (uniform in the range), 0.3–0.8 m on a side. A box
//! stands with probability `standing`; the others move at 0.1–0.6 m/s along one straight segment
//! with a start and an end time, and stand at its end. Boxes are placed relative to the routes to
//! the goal — Hybrid A* routes from a pool of starts drawn uniformly over the navigable area, so
//! the boxes cover the whole map — in one of these relations ([`BoxKind`]):
//!
//! * `parked`: a standing box on or beside a route;
//! * `crossing`: a box that crosses a route about when a car on it passes there;
//! * `head-on`: a box that drives along a route against its direction, towards the car;
//! * `same-way`: a box that drives ahead of the car along a route, slower than the car;
//! * `roaming`: a box anywhere in the navigable area, heading anywhere.
//!
//! A moving box is never driven into a wall: its segment ends where the box would touch the map.
//! No box overlaps another at the start or at rest, and no box comes to rest on the goal.
//!
//! **Starts.** A scene's start set holds starts of the pool that start clear of every box and
//! whose route to the goal conflicts with a box (the rule of D_C:
//! [`crate::data::test_sets::route_conflicts`]). Some of them are physically hopeless, and the
//! set flags them (`hopeless`) so that the evaluation reports them apart:
//!
//! * a box reaches the car standing at the start within [`HOPELESS_REACH_S`];
//! * the boxes at rest (the standing ones and the movers at their ends) cut every route to the
//!   goal (Hybrid A* with the resting boxes as walls finds none; conservative: a car may slip past
//!   a mover before it comes to rest).

use crate::classical::hybrid_astar::{HybridAStar, HybridAStarConfig};
use crate::classical::reference_path::PathPoint;
use crate::data::navigable::Navigable;
use crate::data::test_sets::{route_conflicts, ConflictSettings, TestSet};
use rand::seq::{IndexedRandom, SliceRandom};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use rstp_proto::geometry::{box_corners, Obstacles, StaticWorld};
use rstp_proto::map::StaticMap;
use rstp_proto::{MovingBox, Pose, Scene};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// A box reaching the standing car this soon (s) makes its start hopeless.
pub const HOPELESS_REACH_S: f64 = 1.0;

/// Format tag of a family's manifest.
pub const MANIFEST_FORMAT: &str = "rstp-scene-family/1";

/// How a box relates to the routes to the goal (module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum BoxKind {
    Parked,
    Crossing,
    HeadOn,
    SameWay,
    Roaming,
}

impl BoxKind {
    pub fn name(self) -> &'static str {
        match self {
            BoxKind::Parked => "parked",
            BoxKind::Crossing => "crossing",
            BoxKind::HeadOn => "head-on",
            BoxKind::SameWay => "same-way",
            BoxKind::Roaming => "roaming",
        }
    }
}

/// Why a family could not be drawn.
#[derive(Debug, thiserror::Error)]
pub enum FamilyError {
    #[error("{0}")]
    Settings(String),
    #[error("base scene: {0}")]
    Scene(String),
    #[error("only {got} of the {pool} pool starts have a route to the goal: the base scene's map leaves too little room")]
    FewRoutes { got: usize, pool: usize },
    #[error("scene {index}: no layout in {tries} draws gave {want} fair starts whose routes meet a box (try fewer --starts or more --pool)")]
    NoLayout { index: usize, tries: usize, want: usize },
    #[error("{path}: {why}")]
    Io { path: String, why: String },
}

/// Settings of a family draw.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct FamilySettings {
    /// Scenes to draw.
    pub count: usize,
    pub seed: u64,
    /// Boxes per scene, inclusive range.
    pub boxes: [usize; 2],
    /// Probability that a box stands.
    pub standing: f64,
    /// Fair (not hopeless) starts per scene.
    pub starts: usize,
    /// Starts drawn over the navigable area whose routes place the boxes and make the start sets.
    pub pool: usize,
    /// Box side (m), range of length and width.
    pub side: [f64; 2],
    /// Moving boxes' speed (m/s), range.
    pub speed: [f64; 2],
    /// Footprint clearance (m) of the pool starts from the map.
    pub start_margin: f64,
    /// Footprint clearance (m) of the car at the goal from every box at rest.
    pub goal_margin: f64,
    /// The route-conflict rule of the start sets (D_C's).
    pub conflict: ConflictSettings,
}

impl FamilySettings {
    pub fn new(count: usize, seed: u64) -> Self {
        Self {
            count,
            seed,
            boxes: [1, 3],
            standing: 0.3,
            starts: 15,
            pool: 300,
            side: [0.3, 0.8],
            speed: [0.1, 0.6],
            start_margin: 0.05,
            goal_margin: 0.3,
            conflict: ConflictSettings::default(),
        }
    }

    pub fn check(&self) -> Result<(), FamilyError> {
        let bad = |m: String| Err(FamilyError::Settings(m));
        if self.count == 0 {
            return bad("--count must be at least 1".into());
        }
        if self.boxes[0] == 0 || self.boxes[0] > self.boxes[1] || self.boxes[1] > 8 {
            return bad(format!("--boxes {}..{}: need 1 <= MIN <= MAX <= 8", self.boxes[0], self.boxes[1]));
        }
        if !(0.0..=1.0).contains(&self.standing) {
            return bad(format!("--standing {} is not a probability in [0, 1]", self.standing));
        }
        if self.starts == 0 || self.pool < self.starts {
            return bad(format!("--starts {} must be at least 1 and at most --pool {}", self.starts, self.pool));
        }
        for (what, r) in [("side", self.side), ("speed", self.speed)] {
            if !(r[0].is_finite() && r[1].is_finite() && r[0] > 0.0 && r[0] <= r[1]) {
                return bad(format!("{what} range {:?} must be positive and ordered", r));
            }
        }
        Ok(())
    }
}

/// Parse `MIN..MAX` (or one number N, meaning N..N).
pub fn parse_range(s: &str) -> Result<[usize; 2], String> {
    let parse = |t: &str| t.trim().parse::<usize>().map_err(|_| format!("{s:?} is not MIN..MAX (whole numbers, e.g. 1..3)"));
    match s.split_once("..") {
        Some((a, b)) => Ok([parse(a)?, parse(b.trim_start_matches('='))?]),
        None => {
            let n = parse(s)?;
            Ok([n, n])
        }
    }
}

/// A route of the pool: a start and its Hybrid A* path to the goal in the base scene.
#[derive(Debug, Clone)]
pub struct Route {
    pub start: Pose,
    pub points: Vec<PathPoint>,
    /// Arc length (m) at every point.
    pub arcs: Vec<f64>,
}

impl Route {
    fn new(start: Pose, points: Vec<PathPoint>) -> Self {
        let arcs = crate::data::test_sets::arc_lengths(&points);
        Self { start, points, arcs }
    }
    fn length(&self) -> f64 {
        self.arcs.last().copied().unwrap_or(0.0)
    }
    /// Point index at arc length `s`, and the unit direction of travel there.
    fn at(&self, s: f64) -> (usize, [f64; 2]) {
        let k = self.arcs.partition_point(|&a| a < s).min(self.points.len() - 1);
        let (a, b) = (self.points[k.saturating_sub(1)], self.points[(k + 1).min(self.points.len() - 1)]);
        let (dx, dy) = (b.x - a.x, b.y - a.y);
        let n = dx.hypot(dy);
        if n > 1e-9 {
            (k, [dx / n, dy / n])
        } else {
            let yaw = self.points[k].yaw;
            (k, [yaw.cos(), yaw.sin()])
        }
    }
}

/// One scene of a family and what the manifest says about it.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct FamilyScene {
    pub name: String,
    pub file: String,
    pub starts_file: String,
    pub kinds: Vec<BoxKind>,
    pub boxes: Vec<MovingBox>,
    pub fair: usize,
    pub hopeless: usize,
    /// Layouts drawn before this one gave enough fair starts.
    pub draws: usize,
}

/// `manifest.json` of a family.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct FamilyManifest {
    pub format: String,
    pub base: String,
    pub map_sha256: String,
    pub settings: FamilySettings,
    /// Pool starts with a route to the goal.
    pub routes: usize,
    pub scenes: Vec<FamilyScene>,
    pub command: String,
}

/// A drawn scene: its boxes and start set.
#[derive(Debug, Clone)]
pub struct Drawn {
    pub boxes: Vec<MovingBox>,
    pub kinds: Vec<BoxKind>,
    pub starts: Vec<Pose>,
    pub conflicts: Vec<Vec<String>>,
    pub hopeless: Vec<Option<String>>,
    pub draws: usize,
}

impl Drawn {
    pub fn fair(&self) -> usize {
        self.hopeless.iter().filter(|h| h.is_none()).count()
    }
}

/// The pool of routes: `settings.pool` starts uniform over the navigable area and their Hybrid A*
/// routes (no wall-clock limit, so the pool does not depend on the machine's speed).
pub fn route_pool(base: &Scene, settings: &FamilySettings) -> Result<Vec<Route>, FamilyError> {
    let nav = Navigable::new(base, 0.05, settings.start_margin).map_err(|e| FamilyError::Scene(e.to_string()))?;
    let mut rng = ChaCha8Rng::seed_from_u64(settings.seed);
    let starts = (0..settings.pool).map(|_| nav.sample(&mut rng)).collect::<Result<Vec<_>, _>>().map_err(|e| FamilyError::Scene(e.to_string()))?;
    let planner = HybridAStar::new(base, static_search()).map_err(|e| FamilyError::Scene(e.to_string()))?;
    let routes: Vec<Route> = starts
        .par_iter()
        .filter_map(|s| planner.plan(s).ok().filter(|r| r.path.points.len() >= 2).map(|r| Route::new(*s, r.path.points)))
        .collect();
    if routes.len() < settings.starts.max(10) {
        return Err(FamilyError::FewRoutes { got: routes.len(), pool: settings.pool });
    }
    Ok(routes)
}

fn static_search() -> HybridAStarConfig {
    HybridAStarConfig { time_limit_s: 0.0, ..HybridAStarConfig::default() }
}

/// The seed of scene `index` of a family drawn with `seed` (scenes do not depend on the count).
fn scene_seed(seed: u64, index: usize) -> u64 {
    seed.wrapping_mul(0x9E37_79B9_7F4A_7C15).wrapping_add(index as u64).wrapping_add(1)
}

/// Layouts tried per scene before giving up.
pub const LAYOUT_TRIES: usize = 60;

/// Draw scene `index` of the family: boxes, then the start set; redrawn until it has
/// `settings.starts` fair starts and at most as many hopeless ones.
pub fn draw_scene(base: &Scene, world: &StaticWorld, nav: &Navigable, routes: &[Route], settings: &FamilySettings, index: usize) -> Result<Drawn, FamilyError> {
    let mut rng = ChaCha8Rng::seed_from_u64(scene_seed(settings.seed, index));
    for draw in 0..LAYOUT_TRIES {
        let n = rng.random_range(settings.boxes[0]..=settings.boxes[1]);
        let mut boxes = Vec::with_capacity(n);
        let mut kinds = Vec::with_capacity(n);
        for _ in 0..n {
            for _ in 0..200 {
                if let Some((b, k)) = draw_box(&mut rng, base, world, nav, routes, settings, &boxes) {
                    boxes.push(b);
                    kinds.push(k);
                    break;
                }
            }
        }
        if boxes.len() < n {
            continue;
        }
        if let Some(mut drawn) = choose_starts(&mut rng, base, world, routes, settings, &boxes) {
            drawn.kinds = kinds;
            drawn.draws = draw + 1;
            return Ok(drawn);
        }
    }
    Err(FamilyError::NoLayout { index, tries: LAYOUT_TRIES, want: settings.starts })
}

fn uniform(rng: &mut ChaCha8Rng, r: [f64; 2]) -> f64 {
    if r[1] > r[0] {
        rng.random_range(r[0]..=r[1])
    } else {
        r[0]
    }
}

fn rotate(d: [f64; 2], a: f64) -> [f64; 2] {
    let (s, c) = a.sin_cos();
    [c * d[0] - s * d[1], s * d[0] + c * d[1]]
}

/// Clearance (m) from the map that every pose of a box keeps.
const BOX_MAP_MARGIN: f64 = 0.02;
/// Spacing (m) of the poses checked along a moving box's segment.
const SWEEP_STEP: f64 = 0.05;

/// How far (m, up to `want`) a box can drive from `p` along `d` before it would touch the map.
fn free_run(world: &StaticWorld, p: [f64; 2], d: [f64; 2], yaw: f64, length: f64, width: f64, want: f64) -> f64 {
    let mut run = 0.0;
    while run + SWEEP_STEP <= want {
        let s = run + SWEEP_STEP;
        let c = Pose::new(p[0] + d[0] * s, p[1] + d[1] * s, yaw);
        if world.box_clearance(&c, length, width, BOX_MAP_MARGIN + 1e-3) <= BOX_MAP_MARGIN {
            break;
        }
        run = s;
    }
    run
}

/// One box in a relation to a random route, or None when this draw does not fit the map, the
/// goal or the boxes already placed.
fn draw_box(
    rng: &mut ChaCha8Rng,
    base: &Scene,
    world: &StaticWorld,
    nav: &Navigable,
    routes: &[Route],
    s: &FamilySettings,
    placed: &[MovingBox],
) -> Option<(MovingBox, BoxKind)> {
    let standing = rng.random_bool(s.standing);
    let kind = if standing {
        BoxKind::Parked
    } else {
        *[BoxKind::Crossing, BoxKind::Crossing, BoxKind::Crossing, BoxKind::HeadOn, BoxKind::HeadOn, BoxKind::SameWay, BoxKind::SameWay, BoxKind::Roaming]
            .choose(rng)?
    };
    let (length, width) = (uniform(rng, s.side), uniform(rng, s.side));
    let speed = uniform(rng, s.speed);
    let route = routes.choose(rng)?;
    let len = route.length();
    if len < 1.0 {
        return None;
    }
    let arc = rng.random_range(0.4..len - 0.4);
    let (k, u) = route.at(arc);
    let p = [route.points[k].x, route.points[k].y];
    let n = [-u[1], u[0]];
    let t_pass = arc / s.conflict.nominal_speed;
    // (point on the route the box passes, direction, time there, wanted run before and after it)
    let (p, d, t_hit, before_want, after_want) = match kind {
        BoxKind::Parked => {
            let lateral = rng.random_range(-0.3..=0.3);
            let c = [p[0] + n[0] * lateral, p[1] + n[1] * lateral];
            let yaw = u[1].atan2(u[0]) + if rng.random_bool(0.3) { std::f64::consts::FRAC_PI_2 } else { 0.0 } + rng.random_range(-0.4..=0.4);
            let b = rounded(MovingBox { length, width, x: c[0], y: c[1], yaw, speed: 0.0, t_start: 0.0, t_end: 0.0 });
            return box_fits(base, world, placed, &b, s).then_some((b, kind));
        }
        BoxKind::Crossing => {
            let side = if rng.random_bool(0.5) { 1.0 } else { -1.0 };
            let d = rotate([n[0] * side, n[1] * side], rng.random_range(-0.35..=0.35));
            (p, d, (t_pass + rng.random_range(-1.0..=1.0)).max(0.3), f64::INFINITY, rng.random_range(0.6..=2.0))
        }
        BoxKind::HeadOn => {
            let d = rotate([-u[0], -u[1]], rng.random_range(-0.15..=0.15));
            (p, d, (t_pass + rng.random_range(-1.0..=1.0)).max(0.3), f64::INFINITY, rng.random_range(0.6..=2.0))
        }
        BoxKind::SameWay => (p, u, rng.random_range(0.0..=1.0), 0.0, rng.random_range(1.0..=3.0)),
        BoxKind::Roaming => {
            let q = nav.sample(rng).ok()?;
            let a = rng.random_range(-std::f64::consts::PI..std::f64::consts::PI);
            ([q.x, q.y], [a.cos(), a.sin()], rng.random_range(0.0..=2.0), 0.0, rng.random_range(1.0..=4.0))
        }
    };
    let yaw = d[1].atan2(d[0]);
    if world.box_clearance(&Pose::new(p[0], p[1], yaw), length, width, BOX_MAP_MARGIN + 1e-3) <= BOX_MAP_MARGIN {
        return None;
    }
    // The run before the meeting point: as long as the meeting time asks (from t = 0), cut where
    // the box would start inside the map.
    let before_want = before_want.min(speed * t_hit);
    let before = free_run(world, p, [-d[0], -d[1]], yaw, length, width, before_want);
    let after = free_run(world, p, d, yaw, length, width, after_want);
    if before + after < 0.4 {
        return None;
    }
    let c0 = [p[0] - d[0] * before, p[1] - d[1] * before];
    let t_start = (t_hit - before / speed).max(0.0);
    let t_end = t_start + (before + after) / speed;
    let b = rounded(MovingBox { length, width, x: c0[0], y: c0[1], yaw, speed, t_start, t_end });
    if b.speed <= 0.0 {
        return None;
    }
    box_fits(base, world, placed, &b, s).then_some((b, kind))
}

/// The box with its numbers rounded for the scene file (mm, mrad, cm/s, 10 ms); the checks run on
/// the rounded box.
fn rounded(b: MovingBox) -> MovingBox {
    // Through the decimal text, so that the file holds 0.35, not 0.35000000000000003.
    let r = |v: f64, q: f64| format!("{:.*}", (-q.log10()).round() as usize, (v / q).round() * q).parse().unwrap_or(v);
    MovingBox {
        length: r(b.length, 0.01),
        width: r(b.width, 0.01),
        x: r(b.x, 0.001),
        y: r(b.y, 0.001),
        yaw: r(rstp_proto::pose::wrap_angle(b.yaw), 0.001),
        speed: r(b.speed, 0.01),
        t_start: r(b.t_start, 0.01),
        t_end: r(b.t_end, 0.01),
    }
}

/// The box at rest keeps the goal free, and it neither starts nor rests on a box already placed.
fn box_fits(base: &Scene, world: &StaticWorld, placed: &[MovingBox], b: &MovingBox, s: &FamilySettings) -> bool {
    let rest = b.pose_at(b.t_end);
    let start = b.pose_at(0.0);
    let travel = b.speed * (b.t_end - b.t_start);
    let steps = (travel / SWEEP_STEP).ceil() as usize;
    for k in 0..=steps {
        let t = if steps == 0 { b.t_start } else { b.t_start + (b.t_end - b.t_start) * k as f64 / steps as f64 };
        if world.box_clearance(&b.pose_at(t), b.length, b.width, 1e-3) <= 0.0 {
            return false;
        }
    }
    if rstp_proto::geometry::footprint_box_clearance(&base.vehicle, &base.goal, &rest, b.length, b.width) < s.goal_margin {
        return false;
    }
    if placed.is_empty() {
        return true;
    }
    let others = |t_of: &dyn Fn(&MovingBox) -> f64| -> Option<StaticWorld> {
        let polygons = placed.iter().map(|o| box_corners(&o.pose_at(t_of(o)), o.length, o.width).to_vec()).collect();
        StaticWorld::new(&StaticMap { polygons }).ok()
    };
    let (Some(at_start), Some(at_rest)) = (others(&|_| 0.0), others(&|o| o.t_end)) else { return false };
    at_start.box_clearance(&start, b.length, b.width, 0.06) > 0.05 && at_rest.box_clearance(&rest, b.length, b.width, 0.06) > 0.05
}

/// The base scene with `boxes` as its obstacles.
pub fn with_boxes(base: &Scene, boxes: &[MovingBox]) -> Scene {
    Scene { obstacles: boxes.to_vec(), ..base.clone() }
}

/// The base scene's map with every box at rest added as a wall (for the blocked-route check).
fn resting_walls(base: &Scene, boxes: &[MovingBox]) -> Scene {
    let mut scene = with_boxes(base, &[]);
    scene.map.polygons.extend(boxes.iter().map(|b| box_corners(&b.pose_at(b.t_end), b.length, b.width).to_vec()));
    scene
}

/// Why a start of a scene with `boxes` is hopeless (module docs), or None; `rest` searches the base map
/// with the boxes at rest as walls.
pub fn hopeless(obstacles: &Obstacles<'_>, scene: &Scene, rest: &HybridAStar, start: &Pose) -> Option<String> {
    if let Some(t) = crate::pipeline::escape::standing_threat(obstacles, &scene.vehicle, start, 0.0, 0.0) {
        if t <= HOPELESS_REACH_S {
            return Some(format!("a box reaches the car standing at the start after {t:.1} s"));
        }
    }
    rest.plan(start).is_err().then(|| "the boxes at rest cut every route to the goal".into())
}

/// The start set of a layout: pool starts clear of the boxes whose routes meet one, in a seeded
/// order, until `settings.starts` fair ones; None when there are not enough, or when more than
/// half of those looked at are hopeless.
fn choose_starts(rng: &mut ChaCha8Rng, base: &Scene, world: &StaticWorld, routes: &[Route], s: &FamilySettings, boxes: &[MovingBox]) -> Option<Drawn> {
    let scene = with_boxes(base, boxes);
    let obstacles = Obstacles::new(world, boxes);
    let vehicle = &base.vehicle;
    let mut order: Vec<(&Route, Vec<usize>)> = routes
        .iter()
        .filter(|r| obstacles.box_clearance(vehicle, &r.start, 0.0, s.start_margin + 1e-3) >= s.start_margin)
        .filter_map(|r| {
            let hits = route_conflicts(&r.points, &r.arcs, &scene, &s.conflict);
            (!hits.is_empty()).then_some((r, hits))
        })
        .collect();
    if order.len() < s.starts {
        return None;
    }
    order.shuffle(rng);
    let rest = HybridAStar::new(&resting_walls(base, boxes), static_search()).ok()?;
    let mut out = Drawn { boxes: boxes.to_vec(), kinds: vec![], starts: vec![], conflicts: vec![], hopeless: vec![], draws: 0 };
    for (r, hits) in order {
        let why = hopeless(&obstacles, &scene, &rest, &r.start);
        out.starts.push(r.start);
        out.conflicts.push(hits.iter().map(|i| format!("box {i}")).collect());
        out.hopeless.push(why);
        let fair = out.fair();
        if out.starts.len() - fair > s.starts.div_ceil(2).max(fair) {
            return None;
        }
        if fair == s.starts {
            return Some(out);
        }
    }
    None
}

/// Draw the whole family (scenes in parallel; each from its own seed).
pub fn draw_family(base: &Scene, settings: &FamilySettings) -> Result<(Vec<Route>, Vec<Drawn>), FamilyError> {
    settings.check()?;
    let world = base.static_world().map_err(|e| FamilyError::Scene(e.to_string()))?;
    let nav = Navigable::new(base, 0.05, settings.start_margin).map_err(|e| FamilyError::Scene(e.to_string()))?;
    let routes = route_pool(base, settings)?;
    tracing::info!(routes = routes.len(), pool = settings.pool, "route pool");
    let drawn = (0..settings.count)
        .into_par_iter()
        .map(|i| draw_scene(base, &world, &nav, &routes, settings, i))
        .collect::<Result<Vec<_>, _>>()?;
    Ok((routes, drawn))
}

/// `target` relative to the folder `from` (both made absolute first).
pub fn relative_path(target: &Path, from: &Path) -> PathBuf {
    let abs = |p: &Path| std::fs::canonicalize(p).unwrap_or_else(|_| p.to_path_buf());
    let (t, f) = (abs(target), abs(from));
    let (tc, fc): (Vec<_>, Vec<_>) = (t.components().collect(), f.components().collect());
    let common = tc.iter().zip(&fc).take_while(|(a, b)| a == b).count();
    let mut out = PathBuf::new();
    for _ in common..fc.len() {
        out.push("..");
    }
    for c in &tc[common..] {
        out.push(c);
    }
    out
}

#[derive(Serialize)]
struct MapOut {
    format: &'static str,
    file: String,
}

#[derive(Serialize)]
struct SceneOut<'a> {
    name: &'a str,
    description: String,
    vehicle: &'a str,
    map: MapOut,
    bounds: rstp_proto::scene::Bounds,
    goal: Pose,
    start: Pose,
    obstacles: &'a [MovingBox],
}

/// The TOML text of a family scene (the base scene's map, bounds, vehicle and goal; `start` as its
/// demo start).
pub fn scene_toml(base: &Scene, name: &str, dir: &Path, drawn: &Drawn, start: Pose) -> Result<String, FamilyError> {
    let ext = base.map_path.extension().and_then(|e| e.to_str()).unwrap_or("").to_ascii_lowercase();
    let format = if ext == "yaml" || ext == "yml" { "ros" } else { "tpcap" };
    if rstp_proto::Vehicle::by_name(&base.vehicle.name).as_ref() != Some(&base.vehicle) {
        return Err(FamilyError::Scene(format!("vehicle {:?} is not a known vehicle: family scenes name it", base.vehicle.name)));
    }
    let kinds: Vec<&str> = drawn.kinds.iter().map(|k| k.name()).collect();
    let out = SceneOut {
        name,
        description: format!(
            "Random box layout on the map of {}: {} box(es) ({}); drawn by `rstp-server scene random`.",
            base.name,
            drawn.boxes.len(),
            kinds.join(", ")
        ),
        vehicle: &base.vehicle.name,
        map: MapOut { format, file: relative_path(&base.map_path, dir).to_string_lossy().into_owned() },
        bounds: base.bounds,
        goal: base.goal,
        start,
        obstacles: &drawn.boxes,
    };
    toml::to_string(&out).map_err(|e| FamilyError::Scene(e.to_string()))
}

/// A picture of a family scene: the boxes where they start and at rest, the fair starts (green) and
/// the hopeless ones (red).
pub fn picture(scene: &Scene, name: &str, d: &Drawn) -> rstp_proto::picture::Picture {
    let mut pic = rstp_proto::picture::Picture::new(scene);
    let rest = d.boxes.iter().map(|b| b.t_end).fold(0.0, f64::max);
    if rest > 0.0 {
        pic.obstacle_ghosts(&[rest]);
    }
    let pick = |fair: bool| -> Vec<Pose> { d.starts.iter().zip(&d.hopeless).filter(|(_, h)| h.is_none() == fair).map(|(p, _)| *p).collect() };
    let (fair, bad) = (pick(true), pick(false));
    pic.footprints(&fair, 1, "#1a9850");
    pic.footprints(&bad, 1, "#d73027");
    let kinds: Vec<&str> = d.kinds.iter().map(|k| k.name()).collect();
    pic.title(&format!("{name}: {} ({} fair starts green, {} hopeless red)", kinds.join(", "), fair.len(), bad.len()));
    pic
}

/// Write a drawn family to `dir` (scene files, start sets, manifest); every scene file is loaded
/// back and checked.
pub fn write_family(base: &Scene, settings: &FamilySettings, routes: usize, drawn: &[Drawn], dir: &Path, prefix: &str, command: &str) -> Result<FamilyManifest, FamilyError> {
    let io = |p: &Path, e: &dyn std::fmt::Display| FamilyError::Io { path: p.display().to_string(), why: e.to_string() };
    std::fs::create_dir_all(dir).map_err(|e| io(dir, &e))?;
    let mut scenes = Vec::with_capacity(drawn.len());
    for (i, d) in drawn.iter().enumerate() {
        let name = format!("{prefix}_{i:03}");
        let first_fair = d.hopeless.iter().position(|h| h.is_none()).map(|k| d.starts[k]).unwrap_or(d.starts[0]);
        let toml_path = dir.join(format!("{name}.toml"));
        let text = scene_toml(base, &name, dir, d, first_fair)?;
        std::fs::write(&toml_path, text).map_err(|e| io(&toml_path, &e))?;
        Scene::load(&toml_path).map_err(|e| io(&toml_path, &e))?;
        let set = TestSet {
            format: "rstp-starts/1".into(),
            name: format!("{name} starts"),
            description: format!(
                "{} starts of a pool of {} uniform over the navigable area (seed {}) whose Hybrid A* routes at {} m/s pass within {} m of a box of {name} within ±{} s, starting at least {} m clear of every box; {} flagged hopeless",
                d.starts.len(),
                settings.pool,
                settings.seed,
                settings.conflict.nominal_speed,
                settings.conflict.conflict_distance,
                settings.conflict.time_window,
                settings.start_margin,
                d.starts.len() - d.fair()
            ),
            scene: name.clone(),
            goal: base.goal,
            seed: settings.seed,
            poses: d.starts.clone(),
            conflicts: d.conflicts.clone(),
            hopeless: d.hopeless.clone(),
        };
        let starts_path = dir.join(format!("{name}.starts.json"));
        set.save(&starts_path).map_err(|e| io(&starts_path, &e))?;
        let svg_path = dir.join(format!("{name}.svg"));
        picture(&with_boxes(base, &d.boxes), &name, d).save(&svg_path).map_err(|e| io(&svg_path, &e))?;
        scenes.push(FamilyScene {
            name: name.clone(),
            file: format!("{name}.toml"),
            starts_file: format!("{name}.starts.json"),
            kinds: d.kinds.clone(),
            boxes: d.boxes.clone(),
            fair: d.fair(),
            hopeless: d.starts.len() - d.fair(),
            draws: d.draws,
        });
    }
    let manifest = FamilyManifest {
        format: MANIFEST_FORMAT.into(),
        base: relative_path(&base.path, dir).to_string_lossy().into_owned(),
        map_sha256: base.map_sha256.clone(),
        settings: settings.clone(),
        routes,
        scenes,
        command: command.into(),
    };
    let path = dir.join("manifest.json");
    let text = serde_json::to_string_pretty(&manifest).map_err(|e| io(&path, &e))?;
    std::fs::write(&path, text + "\n").map_err(|e| io(&path, &e))?;
    Ok(manifest)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn base() -> Scene {
        Scene::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenes/ss.toml")).unwrap()
    }

    #[test]
    fn ranges_parse_and_bad_ones_say_what_they_want() {
        assert_eq!(parse_range("1..3").unwrap(), [1, 3]);
        assert_eq!(parse_range("2..=2").unwrap(), [2, 2]);
        assert_eq!(parse_range("2").unwrap(), [2, 2]);
        assert!(parse_range("a..3").unwrap_err().contains("MIN..MAX"));
        let mut s = FamilySettings::new(3, 0);
        s.boxes = [3, 1];
        assert!(s.check().unwrap_err().to_string().contains("--boxes"));
        s.boxes = [1, 2];
        s.standing = 1.5;
        assert!(s.check().unwrap_err().to_string().contains("--standing"));
    }

    #[test]
    fn relative_paths_climb_out_of_the_family_folder() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
        let rel = relative_path(&root.join("maps/map414diffuser.csv"), &root.join("scenes"));
        assert_eq!(rel, PathBuf::from("../maps/map414diffuser.csv"));
    }

    /// A small family: every box keeps off the walls over its whole motion and off the goal at rest,
    /// every fair start is clear of the boxes with a route that meets one, the hopeless flags hold,
    /// and the files load back; the same seed draws the same family.
    #[test]
    fn a_family_is_valid_and_reproducible() {
        let base = base();
        let mut s = FamilySettings::new(3, 7);
        s.pool = 60;
        s.starts = 4;
        let (routes, drawn) = draw_family(&base, &s).unwrap();
        let world = base.static_world().unwrap();
        for d in &drawn {
            assert!(!d.boxes.is_empty() && d.boxes.len() <= 3);
            assert_eq!(d.fair(), 4);
            for b in &d.boxes {
                assert!((0.3..=0.8).contains(&b.length) && (0.3..=0.8).contains(&b.width));
                assert!(b.speed == 0.0 || (0.1..=0.6).contains(&b.speed));
                let steps = ((b.t_end - b.t_start) / 0.05).ceil() as usize;
                for k in 0..=steps {
                    let t = b.t_start + k as f64 * 0.05;
                    assert!(world.box_clearance(&b.pose_at(t), b.length, b.width, 0.1) > 0.0, "box drives into a wall at t {t}");
                }
                let rest = b.pose_at(b.t_end);
                assert!(rstp_proto::geometry::footprint_box_clearance(&base.vehicle, &base.goal, &rest, b.length, b.width) >= s.goal_margin);
            }
            let scene = with_boxes(&base, &d.boxes);
            let obstacles = Obstacles::new(&world, &d.boxes);
            for (p, h) in d.starts.iter().zip(&d.hopeless) {
                assert!(obstacles.box_clearance(&base.vehicle, p, 0.0, 1.0) >= s.start_margin);
                if h.is_none() {
                    let reach = crate::pipeline::escape::standing_threat(&obstacles, &scene.vehicle, p, 0.0, 0.0);
                    assert!(reach.is_none_or(|t| t > HOPELESS_REACH_S));
                }
            }
        }
        let (_, again) = draw_family(&base, &s).unwrap();
        assert_eq!(drawn.iter().map(|d| d.boxes.clone()).collect::<Vec<_>>(), again.iter().map(|d| d.boxes.clone()).collect::<Vec<_>>());
        let dir = std::env::temp_dir().join(format!("rstp-family-test-{}", std::process::id()));
        let m = write_family(&base, &s, routes.len(), &drawn, &dir, "t", "test").unwrap();
        assert_eq!(m.scenes.len(), 3);
        for sc in &m.scenes {
            let scene = Scene::load(&dir.join(&sc.file)).unwrap();
            assert_eq!(scene.obstacles, sc.boxes);
            let set = TestSet::load(&dir.join(&sc.starts_file)).unwrap();
            assert_eq!(set.hopeless.len(), set.poses.len());
        }
        std::fs::remove_dir_all(&dir).ok();
    }
}
