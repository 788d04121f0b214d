"""Run set-up shared by every transport: the seeded task, population, world, algorithm and engine; outputs.

``cvfl simulate`` (:mod:`cvfl.simulation`) and ``cvfl-server`` (:mod:`cvfl.cli.server`) build their
engine here and write the same outputs: ``config.toml``, ``metrics.jsonl`` and
``summary.json``.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from cvfl.core.config import Config, dumps_config
from cvfl.core.errors import ConfigError, QuorumLost
from cvfl.core.seeding import derive_seed, seed_everything
from cvfl.learning.detection import detection_scores
from cvfl.learning.models import get_flat, serialized_size_bits, set_flat
from cvfl.learning.population import Population, make_population
from cvfl.learning.task import Task, load_task
from cvfl.rounds.algorithm import Algorithm
from cvfl.server.algorithms import load_algorithm
from cvfl.server.degradation import degradation, final_status
from cvfl.server.engine import TIMING_FIELDS, Fleet, RoundEngine
from cvfl.server.outputs import RunOutputs
from cvfl.server.reference import ReferenceTrainer
from cvfl.server.tracking import Plot, start_tracking
from cvfl.world.build import make_world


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
        return self.score(versions, self.chosen(versions, preferred))

    def chosen(self, versions: Sequence[np.ndarray], preferred: np.ndarray) -> tuple[int, ...]:
        """Return the version each shift group's test split is scored on: the one most of its vehicles prefer."""
        votes = []
        for g in range(self.population.num_groups):
            group = preferred[self._groups == g]
            votes.append(int(np.bincount(group[group >= 0], minlength=len(versions)).argmax()))  # −1: did not report
        return tuple(votes)

    def score(self, versions: Sequence[np.ndarray], chosen: Sequence[int]) -> float:
        """Return the mean over shift groups of the accuracy of version ``chosen[g]`` on group g's test split."""
        scores = []
        for g, version in enumerate(chosen):
            set_flat(self.model, versions[version])
            scores.append(self.task.evaluate(self.model, self._x[g], self._y[g]))
        return float(np.mean(scores))


@dataclass
class RunSetup:
    """What every transport's server side needs: the task, population, algorithm, model and evaluator."""

    task: Task
    population: Population
    algorithm: Algorithm
    model: torch.nn.Module
    initial_params: np.ndarray
    model_bits: int
    evaluator: GroupTestEvaluator
    reference: ReferenceTrainer | None = None  # the MEC's own update on its root set (aggregation.root_samples)
    # what the algorithm's init receives: initial_params, or (k, P) for an algorithm with initial_models = k > 1
    initial_models: np.ndarray | None = None


def prepare_run(config: Config) -> RunSetup:
    """Return the seeded task, population, algorithm and initial model of ``config``."""
    seed_everything(config.run.seed)
    torch.set_num_threads(config.training.threads)
    algorithm = load_algorithm(config)  # first: a bad plug-in fails before the data set is read
    task = load_task(config)
    check_task_needs(algorithm, task, config)
    population = make_population(config, task)
    model = task.build_model()
    initial = initial_models(task, get_flat(model), int(getattr(algorithm, "initial_models", 1)), config.run.seed)
    bits = config.radio.model_size_bits or serialized_size_bits(model)
    reference = ReferenceTrainer(config, task, model) if config.aggregation.root_samples else None
    return RunSetup(
        task,
        population,
        algorithm,
        model,
        get_flat(model),
        bits,
        GroupTestEvaluator(task, population, model),
        reference,
        initial,
    )


def check_task_needs(algorithm: Algorithm, task: Task, config: Config) -> None:
    """Raise ConfigError in one line if ``task`` lacks a method the algorithm declares it uses (``task_needs``)."""
    missing = [name for name in getattr(algorithm, "task_needs", ()) if not callable(getattr(task, name, None))]
    if missing:
        raise ConfigError(
            f"run.algorithm = {config.run.algorithm!r} needs the task's {', '.join(f'{m}()' for m in missing)}; "
            f"run.task = {config.run.task!r} has none (docs/algorithms.md)"
        )


def initial_models(task: Task, first: np.ndarray, count: int, seed: int) -> np.ndarray:
    """Return the initial model: ``first`` (the run's), or with ``count`` > 1 a (count, P) array of it and
    count − 1 further random initialisations of the task's model, each from its own stream of ``seed``."""
    if count <= 1:
        return first
    draws = [first]
    for index in range(1, count):
        with torch.random.fork_rng(devices=[]):  # the run's own torch stream goes on as without them
            torch.manual_seed(derive_seed(seed, "initial-model", index))
            draws.append(get_flat(task.build_model()))
    return np.stack(draws)


def build_engine(
    config: Config,
    setup: RunSetup,
    fleet: Fleet,
    test_accuracy: Callable[[Sequence[np.ndarray], np.ndarray], float] | None = None,
) -> RoundEngine:
    """Return the round engine of ``config`` driving ``fleet``; its ``test_accuracy`` is ``setup.evaluator`` unless
    given (a fleet that scores the test split beside its own work, with the same result)."""
    return RoundEngine(
        config,
        make_world(config),
        fleet,
        setup.algorithm,
        setup.initial_params if setup.initial_models is None else setup.initial_models,
        setup.model_bits,
        setup.evaluator if test_accuracy is None else test_accuracy,
        setup.reference,
    )


def summarize(
    history: Sequence[dict],
    wall_seconds: float,
    vehicles_joined: int | None = None,
    vehicles_requested: int | None = None,
) -> dict:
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
        "wall_seconds": wall_seconds,  # the whole run, start-up and waits included
        "round_wall_seconds": float(sum(m.get("wall_seconds", 0.0) for m in history)),  # the rounds alone
        "vehicles_requested": vehicles_requested,
        "vehicles_joined": vehicles_joined,
    }


def run_engine(
    engine: RoundEngine,
    config: Config,
    outputs: RunOutputs | None = None,
    on_round: Callable[[dict], None] | None = None,
    started: float | None = None,
    vehicles_joined: int | None = None,
    vehicles_lost: Callable[[], int] | None = None,
    plot: Plot | None = None,
) -> tuple[list[dict], dict]:
    """Run ``engine`` to the end; return (metrics per round, summary), written to ``outputs`` when given.

    ``outputs`` must be open (:meth:`RunOutputs.open`); a resumed one continues
    from its checkpoint, and the history returned includes the rounds run before.
    After every round its metrics line and then the checkpoint are written.
    ``started`` (``time.perf_counter()``) is when the run began, if before this call;
    ``vehicles_joined`` how many vehicles took part (all of them in-process), and
    ``vehicles_lost`` says at the end how many of them went away (none in-process).
    The tracking stores of ``config.tracking`` (:mod:`cvfl.server.tracking`) get every round after its
    checkpoint, and at the end the summary; ``plot`` draws the run's figure for MLflow.
    """
    started = time.perf_counter() if started is None else started
    first_round, previous = 1, []
    if outputs is not None:
        if outputs.checkpoint is not None:
            first_round, previous = engine.restore(outputs.checkpoint), list(outputs.previous_metrics)
        outputs.write_atomic("config.toml", dumps_config(config))

    history = list(previous)
    tracker = start_tracking(config, outputs.directory if outputs is not None else None, previous, plot)

    def record(metrics: dict) -> None:
        history.append(metrics)
        if outputs is not None:
            outputs.append_round(engine.record)  # before its metrics: a round in metrics.jsonl has its record
            outputs.append_metrics(metrics)
            outputs.save_checkpoint(engine.checkpoint())
        tracker.round(metrics)  # after the checkpoint: a store never holds a round a --resume would redo
        if on_round is not None:
            on_round(metrics)

    def finish(ended: str) -> dict:
        joined = config.run.vehicles if vehicles_joined is None else vehicles_joined
        degraded = degradation(history, config.run.vehicles)
        summary = (
            summarize(history, time.perf_counter() - started, joined, config.run.vehicles)
            | detection_scores(history, config)
            | {
                "vehicles_lost": int(vehicles_lost()) if vehicles_lost is not None else 0,
                "resumed_from_round": first_round - 1,
                "status": final_status(degraded, ended),
                "degraded": degraded,
            }
        )
        if outputs is not None:
            outputs.write_atomic("summary.json", json.dumps(summary, indent=2) + "\n")
            tracker.finish(summary, outputs.directory)
        return summary

    try:
        engine.run(record, first_round=first_round)
    except QuorumLost:
        finish("quorum lost")  # the rounds so far stay resumable (--resume) once enough vehicles are back
        raise
    except BaseException as error:
        tracker.stop(error)  # the stores say the run stopped; its outputs resume it
        raise
    finally:
        engine.world.close()  # a SUMO world frees its simulation (libsumo is one per process)
    return history, finish("complete")


def strip_timing(metrics: dict) -> dict:
    """Return ``metrics`` without its wall-clock fields (which differ between identical runs)."""
    return {k: v for k, v in metrics.items() if k not in TIMING_FIELDS}
