//! Recordings of runs in Foxglove's well-known schemas (feature `record`): the scene, the car, the
//! plans, the candidates of every request and the logs, as channels of a `foxglove::Context`. The
//! context writes them to an MCAP file ([`Recording::open`]) and the planning server can serve the
//! same channels live (a Foxglove WebSocket server on [`Recording::context`]); the SDK does both.
//!
//! Producers never block and never fail: a [`Recorder`] hands each message, still unconverted, to
//! the recording's own thread through a bounded queue ([`QUEUE`]); when the queue is full the message
//! is dropped and counted (a warning for the first). A file that cannot be written logs one error
//! and the rest of the recording is discarded; the run goes on.
//!
//! One clock for every timestamp: the wire stamps' (seconds since the Unix epoch,
//! [`crate::wire::now_stamp`]), as each message's log time and as the time inside it.
//!
//! The topics ([`topics`]) and what they hold are listed in docs/foxglove.md.

use crate::scene::Scene;
use crate::trajectory::TrajPoint;
use crate::vehicle::Vehicle;
use crate::wire::{ObstacleObs, StatusMsg};
use crate::{MovingBox, Pose};
use foxglove::schemas::{
    line_primitive, log, scene_entity_deletion, ArrowPrimitive, Color, CubePrimitive, FrameTransform, KeyValuePair, LinePrimitive,
    Log, Point3, Pose as FgPose, Quaternion, SceneEntity, SceneEntityDeletion, SceneUpdate, TextPrimitive, Timestamp, Vector3,
};
use foxglove::{Channel, Context, McapCompression, McapWriteOptions, RawChannel, Schema};
use std::io::{Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{self, SyncSender, TrySendError};
use std::sync::{Arc, Mutex, RwLock};
use std::thread::JoinHandle;

/// The recording's topics.
pub mod topics {
    /// The map's polygons and the planning bounds (`foxglove.SceneUpdate`).
    pub const MAP: &str = "/map";
    /// The goal: the car's outline there and its heading (`foxglove.SceneUpdate`).
    pub const GOAL: &str = "/goal";
    /// The car's pose: `map` to the vehicle's frame (`foxglove.FrameTransform`).
    pub const TF: &str = "/tf";
    /// The car's footprint where it is (`foxglove.SceneUpdate`).
    pub const FOOTPRINT: &str = "/car/footprint";
    /// The car's commands: speed, steering, the failsafe's stop (JSON).
    pub const COMMAND: &str = "/car/command";
    /// The car's status messages (JSON, the wire's `status`).
    pub const STATUS: &str = "/car/status";
    /// The plans the car received (`foxglove.SceneUpdate`, as [`PLAN`]).
    pub const CAR_PLAN: &str = "/car/plan";
    /// Every request's candidates, one message per batch, coloured by the filter's verdict
    /// (`foxglove.SceneUpdate`; each entity's metadata: request, batch, index, stage, verdict, cost).
    pub const CANDIDATES: &str = "/planner/candidates";
    /// The chosen plan: a line coloured by speed and its poses (`foxglove.SceneUpdate`).
    pub const PLAN: &str = "/planner/plan";
    /// The moving boxes of each request where they are and their predicted paths (`foxglove.SceneUpdate`).
    pub const BOXES: &str = "/planner/boxes";
    /// Every request's plan event: status, reason, timings, the stage trace (JSON).
    pub const EVENTS: &str = "/planner/events";
    /// The obstacle observations (`foxglove.SceneUpdate`).
    pub const OBSTACLES: &str = "/obstacles";
    /// The logs (`foxglove.Log`).
    pub const LOG: &str = "/log";
    /// Every topic, in this order.
    pub const ALL: [&str; 13] = [MAP, GOAL, TF, FOOTPRINT, COMMAND, STATUS, CAR_PLAN, CANDIDATES, PLAN, BOXES, EVENTS, OBSTACLES, LOG];
}

/// The fixed frame every entity is drawn in.
pub const MAP_FRAME: &str = "map";

/// Messages waiting for the recording's thread at most; more are dropped.
pub const QUEUE: usize = 4096;

#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    #[error("recording {path}: {source}")]
    Io { path: String, source: std::io::Error },
    #[error("recording {path}: {msg}")]
    Mcap { path: String, msg: String },
    #[error("recording: {0}")]
    Thread(std::io::Error),
}

/// The channels of a recording (built on its context).
pub struct Channels {
    pub map: Channel<SceneUpdate>,
    pub goal: Channel<SceneUpdate>,
    pub tf: Channel<FrameTransform>,
    pub footprint: Channel<SceneUpdate>,
    pub command: Arc<RawChannel>,
    pub status: Arc<RawChannel>,
    pub car_plan: Channel<SceneUpdate>,
    pub candidates: Channel<SceneUpdate>,
    pub plan: Channel<SceneUpdate>,
    pub boxes: Channel<SceneUpdate>,
    pub events: Arc<RawChannel>,
    pub obstacles: Channel<SceneUpdate>,
    pub log: Channel<Log>,
    /// The newest map and goal, logged again for a live viewer that subscribes late ([`Recorder::relatch`]).
    latched: Mutex<Option<(SceneUpdate, SceneUpdate, u64)>>,
}

/// A JSON channel with a JSON Schema.
fn json_channel(ctx: &Arc<Context>, topic: &str, name: &str, schema: serde_json::Value) -> Result<Arc<RawChannel>, String> {
    let bytes = serde_json::to_vec(&schema).map_err(|e| e.to_string())?;
    ctx.channel_builder(topic)
        .message_encoding("json")
        .schema(Schema::new(name, "jsonschema", bytes))
        .build_raw()
        .map_err(|e| format!("channel {topic}: {e}"))
}

impl Channels {
    fn new(ctx: &Arc<Context>) -> Result<Self, String> {
        let scene = |topic: &str| ctx.channel_builder(topic).build::<SceneUpdate>();
        let command_schema = serde_json::json!({
            "type": "object",
            "title": "rstp.Command",
            "properties": {
                "vehicle": {"type": "string"},
                "speed": {"type": "number", "description": "commanded speed (m/s, negative in reverse)"},
                "steer": {"type": "number", "description": "commanded steering angle (rad)"},
                "stop": {"type": ["string", "null"], "description": "why the failsafe holds the car"}
            },
            "required": ["vehicle", "speed", "steer"]
        });
        let status_schema = serde_json::to_value(schemars::schema_for!(StatusMsg)).map_err(|e| e.to_string())?;
        let event_schema = serde_json::json!({
            "type": "object",
            "title": "rstp.PlanEvent",
            "properties": {
                "vehicle": {"type": "string"},
                "request_id": {"type": "integer"},
                "planner": {"type": "string"},
                "status": {"type": "string", "enum": ["ok", "stop", "refused"]},
                "confirms": {"type": ["string", "null"], "description": "the plan id whose trajectory this answer keeps"},
                "reason": {"type": ["string", "null"]},
                "planning_ms": {"type": "number"},
                "timing_ms": {"type": ["object", "null"]},
                "stages": {"type": "array", "items": {"type": "string"}},
                "batches": {"type": "array", "items": {"type": "object"}},
                "trajectory": {"type": "array", "items": {"type": "object"}}
            },
            "required": ["vehicle", "request_id", "status"]
        });
        Ok(Self {
            map: scene(topics::MAP),
            goal: scene(topics::GOAL),
            tf: ctx.channel_builder(topics::TF).build::<FrameTransform>(),
            footprint: scene(topics::FOOTPRINT),
            command: json_channel(ctx, topics::COMMAND, "rstp.Command", command_schema)?,
            status: json_channel(ctx, topics::STATUS, "rstp.Status", status_schema)?,
            car_plan: scene(topics::CAR_PLAN),
            candidates: scene(topics::CANDIDATES),
            plan: scene(topics::PLAN),
            boxes: scene(topics::BOXES),
            events: json_channel(ctx, topics::EVENTS, "rstp.PlanEvent", event_schema)?,
            obstacles: scene(topics::OBSTACLES),
            log: ctx.channel_builder(topics::LOG).build::<Log>(),
            latched: Mutex::new(None),
        })
    }
}

type Job = Box<dyn FnOnce(&Channels) + Send>;

/// The writing end of a recording: cheap to clone, never blocks (see the module docs).
#[derive(Clone)]
pub struct Recorder {
    tx: SyncSender<Job>,
    dropped: Arc<AtomicU64>,
}

impl std::fmt::Debug for Recorder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Recorder").field("dropped", &self.dropped.load(Ordering::Relaxed)).finish()
    }
}

/// On the recording's thread: the transform `map` → `vehicle` and the footprint (`corners`) at `pose`.
fn log_car(c: &Channels, vehicle: &str, corners: &[[f64; 2]], pose: Pose, speed: f64, stamp: f64) {
    let ns = stamp_nanos(stamp);
    let tf = FrameTransform {
        timestamp: Some(timestamp(stamp)),
        parent_frame_id: MAP_FRAME.into(),
        child_frame_id: vehicle.to_string(),
        translation: Some(Vector3 { x: pose.x, y: pose.y, z: 0.0 }),
        rotation: Some(yaw_quaternion(pose.yaw)),
    };
    c.tf.log_with_time(&tf, ns);
    let mut e = entity(&format!("car/{vehicle}"), stamp);
    e.lines.push(polygon_line(corners, CAR, 0.03));
    e.metadata.push(kv("speed", &format!("{speed:.3}")));
    c.footprint.log_with_time(&SceneUpdate { deletions: vec![], entities: vec![e] }, ns);
}

/// Nanoseconds since the Unix epoch of a stamp (s); 0 for a stamp that is not one.
pub fn stamp_nanos(stamp: f64) -> u64 {
    if stamp.is_finite() && stamp > 0.0 {
        (stamp * 1e9).min(u64::MAX as f64) as u64
    } else {
        0
    }
}

fn timestamp(stamp: f64) -> Timestamp {
    Timestamp::saturating_from_epoch_secs_f64(stamp.max(0.0))
}

impl Recorder {
    /// Queues `job` for the recording's thread; a full queue drops it (counted; the first drop warns).
    pub fn send(&self, job: impl FnOnce(&Channels) + Send + 'static) {
        self.queue(Box::new(job), true);
    }

    fn queue(&self, job: Job, warn: bool) {
        match self.tx.try_send(job) {
            Ok(()) => {}
            Err(TrySendError::Full(_)) => {
                if self.dropped.fetch_add(1, Ordering::Relaxed) == 0 && warn {
                    tracing::warn!("recording: the queue is full, messages are dropped (they are counted at the end)");
                }
            }
            Err(TrySendError::Disconnected(_)) => {}
        }
    }

    /// The scene's map (polygons, bounds) and goal, latched for late live viewers.
    pub fn scene(&self, scene: &Scene, stamp: f64) {
        let (map, goal) = (map_update(scene, stamp), goal_update(&scene.vehicle, &scene.goal, stamp));
        self.send(move |c| {
            let ns = stamp_nanos(stamp);
            c.map.log_with_time(&map, ns);
            c.goal.log_with_time(&goal, ns);
            *c.latched.lock().unwrap_or_else(|p| p.into_inner()) = Some((map, goal, ns));
        });
    }

    /// The map and goal once more (a live viewer subscribed after they were sent).
    pub fn relatch(&self) {
        self.send(|c| {
            if let Some((map, goal, ns)) = c.latched.lock().unwrap_or_else(|p| p.into_inner()).as_ref() {
                c.map.log_with_time(map, *ns);
                c.goal.log_with_time(goal, *ns);
            }
        });
    }

    /// The car's pose: the transform `map` → `vehicle` and its footprint there.
    pub fn car_pose(&self, vehicle: &str, params: &Vehicle, pose: Pose, speed: f64, stamp: f64) {
        let (vehicle, corners) = (vehicle.to_string(), params.footprint(&pose));
        self.send(move |c| log_car(c, &vehicle, &corners, pose, speed, stamp));
    }

    /// A run of the car (a simulated one: the evaluation's tracking), each point's pose and speed
    /// at `origin + t`, as [`Recorder::car_pose`] logs them; one job on the queue.
    pub fn car_run(&self, vehicle: &str, params: &Vehicle, run: Vec<TrajPoint>, origin: f64) {
        let (vehicle, params) = (vehicle.to_string(), params.clone());
        self.send(move |c| {
            for p in &run {
                log_car(c, &vehicle, &params.footprint(&p.pose()), p.pose(), p.v, origin + p.t);
            }
        });
    }

    /// A command to the car (`stop`: why the failsafe holds it).
    pub fn command(&self, vehicle: &str, speed: f64, steer: f64, stop: Option<&str>, stamp: f64) {
        let msg = serde_json::json!({"vehicle": vehicle, "speed": speed, "steer": steer, "stop": stop});
        self.json(topics::COMMAND, msg, stamp);
    }

    /// A status message of the car.
    pub fn status(&self, status: &StatusMsg) {
        if let Ok(msg) = serde_json::to_value(status) {
            self.json(topics::STATUS, msg, status.stamp);
        }
    }

    /// A plan event of the planner (see [`topics::EVENTS`]).
    pub fn event(&self, msg: serde_json::Value, stamp: f64) {
        self.json(topics::EVENTS, msg, stamp);
    }

    fn json(&self, topic: &'static str, msg: serde_json::Value, stamp: f64) {
        self.send(move |c| {
            let channel = match topic {
                topics::COMMAND => &c.command,
                topics::STATUS => &c.status,
                _ => &c.events,
            };
            log_json(channel, &msg, stamp);
        });
    }

    /// A plan (times from its start at `start_stamp`): on [`topics::PLAN`] (the planner's) or, with
    /// `car`, on [`topics::CAR_PLAN`] (what the car received). An empty plan (stop) clears it.
    pub fn plan(&self, id: &str, points: &[TrajPoint], start_stamp: f64, stamp: f64, car: bool) {
        let update = plan_update(id, points, start_stamp, stamp);
        self.send(move |c| {
            let channel = if car { &c.car_plan } else { &c.plan };
            channel.log_with_time(&update, stamp_nanos(stamp));
        });
    }

    /// Obstacle observations (as the car publishes or a request carries them).
    pub fn obstacles(&self, observed: &[ObstacleObs], stamp: f64) {
        let observed = observed.to_vec();
        self.send(move |c| {
            let deletions = clear_all(stamp);
            let entities = observed
                .iter()
                .map(|o| {
                    let mut e = entity(&format!("obstacle/{}", o.id), o.stamp);
                    let yaw = o.yaw.unwrap_or_else(|| o.vy.atan2(o.vx));
                    e.cubes.push(cube(&Pose { x: o.x, y: o.y, yaw }, o.length, o.width, OBSERVED));
                    e.metadata.push(kv("velocity", &format!("{:.3},{:.3}", o.vx, o.vy)));
                    e
                })
                .collect();
            c.obstacles.log_with_time(&SceneUpdate { deletions, entities }, stamp_nanos(stamp));
        });
    }

    /// One log line.
    fn log_line(&self, level: log::Level, message: String, name: String, file: String, line: u32, stamp: f64) {
        let job: Job = Box::new(move |c: &Channels| {
            let msg = Log { timestamp: Some(timestamp(stamp)), level: level as i32, message, name, file, line };
            c.log.log_with_time(&msg, stamp_nanos(stamp));
        });
        // A log line never logs about the queue (that would be one more log line).
        self.queue(job, false);
    }
}

/// A candidate of a request as the recording shows it.
#[derive(Debug, Clone)]
pub struct CandidateLine {
    /// Index within its batch.
    pub index: usize,
    /// `[x, y, yaw]` every `dt` from the candidate's start.
    pub poses: Vec<[f64; 3]>,
    /// The stage it came from (`sample`, `fit`, `retime`, …).
    pub stage: String,
    pub verdict: Verdict,
    /// The filter's cost (`None`: not evaluated or infinite).
    pub cost: Option<f64>,
}

/// The safety filter's verdict on a candidate, as the colours show it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    /// It cannot be evaluated, or steps faster than the speed limit.
    Invalid,
    Map,
    Box,
    MapAndBox,
    Yaw,
    /// Vetoed by the tracking check.
    Tracking,
    Passes,
    Chosen,
}

impl Verdict {
    /// The name in the entities' metadata (`verdict`).
    pub fn name(self) -> &'static str {
        match self {
            Verdict::Invalid => "invalid",
            Verdict::Map => "map",
            Verdict::Box => "box",
            Verdict::MapAndBox => "map_and_box",
            Verdict::Yaw => "yaw",
            Verdict::Tracking => "tracking",
            Verdict::Passes => "passes",
            Verdict::Chosen => "chosen",
        }
    }

    /// The colour of its line (RGBA, 0..1).
    pub fn color(self) -> [f64; 4] {
        match self {
            Verdict::Invalid => [0.5, 0.5, 0.5, 0.5],
            Verdict::Map => [0.85, 0.15, 0.15, 0.6],
            Verdict::Box => [0.95, 0.5, 0.1, 0.6],
            Verdict::MapAndBox => [0.6, 0.1, 0.4, 0.6],
            Verdict::Yaw => [0.9, 0.8, 0.1, 0.6],
            Verdict::Tracking => [0.6, 0.3, 0.9, 0.6],
            Verdict::Passes => [0.2, 0.6, 0.95, 0.6],
            Verdict::Chosen => [0.1, 0.8, 0.2, 1.0],
        }
    }

    /// Every verdict.
    pub const ALL: [Verdict; 8] =
        [Verdict::Invalid, Verdict::Map, Verdict::Box, Verdict::MapAndBox, Verdict::Yaw, Verdict::Tracking, Verdict::Passes, Verdict::Chosen];

    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|v| v.name() == name)
    }
}

impl CandidateLine {
    fn entity(&self, key: &str, batch: usize, stamp: f64) -> SceneEntity {
        let mut e = entity(&format!("{key}/{batch}/{}", self.index), stamp);
        let width = if self.verdict == Verdict::Chosen { 0.03 } else { 0.01 };
        let points = self.poses.iter().map(|p| Point3 { x: p[0], y: p[1], z: 0.0 }).collect();
        e.lines.push(LinePrimitive { points, ..line(self.verdict.color(), width) });
        e.metadata = vec![
            kv("request", key),
            kv("batch", &batch.to_string()),
            kv("index", &self.index.to_string()),
            kv("stage", &self.stage),
            kv("verdict", self.verdict.name()),
            kv("cost", &self.cost.map_or("inf".to_string(), |c| format!("{c:.6}"))),
        ];
        e
    }
}

const CAR: [f64; 4] = [0.1, 0.4, 0.9, 1.0];
const GOAL: [f64; 4] = [0.1, 0.7, 0.2, 1.0];
const MAP: [f64; 4] = [0.3, 0.3, 0.3, 1.0];
const BOUNDS: [f64; 4] = [0.6, 0.6, 0.6, 0.6];
const BOX: [f64; 4] = [0.9, 0.3, 0.1, 0.7];
const BOX_PATH: [f64; 4] = [0.9, 0.3, 0.1, 0.4];
const OBSERVED: [f64; 4] = [0.9, 0.6, 0.1, 0.5];

fn color(c: [f64; 4]) -> Color {
    Color { r: c[0], g: c[1], b: c[2], a: c[3] }
}

fn kv(key: &str, value: &str) -> KeyValuePair {
    KeyValuePair { key: key.into(), value: value.into() }
}

fn yaw_quaternion(yaw: f64) -> Quaternion {
    Quaternion { x: 0.0, y: 0.0, z: (yaw / 2.0).sin(), w: (yaw / 2.0).cos() }
}

fn fg_pose(p: &Pose) -> FgPose {
    FgPose { position: Some(Vector3 { x: p.x, y: p.y, z: 0.0 }), orientation: Some(yaw_quaternion(p.yaw)) }
}

fn entity(id: &str, stamp: f64) -> SceneEntity {
    SceneEntity { timestamp: Some(timestamp(stamp)), frame_id: MAP_FRAME.into(), id: id.into(), ..SceneEntity::default() }
}

fn line(c: [f64; 4], thickness: f64) -> LinePrimitive {
    LinePrimitive { r#type: line_primitive::Type::LineStrip as i32, thickness, color: Some(color(c)), ..LinePrimitive::default() }
}

fn polygon_line(points: &[[f64; 2]], c: [f64; 4], thickness: f64) -> LinePrimitive {
    let points = points.iter().map(|p| Point3 { x: p[0], y: p[1], z: 0.0 }).collect();
    LinePrimitive { r#type: line_primitive::Type::LineLoop as i32, points, ..line(c, thickness) }
}

fn cube(p: &Pose, length: f64, width: f64, c: [f64; 4]) -> CubePrimitive {
    CubePrimitive { pose: Some(fg_pose(p)), size: Some(Vector3 { x: length, y: width, z: 0.05 }), color: Some(color(c)) }
}

fn arrow(p: &Pose, length: f64, c: [f64; 4]) -> ArrowPrimitive {
    ArrowPrimitive {
        pose: Some(fg_pose(p)),
        shaft_length: length * 0.7,
        shaft_diameter: length * 0.08,
        head_length: length * 0.3,
        head_diameter: length * 0.2,
        color: Some(color(c)),
    }
}

/// Logs `msg` on a JSON channel at `stamp`.
pub fn log_json(channel: &RawChannel, msg: &serde_json::Value, stamp: f64) {
    if let Ok(bytes) = serde_json::to_vec(msg) {
        channel.log_with_meta(&bytes, foxglove::PartialMetadata { log_time: Some(stamp_nanos(stamp)) });
    }
}

/// Deletes every entity of a topic before the update's own (a new request replaces the last).
fn clear_all(stamp: f64) -> Vec<SceneEntityDeletion> {
    vec![SceneEntityDeletion { timestamp: Some(timestamp(stamp)), r#type: scene_entity_deletion::Type::All as i32, id: String::new() }]
}

/// The candidates of one batch of request `key` (the first batch clears the last request's).
pub fn candidates_update(key: &str, batch: usize, candidates: &[CandidateLine], stamp: f64) -> SceneUpdate {
    let deletions = if batch == 0 { clear_all(stamp) } else { vec![] };
    let entities = candidates.iter().map(|cand| cand.entity(key, batch, stamp)).collect();
    SceneUpdate { deletions, entities }
}

/// The moving boxes of request `key`: each where it is at scene time `t0` and its path over `horizon_s`.
pub fn boxes_update(key: &str, boxes: &[MovingBox], t0: f64, horizon_s: f64, stamp: f64) -> SceneUpdate {
    let entities = boxes
        .iter()
        .enumerate()
        .map(|(i, b)| {
            let mut e = entity(&format!("{key}/box/{i}"), stamp);
            e.cubes.push(cube(&b.pose_at(t0), b.length, b.width, BOX));
            let steps = 20;
            let points = (0..=steps).map(|k| {
                let p = b.pose_at(t0 + horizon_s * k as f64 / steps as f64);
                Point3 { x: p.x, y: p.y, z: 0.0 }
            });
            e.lines.push(LinePrimitive { points: points.collect(), ..line(BOX_PATH, 0.02) });
            e
        })
        .collect();
    SceneUpdate { deletions: clear_all(stamp), entities }
}

/// The map's polygons (one closed line each) and the planning bounds.
pub fn map_update(scene: &Scene, stamp: f64) -> SceneUpdate {
    let mut e = entity("map", stamp);
    e.lines = scene.map.polygons.iter().map(|poly| polygon_line(poly, MAP, 0.02)).collect();
    let b = scene.bounds;
    let frame = [[b.x_min, b.y_min], [b.x_max, b.y_min], [b.x_max, b.y_max], [b.x_min, b.y_max]];
    let mut bounds = entity("bounds", stamp);
    bounds.lines.push(polygon_line(&frame, BOUNDS, 0.01));
    e.metadata.push(kv("scene", &scene.name));
    SceneUpdate { deletions: vec![], entities: vec![e, bounds] }
}

/// The goal: the car's outline there and an arrow along its heading.
pub fn goal_update(vehicle: &Vehicle, goal: &Pose, stamp: f64) -> SceneUpdate {
    let mut e = entity("goal", stamp);
    e.lines.push(polygon_line(&vehicle.footprint(goal), GOAL, 0.02));
    e.arrows.push(arrow(goal, 0.4, GOAL));
    e.texts.push(TextPrimitive {
        pose: Some(fg_pose(goal)),
        billboard: true,
        font_size: 14.0,
        scale_invariant: true,
        color: Some(color(GOAL)),
        text: "goal".into(),
    });
    SceneUpdate { deletions: vec![], entities: vec![e] }
}

/// The colour of a speed (m/s) on the plan's line: blue standing, through green, to red at 2 m/s and
/// above; reverse is drawn the same by |speed|.
pub fn speed_color(v: f64) -> [f64; 4] {
    let s = (v.abs() / 2.0).clamp(0.0, 1.0);
    if s < 0.5 {
        [0.1, 0.2 + 1.2 * s, 1.0 - 1.6 * s, 1.0]
    } else {
        [0.2 + 1.6 * (s - 0.5), 0.8 - 1.2 * (s - 0.5), 0.2, 1.0]
    }
}

/// A plan: the line through its points coloured by speed, an arrow every 10 points (its poses),
/// the first point's time in the metadata.
pub fn plan_update(id: &str, points: &[TrajPoint], start_stamp: f64, stamp: f64) -> SceneUpdate {
    let deletions = clear_all(stamp);
    if points.is_empty() {
        return SceneUpdate { deletions, entities: vec![] };
    }
    let mut e = entity(id, stamp);
    let mut l = line([0.0, 0.0, 0.0, 1.0], 0.04);
    l.points = points.iter().map(|p| Point3 { x: p.x, y: p.y, z: 0.0 }).collect();
    l.colors = points.iter().map(|p| color(speed_color(p.v))).collect();
    e.lines.push(l);
    let step = 10;
    e.arrows = points.iter().step_by(step).map(|p| arrow(&p.pose(), 0.15, speed_color(p.v))).collect();
    e.metadata = vec![
        kv("plan", id),
        kv("start_stamp", &format!("{start_stamp:.6}")),
        kv("dt", &format!("{:.6}", points.get(1).map_or(0.0, |p| p.t - points[0].t))),
        kv("duration_s", &format!("{:.3}", points.last().map_or(0.0, |p| p.t) - points[0].t)),
    ];
    SceneUpdate { deletions, entities: vec![e] }
}

/// A file that logs its first write error and then discards everything (the run goes on).
struct Guarded {
    file: std::io::BufWriter<std::fs::File>,
    path: PathBuf,
    failed: Arc<AtomicBool>,
}

impl Guarded {
    fn fail<T>(&self, e: std::io::Error, ok: T) -> std::io::Result<T> {
        if !self.failed.swap(true, Ordering::Relaxed) {
            tracing::error!(path = %self.path.display(), error = %e, "recording: cannot write the file; the rest of the recording is lost, the run goes on");
        }
        Ok(ok)
    }
}

impl Write for Guarded {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        if self.failed.load(Ordering::Relaxed) {
            return Ok(buf.len());
        }
        match self.file.write(buf) {
            Ok(n) => Ok(n),
            Err(e) => self.fail(e, buf.len()),
        }
    }

    fn flush(&mut self) -> std::io::Result<()> {
        if self.failed.load(Ordering::Relaxed) {
            return Ok(());
        }
        match self.file.flush() {
            Ok(()) => Ok(()),
            Err(e) => self.fail(e, ()),
        }
    }
}

impl Seek for Guarded {
    fn seek(&mut self, pos: SeekFrom) -> std::io::Result<u64> {
        if self.failed.load(Ordering::Relaxed) {
            return Ok(0);
        }
        match self.file.seek(pos) {
            Ok(n) => Ok(n),
            Err(e) => self.fail(e, 0),
        }
    }
}

/// A recording: the context and its channels, the MCAP file (if any) and the thread that writes.
pub struct Recording {
    context: Arc<Context>,
    recorder: Option<Recorder>,
    thread: Option<JoinHandle<()>>,
    mcap: Option<foxglove::McapWriterHandle<Guarded>>,
    path: Option<PathBuf>,
    failed: Arc<AtomicBool>,
}

impl std::fmt::Debug for Recording {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Recording").field("path", &self.path).finish()
    }
}

/// The recording the logs go to (see [`LogLayer`]).
static LOGS: RwLock<Option<Recorder>> = RwLock::new(None);

impl Recording {
    /// A recording to `mcap` (written over if it exists), or to no file (a live view only: the
    /// caller attaches a WebSocket server to [`Recording::context`]). The logs go to it from now on.
    pub fn open(mcap: Option<&Path>) -> Result<Self, RecordError> {
        let context = Context::new();
        let failed = Arc::new(AtomicBool::new(false));
        let handle = match mcap {
            Some(path) => {
                let p = path.display().to_string();
                if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
                    std::fs::create_dir_all(dir).map_err(|source| RecordError::Io { path: p.clone(), source })?;
                }
                let file = std::fs::File::create(path).map_err(|source| RecordError::Io { path: p.clone(), source })?;
                let guarded = Guarded { file: std::io::BufWriter::new(file), path: path.to_path_buf(), failed: failed.clone() };
                let options = McapWriteOptions::new().compression(Some(McapCompression::Lz4)).profile("");
                let handle = context
                    .mcap_writer_with_options(options)
                    .create(guarded)
                    .map_err(|e| RecordError::Mcap { path: p, msg: e.to_string() })?;
                Some(handle)
            }
            None => None,
        };
        // The channels after the sink: the MCAP file holds every channel from its start.
        let channels = Channels::new(&context).map_err(|msg| RecordError::Mcap { path: String::new(), msg })?;
        let (tx, rx) = mpsc::sync_channel::<Job>(QUEUE);
        let thread = std::thread::Builder::new()
            .name("recording".into())
            .spawn(move || {
                while let Ok(job) = rx.recv() {
                    job(&channels);
                }
            })
            .map_err(RecordError::Thread)?;
        let recorder = Recorder { tx, dropped: Arc::default() };
        *LOGS.write().unwrap_or_else(|p| p.into_inner()) = Some(recorder.clone());
        Ok(Self { context, recorder: Some(recorder), thread: Some(thread), mcap: handle, path: mcap.map(Path::to_path_buf), failed })
    }

    /// The writing end (clone it for every producer).
    pub fn recorder(&self) -> Option<Recorder> {
        self.recorder.clone()
    }

    /// The context of the channels (a live view's WebSocket server attaches here).
    pub fn context(&self) -> &Arc<Context> {
        &self.context
    }

    /// Ends the recording: writes what is queued, closes the file (its summary and index).
    /// Producers that still hold a [`Recorder`] are ignored from here on.
    pub fn finish(mut self) -> Result<(), RecordError> {
        self.close()
    }

    fn close(&mut self) -> Result<(), RecordError> {
        let Some(recorder) = self.recorder.take() else { return Ok(()) };
        {
            let mut logs = LOGS.write().unwrap_or_else(|p| p.into_inner());
            if logs.as_ref().is_some_and(|r| r.tx_same(&recorder)) {
                *logs = None;
            }
        }
        let dropped = recorder.dropped.load(Ordering::Relaxed);
        // The thread ends when every sender is gone; producers may still hold clones, so send a
        // marker that ends it after what is queued.
        let (done_tx, done_rx) = mpsc::channel::<()>();
        let _ = recorder.tx.send(Box::new(move |_| {
            let _ = done_tx.send(());
        }));
        drop(recorder);
        let _ = done_rx.recv_timeout(std::time::Duration::from_secs(10));
        if let Some(t) = self.thread.take() {
            // Detached when clones of the recorder live on (it ends with the last).
            if t.is_finished() {
                let _ = t.join();
            }
        }
        if dropped > 0 {
            tracing::warn!(dropped, "recording: messages dropped on a full queue");
        }
        if let Some(h) = self.mcap.take() {
            let path = self.path.as_ref().map_or(String::new(), |p| p.display().to_string());
            h.close().map_err(|e| RecordError::Mcap { path: path.clone(), msg: e.to_string() })?;
            if self.failed.load(Ordering::Relaxed) {
                return Err(RecordError::Mcap { path, msg: "the file could not be written (see the log)".into() });
            }
        }
        Ok(())
    }
}

impl Recorder {
    fn tx_same(&self, other: &Recorder) -> bool {
        Arc::ptr_eq(&self.dropped, &other.dropped)
    }
}

impl Drop for Recording {
    fn drop(&mut self) {
        if let Err(e) = self.close() {
            tracing::error!(error = %e, "recording not closed cleanly");
        }
    }
}

/// The `tracing` layer that copies every event (after the global filter) to the open recording's
/// [`topics::LOG`]; nothing when no recording is open. The Foxglove SDK's own events are left out
/// (they would describe the recording to itself).
pub struct LogLayer;

struct Fields {
    message: String,
    rest: String,
}

impl tracing::field::Visit for Fields {
    fn record_debug(&mut self, field: &tracing::field::Field, value: &dyn std::fmt::Debug) {
        use std::fmt::Write as _;
        if field.name() == "message" {
            let _ = write!(self.message, "{value:?}");
        } else {
            let _ = write!(self.rest, " {}={value:?}", field.name());
        }
    }

    fn record_str(&mut self, field: &tracing::field::Field, value: &str) {
        use std::fmt::Write as _;
        if field.name() == "message" {
            self.message.push_str(value);
        } else {
            let _ = write!(self.rest, " {}={value}", field.name());
        }
    }
}

impl<S: tracing::Subscriber> tracing_subscriber::Layer<S> for LogLayer {
    fn on_event(&self, event: &tracing::Event<'_>, _ctx: tracing_subscriber::layer::Context<'_, S>) {
        let meta = event.metadata();
        if meta.target().starts_with("foxglove") {
            return;
        }
        let Some(recorder) = LOGS.read().ok().and_then(|r| r.clone()) else { return };
        let mut fields = Fields { message: String::new(), rest: String::new() };
        event.record(&mut fields);
        let level = match *meta.level() {
            tracing::Level::ERROR => log::Level::Error,
            tracing::Level::WARN => log::Level::Warning,
            tracing::Level::INFO => log::Level::Info,
            _ => log::Level::Debug,
        };
        let file = meta.file().unwrap_or_default().to_string();
        let message = fields.message + &fields.rest;
        recorder.log_line(level, message, meta.target().to_string(), file, meta.line().unwrap_or(0), crate::wire::now_stamp());
    }
}
