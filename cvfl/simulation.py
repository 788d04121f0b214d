"""``cvfl simulate``: the round engine with every vehicle called in-process.

The same :class:`~cvfl.server.engine.RoundEngine` and the same
:class:`~cvfl.vehicle.agent.VehicleAgent` run here as in the networked
deployment; only the transport differs (direct calls instead of gRPC).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from cvfl.common.aggregation import fedavg
from cvfl.common.channel import RadioParams
from cvfl.common.config import Config, dump_config
from cvfl.common.models import get_flat, serialized_size_bits, set_flat
from cvfl.common.mobility import FreewayParams
from cvfl.common.population import Population, make_population
from cvfl.common.seeding import seed_everything
from cvfl.common.task import Task, load_task
from cvfl.common.world import World, WorldParams
from cvfl.server.engine import (
    TIMING_FIELDS,
    Feedback,
    Received,
    RoundEngine,
    RoundOutcome,
    RoundPlan,
)
from cvfl.server.timeline import on_time
from cvfl.vehicle.agent import VehicleAgent


def make_world(config: Config) -> World:
    """Return the emulated world the config describes."""
    params = WorldParams(
        scenario=config.run.scenario,
        mobility=config.world.mobility,
        resource_blocks=config.radio.resource_blocks,
        v2v_bandwidth_hz=config.radio.rb_bandwidth_hz,
        radio=RadioParams(
            noise_dbm=config.radio.noise_dbm,
            tx_power_dbm=config.radio.tx_power_dbm,
            rb_bandwidth_hz=config.radio.rb_bandwidth_hz,
            v2v_range_m=config.world.v2v_range_m,
        ),
        freeway=FreewayParams(
            road_length_m=config.world.road_length_m, bs_position_m=config.world.road_length_m / 2
        ),
    )
    return World(params, config.run.vehicles, config.run.seed)


class LocalFleet:
    """A fleet whose vehicles are :class:`VehicleAgent` objects in this process."""

    def __init__(self, agents: Sequence[VehicleAgent], model: torch.nn.Module) -> None:
        self.agents = list(agents)
        self.model = model  # one workspace model, loaded with each vehicle's parameters in turn

    def feedback(self, round_index: int, versions: Sequence[np.ndarray]) -> list[Feedback]:
        return [
            Feedback(
                vehicle_id=a.vehicle_id,
                num_samples=a.num_samples,
                label_histogram=a.label_histogram,
                batch_seconds=a.data.batch_seconds,
                preferences=a.evaluate(self.model, versions),
            )
            for a in self.agents
        ]

    def execute(self, plan: RoundPlan, versions: Sequence[np.ndarray]) -> RoundOutcome:
        outcome = RoundOutcome()
        updates = {}
        for p in plan.vehicles:
            update, loss = self.agents[p.vehicle_id].train(self.model, versions[p.model_version], p.model_version, plan.round_index)
            updates[p.vehicle_id] = update
            outcome.train_loss[p.vehicle_id] = loss
        by_id = {p.vehicle_id: p for p in plan.vehicles}
        for p in plan.vehicles:
            if p.role in ("direct", "raw"):
                if on_time(p.arrival_s, p.deadline_s):
                    outcome.received.append(Received(p.vehicle_id, updates[p.vehicle_id], (p.vehicle_id,)))
                else:
                    outcome.lost.append(p.vehicle_id)
            elif p.role == "head":
                # The head's V2V service: a member's update counts only if it arrives in time.
                accepted = [m for m in p.members if on_time(by_id[m].arrival_s, by_id[m].deadline_s)]
                outcome.lost.extend(m for m in p.members if m not in accepted)
                aggregate = fedavg([updates[p.vehicle_id]] + [updates[m] for m in accepted])
                contributors = (p.vehicle_id, *accepted)
                if on_time(p.arrival_s, p.deadline_s):
                    outcome.received.append(Received(p.vehicle_id, aggregate, contributors))
                else:
                    outcome.lost.extend(contributors)
        return outcome


@dataclass
class GroupTestEvaluator:
    """``test_accuracy``: mean over shift groups of the group's preferred version on its test split."""

    task: Task
    population: Population
    model: torch.nn.Module

    def __post_init__(self) -> None:
        self._x = [self.task.features("test", i) for i in self.population.test_indices]
        self._y = [torch.from_numpy(np.asarray(y, dtype=np.int64)) for y in self.population.test_labels]
        self._groups = self.population.shift_groups

    def __call__(self, versions: Sequence[np.ndarray], preferred: np.ndarray) -> float:
        scores = []
        for g in range(self.population.num_groups):
            group = preferred[self._groups == g]
            votes = np.bincount(group[group >= 0], minlength=len(versions))  # −1: did not report
            set_flat(self.model, versions[int(votes.argmax())])
            scores.append(self.task.evaluate(self.model, self._x[g], self._y[g]))
        return float(np.mean(scores))


@dataclass
class RunSetup:
    """What every transport's server side needs: the task, population, model and evaluator."""

    task: Task
    population: Population
    model: torch.nn.Module
    initial_params: np.ndarray
    model_bits: int
    evaluator: GroupTestEvaluator


def prepare_run(config: Config) -> RunSetup:
    """Return the seeded task, population and initial model of ``config``."""
    seed_everything(config.run.seed)
    torch.set_num_threads(config.training.threads)
    task = load_task(config)
    population = make_population(config, task)
    model = task.build_model()
    bits = config.radio.model_size_bits or serialized_size_bits(model)
    return RunSetup(task, population, model, get_flat(model), bits, GroupTestEvaluator(task, population, model))


def build_engine(config: Config, setup: RunSetup, fleet) -> RoundEngine:
    """Return the round engine of ``config`` driving ``fleet``."""
    return RoundEngine(config, make_world(config), fleet, setup.initial_params, setup.model_bits, setup.evaluator)


def build_simulation(config: Config) -> tuple[RoundEngine, LocalFleet]:
    """Return the engine and in-process fleet for ``config`` (everything seeded)."""
    setup = prepare_run(config)
    agents = [VehicleAgent(v, setup.task, config.training, config.run.seed) for v in setup.population.vehicles]
    fleet = LocalFleet(agents, setup.model)
    return build_engine(config, setup, fleet), fleet


def summarize(history: Sequence[dict], wall_seconds: float) -> dict:
    """Return the run summary: final and best accuracy, mean heads and participants, wall time."""
    accuracy = [m["test_accuracy"] for m in history]
    return {
        "algorithm": history[0]["algorithm"] if history else None,
        "rounds": len(history),
        "final_test_accuracy": accuracy[-1] if accuracy else None,
        "best_test_accuracy": max(accuracy) if accuracy else None,
        "mean_n_cluster_heads": float(np.mean([m["n_cluster_heads"] for m in history])) if history else 0.0,
        "mean_n_participants": float(np.mean([m["n_participants"] for m in history])) if history else 0.0,
        "total_n_lost": int(sum(m["n_lost"] for m in history)),
        "final_n_model_versions": history[-1]["n_model_versions"] if history else 0,
        "wall_seconds": wall_seconds,
    }


def run_simulation(
    config: Config, out_dir: str | Path | None = None, on_round: Callable[[dict], None] | None = None
) -> tuple[list[dict], dict]:
    """Run ``config`` in-process; return (metrics per round, summary) and write them to ``out_dir``."""
    engine, _ = build_simulation(config)
    return run_engine(engine, config, out_dir, on_round)


def run_engine(
    engine: RoundEngine, config: Config, out_dir: str | Path | None = None, on_round: Callable[[dict], None] | None = None
) -> tuple[list[dict], dict]:
    """Run ``engine`` to the end; return (metrics per round, summary) and write the run's outputs."""
    started = time.perf_counter()
    out = Path(out_dir) if out_dir is not None else None
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        dump_config(config, out / "config.toml")
    metrics_file = open(out / "metrics.jsonl", "w") if out is not None else None
    try:
        def record(metrics: dict) -> None:
            if metrics_file is not None:
                metrics_file.write(json.dumps(metrics) + "\n")
                metrics_file.flush()
            if on_round is not None:
                on_round(metrics)

        history = engine.run(record)
    finally:
        if metrics_file is not None:
            metrics_file.close()
    summary = summarize(history, time.perf_counter() - started)
    if out is not None:
        (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return history, summary


def strip_timing(metrics: dict) -> dict:
    """Return ``metrics`` without its wall-clock fields (which differ between identical runs)."""
    return {k: v for k, v in metrics.items() if k not in TIMING_FIELDS}
