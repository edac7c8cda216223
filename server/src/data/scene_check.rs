//! `rstp-server scene check FILE`: load a scene and report what is wrong, or a summary and
//! warnings when it is usable.

use rstp_proto::scene::SceneError;
use rstp_proto::Scene;
use std::path::Path;

/// What a scene check found.
#[derive(Debug, serde::Serialize)]
pub struct SceneReport {
    pub name: String,
    pub polygons: usize,
    pub bounds: [f64; 4],
    pub goal: [f64; 3],
    pub moving_obstacles: usize,
    pub map_sha256: String,
    /// Things that do not make the scene unusable but deserve a look.
    pub warnings: Vec<String>,
}

/// Load and validate a scene. Errors say what to fix (missing file, open polygon, goal inside an
/// obstacle, empty bounds, unknown vehicle, ...).
pub fn check_scene(path: &Path) -> Result<SceneReport, SceneError> {
    let scene = Scene::load(path)?;
    let mut warnings = Vec::new();
    if let Ok(world) = scene.static_world() {
        for (i, o) in scene.obstacles.iter().enumerate() {
            // Sample the box's motion every 0.05 s: a box that drives through a wall is most likely
            // a wrong heading.
            let steps = ((o.t_end - o.t_start).max(0.0) / 0.05).ceil() as usize;
            for k in 0..=steps {
                let t = o.t_start + k as f64 * 0.05;
                let c = o.pose_at(t);
                if world.box_clearance(&c, o.length, o.width, 0.01) <= 0.0 {
                    warnings.push(format!(
                        "moving obstacle {i} overlaps the static map at t = {t:.2} s at ({:.2}, {:.2}): check its heading",
                        c.x, c.y
                    ));
                    break;
                }
                if !scene.bounds.contains(c.x, c.y) {
                    warnings.push(format!("moving obstacle {i} leaves the bounds at t = {t:.2} s"));
                    break;
                }
            }
        }
    }
    if scene.start.is_none() {
        warnings.push("no [start] pose: the demo needs one (planning and tracking commands take --start)".into());
    }
    let b = scene.bounds;
    Ok(SceneReport {
        name: scene.name.clone(),
        polygons: scene.map.polygons.len(),
        bounds: [b.x_min, b.y_min, b.x_max, b.y_max],
        goal: [scene.goal.x, scene.goal.y, scene.goal.yaw],
        moving_obstacles: scene.obstacles.len(),
        map_sha256: scene.map_sha256.clone(),
        warnings,
    })
}
