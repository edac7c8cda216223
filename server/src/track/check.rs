//! The checks `track new` makes before any long job: the map loads (a readable image, a positive
//! resolution, ...), the goal lies on the map and clear of its walls, and the car can get from the
//! map's free space to the goal.

use super::TrackError;
use crate::classical::hybrid_astar::{HybridAStar, HybridAStarConfig};
use crate::data::navigable::{largest_free_area, Navigable, NavigableError};
use rand::SeedableRng;
use rstp_proto::map::ros::RosMap;
use rstp_proto::scene::SceneError;
use rstp_proto::{Pose, Scene};
use std::path::Path;

/// Grid resolution of the free-space checks (m), that of the start sets.
const GRID_M: f64 = 0.05;
/// Footprint clearance of the start poses (m), that of D_A.
pub const START_MARGIN_M: f64 = 0.05;
/// The goal's free area must be at least this share of the map's largest free area.
const MIN_AREA_SHARE: f64 = 0.5;
/// Starts from which Hybrid A* looks for a route; one route suffices.
const ROUTE_TRIES: usize = 8;

/// Loads a map_server YAML and its image; says what is wrong with either.
pub fn load_map(yaml: &Path) -> Result<RosMap, TrackError> {
    if !yaml.is_file() {
        return Err(TrackError::Map { path: yaml.display().to_string(), why: "no such file (pass the map_server .yaml)".into() });
    }
    rstp_proto::map::ros::load(yaml).map_err(|e| TrackError::Map { path: yaml.display().to_string(), why: e.to_string() })
}

/// The scene file of a track: the F1TENTH car on the ROS map `map_file` (relative to the scene file).
pub fn scene_toml(name: &str, map_file: &str, goal: &Pose, start: Option<&Pose>) -> String {
    let mut s = format!(
        "# Written by `rstp-server track new`: the F1TENTH car on a map_server map. Without [bounds]\n\
         # the planning bounds are the grid's extent.\n\
         name = {name:?}\n\
         description = \"track {name}: map {map_file}\"\n\
         vehicle = \"f1tenth\"\n\n\
         [map]\nformat = \"ros\"\nfile = {map_file:?}\n\n\
         [goal]\nx = {}\ny = {}\nyaw = {}\n",
        goal.x, goal.y, goal.yaw
    );
    if let Some(p) = start {
        s.push_str(&format!("\n[start]\nx = {}\ny = {}\nyaw = {}\n", p.x, p.y, p.yaw));
    }
    s
}

/// The scene with the map at `yaml` (where it lies now) and `goal`: errors name the goal when it is
/// off the map or in a wall, and the map otherwise.
pub fn scene_for(name: &str, yaml: &Path, goal: &Pose) -> Result<Scene, TrackError> {
    let abs = std::path::absolute(yaml).map_err(|e| TrackError::io(yaml, e))?;
    let text = scene_toml(name, &abs.display().to_string(), goal, None);
    let goal_text = format!("({:.3}, {:.3}, {:.3})", goal.x, goal.y, goal.yaw);
    Scene::from_toml(&text, &abs.with_extension("scene.toml")).map_err(|e| match e {
        SceneError::Invalid { msg, .. } if msg.contains("goal") => TrackError::Goal { goal: goal_text, why: goal_why(&msg) },
        SceneError::Map { source, .. } => TrackError::Map { path: yaml.display().to_string(), why: source.to_string() },
        other => TrackError::Map { path: yaml.display().to_string(), why: other.to_string() },
    })
}

fn goal_why(msg: &str) -> String {
    if msg.contains("outside the bounds") {
        format!("{msg}: it is off the map (the bounds are the grid's extent); give the goal in the map frame, metres")
    } else {
        format!("{msg}: the car standing at the goal would touch a wall; move the goal into free space")
    }
}

/// What the route check found.
#[derive(Debug, Clone, serde::Serialize)]
pub struct RouteCheck {
    /// The free area connected to the goal (m^2).
    pub navigable_m2: f64,
    /// The map's largest connected free area (m^2).
    pub largest_free_m2: f64,
    /// Starts tried and Hybrid A* routes found.
    pub tried: usize,
    pub routes: usize,
}

/// The car can reach the goal from the map's free space: the goal's free region is the map's main
/// one (not a pocket cut off by walls), and Hybrid A* finds a route from some of `ROUTE_TRIES` starts
/// drawn over it (seeded).
pub fn check_route(scene: &Scene, seed: u64) -> Result<RouteCheck, TrackError> {
    let goal_text = format!("({:.3}, {:.3}, {:.3})", scene.goal.x, scene.goal.y, scene.goal.yaw);
    let nav = Navigable::new(scene, GRID_M, START_MARGIN_M).map_err(|e| match e {
        NavigableError::GoalNotFree => TrackError::Goal {
            goal: goal_text.clone(),
            why: "lies in or within the car's half width of a wall: move it into free space".into(),
        },
        other => TrackError::NoRoute(other.to_string()),
    })?;
    let largest = largest_free_area(scene, GRID_M).map_err(|e| TrackError::NoRoute(e.to_string()))?;
    let area = nav.area();
    if area < MIN_AREA_SHARE * largest {
        return Err(TrackError::NoRoute(format!(
            "the free space around the goal {goal_text} is {area:.2} m^2, walled off from the map's largest free area \
             ({largest:.2} m^2): no free route leads from there to the goal; move the goal or open the map"
        )));
    }
    let planner = HybridAStar::new(scene, HybridAStarConfig::default()).map_err(|e| TrackError::NoRoute(e.to_string()))?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut routes = 0;
    for _ in 0..ROUTE_TRIES {
        let start = nav.sample(&mut rng).map_err(|e| TrackError::NoRoute(format!("no start pose in the goal's free area: {e}")))?;
        if planner.plan(&start).is_ok() {
            routes += 1;
            break;
        }
    }
    if routes == 0 {
        return Err(TrackError::NoRoute(format!(
            "Hybrid A* found no route to the goal {goal_text} from any of {ROUTE_TRIES} starts drawn over its free area \
             ({area:.2} m^2): the passages are too narrow for the car to turn, or the goal faces a wall"
        )));
    }
    Ok(RouteCheck { navigable_m2: area, largest_free_m2: largest, tried: ROUTE_TRIES, routes })
}

/// A start for the scene's demo: of 32 poses drawn over the navigable area (seeded), the farthest
/// from the goal.
pub fn choose_start(scene: &Scene, seed: u64) -> Result<Pose, TrackError> {
    let nav = Navigable::new(scene, GRID_M, START_MARGIN_M).map_err(|e| TrackError::NoRoute(e.to_string()))?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut best: Option<(f64, Pose)> = None;
    for _ in 0..32 {
        let p = nav.sample(&mut rng).map_err(|e| TrackError::NoRoute(e.to_string()))?;
        let d = (p.x - scene.goal.x).hypot(p.y - scene.goal.y);
        if best.is_none_or(|(b, _)| d > b) {
            best = Some((d, p));
        }
    }
    best.map(|(_, p)| p).ok_or_else(|| TrackError::NoRoute("no start pose in the goal's free area".into()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::PathBuf;

    /// A map_server map in `dir`: `w` x `h` cells of 0.05 m, free (254) except where `wall` says so.
    fn write_map(dir: &Path, name: &str, resolution: &str, w: usize, h: usize, wall: impl Fn(usize, usize) -> bool) -> PathBuf {
        let mut pgm = format!("P5\n{w} {h}\n255\n").into_bytes();
        for row in 0..h {
            for col in 0..w {
                // PGM rows run from the top of the map down.
                pgm.push(if wall(col, h - 1 - row) { 0 } else { 254 });
            }
        }
        std::fs::write(dir.join(format!("{name}.pgm")), pgm).unwrap();
        let yaml = dir.join(format!("{name}.yaml"));
        std::fs::write(
            &yaml,
            format!("image: {name}.pgm\nresolution: {resolution}\norigin: [0.0, 0.0, 0.0]\nnegate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n"),
        )
        .unwrap();
        yaml
    }

    /// A 4 m x 3 m room with a 1-cell border wall; `inner` adds walls.
    fn room(dir: &Path, name: &str, inner: impl Fn(usize, usize) -> bool) -> PathBuf {
        write_map(dir, name, "0.05", 80, 60, |c, r| c == 0 || r == 0 || c == 79 || r == 59 || inner(c, r))
    }

    #[test]
    fn a_goal_in_free_space_with_a_route_passes() {
        let dir = tempfile::tempdir().unwrap();
        let yaml = room(dir.path(), "room", |_, _| false);
        let scene = scene_for("room", &yaml, &Pose::new(3.0, 1.5, 0.0)).unwrap();
        let r = check_route(&scene, 0).unwrap();
        assert!(r.routes >= 1 && r.navigable_m2 > 5.0, "{r:?}");
    }

    #[test]
    fn a_goal_off_the_map_or_in_a_wall_is_refused_with_the_reason() {
        let dir = tempfile::tempdir().unwrap();
        let yaml = room(dir.path(), "room", |c, r| (38..42).contains(&c) && r < 40);
        let e = scene_for("room", &yaml, &Pose::new(9.0, 1.5, 0.0)).unwrap_err().to_string();
        assert!(e.starts_with("goal (9.000") && e.contains("off the map"), "{e}");
        let e = scene_for("room", &yaml, &Pose::new(2.0, 1.0, 0.0)).unwrap_err().to_string();
        assert!(e.starts_with("goal (2.000") && e.contains("wall"), "{e}");
    }

    #[test]
    fn a_goal_walled_off_from_the_free_space_has_no_route() {
        let dir = tempfile::tempdir().unwrap();
        // A closed 1 m x 1 m cell in the room's corner holds the goal.
        let yaml = room(dir.path(), "room", |c, r| (c == 60 && r >= 40) || (r == 40 && c >= 60));
        let scene = scene_for("room", &yaml, &Pose::new(3.45, 2.45, 0.0)).unwrap();
        let e = check_route(&scene, 0).unwrap_err().to_string();
        assert!(e.starts_with("no route to the goal") && e.contains("walled off"), "{e}");
    }

    #[test]
    fn an_unreadable_image_or_a_bad_resolution_is_a_map_error() {
        let dir = tempfile::tempdir().unwrap();
        let yaml = room(dir.path(), "room", |_, _| false);
        std::fs::write(dir.path().join("room.pgm"), b"P5\nnot an image").unwrap();
        let e = load_map(&yaml).unwrap_err().to_string();
        assert!(e.starts_with("map ") && e.contains("room.pgm"), "{e}");
        std::fs::remove_file(dir.path().join("room.pgm")).unwrap();
        let e = load_map(&yaml).unwrap_err().to_string();
        assert!(e.contains("does not exist") && e.contains("room.pgm"), "{e}");
        for res in ["0", "-0.05"] {
            let yaml = write_map(dir.path(), "bad", res, 10, 10, |_, _| false);
            let e = load_map(&yaml).unwrap_err().to_string();
            assert!(e.contains("resolution must be a positive number"), "{res}: {e}");
        }
        let e = load_map(&dir.path().join("none.yaml")).unwrap_err().to_string();
        assert!(e.contains("no such file"), "{e}");
    }
}
