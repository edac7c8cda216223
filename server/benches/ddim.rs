//! Benchmark of the composed DDIM sampler (`rstp_server::model::ddim`): one 8-step sampling call of 8
//! candidates with the StM test fixture alone, with StM + one DyM term, and with StM + three DyM
//! terms (one DyM call of 24 rows per step). ONNX Runtime on the CPU, 1 and 2 intra-op threads.
//!
//! `cargo bench -p rstp-server --bench ddim`. The fixtures are random-init bundles of the trained
//! models' architecture (server/tests/fixtures), so the cost is the real one. Prints the ONNX
//! Runtime share of one call once per setting.

use criterion::{criterion_group, criterion_main, Criterion};
use rstp_proto::Pose;
use rstp_server::model::compose::{Composition, ModelSet};
use rstp_server::model::ddim::{DdimConfig, Noise, ObstacleState, Sampler};
use rstp_server::model::energy::{EnergyModel, LoadOptions};
use std::hint::black_box;
use std::path::Path;

fn sampler(threads: usize) -> (Sampler, Composition, Composition, Composition) {
    let fix = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/models");
    let opts = LoadOptions {
        intra_threads: threads,
        ..LoadOptions::default()
    };
    let mut set = ModelSet::new();
    let stm = set
        .add(EnergyModel::load(fix.join("stm_fixture.manifest.json"), &opts).expect("stm fixture"));
    let dym = set
        .add(EnergyModel::load(fix.join("dym_fixture.manifest.json"), &opts).expect("dym fixture"));
    let s = Sampler::new(set, DdimConfig::default()).expect("sampler");
    let obs = [
        ObstacleState {
            x: 2.0,
            y: 2.5,
            vx: -0.3,
            vy: 0.1,
            stamp: 0.0,
        },
        ObstacleState {
            x: 0.5,
            y: 4.0,
            vx: 0.2,
            vy: -0.4,
            stamp: 0.0,
        },
        ObstacleState {
            x: 3.5,
            y: 1.0,
            vx: 0.0,
            vy: 0.0,
            stamp: 0.0,
        },
    ];
    let one = Composition::base(stm).with_term(dym, s.condition(&obs[0], 0.0), 1.0);
    let mut three = Composition::base(stm);
    for o in &obs {
        three = three.with_term(dym, s.condition(o, 0.0), 1.0);
    }
    (s, Composition::base(stm), one, three)
}

fn bench(c: &mut Criterion) {
    let start = Pose::new(0.5, 0.0, 0.3);
    let goal = Pose::new(4.0, 5.0, 2.0);
    for threads in [1usize, 2] {
        let (mut s, base, one, three) = sampler(threads);
        let mut g = c.benchmark_group(format!("ddim_8x8_threads{threads}"));
        g.sample_size(10);
        for (name, comp) in [("stm", &base), ("stm+1dym", &one), ("stm+3dym", &three)] {
            let r = s
                .sample(comp, &start, &goal, Noise::Seed(1), false)
                .expect("sample");
            eprintln!(
                "threads {threads}, {name}: one call {:.1} ms, of which ONNX Runtime {:.1} ms ({} calls, {} rows)",
                r.timings.total_ms, r.timings.inference_ms, r.timings.onnx_calls, r.timings.rows
            );
            g.bench_function(name, |b| {
                b.iter(|| {
                    black_box(
                        s.sample(comp, &start, &goal, Noise::Seed(1), false)
                            .expect("sample"),
                    )
                })
            });
        }
        g.finish();
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
