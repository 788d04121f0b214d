"""The configuration tree: typed dataclasses, loaded from TOML, overridden by ``--set``.

Every default is the paper's value (or the authors' code's where the paper is
silent) and says so. A run writes the fully resolved tree to ``config.toml`` so
that it can be re-run exactly with ``--config``.
"""

from __future__ import annotations

import dataclasses
import math
import sys
from collections.abc import Callable
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, cast
from urllib.parse import urlsplit

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on Python 3.10 only
    import tomli as tomllib

import tomli_w

from cvfl.core.choices import (
    AGGREGATION_RULES,
    ALGORITHMS,
    ATTACKS,
    CLUSTERING_MODES,
    DATASETS,
    HANDOVER_MODES,
    LINKAGES,
    MATCHING_METHODS,
    MOBILITY_MODES,
    MODELS,
    RB_SHARING_RULES,
    SCENARIOS,
    SIZE_NORMALISATION,
)
from cvfl.core.errors import ConfigError


@dataclass
class RunConfig:
    """What to run: the task, the world, the algorithm and the seed."""

    scenario: str = "freeway"  # paper §V-C; "parking-lot" is §V-B
    dataset: str = "fmnist"
    model: str = "mlp"  # MLP 784-64-64-10 (paper §V-A)
    algorithm: str = "cvfl"  # one of core.choices.ALGORITHMS | a plug-in: "module:factory" or "path/to/file.py:factory"
    shift: bool = False  # concept shift: label swaps per vehicle group (paper §V-A)
    rounds: int = 50  # paper: 50 on the freeway, 30 in the parking lot
    vehicles: int = 30  # paper: K = 30
    seed: int = 0
    # fedavg-sampled, cfl: vehicles the MEC samples a round among those that can meet their deadline
    # (McMahan et al. 2017: C = 0.1 of K = 100 clients)
    clients_per_round: int = 10
    data_dir: str = ""  # "" = the cache directory, then Debian's Fashion-MNIST
    task: str = ""  # "module:callable" returning a cvfl Task; "" = built-in image task


@dataclass
class WorldConfig:
    """Mobility of the emulated world (the paper, §V; docs/reference.md §1)."""

    mobility: str = "resample"  # paper: positions redrawn every round
    road_length_m: float = 2000.0  # coverage diameter D (authors' code)
    v2v_range_m: float = 300.0  # TR (authors' code)
    # The link lifetime the road really offers, relative to the eq. 8 prediction the
    # matching uses (constant speeds). 1 = the prediction holds; < 1 = links break early.
    link_lifetime_factor: float = 1.0
    # SUMO mobility (world.mobility = "sumo", or a sumo-* scenario; docs/mobility.md)
    sumo_config: str = ""  # the user's own .sumocfg ("" = the scenario's generated one)
    fcd: str = ""  # replay a recorded SUMO FCD trace (sumo --fcd-output) instead of running SUMO
    sumo_step_s: float = 0.5  # SUMO's step length: the trajectories' time grid
    sumo_warmup_s: float = 0.0  # simulated before round 1; 0 = the scenario's own (freeway 144 s, city 600 s)
    sumo_horizon_s: float = 120.0  # how far the ground truth of a round looks ahead
    gnodebs: str = ""  # "x,y; x,y" in the network's coordinates; "" = the scenario's one gNodeB
    cell_radius_m: float = 0.0  # each gNodeB's coverage radius; 0 = the scenario's (freeway: road_length_m / 2)


@dataclass
class RadioConfig:
    """The V2I uplink and V2V sidelink (paper Table "Generated Values")."""

    resource_blocks: int = 4  # paper: 4 RBs
    rb_sharing: str = "exclusive"  # each RB to at most one cluster-head (docs/decisions.md)
    model_size_bits: int = 0  # 0 = the model's real serialized size; paper: 160_000
    rb_bandwidth_hz: float = 180e3  # paper: 180 kHz per RB
    tx_power_dbm: float = 20.0  # paper: 0.1 W
    noise_dbm: float = -114.0  # paper: -114 dBm
    round_deadline_s: float = 0.0  # 0 = none: deadlines are the standing times only
    handover: str = "drop"  # an upload whose vehicle changes cell mid-way: "drop" (lost) or "forward" (backhaul)
    backhaul_delay_s: float = 0.005  # a forwarded upload's extra delay (cvfl's choice)


@dataclass
class ClusterConfig:
    """Cluster formation (problem 13)."""

    max_members: int = 2  # N_max, paper Table "Generated Values"
    delta_s: float = 2.0  # δ, the head's waiting time for its members (paper)
    aggregation_s: float = 0.0  # T_agg, negligible for these models
    matching_solver: str = "exact"  # "exact" or "ilp" (the paper's PuLP/CBC); same optimum


@dataclass
class ClusteringConfig:
    """Update clustering (Step 5)."""

    enabled: str = "auto"  # auto = on when the run has concept shift (docs/decisions.md)
    round: int = 25  # t_c (paper)
    fraction: float = 0.6  # share of vehicles sending raw updates (authors' code: ~60 %)
    max_clusters: int = 2  # paper
    linkage: str = "average"  # agglomerative linkage on cosine distances
    stall_rounds: int = 0  # > 0: also cluster when accuracy has not improved for N rounds
    stall_tolerance: float = 0.005  # improvement below this counts as a stall
    # a Step 5 round that collected fewer than 2 raw updates is tried again next round, this many times in all
    max_attempts: int = 3


@dataclass
class TrainingConfig:
    """Local training (authors' code; the paper is silent)."""

    local_epochs: int = 1  # ε = 1 (paper)
    batch_size: int = 20
    lr: float = 0.01
    momentum: float = 0.5
    batch_seconds: float = 0.005  # emulated time per mini-batch (authors' code: 5 ms)
    batch_seconds_spread: float = 0.0  # per-vehicle CPU heterogeneity: t_batch × U(1, 1 + spread)
    time_jitter: float = 0.0  # actual training time = estimate × U(1, 1 + jitter) each round
    threads: int = 1  # torch intra-op threads; small models run fastest on one
    # µ of FedProx's proximal term µ/2·‖w − w_global‖² in every local objective (Li et al., MLSys 2020);
    # 0 = plain SGD, as the paper's vehicles train. run.algorithm = "fedprox" makes it 0.01 (ALGORITHM_DEFAULTS)
    proximal_mu: float = 0.0


@dataclass
class DataConfig:
    """Partition of the data set among vehicles (paper §V-A)."""

    shard_size: int = 50  # paper
    num_shards: int = 1200  # paper
    min_shards: int = 1  # paper
    max_shards: int = 30  # paper
    eval_fraction: float = 0.2  # local evaluation samples per training sample
    min_eval_samples: int = 20
    keep_original_group: bool = False  # with shift, add a group that keeps the labels


@dataclass
class DiversityConfig:
    """Diversity index weights (eq. 2)."""

    gamma_diversity: float = 1 / 3  # γ₁, Gini–Simpson of the label histogram
    gamma_size: float = 1 / 3  # γ₂, dataset size
    gamma_age: float = 1 / 3  # γ₃, rounds since last participation
    size_normalisation: str = "max"  # |D_k| / max|D| ("sum": / Σ|D|, ~1/K)


@dataclass
class NetworkConfig:
    """The networked transport (``cvfl-server`` / ``cvfl-vehicle``); ignored in-process."""

    grace_s: float = 30.0  # wall-clock slack of every wait (feedback, uploads); a head waits half
    join_timeout_s: float = 300.0  # how long the server waits for --vehicles to join
    max_message_bytes: int = 4 * 1024 * 1024  # gRPC message limit; larger tensors are chunked
    # > 0: processes also wait the emulated durations × this factor (1 = real time), for demos
    time_scale: float = 0.0
    # a vehicle whose server went away tries to rejoin the same run for this long, then exits
    reconnect_s: float = 120.0
    # the share of run.vehicles that must stay connected: a round that starts with fewer ends the run (non-zero exit)
    quorum: float = 0.5
    # seconds the MEC and every head wait for a call's first message (request, update header, subscription)
    first_message_s: float = 10.0


@dataclass
class AttackConfig:
    """Emulated poisoning (none by default): which vehicles are malicious, chosen by run.seed, and what they do."""

    fraction: float = 0.0  # share of the vehicles that are malicious
    vehicles: str = ""  # and these, by id: "3,7" (the twin of a hand-started `cvfl-vehicle --attack`)
    kind: str = "scale"  # scale | sign-flip | gaussian | label-flip | sample-inflation | free-rider
    # scale: Δ×s; sign-flip: Δ×(−s); gaussian: noise of std s × rms(Δ); sample-inflation: claims ×s
    scale: float = 10.0
    start_round: int = 1  # the first round they attack in (label-flip: from the start)
    heads: bool = True  # elected head, a malicious vehicle also poisons its cluster (free-rider: drops its members)


@dataclass
class AggregationConfig:
    """The aggregation rule of each tier and its parameters (cvfl.learning.robust)."""

    mec: str = "fedavg"  # fedavg | median | trimmed-mean | krum | norm-clip | flame | anchored
    head: str = "fedavg"
    trim_ratio: float = 0.2  # trimmed-mean: the share cut at each end, per coordinate
    tolerated: int = 1  # krum: attackers tolerated, f
    clip_multiple: float = 1.0  # norm-clip, flame: the norm bound as a multiple of the median norm
    noise: float = 0.0  # flame at the MEC: Gaussian noise of std noise × the norm bound, seeded per round
    min_cosine: float = 0.0  # anchored: the least cosine of an accepted update to the anchor (a head: its own)
    norm_ratio: float = 3.0  # anchored: the largest norm of an accepted update, as a multiple of the anchor's
    # anchored at the MEC: its anchor is its own update on this many training samples drawn by seed (0: the median)
    root_samples: int = 0
    # a sample claim enters the weights as at most claim_cap × the round's median claim (0: unbounded)
    claim_cap: float = 3.0
    # a batch time enters the schedule as at least batch_floor × the round's median (0: no floor)
    batch_floor: float = 0.5
    # a sender the MEC's rule rejected this many rounds in a row is no longer made cluster-head (0: never)
    quarantine_rounds: int = 0
    # ... and so is a vehicle judged against in at least this share of its verdicts so far, of ≥ 2 (0: never)
    quarantine_rate: float = 0.0


@dataclass
class HierFavgConfig:
    """``hierfavg``: Liu et al., Client-Edge-Cloud Hierarchical FL (ICC 2020); κ₁ is training.local_epochs."""

    edges: int = 4  # fixed edge aggregators, one per RB of the paper's 4 (Liu et al.: 5 edges for 50 clients)
    kappa2: int = 1  # κ₂, edge aggregations per cloud aggregation (1: the cloud aggregates every round)


@dataclass
class CflConfig:
    """``cfl``: Sattler et al., Clustered Federated Learning (IEEE TNNLS 2021), Algorithm 1."""

    # split a cluster when ‖mean Δ‖ < eps1 while max ‖Δ_i‖ > eps2 (the authors' code: 0.4 and 1.6, for their models)
    eps1: float = 0.4
    eps2: float = 1.6
    max_clusters: int = 4  # cvfl's bound; the paper sets none
    linkage: str = "complete"  # the authors' code; "single": the paper's optimal bipartition, exactly


@dataclass
class IfcaConfig:
    """IFCA, the clustered-FL baseline (Ghosh, Chung, Yin & Ramchandran, NeurIPS 2020): ``run.algorithm = "ifca"``."""

    clusters: int = 2  # k model versions, each from its own random initialisation (their MNIST/CIFAR runs: k = 2, 4)
    # the first rounds train version j on a random j-th of the vehicles, not on the least loss (the authors' code)
    warmup_rounds: int = 2


@dataclass
class FedDriftConfig:
    """``feddrift``: Jothimurugesan et al., Federated Learning under Distributed Concept Drift (AISTATS 2023)."""

    # δ: a vehicle drifted when its best version's loss (1 − Step 1 accuracy) rose by more than this since its last report
    delta: float = 0.1
    # δ': versions merge while their cluster distance (cross-loss, complete linkage) is below this (= δ)
    merge_delta: float = 0.1
    max_clusters: int = 4  # the most model versions (the paper's model cap; cvfl's bound, as cfl.max_clusters)
    # rounds a new version is trained by its founders alone, before others may choose it or it may merge
    isolation_rounds: int = 3


@dataclass
class TrackingConfig:
    """Where a run's metrics are also sent as it runs (docs/tracking.md): output sinks, like ``--out``, never part of
    what the run computes. A resumed run may change them; they are not sent to the vehicles."""

    tensorboard: str = ""  # a directory: each run's event files in DIR/<run name>/; "" = off
    mlflow: str = ""  # an MLflow tracking URI (a path or file:/path is a file store, http://host:5000); "" = off
    mlflow_experiment: str = "cvfl"  # the MLflow experiment of the run (cvfl experiment run: the experiment's name)
    run_name: str = ""  # the MLflow run name and TensorBoard subdirectory; "" = the output directory's name


@dataclass
class Config:
    """The whole run configuration."""

    run: RunConfig = field(default_factory=RunConfig)
    world: WorldConfig = field(default_factory=WorldConfig)
    radio: RadioConfig = field(default_factory=RadioConfig)
    cluster: ClusterConfig = field(default_factory=ClusterConfig)
    clustering: ClusteringConfig = field(default_factory=ClusteringConfig)
    training: TrainingConfig = field(default_factory=TrainingConfig)
    data: DataConfig = field(default_factory=DataConfig)
    diversity: DiversityConfig = field(default_factory=DiversityConfig)
    network: NetworkConfig = field(default_factory=NetworkConfig)
    attack: AttackConfig = field(default_factory=AttackConfig)
    aggregation: AggregationConfig = field(default_factory=AggregationConfig)
    hierfavg: HierFavgConfig = field(default_factory=HierFavgConfig)
    cfl: CflConfig = field(default_factory=CflConfig)
    ifca: IfcaConfig = field(default_factory=IfcaConfig)
    feddrift: FedDriftConfig = field(default_factory=FedDriftConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)

    @property
    def clustering_active(self) -> bool:
        """Return whether Step 5 is asked for: ``on``, or ``auto`` with concept shift.

        Whether an algorithm clusters at all is its own business (vanilla FL never does).
        """
        mode = self.clustering.enabled
        return mode == "on" or (mode == "auto" and self.run.shift)


ALGORITHM_DEFAULTS: dict[str, dict[str, Any]] = {
    "fedprox": {"training.proximal_mu": 0.01},  # µ = 0.01, one of Li et al.'s (MLSys 2020) µ ∈ {0.001, 0.01, 0.1, 1}
}
"""Defaults a built-in algorithm changes in other sections: they apply under whatever the config file, the
options and ``--set`` give (decisions #176). Only :func:`load_config` and :func:`loads_config`
apply them; a bare ``Config()`` has the plain defaults."""

_CHOICES = {
    ("run", "scenario"): SCENARIOS,
    ("run", "dataset"): DATASETS,
    ("run", "model"): MODELS,
    ("world", "mobility"): MOBILITY_MODES,
    ("radio", "rb_sharing"): RB_SHARING_RULES,
    ("radio", "handover"): HANDOVER_MODES,
    ("cluster", "matching_solver"): MATCHING_METHODS,
    ("clustering", "enabled"): CLUSTERING_MODES,
    ("clustering", "linkage"): LINKAGES,
    ("diversity", "size_normalisation"): SIZE_NORMALISATION,
    ("attack", "kind"): ATTACKS,
    ("aggregation", "mec"): AGGREGATION_RULES,
    ("aggregation", "head"): AGGREGATION_RULES,
    ("cfl", "linkage"): LINKAGES,
}

# (section, key) -> (lower bound, inclusive?) for numbers that must be positive or non-negative
_MINIMUM = {
    ("run", "rounds"): (1, True),
    ("run", "vehicles"): (2, True),
    ("run", "seed"): (0, True),
    ("run", "clients_per_round"): (1, True),
    ("world", "road_length_m"): (0, False),
    ("world", "v2v_range_m"): (0, False),
    ("world", "link_lifetime_factor"): (0, True),
    ("world", "sumo_step_s"): (0, False),
    ("world", "sumo_warmup_s"): (0, True),
    ("world", "sumo_horizon_s"): (0, False),
    ("world", "cell_radius_m"): (0, True),
    ("radio", "backhaul_delay_s"): (0, True),
    ("radio", "resource_blocks"): (1, True),
    ("radio", "model_size_bits"): (0, True),
    ("radio", "rb_bandwidth_hz"): (0, False),
    ("radio", "round_deadline_s"): (0, True),
    ("cluster", "max_members"): (0, True),
    ("cluster", "delta_s"): (0, True),
    ("cluster", "aggregation_s"): (0, True),
    ("clustering", "round"): (1, True),
    ("clustering", "fraction"): (0, False),
    ("clustering", "max_clusters"): (1, True),
    ("clustering", "stall_rounds"): (0, True),
    ("clustering", "max_attempts"): (1, True),
    ("clustering", "stall_tolerance"): (0, True),
    ("training", "local_epochs"): (1, True),
    ("training", "batch_size"): (1, True),
    ("training", "lr"): (0, False),
    ("training", "momentum"): (0, True),
    ("training", "batch_seconds"): (0, True),
    ("training", "batch_seconds_spread"): (0, True),
    ("training", "time_jitter"): (0, True),
    ("training", "threads"): (1, True),
    ("training", "proximal_mu"): (0, True),
    ("ifca", "clusters"): (1, True),
    ("ifca", "warmup_rounds"): (0, True),
    ("data", "shard_size"): (1, True),
    ("data", "num_shards"): (1, True),
    ("data", "min_shards"): (1, True),
    ("data", "max_shards"): (1, True),
    ("data", "eval_fraction"): (0, False),
    ("data", "min_eval_samples"): (1, True),
    ("diversity", "gamma_diversity"): (0, True),
    ("diversity", "gamma_size"): (0, True),
    ("diversity", "gamma_age"): (0, True),
    ("network", "grace_s"): (0, False),
    ("network", "join_timeout_s"): (0, False),
    ("network", "max_message_bytes"): (1024, True),
    ("network", "time_scale"): (0, True),
    ("network", "reconnect_s"): (0, True),
    ("network", "quorum"): (0, False),
    ("attack", "fraction"): (0, True),
    ("attack", "scale"): (0, True),
    ("attack", "start_round"): (1, True),
    ("aggregation", "trim_ratio"): (0, True),
    ("aggregation", "tolerated"): (0, True),
    ("aggregation", "clip_multiple"): (0, False),
    ("aggregation", "quarantine_rounds"): (0, True),
    ("aggregation", "noise"): (0, True),
    ("aggregation", "claim_cap"): (0, True),
    ("aggregation", "batch_floor"): (0, True),
    ("hierfavg", "edges"): (1, True),
    ("hierfavg", "kappa2"): (1, True),
    ("cfl", "eps1"): (0, True),
    ("cfl", "eps2"): (0, True),
    ("cfl", "max_clusters"): (1, True),
    ("feddrift", "delta"): (0, True),
    ("feddrift", "merge_delta"): (0, True),
    ("feddrift", "max_clusters"): (1, True),
    ("feddrift", "isolation_rounds"): (0, True),
}


def _type_name(kind: type) -> str:
    return {bool: "true or false", int: "an integer", float: "a number", str: "a string"}[kind]


def _coerce(where: str, kind: type, value: Any) -> Any:
    """Return ``value`` as ``kind`` or raise ConfigError naming the key."""
    if kind is bool:
        ok = isinstance(value, bool)
    elif kind is int:
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif kind is float:
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        if ok:
            value = float(value)
            ok = math.isfinite(value)
    else:
        ok = isinstance(value, str)
    if not ok:
        raise ConfigError(f"{where} expects {_type_name(kind)}, got {value!r}")
    return value


def _field_types(section: Any) -> dict[str, type]:
    hints = {"bool": bool, "int": int, "float": float, "str": str}
    # `from __future__ import annotations`: every field's type is the string written in the class
    return {f.name: hints[cast(str, f.type)] for f in fields(section)}


def _set(config: Config, dotted: str, value: Any) -> None:
    parts = dotted.split(".")
    if len(parts) != 2:
        raise ConfigError(f"unknown key {dotted!r}: keys look like 'section.name', e.g. radio.resource_blocks")
    section_name, key = parts
    sections = {f.name for f in fields(config)}
    if section_name not in sections:
        raise ConfigError(f"unknown section {section_name!r} in {dotted!r}; sections are {', '.join(sorted(sections))}")
    section = getattr(config, section_name)
    types = _field_types(section)
    if key not in types:
        raise ConfigError(f"unknown key {dotted!r}; {section_name} has {', '.join(sorted(types))}")
    setattr(section, key, _coerce(dotted, types[key], value))


def parse_override(item: str) -> tuple[str, Any]:
    """Return (dotted key, value) parsed from a ``KEY=VALUE`` override.

    The value is read as a TOML value (``4``, ``0.5``, ``true``, ``"x"``); a bare
    word that is not valid TOML is taken as a string (``radio.rb_sharing=time-slotted``).
    """
    if "=" not in item:
        raise ConfigError(f"--set {item!r}: expected KEY=VALUE, e.g. radio.resource_blocks=3")
    key, raw = item.split("=", 1)
    key, raw = key.strip(), raw.strip()
    if not key:
        raise ConfigError(f"--set {item!r}: the key is empty")
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return key, value


def validate(config: Config) -> Config:
    """Return ``config`` after checking every choice and range; raise ConfigError otherwise."""
    for (section_name, key), choices in _CHOICES.items():
        value = getattr(getattr(config, section_name), key)
        if value not in choices:
            raise ConfigError(f"{section_name}.{key} = {value!r} is not one of: {', '.join(choices)}")
    for (section_name, key), (bound, inclusive) in _MINIMUM.items():
        value = getattr(getattr(config, section_name), key)
        if value < bound or (not inclusive and value == bound):
            relation = "≥" if inclusive else ">"
            raise ConfigError(f"{section_name}.{key} = {value!r} must be {relation} {bound}")
    algorithm = config.run.algorithm
    if algorithm not in ALGORITHMS and not _is_import_path(algorithm):
        raise ConfigError(
            f"run.algorithm = {algorithm!r} is not one of: {', '.join(ALGORITHMS)}, "
            f"nor a plug-in 'module:factory' or 'path/to/file.py:factory'"
        )
    for name, value in (
        ("clustering.fraction", config.clustering.fraction),
        ("network.quorum", config.network.quorum),
        ("attack.fraction", config.attack.fraction),
    ):
        if value > 1:
            raise ConfigError(f"{name} = {value} must be ≤ 1")
    for item in filter(None, (part.strip() for part in config.attack.vehicles.split(","))):
        if not item.isdigit() or int(item) >= config.run.vehicles:
            raise ConfigError(
                f"attack.vehicles = {config.attack.vehicles!r}: expected comma-separated vehicle ids "
                f"0..{config.run.vehicles - 1}"
            )
    if not 1 <= config.network.first_message_s <= 300:  # an honest one may take a second; a silent call holds a slot
        raise ConfigError(f"network.first_message_s = {config.network.first_message_s} must be in [1, 300] s")
    if config.aggregation.trim_ratio >= 0.5:
        raise ConfigError(
            f"aggregation.trim_ratio = {config.aggregation.trim_ratio} must be < 0.5 (it is cut at each end)"
        )
    if not -1 <= config.aggregation.min_cosine <= 1:
        raise ConfigError(f"aggregation.min_cosine = {config.aggregation.min_cosine} must be in [-1, 1] (a cosine)")
    if not 0 <= config.aggregation.quarantine_rate <= 1:
        raise ConfigError(
            f"aggregation.quarantine_rate = {config.aggregation.quarantine_rate} must be in [0, 1] (a share)"
        )
    if config.aggregation.root_samples < 0:
        raise ConfigError(f"aggregation.root_samples = {config.aggregation.root_samples} must be >= 0 (0: no root set)")
    if config.aggregation.root_samples and config.aggregation.mec != "anchored":
        raise ConfigError(
            f"aggregation.root_samples = {config.aggregation.root_samples} anchors the MEC's "
            f"'anchored' rule; aggregation.mec is {config.aggregation.mec!r}"
        )
    if not config.aggregation.norm_ratio > 0:
        raise ConfigError(f"aggregation.norm_ratio = {config.aggregation.norm_ratio} must be > 0")
    if config.run.algorithm == "hierfavg" and config.hierfavg.edges > config.run.vehicles:
        raise ConfigError(
            f"hierfavg.edges = {config.hierfavg.edges} exceeds run.vehicles = {config.run.vehicles}: "
            f"every edge's aggregator is a vehicle"
        )
    if config.ifca.clusters > 256:  # the wire's bound on model versions (docs/bounds.md)
        raise ConfigError(f"ifca.clusters = {config.ifca.clusters} must be ≤ 256 (model versions a round may carry)")
    for name, value in (
        ("feddrift.delta", config.feddrift.delta),
        ("feddrift.merge_delta", config.feddrift.merge_delta),
    ):
        if value > 1:
            raise ConfigError(f"{name} = {value} must be ≤ 1 (a difference of 0–1 losses)")
    if Path(name := config.tracking.run_name).is_absolute() or ".." in Path(name).parts:
        raise ConfigError(f"tracking.run_name = {name!r} must be a relative name without '..'")
    try:
        password = urlsplit(config.tracking.mlflow).password
    except ValueError as exc:
        raise ConfigError(f"tracking.mlflow = {config.tracking.mlflow!r} is not a URI: {exc}") from None
    if password is not None:  # the run's config.toml would keep it
        raise ConfigError("tracking.mlflow holds a password: give it in MLFLOW_TRACKING_PASSWORD, not in the URI")
    if config.data.min_shards > config.data.max_shards:
        raise ConfigError(
            f"data.min_shards = {config.data.min_shards} exceeds data.max_shards = {config.data.max_shards}"
        )
    if config.run.data_dir and not Path(config.run.data_dir).is_dir():
        raise ConfigError(f"data directory {config.run.data_dir!r} does not exist")
    return config


def without_tracking(config: Config) -> Config:
    """Return ``config`` with the tracking section at its defaults: what the run computes (tracking is a sink)."""
    return dataclasses.replace(config, tracking=TrackingConfig())


def _is_import_path(value: str) -> bool:
    target, _, attribute = value.rpartition(":")
    return bool(target) and attribute.isidentifier()


def loads_config(text: str, overrides: list[str] | None = None) -> Config:
    """Return the config described by a TOML string (e.g. the run's config a server sends),
    with ``overrides`` (``KEY=VALUE``) applied before it is validated."""
    try:
        tree = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config is not valid TOML: {exc}") from None

    def layers(config: Config) -> None:
        _apply_tree(config, tree, "config")
        for item in overrides or []:
            _set(config, *parse_override(item))

    return _resolved(layers)


def _resolved(layers: Callable[[Config], None]) -> Config:
    """Return the validated config of ``layers`` (file, options, ``--set``) laid over the plain defaults, or over
    the :data:`ALGORITHM_DEFAULTS` of the built-in algorithm they name: what they set themselves wins."""
    config = Config()
    layers(config)
    if defaults := ALGORITHM_DEFAULTS.get(config.run.algorithm):
        config = Config()
        for dotted, value in defaults.items():
            _set(config, dotted, value)
        layers(config)
    return validate(config)


def _apply_tree(config: Config, tree: dict, origin: str) -> Config:
    for section_name, table in tree.items():
        if not isinstance(table, dict):
            raise ConfigError(f"{origin}: top-level key {section_name!r} must be a [section] table")
        for key, value in table.items():
            _set(config, f"{section_name}.{key}", value)
    return config


def read_toml(path: str | Path, what: str) -> dict:
    """Return the TOML file at ``path`` as a dict; ConfigError naming ``what`` if missing or invalid."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{what} {str(path)!r} does not exist")
    try:
        return tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{what} {str(path)!r} is not valid TOML: {exc}") from None


def load_config(
    path: str | Path | None = None,
    overrides: list[str] | None = None,
    **options: Any,
) -> Config:
    """Return the resolved config: defaults (the algorithm's, :data:`ALGORITHM_DEFAULTS`), then the TOML file, then
    options, then ``--set``.

    ``options`` are the ``run`` keys given as command-line flags (``None`` = not given).
    """
    tree = read_toml(path, "config file") if path is not None else {}

    def layers(config: Config) -> None:
        _apply_tree(config, tree, str(path))
        for key, value in options.items():
            if value is not None:
                _set(config, f"run.{key}", value)
        for item in overrides or []:
            _set(config, *parse_override(item))

    return _resolved(layers)


def to_dict(config: Config) -> dict[str, dict[str, Any]]:
    """Return the config as nested plain dicts."""
    return dataclasses.asdict(config)


def dumps_config(config: Config) -> str:
    """Return the fully resolved config as TOML text."""
    return tomli_w.dumps(to_dict(config))


def dump_config(config: Config, path: str | Path) -> None:
    """Write the fully resolved config as TOML, loadable again with ``--config``."""
    Path(path).write_text(dumps_config(config))


def config_keys() -> list[str]:
    """Return every dotted key, for help texts."""
    config = Config()
    return [f"{s.name}.{f.name}" for s in fields(config) for f in fields(getattr(config, s.name))]
