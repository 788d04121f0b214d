"""The one source of every closed set of configuration values."""

from __future__ import annotations

SCENARIOS = ("freeway", "parking-lot")
MOBILITY_MODES = ("resample", "continuous")
RB_SHARING_RULES = ("exclusive", "time-slotted")
MATCHING_METHODS = ("exact", "ilp")
DATASETS = ("fmnist", "mnist")
MODELS = ("mlp", "cnn")
ALGORITHMS = ("cvfl", "vanilla")  # built in; any other run.algorithm is an import path
LINKAGES = ("average", "complete", "single", "weighted")
CLUSTERING_MODES = ("auto", "on", "off")
SIZE_NORMALISATION = ("max", "sum")
ATTACKS = ("scale", "sign-flip", "gaussian", "label-flip", "sample-inflation", "free-rider")
AGGREGATION_RULES = ("fedavg", "median", "trimmed-mean", "krum", "norm-clip", "flame", "anchored")
