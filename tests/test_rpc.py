"""Bad input to the MEC service and to a cluster-head's V2V service, over real gRPC on loopback.

Each bad message gets a status a person can act on; the service keeps serving;
what it aggregates is exactly what it would be without the bad message.
"""

import time

import grpc
import numpy as np
import pytest

from cvfl.learning.aggregation import Update, apply_updates, fedavg
from cvfl.rounds.messages import RoundPlan, VehiclePlan
from cvfl.rounds.settlement import settle
from cvfl.server.service import RemoteFleet
from cvfl.transport import aio
from cvfl.transport.bounds import Limits
from cvfl.transport.wire import PROTOCOL_VERSION, update_chunks
from cvfl.v1 import cvfl_pb2 as pb
from cvfl.v1 import cvfl_pb2_grpc as rpc
from cvfl.vehicle.v2v import HeadService

P = 64  # parameters of the toy model
LIMIT = 16 * 1024
SAMPLES = {0: 100, 1: 200, 2: 300, 3: 400, 4: 500}


def _delta(seed, size=P):
    return np.random.default_rng(seed).normal(size=size).astype(np.float32)


def _header(
    vehicle,
    round_index=3,
    version=0,
    num_samples=None,
    contributors=None,
    protocol=PROTOCOL_VERSION,
    train_loss=0.5,
    member_losses=None,
    rejected_members=(),
):
    member_losses = member_losses or {}
    return pb.UpdateHeader(
        protocol_version=protocol,
        vehicle_id=vehicle,
        round=round_index,
        model_version=version,
        num_samples=SAMPLES.get(vehicle, 1) if num_samples is None else num_samples,
        contributors=[vehicle] if contributors is None else contributors,
        train_loss=train_loss,
        member_losses_ids=list(member_losses),
        member_losses=list(member_losses.values()),
        rejected_members=list(rejected_members),
    )


def _received(fleet):
    """Return what the round would deliver now: the settlement of the fleet's uploads."""
    plan = RoundPlan(fleet.round, tuple(sorted(fleet.plans.values(), key=lambda p: p.vehicle_id)))
    return settle(plan, fleet.uploads).received


def _expect(call, code, text):
    with pytest.raises(grpc.RpcError) as info:
        call()
    assert info.value.code() == code, info.value.details()
    assert text in info.value.details()
    return info.value.details()


@pytest.fixture
def mec(grpc_loopback):
    fleet = RemoteFleet("", P, 10, vehicles=5, grace_s=2.0, max_message_bytes=LIMIT)
    channel = grpc_loopback.mec(fleet, LIMIT)
    stub = rpc.MecStub(channel)
    for k in SAMPLES:
        stub.Join(pb.JoinRequest(protocol_version=PROTOCOL_VERSION, vehicle_id=k, v2v_address=f"127.0.0.1:{9000 + k}"))
    fleet.samples = dict(SAMPLES)
    plan = RoundPlan(
        3,
        (
            VehiclePlan(0, "head", 0, members=(1, 2), arrival_s=1.0, deadline_s=5.0),
            VehiclePlan(1, "member", 0, head_id=0, arrival_s=0.5, deadline_s=2.0),
            VehiclePlan(2, "member", 0, head_id=0, arrival_s=0.5, deadline_s=2.0),
            VehiclePlan(3, "direct", 0, arrival_s=9.0, deadline_s=5.0),  # planned to arrive late
            VehiclePlan(4, "direct", 0, arrival_s=1.0, deadline_s=5.0),
        ),
    )
    base = [np.zeros(P, dtype=np.float32)]
    fleet.open_round(plan, base)
    return fleet, stub, channel, base


def _upload(stub, header, delta):
    return stub.Upload(update_chunks(header, delta), timeout=5)


def _nan_delta():
    delta = _delta(1)
    delta[5] = np.nan
    return delta


def _raw_upload(channel, *messages):
    return channel.stream_unary("/cvfl.v1.Mec/Upload")(iter(messages), timeout=5)


C = grpc.StatusCode
BAD_UPLOADS = {
    "undecodable bytes": (
        lambda s, ch: _raw_upload(ch, b"\xff\xff\xff"),
        C.INVALID_ARGUMENT,
        "not a valid cvfl.v1.UpdateChunk",
    ),
    "wrong shape": (
        lambda s, ch: _upload(s, _header(4), _delta(1, P + 1)),
        C.INVALID_ARGUMENT,
        "header.tensor.shape[0] is 65; must be 0..64",
    ),
    "wrong dtype": (
        lambda s, ch: _upload(s, _header(4), _delta(1).astype(np.float64)),
        C.INVALID_ARGUMENT,
        "header.tensor.dtype is none of float32",
    ),
    "NaN": (lambda s, ch: _upload(s, _header(4), _nan_delta()), C.INVALID_ARGUMENT, "NaN or Inf"),
    "Inf": (lambda s, ch: _upload(s, _header(4), np.full(P, np.inf, np.float32)), C.INVALID_ARGUMENT, "NaN or Inf"),
    "over the size limit": (
        lambda s, ch: _raw_upload(ch, pb.UpdateChunk(header=_header(4), data=b"\0" * (2 * LIMIT)).SerializeToString()),
        C.RESOURCE_EXHAUSTED,
        "larger than max",
    ),
    "vehicle id outside the run": (
        lambda s, ch: _upload(s, _header(9), _delta(1)),
        C.INVALID_ARGUMENT,
        "header.vehicle_id is 9; must be 0..4",
    ),
    "stale round": (
        lambda s, ch: _upload(s, _header(4, round_index=2), _delta(1)),
        C.FAILED_PRECONDITION,
        "stale round 2",
    ),
    "future round": (
        lambda s, ch: _upload(s, _header(4, round_index=4), _delta(1)),
        C.FAILED_PRECONDITION,
        "future round 4",
    ),
    "other protocol version": (
        lambda s, ch: _upload(s, _header(4, protocol=2), _delta(1)),
        C.FAILED_PRECONDITION,
        "speaks cvfl protocol v2",
    ),
    "member bypassing its head": (
        lambda s, ch: _upload(s, _header(1), _delta(1)),
        C.FAILED_PRECONDITION,
        "members send their update to their cluster-head",
    ),
    "wrong model version": (
        lambda s, ch: _upload(s, _header(4, version=1), _delta(1)),
        C.INVALID_ARGUMENT,
        "model version 0",
    ),
    "false sample total": (
        lambda s, ch: _upload(s, _header(0, num_samples=999, contributors=[0, 1]), _delta(2)),
        C.INVALID_ARGUMENT,
        "not the total its contributors reported in Step 1",
    ),
    "contributor not in the cluster": (
        lambda s, ch: _upload(s, _header(0, num_samples=500, contributors=[0, 3]), _delta(2)),
        C.INVALID_ARGUMENT,
        "name only its planned members, each once",
    ),
    "left out a vehicle outside the cluster": (
        lambda s, ch: _upload(s, _header(0, num_samples=300, contributors=[0, 1], rejected_members=[3]), _delta(2)),
        C.INVALID_ARGUMENT,
        "rejected_members must name planned members",
    ),
    "left out a member it also aggregated": (
        lambda s, ch: _upload(s, _header(0, num_samples=300, contributors=[0, 1], rejected_members=[1]), _delta(2)),
        C.INVALID_ARGUMENT,
        "rejected_members must name planned members",
    ),
    "left out a member twice": (
        lambda s, ch: _upload(s, _header(0, num_samples=300, contributors=[0, 1], rejected_members=[2, 2]), _delta(2)),
        C.INVALID_ARGUMENT,
        "each once",
    ),
    "past its emulated deadline": (
        lambda s, ch: _upload(s, _header(3), _delta(3)),
        C.DEADLINE_EXCEEDED,
        "deadline missed",
    ),
    "loss of a vehicle outside the cluster": (
        lambda s, ch: _upload(
            s, _header(0, num_samples=600, contributors=[0, 1, 2], member_losses={1: 0.1, 4: 0.2}), _delta(2)
        ),
        C.INVALID_ARGUMENT,
        "outside the cluster",
    ),
    "non-finite loss": (
        lambda s, ch: _upload(s, _header(4, train_loss=float("nan")), _delta(1)),
        C.INVALID_ARGUMENT,
        "header.train_loss is NaN; must be a finite number",
    ),
    "member losses without ids": (
        lambda s, ch: _upload(
            s,
            pb.UpdateHeader(
                protocol_version=PROTOCOL_VERSION,
                vehicle_id=0,
                round=3,
                num_samples=600,
                contributors=[0, 1, 2],
                member_losses=[0.1],
            ),
            _delta(2),
        ),
        C.INVALID_ARGUMENT,
        "one loss per distinct member id",
    ),
}
GOOD = [(_header(0, num_samples=600, contributors=[0, 1, 2]), 2), (_header(4), 4)]


@pytest.mark.parametrize("case", list(BAD_UPLOADS))
def test_a_bad_upload_is_refused_and_changes_nothing(mec, case):
    fleet, stub, channel, base = mec
    send, code, text = BAD_UPLOADS[case]
    _expect(lambda: send(stub, channel), code, text)
    # the service still serves, and aggregates exactly the good uploads
    for header, seed in GOOD:
        _upload(stub, header, _delta(seed))
    assert [r.sender_id for r in _received(fleet)] == [0, 4]
    received = [r.update for r in _received(fleet)]
    expected = [Update(_delta(2), 600), Update(_delta(4), 500)]
    np.testing.assert_array_equal(apply_updates({0: base[0]}, received)[0], apply_updates({0: base[0]}, expected)[0])


def test_a_head_that_left_out_a_member_reports_it_and_the_member_is_not_lost(mec):
    fleet, stub, _, _ = mec
    _upload(stub, _header(0, num_samples=300, contributors=[0, 1], rejected_members=[2]), _delta(2))
    (received,) = _received(fleet)
    assert (received.contributors, received.rejected_members) == ((0, 1), (2,))
    plan = RoundPlan(fleet.round, tuple(sorted(fleet.plans.values(), key=lambda p: p.vehicle_id)))
    assert 2 not in settle(plan, fleet.uploads).lost


def test_a_duplicate_upload_is_refused(mec):
    fleet, stub, _, _ = mec
    _upload(stub, _header(4), _delta(4))
    _expect(lambda: _upload(stub, _header(4), _delta(5)), C.ALREADY_EXISTS, "already uploaded")
    np.testing.assert_array_equal(fleet.uploads[4].update.delta, _delta(4))  # the first one stands
    _expect(lambda: _upload(stub, _header(3, train_loss=0.7), _delta(3)), C.DEADLINE_EXCEEDED, "deadline missed")
    _expect(lambda: _upload(stub, _header(3), _delta(3)), C.ALREADY_EXISTS, "already uploaded")
    assert [r.sender_id for r in _received(fleet)] == [4]  # the late one is refused ...
    assert fleet.uploads[3].losses == {3: 0.7}  # ... but its vehicle trained: its loss counts in train_loss


def test_bad_join_and_feedback(mec):
    fleet, stub, channel, _ = mec
    bad = grpc.StatusCode
    _expect(
        lambda: channel.unary_unary("/cvfl.v1.Mec/Join")(b"\xff\xff", timeout=5),
        bad.INVALID_ARGUMENT,
        "not a valid cvfl.v1.JoinRequest",
    )
    _expect(
        lambda: stub.Join(pb.JoinRequest(protocol_version=2, vehicle_id=0, v2v_address="x:1")),
        bad.FAILED_PRECONDITION,
        "speaks cvfl protocol v2, this process speaks v1",
    )
    _expect(
        lambda: stub.Join(pb.JoinRequest(protocol_version=1, vehicle_id=50, v2v_address="x:1")),
        bad.INVALID_ARGUMENT,
        "JoinRequest: vehicle_id is 50; must be -1..4",
    )
    feedback = pb.Feedback(
        protocol_version=1,
        vehicle_id=4,
        round=3,
        num_samples=500,
        label_histogram=[50] * 10,
        batch_seconds=0.005,
        preferences=[0.5],
    )
    _expect(lambda: stub.ReportFeedback(feedback), bad.FAILED_PRECONDITION, "not collecting feedback")
    fleet.phase = "feedback"
    wrong = pb.Feedback()
    wrong.CopyFrom(feedback)
    wrong.preferences[:] = [1.5]
    _expect(lambda: stub.ReportFeedback(wrong), bad.INVALID_ARGUMENT, "preferences[0] is 1.5; must be in [0, 1]")
    wrong.CopyFrom(feedback)
    wrong.label_histogram[:] = [1] * 10
    _expect(lambda: stub.ReportFeedback(wrong), bad.INVALID_ARGUMENT, "summing to num_samples")
    wrong.CopyFrom(feedback)
    wrong.losses[:] = [0.3, 0.4]  # one model version: one loss, or none
    _expect(lambda: stub.ReportFeedback(wrong), bad.INVALID_ARGUMENT, "one loss per model version (1) or none, got 2")
    wrong.losses[:] = [-0.3]
    _expect(lambda: stub.ReportFeedback(wrong), bad.INVALID_ARGUMENT, "losses[0] is -0.3")
    feedback.losses[:] = [0.3]
    stub.ReportFeedback(feedback)
    _expect(lambda: stub.ReportFeedback(feedback), bad.ALREADY_EXISTS, "already reported")
    assert list(fleet.feedbacks) == [4]


@pytest.fixture
def head(grpc_loopback):
    service = HeadService(vehicle_id=0, num_parameters=P, max_message_bytes=LIMIT, plan_wait_s=0.2)
    channel = grpc_loopback.head(service, LIMIT)
    return service, rpc.V2VStub(channel), channel


HEAD_PLAN = pb.Plan(
    role="head",
    model_version=0,
    members=[
        pb.MemberSlot(vehicle_id=1, arrival_s=1.0, deadline_s=2.0, num_samples=200),
        pb.MemberSlot(vehicle_id=2, arrival_s=3.0, deadline_s=2.0, num_samples=300),  # its link breaks first
    ],
)


def _submit(stub, header, delta):
    return stub.Submit(update_chunks(header, delta), timeout=5)


BAD_SUBMISSIONS = {
    "undecodable bytes": (
        lambda s, ch: ch.stream_unary("/cvfl.v1.V2V/Submit")(iter([b"\xff"]), timeout=5),
        C.INVALID_ARGUMENT,
        "not a valid cvfl.v1.UpdateChunk",
    ),
    "a vehicle not in the cluster": (
        lambda s, ch: _submit(s, _header(7, round_index=5), _delta(1)),
        C.PERMISSION_DENIED,
        "does not collect an update from vehicle 7 now",
    ),
    "stale round": (
        lambda s, ch: _submit(s, _header(1, round_index=4), _delta(1)),
        C.PERMISSION_DENIED,
        "does not collect an update from vehicle 1 now",
    ),
    "false sample count": (
        lambda s, ch: _submit(s, _header(1, round_index=5, num_samples=5), _delta(1)),
        C.INVALID_ARGUMENT,
        "reported 200 samples",
    ),
    "other protocol version": (
        lambda s, ch: _submit(s, _header(1, round_index=5, protocol=3), _delta(1)),
        C.FAILED_PRECONDITION,
        "protocol v3",
    ),
    "wrong shape": (
        lambda s, ch: _submit(s, _header(1, round_index=5), _delta(1, P - 1)),
        C.INVALID_ARGUMENT,
        "does not match",
    ),
    "NaN": (lambda s, ch: _submit(s, _header(1, round_index=5), _nan_delta()), C.INVALID_ARGUMENT, "NaN or Inf"),
}


@pytest.mark.parametrize("case", list(BAD_SUBMISSIONS))
def test_a_bad_submission_to_a_head_is_refused_and_changes_nothing(head, case):
    service, stub, channel = head
    service.begin(5, HEAD_PLAN)
    send, code, text = BAD_SUBMISSIONS[case]
    _expect(lambda: send(stub, channel), code, text)
    _submit(stub, _header(1, round_index=5), _delta(1))  # the member's good update still goes through
    _expect(
        lambda: _submit(stub, _header(2, round_index=5, train_loss=0.25), _delta(2)),
        C.DEADLINE_EXCEEDED,
        "deadline missed",
    )
    accepted, losses = aio.run(service.collect(timeout_s=1.0))  # both members resolved: returns at once
    assert sorted(accepted) == [1]
    np.testing.assert_array_equal(accepted[1].delta, _delta(1))
    assert losses == {1: 0.5, 2: 0.25}  # the late member trained too: the head reports its loss


def test_a_vehicle_that_is_not_a_head_refuses_updates(head):
    service, stub, _ = head
    service.begin(5, None)  # Step 1
    service.begin(5, pb.Plan(role="direct", model_version=0))  # its plan: it uploads directly, no one's head
    _expect(
        lambda: _submit(stub, _header(1, round_index=5), _delta(1)),
        C.PERMISSION_DENIED,
        "vehicle 0 does not collect an update from vehicle 1 now",
    )


def test_a_duplicate_or_late_submission_to_a_head_is_refused(head):
    service, stub, _ = head
    service.begin(5, HEAD_PLAN)
    _submit(stub, _header(1, round_index=5), _delta(1))
    _expect(lambda: _submit(stub, _header(1, round_index=5), _delta(3)), C.ALREADY_EXISTS, "already submitted")
    accepted, _ = aio.run(service.collect(timeout_s=0.5))  # member 2 never comes: the wait ends
    np.testing.assert_array_equal(accepted[1].delta, _delta(1))  # the first one stands
    _expect(
        lambda: _submit(stub, _header(2, round_index=5), _delta(2)), C.FAILED_PRECONDITION, "has closed its cluster"
    )


def test_head_waits_for_a_member_that_is_still_coming(head):
    service, stub, _ = head
    import threading

    plan = pb.Plan(
        role="head", model_version=0, members=[pb.MemberSlot(vehicle_id=1, arrival_s=1, deadline_s=2, num_samples=200)]
    )
    # the member's update arrives before the head's own instruction: the service waits for the plan
    service.plan_wait_s = 5.0
    sender = threading.Thread(
        target=lambda: stub.Submit(update_chunks(_header(1, round_index=6), _delta(1)), timeout=5)
    )
    sender.start()
    service.begin(6, plan)
    accepted, _ = aio.run(service.collect(timeout_s=5.0))
    sender.join()
    assert list(accepted) == [1]
    assert fedavg([accepted[1]]).num_samples == 200


def test_a_member_quicker_than_its_heads_step_1_waits_for_the_heads_plan(head):
    service, stub, _ = head
    import threading

    plan = pb.Plan(
        role="head", model_version=0, members=[pb.MemberSlot(vehicle_id=1, arrival_s=1, deadline_s=2, num_samples=200)]
    )
    service.plan_wait_s = 5.0
    service.begin(6, None)  # the head still evaluates (Step 1 of round 6): no one's head yet
    sender = threading.Thread(
        target=lambda: stub.Submit(update_chunks(_header(1, round_index=6), _delta(1)), timeout=5)
    )
    sender.start()
    time.sleep(0.3)  # the member's update is there before the head has its plan
    service.begin(6, plan)
    accepted, _ = aio.run(service.collect(timeout_s=5.0))
    sender.join()
    assert list(accepted) == [1]


def test_join_assigns_free_ids_and_fills_in_the_callers_address(grpc_loopback):
    fleet = RemoteFleet("", P, 10, vehicles=3, grace_s=1.0, max_message_bytes=LIMIT)
    stub = rpc.MecStub(grpc_loopback.mec(fleet, LIMIT))
    stub.Join(pb.JoinRequest(protocol_version=1, vehicle_id=1, v2v_address="10.0.0.9:7000"))
    ids = [
        stub.Join(pb.JoinRequest(protocol_version=1, vehicle_id=-1, v2v_address="0.0.0.0:7001")).vehicle_id
        for _ in range(2)
    ]
    assert ids == [0, 2]
    # joined but not yet subscribed (still loading its data): the ids stay taken
    _expect(
        lambda: stub.Join(pb.JoinRequest(protocol_version=1, vehicle_id=-1, v2v_address="0.0.0.0:1")),
        C.RESOURCE_EXHAUSTED,
        "all 3 vehicle ids are taken",
    )
    assert fleet.links[0].v2v_address == "127.0.0.1:7001"  # where the server saw it come from
    assert fleet.links[1].v2v_address == "10.0.0.9:7000"  # an explicit address is kept
    _expect(
        lambda: stub.Join(pb.JoinRequest(protocol_version=1, vehicle_id=0, v2v_address="nowhere")),
        C.INVALID_ARGUMENT,
        "host:port",
    )


@pytest.mark.parametrize("parameters, inline", [(P, True), (20_000, False)])  # 256 B, or 80 KB > 64 KiB
def test_step_1_carries_small_models_inside_evaluate_and_leaves_large_ones_to_fetch(grpc_loopback, parameters, inline):
    import threading

    from cvfl.transport.wire import read_tensor

    limit = 1 << 20
    fleet = RemoteFleet("", parameters, 10, vehicles=1, grace_s=10.0, max_message_bytes=limit)
    stub = rpc.MecStub(grpc_loopback.mec(fleet, limit))
    stub.Join(pb.JoinRequest(protocol_version=1, vehicle_id=0, v2v_address="127.0.0.1:9000"))
    stream = stub.Subscribe(pb.SubscribeRequest(protocol_version=1, vehicle_id=0), timeout=20)
    fleet.wait_for_vehicles(1, 10)
    versions = [_delta(1, parameters), _delta(2, parameters)]
    got = []
    step_1 = threading.Thread(target=lambda: got.extend(fleet.feedback(1, versions)))
    step_1.start()
    evaluate = next(stream)
    assert evaluate.kind == pb.Instruction.EVALUATE and evaluate.num_versions == 2
    assert len(evaluate.models) == (2 if inline else 0)
    if inline:
        carried = [read_tensor([chunk], Limits(num_parameters=parameters)) for chunk in evaluate.models]
    else:
        carried = [
            read_tensor(
                stub.FetchModel(pb.FetchModelRequest(protocol_version=1, round=1, model_version=v)),
                Limits(num_parameters=parameters),
            )
            for v in range(2)
        ]
    for sent, received in zip(versions, carried):
        np.testing.assert_array_equal(sent, received)
    stub.ReportFeedback(
        pb.Feedback(
            protocol_version=1,
            vehicle_id=0,
            round=1,
            num_samples=10,
            label_histogram=[1] * 10,
            batch_seconds=0.01,
            preferences=[0.5, 0.5],
        )
    )
    step_1.join(10)
    assert [f.vehicle_id for f in got] == [0]
    stream.cancel()


def test_a_vehicle_refuses_an_evaluate_whose_models_do_not_match_its_versions():
    from types import SimpleNamespace

    from cvfl.core.errors import CvflError
    from cvfl.transport.wire import tensor_chunks
    from cvfl.vehicle.session import VehicleSession

    session = SimpleNamespace(num_parameters=P, limits=Limits(num_parameters=P))
    evaluate = pb.Instruction(
        kind=pb.Instruction.EVALUATE, round=1, num_versions=2, models=list(tensor_chunks(_delta(1)))
    )
    with pytest.raises(CvflError, match="carries 1 models for 2 versions"):
        VehicleSession._sources(session, evaluate)
    evaluate.num_versions = 1
    (source,) = VehicleSession._sources(session, evaluate)
    np.testing.assert_array_equal(aio.run(source()), _delta(1))
    evaluate.models[0].header.shape[:] = [P + 1]  # a tensor of another model
    with pytest.raises(CvflError, match=r"sent a TensorChunk out of bounds: header.shape\[0\] is 65; must be 0..64"):
        aio.run(VehicleSession._sources(session, evaluate)[0]())


class _Session:
    """A vehicle's Session stream from a synchronous test: messages go out through a queue."""

    def __init__(self, stub, timeout_s=20):
        import queue

        self._out = queue.Queue()
        self.stream = stub.Session(iter(self._out.get, None), timeout=timeout_s)

    def send(self, **body):
        self._out.put(pb.SessionMessage(**body))

    def close(self):
        self._out.put(None)
        self.stream.cancel()


def _feedback(vehicle, round_index, preferences=(0.5,)):
    return pb.Feedback(
        protocol_version=PROTOCOL_VERSION,
        vehicle_id=vehicle,
        round=round_index,
        num_samples=10,
        label_histogram=[1] * 10,
        batch_seconds=0.01,
        preferences=list(preferences),
    )


def _session_fleet(grpc_loopback, vehicles=2):
    fleet = RemoteFleet("", P, 10, vehicles=vehicles, grace_s=5.0, max_message_bytes=LIMIT)
    stub = rpc.MecStub(grpc_loopback.mec(fleet, LIMIT))
    for k in range(vehicles):
        stub.Join(pb.JoinRequest(protocol_version=PROTOCOL_VERSION, vehicle_id=k, v2v_address=f"127.0.0.1:{9000 + k}"))
    return fleet, stub


def _subscribe(vehicle):
    return pb.SubscribeRequest(protocol_version=PROTOCOL_VERSION, vehicle_id=vehicle)


def test_a_session_carries_step_1_feedback_and_a_late_or_repeated_one_is_dropped_not_fatal(grpc_loopback):
    import threading

    fleet, stub = _session_fleet(grpc_loopback, vehicles=1)
    session = _Session(stub)
    session.send(subscribe=_subscribe(0))
    assert fleet.wait_for_vehicles(1, 10) == [0]
    for round_index in (1, 2):
        got = []
        step_1 = threading.Thread(target=lambda: got.extend(fleet.feedback(round_index, [_delta(1)])))
        step_1.start()
        evaluate = next(session.stream)
        assert (evaluate.kind, evaluate.round) == (pb.Instruction.EVALUATE, round_index)
        session.send(feedback=_feedback(0, round_index))
        step_1.join(10)
        assert [(f.vehicle_id, f.preferences.tolist()) for f in got] == [(0, [0.5])]
        session.send(feedback=_feedback(0, round_index))  # too late, and twice: dropped; the session goes on
    assert fleet.wait_for_vehicles(1, 1) == [0]
    session.close()


@pytest.mark.parametrize("case", ["another vehicle's feedback", "an invalid feedback", "a second subscribe"])
def test_a_session_carrying_what_is_not_its_own_valid_feedback_is_ended_and_nothing_is_kept(grpc_loopback, case):
    import threading

    fleet, stub = _session_fleet(grpc_loopback)
    session = _Session(stub)
    session.send(subscribe=_subscribe(0))
    fleet.wait_for_vehicles(1, 10)
    got = []
    step_1 = threading.Thread(target=lambda: got.extend(fleet.feedback(1, [_delta(1)])))
    step_1.start()
    assert next(session.stream).kind == pb.Instruction.EVALUATE
    code, text, body = {
        "another vehicle's feedback": (C.PERMISSION_DENIED, "not authorized", {"feedback": _feedback(1, 1)}),
        "an invalid feedback": (
            C.INVALID_ARGUMENT,
            "preferences[0] is 1.5; must be in [0, 1]",
            {"feedback": _feedback(0, 1, [1.5])},
        ),
        "a second subscribe": (C.INVALID_ARGUMENT, "carries only feedback", {"subscribe": _subscribe(1)}),
    }[case]
    session.send(**body)
    _expect(lambda: next(session.stream), code, text)
    step_1.join(10)  # vehicle 0's session ended: Step 1 does not wait for it
    assert got == [] and fleet.feedbacks == {}
    assert fleet.wait_for_vehicles(1, 0.5) == []  # its id is free: it may join again
    session.close()


def test_a_session_must_open_with_its_subscribe_message_and_in_time(grpc_loopback):
    fleet, stub = _session_fleet(grpc_loopback)
    session = _Session(stub)
    session.send(feedback=_feedback(0, 1))
    _expect(lambda: next(session.stream), C.INVALID_ARGUMENT, "a session starts with its subscribe message")
    session.close()
    fleet.gate.first_message_s = 0.3
    silent = _Session(stub)  # opens the stream and never says who it is
    _expect(lambda: next(silent.stream), C.DEADLINE_EXCEEDED, "the first message of Session did not come within 0.3 s")
    silent.close()
    assert fleet.wait_for_vehicles(1, 0.2) == []
