//! Benchmark of the safety filter (`rstp_server::pipeline::safety_filter`): one batch of the paper's size,
//! N_filter = 8 candidates x L = 128 poses, on the lab scene CS_1 (static map + its moving box).
//!
//! `cargo bench -p rstp-server --bench safety_filter`. Timings: the whole `evaluate_batch`, the
//! clearance alone (`Obstacles::batch_min_clearance` over the 8 x 128 poses, the part that
//! dominates), `evaluate_batch` against an empty world (everything but the clearance), the
//! planner's clearance repair of the batch (`repair::repair`, default settings), one DDIM step's
//! clearance guidance of the batch as an x0 prediction (`guidance`), the tracking check and the
//! map's collision shapes.
//!
//! The candidates imitate a batch of samples around one mode: the first 128 poses (0.1 s apart) of
//! the Hybrid A* plan from CS_1's start, timed with the default speed profile, shifted sideways by
//! 0, +-1, +-2, +-3 and +4 cm (the lab's passages leave the plan only 1-6 cm). How many of them touch an obstacle is printed once (a touching
//! pose ends its clearance computation early, so collision-free candidates are the costly case).
//! Without a plan (the planner fails) the bench falls back to straight lines from the start.

use criterion::{criterion_group, criterion_main, Criterion};
use rstp_proto::geometry::{Obstacles, StaticWorld};
use rstp_proto::map::StaticMap;
use rstp_proto::{Pose, Scene};
use rstp_server::model::energy::Normalisation;
use rstp_server::model::guidance::{ClearanceGuide, GuidanceSettings};
use rstp_server::classical::hybrid_astar::{HybridAStar, HybridAStarConfig};
use rstp_server::classical::planner::{time_parametrize, SpeedProfile};
use rstp_server::pipeline::repair::RepairSettings;
use rstp_server::pipeline::safety_filter::{evaluate_batch, tracking_check, SafetyFilterSettings, RSTP_TRACKING_MARGIN};
use std::hint::black_box;
use std::path::Path;

/// Candidates per batch (the paper's N_filter).
const N_FILTER: usize = 8;
/// Poses per candidate (the paper's L).
const HORIZON: usize = 128;
/// Plan start times (s, scene time): at 0 the scene's box crosses the plan (at about 2.5 s) and
/// every candidate touches it early; at 8 s the box stands at its final pose (t_end = 7.1 s).
const T0S: [(&str, f64); 2] = [("box_crossing_t0_0", 0.0), ("box_parked_t0_8", 8.0)];

/// The batch as the sampler's x0 ([B, 4, L]: x, y normalised, cos, sin).
fn to_x0(batch: &[Vec<Pose>], norm: &Normalisation) -> Vec<f32> {
    let mut x0 = Vec::with_capacity(batch.len() * 4 * HORIZON);
    for c in batch {
        let states: Vec<[f32; 4]> = c.iter().map(|p| norm.state(p.x, p.y, p.yaw)).collect();
        for ch in 0..4 {
            x0.extend(states.iter().map(|s| s[ch]));
        }
    }
    x0
}

/// Sideways shift between neighbouring candidates (m).
const SHIFT: f64 = 0.01;

/// The plan's first `HORIZON` poses (padded with its last pose), or a straight line at 0.5 m/s.
fn nominal(scene: &Scene, start: Pose, dt: f64) -> Vec<Pose> {
    let planned = HybridAStar::new(scene, HybridAStarConfig::default()).ok().and_then(|p| p.plan(&start).ok());
    let profile = SpeedProfile { dt, ..SpeedProfile::default() };
    let mut poses: Vec<Pose> = match planned {
        Some(r) => time_parametrize(&r.path, &profile, 0.0).poses(),
        None => {
            eprintln!("Hybrid A* found no plan: straight-line candidates");
            (0..HORIZON).map(|j| Pose::new(start.x + 0.05 * j as f64, start.y, start.yaw)).collect()
        }
    };
    poses.truncate(HORIZON);
    let last = poses.last().copied().unwrap_or(start);
    poses.resize(HORIZON, last);
    poses
}

fn candidates(nominal: &[Pose]) -> Vec<Vec<Pose>> {
    (0..N_FILTER)
        .map(|i| {
            // 0, +1, -1, +2, -2, ... shifts.
            let k = i.div_ceil(2) as f64 * if i % 2 == 1 { 1.0 } else { -1.0 };
            let off = k * SHIFT;
            nominal
                .iter()
                .enumerate()
                .map(|(j, p)| {
                    // Blend the shift in over the first 10 poses: every candidate starts at the start pose.
                    let o = off * (j as f64 / 10.0).min(1.0);
                    Pose::new(p.x - o * p.yaw.sin(), p.y + o * p.yaw.cos(), p.yaw)
                })
                .collect()
        })
        .collect()
}

fn filter(c: &mut Criterion) {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenes/cs1.toml");
    let scene = match Scene::load(&path) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("safety_filter bench skipped: {e}");
            return;
        }
    };
    let world = match scene.static_world() {
        Ok(w) => w,
        Err(e) => {
            eprintln!("safety_filter bench skipped: {e}");
            return;
        }
    };
    let obstacles = Obstacles::new(&world, &scene.obstacles);
    let settings = SafetyFilterSettings::paper(&scene.vehicle);
    let start = scene.start.unwrap_or(scene.goal);
    let nominal = nominal(&scene, start, settings.dt);
    let batch = candidates(&nominal);
    let flat: Vec<Pose> = batch.iter().flatten().copied().collect();
    let empty_world = StaticWorld::new(&StaticMap::default()).ok();
    let mut g = c.benchmark_group("safety_filter");
    for (name, t0) in T0S {
        let verdict = evaluate_batch(&batch, t0, &obstacles, &scene.vehicle, &settings);
        let colliding = verdict.costs.iter().filter(|c| c.clearance <= 0.0).count();
        println!(
            "CS_1 {name}, {N_FILTER} x {HORIZON}: {colliding} candidates touch an obstacle; chosen {:?} ({:?}); (clearance m, at pose) {:?}",
            verdict.chosen,
            verdict.reason,
            verdict.costs.iter().map(|c| ((c.clearance * 1000.0).round() / 1000.0, c.clearance_step)).collect::<Vec<_>>()
        );
        let times: Vec<f64> = (0..HORIZON).map(|j| t0 + j as f64 * settings.dt).collect();
        g.bench_function(format!("evaluate_batch_8x128_cs1_{name}"), |b| {
            b.iter(|| black_box(evaluate_batch(black_box(&batch), t0, &obstacles, &scene.vehicle, &settings).chosen))
        });
        g.bench_function(format!("clearance_only_8x128_cs1_{name}"), |b| {
            b.iter(|| {
                black_box(obstacles.batch_min_clearance(&scene.vehicle, black_box(&flat), &times, settings.clearance_cap))
            })
        });
        // The planner's clearance repair of the batch (before the filter, `rstp_server::pipeline::repair`).
        let repair = RepairSettings::default();
        let repaired: Vec<Vec<Pose>> = batch.iter().map(|p| rstp_server::pipeline::repair::repair(p, t0, settings.dt, &obstacles, &scene.vehicle, &repair)).collect();
        let after = evaluate_batch(&repaired, t0, &obstacles, &scene.vehicle, &settings);
        println!(
            "CS_1 {name}: after the repair {} candidates touch an obstacle; (clearance m) {:?}",
            after.costs.iter().filter(|c| c.clearance <= 0.0).count(),
            after.costs.iter().map(|c| (c.clearance * 1000.0).round() / 1000.0).collect::<Vec<_>>()
        );
        g.bench_function(format!("repair_8x128_cs1_{name}"), |b| {
            b.iter(|| {
                for p in black_box(&batch) {
                    black_box(rstp_server::pipeline::repair::repair(p, t0, settings.dt, &obstacles, &scene.vehicle, &repair));
                }
            })
        });
        // One DDIM step's clearance guidance of the batch as an x0 prediction (`rstp_server::model::guidance`,
        // default settings; the sampler applies it at 7 of its 8 steps), normalised by the scene's
        // bounds.
        let bounds = &scene.bounds;
        let norm = Normalisation { x: [bounds.x_min, bounds.x_max], y: [bounds.y_min, bounds.y_max] };
        let x0 = to_x0(&batch, &norm);
        let guide = ClearanceGuide {
            obstacles: &obstacles,
            vehicle: &scene.vehicle,
            norm: &norm,
            t0,
            dt: settings.dt,
            settings: GuidanceSettings::default(),
        };
        g.bench_function(format!("guidance_step_8x128_cs1_{name}"), |b| {
            b.iter_batched(
                || x0.clone(),
                |mut x| {
                    guide.apply(0, 8, &mut x, HORIZON);
                    black_box(x)
                },
                criterion::BatchSize::SmallInput,
            )
        });
    }
    // The tracking check of RSTP's filter: the chosen candidate driven by the car's pure pursuit in
    // the simulated car (with the box parked: at t0 = 0 the nominal plan meets it), and the part of
    // it that builds the map's collision shapes.
    g.bench_function("tracking_check_128_cs1_box_parked_t0_8", |b| {
        b.iter(|| black_box(tracking_check(&scene, 8.0, black_box(&nominal), settings.dt, RSTP_TRACKING_MARGIN).is_ok()))
    });
    g.bench_function("static_world_build_lab_map", |b| b.iter(|| black_box(scene.static_world().is_ok())));
    if let Some(w) = &empty_world {
        let none = Obstacles::new(w, &[]);
        g.bench_function("evaluate_batch_8x128_no_obstacles", |b| {
            b.iter(|| black_box(evaluate_batch(black_box(&batch), 0.0, &none, &scene.vehicle, &settings).chosen))
        });
        let times: Vec<f64> = (0..HORIZON).map(|j| j as f64 * settings.dt).collect();
        g.bench_function("clearance_only_8x128_no_obstacles", |b| {
            b.iter(|| black_box(none.batch_min_clearance(&scene.vehicle, black_box(&flat), &times, settings.clearance_cap)))
        });
    }
    g.finish();
}

criterion_group!(benches, filter);
criterion_main!(benches);
