//! Collision geometry on `parry2d` (f64): the vehicle footprint against the static map polygons and
//! against moving boxes at a time `t`.
//!
//! * `clearance` is the minimum distance between the footprint and the obstacles, `0` when they touch
//!   or overlap, capped at a caller-given `cap` (distances beyond the cap are not needed by anyone and
//!   the cap lets a bounding-box cull skip far obstacles).
//! * Before parry measures a map piece, two culls skip the pieces that cannot matter: the distance
//!   to the piece's bounding box, then a separating axis (the widest gap between the projections of
//!   the footprint and the piece on the piece's edge normals and the footprint's axes, an exact lower
//!   bound of their distance; a piece is skipped only 1e-6 m beyond the distance of interest). The
//!   results are parry's on every piece, bit for bit (tested on the lab map); in the repair's contact
//!   queries about four in five pieces that pass the first cull lie beyond reach.
//! * [`Obstacles::boxes_at`] freezes the moving boxes at one time and [`Footprint::place`] places the
//!   footprint once, for the many tests of one time law ([`BoxesAt::clearance`] equals
//!   [`Obstacles::box_clearance`]).
//! * The batch form evaluates `B` trajectories x `L` poses x all obstacles, as the safety filter needs.
//!
//! Non-convex polygons are split into triangles (ear clipping) so every shape is convex for parry.

use crate::map::{is_convex, signed_area, StaticMap};
use crate::pose::Pose;
use crate::scene::MovingBox;
use crate::vehicle::Vehicle;
use parry2d_f64::math::{Pose as Iso, Vector};
use parry2d_f64::query::{self, PointQuery};
use parry2d_f64::shape::{ConvexPolygon, Cuboid};

/// Why a map could not be turned into collision shapes.
#[derive(Debug, thiserror::Error)]
pub enum GeometryError {
    #[error("polygon {0} cannot be made into convex pieces (degenerate or self-intersecting)")]
    Degenerate(usize),
}

/// An axis-aligned box `[x_min, y_min, x_max, y_max]`.
pub type Aabb = [f64; 4];

fn aabb_of(points: &[[f64; 2]]) -> Aabb {
    let mut a = [f64::INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY];
    for p in points {
        a = [a[0].min(p[0]), a[1].min(p[1]), a[2].max(p[0]), a[3].max(p[1])];
    }
    a
}

/// Distance from a point to an AABB (0 inside).
fn point_aabb_distance(x: f64, y: f64, a: &Aabb) -> f64 {
    let dx = (a[0] - x).max(0.0).max(x - a[2]);
    let dy = (a[1] - y).max(0.0).max(y - a[3]);
    // Not `hypot`: glibc's is overflow-safe and several times slower, and this culling test runs
    // for every map piece at every pose the repair, the guidance and the filter look at (metres,
    // far from overflow).
    (dx * dx + dy * dy).sqrt()
}

/// Distance (m) between two points, without `hypot`'s overflow care (see [`point_aabb_distance`]).
fn point_distance_fast(ax: f64, ay: f64, bx: f64, by: f64) -> f64 {
    let (dx, dy) = (ax - bx, ay - by);
    (dx * dx + dy * dy).sqrt()
}

/// Split a simple polygon into triangles by ear clipping (O(n^2), maps have few vertices).
pub fn triangulate(poly: &[[f64; 2]]) -> Option<Vec<[[f64; 2]; 3]>> {
    let n = poly.len();
    if n < 3 {
        return None;
    }
    let mut idx: Vec<usize> = (0..n).collect();
    if signed_area(poly) < 0.0 {
        idx.reverse();
    }
    let cross = |a: [f64; 2], b: [f64; 2], c: [f64; 2]| (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]);
    let mut tris = Vec::with_capacity(n - 2);
    let mut guard = 0;
    while idx.len() > 3 {
        guard += 1;
        if guard > 10 * n * n {
            return None;
        }
        let m = idx.len();
        let mut clipped = false;
        for i in 0..m {
            let (ia, ib, ic) = (idx[(i + m - 1) % m], idx[i], idx[(i + 1) % m]);
            let (a, b, c) = (poly[ia], poly[ib], poly[ic]);
            if cross(a, b, c) <= 1e-14 {
                continue; // reflex or collinear
            }
            let inside = idx.iter().any(|&j| {
                j != ia && j != ib && j != ic && {
                    let p = poly[j];
                    cross(a, b, p) >= 0.0 && cross(b, c, p) >= 0.0 && cross(c, a, p) >= 0.0
                }
            });
            if !inside {
                tris.push([a, b, c]);
                idx.remove(i);
                clipped = true;
                break;
            }
        }
        if !clipped {
            return None;
        }
    }
    tris.push([poly[idx[0]], poly[idx[1]], poly[idx[2]]]);
    Some(tris)
}

/// A placed rectangle (a footprint or a box): its centre, the cosine and sine of its heading,
/// and its half length (along the heading) and half width.
#[derive(Debug, Clone, Copy)]
struct Rect {
    cx: f64,
    cy: f64,
    c: f64,
    s: f64,
    hl: f64,
    hw: f64,
}

impl Rect {
    fn corners(&self) -> [[f64; 2]; 4] {
        let Rect { cx, cy, c, s, hl, hw } = *self;
        [[-hl, -hw], [hl, -hw], [hl, hw], [-hl, hw]].map(|[lx, ly]| [cx + c * lx - s * ly, cy + s * lx + c * ly])
    }
}

/// A separating-axis gap counts only where it exceeds the distance of interest by this much (m):
/// far above the rounding of the gap and of parry's distance, so a piece skipped on it is one
/// that parry would have found farther away too.
const GAP_SLACK: f64 = 1e-6;

/// One convex piece of the map: its parry shape, bounding box, vertices, and the unit normals of
/// its edges with the piece's extent along each.
struct Piece {
    shape: ConvexPolygon,
    aabb: Aabb,
    verts: Vec<[f64; 2]>,
    axes: Vec<([f64; 2], f64, f64)>,
}

impl Piece {
    fn new(shape: ConvexPolygon, verts: Vec<[f64; 2]>) -> Self {
        let aabb = aabb_of(&verts);
        let n = verts.len();
        // Each edge normal's extent takes a pass over the vertices: a piece with many vertices
        // is culled on the footprint's axes alone (a weaker bound, still a lower bound).
        let edges = if n <= HULL_MAX_VERTICES { n } else { 0 };
        let axes = (0..edges)
            .filter_map(|i| {
                let (a, b) = (verts[i], verts[(i + 1) % n]);
                let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
                let len = (dx * dx + dy * dy).sqrt();
                (len > 1e-12).then(|| {
                    let axis = [dy / len, -dx / len];
                    let (lo, hi) = project(&verts, axis);
                    (axis, lo, hi)
                })
            })
            .collect();
        Self { shape, aabb, verts, axes }
    }

    /// A lower bound (m) on the distance between `r` and this piece: the widest gap between their
    /// projections on the piece's edge normals and on the rectangle's two axes (0 or less where
    /// they overlap on every one of them).
    fn gap(&self, r: &Rect) -> f64 {
        let corners = r.corners();
        let mut best = f64::NEG_INFINITY;
        for &(axis, lo, hi) in &self.axes {
            let (rlo, rhi) = project(&corners, axis);
            best = best.max(rlo - hi).max(lo - rhi);
        }
        for (axis, half) in [([r.c, r.s], r.hl), ([-r.s, r.c], r.hw)] {
            let centre = axis[0] * r.cx + axis[1] * r.cy;
            let (lo, hi) = project(&self.verts, axis);
            best = best.max(lo - (centre + half)).max((centre - half) - hi);
        }
        best
    }
}

/// The smallest and largest projection of `points` on `axis`.
fn project(points: &[[f64; 2]], axis: [f64; 2]) -> (f64, f64) {
    points.iter().map(|p| axis[0] * p[0] + axis[1] * p[1]).fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), d| (lo.min(d), hi.max(d)))
}

/// Convex map pieces up to this many vertices are made into parry shapes through parry's hull
/// (as they always were); larger ones keep their own vertices ([`StaticWorld::new`]).
const HULL_MAX_VERTICES: usize = 64;

/// The static obstacles as convex parry shapes with their bounding boxes.
pub struct StaticWorld {
    shapes: Vec<Piece>,
}

impl StaticWorld {
    /// Build the collision shapes of a map.
    pub fn new(map: &StaticMap) -> Result<Self, GeometryError> {
        let mut shapes = Vec::new();
        for (i, poly) in map.polygons.iter().enumerate() {
            let pieces: Vec<Vec<[f64; 2]>> = if is_convex(poly) {
                vec![poly.clone()]
            } else {
                triangulate(poly).ok_or(GeometryError::Degenerate(i))?.into_iter().map(|t| t.to_vec()).collect()
            };
            for piece in pieces {
                let pts: Vec<Vector> = piece.iter().map(|p| Vector::new(p[0], p[1])).collect();
                // parry's hull drops a vertex whose edges turn by less than about 1e-4 rad, so a
                // finely sampled curve (a 99,999-vertex circle) loses every vertex, and its hull
                // takes quadratic time on such a curve. A piece is convex (checked above): a large
                // one, or one parry's hull refuses, keeps its own vertices, counter-clockwise.
                let own = || {
                    let mut ccw = pts.clone();
                    if signed_area(&piece) < 0.0 {
                        ccw.reverse();
                    }
                    ConvexPolygon::from_convex_polyline_unmodified(ccw)
                };
                let hull = if piece.len() <= HULL_MAX_VERTICES { ConvexPolygon::from_convex_hull(&pts) } else { None };
                let shape = hull.or_else(own).ok_or(GeometryError::Degenerate(i))?;
                shapes.push(Piece::new(shape, piece));
            }
        }
        Ok(Self { shapes })
    }

    /// Number of convex pieces.
    pub fn len(&self) -> usize {
        self.shapes.len()
    }

    pub fn is_empty(&self) -> bool {
        self.shapes.is_empty()
    }

    /// Minimum distance between the footprint at `pose` and the static obstacles, capped at `cap`;
    /// 0 when touching or overlapping.
    pub fn clearance(&self, vehicle: &Vehicle, pose: &Pose, cap: f64) -> f64 {
        let car = CarShape::new(vehicle);
        self.clearance_of(&car, pose, cap)
    }

    /// True when the footprint at `pose` touches or overlaps a static obstacle.
    pub fn collides(&self, vehicle: &Vehicle, pose: &Pose) -> bool {
        self.clearance(vehicle, pose, 1e-6) <= 0.0
    }

    /// Distance from a point to the nearest obstacle, capped at `cap`; 0 inside an obstacle.
    pub fn point_distance(&self, x: f64, y: f64, cap: f64) -> f64 {
        let pt = Vector::new(x, y);
        let mut best = cap;
        for Piece { shape, aabb, .. } in &self.shapes {
            if point_aabb_distance(x, y, aabb) >= best {
                continue;
            }
            best = best.min(shape.distance_to_point(&Iso::IDENTITY, pt, true).max(0.0));
        }
        best
    }

    /// Minimum distance between a `length` x `width` box centred at `center` and the static
    /// obstacles, capped at `cap`; 0 when touching or overlapping.
    pub fn box_clearance(&self, center: &Pose, length: f64, width: f64, cap: f64) -> f64 {
        let (b, iso) = box_shape(center, length, width);
        let (s, c) = center.yaw.sin_cos();
        let rect = Rect { cx: center.x, cy: center.y, c, s, hl: length / 2.0, hw: width / 2.0 };
        self.cuboid_clearance(&b, &iso, &rect, (length / 2.0).hypot(width / 2.0), cap)
    }

    fn clearance_of(&self, car: &CarShape, pose: &Pose, cap: f64) -> f64 {
        let placed = car.place(pose);
        self.cuboid_clearance(&placed.cuboid, &placed.iso, &placed.rect, placed.radius, cap)
    }

    /// Clearance of a cuboid placed at `iso` (the rectangle `rect`) that lies within `radius` of
    /// its centre, capped at `cap`.
    fn cuboid_clearance(&self, cuboid: &Cuboid, iso: &Iso, rect: &Rect, radius: f64, cap: f64) -> f64 {
        let (cx, cy) = (rect.cx, rect.cy);
        let mut best = cap;
        for piece in &self.shapes {
            // Skip shapes that cannot come closer than `best`: by their bounding boxes, then by a
            // separating axis.
            if point_aabb_distance(cx, cy, &piece.aabb) - radius >= best || piece.gap(rect) > best + GAP_SLACK {
                continue;
            }
            let d = query::distance(iso, cuboid, &Iso::IDENTITY, &piece.shape).map(|d| d.distance).unwrap_or(0.0);
            best = best.min(d.max(0.0));
            if best <= 0.0 {
                return 0.0;
            }
        }
        best
    }
}

/// The footprint as a parry cuboid plus what is needed to place it.
struct CarShape {
    cuboid: Cuboid,
    offset: f64,
    radius: f64,
}

impl CarShape {
    fn new(v: &Vehicle) -> Self {
        let (hl, hw) = (v.length() / 2.0, v.width / 2.0);
        Self { cuboid: Cuboid::new(Vector::new(hl, hw)), offset: v.center_offset(), radius: hl.hypot(hw) }
    }

    fn placement(&self, pose: &Pose) -> (Iso, f64, f64) {
        let p = self.place(pose);
        (p.iso, p.rect.cx, p.rect.cy)
    }

    fn place(&self, pose: &Pose) -> PlacedFootprint {
        let (s, c) = pose.yaw.sin_cos();
        let (cx, cy) = (pose.x + self.offset * c, pose.y + self.offset * s);
        let half = self.cuboid.half_extents;
        let rect = Rect { cx, cy, c, s, hl: half.x, hw: half.y };
        PlacedFootprint { cuboid: self.cuboid, iso: Iso::new(Vector::new(cx, cy), pose.yaw), radius: self.radius, rect }
    }
}

/// The footprint of one vehicle, to be placed at many poses ([`Footprint::place`]) for box tests
/// at one time ([`BoxesAt`]).
pub struct Footprint(CarShape);

impl Footprint {
    pub fn new(vehicle: &Vehicle) -> Self {
        Self(CarShape::new(vehicle))
    }

    /// The footprint at `pose`.
    pub fn place(&self, pose: &Pose) -> PlacedFootprint {
        self.0.place(pose)
    }
}

/// A footprint placed at one pose: its parry placement, centre and bounding radius.
#[derive(Debug, Clone, Copy)]
pub struct PlacedFootprint {
    cuboid: Cuboid,
    iso: Iso,
    radius: f64,
    /// The footprint as a rectangle (its centre is the footprint's).
    rect: Rect,
}

/// One moving box where it is at one time, as a parry cuboid and its placement.
#[derive(Debug, Clone, Copy)]
struct BoxAt {
    x: f64,
    y: f64,
    radius: f64,
    cuboid: Cuboid,
    iso: Iso,
}

impl BoxAt {
    fn new(b: &MovingBox, t: f64) -> Self {
        let c = b.pose_at(t);
        let (cuboid, iso) = box_shape(&c, b.length, b.width);
        Self { x: c.x, y: c.y, radius: b.radius(), cuboid, iso }
    }

    /// `best` lowered to the footprint's distance from this box where that is smaller (a box
    /// whose bounding circle is `best` or more away is not measured).
    fn clearance(&self, fp: &PlacedFootprint, best: f64) -> f64 {
        if point_distance_fast(self.x, self.y, fp.rect.cx, fp.rect.cy) - fp.radius - self.radius >= best {
            return best;
        }
        let d = query::distance(&fp.iso, &fp.cuboid, &self.iso, &self.cuboid).map(|d| d.distance.max(0.0)).unwrap_or(0.0);
        best.min(d)
    }
}

/// The moving boxes of an [`Obstacles`] where they are at one time ([`Obstacles::boxes_at`]).
#[derive(Debug, Clone)]
pub struct BoxesAt(Vec<BoxAt>);

impl BoxesAt {
    /// Clearance (m) of the placed footprint from the boxes, capped at `cap`; 0 when touching.
    pub fn clearance(&self, fp: &PlacedFootprint, cap: f64) -> f64 {
        self.0.iter().fold(cap, |best, b| b.clearance(fp, best))
    }

    /// How far (m) the footprint's bounding circle stays beyond `cap` from every box's bounding
    /// circle (infinite without boxes; positive: [`Self::clearance`] is `cap`, no box measured).
    pub fn beyond(&self, fp: &PlacedFootprint, cap: f64) -> f64 {
        self.0.iter().map(|b| point_distance_fast(b.x, b.y, fp.rect.cx, fp.rect.cy) - fp.radius - b.radius - cap).fold(f64::INFINITY, f64::min)
    }
}

impl PlacedFootprint {
    /// Distance (m) between the centres of two placed footprints.
    pub fn centre_distance(&self, other: &PlacedFootprint) -> f64 {
        point_distance_fast(self.rect.cx, self.rect.cy, other.rect.cx, other.rect.cy)
    }
}

/// Minimum distance between the footprint at `pose` and a box of `length` x `width` centred at
/// `center` (heading along the length); 0 when touching or overlapping.
pub fn footprint_box_clearance(vehicle: &Vehicle, pose: &Pose, center: &Pose, length: f64, width: f64) -> f64 {
    let car = CarShape::new(vehicle);
    let (iso, _, _) = car.placement(pose);
    let (b, biso) = box_shape(center, length, width);
    query::distance(&iso, &car.cuboid, &biso, &b).map(|d| d.distance.max(0.0)).unwrap_or(0.0)
}

/// A `length` x `width` box centred at `center` (heading along the length) as a parry cuboid and
/// its placement.
fn box_shape(center: &Pose, length: f64, width: f64) -> (Cuboid, Iso) {
    (Cuboid::new(Vector::new(length / 2.0, width / 2.0)), Iso::new(Vector::new(center.x, center.y), center.yaw))
}

/// Corners of a box of `length` x `width` centred at `center` (counter-clockwise).
pub fn box_corners(center: &Pose, length: f64, width: f64) -> [[f64; 2]; 4] {
    let (s, c) = center.yaw.sin_cos();
    let (hl, hw) = (length / 2.0, width / 2.0);
    [[-hl, -hw], [hl, -hw], [hl, hw], [-hl, hw]]
        .map(|[lx, ly]| [center.x + c * lx - s * ly, center.y + s * lx + c * ly])
}

/// One obstacle piece near the footprint ([`Obstacles::contacts`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Contact {
    /// Signed distance (m): positive apart, negative overlapping.
    pub distance: f64,
    /// Unit normal from the footprint towards the obstacle.
    pub normal: [f64; 2],
}

/// Everything the footprint can hit: the static map and the moving boxes.
pub struct Obstacles<'a> {
    pub world: &'a StaticWorld,
    pub boxes: &'a [MovingBox],
}

impl<'a> Obstacles<'a> {
    pub fn new(world: &'a StaticWorld, boxes: &'a [MovingBox]) -> Self {
        Self { world, boxes }
    }

    /// The static map part.
    pub fn world(&self) -> &'a StaticWorld {
        self.world
    }

    /// Clearance of the footprint at `pose` at time `t` (moving boxes where they are at `t`),
    /// capped at `cap`, 0 when touching.
    pub fn clearance(&self, vehicle: &Vehicle, pose: &Pose, t: f64, cap: f64) -> f64 {
        let car = CarShape::new(vehicle);
        self.clearance_with(&car, pose, t, cap)
    }

    /// Clearance to the moving boxes only.
    pub fn box_clearance(&self, vehicle: &Vehicle, pose: &Pose, t: f64, cap: f64) -> f64 {
        self.boxes_clearance(&CarShape::new(vehicle).place(pose), t, cap)
    }

    fn clearance_with(&self, car: &CarShape, pose: &Pose, t: f64, cap: f64) -> f64 {
        // Placed once for the map and the boxes.
        let placed = car.place(pose);
        let best = self.world.cuboid_clearance(&placed.cuboid, &placed.iso, &placed.rect, placed.radius, cap);
        if best <= 0.0 {
            return 0.0;
        }
        self.boxes_clearance(&placed, t, best)
    }

    /// Clearance of the placed footprint to the moving boxes at time `t`, capped at `cap`.
    fn boxes_clearance(&self, placed: &PlacedFootprint, t: f64, cap: f64) -> f64 {
        self.boxes.iter().fold(cap, |best, b| BoxAt::new(b, t).clearance(placed, best))
    }

    /// The moving boxes where they are at time `t`, for many footprint tests at that one time
    /// ([`BoxesAt::clearance`] gives what [`Self::box_clearance`] gives, without placing the
    /// boxes again for every pose).
    pub fn boxes_at(&self, t: f64) -> BoxesAt {
        BoxesAt(self.boxes.iter().map(|b| BoxAt::new(b, t)).collect())
    }

    /// Every obstacle piece closer than `within` to the footprint at `pose` at time `t` (the static
    /// map's convex pieces, and the moving boxes where they are at `t`), as parry contacts: the
    /// signed distance (negative when overlapping, its magnitude the penetration depth) and the
    /// unit normal pointing from the footprint towards the obstacle. Moving the pose by
    /// `-normal * s` moves the footprint `s` away from that piece (to first order). A triangulated
    /// polygon may report the same nearest point from two adjacent triangles.
    pub fn contacts(&self, vehicle: &Vehicle, pose: &Pose, t: f64, within: f64) -> Vec<Contact> {
        let car = CarShape::new(vehicle);
        let placed = car.place(pose);
        let (iso, cx, cy) = (placed.iso, placed.rect.cx, placed.rect.cy);
        let mut out = Vec::new();
        let mut push = |c: Option<query::Contact>| {
            if let Some(c) = c {
                out.push(Contact { distance: c.dist, normal: [c.normal1.x, c.normal1.y] });
            }
        };
        for piece in &self.world.shapes {
            // Pieces farther than `within` give no contact: culled by their bounding boxes, then
            // by a separating axis.
            if point_aabb_distance(cx, cy, &piece.aabb) - car.radius >= within || piece.gap(&placed.rect) > within + GAP_SLACK {
                continue;
            }
            push(query::contact(&iso, &car.cuboid, &Iso::IDENTITY, &piece.shape, within).ok().flatten());
        }
        for b in self.boxes {
            let c = b.pose_at(t);
            if point_distance_fast(c.x, c.y, cx, cy) - car.radius - b.radius() >= within {
                continue;
            }
            let (cuboid, biso) = box_shape(&c, b.length, b.width);
            push(query::contact(&iso, &car.cuboid, &biso, &cuboid, within).ok().flatten());
        }
        out
    }

    /// True when the footprint at `pose` touches anything at time `t`.
    pub fn collides(&self, vehicle: &Vehicle, pose: &Pose, t: f64) -> bool {
        self.clearance(vehicle, pose, t, 1e-6) <= 0.0
    }

    /// Batch clearance: `poses` holds `B` trajectories of `L = times.len()` poses each, row-major
    /// (`poses[b * L + j]` is at time `times[j]`). Returns the `B x L` clearances, row-major.
    pub fn batch_clearance(&self, vehicle: &Vehicle, poses: &[Pose], times: &[f64], cap: f64) -> Vec<f64> {
        let car = CarShape::new(vehicle);
        let l = times.len().max(1);
        poses
            .iter()
            .enumerate()
            .map(|(k, p)| self.clearance_with(&car, p, times[k % l], cap))
            .collect()
    }

    /// Minimum clearance of each of the `B` trajectories in a batch (see [`Self::batch_clearance`]).
    pub fn batch_min_clearance(&self, vehicle: &Vehicle, poses: &[Pose], times: &[f64], cap: f64) -> Vec<f64> {
        let l = times.len().max(1);
        self.batch_clearance(vehicle, poses, times, cap)
            .chunks(l)
            .map(|c| c.iter().copied().fold(f64::INFINITY, f64::min))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::map::StaticMap;

    fn unit_car() -> Vehicle {
        // A car whose footprint is a 1 x 0.5 box starting 0.25 behind the axle: x in [-0.25, 0.75].
        Vehicle { wheelbase: 0.5, front_overhang: 0.25, rear_overhang: 0.25, width: 0.5, ..Vehicle::f1tenth() }
    }

    fn wall_at_x(x0: f64) -> StaticMap {
        StaticMap { polygons: vec![vec![[x0, -5.0], [x0 + 1.0, -5.0], [x0 + 1.0, 5.0], [x0, 5.0]]] }
    }

    #[test]
    fn clearance_to_a_wall_matches_hand_computation() {
        let w = StaticWorld::new(&wall_at_x(2.0)).unwrap();
        let car = unit_car();
        // Front bumper at x = 0.75: 1.25 m to the wall.
        assert!((w.clearance(&car, &Pose::new(0.0, 0.0, 0.0), 10.0) - 1.25).abs() < 1e-9);
        // Facing away: the rear bumper is at -0.25 ... the front at 0.75 still points +x? No: yaw pi
        // puts the front at x = -0.75 and the rear bumper at x = 0.25: 1.75 m.
        assert!((w.clearance(&car, &Pose::new(0.0, 0.0, std::f64::consts::PI), 10.0) - 1.75).abs() < 1e-9);
        // Rotated 90 degrees: half-width 0.25 to the side: 1.75 m.
        assert!((w.clearance(&car, &Pose::new(0.0, 0.0, std::f64::consts::FRAC_PI_2), 10.0) - 1.75).abs() < 1e-9);
        // 45 degrees: the farthest corner in x is at 0.75 cos45 + 0.25 sin45 = 0.7071.
        let d = w.clearance(&car, &Pose::new(0.0, 0.0, std::f64::consts::FRAC_PI_4), 10.0);
        assert!((d - (2.0 - 0.75 * 0.5f64.sqrt() - 0.25 * 0.5f64.sqrt())).abs() < 1e-9, "{d}");
        // Cap.
        assert_eq!(w.clearance(&car, &Pose::new(0.0, 0.0, 0.0), 0.5), 0.5);
        // Touching and overlapping give 0 and count as collisions.
        assert_eq!(w.clearance(&car, &Pose::new(1.25, 0.0, 0.0), 10.0), 0.0);
        assert!(w.collides(&car, &Pose::new(1.25, 0.0, 0.0)));
        assert!(w.collides(&car, &Pose::new(2.5, 0.0, 0.3)));
        assert!(!w.collides(&car, &Pose::new(1.2, 0.0, 0.0)));
        assert!((w.point_distance(0.5, 3.0, 10.0) - 1.5).abs() < 1e-9);
        assert_eq!(w.point_distance(2.5, 0.0, 10.0), 0.0);
        assert_eq!(w.point_distance(-5.0, 0.0, 1.0), 1.0);
    }

    #[test]
    fn corner_to_corner_distance() {
        // A square obstacle diagonally off the car's front-left corner (0.75, 0.25).
        let m = StaticMap { polygons: vec![vec![[1.75, 1.25], [2.75, 1.25], [2.75, 2.25], [1.75, 2.25]]] };
        let w = StaticWorld::new(&m).unwrap();
        let d = w.clearance(&unit_car(), &Pose::new(0.0, 0.0, 0.0), 10.0);
        assert!((d - 2f64.sqrt()).abs() < 1e-9, "{d}");
    }

    #[test]
    fn non_convex_polygon_is_triangulated() {
        let l = vec![[0.0, 0.0], [2.0, 0.0], [2.0, 1.0], [1.0, 1.0], [1.0, 2.0], [0.0, 2.0]];
        let tris = triangulate(&l).unwrap();
        assert_eq!(tris.len(), 4);
        let area: f64 = tris.iter().map(|t| signed_area(t).abs()).sum();
        assert!((area - 3.0).abs() < 1e-12);
        let w = StaticWorld::new(&StaticMap { polygons: vec![l] }).unwrap();
        // A pose in the notch of the L is free; one in an arm collides.
        let tiny = Vehicle { wheelbase: 0.1, front_overhang: 0.05, rear_overhang: 0.05, width: 0.1, ..Vehicle::f1tenth() };
        assert!(!w.collides(&tiny, &Pose::new(1.6, 1.6, 0.0)));
        assert!(w.collides(&tiny, &Pose::new(0.5, 1.5, 0.0)));
        // From the notch, the nearest faces are y = 1 (under the box's bottom at 1.55) and x = 1.
        let d = w.clearance(&tiny, &Pose::new(1.6, 1.6, 0.0), 10.0);
        assert!((d - 0.55).abs() < 1e-9, "{d}");
    }

    #[test]
    fn a_finely_sampled_convex_polygon_is_one_piece_with_its_true_clearance() {
        // 99,999 vertices on a circle of radius 0.5 about (3, 0): every turn is 6e-5 rad. It was
        // refused as "degenerate" (parry dropped every vertex as collinear).
        let n = 99_999;
        let circle: Vec<[f64; 2]> = (0..n)
            .map(|k| {
                let a = std::f64::consts::TAU * k as f64 / n as f64;
                [3.0 + 0.5 * a.cos(), 0.5 * a.sin()]
            })
            .collect();
        let map = StaticMap { polygons: vec![circle] };
        assert!(map.validate().is_ok());
        let w = StaticWorld::new(&map).unwrap();
        assert_eq!(w.len(), 1);
        // The front bumper of the unit car at x = 0.75: 2.5 - 0.75 = 1.75 m from the circle.
        let d = w.clearance(&unit_car(), &Pose::new(0.0, 0.0, 0.0), 10.0);
        assert!((d - 1.75).abs() < 1e-6, "{d}");
        assert!(w.collides(&unit_car(), &Pose::new(2.0, 0.0, 0.0)));
    }

    /// The real lab map's collision shapes (the shipped static scene's map).
    fn lab_world() -> StaticWorld {
        let path = std::path::Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../scenes/ss.toml"));
        crate::Scene::load(path).unwrap().static_world().unwrap()
    }

    #[test]
    fn the_separating_axis_cull_changes_no_clearance_and_no_contact() {
        // Every query against the lab map with its culls equals parry on every piece, bit for bit:
        // the clearance (min over all pieces, capped) and the contacts within reach.
        use rand::{Rng, SeedableRng};
        let w = lab_world();
        let car = Vehicle::f1tenth();
        let obs = Obstacles::new(&w, &[]);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let (mut culled, mut near) = (0usize, 0usize);
        for _ in 0..4000 {
            let p = Pose::new(rng.random_range(-0.6..4.2), rng.random_range(-0.6..4.0), rng.random_range(-3.2..3.2));
            let cap = [0.03, 0.06, 0.2, 1.0][rng.random_range(0..4)];
            let shape = CarShape::new(&car);
            let placed = shape.place(&p);
            let brute = w
                .shapes
                .iter()
                .map(|pc| query::distance(&placed.iso, &shape.cuboid, &Iso::IDENTITY, &pc.shape).map(|d| d.distance).unwrap_or(0.0).max(0.0))
                .fold(cap, f64::min);
            let got = w.clearance(&car, &p, cap);
            assert_eq!(got.to_bits(), brute.to_bits(), "{p:?} cap {cap}: {got} vs {brute}");
            let contacts = obs.contacts(&car, &p, 0.0, cap);
            let all: Vec<Contact> = w
                .shapes
                .iter()
                .filter_map(|pc| query::contact(&placed.iso, &shape.cuboid, &Iso::IDENTITY, &pc.shape, cap).ok().flatten())
                .map(|c| Contact { distance: c.dist, normal: [c.normal1.x, c.normal1.y] })
                .collect();
            assert_eq!(contacts, all, "{p:?} within {cap}");
            near += all.len();
            culled += w.shapes.iter().filter(|pc| pc.gap(&placed.rect) > cap + GAP_SLACK).count();
        }
        assert!(near > 500 && culled > 10_000, "the test exercises too little: {near} contacts, {culled} pieces culled");
    }

    #[test]
    fn moving_box_clearance_depends_on_time() {
        let w = StaticWorld::new(&StaticMap::default()).unwrap();
        let b = MovingBox { length: 0.6, width: 0.4, x: 5.0, y: 0.0, yaw: std::f64::consts::PI, speed: 1.0, t_start: 0.0, t_end: 10.0 };
        let boxes = [b];
        let obs = Obstacles::new(&w, &boxes);
        let car = unit_car();
        // At t = 0 the box's near face is at x = 4.7: 3.95 from the bumper at 0.75.
        assert!((obs.clearance(&car, &Pose::new(0.0, 0.0, 0.0), 0.0, 10.0) - 3.95).abs() < 1e-9);
        // At t = 2 it has moved 2 m towards the car.
        assert!((obs.clearance(&car, &Pose::new(0.0, 0.0, 0.0), 2.0, 10.0) - 1.95).abs() < 1e-9);
        assert!(obs.collides(&car, &Pose::new(0.0, 0.0, 0.0), 4.5));
        // Batch: 2 trajectories x 2 times.
        let poses = [Pose::new(0.0, 0.0, 0.0), Pose::new(0.0, 0.0, 0.0), Pose::new(0.0, 3.0, 0.0), Pose::new(0.0, 3.0, 0.0)];
        let c = obs.batch_clearance(&car, &poses, &[0.0, 2.0], 10.0);
        assert!((c[1] - 1.95).abs() < 1e-9);
        let mins = obs.batch_min_clearance(&car, &poses, &[0.0, 2.0], 10.0);
        assert_eq!(mins.len(), 2);
        assert!((mins[0] - 1.95).abs() < 1e-9);
        assert!(mins[1] > 1.95);
    }

    #[test]
    fn contacts_give_the_signed_distance_and_the_way_out() {
        let w = StaticWorld::new(&wall_at_x(2.0)).unwrap();
        let b = MovingBox { length: 0.6, width: 0.4, x: 0.0, y: 5.0, yaw: -std::f64::consts::FRAC_PI_2, speed: 1.0, t_start: 0.0, t_end: 10.0 };
        let boxes = [b];
        let obs = Obstacles::new(&w, &boxes);
        let car = unit_car();
        // 0.05 from the wall (bumper at 1.95): one contact, normal +x, distance = the clearance.
        let p = Pose::new(1.2, 0.0, 0.0);
        let c = obs.contacts(&car, &p, 0.0, 0.1);
        assert_eq!(c.len(), 1, "{c:?}");
        assert!((c[0].distance - obs.clearance(&car, &p, 0.0, 1.0)).abs() < 1e-9);
        assert!((c[0].normal[0] - 1.0).abs() < 1e-9 && c[0].normal[1].abs() < 1e-9);
        // 0.1 into the wall: distance -0.1; nothing beyond `within`.
        let c = obs.contacts(&car, &Pose::new(1.35, 0.0, 0.0), 0.0, 0.1);
        assert!(c.len() == 1 && (c[0].distance + 0.1).abs() < 1e-9, "{c:?}");
        assert!(obs.contacts(&car, &Pose::new(0.0, 0.0, 0.0), 0.0, 0.1).is_empty());
        // The box comes down the y axis (its length along y): at t = 0 it is far; at t = 3.9 its
        // centre is at y = 1.1, its near face at 0.8, 0.05 above the car's side (y = 0.5 + 0.25).
        let p = Pose::new(0.0, 0.5, 0.0);
        assert!(obs.contacts(&car, &p, 0.0, 0.1).is_empty());
        let c = obs.contacts(&car, &p, 3.9, 0.1);
        assert!(c.len() == 1 && (c[0].distance - 0.05).abs() < 1e-9 && (c[0].normal[1] - 1.0).abs() < 1e-9, "{c:?}");
        assert!((c[0].distance - obs.clearance(&car, &p, 3.9, 1.0)).abs() < 1e-9);
    }
}
