#!/usr/bin/env bash
# The recipe of the pretrained prior shipped in src/vertiadaptor/models/pretrained/ (`make pretrained` runs it):
# the demo preset's two SWAEs (`vertiadaptor demo --preset demo`, trained on its nominal robot's drives), family
# worlds with hidden terrain driven by robots of the random family, their codes, a history-aware VA (`va-hist`,
# the demo preset's model, 400 steps, fp32), packed for inference with fp32 weights. Every step resumes (or
# redoes deterministically) what BUILD already holds, so an interrupted build is run again; at the same commit
# on the same CPU kind the packed files but README.md and recipe.json are meant to come out byte for byte as
# shipped (`git diff --stat` shows whether they do).
#
#   scripts/pretrained.sh [BUILD [OUT]]   BUILD: working folder (out/pretrained), OUT: the packed folder (the
#                                         shipped one); VERTIADAPTOR: the command (vertiadaptor)
set -euo pipefail
recipe="$(cd "$(dirname "$0")" && pwd)/$(basename "$0")"
build=${1:-out/pretrained}
out=$(realpath -m "${2:-src/vertiadaptor/models/pretrained}")
va=${VERTIADAPTOR:-vertiadaptor}
case $va in */*) va=$(realpath "$va") ;; esac
mkdir -p "$build"
cd "$build"
$va worlds generate --out worlds --count 12 --kind mixed --size-m 48 --seed 500 --hidden default --json > /dev/null
$va collect --worlds worlds --out family.zarr --episodes-per-world 3 --seconds 40 --robot random --seed 7 \
    --start-margin-m 4 --no-progress
$va dataset split family.zarr --test-fraction 0 --val-fraction 0.1
$va demo --preset demo --out demo --json > /dev/null
$va embed encode --data family.zarr --elevation demo/swae-elevation --semantic demo/swae-semantic --no-progress
$va train --method va-hist --data family.zarr --out runs/va-hist-s0 --preset demo --steps 400 --precision fp32 \
    --seed 0 --no-progress
$va pretrained pack --run runs/va-hist-s0 --out "$out" --weights fp32 --recipe "$recipe"
$va pretrained verify "$out"
