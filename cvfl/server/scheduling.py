"""Cluster-head selection and resource-block allocation (Step 2, problem 12, Algorithm 1).

Implements the greedy knapsack of Taïk, Mlika & Cherkaoui, "Clustered Vehicular
Federated Learning": a vehicle's cost ``c_k`` is the fewest resource blocks (RBs),
best rates first, whose summed V2I rate lets it upload the model before its
deadline; candidates are visited by decreasing ``I_k / c_k`` and each takes its
best still-free RBs, or is skipped when those no longer suffice.

Two RB-sharing rules are offered:

``"exclusive"`` (default, problem 12 as written)
    an RB carries at most one cluster-head's upload in a round.
``"time-slotted"``
    an RB that has finished one head's upload may carry another head's upload
    later in the round, provided every upload still ends before its head's
    deadline.  This is how more heads than RBs can be elected (the paper's
    Table II); the authors' code reaches it by not booking RBs at all.

Also provides :func:`select_direct_uploaders`, the vanilla-FL baseline (every
participant uploads straight to the MEC server, no V2V, no waiting).

Everything here is a pure function over numpy arrays; times are emulated
seconds from the start of the round.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterator, Sequence

import numpy as np

__all__ = [
    "RB_SHARING_RULES",
    "Schedule",
    "head_upload_budget_s",
    "min_upload_rate_bps",
    "rb_costs",
    "select_cluster_heads",
    "select_direct_uploaders",
]

#: Accepted values of ``rb_sharing``.
RB_SHARING_RULES: tuple[str, ...] = ("exclusive", "time-slotted")

# The greedy walk evaluates candidates in vectorised chunks; it starts small
# because the first candidate usually fits, and doubles while none does.
_FIRST_CHUNK = 256
_MAX_CHUNK = 65_536

# Exact maximum-count allocation for the vanilla baseline enumerates the set
# partitions of the RBs (Bell(6) = 203); beyond that the greedy is used.
_EXACT_DIRECT_MAX_RBS = 6


@dataclass(frozen=True, eq=False)
class Schedule:
    """The outcome of Step 2: who uploads to the MEC server, on which RBs, when.

    RBs are given as the paper's allocation matrix ``alpha`` rather than a dict,
    because one (K, Q) boolean array serves both sharing rules (under
    ``"time-slotted"`` a column may hold several heads, one after the other) and
    stays vectorisable.  Use :meth:`resource_blocks_of` for one vehicle's RBs.

    Attributes
    ----------
    heads : numpy.ndarray
        (n,) int64 vehicle indices, in selection order.
    alpha : numpy.ndarray
        (K, Q) bool, ``alpha[k, q]`` is True iff RB ``q`` carries ``k``'s upload.
        Columns are the columns of the ``rate_bps`` the schedule was built from.
    upload_start_s, upload_end_s : numpy.ndarray
        (n,) float64, aligned with ``heads``: emulated seconds from round start.
    upload_rate_bps : numpy.ndarray
        (n,) float64, aligned with ``heads``: summed V2I rate on the head's RBs.
    deadline_s : numpy.ndarray
        (K,) float64, the deadline each vehicle's upload was checked against:
        its standing time, capped by ``round_deadline_s`` when one was given.
    cost_rbs : numpy.ndarray
        (K,) int64, ``c_k`` = fewest RBs (with every RB free) meeting the
        deadline; 0 means the vehicle cannot make it at all.
    feasible : numpy.ndarray
        (K,) bool, ``cost_rbs > 0``.
    rb_sharing : str
        The sharing rule used, one of :data:`RB_SHARING_RULES`.
    """

    heads: np.ndarray
    alpha: np.ndarray
    upload_start_s: np.ndarray
    upload_end_s: np.ndarray
    upload_rate_bps: np.ndarray
    deadline_s: np.ndarray
    cost_rbs: np.ndarray
    feasible: np.ndarray
    rb_sharing: str = "exclusive"

    def __post_init__(self) -> None:
        for name in ("heads", "alpha", "upload_start_s", "upload_end_s",
                     "upload_rate_bps", "deadline_s", "cost_rbs", "feasible"):
            getattr(self, name).setflags(write=False)

    @property
    def n_heads(self) -> int:
        """Return the number of selected vehicles."""
        return int(self.heads.size)

    @property
    def is_head(self) -> np.ndarray:
        """Return a (K,) bool mask of the selected vehicles."""
        return self.alpha.any(axis=1)

    def resource_blocks_of(self, vehicle: int) -> tuple[int, ...]:
        """Return the RB indices carrying ``vehicle``'s upload (empty if not selected)."""
        return tuple(int(q) for q in np.flatnonzero(self.alpha[vehicle]))

    def rb_assignment(self) -> dict[int, tuple[int, ...]]:
        """Return ``{head: RB indices}`` for every selected vehicle, in selection order."""
        return {int(k): self.resource_blocks_of(int(k)) for k in self.heads}


# --------------------------------------------------------------------------- #
# Costs
# --------------------------------------------------------------------------- #


def head_upload_budget_s(
    standing_time_s: np.ndarray | float,
    train_time_s: np.ndarray | float,
    delta_s: float,
    aggregation_s: float = 0.0,
) -> np.ndarray:
    """Return the time a cluster-head has left for its V2I upload, T_k − t_train − δ − T_agg.

    A head trains, waits δ for its members' updates, aggregates, then uploads
    (paper §III-C, "Resource Blocks").  The result may be ≤ 0 (no time left)
    or +inf (a parked vehicle never leaves coverage).

    Parameters
    ----------
    standing_time_s : array_like
        T_k, seconds the vehicle stays in coverage (eq. 5), may be +inf.
    train_time_s : array_like
        Estimated local training time, seconds.
    delta_s : float
        δ, the head's waiting time for member updates, seconds.
    aggregation_s : float
        T_agg, the head's aggregation time, seconds.
    """
    _check_non_negative_scalar("delta_s", delta_s)
    _check_non_negative_scalar("aggregation_s", aggregation_s)
    standing = np.asarray(standing_time_s, dtype=np.float64)
    train = np.asarray(train_time_s, dtype=np.float64)
    _check_array_values("standing_time_s", standing, allow_inf=True)
    _check_array_values("train_time_s", train)
    # paper §III-C: t_train + t_up + T_agg + δ ≤ T_k
    return standing - train - delta_s - aggregation_s


def min_upload_rate_bps(model_bits: float, budget_s: np.ndarray | float) -> np.ndarray:
    """Return r_min = s / t_up_max, the rate needed to upload ``model_bits`` within ``budget_s``.

    +inf where the budget is ≤ 0 (no rate suffices), 0 where it is +inf.
    """
    _check_positive_scalar("model_bits", model_bits)
    budget = np.asarray(budget_s, dtype=np.float64)
    if np.isnan(budget).any():
        raise ValueError("budget_s contains NaN")
    with np.errstate(divide="ignore"):
        # eq. 6: t_up = s / r_min
        return np.where(budget > 0, model_bits / np.where(budget > 0, budget, 1.0), np.inf)


def rb_costs(rate_bps: np.ndarray, min_rate_bps: np.ndarray) -> np.ndarray:
    """Return c_k, the fewest RBs (best rates first) whose summed rate reaches r_min.

    0 marks a vehicle that cannot reach its minimum rate even with every RB
    (including r_min = +inf, i.e. no time budget).  A zero total rate never
    suffices, even for r_min = 0.

    Parameters
    ----------
    rate_bps : numpy.ndarray
        (K, Q) achievable V2I rate of vehicle k on RB q (eq. 7), ≥ 0.
    min_rate_bps : numpy.ndarray
        (K,) minimum rate r_min of each vehicle, ≥ 0, may be +inf.

    Returns
    -------
    numpy.ndarray
        (K,) int64 costs in ``0..Q``.
    """
    rate = _as_rate_matrix(rate_bps)
    min_rate = np.asarray(min_rate_bps, dtype=np.float64)
    if min_rate.shape != (rate.shape[0],):
        raise ValueError(
            f"min_rate_bps has shape {min_rate.shape}, expected ({rate.shape[0]},) "
            f"to match rate_bps {rate.shape}"
        )
    if np.isnan(min_rate).any() or (min_rate < 0).any():
        raise ValueError(f"min_rate_bps must be ≥ 0 and not NaN, got min {np.nanmin(min_rate)!r}")
    if rate.shape[1] == 0:
        return np.zeros(rate.shape[0], dtype=np.int64)
    # Algorithm 1, cost evaluation: best RBs first until r_k ≥ r_k,min
    cumulative = np.cumsum(-np.sort(-rate, axis=1), axis=1)
    reached = (cumulative >= min_rate[:, None]) & (cumulative > 0)
    return np.where(reached.any(axis=1), reached.argmax(axis=1) + 1, 0).astype(np.int64)


# --------------------------------------------------------------------------- #
# Cluster-head selection
# --------------------------------------------------------------------------- #


def select_cluster_heads(
    diversity: np.ndarray,
    rate_bps: np.ndarray,
    standing_time_s: np.ndarray,
    train_time_s: np.ndarray,
    model_bits: float,
    delta_s: float,
    aggregation_s: float = 0.0,
    resource_blocks: int | Sequence[int] | None = None,
    rb_sharing: str = "exclusive",
    round_deadline_s: float | None = None,
) -> Schedule:
    """Return the cluster-heads and their RBs chosen by Algorithm 1's greedy knapsack.

    Vehicles that cannot meet t_train + δ + T_agg + t_up ≤ T_k even with every
    RB are filtered out (constraint 12b).  The others are visited by decreasing
    I_k / c_k (ties: lower index first).  Each takes the fewest of its best RBs
    available to it that still meet its deadline; a candidate for which no such
    set exists any more is skipped and the walk goes on with the next one.

    Parameters
    ----------
    diversity : numpy.ndarray
        (K,) diversity index I_k (eq. 2), ≥ 0.
    rate_bps : numpy.ndarray
        (K, Q) achievable V2I rate of vehicle k on RB q (eq. 7), ≥ 0.
    standing_time_s : numpy.ndarray
        (K,) standing time T_k (eq. 5), ≥ 0, +inf for a parked vehicle.
    train_time_s : numpy.ndarray
        (K,) estimated training time, ≥ 0.
    model_bits : float
        s, size of the uploaded update, > 0.
    delta_s : float
        δ, time a head waits for its members' updates (paper: 2 s).
    aggregation_s : float
        T_agg, head aggregation time.
    resource_blocks : int or sequence of int, optional
        RBs available this round: None = every column of ``rate_bps``; an int
        n = the first n columns; a sequence = those column indices.
    rb_sharing : {"exclusive", "time-slotted"}
        ``"exclusive"``: each RB carries at most one head; the walk stops once
        every RB is taken.  ``"time-slotted"``: every RB keeps a free-from time;
        a head ready at t_train + δ + T_agg uploading on RB set S starts at
        max(ready, max free-from over S), lasts s / Σ_S rate and must end by its
        deadline; it takes the feasible S with the fewest RBs, then the earliest
        end (exact, see :func:`_best_rb_sets`), and those RBs become free at its
        end.  A later upload is never slotted into an earlier idle gap.
    round_deadline_s : float, optional
        Caps every vehicle's deadline (so a parking lot, T_k = inf, does not
        elect everyone under ``"time-slotted"``).  None = no cap.

    Returns
    -------
    Schedule
    """
    if rb_sharing not in RB_SHARING_RULES:
        raise ValueError(f"rb_sharing must be one of {RB_SHARING_RULES}, got {rb_sharing!r}")
    rate = _as_rate_matrix(rate_bps)
    n_vehicles = rate.shape[0]
    diversity_arr = _as_vector("diversity", diversity, n_vehicles)
    standing = _as_vector("standing_time_s", standing_time_s, n_vehicles, allow_inf=True)
    train = _as_vector("train_time_s", train_time_s, n_vehicles)
    _check_positive_scalar("model_bits", model_bits)
    deadline = _deadlines_s(standing, round_deadline_s)
    usable = _resource_block_indices(resource_blocks, rate.shape[1])

    budget = head_upload_budget_s(deadline, train, delta_s, aggregation_s)
    cost = rb_costs(rate[:, usable], min_upload_rate_bps(model_bits, budget))
    feasible = cost > 0
    candidates = np.flatnonzero(feasible)
    # Algorithm 1, RB allocation: visit vehicles by decreasing I_k / c_k
    ratio = diversity_arr[candidates] / cost[candidates]
    order = candidates[np.argsort(-ratio, kind="stable")]

    ready = train + delta_s + aggregation_s
    return _greedy_allocate(
        order, rate, usable, ready, deadline, cost, model_bits,
        reuse_rbs=(rb_sharing == "time-slotted"), rb_sharing=rb_sharing,
    )


def select_direct_uploaders(
    rate_bps: np.ndarray,
    standing_time_s: np.ndarray,
    train_time_s: np.ndarray,
    model_bits: float,
    resource_blocks: int | Sequence[int] | None = None,
    rng: np.random.Generator | int | None = None,
) -> Schedule:
    """Return the largest set of vehicles that can upload straight to the MEC server (vanilla FL).

    Same channel and deadlines as the cluster-heads but no δ and no T_agg: a
    vehicle is ready right after training and must satisfy t_train + t_up ≤ T_k.
    Each RB carries at most one upload.

    Why this maximises the count: vehicles are ranked by cost c_k ascending
    (ties broken at random with ``rng``, so low indices are not favoured).  If
    RB demands were fixed numbers (the paper's knapsack relaxation, where a
    vehicle needs c_k RBs whichever they are), taking the cheapest first is
    optimal by exchange: any feasible set of n vehicles uses at least the sum of
    the n smallest costs.  With per-RB rates it is not enough, because a greedy
    vehicle taking its best RB can take the only RB another vehicle could use.
    So, for up to 6 usable RBs (the paper uses 2–4), the allocation is exact:
    every set partition of the RBs is tried, blocks are matched to vehicles that
    can upload on them in time (augmenting paths, vehicles in rank order), and
    the partition with the most uploaders wins; ties go to the set of vehicles
    that is earliest in rank order, then to fewer RBs used.  Only the Q RBs
    many vehicles can matter, so each block keeps its first Q able vehicles.
    With more RBs the cheapest-first greedy of :func:`select_cluster_heads` is
    used (each vehicle takes its best free RBs).

    Parameters
    ----------
    rate_bps : numpy.ndarray
        (K, Q) achievable V2I rate of vehicle k on RB q (eq. 7), ≥ 0.
    standing_time_s : numpy.ndarray
        (K,) standing time T_k (eq. 5), ≥ 0, may be +inf.
    train_time_s : numpy.ndarray
        (K,) estimated training time, ≥ 0.
    model_bits : float
        s, size of the uploaded update, > 0.
    resource_blocks : int or sequence of int, optional
        As in :func:`select_cluster_heads`.
    rng : numpy.random.Generator or int, optional
        Tie-break between equal costs.  None = ties by lower index (deterministic);
        the round engine passes its seeded generator.

    Returns
    -------
    Schedule
        ``heads`` are the uploaders in rank order.
    """
    rate = _as_rate_matrix(rate_bps)
    n_vehicles = rate.shape[0]
    standing = _as_vector("standing_time_s", standing_time_s, n_vehicles, allow_inf=True)
    train = _as_vector("train_time_s", train_time_s, n_vehicles)
    _check_positive_scalar("model_bits", model_bits)
    usable = _resource_block_indices(resource_blocks, rate.shape[1])

    budget = head_upload_budget_s(standing, train, 0.0, 0.0)
    cost = rb_costs(rate[:, usable], min_upload_rate_bps(model_bits, budget))
    candidates = np.flatnonzero(cost > 0)
    if rng is not None:
        candidates = np.random.default_rng(rng).permutation(candidates)
    order = candidates[np.argsort(cost[candidates], kind="stable")]

    if usable.size > _EXACT_DIRECT_MAX_RBS:
        return _greedy_allocate(order, rate, usable, train, standing, cost, model_bits,
                                reuse_rbs=False, rb_sharing="exclusive")
    return _max_count_allocate(order, rate, usable, train, standing, cost, model_bits)


# --------------------------------------------------------------------------- #
# The greedy walk (both sharing rules)
# --------------------------------------------------------------------------- #


def _greedy_allocate(
    order: np.ndarray,
    rate: np.ndarray,
    usable: np.ndarray,
    ready_s: np.ndarray,
    deadline_s: np.ndarray,
    cost: np.ndarray,
    model_bits: float,
    *,
    reuse_rbs: bool,
    rb_sharing: str,
) -> Schedule:
    """Return the schedule of visiting ``order`` once, each candidate taking its best RB set.

    RB state is one free-from time per usable RB: an exclusive RB, once taken,
    is free from +inf.  A candidate found infeasible stays infeasible (free-from
    times only grow), so every candidate is evaluated once, in vectorised
    chunks; only elections cost Python work.
    """
    n_vehicles, n_columns = rate.shape
    free_from_s = np.zeros(usable.size)
    usable_rate = rate[:, usable]
    heads: list[int] = []
    starts: list[float] = []
    ends: list[float] = []
    rates: list[float] = []
    alpha = np.zeros((n_vehicles, n_columns), dtype=bool)

    position, chunk = 0, _FIRST_CHUNK
    while position < order.size and np.isfinite(free_from_s).any():
        block = order[position:position + chunk]
        n_rbs, _ = _best_rb_sets(usable_rate[block], ready_s[block], deadline_s[block],
                                 free_from_s, model_bits)
        hits = np.flatnonzero(n_rbs)
        if hits.size == 0:
            position += block.size
            chunk = min(2 * chunk, _MAX_CHUNK)
            continue
        vehicle = int(block[hits[0]])
        chosen, start_s, end_s = _chosen_rb_set(usable_rate[vehicle], ready_s[vehicle],
                                                deadline_s[vehicle], free_from_s, model_bits)
        free_from_s[chosen] = end_s if reuse_rbs else np.inf
        alpha[vehicle, usable[chosen]] = True
        heads.append(vehicle)
        starts.append(start_s)
        ends.append(end_s)
        rates.append(float(usable_rate[vehicle, chosen].sum()))
        position += int(hits[0]) + 1
        chunk = _FIRST_CHUNK

    return _make_schedule(heads, alpha, starts, ends, rates, deadline_s, cost, rb_sharing)


def _best_rb_sets(
    rate: np.ndarray,
    ready_s: np.ndarray,
    deadline_s: np.ndarray,
    free_from_s: np.ndarray,
    model_bits: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Return, per candidate, the fewest RBs of a feasible upload set and its earliest end.

    Exact without enumerating subsets: for any set S let t = max free-from over
    S; the |S| best-rate RBs among those free by t start no later and upload at
    least as fast.  So it suffices, for each distinct free-from time t and each
    size m, to try the m best RBs free by t.  Cost O(n · Q² log Q).

    Returns
    -------
    (n_rbs, end_s) : tuple of numpy.ndarray
        (n,) int64 with 0 = infeasible, and (n,) float64 end time (inf if infeasible).
    """
    n, n_rbs_total = rate.shape
    best_m = np.zeros(n, dtype=np.int64)
    best_end = np.full(n, np.inf)
    thresholds = np.unique(free_from_s[np.isfinite(free_from_s)])
    if n == 0 or thresholds.size == 0:
        return best_m, best_end
    ends = np.full((thresholds.size, n, n_rbs_total), np.inf)
    for j, threshold_s in enumerate(thresholds):
        available = free_from_s <= threshold_s
        ranked = -np.sort(-rate[:, available], axis=1)
        cumulative = np.cumsum(ranked, axis=1)
        start = np.maximum(ready_s, threshold_s)
        with np.errstate(divide="ignore"):
            # t_up = s / Σ_q r_k^q (eq. 7 summed over the RB set)
            end = start[:, None] + model_bits / cumulative
        end[~(cumulative > 0)] = np.inf
        ends[j, :, :available.sum()] = end
    ends[ends > deadline_s[None, :, None]] = np.inf
    earliest = ends.min(axis=0)  # (n, Q): earliest end for each set size
    ok = np.isfinite(earliest)
    has = ok.any(axis=1)
    first = ok.argmax(axis=1)
    best_m[has] = first[has] + 1
    best_end[has] = earliest[has, first[has]]
    return best_m, best_end


def _chosen_rb_set(
    rate: np.ndarray,
    ready_s: float,
    deadline_s: float,
    free_from_s: np.ndarray,
    model_bits: float,
) -> tuple[np.ndarray, float, float]:
    """Return (RB positions, start, end) of one candidate's best set, as ranked by :func:`_best_rb_sets`.

    Ties: earliest free-from threshold, then RBs by rate, then by lower index.
    """
    n_rbs, _ = _best_rb_sets(rate[None, :], np.array([ready_s]), np.array([deadline_s]),
                             free_from_s, model_bits)
    m = int(n_rbs[0])
    best: tuple[float, np.ndarray, float] | None = None
    for threshold_s in np.unique(free_from_s[np.isfinite(free_from_s)]):
        positions = np.flatnonzero(free_from_s <= threshold_s)
        if positions.size < m:
            continue
        chosen = positions[np.argsort(-rate[positions], kind="stable")[:m]]
        start_s = max(ready_s, float(threshold_s))
        # same arithmetic as _best_rb_sets: cumulative sum of the ranked rates
        end_s = start_s + model_bits / float(np.cumsum(rate[chosen])[-1])
        if end_s <= deadline_s and (best is None or end_s < best[0]):
            best = (end_s, chosen, start_s)
    if m == 0 or best is None:
        raise AssertionError("unreachable: called for a candidate without a feasible RB set")
    end_s, chosen, start_s = best
    return np.sort(chosen), start_s, end_s


# --------------------------------------------------------------------------- #
# Exact maximum-count allocation (vanilla baseline)
# --------------------------------------------------------------------------- #


def _max_count_allocate(
    order: np.ndarray,
    rate: np.ndarray,
    usable: np.ndarray,
    ready_s: np.ndarray,
    deadline_s: np.ndarray,
    cost: np.ndarray,
    model_bits: float,
) -> Schedule:
    """Return the exclusive allocation with the most uploaders (see :func:`select_direct_uploaders`)."""
    n_vehicles, n_columns = rate.shape
    n_usable = usable.size
    rank_of = np.full(n_vehicles, np.iinfo(np.int64).max, dtype=np.int64)
    rank_of[order] = np.arange(order.size)
    ranked_rate = rate[order][:, usable]

    # For each RB subset (bitmask over usable positions): the first n_usable able vehicles.
    able: dict[int, np.ndarray] = {}
    for mask in range(1, 1 << n_usable):
        members = [p for p in range(n_usable) if mask >> p & 1]
        summed = ranked_rate[:, members].sum(axis=1)
        with np.errstate(divide="ignore"):
            end = ready_s[order] + model_bits / summed
        fits = (summed > 0) & (end <= deadline_s[order])
        able[mask] = np.flatnonzero(fits)[:n_usable]  # ranks, ascending

    best_key: tuple | None = None
    best_pairs: list[tuple[int, int]] = []
    for blocks in _set_partitions(list(range(n_usable))):
        masks = [sum(1 << p for p in block) for block in blocks]
        pairs = _rank_order_matching(masks, able)
        ranks = sorted(rank for rank, _ in pairs)
        used = sum(bin(mask).count("1") for _, mask in pairs)
        key = (-len(pairs), ranks, used)
        if best_key is None or key < best_key:
            best_key, best_pairs = key, pairs

    alpha = np.zeros((n_vehicles, n_columns), dtype=bool)
    heads, starts, ends, rates = [], [], [], []
    for rank, mask in sorted(best_pairs):
        vehicle = int(order[rank])
        positions = np.array([p for p in range(n_usable) if mask >> p & 1])
        alpha[vehicle, usable[positions]] = True
        summed = float(rate[vehicle, usable[positions]].sum())
        heads.append(vehicle)
        starts.append(float(ready_s[vehicle]))
        ends.append(float(ready_s[vehicle]) + model_bits / summed)
        rates.append(summed)
    return _make_schedule(heads, alpha, starts, ends, rates, deadline_s, cost, "exclusive")


def _set_partitions(items: list[int]) -> Iterator[list[list[int]]]:
    """Yield every partition of ``items`` into non-empty blocks."""
    if not items:
        yield []
        return
    first, rest = items[0], items[1:]
    for partition in _set_partitions(rest):
        yield [[first]] + partition
        for i in range(len(partition)):
            yield partition[:i] + [[first] + partition[i]] + partition[i + 1:]


def _rank_order_matching(masks: list[int], able: dict[int, np.ndarray]) -> list[tuple[int, int]]:
    """Return (vehicle rank, block mask) pairs of a maximum matching built in rank order.

    Vehicles are offered in rank order and kept whenever an augmenting path
    exists (the greedy on a transversal matroid), so among maximum matchings the
    set of vehicles is the lexicographically earliest.
    """
    blocks_of: dict[int, list[int]] = {}
    for b, mask in enumerate(masks):
        for rank in able[mask].tolist():
            blocks_of.setdefault(rank, []).append(b)
    candidates = sorted(blocks_of)
    holder: dict[int, int] = {}  # block index -> vehicle rank

    def augment(rank: int, seen: set[int]) -> bool:
        for b in blocks_of[rank]:
            if b in seen:
                continue
            seen.add(b)
            if b not in holder or augment(holder[b], seen):
                holder[b] = rank
                return True
        return False

    for rank in candidates:
        if len(holder) == len(masks):
            break
        augment(rank, set())
    return [(rank, masks[b]) for b, rank in holder.items()]


# --------------------------------------------------------------------------- #
# Helpers
# --------------------------------------------------------------------------- #


def _make_schedule(heads, alpha, starts, ends, rates, deadline_s, cost, rb_sharing) -> Schedule:
    """Return a read-only :class:`Schedule` from the walk's lists."""
    return Schedule(
        heads=np.asarray(heads, dtype=np.int64),
        alpha=alpha,
        upload_start_s=np.asarray(starts, dtype=np.float64),
        upload_end_s=np.asarray(ends, dtype=np.float64),
        upload_rate_bps=np.asarray(rates, dtype=np.float64),
        deadline_s=np.array(deadline_s, dtype=np.float64),
        cost_rbs=np.array(cost, dtype=np.int64),
        feasible=np.array(cost, dtype=np.int64) > 0,
        rb_sharing=rb_sharing,
    )


def _deadlines_s(standing_s: np.ndarray, round_deadline_s: float | None) -> np.ndarray:
    """Return each vehicle's upload deadline: T_k, capped by the round deadline if any."""
    if round_deadline_s is None:
        return standing_s
    if np.isnan(round_deadline_s) or round_deadline_s < 0:
        raise ValueError(f"round_deadline_s must be ≥ 0, got {round_deadline_s!r}")
    return np.minimum(standing_s, float(round_deadline_s))


def _resource_block_indices(resource_blocks: int | Sequence[int] | None, n_columns: int) -> np.ndarray:
    """Return the sorted column indices of the RBs available this round."""
    if resource_blocks is None:
        return np.arange(n_columns)
    if isinstance(resource_blocks, (int, np.integer)):
        if not 0 <= resource_blocks <= n_columns:
            raise ValueError(
                f"resource_blocks={resource_blocks!r} must be between 0 and the {n_columns} "
                "columns of rate_bps"
            )
        return np.arange(int(resource_blocks))
    indices = np.asarray(resource_blocks)
    if indices.ndim != 1 or (indices.size and not np.issubdtype(indices.dtype, np.integer)):
        raise ValueError(f"resource_blocks must be an int or a sequence of ints, got {resource_blocks!r}")
    if indices.size and (indices.min() < 0 or indices.max() >= n_columns):
        raise ValueError(f"resource_blocks {indices.tolist()} out of range 0..{n_columns - 1}")
    if np.unique(indices).size != indices.size:
        raise ValueError(f"resource_blocks {indices.tolist()} contains duplicates")
    return np.sort(indices.astype(np.int64))


def _as_rate_matrix(rate_bps: np.ndarray) -> np.ndarray:
    """Return ``rate_bps`` as a (K, Q) float64 array, checked ≥ 0 and finite."""
    rate = np.asarray(rate_bps, dtype=np.float64)
    if rate.ndim != 2:
        raise ValueError(f"rate_bps must be a (vehicles, RBs) array, got shape {rate.shape}")
    _check_array_values("rate_bps", rate)
    return rate


def _as_vector(name: str, values, length: int, *, allow_inf: bool = False) -> np.ndarray:
    """Return ``values`` as a (length,) float64 array, checked ≥ 0 and not NaN."""
    array = np.asarray(values, dtype=np.float64)
    if array.shape != (length,):
        raise ValueError(f"{name} has shape {array.shape}, expected ({length},) to match rate_bps")
    _check_array_values(name, array, allow_inf=allow_inf)
    return array


def _check_array_values(name: str, array: np.ndarray, *, allow_inf: bool = False) -> None:
    """Raise ValueError if ``array`` holds NaN, negative or (unless allowed) infinite values."""
    if array.size == 0:
        return
    if np.isnan(array).any():
        raise ValueError(f"{name} contains NaN")
    if not allow_inf and np.isinf(array).any():
        raise ValueError(f"{name} contains an infinite value")
    if (array < 0).any():
        raise ValueError(f"{name} must be ≥ 0, got {array.min()!r}")


def _check_non_negative_scalar(name: str, value: float) -> None:
    """Raise ValueError unless ``value`` is a finite number ≥ 0."""
    if not (np.isfinite(value) and value >= 0):
        raise ValueError(f"{name} must be a finite number ≥ 0, got {value!r}")


def _check_positive_scalar(name: str, value: float) -> None:
    """Raise ValueError unless ``value`` is a finite number > 0."""
    if not (np.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
