#!/usr/bin/env bash
# Refresh requirements/lock.txt: every package cvfl and its extras need, pinned, for
# every platform and Python that pyproject.toml admits (uv's universal resolution).
# torch stays at 2.13.0, the CPU wheel on the reference machine (requirements/torch.txt).
#
# A refresh is a deliberate commit: run this, then `make test` on a fresh virtualenv,
# then commit the lock with the suite's result in the message.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}
UV=${UV:-}
if [ -z "$UV" ]; then
  if command -v uv >/dev/null; then UV=uv
  else
    # uv in a throw-away virtualenv of its own: the lock's tool is not cvfl's dependency
    "$PYTHON" -m venv /tmp/cvfl-lock-tools
    /tmp/cvfl-lock-tools/bin/pip install -q --disable-pip-version-check uv
    UV=/tmp/cvfl-lock-tools/bin/uv
  fi
fi
"$UV" pip compile pyproject.toml --all-extras --universal --quiet \
  --constraint requirements/torch.txt \
  --custom-compile-command "scripts/lock.sh" \
  --output-file requirements/lock.txt
echo "requirements/lock.txt: $(grep -c '==' requirements/lock.txt) pins"
