"""The MEC server's gRPC service, and the :class:`RemoteFleet` through which the engine uses it.

Vehicles subscribe to a stream of instructions (no polling): Step 1 asks every
connected vehicle to evaluate the model versions and report feedback; a TRAIN
instruction carries each planned vehicle's own plan. Every wait has a deadline
(``network.grace_s``), so a silent, slow or vanished vehicle never stalls a round.
The server decides what is on time from the emulated timeline it planned; it does
not trust a sender's claims about itself.

Every call passes a :class:`~cvfl.transport.guard.Gate` first, before it may wait for its
request: with TLS only a certificate of this run's fleet that is not revoked gets in
(Join: any id of the fleet; every other method: a vehicle that joined), within its
budget. A caller speaks only for the vehicle its certificate names; each vehicle has one live session (a
second Subscribe is refused, and only the caller's own stream ends its session);
refusals tell a caller only about its own messages — what concerns other
vehicles stays in the server's log.
"""

from __future__ import annotations

import asyncio
import logging
import threading
from collections.abc import AsyncIterator, Callable, Sequence
from dataclasses import dataclass, field

import grpc
import numpy as np

from cvfl.core.errors import QuorumLost
from cvfl.learning.aggregation import Update
from cvfl.rounds.messages import UPLOADING_ROLES, Feedback, RoundOutcome, RoundPlan, Upload, VehiclePlan, uploaders
from cvfl.rounds.settlement import settle
from cvfl.rounds.timeline import on_time
from cvfl.transport import aio
from cvfl.transport.aio import AsyncServer, event_loop
from cvfl.transport.bounds import Limits, quoted
from cvfl.transport.guard import Caller, Gate, authorize, fleet_calls, fleet_connections, in_fleet
from cvfl.transport.revocation import serials_to_wire
from cvfl.transport.tls import Tls
from cvfl.transport.wire import (
    PROTOCOL_VERSION,
    Rejected,
    bidi_stream,
    check_protocol,
    client_stream,
    first_message,
    parse,
    read_update,
    reported_losses,
    server_options,
    server_stream,
    tensor_chunks,
    unary,
)
from cvfl.v1 import cvfl_pb2 as pb

log = logging.getLogger("cvfl.server")

INLINE_MODEL_BYTES = 64 << 10
"""Model versions of at most this many bytes in all travel inside EVALUATE: a vehicle's Step 1 is then one
message in and one call out, not a FetchModel call more per version (decisions #110)."""


@dataclass
class VehicleLink:
    """A joined vehicle: where its V2V service listens, and its instruction queue (read on the service loop)."""

    vehicle_id: int
    v2v_address: str
    serial: int | None = None  # its certificate's, with TLS (revocation closes the session)
    instructions: asyncio.Queue = field(default_factory=asyncio.Queue)  # also: a Rejected that ends the session
    gone: bool = False  # its subscription ended: the id is free again

    def send(self, instruction: pb.Instruction | None) -> None:
        """Queue ``instruction`` for the vehicle's stream (None ends the stream); from any thread."""
        send_all([(self, instruction)])


def send_all(instructions: Sequence[tuple[VehicleLink, pb.Instruction | None]]) -> None:
    """Queue each (link, instruction) pair, in one hand-over to the service loop; from any thread."""

    def put() -> None:
        for link, instruction in instructions:
            link.instructions.put_nowait(instruction)

    event_loop().call_soon_threadsafe(put)


class RemoteFleet:
    """The engine's Fleet over gRPC: the MEC service and the waits of each round."""

    def __init__(
        self,
        config_toml: str,
        num_parameters: int,
        num_classes: int,
        vehicles: int,
        grace_s: float,
        max_message_bytes: int,
        time_scale: float = 0.0,
        on_plan: Callable[[RoundPlan], None] | None = None,
        on_join: Callable[[int], None] | None = None,
        gate: Gate | None = None,
        quorum: int = 1,
        limits: Limits | None = None,
    ) -> None:
        self.config_toml = config_toml
        self.num_parameters = num_parameters
        self.num_classes = num_classes
        self.max_vehicles = vehicles
        self.grace_s = grace_s
        self.max_bytes = max_message_bytes
        self._cond = threading.Condition()
        self.links: dict[int, VehicleLink] = {}
        self._live: set[int] = set()  # the ids whose session is connected now
        self.round = 0
        self.phase = "idle"  # "feedback" | "train"
        self.versions: list[np.ndarray] = []
        self._chunks: dict[int, list[pb.TensorChunk]] = {}  # the versions as FetchModel streams them
        self.feedbacks: dict[int, Feedback] = {}
        self.samples: dict[int, int] = {}  # from Step 1, used to check head sample totals
        self.plans: dict[int, VehiclePlan] = {}
        self.uploads: dict[int, Upload] = {}  # this round's uploads, on time or not, by sender
        self._awaiting: set[int] = set()  # connected vehicles whose feedback or upload the round still waits for
        self.time_scale = time_scale  # network.time_scale: vehicles wait the emulated durations × this
        self.on_plan = on_plan  # called with each RoundPlan before its instructions go out
        self.on_join = on_join  # called with the id of each vehicle that (re)subscribes
        self.gate = gate or Gate(tls=False, max_call_s=grace_s)
        self.gate.limit(in_fleet(vehicles, joined=self.links.__contains__), fleet_calls(vehicles))
        self.quorum = quorum  # fewer vehicles connected than this when a round starts: the run ends
        # what every field of a request may be (cvfl.transport.bounds); the run's rounds and RBs when the caller knows them
        self.limits = limits or Limits(vehicles=vehicles, num_parameters=num_parameters, num_classes=num_classes)

    # -- gRPC -----------------------------------------------------------------

    def handlers(self) -> list[grpc.GenericRpcHandler]:
        kinds = {
            "Join": (unary, self._join, pb.JoinReply),
            "Subscribe": (server_stream, self._subscribe, pb.Instruction),
            "Session": (bidi_stream, self._session, pb.Instruction),
            "FetchModel": (server_stream, self._fetch_model, pb.TensorChunk),
            "ReportFeedback": (unary, self._report_feedback, pb.Ack),
            "Upload": (client_stream, self._upload, pb.Ack),
        }
        return [
            grpc.method_handlers_generic_handler(
                "cvfl.v1.Mec",
                {name: kind(handler, reply, self.gate, name) for name, (kind, handler, reply) in kinds.items()},
            )
        ]

    def _known(self, vehicle_id: int) -> VehicleLink:
        link = self.links.get(vehicle_id)
        if link is None:
            raise Rejected(grpc.StatusCode.NOT_FOUND, f"unknown vehicle id {vehicle_id}: call Join first")
        return link

    def _join(self, raw: bytes, context, caller: Caller) -> pb.JoinReply:
        request = parse(pb.JoinRequest, raw, self.limits)  # a real host:port, an id of the run
        check_protocol(request.protocol_version, f"vehicle {request.vehicle_id}")
        if caller.vehicle_id is not None and request.vehicle_id != -1:
            authorize(caller, request.vehicle_id)
        host, _, port = request.v2v_address.rpartition(":")
        if host in ("", "0.0.0.0", "[::]"):
            host = peer_host(context.peer())  # reachable at the address it called from
        with self._cond:
            vehicle_id = (
                request.vehicle_id if caller.vehicle_id is None else caller.vehicle_id
            )  # TLS: the certificate's
            if vehicle_id == -1:
                free = [k for k in range(self.max_vehicles) if k not in self.links or self.links[k].gone]
                if not free:
                    raise Rejected(grpc.StatusCode.RESOURCE_EXHAUSTED, f"all {self.max_vehicles} vehicle ids are taken")
                vehicle_id = free[0]
            old = self.links.get(vehicle_id)
            if (
                old is not None and vehicle_id in self._live
            ):  # a restarted vehicle is admitted once its old stream is gone
                raise Rejected(grpc.StatusCode.ALREADY_EXISTS, f"vehicle {vehicle_id} has a live session already")
            self.links[vehicle_id] = VehicleLink(vehicle_id, f"{host}:{port}", caller.serial)
            self._cond.notify_all()
        log.info("vehicle %d joined (V2V at %s:%s)", vehicle_id, host, port)
        return pb.JoinReply(
            protocol_version=PROTOCOL_VERSION,
            config_toml=self.config_toml,
            num_parameters=self.num_parameters,
            vehicle_id=vehicle_id,
        )

    async def _subscribe(self, raw: bytes, context, caller: Caller) -> AsyncIterator[pb.Instruction]:
        link = self._open_session(parse(pb.SubscribeRequest, raw, self.limits), caller)
        async for instruction in self._instructions(link):
            yield instruction

    async def _session(self, raw_iterator, context, caller: Caller) -> AsyncIterator[pb.Instruction]:
        """Subscribe, with the vehicle's Step 1 feedback arriving on the same stream (no call per round)."""
        first = parse(
            pb.SessionMessage, await first_message(raw_iterator, "a session's subscribe message"), self.limits
        )
        if first.WhichOneof("body") != "subscribe":
            raise Rejected(grpc.StatusCode.INVALID_ARGUMENT, "a session starts with its subscribe message")
        link = self._open_session(first.subscribe, caller)
        reader = asyncio.create_task(self._read_session(raw_iterator, link, caller))
        try:
            async for instruction in self._instructions(link):
                yield instruction
        finally:
            reader.cancel()

    async def _read_session(self, raw_iterator, link: VehicleLink, caller: Caller) -> None:
        """Record the feedback a session carries. A feedback too late or twice is dropped (logged), as a refused
        ReportFeedback would be; a message that is not the vehicle's own valid feedback ends the session."""
        try:
            async for raw in raw_iterator:
                message = parse(pb.SessionMessage, raw, self.limits)
                if message.WhichOneof("body") != "feedback":
                    raise Rejected(grpc.StatusCode.INVALID_ARGUMENT, "after subscribe, a session carries only feedback")
                if message.feedback.vehicle_id != link.vehicle_id:  # a session speaks for its own vehicle only
                    log.warning(
                        "refused: vehicle %d's session carried feedback of vehicle %d",
                        link.vehicle_id,
                        message.feedback.vehicle_id,
                    )
                    raise Rejected(grpc.StatusCode.PERMISSION_DENIED, "not authorized")
                try:
                    self._record_feedback(message.feedback, caller)
                except Rejected as exc:
                    if exc.code not in (grpc.StatusCode.FAILED_PRECONDITION, grpc.StatusCode.ALREADY_EXISTS):
                        raise
                    log.info("vehicle %d: feedback dropped: %s", link.vehicle_id, exc.detail)
        except Rejected as exc:
            link.instructions.put_nowait(exc)  # the session's stream ends with this refusal

    def _open_session(self, request: pb.SubscribeRequest, caller: Caller) -> VehicleLink:
        check_protocol(request.protocol_version, f"vehicle {request.vehicle_id}")
        authorize(caller, request.vehicle_id)
        with self._cond:
            link = self._known(request.vehicle_id)
            if link.vehicle_id in self._live:
                raise Rejected(grpc.StatusCode.ALREADY_EXISTS, f"vehicle {link.vehicle_id} has a live session already")
            if link.gone:  # each session starts with a Join: no stale wake-up of an ended stream lingers in its queue
                raise Rejected(grpc.StatusCode.FAILED_PRECONDITION, f"vehicle {link.vehicle_id}: call Join first")
            self._live.add(link.vehicle_id)
            self._cond.notify_all()
        if self.on_join is not None:
            self.on_join(request.vehicle_id)
        return link

    async def _instructions(self, link: VehicleLink) -> AsyncIterator[pb.Instruction]:
        """Yield the session's instructions until it ends; then free its id (the vehicle may join again)."""
        try:  # a stream that ends (the vehicle gone) cancels this coroutine at its await
            while True:
                instruction = await link.instructions.get()
                if instruction is None:
                    return
                if isinstance(instruction, Rejected):
                    raise instruction
                instruction.protocol_version = PROTOCOL_VERSION
                yield instruction
                if instruction.kind == pb.Instruction.SHUTDOWN:
                    # Hold the stream until the vehicle closes it: that is its acknowledgement,
                    # so the server does not stop while SHUTDOWN is still on a slow link.
                    await link.instructions.get()
                    return
        finally:
            with self._cond:
                link.gone = True
                self._live.discard(link.vehicle_id)
                self._awaiting.discard(link.vehicle_id)
                self._cond.notify_all()
            log.info("vehicle %d disconnected", link.vehicle_id)

    async def _fetch_model(self, raw: bytes, context, caller: Caller) -> AsyncIterator[pb.TensorChunk]:
        request = parse(pb.FetchModelRequest, raw, self.limits)
        check_protocol(request.protocol_version, "vehicle")
        with self._cond:
            if caller.vehicle_id is not None and not self._is_connected(caller.vehicle_id):
                log.warning("refused FetchModel: vehicle %d has no session", caller.vehicle_id)
                raise Rejected(grpc.StatusCode.PERMISSION_DENIED, "not authorized: join the run first")
            self._check_round(request.round)
            if not 0 <= request.model_version < len(self.versions):
                raise Rejected(
                    grpc.StatusCode.NOT_FOUND,
                    f"model version {request.model_version} does not exist (round {self.round} has {len(self.versions)})",
                )
            chunks = self._version_chunks(request.model_version)
        for chunk in chunks:
            yield chunk

    def _check_round(self, round_index: int) -> None:
        if round_index < self.round:
            raise Rejected(
                grpc.StatusCode.FAILED_PRECONDITION, f"stale round {round_index}: the server is in round {self.round}"
            )
        if round_index > self.round:
            raise Rejected(
                grpc.StatusCode.FAILED_PRECONDITION, f"future round {round_index}: the server is in round {self.round}"
            )

    def _report_feedback(self, raw: bytes, context, caller: Caller) -> pb.Ack:
        self._record_feedback(parse(pb.Feedback, raw, self.limits), caller)
        return pb.Ack(detail="feedback recorded", protocol_version=PROTOCOL_VERSION)

    def _record_feedback(self, request: pb.Feedback, caller: Caller) -> None:
        """Keep a vehicle's Step 1 feedback for the round collecting it; Rejected saying why it is not kept."""
        check_protocol(request.protocol_version, f"vehicle {request.vehicle_id}")
        authorize(caller, request.vehicle_id)
        with self._cond:
            self._known(request.vehicle_id)
            self._check_round(request.round)
            if self.phase != "feedback":
                raise Rejected(
                    grpc.StatusCode.FAILED_PRECONDITION, f"round {self.round} is not collecting feedback now"
                )
            if request.vehicle_id in self.feedbacks:
                raise Rejected(
                    grpc.StatusCode.ALREADY_EXISTS,
                    f"vehicle {request.vehicle_id} already reported for round {request.round}",
                )
            # each accuracy in [0, 1], one count per class ≥ 0, batch_seconds finite ≥ 0: the bounds saw to it
            preferences = np.array(list(request.preferences), dtype=np.float64)  # a list: 3× faster than the field
            if preferences.shape != (len(self.versions),):
                raise Rejected(
                    grpc.StatusCode.INVALID_ARGUMENT,
                    f"feedback needs one accuracy per model version ({len(self.versions)}), got {len(preferences)}",
                )
            losses = np.array(list(request.losses), dtype=np.float64)  # finite, ≥ 0: the bounds saw to it
            if losses.shape not in ((0,), (len(self.versions),)):
                raise Rejected(
                    grpc.StatusCode.INVALID_ARGUMENT,
                    f"feedback needs one loss per model version ({len(self.versions)}) or none, got {len(losses)}",
                )
            histogram = np.array(list(request.label_histogram), dtype=np.int64)
            if histogram.sum() != request.num_samples:
                raise Rejected(
                    grpc.StatusCode.INVALID_ARGUMENT, "feedback needs a label histogram summing to num_samples"
                )
            self.feedbacks[request.vehicle_id] = Feedback(
                request.vehicle_id,
                int(request.num_samples),
                histogram,
                float(request.batch_seconds),
                preferences,
                losses,
            )
            self.samples[request.vehicle_id] = int(request.num_samples)
            self._arrived(request.vehicle_id)

    async def _upload(self, raw_iterator, context, caller: Caller) -> pb.Ack:
        header, read_tensor = await read_update(raw_iterator, self.limits, self.max_bytes)
        sender = header.vehicle_id
        check_protocol(header.protocol_version, f"vehicle {sender}")
        authorize(caller, sender)
        with self._cond:
            self._known(sender)
            self._check_round(header.round)
            if self.phase != "train":
                raise Rejected(
                    grpc.StatusCode.FAILED_PRECONDITION,
                    f"round {header.round} is not collecting uploads now (closed or not started)",
                )
            plan = self.plans.get(sender)
            if plan is None or plan.role not in UPLOADING_ROLES:
                role = plan.role if plan is not None else "not scheduled"
                hint = ": members send their update to their cluster-head's V2V service" if role == "member" else ""
                raise Rejected(
                    grpc.StatusCode.FAILED_PRECONDITION,
                    f"vehicle {sender} has no upload to the MEC in round {header.round} (role: {role}){hint}",
                )
            if sender in self.uploads:
                raise Rejected(
                    grpc.StatusCode.ALREADY_EXISTS, f"vehicle {sender} already uploaded in round {header.round}"
                )
            if header.model_version != plan.model_version:
                raise Rejected(
                    grpc.StatusCode.INVALID_ARGUMENT,
                    f"vehicle {sender} was planned to train model version {plan.model_version}, sent {header.model_version}",
                )
            contributors, rejected_members = tuple(header.contributors), tuple(header.rejected_members)
            self._check_contributors(plan, contributors, header.num_samples)
            if len(set(rejected_members)) != len(rejected_members) or not set(rejected_members) <= set(
                plan.members
            ) - set(contributors):
                raise Rejected(
                    grpc.StatusCode.INVALID_ARGUMENT,
                    "rejected_members must name planned members that are not contributors, each once",
                )
            losses = reported_losses(header)
            if not set(losses) <= {sender, *plan.members}:
                raise Rejected(
                    grpc.StatusCode.INVALID_ARGUMENT, f"member losses name vehicles outside the cluster of {sender}"
                )
        delta = await read_tensor()  # outside the lock: the data arrives at the sender's pace
        with self._cond:
            if sender in self.uploads or self.plans.get(sender) is not plan:
                raise Rejected(
                    grpc.StatusCode.ALREADY_EXISTS, f"vehicle {sender} already uploaded in round {header.round}"
                )
            # kept even when late: settle() refuses it, and its losses still count (its vehicles trained)
            self.uploads[sender] = Upload(
                sender,
                Update(delta, int(header.num_samples), plan.model_version),
                contributors,
                losses,
                rejected_members,
            )
            self._arrived(sender)
            if not on_time(plan.arrival_s, plan.deadline_s):
                raise Rejected(
                    grpc.StatusCode.DEADLINE_EXCEEDED,
                    f"deadline missed: vehicle {sender}'s upload arrives at emulated {plan.arrival_s:.3f} s, "
                    f"after its deadline {plan.deadline_s:.3f} s",
                )
        return pb.Ack(detail=f"update of {len(contributors)} vehicle(s) received", protocol_version=PROTOCOL_VERSION)

    def _check_contributors(self, plan: VehiclePlan, contributors: tuple[int, ...], num_samples: int) -> None:
        allowed = {plan.vehicle_id, *plan.members}
        if (
            not contributors
            or contributors[0] != plan.vehicle_id
            or len(set(contributors)) != len(contributors)
            or not set(contributors) <= allowed
        ):
            log.warning(
                "refused upload of %d: contributors %s, planned members %s",
                plan.vehicle_id,
                quoted(list(contributors)),
                sorted(plan.members),
            )
            raise Rejected(
                grpc.StatusCode.INVALID_ARGUMENT,
                "contributors must start with the sender and name only its planned members, each once",
            )
        if revoked := [c for c in contributors if self.links[c].serial in self.gate.revoked]:  # judged at the header
            log.warning("refused upload of %d: it carries revoked vehicle(s) %s", plan.vehicle_id, revoked)
            raise Rejected(grpc.StatusCode.PERMISSION_DENIED, "not authorized: the update carries a revoked vehicle's")
        expected = sum(self.samples.get(c, 0) for c in contributors)
        if num_samples != expected:
            log.warning(
                "refused upload of %d: num_samples %d, contributors' Step 1 total %d",
                plan.vehicle_id,
                num_samples,
                expected,
            )
            raise Rejected(
                grpc.StatusCode.INVALID_ARGUMENT, "num_samples is not the total its contributors reported in Step 1"
            )

    # -- the engine's side (Fleet) ------------------------------------------------

    def wait_for_vehicles(self, count: int, timeout_s: float) -> list[int]:
        """Return the ids of connected vehicles once ``count`` are connected or the timeout passes."""
        with self._cond:
            self._cond.wait_for(lambda: len(self._live) >= count, timeout=timeout_s)
            return self._connected()

    def live_sessions(self) -> int:
        """Return how many vehicles' sessions are connected now."""
        return len(self._live)

    def vehicles_lost(self) -> int:
        """Return how many joined vehicles are not connected now (died, or went away, and did not come back)."""
        with self._cond:
            return len(self.links) - len(self._live)

    def _connected(self) -> list[int]:
        return sorted(self._live)

    def feedback(self, round_index: int, versions: Sequence[np.ndarray]) -> list[Feedback]:
        with self._cond:
            self.round, self.phase = round_index, "feedback"
            self._set_versions(versions)
            self.feedbacks = {}
            targets = self._connected()
            self._awaiting = set(targets)
            evaluate = pb.Instruction(
                kind=pb.Instruction.EVALUATE,
                round=round_index,
                num_versions=len(versions),
                models=self._inline_models(),
            )  # one message, the same for every vehicle
            send_all([(self.links[k], evaluate) for k in targets])
            self._cond.wait_for(lambda: not self._awaiting, timeout=self.grace_s)
            self.phase, self._awaiting = "idle", set()
            return [self.feedbacks[k] for k in sorted(self.feedbacks)]

    def _inline_models(self) -> list[pb.TensorChunk]:
        """Return the versions as EVALUATE carries them: whole, when all of them fit in INLINE_MODEL_BYTES."""
        if sum(v.nbytes for v in self.versions) > INLINE_MODEL_BYTES:
            return []  # each vehicle fetches them (FetchModel), at the pace of its own link
        return [chunk for version in range(len(self.versions)) for chunk in self._version_chunks(version)]

    def _version_chunks(self, version: int) -> list[pb.TensorChunk]:
        """Under the lock: model ``version`` as chunks, serialized once per round and version however often sent."""
        if version not in self._chunks:
            self._chunks[version] = list(tensor_chunks(self.versions[version]))
        return self._chunks[version]

    def _set_versions(self, versions: Sequence[np.ndarray]) -> None:
        new = [np.asarray(v, dtype=np.float32) for v in versions]
        if len(new) != len(self.versions) or any(not np.array_equal(a, b) for a, b in zip(new, self.versions)):
            self.versions, self._chunks = new, {}

    def open_round(self, plan: RoundPlan, versions: Sequence[np.ndarray]) -> None:
        """Start collecting the uploads of ``plan`` (Steps 4–5)."""
        with self._cond:
            self.round, self.phase = plan.round_index, "train"
            self._set_versions(versions)
            self.plans = plan.by_id()
            self.uploads = {}

    def execute(self, plan: RoundPlan, versions: Sequence[np.ndarray]) -> RoundOutcome:
        self._await_quorum(plan.round_index)
        if self.on_plan is not None:
            self.on_plan(plan)
        self.open_round(plan, versions)
        with self._cond:
            revoked = serials_to_wire(self.gate.revoked)  # a head refuses them too, CRL of its own or not
            send_all(
                [
                    (
                        self.links[p.vehicle_id],
                        pb.Instruction(
                            kind=pb.Instruction.TRAIN,
                            round=plan.round_index,
                            plan=self._plan_message(p),
                            revoked_serials=revoked if p.role == "head" else (),
                        ),
                    )
                    for p in plan.vehicles
                    if self._is_connected(p.vehicle_id)
                ]
            )
            senders = uploaders(plan)
            self._awaiting = {p.vehicle_id for p in senders if self._is_connected(p.vehicle_id)}
            # The round's emulated timeline (scaled, when processes wait it) plus the grace.
            ends = [min(p.arrival_s, p.deadline_s) for p in senders]
            emulated_s = max((e for e in ends if np.isfinite(e)), default=0.0)
            self._cond.wait_for(lambda: not self._awaiting, timeout=self.time_scale * emulated_s + self.grace_s)
            self.phase, self._awaiting = "idle", set()
            return settle(plan, self.uploads)

    def _await_quorum(self, round_index: int) -> None:
        """Raise QuorumLost unless ``quorum`` vehicles are connected (or come back within the grace)."""
        with self._cond:
            if self._cond.wait_for(lambda: len(self._live) >= self.quorum, timeout=self.grace_s):
                return
            connected = len(self._connected())
        raise QuorumLost(
            f"quorum lost in round {round_index}: {connected} of {self.max_vehicles} vehicles connected, "
            f"network.quorum needs {self.quorum}"
        )

    def revoke(self, revoked: frozenset[int]) -> list[int]:
        """Refuse these certificate serials from now on and end their sessions; tell every other connected vehicle
        (REVOKE: a head refuses a revoked member's update in the round under way); return the vehicles cut off."""
        self.gate.revoke(revoked)
        with self._cond:
            cut = sorted(k for k, link in self.links.items() if link.serial in self.gate.revoked and k in self._live)
            told = pb.Instruction(
                kind=pb.Instruction.REVOKE, round=self.round, revoked_serials=serials_to_wire(self.gate.revoked)
            )
            send_all([(self.links[k], None if k in cut else told) for k in self._connected()])
        return cut

    def _arrived(self, vehicle_id: int) -> None:
        """Under the lock: ``vehicle_id``'s feedback or upload is in; wake the engine once the last one is."""
        self._awaiting.discard(vehicle_id)
        if not self._awaiting:
            self._cond.notify_all()

    def _is_connected(self, vehicle_id: int) -> bool:
        return vehicle_id in self._live

    def _plan_message(self, p: VehiclePlan) -> pb.Plan:
        head = self.links.get(p.head_id)
        return pb.Plan(
            role=p.role,
            model_version=p.model_version,
            head_id=p.head_id,
            head_address=head.v2v_address if head is not None else "",
            members=[
                pb.MemberSlot(
                    vehicle_id=m,
                    arrival_s=self.plans[m].arrival_s,
                    deadline_s=self.plans[m].deadline_s,
                    num_samples=self.samples.get(m, 0),
                    weight=self.plans[m].weight,
                )
                for m in p.members
            ],
            weight=p.weight,
            resource_blocks=list(p.resource_blocks),
            ready_s=p.ready_s,
            arrival_s=p.arrival_s,
            deadline_s=p.deadline_s,
            collect_deadline_s=p.collect_deadline_s,
            member_wait_s=self.grace_s / 2,
        )

    def shutdown(self) -> None:
        """Tell every connected vehicle to stop; return once all closed their stream (or the grace passed)."""
        with self._cond:
            send_all(
                [(link, pb.Instruction(kind=pb.Instruction.SHUTDOWN, round=self.round)) for link in self.links.values()]
            )
            self._cond.wait_for(lambda: not self._live, timeout=self.grace_s)
            send_all([(link, None) for link in self.links.values()])  # release any stream still held


def peer_host(peer: str) -> str:
    """Return the host part of a gRPC peer string ("ipv4:10.0.0.2:5123", "ipv6:[::1]:5123")."""
    address = peer.split(":", 1)[1] if peer.startswith(("ipv4:", "ipv6:")) else peer
    return address.rsplit(":", 1)[0]


def serve(
    fleet: RemoteFleet,
    listen: str,
    max_message_bytes: int,
    tls: Tls | None = None,
    extra_handlers: Sequence[grpc.GenericRpcHandler] = (),
    interceptors: Sequence[grpc.aio.ServerInterceptor] = (),
) -> tuple[AsyncServer, int]:
    """Start the MEC service on ``listen`` (port 0 = any free port, over mTLS with ``tls``); return it and the port.

    It serves on this process's asyncio loop (:mod:`cvfl.transport.aio`): an open stream
    costs a coroutine, not a thread. Its gate holds at most the calls the fleet's vehicles
    may hold at once (:func:`~cvfl.transport.guard.fleet_calls`), and refuses the rest before they read anything:
    there is no pool of gRPC's own (``maximum_concurrent_rpcs``), which counted refused and
    unjudged calls too, so that any caller could fill it. It accepts at most
    :func:`~cvfl.transport.guard.fleet_connections` connections of the fleet's size. CvflError
    when the port is taken (one server per port). ``extra_handlers`` serve beside it (health, reflection:
    :mod:`cvfl.transport.probes`), every call passing ``interceptors`` (metrics).
    """
    connections = fleet_connections(fleet.max_vehicles)
    options = server_options(max_message_bytes, connections, fleet.limits)
    return aio.serve([*fleet.handlers(), *extra_handlers], listen, options, tls, interceptors=interceptors)
