"""``cvfl-vehicle``: a vehicle agent process (and, when elected, a cluster-head's V2V service)."""

from __future__ import annotations

import os

# gRPC core logs its own errors to stderr; ours say the same in one line. GRPC_VERBOSITY=debug restores them.
os.environ.setdefault("GRPC_VERBOSITY", "NONE")

import logging
import signal
import sys
from typing import Optional

import grpc
import typer

from cvfl.common import cli_options as opt
from cvfl.common.choices import ATTACKS
from cvfl.common.errors import CvflError

app = typer.Typer(add_completion=False, pretty_exceptions_enable=False,
                  help="A vehicle: joins the MEC server, trains, evaluates, serves V2V as cluster-head.")


@app.command()
def run(
    server: str = typer.Option(..., help="HOST:PORT of the cvfl-server."),
    vehicle_id: str = typer.Option(..., help="This vehicle's id, 0 … K−1, or 'auto': with TLS the id in its certificate "
                                                "(among several in --tls-dir, the lowest free one); with --insecure, the "
                                                "lowest free id the server has."),
    v2v_listen: str = typer.Option("127.0.0.1:0", help="HOST:PORT for this vehicle's V2V service (port 0: any)."),
    v2v_advertise: Optional[str] = typer.Option(None, help="HOST:PORT other vehicles use to reach it (default: --v2v-listen's host)."),
    data_dir: opt.DataDir = None,
    tls_dir: opt.TlsDir = None,
    tls_ca: opt.TlsCa = None,
    tls_cert: opt.TlsCert = None,
    tls_key: opt.TlsKey = None,
    tls_crl: opt.TlsCrl = None,
    insecure: opt.Insecure = False,
    allow_task: Optional[list[str]] = typer.Option(
        None, help="A plug-in run.task ('module:callable') this vehicle may run when the server names it (repeatable)."),
    allow_algorithm: Optional[list[str]] = typer.Option(
        None, help="A plug-in run.algorithm this vehicle may run as cluster-head (repeatable)."),
    attack: Optional[str] = typer.Option(
        None, help=f"Make this vehicle malicious whatever the config says: {' | '.join(ATTACKS)} (demos, tests)."),
    attack_scale: Optional[float] = typer.Option(None, help="The attack's s (default: the config's attack.scale)."),
    log_level: str = typer.Option("WARNING", help="Python logging level."),
) -> None:
    """Join the server, then follow its instructions until it shuts the run down.

    With TLS the vehicle's id is the one its certificate names: --vehicle-id I loads
    vehicle-I.* from --tls-dir; 'auto' takes the only vehicle certificate there, or,
    among several, the lowest that no running vehicle holds (compose replicas).
    """
    logging.basicConfig(level=log_level.upper(), format="%(asctime)s %(name)s %(message)s", stream=sys.stderr)
    from cvfl.vehicle.client import VehicleProcess

    host, _, port = server.rpartition(":")
    if not host or not port.isdigit():
        raise CvflError(f"--server needs HOST:PORT, got {server!r}")
    if vehicle_id != "auto" and not vehicle_id.isdigit():
        raise CvflError(f"--vehicle-id must be a non-negative integer or 'auto', got {vehicle_id!r}")
    number = -1 if vehicle_id == "auto" else int(vehicle_id)
    if number == -1 and tls_dir is not None and len(list(tls_dir.glob("vehicle-*.crt"))) > 1:
        from cvfl.vehicle.claim import claim_vehicle_id

        number, _claim = claim_vehicle_id(tls_dir)  # replicas sharing one PKI: a certificate each, while we run
    tls = opt.tls_material(tls_dir, tls_ca, tls_cert, tls_key, tls_crl, insecure, None if number == -1 else number)
    if tls is not None:
        if tls.vehicle_id is None:
            raise CvflError("the TLS certificate names no vehicle (cvfl:vehicle:<id>): give a vehicle's certificate")
        if number not in (-1, tls.vehicle_id):
            raise CvflError(f"--vehicle-id {number} but the certificate is vehicle {tls.vehicle_id}'s")
        number = tls.vehicle_id
    if attack is not None and attack not in ATTACKS:
        raise CvflError(f"--attack {attack!r} is not one of: {', '.join(ATTACKS)}")
    if attack_scale is not None and (attack is None or attack_scale < 0):
        raise CvflError("--attack-scale needs --attack and a value ≥ 0")
    process = VehicleProcess(server, number, v2v_listen, v2v_advertise, str(data_dir) if data_dir else None, tls=tls,
                             allow_tasks=allow_task or (), allow_algorithms=allow_algorithm or (),
                             attack=(attack, attack_scale))
    signal.signal(signal.SIGHUP, lambda *_: process.reload_revocations())
    try:
        process.run()
    except grpc.RpcError as exc:
        raise CvflError(f"server {server}: {exc.code().name} {exc.details()}") from None


def main() -> None:
    opt.run_app(app, "cvfl-vehicle")
