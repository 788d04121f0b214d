"""``cvfl-vehicle``: a vehicle agent process (and, when elected, a cluster-head's V2V service)."""

from __future__ import annotations

import os

# gRPC core logs its own errors to stderr; ours say the same in one line. GRPC_VERBOSITY=debug restores them.
os.environ.setdefault("GRPC_VERBOSITY", "NONE")

import logging
import sys
from collections.abc import Iterator
from contextlib import contextmanager

import grpc
import typer

from cvfl.cli import options as opt
from cvfl.core.choices import ATTACKS
from cvfl.core.errors import CvflError, IdentityRefused

app = typer.Typer(
    add_completion=False,
    pretty_exceptions_enable=False,
    help="A vehicle: joins the MEC server, trains, evaluates, serves V2V as cluster-head.",
)


@app.command()
def run(
    server: str = typer.Option(
        ...,
        help="HOST:PORT of the cvfl-server; '-': read it from standard input (one line) once this process has loaded "
        "what it runs on (how cvfl launch starts its vehicles while its server starts).",
    ),
    vehicle_id: str | None = typer.Option(
        None,
        help="This vehicle's id, 0 … K−1, or 'auto': with TLS the id in its certificate (among several in "
        "--tls-dir, the lowest free one); with --insecure, the lowest free id the server has.",
    ),
    vehicle_ids: str | None = typer.Option(
        None,
        help="Run many vehicles in this process, e.g. 0-99 or 0,3,5-7: each with its own certificate (from "
        "--tls-dir), MEC session and V2V port; they share the torch import and the data set.",
    ),
    v2v_listen: str = typer.Option("127.0.0.1:0", help="HOST:PORT for this vehicle's V2V service (port 0: any)."),
    v2v_advertise: str | None = typer.Option(
        None, help="HOST:PORT other vehicles use to reach it (default: --v2v-listen's host); port 0: the bound one."
    ),
    data_dir: opt.DataDir = None,
    tls_dir: opt.TlsDir = None,
    tls_ca: opt.TlsCa = None,
    tls_cert: opt.TlsCert = None,
    tls_key: opt.TlsKey = None,
    tls_crl: opt.TlsCrl = None,
    insecure: opt.Insecure = False,
    allow_task: list[str] | None = typer.Option(
        None, help="A plug-in run.task ('module:callable') this vehicle may run when the server names it (repeatable)."
    ),
    allow_algorithm: list[str] | None = typer.Option(
        None, help="A plug-in run.algorithm this vehicle may run as cluster-head (repeatable)."
    ),
    attack: str | None = typer.Option(
        None, help=f"Make this vehicle malicious whatever the config says: {' | '.join(ATTACKS)} (demos, tests)."
    ),
    attack_scale: float | None = typer.Option(None, help="The attack's s (default: the config's attack.scale)."),
    metrics_listen: opt.MetricsListen = None,
    health_listen: opt.HealthListen = None,
    log_level: str | None = typer.Option(
        None,
        help="Python logging level (default: WARNING, and INFO for the lines saying that a vehicle joined, "
        "what it did in each round and that it finished).",
    ),
) -> None:
    """Join the server, then follow its instructions until it shuts the run down.

    With TLS the vehicle's id is the one its certificate names: --vehicle-id I loads
    vehicle-I.* from --tls-dir; 'auto' takes the only vehicle certificate there, or,
    among several, the lowest that no running vehicle holds (compose replicas).
    """
    logging.basicConfig(
        level=(log_level or "WARNING").upper(), format="%(asctime)s %(name)s %(message)s", stream=sys.stderr
    )
    if log_level is None:  # started by hand: say what the vehicles do, without the rest of INFO
        from cvfl.vehicle.round_log import log as round_log

        round_log.setLevel(logging.INFO)
    if server != "-":
        check_address(server, "--server needs HOST:PORT")
    if attack is not None and attack not in ATTACKS:
        raise CvflError(f"--attack {attack!r} is not one of: {', '.join(ATTACKS)}")
    if attack_scale is not None and (attack is None or attack_scale < 0):
        raise CvflError("--attack-scale needs --attack and a value ≥ 0")
    if (vehicle_id is None) == (vehicle_ids is None):
        raise CvflError("give --vehicle-id ID (one vehicle) or --vehicle-ids 0-99 (many in this process), not both")
    tls_options: opt.TlsOptions = (tls_dir, tls_ca, tls_cert, tls_key, tls_crl, insecure)
    if metrics_listen is not None:
        from cvfl.transport.telemetry import listen_address

        listen_address(metrics_listen)  # a bad address is refused before anything loads
    if health_listen is not None and vehicle_ids is not None:
        raise CvflError("--health-listen answers for one vehicle: not with --vehicle-ids (probe each V2V port)")
    if server == "-":
        server = address_from_stdin()
    common = dict(
        server=server,
        v2v_listen=v2v_listen,
        v2v_advertise=v2v_advertise,
        data_dir=str(data_dir) if data_dir else None,
        allow_tasks=allow_task or (),
        allow_algorithms=allow_algorithm or (),
        attack=(attack, attack_scale),
    )
    with ops_endpoints(metrics_listen, health_listen) as ops:
        common |= ops
        if vehicle_ids is not None:
            _run_host(vehicle_ids, tls_options, common)
        elif vehicle_id is not None:  # one of the two, checked above
            _run_one(vehicle_id, tls_options, common)


def check_address(server: str, problem: str) -> None:
    """Raise CvflError(``problem``, got SERVER) unless ``server`` is HOST:PORT."""
    host, _, port = server.rpartition(":")
    if not host or not port.isdigit():
        raise CvflError(f"{problem}, got {server!r}")


def address_from_stdin() -> str:
    """Return the server's HOST:PORT from standard input's first line (``--server -``), read once the modules a
    vehicle runs on are loaded: the seconds of the torch import pass while the server starts."""
    import cvfl.vehicle.client  # noqa: F401 — what every vehicle loads (torch, gRPC's asyncio side), loaded now
    import cvfl.vehicle.host  # noqa: F401

    line = sys.stdin.readline()
    if not line:
        raise CvflError("--server -: standard input ended before it gave the server's HOST:PORT")
    check_address(line.strip(), "--server -: standard input's first line must be the server's HOST:PORT")
    return line.strip()


@contextmanager
def ops_endpoints(metrics_listen: str | None, health_listen: str | None) -> Iterator[dict]:
    """Serve the process's metrics and its plaintext health port while the block runs; yield the VehicleProcess
    arguments that feed them (docs/ops.md)."""
    from cvfl.transport.probes import V2V, Health, serve_health
    from cvfl.transport.telemetry import Telemetry
    from cvfl.vehicle.monitor import VehicleMonitor

    log = logging.getLogger("cvfl.vehicle")
    ops: dict = {}
    endpoint = health_server = None
    try:
        if metrics_listen is not None:
            telemetry = Telemetry()
            ops |= {"telemetry": telemetry, "monitor": VehicleMonitor(telemetry)}
            endpoint = telemetry.serve(metrics_listen)
            log.warning("metrics on http://%s/metrics", endpoint.address)
        if health_listen is not None:
            ops["health"] = Health([V2V])
            health_server, port = serve_health(ops["health"], health_listen)
            log.warning("plaintext health (grpc.health.v1 Check) on %s:%d", health_listen.rsplit(":", 1)[0], port)
        yield ops
    finally:
        if health_server is not None:
            health_server.stop(grace=None)
        if endpoint is not None:
            endpoint.close()


def _run_one(vehicle_id: str, tls_options: opt.TlsOptions, common: dict) -> None:
    from cvfl.transport.revocation import RevocationWatch, reload_on_sighup
    from cvfl.vehicle.client import VehicleProcess, server_refusal

    if vehicle_id != "auto" and not vehicle_id.isdigit():
        raise CvflError(f"--vehicle-id must be a non-negative integer or 'auto', got {vehicle_id!r}")
    number = -1 if vehicle_id == "auto" else int(vehicle_id)
    tls_dir = tls_options[0]
    if number == -1 and tls_dir is not None and len(list(tls_dir.glob("vehicle-*.crt"))) > 1:
        from cvfl.vehicle.claim import claim_vehicle_id

        number, _claim = claim_vehicle_id(tls_dir)  # replicas sharing one PKI: a certificate each, while we run
    tls = opt.tls_material(*tls_options, None if number == -1 else number)
    if tls is not None:
        if tls.vehicle_id is None:
            raise IdentityRefused(
                "the TLS certificate names no vehicle (cvfl:vehicle:<id>): give a vehicle's certificate"
            )
        if number not in (-1, tls.vehicle_id):
            raise IdentityRefused(f"--vehicle-id {number} but the certificate is vehicle {tls.vehicle_id}'s")
        number = tls.vehicle_id
    # the CA's revocation list, re-read when it changes or on SIGHUP: this vehicle's gate as cluster-head
    watch = RevocationWatch(tls, lambda revoked: process.revoke(revoked), f"vehicle {number}") if tls else None
    process = VehicleProcess(vehicle_id=number, tls=tls, revoked=watch.revoked if watch else frozenset(), **common)
    reload_on_sighup(watch.start() if watch else None)
    try:
        process.run()
    except grpc.RpcError as exc:
        raise server_refusal(exc, common["server"]) from None


def _run_host(vehicle_ids: str, tls_options: opt.TlsOptions, common: dict) -> None:
    from cvfl.core.limits import ensure_open_files
    from cvfl.core.memory import memory_line
    from cvfl.transport import aio
    from cvfl.transport.revocation import RevocationWatch, reload_on_sighup
    from cvfl.vehicle.client import VehicleProcess, server_refusal
    from cvfl.vehicle.host import SharedData, host_failure, parse_vehicle_ids, run_all
    from cvfl.vehicle.round_log import RoundLog

    ids = parse_vehicle_ids(vehicle_ids)
    if not common["v2v_listen"].endswith(":0"):
        raise CvflError(
            f"--vehicle-ids needs --v2v-listen HOST:0 (each vehicle binds its own port), got {common['v2v_listen']!r}"
        )
    if common["v2v_advertise"] is not None and not common["v2v_advertise"].endswith(":0"):
        raise CvflError("--vehicle-ids needs --v2v-advertise HOST:0: each vehicle advertises its own bound port")
    tls_dir, _ca, cert, *_ = tls_options
    if cert is not None:
        raise CvflError("--vehicle-ids needs --tls-dir (a certificate per vehicle), not --tls-cert")
    tls = {k: opt.tls_material(*tls_options, k) for k in ids}  # every certificate checked before any vehicle joins
    for k, material in tls.items():
        if material is not None and material.vehicle_id != k:
            raise IdentityRefused(
                f"vehicle-{k}.crt in {tls_dir} names vehicle {material.vehicle_id}, not {k}: "
                f"its id is the one its certificate names"
            )
    ensure_open_files(4 * len(ids) + 64, f"{len(ids)} vehicles")  # each: its MEC session, V2V port and links
    shared = SharedData(expected=len(ids))
    round_log = RoundLog(len(ids), f"vehicles {vehicle_ids}")  # a line per round for them all, unless they are few

    # one CRL for them all (one --tls-dir), one watch: every vehicle's gate as cluster-head refuses what it names
    def revoke_all(revoked: frozenset[int]) -> None:
        for p in processes.values():
            p.revoke(revoked)

    first_tls = tls[ids[0]]
    watch = RevocationWatch(first_tls, revoke_all, f"vehicles {vehicle_ids}") if first_tls else None
    processes = {
        k: VehicleProcess(
            vehicle_id=k,
            tls=tls[k],
            shared=shared,
            report_memory=False,
            round_log=round_log,
            revoked=watch.revoked if watch else frozenset(),
            **common,
        )
        for k in ids
    }
    reload_on_sighup(watch.start() if watch else None)
    failures = aio.run(run_all(ids, lambda k: processes[k].serve()))  # every vehicle a coroutine on one loop
    round_log.close()
    logging.getLogger("cvfl.vehicle").info(memory_line(f"vehicles {vehicle_ids}"))
    # the failures in the order they happened, each as the error a vehicle process of its own would end with
    errors = {
        k: server_refusal(e, common["server"]) if isinstance(e, grpc.RpcError) else e for k, e in failures.items()
    }
    for k in sorted(errors):
        bug = None if isinstance(errors[k], CvflError) else errors[k]  # a bug keeps its traceback, in the log
        logging.getLogger("cvfl.vehicle").error("vehicle %d failed: %s", k, errors[k], exc_info=bug)
    if errors:
        raise host_failure(errors, len(ids))


def main() -> None:
    opt.run_app(app, "cvfl-vehicle")
