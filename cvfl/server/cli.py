"""`cvfl-server`: the networked server process (see the networked-transport issue)."""

import sys


def main() -> None:
    print("cvfl-server: not yet — the networked transport is not built yet; use `cvfl simulate`", file=sys.stderr)
    sys.exit(2)
