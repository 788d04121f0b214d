"""A vehicle process's own metrics (``cvfl-vehicle --metrics-listen``): the rounds its vehicles took part in, their
updates and what became of them, and their evaluations; beside the RPC metrics of their V2V services
(:mod:`cvfl.transport.telemetry`). Names: docs/ops.md."""

from __future__ import annotations

from prometheus_client import Counter

from cvfl.transport.telemetry import Telemetry

RECEIVERS = {"member": "head", "head": "mec", "direct": "mec"}
"""Where a role's update goes (``to`` of ``cvfl_vehicle_updates_total``); any other uploading role: the MEC."""


class VehicleMonitor:
    """The counters of the vehicles of one process (a host's vehicles share them)."""

    def __init__(self, telemetry: Telemetry) -> None:
        r = telemetry.registry
        self.rounds = Counter("cvfl_vehicle_rounds", "Rounds a vehicle trained in, by its role", ["role"], registry=r)
        self.updates = Counter(
            "cvfl_vehicle_updates",
            "Updates sent, by receiver (head, mec) and result (accepted, refused: late, lost, rejected)",
            ["to", "result"],
            registry=r,
        )
        self.update_bytes = Counter(
            "cvfl_vehicle_update_bytes",
            "Bytes of the update tensors their receivers accepted, by receiver",
            ["to"],
            registry=r,
        )
        self.evaluations = Counter("cvfl_vehicle_evaluations", "Step 1 evaluations answered", registry=r)
        for to in ("head", "mec"):
            self.update_bytes.labels(to)
            for result in ("accepted", "refused"):
                self.updates.labels(to, result)

    def took_part(self, role: str, refused: bool, update_bytes: int) -> None:
        """Count one round of one vehicle: its role, and its update's fate and size."""
        to = RECEIVERS.get(role, "mec")
        self.rounds.labels(role).inc()
        self.updates.labels(to, "refused" if refused else "accepted").inc()
        if not refused:
            self.update_bytes.labels(to).inc(update_bytes)
