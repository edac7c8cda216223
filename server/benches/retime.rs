//! Benchmark of the retiming (`rstp_server::pipeline::retime`): one candidate of the planner's horizon (128
//! states, dt 0.1 s) that meets a moving box, given a new speed profile along its path by the
//! dynamic programme over time x arc length x speed.
//!
//! `cargo bench -p rstp-server --bench retime`. Two cases in an open world: a 6 m straight run at
//! 1 m/s that a box crosses when the car gets there (the time law lets it pass), and the same run
//! past the place where a box comes to rest beside it (the path is pushed clear first by the
//! clearance repair, then retimed). Prints each case's outcome once.

use criterion::{criterion_group, criterion_main, Criterion};
use rstp_proto::geometry::{Obstacles, StaticWorld};
use rstp_proto::map::StaticMap;
use rstp_proto::{MovingBox, Pose, Vehicle};
use rstp_server::pipeline::retime::{retime, Limits, RetimeSettings};
use std::f64::consts::FRAC_PI_2;
use std::hint::black_box;

fn straight() -> Vec<Pose> {
    (0..128).map(|j| Pose::new(0.1 * j.min(60) as f64, 0.0, 0.0)).collect()
}

fn bench(c: &mut Criterion) {
    let car = Vehicle::f1tenth();
    let world = StaticWorld::new(&StaticMap::default()).expect("an empty map is valid");
    let limits = Limits { max_yaw_step: 0.153, dt: 0.1 };
    let settings = RetimeSettings::default();
    let poses = straight();
    let crossing = [MovingBox { length: 0.6, width: 0.4, x: 3.2, y: -2.0, yaw: FRAC_PI_2, speed: 0.5, t_start: 0.0, t_end: 12.7 }];
    let parking = [MovingBox { length: 0.6, width: 0.4, x: 3.0, y: -1.95, yaw: FRAC_PI_2, speed: 0.5, t_start: 0.0, t_end: 3.0 }];
    for (name, boxes) in [("crossing_box", &crossing), ("box_parks_beside_the_path", &parking)] {
        let obs = Obstacles::new(&world, boxes);
        let r = retime(&poses, 0.0, &obs, &car, &limits, &settings);
        println!("retime/{name}: retimed {}", r.is_some());
        c.bench_function(&format!("retime/{name}"), |b| b.iter(|| retime(black_box(&poses), 0.0, &obs, &car, &limits, &settings)));
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
