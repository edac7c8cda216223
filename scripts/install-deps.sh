#!/usr/bin/env bash
# Installs everything the demo and the tests need on a fresh machine (idempotent):
#   * the Python virtual environment in .venv (scripts/setup-common.sh: with apt-get's python3-venv where
#     Debian's python3 cannot make one) with CasADi (the MPC cross-check against IPOPT) and
#     PyTorch / ONNX / onnxruntime (scripts/rstp_learn: training, export, reference sampler, tests),
#     then the package rstp_learn itself (pyproject.toml: an editable install of scripts/rstp_learn);
#   * mosquitto (Debian package: the broker of the MQTT integration tests, mosquitto_passwd for the
#     ACL test and docs/mosquitto), installed with apt-get when missing (sudo when not root);
#   * the openssl command (Debian package openssl: the TLS test makes its CA and certificates with it);
#   * paho-mqtt and jsonschema (scripts/requirements-vehicle.txt: the third-party vehicle test, tests/python).
#   * Eclipse Cyclone DDS (scripts/requirements-ros2.txt: the F1TENTH stack's DDS peer of tests/ros2.rs).
#   * mcap, foxglove-schemas-protobuf and websockets (scripts/requirements-foxglove.txt: the recording
#     and live-view test, tests/python/test_foxglove.py).
# The ONNX Runtime library that the server loads is the onnxruntime wheel's (pinned in
# scripts/requirements-learn.txt); scripts/demo.sh installs that wheel alone when the demo runs first.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/setup-common.sh
ensure_venv
# --no-cache-dir: PyTorch's CUDA wheels are about 3 GB; pip's HTTP cache would hold a second copy
# (and a third while it writes it), which once filled a CI machine's disk.
for req in scripts/mpc_reference/requirements.txt scripts/requirements-learn.txt scripts/requirements-eval.txt scripts/requirements-vehicle.txt scripts/requirements-ros2.txt scripts/requirements-foxglove.txt; do
  if [ -f "$req" ]; then
    .venv/bin/pip install --quiet --disable-pip-version-check --no-cache-dir -r "$req"
  fi
done
# rstp_learn itself (pyproject.toml), editable: `python -m rstp_learn.train` etc. without PYTHONPATH.
ensure_rstp_learn
if ! command -v mosquitto >/dev/null 2>&1 && [ ! -x /usr/sbin/mosquitto ]; then
  echo "install-deps: installing mosquitto (apt-get)"
  apt_install mosquitto
fi
if ! command -v openssl >/dev/null 2>&1; then
  echo "install-deps: installing openssl (apt-get)"
  apt_install openssl
fi
echo "install-deps: ok"
