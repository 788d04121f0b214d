"""Attacks on the networked programs over mutual TLS, each on real processes: refused, and nothing lost or let in.

The attacker holds what an attacker on the fleet's network could: its own TLS
client (plaintext, another CA's certificate, or a real vehicle certificate of this
CA used to speak for another vehicle). Each attacked run must end exactly as the
in-process run of the same seed: same schedule, same accuracy.
"""

from __future__ import annotations

import re
import signal
import subprocess
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import grpc
import numpy as np
import pytest

from cvfl.core.errors import ExitCode
from cvfl.launch import program_command
from cvfl.simulation import run_simulation
from cvfl.transport import aio, pki
from cvfl.transport.guard import Gate
from cvfl.transport.tls import Tls, open_channel
from cvfl.transport.wire import PROTOCOL_VERSION, channel_options, server_options, update_chunks
from cvfl.v1 import cvfl_pb2 as pb
from cvfl.v1 import cvfl_pb2_grpc as rpc
from cvfl.vehicle.v2v import HeadService
from tests.conftest import (
    CvflServer,
    assert_same_metrics,
    blobs_config,
    one_line_error,
    revoke_mid_run,
    run_cli,
    run_goes_on_without,
)

pytestmark = pytest.mark.slow
LIMIT = 4 * 1024 * 1024
DENIED = grpc.StatusCode.PERMISSION_DENIED


def _client(address: str, tls: Tls | None, host_name: str | None = None) -> grpc.Channel:
    return open_channel(address, tls, channel_options(LIMIT), host_name=host_name)


def _as_vehicle(server: CvflServer, vehicle_id: int) -> Tls:
    return Tls.load(pki.vehicle_files(server.tls_dir, vehicle_id))


def _refusal(call) -> grpc.RpcError:
    with pytest.raises(grpc.RpcError) as info:
        call()
    return info.value


def _header(vehicle_id: int, round_index: int = 1, num_samples: int = 10) -> pb.UpdateHeader:
    return pb.UpdateHeader(
        protocol_version=PROTOCOL_VERSION,
        vehicle_id=vehicle_id,
        round=round_index,
        model_version=0,
        num_samples=num_samples,
        contributors=[vehicle_id],
    )


def _says_nothing(details: str) -> None:
    """A refusal to a stranger: no round number, no sample total, no member list — no number at all."""
    assert not re.search(r"\d", details), details


def _v2v_addresses(server: CvflServer) -> dict[int, str]:
    return {
        int(k): address
        for k, address in re.findall(r"vehicle (\d+) joined \(V2V at ([\d.]+:\d+)\)", server.log.read_text())
    }


def test_forged_identities_are_refused_on_every_rpc_and_the_run_is_unchanged(tmp_path):
    config = blobs_config(vehicles=3, rounds=3, seed=5)
    simulated, _ = run_simulation(config)
    with CvflServer(config, tmp_path) as server:
        server.start_vehicle(vehicle_id=0)
        server.start_vehicle(vehicle_id=1)
        joined = {server.next("joined")["vehicle"] for _ in range(2)}
        assert joined == {0, 1}  # the server waits for vehicle 2: the attacker acts meanwhile
        address = server.address
        one = _as_vehicle(server, 1)  # a real certificate of this CA: vehicle 1's, stolen or misused
        mec = rpc.MecStub(_client(address, one))
        forged = {
            "Join": lambda: mec.Join(
                pb.JoinRequest(protocol_version=1, vehicle_id=2, v2v_address="127.0.0.1:1"), timeout=10
            ),
            "Subscribe": lambda: next(mec.Subscribe(pb.SubscribeRequest(protocol_version=1, vehicle_id=2), timeout=10)),
            "Session": lambda: next(
                mec.Session(
                    iter([pb.SessionMessage(subscribe=pb.SubscribeRequest(protocol_version=1, vehicle_id=2))]),
                    timeout=10,
                )
            ),
            "ReportFeedback": lambda: mec.ReportFeedback(
                pb.Feedback(
                    protocol_version=1,
                    vehicle_id=2,
                    round=1,
                    num_samples=10,
                    label_histogram=[10] + [0] * 9,
                    batch_seconds=0.0,
                    preferences=[0.1],
                ),
                timeout=10,
            ),
            "Upload": lambda: mec.Upload(update_chunks(_header(2), np.zeros(4, np.float32)), timeout=10),
        }
        for name, call in forged.items():
            error = _refusal(call)
            assert error.code() == DENIED, (name, error.code(), error.details())
            assert error.details() == "not authorized", name
        # FetchModel: no id to forge, but a certificate without a session in the run gets nothing
        two = _as_vehicle(server, 2)
        error = _refusal(
            lambda: list(
                rpc.MecStub(_client(address, two)).FetchModel(
                    pb.FetchModelRequest(protocol_version=1, round=1, model_version=0), timeout=10
                )
            )
        )
        assert error.code() == DENIED and "not authorized" in error.details()
        # vehicle 1's own id: a second session while its stream is live is refused, and cancelling it harms no one
        error = _refusal(
            lambda: mec.Join(pb.JoinRequest(protocol_version=1, vehicle_id=-1, v2v_address="127.0.0.1:1"), timeout=10)
        )
        assert error.code() == grpc.StatusCode.ALREADY_EXISTS
        stream = mec.Subscribe(pb.SubscribeRequest(protocol_version=1, vehicle_id=1), timeout=10)
        assert _refusal(lambda: next(stream)).code() == grpc.StatusCode.ALREADY_EXISTS
        stream.cancel()
        session = mec.Session(
            iter([pb.SessionMessage(subscribe=pb.SubscribeRequest(protocol_version=1, vehicle_id=1))]), timeout=10
        )
        assert _refusal(lambda: next(session)).code() == grpc.StatusCode.ALREADY_EXISTS
        session.cancel()
        # V2V: at vehicle 0's head service, vehicle 1's certificate speaking for 2, and vehicle 1 as itself
        v2v = rpc.V2VStub(_client(_v2v_addresses(server)[0], one, host_name=pki.vehicle_host_name(0)))
        error = _refusal(lambda: v2v.Submit(update_chunks(_header(2), np.zeros(4, np.float32)), timeout=10))
        assert (error.code(), error.details()) == (DENIED, "not authorized")
        # (round 0: the head is in no round yet; a later round would make it wait for its plan first)
        error = _refusal(
            lambda: v2v.Submit(update_chunks(_header(1, round_index=0), np.zeros(4, np.float32)), timeout=10)
        )
        assert error.code() == DENIED and "does not collect an update" in error.details()
        # the honest vehicle 2 arrives; the run goes as if no one had tried anything
        server.start_vehicle(vehicle_id=2)
        summary = server.next("done")["summary"]
        assert server.process.wait(timeout=60) == 0
        assert summary["vehicles_joined"] == 3 and summary["vehicles_lost"] == 0
        assert_same_metrics(server.metrics(), simulated)
        assert all(v.wait(timeout=30) == 0 for v in server.vehicles)


def test_clients_without_this_cas_certificate_cannot_even_connect(tmp_path):
    config = blobs_config(vehicles=2, rounds=1)
    pki.create(tmp_path / "other", 1)
    foreign = Tls.load(pki.vehicle_files(tmp_path / "other", 0))
    with CvflServer(config, tmp_path) as server:
        ours = _as_vehicle(server, 0)
        anonymous = grpc.ssl_channel_credentials(root_certificates=ours.ca)  # trusts the server, shows no certificate
        clients = {
            "plaintext": grpc.insecure_channel(server.address),
            "another CA's certificate": _client(server.address, foreign),
            "no client certificate": grpc.secure_channel(server.address, anonymous),
        }
        for name, channel in clients.items():
            stub = rpc.MecStub(channel)
            error = _refusal(
                lambda: list(stub.FetchModel(pb.FetchModelRequest(protocol_version=1, round=1), timeout=5))
            )
            assert error.code() == grpc.StatusCode.UNAVAILABLE, name
            error = _refusal(
                lambda: stub.Join(
                    pb.JoinRequest(protocol_version=1, vehicle_id=0, v2v_address="127.0.0.1:1"), timeout=5
                )
            )
            assert error.code() == grpc.StatusCode.UNAVAILABLE, name
        assert "joined" not in server.log.read_text()


def test_a_member_refuses_to_upload_to_an_impostor_head(tmp_path):
    """The MEC planned head 2; the address it gave serves vehicle 3's certificate: the member does not upload."""
    pki.create(tmp_path, 4)
    impostor = Tls.load(pki.vehicle_files(tmp_path, 3))
    member = Tls.load(pki.vehicle_files(tmp_path, 1))
    service = HeadService(3, 4, LIMIT, plan_wait_s=0.5, gate=Gate(tls=True, max_call_s=10))
    service.begin(
        1,
        pb.Plan(
            role="head",
            model_version=0,
            members=[pb.MemberSlot(vehicle_id=1, arrival_s=1.0, deadline_s=2.0, num_samples=10)],
        ),
    )
    head, port = aio.serve(service.handlers(), "127.0.0.1:0", server_options(LIMIT, 64), impostor)
    try:
        update = lambda: update_chunks(_header(1), np.ones(4, np.float32))  # noqa: E731
        planned = rpc.V2VStub(_client(f"127.0.0.1:{port}", member, host_name=pki.vehicle_host_name(2)))
        assert _refusal(lambda: planned.Submit(update(), timeout=5)).code() == grpc.StatusCode.UNAVAILABLE
        assert service.losses == {} and service.accepted == {}  # not one byte of the update reached it
        # the same service verified as the vehicle it is (3) does take the member's update: TLS made the difference
        honest = rpc.V2VStub(_client(f"127.0.0.1:{port}", member, host_name=pki.vehicle_host_name(3)))
        honest.Submit(update(), timeout=5)
        assert list(service.accepted) == [1]
    finally:
        head.stop(None)


def test_two_hundred_idle_streams_from_an_enrolled_vehicle_change_nothing(tmp_path):
    config = blobs_config("network.grace_s=8", vehicles=4, rounds=4, seed=9)
    simulated, _ = run_simulation(config)
    with CvflServer(config, tmp_path) as server:
        (attacker_id,) = pki.add(server.tls_dir, 1)  # enrolled in the CA, not one of the run's vehicles
        attacker = rpc.MecStub(_client(server.address, _as_vehicle(server, attacker_id)))
        stop = threading.Event()
        refused: list[grpc.StatusCode] = []

        def never_sends():
            stop.wait()
            yield from ()

        def hold(kind: str) -> None:
            while not stop.is_set():  # each stream held as long as the server lets it, then opened again
                try:
                    if kind == "upload":
                        attacker.Upload(never_sends(), timeout=60)
                    else:
                        stream = attacker.FetchModel(pb.FetchModelRequest(protocol_version=1, round=1), timeout=60)
                        stop.wait(60)  # never read
                        stream.cancel()
                except grpc.RpcError as exc:
                    refused.append(exc.code())
                stop.wait(0.5)

        threads = [
            threading.Thread(target=hold, args=("upload" if i % 2 else "fetch",), daemon=True) for i in range(200)
        ]
        for thread in threads:
            thread.start()
        try:
            server.start_vehicle(vehicle_ids=f"0-{config.run.vehicles - 1}")  # the fleet as one process, each its own
            summary = server.next("done")["summary"]
            during = list(refused)  # while the server served (after it, calls end UNAVAILABLE)
            assert server.process.wait(timeout=120) == 0
        finally:
            stop.set()
        assert summary["vehicles_lost"] == 0
        assert_same_metrics(server.metrics(), simulated)  # same schedule, same accuracy as unattacked
        # the attack was on, and refused before it held anything: by the gate, or (UNAVAILABLE, HTTP/2 REFUSED_STREAM)
        # past the 16 streams of its connection, its refused uploads' request streams being never closed
        assert DENIED in set(during) <= {DENIED, grpc.StatusCode.UNAVAILABLE}


def test_a_vehicle_runs_no_task_it_did_not_allow(tmp_path):
    config = blobs_config(vehicles=2, rounds=1)  # run.task is the plug-in tests.blobs:make_blobs
    with CvflServer(config, tmp_path) as server:
        files = pki.vehicle_files(server.tls_dir, 0)
        result = subprocess.run(
            [
                *program_command("cvfl.cli.vehicle"),
                "--server",
                server.address,
                "--vehicle-id",
                "0",
                "--tls-dir",
                str(server.tls_dir),
            ],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert "--allow-task tests.blobs:make_blobs" in one_line_error(result, ExitCode.CONFIG)
        assert files.cert.is_file()


def test_a_second_server_on_a_busy_port_exits_port_busy_naming_it(tmp_path):
    config = blobs_config(vehicles=2, rounds=1)
    (tmp_path / "first").mkdir()
    with CvflServer(config, tmp_path / "first") as first:
        result = run_cli(
            "--listen",
            first.address,
            "--vehicles",
            "2",
            "--out",
            str(tmp_path / "second"),
            "--insecure",
            module="cvfl.cli.server",
        )
        assert f"cannot listen on {first.address}" in one_line_error(result, ExitCode.PORT_BUSY)
        assert first.process.poll() is None  # the first one serves on


def test_programs_refuse_to_start_without_tls_unless_told_insecure(tmp_path):
    server = run_cli("--listen", "127.0.0.1:0", "--out", str(tmp_path / "out"), module="cvfl.cli.server")
    vehicle = run_cli("--server", "127.0.0.1:1", "--vehicle-id", "0", module="cvfl.cli.vehicle")
    for result in (server, vehicle):
        line = one_line_error(result, ExitCode.USAGE)
        assert "cvfl certs" in line and "--insecure" in line


def test_a_revoked_vehicle_is_cut_off_at_sighup_and_cannot_rejoin(tmp_path):
    config = blobs_config("network.grace_s=5", "network.reconnect_s=5", vehicles=3, rounds=6, seed=4)
    with CvflServer(config, tmp_path) as server:
        vehicles = [server.start_vehicle(vehicle_id=k, log_name=f"v{k}.log") for k in range(3)]
        revoke_mid_run(server, 1)
        assert vehicles[1].wait(timeout=30) == ExitCode.IDENTITY
        assert "revoked" in (tmp_path / "v1.log").read_text().strip().splitlines()[-1]
        assert vehicles[0].wait(timeout=30) == 0 and vehicles[2].wait(timeout=30) == 0


def test_a_crl_rewritten_without_a_signal_cuts_a_member_off_in_the_round_it_is_planned(tmp_path):
    """No SIGHUP to anyone, and the heads' own CRL files never change: the server sees the new crl.pem within a
    second, ends the member's session and refuses its next call; its head, told by the server, leaves its update
    out of that very round. A corrupt crl.pem then is refused in one line by everyone watching it: the
    revocation stays."""
    config = blobs_config(
        "network.grace_s=5",
        "network.reconnect_s=5",
        "network.time_scale=2",
        scenario="parking-lot",
        vehicles=6,
        rounds=4,
        seed=4,
    )
    with CvflServer(config, tmp_path) as server:
        stale = tmp_path / "stale-crl.pem"  # what every vehicle but 0 reads as its own CRL: the list at start
        stale.write_bytes((server.tls_dir / "crl.pem").read_bytes())
        vehicles = {
            k: server.start_vehicle(*(() if k == 0 else ("--tls-crl", str(stale))), vehicle_id=k, log_name=f"v{k}.log")
            for k in range(6)
        }
        while server.next("round")["metrics"]["round"] < 1:
            pass
        plan = server.next("plan")  # round 2: its instructions are going out now
        member, head = next((v, h) for v, role, h in plan["vehicles"] if role == "member" and h != 0)
        pki.revoke(server.tls_dir, member)  # rewrites crl.pem; no process is signalled
        metrics = server.next("round")["metrics"]
        assert metrics["round"] == 2
        uploads = dict((sender, contributors) for sender, contributors in metrics["uploads"])
        assert member not in {c for contributors in uploads.values() for c in contributors}
        assert head in uploads  # the head's own update and its other members' still count
        assert vehicles[member].wait(timeout=30) == ExitCode.IDENTITY
        assert "revoked" in (tmp_path / f"v{member}.log").read_text().strip().splitlines()[-1]
        (server.tls_dir / ".crl.tmp").write_text("-----BEGIN X509 CRL-----\ngarbage\n")
        (server.tls_dir / ".crl.tmp").replace(server.tls_dir / "crl.pem")
        for log in (server.log, tmp_path / "v0.log"):
            _wait_for_line(log, "revocation list not reloaded (the 1 revocation(s) in force stay)")
        assert "Traceback" not in server.log.read_text()
        mec = rpc.MecStub(_client(server.address, _as_vehicle(server, member)))
        refused = _refusal(
            lambda: mec.Join(
                pb.JoinRequest(protocol_version=PROTOCOL_VERSION, vehicle_id=member, v2v_address="127.0.0.1:1"),
                timeout=10,
            )
        )
        assert (refused.code(), refused.details()) == (DENIED, "not authorized: the certificate is revoked")
        run_goes_on_without(server, member, after_round=1)


def _wait_for_line(log, text: str, timeout_s: float = 10.0) -> None:
    """Wait until ``log`` has exactly one line holding ``text``, that line of one line's length."""
    deadline = time.monotonic() + timeout_s
    while not (lines := [line for line in log.read_text().splitlines() if text in line]):
        assert time.monotonic() < deadline, f"no line {text!r} in {log}"
        time.sleep(0.1)
    assert len(lines) == 1, lines


def test_a_revoked_certificate_cannot_join(tmp_path):
    config = blobs_config(vehicles=2, rounds=1)
    with CvflServer(config, tmp_path) as server:
        server.process.send_signal(signal.SIGHUP)  # nothing revoked yet: the reload changes nothing
        pki.revoke(server.tls_dir, 0)
        server.process.send_signal(signal.SIGHUP)
        time.sleep(0.5)
        vehicle = server.start_vehicle(vehicle_id=0, log_name="v0.log")
        assert vehicle.wait(timeout=120) == ExitCode.IDENTITY
        assert "PERMISSION_DENIED" in (tmp_path / "v0.log").read_text()


def test_a_run_below_its_quorum_ends_non_zero_and_says_so(tmp_path):
    config = blobs_config("network.grace_s=3", "network.quorum=0.6", vehicles=3, rounds=6, seed=2)
    with CvflServer(config, tmp_path) as server:
        vehicles = [server.start_vehicle(vehicle_id=k) for k in range(3)]
        while server.next("round")["metrics"]["round"] < 1:
            pass
        for victim in vehicles[:2]:
            victim.send_signal(signal.SIGKILL)
        assert server.process.wait(timeout=120) == ExitCode.QUORUM_LOST
        assert "quorum lost" in server.log.read_text().strip().splitlines()[-1]
        import json

        summary = json.loads((server.out / "summary.json").read_text())
        assert summary["status"] == "quorum lost"
        assert (summary["vehicles_requested"], summary["vehicles_joined"]) == (3, 3)
        assert summary["rounds"] == len(server.metrics()) >= 1


def test_a_vehicle_checks_the_protocol_version_of_the_servers_reply(tmp_path):
    """A server speaking protocol v2: the vehicle stops with one line instead of following it."""

    def join(raw, context):
        return pb.JoinReply(
            protocol_version=PROTOCOL_VERSION + 1, config_toml="", num_parameters=4, vehicle_id=0
        ).SerializeToString()

    fake = grpc.server(
        ThreadPoolExecutor(2),
        handlers=[
            grpc.method_handlers_generic_handler("cvfl.v1.Mec", {"Join": grpc.unary_unary_rpc_method_handler(join)})
        ],
    )
    port = fake.add_insecure_port("127.0.0.1:0")
    fake.start()
    try:
        result = run_cli("--server", f"127.0.0.1:{port}", "--vehicle-id", "0", "--insecure", module="cvfl.cli.vehicle")
        assert f"protocol v{PROTOCOL_VERSION + 1}" in one_line_error(result, ExitCode.PROTOCOL)
    finally:
        fake.stop(None)


def test_refusals_between_fleet_vehicles_carry_no_run_state(tmp_path):
    """A fleet vehicle that is not a member of a head's cluster learns neither the round nor the members."""
    pki.create(tmp_path, 4)
    service = HeadService(0, 4, LIMIT, plan_wait_s=0.2, gate=Gate(tls=True, max_call_s=10))
    service.begin(
        7,
        pb.Plan(
            role="head",
            model_version=0,
            members=[pb.MemberSlot(vehicle_id=1, arrival_s=1.0, deadline_s=2.0, num_samples=123)],
        ),
    )
    head, port = aio.serve(
        service.handlers(), "127.0.0.1:0", server_options(LIMIT, 64), Tls.load(pki.vehicle_files(tmp_path, 0))
    )
    try:
        stranger = rpc.V2VStub(
            _client(f"127.0.0.1:{port}", Tls.load(pki.vehicle_files(tmp_path, 3)), host_name=pki.vehicle_host_name(0))
        )
        for round_index in (6, 7, 8):
            error = _refusal(
                lambda: stranger.Submit(update_chunks(_header(3, round_index), np.zeros(4, np.float32)), timeout=5)
            )
            assert error.code() == DENIED
            assert "7" not in error.details() and "1," not in error.details() and "123" not in error.details()
        assert service.losses == {}
    finally:
        head.stop(None)


def test_an_update_stream_that_never_sends_is_cancelled(tmp_path):
    pki.create(tmp_path, 2)
    service = HeadService(0, 4, LIMIT, plan_wait_s=0.2, gate=Gate(tls=True, max_call_s=30))
    head, port = aio.serve(
        service.handlers(), "127.0.0.1:0", server_options(LIMIT, 64), Tls.load(pki.vehicle_files(tmp_path, 0))
    )
    never = threading.Event()

    def silent():
        never.wait(60)
        yield from ()

    try:
        stub = rpc.V2VStub(
            _client(f"127.0.0.1:{port}", Tls.load(pki.vehicle_files(tmp_path, 1)), host_name=pki.vehicle_host_name(0))
        )
        started = time.monotonic()
        error = _refusal(lambda: stub.Submit(silent(), timeout=60))
        assert error.code() == grpc.StatusCode.DEADLINE_EXCEEDED
        assert time.monotonic() - started < 20  # the first-message deadline (10 s), not the caller's 60 s
    finally:
        never.set()
        head.stop(None)
