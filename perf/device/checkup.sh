#!/usr/bin/env bash
# One GPU call of checks that need no code change between them (after the wheel parts' install and
# perf/device/session.sh's set-up, as in perf/device/compare.sh):
#   1. md5_check.sh: bend.csv's md5 over two processes (slap seed 0, 12 frames) - compare machines;
#   2. pipeline.memory.batch --quick: live device memory after each of 4 shots;
#   3. surface_graph_check.py: the surface fit's graph plan against its launched path (frame and
#      curve stage ms, rows equal);
#   4. step_times.py: the align and curve stages' steps, synchronised;
#   5. pipeline.frame (20 runs).
# Each writes its output to $OUT/<n>-<name>.txt; the time limits keep the call under 600 s.
set -uo pipefail
out=${OUT:-/tmp/out}; mkdir -p "$out"
nvidia-smi --query-gpu=name,pci.bus_id,driver_version --format=csv,noheader > "$out/gpu.txt" 2>&1
python3 -c "import torch; p = torch.cuda.get_device_properties(0); print(p.name, p.multi_processor_count, 'SMs')" >> "$out/gpu.txt" 2>&1
timeout 120 bash perf/device/md5_check.sh /tmp/md5_check 2 12 cuda > "$out/1-md5.txt" 2>&1
timeout 100 python3 perf/run.py --device cuda --quick pipeline.memory.batch --out "$out/2-memory.json" > "$out/2-memory.txt" 2>&1
timeout 150 python3 perf/device/surface_graph_check.py --frames 24 > "$out/3-surface-graph.txt" 2>&1
timeout 80 python3 perf/device/step_times.py --device cuda --frames 16 --from 8 > "$out/4-steps.txt" 2>&1
timeout 120 python3 perf/run.py --device cuda --runs 20 pipeline.frame --out "$out/5-frame.json" > "$out/5-frame.txt" 2>&1
tail -n 3 "$out"/*.txt
