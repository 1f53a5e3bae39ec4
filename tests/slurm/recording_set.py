"""Writes uneven CSV recordings with fixed-width rows, so that the byte
offsets of `--shard K/N`'s cuts are known before writing, and puts a
collision across each cut (its onset shortly before the cut's row, its
window after it). Prints the onsets that straddle a cut, as FILE,SAMPLE.

usage: recording_set.py OUT_DIR SHARDS
"""
import math
import os
import random
import sys

RATE_HZ = 1500.0
HEADER = "t,ax,ay,az,gx,gy,gz\n"
# Uneven lengths, in samples: one file holds more than a shard's share.
LENGTHS = [52_000, 9_000, 31_000, 4_500]


def row(t, v):
    # 13 + 6 × 9 bytes plus the newline, whatever the values (|v| < 10).
    return "%012.6f," % t + ",".join("%+.5f" % x for x in v) + "\n"


def main():
    out, shards = sys.argv[1], int(sys.argv[2])
    os.makedirs(out, exist_ok=True)
    row_bytes = len(row(0.0, [0.0] * 6))
    sizes = [len(HEADER) + n * row_bytes for n in LENGTHS]
    total = sum(sizes)
    cuts = [math.ceil(total * k / shards) for k in range(1, shards)]
    straddling = {i: [] for i in range(len(LENGTHS))}
    offset = 0
    for i, size in enumerate(sizes):
        for cut in cuts:
            if offset < cut < offset + size:
                cut_row = max(0, (cut - offset - len(HEADER)) // row_bytes)
                straddling[i].append(cut_row - 120)
        offset += size
    rng = random.Random(7)
    for i, n in enumerate(LENGTHS):
        onsets = sorted(set(range(900, n - 500, 1700)) | set(straddling[i]))
        # Keep one window between collisions (the detector's refractory period).
        kept = []
        for o in onsets:
            if o in straddling[i]:
                kept = [k for k in kept if abs(k - o) > 450]
                kept.append(o)
            elif all(abs(k - o) > 450 for k in kept):
                kept.append(o)
        kept.sort()
        with open(os.path.join(out, "rec-%d.csv" % i), "w") as f:
            f.write(HEADER)
            for t in range(n):
                v = [rng.gauss(0.0, 0.02) for _ in range(6)]
                v[2] += 9.81
                for k, o in enumerate(kept):
                    if 0 <= t - o < 600:
                        dt = (t - o) / RATE_HZ
                        env = 3.0 * math.exp(-dt / 0.03)
                        v[0] += env * math.sin(2 * math.pi * 120.0 * dt + 0.3 * k)
                        v[1] += 0.5 * env * math.sin(2 * math.pi * 45.0 * dt)
                        v[4] += 0.8 * env * math.sin(2 * math.pi * 60.0 * dt)
                f.write(row(t / RATE_HZ, v))
        for o in straddling[i]:
            print("rec-%d.csv,%d" % (i, o))
        assert os.path.getsize(os.path.join(out, "rec-%d.csv" % i)) == sizes[i]


main()
