#!/usr/bin/env bash
# Reproducibility across processes and machines: generates slap seed 0 (FRAMES frames) on DEVICE and
# runs `stickwarp run` on it in RUNS separate processes; prints the md5 of the shot's clouds and of
# each run's bend.csv (the same md5 on two machines: the same results there too).
#   bash perf/device/md5_check.sh [ROOT] [RUNS] [FRAMES] [DEVICE]
set -uo pipefail
root=${1:-/tmp/md5_check}; runs=${2:-2}; frames=${3:-12}; device=${4:-cuda}
mkdir -p "$root"
shot=$(python3 - "$root" "$frames" "$device" <<'PY'
import sys
from pathlib import Path
sys.path.insert(0, "perf/benchmarks")
import pipeline as PB
print(PB._generated("slap", 0, int(sys.argv[2]), sys.argv[3], Path(sys.argv[1]))[1])
PY
)
shot=$(printf "%s\n" "$shot" | tail -n 1)  # Warp prints its start-up lines first
echo "shot clouds md5 $(cat "$shot"/clouds/*.ply | md5sum | cut -c1-32)"
for i in $(seq 1 "$runs"); do
  python3 -c 'import sys; from stickwarp.cli.main import main; sys.exit(main())' run "$shot" --out "$root/run$i" \
    --device "$device" > "$root/run$i.log" 2>&1
  echo "run $i rc $? bend.csv md5 $(md5sum < "$root/run$i/bend.csv" | cut -c1-32)"
done
