"""Flower's side of ``cvfl bench peers``: a ServerApp and a ClientApp running the workload's FedAvg.

This file runs in Flower's own virtualenv (docs/performance.md), never with cvfl: it imports
numpy, torch and flwr, and loads the computation every row shares, ``plain.py``, by path. Both of
Flower's engines run it: the simulation engine (``simulate.py``, Ray) and the deployment engine
(``flwr run`` of this directory, a Flower app project, against a SuperLink and one SuperNode per
client). Where the files are comes from the run config (deployment) or the environment (simulation):
``workload`` (the workload's directory), ``plain`` (plain.py) and ``result`` (the JSON to write).

The strategy is Flower's FedAvg with two methods replaced: ``configure_train`` sends round r's model
to the nodes of the workload's sampled clients of round r (each node says its ``partition-id`` once,
in a query before round 1), and ``aggregate_train`` takes the weighted FedAvg of their updates in
that order, ``plain.fedavg_apply``, the arithmetic of every other row. The test accuracy is the
server-side evaluation Flower runs after each round (``evaluate_fn``); clients evaluate nothing.
"""

from __future__ import annotations

import importlib.util
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from flwr.app import ArrayRecord, ConfigRecord, Context, Message, MessageType, MetricRecord, RecordDict
from flwr.clientapp import ClientApp
from flwr.serverapp import Grid, ServerApp
from flwr.serverapp.strategy import FedAvg

_CACHE: dict[str, Any] = {}


def _setting(run_config: dict, key: str) -> str:
    value = run_config.get(key) or os.environ.get(f"CVFL_PEERS_{key.upper()}", "")
    if not value:
        raise RuntimeError(f"cvfl bench peers: no {key!r} in the run config or $CVFL_PEERS_{key.upper()}")
    return str(value)


def _plain(path: str) -> Any:
    """Return the shared computation, plain.py, loaded by path (once per process)."""
    if "plain" not in _CACHE:
        spec = importlib.util.spec_from_file_location("cvfl_peers_plain", path)
        if spec is None or spec.loader is None:
            raise RuntimeError(f"cannot load {path}")
        module = importlib.util.module_from_spec(spec)
        sys.modules["cvfl_peers_plain"] = module
        spec.loader.exec_module(module)
        _CACHE["plain"] = module
    return _CACHE["plain"]


def _client_state(context: Context) -> tuple[Any, Any, Any, int]:
    """Return (plain, workload, model, partition id) of this node, loaded once per process."""
    if "workload" not in _CACHE:
        import torch

        torch.set_num_threads(1)
        plain = _plain(_setting(context.run_config, "plain"))
        _CACHE["workload"] = plain.Workload(_setting(context.run_config, "workload"))
        _CACHE["model"] = plain.build_mlp()
        _CACHE["shards"] = {}
    return _CACHE["plain"], _CACHE["workload"], _CACHE["model"], int(context.node_config["partition-id"])


def _shard(plain: Any, workload: Any, client: int) -> tuple[Any, Any]:
    import torch

    shards = _CACHE["shards"]
    if client not in shards:
        if "train_images" not in _CACHE:
            _CACHE["train_images"] = plain.read_images(workload.meta["data_dir"], "train")
        indices, labels = workload.shard(client)
        shards[client] = (plain.features(_CACHE["train_images"], indices), torch.from_numpy(labels.astype(np.int64)))
    return shards[client]


clientapp = ClientApp()


@clientapp.query()
def query(msg: Message, context: Context) -> Message:
    """Say which of the workload's clients this node is (torch is imported only by the processes that train)."""
    return Message(
        RecordDict({"metrics": MetricRecord({"partition-id": int(context.node_config["partition-id"])})}), reply_to=msg
    )


@clientapp.train()
def train(msg: Message, context: Context) -> Message:
    """Train the workload's client of this node one round from the model received; reply Δ and its sample count."""
    plain, workload, model, client = _client_state(context)
    round_index = int(msg.content["config"]["server-round"])
    params = msg.content["arrays"].to_numpy_ndarrays()[0].astype(np.float32)
    x, y = _shard(plain, workload, client)
    seed = int(workload.train_seeds[round_index - 1, client])
    delta, loss = plain.train_client(model, params, x, y, seed, workload.meta["training"])
    metrics = MetricRecord({"num-examples": int(y.shape[0]), "train-loss": float(loss), "partition-id": client})
    return Message(RecordDict({"arrays": ArrayRecord([delta]), "metrics": metrics}), reply_to=msg)


class WorkloadFedAvg(FedAvg):
    """Flower's FedAvg sending each round to the workload's sampled clients, aggregating as every row does."""

    def __init__(self, plain: Any, workload: Any, node_of: dict[int, int]) -> None:
        super().__init__(fraction_evaluate=0.0, min_available_nodes=workload.clients)
        self.plain, self.workload, self.node_of = plain, workload, node_of
        self.client_of = {node: client for client, node in node_of.items()}
        self.params = workload.initial

    def configure_train(
        self, server_round: int, arrays: ArrayRecord, config: ConfigRecord, grid: Grid
    ) -> list[Message]:
        config["server-round"] = server_round
        record = RecordDict({"arrays": arrays, "config": config})
        clients = [int(k) for k in self.workload.sampled[server_round - 1]]
        return [Message(record, dst_node_id=self.node_of[k], message_type=MessageType.TRAIN) for k in clients]

    def aggregate_train(self, server_round: int, replies: Any) -> tuple[ArrayRecord | None, MetricRecord | None]:
        replies = list(replies)
        failed = [m for m in replies if m.has_error()]
        if failed or len(replies) != len(self.workload.sampled[server_round - 1]):
            raise RuntimeError(f"round {server_round}: {len(replies)} replies, {len(failed)} failed")
        by_client = {self.client_of[m.metadata.src_node_id]: m.content for m in replies}
        updates = [
            (by_client[int(k)]["arrays"].to_numpy_ndarrays()[0], int(by_client[int(k)]["metrics"]["num-examples"]))
            for k in self.workload.sampled[server_round - 1]  # the sampled order: ascending client ids
        ]
        self.params = self.plain.fedavg_apply(self.params, updates)
        return ArrayRecord([self.params]), None


def _partitions(grid: Grid, clients: int, timeout_s: float) -> tuple[dict[int, int], float]:
    """Return the node of each client, once all ``clients`` nodes are connected, and the seconds asking took.

    Each node is asked its ``partition-id`` (a QUERY message: its SuperNode starts a ClientApp process for it),
    as many nodes at a time as there are cores, so that the question does not starve the machine. This is the
    harness's question, which a Flower run would not ask: its time is left out of Flower's start-up.
    """
    deadline = time.monotonic() + timeout_s
    while len(list(grid.get_node_ids())) < clients:
        if time.monotonic() > deadline:
            raise RuntimeError(f"only {len(list(grid.get_node_ids()))} of {clients} nodes connected")
        time.sleep(0.1)
    asked = time.time()
    nodes, node_of, batch = sorted(grid.get_node_ids()), {}, max(1, os.cpu_count() or 1)
    for first in range(0, len(nodes), batch):
        messages = [
            Message(RecordDict(), dst_node_id=n, message_type=MessageType.QUERY) for n in nodes[first : first + batch]
        ]
        for reply in grid.send_and_receive(messages, timeout=max(1.0, deadline - time.monotonic())):
            if not reply.has_error():
                node_of[int(reply.content["metrics"]["partition-id"])] = reply.metadata.src_node_id
    if sorted(node_of) != list(range(clients)):
        raise RuntimeError(f"nodes of clients {sorted(node_of)} answered, expected 0..{clients - 1}")
    return node_of, time.time() - asked


serverapp = ServerApp()


@serverapp.main()
def main(grid: Grid, context: Context) -> None:
    """Run the workload's rounds; write the accuracy curve and the rounds' end times to ``result``."""
    import torch

    torch.set_num_threads(1)
    plain = _plain(_setting(context.run_config, "plain"))
    workload = plain.Workload(_setting(context.run_config, "workload"))
    model = plain.build_mlp()
    indices, labels = workload.test()
    test_x = plain.features(plain.read_images(workload.meta["data_dir"], "test"), indices)
    test_y = torch.from_numpy(labels.astype(np.int64))
    node_of, asking_s = _partitions(grid, workload.clients, float(os.environ.get("CVFL_PEERS_TIMEOUT", "3600")))
    strategy = WorkloadFedAvg(plain, workload, node_of)
    curve: list[float] = []
    ends: list[float] = []
    started: list[float] = []

    def evaluate(server_round: int, arrays: ArrayRecord) -> MetricRecord:
        if server_round == 0:
            started.append(time.time())  # round 1 begins now
            return MetricRecord({})
        curve.append(plain.accuracy(model, strategy.params, test_x, test_y))
        ends.append(time.time())
        return MetricRecord({"accuracy": curve[-1]})

    strategy.start(grid, ArrayRecord([workload.initial]), num_rounds=workload.rounds, evaluate_fn=evaluate)
    result = {
        "accuracy": curve,
        "first_round_start": started[0],
        "round_ends": ends,
        "n_lost": 0,
        "harness_s": asking_s,  # the partition query: left out of the start-up
    }
    Path(_setting(context.run_config, "result")).write_text(json.dumps(result))
