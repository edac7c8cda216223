#!/usr/bin/env bash
# Closed-loop runs of the demo (embedded broker, planning service, simulated car) on the scenes of a
# scene family with at most N boxes, each from the scene's own start, and one Markdown table of how
# each run ended: reached the goal or not, time to the goal, collisions, least clearance, the car's
# failsafe stops (those for a plan older than the car's 500 ms deadline, i.e. slow planning, apart)
# and the stop answers of the server.
#
#   bash scripts/family-demo.sh [--family dev] [--max-boxes 2] [--timeout 90] [--label NAME] [-- DEMO ARGS...]
#
# DEMO ARGS go to every `rstp-server demo` (e.g. `-- --route off`). The runs take the machine's
# time as the car does: run them on an otherwise idle machine. Outputs: out/families/demo_<family>_<label>.jsonl
# (one demo summary per scene) and .md (the table, also printed).
set -euo pipefail
cd "$(dirname "$0")/.."

FAMILY=dev
MAX_BOXES=2
TIMEOUT=90
LABEL=default
EXTRA=()
while [ $# -gt 0 ]; do
  case "$1" in
    --family) FAMILY=${2:?}; shift ;;
    --max-boxes) MAX_BOXES=${2:?}; shift ;;
    --timeout) TIMEOUT=${2:?}; shift ;;
    --label) LABEL=${2:?}; shift ;;
    --) shift; EXTRA=("$@"); break ;;
    *) echo "usage: $0 [--family dev|heldout] [--max-boxes N] [--timeout S] [--label NAME] [-- DEMO ARGS...]" >&2; exit 2 ;;
  esac
  shift
done
OUT=out/families
mkdir -p "$OUT/demo_svg"
cargo build --release -p rstp-server
BIN=target/release/rstp-server
export RUST_LOG=${RUST_LOG:-warn}
JSONL="$OUT/demo_${FAMILY}_${LABEL}.jsonl"
: > "$JSONL"
for scene in scenes/random/"$FAMILY"/*.toml; do
  boxes=$(grep -c '^\[\[obstacles\]\]' "$scene" || true)
  if [ "$boxes" -gt "$MAX_BOXES" ]; then continue; fi
  name=$(basename "$scene" .toml)
  # The demo's exit code says how the run ended (its summary says it too): not an error here.
  summary=$("$BIN" demo --scene "$scene" --json --timeout "$TIMEOUT" --svg "$OUT/demo_svg/${name}_${LABEL}.svg" "${EXTRA[@]}" 2> "$OUT/demo_svg/${name}_${LABEL}.log" || true)
  if [ -z "$summary" ]; then
    echo "{\"scene\": \"$name\", \"error\": \"no summary (see $OUT/demo_svg/${name}_${LABEL}.log)\"}" >> "$JSONL"
  else
    echo "$summary" | python3 -c "import json,sys; s=json.load(sys.stdin); s['boxes']=$boxes; print(json.dumps(s))" >> "$JSONL"
  fi
  echo "== $name ($boxes boxes): $(tail -1 "$JSONL" | cut -c1-160)" >&2
done

python3 - "$JSONL" "$FAMILY" "$MAX_BOXES" "$LABEL" "${EXTRA[*]:-}" "$(git rev-parse --short HEAD)" > "$OUT/demo_${FAMILY}_${LABEL}.md" <<'PY'
import json, sys
path, family, max_boxes, label, extra, commit = sys.argv[1:7]
runs = [json.loads(l) for l in open(path) if l.strip()]
print(f"Closed-loop demos on `scenes/random/{family}`, scenes with at most {max_boxes} boxes, from each scene's start "
      f"(`bash scripts/family-demo.sh --family {family} --max-boxes {max_boxes} --label {label}{' -- ' + extra if extra else ''}`, commit {commit}).\n")
print("| scene | boxes | ended | time (s) | collisions | least clearance | failsafe stops | of them for a late plan | stop answers | planning p50 / p99 (ms) |")
print("|---|---|---|---|---|---|---|---|---|---|")
reached = late_runs = collided = 0
for s in runs:
    if "error" in s:
        print(f"| {s['scene']} | | {s['error']} | | | | | | | |")
        continue
    late = sum("older than" in r for r in s.get("stop_reasons", []))
    reached += s["reached_goal"]
    late_runs += late > 0
    collided += s["collisions"] > 0
    pm = s.get("planning_ms") or {}
    ended = "goal" if s["reached_goal"] else s.get("ended", "?")
    print(f"| {s['scene']} | {s['boxes']} | {ended} | {s['duration_s']:.1f} | {s['collisions']} | {s['min_clearance_m']:.3f} m | "
          f"{s['stops']} | {late} | {s['plans_stop']} | {pm.get('median', float('nan')):.0f} / {pm.get('p99', float('nan')):.0f} |")
print(f"\n{reached} of {len(runs)} runs reached the goal; {collided} collided; {late_runs} had a failsafe stop for a late plan.")
PY
cat "$OUT/demo_${FAMILY}_${LABEL}.md"
