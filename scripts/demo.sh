#!/usr/bin/env bash
# The demo pipeline (~15 min on 2 CPU cores): worlds -> drive -> collect -> inspect.
# Outputs go to ${OUT:-out/demo}; re-running resumes where it stopped.
set -euo pipefail
cd "$(dirname "$0")/.."
VA=".venv/bin/vertiadaptor"
OUT="${OUT:-out/demo}"
mkdir -p "$OUT"

echo "== worlds: 2 procedural worlds per level (mixed surfaces) + 3 Verti-Bench imports"
$VA worlds generate --out "$OUT/worlds" --count 2 --levels low,medium,high --kind mixed --seed 0 --json > "$OUT/worlds.json"
if [ -d ../shared/verti_bench ]; then
  $VA worlds import-verti-bench ../shared/verti_bench --out "$OUT/worlds_vb" --ids 10,11,14 --json > "$OUT/worlds_vb.json"
  $VA worlds show "$OUT/worlds_vb/vb-010-high.world.npz" --out "$OUT/vb-010-high.png" --json > /dev/null
fi
$VA worlds show "$OUT/worlds/high-mixed-0000.world.npz" --out "$OUT/high-mixed-0000.png" --json > /dev/null

echo "== sim: 30 s of sinusoidal exploration on a high world"
$VA sim drive --world "$OUT/worlds/high-mixed-0000.world.npz" --seconds 30 --policy sinusoid --seed 1 \
  --plot "$OUT/drive-high.png" --json | tee "$OUT/drive.json"

echo "== collect: 6 worlds x 4 episodes x 60 s"
$VA collect --worlds "$OUT/worlds" --out "$OUT/data.zarr" --episodes-per-world 4 --seconds 60 --workers 2 --json > "$OUT/collect.json"
$VA dataset split "$OUT/data.zarr" --test-worlds high-mixed-0001,low-mixed-0001 --val-worlds medium-mixed-0001 --json > "$OUT/split.json"
$VA dataset info "$OUT/data.zarr"

echo "demo outputs in $OUT"
