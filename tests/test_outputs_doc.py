"""docs/outputs.md names every field a run writes to metrics.jsonl, rounds.jsonl and summary.json, and no other."""

import json
import re
from pathlib import Path

from cvfl.simulation import run_simulation
from tests.conftest import blobs_config

DOC = Path(__file__).resolve().parents[1] / "docs" / "outputs.md"


def _documented(heading: str) -> set[str]:
    section = DOC.read_text().split(f"## `{heading}`", 1)[1].split("\n## ", 1)[0]
    return set(re.findall(r"^\| `([a-z0-9_]+)` \|", section, flags=re.MULTILINE))


def test_every_output_field_is_documented_and_every_documented_field_exists(tmp_path):
    history, summary = run_simulation(blobs_config(rounds=2, seed=1), tmp_path)
    assert _documented("metrics.jsonl") == set(history[0])
    assert _documented("summary.json") == set(summary)
    record = json.loads((tmp_path / "rounds.jsonl").read_text().splitlines()[0])
    assert _documented("rounds.jsonl") == set(record)
