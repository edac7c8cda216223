//! The MQTT wire protocol between the onboard binary and the planning service (version 1).
//!
//! Every message is one JSON object carrying `"v": 1` (the protocol version, also in the topic),
//! published under `rstp/v1/{vehicle}/{channel}`:
//!
//! | channel | direction | message | QoS | retain |
//! |---|---|---|---|---|
//! | `pose` | onboard → any | [`PoseMsg`] | 0 | no |
//! | `request` | onboard → server | [`PlanRequest`] | 1 | no |
//! | `plan` | server → onboard | [`PlanMsg`] | 1 | no |
//! | `status` | onboard → any | [`StatusMsg`] (last will: `"state": "offline"`) | 1 | yes |
//! | `obstacles` | perception → onboard | [`ObstaclesMsg`] | 0 | no |
//!
//! The schema, with examples, is documented in `docs/protocol.md`. One function, [`decode`],
//! generic over the message type, reads every message: it checks the version first, then parses
//! and validates ([`Validate`]): non-finite numbers, an unknown version, values out of range and
//! inconsistent fields are rejected with a typed [`WireError`] that says what is wrong.
//! Stamps are seconds since the Unix epoch (f64) on the sender's clock; the machines are expected
//! to be synchronised (NTP/chrony), since the server compares request stamps with its own clock.

use crate::trajectory::{TrajPoint, Trajectory};
use crate::{MovingBox, Pose};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};
use std::fmt;

/// The protocol version this crate speaks.
pub const VERSION: u32 = 1;
/// Prefix of every topic of this version.
pub const TOPIC_ROOT: &str = "rstp/v1";
/// Longest accepted vehicle id.
pub const MAX_VEHICLE_ID_LEN: usize = 64;
/// Largest accepted |speed| of the car or an obstacle (m/s).
pub const MAX_SPEED: f64 = 20.0;
/// Largest accepted |coordinate| (m).
pub const MAX_COORD: f64 = 1.0e4;
/// Largest accepted obstacle size (m).
pub const MAX_OBSTACLE_SIZE: f64 = 20.0;
/// Most obstacles in one message.
pub const MAX_OBSTACLES: usize = 64;
/// Most points in one plan.
pub const MAX_PLAN_POINTS: usize = 10_000;
/// How far after its pose's stamp a request may start its plan (s).
pub const MAX_PLAN_LEAD_S: f64 = 5.0;
/// Largest accepted composition weight nu (the paper sweeps 0.2 ... 8).
pub const MAX_COMPOSITION_WEIGHT: f64 = 20.0;

/// Why a message was rejected.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum WireError {
    #[error("malformed JSON: {0}")]
    Json(String),
    #[error("unknown protocol version {got} (this build speaks version {VERSION})")]
    Version { got: u32 },
    #[error("field {field} is not a finite number ({value})")]
    NotFinite { field: String, value: f64 },
    #[error("field {field} = {value} is out of range ({range})")]
    OutOfRange { field: String, value: f64, range: String },
    #[error("invalid vehicle id {0:?}: 1 to 64 characters of A-Z, a-z, 0-9, '_' and '-'")]
    VehicleId(String),
    #[error("the message names vehicle {body:?} but was published on the topic of vehicle {topic:?}")]
    VehicleMismatch { topic: String, body: String },
    #[error("topic {0:?} is not rstp/v1/<vehicle>/<pose|request|plan|status|obstacles>")]
    Topic(String),
    #[error("invalid {what}: {why}")]
    Invalid { what: String, why: String },
    #[error("invalid broker URL {url:?}: {why}")]
    BrokerUrl { url: String, why: String },
}

fn not_finite(field: &str, value: f64) -> WireError {
    WireError::NotFinite { field: field.into(), value }
}

/// Checks that `value` is finite and within `[lo, hi]`.
fn check(field: &str, value: f64, lo: f64, hi: f64) -> Result<(), WireError> {
    if !value.is_finite() {
        return Err(not_finite(field, value));
    }
    if value < lo || value > hi {
        return Err(WireError::OutOfRange { field: field.into(), value, range: format!("{lo} ..= {hi}") });
    }
    Ok(())
}

fn check_version(v: u32) -> Result<(), WireError> {
    if v == VERSION {
        Ok(())
    } else {
        Err(WireError::Version { got: v })
    }
}

fn check_stamp(field: &str, stamp: f64) -> Result<(), WireError> {
    // Seconds since the epoch; 0 ..= year 2500.
    check(field, stamp, 0.0, 1.7e10)
}

/// Checks a vehicle id (it becomes a topic level: no '/', '+', '#').
pub fn check_vehicle_id(id: &str) -> Result<(), WireError> {
    let ok = !id.is_empty()
        && id.len() <= MAX_VEHICLE_ID_LEN
        && id.chars().all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-');
    if ok {
        Ok(())
    } else {
        Err(WireError::VehicleId(id.into()))
    }
}

/// The channels (last topic level).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Channel {
    Pose,
    Request,
    Plan,
    Status,
    Obstacles,
}

impl Channel {
    pub const ALL: [Channel; 5] = [Channel::Pose, Channel::Request, Channel::Plan, Channel::Status, Channel::Obstacles];

    pub fn as_str(self) -> &'static str {
        match self {
            Channel::Pose => "pose",
            Channel::Request => "request",
            Channel::Plan => "plan",
            Channel::Status => "status",
            Channel::Obstacles => "obstacles",
        }
    }
}

impl fmt::Display for Channel {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// `rstp/v1/{vehicle}/{channel}`.
pub fn topic(vehicle: &str, channel: Channel) -> String {
    format!("{TOPIC_ROOT}/{vehicle}/{channel}")
}

/// The subscription filter for one channel of every vehicle: `rstp/v1/+/{channel}`.
pub fn all_vehicles(channel: Channel) -> String {
    format!("{TOPIC_ROOT}/+/{channel}")
}

/// The MQTT v5 shared-subscription form of a filter: `$share/{group}/{filter}`.
pub fn shared(group: &str, filter: &str) -> String {
    format!("$share/{group}/{filter}")
}

/// Splits `rstp/v1/{vehicle}/{channel}` (a `$share/...` prefix is not part of received topics).
pub fn parse_topic(topic: &str) -> Result<(String, Channel), WireError> {
    let bad = || WireError::Topic(topic.into());
    let rest = topic.strip_prefix(TOPIC_ROOT).and_then(|r| r.strip_prefix('/')).ok_or_else(bad)?;
    let (vehicle, channel) = rest.split_once('/').ok_or_else(bad)?;
    let channel = Channel::ALL.into_iter().find(|c| c.as_str() == channel).ok_or_else(bad)?;
    check_vehicle_id(vehicle).map_err(|_| bad())?;
    Ok((vehicle.to_string(), channel))
}

/// Messages that can check themselves after parsing.
pub trait Validate {
    fn validate(&self) -> Result<(), WireError>;
}

/// A planar state: rear-axle pose (m, m, rad) and signed speed (m/s).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct WirePose {
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
    #[serde(default)]
    pub speed: f64,
}

impl WirePose {
    pub fn pose(&self) -> Pose {
        Pose::new(self.x, self.y, self.yaw)
    }

    fn check(&self, prefix: &str) -> Result<(), WireError> {
        check(&format!("{prefix}.x"), self.x, -MAX_COORD, MAX_COORD)?;
        check(&format!("{prefix}.y"), self.y, -MAX_COORD, MAX_COORD)?;
        check(&format!("{prefix}.yaw"), self.yaw, -crate::limits::MAX_YAW, crate::limits::MAX_YAW)?;
        check(&format!("{prefix}.speed"), self.speed, -MAX_SPEED, MAX_SPEED)
    }
}

/// `pose`: the car's localised pose, published at a fixed rate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct PoseMsg {
    pub v: u32,
    pub vehicle: String,
    /// Increases by one per message of this sender.
    pub seq: u64,
    /// When the pose was measured (s since the epoch).
    pub stamp: f64,
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
    pub speed: f64,
}

impl Validate for PoseMsg {
    fn validate(&self) -> Result<(), WireError> {
        check_version(self.v)?;
        check_vehicle_id(&self.vehicle)?;
        check_stamp("stamp", self.stamp)?;
        WirePose { x: self.x, y: self.y, yaw: self.yaw, speed: self.speed }.check("pose")
    }
}

/// One moving obstacle as a perception source saw it: centre (m), velocity (m/s), heading (rad;
/// default the velocity's direction, 0 when standing), box size (m), when it was seen, and
/// (revision 1.2) when it will stop if that is known (`moves_until`).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ObstacleObs {
    /// Track id of the perception source.
    #[serde(default)]
    pub id: u32,
    pub x: f64,
    pub y: f64,
    pub vx: f64,
    pub vy: f64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub yaw: Option<f64>,
    pub length: f64,
    pub width: f64,
    pub stamp: f64,
    /// Revision 1.2: when the box stops (s since the epoch, the sender's clock), where that is
    /// known (a box that parks, a scripted one): it moves at (`vx`, `vy`) from `stamp` until
    /// then and stands afterwards. At or after `stamp`. Absent: it keeps its velocity.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub moves_until: Option<f64>,
}

impl ObstacleObs {
    /// The observation of a scene box at time `t` (scene time), stamped `stamp`.
    /// A moving box's observation also says when it stops (`moves_until`: the scene knows its
    /// `t_end`).
    pub fn from_box(id: u32, b: &MovingBox, t: f64, stamp: f64) -> Self {
        let p = b.pose_at(t);
        let (vx, vy) = b.velocity_at(t);
        let moving = vx != 0.0 || vy != 0.0;
        let moves_until = moving.then(|| stamp + (b.t_end - t).max(0.0));
        Self { id, x: p.x, y: p.y, vx, vy, yaw: Some(p.yaw), length: b.length, width: b.width, stamp, moves_until }
    }

    /// The box this observation predicts, at time `t_now` (same clock as `stamp`) placed at
    /// scene time `t0`: at constant velocity for `horizon_s` after it, or, with `moves_until`,
    /// until then (and standing afterwards, where it stopped).
    pub fn predict(&self, t_now: f64, t0: f64, horizon_s: f64) -> MovingBox {
        let age = (t_now - self.stamp).max(0.0);
        // How long it moves after `stamp`, and of that, after `t_now`.
        let moves_for = self.moves_until.map_or(f64::INFINITY, |u| (u - self.stamp).max(0.0));
        let moved = age.min(moves_for);
        let left = (moves_for - age).clamp(0.0, horizon_s);
        let mut b = MovingBox::constant_velocity(
            self.x + self.vx * moved,
            self.y + self.vy * moved,
            self.vx,
            self.vy,
            self.yaw,
            self.length,
            self.width,
            t0,
            t0 + left,
        );
        if left <= 0.0 && b.speed > 0.0 {
            // Stopped already: it stands, heading as it drove.
            b.speed = 0.0;
            b.t_end = t0 + horizon_s;
        }
        b
    }

    fn check(&self, i: usize) -> Result<(), WireError> {
        let f = |n: &str| format!("obstacles[{i}].{n}");
        check(&f("x"), self.x, -MAX_COORD, MAX_COORD)?;
        check(&f("y"), self.y, -MAX_COORD, MAX_COORD)?;
        check(&f("vx"), self.vx, -MAX_SPEED, MAX_SPEED)?;
        check(&f("vy"), self.vy, -MAX_SPEED, MAX_SPEED)?;
        if let Some(yaw) = self.yaw {
            check(&f("yaw"), yaw, -crate::limits::MAX_YAW, crate::limits::MAX_YAW)?;
        }
        check(&f("length"), self.length, 1e-3, MAX_OBSTACLE_SIZE)?;
        check(&f("width"), self.width, 1e-3, MAX_OBSTACLE_SIZE)?;
        check_stamp(&f("stamp"), self.stamp)?;
        if let Some(u) = self.moves_until {
            check_stamp(&f("moves_until"), u)?;
            check(&f("moves_until - stamp"), u - self.stamp, 0.0, 1.7e10)?;
        }
        Ok(())
    }
}

fn check_obstacles(obs: &[ObstacleObs]) -> Result<(), WireError> {
    if obs.len() > MAX_OBSTACLES {
        return Err(WireError::Invalid {
            what: "obstacles".into(),
            why: format!("{} obstacles, at most {MAX_OBSTACLES} are accepted", obs.len()),
        });
    }
    obs.iter().enumerate().try_for_each(|(i, o)| o.check(i))
}

/// `obstacles`: moving-obstacle observations of a perception source (in simulation: the
/// simulated world).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ObstaclesMsg {
    pub v: u32,
    pub vehicle: String,
    pub seq: u64,
    pub stamp: f64,
    pub obstacles: Vec<ObstacleObs>,
}

impl Validate for ObstaclesMsg {
    fn validate(&self) -> Result<(), WireError> {
        check_version(self.v)?;
        check_vehicle_id(&self.vehicle)?;
        check_stamp("stamp", self.stamp)?;
        check_obstacles(&self.obstacles)
    }
}

/// `request`: everything a server needs to plan for this vehicle, so that any instance can
/// answer it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct PlanRequest {
    pub v: u32,
    pub vehicle: String,
    /// Increases per request of this vehicle (the plan names it).
    pub request_id: u64,
    /// When the request's pose was measured (s since the epoch); the server drops requests older
    /// than its deadline.
    pub stamp: f64,
    /// The scene (map) the vehicle drives in, by the scene file's `name`; the server refuses
    /// other scenes.
    pub scene: String,
    /// Start of the plan.
    pub pose: WirePose,
    /// When the plan starts (s since the epoch, the car's clock; `None`: at `stamp`): a car
    /// that knows planning takes a while asks for a plan that starts once it will have arrived,
    /// and the moving obstacles are predicted for that time. At most [`MAX_PLAN_LEAD_S`] after
    /// `stamp`, never before it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub start_stamp: Option<f64>,
    /// Goal (reached at rest); `None`: the scene's goal.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub goal: Option<WirePose>,
    /// Moving obstacles (constant-velocity predictions are made from them).
    #[serde(default)]
    pub obstacles: Vec<ObstacleObs>,
    /// How the learned planner composes its models for this request (paper eq. (compose));
    /// `None`, or a `None` field: the server's defaults (`rstp-server serve --rule --weights`).
    /// Planners without composition (Hybrid A*) ignore it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub composition: Option<CompositionMsg>,
    /// The trajectory the car is driving, for the server to confirm ([`TrackedPlan`]); `None`:
    /// the car drives nothing (or is off its trajectory) and wants a new plan.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tracked: Option<TrackedPlan>,
}

/// Most characters of a plan id.
pub const MAX_PLAN_ID_LEN: usize = 128;

/// The rest of the trajectory a car is driving, sent with a request so that a server can
/// *confirm* it instead of planning anew: when it is still clear of the map and of the request's
/// moving obstacles (predicted afresh) and ends at the request's goal, the server answers with a
/// plan that [`PlanMsg::confirms`] it, in milliseconds; otherwise it plans. The car sends it only
/// while it drives on the trajectory's schedule (within a tolerance), so that the check's timing
/// holds. Any server instance can confirm it (nothing is remembered between requests).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct TrackedPlan {
    /// The id of the plan the trajectory came from (the plan the car adopted).
    pub plan_id: String,
    /// The trajectory from the request's start on: `t = 0` at the request's start
    /// (`start_stamp`, else `stamp`: [`PlanRequest::start`]), strictly increasing, at least 2 points.
    pub trajectory: Vec<TrajPoint>,
}

fn check_plan_id(field: &str, id: &str) -> Result<(), WireError> {
    if id.is_empty() || id.len() > MAX_PLAN_ID_LEN {
        return Err(WireError::Invalid {
            what: field.into(),
            why: format!("must be 1 to {MAX_PLAN_ID_LEN} characters"),
        });
    }
    Ok(())
}

/// Points finite and in range, at most [`MAX_PLAN_POINTS`]; `field` names them in errors.
fn check_points(field: &str, points: &[TrajPoint]) -> Result<(), WireError> {
    if points.len() > MAX_PLAN_POINTS {
        return Err(WireError::Invalid {
            what: field.into(),
            why: format!("{} points, at most {MAX_PLAN_POINTS}", points.len()),
        });
    }
    for (i, p) in points.iter().enumerate() {
        check(&format!("{field}[{i}].t"), p.t, -1.0e4, 1.0e4)?;
        WirePose {
            x: p.x,
            y: p.y,
            yaw: p.yaw,
            speed: p.v,
        }
        .check(&format!("{field}[{i}]"))?;
    }
    Ok(())
}

impl TrackedPlan {
    fn check(&self) -> Result<(), WireError> {
        check_plan_id("tracked.plan_id", &self.plan_id)?;
        check_points("tracked.trajectory", &self.trajectory)?;
        Trajectory::new(self.trajectory.clone())
            .validate()
            .map_err(|e| WireError::Invalid {
                what: "tracked.trajectory".into(),
                why: e.to_string(),
            })?;
        match self.trajectory.first() {
            Some(p) if p.t.abs() <= 1e-6 => Ok(()),
            Some(p) => Err(WireError::Invalid {
                what: "tracked.trajectory".into(),
                why: format!(
                    "must start at t = 0 (the request's start), starts at t = {}",
                    p.t
                ),
            }),
            None => Ok(()),
        }
    }
}

/// The composition rule (paper eq. (compose) and the two rules it is compared with).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum CompositionRule {
    /// `eps = eps_u + sum_i nu_i (eps_i(O_i) - eps_u)` with one shared unconditional eps_u (the paper).
    Shared,
    /// `eps = eps_u + sum_i nu_i (eps_i(O_i) - eps_i(mask 0))` (the potential-based diffusion code).
    PerModel,
    /// `eps = nu_base eps_u + sum_i nu_i eps_i(O_i)` (naive).
    Sum,
}

/// Per-request composition settings of a [`PlanRequest`].
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct CompositionMsg {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rule: Option<CompositionRule>,
    /// nu_i of every obstacle term, 0 ..= [`MAX_COMPOSITION_WEIGHT`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub obstacle_weight: Option<f64>,
    /// nu_base, the unconditional term's weight (rule `sum` only), 0 ..= [`MAX_COMPOSITION_WEIGHT`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub base_weight: Option<f64>,
}

impl CompositionMsg {
    /// Weights finite and in range; a base weight only with the `sum` rule.
    pub fn check(&self) -> Result<(), WireError> {
        for (field, w) in [("composition.obstacle_weight", self.obstacle_weight), ("composition.base_weight", self.base_weight)] {
            if let Some(w) = w {
                check(field, w, 0.0, MAX_COMPOSITION_WEIGHT)?;
            }
        }
        if self.base_weight.is_some() && self.rule != Some(CompositionRule::Sum) {
            return Err(WireError::Invalid {
                what: "composition".into(),
                why: "base_weight enters only the rule \"sum\"; set \"rule\": \"sum\" or leave base_weight out".into(),
            });
        }
        Ok(())
    }
}

impl PlanRequest {
    /// When the plan starts: `start_stamp`, or the pose's `stamp`.
    pub fn start(&self) -> f64 {
        self.start_stamp.unwrap_or(self.stamp)
    }

    /// Whether a request that parsed but did not validate can still be answered with a refusal
    /// (revision 1.2): its version, vehicle id and stamp are valid, so that the answer names the
    /// request as the car knows it (`request_id`, `request_stamp`). Its `start_stamp` is copied
    /// only where valid ([`Self::valid_start_stamp`]).
    pub fn answerable(&self) -> bool {
        check_version(self.v).is_ok() && check_vehicle_id(&self.vehicle).is_ok() && check_stamp("stamp", self.stamp).is_ok()
    }

    /// `start_stamp` where it is valid (0 ..= [`MAX_PLAN_LEAD_S`] after `stamp`).
    pub fn valid_start_stamp(&self) -> Option<f64> {
        self.start_stamp.filter(|s| check("start_stamp - stamp", s - self.stamp, 0.0, MAX_PLAN_LEAD_S).is_ok())
    }
}

impl Validate for PlanRequest {
    fn validate(&self) -> Result<(), WireError> {
        check_version(self.v)?;
        check_vehicle_id(&self.vehicle)?;
        check_stamp("stamp", self.stamp)?;
        if let Some(s) = self.start_stamp {
            check("start_stamp - stamp", s - self.stamp, 0.0, MAX_PLAN_LEAD_S)?;
        }
        if self.scene.is_empty() || self.scene.len() > 128 {
            return Err(WireError::Invalid { what: "scene".into(), why: "must be 1 to 128 characters".into() });
        }
        self.pose.check("pose")?;
        if let Some(g) = &self.goal {
            g.check("goal")?;
        }
        if let Some(c) = &self.composition {
            c.check()?;
        }
        if let Some(t) = &self.tracked {
            t.check()?;
        }
        check_obstacles(&self.obstacles)
    }
}

/// Status of a plan: `ok` (drive the trajectory), `stop` (no acceptable trajectory: stop) or,
/// from revision 1.2, `refused` (the request cannot be planned as it stands: stop; `reason`
/// says why).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "lowercase")]
pub enum PlanStatus {
    Ok,
    Stop,
    Refused,
}

/// The goal criterion (revision 1.2): a car is *at the goal* when its rear-axle centre is within
/// [`GOAL_TOLERANCE_M`] of the goal's, its heading within [`GOAL_YAW_TOLERANCE_DEG`] of the
/// goal's and its |speed| below [`GOAL_SPEED_TOLERANCE`]. A car at the goal stops requesting; a
/// server answers a request whose pose is at its goal with [`PlanMsg::goal_reached`].
pub const GOAL_TOLERANCE_M: f64 = 0.15;
/// See [`GOAL_TOLERANCE_M`] (degrees).
pub const GOAL_YAW_TOLERANCE_DEG: f64 = 20.0;
/// See [`GOAL_TOLERANCE_M`] (m/s).
pub const GOAL_SPEED_TOLERANCE: f64 = 0.05;

/// Whether a car at (`x`, `y`, `yaw`) rolling at `speed` is at the goal `goal` by the goal
/// criterion ([`GOAL_TOLERANCE_M`]).
pub fn at_goal(x: f64, y: f64, yaw: f64, speed: f64, goal: &Pose) -> bool {
    (x - goal.x).hypot(y - goal.y) <= GOAL_TOLERANCE_M
        && crate::pose::wrap_angle(yaw - goal.yaw).abs().to_degrees() <= GOAL_YAW_TOLERANCE_DEG
        && speed.abs() < GOAL_SPEED_TOLERANCE
}

/// `plan`: the server's answer to one request.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct PlanMsg {
    pub v: u32,
    pub vehicle: String,
    /// Unique per server instance and plan: `{server}-{counter}`.
    pub plan_id: String,
    /// The request this plan answers.
    pub request_id: u64,
    /// The stamp of that request (its pose's time), copied.
    pub request_stamp: f64,
    /// When the trajectory's `t = 0` is (the request's `start_stamp`, copied; `None`: at
    /// `request_stamp`). The car drives the trajectory on this clock.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub start_stamp: Option<f64>,
    /// When the plan was published (s since the epoch, server clock).
    pub stamp: f64,
    pub status: PlanStatus,
    /// Why a stop plan is a stop; for an ok plan that [`replaces`](Self::replaces) the tracked
    /// trajectory, why that one failed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reason: Option<String>,
    /// The trajectory; `t` in seconds from the plan's start ([`Self::start`]: `start_stamp`, else
    /// `request_stamp`), strictly increasing, at least 2 points for `ok`; empty for `stop` and
    /// `refused`.
    pub trajectory: Vec<TrajPoint>,
    /// Wall-clock planning time (ms).
    pub planning_ms: f64,
    /// The planner that made it (`rstp`, `hybrid_astar`).
    pub planner: String,
    /// The server instance that made it.
    pub server: String,
    /// `Some(id)`: this plan confirms the trajectory of plan `id` that the request said the car
    /// drives ([`PlanRequest::tracked`]); `trajectory` is that trajectory as the request sent it,
    /// checked against the request's obstacles (`planning_ms` is the check's time). The car keeps
    /// its schedule on it. `None`: a new plan.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub confirms: Option<String>,
    /// `Some(id)`: a new plan made because the request's tracked trajectory (of plan `id`) failed
    /// the server's check (`reason` says why): the car drives this one instead. `None`: the
    /// request offered no trajectory, or the server does not confirm (`--no-confirm`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub replaces: Option<String>,
    /// Revision 1.2: true when the request's pose is at its goal by the goal criterion
    /// ([`at_goal`]): the answer is `ok` with a trajectory that stands there, and the car is at
    /// its goal and stops requesting. Absent (false) otherwise.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub goal_reached: bool,
}

impl PlanMsg {
    pub fn trajectory(&self) -> Trajectory {
        Trajectory::new(self.trajectory.clone())
    }

    /// When the trajectory's `t = 0` is: `start_stamp`, or the request's stamp.
    pub fn start(&self) -> f64 {
        self.start_stamp.unwrap_or(self.request_stamp)
    }
}

impl Validate for PlanMsg {
    fn validate(&self) -> Result<(), WireError> {
        check_version(self.v)?;
        check_vehicle_id(&self.vehicle)?;
        check_stamp("request_stamp", self.request_stamp)?;
        check_stamp("stamp", self.stamp)?;
        if let Some(s) = self.start_stamp {
            check("start_stamp - request_stamp", s - self.request_stamp, 0.0, MAX_PLAN_LEAD_S)?;
        }
        check("planning_ms", self.planning_ms, 0.0, 1.0e7)?;
        check_plan_id("plan_id", &self.plan_id)?;
        if let Some(id) = &self.replaces {
            check_plan_id("replaces", id)?;
        }
        if let Some(id) = &self.confirms {
            check_plan_id("confirms", id)?;
            if self.status != PlanStatus::Ok {
                return Err(WireError::Invalid { what: "confirms".into(), why: "only an ok plan confirms a trajectory".into() });
            }
        }
        let only_ok = |what: &str, set: bool| match set && self.status != PlanStatus::Ok {
            true => Err(WireError::Invalid { what: what.into(), why: "only an ok plan carries it".into() }),
            false => Ok(()),
        };
        only_ok("goal_reached", self.goal_reached)?;
        if self.status == PlanStatus::Refused {
            only_ok("replaces", self.replaces.is_some())?;
            if self.reason.as_deref().is_none_or(str::is_empty) {
                return Err(WireError::Invalid { what: "reason".into(), why: "a refused request's answer says why".into() });
            }
        }
        check_points("trajectory", &self.trajectory)?;
        match self.status {
            PlanStatus::Ok => Trajectory::new(self.trajectory.clone())
                .validate()
                .map_err(|e| WireError::Invalid { what: "trajectory".into(), why: e.to_string() }),
            PlanStatus::Stop | PlanStatus::Refused if !self.trajectory.is_empty() => Err(WireError::Invalid {
                what: "trajectory".into(),
                why: "a stop or refused plan carries no trajectory".into(),
            }),
            PlanStatus::Stop | PlanStatus::Refused => Ok(()),
        }
    }
}

/// What the vehicle is doing.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "lowercase")]
pub enum VehicleState {
    /// Connected, waiting for a plan.
    Online,
    /// Tracking a plan.
    Driving,
    /// Stopped by the failsafe (see `reason`).
    Stopped,
    /// At rest at the goal.
    Goal,
    /// Disconnected (the last will, or a clean shutdown).
    Offline,
}

/// `status` (retained): the vehicle's state; the broker publishes the last will
/// (`"state": "offline"`) when the vehicle's connection dies.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct StatusMsg {
    pub v: u32,
    pub vehicle: String,
    pub state: VehicleState,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reason: Option<String>,
    pub stamp: f64,
}

impl Validate for StatusMsg {
    fn validate(&self) -> Result<(), WireError> {
        check_version(self.v)?;
        check_vehicle_id(&self.vehicle)?;
        check_stamp("stamp", self.stamp)
    }
}

/// The JSON Schema (draft 2020-12) of every message, by channel, as `docs/schema/{channel}.schema.json`
/// holds them: derived from these types, so they cannot drift (a test compares them with the
/// files; `RSTP_WRITE_SCHEMAS=1 cargo test -p rstp-proto schema` rewrites the files). The
/// ranges and cross-field rules of [`Validate`] are the document's (docs/protocol.md); the
/// schemas give the shape: fields, types, required ones, no unknown ones.
pub fn schemas() -> Vec<(Channel, serde_json::Value)> {
    fn one<T: JsonSchema>(channel: Channel, what: &str) -> (Channel, serde_json::Value) {
        let mut s = schemars::schema_for!(T);
        s.insert("$id".into(), format!("https://rstp.invalid/schema/v1/{channel}.schema.json").into());
        s.insert(
            "description".into(),
            format!("{what}, published on rstp/v1/{{vehicle}}/{channel} (protocol version 1, revision {REVISION}; docs/protocol.md).").into(),
        );
        (channel, s.to_value())
    }
    vec![
        one::<PoseMsg>(Channel::Pose, "The car's localised pose"),
        one::<PlanRequest>(Channel::Request, "A plan request of a car"),
        one::<PlanMsg>(Channel::Plan, "The planning service's answer to one request"),
        one::<StatusMsg>(Channel::Status, "The car's state (retained; the last will is one)"),
        one::<ObstaclesMsg>(Channel::Obstacles, "Moving-obstacle observations of a perception source"),
    ]
}

/// The newest revision of version 1 this crate speaks (docs/protocol.md, "Revisions").
pub const REVISION: &str = "1.2";

/// Encodes a message as JSON bytes. Validation is the caller's business; non-finite numbers
/// become `null`, which the decoder rejects.
pub fn encode<T: Serialize>(msg: &T) -> Vec<u8> {
    // Serialising plain structs of numbers and strings into a Vec cannot fail.
    serde_json::to_vec(msg).unwrap_or_default()
}

/// Parses and validates a message. The version is checked first, so a message of another
/// version says so instead of complaining about its fields.
pub fn decode<T: for<'de> Deserialize<'de> + Validate>(bytes: &[u8]) -> Result<T, WireError> {
    #[derive(Deserialize)]
    struct Versioned {
        v: Option<serde_json::Value>,
    }
    let head: Versioned = serde_json::from_slice(bytes).map_err(|e| WireError::Json(e.to_string()))?;
    match head.v {
        None => return Err(WireError::Json("missing field `v` (the protocol version)".into())),
        Some(serde_json::Value::Number(n)) if n.as_u64() == Some(u64::from(VERSION)) => {}
        Some(serde_json::Value::Number(n)) => {
            return Err(WireError::Version { got: n.as_u64().and_then(|v| u32::try_from(v).ok()).unwrap_or(u32::MAX) })
        }
        Some(other) => return Err(WireError::Json(format!("field `v` must be a number, got {other}"))),
    }
    let msg: T = serde_json::from_slice(bytes).map_err(|e| WireError::Json(e.to_string()))?;
    msg.validate()?;
    Ok(msg)
}

/// Checks that a message for `body_vehicle` arrived on the topic of `topic_vehicle`.
pub fn check_same_vehicle(topic_vehicle: &str, body_vehicle: &str) -> Result<(), WireError> {
    if topic_vehicle == body_vehicle {
        Ok(())
    } else {
        Err(WireError::VehicleMismatch { topic: topic_vehicle.into(), body: body_vehicle.into() })
    }
}

/// Seconds since the Unix epoch now (the stamps' clock).
pub fn now_stamp() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs_f64())
        .unwrap_or(0.0)
}

/// A broker address: `mqtt://host:port` (or `tcp://`, or bare `host:port`; port default 1883),
/// `mqtts://host:port` (TLS, port default 8883).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BrokerUrl {
    pub host: String,
    pub port: u16,
    pub tls: bool,
}

impl BrokerUrl {
    pub fn parse(url: &str) -> Result<Self, WireError> {
        let bad = |why: &str| WireError::BrokerUrl { url: url.into(), why: why.into() };
        let (tls, rest) = if let Some(r) = url.strip_prefix("mqtts://").or_else(|| url.strip_prefix("ssl://")) {
            (true, r)
        } else if let Some(r) = url.strip_prefix("mqtt://").or_else(|| url.strip_prefix("tcp://")) {
            (false, r)
        } else if url.contains("://") {
            return Err(bad("the scheme must be mqtt://, tcp://, mqtts:// or ssl://"));
        } else {
            (false, url)
        };
        let rest = rest.trim_end_matches('/');
        if rest.contains('/') || rest.contains('?') {
            return Err(bad("expected host[:port] after the scheme, nothing more"));
        }
        let (host, port) = match rest.rsplit_once(':') {
            Some((h, p)) => (h, p.parse::<u16>().map_err(|_| bad("the port must be a number 1 ..= 65535"))?),
            None => (rest, if tls { 8883 } else { 1883 }),
        };
        if host.is_empty() {
            return Err(bad("no host"));
        }
        if port == 0 {
            return Err(bad("port 0"));
        }
        Ok(Self { host: host.to_string(), port, tls })
    }
}

impl fmt::Display for BrokerUrl {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}://{}:{}", if self.tls { "mqtts" } else { "mqtt" }, self.host, self.port)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn request() -> PlanRequest {
        PlanRequest {
            v: VERSION,
            vehicle: "car1".into(),
            request_id: 7,
            stamp: 1.7e9,
            scene: "SS".into(),
            pose: WirePose { x: 0.86, y: 0.03, yaw: 0.0, speed: 0.5 },
            start_stamp: Some(1.7e9 + 0.4),
            goal: Some(WirePose { x: 2.79, y: 3.37, yaw: -0.09, speed: 0.0 }),
            obstacles: vec![ObstacleObs { id: 1, x: 3.5, y: 1.2, vx: -0.4, vy: 0.0, yaw: None, length: 0.6, width: 0.4, stamp: 1.7e9, moves_until: None }],
            composition: Some(CompositionMsg { rule: Some(CompositionRule::Shared), obstacle_weight: Some(0.3), base_weight: None }),
            tracked: Some(TrackedPlan {
                plan_id: "srv-0".into(),
                trajectory: vec![
                    TrajPoint { t: 0.0, x: 0.9, y: 0.03, yaw: 0.0, v: 0.5 },
                    TrajPoint { t: 0.1, x: 0.95, y: 0.03, yaw: 0.0, v: 0.5 },
                ],
            }),
        }
    }

    fn plan() -> PlanMsg {
        PlanMsg {
            v: VERSION,
            vehicle: "car1".into(),
            plan_id: "srv-1".into(),
            request_id: 7,
            request_stamp: 1.7e9,
            start_stamp: Some(1.7e9 + 0.4),
            stamp: 1.7e9 + 0.1,
            status: PlanStatus::Ok,
            reason: None,
            trajectory: vec![
                TrajPoint { t: 0.0, x: 0.86, y: 0.03, yaw: 0.0, v: 0.0 },
                TrajPoint { t: 0.1, x: 0.9, y: 0.03, yaw: 0.0, v: 0.4 },
            ],
            planning_ms: 12.5,
            planner: "hybrid_astar".into(),
            server: "srv".into(),
            confirms: None,
            replaces: None,
            goal_reached: false,
        }
    }

    #[test]
    fn messages_round_trip() {
        let r = request();
        assert_eq!(decode::<PlanRequest>(&encode(&r)).unwrap(), r);
        let p = plan();
        assert_eq!(decode::<PlanMsg>(&encode(&p)).unwrap(), p);
        let pose = PoseMsg { v: 1, vehicle: "a-b_9".into(), seq: 3, stamp: 1.7e9, x: 1.0, y: -2.0, yaw: 3.0, speed: -0.5 };
        assert_eq!(decode::<PoseMsg>(&encode(&pose)).unwrap(), pose);
        let s = StatusMsg { v: 1, vehicle: "car1".into(), state: VehicleState::Offline, reason: None, stamp: 1.0 };
        let text = String::from_utf8(encode(&s)).unwrap();
        assert!(text.contains("\"state\":\"offline\""), "{text}");
        assert_eq!(decode::<StatusMsg>(text.as_bytes()).unwrap(), s);
        let o = ObstaclesMsg { v: 1, vehicle: "car1".into(), seq: 0, stamp: 1.7e9, obstacles: r.obstacles.clone() };
        assert_eq!(decode::<ObstaclesMsg>(&encode(&o)).unwrap(), o);
    }

    #[test]
    fn documented_example_parses() {
        let text = r#"{"v":1,"vehicle":"car1","request_id":12,"stamp":1765692000.25,"scene":"CS_1",
            "pose":{"x":0.86,"y":0.03,"yaw":0.0,"speed":0.0},
            "obstacles":[{"id":1,"x":3.5,"y":1.2,"vx":-0.4,"vy":0.0,"length":0.6,"width":0.4,"stamp":1765692000.2}]}"#;
        let r: PlanRequest = decode(text.as_bytes()).unwrap();
        assert_eq!(r.goal, None);
        assert_eq!(r.obstacles.len(), 1);
    }

    #[test]
    fn malformed_messages_are_rejected_with_the_reason() {
        assert!(matches!(decode::<PlanRequest>(b"{not json"), Err(WireError::Json(_))));
        assert!(matches!(decode::<PlanRequest>(b"{}"), Err(WireError::Json(m)) if m.contains("`v`")));
        let mut r = request();
        r.v = 2;
        assert_eq!(decode::<PlanRequest>(&encode(&r)), Err(WireError::Version { got: 2 }));
        // NaN serialises as null: rejected as malformed.
        let mut r = request();
        r.pose.x = f64::NAN;
        assert!(matches!(decode::<PlanRequest>(&encode(&r)), Err(WireError::Json(_))));
        // Validation catches it on a value built in code.
        assert!(matches!(r.validate(), Err(WireError::NotFinite { field, .. }) if field == "pose.x"));
        let mut r = request();
        r.pose.speed = 300.0;
        assert!(matches!(r.validate(), Err(WireError::OutOfRange { field, .. }) if field == "pose.speed"));
        let mut r = request();
        r.obstacles[0].width = -1.0;
        assert!(matches!(r.validate(), Err(WireError::OutOfRange { field, .. }) if field == "obstacles[0].width"));
        let mut r = request();
        r.vehicle = "car/1".into();
        assert!(matches!(r.validate(), Err(WireError::VehicleId(_))));
        // Unknown fields are refused (a typo must not silently drop data).
        let text = String::from_utf8(encode(&request())).unwrap().replacen("\"scene\"", "\"sceen\"", 1);
        assert!(matches!(decode::<PlanRequest>(text.as_bytes()), Err(WireError::Json(_))));
        // Plans: times must increase, stop plans are empty.
        let mut p = plan();
        p.trajectory[1].t = 0.0;
        assert!(matches!(p.validate(), Err(WireError::Invalid { .. })));
        let mut p = plan();
        p.status = PlanStatus::Stop;
        assert!(p.validate().is_err());
        p.trajectory.clear();
        assert!(p.validate().is_ok());
        let mut p = plan();
        p.trajectory[0].yaw = f64::INFINITY;
        assert!(matches!(p.validate(), Err(WireError::NotFinite { .. })));
    }

    #[test]
    fn composition_is_optional_and_checked() {
        // Absent: the server's defaults; present: the rule's wire name and finite weights in range.
        let mut r = request();
        r.composition = None;
        assert!(!String::from_utf8(encode(&r)).unwrap().contains("composition"));
        let text = r#"{"v":1,"vehicle":"car1","request_id":1,"stamp":1765692000.25,"scene":"CS_1",
            "pose":{"x":0.86,"y":0.03,"yaw":0.0},"composition":{"rule":"per_model","obstacle_weight":0.8}}"#;
        let c = decode::<PlanRequest>(text.as_bytes()).unwrap().composition.unwrap();
        assert_eq!((c.rule, c.obstacle_weight, c.base_weight), (Some(CompositionRule::PerModel), Some(0.8), None));
        let with = |c: CompositionMsg| PlanRequest { composition: Some(c), ..request() }.validate();
        let field = |e: Result<(), WireError>| match e {
            Err(WireError::OutOfRange { field, .. }) | Err(WireError::NotFinite { field, .. }) => field,
            other => panic!("{other:?}"),
        };
        assert_eq!(field(with(CompositionMsg { obstacle_weight: Some(-0.1), ..Default::default() })), "composition.obstacle_weight");
        assert_eq!(field(with(CompositionMsg { obstacle_weight: Some(f64::NAN), ..Default::default() })), "composition.obstacle_weight");
        assert_eq!(field(with(CompositionMsg { obstacle_weight: Some(1e3), ..Default::default() })), "composition.obstacle_weight");
        // The base weight means something only for the sum rule: refused elsewhere, not ignored.
        assert!(matches!(with(CompositionMsg { base_weight: Some(5.0), ..Default::default() }), Err(WireError::Invalid { .. })));
        assert!(with(CompositionMsg { rule: Some(CompositionRule::Sum), base_weight: Some(5.0), obstacle_weight: Some(0.8) }).is_ok());
        for bad in [r#""rule":"average""#, r#""weight":1"#] {
            let t = text.replace(r#""rule":"per_model""#, bad);
            assert!(matches!(decode::<PlanRequest>(t.as_bytes()), Err(WireError::Json(_))), "{t}");
        }
    }

    #[test]
    fn a_plan_starts_at_the_requests_start_stamp_which_may_not_precede_its_pose_or_lie_far_ahead() {
        let mut r = request();
        assert_eq!(r.start(), 1.7e9 + 0.4);
        r.start_stamp = None;
        assert_eq!(r.start(), r.stamp);
        assert!(!String::from_utf8(encode(&r)).unwrap().contains("start_stamp"), "absent means at the pose's stamp");
        for bad in [r.stamp - 0.1, r.stamp + MAX_PLAN_LEAD_S + 0.1, f64::INFINITY] {
            let e = PlanRequest { start_stamp: Some(bad), ..request() }.validate();
            assert!(matches!(&e, Err(WireError::OutOfRange { field, .. }) | Err(WireError::NotFinite { field, .. }) if field == "start_stamp - stamp"), "{bad}: {e:?}");
        }
        let p = plan();
        assert_eq!(p.start(), 1.7e9 + 0.4);
        assert_eq!(PlanMsg { start_stamp: None, ..plan() }.start(), p.request_stamp);
        assert!(PlanMsg { start_stamp: Some(p.request_stamp - 1.0), ..plan() }.validate().is_err());
    }

    #[test]
    fn a_request_may_offer_the_tracked_trajectory_and_a_plan_may_confirm_it() {
        // Both optional: absent fields are not written, and older messages still decode.
        let r = PlanRequest {
            tracked: None,
            ..request()
        };
        assert!(!String::from_utf8(encode(&r)).unwrap().contains("tracked"));
        assert!(!String::from_utf8(encode(&plan()))
            .unwrap()
            .contains("confirms"));
        let confirm = PlanMsg {
            confirms: Some("srv-0".into()),
            ..plan()
        };
        assert_eq!(decode::<PlanMsg>(&encode(&confirm)).unwrap(), confirm);
        // A stop confirms nothing.
        let e = PlanMsg {
            status: PlanStatus::Stop,
            trajectory: vec![],
            ..confirm.clone()
        }
        .validate();
        assert!(
            matches!(&e, Err(WireError::Invalid { what, .. }) if what == "confirms"),
            "{e:?}"
        );
        // The tracked trajectory: an id, at least 2 finite points, increasing times from t = 0.
        let with = |f: &dyn Fn(&mut TrackedPlan)| {
            let mut r = request();
            if let Some(t) = r.tracked.as_mut() {
                f(t);
            }
            r.validate()
        };
        assert!(with(&|_| ()).is_ok());
        let what = |e: Result<(), WireError>| match e {
            Err(WireError::Invalid { what, .. }) => what,
            Err(WireError::OutOfRange { field, .. }) | Err(WireError::NotFinite { field, .. }) => {
                field
            }
            other => panic!("{other:?}"),
        };
        assert_eq!(what(with(&|t| t.plan_id.clear())), "tracked.plan_id");
        assert_eq!(
            what(with(&|t| t.trajectory.truncate(1))),
            "tracked.trajectory"
        );
        assert_eq!(
            what(with(&|t| t.trajectory[1].t = 0.0)),
            "tracked.trajectory"
        );
        assert_eq!(
            what(with(&|t| t.trajectory.iter_mut().for_each(|p| p.t += 0.3))),
            "tracked.trajectory"
        );
        assert_eq!(
            what(with(&|t| t.trajectory[1].x = f64::NAN)),
            "tracked.trajectory[1].x"
        );
    }

    #[test]
    fn topics() {
        assert_eq!(topic("car1", Channel::Plan), "rstp/v1/car1/plan");
        assert_eq!(all_vehicles(Channel::Request), "rstp/v1/+/request");
        assert_eq!(shared("planners", &all_vehicles(Channel::Request)), "$share/planners/rstp/v1/+/request");
        assert_eq!(parse_topic("rstp/v1/car1/request").unwrap(), ("car1".to_string(), Channel::Request));
        assert!(parse_topic("rstp/v2/car1/request").is_err());
        assert!(parse_topic("rstp/v1/car1/other").is_err());
        assert!(parse_topic("rstp/v1/car1").is_err());
        assert!(check_same_vehicle("a", "b").is_err());
    }

    #[test]
    fn broker_urls() {
        assert_eq!(BrokerUrl::parse("mqtt://127.0.0.1:1884").unwrap(), BrokerUrl { host: "127.0.0.1".into(), port: 1884, tls: false });
        assert_eq!(BrokerUrl::parse("localhost").unwrap().port, 1883);
        assert_eq!(BrokerUrl::parse("mqtts://broker.lab").unwrap(), BrokerUrl { host: "broker.lab".into(), port: 8883, tls: true });
        assert!(BrokerUrl::parse("http://x").is_err());
        assert!(BrokerUrl::parse("mqtt://x:notaport").is_err());
        assert!(BrokerUrl::parse("mqtt://:1883").is_err());
    }

    #[test]
    fn observations_predict_constant_velocity_boxes() {
        let o = ObstacleObs { id: 0, x: 3.5, y: 1.2, vx: -0.4, vy: 0.0, yaw: None, length: 0.6, width: 0.4, stamp: 100.0, moves_until: None };
        // Seen 0.5 s ago: 0.2 m further west now (scene time 0).
        let b = o.predict(100.5, 0.0, 10.0);
        let p = b.pose_at(0.0);
        assert!((p.x - 3.3).abs() < 1e-12 && (p.y - 1.2).abs() < 1e-12);
        assert!((b.pose_at(1.0).x - 2.9).abs() < 1e-12);
        let (vx, vy) = b.velocity_at(0.5);
        assert!((vx + 0.4).abs() < 1e-12 && vy.abs() < 1e-12);
        // A standing box keeps its reported heading.
        let s = ObstacleObs { vx: 0.0, yaw: Some(0.7), ..o }.predict(100.0, 0.0, 10.0);
        assert_eq!(s.pose_at(3.0), Pose::new(3.5, 1.2, 0.7));
    }

    #[test]
    fn an_observation_that_says_when_its_box_stops_predicts_it_standing_from_then_on() {
        // Seen at 100 driving west at 0.4 m/s, stopping at 101.5.
        let o = ObstacleObs { id: 0, x: 3.5, y: 1.2, vx: -0.4, vy: 0.0, yaw: None, length: 0.6, width: 0.4, stamp: 100.0, moves_until: Some(101.5) };
        assert!(o.check(0).is_ok());
        // Predicted from 100.5 (scene t = 0): 0.2 m on, 1 s more of driving, then it stands.
        let b = o.predict(100.5, 0.0, 60.0);
        assert!((b.pose_at(0.0).x - 3.3).abs() < 1e-12);
        assert!((b.pose_at(1.0).x - 2.9).abs() < 1e-12);
        assert!((b.pose_at(30.0).x - 2.9).abs() < 1e-12, "it parks where it stopped");
        assert_eq!(b.velocity_at(2.0), (0.0, 0.0));
        assert!((b.pose_at(30.0).yaw - std::f64::consts::PI).abs() < 1e-12, "heading as it drove");
        // Predicted after it stopped: standing where it stopped.
        let late = o.predict(103.0, 0.0, 60.0);
        assert!((late.pose_at(0.0).x - 2.9).abs() < 1e-12 && (late.pose_at(10.0).x - 2.9).abs() < 1e-12);
        assert!(!late.moves());
        // Without it, the same observation drives on at constant velocity (as in revision 1.1).
        let cv = ObstacleObs { moves_until: None, ..o }.predict(100.5, 0.0, 60.0);
        assert!((cv.pose_at(30.0).x - (3.3 - 12.0)).abs() < 1e-9);
        // Before its stamp, out of range, absent from the JSON when not set; older messages decode.
        assert!(matches!(ObstacleObs { moves_until: Some(99.0), ..o }.check(0), Err(WireError::OutOfRange { field, .. }) if field == "obstacles[0].moves_until - stamp"));
        assert!(ObstacleObs { moves_until: Some(f64::NAN), ..o }.check(0).is_err());
        assert!(!String::from_utf8(encode(&ObstacleObs { moves_until: None, ..o })).unwrap().contains("moves_until"));
        let text = br#"{"v":1,"vehicle":"car1","seq":1,"stamp":100.0,"obstacles":[{"id":0,"x":3.5,"y":1.2,"vx":-0.4,"vy":0.0,"length":0.6,"width":0.4,"stamp":100.0}]}"#;
        assert_eq!(decode::<ObstaclesMsg>(text).unwrap().obstacles[0].moves_until, None);
    }

    #[test]
    fn a_scene_box_is_observed_with_the_time_it_stops() {
        // CS_1's box: 0.4 m/s west from t = 0 to 7.1 s.
        let b = MovingBox { length: 0.6, width: 0.4, x: 3.5, y: 1.2, yaw: std::f64::consts::PI, speed: 0.4, t_start: 0.0, t_end: 7.1 };
        let o = ObstacleObs::from_box(0, &b, 2.0, 1000.0);
        assert!((o.moves_until.unwrap() - 1005.1).abs() < 1e-9);
        // Its prediction is the box itself.
        let p = o.predict(1000.0, 0.0, 60.0);
        for t in [0.0, 3.0, 5.1, 8.0, 40.0] {
            assert!(p.pose_at(t).distance(&b.pose_at(2.0 + t)) < 1e-9, "t = {t}");
        }
        // Parked: observed standing, nothing more to say.
        let parked = ObstacleObs::from_box(0, &b, 9.0, 1000.0);
        assert_eq!((parked.vx, parked.vy, parked.moves_until), (0.0, 0.0, None));
    }

    #[test]
    fn refused_answers_say_why_and_carry_nothing_else() {
        let refused = PlanMsg { status: PlanStatus::Refused, trajectory: vec![], reason: Some("start outside the bounds".into()), ..plan() };
        assert!(String::from_utf8(encode(&refused)).unwrap().contains(r#""status":"refused""#));
        assert_eq!(decode::<PlanMsg>(&encode(&refused)).unwrap(), refused);
        let what = |p: PlanMsg| match p.validate() {
            Err(WireError::Invalid { what, .. }) => what,
            other => panic!("{other:?}"),
        };
        assert_eq!(what(PlanMsg { reason: None, ..refused.clone() }), "reason");
        assert_eq!(what(PlanMsg { trajectory: plan().trajectory, ..refused.clone() }), "trajectory");
        assert_eq!(what(PlanMsg { confirms: Some("a".into()), ..refused.clone() }), "confirms");
        assert_eq!(what(PlanMsg { replaces: Some("a".into()), ..refused.clone() }), "replaces");
        assert_eq!(what(PlanMsg { goal_reached: true, ..refused }), "goal_reached");
    }

    #[test]
    fn the_goal_criterion_and_the_goal_reached_flag() {
        let g = Pose::new(2.0, 3.0, 0.1);
        assert!(at_goal(2.1, 3.1, 0.2, 0.01, &g));
        assert!(!at_goal(2.2, 3.0, 0.1, 0.0, &g), "0.2 m off");
        assert!(!at_goal(2.0, 3.0, 0.1 + 25f64.to_radians(), 0.0, &g), "25 degrees off");
        assert!(!at_goal(2.0, 3.0, 0.1, 0.06, &g), "rolling");
        assert!(at_goal(2.0, 3.0, 0.1 + 2.0 * std::f64::consts::PI, -0.04, &g), "headings wrap");
        // Written only when true; older plans decode as false.
        assert!(!String::from_utf8(encode(&plan())).unwrap().contains("goal_reached"));
        let at = PlanMsg { goal_reached: true, ..plan() };
        assert!(String::from_utf8(encode(&at)).unwrap().contains(r#""goal_reached":true"#));
        assert_eq!(decode::<PlanMsg>(&encode(&at)).unwrap(), at);
        assert!(PlanMsg { status: PlanStatus::Stop, trajectory: vec![], ..at }.validate().is_err());
    }

    #[test]
    fn the_schemas_in_docs_are_those_of_the_types() {
        // docs/schema/ is generated from the types; rewrite it with RSTP_WRITE_SCHEMAS=1.
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../docs/schema");
        let write = std::env::var_os("RSTP_WRITE_SCHEMAS").is_some();
        let schemas = schemas();
        assert_eq!(schemas.len(), Channel::ALL.len());
        for (channel, schema) in schemas {
            let path = dir.join(format!("{channel}.schema.json"));
            let text = serde_json::to_string_pretty(&schema).unwrap() + "\n";
            if write {
                std::fs::create_dir_all(&dir).unwrap();
                std::fs::write(&path, &text).unwrap();
            }
            let on_disk = std::fs::read_to_string(&path).unwrap_or_default();
            assert!(on_disk == text, "{} differs from the {channel} message's type: regenerate with RSTP_WRITE_SCHEMAS=1 cargo test -p rstp-proto schema", path.display());
        }
    }

    #[test]
    fn the_schemas_refuse_unknown_fields_and_name_the_required_ones() {
        let plan = schemas().into_iter().find(|(c, _)| *c == Channel::Plan).unwrap().1;
        assert_eq!(plan["additionalProperties"], serde_json::Value::Bool(false));
        let required: Vec<&str> = plan["required"].as_array().unwrap().iter().map(|v| v.as_str().unwrap()).collect();
        for f in ["v", "vehicle", "plan_id", "request_id", "request_stamp", "stamp", "status", "trajectory", "planning_ms", "planner", "server"] {
            assert!(required.contains(&f), "{f} not required: {required:?}");
        }
        for f in ["start_stamp", "reason", "confirms", "replaces", "goal_reached"] {
            assert!(!required.contains(&f), "{f} required");
        }
        let text = plan.to_string();
        assert!(text.contains("refused") && text.contains("goal_reached"), "{text}");
        let obstacles = schemas().into_iter().find(|(c, _)| *c == Channel::Obstacles).unwrap().1;
        assert!(obstacles.to_string().contains("moves_until"));
    }
}
