"""No call slot before identity: calls whose request never comes, from peers the run does not admit, hold nothing.

The attack of issue 24: with the certificate of an enrolled vehicle that is not in the
fleet (or a revoked one), 64 Join calls and 64 Session streams that never send their
first message held gRPC's one pool of concurrent calls, and the honest vehicles were
refused ``RESOURCE_EXHAUSTED`` on every round. Now the gate judges the caller before the
call may wait for its message, and every call's first message has a deadline.
"""

from __future__ import annotations

import signal
import threading
import time

import grpc
import pytest

from cvfl.common import aio, pki
from cvfl.common.guard import CALLS_PER_CALLER, SESSIONS_PER_CALLER, Gate, in_fleet
from cvfl.common.tls import Tls, open_channel
from cvfl.common.wire import PROTOCOL_VERSION, channel_options, server_options
from cvfl.server.service import RemoteFleet, serve
from cvfl.simulation import run_simulation
from cvfl.v1 import cvfl_pb2 as pb
from cvfl.v1 import cvfl_pb2_grpc as rpc
from cvfl.vehicle.v2v import HeadService
from tests.conftest import CvflServer, assert_same_metrics, blobs_config

LIMIT = 4 * 1024 * 1024
C = grpc.StatusCode
HELD = 64  # never-sending calls of each kind, as in the attack


class Silent:
    """``HELD`` Join calls and ``HELD`` Session streams from one certificate, each of which never sends its first
    message; each one the server ends is opened again (after ``pause_s``) until :meth:`stop`."""

    def __init__(self, address: str, tls: Tls, pause_s: float = 0.5) -> None:
        self.pause_s = pause_s
        self.stop_event = threading.Event()
        self.ended: list[tuple[grpc.StatusCode, str]] = []  # how the server ended each call
        self._lock = threading.Lock()
        self._channels = [open_channel(address, tls, channel_options(LIMIT)) for _ in range(4)]
        self._threads = [threading.Thread(target=self._hold, args=(kind, self._channels[i % 4]), daemon=True)
                         for i in range(HELD) for kind in ("Join", "Session")]

    def _never(self):
        self.stop_event.wait()
        yield from ()

    def _hold(self, method: str, channel: grpc.Channel) -> None:
        path = f"/cvfl.v1.Mec/{method}"
        while not self.stop_event.is_set():
            try:
                if method == "Join":  # a unary call on the wire, whose one message never comes
                    channel.stream_unary(path)(self._never(), timeout=120)
                else:
                    next(channel.stream_stream(path)(self._never(), timeout=120))
            except grpc.RpcError as exc:
                with self._lock:
                    self.ended.append((exc.code(), exc.details() or ""))
            self.stop_event.wait(self.pause_s)

    def __enter__(self) -> Silent:
        for thread in self._threads:
            thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop_event.set()
        for channel in self._channels:
            channel.close()


def _honest_logs(server: CvflServer) -> str:
    return "".join(path.read_text() for path in server.directory.glob("honest-*.log"))


@pytest.mark.slow
@pytest.mark.parametrize("who", ["spare", "revoked"])
def test_never_sending_calls_from_a_peer_not_in_the_run_cost_the_honest_run_nothing(tmp_path, who):
    config = blobs_config("network.grace_s=8", vehicles=3, rounds=3, seed=7)
    simulated, _ = run_simulation(config)
    with CvflServer(config, tmp_path) as server:
        (attacker_id,) = pki.add(server.tls_dir, 1)  # enrolled in the run's CA, not one of its vehicles
        if who == "revoked":
            pki.revoke(server.tls_dir, attacker_id)
            server.process.send_signal(signal.SIGHUP)
            time.sleep(0.5)
        attacker = Tls.load(pki.vehicle_files(server.tls_dir, attacker_id))
        with Silent(server.address, attacker) as silent:
            time.sleep(1.0)  # the attack is on before the first vehicle comes
            for k in range(config.run.vehicles):
                server.start_vehicle(vehicle_id=k, log_name=f"honest-{k}.log")
            summary = server.next("done")["summary"]
            ended = list(silent.ended)  # while the server served (after it, calls end UNAVAILABLE or CANCELLED)
            assert server.process.wait(timeout=120) == 0
        assert all(v.wait(timeout=30) == 0 for v in server.vehicles)
        assert summary["vehicles_joined"] == 3 and summary["vehicles_lost"] == 0
        metrics = server.metrics()
        assert all(m["n_participants"] for m in metrics), [m["n_participants"] for m in metrics]
        assert_same_metrics(metrics, simulated)  # every round's participants and metrics as in-process
        assert "RESOURCE_EXHAUSTED" not in _honest_logs(server)  # no honest call was refused for capacity
        assert "Concurrent RPC limit" not in server.log.read_text()
        # every attacking call was refused at once, not held until its deadline
        expected = "not authorized: the certificate is revoked" if who == "revoked" else "not authorized"
        assert len(ended) > 2 * HELD and set(ended) == {(C.PERMISSION_DENIED, expected)}


def _mec(tmp_path, vehicles: int = 2, first_message_s: float = 1.0):
    pki.create(tmp_path, vehicles + 1)  # vehicle `vehicles`: enrolled, not in the run
    fleet = RemoteFleet("", 4, 3, vehicles=vehicles, grace_s=30.0, max_message_bytes=LIMIT,
                        gate=Gate(tls=True, max_call_s=30.0, first_message_s=first_message_s))
    server, port = serve(fleet, "127.0.0.1:0", LIMIT, Tls.load(pki.server_files(tmp_path)))
    return fleet, server, f"127.0.0.1:{port}"


def _channel(tmp_path, address: str, vehicle_id: int, host_name: str | None = None) -> grpc.Channel:
    return open_channel(address, Tls.load(pki.vehicle_files(tmp_path, vehicle_id)), channel_options(LIMIT),
                        host_name=host_name)


def _join(channel: grpc.Channel, vehicle_id: int) -> pb.JoinReply:
    return rpc.MecStub(channel).Join(pb.JoinRequest(protocol_version=PROTOCOL_VERSION, vehicle_id=vehicle_id,
                                                    v2v_address="127.0.0.1:1"), timeout=10)


def _ended(call) -> tuple[grpc.StatusCode, float]:
    started = time.monotonic()
    with pytest.raises(grpc.RpcError) as info:
        call()
    return info.value.code(), time.monotonic() - started


def test_a_call_whose_first_message_never_comes_ends_at_the_deadline_and_frees_its_slot(tmp_path):
    fleet, server, address = _mec(tmp_path, first_message_s=1.0)
    never = threading.Event()

    def silent():
        never.wait(60)
        yield from ()

    try:
        channel = _channel(tmp_path, address, 0)
        _join(channel, 0)  # vehicle 0 joined: every method is open to it
        for method, kind in [("Join", "stream_unary"), ("ReportFeedback", "stream_unary"),
                             ("Upload", "stream_unary"), ("FetchModel", "stream_stream"),
                             ("Subscribe", "stream_stream"), ("Session", "stream_stream")]:
            call = getattr(channel, kind)(f"/cvfl.v1.Mec/{method}")
            code, took_s = _ended((lambda: call(silent(), timeout=30)) if kind == "stream_unary"
                                  else (lambda: next(call(silent(), timeout=30))))
            assert code == C.DEADLINE_EXCEEDED, method
            assert 0.9 < took_s < 5.0, (method, took_s)  # the first-message deadline, not the caller's 30 s
        assert fleet.gate.open_calls() == 0  # every slot freed
    finally:
        never.set()
        server.stop(None)


def test_a_fleet_vehicle_holds_its_own_budget_only_and_others_are_refused_before_they_wait(tmp_path):
    fleet, server, address = _mec(tmp_path, vehicles=2, first_message_s=20.0)
    never = threading.Event()
    held: list[grpc.Future] = []

    def silent():
        never.wait(60)
        yield from ()

    try:
        greedy = _channel(tmp_path, address, 0)
        _join(greedy, 0)
        joins = [greedy.stream_unary("/cvfl.v1.Mec/Join").future(silent(), timeout=30) for _ in range(HELD)]
        sessions = [greedy.stream_stream("/cvfl.v1.Mec/Session")(silent(), timeout=30) for _ in range(HELD)]
        held += joins + sessions
        deadline = time.monotonic() + 10
        while sum(f.done() for f in held) < 2 * HELD - CALLS_PER_CALLER - SESSIONS_PER_CALLER \
                and time.monotonic() < deadline:
            time.sleep(0.05)
        refused = [f for f in held if f.done()]
        assert len(refused) == 2 * HELD - CALLS_PER_CALLER - SESSIONS_PER_CALLER  # the rest wait, in its budget
        assert {f.code() for f in refused} == {C.RESOURCE_EXHAUSTED}
        assert fleet.gate.open_calls() == CALLS_PER_CALLER + SESSIONS_PER_CALLER
        # meanwhile the other vehicle is served; a spare certificate, and one naming no joined vehicle, hold nothing
        assert _join(_channel(tmp_path, address, 1), 1).vehicle_id == 1
        spare = _channel(tmp_path, address, 2)
        for method in ("Join", "Session"):
            call = spare.stream_stream(f"/cvfl.v1.Mec/{method}")
            code, took_s = _ended(lambda: next(call(silent(), timeout=30)))
            assert (code, took_s < 2.0) == (C.PERMISSION_DENIED, True), method
        fleet.links.pop(1)  # as if vehicle 1 had never joined: only Join is open to it
        code, _ = _ended(lambda: next(_channel(tmp_path, address, 1).stream_stream("/cvfl.v1.Mec/FetchModel")(
            silent(), timeout=30)))
        assert code == C.PERMISSION_DENIED
        assert fleet.gate.open_calls() == CALLS_PER_CALLER + SESSIONS_PER_CALLER
    finally:
        never.set()
        for call in held:
            call.cancel()
        server.stop(None)


def test_a_head_refuses_a_vehicle_not_in_the_run_before_its_update_stream_waits(tmp_path):
    pki.create(tmp_path, 4)  # the run has vehicles 0..2; vehicle 3 is enrolled, not in it
    gate = Gate(tls=True, max_call_s=30, admission=in_fleet(3), max_calls=64, first_message_s=1.0)
    service = HeadService(0, 4, LIMIT, plan_wait_s=0.2, gate=gate)
    head, port = aio.serve(service.handlers(), "127.0.0.1:0", server_options(LIMIT, 64),
                           Tls.load(pki.vehicle_files(tmp_path, 0)))
    never = threading.Event()

    def silent():
        never.wait(60)
        yield from ()

    try:
        def submit(vehicle_id: int):
            channel = _channel(tmp_path, f"127.0.0.1:{port}", vehicle_id, host_name=pki.vehicle_host_name(0))
            return lambda: rpc.V2VStub(channel).Submit(silent(), timeout=30)

        code, took_s = _ended(submit(3))
        assert code == C.PERMISSION_DENIED and took_s < 0.9  # before any wait for its header
        code, took_s = _ended(submit(1))
        assert code == C.DEADLINE_EXCEEDED and 0.9 < took_s < 5.0  # a fleet vehicle: its header's deadline
        assert gate.open_calls() == 0 and service.losses == {}
    finally:
        never.set()
        head.stop(None)
