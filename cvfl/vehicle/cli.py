"""`cvfl-vehicle`: the networked vehicle process (see the networked-transport issue)."""

import sys


def main() -> None:
    print("cvfl-vehicle: not yet — the networked transport is not built yet; use `cvfl simulate`", file=sys.stderr)
    sys.exit(2)
