"""The Prometheus side: the run's metrics lines as counters and gauges, and an endpoint that only reads."""

from __future__ import annotations

import http.client
import socket
import time

import pytest
from prometheus_client.parser import text_string_to_metric_families

from cvfl.core.errors import CvflError, PortBusy
from cvfl.server.monitor import LOST_CAUSES, RunMonitor, lost_by_cause
from cvfl.transport.telemetry import HTTP_CLIENT_S, HTTP_CLIENTS, Telemetry, listen_address


def line(round_index: int, **fields) -> dict:
    """A metrics.jsonl line with the fields the monitor reads (docs/outputs.md)."""
    return {
        "round": round_index,
        "n_participants": 4,
        "n_lost": 2,
        "rejected_ids": [],
        "head_rejected_ids": [],
        "test_accuracy": 0.5,
        "local_accuracy_mean": 0.4,
        "n_cluster_heads": 1,
        "n_members": 3,
        "n_model_versions": 1,
        "rb_used": 2,
        "schedule_seconds": 0.01,
        "matching_seconds": 0.02,
        "wall_seconds": 1.5,
    } | fields


def scrape(address: str, method: str = "GET", path: str = "/metrics") -> tuple[int, str]:
    host, port = address.rsplit(":", 1)
    connection = http.client.HTTPConnection(host.strip("[]"), int(port), timeout=10)
    try:
        connection.request(method, path)
        response = connection.getresponse()
        return response.status, response.read().decode()
    finally:
        connection.close()


def samples(text: str) -> dict[tuple[str, tuple], float]:
    return {
        (s.name, tuple(sorted(s.labels.items()))): s.value
        for family in text_string_to_metric_families(text)
        for s in family.samples
    }


def test_lost_causes_add_up_to_the_lines_n_lost_and_its_rejections():
    # SUMO: n_lost_trajectory of n_lost were lost on the real trajectory, n_lost_handover of those to a handover
    metrics = line(1, n_lost=7, n_lost_trajectory=3, n_lost_handover=1, rejected_ids=[4], head_rejected_ids=[5, 6])
    lost = lost_by_cause(metrics)
    assert set(lost) == set(LOST_CAUSES)
    assert lost["missed"] + lost["trajectory"] + lost["handover"] == 7
    assert (lost["trajectory"], lost["handover"]) == (2, 1)
    assert (lost["rejected_mec"], lost["rejected_head"]) == (1, 2)
    assert lost_by_cause(line(1, n_lost=2))["missed"] == 2  # analytic worlds: no mobility fields


def test_the_monitor_counts_rounds_and_keeps_the_last_rounds_gauges():
    telemetry = Telemetry()
    monitor = RunMonitor(telemetry, live_sessions=lambda: 5)
    history = [line(1), line(2, n_lost=0, test_accuracy=0.75, rejected_ids=[1]), line(3, n_participants=6)]
    for metrics in history:
        monitor.record(metrics)
    sample = telemetry.registry.get_sample_value
    assert sample("cvfl_rounds_total") == 3 and sample("cvfl_round") == 3
    assert sample("cvfl_participants") == 6 and sample("cvfl_participations_total") == 14
    assert sample("cvfl_test_accuracy") == 0.5
    assert sample("cvfl_lost_updates_total", {"cause": "missed"}) == 4
    assert sample("cvfl_lost_updates_total", {"cause": "rejected_mec"}) == 1
    assert sample("cvfl_lost_updates_total", {"cause": "handover"}) == 0  # every cause is there, at 0
    assert sample("cvfl_round_phase_seconds_count", {"phase": "round"}) == 3
    assert sample("cvfl_round_phase_seconds_sum", {"phase": "matching"}) == pytest.approx(0.06)
    assert sample("cvfl_live_sessions") == 5


def test_each_process_has_its_own_registry():
    first, second = Telemetry(), Telemetry()
    RunMonitor(first).record(line(1))
    RunMonitor(second)  # the same names again: no clash, nothing shared
    assert first.registry.get_sample_value("cvfl_rounds_total") == 1
    assert second.registry.get_sample_value("cvfl_rounds_total") == 0


@pytest.fixture
def endpoint():
    telemetry = Telemetry()
    RunMonitor(telemetry).record(line(1))
    served = telemetry.serve("0")  # a port alone: loopback, any free port
    yield served
    served.close()


def test_the_endpoint_serves_prometheus_text_on_loopback_by_default(endpoint):
    assert endpoint.host == "127.0.0.1"
    status, text = scrape(endpoint.address)
    assert status == 200
    assert samples(text)[("cvfl_rounds_total", ())] == 1


@pytest.mark.parametrize("method", ["POST", "PUT", "DELETE", "PATCH", "OPTIONS", "HEAD"])
def test_the_endpoint_has_no_write_path(endpoint, method):
    assert scrape(endpoint.address, method)[0] == 405
    assert samples(scrape(endpoint.address)[1])[("cvfl_rounds_total", ())] == 1  # nothing changed


@pytest.mark.parametrize("path", ["/", "/metrics/../etc/passwd", "/favicon.ico", "/debug"])
def test_the_endpoint_serves_nothing_but_metrics(endpoint, path):
    assert scrape(endpoint.address, path=path)[0] == 404


def test_idle_clients_cannot_keep_the_endpoint_from_a_scraper(endpoint):
    host, port = endpoint.address.rsplit(":", 1)
    idle = [socket.create_connection((host, int(port))) for _ in range(HTTP_CLIENTS)]  # connect, never ask
    try:
        time.sleep(0.2)
        with pytest.raises((ConnectionError, http.client.RemoteDisconnected)):
            scrape(endpoint.address)  # the slots are taken: closed at once, not queued behind them
        started = time.monotonic()
        while True:  # each idle client is cut off after HTTP_CLIENT_S; then scrapes get in again
            try:
                assert scrape(endpoint.address)[0] == 200
                break
            except (ConnectionError, http.client.RemoteDisconnected):
                assert time.monotonic() - started < HTTP_CLIENT_S + 5
                time.sleep(0.2)
    finally:
        for connection in idle:
            connection.close()


def test_a_bad_or_taken_address_is_one_line(endpoint):
    for bad in ("somehost:9100", "127.0.0.1:http", "127.0.0.1:70000"):
        with pytest.raises(CvflError, match="--metrics-listen needs HOST:PORT"):
            listen_address(bad)
    assert listen_address("[::1]:9100") == ("::1", 9100)
    with pytest.raises(PortBusy, match="cannot serve metrics on"):
        Telemetry().serve(endpoint.address)
