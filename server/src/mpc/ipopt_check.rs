//! Cross-check against CasADi + IPOPT (`scripts/mpc_reference/`).
//!
//! * `write_reference_problems` (ignored; run it to regenerate) writes the fixed problems to
//!   `scripts/mpc_reference/problems.json`;
//! * `scripts/mpc_reference/mpc_ipopt.py` solves them with IPOPT into
//!   `scripts/mpc_reference/fixtures/ipopt_solutions.json` (committed, so no Python is needed here);
//! * `matches_ipopt_optima` solves them with the Rust MPC and compares;
//! * `live_ipopt_script` reruns the script when `python3 -c "import casadi"` works (or the
//!   interpreter named by `RSTP_PYTHON`), and skips with a message otherwise.

use super::tests::{forward_then_reverse, straight_arc};
use super::*;
use crate::classical::reference_path::PathPoint;
use rstp_proto::MovingBox;
use std::path::PathBuf;

/// Relative tolerance on the optimal cost, Rust (default settings) vs IPOPT (tol 1e-10).
const COST_RTOL: f64 = 1e-5;
/// Largest difference of any input, Rust vs IPOPT (rad or m/s^2).
const CONTROL_ATOL: f64 = 5e-3;

#[derive(Debug, Clone, Serialize, Deserialize)]
struct RefProblem {
    name: String,
    settings: MpcSettings,
    vehicle: Vehicle,
    bounds: Bounds,
    state: State,
    previous_control: Control,
    reference: Vec<PathPoint>,
    s_cur: f64,
    v_ref: f64,
    obstacles: Vec<ObstaclePrediction>,
    initial_guess: Vec<Control>,
}

#[derive(Debug, Clone, Deserialize)]
struct RefSolution {
    name: String,
    controls: Vec<Control>,
    states: Vec<State>,
    reference: Vec<Pose>,
    cost: f64,
    ipopt_status: String,
}

#[derive(Debug, Clone, Deserialize)]
struct RefSolutions {
    solver: String,
    solutions: Vec<RefSolution>,
}

fn dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../scripts/mpc_reference")
}

fn problems() -> Vec<RefProblem> {
    let open = Bounds {
        x_min: -3.0,
        y_min: -3.0,
        x_max: 8.0,
        y_max: 8.0,
    };
    let curve = straight_arc();
    let curve_seg = curve.segments()[0].to_vec();
    let rev = forward_then_reverse();
    let rev_seg = rev.segments()[1].to_vec();
    let arc = |seg: &[PathPoint], s: &State| {
        ArcPath::new(seg)
            .map(|p| p.project(s.x, s.y, None))
            .unwrap_or(0.0)
    };
    let mut out = Vec::new();

    // 1. Static scene, tracking into the curve with a lateral and heading offset.
    let state = State::new(1.0, 0.08, 0.05, 0.8);
    out.push(RefProblem {
        name: "static_curve".into(),
        settings: MpcSettings::static_scene(),
        vehicle: Vehicle::f1tenth(),
        bounds: open,
        state,
        previous_control: Control {
            steer: 0.05,
            accel: 0.2,
        },
        s_cur: arc(&curve_seg, &state),
        reference: curve_seg.clone(),
        v_ref: 1.1,
        obstacles: vec![],
        initial_guess: vec![Control {
            steer: 0.05,
            accel: 0.2,
        }],
    });

    // 2. Static scene with active state bounds: speed limit 0.9 m/s and y <= 0.2 cutting the curve.
    let state = State::new(0.3, 0.0, 0.0, 0.7);
    let mut slow = Vehicle::f1tenth();
    slow.max_speed = 0.9;
    out.push(RefProblem {
        name: "static_bounds_active".into(),
        settings: MpcSettings::static_scene(),
        vehicle: slow,
        bounds: Bounds { y_max: 0.2, ..open },
        state,
        previous_control: Control {
            steer: 0.0,
            accel: 0.5,
        },
        s_cur: arc(&curve_seg, &state),
        reference: curve_seg.clone(),
        v_ref: 1.1,
        obstacles: vec![],
        initial_guess: vec![Control::default()],
    });

    // 3. A reverse segment from the shift point (still creeping forward), to rest at its end
    //    within the horizon.
    let state = State::new(1.15, 0.03, 0.04, 0.1);
    out.push(RefProblem {
        name: "reverse_to_rest".into(),
        settings: MpcSettings::static_scene(),
        vehicle: Vehicle::f1tenth(),
        bounds: open,
        state,
        previous_control: Control {
            steer: 0.0,
            accel: -1.0,
        },
        s_cur: arc(&rev_seg, &state),
        reference: rev_seg,
        v_ref: -1.1,
        obstacles: vec![],
        initial_guess: vec![Control {
            steer: 0.0,
            accel: -1.0,
        }],
    });

    // 4. Dynamic scene: a box crossing the straight ahead of the car.
    let settings = MpcSettings::dynamic_scene();
    let boxes = [MovingBox {
        length: 0.6,
        width: 0.4,
        x: 1.5,
        y: 0.7,
        yaw: -std::f64::consts::FRAC_PI_2,
        speed: 0.4,
        t_start: 0.0,
        t_end: 20.0,
    }];
    let state = State::new(0.6, 0.0, 0.0, 1.0);
    out.push(RefProblem {
        name: "dynamic_crossing".into(),
        obstacles: predict_obstacles(&boxes, 0.0, &settings),
        settings,
        vehicle: Vehicle::f1tenth(),
        bounds: open,
        state,
        previous_control: Control::default(),
        s_cur: arc(&curve_seg, &state),
        reference: curve_seg,
        v_ref: 1.1,
        initial_guess: vec![Control::default()],
    });
    out
}

#[test]
#[ignore = "regenerates scripts/mpc_reference/problems.json"]
fn write_reference_problems() {
    let text = serde_json::to_string_pretty(&problems()).unwrap();
    std::fs::write(dir().join("problems.json"), text + "\n").unwrap();
}

/// Equal JSON values, numbers to 1e-12 relative.
fn approx_eq(a: &serde_json::Value, b: &serde_json::Value) -> bool {
    use serde_json::Value as V;
    match (a, b) {
        (V::Number(x), V::Number(y)) => match (x.as_f64(), y.as_f64()) {
            (Some(x), Some(y)) => (x - y).abs() <= 1e-12 * x.abs().max(y.abs()).max(1.0),
            _ => x == y,
        },
        (V::Array(x), V::Array(y)) => {
            x.len() == y.len() && x.iter().zip(y).all(|(x, y)| approx_eq(x, y))
        }
        (V::Object(x), V::Object(y)) => {
            x.len() == y.len()
                && x.iter()
                    .all(|(k, v)| y.get(k).is_some_and(|w| approx_eq(v, w)))
        }
        _ => a == b,
    }
}

fn load_solutions(path: &std::path::Path) -> RefSolutions {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&text).unwrap()
}

/// Compare the Rust MPC with IPOPT's optima; returns the worst relative cost difference.
fn compare(solutions: &RefSolutions) -> f64 {
    // The committed problems are the ones this code builds (up to the last bit: serde_json's
    // default float parser is not exactly round-trip).
    let committed: Vec<RefProblem> =
        serde_json::from_str(&std::fs::read_to_string(dir().join("problems.json")).unwrap())
            .unwrap();
    let built = problems();
    assert!(
        approx_eq(&serde_json::to_value(&committed).unwrap(), &serde_json::to_value(&built).unwrap()),
        "scripts/mpc_reference/problems.json is stale: run the ignored test write_reference_problems and the script"
    );
    assert_eq!(solutions.solutions.len(), committed.len());
    let mut worst: f64 = 0.0;
    for (p, r) in committed.iter().zip(&solutions.solutions) {
        assert_eq!(p.name, r.name);
        assert!(
            r.ipopt_status.contains("Solve_Succeeded"),
            "{}: IPOPT status {}",
            p.name,
            r.ipopt_status
        );
        let mut mpc = Mpc::new(p.settings.clone(), &p.vehicle, p.bounds).unwrap();
        let problem = MpcProblem {
            state: p.state,
            previous_control: p.previous_control,
            reference: &p.reference,
            s_cur: p.s_cur,
            v_ref: p.v_ref,
            obstacles: &p.obstacles,
        };
        // Same reference.
        let (refs, _) = mpc.horizon_reference(&problem).unwrap();
        for (a, b) in refs.iter().zip(&r.reference) {
            assert!(
                (a.x - b.x).abs() < 1e-12
                    && (a.y - b.y).abs() < 1e-12
                    && (a.yaw - b.yaw).abs() < 1e-12,
                "{}",
                p.name
            );
        }
        // Same cost function: J_rust(u_ipopt) == J_ipopt.
        let (j_of_ipopt, x_of_ipopt) = mpc.evaluate(&problem, &r.controls).unwrap();
        assert!(
            (j_of_ipopt - r.cost).abs() <= 1e-10 * r.cost.abs().max(1.0),
            "{}: {j_of_ipopt} vs {}",
            p.name,
            r.cost
        );
        for (a, b) in x_of_ipopt.iter().zip(&r.states) {
            assert!(
                (a.x - b.x).abs() < 1e-9 && (a.v - b.v).abs() < 1e-9,
                "{}",
                p.name
            );
        }
        // Same optimum.
        let sol = mpc.solve(&problem, Some(&p.initial_guess)).unwrap();
        let rel = (sol.cost - r.cost) / r.cost.abs().max(1e-9);
        let du = sol
            .controls
            .iter()
            .zip(&r.controls)
            .map(|(a, b)| (a.steer - b.steer).abs().max((a.accel - b.accel).abs()))
            .fold(0.0, f64::max);
        eprintln!(
            "{:>22}: rust cost {:.9} ipopt {:.9} rel diff {:+.2e}, max |du| {:.2e}, {} iterations ({} outer), violation {:.1e}, {:.3} ms",
            p.name,
            sol.cost,
            r.cost,
            rel,
            du,
            sol.iterations,
            sol.outer_iterations,
            sol.max_violation,
            sol.solve_time.as_secs_f64() * 1e3
        );
        assert!(
            rel.abs() <= COST_RTOL,
            "{}: cost {} vs IPOPT {} (rel {rel:.2e})",
            p.name,
            sol.cost,
            r.cost
        );
        assert!(
            du <= CONTROL_ATOL,
            "{}: controls differ by {du:.2e}",
            p.name
        );
        // All constraints: inputs exactly, states within the stated tolerance.
        for c in &sol.controls {
            assert!(
                c.steer.abs() <= p.vehicle.max_steer && c.accel.abs() <= p.vehicle.max_accel,
                "{}",
                p.name
            );
        }
        let tol = p.settings.solver.constraint_tolerance;
        for s in &sol.states[1..] {
            assert!(
                s.x >= p.bounds.x_min - tol && s.x <= p.bounds.x_max + tol,
                "{}",
                p.name
            );
            assert!(
                s.y >= p.bounds.y_min - tol && s.y <= p.bounds.y_max + tol,
                "{}: y {}",
                p.name,
                s.y
            );
            assert!(
                s.v >= p.vehicle.min_speed - tol && s.v <= p.vehicle.max_speed + tol,
                "{}: v {}",
                p.name,
                s.v
            );
        }
        worst = worst.max(rel.abs());
    }
    worst
}

#[test]
fn matches_ipopt_optima() {
    let solutions = load_solutions(&dir().join("fixtures/ipopt_solutions.json"));
    let worst = compare(&solutions);
    eprintln!(
        "worst relative cost difference vs {}: {worst:.2e}",
        solutions.solver
    );
}

#[test]
fn live_ipopt_script() {
    let python = std::env::var("RSTP_PYTHON").unwrap_or_else(|_| "python3".into());
    let ok = std::process::Command::new(&python)
        .args(["-c", "import casadi"])
        .output()
        .map(|o| o.status.success());
    if !matches!(ok, Ok(true)) {
        eprintln!("skipping live_ipopt_script: `{python} -c \"import casadi\"` fails (pip install -r scripts/mpc_reference/requirements.txt, or set RSTP_PYTHON)");
        return;
    }
    let out = tempfile::tempdir().unwrap();
    let target = out.path().join("ipopt_solutions.json");
    let status = std::process::Command::new(&python)
        .arg(dir().join("mpc_ipopt.py"))
        .arg(dir().join("problems.json"))
        .arg("-o")
        .arg(&target)
        .status()
        .unwrap();
    assert!(status.success(), "mpc_ipopt.py failed");
    let live = load_solutions(&target);
    let committed = load_solutions(&dir().join("fixtures/ipopt_solutions.json"));
    for (a, b) in live.solutions.iter().zip(&committed.solutions) {
        assert!(
            (a.cost - b.cost).abs() <= 1e-8 * b.cost.abs().max(1.0),
            "{}: live {} vs committed {}",
            a.name,
            a.cost,
            b.cost
        );
    }
    compare(&live);
}
