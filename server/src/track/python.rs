//! The Python side of a track: `rstp_learn` (training, ONNX export, the reference sampler), run as
//! subprocesses of the repository's `.venv` (or `--python`). Each run writes its output to a log
//! file; a failure quotes the log's last lines.

use super::TrackError;
use std::ffi::OsString;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

/// Where training runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Device {
    Cpu,
    Cuda,
}

impl Device {
    pub fn name(self) -> &'static str {
        match self {
            Device::Cpu => "cpu",
            Device::Cuda => "cuda",
        }
    }
}

/// What the interpreter has.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct PythonInfo {
    pub python: String,
    pub torch: String,
    pub cuda: bool,
    /// The CUDA device's name, when there is one.
    pub gpu: Option<String>,
}

/// A Python interpreter with `rstp_learn` installed.
#[derive(Debug, Clone)]
pub struct Python {
    pub exe: PathBuf,
}

const PREFLIGHT: &str = "import json, sys, torch, onnxruntime, tqdm, rstp_learn.train, rstp_learn.export, rstp_learn.sample\n\
cuda = torch.cuda.is_available()\n\
print(json.dumps({'python': sys.version.split()[0], 'torch': torch.__version__, 'cuda': cuda, \
'gpu': torch.cuda.get_device_name(0) if cuda else None}))\n";

impl Python {
    /// `explicit`, else `$RSTP_PYTHON`, else `.venv/bin/python` of the current folder when it exists,
    /// else `python3` on the PATH.
    pub fn find(explicit: Option<&Path>) -> Self {
        let exe = explicit
            .map(Path::to_path_buf)
            .or_else(|| std::env::var_os("RSTP_PYTHON").map(PathBuf::from))
            .or_else(|| Some(PathBuf::from(".venv/bin/python")).filter(|p| p.is_file()))
            .unwrap_or_else(|| PathBuf::from("python3"));
        Self { exe }
    }

    /// Checks, in seconds, that the interpreter runs and has torch, onnxruntime and `rstp_learn`,
    /// and that CUDA is there when `device` asks for it.
    pub fn preflight(&self, device: Device) -> Result<PythonInfo, TrackError> {
        let exe = self.exe.display();
        let out = Command::new(&self.exe).arg("-c").arg(PREFLIGHT).output().map_err(|e| {
            TrackError::Python(format!("cannot run {exe}: {e}; run `bash scripts/install-deps.sh` (it makes .venv), or pass --python"))
        })?;
        if !out.status.success() {
            let err = String::from_utf8_lossy(&out.stderr);
            let last = err.lines().last().unwrap_or("");
            return Err(TrackError::Python(format!(
                "{exe} lacks the training side ({last}); run `bash scripts/install-deps.sh`, or pass --python with torch, onnxruntime and rstp_learn"
            )));
        }
        let text = String::from_utf8_lossy(&out.stdout);
        let info: PythonInfo = serde_json::from_str(text.trim()).map_err(|e| TrackError::Python(format!("{exe}: unexpected answer {text:?}: {e}")))?;
        if device == Device::Cuda && !info.cuda {
            return Err(TrackError::Python(format!(
                "--device cuda: torch {} of {exe} sees no CUDA device (torch.cuda.is_available() is False): \
                 no GPU here, no driver, or a CPU-only torch build; train with --device cpu, or install a CUDA build of torch",
                info.torch
            )));
        }
        Ok(info)
    }

    /// Starts `python -m MODULE ARGS...` with stdout and stderr to `log`.
    pub fn spawn(&self, module: &str, args: &[OsString], log: &Path) -> Result<Child, TrackError> {
        if let Some(dir) = log.parent() {
            std::fs::create_dir_all(dir).map_err(|e| TrackError::io(dir, e))?;
        }
        let file = std::fs::File::create(log).map_err(|e| TrackError::io(log, e))?;
        let err = file.try_clone().map_err(|e| TrackError::io(log, e))?;
        tracing::debug!(python = %self.exe.display(), module, ?args, log = %log.display(), "python");
        Command::new(&self.exe)
            .arg("-m")
            .arg(module)
            .args(args)
            .env("PYTHONUNBUFFERED", "1")
            .stdin(Stdio::null())
            .stdout(file)
            .stderr(err)
            .spawn()
            .map_err(|e| TrackError::Python(format!("cannot run {}: {e}", self.exe.display())))
    }

    /// Runs `python -m MODULE ARGS...` to the end under a spinner that shows the log's progress.
    pub fn run(&self, what: &str, module: &str, args: &[OsString], log: &Path) -> Result<(), TrackError> {
        let mut child = self.spawn(module, args, log)?;
        let bar = indicatif::ProgressBar::new_spinner();
        bar.set_style(
            indicatif::ProgressStyle::with_template("{elapsed_precise} {spinner} {msg}").unwrap_or_else(|_| indicatif::ProgressStyle::default_spinner()),
        );
        let status = loop {
            match child.try_wait() {
                Ok(Some(status)) => break status,
                Ok(None) => {
                    let pos = tqdm_position(&tail(log, 4096)).map(|(n, m)| format!(" {n}/{m}")).unwrap_or_default();
                    bar.set_message(format!("{what}{pos} (log {})", log.display()));
                    bar.tick();
                    std::thread::sleep(Duration::from_millis(500));
                }
                Err(e) => return Err(TrackError::Python(format!("{what}: {e}"))),
            }
        };
        bar.finish_and_clear();
        check_exit(what, status, log)
    }
}

/// An error quoting the log's last lines unless `status` is a success.
pub fn check_exit(what: &str, status: std::process::ExitStatus, log: &Path) -> Result<(), TrackError> {
    if status.success() {
        return Ok(());
    }
    let text = tail(log, 8192);
    let lines: Vec<&str> = text.split(['\n', '\r']).filter(|l| !l.trim().is_empty()).collect();
    let last = lines[lines.len().saturating_sub(12)..].join("\n  ");
    Err(TrackError::Python(format!("{what} failed ({status}); the end of {}:\n  {last}", log.display())))
}

/// The last `bytes` bytes of a file as text (empty when it cannot be read).
pub fn tail(path: &Path, bytes: u64) -> String {
    use std::io::{Read, Seek, SeekFrom};
    let Ok(mut f) = std::fs::File::open(path) else { return String::new() };
    let len = f.metadata().map(|m| m.len()).unwrap_or(0);
    let _ = f.seek(SeekFrom::Start(len.saturating_sub(bytes)));
    let mut buf = Vec::new();
    let _ = f.read_to_end(&mut buf);
    String::from_utf8_lossy(&buf).into_owned()
}

/// The newest `N/M` of a tqdm bar in `text` (its updates are separated by carriage returns).
pub fn tqdm_position(text: &str) -> Option<(u64, u64)> {
    text.split(['\r', '\n']).rev().find_map(|seg| {
        let after = &seg[seg.rfind('|')? + 1..];
        let (n, m) = after.split_whitespace().next()?.split_once('/')?;
        Some((n.parse().ok()?, m.parse().ok()?))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_newest_tqdm_position_is_read_from_a_log() {
        let log = "[train] stm: 10 demos\nstm:   2%|▎   | 1/40 [00:01<00:40,  1.04s/it]\rstm:   5%|▌   | 2/40 [00:01<00:31, avg=1.3]\r";
        assert_eq!(tqdm_position(log), Some((2, 40)));
        assert_eq!(tqdm_position("[train] no bar yet\n"), None);
    }

    #[test]
    fn a_missing_interpreter_is_a_clear_error() {
        let e = Python { exe: PathBuf::from("/nonexistent/python") }.preflight(Device::Cpu).unwrap_err().to_string();
        assert!(e.contains("cannot run /nonexistent/python") && e.contains("install-deps.sh"), "{e}");
    }
}
