//! The MQTT deployment at broker level: the real `rstp-server serve` and `rstp-onboard run`
//! binaries against a real mosquitto (Debian, `set_tcp_nodelay true`) on a free port of
//! 127.0.0.1, and the one-command demo against its embedded rumqttd.
//!
//! The planner of most closed-loop runs is [`PLANNER`] (Hybrid A*, fast and deterministic, but it
//! ignores the moving box); `the_rstp_planner_drives_the_car_to_the_goal_through_the_broker` runs
//! RSTP itself (checked-in models) on SS from the upper corridor. The whole scenes with RSTP,
//! the composed ones included, are `composed_scenes_reach_the_goal_with_the_rstp_planner`.

use rstp_proto::wire::{self, Channel, PlanMsg, PlanRequest, StatusMsg, VehicleState, WirePose};
use rstp_tests::{bin, car_args, scene, MqttProbe, Mosquitto, Proc};
use serde_json::Value;
use std::time::{Duration, Instant};

/// The planner of the closed-loop tests (switch to "rstp" once the models plan reliably).
const PLANNER: &str = "hybrid-astar";

fn server(m: &Mosquitto, scene_file: &str, extra: &[&str]) -> Proc {
    let mut args: Vec<String> = ["serve", "--broker", &m.url(), "--scene", &scene(scene_file).display().to_string(), "--planner", PLANNER]
        .iter()
        .map(|s| s.to_string())
        .collect();
    args.extend(extra.iter().map(|s| s.to_string()));
    Proc::spawn("rstp-server", &bin("rstp-server", "rstp-server"), &args)
}

fn car(m: &Mosquitto, vehicle: &str, scene_file: &str, extra: &[&str]) -> Proc {
    let mut args = car_args(&m.url(), vehicle, "sim", scene_file, &["--noise", "0.01"]);
    if !extra.contains(&"--timeout") {
        args.extend(["--timeout".to_string(), "60".to_string()]);
    }
    args.extend(extra.iter().map(|s| s.to_string()));
    Proc::spawn("rstp-onboard", &bin("rstp-onboard", "rstp-onboard"), &args)
}

/// Waits for the car's exit (0: it reached the goal) and parses its JSON report.
fn report(car: &mut Proc, timeout: Duration) -> Value {
    report_exit(car, timeout, &[0])
}

/// Waits for the car's exit with one of the exit `codes` (0 goal, 3 collision, 4 timed out
/// driving, 5 timed out held by the failsafe) and parses its JSON report, whose `exit_code` says
/// the same.
fn report_exit(car: &mut Proc, timeout: Duration, codes: &[i32]) -> Value {
    let (code, out) = car.wait_code(timeout);
    assert!(
        code.is_some_and(|c| codes.contains(&c)),
        "{} exited with {code:?}, not one of {codes:?}:\nstdout: {out}\nstderr: {}",
        car.name,
        tail(&car.stderr())
    );
    let r: Value = serde_json::from_str(out.trim()).unwrap_or_else(|e| panic!("report is not JSON ({e}): {out}"));
    assert_eq!(r["exit_code"].as_i64(), code.map(i64::from), "{r}");
    r
}

fn tail(s: &str) -> String {
    let lines: Vec<&str> = s.lines().collect();
    lines[lines.len().saturating_sub(40)..].join("\n")
}

fn stop_reasons(r: &Value) -> Vec<String> {
    r["stops"].as_array().map(|a| a.iter().map(|s| s["reason"].as_str().unwrap_or("").to_string()).collect()).unwrap_or_default()
}

fn assert_reached(r: &Value, what: &str) {
    assert_eq!(r["reached_goal"], Value::Bool(true), "{what}: goal not reached: {r}");
    assert!(r["collision"].is_null(), "{what}: collision: {r}");
    assert!(r["min_clearance_m"].as_f64().unwrap_or(0.0) > 0.0, "{what}: {r}");
    assert!(r["plans"].as_u64().unwrap_or(0) >= 1, "{what}: {r}");
}

fn plans_by_server(probe: &MqttProbe, vehicle: &str) -> Vec<(String, Instant)> {
    probe
        .on(&wire::topic(vehicle, Channel::Plan))
        .into_iter()
        .filter_map(|(p, at)| wire::decode::<PlanMsg>(&p).ok().map(|m| (m.server, at)))
        .collect()
}

#[test]
fn static_scene_reaches_the_goal_with_localization_noise() {
    let m = Mosquitto::start();
    let _srv = server(&m, "ss.toml", &[]);
    let mut c = car(&m, "car1", "ss.toml", &["--seed", "3"]);
    let r = report(&mut c, Duration::from_secs(70));
    assert_reached(&r, "SS");
}

#[test]
fn the_rstp_planner_drives_the_car_to_the_goal_through_the_broker() {
    // RSTP end to end on the checked-in StM bundle (DDIM, smoothing, safety filter with the
    // tracking check) and the car's pure pursuit, from the upper corridor 1.3 m before the goal.
    // A generous plan deadline: the test shares two cores with the others (planning 0.1-0.6 s).
    let m = Mosquitto::start();
    let args: Vec<String> = ["serve", "--broker", &m.url(), "--scene", &scene("ss.toml").display().to_string(), "--planner", "rstp"]
        .iter()
        .map(|s| s.to_string())
        .collect();
    let _srv = Proc::spawn("rstp-server", &bin("rstp-server", "rstp-server"), &args);
    let mut c = car(&m, "car1", "ss.toml", &["--seed", "1", "--start", "1.5,3.72,0", "--plan-deadline-ms", "2000", "--timeout", "60"]);
    let r = report(&mut c, Duration::from_secs(80));
    assert_reached(&r, "SS with RSTP");
}

#[test]
fn composed_scenes_reach_the_goal_with_the_rstp_planner() {
    // RSTP (StM, and StM + DyM composed per moving box) on the whole scenes from their starts,
    // with localisation noise and the car's defaults: plan deadline 0.5 s, automatic lead
    // (`onboard::plan_lead`: plans start a measured round trip after their request, so a car
    // waiting at the start drives them on schedule against the box), and the server confirming
    // the tracked trajectory while it stays safe (a composed plan takes 0.35-1.3 s on two cores,
    // longer than the deadline: without confirmations the car drives stop-and-go).
    // CS_3 composes three terms, one per box, none of which DyM saw in training.
    for s in ["ss.toml", "cs1.toml", "cs2.toml", "cs3.toml"] {
        let m = Mosquitto::start();
        let args: Vec<String> =
            ["serve", "--broker", &m.url(), "--scene", &scene(s).display().to_string(), "--planner", "rstp"].iter().map(|s| s.to_string()).collect();
        let _srv = Proc::spawn("rstp-server", &bin("rstp-server", "rstp-server"), &args);
        let mut c = car(&m, "car1", s, &["--seed", "1"]);
        let r = report(&mut c, Duration::from_secs(70));
        assert_reached(&r, s);
        assert!(r["plans_confirmed"].as_u64().is_some_and(|n| n > 0), "{s}: no confirmation: {r}");
    }
}

#[test]
fn two_vehicles_are_served_at_once() {
    let m = Mosquitto::start();
    let srv = server(&m, "ss.toml", &["--vehicles", "car1,car2"]);
    let mut a = car(&m, "car1", "ss.toml", &["--seed", "1"]);
    let mut b = car(&m, "car2", "ss.toml", &["--seed", "2"]);
    let (ra, rb) = (report(&mut a, Duration::from_secs(70)), report(&mut b, Duration::from_secs(70)));
    assert_reached(&ra, "car1");
    assert_reached(&rb, "car2");
    drop(srv);
}

#[test]
fn two_instances_share_the_load_and_one_can_die() {
    let m = Mosquitto::start();
    let probe = MqttProbe::connect(m.port, &["rstp/v1/+/plan"]);
    let mut s1 = server(&m, "ss.toml", &["--share-group", "planners", "--client-id", "srv-a"]);
    let _s2 = server(&m, "ss.toml", &["--share-group", "planners", "--client-id", "srv-b"]);
    let mut c = car(&m, "car1", "ss.toml", &["--seed", "4"]);
    // Both instances answer while both live.
    let both = Instant::now() + Duration::from_secs(30);
    loop {
        let by = plans_by_server(&probe, "car1");
        if by.iter().any(|(s, _)| s == "srv-a") && by.iter().any(|(s, _)| s == "srv-b") {
            break;
        }
        assert!(Instant::now() < both, "the two instances did not share the requests: {:?}", by.iter().map(|(s, _)| s).collect::<Vec<_>>());
        std::thread::sleep(Duration::from_millis(50));
    }
    std::thread::sleep(Duration::from_millis(1500));
    s1.kill();
    let killed = Instant::now();
    let r = report(&mut c, Duration::from_secs(70));
    assert_reached(&r, "car1 after an instance died");
    let after: Vec<String> = plans_by_server(&probe, "car1").into_iter().filter(|(_, at)| *at > killed + Duration::from_millis(100)).map(|(s, _)| s).collect();
    assert!(!after.is_empty() && after.iter().all(|s| s == "srv-b"), "after srv-a died: {after:?}");
}

#[test]
fn server_killed_mid_run_stops_the_car_within_half_a_second() {
    let m = Mosquitto::start();
    let probe = MqttProbe::connect(m.port, &["rstp/v1/car1/status"]);
    let mut srv = server(&m, "ss.toml", &[]);
    let mut c = car(&m, "car1", "ss.toml", &["--timeout", "12"]);
    let status_is = |p: &[u8], s: VehicleState| wire::decode::<StatusMsg>(p).is_ok_and(|m| m.state == s);
    let driving = probe.wait_for("rstp/v1/car1/status", Duration::from_secs(30), |p| status_is(p, VehicleState::Driving));
    assert!(driving.is_some(), "the car never drove: {}", tail(&c.stderr()));
    std::thread::sleep(Duration::from_secs(2));
    srv.kill();
    let killed = Instant::now();
    let stopped = probe.wait_for("rstp/v1/car1/status", Duration::from_secs(5), |p| {
        wire::decode::<StatusMsg>(p).is_ok_and(|m| m.state == VehicleState::Stopped && m.reason.is_some_and(|r| r.contains("plan older than")))
    });
    let stopped = stopped.unwrap_or_else(|| panic!("no stop after the server died: {}", tail(&c.stderr())));
    let delay = stopped.saturating_duration_since(killed);
    // 0.5 s deadline + one 20 ms tick + delivery.
    assert!(delay <= Duration::from_millis(560), "stopped {delay:?} after the server died");
    let r = report_exit(&mut c, Duration::from_secs(30), &[5]);
    assert_eq!(r["reached_goal"], Value::Bool(false));
    assert!(r["final_stop"].is_string(), "the failsafe held the car at the end: {r}");
    assert!(stop_reasons(&r).iter().any(|s| s.contains("plan older than 500 ms")), "{r}");
}

#[test]
fn broker_restart_both_sides_reconnect_and_resume() {
    let mut m = Mosquitto::start();
    let mut srv = server(&m, "ss.toml", &[]);
    let mut c = car(&m, "car1", "ss.toml", &["--seed", "5"]);
    // Let it drive a little, then take the broker away for a second.
    let probe = MqttProbe::connect(m.port, &["rstp/v1/car1/plan"]);
    assert!(probe.wait_for("rstp/v1/car1/plan", Duration::from_secs(30), |_| true).is_some(), "no plan before the restart");
    drop(probe);
    std::thread::sleep(Duration::from_secs(2));
    m.kill();
    std::thread::sleep(Duration::from_secs(1));
    m.restart();
    let r = report(&mut c, Duration::from_secs(70));
    assert_reached(&r, "after the broker restart");
    assert!(stop_reasons(&r).iter().any(|s| s.contains("broker connection lost")), "the car did not stop while the broker was away: {r}");
    assert!(srv.running(), "the server died with the broker: {}", tail(&srv.stderr()));
    let log = srv.stderr();
    assert!(log.matches("connected to the broker; subscribing").count() >= 2, "the server did not resubscribe: {}", tail(&log));
}

fn request(vehicle: &str, pose: WirePose, stamp: f64) -> PlanRequest {
    PlanRequest { v: 1, vehicle: vehicle.into(), request_id: 1, stamp, scene: "SS".into(), pose, start_stamp: None, goal: None, obstacles: vec![], composition: None, tracked: None }
}

#[test]
fn bad_requests_get_a_refusal_or_no_plan_and_a_logged_reason_while_others_are_served() {
    let m = Mosquitto::start();
    let probe = MqttProbe::connect(m.port, &["rstp/v1/+/plan"]);
    let mut srv = server(&m, "ss.toml", &["--vehicles", "car1,bad1,bad2,bad3,bad4"]);
    let mut c = car(&m, "car1", "ss.toml", &["--seed", "6"]);
    assert!(probe.wait_for("rstp/v1/car1/plan", Duration::from_secs(30), |_| true).is_some(), "no plan for car1");
    let good = WirePose { x: 0.86, y: 0.03, yaw: 0.0, speed: 0.0 };
    let now = wire::now_stamp;
    for _ in 0..3 {
        probe.publish("rstp/v1/bad1/request", b"{\"v\": 1, \"vehicle\": \"bad1\", ");
        probe.publish("rstp/v1/bad2/request", br#"{"v":1,"vehicle":"bad2","request_id":1,"stamp":1.7e9,"scene":"SS","pose":{"x":NaN,"y":0,"yaw":0}}"#);
        probe.publish("rstp/v1/bad3/request", &wire::encode(&request("bad3", WirePose { x: 50.0, ..good }, now())));
        probe.publish("rstp/v1/bad4/request", &wire::encode(&request("bad4", good, now() - 10.0)));
        probe.publish("rstp/v1/ghost/request", &wire::encode(&request("ghost", good, now())));
        probe.publish("rstp/v1/bad1/request", &wire::encode(&PlanRequest { v: 2, ..request("bad1", good, now()) }));
        std::thread::sleep(Duration::from_millis(300));
    }
    let r = report(&mut c, Duration::from_secs(70));
    assert_reached(&r, "car1 next to bad requests");
    assert!(srv.running(), "the server died: {}", tail(&srv.stderr()));
    // Unparsable, of another version, stale or from a vehicle not served: no answer. A request
    // that parsed but cannot be planned (a start outside the bounds): refused with the reason.
    for v in ["bad1", "bad2", "bad4", "ghost"] {
        assert!(probe.on(&wire::topic(v, Channel::Plan)).is_empty(), "a plan was published for {v}");
    }
    let refusals: Vec<PlanMsg> = probe.on(&wire::topic("bad3", Channel::Plan)).iter().filter_map(|(p, _)| wire::decode::<PlanMsg>(p).ok()).collect();
    assert!(!refusals.is_empty(), "no refusal for bad3");
    for r in &refusals {
        assert_eq!((r.status, r.request_id, r.trajectory.len()), (wire::PlanStatus::Refused, 1, 0), "{r:?}");
        assert!(r.reason.as_deref().is_some_and(|w| w.contains("outside the bounds")), "{r:?}");
    }
    let log = srv.stderr();
    for reason in ["malformed JSON", "outside the bounds", "stale request", "unknown vehicle \"ghost\"", "unknown protocol version 2"] {
        assert!(log.lines().any(|l| l.contains("request rejected") && l.contains(reason)), "no rejection logged for {reason:?}: {}", tail(&log));
    }
}

#[test]
fn the_server_confirms_a_tracked_trajectory_while_it_is_safe_replaces_it_when_a_box_comes_and_stops_the_car_when_it_is_close() {
    // The probe plays the car: it asks for a plan, then offers that plan's trajectory back with
    // ever closer obstacle observations.
    let m = Mosquitto::start();
    let probe = MqttProbe::connect(m.port, &["rstp/v1/+/plan"]);
    let _srv = server(&m, "ss.toml", &[]);
    let start = WirePose { x: 0.86, y: 0.03, yaw: 0.0, speed: 0.0 };
    // Asks (again every second until answered: the server may not have subscribed yet).
    let ask = |id: u64, obstacles: Vec<wire::ObstacleObs>, tracked: Option<wire::TrackedPlan>| -> PlanMsg {
        let topic = wire::topic("t1", Channel::Plan);
        let is = |p: &[u8]| wire::decode::<PlanMsg>(p).is_ok_and(|m| m.request_id == id);
        for _ in 0..30 {
            let req = PlanRequest { request_id: id, obstacles: obstacles.clone(), tracked: tracked.clone(), ..request("t1", start, wire::now_stamp()) };
            probe.publish("rstp/v1/t1/request", &wire::encode(&req));
            if probe.wait_for(&topic, Duration::from_secs(1), is).is_some() {
                return probe.on(&topic).into_iter().filter_map(|(p, _)| wire::decode::<PlanMsg>(&p).ok()).find(|m| m.request_id == id).unwrap();
            }
        }
        panic!("no answer to request {id}");
    };
    let first = ask(1, vec![], None);
    assert_eq!(first.status, wire::PlanStatus::Ok, "{first:?}");
    assert!(first.confirms.is_none() && first.replaces.is_none());
    let tracked = wire::TrackedPlan { plan_id: first.plan_id.clone(), trajectory: first.trajectory.clone() };
    // Nothing in the way: confirmed, the same trajectory back.
    let ok = ask(2, vec![], Some(tracked.clone()));
    assert_eq!((ok.status, ok.confirms.as_deref()), (wire::PlanStatus::Ok, Some(first.plan_id.as_str())), "{ok:?}");
    assert_eq!(ok.trajectory, tracked.trajectory);
    assert_ne!(ok.plan_id, first.plan_id);
    // A box standing where the trajectory is 3 s after its start: a new plan replaces it.
    let traj = first.trajectory();
    let standing_at = |t: f64| {
        let p = traj.sample(t).unwrap();
        wire::ObstacleObs { id: 0, x: p.x, y: p.y, vx: 0.0, vy: 0.0, yaw: Some(p.yaw), length: 0.3, width: 0.2, stamp: wire::now_stamp(), moves_until: None }
    };
    let later = ask(3, vec![standing_at(3.0)], Some(tracked.clone()));
    assert_eq!((later.confirms.as_deref(), later.replaces.as_deref()), (None, Some(first.plan_id.as_str())), "{later:?}");
    assert!(later.reason.as_deref().is_some_and(|r| r.contains("moving box") || r.contains("collides")), "{later:?}");
    // One 0.5 s ahead: no time to plan, stop now.
    let close = ask(4, vec![standing_at(0.5)], Some(tracked));
    assert_eq!(close.status, wire::PlanStatus::Stop, "{close:?}");
    assert!(close.reason.as_deref().is_some_and(|r| r.contains("no longer safe")), "{close:?}");
}

#[test]
fn malformed_plan_stops_the_car_and_a_valid_one_moves_it_again() {
    let m = Mosquitto::start();
    let probe = MqttProbe::connect(m.port, &["rstp/v1/car1/status"]);
    let _srv = server(&m, "ss.toml", &[]);
    let mut c = car(&m, "car1", "ss.toml", &["--seed", "7"]);
    let drives = |p: &[u8]| wire::decode::<StatusMsg>(p).is_ok_and(|m| m.state == VehicleState::Driving);
    assert!(probe.wait_for("rstp/v1/car1/status", Duration::from_secs(30), drives).is_some(), "the car never drove");
    std::thread::sleep(Duration::from_secs(1));
    probe.publish("rstp/v1/car1/plan", br#"{"v":1,"vehicle":"car1","plan_id":"x","request_id":999999,"status":"ok","trajectory":"#);
    let r = report(&mut c, Duration::from_secs(70));
    assert!(stop_reasons(&r).iter().any(|s| s.contains("malformed plan")), "{r}");
    assert_reached(&r, "after a malformed plan");
}

/// States `0 ..= n` every 0.1 s straight east from the SS start (0.86, 0.03), at arc length and
/// speed `s_of(t)`.
fn east_of_the_start(n: usize, s_of: impl Fn(f64) -> (f64, f64)) -> Vec<rstp_proto::TrajPoint> {
    (0..=n)
        .map(|i| {
            let t = i as f64 * 0.1;
            let (s, v) = s_of(t);
            rstp_proto::TrajPoint { t, x: 0.86 + s, y: 0.03, yaw: 0.0, v }
        })
        .collect()
}

/// The requests of `vehicle` a probe subscribed to its request topic has seen, oldest first.
fn requests_seen(probe: &MqttProbe, vehicle: &str) -> Vec<PlanRequest> {
    probe.on(&wire::topic(vehicle, Channel::Request)).into_iter().filter_map(|(p, _)| wire::decode::<PlanRequest>(&p).ok()).collect()
}

/// The newest request of `vehicle` (waiting up to 10 s for one).
fn newest_request(probe: &MqttProbe, vehicle: &str) -> PlanRequest {
    let until = Instant::now() + Duration::from_secs(10);
    loop {
        if let Some(r) = requests_seen(probe, vehicle).pop() {
            return r;
        }
        assert!(Instant::now() < until, "no request from {vehicle}");
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// The `ok` plan `probe-{id}` a probe playing the server sends to the vehicle of `req` (the car
/// drives only answers to its own requests), starting at `start_stamp` (at the earliest at the
/// request's stamp).
fn probe_plan(req: &PlanRequest, id: u64, start_stamp: f64, trajectory: &[rstp_proto::TrajPoint]) -> PlanMsg {
    PlanMsg {
        v: 1,
        vehicle: req.vehicle.clone(),
        plan_id: format!("probe-{id}"),
        request_id: req.request_id,
        request_stamp: req.stamp,
        start_stamp: Some(start_stamp.max(req.stamp)),
        stamp: wire::now_stamp(),
        status: rstp_proto::wire::PlanStatus::Ok,
        reason: None,
        trajectory: trajectory.to_vec(),
        planning_ms: 1.0,
        planner: "probe".into(),
        server: "probe".into(),
        confirms: None,
        replaces: None,
        goal_reached: false,
    }
}

#[test]
fn a_standing_car_waits_for_its_plans_start_and_a_plan_past_its_start_by_the_deadline_is_stale() {
    // No server: the probe plays one. The car stands at the SS start; the plans (re-sent every
    // 0.1 s, as a server's replans confirm a plan) start 1.2 s after the first one is sent
    // (`start_stamp`). The car must stand until then and drive after it.
    use rstp_proto::wire::PoseMsg;
    let m = Mosquitto::start();
    let probe = MqttProbe::connect(m.port, &["rstp/v1/car1/pose", "rstp/v1/car1/status", "rstp/v1/car1/request"]);
    let mut c = car(&m, "car1", "ss.toml", &["--timeout", "8"]);
    assert!(probe.wait_for("rstp/v1/car1/pose", Duration::from_secs(20), |_| true).is_some(), "the car published no pose");
    std::thread::sleep(Duration::from_millis(300));
    // 1 m east from the start (0.86, 0.03) in 3 s: accelerate, cruise at 0.5 m/s, stop.
    let s_of = |t: f64| match t {
        t if t <= 1.0 => (0.25 * t * t, 0.5 * t),
        t if t <= 2.0 => (0.25 + 0.5 * (t - 1.0), 0.5),
        t => (0.75 + 0.5 * (t - 2.0) - 0.25 * (t - 2.0).powi(2), 0.5 - 0.5 * (t - 2.0)),
    };
    let trajectory = east_of_the_start(30, s_of);
    let start = wire::now_stamp() + 1.2;
    let plan = |req: &PlanRequest, id: u64, start_stamp: f64| probe_plan(req, id, start_stamp, &trajectory);
    let mut answered = 0;
    for id in 0..32 {
        // After the start, a replan starts where it was asked (the same path: it confirms).
        let req = newest_request(&probe, "car1");
        answered = req.request_id;
        probe.publish("rstp/v1/car1/plan", &wire::encode(&plan(&req, id, start.max(wire::now_stamp()))));
        std::thread::sleep(Duration::from_millis(100));
    }
    // A plan that started more than the 0.5 s deadline ago (an answer to a newer request, asked
    // 0.8 s ago, that starts at its pose) is refused and cannot move the car.
    std::thread::sleep(Duration::from_millis(1000));
    let late = requests_seen(&probe, "car1").into_iter().find(|r| r.request_id > answered).expect("a newer request");
    assert!(wire::now_stamp() - late.stamp > 0.7, "{late:?}");
    probe.publish("rstp/v1/car1/plan", &wire::encode(&plan(&late, 99, late.stamp)));
    let r = report_exit(&mut c, Duration::from_secs(30), &[4, 5]);
    let poses: Vec<PoseMsg> = probe.on("rstp/v1/car1/pose").into_iter().filter_map(|(p, _)| wire::decode::<PoseMsg>(&p).ok()).collect();
    let before: Vec<&PoseMsg> = poses.iter().filter(|p| p.stamp < start - 0.05).collect();
    assert!(before.len() > 10, "{} poses before the start", before.len());
    assert!(before.iter().all(|p| (p.x - 0.86).abs() < 0.05), "the car moved before the plan's start: {:?}", before.iter().map(|p| p.x).collect::<Vec<_>>());
    let moved = poses.iter().filter(|p| p.stamp > start + 1.5 && p.stamp < start + 3.0).map(|p| p.x - 0.86).fold(0.0, f64::max);
    assert!(moved > 0.3, "the car did not drive the plan after its start: {moved} m");
    assert!(r["plans_rejected"].as_u64().unwrap_or(0) >= 1, "the stale plan was not refused: {r}");
    assert!(c.stderr().contains("stale plan: it started"), "{}", tail(&c.stderr()));
}

#[test]
fn a_car_rolling_forward_ignores_a_new_plan_that_starts_in_reverse() {
    // No server: the probe plays one. The car drives 1.6 m east from the SS start at 0.5 m/s
    // (replans of the same path confirm it every 0.1 s). While it cruises, a different plan
    // arrives that starts in reverse, and for 0.5 s the replans say the same (as a server's would):
    // every plan starts from rest, and a car rolling forward cannot drive it. The car must ignore
    // them: it cruises on until the plan deadline, stops, and goes on east when the east plans
    // come back. (A car that adopts the reverse plan brakes at once and then reverses.)
    use rstp_proto::wire::PoseMsg;
    use rstp_proto::TrajPoint;
    let m = Mosquitto::start();
    let probe = MqttProbe::connect(m.port, &["rstp/v1/car1/pose", "rstp/v1/car1/request"]);
    let mut c = car(&m, "car1", "ss.toml", &["--timeout", "10"]);
    assert!(probe.wait_for("rstp/v1/car1/pose", Duration::from_secs(20), |_| true).is_some(), "the car published no pose");
    // Accelerate for 1 s, cruise at 0.5 m/s to 3.7 s, stop at 4.7 s.
    let s_of = |t: f64| match t {
        t if t <= 1.0 => (0.25 * t * t, 0.5 * t),
        t if t <= 3.7 => (0.25 + 0.5 * (t - 1.0), 0.5),
        t if t <= 4.7 => (1.6 - 0.25 * (4.7 - t).powi(2), 0.5 * (4.7 - t)),
        _ => (1.6, 0.0),
    };
    let east = east_of_the_start(50, s_of);
    // 0.6 m straight back west from 0.3 m east of the start, at -0.3 m/s.
    let west: Vec<TrajPoint> = (0..=20)
        .map(|i| {
            let t = i as f64 * 0.1;
            TrajPoint { t, x: 1.16 - 0.03 * i as f64, y: 0.03, yaw: 0.0, v: if i < 20 { -0.3 } else { 0.0 } }
        })
        .collect();
    let start = wire::now_stamp() + 0.3;
    let mut sent_west = None;
    for id in 0..50 {
        let now = wire::now_stamp();
        let req = newest_request(&probe, "car1");
        if (18..=23).contains(&id) {
            // From 1.5 s after the start, while the car cruises at 0.5 m/s.
            probe.publish("rstp/v1/car1/plan", &wire::encode(&probe_plan(&req, id, now - 0.05, &west)));
            sent_west = sent_west.or(Some(now));
        } else {
            probe.publish("rstp/v1/car1/plan", &wire::encode(&probe_plan(&req, id, start.max(now), &east)));
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    let r = report_exit(&mut c, Duration::from_secs(30), &[4, 5]);
    let sent_west = sent_west.expect("the reverse plan was sent");
    let poses: Vec<PoseMsg> = probe.on("rstp/v1/car1/pose").into_iter().filter_map(|(p, _)| wire::decode::<PoseMsg>(&p).ok()).collect();
    let at_west: Vec<&PoseMsg> = poses.iter().filter(|p| (p.stamp - sent_west).abs() < 0.1).collect();
    assert!(at_west.iter().any(|p| p.speed > 0.3), "the car was not cruising when the reverse plan came: {:?}", at_west.iter().map(|p| p.speed).collect::<Vec<_>>());
    let soon: Vec<f64> = poses.iter().filter(|p| p.stamp > sent_west + 0.15 && p.stamp < sent_west + 0.3).map(|p| p.speed).collect();
    assert!(!soon.is_empty() && soon.iter().all(|&v| v > 0.4), "the car braked for the reverse plan: {soon:?}");
    let after: Vec<&PoseMsg> = poses.iter().filter(|p| p.stamp > sent_west).collect();
    assert!(after.iter().all(|p| p.speed > -0.02), "the car reversed: {:?}", after.iter().map(|p| p.speed).collect::<Vec<_>>());
    let x_end = after.iter().map(|p| p.x).fold(f64::MIN, f64::max);
    let x_west = at_west.iter().map(|p| p.x).fold(f64::MIN, f64::max);
    assert!(x_end > x_west + 0.5, "the car did not go on east with its plan: from x = {x_west} to {x_end}");
    assert!(r["plans_against_motion"].as_u64().unwrap_or(0) >= 1, "{r}");
    assert!(c.stderr().contains("the plan starts in reverse while the car rolls forward"), "{}", tail(&c.stderr()));
}

#[test]
fn the_last_will_marks_a_dead_car_offline() {
    let m = Mosquitto::start();
    let probe = MqttProbe::connect(m.port, &["rstp/v1/car9/status"]);
    let mut c = car(&m, "car9", "ss.toml", &["--timeout", "30"]);
    let online = |p: &[u8]| wire::decode::<StatusMsg>(p).is_ok_and(|m| m.state != VehicleState::Offline);
    assert!(probe.wait_for("rstp/v1/car9/status", Duration::from_secs(20), online).is_some(), "no status from the car");
    c.kill();
    let offline = probe.wait_for("rstp/v1/car9/status", Duration::from_secs(10), |p| {
        wire::decode::<StatusMsg>(p).is_ok_and(|m| m.state == VehicleState::Offline && m.reason.as_deref() == Some("connection lost (last will)"))
    });
    assert!(offline.is_some(), "no last will");
}

#[test]
fn server_stops_cleanly_on_sigterm() {
    let m = Mosquitto::start();
    let mut srv = server(&m, "ss.toml", &[]);
    let until = Instant::now() + Duration::from_secs(20);
    while !srv.stderr().contains("connected to the broker; subscribing") {
        assert!(Instant::now() < until && srv.running(), "server did not connect: {}", srv.stderr());
        std::thread::sleep(Duration::from_millis(50));
    }
    let status = srv.terminate(Duration::from_secs(5)).expect("no exit within 5 s of SIGTERM");
    assert!(status.success(), "{status:?}: {}", tail(&srv.stderr()));
    assert!(srv.stderr().contains("service statistics"));
}

#[test]
fn demo_runs_the_scene_through_the_embedded_broker() {
    let dir = tempfile::tempdir().unwrap();
    let svg = dir.path().join("demo.svg");
    let out = rstp_tests::run(
        "rstp-server",
        "rstp-server",
        &["demo", "--scene", &scene("ss.toml").display().to_string(), "--planner", PLANNER, "--json", "--svg", &svg.display().to_string(), "--plan-key", &key_file(dir.path(), "plan.key", KEY)],
    );
    let (stdout, stderr) = rstp_tests::text(&out);
    assert!(out.status.success(), "{stdout}\n{}", tail(&stderr));
    let s: Value = serde_json::from_str(stdout.trim()).unwrap();
    assert_eq!(s["reached_goal"], Value::Bool(true), "{s}");
    assert_eq!(s["collisions"], 0);
    assert!(s["min_clearance_m"].as_f64().unwrap() > 0.0);
    assert!(s["plans"].as_u64().unwrap() >= 1);
    assert!(s["planning_ms"]["median"].as_f64().is_some() && s["planning_ms"]["p99"].as_f64().is_some(), "{s}");
    assert!(s["stops"].as_u64().is_some());
    assert!(s["broker"].as_str().unwrap().starts_with("mqtt://127.0.0.1:"));
    // Signed plans through the embedded broker (the MAC rides as a user property): none refused.
    assert_eq!((s["exit_code"].as_i64(), s["plans_refused"].as_i64()), (Some(0), Some(0)), "{s}");
    let pic = std::fs::read_to_string(&svg).unwrap();
    assert!(pic.starts_with("<svg") || pic.contains("<svg"), "not an SVG");
}

#[test]
fn demo_without_models_says_how_to_make_them() {
    let dir = tempfile::tempdir().unwrap();
    let out = rstp_tests::run(
        "rstp-server",
        "rstp-server",
        &["demo", "--scene", &scene("cs1.toml").display().to_string(), "--models", &dir.path().display().to_string()],
    );
    let (_, stderr) = rstp_tests::text(&out);
    assert!(!out.status.success());
    assert!(stderr.contains("train the models with `bash scripts/train-models.sh`"), "{stderr}");
}

#[test]
fn documented_acls_keep_each_car_to_its_own_topics() {
    let dir = tempfile::tempdir().unwrap();
    let passwd = dir.path().join("rstp.passwd");
    for (i, user) in ["planner", "car1", "car2"].iter().enumerate() {
        let mut cmd = std::process::Command::new("mosquitto_passwd");
        if i == 0 {
            cmd.arg("-c");
        }
        let st = cmd.args(["-b", &passwd.display().to_string(), user, &format!("pw-{user}")]).status().expect("mosquitto_passwd (Debian mosquitto)");
        assert!(st.success());
    }
    let acl = rstp_tests::repo().join("docs/mosquitto/rstp.acl");
    let m = Mosquitto::start_with(&format!("allow_anonymous false\npassword_file {}\nacl_file {}\n", passwd.display(), acl.display()));
    let spy = MqttProbe::connect_as(m.port, &["rstp/v1/car1/plan", "rstp/v1/car1/pose"], Some(("car2", "pw-car2")));
    let own = MqttProbe::connect_as(m.port, &["rstp/v1/car1/plan"], Some(("car1", "pw-car1")));
    let _srv = server(&m, "ss.toml", &["--username", "planner", "--password", "pw-planner", "--share-group", "planners"]);
    let mut c = car(&m, "car1", "ss.toml", &["--username", "car1", "--password", "pw-car1"]);
    let r = report(&mut c, Duration::from_secs(70));
    assert_reached(&r, "car1 with credentials and ACLs");
    assert!(!own.on("rstp/v1/car1/plan").is_empty(), "car1's own account cannot read its plans");
    assert!(spy.on("rstp/v1/car1/plan").is_empty() && spy.on("rstp/v1/car1/pose").is_empty(), "car2 read car1's topics");
    // A car without its password is refused: it never gets a plan.
    let mut intruder = car(&m, "car2", "ss.toml", &["--username", "car2", "--password", "wrong", "--timeout", "3"]);
    let r = report_exit(&mut intruder, Duration::from_secs(20), &[5]);
    assert_eq!(r["plans"], 0, "{r}");
}

#[test]
fn udp_backend_commands_the_car_from_plans_and_stops_when_the_pose_stops() {
    use std::net::UdpSocket;
    let m = Mosquitto::start();
    let _srv = server(&m, "ss.toml", &[]);
    // The car's driver: sends the start pose, reads the Ackermann commands.
    let driver = UdpSocket::bind("127.0.0.1:0").unwrap();
    driver.set_read_timeout(Some(Duration::from_millis(5))).unwrap();
    let listen = UdpSocket::bind("127.0.0.1:0").unwrap().local_addr().unwrap(); // a free port, released
    let args: Vec<String> = [
        "run", "--broker", &m.url(), "--vehicle", "udpcar", "--backend", "udp", "--scene", &scene("ss.toml").display().to_string(),
        "--udp-listen", &listen.to_string(), "--udp-send", &driver.local_addr().unwrap().to_string(), "--timeout", "8", "--json",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    let mut onboard = Proc::spawn("rstp-onboard", &bin("rstp-onboard", "rstp-onboard"), &args);
    let mut cmds: Vec<Value> = vec![];
    let mut buf = [0u8; 4096];
    let posing_until = Instant::now() + Duration::from_secs(5);
    let mut moved_at = None;
    while Instant::now() < posing_until {
        let _ = driver.send_to(br#"{"x": 0.86, "y": 0.03, "yaw": 0.0, "speed": 0.0}"#, listen);
        while let Ok(n) = driver.recv(&mut buf) {
            let c: Value = serde_json::from_slice(&buf[..n]).unwrap();
            if c["stop"] == Value::Bool(false) && c["speed"].as_f64().unwrap() > 0.0 && moved_at.is_none() {
                moved_at = Some(Instant::now());
            }
            cmds.push(c);
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    assert!(moved_at.is_some(), "no driving command from the plans: {:?}", cmds.last());
    // The pose stops coming: within the 200 ms pose timeout (+ a tick) the command is a stop.
    let silent = Instant::now();
    let mut stopped_at = None;
    while silent.elapsed() < Duration::from_secs(2) && stopped_at.is_none() {
        if let Ok(n) = driver.recv(&mut buf) {
            let c: Value = serde_json::from_slice(&buf[..n]).unwrap();
            if c["stop"] == Value::Bool(true) && c["speed"] == 0.0 {
                assert!(c["reason"].as_str().unwrap().contains("no fresh pose"), "{c}");
                stopped_at = Some(silent.elapsed());
            }
        }
    }
    let d = stopped_at.expect("the car was not stopped when its pose stopped");
    assert!(d <= Duration::from_millis(300), "stopped {d:?} after the last pose");
    let r = report_exit(&mut onboard, Duration::from_secs(20), &[5]);
    assert!(r["plans"].as_u64().unwrap() >= 1, "{r}");
}

#[test]
fn a_request_that_outlasts_the_planning_budget_gets_a_stop_that_says_so() {
    // RSTP with a 1 ms budget and a goal inside the map: batch 0 is drawn and rejected (every
    // candidate ends in the wall), and instead of four more batches the car gets a stop at once.
    let m = Mosquitto::start();
    let probe = MqttProbe::connect(m.port, &["rstp/v1/car1/status"]);
    let args: Vec<String> =
        ["serve", "--broker", &m.url(), "--scene", &scene("ss.toml").display().to_string(), "--planner", "rstp", "--budget-ms", "1"]
            .iter()
            .map(|s| s.to_string())
            .collect();
    let _srv = Proc::spawn("rstp-server", &bin("rstp-server", "rstp-server"), &args);
    let mut c = car(&m, "car1", "ss.toml", &["--goal", "0.5,3.0,0", "--timeout", "8"]);
    let r = report_exit(&mut c, Duration::from_secs(40), &[5]);
    assert!(r["plans_stop"].as_u64().unwrap() >= 1 && r["plans_stop"] == r["plans"], "{r}");
    assert_eq!(r["plans_adopted"], 0);
    let said = probe.on("rstp/v1/car1/status").into_iter().filter_map(|(p, _)| wire::decode::<StatusMsg>(&p).ok()).any(|s| {
        s.state == VehicleState::Stopped && s.reason.as_deref().is_some_and(|r| r.contains("the planning budget was spent"))
    });
    assert!(said, "no stopped status that names the budget");
}

#[test]
fn a_stop_plan_holds_the_car_and_its_status_says_why() {
    let m = Mosquitto::start();
    let probe = MqttProbe::connect(m.port, &["rstp/v1/car1/status"]);
    let _srv = server(&m, "ss.toml", &[]);
    // A goal inside the map's obstacles: every plan is a stop.
    let mut c = car(&m, "car1", "ss.toml", &["--goal", "0.5,3.0,0", "--timeout", "4"]);
    let r = report_exit(&mut c, Duration::from_secs(30), &[5]);
    assert!(r["plans_stop"].as_u64().unwrap() >= 1 && r["plans_stop"] == r["plans"], "{r}");
    assert_eq!(r["plans_adopted"], 0);
    let p = r["final_pose"].clone();
    assert!((p["x"].as_f64().unwrap() - 0.86).abs() < 1e-6 && (p["y"].as_f64().unwrap() - 0.03).abs() < 1e-6, "the car moved: {p}");
    let said = probe.on("rstp/v1/car1/status").into_iter().filter_map(|(p, _)| wire::decode::<StatusMsg>(&p).ok()).any(|s| {
        s.state == VehicleState::Stopped && s.reason.as_deref().is_some_and(|r| r.starts_with("plan says stop: hybrid A*: goal") && r.contains("in collision"))
    });
    assert!(said, "no stopped status with the planner's reason");
}

/// A plan key file (32 random-looking bytes as hex) in `dir`.
fn key_file(dir: &std::path::Path, name: &str, key: &str) -> String {
    let p = dir.join(name);
    std::fs::write(&p, format!("{key}\n")).unwrap();
    p.display().to_string()
}

/// From rest at the SS start, 6 s in reverse at up to 0.5 m/s: into the wall west of it.
fn reverse_into_the_wall() -> Vec<rstp_proto::TrajPoint> {
    east_of_the_start(60, |t| if t <= 1.0 { (-0.25 * t * t, -0.5 * t) } else { (-0.25 - 0.5 * (t - 1.0), -0.5) })
}

const KEY: &str = "6f1c0d9e2b7a45c3a8e1f0b2d4c6e8a0917b3c5d7e9f1a2b4c6d8e0f1a3b5c7d";

/// Publishes `plan` on its vehicle's plan topic with the MAC user property `mac` (None: none).
fn publish_plan(probe: &MqttProbe, plan: &PlanMsg, mac: Option<String>) {
    use rumqttc::v5::mqttbytes::v5::PublishProperties;
    let topic = wire::topic(&plan.vehicle, Channel::Plan);
    let properties = PublishProperties { user_properties: mac.map(|m| ("rstp-mac".to_string(), m)).into_iter().collect(), ..Default::default() };
    probe.client.publish_with_properties(topic, rumqttc::v5::mqttbytes::QoS::AtLeastOnce, false, wire::encode(plan), properties).expect("probe publish");
}

#[test]
fn a_rogue_plan_that_answers_no_request_of_the_car_is_refused_and_locks_nothing_out() {
    // Any client allowed on the plan topic: a well-formed stop for request 2^53 used to make the
    // car ignore every later genuine plan (older request ids) until its timeout, and a rogue ok
    // plan was driven. Both are refused now, with a warning, and the car reaches the goal.
    let m = Mosquitto::start();
    let probe = MqttProbe::connect(m.port, &["rstp/v1/car1/status", "rstp/v1/car1/request"]);
    let _srv = server(&m, "ss.toml", &[]);
    let mut c = car(&m, "car1", "ss.toml", &["--seed", "8", "--timeout", "40"]);
    let drives = |p: &[u8]| wire::decode::<StatusMsg>(p).is_ok_and(|m| m.state == VehicleState::Driving);
    assert!(probe.wait_for("rstp/v1/car1/status", Duration::from_secs(30), drives).is_some(), "the car never drove");
    let req = newest_request(&probe, "car1");
    let stop = PlanMsg { request_id: 1 << 53, status: wire::PlanStatus::Stop, reason: Some("rogue".into()), trajectory: vec![], ..probe_plan(&req, 1, req.stamp, &[]) };
    publish_plan(&probe, &stop, None);
    // An ok plan that reverses into the wall, for the car's request of an earlier run (its id,
    // another stamp).
    let west = reverse_into_the_wall();
    let replay = PlanMsg { request_stamp: req.stamp - 60.0, start_stamp: Some(req.stamp - 60.0), ..probe_plan(&req, 2, req.stamp, &west) };
    publish_plan(&probe, &replay, None);
    let r = report(&mut c, Duration::from_secs(60));
    assert_reached(&r, "after rogue plans");
    assert!(r["plans_refused"].as_u64().unwrap_or(0) >= 2, "{r}");
    let log = c.stderr();
    assert!(log.lines().any(|l| l.contains("WARN") && l.contains("plan refused") && l.contains("never issued by this car")), "{}", tail(&log));
    assert!(log.lines().any(|l| l.contains("WARN") && l.contains("plan refused") && l.contains("is not the stamp")), "{}", tail(&log));
}

#[test]
fn with_a_plan_key_the_car_drives_only_plans_signed_with_it() {
    let dir = tempfile::tempdir().unwrap();
    let key = key_file(dir.path(), "plan.key", KEY);
    let m = Mosquitto::start();
    let probe = MqttProbe::connect(m.port, &["rstp/v1/car1/status", "rstp/v1/car1/request"]);
    let _srv = server(&m, "ss.toml", &["--plan-key", &key]);
    let mut c = car(&m, "car1", "ss.toml", &["--seed", "9", "--plan-key", &key]);
    let drives = |p: &[u8]| wire::decode::<StatusMsg>(p).is_ok_and(|m| m.state == VehicleState::Driving);
    assert!(probe.wait_for("rstp/v1/car1/status", Duration::from_secs(30), drives).is_some(), "the car never drove: {}", tail(&c.stderr()));
    // Plans that answer the car's newest request, as a server's would, reversing into the wall:
    // unsigned, signed with another key, and signed for another car's topic.
    let west = reverse_into_the_wall();
    let req = newest_request(&probe, "car1");
    let forged = probe_plan(&req, 1, req.stamp, &west);
    let other = rstp_proto::auth::PlanKey::from_bytes(b"a key that is not the car's one", "test").unwrap();
    let own = rstp_proto::auth::PlanKey::from_bytes(KEY.as_bytes(), "test").unwrap();
    publish_plan(&probe, &forged, None);
    publish_plan(&probe, &forged, Some(other.sign("rstp/v1/car1/plan", &wire::encode(&forged))));
    publish_plan(&probe, &forged, Some(own.sign("rstp/v1/car2/plan", &wire::encode(&forged))));
    let r = report(&mut c, Duration::from_secs(70));
    assert_reached(&r, "signed plans");
    assert!(r["plans_refused"].as_u64().unwrap_or(0) >= 3, "{r}");
    let log = c.stderr();
    assert!(log.lines().any(|l| l.contains("WARN") && l.contains("plan refused") && l.contains("unsigned plan")), "{}", tail(&log));
    assert_eq!(log.lines().filter(|l| l.contains("WARN") && l.contains("plan refused") && l.contains("wrong plan MAC")).count(), 2, "{}", tail(&log));
    // A server without the key: every plan is refused, the car never drives (failsafe, exit 5).
    drop(_srv);
    let m = Mosquitto::start();
    let _srv = server(&m, "ss.toml", &[]);
    let mut c = car(&m, "car1", "ss.toml", &["--plan-key", &key, "--timeout", "5"]);
    let r = report_exit(&mut c, Duration::from_secs(40), &[5]);
    assert_eq!((r["plans"].as_u64(), r["plans_adopted"].as_u64()), (Some(0), Some(0)), "{r}");
    assert!(r["plans_refused"].as_u64().unwrap_or(0) >= 1, "no plan came: {r}");
    let p = &r["final_pose"];
    assert!((p["x"].as_f64().unwrap() - 0.86).abs() < 1e-6, "the car moved: {p}");
    // A key too short is refused at start.
    let short = key_file(dir.path(), "short.key", "short");
    let mut c = car(&m, "car1", "ss.toml", &["--plan-key", &short]);
    let (code, _) = c.wait_code(Duration::from_secs(20));
    assert_eq!(code, Some(1));
    assert!(c.stderr().contains("at least 16"), "{}", c.stderr());
}

/// The retained status of `vehicle` as a new subscriber reads it.
fn retained_status(m: &Mosquitto, vehicle: &str) -> Option<StatusMsg> {
    let topic = wire::topic(vehicle, Channel::Status);
    let probe = MqttProbe::connect(m.port, &[&topic]);
    probe.wait_for(&topic, Duration::from_secs(3), |_| true)?;
    probe.on(&topic).last().and_then(|(p, _)| wire::decode::<StatusMsg>(p).ok())
}

#[test]
fn a_car_that_ends_its_run_leaves_run_ended_as_its_retained_status_not_the_last_will() {
    // The car used to publish its final status and disconnect at once, closing the socket with
    // the broker's acknowledgement still unread: the kernel reset the connection, and the broker
    // (which had not read the DISCONNECT yet) published the last will over the status, in about
    // half the runs. Several runs make that visible.
    // A flood of messages on the car's plan topic keeps bytes arriving while it leaves.
    let m = Mosquitto::start();
    let _srv = server(&m, "ss.toml", &[]);
    let flood = MqttProbe::connect(m.port, &[]);
    for i in 0..5 {
        let vehicle = format!("clean{i}");
        let mut c = car(&m, &vehicle, "ss.toml", &["--timeout", "1.5"]);
        let topic = wire::topic(&vehicle, Channel::Plan);
        while c.running() {
            let _ = flood.client.try_publish(topic.clone(), rumqttc::v5::mqttbytes::QoS::AtMostOnce, false, vec![b' '; 2000]);
            std::thread::sleep(Duration::from_micros(500));
        }
        report_exit(&mut c, Duration::from_secs(30), &[4, 5]);
        let s = retained_status(&m, &vehicle).unwrap_or_else(|| panic!("run {i}: no retained status"));
        assert_eq!((s.state, s.reason.as_deref()), (VehicleState::Offline, Some("run ended")), "run {i}: {}", tail(&c.stderr()));
    }
}

#[test]
fn a_collision_and_a_timeout_end_the_run_with_their_own_exit_codes() {
    // No server: the probe plays one, answering the car's request with a plan that reverses
    // into the wall west of the SS start: exit 3. Without any plan: the failsafe holds the car
    // until the timeout: exit 5.
    let m = Mosquitto::start();
    let probe = MqttProbe::connect(m.port, &["rstp/v1/car1/request"]);
    let mut c = car(&m, "car1", "ss.toml", &["--timeout", "15"]);
    let start = newest_request(&probe, "car1").start();
    // Re-sent every 0.1 s for the car's newest request (the same path: it confirms the plan).
    for id in 0..100 {
        if !c.running() {
            break;
        }
        let req = newest_request(&probe, "car1");
        publish_plan(&probe, &probe_plan(&req, id, start.max(wire::now_stamp()), &reverse_into_the_wall()), None);
        std::thread::sleep(Duration::from_millis(100));
    }
    let r = report_exit(&mut c, Duration::from_secs(40), &[3]);
    assert!(!r["collision"].is_null() && r["ended"] == "collision", "{r}");
    let mut c = car(&m, "car1", "ss.toml", &["--timeout", "1"]);
    let r = report_exit(&mut c, Duration::from_secs(30), &[5]);
    assert_eq!((r["ended"].as_str(), r["final_stop"].as_str()), (Some("timeout"), Some("waiting for a plan")), "{r}");
    // The demo says the same: timed out before the goal.
    let out = rstp_tests::run("rstp-server", "rstp-server", &["demo", "--scene", &scene("ss.toml").display().to_string(), "--planner", PLANNER, "--json", "--timeout", "1"]);
    let s: Value = serde_json::from_str(rstp_tests::text(&out).0.trim()).unwrap();
    assert!(matches!(out.status.code(), Some(4 | 5)) && s["exit_code"].as_i64() == out.status.code().map(i64::from), "{:?}: {s}", out.status);
    assert_eq!(s["reached_goal"], Value::Bool(false));
}
