//! Batch clearance of 8 trajectories x 128 poses against the lab map (the safety filter's
//! collision check), with and without a moving box.

use criterion::{criterion_group, criterion_main, Criterion};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rstp_proto::geometry::Obstacles;
use rstp_proto::{Pose, Scene};
use std::hint::black_box;
use std::path::Path;

fn batch(scene: &Scene) -> (Vec<Pose>, Vec<f64>) {
    // 8 random walks through the scene's bounds, 128 poses each, 0.1 s apart.
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let b = scene.bounds;
    let mut poses = Vec::with_capacity(8 * 128);
    for _ in 0..8 {
        let mut p = Pose::new(rng.random_range(0.0..4.0), rng.random_range(-0.2..4.0), rng.random_range(-3.1..3.1));
        for _ in 0..128 {
            poses.push(p);
            p.yaw += rng.random_range(-0.1..0.1);
            p.x = (p.x + 0.05 * p.yaw.cos()).clamp(b.x_min, b.x_max);
            p.y = (p.y + 0.05 * p.yaw.sin()).clamp(b.y_min, b.y_max);
        }
    }
    (poses, (0..128).map(|j| j as f64 * 0.1).collect())
}

fn bench(c: &mut Criterion) {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    for name in ["ss", "cs1"] {
        let scene = Scene::load(&root.join(format!("scenes/{name}.toml"))).expect("shipped scene");
        let world = scene.static_world().expect("lab map shapes");
        let obstacles = Obstacles::new(&world, &scene.obstacles);
        let (poses, times) = batch(&scene);
        c.bench_function(&format!("batch_clearance_8x128_{name}_cap1m"), |bch| {
            bch.iter(|| black_box(obstacles.batch_min_clearance(&scene.vehicle, black_box(&poses), &times, 1.0)))
        });
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
