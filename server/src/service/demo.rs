//! `rstp-server demo --scene FILE`: the main job, the whole deployment in one process.
//!
//! It picks a free port on 127.0.0.1, starts the embedded MQTT broker there
//! ([`crate::service::serve::broker`], rumqttd), the planning service ([`crate::service::serve::serve`], on its own
//! thread and tokio runtime) and the onboard side with the simulated car
//! ([`rstp_onboard::run::run_vehicle`], 50 Hz pure pursuit, localisation noise, the scene's
//! moving boxes published as obstacle observations). Everything talks through the broker, exactly
//! as the separate `serve` and `run` binaries do. The run ends at the goal, at a collision or at
//! the timeout; the summary comes from the car's report and an SVG of the executed run is
//! written.
//!
//! On a terminal the run shows a live status line on stderr (`DemoOptions::status_line`, set by
//! `rstp-server demo`): the run time, the car's speed, the plans received, the stops so far and
//! the car's state, from the car's [`rstp_onboard::run::Progress`], a few times a second; it is
//! cleared before the summary. Without a terminal (a redirected log) there is no status line.
//!
//! The planner is `rstp` by default (models from `models/`); missing models are an error that
//! says how to make them — the demo never silently switches planner.

use crate::service::serve::{self, broker, BrokerOptions, PlannerChoice, ServeOptions};
use rstp_onboard::run::{run_vehicle, Backend, Progress, RunOptions, RunReport};
use rstp_onboard::track::{write_svg, ErrorStats, Outcome, TrackReport};
use rstp_onboard::{NoiseConfig, SimConfig};
use rstp_proto::wire::BrokerUrl;
use rstp_proto::Scene;
use serde::Serialize;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// Settings of a demo run.
#[derive(Debug, Clone)]
pub struct DemoOptions {
    /// Localization noise of the simulated car (m and rad, standard deviation).
    pub noise: f64,
    pub seed: u64,
    /// Where to write the SVG of the run (None: no picture).
    pub svg: Option<PathBuf>,
    pub planner: PlannerChoice,
    /// End the run after this long (s).
    pub timeout_s: f64,
    /// The car stops when its newest plan is older than this (ms).
    pub plan_deadline_ms: f64,
    /// Plan requests per second (the car) and at most plans per second (the server).
    pub replan_hz: f64,
    /// The server drops requests older than this (ms).
    pub deadline_ms: f64,
    /// The server's planning budget per request, from its stamp (ms; `serve --budget-ms`).
    pub budget_ms: f64,
    /// How far ahead of its pose the car starts each requested plan (`onboard::plan_lead`).
    pub plan_lead: rstp_onboard::plan_lead::PlanLead,
    /// The service confirms the car's tracked trajectory while it stays safe (`crate::service::confirm`).
    pub confirm: bool,
    /// The service's planning pipeline (`plan`'s pipeline flags).
    pub pipeline: crate::pipeline::plan::PlanSettings,
    /// Show the live status line on stderr while the car runs (only when stderr is a
    /// terminal). Default false; `rstp-server demo` turns it on.
    pub status_line: bool,
    /// The key both sides share (`--plan-key`): the service signs its plans, the car drives
    /// only plans that carry its valid MAC. None: unsigned.
    pub plan_key: Option<rstp_proto::auth::PlanKey>,
    /// Where both sides record the run (`--record`, `--foxglove`; [`crate::record`]): the
    /// service its requests, the car its poses, commands and status. None: not recorded.
    pub recorder: Option<rstp_proto::record::Recorder>,
}

impl DemoOptions {
    pub fn new(planner: PlannerChoice) -> Self {
        Self {
            noise: 0.01,
            seed: 0,
            svg: None,
            planner,
            timeout_s: 90.0,
            plan_deadline_ms: 500.0,
            replan_hz: 5.0,
            deadline_ms: 300.0,
            budget_ms: serve::DEFAULT_BUDGET_MS,
            plan_lead: rstp_onboard::plan_lead::PlanLead::Auto,
            confirm: true,
            pipeline: crate::pipeline::plan::PlanSettings::default(),
            status_line: false,
            plan_key: None,
            recorder: None,
        }
    }
}

/// Planning-time statistics (ms).
#[derive(Debug, Clone, Serialize)]
pub struct PlanningMs {
    pub median: f64,
    pub p99: f64,
}

/// The demo's summary (the `--json` object; `reached_goal`, `collisions`, `min_clearance_m`,
/// `plans`, `planning_ms` {median, p99} and `stops` are the stable keys).
#[derive(Debug, Clone, Serialize)]
pub struct DemoSummary {
    pub scene: String,
    pub planner: String,
    pub reached_goal: bool,
    pub collisions: usize,
    pub min_clearance_m: f64,
    /// Plans the car received (ok and stop).
    pub plans: usize,
    pub planning_ms: PlanningMs,
    /// Failsafe stops of the car.
    pub stops: usize,
    pub stop_reasons: Vec<String>,
    pub plans_stop: usize,
    pub plans_adopted: usize,
    /// Plans that confirmed the car's tracked trajectory (in `plans`; `planning_ms` leaves
    /// them out).
    pub plans_confirmed: usize,
    /// Plans the car ignored (stale, or starting against its motion; malformed ones stop it).
    pub plans_rejected: usize,
    /// Of those, plans that would have started against the car's motion.
    pub plans_against_motion: usize,
    /// Of those, plans refused unread (answering no request of the car, or, with a plan key,
    /// unsigned or wrongly signed).
    pub plans_refused: usize,
    pub requests: usize,
    pub duration_s: f64,
    /// Control-loop lateness p99 (ms).
    pub control_jitter_p99_ms: f64,
    pub broker: String,
    pub svg: Option<String>,
    /// Why the run did not reach the goal, if it did not.
    pub failure: Option<String>,
    /// Why the run ended (`goal`, `collision`, `timeout`, `stopped`).
    pub ended: rstp_onboard::run::RunEnd,
    /// The exit code of `rstp-server demo` for this run (as `rstp-onboard run`'s:
    /// `rstp_onboard::run::Outcome`).
    pub exit_code: u8,
}

#[derive(Debug, thiserror::Error)]
pub enum DemoError {
    #[error("scene {0} has no [start] pose; add one to run the demo")]
    NoStart(String),
    #[error("planner: {0}")]
    Planner(String),
    #[error(transparent)]
    Broker(#[from] broker::BrokerError),
    #[error("planning service: {0}")]
    Serve(#[from] serve::ServeError),
    #[error("onboard: {0}")]
    Onboard(#[from] rstp_onboard::run::RunError),
    #[error("picture: {0}")]
    Picture(String),
}

pub use rstp_proto::stats::percentile;

/// Run the demo on a scene.
pub fn run_demo(scene: &Scene, opts: &DemoOptions) -> Result<DemoSummary, DemoError> {
    let start = scene.start.ok_or_else(|| DemoError::NoStart(scene.name.clone()))?;
    serve::check_planner(&opts.planner)?;
    let port = broker::free_port()?;
    let addr = broker::start(port)?;
    let url = BrokerUrl { host: addr.ip().to_string(), port: addr.port(), tls: false };
    tracing::info!(broker = %url, "embedded broker listening");

    // The planning service, on its own thread and runtime.
    let mut sopts = ServeOptions::new(BrokerOptions::new(url.clone(), serve::unique_client_id("rstp-demo-server")), scene.clone(), opts.planner.clone());
    sopts.replan_hz = opts.replan_hz;
    sopts.deadline_ms = opts.deadline_ms;
    sopts.budget_ms = opts.budget_ms;
    sopts.confirm = opts.confirm;
    sopts.pipeline = opts.pipeline.clone();
    sopts.plan_key = opts.plan_key.clone();
    sopts.recorder = opts.recorder.clone();
    let stop_car = Arc::new(AtomicBool::new(false));
    let serve_error: Arc<Mutex<Option<serve::ServeError>>> = Arc::default();
    let (shutdown_tx, shutdown_rx) = tokio::sync::oneshot::channel::<()>();
    let server = {
        let stop_car = stop_car.clone();
        let serve_error = serve_error.clone();
        std::thread::Builder::new()
            .name("serve".into())
            .spawn(move || {
                let result = tokio::runtime::Builder::new_multi_thread()
                    .worker_threads(1)
                    .enable_all()
                    .build()
                    .map_err(|e| serve::ServeError::Client(format!("tokio runtime: {e}")))
                    .and_then(|rt| {
                        rt.block_on(serve::serve(sopts, async {
                            let _ = shutdown_rx.await;
                        }))
                    });
                if let Err(e) = result {
                    // The car cannot be served: end its run at once.
                    *serve_error.lock().unwrap_or_else(|p| p.into_inner()) = Some(e);
                    stop_car.store(true, Ordering::Relaxed);
                }
            })
            .map_err(|e| DemoError::Serve(serve::ServeError::Client(e.to_string())))?
    };

    // The car.
    let mut ropts = RunOptions::new(url.clone(), "demo", &scene.name, scene.goal);
    ropts.plan_deadline_s = opts.plan_deadline_ms / 1e3;
    ropts.plan_lead = opts.plan_lead;
    ropts.replan_hz = opts.replan_hz;
    ropts.timeout_s = Some(opts.timeout_s);
    ropts.plan_key = opts.plan_key.clone();
    ropts.recorder = opts.recorder.clone();
    let sim = SimConfig { noise: NoiseConfig { sigma_xy: opts.noise, sigma_yaw: opts.noise }, seed: opts.seed, ..SimConfig::default() };
    let backend = Backend::sim(scene, start, sim)?;
    let status = opts.status_line.then(|| {
        let progress = Arc::new(Mutex::new(Progress::default()));
        ropts.progress = Some(progress.clone());
        StatusLine::start(progress)
    });
    let report = run_vehicle(&ropts, backend, stop_car);
    drop(status); // cleared before anything else is printed
    let _ = shutdown_tx.send(());
    let _ = server.join();
    if let Some(e) = serve_error.lock().unwrap_or_else(|p| p.into_inner()).take() {
        return Err(DemoError::Serve(e));
    }
    let report = report?;
    let svg = match &opts.svg {
        Some(p) => {
            picture(scene, &report, p)?;
            Some(p.display().to_string())
        }
        None => None,
    };
    Ok(summary(scene, opts, &report, url.to_string(), svg))
}

/// How often the status line is redrawn.
const STATUS_EVERY: Duration = Duration::from_millis(200);

/// The live status line: an indicatif spinner on stderr whose message is the car's
/// [`Progress`], redrawn by a thread of its own every [`STATUS_EVERY`] until it is dropped,
/// which clears it. Nothing at all (no thread, no escape codes) when stderr is not a terminal.
struct StatusLine {
    done: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl StatusLine {
    fn start(progress: Arc<Mutex<Progress>>) -> Self {
        let done = Arc::new(AtomicBool::new(false));
        let bar = indicatif::ProgressBar::new_spinner();
        let thread = if bar.is_hidden() {
            None
        } else {
            bar.set_style(indicatif::ProgressStyle::with_template("{spinner} {wide_msg}").unwrap_or_else(|_| indicatif::ProgressStyle::default_spinner()));
            let done = done.clone();
            // Log lines clear the status line and redraw it after them.
            let shown = bar.clone();
            rstp_proto::logging::set_suspend(Some(Arc::new(move |write: &mut dyn FnMut()| shown.suspend(&mut *write))));
            std::thread::Builder::new()
                .name("status-line".into())
                .spawn(move || {
                    while !done.load(Ordering::Relaxed) {
                        let line = progress.lock().unwrap_or_else(|p| p.into_inner()).to_string();
                        bar.set_message(line);
                        bar.tick();
                        std::thread::park_timeout(STATUS_EVERY);
                    }
                    bar.finish_and_clear();
                })
                .ok() // no thread: no status line, the demo runs all the same
        };
        Self { done, thread }
    }
}

impl Drop for StatusLine {
    fn drop(&mut self) {
        rstp_proto::logging::set_suspend(None);
        self.done.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            t.thread().unpark();
            let _ = t.join();
        }
    }
}

fn summary(scene: &Scene, opts: &DemoOptions, r: &RunReport, broker: String, svg: Option<String>) -> DemoSummary {
    let failure = if let Some(c) = r.collision {
        Some(format!("collision at t = {:.2} s at ({:.2}, {:.2})", c[0], c[1], c[2]))
    } else if !r.reached_goal {
        Some(match r.decisions.stops.last() {
            Some(s) => format!("goal not reached within {:.0} s; last stop: {}", opts.timeout_s, s.reason),
            None => format!("goal not reached within {:.0} s", opts.timeout_s),
        })
    } else {
        None
    };
    DemoSummary {
        scene: scene.name.clone(),
        planner: opts.planner.name(),
        reached_goal: r.reached_goal,
        collisions: usize::from(r.collision.is_some()),
        min_clearance_m: r.min_clearance_m,
        plans: r.decisions.plans,
        planning_ms: PlanningMs { median: percentile(&r.decisions.planning_ms, 50.0), p99: percentile(&r.decisions.planning_ms, 99.0) },
        stops: r.decisions.stops.len(),
        stop_reasons: r.decisions.stops.iter().map(|s| format!("{:.2} s: {}", s.t, s.reason)).collect(),
        plans_stop: r.decisions.plans_stop,
        plans_adopted: r.decisions.plans_adopted,
        plans_confirmed: r.decisions.plans_confirmed,
        plans_rejected: r.decisions.plans_rejected,
        plans_against_motion: r.decisions.plans_against_motion,
        plans_refused: r.decisions.plans_refused,
        requests: r.decisions.requests,
        duration_s: r.duration_s,
        control_jitter_p99_ms: r.jitter.p99_ms,
        broker,
        svg,
        failure,
        ended: r.ended,
        exit_code: r.exit_code,
    }
}

/// The SVG of the executed run: the first adopted plan, the executed path, the moving boxes.
fn picture(scene: &Scene, r: &RunReport, path: &std::path::Path) -> Result<(), DemoError> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| DemoError::Picture(format!("{}: {e}", dir.display())))?;
    }
    let executed = r.executed.clone();
    let plan = r.decisions.first_plan.clone().unwrap_or_else(|| executed.clone());
    let duration = executed.points.last().map_or(0.0, |p| p.t);
    let goal = scene.goal;
    // Where the car stood before it moved (the run's first executed pose).
    let start_clearance_m = match executed.points.first() {
        Some(p) => {
            let world = scene.static_world().map_err(|e| DemoError::Picture(e.to_string()))?;
            let cap = SimConfig::default().clearance_cap;
            rstp_proto::geometry::Obstacles::new(&world, &scene.obstacles).clearance(&scene.vehicle, &rstp_proto::Pose::new(p.x, p.y, p.yaw), p.t, cap)
        }
        None => r.min_clearance_m,
    };
    let track = TrackReport {
        reached_goal: r.reached_goal,
        collision: r.collision.map(|c| rstp_onboard::track::CollisionReport { t: c[0], x: c[1], y: c[2] }),
        min_clearance_m: r.min_clearance_m,
        start_clearance_m,
        tracking_error_m: ErrorStats::default(),
        duration_s: duration,
        outcome: if r.collision.is_some() { Outcome::Collision } else if r.reached_goal { Outcome::Finished } else { Outcome::Timeout },
        final_pose: r.final_pose,
        final_speed_mps: executed.points.last().map_or(0.0, |p| p.v),
        goal_distance_m: r.final_pose.distance(&goal),
        goal_yaw_error_deg: rstp_proto::pose::wrap_angle(r.final_pose.yaw - goal.yaw).abs().to_degrees(),
        end_distance_m: 0.0,
        trajectory_duration_s: plan.duration(),
        noise: NoiseConfig::OFF,
        seed: 0,
        executed,
    };
    if track.executed.len() < 2 {
        return Err(DemoError::Picture("the car did not move; nothing to draw".into()));
    }
    write_svg(scene, &plan, &track, path).map_err(|e| DemoError::Picture(e.to_string()))
}

/// Arguments of `rstp-server demo`.
#[derive(Debug, Clone, clap::Args)]
pub struct DemoArgs {
    #[arg(long, default_value = "scenes/ss.toml")]
    pub scene: PathBuf,
    /// A track folder made by `rstp-server track new`: its scene and models (instead of --scene
    /// and --models).
    #[arg(long, conflicts_with_all = ["scene", "models"])]
    pub track: Option<PathBuf>,
    /// Localization noise of the simulated car (standard deviation, m and rad).
    #[arg(long, default_value_t = 0.01)]
    pub noise: f64,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// SVG of the executed run (default out/demo_<scene>.svg).
    #[arg(long)]
    pub svg: Option<PathBuf>,
    /// Print the summary as one JSON object.
    #[arg(long)]
    pub json: bool,
    /// The planner: rstp (the paper's, bundles from --models) or any other of `eval --planner`
    /// (the classical ones plan on the static map and do not see the moving boxes).
    #[arg(long, value_enum, default_value_t = crate::eval::PlannerName::Rstp)]
    pub planner: crate::eval::PlannerName,
    #[arg(long, default_value = crate::pipeline::plan::DEFAULT_MODELS_DIR)]
    pub models: PathBuf,
    /// End the run after this many seconds.
    #[arg(long, default_value_t = 90.0)]
    pub timeout: f64,
    /// The car stops when its newest plan is older than this (ms); a slower machine needs more.
    #[arg(long, default_value_t = 500.0)]
    pub plan_deadline_ms: f64,
    /// Plan requests per second (the car) and most plans per second and vehicle (the server).
    #[arg(long, default_value_t = 5.0)]
    pub replan_hz: f64,
    /// The server drops requests older than this when planning would start (ms).
    #[arg(long, default_value_t = 300.0)]
    pub deadline_ms: f64,
    /// The server's planning budget per request, from its stamp (ms): the plan found by then,
    /// or stop (`serve --budget-ms`).
    #[arg(long, default_value_t = serve::DEFAULT_BUDGET_MS, value_parser = crate::eval::cli::positive_ms)]
    pub budget_ms: f64,
    /// The car's plans start this long after their request (ms), or `auto` (the recent round
    /// trips' 90 % quantile); 0: no latency compensation.
    #[arg(long, default_value = "auto", value_parser = rstp_onboard::plan_lead::PlanLead::parse_ms)]
    pub plan_lead_ms: rstp_onboard::plan_lead::PlanLead,
    /// Plan every request from scratch (the paper), never confirming the car's trajectory.
    #[arg(long)]
    pub no_confirm: bool,
    /// The planning pipeline of the service (RSTP's stages and composition).
    #[command(flatten)]
    pub pipeline: crate::cli::pipeline::PipelineArgs,
    /// Sign the plans with the key in this file and have the car check them (both sides of
    /// `--plan-key`; default the environment variable RSTP_PLAN_KEY; neither: unsigned).
    #[arg(long, value_name = "FILE")]
    pub plan_key: Option<PathBuf>,
    #[command(flatten)]
    pub record: crate::record::RecordArgs,
}

/// `rstp-server demo`: runs and returns the text to print and the exit code (how the run went,
/// `rstp_onboard::run::Outcome`).
pub fn demo_command(args: &DemoArgs) -> anyhow::Result<(String, u8)> {
    let scene = Scene::load(&args.scene)?;
    let planner = serve::planner_choice(args.planner, &args.models)?;
    let mut o = DemoOptions::new(planner);
    o.noise = args.noise;
    o.seed = args.seed;
    o.timeout_s = args.timeout;
    o.plan_deadline_ms = args.plan_deadline_ms;
    o.replan_hz = args.replan_hz;
    o.deadline_ms = args.deadline_ms;
    o.budget_ms = args.budget_ms;
    o.plan_lead = args.plan_lead_ms;
    o.confirm = !args.no_confirm;
    o.pipeline = args.pipeline.settings();
    o.status_line = true;
    o.plan_key = serve::plan_key(args.plan_key.as_deref())?;
    o.svg = Some(args.svg.clone().unwrap_or_else(|| PathBuf::from(format!("out/demo_{}.svg", scene.name))));
    let session = crate::record::Session::open(&args.record)?;
    o.recorder = session.as_ref().and_then(crate::record::Session::recorder);
    let s = run_demo(&scene, &o);
    if let Some(session) = session {
        session.finish();
    }
    let s = s?;
    if args.json {
        return Ok((serde_json::to_string(&s)?, s.exit_code));
    }
    let mut out = format!("scene {} with planner {} (embedded broker {})\n", s.scene, s.planner, s.broker);
    out += &format!("  reached goal:    {}\n", s.reached_goal);
    out += &format!("  collisions:      {}\n", s.collisions);
    out += &format!("  min clearance:   {:.3} m\n", s.min_clearance_m);
    out += &format!("  plans:           {} (planning time median {:.1} ms, p99 {:.1} ms; {} stop, {} adopted, {} confirmed)\n", s.plans, s.planning_ms.median, s.planning_ms.p99, s.plans_stop, s.plans_adopted, s.plans_confirmed);
    out += &format!("  stops:           {}\n", s.stops);
    for r in &s.stop_reasons {
        out += &format!("    {r}\n");
    }
    out += &format!("  run:             {:.1} s, control jitter p99 {:.2} ms\n", s.duration_s, s.control_jitter_p99_ms);
    if let Some(f) = &s.failure {
        out += &format!("  note:            {f}\n");
    }
    if let Some(p) = &s.svg {
        out += &format!("  picture:         {p}\n");
    }
    Ok((out, s.exit_code))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn static_scene_demo_through_the_embedded_broker_reaches_the_goal() {
        let scene = Scene::load(&std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenes/ss.toml")).unwrap();
        let mut o = DemoOptions::new(PlannerChoice::hybrid_astar());
        o.seed = 1;
        let s = run_demo(&scene, &o).unwrap();
        assert!(s.reached_goal, "{s:?}");
        assert_eq!(s.collisions, 0);
        assert!(s.min_clearance_m > 0.0);
        assert!(s.plans >= 1);
    }

    #[test]
    fn missing_models_are_an_error_that_says_how_to_make_them() {
        let dir = tempfile::tempdir().unwrap();
        let e = serve::planner_choice(crate::eval::PlannerName::Rstp, dir.path()).unwrap_err().to_string();
        assert!(e.contains(crate::pipeline::plan::HOW_TO_MAKE_MODELS), "{e}");
    }
}
