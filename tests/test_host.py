"""Many vehicles in one ``cvfl-vehicle`` process: the same run, each vehicle still its own identity on the wire."""

from __future__ import annotations

import json
import os
import re

import pytest

from cvfl.core.errors import CvflError, ExitCode
from cvfl.launch import launch, per_process_count, vehicle_groups
from cvfl.simulation import run_simulation
from cvfl.vehicle.host import parse_vehicle_ids
from tests.conftest import CvflServer, assert_same_metrics, blobs_config, one_line_error, revoke_mid_run, run_cli


@pytest.mark.parametrize(
    "text, ids",
    [
        ("0-3,7", (0, 1, 2, 3, 7)),
        ("5", (5,)),
        ("2-2, 9-10", (2, 9, 10)),
        ("1-9/4", (1, 5, 9)),
        ("0-10/4,3", (0, 4, 8, 3)),
        ("2-2/5", (2,)),
    ],
)
def test_vehicle_ids_are_ids_and_inclusive_ranges(text, ids):
    assert parse_vehicle_ids(text) == ids


@pytest.mark.parametrize(
    "text, says",
    [
        ("3-1", "backwards"),
        ("a", "none of them"),
        ("1,0-2", "twice"),
        ("", "none of them"),
        ("-4", "none of them"),
        ("1-", "none of them"),
        ("0-4/0", "step of at least 1"),
        ("3/2", "none of them"),
        ("0-4/x", "none of them"),
        ("0-4/2,2", "twice"),
    ],
)
def test_bad_vehicle_ids_are_refused_naming_the_fault(text, says):
    with pytest.raises(CvflError, match=says):
        parse_vehicle_ids(text)


def test_vehicles_are_dealt_out_to_processes_in_turn_and_auto_spreads_them_over_the_cores():
    assert vehicle_groups(10, 4) == [(0, 9, 3), (1, 7, 3), (2, 8, 3)]  # 0 3 6 9 | 1 4 7 | 2 5 8
    assert vehicle_groups(3, 1) == [(0, 0, 3), (1, 1, 3), (2, 2, 3)]
    assert vehicle_groups(3, 10) == [(0, 2, 1)]
    for vehicles, per_process in ((10, 4), (1000, 100), (7, 3), (30, 15)):
        dealt = [
            parse_vehicle_ids(f"{first}-{last}/{step}") for first, last, step in vehicle_groups(vehicles, per_process)
        ]
        assert sorted(k for ids in dealt for k in ids) == list(range(vehicles))  # each vehicle once
        assert max(map(len, dealt)) <= per_process and max(map(len, dealt)) - min(map(len, dealt)) <= 1
    cores = os.cpu_count() or 1
    assert len(vehicle_groups(30, per_process_count("auto", 30))) == min(cores, 30)
    assert per_process_count("auto", 50000) == 500  # never more than one event loop carries well
    assert per_process_count("7", 30) == 7
    for bad in ("0", "-1", "x"):
        with pytest.raises(CvflError, match="--per-process"):
            per_process_count(bad, 30)


@pytest.mark.parametrize(
    "args, says",
    [
        (["--vehicle-id", "0", "--vehicle-ids", "0-1"], "not both"),
        ([], "not both"),
        (["--vehicle-ids", "0-1", "--v2v-listen", "127.0.0.1:7000"], "HOST:0"),
        (["--vehicle-ids", "0-1", "--v2v-advertise", "10.0.0.1:7000"], "HOST:0"),
        (["--vehicle-ids", "1-0"], "backwards"),
    ],
)
def test_a_host_refuses_options_it_cannot_honour_in_one_line(args, says):
    result = run_cli("--server", "127.0.0.1:1", "--insecure", *args, module="cvfl.cli.vehicle")
    assert says in one_line_error(result, ExitCode.USAGE)


def test_a_host_exits_with_the_code_of_its_first_vehicle_to_fail():
    import asyncio

    from cvfl.core.errors import IdentityRefused, PeerUnreachable
    from cvfl.vehicle.host import host_failure, run_all

    async def vehicle(k: int) -> None:
        await asyncio.sleep({0: 0.05, 1: 0.0, 2: 0.02}[k])
        if k == 2:
            raise IdentityRefused("its certificate is revoked")  # first: its server then went away for 0
        if k == 0:
            raise PeerUnreachable("the server did not come back")

    failures = asyncio.run(run_all([0, 1, 2], vehicle))
    assert list(failures) == [2, 0]  # in the order they failed, not by id
    error = host_failure(failures, 3)
    assert error.exit_code == ExitCode.IDENTITY
    assert str(error) == "2 of 3 vehicles failed (vehicle 2: its certificate is revoked); the others ran to the end"
    assert host_failure({4: RuntimeError("a bug")}, 5).exit_code == ExitCode.INTERNAL


@pytest.mark.slow
def test_vehicles_hosted_four_to_a_process_run_the_simulated_rounds(tmp_path):
    # members miss their heads' deadlines: the losses, too, must be the in-process run's
    config = blobs_config("training.time_jitter=3.0", "training.batch_seconds=0.1", vehicles=10, rounds=3, seed=3)
    simulated, _ = run_simulation(config)
    launch(config, tmp_path, per_process=4)
    networked = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert sum(m["n_lost"] for m in simulated) > 0
    assert_same_metrics(networked, simulated)
    logs = sorted(p.name for p in (tmp_path / "logs").glob("vehicle*.log"))
    assert logs == ["vehicles-0-9-step-3.log", "vehicles-1-7-step-3.log", "vehicles-2-8-step-3.log"]
    server_log = (tmp_path / "logs" / "server.log").read_text()
    # ten ordinary vehicles to the server, each with a V2V port of its own
    ports = {int(k): port for k, port in re.findall(r"vehicle (\d+) joined \(V2V at [\d.]+:(\d+)\)", server_log)}
    assert sorted(ports) == list(range(10)) and len(set(ports.values())) == 10


@pytest.mark.slow
def test_a_revoked_vehicle_of_a_host_is_cut_off_and_its_neighbours_run_on(tmp_path):
    config = blobs_config("network.grace_s=5", "network.reconnect_s=5", vehicles=3, rounds=6, seed=4)
    with CvflServer(config, tmp_path) as server:
        host = server.start_vehicle(vehicle_ids="0-2", log_name="host.log")
        revoke_mid_run(server, 1)
        assert host.wait(timeout=60) == ExitCode.IDENTITY  # its one failure's code: the revoked certificate
    log = (tmp_path / "host.log").read_text()
    assert "1 of 3 vehicles failed (vehicle 1:" in log.strip().splitlines()[-1]
    assert "vehicle 0: shutdown" in log and "vehicle 2: shutdown" in log  # the others saw the run to its end


@pytest.mark.slow
def test_a_host_missing_one_certificate_starts_none_of_its_vehicles(tmp_path):
    config = blobs_config(vehicles=3, rounds=1)
    with CvflServer(config, tmp_path) as server:
        (server.tls_dir / "vehicle-2.key").unlink()
        host = server.start_vehicle(vehicle_ids="0-2", log_name="host.log")
        assert host.wait(timeout=60) == ExitCode.CONFIG  # a file --tls-dir must hold is missing
        assert "vehicle-2" in (tmp_path / "host.log").read_text().strip().splitlines()[-1]
        assert "joined" not in server.log.read_text()  # no vehicle of the host joined: it failed before any did


def test_a_hosts_vehicles_download_each_model_once_and_a_failed_download_is_not_kept():
    import asyncio

    import numpy as np

    from cvfl.vehicle.host import ModelCache

    cache, calls = ModelCache(), []

    async def slow_fetch():
        calls.append(1)
        await asyncio.sleep(0.2)  # the others arrive while the first downloads
        return np.arange(4, dtype=np.float32)

    async def refused():
        raise RuntimeError("refused")

    async def value(fill):
        return np.full(4, fill, np.float32)

    async def scenario():
        got = await asyncio.gather(*(cache.get(3, 0, slow_fetch) for _ in range(5)))
        assert len(calls) == 1 and len(got) == 5 and all(g is got[0] for g in got)
        with pytest.raises(ValueError):
            got[0][0] = 9.0  # shared between vehicles: read-only
        # a download that fails is not remembered: the next vehicle fetches for itself
        with pytest.raises(RuntimeError):
            await cache.get(3, 1, refused)
        assert (await cache.get(3, 1, lambda: value(0))).sum() == 0
        # two rounds on, round 3's models are dropped and fetched again if asked
        await cache.get(5, 0, lambda: value(1))
        assert (await cache.get(3, 0, lambda: value(7)))[0] == 7

    asyncio.run(scenario())


def test_when_a_shared_download_fails_its_vehicle_hears_why_and_one_other_fetches_for_the_rest():
    import asyncio

    import numpy as np

    from cvfl.vehicle.host import ModelCache

    cache, calls = ModelCache(), []

    def fetch_as(name, fails):
        async def fetch():
            calls.append(name)
            await asyncio.sleep(0.05)
            if fails:
                raise RuntimeError(f"{name}'s download was refused")
            return np.full(3, len(calls), np.float32)

        return fetch

    async def scenario():
        got = await asyncio.gather(
            cache.get(1, 0, fetch_as("a", True)),
            *(cache.get(1, 0, fetch_as(n, False)) for n in "bcd"),
            return_exceptions=True,
        )
        assert isinstance(got[0], RuntimeError) and "a's download" in str(got[0])
        assert calls == ["a", "b"]  # after a's failure b fetched, and c and d waited for b's download
        assert all(g is got[1] for g in got[1:]) and got[1][0] == 2

    asyncio.run(scenario())


def test_a_vehicle_cancelled_while_it_downloads_does_not_cancel_the_download_its_neighbours_await():
    import asyncio

    import numpy as np

    from cvfl.vehicle.host import ModelCache

    cache, calls = ModelCache(), []

    async def fetch():
        calls.append(1)
        await asyncio.sleep(0.1)
        return np.ones(2, np.float32)

    async def scenario():
        first = asyncio.create_task(cache.get(4, 0, fetch))
        await asyncio.sleep(0.01)  # first's download is under way
        others = asyncio.gather(*(cache.get(4, 0, fetch) for _ in range(3)))
        await asyncio.sleep(0.01)
        first.cancel()  # its vehicle lost its session
        got = await others
        assert first.cancelled() and calls == [1] and all(g is got[0] for g in got)

    asyncio.run(scenario())


@pytest.mark.slow
def test_a_host_given_another_vehicles_certificate_under_a_name_starts_none(tmp_path):
    import shutil

    config = blobs_config(vehicles=3, rounds=1)
    with CvflServer(config, tmp_path) as server:
        for suffix in ("crt", "key"):  # vehicle-2.* is really vehicle 1's certificate
            shutil.copy(server.tls_dir / f"vehicle-1.{suffix}", server.tls_dir / f"vehicle-2.{suffix}")
        host = server.start_vehicle(vehicle_ids="0-2", log_name="host.log")
        assert host.wait(timeout=60) == ExitCode.IDENTITY
        assert "names vehicle 1, not 2" in (tmp_path / "host.log").read_text().strip().splitlines()[-1]
        assert "joined" not in server.log.read_text()


def test_a_host_raises_its_open_file_limit_or_says_in_one_line_why_it_cannot(monkeypatch):
    from cvfl.core import limits
    from cvfl.core.errors import CvflError

    calls = []
    monkeypatch.setattr(limits.resource, "setrlimit", lambda kind, value: calls.append(value))
    monkeypatch.setattr(limits.resource, "getrlimit", lambda kind: (1024, 4096))
    limits.ensure_open_files(1000, "250 vehicles")
    assert calls == []  # enough already: the limit is left alone
    limits.ensure_open_files(2064, "500 vehicles")
    assert calls == [(2064, 4096)]
    with pytest.raises(
        CvflError, match="500 vehicles need about 8000 open files, but this process may open at most 4096"
    ):
        limits.ensure_open_files(8000, "500 vehicles")
    assert calls == [(2064, 4096)]


def test_a_hosts_computing_runs_in_turn_on_one_thread_and_each_vehicle_gets_its_own_result():
    import asyncio
    import threading

    from cvfl.vehicle.host import Compute

    compute, ran = Compute(), []

    def work(k):
        ran.append((k, threading.current_thread().name))
        if k == 7:
            raise ValueError("vehicle 7's model diverged")
        return k * k

    async def scenario():
        loop_thread = threading.current_thread().name
        waiting = [asyncio.ensure_future(compute.run(lambda k=k: work(k))) for k in range(40)]  # more than a batch
        waiting[3].cancel()  # a vehicle that went away: the others still get theirs
        results = await asyncio.gather(*waiting, return_exceptions=True)
        return loop_thread, results

    loop_thread, results = asyncio.run(scenario())
    assert isinstance(results[3], asyncio.CancelledError)
    assert isinstance(results[7], ValueError) and "diverged" in str(results[7])
    assert [r for k, r in enumerate(results) if k not in (3, 7)] == [k * k for k in range(40) if k not in (3, 7)]
    assert [k for k, _ in ran] == [k for k in range(40) if k != 3]  # in the order asked; 3 left before asking
    assert len({name for _, name in ran}) == 1 and ran[0][1] != loop_thread  # one compute thread, not the loop's
