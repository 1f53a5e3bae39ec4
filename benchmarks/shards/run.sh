#!/usr/bin/env bash
# The 2 GB recording set scored as 4 shards (`score --shard K/4`, cuts
# inside files) on this machine, one after another and two at a time, then
# merged (`rlcnn merge`), against one run over the same inputs; checks that
# the merged file equals the single run's byte for byte.
#
# usage: benchmarks/shards/run.sh RLCNN WEIGHTS DATA_DIR WORK_DIR
#   (DATA_DIR from `cargo run --release --example recording_set -- DIR 2100 7 1`)
set -euo pipefail
rlcnn="$1" weights="$2" data="$3" work="$4"
mkdir -p "$work"
args=(--weights "$weights" --input "$data" --backend cpu -q)
now() { date +%s.%N; }
secs() { python3 -c "print(f'{$2 - $1:.2f}')"; }
score() { "$rlcnn" score "${args[@]}" "$@" || [ $? -eq 3 ]; }

echo "machine: $(nproc) vCPU, $(awk '/MemTotal/ {printf "%.0f GiB", $2/1048576}' /proc/meminfo); $(du -sh "$data" | cut -f1) in $(ls "$data"/*.csv | wc -l) CSV files"
t0=$(now); score --output "$work/single.csv"; t1=$(now)
echo "single run: $(secs "$t0" "$t1") s"

rm -rf "$work/seq" "$work/par"; mkdir -p "$work/seq" "$work/par"
t0=$(now)
for k in 1 2 3 4; do
  s0=$(now); score --shard "$k/4" --output "$work/seq/part-$k.csv"; s1=$(now)
  echo "  shard $k/4 alone: $(secs "$s0" "$s1") s, $(($(wc -l <"$work/seq/part-$k.csv") - 1)) rows"
done
t1=$(now)
"$rlcnn" merge "$work"/seq/part-*.csv --output "$work/merged-seq.csv" -q; t2=$(now)
echo "4 shards one after another: $(secs "$t0" "$t1") s, merge $(secs "$t1" "$t2") s"
cmp "$work/single.csv" "$work/merged-seq.csv" && echo "  merged = single run, byte for byte"

t0=$(now)
for pair in "1 2" "3 4"; do
  for k in $pair; do score --shard "$k/4" --output "$work/par/part-$k.csv" & done
  wait
done
t1=$(now)
"$rlcnn" merge "$work"/par/part-*.csv --output "$work/merged-par.csv" -q; t2=$(now)
echo "4 shards two at a time: $(secs "$t0" "$t1") s, merge $(secs "$t1" "$t2") s"
cmp "$work/single.csv" "$work/merged-par.csv" && echo "  merged = single run, byte for byte"
echo "rows: $(($(wc -l <"$work/single.csv") - 1))"
