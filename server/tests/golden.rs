//! Golden plans: fixed-seed planner results on the shipped models and the real lab map, checked
//! against `tests/fixtures/golden/plans.jsonl`.
//!
//! The cases: 20 D_A starts on SS, 20 D_C starts in CS_1 and 10 D_C3 starts in CS_3 (evenly spaced
//! through each set), each planned with every stage at its default (all on but the slip reduction)
//! and with each stage switched in turn (off; the slip reduction on).
//! A record holds what a plan *is*, not how long it took: the status, the batches and their
//! rejection reasons, the chosen candidate and its origin, the cost terms, the escape and wait
//! reports (without the escape search's wall time), and sha256 digests of the trajectory and of
//! every candidate of every batch with its origin. A refactor of the pipeline must keep every
//! record byte-identical.
//!
//! The suite checks the cases of [`QUICK`] (19 of the 650, picked so that each switch changes
//! their plan, the escape included; the wait changes none of the 50 starts' plans) to keep the
//! test run short; a change to the pipeline is checked on every case with
//! `RSTP_GOLDEN=full cargo test --release -p rstp-server --test golden` (about 13 minutes on two
//! cores). Rewrite the fixture (only when a change of behaviour is intended, and say so in the
//! commit): `RSTP_GOLDEN=write cargo test --release -p rstp-server --test golden`.
//!
//! ONNX Runtime's kernels differ between CPUs in the last bits of a float, and a few plans with
//! them. The folder holds one fixture per kind of machine (`plans.jsonl`, `plans.<machine>.jsonl`:
//! `RSTP_GOLDEN=write RSTP_GOLDEN_FIXTURE=plans.<machine>.jsonl`), and the plans must be one of
//! them record for record; `RSTP_GOLDEN_OUT=FILE` writes the records planned, to compare builds.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use rstp_proto::{Pose, Scene};
use rstp_server::model::energy::LoadOptions;
use rstp_server::pipeline::candidate::lineage;
use rstp_server::pipeline::plan::{resolve_models, PlanResult, PlanSettings, RstpPlanner};
use serde_json::{json, Value};
use sha2::{Digest, Sha256};

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// The golden folder: one fixture per machine whose arithmetic gives other plans.
fn golden_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/golden")
}

/// The fixtures: `plans.jsonl` and every `plans.*.jsonl`, by name.
fn fixtures() -> Vec<PathBuf> {
    let mut out: Vec<PathBuf> = std::fs::read_dir(golden_dir())
        .expect("the golden folder")
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.starts_with("plans") && n.ends_with(".jsonl")))
        .collect();
    out.sort();
    out
}

/// The stage variants: every stage on, then each one off.
fn variants() -> Vec<(&'static str, PlanSettings)> {
    use rstp_server::model::guidance;
    use rstp_server::pipeline::{escape, kinematic_fit, repair, retime, splice, wait};
    let all = PlanSettings::default();
    let with = |f: &dyn Fn(&mut PlanSettings)| {
        let mut s = all.clone();
        f(&mut s);
        s
    };
    vec![
        ("all", all.clone()),
        ("filter-off", with(&|s| s.no_filter = true)),
        ("guidance-off", with(&|s| s.guidance = guidance::GuidanceSettings { push: repair::RepairSettings { iterations: 0, ..s.guidance.push }, ..s.guidance })),
        // The slip reduction is off by default: switched on at the rounds its module docs measured.
        ("slip-on", with(&|s| s.guidance = s.guidance.with_slip(4))),
        ("smoothing-off", with(&|s| s.smoothing = 0)),
        ("repair-off", with(&|s| s.repair = repair::RepairSettings::with_iterations(0))),
        ("settle-off", with(&|s| s.settle = 0.0)),
        ("fit-off", with(&|s| s.fit = kinematic_fit::FitSettings::switched(false))),
        ("retime-off", with(&|s| s.retime = retime::RetimeSettings::switched(false))),
        ("splice-off", with(&|s| s.splice = splice::SpliceSettings::switched(false))),
        ("bend-off", with(&|s| s.splice = splice::SpliceSettings { bend: false, ..s.splice.clone() })),
        ("escape-off", with(&|s| s.escape = escape::EscapeSettings::switched(false))),
        ("wait-off", with(&|s| s.wait = wait::WaitSettings::switched(false))),
    ]
}

/// `n` starts evenly spaced through `set`.
fn spaced(set: &[Pose], n: usize) -> Vec<(usize, Pose)> {
    (0..n).map(|k| k * set.len() / n).map(|i| (i, set[i])).collect()
}

fn digest(bytes: impl AsRef<[u8]>) -> String {
    hex::encode(Sha256::digest(bytes))
}

/// Every candidate's poses (f64 bits) and origin (in the report's terms), batch by batch.
fn candidates_digest(r: &PlanResult) -> String {
    let mut s = String::new();
    for (b, batch) in r.trace.iter().enumerate() {
        for (i, c) in batch.candidates.iter().enumerate() {
            let o = lineage(&batch.candidates, i);
            let _ = write!(s, "{b}.{i} fit {:?} retime {:?} splice {:?}:", o.fit_of, o.retime_of, o.splice_of);
            for p in &c.poses {
                let _ = write!(s, " {:x} {:x} {:x}", p.x.to_bits(), p.y.to_bits(), p.yaw.to_bits());
            }
            s.push('\n');
        }
    }
    digest(s)
}

/// The record of one plan (see the module docs).
fn record(scene: &str, index: usize, variant: &str, r: &PlanResult) -> Value {
    let trajectory = r.trajectory.as_ref().map(|t| digest(serde_json::to_string(t).unwrap_or_default()));
    let mut escape = serde_json::to_value(r.escape).unwrap_or(Value::Null);
    if let Some(e) = escape.as_object_mut() {
        e.remove("search_ms");
    }
    json!({
        "scene": scene,
        "start": index,
        "variant": variant,
        "status": r.status,
        "batches": r.batches,
        "retries": r.retries,
        "rejections": r.rejections,
        "chosen": r.chosen,
        "costs": r.costs,
        "escape": escape,
        "escape_failure": r.escape_failure,
        "wait": r.wait,
        "wait_failure": r.wait_failure,
        "obstacle_terms": r.obstacle_terms,
        "trajectory": trajectory,
        "points": r.trajectory.as_ref().map(|t| t.len()),
        "candidates": candidates_digest(r),
    })
}

/// The quick set: `(scene, start index, variants)` (`[]`: every variant).
const QUICK: [(&str, usize, &[&str]); 5] = [
    ("ss", 0, &["all", "filter-off", "guidance-off", "slip-on", "smoothing-off", "repair-off", "settle-off", "fit-off"]),
    ("ss", 522, &["all", "splice-off", "bend-off"]),
    ("cs1", 0, &["all", "retime-off", "splice-off", "bend-off"]),
    ("cs3", 31, &["all", "escape-off"]),
    ("cs3", 55, &["all", "retime-off"]),
];

fn in_quick(scene: &str, start: u64, variant: &str) -> bool {
    QUICK.iter().any(|(s, i, v)| *s == scene && *i as u64 == start && (v.is_empty() || v.contains(&variant)))
}

/// The records of every case (`quick`: of the [`QUICK`] starts only), in the fixture's order.
fn plan_all(quick: bool) -> Vec<String> {
    let paths = resolve_models(&root().join("models"), None, None).expect("the shipped models");
    let settings = PlanSettings::default();
    let mut planner = RstpPlanner::load(&paths, &LoadOptions::default(), settings.ddim).expect("load the shipped models");
    let cases = [("ss", "d_a", 20), ("cs1", "d_c", 20), ("cs3", "d_c3", 10)];
    let mut lines = Vec::new();
    for (scene_name, set, n) in cases {
        let scene = Scene::load(&root().join(format!("scenes/{scene_name}.toml"))).expect("scene");
        let starts = rstp_server::data::test_sets::load_poses(&root().join(format!("data/test_sets/{set}.json"))).expect("start set");
        for (variant, s) in variants() {
            for (i, start) in spaced(&starts, n) {
                if quick && !in_quick(scene_name, i as u64, variant) {
                    continue;
                }
                let r = planner.plan(&scene, &start, &s).unwrap_or_else(|e| panic!("{scene_name} start {i} {variant}: {e}"));
                eprintln!("{scene_name} start {i} {variant}: {:?} in {:.0} ms", r.status, r.timing_ms.total);
                lines.push(record(scene_name, i, variant, &r).to_string());
            }
        }
    }
    lines
}

#[test]
fn the_planner_gives_the_golden_plans_with_every_stage_at_its_default_and_each_switched() {
    let mode = std::env::var("RSTP_GOLDEN").unwrap_or_default();
    let lines = plan_all(mode.is_empty());
    // RSTP_GOLDEN_OUT=FILE: the records planned, for a comparison between builds or machines.
    if let Ok(out) = std::env::var("RSTP_GOLDEN_OUT") {
        std::fs::write(&out, lines.join("\n") + "\n").unwrap();
    }
    if mode == "write" {
        // RSTP_GOLDEN_FIXTURE: the file's name in the golden folder (plans.jsonl by default).
        let name = std::env::var("RSTP_GOLDEN_FIXTURE").unwrap_or_else(|_| "plans.jsonl".into());
        let path = golden_dir().join(name);
        std::fs::create_dir_all(golden_dir()).unwrap();
        std::fs::write(&path, lines.join("\n") + "\n").unwrap();
        eprintln!("wrote {} golden plans to {}", lines.len(), path.display());
        return;
    }
    // The plans must be one fixture's, record for record: the one this machine's arithmetic gives
    // (ONNX Runtime's kernels differ between CPUs in the last bits, and so do some plans).
    let mut best: Option<(PathBuf, Vec<String>)> = None;
    for path in fixtures() {
        let text = std::fs::read_to_string(&path).unwrap();
        // The fixture's records of the cases planned.
        let expected: Vec<&str> = text
            .lines()
            .filter(|l| {
                let v: Value = serde_json::from_str(l).unwrap_or(Value::Null);
                let (scene, start, variant) = (v["scene"].as_str().unwrap_or_default(), v["start"].as_u64().unwrap_or(u64::MAX), v["variant"].as_str().unwrap_or_default());
                mode == "full" || in_quick(scene, start, variant)
            })
            .collect();
        let mut differ: Vec<String> =
            lines.iter().zip(&expected).filter(|(a, b)| a.as_str() != **b).map(|(a, b)| format!("expected {b}\n     got {a}")).collect();
        if lines.len() != expected.len() {
            differ.push(format!("{} golden cases planned, {} in the fixture", lines.len(), expected.len()));
        }
        if differ.is_empty() {
            eprintln!("the plans are those of {}", path.display());
            return;
        }
        if best.as_ref().is_none_or(|(_, d)| differ.len() < d.len()) {
            best = Some((path, differ));
        }
    }
    let (path, differ) = best.expect("a golden fixture (see the module docs to write it)");
    let path = path.display();
    panic!("no fixture holds these plans; {} of {} differ from the nearest, {path}:\n{}", differ.len(), lines.len(), differ.iter().take(5).cloned().collect::<Vec<_>>().join("\n"));
}
