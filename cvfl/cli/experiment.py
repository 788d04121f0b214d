"""``cvfl experiment`` and ``cvfl report`` (paper reproduction; see docs/results.md).

Thin: parse the options, call :mod:`cvfl.experiments` / :mod:`cvfl.report`, print.
"""

from __future__ import annotations

import shlex
from collections import defaultdict
from pathlib import Path

import typer
from rich.measure import Measurement
from rich.padding import Padding
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table
from rich.text import Text

from cvfl.cli import options as opt
from cvfl.cli.output import console, out_console
from cvfl.core.errors import ConfigError, CvflError, RunsFailed

experiment_app = typer.Typer(help="Reproduce the paper's tables and figures.", no_args_is_help=True)


EXPERIMENTS_DIR_HELP = (
    "Directory of experiment TOML files (default: $CVFL_EXPERIMENTS_DIR, else the repository's experiments/)."
)


@experiment_app.command("list")
def list_experiments(
    experiments_dir: Path | None = typer.Option(None, help=EXPERIMENTS_DIR_HELP),
) -> None:
    """List the experiments: name, what of the paper it reproduces, configurations."""
    from cvfl.experiments import find_experiments

    experiments = find_experiments(experiments_dir)
    table = Table(title="cvfl experiments", show_lines=False)
    table.add_column("name", no_wrap=True)
    table.add_column("reproduces", no_wrap=True)
    table.add_column("configurations", justify="right", no_wrap=True)
    table.add_column("title")
    for experiment in experiments:
        table.add_row(experiment.name, experiment.reproduces, str(experiment.n_configurations), experiment.title)
    if Measurement.get(out_console, out_console.options.update_width(10_000), table).maximum <= out_console.width:
        out_console.print(table)
    else:  # the table would wrap the titles a word a line (80 columns): two lines an experiment instead
        out_console.print(Text("cvfl experiments", style="italic"))
        for experiment in experiments:
            n = experiment.n_configurations
            out_console.print(
                Text.assemble(
                    (experiment.name, "bold"), f"  {experiment.reproduces} · {n} configuration{'' if n == 1 else 's'}"
                )
            )
            out_console.print(Padding(Text(experiment.title), (0, 0, 0, 2), expand=False))
    out_console.print(
        "configurations = variants × algorithms, i.e. runs per seed. "
        "Run one with `cvfl experiment run NAME --out DIR`, all with `cvfl experiment run all`."
    )


def _command_line(
    names: list[str],
    seeds: int,
    jobs: int | None,
    rounds: int | None,
    max_vehicles: int | None,
    out: Path,
    ray_address: str | None = None,
    cpus_per_run: float | None = None,
) -> str:
    parts = ["cvfl", "experiment", "run", *names, "--seeds", str(seeds)]
    if ray_address is None or jobs is not None:
        parts += ["--jobs", str(jobs or 1)]
    if ray_address is not None:
        parts += ["--ray", "--ray-address", ray_address, "--ray-cpus-per-run", f"{cpus_per_run or 1.0:g}"]
    if rounds is not None:
        parts += ["--rounds", str(rounds)]
    if max_vehicles is not None:
        parts += ["--max-vehicles", str(max_vehicles)]
    return shlex.join(parts + ["--out", str(out)])


@experiment_app.command("run")
def run(
    names: list[str] = typer.Argument(..., help="Experiment names (see `cvfl experiment list`), TOML paths, or 'all'."),
    out: Path = typer.Option(
        ..., "--out", help="Root output directory: OUT/<experiment>/<variant>/<algorithm>/seed<S>/."
    ),
    seeds: int = typer.Option(5, "--seeds", min=1, help="Run seeds 1 … N."),
    jobs: int | None = typer.Option(
        None,
        "--jobs",
        "-j",
        min=1,
        help="Worker processes (one torch thread each), default 1; "
        "with --ray, the CPUs of the local Ray (default: all).",
    ),
    rounds: int | None = typer.Option(None, "--rounds", min=1, help="Override every run's rounds (smoke runs)."),
    max_vehicles: int | None = typer.Option(
        None, "--max-vehicles", min=2, help="Matching-bench: keep instance sizes up to this (smoke runs)."
    ),
    experiments_dir: Path | None = typer.Option(None, help=EXPERIMENTS_DIR_HELP),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar."),
    ray: bool = typer.Option(
        False,
        "--ray",
        help="Run each run as a Ray task (needs the extra: pip install 'cvfl\\[ray]'); "
        "a local Ray is started unless --ray-address names a cluster.",
    ),
    ray_address: str | None = typer.Option(
        None,
        "--ray-address",
        metavar="ADDRESS",
        help="Ray cluster to run on: 'auto', 'ray://HOST:PORT' or HOST:PORT "
        "(implies --ray); default: a local Ray started in-process.",
    ),
    cpus_per_run: float | None = typer.Option(
        None,
        "--ray-cpus-per-run",
        min=0.01,
        help="With --ray: CPUs Ray reserves for each run, default 1 (its whole part is its torch threads).",
    ),
    set_: opt.TrackingSet = None,
) -> None:
    """Run experiments × variants × algorithms × seeds, in parallel, resumably.

    A run whose summary.json exists for the same configuration is skipped; a
    half-written run, or one finished with another configuration, is redone.
    Configurations whose data set is missing (MNIST) are skipped with a note.
    A failed run is reported with its config and the others go on; the exit
    status is then non-zero. With --ray each run is a Ray task whose output
    files are gathered into --out (no shared file system needed). With
    --set tracking.mlflow=URI each run is an MLflow run, named by its label.
    """
    from cvfl.experiments import expand, log_invocation, resolve_experiments, run_experiments, write_manifests
    from cvfl.experiments.runner import check_tracking_of

    tracking = list(set_ or [])
    for item in tracking:
        if not item.split("=", 1)[0].strip().startswith("tracking."):
            raise ConfigError(
                f"--set {item!r}: cvfl experiment run takes tracking.* keys only (where every run's metrics also "
                "go); the runs' other keys are the experiment file's"
            )

    backend = None
    if ray or ray_address is not None:
        from cvfl.experiments.ray_backend import LOCAL, ray_backend

        ray_address = ray_address or LOCAL
        cpus_per_run = 1.0 if cpus_per_run is None else cpus_per_run
        backend = ray_backend(ray_address, num_cpus=jobs, cpus_per_run=cpus_per_run)
    elif cpus_per_run is not None:
        raise CvflError("--ray-cpus-per-run applies to Ray tasks only: add --ray (or --ray-address)")
    experiments = resolve_experiments(names, experiments_dir)
    seed_list = list(range(1, seeds + 1))
    expansion = expand(experiments, seed_list, out, rounds=rounds, max_vehicles=max_vehicles, tracking=tracking)
    check_tracking_of(expansion.runs)  # a store that cannot be written refuses the sweep before any run
    write_manifests(experiments, expansion, out)
    _print_skipped(expansion.skipped)

    with Progress(
        TextColumn("[bold]experiments"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[last]}"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=console,
        disable=quiet,
    ) as progress:
        bar = progress.add_task("runs", total=None, last="")

        def on_start(count: int) -> None:
            progress.update(bar, total=count)

        def on_done(outcome) -> None:
            if outcome.status != "ok":
                progress.console.print(f"[red]FAILED[/red] {outcome.run.label}: {outcome.error}")
            progress.update(bar, advance=1, last=f"{outcome.run.label} ({outcome.seconds:.0f} s)")

        report = run_experiments(expansion.runs, jobs=jobs or 1, on_start=on_start, on_done=on_done, backend=backend)

    command = _command_line(names, seeds, jobs, rounds, max_vehicles, out, ray_address, cpus_per_run)
    where = f"{jobs or 1} job(s)" if backend is None else f"Ray ({ray_address})"
    log_invocation(
        out,
        command,
        report,
        [e.name for e in experiments],
        seed_list,
        jobs if backend else jobs or 1,
        backend="processes" if backend is None else f"ray:{ray_address}",
    )
    out_console.print(
        f"{len(expansion.runs)} runs: {len(report.ran)} ran ({len(report.stale)} redone with a changed config), "
        f"{len(report.already_done)} already done, {len(report.failed)} failed; "
        f"wall time {report.wall_seconds / 60:.1f} min with {where}. Outputs in {out}/"
    )
    if report.failed:
        for outcome in report.failed:
            run_dir = outcome.run.out_dir
            console.print(
                f"FAILED {outcome.run.label}: {outcome.error}\n"
                f"  config: {run_dir / 'config.toml'}  details: {run_dir / 'error.txt'}"
            )
        # an error, not typer.Exit: cvfl.cli.main turns it into one line and exit code 4 (RUNS_FAILED)
        raise RunsFailed(
            f"{len(report.failed)} of {len(report.ran)} runs failed (listed above; "
            "each run's error.txt has the traceback); the others are saved, rerun to retry"
        )


def _print_skipped(skipped) -> None:
    """Print one line per reason: which variants were not run on this machine."""
    by_reason: dict[str, list[str]] = defaultdict(list)
    for s in skipped:
        by_reason[s.reason].append(f"{s.experiment}/{s.variant}")
    for reason, where in by_reason.items():
        console.print(f"note: skipping {len(where)} configuration(s) ({', '.join(where)}): {reason}")


def report(
    inputs: list[Path] = typer.Argument(
        ..., help="Output directories of `cvfl experiment run` (or single experiments in them)."
    ),
    out: Path = typer.Option(..., "--out", help="Where results.md and figures/ go."),
) -> None:
    """Make the figures (PNG) and the results page (markdown, mean ± std over seeds) from experiment outputs."""
    from cvfl.report import build_report

    result = build_report(inputs, out)
    out_console.print(
        f"{result.page}: {len(result.experiments)} experiment(s), {len(result.figures)} figure(s) in {out / 'figures'}/"
    )
