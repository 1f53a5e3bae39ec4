#!/usr/bin/env python3
"""Dumps Keras 3 weights (.weights.h5 or .keras) into one safetensors file
that `rlcnn import` reads. Needs only h5py and numpy (not Keras).

    python3 tools/keras_weights.py [STAGE=]MODEL [STAGE=MODEL ...] --out DUMP.safetensors

STAGE is root (the default), upper or lower: RL-CNN is three Keras models,
the root and the leaves for R1-R4 (upper) and R5-R8 (lower):

    python3 tools/keras_weights.py root=root.keras upper=upper.keras lower=lower.keras --out rlcnn.keras.safetensors
    rlcnn import rlcnn.keras.safetensors --out rlcnn.safetensors --normalization minmax --fit-normalization train.npy

Each HDF5 dataset is written under its path with the stage in front
(`root/layers/conv2d/vars/0`), as float32, in Keras' own layout: the
conversion to rlcnn's layout (HWIO -> OIHW kernels, [in, out] -> [out, in]
dense kernels, NHWC flatten order, Keras' gate orders) is rlcnn's, in
src/interop/keras.rs. Keras 3 names each layer's group after its class and
its place among the model's layers of that class (dense, dense_1, ...),
whatever the layer was named, so the paths keep model order. From a .keras
file the dump also records the batch norms' epsilon (`bn_eps`) from the
model's config; a bare .weights.h5 has no config, so rlcnn assumes Keras'
default epsilon 1e-3, and says so.

Exit status: 0 written; 2 unusable input (unreadable file, no weights,
epsilons that differ).
"""
import argparse
import io
import json
import struct
import sys
import zipfile

import h5py
import numpy as np

STAGES = ("root", "upper", "lower")


def open_model(path):
    """The HDF5 weights and, for a .keras archive, its config."""
    if zipfile.is_zipfile(path):
        with zipfile.ZipFile(path) as z:
            names = z.namelist()
            if "model.weights.h5" not in names:
                raise ValueError(f"{path}: a zip without model.weights.h5 (not a Keras 3 .keras file)")
            weights = io.BytesIO(z.read("model.weights.h5"))
            config = json.loads(z.read("config.json")) if "config.json" in names else None
        return h5py.File(weights, "r"), config
    return h5py.File(path, "r"), None


def config_layers(config):
    """(class_name, config) of each layer, in model order."""
    if not config:
        return []
    layers = config.get("config", {}).get("layers", [])
    return [(l.get("class_name"), l.get("config", {})) for l in layers]


def dump_stage(stage, path, tensors, metadata):
    h5, config = open_model(path)
    with h5:
        found = []

        def visit(name, obj):
            # Optimizer state and anything not under layers/ is not weights.
            if isinstance(obj, h5py.Dataset) and name.startswith("layers/") and "/vars/" in name:
                found.append((name, np.asarray(obj, dtype=np.float32)))

        h5.visititems(visit)
    if not found:
        raise ValueError(f"{path}: no layer weights under layers/ (a Keras 3 weights file?)")
    for name, value in found:
        tensors[f"{stage}/{name}"] = value
    layers = config_layers(config)
    if layers:
        eps = {c.get("epsilon") for k, c in layers if k == "BatchNormalization"}
        eps.discard(None)
        if len(eps) > 1:
            raise ValueError(f"{path}: batch norms with different epsilons {sorted(eps)}; rlcnn files have one")
        if eps:
            value = repr(float(eps.pop()))
            if metadata.get("bn_eps", value) != value:
                raise ValueError(f"{path}: batch-norm epsilon {value} differs from another stage's {metadata['bn_eps']}")
            metadata["bn_eps"] = value
    try:
        import keras  # noqa: F401  (only to record the version, if present)
        metadata.setdefault("keras_version", keras.__version__)
    except Exception:
        pass


def write_safetensors(path, tensors, metadata):
    """safetensors: 8-byte header length, JSON header, then the raw data."""
    header = {"__metadata__": metadata}
    offset = 0
    blobs = []
    for name in sorted(tensors):
        data = np.ascontiguousarray(tensors[name], dtype="<f4").tobytes()
        header[name] = {
            "dtype": "F32",
            "shape": list(tensors[name].shape),
            "data_offsets": [offset, offset + len(data)],
        }
        offset += len(data)
        blobs.append(data)
    text = json.dumps(header, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 8)
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(text)))
        f.write(text)
        for b in blobs:
            f.write(b)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("models", nargs="+", help="[STAGE=]MODEL.keras or .weights.h5")
    ap.add_argument("--out", required=True)
    a = ap.parse_args()
    tensors, metadata = {}, {"source": "keras"}
    try:
        for spec in a.models:
            stage, _, path = spec.rpartition("=")
            stage = stage or "root"
            if stage not in STAGES:
                raise ValueError(f"{spec}: stage {stage!r}, expected one of {', '.join(STAGES)}")
            dump_stage(stage, path, tensors, metadata)
    except (OSError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    write_safetensors(a.out, tensors, metadata)
    print(f"wrote {a.out}: {len(tensors)} arrays from {len(a.models)} model(s)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
