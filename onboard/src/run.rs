//! `rstp-onboard run`: the car side of the MQTT deployment (protocol: `rstp_proto::wire`,
//! docs/protocol.md).
//!
//! A control loop at `control_hz` (50 Hz) reads the pose from the backend (the simulated car, or
//! UDP from the real car's localisation), publishes it (`pose`, `pose_hz`), asks for plans
//! (`request`, `replan_hz`, with the obstacle observations) and drives the newest valid plan with
//! pure pursuit. A client thread keeps the MQTT v5 connection (rumqttc, `tcp_nodelay`, last will
//! `offline` on the retained `status` topic) and hands plans to the loop.
//!
//! ## Failsafe
//! The car is stopped (speed 0, steering held) when
//! * the newest valid plan is older than `plan_deadline` (default 0.5 s: time since it arrived),
//!   i.e. the server went quiet;
//! * (not a stop, a refusal) a plan arrives more than `plan_deadline` after its own start: it is
//!   stale and ignored, and the car goes on with what it had;
//! * (not a stop, a refusal) a new plan would start against the car's motion (it begins in
//!   reverse while the car rolls forward faster than `against_motion_speed`, or the other way):
//!   every plan starts from rest, and the car would first brake along its own heading, a path no
//!   check saw. It is ignored like a stale plan;
//! * the plan says `stop`;
//! * the broker connection is lost;
//! * a malformed plan arrives (it is also logged with the reason);
//! * (UDP) no pose arrived for `pose_timeout`.
//!
//! After a stop the next valid plan is adopted afresh.
//!
//! ## Latency compensation ([`crate::plan_lead`])
//! A request asks for a plan that starts a *lead* ahead of its pose's stamp (`start_stamp`,
//! `--plan-lead-ms`, default `auto`: the recent round trips' 90 % quantile), from the measured
//! pose; the server predicts the moving boxes for that time. A car at rest (waiting for its
//! first plan, or after a stop) stands until the plan's start and then drives it on schedule
//! against the boxes, whenever planning took less than the lead. A plan that arrives late, or
//! one that replaces the trajectory of a moving car (which is already past the plan's first
//! pose), is driven from its arrival at its own speeds (catching up would drive faster than the
//! safety filter checked); more than the plan deadline late, it is stale.
//!
//! ## Which plan is driven
//! A valid `ok` plan replaces the tracked trajectory when none is tracked, when the tracker has
//! finished it, or when its path leaves the tracked one by more than `switch_threshold_m` within
//! its first `compare_length_m`; otherwise it *confirms* the tracked trajectory (resets its age)
//! and the tracker keeps its schedule. This keeps the car moving smoothly: the planners plan from
//! rest, so adopting every replan would brake the car at every replan.

use crate::plan_lead::{LeadEstimator, PlanLead};
use crate::pure_pursuit::{polyline_distance, split_segments, PurePursuit, PurePursuitConfig};
use crate::sim::{Command, SimCar, SimConfig};
use crate::udp::UdpLink;
use rstp_proto::pose::wrap_angle;
use rstp_proto::wire::{
    self, BrokerUrl, Channel, ObstacleObs, ObstaclesMsg, PlanMsg, PlanRequest, PlanStatus, PoseMsg, StatusMsg,
    VehicleState, WireError, WirePose,
};
use rstp_proto::{Pose, Scene, State, TrajPoint, Trajectory};
use rumqttc::v5::mqttbytes::v5::{LastWill, Packet};
use rumqttc::v5::mqttbytes::QoS;
use rumqttc::v5::{Client, Event, MqttOptions};
use serde::Serialize;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::sync::Arc;
use std::time::{Duration, Instant};
use tracing::{debug, info, warn};

/// Settings of a run.
#[derive(Debug, Clone)]
pub struct RunOptions {
    pub broker: BrokerUrl,
    pub client_id: String,
    pub username: Option<String>,
    pub password: Option<String>,
    pub vehicle: String,
    /// The scene name sent with every request (the server refuses others).
    pub scene_name: String,
    pub goal: Pose,
    /// Control loop rate (Hz). Default 50.
    pub control_hz: f64,
    /// Pose (and, in simulation, obstacle) publishing rate (Hz). Default 20.
    pub pose_hz: f64,
    /// Plan request rate (Hz). Default 5.
    pub replan_hz: f64,
    /// Stop when the newest valid plan is older than this (s). Default 0.5.
    pub plan_deadline_s: f64,
    /// How far ahead of its pose a request starts its plan. Default auto.
    pub plan_lead: PlanLead,
    /// See the module docs. Defaults 0.25 m and 2 m.
    pub switch_threshold_m: f64,
    pub compare_length_m: f64,
    pub pure_pursuit: PurePursuitConfig,
    /// Goal reached at rest within these tolerances. Defaults 0.15 m, 20 deg, 0.05 m/s.
    pub goal_tolerance_m: f64,
    pub goal_yaw_tolerance_deg: f64,
    pub stopped_speed: f64,
    /// End the run after this long (s, None: never for UDP; sim default 120).
    pub timeout_s: Option<f64>,
    /// End the run once the goal is reached (sim default; UDP keeps running).
    pub exit_at_goal: bool,
    /// The composition every request asks for (None: the server's defaults).
    pub composition: Option<wire::CompositionMsg>,
    /// Offer the tracked trajectory for confirmation (`PlanRequest::tracked`) only while the car
    /// is this close to it (cross-track, m) and to its schedule (along-track, m). Defaults 0.1 m
    /// and 0.2 m.
    pub offer_cross_track_m: f64,
    pub offer_along_track_m: f64,
    /// A new plan whose first segment drives against the car's motion is ignored while the car
    /// rolls faster than this (m/s). Default 0.1 (braking from it takes 5 mm at 1 m/s^2).
    pub against_motion_speed: f64,
}

impl RunOptions {
    pub fn new(broker: BrokerUrl, vehicle: &str, scene_name: &str, goal: Pose) -> Self {
        Self {
            broker,
            client_id: format!("rstp-onboard-{vehicle}-{}", std::process::id()),
            username: None,
            password: None,
            vehicle: vehicle.into(),
            scene_name: scene_name.into(),
            goal,
            control_hz: 50.0,
            pose_hz: 20.0,
            replan_hz: 5.0,
            plan_deadline_s: 0.5,
            plan_lead: PlanLead::Auto,
            switch_threshold_m: 0.25,
            compare_length_m: 2.0,
            pure_pursuit: PurePursuitConfig::default(),
            goal_tolerance_m: 0.15,
            goal_yaw_tolerance_deg: 20.0,
            stopped_speed: 0.05,
            timeout_s: Some(120.0),
            exit_at_goal: true,
            composition: None,
            offer_cross_track_m: 0.1,
            offer_along_track_m: 0.2,
            against_motion_speed: 0.1,
        }
    }

    fn validate(&self) -> Result<(), RunError> {
        wire::check_vehicle_id(&self.vehicle)?;
        for (name, v) in [
            ("control_hz", self.control_hz),
            ("pose_hz", self.pose_hz),
            ("replan_hz", self.replan_hz),
            ("plan deadline", self.plan_deadline_s),
            ("switch threshold", self.switch_threshold_m),
            ("offer cross-track tolerance", self.offer_cross_track_m),
            ("offer along-track tolerance", self.offer_along_track_m),
            ("against-motion speed", self.against_motion_speed),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(RunError::Config(format!("{name} must be a positive number, got {v}")));
            }
        }
        if let Some(c) = &self.composition {
            c.check()?;
        }
        if self.password.is_some() && self.username.is_none() {
            return Err(RunError::Config("--password needs --username".into()));
        }
        if self.broker.tls {
            return Err(RunError::Config("rstp-onboard speaks plain MQTT (mqtt://); TLS is not built into the onboard binary".into()));
        }
        Ok(())
    }
}

#[derive(Debug, thiserror::Error)]
pub enum RunError {
    #[error("{0}")]
    Config(String),
    #[error(transparent)]
    Wire(#[from] WireError),
    #[error(transparent)]
    Sim(#[from] crate::sim::SimError),
    #[error("udp: {0}")]
    Udp(String),
    #[error("cannot start the MQTT thread: {0}")]
    Thread(String),
}

/// Where the car's pose comes from and its commands go.
pub enum Backend {
    /// The simulated car in the scene (its moving boxes are the obstacles it reports).
    Sim { car: Box<SimCar>, scene: Box<Scene>, executed: Vec<TrajPoint> },
    /// The real car over UDP (see docs/protocol.md).
    Udp(UdpLink),
}

impl Backend {
    pub fn sim(scene: &Scene, start: Pose, cfg: SimConfig) -> Result<Self, RunError> {
        let car = SimCar::new(scene, State::from_pose(start, 0.0), cfg)?;
        let s = car.true_state();
        Ok(Backend::Sim {
            executed: vec![TrajPoint { t: 0.0, x: s.x, y: s.y, yaw: s.yaw, v: s.v }],
            car: Box::new(car),
            scene: Box::new(scene.clone()),
        })
    }

    /// The measured state, or None when there is no fresh one.
    fn measure(&mut self) -> Option<State> {
        match self {
            Backend::Sim { car, .. } => Some(car.measured_state()),
            Backend::Udp(link) => link.poll_pose(),
        }
    }

    fn held_steer(&self) -> f64 {
        match self {
            Backend::Sim { car, .. } => car.steer(),
            Backend::Udp(link) => link.last_steer(),
        }
    }

    fn apply(&mut self, cmd: Command, stop: Option<&str>) {
        match self {
            Backend::Sim { car, executed, .. } => {
                car.step(cmd);
                let s = car.true_state();
                executed.push(TrajPoint { t: car.time(), x: s.x, y: s.y, yaw: s.yaw, v: s.v });
            }
            Backend::Udp(link) => link.send_command(cmd, stop),
        }
    }

    fn obstacles(&self, stamp: f64) -> Option<Vec<ObstacleObs>> {
        match self {
            Backend::Sim { car, scene, .. } => Some(
                scene.obstacles.iter().enumerate().map(|(i, b)| ObstacleObs::from_box(i as u32, b, car.time(), stamp)).collect(),
            ),
            Backend::Udp(_) => None,
        }
    }
}

/// One failsafe stop.
#[derive(Debug, Clone, Serialize)]
pub struct StopEvent {
    /// Seconds since the start of the run.
    pub t: f64,
    pub reason: String,
}

/// Timing of the control loop: how late each tick started against its schedule (ms).
#[derive(Debug, Clone, Default, Serialize)]
pub struct Jitter {
    pub ticks: usize,
    pub p50_ms: f64,
    pub p99_ms: f64,
    pub max_ms: f64,
}

/// What happened in a run.
#[derive(Debug, Clone, Serialize)]
pub struct RunReport {
    pub vehicle: String,
    pub reached_goal: bool,
    /// Sim only: the first collision (t, x, y).
    pub collision: Option<[f64; 3]>,
    /// Sim only (m, capped at 2).
    pub min_clearance_m: f64,
    /// Plans received (ok and stop, confirmations included).
    pub plans: usize,
    pub plans_stop: usize,
    /// Plans that replaced the tracked trajectory.
    pub plans_adopted: usize,
    /// Plans that confirmed the tracked trajectory (`PlanMsg::confirms`).
    pub plans_confirmed: usize,
    pub plans_rejected: usize,
    /// Of those, plans that would have started against the car's motion (see
    /// `RunOptions::against_motion_speed`).
    pub plans_against_motion: usize,
    /// Planning time of every received new plan, confirmations left out (ms).
    pub planning_ms: Vec<f64>,
    pub requests: usize,
    /// Requests that offered the tracked trajectory for confirmation.
    pub requests_tracked: usize,
    /// The lead of the last request (ms; see [`crate::plan_lead`]).
    pub plan_lead_ms: f64,
    pub stops: Vec<StopEvent>,
    pub duration_s: f64,
    pub final_pose: Pose,
    pub jitter: Jitter,
    /// Sim only: the true states, one per tick.
    #[serde(skip)]
    pub executed: Trajectory,
    /// The first adopted trajectory (for pictures).
    #[serde(skip)]
    pub first_plan: Option<Trajectory>,
}

enum Incoming {
    Connected,
    Disconnected(String),
    Plan(Result<PlanMsg, WireError>, Instant),
    Obstacles(ObstaclesMsg),
}

fn status_bytes(vehicle: &str, state: VehicleState, reason: Option<String>) -> Vec<u8> {
    wire::encode(&StatusMsg { v: wire::VERSION, vehicle: vehicle.into(), state, reason, stamp: wire::now_stamp() })
}

fn mqtt_options(o: &RunOptions) -> MqttOptions {
    let mut m = MqttOptions::new(o.client_id.clone(), o.broker.host.clone(), o.broker.port);
    m.set_keep_alive(Duration::from_secs(5));
    m.set_clean_start(true);
    m.set_max_packet_size(Some(1 << 20));
    m.set_connection_timeout(2);
    let mut net = rumqttc::NetworkOptions::new();
    net.set_tcp_nodelay(true);
    net.set_connection_timeout(2);
    m.set_network_options(net);
    if let Some(u) = &o.username {
        m.set_credentials(u.clone(), o.password.clone().unwrap_or_default());
    }
    m.set_last_will(LastWill::new(
        wire::topic(&o.vehicle, Channel::Status),
        status_bytes(&o.vehicle, VehicleState::Offline, Some("connection lost (last will)".into())),
        QoS::AtLeastOnce,
        true,
        None,
    ));
    m
}

/// The MQTT thread: connection, (re)subscription, decoding.
fn spawn_mqtt(o: &RunOptions, listen_obstacles: bool, stop: Arc<AtomicBool>) -> Result<(Client, mpsc::Receiver<Incoming>, std::thread::JoinHandle<()>), RunError> {
    let (client, mut conn) = Client::new(mqtt_options(o), 256);
    let (tx, rx) = mpsc::channel();
    let c = client.clone();
    let vehicle = o.vehicle.clone();
    let plan_topic = wire::topic(&vehicle, Channel::Plan);
    let obstacles_topic = wire::topic(&vehicle, Channel::Obstacles);
    let h = std::thread::Builder::new()
        .name("mqtt".into())
        .spawn(move || {
            let mut connected = false;
            let mut failures: u64 = 0;
            while !stop.load(Ordering::Relaxed) {
                match conn.recv_timeout(Duration::from_millis(50)) {
                    Err(rumqttc::v5::RecvTimeoutError::Timeout) => continue,
                    Err(rumqttc::v5::RecvTimeoutError::Disconnected) => break,
                    Ok(Ok(Event::Incoming(Packet::ConnAck(_)))) => {
                        info!(%vehicle, "connected to the broker");
                        connected = true;
                        failures = 0;
                        let _ = c.try_subscribe(plan_topic.clone(), QoS::AtLeastOnce);
                        if listen_obstacles {
                            let _ = c.try_subscribe(obstacles_topic.clone(), QoS::AtMostOnce);
                        }
                        let _ = c.try_publish(
                            wire::topic(&vehicle, Channel::Status),
                            QoS::AtLeastOnce,
                            true,
                            status_bytes(&vehicle, VehicleState::Online, None),
                        );
                        let _ = tx.send(Incoming::Connected);
                    }
                    Ok(Ok(Event::Incoming(Packet::Publish(p)))) => {
                        let at = Instant::now();
                        let topic = String::from_utf8_lossy(&p.topic);
                        if topic == plan_topic {
                            let msg = wire::decode::<PlanMsg>(&p.payload)
                                .and_then(|m| wire::check_same_vehicle(&vehicle, &m.vehicle).map(|_| m));
                            let _ = tx.send(Incoming::Plan(msg, at));
                        } else if topic == obstacles_topic {
                            match wire::decode::<ObstaclesMsg>(&p.payload) {
                                Ok(m) => {
                                    let _ = tx.send(Incoming::Obstacles(m));
                                }
                                Err(e) => warn!(%vehicle, reason = %e, "obstacle message rejected"),
                            }
                        }
                    }
                    Ok(Ok(_)) => {}
                    Ok(Err(e)) => {
                        if connected {
                            warn!(%vehicle, error = %e, "broker connection lost; reconnecting");
                            connected = false;
                            failures = 1;
                        } else {
                            if failures.is_multiple_of(50) {
                                warn!(%vehicle, error = %e, "cannot connect to the broker; retrying every 0.1 s");
                            }
                            failures += 1;
                        }
                        let _ = tx.send(Incoming::Disconnected(e.to_string()));
                        std::thread::sleep(Duration::from_millis(100));
                    }
                }
            }
            // Clean shutdown: mark offline (retained), disconnect, let the packets out.
            let _ = c.try_publish(
                wire::topic(&vehicle, Channel::Status),
                QoS::AtLeastOnce,
                true,
                status_bytes(&vehicle, VehicleState::Offline, Some("run ended".into())),
            );
            let _ = c.try_disconnect();
            let until = Instant::now() + Duration::from_millis(300);
            while Instant::now() < until {
                match conn.recv_timeout(Duration::from_millis(50)) {
                    Ok(Ok(Event::Outgoing(rumqttc::Outgoing::Disconnect))) | Ok(Err(_)) | Err(rumqttc::v5::RecvTimeoutError::Disconnected) => break,
                    _ => {}
                }
            }
        })
        .map_err(|e| RunError::Thread(e.to_string()))?;
    Ok((client, rx, h))
}

/// The trajectory being driven.
struct Active {
    tracker: PurePursuit,
    /// When the newest plan that adopted or confirmed it arrived.
    fresh: Instant,
    request_id: u64,
    /// The plan the trajectory came from.
    plan_id: String,
}

/// The rest of the tracked trajectory from run time `t` on, timed from 0 at `t`, when the car
/// drives it on schedule: started by `t` (not waiting for its start), not done, and within
/// `cross` of its path and `along` of its schedule at the last control call.
fn remainder(a: &Active, t: f64, cross: f64, along: f64) -> Option<Vec<TrajPoint>> {
    let t0 = a.tracker.start_time()?;
    let st = a.tracker.status();
    if t < t0
        || a.tracker.is_done()
        || st.cross_track_error > cross
        || st.along_track_error.abs() > along
    {
        return None;
    }
    let traj = a.tracker.trajectory();
    let from = traj.points.first()?.t + (t - t0);
    let first = traj.sample(from)?;
    let mut out = vec![TrajPoint { t: 0.0, ..first }];
    out.extend(
        traj.points
            .iter()
            .filter(|p| p.t > from + 1e-3)
            .map(|p| TrajPoint {
                t: p.t - from,
                ..*p
            }),
    );
    (out.len() >= 2).then_some(out)
}

/// Why `traj` cannot be adopted by a car rolling at `speed` (m/s, signed): its first segment
/// (pure pursuit's gears, `split_segments`) drives the other way. `None` when it drives the same
/// way, or the car stands (`speed == 0`).
fn against_motion(traj: &Trajectory, speed: f64, cfg: &PurePursuitConfig) -> Option<String> {
    let first = split_segments(traj, cfg).into_iter().next()?;
    let sign = first.gear.sign();
    (speed * sign < 0.0).then(|| {
        format!(
            "the plan starts {} while the car rolls {} at {:.2} m/s",
            if sign > 0.0 { "forward" } else { "in reverse" },
            if speed > 0.0 { "forward" } else { "backwards" },
            speed.abs()
        )
    })
}

/// Decides whether `new` differs from the tracked trajectory enough to replace it.
fn deviates(current: &Trajectory, new: &[TrajPoint], compare_length: f64, threshold: f64) -> bool {
    let poly: Vec<[f64; 2]> = current.points.iter().map(|p| [p.x, p.y]).collect();
    let mut s = 0.0;
    for (i, p) in new.iter().enumerate() {
        if i > 0 {
            s += (p.x - new[i - 1].x).hypot(p.y - new[i - 1].y);
        }
        if s > compare_length {
            break;
        }
        if polyline_distance(&poly, p.x, p.y) > threshold {
            return true;
        }
    }
    false
}

/// Runs the car until the goal (if `exit_at_goal`), the timeout, a collision (sim) or `stop`.
pub fn run_vehicle(opts: &RunOptions, mut backend: Backend, stop: Arc<AtomicBool>) -> Result<RunReport, RunError> {
    opts.validate()?;
    let is_sim = matches!(backend, Backend::Sim { .. });
    let mqtt_stop = Arc::new(AtomicBool::new(false));
    let (client, rx, mqtt_thread) = spawn_mqtt(opts, !is_sim, mqtt_stop.clone())?;
    let vehicle = opts.vehicle.clone();
    let pose_topic = wire::topic(&vehicle, Channel::Pose);
    let request_topic = wire::topic(&vehicle, Channel::Request);
    let obstacles_topic = wire::topic(&vehicle, Channel::Obstacles);
    let status_topic = wire::topic(&vehicle, Channel::Status);
    let period = Duration::from_secs_f64(1.0 / opts.control_hz);
    let pose_every = (opts.control_hz / opts.pose_hz).round().max(1.0) as u64;
    let request_every = (opts.control_hz / opts.replan_hz).round().max(1.0) as u64;
    let deadline = Duration::from_secs_f64(opts.plan_deadline_s);

    let started = Instant::now();
    let mut next = started;
    let mut tick: u64 = 0;
    let mut lateness = Vec::new();
    let mut connected = false;
    let mut active: Option<Active> = None;
    let mut lead = LeadEstimator::default();
    let mut stop_plan: Option<String> = None;
    let mut newest_request_answered = 0u64;
    let mut request_id = 0u64;
    let mut pose_seq = 0u64;
    let mut latest_obstacles: Option<ObstaclesMsg> = None;
    let mut stopped_reason: Option<String> = Some("waiting for the first plan".into());
    let mut state_published: Option<(VehicleState, Option<String>)> = None;
    let mut report = RunReport {
        vehicle: vehicle.clone(),
        reached_goal: false,
        collision: None,
        min_clearance_m: f64::NAN,
        plans: 0,
        plans_stop: 0,
        plans_adopted: 0,
        plans_confirmed: 0,
        plans_rejected: 0,
        plans_against_motion: 0,
        planning_ms: vec![],
        requests: 0,
        requests_tracked: 0,
        plan_lead_ms: 0.0,
        stops: vec![],
        duration_s: 0.0,
        final_pose: opts.goal,
        jitter: Jitter::default(),
        executed: Trajectory::default(),
        first_plan: None,
    };
    let mut at_goal = false;
    let mut last_state: Option<State> = None;
    info!(%vehicle, broker = %opts.broker, sim = is_sim, "onboard running");

    loop {
        // Schedule: absolute deadlines, so the rate does not drift; lateness is the jitter.
        let now = Instant::now();
        if now < next {
            std::thread::sleep(next - now);
        }
        let woke = Instant::now();
        lateness.push(woke.saturating_duration_since(next).as_secs_f64() * 1e3);
        next += period;
        if woke > next + period * 5 {
            // Far behind (suspended process): resynchronise instead of bursting.
            next = woke + period;
        }
        let t_run = woke.duration_since(started).as_secs_f64();
        if stop.load(Ordering::Relaxed) {
            info!(%vehicle, "stop requested");
            break;
        }
        if opts.timeout_s.is_some_and(|t| t_run >= t) {
            warn!(%vehicle, t = t_run, "run timed out before the goal");
            break;
        }

        // Events from the MQTT thread.
        let mut failsafe: Option<String> = None;
        while let Ok(ev) = rx.try_recv() {
            match ev {
                Incoming::Connected => connected = true,
                Incoming::Disconnected(why) => {
                    if connected || active.is_some() {
                        failsafe = Some(format!("broker connection lost: {why}"));
                    }
                    connected = false;
                    active = None;
                }
                Incoming::Obstacles(m) => latest_obstacles = Some(m),
                Incoming::Plan(Err(e), _) => {
                    report.plans_rejected += 1;
                    warn!(%vehicle, reason = %e, "malformed plan rejected; stopping");
                    failsafe = Some(format!("malformed plan: {e}"));
                    active = None;
                }
                Incoming::Plan(Ok(plan), at) => {
                    report.plans += 1;
                    if plan.confirms.is_none() {
                        report.planning_ms.push(plan.planning_ms);
                    }
                    let now_stamp = wire::now_stamp();
                    lead.record(now_stamp - plan.request_stamp);
                    if plan.request_id < newest_request_answered {
                        debug!(%vehicle, request_id = plan.request_id, "plan for an older request ignored");
                        continue;
                    }
                    // How long ago the plan started (negative: it starts in the future).
                    let late = now_stamp - plan.start();
                    if late > opts.plan_deadline_s {
                        report.plans_rejected += 1;
                        warn!(
                            %vehicle,
                            plan_id = %plan.plan_id,
                            reason = %format!(
                                "stale plan: it started {:.0} ms ago (its request is {:.0} ms old)",
                                late * 1e3,
                                (now_stamp - plan.request_stamp) * 1e3
                            ),
                            "plan rejected"
                        );
                        continue;
                    }
                    // The plan's start on the run clock: a car that waits (no plan, or one that
                    // has not started) waits for it; one driving a started plan (so already past
                    // the new plan's first pose) and a late plan start at once, at the plan's own
                    // speeds (the safety filter checked those, not a faster catch-up).
                    let driving = active.as_ref().and_then(|a| a.tracker.start_time()).is_some_and(|t0| t0 <= t_run);
                    let start = if driving { t_run } else { t_run - late.min(0.0) };
                    newest_request_answered = plan.request_id;
                    if let Some(id) = &plan.confirms {
                        // The server found the tracked trajectory still safe: keep its schedule.
                        // A confirmation of a trajectory no longer driven (the car stopped or
                        // switched meanwhile) confirms nothing.
                        match &mut active {
                            Some(a) if &a.plan_id == id => {
                                report.plans_confirmed += 1;
                                a.fresh = at;
                                a.request_id = plan.request_id;
                                stop_plan = None;
                            }
                            _ => {
                                debug!(%vehicle, plan_id = %plan.plan_id, confirms = %id, "confirmation of a trajectory no longer driven ignored")
                            }
                        }
                        continue;
                    }
                    match plan.status {
                        PlanStatus::Stop => {
                            report.plans_stop += 1;
                            let why = plan.reason.clone().unwrap_or_else(|| "no reason given".into());
                            stop_plan = Some(why);
                            active = None;
                        }
                        PlanStatus::Ok => {
                            stop_plan = None;
                            let adopt = match &active {
                                None => true,
                                // The server checked the tracked trajectory and found it unsafe.
                                Some(a) if plan.replaces.as_ref() == Some(&a.plan_id) => {
                                    info!(%vehicle, plan_id = %plan.plan_id, reason = plan.reason.as_deref().unwrap_or(""), "tracked trajectory replaced");
                                    true
                                }
                                Some(a) => {
                                    a.tracker.is_done()
                                        || deviates(a.tracker.trajectory(), &plan.trajectory, opts.compare_length_m, opts.switch_threshold_m)
                                }
                            };
                            let traj = adopt.then(|| plan.trajectory());
                            let moving = last_state.filter(|st| st.v.abs() > opts.against_motion_speed);
                            let against = traj.as_ref().zip(moving).and_then(|(t, st)| against_motion(t, st.v, &opts.pure_pursuit));
                            if let Some(why) = against {
                                // A plan starts from rest: a car rolling the other way cannot drive
                                // it (it first brakes for v^2 / 2a along its own heading, which the
                                // safety filter never checked). Ignore it like a stale plan: the car
                                // goes on with what it had, or stops at the plan deadline, and the
                                // next requests are made from where it then is.
                                report.plans_rejected += 1;
                                report.plans_against_motion += 1;
                                warn!(%vehicle, plan_id = %plan.plan_id, reason = %why, "plan rejected");
                            } else if let Some(traj) = traj {
                                report.plans_adopted += 1;
                                if report.first_plan.is_none() {
                                    report.first_plan = Some(traj.clone());
                                }
                                debug!(%vehicle, plan_id = %plan.plan_id, points = traj.len(), starts_in = start - t_run, speed = last_state.map(|st| st.v), "plan adopted");
                                let vehicle_params = match &backend {
                                    Backend::Sim { scene, .. } => scene.vehicle.clone(),
                                    Backend::Udp(link) => link.vehicle().clone(),
                                };
                                active = Some(Active {
                                    tracker: PurePursuit::new(traj, vehicle_params, opts.pure_pursuit).starting_at(start),
                                    fresh: at,
                                    request_id: plan.request_id,
                                    plan_id: plan.plan_id.clone(),
                                });
                            } else if let Some(a) = &mut active {
                                a.fresh = at;
                                a.request_id = plan.request_id;
                            }
                        }
                    }
                }
            }
        }

        let measured = backend.measure();
        if let Some(s) = measured {
            last_state = Some(s);
        }
        // Decide the command.
        let hold = Command { speed: 0.0, steer: backend.held_steer() };
        let mut reason: Option<String> = failsafe;
        if reason.is_none() {
            reason = if at_goal {
                None
            } else if measured.is_none() {
                Some("no fresh pose from the car".into())
            } else if !connected {
                Some("not connected to the broker".into())
            } else if let Some(why) = &stop_plan {
                Some(format!("plan says stop: {why}"))
            } else {
                match &active {
                    None => Some("waiting for a plan".into()),
                    Some(a) if woke.duration_since(a.fresh) > deadline => Some(format!(
                        "plan older than {:.0} ms (request {})",
                        opts.plan_deadline_s * 1e3,
                        a.request_id
                    )),
                    Some(_) => None,
                }
            };
        }
        let cmd = match (&reason, &mut active, measured) {
            (None, Some(a), Some(s)) if !at_goal => a.tracker.control(t_run, &s),
            _ => hold,
        };
        if let Some(r) = &reason {
            if stopped_reason.is_none() {
                info!(%vehicle, t = t_run, reason = %r, "failsafe stop");
                report.stops.push(StopEvent { t: t_run, reason: r.clone() });
                // A stopped car needs a fresh plan to move again.
                active = None;
            }
        } else if stopped_reason.is_some() && !at_goal {
            info!(%vehicle, t = t_run, "driving");
        }
        stopped_reason = reason.clone();
        backend.apply(cmd, reason.as_deref());

        // Goal and the end of a sim run.
        let truth = match &backend {
            Backend::Sim { car, .. } => Some(car.true_state()),
            Backend::Udp(_) => last_state,
        };
        if let Some(s) = truth {
            let g = opts.goal;
            let near = s.pose().distance(&g) <= opts.goal_tolerance_m
                && wrap_angle(s.yaw - g.yaw).abs().to_degrees() <= opts.goal_yaw_tolerance_deg
                && s.v.abs() < opts.stopped_speed;
            let done = active.as_ref().is_some_and(|a| a.tracker.is_done());
            if near && done && !at_goal {
                info!(%vehicle, t = t_run, "goal reached");
                at_goal = true;
            }
        }
        if let Backend::Sim { car, .. } = &backend {
            if car.collision().is_some() {
                warn!(%vehicle, t = t_run, "collision: ending the run");
                break;
            }
        }
        if at_goal && opts.exit_at_goal {
            break;
        }

        // Publish.
        let stamp = wire::now_stamp();
        if tick.is_multiple_of(pose_every) {
            if let Some(s) = measured {
                pose_seq += 1;
                let msg = PoseMsg { v: wire::VERSION, vehicle: vehicle.clone(), seq: pose_seq, stamp, x: s.x, y: s.y, yaw: s.yaw, speed: s.v };
                let _ = client.try_publish(pose_topic.clone(), QoS::AtMostOnce, false, wire::encode(&msg));
            }
            if let Some(obs) = backend.obstacles(stamp) {
                let msg = ObstaclesMsg { v: wire::VERSION, vehicle: vehicle.clone(), seq: pose_seq, stamp, obstacles: obs };
                let _ = client.try_publish(obstacles_topic.clone(), QoS::AtMostOnce, false, wire::encode(&msg));
            }
        }
        if tick.is_multiple_of(request_every) && connected && !at_goal {
            if let Some(s) = measured {
                request_id += 1;
                let lead_s = lead.lead(opts.plan_lead);
                report.plan_lead_ms = lead_s * 1e3;
                let obstacles = backend.obstacles(stamp).unwrap_or_else(|| {
                    latest_obstacles.as_ref().filter(|m| stamp - m.stamp < 1.0).map(|m| m.obstacles.clone()).unwrap_or_default()
                });
                let tracked = active.as_ref().filter(|_| reason.is_none()).and_then(|a| {
                    let r = remainder(a, t_run + lead_s, opts.offer_cross_track_m, opts.offer_along_track_m);
                    if r.is_none() {
                        let st = a.tracker.status();
                        debug!(%vehicle, cross_track = st.cross_track_error, along_track = st.along_track_error, done = a.tracker.is_done(), "tracked trajectory not offered");
                    }
                    r.map(|trajectory| wire::TrackedPlan { plan_id: a.plan_id.clone(), trajectory })
                });
                let req = PlanRequest {
                    v: wire::VERSION,
                    vehicle: vehicle.clone(),
                    request_id,
                    stamp,
                    scene: opts.scene_name.clone(),
                    pose: WirePose { x: s.x, y: s.y, yaw: s.yaw, speed: s.v },
                    start_stamp: (lead_s > 0.0).then_some(stamp + lead_s),
                    goal: Some(WirePose { x: opts.goal.x, y: opts.goal.y, yaw: opts.goal.yaw, speed: 0.0 }),
                    obstacles,
                    composition: opts.composition,
                    tracked,
                };
                report.requests += 1;
                report.requests_tracked += usize::from(req.tracked.is_some());
                if let Err(e) = client.try_publish(request_topic.clone(), QoS::AtLeastOnce, false, wire::encode(&req)) {
                    debug!(%vehicle, error = %e, "request not queued");
                }
            }
        }
        let state = if at_goal {
            (VehicleState::Goal, None)
        } else if let Some(r) = &reason {
            (VehicleState::Stopped, Some(r.clone()))
        } else {
            (VehicleState::Driving, None)
        };
        // Status on change (the reason text of a stop included) and once a second.
        let changed = state_published.as_ref().map(|(s, _)| *s) != Some(state.0);
        if connected && (changed || tick.is_multiple_of(opts.control_hz.round().max(1.0) as u64)) {
            let _ = client.try_publish(status_topic.clone(), QoS::AtLeastOnce, true, status_bytes(&vehicle, state.0, state.1.clone()));
            state_published = Some(state);
        }
        tick += 1;
    }

    // Stop the car, then leave.
    let hold = Command { speed: 0.0, steer: backend.held_steer() };
    if let Backend::Udp(link) = &mut backend {
        link.send_command(hold, Some("run ended"));
    }
    let final_state = if at_goal { VehicleState::Goal } else { VehicleState::Stopped };
    let _ = client.try_publish(status_topic, QoS::AtLeastOnce, true, status_bytes(&vehicle, final_state, None));
    mqtt_stop.store(true, Ordering::Relaxed);
    let _ = mqtt_thread.join();

    report.duration_s = started.elapsed().as_secs_f64();
    report.jitter = jitter(&lateness);
    match backend {
        Backend::Sim { car, executed, .. } => {
            let s = car.true_state();
            report.final_pose = s.pose();
            report.collision = car.collision().map(|c| [c.t, c.pose.x, c.pose.y]);
            report.min_clearance_m = car.min_clearance();
            report.executed = Trajectory::new(executed);
            report.reached_goal = at_goal && report.collision.is_none();
        }
        Backend::Udp(_) => {
            report.final_pose = last_state.map(|s| s.pose()).unwrap_or(opts.goal);
            report.reached_goal = at_goal;
        }
    }
    info!(
        %vehicle,
        reached_goal = report.reached_goal,
        plans = report.plans,
        stops = report.stops.len(),
        duration_s = report.duration_s,
        jitter_p99_ms = report.jitter.p99_ms,
        "run ended"
    );
    Ok(report)
}

/// Nearest-rank percentiles of the tick lateness.
pub fn jitter(lateness_ms: &[f64]) -> Jitter {
    if lateness_ms.is_empty() {
        return Jitter::default();
    }
    let mut v = lateness_ms.to_vec();
    v.sort_by(f64::total_cmp);
    let pick = |p: f64| v[(((p / 100.0) * v.len() as f64).ceil() as usize).clamp(1, v.len()) - 1];
    Jitter { ticks: v.len(), p50_ms: pick(50.0), p99_ms: pick(99.0), max_ms: v[v.len() - 1] }
}

/// Arguments of `rstp-onboard run`.
#[derive(Debug, Clone, clap::Args)]
pub struct RunArgs {
    /// Broker URL: mqtt://HOST:PORT.
    #[arg(long)]
    pub broker: String,
    /// Vehicle id (topic level: A-Z a-z 0-9 _ -).
    #[arg(long)]
    pub vehicle: String,
    /// Where the pose comes from: sim (the simulated car) or udp (the real car).
    #[arg(long, value_enum)]
    pub backend: BackendKind,
    /// Scene file: the map, goal and start (sim: also the moving boxes). Required for sim; for
    /// udp it gives the scene name and goal unless --goal is given.
    #[arg(long)]
    pub scene: Option<std::path::PathBuf>,
    /// Goal X,Y,YAW (default: the scene's goal).
    #[arg(long, allow_hyphen_values = true)]
    pub goal: Option<String>,
    /// Sim: start X,Y,YAW (default: the scene's start).
    #[arg(long, allow_hyphen_values = true)]
    pub start: Option<String>,
    /// Stop when the newest valid plan is older than this (ms).
    #[arg(long, default_value_t = 500.0)]
    pub plan_deadline_ms: f64,
    /// Start each plan this long after its request's pose (ms), or `auto`: the 90 % quantile
    /// of the recent planning round trips plus 50 ms. 0: plans start at the pose (no latency
    /// compensation).
    #[arg(long, default_value = "auto", value_parser = PlanLead::parse_ms)]
    pub plan_lead_ms: PlanLead,
    /// Plan requests per second.
    #[arg(long, default_value_t = 5.0)]
    pub replan_hz: f64,
    /// Pose messages per second.
    #[arg(long, default_value_t = 20.0)]
    pub pose_hz: f64,
    /// Sim: localisation noise (standard deviation, m and rad).
    #[arg(long, default_value_t = 0.0)]
    pub noise: f64,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// End after this many seconds (sim default 120; udp default: run until SIGINT).
    #[arg(long)]
    pub timeout: Option<f64>,
    /// UDP: where the pose datagrams arrive.
    #[arg(long, default_value = "127.0.0.1:9870")]
    pub udp_listen: String,
    /// UDP: where the command datagrams go.
    #[arg(long, default_value = "127.0.0.1:9871")]
    pub udp_send: String,
    /// UDP: stop when no pose arrived for this long (ms).
    #[arg(long, default_value_t = 200.0)]
    pub pose_timeout_ms: f64,
    #[arg(long)]
    pub username: Option<String>,
    /// Password (default: the environment variable RSTP_MQTT_PASSWORD).
    #[arg(long)]
    pub password: Option<String>,
    /// Print the run report as one JSON object.
    #[arg(long)]
    pub json: bool,
    /// Ask the server for this weight nu_i of every obstacle term (default: the server's).
    #[arg(long)]
    pub obstacle_weight: Option<f64>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum BackendKind {
    Sim,
    Udp,
}

/// `rstp-onboard run`: builds the options and backend from the arguments and runs until the
/// goal / timeout (sim) or until `stop` (SIGINT).
pub fn run_command(args: &RunArgs, stop: Arc<AtomicBool>) -> Result<RunReport, RunError> {
    let broker = BrokerUrl::parse(&args.broker)?;
    let scene = match &args.scene {
        Some(p) => Some(Scene::load(p).map_err(|e| RunError::Config(e.to_string()))?),
        None => None,
    };
    let parse = |s: &str, what: &str| Pose::parse_csv(s).map_err(|e| RunError::Config(format!("--{what}: {e}")));
    let goal = match (&args.goal, &scene) {
        (Some(g), _) => parse(g, "goal")?,
        (None, Some(s)) => s.goal,
        (None, None) => return Err(RunError::Config("give --scene (its goal) or --goal X,Y,YAW".into())),
    };
    let scene_name = scene.as_ref().map(|s| s.name.clone()).ok_or_else(|| RunError::Config("--scene is needed (the server checks the scene name)".into()))?;
    let mut o = RunOptions::new(broker, &args.vehicle, &scene_name, goal);
    o.username = args.username.clone();
    o.password = args.password.clone().or_else(|| std::env::var("RSTP_MQTT_PASSWORD").ok());
    o.plan_deadline_s = args.plan_deadline_ms / 1e3;
    o.plan_lead = args.plan_lead_ms;
    o.replan_hz = args.replan_hz;
    o.pose_hz = args.pose_hz;
    if let Some(w) = args.obstacle_weight {
        o.composition = Some(wire::CompositionMsg { obstacle_weight: Some(w), ..Default::default() });
    }
    let backend = match args.backend {
        BackendKind::Sim => {
            let scene = scene.as_ref().ok_or_else(|| RunError::Config("--backend sim needs --scene".into()))?;
            let start = match &args.start {
                Some(s) => parse(s, "start")?,
                None => scene.start.ok_or_else(|| RunError::Config(format!("scene {} has no [start]; pass --start", scene.name)))?,
            };
            if !(args.noise.is_finite() && args.noise >= 0.0) {
                return Err(RunError::Config(format!("--noise must be >= 0, got {}", args.noise)));
            }
            let cfg = SimConfig { noise: crate::NoiseConfig { sigma_xy: args.noise, sigma_yaw: args.noise }, seed: args.seed, ..SimConfig::default() };
            o.timeout_s = Some(args.timeout.unwrap_or(120.0));
            Backend::sim(scene, start, cfg)?
        }
        BackendKind::Udp => {
            o.timeout_s = args.timeout;
            o.exit_at_goal = false;
            let vehicle = scene.as_ref().map(|s| s.vehicle.clone()).unwrap_or_else(rstp_proto::Vehicle::f1tenth);
            Backend::Udp(UdpLink::bind(&args.udp_listen, &args.udp_send, Duration::from_secs_f64(args.pose_timeout_ms / 1e3), vehicle)?)
        }
    };
    run_vehicle(&o, backend, stop)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn line(y: f64, n: usize) -> Vec<TrajPoint> {
        (0..n).map(|i| TrajPoint { t: i as f64 * 0.1, x: i as f64 * 0.05, y, yaw: 0.0, v: 0.5 }).collect()
    }

    #[test]
    fn a_plan_close_to_the_tracked_one_confirms_it_a_different_one_replaces_it() {
        let current = Trajectory::new(line(0.0, 100));
        assert!(!deviates(&current, &line(0.05, 50), 2.0, 0.25));
        assert!(deviates(&current, &line(0.5, 50), 2.0, 0.25));
        // Only the first compare_length metres count.
        let mut far_end = line(0.0, 100);
        for p in far_end.iter_mut().skip(60) {
            p.y = 1.0;
        }
        assert!(!deviates(&current, &far_end, 2.0, 0.25));
        assert!(deviates(&current, &far_end, 4.0, 0.25));
    }

    #[test]
    fn a_plan_that_starts_against_the_cars_motion_is_refused() {
        let cfg = PurePursuitConfig::default();
        // From rest: a short crawl, then 0.6 m in reverse, then forward (a three-point turn).
        let mut pts: Vec<TrajPoint> = Vec::new();
        let mut x = 0.0;
        for i in 0..40 {
            let v = if i < 2 { 0.0 } else if i < 14 { -0.5 } else { 0.5 };
            pts.push(TrajPoint { t: i as f64 * 0.1, x, y: 0.0, yaw: 0.0, v });
            x += v * 0.1;
        }
        let reverse_first = Trajectory::new(pts);
        let forward = Trajectory::new(line(0.0, 40));
        // A car rolling forward cannot start in reverse; one rolling backwards can, and it cannot
        // start forward; a standing car can start either way.
        let why = against_motion(&reverse_first, 0.8, &cfg).expect("reverse plan for a car rolling forward");
        assert!(why.contains("reverse") && why.contains("0.80 m/s"), "{why}");
        assert_eq!(against_motion(&reverse_first, -0.3, &cfg), None);
        assert_eq!(against_motion(&reverse_first, 0.0, &cfg), None);
        assert_eq!(against_motion(&forward, 0.8, &cfg), None);
        assert!(against_motion(&forward, -0.3, &cfg).is_some());
        // The option is validated like the others.
        let mut o = RunOptions::new(BrokerUrl::parse("mqtt://127.0.0.1:1883").unwrap(), "car", "SS", Pose::new(0.0, 0.0, 0.0));
        o.against_motion_speed = f64::NAN;
        assert!(o.validate().is_err());
    }

    #[test]
    fn a_car_on_schedule_offers_the_rest_of_its_trajectory_from_the_next_plans_start() {
        let vehicle = rstp_proto::Vehicle::f1tenth();
        // 0.5 m/s along y = 0, started at run time `t0`.
        let tracker = |t0: f64| PurePursuit::new(Trajectory::new(line(0.0, 100)), vehicle.clone(), PurePursuitConfig::default()).starting_at(t0);
        let mut a = Active {
            tracker: tracker(2.0),
            fresh: Instant::now(),
            request_id: 1,
            plan_id: "srv-1".into(),
        };
        let on = |t: f64| State {
            x: 0.5 * (t - 2.0),
            y: 0.0,
            yaw: 0.0,
            v: 0.5,
        };
        a.tracker.control(3.0, &on(3.0));
        // Asked at 3.0 s for a plan starting at 3.3 s: the trajectory from its t = 1.3 s on.
        let r = remainder(&a, 3.3, 0.1, 0.2).unwrap();
        assert_eq!(r[0].t, 0.0);
        assert!((r[0].x - 0.65).abs() < 1e-9, "{:?}", r[0]);
        assert!(r.windows(2).all(|w| w[1].t > w[0].t));
        assert!(
            (r.last().unwrap().x - 99.0 * 0.05).abs() < 1e-9
                && (r.last().unwrap().t - (9.9 - 1.3)).abs() < 1e-9
        );
        // Before its start (the car waits for it) there is nothing to offer from a later start...
        let waiting = Active {
            tracker: tracker(5.0),
            ..a
        };
        assert!(remainder(&waiting, 4.0, 0.1, 0.2).is_none());
        let mut a = Active {
            tracker: tracker(2.0),
            ..waiting
        };
        // ... nor off the path (0.3 m aside) ...
        a.tracker.control(3.0, &State { y: 0.3, ..on(3.0) });
        assert!(remainder(&a, 3.3, 0.1, 0.2).is_none());
        // ... nor 0.4 m behind the schedule.
        a.tracker.control(
            3.02,
            &State {
                x: on(3.02).x - 0.4,
                ..on(3.02)
            },
        );
        assert!(remainder(&a, 3.3, 0.1, 0.2).is_none());
        a.tracker.control(3.04, &on(3.04));
        assert!(remainder(&a, 3.3, 0.1, 0.2).is_some());
    }

    #[test]
    fn jitter_percentiles() {
        let j = jitter(&[0.1, 0.2, 0.3, 5.0]);
        assert_eq!(j.ticks, 4);
        assert_eq!(j.p50_ms, 0.2);
        assert_eq!(j.max_ms, 5.0);
    }

    #[test]
    fn options_are_checked() {
        let mut o = RunOptions::new(BrokerUrl::parse("127.0.0.1:1883").unwrap(), "car1", "SS", Pose::new(0.0, 0.0, 0.0));
        assert!(o.validate().is_ok());
        o.plan_deadline_s = 0.0;
        assert!(o.validate().is_err());
        let o = RunOptions::new(BrokerUrl::parse("127.0.0.1:1883").unwrap(), "car/1", "SS", Pose::new(0.0, 0.0, 0.0));
        assert!(o.validate().is_err());
    }
}
