#!/usr/bin/env python3
"""Runs rlcnn's exported ONNX graphs in ONNX Runtime: the outside numerical
reference of tests/onnx_interop.rs. Needs only onnxruntime and numpy.

    python3 tools/onnx_run.py --model-dir DIR --windows WINDOWS.npy --out OUT_DIR

Runs every DIR/*.onnx on every window of WINDOWS.npy ([N, 400, 6], f32) and
writes OUT_DIR/<stage>.logits.npy and OUT_DIR/<stage>.probabilities.npy
([N, outputs], f32), plus OUT_DIR/versions.txt. Exit status: 0 ok, 2 bad
input (no graphs, wrong window shape).
"""
import argparse
import os
import sys

import numpy as np
import onnxruntime as ort


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--model-dir", required=True)
    ap.add_argument("--windows", required=True)
    ap.add_argument("--out", required=True)
    a = ap.parse_args()
    x = np.load(a.windows).astype(np.float32)
    if x.ndim != 3 or x.shape[1:] != (400, 6):
        print(f"{a.windows}: shape {x.shape}, expected [N, 400, 6]", file=sys.stderr)
        return 2
    graphs = sorted(f for f in os.listdir(a.model_dir) if f.endswith(".onnx"))
    if not graphs:
        print(f"{a.model_dir}: no .onnx files", file=sys.stderr)
        return 2
    os.makedirs(a.out, exist_ok=True)
    options = ort.SessionOptions()
    # Sequential, single-threaded: the reference must not depend on the
    # machine's core count.
    options.intra_op_num_threads = 1
    options.inter_op_num_threads = 1
    for g in graphs:
        stage = g[: -len(".onnx")]
        session = ort.InferenceSession(
            os.path.join(a.model_dir, g), options, providers=["CPUExecutionProvider"]
        )
        logits, probabilities = session.run(["logits", "probabilities"], {"window": x})
        np.save(os.path.join(a.out, f"{stage}.logits.npy"), logits.astype(np.float32))
        np.save(
            os.path.join(a.out, f"{stage}.probabilities.npy"),
            probabilities.astype(np.float32),
        )
    with open(os.path.join(a.out, "versions.txt"), "w") as f:
        f.write(f"onnxruntime {ort.__version__}\nnumpy {np.__version__}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
