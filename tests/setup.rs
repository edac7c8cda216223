//! The set-up scripts' venv step (`ensure_venv` of `scripts/setup-common.sh`, used by
//! `scripts/install-deps.sh` and `scripts/demo.sh`) on a fresh Debian machine, whose python3 cannot
//! make a virtual environment until apt-get installs python3-venv. `python3`, `apt-get` and `sudo`
//! are stand-ins on PATH that record their calls; the script itself is the real one.

use std::os::unix::fs::PermissionsExt;
use std::path::{Path, PathBuf};
use std::process::Command;

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn write_exe(path: &Path, body: &str) {
    std::fs::write(path, body).unwrap();
    std::fs::set_permissions(path, std::fs::Permissions::from_mode(0o755)).unwrap();
}

/// `python3 -m venv DIR` fails as Debian's does ("ensurepip is not available", a half-made folder
/// left behind) until `apt-get install ... python3-venv` has run (MARKER exists); every call is
/// logged to LOG.
const PYTHON3: &str = r#"#!/bin/sh
echo "python3 $*" >> "LOG"
if [ "$1" = "-m" ] && [ "$2" = "venv" ]; then
  if [ ! -e "MARKER" ]; then
    mkdir -p "$3/bin"
    echo "The virtual environment was not created successfully because ensurepip is not available." >&2
    exit 1
  fi
  mkdir -p "$3/bin" && printf '#!/bin/sh\n' > "$3/bin/python" && chmod +x "$3/bin/python"
  exit 0
fi
exit 3
"#;
const APT_GET: &str = r#"#!/bin/sh
echo "apt-get $*" >> "LOG"
case " $* " in *" install "*python3-venv*) : > "MARKER" ;; esac
exit 0
"#;
const SUDO: &str = "#!/bin/sh\necho \"sudo $*\" >> \"LOG\"\nexec \"$@\"\n";

/// A bin folder with the stand-ins; with `venv_works` python3-venv counts as installed already.
fn stand_ins(dir: &Path, venv_works: bool) -> PathBuf {
    let bin = dir.join("bin");
    std::fs::create_dir_all(&bin).unwrap();
    let log = dir.join("calls.log").display().to_string();
    let marker = dir.join("python3-venv-installed");
    if venv_works {
        std::fs::write(&marker, "").unwrap();
    }
    let marker = marker.display().to_string();
    for (name, body) in [("python3", PYTHON3), ("apt-get", APT_GET), ("sudo", SUDO)] {
        write_exe(&bin.join(name), &body.replace("LOG", &log).replace("MARKER", &marker));
    }
    bin
}

fn ensure_venv(work: &Path, bin: &Path) -> std::process::Output {
    let script = repo().join("scripts/setup-common.sh");
    let path = format!("{}:{}", bin.display(), std::env::var("PATH").unwrap_or_default());
    Command::new("bash")
        .arg("-c")
        .arg(format!("set -euo pipefail; source '{}'; ensure_venv", script.display()))
        .current_dir(work)
        .env("PATH", path)
        .output()
        .expect("run bash")
}

fn calls(dir: &Path) -> String {
    std::fs::read_to_string(dir.join("calls.log")).unwrap_or_default()
}

/// Runs `ensure_venv` in a fresh checkout folder with the stand-ins; checks that it made the venv
/// and returns the temp dir, the checkout, the stand-ins' folder, the output and the calls made.
fn first_run(venv_works: bool) -> (tempfile::TempDir, PathBuf, PathBuf, std::process::Output, String) {
    let dir = tempfile::tempdir().unwrap();
    let work = dir.path().join("repo");
    std::fs::create_dir_all(&work).unwrap();
    let bin = stand_ins(dir.path(), venv_works);
    let out = ensure_venv(&work, &bin);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(work.join(".venv/bin/python").exists());
    let log = calls(dir.path());
    (dir, work, bin, out, log)
}

#[test]
fn a_python_without_venv_gets_python3_venv_from_apt_and_the_venv_is_made() {
    let (dir, work, bin, out, log) = first_run(false);
    assert!(log.contains("apt-get install -y -qq python3-venv"), "{log}");
    // the failed first try's folder was removed before the second try made the venv
    assert_eq!(log.matches("python3 -m venv .venv").count(), 2, "{log}");
    assert!(String::from_utf8_lossy(&out.stdout).contains("installing python3-venv"));
    // a second run finds the venv and calls nothing
    let out = ensure_venv(&work, &bin);
    assert!(out.status.success());
    assert_eq!(calls(dir.path()), log);
}

#[test]
fn a_python_with_venv_makes_the_venv_without_apt() {
    let (_dir, _work, _bin, _out, log) = first_run(true);
    assert_eq!(log.trim(), "python3 -m venv .venv", "{log}");
}
