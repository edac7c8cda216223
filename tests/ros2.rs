//! The ROS 2 link of the car (`rstp-onboard run --backend ros2`) against an independent DDS:
//! Eclipse Cyclone DDS (PyPI `cyclonedds`, the DDS of rmw_cyclonedds_cpp) plays the F1TENTH stack
//! in `tests/f1tenth_stack.py` (a simulated car that publishes nav_msgs/Odometry on
//! `rt/pf/pose/odom` and drives ackermann_msgs/AckermannDriveStamped from `rt/drive`), and the
//! loop closes through a real `rstp-server serve` over a real mosquitto. Loopback only: both DDS
//! participants on 127.0.0.1 (no multicast), each test in a DDS domain of its own.

use rstp_proto::wire::{self, PlanRequest};
use rstp_tests::{bin, car_args, repo, scene, MqttProbe, Mosquitto, Proc};
use serde_json::Value;
use std::path::PathBuf;
use std::time::{Duration, Instant, SystemTime};

/// The planner of the closed loop (fast and deterministic, as in tests/mqtt.rs).
const PLANNER: &str = "hybrid-astar";

/// The car's speed cap in these runs (m/s).
const MAX_SPEED: f64 = 1.2;

/// The project's Python, with cyclonedds (scripts/install-deps.sh).
fn python() -> PathBuf {
    let p = repo().join(".venv/bin/python");
    let ok = std::process::Command::new(&p).args(["-c", "import cyclonedds"]).output().is_ok_and(|o| o.status.success());
    assert!(ok, "{} cannot import cyclonedds: run scripts/install-deps.sh", p.display());
    p
}

/// A DDS domain for test `k` of this process (apart from other test processes on the machine).
fn domain(k: u32) -> u32 {
    100 + (std::process::id() % 60) * 2 + k
}

fn wall() -> f64 {
    SystemTime::now().duration_since(SystemTime::UNIX_EPOCH).unwrap().as_secs_f64()
}

fn server(m: &Mosquitto) -> Proc {
    let args: Vec<String> = ["serve", "--broker", &m.url(), "--scene", &scene("cs1.toml").display().to_string(), "--planner", PLANNER]
        .iter()
        .map(|s| s.to_string())
        .collect();
    Proc::spawn("rstp-server", &bin("rstp-server", "rstp-server"), &args)
}

/// The F1TENTH stack's stand-in on DDS domain `domain`; its report goes to `out`.
fn stack(domain: u32, vehicle: &str, out: &std::path::Path, extra: &[&str]) -> Proc {
    let mut args: Vec<String> = [
        repo().join("tests/f1tenth_stack.py").display().to_string(),
        "--domain".into(),
        domain.to_string(),
        "--scene".into(),
        scene("cs1.toml").display().to_string(),
        "--vehicle".into(),
        vehicle.into(),
        "--out".into(),
        out.display().to_string(),
    ]
    .to_vec();
    args.extend(extra.iter().map(|s| s.to_string()));
    Proc::spawn("f1tenth_stack.py", &python(), &args)
}

fn onboard(m: &Mosquitto, domain: u32, vehicle: &str, extra: &[&str]) -> Proc {
    let (domain, max_speed) = (domain.to_string(), MAX_SPEED.to_string());
    let ros = ["--ros-domain-id", &domain, "--ros-localhost-only", "--ros-obstacles-topic", "/rstp/obstacles"];
    let flags: Vec<&str> = ros.iter().copied().chain(["--max-speed", &max_speed, "--timeout", "100"]).collect();
    let mut args = car_args(&m.url(), vehicle, "ros2", "cs1.toml", &flags);
    args.extend(extra.iter().map(|s| s.to_string()));
    Proc::spawn("rstp-onboard", &bin("rstp-onboard", "rstp-onboard"), &args)
}

/// Waits for the stand-in's event line `ev` on its stdout.
fn wait_event(p: &mut Proc, ev: &str, timeout: Duration) -> Option<Value> {
    let until = Instant::now() + timeout;
    while Instant::now() < until {
        if let Some(v) = p.stdout().lines().filter_map(|l| serde_json::from_str::<Value>(l).ok()).find(|v| v["ev"] == ev) {
            return Some(v);
        }
        if !p.running() {
            break;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    None
}

fn tail(s: &str) -> String {
    let lines: Vec<&str> = s.lines().collect();
    lines[lines.len().saturating_sub(25)..].join("\n")
}

fn read_report(path: &std::path::Path) -> Value {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("no report from the stack at {}: {e}", path.display()));
    serde_json::from_str(&text).unwrap()
}

fn commands(r: &Value) -> Vec<(f64, f64, f64)> {
    r["commands"].as_array().unwrap().iter().map(|c| (c["wall"].as_f64().unwrap(), c["speed"].as_f64().unwrap(), c["steer"].as_f64().unwrap())).collect()
}

#[test]
fn the_f1tenth_stack_on_cyclone_dds_drives_cs1_to_its_goal_through_the_ros2_link() {
    let m = Mosquitto::start();
    let probe = MqttProbe::connect(m.port, &["rstp/v1/ros2car/request"]);
    let _srv = server(&m);
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("stack.json");
    let d = domain(0);
    let mut car = stack(d, "ros2car", &out, &[]);
    assert!(wait_event(&mut car, "ready", Duration::from_secs(20)).is_some(), "the stack did not start: {}", tail(&car.stderr()));
    let mut onb = onboard(&m, d, "ros2car", &[]);
    let started = Instant::now();
    let goal = wait_event(&mut car, "goal", Duration::from_secs(90));
    eprintln!("the car reached the goal {:.1} s after the onboard started", started.elapsed().as_secs_f64());
    assert!(goal.is_some(), "the car did not reach CS_1's goal.\nstack: {}\nonboard: {}", tail(&car.stderr()), tail(&onb.stderr()));
    // The car is told to stop: it sends its final zero command and leaves.
    std::thread::sleep(Duration::from_millis(500));
    let term_at = wall();
    let status = onb.terminate(Duration::from_secs(10)).expect("rstp-onboard did not exit on SIGTERM");
    assert!(status.success(), "rstp-onboard exit {status:?}: {}", tail(&onb.stderr()));
    let rep: Value = serde_json::from_str(onb.stdout().trim()).unwrap_or_else(|e| panic!("report: {e}: {}", onb.stdout()));
    assert_eq!(rep["reached_goal"], true, "the car's own goal check: {rep}");
    std::thread::sleep(Duration::from_millis(300));
    car.terminate(Duration::from_secs(10)).expect("the stack did not exit on SIGTERM");
    assert!(out.exists(), "the stack wrote no report: {}", tail(&car.stderr()));
    let r = read_report(&out);
    assert_eq!(r["at_goal"], true, "{}", r["final"]);

    let cmds = commands(&r);
    // Commands at the control rate (50 Hz) for the whole run, each stamped and in base_link.
    let span = cmds.last().unwrap().0 - cmds[0].0;
    assert!(cmds.len() as f64 >= 40.0 * span, "{} commands in {span:.1} s", cmds.len());
    assert!(r["commands"].as_array().unwrap().iter().all(|c| c["frame"] == "base_link" && c["stamp"].as_f64().unwrap() > 1e9));
    // The speed cap held, and the car drove.
    let top = cmds.iter().map(|c| c.1.abs()).fold(0.0, f64::max);
    assert!(top <= MAX_SPEED + 1e-6 && top > 0.5, "top commanded speed {top}");
    // The last commands, after the SIGTERM: speed 0.
    let after: Vec<_> = cmds.iter().filter(|c| c.0 >= term_at).collect();
    assert!(!after.is_empty() && after.iter().all(|c| c.1 == 0.0), "after SIGTERM: {after:?}");
    assert_eq!(cmds.last().unwrap().1, 0.0);
    // The status topic said the car was at its goal.
    assert!(r["statuses"].as_array().unwrap().iter().any(|s| s["state"] == "goal"), "{}", r["statuses"]);
    // CS_1's box, published on the ROS obstacle topic, reached the planner with the requests.
    let reqs: Vec<PlanRequest> =
        probe.on("rstp/v1/ros2car/request").into_iter().filter_map(|(p, _)| wire::decode::<PlanRequest>(&p).ok()).collect();
    assert!(!reqs.is_empty());
    assert!(reqs.iter().any(|q| q.obstacles.len() == 1 && (q.obstacles[0].length - 0.6).abs() < 1e-9), "no request carried the box");
}

#[test]
fn when_the_pose_stream_stops_the_zero_command_comes_within_the_pose_timeout() {
    let m = Mosquitto::start();
    let _srv = server(&m);
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("stack.json");
    let d = domain(1);
    // The stack stops publishing the pose 1.5 s after the car first drives, then listens 1.5 s.
    let mut car = stack(d, "ros2stop", &out, &["--stop-pose-after-driving", "1.5", "--quiet-for", "1.5"]);
    assert!(wait_event(&mut car, "ready", Duration::from_secs(20)).is_some(), "the stack did not start: {}", tail(&car.stderr()));
    let mut onb = onboard(&m, d, "ros2stop", &[]);
    let stopped = wait_event(&mut car, "pose_stopped", Duration::from_secs(60));
    assert!(stopped.is_some(), "the car never drove.\nstack: {}\nonboard: {}", tail(&car.stderr()), tail(&onb.stderr()));
    let (code, _) = car.wait_code(Duration::from_secs(20));
    assert_eq!(code, Some(0), "{}", tail(&car.stderr()));
    let _ = onb.terminate(Duration::from_secs(10));
    let r = read_report(&out);
    let last_pose = r["last_pose_wall"].as_f64().unwrap();
    let cmds = commands(&r);
    // Driving until the last pose.
    assert!(cmds.iter().any(|c| c.0 <= last_pose && c.1 > 0.1), "the car did not drive before the pose stopped");
    // The zero commands for good begin within the 100 ms pose timeout, one 20 ms control tick,
    // the stand-in's 10 ms loop, and up to 70 ms of scheduling delay on a loaded 2-core machine
    // (140 ms measured there) after the last pose: no command after that drives. (A zero command
    // may come sooner, while the last pose is still fresh, with driving commands after it: a CI run
    // on 2026-12-24 saw one 37 ms after the last pose.)
    let last_drive = cmds.iter().rposition(|c| c.1 != 0.0).expect("the car never drove");
    let first_zero = last_drive + 1;
    assert!(first_zero < cmds.len(), "no zero command after the pose stopped");
    let delay_ms = (cmds[first_zero].0 - last_pose) * 1e3;
    eprintln!("zero commands for good {delay_ms:.0} ms after the last pose");
    assert!(delay_ms <= 200.0, "the car drove on {delay_ms:.0} ms after the last pose");
    assert!(cmds.last().unwrap().0 - last_pose > 1.0, "the commands went on (stop commands at the control rate)");
    assert!(onb.stderr().contains("no fresh pose"), "{}", tail(&onb.stderr()));
}
