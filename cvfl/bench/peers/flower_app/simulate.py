"""Flower's simulation engine on the workload: ``python simulate.py WORKLOAD_DIR PLAIN_PY RESULT_JSON``.

Runs in Flower's own virtualenv (docs/performance.md), never with cvfl: ``flwr.simulation.run_simulation``
with the Ray backend, one SuperNode per client and one CPU per ClientApp actor, of the apps in
``peers_flower.py`` (loaded from this directory). The paths reach the apps through the environment.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

if __name__ == "__main__":
    if len(sys.argv) != 4:
        sys.exit("usage: python simulate.py WORKLOAD_DIR PLAIN_PY RESULT_JSON")
    os.environ["CVFL_PEERS_WORKLOAD"], os.environ["CVFL_PEERS_PLAIN"], os.environ["CVFL_PEERS_RESULT"] = sys.argv[1:4]
    sys.path.insert(0, str(Path(__file__).parent))
    import peers_flower
    from flwr.simulation import run_simulation

    clients = int(json.loads((Path(sys.argv[1]) / "workload.json").read_text())["clients"])
    run_simulation(
        server_app=peers_flower.serverapp,
        client_app=peers_flower.clientapp,
        num_supernodes=clients,
        backend_config={"client_resources": {"num_cpus": 1, "num_gpus": 0.0}},
    )
