#!/usr/bin/env bash
# The main job on a fresh machine: the demo on the lab map, on an embedded MQTT broker.
# The demo needs one thing beyond Rust: the ONNX Runtime library. When it is not there yet (and
# ORT_DYLIB_PATH does not name one), this installs the pinned onnxruntime wheel into .venv (with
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
pin=$(grep -E '^onnxruntime==' scripts/requirements-learn.txt)
if [ -z "${ORT_DYLIB_PATH:-}" ] \
  && ! ls .venv/lib/python3*/site-packages/onnxruntime/capi/"libonnxruntime.so.${pin#onnxruntime==}" >/dev/null 2>&1; then
  echo "demo: installing the ONNX Runtime library ($pin wheel) into .venv"
  source scripts/venv.sh
  ensure_venv
  .venv/bin/pip install --quiet --disable-pip-version-check --no-cache-dir "$pin"
fi
exec cargo run --release -p rstp-server -- demo "${args[@]}"
