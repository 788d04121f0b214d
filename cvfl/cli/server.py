"""``cvfl-server``: the MEC server process. Serves at once; runs the rounds once vehicles joined."""

from __future__ import annotations

import os

# gRPC core logs its own errors to stderr; ours say the same in one line. GRPC_VERBOSITY=debug restores them.
os.environ.setdefault("GRPC_VERBOSITY", "NONE")

import json
import logging
import math
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import typer

from cvfl.cli import options as opt
from cvfl.core.config import dumps_config, without_tracking
from cvfl.core.errors import QuorumLost
from cvfl.core.memory import memory_line
from cvfl.transport.bounds import run_limits

app = typer.Typer(
    add_completion=False,
    pretty_exceptions_enable=False,
    help="The MEC server: publishes the task, schedules, matches, aggregates.",
)


@app.command()
def serve(
    listen: str = typer.Option("0.0.0.0:50051", help="HOST:PORT to serve gRPC on (port 0: any free port)."),
    scenario: opt.Scenario = None,
    dataset: opt.Dataset = None,
    model: opt.Model = None,
    algorithm: opt.Algorithm = None,
    shift: opt.Shift = None,
    rounds: opt.Rounds = None,
    vehicles: opt.Vehicles = None,
    seed: opt.Seed = None,
    data_dir: opt.DataDir = None,
    config: opt.ConfigFile = None,
    set_: opt.Set = None,
    time_scale: opt.TimeScale = None,
    out: opt.Out = Path("runs/server"),
    resume: opt.Resume = False,
    force: opt.Force = False,
    tls_dir: opt.TlsDir = None,
    tls_ca: opt.TlsCa = None,
    tls_cert: opt.TlsCert = None,
    tls_key: opt.TlsKey = None,
    tls_crl: opt.TlsCrl = None,
    insecure: opt.Insecure = False,
    fail_on_degraded: opt.FailOnDegraded = False,
    dashboard: opt.DashboardAddress = None,
    events: bool = typer.Option(False, help="Print one JSON line per event on stdout (for cvfl launch)."),
    metrics_listen: opt.MetricsListen = None,
    health_listen: opt.HealthListen = None,
    reflection: bool = typer.Option(
        True, "--reflection/--no-reflection", help="Serve gRPC server reflection (grpcurl list; docs/ops.md)."
    ),
    linger_s: float = typer.Option(
        0.0,
        "--linger-s",
        min=0.0,
        max=3600.0,
        help="After the run, keep answering health (NOT_SERVING) and metrics this many seconds before exiting, "
        "so that a scraper sees the last round.",
    ),
    log_level: str = typer.Option("WARNING", help="Python logging level."),
    lock_fd: int | None = typer.Option(
        None, "--lock-fd", hidden=True, help="The lock of --out, taken already: cvfl launch hands it over."
    ),
) -> None:
    """Run the CVFL round engine against remote cvfl-vehicle processes (waits for --vehicles to join).

    Over mutual TLS (--tls-dir or --tls-ca/--tls-cert/--tls-key) every vehicle is the one
    its certificate names; a change of the revocation list (seen within a second, or at SIGHUP)
    ends revoked sessions and reaches every cluster-head.
    """
    logging.basicConfig(level=log_level.upper(), format="%(asctime)s %(name)s %(message)s", stream=sys.stderr)
    mode = opt.output_mode(resume, force)
    if metrics_listen is not None:
        from cvfl.transport.telemetry import listen_address

        listen_address(metrics_listen)  # a bad address is refused before anything loads
    cfg = opt.resolve(
        config,
        set_,
        data_dir,
        resume_from=out if resume else None,
        scenario=scenario,
        dataset=dataset,
        model=model,
        algorithm=algorithm,
        shift=shift,
        rounds=rounds,
        vehicles=vehicles,
        seed=seed,
        time_scale=time_scale,
    )
    tls = opt.tls_material(tls_dir, tls_ca, tls_cert, tls_key, tls_crl, insecure, server=True)
    from cvfl.learning.datasets import locate_dataset
    from cvfl.server.outputs import RunOutputs, check_outputs
    from cvfl.server.tracking import check_tracking

    # refusals before torch and the data set are loaded (with --lock-fd, cvfl launch holds the lock)
    check_outputs(out, mode, cfg, "cvfl-server", held=lock_fd is not None)
    check_tracking(cfg)
    if not cfg.run.task:
        locate_dataset(cfg.run.dataset, cfg.run.data_dir or None)
    # --out first: a directory in use, read-only or holding a run fails before anyone joins
    view = opt.dashboard(dashboard, out, tls)  # its address and extra checked before the run starts
    with RunOutputs(out, mode, cfg, "cvfl-server", lock_fd) as outputs, view:
        summary = _serve(cfg, listen, outputs, events, tls, Ops(metrics_listen, health_listen, reflection, linger_s))
    if fail_on_degraded:
        from cvfl.server.degradation import refuse_degraded

        refuse_degraded(summary)


@dataclass(frozen=True)
class Ops:
    """What the operator asked to see of the run: metrics, a plaintext health port, reflection, a last window."""

    metrics_listen: str | None = None
    health_listen: str | None = None
    reflection: bool = True
    linger_s: float = 0.0


def _serve(cfg, listen: str, outputs, events: bool, tls, ops: Ops) -> dict:
    """Return the summary of the run served on ``listen``, once its last round is done."""
    from cvfl.report.run_plot import plot_run
    from cvfl.server.degradation import describe
    from cvfl.server.monitor import RunMonitor
    from cvfl.server.runner import build_engine, prepare_run, run_engine
    from cvfl.server.service import RemoteFleet
    from cvfl.server.service import serve as start
    from cvfl.transport.guard import Gate
    from cvfl.transport.probes import (
        MEC,
        MEC_JOIN,
        NOT_SERVING,
        SERVING,
        Health,
        ProbeGate,
        probe_handlers,
        serve_health,
    )
    from cvfl.transport.revocation import RevocationWatch, reload_on_sighup
    from cvfl.transport.telemetry import Telemetry

    log = logging.getLogger("cvfl.server")
    quorum = max(1, math.ceil(cfg.network.quorum * cfg.run.vehicles - 1e-9))

    started = time.perf_counter()
    out = outputs.directory
    setup = prepare_run(cfg)
    emit = _emitter(events)
    # read now, re-read when crl.pem changes or on SIGHUP (once the fleet it revokes in serves)
    watch = RevocationWatch(tls, lambda revoked: _revoke(fleet, revoked, log), "cvfl-server") if tls else None
    fleet = RemoteFleet(
        dumps_config(without_tracking(cfg)),  # the vehicles need not know where the MEC's metrics also go
        len(setup.initial_params),
        setup.task.num_classes,
        cfg.run.vehicles,
        cfg.network.grace_s,
        cfg.network.max_message_bytes,
        time_scale=cfg.network.time_scale,
        on_plan=lambda plan: emit(
            {
                "event": "plan",
                "round": plan.round_index,
                "vehicles": [[p.vehicle_id, p.role, p.head_id] for p in plan.vehicles],
            },
            None,
        ),
        on_join=lambda vehicle_id: emit({"event": "joined", "vehicle": vehicle_id}, None),
        gate=Gate(
            tls=tls is not None,
            max_call_s=cfg.network.grace_s,
            revoked=watch.revoked if watch else frozenset(),
            first_message_s=cfg.network.first_message_s,
        ),
        quorum=quorum,
        limits=run_limits(cfg, len(setup.initial_params), setup.task.num_classes),
    )
    engine = build_engine(cfg, setup, fleet)
    if outputs.checkpoint is not None:
        engine.check(outputs.checkpoint)  # a checkpoint that does not fit this run is refused before anyone joins
    # grpc.health.v1: "" and cvfl.v1.Mec while the rounds run; cvfl.v1.Mec/Join while vehicles may join (readiness)
    health = Health([MEC, MEC_JOIN])
    probes = ProbeGate(tls is not None, lambda: fleet.gate.revoked, cfg.network.first_message_s)
    telemetry = Telemetry() if ops.metrics_listen else None
    monitor = RunMonitor(telemetry, fleet.live_sessions) if telemetry is not None else None
    server, port = start(
        fleet,
        listen,
        cfg.network.max_message_bytes,
        tls,
        probe_handlers(health, [MEC], probes, reflection=ops.reflection),
        [telemetry.interceptor()] if telemetry is not None else [],
    )
    health.set(SERVING, [MEC_JOIN])
    health_listen = ops.health_listen
    health_server = serve_health(health, health_listen) if health_listen else None
    endpoint = telemetry.serve(ops.metrics_listen) if telemetry is not None and ops.metrics_listen else None
    if watch is not None:
        reload_on_sighup(watch.start())
    else:
        log.warning("serving in plaintext (--insecure): anyone who reaches %s can act as any vehicle", listen)
    host = listen.rsplit(":", 1)[0]
    emit(
        {"event": "listening", "address": f"{host}:{port}"},
        f"cvfl-server listening on {host}:{port}; waiting for {cfg.run.vehicles} vehicles",
    )
    if endpoint is not None:
        emit({"event": "metrics", "address": endpoint.address}, f"metrics on http://{endpoint.address}/metrics")
    if health_server is not None and health_listen:
        health_address = f"{health_listen.rsplit(':', 1)[0]}:{health_server[1]}"
        emit({"event": "health", "address": health_address}, f"plaintext health check on {health_address}")
    try:
        joined = fleet.wait_for_vehicles(cfg.run.vehicles, cfg.network.join_timeout_s)
        if len(joined) < quorum:
            raise QuorumLost(
                f"{len(joined)} of {cfg.run.vehicles} vehicles joined within network.join_timeout_s = "
                f"{cfg.network.join_timeout_s:g} s; network.quorum needs {quorum}"
            )
        if len(joined) < cfg.run.vehicles:
            log.warning(
                "starting short of vehicles: %d of %d joined within network.join_timeout_s = %g s",
                len(joined),
                cfg.run.vehicles,
                cfg.network.join_timeout_s,
            )
        emit(
            {"event": "started", "vehicles": len(joined)},
            f"{len(joined)} of {cfg.run.vehicles} vehicles connected; starting",
        )
        health.set(SERVING, ["", MEC])

        def on_round(m: dict) -> None:
            if monitor is not None:
                monitor.record(m)
            emit(
                {"event": "round", "metrics": m},
                f"round {m['round']}/{cfg.run.rounds}: test_accuracy {m['test_accuracy']:.4f}, "
                f"heads {m['n_cluster_heads']}, participants {m['n_participants']}, lost {m['n_lost']}",
            )

        history, summary = run_engine(
            engine,
            cfg,
            outputs,
            started=started,
            vehicles_joined=len(joined),
            vehicles_lost=fleet.vehicles_lost,
            plot=plot_run,
            on_round=on_round,
        )
        if summary["status"] == "degraded":
            log.warning("the run ended degraded: %s", describe(summary["degraded"], summary["rounds"]))
        emit(
            {"event": "done", "summary": summary},
            f"done ({summary['status']}): final test_accuracy {summary['final_test_accuracy']:.4f}; outputs in {out}/",
        )
        health.set(NOT_SERVING)
        if ops.linger_s > 0:  # the fleet stays connected: every process's metrics are final and still served
            log.info("lingering %g s (--linger-s): health NOT_SERVING, metrics final", ops.linger_s)
            time.sleep(ops.linger_s)
        return summary
    finally:
        health.set(NOT_SERVING)
        fleet.shutdown()
        server.stop(grace=2.0)
        if health_server is not None:
            health_server[0].stop(grace=None)
        if endpoint is not None:
            endpoint.close()
        log.info(memory_line("server"))


def _revoke(fleet, revoked: frozenset[int], log) -> None:
    """The revocation list grew: refuse these certificates, end their sessions, tell the fleet's heads."""
    cut = fleet.revoke(revoked)
    log.warning("revocation list reloaded: %d revoked certificate(s); sessions ended: %s", len(revoked), cut or "none")


def _emitter(events: bool):
    lock = threading.Lock()  # gRPC threads emit too: one whole line at a time

    def emit(event: dict, text: str | None) -> None:
        if events or text is not None:
            with lock:
                print(json.dumps(event) if events else text, flush=True)

    return emit


def main() -> None:
    opt.run_app(app, "cvfl-server")
