"""``cvfl-server``: the MEC server process. Serves at once; runs the rounds once vehicles joined."""

from __future__ import annotations

import os

# gRPC core logs its own errors to stderr; ours say the same in one line. GRPC_VERBOSITY=debug restores them.
os.environ.setdefault("GRPC_VERBOSITY", "NONE")

import json
import logging
import sys
import threading
import time
from pathlib import Path

import typer

from cvfl.common import cli_options as opt
from cvfl.common.config import dumps_config
from cvfl.common.errors import CvflError
from cvfl.common.memory import memory_line

app = typer.Typer(add_completion=False, pretty_exceptions_enable=False,
                  help="The MEC server: publishes the task, schedules, matches, aggregates.")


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
    events: bool = typer.Option(False, help="Print one JSON line per event on stdout (for cvfl launch)."),
    log_level: str = typer.Option("WARNING", help="Python logging level."),
) -> None:
    """Run the CVFL round engine against remote cvfl-vehicle processes (waits for --vehicles to join)."""
    logging.basicConfig(level=log_level.upper(), format="%(asctime)s %(name)s %(message)s", stream=sys.stderr)
    cfg = opt.resolve(config, set_, data_dir, scenario=scenario, dataset=dataset, model=model, algorithm=algorithm,
                      shift=shift, rounds=rounds, vehicles=vehicles, seed=seed, time_scale=time_scale)
    from cvfl.server.outputs import RunOutputs

    # --out first: a directory in use, read-only or holding a run fails before anyone joins
    with RunOutputs(out, opt.output_mode(resume, force), cfg) as outputs:
        _serve(cfg, listen, outputs, events)


def _serve(cfg, listen: str, outputs, events: bool) -> None:
    from cvfl.server.runner import build_engine, prepare_run, run_engine
    from cvfl.server.service import RemoteFleet, serve as start

    started = time.perf_counter()
    out = outputs.directory
    setup = prepare_run(cfg)
    emit = _emitter(events)
    fleet = RemoteFleet(
        dumps_config(cfg), len(setup.initial_params), setup.task.num_classes, cfg.run.vehicles,
        cfg.network.grace_s, cfg.network.max_message_bytes, time_scale=cfg.network.time_scale,
        on_plan=lambda plan: emit(
            {"event": "plan", "round": plan.round_index,
             "vehicles": [[p.vehicle_id, p.role, p.head_id] for p in plan.vehicles]},
            None),
        on_join=lambda vehicle_id: emit({"event": "joined", "vehicle": vehicle_id}, None),
    )
    try:
        server, port = start(fleet, listen, cfg.network.max_message_bytes)
    except (OSError, RuntimeError) as exc:
        raise CvflError(f"cannot listen on {listen}: {exc}") from None
    host = listen.rsplit(":", 1)[0]
    emit({"event": "listening", "address": f"{host}:{port}"}, f"cvfl-server listening on {host}:{port}; "
         f"waiting for {cfg.run.vehicles} vehicles")
    try:
        joined = fleet.wait_for_vehicles(cfg.run.vehicles, cfg.network.join_timeout_s)
        if not joined:
            raise CvflError(f"no vehicle joined within network.join_timeout_s = {cfg.network.join_timeout_s} s")
        if len(joined) < cfg.run.vehicles:
            logging.getLogger("cvfl.server").warning(
                "starting short of vehicles: %d of %d joined within network.join_timeout_s = %g s",
                len(joined), cfg.run.vehicles, cfg.network.join_timeout_s)
        emit({"event": "started", "vehicles": len(joined)},
             f"{len(joined)} of {cfg.run.vehicles} vehicles connected; starting")
        engine = build_engine(cfg, setup, fleet)
        history, summary = run_engine(engine, cfg, outputs, started=started, vehicles_joined=len(joined),
                                      vehicles_lost=fleet.vehicles_lost, on_round=lambda m: emit(
            {"event": "round", "metrics": m},
            f"round {m['round']}/{cfg.run.rounds}: test_accuracy {m['test_accuracy']:.4f}, heads {m['n_cluster_heads']}, "
            f"participants {m['n_participants']}, lost {m['n_lost']}"))
        emit({"event": "done", "summary": summary}, f"done: final test_accuracy {summary['final_test_accuracy']:.4f}; outputs in {out}/")
    finally:
        fleet.shutdown()
        server.stop(grace=2.0).wait()
        logging.getLogger("cvfl.server").warning(memory_line("server"))


def _emitter(events: bool):
    lock = threading.Lock()  # gRPC threads emit too: one whole line at a time

    def emit(event: dict, text: str | None) -> None:
        if events or text is not None:
            with lock:
                print(json.dumps(event) if events else text, flush=True)

    return emit


def main() -> None:
    opt.run_app(app, "cvfl-server")
