#!/usr/bin/env bash
# Stand-in recordings for the lab recipe (README "Training on your own rig"):
# what a lab brings to `rlcnn dataset build`, in the shape of
# examples/lab/layout.toml (2 groups x 3 regions x 6 points), made with the
# synthetic generator because the recipe needs recordings nobody has to
# download. Each point's trials are one continuous CSV recording (several
# collisions, 0.8 s apart), and labels.csv names each collision's recording,
# its onset in seconds from the recording's first sample, the point, the trial and an
# operator column a lab might keep.
#
#   examples/lab/make-recordings.sh OUT [TRIALS_PER_POINT]
#
# writes OUT/recordings/*.csv, OUT/labels.csv and OUT/layout.toml. Set RLCNN
# to the rlcnn binary (default: rlcnn on PATH).
set -euo pipefail
out=${1:?usage: examples/lab/make-recordings.sh OUT [TRIALS_PER_POINT]}
trials=${2:-3}
rlcnn=${RLCNN:-rlcnn}
here=$(cd "$(dirname "$0")" && pwd)
synth="$out/.synth"
"$rlcnn" synth --out "$synth" --trials-per-point "$trials" --seed 7 > /dev/null 2>&1
mkdir -p "$out/recordings"
cp "$here/layout.toml" "$out/layout.toml"
# The paper's regions R1-R3 stand in for the lab's T1-T3, R6-R8 for B1-B3.
awk -F, -v src="$synth" -v out="$out" '
  function region_of(p,   parts) {
    if (p ~ /^[0-9]+$/) return int(p / 6) + 1
    split(substr(p, 2), parts, "."); return parts[1] + 0
  }
  function radial_of(p,   parts) {
    if (p ~ /^[0-9]+$/) return p % 6 + 1
    split(p, parts, "."); return parts[2] + 0
  }
  NR == 1 { for (i = 1; i <= NF; i++) col[$i] = i; print "recording,onset_s,point,trial,operator" > (out "/labels.csv"); next }
  {
    r = region_of($col["point"]); j = radial_of($col["point"])
    if (r <= 3) name = "T" r; else if (r >= 6) name = "B" (r - 5); else next
    point = name "-" j
    k = seen[point]++
    offset_s = k * 0.8
    rec = "recordings/" point ".csv"
    # Append this trial to the point recording, shifted in time (the
    # recording column is relative to the folder of the synthetic set).
    file = src "/" $col["recording"]; line = 0
    while ((getline row < file) > 0) {
      if (line++ == 0) { if (k == 0) print row > (out "/" rec); continue }
      n = split(row, f, ",")
      f[1] = sprintf("%.9f", f[1] + offset_s)
      s = f[1]; for (i = 2; i <= n; i++) s = s "," f[i]
      print s > (out "/" rec)
    }
    close(file)
    printf "%s,%.6f,%s,%d,demo\n", rec, offset_s + $col["onset_sample"] / 1500, point, k + 1 > (out "/labels.csv")
  }
' "$synth/labels.csv"
rm -rf "$synth"
echo "wrote $(($(wc -l < "$out/labels.csv") - 1)) labelled collisions in $(ls "$out/recordings" | wc -l) recordings under $out"
