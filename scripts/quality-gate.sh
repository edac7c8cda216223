#!/usr/bin/env bash
# The models' quality gate: raw samples of the Python reference sampler (no safety filter),
# scored against the real map and the moving boxes by `rstp-server gate check`.
#   SS:          StM alone, a seeded subset of D_A (300 starts x 8 samples), with the shipped
#                sampler (x0 anchoring) and the paper's (inpainting only: ss_paper)
#   CS_1, CS_2:  StM + DyM (shared rule, the planner's default weight nu_i = 0.3), all 79 D_C starts x 8,
#                and StM alone on the same starts and noise (cs1_stm, cs2_stm: obstacle weight 0)
# Usage: bash scripts/quality-gate.sh [STM] [DYM] [OUT]
#   STM, DYM: bundles (models/stm, models/dym: default) or checkpoints (out/runs/stm/checkpoints/step_N.pt)
# Writes OUT/{ss,ss_paper,cs1,cs2,cs1_stm,cs2_stm}.json and .svg (default models/quality) and OUT/summary.md.
set -euo pipefail
cd "$(dirname "$0")/.."
stm="${1:-models/stm}"
dym="${2:-models/dym}"
out="${3:-models/quality}"
subset="${SUBSET:-300}"
source scripts/setup-common.sh
ensure_rstp_learn  # rstp_learn in .venv (a venv made before pyproject.toml lacks it)
py=.venv/bin/python
mkdir -p "$out" out/gate
cargo build --release --quiet -p rstp-server
bin=target/release/rstp-server
# Horizon and dt come from a manifest: the bundle's, or the fixture's (same architecture) for checkpoints.
manifest_for() {
  local m="$1"
  if [[ -d "$m" ]]; then ls "$m"/*.manifest.json | head -n 1
  elif [[ "$m" == *.manifest.json ]]; then echo "$m"
  else echo server/tests/fixtures/models/stm_fixture.manifest.json; fi
}
man=$(manifest_for "$stm")
run() {  # name scene starts subset-args... -- sampler-args...
  local name=$1 scene=$2 starts=$3; shift 3
  local prep=() samp=()
  while [[ $# -gt 0 && "$1" != "--" ]]; do prep+=("$1"); shift; done
  shift || true
  samp=("$@")
  "$bin" gate prepare --scene "$scene" --starts "$starts" --seed 0 --model "$man" \
    --out "out/gate/${name}_problem.npz" "${prep[@]}"
  "$py" -m rstp_learn.sample --input "out/gate/${name}_problem.npz" --out "out/gate/${name}_result.npz" \
    --chunk 8 --threads "${THREADS:-1}" --progress "${samp[@]}"
  "$bin" gate check --scene "$scene" --problem "out/gate/${name}_problem.npz" \
    --result "out/gate/${name}_result.npz" --model "$man" --json "$out/$name.json" --svg "$out/$name.svg"
}
run ss scenes/ss.toml data/test_sets/d_a.json --subset "$subset" -- --base "$stm"
run ss_paper scenes/ss.toml data/test_sets/d_a.json --subset "$subset" -- --base "$stm" --anchor 0
run cs1 scenes/cs1.toml data/test_sets/d_c.json -- --base "$stm" --term-model "$dym"
run cs2 scenes/cs2.toml data/test_sets/d_c.json -- --base "$stm" --term-model "$dym"
# The reference: StM alone on the same starts and noise (obstacle weight 0), to show what the DyM term adds.
run cs1_stm scenes/cs1.toml data/test_sets/d_c.json --obstacle-weight 0 -- --base "$stm" --term-model "$dym"
run cs2_stm scenes/cs2.toml data/test_sets/d_c.json --obstacle-weight 0 -- --base "$stm" --term-model "$dym"
{
  echo "# Quality gate: raw samples (no safety filter) of the reference sampler"
  echo
  echo "Models: \`$stm\` + \`$dym\`; written by \`bash scripts/quality-gate.sh\` on $(date -u +%F) (commit $(git rev-parse --short HEAD))."
  echo "A sample passes when it is collision-free (footprint vs map and moving box at each time, poses"
  echo "interpolated every 5 cm) and connected (no step longer than v_max dt (1 + 0.2), so the inpainted"
  echo "start and goal are reached by driving). Sampler \"anchored\": the shipped one (x0 pulled onto start and"
  echo "goal along 32-state ramps, \`--anchor 32\`); \"paper\": inpainting only (\`--anchor 0\`). CS_1 / CS_2:"
  echo "StM + DyM, the paper's shared rule at the planner's default obstacle weight 0.3; \"StM alone\": the"
  echo "same starts and noise with obstacle weight 0, the reference for what the DyM term adds (it keeps the"
  echo "samples off the box barely more often than StM does, and costs map clearance: models/training/README.md,"
  echo "the map-aware DyM of 2026-12-21, 38d5095). Raw samples: no smoothing, no safety filter (the planner adds both, and its guidance,"
  echo "repair and retiming handle the box; its rates are in docs/results.md)."
  echo
  echo "| scene | sampler | starts x samples | collision-free | clear of the map | clear of the box | connected | pass | starts with a passing sample |"
  echo "|---|---|---|---|---|---|---|---|---|"
  for n in ss ss_paper cs1 cs2 cs1_stm cs2_stm; do
    sampler=anchored
    if [ "$n" = ss_paper ]; then sampler=paper; fi
    if [[ "$n" == *_stm ]]; then sampler="anchored, StM alone (nu 0)"; fi
    "$py" - "$out/$n.json" "$sampler" <<'EOF'
import json, sys
s = json.load(open(sys.argv[1]))
p = lambda v: f"{100 * v:.1f} %"
boxes = p(s['boxes_free']) if s['scene'] != 'SS' else "-"
print(f"| {s['scene']} | {sys.argv[2]} | {s['starts']} x {s['samples'] // max(s['starts'], 1)} | {p(s['collision_free'])} | "
      f"{p(s['map_free'])} | {boxes} | {p(s['reaches_goal'])} | {p(s['pass'])} | {p(s['starts_with_a_pass'])} |")
EOF
  done
} > "$out/summary.md"
cat "$out/summary.md"
