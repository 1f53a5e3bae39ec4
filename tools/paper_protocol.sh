#!/usr/bin/env bash
# The paper's whole protocol on one data set: 7 models x 5 cases x K repeats
# (Section 5.1: each cell the mean of five cross-validations), trained with
# the settings of RESULTS.md's Table 5 (the CNNs 8 epochs, AdamW lr 1e-4,
# batch 64, min-max inputs; the recurrent models the default 12 epochs,
# AdamW lr 1e-2, batch 16, standardized inputs), then every model evaluated
# on its case's zero-shot points (`rlcnn report OUT/eval/*.json` then
# writes the tables).
#
#   tools/paper_protocol.sh DATA OUT [REPEATS]
#
# DATA: a data set with the paper's five case presets (`rlcnn synth --out
# DATA --no-recordings`); OUT: where the weights (OUT/weights, large), the
# evaluations (OUT/eval) and the logs go. REPEATS defaults to 5.
# Resumable: a run whose weights exist is not trained again, so the script
# can be stopped and started again. Set RLCNN=path/to/rlcnn to pick the
# binary (default target/release/rlcnn) and THREADS to bound the cores.
set -euo pipefail
data=${1:?usage: tools/paper_protocol.sh DATA OUT [REPEATS]}
out=${2:?usage: tools/paper_protocol.sh DATA OUT [REPEATS]}
repeats=${3:-5}
rlcnn=${RLCNN:-target/release/rlcnn}
threads=${THREADS:-0}
mkdir -p "$out/weights" "$out/eval" "$out/logs"
models="rl-cnn bn-dcnn dcnn lstm bi-lstm gru bi-gru"
epochs_of() { case $1 in rl-cnn|bn-dcnn|dcnn) echo "--epochs 8" ;; *) echo "" ;; esac; }

# Repeat-major, so a stopped run leaves every cell with the same repeats.
for r in $(seq 1 "$repeats"); do
  for c in 1 2 3 4 5; do
    for m in $models; do
      name="$m-case$c-r$r"
      w="$out/weights/$name.f32.safetensors"
      [ -s "$w" ] && continue
      start=$(date +%s)
      # shellcheck disable=SC2046
      "$rlcnn" train --data "$data" --case "$c" --repeat "$r" --architecture "$m" \
        $(epochs_of "$m") --threads "$threads" --quiet --out "$w.part.safetensors" \
        > "$out/logs/$name.log" 2>&1
      mv "$w.part.safetensors" "$w"
      echo "$name $(( $(date +%s) - start )) s" >> "$out/logs/times.txt"
    done
  done
done

for w in "$out"/weights/*.f32.safetensors; do
  name=$(basename "$w" .f32.safetensors)
  "$rlcnn" eval --weights "$w" --data "$data" --backend cpu --json "$out/eval/$name.eval.json" \
    > "$out/logs/$name.eval.log" 2>&1
done
echo "evaluations in $out/eval"
