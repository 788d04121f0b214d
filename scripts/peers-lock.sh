#!/usr/bin/env bash
# Refresh requirements/peers-lock.txt: Flower and what `cvfl bench peers`' Flower rows need, pinned.
# Flower cannot share cvfl's environment (flwr 1.42.0 wants protobuf < 7, cvfl's generated code
# protobuf ≥ 7.35), so it gets a virtualenv of its own (scripts/peers-env.sh, docs/performance.md).
# torch stays at 2.13.0, the CPU wheel on the reference machine (requirements/torch.txt).
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}
UV=${UV:-}
if [ -z "$UV" ]; then
  if command -v uv >/dev/null; then UV=uv
  else
    "$PYTHON" -m venv /tmp/cvfl-lock-tools
    /tmp/cvfl-lock-tools/bin/pip install -q --disable-pip-version-check uv
    UV=/tmp/cvfl-lock-tools/bin/uv
  fi
fi
"$UV" pip compile requirements/peers.in --universal --quiet \
  --constraint requirements/torch.txt \
  --custom-compile-command "scripts/peers-lock.sh" \
  --output-file requirements/peers-lock.txt
echo "requirements/peers-lock.txt: $(grep -c '==' requirements/peers-lock.txt) pins"
