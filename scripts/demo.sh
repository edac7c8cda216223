#!/usr/bin/env bash
# The main job on a fresh machine: the demo on the lab map, on an embedded MQTT broker.
# The demo needs one thing beyond Rust: the ONNX Runtime library. Unless ORT_DYLIB_PATH names one,
# this makes sure .venv has it: it installs the pinned onnxruntime wheel into .venv (with
# numpy, protobuf and flatbuffers: a 180 MB venv, about a minute; scripts/install-deps.sh later adds
# the rest of the Python side to the same venv), then builds and runs `rstp-server demo` with the
# arguments given (default: the paper's static scene).
#   bash scripts/demo.sh [--scene scenes/cs1.toml] [--seed 0] [--json] ...
set -euo pipefail
cd "$(dirname "$0")/.."
args=("$@")
if [ ${#args[@]} -eq 0 ]; then
  args=(--scene scenes/ss.toml)
fi
if [ -z "${ORT_DYLIB_PATH:-}" ]; then
  # pip leaves an installed wheel as it is (no download), so only a fresh machine pays for this.
  # Set-up messages go to stderr: stdout is the demo's (its --json object).
  {
    echo "demo: the ONNX Runtime library (the pinned onnxruntime wheel in .venv)"
    source scripts/setup-common.sh
    ensure_venv
    .venv/bin/pip install --quiet --disable-pip-version-check --no-cache-dir \
      "$(grep -E '^onnxruntime==' scripts/requirements-learn.txt)"
  } >&2
fi
exec cargo run --release -p rstp-server -- demo "${args[@]}"
