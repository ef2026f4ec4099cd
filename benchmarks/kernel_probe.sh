#!/usr/bin/env bash
# Issue 18: what bounds the fused kernel (dqjax.loop.kernel), on one GPU, in one device call.
#
# 1. compile: the kernel's variants side by side, one process each, into a persistent compilation
#    cache (one Triton compile of the default loop takes ~3.5 min on one core; the machine has 16);
# 2. time: each variant from the cache, one process at a time (the GPU to itself), the proportional
#    and decoupled defaults beside the XLA path with the metrics compared;
# 3. ncu: Nsight Compute on one call of the kernel (proportional, decoupled): registers, spills,
#    occupancy, instructions executed and their mix, issue-slot use, warp stall reasons; and on
#    two steps of the XLA path (time and memory throughput per kernel).
# Run from the repository root on the device with .whl/ carried; everything lands in $OUT/probe.tgz
# (re-packed after each phase, so a call cut short still returns what it did).
# kerneltest (with compile): tests/test_kernel.py's GPU test beside the compiles.
# 4. timeline: every kernel of a process that runs two kernel rollouts, with its duration.
# PHASES picks (default: "compile time ncu"); VARIANTS the variants' names (see variant()),
# NCU_VARIANTS those profiled.
set -u
SITE=$(mktemp -d)
[[ -n ${NO_WHEELS:-} ]] || python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade \
  --target "$SITE" .whl/*.whl && export PYTHONPATH="$SITE:$PWD" || exit 1
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-$PWD/.probe_cache}
export JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=0 JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES=0
OUT=${OUT:-/tmp/kernel_probe}
W=$(mktemp -d)
mkdir -p "$OUT"
pack() { tar czf "$OUT/probe.tgz" -C "$W" . 2>/dev/null; }
PHASES=${PHASES:-compile time ncu}
VARIANTS=${VARIANTS:-prop dec prop_reload prop_b64w2 prop_b256w8}
has() { [[ " $PHASES " == *" $1 "* ]]; }
{ nvidia-smi --query-gpu=name,memory.total,driver_version,clocks.max.sm --format=csv,noheader
  nproc; date -u; python3 -c "import jax, jaxlib; print(jax.__version__, jaxlib.__version__)"
  which ncu; ncu --version | tail -1; } 2>&1 | tee "$W/machine.txt"
COMMON=${PROBE_COMMON:-"benchmarks/bench_rollout.py --batch 1048576 --steps 200 --backends dq
  --processes 0 --steps-per-kernel 67 --no-compile-time --loops default"}
# variant NAME -> its bench_rollout arguments (after $COMMON); XLA=0 drops the XLA path's row
variant() {
  local x="xla pallas"; [[ ${XLA:-1} == 0 ]] && x=pallas
  case $1 in
    prop) echo "--controllers proportional --kernels $x" ;;
    dec) echo "--controllers decoupled --kernels $x" ;;
    prop_reload) echo "--controllers proportional --kernels pallas --reload-inputs 1" ;;
    prop_b64w2) echo "--controllers proportional --kernels pallas --block 64 --num-warps 2" ;;
    prop_b256w8) echo "--controllers proportional --kernels pallas --block 256 --num-warps 8" ;;
    dec_reload) echo "--controllers decoupled --kernels pallas --reload-inputs 1" ;;
    prop_long) echo "--controllers proportional --kernels $x --steps 2000" ;;
    dec_long) echo "--controllers decoupled --kernels $x --steps 2000" ;;
    prop_nofma) echo "--controllers proportional --kernels pallas --contract 0" ;;
    dec_nofma) echo "--controllers decoupled --kernels pallas --contract 0" ;;
    *) echo "unknown variant $1" >&2; exit 2 ;;
  esac
}
args() { echo "$COMMON $(variant "$1") --repeats $2"; }  # NAME REPEATS
if has compile; then
  echo "== [$(date -u +%T)] compile: $VARIANTS"
  # The kernel's GPU test beside the compiles (its own programs; ~3 min of Triton compile).
  has kerneltest && ( timeout "${COMPILE_T:-420}" python3 -m pytest -q -p no:cacheprovider \
      tests/test_kernel.py -k on_the_gpu > "$W/kernel_test_gpu.txt" 2>&1; echo "   kerneltest rc=$?" ) &
  for v in $VARIANTS; do
    ( timeout "${COMPILE_T:-420}" python3 $(args "$v" 1) --out "$W/compile_$v.json" \
        > "$W/compile_$v.log" 2>&1; echo "   $v rc=$? $(date -u +%T)" ) &
  done
  wait
  grep -h "trial-steps/s" "$W"/compile_*.log; tail -3 "$W/kernel_test_gpu.txt" 2>/dev/null
  du -sh "$JAX_COMPILATION_CACHE_DIR"; pack
fi
if has time; then
  for v in $VARIANTS; do
    echo "== [$(date -u +%T)] time $v"
    timeout "${TIME_T:-120}" python3 $(args "$v" 5) --out "$W/time_$v.json" > "$W/time_$v.log" 2>&1
    echo "   rc=$?"; grep -h "trial-steps/s\|largest\|differ\|float64" "$W/time_$v.log"
  done
  pack
fi
NCU_SECTIONS="--section SpeedOfLight --section ComputeWorkloadAnalysis --section Occupancy
  --section LaunchStats --section SchedulerStats --section WarpStateStats --section InstructionStats
  --section MemoryWorkloadAnalysis --metrics smsp__inst_executed.sum,smsp__thread_inst_executed.sum,\
smsp__sass_inst_executed_op_local_ld.sum,smsp__sass_inst_executed_op_local_st.sum,\
smsp__sass_thread_inst_executed_op_ffma_pred_on.sum,smsp__sass_thread_inst_executed_op_fmul_pred_on.sum,\
smsp__sass_thread_inst_executed_op_fadd_pred_on.sum,smsp__cycles_active.avg,sm__cycles_elapsed.avg.per_second"
if has ncu; then
  for v in ${NCU_VARIANTS:-prop dec}; do
    echo "== [$(date -u +%T)] ncu kernel $v"
    timeout "${NCU_T:-200}" ncu --clock-control none --kernel-name regex:dqjax_closed_loop \
      --launch-skip 1 --launch-count 1 $NCU_SECTIONS -o "$W/ncu_$v" -f \
      python3 $(XLA=0 args "$v" 1) \
      --out "$W/ncu_run_$v.json" > "$W/ncu_$v.log" 2>&1
    echo "   rc=$?"; tail -3 "$W/ncu_$v.log"
    ncu --import "$W/ncu_$v.ncu-rep" --page details --csv > "$W/ncu_${v}_details.csv" 2>&1
    ncu --import "$W/ncu_$v.ncu-rep" --page raw --csv > "$W/ncu_${v}_raw.csv" 2>&1
    pack
  done
  # Two steps of the XLA path (11 kernels each on the H100, 2026-12-23), deep inside the scan.
  echo "== [$(date -u +%T)] ncu xla path"
  timeout "${NCU_T:-200}" ncu --clock-control none --launch-skip 1500 --launch-count 30 \
    --section SpeedOfLight --section LaunchStats -o "$W/ncu_xla" -f \
    python3 $COMMON --controllers proportional --kernels xla --repeats 1 \
    --out "$W/ncu_run_xla.json" > "$W/ncu_xla.log" 2>&1
  echo "   rc=$?"; tail -3 "$W/ncu_xla.log"
  ncu --import "$W/ncu_xla.ncu-rep" --page details --csv > "$W/ncu_xla_details.csv" 2>&1
  pack
fi
# Every kernel of the process with its duration (one metric: one pass each), for where a kernel
# rollout's time goes outside the fused kernel (the glue of the scan, the step-0 set-up).
if has timeline; then
  echo "== [$(date -u +%T)] ncu timeline prop"
  timeout "${NCU_T:-200}" ncu --clock-control none --metrics gpu__time_duration.sum --csv \
    --page raw python3 $(XLA=0 args prop 2) --out "$W/timeline_run.json" \
    > "$W/timeline_prop.csv" 2> "$W/timeline_prop.log"
  echo "   rc=$?"; tail -2 "$W/timeline_prop.log"; grep -c dqjax_closed_loop "$W/timeline_prop.csv"
  pack
fi
date -u | tee -a "$W/machine.txt"; pack
