"""``cvfl simulate``: the round engine with every vehicle called in-process.

The same :class:`~cvfl.server.engine.RoundEngine`, the same algorithm and the
same :class:`~cvfl.vehicle.agent.VehicleAgent` run here as in the networked
deployment, and a round is settled by the same function
(:func:`cvfl.rounds.settlement.settle`); only the transport differs (direct
calls instead of gRPC).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch

from cvfl.core.config import Config
from cvfl.learning.attacks import attack_of
from cvfl.rounds.algorithm import Algorithm
from cvfl.rounds.heads import head_upload
from cvfl.rounds.messages import Feedback, RoundOutcome, RoundPlan, Upload
from cvfl.rounds.settlement import member_on_time, settle
from cvfl.server.engine import RoundEngine
from cvfl.server.outputs import Mode, RunOutputs
from cvfl.server.runner import RunSetup, build_engine, prepare_run, run_engine
from cvfl.server.tracking import Plot
from cvfl.vehicle.agent import VehicleAgent


class LocalFleet:
    """A fleet whose vehicles are :class:`VehicleAgent` objects in this process."""

    def __init__(self, agents: Sequence[VehicleAgent], model: torch.nn.Module, algorithm: Algorithm) -> None:
        self.agents = list(agents)
        self.model = model  # one workspace model, loaded with each vehicle's parameters in turn
        self.algorithm = algorithm  # its head tier is what a cluster-head runs

    def feedback(self, round_index: int, versions: Sequence[np.ndarray]) -> list[Feedback]:
        return [
            Feedback(
                vehicle_id=a.vehicle_id,
                num_samples=a.num_samples,
                label_histogram=a.label_histogram,
                batch_seconds=a.batch_seconds,
                preferences=a.evaluate(self.model, versions),
                losses=a.losses(self.model, versions),
            )
            for a in self.agents
        ]

    def execute(self, plan: RoundPlan, versions: Sequence[np.ndarray]) -> RoundOutcome:
        trained = {
            p.vehicle_id: self.agents[p.vehicle_id].train(
                self.model, versions[p.model_version], p.model_version, plan.round_index
            )
            for p in plan.vehicles
        }
        by_id = plan.by_id()
        uploads = {}
        for p in plan.vehicles:
            update, loss = trained[p.vehicle_id]
            if p.role in ("direct", "raw"):
                uploads[p.vehicle_id] = Upload(p.vehicle_id, update, (p.vehicle_id,), {p.vehicle_id: loss})
            elif p.role == "head":
                # The head's V2V service: a member's update counts only if it arrives in time.
                on_time = {m: trained[m][0] for m in p.members if member_on_time(by_id[m])}
                members = self.agents[p.vehicle_id].as_head(on_time, plan.round_index)
                # each update weighted by its vehicle's bounded claim, as the plan says
                cluster = head_upload(self.algorithm, update, p.weight, members, {m: by_id[m].weight for m in members})
                losses = {p.vehicle_id: loss} | {m: trained[m][1] for m in p.members}
                uploads[p.vehicle_id] = Upload(
                    p.vehicle_id, cluster.update, (p.vehicle_id, *cluster.kept), losses, cluster.left_out
                )
        return settle(plan, uploads)


def local_fleet(config: Config, setup: RunSetup) -> LocalFleet:
    """Return the in-process fleet of ``setup``'s population."""
    agents = [
        VehicleAgent(v, setup.task, config.training, config.run.seed, attack_of(config, v.vehicle_id))
        for v in setup.population.vehicles
    ]
    return LocalFleet(agents, setup.model, setup.algorithm)


def build_simulation(config: Config) -> tuple[RoundEngine, LocalFleet]:
    """Return the engine and in-process fleet for ``config`` (everything seeded)."""
    setup = prepare_run(config)
    fleet = local_fleet(config, setup)
    return build_engine(config, setup, fleet), fleet


def run_simulation(
    config: Config,
    out_dir: str | Path | None = None,
    on_round: Callable[[dict], None] | None = None,
    mode: Mode = "new",
    plot: Plot | None = None,
) -> tuple[list[dict], dict]:
    """Run ``config`` in-process; return (metrics per round, summary) and write them to ``out_dir``.

    ``mode``: ``"new"`` refuses a directory that holds a run, ``"resume"`` continues
    it from its checkpoint, ``"force"`` starts over. ``plot``: the run's figure for MLflow (``tracking.mlflow``).
    """
    if out_dir is None:
        engine, _ = build_simulation(config)
        return run_engine(engine, config, None, on_round)
    with RunOutputs(out_dir, mode, config) as outputs:  # taken before the data set is read: a busy --out fails at once
        engine, _ = build_simulation(config)
        return run_engine(engine, config, outputs, on_round, plot=plot)
