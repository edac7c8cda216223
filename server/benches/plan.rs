//! Benchmark of one full RSTP planning call: 8 candidates, 8 DDIM steps, the safety filter, on the
//! checked-in models — SS with StM alone, CS_1 with StM + one DyM term, CS_3 with StM + three DyM
//! terms (one per box) — for 1 and 2 ONNX Runtime sessions per model (one thread each). One batch per call (`n_retry = 1`, and
//! the escape and the wait off: after a rejected batch both draw further batches), so the figure is
//! the paper's "one planning cycle" (with our retimings and splices of a rejected batch) whether
//! the filter accepts or not.
//!
//! `cargo bench -p rstp-server --bench plan`; `scripts/bench-planning.sh` runs it beside the Python
//! reference sampler. Targets on the 2-core build machine: SS median <= 120 ms, CS_1 <= 210 ms.

use criterion::{criterion_group, criterion_main, Criterion};
use rstp_proto::Scene;
use rstp_server::model::ddim::DdimConfig;
use rstp_server::model::energy::LoadOptions;
use rstp_server::pipeline::escape::EscapeSettings;
use rstp_server::pipeline::plan::{resolve_models, PlanSettings, RstpPlanner};
use rstp_server::pipeline::safety_filter::SafetyFilterSettings;
use rstp_server::pipeline::wait::WaitSettings;
use std::hint::black_box;
use std::path::Path;

fn bench(c: &mut Criterion) {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let paths = resolve_models(&root.join("models"), None, None).expect("models/stm and models/dym");
    for sessions in [1usize, 2] {
        let opts = LoadOptions { sessions, ..LoadOptions::default() };
        let mut planner = RstpPlanner::load(&paths, &opts, DdimConfig::default()).expect("load models");
        let mut g = c.benchmark_group(format!("plan_8x8_sessions{sessions}"));
        g.sample_size(10);
        for (name, file) in [("ss_stm", "scenes/ss.toml"), ("cs1_stm+dym", "scenes/cs1.toml"), ("cs3_stm+3dym", "scenes/cs3.toml")] {
            let scene = Scene::load(&root.join(file)).expect("scene");
            let start = scene.start.expect("scene start");
            // The planner's own filter (its tracking check included), as a plan request gets it.
            let mut filter = SafetyFilterSettings::rstp(&scene.vehicle);
            filter.n_retry = 1;
            filter.dt = planner.dt();
            let settings = PlanSettings {
                filter: Some(filter),
                escape: EscapeSettings::switched(false),
                wait: WaitSettings::switched(false),
                ..PlanSettings::default()
            };
            let r = planner.plan(&scene, &start, &settings).expect("plan");
            eprintln!(
                "sessions {sessions}, {name}: status {:?}, inference {:.1} ms, filter {:.2} ms, total {:.1} ms",
                r.status, r.timing_ms.inference, r.timing_ms.filter, r.timing_ms.total
            );
            let mut seed = 0;
            g.bench_function(name, |b| {
                b.iter(|| {
                    seed += 1;
                    let s = PlanSettings { seed, ..settings.clone() };
                    black_box(planner.plan(&scene, &start, &s).expect("plan"))
                })
            });
        }
        g.finish();
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
