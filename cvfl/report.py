"""``cvfl report``: figures (PNG) and a markdown results page from ``cvfl experiment run`` outputs.

Reads ``<experiment>/experiment.json`` (the manifest written by the runner) and
every finished run below it, then draws one figure per experiment in the
paper's style and writes ``results.md`` with mean ± std over seeds next to the
paper's numbers.  Headless: figures are :class:`matplotlib.figure.Figure`
objects rendered by the Agg backend, never through ``pyplot``.

Figure kinds, chosen by the experiment's ``[report] figure``:

``curves``
    a metric against the communication round, CVFL against vanilla FL, the
    mean line with a ± std band over seeds; one panel per variant (or per
    value of ``panel_by``), one row per metric in ``curves``.
``grid``
    Tables II/III: a per-round count against the number of RBs, one line per
    (variant, model size), the paper's values in black.
``matching``
    Table IV: matching time against vehicles, log-log, both solvers.

Notes of an experiment may quote computed numbers with placeholders:
``{{ours:VARIANT:ALGORITHM:METRIC}}`` (mean ± std over seeds),
``{{mean:VARIANT:ALGORITHM:METRIC}}`` (the mean only) and
``{{gap:VARIANT[:BASELINE_VARIANT]:METRIC}}`` (CVFL − vanilla FL, paired by seed).
"""

from __future__ import annotations

import json
import re
import textwrap
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure
from matplotlib.ticker import NullFormatter, ScalarFormatter

from cvfl.common.config import Config, load_config
from cvfl.common.errors import ConfigError

__all__ = [
    "ExperimentData",
    "ReportResult",
    "build_report",
    "load_experiments",
    "metric_values",
    "plot_curves",
    "plot_grid",
    "plot_matching",
    "render_page",
]

ALGORITHM_NAMES = {"cvfl": "CVFL", "vanilla": "vanilla FL"}
ALGORITHM_COLORS = {"cvfl": "tab:blue", "vanilla": "tab:orange"}

#: Per-run scalar metrics: name → (table heading, unit).
RUN_METRICS: dict[str, tuple[str, str]] = {
    "final_test_accuracy": ("final test accuracy", "%"),
    "final_local_accuracy": ("final local accuracy", "%"),
    "local_spread": ("spread of local accuracy over vehicles", "%"),
    "best_test_accuracy": ("best test accuracy", "%"),
    "n_participants": ("participants per round", "vehicles"),
    "n_cluster_heads": ("cluster-heads per round", "vehicles"),
    "n_members": ("members per round", "vehicles"),
    "n_lost": ("lost updates per round", "vehicles"),
    "final_n_model_versions": ("model versions at the end", "count"),
}

#: Per-round curves: name → (axis label with unit, scale).
CURVE_METRICS: dict[str, tuple[str, float]] = {
    "test_accuracy": ("test accuracy (%)", 100.0),
    "local_accuracy_mean": ("mean local accuracy (%)", 100.0),
    "train_loss": ("training loss (cross-entropy, nats)", 1.0),
    "n_participants": ("participants (vehicles)", 1.0),
    "n_cluster_heads": ("cluster-heads (vehicles)", 1.0),
    "n_model_versions": ("model versions (count)", 1.0),
}

ROUND_LABEL = "communication round"


# --------------------------------------------------------------------------- #
# Loading
# --------------------------------------------------------------------------- #


@dataclass
class Run:
    """One finished run: its seed, summary and per-round metrics (or bench rows)."""

    seed: int
    summary: dict[str, Any]
    metrics: list[dict[str, Any]] = field(default_factory=list)
    rows: list[dict[str, Any]] = field(default_factory=list)
    config: Config | None = None


@dataclass
class ExperimentData:
    """An experiment's manifest and its finished runs by (variant, algorithm)."""

    manifest: dict[str, Any]
    directory: Path
    runs: dict[tuple[str, str], list[Run]] = field(default_factory=dict)

    @property
    def name(self) -> str:
        return self.manifest["name"]

    @property
    def report(self) -> dict[str, Any]:
        return self.manifest.get("report", {})

    def variant(self, name: str) -> dict[str, Any]:
        """Return the manifest entry of variant ``name``."""
        for v in self.manifest["variants"]:
            if v["name"] == name:
                return v
        raise KeyError(name)

    def ran(self) -> list[dict[str, Any]]:
        """Return the variants with at least one finished run."""
        return [v for v in self.manifest["variants"] if any(self.runs.get((v["name"], a)) for a in v["algorithms"])]


def _read_run(directory: Path, kind: str) -> Run | None:
    """Return the finished run in ``directory``, or None if it has not finished."""
    try:
        summary = json.loads((directory / "summary.json").read_text())
        seed = int(directory.name.removeprefix("seed"))
    except (OSError, ValueError):
        return None
    if kind == "matching-bench":
        return Run(seed, summary, rows=json.loads((directory / "rows.json").read_text()))
    metrics = [json.loads(line) for line in (directory / "metrics.jsonl").read_text().splitlines() if line.strip()]
    try:
        config = load_config(directory / "config.toml")
    except ConfigError:
        config = None
    return Run(seed, summary, metrics=metrics, config=config)


def _load_one(directory: Path) -> ExperimentData:
    manifest = json.loads((directory / "experiment.json").read_text())
    data = ExperimentData(manifest, directory)
    for variant in manifest["variants"]:
        for algorithm in variant["algorithms"]:
            runs = []
            for seed_dir in sorted((directory / variant["name"] / algorithm).glob("seed*")):
                run = _read_run(seed_dir, manifest["kind"])
                if run is not None:
                    runs.append(run)
            data.runs[(variant["name"], algorithm)] = sorted(runs, key=lambda r: r.seed)
    return data


def load_experiments(inputs: Sequence[str | Path]) -> list[ExperimentData]:
    """Return every experiment found in ``inputs``: output roots or single experiment directories.

    Raises
    ------
    ConfigError
        If an input does not exist or holds no ``experiment.json``.
    """
    found: dict[str, ExperimentData] = {}
    for item in inputs:
        directory = Path(item)
        if not directory.is_dir():
            raise ConfigError(f"{directory} is not a directory (expected the --out of `cvfl experiment run`)")
        candidates = [directory] if (directory / "experiment.json").is_file() else sorted(
            p.parent for p in directory.glob("*/experiment.json"))
        if not candidates:
            raise ConfigError(f"{directory} holds no experiment outputs (no experiment.json); run `cvfl experiment run` first")
        for candidate in candidates:
            data = _load_one(candidate)
            found[data.name] = data
    return [found[name] for name in sorted(found)]


# --------------------------------------------------------------------------- #
# Numbers
# --------------------------------------------------------------------------- #


def _training_rounds(metrics: list[dict]) -> list[dict]:
    """Return the rounds that trained (Step 5's raw-upload round excluded)."""
    return [m for m in metrics if not m.get("clustering_round")] or metrics


def run_metric(run: Run, metric: str) -> float:
    """Return one run's value of ``metric``, accuracies in %.

    ``metric`` is a name of :data:`RUN_METRICS`, or ``CURVE@ROUND`` for a
    per-round value of :data:`CURVE_METRICS` at one round (``test_accuracy@24``).
    """
    if "@" in metric:
        name, _, at = metric.partition("@")
        if name not in CURVE_METRICS:
            raise KeyError(f"unknown per-round metric {name!r}; known: {', '.join(CURVE_METRICS)}")
        row = next((m for m in run.metrics if m["round"] == int(at)), None)
        if row is None:
            raise KeyError(f"no round {at} in a {len(run.metrics)}-round run")
        return row[name] * CURVE_METRICS[name][1]
    last = run.metrics[-1] if run.metrics else {}
    if metric == "final_test_accuracy":
        return 100.0 * last["test_accuracy"]
    if metric == "best_test_accuracy":
        return 100.0 * max(m["test_accuracy"] for m in run.metrics)
    if metric == "final_local_accuracy":
        return 100.0 * last["local_accuracy_mean"]
    if metric == "local_spread":
        return 100.0 * last["local_accuracy_std"]
    if metric == "final_n_model_versions":
        return float(last["n_model_versions"])
    if metric in ("n_participants", "n_cluster_heads", "n_members", "n_lost"):
        return float(np.mean([m[metric] for m in _training_rounds(run.metrics)]))
    raise KeyError(f"unknown metric {metric!r}; known: {', '.join(RUN_METRICS)}")


def metric_values(runs: Sequence[Run], metric: str) -> dict[int, float]:
    """Return ``{seed: value}`` of ``metric`` over ``runs``."""
    return {r.seed: run_metric(r, metric) for r in runs if r.metrics}


def _mean_std(values: Sequence[float]) -> tuple[float, float]:
    array = np.asarray(list(values), dtype=float)
    return float(array.mean()), float(array.std(ddof=1)) if array.size > 1 else 0.0


def _fmt(mean: float, std: float | None = None, digits: int = 2, sign: bool = False) -> str:
    text = f"{mean:+.{digits}f}" if sign else f"{mean:.{digits}f}"
    return text if std is None else f"{text} ± {std:.{digits}f}"


def _fmt_published(value: Any, digits: int = 2) -> str:
    """Return a published value ([mean, std], a number, or text) for a table cell."""
    if isinstance(value, str):
        return value
    if isinstance(value, (list, tuple)):
        mean, std = value
        return f"{mean:g} ± {std:g}"
    return f"{value:g}"


def _published_mean(value: Any) -> float | None:
    if isinstance(value, (list, tuple)):
        return float(value[0])
    if isinstance(value, (int, float)):
        return float(value)
    return None


def _ours(data: ExperimentData, variant: str, algorithm: str, metric: str) -> tuple[float, float, int] | None:
    values = metric_values(data.runs.get((variant, algorithm), []), metric)
    if not values:
        return None
    mean, std = _mean_std(values.values())
    return mean, std, len(values)


def _gap(data: ExperimentData, variant: str, baseline: str, metric: str) -> tuple[float, float, int] | None:
    """Return CVFL − vanilla FL of ``metric``, paired by seed: (mean, std, n seeds)."""
    cvfl = metric_values(data.runs.get((variant, "cvfl"), []), metric)
    vanilla = metric_values(data.runs.get((baseline, "vanilla"), []), metric)
    seeds = sorted(set(cvfl) & set(vanilla))
    if not seeds:
        return None
    mean, std = _mean_std([cvfl[s] - vanilla[s] for s in seeds])
    return mean, std, len(seeds)


_PLACEHOLDER = re.compile(r"\{\{\s*(ours|mean|gap)\s*:([^}]*)\}\}")


def fill_placeholders(text: str, data: ExperimentData) -> str:
    """Return ``text`` with its ``{{ours|mean|gap:...}}`` placeholders replaced by computed numbers."""

    def replace(match: re.Match) -> str:
        kind, args = match.group(1), [a.strip() for a in match.group(2).split(":")]
        try:
            if kind == "gap":
                variant, baseline, metric = (args[0], args[0], args[1]) if len(args) == 2 else args
                value = _gap(data, variant, baseline, metric)
                return "n/a" if value is None else _fmt(value[0], value[1], 1, sign=True)
            variant, algorithm, metric = args
            value = _ours(data, variant, algorithm, metric)
            if value is None:
                return "n/a"
            return _fmt(value[0], value[1]) if kind == "ours" else _fmt(value[0])
        except (ValueError, KeyError) as exc:
            return f"**[bad placeholder {match.group(0)}: {exc}]**"

    return _PLACEHOLDER.sub(replace, text)


# --------------------------------------------------------------------------- #
# Figures
# --------------------------------------------------------------------------- #


def _panels(data: ExperimentData) -> list[tuple[str, list[dict]]]:
    """Return (panel title, variants) for a curves figure, in manifest order; unrun variants left out."""
    by = data.report.get("panel_by", "variant")
    labels = data.report.get("panel_labels", {})
    panels: dict[str, list[dict]] = {}
    for variant in data.ran():
        if variant.get("panel"):
            key = variant["panel"]
        elif by == "variant":
            key = variant["label"]
        else:
            key = str(variant["config"].get(by, variant["matrix"].get(by)))
        panels.setdefault(key, []).append(variant)
    return [(labels.get(key, key), variants) for key, variants in panels.items()]


def _line_label(algorithm: str, variant: dict, panel_title: str) -> str:
    """Return a legend entry: the method, and the variant unless the panel title already names it."""
    name = ALGORITHM_NAMES.get(algorithm, algorithm)
    return name if variant["label"] == panel_title else f"{name} · {variant['label']}"


def _curve(runs: Sequence[Run], metric: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return (rounds, mean, std over seeds) of a per-round metric, truncated to the shortest run."""
    scale = CURVE_METRICS[metric][1]
    length = min(len(r.metrics) for r in runs)
    values = np.array([[m[metric] * scale for m in r.metrics[:length]] for r in runs], dtype=float)
    rounds = np.array([m["round"] for m in runs[0].metrics[:length]])
    std = values.std(axis=0, ddof=1) if len(runs) > 1 else np.zeros(length)
    return rounds, values.mean(axis=0), std


def _clustering_round(runs: Sequence[Run]) -> int | None:
    for m in runs[0].metrics if runs else []:
        if m.get("clustering_round"):
            return int(m["round"])
    return None


def plot_curves(data: ExperimentData) -> Figure:
    """Return the curves figure: metric against round, mean ± std band over seeds, CVFL against vanilla FL."""
    curves = data.report.get("curves", ["test_accuracy"])
    panels = _panels(data)
    if not panels:
        raise ValueError(f"{data.name}: no finished runs to plot")
    width = max(7.0, 4.4 * len(panels))
    figure = Figure(figsize=(width, 3.1 * len(curves) + 1.6), layout="constrained")
    axes = figure.subplots(len(curves), len(panels), squeeze=False, sharex="col")
    shades = ["tab:blue", "tab:green", "tab:purple", "tab:red", "tab:cyan"]
    for column, (title, variants) in enumerate(panels):
        lines = [(v, a) for v in variants for a in v["algorithms"] if data.runs.get((v["name"], a))]
        for row, metric in enumerate(curves):
            ax = axes[row][column]
            cvfl_index = 0
            step5 = None
            for variant, algorithm in lines:
                runs = data.runs[(variant["name"], algorithm)]
                rounds, mean, std = _curve(runs, metric)
                if algorithm == "cvfl":
                    color = shades[cvfl_index % len(shades)]
                    cvfl_index += 1
                else:
                    color = ALGORITHM_COLORS.get(algorithm, "tab:gray")
                ax.plot(rounds, mean, color=color, linewidth=1.6,
                        label=f"{_line_label(algorithm, variant, title)} ({len(runs)} seeds)")
                ax.fill_between(rounds, mean - std, mean + std, color=color, alpha=0.18, linewidth=0)
                step5 = step5 or _clustering_round(runs)
            if step5 is not None:
                ax.axvline(step5, color="gray", linestyle=":", linewidth=1.0, label=f"Step 5 (round {step5})")
            ax.set_ylabel(CURVE_METRICS[metric][0])
            ax.grid(alpha=0.3)
            if row == 0:
                ax.set_title(title)
            if row == len(curves) - 1:
                ax.set_xlabel(ROUND_LABEL)
    _figure_legend(figure, [ax for row in axes for ax in row])
    _suptitle(figure, f"{data.manifest['reproduces']}: {data.manifest['title']}  (mean ± std over seeds)", width)
    return figure


def _figure_legend(figure: Figure, axes: Sequence, loc: str = "outside lower center") -> None:
    """Add one legend for the whole figure, each label once (panels repeat the methods)."""
    entries: dict[str, Any] = {}
    for ax in axes:
        for handle, label in zip(*ax.get_legend_handles_labels()):
            entries.setdefault(label, handle)
    columns = 1 if "right" in loc else min(3, len(entries))
    figure.legend(list(entries.values()), list(entries), loc=loc, ncols=columns, fontsize="small")


def _suptitle(figure: Figure, text: str, width_in: float) -> None:
    """Set the figure's title, wrapped to the figure's width."""
    figure.suptitle(textwrap.fill(text, width=max(40, int(width_in * 12))))


def _grid_groups(data: ExperimentData) -> tuple[dict[str, list[dict]], list[dict]]:
    """Return (matrix variants grouped by label, the other variants) among those that ran."""
    groups: dict[str, list[dict]] = {}
    extras = []
    for variant in data.ran():
        if variant["matrix"]:
            groups.setdefault(variant["label"], []).append(variant)
        else:
            extras.append(variant)
    return groups, extras


def _config_value(data: ExperimentData, variant: dict, dotted: str) -> Any:
    if dotted in variant["matrix"]:
        return variant["matrix"][dotted]
    if dotted in variant["config"]:
        return variant["config"][dotted]
    runs = next((r for a in variant["algorithms"] for r in data.runs.get((variant["name"], a), [])), None)
    section, key = dotted.split(".")
    return getattr(getattr(runs.config, section), key) if runs is not None and runs.config is not None else None


def _column_text(data: ExperimentData, value: Any) -> str:
    scale = data.report.get("column_scale", 1)
    unit = data.report.get("column_unit", "")
    return f"{value * scale:g} {unit}".strip()


def plot_grid(data: ExperimentData) -> Figure:
    """Return the Tables II/III figure: per-round counts against RBs, per variant and model size, with the paper's."""
    report = data.report
    metrics = report.get("metrics", ["n_cluster_heads", "n_participants"])
    rows_key, columns_key = report["rows"], report["columns"]
    groups, extras = _grid_groups(data)
    if not groups and not extras:
        raise ValueError(f"{data.name}: no finished runs to plot")
    figure = Figure(figsize=(5.2 * len(metrics) + 2.6, 4.2), layout="constrained")
    axes = figure.subplots(1, len(metrics), squeeze=False)[0]
    styles = ["-", "--", "-.", ":"]
    colors = ["tab:blue", "tab:green", "tab:red", "tab:purple"]
    markers = ["o", "s", "^", "D"]
    for ax, metric in zip(axes, metrics):
        columns = sorted({_config_value(data, v, columns_key) for vs in groups.values() for v in vs})
        for g, (label, variants) in enumerate(groups.items()):
            for c, column in enumerate(columns):
                points = []
                for variant in variants:
                    if _config_value(data, variant, columns_key) != column:
                        continue
                    value = _ours(data, variant["name"], variant["algorithms"][0], metric)
                    if value is not None:
                        points.append((_config_value(data, variant, rows_key), value[0], value[1]))
                if not points:
                    continue
                x, mean, std = map(np.array, zip(*sorted(points)))
                ax.errorbar(x, mean, yerr=std, color=colors[c % len(colors)], linestyle=styles[g % len(styles)],
                            marker=markers[c % len(markers)], capsize=3,
                            label=f"ours, {label} · {_column_text(data, column)}")
        paper = report.get("paper", {}).get(metric)
        if paper:
            for c, column in enumerate(paper["columns"]):
                mean = np.array([row[c] for row in paper["mean"]], dtype=float)
                std = np.array([row[c] for row in paper.get("std", [[0] * len(paper["columns"])] * len(paper["rows"]))], dtype=float)
                ax.errorbar(np.array(paper["rows"]) + 0.04 * (c - 1), mean, yerr=std, color="black", linestyle="none",
                            marker=markers[c % len(markers)], mfc="none", capsize=3,
                            label=f"paper · {_column_text(data, column)}")
        off_scale = []
        for variant in extras:  # single configurations: in words, they would flatten the lines' scale
            value = _ours(data, variant["name"], variant["algorithms"][0], metric)
            if value is not None:
                off_scale.append(f"ours, {variant['label']}: {_fmt(value[0], value[1], 1)}")
        if off_scale:
            ax.text(0.02, 0.98, "\n".join(off_scale), transform=ax.transAxes, va="top", fontsize="x-small",
                    bbox={"facecolor": "white", "alpha": 0.8, "edgecolor": "0.7"})
        ax.set_xlabel("resource blocks Q (count)" if rows_key == "radio.resource_blocks" else rows_key)
        ax.set_ylabel(f"{RUN_METRICS[metric][0]} ({RUN_METRICS[metric][1]})")
        ax.set_title(RUN_METRICS[metric][0])
        ax.grid(alpha=0.3)
        ax.set_xticks(sorted({_config_value(data, v, rows_key) for vs in groups.values() for v in vs}) or ax.get_xticks())
    _figure_legend(figure, axes[:1], loc="outside right center")
    _suptitle(figure, f"{data.manifest['reproduces']}: {data.manifest['title']}  (mean ± std over seeds)",
              5.2 * len(metrics) + 2.6)
    return figure


def _bench_series(data: ExperimentData, variant: str, family: str, column: str) -> dict[int, list[float]]:
    """Return ``{vehicles: [value per seed]}`` of a bench column for one family (None values dropped)."""
    series: dict[int, list[float]] = {}
    for run in data.runs.get((variant, data.manifest["algorithms"][0]), []):
        for row in run.rows:
            if row["family"] == family and row.get(column) is not None:
                series.setdefault(int(row["n_vehicles"]), []).append(float(row[column]))
    return series


def _bench_families(data: ExperimentData, variant: str) -> list[str]:
    families: list[str] = []
    for run in data.runs.get((variant, data.manifest["algorithms"][0]), []):
        for row in run.rows:
            if row["family"] not in families:
                families.append(row["family"])
    return families


def plot_matching(data: ExperimentData) -> Figure:
    """Return the Table IV figure: matching time against vehicles (log-log), exact solver and PuLP/CBC."""
    variants = data.ran()
    if not variants:
        raise ValueError(f"{data.name}: no finished runs to plot")
    figure = Figure(figsize=(7.8, 5.0), layout="constrained")
    ax = figure.subplots()
    colors = ["tab:blue", "tab:green", "tab:red", "tab:purple"]
    for variant in variants:
        for f, family in enumerate(_bench_families(data, variant["name"])):
            for column, solver, style in (("exact_ms", "exact", "-"), ("ilp_ms", "PuLP/CBC ILP", "--")):
                series = _bench_series(data, variant["name"], family, column)
                if not series:
                    continue
                x = np.array(sorted(series))
                # median and min–max over seeds: a ± std bar would cross zero on a log axis
                median = np.array([np.median(series[n]) for n in x])
                spread = np.array([[median[i] - min(series[n]), max(series[n]) - median[i]] for i, n in enumerate(x)]).T
                ax.errorbar(x, median, yerr=spread, color=colors[f % len(colors)], linestyle=style, marker="o",
                            markersize=3, capsize=2,
                            label=f"{solver} · {family}" + (f" · {variant['label']}" if len(variants) > 1 else ""))
    paper_x, paper_s = data.report.get("paper_vehicles"), data.report.get("paper_seconds")
    if paper_x and paper_s:
        ax.plot(paper_x, np.asarray(paper_s) * 1e3, "ks", mfc="none", markersize=7, label="paper (ILP, Table IV)")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.xaxis.set_major_formatter(ScalarFormatter())
    ax.xaxis.set_minor_formatter(NullFormatter())
    ax.set_xlabel("vehicles (count)")
    ax.set_ylabel("matching time (ms)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize="small")
    ax.set_title(f"{data.manifest['reproduces']}: {data.manifest['title']}\n(median over seeds, bars min–max)")
    return figure


FIGURES = {"curves": plot_curves, "grid": plot_grid, "matching": plot_matching}


def make_figure(data: ExperimentData) -> Figure:
    """Return the figure of ``data`` according to its ``[report] figure`` kind."""
    kind = _figure_kind(data)
    if kind not in FIGURES:
        raise ConfigError(f"{data.name}: [report] figure = {kind!r} is not one of: {', '.join(FIGURES)}")
    return FIGURES[kind](data)


# --------------------------------------------------------------------------- #
# Tables
# --------------------------------------------------------------------------- #


def _markdown(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c).replace("|", "\\|") for c in row) + " |" for row in rows]
    return "\n".join(lines)


def _short_reason(reason: str) -> str:
    return reason.split(";")[0].split(".")[0]


def _published_cell(published: dict, metric_names: Sequence[str]) -> tuple[str, str | None, Any]:
    """Return (cell text, the metric it refers to, raw value) of a variant's published value for one algorithm."""
    for metric in metric_names:
        if metric in published:
            value = published[metric]
            short = {"final_local_accuracy": "local", "final_test_accuracy": "test"}.get(metric, metric)
            return f"{_fmt_published(value)} ({short})", metric, value
    return "—", None, None


def curves_table(data: ExperimentData) -> str:
    """Return the markdown table of a curves experiment: the paper's numbers and ours per variant and method."""
    keyed = ("final_local_accuracy", "final_test_accuracy")
    has_authors = any(v.get("authors_code") for v in data.manifest["variants"])
    header = ["configuration", "method", "paper"] + (["authors' code"] if has_authors else []) + [
        "ours: final test accuracy (%)", "ours: final local accuracy (%), ± over vehicles",
        "ours: participants / round", "seeds", "ours − paper (points)"]
    rows = []
    for variant in data.manifest["variants"]:
        for algorithm in variant["algorithms"]:
            paper, metric, value = _published_cell(variant.get("paper", {}).get(algorithm, {}), keyed)
            authors = _published_cell(variant.get("authors_code", {}).get(algorithm, {}), keyed)[0]
            name = ALGORITHM_NAMES.get(algorithm, algorithm)
            label = variant["label"] + (f" [{', '.join(str(x) for x in variant['matrix'].values())}]" if variant["matrix"] else "")
            runs = data.runs.get((variant["name"], algorithm), [])
            if variant.get("skipped") or not runs:
                why = f"not run: {_short_reason(variant['skipped'])}" if variant.get("skipped") else "no finished runs"
                rows.append([label, name, paper] + ([authors] if has_authors else []) + [why, "", "", "0", ""])
                continue
            test = _ours(data, variant["name"], algorithm, "final_test_accuracy")
            local = _ours(data, variant["name"], algorithm, "final_local_accuracy")
            spread = _ours(data, variant["name"], algorithm, "local_spread")
            participants = _ours(data, variant["name"], algorithm, "n_participants")
            delta = ""
            if metric is not None and _published_mean(value) is not None:
                ours = test if metric == "final_test_accuracy" else local
                delta = f"{ours[0] - _published_mean(value):+.1f} ({'test' if metric == 'final_test_accuracy' else 'local'})"
            rows.append([label, name, paper] + ([authors] if has_authors else []) + [
                _fmt(*test[:2]), _fmt(local[0], spread[0]), _fmt(*participants[:2]), str(test[2]), delta])
    return _markdown(header, rows)


def _gap_pairs(data: ExperimentData) -> list[tuple[str, dict, dict]]:
    """Return (panel title, CVFL variant, vanilla variant) pairs compared within each panel."""
    pairs = []
    for title, variants in _panels(data):
        baselines = [v for v in variants if "vanilla" in v["algorithms"] and data.runs.get((v["name"], "vanilla"))]
        if len(baselines) != 1:
            continue
        for variant in variants:
            if "cvfl" in variant["algorithms"] and data.runs.get((variant["name"], "cvfl")):
                pairs.append((title, variant, baselines[0]))
    return pairs


def gap_table(data: ExperimentData) -> str:
    """Return the markdown table of CVFL − vanilla FL per configuration, ours (paired by seed) and the paper's."""
    rows = []
    for title, variant, baseline in _gap_pairs(data):
        paper_gap = "—"
        for metric in ("final_local_accuracy", "final_test_accuracy"):
            ours_paper = _published_mean(variant.get("paper", {}).get("cvfl", {}).get(metric))
            base_paper = _published_mean(baseline.get("paper", {}).get("vanilla", {}).get(metric))
            if ours_paper is not None and base_paper is not None:
                paper_gap = f"{ours_paper - base_paper:+.1f}"
        test = _gap(data, variant["name"], baseline["name"], "final_test_accuracy")
        local = _gap(data, variant["name"], baseline["name"], "final_local_accuracy")
        label = title if variant["label"] == title else f"{title} · {variant['label']}"
        rows.append([label, paper_gap, _fmt(test[0], test[1], 1, sign=True), _fmt(local[0], local[1], 1, sign=True), str(test[2])])
    if not rows:
        return ""
    return _markdown(["configuration", "paper: CVFL − vanilla (points)", "ours: test accuracy, CVFL − vanilla (points)",
                      "ours: local accuracy, CVFL − vanilla (points)", "paired seeds"], rows)


def grid_tables(data: ExperimentData) -> str:
    """Return one markdown table per metric of a grid experiment: rows × columns, paper, authors' code and ours."""
    report = data.report
    rows_key, columns_key = report["rows"], report["columns"]
    groups, extras = _grid_groups(data)
    all_variants = [v for v in data.manifest["variants"] if v["matrix"]]
    row_values = sorted({_config_value(data, v, rows_key) for v in all_variants})
    column_values = sorted({_config_value(data, v, columns_key) for v in all_variants})
    out = []
    for metric in report.get("metrics", ["n_cluster_heads", "n_participants"]):
        heading, unit = RUN_METRICS[metric]
        header = ["RBs", "source"] + [_column_text(data, c) for c in column_values]
        rows = []
        paper = report.get("paper", {}).get(metric)
        authors = report.get("authors_code", {}).get(metric)
        for r in row_values:
            if paper and r in paper["rows"]:
                i = paper["rows"].index(r)
                cells = []
                for c in column_values:
                    if c in paper["columns"]:
                        j = paper["columns"].index(c)
                        std = paper.get("std")
                        cells.append(f"{paper['mean'][i][j]:g}" + (f" ± {std[i][j]:g}" if std else ""))
                    else:
                        cells.append("—")
                rows.append([str(r), "paper"] + cells)
            if authors and r in authors["rows"]:
                text = authors["text"][authors["rows"].index(r)]
                rows.append([str(r), "authors' code"] + [text] + [""] * (len(column_values) - 1))
            for label, variants in groups.items():
                cells = []
                for c in column_values:
                    match = [v for v in variants if _config_value(data, v, rows_key) == r and _config_value(data, v, columns_key) == c]
                    value = _ours(data, match[0]["name"], match[0]["algorithms"][0], metric) if match else None
                    cells.append(_fmt(value[0], value[1]) if value else "—")
                rows.append([str(r), f"ours, {label}"] + cells)
        out.append(f"**{heading[0].upper() + heading[1:]} ({unit}), mean ± std over seeds**\n\n" + _markdown(header, rows))
        for variant in extras:
            value = _ours(data, variant["name"], variant["algorithms"][0], metric)
            if value is not None:
                out.append(f"Ours, {variant['label']}: {heading} {_fmt(value[0], value[1])} ({value[2]} seeds).")
    return "\n\n".join(out)


def matching_table(data: ExperimentData) -> str:
    """Return the markdown table of a matching-bench experiment: time per size, both solvers, and the paper's."""
    out = []
    paper = dict(zip(data.report.get("paper_vehicles", []), data.report.get("paper_seconds", [])))
    for variant in data.ran():
        families = _bench_families(data, variant["name"])
        series = {(f, c): _bench_series(data, variant["name"], f, c) for f in families for c in ("exact_ms", "ilp_ms")}
        sizes = sorted({n for s in series.values() for n in s})
        header = ["vehicles", "paper ILP (ms)"] + [f"{f}: {'exact' if c == 'exact_ms' else 'CBC'} (ms)"
                                                   for f in families for c in ("exact_ms", "ilp_ms")]
        rows = []
        for n in sizes:
            cells = [str(n), f"{paper[n] * 1e3:g}" if n in paper else ""]
            for f in families:
                for c in ("exact_ms", "ilp_ms"):
                    values = series[(f, c)].get(n)
                    cells.append(_fmt(*_mean_std(values), digits=3 if c == "exact_ms" else 1) if values else "—")
            rows.append(cells)
        runs = data.runs.get((variant["name"], data.manifest["algorithms"][0]), [])
        agree = [r.get("agree") for run in runs for r in run.rows if r.get("agree") is not None]
        out.append(_markdown(header, rows) + f"\n\nBoth solvers reach the same optimum on {sum(agree)} of {len(agree)} "
                   f"instances solved by both ({len(runs)} seeds; — = not run: CBC past its time budget, or a dense "
                   "instance above the size cap).")
    return "\n\n".join(out)


def _curves_summary(data: ExperimentData) -> list[list[str]]:
    rows = []
    keyed = ("final_local_accuracy", "final_test_accuracy")
    for title, variant, baseline in _gap_pairs(data):
        cell, metric, value = _published_cell(variant.get("paper", {}).get("cvfl", {}), keyed)
        label = title if variant["label"] == title else f"{title} · {variant['label']}"
        if metric is not None:
            ours = _ours(data, variant["name"], "cvfl", metric)
            mean = _published_mean(value)
            short = "local" if metric == "final_local_accuracy" else "test"
            rows.append([data.manifest["reproduces"], f"{label}: CVFL accuracy (%)", cell, f"{_fmt(ours[0], ours[1])} ({short})",
                         "" if mean is None else f"{ours[0] - mean:+.1f}"])
        paper_gap = [
            _published_mean(variant.get("paper", {}).get("cvfl", {}).get(m)) is not None
            and _published_mean(baseline.get("paper", {}).get("vanilla", {}).get(m)) is not None for m in keyed]
        gap = _gap(data, variant["name"], baseline["name"], "final_test_accuracy")
        published = "—"
        for m, ok in zip(keyed, paper_gap):
            if ok:
                published = f"{_published_mean(variant['paper']['cvfl'][m]) - _published_mean(baseline['paper']['vanilla'][m]):+.1f}"
        rows.append([data.manifest["reproduces"], f"{label}: CVFL − vanilla FL (points)", published,
                     _fmt(gap[0], gap[1], 1, sign=True) + " (test)", ""])
    return rows


def _grid_summary(data: ExperimentData) -> list[list[str]]:
    rows = []
    groups, _ = _grid_groups(data)
    report = data.report
    for metric in report.get("metrics", [])[:1]:
        paper = report.get("paper", {}).get(metric)
        if not paper:
            continue
        column = paper["columns"][0]
        for i, r in enumerate(paper["rows"]):
            ours = []
            for label, variants in groups.items():
                match = [v for v in variants if _config_value(data, v, report["rows"]) == r
                         and _config_value(data, v, report["columns"]) == column]
                value = _ours(data, match[0]["name"], match[0]["algorithms"][0], metric) if match else None
                if value is not None:
                    ours.append(f"{_fmt(value[0], value[1])} ({label})")
            rows.append([data.manifest["reproduces"], f"{RUN_METRICS[metric][0]}, {r} RBs, {_column_text(data, column)}",
                         f"{paper['mean'][i][0]:g}", "; ".join(ours), ""])
    return rows


def _matching_summary(data: ExperimentData) -> list[list[str]]:
    paper = dict(zip(data.report.get("paper_vehicles", []), data.report.get("paper_seconds", [])))
    if not paper or not data.ran():
        return []
    n = max(paper)
    variant = data.ran()[0]["name"]
    ours = []
    for family in _bench_families(data, variant)[:1]:
        for column, solver in (("ilp_ms", "CBC"), ("exact_ms", "exact")):
            values = _bench_series(data, variant, family, column).get(n)
            if values:
                ours.append(f"{solver} {_fmt(*_mean_std(values), digits=3 if column == 'exact_ms' else 1)} ({family})")
    return [[data.manifest["reproduces"], f"matching time at {n} vehicles (ms)", f"{paper[n] * 1e3:g}", "; ".join(ours), ""]]


SUMMARIES = {"curves": _curves_summary, "grid": _grid_summary, "matching": _matching_summary}


def summary_table(experiments: Sequence[ExperimentData]) -> str:
    """Return the headline table: for each experiment, the paper's key numbers against ours."""
    rows = []
    for data in experiments:
        rows += SUMMARIES[_figure_kind(data)](data)
    if not rows:
        return ""
    return _markdown(["result", "what", "paper", "ours (mean ± std over seeds)", "ours − paper"], rows)


def _figure_kind(data: ExperimentData) -> str:
    return data.report.get("figure", "matching" if data.manifest["kind"] == "matching-bench" else "curves")


TABLES = {"curves": lambda d: "\n\n".join(t for t in (curves_table(d), gap_table(d)) if t),
          "grid": grid_tables, "matching": matching_table}


# --------------------------------------------------------------------------- #
# The page
# --------------------------------------------------------------------------- #


@dataclass
class ReportResult:
    """What ``build_report`` wrote."""

    page: Path
    figures: list[Path]
    experiments: list[str]


def _read_log(inputs: Sequence[Path]) -> list[dict]:
    lines = []
    for item in inputs:
        for log in (Path(item) / "runs-log.jsonl", Path(item).parent / "runs-log.jsonl"):
            if log.is_file():
                lines += [json.loads(line) for line in log.read_text().splitlines() if line.strip()]
                break
    return lines


def _runs_section(log: list[dict], experiments: list[ExperimentData]) -> str:
    seeds = sorted({r.seed for d in experiments for runs in d.runs.values() for r in runs})
    n_runs = sum(len(runs) for d in experiments for runs in d.runs.values())
    text = [f"{n_runs} finished runs over seeds {', '.join(map(str, seeds)) or '—'}."]
    if log:
        total = sum(line["wall_seconds"] for line in log)
        working = [line for line in log if line["ran"] or line["failed"]]
        idle = len(log) - len(working)
        text.append(f"Wall time of `cvfl experiment run` on these outputs: {total / 60:.1f} min in all, on a "
                    f"{log[-1].get('cpu_count', '?')}-core machine, over these invocations:")
        text.append(_markdown(
            ["finished", "command", "wall time (min)", "CPU time (min)", "ran", "already done", "failed"],
            [[line["finished"], f"`{line['command']}`", f"{line['wall_seconds'] / 60:.1f}",
              f"{line['cpu_seconds'] / 60:.1f}" if "cpu_seconds" in line else "—", str(line["ran"]),
              str(line["already_done"]), str(line["failed"])] for line in working]))
        if idle:
            text.append(f"({idle} more invocation(s) found every run done and only refreshed the experiments' "
                        "descriptions.)")
    skipped = sorted({v["skipped"] for d in experiments for v in d.manifest["variants"] if v.get("skipped")})
    for reason in skipped:
        names = [f"{d.name}/{v['name']}" for d in experiments for v in d.manifest["variants"] if v.get("skipped") == reason]
        text.append(f"**Not run on this machine** ({len(names)} configurations: {', '.join(names)}): {reason}. "
                    "Their rows show the paper's numbers only; the other rows stand.")
    return "\n\n".join(text)


PAGE_INTRO = """\
Every number below that is not the paper's was computed by `cvfl report` from the runs
of `cvfl experiment run`; this page is generated, do not edit it by hand (edit the
experiment files in `experiments/` and the report code instead).

*Ours* is the mean ± standard deviation over seeds (sample std) of the value at the last
round, unless a heading says otherwise: **test accuracy** is the mean over shift groups of
the group's preferred model version on the group's test split (docs/decisions.md #4);
**local accuracy** is the mean over vehicles of each vehicle's best version on its own
local evaluation data, and its ± is the spread over vehicles (averaged over seeds), which
is what the paper's ± appears to be. Participants and cluster-heads are means per training
round (Step 5's raw-upload round excluded). The paper's numbers are quoted as printed,
with the metric they are compared with in brackets; *authors' code* numbers are those of
the paper's published code as summarised in REFERENCE.md §3."""


SETUP_KEYS = (
    "run.scenario", "run.dataset", "run.model", "run.shift", "run.rounds", "run.vehicles", "world.mobility",
    "radio.resource_blocks", "radio.model_size_bits", "radio.rb_sharing", "radio.round_deadline_s",
    "cluster.max_members", "cluster.delta_s", "clustering.round", "clustering.fraction", "clustering.max_clusters",
)


def setup_line(data: ExperimentData) -> str:
    """Return the set-up of an experiment's runs, read from their config.toml: shared values, then varying ones."""
    configs = [runs[0].config for runs in data.runs.values() if runs and runs[0].config is not None]
    if not configs:
        return ""
    shared, varying = [], []
    for dotted in SETUP_KEYS:
        section, key = dotted.split(".")
        if section == "clustering" and not any(c.clustering_active for c in configs):
            continue
        values = sorted({getattr(getattr(c, section), key) for c in configs}, key=str)
        (shared if len(values) == 1 else varying).append((dotted, values))
    text = "Set-up of these runs (from their `config.toml`): " + ", ".join(f"`{k} = {v[0]}`" for k, v in shared)
    if varying:
        text += "; varying: " + ", ".join(f"`{k}` ∈ {{{', '.join(map(str, v))}}}" for k, v in varying)
    return text + "."


def render_page(experiments: list[ExperimentData], figures: dict[str, str], command: str, log: list[dict]) -> str:
    """Return the markdown results page for ``experiments`` with their figures (name → relative path)."""
    parts = ["# Results: the paper's Section V reproduced with cvfl", PAGE_INTRO,
             f"Regenerate this page (figures included):\n\n```sh\n{command}\n```",
             "## Summary", "The paper's headline numbers against ours; details, figures and the reasons for "
             "each deviation in the sections below.", summary_table(experiments),
             "## Runs", _runs_section(log, experiments)]
    for data in experiments:
        m = data.manifest
        kind = _figure_kind(data)
        parts.append(f"## {m['reproduces']}: {m['title']}")
        parts.append(f"Experiment `{m['name']}` (`{Path(m['source']).name}`). {m['description']}".strip())
        parts.append(setup_line(data))
        if data.name in figures:
            parts.append(f"![{m['reproduces']}: {m['title']}]({figures[data.name]})")
        else:
            parts.append("*No finished runs: no figure.*")
        parts.append(TABLES[kind](data))
        notes = [f"- **{v['label']}**: {v['note']}" for v in m["variants"] if v.get("note")]
        notes = list(dict.fromkeys(notes))
        if m.get("notes"):
            parts.append(fill_placeholders(m["notes"], data))
        if notes:
            parts.append("\n".join(notes))
    return "\n\n".join(p for p in parts if p) + "\n"


def build_report(inputs: Sequence[str | Path], out: str | Path) -> ReportResult:
    """Write ``out/results.md`` and ``out/figures/<experiment>.png`` from the experiment outputs in ``inputs``.

    Raises
    ------
    ConfigError
        If an input holds no experiment outputs.
    """
    inputs = [Path(p) for p in inputs]
    out = Path(out)
    experiments = load_experiments(inputs)
    figure_dir = out / "figures"
    figure_dir.mkdir(parents=True, exist_ok=True)
    written, relative = [], {}
    for data in experiments:
        if not data.ran():
            continue
        figure = make_figure(data)
        path = figure_dir / f"{data.name}.png"
        figure.savefig(path, dpi=110)
        written.append(path)
        relative[data.name] = f"figures/{path.name}"
    log = _read_log(inputs)
    runs_command = log[-1]["command"] if log else "cvfl experiment run all --out OUT"
    command = f"{runs_command} && cvfl report {' '.join(str(p) for p in inputs)} --out {out}"
    page = out / "results.md"
    page.write_text(render_page(experiments, relative, command, log))
    return ReportResult(page, written, [d.name for d in experiments])
