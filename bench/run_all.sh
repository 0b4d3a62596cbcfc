#!/usr/bin/env bash
# make bench: every bench script, then the Results tables and plots (docs/results/, docs/RESULTS.md).
#   bash bench/run_all.sh           # the full run (about 15 min on 2 cores)
#   bash bench/run_all.sh --quick   # short options everywhere, into out/results_quick (a smoke test)
# The other scripts' stdout is kept as docs/results/bench_<name>.txt; bench/results.py reads the
# speed rows from those files, so every number in RESULTS.md comes from this one run.
set -euo pipefail
cd "$(dirname "$0")/.."
QUICK=""
OUT=docs/results
if [[ "${1:-}" == "--quick" ]]; then QUICK=1; OUT=out/results_quick; fi
mkdir -p "$OUT"
export OPENBLAS_NUM_THREADS=1
PY=${PYTHON:-python}

run() {  # run NAME CMD...: stdout+stderr to $OUT/bench_NAME.txt, echoed
  local name=$1; shift
  echo "== $name: $*"
  local t0=$SECONDS
  echo "# load average at start: $(cut -d' ' -f1-3 /proc/loadavg) ($(nproc) cores)" > "$OUT/bench_$name.txt.tmp"
  if "$@" >> "$OUT/bench_$name.txt.tmp" 2>&1; then
    mv "$OUT/bench_$name.txt.tmp" "$OUT/bench_$name.txt"
  else
    echo "   $name FAILED (exit $?), output in $OUT/bench_$name.txt"
    mv "$OUT/bench_$name.txt.tmp" "$OUT/bench_$name.txt"
  fi
  cat "$OUT/bench_$name.txt"
  echo "   ($name: $((SECONDS - t0)) s)"
}

if [[ -n "$QUICK" ]]; then
  run bag_io       $PY bench/bag_io.py --quick --repeat 2
  run calibration  $PY bench/calibration.py --minutes 5
  run fusion       $PY bench/fusion.py --duration 300
  run live_latency $PY bench/live_latency.py --duration 5
  run faults       $PY bench/faults.py --quick
  run soak         $PY bench/soak.py --duration 15
  run soak_stress  $PY bench/soak.py --stress --duration 15
  run motion       $PY bench/motion.py --out "$OUT/motion.md" --plot "$OUT/motion_s4.png"
  $PY bench/real_gains.py --out "$OUT/real_gains.md"
  $PY bench/sim_gains.py --seeds 3 --out "$OUT/sim_gains.md"
  $PY bench/results.py --quick --out "$OUT"
else
  run bag_io       $PY bench/bag_io.py --repeat 3
  run calibration  $PY bench/calibration.py --minutes 60
  run calibration_values $PY bench/calibration.py values --out "$OUT/calibration_values.md"
  run fusion       $PY bench/fusion.py --duration 3600 --baseline-samples 200000
  run live_latency $PY bench/live_latency.py --duration 60
  run faults       $PY bench/faults.py --quick
  run soak         $PY bench/soak.py --duration 30
  run soak_stress  $PY bench/soak.py --stress --duration 30
  run motion       $PY bench/motion.py --out "$OUT/motion.md" --plot "$OUT/motion_s4.png"
  # 1 h against 4 h of 16 x 100 Hz (bags made once under /tmp, 2 GB; VG_AB=tree for the A/B rows)
  run long_recordings $PY bench/long_recordings.py --dir "${TMPDIR:-/tmp}/vg_long" ${VG_AB:+--ab "$VG_AB"}
  $PY bench/real_gains.py --out "$OUT/real_gains.md"
  $PY bench/sim_gains.py --seeds 10 --out "$OUT/sim_gains.md"
  $PY bench/results.py
fi
