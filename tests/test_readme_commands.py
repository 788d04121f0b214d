"""The commands of the README and of the pages it sends a new user to, as they run them: in order, in one
working directory.

Every line of the ``sh`` blocks of :data:`PAGES` (the README, then the docs pages its commands moved to, in
that order) that starts a ``cvfl`` program runs, as written, except those :data:`LEFT_OUT` names with the
reason (each is covered elsewhere). A ``cvfl-server`` line starts in the background, with the ``cvfl-vehicle``
lines after it in its block; the block ends when all of them have exited.

Each command runs with every option as written, but :func:`smaller` runs it for :data:`ROUNDS` rounds instead of
the page's 50 (the page's sizes are what a user waits for, not what the command line is; runs at size are the
experiments' and the in-process tests'): 50-round runs of 30 vehicles took three of the test's minutes.
"""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PROGRAMS = ("cvfl", "cvfl-server", "cvfl-vehicle")
#: the pages whose commands run, in this order: the README (its set-up), then the pages its commands moved to:
#: simulating and the server and vehicles by hand, security (a poisoned run, certificates), the experiments, Docker
PAGES = ("README.md", "docs/running.md", "docs/security.md", "docs/experiments.md", "docs/docker.md")

#: what the test does not run, by the start of the command, and why
LEFT_OUT = {
    "cvfl data download": "needs the internet (tests/test_download.py checks it against a local mirror)",
    "cvfl simulate --dataset mnist": "needs MNIST, downloaded above (tests/test_datasets.py reads local IDX files)",
    "cvfl experiment run": "runs of the paper's figures, hours (tests/test_experiments.py runs small ones)",
    "cvfl bench": "benchmarks, minutes each (their own tests run them small)",
}
TIMEOUT_S = 900
ROUNDS = 3
"""The rounds of every run a command starts (:func:`smaller`); a ``--shift`` run does Step 5 in its second."""
PLOTTED_ROUND = 2
"""The round a ``cvfl plot-round`` command draws (of a run of :data:`ROUNDS` rounds)."""
RUNS = ("cvfl simulate", "cvfl-server")
"""The commands that start a run, and so take :func:`smaller`'s rounds."""


def smaller(command: str) -> str:
    """Return ``command`` for a run of :data:`ROUNDS` rounds: its ``--rounds`` (or, without one, the default 50)
    replaced, a ``--shift`` run's Step 5 moved from round 25 into the run, a ``--round`` to plot within it. A
    ``--config`` command keeps the rounds of the run it names (a run of this test)."""
    command = re.sub(r"--rounds \d+", f"--rounds {ROUNDS}", command)
    command = re.sub(r"--round \d+", f"--round {PLOTTED_ROUND}", command)
    if command.startswith(RUNS) and "--rounds" not in command and "--config" not in command:
        command += f" --rounds {ROUNDS}"
    if "--shift" in command:
        command += " --set clustering.round=2"
    return command


def readme_commands() -> list[list[str]]:
    """Return the ``sh`` blocks of :data:`PAGES`, in order, as lists of commands: continuation lines joined,
    comments cut."""
    blocks = [block for page in PAGES for block in re.findall(r"```sh\n(.*?)```", (ROOT / page).read_text(), re.S)]
    commands = []
    for block in blocks:
        lines = []
        for line in block.replace("\\\n", " ").splitlines():
            words = shlex.split(line, comments=True)
            if words and words[0] in PROGRAMS:
                lines.append(shlex.join(words))
        commands.append(lines)
    return [block for block in commands if block]


def left_out(command: str) -> str | None:
    return next((why for start, why in LEFT_OUT.items() if command.startswith(start)), None)


def test_the_readme_has_the_commands_this_test_expects():
    commands = [c for block in readme_commands() for c in block]
    assert any(c.startswith("cvfl-server ") for c in commands) and any(c.startswith("cvfl simulate") for c in commands)
    for start in LEFT_OUT:  # an exclusion the pages no longer need goes
        assert any(c.startswith(start) for c in commands), f"LEFT_OUT names {start!r}, which {PAGES} lack"
    ran = [smaller(c) for c in commands if not left_out(c)]
    # smaller() only shortens runs: every run it starts is of ROUNDS rounds, and nothing else of a command changes
    for command, small in zip([c for c in commands if not left_out(c)], ran, strict=True):
        if command.startswith(RUNS) and "--config" not in command:
            assert re.findall(r"--rounds (\d+)", small) == [str(ROUNDS)], small
        kept = re.sub(r" --set clustering\.round=2$| --rounds \d+$", "", small)
        assert re.sub(r"--rounds? \d+", "", kept) == re.sub(r"--rounds? \d+", "", command), (command, small)
    assert any("--shift" in c and "clustering.round=2" in c for c in ran)  # Step 5 still runs
    assert any(f"--round {PLOTTED_ROUND}" in c for c in ran)


@pytest.mark.slow  # every example of the pages, each run ROUNDS rounds long
@pytest.mark.fmnist
def test_the_readmes_commands_run_in_order_in_one_directory(tmp_path):
    env = {
        **os.environ,
        "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}",
        "HOME": str(tmp_path / "home"),
    }
    work = tmp_path / "work"
    work.mkdir()
    ran = []
    for block in readme_commands():
        background: list[tuple[str, subprocess.Popen]] = []
        for command in block:
            if left_out(command):
                continue
            command = smaller(command)
            ran.append(command)
            if command.startswith(("cvfl-server", "cvfl-vehicle")):
                background.append(
                    (
                        command,
                        subprocess.Popen(
                            command,
                            shell=True,
                            cwd=work,
                            env=env,
                            stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT,
                            text=True,
                        ),
                    )
                )
                continue
            result = subprocess.run(
                command, shell=True, cwd=work, env=env, capture_output=True, text=True, timeout=TIMEOUT_S
            )
            assert result.returncode == 0, f"{command}\n{result.stdout[-2000:]}\n{result.stderr[-2000:]}"
        try:
            for command, process in background:
                output, _ = process.communicate(timeout=TIMEOUT_S)
                assert process.returncode == 0, f"{command}\n{output[-3000:]}"
        finally:
            for _, process in background:
                if process.poll() is None:
                    process.kill()
                    process.wait()
    assert len(ran) >= 10, ran
