//! The `rstp-server eval` command line.

use super::{
    build_planner, run, select_starts, summarize, summary_markdown, table_markdown, to_csv, write_file, EvalConfig, EvalError,
    PlannerName, Summary, Tracker,
};
use crate::pipeline::plan::resolve_models;
use std::path::PathBuf;

/// Arguments of `rstp-server eval`.
#[derive(Debug, Clone, clap::Args)]
pub struct EvalArgs {
    /// Scene file (map, goal, moving boxes).
    #[arg(long, required_unless_present_any = ["scenes", "track"], conflicts_with = "scenes")]
    pub scene: Option<PathBuf>,
    /// Start set (data/test_sets/d_a.json or d_c.json).
    #[arg(long, required_unless_present_any = ["scenes", "track"], conflicts_with = "scenes")]
    pub starts: Option<PathBuf>,
    /// A track folder made by `rstp-server track new`: its scene, its models and (unless --starts
    /// is given) its start set starts/d_a.json.
    #[arg(long, conflicts_with_all = ["scene", "scenes", "models"])]
    pub track: Option<PathBuf>,
    /// A scene family instead: a folder of scene files NAME.toml, each with its start set
    /// NAME.starts.json; summarised per scene and overall over the fair starts (`--limit` per scene).
    #[arg(long)]
    pub scenes: Option<PathBuf>,
    /// The planner (hybrid-astar is the paper's BLM baseline).
    #[arg(long, value_enum)]
    pub planner: PlannerName,
    /// Evaluate a seeded subset of N starts (default: all).
    #[arg(long)]
    pub limit: Option<usize>,
    /// Seed of the subset, the planners' random draws and the localization noise.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Closed-loop tracker: mpc (the paper's MPC, reference tracking) or pure-pursuit (the car's).
    #[arg(long, value_enum, default_value_t = Tracker::Mpc)]
    pub tracker: Tracker,
    /// Localization noise of the simulated car under pure pursuit (m and rad).
    #[arg(long, default_value_t = 0.0)]
    pub noise: f64,
    /// Write the summary (JSON: f_rate, c_rate, ct_s, tracking_error_m, n, ...).
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Write the Markdown summary table.
    #[arg(long)]
    pub md: Option<PathBuf>,
    /// Write the per-start records (CSV).
    #[arg(long)]
    pub csv: Option<PathBuf>,
    /// The Hybrid A* summary (an earlier `eval --json`) for M.RP.
    #[arg(long, conflicts_with = "scenes")]
    pub baseline: Option<PathBuf>,
    /// OMPL planners' time budget per query (s).
    #[arg(long, default_value_t = 1.0)]
    pub ompl_budget: f64,
    /// Model bundles folder for rstp / rstp-nsf (stm + dym).
    #[arg(long, default_value = crate::pipeline::plan::DEFAULT_MODELS_DIR)]
    pub models: PathBuf,
    /// The base (StM) bundle (overrides --models).
    #[arg(long)]
    pub base: Option<PathBuf>,
    /// The obstacle-conditioned (DyM) bundle (overrides --models).
    #[arg(long)]
    pub obstacle_model: Option<PathBuf>,
    /// The plain Diffuser's bundle (for --planner diffuser).
    #[arg(long)]
    pub diffuser: Option<PathBuf>,
    /// RSTP's pipeline (rstp-nsf: with the filter off).
    #[command(flatten)]
    pub pipeline: crate::cli::pipeline::PipelineArgs,
    /// Tracking threads (0: all cores).
    #[arg(long, default_value_t = 0)]
    pub threads: usize,
    /// RSTP's wall-clock budget per request (ms), as `serve --budget-ms` gives it: the best
    /// acceptable plan found by then, or stop (default: none, so the results do not depend on
    /// the machine's speed).
    #[arg(long, value_parser = positive_ms)]
    pub budget_ms: Option<f64>,
    /// Requests per start: where one stops, the car (standing at the start) asks again 0.2 s
    /// later, as under `serve`; the start fails when all of them stop (C.T: from the first
    /// request to the last answer).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u16).range(1..=100))]
    pub requests: u16,
    /// Record the evaluation to this MCAP file (docs/foxglove.md): every request as `plan
    /// --record` records one (RSTP: the candidates by verdict, the boxes, the stage trace; other
    /// planners: the plan) and the tracked run of the car, start k at k × 60 s of the recording.
    #[arg(long, value_name = "FILE.mcap", conflicts_with = "scenes")]
    pub record: Option<PathBuf>,
}

/// A budget in ms: a finite number > 0.
pub fn positive_ms(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if v.is_finite() && v > 0.0 && v <= 3.6e6 => Ok(v),
        Ok(v) => Err(format!("the budget must be a number of milliseconds in (0, 3600000], got {v}")),
        Err(e) => Err(format!("not a number of milliseconds: {e}")),
    }
}

/// The run's settings from the flags (shared by one scene and a scene family).
fn eval_config(args: &EvalArgs) -> Result<EvalConfig, EvalError> {
    let planner = args.planner;
    let mut cfg = EvalConfig::new(planner, args.tracker);
    cfg.seed = args.seed;
    cfg.noise = args.noise;
    cfg.threads = args.threads;
    cfg.ompl.time_budget_s = args.ompl_budget;
    cfg.plan = args.pipeline.settings();
    cfg.plan.budget = args.budget_ms.map(|ms| std::time::Duration::from_secs_f64(ms / 1e3));
    cfg.requests = usize::from(args.requests);
    if matches!(planner, PlannerName::Rstp | PlannerName::RstpNsf) {
        let paths = resolve_models(&args.models, args.base.as_deref(), args.obstacle_model.as_deref())
            .map_err(|e| EvalError::Planner { planner: planner.name().into(), why: e.to_string() })?;
        cfg.models.rstp = Some(paths);
    }
    cfg.models.diffuser = args.diffuser.clone();
    Ok(cfg)
}

/// Runs the command: prints the Markdown summary on stdout, writes the requested files. With
/// `--scenes DIR`, the scene family's report ([`super::family`]); it returns the summary of the
/// family's fair starts.
pub fn run_cli(args: &EvalArgs) -> Result<Summary, EvalError> {
    if let Some(dir) = &args.track {
        let track = crate::track::Track::open(dir).map_err(|e| EvalError::Scene(e.to_string()))?;
        let mut args = args.clone();
        args.track = None;
        args.scene = Some(track.scene());
        args.models = track.models();
        args.starts = args.starts.or_else(|| Some(track.starts()));
        return run_cli(&args);
    }
    let mut cfg = eval_config(args)?;
    if let Some(dir) = &args.scenes {
        return super::family::run_cli(args, dir, &cfg);
    }
    let (Some(scene_path), Some(starts_path)) = (&args.scene, &args.starts) else {
        return Err(EvalError::Scene("pass --scene FILE and --starts FILE, or --scenes DIR".into()));
    };
    let (planner, tracker) = (args.planner, args.tracker);
    let scene = rstp_proto::Scene::load(scene_path).map_err(|e| EvalError::Scene(e.to_string()))?;
    let set = crate::data::test_sets::TestSet::load(starts_path)
        .map_err(|e| EvalError::Io { path: starts_path.display().to_string(), why: e.to_string() })?;
    let starts = select_starts(&set.poses, args.limit, args.seed);
    let baseline: Option<Summary> = match &args.baseline {
        Some(p) => {
            let text = std::fs::read_to_string(p).map_err(|e| EvalError::Io { path: p.display().to_string(), why: e.to_string() })?;
            Some(serde_json::from_str(&text).map_err(|e| EvalError::Io { path: p.display().to_string(), why: e.to_string() })?)
        }
        None => None,
    };
    let built = build_planner(&scene, &cfg)?;
    tracing::info!(planner = planner.name(), scene = %scene.name, starts = starts.len(), of = set.poses.len(), tracker = tracker.name(), "eval");
    let bar = indicatif::ProgressBar::new(starts.len() as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{elapsed_precise} {msg:6} [{bar:40}] {pos}/{len} starts ({per_sec}, eta {eta})")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let total = starts.len();
    let step = (total / 10).max(1);
    let progress = |phase: &str, n: usize| {
        if bar.message() != phase {
            bar.set_message(phase.to_string());
            bar.reset();
        }
        bar.set_position(n as u64);
        if bar.is_hidden() && (n.is_multiple_of(step) || n == total) {
            tracing::info!(phase, done = n, of = total, elapsed_s = bar.elapsed().as_secs(), "eval progress");
        }
    };
    // Opened last, so that its first message is the map (the clock of `render --at`).
    let recording = match &args.record {
        Some(p) => Some(
            rstp_proto::record::Recording::open(Some(p)).map_err(|e| EvalError::Io { path: p.display().to_string(), why: e.to_string() })?,
        ),
        None => None,
    };
    cfg.record = recording.as_ref().and_then(rstp_proto::record::Recording::recorder);
    let records = run(&scene, &starts, built.as_ref(), &cfg, &progress);
    bar.finish_and_clear();
    cfg.record = None;
    if let Some(recording) = recording {
        // A recording that could not be written is logged; the evaluation's results stand.
        if let Err(e) = recording.finish() {
            tracing::error!(error = %e, "the recording is incomplete");
        }
    }
    let records = records?;
    let summary = summarize(&records, planner, &scene.name, &set.name, &cfg, args.limit);
    let md = summary_markdown(&summary, baseline.as_ref());
    if let Some(p) = &args.csv {
        write_file(p, &to_csv(planner.name(), &records))?;
    }
    if let Some(p) = &args.json {
        let text = serde_json::to_string_pretty(&summary).map_err(|e| EvalError::Io { path: p.display().to_string(), why: e.to_string() })?;
        write_file(p, &(text + "\n"))?;
    }
    if let Some(p) = &args.md {
        write_file(p, &md)?;
    }
    print!("{md}");
    Ok(summary)
}

/// Arguments of `rstp-server tables table2`: merge eval summaries into the Table II layout.
#[derive(Debug, Clone, clap::Args)]
pub struct Table2Args {
    /// `eval --json` summaries, one per planner (the hybrid-astar one gives M.RP).
    #[arg(required = true)]
    pub summaries: Vec<PathBuf>,
    #[arg(long)]
    pub md: Option<PathBuf>,
}

/// Merges summaries into one Markdown table (M.RP against the hybrid-astar row if present).
pub fn table2(args: &Table2Args) -> Result<String, EvalError> {
    let mut rows = Vec::new();
    for p in &args.summaries {
        let text = std::fs::read_to_string(p).map_err(|e| EvalError::Io { path: p.display().to_string(), why: e.to_string() })?;
        let s: Summary = serde_json::from_str(&text).map_err(|e| EvalError::Io { path: p.display().to_string(), why: e.to_string() })?;
        rows.push(s);
    }
    let blm = rows.iter().find(|s| s.planner == PlannerName::HybridAStar.name()).cloned();
    let md = table_markdown(&rows, blm.as_ref());
    if let Some(p) = &args.md {
        write_file(p, &md)?;
    }
    Ok(md)
}

/// Where the RSTP bundles are (shared by the table commands).
#[derive(Debug, Clone, clap::Args)]
pub struct ModelArgs {
    /// Model bundles folder (stm + dym).
    #[arg(long, default_value = crate::pipeline::plan::DEFAULT_MODELS_DIR)]
    pub models: PathBuf,
    /// The base (StM) bundle (overrides --models).
    #[arg(long)]
    pub base: Option<PathBuf>,
    /// The obstacle-conditioned (DyM) bundle (overrides --models).
    #[arg(long)]
    pub obstacle_model: Option<PathBuf>,
}

impl ModelArgs {
    fn paths(&self) -> Result<crate::pipeline::plan::ModelPaths, EvalError> {
        resolve_models(&self.models, self.base.as_deref(), self.obstacle_model.as_deref())
            .map_err(|e| EvalError::Planner { planner: "rstp".into(), why: e.to_string() })
    }
}

/// Arguments of `rstp-server tables table3`.
#[derive(Debug, Clone, clap::Args)]
pub struct Table3Args {
    /// Composed scenes.
    #[arg(long, default_values = ["scenes/cs1.toml", "scenes/cs2.toml"])]
    pub scenes: Vec<PathBuf>,
    #[arg(long, default_value = "data/test_sets/d_c.json")]
    pub starts: PathBuf,
    #[arg(long)]
    pub limit: Option<usize>,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Composition rule: shared (the paper's eq., base weight 1) or sum (base weight applies).
    #[arg(long, default_value = "shared")]
    pub rule: String,
    /// The unconditional weight (rule sum only; the paper: 5).
    #[arg(long, default_value_t = 1.0)]
    pub base_weight: f32,
    #[command(flatten)]
    pub models: ModelArgs,
    #[arg(long)]
    pub md: Option<PathBuf>,
    #[arg(long)]
    pub json: Option<PathBuf>,
}

/// Arguments of `rstp-server tables table4`.
#[derive(Debug, Clone, clap::Args)]
pub struct Table4Args {
    #[arg(long, default_values = ["scenes/cs1.toml", "scenes/cs2.toml"])]
    pub scenes: Vec<PathBuf>,
    /// The planner (rstp, the paper's; any eval planner works).
    #[arg(long, default_value = "rstp")]
    pub planner: String,
    /// Localization noise of the simulated car (m and rad).
    #[arg(long, default_value_t = 0.01)]
    pub noise: f64,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[command(flatten)]
    pub models: ModelArgs,
    #[arg(long)]
    pub md: Option<PathBuf>,
    #[arg(long)]
    pub json: Option<PathBuf>,
}

/// Arguments of `rstp-server tables figures`.
#[derive(Debug, Clone, clap::Args)]
pub struct FiguresArgs {
    /// Output folder of the SVGs.
    #[arg(long, default_value = "docs/figures")]
    pub out: PathBuf,
    /// Scene of the trajectories figure.
    #[arg(long, default_value = "scenes/ss.toml")]
    pub scene: PathBuf,
    /// Scene of the yaw-rate figure (composed).
    #[arg(long, default_value = "scenes/cs1.toml")]
    pub composed: PathBuf,
    /// Start X,Y,YAW of both (default: the scene's start).
    #[arg(long, allow_hyphen_values = true)]
    pub start: Option<String>,
    /// Planners drawn in the trajectories figure.
    #[arg(long, value_delimiter = ',', default_value = "hybrid-astar,astar,mppi,rrtstar,bitstar,rstp")]
    pub planners: Vec<String>,
    /// Per-start CSVs of eval runs for the planning-time histogram.
    #[arg(long)]
    pub csv: Vec<PathBuf>,
    #[arg(long, default_value_t = 1.0)]
    pub ompl_budget: f64,
    #[command(flatten)]
    pub models: ModelArgs,
    /// The plain Diffuser's bundle (for `diffuser` in --planners).
    #[arg(long)]
    pub diffuser: Option<PathBuf>,
}

/// `rstp-server tables ...`.
#[derive(Debug, Clone, clap::Subcommand)]
pub enum TablesCommand {
    /// Table II: eval summaries side by side, M.RP against Hybrid A*.
    Table2(Table2Args),
    /// Table III: composition weight sweep on D_C (F.Rate, computation time).
    Table3(Table3Args),
    /// Table IV: clearance along pure-pursuit runs with localization noise, three starts per scene.
    Table4(Table4Args),
    /// Figures: yaw-rate profiles per composition rule, planning-time histogram, trajectories.
    Figures(FiguresArgs),
}

fn load_scene(p: &std::path::Path) -> Result<rstp_proto::Scene, EvalError> {
    rstp_proto::Scene::load(p).map_err(|e| EvalError::Scene(e.to_string()))
}

fn json_out<T: serde::Serialize>(path: &Option<PathBuf>, v: &T) -> Result<(), EvalError> {
    if let Some(p) = path {
        let text = serde_json::to_string_pretty(v).map_err(|e| EvalError::Io { path: p.display().to_string(), why: e.to_string() })?;
        write_file(p, &(text + "\n"))?;
    }
    Ok(())
}

fn table3_cli(a: &Table3Args) -> Result<String, EvalError> {
    use super::tables::{table3_markdown, table3_rows, Base};
    let paths = a.models.paths()?;
    let set = crate::data::test_sets::TestSet::load(&a.starts).map_err(|e| EvalError::Io { path: a.starts.display().to_string(), why: e.to_string() })?;
    let starts: Vec<rstp_proto::Pose> = select_starts(&set.poses, a.limit, a.seed).iter().map(|s| s.pose).collect();
    let settings = crate::pipeline::plan::PlanSettings {
        seed: a.seed,
        rule: a.rule.parse().map_err(|e: String| EvalError::Planner { planner: "rstp".into(), why: e })?,
        ..Default::default()
    };
    let opts = crate::model::energy::LoadOptions { intra_threads: 1, sessions: crate::model::energy::default_sessions(), ..Default::default() };
    let mut rows = Vec::new();
    let total = (a.scenes.len() * 2 * 4 * starts.len()) as u64;
    let bar = indicatif::ProgressBar::new(total);
    let mut offset = 0u64;
    for sp in &a.scenes {
        let scene = load_scene(sp)?;
        for base in [Base::UncondDynamic, Base::UncondStatic] {
            let o = offset;
            rows.extend(table3_rows(&scene, &starts, &paths, base, &settings, a.base_weight, &opts, &|n| {
                bar.set_position(o + n as u64);
                if bar.is_hidden() && n % 20 == 0 {
                    tracing::info!(done = o + n as u64, of = total, "table3 progress");
                }
            })?);
            offset += 4 * starts.len() as u64;
        }
    }
    bar.finish_and_clear();
    let md = table3_markdown(&rows);
    if let Some(p) = &a.md {
        write_file(p, &md)?;
    }
    json_out(&a.json, &rows)?;
    Ok(md)
}

fn table4_cli(a: &Table4Args) -> Result<String, EvalError> {
    use super::tables::{table4_markdown, table4_rows, TABLE4_STARTS};
    let planner: PlannerName = a.planner.parse()?;
    let mut rows = Vec::new();
    for (k, sp) in a.scenes.iter().enumerate() {
        let scene = load_scene(sp)?;
        let starts = TABLE4_STARTS.iter().find(|(n, _)| *n == scene.name).map(|(_, s)| *s).unwrap_or(TABLE4_STARTS[k.min(1)].1);
        let mut cfg = EvalConfig::new(planner, Tracker::PurePursuit);
        cfg.seed = a.seed;
        if matches!(planner, PlannerName::Rstp | PlannerName::RstpNsf) {
            cfg.models.rstp = Some(a.models.paths()?);
        }
        let built = build_planner(&scene, &cfg)?;
        rows.extend(table4_rows(&scene, built.as_ref(), &starts, a.noise, a.seed)?);
    }
    let md = table4_markdown(&rows);
    if let Some(p) = &a.md {
        write_file(p, &md)?;
    }
    json_out(&a.json, &rows)?;
    Ok(md)
}

/// The `ct_s` column of a per-start CSV written by `eval --csv`.
fn csv_times(p: &std::path::Path) -> Result<(String, Vec<f64>), EvalError> {
    let text = std::fs::read_to_string(p).map_err(|e| EvalError::Io { path: p.display().to_string(), why: e.to_string() })?;
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap_or("").split(',').collect();
    let col = header.iter().position(|h| *h == "ct_s").ok_or_else(|| EvalError::Io { path: p.display().to_string(), why: "no ct_s column".into() })?;
    let mut name = String::new();
    let mut v = Vec::new();
    for l in lines {
        // ct_s comes before any quoted field except `failure`; split respecting quotes.
        let mut fields = Vec::new();
        let (mut cur, mut quoted) = (String::new(), false);
        for ch in l.chars() {
            match ch {
                '"' => quoted = !quoted,
                ',' if !quoted => fields.push(std::mem::take(&mut cur)),
                c => cur.push(c),
            }
        }
        fields.push(cur);
        if name.is_empty() {
            name = fields.first().cloned().unwrap_or_default();
        }
        if let Some(x) = fields.get(col).and_then(|f| f.parse::<f64>().ok()) {
            v.push(x);
        }
    }
    Ok((name, v))
}

fn figures_cli(a: &FiguresArgs) -> Result<String, EvalError> {
    use super::tables::{histogram, trajectories_figure, yaw_rate_figure};
    let mut notes = Vec::new();
    let scene = load_scene(&a.scene)?;
    let start = match &a.start {
        Some(s) => rstp_proto::Pose::parse_csv(s).map_err(|e| EvalError::Scene(format!("--start: {e}")))?,
        None => scene.start.ok_or_else(|| EvalError::Scene(format!("scene {} has no [start]; pass --start", scene.name)))?,
    };
    let models = a.models.paths().ok();
    let mut cfg = EvalConfig::new(PlannerName::HybridAStar, Tracker::Mpc);
    cfg.ompl.time_budget_s = a.ompl_budget;
    cfg.models.rstp = models.clone();
    cfg.models.diffuser = a.diffuser.clone();
    let planners = a.planners.iter().map(|p| p.parse::<PlannerName>()).collect::<Result<Vec<_>, _>>()?;
    let (pic, n) = trajectories_figure(&scene, &start, &cfg, &planners)?;
    let path = a.out.join(format!("trajectories_{}.svg", scene.name));
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(|e| EvalError::Io { path: dir.display().to_string(), why: e.to_string() })?;
    }
    pic.save(&path).map_err(|e| EvalError::Io { path: path.display().to_string(), why: e.to_string() })?;
    notes.push(format!("{}: {}", path.display(), n.join("; ")));
    if !a.csv.is_empty() {
        let samples = a.csv.iter().map(|p| csv_times(p)).collect::<Result<Vec<_>, _>>()?;
        let svg = histogram("Planning time per start", "computation time (s)", &samples, 24);
        let p = a.out.join("planning_time_histogram.svg");
        write_file(&p, &svg)?;
        notes.push(format!("{}: {} planners", p.display(), samples.len()));
    }
    match &models {
        Some(m) => {
            let composed = load_scene(&a.composed)?;
            let cstart = composed.start.unwrap_or(start);
            let opts = crate::model::energy::LoadOptions { intra_threads: 1, sessions: crate::model::energy::default_sessions(), ..Default::default() };
            let svg = yaw_rate_figure(&composed, &cstart, m, &crate::pipeline::plan::PlanSettings::default(), &opts)?;
            let p = a.out.join(format!("yaw_rate_{}.svg", composed.name));
            write_file(&p, &svg)?;
            notes.push(format!("{}: shared / per_model / sum", p.display()));
        }
        None => notes.push("yaw-rate figure: no model bundles (needs stm + dym)".into()),
    }
    Ok(notes.join("\n"))
}

/// Runs a `tables` command; returns the Markdown (or notes) it printed.
pub fn run_tables(cmd: &TablesCommand) -> Result<String, EvalError> {
    match cmd {
        TablesCommand::Table2(a) => table2(a),
        TablesCommand::Table3(a) => table3_cli(a),
        TablesCommand::Table4(a) => table4_cli(a),
        TablesCommand::Figures(a) => figures_cli(a),
    }
}
