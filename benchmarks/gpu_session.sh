#!/usr/bin/env bash
# Device calls of the GPU sessions: the fused kernel's tests, the before/after of the hot loop, the MJX
# plant, the fused kernel against the XLA path, the sweeps, the rooflines and the default loop's
# compile times (compileprobe), the sampler's programs (sampler, samplernow, samplertrace) and
# fusion boundaries on the GPU (boundaries, boundaries1m, sweepeverywhere), the paper sweep of
# an earlier checkout in .base/ (sweepbase), the XLA path's kernels (fusions), the lagged damping
# beside the default (lagged, laggedfusions, laggedkernel); the fused kernel's variants, Nsight
# Compute profiles and float64 accuracy check are in benchmarks/kernel_probe.sh; PARTS picks
# (default: one 10-minute call)
# (each step bounded by its own timeout, its JSON written into $OUT as soon as it ends).
# Run from the repository root on the device, with .whl/ (and .base/ for the before/after) carried.
# ROOFLINE_T: the roofline steps' limit in seconds (default 150; the decoupled law's default loop
# needs more, its Triton compile being most of it).
set -u
SITE=$(mktemp -d)
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade \
  --target "$SITE" .whl/*.whl && export PYTHONPATH="$SITE:$PWD" || exit 1
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false
OUT=${OUT:-/tmp/gpu_session}
mkdir -p "$OUT"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
date -u
run() { local t=$1; shift; echo "== [$(date -u +%T)] $*"; timeout "$t" python3 "$@" 2>&1 | grep -v "^W0\|^I0" | tail -25 || true; }
PARTS=${PARTS:-kerneltest before mjx kernel sweep}
has() { [[ " $PARTS " == *" $1 "* ]]; }
# The Triton-compiled kernel against the XLA path (the test is skipped on CPU machines).
has kerneltest && (timeout 450 python3 -m pytest -q -p no:cacheprovider tests/test_kernel.py -k on_the_gpu 2>&1 \
  | tail -15 | tee "$OUT/kernel_test_gpu.txt")
has before && PARTS=gpu LIMIT=100 OUT="$OUT" bash benchmarks/before_after.sh 2>&1 | grep -v "^W0\|^I0" | grep -i "==\|trial-steps\|!!" | tail -30
has mjx && run 120 benchmarks/bench_plant.py --plants ideal panda-scale mjx --batch 65536 \
  --steps 200 --repeats 3 --out "$OUT/plant_mjx_gpu.json"
has mjxlarge && run 150 benchmarks/bench_plant.py --plants ideal mjx --batch 262144 \
  --steps 100 --repeats 3 --out "$OUT/plant_mjx_gpu_262144.json"
has kernel && for c in proportional decoupled; do
  run 275 benchmarks/bench_rollout.py --batch 1048576 --steps 200 --backends dq --controllers $c \
    --kernels xla pallas --steps-per-kernel 67 --no-compile-time --processes 0 --repeats 3 \
    --loops default --out "$OUT/rollout_kernel_gpu_$c.json"
done
has sweep && run 150 benchmarks/bench_sweep.py --job paper --device gpu --runs cold,warm \
  --out "$OUT/sweep_paper_gpu.json"
# The same with the code of .base/ (an earlier checkout's dqjax/ and benchmarks/), before/after.
has sweepbase && run 150 benchmarks/bench_sweep.py --job paper --device gpu --runs cold,warm \
  --root .base --out "$OUT/sweep_paper_gpu_base.json"
# The paper sweep with optimization barriers in the rollout too (a faster compile, a slower run).
has sweepeverywhere && run 150 benchmarks/bench_sweep.py --job paper --device gpu --runs cold,warm \
  --out "$OUT/sweep_paper_gpu_everywhere.json" --extra --fusion-boundaries everywhere
has million && run 300 benchmarks/bench_sweep.py --job million --device gpu --runs cold \
  --out "$OUT/sweep_million_gpu.json"
# The XLA path's kernels per step with their operand and output counts, and the optimized HLO.
# The lagged damping (one factorisation per step) beside the default and paper loops, XLA path.
has lagged && run 300 benchmarks/bench_rollout.py --batch 1048576 --steps 200 --backends dq \
  --controllers proportional decoupled --processes 0 --repeats 3 --no-compile-time \
  --loops paper default lagged ideal-plant ideal-lagged paper default lagged \
  --out "$OUT/rollout_lagged_gpu.json"
has laggedfusions && run 200 benchmarks/roofline.py --loops lagged ideal-lagged --controllers \
  proportional --xla-only --fusions --out "$OUT/roofline_fusions_lagged_gpu.json"
# The fused kernel with the lagged damping (compile-bound: one law).
has laggedkernel && run 420 benchmarks/bench_rollout.py --batch 1048576 --steps 200 --backends dq \
  --controllers proportional --kernels xla pallas --steps-per-kernel 67 --no-compile-time \
  --processes 0 --repeats 3 --loops lagged --out "$OUT/rollout_lagged_kernel_gpu.json"
has fusions && run 200 benchmarks/roofline.py --loops paper default --controllers proportional \
  decoupled --xla-only --fusions --hlo-dir "$OUT/hlo" --out "$OUT/roofline_fusions_gpu.json"
has roofline && run "${ROOFLINE_T:-150}" benchmarks/roofline.py --loops paper default --out "$OUT/roofline_gpu.json"
# The default loop's first calls with JAX's compile log (2026-12-24: the XLA path compiles in
# 8.5-10.5 s at any batch, autotuner on or off, the fused kernel for minutes;
# results/gpu_h100_2026-12-24c/). first_call limit name law batch kernel [bench_rollout args].
first_call() {
  local t=$1 name=$2 c=$3 b=$4 k=$5; shift 5
  echo "== [$(date -u +%T)] $name: $c, default loop, batch $b, $k, XLA_FLAGS='${XLA_FLAGS:-}'"
  JAX_LOG_COMPILES=1 timeout "$t" python3 benchmarks/bench_rollout.py --batch "$b" --steps 20 \
    --backends dq --controllers "$c" --kernels "$k" --processes 0 --repeats 1 --loops default \
    --no-compile-time --out "$OUT/first_call_$name.json" "$@" > "$OUT/first_call_$name.log" 2>&1
  echo "   rc=$? $(date -u +%T)"
  grep -i "compilation of jit(_core_static)\|compilation of jit(_sharded)\|slow compile\|first call" "$OUT/first_call_$name.log"
}
has compileprobe && {
  first_call 100 dec64k decoupled 65536 xla
  first_call 120 dec1m decoupled 1048576 xla
  XLA_FLAGS=--xla_gpu_autotune_level=0 first_call 120 dec1m_noautotune decoupled 1048576 xla
  first_call 90 pallas_prop64k proportional 65536 pallas --steps-per-kernel 10
  first_call 170 pallas_dec64k decoupled 65536 pallas --steps-per-kernel 10
}
# The sampler's programs one by one (cold), with ptxas/LLVM optimisation off as A/B variants.
sampler() { echo "== [$(date -u +%T)] sampler $1 XLA_FLAGS='${XLA_FLAGS:-}'"; timeout "$2" python3 \
  benchmarks/bench_sampler.py --n 10000 1000000 --out "$OUT/sampler_gpu_$1.json" 2>&1 | grep -v "Finished\|^W0\|^I0" | tail -22; }
# The sampler's first call under jax.profiler: where XLA's compile time goes (its passes).
has samplertrace && timeout 150 python3 benchmarks/bench_sampler.py --n 10000 --trace-compile \
  --out "$OUT/sampler_gpu_trace.json" 2>&1 | grep -v "Finished\|^W0\|^I0" | tail -45
# Fusion boundaries on the GPU: compile and run time of the IK and the default loop per mode.
has boundaries && run 300 benchmarks/bench_fusion_boundaries.py --modes identity barrier loop \
  --out "$OUT/fusion_boundaries_gpu.json"
has boundaries1m && run 150 benchmarks/bench_fusion_boundaries.py --modes identity barrier \
  --ik-rows 64 --batch 1048576 --repeats 3 --out "$OUT/fusion_boundaries_gpu_1m.json"
has samplernow && sampler now 100
has sampler && {
  sampler default 150
  XLA_FLAGS=--xla_gpu_disable_gpuasm_optimizations=true sampler noptxasopt 150
  XLA_FLAGS=--xla_llvm_disable_expensive_passes=true sampler nollvmexpensive 150
}
has rooflinedec && run "${ROOFLINE_T:-150}" benchmarks/roofline.py --loops paper default --controllers decoupled \
  --out "$OUT/roofline_gpu_decoupled.json"
date -u
