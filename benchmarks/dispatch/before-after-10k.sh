#!/usr/bin/env bash
# Throughput over 10 000 windows on lavapipe: before (d73882d) and after, alternating.
export XDG_RUNTIME_DIR=/tmp/xdg
W=/work/main/weights/rlcnn-case1.f16.safetensors
for rep in 1 2; do
  for cfg in "before 256" "after 256" "after 873"; do
    set -- $cfg
    start=$(date +%s.%N)
    /tmp/rlcnn-$1 score --weights $W --input /tmp/w10k.npy --output /tmp/ab-$1-$2.csv --backend gpu --adapter llvmpipe --max-batch $2 -q > /tmp/ab-$1-$2.out 2>&1
    rc=$?
    end=$(date +%s.%N)
    echo "rep $rep $1 max-batch $2 rc $rc seconds $(echo "$end - $start" | bc) windows/s $(echo "10000 / ($end - $start)" | bc -l | cut -c1-6)"
  done
done
cmp /tmp/ab-before-256.csv /tmp/ab-after-256.csv && echo "before and after 256: identical CSV" || echo "CSV differ"
