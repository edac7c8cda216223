//! Benchmark of the start splice (`rstp_server::pipeline::splice`): on the real lab map, the car parked
//! across the bottom corridor facing its wall, and a candidate of the planner's horizon (128
//! states, dt 0.1 s) that turns on the spot and drives 2.25 m east along the corridor. Each join
//! distance (1, 2, 3 m) gets a Hybrid A* manoeuvre from the start and a time law along the spliced
//! path.
//!
//! `cargo bench -p rstp-server --bench splice`: `splice/build` (the splicer of a map: Hybrid A*'s
//! distance fields, once per map), `splice/turn_on_the_spot` (one candidate's splices) and
//! `splice/bend` (the bend splice of a candidate that changes lane by 0.3 m over 0.4 m in the
//! middle corridor, far tighter than the car can turn) and `splice/corner` (the splices of a
//! candidate from D_A start 390, wedged in the map's bottom-left corner facing a wall, which
//! slides and turns on the spot into the bottom corridor and backs east along it: the manoeuvres'
//! search runs out of its lattice there and is repeated on the half lattice). Prints how many
//! splices each candidate got.

use criterion::{criterion_group, criterion_main, Criterion};
use rstp_proto::geometry::Obstacles;
use rstp_proto::{Pose, Scene};
use rstp_server::pipeline::retime::{Limits, RetimeSettings};
use rstp_server::pipeline::splice::{SpliceSettings, Splicer};
use std::f64::consts::PI;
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

fn out_of_the_corner() -> Vec<Pose> {
    let (start, turned) = (Pose::new(0.0670, -0.0799, 2.0491), Pose::new(0.6, 0.03, PI));
    let mut p: Vec<Pose> = (0..12)
        .map(|j| {
            let f = j as f64 / 11.0;
            Pose::new(start.x + f * (turned.x - start.x), start.y + f * (turned.y - start.y), start.yaw + f * (PI - start.yaw))
        })
        .collect();
    p.extend((1..=28).map(|j| Pose::new(turned.x + 0.05 * j as f64, turned.y, PI)));
    let last = p[p.len() - 1];
    p.resize(128, last);
    p
}

fn jog() -> Vec<Pose> {
    let (x0, y0, h, l) = (0.9_f64, 1.2_f64, 0.3_f64, 0.4_f64);
    let mut p: Vec<Pose> = (0..60)
        .map(|j| {
            let x = x0 + 0.04 * j as f64;
            let u = ((x - (x0 + 1.2)) / l).clamp(0.0, 1.0);
            let slope = if (0.0..1.0).contains(&u) { h * (6.0 * u - 6.0 * u * u) / l } else { 0.0 };
            Pose::new(x, y0 + h * (3.0 * u * u - 2.0 * u * u * u), slope.atan())
        })
        .collect();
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
    let corner = out_of_the_corner();
    let n = splicer.splices(&corner, 0.0, &obstacles, &scene.vehicle, &limits, &timing).len();
    println!("splice/corner: {n} splices");
    c.bench_function("splice/corner", |b| {
        b.iter(|| splicer.splices(black_box(&corner), 0.0, &obstacles, &scene.vehicle, &limits, &timing))
    });
    let jog = jog();
    let got = splicer.bend_splice(&jog, 0.0, &obstacles, &scene.vehicle, &limits, &timing).is_some();
    println!("splice/bend: bend splice found: {got}");
    c.bench_function("splice/bend", |b| {
        b.iter(|| splicer.bend_splice(black_box(&jog), 0.0, &obstacles, &scene.vehicle, &limits, &timing))
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
