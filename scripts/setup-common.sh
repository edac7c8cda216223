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
