//! `rstp-server`: the planning side of rstp.

use anyhow::Result;
use clap::{Parser, Subcommand};
use std::path::PathBuf;
use std::process::ExitCode;

/// The demo's exit codes (those of `rstp-onboard run`, but 2 for any error, as every subcommand).
const DEMO_EXIT_CODES: &str = "Exit codes: 0 goal reached, 3 collision, 4 timed out before the goal while driving, 5 timed out with the car's failsafe holding it (no plan, stale or stop plans), 2 error.";

#[derive(Parser)]
#[command(name = "rstp-server", version, about = "RSTP planning server: scenes, demonstrations, planning")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Scene files: check them, or draw a family of random box layouts.
    #[command(alias = "scenes")]
    Scene {
        #[command(subcommand)]
        command: SceneCommand,
    },
    /// The main job: embedded MQTT broker, planning service and the simulated car on it; runs the
    /// scene to the end, prints a summary and writes an SVG of the run.
    #[command(after_help = DEMO_EXIT_CODES)]
    Demo(rstp_server::service::demo::DemoArgs),
    /// The planning service on MQTT: answers plan requests of any number of vehicles.
    Serve(rstp_server::service::serve::ServeArgs),
    /// Evaluate one planner over a start set: F.Rate, C.Rate, computation time, tracking error.
    Eval(rstp_server::eval::cli::EvalArgs),
    /// The paper's tables from evaluation runs.
    Tables {
        #[command(subcommand)]
        command: rstp_server::eval::cli::TablesCommand,
    },
    /// Generate demonstrations with the paper's MPC tracking Hybrid A* reference paths.
    Datagen(DatagenArgs),
    /// Write the test start sets D_A (uniform over the navigable area) and D_C (conflicting with
    /// the composed scenes' boxes).
    Testsets {
        /// The static scene (map and goal).
        #[arg(long, default_value = "scenes/ss.toml")]
        scene: PathBuf,
        /// Composed scenes whose boxes define D_C.
        #[arg(long, default_values = ["scenes/cs1.toml", "scenes/cs2.toml"])]
        composed: Vec<PathBuf>,
        #[arg(long, default_value_t = 1045)]
        n_all: usize,
        #[arg(long, default_value_t = 79)]
        n_comp: usize,
        #[arg(long, default_value_t = 2026)]
        seed: u64,
        /// Output folder (d_a.json, d_c.json).
        #[arg(long, default_value = "data/test_sets")]
        out: PathBuf,
    },
    /// One RSTP planning cycle: composed diffusion (StM + one DyM term per moving obstacle), DDIM,
    /// safety filter; prints the chosen trajectory (times from 0) or "stop".
    Plan(PlanArgs),
    /// Draw one moment of a recording (`--record`) as SVG and/or PNG: map, boxes, the newest
    /// request's candidates by verdict, the plan, the car.
    Render(rstp_server::render::RenderArgs),
    /// The models' quality gate on raw samples of the reference sampler (scripts/quality-gate.sh).
    Gate {
        #[command(subcommand)]
        command: rstp_server::eval::quality_gate::GateCommand,
    },
    /// A track of one's own: from a SLAM map (map_server YAML + PGM) and a goal to trained, exported
    /// and evaluated models in one folder, for `--track` of plan, serve, demo and eval (docs/tracks.md).
    Track {
        #[command(subcommand)]
        command: rstp_server::track::TrackCommand,
    },
}

#[derive(clap::Args)]
struct PlanArgs {
    /// Scene file (map, goal, moving obstacles).
    #[arg(long, required_unless_present = "track")]
    scene: Option<PathBuf>,
    /// A track folder made by `rstp-server track new`: its scene and models (instead of --scene
    /// and --models).
    #[arg(long, conflicts_with_all = ["scene", "models", "base", "obstacle_model"])]
    track: Option<PathBuf>,
    /// Start pose X,Y,YAW (m, m, rad); default the scene's [start].
    #[arg(long, allow_hyphen_values = true)]
    start: Option<String>,
    /// Folder of the bundles stm.manifest.json (+ dym.manifest.json), or stm/ and dym/ subfolders.
    #[arg(long, default_value = rstp_server::pipeline::plan::DEFAULT_MODELS_DIR)]
    models: PathBuf,
    /// The base (StM) bundle: its manifest, ONNX file or folder (overrides --models).
    #[arg(long)]
    base: Option<PathBuf>,
    /// The obstacle-conditioned (DyM) bundle (overrides --models).
    #[arg(long)]
    obstacle_model: Option<PathBuf>,
    /// Noise seed of the first batch; retry k uses SEED + k.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Print one JSON object (status, trajectory, costs, retries, timing_ms, ...).
    #[arg(long)]
    json: bool,
    /// SVG of every candidate (faint) and the chosen trajectory (bold).
    #[arg(long)]
    svg: Option<PathBuf>,
    /// Record the request to this MCAP file (docs/foxglove.md): the map, the goal, every batch's
    /// candidates coloured by the filter's verdict, the chosen plan, the boxes, the plan event.
    #[arg(long, value_name = "FILE.mcap")]
    record: Option<PathBuf>,
    /// Classify every candidate (touches map / box, yaw-rate limit, tracking check, passes), driving
    /// each clear one with the car's pure pursuit; text: one line per candidate, JSON: "explain".
    #[arg(long)]
    explain: bool,
    /// Scene time of the start (s): obstacles are predicted from their state then.
    #[arg(long, default_value_t = 0.0, allow_hyphen_values = true)]
    t0: f64,
    #[command(flatten)]
    pipeline: rstp_server::cli::pipeline::PipelineArgs,
    /// Wall-clock budget of the request (ms), as `serve --budget-ms` gives it: the best
    /// acceptable plan found by then, or stop (default: none).
    #[arg(long, value_parser = rstp_server::eval::cli::positive_ms)]
    budget_ms: Option<f64>,
    /// ONNX Runtime intra-op threads per model call (0 = all cores).
    #[arg(long, default_value_t = 1)]
    threads: usize,
    /// ONNX Runtime sessions per model: each call's candidates are split across them and run in
    /// parallel, one thread each (default: the machine's cores, at most 8 = the batch).
    #[arg(long)]
    sessions: Option<usize>,
}

#[derive(clap::Args)]
struct DatagenArgs {
    /// Scene file (its map and goal; its moving box is used in scene-box mode only).
    #[arg(long)]
    scene: PathBuf,
    /// static: the MPC with gamma = 0 among the static obstacles; dynamic: with one random moving box;
    /// scene-box: with the scene file's own moving box (the paper's DyM1 / DyM2 data).
    #[arg(long, value_enum)]
    mode: rstp_server::data::datagen::Mode,
    /// Number of demonstrations to keep.
    #[arg(long)]
    count: usize,
    /// Seed of every random draw.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Output folder (demos.npz, manifest.json).
    #[arg(long)]
    out: PathBuf,
    /// Start poses to leave out (test-set JSON files written by `rstp-server testsets`).
    #[arg(long)]
    exclude: Vec<PathBuf>,
    /// Also draw a sample of the demonstrations (SVG).
    #[arg(long)]
    svg: Option<PathBuf>,
    /// Worker threads (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
    /// Dynamic and scene-box modes: keep only demonstrations clear of the static map as well as
    /// of the box, made by the MPC with the static scene's tracking weights and a gentler box
    /// penalty (alpha 2), which keeps far more runs off the walls (`DatagenConfig::with_map_clear`).
    #[arg(long)]
    map_clear: bool,
    /// Dynamic and scene-box modes: demonstrations that yield to the box (slow down or wait along
    /// the static MPC's map-clear run, timed by the planner's retiming) instead of dodging it;
    /// clear of the map and the box (`DatagenConfig::with_yield`).
    #[arg(long = "yield", conflicts_with = "map_clear")]
    yield_to_box: bool,
}

#[derive(Subcommand)]
enum SceneCommand {
    /// Validate scene files and say clearly what is wrong.
    Check {
        /// Scene files (TOML).
        #[arg(required = true)]
        files: Vec<PathBuf>,
        /// Print the report as JSON.
        #[arg(long)]
        json: bool,
    },
    /// Draw a family of random box layouts on a base scene's map (standing and moving boxes,
    /// crossing, head-on, same-way and parked relative to the routes to the goal), each with a
    /// start set whose routes meet a box; hopeless starts are flagged (docs/evaluation.md).
    Random(RandomArgs),
}

#[derive(clap::Args)]
struct RandomArgs {
    /// The base scene: its map, bounds, vehicle and goal (its boxes are not used).
    #[arg(long, default_value = "scenes/ss.toml")]
    base: PathBuf,
    /// Scenes to draw.
    #[arg(long)]
    count: usize,
    /// Seed of every draw (the pool of starts, the boxes, the start sets).
    #[arg(long)]
    seed: u64,
    /// Output folder: NAME.toml, NAME.starts.json per scene and manifest.json.
    #[arg(long)]
    out: PathBuf,
    /// Boxes per scene, MIN..MAX.
    #[arg(long, default_value = "1..3", value_parser = rstp_server::data::scene_family::parse_range)]
    boxes: [usize; 2],
    /// Probability that a box stands.
    #[arg(long, default_value_t = 0.3)]
    standing: f64,
    /// Fair (not hopeless) starts per scene.
    #[arg(long, default_value_t = 15)]
    starts: usize,
    /// Pool of starts (uniform over the navigable area) whose routes place boxes and make the start sets.
    #[arg(long, default_value_t = 300)]
    pool: usize,
    /// Scene name prefix (default: the output folder's name).
    #[arg(long)]
    prefix: Option<String>,
}

fn init_logging() {
    rstp_proto::logging::init("info,rumqttd=off");
}

fn main() -> ExitCode {
    init_logging();
    let cli = Cli::parse();
    match run(cli) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(2)
        }
    }
}

fn random_family(args: RandomArgs) -> Result<ExitCode> {
    use rstp_server::data::scene_family as family;
    let base = rstp_proto::Scene::load(&args.base)?;
    let mut settings = family::FamilySettings::new(args.count, args.seed);
    settings.boxes = args.boxes;
    settings.standing = args.standing;
    settings.starts = args.starts;
    settings.pool = args.pool;
    let prefix = match args.prefix {
        Some(p) => p,
        None => args.out.file_name().and_then(|n| n.to_str()).unwrap_or("random").to_string(),
    };
    let command = std::env::args().collect::<Vec<_>>().join(" ");
    let (routes, drawn) = family::draw_family(&base, &settings)?;
    let manifest = family::write_family(&base, &settings, routes.len(), &drawn, &args.out, &prefix, &command)?;
    let fair: usize = manifest.scenes.iter().map(|s| s.fair).sum();
    let hopeless: usize = manifest.scenes.iter().map(|s| s.hopeless).sum();
    let boxes: usize = manifest.scenes.iter().map(|s| s.boxes.len()).sum();
    println!(
        "wrote {} scenes ({boxes} boxes) to {}: {fair} fair starts, {hopeless} hopeless (flagged); {} routes in the pool",
        manifest.scenes.len(),
        args.out.display(),
        manifest.routes
    );
    Ok(ExitCode::SUCCESS)
}

fn datagen(args: DatagenArgs) -> Result<ExitCode> {
    use anyhow::Context;
    use rstp_server::data::datagen;
    if let Some(n) = args.threads {
        rayon::ThreadPoolBuilder::new().num_threads(n).build_global().context("thread pool")?;
    }
    let scene = rstp_proto::Scene::load(&args.scene)?;
    let mut exclude = Vec::new();
    for f in &args.exclude {
        exclude.extend(rstp_server::data::test_sets::load_poses(f)?);
    }
    let mut cfg = datagen::DatagenConfig::new(args.mode, args.count, args.seed);
    if args.map_clear {
        if !cfg.mode.has_box() {
            anyhow::bail!("--map-clear applies to the dynamic and scene-box modes (static demonstrations are always clear of the map)");
        }
        cfg = cfg.with_map_clear();
    }
    if args.yield_to_box {
        if !cfg.mode.has_box() {
            anyhow::bail!("--yield applies to the dynamic and scene-box modes (static demonstrations have no box to yield to)");
        }
        cfg = cfg.with_yield(datagen::YieldSettings::default());
    }
    let generator = datagen::Generator::new(&scene, cfg.clone(), exclude)?;
    let data = datagen::generate_with_bar(&generator)?;
    let command: Vec<String> = std::env::args().collect();
    let manifest = datagen::write(&args.out, &scene, &cfg, &data, &command.join(" "))?;
    if let Some(svg) = &args.svg {
        datagen::picture(&scene, &data.samples, 40).save(svg)?;
    }
    println!(
        "{} {} demonstrations in {:.1} s ({:.1}/min), {} attempts, kept {:.1}%, mean MPC solve {:.2} ms; failures: {:?}",
        manifest.count,
        serde_json::to_string(&manifest.mode)?.trim_matches('"'),
        data.wall_time_s,
        manifest.stats.get("demos_per_minute").copied().unwrap_or(0.0),
        manifest.attempts,
        100.0 * manifest.stats.get("kept_share").copied().unwrap_or(0.0),
        manifest.stats.get("mean_mpc_solve_ms").copied().unwrap_or(0.0),
        manifest.failures
    );
    Ok(ExitCode::SUCCESS)
}

fn plan(args: PlanArgs) -> Result<ExitCode> {
    use anyhow::{anyhow, Context};
    use rstp_server::pipeline::plan::{self as p, PlanReport, PlanSettings, RstpPlanner};
    let (scene_path, models) = match &args.track {
        Some(dir) => rstp_server::track::layout::scene_and_models(dir)?,
        None => (args.scene.clone().ok_or_else(|| anyhow!("pass --scene FILE or --track DIR"))?, args.models.clone()),
    };
    let scene = rstp_proto::Scene::load(&scene_path)?;
    rstp_proto::limits::check_scene_time("--t0", args.t0)?;
    let start = match &args.start {
        Some(s) => rstp_proto::Pose::parse_csv(s).map_err(|e| anyhow!("--start: {e}"))?,
        None => scene.start.ok_or_else(|| anyhow!("scene {} has no [start]; pass --start X,Y,YAW", scene.name))?,
    };
    let budget = args.budget_ms.map(|ms| std::time::Duration::from_secs_f64(ms / 1e3));
    let settings = PlanSettings { t0: args.t0, seed: args.seed, budget, ..args.pipeline.settings() };
    // Bad input is refused before the models are loaded.
    p::check_start(&scene, &start, settings.t0)?;
    let paths = p::resolve_models(&models, args.base.as_deref(), args.obstacle_model.as_deref())?;
    let sessions = args.sessions.unwrap_or_else(rstp_server::model::energy::default_sessions);
    let opts = rstp_server::model::energy::LoadOptions { intra_threads: args.threads, sessions, ..Default::default() };
    let mut planner = RstpPlanner::load(&paths, &opts, settings.ddim)?;
    let result = planner.plan(&scene, &start, &settings)?;
    let mut report = PlanReport::new(&planner, &scene, &start, &settings, &result);
    if args.explain {
        report.explain = Some(rstp_server::pipeline::explain::explain(&scene, &settings, &result)?);
    }
    if let Some(svg) = &args.svg {
        if let Some(dir) = svg.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        }
        p::picture(&scene, &start, settings.t0, &result).save(svg)?;
    }
    if let Some(path) = &args.record {
        rstp_server::record::record_plan(path, &scene, &start, &settings, &result, serde_json::to_value(&report)?)?;
    }
    // Written with error handling (a closed pipe is an error, not a panic).
    use std::io::Write as _;
    let mut out = std::io::stdout().lock();
    if args.json {
        writeln!(out, "{}", serde_json::to_string(&report)?).context("writing to stdout")?;
    } else {
        write!(out, "{}", report.to_text()).context("writing to stdout")?;
        if let Some(svg) = &args.svg {
            writeln!(out, "  picture:     {}", svg.display()).context("writing to stdout")?;
        }
    }
    Ok(ExitCode::SUCCESS)
}

fn run(cli: Cli) -> Result<ExitCode> {
    match cli.command {
        Command::Plan(args) => plan(args),
        Command::Eval(args) => {
            rstp_server::eval::cli::run_cli(&args)?;
            Ok(ExitCode::SUCCESS)
        }
        Command::Tables { command } => {
            println!("{}", rstp_server::eval::cli::run_tables(&command)?);
            Ok(ExitCode::SUCCESS)
        }
        Command::Gate { command } => {
            println!("{}", rstp_server::eval::quality_gate::run_cli(&command)?);
            Ok(ExitCode::SUCCESS)
        }
        Command::Track { command } => {
            println!("{}", rstp_server::track::run_cli(&command)?);
            Ok(ExitCode::SUCCESS)
        }
        Command::Datagen(args) => datagen(args),
        Command::Render(args) => {
            println!("{}", rstp_server::render::render_command(&args)?);
            Ok(ExitCode::SUCCESS)
        }
        Command::Demo(mut args) => {
            if let Some(dir) = args.track.take() {
                (args.scene, args.models) = rstp_server::track::layout::scene_and_models(&dir)?;
            }
            let (text, code) = rstp_server::service::demo::demo_command(&args)?;
            println!("{}", text.trim_end());
            Ok(ExitCode::from(code))
        }
        Command::Serve(mut args) => {
            if let Some(dir) = args.track.take() {
                let (scene, models) = rstp_server::track::layout::scene_and_models(&dir)?;
                (args.scene, args.models) = (Some(scene), models);
            }
            rstp_server::service::serve::serve_command(&args)?;
            Ok(ExitCode::SUCCESS)
        }
        Command::Testsets { scene, composed, n_all, n_comp, seed, out } => {
            use rstp_server::data::test_sets;
            let ss = rstp_proto::Scene::load(&scene)?;
            let cs = composed.iter().map(|p| rstp_proto::Scene::load(p)).collect::<Result<Vec<_>, _>>()?;
            std::fs::create_dir_all(&out)?;
            let d_a = test_sets::generate_d_a(&ss, n_all, seed, 0.05)?;
            d_a.save(&out.join("d_a.json"))?;
            let d_c = test_sets::select_d_c(&ss, &d_a, &cs, n_comp, seed + 1, &test_sets::ConflictSettings::default())?;
            d_c.save(&out.join("d_c.json"))?;
            println!("wrote {} ({} poses) and {} ({} poses)", out.join("d_a.json").display(), d_a.poses.len(), out.join("d_c.json").display(), d_c.poses.len());
            Ok(ExitCode::SUCCESS)
        }
        Command::Scene { command: SceneCommand::Random(args) } => random_family(args),
        Command::Scene { command: SceneCommand::Check { files, json } } => {
            let mut failed = false;
            for f in &files {
                match rstp_server::data::scene_check::check_scene(f) {
                    Ok(report) => {
                        if json {
                            println!("{}", serde_json::to_string(&report)?);
                        } else {
                            println!(
                                "{}: ok — scene {:?}, {} polygons, bounds x [{:.2}, {:.2}] y [{:.2}, {:.2}], {} moving obstacle(s)",
                                f.display(),
                                report.name,
                                report.polygons,
                                report.bounds[0],
                                report.bounds[2],
                                report.bounds[1],
                                report.bounds[3],
                                report.moving_obstacles
                            );
                            for w in &report.warnings {
                                println!("  warning: {w}");
                            }
                        }
                    }
                    Err(e) => {
                        failed = true;
                        if json {
                            println!("{}", serde_json::json!({"file": f.display().to_string(), "error": e.to_string()}));
                        } else {
                            eprintln!("{}: invalid — {e}", f.display());
                        }
                    }
                }
            }
            Ok(if failed { ExitCode::from(1) } else { ExitCode::SUCCESS })
        }
    }
}
