#!/usr/bin/env bash
# Regenerates the committed test sets and demonstration datasets exactly (same seeds, same bytes
# for the same commit). About 15-30 minutes on 2 cores.
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release -p rstp-server
bin=target/release/rstp-server
$bin testsets --scene scenes/ss.toml --composed scenes/cs1.toml scenes/cs2.toml --seed 2026 --out data/test_sets
# D_C3: the starts of D_A whose routes meet CS_3's three boxes (the same D_A, same selection rule).
tmp=$(mktemp -d)
$bin testsets --scene scenes/ss.toml --composed scenes/cs3.toml --seed 2026 --out "$tmp"
cmp "$tmp/d_a.json" data/test_sets/d_a.json
cp "$tmp/d_c.json" data/test_sets/d_c3.json
rm -rf "$tmp"
$bin datagen --scene scenes/ss.toml --mode static --count 10000 --seed 1 \
  --exclude data/test_sets/d_a.json --out data/demos/static --svg data/demos/static/sample.svg
$bin datagen --scene scenes/ss.toml --mode dynamic --count 10000 --seed 2 \
  --exclude data/test_sets/d_a.json --out data/demos/dynamic --svg data/demos/dynamic/sample.svg
# The paper's DyM1 / DyM2 data: the composed scenes' own boxes, starts uniform (D_A left out).
$bin datagen --scene scenes/cs1.toml --mode scene-box --count 4000 --seed 3 \
  --exclude data/test_sets/d_a.json --out data/demos/cs1_box --svg data/demos/cs1_box/sample.svg
$bin datagen --scene scenes/cs2.toml --mode scene-box --count 4000 --seed 4 \
  --exclude data/test_sets/d_a.json --out data/demos/cs2_box --svg data/demos/cs2_box/sample.svg
# Map-clear box demonstrations (datagen --map-clear: kept only when clear of the map as well as the box;
# static tracking weights, box penalty alpha 2), for the map-aware DyM (configs/dym_map.json).
$bin datagen --scene scenes/ss.toml --mode dynamic --map-clear --count 6000 --seed 5 \
  --exclude data/test_sets/d_a.json --out data/demos/dynamic_map --svg data/demos/dynamic_map/sample.svg
$bin datagen --scene scenes/cs1.toml --mode scene-box --map-clear --count 4000 --seed 6 \
  --exclude data/test_sets/d_a.json --out data/demos/cs1_box_map --svg data/demos/cs1_box_map/sample.svg
$bin datagen --scene scenes/cs2.toml --mode scene-box --map-clear --count 4000 --seed 7 \
  --exclude data/test_sets/d_a.json --out data/demos/cs2_box_map --svg data/demos/cs2_box_map/sample.svg
# Yielding box demonstrations (datagen --yield: the static MPC's map-clear run, retimed against the box
# or driven along a detour around where it comes to rest), for the yielding DyM (configs/dym_yield.json).
$bin datagen --scene scenes/ss.toml --mode dynamic --yield --count 6000 --seed 10 \
  --exclude data/test_sets/d_a.json --out data/demos/dynamic_yield --svg data/demos/dynamic_yield/sample.svg
$bin datagen --scene scenes/cs1.toml --mode scene-box --yield --count 4000 --seed 11 \
  --exclude data/test_sets/d_a.json --out data/demos/cs1_box_yield --svg data/demos/cs1_box_yield/sample.svg
$bin datagen --scene scenes/cs2.toml --mode scene-box --yield --count 4000 --seed 12 \
  --exclude data/test_sets/d_a.json --out data/demos/cs2_box_yield --svg data/demos/cs2_box_yield/sample.svg
