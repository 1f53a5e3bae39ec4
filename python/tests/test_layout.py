"""The Python module names groups and regions from the model's layout: a
2 x 3 BN-DCNN imported with a layout of its own (`rlcnn import --layout`)
answers with its group, the group's and region's names and three leaf
probabilities; the paper's layout reads as before.
"""
import json
import subprocess
from pathlib import Path

import numpy as np

import rlcnn
from test_rlcnn import WEIGHTS, rlcnn_binary, windows

LAYOUT_TOML = """name = "lab-port"

[[groups]]
name = "top"

[[groups.regions]]
name = "A1"
points = [{ name = "A1.1", x_mm = -3.0, y_mm = 2.0 }]

[[groups.regions]]
name = "A2"
points = [{ name = "A2.1", x_mm = 0.0, y_mm = 3.0 }]

[[groups.regions]]
name = "A3"
points = [{ name = "A3.1", x_mm = 3.0, y_mm = 2.0 }]

[[groups]]
name = "bottom"

[[groups.regions]]
name = "B1"
points = [{ name = "B1.1", x_mm = -3.0, y_mm = -2.0 }]

[[groups.regions]]
name = "B2"
points = [{ name = "B2.1", x_mm = 0.0, y_mm = -3.0 }]

[[groups.regions]]
name = "B3"
points = [{ name = "B3.1", x_mm = 3.0, y_mm = -2.0 }]
"""


def write_state_dict(path, tensors):
    """A safetensors file as `safetensors.torch.save_file` writes it (F32)."""
    header, blobs, offset = {}, [], 0
    for name in sorted(tensors):
        data = np.ascontiguousarray(tensors[name], dtype="<f4").tobytes()
        header[name] = {
            "dtype": "F32",
            "shape": list(tensors[name].shape),
            "data_offsets": [offset, offset + len(data)],
        }
        blobs.append(data)
        offset += len(data)
    text = json.dumps(header).encode()
    text += b" " * (-len(text) % 8)
    with open(path, "wb") as f:
        f.write(len(text).to_bytes(8, "little"))
        f.write(text)
        for blob in blobs:
            f.write(blob)


def bn_dcnn(regions, seed):
    """A BN-DCNN's tensors under rlcnn's names, ending in `regions` outputs."""
    rng = np.random.default_rng(seed)

    def normal(*shape, scale):
        return rng.normal(0.0, scale, size=shape).astype(np.float32)

    t = {
        "root.conv1.weight": normal(64, 1, 3, 3, scale=0.3),
        "root.conv1.bias": normal(64, scale=0.1),
        "root.conv2.weight": normal(64, 64, 3, 3, scale=0.05),
        "root.conv2.bias": normal(64, scale=0.1),
        "root.fc1.weight": normal(1024, 12800, scale=0.01),
        "root.fc1.bias": normal(1024, scale=0.1),
        "root.fc2.weight": normal(regions, 1024, scale=0.1),
        "root.fc2.bias": normal(regions, scale=0.1),
    }
    for bn in ("bn1", "bn2"):
        t[f"root.{bn}.weight"] = (1.0 + normal(64, scale=0.1)).astype(np.float32)
        t[f"root.{bn}.bias"] = normal(64, scale=0.1)
        t[f"root.{bn}.running_mean"] = normal(64, scale=0.1)
        t[f"root.{bn}.running_var"] = (1.0 + np.abs(normal(64, scale=0.2))).astype(np.float32)
    return t


def lab_weights(tmp_path):
    sd = tmp_path / "lab.torch.safetensors"
    write_state_dict(sd, bn_dcnn(6, 3))
    layout = tmp_path / "layout.toml"
    layout.write_text(LAYOUT_TOML)
    out = tmp_path / "lab.safetensors"
    run = subprocess.run(
        [rlcnn_binary(), "import", str(sd), "--out", str(out), "--layout", str(layout),
         "--normalization", "none"],
        capture_output=True, text=True,
    )
    assert run.returncode == 0, run.stderr
    return out


def test_another_layout_names_its_groups_and_regions(tmp_path):
    loc = rlcnn.Localizer(str(lab_weights(tmp_path)), backend="reference")
    layout = loc.layout
    assert layout["name"] == "lab-port"
    assert layout["group_names"] == ["top", "bottom"]
    assert layout["region_names"] == ["A1", "A2", "A3", "B1", "B2", "B3"]
    assert layout["shape"] == [3, 3]
    assert layout["groups"][1] == {"name": "bottom", "regions": ["B1", "B2", "B3"]}
    x = windows(12, 5) * 0.2
    x[7, 10, 1] = np.inf
    got = loc.localize(x)
    assert got["leaf_probs"].shape == (12, 3)
    for i in range(12):
        if i == 7:
            assert got["group"][i] == -1 and got["region_name"][i] == ""
            assert got["group_name"][i] == "" and np.isnan(got["leaf_probs"][i]).all()
            continue
        region, group = int(got["region"][i]), int(got["group"][i])
        assert 0 <= region < 6 and group == region // 3
        assert got["region_name"][i] == layout["region_names"][region]
        assert got["group_name"][i] == got["half"][i] == layout["group_names"][group]
        assert got["p_region"][i] == got["leaf_probs"][i, region - 3 * group]
        # Single-stage: the group's probability sums its regions'.
        assert abs(got["p_group"][i] - got["leaf_probs"][i].sum()) < 1e-5
    one = loc.localize(x[0])
    assert one["leaf_probs"].shape == (3,) and one["region_name"] == got["region_name"][0]
    assert one["group_name"] == got["group_name"][0]


def test_the_paper_layout_reads_as_before():
    loc = rlcnn.Localizer(str(WEIGHTS), backend="reference")
    layout = loc.layout
    assert layout["name"] == "paper" and layout["shape"] == [4, 4]
    assert layout["group_names"] == ["U", "L"]
    assert layout["region_names"] == [f"R{r}" for r in range(1, 9)]
    got = loc.localize(windows(6, 2))
    assert got["leaf_probs"].shape == (6, 4) and got["half"].dtype == np.dtype("<U1")
    for i in range(6):
        assert got["region_name"][i] == f"R{got['region'][i] + 1}"
        assert got["group"][i] == got["region"][i] // 4
        assert got["group_name"][i] == got["half"][i]
        p_upper = got["p_upper"][i]
        assert got["p_group"][i] == (p_upper if got["group"][i] == 0 else np.float32(1.0) - p_upper)
