"""Keepalive drops a silent peer when :func:`cvfl.transport.wire.channel_options` says it does.

Issue 24: the docstring said 20 s, a stopped vehicle was dropped after 45–70 s: gRPC core
waits for a keepalive ping's acknowledgement for ``grpc.http2.ping_timeout_ms`` (60 s by
default), not for ``grpc.keepalive_timeout_ms``. Measured on real processes: a vehicle
whose session is open is stopped (SIGSTOP: its kernel still holds the connection, only
its pings go unanswered), and the server's log says when it let the session go.
"""

from __future__ import annotations

import signal
import time

import pytest

from cvfl.transport.wire import KEEPALIVE_S, KEEPALIVE_TIMEOUT_S
from tests.conftest import CvflServer, blobs_config


@pytest.mark.slow
@pytest.mark.waits  # two processes, then up to KEEPALIVE_S + KEEPALIVE_TIMEOUT_S of a stopped vehicle's silence
def test_a_stopped_vehicle_is_dropped_within_keepalive_time_and_timeout(tmp_path):
    config = blobs_config(vehicles=2)  # the server waits for the second vehicle: no round interferes
    with CvflServer(config, tmp_path) as server:
        vehicle = server.start_vehicle(vehicle_id=0)
        server.next("joined")
        time.sleep(1.0)  # the session is open and quiet
        stopped = time.monotonic()
        vehicle.send_signal(signal.SIGSTOP)
        try:
            window_s = KEEPALIVE_S + KEEPALIVE_TIMEOUT_S
            while "vehicle 0 disconnected" not in server.log.read_text():
                assert time.monotonic() - stopped < window_s + 15, "the silent vehicle outlived its keepalive"
                time.sleep(0.2)
            dropped_s = time.monotonic() - stopped
        finally:
            vehicle.kill()
        # an unanswered ping ends it: after one keepalive timeout at least, and by time + timeout (slack for load)
        assert KEEPALIVE_TIMEOUT_S - 1 < dropped_s < window_s + 5, dropped_s
