"""What happened to every vehicle in one round, as plain data: a line of the run's ``rounds.jsonl``.

One pure function, :func:`round_record`, of the round's world, its plans (as estimated and
as delivered), what reached the MEC and what its rule kept. Both transports run the same
engine, so ``cvfl simulate`` and ``cvfl launch`` write the same records; ``cvfl view`` and
``cvfl plot-round`` read them (docs/outputs.md, "rounds.jsonl").

The record is columnar: every list has one entry per vehicle, indexed by vehicle id.
"""

from __future__ import annotations

import math
from collections.abc import Collection, Mapping, Sequence

import numpy as np

from cvfl.rounds.messages import UPLOADING_ROLES, Feedback, RoundOutcome, RoundPlan
from cvfl.rounds.timeline import on_time

__all__ = ["OUTCOMES", "CAUSES", "round_record"]

# what became of a vehicle's training this round ("": it was not planned)
OUTCOMES = ("", "received", "lost", "rejected", "head_rejected")
# why: a lost update's cause, or "suspect" for one a rule left out ("": received or not planned)
CAUSES = ("", "deadline", "link", "handover", "cell", "head", "missing", "suspect")


def round_record(
    round_index: int,
    positions_m: tuple[np.ndarray, np.ndarray],
    reported: Collection[int],
    estimated: RoundPlan,
    delivered: RoundPlan,
    late: Mapping[int, str],
    outcome: RoundOutcome,
    rejected: Collection[int],
    next_feedback: Sequence[Feedback],
    **round_fields: object,
) -> dict:
    """Return the round's record.

    ``positions_m`` are (x, y) of every vehicle at the round's start, as planned on (NaN: off the
    network; None in the record);
    ``reported`` the vehicles that answered its Step 1; ``estimated`` the algorithm's plan
    and ``delivered`` the same with the trajectory's deadlines, ``late`` why the truth made
    an update late the estimates had on time (:func:`~cvfl.rounds.delivery.deliver`);
    ``rejected`` the senders the MEC's rule left out; ``next_feedback`` the next Step 1,
    whose preferences name each vehicle's preferred version after this round's
    aggregation. ``round_fields`` (the clustering flag, the emulated clock) are copied in.
    """
    x_m, y_m = (np.asarray(a, dtype=np.float64) for a in positions_m)
    k = len(x_m)
    role = ["idle" if v in reported else "absent" for v in range(k)]
    head, version, preferred = [-1] * k, [-1] * k, [-1] * k
    rbs: list[list[int]] = [[] for _ in range(k)]
    arrival: list[float | None] = [None] * k
    deadline: list[float | None] = [None] * k
    for p in delivered.vehicles:
        v = p.vehicle_id
        role[v], head[v], version[v], rbs[v] = p.role, p.head_id, p.model_version, list(p.resource_blocks)
        arrival[v], deadline[v] = _seconds(p.arrival_s), _seconds(p.deadline_s)
    for f in next_feedback:
        preferred[f.vehicle_id] = int(np.argmax(f.preferences))
    fate, cause = _fates(estimated, delivered, late, outcome, rejected, k)
    return {
        "round": round_index,
        **round_fields,
        "x_m": [_metres(x) for x in x_m],
        "y_m": [_metres(y) for y in y_m],
        "role": role,
        "head": head,
        "version": version,
        "preferred": preferred,
        "rbs": rbs,
        "outcome": fate,
        "cause": cause,
        "arrival_s": arrival,
        "deadline_s": deadline,
    }


def _fates(
    estimated: RoundPlan,
    delivered: RoundPlan,
    late: Mapping[int, str],
    outcome: RoundOutcome,
    rejected: Collection[int],
    k: int,
) -> tuple[list[str], list[str]]:
    """Return (outcome, cause) per vehicle: received, left out by a rule ("suspect"), or lost and why."""
    fate, cause = [""] * k, [""] * k
    for r in outcome.received:
        left_out = r.sender_id in rejected  # the MEC's rule left the whole upload out
        for c in r.contributors:
            fate[c], cause[c] = ("rejected", "suspect") if left_out else ("received", "")
        for c in r.rejected_members:
            fate[c], cause[c] = "head_rejected", "suspect"
    planned, by_estimate = delivered.by_id(), estimated.by_id()
    arrived = {r.sender_id for r in outcome.received}
    for v in outcome.lost:
        p = planned[v]
        fate[v] = "lost"
        if not on_time(by_estimate[v].arrival_s, by_estimate[v].deadline_s):
            cause[v] = "deadline"
        elif v in late:
            cause[v] = late[v]
        elif p.role not in UPLOADING_ROLES and p.head_id not in arrived:
            cause[v] = "head"  # on time at its head, whose own upload never reached the MEC
        else:
            cause[v] = "missing"  # on time by every clock, and yet no update came: its process went away
    return fate, cause


def _metres(value: float) -> float | None:
    """Return a coordinate for JSON, to the centimetre: None where the vehicle is nowhere (off a SUMO network)."""
    return round(float(value), 2) if math.isfinite(value) else None


def _seconds(value: float) -> float | None:
    """Return an emulated time for JSON: None for an infinite (or no) deadline."""
    return round(float(value), 6) if math.isfinite(value) else None
