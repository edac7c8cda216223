#!/usr/bin/env bash
# The test command: installs missing prerequisites, then runs every test of the workspace.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/install-deps.sh
export PATH="$PWD/.venv/bin:$PATH"
cargo test --workspace --locked "$@"
# The Python side: model, energy gradient, export, sampler, training smoke tests.
.venv/bin/python -m pytest -q scripts/rstp_learn/tests
# A vehicle written from docs/protocol.md and docs/schema/ alone (paho-mqtt) against `rstp-server
# serve` on mosquitto: SS and CS_1 to their goals, a stop and a refusal.
.venv/bin/python -m pytest -q tests/python
