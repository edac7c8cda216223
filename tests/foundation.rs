//! Foundation: every shipped scene passes `rstp-server scene check`, broken scenes are refused with
//! a message that says what is wrong, and the composed scenes' boxes cross free space.

use rstp_tests::{repo, run, scene, text};
use std::fs;

const GOAL: &str = "[goal]\nx = 2.791950225830078\ny = 3.3725085258483887\nyaw = -0.08930157590531652\n";

fn write_scene(dir: &std::path::Path, name: &str, body: &str) -> std::path::PathBuf {
    let p = dir.join(name);
    fs::write(&p, body).unwrap();
    p
}

fn lab_map() -> String {
    repo().join("maps/map414diffuser.csv").display().to_string()
}

#[test]
fn shipped_scenes_pass_scene_check_without_warnings() {
    let mut files: Vec<String> = fs::read_dir(repo().join("scenes"))
        .unwrap()
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|x| x == "toml"))
        .map(|p| p.display().to_string())
        .collect();
    files.sort();
    assert!(files.len() >= 3, "the SS, CS_1 and CS_2 scenes must be shipped: {files:?}");
    let mut args = vec!["scene", "check", "--json"];
    args.extend(files.iter().map(String::as_str));
    let out = run("rstp-server", "rstp-server", &args);
    let (stdout, stderr) = text(&out);
    assert!(out.status.success(), "scene check failed:\n{stdout}\n{stderr}");
    for line in stdout.lines() {
        let v: serde_json::Value = serde_json::from_str(line).unwrap();
        assert!(v.get("error").is_none(), "{line}");
        let warnings = v["warnings"].as_array().unwrap();
        // A moving box that drives through a wall is a wrong scene; a missing start is fine.
        assert!(
            warnings.iter().all(|w| !w.as_str().unwrap().contains("overlaps the static map")),
            "{line}"
        );
    }
    let names: Vec<String> = stdout
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()["name"].as_str().unwrap().to_string())
        .collect();
    for n in ["SS", "CS_1", "CS_2"] {
        assert!(names.iter().any(|x| x == n), "scene {n} missing from {names:?}");
    }
}

#[test]
fn composed_scenes_have_the_papers_boxes() {
    for (file, x, y, t_end) in [("cs1.toml", 3.5, 1.2, 7.1), ("cs2.toml", 3.5, 2.0, 5.3)] {
        let s = rstp_proto::Scene::load(&scene(file)).unwrap();
        assert_eq!(s.obstacles.len(), 1);
        let b = s.obstacles[0];
        assert_eq!((b.length, b.width, b.speed), (0.6, 0.4, 0.4));
        assert_eq!((b.x, b.y, b.t_end), (x, y, t_end));
        // It moves into the free space on the car's route: its end point is inside the bounds,
        // left of its start, in the middle corridor (y 0.85 ... 1.9).
        let end = b.pose_at(b.t_end);
        assert!(end.x < b.x - 1.5 && (0.85..1.9).contains(&end.y), "{file}: ends at {end:?}");
        let world = s.static_world().unwrap();
        for k in 0..=100 {
            let c = b.pose_at(b.t_end * k as f64 / 100.0);
            assert!(world.box_clearance(&c, b.length, b.width, 1.0) > 0.0, "{file}: box hits a wall at {c:?}");
        }
    }
}

#[test]
fn the_three_box_scene_keeps_its_boxes_in_free_space_and_apart() {
    // CS_3 (ours): a box in each of the bottom corridor, the right passage and the top region,
    // none of them CS_1's or CS_2's; the planner composes one DyM term per box.
    let s = rstp_proto::Scene::load(&scene("cs3.toml")).unwrap();
    assert_eq!(s.name, "CS_3");
    assert_eq!(s.obstacles.len(), 3);
    let world = s.static_world().unwrap();
    // CS_1's and CS_2's boxes, as their scene files have them.
    let paper: Vec<rstp_proto::MovingBox> =
        ["cs1.toml", "cs2.toml"].iter().map(|f| rstp_proto::Scene::load(&scene(f)).unwrap().obstacles[0]).collect();
    for b in &s.obstacles {
        assert_eq!((b.length, b.width), (0.6, 0.4), "the box size DyM was trained with");
        let like = |p: &rstp_proto::MovingBox| {
            (b.x - p.x).hypot(b.y - p.y) < 0.5 && rstp_proto::pose::wrap_angle(b.yaw - p.yaw).abs() < 0.5
        };
        assert!(!paper.iter().any(like), "{b:?} is like a paper box");
        assert!(b.speed > 0.0 && b.t_end > b.t_start, "{b:?} must move");
    }
    let t_end = s.obstacles_end_time();
    for k in 0..=200 {
        let t = t_end * k as f64 / 200.0;
        let at: Vec<_> = s.obstacles.iter().map(|b| b.pose_at(t)).collect();
        for (b, c) in s.obstacles.iter().zip(&at) {
            assert!(world.box_clearance(c, b.length, b.width, 1.0) > 0.0, "box hits a wall at {c:?}, t = {t}");
        }
        // The boxes never touch each other: each lies within 0.361 m (half its diagonal) of its
        // centre, so centres more than 0.75 m apart keep them apart.
        for i in 0..at.len() {
            for j in i + 1..at.len() {
                let d = (at[i].x - at[j].x).hypot(at[i].y - at[j].y);
                assert!(d > 0.75, "boxes {i} and {j} come {d:.2} m apart at t = {t}");
            }
        }
    }
    // The default start is in the bottom corridor, ahead of the bottom box.
    let start = s.start.unwrap();
    let b0 = s.obstacles[0].pose_at(0.0);
    assert!(start.x > b0.x + 0.5 && (start.y - b0.y).abs() < 0.2, "{start:?}");
}

fn check_fails_with(body: &str, expected: &str) {
    let dir = tempfile::tempdir().unwrap();
    let p = write_scene(dir.path(), "bad.toml", body);
    let out = run("rstp-server", "rstp-server", &["scene", "check", p.to_str().unwrap()]);
    let (stdout, stderr) = text(&out);
    assert_eq!(out.status.code(), Some(1), "a broken scene must fail: {stdout} {stderr}");
    assert!(stderr.contains(expected), "expected {expected:?} in the message, got: {stderr}");
}

#[test]
fn broken_scenes_are_rejected_with_a_clear_message() {
    let header = |map: &str| format!("name = \"bad\"\nvehicle = \"f1tenth\"\n[map]\nformat = \"tpcap\"\nfile = \"{map}\"\n");
    // Missing map file.
    check_fails_with(&format!("{}{GOAL}", header("/nonexistent/map.csv")), "does not exist");
    // Open polygon: an obstacle with two vertices.
    let dir = tempfile::tempdir().unwrap();
    let open = dir.path().join("open.csv");
    fs::write(&open, "0,0,0,3,3,0,1,2,1,1,2,2").unwrap();
    check_fails_with(&format!("{}{GOAL}", header(open.to_str().unwrap())), "open or degenerate");
    // Goal inside an obstacle: the free-standing box of the lab map (x 0.6-1.5, y 3.0-3.45).
    check_fails_with(
        &format!("{}[goal]\nx = 1.0\ny = 3.2\nyaw = 0.0\n", header(&lab_map())),
        "inside an obstacle",
    );
    // Empty bounds.
    check_fails_with(
        &format!("{}{GOAL}[bounds]\nx_min = 2.0\nx_max = 1.0\ny_min = 0.0\ny_max = 5.0\n", header(&lab_map())),
        "bounds are empty",
    );
    // Unknown vehicle.
    check_fails_with(
        &GOAL.to_string().replace("[goal]", &format!("{}[goal]", header(&lab_map()).replace("f1tenth", "monster_truck"))),
        "unknown vehicle",
    );
    // Malformed TOML and a moving box with a negative size.
    check_fails_with("name = \"bad\"\nvehicle = ", "not valid");
    check_fails_with(
        &format!(
            "{}{GOAL}[[obstacles]]\nlength = -0.6\nwidth = 0.4\nx = 3.5\ny = 1.2\nyaw = 0.0\nspeed = 0.4\nt_end = 7.1\n",
            header(&lab_map())
        ),
        "length and width must be positive",
    );
    // Absurd numbers: named with their value and range (a standing box until 1e308 made the check
    // run for ever; a 1e308 m box and a 1e200 m wheelbase passed).
    let box_with = |f: &str| {
        format!(
            "{}{GOAL}[[obstacles]]\nlength = 0.6\nwidth = 0.4\nx = 3.5\ny = 1.2\nyaw = 0.0\nspeed = 0.4\nt_end = 7.1\n{f}\n",
            header(&lab_map())
        )
    };
    let started = std::time::Instant::now();
    check_fails_with(
        &box_with("").replace("speed = 0.4", "speed = 0.0").replace("t_end = 7.1", "t_end = 1e308"),
        "obstacle 0: t_end = 1e308 is out of range: allowed -3600 ..= 3600 s",
    );
    assert!(started.elapsed().as_secs() < 20, "{:?}", started.elapsed());
    check_fails_with(&box_with("").replace("length = 0.6", "length = 1e308"), "obstacle 0: length = 1e308 is out of range");
    let inline = "[vehicle]\nname = \"big\"\nwheelbase = 1e200\nfront_overhang = 0.13\nrear_overhang = 0.15\nwidth = 0.25\nmax_steer = 0.4\nmax_steer_rate = 3.2\nmax_accel = 2.0\nmin_speed = -2.5\nmax_speed = 2.5\n";
    check_fails_with(
        &format!("{}{GOAL}", header(&lab_map()).replace("vehicle = \"f1tenth\"\n", "").replace("[map]", &format!("{inline}[map]"))),
        "vehicle big: wheelbase = 1e200 is out of range",
    );
    // A directory as the map, and a NaN in the TPCAP header (it was blamed on the start).
    check_fails_with(&format!("{}{GOAL}", header(dir.path().to_str().unwrap())), "is a directory, not a file");
    let nan = dir.path().join("nan.csv");
    let lab = fs::read_to_string(lab_map()).unwrap();
    fs::write(&nan, format!("NaN,{}", lab.split_once(',').unwrap().1)).unwrap();
    check_fails_with(&format!("{}{GOAL}", header(nan.to_str().unwrap())), "header field x0 is not a finite number");
}
