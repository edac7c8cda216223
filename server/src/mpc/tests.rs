//! Closed-loop and solver tests of the MPC.

use super::*;
use crate::classical::reference_path::{Gear, ReferencePath};
use rstp_proto::geometry::StaticWorld;
use rstp_proto::map::StaticMap;
use rstp_proto::scene::Bounds;
use rstp_proto::{MovingBox, Scene};
use std::f64::consts::FRAC_PI_2;

/// A scene with the given static polygons and goal, generous bounds.
pub(crate) fn open_scene(goal: Pose, polygons: Vec<Vec<[f64; 2]>>) -> Scene {
    Scene {
        name: "test".into(),
        description: String::new(),
        vehicle: Vehicle::f1tenth(),
        map: StaticMap { polygons },
        goal,
        start: None,
        bounds: Bounds {
            x_min: -3.0,
            y_min: -3.0,
            x_max: 8.0,
            y_max: 8.0,
        },
        obstacles: Vec::new(),
        path: Default::default(),
        map_path: Default::default(),
        map_sha256: String::new(),
    }
}

/// Straight 1.5 m along +x, then a left quarter arc of radius 1.2 m (above the 0.76 m minimum).
pub(crate) fn straight_arc() -> ReferencePath {
    let mut pts = Vec::new();
    let ds = 0.05;
    let n_line = 30;
    for i in 0..=n_line {
        pts.push(PathPoint {
            x: i as f64 * ds,
            y: 0.0,
            yaw: 0.0,
            gear: Gear::Forward,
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
            gear: Gear::Forward,
        });
    }
    ReferencePath { points: pts }
}

/// Forward 1.2 m along +x, then reverse back 1.0 m along the same line (the car keeps heading 0).
pub(crate) fn forward_then_reverse() -> ReferencePath {
    let mut pts = Vec::new();
    for i in 0..=24 {
        pts.push(PathPoint {
            x: i as f64 * 0.05,
            y: 0.0,
            yaw: 0.0,
            gear: Gear::Forward,
        });
    }
    for i in 1..=20 {
        pts.push(PathPoint {
            x: 1.2 - i as f64 * 0.05,
            y: 0.0,
            yaw: 0.0,
            gear: Gear::Reverse,
        });
    }
    ReferencePath { points: pts }
}

fn end_pose(p: &ReferencePath) -> Pose {
    p.points.last().map(PathPoint::pose).unwrap_or_default()
}

#[test]
fn single_solve_meets_bounds_and_tracks() {
    let path = straight_arc();
    let settings = MpcSettings::static_scene();
    let bounds = Bounds {
        x_min: -3.0,
        y_min: -3.0,
        x_max: 8.0,
        y_max: 8.0,
    };
    let mut mpc = Mpc::new(settings, &Vehicle::f1tenth(), bounds).unwrap();
    let seg = path.segments()[0];
    let problem = MpcProblem {
        state: State::new(0.0, 0.1, 0.1, 0.0),
        previous_control: Control::default(),
        reference: seg,
        s_cur: 0.0,
        v_ref: 1.1,
        obstacles: &[],
    };
    let sol = mpc.solve(&problem, None).unwrap();
    assert_eq!(sol.controls.len(), 20);
    assert_eq!(sol.states.len(), 21);
    assert!(sol.converged, "{sol:?}");
    for c in &sol.controls {
        assert!(c.steer.abs() <= 0.4 + 1e-12 && c.accel.abs() <= 2.0 + 1e-12);
    }
    assert!(sol.max_violation <= 1e-4);
    // It accelerates forward towards the reference.
    assert!(sol.controls[0].accel > 0.5);
    assert!(sol.states[20].x > 1.0, "{:?}", sol.states[20]);
    // The solution is a (local) optimum: random feasible perturbations do not lower the cost.
    let (j, _) = mpc.evaluate(&problem, &sol.controls).unwrap();
    assert!((j - sol.cost).abs() < 1e-9);
    for i in 0..40 {
        let mut c = sol.controls.clone();
        let k = i % 20;
        let d = if i % 2 == 0 { 1e-3 } else { -1e-3 };
        c[k].steer = (c[k].steer + d).clamp(-0.4, 0.4);
        c[(k + 7) % 20].accel = (c[(k + 7) % 20].accel - d).clamp(-2.0, 2.0);
        let (jp, _) = mpc.evaluate(&problem, &c).unwrap();
        assert!(
            jp >= sol.cost - 1e-6,
            "perturbation {i} lowered the cost: {jp} < {}",
            sol.cost
        );
    }
}

#[test]
fn active_speed_bound_goes_through_the_alm() {
    // A speed limit below the reference speed: the ALM must hold v <= 0.6.
    let path = straight_arc();
    let settings = MpcSettings::static_scene();
    let mut vehicle = Vehicle::f1tenth();
    vehicle.max_speed = 0.6;
    let bounds = Bounds {
        x_min: -3.0,
        y_min: -3.0,
        x_max: 8.0,
        y_max: 8.0,
    };
    let mut mpc = Mpc::new(settings, &vehicle, bounds).unwrap();
    let seg = path.segments()[0];
    let problem = MpcProblem {
        state: State::new(0.0, 0.0, 0.0, 0.5),
        previous_control: Control::default(),
        reference: seg,
        s_cur: 0.0,
        v_ref: 1.1,
        obstacles: &[],
    };
    let sol = mpc.solve(&problem, None).unwrap();
    assert!(
        sol.outer_iterations > 0,
        "the speed bound should be active: {sol:?}"
    );
    let vmax = sol.states.iter().map(|s| s.v).fold(f64::MIN, f64::max);
    assert!(vmax <= 0.6 + 1e-4, "v max {vmax}");
    assert!(
        vmax >= 0.6 - 1e-2,
        "the bound should be active, v max {vmax}"
    );
}

#[test]
fn closed_loop_straight_arc_reaches_the_end_at_rest() {
    let path = straight_arc();
    let goal = end_pose(&path);
    let scene = open_scene(goal, vec![]);
    let settings = MpcSettings::static_scene();
    let start = State::new(0.0, 0.0, 0.0, 0.0);
    let demo = run_closed_loop(&scene, start, &path, &settings, &[], 30.0).unwrap();
    assert_eq!(demo.attempts, 1);
    assert_eq!(demo.v_ref, 1.1);
    assert_eq!(demo.states[0], start);
    assert_eq!(demo.states.len(), demo.controls.len() + 1);
    let last = demo.states.last().unwrap();
    assert!((last.x - goal.x).hypot(last.y - goal.y) <= 0.15, "{last:?}");
    assert!(last.v.abs() <= 0.05);
    // Constraints on every applied input and state.
    for c in &demo.controls {
        assert!(c.steer.abs() <= 0.4 + 1e-12 && c.accel.abs() <= 2.0 + 1e-12);
    }
    for s in &demo.states {
        assert!(s.v.abs() <= 2.5 && scene.bounds.contains(s.x, s.y));
    }
    assert!(demo.max_constraint_violation <= settings.solver.constraint_tolerance);
    // The states follow the model exactly.
    for (k, c) in demo.controls.iter().enumerate() {
        let next = rstp_proto::kinematics::step(&demo.states[k], c, 0.1, 0.319);
        assert_eq!(next, demo.states[k + 1]);
    }
    // It actually drove at about the reference speed.
    let vmax = demo.states.iter().map(|s| s.v).fold(0.0, f64::max);
    assert!(vmax > 0.9 && vmax < 1.4, "v max {vmax}");
    eprintln!(
        "straight+arc: {} steps, mean solve {:.2} ms, max {:.2} ms, mean iterations {:.1}, unconverged {}",
        demo.controls.len(),
        demo.mean_solve_time * 1e3,
        demo.max_solve_time * 1e3,
        demo.mean_iterations,
        demo.unconverged_solves
    );
}

#[test]
fn reverse_segment_is_driven_with_negative_speed() {
    let path = forward_then_reverse();
    let goal = end_pose(&path);
    let scene = open_scene(goal, vec![]);
    let settings = MpcSettings::static_scene();
    let demo = run_closed_loop(
        &scene,
        State::new(0.0, 0.0, 0.0, 0.0),
        &path,
        &settings,
        &[],
        30.0,
    )
    .unwrap();
    assert_eq!(demo.segment_ends.len(), 2);
    let shift = demo.segment_ends[0];
    let at_shift = demo.states[shift];
    assert!(
        (at_shift.x - 1.2).abs() <= 0.1 && at_shift.v.abs() <= 0.05,
        "{at_shift:?}"
    );
    let v_after = demo.states[shift..].iter().map(|s| s.v).fold(0.0, f64::min);
    assert!(v_after < -0.5, "reverse speed {v_after}");
    let v_before = demo.states[..=shift]
        .iter()
        .map(|s| s.v)
        .fold(0.0, f64::max);
    assert!(v_before > 0.5);
    let last = demo.states.last().unwrap();
    assert!(
        (last.x - 0.2).abs() <= 0.15 && last.v.abs() <= 0.05,
        "{last:?}"
    );
    assert!(demo.max_constraint_violation <= settings.solver.constraint_tolerance);
}

#[test]
fn collision_with_the_static_map_is_reported() {
    let path = straight_arc();
    // A wall across the straight part.
    let wall = vec![[0.9, -0.5], [1.0, -0.5], [1.0, 0.5], [0.9, 0.5]];
    let scene = open_scene(end_pose(&path), vec![wall]);
    let settings = MpcSettings::static_scene();
    let err = run_closed_loop(
        &scene,
        State::new(0.0, 0.0, 0.0, 0.0),
        &path,
        &settings,
        &[],
        30.0,
    )
    .unwrap_err();
    assert!(
        matches!(
            err,
            DemoFailure::Collision {
                with: CollisionWith::StaticMap,
                ..
            }
        ),
        "{err}"
    );
    assert_eq!(err.reason(), "collision_static");
    // The drive keeps what was executed up to the collision (the evaluation's tracking error).
    let world = StaticWorld::new(&scene.map).unwrap();
    let run = drive(&scene, &world, State::new(0.0, 0.0, 0.0, 0.0), &path, &settings, &[], 30.0, 1.1);
    assert!(matches!(run.result, Err(DemoFailure::Collision { with: CollisionWith::StaticMap, .. })));
    let r = &run.run;
    assert!(r.states.len() > 5 && r.states.len() == r.controls.len() + 1);
    assert_eq!(r.static_clearance.len(), r.states.len());
    assert!(run.min_clearance() <= 0.0 && r.static_clearance[..r.states.len() - 1].iter().all(|&c| c > 0.0));
    assert!(r.states.last().unwrap().x > 0.5);
}

#[test]
fn dynamic_scene_keeps_away_from_the_moving_box() {
    // A box crossing the straight part (at x = 1.2 m, about when the car gets there) and driving
    // on away from the goal; the obstacle term slows or deflects the car.
    let path = straight_arc();
    let scene = open_scene(end_pose(&path), vec![]);
    let settings = MpcSettings::dynamic_scene();
    let boxes = [MovingBox {
        length: 0.6,
        width: 0.4,
        x: 1.2,
        y: 0.6,
        yaw: -FRAC_PI_2,
        speed: 0.4,
        t_start: 0.0,
        t_end: 20.0,
    }];
    let start = State::new(0.0, 0.0, 0.0, 0.0);
    let with = run_closed_loop_at(&scene, start, &path, &settings, &boxes, 40.0, 1.1).unwrap();
    assert!(with.box_clearance.iter().all(|&c| c > 0.0));
    eprintln!(
        "dynamic: {} steps, min box clearance {:.3} m, mean solve {:.2} ms, mean iterations {:.1}",
        with.controls.len(),
        with.box_clearance
            .iter()
            .copied()
            .fold(f64::INFINITY, f64::min),
        with.mean_solve_time * 1e3,
        with.mean_iterations
    );
    // Without the obstacle term the same settings drive into the box's path earlier.
    let mut blind = settings.clone();
    blind.gamma = 0.0;
    let without = run_closed_loop_at(&scene, start, &path, &blind, &boxes, 40.0, 1.1);
    let min_with = with
        .box_clearance
        .iter()
        .copied()
        .fold(f64::INFINITY, f64::min);
    match without {
        Ok(d) => {
            let min_without = d
                .box_clearance
                .iter()
                .copied()
                .fold(f64::INFINITY, f64::min);
            assert!(
                min_with > min_without,
                "clearance with the term {min_with} vs without {min_without}"
            );
        }
        Err(e) => assert!(
            matches!(
                e,
                DemoFailure::Collision {
                    with: CollisionWith::MovingBox,
                    ..
                }
            ),
            "{e}"
        ),
    }
}

#[test]
fn timeout_and_invalid_inputs() {
    let path = straight_arc();
    let scene = open_scene(end_pose(&path), vec![]);
    let settings = MpcSettings::static_scene();
    let err = run_closed_loop(
        &scene,
        State::new(0.0, 0.0, 0.0, 0.0),
        &path,
        &settings,
        &[],
        0.5,
    )
    .unwrap_err();
    assert!(matches!(err, DemoFailure::Timeout { .. }), "{err}");
    let err = run_closed_loop(
        &scene,
        State::default(),
        &ReferencePath::default(),
        &settings,
        &[],
        5.0,
    )
    .unwrap_err();
    assert_eq!(err.reason(), "invalid");
}

#[test]
fn goal_not_reached_when_the_path_ends_elsewhere() {
    let path = forward_then_reverse();
    // The goal is far from the path's end.
    let scene = open_scene(Pose::new(3.0, 3.0, 0.0), vec![]);
    let mut settings = MpcSettings::static_scene();
    settings.v_ref_min = settings.v_ref_start; // one attempt
    let err = run_closed_loop(
        &scene,
        State::new(0.0, 0.0, 0.0, 0.0),
        &path,
        &settings,
        &[],
        30.0,
    )
    .unwrap_err();
    assert!(matches!(err, DemoFailure::GoalNotReached { .. }), "{err}");
}
