//! Benchmark of the escape search (`rstp_server::pipeline::escape::search`): the breadth-first search in time
//! over the car's bicycle model for a drive to a refuge no moving box comes near.
//!
//! `cargo bench -p rstp-server --bench escape`. On the real lab map, from D_C's start 72 (facing
//! south, 0.44 s before CS_2's box crosses its nose; refuges a short drive south), from D_C's start
//! 40 in CS_2 (0.55 s; reversing 0.8 m with the box following: the largest layers) and from start 72
//! in CS_1 (0.16 s; no escape exists: the search ends when its layer empties), each at the first
//! margin tier (0.05 m) and the last (0.03 m). Prints each case's refuges once.

use criterion::{criterion_group, criterion_main, Criterion};
use rstp_proto::geometry::Obstacles;
use rstp_proto::{Pose, Scene};
use rstp_server::pipeline::escape::{search, EscapeSettings};
use std::hint::black_box;
use std::path::Path;

fn bench(c: &mut Criterion) {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let load = |name: &str| Scene::load(&root.join(format!("scenes/{name}.toml"))).expect("the scene files load");
    let (cs1, cs2) = (load("cs1"), load("cs2"));
    let start_72 = Pose::new(3.0061636208017957, 1.5064106373069774, -1.5584805904115626);
    let start_40 = Pose::new(2.924638951076849, 1.675623287829963, 1.9275646875211363);
    let settings = EscapeSettings::default();
    for (name, scene, start) in [("cs2_start72", &cs2, start_72), ("cs2_start40", &cs2, start_40), ("cs1_start72", &cs1, start_72)] {
        let world = scene.static_world().expect("the lab map builds");
        let obs = Obstacles::new(&world, &scene.obstacles);
        for (tier, m) in [("margin_0.05", &settings.tiers[0]), ("margin_0.03", &settings.tiers[2])] {
            let found = search(&obs, &scene.vehicle, &start, 0.0, 0.1, &settings, m, None);
            println!(
                "escape/{name}/{tier}: {} refuge(s){}",
                found.len(),
                found.first().map(|e| format!(", the first after {:.1} s", e.duration_s)).unwrap_or_default()
            );
            c.bench_function(&format!("escape/{name}/{tier}"), |b| {
                b.iter(|| search(&obs, &scene.vehicle, black_box(&start), 0.0, 0.1, &settings, m, None))
            });
        }
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
