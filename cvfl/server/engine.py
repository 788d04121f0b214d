"""The round engine: the loop of Algorithm 2, driving vehicles through a :class:`Fleet`.

Each round: Step 1 feedback, the algorithm's plan (Steps 2–3, or Step 5),
the fleet's execution (Step 4), the algorithm's aggregation, then the ages,
the emulated clock and the metrics. What is decided — heads, clusters,
aggregation rules, when to cluster — is the :class:`~cvfl.rounds.algorithm.Algorithm`'s;
the engine never asks which one it runs.

The engine never talks to a vehicle itself: a Fleet executes the per-vehicle
plans, in-process (``cvfl simulate``) or over gRPC (``cvfl-server``).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from cvfl.core.config import Config
from cvfl.core.seeding import rng
from cvfl.learning.attacks import run_attackers
from cvfl.rounds.algorithm import Algorithm, AlgorithmState, RoundContext
from cvfl.rounds.delivery import deliver
from cvfl.rounds.messages import Feedback, PlanInfo, RoundOutcome, RoundPlan
from cvfl.rounds.record import round_record
from cvfl.rounds.timeline import actual_training_s, capped_deadline_s
from cvfl.server.checkpoint import Checkpoint, capture_rng_states, restore_rng_states, state_fields
from cvfl.server.checkpoint_contents import check_contents
from cvfl.server.planning.claims import bound_feedback, with_weights
from cvfl.world.base import World
from cvfl.world.channel import training_time_s


class Fleet(Protocol):
    """The one interface between the engine and the vehicles (in-process or gRPC)."""

    def feedback(self, round_index: int, versions: Sequence[np.ndarray]) -> list[Feedback]:
        """Step 1: every available vehicle evaluates the versions and reports."""

    def execute(self, plan: RoundPlan, versions: Sequence[np.ndarray]) -> RoundOutcome:
        """Steps 4/5: the planned vehicles train, heads aggregate, uploads are gated."""


TestEvaluator = Callable[[Sequence[np.ndarray], np.ndarray], float]
# (versions, the versions that received updates, round, median claim) -> {version: the MEC's own Δ}
# (cvfl.server.reference)
Reference = Callable[[Sequence[np.ndarray], set[int], int, int], dict[int, np.ndarray]]


@dataclass
class EngineState:
    """Everything the server carries from one round to the next."""

    algorithm: AlgorithmState
    age_rounds: np.ndarray  # rounds since each vehicle last took part
    elapsed_history: tuple[float, ...] = ()  # emulated length of each finished round (continuous mobility)

    @property
    def versions(self) -> tuple[np.ndarray, ...]:
        return self.algorithm.versions

    @property
    def elapsed_s(self) -> float:
        """Return the emulated length of the previous round (the world advances by it)."""
        return self.elapsed_history[-1] if self.elapsed_history else 0.0


class RoundEngine:
    """Runs ``algorithm`` for ``config.run.rounds`` rounds over ``world`` and ``fleet``."""

    def __init__(
        self,
        config: Config,
        world: World,
        fleet: Fleet,
        algorithm: Algorithm,
        initial_params: np.ndarray,
        model_bits: int,
        test_accuracy: TestEvaluator,
        reference: Reference | None = None,
    ) -> None:
        self.config = config
        self.world = world
        self.fleet = fleet
        self._attackers = run_attackers(config)
        self.algorithm = algorithm
        self.model_bits = int(model_bits)
        self.test_accuracy = test_accuracy
        self.reference = reference
        self.state = EngineState(algorithm.init(initial_params), np.zeros(config.run.vehicles))
        self.record: dict = {}  # the last round's line of rounds.jsonl (cvfl.rounds.record)

    def run(self, on_round: Callable[[dict], None] | None = None, first_round: int = 1) -> list[dict]:
        """Return one metrics dict per round from ``first_round`` on, calling ``on_round`` after each."""
        feedback = self.fleet.feedback(first_round, self.state.versions)
        history = []
        for round_index in range(first_round, self.config.run.rounds + 1):
            metrics, feedback = self.step(round_index, feedback)
            history.append(metrics)
            if on_round is not None:
                on_round(metrics)
        return history

    def step(self, round_index: int, feedback: list[Feedback]) -> tuple[dict, list[Feedback]]:
        """Return this round's metrics and the next round's feedback."""
        started = time.perf_counter()
        a = self.config.aggregation
        feedback, capped = bound_feedback(feedback, a.claim_cap, a.batch_floor)  # what the planner may believe
        context = self._context(round_index, feedback)
        plan, info = self.algorithm.plan(self.state.algorithm, context)
        estimated = with_weights(plan, {f.vehicle_id: f.num_samples for f in feedback})
        # planned on the estimates, delivered on the trajectory (SUMO worlds; unchanged otherwise)
        plan, mobility, late = deliver(estimated, self.world.trajectory(round_index - 1))
        outcome = self.fleet.execute(plan, self.state.versions)
        if self.reference is not None and outcome.received:  # the MEC's own update, its rule's trusted anchor
            wanted = {r.update.model_version for r in outcome.received}
            median = int(np.median([f.num_samples for f in feedback]))  # the claims as bounded for the planner
            outcome = dataclasses.replace(
                outcome, reference=self.reference(self.state.versions, wanted, round_index, median)
            )
        algorithm_state = self.algorithm.aggregate(self.state.algorithm, info, outcome)
        started_s = sum(self.state.elapsed_history)  # the world's clock at the round's start
        self.state = EngineState(
            algorithm_state, self._aged(outcome), (*self.state.elapsed_history, self._round_duration(plan))
        )
        next_feedback = self.fleet.feedback(round_index + 1, self.state.versions)
        metrics = self._metrics(round_index, plan, outcome, info, next_feedback)
        metrics["capped_ids"] = list(capped)
        metrics["n_reporting"] = len(feedback)  # the vehicles this round could plan with (run status: decisions #133)
        metrics.update(mobility)
        self.record = round_record(
            round_index,
            (context.world.x_m, context.world.y_m),
            {f.vehicle_id for f in feedback},
            estimated,
            plan,
            late,
            outcome,
            set(metrics["rejected_ids"]),
            next_feedback,
            clustering_round=info.clustering_round,
            n_model_versions=len(self.state.versions),
            emulated_start_s=round(float(started_s), 6),
            emulated_seconds=round(self.state.elapsed_s, 6),
        )
        self.state.algorithm = self.algorithm.observe(self.state.algorithm, metrics["local_accuracy_mean"])
        metrics["wall_seconds"] = time.perf_counter() - started
        return metrics, next_feedback

    def checkpoint(self) -> Checkpoint:
        """Return the state after the last finished round, for :func:`~cvfl.server.checkpoint.save_checkpoint`."""
        return Checkpoint(
            len(self.state.elapsed_history),
            state_fields(self.state.algorithm),
            self.state.age_rounds,
            self.state.elapsed_history,
            capture_rng_states(),
        )

    def check(self, checkpoint: Checkpoint) -> AlgorithmState:
        """Return the algorithm's initial state once ``checkpoint`` is checked against this run; CheckpointError
        naming what does not fit (a server checks before it serves, so no vehicle joins a run it cannot resume)."""
        template = self.state.algorithm  # the algorithm's initial state gives the state's type
        check_contents(checkpoint, self.config, template)
        return template

    def restore(self, checkpoint: Checkpoint) -> int:
        """Continue from ``checkpoint``: return the first round still to run.

        Nothing of it is taken before all of it is checked against this run (its configuration, the algorithm's
        initial state, the model's shape and dtype): a checkpoint that does not fit raises CheckpointError, and no
        round starts, so no vehicle is sent a model that was not checked.
        """
        template = self.check(checkpoint)
        self.state = EngineState(
            dataclasses.replace(template, **checkpoint.algorithm_state),
            np.asarray(checkpoint.age_rounds, dtype=np.float64),
            checkpoint.elapsed_history,
        )
        # continuous mobility moves round r's placement by round r's length: rebuild them in order
        for index in range(len(checkpoint.elapsed_history)):
            self.world.placement(index, checkpoint.elapsed_history[index - 1] if index else 0.0)
        restore_rng_states(checkpoint.rng_states)
        return checkpoint.round_index + 1

    def _context(self, round_index: int, feedback: list[Feedback]) -> RoundContext:
        """Return what the algorithm may know this round: only vehicles that answered Step 1 take part."""
        cfg = self.config
        world = self.world.round_state(round_index - 1, self.state.elapsed_s)  # the world counts from 0
        feedback = sorted(feedback, key=lambda f: f.vehicle_id)
        ids = np.array([f.vehicle_id for f in feedback], dtype=np.int64)
        t = cfg.training
        estimate_s = np.array(
            [training_time_s(f.num_samples, t.local_epochs, t.batch_size, f.batch_seconds) for f in feedback],
            dtype=np.float64,
        )
        slowdown = actual_training_s(np.ones(cfg.run.vehicles), t.time_jitter, rng(cfg.run.seed, "jitter", round_index))
        deadline_s = capped_deadline_s(world.standing_time_s, cfg.radio.round_deadline_s or None)
        return RoundContext(
            round_index=round_index,
            config=cfg,
            world=world,
            ids=ids,
            feedback=tuple(feedback),
            estimate_s=estimate_s,
            actual_s=estimate_s * slowdown[ids],
            deadline_s=deadline_s[ids],
            age_rounds=self.state.age_rounds[ids],
            model_bits=self.model_bits,
        )

    def _aged(self, outcome: RoundOutcome) -> np.ndarray:
        took_part = np.zeros(len(self.state.age_rounds), dtype=bool)
        took_part[[k for r in outcome.received for k in r.contributors]] = True
        return np.where(took_part, 0, self.state.age_rounds + 1)

    def _round_duration(self, plan: RoundPlan) -> float:
        """Return the emulated length of the round: until its last upload or deadline."""
        ends = [min(p.arrival_s, p.deadline_s) for p in plan.vehicles if p.role != "member"]
        finite = [e for e in ends if np.isfinite(e)]
        return max(finite, default=self.config.cluster.delta_s)

    def _metrics(
        self, round_index: int, plan: RoundPlan, outcome: RoundOutcome, info: PlanInfo, next_feedback: list[Feedback]
    ) -> dict:
        # preferred version of every vehicle that reported (−1: no report this round)
        preferred = np.full(self.config.run.vehicles, -1, dtype=np.int64)
        local = np.array([f.preferences.max() for f in next_feedback]) if next_feedback else np.full(1, np.nan)
        for f in next_feedback:
            preferred[f.vehicle_id] = int(f.preferences.argmax())
        samples = {f.vehicle_id: f.num_samples for f in next_feedback}
        trained = {k: loss for k, loss in outcome.train_loss.items() if k in samples}
        weight = sum(samples[k] for k in trained)
        train_loss = sum(loss * samples[k] for k, loss in trained.items()) / weight if weight else float("nan")
        return {
            "round": round_index,
            "algorithm": self.algorithm.name,
            "clustering_round": info.clustering_round,
            "n_model_versions": len(self.state.versions),
            "cluster_heads": [p.vehicle_id for p in plan.by_role("head")],
            "members": [[p.vehicle_id, p.head_id] for p in plan.by_role("member")],
            # who uploaded to the MEC, carrying whose training: [sender, [contributors]]
            "uploads": [[r.sender_id, list(r.contributors)] for r in outcome.received],
            "n_cluster_heads": len(plan.by_role("head")),
            "n_members": len(plan.by_role("member")),
            "n_participants": sum(len(r.contributors) for r in outcome.received),
            "n_lost": len(outcome.lost),
            # the emulated ground truth (attack.fraction): malicious vehicles whose training reached the MEC
            "n_attackers_participating": len(self._attackers & {c for r in outcome.received for c in r.contributors}),
            # senders whose update the MEC's aggregation rule left out (aggregation.mec; none with fedavg)
            "rejected_ids": list(getattr(self.state.algorithm, "rejected", ())),
            # members whose update their head's rule left out (aggregation.head), as the heads reported
            "head_rejected_ids": sorted(k for r in outcome.received for k in r.rejected_members),
            "n_rejected": len(getattr(self.state.algorithm, "rejected", ()))
            + sum(len(r.rejected_members) for r in outcome.received),
            "rb_used": plan.resource_blocks_used,
            "matching_objective": info.matching_objective,
            "test_accuracy": float(self.test_accuracy(self.state.versions, preferred)),
            "local_accuracy_mean": float(local.mean()),
            "local_accuracy_std": float(local.std()),
            "train_loss": float(train_loss),
            "emulated_seconds": float(self.state.elapsed_s),
            "schedule_seconds": info.schedule_seconds,
            "matching_seconds": info.matching_seconds,
        }


TIMING_FIELDS = ("schedule_seconds", "matching_seconds", "wall_seconds")


def same_metric(a, b) -> bool:
    """Return whether two metric values are equal: floats up to float noise (NaN equals NaN), lists element-wise."""
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(same_metric(x, y) for x, y in zip(a, b))
    if isinstance(a, float) or isinstance(b, float):
        if isinstance(a, (int, float)) and isinstance(b, (int, float)):
            return (math.isnan(a) and math.isnan(b)) or math.isclose(a, b, rel_tol=1e-6, abs_tol=1e-7)
        return False
    return a == b


def metric_differences(run: list[dict], reference: list[dict]) -> list[tuple[int, str, object, object]]:
    """Return (round, field, value, reference value) wherever two runs' rounds differ outside the timings;
    a missing round or field is a difference too."""
    found = []
    for index in range(max(len(run), len(reference))):
        mine = run[index] if index < len(run) else {}
        theirs = reference[index] if index < len(reference) else {}
        for key in sorted((set(mine) | set(theirs)) - set(TIMING_FIELDS)):
            if key not in mine or key not in theirs or not same_metric(mine[key], theirs[key]):
                found.append((index + 1, key, mine.get(key), theirs.get(key)))
    return found
