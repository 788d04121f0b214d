"""Paper-reproduction experiments: load their TOML files, expand them into runs, run them.

An experiment file (``experiments/*.toml``) names the figure or table of the
paper's Section V it reproduces and lists its *variants* (configurations);
every variant runs once per algorithm (CVFL, vanilla FL) and per seed::

    [experiment]
    reproduces = "Fig. 3"                # what of the paper this reproduces
    title = "Parking lot, no concept shift"
    kind = "simulate"                    # or "matching-bench" (Table IV)
    algorithms = ["cvfl", "vanilla"]
    description = "markdown: the set-up"
    notes = "markdown: deviations from the paper, with {{ours:...}} placeholders"

    [config]                             # config keys shared by every run
    run.scenario = "parking-lot"

    [config_by_algorithm.vanilla]        # keys for one algorithm only
    radio.resource_blocks = 6

    [[matrix]]                           # optional: a cartesian product of values
    key = "radio.resource_blocks"
    values = [2, 3, 4]
    tag = "rb"                           # variant "<name>-rb2", ...

    [[variant]]
    name = "mlp-fmnist"                  # directory name
    label = "MLP · Fashion-MNIST"        # legend / table label
    config.run.dataset = "fmnist"
    paper.cvfl.final_local_accuracy = [68.74, 9.0]   # the paper's value [mean, std]

    [report]                             # how cvfl report draws it (see cvfl.report)

Each run lives in ``OUT/<experiment>/<variant>/<algorithm>/seed<S>/`` with the
outputs of ``cvfl simulate`` (``config.toml``, ``metrics.jsonl``,
``summary.json``); a matching-bench run writes ``params.json``, ``rows.json``
and ``summary.json``.  A run whose ``summary.json`` exists for the same
configuration is skipped; any other run (new, half-written, or finished with a
different configuration) is (re)done.  ``OUT/<experiment>/experiment.json`` is
the manifest ``cvfl report`` reads; ``OUT/runs-log.jsonl`` records each
invocation's wall time.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import inspect
import itertools
import json
import multiprocessing
import os
import re
import resource
import shutil
import time
import traceback
from collections.abc import Callable, Iterable, Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import tomli_w

from cvfl.common.config import ALGORITHMS, Config, load_config, read_toml
from cvfl.common.errors import ConfigError, DataError

__all__ = [
    "BENCH_ALGORITHM",
    "KINDS",
    "Experiment",
    "Expansion",
    "RunOutcome",
    "RunSpec",
    "RunnerReport",
    "Variant",
    "default_experiments_dir",
    "expand",
    "find_experiments",
    "load_experiment",
    "resolve_experiments",
    "run_experiments",
    "run_status",
]

KINDS = ("simulate", "matching-bench")
#: The "algorithm" directory of a matching-bench run: one run times both solvers.
BENCH_ALGORITHM = "exact-vs-ilp"

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")
_EXPERIMENT_KEYS = {"name", "reproduces", "title", "kind", "algorithms", "description", "notes"}
_TOP_LEVEL_KEYS = {"experiment", "config", "config_by_algorithm", "matrix", "variant", "bench", "report"}
_VARIANT_KEYS = {"name", "label", "panel", "config", "config_by_algorithm", "algorithms", "paper", "authors_code", "matrix", "note"}
_MATRIX_KEYS = {"key", "values", "tag"}


# --------------------------------------------------------------------------- #
# The experiment file
# --------------------------------------------------------------------------- #


@dataclass(frozen=True)
class Variant:
    """One configuration of an experiment, run once per algorithm and seed.

    Attributes
    ----------
    name : str
        Directory name, unique in its experiment.
    label : str
        Human-readable name for legends and tables.
    algorithms : tuple of str
        The algorithms this variant runs (a subset of the experiment's).
    config : dict
        Dotted config key → value, shared by every algorithm (experiment keys,
        matrix values and the variant's own keys, in that order of precedence).
    config_by_algorithm : dict
        Algorithm → {dotted key → value}, applied after ``config``.
    paper, authors_code : dict
        Algorithm → {metric → [mean, std] or mean}: the published numbers.
    matrix : dict
        Dotted key → value of the matrix cell this variant comes from (empty if none).
    note : str
        Markdown shown next to the variant in the report.
    panel : str
        Figure panel to draw it in ("" = the report's ``panel_by`` rule).
    """

    name: str
    label: str
    algorithms: tuple[str, ...]
    config: dict[str, Any]
    config_by_algorithm: dict[str, dict[str, Any]] = field(default_factory=dict)
    paper: dict[str, Any] = field(default_factory=dict)
    authors_code: dict[str, Any] = field(default_factory=dict)
    matrix: dict[str, Any] = field(default_factory=dict)
    note: str = ""
    panel: str = ""

    def overrides(self, algorithm: str) -> dict[str, Any]:
        """Return the dotted config keys of this variant for ``algorithm``."""
        return {**self.config, **self.config_by_algorithm.get(algorithm, {})}


@dataclass(frozen=True)
class Experiment:
    """A parsed experiment file: what it reproduces and its variants."""

    name: str
    path: Path
    reproduces: str
    title: str
    kind: str
    algorithms: tuple[str, ...]
    variants: tuple[Variant, ...]
    description: str = ""
    notes: str = ""
    bench: dict[str, Any] = field(default_factory=dict)
    report: dict[str, Any] = field(default_factory=dict)

    @property
    def n_configurations(self) -> int:
        """Return the number of (variant, algorithm) pairs, i.e. runs per seed."""
        return sum(len(v.algorithms) for v in self.variants)


def _flatten(tree: Mapping[str, Any], where: str, prefix: str = "") -> dict[str, Any]:
    """Return ``{"section.key": value}`` from a nested ``{section: {key: value}}`` table."""
    flat: dict[str, Any] = {}
    for key, value in tree.items():
        dotted = f"{prefix}{key}"
        if isinstance(value, dict):
            flat.update(_flatten(value, where, dotted + "."))
        elif dotted.count(".") != 1:
            raise ConfigError(f"{where}: {dotted!r} is not a config key; keys look like 'section.name', e.g. radio.resource_blocks")
        else:
            flat[dotted] = value
    return flat


def _check_keys(table: Mapping[str, Any], allowed: set[str], where: str) -> None:
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {', '.join(map(repr, unknown))}; allowed: {', '.join(sorted(allowed))}")


def _table(tree: Mapping[str, Any], key: str, where: str) -> dict[str, Any]:
    value = tree.get(key, {})
    if not isinstance(value, dict):
        raise ConfigError(f"{where}: {key!r} must be a table, got {value!r}")
    return value


def _algorithms(value: Any, where: str, allowed: Sequence[str]) -> tuple[str, ...]:
    if not isinstance(value, list) or not value or not all(isinstance(a, str) for a in value):
        raise ConfigError(f"{where}: algorithms must be a non-empty list of strings, got {value!r}")
    bad = [a for a in value if a not in allowed]
    if bad:
        raise ConfigError(f"{where}: unknown algorithm(s) {', '.join(map(repr, bad))}; choose from {', '.join(allowed)}")
    return tuple(dict.fromkeys(value))


def _by_algorithm(table: Mapping[str, Any], where: str) -> dict[str, dict[str, Any]]:
    out = {}
    for algorithm, tree in table.items():
        if algorithm not in ALGORITHMS or not isinstance(tree, dict):
            raise ConfigError(f"{where}: config_by_algorithm.{algorithm} must be a table named after one of {', '.join(ALGORITHMS)}")
        out[algorithm] = _flatten(tree, f"{where} config_by_algorithm.{algorithm}")
    return out


def _matrix_cells(entries: Any, where: str) -> list[list[tuple[str, Any, str]]]:
    """Return every cell of the matrix: a list of (dotted key, value, name suffix)."""
    if not isinstance(entries, list):
        raise ConfigError(f"{where}: [[matrix]] must be an array of tables")
    axes = []
    for i, entry in enumerate(entries):
        at = f"{where} matrix #{i + 1}"
        if not isinstance(entry, dict):
            raise ConfigError(f"{at}: must be a table with key, values, tag")
        _check_keys(entry, _MATRIX_KEYS, at)
        key, values, tag = entry.get("key"), entry.get("values"), entry.get("tag")
        if not isinstance(key, str) or key.count(".") != 1:
            raise ConfigError(f"{at}: key must be a dotted config key like 'radio.resource_blocks', got {key!r}")
        if not isinstance(values, list) or not values:
            raise ConfigError(f"{at}: values must be a non-empty list, got {values!r}")
        if tag is None:
            tag = key.split(".")[1]  # "" gives the bare value as the name suffix
        if not isinstance(tag, str):
            raise ConfigError(f"{at}: tag must be a string, got {tag!r}")
        axes.append([(key, value, f"{tag}{value}") for value in values])
    return [list(cell) for cell in itertools.product(*axes)] if axes else [[]]


def _parse_variants(tree: Mapping[str, Any], where: str, algorithms: tuple[str, ...], base: dict[str, Any]) -> tuple[Variant, ...]:
    entries = tree.get("variant", [])
    if not isinstance(entries, list) or not entries:
        raise ConfigError(f"{where}: needs at least one [[variant]] table")
    cells = _matrix_cells(tree.get("matrix", []), where)
    base_by_algorithm = _by_algorithm(_table(tree, "config_by_algorithm", where), where)
    variants: list[Variant] = []
    for i, entry in enumerate(entries):
        at = f"{where} variant #{i + 1}"
        if not isinstance(entry, dict):
            raise ConfigError(f"{at}: must be a table")
        _check_keys(entry, _VARIANT_KEYS, at)
        name = entry.get("name")
        if not isinstance(name, str) or not _NAME.match(name):
            raise ConfigError(f"{at}: name must be letters, digits, '.', '_' or '-', got {name!r}")
        at = f"{where} variant {name!r}"
        own = _flatten(_table(entry, "config", at), at)
        own_by_algorithm = _by_algorithm(_table(entry, "config_by_algorithm", at), at)
        chosen = _algorithms(entry["algorithms"], at, algorithms) if "algorithms" in entry else algorithms
        use_matrix = entry.get("matrix", True)
        if not isinstance(use_matrix, bool):
            raise ConfigError(f"{at}: matrix must be true or false, got {use_matrix!r}")
        for cell in cells if use_matrix else [[]]:
            by_algorithm = {a: {**base_by_algorithm.get(a, {}), **own_by_algorithm.get(a, {})} for a in chosen}
            variants.append(
                Variant(
                    name="-".join([name, *(suffix for _, _, suffix in cell)]),
                    label=str(entry.get("label", name)),
                    algorithms=chosen,
                    config={**base, **{k: v for k, v, _ in cell}, **own},
                    config_by_algorithm={a: c for a, c in by_algorithm.items() if c},
                    paper=_table(entry, "paper", at),
                    authors_code=_table(entry, "authors_code", at),
                    matrix={k: v for k, v, _ in cell},
                    note=str(entry.get("note", "")),
                    panel=str(entry.get("panel", "")),
                )
            )
    names = [v.name for v in variants]
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise ConfigError(f"{where}: duplicate variant name(s) {', '.join(duplicates)}")
    return tuple(variants)


def _bench_keys() -> set[str]:
    """Return the keyword arguments a [bench] table may set (those of ``run_matching_bench``)."""
    from cvfl.bench.matching import run_matching_bench

    return {name for name in inspect.signature(run_matching_bench).parameters if name != "seed"}


def load_experiment(path: str | Path) -> Experiment:
    """Return the experiment defined by the TOML file at ``path``.

    Raises
    ------
    ConfigError
        If the file is missing or not valid TOML, or a key, algorithm, kind or
        config value is unknown or out of range; the message names the file
        and the variant.
    """
    path = Path(path)
    where = str(path)
    tree = read_toml(path, "experiment file")
    _check_keys(tree, _TOP_LEVEL_KEYS, where)
    header = _table(tree, "experiment", where)
    _check_keys(header, _EXPERIMENT_KEYS, f"{where} [experiment]")
    for key in ("reproduces", "title"):
        if not isinstance(header.get(key), str) or not header[key].strip():
            raise ConfigError(f"{where}: [experiment] needs {key} = \"...\" (which figure or table of the paper, and what)")
    name = header.get("name", path.stem)
    if not isinstance(name, str) or not _NAME.match(name):
        raise ConfigError(f"{where}: experiment name must be letters, digits, '.', '_' or '-', got {name!r}")
    kind = header.get("kind", "simulate")
    if kind not in KINDS:
        raise ConfigError(f"{where}: kind = {kind!r} is not one of: {', '.join(KINDS)}")
    if kind == "simulate":
        algorithms = _algorithms(header.get("algorithms", list(ALGORITHMS)), f"{where} [experiment]", ALGORITHMS)
    else:
        algorithms = (BENCH_ALGORITHM,)
    bench = _table(tree, "bench", where)
    if kind == "matching-bench":
        _check_keys(bench, _bench_keys(), f"{where} [bench]")
    elif bench:
        raise ConfigError(f"{where}: [bench] belongs to kind = \"matching-bench\" experiments only")
    base = _flatten(_table(tree, "config", where), f"{where} [config]")
    if kind == "matching-bench" and (base or tree.get("matrix") or tree.get("config_by_algorithm")):
        raise ConfigError(f"{where}: a matching-bench experiment is set by [bench], not by config keys or a matrix")
    experiment = Experiment(
        name=name,
        path=path,
        reproduces=header["reproduces"].strip(),
        title=header["title"].strip(),
        kind=kind,
        algorithms=algorithms,
        variants=_parse_variants(tree, where, algorithms, base),
        description=str(header.get("description", "")).strip(),
        notes=str(header.get("notes", "")).strip(),
        bench=bench,
        report=_table(tree, "report", where),
    )
    if kind == "matching-bench" and any(v.config or v.config_by_algorithm for v in experiment.variants):
        raise ConfigError(f"{where}: the variants of a matching-bench experiment take no config keys")
    if kind == "simulate":
        for variant in experiment.variants:  # fail on a bad key before any run starts
            for algorithm in variant.algorithms:
                _variant_config(experiment, variant, algorithm, seed=0, rounds=None)
    return experiment


def default_experiments_dir() -> Path:
    """Return where named experiments live: ``$CVFL_EXPERIMENTS_DIR``, else the repository's ``experiments/``."""
    env = os.environ.get("CVFL_EXPERIMENTS_DIR")
    if env:
        return Path(env).expanduser()
    return Path(__file__).resolve().parent.parent / "experiments"


def find_experiments(directory: str | Path | None = None) -> list[Experiment]:
    """Return every experiment of ``directory`` (default :func:`default_experiments_dir`), by file name."""
    directory = Path(directory) if directory is not None else default_experiments_dir()
    if not directory.is_dir():
        raise ConfigError(f"experiments directory {str(directory)!r} does not exist; pass --experiments-dir or set CVFL_EXPERIMENTS_DIR")
    experiments = [load_experiment(p) for p in sorted(directory.glob("*.toml"))]
    names = [e.name for e in experiments]
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise ConfigError(f"{directory}: several files define experiment(s) {', '.join(duplicates)}")
    return experiments


def resolve_experiments(selectors: Sequence[str], directory: str | Path | None = None) -> list[Experiment]:
    """Return the experiments named by ``selectors``: ``all``, a name in ``directory``, or a TOML path."""
    if not selectors:
        raise ConfigError("name at least one experiment (or 'all'); `cvfl experiment list` shows them")
    chosen: list[Experiment] = []
    known: list[Experiment] | None = None
    for selector in selectors:
        if selector.endswith(".toml") or os.sep in selector:
            chosen.append(load_experiment(selector))
            continue
        if known is None:
            known = find_experiments(directory)
        if selector == "all":
            chosen.extend(known)
            continue
        match = [e for e in known if e.name == selector]
        if not match:
            raise ConfigError(f"unknown experiment {selector!r}; known: {', '.join(e.name for e in known) or 'none'}")
        chosen.extend(match)
    unique = {e.name: e for e in chosen}
    return list(unique.values())


# --------------------------------------------------------------------------- #
# Expansion into runs
# --------------------------------------------------------------------------- #


@dataclass(frozen=True)
class RunSpec:
    """One run: an experiment's variant × algorithm × seed, and where it writes."""

    experiment: str
    variant: str
    algorithm: str
    seed: int
    kind: str
    out_dir: Path
    overrides: tuple[str, ...] = ()  # simulate: "key=value" strings for load_config
    bench: tuple[tuple[str, Any], ...] = ()  # matching-bench: keyword arguments

    @property
    def label(self) -> str:
        """Return ``experiment/variant/algorithm/seedS``."""
        return f"{self.experiment}/{self.variant}/{self.algorithm}/seed{self.seed}"

    def config(self) -> Config:
        """Return the resolved config of a simulate run."""
        return load_config(None, list(self.overrides))

    def bench_params(self) -> dict[str, Any]:
        """Return the keyword arguments of a matching-bench run (seed included)."""
        return {**dict(self.bench), "seed": self.seed}


@dataclass(frozen=True)
class Skipped:
    """A variant not run on this machine, and why."""

    experiment: str
    variant: str
    reason: str


@dataclass
class Expansion:
    """The runs of some experiments and the variants skipped for missing data."""

    runs: list[RunSpec] = field(default_factory=list)
    skipped: list[Skipped] = field(default_factory=list)


def _toml_value(value: Any) -> str:
    """Return ``value`` written as a TOML value (what ``load_config`` overrides parse)."""
    return tomli_w.dumps({"v": value}).split("=", 1)[1].strip()


def _variant_config(experiment: Experiment, variant: Variant, algorithm: str, seed: int, rounds: int | None) -> tuple[str, ...]:
    """Return the ``key=value`` overrides of one run, after checking they make a valid config."""
    keys = {**variant.overrides(algorithm), "run.algorithm": algorithm, "run.seed": seed}
    if rounds is not None:
        keys["run.rounds"] = rounds
    overrides = tuple(f"{k}={_toml_value(v)}" for k, v in keys.items())
    try:
        load_config(None, list(overrides))
    except ConfigError as exc:
        raise ConfigError(f"{experiment.path}: variant {variant.name!r} ({algorithm}): {exc}") from None
    return overrides


def _missing_data(config: Config, cache: dict[tuple[str, str], str | None]) -> str | None:
    """Return why the run's data set is unavailable here, or None if it is found."""
    if config.run.task:
        return None
    from cvfl.common.datasets import locate_dataset

    key = (config.run.dataset, config.run.data_dir)
    if key not in cache:
        try:
            locate_dataset(config.run.dataset, config.run.data_dir or None)
            cache[key] = None
        except DataError as exc:
            cache[key] = str(exc)
    return cache[key]


def _bench_kwargs(experiment: Experiment, max_vehicles: int | None) -> tuple[tuple[str, Any], ...]:
    params = dict(experiment.bench)
    for key in ("sizes", "families", "n_max"):
        if key in params:
            params[key] = list(params[key])
    if max_vehicles is not None:
        from cvfl.bench.matching import DEFAULT_SIZES

        sizes = params.get("sizes", list(DEFAULT_SIZES))
        params["sizes"] = [n for n in sizes if n <= max_vehicles] or [min(sizes)]
    return tuple(sorted(params.items()))


def expand(
    experiments: Iterable[Experiment],
    seeds: Sequence[int],
    out: str | Path,
    rounds: int | None = None,
    max_vehicles: int | None = None,
) -> Expansion:
    """Return every run of ``experiments`` × variants × algorithms × ``seeds`` under ``out``.

    Parameters
    ----------
    experiments
        Parsed experiment files.
    seeds
        Seeds to run; each seed gives the same world and data to every algorithm.
    out
        Root directory; a run goes to ``out/<experiment>/<variant>/<algorithm>/seed<S>``.
    rounds
        Override of ``run.rounds`` (smoke runs); None keeps the files' values.
    max_vehicles
        Matching-bench runs keep only instance sizes up to this (smoke runs).

    Variants whose data set is not found (e.g. MNIST without its IDX files) are
    listed in ``skipped`` with the reason instead of being run.
    """
    if not seeds:
        raise ConfigError("at least one seed is needed")
    out = Path(out)
    expansion = Expansion()
    data_cache: dict[tuple[str, str], str | None] = {}
    for experiment in experiments:
        for variant in experiment.variants:
            for algorithm in variant.algorithms:
                if experiment.kind == "matching-bench":
                    bench = _bench_kwargs(experiment, max_vehicles)
                    for seed in seeds:
                        expansion.runs.append(RunSpec(
                            experiment.name, variant.name, algorithm, seed, experiment.kind,
                            out / experiment.name / variant.name / algorithm / f"seed{seed}", bench=bench,
                        ))
                    continue
                probe = load_config(None, list(_variant_config(experiment, variant, algorithm, 0, rounds)))
                reason = _missing_data(probe, data_cache)
                if reason is not None:
                    if not any(s.experiment == experiment.name and s.variant == variant.name for s in expansion.skipped):
                        expansion.skipped.append(Skipped(experiment.name, variant.name, reason))
                    continue
                for seed in seeds:
                    expansion.runs.append(RunSpec(
                        experiment.name, variant.name, algorithm, seed, experiment.kind,
                        out / experiment.name / variant.name / algorithm / f"seed{seed}",
                        overrides=_variant_config(experiment, variant, algorithm, seed, rounds),
                    ))
    return expansion


def manifest(experiment: Experiment, skipped: Sequence[Skipped]) -> dict[str, Any]:
    """Return the ``experiment.json`` that ``cvfl report`` reads: the experiment as plain data."""
    why = {s.variant: s.reason for s in skipped if s.experiment == experiment.name}
    return {
        "name": experiment.name,
        "source": str(experiment.path),
        "reproduces": experiment.reproduces,
        "title": experiment.title,
        "kind": experiment.kind,
        "algorithms": list(experiment.algorithms),
        "description": experiment.description,
        "notes": experiment.notes,
        "bench": experiment.bench,
        "report": experiment.report,
        "variants": [
            dataclasses.asdict(v) | {"algorithms": list(v.algorithms), "skipped": why.get(v.name)}
            for v in experiment.variants
        ],
    }


# --------------------------------------------------------------------------- #
# Running
# --------------------------------------------------------------------------- #


def run_status(run: RunSpec) -> str:
    """Return ``"done"`` (finished with this configuration), ``"stale"`` (finished with another) or ``"todo"``."""
    summary = run.out_dir / "summary.json"
    try:
        json.loads(summary.read_text())
    except (OSError, ValueError):
        return "todo"
    try:
        if run.kind == "matching-bench":
            same = json.loads((run.out_dir / "params.json").read_text()) == json.loads(json.dumps(run.bench_params()))
        else:
            same = load_config(run.out_dir / "config.toml") == run.config()
    except (OSError, ValueError, ConfigError):
        same = False
    return "done" if same else "stale"


@dataclass(frozen=True)
class RunOutcome:
    """How one run ended: ``ok`` or ``failed`` (with the error and where its details are)."""

    run: RunSpec
    status: str
    seconds: float
    error: str = ""
    summary: dict[str, Any] = field(default_factory=dict)


def _write_error(run: RunSpec, text: str) -> None:
    try:
        run.out_dir.mkdir(parents=True, exist_ok=True)
        (run.out_dir / "error.txt").write_text(text)
    except OSError:
        pass


def execute_run(run: RunSpec) -> RunOutcome:
    """Return the outcome of running ``run`` into its directory (cleared first); never raises."""
    started = time.perf_counter()
    try:
        if run.out_dir.exists():
            shutil.rmtree(run.out_dir)
        run.out_dir.mkdir(parents=True)
        if run.kind == "matching-bench":
            summary = _execute_bench(run)
        else:
            from cvfl.simulation import run_simulation

            _, summary = run_simulation(run.config(), run.out_dir)
    except Exception as exc:  # noqa: BLE001 - one failed run must not stop the others
        error = f"{type(exc).__name__}: {exc}"
        _write_error(run, f"{run.label}\n{error}\n\noverrides:\n" + "\n".join(run.overrides or
                          [f"{k}={v}" for k, v in run.bench]) + "\n\n" + traceback.format_exc())
        return RunOutcome(run, "failed", time.perf_counter() - started, error)
    return RunOutcome(run, "ok", time.perf_counter() - started, summary=summary)


def _execute_bench(run: RunSpec) -> dict[str, Any]:
    from cvfl.bench.matching import run_matching_bench

    params = run.bench_params()
    (run.out_dir / "params.json").write_text(json.dumps(params, indent=2) + "\n")
    started = time.perf_counter()
    rows = run_matching_bench(**params)
    (run.out_dir / "rows.json").write_text(json.dumps(rows, indent=1) + "\n")
    summary = {
        "kind": "matching-bench",
        "rows": len(rows),
        "all_agree": all(r.get("agree") is not False for r in rows),
        "wall_seconds": time.perf_counter() - started,
    }
    (run.out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def _init_worker() -> None:
    """Make a worker process use one CPU thread (J workers share J cores)."""
    os.environ["OMP_NUM_THREADS"] = "1"
    os.environ["MKL_NUM_THREADS"] = "1"
    import torch

    torch.set_num_threads(1)


def _cost(run: RunSpec) -> float:
    """Return a rough relative cost, to start the longest runs first."""
    if run.kind == "matching-bench":
        return 1e6
    config = run.config()
    return config.run.rounds * config.run.vehicles * (8.0 if config.run.model == "cnn" else 1.0)


@dataclass
class RunnerReport:
    """What an invocation did: runs finished, skipped as done, redone as stale, failed."""

    ran: list[RunOutcome] = field(default_factory=list)
    already_done: list[RunSpec] = field(default_factory=list)
    stale: list[RunSpec] = field(default_factory=list)
    wall_seconds: float = 0.0
    cpu_seconds: float = 0.0  # this process and its worker processes, user + system

    @property
    def failed(self) -> list[RunOutcome]:
        return [o for o in self.ran if o.status != "ok"]


def run_experiments(
    runs: Sequence[RunSpec],
    jobs: int = 1,
    on_start: Callable[[int], None] | None = None,
    on_done: Callable[[RunOutcome], None] | None = None,
) -> RunnerReport:
    """Run every run not yet done, over ``jobs`` worker processes; return what happened.

    Parameters
    ----------
    runs
        From :func:`expand`.
    jobs
        Worker processes (``spawn``ed, one torch thread each); 1 runs in this process.
    on_start
        Called once with the number of runs that will execute.
    on_done
        Called after each run with its outcome (in completion order).

    A run that raises is recorded as failed (its traceback in ``error.txt`` of
    its directory) and the others go on; a crashed worker fails its pending runs.
    """
    if jobs < 1:
        raise ConfigError(f"--jobs must be ≥ 1, got {jobs}")
    started = time.perf_counter()
    cpu_started = _cpu_seconds()
    report = RunnerReport()
    todo = []
    for run in runs:
        status = run_status(run)
        if status == "done":
            report.already_done.append(run)
        else:
            if status == "stale":
                report.stale.append(run)
            todo.append(run)
    todo.sort(key=_cost, reverse=True)
    if on_start is not None:
        on_start(len(todo))

    def finish(outcome: RunOutcome) -> None:
        report.ran.append(outcome)
        if on_done is not None:
            on_done(outcome)

    if jobs == 1 or len(todo) <= 1:
        if todo:
            _init_torch_threads()
        for run in todo:
            finish(execute_run(run))
    else:
        _run_pool(todo, jobs, finish)
    report.wall_seconds = time.perf_counter() - started
    report.cpu_seconds = _cpu_seconds() - cpu_started
    return report


def _cpu_seconds() -> float:
    """Return the CPU time (user + system) of this process and its finished children."""
    own, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def _init_torch_threads() -> None:
    import torch

    torch.set_num_threads(1)


def _run_pool(todo: Sequence[RunSpec], jobs: int, finish: Callable[[RunOutcome], None]) -> None:
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=min(jobs, len(todo)), mp_context=context, initializer=_init_worker) as pool:
        pending: dict[Future, RunSpec] = {pool.submit(execute_run, run): run for run in todo}
        try:
            while pending:
                done, _ = wait(pending, return_when=FIRST_COMPLETED)
                for future in done:
                    run = pending.pop(future)
                    try:
                        finish(future.result())
                    except BrokenProcessPool as exc:
                        message = f"worker process died: {exc or 'killed (out of memory?)'}"
                        _write_error(run, f"{run.label}\n{message}\n")
                        finish(RunOutcome(run, "failed", 0.0, message))
        except BaseException:
            pool.shutdown(wait=False, cancel_futures=True)
            raise


def write_manifests(experiments: Iterable[Experiment], expansion: Expansion, out: str | Path) -> None:
    """Write ``out/<experiment>/experiment.json`` for each experiment."""
    for experiment in experiments:
        directory = Path(out) / experiment.name
        directory.mkdir(parents=True, exist_ok=True)
        (directory / "experiment.json").write_text(json.dumps(manifest(experiment, expansion.skipped), indent=2) + "\n")


def log_invocation(out: str | Path, command: str, report: RunnerReport, experiments: Sequence[str], seeds: Sequence[int], jobs: int) -> None:
    """Append one line about this invocation to ``out/runs-log.jsonl``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    line = {
        "finished": _dt.datetime.now().isoformat(timespec="seconds"),
        "command": command,
        "experiments": list(experiments),
        "seeds": list(seeds),
        "jobs": jobs,
        "wall_seconds": round(report.wall_seconds, 1),
        "cpu_seconds": round(report.cpu_seconds, 1),
        "ran": len(report.ran),
        "already_done": len(report.already_done),
        "stale_redone": len(report.stale),
        "failed": len(report.failed),
        "cpu_count": os.cpu_count(),
    }
    with open(out / "runs-log.jsonl", "a") as log:
        log.write(json.dumps(line) + "\n")
