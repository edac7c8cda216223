#!/usr/bin/env bash
# Installs everything the demo and the tests need on a fresh machine (idempotent):
#   * the Python virtual environment in .venv with CasADi (the MPC cross-check against IPOPT) and
#     PyTorch / ONNX / onnxruntime (scripts/rstp_learn: training, export, reference sampler, tests);
# Later parts add the ONNX Runtime library and mosquitto here.
set -euo pipefail
cd "$(dirname "$0")/.."
if [ ! -x .venv/bin/python ]; then
  python3 -m venv .venv
fi
for req in scripts/mpc_reference/requirements.txt scripts/requirements-learn.txt scripts/requirements-eval.txt; do
  if [ -f "$req" ]; then
    .venv/bin/pip install --quiet --disable-pip-version-check -r "$req"
  fi
done
echo "install-deps: ok"
