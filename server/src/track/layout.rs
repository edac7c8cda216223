//! Where each artefact of a track lies, and opening a finished track for `--track DIR`.
//!
//! ```text
//! tracks/NAME/
//!   scene.toml            the scene: the map copy, the goal, a start for the demo
//!   scene.svg             the map with the goal, the start and the start set
//!   map/                  the map_server YAML and its image, copied
//!   starts/d_a.json       the start set, uniform over the navigable area
//!   boxes/                random box layouts on the map with their start sets (the DyM's check)
//!   data/static, data/dynamic   the MPC demonstrations (demos.npz, manifest.json, sample.svg)
//!   runs/stm, runs/dym    training runs: configuration, checkpoints, loss curves (not committed)
//!   models/stm, models/dym  the exported ONNX bundles with their manifests
//!   quality/              the quality gate (raw samples) on the start set and one box layout
//!   eval/                 eval summaries (JSON, Markdown, CSV) on the start set and the box layouts
//!   plan.svg              one plan from the scene's start
//!   track.json            the command's settings
//!   .stamps/STEP.json     each step's inputs (hashed), wall time and outputs
//!   README.md             the figures and pictures
//! ```

use super::TrackError;
use std::path::{Path, PathBuf};

/// A track folder.
#[derive(Debug, Clone)]
pub struct Track {
    pub root: PathBuf,
}

impl Track {
    /// The layout of a track folder (it need not exist yet).
    pub fn at(root: &Path) -> Self {
        Self { root: root.to_path_buf() }
    }

    /// A finished track for `--track DIR`: its scene and both bundles must exist.
    pub fn open(root: &Path) -> Result<Self, TrackError> {
        let t = Self::at(root);
        let open = |why: String| TrackError::Open { path: root.display().to_string(), why };
        if !root.is_dir() {
            return Err(open("no such folder (make one with `rstp-server track new --map MAP.yaml --goal X,Y,YAW --out DIR`)".into()));
        }
        if !t.scene().is_file() {
            return Err(open(format!("{} is missing: not a track folder, or `track new` stopped before its scene step", t.scene().display())));
        }
        for name in ["stm", "dym"] {
            let m = t.manifest(name);
            if !m.is_file() {
                return Err(open(format!("{} is missing: `track new` has not exported the models yet (rerun it to resume)", m.display())));
            }
        }
        Ok(t)
    }

    /// The track's name: its folder's.
    pub fn name(&self) -> String {
        self.root.file_name().and_then(|n| n.to_str()).unwrap_or("track").to_string()
    }

    pub fn scene(&self) -> PathBuf {
        self.root.join("scene.toml")
    }
    pub fn scene_svg(&self) -> PathBuf {
        self.root.join("scene.svg")
    }
    pub fn map_dir(&self) -> PathBuf {
        self.root.join("map")
    }
    pub fn starts(&self) -> PathBuf {
        self.root.join("starts").join("d_a.json")
    }
    pub fn boxes(&self) -> PathBuf {
        self.root.join("boxes")
    }
    /// Demonstrations: `static` or `dynamic`.
    pub fn demos(&self, kind: &str) -> PathBuf {
        self.root.join("data").join(kind)
    }
    /// A training run folder: `stm` or `dym`.
    pub fn run(&self, name: &str) -> PathBuf {
        self.root.join("runs").join(name)
    }
    pub fn models(&self) -> PathBuf {
        self.root.join("models")
    }
    pub fn bundle(&self, name: &str) -> PathBuf {
        self.models().join(name)
    }
    pub fn manifest(&self, name: &str) -> PathBuf {
        self.bundle(name).join(format!("{name}.manifest.json"))
    }
    pub fn quality(&self) -> PathBuf {
        self.root.join("quality")
    }
    pub fn eval(&self) -> PathBuf {
        self.root.join("eval")
    }
    pub fn plan_svg(&self) -> PathBuf {
        self.root.join("plan.svg")
    }
    pub fn settings(&self) -> PathBuf {
        self.root.join("track.json")
    }
    pub fn stamps(&self) -> PathBuf {
        self.root.join(".stamps")
    }
    pub fn readme(&self) -> PathBuf {
        self.root.join("README.md")
    }
}

/// `--track DIR` of `plan`, `serve`, `demo` and `eval`: the track's scene file and models folder.
pub fn scene_and_models(dir: &Path) -> Result<(PathBuf, PathBuf), TrackError> {
    let t = Track::open(dir)?;
    Ok((t.scene(), t.models()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn opening_a_folder_that_is_no_track_says_what_is_missing() {
        let dir = tempfile::tempdir().unwrap();
        let e = Track::open(&dir.path().join("none")).unwrap_err().to_string();
        assert!(e.contains("no such folder") && e.contains("track new"), "{e}");
        let e = Track::open(dir.path()).unwrap_err().to_string();
        assert!(e.contains("scene.toml is missing"), "{e}");
        std::fs::write(dir.path().join("scene.toml"), "").unwrap();
        let e = Track::open(dir.path()).unwrap_err().to_string();
        assert!(e.contains("stm.manifest.json is missing") && e.contains("resume"), "{e}");
    }
}
