//! The `rstp-server eval` command line.

use super::{
    build_planner, run, select_starts, summarize, summary_markdown, table_markdown, to_csv, write_file, EvalConfig, EvalError,
    PlannerName, Summary, Tracker,
};
use crate::plan::{resolve_models, Weights};
use std::path::PathBuf;

/// Arguments of `rstp-server eval`.
#[derive(Debug, Clone, clap::Args)]
pub struct EvalArgs {
    /// Scene file (map, goal, moving boxes).
    #[arg(long)]
    pub scene: PathBuf,
    /// Start set (data/test_sets/d_a.json or d_c.json).
    #[arg(long)]
    pub starts: PathBuf,
    /// hybrid-astar (BLM), astar, mppi, rrtstar, bitstar, rstp, rstp-nsf, diffuser.
    #[arg(long)]
    pub planner: String,
    /// Evaluate a seeded subset of N starts (default: all).
    #[arg(long)]
    pub limit: Option<usize>,
    /// Seed of the subset, the planners' random draws and the localization noise.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Closed-loop tracker: mpc (the paper's MPC, reference tracking) or pure-pursuit (the car's).
    #[arg(long, default_value = "mpc")]
    pub tracker: String,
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
    #[arg(long)]
    pub baseline: Option<PathBuf>,
    /// OMPL planners' time budget per query (s).
    #[arg(long, default_value_t = 1.0)]
    pub ompl_budget: f64,
    /// Model bundles folder for rstp / rstp-nsf (stm + dym).
    #[arg(long, default_value = crate::plan::DEFAULT_MODELS_DIR)]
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
    /// Composition rule for rstp: shared (the paper), per-model or sum.
    #[arg(long, default_value = "shared")]
    pub rule: String,
    /// W_BASE,W_OBS composition weights for rstp.
    #[arg(long, default_value = "1,1", allow_hyphen_values = true)]
    pub weights: String,
    /// Tracking threads (0: all cores).
    #[arg(long, default_value_t = 0)]
    pub threads: usize,
}

/// Runs the command: prints the Markdown summary on stdout, writes the requested files.
pub fn run_cli(args: &EvalArgs) -> Result<Summary, EvalError> {
    let planner: PlannerName = args.planner.parse()?;
    let tracker: Tracker = args.tracker.parse()?;
    let scene = rstp_proto::Scene::load(&args.scene).map_err(|e| EvalError::Scene(e.to_string()))?;
    let set = crate::test_sets::TestSet::load(&args.starts)
        .map_err(|e| EvalError::Io { path: args.starts.display().to_string(), why: e.to_string() })?;
    let starts = select_starts(&set.poses, args.limit, args.seed);
    let mut cfg = EvalConfig::new(planner, tracker);
    cfg.seed = args.seed;
    cfg.noise = args.noise;
    cfg.threads = args.threads;
    cfg.ompl.time_budget_s = args.ompl_budget;
    cfg.plan.rule = args.rule.parse().map_err(|e: String| EvalError::Planner { planner: planner.name().into(), why: e })?;
    cfg.plan.weights = args.weights.parse::<Weights>().map_err(|e| EvalError::Planner { planner: planner.name().into(), why: e })?;
    if matches!(planner, PlannerName::Rstp | PlannerName::RstpNsf) {
        let paths = resolve_models(&args.models, args.base.as_deref(), args.obstacle_model.as_deref())
            .map_err(|e| EvalError::Planner { planner: planner.name().into(), why: e.to_string() })?;
        cfg.models.rstp = Some(paths);
    }
    cfg.models.diffuser = args.diffuser.clone();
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
        if bar.is_hidden() && (n % step == 0 || n == total) {
            tracing::info!(phase, done = n, of = total, elapsed_s = bar.elapsed().as_secs(), "eval progress");
        }
    };
    let records = run(&scene, &starts, built.as_ref(), &cfg, &progress)?;
    bar.finish_and_clear();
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

/// `rstp-server tables ...`.
#[derive(Debug, Clone, clap::Subcommand)]
pub enum TablesCommand {
    /// Table II: eval summaries side by side, M.RP against Hybrid A*.
    Table2(Table2Args),
}

/// Runs a `tables` command; returns the Markdown it printed.
pub fn run_tables(cmd: &TablesCommand) -> Result<String, EvalError> {
    match cmd {
        TablesCommand::Table2(a) => table2(a),
    }
}
