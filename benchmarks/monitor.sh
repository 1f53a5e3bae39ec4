#!/usr/bin/env bash
# The real-time monitor's figures (BENCHMARKS.md, "The collision monitor"):
# a recording with a collision every 1.5 s ± 0.3 s (examples/recording_set),
# replayed into `rlcnn monitor` at real speed in 15-sample (10 ms) control
# periods on each backend, then as fast as possible for the push cost.
# Writes benchmarks/monitor/*.json and a log beside them.
#   benchmarks/monitor.sh [MEGABYTES_REAL_TIME=5] [MEGABYTES_FAST=30]
set -euo pipefail
cd "$(dirname "$0")/.."
mkdir -p -m 0700 /tmp/rlcnn-xdg
export XDG_RUNTIME_DIR=${XDG_RUNTIME_DIR:-/tmp/rlcnn-xdg}
cargo build --release -q --example recording_set
cargo build --release -q
data=$(mktemp -d)
trap 'rm -rf "$data"' EXIT
./target/release/examples/recording_set "$data/real-time" "${1:-5}" 1 6
./target/release/examples/recording_set "$data/fast" "${2:-30}" 1 5
out=benchmarks/monitor
mkdir -p "$out"
W=weights/rlcnn-case1.f16.safetensors
run() {
  local name=$1 set=$2
  shift 2
  echo "== $name: rlcnn monitor $* (nproc $(nproc), $(date -u +%FT%TZ))"
  ./target/release/rlcnn monitor "$data/$set" --weights "$W" --quiet --json "$out/$name.json" "$@" | tail -3
}
{
  run cpu-1thread real-time --backend cpu --threads 1
  run cpu-1thread-no-warm-up real-time --backend cpu --threads 1 --no-warm-up
  run cpu-2threads real-time --backend cpu --threads 2
  run cpu-1thread-int8 real-time --backend cpu --threads 1 --precision int8
  run lavapipe real-time --backend gpu --adapter llvmpipe --max-batch 1
  run reference real-time --backend reference --threads 1
  run cpu-1thread-fast-inline fast --backend cpu --threads 1 --pace fast
} 2>&1 | tee "$out/log.txt"
