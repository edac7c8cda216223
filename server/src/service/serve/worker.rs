//! Planning threads: take a request from the queue, check it is fresh and plannable, plan, publish.

use super::queue::{Job, Queue};
use super::{ServeError, ServeOptions, ServeStats};
use crate::service::confirm::{confirm, ConfirmSettings, NotConfirmed};
use crate::classical::planner::{Planner, Served};
use crate::eval::{build_planner, EvalConfig, Tracker};
use crate::pipeline::plan::{check_start, PlanResult, PlanSettings};
use crate::record::Planned;
use rstp_proto::geometry::StaticWorld;
use rstp_proto::wire::{self, Channel, PlanMsg, PlanRequest, PlanStatus};
use rstp_proto::{Pose, Scene, TrajPoint, Trajectory};
use rumqttc::v5::mqttbytes::QoS;
use rumqttc::v5::AsyncClient;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{mpsc, Arc};
use std::thread::JoinHandle;
use std::time::Instant;
use tracing::{debug, error, info, warn};

/// How far ahead an observed obstacle is predicted at constant velocity (s).
pub const OBSTACLE_HORIZON_S: f64 = 60.0;

/// What a planner made of a plannable request.
pub enum Answer {
    Ok(Vec<TrajPoint>),
    Stop(String),
}

/// The planner behind one planning thread, through the planner interface.
pub struct WorkerPlanner {
    planner: Box<dyn Planner>,
    name: String,
}

impl WorkerPlanner {
    /// The planner of `opts` for the server's scene. RSTP: the cores shared out between the
    /// planning workers (one worker, one vehicle, splits each model call's candidates over all).
    pub fn build(opts: &ServeOptions) -> Result<Self, ServeError> {
        let mut cfg = EvalConfig::new(opts.planner.planner, Tracker::Mpc);
        cfg.plan = opts.pipeline.clone();
        cfg.models = opts.planner.models.clone();
        cfg.models.intra_threads = opts.intra_threads;
        cfg.models.sessions = Some((crate::model::energy::default_sessions() / opts.workers.max(1)).max(1));
        let planner = build_planner(&opts.scene, &cfg).map_err(|e| ServeError::Planner(e.to_string()))?;
        planner.warm_up();
        Ok(Self { planner, name: opts.planner.name() })
    }

    pub fn name(&self) -> &str {
        &self.name
    }

    /// Plans from `start` in `scene` (its goal and moving obstacles are the request's) with
    /// `settings` (RSTP's composition and noise seed; see [`request_settings`]). `Err`: the request
    /// cannot be planned (bad start, bad weights) and gets no plan.
    pub fn plan(&mut self, scene: &Scene, start: &Pose, settings: &PlanSettings) -> Result<Answer, String> {
        self.plan_traced(scene, start, settings, false).0
    }

    /// [`WorkerPlanner::plan`] and, with `trace` and a planner that keeps one, the request's
    /// trace (for a recording).
    pub fn plan_traced(&mut self, scene: &Scene, start: &Pose, settings: &PlanSettings, trace: bool) -> (Result<Answer, String>, Option<PlanResult>) {
        if let Err(e) = check_start(scene, start, 0.0) {
            return (Err(e.to_string()), None);
        }
        let (served, result) = if trace { self.planner.serve_traced(scene, start, settings) } else { (self.planner.serve(scene, start, settings), None) };
        let answer = match served {
            Served::Ok(points) => Ok(Answer::Ok(points)),
            Served::Stop(why) => Ok(Answer::Stop(why)),
            Served::Refused(why) => Err(why),
        };
        (answer, result)
    }
}

/// The scene of one request: the server's map, the request's goal, its obstacles predicted at
/// constant velocity for the plan's start (scene time 0 = the request's `start_stamp`; without
/// one, the pose's stamp).
pub fn request_scene(base: &Scene, req: &PlanRequest) -> Scene {
    let mut s = base.clone();
    if let Some(g) = &req.goal {
        s.goal = g.pose();
    }
    s.obstacles = req.obstacles.iter().map(|o| o.predict(req.start(), 0.0, OBSTACLE_HORIZON_S)).collect();
    s
}

/// Whether the trajectory a request says its car drives can be kept (see [`crate::service::confirm`]):
/// it starts where the car can be by the plan's start (within the top speed times the lead, plus
/// 0.3 m) and passes [`confirm`] in the request's scene.
pub fn confirm_tracked(
    world: &StaticWorld,
    scene: &Scene,
    req: &PlanRequest,
    tracked: &wire::TrackedPlan,
) -> Result<(), NotConfirmed> {
    let traj = Trajectory::new(tracked.trajectory.clone());
    let settings = ConfirmSettings::new(scene);
    let first = traj
        .points
        .first()
        .ok_or_else(|| NotConfirmed::from("empty trajectory".to_string()))?;
    let reach = settings.speed_limit * (req.start() - req.stamp) + 0.3;
    let off = first.pose().distance(&req.pose.pose());
    if off > reach {
        return Err(format!("it starts {off:.2} m from the car's pose, more than it can drive by the plan's start ({reach:.2} m)").into());
    }
    confirm(world, scene, &traj, &settings).map(|_| ())
}

/// A tracked trajectory that fails its check this soon after the plan's start (s) gets a stop at
/// once rather than a replan: the car could not wait for a new plan before reaching the conflict.
pub const IMMINENT_CONFLICT_S: f64 = 1.0;

/// RSTP's settings for one request: the server's composition (`--rule`, `--weights`) overridden
/// by the request's own `composition` fields, and the noise seed = the request id, so that
/// successive requests of a car draw fresh candidates (a start the first draw fails is not failed
/// again and again with the same noise) and every plan can be reproduced from its request.
pub fn request_settings(opts: &ServeOptions, req: &PlanRequest) -> PlanSettings {
    let c = req.composition.unwrap_or_default();
    let rule = c.rule.map(crate::model::compose::Rule::from).unwrap_or(opts.pipeline.rule);
    let mut weights = opts.pipeline.weights;
    if let Some(w) = c.obstacle_weight {
        weights.obstacle = w as f32;
    }
    // The base weight belongs to the sum rule: a request that picks another rule drops the
    // server's (the wire refuses a base weight without rule sum).
    weights.base = match (rule, c.base_weight) {
        (_, Some(b)) => b as f32,
        (crate::model::compose::Rule::Sum, None) => weights.base,
        _ => 1.0,
    };
    // The budget runs from the request's stamp (a request that waited has less of it left).
    let left_s = (opts.budget_ms / 1e3 - (wire::now_stamp() - req.stamp)).max(0.0);
    let budget = Some(std::time::Duration::from_secs_f64(left_s));
    PlanSettings { seed: req.request_id, rule, weights, budget, ..opts.pipeline.clone() }
}

/// The running planning threads and the confirmer (see [`start`]).
pub struct Workers {
    pub handles: Vec<JoinHandle<()>>,
    /// Requests that offer a tracked trajectory go here (with `--no-confirm`: None); the
    /// confirmer answers them in about a millisecond, or queues them for planning when the
    /// trajectory fails its check. It holds at most [`CONFIRM_QUEUE`] requests: when full, a
    /// request goes to the planning queue instead (fair and bounded; the worker that takes it
    /// tries the confirmation first). Dropping it ends the confirmer.
    pub confirmer: Option<mpsc::SyncSender<PlanRequest>>,
    /// Publishes the answers the event loop gives itself (refusals).
    pub answers: Answers,
}

/// The event loop's way to answer a request it refuses (`status: refused`, revision 1.2), with
/// the planning threads' plan ids and key.
pub struct Answers(Ctx);

impl Answers {
    /// Publishes the refusal of `req` (parsed, maybe not valid: see `PlanRequest::answerable`).
    pub fn refuse(&self, req: &PlanRequest, reason: &str) {
        self.0.refuse(req, &self.0.opts.planner.name(), reason, Instant::now());
    }
}

/// Stale drops logged at WARN before they are thinned out ([`stale_warned`]).
pub const STALE_WARN_FIRST: u64 = 10;
/// After the first [`STALE_WARN_FIRST`], every this-many-th stale drop is logged at WARN.
pub const STALE_WARN_EVERY: u64 = 100;

/// Whether the `n`-th stale drop (from 1) is logged at WARN.
fn stale_warned(n: u64) -> bool {
    n <= STALE_WARN_FIRST || n.is_multiple_of(STALE_WARN_EVERY)
}

/// Requests waiting for the confirmer at most (about a millisecond each).
pub const CONFIRM_QUEUE: usize = 64;

/// Starts the planning threads (planners are built here, so a missing model fails the start)
/// and, unless the service plans every request from scratch, the confirmer thread: it answers
/// the requests that offer a tracked trajectory without waiting behind a plan in progress.
pub fn start(opts: &ServeOptions, queue: Arc<Queue>, client: AsyncClient, stats: Arc<ServeStats>) -> Result<Workers, ServeError> {
    // Each worker its own planner (RSTP's sampler keeps buffers; a classical one is cheap to build).
    let backends = (0..opts.workers.max(1)).map(|_| WorkerPlanner::build(opts)).collect::<Result<Vec<_>, _>>()?;
    let counter = Arc::new(AtomicU64::new(0));
    let shared = Arc::new(opts.clone());
    let world = Arc::new(
        StaticWorld::new(&opts.scene.map)
            .map_err(|e| ServeError::Config(format!("the scene's map: {e}")))?,
    );
    let ctx = Ctx { queue, client, stats, opts: shared, counter, world };
    let mut handles = vec![];
    for (i, backend) in backends.into_iter().enumerate() {
        let ctx = ctx.clone();
        let h = std::thread::Builder::new()
            .name(format!("planner-{i}"))
            .spawn(move || ctx.run(backend))
            .map_err(|e| ServeError::Config(format!("cannot start a planning thread: {e}")))?;
        handles.push(h);
    }
    let answers = Answers(ctx.clone());
    let mut confirmer = None;
    if opts.confirm {
        let (tx, rx) = mpsc::sync_channel::<PlanRequest>(CONFIRM_QUEUE);
        let h = std::thread::Builder::new()
            .name("confirmer".into())
            .spawn(move || ctx.confirm_loop(rx))
            .map_err(|e| ServeError::Config(format!("cannot start the confirmer thread: {e}")))?;
        handles.push(h);
        confirmer = Some(tx);
    }
    Ok(Workers { handles, confirmer, answers })
}

/// What [`Ctx::try_confirm`] did.
enum Confirmation {
    /// Confirmed, or stopped: the answer is published.
    Answered,
    /// The tracked trajectory of plan `.0` failed (`.1` says why): plan anew.
    Failed(String, String),
    /// No trajectory offered, or the service does not confirm.
    NotOffered,
}

#[derive(Clone)]
struct Ctx {
    queue: Arc<Queue>,
    client: AsyncClient,
    stats: Arc<ServeStats>,
    /// The service's settings: scene, deadline, instance name, composition defaults.
    opts: Arc<ServeOptions>,
    counter: Arc<AtomicU64>,
    /// The scene's map as collision geometry (for confirming tracked trajectories).
    world: Arc<StaticWorld>,
}

impl Ctx {
    fn run(self, mut backend: WorkerPlanner) {
        while let Some(job) = self.queue.pop() {
            let vehicle = job.req.vehicle.clone();
            if self.handle(&mut backend, job) {
                self.queue.done(&vehicle);
            } else {
                self.queue.done_unplanned(&vehicle);
            }
        }
        debug!("planning thread done");
    }

    /// Answers the requests that offer a tracked trajectory as they come (until the sender is
    /// dropped): a confirmation or a stop at once, or, when the trajectory fails its check, the
    /// request goes to the planning queue (where the planner checks it again and plans).
    fn confirm_loop(self, rx: mpsc::Receiver<PlanRequest>) {
        let planner = self.opts.planner.name();
        while let Ok(req) = rx.recv() {
            if self.stale(&req) {
                continue;
            }
            let scene = request_scene(&self.opts.scene, &req);
            if self.try_goal(&req, &scene, &planner, Instant::now()) {
                continue;
            }
            if let Confirmation::Failed(..) = self.try_confirm(&req, &scene, &planner, Instant::now(), std::time::Duration::ZERO) {
                if self.queue.push(req) {
                    self.stats.superseded.fetch_add(1, Ordering::Relaxed);
                }
            }
        }
        debug!("confirmer done");
    }

    /// True (logged and counted) when `req` is older than the deadline. The first
    /// [`STALE_WARN_FIRST`] stale drops are logged at WARN, then every [`STALE_WARN_EVERY`]th with
    /// the count so far (a flood of requests would otherwise write a line per request), the rest
    /// at DEBUG.
    fn stale(&self, req: &PlanRequest) -> bool {
        let age = wire::now_stamp() - req.stamp;
        let deadline_s = self.opts.deadline_ms / 1e3;
        if age > deadline_s {
            let n = self.stats.stale.fetch_add(1, Ordering::Relaxed) + 1;
            let reason = format!("stale request: {:.0} ms old, the deadline is {:.0} ms", age * 1e3, deadline_s * 1e3);
            if stale_warned(n) {
                warn!(vehicle = %req.vehicle, request_id = req.request_id, %reason, stale_so_far = n, "request rejected, no plan");
            } else {
                debug!(vehicle = %req.vehicle, request_id = req.request_id, %reason, stale_so_far = n, "request rejected, no plan");
            }
            return true;
        }
        false
    }

    /// Plans one request and publishes the answer; false when it was dropped unplanned (stale).
    fn handle(&self, backend: &mut WorkerPlanner, job: Job) -> bool {
        let req = job.req;
        if self.stale(&req) {
            return false;
        }
        let scene = request_scene(&self.opts.scene, &req);
        let started = Instant::now();
        if self.try_goal(&req, &scene, backend.name(), started) {
            return true;
        }
        // The tracked trajectory that failed the check, and why.
        let replaced = match self.try_confirm(&req, &scene, backend.name(), started, job.waited) {
            Confirmation::Answered => return true,
            Confirmation::Failed(id, why) => Some((id, why)),
            Confirmation::NotOffered => None,
        };
        let mut settings = request_settings(&self.opts, &req);
        // The trajectory that failed its check is the first batch's warm start (its retiming
        // often lets the box pass).
        if replaced.is_some() {
            settings.previous = req.tracked.as_ref().map(|t| rstp_proto::Trajectory::new(t.trajectory.clone()));
        }
        // A car on its tracked trajectory is at the trajectory's first pose at the plan's start
        // (it said so by offering it); any other car where it was measured.
        let start = match (&replaced, &req.tracked) {
            (Some(_), Some(t)) => t.trajectory.first().map_or(req.pose.pose(), |p| p.pose()),
            _ => req.pose.pose(),
        };
        let (answer, trace) = backend.plan_traced(&scene, &start, &settings, self.opts.recorder.is_some());
        let answer = match answer {
            Ok(a) => a,
            Err(reason) => {
                match self.refusal_stop(&req, backend.name(), replaced.as_ref(), &reason, started) {
                    Some(stop) => self.publish(stop, job.waited),
                    None => {
                        // Refused (revision 1.2): the car learns it at once, not at its deadline.
                        self.stats.rejected.fetch_add(1, Ordering::Relaxed);
                        warn!(vehicle = %req.vehicle, request_id = req.request_id, %reason, "request rejected, refusal sent");
                        self.refuse(&req, backend.name(), &reason, started);
                    }
                }
                return true;
            }
        };
        let msg = match answer {
            Answer::Ok(trajectory) => {
                let (replaces, reason) =
                    replaced.map_or((None, None), |(id, why)| (Some(id), Some(why)));
                PlanMsg {
                    trajectory,
                    replaces,
                    reason,
                    ..self.plan_msg(&req, backend.name(), PlanStatus::Ok, started)
                }
            }
            Answer::Stop(r) => PlanMsg {
                reason: Some(r),
                ..self.plan_msg(&req, backend.name(), PlanStatus::Stop, started)
            },
        };
        if let Err(e) = wire::Validate::validate(&msg) {
            // The planner made something the car would refuse: say so and send a stop instead.
            error!(vehicle = %req.vehicle, error = %e, "planner output is not a valid plan; sending stop");
            let stop = PlanMsg { status: PlanStatus::Stop, trajectory: vec![], reason: Some(format!("invalid planner output: {e}")), ..msg };
            self.publish(stop, job.waited);
            return true;
        }
        let planned = trace.map(|result| Planned { scene, settings, result });
        self.publish_planned(msg, job.waited, planned);
        true
    }

    /// Confirms the request's tracked trajectory when it is still safe (publishing the
    /// confirmation), or stops the car when it fails within [`IMMINENT_CONFLICT_S`] (publishing the
    /// stop); otherwise says why it failed, or that there is nothing to confirm.
    /// `scene` is the request's ([`request_scene`]).
    fn try_confirm(&self, req: &PlanRequest, scene: &Scene, planner: &str, started: Instant, waited: std::time::Duration) -> Confirmation {
        let Some(tracked) = req.tracked.as_ref().filter(|_| self.opts.confirm) else {
            return Confirmation::NotOffered;
        };
        match confirm_tracked(&self.world, scene, req, tracked) {
            Ok(()) => {
                self.stats.confirmed.fetch_add(1, Ordering::Relaxed);
                let msg = PlanMsg {
                    trajectory: tracked.trajectory.clone(),
                    confirms: Some(tracked.plan_id.clone()),
                    ..self.plan_msg(req, planner, PlanStatus::Ok, started)
                };
                self.publish(msg, waited);
                Confirmation::Answered
            }
            Err(e) if e.conflict_at.is_some_and(|t| t < IMMINENT_CONFLICT_S) => {
                // No time to plan: stop the car now; its next request plans from rest.
                let reason = format!("the tracked trajectory of plan {} is no longer safe: {e}", tracked.plan_id);
                let msg = PlanMsg { reason: Some(reason), ..self.plan_msg(req, planner, PlanStatus::Stop, started) };
                self.publish(msg, waited);
                Confirmation::Answered
            }
            Err(e) => {
                debug!(vehicle = %req.vehicle, request_id = req.request_id, why = %e, "tracked trajectory not confirmed; planning anew");
                Confirmation::Failed(tracked.plan_id.clone(), format!("the tracked trajectory of plan {}: {e}", tracked.plan_id))
            }
        }
    }

    /// The answer to a request the planner refused (`reason`: a bad start, bad weights): a stop
    /// when the car drives a tracked trajectory that failed its check (`replaced`: its plan id
    /// and why), since without an answer it would drive on until its plan deadline; `None` (no
    /// plan, as for any bad request) when the car drives nothing the server was asked to keep.
    fn refusal_stop(&self, req: &PlanRequest, planner: &str, replaced: Option<&(String, String)>, reason: &str, started: Instant) -> Option<PlanMsg> {
        let (_, why) = replaced?;
        warn!(vehicle = %req.vehicle, request_id = req.request_id, %reason, "tracked trajectory not kept and no new plan: sending stop");
        Some(PlanMsg { reason: Some(format!("{why}; no new plan: {reason}")), ..self.plan_msg(req, planner, PlanStatus::Stop, started) })
    }

    /// Answers a request whose pose is at its goal by the goal criterion (`wire::at_goal`): an
    /// `ok` plan with `goal_reached` that stands there for a second. False: not at the goal.
    fn try_goal(&self, req: &PlanRequest, scene: &Scene, planner: &str, started: Instant) -> bool {
        let p = &req.pose;
        if !wire::at_goal(p.x, p.y, p.yaw, p.speed, &scene.goal) {
            return false;
        }
        let stand = |t| TrajPoint { t, x: p.x, y: p.y, yaw: p.yaw, v: 0.0 };
        let msg = PlanMsg { trajectory: vec![stand(0.0), stand(1.0)], goal_reached: true, ..self.plan_msg(req, planner, PlanStatus::Ok, started) };
        debug!(vehicle = %req.vehicle, request_id = req.request_id, "at the goal");
        self.publish(msg, std::time::Duration::ZERO);
        true
    }

    /// Publishes the refusal of `req` (`status: refused` with `reason`). The request may not
    /// have validated: its start stamp is copied only where valid, and an answer that would not
    /// validate is not sent.
    fn refuse(&self, req: &PlanRequest, planner: &str, reason: &str, started: Instant) {
        let msg = PlanMsg {
            reason: Some(reason.to_string()),
            start_stamp: req.valid_start_stamp(),
            ..self.plan_msg(req, planner, PlanStatus::Refused, started)
        };
        match wire::Validate::validate(&msg) {
            Ok(()) => self.publish(msg, std::time::Duration::ZERO),
            Err(e) => debug!(vehicle = %req.vehicle, error = %e, "refusal not sent"),
        }
    }

    /// The answer to `req` with a fresh plan id, stamped now, planning time since `started`, no
    /// trajectory yet.
    fn plan_msg(
        &self,
        req: &PlanRequest,
        planner: &str,
        status: PlanStatus,
        started: Instant,
    ) -> PlanMsg {
        let n = self.counter.fetch_add(1, Ordering::Relaxed) + 1;
        PlanMsg {
            v: wire::VERSION,
            vehicle: req.vehicle.clone(),
            plan_id: format!("{}-{n}", self.opts.instance),
            request_id: req.request_id,
            request_stamp: req.stamp,
            start_stamp: Some(req.start()),
            stamp: wire::now_stamp(),
            status,
            reason: None,
            trajectory: vec![],
            planning_ms: started.elapsed().as_secs_f64() * 1e3,
            planner: planner.into(),
            server: self.opts.instance.clone(),
            confirms: None,
            replaces: None,
            goal_reached: false,
        }
    }

    fn publish(&self, msg: PlanMsg, waited: std::time::Duration) {
        self.publish_planned(msg, waited, None);
    }

    /// Publishes `msg`, then records it (with the planner's trace of the request, where it has one).
    fn publish_planned(&self, msg: PlanMsg, waited: std::time::Duration, planned: Option<Planned>) {
        match msg.status {
            PlanStatus::Ok => self.stats.plans_ok.fetch_add(1, Ordering::Relaxed),
            PlanStatus::Stop => self.stats.plans_stop.fetch_add(1, Ordering::Relaxed),
            PlanStatus::Refused => self.stats.refusals.fetch_add(1, Ordering::Relaxed),
        };
        let topic = wire::topic(&msg.vehicle, Channel::Plan);
        if msg.status == PlanStatus::Stop {
            info!(vehicle = %msg.vehicle, request_id = msg.request_id, reason = msg.reason.as_deref().unwrap_or(""), "stop plan");
        } else if msg.status == PlanStatus::Ok {
            debug!(
                vehicle = %msg.vehicle,
                request_id = msg.request_id,
                points = msg.trajectory.len(),
                planning_ms = msg.planning_ms,
                queued_ms = waited.as_secs_f64() * 1e3,
                "plan"
            );
        }
        let payload = wire::encode(&msg);
        // With a plan key, the MAC over the exact payload rides beside it (rstp_proto::auth).
        let properties = rumqttc::v5::mqttbytes::v5::PublishProperties {
            user_properties: self.opts.plan_key.iter().map(|k| (rstp_proto::auth::MAC_PROPERTY.to_string(), k.sign(&topic, &payload))).collect(),
            ..Default::default()
        };
        if let Err(e) = self.client.try_publish_with_properties(topic, QoS::AtLeastOnce, false, payload, properties) {
            warn!(vehicle = %msg.vehicle, error = %e, "cannot publish the plan (client queue full or closed)");
        }
        if let Some(rec) = &self.opts.recorder {
            crate::record::answer(rec, &msg, planned);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rstp_proto::wire::{ObstacleObs, WirePose};

    #[test]
    fn request_scene_takes_goal_and_obstacles_from_the_request() {
        let base = Scene::load(&std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenes/cs1.toml")).unwrap();
        let req = PlanRequest {
            v: 1,
            vehicle: "c".into(),
            request_id: 1,
            stamp: 100.0,
            scene: base.name.clone(),
            pose: WirePose { x: 0.86, y: 0.03, yaw: 0.0, speed: 0.0 },
            start_stamp: None,
            goal: Some(WirePose { x: 1.0, y: 2.0, yaw: 0.5, speed: 0.0 }),
            obstacles: vec![ObstacleObs { id: 0, x: 3.0, y: 1.2, vx: -0.4, vy: 0.0, yaw: None, length: 0.6, width: 0.4, stamp: 99.0, moves_until: None }],
            composition: None,
            tracked: None,
        };
        let s = request_scene(&base, &req);
        assert_eq!(s.goal, Pose::new(1.0, 2.0, 0.5));
        assert_eq!(s.obstacles.len(), 1);
        // Seen 1 s before the request: 0.4 m further west at the request's time (scene t = 0).
        assert!((s.obstacles[0].pose_at(0.0).x - 2.6).abs() < 1e-9);
        assert!((s.obstacles[0].pose_at(2.0).x - 1.8).abs() < 1e-9);
        // A plan that starts 0.5 s after the pose: the box 0.2 m further on at scene t = 0.
        let s = request_scene(&base, &PlanRequest { start_stamp: Some(100.5), ..req });
        assert!((s.obstacles[0].pose_at(0.0).x - 2.4).abs() < 1e-9);
    }

    #[test]
    fn stale_drops_are_warned_about_first_then_every_hundredth() {
        let warned: Vec<u64> = (1..=1000).filter(|&n| stale_warned(n)).collect();
        assert_eq!(warned.len(), 10 + 10);
        assert_eq!(&warned[..11], &[1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 100]);
        assert_eq!(warned.last(), Some(&1000));
    }

    /// SS and the options of a one-thread Hybrid A* service on it (no broker needed).
    fn ss_hybrid_astar() -> (Scene, ServeOptions) {
        let scene = Scene::load(&std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenes/ss.toml")).unwrap();
        let mut o = ServeOptions::new(
            super::super::BrokerOptions::new(wire::BrokerUrl::parse("127.0.0.1:1").unwrap(), "t".into()),
            scene.clone(),
            crate::service::serve::PlannerChoice::hybrid_astar(),
        );
        o.workers = 1;
        (scene, o)
    }

    #[test]
    fn a_tracked_trajectory_that_fails_and_cannot_be_replaced_gets_a_stop_with_the_reason() {
        // The car drives a trajectory along the south corridor that does not end at its request's
        // goal (so it is not kept), and a box now stands where the car is (so no new plan can
        // start there). The server used to send nothing, and the car drove on until its
        // plan deadline.
        use rumqttc::v5::MqttOptions;
        let (scene, o) = ss_hybrid_astar();
        let mut backend = WorkerPlanner::build(&o).unwrap();
        // Publishing needs no broker: the client queues the message (the event loop is kept).
        let (client, _eventloop) = AsyncClient::new(MqttOptions::new("t", "127.0.0.1", 1), 16);
        let ctx = Ctx {
            queue: Arc::new(Queue::new(std::time::Duration::ZERO)),
            client,
            stats: Arc::new(ServeStats::default()),
            world: Arc::new(StaticWorld::new(&scene.map).unwrap()),
            opts: Arc::new(o),
            counter: Arc::new(AtomicU64::new(0)),
        };
        let s = scene.start.unwrap();
        let corridor: Vec<TrajPoint> = (0..=20).map(|k| TrajPoint { t: k as f64 * 0.1, x: s.x + 0.05 * k as f64, y: s.y, yaw: 0.0, v: 0.5 }).collect();
        let now = wire::now_stamp();
        let req = PlanRequest {
            v: 1,
            vehicle: "c".into(),
            request_id: 7,
            stamp: now,
            scene: scene.name.clone(),
            pose: WirePose { x: s.x, y: s.y, yaw: 0.0, speed: 0.5 },
            start_stamp: None,
            goal: Some(WirePose { x: scene.goal.x, y: scene.goal.y, yaw: scene.goal.yaw, speed: 0.0 }),
            obstacles: vec![ObstacleObs { id: 0, x: s.x + 0.15, y: s.y, vx: 0.0, vy: 0.0, yaw: None, length: 0.3, width: 0.3, stamp: now, moves_until: None }],
            composition: None,
            tracked: Some(wire::TrackedPlan { plan_id: "s-1".into(), trajectory: corridor }),
        };
        let why = confirm_tracked(&ctx.world, &request_scene(&scene, &req), &req, req.tracked.as_ref().unwrap()).unwrap_err();
        assert!(why.why.contains("from the goal") && why.conflict_at.is_none(), "{why}");
        assert!(ctx.handle(&mut backend, Job { req: req.clone(), waited: std::time::Duration::ZERO }));
        assert_eq!(ctx.stats.plans_stop.load(Ordering::Relaxed), 1, "no stop was sent");
        assert_eq!(ctx.stats.rejected.load(Ordering::Relaxed), 0);
        // The stop says why: the trajectory's failure and the planner's refusal.
        let replaced = ("s-1".to_string(), format!("the tracked trajectory of plan s-1: {why}"));
        let stop = ctx.refusal_stop(&req, "hybrid_astar", Some(&replaced), "start overlaps a moving obstacle", Instant::now()).unwrap();
        assert_eq!((stop.status, stop.request_id, stop.trajectory.len()), (PlanStatus::Stop, 7, 0));
        let reason = stop.reason.unwrap();
        assert!(reason.contains("tracked trajectory of plan s-1") && reason.contains("no new plan: start overlaps"), "{reason}");
        assert!(wire::Validate::validate(&ctx.plan_msg(&req, "x", PlanStatus::Stop, Instant::now())).is_ok());
        // A request that offered no trajectory and cannot be planned still gets no plan.
        assert!(ctx.refusal_stop(&req, "hybrid_astar", None, "bad start", Instant::now()).is_none());
        let untracked = PlanRequest { tracked: None, stamp: wire::now_stamp(), ..req.clone() };
        assert!(ctx.handle(&mut backend, Job { req: untracked, waited: std::time::Duration::ZERO }));
        assert_eq!(ctx.stats.plans_stop.load(Ordering::Relaxed), 1);
        assert_eq!(ctx.stats.rejected.load(Ordering::Relaxed), 1);
        // ... and, from revision 1.2, a refusal that says why.
        assert_eq!(ctx.stats.refusals.load(Ordering::Relaxed), 1);
        // A request whose pose is at its goal: an ok answer that says so, nothing planned.
        let g = scene.goal;
        let at_goal = PlanRequest {
            tracked: None,
            obstacles: vec![],
            stamp: wire::now_stamp(),
            pose: WirePose { x: g.x + 0.05, y: g.y, yaw: g.yaw, speed: 0.01 },
            ..req
        };
        assert!(ctx.handle(&mut backend, Job { req: at_goal, waited: std::time::Duration::ZERO }));
        assert_eq!(ctx.stats.plans_ok.load(Ordering::Relaxed), 1);
    }

    #[test]
    fn hybrid_astar_backend_plans_and_refuses_bad_starts() {
        let (scene, o) = ss_hybrid_astar();
        let mut b = WorkerPlanner::build(&o).unwrap();
        let start = scene.start.unwrap();
        let settings = PlanSettings::default();
        match b.plan(&scene, &start, &settings).unwrap() {
            Answer::Ok(t) => {
                assert_eq!(t[0].t, 0.0);
                assert!(t.len() > 10);
            }
            Answer::Stop(r) => panic!("stop: {r}"),
        }
        let outside = Pose::new(scene.bounds.x_max + 5.0, 0.0, 0.0);
        let e = b.plan(&scene, &outside, &settings).err().unwrap();
        assert!(e.contains("outside the bounds"), "{e}");
    }

    #[test]
    fn a_request_sets_its_own_composition_and_draws_its_own_noise() {
        use crate::model::compose::Rule;
        use crate::pipeline::plan::Weights;
        use rstp_proto::wire::{CompositionMsg, CompositionRule};
        let scene = Scene::load(&std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenes/cs1.toml")).unwrap();
        let o = ServeOptions::new(
            super::super::BrokerOptions::new(wire::BrokerUrl::parse("127.0.0.1:1").unwrap(), "t".into()),
            scene.clone(),
            crate::service::serve::PlannerChoice::hybrid_astar(),
        );
        let req = |id, composition| PlanRequest {
            v: 1,
            vehicle: "c".into(),
            request_id: id,
            stamp: 100.0,
            scene: scene.name.clone(),
            pose: WirePose { x: 0.86, y: 0.03, yaw: 0.0, speed: 0.0 },
            start_stamp: None,
            goal: None,
            obstacles: vec![],
            composition,
            tracked: None,
        };
        // No composition: the server's defaults (the paper's rule, nu_i 0.3); the seed is the id.
        let s = request_settings(&o, &req(41, None));
        assert_eq!((s.rule, s.weights, s.seed), (Rule::Shared, Weights::default(), 41));
        assert_ne!(request_settings(&o, &req(42, None)).seed, s.seed);
        // The request's fields override one by one.
        let c = CompositionMsg { obstacle_weight: Some(0.8), ..Default::default() };
        let s = request_settings(&o, &req(1, Some(c)));
        assert_eq!((s.rule, s.weights), (Rule::Shared, Weights { base: 1.0, obstacle: 0.8 }));
        let c = CompositionMsg { rule: Some(CompositionRule::Sum), base_weight: Some(5.0), obstacle_weight: None };
        let s = request_settings(&o, &req(1, Some(c)));
        assert_eq!((s.rule, s.weights), (Rule::Sum, Weights { base: 5.0, obstacle: 0.3 }));
        // A server defaulting to `sum` with base 5: a request asking for `shared` gets base 1,
        // which the planner accepts (base weights other than 1 are refused outside `sum`).
        let mut o5 = o.clone();
        o5.pipeline.rule = Rule::Sum;
        o5.pipeline.weights = Weights { base: 5.0, obstacle: 0.8 };
        let c = CompositionMsg { rule: Some(CompositionRule::Shared), ..Default::default() };
        let s = request_settings(&o5, &req(1, Some(c)));
        assert_eq!((s.rule, s.weights), (Rule::Shared, Weights { base: 1.0, obstacle: 0.8 }));
        assert!(s.weights.check(s.rule).is_ok());
        assert_eq!(request_settings(&o5, &req(1, None)).weights.base, 5.0);
    }

    #[test]
    fn the_planning_budget_runs_from_the_requests_stamp() {
        let scene = Scene::load(&std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenes/ss.toml")).unwrap();
        let o = ServeOptions::new(
            super::super::BrokerOptions::new(wire::BrokerUrl::parse("127.0.0.1:1").unwrap(), "t".into()),
            scene.clone(),
            crate::service::serve::PlannerChoice::hybrid_astar(),
        );
        let req = |age_s: f64| PlanRequest {
            v: 1,
            vehicle: "c".into(),
            request_id: 1,
            stamp: wire::now_stamp() - age_s,
            scene: scene.name.clone(),
            pose: WirePose { x: 0.86, y: 0.03, yaw: 0.0, speed: 0.0 },
            start_stamp: None,
            goal: None,
            obstacles: vec![],
            composition: None,
            tracked: None,
        };
        let full = request_settings(&o, &req(0.0)).budget.unwrap().as_secs_f64();
        assert!(full <= o.budget_ms / 1e3 && full > o.budget_ms / 1e3 - 0.05, "{full}");
        let half = o.budget_ms / 2e3;
        let waited = request_settings(&o, &req(half)).budget.unwrap().as_secs_f64();
        assert!((full - waited - half).abs() < 0.05, "{full} {waited}");
        assert_eq!(request_settings(&o, &req(10.0)).budget, Some(std::time::Duration::ZERO));
        // The planner's own default (plan, eval): no budget.
        assert_eq!(PlanSettings::default().budget, None);
    }
}
