#!/usr/bin/env python3
"""Draw docs/figures/view.png: the live view of a concept-shift run at its clustering round, in headless Chromium.

    python scripts/view_screenshot.py                 # runs the run below first if RUN holds none
    python scripts/view_screenshot.py --run runs/view-demo --round 3 --out docs/figures/view.png

The run is ``cvfl simulate --shift --rounds 5 --vehicles 12 --set clustering.round=3`` (Fashion-MNIST, seed 0):
Step 5 at round 3 splits the model into two versions. The page is served by ``cvfl view``'s code
(:class:`cvfl.view.serve.Dashboard`) on 127.0.0.1 and opened in Debian's chromium through Selenium and
chromium-driver (no browser is downloaded); ``open_chromium`` is also what tests/test_view_browser.py uses.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CHROMIUM = "/usr/bin/chromium"
CHROMEDRIVER = "/usr/bin/chromedriver"
RUN = ["--shift", "--rounds", "5", "--vehicles", "12", "--set", "clustering.round=3", "--seed", "0"]


def open_chromium(width: int = 1500, height: int = 900):
    """Return a Selenium driver of Debian's headless chromium (``--headless=new --no-sandbox --disable-gpu``)."""
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for argument in ("--headless=new", "--no-sandbox", "--disable-gpu", f"--window-size={width},{height}"):
        options.add_argument(argument)
    return webdriver.Chrome(service=Service(CHROMEDRIVER), options=options)


def wait_for(condition, timeout_s: float = 30.0, what: str = "the page"):
    """Return ``condition()`` once it is truthy; TimeoutError naming ``what`` after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while not (value := condition()):
        if time.monotonic() > deadline:
            raise TimeoutError(f"{what} did not come within {timeout_s:g} s")
        time.sleep(0.1)
    return value


def screenshot(run: Path, round_number: int, out: Path) -> Path:
    """Save the page of ``run`` showing round ``round_number`` to ``out``; return ``out``."""
    from cvfl.view.serve import Dashboard

    with Dashboard(run, "127.0.0.1:0") as dashboard:
        driver = open_chromium()
        try:
            driver.get(dashboard.url)
            shown = lambda: int(driver.find_element("id", "road").get_attribute("data-round") or 0)  # noqa: E731
            wait_for(lambda: driver.find_element("id", "final-accuracy").get_attribute("data-value"), what="summary")
            driver.find_element("id", "first").click()
            while shown() < round_number:
                driver.find_element("id", "next").click()
            wait_for(lambda: shown() == round_number, what=f"round {round_number}")
            out.parent.mkdir(parents=True, exist_ok=True)
            driver.save_screenshot(str(out))
        finally:
            driver.quit()
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", type=Path, default=ROOT / "runs" / "view-demo", help="the run directory")
    parser.add_argument("--round", type=int, default=3, help="the round to show (the clustering round)")
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "figures" / "view.png")
    args = parser.parse_args()
    if not (args.run / "summary.json").is_file():
        command = [sys.executable, "-m", "cvfl.cli.main", "simulate", *RUN, "--out", str(args.run), "--force", "-q"]
        subprocess.run(command, check=True, cwd=ROOT)
    print(f"wrote {screenshot(args.run, args.round, args.out)}")


if __name__ == "__main__":
    main()
