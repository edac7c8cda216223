//! `rstp-server scene check FILE`: load a scene and report what is wrong, or a summary and
//! warnings when it is usable.

use rstp_proto::scene::{Bounds, SceneError};
use rstp_proto::{MovingBox, Scene};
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

/// Step (s) of [`motion_samples`].
const SAMPLE_STEP_S: f64 = 0.05;
/// Most samples of one box's motion.
pub const MAX_MOTION_SAMPLES: usize = 20_000;

/// The times at which [`check_scene`] looks at a moving box: every 0.05 s while it moves, from
/// `t_start`, and no longer than it takes to cross the bounds (it has left them by then). A box
/// that stands still is looked at once, however late its `t_end`; at most
/// [`MAX_MOTION_SAMPLES`] (evenly spread over the motion when 0.05 s would take more).
pub fn motion_samples(o: &MovingBox, bounds: &Bounds) -> impl Iterator<Item = f64> {
    let duration = (o.t_end - o.t_start).max(0.0);
    let reach = bounds.width().hypot(bounds.height()) + o.radius();
    let moving = if o.moves() { duration.min(reach / o.speed) } else { 0.0 };
    let steps = (moving / SAMPLE_STEP_S).ceil();
    let (steps, dt) = if steps.is_finite() && steps <= MAX_MOTION_SAMPLES as f64 {
        (steps as usize, SAMPLE_STEP_S)
    } else {
        (MAX_MOTION_SAMPLES, moving / MAX_MOTION_SAMPLES as f64)
    };
    let t_start = o.t_start;
    (0..=steps).map(move |k| t_start + k as f64 * dt)
}

/// Load and validate a scene. Errors say what to fix (missing file, open polygon, goal inside an
/// obstacle, empty bounds, unknown vehicle, ...).
pub fn check_scene(path: &Path) -> Result<SceneReport, SceneError> {
    let scene = Scene::load(path)?;
    let mut warnings = Vec::new();
    if let Ok(world) = scene.static_world() {
        for (i, o) in scene.obstacles.iter().enumerate() {
            // Sample the box's motion: a box that drives through a wall is most likely a wrong
            // heading.
            for t in motion_samples(o, &scene.bounds) {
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_box_is_sampled_while_it_moves_and_not_for_its_whole_time() {
        let bounds = Bounds { x_min: -1.44, y_min: -1.49, x_max: 5.01, y_max: 5.86 };
        let b = MovingBox { length: 0.6, width: 0.4, x: 3.5, y: 1.2, yaw: std::f64::consts::PI, speed: 0.4, t_start: 0.0, t_end: 7.1 };
        // CS_1's box: every 0.05 s over its 7.1 s, as before.
        let t: Vec<f64> = motion_samples(&b, &bounds).collect();
        assert_eq!((t.len(), t[1]), (143, 0.05));
        // Standing until the latest time a scene may give (the sampling took time in t_end: a
        // standing box until 1e308 ran for ever): one look.
        assert_eq!(motion_samples(&MovingBox { speed: 0.0, t_end: 3600.0, ..b }, &bounds).count(), 1);
        assert_eq!(motion_samples(&MovingBox { speed: 0.0, t_end: 1e308, ..b }, &bounds).count(), 1);
        // Moving for an hour: only until it has crossed the bounds (10.1 m at 0.4 m/s).
        let n = motion_samples(&MovingBox { t_end: 3600.0, ..b }, &bounds).count();
        assert!((500..=520).contains(&n), "{n}");
        // Crawling: at most MAX_MOTION_SAMPLES + 1, over the whole motion.
        let crawl = MovingBox { speed: 1e-9, t_end: 1e308, ..b };
        let t: Vec<f64> = motion_samples(&crawl, &bounds).collect();
        assert_eq!(t.len(), MAX_MOTION_SAMPLES + 1);
        assert!(t.windows(2).all(|w| w[1] > w[0]) && *t.last().unwrap() <= 1e308);
    }

    #[test]
    fn a_standing_box_until_1e308_is_refused_within_seconds() {
        let dir = std::env::temp_dir().join(format!("rstp-scene-check-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let map = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../maps/map414diffuser.csv");
        let text = std::fs::read_to_string(std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenes/cs1.toml"))
            .unwrap()
            .replace("../maps/map414diffuser.csv", &map.display().to_string())
            .replace("speed = 0.4", "speed = 0.0")
            .replace("t_end = 7.1", "t_end = 1e308");
        let path = dir.join("hang.toml");
        std::fs::write(&path, text).unwrap();
        let (tx, rx) = std::sync::mpsc::channel();
        let p = path.clone();
        std::thread::spawn(move || tx.send(check_scene(&p).map(|_| ()).map_err(|e| e.to_string())));
        let got = rx.recv_timeout(std::time::Duration::from_secs(10)).expect("scene check still runs after 10 s");
        let e = got.unwrap_err();
        assert!(e.contains("t_end = 1e308 is out of range"), "{e}");
        std::fs::remove_dir_all(&dir).ok();
    }
}
