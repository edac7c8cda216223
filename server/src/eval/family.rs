//! `rstp-server eval --scenes DIR`: one planner over a scene family, summarised per scene and
//! overall.
//!
//! A scene family is a folder of scene files `NAME.toml`, each with its start set
//! `NAME.starts.json` beside it (a [`TestSet`]; other files, such as the generator's
//! `manifest.json`, are ignored). The scenes run in file-name order; each gets its own planner
//! ([`build_planner`] depends on the scene) and the same settings (`--limit` is per scene).
//!
//! Every metric is over the **fair** starts: a start the set flags as physically hopeless
//! ([`TestSet::hopeless_reason`]) is counted apart, with how many of those failed or collided.
//! F.Rate and C.Rate are [`summarize`]'s; the computation time is given by its nearest-rank
//! percentiles ([`rstp_proto::stats::percentile`]) and mean; each accepted plan is counted under
//! one [`Source`], the most classical stage in its lineage.

use super::cli::EvalArgs;
use super::{
    build_planner, csv_field, reason_key, run, select_starts, summarize, to_csv, write_file, EvalConfig, EvalError, PlannerName,
    Start, StartRecord, Stats, Summary,
};
use crate::data::test_sets::TestSet;
use rstp_proto::stats::percentile;
use rstp_proto::Scene;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// Where an accepted plan comes from: the most classical stage in its lineage (escape > wait >
/// splice > route > retime > fit > the sample itself).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Source {
    /// A sample as the sampler and the refinement stages left it (or a classical planner's plan).
    Sample,
    /// A sample's kinematic fit.
    Fit,
    /// A retimed sample or fit.
    Retime,
    /// A start splice of a sample or fit.
    Splice,
    /// A sample warm-started from a Hybrid A* route around the standing boxes (or its fit or
    /// retiming): the models' trajectory along a classical route (`crate::pipeline::route`).
    Route,
    /// A plan that begins with an escape from a moving box's way.
    Escape,
    /// A plan that begins with a wait at the start.
    Wait,
}

impl Source {
    /// The table's column order.
    pub const ALL: [Source; 7] = [Source::Sample, Source::Fit, Source::Retime, Source::Route, Source::Splice, Source::Escape, Source::Wait];

    pub fn name(self) -> &'static str {
        match self {
            Source::Sample => "sample",
            Source::Fit => "fit",
            Source::Retime => "retime",
            Source::Splice => "splice",
            Source::Route => "route",
            Source::Escape => "escape",
            Source::Wait => "wait",
        }
    }

    /// Whether the plan's path is the models' (a sample, its fit, or a retiming of either).
    pub fn learned(self) -> bool {
        matches!(self, Source::Sample | Source::Fit | Source::Retime)
    }
}

/// The one source of a record's plan (meaningful for planned records).
pub fn source(r: &StartRecord) -> Source {
    if r.plan_from_escape {
        Source::Escape
    } else if r.plan_from_wait {
        Source::Wait
    } else if r.plan_from_splice {
        Source::Splice
    } else if r.plan_from_route {
        Source::Route
    } else if r.plan_from_retime {
        Source::Retime
    } else if r.plan_from_fit {
        Source::Fit
    } else {
        Source::Sample
    }
}

/// Accepted plans per [`Source`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct SourceCounts {
    pub sample: usize,
    pub fit: usize,
    pub retime: usize,
    pub splice: usize,
    /// Absent from summaries written before the route warm start.
    #[serde(default)]
    pub route: usize,
    pub escape: usize,
    pub wait: usize,
}

impl SourceCounts {
    pub fn get(&self, s: Source) -> usize {
        match s {
            Source::Sample => self.sample,
            Source::Fit => self.fit,
            Source::Retime => self.retime,
            Source::Splice => self.splice,
            Source::Route => self.route,
            Source::Escape => self.escape,
            Source::Wait => self.wait,
        }
    }

    fn add(&mut self, s: Source) {
        let c = match s {
            Source::Sample => &mut self.sample,
            Source::Fit => &mut self.fit,
            Source::Retime => &mut self.retime,
            Source::Splice => &mut self.splice,
            Source::Route => &mut self.route,
            Source::Escape => &mut self.escape,
            Source::Wait => &mut self.wait,
        };
        *c += 1;
    }
}

/// The hopeless starts of a group, counted apart from the metrics.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct HopelessCounts {
    pub n: usize,
    /// Of them, planning failures.
    pub failures: usize,
    /// Of them, tracked plans that collided.
    pub collisions: usize,
}

/// One scene's (or the whole family's) summary over its fair starts.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GroupSummary {
    /// The scene (its file name without `.toml`), or `all`.
    pub scene: String,
    /// The scene's moving boxes (`None` for `all`).
    pub boxes: Option<usize>,
    /// Fair starts.
    pub n: usize,
    pub failures: usize,
    pub collisions: usize,
    /// failures / n (`None` without fair starts).
    pub f_rate: Option<f64>,
    /// (failures + collisions) / n.
    pub c_rate: Option<f64>,
    /// Computation time (s, failures included): nearest-rank p50, p95, the max and the mean.
    pub ct_p50_s: Option<f64>,
    pub ct_p95_s: Option<f64>,
    pub ct_max_s: Option<f64>,
    pub ct_mean_s: Option<f64>,
    /// Accepted plans (n − failures) and how they split by source.
    pub planned: usize,
    pub sources: SourceCounts,
    /// (sample + fit + retime) / planned.
    pub learned_share: Option<f64>,
    /// Accepted plans that are a candidate's tracking compensation (`crate::pipeline::compensate`),
    /// counted under that candidate's source too. Absent from summaries written before it.
    #[serde(default)]
    pub compensated: usize,
    /// Planning failures by reason (first words of the message).
    pub failure_reasons: BTreeMap<String, usize>,
    pub tracked: usize,
    /// The least clearance (m) any tracked run kept.
    pub min_tracking_clearance_m: Option<f64>,
    pub hopeless: HopelessCounts,
}

/// The `--json` of `eval --scenes`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FamilySummary {
    /// The folder's name.
    pub family: String,
    pub planner: String,
    pub label: String,
    pub tracker: String,
    pub noise: f64,
    pub seed: u64,
    /// Starts per scene at most.
    pub limit: Option<usize>,
    /// RSTP's stages switched away from their defaults (`None` for the other planners).
    pub pipeline: Option<String>,
    pub overall: GroupSummary,
    pub scenes: Vec<GroupSummary>,
}

/// One start's record with its scene.
#[derive(Debug, Clone)]
pub struct FamilyRecord {
    pub scene: String,
    /// Why the start is hopeless (`None`: a fair start).
    pub hopeless: Option<String>,
    pub record: StartRecord,
}

/// A scene of the family, loaded with its (selected) starts.
#[derive(Debug, Clone)]
pub struct FamilyScene {
    /// The file name without `.toml`.
    pub name: String,
    pub scene: Scene,
    pub set: TestSet,
    pub starts: Vec<Start>,
}

fn io_err(path: &Path, why: impl Into<String>) -> EvalError {
    EvalError::Io { path: path.display().to_string(), why: why.into() }
}

/// The scene files of `dir` (`*.toml`, in file-name order) with their start sets; an error names
/// the folder without scenes or the missing start set.
pub fn list_scenes(dir: &Path) -> Result<Vec<(String, PathBuf, PathBuf)>, EvalError> {
    let entries = std::fs::read_dir(dir).map_err(|e| io_err(dir, e.to_string()))?;
    let mut files = Vec::new();
    for e in entries {
        let path = e.map_err(|e| io_err(dir, e.to_string()))?.path();
        if path.is_file() && path.extension().is_some_and(|x| x == "toml") {
            files.push(path);
        }
    }
    files.sort();
    if files.is_empty() {
        return Err(io_err(dir, "no scene files (*.toml) in the scene family's folder"));
    }
    files
        .into_iter()
        .map(|scene| {
            let name = scene.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
            let starts = scene.with_file_name(format!("{name}.starts.json"));
            if !starts.is_file() {
                return Err(io_err(&starts, format!("missing: the start set of scene {}", scene.display())));
            }
            Ok((name, scene, starts))
        })
        .collect()
}

/// Loads every scene of `dir` and its starts (`limit` of them per scene, drawn with `seed`).
pub fn load_family(dir: &Path, limit: Option<usize>, seed: u64) -> Result<Vec<FamilyScene>, EvalError> {
    list_scenes(dir)?
        .into_iter()
        .map(|(name, scene_path, starts_path)| {
            let scene = Scene::load(&scene_path).map_err(|e| io_err(&scene_path, e.to_string()))?;
            let set = TestSet::load(&starts_path).map_err(|e| io_err(&starts_path, e.to_string()))?;
            if set.poses.is_empty() {
                return Err(io_err(&starts_path, "the start set is empty"));
            }
            let starts = select_starts(&set.poses, limit, seed);
            Ok(FamilyScene { name, scene, set, starts })
        })
        .collect()
}

/// Runs `cfg`'s planner over every scene (a planner built per scene); `progress(scene, phase,
/// done)` counts the family's steps, two per start (planned, tracked), scene after scene.
pub fn evaluate(
    family: &[FamilyScene],
    cfg: &EvalConfig,
    progress: &(dyn Fn(&str, &str, usize) + Sync),
) -> Result<Vec<FamilyRecord>, EvalError> {
    let mut out = Vec::new();
    let mut offset = 0;
    for fs in family {
        let planner = build_planner(&fs.scene, cfg)?;
        let len = fs.starts.len();
        let scene_progress = |phase: &str, n: usize| {
            let done = offset + if phase == "track" { len + n } else { n };
            progress(&fs.name, phase, done);
        };
        let records = run(&fs.scene, &fs.starts, planner.as_ref(), cfg, &scene_progress)?;
        out.extend(records.into_iter().map(|record| FamilyRecord {
            scene: fs.name.clone(),
            hopeless: fs.set.hopeless_reason(record.index).map(str::to_string),
            record,
        }));
        offset += 2 * len;
    }
    Ok(out)
}

fn finite(v: f64) -> Option<f64> {
    v.is_finite().then_some(v)
}

/// The summary of `records` (of one scene, or all) over the fair ones; the hopeless apart.
pub fn group(scene: &str, boxes: Option<usize>, records: &[&FamilyRecord]) -> GroupSummary {
    let (hopeless, fair): (Vec<&StartRecord>, Vec<&StartRecord>) = {
        let (h, f): (Vec<&&FamilyRecord>, Vec<&&FamilyRecord>) = records.iter().partition(|r| r.hopeless.is_some());
        (h.into_iter().map(|r| &r.record).collect(), f.into_iter().map(|r| &r.record).collect())
    };
    let n = fair.len();
    let failures = fair.iter().filter(|r| !r.planned).count();
    let collisions = fair.iter().filter(|r| r.planned && r.tracking_collision).count();
    let rate = |k: usize| (n > 0).then(|| k as f64 / n as f64);
    let ct: Vec<f64> = fair.iter().map(|r| r.ct_s).filter(|t| t.is_finite()).collect();
    let mut sources = SourceCounts::default();
    for r in fair.iter().filter(|r| r.planned) {
        sources.add(source(r));
    }
    let planned = n - failures;
    let learned: usize = Source::ALL.iter().filter(|s| s.learned()).map(|&s| sources.get(s)).sum();
    let mut failure_reasons = BTreeMap::new();
    for r in fair.iter().filter(|r| !r.planned) {
        *failure_reasons.entry(reason_key(r.failure.as_deref().unwrap_or("unknown"))).or_insert(0) += 1;
    }
    let tracked: Vec<&&StartRecord> = fair.iter().filter(|r| r.tracked).collect();
    let min_clearance = tracked.iter().map(|r| r.tracking_min_clearance_m).filter(|c| c.is_finite()).reduce(f64::min);
    GroupSummary {
        scene: scene.to_string(),
        boxes,
        n,
        failures,
        collisions,
        f_rate: rate(failures),
        c_rate: rate(failures + collisions),
        ct_p50_s: finite(percentile(&ct, 50.0)),
        ct_p95_s: finite(percentile(&ct, 95.0)),
        ct_max_s: finite(percentile(&ct, 100.0)),
        ct_mean_s: Stats::of(&ct).mean,
        planned,
        sources,
        learned_share: (planned > 0).then(|| learned as f64 / planned as f64),
        compensated: fair.iter().filter(|r| r.planned && r.plan_compensated).count(),
        failure_reasons,
        tracked: tracked.len(),
        min_tracking_clearance_m: min_clearance,
        hopeless: HopelessCounts {
            n: hopeless.len(),
            failures: hopeless.iter().filter(|r| !r.planned).count(),
            collisions: hopeless.iter().filter(|r| r.planned && r.tracking_collision).count(),
        },
    }
}

/// Who ran, and how, for [`summarize_family`].
#[derive(Debug, Clone)]
pub struct RunInfo {
    pub family: String,
    pub planner: PlannerName,
    pub tracker: String,
    pub noise: f64,
    pub seed: u64,
    pub limit: Option<usize>,
    pub pipeline: Option<String>,
}

/// Per scene (`scenes`: name and box count, in order) and overall.
pub fn summarize_family(info: &RunInfo, scenes: &[(String, usize)], records: &[FamilyRecord]) -> FamilySummary {
    let rows = scenes
        .iter()
        .map(|(name, boxes)| {
            let mine: Vec<&FamilyRecord> = records.iter().filter(|r| &r.scene == name).collect();
            group(name, Some(*boxes), &mine)
        })
        .collect();
    let all: Vec<&FamilyRecord> = records.iter().collect();
    FamilySummary {
        family: info.family.clone(),
        planner: info.planner.name().into(),
        label: info.planner.label().into(),
        tracker: info.tracker.clone(),
        noise: info.noise,
        seed: info.seed,
        limit: info.limit,
        pipeline: info.pipeline.clone(),
        overall: group("all", None, &all),
        scenes: rows,
    }
}

fn pct(v: Option<f64>, digits: usize) -> String {
    match v {
        Some(x) if x.is_finite() => format!("{:.digits$}%", 100.0 * x),
        _ => "–".into(),
    }
}

fn secs(v: Option<f64>) -> String {
    match v {
        Some(x) if x.is_finite() => format!("{x:.3}"),
        _ => "–".into(),
    }
}

fn row(out: &mut String, g: &GroupSummary) {
    let h = &g.hopeless;
    let hopeless = if h.n == 0 { "0".to_string() } else { format!("{} ({} failed, {} collided)", h.n, h.failures, h.collisions) };
    let share = |s: Source| pct((g.planned > 0).then(|| g.sources.get(s) as f64 / g.planned as f64), 1);
    let _ = writeln!(
        out,
        "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |",
        g.scene,
        g.boxes.map_or("–".into(), |b| b.to_string()),
        g.n,
        hopeless,
        pct(g.f_rate, 2),
        pct(g.c_rate, 2),
        secs(g.ct_p50_s),
        secs(g.ct_p95_s),
        secs(g.ct_max_s),
        share(Source::Sample),
        share(Source::Fit),
        share(Source::Retime),
        share(Source::Route),
        share(Source::Splice),
        share(Source::Escape),
        share(Source::Wait),
        pct(g.learned_share, 1),
    );
}

/// The Markdown report: one row per scene and an `all` row, then the overall details.
pub fn family_markdown(s: &FamilySummary) -> String {
    let o = &s.overall;
    let mut out = format!(
        "## {} on the scene family {} ({} scenes; {} fair starts, {} hopeless apart; tracker {}, seed {}{}{})\n\n",
        s.label,
        s.family,
        s.scenes.len(),
        o.n,
        o.hopeless.n,
        s.tracker,
        s.seed,
        s.limit.map(|l| format!(", at most {l} starts per scene")).unwrap_or_default(),
        if s.noise > 0.0 { format!(", noise {}", s.noise) } else { String::new() },
    );
    out.push_str(
        "| scene | boxes | n | hopeless | F.Rate | C.Rate | C.T p50 (s) | p95 | max | sample | fit | retime | route | splice | escape | wait | learned |\n",
    );
    out.push_str("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n");
    for g in &s.scenes {
        row(&mut out, g);
    }
    row(&mut out, o);
    let _ = writeln!(
        out,
        "\nn, the rates and C.T are over the fair starts; the source columns are shares of their accepted plans ({}), each \
         counted under the most classical stage of its lineage (escape > wait > splice > route > retime > fit > sample); \
         learned = sample + fit + retime.",
        o.planned
    );
    if let Some(p) = &s.pipeline {
        let _ = writeln!(out, "\nPipeline: {p}.");
    }
    let _ = writeln!(
        out,
        "\nC.T mean: {} s. Tracked plans: {}, least clearance kept: {}.",
        secs(o.ct_mean_s),
        o.tracked,
        o.min_tracking_clearance_m.map_or("–".into(), |c| format!("{c:.3} m"))
    );
    if !o.failure_reasons.is_empty() {
        out.push_str("\nPlanning failures of the fair starts by reason:\n\n");
        for (k, v) in &o.failure_reasons {
            let _ = writeln!(out, "- {k}: {v}");
        }
    }
    out
}

/// The per-start CSV of all scenes: [`to_csv`]'s columns after `scene`, `hopeless` (true for a
/// hopeless start) and `hopeless_reason`.
pub fn family_csv(planner: &str, records: &[FamilyRecord]) -> String {
    let header = to_csv(planner, &[]);
    let mut out = format!("scene,hopeless,hopeless_reason,{header}");
    for r in records {
        let one = to_csv(planner, std::slice::from_ref(&r.record));
        let line = one.strip_prefix(header.as_str()).unwrap_or(&one);
        let _ = write!(
            out,
            "{},{},{},{line}",
            csv_field(&r.scene),
            r.hopeless.is_some(),
            csv_field(r.hopeless.as_deref().unwrap_or(""))
        );
    }
    out
}

/// RSTP's stage switches that differ from their defaults.
fn pipeline_note(p: &crate::cli::pipeline::PipelineArgs, budget_ms: Option<f64>, requests: u16) -> String {
    use crate::cli::pipeline::Switch::{Off, On};
    let switches = [
        ("filter", p.filter, On),
        ("guidance", p.guidance, On),
        ("slip", p.slip, Off),
        ("smoothing", p.smoothing, On),
        ("repair", p.repair, On),
        ("settle", p.settle, On),
        ("fit", p.fit, On),
        ("retime", p.retime, On),
        ("splice", p.splice, On),
        ("bend", p.bend, On),
        ("escape", p.escape, On),
        ("wait", p.wait, On),
    ];
    let mut changed: Vec<String> =
        switches.iter().filter(|(_, s, d)| s != d).map(|(n, s, _)| format!("{n} {}", if s.on() { "on" } else { "off" })).collect();
    if !p.dym.on() {
        changed.push("dym off".into());
    } else if let Some(k) = p.dym_terms {
        changed.push(format!("at most {k} DyM term(s)"));
    }
    if let Some(ms) = budget_ms {
        changed.push(format!("budget {ms} ms"));
    }
    if requests > 1 {
        changed.push(format!("up to {requests} requests per start"));
    }
    if changed.is_empty() {
        "every stage at its default".into()
    } else {
        changed.join(", ")
    }
}

/// `eval --scenes DIR`: prints the Markdown, writes `--json`, `--md`, `--csv`; returns
/// [`summarize`] of the family's fair starts.
pub fn run_cli(args: &EvalArgs, dir: &Path, cfg: &EvalConfig) -> Result<Summary, EvalError> {
    let family = load_family(dir, args.limit, args.seed)?;
    let name = dir
        .canonicalize()
        .ok()
        .and_then(|p| p.file_name().map(|n| n.to_string_lossy().into_owned()))
        .unwrap_or_else(|| dir.display().to_string());
    let total: usize = family.iter().map(|f| f.starts.len()).sum();
    tracing::info!(planner = cfg.planner.name(), family = %name, scenes = family.len(), starts = total, tracker = cfg.tracker.name(), "eval family");
    let steps = 2 * total;
    let bar = indicatif::ProgressBar::new(steps as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{elapsed_precise} {msg:20} [{bar:40}] {pos}/{len} steps (plan + track per start, eta {eta})")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let every = (steps / 20).max(1);
    let progress = |scene: &str, phase: &str, done: usize| {
        let msg = format!("{scene} {phase}");
        if bar.message() != msg {
            bar.set_message(msg);
        }
        bar.set_position(done as u64);
        if bar.is_hidden() && (done.is_multiple_of(every) || done == steps) {
            tracing::info!(scene, phase, done, of = steps, elapsed_s = bar.elapsed().as_secs(), "eval family progress");
        }
    };
    let records = evaluate(&family, cfg, &progress)?;
    bar.finish_and_clear();
    let info = RunInfo {
        family: name.clone(),
        planner: cfg.planner,
        tracker: cfg.tracker.name().into(),
        noise: cfg.noise,
        seed: cfg.seed,
        limit: args.limit,
        pipeline: matches!(cfg.planner, PlannerName::Rstp | PlannerName::RstpNsf).then(|| pipeline_note(&args.pipeline, args.budget_ms, args.requests)),
    };
    let scenes: Vec<(String, usize)> = family.iter().map(|f| (f.name.clone(), f.scene.obstacles.len())).collect();
    let summary = summarize_family(&info, &scenes, &records);
    let md = family_markdown(&summary);
    if let Some(p) = &args.csv {
        write_file(p, &family_csv(cfg.planner.name(), &records))?;
    }
    if let Some(p) = &args.json {
        let text = serde_json::to_string_pretty(&summary).map_err(|e| io_err(p, e.to_string()))?;
        write_file(p, &(text + "\n"))?;
    }
    if let Some(p) = &args.md {
        write_file(p, &md)?;
    }
    print!("{md}");
    let fair: Vec<StartRecord> = records.into_iter().filter(|r| r.hopeless.is_none()).map(|r| r.record).collect();
    let starts = format!("the fair starts of {} scenes", family.len());
    Ok(summarize(&fair, cfg.planner, &name, &starts, cfg, args.limit))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::Tracker;
    use clap::Parser;
    use rstp_proto::Pose;

    /// A planned, tracked, collision-free record of start `index` that took `ct_s`.
    fn record(index: usize, ct_s: f64) -> StartRecord {
        StartRecord {
            index,
            x: 0.0,
            y: 0.0,
            yaw: 0.0,
            planned: true,
            failure: None,
            ct_s,
            ws_s: None,
            plan_points: 10,
            plan_duration_s: 5.0,
            plan_length_m: 3.0,
            plan_gear_shifts: 0,
            plan_min_clearance_m: 0.2,
            tracked: true,
            tracking_collision: false,
            tracking_outcome: "goal".into(),
            tracking_error_mean_m: 0.01,
            tracking_error_max_m: 0.02,
            reached_goal: true,
            tracking_min_clearance_m: 0.3,
            tracking_goal_distance_m: 0.05,
            tracking_goal_yaw_error_deg: 2.0,
            plan_from_fit: false,
            plan_from_retime: false,
            plan_from_splice: false,
            plan_from_escape: false,
            plan_from_wait: false,
            plan_from_route: false,
            plan_compensated: false,
            box_reaches_start_s: f64::NAN,
            batch_rejections: vec![],
        }
    }

    fn failed(index: usize, ct_s: f64, why: &str) -> StartRecord {
        StartRecord {
            planned: false,
            failure: Some(why.into()),
            tracked: false,
            reached_goal: false,
            tracking_outcome: String::new(),
            tracking_min_clearance_m: f64::NAN,
            ..record(index, ct_s)
        }
    }

    fn collided(index: usize, ct_s: f64, clearance: f64) -> StartRecord {
        StartRecord { tracking_collision: true, reached_goal: false, tracking_min_clearance_m: clearance, ..record(index, ct_s) }
    }

    fn fr(scene: &str, hopeless: bool, record: StartRecord) -> FamilyRecord {
        FamilyRecord { scene: scene.into(), hopeless: hopeless.then(|| "a box reaches the standing car within 1 s".into()), record }
    }

    fn info() -> RunInfo {
        RunInfo {
            family: "fam".into(),
            planner: PlannerName::Rstp,
            tracker: "mpc".into(),
            noise: 0.0,
            seed: 3,
            limit: Some(4),
            pipeline: Some("every stage at its default".into()),
        }
    }

    #[test]
    fn each_plan_has_the_most_classical_source_of_its_lineage() {
        let r = record(0, 0.1);
        assert_eq!(source(&r), Source::Sample);
        assert_eq!(source(&StartRecord { plan_from_fit: true, ..r.clone() }), Source::Fit);
        assert_eq!(source(&StartRecord { plan_from_fit: true, plan_from_retime: true, ..r.clone() }), Source::Retime);
        assert_eq!(source(&StartRecord { plan_from_retime: true, plan_from_splice: true, ..r.clone() }), Source::Splice);
        assert_eq!(source(&StartRecord { plan_from_fit: true, plan_from_retime: true, plan_from_route: true, ..r.clone() }), Source::Route);
        assert_eq!(source(&StartRecord { plan_from_route: true, plan_from_splice: true, ..r.clone() }), Source::Splice);
        assert!(!Source::Route.learned(), "the route is Hybrid A*'s");
        assert_eq!(source(&StartRecord { plan_from_splice: true, plan_from_wait: true, ..r.clone() }), Source::Wait);
        let everything = StartRecord {
            plan_from_fit: true,
            plan_from_retime: true,
            plan_from_splice: true,
            plan_from_wait: true,
            plan_from_escape: true,
            ..r.clone()
        };
        assert_eq!(source(&everything), Source::Escape);
        assert_eq!(serde_json::to_value(Source::Retime).unwrap(), "retime");
        assert!(Source::Retime.learned() && !Source::Splice.learned());
    }

    #[test]
    fn groups_count_the_fair_starts_and_the_hopeless_apart() {
        let records = vec![
            fr("a", false, record(0, 0.1)),
            fr("a", false, StartRecord { plan_from_fit: true, ..record(1, 0.2) }),
            fr("a", false, failed(2, 0.9, "stop: no acceptable candidate in 3 batch(es)")),
            fr("a", false, StartRecord { plan_from_splice: true, ..collided(3, 0.3, 0.0) }),
            // Hopeless: a failure and a collision that count apart, not in the rates.
            fr("a", true, failed(4, 5.0, "stop: no acceptable candidate in 8 batch(es)")),
            fr("a", true, collided(5, 7.0, -1.0)),
            fr("b", false, StartRecord { plan_from_escape: true, plan_from_fit: true, ..record(0, 0.4) }),
            fr("b", true, record(1, 0.5)),
        ];
        let s = summarize_family(&info(), &[("a".into(), 2), ("b".into(), 1)], &records);
        let a = &s.scenes[0];
        assert_eq!((a.scene.as_str(), a.boxes, a.n, a.failures, a.collisions, a.planned), ("a", Some(2), 4, 1, 1, 3));
        assert_eq!((a.f_rate, a.c_rate), (Some(0.25), Some(0.5)));
        assert_eq!(a.hopeless, HopelessCounts { n: 2, failures: 1, collisions: 1 });
        assert_eq!(a.sources, SourceCounts { sample: 1, fit: 1, splice: 1, ..Default::default() });
        assert_eq!(a.learned_share, Some(2.0 / 3.0));
        assert_eq!(a.failure_reasons.get("stop: no acceptable candidate in batch"), Some(&1));
        assert_eq!(a.failure_reasons.len(), 1);
        // The hopeless collision's clearance does not count; the fair one's 0.0 does.
        assert_eq!((a.tracked, a.min_tracking_clearance_m), (3, Some(0.0)));
        // The hopeless starts' 5 s and 7 s are not in the times.
        assert_eq!(a.ct_max_s, Some(0.9));
        let b = &s.scenes[1];
        assert_eq!((b.n, b.failures, b.f_rate, b.hopeless.n, b.hopeless.failures), (1, 0, Some(0.0), 1, 0));
        assert_eq!((b.sources.escape, b.learned_share), (1, Some(0.0)));
        let all = &s.overall;
        assert_eq!((all.scene.as_str(), all.boxes, all.n, all.failures, all.collisions, all.planned), ("all", None, 5, 1, 1, 4));
        assert_eq!((all.f_rate, all.c_rate), (Some(0.2), Some(0.4)));
        assert_eq!(all.hopeless, HopelessCounts { n: 3, failures: 1, collisions: 1 });
        assert_eq!(all.learned_share, Some(0.5));
        // A scene of hopeless starts only has no rates.
        let only = group("h", Some(0), &[&records[4]]);
        assert_eq!((only.n, only.f_rate, only.c_rate, only.ct_p50_s, only.learned_share), (0, None, None, None, None));
        assert_eq!(only.hopeless.n, 1);
        // The JSON reads back.
        let back: FamilySummary = serde_json::from_str(&serde_json::to_string(&s).unwrap()).unwrap();
        assert_eq!(back, s);
    }

    #[test]
    fn computation_times_are_nearest_rank_percentiles_of_the_fair_starts() {
        // 1 .. 20 s: p50 = 10 (the 10th of 20), p95 = 19 (ceil(19.0)), max 20, mean 10.5.
        let mut records: Vec<FamilyRecord> = (1..=20).map(|k| fr("a", false, record(k, k as f64))).collect();
        records.push(fr("a", true, record(21, 100.0)));
        let refs: Vec<&FamilyRecord> = records.iter().collect();
        let g = group("a", Some(1), &refs);
        assert_eq!((g.ct_p50_s, g.ct_p95_s, g.ct_max_s, g.ct_mean_s), (Some(10.0), Some(19.0), Some(20.0), Some(10.5)));
        // Failures count in the times.
        let with_failure = [fr("a", false, record(0, 0.1)), fr("a", false, failed(1, 3.0, "empty plan"))];
        let refs: Vec<&FamilyRecord> = with_failure.iter().collect();
        let g = group("a", Some(1), &refs);
        assert_eq!((g.ct_p50_s, g.ct_p95_s, g.ct_max_s), (Some(0.1), Some(3.0), Some(3.0)));
    }

    #[test]
    fn the_markdown_has_a_row_per_scene_and_an_all_row() {
        let records = vec![
            fr("s1", false, record(0, 0.1)),
            fr("s1", true, failed(1, 0.2, "empty plan")),
            fr("s2", false, failed(0, 0.3, "empty plan")),
            fr("s3", false, StartRecord { plan_from_retime: true, ..record(0, 0.4) }),
        ];
        let scenes = [("s1".into(), 1), ("s2".into(), 2), ("s3".into(), 3)];
        let md = family_markdown(&summarize_family(&info(), &scenes, &records));
        let rows: Vec<&str> = md.lines().filter(|l| l.starts_with("| ")).collect();
        assert_eq!(rows.len(), 1 + 3 + 1, "{md}");
        assert!(rows[0].starts_with("| scene | boxes | n | hopeless | F.Rate | C.Rate | C.T p50"), "{md}");
        assert!(rows[1].starts_with("| s1 | 1 | 1 | 1 (1 failed, 0 collided) | 0.00% | 0.00% | 0.100 |"), "{}", rows[1]);
        assert!(rows[2].starts_with("| s2 | 2 | 1 | 0 | 100.00% | 100.00% |"), "{}", rows[2]);
        // s2 planned nothing: no shares.
        assert!(rows[2].ends_with("| – | – | – | – | – | – | – | – |"), "{}", rows[2]);
        assert!(rows[3].ends_with("| 0.0% | 0.0% | 100.0% | 0.0% | 0.0% | 0.0% | 0.0% | 100.0% |"), "{}", rows[3]);
        assert!(rows[4].starts_with("| all | – | 3 | 1 (1 failed, 0 collided) | 33.33% | 33.33% |"), "{}", rows[4]);
        assert!(rows[4].ends_with("| 50.0% | 0.0% | 50.0% | 0.0% | 0.0% | 0.0% | 0.0% | 100.0% |"), "{}", rows[4]);
        let columns = |l: &str| l.matches('|').count();
        assert!(rows.iter().all(|r| columns(r) == 18), "{md}");
        assert!(md.contains("- empty plan: 1"), "{md}");
    }

    #[test]
    fn the_csv_leads_with_the_scene_and_the_hopeless_flag() {
        let records = vec![
            fr("s1", false, record(0, 0.1)),
            fr("s,2", true, failed(3, 0.2, "no plan, at all")),
        ];
        let csv = family_csv("rstp", &records);
        let lines: Vec<&str> = csv.lines().collect();
        assert_eq!(lines.len(), 3, "{csv}");
        assert!(lines[0].starts_with("scene,hopeless,hopeless_reason,planner,index,x,"), "{}", lines[0]);
        assert!(lines[1].starts_with("s1,false,,rstp,0,"), "{}", lines[1]);
        assert!(lines[2].starts_with("\"s,2\",true,a box reaches the standing car within 1 s,rstp,3,"), "{}", lines[2]);
        let header_columns = lines[0].split(',').count();
        assert_eq!(lines[1].split(',').count(), header_columns);
        assert_eq!(family_csv("rstp", &[]).lines().count(), 1);
    }

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        eval: EvalArgs,
    }

    #[test]
    fn scenes_replaces_scene_and_starts() {
        let family = Cli::try_parse_from(["x", "--scenes", "fam", "--planner", "astar", "--limit", "3"]).unwrap().eval;
        assert_eq!((family.scenes, family.scene, family.starts), (Some(PathBuf::from("fam")), None, None));
        let one = Cli::try_parse_from(["x", "--scene", "s.toml", "--starts", "d.json", "--planner", "astar"]).unwrap().eval;
        assert_eq!((one.scene, one.scenes), (Some(PathBuf::from("s.toml")), None));
        assert!(Cli::try_parse_from(["x", "--planner", "astar"]).is_err());
        assert!(Cli::try_parse_from(["x", "--scene", "s.toml", "--planner", "astar"]).is_err());
        assert!(Cli::try_parse_from(["x", "--scenes", "fam", "--scene", "s.toml", "--planner", "astar"]).is_err());
    }

    fn write_scene(dir: &Path, name: &str) {
        let map = Path::new(env!("CARGO_MANIFEST_DIR")).join("../maps/map414diffuser.csv").canonicalize().unwrap();
        let toml = format!(
            "name = \"{name}\"\nvehicle = \"f1tenth\"\n\n[map]\nformat = \"tpcap\"\nfile = \"{}\"\n\n\
             [goal]\nx = 2.791950225830078\ny = 3.3725085258483887\nyaw = -0.08930157590531652\n",
            map.display()
        );
        std::fs::write(dir.join(format!("{name}.toml")), toml).unwrap();
    }

    fn write_starts(dir: &Path, name: &str, poses: Vec<Pose>, hopeless: Vec<Option<String>>) {
        let set = TestSet {
            format: "rstp-starts/1".into(),
            name: format!("{name} starts"),
            description: "test".into(),
            scene: name.into(),
            goal: Pose::new(2.791950225830078, 3.3725085258483887, -0.08930157590531652),
            seed: 0,
            poses,
            conflicts: vec![],
            hopeless,
        };
        set.save(&dir.join(format!("{name}.starts.json"))).unwrap();
    }

    #[test]
    fn a_family_folder_lists_its_scenes_in_order_and_names_what_is_missing() {
        let dir = tempfile::tempdir().unwrap();
        let err = list_scenes(dir.path()).unwrap_err().to_string();
        assert!(err.contains(&dir.path().display().to_string()) && err.contains("no scene files"), "{err}");
        std::fs::write(dir.path().join("manifest.json"), "{}").unwrap();
        write_scene(dir.path(), "b");
        write_scene(dir.path(), "a");
        write_starts(dir.path(), "b", vec![Pose::new(0.86, 0.03, 0.0)], vec![]);
        let err = list_scenes(dir.path()).unwrap_err().to_string();
        assert!(err.contains("a.starts.json") && err.contains("a.toml"), "{err}");
        write_starts(dir.path(), "a", vec![Pose::new(0.86, 0.03, 0.0)], vec![]);
        let names: Vec<String> = list_scenes(dir.path()).unwrap().into_iter().map(|(n, _, _)| n).collect();
        assert_eq!(names, ["a", "b"]);
    }

    #[test]
    fn astar_over_a_two_scene_family_keeps_each_start_with_its_scene() {
        let dir = tempfile::tempdir().unwrap();
        let fair = Pose::new(0.86, 0.03, 0.0);
        let blocked = Pose::new(-0.7, -0.6, 0.0);
        write_scene(dir.path(), "one");
        write_starts(dir.path(), "one", vec![fair, blocked], vec![None, Some("inside the map's wall".into())]);
        write_scene(dir.path(), "two");
        write_starts(dir.path(), "two", vec![blocked, fair, Pose::new(0.3, 0.2, 0.0)], vec![]);
        // One start per scene at most.
        let family = load_family(dir.path(), Some(1), 0).unwrap();
        assert_eq!(family.iter().map(|f| f.starts.len()).collect::<Vec<_>>(), [1, 1]);
        let family = load_family(dir.path(), None, 0).unwrap();
        let cfg = EvalConfig::new(PlannerName::AStar, Tracker::Mpc);
        let seen = std::sync::Mutex::new(Vec::new());
        let records = evaluate(&family, &cfg, &|scene, phase, done| seen.lock().unwrap().push((scene.to_string(), phase.to_string(), done))).unwrap();
        let keys: Vec<(&str, usize, bool)> = records.iter().map(|r| (r.scene.as_str(), r.record.index, r.hopeless.is_some())).collect();
        assert_eq!(keys, [("one", 0, false), ("one", 1, true), ("two", 0, false), ("two", 1, false), ("two", 2, false)]);
        assert!(records[0].record.planned && !records[1].record.planned && !records[2].record.planned);
        // Two steps per start, the last one the family's total.
        let seen = seen.into_inner().unwrap();
        assert_eq!(seen.iter().map(|s| s.2).max(), Some(10));
        assert!(seen.iter().any(|s| s.0 == "two" && s.1 == "plan" && s.2 == 5));
        let scenes: Vec<(String, usize)> = family.iter().map(|f| (f.name.clone(), f.scene.obstacles.len())).collect();
        let s = summarize_family(&info(), &scenes, &records);
        assert_eq!((s.scenes[0].n, s.scenes[0].failures, s.scenes[0].hopeless.n, s.scenes[0].hopeless.failures), (1, 0, 1, 1));
        assert_eq!((s.scenes[1].n, s.scenes[1].failures, s.scenes[1].boxes), (3, 1, Some(0)));
        assert_eq!((s.overall.n, s.overall.failures, s.overall.hopeless.n), (4, 1, 1));
        // A* plans are samples by this count (no pipeline stage made them).
        assert_eq!(s.overall.sources.sample, s.overall.planned);
    }
}
