"""Poisoning-resistant aggregation rules, as pure functions over :class:`Update` lists.

Either tier may use them: a cluster-head over its members' updates, the MEC server
over the heads' aggregates and the direct uploads. Each rule returns the aggregate,
the indices of the inputs that entered it, and a suspicion score per input (higher is
more suspicious):

- ``fedavg``: eq. 1 exactly (:func:`cvfl.learning.aggregation.fedavg`); every score 0.
- ``median``, ``trimmed-mean``: coordinate-wise median and trimmed mean, unweighted
  (Yin et al., "Byzantine-robust distributed learning: towards optimal statistical
  rates", ICML 2018); score = L2 distance of the update to the aggregate.
- ``krum``: multi-Krum (Blanchard et al., "Machine learning with adversaries:
  Byzantine tolerant gradient descent", NeurIPS 2017); score = Krum score, the sum of
  squared distances to the update's n − f − 2 nearest neighbours.
- ``norm-clip``: each update's L2 norm clipped to ``clip_multiple`` × the median norm,
  then FedAvg; score = norm / median norm.
- ``flame``: FLAME (Nguyen et al., "FLAME: taming backdoors in federated learning",
  USENIX Security 2022): HDBSCAN on cosine distances keeps the majority cluster, whose
  members are clipped, averaged and noised; score = cosine distance to that cluster's
  medoid. It rejects by direction: a scaled copy of an honest update is kept and clipped.
  Updates of one direction (cosine distance at most ``TIE_DISTANCE``) are a tie: kept or
  rejected together, never split by rounding. A zero update has no direction and ties
  with nothing, another zero update included.
- ``anchored``: the inputs are judged against an anchor: a trusted update given as
  ``anchor`` (at the MEC: its own, trained on a small root set, as FLTrust's server
  update: Cao et al., "FLTrust: Byzantine-robust federated learning via trust
  bootstrapping", NDSS 2021), else the mean of those in ``keep`` (at a cluster-head: its
  own update, the one it knows to be honest), else their coordinate-wise median. An
  input is accepted when its cosine to the anchor is at least ``min_cosine`` and its norm
  at most ``norm_ratio`` × the anchor's norm (without a trusted or kept input: the median
  norm); the accepted are averaged as in eq. 1. Score = cosine distance to the anchor. A
  zero update (a free rider's) has no direction: rejected. Against a trusted anchor the
  rule needs no honest majority: when nothing fits, nothing is accepted and the
  aggregate is the zero update.

:func:`bound_claims` and :func:`floor_seconds` bound what a vehicle reports about
itself (its sample count, which is its FedAvg weight, and its compute time).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from cvfl.core.choices import AGGREGATION_RULES
from cvfl.core.config import Config
from cvfl.learning.aggregation import Update, check_compatible, fedavg

RULES = AGGREGATION_RULES


@dataclass(frozen=True)
class RobustParams:
    """Parameters of the robust rules; each rule reads only its own."""

    trim_ratio: float = 0.2  # trimmed-mean: share cut at each end per coordinate, 0 <= r < 0.5
    tolerated: int = 1  # krum: f, attackers tolerated; multi-Krum keeps n - f
    clip_multiple: float = 1.0  # norm-clip, flame: norm bound = multiple × median norm
    noise: float = 0.0  # flame: noise std = noise × norm bound (FLAME's λ), 0 for none
    min_cosine: float = 0.0  # anchored: the least cosine to the anchor, in [-1, 1]
    norm_ratio: float = 3.0  # anchored: the largest norm, as a multiple of the anchor's

    def __post_init__(self) -> None:
        if not 0.0 <= self.trim_ratio < 0.5:
            raise ValueError(f"trim_ratio must be in [0, 0.5), got {self.trim_ratio}")
        if isinstance(self.tolerated, bool) or not isinstance(self.tolerated, (int, np.integer)) or self.tolerated < 0:
            raise ValueError(f"tolerated must be an int >= 0, got {self.tolerated!r}")
        if not self.clip_multiple > 0.0 or not math.isfinite(self.clip_multiple):
            raise ValueError(f"clip_multiple must be finite and > 0, got {self.clip_multiple}")
        if not self.noise >= 0.0 or not math.isfinite(self.noise):
            raise ValueError(f"noise must be finite and >= 0, got {self.noise}")
        if not -1.0 <= self.min_cosine <= 1.0:
            raise ValueError(f"min_cosine must be in [-1, 1], got {self.min_cosine}")
        if not self.norm_ratio > 0.0 or not math.isfinite(self.norm_ratio):
            raise ValueError(f"norm_ratio must be finite and > 0, got {self.norm_ratio}")


@dataclass(frozen=True)
class RobustResult:
    """An aggregate, the inputs that entered it, and each input's suspicion score."""

    update: Update  # model_version of the inputs; num_samples summed over the accepted
    accepted: tuple[int, ...]  # indices into the input list
    scores: np.ndarray  # (n,) float64, higher = more suspicious; meaning per rule above


def robust_aggregate(
    rule: str,
    updates: Sequence[Update],
    params: RobustParams = RobustParams(),
    rng: np.random.Generator | None = None,
    keep: frozenset[int] = frozenset(),
    anchor: np.ndarray | None = None,
) -> RobustResult:
    """Return the aggregate of ``updates`` under ``rule`` (one of :data:`RULES`).

    The inputs at the indices in ``keep`` are accepted whatever the rule's verdict (a
    cluster-head keeps its own update; the MEC judges it). ``anchor`` is a trusted
    update, which only ``anchored`` reads (and then judges even a single input). Any
    other single update is returned as it is (accepted, score 0, no noise). Float64
    accumulation, float32 result. ``rng`` is needed only by ``flame`` with ``noise > 0``.
    Raises ValueError on an unknown rule, an empty list, mixed model versions or shapes,
    non-finite values, or ``flame`` with noise and no ``rng``.
    """
    if rule not in RULES:
        raise ValueError(f"unknown aggregation rule {rule!r}; choose one of {', '.join(RULES)}")
    if rule == "flame" and params.noise > 0 and rng is None:
        raise ValueError(f"flame with noise={params.noise} needs an rng")
    deltas = _stack(updates)
    n = len(updates)
    if not set(keep) <= set(range(n)):
        raise ValueError(f"keep names inputs {sorted(set(keep) - set(range(n)))} of {n}")
    if anchor is not None and rule != "anchored":
        raise ValueError(f"only the anchored rule takes a trusted anchor, not {rule!r}")
    if n == 1 and anchor is None:
        return RobustResult(updates[0], (0,), np.zeros(1))
    everyone = tuple(range(n))
    total = sum(u.num_samples for u in updates)
    if rule == "fedavg":
        return RobustResult(fedavg(updates), everyone, np.zeros(n))
    if rule == "krum":
        return _krum(updates, deltas, params.tolerated, keep)
    if rule == "median":
        center = np.median(deltas, axis=0)
    elif rule == "trimmed-mean":
        cut = math.floor(params.trim_ratio * n)  # from each end, per coordinate
        center = np.sort(deltas, axis=0)[cut : n - cut].mean(axis=0)
    if rule in ("median", "trimmed-mean"):
        scores = np.linalg.norm(deltas - center, axis=1)
        return RobustResult(_update(center, total, updates), everyone, scores)
    norms = np.linalg.norm(deltas, axis=1)
    if rule == "anchored":
        return _anchored(updates, deltas, norms, params, keep, None if anchor is None else _trusted(anchor, deltas))
    if rule == "norm-clip":
        median_norm = float(np.median(norms))
        with np.errstate(divide="ignore", invalid="ignore"):
            scores = np.where(norms > 0, norms / median_norm, 0.0)
        mean = _weighted_mean(updates, deltas, _clip_scale(norms, params.clip_multiple * median_norm), everyone)
        return RobustResult(_update(mean, total, updates), everyone, scores)
    return _flame(updates, deltas, norms, params, rng, keep)


def bound_claims(claims: Sequence[int], cap_multiple: float) -> np.ndarray:
    """Return the sample-count claims capped at ceil(cap_multiple × their median), as int64 >= 1.

    A vehicle that claims 1000× the usual count would otherwise take most of the
    FedAvg weight (eq. 1) with one update.
    """
    values = np.asarray(claims)
    if values.ndim != 1 or values.size == 0:
        raise ValueError(f"claims must be a non-empty flat sequence, got shape {values.shape}")
    if not np.issubdtype(values.dtype, np.integer):
        raise ValueError(f"claims must be integers, got dtype {values.dtype}")
    if (values < 1).any():
        raise ValueError(f"claims must be >= 1, got {values[values < 1][:5].tolist()}")
    if not cap_multiple > 0 or not math.isfinite(cap_multiple):
        raise ValueError(f"cap_multiple must be finite and > 0, got {cap_multiple}")
    cap = max(1, math.ceil(cap_multiple * float(np.median(values))))
    return np.minimum(values.astype(np.int64), cap)


def floor_seconds(values: ArrayLike, floor: float) -> np.ndarray:
    """Return the reported durations raised to at least ``floor`` seconds, as float64."""
    array = np.asarray(values, dtype=np.float64)
    if not math.isfinite(floor) or floor < 0:
        raise ValueError(f"floor must be finite and >= 0 seconds, got {floor}")
    if not np.isfinite(array).all():
        raise ValueError(f"reported seconds must be finite, got {array[~np.isfinite(array)][:5].tolist()}")
    return np.maximum(array, floor)


def _stack(updates: Sequence[Update]) -> np.ndarray:
    """Return the deltas as one (n, P) float64 array, after fedavg's input checks."""
    check_compatible(updates, "aggregate")
    deltas = np.stack([u.delta for u in updates]).astype(np.float64)
    bad = np.flatnonzero(~np.isfinite(deltas).all(axis=1))
    if bad.size:
        raise ValueError(f"updates {bad.tolist()} hold non-finite values")
    return deltas


def _update(mean: np.ndarray, total: int, updates: Sequence[Update]) -> Update:
    """Return the float64 ``mean`` as a float32 Update of ``total`` samples at the inputs' model version."""
    return Update(mean.astype(np.float32), total, updates[0].model_version)


def _clip_scale(norms: np.ndarray, bound: float) -> np.ndarray:
    """Return the factor min(1, bound / norm) per update: scaled down, never up."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(norms > bound, bound / norms, 1.0)


def _weighted_mean(
    updates: Sequence[Update], deltas: np.ndarray, scale: np.ndarray, chosen: Sequence[int]
) -> np.ndarray:
    """Return the float64 sample-weighted mean (eq. 1) of the ``chosen`` deltas, each times its ``scale``."""
    idx = np.asarray(chosen)
    samples = np.array([updates[i].num_samples for i in idx], dtype=np.float64)
    return (samples / samples.sum() * scale[idx]) @ deltas[idx]


def _krum(updates: Sequence[Update], deltas: np.ndarray, tolerated: int, keep: frozenset[int]) -> RobustResult:
    """Return multi-Krum: the FedAvg of the n − f updates of lowest Krum score (and of those in ``keep``).

    Krum's guarantee needs n > 2f + 2; below it the rule degrades rather than fails,
    scoring over max(1, n − f − 2) neighbours and keeping max(1, n − f) updates.
    """
    n = len(updates)
    neighbours = max(1, n - tolerated - 2)
    kept = max(1, n - tolerated)
    # imported here: scipy.spatial takes about half a second to load, in every process that aggregates at all
    from scipy.spatial.distance import pdist, squareform

    squared = squareform(pdist(deltas, "sqeuclidean"))
    np.fill_diagonal(squared, np.inf)  # an update is not its own neighbour
    scores = np.sort(squared, axis=1)[:, :neighbours].sum(axis=1)  # Krum score, Blanchard et al. §4
    accepted = tuple(sorted({int(i) for i in np.argsort(scores, kind="stable")[:kept]} | keep))
    return RobustResult(fedavg([updates[i] for i in accepted]), accepted, scores)


def _trusted(anchor: np.ndarray, deltas: np.ndarray) -> np.ndarray:
    """Return a trusted anchor as float64, after checking it against the inputs."""
    vector = np.asarray(anchor, dtype=np.float64)
    if vector.shape != deltas.shape[1:]:
        raise ValueError(f"the anchor has shape {vector.shape}, the updates {deltas.shape[1:]}")
    if not np.isfinite(vector).all():
        raise ValueError("the anchor holds non-finite values")
    return vector


def _anchored(
    updates: Sequence[Update],
    deltas: np.ndarray,
    norms: np.ndarray,
    params: RobustParams,
    keep: frozenset[int],
    trusted: np.ndarray | None = None,
) -> RobustResult:
    """Return the FedAvg of the inputs close enough in direction and norm to the anchor (see the module doc)."""
    if trusted is not None or keep:
        anchor = trusted if trusted is not None else deltas[sorted(keep)].mean(axis=0)
        anchor_norm = float(np.linalg.norm(anchor))
    else:
        anchor = np.median(deltas, axis=0)
        anchor_norm = float(np.median(norms))
    length = float(np.linalg.norm(anchor))
    with np.errstate(divide="ignore", invalid="ignore"):
        cosine = np.where((norms > 0) & (length > 0), deltas @ anchor / (norms * length), -np.inf)
    fits = (cosine >= params.min_cosine) & (norms <= params.norm_ratio * anchor_norm)
    accepted = tuple(sorted({int(i) for i in np.flatnonzero(fits)} | keep))
    scores = np.clip(1.0 - np.where(np.isfinite(cosine), cosine, 0.0), 0.0, 2.0)
    if not accepted and trusted is not None:  # nothing like the trusted update: nothing moves the model
        return RobustResult(
            _update(np.zeros(deltas.shape[1]), sum(u.num_samples for u in updates), updates), (), scores
        )
    if not accepted:  # nothing resembles the anchor (e.g. a zero median): no update to trust over the rest
        accepted = tuple(range(len(updates)))
    return RobustResult(fedavg([updates[i] for i in accepted]), accepted, scores)


# Cosine distances up to this are a tie (the same direction up to float64 rounding of
# float32 updates): HDBSCAN may split tied points by rounding noise, FLAME does not.
TIE_DISTANCE = 1e-9


def _cosine_distances(deltas: np.ndarray, norms: np.ndarray) -> np.ndarray:
    """Return the (n, n) cosine distances in [0, 2]; a zero update is at distance 1 from all others."""
    unit = np.divide(deltas, norms[:, None], out=np.zeros_like(deltas), where=norms[:, None] > 0)
    distances = np.clip(1.0 - unit @ unit.T, 0.0, 2.0)
    zero = norms == 0
    distances[zero, :] = distances[:, zero] = 1.0
    np.fill_diagonal(distances, 0.0)
    distances = (distances + distances.T) / 2  # exactly symmetric, as HDBSCAN expects
    distances[distances <= TIE_DISTANCE] = 0.0  # a tie is an exact tie, whatever the rounding
    return distances


def _flame(
    updates: Sequence[Update],
    deltas: np.ndarray,
    norms: np.ndarray,
    params: RobustParams,
    rng: np.random.Generator | None,
    keep: frozenset[int],
) -> RobustResult:
    """Return FLAME: majority cluster by HDBSCAN on cosine distances, clipped, averaged, noised."""
    from sklearn.cluster import HDBSCAN  # scikit-learn >= 1.3; imported here so other rules need none

    n = len(updates)
    distances = _cosine_distances(deltas, norms)
    labels = (
        HDBSCAN(metric="precomputed", min_cluster_size=n // 2 + 1, min_samples=1, allow_single_cluster=True, copy=True)
        .fit(distances)
        .labels_
    )
    if (labels >= 0).any():
        # min_cluster_size > n/2 leaves at most one cluster; bincount's argmax takes the largest anyway
        cluster = labels == np.bincount(labels[labels >= 0]).argmax()
        # ties are HDBSCAN's to break by rounding: whatever is as close to a member as the
        # members are to each other (TIE_DISTANCE) is in, so equal directions stand or fall together
        cluster |= (distances[cluster] <= TIE_DISTANCE).any(axis=0)
        majority = tuple(int(i) for i in np.flatnonzero(cluster))
    else:
        majority = tuple(range(n))  # all noise: no majority to trust over the rest
    members = np.asarray(majority)
    accepted = tuple(sorted(set(majority) | keep))
    medoid = members[distances[np.ix_(members, members)].sum(axis=1).argmin()]
    bound = params.clip_multiple * float(np.median(norms[members]))
    mean = _weighted_mean(updates, deltas, _clip_scale(norms, bound), accepted)
    if params.noise > 0:
        if rng is None:  # robust_aggregate refuses this before any work
            raise ValueError(f"flame with noise={params.noise} needs an rng")
        mean = mean + rng.normal(0.0, params.noise * bound, size=mean.shape)  # FLAME's adaptive noise, σ = λ·S
    total = sum(updates[i].num_samples for i in accepted)
    return RobustResult(_update(mean, total, updates), accepted, distances[medoid].copy())


def robust_params(config: Config, noise: bool = False) -> RobustParams:
    """Return the rule parameters of ``config``; FLAME's noise only where asked (the MEC: it is seeded per round)."""
    a = config.aggregation
    return RobustParams(
        trim_ratio=a.trim_ratio,
        tolerated=a.tolerated,
        clip_multiple=a.clip_multiple,
        noise=a.noise if noise else 0.0,
        min_cosine=a.min_cosine,
        norm_ratio=a.norm_ratio,
    )
