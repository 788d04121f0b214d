#!/usr/bin/env bash
# Install cvfl and what it needs on a fresh machine (Debian, Python ≥ 3.10).
# torch 2.13.0 first: its CPU wheel lies on the reference machine's disk, and a
# range that admits a newer torch would pull a multi-gigabyte CUDA build.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}

if [ ! -d /usr/share/datasets/fashion-mnist ] && command -v apt-get >/dev/null; then
  echo "installing Debian package dataset-fashion-mnist"
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  $SUDO apt-get install -y -qq dataset-fashion-mnist >/dev/null 2>&1 \
    || { $SUDO apt-get update -qq && $SUDO apt-get install -y -qq dataset-fashion-mnist; }
fi
# the live view's browser test (tests/test_view_browser.py) drives Debian's headless chromium
if ! command -v chromedriver >/dev/null && command -v apt-get >/dev/null; then
  echo "installing Debian packages chromium and chromium-driver"
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  $SUDO apt-get install -y -qq chromium chromium-driver >/dev/null 2>&1 \
    || { $SUDO apt-get update -qq && $SUDO apt-get install -y -qq chromium chromium-driver; }
fi
# Every package through the lock (requirements/lock.txt, refreshed by scripts/lock.sh):
# the same versions on every machine, whatever the registries hold today.
"$PYTHON" -m pip install -q --disable-pip-version-check -r requirements/torch.txt
"$PYTHON" -m pip install -q --disable-pip-version-check -c requirements/lock.txt -e ".[test,sumo,ray,view,tracking]"
