"""What the ``cvfl`` commands print on: the consoles (results on stdout, progress and errors on stderr), the
two-column tables of measures and a run's summary."""

from __future__ import annotations

from pathlib import Path

from rich.console import Console
from rich.table import Table

from cvfl.core.config import Config

console = Console(stderr=True)
out_console = Console()


def print_key_values(title: str, values: dict, header: str = "measure", digits: int = 3) -> None:
    """Print a two-column table of ``values`` (floats with ``digits`` decimals)."""
    table = Table(title=title, show_header=True)
    table.add_column(header)
    table.add_column("value", justify="right")
    for key, value in values.items():
        table.add_row(key, f"{value:.{digits}f}" if isinstance(value, float) else str(value))
    out_console.print(table)


def print_summary(summary: dict, out: Path, config: Config, title: str = "cvfl simulate") -> None:
    """Print the run's summary; its detection rows only when ``config`` has an attack or a defence, its degraded
    row (the causes and their rounds) only when it is degraded."""
    from cvfl.learning.detection import SCORES, attacked, defended
    from cvfl.server.degradation import describe

    if not (attacked(config) or defended(config)):
        summary = {k: v for k, v in summary.items() if k not in (*SCORES, "suspects")}
    degraded = summary["degraded"]
    summary = {k: v for k, v in summary.items() if k != "degraded"} | (
        {"degraded": describe(degraded, summary["rounds"])} if degraded["rounds"] else {}
    )
    print_key_values(f"{title} — summary", summary, header="metric", digits=4)
    out_console.print(f"outputs in {out}/ (config.toml, metrics.jsonl, rounds.jsonl, summary.json)")
