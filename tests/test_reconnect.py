"""A client channel tries to connect again at least every ``RECONNECT_MAX_S``, not gRPC's 120 s.

A vehicle started before its server (a compose replica, a pod whose server is not
scheduled yet) keeps trying; with gRPC's default backoff (1 s × 1.6ⁿ ± 20 %, up to
120 s) it waits longer and longer, and joins up to minutes after the server listens.
Counted, not timed: a listener that refuses every connection counts the attempts of
one call waiting for a connection.
"""

from __future__ import annotations

import socket
import threading
import time

import grpc
import pytest

from cvfl.transport.wire import RECONNECT_MAX_S, channel_options

WINDOW_S = 60


def _attempts(options: list, window_s: float) -> int:
    """Return how many connections a waiting call's channel opens to a listener that closes each at once."""
    count, stop = [0], threading.Event()
    with socket.socket() as listener:
        listener.bind(("127.0.0.1", 0))
        listener.listen(64)
        listener.settimeout(0.2)

        def accept() -> None:
            while not stop.is_set():
                try:
                    connection, _ = listener.accept()
                except TimeoutError:
                    continue
                count[0] += 1
                connection.close()

        thread = threading.Thread(target=accept, daemon=True)
        thread.start()
        with grpc.insecure_channel(f"127.0.0.1:{listener.getsockname()[1]}", options=options) as channel:
            call = channel.unary_unary("/cvfl.v1.Mec/Nothing")
            start = time.monotonic()
            with pytest.raises(grpc.RpcError) as refused:
                call(b"", timeout=window_s, wait_for_ready=True)
            assert refused.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED
            assert time.monotonic() - start >= window_s - 1
        stop.set()
        thread.join()
    return count[0]


@pytest.mark.slow
@pytest.mark.waits  # a 60 s window of a waiting call: no CPU to speak of
def test_a_refused_client_keeps_trying_at_least_every_reconnect_cap():
    # gRPC's default, at its quickest (−20 % each), tries 9 times in 60 s; ours, at its slowest (+20 %), 12 times
    assert _attempts(channel_options(1024), WINDOW_S) >= WINDOW_S / (1.2 * RECONNECT_MAX_S) + 1
