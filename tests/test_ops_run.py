"""A real run seen from outside: Prometheus metrics equal metrics.jsonl, grpc.health.v1 follows the run, reflection
lists the services over mTLS, and a flood of health checks does not hold the run up (docs/ops.md).

One ``cvfl-server`` (``--metrics-listen``, ``--health-listen``, ``--linger-s``) and two vehicle processes (a host
of four vehicles and one vehicle), all with ``--metrics-listen``, 3 rounds of the tiny task.
"""

from __future__ import annotations

import http.client
import re
import socket
import threading

import grpc
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha.proto_reflection_descriptor_database import ProtoReflectionDescriptorDatabase
from prometheus_client.parser import text_string_to_metric_families

from cvfl.server.monitor import lost_by_cause
from cvfl.transport import pki
from cvfl.transport.pki import vehicle_host_name
from cvfl.transport.probes import MEC, MEC_JOIN, NOT_SERVING, SERVING, V2V
from tests.conftest import CvflServer, blobs_config

pytestmark = pytest.mark.slow  # three processes

LINGER_S = 15  # the server's last window, for the checks after its last round


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def scrape(address: str) -> dict[tuple[str, tuple], float]:
    host, port = address.rsplit(":", 1)
    connection = http.client.HTTPConnection(host, int(port), timeout=10)
    try:
        connection.request("GET", "/metrics")
        text = connection.getresponse().read().decode()
    finally:
        connection.close()
    return {
        (s.name, tuple(sorted(s.labels.items()))): s.value
        for family in text_string_to_metric_families(text)
        for s in family.samples
    }


def total(samples: dict, name: str, **labels: str) -> float:
    """Return the sum of ``name``'s samples whose labels include ``labels``."""
    wanted = set(labels.items())
    return sum(v for (n, ls), v in samples.items() if n == name and wanted <= set(ls))


def mtls_channel(tls_dir, files: pki.TlsFiles | None, address: str, host_name: str | None = None) -> grpc.Channel:
    """Return a channel to ``address`` over mTLS with ``files`` (None: no client certificate), verifying the peer as
    ``host_name`` (a head's V2V service: its vehicle's name)."""
    ca = (tls_dir / "ca.crt").read_bytes()
    if files is None:
        credentials = grpc.ssl_channel_credentials(root_certificates=ca)
    else:
        _, cert, key = files.read()
        credentials = grpc.ssl_channel_credentials(root_certificates=ca, private_key=key, certificate_chain=cert)
    options = [("grpc.ssl_target_name_override", host_name)] if host_name else []
    return grpc.secure_channel(address, credentials, options=options)


def check(channel: grpc.Channel, service: str = "") -> int:
    stub = health_pb2_grpc.HealthStub(channel)
    return stub.Check(health_pb2.HealthCheckRequest(service=service), timeout=10).status


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """The run, and what was seen of it from outside while it ran."""
    directory = tmp_path_factory.mktemp("ops")
    config = blobs_config("training.local_epochs=1", vehicles=5, rounds=3, seed=2)
    server_args = ["--metrics-listen", "127.0.0.1:0", "--health-listen", "127.0.0.1:0", "--linger-s", str(LINGER_S)]
    seen: dict = {"watch": [], "flood": []}
    with CvflServer(config, directory, server_args=server_args) as server:
        metrics_address = server.next("metrics")["address"]
        health_address = server.next("health")["address"]
        plain = grpc.insecure_channel(health_address)
        seen["before"] = (check(plain), check(plain, MEC), check(plain, MEC_JOIN))
        # an operator's Watch over mTLS, with vehicle 0's certificate (a member of the fleet: not its budget)
        watcher = mtls_channel(server.tls_dir, pki.vehicle_files(server.tls_dir, 0), server.address)
        stream = health_pb2_grpc.HealthStub(watcher).Watch(health_pb2.HealthCheckRequest(), timeout=300)
        seen["watch"].append(next(stream).status)  # before any vehicle: NOT_SERVING

        def watch() -> None:
            try:
                for reply in stream:
                    seen["watch"].append(reply.status)
            except grpc.RpcError:
                pass  # the server stopped, or the test cancelled the stream

        watching = threading.Thread(target=watch, daemon=True)
        watching.start()
        # a flood of health checks over mTLS from 8 threads, for as long as the rounds run
        flooder = mtls_channel(server.tls_dir, pki.vehicle_files(server.tls_dir, 1), server.address)
        stop = threading.Event()

        def flood() -> None:
            while not stop.is_set():
                try:
                    seen["flood"].append(health_pb2.HealthCheckResponse.ServingStatus.Name(check(flooder)))
                except grpc.RpcError as exc:
                    seen["flood"].append(exc.code().name)

        flooders = [threading.Thread(target=flood, daemon=True) for _ in range(8)]
        for thread in flooders:
            thread.start()
        host_metrics, one_metrics, one_health = free_port(), free_port(), free_port()
        server.start_vehicle("--metrics-listen", f"127.0.0.1:{host_metrics}", vehicle_ids="0-3", log_name="host.log")
        server.start_vehicle(
            "--metrics-listen",
            f"127.0.0.1:{one_metrics}",
            "--health-listen",
            f"127.0.0.1:{one_health}",
            vehicle_id=4,
            log_name="vehicle-4.log",
        )
        summary = server.next("done")["summary"]
        stop.set()
        for thread in flooders:
            thread.join(30)
        # the linger: every process still up, the run over
        seen["server"] = scrape(metrics_address)
        seen["vehicles"] = [scrape(f"127.0.0.1:{host_metrics}"), scrape(f"127.0.0.1:{one_metrics}")]
        seen["after"] = (check(plain), check(plain, MEC), check(plain, MEC_JOIN))
        with grpc.insecure_channel(f"127.0.0.1:{one_health}") as vehicle_health:
            seen["vehicle_health"] = (check(vehicle_health), check(vehicle_health, V2V))
        with mtls_channel(server.tls_dir, pki.vehicle_files(server.tls_dir, 3), server.address) as channel:
            seen["services"] = sorted(ProtoReflectionDescriptorDatabase(channel).get_services())
        # vehicle 4's V2V service: health and reflection over its mTLS, for a certificate of another vehicle
        (v2v_port,) = re.findall(r"vehicle 4 joined \(V2V at [\d.]+:(\d+)\)", server.log.read_text())
        v2v = f"127.0.0.1:{v2v_port}"
        with mtls_channel(server.tls_dir, pki.vehicle_files(server.tls_dir, 2), v2v, vehicle_host_name(4)) as channel:
            seen["v2v"] = (check(channel, V2V), sorted(ProtoReflectionDescriptorDatabase(channel).get_services()))
        # a stranger: a vehicle certificate of another CA, trusting this run's CA
        stranger = directory / "stranger"
        pki.create(stranger, 1)
        with mtls_channel(server.tls_dir, pki.vehicle_files(stranger, 0), server.address) as channel:
            try:
                seen["stranger"] = check(channel)
            except grpc.RpcError as exc:
                seen["stranger"] = exc.code()
        with mtls_channel(server.tls_dir, None, server.address) as channel:
            try:
                ProtoReflectionDescriptorDatabase(channel).get_services()
                seen["without_certificate"] = "listed"
            except grpc.RpcError as exc:
                seen["without_certificate"] = exc.code()
        seen["exit"] = server.process.wait(timeout=LINGER_S + 60)
        watching.join(30)
        plain.close()
        watcher.close()
        flooder.close()
        history = server.metrics()
    return config, summary, history, seen


def test_the_servers_counters_and_gauges_equal_metrics_jsonl(run):
    config, summary, history, seen = run
    server = seen["server"]
    assert len(history) == config.run.rounds and summary["status"] == "complete"
    assert total(server, "cvfl_rounds_total") == len(history)
    assert total(server, "cvfl_test_accuracy") == history[-1]["test_accuracy"]
    assert total(server, "cvfl_participants") == history[-1]["n_participants"]
    lost = {cause: sum(lost_by_cause(m)[cause] for m in history) for cause in lost_by_cause(history[0])}
    for cause, count in lost.items():
        assert total(server, "cvfl_lost_updates_total", cause=cause) == count, cause
    not_received = sum(total(server, "cvfl_lost_updates_total", cause=c) for c in ("missed", "trajectory", "handover"))
    assert not_received == sum(m["n_lost"] for m in history) == summary["total_n_lost"]
    assert total(server, "cvfl_round_phase_seconds_count", phase="round") == len(history)
    assert total(server, "cvfl_round_phase_seconds_sum", phase="round") == pytest.approx(
        sum(m["wall_seconds"] for m in history)
    )
    assert total(server, "cvfl_live_sessions") == config.run.vehicles  # the fleet stays connected in the linger


def test_the_server_counts_its_rpcs_by_method_and_code_and_their_bytes(run):
    config, _, history, seen = run
    server = seen["server"]
    assert total(server, "cvfl_rpcs_total", method="Mec/Join", code="OK") == config.run.vehicles
    uploads = sum(len(m["uploads"]) for m in history)  # each received upload: one Upload call answered OK
    assert total(server, "cvfl_rpcs_total", method="Mec/Upload", code="OK") == uploads
    assert total(server, "cvfl_rpc_received_bytes_total", method="Mec/Upload") > 0
    assert total(server, "cvfl_rpc_sent_bytes_total", method="Mec/Session") > 0
    assert total(server, "cvfl_rpc_seconds_count", method="Health/Check") > 0  # the flood, counted too


def test_the_vehicle_processes_count_the_rounds_their_vehicles_took_part_in(run):
    _, _, history, seen = run
    vehicles = seen["vehicles"]
    # every planned vehicle trained: it reached the MEC, was lost, or its head left it out
    planned = sum(m["n_participants"] + m["n_lost"] + len(m["head_rejected_ids"]) for m in history)
    assert sum(total(v, "cvfl_vehicle_rounds_total") for v in vehicles) == planned
    # an upload the MEC took is one of the round's uploads (one it refused, late, is not)
    to_mec = sum(total(v, "cvfl_vehicle_updates_total", to="mec", result="accepted") for v in vehicles)
    assert to_mec == sum(len(m["uploads"]) for m in history)
    evaluations = len(history) + 1  # Step 1 of every round and the final evaluation
    assert sum(total(v, "cvfl_vehicle_evaluations_total") for v in vehicles) == evaluations * 5


def test_health_follows_the_run_not_serving_serving_not_serving(run):
    _, _, _, seen = run
    assert seen["watch"] == [NOT_SERVING, SERVING, NOT_SERVING]
    # readiness (cvfl.v1.Mec/Join): vehicles may join from the start; after the run, nothing is served
    assert seen["before"] == (NOT_SERVING, NOT_SERVING, SERVING)
    assert seen["after"] == (NOT_SERVING, NOT_SERVING, NOT_SERVING)
    assert seen["vehicle_health"] == (SERVING, SERVING)  # still in the run until the server's SHUTDOWN
    assert seen["v2v"][0] == SERVING  # the same over the V2V service's own mTLS
    assert seen["exit"] == 0


def test_reflection_lists_the_services_over_mtls_and_not_without_a_client_certificate(run):
    _, _, _, seen = run
    assert seen["services"] == sorted([MEC, "grpc.health.v1.Health", "grpc.reflection.v1alpha.ServerReflection"])
    assert seen["without_certificate"] == grpc.StatusCode.UNAVAILABLE
    assert seen["stranger"] == grpc.StatusCode.UNAVAILABLE  # its handshake fails: no call at all
    assert seen["v2v"][1] == sorted([V2V, "grpc.health.v1.Health", "grpc.reflection.v1alpha.ServerReflection"])


def test_a_flood_of_health_checks_is_answered_or_refused_and_the_run_goes_on(run):
    config, summary, history, seen = run
    assert set(seen["flood"]) <= {"NOT_SERVING", "SERVING", "RESOURCE_EXHAUSTED"}
    assert seen["flood"].count("SERVING") > 0
    assert summary["vehicles_joined"] == config.run.vehicles and all(m["n_participants"] > 0 for m in history)
