//! The paper's test sets (§IV-A): `D_A`, 1045 start poses drawn uniformly over the navigable area
//! with a fixed seed, and `D_C`, 79 of them whose routes conflict with the moving boxes of the
//! composed scenes CS_1 / CS_2. Written as JSON files that the evaluation reads.
//!
//! A route conflicts with a box when the Hybrid A* reference path from the start, driven at a
//! nominal speed, passes within `conflict_distance` of the box while the box is there (time window
//! of ± `time_window` s around the nominal passing time, to allow for the planner driving
//! faster or slower).

use crate::classical::hybrid_astar::{HybridAStar, HybridAStarConfig};
use crate::classical::reference_path::PathPoint;
use crate::data::navigable::Navigable;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use rstp_proto::geometry::footprint_box_clearance;
use rstp_proto::{Pose, Scene};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// A start set.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TestSet {
    pub format: String,
    pub name: String,
    pub description: String,
    pub scene: String,
    pub goal: Pose,
    pub seed: u64,
    pub poses: Vec<Pose>,
    /// For D_C: the composed scenes each pose conflicts in (same order as `poses`).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub conflicts: Vec<Vec<String>>,
    /// For a scene family's start sets (`rstp-server scene random`): why a start is physically
    /// hopeless (a box reaches the car standing there within a second, or the boxes that come to
    /// rest cut every route to the goal), `None` for a fair start (same order as `poses`). The
    /// evaluation reports hopeless starts apart.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub hopeless: Vec<Option<String>>,
}

#[derive(Debug, thiserror::Error)]
pub enum TestSetError {
    #[error("{path}: {msg}")]
    Io { path: String, msg: String },
    #[error("{0}")]
    Scene(String),
    #[error("only {got} of the {want} poses conflict with the composed scenes' boxes and start clear of them")]
    TooFewConflicts { got: usize, want: usize },
}

/// Settings of the conflict test.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ConflictSettings {
    pub nominal_speed: f64,
    pub time_window: f64,
    pub conflict_distance: f64,
    /// A D_C start must be at least this far from every box of every composed scene at t = 0 (the
    /// footprint clearance D_A keeps from the map): a start inside a box, or touching it, is
    /// already a collision, which no planner can undo, so it tests nothing.
    #[serde(default = "default_start_margin")]
    pub start_margin: f64,
}

fn default_start_margin() -> f64 {
    0.05
}

impl Default for ConflictSettings {
    fn default() -> Self {
        Self { nominal_speed: 0.8, time_window: 2.0, conflict_distance: 0.3, start_margin: default_start_margin() }
    }
}

/// The footprint clearance of `start` from the nearest box of `scenes` at t = 0 (infinity without boxes).
pub fn start_box_clearance(scenes: &[Scene], start: &Pose) -> f64 {
    scenes
        .iter()
        .flat_map(|scene| {
            scene.obstacles.iter().map(move |b| {
                footprint_box_clearance(&scene.vehicle, start, &b.pose_at(0.0), b.length, b.width)
            })
        })
        .fold(f64::INFINITY, f64::min)
}

/// Draw `n` start poses uniformly over the navigable area of `scene` (position and heading).
pub fn generate_d_a(scene: &Scene, n: usize, seed: u64, margin: f64) -> Result<TestSet, TestSetError> {
    let nav = Navigable::new(scene, 0.05, margin).map_err(|e| TestSetError::Scene(e.to_string()))?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let poses = (0..n).map(|_| nav.sample(&mut rng)).collect::<Result<Vec<_>, _>>().map_err(|e| TestSetError::Scene(e.to_string()))?;
    Ok(TestSet {
        format: "rstp-starts/1".into(),
        name: "D_A".into(),
        description: format!(
            "{n} start poses uniform over the navigable area of {} (footprint clearance > {margin} m), seed {seed}",
            scene.name
        ),
        scene: scene.name.clone(),
        goal: scene.goal,
        seed,
        poses,
        conflicts: vec![],
        hopeless: vec![],
    })
}

/// Arc length (m) at every point of a path.
pub fn arc_lengths(pts: &[PathPoint]) -> Vec<f64> {
    std::iter::once(0.0)
        .chain(pts.windows(2).scan(0.0, |acc, w| {
            *acc += (w[1].x - w[0].x).hypot(w[1].y - w[0].y);
            Some(*acc)
        }))
        .collect()
}

/// The boxes of `scene` (indices) that the route `pts` (arc lengths `arcs`), driven at the
/// nominal speed, meets: it passes within `conflict_distance` of the box while the box is there.
pub fn route_conflicts(pts: &[PathPoint], arcs: &[f64], scene: &Scene, s: &ConflictSettings) -> Vec<usize> {
    let mut hits = Vec::new();
    for (i, b) in scene.obstacles.iter().enumerate() {
        'path: for (k, p) in pts.iter().enumerate().step_by(5) {
            let t_pass = arcs[k] / s.nominal_speed;
            let mut t = (t_pass - s.time_window).max(0.0);
            while t <= t_pass + s.time_window {
                let c = b.pose_at(t);
                if footprint_box_clearance(&scene.vehicle, &p.pose(), &c, b.length, b.width) < s.conflict_distance {
                    hits.push(i);
                    break 'path;
                }
                t += 0.25;
            }
        }
    }
    hits
}

/// Which of `scenes` (composed scenes with moving boxes) the route from `start` conflicts in.
pub fn conflicts(planner: &HybridAStar, scenes: &[Scene], start: &Pose, s: &ConflictSettings) -> Vec<String> {
    let Ok(result) = planner.plan(start) else { return vec![] };
    let pts = &result.path.points;
    let arcs = arc_lengths(pts);
    scenes.iter().filter(|scene| !route_conflicts(pts, &arcs, scene, s).is_empty()).map(|scene| scene.name.clone()).collect()
}

/// Pick `n` poses of `d_a` whose routes conflict with the boxes of `scenes` and that start clear of
/// every box (`start_margin`; seeded choice).
pub fn select_d_c(
    static_scene: &Scene,
    d_a: &TestSet,
    scenes: &[Scene],
    n: usize,
    seed: u64,
    settings: &ConflictSettings,
) -> Result<TestSet, TestSetError> {
    // No wall-clock limit (deterministic on a loaded machine); the expansion limit bounds it.
    let cfg = HybridAStarConfig { time_limit_s: 0.0, ..HybridAStarConfig::default() };
    let planner = HybridAStar::new(static_scene, cfg).map_err(|e| TestSetError::Scene(e.to_string()))?;
    let hits: Vec<Vec<String>> = d_a.poses.par_iter().map(|p| conflicts(&planner, scenes, p, settings)).collect();
    let mut candidates: Vec<usize> = (0..d_a.poses.len()).filter(|&i| !hits[i].is_empty()).collect();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    candidates.shuffle(&mut rng);
    // The starts too close to a box are skipped after the shuffle, so the set keeps the valid
    // poses of a selection without the margin and replaces the others with the next in line.
    let valid: Vec<usize> = candidates
        .into_iter()
        .filter(|&i| start_box_clearance(scenes, &d_a.poses[i]) >= settings.start_margin)
        .collect();
    if valid.len() < n {
        return Err(TestSetError::TooFewConflicts { got: valid.len(), want: n });
    }
    let mut chosen: Vec<usize> = valid[..n].to_vec();
    chosen.sort_unstable();
    let names: Vec<&str> = scenes.iter().map(|s| s.name.as_str()).collect();
    Ok(TestSet {
        format: "rstp-starts/1".into(),
        name: "D_C".into(),
        description: format!(
            "{n} poses of D_A whose Hybrid A* routes at {} m/s pass within {} m of the moving box of {} within ±{} s, \
             starting at least {} m clear of every box at t = 0 (seed {seed})",
            settings.nominal_speed,
            settings.conflict_distance,
            names.join(" or "),
            settings.time_window,
            settings.start_margin
        ),
        scene: static_scene.name.clone(),
        goal: static_scene.goal,
        seed,
        poses: chosen.iter().map(|&i| d_a.poses[i]).collect(),
        conflicts: chosen.iter().map(|&i| hits[i].clone()).collect(),
        hopeless: vec![],
    })
}

impl TestSet {
    /// Why start `i` is physically hopeless (`None`: a fair start, or a set without the flags).
    pub fn hopeless_reason(&self, i: usize) -> Option<&str> {
        self.hopeless.get(i).and_then(|h| h.as_deref())
    }

    pub fn save(&self, path: &Path) -> Result<(), TestSetError> {
        let io = |msg: String| TestSetError::Io { path: path.display().to_string(), msg };
        let json = serde_json::to_string_pretty(self).map_err(|e| io(e.to_string()))?;
        std::fs::write(path, json).map_err(|e| io(e.to_string()))
    }

    pub fn load(path: &Path) -> Result<Self, TestSetError> {
        let io = |msg: String| TestSetError::Io { path: path.display().to_string(), msg };
        let text = std::fs::read_to_string(path).map_err(|e| io(e.to_string()))?;
        let set: TestSet = serde_json::from_str(&text).map_err(|e| io(format!("not a start-set JSON file: {e}")))?;
        if let Some(i) = set.poses.iter().position(|p| !p.is_finite()) {
            return Err(io(format!("pose {i} is not finite")));
        }
        if !set.hopeless.is_empty() && set.hopeless.len() != set.poses.len() {
            return Err(io(format!("{} hopeless flags for {} poses (one per pose, null for a fair start)", set.hopeless.len(), set.poses.len())));
        }
        Ok(set)
    }
}

/// The poses of a start-set file.
pub fn load_poses(path: &Path) -> Result<Vec<Pose>, TestSetError> {
    Ok(TestSet::load(path)?.poses)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scene(name: &str) -> Scene {
        Scene::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenes").join(name)).unwrap()
    }

    #[test]
    fn d_a_is_seeded_free_and_roundtrips() {
        let ss = scene("ss.toml");
        let a = generate_d_a(&ss, 50, 3, 0.05).unwrap();
        let b = generate_d_a(&ss, 50, 3, 0.05).unwrap();
        assert_eq!(a, b);
        assert_ne!(a.poses, generate_d_a(&ss, 50, 4, 0.05).unwrap().poses);
        let world = ss.static_world().unwrap();
        assert!(a.poses.iter().all(|p| world.clearance(&ss.vehicle, p, 1.0) > 0.05));
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("d_a.json");
        a.save(&f).unwrap();
        assert_eq!(TestSet::load(&f).unwrap(), a);
        std::fs::write(&f, "{\"poses\": 3}").unwrap();
        assert!(TestSet::load(&f).unwrap_err().to_string().contains("not a start-set"));
    }

    #[test]
    fn a_route_through_the_middle_corridor_conflicts_with_cs1() {
        let ss = scene("ss.toml");
        let cs = [scene("cs1.toml"), scene("cs2.toml")];
        let planner = HybridAStar::new(&ss, HybridAStarConfig::default()).unwrap();
        // From the right end of the middle corridor, heading west, the car drives where the CS_1
        // box drives, at the same time.
        let hits = conflicts(&planner, &cs, &Pose::new(2.9, 1.3, std::f64::consts::PI), &ConflictSettings::default());
        assert!(hits.contains(&"CS_1".to_string()), "{hits:?}");
        // From right next to the goal the route never meets either box.
        let goal = ss.goal;
        let near = Pose::new(goal.x - 0.5, goal.y, goal.yaw);
        assert!(conflicts(&planner, &cs, &near, &ConflictSettings::default()).is_empty());
    }

    #[test]
    fn d_c_starts_are_clear_of_every_box_at_t0() {
        let cs = [scene("cs1.toml"), scene("cs2.toml")];
        // Right on CS_1's box at t = 0 (its centre) and beside it.
        assert_eq!(start_box_clearance(&cs, &Pose::new(3.5, 1.2, 0.0)), 0.0);
        let beside = start_box_clearance(&cs, &Pose::new(1.0, 0.3, 0.0));
        assert!(beside > 1.0, "{beside}");
        // The checked-in D_C keeps the margin in both composed scenes.
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
        let d_c = TestSet::load(&root.join("data/test_sets/d_c.json")).unwrap();
        let margin = ConflictSettings::default().start_margin;
        for (i, p) in d_c.poses.iter().enumerate() {
            let c = start_box_clearance(&cs, p);
            assert!(c >= margin, "D_C[{i}] ({}, {}) is {c:.3} m from a box at t = 0", p.x, p.y);
        }
        assert_eq!(d_c.poses.len(), 79);
    }
}
