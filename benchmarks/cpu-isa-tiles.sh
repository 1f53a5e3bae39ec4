#!/usr/bin/env bash
# The per-ISA register tiles before and after, f32, at batch 1, 64 and 512,
# each ISA with its own FMA ceiling, timed between ONNX Runtime passes:
#
#   PY=/path/to/venv/bin/python side_by_side.sh \
#       weights/rlcnn-case1.f16.safetensors -- \
#       benchmarks/cpu-isa-tiles.sh OUT_DIR BEFORE_BIN AFTER_BIN
#
# (side_by_side.sh: see benchmarks/cpu-vs-ort.sh.) Each call writes
# OUT_DIR/passN/{before,after}-{avx512,avx2}.json and .txt; the two
# binaries alternate within the pass, AVX-512 then AVX2.
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:?usage: cpu-isa-tiles.sh OUT_DIR BEFORE_BIN AFTER_BIN}
before=${2:?before binary}
after=${3:?after binary}
mkdir -p "$out"
n=1
while [ -e "$out/pass$n" ]; do n=$((n + 1)); done
d="$out/pass$n"
mkdir -p "$d"
w=${WEIGHTS:-weights/rlcnn-case1.f16.safetensors}
for isa in avx512 avx2; do
  for which in before after; do
    bin=$before
    [ "$which" = after ] && bin=$after
    echo "-- $which $isa (load average $(cut -d' ' -f1-3 /proc/loadavg))"
    "$bin" bench --weights "$w" --backend cpu --precision f32 --cpu-isa "$isa" \
      --runs 200 --warmup 20 --batches 1,64,512 --budget-s 4 \
      --json "$d/$which-$isa.json" 2>/dev/null | tee "$d/$which-$isa.txt"
  done
done
