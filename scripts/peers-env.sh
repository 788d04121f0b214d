#!/usr/bin/env bash
# Build the virtualenv of `cvfl bench peers`' Flower rows from requirements/peers-lock.txt.
# Flower cannot share cvfl's environment (its protobuf < 7 against cvfl's ≥ 7.35), so its rows
# run in this one: torch 2.13.0 first (the CPU wheel, as scripts/install.sh does), then Flower
# through the lock. Where: $1, else cvfl's cache directory (cvfl/core/paths.py) /peers-venv.
# The last step writes the lock's sha256 into the venv; cvfl takes the venv as built only then.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}
CACHE=${CVFL_DATA_DIR:-${XDG_CACHE_HOME:-$HOME/.cache}/cvfl}
VENV=${1:-$CACHE/peers-venv}
rm -rf "$VENV"
"$PYTHON" -m venv "$VENV"
"$VENV/bin/python" -m pip install -q --disable-pip-version-check -r requirements/torch.txt
"$VENV/bin/python" -m pip install -q --disable-pip-version-check -c requirements/peers-lock.txt -r requirements/peers.in
sha256sum requirements/peers-lock.txt | cut -d' ' -f1 > "$VENV/cvfl-peers-lock.sha256"
echo "Flower's environment: $VENV ($("$VENV/bin/flwr" --version 2>/dev/null | head -1))"
