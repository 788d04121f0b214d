"""``cvfl-vehicle``: a vehicle agent process (and, when elected, a cluster-head's V2V service)."""

from __future__ import annotations

import os

# gRPC core logs its own errors to stderr; ours say the same in one line. GRPC_VERBOSITY=debug restores them.
os.environ.setdefault("GRPC_VERBOSITY", "NONE")

import logging
import sys
from typing import Optional

import grpc
import typer

from cvfl.common import cli_options as opt
from cvfl.common.errors import CvflError

app = typer.Typer(add_completion=False, pretty_exceptions_enable=False,
                  help="A vehicle: joins the MEC server, trains, evaluates, serves V2V as cluster-head.")


@app.command()
def run(
    server: str = typer.Option(..., help="HOST:PORT of the cvfl-server."),
    vehicle_id: str = typer.Option(..., help="This vehicle's id, 0 … K−1, or 'auto' (the server assigns a free one)."),
    v2v_listen: str = typer.Option("127.0.0.1:0", help="HOST:PORT for this vehicle's V2V service (port 0: any)."),
    v2v_advertise: Optional[str] = typer.Option(None, help="HOST:PORT other vehicles use to reach it (default: --v2v-listen's host)."),
    data_dir: opt.DataDir = None,
    log_level: str = typer.Option("WARNING", help="Python logging level."),
) -> None:
    """Join the server, then follow its instructions until it shuts the run down."""
    logging.basicConfig(level=log_level.upper(), format="%(asctime)s %(name)s %(message)s", stream=sys.stderr)
    from cvfl.vehicle.client import VehicleProcess

    host, _, port = server.rpartition(":")
    if not host or not port.isdigit():
        raise CvflError(f"--server needs HOST:PORT, got {server!r}")
    if vehicle_id != "auto" and not vehicle_id.isdigit():
        raise CvflError(f"--vehicle-id must be a non-negative integer or 'auto', got {vehicle_id!r}")
    number = -1 if vehicle_id == "auto" else int(vehicle_id)
    process = VehicleProcess(server, number, v2v_listen, v2v_advertise, str(data_dir) if data_dir else None)
    try:
        process.run()
    except grpc.RpcError as exc:
        raise CvflError(f"server {server}: {exc.code().name} {exc.details()}") from None


def main() -> None:
    opt.run_app(app, "cvfl-vehicle")
