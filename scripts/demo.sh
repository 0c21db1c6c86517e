#!/usr/bin/env bash
# The demo pipeline on 2 CPU cores: worlds -> drive -> collect -> embed -> train VA -> evaluate.
# Outputs go to ${OUT:-out/demo}; re-running resumes where it stopped.
set -euo pipefail
cd "$(dirname "$0")/.."
VA=".venv/bin/vertiadaptor"
OUT="${OUT:-out/demo}"
mkdir -p "$OUT"

echo "== worlds: 4 procedural worlds per level (mixed surfaces) + 3 Verti-Bench imports"
$VA worlds generate --out "$OUT/worlds" --count 4 --levels low,medium,high --kind mixed --seed 0 --json > "$OUT/worlds.json"
if [ -d ../shared/verti_bench ]; then
  $VA worlds import-verti-bench ../shared/verti_bench --out "$OUT/worlds_vb" --ids 10,11,14 --json > "$OUT/worlds_vb.json"
  $VA worlds show "$OUT/worlds_vb/vb-010-high.world.npz" --out "$OUT/vb-010-high.png" --json > /dev/null
fi
$VA worlds show "$OUT/worlds/high-mixed-0000.world.npz" --out "$OUT/high-mixed-0000.png" --json > /dev/null

echo "== sim: 30 s of sinusoidal exploration on a high world"
$VA sim drive --world "$OUT/worlds/high-mixed-0000.world.npz" --seconds 30 --policy sinusoid --seed 1 \
  --plot "$OUT/drive-high.png" --json | tee "$OUT/drive.json"

echo "== collect: 12 worlds x 4 episodes x 60 s"
$VA collect --worlds "$OUT/worlds" --out "$OUT/data.zarr" --episodes-per-world 4 --seconds 60 --workers 2 --json > "$OUT/collect.json"
$VA dataset split "$OUT/data.zarr" --test-worlds low-mixed-0003,medium-mixed-0003,high-mixed-0003 \
  --val-worlds medium-mixed-0002 --json > "$OUT/split.json"
$VA dataset info "$OUT/data.zarr"

echo "== embed: SWAEs for elevation and semantics, then encode every logged pose"
for m in elevation semantic; do
  $VA embed train --data "$OUT/data.zarr" --modality $m --out "$OUT/swae-$m" --steps "${SWAE_STEPS:-800}" --json > "$OUT/swae-$m.json"
done
$VA embed encode --data "$OUT/data.zarr" --elevation "$OUT/swae-elevation" --semantic "$OUT/swae-semantic" --json > "$OUT/encode.json"
$VA embed show --data "$OUT/data.zarr" --elevation "$OUT/swae-elevation" --semantic "$OUT/swae-semantic" --out "$OUT/embeddings.png" --json > /dev/null

echo "== train VA (demo preset) and evaluate it on the unseen test worlds"
RESUME=""; [ -f "$OUT/va/model.safetensors" ] && RESUME="--resume"
$VA train --method va --data "$OUT/data.zarr" --out "$OUT/va" --preset demo ${VA_STEPS:+--steps $VA_STEPS} $RESUME --json > "$OUT/train.json"
$VA evaluate --runs "$OUT/va" --data "$OUT/data.zarr" --split test --out "$OUT/evaluation" --json | tee "$OUT/evaluate.json"

echo "demo outputs in $OUT"
