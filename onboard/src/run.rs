//! `rstp-onboard run`: the car side of the MQTT deployment (protocol: `rstp_proto::wire`,
//! docs/protocol.md).
//!
//! A control loop at `control_hz` (50 Hz) reads the pose from the backend (the simulated car, or
//! UDP from the real car's localisation), publishes it (`pose`, `pose_hz`), asks for plans
//! (`request`, `replan_hz`, with the obstacle observations) and drives the newest valid plan with
//! pure pursuit. A client thread keeps the MQTT v5 connection (rumqttc, `tcp_nodelay`, last will
//! `offline` on the retained `status` topic) and hands plans to the loop.
//!
//! The car's decisions (the failsafe stop, which plan is driven, latency compensation,
//! confirmation) are the pure state machine [`crate::decisions`]; [`run_vehicle`] is the I/O
//! around it: it reads the clock, the MQTT thread's events and the backend's pose, feeds them to
//! [`Decisions`], and carries out its commands, messages and log notes.
//!
//! A caller that shows the run live (`rstp-server demo`'s status line) passes
//! `RunOptions::progress`: the car's [`Progress`] (run time, speed, plans, stops, state) is kept
//! there, a few times a second. The MQTT options' shared part is [`crate::mqtt::client_options`].

use crate::decisions::{Decisions, Event as DecisionEvent, Output};
pub use crate::decisions::{Progress, StopEvent, Tally};
use crate::plan_lead::PlanLead;
use crate::pure_pursuit::PurePursuitConfig;
use crate::sim::{Command, SimCar, SimConfig};
use crate::udp::UdpLink;
use rstp_proto::auth::{PlanKey, MAC_PROPERTY};
use rstp_proto::wire::{
    self, BrokerUrl, Channel, ObstacleObs, ObstaclesMsg, PlanMsg, StatusMsg, VehicleState, WireError,
};
use rstp_proto::record::{Recorder, Recording};
use rstp_proto::stats::percentile_sorted;
use rstp_proto::{Pose, Scene, State, TrajPoint, Trajectory};
use rumqttc::v5::mqttbytes::v5::{LastWill, Packet};
use rumqttc::v5::mqttbytes::QoS;
use rumqttc::v5::{Client, Event, MqttOptions};
use serde::Serialize;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tracing::{debug, info, warn};

/// Settings of a run.
#[derive(Debug, Clone)]
pub struct RunOptions {
    pub broker: BrokerUrl,
    pub client_id: String,
    pub username: Option<String>,
    pub password: Option<String>,
    /// The PEM files of TLS to an `mqtts://` broker (the CA, optionally a client certificate).
    pub tls: crate::mqtt::TlsFiles,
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
    /// Which plan is driven (see [`crate::decisions`]). Defaults 0.25 m and 2 m.
    pub switch_threshold_m: f64,
    pub compare_length_m: f64,
    pub pure_pursuit: PurePursuitConfig,
    /// Goal reached at rest within these tolerances. Defaults the protocol's goal criterion
    /// (`wire::at_goal`): 0.15 m, 20 deg, 0.05 m/s.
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
    /// Where the run keeps its [`Progress`] (for a live status line): updated every
    /// [`PROGRESS_EVERY_S`] of run time and once more at the end. Default None.
    pub progress: Option<Arc<Mutex<Progress>>>,
    /// The key shared with the planning service (`--plan-key`): plans without its valid MAC
    /// are refused unread (`rstp_proto::auth`). None (default): plans are not checked.
    pub plan_key: Option<PlanKey>,
    /// The car never commands a faster |speed| than this (m/s, `--max-speed`), on every
    /// backend. None (default): the vehicle's own limits only.
    pub max_speed: Option<f64>,
    /// Where the car's poses, commands, status, received plans and obstacle observations are
    /// recorded (`--record`, [`rstp_proto::record`]). None (default): not recorded.
    pub recorder: Option<Recorder>,
}

impl RunOptions {
    pub fn new(broker: BrokerUrl, vehicle: &str, scene_name: &str, goal: Pose) -> Self {
        Self {
            broker,
            client_id: format!("rstp-onboard-{vehicle}-{}", std::process::id()),
            username: None,
            password: None,
            tls: crate::mqtt::TlsFiles::default(),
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
            goal_tolerance_m: wire::GOAL_TOLERANCE_M,
            goal_yaw_tolerance_deg: wire::GOAL_YAW_TOLERANCE_DEG,
            stopped_speed: wire::GOAL_SPEED_TOLERANCE,
            timeout_s: Some(120.0),
            exit_at_goal: true,
            composition: None,
            offer_cross_track_m: 0.1,
            offer_along_track_m: 0.2,
            against_motion_speed: 0.1,
            progress: None,
            plan_key: None,
            max_speed: None,
            recorder: None,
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
        if let Some(v) = self.max_speed {
            if !(v.is_finite() && v > 0.0) {
                return Err(RunError::Config(format!("--max-speed must be a positive number of m/s, got {v}")));
            }
        }
        if self.password.is_some() && self.username.is_none() {
            return Err(RunError::Config("--password needs --username".into()));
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
    #[error(transparent)]
    Tls(#[from] crate::mqtt::TlsError),
    #[error("cannot start the MQTT thread: {0}")]
    Thread(String),
    #[error("ros2: {0}")]
    Ros2(String),
}

/// Where the car's pose comes from and its commands go.
pub enum Backend {
    /// The simulated car in the scene (its moving boxes are the obstacles it reports).
    Sim { car: Box<SimCar>, scene: Box<Scene>, executed: Vec<TrajPoint> },
    /// The real car over UDP (see docs/protocol.md).
    Udp(UdpLink),
    /// The real car over ROS 2 (see [`crate::ros2`], docs/f1tenth.md).
    #[cfg(feature = "ros2")]
    Ros2(Box<crate::ros2::Ros2Link>),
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
            #[cfg(feature = "ros2")]
            Backend::Ros2(link) => link.poll_pose(),
        }
    }

    fn held_steer(&self) -> f64 {
        match self {
            Backend::Sim { car, .. } => car.steer(),
            Backend::Udp(link) => link.last_steer(),
            #[cfg(feature = "ros2")]
            Backend::Ros2(link) => link.last_steer(),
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
            #[cfg(feature = "ros2")]
            Backend::Ros2(link) => link.send_command(cmd, stop),
        }
    }

    /// The car's status, where the backend has a channel of its own for it (ROS 2).
    fn status(&mut self, _json: &[u8]) {
        #[cfg(feature = "ros2")]
        if let Backend::Ros2(link) = self {
            link.send_status(_json);
        }
    }

    /// The last command of a run: speed 0, steering held (a simulated car is not stepped again).
    fn end(&mut self, cmd: Command, stop: Option<&str>) {
        match self {
            Backend::Sim { .. } => {}
            Backend::Udp(link) => link.send_command(cmd, stop),
            #[cfg(feature = "ros2")]
            Backend::Ros2(link) => link.send_final(cmd.steer, stop.unwrap_or("run ended")),
        }
    }

    /// Obstacle observations the backend received itself (ROS 2's obstacle topic).
    fn received_obstacles(&mut self) -> Vec<ObstaclesMsg> {
        match self {
            #[cfg(feature = "ros2")]
            Backend::Ros2(link) => link.poll_obstacles(),
            _ => vec![],
        }
    }

    /// Whether the obstacle observations come over MQTT (`obstacles`): the real car's, unless
    /// its ROS 2 link has an obstacle topic.
    fn obstacles_over_mqtt(&self) -> bool {
        match self {
            Backend::Sim { .. } => false,
            Backend::Udp(_) => true,
            #[cfg(feature = "ros2")]
            Backend::Ros2(link) => !link.has_obstacle_topic(),
        }
    }

    fn vehicle(&self) -> &rstp_proto::Vehicle {
        match self {
            Backend::Sim { scene, .. } => &scene.vehicle,
            Backend::Udp(link) => link.vehicle(),
            #[cfg(feature = "ros2")]
            Backend::Ros2(link) => link.vehicle(),
        }
    }

    fn obstacles(&self, stamp: f64) -> Option<Vec<ObstacleObs>> {
        match self {
            Backend::Sim { car, scene, .. } => Some(
                scene.obstacles.iter().enumerate().map(|(i, b)| ObstacleObs::from_box(i as u32, b, car.time(), stamp)).collect(),
            ),
            _ => None,
        }
    }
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
    /// What the car decided: plans, requests, stops (their keys are the report's own in JSON).
    #[serde(flatten)]
    pub decisions: Tally,
    pub duration_s: f64,
    pub final_pose: Pose,
    pub jitter: Jitter,
    /// Sim only: the true states, one per tick.
    #[serde(skip)]
    pub executed: Trajectory,
    /// Why the run ended.
    pub ended: RunEnd,
    /// Why the failsafe held the car when the run ended (None: it did not).
    pub final_stop: Option<String>,
    /// The exit code of `rstp-onboard run` for this run ([`RunReport::outcome`]).
    pub exit_code: u8,
}

/// Why a run ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum RunEnd {
    /// At rest at the goal (sim).
    Goal,
    /// The simulated car collided.
    Collision,
    /// `timeout_s` ran out.
    Timeout,
    /// Stopped on request (SIGINT, SIGTERM, or the caller's stop flag).
    Stopped,
}

/// How a run went, as the exit code of `rstp-onboard run` and `rstp-server demo` says it
/// (docs/deployment.md, "Exit codes"). Errors (bad arguments, a missing file, no MQTT thread)
/// are not outcomes: `rstp-onboard` exits 1 for them (and clap 2 for a usage error),
/// `rstp-server` 2.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Outcome {
    /// 0: the goal was reached (no collision), or the run was stopped on request.
    Success,
    /// 3: the simulated car collided.
    Collision,
    /// 4: the run timed out before the goal while the car was driving.
    GoalNotReached,
    /// 5: the run timed out before the goal with the failsafe holding the car (no plan, stale
    /// plans, a stop plan, the broker lost, no pose).
    Failsafe,
}

impl Outcome {
    pub fn exit_code(self) -> u8 {
        match self {
            Outcome::Success => 0,
            Outcome::Collision => 3,
            Outcome::GoalNotReached => 4,
            Outcome::Failsafe => 5,
        }
    }
}

/// The exit codes, for `--help` texts.
pub const EXIT_CODES_HELP: &str = "Exit codes: 0 goal reached (or stopped by SIGINT/SIGTERM), 3 collision, 4 timed out before the goal while driving, 5 timed out with the failsafe holding the car (no plan, stale or stop plans, broker lost), 1 error, 2 usage error.";

impl RunReport {
    /// How the run went.
    pub fn outcome(&self) -> Outcome {
        outcome_of(self.ended, self.collision.is_some(), self.reached_goal, self.final_stop.is_some())
    }
}

fn outcome_of(ended: RunEnd, collision: bool, reached_goal: bool, failsafe: bool) -> Outcome {
    if collision {
        Outcome::Collision
    } else if reached_goal || ended == RunEnd::Stopped {
        Outcome::Success
    } else if failsafe {
        Outcome::Failsafe
    } else {
        Outcome::GoalNotReached
    }
}

enum Incoming {
    Connected,
    Disconnected(String),
    Plan(Result<PlanMsg, WireError>, Instant),
    /// A plan refused before it was parsed (unsigned or wrongly signed), and why.
    Refused(String),
    Obstacles(ObstaclesMsg),
}

/// With a plan key, checks the plan's MAC (the [`MAC_PROPERTY`] user properties) before it is
/// parsed; Err: why it is refused.
fn check_plan_mac(key: Option<&PlanKey>, topic: &str, p: &rumqttc::v5::mqttbytes::v5::Publish) -> Result<(), String> {
    let Some(key) = key else { return Ok(()) };
    let macs: Vec<&str> = p
        .properties
        .iter()
        .flat_map(|props| props.user_properties.iter())
        .filter(|(k, _)| k == MAC_PROPERTY)
        .map(|(_, v)| v.as_str())
        .collect();
    key.verify(topic, &p.payload, &macs).map_err(|e| e.to_string())
}

fn status_bytes(vehicle: &str, state: VehicleState, reason: Option<String>) -> Vec<u8> {
    wire::encode(&status_msg(vehicle, state, reason))
}

/// The status message, stamped now.
fn status_msg(vehicle: &str, state: VehicleState, reason: Option<String>) -> StatusMsg {
    StatusMsg { v: wire::VERSION, vehicle: vehicle.into(), state, reason, stamp: wire::now_stamp() }
}

/// The car's MQTT options: the shared part ([`crate::mqtt::client_options`]: 5 s keep-alive,
/// 2 s connection timeout), the transport (TLS for `mqtts://`) and the last will `offline` on the
/// retained `status` topic.
fn mqtt_options(o: &RunOptions) -> Result<MqttOptions, RunError> {
    let credentials = o.username.as_deref().map(|u| (u, o.password.as_deref().unwrap_or_default()));
    let mut m = crate::mqtt::client_options(o.client_id.clone(), &o.broker, 5, 2, credentials);
    crate::mqtt::set_transport(&mut m, &o.broker, &o.tls)?;
    m.set_last_will(LastWill::new(
        wire::topic(&o.vehicle, Channel::Status),
        status_bytes(&o.vehicle, VehicleState::Offline, Some("connection lost (last will)".into())),
        QoS::AtLeastOnce,
        true,
        None,
    ));
    Ok(m)
}

/// The MQTT thread: connection, (re)subscription, decoding.
fn spawn_mqtt(o: &RunOptions, listen_obstacles: bool, stop: Arc<AtomicBool>) -> Result<(Client, mpsc::Receiver<Incoming>, std::thread::JoinHandle<()>), RunError> {
    let (client, mut conn) = Client::new(mqtt_options(o)?, 256);
    let (tx, rx) = mpsc::channel();
    let c = client.clone();
    let vehicle = o.vehicle.clone();
    let plan_topic = wire::topic(&vehicle, Channel::Plan);
    let obstacles_topic = wire::topic(&vehicle, Channel::Obstacles);
    let plan_key = o.plan_key.clone();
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
                            // Authenticated (with a key) before anything is parsed; decoded and
                            // validated here; the vehicle and the request are checked by `Decisions`.
                            let _ = match check_plan_mac(plan_key.as_ref(), &topic, &p) {
                                Ok(()) => tx.send(Incoming::Plan(wire::decode::<PlanMsg>(&p.payload), at)),
                                Err(why) => tx.send(Incoming::Refused(why)),
                            };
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
            if connected {
                leave(&mut conn, &c, &vehicle);
            }
        })
        .map_err(|e| RunError::Thread(e.to_string()))?;
    Ok((client, rx, h))
}

/// The clean end of a connection: the retained `offline` status ("run ended"), acknowledged
/// by the broker, then DISCONNECT, then reading until the broker closes the connection (at most
/// [`LEAVE_WITHIN`] in all). Closing the socket earlier, with bytes still unread in it (the
/// status's PUBACK, a plan), makes the kernel reset the connection, and a broker that has not yet
/// read the DISCONNECT then publishes the last will ("connection lost") over the status.
fn leave(conn: &mut rumqttc::v5::Connection, c: &Client, vehicle: &str) {
    use rumqttc::v5::RecvTimeoutError;
    use rumqttc::Outgoing;
    // Let out what the control loop queued last, until the event loop idles (at most 0.3 s:
    // plans may keep coming): then the status is the only request queued, and the next outgoing
    // publish is it. (Were it not, the DISCONNECT still follows the status, and the broker
    // handles a connection's packets in order.)
    let drained_by = Instant::now() + Duration::from_millis(300);
    loop {
        let wait = Duration::from_millis(30).min(drained_by.saturating_duration_since(Instant::now()));
        if wait.is_zero() {
            break;
        }
        match conn.recv_timeout(wait) {
            Err(RecvTimeoutError::Timeout) => break,
            Ok(Ok(_)) => {}
            Ok(Err(_)) | Err(RecvTimeoutError::Disconnected) => return,
        }
    }
    let until = Instant::now() + LEAVE_WITHIN;
    let left = || until.saturating_duration_since(Instant::now());
    let status = status_bytes(vehicle, VehicleState::Offline, Some("run ended".into()));
    if c.try_publish(wire::topic(vehicle, Channel::Status), QoS::AtLeastOnce, true, status).is_err() {
        return;
    }
    let mut pkid = None;
    let mut acked = false;
    let mut disconnecting = false;
    while !left().is_zero() {
        match conn.recv_timeout(left()) {
            Ok(Ok(Event::Outgoing(Outgoing::Publish(id)))) if pkid.is_none() => pkid = Some(id),
            Ok(Ok(Event::Incoming(Packet::PubAck(ack)))) if pkid == Some(ack.pkid) && !disconnecting => {
                acked = true;
                disconnecting = true;
                if c.try_disconnect().is_err() {
                    break;
                }
            }
            Ok(Ok(_)) => {}
            // The broker closed the connection after our DISCONNECT (or it failed): done.
            Ok(Err(_)) | Err(_) => break,
        }
    }
    if !acked {
        warn!(%vehicle, "the broker did not acknowledge the final status within {LEAVE_WITHIN:?}");
    }
    debug!(%vehicle, acked, "left the broker");
}

/// How long the clean end of the connection may take.
const LEAVE_WITHIN: Duration = Duration::from_secs(2);

/// How often (run time, s) [`run_vehicle`] updates `RunOptions::progress`.
pub const PROGRESS_EVERY_S: f64 = 0.1;

/// Stores the car's progress where `RunOptions::progress` says (a poisoned lock is taken over:
/// the progress is only ever overwritten whole).
fn report_progress(to: Option<&Arc<Mutex<Progress>>>, decisions: &Decisions) {
    if let Some(p) = to {
        *p.lock().unwrap_or_else(|e| e.into_inner()) = decisions.progress();
    }
}

/// Where the loop's messages go.
struct Topics {
    pose: String,
    request: String,
    obstacles: String,
    status: String,
    /// And the recording, if any.
    recorder: Option<Recorder>,
}

/// Records what the car does (see [`RunOptions::recorder`]).
fn record(rec: &Recorder, o: &Output, params: &rstp_proto::Vehicle, vehicle: &str) {
    match o {
        Output::Command { cmd, stop } => rec.command(vehicle, cmd.speed, cmd.steer, stop.as_deref(), wire::now_stamp()),
        Output::Pose(m) => rec.car_pose(vehicle, params, Pose::new(m.x, m.y, m.yaw), m.speed, m.stamp),
        Output::Obstacles(m) => rec.obstacles(&m.obstacles, m.stamp),
        // The status where it is sent (carry_out).
        Output::Status { .. } | Output::Request(_) | Output::Note(_) => {}
    }
}

/// Carries out the car's decisions: the command to the backend, the messages to the broker,
/// the notes to the log.
fn carry_out(outputs: Vec<Output>, backend: &mut Backend, client: &Client, topics: &Topics, vehicle: &str) {
    for o in outputs {
        if let Some(rec) = &topics.recorder {
            record(rec, &o, backend.vehicle(), vehicle);
        }
        match o {
            Output::Command { cmd, stop } => backend.apply(cmd, stop.as_deref()),
            Output::Pose(msg) => {
                let _ = client.try_publish(topics.pose.clone(), QoS::AtMostOnce, false, wire::encode(&msg));
            }
            Output::Obstacles(msg) => {
                let _ = client.try_publish(topics.obstacles.clone(), QoS::AtMostOnce, false, wire::encode(&msg));
            }
            Output::Request(req) => {
                if let Err(e) = client.try_publish(topics.request.clone(), QoS::AtLeastOnce, false, wire::encode(&req)) {
                    debug!(%vehicle, error = %e, "request not queued");
                }
            }
            Output::Status { state, reason } => {
                let msg = status_msg(vehicle, state, reason);
                if let Some(rec) = &topics.recorder {
                    rec.status(&msg);
                }
                let bytes = wire::encode(&msg);
                backend.status(&bytes);
                let _ = client.try_publish(topics.status.clone(), QoS::AtLeastOnce, true, bytes);
            }
            Output::Note(n) => n.log(vehicle),
        }
    }
}

/// Runs the car until the goal (if `exit_at_goal`), the timeout, a collision (sim) or `stop`:
/// the I/O around [`Decisions`] (the clock, the MQTT thread's events, the backend's pose and
/// commands, the broker).
pub fn run_vehicle(opts: &RunOptions, mut backend: Backend, stop: Arc<AtomicBool>) -> Result<RunReport, RunError> {
    opts.validate()?;
    let is_sim = matches!(backend, Backend::Sim { .. });
    let mqtt_stop = Arc::new(AtomicBool::new(false));
    let (client, rx, mqtt_thread) = spawn_mqtt(opts, backend.obstacles_over_mqtt(), mqtt_stop.clone())?;
    let vehicle = opts.vehicle.clone();
    let topics = Topics {
        pose: wire::topic(&vehicle, Channel::Pose),
        request: wire::topic(&vehicle, Channel::Request),
        obstacles: wire::topic(&vehicle, Channel::Obstacles),
        status: wire::topic(&vehicle, Channel::Status),
        recorder: opts.recorder.clone(),
    };
    let period = Duration::from_secs_f64(1.0 / opts.control_hz);
    let vehicle_params = backend.vehicle().clone();
    let mut decisions = Decisions::new(opts, vehicle_params);

    let started = Instant::now();
    let mut next = started;
    let mut lateness = Vec::new();
    let mut progress_at = f64::NEG_INFINITY;
    let ended: RunEnd;
    info!(%vehicle, broker = %opts.broker, sim = is_sim, authenticated_plans = opts.plan_key.is_some(), "onboard running");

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
            ended = RunEnd::Stopped;
            break;
        }
        if opts.timeout_s.is_some_and(|t| t_run >= t) {
            warn!(%vehicle, t = t_run, "run timed out before the goal");
            ended = RunEnd::Timeout;
            break;
        }
        carry_out(decisions.handle(DecisionEvent::Clock { t: t_run }), &mut backend, &client, &topics, &vehicle);

        // Events from the MQTT thread.
        while let Ok(ev) = rx.try_recv() {
            let ev = match ev {
                Incoming::Connected => DecisionEvent::LinkUp,
                Incoming::Disconnected(why) => DecisionEvent::LinkDown(why),
                Incoming::Obstacles(m) => DecisionEvent::Obstacles(m),
                Incoming::Plan(plan, at) => {
                    if let (Some(rec), Ok(p)) = (&opts.recorder, &plan) {
                        rec.plan(&format!("{vehicle}/{}", p.plan_id), &p.trajectory, p.start(), wire::now_stamp(), true);
                    }
                    DecisionEvent::Plan {
                    plan,
                        received: at.saturating_duration_since(started).as_secs_f64(),
                        stamp: wire::now_stamp(),
                    }
                }
                Incoming::Refused(reason) => DecisionEvent::PlanRefused { reason },
            };
            carry_out(decisions.handle(ev), &mut backend, &client, &topics, &vehicle);
        }
        for m in backend.received_obstacles() {
            carry_out(decisions.handle(DecisionEvent::Obstacles(m)), &mut backend, &client, &topics, &vehicle);
        }

        // The command.
        let measured = backend.measure();
        let steer = backend.held_steer();
        carry_out(decisions.handle(DecisionEvent::Pose { state: measured, steer }), &mut backend, &client, &topics, &vehicle);

        // Goal and the end of a sim run.
        let truth = match &backend {
            Backend::Sim { car, .. } => Some(car.true_state()),
            _ => decisions.last_state(),
        };
        carry_out(decisions.handle(DecisionEvent::Moved { state: truth }), &mut backend, &client, &topics, &vehicle);
        if t_run - progress_at >= PROGRESS_EVERY_S {
            progress_at = t_run;
            report_progress(opts.progress.as_ref(), &decisions);
        }
        if let Backend::Sim { car, .. } = &backend {
            if car.collision().is_some() {
                warn!(%vehicle, t = t_run, "collision: ending the run");
                ended = RunEnd::Collision;
                break;
            }
        }
        if decisions.at_goal() && opts.exit_at_goal {
            ended = RunEnd::Goal;
            break;
        }

        // Publish.
        let stamp = wire::now_stamp();
        let world = backend.obstacles(stamp);
        carry_out(decisions.handle(DecisionEvent::Publish { stamp, world }), &mut backend, &client, &topics, &vehicle);
    }

    // Why the failsafe holds the car, if it does.
    let final_stop = match decisions.progress() {
        Progress { state: VehicleState::Stopped, reason, .. } => reason,
        _ => None,
    };
    // Stop the car (a simulated one is not stepped again), then leave.
    for o in decisions.handle(DecisionEvent::End { steer: backend.held_steer() }) {
        match o {
            Output::Command { cmd, stop } => backend.end(cmd, stop.as_deref()),
            other => carry_out(vec![other], &mut backend, &client, &topics, &vehicle),
        }
    }
    report_progress(opts.progress.as_ref(), &decisions);
    mqtt_stop.store(true, Ordering::Relaxed);
    let _ = mqtt_thread.join();

    let mut report = RunReport {
        vehicle: vehicle.clone(),
        reached_goal: false,
        collision: None,
        min_clearance_m: f64::NAN,
        duration_s: started.elapsed().as_secs_f64(),
        final_pose: opts.goal,
        jitter: jitter(&lateness),
        executed: Trajectory::default(),
        decisions: decisions.tally().clone(),
        ended,
        final_stop,
        exit_code: 0,
    };
    let at_goal = decisions.at_goal();
    match backend {
        Backend::Sim { car, executed, .. } => {
            let s = car.true_state();
            report.final_pose = s.pose();
            report.collision = car.collision().map(|c| [c.t, c.pose.x, c.pose.y]);
            report.min_clearance_m = car.min_clearance();
            report.executed = Trajectory::new(executed);
            report.reached_goal = at_goal && report.collision.is_none();
        }
        _ => {
            report.final_pose = decisions.last_state().map(|s| s.pose()).unwrap_or(opts.goal);
            report.reached_goal = at_goal;
        }
    }
    report.exit_code = report.outcome().exit_code();
    info!(
        %vehicle,
        ended = ?report.ended,
        exit_code = report.exit_code,
        reached_goal = report.reached_goal,
        plans = report.decisions.plans,
        stops = report.decisions.stops.len(),
        duration_s = report.duration_s,
        jitter_p99_ms = report.jitter.p99_ms,
        "run ended"
    );
    Ok(report)
}

/// Nearest-rank percentiles of the tick lateness ([`rstp_proto::stats::percentile_sorted`]).
pub fn jitter(lateness_ms: &[f64]) -> Jitter {
    if lateness_ms.is_empty() {
        return Jitter::default();
    }
    let mut v = lateness_ms.to_vec();
    v.sort_by(f64::total_cmp);
    let pick = |p: f64| percentile_sorted(&v, p);
    Jitter { ticks: v.len(), p50_ms: pick(50.0), p99_ms: pick(99.0), max_ms: v[v.len() - 1] }
}

/// Arguments of `rstp-onboard run`.
#[derive(Debug, Clone, clap::Args)]
pub struct RunArgs {
    /// Broker URL: mqtt://HOST:PORT, or mqtts://HOST:PORT (TLS; with --tls-ca).
    #[arg(long)]
    pub broker: String,
    /// Vehicle id (topic level: A-Z a-z 0-9 _ -).
    #[arg(long)]
    pub vehicle: String,
    /// Where the pose comes from: sim (the simulated car), udp or ros2 (the real car).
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
    /// UDP and ROS 2: stop when no valid pose arrived for this long (ms; default 200 for udp,
    /// 100 for ros2).
    #[arg(long)]
    pub pose_timeout_ms: Option<f64>,
    /// The car never commands a faster |speed| than this (m/s), whatever the plan says; every
    /// backend. First drives: 0.5 to 1.
    #[arg(long)]
    pub max_speed: Option<f64>,
    /// The ROS 2 link (--backend ros2).
    #[cfg(feature = "ros2")]
    #[command(flatten)]
    pub ros2: crate::ros2::Ros2Args,
    #[arg(long)]
    pub username: Option<String>,
    /// Password (default: the environment variable RSTP_MQTT_PASSWORD).
    #[arg(long)]
    pub password: Option<String>,
    /// CA certificate (PEM) that signed the broker's, for an mqtts:// --broker (TLS, rustls).
    #[arg(long, value_name = "FILE")]
    pub tls_ca: Option<std::path::PathBuf>,
    /// Client certificate (PEM) for a broker that asks for one (with --tls-key).
    #[arg(long, value_name = "FILE")]
    pub tls_cert: Option<std::path::PathBuf>,
    /// Private key (PEM) of --tls-cert.
    #[arg(long, value_name = "FILE")]
    pub tls_key: Option<std::path::PathBuf>,
    /// Print the run report as one JSON object.
    #[arg(long)]
    pub json: bool,
    /// Ask the server for this weight nu_i of every obstacle term (default: the server's).
    #[arg(long)]
    pub obstacle_weight: Option<f64>,
    /// File holding the key shared with the planning service (`rstp-server serve --plan-key`):
    /// plans without its valid MAC are refused (docs/protocol.md, "Plan authentication").
    /// Default: the key in the environment variable RSTP_PLAN_KEY; neither: plans unchecked.
    #[arg(long, value_name = "FILE")]
    pub plan_key: Option<std::path::PathBuf>,
    /// Record the run to this MCAP file (Foxglove's schemas, docs/foxglove.md): the car's pose,
    /// footprint, commands and status, the plans it receives, the obstacle observations, the logs.
    #[arg(long, value_name = "FILE.mcap")]
    pub record: Option<std::path::PathBuf>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum BackendKind {
    Sim,
    Udp,
    /// ROS 2 topics over DDS (docs/f1tenth.md).
    #[cfg(feature = "ros2")]
    Ros2,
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
    o.tls = crate::mqtt::TlsFiles { ca: args.tls_ca.clone(), client_cert: args.tls_cert.clone(), client_key: args.tls_key.clone() };
    o.plan_deadline_s = args.plan_deadline_ms / 1e3;
    o.plan_lead = args.plan_lead_ms;
    o.max_speed = args.max_speed;
    o.replan_hz = args.replan_hz;
    o.pose_hz = args.pose_hz;
    o.plan_key = PlanKey::resolve(args.plan_key.as_deref(), std::env::var(rstp_proto::auth::PLAN_KEY_ENV).ok())
        .map_err(|e| RunError::Config(e.to_string()))?;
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
            let timeout = pose_timeout(args.pose_timeout_ms, 200.0)?;
            Backend::Udp(UdpLink::bind(&args.udp_listen, &args.udp_send, timeout, vehicle)?)
        }
        #[cfg(feature = "ros2")]
        BackendKind::Ros2 => {
            o.timeout_s = args.timeout;
            o.exit_at_goal = false;
            let vehicle = scene.as_ref().map(|s| s.vehicle.clone()).unwrap_or_else(rstp_proto::Vehicle::f1tenth);
            let cfg = args.ros2.config(&args.vehicle, pose_timeout(args.pose_timeout_ms, 100.0)?)?;
            Backend::Ros2(Box::new(crate::ros2::Ros2Link::open(cfg, vehicle, &args.vehicle)?))
        }
    };
    // A recording that cannot start is an error before the car moves; one that fails later
    // logs and the run goes on.
    let recording = match &args.record {
        Some(path) => Some(Recording::open(Some(path)).map_err(|e| RunError::Config(e.to_string()))?),
        None => None,
    };
    o.recorder = recording.as_ref().and_then(Recording::recorder);
    if let (Some(rec), Some(scene)) = (&o.recorder, &scene) {
        let mut scene = scene.clone();
        scene.goal = goal;
        rec.scene(&scene, wire::now_stamp());
    }
    let report = run_vehicle(&o, backend, stop);
    if let Some(r) = recording {
        if let Err(e) = r.finish() {
            tracing::error!(error = %e, "the recording is incomplete");
        }
    }
    report
}

/// `--pose-timeout-ms`, or the backend's default.
fn pose_timeout(ms: Option<f64>, default_ms: f64) -> Result<Duration, RunError> {
    let ms = ms.unwrap_or(default_ms);
    if !(ms.is_finite() && ms > 0.0 && ms <= 60_000.0) {
        return Err(RunError::Config(format!("--pose-timeout-ms must be within (0, 60000], got {ms}")));
    }
    Ok(Duration::from_secs_f64(ms / 1e3))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn jitter_percentiles() {
        let j = jitter(&[0.1, 0.2, 0.3, 5.0]);
        assert_eq!(j.ticks, 4);
        assert_eq!(j.p50_ms, 0.2);
        assert_eq!(j.p99_ms, 5.0);
        assert_eq!(j.max_ms, 5.0);
    }

    #[test]
    fn each_way_a_run_ends_has_its_exit_code() {
        use RunEnd::*;
        let code = |ended, collision, goal, failsafe| outcome_of(ended, collision, goal, failsafe).exit_code();
        assert_eq!(code(Goal, false, true, false), 0);
        // A signal (the real car's normal end) is a success wherever the car is.
        assert_eq!(code(Stopped, false, false, true), 0);
        assert_eq!(code(Collision, true, false, false), 3);
        assert_eq!(code(Timeout, false, false, false), 4);
        assert_eq!(code(Timeout, false, false, true), 5);
        // The real car at its goal when the timeout ends the run: a success.
        assert_eq!(code(Timeout, false, true, false), 0);
        let distinct: std::collections::BTreeSet<u8> =
            [Outcome::Success, Outcome::Collision, Outcome::GoalNotReached, Outcome::Failsafe].iter().map(|o| o.exit_code()).collect();
        assert_eq!(distinct.len(), 4);
        assert!(EXIT_CODES_HELP.contains("3 collision") && EXIT_CODES_HELP.contains("5 timed out"));
    }

    #[test]
    fn options_are_checked() {
        let mut o = RunOptions::new(BrokerUrl::parse("127.0.0.1:1883").unwrap(), "car1", "SS", Pose::new(0.0, 0.0, 0.0));
        assert!(o.validate().is_ok());
        o.plan_deadline_s = 0.0;
        assert!(o.validate().is_err());
        o.plan_deadline_s = 0.5;
        o.against_motion_speed = f64::NAN;
        assert!(o.validate().is_err());
        let o = RunOptions::new(BrokerUrl::parse("127.0.0.1:1883").unwrap(), "car/1", "SS", Pose::new(0.0, 0.0, 0.0));
        assert!(o.validate().is_err());
    }
}
