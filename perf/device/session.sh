#!/usr/bin/env bash
# One GPU session on the lent machine, after perf/device/pack's install has been sourced:
#   bash perf/device/session.sh tests [PYTEST PATHS ...]   the test suite on CUDA
#   bash perf/device/session.sh perf [BENCHMARK NAMES ...] the benchmarks on CUDA (default: all)
#   TESTS="tests/fem tests/motion" bash perf/device/session.sh both [BENCHMARK NAMES ...]
#                                                          tests, then benchmarks, in one call
# Time limits (seconds): TESTS_TIMEOUT (default 540, both: 200), PERF_TIMEOUT (560, both: 360).
# Logs and the perf JSON are left in $OUT.
set -uo pipefail
what=${1:-tests}; [ $# -gt 0 ] && shift
out=${OUT:-/tmp/out}; mkdir -p "$out"
export PYTHONPATH=/tmp/site:$PWD${PYTHONPATH:+:$PYTHONPATH}
# open3d needs libGL and friends, which the machine lacks: carried Debian packages (.gl/, see
# the device tool's README), unpacked into a private prefix; a library the system already has wins.
if [ -d .gl ] && [ ! -d /tmp/gl ]; then
  mkdir -p /tmp/gl
  for f in .gl/*.deb; do
    lib=$(dpkg-deb -c "$f" | grep -o 'lib[A-Za-z0-9_+-]*\.so\.[0-9]\+'  | head -n 1)
    if [ -n "$lib" ] && ldconfig -p | grep -q " $lib "; then continue; fi
    dpkg-deb -x "$f" /tmp/gl
  done
fi
[ -d /tmp/gl ] && export LD_LIBRARY_PATH=/tmp/gl/usr/lib/x86_64-linux-gnu${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}
# Kernels compiled ahead of time by perf/device/prebuild (carried as .wpcache/): a writable copy
if [ -d .wpcache ] && [ ! -d /tmp/wpcache ]; then cp -r .wpcache /tmp/wpcache; fi
[ -d /tmp/wpcache ] && export WARP_CACHE_PATH=/tmp/wpcache
# The checkout is not pip-installed there: map kernels/ to stickwarp.kernels as setup.py does.
[ -e stickwarp/kernels ] || ln -s ../kernels stickwarp/kernels
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee -a "$out/gpu.txt"
python3 -c "import torch, warp, kornia, cv2, open3d; print('torch', torch.__version__, 'warp', warp.__version__, 'cv2', cv2.__version__, 'open3d', open3d.__version__)" 2>&1 | tail -1
run_tests() {
  timeout "$1" python3 -m pytest $2 -q --device cuda -p no:cacheprovider -o addopts="-ra" > "$out/tests-cuda.log" 2>&1
  grep -E "^(FAILED|ERROR)|passed|failed" "$out/tests-cuda.log" | tail -40
}
run_perf() {
  # the JSON is rewritten after every row, so a run cut short keeps what it measured
  timeout "$1" python3 perf/run.py --device cuda --runs 20 $2 --out "$out/perf-cuda.json" > "$out/perf-cuda.log" 2>&1
  grep -v '^Module ' "$out/perf-cuda.log" | grep -v '^ *$' | tail -60
}
case "$what" in
  tests) run_tests "${TESTS_TIMEOUT:-540}" "${*:-tests}" ;;
  perf) run_perf "${PERF_TIMEOUT:-560}" "${*:-all}" ;;
  both)
    run_tests "${TESTS_TIMEOUT:-200}" "${TESTS:-tests}"
    run_perf "${PERF_TIMEOUT:-360}" "${*:-all}" ;;
  *) echo "usage: session.sh tests|perf|both [...]"; exit 2 ;;
esac
