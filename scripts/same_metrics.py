#!/usr/bin/env python3
"""Check that two sets of runs have identical metrics in every field but the wall-clock timings.

    python scripts/same_metrics.py runs/before runs/after

Every ``metrics.jsonl`` under the first directory is compared with the file at the
same relative path under the second (e.g. two ``scripts/compare.py --out`` trees
made before and after a refactor). Exits 1 and names the first difference of each
run that differs.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

TIMING_FIELDS = ("schedule_seconds", "matching_seconds", "wall_seconds")


def _equal(a, b) -> bool:
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return a == b


def first_difference(before: Path, after: Path) -> str | None:
    """Return where two metrics files first differ in a non-timing field, or None."""
    rows = [[json.loads(line) for line in path.read_text().splitlines()] for path in (before, after)]
    if len(rows[0]) != len(rows[1]):
        return f"{len(rows[0])} rounds against {len(rows[1])}"
    for a, b in zip(*rows):
        for key in sorted((set(a) | set(b)) - set(TIMING_FIELDS)):
            if not _equal(a.get(key), b.get(key)):
                return f"round {a.get('round')}: {key} {a.get(key)!r} against {b.get(key)!r}"
    return None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("before", type=Path)
    parser.add_argument("after", type=Path)
    args = parser.parse_args()
    files = sorted(args.before.rglob("metrics.jsonl"))
    if not files:
        sys.exit(f"no metrics.jsonl under {args.before}")
    differing = 0
    for path in files:
        relative = path.relative_to(args.before)
        other = args.after / relative
        problem = "missing" if not other.is_file() else first_difference(path, other)
        print(f"{relative.parent}: {problem or 'identical'}")
        differing += problem is not None
    sys.exit(1 if differing else 0)


if __name__ == "__main__":
    main()
