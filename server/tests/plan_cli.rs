//! `rstp-server plan` end to end, with the random-init fixture bundles (they plan nothing sensible:
//! these tests check the mechanics — JSON schema, stop / ok, inpainting, determinism, refusals).

use std::path::{Path, PathBuf};
use std::process::Command;

use serde_json::Value;

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}
fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/models")
        .join(name)
}
fn scene(name: &str) -> PathBuf {
    root().join("scenes").join(format!("{name}.toml"))
}

struct Out {
    code: Option<i32>,
    stdout: String,
    stderr: String,
}

fn plan(args: &[&str]) -> Out {
    plan_env(args, &[])
}

fn plan_env(args: &[&str], env: &[(&str, &str)]) -> Out {
    server(&[&["plan"], args].concat(), env)
}

/// `rstp-server ARGS` with extra environment variables.
fn server(args: &[&str], env: &[(&str, &str)]) -> Out {
    let o = Command::new(env!("CARGO_BIN_EXE_rstp-server"))
        .args(args)
        .env("RUST_LOG", "warn")
        .envs(env.iter().copied())
        .output()
        .expect("run rstp-server");
    Out {
        code: o.status.code(),
        stdout: String::from_utf8_lossy(&o.stdout).into(),
        stderr: String::from_utf8_lossy(&o.stderr).into(),
    }
}

/// `plan` with the fixture bundles given explicitly.
fn plan_fixtures(scene_file: &Path, extra: &[&str]) -> Out {
    let (stm, dym) = (
        fixture("stm_fixture.manifest.json"),
        fixture("dym_fixture.manifest.json"),
    );
    let mut args = vec![
        "--scene".to_string(),
        scene_file.display().to_string(),
        "--base".into(),
        stm.display().to_string(),
        "--obstacle-model".into(),
        dym.display().to_string(),
    ];
    args.extend(extra.iter().map(|s| s.to_string()));
    let refs: Vec<&str> = args.iter().map(String::as_str).collect();
    plan(&refs)
}

fn json(o: &Out) -> Value {
    assert_eq!(o.code, Some(0), "stderr: {}", o.stderr);
    serde_json::from_str(o.stdout.trim()).unwrap_or_else(|e| panic!("not JSON ({e}): {}", o.stdout))
}

/// The stable keys and their types.
fn check_schema(v: &Value) {
    let status = v["status"].as_str().expect("status is a string");
    assert!(status == "ok" || status == "stop", "{status}");
    let traj = v["trajectory"].as_array().expect("trajectory is a list");
    for p in traj {
        for k in ["t", "x", "y", "yaw", "v"] {
            assert!(p[k].is_f64(), "trajectory point {k}: {p}");
        }
    }
    assert!(
        v["costs"].is_object() || v["costs"].is_null(),
        "costs: {}",
        v["costs"]
    );
    assert!(v["retries"].is_u64(), "retries: {}", v["retries"]);
    for k in ["inference", "filter", "total"] {
        let t = v["timing_ms"][k]
            .as_f64()
            .unwrap_or_else(|| panic!("timing_ms.{k}: {}", v["timing_ms"]));
        assert!(t >= 0.0 && t.is_finite());
    }
    assert!(v["timing_ms"]["total"].as_f64() >= v["timing_ms"]["inference"].as_f64());
    // Per stage: the sampler's time is the inference; the stages the request ran, in order.
    assert_eq!(v["timing_ms"]["stages"]["sample"], v["timing_ms"]["inference"], "{}", v["timing_ms"]);
    let stages: Vec<&str> = v["stages"].as_array().map(|a| a.iter().filter_map(|s| s.as_str()).collect()).unwrap_or_default();
    assert_eq!(stages.first(), Some(&"sample"), "stages: {}", v["stages"]);
}

/// `traj` ends at the goal of `sc` and keeps every pose clear of the map and of each box where
/// that box is at the pose's time.
fn assert_at_goal_and_clear(sc: &rstp_proto::Scene, traj: &rstp_proto::Trajectory) {
    let last = traj.points[traj.len() - 1].pose();
    assert!((last.x - sc.goal.x).hypot(last.y - sc.goal.y) < 0.05, "ends at {last:?}");
    let world = sc.static_world().unwrap();
    let obstacles = rstp_proto::geometry::Obstacles::new(&world, &sc.obstacles);
    for p in &traj.points {
        assert!(!obstacles.collides(&sc.vehicle, &p.pose(), p.t), "touches the map or a box at t = {}", p.t);
    }
}

/// A copy of SS with a parked box on the goal: every candidate ends on the goal (inpainted), so
/// every candidate collides and the filter rejects every batch, whatever the models.
fn blocked_goal_scene(dir: &Path) -> PathBuf {
    let ss = rstp_proto::Scene::load(&scene("ss")).unwrap();
    let g = ss.goal;
    let text = format!(
        r#"name = "SS_blocked"
vehicle = "f1tenth"
[map]
format = "tpcap"
file = {map:?}
[goal]
x = {gx}
y = {gy}
yaw = {gyaw}
[start]
x = 0.86
y = 0.03
yaw = 0.0
[[obstacles]]
length = 0.3
width = 0.3
x = {gx}
y = {gy}
yaw = 0.0
speed = 0.0
t_start = 0.0
t_end = 100.0
"#,
        map = ss.map_path.canonicalize().unwrap().display().to_string(),
        gx = g.x,
        gy = g.y,
        gyaw = g.yaw
    );
    let p = dir.join("blocked.toml");
    std::fs::write(&p, text).unwrap();
    p
}

#[test]
fn plan_cli_stops_with_an_empty_trajectory_when_the_filter_rejects_everything() {
    let dir = tempfile::tempdir().unwrap();
    let s = blocked_goal_scene(dir.path());
    let svg = dir.path().join("pics/plan.svg");
    let o = plan_fixtures(&s, &["--json", "--svg", svg.to_str().unwrap()]);
    let v = json(&o);
    check_schema(&v);
    assert_eq!(v["status"], "stop");
    assert_eq!(v["trajectory"], serde_json::json!([]));
    assert!(v["costs"].is_null());
    let n = rstp_server::pipeline::safety_filter::DEFAULT_N_RETRY;
    assert_eq!(v["retries"], n - 1, "{n} batches drawn (N_retry = {n}): {} retries", n - 1);
    assert_eq!(v["batches"], n);
    let rej = v["rejections"].as_array().unwrap();
    assert_eq!(rej.len(), n);
    // --batches sets N_retry; at least one batch.
    let two = json(&plan_fixtures(&s, &["--json", "--batches", "2"]));
    assert_eq!((two["batches"].as_u64(), two["rejections"].as_array().map(Vec::len)), (Some(2), Some(2)));
    assert_eq!(&two["rejections"].as_array().unwrap()[..], &rej[..2], "the same noise seeds, the same verdicts");
    let zero = plan_fixtures(&s, &["--json", "--batches", "0"]);
    assert_eq!(zero.code, Some(2), "{}", zero.stderr);
    assert!(zero.stderr.contains("--batches"), "{}", zero.stderr);
    // Each batch is rejected for a reason of the filter: its least-cost candidate collides, or
    // (random-init fixture models) jumps faster than the car can drive, which the speed check counts
    // as colliding, or no candidate at all passes the yaw-increment check (the default filter,
    // `SafetyFilterSettings::rstp`, picks among the candidates that pass it).
    assert!(
        rej.iter().all(|r| {
            let r = r.as_str().unwrap_or("");
            r.contains("collides") || r.contains("faster than the speed limit") || r.contains("no candidate passes the yaw-increment check")
        }),
        "{rej:?}"
    );
    // the picture: 3 x 8 faint candidates, nothing chosen
    let pic = std::fs::read_to_string(&svg).unwrap();
    assert!(pic.starts_with("<svg") || pic.starts_with("<?xml"));
    assert!(pic.matches("traj-candidate").count() >= 24);
    assert!(!pic.contains("traj-chosen"));
}

#[test]
fn plan_cli_without_filter_takes_the_first_candidate_from_start_to_goal() {
    let cs1 = rstp_proto::Scene::load(&scene("cs1")).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let svg = dir.path().join("nsf.svg");
    let o = plan_fixtures(
        &scene("cs1"),
        &[
            "--json",
            "--filter", "off",
            "--seed",
            "11",
            "--svg",
            svg.to_str().unwrap(),
        ],
    );
    let v = json(&o);
    check_schema(&v);
    assert_eq!(v["status"], "ok");
    assert_eq!(v["retries"], 0);
    assert_eq!(v["filter"], false);
    assert_eq!(v["obstacle_terms"], 1);
    assert_eq!(v["chosen"], serde_json::json!({"batch": 0, "index": 0, "fit_of": null, "retime_of": null, "splice_of": null}));
    assert!(
        v["costs"].is_object(),
        "report-only costs of the chosen candidate"
    );
    let t = v["trajectory"].as_array().unwrap();
    assert_eq!(t.len(), 128);
    let f = |p: &Value, k: &str| p[k].as_f64().unwrap();
    let start = cs1.start.unwrap();
    let (a, b) = (&t[0], &t[127]);
    assert_eq!(f(a, "t"), 0.0);
    assert!((f(b, "t") - 12.7).abs() < 1e-9);
    assert!(
        (f(a, "x") - start.x).abs() < 1e-4 && (f(a, "y") - start.y).abs() < 1e-4,
        "{a}"
    );
    assert!(
        rstp_proto::pose::wrap_angle(f(a, "yaw") - start.yaw).abs() < 1e-5,
        "{a}"
    );
    let g = cs1.goal;
    assert!(
        (f(b, "x") - g.x).abs() < 1e-4 && (f(b, "y") - g.y).abs() < 1e-4,
        "{b}"
    );
    assert!(
        rstp_proto::pose::wrap_angle(f(b, "yaw") - g.yaw).abs() < 1e-5,
        "{b}"
    );
    assert_eq!(f(b, "v"), 0.0);
    // what `rstp-onboard track` reads: the whole object parses as a trajectory
    let traj = rstp_proto::Trajectory::from_json(&o.stdout).unwrap();
    assert_eq!(traj.len(), 128);
    let pic = std::fs::read_to_string(&svg).unwrap();
    assert!(pic.contains("traj-chosen") && pic.matches("traj-candidate").count() >= 8);
}

#[test]
fn plan_cli_same_seed_same_output() {
    let strip = |mut v: Value| {
        v.as_object_mut().unwrap().remove("timing_ms");
        v
    };
    let a = strip(json(&plan_fixtures(
        &scene("cs1"),
        &["--json", "--filter", "off", "--seed", "5"],
    )));
    let b = strip(json(&plan_fixtures(
        &scene("cs1"),
        &["--json", "--filter", "off", "--seed", "5"],
    )));
    assert_eq!(a, b);
    let c = strip(json(&plan_fixtures(
        &scene("cs1"),
        &["--json", "--filter", "off", "--seed", "6"],
    )));
    assert_ne!(a["trajectory"], c["trajectory"]);
}

#[test]
fn plan_cli_text_output_and_the_filtered_plan_with_fixtures() {
    // With the filter on, the random-init fixtures give whatever they give (a stop in practice);
    // the mechanics: the text names the status, the retries and the timing.
    let o = plan_fixtures(&scene("ss"), &["--seed", "1"]);
    assert_eq!(o.code, Some(0), "{}", o.stderr);
    assert!(o.stdout.contains("plan on scene SS"), "{}", o.stdout);
    assert!(
        o.stdout.contains(": ok") || o.stdout.contains(": stop"),
        "{}",
        o.stdout
    );
    assert!(
        o.stdout.contains("retries:")
            && o.stdout.contains("timing:")
            && o.stdout.contains("rule shared"),
        "{}",
        o.stdout
    );
    // the same request as JSON has the schema
    check_schema(&json(&plan_fixtures(
        &scene("ss"),
        &["--seed", "1", "--json"],
    )));
}

#[test]
fn plan_cli_refuses_a_corrupt_model_with_the_loaders_message() {
    let dir = tempfile::tempdir().unwrap();
    for f in ["stm_fixture.manifest.json", "stm_fixture.onnx"] {
        std::fs::copy(fixture(f), dir.path().join(f)).unwrap();
    }
    let onnx = dir.path().join("stm_fixture.onnx");
    let mut bytes = std::fs::read(&onnx).unwrap();
    let i = bytes.len() / 3;
    bytes[i] ^= 0x40;
    std::fs::write(&onnx, &bytes).unwrap();
    let m = dir.path().join("stm_fixture.manifest.json");
    let o = plan(&[
        "--scene",
        scene("ss").to_str().unwrap(),
        "--base",
        m.to_str().unwrap(),
        "--json",
    ]);
    assert_ne!(o.code, Some(0));
    assert!(o.stdout.is_empty(), "no plan: {}", o.stdout);
    assert!(
        o.stderr.contains("stm_fixture.onnx")
            && o.stderr.contains("sha256")
            && o.stderr.contains("corrupt"),
        "{}",
        o.stderr
    );
}

#[test]
fn plan_cli_without_the_runtime_library_says_where_it_looked_and_how_to_install_it() {
    let dir = tempfile::tempdir().unwrap();
    let lib = dir.path().join("libonnxruntime.so.1.32.0");
    let stm = fixture("stm_fixture.manifest.json");
    let o = plan_env(
        &["--scene", scene("ss").to_str().unwrap(), "--base", stm.to_str().unwrap(), "--json"],
        &[("ORT_DYLIB_PATH", lib.to_str().unwrap())],
    );
    assert_eq!(o.code, Some(2));
    assert!(o.stdout.is_empty(), "no plan: {}", o.stdout);
    assert!(
        o.stderr.contains("libonnxruntime not found")
            && o.stderr.contains(lib.to_str().unwrap())
            && o.stderr.contains("scripts/demo.sh"),
        "{}",
        o.stderr
    );
}

#[test]
fn plan_cli_names_missing_models_and_how_to_make_them() {
    let dir = tempfile::tempdir().unwrap();
    let ss = scene("ss");
    let missing = dir.path().join("no_models");
    let o = plan(&[
        "--scene",
        ss.to_str().unwrap(),
        "--models",
        missing.to_str().unwrap(),
    ]);
    assert_eq!(o.code, Some(2));
    assert!(
        o.stderr.contains("no_models") && o.stderr.contains("scripts/train-models.sh"),
        "{}",
        o.stderr
    );
    // the fixture folder has stm_fixture, not stm: the missing file is named
    let fx = fixture("");
    let o = plan(&[
        "--scene",
        ss.to_str().unwrap(),
        "--models",
        fx.to_str().unwrap(),
    ]);
    assert_eq!(o.code, Some(2));
    assert!(
        o.stderr.contains("stm.manifest.json") && o.stderr.contains("rstp_learn.export"),
        "{}",
        o.stderr
    );
    // a folder holding stm.manifest.json (a renamed copy of the fixture) is a models folder;
    // a composed scene then needs dym too
    let models = dir.path().join("models");
    std::fs::create_dir(&models).unwrap();
    let mut man: Value = serde_json::from_str(
        &std::fs::read_to_string(fixture("stm_fixture.manifest.json")).unwrap(),
    )
    .unwrap();
    man["name"] = "stm".into();
    man["onnx_file"] = "stm.onnx".into();
    std::fs::write(models.join("stm.manifest.json"), man.to_string()).unwrap();
    std::fs::copy(fixture("stm_fixture.onnx"), models.join("stm.onnx")).unwrap();
    let o = plan(&[
        "--scene",
        scene("cs1").to_str().unwrap(),
        "--models",
        models.to_str().unwrap(),
        "--filter", "off",
    ]);
    assert_eq!(o.code, Some(2));
    assert!(
        o.stderr.contains("dym.manifest.json") && o.stderr.contains("moving obstacle"),
        "{}",
        o.stderr
    );
    let o = plan(&[
        "--scene",
        ss.to_str().unwrap(),
        "--models",
        models.to_str().unwrap(),
        "--filter", "off",
        "--json",
    ]);
    let v = json(&o);
    assert_eq!(v["status"], "ok");
    assert!(v["models"]["base"]
        .as_str()
        .unwrap()
        .ends_with("stm.manifest.json"));
}

#[test]
fn plan_cli_refuses_bad_starts_and_settings_with_exit_code_2() {
    let ss_path = scene("ss");
    let ss = ss_path.to_str().unwrap();
    let stm = fixture("stm_fixture.manifest.json");
    let stm = stm.to_str().unwrap();
    for (start, want) in [
        ("100,0,0", "outside the bounds"),
        ("-50,-50,0", "outside the bounds"),
        ("nan,0,0", "not finite"),
        ("1,2", "X,Y,YAW"),
    ] {
        let o = plan(&["--scene", ss, "--base", stm, "--start", start, "--json"]);
        assert_eq!(o.code, Some(2), "{start}: {}", o.stderr);
        assert!(o.stdout.is_empty());
        assert!(o.stderr.contains(want), "{start}: {}", o.stderr);
    }
    // a start inside a map obstacle
    let scene = rstp_proto::Scene::load(&ss_path).unwrap();
    let world = scene.static_world().unwrap();
    let b = scene.bounds;
    let inside = (0..60)
        .flat_map(|i| (0..60).map(move |j| (i, j)))
        .map(|(i, j)| {
            rstp_proto::Pose::new(
                b.x_min + b.width() * i as f64 / 59.0,
                b.y_min + b.height() * j as f64 / 59.0,
                0.0,
            )
        })
        .find(|p| world.collides(&scene.vehicle, p))
        .unwrap();
    let start = format!("{},{},0", inside.x, inside.y);
    let o = plan(&["--scene", ss, "--base", stm, "--start", &start]);
    assert_eq!(o.code, Some(2), "{}", o.stderr);
    assert!(o.stderr.contains("inside an obstacle"), "{}", o.stderr);
    // settings
    let o = plan(&["--scene", ss, "--base", stm, "--weights", "5,0.8"]);
    assert_eq!(o.code, Some(2));
    assert!(o.stderr.contains("rule sum"), "{}", o.stderr);
    let o = plan(&["--scene", ss, "--base", stm, "--rule", "product"]);
    assert_eq!(o.code, Some(2));
    assert!(o.stderr.contains("--rule"), "{}", o.stderr);
}

#[test]
fn plan_cli_composes_one_term_per_box_and_keeps_clear_of_all_three_boxes_of_cs3() {
    // The shipped models (models/stm, models/dym: one DyM trained with one box at a time),
    // composed with one term per box of CS_3, none of whose three boxes it saw in training.
    let cs3 = rstp_proto::Scene::load(&scene("cs3")).unwrap();
    assert_eq!(cs3.obstacles.len(), 3);
    let models = root().join("models");
    let o = plan(&["--scene", scene("cs3").to_str().unwrap(), "--models", models.to_str().unwrap(), "--json", "--seed", "0"]);
    let v = json(&o);
    check_schema(&v);
    assert_eq!(v["obstacle_terms"], 3);
    assert_eq!(v["status"], "ok", "{}", v["rejections"]);
    let traj = rstp_proto::Trajectory::from_json(&o.stdout).unwrap();
    let start = cs3.start.unwrap();
    let first = traj.points[0].pose();
    assert!((first.x - start.x).abs() < 1e-4 && (first.y - start.y).abs() < 1e-4, "{first:?}");
    assert_at_goal_and_clear(&cs3, &traj);
}

#[test]
fn tables_figures_draws_the_diffuser_baseline_when_given_its_bundle() {
    let dir = tempfile::tempdir().expect("tempdir");
    let (out, ss, no_models) = (
        dir.path().display().to_string(),
        scene("ss").display().to_string(),
        dir.path().join("no-models").display().to_string(),
    );
    let run = |extra: &[&str]| {
        let args = ["tables", "figures", "--out", &out, "--scene", &ss, "--planners", "hybrid-astar,diffuser", "--models", &no_models];
        let o = server(&[&args[..], extra].concat(), &[]);
        assert_eq!(o.code, Some(0), "{}", o.stderr);
        o.stdout
    };
    // Without the bundle the figure says why the Diffuser is missing ...
    let without = run(&[]);
    assert!(without.contains("Diffuser: not available"), "{without}");
    // ... with it (the checked-in plain model), the Diffuser's trajectory is drawn.
    let bundle = root().join("models/diffuser/diffuser.manifest.json");
    let with = run(&["--diffuser", &bundle.display().to_string()]);
    assert!(!with.contains("not available"), "{with}");
    assert!(with.contains("Diffuser: ") && with.contains("s planning"), "{with}");
    let svg = std::fs::read_to_string(dir.path().join("trajectories_SS.svg")).expect("figure written");
    assert!(svg.contains("Diffuser"), "the figure's legend names the Diffuser");
}

#[test]
fn plan_cli_escapes_a_box_that_reaches_the_standing_car_and_stops_where_none_can() {
    // D_C's start 72 with the shipped models: CS_2's box reaches the car standing there after
    // 0.44 s, and every batch drawn from the start is rejected; the plan is a drive out of the
    // box's way to a refuge, then the route from there. CS_1's box arrives after 0.16 s, before
    // the car can leave its lane: the car stops, and says why.
    let models = root().join("models");
    let start = "3.0061636208017957,1.5064106373069774,-1.5584805904115626";
    let run = |scene_name: &str, extra: &[&str]| {
        let sc = scene(scene_name);
        let args = ["--scene", sc.to_str().unwrap(), "--models", models.to_str().unwrap(), "--start", start, "--json", "--seed", "0"];
        json(&plan(&[&args[..], extra].concat()))
    };
    let v = run("cs2", &[]);
    check_schema(&v);
    assert_eq!(v["status"], "ok", "{}", v["rejections"]);
    let escape = &v["escape"];
    // Tried after the first two batches from the start were rejected; the plan is from a batch
    // drawn from the refuge.
    assert_eq!(escape["first_batch"], 2, "{escape}");
    assert!(v["chosen"]["batch"].as_u64().is_some_and(|b| b >= 2), "{}", v["chosen"]);
    assert!(escape["duration_s"].as_f64().is_some_and(|d| d > 0.0 && d <= 3.0), "{escape}");
    assert!(escape["threat_s"].as_f64().is_some_and(|t| t < 0.5), "{escape}");
    let cs2 = rstp_proto::Scene::load(&scene("cs2")).unwrap();
    let traj = rstp_proto::Trajectory::from_json(&serde_json::to_string(&v).unwrap()).unwrap();
    let first = traj.points[0].pose();
    assert!((first.x - 3.0061636208017957).abs() < 1e-6 && (first.y - 1.5064106373069774).abs() < 1e-6, "{first:?}");
    // The refuge is on the trajectory, at the escape's end.
    let k = (escape["duration_s"].as_f64().unwrap() / 0.1).round() as usize;
    let refuge = traj.points[k].pose();
    assert!((refuge.x - escape["refuge"]["x"].as_f64().unwrap()).abs() < 1e-9, "{refuge:?} vs {escape}");
    assert_at_goal_and_clear(&cs2, &traj);
    // Without the escape the car stops there.
    let off = run("cs2", &["--escape", "off"]);
    assert_eq!(off["status"], "stop");
    assert!(off["escape"].is_null() && off.get("escape_failure").is_none(), "{off}");
    // CS_1: no escape, and the report says so; the rest of the N_retry batches were drawn from
    // the start all the same.
    let cs1 = run("cs1", &[]);
    assert_eq!(cs1["status"], "stop");
    let n = rstp_server::pipeline::safety_filter::DEFAULT_N_RETRY;
    assert_eq!((cs1["batches"].as_u64(), cs1["rejections"].as_array().map(Vec::len)), (Some(n as u64), Some(n)), "{cs1}");
    let why = cs1["escape_failure"].as_str().unwrap_or_default();
    assert!(why.contains("after 0.16 s") && why.contains("meets a wall or a box"), "{cs1}");
}

#[test]
fn plan_cli_waits_at_a_start_where_a_box_crosses_the_way_and_stops_without_the_wait() {
    // D_C3's start 49 with the shipped models: the car stands in the left gap, which no box
    // reaches, but CS_3's top box drives east across the way into the top region, and every batch
    // drawn from the start is rejected. The plan is the car standing there for 1.5 s, then the
    // route planned from there at t0 = 1.5 s.
    let models = root().join("models");
    let (x, y) = (-0.2832444955877247, 2.004689648785649);
    let start = format!("{x},{y},0.34120751905757896");
    let run = |extra: &[&str]| {
        let sc = scene("cs3");
        let args = ["--scene", sc.to_str().unwrap(), "--models", models.to_str().unwrap(), "--start", &start, "--json", "--seed", "0"];
        json(&plan(&[&args[..], extra].concat()))
    };
    let v = run(&[]);
    check_schema(&v);
    assert_eq!(v["status"], "ok", "{}", v["rejections"]);
    assert!(v["escape"].is_null(), "{}", v["escape"]);
    let wait = &v["wait"];
    let n = rstp_server::pipeline::safety_filter::DEFAULT_N_RETRY as u64;
    assert_eq!((wait["wait_s"].as_f64(), wait["first_batch"].as_u64()), (Some(1.5), Some(n)), "{wait}");
    assert!(v["chosen"]["batch"].as_u64().is_some_and(|b| b >= n), "{}", v["chosen"]);
    let cs3 = rstp_proto::Scene::load(&scene("cs3")).unwrap();
    let traj = rstp_proto::Trajectory::from_json(&serde_json::to_string(&v).unwrap()).unwrap();
    // Standing at the start until 1.5 s (a point's speed is that of the edge after it), then
    // moving; at the goal in the end.
    for p in traj.points.iter().filter(|p| p.t <= 1.5 + 1e-9) {
        assert!((p.x - x).abs() < 1e-9 && (p.y - y).abs() < 1e-9, "{p:?}");
        assert!(p.t > 1.5 - 1e-9 || p.v == 0.0, "{p:?}");
    }
    let moved = traj.points.iter().find(|p| (p.x - x).hypot(p.y - y) > 1e-6).map(|p| p.t);
    assert!(moved.is_some_and(|t| t > 1.5), "{moved:?}");
    assert_at_goal_and_clear(&cs3, &traj);
    // Without the wait the car stops there.
    let off = run(&["--wait", "off"]);
    assert_eq!(off["status"], "stop");
    assert!(off["wait"].is_null() && off.get("wait_failure").is_none(), "{off}");
}
