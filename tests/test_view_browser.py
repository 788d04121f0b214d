"""The live view in a real browser: `cvfl launch --dashboard` watched in Debian's headless chromium.

A real `cvfl launch` (a cvfl-server and vehicle processes over mutual TLS, 6 vehicles, 3 rounds, Step 5 at
round 2) serves its view from the launcher; the page is opened as soon as its address is printed, before the
first round, and read from the DOM while the run goes on. What it shows must be what the run wrote: for every
round it showed, as many vehicle marks, cluster-heads and member → head links as that round's record of
`rounds.jsonl` has vehicles with a position, heads and members; it must have moved on to later rounds by
itself; and it must end on the final accuracy of `summary.json`.
"""

from __future__ import annotations

import importlib.util
import json
import re
import subprocess
import threading
import time
from pathlib import Path

import pytest

from cvfl.launch import program_command, stop_all
from tests.conftest import BLOBS_ENV, SERVER_TIMEOUT_S, blobs_args

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("view_screenshot", ROOT / "scripts" / "view_screenshot.py")
assert _spec is not None and _spec.loader is not None
view_screenshot = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(view_screenshot)

ROUNDS = 3
URL = re.compile(r"live view of .*: (http://127\.0\.0\.1:\d+/)$")

pytestmark = pytest.mark.slow


def expected(record: dict) -> tuple[int, int, int]:
    """Return (vehicles with a position, cluster-heads, member → head links) of a round's record."""
    placed = sum(x is not None and y is not None for x, y in zip(record["x_m"], record["y_m"]))
    heads = record["role"].count("head")
    links = sum(role == "member" and head >= 0 for role, head in zip(record["role"], record["head"]))
    return placed, heads, links


def shown(driver) -> tuple[int, int, int, int, bool]:
    """Return what the page shows: (round, vehicle marks, heads, member links, the clustering badge shown)."""
    return driver.execute_script(
        "const n = (s) => document.querySelectorAll(s).length;"
        "return [Number(document.getElementById('road').dataset.round), n('#road .vehicle'), n('#road .vehicle.head'),"
        " n('#road .member-link'), !document.getElementById('step').hidden];"
    )


@pytest.fixture
def launched(tmp_path):
    """Start `cvfl launch --dashboard 127.0.0.1:0`; yield (process, the page's URL, the run directory)."""
    out = tmp_path / "run"
    command = [
        *program_command("cvfl.cli.main"),
        "launch",
        "--vehicles",
        "6",
        "--rounds",
        str(ROUNDS),
        *blobs_args("training.local_epochs=1", "clustering.enabled=on", "clustering.round=2"),
        "--time-scale",
        "1",  # the emulated round lengths (about 3 s) in real time: the page sees the rounds come
        "--out",
        str(out),
        "--dashboard",
        "127.0.0.1:0",
        "--quiet",
    ]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=BLOBS_ENV)
    watchdog = threading.Timer(SERVER_TIMEOUT_S, process.kill)
    watchdog.start()
    errors: list[str] = []
    found = threading.Event()
    url: list[str] = []

    def read_stderr() -> None:
        assert process.stderr is not None
        for line in process.stderr:
            errors.append(line)
            if (match := URL.search(line.strip())) and not url:
                url.append(match.group(1))
                found.set()
        found.set()

    threading.Thread(target=read_stderr, daemon=True).start()
    try:
        assert found.wait(60) and url, f"no URL printed: {''.join(errors)}"
        yield process, url[0], out, errors
    finally:
        watchdog.cancel()
        stop_all([process])


def test_the_page_follows_a_launched_run_and_shows_what_it_wrote(launched):
    process, url, out, errors = launched
    driver = view_screenshot.open_chromium()
    try:
        driver.get(url)
        seen: list[tuple[int, int, int, int, bool]] = []
        deadline = time.monotonic() + SERVER_TIMEOUT_S
        while True:  # nobody touches the page: it must move by itself
            now = shown(driver)
            if now[0] and (not seen or seen[-1] != now):
                seen.append(now)
            final = driver.find_element("id", "final-accuracy").get_attribute("data-value")
            if final and now[0] == ROUNDS:
                break
            assert process.poll() in (None, 0), "".join(errors)
            assert time.monotonic() < deadline, f"the page stayed at {seen}"
            time.sleep(0.15)
        assert process.wait(SERVER_TIMEOUT_S) == 0, "".join(errors)

        records = {r["round"]: r for r in map(json.loads, (out / "rounds.jsonl").read_text().splitlines())}
        summary = json.loads((out / "summary.json").read_text())
        assert sorted(records) == list(range(1, ROUNDS + 1))
        rounds_seen = [s[0] for s in seen]
        assert rounds_seen == sorted(rounds_seen) and len(set(rounds_seen)) >= 2, rounds_seen  # advanced by itself
        for number, *counts, badge in seen:
            assert tuple(counts) == expected(records[number]), (number, counts, records[number]["role"])
            assert badge == records[number]["clustering_round"]
        assert float(final) == summary["final_test_accuracy"]
        assert driver.find_element("id", "final-accuracy").text == f"{100 * summary['final_test_accuracy']:.2f} %"
        assert any(r["clustering_round"] for r in records.values())  # Step 5 ran: round 2
        assert sum(expected(r)[1] for r in records.values()) > 0  # and some round had heads to count

        # stepping back stops following; each round shown is still its record; "live" comes back to the end
        driver.find_element("id", "prev").click()
        back = shown(driver)
        assert back[0] == ROUNDS - 1 and tuple(back[1:4]) == expected(records[ROUNDS - 1])
        assert "on" not in (driver.find_element("id", "live").get_attribute("class") or "")
        driver.find_element("id", "live").click()
        assert shown(driver)[0] == ROUNDS
        # no script error, no 404: only the scene's 503s while the run had no config.toml yet (the page retries)
        errors = [e["message"] for e in driver.get_log("browser") if e["level"] == "SEVERE"]
        assert [m for m in errors if not ("/api/scene" in m and "status of 503" in m)] == []
    finally:
        driver.quit()
