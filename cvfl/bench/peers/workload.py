"""The workload of ``cvfl bench peers``, written as data from cvfl's own run of the config.

:func:`peers_config` is the issue's workload as a cvfl config (FedAvg of sampled clients, MLP
784-64-64-10, one epoch of SGD, batch 10, lr 0.01, no momentum); :func:`build_workload` reads
what cvfl's run of it uses (:func:`cvfl.server.runner.prepare_run`): each vehicle's train indices
and labels, the test split its ``test_accuracy`` scores, the initial parameters, the clients each
round samples (:func:`~cvfl.bench.peers.algorithm.sampled_clients`) and each (round, client)
batch-order seed, ``derive_seed(seed, "train", round, client)`` as ``VehicleAgent.train`` draws it.
:func:`write_workload` saves them as ``workload.json`` and ``workload.npz``, which the plain
PyTorch loop and Flower's rows read (:mod:`cvfl.bench.peers.plain`), never cvfl's code.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from cvfl.core.config import Config, load_config

ALGORITHM = str(Path(__file__).with_name("algorithm.py")) + ":make_algorithm"
TRAINING = {"local_epochs": 1, "batch_size": 10, "lr": 0.01, "momentum": 0.0}


def peers_config(clients: int, per_round: int, rounds: int, seed: int, overrides: list[str] | None = None) -> Config:
    """Return the cvfl config of the workload (``overrides``: further ``--set`` items, after the workload's)."""
    sets = [f"run.algorithm={ALGORITHM}", f"run.clients_per_round={per_round}", "run.dataset=fmnist"]
    sets += [f"training.{key}={value}" for key, value in TRAINING.items()]
    # weighted FedAvg by the true sample counts, as every other row: cvfl's bound on claimed counts (a
    # defence, 3 × the round's median by default) would reweight a large shard
    sets += ["aggregation.claim_cap=0"]
    return load_config(None, sets + list(overrides or []), vehicles=clients, rounds=rounds, seed=seed)


def build_workload(config: Config) -> tuple[dict, dict[str, np.ndarray]]:
    """Return the workload's metadata and arrays, read from cvfl's set-up of ``config``."""
    # here, not at the top: the launch row's process needs only peers_config, and its start-up is measured
    from cvfl.bench.peers.algorithm import sampled_clients
    from cvfl.core.seeding import derive_seed
    from cvfl.learning.datasets import locate_dataset
    from cvfl.server.runner import prepare_run

    run, t = config.run, config.training
    if run.model != "mlp" or run.task or run.shift:
        raise ValueError("cvfl bench peers runs the built-in Fashion-MNIST MLP task without concept shift")
    setup = prepare_run(config)
    population = setup.population
    if population.num_groups != 1:
        raise ValueError(f"the workload scores one test split, the run has {population.num_groups}")
    arrays: dict[str, np.ndarray] = {
        "initial_params": np.asarray(setup.initial_params, dtype=np.float32),
        "test_indices": np.asarray(population.test_indices[0], dtype=np.int64),
        "test_labels": np.asarray(population.test_labels[0], dtype=np.int64),
        "sampled": np.stack(
            [sampled_clients(run.seed, r, run.vehicles, run.clients_per_round) for r in range(1, run.rounds + 1)]
        ),
        "train_seeds": np.array(
            [[derive_seed(run.seed, "train", r, k) for k in range(run.vehicles)] for r in range(1, run.rounds + 1)],
            dtype=np.int64,
        ),
    }
    for vehicle in population.vehicles:
        arrays[f"train_indices_{vehicle.vehicle_id}"] = np.asarray(vehicle.train_indices, dtype=np.int64)
        arrays[f"train_labels_{vehicle.vehicle_id}"] = np.asarray(vehicle.train_labels, dtype=np.int64)
    meta = {
        "clients": run.vehicles,
        "per_round": run.clients_per_round,
        "rounds": run.rounds,
        "seed": run.seed,
        "model": "mlp 784-64-64-10",
        "data_dir": str(locate_dataset(run.dataset, run.data_dir or None)),
        "training": {"local_epochs": t.local_epochs, "batch_size": t.batch_size, "lr": t.lr, "momentum": t.momentum},
        "samples": [int(v.num_samples) for v in population.vehicles],
    }
    return meta, arrays


def write_workload(config: Config, directory: str | Path) -> Path:
    """Write ``workload.json`` and ``workload.npz`` of ``config`` into ``directory``; return the directory."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    meta, arrays = build_workload(config)
    np.savez(directory / "workload.npz", **arrays)  # type: ignore[arg-type]  # numpy stubs: keywords of arrays
    (directory / "workload.json").write_text(json.dumps(meta, indent=1) + "\n")
    return directory
