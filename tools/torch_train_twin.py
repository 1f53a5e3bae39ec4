#!/usr/bin/env python3
"""The PyTorch twin of one rlcnn training step, timed on random windows.

Builds the root stage of the architecture rlcnn trains (paper Table 3 and
the six baselines, with rlcnn's layer sizes), and times forward, backward
and the optimizer step at a batch size, after warm-up, on the CPU. Prints
one JSON line whose `train_windows_per_s` is comparable with
`rlcnn bench --train --architecture A --batch B --json F`: the same
network, batch, loss and optimizer (AdamW with rlcnn's default learning
rate and weight decay).

Needs torch (CPU build) where it runs; nothing in rlcnn's tests runs it.

    python3 tools/torch_train_twin.py --architecture rl-cnn --batch 64 --threads 2
"""
import argparse
import json
import time

import torch
import torch.nn as nn
import torch.nn.functional as F

SAMPLES, AXES, HIDDEN = 400, 6, 30


def same_pool(x):
    """2x2/2 max pool; an odd last row or column pooled alone ('same')."""
    h, w = x.shape[-2:]
    return F.max_pool2d(F.pad(x, (0, (-w) % 2, 0, (-h) % 2), value=float("-inf")), 2, 2)


class Cnn(nn.Module):
    """conv-(BN)-ReLU-pool-dropout, conv-(BN)-ReLU-pool, dense layers."""

    def __init__(self, widths, batch_norm):
        super().__init__()
        self.conv1 = nn.Conv2d(1, 64, 3, padding=1)
        self.conv2 = nn.Conv2d(64, 64, 3, padding=1)
        self.bn1 = nn.BatchNorm2d(64) if batch_norm else nn.Identity()
        self.bn2 = nn.BatchNorm2d(64) if batch_norm else nn.Identity()
        self.drop = nn.Dropout(0.5)
        dims = [64 * 100 * 2] + widths
        self.fcs = nn.ModuleList(nn.Linear(a, b) for a, b in zip(dims[:-1], dims[1:]))

    def forward(self, x):
        x = same_pool(F.relu(self.bn1(self.conv1(x.unsqueeze(1)))))
        x = self.drop(x)
        x = same_pool(F.relu(self.bn2(self.conv2(x))))
        x = torch.flatten(x, 1)
        for i, fc in enumerate(self.fcs):
            x = fc(x)
            if i + 1 < len(self.fcs):
                x = F.relu(x)
        return x


class Rnn(nn.Module):
    """One recurrent layer (last hidden state of each direction) and a dense head."""

    def __init__(self, cell, bidirectional):
        super().__init__()
        kind = nn.LSTM if cell == "lstm" else nn.GRU
        self.rnn = kind(AXES, HIDDEN, batch_first=True, bidirectional=bidirectional)
        self.fc = nn.Linear(HIDDEN * (2 if bidirectional else 1), 8)

    def forward(self, x):
        _, h = self.rnn(x)
        if isinstance(h, tuple):
            h = h[0]
        return self.fc(torch.cat(list(h), dim=1))


def build(architecture):
    """The root stage and whether its head is the binary U/L logit."""
    if architecture == "rl-cnn":
        return Cnn([1024, 128, 1], True), True
    if architecture in ("dcnn", "bn-dcnn"):
        return Cnn([1024, 8], architecture == "bn-dcnn"), False
    cell = "lstm" if "lstm" in architecture else "gru"
    return Rnn(cell, architecture.startswith("bi-")), False


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--architecture", default="rl-cnn",
                    choices=["rl-cnn", "dcnn", "bn-dcnn", "lstm", "bi-lstm", "gru", "bi-gru"])
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--threads", type=int, default=0, help="0: PyTorch's default")
    a = ap.parse_args()
    if a.threads:
        torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    model, binary = build(a.architecture)
    recurrent = isinstance(model, Rnn)
    lr = 1e-2 if recurrent else 1e-4
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=1e-4)
    x = torch.rand(a.batch, SAMPLES, AXES)
    if binary:
        y = (torch.rand(a.batch) > 0.5).float()
    else:
        y = torch.randint(0, 8, (a.batch,))

    def step():
        opt.zero_grad()
        logits = model(x)
        if binary:
            loss = F.binary_cross_entropy_with_logits(logits.squeeze(1), y)
        else:
            loss = F.cross_entropy(logits, y)
        loss.backward()
        opt.step()

    model.train()
    for _ in range(a.warmup):
        step()
    t = time.perf_counter()
    for _ in range(a.steps):
        step()
    seconds = time.perf_counter() - t
    print(json.dumps({
        "peer": "pytorch-cpu", "torch": torch.__version__, "architecture": a.architecture,
        "threads": torch.get_num_threads(), "batch": a.batch, "steps": a.steps,
        "seconds": round(seconds, 3), "train_windows_per_s": round(a.steps * a.batch / seconds, 1),
    }))


if __name__ == "__main__":
    main()
