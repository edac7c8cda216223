//! `rstp-server serve`: the planning service on MQTT (protocol: `rstp_proto::wire`, docs/protocol.md).
//!
//! One MQTT v5 client (rumqttc, `tcp_nodelay`) subscribes to `rstp/v1/+/request` (through
//! `$share/{group}/…` when a share group is given, so several instances split the requests) and
//! publishes plans on `rstp/v1/{vehicle}/plan` (QoS 1). The event-loop task only parses and
//! checks messages; planning runs on dedicated worker threads ([`queue::Queue`]), each with its
//! own planner. Per vehicle only the newest request waits (older ones are superseded, the newest
//! keeps the vehicle's turn), vehicles are served round robin, at most `queue_limit` vehicles
//! wait (see [`queue`] for the bounds), a vehicle is planned at most `replan_hz` times a
//! second, and a request older than the deadline when a worker takes it is dropped. A request that offers the car's tracked trajectory goes to the
//! confirmer thread instead (`crate::service::confirm`, docs/protocol.md "Confirmation"): it is confirmed
//! or stopped within about a millisecond, not behind a plan in progress, and queued for planning
//! only when the trajectory fails its check.
//!
//! Bad requests never stop the service: malformed JSON, an unknown version, non-finite or
//! out-of-range numbers, a vehicle not in the allow-list, another scene, a stale stamp, a start
//! outside the map or in collision are logged (`request rejected`, with the vehicle and the
//! reason) and get **no plan**; the car's plan deadline stops it. A request that is fine but has
//! no acceptable trajectory gets a `stop` plan with the reason.

pub mod broker;
pub mod queue;
pub mod worker;

use crate::eval::{ModelSources, PlannerName};
use crate::pipeline::plan::{ModelPaths, HOW_TO_MAKE_MODELS};
use queue::Queue;
use rstp_proto::wire::{self, BrokerUrl, Channel, PlanRequest, WireError};
use rstp_proto::Scene;
use rumqttc::v5::mqttbytes::v5::Packet;
use rumqttc::v5::mqttbytes::QoS;
use rumqttc::v5::{AsyncClient, Event, MqttOptions};
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;
use tracing::{debug, info, warn};

/// Which planner answers the requests: any planner of the evaluation (`eval --planner`), through
/// the planner interface (`crate::classical::planner::Planner::serve`), with the bundles of the
/// learned ones. The classical planners plan in the server's scene: they do not see the
/// requests' moving boxes (the Hybrid A* baseline is for comparisons and fast tests).
#[derive(Debug, Clone, PartialEq)]
pub struct PlannerChoice {
    pub planner: PlannerName,
    pub models: ModelSources,
}

impl PlannerChoice {
    /// The paper's planner (StM + DyM, DDIM, safety filter) from these bundles.
    pub fn rstp(paths: ModelPaths) -> Self {
        Self { planner: PlannerName::Rstp, models: ModelSources { rstp: Some(paths), ..ModelSources::default() } }
    }

    /// Hybrid A* on the static map.
    pub fn hybrid_astar() -> Self {
        Self { planner: PlannerName::HybridAStar, models: ModelSources::default() }
    }

    /// The planner's name in plan messages and logs (`hybrid_astar`, `rstp`, `rstp_nsf`, ...).
    pub fn name(&self) -> String {
        self.planner.name().replace('-', "_")
    }
}

/// The connection to the broker.
#[derive(Debug, Clone)]
pub struct BrokerOptions {
    pub url: BrokerUrl,
    pub client_id: String,
    pub username: Option<String>,
    pub password: Option<String>,
    /// The PEM files of TLS to an `mqtts://` broker (the CA, optionally a client certificate).
    pub tls: rstp_onboard::mqtt::TlsFiles,
    pub keep_alive_s: u64,
}

impl BrokerOptions {
    pub fn new(url: BrokerUrl, client_id: String) -> Self {
        Self { url, client_id, username: None, password: None, tls: Default::default(), keep_alive_s: 5 }
    }
}

/// Why the service could not start.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    #[error("{0}")]
    Config(String),
    #[error(transparent)]
    Wire(#[from] WireError),
    #[error("planner: {0}")]
    Planner(String),
    #[error(transparent)]
    Tls(#[from] rstp_onboard::mqtt::TlsError),
    #[error("MQTT client: {0}")]
    Client(String),
}

/// Default planning budget of a request, from its stamp (ms). The car stops when no answer (a
/// plan, or the confirmation of the trajectory it drives) came for its 0.5 s plan deadline, and
/// it asks at 5 Hz: the request that needs a new plan comes at most 0.2 s after the last answer,
/// which leaves 0.3 s for that plan. Within the budget the planner composes only the DyM terms its
/// first batch has time for, draws no batch it cannot finish and answers with the first
/// acceptable plan, or stop ([`crate::pipeline::plan::PlanSettings::budget`]); batch 0 always
/// finishes, so on a loaded machine the answer may come late rather than empty. Meanwhile the
/// car's newer requests wait behind it.
pub const DEFAULT_BUDGET_MS: f64 = 300.0;

/// The largest `--queue-limit`.
pub const MAX_QUEUE_LIMIT: usize = 4096;

/// Settings of the service.
#[derive(Debug, Clone)]
pub struct ServeOptions {
    pub broker: BrokerOptions,
    pub scene: Scene,
    pub planner: PlannerChoice,
    /// At most this many plans per vehicle and second (requests in between are coalesced).
    pub replan_hz: f64,
    /// Requests older than this (request stamp to the start of planning) are dropped (ms).
    pub deadline_ms: f64,
    /// Planning of a request ends this long after its stamp (ms): no further batch or extension
    /// starts, and the answer is a stop that says so. Default [`DEFAULT_BUDGET_MS`].
    pub budget_ms: f64,
    /// MQTT v5 shared-subscription group (`$share/{group}/rstp/v1/+/request`).
    pub share_group: Option<String>,
    /// Only these vehicles are served (None: any).
    pub vehicles: Option<Vec<String>>,
    /// At most this many vehicles wait for a planner at once (each with its newest request);
    /// a new one in a full queue drops the request of the vehicle that asked least steadily
    /// (see [`queue`]). Default [`queue::DEFAULT_LIMIT`].
    pub queue_limit: usize,
    /// Planning threads (each with its own planner).
    pub workers: usize,
    /// ONNX Runtime threads per model call (rstp).
    pub intra_threads: usize,
    /// Name of this instance in plan ids and logs.
    pub instance: String,
    /// The composition of a request that does not set its own (`PlanRequest::composition`).
    /// Its stages and their settings (`plan`'s pipeline flags; `t0`, `seed` and the budget are
    /// set per request).
    pub pipeline: crate::pipeline::plan::PlanSettings,
    /// Confirm a request's tracked trajectory when it is still safe instead of planning anew
    /// (`crate::service::confirm`); false: every request is planned from scratch (the paper).
    pub confirm: bool,
    /// The key shared with the cars (`--plan-key`): every plan is published with its MAC
    /// (`rstp_proto::auth`). None: plans are not signed.
    pub plan_key: Option<rstp_proto::auth::PlanKey>,
    /// Where the map, every request's candidates, plans and events are recorded (`--record`,
    /// `--foxglove`; [`crate::record`]). None: not recorded.
    pub recorder: Option<rstp_proto::record::Recorder>,
}

impl ServeOptions {
    pub fn new(broker: BrokerOptions, scene: Scene, planner: PlannerChoice) -> Self {
        let instance = broker.client_id.clone();
        Self {
            broker,
            scene,
            planner,
            replan_hz: 5.0,
            deadline_ms: 300.0,
            budget_ms: DEFAULT_BUDGET_MS,
            share_group: None,
            vehicles: None,
            queue_limit: queue::DEFAULT_LIMIT,
            workers: 1,
            intra_threads: 1,
            instance,
            pipeline: crate::pipeline::plan::PlanSettings::default(),
            confirm: true,
            plan_key: None,
            recorder: None,
        }
    }

    fn validate(&self) -> Result<(), ServeError> {
        if !(self.replan_hz.is_finite() && self.replan_hz > 0.0) {
            return Err(ServeError::Config(format!("--replan-hz must be a positive number, got {}", self.replan_hz)));
        }
        if !(self.deadline_ms.is_finite() && self.deadline_ms > 0.0) {
            return Err(ServeError::Config(format!("--deadline-ms must be a positive number, got {}", self.deadline_ms)));
        }
        if !(self.budget_ms.is_finite() && self.budget_ms > 0.0) {
            return Err(ServeError::Config(format!("--budget-ms must be a positive number, got {}", self.budget_ms)));
        }
        if self.queue_limit == 0 || self.queue_limit > MAX_QUEUE_LIMIT {
            return Err(ServeError::Config(format!("--queue-limit must be 1 ..= {MAX_QUEUE_LIMIT}, got {}", self.queue_limit)));
        }
        if self.workers == 0 || self.workers > 64 {
            return Err(ServeError::Config(format!("--workers must be 1 ..= 64, got {}", self.workers)));
        }
        if let Some(g) = &self.share_group {
            if g.is_empty() || g.contains(['/', '+', '#']) {
                return Err(ServeError::Config(format!("--share-group {g:?}: a non-empty name without '/', '+' or '#'")));
            }
        }
        for v in self.vehicles.iter().flatten() {
            wire::check_vehicle_id(v)?;
        }
        self.pipeline.weights.check(self.pipeline.rule).map_err(|e| ServeError::Config(format!("--weights: {e}")))?;
        Ok(())
    }
}

/// Counters of a service run (also logged at shutdown).
#[derive(Debug, Default)]
pub struct ServeStats {
    pub requests: AtomicU64,
    pub rejected: AtomicU64,
    pub superseded: AtomicU64,
    pub stale: AtomicU64,
    pub plans_ok: AtomicU64,
    pub plans_stop: AtomicU64,
    /// Refusals sent (`status: refused`; the requests are also counted in `rejected`).
    pub refusals: AtomicU64,
    /// Ok plans that confirmed the request's tracked trajectory (also counted in `plans_ok`).
    pub confirmed: AtomicU64,
    /// Requests dropped unplanned because `queue_limit` vehicles were waiting.
    pub queue_full: AtomicU64,
}

impl ServeStats {
    fn log(&self) {
        let g = |a: &AtomicU64| a.load(Ordering::Relaxed);
        info!(
            requests = g(&self.requests),
            rejected = g(&self.rejected),
            superseded = g(&self.superseded),
            stale = g(&self.stale),
            plans_ok = g(&self.plans_ok),
            plans_stop = g(&self.plans_stop),
            refusals = g(&self.refusals),
            confirmed = g(&self.confirmed),
            queue_full = g(&self.queue_full),
            "service statistics"
        );
    }
}

/// MQTT options of the service: the shared part ([`rstp_onboard::mqtt::client_options`]: v5,
/// `tcp_nodelay`, keep-alive at least 5 s, 3 s connection timeout, credentials) and the
/// transport ([`rstp_onboard::mqtt::set_transport`]: TLS for `mqtts://`).
pub fn mqtt_options(b: &BrokerOptions) -> Result<MqttOptions, ServeError> {
    let credentials = match (&b.username, &b.password) {
        (Some(u), p) => Some((u.as_str(), p.as_deref().unwrap_or_default())),
        (None, Some(_)) => return Err(ServeError::Config("--password needs --username".into())),
        (None, None) => None,
    };
    let mut o = rstp_onboard::mqtt::client_options(b.client_id.clone(), &b.url, b.keep_alive_s.max(5), 3, credentials);
    rstp_onboard::mqtt::set_transport(&mut o, &b.url, &b.tls)?;
    Ok(o)
}

/// Checks the planner choice before connecting (a missing model is an error that says how to
/// make one, not a silent change of planner).
pub fn check_planner(choice: &PlannerChoice) -> Result<(), ServeError> {
    let bundles = choice.models.rstp.iter().map(|p| &p.base).chain(choice.models.diffuser.as_ref());
    for base in bundles {
        if !base.exists() {
            return Err(ServeError::Planner(format!("model {} not found; {HOW_TO_MAKE_MODELS}", base.display())));
        }
    }
    Ok(())
}

/// A request the event loop refuses: the vehicle of its topic, why, and the request when it can
/// be answered with a refusal (`status: refused`, revision 1.2: it parsed, its version, vehicle
/// and stamp are valid, the vehicle is served and its topic's). Requests that do not parse, of
/// another version, of a vehicle outside `--vehicles` or naming another vehicle than their
/// topic get no answer.
#[derive(Debug)]
struct Rejection {
    vehicle: String,
    error: WireError,
    /// Boxed: a request is large, and a rejection is the rare path.
    answer: Option<Box<PlanRequest>>,
}

/// What the event loop does with one received request.
fn intake(opts: &ServeOptions, topic: &str, payload: &[u8]) -> Result<PlanRequest, Rejection> {
    let reject = |vehicle: &str, error, answer: Option<PlanRequest>| Rejection { vehicle: vehicle.to_string(), error, answer: answer.map(Box::new) };
    let (vehicle, channel) = wire::parse_topic(topic).map_err(|e| reject("?", e, None))?;
    if channel != Channel::Request {
        return Err(reject(&vehicle, WireError::Topic(topic.into()), None));
    }
    // A vehicle the service does not serve gets nothing, whatever it sent.
    if let Some(allowed) = &opts.vehicles {
        if !allowed.iter().any(|v| v == &vehicle) {
            let why = format!("unknown vehicle {vehicle:?} (not in --vehicles)");
            return Err(reject(&vehicle, WireError::Invalid { what: "vehicle".into(), why }, None));
        }
    }
    let req: PlanRequest = wire::decode(payload).map_err(|e| {
        let answer = serde_json::from_slice::<PlanRequest>(payload).ok().filter(|r| r.answerable() && r.vehicle == vehicle);
        reject(&vehicle, e, answer)
    })?;
    wire::check_same_vehicle(&vehicle, &req.vehicle).map_err(|e| reject(&vehicle, e, None))?;
    if req.scene != opts.scene.name {
        let why = format!("this server plans in scene {:?}, the request is for {:?}", opts.scene.name, req.scene);
        return Err(reject(&vehicle, WireError::Invalid { what: "scene".into(), why }, Some(req)));
    }
    Ok(req)
}

/// Runs the service until `shutdown` resolves. Returns the statistics.
pub async fn serve<F>(opts: ServeOptions, shutdown: F) -> Result<Arc<ServeStats>, ServeError>
where
    F: std::future::Future<Output = ()>,
{
    opts.validate()?;
    check_planner(&opts.planner)?;
    if let Some(rec) = &opts.recorder {
        rec.scene(&opts.scene, wire::now_stamp());
    }
    let stats = Arc::new(ServeStats::default());
    let mqtt = mqtt_options(&opts.broker)?;
    let (client, mut eventloop) = AsyncClient::new(mqtt, 256);
    let queue = Arc::new(Queue::with_limit(Duration::from_secs_f64(1.0 / opts.replan_hz), opts.queue_limit));
    let filter = wire::all_vehicles(Channel::Request);
    let filter = match &opts.share_group {
        Some(g) => wire::shared(g, &filter),
        None => filter,
    };
    // Planners are built (models loaded) before the first request is taken.
    let worker::Workers { handles: workers, confirmer, answers } = worker::start(&opts, queue.clone(), client.clone(), stats.clone())?;
    info!(
        broker = %opts.broker.url,
        subscription = %filter,
        planner = opts.planner.name(),
        scene = %opts.scene.name,
        workers = opts.workers,
        instance = %opts.instance,
        signed_plans = opts.plan_key.is_some(),
        "serving plan requests"
    );
    tokio::pin!(shutdown);
    let mut connected = false;
    let mut failures: u64 = 0;
    loop {
        tokio::select! {
            _ = &mut shutdown => break,
            ev = eventloop.poll() => match ev {
                Ok(Event::Incoming(Packet::ConnAck(_))) => {
                    info!(broker = %opts.broker.url, "connected to the broker; subscribing");
                    connected = true;
                    failures = 0;
                    if let Err(e) = client.try_subscribe(filter.clone(), QoS::AtLeastOnce) {
                        warn!(error = %e, "subscribe failed");
                    }
                }
                Ok(Event::Incoming(Packet::Publish(p))) => {
                    stats.requests.fetch_add(1, Ordering::Relaxed);
                    let topic = String::from_utf8_lossy(&p.topic).into_owned();
                    match intake(&opts, &topic, &p.payload) {
                        Ok(req) => {
                            debug!(vehicle = %req.vehicle, request_id = req.request_id, "request");
                            // A tracked trajectory is checked at once, not behind a plan in
                            // progress; with the confirmer's queue full it waits its turn in
                            // the planning queue (whose worker tries the confirmation first).
                            let req = match (&confirmer, req.tracked.is_some()) {
                                (Some(c), true) => match c.try_send(req) {
                                    Ok(()) => None,
                                    Err(std::sync::mpsc::TrySendError::Full(r) | std::sync::mpsc::TrySendError::Disconnected(r)) => Some(r),
                                },
                                _ => Some(req),
                            };
                            if let Some(req) = req {
                                if queue.push(req) {
                                    stats.superseded.fetch_add(1, Ordering::Relaxed);
                                }
                            }
                        }
                        Err(Rejection { vehicle, error: reason, answer }) => {
                            stats.rejected.fetch_add(1, Ordering::Relaxed);
                            match answer {
                                Some(req) => {
                                    warn!(%vehicle, %topic, request_id = req.request_id, %reason, "request rejected, refusal sent");
                                    answers.refuse(&req, &reason.to_string());
                                }
                                None => warn!(%vehicle, %topic, %reason, "request rejected, no plan"),
                            }
                        }
                    }
                }
                Ok(_) => {}
                Err(e) => {
                    if connected {
                        warn!(error = %e, "broker connection lost; reconnecting");
                    } else if failures.is_multiple_of(50) {
                        // The first failure of a streak, then every 10 s (a wrong password, a
                        // broker that is down).
                        warn!(broker = %opts.broker.url, error = %e, "cannot connect to the broker; retrying every 0.2 s");
                    } else {
                        debug!(error = %e, "cannot reach the broker; retrying");
                    }
                    failures = if connected { 1 } else { failures + 1 };
                    connected = false;
                    tokio::time::sleep(Duration::from_millis(200)).await;
                }
            }
        }
    }
    info!("shutting down");
    drop(confirmer);
    queue.shutdown();
    let joined = tokio::task::spawn_blocking(move || {
        for w in workers {
            let _ = w.join();
        }
    });
    let _ = joined.await;
    stats.queue_full.store(queue.dropped(), Ordering::Relaxed);
    if client.try_disconnect().is_ok() {
        // Let the event loop send the DISCONNECT (and pending plans).
        let _ = tokio::time::timeout(Duration::from_millis(300), async {
            loop {
                match eventloop.poll().await {
                    Ok(Event::Outgoing(rumqttc::Outgoing::Disconnect)) | Err(_) => break,
                    Ok(_) => {}
                }
            }
        })
        .await;
    }
    stats.log();
    Ok(stats)
}

/// Runs the service until SIGINT or SIGTERM, on its own tokio runtime.
pub fn serve_until_signal(opts: ServeOptions) -> Result<Arc<ServeStats>, ServeError> {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .map_err(|e| ServeError::Client(format!("tokio runtime: {e}")))?;
    rt.block_on(async {
        let shutdown = async {
            #[cfg(unix)]
            {
                use tokio::signal::unix::{signal, SignalKind};
                match signal(SignalKind::terminate()) {
                    Ok(mut term) => {
                        tokio::select! {
                            _ = tokio::signal::ctrl_c() => info!("SIGINT"),
                            _ = term.recv() => info!("SIGTERM"),
                        }
                    }
                    Err(e) => {
                        warn!(error = %e, "cannot listen for SIGTERM; only SIGINT stops the service");
                        let _ = tokio::signal::ctrl_c().await;
                    }
                }
            }
            #[cfg(not(unix))]
            {
                let _ = tokio::signal::ctrl_c().await;
            }
        };
        serve(opts, shutdown).await
    })
}

/// A client id unique per process and call: `{prefix}-{pid}-{nanos}`.
pub fn unique_client_id(prefix: &str) -> String {
    let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.subsec_nanos()).unwrap_or(0);
    format!("{prefix}-{}-{nanos:x}", std::process::id())
}

/// Arguments of `rstp-server serve`.
#[derive(Debug, Clone, clap::Args)]
pub struct ServeArgs {
    /// Broker URL: mqtt://HOST:PORT, or mqtts://HOST:PORT (TLS; with --tls-ca).
    #[arg(long)]
    pub broker: String,
    /// Folder of the RSTP bundles (stm, dym), for --planner rstp.
    #[arg(long, default_value = crate::pipeline::plan::DEFAULT_MODELS_DIR)]
    pub models: PathBuf,
    /// The scene (map) the vehicles drive in; requests name it.
    #[arg(long, required_unless_present = "track")]
    pub scene: Option<PathBuf>,
    /// A track folder made by `rstp-server track new`: its scene and models (instead of --scene
    /// and --models).
    #[arg(long, conflicts_with_all = ["scene", "models"])]
    pub track: Option<PathBuf>,
    /// The planner: rstp (the paper's, bundles from --models) or any other of `eval --planner`
    /// (the classical ones plan on the static map and do not see the moving boxes).
    #[arg(long, value_enum, default_value_t = crate::eval::PlannerName::Rstp)]
    pub planner: crate::eval::PlannerName,
    /// At most this many plans per vehicle and second.
    #[arg(long, default_value_t = 5.0)]
    pub replan_hz: f64,
    /// Drop requests older than this when planning would start (ms).
    #[arg(long, default_value_t = 300.0)]
    pub deadline_ms: f64,
    /// Stop planning a request this long after its stamp (ms) and answer with the first
    /// acceptable plan found by then, or stop: the default fits the car's 0.5 s plan deadline
    /// between its 5 Hz requests (a GPU server can afford more).
    #[arg(long, default_value_t = DEFAULT_BUDGET_MS)]
    pub budget_ms: f64,
    /// Share the requests with other instances of this group (MQTT v5 `$share/NAME/...`).
    #[arg(long)]
    pub share_group: Option<String>,
    /// Serve only these vehicles (comma-separated); default any.
    #[arg(long, value_delimiter = ',')]
    pub vehicles: Option<Vec<String>>,
    /// At most this many vehicles wait for a planner at once (per vehicle only its newest
    /// request waits; vehicles are served round robin). A new vehicle in a full queue drops the
    /// request of the vehicle that asked least steadily (it or a waiting one), logged at WARN at
    /// most every 5 s.
    #[arg(long, default_value_t = queue::DEFAULT_LIMIT)]
    pub queue_limit: usize,
    /// Planning threads.
    #[arg(long, default_value_t = 1)]
    pub workers: usize,
    /// ONNX Runtime threads per model call (rstp).
    #[arg(long, default_value_t = 1)]
    pub threads: usize,
    /// The planning pipeline (RSTP's stages and composition; a request may set its own composition).
    #[command(flatten)]
    pub pipeline: crate::cli::pipeline::PipelineArgs,
    /// Username at the broker.
    #[arg(long)]
    pub username: Option<String>,
    /// Password (default: the environment variable RSTP_MQTT_PASSWORD, which keeps it out of
    /// the process list).
    #[arg(long)]
    pub password: Option<String>,
    /// CA certificate (PEM) that signed the broker's, for an mqtts:// --broker (TLS, rustls).
    #[arg(long, value_name = "FILE")]
    pub tls_ca: Option<PathBuf>,
    /// Client certificate (PEM) for a broker that asks for one (with --tls-key).
    #[arg(long, value_name = "FILE")]
    pub tls_cert: Option<PathBuf>,
    /// Private key (PEM) of --tls-cert.
    #[arg(long, value_name = "FILE")]
    pub tls_key: Option<PathBuf>,
    /// MQTT client id and instance name (default rstp-server-PID-...).
    #[arg(long)]
    pub client_id: Option<String>,
    /// Plan every request from scratch (the paper), never confirming the trajectory a car says
    /// it drives when it is still safe (docs/protocol.md "Confirmation").
    #[arg(long)]
    pub no_confirm: bool,
    /// File holding the key shared with the cars (`rstp-onboard run --plan-key`): every plan is
    /// published with its MAC (docs/protocol.md, "Plan authentication"). Default: the key in
    /// the environment variable RSTP_PLAN_KEY; neither: plans are not signed.
    #[arg(long, value_name = "FILE")]
    pub plan_key: Option<PathBuf>,
    #[command(flatten)]
    pub record: crate::record::RecordArgs,
}

/// The plan key of a command line: `--plan-key FILE`, else the environment variable
/// `RSTP_PLAN_KEY`, else none.
pub fn plan_key(file: Option<&std::path::Path>) -> Result<Option<rstp_proto::auth::PlanKey>, ServeError> {
    rstp_proto::auth::PlanKey::resolve(file, std::env::var(rstp_proto::auth::PLAN_KEY_ENV).ok()).map_err(|e| ServeError::Config(e.to_string()))
}

/// The planner named on the command line (`rstp` needs the bundles: a missing one is an error
/// that says how to make it).
pub fn planner_choice(planner: PlannerName, models: &std::path::Path) -> Result<PlannerChoice, ServeError> {
    let mut sources = ModelSources::default();
    match planner {
        PlannerName::Rstp | PlannerName::RstpNsf => {
            let paths = crate::pipeline::plan::resolve_models(models, None, None).map_err(|e| ServeError::Planner(e.to_string()))?;
            sources.rstp = Some(paths);
        }
        PlannerName::Diffuser => sources.diffuser = Some(models.join("diffuser").join("diffuser.manifest.json")),
        _ => {}
    }
    Ok(PlannerChoice { planner, models: sources })
}

impl ServeArgs {
    pub fn options(&self) -> Result<ServeOptions, ServeError> {
        let url = BrokerUrl::parse(&self.broker)?;
        let path = self.scene.as_ref().ok_or_else(|| ServeError::Config("pass --scene FILE or --track DIR".into()))?;
        let scene = Scene::load(path).map_err(|e| ServeError::Config(e.to_string()))?;
        let planner = planner_choice(self.planner, &self.models)?;
        let id = self.client_id.clone().unwrap_or_else(|| unique_client_id("rstp-server"));
        let mut b = BrokerOptions::new(url, id);
        b.username = self.username.clone();
        b.password = self.password.clone().or_else(|| std::env::var("RSTP_MQTT_PASSWORD").ok());
        b.tls = rstp_onboard::mqtt::TlsFiles { ca: self.tls_ca.clone(), client_cert: self.tls_cert.clone(), client_key: self.tls_key.clone() };
        let mut o = ServeOptions::new(b, scene, planner);
        o.replan_hz = self.replan_hz;
        o.deadline_ms = self.deadline_ms;
        o.budget_ms = self.budget_ms;
        o.share_group = self.share_group.clone();
        o.vehicles = self.vehicles.clone();
        o.queue_limit = self.queue_limit;
        o.workers = self.workers;
        o.intra_threads = self.threads;
        o.pipeline = self.pipeline.settings();
        o.confirm = !self.no_confirm;
        o.plan_key = plan_key(self.plan_key.as_deref())?;
        o.validate()?;
        Ok(o)
    }
}

/// `rstp-server serve`: runs until SIGINT/SIGTERM.
pub fn serve_command(args: &ServeArgs) -> Result<(), ServeError> {
    let mut opts = args.options()?;
    let session = crate::record::Session::open(&args.record).map_err(|e| ServeError::Config(e.to_string()))?;
    opts.recorder = session.as_ref().and_then(crate::record::Session::recorder);
    let served = serve_until_signal(opts).map(|_| ());
    if let Some(s) = session {
        s.finish();
    }
    served
}

#[cfg(test)]
mod tests {
    use super::*;

    fn opts() -> ServeOptions {
        let scene = Scene::load(&std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenes/ss.toml")).unwrap();
        ServeOptions::new(BrokerOptions::new(BrokerUrl::parse("127.0.0.1:1").unwrap(), "t".into()), scene, PlannerChoice::hybrid_astar())
    }

    fn request(vehicle: &str, scene: &str) -> Vec<u8> {
        wire::encode(&PlanRequest {
            v: 1,
            vehicle: vehicle.into(),
            request_id: 1,
            stamp: wire::now_stamp(),
            scene: scene.into(),
            pose: wire::WirePose { x: 0.86, y: 0.03, yaw: 0.0, speed: 0.0 },
            start_stamp: None,
            goal: None,
            obstacles: vec![],
            composition: None,
            tracked: None,
        })
    }

    #[test]
    fn intake_accepts_good_requests_and_says_why_it_refuses_others() {
        let mut o = opts();
        assert!(intake(&o, "rstp/v1/car1/request", &request("car1", "SS")).is_ok());
        let e = intake(&o, "rstp/v1/car1/request", &request("car2", "SS")).unwrap_err();
        assert!(matches!(e.error, WireError::VehicleMismatch { .. }) && e.answer.is_none());
        // Another scene: refused with an answer (revision 1.2), so the car knows at once.
        let e = intake(&o, "rstp/v1/car1/request", &request("car1", "CS_1")).unwrap_err();
        assert!(e.error.to_string().contains("plans in scene \"SS\""), "{}", e.error);
        assert_eq!(e.answer.map(|r| r.request_id), Some(1));
        let e = intake(&o, "rstp/v1/car1/request", b"{\"v\":1,").unwrap_err();
        assert!(matches!(e.error, WireError::Json(_)) && e.answer.is_none());
        // Parsed but out of range: answered; the answer names the request.
        let bad = String::from_utf8(request("car1", "SS")).unwrap().replace("\"x\":0.86", "\"x\":1e6");
        let e = intake(&o, "rstp/v1/car1/request", bad.as_bytes()).unwrap_err();
        assert!(matches!(&e.error, WireError::OutOfRange { field, .. } if field == "pose.x"), "{}", e.error);
        assert!(e.answer.is_some());
        // Of another version, or with a stamp out of range: nothing to answer with.
        for (from, to) in [("\"v\":1", "\"v\":2"), ("\"request_id\":1,\"stamp\":", "\"request_id\":1,\"stamp\":-")] {
            let bad = String::from_utf8(request("car1", "SS")).unwrap().replace(from, to);
            assert!(intake(&o, "rstp/v1/car1/request", bad.as_bytes()).unwrap_err().answer.is_none(), "{bad}");
        }
        o.vehicles = Some(vec!["car2".into()]);
        let e = intake(&o, "rstp/v1/car1/request", &request("car1", "CS_1")).unwrap_err();
        assert!(e.error.to_string().contains("unknown vehicle") && e.answer.is_none(), "{}", e.error);
    }

    #[test]
    fn bad_options_are_refused() {
        let mut o = opts();
        o.replan_hz = 0.0;
        assert!(o.validate().is_err());
        let mut o = opts();
        o.share_group = Some("a/b".into());
        assert!(o.validate().is_err());
        let mut o = opts();
        o.queue_limit = 0;
        assert!(o.validate().unwrap_err().to_string().contains("--queue-limit"));
        let mut o = opts();
        o.broker.password = Some("x".into());
        assert!(mqtt_options(&o.broker).is_err());
        let mut o = opts();
        o.broker.url.tls = true;
        assert!(mqtt_options(&o.broker).unwrap_err().to_string().contains("--tls-ca"));
        // A base weight without the sum rule, or a negative weight: refused at start, not per request.
        let mut o = opts();
        o.pipeline.weights = crate::pipeline::plan::Weights { base: 5.0, obstacle: 0.8 };
        assert!(o.validate().unwrap_err().to_string().contains("--weights"));
        o.pipeline.rule = crate::model::compose::Rule::Sum;
        assert!(o.validate().is_ok());
        o.pipeline.weights.obstacle = -1.0;
        assert!(o.validate().is_err());
    }
}
