#!/usr/bin/env bash
# Score a data set as a Slurm job array, one shard per task, then merge:
#
#   sbatch --array=1-16 --export=ALL,WEIGHTS=model.safetensors,DATA=/data/recordings,OUT=scores \
#     score-array.sbatch
#   rlcnn merge scores/part-*.csv --output scores.csv
#
# Task K of N scores bytes [(K-1)/N, K/N) of the inputs laid end to end
# (`--shard K/N`, cuts inside files), so the array must see the same inputs
# in every task. RLCNN (the binary) and RLCNN_SCORE_ARGS (more `score`
# options, e.g. `--backend cpu`) are optional.
#SBATCH --job-name=rlcnn-score
#SBATCH --array=1-4
#SBATCH --cpus-per-task=1
set -euo pipefail
: "${WEIGHTS:?set WEIGHTS to the weights file}" "${DATA:?set DATA to the inputs}" "${OUT:?set OUT to the parts folder}"
k="$SLURM_ARRAY_TASK_ID"
n="$SLURM_ARRAY_TASK_COUNT"
mkdir -p "$OUT"
# shellcheck disable=SC2086 # RLCNN_SCORE_ARGS is a list of options.
"${RLCNN:-rlcnn}" score --weights "$WEIGHTS" --input "$DATA" --shard "$k/$n" \
  --output "$OUT/part-$k.csv" -q ${RLCNN_SCORE_ARGS:-} || status=$?
# 3: some windows were rejected (each has a row with its reason): the part is whole.
case "${status:-0}" in
  0 | 3) exit 0 ;;
  *) exit "$status" ;;
esac
