#!/usr/bin/env bash
# Trains (or resumes) the learned models on the committed datasets: StM (unconditional, static
# demonstrations) and DyM (conditioned on the moving box: the dynamic demonstrations plus those around
# CS_1's and CS_2's own boxes, configs/dym.json), then the plain
# Diffuser baseline. Runs resume from the newest checkpoint in out/runs/<name>. On a 2-core CPU the
# two energy models train side by side on one thread each; with a GPU they use it.
#   bash scripts/train-models.sh [STEPS]
set -euo pipefail
cd "$(dirname "$0")/.."
steps="${1:-30000}"
source scripts/setup-common.sh
ensure_rstp_learn  # rstp_learn in .venv (a venv made before pyproject.toml lacks it)
py=.venv/bin/python
run() {
  local name=$1
  local resume=()
  # A fresh checkout has no out/runs: start from the checkpoint committed under models/training.
  if ! ls "out/runs/$name/checkpoints/"step_*.pt >/dev/null 2>&1 && ls "models/training/$name/"step_*.pt >/dev/null 2>&1; then
    mkdir -p "out/runs/$name/checkpoints"
    cp "models/training/$name/"step_*.pt "out/runs/$name/checkpoints/"
  fi
  if ls "out/runs/$name/checkpoints/"step_*.pt >/dev/null 2>&1; then resume=(--resume); fi
  "$py" -m rstp_learn.train --config "scripts/rstp_learn/configs/$name.json" --steps "$steps" \
    --threads 1 --checkpoint-every 1000 --no-progress "${resume[@]}"
}
run stm > out/train_stm.log 2>&1 &
run dym > out/train_dym.log 2>&1 &
wait
run diffuser > out/train_diffuser.log 2>&1
