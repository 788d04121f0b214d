"""The MEC server's run as Prometheus metrics: each round's metrics line (``metrics.jsonl``) as counters, gauges
and histograms, and the fleet's live sessions (names and meaning: docs/ops.md)."""

from __future__ import annotations

from collections.abc import Callable

from prometheus_client import Counter, Gauge, Histogram

from cvfl.transport.telemetry import Telemetry

LOST_CAUSES = ("missed", "trajectory", "handover", "rejected_mec", "rejected_head")
"""The causes of ``cvfl_lost_updates_total``: ``missed`` + ``trajectory`` + ``handover`` is a round's ``n_lost``
(the planned training that did not reach the MEC), ``rejected_mec`` its ``rejected_ids`` and ``rejected_head`` its
``head_rejected_ids`` (updates that arrived and were left out)."""

PHASES = {"schedule": "schedule_seconds", "matching": "matching_seconds", "round": "wall_seconds"}
"""The phases of ``cvfl_round_phase_seconds`` and the metrics field each is read from."""

PHASE_BUCKETS_S = (0.001, 0.01, 0.1, 0.5, 1.0, 2.0, 5.0, 10.0, 30.0, 60.0, 120.0, 300.0)


def lost_by_cause(metrics: dict) -> dict[str, int]:
    """Return a round's lost and left-out updates by cause (:data:`LOST_CAUSES`) from its metrics line."""
    lost = int(metrics["n_lost"])
    trajectory = min(lost, int(metrics.get("n_lost_trajectory", 0)))  # its handovers included (docs/outputs.md)
    handover = min(trajectory, int(metrics.get("n_lost_handover", 0)))
    return {  # a counter only grows: never a negative count, whatever a line says
        "missed": lost - trajectory,
        "trajectory": trajectory - handover,
        "handover": handover,
        "rejected_mec": len(metrics["rejected_ids"]),
        "rejected_head": len(metrics["head_rejected_ids"]),
    }


class RunMonitor:
    """The run's metrics in ``telemetry``'s registry: :meth:`record` each round's metrics line as it is written."""

    def __init__(self, telemetry: Telemetry, live_sessions: Callable[[], int] | None = None) -> None:
        r = telemetry.registry
        self.rounds = Counter("cvfl_rounds", "Rounds completed (lines of metrics.jsonl)", registry=r)
        self.round = Gauge("cvfl_round", "The last completed round", registry=r)
        self.participants = Gauge(
            "cvfl_participants", "Vehicles whose training reached the MEC in the last round", registry=r
        )
        self.participants_total = Counter(
            "cvfl_participations", "Vehicles whose training reached the MEC, summed over rounds", registry=r
        )
        self.lost = Counter(
            "cvfl_lost_updates", "Planned updates lost or left out, by cause (docs/ops.md)", ["cause"], registry=r
        )
        for cause in LOST_CAUSES:
            self.lost.labels(cause)  # every cause is in the scrape from the start, at 0
        self.test_accuracy = Gauge("cvfl_test_accuracy", "test_accuracy of the last round", registry=r)
        self.local_accuracy = Gauge("cvfl_local_accuracy_mean", "local_accuracy_mean of the last round", registry=r)
        self.heads = Gauge("cvfl_cluster_heads", "Cluster-heads of the last round", registry=r)
        self.members = Gauge("cvfl_members", "Members of the last round", registry=r)
        self.versions = Gauge("cvfl_model_versions", "Model versions after the last round", registry=r)
        self.resource_blocks = Gauge("cvfl_resource_blocks_used", "V2I resource blocks of the last round", registry=r)
        self.phases = Histogram(
            "cvfl_round_phase_seconds",
            "Wall time of a round's phases: schedule (Step 2), matching (Step 3), the whole round",
            ["phase"],
            buckets=PHASE_BUCKETS_S,
            registry=r,
        )
        if live_sessions is not None:
            sessions = Gauge("cvfl_live_sessions", "Vehicles whose session with the MEC is connected now", registry=r)
            sessions.set_function(live_sessions)

    def record(self, metrics: dict) -> None:
        """Count one round's metrics line (``metrics.jsonl``)."""
        self.rounds.inc()
        self.round.set(metrics["round"])
        self.participants.set(metrics["n_participants"])
        self.participants_total.inc(metrics["n_participants"])
        for cause, count in lost_by_cause(metrics).items():
            self.lost.labels(cause).inc(count)
        self.test_accuracy.set(metrics["test_accuracy"])
        self.local_accuracy.set(metrics["local_accuracy_mean"])
        self.heads.set(metrics["n_cluster_heads"])
        self.members.set(metrics["n_members"])
        self.versions.set(metrics["n_model_versions"])
        self.resource_blocks.set(metrics["rb_used"])
        for phase, field in PHASES.items():
            if field in metrics:
                self.phases.labels(phase).observe(metrics[field])
