#!/usr/bin/env bash
# Before/after comparison of the hot loop in one call of the device machine: bench_rollout and
# bench_kinematics for an earlier checkout (copied into .base/, with its own dqjax/ and
# benchmarks/) and for this one, on the GPU and on 2 of the machine's CPU cores (taskset), run
# alternately so that both see the same machine. Results go to $OUT as JSON; compare ratios.
#   mkdir -p .base && cp -r <old checkout>/{dqjax,benchmarks} .base/   # then carry .whl and .base
set -u
SITE=$(mktemp -d)
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade \
  --target "$SITE" .whl/*.whl || exit 1
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false
OUT=$(realpath -m "${OUT:-/tmp/before_after}")
mkdir -p "$OUT"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
# The new checkout runs two loops: "paper" (ideal plant, the paper's constant-damping solve: the
# older code's loop, like for like) and "default" (panda plant, variable-damping flange solve).
loops() { [ "$1" = base ] || echo --loops paper default; }
run() {  # run LABEL ROOT COMMAND...: a command in the checkout at ROOT
  local label=$1 root=$2; shift 2
  echo "== $label: $*"
  (cd "$root" && PYTHONPATH="$SITE:$PWD" timeout "${LIMIT:-300}" "$@") || echo "!! exit $? ($label)"
}
# PARTS picks what runs (each part fits one 10-minute device call): gpu kin cpu
PARTS=${PARTS:-gpu kin cpu}
has() { [[ " $PARTS " == *" $1 "* ]]; }
has gpu && for round in 1 2; do
  for v in base new; do
    root=$([ $v = base ] && echo .base || echo .)
    run "$v gpu r$round" $root python3 benchmarks/bench_rollout.py --batch 1048576 --steps 200 \
      --backends dq --repeats 5 --no-compile-time $(loops $v) --out "$OUT/rollout_gpu_${v}_r$round.json"
  done
done
has kin && for v in base new; do
  root=$([ $v = base ] && echo .base || echo .)
  run "$v kin gpu" $root python3 benchmarks/bench_kinematics.py --batch 1048576 --backends dq \
    --out "$OUT/kinematics_gpu_$v.json"
done
has cpu && for round in 1 2; do
  for v in base new; do
    root=$([ $v = base ] && echo .base || echo .)
    JAX_PLATFORMS=cpu run "$v cpu2 r$round" $root taskset -c 0,1 python3 \
      benchmarks/bench_rollout.py --batch 4096 --steps 500 --backends dq --repeats 7 \
      --cpu-devices 2 --processes 2 $(loops $v) --out "$OUT/rollout_cpu2_${v}_r$round.json"
  done
done
