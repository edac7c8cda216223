#!/usr/bin/env bash
# Runs the evaluation of the paper's section IV and writes docs/results.md (ours beside the paper's).
#
#   bash scripts/results.sh            # everything: all 1045 D_A starts, all 79 D_C starts
#   bash scripts/results.sh --quick    # a seeded subset (100 D_A starts, 20 D_C starts): minutes on 2 cores
#   bash scripts/results.sh --report-only   # rewrite docs/results.md from the last run's out/results/
#   bash scripts/results.sh --learned-only  # rerun Tables III, IV and the figures (after retraining DyM),
#                                           # keeping the last run's Table II; refused if StM changed
#
# Needs: a Rust toolchain, .venv with `ompl` for the OMPL rows (scripts/install-deps.sh), trained model
# bundles models/stm + models/dym for the RSTP rows (and models/diffuser for the Diffuser row); rows
# whose planner is not available are listed as missing with the reason.
# Per-run outputs (JSON summaries, per-start CSVs, Markdown) go to out/results/; figures to docs/figures/.
set -euo pipefail
cd "$(dirname "$0")/.."

QUICK=0
SEED=0
REPORT_ONLY=0
LEARNED_ONLY=0
for a in "$@"; do
  case "$a" in
    --quick) QUICK=1 ;;
    --report-only) REPORT_ONLY=1 ;;
    --learned-only) LEARNED_ONLY=1 ;;
    --seed=*) SEED="${a#--seed=}" ;;
    *) echo "usage: $0 [--quick] [--seed=N] [--report-only | --learned-only]" >&2; exit 2 ;;
  esac
done
# The static model's files: Table II's RSTP rows on SS use StM alone, so Tables III / IV may be rerun
# with another DyM and still sit beside them, but not with another StM.
stm_sha() { cat models/stm/* 2>/dev/null | sha256sum | cut -c1-16; }
models_note() {
  if [ ! -f models/stm/stm.manifest.json ]; then echo "no learned models"; return; fi
  .venv/bin/python - <<'PY' 2>/dev/null || echo "models/stm, models/dym"
import json
out = []
for n in ("stm", "dym"):
    m = json.load(open(f"models/{n}/{n}.manifest.json"))
    steps = (m.get("training") or {}).get("steps", "?")
    out.append(f"models/{n} ({m.get('name', n)}, {steps} training steps)")
print(", ".join(out))
PY
}
if [ "$LEARNED_ONLY" = 1 ]; then
  if [ "$REPORT_ONLY" = 1 ]; then echo "--learned-only and --report-only exclude each other" >&2; exit 2; fi
  # The earlier run's settings (its mode, planners, commit), so that the rerun matches Table II.
  if [ ! -f out/results/run.env ]; then echo "--learned-only: no earlier run in out/results (run.env)" >&2; exit 1; fi
  # shellcheck disable=SC1091
  . out/results/run.env
  if [ "${STM_SHA:-}" != "$(stm_sha)" ]; then
    echo "--learned-only: models/stm differs from the one Table II was run with; rerun everything" >&2; exit 1
  fi
fi
if [ "$QUICK" = 1 ]; then
  DA_LIMIT=(--limit 100); DC_LIMIT=(--limit 20); MODE="quick (seeded subset: 100 of 1045 D_A starts, 20 of 79 D_C and of 79 D_C3 starts, seed $SEED)"
else
  DA_LIMIT=(); DC_LIMIT=(); MODE="full (all 1045 D_A starts, all 79 D_C starts, all 79 D_C3 starts)"
fi
OMPL_BUDGET=${OMPL_BUDGET:-1.0}
OUT=out/results
FIG=docs/figures
mkdir -p "$OUT" "$FIG"
# The plain Diffuser's bundle, for its Table II rows and the trajectories figure (none: both left out).
DIFFUSER=""
for f in models/diffuser/diffuser.manifest.json models/diffuser.manifest.json; do
  if [ -f "$f" ]; then DIFFUSER="$f"; break; fi
done
# The run uses a copy of the binary, so that rebuilding target/ while it runs (hours in full mode)
# cannot change the planner half-way through; the commit recorded is the one it was built from.
build_bin() {
  cargo build --release -p rstp-server
  BIN=$OUT/rstp-server
  cp target/release/rstp-server "$BIN"
  export RUST_LOG=${RUST_LOG:-warn}
}
if [ "$LEARNED_ONLY" = 1 ]; then
  build_bin
  LEARNED_TIME=$(date -u +%Y-%m-%dT%H:%M:%SZ)
  LEARNED_COMMIT=$(git rev-parse --short HEAD)
  SECONDS=0
fi
if [ "$REPORT_ONLY" = 1 ]; then
  # shellcheck disable=SC1091
  . "$OUT/run.env"
elif [ "$LEARNED_ONLY" = 0 ]; then
rm -f "$OUT"/*.json "$OUT"/*.csv "$OUT"/*.md

build_bin
COMMIT=$(git rev-parse --short HEAD)
DIRTY=$(git status --porcelain --untracked-files=no | wc -l)
START_TIME=$(date -u +%Y-%m-%dT%H:%M:%SZ)
SECONDS=0

HAVE_MODELS=0
if [ -f models/stm/stm.manifest.json ] || [ -f models/stm.manifest.json ]; then HAVE_MODELS=1; fi
HAVE_OMPL=0
if .venv/bin/python -c "import os, ompl.base; os._exit(0)" 2>/dev/null; then HAVE_OMPL=1; fi

MISSING=()
PLANNERS=(hybrid-astar astar mppi)
if [ "$HAVE_OMPL" = 1 ]; then PLANNERS+=(rrtstar bitstar); else MISSING+=("rrtstar, bitstar: .venv has no ompl (bash scripts/install-deps.sh)"); fi
if [ "$HAVE_MODELS" = 1 ]; then PLANNERS+=(rstp rstp-nsf); else MISSING+=("rstp, rstp-nsf: no model bundles in models/"); fi
if [ -n "$DIFFUSER" ]; then PLANNERS+=(diffuser); else MISSING+=("diffuser: no plain Diffuser bundle (models/diffuser/diffuser.manifest.json)"); fi

run_eval() { # tracker planner
  local tr=$1 p=$2 extra=()
  if [ "$p" = diffuser ]; then extra=(--diffuser "$DIFFUSER"); fi
  if [ "$p" != hybrid-astar ]; then extra+=(--baseline "$OUT/${tr}_hybrid-astar.json"); fi
  local t0=$SECONDS
  echo "== eval $p ($tr)" >&2
  "$BIN" eval --scene scenes/ss.toml --starts data/test_sets/d_a.json --planner "$p" "${DA_LIMIT[@]}" --seed "$SEED" \
    --tracker "$tr" --ompl-budget "$OMPL_BUDGET" --json "$OUT/${tr}_$p.json" --csv "$OUT/${tr}_$p.csv" --md "$OUT/${tr}_$p.md" \
    "${extra[@]}" > /dev/null
  echo "   $p ($tr): $((SECONDS - t0)) s" >&2
}

# Table II with the MPC tracker (the paper's), then with pure pursuit (the car's) for the planners
# that take no fixed time budget.
for p in "${PLANNERS[@]}"; do run_eval mpc "$p"; done
PP_PLANNERS=()
for p in "${PLANNERS[@]}"; do case "$p" in rrtstar|bitstar) ;; *) PP_PLANNERS+=("$p") ;; esac; done
for p in "${PP_PLANNERS[@]}"; do run_eval pure-pursuit "$p"; done
mpc_files=(); for p in "${PLANNERS[@]}"; do mpc_files+=("$OUT/mpc_$p.json"); done
pp_files=(); for p in "${PP_PLANNERS[@]}"; do pp_files+=("$OUT/pure-pursuit_$p.json"); done
"$BIN" tables table2 "${mpc_files[@]}" --md "$OUT/table2_mpc.md" > /dev/null
"$BIN" tables table2 "${pp_files[@]}" --md "$OUT/table2_pp.md" > /dev/null
fi

if [ "$REPORT_ONLY" = 0 ]; then
# Table III and IV (learned models), Table IV also with Hybrid A* for reference; figures.
if [ "$HAVE_MODELS" = 1 ]; then
  echo "== table3" >&2
  "$BIN" tables table3 "${DC_LIMIT[@]}" --seed "$SEED" --md "$OUT/table3.md" --json "$OUT/table3.json" > /dev/null
  "$BIN" tables table3 "${DC_LIMIT[@]}" --seed "$SEED" --rule sum --base-weight 5 --md "$OUT/table3_sum5.md" --json "$OUT/table3_sum5.json" > /dev/null
  echo "== table4" >&2
  "$BIN" tables table4 --planner rstp --seed "$SEED" --md "$OUT/table4_rstp.md" --json "$OUT/table4_rstp.json" > /dev/null
fi
# CS_3 (ours, docs/scenes.md): three moving boxes at once, none of which DyM saw, one composed term each;
# RSTP with the default weights, RSTP with nu 0 (StM alone; the filter still sees the boxes), Hybrid A*.
cs3_eval() { # name planner [extra args]
  local name=$1 p=$2; shift 2
  local t0=$SECONDS
  echo "== cs3 $name" >&2
  "$BIN" eval --scene scenes/cs3.toml --starts data/test_sets/d_c3.json --planner "$p" "${DC_LIMIT[@]}" --seed "$SEED" \
    --tracker pure-pursuit --json "$OUT/cs3_$name.json" --csv "$OUT/cs3_$name.csv" --md "$OUT/cs3_$name.md" "$@" > /dev/null
  echo "   cs3 $name: $((SECONDS - t0)) s" >&2
}
if [ "$HAVE_MODELS" = 1 ]; then
  cs3_eval rstp rstp
  cs3_eval rstp-nu0 rstp --weights 1,0
fi
cs3_eval hybrid-astar hybrid-astar
"$BIN" tables table4 --planner hybrid-astar --seed "$SEED" --md "$OUT/table4_hybrid-astar.md" --json "$OUT/table4_hybrid-astar.json" > /dev/null
echo "== figures" >&2
fig_planners=$(IFS=,; echo "${PLANNERS[*]}")
csvs=(); for p in "${PLANNERS[@]}"; do csvs+=(--csv "$OUT/mpc_$p.csv"); done
fig_extra=(); if [ -n "$DIFFUSER" ]; then fig_extra=(--diffuser "$DIFFUSER"); fi
"$BIN" tables figures --out "$FIG" --planners "$fig_planners" --ompl-budget "$OMPL_BUDGET" "${csvs[@]}" "${fig_extra[@]}" > "$OUT/figures.txt"
if [ "$LEARNED_ONLY" = 1 ]; then
  { echo "LEARNED_TIME=$LEARNED_TIME"; echo "LEARNED_COMMIT=$LEARNED_COMMIT"; echo "LEARNED_ELAPSED=$SECONDS"
    echo "MODELS_NOTE=$(printf '%q' "$(models_note)")"; } >> "$OUT/run.env"
else
ELAPSED=$SECONDS
{
  echo "QUICK=$QUICK"; echo "SEED=$SEED"; echo "MODE='$MODE'"; echo "START_TIME=$START_TIME"; echo "ELAPSED=$ELAPSED"; echo "OMPL_BUDGET=$OMPL_BUDGET"
  echo "HAVE_MODELS=$HAVE_MODELS"; echo "PLANNERS=(${PLANNERS[*]})"; echo "PP_PLANNERS=(${PP_PLANNERS[*]})"
  printf 'MISSING=('; for m in "${MISSING[@]}"; do printf '%q ' "$m"; done; echo ')'
  echo "COMMIT=$COMMIT"; echo "DIRTY=$DIRTY"; echo "STM_SHA=$(stm_sha)"; echo "MODELS_NOTE=$(printf '%q' "$(models_note)")"
} > "$OUT/run.env"
fi
fi
# shellcheck disable=SC1091
. "$OUT/run.env"

# ---- docs/results.md ----
CPU=$(lscpu | sed -n 's/^Model name: *//p' | head -1)
CORES=$(nproc)
MEM=$(free -g | awk '/^Mem:/{print $2" GiB"}')
# The models the run used (recorded in run.env when it ran; a run.env without it: the models now).
MODELS_NOTE=${MODELS_NOTE:-$(models_note)}
{
cat <<EOF
# Results: the paper's section IV on this implementation

Generated by \`bash scripts/results.sh$( [ "$QUICK" = 1 ] && echo " --quick" )\` on $START_TIME (commit $COMMIT$( [ "$DIRTY" != 0 ] && echo ", working tree with $DIRTY modified tracked files" )), in $ELAPSED s.

- **Mode:** $MODE.
- **Earlier runs:** \`docs/results-history.md\` keeps the earlier reruns (by date and commit) and what each step
  of the pipeline bought, measured back to back.$( [ -n "${LEARNED_TIME:-}" ] && echo "
- **Tables III and IV and the figures** were rerun on $LEARNED_TIME (commit $LEARNED_COMMIT, \`--learned-only\`, $LEARNED_ELAPSED s)
  with the models below; Table II is from the run above (its RSTP rows plan on SS with StM alone, the same StM)." )
- **Machine:** $CPU, $CORES cores (\`nproc\`), $MEM RAM, no GPU. Computation times depend on the
  machine's load (its speed drifts from day to day): compare them within one run.
- **Models:** $MODELS_NOTE. They were trained on this CPU-only machine, far shorter than the paper's
  (\`models/README.md\`, \`models/training/README.md\`); the share of their raw samples that pass
  the quality gate is in \`models/quality/summary.md\`.
- **RSTP pipeline (defaults; ours beyond the paper, each switchable in \`rstp-server eval\`):** x0
  anchoring (\`--anchor 0\`: off) and clearance guidance (\`--guidance off\`) in the 8-step DDIM sampler;
  per candidate 8 smoothing passes (\`--smoothing off\`), the clearance repair (\`--repair off\`), goal settling
  (\`--settle off\`) and a kinematic fit that joins the batch beside it (\`--fit off\`); the paper's safety
  filter (length, acceleration, steering, clearance cost; yaw-rate check with r_max at the
  demonstrations' top speed; N_retry 5 batches, \`--batches\`) plus a tracking check (the chosen
  candidate is driven by the car's pure pursuit in the simulated car and vetoed within 0.02 m of an
  obstacle or off the goal); in a batch with no acceptable candidate, retimings of the candidates that
  meet a moving box (\`--retime off\`) and Hybrid A* start and bend splices (\`--splice off\`, \`--bend off\`);
  where a moving box reaches the car standing at the start, an escape (\`--escape off\`): a searched
  drive to a refuge no box comes near, then the plan from there, all through the tracking check;
  where none does, a wait (\`--wait off\`): the car stands at the start and plans 1.5, 3 or 6 s later.
  Composition: the paper's shared rule, nu_i = 0.3. RSTP-NSF takes the first candidate, no filter.
- **Scene:** SS (\`scenes/ss.toml\`) for Table II, CS_1 / CS_2 for Tables III and IV; starts from
  \`data/test_sets/\` (D_A, D_C).

How the metrics are measured (\`server/src/eval/mod.rs\`): F.Rate = planning failures / N (no plan, a
"stop", or a planned trajectory whose footprint touches the map or a moving box); C.Rate = (failures +
tracked plans that collide) / N; computation time over every start (failures included; for RSTP the
retries of the safety filter included; for MPPI the A* warm start included, WS column = its mean; for
OMPL its own solve time inside the Python process, the anytime planners use the whole budget of
${OMPL_BUDGET} s); tracking error = per tracked plan the mean cross-track distance of the executed states
to the plan, statistics over the plans; M.RP = (BLM − X) / BLM on the means. Tracker "mpc" is the
paper's MPC (eq. (mpc), gamma = 0, reference tracking at 0.8 m/s on the exact kinematic model);
"pure pursuit" is the car's tracker in the simulated car (50 Hz, actuator limits, no noise here).

## Table II — SS, D_A, MPC tracker (ours)

EOF
cat "$OUT/table2_mpc.md"
cat <<'EOF'

## Table II — the paper's numbers

| Method | F.Rate | C.Rate | C.T max (s) | C.T min | C.T mean | C.T M.RP | C.T var | WS | T.E max | T.E min | T.E mean | T.E M.RP | T.E var |
|---|---|---|---|---|---|---|---|---|---|---|---|---|---|
| FMT* | 0.77% | 74.07% | 2.766 | 0.615 | 1.450 | 92.27% | 0.124 | / | 10.194 | 0.284 | 5.188 | -92.23% | 4.237 |
| A* | 0.86% | 67.37% | 5.337 | 0.138 | 2.032 | 89.16% | 0.924 | / | 53.129 | 1.085 | 3.903 | -44.62% | 8.772 |
| RRT* | 1.53% | 59.43% | 13.950 | 0.160 | 3.177 | 83.05% | 3.029 | / | 23.561 | 0.951 | 4.290 | -58.96% | 12.235 |
| Kino RRT | 14.64% | 58.18% | 39.362 | 0.019 | 4.267 | 77.24% | 31.601 | / | 39.686 | 0.476 | 3.232 | -19.77% | 16.876 |
| Hybrid A* (BLM) | 24.88% | 27.75% | 248.964 | 0.004 | 18.747 | - | ↑ | / | 6.929 | 0.459 | 2.699 | - | 0.882 |
| RITP | 0.76% | 7.87% | 0.351 | 0.008 | 0.059 | 99.69% | 0.002 | 18.7 | 6.413 | 0.254 | 0.792 | 70.67% | 0.377 |
| OBCA | 10.41% | 13.20% | 1.395 | 0.378 | 0.508 | 97.29% | 0.005 | 18.7 | 5.877 | 0.178 | 0.560 | 79.27% | 0.111 |
| MPPI | 3.16% | 82.97% | 0.109 | 0.010 | 0.023 | 99.88% | 3.25e-4 | 2.0 | 49.655 | 0.871 | 5.935 | -119.91% | 55.584 |
| Diffuser | 9.13% | 17.51% | 0.259 | 0.043 | 0.044 | 99.77% | 4.98e-5 | / | 46.193 | 0.309 | 1.380 | 48.89% | 7.912 |
| RSTP-NSF | 4.50% | 11.87% | 0.515 | 0.144 | 0.195 | 98.96% | 1.65e-4 | / | 37.933 | 0.284 | 1.495 | 44.62% | 4.299 |
| RSTP | 0.57% | 8.80% | 0.522 | 0.137 | 0.210 | 98.88% | 3.16e-4 | / | 12.909 | 0.321 | 1.424 | 47.23% | 1.647 |

(The paper's OMPL-free rows FMT*, Kino RRT, RITP, OBCA are not rebuilt here; OMPL's Reeds–Shepp RRT* and
BIT* are added instead. The paper's MPPI C.T excludes its 2.0 s warm start; ours includes it.)

**Reading Table II.** (1) Our Hybrid A* (BLM) is not the paper's: it plans in milliseconds to tens of
milliseconds (the holonomic heuristic is computed once per scene goal, Reeds–Shepp analytic expansions, no
time limit) and rarely fails, where the paper's took 18.7 s on average and failed 24.88% of the time. Every
M.RP here is measured against this fast BLM, so computation-time M.RP is negative for almost every planner
and cannot be compared with the paper's column. (2) Our tracking error is the mean cross-track distance (m)
of the tracked run to the plan; the paper does not define its M.TE precisely and its values (2.7 m mean for
BLM) imply another measure, so compare tracking errors within our table only. (3) MPPI fails mostly by
stalling at the lab map's tight corners (minimum turning radius 0.76 m; its unimodal sampling does not find
the reverse manoeuvres), which we count as planning failures; the paper reports 3.16% F.Rate but 82.97%
C.Rate, i.e. it counted such runs as collisions rather than failures. (4) The learned rows come from CPU-trained models far
shorter than the paper's (see Models above).

## Table II — SS, D_A, pure-pursuit tracker (ours)

EOF
cat "$OUT/table2_pp.md"
if [ "${#MISSING[@]}" -gt 0 ]; then
  echo
  echo "Rows not run:"
  echo
  for m in "${MISSING[@]}"; do echo "- $m"; done
fi
echo
echo "Failure reasons and tracking outcomes per planner (MPC tracker):"
echo
for p in "${PLANNERS[@]}"; do
  echo "<details><summary>$p</summary>"
  echo
  sed -n '/^Tracked plans/,$p' "$OUT/mpc_$p.md"
  echo
  echo "</details>"
done
echo
echo "## Table III — composition weight sweep on D_C"
echo
if [ -f "$OUT/table3.md" ]; then
  echo "Rule \`shared\` (the paper's eq. (compose); the unconditional weight is 1, the eq. has no other):"
  echo
  cat "$OUT/table3.md"
  echo
  echo "Rule \`sum\` with unconditional weight 5 (\`nu_base eps_u + nu eps_c\`, one reading of the paper's footnote):"
  echo
  cat "$OUT/table3_sum5.md"
  echo
  echo "The paper's first static-base weights are 0.3 (CS_1) and 0.2 (CS_2), not 0.8."
else
  echo "Not run: no model bundles."
fi
echo
echo "## Table IV — clearance along pure-pursuit runs (localization noise 0.01 m / 0.01 rad), three starts per scene"
echo
echo "Clearance = footprint-to-obstacle distance (static map and moving box at each 50 Hz tick), capped at 2 m; danger = share of ticks within 0.08 m. One plan per start, no replanning while driving; start headings 0 (the paper prints none). The paper's numbers are from the real car."
echo
if [ -f "$OUT/table4_rstp.md" ]; then echo "RSTP:"; echo; cat "$OUT/table4_rstp.md"; echo; fi
echo "Hybrid A* (does not see the moving box; for reference):"
echo
cat "$OUT/table4_hybrid-astar.md"
echo
echo "## CS_3 — three moving boxes at once (ours), D_C3, pure-pursuit tracker"
echo
echo "\`scenes/cs3.toml\` (\`docs/scenes.md\`): three boxes on the car's route, none of which DyM saw (it was trained with one box per demonstration); RSTP composes one DyM term per box. D_C3 (\`data/test_sets/d_c3.json\`): 79 starts of D_A by the D_C rule. Hybrid A* does not see the boxes."
echo
if [ -f "$OUT/cs3_hybrid-astar.json" ]; then
  .venv/bin/python - "$OUT" <<'PY'
import json, os, sys
out = sys.argv[1]
rows = [("rstp", "RSTP, one DyM term per box at nu 0.3 (default)"), ("rstp-nu0", "RSTP with nu 0 (StM alone; filter, retiming and splices see the boxes)"), ("hybrid-astar", "Hybrid A* (static map only)")]
print("| Method | N | F.Rate | C.Rate | C.T mean (s) | C.T max (s) | tracked plans at the goal | plans that are start splices | plans that begin with an escape | plans that begin with a wait |")
print("|---|---|---|---|---|---|---|---|---|---|")
for name, label in rows:
    f = os.path.join(out, f"cs3_{name}.json")
    if not os.path.exists(f):
        continue
    d = json.load(open(f))
    ct = d["ct_s"]
    print(f"| {label} | {d['n']} | {100 * d['f_rate']:.2f}% | {100 * d['c_rate']:.2f}% | {ct['mean']:.3f} | {ct['max']:.3f} | "
          f"{d['reached_goal']} of {d['tracked']} | {d.get('plans_from_splices', 0)} | {d.get('plans_from_escapes', 0)} | {d.get('plans_from_waits', 0)} |")
PY
else
  echo "Not run."
fi
echo
# The scene families' tables (scripts/family-results.sh writes them; they are runs of their own).
if [ -f docs/results-families.md ]; then
  cat docs/results-families.md
  echo
fi
# The closed-loop demos on a family's scenes (scripts/family-demo.sh; written by hand from its tables).
if [ -f docs/results-family-demos.md ]; then
  cat docs/results-family-demos.md
  echo
fi
echo "## Figures"
echo
for f in "$FIG"/*.svg; do echo "- [$(basename "$f")](figures/$(basename "$f"))"; done
echo
echo '```'
cat "$OUT/figures.txt"
echo '```'
} > docs/results.md
echo "wrote docs/results.md ($ELAPSED s)"
