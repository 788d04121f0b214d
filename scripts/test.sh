#!/usr/bin/env bash
# `make test`: the whole suite in two lanes at once, failing when either fails.
#
#   the tests marked `waits` (their time is a clock's: a keepalive, a reconnect window, rounds
#   of emulated seconds; they hardly compute) in one pytest process, its report in
#   runs/test-waits.log (and runs/test-waits.xml), printed after the other lane's;
#   every other test on TEST_JOBS pytest-xdist workers (--dist loadgroup), reported as usual.
#
# The waiting lane costs the other little CPU, and takes its minutes of waiting off the
# workers (decisions: docs/testing.md). Arguments go to the second lane's pytest.
set -uo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}
TEST_JOBS=${TEST_JOBS:-2}
mkdir -p runs
# the later --junitxml wins over one in PYTEST_ADDOPTS: the lanes do not write the same file
"$PYTHON" -m pytest -m waits -rs --junitxml=runs/test-waits.xml >runs/test-waits.log 2>&1 &
waits=$!
trap 'kill "$waits" 2>/dev/null' INT TERM
"$PYTHON" -m pytest -n "$TEST_JOBS" --dist loadgroup -m "not waits" "$@"
others=$?
wait "$waits"
waited=$?
echo "--- the tests marked waits, beside the others (runs/test-waits.log):"
cat runs/test-waits.log
[ "$others" -eq 0 ] && [ "$waited" -eq 0 ]
