"""The ``cvfl`` command line: simulate, data, bench. Thin: parse, call, print."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import typer
from rich.progress import BarColumn, Progress, TextColumn

from cvfl.cli import options as opt
from cvfl.cli.progress import round_progress, run_label
from cvfl.core.choices import DATASETS
from cvfl.core.config import Config
from cvfl.core.errors import CvflError

if TYPE_CHECKING:
    from cvfl.server.outputs import Mode

app = typer.Typer(
    help="Clustered vehicular federated learning: simulate, benchmark, fetch data.",
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
)


def _print_version(value: bool) -> None:
    if value:
        from cvfl import __version__

        print(f"cvfl {__version__}")
        raise typer.Exit()


@app.callback()
def _options(
    version: bool = typer.Option(
        False, "--version", callback=_print_version, is_eager=True, help="Print cvfl's version and exit."
    ),
) -> None:
    pass


data_app = typer.Typer(help="Data sets: download MNIST / Fashion-MNIST into the cache.", no_args_is_help=True)
app.add_typer(data_app, name="data")
# -- sub-command modules register here (each owns its own file) --
from cvfl.cli.bench import bench_app  # noqa: E402
from cvfl.cli.experiment import experiment_app, report  # noqa: E402

app.add_typer(bench_app, name="bench")
app.add_typer(experiment_app, name="experiment")
app.command("report")(report)
# -- end of sub-command modules --

from cvfl.cli.output import console, out_console, print_key_values, print_summary  # noqa: E402


@app.command()
def simulate(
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
    out: opt.RunOut = None,
    resume: opt.Resume = False,
    force: opt.Force = False,
    fail_on_degraded: opt.FailOnDegraded = False,
    workers: opt.Workers = None,
    dashboard: opt.DashboardAddress = None,
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar."),
) -> None:
    """Run the CVFL process (or vanilla FL) in-process and write its metrics."""
    mode, out, cfg = _checked_run(
        "simulate",
        out,
        resume,
        force,
        config,
        set_,
        data_dir,
        scenario=scenario,
        dataset=dataset,
        model=model,
        algorithm=algorithm,
        shift=shift,
        rounds=rounds,
        vehicles=vehicles,
        seed=seed,
    )
    from cvfl.report.run_plot import plot_run
    from cvfl.simulation import run_simulation
    from cvfl.vehicle.pool import default_workers

    label = run_label(cfg, f"{cfg.run.dataset}-{cfg.run.model}", *(["shift"] if cfg.run.shift else []))
    with opt.dashboard(dashboard, out), _progress(quiet) as progress:
        bar = progress.add_task(label, total=cfg.run.rounds, acc="-", heads="-", part="-")

        def on_round(m: dict) -> None:
            progress.update(
                bar, advance=1, acc=f"{m['test_accuracy']:.3f}", heads=m["n_cluster_heads"], part=m["n_participants"]
            )

        history, summary = run_simulation(
            cfg, out, on_round, mode=mode, plot=plot_run, workers=workers or default_workers()
        )
    print_summary(summary, out, cfg)
    _refuse_if_degraded(summary, fail_on_degraded)


@app.command()
def launch(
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
    out: opt.RunOut = None,
    resume: opt.Resume = False,
    force: opt.Force = False,
    insecure: bool = typer.Option(
        False, "--insecure", help="Plaintext gRPC (default: mutual TLS with a PKI made for the run in OUT/tls)."
    ),
    per_process: str = typer.Option(
        "auto",
        help="Vehicles per cvfl-vehicle process (--vehicle-ids): a number, or 'auto' = vehicles / CPU cores, "
        "at most 500.",
    ),
    fail_on_degraded: opt.FailOnDegraded = False,
    metrics_listen: opt.MetricsListen = None,
    dashboard: opt.DashboardAddress = None,
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar."),
) -> None:
    """Run the same process as `cvfl simulate` as real processes: one cvfl-server and N cvfl-vehicle on loopback."""
    from cvfl.launch import launch as run_launch
    from cvfl.launch import per_process_count

    mode, out, cfg = _checked_run(
        "launch",
        out,
        resume,
        force,
        config,
        set_,
        data_dir,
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
    group = per_process_count(per_process, cfg.run.vehicles)
    label = run_label(cfg, f"{cfg.run.vehicles} vehicles")
    with opt.dashboard(dashboard, out), _progress(quiet) as progress:  # served by this process: it knows --out
        # the phases first: processes starting, vehicles joining; then the rounds
        bar = progress.add_task(
            f"starting {cfg.run.vehicles} vehicles", total=cfg.run.rounds, acc="-", heads="-", part="-"
        )
        joined: set[int] = set()

        def on_event(event: dict) -> None:
            if event["event"] == "joined" and len(joined) < cfg.run.vehicles:
                joined.add(event["vehicle"])
                progress.update(bar, description=f"joined {len(joined)}/{cfg.run.vehicles}")
            elif event["event"] == "started":
                progress.update(bar, description=label)
            elif event["event"] == "metrics":  # the server's --metrics-listen (docs/ops.md)
                progress.console.print(f"metrics on http://{event['address']}/metrics")
            if event["event"] == "round":
                m = event["metrics"]
                progress.update(
                    bar,
                    advance=1,
                    acc=f"{m['test_accuracy']:.3f}",
                    heads=m["n_cluster_heads"],
                    part=m["n_participants"],
                )

        server_args = ["--metrics-listen", metrics_listen] if metrics_listen else []
        summary = run_launch(
            cfg, out, on_event, mode=mode, tls=not insecure, per_process=group, extra_server_args=server_args
        )
    print_summary(summary, out, cfg, "cvfl launch")
    _refuse_if_degraded(summary, fail_on_degraded)


def _refuse_if_degraded(summary: dict, fail_on_degraded: bool) -> None:
    """--fail-on-degraded: exit 3 in one line naming the causes if the run ended degraded (its outputs written)."""
    if fail_on_degraded:
        from cvfl.server.degradation import refuse_degraded

        refuse_degraded(summary)


def _checked_run(
    command: str,
    out: Path | None,
    resume: bool,
    force: bool,
    config: Path | None,
    overrides: list[str] | None,
    data_dir: Path | None,
    **flags,
) -> tuple[Mode, Path, Config]:
    """Return the mode, output directory and config of a simulate or launch run, refused (if it must be) before
    torch, the data set or any process: an --out in use or holding a run, nothing to resume, no data set."""
    from cvfl.learning.datasets import locate_dataset
    from cvfl.server.outputs import check_outputs
    from cvfl.server.tracking import check_tracking

    mode, out = opt.output_mode(resume, force), opt.run_out(out, resume)
    cfg = opt.resolve(config, overrides, data_dir, resume_from=out if resume else None, **flags)
    if out is not None:
        check_outputs(out, mode, cfg, f"cvfl {command}")
    check_tracking(cfg)  # a store that cannot be written refuses the run before it starts
    if not cfg.run.task:
        locate_dataset(cfg.run.dataset, cfg.run.data_dir or None)
    return mode, out or opt.new_out(command), cfg


def _progress(quiet: bool) -> Progress:
    return round_progress(console, quiet)  # fits 80 columns: see cvfl.cli.progress


@app.command()
def status(run_dir: Path = typer.Argument(..., help="A run's output directory (--out).")) -> None:
    """Say where a run stands, live or dead: running, finished, or stopped at a round (resumable)."""
    from cvfl.server.status import run_status

    print_key_values(f"cvfl status — {run_dir}", run_status(run_dir), header="field", digits=4)


@app.command()
def plot(
    run_dirs: list[Path] = typer.Argument(
        ..., help="Output directories of runs (--out of simulate, launch, cvfl-server)."
    ),
    out: Path = typer.Option(Path("runs/plot.png"), help="The PNG to write."),
) -> None:
    """Draw test accuracy, participants, lost updates and cluster-heads per round of single runs, as one PNG.

    The round of update clustering (Step 5), where a run has one, is marked on every panel.
    """
    from cvfl.report.run_plot import plot_runs

    out_console.print(f"wrote {plot_runs(run_dirs, out)}")


@app.command("plot-round")
def plot_round_command(
    run_dir: Path = typer.Argument(..., help="The output directory of a run."),
    round_: int = typer.Option(1, "--round", help="The round to draw, from 1."),
    out: Path = typer.Option(Path("runs/round.png"), help="The PNG to write."),
) -> None:
    """Draw one round: vehicles, cluster-heads, clusters and cells (SUMO worlds: with their traffic), as a PNG."""
    from cvfl.report.round_plot import plot_round

    out_console.print(f"wrote {plot_round(run_dir, round_, out)}")


@app.command()
def view(
    run_dir: Path = typer.Argument(..., help="A run's output directory (--out), finished or running."),
    listen: str = typer.Option(
        "127.0.0.1:8080",
        metavar="HOST:PORT",
        help="Where to serve the page (port 0: any free port). Another address than loopback needs the access "
        "token printed with the URL.",
    ),
) -> None:
    """Serve the live view of a run directory: a finished run replayed round by round, a running one followed.

    The page reads the directory alone (rounds.jsonl, metrics.jsonl, summary.json, config.toml); docs/view.md.
    Ctrl-C stops it.
    """
    from cvfl.view.serve import Dashboard, serve_until_interrupted

    if not (run_dir / "config.toml").is_file() and not (run_dir / "metrics.jsonl").is_file():
        raise CvflError(f"{run_dir} holds no run (no config.toml, no metrics.jsonl): give a run's --out")
    serve_until_interrupted(Dashboard(run_dir, listen))


@app.command()
def certs(
    directory: Path = typer.Argument(..., help="The PKI directory (created with mode 0700 if missing)."),
    vehicles: int | None = typer.Option(None, help="Create: a new CA, the server's certificate, vehicles 0..N-1's."),
    server_name: list[str] | None = typer.Option(
        None,
        help="With --vehicles: a DNS name or IP address the server is reached by (repeatable; "
        "localhost, 127.0.0.1 and ::1 always).",
    ),
    add: int | None = typer.Option(None, help="Issue N more vehicle certificates from the directory's CA."),
    revoke: list[int] | None = typer.Option(None, help="Put vehicle I's certificate on crl.pem (repeatable)."),
    days: int = typer.Option(3650, help="Validity of new certificates in days."),
) -> None:
    """Write the certificates of mutual TLS: a CA, the server's, one per vehicle, and a CRL.

    A vehicle's identity is the URI SAN cvfl:vehicle:<i> of its certificate, vehicle-<i>.crt.

    Hand a vehicle ca.crt, crl.pem and its vehicle-<i>.crt/.key; the server ca.crt, crl.pem and server.crt/.key.

    Only ca.key must stay with the operator: it issues and revokes.
    """
    from cvfl.transport import pki

    if sum(mode is not None for mode in (vehicles, add, revoke)) != 1:
        raise CvflError("give exactly one of --vehicles N (create), --add N or --revoke I: cvfl certs DIR --vehicles 3")
    if server_name and vehicles is None:
        raise CvflError(
            "--server-name goes with --vehicles: the server's certificate is written when the PKI is created"
        )

    def span(ids: list[int]) -> str:
        return f"vehicle-{ids[0]}" + (f"..{ids[-1]}" if len(ids) > 1 else "") + ".crt/.key"

    if revoke is not None:
        if missing := [i for i in revoke if not pki.vehicle_files(directory, i).cert.is_file()]:
            raise CvflError(f"no vehicle-{missing[0]}.crt in {directory}: nothing revoked")  # all or none
        for vehicle_id in revoke:
            pki.revoke(directory, vehicle_id)
        print(f"revoked {', '.join(f'vehicle-{i}' for i in revoke)} in {directory / 'crl.pem'}")
        return
    if vehicles is not None:
        pki.create(directory, vehicles, server_name or (), days)
        print(f"wrote ca.crt/.key, server.crt/.key, {span(list(range(vehicles)))}, crl.pem to {directory}")
    elif add is not None:  # exactly one of the three, checked above
        print(f"wrote {span(pki.add(directory, add, days))} to {directory} (same CA)")
    if (tree := pki.exposed_to_git(directory)) is not None:
        console.print(
            f"warning: {directory} is inside the git work tree {tree} and not ignored: `git add -A` would "
            f"commit its keys (ca.key issues every identity); add it to {tree / '.gitignore'}",
            markup=False,
            highlight=False,
            soft_wrap=True,
        )


@data_app.command("download")
def data_download(
    name: str = typer.Argument(..., help=f"Data set: {' | '.join(DATASETS)}"),
    cache_dir: Path | None = typer.Option(None, help="Cache directory Default: $CVFL_DATA_DIR or ~/.cache/cvfl.."),
    mirror: list[str] | None = typer.Option(None, help="Base URL to try instead of the canonical ones (repeatable)."),
) -> None:
    """Download a data set's four IDX files (sha256-checked) into the cache."""
    from rich.progress import DownloadColumn, TaskID, TransferSpeedColumn

    from cvfl.learning.download import download_dataset

    with Progress(
        TextColumn("{task.description}"), BarColumn(), DownloadColumn(), TransferSpeedColumn(), console=console
    ) as progress:
        bars: dict[str, TaskID] = {}

        def report(file_name: str, done: int, total: int | None) -> None:
            if file_name not in bars:
                bars[file_name] = progress.add_task(file_name, total=total)
            progress.update(bars[file_name], completed=done, total=total)

        path = download_dataset(name, cache_dir=cache_dir, mirrors=mirror or None, progress=report)
    out_console.print(f"{name}: ready in {path}")


def main() -> None:
    """Entry point: one clear line and a non-zero exit on bad input, never a traceback."""
    opt.run_app(app, "cvfl")


if __name__ == "__main__":
    main()
