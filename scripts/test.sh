#!/usr/bin/env bash
# The test command: installs missing prerequisites, then runs every test of the workspace.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/install-deps.sh
export PATH="$PWD/.venv/bin:$PATH"
cargo test --workspace --locked "$@"
# The Python side: model, energy gradient, export, sampler, training smoke tests.
.venv/bin/python -m pytest -q scripts/rstp_learn/tests
