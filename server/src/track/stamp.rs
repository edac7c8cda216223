//! Idempotent steps: each step's inputs (settings, and the sha256 of the files it reads) are hashed
//! into `.stamps/STEP.json` when it finishes; a rerun skips a step whose stamp has the same hash and
//! whose outputs all exist, and redoes it (and so everything downstream, whose inputs hash its
//! outputs) otherwise. A step that crashed wrote no stamp, so it runs again.

use super::TrackError;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// The inputs of one step: named values and files, hashed together.
#[derive(Debug, Clone, Default)]
pub struct Inputs {
    items: BTreeMap<String, String>,
}

impl Inputs {
    pub fn new() -> Self {
        Self::default()
    }

    /// A setting (serialised as JSON).
    pub fn value(mut self, key: &str, value: impl Serialize) -> Self {
        let text = serde_json::to_string(&value).unwrap_or_else(|e| format!("unserialisable: {e}"));
        self.items.insert(key.to_string(), text);
        self
    }

    /// A file the step reads: its sha256.
    pub fn file(mut self, key: &str, path: &Path) -> Result<Self, TrackError> {
        self.items.insert(key.to_string(), sha256_file(path)?);
        Ok(self)
    }

    /// The hash of everything (hex).
    pub fn digest(&self) -> String {
        let mut h = Sha256::new();
        for (k, v) in &self.items {
            h.update(k.as_bytes());
            h.update([0]);
            h.update(v.as_bytes());
            h.update([0]);
        }
        hex::encode(h.finalize())
    }
}

/// The sha256 of a file's bytes (hex).
pub fn sha256_file(path: &Path) -> Result<String, TrackError> {
    let bytes = std::fs::read(path).map_err(|e| TrackError::io(path, e))?;
    Ok(hex::encode(Sha256::digest(&bytes)))
}

/// What a finished step left behind.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Stamp {
    pub step: String,
    /// [`Inputs::digest`] of the run that wrote it.
    pub inputs: String,
    /// Wall time of the run that wrote it (s).
    pub wall_s: f64,
    /// When it finished (seconds since 1970, UTC).
    pub finished_unix_s: u64,
    /// Its outputs, relative to the track folder.
    pub outputs: Vec<String>,
}

/// The stamps of one track.
pub struct Stamps {
    root: PathBuf,
    dir: PathBuf,
}

impl Stamps {
    pub fn new(root: &Path) -> Self {
        Self { root: root.to_path_buf(), dir: root.join(".stamps") }
    }

    fn path(&self, step: &str) -> PathBuf {
        self.dir.join(format!("{step}.json"))
    }

    /// The stamp of `step`, if it finished once.
    pub fn read(&self, step: &str) -> Option<Stamp> {
        let text = std::fs::read_to_string(self.path(step)).ok()?;
        serde_json::from_str(&text).ok()
    }

    /// True when `step` finished with these inputs and its outputs all exist.
    pub fn up_to_date(&self, step: &str, inputs: &Inputs) -> bool {
        match self.read(step) {
            Some(s) => s.inputs == inputs.digest() && s.outputs.iter().all(|o| self.root.join(o).exists()),
            None => false,
        }
    }

    /// Forget `step` (before it runs again: a crash then leaves no stale stamp).
    pub fn clear(&self, step: &str) -> Result<(), TrackError> {
        let p = self.path(step);
        match std::fs::remove_file(&p) {
            Ok(()) => Ok(()),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
            Err(e) => Err(TrackError::io(&p, e)),
        }
    }

    /// Record that `step` finished (written to a temporary file, then renamed).
    pub fn write(&self, step: &str, inputs: &Inputs, outputs: &[PathBuf], wall_s: f64) -> Result<Stamp, TrackError> {
        std::fs::create_dir_all(&self.dir).map_err(|e| TrackError::io(&self.dir, e))?;
        let rel = |p: &PathBuf| p.strip_prefix(&self.root).unwrap_or(p).display().to_string();
        let finished_unix_s = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0);
        let stamp = Stamp { step: step.to_string(), inputs: inputs.digest(), wall_s, finished_unix_s, outputs: outputs.iter().map(rel).collect() };
        let text = serde_json::to_string_pretty(&stamp).map_err(|e| TrackError::step(step, e))?;
        let (p, tmp) = (self.path(step), self.dir.join(format!(".{step}.json.tmp")));
        std::fs::write(&tmp, text + "\n").map_err(|e| TrackError::io(&tmp, e))?;
        std::fs::rename(&tmp, &p).map_err(|e| TrackError::io(&p, e))?;
        Ok(stamp)
    }
}

/// A date `YYYY-MM-DD` (UTC) of seconds since 1970.
pub fn utc_date(unix_s: u64) -> String {
    // Howard Hinnant's civil_from_days.
    let z = (unix_s / 86_400) as i64 + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!("{y:04}-{m:02}-{d:02}")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_step_is_up_to_date_only_with_the_same_inputs_and_its_outputs() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("out.txt");
        std::fs::write(&out, "x").unwrap();
        let stamps = Stamps::new(dir.path());
        let inputs = Inputs::new().value("count", 3).file("out", &out).unwrap();
        assert!(!stamps.up_to_date("s", &inputs));
        stamps.write("s", &inputs, std::slice::from_ref(&out), 1.5).unwrap();
        assert!(stamps.up_to_date("s", &inputs));
        assert_eq!(stamps.read("s").unwrap().outputs, vec!["out.txt".to_string()]);
        assert!(!stamps.up_to_date("s", &Inputs::new().value("count", 4).file("out", &out).unwrap()));
        std::fs::remove_file(&out).unwrap();
        assert!(!stamps.up_to_date("s", &inputs), "a missing output makes the step run again");
    }

    #[test]
    fn dates_are_utc_calendar_days() {
        assert_eq!(utc_date(0), "1970-01-01");
        assert_eq!(utc_date(1_798_070_400), "2026-12-24");
    }
}
