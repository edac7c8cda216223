//! The car's decisions (docs/protocol.md, "What each side does with bad input", "Confirmation",
//! "Latency compensation") as a pure, deterministic state machine: [`Decisions`] takes
//! [`Event`]s (a control tick's clock, the broker link going up or down, plans, obstacle
//! observations, the measured pose) and answers with [`Output`]s (the drive command, the
//! messages to publish, notes to log). It reads no clock, socket or thread: every time comes in
//! as event data, so a test can replay any sequence of events exactly.
//! [`run_vehicle`](crate::run::run_vehicle) is the I/O around it.
//!
//! ## A control tick
//! [`Event::Clock`] (the tick's run time), then the link, plan and obstacle events that came in
//! since the last tick, then [`Event::Pose`] (answered by the tick's [`Output::Command`]),
//! [`Event::Moved`] (where the car is after the command: the goal check) and
//! [`Event::Publish`] (the pose, obstacle, request and status messages that fall due).
//!
//! Two clocks: the *run clock* (s since the start of the run, monotonic: the tick's time, a
//! plan's arrival, the tracker's schedule) and the car's *wall clock* (s since the epoch: message
//! stamps, and a plan's lateness against its `start_stamp`).
//!
//! ## Failsafe
//! The car is stopped (speed 0, steering held) when
//! * the newest valid plan is older than `plan_deadline` (default 0.5 s: time since it arrived),
//!   i.e. the server went quiet;
//! * (not a stop, a refusal) a plan arrives more than `plan_deadline` after its own start: it is
//!   stale and ignored, and the car goes on with what it had;
//! * (not a stop, a refusal) a plan answers no request this car has outstanding: its
//!   `request_id` is not one of the last [`REQUEST_WINDOW`] requests the car issued, or its
//!   `request_stamp` is not that request's stamp (a plan from another run, a replay, a rogue
//!   client's). It is refused unread: it neither moves the car nor locks out later plans;
//! * (not a stop, a refusal) with a plan key, a plan without a valid MAC (`rstp_proto::auth`;
//!   checked by the I/O before the plan is parsed, [`Event::PlanRefused`]);
//! * (not a stop, a refusal) a plan answers an older request than one already answered;
//! * (not a stop, a refusal) a new plan would start against the car's motion (it begins in
//!   reverse while the car rolls forward faster than `against_motion_speed`, or the other way):
//!   every plan starts from rest, and the car would first brake along its own heading, a path no
//!   check saw. It is ignored like a stale plan;
//! * the plan says `stop`, or the server `refused` the request (revision 1.2: the request
//!   cannot be planned as it stands; logged at warn with the server's reason);
//! * the broker connection is lost;
//! * a malformed plan arrives (it is also logged with the reason);
//! * no fresh pose came (UDP: none for `pose_timeout`).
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
//! finished it, when it `replaces` it (the server found it unsafe), or when its path leaves the
//! tracked one by more than `switch_threshold_m` within its first `compare_length_m`; otherwise
//! it *confirms* the tracked trajectory (resets its age) and the tracker keeps its schedule. This
//! keeps the car moving smoothly: the planners plan from rest, so adopting every replan would
//! brake the car at every replan. A plan that `confirms` the tracked trajectory resets its age;
//! one that confirms another is ignored.
//!
//! ## Confirmation
//! While the car drives on its trajectory's schedule (within `offer_cross_track_m` of the path
//! and `offer_along_track_m` along it at the last control tick), each request offers the rest of
//! that trajectory from the request's start (`tracked`) for the server to confirm.

use crate::plan_lead::LeadEstimator;
use crate::pure_pursuit::{polyline_distance, split_segments, PurePursuit, PurePursuitConfig};
use crate::run::RunOptions;
use crate::sim::Command;
use rstp_proto::pose::wrap_angle;
use rstp_proto::wire::{
    self, ObstacleObs, ObstaclesMsg, PlanMsg, PlanRequest, PlanStatus, PoseMsg, VehicleState, WireError, WirePose,
};
use rstp_proto::{State, TrajPoint, Trajectory, Vehicle};
use serde::Serialize;
use tracing::{debug, info, warn};

/// How many of its latest requests a car accepts plans for (at 5 requests a second, the last
/// 12.8 s: far longer than any plan that is not stale takes).
pub const REQUEST_WINDOW: usize = 64;

/// What happens to the car (see the module docs for the order within a control tick).
#[derive(Debug, Clone)]
pub enum Event {
    /// A control tick begins at run time `t` (s since the start of the run).
    Clock { t: f64 },
    /// The broker connection is up.
    LinkUp,
    /// The broker connection failed or was lost (why).
    LinkDown(String),
    /// A plan message as decoded and validated (`Err`: malformed), that arrived at run time
    /// `received` and is handled when the car's wall clock says `stamp`.
    Plan { plan: Result<PlanMsg, WireError>, received: f64, stamp: f64 },
    /// A plan message refused before it was parsed (with a plan key: unsigned or wrongly
    /// signed), and why.
    PlanRefused { reason: String },
    /// Obstacle observations from perception.
    Obstacles(ObstaclesMsg),
    /// The tick's measured state (`None`: no fresh one) and the steering angle the car holds
    /// now. Answered by the tick's [`Output::Command`].
    Pose { state: Option<State>, steer: f64 },
    /// Where the car is after the tick's command (the simulator's true state; the real car's
    /// measured one; `None`: not known yet): the goal check.
    Moved { state: Option<State> },
    /// The tick's messages fall due: the car's wall clock `stamp`, and a simulated world's moving
    /// boxes as seen at `stamp` (`None`: the obstacles come from perception, [`Event::Obstacles`]).
    Publish { stamp: f64, world: Option<Vec<ObstacleObs>> },
    /// The run ends; the steering angle the car holds.
    End { steer: f64 },
}

/// What the car does.
#[derive(Debug, Clone)]
pub enum Output {
    /// Drive `cmd`; with `stop` the failsafe holds the car (speed 0, steering held) and says why.
    Command { cmd: Command, stop: Option<String> },
    /// Publish the pose (`pose`, QoS 0).
    Pose(PoseMsg),
    /// Publish the simulated world's boxes (`obstacles`, QoS 0).
    Obstacles(ObstaclesMsg),
    /// Publish a plan request (`request`, QoS 1).
    Request(Box<PlanRequest>),
    /// Publish the retained status (stamped when it is sent).
    Status { state: VehicleState, reason: Option<String> },
    /// Log this.
    Note(Note),
}

/// Something the car decided that is worth a log line ([`Note::log`] writes it).
#[derive(Debug, Clone, PartialEq)]
pub enum Note {
    /// A plan that does not parse, validate or name this vehicle: the car stops (warn).
    MalformedPlan { reason: String },
    /// A plan for an older request than one already answered, ignored (warn).
    OlderRequest { request_id: u64 },
    /// A plan refused unread (warn): it answers no outstanding request of this car, or (with a
    /// plan key) its MAC is missing or wrong. `plan_id` when it was parsed.
    Refused { plan_id: Option<String>, reason: String },
    /// A plan more than the deadline after its start, ignored (warn).
    Stale { plan_id: String, reason: String },
    /// A confirmation of a trajectory the car no longer drives, ignored (debug).
    ConfirmsAnother { plan_id: String, confirms: String },
    /// The server found the tracked trajectory unsafe; its replacement is adopted (info).
    Replaced { plan_id: String, reason: String },
    /// A new plan that starts against the car's motion, ignored (warn).
    AgainstMotion { plan_id: String, reason: String },
    /// A plan adopted: it starts `starts_in` s after its arrival (debug).
    Adopted { plan_id: String, points: usize, starts_in: f64, speed: Option<f64> },
    /// The failsafe stops the car (info).
    Stopped { t: f64, reason: String },
    /// The car drives again (info).
    Driving { t: f64 },
    /// The goal is reached (info); `by_server`: the server's answer said so (`goal_reached`).
    GoalReached { t: f64, by_server: bool },
    /// The server refused a request (`status: refused`): the car stops (warn).
    RequestRefused { request_id: u64, reason: String },
    /// A request without the tracked trajectory: the car is off its path or schedule (debug).
    NotOffered { cross_track: f64, along_track: f64, done: bool },
}

impl Note {
    /// Writes the note to the log, at its level.
    pub fn log(&self, vehicle: &str) {
        match self {
            Note::MalformedPlan { reason } => warn!(%vehicle, reason = %reason, "malformed plan rejected; stopping"),
            Note::OlderRequest { request_id } => {
                warn!(%vehicle, request_id = *request_id, "plan refused: it answers an older request than one already answered")
            }
            Note::Refused { plan_id, reason } => {
                warn!(%vehicle, plan_id = plan_id.as_deref().unwrap_or("?"), reason = %reason, "plan refused")
            }
            Note::Stale { plan_id, reason } | Note::AgainstMotion { plan_id, reason } => {
                warn!(%vehicle, plan_id = %plan_id, reason = %reason, "plan rejected")
            }
            Note::ConfirmsAnother { plan_id, confirms } => {
                debug!(%vehicle, plan_id = %plan_id, confirms = %confirms, "confirmation of a trajectory no longer driven ignored")
            }
            Note::Replaced { plan_id, reason } => info!(%vehicle, plan_id = %plan_id, reason = reason.as_str(), "tracked trajectory replaced"),
            Note::Adopted { plan_id, points, starts_in, speed } => {
                debug!(%vehicle, plan_id = %plan_id, points = *points, starts_in = *starts_in, speed = *speed, "plan adopted")
            }
            Note::Stopped { t, reason } => info!(%vehicle, t = *t, reason = %reason, "failsafe stop"),
            Note::Driving { t } => info!(%vehicle, t = *t, "driving"),
            Note::GoalReached { t, by_server } => info!(%vehicle, t = *t, by_server = *by_server, "goal reached"),
            Note::RequestRefused { request_id, reason } => {
                warn!(%vehicle, request_id = *request_id, reason = %reason, "request refused by the server; stopping")
            }
            Note::NotOffered { cross_track, along_track, done } => {
                debug!(%vehicle, cross_track = *cross_track, along_track = *along_track, done = *done, "tracked trajectory not offered")
            }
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

/// What the car decided over a run (the decision part of [`crate::run::RunReport`], whose JSON
/// holds these keys).
#[derive(Debug, Clone, Default, Serialize)]
pub struct Tally {
    /// Valid plans received (ok and stop, confirmations included).
    pub plans: usize,
    pub plans_stop: usize,
    /// Answers that refused the request (`status: refused`, revision 1.2): each stops the car.
    pub requests_refused: usize,
    /// Plans that replaced the tracked trajectory.
    pub plans_adopted: usize,
    /// Plans that confirmed the tracked trajectory (`PlanMsg::confirms`).
    pub plans_confirmed: usize,
    /// Malformed, stale, against-motion and refused plans.
    pub plans_rejected: usize,
    /// Of those, plans refused unread: answering no outstanding request of this car, or (with a
    /// plan key) unsigned or wrongly signed. Not counted in `plans`.
    pub plans_refused: usize,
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
    /// The first adopted trajectory (for pictures).
    #[serde(skip)]
    pub first_plan: Option<Trajectory>,
}

/// How the run goes so far, for a live status line ([`Decisions::progress`],
/// `RunOptions::progress`); its `Display` is the line, e.g.
/// `  12.4 s  0.82 m/s  plans 23  stops 0  driving`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Progress {
    /// Run time of the latest control tick (s).
    pub t: f64,
    /// The newest measured speed (m/s, negative in reverse; 0 before the first pose).
    pub speed: f64,
    /// Valid plans received (ok and stop, confirmations included).
    pub plans: usize,
    /// Failsafe stops so far.
    pub stops: usize,
    /// What the car is doing (the state its `status` messages carry).
    pub state: VehicleState,
    /// Why it stands, when `state` is `Stopped`.
    pub reason: Option<String>,
}

impl Default for Progress {
    /// Before the run: not connected, nothing received.
    fn default() -> Self {
        Self { t: 0.0, speed: 0.0, plans: 0, stops: 0, state: VehicleState::Offline, reason: None }
    }
}

impl std::fmt::Display for Progress {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let state = match self.state {
            VehicleState::Online => "online",
            VehicleState::Driving => "driving",
            VehicleState::Stopped => "stopped",
            VehicleState::Goal => "at the goal",
            VehicleState::Offline => "offline",
        };
        write!(f, "{:6.1} s {:5.2} m/s  plans {}  stops {}  {state}", self.t, self.speed, self.plans, self.stops)?;
        match &self.reason {
            Some(r) => write!(f, " ({r})"),
            None => Ok(()),
        }
    }
}

/// The trajectory being driven.
pub(crate) struct Active {
    pub(crate) tracker: PurePursuit,
    /// When (run clock) the newest plan that adopted or confirmed it arrived.
    pub(crate) fresh: f64,
    pub(crate) request_id: u64,
    /// The plan the trajectory came from.
    pub(crate) plan_id: String,
}

/// The car's decisions (see the module docs).
pub struct Decisions {
    opts: RunOptions,
    /// The car's geometry and limits, for the tracker.
    vehicle: Vehicle,
    pose_every: u64,
    request_every: u64,
    status_every: u64,
    /// The current tick's run time.
    t: f64,
    /// Ticks published so far.
    tick: u64,
    connected: bool,
    active: Option<Active>,
    lead: LeadEstimator,
    /// Why the newest answer stops the car (`plan says stop: …`, `request refused: …`).
    stop_plan: Option<String>,
    newest_request_answered: u64,
    request_id: u64,
    /// The last [`REQUEST_WINDOW`] requests issued: (request id, stamp), oldest first.
    issued: std::collections::VecDeque<(u64, f64)>,
    pose_seq: u64,
    latest_obstacles: Option<ObstaclesMsg>,
    /// A stop that an event of this tick calls for (link lost, malformed plan).
    failsafe: Option<String>,
    /// This tick's measured state.
    measured: Option<State>,
    /// The newest measured state.
    last_state: Option<State>,
    /// Why the car stands (None: it drives, or is at the goal).
    stopped_reason: Option<String>,
    /// The state of the last status published.
    state_published: Option<VehicleState>,
    at_goal: bool,
    tally: Tally,
}

impl Decisions {
    /// A car that waits for its first plan, not yet connected. `vehicle`: its geometry and limits.
    pub fn new(opts: &RunOptions, vehicle: Vehicle) -> Self {
        let every = |hz: f64| (opts.control_hz / hz).round().max(1.0) as u64;
        Self {
            opts: opts.clone(),
            vehicle,
            pose_every: every(opts.pose_hz),
            request_every: every(opts.replan_hz),
            status_every: opts.control_hz.round().max(1.0) as u64,
            t: 0.0,
            tick: 0,
            connected: false,
            active: None,
            lead: LeadEstimator::default(),
            stop_plan: None,
            newest_request_answered: 0,
            request_id: 0,
            issued: std::collections::VecDeque::with_capacity(REQUEST_WINDOW),
            pose_seq: 0,
            latest_obstacles: None,
            failsafe: None,
            measured: None,
            last_state: None,
            stopped_reason: Some("waiting for the first plan".into()),
            state_published: None,
            at_goal: false,
            tally: Tally::default(),
        }
    }

    /// True once the goal is reached.
    pub fn at_goal(&self) -> bool {
        self.at_goal
    }

    /// The newest measured state.
    pub fn last_state(&self) -> Option<State> {
        self.last_state
    }

    /// What the car decided so far.
    pub fn tally(&self) -> &Tally {
        &self.tally
    }

    /// How the run goes so far (the latest tick's time, the newest measured speed, the tally's
    /// plans and stops, the state of the status messages).
    pub fn progress(&self) -> Progress {
        let (state, reason) = self.state();
        Progress {
            t: self.t,
            speed: self.last_state.map_or(0.0, |s| s.v),
            plans: self.tally.plans,
            stops: self.tally.stops.len(),
            state,
            reason,
        }
    }

    /// What the car is doing, and why it stands.
    fn state(&self) -> (VehicleState, Option<String>) {
        if self.at_goal {
            (VehicleState::Goal, None)
        } else if let Some(r) = &self.stopped_reason {
            (VehicleState::Stopped, Some(r.clone()))
        } else {
            (VehicleState::Driving, None)
        }
    }

    /// Takes one event; what the car does about it.
    pub fn handle(&mut self, event: Event) -> Vec<Output> {
        let mut out = Vec::new();
        match event {
            Event::Clock { t } => self.t = t,
            Event::LinkUp => self.connected = true,
            Event::LinkDown(why) => {
                if self.connected || self.active.is_some() {
                    self.failsafe = Some(format!("broker connection lost: {why}"));
                }
                self.connected = false;
                self.active = None;
            }
            Event::Obstacles(m) => self.latest_obstacles = Some(m),
            Event::Plan { plan, received, stamp } => {
                let plan = plan.and_then(|m| wire::check_same_vehicle(&self.opts.vehicle, &m.vehicle).map(|_| m));
                match plan {
                    Ok(plan) => self.plan(plan, received, stamp, &mut out),
                    Err(e) => {
                        self.tally.plans_rejected += 1;
                        out.push(Output::Note(Note::MalformedPlan { reason: e.to_string() }));
                        self.failsafe = Some(format!("malformed plan: {e}"));
                        self.active = None;
                    }
                }
            }
            Event::PlanRefused { reason } => self.refuse(None, reason, &mut out),
            Event::Pose { state, steer } => self.control(state, steer, &mut out),
            Event::Moved { state } => self.moved(state, &mut out),
            Event::Publish { stamp, world } => self.publish(stamp, world, &mut out),
            Event::End { steer } => {
                out.push(Output::Command { cmd: Command { speed: 0.0, steer }, stop: Some("run ended".into()) });
                let state = if self.at_goal { VehicleState::Goal } else { VehicleState::Stopped };
                out.push(Output::Status { state, reason: None });
            }
        }
        out
    }

    /// A plan refused unread: it changes nothing but the tally and the log.
    fn refuse(&mut self, plan_id: Option<String>, reason: String, out: &mut Vec<Output>) {
        self.tally.plans_rejected += 1;
        self.tally.plans_refused += 1;
        out.push(Output::Note(Note::Refused { plan_id, reason }));
    }

    /// Why `plan` answers no request this car has outstanding (None: it answers one).
    fn unanswered(&self, plan: &PlanMsg) -> Option<String> {
        let id = plan.request_id;
        if let Some((_, stamp)) = self.issued.iter().find(|(i, _)| *i == id) {
            // The server copies the request's stamp; JSON carries it exactly (1 us of slack for
            // another encoder). Another stamp: a plan for a request of an earlier run, replayed.
            return ((plan.request_stamp - stamp).abs() > 1e-6).then(|| {
                format!("request_stamp {} is not the stamp {stamp} of this car's request {id}", plan.request_stamp)
            });
        }
        Some(match self.issued.front() {
            _ if id > self.request_id || id == 0 => {
                format!("request {id} was never issued by this car (its newest is {})", self.request_id)
            }
            Some((oldest, _)) => format!("request {id} is older than the last {REQUEST_WINDOW} requests of this car (from {oldest} on)"),
            None => format!("this car has issued no request yet (the plan names request {id})"),
        })
    }

    /// A valid plan (the vehicle checked).
    fn plan(&mut self, plan: PlanMsg, received: f64, stamp: f64, out: &mut Vec<Output>) {
        let t = self.t;
        if let Some(reason) = self.unanswered(&plan) {
            self.refuse(Some(plan.plan_id), reason, out);
            return;
        }
        self.tally.plans += 1;
        if plan.confirms.is_none() {
            self.tally.planning_ms.push(plan.planning_ms);
        }
        // The lead covers the round trips of planning: confirmations (a millisecond's check) and
        // refusals say nothing about how long a new plan takes.
        if plan.confirms.is_none() && plan.status != PlanStatus::Refused {
            self.lead.record(stamp - plan.request_stamp);
        }
        if plan.request_id < self.newest_request_answered {
            out.push(Output::Note(Note::OlderRequest { request_id: plan.request_id }));
            return;
        }
        // How long ago the plan started (negative: it starts in the future).
        let late = stamp - plan.start();
        if late > self.opts.plan_deadline_s {
            self.tally.plans_rejected += 1;
            let reason = format!(
                "stale plan: it started {:.0} ms ago (its request is {:.0} ms old)",
                late * 1e3,
                (stamp - plan.request_stamp) * 1e3
            );
            out.push(Output::Note(Note::Stale { plan_id: plan.plan_id, reason }));
            return;
        }
        // The plan's start on the run clock: a car that waits (no plan, or one that has not
        // started) waits for it; one driving a started plan (so already past the new plan's
        // first pose) and a late plan start at once, at the plan's own speeds (the safety filter
        // checked those, not a faster catch-up).
        let driving = self.active.as_ref().and_then(|a| a.tracker.start_time()).is_some_and(|t0| t0 <= t);
        let start = if driving { t } else { t - late.min(0.0) };
        self.newest_request_answered = plan.request_id;
        if let Some(id) = &plan.confirms {
            // The server found the tracked trajectory still safe: keep its schedule. A
            // confirmation of a trajectory no longer driven (the car stopped or switched
            // meanwhile) confirms nothing.
            match &mut self.active {
                Some(a) if &a.plan_id == id => {
                    self.tally.plans_confirmed += 1;
                    a.fresh = received;
                    a.request_id = plan.request_id;
                    self.stop_plan = None;
                }
                _ => out.push(Output::Note(Note::ConfirmsAnother { plan_id: plan.plan_id.clone(), confirms: id.clone() })),
            }
            return;
        }
        match plan.status {
            PlanStatus::Stop => {
                self.tally.plans_stop += 1;
                self.stop_plan = Some(format!("plan says stop: {}", plan.reason.as_deref().unwrap_or("no reason given")));
                self.active = None;
            }
            PlanStatus::Refused => {
                // Like a stop: the request as it stands gets no plan (a start in a wall, another
                // scene); the next requests are made from where the car then is.
                self.tally.requests_refused += 1;
                let reason = plan.reason.clone().unwrap_or_else(|| "no reason given".into());
                out.push(Output::Note(Note::RequestRefused { request_id: plan.request_id, reason: reason.clone() }));
                self.stop_plan = Some(format!("request refused: {reason}"));
                self.active = None;
            }
            PlanStatus::Ok if plan.goal_reached => {
                // The server found the request's pose at its goal: the car stands there and stops
                // requesting.
                self.stop_plan = None;
                self.active = None;
                if !self.at_goal {
                    self.at_goal = true;
                    out.push(Output::Note(Note::GoalReached { t, by_server: true }));
                }
            }
            PlanStatus::Ok => {
                self.stop_plan = None;
                let o = &self.opts;
                let adopt = match &self.active {
                    None => true,
                    // The server checked the tracked trajectory and found it unsafe.
                    Some(a) if plan.replaces.as_ref() == Some(&a.plan_id) => {
                        let reason = plan.reason.clone().unwrap_or_default();
                        out.push(Output::Note(Note::Replaced { plan_id: plan.plan_id.clone(), reason }));
                        true
                    }
                    Some(a) => {
                        a.tracker.is_done() || deviates(a.tracker.trajectory(), &plan.trajectory, o.compare_length_m, o.switch_threshold_m)
                    }
                };
                let traj = adopt.then(|| plan.trajectory());
                let moving = self.last_state.filter(|st| st.v.abs() > o.against_motion_speed);
                let against = traj.as_ref().zip(moving).and_then(|(tr, st)| against_motion(tr, st.v, &o.pure_pursuit));
                if let Some(reason) = against {
                    // A plan starts from rest: a car rolling the other way cannot drive it (it
                    // first brakes for v^2 / 2a along its own heading, which the safety filter
                    // never checked). Ignore it like a stale plan: the car goes on with what it
                    // had, or stops at the plan deadline, and the next requests are made from
                    // where it then is.
                    self.tally.plans_rejected += 1;
                    self.tally.plans_against_motion += 1;
                    out.push(Output::Note(Note::AgainstMotion { plan_id: plan.plan_id, reason }));
                } else if let Some(traj) = traj {
                    self.tally.plans_adopted += 1;
                    if self.tally.first_plan.is_none() {
                        self.tally.first_plan = Some(traj.clone());
                    }
                    out.push(Output::Note(Note::Adopted {
                        plan_id: plan.plan_id.clone(),
                        points: traj.len(),
                        starts_in: start - t,
                        speed: self.last_state.map(|st| st.v),
                    }));
                    self.active = Some(Active {
                        tracker: PurePursuit::new(traj, self.vehicle.clone(), o.pure_pursuit).starting_at(start),
                        fresh: received,
                        request_id: plan.request_id,
                        plan_id: plan.plan_id,
                    });
                } else if let Some(a) = &mut self.active {
                    a.fresh = received;
                    a.request_id = plan.request_id;
                }
            }
        }
    }

    /// The tick's command.
    fn control(&mut self, measured: Option<State>, steer: f64, out: &mut Vec<Output>) {
        let t = self.t;
        self.measured = measured;
        if let Some(s) = measured {
            self.last_state = Some(s);
        }
        let hold = Command { speed: 0.0, steer };
        let mut reason = self.failsafe.take();
        if reason.is_none() {
            reason = if self.at_goal {
                None
            } else if measured.is_none() {
                Some("no fresh pose from the car".into())
            } else if !self.connected {
                Some("not connected to the broker".into())
            } else if let Some(why) = &self.stop_plan {
                Some(why.clone())
            } else {
                match &self.active {
                    None => Some("waiting for a plan".into()),
                    Some(a) if t - a.fresh > self.opts.plan_deadline_s => {
                        Some(format!("plan older than {:.0} ms (request {})", self.opts.plan_deadline_s * 1e3, a.request_id))
                    }
                    Some(_) => None,
                }
            };
        }
        let cmd = match (&reason, &mut self.active, measured) {
            (None, Some(a), Some(s)) if !self.at_goal => a.tracker.control(t, &s),
            _ => hold,
        };
        // The car's speed cap (`--max-speed`), whatever the plan and the tracker say.
        let cmd = match self.opts.max_speed {
            Some(m) if cmd.speed.is_finite() => Command { speed: cmd.speed.clamp(-m, m), ..cmd },
            _ => cmd,
        };
        if let Some(r) = &reason {
            if self.stopped_reason.is_none() {
                out.push(Output::Note(Note::Stopped { t, reason: r.clone() }));
                self.tally.stops.push(StopEvent { t, reason: r.clone() });
                // A stopped car needs a fresh plan to move again.
                self.active = None;
            }
        } else if self.stopped_reason.is_some() && !self.at_goal {
            out.push(Output::Note(Note::Driving { t }));
        }
        self.stopped_reason = reason.clone();
        out.push(Output::Command { cmd, stop: reason });
    }

    /// The goal check (the protocol's goal criterion, `wire::at_goal`, with the run's
    /// tolerances): at rest within the tolerances, with the trajectory done or the rest of it
    /// within the tolerances too (a plan's last seconds are often a creep of a few cm/s, which the
    /// car need not finish; a trajectory that only passes the goal slowly is not done).
    fn moved(&mut self, state: Option<State>, out: &mut Vec<Output>) {
        let Some(s) = state else { return };
        let o = &self.opts;
        let g = o.goal;
        let near = |x: f64, y: f64, yaw: f64, v: f64| {
            (x - g.x).hypot(y - g.y) <= o.goal_tolerance_m
                && wrap_angle(yaw - g.yaw).abs().to_degrees() <= o.goal_yaw_tolerance_deg
                && v.abs() < o.stopped_speed
        };
        let t = self.t;
        let done = self.active.as_ref().is_some_and(|a| {
            a.tracker.is_done()
                || a.tracker.start_time().is_some_and(|t0| {
                    let traj = a.tracker.trajectory();
                    let from = traj.points.first().map_or(0.0, |p| p.t) + (t - t0);
                    t >= t0 && traj.points.iter().filter(|p| p.t >= from).all(|p| near(p.x, p.y, p.yaw, p.v))
                })
        });
        if near(s.x, s.y, s.yaw, s.v) && done && !self.at_goal {
            out.push(Output::Note(Note::GoalReached { t: self.t, by_server: false }));
            self.at_goal = true;
        }
    }

    /// The messages that fall due this tick.
    fn publish(&mut self, stamp: f64, world: Option<Vec<ObstacleObs>>, out: &mut Vec<Output>) {
        let tick = self.tick;
        self.tick += 1;
        let o = &self.opts;
        let vehicle = &o.vehicle;
        if tick.is_multiple_of(self.pose_every) {
            if let Some(s) = self.measured {
                self.pose_seq += 1;
                out.push(Output::Pose(PoseMsg {
                    v: wire::VERSION,
                    vehicle: vehicle.clone(),
                    seq: self.pose_seq,
                    stamp,
                    x: s.x,
                    y: s.y,
                    yaw: s.yaw,
                    speed: s.v,
                }));
            }
            if let Some(obs) = &world {
                out.push(Output::Obstacles(ObstaclesMsg {
                    v: wire::VERSION,
                    vehicle: vehicle.clone(),
                    seq: self.pose_seq,
                    stamp,
                    obstacles: obs.clone(),
                }));
            }
        }
        if tick.is_multiple_of(self.request_every) && self.connected && !self.at_goal {
            if let Some(s) = self.measured {
                self.request_id += 1;
                let lead_s = self.lead.lead(o.plan_lead);
                self.tally.plan_lead_ms = lead_s * 1e3;
                // The simulated world's boxes, or the newest observations at most 1 s old.
                let obstacles = world.unwrap_or_else(|| {
                    self.latest_obstacles.as_ref().filter(|m| stamp - m.stamp < 1.0).map(|m| m.obstacles.clone()).unwrap_or_default()
                });
                let tracked = self.active.as_ref().filter(|_| self.stopped_reason.is_none()).and_then(|a| {
                    let r = remainder(a, self.t + lead_s, o.offer_cross_track_m, o.offer_along_track_m);
                    if r.is_none() {
                        let st = a.tracker.status();
                        out.push(Output::Note(Note::NotOffered {
                            cross_track: st.cross_track_error,
                            along_track: st.along_track_error,
                            done: a.tracker.is_done(),
                        }));
                    }
                    r.map(|trajectory| wire::TrackedPlan { plan_id: a.plan_id.clone(), trajectory })
                });
                let req = PlanRequest {
                    v: wire::VERSION,
                    vehicle: vehicle.clone(),
                    request_id: self.request_id,
                    stamp,
                    scene: o.scene_name.clone(),
                    pose: WirePose { x: s.x, y: s.y, yaw: s.yaw, speed: s.v },
                    start_stamp: (lead_s > 0.0).then_some(stamp + lead_s),
                    goal: Some(WirePose { x: o.goal.x, y: o.goal.y, yaw: o.goal.yaw, speed: 0.0 }),
                    obstacles,
                    composition: o.composition,
                    tracked,
                };
                self.tally.requests += 1;
                self.tally.requests_tracked += usize::from(req.tracked.is_some());
                if self.issued.len() == REQUEST_WINDOW {
                    self.issued.pop_front();
                }
                self.issued.push_back((req.request_id, req.stamp));
                out.push(Output::Request(Box::new(req)));
            }
        }
        // Status on every change of the state (not of the reason alone) and once a second.
        let state = self.state();
        let changed = self.state_published != Some(state.0);
        if self.connected && (changed || tick.is_multiple_of(self.status_every)) {
            self.state_published = Some(state.0);
            out.push(Output::Status { state: state.0, reason: state.1 });
        }
    }
}

/// The rest of the tracked trajectory from run time `t` on, timed from 0 at `t`, when the car
/// drives it on schedule: started by `t` (not waiting for its start), not done, and within
/// `cross` of its path and `along` of its schedule at the last control call.
pub(crate) fn remainder(a: &Active, t: f64, cross: f64, along: f64) -> Option<Vec<TrajPoint>> {
    let t0 = a.tracker.start_time()?;
    let st = a.tracker.status();
    if t < t0 || a.tracker.is_done() || st.cross_track_error > cross || st.along_track_error.abs() > along {
        return None;
    }
    let traj = a.tracker.trajectory();
    let from = traj.points.first()?.t + (t - t0);
    let first = traj.sample(from)?;
    let mut out = vec![TrajPoint { t: 0.0, ..first }];
    out.extend(traj.points.iter().filter(|p| p.t > from + 1e-3).map(|p| TrajPoint { t: p.t - from, ..*p }));
    (out.len() >= 2).then_some(out)
}

/// Why `traj` cannot be adopted by a car rolling at `speed` (m/s, signed): its first segment
/// (pure pursuit's gears, `split_segments`) drives the other way. `None` when it drives the same
/// way, or the car stands (`speed == 0`).
pub(crate) fn against_motion(traj: &Trajectory, speed: f64, cfg: &PurePursuitConfig) -> Option<String> {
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
pub(crate) fn deviates(current: &Trajectory, new: &[TrajPoint], compare_length: f64, threshold: f64) -> bool {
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
    }

    #[test]
    fn a_car_on_schedule_offers_the_rest_of_its_trajectory_from_the_next_plans_start() {
        let vehicle = rstp_proto::Vehicle::f1tenth();
        // 0.5 m/s along y = 0, started at run time `t0`.
        let tracker = |t0: f64| PurePursuit::new(Trajectory::new(line(0.0, 100)), vehicle.clone(), PurePursuitConfig::default()).starting_at(t0);
        let mut a = Active {
            tracker: tracker(2.0),
            fresh: 0.0,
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


    /// One test per rule of docs/protocol.md that the car implements ("What each side does with
    /// bad input", "Confirmation", "Latency compensation"; also the `obstacles` and `status`
    /// rules of the car), each replaying a scripted run of events through [`Decisions`]: a
    /// connected car at 50 Hz whose measured state moves at the commanded speed along its heading.
    mod rules {
        use super::*;
        use crate::plan_lead::PlanLead;
        use rstp_proto::wire::BrokerUrl;
        use rstp_proto::Pose;

        /// The steering angle the car holds when stopped.
        const HELD: f64 = 0.1;
        /// The control period (s).
        const DT: f64 = 0.02;
        /// The car's wall clock at run time 0.
        const EPOCH: f64 = 1_765_692_000.0;
        /// Stamps near EPOCH are exact to about 2.4e-7 s.
        const STAMP_EPS: f64 = 1e-6;

        fn opts() -> RunOptions {
            // The goal is far away: no test reaches it.
            RunOptions::new(BrokerUrl::parse("mqtt://127.0.0.1:1883").unwrap(), "car1", "SS", Pose::new(20.0, 0.0, 0.0))
        }

        /// Straight east along `y` from `x0`, from rest: 1 s accelerating to 0.5 m/s, then
        /// cruising (10 s in all).
        fn east(x0: f64, y: f64) -> Vec<TrajPoint> {
            (0..=100)
                .map(|i| {
                    let t = i as f64 * 0.1;
                    let (s, v) = if t <= 1.0 { (0.25 * t * t, 0.5 * t) } else { (0.25 + 0.5 * (t - 1.0), 0.5) };
                    TrajPoint { t, x: x0 + s, y, yaw: 0.0, v }
                })
                .collect()
        }

        /// From rest at (x0, y), a short crawl, then 0.6 m in reverse.
        fn reverse_first(x0: f64, y: f64) -> Vec<TrajPoint> {
            let mut x = x0;
            (0..20)
                .map(|i| {
                    let v = if i < 2 { 0.0 } else { -0.5 };
                    let p = TrajPoint { t: i as f64 * 0.1, x, y, yaw: 0.0, v };
                    x += v * 0.1;
                    p
                })
                .collect()
        }

        /// The `ok` plan `plan_id` answering `req` with `trajectory`.
        fn answer(req: &PlanRequest, plan_id: &str, trajectory: Vec<TrajPoint>) -> PlanMsg {
            PlanMsg {
                v: wire::VERSION,
                vehicle: "car1".into(),
                plan_id: plan_id.into(),
                request_id: req.request_id,
                request_stamp: req.stamp,
                start_stamp: req.start_stamp,
                stamp: req.stamp,
                status: PlanStatus::Ok,
                reason: None,
                trajectory,
                planning_ms: 50.0,
                planner: "test".into(),
                server: "test".into(),
                confirms: None,
                replaces: None,
                goal_reached: false,
            }
        }

        /// The plan that confirms `req`'s tracked trajectory.
        fn confirmation(req: &PlanRequest) -> PlanMsg {
            let tracked = req.tracked.clone().unwrap();
            PlanMsg { confirms: Some(tracked.plan_id.clone()), ..answer(req, &format!("c{}", req.request_id), tracked.trajectory) }
        }

        /// What `pick` takes out of each output that has it, in order.
        fn picked<T>(out: &[Output], pick: impl Fn(&Output) -> Option<T>) -> Vec<T> {
            out.iter().filter_map(pick).collect()
        }

        fn command(out: &[Output]) -> (Command, Option<String>) {
            picked(out, |o| match o {
                Output::Command { cmd, stop } => Some((*cmd, stop.clone())),
                _ => None,
            })
            .pop()
            .unwrap()
        }

        fn requests(out: &[Output]) -> Vec<PlanRequest> {
            picked(out, |o| match o {
                Output::Request(r) => Some((**r).clone()),
                _ => None,
            })
        }

        fn statuses(out: &[Output]) -> Vec<(VehicleState, Option<String>)> {
            picked(out, |o| match o {
                Output::Status { state, reason } => Some((*state, reason.clone())),
                _ => None,
            })
        }

        fn notes(out: &[Output]) -> Vec<Note> {
            picked(out, |o| match o {
                Output::Note(n) => Some(n.clone()),
                _ => None,
            })
        }

        /// The car stands: speed 0, the steering held, and the failsafe says why.
        fn assert_stopped(out: &[Output], reason: &str) {
            let (cmd, stop) = command(out);
            assert_eq!(cmd, Command { speed: 0.0, steer: HELD });
            assert!(stop.as_deref().is_some_and(|s| s.starts_with(reason)), "{stop:?}, not {reason:?}");
        }

        /// A scripted run.
        struct Run {
            car: Decisions,
            /// Ticks done.
            n: u64,
            /// The measured state (None: no fresh pose).
            state: Option<State>,
            /// The newest request.
            request: Option<PlanRequest>,
            /// The state measured at the last tick (before it moved).
            measured: Option<State>,
        }

        impl Run {
            fn new(o: RunOptions) -> Self {
                Self { car: Decisions::new(&o, Vehicle::f1tenth()), n: 0, state: Some(State::new(0.0, 0.0, 0.0, 0.0)), request: None, measured: None }
            }

            /// The run time of the next tick.
            fn t(&self) -> f64 {
                self.n as f64 * DT
            }

            fn stamp(&self) -> f64 {
                EPOCH + self.t()
            }

            /// `plan` arriving in the next tick.
            fn plan(&self, plan: PlanMsg) -> Event {
                Event::Plan { plan: Ok(plan), received: self.t(), stamp: self.stamp() }
            }

            /// One control tick with `events` from the broker.
            fn tick(&mut self, events: Vec<Event>) -> Vec<Output> {
                let mut out = self.car.handle(Event::Clock { t: self.t() });
                for e in events {
                    out.extend(self.car.handle(e));
                }
                out.extend(self.car.handle(Event::Pose { state: self.state, steer: HELD }));
                self.measured = self.state;
                let (cmd, _) = command(&out);
                if let Some(s) = &mut self.state {
                    s.x += cmd.speed * s.yaw.cos() * DT;
                    s.y += cmd.speed * s.yaw.sin() * DT;
                    s.v = cmd.speed;
                }
                out.extend(self.car.handle(Event::Moved { state: self.state }));
                out.extend(self.car.handle(Event::Publish { stamp: self.stamp(), world: None }));
                self.n += 1;
                if let Some(r) = requests(&out).pop() {
                    self.request = Some(r);
                }
                out
            }

            /// Ticks until (not including) run time `t`, without plans.
            fn until(&mut self, t: f64) -> Vec<Output> {
                let mut out = vec![];
                while self.t() < t - 1e-9 {
                    out.extend(self.tick(vec![]));
                }
                out
            }

            /// Ticks to the next request (included).
            fn next_request(&mut self) -> PlanRequest {
                for _ in 0..50 {
                    if let Some(r) = requests(&self.tick(vec![])).pop() {
                        return r;
                    }
                }
                panic!("no request");
            }

            /// Ticks until run time `t`, each request that offers the tracked trajectory
            /// confirmed one tick later (a server's answer in 20 ms).
            fn confirming_until(&mut self, t: f64) -> Vec<Output> {
                let mut out = vec![];
                let mut pending = vec![];
                while self.t() < t - 1e-9 {
                    let o = self.tick(std::mem::take(&mut pending));
                    pending = requests(&o).iter().filter(|r| r.tracked.is_some()).map(|r| self.plan(confirmation(r))).collect();
                    out.extend(o);
                }
                out
            }

            /// The tracked trajectory: its plan, start on the run clock and the arrival of the plan
            /// that adopted or confirmed it last.
            fn tracked(&self) -> Option<(String, f64, f64)> {
                self.car.active.as_ref().map(|a| (a.plan_id.clone(), a.tracker.start_time().unwrap(), a.fresh))
            }

            fn x(&self) -> f64 {
                self.state.unwrap().x
            }
        }

        /// A connected car that got plan `p1` (east from its start, starting at 0.3 s) at 0.1 s
        /// and drives it on schedule until run time `t`, the server confirming it.
        fn driving(t: f64) -> Run {
            let mut r = Run::new(opts());
            r.tick(vec![Event::LinkUp]);
            let req = r.request.clone().unwrap();
            r.until(0.1);
            let p1 = r.plan(answer(&req, "p1", east(0.0, 0.0)));
            r.tick(vec![p1]);
            r.confirming_until(t);
            let (id, t0, _) = r.tracked().unwrap();
            assert!(id == "p1" && (t0 - 0.3).abs() < STAMP_EPS, "{id} from {t0}");
            assert!(r.x() > 0.1 && command(&r.tick(vec![])).1.is_none(), "the car does not drive");
            r
        }

        /// Ticks until the failsafe stops the car: the tick's time and outputs.
        fn until_stop(r: &mut Run) -> (f64, Vec<Output>) {
            for _ in 0..200 {
                let t = r.t();
                let out = r.tick(vec![]);
                if command(&out).1.is_some() {
                    return (t, out);
                }
            }
            panic!("the car never stopped");
        }

        // ---- The progress of a run (the live status line) ----

        #[test]
        fn progress_follows_the_clock_the_speed_the_tally_and_the_status() {
            let r = Run::new(opts());
            let p = r.car.progress();
            assert_eq!((p.t, p.speed, p.plans, p.stops), (0.0, 0.0, 0, 0));
            assert_eq!((p.state, p.reason.as_deref()), (VehicleState::Stopped, Some("waiting for the first plan")));

            // Driving: the latest tick's time, the measured speed, the plans received so far.
            let mut r = driving(1.0);
            let t = r.t() - DT;
            let p = r.car.progress();
            assert!((p.t - t).abs() < 1e-9, "{} at tick {t}", p.t);
            assert_eq!(p.speed, r.measured.unwrap().v);
            assert!(p.speed > 0.1, "{p:?}");
            assert_eq!(p.plans, r.car.tally().plans);
            assert!(p.plans >= 2, "{p:?}");
            assert_eq!((p.stops, p.state, p.reason.as_deref()), (0, VehicleState::Driving, None));

            // The failsafe stop: counted, and the state says why, as the status message does.
            let (_, out) = until_stop(&mut r);
            let p = r.car.progress();
            assert_eq!(p.stops, 1);
            assert_eq!(statuses(&out), vec![(p.state, p.reason.clone())]);
            assert_eq!(p.state, VehicleState::Stopped);
        }

        #[test]
        fn progress_reads_as_one_status_line() {
            let p = Progress { t: 12.43, speed: 0.8249, plans: 23, stops: 0, state: VehicleState::Driving, reason: None };
            assert_eq!(p.to_string(), "  12.4 s  0.82 m/s  plans 23  stops 0  driving");
            let p = Progress { t: 3.0, speed: -0.5, plans: 4, stops: 1, state: VehicleState::Stopped, reason: Some("waiting for a plan".into()) };
            assert_eq!(p.to_string(), "   3.0 s -0.50 m/s  plans 4  stops 1  stopped (waiting for a plan)");
        }

        #[test]
        fn the_speed_cap_holds_every_command_of_a_driven_plan() {
            // The plan cruises at 0.5 m/s and the tracker adds up to 0.5 m/s when behind
            // schedule; with --max-speed 0.3 no command is faster.
            let mut o = opts();
            o.max_speed = Some(0.3);
            let mut r = Run::new(o);
            r.tick(vec![Event::LinkUp]);
            let req = r.request.clone().unwrap();
            r.until(0.1);
            let p1 = r.plan(answer(&req, "p1", east(0.0, 0.0)));
            let mut out = r.tick(vec![p1]);
            out.extend(r.confirming_until(4.0));
            let speeds: Vec<f64> = picked(&out, |o| match o {
                Output::Command { cmd, .. } => Some(cmd.speed),
                _ => None,
            });
            let top = speeds.iter().copied().fold(0.0, f64::max);
            assert!((top - 0.3).abs() < 1e-12, "top speed {top}");
            assert!(speeds.iter().filter(|v| **v == 0.3).count() > 50, "the capped car drives");
            // Uncapped, the same run drives faster than the cap.
            let r = driving(4.0);
            assert!(r.measured.unwrap().v > 0.45, "{:?}", r.measured);
        }

        // ---- What each side does with bad input (the car) ----

        #[test]
        fn a_newest_plan_older_than_the_plan_deadline_stops_the_car_and_the_status_says_why() {
            let mut r = Run::new(opts());
            r.tick(vec![Event::LinkUp]);
            let req = r.request.clone().unwrap();
            r.until(0.1);
            let p1 = r.plan(answer(&req, "p1", east(0.0, 0.0)));
            r.tick(vec![p1]);
            // Nothing more comes: the car drives until 0.5 s after the plan arrived at 0.1 s.
            let (t, out) = until_stop(&mut r);
            assert!(t > 0.6 - 1e-9 && t < 0.62 + 1e-9, "stopped at {t}");
            assert!(r.x() > 0.01, "the car did not drive before");
            let why = "plan older than 500 ms (request 1)";
            assert_stopped(&out, why);
            assert_eq!(statuses(&out), vec![(VehicleState::Stopped, Some(why.into()))]);
            assert!(notes(&out).contains(&Note::Stopped { t, reason: why.into() }));
            assert_eq!(r.car.tally().stops.len(), 1);
            // It stays stopped.
            assert_stopped(&r.tick(vec![]), "waiting for a plan");
        }

        #[test]
        fn a_refused_request_stops_the_car_at_once_and_says_why() {
            let mut r = driving(1.0);
            let req = r.next_request();
            let refused = PlanMsg {
                status: PlanStatus::Refused,
                reason: Some("start outside the bounds".into()),
                ..answer(&req, "r1", vec![])
            };
            let lead = r.car.lead.clone();
            let out = r.tick(vec![r.plan(refused)]);
            assert_stopped(&out, "request refused: start outside the bounds");
            assert!(notes(&out).contains(&Note::RequestRefused { request_id: req.request_id, reason: "start outside the bounds".into() }));
            assert_eq!(r.car.tally().requests_refused, 1);
            assert!(r.car.active.is_none());
            // A refusal is no planning round trip.
            assert_eq!(r.car.lead.lead(PlanLead::Auto), lead.lead(PlanLead::Auto));
            // The next requests plan afresh; a plan moves the car again.
            let req = r.next_request();
            assert!(req.tracked.is_none());
            let p = answer(&req, "p9", east(r.x(), 0.0));
            r.tick(vec![r.plan(p)]);
            assert!(command(&r.until(r.t() + 0.5)).1.is_none());
        }

        #[test]
        fn the_server_saying_the_goal_is_reached_ends_the_requests() {
            let mut o = opts();
            o.goal = rstp_proto::Pose::new(0.05, 0.0, 0.0);
            let mut r = Run::new(o);
            r.tick(vec![Event::LinkUp]);
            let req = r.request.clone().unwrap();
            let standing = vec![TrajPoint { t: 0.0, x: 0.0, y: 0.0, yaw: 0.0, v: 0.0 }, TrajPoint { t: 1.0, x: 0.0, y: 0.0, yaw: 0.0, v: 0.0 }];
            let out = r.tick(vec![r.plan(PlanMsg { goal_reached: true, ..answer(&req, "g1", standing) })]);
            assert!(r.car.at_goal());
            assert!(notes(&out).iter().any(|n| matches!(n, Note::GoalReached { by_server: true, .. })));
            let out = r.until(2.0);
            assert!(requests(&out).is_empty(), "a car at its goal asked again");
            assert_eq!(command(&out).0.speed, 0.0);
            assert_eq!(r.car.progress().state, VehicleState::Goal);
        }

        #[test]
        fn a_car_within_the_goal_criterion_for_the_rest_of_its_trajectory_has_arrived_without_the_creep() {
            // 0.5 m east at 0.5 m/s, then 4 s creeping 4 cm towards the goal at 0.01 m/s.
            let mut pts: Vec<TrajPoint> = (0..=10).map(|i| TrajPoint { t: i as f64 * 0.1, x: i as f64 * 0.05, y: 0.0, yaw: 0.0, v: if i == 10 { 0.01 } else { 0.5 } }).collect();
            pts.extend((1..=40).map(|i| TrajPoint { t: 1.0 + i as f64 * 0.1, x: 0.5 + i as f64 * 0.001, y: 0.0, yaw: 0.0, v: if i == 40 { 0.0 } else { 0.01 } }));
            let mut o = opts();
            o.goal = rstp_proto::Pose::new(0.54, 0.0, 0.0);
            o.plan_lead = PlanLead::Fixed(0.0);
            let mut r = Run::new(o);
            r.tick(vec![Event::LinkUp]);
            let req = r.request.clone().unwrap();
            r.tick(vec![r.plan(answer(&req, "p1", pts))]);
            let mut arrived = None;
            for _ in 0..300 {
                let t = r.t();
                // Each tick's plan deadline kept fresh (a server confirming).
                if let Some(a) = r.car.active.as_mut() {
                    a.fresh = t;
                }
                if notes(&r.tick(vec![])).iter().any(|n| matches!(n, Note::GoalReached { by_server: false, .. })) {
                    arrived = Some(t);
                    break;
                }
            }
            let t = arrived.expect("never arrived");
            assert!(t < 3.0, "arrived at {t} s: it waited for the creep to end");
        }

        #[test]
        fn confirmations_do_not_shorten_the_lead() {
            let r = driving(3.0);
            let lead = r.car.lead.lead(PlanLead::Auto);
            // driving() got p1 0.1 s after its request, then confirmed each request one tick
            // later: 20 ms round trips, none counted (the lead would be 70 ms).
            assert!(r.car.tally().plans_confirmed > 5);
            assert!((lead - (0.1 + 0.05)).abs() < 1e-6, "{lead}");
        }

        #[test]
        fn a_plan_that_says_stop_stops_the_car_and_the_status_gives_its_reason() {
            let mut r = driving(1.0);
            let req = r.next_request();
            let stop = PlanMsg {
                status: PlanStatus::Stop,
                reason: Some("safety filter rejected every batch".into()),
                ..answer(&req, "s1", vec![])
            };
            let stop = r.plan(stop);
            let out = r.tick(vec![stop]);
            let why = "plan says stop: safety filter rejected every batch";
            assert_stopped(&out, why);
            assert_eq!(statuses(&out), vec![(VehicleState::Stopped, Some(why.into()))]);
            assert_eq!(r.car.tally().plans_stop, 1);
            assert!(r.tracked().is_none());
            assert_stopped(&r.until(1.5), why);
        }

        #[test]
        fn a_lost_broker_connection_stops_the_car() {
            let mut r = driving(1.0);
            let out = r.tick(vec![Event::LinkDown("connection reset by peer".into())]);
            assert_stopped(&out, "broker connection lost: connection reset by peer");
            // Nothing is published without the broker (its last will speaks for the car).
            let out = r.until(2.0);
            assert!(statuses(&out).is_empty() && requests(&out).is_empty());
            assert_stopped(&out, "not connected to the broker");
            // Back on the broker, the car needs a fresh plan.
            let out = r.tick(vec![Event::LinkUp]);
            assert_stopped(&out, "waiting for a plan");
            assert_eq!(statuses(&out), vec![(VehicleState::Stopped, Some("waiting for a plan".into()))]);
        }

        #[test]
        fn a_malformed_plan_stops_the_car_and_says_why() {
            for (bytes, why) in [
                (&br#"{"v":1,"vehicle":"car1","plan_id":"x","request_id":7,"status":"ok","trajectory":"#[..], "malformed JSON"),
                (&br#"{"v":2}"#[..], "unknown protocol version 2"),
            ] {
                let mut r = driving(1.0);
                let plan = Event::Plan { plan: wire::decode::<PlanMsg>(bytes), received: r.t(), stamp: r.stamp() };
                let out = r.tick(vec![plan]);
                assert!(matches!(&notes(&out)[..], [Note::MalformedPlan { reason }, ..] if reason.starts_with(why)), "{:?}", notes(&out));
                let reason = format!("malformed plan: {why}");
                assert_stopped(&out, &reason);
                assert!(statuses(&out)[0].1.as_deref().is_some_and(|s| s.starts_with(&reason)));
                assert_eq!(r.car.tally().plans_rejected, 1);
                assert!(r.tracked().is_none());
            }
            // A plan for another vehicle is malformed too.
            let mut r = driving(1.0);
            let req = r.next_request();
            let other = r.plan(PlanMsg { vehicle: "car2".into(), ..answer(&req, "p2", east(r.x(), 0.0)) });
            assert_stopped(&r.tick(vec![other]), "malformed plan: the message names vehicle \"car2\"");
        }

        #[test]
        fn no_fresh_pose_stops_the_car() {
            let mut r = driving(1.0);
            r.state = None;
            let out = r.tick(vec![]);
            assert_stopped(&out, "no fresh pose from the car");
            assert_eq!(statuses(&out), vec![(VehicleState::Stopped, Some("no fresh pose from the car".into()))]);
            // Without a pose there is nothing to publish or to ask from.
            let out = r.until(2.0);
            assert!(requests(&out).is_empty() && !out.iter().any(|o| matches!(o, Output::Pose(_))));
            // The pose returns: the car waits for a fresh plan.
            r.state = Some(State::new(0.5, 0.0, 0.0, 0.0));
            assert_stopped(&r.tick(vec![]), "waiting for a plan");
        }

        #[test]
        fn a_plan_that_arrives_more_than_the_plan_deadline_after_its_start_is_stale_and_ignored() {
            // A waiting car: the answer to its first request (start at 0.3 s) comes at 0.86 s.
            let mut r = Run::new(opts());
            r.tick(vec![Event::LinkUp]);
            let req = r.request.clone().unwrap();
            r.until(0.86);
            let late = r.plan(answer(&req, "p1", east(0.0, 0.0)));
            let out = r.tick(vec![late]);
            let [Note::Stale { plan_id, reason }] = &notes(&out)[..] else { panic!("{:?}", notes(&out)) };
            assert_eq!((plan_id.as_str(), reason.as_str()), ("p1", "stale plan: it started 560 ms ago (its request is 860 ms old)"));
            assert_stopped(&out, "waiting for a plan");
            assert_eq!(r.car.tally().plans_rejected, 1);
            // 0.44 s late it is driven.
            let mut r = Run::new(opts());
            r.tick(vec![Event::LinkUp]);
            let req = r.request.clone().unwrap();
            r.until(0.74);
            let late = r.plan(answer(&req, "p1", east(0.0, 0.0)));
            r.tick(vec![late]);
            assert_eq!(r.tracked().map(|(id, ..)| id).as_deref(), Some("p1"));
            // A driving car goes on with what it had.
            let mut r = driving(1.0);
            let req = r.next_request();
            let stale = PlanMsg { start_stamp: Some(r.stamp() - 0.6), ..answer(&req, "p2", east(r.x(), 0.5)) };
            let stale = r.plan(stale);
            let out = r.tick(vec![stale]);
            assert!(matches!(&notes(&out)[..], [Note::Stale { plan_id, .. }] if plan_id == "p2"));
            assert!(command(&out).1.is_none() && command(&out).0.speed > 0.3);
            assert_eq!(r.tracked().map(|(id, ..)| id).as_deref(), Some("p1"));
        }

        #[test]
        fn a_plan_that_answers_an_older_request_than_one_already_answered_is_ignored() {
            let mut r = Run::new(opts());
            r.tick(vec![Event::LinkUp]);
            let req1 = r.request.clone().unwrap();
            let req2 = r.next_request();
            assert_eq!((req1.request_id, req2.request_id), (1, 2));
            let p2 = r.plan(answer(&req2, "p2", east(0.0, 0.0)));
            r.tick(vec![p2]);
            // The answer to the first request comes late, and would replace the second's.
            let p1 = r.plan(answer(&req1, "p1", east(0.0, 0.5)));
            let out = r.tick(vec![p1]);
            assert_eq!(notes(&out), vec![Note::OlderRequest { request_id: 1 }]);
            assert_eq!(r.tracked().map(|(id, ..)| id).as_deref(), Some("p2"));
            assert_eq!((r.car.tally().plans, r.car.tally().plans_adopted), (2, 1));
        }

        #[test]
        fn a_plan_for_a_request_the_car_never_issued_is_refused_and_locks_nothing_out() {
            let refused = |out: &[Output]| {
                notes(out).into_iter().filter_map(|n| match n {
                    Note::Refused { plan_id, reason } => Some((plan_id.unwrap_or_default(), reason)),
                    _ => None,
                }).collect::<Vec<_>>()
            };
            let mut r = driving(1.0);
            let (_, t0, fresh) = r.tracked().unwrap();
            let req = r.next_request();
            // A rogue, well-formed stop for request 2^53: refused, the car drives on.
            let rogue = PlanMsg { request_id: 1 << 53, status: PlanStatus::Stop, reason: Some("rogue".into()), ..answer(&req, "x1", vec![]) };
            let out = r.tick(vec![r.plan(rogue)]);
            let [(id, why)] = &refused(&out)[..] else { panic!("{:?}", notes(&out)) };
            assert_eq!(id, "x1");
            assert!(why.contains("never issued by this car"), "{why}");
            assert!(command(&out).1.is_none() && command(&out).0.speed > 0.3);
            // A rogue ok plan for a request of another run (the right id, another stamp).
            let replay = PlanMsg { request_stamp: req.stamp - 30.0, start_stamp: None, ..answer(&req, "x2", east(r.x(), 1.0)) };
            let out = r.tick(vec![r.plan(replay)]);
            assert!(refused(&out).iter().any(|(id, why)| id == "x2" && why.contains("is not the stamp")), "{:?}", notes(&out));
            assert_eq!(r.tracked(), Some(("p1".into(), t0, fresh)));
            assert_eq!((r.car.tally().plans_refused, r.car.tally().plans_rejected), (2, 2));
            // The genuine answer to the same request still counts: it confirms the tracked plan.
            let c = r.plan(confirmation(&req));
            r.tick(vec![c]);
            assert!(r.tracked().unwrap().2 > fresh);
            // A plan refused by the I/O (with a plan key: unsigned) changes nothing either.
            let out = r.tick(vec![Event::PlanRefused { reason: "unsigned plan".into() }]);
            assert_eq!(refused(&out), vec![(String::new(), "unsigned plan".to_string())]);
            assert_eq!(r.car.tally().plans_refused, 3);
        }

        #[test]
        fn plans_are_accepted_for_the_cars_last_requests_only() {
            let mut r = Run::new(opts());
            r.tick(vec![Event::LinkUp]);
            let first = r.request.clone().unwrap();
            let mut last = first.clone();
            for _ in 0..REQUEST_WINDOW {
                last = r.next_request();
            }
            assert_eq!(last.request_id, REQUEST_WINDOW as u64 + 1);
            let out = r.tick(vec![r.plan(answer(&first, "old", east(0.0, 0.0)))]);
            assert!(notes(&out).iter().any(|n| matches!(n, Note::Refused { reason, .. } if reason.contains("older than the last 64"))), "{:?}", notes(&out));
            assert!(r.tracked().is_none());
            r.tick(vec![r.plan(answer(&last, "new", east(0.0, 0.0)))]);
            assert_eq!(r.tracked().map(|(id, ..)| id).as_deref(), Some("new"));
        }

        #[test]
        fn after_a_stop_the_next_valid_plan_is_adopted_afresh() {
            let mut r = driving(1.0);
            let confirmed = r.car.tally().plans_confirmed;
            let (_, out) = until_stop(&mut r);
            assert_stopped(&out, "plan older than 500 ms");
            let req = r.next_request();
            assert!(req.tracked.is_none());
            // The same path as the one tracked before the stop (it would have confirmed it): a new
            // plan now, started at its own start (the car stands, it waits for it).
            let p2 = r.plan(answer(&req, "p2", east(0.0, 0.0)));
            let arrival = r.t();
            let out = r.tick(vec![p2]);
            assert!(notes(&out).iter().any(|n| matches!(n, Note::Adopted { plan_id, .. } if plan_id == "p2")));
            let (id, t0, _) = r.tracked().unwrap();
            assert_eq!(id, "p2");
            assert!((t0 - (req.start_stamp.unwrap() - EPOCH)).abs() < STAMP_EPS && t0 > arrival);
            assert_eq!((r.car.tally().plans_adopted, r.car.tally().plans_confirmed), (2, confirmed));
        }

        #[test]
        fn a_plan_within_a_quarter_metre_of_the_tracked_one_over_its_first_two_metres_confirms_it_one_that_leaves_it_replaces_it() {
            let mut r = driving(1.0);
            let (_, t0, _) = r.tracked().unwrap();
            let confirmed = r.car.tally().plans_confirmed;
            // 0.2 m aside: the tracked trajectory goes on, on its schedule; its age restarts.
            let req = r.next_request();
            let aside = r.plan(answer(&req, "p2", east(r.x(), 0.2)));
            let arrival = r.t();
            let out = r.tick(vec![aside]);
            assert!(!notes(&out).iter().any(|n| matches!(n, Note::Adopted { .. })));
            assert_eq!(r.tracked(), Some(("p1".into(), t0, arrival)));
            // On the path for its first 2 m, then 1 m aside: it confirms too.
            let req = r.next_request();
            let mut veers = east(r.x(), 0.0);
            for p in veers.iter_mut().filter(|p| p.x > r.x() + 2.2) {
                p.y = 1.0;
            }
            let veers = r.plan(answer(&req, "p3", veers));
            r.tick(vec![veers]);
            assert_eq!(r.tracked().map(|(id, t, _)| (id, t)), Some(("p1".into(), t0)));
            // 0.3 m aside: it replaces the tracked trajectory.
            let req = r.next_request();
            let leaves = r.plan(answer(&req, "p4", east(r.x(), 0.3)));
            let arrival = r.t();
            r.tick(vec![leaves]);
            assert_eq!(r.tracked(), Some(("p4".into(), arrival, arrival)));
            assert_eq!((r.car.tally().plans_adopted, r.car.tally().plans_confirmed), (2, confirmed));
        }

        #[test]
        fn a_plan_that_confirms_the_tracked_trajectory_resets_its_age_and_changes_nothing_else() {
            let mut r = driving(1.0);
            let (_, t0, _) = r.tracked().unwrap();
            let confirmed = r.car.tally().plans_confirmed;
            let req = r.next_request();
            // Whatever trajectory comes with it, the car keeps its own and its schedule.
            let c = PlanMsg { confirms: Some("p1".into()), ..answer(&req, "c", east(5.0, 3.0)) };
            let arrival = r.t();
            let c = r.plan(c);
            let out = r.tick(vec![c]);
            assert!(notes(&out).is_empty() && command(&out).1.is_none());
            assert_eq!(r.tracked(), Some(("p1".into(), t0, arrival)));
            assert!(r.car.active.as_ref().unwrap().tracker.trajectory().points[0].x == 0.0);
            assert_eq!(r.car.tally().plans_confirmed, confirmed + 1);
            // The deadline counts from it.
            let (t, out) = until_stop(&mut r);
            assert!(t - arrival > 0.5 && t - arrival < 0.5 + DT + 1e-9, "stopped {} s after", t - arrival);
            assert_stopped(&out, &format!("plan older than 500 ms (request {})", req.request_id));
        }

        #[test]
        fn a_plan_that_confirms_a_trajectory_the_car_no_longer_drives_is_ignored() {
            let mut r = driving(1.0);
            let (_, t0, fresh) = r.tracked().unwrap();
            let req = r.next_request();
            let c = r.plan(PlanMsg { confirms: Some("p0".into()), ..answer(&req, "c", east(0.0, 0.0)) });
            let out = r.tick(vec![c]);
            assert_eq!(notes(&out), vec![Note::ConfirmsAnother { plan_id: "c".into(), confirms: "p0".into() }]);
            assert_eq!(r.tracked(), Some(("p1".into(), t0, fresh)));
            let (t, _) = until_stop(&mut r);
            assert!(t - fresh > 0.5 && t - fresh < 0.5 + DT + 1e-9);
            // Nor does a confirmation move a stopped car.
            let req = r.next_request();
            let c = r.plan(PlanMsg { confirms: Some("p1".into()), ..answer(&req, "c2", east(0.0, 0.0)) });
            assert_stopped(&r.tick(vec![c]), "waiting for a plan");
        }

        #[test]
        fn a_plan_that_replaces_the_tracked_trajectory_is_adopted_whatever_its_shape() {
            let mut r = driving(1.0);
            let req = r.next_request();
            // On the tracked path (it would confirm it), but the server found the tracked one unsafe.
            let p2 = PlanMsg { replaces: Some("p1".into()), reason: Some("a box comes".into()), ..answer(&req, "p2", east(r.x(), 0.0)) };
            let arrival = r.t();
            let p2 = r.plan(p2);
            let out = r.tick(vec![p2]);
            let n = notes(&out);
            assert_eq!(n[0], Note::Replaced { plan_id: "p2".into(), reason: "a box comes".into() });
            assert!(matches!(&n[1], Note::Adopted { plan_id, .. } if plan_id == "p2"));
            assert_eq!(r.tracked(), Some(("p2".into(), arrival, arrival)));
        }

        // ---- Confirmation (the car's side) ----

        #[test]
        fn a_car_on_its_trajectorys_schedule_offers_the_rest_of_it_from_the_requests_start_and_one_off_it_does_not() {
            let mut r = driving(1.0);
            let req = r.next_request();
            let tracked = req.tracked.clone().unwrap();
            assert_eq!(tracked.plan_id, "p1");
            // t = 0 at the request's start: where p1 (started at 0.3 s) is then.
            let (_, t0, _) = r.tracked().unwrap();
            let tau = req.start_stamp.unwrap() - EPOCH - t0;
            let first = Trajectory::new(east(0.0, 0.0)).sample(tau).unwrap();
            assert_eq!(tracked.trajectory[0].t, 0.0);
            assert!((tracked.trajectory[0].x - first.x).abs() < 1e-5, "{:?} vs {first:?}", tracked.trajectory[0]);
            assert!(tracked.trajectory.windows(2).all(|w| w[1].t > w[0].t));
            assert!((tracked.trajectory.last().unwrap().t - (10.0 - tau)).abs() < 1e-5);
            assert_eq!(r.car.tally().requests_tracked, r.car.tally().requests - 1, "all but the first request offer it");
            let c = r.plan(confirmation(&req));
            r.tick(vec![c]);
            // 0.3 m off the path at the last control tick: nothing to offer.
            r.state.as_mut().unwrap().y = 0.3;
            let req = r.next_request();
            assert!(req.tracked.is_none());
            // Back on the path, on schedule: offered again.
            r.state.as_mut().unwrap().y = 0.0;
            assert!(r.next_request().tracked.is_some());
        }

        #[test]
        fn after_a_stop_answer_the_car_offers_nothing_and_its_next_requests_plan_afresh() {
            let mut r = driving(1.0);
            let req = r.next_request();
            assert!(req.tracked.is_some());
            let stop = r.plan(PlanMsg { status: PlanStatus::Stop, reason: Some("a box within 1 s".into()), ..answer(&req, "s", vec![]) });
            r.tick(vec![stop]);
            let req = r.next_request();
            assert!(req.tracked.is_none());
            let m = r.measured.unwrap();
            assert_eq!((m.v, m.y), (0.0, 0.0));
            assert_eq!(req.pose, WirePose { x: m.x, y: 0.0, yaw: 0.0, speed: 0.0 });
        }

        // ---- Latency compensation ----

        #[test]
        fn the_lead_is_300_ms_before_the_first_plan_then_the_90_percent_quantile_of_the_last_20_round_trips_plus_50_ms_at_most_2_s() {
            let lead = |req: &PlanRequest| req.start_stamp.unwrap() - req.stamp;
            let mut r = Run::new(opts());
            r.tick(vec![Event::LinkUp]);
            let req = r.request.clone().unwrap();
            assert!((lead(&req) - 0.3).abs() < STAMP_EPS);
            // Round trips (the request's stamp to the plan's arrival on the car's clock) of
            // 0.1 ... 1.0 s, whatever becomes of the plans (these are stale from 0.8 s on).
            let plans: Vec<Event> = (1..=10)
                .map(|i| Event::Plan { plan: Ok(answer(&req, &format!("p{i}"), east(0.0, 0.0))), received: r.t(), stamp: req.stamp + 0.1 * i as f64 })
                .collect();
            r.tick(plans);
            assert!((lead(&r.next_request()) - (0.9 + 0.05)).abs() < STAMP_EPS);
            assert!((r.car.tally().plan_lead_ms - 950.0).abs() < 1e-3);
            // Twenty slow ones: at most 2 s.
            let req = r.request.clone().unwrap();
            let plans: Vec<Event> = (1..=20)
                .map(|i| Event::Plan { plan: Ok(answer(&req, &format!("q{i}"), east(0.0, 0.0))), received: r.t(), stamp: req.stamp + 30.0 })
                .collect();
            r.tick(plans);
            assert!((lead(&r.next_request()) - 2.0).abs() < STAMP_EPS);
            // Twenty fast ones: the slow ones are forgotten.
            let req = r.request.clone().unwrap();
            let plans: Vec<Event> = (1..=20)
                .map(|i| Event::Plan { plan: Ok(answer(&req, &format!("f{i}"), east(0.0, 0.0))), received: r.t(), stamp: req.stamp + 0.04 })
                .collect();
            r.tick(plans);
            assert!((lead(&r.next_request()) - 0.09).abs() < STAMP_EPS);
        }

        #[test]
        fn a_plan_lead_of_0_turns_the_compensation_off() {
            let mut o = opts();
            o.plan_lead = PlanLead::Fixed(0.0);
            let mut r = Run::new(o);
            r.tick(vec![Event::LinkUp]);
            let req = r.request.clone().unwrap();
            assert_eq!(req.start_stamp, None);
            // The plan starts at the pose's stamp: on arrival it is late, and driven from there.
            r.until(0.1);
            let p = r.plan(answer(&req, "p1", east(0.0, 0.0)));
            let arrival = r.t();
            let out = r.tick(vec![p]);
            assert!(notes(&out).iter().any(|n| matches!(n, Note::Adopted { starts_in, .. } if *starts_in == 0.0)));
            assert_eq!(r.tracked().map(|(_, t0, _)| t0), Some(arrival));
            // A fixed lead is the lead.
            let mut o = opts();
            o.plan_lead = PlanLead::Fixed(0.25);
            let mut r = Run::new(o);
            r.tick(vec![Event::LinkUp]);
            let req = r.request.clone().unwrap();
            assert!((req.start_stamp.unwrap() - req.stamp - 0.25).abs() < STAMP_EPS);
        }

        #[test]
        fn requests_start_from_the_measured_pose_and_ask_for_the_goal() {
            let mut r = Run::new(opts());
            r.state = Some(State::new(1.0, 2.0, 0.3, 0.0));
            r.tick(vec![Event::LinkUp]);
            let req = r.request.clone().unwrap();
            assert_eq!(req.pose, WirePose { x: 1.0, y: 2.0, yaw: 0.3, speed: 0.0 });
            assert_eq!(req.goal, Some(WirePose { x: 20.0, y: 0.0, yaw: 0.0, speed: 0.0 }));
            assert_eq!((req.vehicle.as_str(), req.scene.as_str(), req.request_id), ("car1", "SS", 1));
            assert!((req.stamp - EPOCH).abs() < STAMP_EPS);
            // Later requests ask from where the car then is.
            let mut r = driving(1.0);
            let x = r.x();
            let req = r.next_request();
            let m = r.measured.unwrap();
            assert!(req.pose.x > x && req.pose == WirePose { x: m.x, y: m.y, yaw: m.yaw, speed: m.v } && m.v > 0.3);
        }

        #[test]
        fn a_standing_car_waits_for_the_plans_start_and_then_drives_it_on_schedule() {
            let mut r = Run::new(opts());
            r.tick(vec![Event::LinkUp]);
            let req = r.request.clone().unwrap();
            r.until(0.1);
            let p1 = r.plan(answer(&req, "p1", east(0.0, 0.0)));
            let out = r.tick(vec![p1]);
            let Some(Note::Adopted { starts_in, .. }) = notes(&out).into_iter().find(|n| matches!(n, Note::Adopted { .. })) else { panic!() };
            assert!((starts_in - 0.2).abs() < STAMP_EPS);
            // It stands, driving (not a failsafe stop), until the start at 0.3 s ...
            let mut out = out;
            out.extend(r.until(0.3));
            for o in &out {
                if let Output::Command { cmd, stop } = o {
                    assert!(cmd.speed == 0.0 && stop.is_none() || stop.as_deref() == Some("waiting for a plan"), "{o:?}");
                }
            }
            assert!(statuses(&out).contains(&(VehicleState::Driving, None)));
            assert_eq!(r.x(), 0.0);
            // ... then drives it on its schedule: 0.3 s after the start the plan is at 2.25 cm.
            r.until(0.6);
            assert!((r.x() - 0.25 * 0.3 * 0.3).abs() < 0.02, "at {} m", r.x());
        }

        #[test]
        fn a_late_plan_and_a_new_plan_for_a_driving_car_are_driven_from_their_arrival() {
            // The answer to the first request (start at 0.3 s) comes at 0.5 s: the car does not
            // catch up on the 0.2 s, it drives the plan from its start at the plan's speeds.
            let mut r = Run::new(opts());
            r.tick(vec![Event::LinkUp]);
            let req = r.request.clone().unwrap();
            r.until(0.5);
            let p1 = r.plan(answer(&req, "p1", east(0.0, 0.0)));
            let arrival = r.t();
            let out = r.tick(vec![p1]);
            assert!(notes(&out).iter().any(|n| matches!(n, Note::Adopted { starts_in, .. } if *starts_in == 0.0)));
            assert_eq!(r.tracked().map(|(_, t0, _)| t0), Some(arrival));
            // A car driving a started trajectory is past the new plan's first pose: a plan that
            // replaces it, though it starts later, starts at its arrival.
            let mut r = driving(1.0);
            let req = r.next_request();
            let arrival = r.t();
            assert!(req.start_stamp.unwrap() - EPOCH > arrival + 0.01);
            let p2 = r.plan(answer(&req, "p2", east(r.x(), 0.5)));
            let out = r.tick(vec![p2]);
            assert!(notes(&out).iter().any(|n| matches!(n, Note::Adopted { plan_id, starts_in, .. } if plan_id == "p2" && *starts_in == 0.0)));
            assert_eq!(r.tracked().map(|(_, t0, _)| t0), Some(arrival));
        }

        #[test]
        fn a_new_plan_that_starts_against_the_cars_motion_is_ignored_and_the_car_goes_on_with_what_it_had() {
            let mut r = driving(1.5);
            assert!(r.state.unwrap().v > 0.3);
            let (_, t0, fresh) = r.tracked().unwrap();
            let req = r.next_request();
            let back = r.plan(answer(&req, "p2", reverse_first(r.x(), 0.4)));
            let out = r.tick(vec![back]);
            let [Note::AgainstMotion { plan_id, reason }] = &notes(&out)[..] else { panic!("{:?}", notes(&out)) };
            assert_eq!(plan_id, "p2");
            assert!(reason.starts_with("the plan starts in reverse while the car rolls forward at 0."), "{reason}");
            assert_eq!((r.car.tally().plans_rejected, r.car.tally().plans_against_motion), (1, 1));
            // It drives on with p1, until p1's deadline.
            assert!(command(&out).1.is_none() && command(&out).0.speed > 0.3);
            assert_eq!(r.tracked(), Some(("p1".into(), t0, fresh)));
            let (t, _) = until_stop(&mut r);
            assert!(t - fresh > 0.5 && t - fresh < 0.5 + DT + 1e-9);
            // A standing car takes the same plan.
            let req = r.next_request();
            let back = r.plan(answer(&req, "p3", reverse_first(r.x(), 0.4)));
            r.tick(vec![back]);
            assert_eq!(r.tracked().map(|(id, ..)| id).as_deref(), Some("p3"));
        }

        // ---- The obstacles and status topics (the car's side) ----

        #[test]
        fn requests_carry_the_newest_obstacle_observations_at_most_a_second_old() {
            let obs = |n: usize, stamp: f64| {
                Event::Obstacles(ObstaclesMsg {
                    v: wire::VERSION,
                    vehicle: "car1".into(),
                    seq: 1,
                    stamp,
                    obstacles: (0..n)
                        .map(|i| ObstacleObs { id: i as u32, x: 3.0, y: i as f64, vx: -0.4, vy: 0.0, yaw: None, length: 0.6, width: 0.4, stamp, moves_until: None })
                        .collect(),
                })
            };
            let mut r = Run::new(opts());
            r.tick(vec![Event::LinkUp, obs(1, EPOCH)]);
            assert_eq!(r.request.as_ref().unwrap().obstacles.len(), 1);
            r.until(0.1);
            r.tick(vec![obs(2, EPOCH + 0.1)]);
            assert_eq!(r.next_request().obstacles.len(), 2);
            r.until(1.0);
            let req = r.next_request();
            assert!((req.stamp - EPOCH - 1.0).abs() < STAMP_EPS && req.obstacles.len() == 2);
            let req = r.next_request();
            assert!((req.stamp - EPOCH - 1.2).abs() < STAMP_EPS && req.obstacles.is_empty());
            // A simulated world's boxes are its own: published, and in the requests.
            let world = vec![ObstacleObs { id: 7, x: 3.0, y: 0.0, vx: -0.4, vy: 0.0, yaw: None, length: 0.6, width: 0.4, stamp: EPOCH, moves_until: Some(EPOCH + 3.0) }];
            let mut car = Decisions::new(&opts(), Vehicle::f1tenth());
            car.handle(Event::LinkUp);
            car.handle(obs(2, EPOCH));
            car.handle(Event::Clock { t: 0.0 });
            car.handle(Event::Pose { state: Some(State::new(0.0, 0.0, 0.0, 0.0)), steer: HELD });
            let out = car.handle(Event::Publish { stamp: EPOCH, world: Some(world.clone()) });
            assert!(out.iter().any(|o| matches!(o, Output::Obstacles(m) if m.obstacles == world)));
            assert_eq!(requests(&out)[0].obstacles, world);
        }

        #[test]
        fn the_status_is_published_on_every_change_of_state_and_once_a_second() {
            let mut r = Run::new(opts());
            // Not connected: no status.
            assert!(statuses(&r.tick(vec![])).is_empty());
            let waiting = (VehicleState::Stopped, Some("waiting for a plan".into()));
            assert_eq!(statuses(&r.tick(vec![Event::LinkUp])), vec![waiting]);
            let req = r.next_request();
            let p1 = r.plan(answer(&req, "p1", east(0.0, 0.0)));
            assert_eq!(statuses(&r.tick(vec![p1])), vec![(VehicleState::Driving, None)]);
            let out = r.confirming_until(2.05);
            // Once a second: at 1 s and 2 s.
            assert_eq!(statuses(&out), vec![(VehicleState::Driving, None); 2]);
        }
    }
}
