"""The two aggregation tiers as configured: ``aggregation.head`` at cluster-heads, ``aggregation.mec`` at the MEC.

Each is one of :data:`cvfl.common.choices.AGGREGATION_RULES`, applied per model
version (:func:`cvfl.common.robust.robust_aggregate`). ``fedavg`` at both tiers is
eq. 1 of the paper, bit for bit the same as :func:`cvfl.common.aggregation.apply_updates`.
An update that is not finite (a diverged or malicious vehicle's) enters no aggregate,
as the wire refuses it between processes.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from cvfl.common.aggregation import Update
from cvfl.common.config import Config
from cvfl.common.robust import RobustParams, robust_aggregate
from cvfl.common.seeding import rng
from cvfl.rounds.messages import ClusterAggregate, Received


def robust_params(config: Config, noise: bool = False) -> RobustParams:
    """Return the rule parameters of ``config``; FLAME's noise only where asked (the MEC: it is seeded per round)."""
    a = config.aggregation
    return RobustParams(trim_ratio=a.trim_ratio, tolerated=a.tolerated, clip_multiple=a.clip_multiple,
                        noise=a.noise if noise else 0.0, min_cosine=a.min_cosine, norm_ratio=a.norm_ratio)


def head_aggregate(config: Config, updates: Sequence[Update]) -> ClusterAggregate:
    """Return a cluster-head's aggregate of its own update (first) and its members' (first tier), and the
    positions of the members' updates the rule left out. The head keeps its own: the MEC judges it."""
    if not np.isfinite(updates[0].delta).all():
        return ClusterAggregate(updates[0], ())  # its own, as it is: the MEC refuses it
    finite = [i for i, u in enumerate(updates) if np.isfinite(u.delta).all()]
    outcome = robust_aggregate(config.aggregation.head, [updates[i] for i in finite], robust_params(config),
                               keep=frozenset({0}))
    kept = {finite[i] for i in outcome.accepted}
    return ClusterAggregate(outcome.update, tuple(i for i in range(1, len(updates)) if i not in kept))


def mec_apply(config: Config, versions: Sequence[np.ndarray], received: Sequence[Received], round_index: int = 0,
              reference: Mapping[int, np.ndarray] | None = None) -> tuple[tuple[np.ndarray, ...], tuple[int, ...]]:
    """Return every model version moved by the MEC's rule over its own received updates (second tier), and
    the senders whose updates the rule left out (sorted). FLAME's noise is drawn from the round's stream;
    ``reference`` holds the MEC's own update per version, the trusted anchor of ``anchored`` (when given)."""
    result, rejected = list(versions), set()
    for version in sorted({r.update.model_version for r in received}):
        if not 0 <= version < len(result):
            raise ValueError(f"update for unknown model version {version}")
        mine = [r for r in received if r.update.model_version == version]
        ok = [bool(np.isfinite(r.update.delta).all()) for r in mine]
        finite = [r for r, good in zip(mine, ok) if good]
        rejected |= {r.sender_id for r, good in zip(mine, ok) if not good}
        if not finite:
            continue
        noise = rng(config.run.seed, "aggregation-noise", round_index, version)
        outcome = robust_aggregate(config.aggregation.mec, [r.update for r in finite], robust_params(config, True), noise,
                                   anchor=(reference or {}).get(version))
        rejected |= {r.sender_id for i, r in enumerate(finite) if i not in outcome.accepted}
        result[version] = (result[version].astype(np.float64) + outcome.update.delta).astype(np.float32)
    return tuple(result), tuple(sorted(rejected))
