"""Expansion: experiments × variants × algorithms × seeds into run specs, and the manifests.

A run's directory is ``OUT/<experiment>/<variant>/<algorithm>/seed<S>``, ``<algorithm>``
being the name the experiment lists (``cvfl``, ``vanilla`` or a plug-in's name); its
config is a tuple of ``key=value`` overrides, so that a spec pickles to a worker process.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cvfl.core.config import Config, load_config
from cvfl.core.errors import ConfigError, DataError
from cvfl.experiments.schema import Experiment, run_overrides


@dataclass(frozen=True)
class RunSpec:
    """One run: an experiment's variant × algorithm × seed, and where it writes."""

    experiment: str
    variant: str
    algorithm: str  # the experiment's name for it, not the plug-in's path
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


def run_dir(out: str | Path, experiment: str, variant: str, algorithm: str, seed: int) -> Path:
    """Return the directory of one run: ``out/<experiment>/<variant>/<algorithm>/seed<S>``."""
    return Path(out) / experiment / variant / algorithm / f"seed{seed}"


def _missing_data(config: Config, cache: dict[tuple[str, str], str | None]) -> str | None:
    """Return why the run's data set is unavailable here, or None if it is found."""
    if config.run.task:
        return None
    from cvfl.learning.datasets import locate_dataset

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
        from cvfl.experiments.matching_time import DEFAULT_SIZES

        sizes = params.get("sizes", list(DEFAULT_SIZES))
        params["sizes"] = [n for n in sizes if n <= max_vehicles] or [min(sizes)]
    return tuple(sorted(params.items()))


def expand(
    experiments: Iterable[Experiment],
    seeds: Sequence[int],
    out: str | Path,
    rounds: int | None = None,
    max_vehicles: int | None = None,
    tracking: Sequence[str] = (),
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
    tracking
        ``tracking.*`` overrides (``cvfl experiment run --set``): where every run's metrics also go. A tracked
        run is named by its label, in the MLflow experiment of the experiment's name unless they name one.

    Variants whose data set is not found (e.g. MNIST without its IDX files) are
    listed in ``skipped`` with the reason instead of being run.
    """
    if not seeds:
        raise ConfigError("at least one seed is needed")
    expansion = Expansion()
    data_cache: dict[tuple[str, str], str | None] = {}
    for experiment in experiments:
        for variant in experiment.variants:
            for algorithm in variant.algorithms:
                if experiment.kind == "matching-bench":
                    bench = _bench_kwargs(experiment, max_vehicles)
                    for seed in seeds:
                        expansion.runs.append(
                            RunSpec(
                                experiment.name,
                                variant.name,
                                algorithm,
                                seed,
                                experiment.kind,
                                run_dir(out, experiment.name, variant.name, algorithm, seed),
                                bench=bench,
                            )
                        )
                    continue
                probe = load_config(None, [*run_overrides(experiment, variant, algorithm, 0, rounds), *tracking])
                reason = _missing_data(probe, data_cache)
                if reason is not None:
                    if not any(
                        s.experiment == experiment.name and s.variant == variant.name for s in expansion.skipped
                    ):
                        expansion.skipped.append(Skipped(experiment.name, variant.name, reason))
                    continue
                for seed in seeds:
                    expansion.runs.append(
                        RunSpec(
                            experiment.name,
                            variant.name,
                            algorithm,
                            seed,
                            experiment.kind,
                            run_dir(out, experiment.name, variant.name, algorithm, seed),
                            overrides=run_overrides(experiment, variant, algorithm, seed, rounds)
                            + _tracked(probe, tracking, f"{experiment.name}/{variant.name}/{algorithm}/seed{seed}"),
                        )
                    )
    return expansion


def _tracked(probe: Config, tracking: Sequence[str], label: str) -> tuple[str, ...]:
    """Return the tracking overrides of one run: ``tracking``, the run named ``label`` and, unless ``tracking``
    names one, its MLflow experiment named after the experiment; nothing if the run is not tracked."""
    if not (probe.tracking.tensorboard or probe.tracking.mlflow):
        return ()
    named = any(item.split("=", 1)[0].strip() == "tracking.mlflow_experiment" for item in tracking)
    experiment = () if named else (f"tracking.mlflow_experiment={json.dumps(label.split('/')[0])}",)
    return (*tracking, *experiment, f"tracking.run_name={json.dumps(label)}")


def manifest(experiment: Experiment, skipped: Sequence[Skipped]) -> dict[str, Any]:
    """Return the ``experiment.json`` that ``cvfl report`` reads: the experiment as plain data.

    ``plugins`` maps a plug-in algorithm's name to its factory as the file wrote it.
    """
    why = {s.variant: s.reason for s in skipped if s.experiment == experiment.name}
    return {
        "name": experiment.name,
        "source": str(experiment.path),
        "reproduces": experiment.reproduces,
        "title": experiment.title,
        "kind": experiment.kind,
        "algorithms": list(experiment.algorithms),
        "plugins": {name: plugin.spec for name, plugin in experiment.plugins.items()},
        "description": experiment.description,
        "notes": experiment.notes,
        "bench": experiment.bench,
        "report": experiment.report,
        "variants": [
            dataclasses.asdict(v) | {"algorithms": list(v.algorithms), "skipped": why.get(v.name)}
            for v in experiment.variants
        ],
    }


def write_manifests(experiments: Iterable[Experiment], expansion: Expansion, out: str | Path) -> None:
    """Write ``out/<experiment>/experiment.json`` for each experiment."""
    for experiment in experiments:
        directory = Path(out) / experiment.name
        directory.mkdir(parents=True, exist_ok=True)
        (directory / "experiment.json").write_text(json.dumps(manifest(experiment, expansion.skipped), indent=2) + "\n")
