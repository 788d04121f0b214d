"""The images for real: docker/compose.yaml and the concept-shift demo run on a Docker engine of this machine.

The same steps as ``make docker-demo`` (scripts/docker_demo.py): the engine the
environment reaches, or — as root — our own dockerd under ~/.cache/cvfl/docker (apt
installs docker.io and debootstrap, pip compose-go, when missing); the base image
bootstrapped from Debian once and cached; the cvfl image built offline. Each test runs
its own compose project (its own bridge network, its own PKI volume written by the
``certs`` service, the server's port on loopback only) and removes it, volumes
included. Every run is over mutual TLS, compose.yaml's default. Nothing is pulled
from or pushed to a registry. Skipped, saying why, only where no engine is reachable
and none can be started.
"""

from __future__ import annotations

import importlib.util
import json
import re
import socket
import ssl
import time
import uuid
from pathlib import Path

import pytest

from cvfl.core.config import load_config
from cvfl.learning.datasets import DEBIAN_FASHION_MNIST_DIR
from cvfl.simulation import run_simulation
from tests.conftest import assert_same_metrics

pytestmark = [pytest.mark.slow, pytest.mark.docker]

ROOT = Path(__file__).resolve().parent.parent
_spec = importlib.util.spec_from_file_location("docker_demo", ROOT / "scripts" / "docker_demo.py")
docker_demo = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(docker_demo)

RUN_TIMEOUT_S = 240  # one small compose run on 2 cores takes about 20 s


@pytest.fixture(scope="module")
def engine():
    """Yield a Docker engine with the cvfl image built from this checkout (our dockerd stopped at the end)."""
    if not DEBIAN_FASHION_MNIST_DIR.is_dir():
        pytest.skip(
            f"compose.yaml mounts Fashion-MNIST from {DEBIAN_FASHION_MNIST_DIR} (apt-get install dataset-fashion-mnist)"
        )
    engine = docker_demo.Engine()
    try:
        engine.start()
        engine.compose_cli()
        base = docker_demo.ensure_base_image(engine)
    except docker_demo.DockerUnavailable as error:
        engine.stop()
        pytest.skip(f"no Docker engine here: {error}")
    try:
        docker_demo.build_image(engine, base)
        yield engine
    finally:
        engine.stop()


class ComposeRun:
    """One detached compose project of the demo's files; ``down`` with its volumes at the end."""

    def __init__(self, engine, files=("compose.yaml",), **settings):
        self.run_name = settings.setdefault("RUN_NAME", "demo")
        settings.setdefault("TIME_SCALE", 0)
        self.project = docker_demo.Project(engine, f"cvfl-test-{uuid.uuid4().hex[:8]}", files, **settings)
        self.engine = engine

    def __enter__(self):
        return self

    def __exit__(self, *_):
        self.project.down()

    def up(self, *args: str) -> None:
        self.project.compose("up", "--detach", "--no-build", *args, capture_output=True)

    def container(self, service: str) -> str:
        (container,) = self.project.containers(service)
        return container

    def logs(self, container: str) -> str:
        return self.project.logs(container)

    def all_logs(self) -> str:
        """Every container's log, headed by its service: what a failed wait shows (a vehicle that never joined)."""
        return "\n".join(
            f"--- {service} {c[:12]}\n{self.logs(c)}"
            for service in ("certs", "server", "vehicle")
            for c in self.project.containers(service)
        )

    def wait_for_log(self, container: str, text: str) -> None:
        deadline = time.monotonic() + RUN_TIMEOUT_S
        while text not in self.logs(container):
            assert time.monotonic() < deadline, self.logs(container)
            time.sleep(0.2)

    def wait(self) -> dict[str, int]:
        """Wait for every container to exit; return their exit codes by service-replica name."""
        containers = {
            c: self.project.engine.docker("inspect", "-f", "{{.Name}}", c, capture_output=True, text=True)
            .stdout.strip()
            .lstrip("/")
            for service in ("server", "vehicle")
            for c in self.project.containers(service)
        }
        deadline = time.monotonic() + RUN_TIMEOUT_S
        for container in containers:
            self.engine.docker("wait", container, capture_output=True, timeout=max(1.0, deadline - time.monotonic()))
        return {name: self.project.exit_code(c) for c, name in containers.items()}

    def outputs(self, tmp_path: Path) -> tuple[list[dict], dict, Path]:
        out = self.project.copy_out(self.run_name, tmp_path / self.run_name)
        metrics = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
        return metrics, json.loads((out / "summary.json").read_text()), out


def _by_service(codes: dict[str, int]) -> dict[str, list[int]]:
    grouped: dict[str, list[int]] = {}
    for name, code in sorted(codes.items()):
        grouped.setdefault("server" if "-server-" in name else "vehicle", []).append(code)
    return grouped


@pytest.fixture(scope="module")
def surplus_run(engine, tmp_path_factory):
    """One compose run of 3 vehicles and 3 rounds with a fourth replica beyond VEHICLES, and what the two tests
    below read of it: the exit codes, the server's health checks and log, each replica's log, the outputs."""
    # --scale vehicle=N+1 with VEHICLES=N: the replicas claim certificates 0..N-1 of the PKI volume, one is left out
    with ComposeRun(engine, VEHICLES=3, ROUNDS=3, SEED=2) as run:
        run.up("--scale", "vehicle=4")
        codes = run.wait()
        server = run.container("server")
        health = json.loads(
            engine.docker("inspect", "-f", "{{json .State.Health}}", server, capture_output=True, text=True).stdout
        )
        vehicles = {c: (run.project.exit_code(c), run.logs(c)) for c in run.project.containers("vehicle")}
        networked, summary, out = run.outputs(tmp_path_factory.mktemp("surplus"))
        return {
            "codes": _by_service(codes),
            "certs": run.project.exit_code(run.container("certs")),
            "health": health,
            "server_log": run.logs(server),
            "vehicles": vehicles,
            "networked": networked,
            "summary": summary,
            "out": out,
        }


def test_a_compose_run_is_cvfl_simulate_of_its_config_over_mutual_tls(surplus_run):
    run = surplus_run
    assert run["codes"]["server"] == [0] and sorted(run["codes"]["vehicle"])[:3] == [0, 0, 0], run["server_log"]
    assert run["certs"] == 0
    assert any(check["ExitCode"] == 0 for check in run["health"]["Log"]), run["health"]  # the vehicles waited for it
    assert docker_demo.transport_problems(run["server_log"], run["summary"], 3) == []
    joined = [int(m[1]) for _, log in run["vehicles"].values() for m in re.finditer(r"vehicle (\d+) joined", log)]
    assert sorted(joined) == [0, 1, 2]  # one certificate each
    # the containers read the data set at /data; the same files on this host
    config = load_config(run["out"] / "config.toml", [f"run.data_dir={DEBIAN_FASHION_MNIST_DIR}"])
    assert (config.run.vehicles, config.run.rounds, config.run.seed) == (3, 3, 2)
    simulated, _ = run_simulation(config)
    assert_same_metrics(run["networked"], simulated)
    assert run["summary"]["rounds"] == 3


def test_a_replica_beyond_vehicles_is_refused_and_the_run_completes(surplus_run):
    refused = [log for code, log in surplus_run["vehicles"].values() if code != 0]
    assert len(refused) == 1, surplus_run["codes"]
    assert "in use" in refused[0]  # every vehicle certificate of the PKI volume is claimed
    assert surplus_run["codes"]["server"] == [0]
    assert surplus_run["summary"]["rounds"] == 3


_HTTP2_PREFACE = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n" + bytes.fromhex("000000040000000000")  # + empty SETTINGS


def _first_bytes(port: int, ca: Path | None = None, cert: Path | None = None, key: Path | None = None):
    """Return (DNS names of the server's certificate, its first bytes after an HTTP/2 preface) on 127.0.0.1:``port``.

    Without ``ca`` plaintext; with ``ca`` TLS verifying the server as ``server``, with
    ``cert``/``key`` also presenting a client certificate. b"": the server closed on us.
    """
    with socket.create_connection(("127.0.0.1", port), timeout=10) as raw:
        raw.settimeout(10)
        if ca is None:
            connection, names = raw, set()
        else:
            context = ssl.create_default_context(cafile=str(ca))
            context.set_alpn_protocols(["h2"])
            if cert is not None:
                context.load_cert_chain(str(cert), str(key))
            connection = context.wrap_socket(raw, server_hostname="server")  # raises unless the CA's and `server`
            names = {value for kind, value in connection.getpeercert()["subjectAltName"] if kind == "DNS"}
        try:
            connection.sendall(_HTTP2_PREFACE)
            return names, connection.recv(64)
        except (ConnectionResetError, ssl.SSLError):  # refused after the handshake (TLS 1.3: no client certificate)
            return names, b""


def test_the_server_port_speaks_only_mutual_tls_with_the_volume_ca(engine, tmp_path):
    with ComposeRun(engine, VEHICLES=2, ROUNDS=1) as run:
        run.up("server")  # the certs service, then the server, waiting for vehicles that never come
        server = run.container("server")
        run.wait_for_log(server, "listening")
        for name in ("ca.crt", "vehicle-0.crt", "vehicle-0.key"):
            engine.docker("cp", f"{server}:/pki/{name}", str(tmp_path / name), capture_output=True)
        port = int(run.project.env["SERVER_PORT"].rsplit(":", 1)[1])
        assert _first_bytes(port) == (set(), b"")  # plaintext: closed
        names, reply = _first_bytes(port, tmp_path / "ca.crt")  # the CA's server, but no client certificate
        assert "server" in names and reply == b""
        names, reply = _first_bytes(port, tmp_path / "ca.crt", tmp_path / "vehicle-0.crt", tmp_path / "vehicle-0.key")
        assert reply[3:4] == b"\x04", reply  # a vehicle's certificate: the server's HTTP/2 SETTINGS frame
        assert docker_demo.PLAINTEXT_WARNING not in run.logs(server)


def test_the_image_runs_as_the_non_root_user(engine):
    result = engine.docker(
        "run", "--rm", "--network", "none", docker_demo.CVFL_IMAGE, "id", "-u", "-n", capture_output=True, text=True
    )
    assert result.stdout.split() == ["cvfl"]
    uid = engine.docker(
        "run", "--rm", "--network", "none", docker_demo.CVFL_IMAGE, "id", "-u", capture_output=True, text=True
    ).stdout.strip()
    assert uid == "10001"


def test_the_shift_demo_ends_with_two_model_versions(engine, tmp_path):
    with ComposeRun(
        engine, ("compose.yaml", "compose.shift.yaml"), RUN_NAME="shift", VEHICLES=4, ROUNDS=3, CLUSTERING_ROUND=1
    ) as run:
        run.up()
        assert set(run.wait().values()) == {0}
        metrics, summary, _ = run.outputs(tmp_path)
    assert summary["final_n_model_versions"] == 2
    assert [m["n_model_versions"] for m in metrics][-1] == 2


def test_a_vehicle_killed_mid_round_is_counted_lost_and_the_run_completes(engine, tmp_path):
    # parking lot: every vehicle is scheduled every round; TIME_SCALE=1: a round lasts seconds
    with ComposeRun(
        engine, VEHICLES=4, ROUNDS=3, SCENARIO="parking-lot", TIME_SCALE=1, SERVER_ARGS="--set network.grace_s=10"
    ) as run:
        run.up()
        server = run.container("server")
        deadline = time.monotonic() + RUN_TIMEOUT_S
        while "round 1/3" not in run.logs(server):  # round 2 under way: its plans are out
            assert time.monotonic() < deadline, run.all_logs()
            time.sleep(0.2)
        victim = run.project.containers("vehicle")[0]
        engine.docker("kill", victim, capture_output=True)
        codes = run.wait()
        metrics, summary, _ = run.outputs(tmp_path)
    assert sorted(codes.values()) == [0, 0, 0, 0, 137]  # the server and 3 vehicles exit 0; SIGKILL
    assert summary["rounds"] == 3
    assert metrics[1]["n_lost"] >= 1
    assert summary["total_n_lost"] >= 1
