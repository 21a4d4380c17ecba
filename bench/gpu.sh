#!/usr/bin/env bash
# The GPU benchmarks in one go: train step, inference, refinement and input pipeline, one JSON line
# each, within 10 minutes on one CUDA GPU. Run from the repository root:
#
#   bash bench/gpu.sh                 # prints "=== <name>" then the benchmark's JSON line
#   WHEELS=.whl bash bench/gpu.sh     # first installs the wheels in .whl/ (a machine without pip access)
#
# Each benchmark has its own time limit (seconds, in the table below), so that one that hangs
# cannot take the others' time; a benchmark that fails or times out prints {"bench": ..., "error":
# ...} instead of its line, and the script goes on. Figures go to stdout, progress to stderr.
set -u
cd "$(dirname "$0")/.."

if [[ -n "${WHEELS:-}" ]]; then
  # The wheels a GPU image lacks (grain, ml-collections, ...), without touching its jax or CUDA.
  python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir \
    --target /tmp/fmdepth_site "$WHEELS"/*.whl || { echo "error: cannot install $WHEELS/*.whl" >&2; exit 1; }
  export PYTHONPATH="/tmp/fmdepth_site:$PWD${PYTHONPATH:+:$PYTHONPATH}"
else
  export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
fi

platform=$(python3 -c "import jax; print(jax.devices()[0].platform)" 2>/dev/null)
if [[ "$platform" != "gpu" ]]; then
  echo "error: jax sees no GPU (platform: ${platform:-none}); this script is for a CUDA machine" >&2
  exit 1
fi
python3 -c "import jax, sys; d = jax.devices()[0]; print(f'jax {jax.__version__} on {d.device_kind}', file=sys.stderr)"

# The data the input pipeline reads: the shared KITTI drive, when it is there.
export FMDEPTH_SHARED_DATA="${FMDEPTH_SHARED_DATA:-../shared/data}"

run() {  # run NAME LIMIT_SECONDS COMMAND...
  local name=$1 limit=$2
  shift 2
  echo "=== $name" >&2
  local line
  if line=$(timeout "$limit" "$@" | tail -n 1) && [[ "$line" == \{* ]]; then
    echo "$line"
  else
    echo "{\"bench\": \"$name\", \"error\": \"failed or over ${limit} s: rerun it alone to see why\"}"
  fi
}

start=$SECONDS
# The paper's MS step (ResNet-50 DepthNet and FeatureNet, 192x640, batch 2) and its largest batch.
run train_step 240 python3 bench/train_step.py --steps 10 --largest_batch --max_batch 64
run inference 90 python3 bench/inference.py --sizes 192x640,320x1024 --batch 4 --calls 10
run refine 120 python3 bench/refine.py --config configs/synthetic.py --steps 20 --samples 16 --rounds 2
run input_pipeline 120 python3 bench/input_pipeline.py
echo "gpu.sh: $((SECONDS - start)) s" >&2
