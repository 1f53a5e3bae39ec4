"""What the Python binding adds to a 1 000-window call: `Localizer.localize`
called from Python (reading the array, releasing the GIL, building the
result dict) against the same Rust `localize_into` timed inside Rust on the
same values, alternated in one run (this VM's speed drifts).

    python python/bench.py [--backend cpu] [--windows 1000] [--runs 7]
"""
import argparse
import statistics
import time
from pathlib import Path

import numpy as np

import rlcnn

REPO = Path(__file__).resolve().parents[1]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--weights", default=str(REPO / "weights" / "rlcnn-case1.f16.safetensors"))
    ap.add_argument("--backend", default="cpu")
    ap.add_argument("--windows", type=int, default=1000)
    ap.add_argument("--runs", type=int, default=7)
    args = ap.parse_args()
    rng = np.random.default_rng(1)
    x = rng.normal(0.0, 0.5, size=(args.windows, 400, 6)).astype(np.float32)
    x[:, :, 2] += 9.81
    loc = rlcnn.Localizer(args.weights, backend=args.backend)
    loc.localize(x[:8])  # warm-up: buffers and first-use costs
    python_s, native_s = [], []
    for _ in range(args.runs):
        start = time.perf_counter()
        loc.localize(x)
        python_s.append(time.perf_counter() - start)
        native_s += loc._time_native(x, 1)
    p, n = statistics.median(python_s), statistics.median(native_s)
    print(f"rlcnn {rlcnn.__version__}, {loc.backend}")
    print(f"{args.windows} windows, {args.runs} runs each, alternated:")
    print(f"  from Python (Localizer.localize): median {p:.4f} s, min {min(python_s):.4f} s")
    print(f"  in Rust (localize_into):          median {n:.4f} s, min {min(native_s):.4f} s")
    print(f"  ratio of medians: {p / n:.4f} (binding overhead {100 * (p / n - 1):+.2f} %)")


if __name__ == "__main__":
    main()
