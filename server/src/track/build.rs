//! `track new`: the steps from a map and a goal to served models, in their order. Each step is
//! stamped ([`super::stamp`]): a rerun skips what is done and up to date, and training resumes
//! from its newest checkpoint.
//!
//! 1. the checks ([`super::check`]) and the Python side's ([`super::python`]), before anything long;
//! 2. `scene`: the map copied into the track, `scene.toml` (with a start for the demo), `scene.svg`;
//! 3. `starts`: the start set D_A over the navigable area;
//! 4. `boxes`: random box layouts on the map with their start sets (`scene random`);
//! 5. `demos-static`, `demos-dynamic`: the MPC demonstrations (`datagen`), D_A left out;
//! 6. `train-stm`, `train-dym`: StM and DyM (`rstp_learn.train`), side by side;
//! 7. `export-stm`, `export-dym`: the ONNX bundles with their manifests (`rstp_learn.export`);
//! 8. `gate-static`, `gate-boxes`: the quality gate on raw samples (`gate`, `rstp_learn.sample`);
//! 9. `plan`: one plan from the scene's start (`plan.svg`);
//! 10. `eval-static`, `eval-boxes`: F.Rate, C.Rate and C.T (`eval`) on D_A and on the box layouts;
//! 11. the README ([`super::readme`]).

use super::check;
use super::layout::Track;
use super::profile::{Profile, ProfileName, TrainSizes};
use super::python::{check_exit, tail, tqdm_position, Device, Python, PythonInfo};
use super::stamp::{sha256_file, Inputs, Stamps};
use super::TrackError;
use clap::Parser;
use rstp_proto::{Pose, Scene};
use std::ffi::OsString;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// Seeds of the steps' random draws (the demonstrations take `seed + 1` and `seed + 2`, ...).
const STARTS_SEED_OFFSET: u64 = 0;

/// Arguments of `rstp-server track new`.
#[derive(Debug, Clone, clap::Args)]
pub struct NewArgs {
    /// The map: a map_server YAML (slam_toolbox, Cartographer) next to its PGM/PNG image.
    #[arg(long)]
    pub map: PathBuf,
    /// The goal pose X,Y,YAW in the map frame (m, m, rad), rear-axle centre, reached at rest.
    #[arg(long, allow_hyphen_values = true)]
    pub goal: String,
    /// The track folder (created; a rerun resumes it): tracks/NAME.
    #[arg(long)]
    pub out: PathBuf,
    /// quick: a few minutes, checks the chain; full: about an hour on a 2-core CPU; paper: the
    /// paper's sizes, for a GPU.
    #[arg(long, value_enum, default_value_t = ProfileName::Quick)]
    pub profile: ProfileName,
    /// Where to train: cpu, or cuda (an error before any long job when torch sees no GPU).
    #[arg(long, value_enum, default_value_t = Device::Cpu)]
    pub device: Device,
    /// A start pose X,Y,YAW for the demo (default: the farthest of 32 poses drawn over the free space).
    #[arg(long, allow_hyphen_values = true)]
    pub start: Option<String>,
    /// Seed of every random draw (start set, boxes, demonstrations, training).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// The Python interpreter with torch, onnxruntime and rstp_learn (default: $RSTP_PYTHON, else
    /// .venv/bin/python, else python3).
    #[arg(long)]
    pub python: Option<PathBuf>,
    /// Torch threads per training process on the CPU (default: the cores split between StM and DyM).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Override the profile's training steps of StM and DyM (e.g. to train longer on a GPU).
    #[arg(long)]
    pub stm_steps: Option<usize>,
    #[arg(long)]
    pub dym_steps: Option<usize>,
}

/// The settings recorded in `track.json`.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct TrackSettings {
    pub name: String,
    pub map_source: String,
    pub goal: Pose,
    pub start: Pose,
    pub profile: String,
    pub device: String,
    pub seed: u64,
    pub command: String,
    pub python: PythonInfo,
    pub machine: Machine,
}

/// The machine a track was made on.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct Machine {
    pub cpu: String,
    pub cores: usize,
    /// The 1-minute load average when `track new` started (other jobs on the machine).
    pub load_at_start: Option<f64>,
    pub gpu: Option<String>,
}

impl Machine {
    fn here(gpu: Option<String>) -> Self {
        let cpu = std::fs::read_to_string("/proc/cpuinfo")
            .ok()
            .and_then(|t| t.lines().find(|l| l.starts_with("model name")).and_then(|l| l.split_once(':')).map(|(_, v)| v.trim().to_string()))
            .unwrap_or_else(|| std::env::consts::ARCH.to_string());
        let load_at_start = std::fs::read_to_string("/proc/loadavg").ok().and_then(|t| t.split_whitespace().next()?.parse().ok());
        Self { cpu, cores: cores(), load_at_start, gpu }
    }
}

fn cores() -> usize {
    std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1)
}

/// What `track new` did: the steps run and those skipped.
#[derive(Debug, Default)]
pub struct Outcome {
    pub ran: Vec<String>,
    pub skipped: Vec<String>,
}

struct Builder<'a> {
    track: Track,
    stamps: Stamps,
    profile: Profile,
    args: &'a NewArgs,
    python: Python,
    outcome: Outcome,
}

/// Runs `track new`.
pub fn run(args: &NewArgs) -> Result<Outcome, TrackError> {
    // 1. Everything that can be wrong with the input, before any long job.
    let goal = Pose::parse_csv(&args.goal).map_err(|e| TrackError::Input(format!("--goal: {e}")))?;
    rstp_proto::limits::check_pose("--goal", &goal).map_err(|e| TrackError::Input(e.to_string()))?;
    let start_arg = match &args.start {
        Some(s) => Some(Pose::parse_csv(s).map_err(|e| TrackError::Input(format!("--start: {e}")))?),
        None => None,
    };
    let track = Track::at(&args.out);
    let name = track.name();
    check::load_map(&args.map)?;
    let source = check::scene_for(&name, &args.map, &goal)?;
    if let Some(s) = &start_arg {
        source.check_pose_free("start", s, 0.0).map_err(|e| TrackError::Input(format!("--start: {e}")))?;
    }
    let route = check::check_route(&source, args.seed)?;
    tracing::info!(navigable_m2 = route.navigable_m2, largest_free_m2 = route.largest_free_m2, "the goal is reachable");
    let python = Python::find(args.python.as_deref());
    let info = python.preflight(args.device)?;
    let mut profile = Profile::new(args.profile);
    if let Some(n) = args.stm_steps {
        profile.stm.steps = n;
    }
    if let Some(n) = args.dym_steps {
        profile.dym.steps = n;
    }
    for sizes in [&mut profile.stm, &mut profile.dym] {
        sizes.cooldown = sizes.cooldown.min(sizes.steps / 2);
    }
    std::fs::create_dir_all(&track.root).map_err(|e| TrackError::io(&track.root, e))?;
    let start = match start_arg {
        Some(s) => s,
        None => check::choose_start(&source, args.seed)?,
    };
    let settings = TrackSettings {
        name: name.clone(),
        map_source: args.map.display().to_string(),
        goal,
        start,
        profile: profile.label().into(),
        device: args.device.name().into(),
        seed: args.seed,
        command: std::iter::once("rstp-server".to_string()).chain(std::env::args().skip(1)).collect::<Vec<_>>().join(" "),
        python: info.clone(),
        machine: Machine::here(info.gpu.clone()),
    };
    let text = serde_json::to_string_pretty(&settings).map_err(|e| TrackError::step("settings", e))?;
    std::fs::write(track.settings(), text + "\n").map_err(|e| TrackError::io(&track.settings(), e))?;
    let mut b = Builder { stamps: Stamps::new(&track.root), track, profile, args, python, outcome: Outcome::default() };
    b.scene(&goal, &start)?;
    let scene = Scene::load(&b.track.scene()).map_err(|e| TrackError::step("scene", e))?;
    b.starts(&scene)?;
    b.boxes(&scene)?;
    b.demos(&scene, "static")?;
    b.demos(&scene, "dynamic")?;
    b.train(&scene)?;
    b.export("stm")?;
    b.export("dym")?;
    b.gate_static()?;
    b.gate_boxes()?;
    b.plan(&scene)?;
    b.eval_static()?;
    b.eval_boxes()?;
    super::readme::write(&b.track, &b.profile, &settings)?;
    Ok(b.outcome)
}

impl Builder<'_> {
    /// Runs `work` unless `step` is up to date with `inputs`; stamps it with `outputs` when done.
    fn step(&mut self, step: &str, inputs: &Inputs, outputs: &[PathBuf], work: impl FnOnce(&Self) -> Result<(), TrackError>) -> Result<(), TrackError> {
        if self.stamps.up_to_date(step, inputs) {
            tracing::info!(step, "up to date, skipped");
            self.outcome.skipped.push(step.into());
            return Ok(());
        }
        self.stamps.clear(step)?;
        tracing::info!(step, "running");
        let t0 = Instant::now();
        work(self)?;
        for o in outputs {
            if !o.exists() {
                return Err(TrackError::step(step, format!("{} was not written", o.display())));
            }
        }
        let wall = t0.elapsed().as_secs_f64();
        self.stamps.write(step, inputs, outputs, wall)?;
        tracing::info!(step, wall_s = format!("{wall:.1}"), "done");
        self.outcome.ran.push(step.into());
        Ok(())
    }

    fn scene_inputs(&self) -> Result<Inputs, TrackError> {
        Inputs::new().file("scene", &self.track.scene())
    }

    fn scene(&mut self, goal: &Pose, start: &Pose) -> Result<(), TrackError> {
        let map = check::load_map(&self.args.map)?;
        let yaml_name = file_name(&self.args.map)?;
        let image_name = file_name(&map.image_path)?;
        let inputs = Inputs::new()
            .file("map", &self.args.map)?
            .file("image", &map.image_path)?
            .value("goal", goal)
            .value("start", start)
            .value("name", self.track.name());
        let (dir, scene_path) = (self.track.map_dir(), self.track.scene());
        let outputs = [dir.join(&yaml_name), dir.join(&image_name), scene_path.clone(), self.track.scene_svg()];
        let (args_map, image_path) = (self.args.map.clone(), map.image_path.clone());
        self.step("scene", &inputs, &outputs, |b| {
            std::fs::create_dir_all(&dir).map_err(|e| TrackError::io(&dir, e))?;
            // The YAML copy names the image copy beside it.
            let yaml = std::fs::read_to_string(&args_map).map_err(|e| TrackError::io(&args_map, e))?;
            let yaml: Vec<String> =
                yaml.lines().map(|l| if l.trim_start().starts_with("image:") { format!("image: {image_name}") } else { l.to_string() }).collect();
            let to = dir.join(&yaml_name);
            std::fs::write(&to, yaml.join("\n") + "\n").map_err(|e| TrackError::io(&to, e))?;
            let to = dir.join(&image_name);
            std::fs::copy(&image_path, &to).map_err(|e| TrackError::io(&to, e))?;
            let text = check::scene_toml(&b.track.name(), &format!("map/{yaml_name}"), goal, Some(start));
            std::fs::write(&scene_path, text).map_err(|e| TrackError::io(&scene_path, e))?;
            let scene = Scene::load(&scene_path).map_err(|e| TrackError::step("scene", e))?;
            let mut pic = rstp_proto::picture::Picture::new(&scene);
            pic.title(&format!("track {}: the map, the start (demo) and the goal", scene.name));
            pic.save(&b.track.scene_svg()).map_err(|e| TrackError::step("scene", e))
        })
    }

    fn starts(&mut self, scene: &Scene) -> Result<(), TrackError> {
        let n = self.profile.starts;
        let seed = self.args.seed + STARTS_SEED_OFFSET;
        let inputs = self.scene_inputs()?.value("n", n).value("seed", seed).value("margin", check::START_MARGIN_M);
        let out = self.track.starts();
        let svg = out.with_extension("svg");
        self.step("starts", &inputs, &[out.clone(), svg.clone()], |_| {
            let set = crate::data::test_sets::generate_d_a(scene, n, seed, check::START_MARGIN_M).map_err(|e| TrackError::step("starts", e))?;
            if let Some(d) = out.parent() {
                std::fs::create_dir_all(d).map_err(|e| TrackError::io(d, e))?;
            }
            set.save(&out).map_err(|e| TrackError::step("starts", e))?;
            let mut pic = rstp_proto::picture::Picture::new(scene);
            pic.footprints(&set.poses, 1, "#1a9850").title(&format!("{}: the start set D_A ({n} starts)", scene.name));
            pic.save(&svg).map_err(|e| TrackError::step("starts", e))
        })
    }

    fn boxes(&mut self, scene: &Scene) -> Result<(), TrackError> {
        use crate::data::scene_family as family;
        let p = &self.profile;
        let mut settings = family::FamilySettings::new(p.box_scenes, self.args.seed + 3);
        settings.starts = p.box_starts;
        settings.pool = p.box_pool;
        let inputs = self.scene_inputs()?.value("count", p.box_scenes).value("starts", p.box_starts).value("pool", p.box_pool).value("seed", settings.seed);
        let dir = self.track.boxes();
        self.step("boxes", &inputs, &[dir.join("manifest.json")], |b| {
            let (routes, drawn) = family::draw_family(scene, &settings).map_err(|e| TrackError::step("boxes", e))?;
            let command = format!("rstp-server track new ... (boxes of track {})", b.track.name());
            family::write_family(scene, &settings, routes.len(), &drawn, &dir, "boxes", &command).map_err(|e| TrackError::step("boxes", e))?;
            Ok(())
        })
    }

    /// The first box layout and its start set.
    fn box_scene(&self) -> (PathBuf, PathBuf) {
        let dir = self.track.boxes();
        (dir.join("boxes_000.toml"), dir.join("boxes_000.starts.json"))
    }

    fn demos(&mut self, scene: &Scene, kind: &str) -> Result<(), TrackError> {
        use crate::data::datagen;
        let (mode, count, seed) = match kind {
            "static" => (datagen::Mode::Static, self.profile.static_demos, self.args.seed + 1),
            _ => (datagen::Mode::Dynamic, self.profile.dynamic_demos, self.args.seed + 2),
        };
        let step = format!("demos-{kind}");
        let inputs = self.scene_inputs()?.file("starts", &self.track.starts())?.value("count", count).value("seed", seed);
        let dir = self.track.demos(kind);
        let outputs = [dir.join("demos.npz"), dir.join("manifest.json"), dir.join("sample.svg")];
        let starts = self.track.starts();
        self.step(&step, &inputs, &outputs, |_| {
            let exclude = crate::data::test_sets::load_poses(&starts).map_err(|e| TrackError::step(&step, e))?;
            let cfg = datagen::DatagenConfig::new(mode, count, seed);
            let generator = datagen::Generator::new(scene, cfg.clone(), exclude).map_err(|e| TrackError::step(&step, e))?;
            let data = datagen::generate_with_bar(&generator).map_err(|e| TrackError::step(&step, e))?;
            let command = format!("rstp-server datagen --scene {} --mode {kind} --count {count} --seed {seed} --exclude {}", scene.path.display(), starts.display());
            datagen::write(&dir, scene, &cfg, &data, &command).map_err(|e| TrackError::step(&step, e))?;
            datagen::picture(scene, &data.samples, 40).save(&dir.join("sample.svg")).map_err(|e| TrackError::step(&step, e))
        })
    }

    /// The training configuration of `name` (rstp_learn's run JSON): the profile's network and
    /// recipe, the track's demonstrations, the normalisation over the scene's bounds.
    fn train_config(&self, scene: &Scene, name: &str) -> serde_json::Value {
        let b = scene.bounds;
        let (sizes, data) = match name {
            "stm" => (&self.profile.stm, vec![self.track.demos("static")]),
            _ => (&self.profile.dym, vec![self.track.demos("dynamic")]),
        };
        let data: Vec<String> = data.iter().map(|p| absolute(p).display().to_string()).collect();
        let mut model = serde_json::json!({
            "channels": sizes.channels, "time_emb_dim": sizes.time_emb_dim, "horizon": 128, "endpoint_embedding": true,
        });
        let mut diffusion = serde_json::json!({"T": 100});
        let mut train = serde_json::json!({
            "batch_size": sizes.batch_size, "steps": sizes.steps, "lr": 0.0002, "ema_decay": 0.995,
            "ema_start": (sizes.steps / 3).min(1000), "checkpoint_every": sizes.checkpoint_every, "log_every": 10,
            "keep_checkpoints": 2, "seed": self.args.seed, "start_weight": 10.0, "start_weight_len": 8.0,
            "cooldown_steps": sizes.cooldown, "cooldown_lr": 2e-5,
        });
        let kind = if name == "stm" {
            "energy-unconditional"
        } else {
            let [w, d, h] = self.profile.vit;
            model["vit_patch"] = 8.into();
            model["vit_width"] = w.into();
            model["vit_depth"] = d.into();
            model["vit_heads"] = h.into();
            model["vit_mlp_ratio"] = 2.into();
            model["cond_input"] = "relative".into();
            diffusion["cond_drop"] = 0.2.into();
            train["obstacle_weight"] = 5.0.into();
            train["obstacle_sigma_m"] = 0.8.into();
            "energy-conditional"
        };
        serde_json::json!({
            "comment": format!("{name} of track {}, written by rstp-server track new (profile {})", self.track.name(), self.profile.label()),
            "name": name, "kind": kind, "data": data, "out": absolute(&self.track.run(name)).display().to_string(),
            "model": model, "diffusion": diffusion, "train": train,
            "normalisation": {"x": [b.x_min, b.x_max], "y": [b.y_min, b.y_max]},
        })
    }

    fn checkpoint(&self, name: &str, sizes: &TrainSizes) -> PathBuf {
        self.track.run(name).join("checkpoints").join(format!("step_{:07}.pt", sizes.steps))
    }

    /// StM and DyM side by side, each resuming from its newest checkpoint; a run folder whose
    /// configuration (steps aside) or data changed starts over.
    fn train(&mut self, scene: &Scene) -> Result<(), TrackError> {
        let mut jobs = Vec::new();
        for (name, kind) in [("stm", "static"), ("dym", "dynamic")] {
            let config = self.train_config(scene, name);
            let data = sha256_file(&self.track.demos(kind).join("demos.npz"))?;
            let mut recipe = config.clone();
            recipe["train"]["steps"] = 0.into();
            recipe["train"]["cooldown_steps"] = 0.into();
            recipe["train"]["ema_start"] = 0.into();
            recipe["comment"] = "".into();
            let inputs = Inputs::new().value("config", &config).value("data", &data);
            let step = format!("train-{name}");
            if self.stamps.up_to_date(&step, &inputs) {
                tracing::info!(step, "up to date, skipped");
                self.outcome.skipped.push(step);
                continue;
            }
            self.stamps.clear(&step)?;
            let run = self.track.run(name);
            std::fs::create_dir_all(&run).map_err(|e| TrackError::io(&run, e))?;
            // A run trained on other data or with another recipe is not resumed.
            let recipe_digest = Inputs::new().value("recipe", &recipe).value("data", &data).digest();
            let recipe_file = run.join("recipe.sha256");
            if std::fs::read_to_string(&recipe_file).map(|t| t.trim() != recipe_digest).unwrap_or(true) {
                let ck = run.join("checkpoints");
                if ck.exists() {
                    tracing::warn!(run = %run.display(), "the data or the recipe changed: training starts over");
                    std::fs::remove_dir_all(&ck).map_err(|e| TrackError::io(&ck, e))?;
                }
                std::fs::write(&recipe_file, &recipe_digest).map_err(|e| TrackError::io(&recipe_file, e))?;
            }
            let config_path = run.join("track_config.json");
            let text = serde_json::to_string_pretty(&config).map_err(|e| TrackError::step(&step, e))?;
            std::fs::write(&config_path, text + "\n").map_err(|e| TrackError::io(&config_path, e))?;
            let sizes = if name == "stm" { self.profile.stm.clone() } else { self.profile.dym.clone() };
            jobs.push((step, name, inputs, config_path, sizes));
        }
        if jobs.is_empty() {
            return Ok(());
        }
        let threads = self.args.threads.unwrap_or_else(|| (cores() / jobs.len()).max(1));
        let multi = indicatif::MultiProgress::new();
        let style = indicatif::ProgressStyle::with_template("{elapsed_precise} {msg:10} [{bar:40}] {pos}/{len} steps (eta {eta})")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar());
        let t0 = Instant::now();
        let mut running = Vec::new();
        for (step, name, inputs, config, sizes) in jobs {
            let log = self.track.run(name).join("train.log");
            let args: Vec<OsString> = vec![
                "--config".into(),
                config.into(),
                "--resume".into(),
                "--device".into(),
                self.args.device.name().into(),
                "--threads".into(),
                threads.to_string().into(),
            ];
            let child = self.python.spawn("rstp_learn.train", &args, &log)?;
            let bar = multi.add(indicatif::ProgressBar::new(sizes.steps as u64));
            bar.set_style(style.clone());
            bar.set_message(format!("train {name}"));
            tracing::info!(model = name, steps = sizes.steps, threads, device = self.args.device.name(), log = %log.display(), "training");
            running.push((step, name, inputs, sizes, child, bar, log, 0u64));
        }
        let mut failure = None;
        while !running.is_empty() {
            std::thread::sleep(Duration::from_secs(1));
            let mut k = 0;
            while k < running.len() {
                let (step, name, inputs, sizes, child, bar, log, logged) = &mut running[k];
                if let Some((n, _)) = tqdm_position(&tail(log, 4096)) {
                    bar.set_position(n);
                    let tenth = (sizes.steps as u64 / 10).max(1);
                    if bar.is_hidden() && n >= *logged + tenth {
                        *logged = n;
                        tracing::info!(model = *name, step = n, of = sizes.steps, elapsed_s = t0.elapsed().as_secs(), "training progress");
                    }
                }
                match child.try_wait() {
                    Ok(None) => k += 1,
                    Ok(Some(status)) => {
                        bar.finish();
                        let ck = self.checkpoint(name, sizes);
                        let done = check_exit(&format!("training {name}"), status, log).and_then(|()| {
                            if ck.is_file() {
                                Ok(())
                            } else {
                                Err(TrackError::step(step, format!("{} was not written (see {})", ck.display(), log.display())))
                            }
                        });
                        match done {
                            Ok(()) => {
                                let wall = t0.elapsed().as_secs_f64();
                                self.stamps.write(step, inputs, &[ck], wall)?;
                                self.outcome.ran.push(step.clone());
                            }
                            Err(e) => failure = failure.or(Some(e)),
                        }
                        running.remove(k);
                    }
                    Err(e) => {
                        failure = failure.or(Some(TrackError::step(step, e)));
                        running.remove(k);
                    }
                }
            }
            if failure.is_some() {
                // The other run keeps its checkpoints: a rerun resumes it.
                for (_, _, _, _, child, _, _, _) in &mut running {
                    let _ = child.kill();
                    let _ = child.wait();
                }
                break;
            }
        }
        match failure {
            Some(e) => Err(e),
            None => Ok(()),
        }
    }

    fn export(&mut self, name: &str) -> Result<(), TrackError> {
        let sizes = if name == "stm" { self.profile.stm.clone() } else { self.profile.dym.clone() };
        let ck = self.checkpoint(name, &sizes);
        let step = format!("export-{name}");
        let inputs = Inputs::new().file("checkpoint", &ck)?;
        let dir = self.track.bundle(name);
        let outputs = [dir.join(format!("{name}.onnx")), self.track.manifest(name), self.track.root.join("training").join(format!("{name}_loss.png"))];
        self.step(&step, &inputs, &outputs, |b| {
            let args: Vec<OsString> = vec!["--checkpoint".into(), ck.clone().into(), "--out".into(), dir.clone().into(), "--name".into(), name.into()];
            b.python.run(&format!("exporting {name}"), "rstp_learn.export", &args, &b.track.run(name).join("export.log"))?;
            // The loss curve and log beside the bundles (the run folder is not committed).
            let training = b.track.root.join("training");
            std::fs::create_dir_all(&training).map_err(|e| TrackError::io(&training, e))?;
            for (from, to) in [("loss.png", format!("{name}_loss.png")), ("losses.json", format!("{name}_losses.json"))] {
                let from = b.track.run(name).join(from);
                let to = training.join(to);
                std::fs::copy(&from, &to).map_err(|e| TrackError::io(&from, e))?;
            }
            Ok(())
        })
    }

    /// Quality gate `label`: raw samples of the reference sampler on `starts` in `scene`, scored.
    fn gate(&mut self, label: &str, scene: &Path, starts: &Path, subset: Option<usize>, with_dym: bool) -> Result<(), TrackError> {
        use crate::eval::quality_gate::{run_cli, GateCommand};
        let step = format!("gate-{label}");
        let per_start = self.profile.gate_per_start;
        let mut inputs = Inputs::new()
            .file("scene", scene)?
            .file("starts", starts)?
            .file("stm", &self.track.manifest("stm"))?
            .value("subset", subset)
            .value("per_start", per_start);
        if with_dym {
            inputs = inputs.file("dym", &self.track.manifest("dym"))?;
        }
        let q = self.track.quality();
        let (json, svg) = (q.join(format!("{label}.json")), q.join(format!("{label}.svg")));
        let (problem, result) = (q.join(format!("{label}_problem.npz")), q.join(format!("{label}_result.npz")));
        let model = self.track.manifest("stm");
        self.step(&step, &inputs, &[json.clone(), svg.clone()], |b| {
            std::fs::create_dir_all(&q).map_err(|e| TrackError::io(&q, e))?;
            let prepare = GateCommand::Prepare {
                scene: scene.to_path_buf(),
                starts: starts.to_path_buf(),
                subset,
                per_start,
                seed: b.args.seed,
                model: model.clone(),
                t0: 0.0,
                obstacle_weight: crate::pipeline::plan::Weights::default().obstacle as f64,
                out: problem.clone(),
            };
            run_cli(&prepare).map_err(|e| TrackError::step(&step, e))?;
            let mut args: Vec<OsString> = vec![
                "--input".into(),
                problem.clone().into(),
                "--out".into(),
                result.clone().into(),
                "--chunk".into(),
                "8".into(),
                "--threads".into(),
                cores().to_string().into(),
                "--progress".into(),
                "--base".into(),
                b.track.bundle("stm").into(),
            ];
            if with_dym {
                args.extend(["--term-model".into(), b.track.bundle("dym").into()]);
            }
            b.python.run(&format!("sampling the gate's {label} batches"), "rstp_learn.sample", &args, &q.join(format!("{label}_sample.log")))?;
            let check = GateCommand::Check {
                scene: scene.to_path_buf(),
                problem: problem.clone(),
                result: result.clone(),
                model: model.clone(),
                t0: 0.0,
                json: Some(json.clone()),
                svg: Some(svg.clone()),
            };
            run_cli(&check).map_err(|e| TrackError::step(&step, e))?;
            // The problem and the samples are large and rebuilt from the seed.
            for f in [&problem, &result] {
                let _ = std::fs::remove_file(f);
            }
            Ok(())
        })
    }

    fn gate_static(&mut self) -> Result<(), TrackError> {
        let (scene, starts) = (self.track.scene(), self.track.starts());
        let subset = Some(self.profile.gate_starts.min(self.profile.starts));
        self.gate("static", &scene, &starts, subset, false)
    }

    fn gate_boxes(&mut self) -> Result<(), TrackError> {
        let (scene, starts) = self.box_scene();
        self.gate("boxes", &scene, &starts, None, true)
    }

    fn models_inputs(&self, scene: &Path) -> Result<Inputs, TrackError> {
        Inputs::new().file("scene", scene)?.file("stm", &self.track.manifest("stm"))?.file("dym", &self.track.manifest("dym"))
    }

    fn plan(&mut self, scene: &Scene) -> Result<(), TrackError> {
        use crate::pipeline::plan::{self as p, PlanReport, PlanSettings, RstpPlanner};
        let inputs = self.models_inputs(&self.track.scene())?.value("seed", self.args.seed);
        let (svg, json) = (self.track.plan_svg(), self.track.root.join("plan.json"));
        self.step("plan", &inputs, &[svg.clone(), json.clone()], |b| {
            let start = scene.start.ok_or_else(|| TrackError::step("plan", "the scene has no start"))?;
            let settings = PlanSettings { seed: b.args.seed, ..PlanSettings::default() };
            let paths = p::resolve_models(&b.track.models(), None, None).map_err(|e| TrackError::step("plan", e))?;
            let opts = crate::model::energy::LoadOptions { intra_threads: 1, sessions: crate::model::energy::default_sessions(), ..Default::default() };
            let mut planner = RstpPlanner::load(&paths, &opts, settings.ddim).map_err(|e| TrackError::step("plan", e))?;
            let result = planner.plan(scene, &start, &settings).map_err(|e| TrackError::step("plan", e))?;
            let report = PlanReport::new(&planner, scene, &start, &settings, &result);
            let text = serde_json::to_string_pretty(&report).map_err(|e| TrackError::step("plan", e))?;
            std::fs::write(&json, text + "\n").map_err(|e| TrackError::io(&json, e))?;
            p::picture(scene, &start, settings.t0, &result).save(&svg).map_err(|e| TrackError::step("plan", e))
        })
    }

    /// `eval` with these flags (besides the planner, the models and the outputs).
    fn eval(&mut self, label: &str, inputs: Inputs, flags: &[String]) -> Result<(), TrackError> {
        let dir = self.track.eval();
        let (json, md, csv) = (dir.join(format!("{label}.json")), dir.join(format!("{label}.md")), dir.join(format!("{label}.csv")));
        let step = format!("eval-{label}");
        let inputs = inputs.value("flags", flags).value("seed", self.args.seed);
        let summary_path = summary_file(&self.track, label);
        self.step(&step, &inputs, &[json.clone(), md.clone(), csv.clone(), summary_path.clone()], |b| {
            std::fs::create_dir_all(&dir).map_err(|e| TrackError::io(&dir, e))?;
            let mut line: Vec<String> = ["eval", "--planner", "rstp", "--seed"].iter().map(|s| s.to_string()).collect();
            line.push(b.args.seed.to_string());
            line.extend(flags.iter().cloned());
            for (flag, path) in [("--models", b.track.models()), ("--json", json.clone()), ("--md", md.clone()), ("--csv", csv.clone())] {
                line.push(flag.into());
                line.push(path.display().to_string());
            }
            let parsed = EvalLine::try_parse_from(&line).map_err(|e| TrackError::step(&step, e))?;
            let summary = crate::eval::cli::run_cli(&parsed.args).map_err(|e| TrackError::step(&step, e))?;
            // One format for both (a family's --json has its own): read by the README.
            let text = serde_json::to_string_pretty(&summary).map_err(|e| TrackError::step(&step, e))?;
            std::fs::write(&summary_path, text + "\n").map_err(|e| TrackError::io(&summary_path, e))
        })
    }

    fn eval_static(&mut self) -> Result<(), TrackError> {
        let (scene, starts) = (self.track.scene(), self.track.starts());
        let inputs = self.models_inputs(&scene)?.file("starts", &starts)?;
        let mut flags = vec!["--scene".to_string(), scene.display().to_string(), "--starts".into(), starts.display().to_string()];
        if let Some(n) = self.profile.eval_starts {
            flags.extend(["--limit".into(), n.to_string()]);
        }
        self.eval("static", inputs, &flags)
    }

    fn eval_boxes(&mut self) -> Result<(), TrackError> {
        let dir = self.track.boxes();
        let inputs = self.models_inputs(&self.track.scene())?.file("boxes", &dir.join("manifest.json"))?;
        let flags = vec!["--scenes".to_string(), dir.display().to_string(), "--limit".into(), self.profile.eval_box_starts.to_string()];
        self.eval("boxes", inputs, &flags)
    }
}

/// `eval`'s flags parsed as its command line does.
#[derive(clap::Parser)]
struct EvalLine {
    #[command(flatten)]
    args: crate::eval::cli::EvalArgs,
}

/// The eval summary of `label` (`static`, `boxes`): [`crate::eval::Summary`] as JSON.
pub fn summary_file(track: &Track, label: &str) -> PathBuf {
    track.eval().join(format!("{label}.summary.json"))
}

fn file_name(p: &Path) -> Result<String, TrackError> {
    p.file_name().and_then(|n| n.to_str()).map(str::to_string).ok_or_else(|| TrackError::Input(format!("{}: not a file name", p.display())))
}

fn absolute(p: &Path) -> PathBuf {
    std::path::absolute(p).unwrap_or_else(|_| p.to_path_buf())
}
