"""The emulated clock of one round: when each upload arrives and by when it must.

Times are seconds from the start of the round. Deadlines are checked on this
clock, never on wall-clock races, so a run is reproducible from its seed. The
receiver of an update (cluster-head or MEC) applies :func:`on_time`.
"""

from __future__ import annotations

import numpy as np

# Arrival and deadline come from different float paths; a nanosecond is "on time".
_TOLERANCE_S = 1e-9


def on_time(arrival_s: float, deadline_s: float) -> bool:
    """Return whether an update arriving at ``arrival_s`` meets ``deadline_s``."""
    return bool(arrival_s <= deadline_s + _TOLERANCE_S)


def capped_deadline_s(standing_time_s: np.ndarray, round_deadline_s: float | None) -> np.ndarray:
    """Return each vehicle's V2I deadline: its standing time T_k, capped by the round deadline if any."""
    standing = np.asarray(standing_time_s, dtype=np.float64)
    if round_deadline_s is None:
        return standing
    if np.isnan(round_deadline_s) or round_deadline_s < 0:
        raise ValueError(f"round_deadline_s must be ≥ 0, got {round_deadline_s!r}")
    return np.minimum(standing, float(round_deadline_s))


def transfer_s(model_bits: float, rate_bps: float | np.ndarray) -> float | np.ndarray:
    """Return the time to send ``model_bits`` at ``rate_bps`` (inf for a zero rate)."""
    rate = np.asarray(rate_bps, dtype=np.float64)
    with np.errstate(divide="ignore"):
        result = np.where(rate > 0, model_bits / np.where(rate > 0, rate, 1.0), np.inf)
    return float(result) if result.ndim == 0 else result


def actual_training_s(estimate_s: np.ndarray, jitter: float, generator: np.random.Generator) -> np.ndarray:
    """Return the training times that really happen: the estimate × U(1, 1 + jitter).

    Scheduling and matching only ever see the estimate (the vehicle's feedback);
    a slower-than-estimated vehicle can therefore miss a deadline it was planned to meet.
    """
    factor = generator.uniform(1.0, 1.0 + jitter, size=len(estimate_s)) if jitter > 0 else 1.0
    return np.asarray(estimate_s, dtype=np.float64) * factor


def slotted_direct_uploads(
    ready_s: np.ndarray, rate_bps: np.ndarray, deadline_s: np.ndarray, model_bits: float
) -> tuple[np.ndarray, np.ndarray]:
    """Return (arrival_s, resource block) of direct uploads sharing the RBs one at a time.

    Used for the raw updates of Step 5, where more vehicles upload than there
    are RBs: in order of readiness, each vehicle takes the RB on which its upload
    would finish first, after the previous upload on it. An upload that cannot
    finish by its deadline is still attempted (arrival past the deadline, so the
    MEC refuses it) but does not hold the RB.
    """
    n, num_rbs = rate_bps.shape
    free_from_s = np.zeros(num_rbs)
    arrival = np.full(n, np.inf)
    block = np.full(n, -1, dtype=np.int64)
    for k in np.argsort(ready_s, kind="stable"):
        finish = np.maximum(free_from_s, ready_s[k]) + transfer_s(model_bits, rate_bps[k])
        q = int(np.argmin(finish))
        arrival[k], block[k] = finish[q], q
        if on_time(finish[q], deadline_s[k]):
            free_from_s[q] = finish[q]
    return arrival, block
