"""``cvfl simulate``: the round engine with every vehicle called in-process.

The same :class:`~cvfl.server.engine.RoundEngine`, the same algorithm and the
same :class:`~cvfl.vehicle.agent.VehicleAgent` run here as in the networked
deployment, and a round is settled by the same function
(:func:`cvfl.rounds.settlement.settle`); only the transport differs (direct
calls instead of gRPC). With ``workers`` > 1 the vehicles' training and Step 1
evaluations run in forked worker processes (:class:`~cvfl.vehicle.pool.WorkerPool`),
bit for bit the same round.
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
from cvfl.server.runner import GroupTestEvaluator, RunSetup, build_engine, prepare_run, run_engine
from cvfl.server.tracking import Plot
from cvfl.vehicle.agent import VehicleAgent
from cvfl.vehicle.pool import WorkerPool


def _evaluated(agent: VehicleAgent, model: torch.nn.Module, versions: Sequence[np.ndarray]) -> tuple:
    """Step 1's work of one vehicle: (its accuracy, its loss) of every version on its local data."""
    return agent.scores(model, versions)


def _tested(evaluator: GroupTestEvaluator, model: torch.nn.Module, versions: Sequence[np.ndarray]) -> float:
    """The MEC's test score when there is one version to score (every group's vote is version 0)."""
    return evaluator.score(versions, (0,) * evaluator.population.num_groups)


def _call(target, model: torch.nn.Module, versions: Sequence[np.ndarray], job: Callable, *arguments) -> object:
    """A pool's job that is itself named in the task: Step 1 hands out vehicles' and the test split's work at once."""
    return job(target, model, versions, *arguments)


def _trained(
    agent: VehicleAgent, model: torch.nn.Module, versions: Sequence[np.ndarray], version: int, round_index: int
) -> tuple:
    """Step 4's work of one vehicle: its update and training loss from the version it was planned to train."""
    return agent.train(model, versions[version], version, round_index)


class LocalFleet:
    """A fleet whose vehicles are :class:`VehicleAgent` objects in this process (their work, with a ``pool``, in its
    forked workers)."""

    def __init__(
        self,
        agents: Sequence[VehicleAgent],
        model: torch.nn.Module,
        algorithm: Algorithm,
        pool: WorkerPool | None = None,
        evaluator: GroupTestEvaluator | None = None,
    ) -> None:
        self.agents = list(agents)
        self.model = model  # one workspace model, loaded with each vehicle's parameters in turn
        self.algorithm = algorithm  # its head tier is what a cluster-head runs
        self.pool = pool
        # the MEC's test split, scored on the pool beside Step 1 when its version does not wait on the votes: it is
        # the pool's object after the agents (TEST), its score kept with the versions it scored
        self.evaluator = evaluator
        self._tested: tuple[tuple[np.ndarray, ...], float] | None = None

    def _run(self, job, versions: Sequence[np.ndarray], tasks: list[tuple[int, tuple]], size: Callable) -> dict:
        """Return {vehicle id: job's result} in this process or on the pool's workers, which are handed the
        largest jobs first (``size(agent)``: the samples it works on), so that none is left alone with one at the
        end; the results do not depend on the order."""
        if self.pool is None:
            return {v: job(self.agents[v], self.model, versions, *arguments) for v, arguments in tasks}
        return self.pool.run(job, versions, sorted(tasks, key=lambda task: -size(self.agents[task[0]])))

    def feedback(self, round_index: int, versions: Sequence[np.ndarray]) -> list[Feedback]:
        if self.pool is None or self.evaluator is None or len(versions) != 1:
            scores = self._run(_evaluated, versions, [(a.vehicle_id, ()) for a in self.agents], _eval_size)
        else:  # one version: each group's test split scores it whatever the votes, so a worker scores it now
            test = len(self.agents)
            vehicles = sorted(self.agents, key=lambda agent: -_eval_size(agent))
            tasks = [(test, (_tested,))] + [(a.vehicle_id, (_evaluated,)) for a in vehicles]  # the largest first
            scores = self.pool.run(_call, versions, tasks)
            self._tested = (tuple(versions), scores.pop(test))
        return [
            Feedback(
                vehicle_id=a.vehicle_id,
                num_samples=a.num_samples,
                label_histogram=a.label_histogram,
                batch_seconds=a.batch_seconds,
                preferences=scores[a.vehicle_id][0],
                losses=scores[a.vehicle_id][1],
            )
            for a in self.agents
        ]

    def test_accuracy(self, versions: Sequence[np.ndarray], preferred: np.ndarray) -> float:
        """Return the evaluator's test score of ``versions`` by ``preferred``'s votes: the one a worker computed in
        Step 1 if it scored these versions so, else computed here (the same number either way)."""
        if self.evaluator is None:
            raise RuntimeError("this fleet was built without the MEC's evaluator")
        chosen = self.evaluator.chosen(versions, preferred)
        tested, self._tested = self._tested, None
        if (
            tested is not None
            and chosen == (0,) * len(chosen)
            and len(tested[0]) == len(versions)
            and all(a is b or np.array_equal(a, b) for a, b in zip(tested[0], versions))
        ):
            return tested[1]
        return self.evaluator.score(versions, chosen)

    def execute(self, plan: RoundPlan, versions: Sequence[np.ndarray]) -> RoundOutcome:
        tasks = [(p.vehicle_id, (p.model_version, plan.round_index)) for p in plan.vehicles]
        trained = self._run(_trained, versions, tasks, _train_size)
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


def _eval_size(agent: VehicleAgent) -> int:
    return len(agent.data.eval_indices)


def _train_size(agent: VehicleAgent) -> int:
    return agent.data.num_samples


def local_fleet(config: Config, setup: RunSetup, workers: int = 1, close_in_child: tuple[int, ...] = ()) -> LocalFleet:
    """Return the in-process fleet of ``setup``'s population; its vehicles' work on ``workers`` forked processes
    when more than one (close its ``pool``), which close the descriptors ``close_in_child`` (the run's lock)."""
    agents = [
        VehicleAgent(v, setup.task, config.training, config.run.seed, attack_of(config, v.vehicle_id))
        for v in setup.population.vehicles
    ]
    workers = min(workers, len(agents))
    # the workers inherit the agents and, after them, the MEC's test split (LocalFleet.feedback)
    targets = [*agents, setup.evaluator]
    pool = WorkerPool(targets, setup.model, workers, config.training.threads, close_in_child) if workers > 1 else None
    return LocalFleet(agents, setup.model, setup.algorithm, pool, setup.evaluator)


def build_simulation(
    config: Config, workers: int = 1, close_in_child: tuple[int, ...] = ()
) -> tuple[RoundEngine, LocalFleet]:
    """Return the engine and in-process fleet for ``config`` (everything seeded)."""
    setup = prepare_run(config)
    fleet = local_fleet(config, setup, workers, close_in_child)
    return build_engine(config, setup, fleet, fleet.test_accuracy), fleet


def run_simulation(
    config: Config,
    out_dir: str | Path | None = None,
    on_round: Callable[[dict], None] | None = None,
    mode: Mode = "new",
    workers: int = 1,
    plot: Plot | None = None,
) -> tuple[list[dict], dict]:
    """Run ``config`` in-process; return (metrics per round, summary) and write them to ``out_dir``.

    ``mode``: ``"new"`` refuses a directory that holds a run, ``"resume"`` continues
    it from its checkpoint, ``"force"`` starts over. ``workers`` > 1: the vehicles
    train and evaluate on that many forked processes (the same metrics, bit for bit).
    ``plot``: the run's figure for MLflow (``tracking.mlflow``).
    """
    if out_dir is None:
        return _run(config, None, on_round, workers, plot)
    with RunOutputs(out_dir, mode, config) as outputs:  # taken before the data set is read: a busy --out fails at once
        return _run(config, outputs, on_round, workers, plot)


def _run(
    config: Config,
    outputs: RunOutputs | None,
    on_round: Callable[[dict], None] | None,
    workers: int,
    plot: Plot | None,
) -> tuple[list[dict], dict]:
    lock = outputs.lock_descriptor if outputs is not None else None
    engine, fleet = build_simulation(config, workers, () if lock is None else (lock,))
    try:
        return run_engine(engine, config, outputs, on_round, plot=plot)
    finally:
        if fleet.pool is not None:
            fleet.pool.close()
