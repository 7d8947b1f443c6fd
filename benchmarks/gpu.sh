#!/usr/bin/env bash
# hetero_h benchmarks on a CUDA machine: the suite at larger batches, float64 and float32.
#
#   bash benchmarks/gpu.sh [OUTDIR]          (from anywhere; about 5-7 minutes)
#
# Uses the machine's own python/jax (with CUDA) as found on PATH, or $PYTHON; installs
# nothing, needs no network; runs from this checkout through PYTHONPATH. Rows needing OpenCV
# are skipped when cv2 is absent. Results: OUTDIR/gpu_float64.json, OUTDIR/gpu_float32.json and
# the printed tables (OUTDIR defaults to benchmarks/). Each run is bounded by `timeout`.
set -u
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
OUT="${1:-$ROOT/benchmarks}"
PY="${PYTHON:-python3}"
mkdir -p "$OUT"
export PYTHONPATH="$ROOT${PYTHONPATH:+:$PYTHONPATH}"
"$PY" - <<'PY'
import jax
print("jax", jax.__version__, "backend", jax.default_backend(), "devices", jax.devices())
try:
    import cv2
    print("cv2", cv2.__version__)
except ImportError:
    print("cv2 absent: OpenCV rows skipped")
PY
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv 2>/dev/null || true
status=0
for dt in float64 float32; do
  echo "== $dt =="
  # scale 8: 65536 homographies at n = 20 and 100, 8192 at n = 1000; Monte Carlo 2^19 trials
  timeout 200 "$PY" "$ROOT/benchmarks/run.py" --dtype "$dt" --scale 8 --reps 5 --no-child \
      --json "$OUT/gpu_$dt.json" || { echo "run $dt failed or timed out (rc $?)"; status=1; }
done
exit $status
