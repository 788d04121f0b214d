"""The round engine: Algorithm 2 of the paper, driving vehicles through a :class:`Fleet`.

Each round: Step 1 feedback, Step 2 cluster-head selection and RB allocation
(Algorithm 1), Step 3 cluster formation (problem 13), Step 4 two-tier training
and aggregation (eq. 1), and at t_c Step 5 update clustering. The vanilla-FL
baseline shares the world, channel and deadlines but uploads directly.

The engine never talks to a vehicle itself: a Fleet executes the per-vehicle
plans, in-process (``cvfl simulate``) or over gRPC (``cvfl-server``).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Literal, Protocol

import numpy as np

from cvfl.common.aggregation import Update, apply_updates
from cvfl.common.channel import training_time_s
from cvfl.common.config import Config
from cvfl.common.diversity import diversity_index
from cvfl.common.seeding import rng
from cvfl.common.world import RoundState, World
from cvfl.server import clustering, matching, scheduling
from cvfl.server.timeline import actual_training_s, slotted_direct_uploads, transfer_s

Role = Literal["head", "member", "direct", "raw"]


@dataclass(frozen=True)
class Feedback:
    """Step 1: what a vehicle reports at the start of a round."""

    vehicle_id: int
    num_samples: int
    label_histogram: np.ndarray  # (C,) counts of its training labels
    batch_seconds: float  # its CPU speed, for the training-time estimate
    preferences: np.ndarray  # (V,) accuracy of each model version on its local data


@dataclass(frozen=True)
class VehiclePlan:
    """Steps 2–4 for one vehicle: its role, what it trains, and its emulated timeline."""

    vehicle_id: int
    role: Role
    model_version: int
    head_id: int = -1  # members: the cluster-head they upload to
    members: tuple[int, ...] = ()  # heads: the vehicles matched to them
    resource_blocks: tuple[int, ...] = ()  # V2I RBs of heads and direct uploaders
    ready_s: float = 0.0  # end of local training
    arrival_s: float = 0.0  # arrival of its upload at its receiver
    deadline_s: float = float("inf")  # its receiver refuses it after this
    collect_deadline_s: float = float("inf")  # heads: last arrival accepted from a member


@dataclass(frozen=True)
class RoundPlan:
    round_index: int
    vehicles: tuple[VehiclePlan, ...]

    def by_role(self, role: Role) -> list[VehiclePlan]:
        return [p for p in self.vehicles if p.role == role]


@dataclass(frozen=True)
class Received:
    """An update that reached the MEC, with the vehicles whose training it carries."""

    sender_id: int
    update: Update
    contributors: tuple[int, ...]


@dataclass
class RoundOutcome:
    """What the fleet reports back after Step 4 (or Step 5's raw uploads)."""

    received: list[Received] = field(default_factory=list)
    lost: list[int] = field(default_factory=list)  # vehicles whose update missed a deadline
    train_loss: dict[int, float] = field(default_factory=dict)  # per vehicle that trained


class Fleet(Protocol):
    """The one interface between the engine and the vehicles (in-process or gRPC)."""

    def feedback(self, round_index: int, versions: Sequence[np.ndarray]) -> list[Feedback]:
        """Step 1: every available vehicle evaluates the versions and reports."""

    def execute(self, plan: RoundPlan, versions: Sequence[np.ndarray]) -> RoundOutcome:
        """Steps 4/5: the planned vehicles train, heads aggregate, uploads are gated."""


TestEvaluator = Callable[[Sequence[np.ndarray], np.ndarray], float]


@dataclass
class EngineState:
    """Everything the server carries from one round to the next."""

    versions: list[np.ndarray]
    age_rounds: np.ndarray
    elapsed_s: float = 0.0
    clustered: bool = False
    cluster_next_round: bool = False
    accuracy_history: list[float] = field(default_factory=list)


class RoundEngine:
    """Runs the CVFL process (or vanilla FL) for ``config.run.rounds`` rounds."""

    def __init__(
        self,
        config: Config,
        world: World,
        fleet: Fleet,
        initial_params: np.ndarray,
        model_bits: int,
        test_accuracy: TestEvaluator,
    ) -> None:
        self.config = config
        self.world = world
        self.fleet = fleet
        self.model_bits = int(model_bits)
        self.test_accuracy = test_accuracy
        self.state = EngineState(
            versions=[np.asarray(initial_params, dtype=np.float32)],
            age_rounds=np.zeros(config.run.vehicles),
        )

    # -- the loop -----------------------------------------------------------------

    def run(self, on_round: Callable[[dict], None] | None = None) -> list[dict]:
        """Return one metrics dict per round, calling ``on_round`` after each."""
        feedback = self.fleet.feedback(1, self.state.versions)
        history = []
        for round_index in range(1, self.config.run.rounds + 1):
            metrics, feedback = self.step(round_index, feedback)
            history.append(metrics)
            if on_round is not None:
                on_round(metrics)
        return history

    def step(self, round_index: int, feedback: list[Feedback]) -> tuple[dict, list[Feedback]]:
        """Return this round's metrics and the next round's feedback."""
        started = time.perf_counter()
        state = self.world.round_state(round_index - 1, self.state.elapsed_s)  # the world counts from 0
        # Only vehicles that answered Step 1 take part; arrays below are aligned with ``ids``.
        feedback = sorted(feedback, key=lambda f: f.vehicle_id)
        ids = np.array([f.vehicle_id for f in feedback], dtype=np.int64)
        estimate_s = self._training_estimates(feedback)
        slowdown = actual_training_s(
            np.ones(self.config.run.vehicles), self.config.training.time_jitter,
            rng(self.config.run.seed, "jitter", round_index),
        )
        actual_s = estimate_s * slowdown[ids]
        clustering_round = self._is_clustering_round(round_index)
        if len(ids) == 0:
            plan, info = RoundPlan(round_index, ()), _no_schedule()
        elif clustering_round:
            plan, info = self._plan_raw_round(round_index, state, ids, actual_s)
        else:
            plan, info = self._plan_round(round_index, state, ids, feedback, estimate_s, actual_s)
        outcome = self.fleet.execute(plan, self.state.versions)
        self._aggregate(outcome, clustering_round)
        self._age(outcome)
        self.state.elapsed_s = self._round_duration(plan)
        next_feedback = self.fleet.feedback(round_index + 1, self.state.versions)
        metrics = self._metrics(round_index, plan, outcome, info, next_feedback, clustering_round)
        self._watch_stall(metrics["local_accuracy_mean"])
        metrics["wall_seconds"] = time.perf_counter() - started
        return metrics, next_feedback

    # -- Step 1 ---------------------------------------------------------------

    def _training_estimates(self, feedback: list[Feedback]) -> np.ndarray:
        t = self.config.training
        return np.array(
            [training_time_s(f.num_samples, t.local_epochs, t.batch_size, f.batch_seconds) for f in feedback],
            dtype=np.float64,
        )

    def _deadlines_s(self, state: RoundState) -> np.ndarray:
        """Return each vehicle's V2I deadline: its standing time, capped by the round deadline."""
        cap = self.config.radio.round_deadline_s
        return np.minimum(state.standing_time_s, cap) if cap > 0 else state.standing_time_s

    # -- Steps 2–3 --------------------------------------------------------------

    def _plan_round(
        self,
        round_index: int,
        state: RoundState,
        ids: np.ndarray,
        feedback: list[Feedback],
        estimate_s: np.ndarray,
        actual_s: np.ndarray,
    ) -> tuple[RoundPlan, dict]:
        """Plan Steps 2–4 over the available vehicles ``ids`` (all indices below are into ``ids``)."""
        if self.config.run.algorithm == "vanilla":
            return self._plan_vanilla(round_index, state, ids, estimate_s, actual_s)
        cfg = self.config
        v2i_rate_bps = state.v2i_rate_bps[ids]
        v2v_rate_bps = state.v2v_rate_bps[np.ix_(ids, ids)]
        link_lifetime_s = state.link_lifetime_s[np.ix_(ids, ids)]
        histogram = np.stack([f.label_histogram for f in feedback])
        diversity = diversity_index(
            histogram,
            self.state.age_rounds[ids],
            cfg.run.rounds,
            gamma=(cfg.diversity.gamma_diversity, cfg.diversity.gamma_size, cfg.diversity.gamma_age),
            size_normalisation=cfg.diversity.size_normalisation,
        )
        deadline_s = self._deadlines_s(state)[ids]
        tick = time.perf_counter()
        schedule = scheduling.select_cluster_heads(
            diversity,
            v2i_rate_bps,
            deadline_s,
            estimate_s,
            self.model_bits,
            cfg.cluster.delta_s,
            aggregation_s=cfg.cluster.aggregation_s,
            resource_blocks=cfg.radio.resource_blocks,
            rb_sharing=cfg.radio.rb_sharing,
        )
        schedule_seconds = time.perf_counter() - tick
        heads = np.asarray(schedule.heads, dtype=np.int64)
        preferences = np.stack([f.preferences for f in feedback])
        head_version = preferences[heads].argmax(axis=1) if len(heads) else np.zeros(0, dtype=np.int64)
        candidates = np.setdiff1d(np.arange(len(feedback)), heads)

        tick = time.perf_counter()
        assignment = np.full(len(candidates), -1, dtype=np.int64)
        objective = 0.0
        if len(heads) and len(candidates) and cfg.cluster.max_members > 0:
            relation = preferences[np.ix_(candidates, head_version)] if len(self.state.versions) > 1 else None
            weights = matching.formation_weights(
                relation,
                estimate_s[candidates],
                v2v_rate_bps[np.ix_(candidates, heads)],
                link_lifetime_s[np.ix_(candidates, heads)],
                estimate_s[heads],
                self.model_bits,
                cfg.cluster.delta_s,
            )
            assignment = matching.solve_b_matching(weights, cfg.cluster.max_members, method=cfg.cluster.matching_solver)
            objective = matching.matching_objective(weights, assignment)
        matching_seconds = time.perf_counter() - tick

        plans = []
        for i, h in enumerate(heads):
            collect_s = actual_s[h] + cfg.cluster.delta_s  # the head waits δ after its own training
            rbs = schedule.resource_blocks_of(int(h))
            start_s = max(float(schedule.upload_start_s[i]), collect_s + cfg.cluster.aggregation_s)
            members = [int(candidates[j]) for j in np.flatnonzero(assignment == i)]
            plans.append(
                VehiclePlan(
                    vehicle_id=int(ids[h]),
                    role="head",
                    model_version=int(head_version[i]),
                    members=tuple(int(ids[v]) for v in members),
                    resource_blocks=rbs,
                    ready_s=float(actual_s[h]),
                    arrival_s=start_s + transfer_s(self.model_bits, v2i_rate_bps[h, list(rbs)].sum()),
                    deadline_s=float(deadline_s[h]),
                    collect_deadline_s=float(collect_s),
                )
            )
            for v in members:
                plans.append(
                    VehiclePlan(
                        vehicle_id=int(ids[v]),
                        role="member",
                        model_version=int(head_version[i]),
                        head_id=int(ids[h]),
                        ready_s=float(actual_s[v]),
                        arrival_s=float(actual_s[v] + transfer_s(self.model_bits, v2v_rate_bps[v, h])),
                        # eq. 8 / problem 13: the link must outlast the upload, and the head stops collecting
                        deadline_s=float(min(link_lifetime_s[v, h] * cfg.world.link_lifetime_factor, collect_s)),
                    )
                )
        info = {
            "schedule_seconds": schedule_seconds,
            "matching_seconds": matching_seconds,
            "matching_objective": float(objective),
            "rb_used": rbs_used(plans),
        }
        return RoundPlan(round_index, tuple(sorted(plans, key=lambda p: p.vehicle_id))), info

    def _plan_vanilla(
        self, round_index: int, state: RoundState, ids: np.ndarray, estimate_s: np.ndarray, actual_s: np.ndarray
    ) -> tuple[RoundPlan, dict]:
        deadline_s = self._deadlines_s(state)[ids]
        v2i_rate_bps = state.v2i_rate_bps[ids]
        tick = time.perf_counter()
        schedule = scheduling.select_direct_uploaders(
            v2i_rate_bps,
            deadline_s,
            estimate_s,
            self.model_bits,
            resource_blocks=self.config.radio.resource_blocks,
            rng=rng(self.config.run.seed, "vanilla", round_index),
        )
        schedule_seconds = time.perf_counter() - tick
        plans = []
        for k in np.asarray(schedule.heads, dtype=np.int64):
            rbs = schedule.resource_blocks_of(int(k))
            rate = v2i_rate_bps[k, list(rbs)].sum()
            plans.append(
                VehiclePlan(
                    vehicle_id=int(ids[k]),
                    role="direct",
                    model_version=0,
                    resource_blocks=rbs,
                    ready_s=float(actual_s[k]),
                    arrival_s=float(actual_s[k] + transfer_s(self.model_bits, rate)),
                    deadline_s=float(deadline_s[k]),
                )
            )
        info = _no_schedule() | {"schedule_seconds": schedule_seconds, "rb_used": rbs_used(plans)}
        return RoundPlan(round_index, tuple(sorted(plans, key=lambda p: p.vehicle_id))), info

    # -- Step 5 -----------------------------------------------------------------

    def _is_clustering_round(self, round_index: int) -> bool:
        cfg = self.config
        if not cfg.clustering_active or self.state.clustered:
            return False
        return round_index == cfg.clustering.round or self.state.cluster_next_round

    def _plan_raw_round(
        self, round_index: int, state: RoundState, ids: np.ndarray, actual_s: np.ndarray
    ) -> tuple[RoundPlan, dict]:
        """Plan Step 5: a fraction of the available vehicles upload raw updates of the global model."""
        cfg = self.config
        count = min(len(ids), max(2, int(np.ceil(cfg.clustering.fraction * len(ids)))))
        chosen = np.sort(rng(cfg.run.seed, "raw", round_index).choice(len(ids), size=count, replace=False))
        vehicles = ids[chosen]
        deadline_s = self._deadlines_s(state)[vehicles]
        arrival_s, block = slotted_direct_uploads(
            actual_s[chosen], state.v2i_rate_bps[vehicles], deadline_s, self.model_bits
        )
        plans = tuple(
            VehiclePlan(
                vehicle_id=int(k),
                role="raw",
                model_version=0,
                resource_blocks=(int(block[i]),),
                ready_s=float(actual_s[chosen[i]]),
                arrival_s=float(arrival_s[i]),
                deadline_s=float(deadline_s[i]),
            )
            for i, k in enumerate(vehicles)
        )
        return RoundPlan(round_index, plans), _no_schedule() | {"rb_used": rbs_used(plans)}

    # -- aggregation and bookkeeping ---------------------------------------------------

    def _aggregate(self, outcome: RoundOutcome, clustering_round: bool) -> None:
        updates = [r.update for r in outcome.received]
        if not updates:
            # a Step 5 round that collected nothing is tried again next round
            self.state.cluster_next_round = clustering_round or self.state.cluster_next_round
            return
        if not clustering_round:
            merged = apply_updates(dict(enumerate(self.state.versions)), updates)
            self.state.versions = [merged[v] for v in range(len(self.state.versions))]
            return
        self.state.clustered = True
        self.state.cluster_next_round = False
        if len(updates) < 2:
            # Too few raw updates to compare: keep training the one model.
            merged = apply_updates({0: self.state.versions[0]}, updates)
            self.state.versions = [merged[0]]
            return
        labels = clustering.cluster_updates(
            np.stack([u.delta for u in updates]), self.config.clustering.max_clusters, self.config.clustering.linkage
        )
        self.state.versions = clustering.model_versions_from_clusters(self.state.versions[0], updates, labels)

    def _age(self, outcome: RoundOutcome) -> None:
        took_part = {k for r in outcome.received for k in r.contributors}
        for k in range(len(self.state.age_rounds)):
            self.state.age_rounds[k] = 0 if k in took_part else self.state.age_rounds[k] + 1

    def _round_duration(self, plan: RoundPlan) -> float:
        """Return the emulated length of the round: until its last upload or deadline."""
        ends = [min(p.arrival_s, p.deadline_s) for p in plan.vehicles if p.role != "member"]
        finite = [e for e in ends if np.isfinite(e)]
        return max(finite, default=self.config.cluster.delta_s)

    def _watch_stall(self, accuracy: float) -> None:
        cfg = self.config.clustering
        history = self.state.accuracy_history
        history.append(accuracy)
        if cfg.stall_rounds <= 0 or self.state.clustered or len(history) <= cfg.stall_rounds:
            return
        best_before = max(history[: -cfg.stall_rounds])
        if max(history[-cfg.stall_rounds :]) < best_before + cfg.stall_tolerance:
            self.state.cluster_next_round = True

    def _metrics(
        self,
        round_index: int,
        plan: RoundPlan,
        outcome: RoundOutcome,
        info: dict,
        next_feedback: list[Feedback],
        clustering_round: bool,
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
            "algorithm": self.config.run.algorithm,
            "clustering_round": clustering_round,
            "n_model_versions": len(self.state.versions),
            "cluster_heads": [p.vehicle_id for p in plan.by_role("head")],
            "members": [[p.vehicle_id, p.head_id] for p in plan.by_role("member")],
            # who uploaded to the MEC, carrying whose training: [sender, [contributors]]
            "uploads": [[r.sender_id, list(r.contributors)] for r in outcome.received],
            "n_cluster_heads": len(plan.by_role("head")),
            "n_members": len(plan.by_role("member")),
            "n_participants": sum(len(r.contributors) for r in outcome.received),
            "n_lost": len(outcome.lost),
            "rb_used": info["rb_used"],
            "matching_objective": info["matching_objective"],
            "test_accuracy": float(self.test_accuracy(self.state.versions, preferred)),
            "local_accuracy_mean": float(local.mean()),
            "local_accuracy_std": float(local.std()),
            "train_loss": float(train_loss),
            "emulated_seconds": float(self.state.elapsed_s),
            "schedule_seconds": info["schedule_seconds"],
            "matching_seconds": info["matching_seconds"],
        }


TIMING_FIELDS = ("schedule_seconds", "matching_seconds", "wall_seconds")


def _no_schedule() -> dict:
    return {"schedule_seconds": 0.0, "matching_seconds": 0.0, "matching_objective": 0.0, "rb_used": 0}


def rbs_used(plans: Sequence[VehiclePlan]) -> int:
    """Return how many distinct V2I resource blocks the plans use."""
    return len({q for p in plans for q in p.resource_blocks})
