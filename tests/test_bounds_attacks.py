"""Peer-named fields, attacked on real processes over mutual TLS: refused at the edge, in one line that does not
echo them, at a bounded cost in memory; and a fuzzer driven by the proto against a running server and a head.

The attacks of issue 24: an enrolled vehicle that advertised a 4 MiB V2V address crashed
each of its members (the plan outgrew the message limit), and 480 refused Joins with a
4 MB address, echoed in the refusal and the log, raised the server's RSS from 416 to
1,401 MiB. Now a JoinRequest larger than any within the bounds is refused by gRPC's core
(the server's receive limit), a shorter one before it is decoded (its size) or after (its
address's host or port), and the run of the honest vehicle with that certificate equals
``cvfl simulate``.
"""

from __future__ import annotations

import re
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import grpc
import pytest
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from cvfl.simulation import run_simulation
from cvfl.transport import pki
from cvfl.transport.bounds import run_limits
from cvfl.transport.tls import Tls, open_channel
from cvfl.transport.wire import PROTOCOL_VERSION, channel_options
from cvfl.v1 import cvfl_pb2 as pb
from cvfl.v1 import cvfl_pb2_grpc as rpc
from tests.conftest import CvflServer, assert_same_metrics, blobs_config
from tests.proto_strategies import message

pytestmark = pytest.mark.slow
LIMIT = 4 * 1024 * 1024
FLOOD = 160  # refused Joins of a 4 MB address
RSS_BOUND_MIB = 100  # what a flood of refused 4 MB Joins may add to the server's RSS
FUZZ_RSS_BOUND_MIB = 200  # what 10,000 fuzzed calls may add (some of them 1 MiB chunks the server reads)


def rss_mib(pid: int) -> float:
    """Return the resident set of process ``pid`` in MiB, from /proc/PID/status."""
    status = open(f"/proc/{pid}/status").read()
    return int(re.search(r"VmRSS:\s+(\d+) kB", status).group(1)) / 1024


def _join(stub: rpc.MecStub, address: str) -> grpc.RpcError:
    with pytest.raises(grpc.RpcError) as info:
        stub.Join(pb.JoinRequest(protocol_version=PROTOCOL_VERSION, vehicle_id=2, v2v_address=address), timeout=30)
    return info.value


def test_a_vehicle_advertising_a_bad_v2v_address_is_refused_in_one_line_at_a_bounded_cost(tmp_path):
    config = blobs_config(vehicles=3, rounds=3, seed=11)
    simulated, _ = run_simulation(config)
    with CvflServer(config, tmp_path) as server:
        stub = rpc.MecStub(
            open_channel(server.address, Tls.load(pki.vehicle_files(server.tls_dir, 2)), channel_options(2 * LIMIT))
        )
        big, bad = grpc.StatusCode.RESOURCE_EXHAUSTED, grpc.StatusCode.INVALID_ARGUMENT
        attacks = {  # what it advertises: how it is refused
            "a" * (LIMIT - 64) + ":1": (big, r"SERVER: Received message larger than max \(41942\d\d vs. \d+\)"),
            f"{'h' * 300}:5000": (bad, r"JoinRequest is 3\d\d bytes; at most 295"),  # too long to be decoded
            "host.example:0": (bad, "JoinRequest: v2v_address has no port 1..65535"),
            "host.example:70000": (bad, "JoinRequest: v2v_address has no port 1..65535"),
            f"{'h' * 254}:1": (bad, "JoinRequest: v2v_address has no valid host name or IP address"),
        }
        for address, (code, said) in attacks.items():
            error = _join(stub, address)
            assert error.code() == code
            assert re.match(said, error.details()) and "\n" not in error.details() and len(error.details()) < 100
            assert "hhh" not in error.details() and "host.example" not in error.details()
        # a flood of refused Joins of a 4 MB address: the server's memory stays within the bound
        before_mib = rss_mib(server.process.pid)
        started = time.monotonic()
        with ThreadPoolExecutor(4) as pool:  # the caller's budget: 4 calls at once
            codes = list(pool.map(lambda _: _join(stub, "a" * 4_000_000 + ":1").code(), range(FLOOD)))
        flood_s = time.monotonic() - started
        after_mib = rss_mib(server.process.pid)
        assert set(codes) == {big}  # by gRPC's core: larger than any request within the bounds
        print(
            f"RSS of the server: {before_mib:.0f} MiB before {FLOOD} refused 4 MB Joins, {after_mib:.0f} MiB "
            f"after ({flood_s:.1f} s)"
        )
        assert after_mib - before_mib < RSS_BOUND_MIB
        # the honest vehicle of that certificate, and the others (one process hosting the three, each its own
        # session): the run is the in-process one
        server.start_vehicle(vehicle_ids=f"0-{config.run.vehicles - 1}")
        summary = server.next("done")["summary"]
        assert server.process.wait(timeout=120) == 0
        assert summary["vehicles_joined"] == 3 and summary["vehicles_lost"] == 0
        assert_same_metrics(server.metrics(), simulated)
        log = server.log.read_text()
        assert "aaaaaaaa" not in log and "hhhhhhhh" not in log  # the log quotes no address it refused
        assert max(map(len, log.splitlines())) < 1000


# -- the fuzzer -----------------------------------------------------------------------------

CALLS = 10_000
BATCH = 50  # calls of one example, sent at once
FUZZERS = (1, 2, 3)  # the fuzzing certificates: joined vehicles, each with a live session
MEC_METHODS = {
    "Join": ("unary", pb.JoinRequest),
    "ReportFeedback": ("unary", pb.Feedback),
    "FetchModel": ("server_stream", pb.FetchModelRequest),
    "Subscribe": ("server_stream", pb.SubscribeRequest),
    "Session": ("bidi", pb.SessionMessage),
    "Upload": ("client_stream", pb.UpdateChunk),
}


def _calls(limits) -> st.SearchStrategy:
    """Return a strategy of (service, method, fuzzer, raw requests): messages from the proto, or raw bytes."""

    def requests(message_type, kind):
        one = message(message_type.DESCRIPTOR, limits).map(lambda m: m.SerializeToString())
        one = st.one_of(one, one, one, st.binary(max_size=32))  # one in four: bytes that may not decode at all
        return (
            st.lists(one, min_size=1, max_size=1) if kind in ("unary", "server_stream") else st.lists(one, max_size=3)
        )

    methods = [
        st.tuples(st.just("Mec"), st.just(name), st.sampled_from(FUZZERS), requests(message_type, kind))
        for name, (kind, message_type) in MEC_METHODS.items()
    ]
    methods.append(
        st.tuples(
            st.just("V2V"), st.just("Submit"), st.sampled_from(FUZZERS), requests(pb.UpdateChunk, "client_stream")
        )
    )
    return st.one_of(methods)


class Session:
    """A fuzzing vehicle's own joined session: Join, then a Session stream read (and ignored) until closed."""

    def __init__(self, channel: grpc.Channel, vehicle_id: int) -> None:
        stub = rpc.MecStub(channel)
        self.reply = stub.Join(
            pb.JoinRequest(protocol_version=PROTOCOL_VERSION, vehicle_id=vehicle_id, v2v_address="127.0.0.1:1"),
            timeout=30,
        )
        self.closed = threading.Event()
        subscribe = pb.SessionMessage(
            subscribe=pb.SubscribeRequest(protocol_version=PROTOCOL_VERSION, vehicle_id=vehicle_id)
        )
        self.stream = stub.Session(self._messages(subscribe))

    def first(self) -> pb.Instruction:
        """Return the session's first instruction (once every vehicle joined), and read the rest in the background."""
        first = next(self.stream)
        threading.Thread(target=self._drain, daemon=True).start()
        return first

    def _drain(self) -> None:
        """Read the session to its end: the server ends it (or resets it) when the run or the test is over."""
        try:
            for _ in self.stream:
                pass
        except grpc.RpcError:
            pass

    def _messages(self, subscribe):
        yield subscribe
        self.closed.wait()


def _send(channels, service: str, method: str, fuzzer: int, requests: list[bytes]) -> grpc.StatusCode:
    channel = channels[(service, fuzzer)]
    kind = MEC_METHODS[method][0] if service == "Mec" else "client_stream"
    path, timeout_s = f"/cvfl.v1.{service}/{method}", 0.2 if service == "V2V" else 5.0
    try:
        if kind in ("unary", "client_stream"):
            channel.stream_unary(path)(iter(requests), timeout=timeout_s)
        else:
            for _ in channel.stream_stream(path)(iter(requests), timeout=timeout_s):
                pass
        return grpc.StatusCode.OK
    except grpc.RpcError as exc:
        return exc.code()


def test_a_fuzzer_driven_by_the_proto_gets_no_unknown_status_no_crash_and_no_growth(tmp_path):
    config = blobs_config("network.grace_s=150", vehicles=4, rounds=3, seed=3)  # Step 1 of round 1 lasts the test
    with CvflServer(config, tmp_path) as server:
        server.start_vehicle(vehicle_id=0)  # an honest vehicle: its head service is fuzzed too
        tls = {k: Tls.load(pki.vehicle_files(server.tls_dir, k)) for k in FUZZERS}
        channels = {("Mec", k): open_channel(server.address, tls[k], channel_options(2 * LIMIT)) for k in FUZZERS}
        sessions = [Session(channels[("Mec", k)], k) for k in FUZZERS]
        assert all(s.first().kind == pb.Instruction.EVALUATE for s in sessions)  # round 1's Step 1 is on
        limits = run_limits(
            config, sessions[0].reply.num_parameters, num_classes=10
        )  # the edges it aims at (blobs: 10)
        head_address = re.search(r"vehicle 0 joined \(V2V at ([\d.]+:\d+)\)", server.log.read_text()).group(1)
        for k in FUZZERS:
            channels[("V2V", k)] = open_channel(
                head_address, tls[k], channel_options(2 * LIMIT), host_name=pki.vehicle_host_name(0)
            )
        before_mib = rss_mib(server.process.pid)
        codes: dict[grpc.StatusCode, int] = {}
        pool = ThreadPoolExecutor(16)

        @settings(
            max_examples=CALLS // BATCH,
            phases=[Phase.generate],
            deadline=None,
            database=None,
            suppress_health_check=list(HealthCheck),
        )
        @given(st.lists(_calls(limits), min_size=BATCH, max_size=BATCH))
        def fuzz(batch):
            for code in pool.map(lambda call: _send(channels, *call), batch):
                codes[code] = codes.get(code, 0) + 1

        started = time.monotonic()
        fuzz()
        fuzz_s = time.monotonic() - started
        pool.shutdown()
        after_mib = rss_mib(server.process.pid)
        print(
            f"{sum(codes.values())} fuzzed calls in {fuzz_s:.0f} s: {sorted((c.name, n) for c, n in codes.items())}; "
            f"server RSS {before_mib:.0f} → {after_mib:.0f} MiB"
        )
        assert sum(codes.values()) >= CALLS
        assert grpc.StatusCode.UNKNOWN not in codes and grpc.StatusCode.INTERNAL not in codes, codes
        past_the_bounds = sum(
            n
            for c, n in codes.items()
            if c not in (grpc.StatusCode.INVALID_ARGUMENT, grpc.StatusCode.RESOURCE_EXHAUSTED)
        )
        assert past_the_bounds > CALLS // 20  # judged by the handlers: round, phase, identity (measured: 930)
        assert server.process.poll() is None and server.vehicles[0].poll() is None  # neither crashed
        assert after_mib - before_mib < FUZZ_RSS_BOUND_MIB
        assert "Traceback" not in server.log.read_text()
        for session in sessions:
            session.closed.set()
