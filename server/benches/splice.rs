//! Benchmark of the start splice (`rstp_server::splice`): on the real lab map, the car parked
//! across the bottom corridor facing its wall, and a candidate of the planner's horizon (128
//! states, dt 0.1 s) that turns on the spot and drives 2.25 m east along the corridor. Each join
//! distance (1, 2, 3 m) gets a Hybrid A* manoeuvre from the start and a time law along the spliced
//! path.
//!
//! `cargo bench -p rstp-server --bench splice`: `splice/build` (the splicer of a map: Hybrid A*'s
//! distance field, once per map) and `splice/turn_on_the_spot` (one candidate's splices). Prints
//! how many splices the candidate got.

use criterion::{criterion_group, criterion_main, Criterion};
use rstp_proto::geometry::Obstacles;
use rstp_proto::{Pose, Scene};
use rstp_server::retime::{Limits, RetimeSettings};
use rstp_server::splice::{SpliceSettings, Splicer};
use std::hint::black_box;
use std::path::Path;

fn turn_on_the_spot() -> Vec<Pose> {
    let start = Pose::new(0.85, 0.14, -1.62);
    let mut p: Vec<Pose> = (0..10).map(|j| Pose::new(start.x, start.y, start.yaw * (1.0 - j as f64 / 9.0))).collect();
    p.extend((1..=45).map(|j| Pose::new(start.x + 0.05 * j as f64, start.y, 0.0)));
    let last = p[p.len() - 1];
    p.resize(128, last);
    p
}

fn bench(c: &mut Criterion) {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenes/ss.toml");
    let Ok(scene) = Scene::load(&path) else {
        eprintln!("cannot load {}", path.display());
        return;
    };
    let Ok(world) = scene.static_world() else { return };
    let obstacles = Obstacles::new(&world, &scene.obstacles);
    let limits = Limits { max_yaw_step: 0.1531, dt: 0.1 };
    let timing = RetimeSettings::default();
    let settings = SpliceSettings::default();
    c.bench_function("splice/build", |b| b.iter(|| Splicer::new(black_box(&scene), settings.clone()).is_ok()));
    let Ok(splicer) = Splicer::new(&scene, settings) else { return };
    let cand = turn_on_the_spot();
    let n = splicer.splices(&cand, 0.0, &obstacles, &scene.vehicle, &limits, &timing).len();
    println!("splice/turn_on_the_spot: {n} splices");
    c.bench_function("splice/turn_on_the_spot", |b| {
        b.iter(|| splicer.splices(black_box(&cand), 0.0, &obstacles, &scene.vehicle, &limits, &timing))
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
