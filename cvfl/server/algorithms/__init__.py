"""The built-in algorithms, found by name: :class:`~cvfl.server.algorithms.cvfl.Cvfl` (the paper),
:class:`~cvfl.server.algorithms.vanilla.Vanilla` (its baseline) and the baselines of the literature
(:class:`~cvfl.server.algorithms.sampled.FedAvgSampled`, :class:`~cvfl.server.algorithms.hierfavg.HierFavg`,
:class:`~cvfl.server.algorithms.cfl.Cfl`, :class:`~cvfl.server.algorithms.fedprox.Fedprox`,
:class:`~cvfl.server.algorithms.ifca.Ifca`,
:class:`~cvfl.server.algorithms.feddrift.FedDrift`), and :func:`load_algorithm`, which returns the one ``run.algorithm``
names (built in, or a plug-in's factory). The MEC plans and aggregates with it; a vehicle runs only its head tier
(:mod:`cvfl.rounds.heads`)."""

from __future__ import annotations

from collections.abc import Callable
from importlib import import_module

from cvfl.core.choices import ALGORITHMS
from cvfl.core.config import Config
from cvfl.core.plugins import build_plugin
from cvfl.rounds.algorithm import Algorithm

# Each built-in is imported when a run names it, not with this package: each brings its own solvers (CVFL's
# b-matching, scipy's optimisers; CFL's and FedDrift's clustering), which a run of another algorithm, and a vehicle
# loading a plug-in's head tier, need not load.
_CLASSES = {  # name -> (its module in this package, its class)
    "cvfl": ("cvfl", "Cvfl"),
    "vanilla": ("vanilla", "Vanilla"),
    "fedavg-sampled": ("sampled", "FedAvgSampled"),
    "hierfavg": ("hierfavg", "HierFavg"),
    "cfl": ("cfl", "Cfl"),
    "fedprox": ("fedprox", "Fedprox"),
    "ifca": ("ifca", "Ifca"),
    "feddrift": ("feddrift", "FedDrift"),
}


def _importer(module: str, name: str) -> Callable[[], type]:
    def load() -> type:
        return getattr(import_module(f"{__name__}.{module}"), name)

    return load


BUILT_IN: dict[str, Callable[[], type]] = {key: _importer(*where) for key, where in _CLASSES.items()}
"""Each built-in algorithm's name -> a function returning its class, imported on the call."""
assert tuple(BUILT_IN) == ALGORITHMS, "core.choices.ALGORITHMS names the built-in algorithms"


def load_algorithm(config: Config) -> Algorithm:
    """Return the algorithm ``run.algorithm`` names: built in, or a plug-in's factory called with ``config``."""
    built_in = BUILT_IN.get(config.run.algorithm)
    if built_in is not None:
        return built_in()(config)
    return build_plugin(
        config.run.algorithm,
        "run.algorithm",
        config,
        ("name", "init", "plan", "aggregate_head", "aggregate", "observe"),
        name=config.run.algorithm,
    )
