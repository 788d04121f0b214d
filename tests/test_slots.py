"""No call slot before identity: calls whose request never comes, from peers the run does not admit, hold nothing.

The attack of issue 24: with the certificate of an enrolled vehicle that is not in the
fleet (or a revoked one), 64 Join calls and 64 Session streams that never send their
first message held gRPC's one pool of concurrent calls, and the honest vehicles were
refused ``RESOURCE_EXHAUSTED`` on every round. Now the gate judges the caller before the
call may wait for its message, and every call's first message has a deadline.
"""

from __future__ import annotations

import os
import re
import signal
import socket
import threading
import time
from collections.abc import Callable, Sequence
from contextlib import ExitStack
from pathlib import Path

import grpc
import pytest

from cvfl.server.service import RemoteFleet, serve
from cvfl.simulation import run_simulation
from cvfl.transport import aio, pki, wire
from cvfl.transport.guard import CALLS_PER_CALLER, SESSIONS_PER_CALLER, Gate, fleet_connections, in_fleet
from cvfl.transport.tls import Tls, open_channel
from cvfl.transport.wire import HANDSHAKE_S, PROTOCOL_VERSION, channel_options, server_options
from cvfl.v1 import cvfl_pb2 as pb
from cvfl.v1 import cvfl_pb2_grpc as rpc
from cvfl.vehicle.v2v import HeadService
from tests.conftest import CvflServer, assert_same_metrics, blobs_config

LIMIT = 4 * 1024 * 1024
C = grpc.StatusCode
HELD = 64  # never-sending calls of each kind, as in the attack


STREAMING = frozenset({"Subscribe", "Session", "FetchModel"})
"""Methods whose replies stream (the caller reads one); the others are unary on the wire (a request stream)."""


class Silent:
    """``held`` calls of each ``(channel, method path)`` target, each of which never sends its first message; each
    one the server ends is opened again (after ``pause_s``) until :meth:`stop`. The targets' channels are closed then.
    """

    def __init__(self, targets: Sequence[tuple[grpc.Channel, str]], held: int = HELD, pause_s: float = 0.5) -> None:
        self.pause_s = pause_s
        self.stop_event = threading.Event()
        self.ended: list[tuple[str, grpc.StatusCode, str]] = []  # how the server ended each call, by method
        self._lock = threading.Lock()
        self._open: set[threading.Event] = set()  # the request streams of the calls in flight
        self._channels = list({id(channel): channel for channel, _ in targets}.values())
        self._threads = [
            threading.Thread(target=self._hold, args=target, daemon=True) for target in targets for _ in range(held)
        ]

    def _never(self, ended: threading.Event):
        ended.wait()  # the call's end (or :meth:`stop`) closes its request stream, so it is not left half-open
        yield from ()

    def _hold(self, channel: grpc.Channel, path: str) -> None:
        method = path.rsplit("/", 1)[1]
        while not self.stop_event.is_set():
            ended = threading.Event()
            with self._lock:
                self._open.add(ended)
            try:
                if method in STREAMING:
                    next(channel.stream_stream(path)(self._never(ended), timeout=120))
                else:  # a unary call on the wire, whose one message never comes
                    channel.stream_unary(path)(self._never(ended), timeout=120)
            except grpc.RpcError as exc:
                with self._lock:
                    self.ended.append((method, exc.code(), exc.details() or ""))
            except ValueError:  # its channel was closed: the flood is over
                return
            with self._lock:
                self._open.discard(ended)
            ended.set()
            self.stop_event.wait(self.pause_s)

    def __enter__(self) -> Silent:
        for thread in self._threads:
            thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop_event.set()
        with self._lock:
            for ended in self._open:
                ended.set()
        for channel in self._channels:
            channel.close()


SERVED = (" cvfl.wire ", " cvfl.guard ", " cvfl.v2v ")
"""Loggers of the V2V service a vehicle serves: a head's refusals of others' calls, not of its own calls."""


def _past_stream_cap(code: grpc.StatusCode, detail: str) -> bool:
    """Return whether HTTP/2 reset the call (REFUSED_STREAM) past its connection's ``STREAMS_PER_CONNECTION``: the
    server counts a call it ended until its caller closes the request stream, and the flood's are closed late."""
    return code == C.UNAVAILABLE and "RST_STREAM" in detail


def _honest_logs(server: CvflServer) -> str:
    """Return what the honest vehicles logged about their own calls."""
    lines = (line for path in server.directory.glob("honest-*.log") for line in path.read_text().splitlines())
    return "\n".join(line for line in lines if not any(name in line for name in SERVED))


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
        channels = [open_channel(server.address, attacker, channel_options(LIMIT)) for _ in range(4)]
        with Silent(
            [(channel, f"/cvfl.v1.Mec/{method}") for method in ("Join", "Session") for channel in channels],
            held=HELD // len(channels),
        ) as silent:
            time.sleep(1.0)  # the attack is on before the first vehicle comes
            # the honest fleet in one process (each vehicle its own session): the attack is on the MEC alone
            server.start_vehicle(vehicle_ids=f"0-{config.run.vehicles - 1}", log_name="honest-all.log")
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
        outcomes = {(code, detail) for _, code, detail in ended if not _past_stream_cap(code, detail)}
        assert len(ended) > 2 * HELD and outcomes == {(C.PERMISSION_DENIED, expected)}


def _mec(tmp_path, vehicles: int = 2, first_message_s: float = 1.0):
    pki.create(tmp_path, vehicles + 1)  # vehicle `vehicles`: enrolled, not in the run
    fleet = RemoteFleet(
        "",
        4,
        3,
        vehicles=vehicles,
        grace_s=30.0,
        max_message_bytes=LIMIT,
        gate=Gate(tls=True, max_call_s=30.0, first_message_s=first_message_s),
    )
    server, port = serve(fleet, "127.0.0.1:0", LIMIT, Tls.load(pki.server_files(tmp_path)))
    return fleet, server, f"127.0.0.1:{port}"


def _channel(tmp_path, address: str, vehicle_id: int, host_name: str | None = None) -> grpc.Channel:
    return open_channel(
        address, Tls.load(pki.vehicle_files(tmp_path, vehicle_id)), channel_options(LIMIT), host_name=host_name
    )


def _join(channel: grpc.Channel, vehicle_id: int) -> pb.JoinReply:
    return rpc.MecStub(channel).Join(
        pb.JoinRequest(protocol_version=PROTOCOL_VERSION, vehicle_id=vehicle_id, v2v_address="127.0.0.1:1"), timeout=10
    )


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
        for method, kind in [
            ("Join", "stream_unary"),
            ("ReportFeedback", "stream_unary"),
            ("Upload", "stream_unary"),
            ("FetchModel", "stream_stream"),
            ("Subscribe", "stream_stream"),
            ("Session", "stream_stream"),
        ]:
            call = getattr(channel, kind)(f"/cvfl.v1.Mec/{method}")
            code, took_s = _ended(
                (lambda: call(silent(), timeout=30))
                if kind == "stream_unary"
                else (lambda: next(call(silent(), timeout=30)))
            )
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
        while (
            sum(f.done() for f in held) < 2 * HELD - CALLS_PER_CALLER - SESSIONS_PER_CALLER
            and time.monotonic() < deadline
        ):
            time.sleep(0.05)
        refused = [f for f in held if f.done()]
        assert len(refused) == 2 * HELD - CALLS_PER_CALLER - SESSIONS_PER_CALLER  # the rest wait, in its budget
        # by its budget, or past its connection's STREAMS_PER_CONNECTION (HTTP/2 REFUSED_STREAM, gRPC's UNAVAILABLE):
        # a refused call whose request stream the caller never closes stays open on the server until it does
        assert {f.code() for f in refused} <= {C.RESOURCE_EXHAUSTED, C.UNAVAILABLE}
        assert fleet.gate.open_calls() == CALLS_PER_CALLER + SESSIONS_PER_CALLER
        # meanwhile the other vehicle is served; a spare certificate, and one naming no joined vehicle, hold nothing
        assert _join(_channel(tmp_path, address, 1), 1).vehicle_id == 1
        spare = _channel(tmp_path, address, 2)
        for method in ("Join", "Session"):
            call = spare.stream_stream(f"/cvfl.v1.Mec/{method}")
            code, took_s = _ended(lambda: next(call(silent(), timeout=30)))
            assert (code, took_s < 2.0) == (C.PERMISSION_DENIED, True), method
        fleet.links.pop(1)  # as if vehicle 1 had never joined: only Join is open to it
        code, _ = _ended(
            lambda: next(_channel(tmp_path, address, 1).stream_stream("/cvfl.v1.Mec/FetchModel")(silent(), timeout=30))
        )
        assert code == C.PERMISSION_DENIED
        assert fleet.gate.open_calls() == CALLS_PER_CALLER + SESSIONS_PER_CALLER
    finally:
        never.set()
        for call in held:
            call.cancel()
        server.stop(None)


def _closed(connection: socket.socket) -> bool:
    try:
        return connection.recv(1) == b""
    except BlockingIOError:
        return False
    except OSError:
        return True


def test_the_mec_admits_its_fleets_connections_closes_unshaken_ones_and_reaps_idle_ones(tmp_path, monkeypatch):
    monkeypatch.setattr(wire, "HANDSHAKE_S", 2)
    monkeypatch.setattr(wire, "IDLE_CONNECTION_S", 1)
    fleet, server, address = _mec(tmp_path, vehicles=2)
    cap = fleet_connections(2)
    host, port = address.rsplit(":", 1)
    try:
        unshaken = [socket.create_connection((host, int(port))) for _ in range(cap + 5)]
        for connection in unshaken:
            connection.setblocking(False)
        time.sleep(0.5)
        assert sum(map(_closed, unshaken)) == 5  # past the cap, closed as they are accepted
        code, _ = _ended(lambda: _join(_channel(tmp_path, address, 0), 0))
        assert code == C.UNAVAILABLE  # the cap is one for all callers: while it is full, no one connects
        time.sleep(2.5)
        assert all(map(_closed, unshaken))  # no handshake within HANDSHAKE_S: closed, their room free again
        session = _channel(tmp_path, address, 0)
        _join(session, 0)
        stream = rpc.MecStub(session).Subscribe(
            pb.SubscribeRequest(protocol_version=PROTOCOL_VERSION, vehicle_id=0), timeout=30
        )
        idle = _channel(tmp_path, address, 1)
        _join(idle, 1)
        states: dict[str, list[grpc.ChannelConnectivity]] = {"session": [], "idle": []}
        session.subscribe(states["session"].append)
        idle.subscribe(states["idle"].append)
        time.sleep(3.0)  # past IDLE_CONNECTION_S
        assert states["idle"][-1] == grpc.ChannelConnectivity.IDLE  # sent away (GOAWAY): it held no call
        assert states["session"] == [grpc.ChannelConnectivity.READY]  # a session is never idle
        assert 0 in fleet._live
        assert _join(idle, 1).vehicle_id == 1  # a reaped connection's next call connects again
        stream.cancel()
        for connection in unshaken:
            connection.close()
    finally:
        server.stop(None)


def test_a_head_refuses_a_vehicle_not_in_the_run_before_its_update_stream_waits(tmp_path):
    pki.create(tmp_path, 4)  # the run has vehicles 0..2; vehicle 3 is enrolled, not in it
    gate = Gate(tls=True, max_call_s=30, admission=in_fleet(3), max_calls=64, first_message_s=1.0)
    service = HeadService(0, 4, LIMIT, plan_wait_s=0.2, gate=gate)
    head, port = aio.serve(
        service.handlers(), "127.0.0.1:0", server_options(LIMIT, 64), Tls.load(pki.vehicle_files(tmp_path, 0))
    )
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


# -- the flood: never-completing calls from every kind of peer, on every RPC of both services --------------------

MEC_METHODS = [f"/cvfl.v1.Mec/{m}" for m in ("Join", "Subscribe", "Session", "FetchModel", "ReportFeedback", "Upload")]
SUBMIT = "/cvfl.v1.V2V/Submit"
OUTSIDERS = ("other CA", "no certificate", "spare", "revoked")
"""Peers the run does not admit: strangers (a certificate of another CA, none at all), an enrolled vehicle not in
the fleet, a revoked one."""


class Usage:
    """Samples a process's resident memory (KiB) and open descriptors every ``every_s``, by the phase set now."""

    def __init__(self, pid: int, every_s: float = 0.2) -> None:
        self.phase = "before"
        self.samples: dict[str, list[tuple[int, int]]] = {}
        self._pid, self._every_s, self._stop = pid, every_s, threading.Event()
        self._thread = threading.Thread(target=self._sample, daemon=True)
        self._thread.start()

    def _sample(self) -> None:
        while not self._stop.wait(self._every_s):
            try:
                status = Path(f"/proc/{self._pid}/status").read_text()
                fds = len(os.listdir(f"/proc/{self._pid}/fd"))
            except FileNotFoundError:
                return  # the process is gone
            rss = [line.split()[1] for line in status.splitlines() if line.startswith("VmRSS:")]
            if not rss:
                return  # it has exited (a zombie has no memory)
            rss_kib = int(rss[0])
            self.samples.setdefault(self.phase, []).append((rss_kib, fds))

    def peak(self, phase: str) -> tuple[int, int]:
        """Return the largest (RSS KiB, fds) sampled in ``phase``."""
        rss, fds = zip(*self.samples[phase])
        return max(rss), max(fds)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)


class Unshaken:
    """``count`` TCP connections that never begin their TLS handshake; each the server closes is opened again.
    ``lifetimes_s`` says how long the server kept each."""

    def __init__(self, address: str, count: int) -> None:
        host, port = address.rsplit(":", 1)
        self._target = (host, int(port))
        self._stop = threading.Event()
        self._sockets = [self._open() for _ in range(count)]
        self.lifetimes_s: list[float] = []
        self._thread = threading.Thread(target=self._watch, daemon=True)

    def _open(self) -> tuple[socket.socket, float]:
        connection = socket.create_connection(self._target)
        connection.setblocking(False)
        return connection, time.monotonic()

    def _watch(self) -> None:
        while not self._stop.wait(0.1):
            for i, (connection, opened) in enumerate(self._sockets):
                try:
                    closed = connection.recv(1) == b""
                except BlockingIOError:
                    closed = False
                except OSError:
                    closed = True
                if closed:
                    self.lifetimes_s.append(time.monotonic() - opened)
                    connection.close()
                    try:
                        self._sockets[i] = self._open()
                    except ConnectionRefusedError:
                        return  # the server has stopped

    def __enter__(self) -> Unshaken:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        for connection, _ in self._sockets:
            connection.close()


def _peer_channels(
    tls_dir: Path, other_ca: Path, spare: int, revoked: int, member: int
) -> dict[str, Callable[..., grpc.Channel]]:
    """Return, by kind of peer, how it opens a channel to ``(address, host_name=None)`` (verifying the server)."""
    ca = pki.vehicle_files(tls_dir, 0).read()[0]
    _, stranger_cert, stranger_key = pki.vehicle_files(other_ca, 0).read()

    def anonymous(address: str, host_name: str | None = None) -> grpc.Channel:
        override = [("grpc.ssl_target_name_override", host_name)] if host_name else []
        return grpc.secure_channel(
            address,
            grpc.ssl_channel_credentials(root_certificates=ca),
            options=[*channel_options(LIMIT), ("grpc.use_local_subchannel_pool", 1), *override],
        )

    def with_tls(tls: Tls) -> Callable[..., grpc.Channel]:
        return lambda address, host_name=None: open_channel(address, tls, channel_options(LIMIT), host_name=host_name)

    return {
        "other CA": with_tls(Tls(ca, stranger_cert, stranger_key)),
        "no certificate": anonymous,
        "spare": with_tls(Tls.load(pki.vehicle_files(tls_dir, spare))),
        "revoked": with_tls(Tls.load(pki.vehicle_files(tls_dir, revoked))),
        "member": with_tls(Tls.load(pki.vehicle_files(tls_dir, member))),
    }


def _v2v_addresses(server: CvflServer) -> dict[int, str]:
    """Return {vehicle: its V2V address} of the vehicles that joined, from the server's log."""
    found = re.findall(r"vehicle (\d+) joined \(V2V at (\S+)\)", server.log.read_text())
    return {int(k): address for k, address in found}


def _codes(ended: list[tuple[str, grpc.StatusCode, str]]) -> dict[str, set[grpc.StatusCode]]:
    """Return {method: how the server ended its calls}, leaving out the resets past a connection's stream cap."""
    by_method: dict[str, set[grpc.StatusCode]] = {}
    for method, code, detail in ended:
        if not _past_stream_cap(code, detail):
            by_method.setdefault(method, set()).add(code)
    return by_method


FILES_SLACK = 16  # descriptors a run opens besides its connections (its outputs, checkpoints, the data set)
RSS_MARGIN_KIB = 64 * 1024  # what the flood may add to the server's memory (docs/security.md)
FLOOD_HELD = 2  # never-sending calls of each kind of peer on each method it floods, at once
FIRST_MESSAGE_S = 2.0


@pytest.mark.slow
def test_a_flood_of_never_completing_calls_from_every_kind_of_peer_costs_the_honest_run_nothing(tmp_path):
    """Strangers, a spare and a revoked certificate flood every RPC of the MEC and every head's Submit for the
    whole run, TCP connections that never handshake sit on the MEC's port, and an enrolled member of the fleet
    (the last, before its own process starts) floods both services: the MEC's memory and descriptors stay within
    the bounds of docs/security.md, and the honest run equals ``cvfl simulate``."""
    config = blobs_config(
        "network.grace_s=8", f"network.first_message_s={FIRST_MESSAGE_S}", vehicles=5, rounds=5, seed=2
    )  # a member in every round: heads take honest uploads under the flood
    member = config.run.vehicles - 1  # the enrolled member that floods, before its own process starts
    simulated, _ = run_simulation(config)
    pki.create(tmp_path / "other-ca", 1)
    with CvflServer(config, tmp_path) as server:
        spare, revoked = pki.add(server.tls_dir, 2)
        pki.revoke(server.tls_dir, revoked)
        server.process.send_signal(signal.SIGHUP)
        peers = _peer_channels(server.tls_dir, tmp_path / "other-ca", spare, revoked, member)
        usage = Usage(server.process.pid)
        time.sleep(1.0)
        usage.phase = "during"
        with ExitStack() as flood:
            mec = {
                kind: flood.enter_context(
                    Silent([(peers[kind](server.address), m) for m in MEC_METHODS], held=FLOOD_HELD)
                )
                for kind in OUTSIDERS
            }
            unshaken = flood.enter_context(Unshaken(server.address, 4))
            for k in range(member):
                server.start_vehicle(vehicle_id=k, log_name=f"honest-{k}.log")
            for _ in range(member):
                server.next("joined")
            heads = _v2v_addresses(server)
            submit = {
                kind: flood.enter_context(
                    Silent(
                        [(peers[kind](address, pki.vehicle_host_name(k)), SUBMIT) for k, address in heads.items()],
                        held=FLOOD_HELD,
                    )
                )
                for kind in OUTSIDERS
            }
            # the member joins (so every MEC method admits it) and floods both services with never-sending calls
            member_mec = peers["member"](server.address)
            _join(member_mec, member)
            with Silent(
                [(member_mec, m) for m in MEC_METHODS]
                + [(peers["member"](address, pki.vehicle_host_name(k)), SUBMIT) for k, address in heads.items()],
                held=FLOOD_HELD,
            ) as flooding:
                time.sleep(3 * FIRST_MESSAGE_S + 2.0)  # its admitted calls end at their deadline, and are opened again
                member_ended = list(flooding.ended)
            server.start_vehicle(vehicle_id=member, log_name=f"honest-{member}.log")
            while server.next("round")["metrics"]["round"] < 3:
                pass
            ended = {kind: mec[kind].ended + submit[kind].ended for kind in OUTSIDERS}
            lifetimes_s = list(unshaken.lifetimes_s)
        usage.phase = "after"
        summary = server.next("done")["summary"]
        assert server.process.wait(timeout=120) == 0
        usage.stop()
        assert all(v.wait(timeout=30) == 0 for v in server.vehicles)
    assert summary["vehicles_joined"] == config.run.vehicles and summary["vehicles_lost"] == 0
    metrics = server.metrics()
    assert all(m["n_participants"] for m in metrics), [m["n_participants"] for m in metrics]
    assert_same_metrics(metrics, simulated)
    own = _honest_logs(server)  # no honest call was refused for capacity: calls, streams or connections
    assert "RESOURCE_EXHAUSTED" not in own and "UNAVAILABLE" not in own, own
    assert "at capacity" not in server.log.read_text() and "Concurrent RPC limit" not in server.log.read_text()
    # each kind of peer hit every RPC, and was refused at the handshake or by the gate, or held to the deadline
    expected = {
        "other CA": {C.UNAVAILABLE},
        "no certificate": {C.UNAVAILABLE},
        "spare": {C.PERMISSION_DENIED},
        "revoked": {C.PERMISSION_DENIED, C.UNAVAILABLE},
    }  # UNAVAILABLE: refused at the handshake
    every = {m.rsplit("/", 1)[1] for m in [*MEC_METHODS, SUBMIT]}
    for kind in OUTSIDERS:
        codes = _codes(ended[kind])
        assert set(codes) == every and all(c <= expected[kind] for c in codes.values()), (kind, codes)
    member_codes = _codes(member_ended)
    assert set(member_codes) == every, member_codes
    assert set().union(*member_codes.values()) <= {C.DEADLINE_EXCEEDED, C.RESOURCE_EXHAUSTED}
    assert C.DEADLINE_EXCEEDED in set().union(*member_codes.values())
    # network.first_message_s is the deadline of the MEC's calls and of every head's
    heads_logs = "".join(path.read_text() for path in tmp_path.glob("honest-*.log"))
    assert f"did not come within {FIRST_MESSAGE_S:g} s" in server.log.read_text()
    assert f"the first message of Submit did not come within {FIRST_MESSAGE_S:g} s" in heads_logs
    # a connection that never handshakes is closed at HANDSHAKE_S
    assert lifetimes_s and all(HANDSHAKE_S - 1 < t < HANDSHAKE_S + 5 for t in lifetimes_s), lifetimes_s
    # the bounds of docs/security.md: descriptors by the connection cap, memory by a margin over the start
    (rss_before, fds_before), (rss_during, fds_during) = usage.peak("before"), usage.peak("during")
    after = usage.samples.get("after", [])[-1:]  # (RSS KiB, fds) once the flood stopped, if sampled
    print(
        f"MEC server: VmRSS {rss_before} → {rss_during} KiB, fds {fds_before} → {fds_during}, after {after}; "
        f"handshake lifetimes {[round(t, 1) for t in lifetimes_s]}"
    )
    assert fds_during <= fds_before + fleet_connections(config.run.vehicles) + FILES_SLACK
    assert rss_during <= rss_before + RSS_MARGIN_KIB
