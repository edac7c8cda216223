#!/usr/bin/env bash
# Coverage-guided fuzzing (cargo-fuzz, libFuzzer, AddressSanitizer) of the parsers of untrusted
# input: the wire messages, scene files and both map loaders (rstp_proto::fuzz). Each target runs
# RUNS executions (default 1,000,000) from its seeds (proto/fuzz/seeds/TARGET, real inputs) and
# corpus (proto/fuzz/corpus/TARGET, what earlier runs kept; new finds go there), with a 10 s
# per-input timeout (a hang is a finding) and a 2 GiB memory cap (so is an unbounded allocation),
# then the corpus is minimised (cargo fuzz cmin) for the regression test that replays it.
#   bash scripts/fuzz.sh [RUNS] [TARGET ...]     targets: wire scene tpcap ros_map
# A finding is saved under proto/fuzz/artifacts/TARGET/; replay it with
#   RUSTC_BOOTSTRAP=1 cargo fuzz run TARGET proto/fuzz/artifacts/TARGET/crash-...   (from proto/)
set -euo pipefail
cd "$(dirname "$0")/../proto"
runs="${1:-1000000}"
shift || true
targets=("$@")
[ ${#targets[@]} -gt 0 ] || targets=(wire scene tpcap ros_map)
command -v cargo-fuzz >/dev/null || cargo install cargo-fuzz --locked
# cargo-fuzz passes rustc flags (-Z sanitizer=address and friends) that only a nightly compiler
# takes; this machine has the stable toolchain only, and RUSTC_BOOTSTRAP lets it take them.
export RUSTC_BOOTSTRAP=1
for t in "${targets[@]}"; do
    mkdir -p "fuzz/corpus/$t"
    echo "== $t: $runs runs" >&2
    cargo fuzz run "$t" "fuzz/corpus/$t" "fuzz/seeds/$t" -- -runs="$runs" -timeout=10 -rss_limit_mb=2048 -max_len=8192 \
        -print_final_stats=1
    cargo fuzz cmin "$t" "fuzz/corpus/$t" -- -max_len=8192
done
