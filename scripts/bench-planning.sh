#!/usr/bin/env bash
# One planning call (8 candidates, 8 DDIM steps), Rust server vs the Python reference sampler, in one
# go on the same machine and the same checked-in weights:
#   Rust:   criterion `server/benches/plan.rs` (safety filter included; 1 and 2 sessions per model)
#   Python: rstp_learn.bench --sampler (eager PyTorch on the checkpoints the bundles came from, and
#           onnxruntime on the bundles; sampling only, no filter), one thread.
# Prints a table; run it on an otherwise idle machine.
#   bash scripts/bench-planning.sh
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/setup-common.sh
ensure_rstp_learn  # rstp_learn in .venv (a venv made before pyproject.toml lacks it)
py=.venv/bin/python
ck() {  # the checkpoint a bundle was exported from
  "$py" -c "import json,sys; m=json.load(open('models/$1/$1.manifest.json')); print(f\"models/training/$1/step_{m['training']['steps']:07d}.pt\")"
}
log=$(mktemp)
cargo bench -p rstp-server --bench plan -- --noplot 2>&1 | tee "$log" | grep -E "time:|sessions [12]," || true
eager=$("$py" -m rstp_learn.bench --train-steps 0 --sampler "$(ck stm)" "$(ck dym)" --repeats 10)
onnx=$("$py" -m rstp_learn.bench --train-steps 0 --sampler models/stm/stm.manifest.json models/dym/dym.manifest.json --repeats 10)
"$py" - "$log" "$eager" "$onnx" <<'EOF'
import json, re, sys
text = open(sys.argv[1]).read()
eager, onnx = json.loads(sys.argv[2])["sampler"], json.loads(sys.argv[3])["sampler"]
unit = {"ns": 1e-6, "µs": 1e-3, "us": 1e-3, "ms": 1.0, "s": 1e3}
rust = {}
for m in re.finditer(r"plan_8x8_sessions(\d)/(\S+)\s+time:\s+\[\S+ \S+ (\S+) (\S+) \S+ \S+\]", text):
    rust[(int(m.group(1)), m.group(2))] = float(m.group(3)) * unit[m.group(4)]
rows = [("SS, StM alone", "ss_stm", "stm", 120), ("CS_1, StM + DyM", "cs1_stm+dym", "stm+dym", 210)]
print("\n| planning call | Rust 1 session | Rust 2 sessions | target | Python eager | Python ORT | speed-up vs eager |")
print("|---|---|---|---|---|---|---|")
for label, rk, pk, target in rows:
    r1, r2 = rust.get((1, rk)), rust.get((2, rk))
    best = min(v for v in (r1, r2) if v is not None) if (r1 or r2) else None
    e, o = eager[pk]["median_ms"], onnx[pk]["median_ms"]
    f = lambda v: "n/a" if v is None else f"{v:.1f} ms"
    print(f"| {label} | {f(r1)} | {f(r2)} | <= {target} ms | {f(e)} | {f(o)} | "
          f"{'n/a' if best is None else f'{e / best:.2f}x'} |")
print("\nRust: criterion median of one call incl. the safety filter; Python: median of 10 sampling calls (no filter).")
EOF
