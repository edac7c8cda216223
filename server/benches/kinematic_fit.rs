//! Benchmark of the kinematic fit (`rstp_server::pipeline::kinematic_fit`): one candidate of the planner's
//! horizon (128 states, dt 0.1 s) fitted onto the bicycle model by box-constrained iLQR.
//!
//! `cargo bench -p rstp-server --bench kinematic_fit`. Two candidates: a sample that slides
//! sideways (facing north, 0.6 m east and 1.5 m north in 6 s, then at rest on the goal) and a
//! drivable S-curve with 3 cm of position noise on every state. Prints the iterations once.

use criterion::{criterion_group, criterion_main, Criterion};
use rstp_proto::kinematics::rollout;
use rstp_proto::pose::wrap_angle;
use rstp_proto::{Control, Pose, State, Vehicle};
use rstp_server::pipeline::kinematic_fit::{fit, FitSettings};
use std::hint::black_box;

const N: usize = 128;

fn sliding() -> Vec<Pose> {
    (0..N)
        .map(|k| {
            let u = (k as f64 / 60.0).min(1.0);
            let e = u * u * (3.0 - 2.0 * u);
            Pose::new(0.6 * e, 1.5 * e, std::f64::consts::FRAC_PI_2)
        })
        .collect()
}

fn noisy_s_curve(car: &Vehicle) -> Vec<Pose> {
    let controls: Vec<Control> = (0..N - 1)
        .map(|k| Control {
            steer: 0.35 * ((k as f64) * 0.06).sin(),
            accel: if k < 10 { 1.0 } else if k >= N - 11 { -1.0 } else { 0.0 },
        })
        .collect();
    rollout(&State::new(0.0, 0.0, 0.0, 0.0), &controls, 0.1, car.wheelbase)
        .iter()
        .enumerate()
        .map(|(k, s)| Pose::new(s.x + 0.03 * (k as f64 * 1.7).sin(), s.y + 0.03 * (k as f64 * 2.3).cos(), wrap_angle(s.yaw)))
        .collect()
}

fn bench(c: &mut Criterion) {
    let car = Vehicle::f1tenth();
    let settings = FitSettings::default();
    for (name, poses) in [("sliding", sliding()), ("noisy_s_curve", noisy_s_curve(&car))] {
        let f = fit(&poses, &car, 0.1, &settings);
        println!("kinematic_fit/{name}: used {}, {} iterations, max deviation {:.3} m", f.used, f.iterations, f.max_deviation_m);
        c.bench_function(&format!("kinematic_fit/{name}"), |b| b.iter(|| fit(black_box(&poses), &car, 0.1, &settings)));
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
