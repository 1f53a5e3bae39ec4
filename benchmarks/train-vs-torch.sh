#!/usr/bin/env bash
# One stage's training step, rlcnn beside its PyTorch twin, in one run:
# for each architecture, `rlcnn bench --train` then tools/torch_train_twin.py
# (the same network, batch and optimizer), alternating twice.
#
#   benchmarks/train-vs-torch.sh OUT_DIR [RLCNN_BINARY] [PYTHON_WITH_TORCH]
#
# Environment: THREADS (2), STEPS (10).
set -euo pipefail
out=${1:?usage: benchmarks/train-vs-torch.sh OUT_DIR [RLCNN_BINARY] [PYTHON]}
bin=${2:-target/release/rlcnn}
py=${3:-python3}
threads=${THREADS:-2}
steps=${STEPS:-10}
here="$(cd "$(dirname "$0")/.." && pwd)"
mkdir -p "$out"
for spec in "rl-cnn 64" "bn-dcnn 64" "dcnn 64" "lstm 16" "bi-lstm 16" "gru 16" "bi-gru 16"; do
  set -- $spec
  for pass in 1 2; do
    "$bin" bench --train --architecture "$1" --batch "$2" --threads "$threads" --steps "$steps" \
      --json "$out/$1-rlcnn-$pass.json" > "$out/$1-rlcnn-$pass.txt"
    "$py" "$here/tools/torch_train_twin.py" --architecture "$1" --batch "$2" --threads "$threads" \
      --steps "$steps" > "$out/$1-torch-$pass.json"
    ours=$(grep -o '"train_windows_per_s": [0-9.]*' "$out/$1-rlcnn-$pass.json" | awk '{print $2}')
    theirs=$(grep -o '"train_windows_per_s": [0-9.]*' "$out/$1-torch-$pass.json" | awk '{print $2}')
    awk -v a="$1" -v p="$pass" -v o="$ours" -v t="$theirs" \
      'BEGIN { printf "%-8s pass %d: rlcnn %8.1f windows/s, PyTorch %8.1f, ratio %.2f\n", a, p, o, t, o / t }'
  done
done
