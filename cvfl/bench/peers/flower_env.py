"""Flower's virtualenv for ``cvfl bench peers``: where it is, and whether it is built from today's lock.

Flower cannot share cvfl's environment (flwr 1.42.0 needs protobuf < 7, cvfl's generated code
protobuf ≥ 7.35), so ``scripts/peers-env.sh`` builds one from ``requirements/peers-lock.txt`` under
cvfl's cache directory, and writes the lock's sha256 into it last: a venv without that file, or with
another lock's, is not built.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

from cvfl.core.paths import default_cache_dir

REPOSITORY = Path(__file__).resolve().parents[3]
LOCK = REPOSITORY / "requirements" / "peers-lock.txt"
SETUP = "scripts/peers-env.sh"
MARKER = "cvfl-peers-lock.sha256"


def flower_venv() -> Path:
    """Return where Flower's virtualenv is (built or not): cvfl's cache directory / ``peers-venv``."""
    return default_cache_dir() / "peers-venv"


def flower_python(venv: Path | None = None) -> tuple[Path | None, str]:
    """Return (the venv's python, "") when the venv is built from the current lock, else (None, why not)."""
    venv = venv or flower_venv()
    python, marker = venv / "bin" / "python", venv / MARKER
    if not python.is_file() or not marker.is_file():
        return None, f"Flower's environment is not built: run {SETUP} (about 2.5 minutes, 1.4 GB in {venv})"
    if LOCK.is_file() and marker.read_text().strip() != hashlib.sha256(LOCK.read_bytes()).hexdigest():
        return None, f"Flower's environment in {venv} is of another requirements/peers-lock.txt: run {SETUP} again"
    return python, ""
