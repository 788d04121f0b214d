"""Command-line options shared by ``cvfl simulate``, ``cvfl launch`` and ``cvfl-server``."""

from __future__ import annotations

import signal
import sys
from contextlib import AbstractContextManager, nullcontext
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from cvfl.core.choices import ALGORITHMS, DATASETS, MODELS, SCENARIOS
from cvfl.core.config import Config, load_config
from cvfl.core.config_warnings import config_warnings
from cvfl.core.errors import CvflError, ExitCode
from cvfl.core.paths import LATEST, latest_run, link_latest, new_run_directory

if TYPE_CHECKING:
    from cvfl.server.outputs import Mode
    from cvfl.transport.tls import Tls

Scenario = Annotated[str | None, typer.Option(help=f"World: {' | '.join(SCENARIOS)} (default: freeway).")]
Dataset = Annotated[str | None, typer.Option(help=f"Data set: {' | '.join(DATASETS)} (default: fmnist).")]
Model = Annotated[str | None, typer.Option(help=f"Model: {' | '.join(MODELS)} (default: mlp).")]
Algorithm = Annotated[
    str | None,
    typer.Option(
        help=f"{' | '.join(ALGORITHMS)}, or a plug-in 'module:factory' / 'path/to/file.py:factory' (default: cvfl)."
    ),
]
Shift = Annotated[bool | None, typer.Option("--shift/--no-shift", help="Concept shift (label swaps per group).")]
Rounds = Annotated[int | None, typer.Option(help="Communication rounds (default: 50).")]
Vehicles = Annotated[int | None, typer.Option(help="Number of vehicles K (default: 30).")]
Seed = Annotated[int | None, typer.Option(help="Seed of every random choice: python, numpy, torch (default: 0).")]
DataDir = Annotated[Path | None, typer.Option(help="Directory with the IDX files of the data set.")]
ConfigFile = Annotated[Path | None, typer.Option("--config", help="TOML config file (e.g. a run's config.toml).")]
Set = Annotated[
    list[str] | None,
    typer.Option("--set", help="Override any config key, dotted (repeatable): --set radio.resource_blocks=3"),
]
TrackingSet = Annotated[
    list[str] | None,
    typer.Option(
        "--set",
        help="Where every run's metrics also go, tracking.* keys only (repeatable): --set tracking.mlflow=mlruns "
        "(docs/tracking.md); the runs' other keys are the experiment file's.",
    ),
]
TimeScale = Annotated[
    float | None,
    typer.Option(help="Also wait the emulated durations × this factor (1 = real time; sets network.time_scale)."),
]
Out = Annotated[
    Path, typer.Option(help="Output directory: config.toml, metrics.jsonl, rounds.jsonl, summary.json, checkpoint.npz.")
]
Workers = Annotated[
    int | None,
    typer.Option(
        min=1,
        help="Processes the vehicles' training and Step 1 evaluations run on, one torch thread each (default: the "
        "machine's cores; the metrics are the same for every number).",
    ),
]
RunOut = Annotated[
    Path | None,
    typer.Option(
        "--out",
        help="Output directory: config.toml, metrics.jsonl, rounds.jsonl, summary.json, checkpoint.npz (default: a new "
        "runs/COMMAND-DATE-TIME, which runs/latest then links to; with --resume: the run runs/latest names).",
    ),
]
Resume = Annotated[bool, typer.Option("--resume", help="Continue the run in --out from its last checkpointed round.")]
Force = Annotated[
    bool, typer.Option("--force", help="Start over in an --out that holds a run (its outputs are replaced).")
]
TlsDir = Annotated[
    Path | None,
    typer.Option(
        help="PKI directory of `cvfl certs`: mutual TLS with its CA and this "
        "program's certificate (server.* or vehicle-<id>.*)."
    ),
]
TlsCa = Annotated[
    Path | None, typer.Option(help="CA certificate (PEM) instead of --tls-dir; with --tls-cert, --tls-key.")
]
TlsCert = Annotated[Path | None, typer.Option(help="This program's certificate (PEM).")]
TlsKey = Annotated[Path | None, typer.Option(help="This program's private key (PEM).")]
TlsCrl = Annotated[
    Path | None, typer.Option(help="The CA's revocation list (PEM; default with --tls-dir: its crl.pem).")
]
FailOnDegraded = Annotated[
    bool,
    typer.Option(
        "--fail-on-degraded",
        help="Exit 3, in one line naming the cause, if the run ends degraded: a round with no "
        "participant, most updates refused or lost, or most of the fleet missing "
        "(docs/outputs.md); without it such a run exits 0 and says so.",
    ),
]
Insecure = Annotated[
    bool, typer.Option("--insecure", help="Plaintext gRPC, identities as claimed: trusted networks only.")
]
DashboardAddress = Annotated[
    str | None,
    typer.Option(
        "--dashboard",
        metavar="HOST:PORT",
        help="Serve the run's live view on HOST:PORT (e.g. 127.0.0.1:8080; port 0: any free port). Another "
        "address than loopback needs the access token printed with the URL at start (docs/view.md).",
    ),
]


# --tls-dir, --tls-ca, --tls-cert, --tls-key, --tls-crl, --insecure: tls_material's first six arguments
MetricsListen = Annotated[
    str | None,
    typer.Option(
        help="Serve Prometheus metrics over HTTP on HOST:PORT (/metrics, GET only; PORT alone: loopback; docs/ops.md)."
    ),
]
HealthListen = Annotated[
    str | None,
    typer.Option(
        help="Also answer grpc.health.v1 Check in plaintext on HOST:PORT, and nothing else there (Kubernetes' "
        "grpc probe, Docker's HEALTHCHECK; docs/ops.md)."
    ),
]
TlsOptions = tuple[Path | None, Path | None, Path | None, Path | None, Path | None, bool]


def tls_material(
    tls_dir: Path | None,
    ca: Path | None,
    cert: Path | None,
    key: Path | None,
    crl: Path | None,
    insecure: bool,
    vehicle_id: int | None = None,
    server: bool = False,
) -> Tls | None:
    """Return the program's :class:`~cvfl.transport.tls.Tls` from its options, or None with ``--insecure``.

    ``server`` loads ``server.*`` from ``--tls-dir``, else ``vehicle-<vehicle_id>.*``
    (``vehicle_id`` None: the only vehicle certificate there).
    """
    from cvfl.transport.pki import TlsFiles, server_files, vehicle_files
    from cvfl.transport.tls import Tls

    given = [
        name
        for name, value in (
            ("--tls-dir", tls_dir),
            ("--tls-ca", ca),
            ("--tls-cert", cert),
            ("--tls-key", key),
            ("--tls-crl", crl),
        )
        if value is not None
    ]
    if insecure:
        if given:
            raise CvflError(f"--insecure excludes {', '.join(given)}")
        return None
    if tls_dir is not None:
        if ca or cert or key:
            raise CvflError("--tls-dir excludes --tls-ca/--tls-cert/--tls-key: give the directory or the three files")
        files = server_files(tls_dir) if server else vehicle_files(tls_dir, vehicle_id)
        return Tls.load(TlsFiles(files.ca, files.cert, files.key, crl or files.crl))
    if ca and cert and key:
        return Tls.load(TlsFiles(ca, cert, key, crl))
    if given:
        raise CvflError("--tls-ca, --tls-cert and --tls-key go together (or give --tls-dir)")
    raise CvflError(
        "no TLS material: give --tls-dir DIR (make one with `cvfl certs DIR --vehicles N`) or "
        "--tls-ca/--tls-cert/--tls-key; --insecure runs in plaintext"
    )


def dashboard(address: str | None, out: Path, tls: Tls | None = None) -> AbstractContextManager[object]:
    """Return what serves ``--dashboard``'s live view of ``out`` in a ``with`` block (nothing without an address).

    The address and the ``view`` extra are checked now, before the run starts; the server starts on entry.
    """
    if address is None:
        return nullcontext()
    from cvfl.view.serve import Dashboard

    return Dashboard(out, address, tls=(tls.cert, tls.key) if tls is not None else None)


def output_mode(resume: bool, force: bool) -> Mode:
    """Return the RunOutputs mode of the --resume / --force flags."""
    if resume and force:
        raise CvflError("--resume and --force exclude each other: continue the run, or start it over")
    return "resume" if resume else "force" if force else "new"


def resolve(
    config: Path | None,
    overrides: list[str] | None,
    data_dir: Path | None,
    time_scale: float | None = None,
    resume_from: Path | None = None,
    **run_options,
) -> Config:
    """Return the config from file, flags and ``--set`` overrides (flags given as None are unset).

    ``resume_from``: the directory of the run ``--resume`` continues. Without ``--config`` its own
    ``config.toml`` is what the flags change, not the defaults: ``--resume`` alone continues the run
    as it was, and a flag given must agree with the run (the check names the keys that differ).
    """
    if config is None and resume_from is not None and (resume_from / "config.toml").is_file():
        config = resume_from / "config.toml"
    if data_dir is not None:
        run_options["data_dir"] = str(data_dir)
    extra = [f"network.time_scale={time_scale}"] if time_scale is not None else []
    resolved = load_config(config, extra + (overrides or []), **run_options)
    for line in config_warnings(resolved):
        print(f"warning: {line}", file=sys.stderr)
    return resolved


RUNS = Path("runs")  # where simulate and launch put a run given no --out


def run_out(out: Path | None, resume: bool) -> Path | None:
    """Return the --out of simulate and launch: the one given; with --resume alone, the run runs/latest names;
    else None: a new directory (:func:`new_out`), made once the checks passed."""
    if out is not None or not resume:
        return out
    out = latest_run(RUNS)
    print(f"resuming {out} ({RUNS / LATEST})", file=sys.stderr)
    return out


def new_out(command: str) -> Path:
    """Return a new ``runs/COMMAND-DATE-TIME`` for a run given no --out, runs/latest linked to it; say so."""
    out = new_run_directory(RUNS, command)
    note = link_latest(RUNS, out)
    print(f"outputs in {out}/ ({note or f'{RUNS / LATEST} links to it'})", file=sys.stderr)
    return out


class Terminated(BaseException):
    """SIGTERM arrived (``kill``, ``docker stop``, ``cvfl launch`` ending its children): unwinds like Ctrl-C."""


def _terminate(signum: int, frame: object) -> None:
    raise Terminated


def run_app(app: typer.Typer, prog: str) -> None:
    """Run a typer app: one clear line and the exit code of docs/exit-codes.md (:class:`ExitCode`), never a traceback
    for an error the user can act on. Every cvfl program ends here: its codes are mapped in this one place."""
    signal.signal(signal.SIGTERM, _terminate)  # finally blocks run (the server stops, --out is released): exit 143
    try:
        # Without standalone mode, typer returns (not raises) an exit code, e.g. 130 after Ctrl-C.
        code = app(standalone_mode=False, prog_name=prog)
        if isinstance(code, int) and code != ExitCode.SUCCESS:
            print(f"{prog}: interrupted" if code == ExitCode.INTERRUPTED else f"{prog}: exit {code}", file=sys.stderr)
            sys.exit(code)
    except typer.Exit as exc:
        sys.exit(exc.exit_code)
    except (typer.Abort, KeyboardInterrupt):
        print(f"{prog}: interrupted", file=sys.stderr)
        sys.exit(ExitCode.INTERRUPTED)
    except Terminated:
        print(f"{prog}: terminated", file=sys.stderr)
        sys.exit(ExitCode.TERMINATED)
    except typer.TyperException as exc:  # usage errors of typer's (vendored) click
        print(f"{prog}: error: {exc.format_message()}", file=sys.stderr)
        sys.exit(ExitCode.USAGE)
    except CvflError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        sys.exit(exc.exit_code)
