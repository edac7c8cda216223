//! Benchmarks of Hybrid A* (`rstp_server::classical::hybrid_astar`) on the lab map with the demonstrations'
//! goal: one query from each of a few fixed starts (the planner is built once, as for the
//! demonstrations), and the one-off construction (distance field + Dijkstra heuristic).
//!
//! `cargo bench -p rstp-server --bench hybrid_astar`.

use criterion::{criterion_group, criterion_main, Criterion};
use rstp_proto::{Pose, Scene};
use rstp_server::classical::hybrid_astar::{HybridAStar, HybridAStarConfig};
use std::f64::consts::{FRAC_PI_2, PI};
use std::hint::black_box;
use std::path::Path;

const GOAL: Pose = Pose::new(2.791950225830078, 3.3725085258483887, -0.08930157590531652);

/// `scenes/ss.toml` when it exists and has the demonstrations' goal, else the lab map CSV with
/// that goal and the authors' bounds.
fn lab_scene() -> Scene {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    if let Ok(s) = Scene::load(&root.join("scenes/ss.toml")) {
        if s.goal.distance(&GOAL) < 1e-9 {
            return s;
        }
    }
    let map = root.join("maps/map414diffuser.csv");
    let toml = format!(
        "name = \"lab\"\nvehicle = \"f1tenth\"\n[map]\nformat = \"tpcap\"\nfile = {:?}\n[goal]\nx = {}\ny = {}\nyaw = {}\n",
        map.display().to_string(),
        GOAL.x,
        GOAL.y,
        GOAL.yaw
    );
    Scene::from_toml(&toml, &root.join("scenes/bench.toml")).expect("the lab map loads")
}

fn queries(c: &mut Criterion) {
    let scene = lab_scene();
    let planner = HybridAStar::new(&scene, HybridAStarConfig::default()).expect("planner builds");
    let starts = [
        ("bottom_left_east", Pose::new(0.86, 0.03, 0.0)),
        ("bottom_right_east", Pose::new(3.03, -0.07, 0.0)),
        ("bottom_right_west", Pose::new(2.73, 0.32, PI)),
        ("middle_corridor_west", Pose::new(1.2, 1.35, PI)),
        ("top_left_north", Pose::new(0.1, 2.9, FRAC_PI_2)),
    ];
    let mut g = c.benchmark_group("hybrid_astar_lab");
    for (name, start) in starts {
        match planner.plan(&start) {
            Ok(r) => println!(
                "{name}: {:.2} m, {} shifts, {} expansions",
                r.path.length(),
                r.path.gear_shifts(),
                r.stats.expanded
            ),
            Err(e) => println!("{name}: {e}"),
        }
        g.bench_function(name, |b| b.iter(|| black_box(planner.plan(black_box(&start)).is_ok())));
    }
    g.finish();
}

fn construction(c: &mut Criterion) {
    let scene = lab_scene();
    let mut g = c.benchmark_group("hybrid_astar_build");
    g.sample_size(10);
    g.bench_function("new", |b| b.iter(|| black_box(HybridAStar::new(&scene, HybridAStarConfig::default()).is_ok())));
    let planner = HybridAStar::new(&scene, HybridAStarConfig::default()).expect("planner builds");
    g.bench_function("for_goal", |b| b.iter(|| black_box(planner.for_goal(GOAL).is_ok())));
    g.finish();
}

criterion_group!(benches, queries, construction);
criterion_main!(benches);
