//! The navigable area of a scene: the free space the car can reach from the goal.
//!
//! A grid over the scene bounds marks a cell free when its centre is farther than the car's
//! half width from every static obstacle; a flood fill from the goal keeps the connected free cells.
//! Start poses (for demonstrations and the test sets) are drawn uniformly over these cells, with a
//! uniform position inside the cell and a uniform heading, and kept only when the whole footprint
//! is collision-free — so they lie in the room the car drives in, never behind a wall.

use rand::Rng;
use rstp_proto::geometry::StaticWorld;
use rstp_proto::{Pose, Scene};
use std::collections::VecDeque;

/// Why the navigable area could not be built.
#[derive(Debug, thiserror::Error)]
pub enum NavigableError {
    #[error("the goal cell is not free: the goal lies in or too close to an obstacle")]
    GoalNotFree,
    #[error("collision shapes: {0}")]
    Geometry(#[from] rstp_proto::geometry::GeometryError),
    #[error("no start pose found in {0} tries")]
    NoSample(usize),
}

/// Reachable free cells of a grid over the scene bounds.
pub struct Navigable {
    pub resolution: f64,
    pub origin: [f64; 2],
    pub cols: usize,
    pub rows: usize,
    reachable: Vec<bool>,
    cells: Vec<usize>,
    world: StaticWorld,
    vehicle: rstp_proto::Vehicle,
    /// Minimum footprint clearance of a sampled pose (m).
    pub margin: f64,
}

impl Navigable {
    /// Build the navigable area at `resolution` (m); sampled poses keep `margin` metres of footprint
    /// clearance from the map.
    pub fn new(scene: &Scene, resolution: f64, margin: f64) -> Result<Self, NavigableError> {
        let world = scene.static_world()?;
        let grid = FreeGrid::new(scene, &world, resolution);
        let (cols, rows, origin) = (grid.cols, grid.rows, grid.origin);
        let gc = ((scene.goal.x - origin[0]) / resolution).floor();
        let gr = ((scene.goal.y - origin[1]) / resolution).floor();
        if gc < 0.0 || gr < 0.0 || gc as usize >= cols || gr as usize >= rows {
            return Err(NavigableError::GoalNotFree);
        }
        let g = gr as usize * cols + gc as usize;
        if !grid.free[g] {
            return Err(NavigableError::GoalNotFree);
        }
        let reachable = grid.flood(g);
        let cells = (0..rows * cols).filter(|&k| reachable[k]).collect();
        Ok(Self { resolution, origin, cols, rows, reachable, cells, world, vehicle: scene.vehicle.clone(), margin })
    }

    /// Area of the reachable cells (m^2).
    pub fn area(&self) -> f64 {
        self.cells.len() as f64 * self.resolution * self.resolution
    }

    /// True when the point lies in a reachable cell.
    pub fn contains(&self, x: f64, y: f64) -> bool {
        let c = ((x - self.origin[0]) / self.resolution).floor();
        let r = ((y - self.origin[1]) / self.resolution).floor();
        c >= 0.0 && r >= 0.0 && (c as usize) < self.cols && (r as usize) < self.rows && self.reachable[r as usize * self.cols + c as usize]
    }

    /// True when the footprint at `pose` keeps the margin from the map and the pose is reachable.
    pub fn pose_is_free(&self, pose: &Pose) -> bool {
        self.contains(pose.x, pose.y) && self.world.clearance(&self.vehicle, pose, self.margin + 1e-3) > self.margin
    }

    /// Draw a start pose uniformly over the navigable area (position and heading).
    pub fn sample<R: Rng + ?Sized>(&self, rng: &mut R) -> Result<Pose, NavigableError> {
        const TRIES: usize = 10_000;
        if self.cells.is_empty() {
            return Err(NavigableError::NoSample(0));
        }
        for _ in 0..TRIES {
            let k = self.cells[rng.random_range(0..self.cells.len())];
            let (c, r) = (k % self.cols, k / self.cols);
            let x = self.origin[0] + (c as f64 + rng.random::<f64>()) * self.resolution;
            let y = self.origin[1] + (r as f64 + rng.random::<f64>()) * self.resolution;
            let yaw = rng.random_range(-std::f64::consts::PI..std::f64::consts::PI);
            let pose = Pose::new(x, y, yaw);
            if self.pose_is_free(&pose) {
                return Ok(pose);
            }
        }
        Err(NavigableError::NoSample(TRIES))
    }
}

/// The free cells of a grid over the scene bounds: centre farther than the car's half width from
/// every static obstacle.
struct FreeGrid {
    cols: usize,
    rows: usize,
    origin: [f64; 2],
    free: Vec<bool>,
}

impl FreeGrid {
    fn new(scene: &Scene, world: &StaticWorld, resolution: f64) -> Self {
        let b = scene.bounds;
        let cols = ((b.width() / resolution).ceil() as usize).max(1);
        let rows = ((b.height() / resolution).ceil() as usize).max(1);
        let origin = [b.x_min, b.y_min];
        let half_width = scene.vehicle.width / 2.0;
        let free = (0..rows * cols)
            .map(|k| {
                let (c, r) = (k % cols, k / cols);
                let x = origin[0] + (c as f64 + 0.5) * resolution;
                let y = origin[1] + (r as f64 + 0.5) * resolution;
                world.point_distance(x, y, 1.0) > half_width
            })
            .collect();
        Self { cols, rows, origin, free }
    }

    /// The free cells connected to cell `from` (4-neighbourhood), `from` included.
    fn flood(&self, from: usize) -> Vec<bool> {
        let (cols, rows) = (self.cols, self.rows);
        let mut reached = vec![false; rows * cols];
        let mut queue = VecDeque::from([from]);
        reached[from] = true;
        while let Some(k) = queue.pop_front() {
            let (c, r) = ((k % cols) as i64, (k / cols) as i64);
            for (dc, dr) in [(1, 0), (-1, 0), (0, 1), (0, -1)] {
                let (nc, nr) = (c + dc, r + dr);
                if nc < 0 || nr < 0 || nc as usize >= cols || nr as usize >= rows {
                    continue;
                }
                let n = nr as usize * cols + nc as usize;
                if self.free[n] && !reached[n] {
                    reached[n] = true;
                    queue.push_back(n);
                }
            }
        }
        reached
    }
}

/// The area (m^2) of the largest connected free region of the scene's grid at `resolution`, wherever
/// it lies (the navigable area is the one connected to the goal): a goal cut off from the map's
/// main free space has a navigable area far below it.
pub fn largest_free_area(scene: &Scene, resolution: f64) -> Result<f64, NavigableError> {
    let world = scene.static_world()?;
    let grid = FreeGrid::new(scene, &world, resolution);
    let mut seen = vec![false; grid.free.len()];
    let mut largest = 0usize;
    for k in 0..grid.free.len() {
        if grid.free[k] && !seen[k] {
            let region = grid.flood(k);
            let mut n = 0;
            for (s, r) in seen.iter_mut().zip(&region) {
                if *r {
                    *s = true;
                    n += 1;
                }
            }
            largest = largest.max(n);
        }
    }
    Ok(largest as f64 * resolution * resolution)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn ss() -> Scene {
        Scene::load(&std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenes/ss.toml")).unwrap()
    }

    #[test]
    fn navigable_area_is_the_room_not_the_outside() {
        let scene = ss();
        let nav = Navigable::new(&scene, 0.05, 0.02).unwrap();
        // The room is about 6 m x 6 m with thick walls and blocks: the reachable area is a few
        // square metres, far less than the 6.45 m x 7.35 m bounds.
        let a = nav.area();
        assert!(a > 6.0 && a < 20.0, "area {a}");
        assert!(nav.contains(0.86, 0.03), "the bottom corridor start is navigable");
        assert!(nav.contains(scene.goal.x, scene.goal.y));
        // Outside the left wall (x < -0.9) is free space but not reachable.
        assert!(!nav.contains(-1.2, 1.0));
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let world = scene.static_world().unwrap();
        for _ in 0..200 {
            let p = nav.sample(&mut rng).unwrap();
            assert!(!world.collides(&scene.vehicle, &p));
            assert!(nav.contains(p.x, p.y));
        }
    }
}
