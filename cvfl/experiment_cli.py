"""``cvfl experiment`` and ``cvfl report`` (paper reproduction; see docs/results.md)."""

from __future__ import annotations

import typer

experiment_app = typer.Typer(help="Reproduce the paper's tables and figures.", no_args_is_help=True)


def report() -> None:
    """Make figures and tables from experiment outputs (not built yet)."""
    raise typer.Exit(2)
