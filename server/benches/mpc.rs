//! Benchmarks of the data-generating MPC (`rstp_server::mpc`): one warm-started MPC step
//! (static and dynamic settings) and whole closed-loop demonstrations.
//!
//! `cargo bench -p rstp-server --bench mpc`. The single-step benchmarks solve the second of two
//! consecutive receding-horizon problems (warm start = shifted previous solution). Each closed-loop benchmark also prints the mean
//! solve time per MPC step and the steps per demonstration once.

use criterion::{criterion_group, criterion_main, Criterion};
use rstp_proto::map::StaticMap;
use rstp_proto::scene::Bounds;
use rstp_proto::{Control, MovingBox, Pose, Scene, State, Vehicle};
use rstp_server::mpc::{predict_obstacles, run_closed_loop, Mpc, MpcProblem, MpcSettings};
use rstp_server::classical::reference_path::{Gear, PathPoint, ReferencePath};
use std::f64::consts::{FRAC_PI_2, PI};
use std::hint::black_box;

const BOUNDS: Bounds = Bounds {
    x_min: -3.0,
    y_min: -3.0,
    x_max: 8.0,
    y_max: 8.0,
};

/// About 10 m with one gear shift: 1.5 m straight, a left quarter arc (r = 1.2 m), 2 m straight
/// up, then 1.5 m reversing back down — a demonstration of ~110-130 steps at 1.1 m/s.
fn path() -> ReferencePath {
    let ds = 0.05;
    let mut pts = Vec::new();
    let fwd = Gear::Forward;
    for i in 0..=30 {
        pts.push(PathPoint {
            x: i as f64 * ds,
            y: 0.0,
            yaw: 0.0,
            gear: fwd,
        });
    }
    let r = 1.2;
    let n_arc = ((r * FRAC_PI_2) / ds).round() as usize;
    for i in 1..=n_arc {
        let th = FRAC_PI_2 * i as f64 / n_arc as f64;
        pts.push(PathPoint {
            x: 1.5 + r * th.sin(),
            y: r * (1.0 - th.cos()),
            yaw: th,
            gear: fwd,
        });
    }
    for i in 1..=40 {
        pts.push(PathPoint {
            x: 2.7,
            y: 1.2 + i as f64 * ds,
            yaw: FRAC_PI_2,
            gear: fwd,
        });
    }
    for i in 1..=30 {
        pts.push(PathPoint {
            x: 2.7,
            y: 3.2 - i as f64 * ds,
            yaw: FRAC_PI_2,
            gear: Gear::Reverse,
        });
    }
    ReferencePath { points: pts }
}

fn scene(goal: Pose) -> Scene {
    Scene {
        name: "bench".into(),
        description: String::new(),
        vehicle: Vehicle::f1tenth(),
        map: StaticMap::default(),
        goal,
        start: None,
        bounds: BOUNDS,
        obstacles: Vec::new(),
        path: Default::default(),
        map_path: Default::default(),
        map_sha256: String::new(),
    }
}

/// The paper's moving box (0.6 m x 0.4 m at 0.4 m/s) crossing the vertical leg at y = 1.6 about
/// when the car gets there, then driving on away from the goal.
fn moving_box() -> MovingBox {
    MovingBox {
        length: 0.6,
        width: 0.4,
        x: 4.5,
        y: 1.6,
        yaw: PI,
        speed: 0.4,
        t_start: 0.0,
        t_end: 20.0,
    }
}

fn bench(c: &mut Criterion) {
    let p = path();
    let goal = p.points.last().map(PathPoint::pose).unwrap_or_default();
    let sc = scene(goal);
    let start = State::new(0.0, 0.05, 0.05, 0.0);

    // One MPC step, warm-started from the shifted previous solution.
    for (name, settings, boxes) in [
        ("mpc_step_static", MpcSettings::static_scene(), vec![]),
        (
            "mpc_step_dynamic",
            MpcSettings::dynamic_scene(),
            vec![moving_box()],
        ),
    ] {
        let mut mpc = Mpc::new(settings.clone(), &sc.vehicle, BOUNDS).unwrap();
        let seg = p.segments()[0];
        let state = State::new(1.2, 0.05, 0.05, 1.0);
        let preds = predict_obstacles(&boxes, 2.0, &settings);
        let problem = MpcProblem {
            state,
            previous_control: Control {
                steer: 0.05,
                accel: 0.0,
            },
            reference: seg,
            s_cur: 1.2,
            v_ref: 1.1,
            obstacles: &preds,
        };
        // The next receding-horizon problem: the first input applied, warm start = the previous
        // solution shifted by one step (what the closed loop does).
        let first = mpc.solve(&problem, None).unwrap();
        let mut warm: Vec<Control> = first.controls[1..].to_vec();
        warm.push(*first.controls.last().unwrap());
        let next_state = rstp_proto::kinematics::step(
            &state,
            &first.controls[0],
            settings.ts,
            sc.vehicle.wheelbase,
        );
        let arc = rstp_server::mpc::ArcPath::new(seg).unwrap();
        let next_preds = predict_obstacles(&boxes, 2.0 + settings.ts, &settings);
        let problem = MpcProblem {
            state: next_state,
            previous_control: first.controls[0],
            s_cur: arc.project(next_state.x, next_state.y, Some((1.2, 0.5, 1.0))),
            obstacles: &next_preds,
            ..problem
        };
        let probe = mpc.solve(&problem, Some(&warm)).unwrap();
        eprintln!(
            "{name}: first solve {} iterations; warm-started next step {} iterations, converged {}",
            first.iterations, probe.iterations, probe.converged
        );
        c.bench_function(name, |b| {
            b.iter(|| black_box(mpc.solve(black_box(&problem), Some(&warm)).unwrap()))
        });
    }

    // Whole demonstrations.
    for (name, settings, boxes) in [
        ("demo_static", MpcSettings::static_scene(), vec![]),
        (
            "demo_dynamic",
            MpcSettings::dynamic_scene(),
            vec![moving_box()],
        ),
    ] {
        let d = run_closed_loop(&sc, start, &p, &settings, &boxes, 60.0).unwrap();
        eprintln!(
            "{name}: {} steps, v_ref {}, mean solve {:.3} ms/step, max {:.3} ms, mean iterations {:.1}, unconverged {}, {:.1} ms per demonstration",
            d.controls.len(),
            d.v_ref,
            d.mean_solve_time * 1e3,
            d.max_solve_time * 1e3,
            d.mean_iterations,
            d.unconverged_solves,
            d.total_time * 1e3
        );
        let mut group = c.benchmark_group("closed_loop");
        group.sample_size(10);
        group.bench_function(name, |b| {
            b.iter(|| black_box(run_closed_loop(&sc, start, &p, &settings, &boxes, 60.0).unwrap()))
        });
        group.finish();
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
