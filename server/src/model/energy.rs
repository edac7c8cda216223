//! Energy-parameterised diffusion models (paper §III-A) as exported ONNX bundles.
//!
//! A bundle is `<name>.onnx` + `<name>.manifest.json`, written by `scripts/rstp_learn/export.py`
//! (see `scripts/rstp_learn/README.md`). The graph computes `eps = ∇_tau ½‖f_theta(tau, time, cond,
//! mask)‖²` (or `f` for plain models) with the interface
//! `tau [B,4,L] f32, time [B] i64, cond [B,2,L] f32, mask [B] f32 -> eps [B,4,L] f32`.
//!
//! [`EnergyModel::load`] refuses, with an [`EnergyError`] naming the file and what is wrong:
//! * a missing manifest or ONNX file, a manifest that is not JSON or not an rstp bundle, or lacks fields;
//! * a manifest of another model (its `name` / `onnx_file` differ from the bundle's file names);
//! * an ONNX file whose sha256 differs from the manifest's (corrupt or replaced file);
//! * a file ONNX Runtime cannot load, or a requested execution provider that cannot be registered;
//! * graph inputs / outputs whose names, element types or shapes differ from the manifest, or a
//!   manifest whose interface is not the one above (horizon included), or a horizon / kind other
//!   than the caller expects;
//! * an inconsistent schedule (alpha_bar, DDIM timesteps and coefficients);
//! * a graph that does not run on one zero row.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use ort::environment::Environment;
use ort::ep::CUDA;
use ort::session::Session;
use ort::value::{TensorElementType, TensorRef, ValueType};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

/// The manifest format this loader reads.
pub const BUNDLE_FORMAT: &str = "rstp-model-bundle/1";
/// Where `scripts/install-deps.sh` (or `scripts/demo.sh`) puts the onnxruntime wheel, relative to
/// the repository root: `.venv/lib/<python3.N>/site-packages/onnxruntime/capi`, whatever the
/// machine's Python 3 minor version (Debian 12 has 3.11, Debian 13 has 3.13).
pub const VENV_ORT_SUBDIR: &str = "site-packages/onnxruntime/capi";
/// The library file name inside the wheel (`scripts/requirements-learn.txt` pins onnxruntime 1.32.0,
/// the API version `ort` 2.0.0-rc.15 is built against).
pub const VENV_ORT_LIB: &str = "libonnxruntime.so.1.32.0";

/// Errors of loading and running a model bundle.
#[derive(Debug, thiserror::Error)]
pub enum EnergyError {
    #[error("{path}: manifest not found")]
    ManifestMissing { path: String },
    #[error("{path}: cannot read: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
    #[error("{path}: {what}")]
    Manifest { path: String, what: String },
    #[error("{path}: ONNX file named by {manifest} is missing")]
    OnnxMissing { path: String, manifest: String },
    #[error("{path}: sha256 {got} differs from the manifest's {want}; the file is corrupt or belongs to another export")]
    Sha256 {
        path: String,
        got: String,
        want: String,
    },
    #[error("ONNX Runtime library: {0}")]
    Runtime(String),
    #[error("{path}: ONNX Runtime cannot load it: {msg}")]
    Load { path: String, msg: String },
    #[error("{path}: execution provider {provider} cannot be registered: {msg}")]
    Provider {
        path: String,
        provider: String,
        msg: String,
    },
    #[error("{path}: {what}")]
    Interface { path: String, what: String },
    #[error("{path}: {what}")]
    Expectation { path: String, what: String },
    #[error("model {model}: {what}")]
    Input { model: String, what: String },
    #[error("model {model}: ONNX Runtime run failed: {msg}")]
    Run { model: String, msg: String },
}

/// What a bundle's model is (`kind` in the manifest).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum ModelKind {
    /// StM: energy model, no condition.
    #[serde(rename = "unconditional")]
    Unconditional,
    /// DyM: energy model conditioned on an obstacle's centre trajectory.
    #[serde(rename = "obstacle-conditioned")]
    ObstacleConditioned,
    /// The Diffuser baseline (eps = f).
    #[serde(rename = "plain")]
    Plain,
    /// A plain (eps = f) conditional model.
    #[serde(rename = "plain-conditioned")]
    PlainConditioned,
}

impl ModelKind {
    /// True for models that use `cond` when `mask` = 1.
    pub fn is_conditional(self) -> bool {
        matches!(
            self,
            ModelKind::ObstacleConditioned | ModelKind::PlainConditioned
        )
    }
}

/// One graph input or output as the manifest describes it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct IoSpec {
    pub name: String,
    pub dtype: String,
    /// Dimensions: integers, or a name (e.g. "batch") for a dynamic dimension.
    pub shape: Vec<serde_json::Value>,
    #[serde(default)]
    pub doc: String,
}

impl IoSpec {
    /// The static size of dimension `i`, None when dynamic.
    pub fn dim(&self, i: usize) -> Option<i64> {
        self.shape.get(i).and_then(serde_json::Value::as_i64)
    }
}

/// Position normalisation: `p_n = (p - lo) * (2 / (hi - lo)) - 1` for x and y (and obstacle centres).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Normalisation {
    pub x: [f64; 2],
    pub y: [f64; 2],
}

impl Normalisation {
    /// Metres -> normalised (f64, the Python code's arithmetic).
    pub fn normalise(&self, x: f64, y: f64) -> (f64, f64) {
        let sx = 2.0 / (self.x[1] - self.x[0]);
        let sy = 2.0 / (self.y[1] - self.y[0]);
        ((x - self.x[0]) * sx - 1.0, (y - self.y[0]) * sy - 1.0)
    }

    /// Normalised -> metres (f64, the Python code's arithmetic).
    pub fn denormalise(&self, xn: f64, yn: f64) -> (f64, f64) {
        (
            (xn + 1.0) * ((self.x[1] - self.x[0]) / 2.0) + self.x[0],
            (yn + 1.0) * ((self.y[1] - self.y[0]) / 2.0) + self.y[0],
        )
    }

    /// A pose (x, y, yaw in metres / radians) as a normalised state [x_n, y_n, cos, sin] (f32).
    pub fn state(&self, x: f64, y: f64, yaw: f64) -> [f32; 4] {
        let (xn, yn) = self.normalise(x, y);
        [xn as f32, yn as f32, yaw.cos() as f32, yaw.sin() as f32]
    }
}

/// Per-step DDIM coefficients as the manifest lists them (f64).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DdimCoefficients {
    pub t: i64,
    pub t_prev: i64,
    pub abar_t: f64,
    pub abar_prev: f64,
    pub c1: f64,
    pub c2: f64,
    pub c3: f64,
    pub c4: f64,
    pub c5: f64,
    pub c6: f64,
    #[serde(default)]
    pub sigma: f64,
}

/// `schedule.ddim` of the manifest.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DdimSpec {
    pub steps: usize,
    #[serde(default)]
    pub eta: f64,
    pub timesteps: Vec<i64>,
    #[serde(default)]
    pub coefficients: Vec<DdimCoefficients>,
}

/// `schedule` of the manifest.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Schedule {
    #[serde(rename = "T")]
    pub t: usize,
    pub betas: Vec<f64>,
    pub alpha_bar: Vec<f64>,
    pub ddim: DdimSpec,
}

/// The fields of a bundle manifest this crate uses (the rest stays in [`Manifest::raw`]).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Manifest {
    pub format: String,
    pub name: String,
    pub kind: ModelKind,
    #[serde(default)]
    pub parameterization: String,
    #[serde(default)]
    pub conditional: Option<bool>,
    pub onnx_file: String,
    pub onnx_sha256: String,
    #[serde(default)]
    pub opset: Option<i64>,
    pub inputs: Vec<IoSpec>,
    pub outputs: Vec<IoSpec>,
    pub horizon: usize,
    #[serde(default = "default_dt")]
    pub dt: f64,
    pub normalisation: Normalisation,
    pub schedule: Schedule,
    #[serde(skip)]
    pub raw: serde_json::Value,
}

fn default_dt() -> f64 {
    0.1
}

const REQUIRED: [&str; 9] = [
    "name",
    "kind",
    "onnx_file",
    "onnx_sha256",
    "inputs",
    "outputs",
    "horizon",
    "normalisation",
    "schedule",
];

/// (name, dtype, dims with None = dynamic batch) of one graph input or output.
type IoSig = (&'static str, &'static str, Vec<Option<i64>>);

/// The one interface every model has: inputs and outputs.
fn interface(horizon: usize) -> (Vec<IoSig>, Vec<IoSig>) {
    let l = horizon as i64;
    (
        vec![
            ("tau", "float32", vec![None, Some(4), Some(l)]),
            ("time", "int64", vec![None]),
            ("cond", "float32", vec![None, Some(2), Some(l)]),
            ("mask", "float32", vec![None]),
        ],
        vec![("eps", "float32", vec![None, Some(4), Some(l)])],
    )
}

/// The manifest path for a bundle path: `<name>.onnx`, `<name>.manifest.json`, or a folder holding
/// exactly one `*.manifest.json`.
pub fn manifest_path_for(path: &Path) -> Result<PathBuf, EnergyError> {
    let s = path.to_string_lossy();
    if s.ends_with(".onnx") {
        let stem = path
            .file_stem()
            .map(|v| v.to_string_lossy().into_owned())
            .unwrap_or_default();
        return Ok(path.with_file_name(format!("{stem}.manifest.json")));
    }
    if path.is_dir() {
        let rd = std::fs::read_dir(path).map_err(|source| EnergyError::Io {
            path: s.to_string(),
            source,
        })?;
        let mut found: Vec<PathBuf> = rd
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.to_string_lossy().ends_with(".manifest.json"))
            .collect();
        found.sort();
        if found.len() != 1 {
            return Err(EnergyError::Manifest {
                path: s.to_string(),
                what: format!(
                    "expected exactly one *.manifest.json, found {}",
                    found.len()
                ),
            });
        }
        return Ok(found.remove(0));
    }
    Ok(path.to_path_buf())
}

impl Manifest {
    /// Reads and checks a manifest (format, fields, schedule consistency); not the ONNX file.
    pub fn read(path: &Path) -> Result<Manifest, EnergyError> {
        let p = path.display().to_string();
        if !path.exists() {
            return Err(EnergyError::ManifestMissing { path: p });
        }
        let text = std::fs::read_to_string(path).map_err(|source| EnergyError::Io {
            path: p.clone(),
            source,
        })?;
        let raw: serde_json::Value =
            serde_json::from_str(&text).map_err(|e| EnergyError::Manifest {
                path: p.clone(),
                what: format!("not valid JSON ({e})"),
            })?;
        let bad = |what: String| EnergyError::Manifest {
            path: p.clone(),
            what,
        };
        if raw.get("format").and_then(|v| v.as_str()) != Some(BUNDLE_FORMAT) {
            return Err(bad(format!(
                "not an rstp model bundle manifest (format != {BUNDLE_FORMAT:?})"
            )));
        }
        for key in REQUIRED {
            if raw.get(key).is_none() {
                return Err(bad(format!("manifest lacks {key:?}")));
            }
        }
        let mut man: Manifest = serde_json::from_value(raw.clone())
            .map_err(|e| bad(format!("malformed manifest: {e}")))?;
        man.raw = raw;
        man.check_schedule().map_err(bad)?;
        if let Some(c) = man.conditional {
            if c != man.kind.is_conditional() {
                return Err(bad(format!(
                    "conditional = {c} contradicts kind {:?}",
                    man.kind
                )));
            }
        }
        let n = man.normalisation;
        let finite = [n.x[0], n.x[1], n.y[0], n.y[1]]
            .iter()
            .all(|v| v.is_finite());
        if !finite || n.x[1] <= n.x[0] || n.y[1] <= n.y[0] {
            return Err(bad(format!(
                "normalisation bounds {n:?} are not increasing finite pairs"
            )));
        }
        Ok(man)
    }

    /// alpha_bar = cumprod(1 - beta) in (0, 1], decreasing; DDIM timesteps within 0..T; per-step
    /// coefficients consistent with alpha_bar and the timesteps.
    fn check_schedule(&self) -> Result<(), String> {
        let s = &self.schedule;
        if s.t == 0 || s.alpha_bar.len() != s.t || s.betas.len() != s.t {
            return Err(format!(
                "schedule: T = {} but {} alpha_bar and {} betas",
                s.t,
                s.alpha_bar.len(),
                s.betas.len()
            ));
        }
        let mut prod = 1.0f64;
        for (i, (&b, &ab)) in s.betas.iter().zip(&s.alpha_bar).enumerate() {
            prod *= 1.0 - b;
            if !(ab > 0.0 && ab <= 1.0) || (prod - ab).abs() > 1e-9 * ab.max(1e-12) + 1e-15 {
                return Err(format!(
                    "schedule: alpha_bar[{i}] = {ab} is not cumprod(1 - beta) = {prod}"
                ));
            }
        }
        let d = &s.ddim;
        if d.timesteps.len() != d.steps || d.timesteps.iter().any(|&t| t < 0 || t as usize >= s.t) {
            return Err(format!(
                "schedule: DDIM timesteps {:?} are not {} indices in 0..{}",
                d.timesteps, d.steps, s.t
            ));
        }
        if !d.coefficients.is_empty() {
            if d.coefficients.len() != d.steps {
                return Err(format!(
                    "schedule: {} DDIM coefficient rows for {} steps",
                    d.coefficients.len(),
                    d.steps
                ));
            }
            for (k, c) in d.coefficients.iter().enumerate() {
                let ab = s.alpha_bar[c.t.clamp(0, s.t as i64 - 1) as usize];
                let abp = if c.t_prev >= 0 {
                    s.alpha_bar[c.t_prev.min(s.t as i64 - 1) as usize]
                } else {
                    1.0
                };
                let want_prev = d.timesteps.get(k + 1).copied().unwrap_or(-1);
                let close = |a: f64, b: f64| (a - b).abs() <= 1e-9 * b.abs().max(1.0);
                if c.t != d.timesteps[k]
                    || c.t_prev != want_prev
                    || !close(c.abar_t, ab)
                    || !close(c.abar_prev, abp)
                    || !close(c.c1, (1.0 / ab).sqrt())
                    || !close(c.c2, (1.0 / ab - 1.0).sqrt())
                    || !close(c.c3, ab.sqrt())
                    || !close(c.c4, 1.0 / (1.0 - ab).sqrt())
                    || !close(c.c5, abp.sqrt())
                    || (d.eta == 0.0 && !close(c.c6, (1.0 - abp).sqrt()))
                {
                    return Err(format!("schedule: DDIM coefficients of step {k} (t = {}) are inconsistent with alpha_bar", c.t));
                }
            }
        }
        Ok(())
    }
}

/// Where a session runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Device {
    /// ONNX Runtime's CPU provider.
    #[default]
    Cpu,
    /// The CUDA provider; loading fails (no silent CPU fallback) when it cannot be registered.
    Cuda { device_id: i32 },
}

/// How to load a bundle, and what the caller expects of it.
#[derive(Debug, Clone, PartialEq)]
pub struct LoadOptions {
    pub device: Device,
    /// Intra-op threads (0 = ONNX Runtime's default, all cores). Default 1, as the Python reference.
    pub intra_threads: usize,
    /// ONNX Runtime sessions of the bundle (default 1). With more, one eps call splits its rows
    /// into that many contiguous parts and runs them at once on as many threads, one session each:
    /// on a CPU with few cores this beats intra-op threads at the planner's small batches (each row's
    /// result is the same either way). Memory: one copy of the weights per session (about 5 MB).
    pub sessions: usize,
    /// Refuse a bundle of another horizon.
    pub expect_horizon: Option<usize>,
    /// Refuse a bundle of another kind.
    pub expect_kind: Option<ModelKind>,
}

impl Default for LoadOptions {
    fn default() -> Self {
        Self {
            device: Device::Cpu,
            intra_threads: 1,
            sessions: 1,
            expect_horizon: None,
            expect_kind: None,
        }
    }
}

/// The planner's default number of sessions per model: the cores this process may use, at most 8
/// (the candidate batch).
pub fn default_sessions() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get()).clamp(1, 8)
}

/// Candidate locations of the ONNX Runtime library, in the order they are tried (none depends on
/// where the binary was built; docs/deployment.md, "ONNX Runtime"):
/// 1. `ORT_DYLIB_PATH` when set (then nothing else);
/// 2. beside the running binary: `libonnxruntime.so.1.32.0`, then `libonnxruntime.so`;
/// 3. the project's `.venv` (the onnxruntime wheel's library) in the binary's folder and each
///    folder above it (a checkout's `target/release/rstp-server` finds that checkout's);
/// 4. the same under the current directory and each folder above it.
pub fn ort_library_candidates() -> Vec<PathBuf> {
    if let Ok(p) = std::env::var("ORT_DYLIB_PATH") {
        if !p.is_empty() {
            return vec![PathBuf::from(p)];
        }
    }
    let exe_dir = std::env::current_exe().ok().and_then(|e| e.canonicalize().ok()).and_then(|e| e.parent().map(Path::to_path_buf));
    let cwd = std::env::current_dir().ok();
    ort_library_candidates_from(exe_dir.as_deref(), cwd.as_deref())
}

/// [`ort_library_candidates`] for a binary in `exe_dir` run from `cwd` (without `ORT_DYLIB_PATH`).
pub fn ort_library_candidates_from(exe_dir: Option<&Path>, cwd: Option<&Path>) -> Vec<PathBuf> {
    let mut out = vec![];
    if let Some(d) = exe_dir {
        out.push(d.join(VENV_ORT_LIB));
        out.push(d.join("libonnxruntime.so"));
    }
    let roots = exe_dir.into_iter().flat_map(Path::ancestors).chain(cwd.into_iter().flat_map(Path::ancestors));
    for r in roots {
        // Only a root with a .venv, except the fallback below (so the list stays short).
        if r.join(".venv").is_dir() {
            for p in venv_ort_libraries(r) {
                if !out.contains(&p) {
                    out.push(p);
                }
            }
        }
    }
    if !out.iter().any(|p| p.components().any(|c| c.as_os_str() == ".venv")) {
        // No .venv anywhere: name where the set-up scripts put the library.
        if let Some(r) = cwd {
            out.extend(venv_ort_libraries(r));
        }
    }
    out
}

/// The onnxruntime wheel's library in `root/.venv`, one path per `lib/python3*` folder there (the
/// venv's Python minor version is the machine's), or the Python 3.11 path when there is no venv yet,
/// so that the error message names where the library is expected.
pub fn venv_ort_libraries(root: &Path) -> Vec<PathBuf> {
    let lib = root.join(".venv").join("lib");
    let mut found: Vec<PathBuf> = std::fs::read_dir(&lib)
        .map(|entries| {
            entries
                .filter_map(Result::ok)
                .filter(|e| e.file_name().to_string_lossy().starts_with("python3"))
                .map(|e| e.path().join(VENV_ORT_SUBDIR).join(VENV_ORT_LIB))
                .collect()
        })
        .unwrap_or_default();
    found.sort();
    if found.is_empty() {
        found.push(lib.join("python3.11").join(VENV_ORT_SUBDIR).join(VENV_ORT_LIB));
    }
    found
}

static ENVIRONMENT: OnceLock<Result<Environment, String>> = OnceLock::new();

/// The process-wide ONNX Runtime environment (ONNX Runtime allows one per process), loading the
/// library from [`ort_library_candidates`] on first use.
pub fn environment() -> Result<&'static Environment, EnergyError> {
    let res = ENVIRONMENT.get_or_init(|| {
        let cands = ort_library_candidates();
        let lib = cands.iter().find(|p| p.exists()).cloned().ok_or_else(|| {
            format!(
                "libonnxruntime not found (run scripts/demo.sh or scripts/install-deps.sh, which install the pinned onnxruntime wheel into .venv, put libonnxruntime.so.1.32.0 beside the binary, or set ORT_DYLIB_PATH to one); ORT_DYLIB_PATH is not set, looked at {}",
                cands.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", ")
            )
        })?;
        let builder = ort::init_from(&lib).map_err(|e| format!("{}: {e}", lib.display()))?;
        let env = builder.with_name("rstp").build().map_err(|e| format!("{}: {e}", lib.display()))?;
        tracing::info!(library = %lib.display(), "ONNX Runtime loaded");
        Ok(env)
    });
    res.as_ref().map_err(|e| EnergyError::Runtime(e.clone()))
}

/// sha256 of a file, lowercase hex.
pub fn sha256_file(path: &Path) -> Result<String, EnergyError> {
    let bytes = std::fs::read(path).map_err(|source| EnergyError::Io {
        path: path.display().to_string(),
        source,
    })?;
    Ok(hex::encode(Sha256::digest(&bytes)))
}

fn dtype_name(t: TensorElementType) -> &'static str {
    match t {
        TensorElementType::Float32 => "float32",
        TensorElementType::Float64 => "float64",
        TensorElementType::Int64 => "int64",
        TensorElementType::Int32 => "int32",
        TensorElementType::Float16 => "float16",
        _ => "other",
    }
}

/// One loaded bundle: an ONNX Runtime session plus its manifest.
pub struct EnergyModel {
    /// One or more sessions of the same graph; a call's rows are split across them (parallel).
    sessions: Vec<Session>,
    manifest: Manifest,
    manifest_path: PathBuf,
    onnx_path: PathBuf,
    device: Device,
    calls: u64,
}

impl std::fmt::Debug for EnergyModel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("EnergyModel")
            .field("name", &self.manifest.name)
            .field("kind", &self.manifest.kind)
            .field("onnx", &self.onnx_path)
            .field("device", &self.device)
            .finish()
    }
}

impl EnergyModel {
    /// Loads and checks a bundle (`<name>.onnx`, `<name>.manifest.json` or its folder).
    pub fn load(path: impl AsRef<Path>, opts: &LoadOptions) -> Result<EnergyModel, EnergyError> {
        let manifest_path = manifest_path_for(path.as_ref())?;
        let manifest = Manifest::read(&manifest_path)?;
        let mp = manifest_path.display().to_string();
        let fname = manifest_path
            .file_name()
            .map(|v| v.to_string_lossy().into_owned())
            .unwrap_or_default();
        let stem = fname
            .strip_suffix(".manifest.json")
            .unwrap_or(&fname)
            .to_string();
        if manifest.onnx_file != format!("{stem}.onnx") || manifest.name != stem {
            return Err(EnergyError::Manifest {
                path: mp,
                what: format!(
                    "manifest of another model: it names model {:?} with file {:?}, but sits at {fname:?} (expected {stem:?} / {stem}.onnx)",
                    manifest.name, manifest.onnx_file
                ),
            });
        }
        let onnx_path = manifest_path.with_file_name(&manifest.onnx_file);
        let op = onnx_path.display().to_string();
        if !onnx_path.exists() {
            return Err(EnergyError::OnnxMissing {
                path: op,
                manifest: fname,
            });
        }
        let sha = sha256_file(&onnx_path)?;
        if sha != manifest.onnx_sha256 {
            return Err(EnergyError::Sha256 {
                path: op,
                got: sha,
                want: manifest.onnx_sha256.clone(),
            });
        }
        if let Some(h) = opts.expect_horizon {
            if manifest.horizon != h {
                return Err(EnergyError::Expectation {
                    path: mp,
                    what: format!("horizon {} but {h} expected", manifest.horizon),
                });
            }
        }
        if let Some(k) = opts.expect_kind {
            if manifest.kind != k {
                return Err(EnergyError::Expectation {
                    path: mp,
                    what: format!("model kind {:?} but {k:?} expected", manifest.kind),
                });
            }
        }
        check_manifest_interface(&manifest, &mp)?;

        let env = environment()?;
        let load = |msg: String| EnergyError::Load {
            path: op.clone(),
            msg,
        };
        if opts.sessions == 0 {
            return Err(load("sessions must be at least 1".into()));
        }
        let make_session = || -> Result<Session, EnergyError> {
            let mut builder = Session::builder(env).map_err(|e| load(e.to_string()))?;
            builder = builder
                .with_intra_threads(opts.intra_threads)
                .map_err(|e| load(e.to_string()))?;
            builder = builder
                .with_inter_threads(1)
                .map_err(|e| load(e.to_string()))?;
            if let Device::Cuda { device_id } = opts.device {
                let ep = CUDA::default()
                    .with_device_id(device_id)
                    .build()
                    .error_on_failure();
                builder =
                    builder
                        .with_execution_providers([ep])
                        .map_err(|e| EnergyError::Provider {
                            path: op.clone(),
                            provider: format!("CUDAExecutionProvider (device {device_id})"),
                            msg: e.to_string(),
                        })?;
            }
            let session = builder
                .commit_from_file(&onnx_path)
                .map_err(|e| load(e.to_string()))?;
            check_session_interface(&session, &manifest, &op)?;
            Ok(session)
        };
        let sessions = (0..opts.sessions).map(|_| make_session()).collect::<Result<Vec<_>, _>>()?;
        let mut model = EnergyModel {
            sessions,
            manifest,
            manifest_path,
            onnx_path,
            device: opts.device,
            calls: 0,
        };
        // One zero row must run and give eps [1, 4, L].
        let l = model.horizon();
        let mut out = vec![0.0f32; 4 * l];
        model
            .eps(&vec![0.0; 4 * l], &[0], &vec![0.0; 2 * l], &[0.0], &mut out)
            .map_err(|e| EnergyError::Interface {
                path: op.clone(),
                what: format!("test run failed: {e}"),
            })?;
        model.calls = 0;
        tracing::info!(model = %model.manifest.name, kind = ?model.manifest.kind, onnx = %op, device = ?opts.device,
            threads = opts.intra_threads, sessions = opts.sessions, "model bundle loaded");
        Ok(model)
    }

    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }
    pub fn manifest_path(&self) -> &Path {
        &self.manifest_path
    }
    pub fn onnx_path(&self) -> &Path {
        &self.onnx_path
    }
    pub fn name(&self) -> &str {
        &self.manifest.name
    }
    pub fn kind(&self) -> ModelKind {
        self.manifest.kind
    }
    pub fn is_conditional(&self) -> bool {
        self.manifest.kind.is_conditional()
    }
    pub fn horizon(&self) -> usize {
        self.manifest.horizon
    }
    pub fn dt(&self) -> f64 {
        self.manifest.dt
    }
    pub fn schedule(&self) -> &Schedule {
        &self.manifest.schedule
    }
    pub fn normalisation(&self) -> &Normalisation {
        &self.manifest.normalisation
    }
    pub fn device(&self) -> Device {
        self.device
    }
    /// ONNX Runtime calls made by [`EnergyModel::eps`] since loading.
    pub fn calls(&self) -> u64 {
        self.calls
    }

    /// eps for B rows: `tau` [B*4*L], `time` [B], `cond` [B*2*L], `mask` [B] -> `out` [B*4*L]
    /// (row-major, channel-major per row, as the ONNX graph). The inputs are passed without copies;
    /// the output is copied into `out`.
    pub fn eps(
        &mut self,
        tau: &[f32],
        time: &[i64],
        cond: &[f32],
        mask: &[f32],
        out: &mut [f32],
    ) -> Result<(), EnergyError> {
        let b = time.len();
        let l = self.manifest.horizon;
        let bad = |what: String| EnergyError::Input {
            model: self.manifest.name.clone(),
            what,
        };
        if b == 0 {
            return Err(bad("batch of 0 rows".into()));
        }
        for (what, got, want) in [
            ("tau", tau.len(), b * 4 * l),
            ("cond", cond.len(), b * 2 * l),
            ("mask", mask.len(), b),
            ("out", out.len(), b * 4 * l),
        ] {
            if got != want {
                return Err(bad(format!(
                    "{what} has {got} values, {want} expected for batch {b}, horizon {l}"
                )));
            }
        }
        let name = self.manifest.name.as_str();
        let k = self.sessions.len().min(b);
        if k <= 1 {
            run_rows(&mut self.sessions[0], name, l, tau, time, cond, mask, out)?;
        } else {
            // Contiguous row ranges, the first `b % k` one row longer.
            let (base, extra) = (b / k, b % k);
            let mut jobs = Vec::with_capacity(k);
            let (mut tau, mut time, mut cond, mut mask, mut out) = (tau, time, cond, mask, &mut *out);
            for (i, session) in self.sessions.iter_mut().take(k).enumerate() {
                let n = base + usize::from(i < extra);
                let (t0, t1) = tau.split_at(n * 4 * l);
                let (m0, m1) = time.split_at(n);
                let (c0, c1) = cond.split_at(n * 2 * l);
                let (k0, k1) = mask.split_at(n);
                let (o0, o1) = std::mem::take(&mut out).split_at_mut(n * 4 * l);
                jobs.push((session, t0, m0, c0, k0, o0));
                (tau, time, cond, mask, out) = (t1, m1, c1, k1, o1);
            }
            std::thread::scope(|scope| {
                let handles: Vec<_> = jobs
                    .into_iter()
                    .map(|(session, t, m, c, k, o)| scope.spawn(move || run_rows(session, name, l, t, m, c, k, o)))
                    .collect();
                handles.into_iter().try_for_each(|h| {
                    h.join().unwrap_or_else(|_| {
                        Err(EnergyError::Run { model: name.to_string(), msg: "an inference thread panicked".into() })
                    })
                })
            })?;
        }
        self.calls += 1;
        Ok(())
    }
}

/// One ONNX Runtime call on `session` for the rows of `tau` (lengths checked by the caller).
#[allow(clippy::too_many_arguments)]
fn run_rows(
    session: &mut Session,
    name: &str,
    l: usize,
    tau: &[f32],
    time: &[i64],
    cond: &[f32],
    mask: &[f32],
    out: &mut [f32],
) -> Result<(), EnergyError> {
    let b = time.len();
    let run = |msg: String| EnergyError::Run { model: name.to_string(), msg };
    let t_tau = TensorRef::from_array_view(([b, 4, l], tau)).map_err(|e| run(e.to_string()))?;
    let t_time = TensorRef::from_array_view(([b], time)).map_err(|e| run(e.to_string()))?;
    let t_cond = TensorRef::from_array_view(([b, 2, l], cond)).map_err(|e| run(e.to_string()))?;
    let t_mask = TensorRef::from_array_view(([b], mask)).map_err(|e| run(e.to_string()))?;
    let outputs = session
        .run(ort::inputs!["tau" => t_tau, "time" => t_time, "cond" => t_cond, "mask" => t_mask])
        .map_err(|e| run(e.to_string()))?;
    let (shape, data) = outputs["eps"].try_extract_tensor::<f32>().map_err(|e| run(e.to_string()))?;
    let want = [b as i64, 4, l as i64];
    if shape[..] != want[..] || data.len() != out.len() {
        return Err(run(format!("eps has shape {shape}, {want:?} expected")));
    }
    out.copy_from_slice(data);
    Ok(())
}

/// The manifest's inputs/outputs must be the model interface at its horizon.
fn check_manifest_interface(man: &Manifest, path: &str) -> Result<(), EnergyError> {
    let (want_in, want_out) = interface(man.horizon);
    for (what, got, want) in [
        ("inputs", &man.inputs, &want_in),
        ("outputs", &man.outputs, &want_out),
    ] {
        let ok = got.len() == want.len()
            && got.iter().zip(want.iter()).all(|(g, (n, d, dims))| {
                g.name == *n
                    && g.dtype == *d
                    && g.shape.len() == dims.len()
                    && dims.iter().enumerate().all(|(i, w)| match w {
                        Some(v) => g.dim(i) == Some(*v),
                        None => g.dim(i).is_none(),
                    })
            });
        if !ok {
            let got: Vec<String> = got
                .iter()
                .map(|g| format!("{} {} {:?}", g.name, g.dtype, g.shape))
                .collect();
            return Err(EnergyError::Interface {
                path: path.to_string(),
                what: format!(
                    "manifest {what} [{}] are not the model interface {want:?} at horizon {}",
                    got.join(", "),
                    man.horizon
                ),
            });
        }
    }
    Ok(())
}

/// The session's inputs/outputs must match the manifest: names and order, element types, ranks and
/// static dimensions (dynamic ones are -1 in ONNX Runtime).
fn check_session_interface(
    session: &Session,
    man: &Manifest,
    path: &str,
) -> Result<(), EnergyError> {
    let describe = |o: &ort::value::Outlet| -> (String, String, Vec<i64>) {
        match o.dtype() {
            ValueType::Tensor { ty, shape, .. } => (
                o.name().to_string(),
                dtype_name(*ty).to_string(),
                shape.to_vec(),
            ),
            other => (o.name().to_string(), format!("{other}"), vec![]),
        }
    };
    for (what, outlets, specs) in [
        ("inputs", session.inputs(), &man.inputs),
        ("outputs", session.outputs(), &man.outputs),
    ] {
        let got: Vec<(String, String, Vec<i64>)> = outlets.iter().map(describe).collect();
        let ok = got.len() == specs.len()
            && got.iter().zip(specs.iter()).all(|((n, d, dims), s)| {
                *n == s.name
                    && *d == s.dtype
                    && dims.len() == s.shape.len()
                    && dims.iter().enumerate().all(|(i, &g)| match s.dim(i) {
                        Some(v) => g == v,
                        None => g < 0,
                    })
            });
        if !ok {
            let want: Vec<String> = specs
                .iter()
                .map(|s| format!("{} {} {:?}", s.name, s.dtype, s.shape))
                .collect();
            return Err(EnergyError::Interface {
                path: path.to_string(),
                what: format!(
                    "graph {what} {got:?} differ from the manifest's [{}]",
                    want.join(", ")
                ),
            });
        }
    }
    Ok(())
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    pub(crate) fn fixtures() -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures")
    }
    pub(crate) fn stm_path() -> PathBuf {
        fixtures().join("models/stm_fixture.manifest.json")
    }
    pub(crate) fn dym_path() -> PathBuf {
        fixtures().join("models/dym_fixture.manifest.json")
    }

    /// Copies both files of a fixture bundle into a temp dir (as `name`), returning the dir.
    fn copy_bundle(src_manifest: &Path, name: &str) -> tempfile::TempDir {
        let dir = tempfile::tempdir().unwrap();
        let man = Manifest::read(src_manifest).unwrap();
        let mut raw = man.raw.clone();
        raw["name"] = serde_json::json!(name);
        raw["onnx_file"] = serde_json::json!(format!("{name}.onnx"));
        std::fs::copy(
            src_manifest.with_file_name(&man.onnx_file),
            dir.path().join(format!("{name}.onnx")),
        )
        .unwrap();
        std::fs::write(
            dir.path().join(format!("{name}.manifest.json")),
            serde_json::to_string(&raw).unwrap(),
        )
        .unwrap();
        dir
    }

    fn edit_manifest(dir: &Path, name: &str, f: impl FnOnce(&mut serde_json::Value)) {
        let p = dir.join(format!("{name}.manifest.json"));
        let mut raw: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
        f(&mut raw);
        std::fs::write(&p, serde_json::to_string(&raw).unwrap()).unwrap();
    }

    fn load_err(p: &Path, opts: &LoadOptions) -> String {
        match EnergyModel::load(p, opts) {
            Ok(_) => panic!("{} loaded but should be refused", p.display()),
            Err(e) => e.to_string(),
        }
    }

    #[test]
    fn the_runtime_library_is_found_in_a_venv_of_any_python_3_minor_version() {
        let root = tempfile::tempdir().unwrap();
        // No venv yet: the expected place is named (for the error message), and it does not exist.
        let none = venv_ort_libraries(root.path());
        assert_eq!(none.len(), 1);
        assert!(!none[0].exists());
        // A Debian 13 venv (Python 3.13) with the wheel installed: that library is the candidate.
        let capi = root.path().join(".venv/lib/python3.13").join(VENV_ORT_SUBDIR);
        std::fs::create_dir_all(&capi).unwrap();
        std::fs::write(capi.join(VENV_ORT_LIB), b"").unwrap();
        std::fs::create_dir_all(root.path().join(".venv/lib/pkgconfig")).unwrap();
        let found = venv_ort_libraries(root.path());
        assert_eq!(found, vec![capi.join(VENV_ORT_LIB)]);
        assert!(found[0].exists());
    }

    #[test]
    fn the_runtime_library_is_searched_beside_the_binary_then_in_the_binarys_checkout_then_the_working_directorys() {
        // Two checkouts: the binary built in one, run from the other. Neither is this crate's.
        let built = tempfile::tempdir().unwrap();
        let other = tempfile::tempdir().unwrap();
        let venv_lib = |root: &Path| {
            let capi = root.join(".venv/lib/python3.11").join(VENV_ORT_SUBDIR);
            std::fs::create_dir_all(&capi).unwrap();
            capi.join(VENV_ORT_LIB)
        };
        let (a, b) = (venv_lib(built.path()), venv_lib(other.path()));
        let exe = built.path().join("target/release");
        std::fs::create_dir_all(&exe).unwrap();
        let c = ort_library_candidates_from(Some(&exe), Some(other.path()));
        assert_eq!(c, vec![exe.join(VENV_ORT_LIB), exe.join("libonnxruntime.so"), a.clone(), b.clone()]);
        // A binary installed alone (no checkout above it): beside it, then the working directory's.
        let alone = tempfile::tempdir().unwrap();
        let c = ort_library_candidates_from(Some(alone.path()), Some(other.path()));
        assert_eq!(c, vec![alone.path().join(VENV_ORT_LIB), alone.path().join("libonnxruntime.so"), b]);
        // Nothing anywhere: the error names the places, the set-up scripts' among them.
        let c = ort_library_candidates_from(Some(alone.path()), Some(alone.path()));
        assert_eq!(c.len(), 3);
        assert!(c[2].ends_with(Path::new(".venv/lib/python3.11").join(VENV_ORT_SUBDIR).join(VENV_ORT_LIB)), "{c:?}");
        assert!(!c.iter().any(|p| p.starts_with(env!("CARGO_MANIFEST_DIR"))), "the build's checkout is searched: {c:?}");
    }

    #[test]
    fn the_library_name_looked_for_is_the_version_the_scripts_install() {
        let req = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scripts/requirements-learn.txt");
        let text = std::fs::read_to_string(&req).unwrap();
        let pin = text
            .lines()
            .find_map(|l| l.trim().strip_prefix("onnxruntime=="))
            .expect("requirements-learn.txt pins onnxruntime");
        assert_eq!(VENV_ORT_LIB, format!("libonnxruntime.so.{pin}"));
    }

    #[test]
    fn energy_loads_fixtures_and_exposes_manifest() {
        let stm = EnergyModel::load(stm_path(), &LoadOptions::default()).unwrap();
        assert_eq!(stm.kind(), ModelKind::Unconditional);
        assert!(!stm.is_conditional());
        assert_eq!(stm.horizon(), 128);
        assert_eq!(stm.schedule().t, 100);
        assert_eq!(
            stm.schedule().ddim.timesteps,
            vec![84, 72, 60, 48, 36, 24, 12, 0]
        );
        assert_eq!(stm.schedule().ddim.coefficients.len(), 8);
        assert!((stm.normalisation().x[0] + 1.4385).abs() < 1e-12);
        let dym = EnergyModel::load(
            fixtures().join("models/dym_fixture.onnx"),
            &LoadOptions::default(),
        )
        .unwrap();
        assert_eq!(dym.kind(), ModelKind::ObstacleConditioned);
        assert!(dym.is_conditional());
    }

    #[test]
    fn energy_parallel_sessions_give_the_rows_of_one_session() {
        let one = LoadOptions::default();
        let three = LoadOptions { sessions: 3, ..LoadOptions::default() };
        let mut a = EnergyModel::load(dym_path(), &one).unwrap();
        let mut b = EnergyModel::load(dym_path(), &three).unwrap();
        let l = a.horizon();
        for rows in [1usize, 2, 5, 8] {
            let tau = crate::model::ddim::standard_normal(rows as u64, rows * 4 * l);
            let cond = crate::model::ddim::standard_normal(99, rows * 2 * l);
            let time: Vec<i64> = (0..rows as i64).map(|i| (i * 13) % 100).collect();
            let mask: Vec<f32> = (0..rows).map(|i| (i % 2) as f32).collect();
            let (mut oa, mut ob) = (vec![0.0f32; rows * 4 * l], vec![1.0f32; rows * 4 * l]);
            a.eps(&tau, &time, &cond, &mask, &mut oa).unwrap();
            b.eps(&tau, &time, &cond, &mask, &mut ob).unwrap();
            let err = oa.iter().zip(&ob).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
            assert!(err <= 1e-6, "{rows} rows: {err}");
        }
        assert_eq!(b.calls(), 4);
        assert!(EnergyModel::load(dym_path(), &LoadOptions { sessions: 0, ..one }).is_err());
    }

    #[test]
    fn energy_eps_is_deterministic_and_rowwise() {
        let mut m = EnergyModel::load(dym_path(), &LoadOptions::default()).unwrap();
        let l = m.horizon();
        let b = 3;
        let tau: Vec<f32> = (0..b * 4 * l)
            .map(|i| ((i * 37 % 101) as f32 / 50.0) - 1.0)
            .collect();
        let cond: Vec<f32> = (0..b * 2 * l)
            .map(|i| ((i * 13 % 29) as f32 / 14.0) - 1.0)
            .collect();
        let time = [99i64, 50, 0];
        let mask = [1.0f32, 0.0, 1.0];
        let mut a = vec![0.0; b * 4 * l];
        let mut c = vec![1.0; b * 4 * l];
        m.eps(&tau, &time, &cond, &mask, &mut a).unwrap();
        m.eps(&tau, &time, &cond, &mask, &mut c).unwrap();
        assert_eq!(a, c);
        assert!(a.iter().all(|v| v.is_finite()) && a.iter().any(|v| *v != 0.0));
        // row 1 alone gives (nearly) the same as inside the batch
        let mut one = vec![0.0; 4 * l];
        m.eps(
            &tau[4 * l..8 * l],
            &time[1..2],
            &cond[2 * l..4 * l],
            &mask[1..2],
            &mut one,
        )
        .unwrap();
        let d = one
            .iter()
            .zip(&a[4 * l..8 * l])
            .map(|(x, y)| (x - y).abs())
            .fold(0.0f32, f32::max);
        assert!(d < 1e-4, "row differs by {d}");
        // mask 0: the condition contributes nothing
        let cond2: Vec<f32> = cond.iter().map(|v| -v).collect();
        let mut e = vec![0.0; b * 4 * l];
        m.eps(&tau, &time, &cond2, &mask, &mut e).unwrap();
        assert_eq!(&e[4 * l..8 * l], &a[4 * l..8 * l]);
        assert_ne!(&e[..4 * l], &a[..4 * l]);
        // wrong buffer sizes are refused
        assert!(m.eps(&tau[1..], &time, &cond, &mask, &mut a).is_err());
        assert!(m.eps(&tau, &time, &cond, &mask[..2], &mut a).is_err());
        assert_eq!(m.calls(), 4);
    }

    #[test]
    fn energy_refuses_missing_files() {
        let e = load_err(
            &fixtures().join("models/nope.manifest.json"),
            &LoadOptions::default(),
        );
        assert!(
            e.contains("nope.manifest.json") && e.contains("not found"),
            "{e}"
        );
        let dir = copy_bundle(&stm_path(), "m");
        std::fs::remove_file(dir.path().join("m.onnx")).unwrap();
        let e = load_err(&dir.path().join("m.manifest.json"), &LoadOptions::default());
        assert!(e.contains("m.onnx") && e.contains("missing"), "{e}");
    }

    #[test]
    fn energy_refuses_a_flipped_byte() {
        let dir = copy_bundle(&stm_path(), "m");
        let p = dir.path().join("m.onnx");
        let mut bytes = std::fs::read(&p).unwrap();
        let i = bytes.len() / 2;
        bytes[i] ^= 0x01;
        std::fs::write(&p, &bytes).unwrap();
        let e = load_err(&dir.path().join("m.manifest.json"), &LoadOptions::default());
        assert!(
            e.contains("m.onnx") && e.contains("sha256") && e.contains("corrupt"),
            "{e}"
        );
    }

    #[test]
    fn energy_refuses_a_file_that_is_not_onnx() {
        let dir = copy_bundle(&stm_path(), "m");
        let p = dir.path().join("m.onnx");
        std::fs::write(&p, b"this is not an onnx model").unwrap();
        let sha = sha256_file(&p).unwrap();
        edit_manifest(dir.path(), "m", |m| {
            m["onnx_sha256"] = serde_json::json!(sha)
        });
        let e = load_err(&dir.path().join("m.manifest.json"), &LoadOptions::default());
        assert!(e.contains("m.onnx") && e.contains("cannot load"), "{e}");
    }

    #[test]
    fn energy_refuses_mismatched_manifests() {
        let opts = LoadOptions::default();
        // a manifest of another model next to this file
        let dir = copy_bundle(&stm_path(), "m");
        let other = Manifest::read(&dym_path()).unwrap().raw;
        std::fs::write(
            dir.path().join("m.manifest.json"),
            serde_json::to_string(&other).unwrap(),
        )
        .unwrap();
        let e = load_err(&dir.path().join("m.manifest.json"), &opts);
        assert!(
            e.contains("another model") && e.contains("dym_fixture"),
            "{e}"
        );
        // the other model's manifest renamed to this file: the sha256 tells
        edit_manifest(dir.path(), "m", |m| {
            m["name"] = serde_json::json!("m");
            m["onnx_file"] = serde_json::json!("m.onnx");
        });
        let e = load_err(&dir.path().join("m.manifest.json"), &opts);
        assert!(e.contains("sha256"), "{e}");

        // wrong input names (manifest and graph disagree)
        let dir = copy_bundle(&stm_path(), "m");
        edit_manifest(dir.path(), "m", |m| {
            m["inputs"][1]["name"] = serde_json::json!("t")
        });
        let e = load_err(&dir.path().join("m.manifest.json"), &opts);
        assert!(
            e.contains("m.manifest.json") && e.contains("interface"),
            "{e}"
        );
        // wrong horizon
        let dir = copy_bundle(&stm_path(), "m");
        edit_manifest(dir.path(), "m", |m| m["horizon"] = serde_json::json!(64));
        let e = load_err(&dir.path().join("m.manifest.json"), &opts);
        assert!(e.contains("interface") && e.contains("64"), "{e}");
        // a horizon the caller does not expect
        let e = load_err(
            &stm_path(),
            &LoadOptions {
                expect_horizon: Some(64),
                ..LoadOptions::default()
            },
        );
        assert!(e.contains("horizon 128 but 64 expected"), "{e}");
        let e = load_err(
            &stm_path(),
            &LoadOptions {
                expect_kind: Some(ModelKind::ObstacleConditioned),
                ..LoadOptions::default()
            },
        );
        assert!(e.contains("kind"), "{e}");
        // a dtype other than the interface's
        let dir = copy_bundle(&stm_path(), "m");
        edit_manifest(dir.path(), "m", |m| {
            m["inputs"][2]["dtype"] = serde_json::json!("float64");
        });
        let e = load_err(&dir.path().join("m.manifest.json"), &opts);
        assert!(e.contains("interface"), "{e}");
        // not a bundle / not JSON / missing field / bad schedule
        let dir = copy_bundle(&stm_path(), "m");
        edit_manifest(dir.path(), "m", |m| {
            m["format"] = serde_json::json!("something-else")
        });
        assert!(load_err(&dir.path().join("m.manifest.json"), &opts)
            .contains("not an rstp model bundle"));
        let dir = copy_bundle(&stm_path(), "m");
        edit_manifest(dir.path(), "m", |m| {
            m.as_object_mut().unwrap().remove("schedule");
        });
        assert!(load_err(&dir.path().join("m.manifest.json"), &opts).contains("lacks \"schedule\""));
        let dir = copy_bundle(&stm_path(), "m");
        edit_manifest(dir.path(), "m", |m| {
            m["schedule"]["ddim"]["coefficients"][2]["c2"] = serde_json::json!(3.0)
        });
        assert!(load_err(&dir.path().join("m.manifest.json"), &opts)
            .contains("DDIM coefficients of step 2"));
        let dir = copy_bundle(&stm_path(), "m");
        edit_manifest(dir.path(), "m", |m| {
            m["schedule"]["alpha_bar"][5] = serde_json::json!(0.5)
        });
        assert!(load_err(&dir.path().join("m.manifest.json"), &opts).contains("alpha_bar[5]"));
        let dir = copy_bundle(&stm_path(), "m");
        std::fs::write(dir.path().join("m.manifest.json"), "{not json").unwrap();
        assert!(load_err(&dir.path().join("m.manifest.json"), &opts).contains("not valid JSON"));
    }

    #[test]
    fn energy_graph_checked_against_manifest() {
        // The dym graph under a manifest that claims the stm graph's sha: accepted only if names /
        // types / shapes match; here we change a static dim in both the manifest interface and
        // horizon so that the manifest is self-consistent but the graph is not.
        let dir = copy_bundle(&stm_path(), "m");
        edit_manifest(dir.path(), "m", |m| {
            m["horizon"] = serde_json::json!(64);
            for k in ["inputs", "outputs"] {
                for io in m[k].as_array_mut().unwrap() {
                    let s = io["shape"].as_array_mut().unwrap();
                    if s.len() == 3 {
                        s[2] = serde_json::json!(64);
                    }
                }
            }
        });
        let e = load_err(&dir.path().join("m.manifest.json"), &LoadOptions::default());
        assert!(
            e.contains("m.onnx") && e.contains("differ from the manifest"),
            "{e}"
        );
    }

    #[test]
    fn energy_cuda_request_is_an_error_not_a_fallback() {
        // The CPU wheel has no CUDA provider: asking for it must fail, naming the provider.
        let r = EnergyModel::load(
            stm_path(),
            &LoadOptions {
                device: Device::Cuda { device_id: 0 },
                ..LoadOptions::default()
            },
        );
        match r {
            Err(EnergyError::Provider { provider, .. }) => assert!(provider.contains("CUDA")),
            Err(e) => panic!("unexpected error {e}"),
            Ok(m) => {
                // Only possible with a GPU build of ONNX Runtime and a GPU.
                assert_eq!(m.device(), Device::Cuda { device_id: 0 });
                eprintln!("CUDA provider registered (GPU build of ONNX Runtime)");
            }
        }
    }

    #[test]
    fn energy_normalisation_round_trips() {
        let n = Normalisation {
            x: [-1.4385, 5.01153],
            y: [-1.49426, 5.85574],
        };
        let (a, b) = n.normalise(-1.4385, 5.85574);
        assert!((a + 1.0).abs() < 1e-12 && (b - 1.0).abs() < 1e-12);
        let (x, y) = n.denormalise(n.normalise(2.0, 3.0).0, n.normalise(2.0, 3.0).1);
        assert!((x - 2.0).abs() < 1e-12 && (y - 3.0).abs() < 1e-12);
        let s = n.state(0.0, 0.0, std::f64::consts::FRAC_PI_2);
        assert!(s[2].abs() < 1e-7 && (s[3] - 1.0).abs() < 1e-7);
    }
}
