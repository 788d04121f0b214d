"""Per-round checkpoints of the MEC server: everything needed to continue a run bit for bit.

One file, ``checkpoint.npz`` in the run's output directory, replaced atomically
after every round (temp file, fsync, rename, fsync of the directory), so a crash
leaves the previous round's checkpoint whole. It holds the round index, the
engine's state (the algorithm's state dataclass, the vehicles' ages, the
emulated durations that drive continuous mobility) and the global RNG states
of python, numpy and torch. Arrays go into the npz as arrays; everything else
into a JSON manifest stored beside them: no pickle, so loading a checkpoint
never runs code (docs/decisions.md, "checkpoints").
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import random
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cvfl.common.errors import CvflError

FORMAT = 1
CHECKPOINT = "checkpoint.npz"


@dataclasses.dataclass(frozen=True)
class Checkpoint:
    """A run's state after round ``round_index``."""

    round_index: int
    algorithm_state: dict[str, Any]  # field name -> value (arrays, tuples, numbers)
    age_rounds: np.ndarray
    elapsed_history: tuple[float, ...]  # emulated length of each finished round
    rng_states: dict[str, Any]


def capture_rng_states() -> dict[str, Any]:
    """Return the global generators' states (python, numpy, torch)."""
    kind, keys, pos, has_gauss, gauss = np.random.get_state()
    return {
        "python": random.getstate(),
        "numpy": (kind, np.asarray(keys), int(pos), int(has_gauss), float(gauss)),
        "torch": torch.get_rng_state().numpy(),
    }


def restore_rng_states(states: dict[str, Any]) -> None:
    """Set the global generators to ``states`` (from :func:`capture_rng_states`)."""
    version, internal, gauss = states["python"]
    random.setstate((version, tuple(internal), gauss))
    kind, keys, pos, has_gauss, gauss = states["numpy"]
    np.random.set_state((kind, np.asarray(keys, dtype=np.uint32), int(pos), int(has_gauss), float(gauss)))
    torch.set_rng_state(torch.from_numpy(np.asarray(states["torch"], dtype=np.uint8)))


def save_checkpoint(directory: Path, checkpoint: Checkpoint) -> Path:
    """Write ``checkpoint`` atomically to ``directory``; return its path."""
    arrays: dict[str, np.ndarray] = {}
    manifest = {
        "format": FORMAT,
        "round": checkpoint.round_index,
        "algorithm_state": _encode(checkpoint.algorithm_state, arrays),
        "age_rounds": _encode(checkpoint.age_rounds, arrays),
        "elapsed_history": _encode(checkpoint.elapsed_history, arrays),
        "rng_states": _encode(checkpoint.rng_states, arrays),
    }
    arrays["manifest"] = np.frombuffer(json.dumps(manifest).encode(), dtype=np.uint8)
    target = Path(directory) / CHECKPOINT
    handle, temporary = tempfile.mkstemp(prefix=".checkpoint-", suffix=".npz", dir=directory)
    try:
        os.fchmod(handle, 0o644)
        with os.fdopen(handle, "wb") as file:
            np.savez(file, **arrays)
            file.flush()
            os.fsync(file.fileno())
        os.replace(temporary, target)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise
    _fsync_directory(directory)
    return target


def load_checkpoint(directory: Path) -> Checkpoint | None:
    """Return the checkpoint in ``directory``, None if there is none; raise CvflError if it is unreadable."""
    path = Path(directory) / CHECKPOINT
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
        manifest = json.loads(arrays.pop("manifest").tobytes().decode())
        if manifest.get("format") != FORMAT:
            raise ValueError(f"checkpoint format {manifest.get('format')!r}, this cvfl reads {FORMAT}")
        return Checkpoint(
            round_index=int(manifest["round"]),
            algorithm_state=_decode(manifest["algorithm_state"], arrays),
            age_rounds=_decode(manifest["age_rounds"], arrays),
            elapsed_history=tuple(_decode(manifest["elapsed_history"], arrays)),
            rng_states=_decode(manifest["rng_states"], arrays),
        )
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise CvflError(f"cannot read the checkpoint {path}: {exc}") from None


def state_fields(state: Any) -> dict[str, Any]:
    """Return a frozen state dataclass's fields, checked to be storable (arrays, numbers, strings, containers)."""
    fields = {f.name: getattr(state, f.name) for f in dataclasses.fields(state)}
    _encode(fields, {})  # raises on what a checkpoint cannot hold
    return fields


def _encode(value: Any, arrays: dict[str, np.ndarray]) -> Any:
    if isinstance(value, np.ndarray):
        key = f"a{len(arrays)}"
        arrays[key] = value
        return {"ndarray": key}
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else {"float": repr(float(value))}
    if value is None or isinstance(value, str):
        return value
    if isinstance(value, (tuple, list)):
        return {"tuple" if isinstance(value, tuple) else "list": [_encode(v, arrays) for v in value]}
    if isinstance(value, dict) and all(isinstance(k, str) for k in value):
        return {"dict": {k: _encode(v, arrays) for k, v in value.items()}}
    raise CvflError(f"a checkpoint cannot hold a {type(value).__name__}: algorithm state fields must be arrays, "
                    f"numbers, strings, or tuples / lists / dicts of them")


def _decode(value: Any, arrays: dict[str, np.ndarray]) -> Any:
    if not isinstance(value, dict):
        return value
    (kind, payload), = value.items()
    if kind == "ndarray":
        return arrays[payload]
    if kind == "float":
        return float(payload)
    if kind == "tuple":
        return tuple(_decode(v, arrays) for v in payload)
    if kind == "list":
        return [_decode(v, arrays) for v in payload]
    if kind == "dict":
        return {k: _decode(v, arrays) for k, v in payload.items()}
    raise ValueError(f"unknown entry {kind!r}")


def _fsync_directory(directory: Path) -> None:
    descriptor = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(descriptor)
    finally:
        os.close(descriptor)
