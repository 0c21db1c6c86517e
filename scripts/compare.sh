#!/usr/bin/env bash
# Every method on the demo's data, evaluated on unseen worlds (README "Accuracy"). Run after `make demo`.
# Adds the 3 imported Verti-Bench worlds of the demo as unseen test worlds (collected and encoded with the
# demo's SWAEs), trains VA, the capacity-matched neural ODE, the three baselines and the terrain ablations
# (demo preset, seed 0), then `vertiadaptor evaluate`. Every step resumes: re-run after an interruption.
set -euo pipefail
cd "$(dirname "$0")/.."
VA=".venv/bin/vertiadaptor"
OUT="${OUT:-out/demo}"
D="$OUT/data.zarr"
R="$OUT/compare"
mkdir -p "$R"

echo "== unseen Verti-Bench worlds: collect, encode, split"
$VA collect --worlds "$OUT/worlds_vb" --out "$D" --episodes-per-world 4 --seconds 60 --workers 2 --no-progress --json > "$R/collect_vb.json"
$VA embed encode --data "$D" --elevation "$OUT/swae-elevation" --semantic "$OUT/swae-semantic" --no-progress --json > "$R/encode_vb.json"
$VA dataset split "$D" --test-worlds low-mixed-0003,medium-mixed-0003,high-mixed-0003,vb-010-high,vb-011-low,vb-014-medium \
  --val-worlds medium-mixed-0002 --json > "$R/split.json"

train() { # name, flags...
  local name=$1; shift
  [ -f "$R/$name/result.json" ] && return 0
  local resume=""; [ -f "$R/$name/model.safetensors" ] && resume="--resume"
  echo "== train $name"
  $VA train --data "$D" --out "$R/$name" --preset demo --no-progress $resume "$@" --json > "$R/$name.train.json"
}
train va --method va
train mlp --method mlp
train node --method node
train maml --method maml
train va-fixed --method va --no-adaptive
train va-nosem --method va --no-use-semantic
train va-noelev --method va --no-use-elevation

echo "== evaluate on the unseen test worlds"
$VA evaluate --runs "$R"/va "$R"/va-fixed "$R"/mlp "$R"/node "$R"/maml "$R"/va-nosem "$R"/va-noelev \
  --data "$D" --out "$R" --examples-sweep 16 32 64 128 0 --json | tee "$R/evaluate.json"
echo "results in $R/results.json"
