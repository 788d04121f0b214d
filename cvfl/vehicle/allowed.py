"""What code a vehicle runs: the built-in task and algorithms, and the plug-ins its own command line allows.

The run's configuration comes from the server. A plug-in named there is code to
import and execute on the vehicle, so a vehicle does so only when its operator
allowed that very plug-in (``--allow-task`` / ``--allow-algorithm``).
"""

from __future__ import annotations

from collections.abc import Collection

from cvfl.common.config import Config
from cvfl.common.errors import CvflError
from cvfl.rounds.algorithm import BUILT_IN


def check_code(config: Config, allow_tasks: Collection[str] = (), allow_algorithms: Collection[str] = ()) -> None:
    """Raise CvflError unless every plug-in ``config`` names is one this vehicle allows."""
    task, algorithm = config.run.task, config.run.algorithm
    if task and task not in allow_tasks:
        raise CvflError(f"the server's run.task = {task!r} is not a built-in task: this vehicle runs it only "
                        f"when started with --allow-task {task}")
    if algorithm not in BUILT_IN and algorithm not in allow_algorithms:
        raise CvflError(f"the server's run.algorithm = {algorithm!r} is not built in: this vehicle runs it only "
                        f"when started with --allow-algorithm {algorithm}")
