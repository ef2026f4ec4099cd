#!/usr/bin/env bash
# Which program of the default loop compiles for minutes on the GPU (2026-12-24): the XLA path of
# the decoupled law at two batches, with the autotuner off, and one run with the HLO dumped (result:
# it is not the XLA path, 8.5-10.5 s, but the fused Pallas kernel; benchmarks/results/gpu_h100_2026-12-24c/).
# Run from the repository root on the device, .whl/ carried.
set -u
SITE=$(mktemp -d)
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade \
  --target "$SITE" .whl/*.whl && export PYTHONPATH="$SITE:$PWD" || exit 1
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false JAX_LOG_COMPILES=1
OUT=${OUT:-/tmp/gpu_probe}
mkdir -p "$OUT"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
probe() {  # limit, name, controller, batch, [XLA_FLAGS]
  local t=$1 name=$2 c=$3 b=$4 flags=${5:-}
  echo "== [$(date -u +%T)] $name: $c default loop, batch $b, XLA_FLAGS='$flags'"
  XLA_FLAGS="$flags" timeout "$t" python3 benchmarks/bench_rollout.py --batch "$b" --steps 20 \
    --backends dq --controllers "$c" --kernels xla --processes 0 --repeats 1 --loops default \
    --no-compile-time --out "$OUT/probe_$name.json" > "$OUT/probe_$name.log" 2>&1
  echo "   rc=$? $(date -u +%T)"
  grep -i "finished xla compilation\|slow\|first call" "$OUT/probe_$name.log" | cut -c1-300 | tail -8
}
for p in ${PROBES:-dec64k prop1m dec1m_noautotune dec1m_dump}; do
  case $p in
    dec64k) probe 100 dec64k decoupled 65536 ;;
    prop64k) probe 100 prop64k proportional 65536 ;;
    prop1m) probe 100 prop1m proportional 1048576 ;;
    dec1m) probe 300 dec1m decoupled 1048576 ;;
    dec1m_noautotune) probe 150 dec1m_noautotune decoupled 1048576 --xla_gpu_autotune_level=0 ;;
    dec1m_dump) probe 200 dec1m_dump decoupled 1048576 "--xla_dump_to=$OUT/dump --xla_dump_hlo_as_text" ;;
  esac
done
date -u
