//! Recordings and the live view of the planning side: `--record FILE.mcap` (`demo`, `serve`,
//! `plan`, `eval`) and `--foxglove HOST:PORT` (`demo`, `serve`: a Foxglove WebSocket server with
//! the same channels). The channels and the conversions the car shares live in [`rstp_proto::record`];
//! here: the session (recording + live server), and each request as the planner saw it — its
//! candidates batch by batch, classified as the safety filter left them
//! ([`crate::pipeline::explain::classify`] without driving the unasked ones), the moving boxes of
//! its scene, the chosen plan, and its plan event (the answer, timings, the stage trace). The
//! classification runs on the recording's thread, never on a planning thread.

use crate::classical::planner::rebase;
use crate::pipeline::explain::{classify, Class, Explanation};
use crate::pipeline::plan::{PlanResult, PlanSettings};
use rstp_proto::record::{self, CandidateLine, RecordError, Recorder, Recording, Verdict};
use rstp_proto::wire::PlanMsg;
use rstp_proto::{MovingBox, Scene, TrajPoint};
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// `--record` and `--foxglove` of `demo` and `serve`.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct RecordArgs {
    /// Record the run to this MCAP file (Foxglove's schemas; docs/foxglove.md): the map, the goal,
    /// every request's candidates and chosen plan, the boxes, the plan events, the logs (and in
    /// the demo the car).
    #[arg(long, value_name = "FILE.mcap")]
    pub record: Option<PathBuf>,
    /// Serve the same channels live to Foxglove on this address (WebSocket, e.g. 127.0.0.1:8765;
    /// open ws://HOST:PORT in Foxglove, layout docs/foxglove/rstp-layout.json).
    #[arg(long, value_name = "HOST:PORT")]
    pub foxglove: Option<String>,
}

#[derive(Debug, thiserror::Error)]
pub enum SessionError {
    #[error(transparent)]
    Record(#[from] RecordError),
    #[error("--foxglove {addr}: {msg}")]
    Live { addr: String, msg: String },
}

/// A recording and, with `--foxglove`, the live server on its channels.
pub struct Session {
    recording: Recording,
    live: Option<foxglove::WebSocketServerHandle>,
}

/// Sends the map and goal again to a viewer that subscribes to them after they were sent.
struct Relatch(Recorder);

impl foxglove::websocket::ServerListener for Relatch {
    fn on_subscribe(&self, _client: foxglove::websocket::Client, channel: foxglove::websocket::ChannelView) {
        if [record::topics::MAP, record::topics::GOAL].contains(&channel.topic()) {
            self.0.relatch();
        }
    }
}

/// `HOST:PORT` (an IPv6 host in brackets).
fn host_port(addr: &str) -> Option<(String, u16)> {
    let (host, port) = addr.rsplit_once(':')?;
    let host = host.trim_start_matches('[').trim_end_matches(']');
    (!host.is_empty()).then_some(())?;
    Some((host.to_string(), port.parse().ok()?))
}

impl Session {
    /// The session of `args`; None when it asks for neither a file nor a live view. Call it outside
    /// an async runtime (the live server starts its own).
    pub fn open(args: &RecordArgs) -> Result<Option<Self>, SessionError> {
        if args.record.is_none() && args.foxglove.is_none() {
            return Ok(None);
        }
        let recording = Recording::open(args.record.as_deref())?;
        let live = match (&args.foxglove, recording.recorder()) {
            (Some(addr), Some(recorder)) => {
                let live_err = |msg: String| SessionError::Live { addr: addr.clone(), msg };
                let (host, port) = host_port(addr).ok_or_else(|| live_err("expected HOST:PORT, e.g. 127.0.0.1:8765".into()))?;
                let handle = foxglove::WebSocketServer::new()
                    .name("rstp")
                    .context(recording.context())
                    .bind(host.clone(), port)
                    .listener(Arc::new(Relatch(recorder)))
                    .start_blocking()
                    .map_err(|e| live_err(e.to_string()))?;
                tracing::info!(url = %format!("ws://{host}:{}", handle.port()), "Foxglove live view");
                Some(handle)
            }
            _ => None,
        };
        Ok(Some(Self { recording, live }))
    }

    pub fn recorder(&self) -> Option<Recorder> {
        self.recording.recorder()
    }

    /// Stops the live server and closes the file; a failure is logged (the run has ended well).
    pub fn finish(self) {
        if let Some(live) = self.live {
            drop(live.stop());
        }
        if let Err(e) = self.recording.finish() {
            tracing::error!(error = %e, "the recording is incomplete");
        }
    }
}

/// What a request was planned from and the planner's trace of it.
pub struct Planned {
    /// The request's scene (its goal and predicted boxes).
    pub scene: Scene,
    pub settings: PlanSettings,
    pub result: PlanResult,
}

/// The key of a request in the entity ids: `vehicle/request_id`.
pub fn request_key(vehicle: &str, request_id: u64) -> String {
    format!("{vehicle}/{request_id}")
}

/// Records the service's answer to a request: the plan (a stop clears it) and the plan event,
/// with the candidates, boxes and stage trace where the planner kept a trace.
pub fn answer(rec: &Recorder, msg: &PlanMsg, planned: Option<Planned>) {
    let key = request_key(&msg.vehicle, msg.request_id);
    rec.plan(&key, &msg.trajectory, msg.start_stamp.unwrap_or(msg.request_stamp), msg.stamp, false);
    let msg = msg.clone();
    let stamp = msg.stamp;
    rec.send(move |c| {
        let event = serde_json::to_value(&msg).unwrap_or_default();
        log_request(c, &key, event, planned.as_ref(), stamp);
    });
}

/// Records one request of `plan`: the plan, the candidates, boxes and the event (`event`: the
/// plan report's JSON).
pub fn single(rec: &Recorder, key: &str, event: serde_json::Value, planned: Planned, stamp: f64) {
    if let Some(t) = &planned.result.trajectory {
        rec.plan(key, &t.points, stamp, stamp, false);
    }
    let key = key.to_string();
    rec.send(move |c| log_request(c, &key, event, Some(&planned), stamp));
}

/// Records one request of `eval --record` at `origin + t0` (`origin`: the stamp of the start's
/// scene time 0, `t0`: the request's scene time): the plan (`plan`, scene times; none: a failure, which clears it), the moving
/// boxes (`boxes`, also for a planner without a trace) and the event, with the candidates, stage
/// trace and timings where the planner kept a trace.
pub fn evaluated(rec: &Recorder, key: &str, event: serde_json::Value, plan: &[TrajPoint], boxes: &[MovingBox], planned: Option<Planned>, (origin, t0): (f64, f64)) {
    let stamp = origin + t0;
    let start_stamp = origin + plan.first().map_or(t0, |p| p.t);
    rec.plan(key, &rebase(plan.to_vec()), start_stamp, stamp, false);
    let key = key.to_string();
    let untraced = planned.is_none().then(|| {
        let horizon_s = plan.last().zip(plan.first()).map_or(4.0, |(l, f)| (l.t - f.t).max(4.0));
        record::boxes_update(&key, boxes, t0, horizon_s, stamp)
    });
    rec.send(move |c| {
        if let Some(b) = &untraced {
            c.boxes.log_with_time(b, record::stamp_nanos(stamp));
        }
        log_request(c, &key, event, planned.as_ref(), stamp);
    });
}

/// On the recording's thread: the candidates batch by batch and the boxes, then the event with
/// the trace added (`batches`: each batch's counts per verdict, its choice and its reason).
fn log_request(c: &record::Channels, key: &str, mut event: serde_json::Value, planned: Option<&Planned>, stamp: f64) {
    let ns = record::stamp_nanos(stamp);
    if let Some(p) = planned {
        let r = &p.result;
        let horizon_s = r.trace.first().and_then(|b| b.candidates.first()).map_or(4.0, |c| c.poses.len() as f64 * r.dt);
        c.boxes.log_with_time(&record::boxes_update(key, &p.scene.obstacles, p.settings.t0, horizon_s, stamp), ns);
        let batches = match classify(&p.scene, &p.settings, r, false) {
            Ok(explained) => {
                let lines = batch_lines(&explained, r.trace.len());
                for (b, batch) in lines.iter().enumerate() {
                    c.candidates.log_with_time(&record::candidates_update(key, b, batch, stamp), ns);
                }
                lines.iter().enumerate().map(|(b, batch)| batch_summary(r, b, batch)).collect()
            }
            Err(e) => {
                tracing::debug!(error = %e, "recording: candidates not classified");
                vec![]
            }
        };
        if let Some(o) = event.as_object_mut() {
            o.insert("timing_ms".into(), serde_json::to_value(r.timing_ms).unwrap_or_default());
            o.insert("stages".into(), serde_json::to_value(&r.stages).unwrap_or_default());
            o.insert("batches".into(), serde_json::Value::Array(batches));
            o.insert("obstacle_terms".into(), r.obstacle_terms.into());
            o.insert("escape".into(), serde_json::to_value(r.escape).unwrap_or_default());
            o.insert("wait".into(), serde_json::to_value(r.wait).unwrap_or_default());
        }
    }
    record::log_json(&c.events, &event, stamp);
}

/// The recording's verdict of a class.
pub fn verdict(class: Class, chosen: bool) -> Verdict {
    match (class, chosen) {
        (_, true) => Verdict::Chosen,
        (Class::Invalid | Class::TooFast, _) => Verdict::Invalid,
        (Class::Map, _) => Verdict::Map,
        (Class::Box, _) => Verdict::Box,
        (Class::MapAndBox, _) => Verdict::MapAndBox,
        (Class::Yaw, _) => Verdict::Yaw,
        (Class::Tracking, _) => Verdict::Tracking,
        (Class::Passes, _) => Verdict::Passes,
    }
}

/// The explanation's candidates as lines, by batch.
fn batch_lines(e: &Explanation, batches: usize) -> Vec<Vec<CandidateLine>> {
    let mut out: Vec<Vec<CandidateLine>> = vec![Vec::new(); batches];
    for c in &e.candidates {
        if let Some(batch) = out.get_mut(c.batch) {
            batch.push(CandidateLine {
                index: c.index,
                poses: c.poses.clone(),
                stage: c.stage.name().to_string(),
                verdict: verdict(c.class, c.chosen),
                cost: (c.cost < e.v_inf).then_some(c.cost),
            });
        }
    }
    out
}

fn batch_summary(r: &PlanResult, b: usize, lines: &[CandidateLine]) -> serde_json::Value {
    let counts: serde_json::Map<String, serde_json::Value> = Verdict::ALL
        .iter()
        .map(|v| (v.name().to_string(), lines.iter().filter(|l| l.verdict == *v).count().into()))
        .filter(|(_, n)| n != &serde_json::Value::from(0))
        .collect();
    let verdict = r.trace.get(b).map(|t| &t.verdict);
    serde_json::json!({
        "batch": b,
        "start_s": r.batch_start_s(b),
        "candidates": lines.len(),
        "counts": counts,
        "chosen": verdict.and_then(|v| v.chosen),
        "reason": verdict.and_then(|v| v.reason.clone()),
    })
}

/// `plan --record`: the scene with the start, and the request.
pub fn record_plan(path: &Path, scene: &Scene, start: &rstp_proto::Pose, settings: &PlanSettings, result: &PlanResult, report: serde_json::Value) -> Result<(), RecordError> {
    let recording = Recording::open(Some(path))?;
    if let Some(rec) = recording.recorder() {
        let stamp = rstp_proto::wire::now_stamp();
        let mut shown = scene.clone();
        shown.start = Some(*start);
        rec.scene(&shown, stamp);
        let mut event = report;
        if let Some(o) = event.as_object_mut() {
            o.insert("vehicle".into(), "plan".into());
            o.insert("request_id".into(), settings.seed.into());
        }
        let planned = Planned { scene: scene.clone(), settings: settings.clone(), result: result.clone() };
        single(&rec, &request_key("plan", settings.seed), event, planned, stamp);
    }
    recording.finish()
}
