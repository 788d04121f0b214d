"""The plug-in algorithm ``cvfl bench peers`` runs in ``cvfl simulate`` and ``cvfl launch``: FedAvg over the
workload's sampled clients, as the plain PyTorch loop and Flower's rows run it.

Each round it samples ``run.clients_per_round`` of the ``run.vehicles`` vehicles uniformly without
replacement from the round's named stream of ``run.seed`` (:func:`sampled_clients`, which also writes
the workload's ``sampled`` array), in ascending id order. Each uploads its own update straight to the
MEC with no deadline, so the world and the radio never lose one; the MEC takes their weighted FedAvg
(eq. 1) in that order, as :class:`~cvfl.server.algorithms.vanilla.Vanilla` does. Run it with
``--algorithm cvfl/bench/peers/algorithm.py:make_algorithm``.
"""

from __future__ import annotations

import numpy as np

from cvfl.core.config import Config
from cvfl.core.seeding import rng
from cvfl.rounds.algorithm import AlgorithmState, RoundContext
from cvfl.rounds.messages import PlanInfo, RoundPlan, VehiclePlan
from cvfl.server.algorithms.vanilla import Vanilla

STREAM = "peers-sample"


def sampled_clients(seed: int, round_index: int, clients: int, per_round: int) -> np.ndarray:
    """Return the ``per_round`` client ids of round ``round_index`` (1 on), ascending: a uniform draw without
    replacement from the round's stream of ``seed``."""
    if not 1 <= per_round <= clients:
        raise ValueError(f"clients per round must be in 1..{clients}, got {per_round}")
    return np.sort(rng(seed, STREAM, round_index).choice(clients, size=per_round, replace=False)).astype(np.int64)


class PeersFedAvg(Vanilla):
    """FedAvg over ``run.clients_per_round`` sampled vehicles, each a direct uploader with no deadline."""

    name = "peers-fedavg"

    def plan(self, state: AlgorithmState, context: RoundContext) -> tuple[RoundPlan, PlanInfo]:
        run = self.config.run
        chosen = sampled_clients(run.seed, context.round_index, run.vehicles, run.clients_per_round)
        position = {int(v): i for i, v in enumerate(context.ids)}
        missing = [int(v) for v in chosen if int(v) not in position]
        if missing:  # the workload trains these: a round without them would be another computation
            raise RuntimeError(f"round {context.round_index}: sampled vehicles {missing} did not answer Step 1")
        blocks = self.config.radio.resource_blocks
        plans = tuple(
            VehiclePlan(
                vehicle_id=int(v),
                role="direct",
                model_version=0,
                resource_blocks=(i % blocks,),
                ready_s=float(context.actual_s[position[int(v)]]),
                arrival_s=float(context.actual_s[position[int(v)]]),
            )
            for i, v in enumerate(chosen)
        )
        return RoundPlan(context.round_index, plans), PlanInfo()


def make_algorithm(config: Config) -> PeersFedAvg:
    """Return the algorithm ``run.algorithm`` names."""
    return PeersFedAvg(config)
