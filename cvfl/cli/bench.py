"""``cvfl bench``: the benchmarks of :mod:`cvfl.bench` (and Table IV's matching time) from the command line."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.table import Table

from cvfl.bench.peers.rows import ROWS as PEERS_ROWS
from cvfl.cli import options as opt
from cvfl.cli.output import out_console, print_key_values
from cvfl.core.config import load_config
from cvfl.core.errors import CvflError, RunsFailed

bench_app = typer.Typer(
    help="Benchmarks: matching solvers, scheduler, simulation overhead, cvfl against plain PyTorch and Flower.",
    no_args_is_help=True,
)


@bench_app.command("matching")
def bench_matching(
    max_vehicles: int = typer.Option(20_000, help="Largest vehicle count."),
    quick: bool = typer.Option(False, help="Small sizes only (a smoke run)."),
) -> None:
    """Time the exact and ILP matching solvers and the scheduler; check the solvers agree."""
    from cvfl.experiments.matching_time import run_matching_bench, run_scheduling_bench

    sizes = [n for n in (25, 50, 75, 100, 125, 250, 500, 1000, 2000, 5000, 10000, 20000) if n <= max_vehicles]
    if quick:
        sizes = [n for n in sizes if n <= 250]
    rows = run_matching_bench(sizes=tuple(sizes))
    table = Table(title="matching: exact vs PuLP/CBC (20% heads)")
    for column in ("family", "vehicles", "N_max", "exact ms", "CBC ms", "speed-up", "agree"):
        table.add_column(column, justify="right")
    for r in rows:
        ilp = r.get("ilp_ms")
        table.add_row(
            r["family"],
            str(r["n_vehicles"]),
            str(r["n_max"]),
            f"{r['exact_ms']:.2f}",
            "-" if ilp is None else f"{ilp:.1f}",
            "-" if ilp is None else f"{ilp / r['exact_ms']:.0f}×",
            "-" if r.get("agree") is None else ("yes" if r["agree"] else "NO"),
        )
    out_console.print(table)
    sched = run_scheduling_bench(sizes=(1000, 10_000, 100_000) if not quick else (1000,))
    table = Table(title="scheduling: c_k + greedy knapsack (exclusive RBs)")
    table.add_column("vehicles", justify="right")
    table.add_column("ms", justify="right")
    for r in sched:
        table.add_row(str(r["n_vehicles"]), f"{r['schedule_ms']:.2f}")
    out_console.print(table)
    if any(r.get("agree") is False for r in rows):
        raise RunsFailed("the exact solver and PuLP/CBC disagree on at least one instance")


@bench_app.command("simulate")
def bench_simulate(
    rounds: int = typer.Option(50, help="Rounds of the freeway FMNIST-MLP run."),
    seed: int = typer.Option(0),
    set_: opt.Set = None,
) -> None:
    """Compare a cvfl simulate run with a plain PyTorch loop doing the same SGD steps and evaluations."""
    from cvfl.bench.overhead import run_overhead_bench

    cfg = load_config(None, set_ or [], rounds=rounds, seed=seed)
    result = run_overhead_bench(cfg)
    print_key_values(f"simulation overhead: {rounds} rounds freeway {cfg.run.dataset}-{cfg.run.model}", result)


@bench_app.command("mobility")
def bench_mobility(
    rounds: int = typer.Option(50, help="Rounds of the freeway runs (paper: 50)."),
    city_vehicles: int = typer.Option(1000, help="FL vehicles of the sumo-city round timing (0: skip it)."),
    city_rounds: int = typer.Option(3, help="Rounds of the sumo-city run."),
    repeats: int = typer.Option(2, help="Alternating runs of each freeway world; the fastest of each counts."),
    seed: int = typer.Option(0),
    set_: opt.Set = None,
) -> None:
    """Time sumo-freeway against the analytic freeway (same config), and sumo-city rounds outside training."""
    from cvfl.bench.mobility import run_mobility_bench

    cfg = load_config(None, set_ or [], rounds=rounds, seed=seed)
    result = run_mobility_bench(cfg, city_vehicles=city_vehicles, city_rounds=city_rounds, repeats=repeats)
    print_key_values(
        f"SUMO mobility: {rounds} rounds sumo-freeway vs freeway, {city_vehicles} vehicles in sumo-city", result
    )


@bench_app.command("aggregation")
def bench_aggregation(
    experiment: str = typer.Option("robustness", help="The experiment whose defences (its honest runs) are timed."),
    vehicles: int = typer.Option(30, help="Vehicles of each run."),
    rounds: int = typer.Option(10, help="Rounds of each run."),
    seed: int = typer.Option(0),
) -> None:
    """Time both aggregation tiers of each defence in a cvfl simulate run: their share of the round's wall time."""
    from cvfl.bench.aggregation import run_aggregation_bench
    from cvfl.experiments.schema import resolve_experiments

    rows = run_aggregation_bench(resolve_experiments([experiment])[0], vehicles, rounds, seed)
    table = Table(title=f"aggregation time: {vehicles} vehicles, {rounds} rounds, no attacker")
    for column in ("defence", "MEC rule", "head rule", "head ms/round", "MEC ms/round", "round s", "share"):
        table.add_column(column, justify="left" if column in ("defence", "MEC rule", "head rule") else "right")
    for r in rows:
        table.add_row(
            r["defence"],
            r["mec"],
            r["head"],
            f"{r['head_ms_per_round']:.1f}",
            f"{r['mec_ms_per_round']:.1f}",
            f"{r['round_s']:.2f}",
            f"{100 * r['share']:.2f} %",
        )
    out_console.print(table)
    print_key_values(
        "largest share",
        {"defence": max(rows, key=lambda r: r["share"])["defence"], "share": max(r["share"] for r in rows)},
    )


@bench_app.command("streams")
def bench_streams(
    vehicles: int = typer.Option(5000, min=1, help="Vehicle sessions the load generator opens, one connection each."),
    rounds: int = typer.Option(3, min=1, help="Step 1 rounds the server runs with every session open."),
    versions: int = typer.Option(1, min=1, help="Model versions each vehicle fetches before its feedback."),
    generators: int = typer.Option(2, min=1, help="Load-generator processes the sessions are spread over."),
    timeout_s: float = typer.Option(300.0, min=1, help="Bound on the whole bench, in seconds."),
    fetch: bool = typer.Option(
        True,
        help="Each vehicle downloads every version before its feedback (--no-fetch: "
        "it reports at once, to see what the downloads cost).",
    ),
    parameters: int = typer.Option(
        1000,
        min=1,
        help="Parameters of the model (float32). Versions of 64 KiB in all "
        "travel inside EVALUATE; larger ones are fetched.",
    ),
) -> None:
    """Hold N vehicle sessions on one MEC server over loopback: Step 1 time with all of them, and the server's memory."""
    from cvfl.bench.streams import run_streams_bench

    result = run_streams_bench(vehicles, rounds, versions, generators, timeout_s, fetch, parameters)
    print_key_values(f"MEC server with {vehicles} open vehicle sessions, {rounds} Step 1 rounds", result)
    if result["connected"] < vehicles or min(result["feedbacks_per_round"], default=0) < vehicles:
        raise RunsFailed(
            f"only {result['connected']} of {vehicles} sessions connected, and "
            f"{result['feedbacks_per_round']} reported per round"
        )


@bench_app.command("launch")
def bench_launch(
    vehicles: int = typer.Option(30, help="Vehicle processes."),
    rounds: int = typer.Option(16, help="Rounds of each run (round 1 is left out of the means: warm-up)."),
    seed: int = typer.Option(0),
    per_process: str = typer.Option("auto", help="Vehicles per cvfl-vehicle process, as `cvfl launch --per-process`."),
    baseline_per_process: int | None = typer.Option(
        None, help="Also launch with this many vehicles per process (1: a process per vehicle) and compare start-up."
    ),
    workers: opt.Workers = None,
    set_: opt.Set = None,
) -> None:
    """Compare networked rounds (cvfl launch) with in-process rounds (cvfl simulate on --workers processes, and on
    one); start-up; memory per process."""
    from cvfl.bench.networked import run_networked_bench
    from cvfl.launch import per_process_count

    cfg = load_config(None, set_ or [], vehicles=vehicles, rounds=rounds, seed=seed)
    result = run_networked_bench(cfg, per_process_count(per_process, vehicles), baseline_per_process, workers)
    print_key_values(f"networked vs in-process: {vehicles} vehicles, {rounds} rounds", result)


@bench_app.command("observe")
def bench_observe(
    vehicles: int = typer.Option(30, help="Vehicles of each run."),
    rounds: int = typer.Option(16, help="Rounds of each run (round 1 is left out: warm-up)."),
    pairs: int = typer.Option(3, min=1, help="Plain and watched runs of each (alternated A B B A …)."),
    transport: str = typer.Option("launch", help="launch or simulate (which has no --metrics-listen)."),
    observers: str = typer.Option(
        "", help="Comma-separated, of view, metrics, tracking (default: all that the transport has)."
    ),
    scrape_every: float = typer.Option(15.0, help="Seconds between scrapes of --metrics-listen (Prometheus' default)."),
    seed: int = typer.Option(0),
    set_: opt.Set = None,
) -> None:
    """What watching a run costs a round: --dashboard with a client, --metrics-listen scraped, both tracking stores."""
    from cvfl.bench.observe import run_observe_bench

    cfg = load_config(None, set_ or [], vehicles=vehicles, rounds=rounds, seed=seed)
    chosen = tuple(o.strip() for o in observers.split(",") if o.strip()) or None
    try:
        result = run_observe_bench(cfg, pairs, transport, chosen, scrape_every_s=scrape_every)
    except ValueError as error:
        raise CvflError(str(error)) from None
    print_key_values(f"watched vs plain {transport} runs: {vehicles} vehicles, {rounds} rounds", result)
    if not result["same_non_timing_metrics"]:
        raise RunsFailed("a watched run's metrics differ from the plain run's: watching changed the run")


@bench_app.command("peers")
def bench_peers(
    clients: int = typer.Option(30, min=1, help="Clients (vehicles), each with its Fashion-MNIST shards."),
    per_round: int = typer.Option(6, min=1, help="Clients sampled each round."),
    rounds: int = typer.Option(30, min=1, help="Rounds."),
    seed: int = typer.Option(0),
    rows: str = typer.Option("all", help="Rows to run, comma-separated, or all: " + ", ".join(PEERS_ROWS) + "."),
    out: Path = typer.Option(Path("runs/peers"), help="Directory of the workload, the rows' logs and peers.json."),
    timeout_s: float = typer.Option(3600.0, min=1, help="Bound on each row, in seconds (then it is ended)."),
) -> None:
    """Run one FedAvg workload in plain PyTorch, cvfl simulate, cvfl launch and Flower; check it is one computation."""
    from cvfl.bench.peers.harness import DIFFERENT, run_peers_bench
    from cvfl.bench.peers.report import HEADER, figure, markdown, ratio_lines, table_rows

    chosen = list(PEERS_ROWS) if rows == "all" else [r.strip() for r in rows.split(",") if r.strip()]
    unknown = [r for r in chosen if r not in PEERS_ROWS]
    if unknown or not chosen:
        raise typer.BadParameter(f"unknown rows {unknown}; choose among {', '.join(PEERS_ROWS)}", param_hint="--rows")
    if per_round > clients:
        raise typer.BadParameter(f"{per_round} clients a round of {clients}", param_hint="--per-round")

    def progress(row: dict) -> None:
        out_console.print(f"{row['row']}: {row['status']}" + (f", {row['reason']}" if "reason" in row else ""))

    report = run_peers_bench(clients, per_round, rounds, seed, chosen, out, timeout_s, on_row=progress)
    table = Table(title=f"cvfl bench peers: {clients} clients, {per_round} a round, {rounds} rounds, seed {seed}")
    for column in HEADER:
        table.add_column(column, justify="left" if column in ("row", "verdict") else "right")
    for cells in table_rows(report, long_names=False):
        table.add_row(*cells)
    out_console.print(table)
    for line in ratio_lines(report):
        out_console.print(line)
    (out / "peers.md").write_text(markdown(report))
    figure(report, out / "peers.png")
    out_console.print(f"saved {out / 'peers.json'}, {out / 'peers.md'}, {out / 'peers.png'}")
    failed = [r["row"] for r in report["rows"] if r["status"] == "failed"]
    different = [r["row"] for r in report["rows"] if r.get("verdict") == DIFFERENT]
    if failed or different:
        raise RunsFailed(
            "; ".join(
                ([f"rows that failed: {', '.join(failed)}"] if failed else [])
                + ([f"rows that ran a different computation: {', '.join(different)}"] if different else [])
            )
        )
