//! The `rstp-onboard track` binary end to end: exit codes, JSON on stdout, messages on stderr.

use std::path::Path;
use std::process::Command;

const BIN: &str = env!("CARGO_BIN_EXE_rstp-onboard");

/// A scene with an empty-ish TPCAP map (one far-away block) and a 1 m straight trajectory.
fn setup(dir: &Path) {
    std::fs::write(dir.join("map.csv"), "0,0,0,1,0,0,1,4,10,10,11,10,11,11,10,11\n").unwrap();
    std::fs::write(
        dir.join("scene.toml"),
        "name = \"cli\"\nvehicle = \"f1tenth\"\n[map]\nformat = \"tpcap\"\nfile = \"map.csv\"\n\
         [goal]\nx = 1.0\ny = 0.0\nyaw = 0.0\n[bounds]\nx_min = -2.0\ny_min = -2.0\nx_max = 12.0\ny_max = 12.0\n",
    )
    .unwrap();
    // 1 s at 1 m/s^2 then 1 s at -1 m/s^2: 1 m, sampled at 0.1 s (v = edge displacement / dt).
    let mut pts = vec![];
    for j in 0..=20 {
        let t = j as f64 * 0.1;
        let x = if t <= 1.0 { 0.5 * t * t } else { 0.5 + (t - 1.0) - 0.5 * (t - 1.0).powi(2) };
        pts.push((t, x));
    }
    let json: Vec<String> = pts
        .iter()
        .enumerate()
        .map(|(j, &(t, x))| {
            let v = if j + 1 < pts.len() { (pts[j + 1].1 - x) / 0.1 } else { 0.0 };
            format!("{{\"t\": {t}, \"x\": {x}, \"y\": 0.0, \"yaw\": 0.0, \"v\": {v}}}")
        })
        .collect();
    std::fs::write(dir.join("traj.json"), format!("{{\"trajectory\": [{}]}}", json.join(","))).unwrap();
}

fn track(dir: &Path, extra: &[&str]) -> std::process::Output {
    Command::new(BIN)
        .arg("track")
        .arg("--scene")
        .arg(dir.join("scene.toml"))
        .args(extra)
        .env("RUST_LOG", "warn")
        .output()
        .unwrap()
}

#[test]
fn json_run_exits_zero_and_prints_the_report() {
    let dir = tempfile::tempdir().unwrap();
    setup(dir.path());
    let traj = dir.path().join("traj.json");
    let out = track(dir.path(), &["--trajectory", traj.to_str().unwrap(), "--json", "--noise", "0.01", "--seed", "3"]);
    assert!(out.status.success(), "stderr: {}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    for key in ["reached_goal", "collision", "min_clearance_m", "tracking_error_m", "duration_s"] {
        assert!(v.get(key).is_some(), "missing {key}");
    }
    assert_eq!(v["reached_goal"], true);
    assert!(v["collision"].is_null());
    assert_eq!(v["noise"]["sigma_xy"], 0.01);
    assert_eq!(v["noise"]["sigma_yaw"], 0.01);
}

#[test]
fn text_run_and_unreached_goal_still_exit_zero() {
    let dir = tempfile::tempdir().unwrap();
    setup(dir.path());
    let traj = dir.path().join("traj.json");
    let out = track(dir.path(), &["--trajectory", traj.to_str().unwrap(), "--timeout", "0.5"]);
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("reached goal: NO") && text.contains("timed out"), "{text}");
}

#[test]
fn bad_input_exits_non_zero_with_a_message() {
    let dir = tempfile::tempdir().unwrap();
    setup(dir.path());
    let out = track(dir.path(), &["--trajectory", dir.path().join("missing.json").to_str().unwrap()]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("missing.json"), "{err}");
    std::fs::write(dir.path().join("bad.json"), "{\"trajectory\": [1, 2").unwrap();
    let out = track(dir.path(), &["--trajectory", dir.path().join("bad.json").to_str().unwrap()]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("malformed"));
    let out = track(dir.path(), &["--trajectory"]);
    assert!(!out.status.success());
}
