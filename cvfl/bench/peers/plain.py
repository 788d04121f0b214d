"""The plain PyTorch row of ``cvfl bench peers``, and the computation every row shares.

numpy and torch only, never cvfl: Flower's rows run in a virtualenv of their own
(docs/performance.md) and load this file by path. Everything a row computes comes
from the workload files (``workload.json``, ``workload.npz``) that cvfl wrote from
its own run of the config, and the raw Fashion-MNIST IDX files:

- client k trains on its shard, ``features = uint8 pixels / 255`` as float32, with
  one epoch order per local epoch, ``torch.randperm(n, generator)`` where the
  generator is seeded with the workload's seed of (round, client);
- its update is Δ_k = float32(θ_k − θ);
- weighted FedAvg (eq. 1): m = float32(Σ_k (n_k / Σn) · float64(Δ_k)), accumulated in
  float64 in the round's sampled order, then θ' = float32(float64(θ) + float64(m));
- the test accuracy is one full-batch forward pass over the workload's test split.

Run as a script (``python plain.py WORKLOAD_DIR RESULT_JSON``) it is the reference
loop: it writes the accuracy curve and each round's end time.
"""

from __future__ import annotations

import gzip
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

IDX_IMAGES = {"train": "train-images-idx3-ubyte", "test": "t10k-images-idx3-ubyte"}


def read_images(directory: str | Path, split: str) -> np.ndarray:
    """Return the (N, 784) uint8 images of ``split`` from an IDX file (gzip-compressed or not) in ``directory``."""
    for name in (IDX_IMAGES[split] + ".gz", IDX_IMAGES[split]):
        path = Path(directory) / name
        if path.is_file():
            raw = path.read_bytes()
            data = gzip.decompress(raw) if raw[:2] == b"\x1f\x8b" else raw
            if data[:4] != b"\x00\x00\x08\x03":
                raise ValueError(f"{path}: not an IDX file of uint8 images")
            count = int.from_bytes(data[4:8], "big")
            return np.frombuffer(data, dtype=np.uint8, offset=16).reshape(count, 784)
    raise FileNotFoundError(f"no {IDX_IMAGES[split]}[.gz] in {directory}")


def features(images: np.ndarray, indices: np.ndarray) -> torch.Tensor:
    """Return the float32 features of ``images[indices]``: pixels / 255 (cvfl's ImageTask.features)."""
    rows = images[np.asarray(indices, dtype=np.int64)].reshape(-1, 784)
    return torch.from_numpy(rows.astype(np.float32) / np.float32(255.0))


def build_mlp(num_classes: int = 10) -> nn.Module:
    """Return the MLP 784-64-64-10 with ReLU (its parameters are loaded from the workload's initial vector)."""
    return nn.Sequential(
        nn.Flatten(),
        nn.Linear(784, 64),
        nn.ReLU(),
        nn.Linear(64, 64),
        nn.ReLU(),
        nn.Linear(64, num_classes),
    )


def get_flat(model: nn.Module) -> np.ndarray:
    """Return the model's parameters as one float32 vector (a copy)."""
    return torch.nn.utils.parameters_to_vector(model.parameters()).detach().numpy().copy()


def set_flat(model: nn.Module, flat: np.ndarray) -> None:
    """Load a flat float32 vector into the model's parameters."""
    torch.nn.utils.vector_to_parameters(torch.from_numpy(np.array(flat, dtype=np.float32)), model.parameters())


class Workload:
    """The workload files: each client's shard and labels, the test split, θ₀, the rounds' clients and seeds."""

    def __init__(self, directory: str | Path) -> None:
        directory = Path(directory)
        self.meta = json.loads((directory / "workload.json").read_text())
        with np.load(directory / "workload.npz") as arrays:
            self.arrays = {name: arrays[name] for name in arrays.files}
        self.clients = int(self.meta["clients"])
        self.rounds = int(self.meta["rounds"])
        self.initial = self.arrays["initial_params"].astype(np.float32)
        self.sampled = self.arrays["sampled"]  # (rounds, per_round) client ids, in aggregation order
        self.train_seeds = self.arrays["train_seeds"]  # (rounds, clients) batch-order seeds

    def shard(self, client: int) -> tuple[np.ndarray, np.ndarray]:
        """Return client ``client``'s train indices and labels."""
        return self.arrays[f"train_indices_{client}"], self.arrays[f"train_labels_{client}"]

    def test(self) -> tuple[np.ndarray, np.ndarray]:
        """Return the test indices and labels the accuracy is scored on."""
        return self.arrays["test_indices"], self.arrays["test_labels"]


def train_client(
    model: nn.Module, params: np.ndarray, x: torch.Tensor, y: torch.Tensor, seed: int, training: dict
) -> tuple[np.ndarray, float]:
    """Return Δ = float32(θ_local − θ) of ``training['local_epochs']`` epochs of mini-batch SGD from ``params``,
    and the mean training loss (cvfl's sgd_train, step for step)."""
    set_flat(model, params)
    generator = torch.Generator().manual_seed(int(seed))
    optimizer = torch.optim.SGD(model.parameters(), lr=training["lr"], momentum=training["momentum"])
    loss_fn = nn.CrossEntropyLoss()
    model.train()
    total, batches, n = 0.0, 0, y.shape[0]
    for _ in range(int(training["local_epochs"])):
        order = torch.randperm(n, generator=generator)
        for start in range(0, n, int(training["batch_size"])):
            batch = order[start : start + int(training["batch_size"])]
            optimizer.zero_grad(set_to_none=True)
            loss = loss_fn(model(x[batch]), y[batch])
            loss.backward()
            optimizer.step()
            total += loss.item()
            batches += 1
    return (get_flat(model) - params).astype(np.float32), total / max(batches, 1)


def fedavg_apply(params: np.ndarray, updates: list[tuple[np.ndarray, int]]) -> np.ndarray:
    """Return θ moved by the weighted FedAvg of ``updates`` [(Δ_k, n_k)] taken in the order given (eq. 1)."""
    total = sum(n for _, n in updates)
    mean = np.zeros(params.shape, dtype=np.float64)
    for delta, n in updates:
        mean += (n / total) * delta.astype(np.float64)
    return (params.astype(np.float64) + mean.astype(np.float32)).astype(np.float32)


@torch.no_grad()
def accuracy(model: nn.Module, params: np.ndarray, x: torch.Tensor, y: torch.Tensor) -> float:
    """Return the share of ``y`` the model with ``params`` predicts, one full-batch forward pass."""
    set_flat(model, params)
    model.eval()
    return float((model(x).argmax(dim=1) == y).float().mean())


class Shards:
    """A workload's data as tensors: every client's shard, and the test split."""

    def __init__(self, workload: Workload, data_dir: str | Path) -> None:
        train = read_images(data_dir, "train")
        self.train: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}
        for k in range(workload.clients):
            indices, labels = workload.shard(k)
            self.train[k] = (features(train, indices), torch.from_numpy(labels.astype(np.int64)))
        indices, labels = workload.test()
        self.test = (features(read_images(data_dir, "test"), indices), torch.from_numpy(labels.astype(np.int64)))


def run_reference(workload_dir: str | Path) -> dict:
    """Return the plain PyTorch loop's accuracy curve and timeline over the workload in ``workload_dir``."""
    workload = Workload(workload_dir)
    torch.set_num_threads(1)
    shards = Shards(workload, workload.meta["data_dir"])
    model = build_mlp()
    params = workload.initial
    curve, ends = [], []
    first_round_start = time.time()
    for r in range(workload.rounds):
        updates = []
        for k in workload.sampled[r]:
            x, y = shards.train[int(k)]
            delta, _ = train_client(
                model, params, x, y, int(workload.train_seeds[r, int(k)]), workload.meta["training"]
            )
            updates.append((delta, int(y.shape[0])))
        params = fedavg_apply(params, updates)
        curve.append(accuracy(model, params, *shards.test))
        ends.append(time.time())
    return {"accuracy": curve, "first_round_start": first_round_start, "round_ends": ends}


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit("usage: python plain.py WORKLOAD_DIR RESULT_JSON")
    Path(sys.argv[2]).write_text(json.dumps(run_reference(sys.argv[1])))
