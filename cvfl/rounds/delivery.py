"""Trajectory-true delivery: a plan made on the paper's estimates, its deadlines set by what really happens.

One pure function, :func:`deliver`, between the algorithm's plan and the fleet's
execution, so ``cvfl simulate`` and ``cvfl launch`` carry the same deadlines and
settle the same way (:mod:`cvfl.rounds.settlement`). Without a trajectory (the
analytic worlds, whose constant velocities are their truth) the plan passes
unchanged.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from cvfl.rounds.messages import UPLOADING_ROLES, RoundPlan, VehiclePlan
from cvfl.rounds.timeline import on_time

__all__ = ["MOBILITY_METRICS", "no_mobility_metrics", "deliver"]

MOBILITY_METRICS = (
    "n_vehicles_joined",
    "n_vehicles_left",
    "n_lost_trajectory",
    "n_lost_handover",
    "n_forwarded",
    "standing_time_error_mean_s",
    "standing_time_error_p90_s",
    "link_lifetime_error_mean_s",
    "link_lifetime_error_p90_s",
)


def no_mobility_metrics() -> dict:
    """Return the mobility metrics of a world whose estimates are its truth: no churn, no errors."""
    return {name: (0 if name.startswith("n_") else 0.0) for name in MOBILITY_METRICS}


def deliver(plan: RoundPlan, trajectory) -> tuple[RoundPlan, dict, dict[int, str]]:
    """Return the plan with the trajectory's deadlines, the round's mobility metrics, and why the truth made
    each update late that the estimates had on time (``"link"``: a member's V2V link broke first;
    ``"handover"``: an uploader changed cell first; ``"cell"``: an uploader left coverage first).

    ``trajectory`` is a :class:`~cvfl.world.sumo.world.Trajectory` or None.
    An upload to the MEC must arrive while its vehicle is still in its cell
    (``handover = "forward"``: in any cell, arriving ``backhaul_delay_s`` later
    when handed over first), capped by the round deadline; a member's update
    while the pair is still in range, capped by its head's collection deadline.
    ``n_lost_trajectory`` counts the planned updates on time by the estimates
    and late by the truth (handover losses included, also counted in
    ``n_lost_handover``).
    """
    if trajectory is None:
        return plan, no_mobility_metrics(), {}
    by_id = plan.by_id()
    members = [p for p in plan.vehicles if p.role == "member"]
    pair_s = (
        trajectory.pair_lifetime_s([p.vehicle_id for p in members], [p.head_id for p in members])
        if members
        else np.zeros(0)
    )
    link_s = {p.vehicle_id: float(t) for p, t in zip(members, pair_s)}
    cap_s = trajectory.round_deadline_s
    delivered, late, forwarded = [], {}, 0
    for p in plan.vehicles:
        if p.role == "member":
            new = replace(p, deadline_s=min(link_s[p.vehicle_id], by_id[p.head_id].collect_deadline_s))
        elif p.role in UPLOADING_ROLES:
            cell_s, any_cell_s = float(trajectory.in_cell_s[p.vehicle_id]), float(trajectory.covered_s[p.vehicle_id])
            if trajectory.handover == "forward" and cell_s < p.arrival_s <= any_cell_s:
                # the old cell forwards the upload to the MEC over the backhaul
                forwarded += 1
                delay_s = trajectory.backhaul_delay_s
                new = replace(p, arrival_s=p.arrival_s + delay_s, deadline_s=min(any_cell_s + delay_s, cap_s))
            else:
                new = replace(p, deadline_s=min(cell_s, cap_s))
        else:
            new = p
        if on_time(p.arrival_s, p.deadline_s) and not on_time(new.arrival_s, new.deadline_s):
            late[p.vehicle_id] = _why_late(p, trajectory, cap_s)
        delivered.append(new)
    metrics = (
        no_mobility_metrics()
        | trajectory.metrics
        | {
            "n_lost_trajectory": len(late),
            "n_lost_handover": sum(cause == "handover" for cause in late.values()),
            "n_forwarded": forwarded,
        }
    )
    return RoundPlan(plan.round_index, tuple(delivered)), {name: metrics[name] for name in MOBILITY_METRICS}, late


def _why_late(planned: VehiclePlan, trajectory, cap_s: float) -> str:
    """Return why an update on time by the estimates is late on the trajectory (see :func:`deliver`)."""
    if planned.role == "member":
        return "link"
    cell_s, any_cell_s = (
        float(trajectory.in_cell_s[planned.vehicle_id]),
        float(trajectory.covered_s[planned.vehicle_id]),
    )
    # changed cell first, while still covered: on time had it stayed in any cell
    handed_over = cell_s < any_cell_s and on_time(planned.arrival_s, min(any_cell_s, cap_s))
    return "handover" if handed_over else "cell"
