"""The operator's view of a gRPC server: grpc.health.v1 and server reflection, who may probe, and what it costs.

A real ``grpc.aio`` server on loopback over mutual TLS with a real PKI, asked by the
standard clients: ``grpc_health.v1``'s stub (what ``grpc_health_probe`` and the kubelet
send) and ``grpcio-reflection``'s descriptor database (what ``grpcurl list`` reads).
"""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import grpc
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha.proto_reflection_descriptor_database import ProtoReflectionDescriptorDatabase

from cvfl.core.errors import ExitCode
from cvfl.transport import aio, pki
from cvfl.transport.guard import Gate
from cvfl.transport.probes import (
    MEC,
    NOT_SERVING,
    PROBE_CALLS,
    PROBE_CALLS_PER_CALLER,
    SERVING,
    Health,
    ProbeGate,
    probe_handlers,
    serve_health,
)
from cvfl.transport.telemetry import Telemetry
from cvfl.transport.tls import Tls
from tests.conftest import one_line_error, run_cli

SERVICES = [MEC, "grpc.health.v1.Health", "grpc.reflection.v1alpha.ServerReflection"]


@pytest.fixture(scope="module")
def pki_dirs(tmp_path_factory) -> tuple[Path, Path]:
    """The run's PKI (2 vehicles) and a stranger's: another CA's certificates."""
    ours, theirs = tmp_path_factory.mktemp("pki"), tmp_path_factory.mktemp("stranger")
    pki.create(ours, 3)
    pki.create(theirs, 1)
    pki.revoke(ours, 2)
    return ours, theirs


class Probed:
    """A server of health and reflection over mTLS, with the fleet's gate beside it."""

    def __init__(self, directory: Path) -> None:
        self.directory = directory
        tls = Tls.load(pki.server_files(directory))
        self.fleet_gate = Gate(tls=True, max_call_s=30.0, revoked=tls.revoked())
        self.health = Health([MEC])
        self.telemetry = Telemetry()
        gate = ProbeGate(True, lambda: self.fleet_gate.revoked)
        self.gate = gate
        self.server, port = aio.serve(
            probe_handlers(self.health, [MEC], gate),
            "127.0.0.1:0",
            [],
            tls,
            interceptors=[self.telemetry.interceptor()],
        )
        self.address = f"127.0.0.1:{port}"

    def channel(self, files: pki.TlsFiles | None, client_cert: bool = True) -> grpc.Channel:
        ca = pki.server_files(self.directory).read()[0]
        if files is None:
            credentials = grpc.ssl_channel_credentials(root_certificates=ca)  # no client certificate
        else:
            _, cert, key = files.read()
            credentials = grpc.ssl_channel_credentials(root_certificates=ca, private_key=key, certificate_chain=cert)
        return grpc.secure_channel(self.address, credentials, options=[("grpc.ssl_target_name_override", "localhost")])


@pytest.fixture
def probed(pki_dirs):
    server = Probed(pki_dirs[0])
    yield server
    server.server.stop(None)


def check(channel: grpc.Channel, service: str = "", timeout_s: float = 5.0) -> int:
    return (
        health_pb2_grpc.HealthStub(channel)
        .Check(health_pb2.HealthCheckRequest(service=service), timeout=timeout_s)
        .status
    )


def test_any_client_certificate_of_the_run_ca_may_check_health_without_being_a_fleet_member(probed, pki_dirs):
    # vehicle 1 never joined anything, and the fleet's gate is not asked: a probe is not a fleet call
    with probed.channel(pki.vehicle_files(pki_dirs[0], 1)) as channel:
        assert check(channel) == NOT_SERVING and check(channel, MEC) == NOT_SERVING
        probed.health.set(SERVING)
        assert check(channel) == SERVING and check(channel, MEC) == SERVING
        with pytest.raises(grpc.RpcError) as refused:
            check(channel, "no.such.Service")
        assert refused.value.code() == grpc.StatusCode.NOT_FOUND
    assert probed.fleet_gate.open_calls() == 0  # nothing of the fleet's budget was taken


def test_a_stranger_a_caller_without_a_certificate_or_a_server_certificate_fails_at_the_handshake(probed, pki_dirs):
    stranger = pki.vehicle_files(pki_dirs[1], 0)  # another CA's vehicle 0
    # server.crt is for serving only (EKU serverAuth): TLS refuses it as a client's ("unsupported purpose")
    for files in (stranger, None, pki.server_files(pki_dirs[0])):
        with probed.channel(files) as channel, pytest.raises(grpc.RpcError) as refused:
            check(channel, timeout_s=3.0)
        assert refused.value.code() == grpc.StatusCode.UNAVAILABLE  # no TLS session, no call


def test_a_revoked_certificate_is_refused(probed, pki_dirs):
    with probed.channel(pki.vehicle_files(pki_dirs[0], 2)) as channel, pytest.raises(grpc.RpcError) as refused:
        check(channel)
    assert refused.value.code() == grpc.StatusCode.PERMISSION_DENIED


def test_watch_sees_every_change_of_status(probed, pki_dirs):
    with probed.channel(pki.vehicle_files(pki_dirs[0], 1)) as channel:
        stream = health_pb2_grpc.HealthStub(channel).Watch(health_pb2.HealthCheckRequest(service=MEC), timeout=20)
        seen = [next(stream).status]
        probed.health.set(SERVING)
        seen.append(next(stream).status)
        probed.health.set(NOT_SERVING)
        seen.append(next(stream).status)
        stream.cancel()
    assert seen == [NOT_SERVING, SERVING, NOT_SERVING]


def test_reflection_lists_the_services_over_mtls_and_describes_the_cvfl_protocol(probed, pki_dirs):
    with probed.channel(pki.vehicle_files(pki_dirs[0], 0)) as channel:
        database = ProtoReflectionDescriptorDatabase(channel)
        assert sorted(database.get_services()) == sorted(SERVICES)
        described = database.FindFileContainingSymbol(MEC)
        mec = next(s for s in described.service if s.name == "Mec")
        assert {"Join", "Session", "Upload", "FetchModel"} <= {m.name for m in mec.method}


def test_reflection_fails_without_a_client_certificate(probed):
    with probed.channel(None) as channel, pytest.raises(grpc.RpcError) as refused:
        ProtoReflectionDescriptorDatabase(channel).get_services()
    assert refused.value.code() == grpc.StatusCode.UNAVAILABLE


def test_a_flood_of_watches_is_bounded_and_takes_nothing_of_the_fleet(probed, pki_dirs):
    # more Watch streams than the probe pool holds, from more certificates than one caller's share
    callers = [pki.vehicle_files(pki_dirs[0], 0), pki.vehicle_files(pki_dirs[0], 1)]
    channels = [probed.channel(files) for files in callers]
    streams, refused = [], []
    try:
        for index in range(3 * PROBE_CALLS):
            channel = channels[index % len(channels)]
            stream = health_pb2_grpc.HealthStub(channel).Watch(health_pb2.HealthCheckRequest(), timeout=20)
            try:
                next(stream)
                streams.append(stream)
            except grpc.RpcError as exc:
                refused.append(exc.code())
        assert len(streams) == min(PROBE_CALLS, len(callers) * PROBE_CALLS_PER_CALLER)
        assert set(refused) == {grpc.StatusCode.RESOURCE_EXHAUSTED}
        assert probed.gate.open_calls() == len(streams) and probed.fleet_gate.open_calls() == 0
        for stream in streams:
            stream.cancel()
        # once they are gone, probes get in again
        with probed.channel(callers[0]) as channel:
            for _ in range(50):
                try:
                    assert check(channel) == NOT_SERVING
                    break
                except grpc.RpcError as exc:
                    assert exc.code() == grpc.StatusCode.RESOURCE_EXHAUSTED  # a cancelled stream not yet released
                    threading.Event().wait(0.05)
            else:
                raise AssertionError("probes stayed refused after the flood ended")
    finally:
        for channel in channels:
            channel.close()


def test_many_concurrent_checks_are_answered_or_refused_at_once_never_hung(probed, pki_dirs):
    with probed.channel(pki.vehicle_files(pki_dirs[0], 1)) as channel:

        def one(_) -> str:
            try:
                return health_pb2.HealthCheckResponse.ServingStatus.Name(check(channel))
            except grpc.RpcError as exc:
                return exc.code().name

        with ThreadPoolExecutor(16) as pool:
            answers = list(pool.map(one, range(200)))
    assert set(answers) <= {"NOT_SERVING", "RESOURCE_EXHAUSTED"} and "NOT_SERVING" in answers


def test_the_interceptor_counts_probe_calls_by_method_and_code(probed, pki_dirs):
    with probed.channel(pki.vehicle_files(pki_dirs[0], 1)) as channel:
        check(channel)
        check(channel)
        with pytest.raises(grpc.RpcError):
            check(channel, "no.such.Service")
    sample = probed.telemetry.registry.get_sample_value
    for _ in range(100):  # a call is counted as its handler ends, just after the caller has its answer
        if sample("cvfl_rpc_seconds_count", {"method": "Health/Check"}) == 3:
            break
        threading.Event().wait(0.02)
    assert sample("cvfl_rpcs_total", {"method": "Health/Check", "code": "OK"}) == 2
    assert sample("cvfl_rpcs_total", {"method": "Health/Check", "code": "NOT_FOUND"}) == 1
    assert sample("cvfl_rpc_seconds_count", {"method": "Health/Check"}) == 3
    request_bytes = len(health_pb2.HealthCheckRequest().SerializeToString()) * 2 + len(
        health_pb2.HealthCheckRequest(service="no.such.Service").SerializeToString()
    )
    assert sample("cvfl_rpc_received_bytes_total", {"method": "Health/Check"}) == request_bytes
    reply_bytes = 2 * len(health_pb2.HealthCheckResponse(status=NOT_SERVING).SerializeToString())
    assert sample("cvfl_rpc_sent_bytes_total", {"method": "Health/Check"}) == reply_bytes


def test_the_plaintext_health_port_answers_check_and_nothing_else():
    health = Health([MEC])
    server, port = serve_health(health, "127.0.0.1:0")
    try:
        with grpc.insecure_channel(f"127.0.0.1:{port}") as channel:
            assert check(channel) == NOT_SERVING
            health.set(SERVING)
            assert check(channel, MEC) == SERVING
            watch = health_pb2_grpc.HealthStub(channel).Watch(health_pb2.HealthCheckRequest(), timeout=5)
            with pytest.raises(grpc.RpcError) as watched:
                next(watch)
            assert watched.value.code() == grpc.StatusCode.UNIMPLEMENTED
            with pytest.raises(grpc.RpcError) as listed:
                ProtoReflectionDescriptorDatabase(channel).get_services()
            assert listed.value.code() == grpc.StatusCode.UNIMPLEMENTED
            join = channel.unary_unary("/cvfl.v1.Mec/Join")
            with pytest.raises(grpc.RpcError) as joined:
                join(b"", timeout=5)
            assert joined.value.code() == grpc.StatusCode.UNIMPLEMENTED
    finally:
        server.stop(None)


@pytest.mark.slow  # runs the programs
@pytest.mark.parametrize(
    ("module", "args", "message"),
    [
        ("cvfl.cli.vehicle", ["--vehicle-ids", "0-1", "--health-listen", "127.0.0.1:0"], "--health-listen answers for"),
        (
            "cvfl.cli.vehicle",
            ["--vehicle-id", "0", "--metrics-listen", "somehost:1"],
            "--metrics-listen needs HOST:PORT",
        ),
        ("cvfl.cli.server", ["--metrics-listen", "127.0.0.1:http"], "--metrics-listen needs HOST:PORT"),
    ],
)
def test_a_bad_ops_option_is_one_line(module, args, message, tmp_path):
    server = ["--server", "127.0.0.1:1", "--insecure"] if module == "cvfl.cli.vehicle" else ["--insecure"]
    extra = ["--out", str(tmp_path / "out"), "--vehicles", "2", "--rounds", "1"] if module == "cvfl.cli.server" else []
    result = run_cli(*server, *extra, *args, module=module)
    assert message in one_line_error(result, ExitCode.USAGE)


@pytest.mark.slow  # runs the program
@pytest.mark.parametrize(
    ("stdin", "message"),
    [
        ("", "--server -: standard input ended before it gave the server's HOST:PORT"),
        ("somewhere\n", "--server -: standard input's first line must be the server's HOST:PORT, got 'somewhere'"),
    ],
)
def test_a_vehicle_told_its_server_on_stdin_refuses_a_missing_or_bad_address_in_one_line(stdin, message):
    result = run_cli("--server", "-", "--vehicle-id", "0", "--insecure", module="cvfl.cli.vehicle", input=stdin)
    assert one_line_error(result, ExitCode.USAGE) == f"cvfl-vehicle: error: {message}"
