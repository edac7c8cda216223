# Sourced by scripts/install-deps.sh and scripts/demo.sh (from the repository root).

# apt_install PKG...: installs Debian packages with apt-get, through sudo when not root.
apt_install() {
  local sudo=""
  if [ "$(id -u)" -ne 0 ]; then
    sudo="sudo"
  fi
  $sudo apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq "$@"
}

# ensure_venv: makes the Python virtual environment .venv when it is missing. Debian's python3 has
# no venv module (no ensurepip) until python3-venv is installed: then this installs it and tries
# again.
ensure_venv() {
  if [ -x .venv/bin/python ]; then
    return 0
  fi
  if python3 -m venv .venv; then
    return 0
  fi
  rm -rf .venv
  echo "venv: python3 cannot make a virtual environment; installing python3-venv (apt-get)"
  apt_install python3-venv
  python3 -m venv .venv
}

# ensure_rstp_learn: installs the learning package rstp_learn (pyproject.toml) into .venv as an
# editable install of this tree (a .pth file naming scripts/), unless .venv already imports it from
# here. Built with .venv's own setuptools (no build isolation) and without dependencies: it
# downloads nothing, so it needs the packages of scripts/requirements-learn.txt first (torch brings
# setuptools >= 77). A second run only checks (python -I: PYTHONPATH does not count).
ensure_rstp_learn() {
  if .venv/bin/python -I -c '
import importlib.util, os, sys
spec = importlib.util.find_spec("rstp_learn")
here = os.path.realpath("scripts/rstp_learn/__init__.py")
sys.exit(0 if spec and spec.origin and os.path.realpath(spec.origin) == here else 1)' 2>/dev/null; then
    return 0
  fi
  .venv/bin/pip install --quiet --disable-pip-version-check --no-deps --no-build-isolation -e . || {
    echo "ensure_rstp_learn: pip could not install rstp_learn (pyproject.toml) with .venv's setuptools," \
      "which must be >= 70.1 (scripts/requirements-learn.txt's torch brings one)" >&2
    return 1
  }
}
