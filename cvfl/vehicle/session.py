"""A joined vehicle's session: the instructions it follows round by round (Steps 1 and 4), as member, head or
direct uploader, and the calls it makes to the MEC and to its cluster-head."""

from __future__ import annotations

import asyncio
import functools
import logging
import time
from collections.abc import Awaitable, Callable

import grpc
import numpy as np
import torch

from cvfl.core.config import Config
from cvfl.core.errors import CvflError, ProtocolError
from cvfl.learning.attacks import attack_of
from cvfl.rounds.heads import head_upload, load_head_rule
from cvfl.transport.bounds import Limits, quoted, run_limits
from cvfl.transport.codec import CodecError
from cvfl.transport.pki import vehicle_host_name
from cvfl.transport.revocation import serials_from_wire
from cvfl.transport.tls import Tls, open_aio_channel
from cvfl.transport.wire import PROTOCOL_VERSION, channel_options, read_tensor, received, update_chunks
from cvfl.v1 import cvfl_pb2 as pb
from cvfl.v1 import cvfl_pb2_grpc as rpc
from cvfl.vehicle.agent import VehicleAgent
from cvfl.vehicle.host import SharedData
from cvfl.vehicle.monitor import VehicleMonitor
from cvfl.vehicle.round_log import RoundLog, RoundPart, refusal
from cvfl.vehicle.v2v import HeadService

log = logging.getLogger("cvfl.vehicle")

TRANSIENT = (
    grpc.StatusCode.UNAVAILABLE,
    grpc.StatusCode.DEADLINE_EXCEEDED,
    grpc.StatusCode.RESOURCE_EXHAUSTED,
    grpc.StatusCode.CANCELLED,
)
"""Refusals a vehicle retries: the server is away, busy, or cut the call short."""

MAX_BYTES = 4 * 1024 * 1024
"""The most a message from the MEC or a head may be (gRPC's default receive limit)."""
# refusals that say "not now" rather than "no": the call is repeated within its budget
_BUSY_OR_AWAY = frozenset({grpc.StatusCode.RESOURCE_EXHAUSTED, grpc.StatusCode.UNAVAILABLE})
# refusals that say "too late": the channel's verdict on an update, told in the round's line, not a warning
_TOO_LATE = frozenset({grpc.StatusCode.DEADLINE_EXCEEDED, grpc.StatusCode.FAILED_PRECONDITION})


def _model(chunks, limits: Limits) -> np.ndarray:
    """Return the model the server's chunks carry; ProtocolError if it is not one of this run's."""
    try:
        return read_tensor(chunks, limits)
    except CodecError as exc:
        raise ProtocolError(f"the server sent a model this vehicle cannot use: {exc}") from None


class VehicleSession:
    """A joined vehicle: its agent, its head service and the instructions it follows (on the event loop).

    Training and evaluation run on the process's compute thread (``shared.compute``), one vehicle at a time, on the
    process's one model (``shared.take``).
    """

    def __init__(
        self,
        vehicle_id: int,
        config: Config,
        mec: rpc.MecStub,
        head: HeadService,
        num_parameters: int,
        tls: Tls | None,
        attack: tuple[str | None, float | None],
        shared: SharedData,
        config_key: str,
        round_log: RoundLog | None = None,
        monitor: VehicleMonitor | None = None,
    ) -> None:
        self.vehicle_id = vehicle_id
        self.monitor = monitor  # the process's metrics (--metrics-listen), shared by a host's vehicles
        self.round_log = round_log or RoundLog()
        self.rounds = config.run.rounds  # Step 1 of round rounds + 1 is the final evaluation, not a round
        self.tls = tls
        self._heads: dict[tuple[str, int], grpc.aio.Channel] = {}  # (address, head id) → channel to its V2V service
        self._stream: grpc.aio.StreamStreamCall | None = None  # the session: instructions in, feedback out
        self.mec = mec
        self.head = head
        self.num_parameters = num_parameters
        self.limits = run_limits(config, num_parameters)  # what every field the server or a head sends may be
        self.grace_s = config.network.grace_s
        self.time_scale = config.network.time_scale
        torch.set_num_threads(config.training.threads)
        self.head_rule = load_head_rule(config)  # the algorithm's head tier: what this vehicle runs as cluster-head
        self.shared = shared  # with the other vehicles of this process: data set, model, models fetched, compute thread
        self.model, self.agent = shared.take(
            config,
            config_key,
            vehicle_id,
            lambda task, data: VehicleAgent(
                data, task, config.training, config.run.seed, attack_of(config, vehicle_id, *attack)
            ),
        )

    async def follow(self) -> bool:
        """Follow the server's instruction stream; return True at SHUTDOWN, False when the session was lost.

        The session is one stream each way (``Session``): instructions come in, Step 1 feedback goes out.
        """
        stream = self._stream = self.mec.Session()
        instructions: asyncio.Queue = asyncio.Queue()
        reader = asyncio.create_task(self._read(stream, instructions))
        try:
            await self._send(
                pb.SessionMessage(
                    subscribe=pb.SubscribeRequest(protocol_version=PROTOCOL_VERSION, vehicle_id=self.vehicle_id)
                )
            )
            while (instruction := await instructions.get()) is not None:
                if isinstance(instruction, Exception):
                    raise instruction
                if instruction.kind == pb.Instruction.SHUTDOWN:
                    log.info("vehicle %d: shutdown", self.vehicle_id)
                    return True
                try:
                    if instruction.kind == pb.Instruction.EVALUATE:
                        if instruction.round <= self.rounds:
                            self.round_log.evaluated(self.vehicle_id, instruction.round)
                        await self._evaluate(instruction)
                    elif instruction.kind == pb.Instruction.TRAIN:
                        await self._take_part(instruction)
                except grpc.RpcError as exc:  # this round's part failed; the stream says whether the server is gone
                    log.warning(
                        "vehicle %d: round %d skipped: %s %s",
                        self.vehicle_id,
                        instruction.round,
                        exc.code().name,
                        quoted(exc.details()),
                    )
        except grpc.RpcError as exc:
            if exc.code() not in (
                grpc.StatusCode.UNAVAILABLE,
                grpc.StatusCode.ALREADY_EXISTS,
                grpc.StatusCode.FAILED_PRECONDITION,
            ):
                raise
        finally:
            reader.cancel()
            stream.cancel()  # closing our end is the acknowledgement of SHUTDOWN the server waits for
        return False  # the stream ended without SHUTDOWN: the server went away or ended this session

    async def _read(self, stream: grpc.aio.StreamStreamCall, instructions: asyncio.Queue) -> None:
        """Queue the session's instructions in order (None: it ended; an exception: how it failed), applying the
        revocations they carry at once: a head busy collecting its round refuses a member revoked meanwhile."""
        try:
            async for instruction in stream:
                received(instruction, self.limits, "the server")
                if revoked := serials_from_wire(instruction.revoked_serials):
                    self.head.gate.revoke(revoked)
                if instruction.kind != pb.Instruction.REVOKE:
                    instructions.put_nowait(instruction)
        except Exception as exc:  # an RpcError, or a server that breaks the protocol (ProtocolError)
            instructions.put_nowait(exc)
        else:
            instructions.put_nowait(None)

    async def _fetch(self, round_index: int, version: int) -> np.ndarray:
        """Return model ``version`` of the round (fetched once per process: Step 1 and training, and the other
        vehicles here, use the same), retrying transient refusals within the round's grace."""
        return await self.shared.models.get(round_index, version, lambda: self._fetch_now(round_index, version))

    def _sources(self, instruction: pb.Instruction) -> list[Callable[[], Awaitable[np.ndarray]]]:
        """Return, per version, how to get it: from the EVALUATE itself when it carries the versions, else FetchModel."""
        inline = list(instruction.models)
        if inline and len(inline) != instruction.num_versions:
            raise ProtocolError(
                f"the server's EVALUATE carries {len(inline)} models for {instruction.num_versions} versions"
            )

        async def carried(chunk: pb.TensorChunk) -> np.ndarray:
            return _model([chunk], self.limits)

        if inline:
            return [functools.partial(carried, chunk) for chunk in inline]
        return [functools.partial(self._fetch_now, instruction.round, v) for v in range(instruction.num_versions)]

    async def _fetch_now(self, round_index: int, version: int) -> np.ndarray:
        request = pb.FetchModelRequest(protocol_version=PROTOCOL_VERSION, round=round_index, model_version=version)
        deadline = time.monotonic() + self.grace_s
        while True:
            try:
                call = self.mec.FetchModel(request, timeout=max(deadline - time.monotonic(), 0.1))
                return _model([chunk async for chunk in call], self.limits)
            except grpc.RpcError as exc:
                if exc.code() not in TRANSIENT or time.monotonic() + 0.5 >= deadline:
                    raise
                log.warning("vehicle %d: fetching model %d: %s; retrying", self.vehicle_id, version, exc.code().name)
                await asyncio.sleep(0.5)

    async def _evaluate(self, instruction: pb.Instruction) -> None:
        versions = [
            await self.shared.models.get(instruction.round, v, fetch)
            for v, fetch in enumerate(self._sources(instruction))
        ]
        self.head.begin(instruction.round, None)
        preferences, losses = await self.shared.compute.run(
            lambda: self.agent.scores(self.model, versions)  # one pass per version, as cvfl simulate
        )
        feedback = pb.Feedback(
            protocol_version=PROTOCOL_VERSION,
            vehicle_id=self.vehicle_id,
            round=instruction.round,
            num_samples=self.agent.num_samples,
            label_histogram=[int(c) for c in self.agent.label_histogram],
            batch_seconds=self.agent.batch_seconds,
            preferences=[float(p) for p in preferences],
            losses=[float(x) for x in losses],
        )
        await self._send(pb.SessionMessage(feedback=feedback))
        if self.monitor is not None:
            self.monitor.evaluations.inc()

    async def _send(self, message: pb.SessionMessage) -> None:
        """Send ``message`` on the session; a session already broken says so on its read side, so it is logged."""
        if self._stream is None:
            raise RuntimeError(f"vehicle {self.vehicle_id}: a session message to send, but no session is open")
        try:
            await self._stream.write(message)
        except (grpc.RpcError, asyncio.InvalidStateError) as exc:
            log.warning("vehicle %d: session message not sent: %s", self.vehicle_id, exc)

    async def _wait_emulated(self, start: float, emulated_s: float) -> None:
        """With network.time_scale > 0, sleep until the scaled emulated time ``emulated_s`` of the round."""
        if self.time_scale > 0 and np.isfinite(emulated_s):
            await asyncio.sleep(max(0.0, start + self.time_scale * emulated_s - time.monotonic()))

    async def _take_part(self, instruction: pb.Instruction) -> None:
        """Train as planned and upload, and tell the round log what became of the update, whatever happens."""
        plan = instruction.plan
        part = RoundPart(instruction.round, plan.role, plan.head_id, len(plan.members))
        self.round_log.began(self.vehicle_id, part.round_index)
        try:
            part.lost = await self._train(instruction, part)
        except BaseException as exc:
            part.lost = refusal(exc)
            raise
        finally:
            self.round_log.took_part(self.vehicle_id, part)
            if self.monitor is not None:
                self.monitor.took_part(part.role, part.lost is not None, 4 * self.num_parameters)

    async def _train(self, instruction: pb.Instruction, part: RoundPart) -> str | None:
        """Train as planned and upload; return why the receiver did not take the update (None: it did)."""
        start = time.monotonic()
        plan, round_index = instruction.plan, instruction.round
        self.head.begin(round_index, plan)  # before training: members may be quicker than us
        params = await self._fetch(round_index, plan.model_version)
        update, loss = await self.shared.compute.run(
            lambda: self.agent.train(self.model, params, plan.model_version, round_index)
        )
        header = pb.UpdateHeader(
            protocol_version=PROTOCOL_VERSION,
            vehicle_id=self.vehicle_id,
            round=round_index,
            model_version=plan.model_version,
            num_samples=update.num_samples,
            train_loss=loss,
        )
        if plan.role == "member":
            await self._wait_emulated(start, plan.arrival_s)
            return await self._call(
                self._head_stub(plan.head_address, plan.head_id).Submit,
                lambda: update_chunks(header, update.delta),
                budget_s=plan.member_wait_s,
            )
        if plan.role == "head":
            # aggregated when its upload leaves (its emulated arrival): without a member revoked meanwhile
            await self._wait_emulated(start, plan.arrival_s)
            collect_wait_s = max(0.0, start + self.time_scale * plan.collect_deadline_s - time.monotonic())
            accepted, losses = await self.head.collect(collect_wait_s + plan.member_wait_s)
            accepted = self.agent.as_head(accepted, round_index)
            weight = {slot.vehicle_id: slot.weight for slot in plan.members}  # bounded claims, as the MEC planned
            own = update
            cluster = await self.shared.compute.run(
                lambda: head_upload(self.head_rule, own, plan.weight, accepted, weight)
            )
            kept, left_out = cluster.kept, cluster.left_out
            part.aggregated = len(kept)
            # the header states the claims (the MEC checks them); the aggregate weighs the bounded ones
            header.num_samples = update.num_samples + sum(accepted[m].num_samples for m in kept)
            update = cluster.update
            header.member_losses_ids.extend(sorted(losses))  # refused members trained too: train_loss counts them
            header.member_losses.extend(losses[m] for m in sorted(losses))
            header.contributors.extend([self.vehicle_id, *kept])
            header.rejected_members.extend(left_out)
        else:
            header.contributors.append(self.vehicle_id)
        await self._wait_emulated(start, plan.arrival_s)
        return await self._call(self.mec.Upload, lambda: update_chunks(header, update.delta))

    def _head_stub(self, address: str, head_id: int) -> rpc.V2VStub:
        """Return a stub of head ``head_id``'s V2V service at ``address``; its channel is kept for later rounds.

        With TLS the head must prove it is the vehicle the MEC planned, whatever address it has.
        """
        key = (address, head_id)
        if key not in self._heads:
            self._heads[key] = open_aio_channel(
                address, self.tls, channel_options(MAX_BYTES), host_name=vehicle_host_name(head_id)
            )
        return rpc.V2VStub(self._heads[key])

    async def close(self) -> None:
        """Close the channels to heads."""
        for channel in self._heads.values():
            await channel.close()
        self._heads.clear()

    async def _call(self, method, make_request: Callable, budget_s: float | None = None) -> str | None:
        """Send ``make_request()``; return the receiver's refusal (None: it took it), not raise it: a late update is
        the channel's verdict, not a crash. Refusals other than "too late" are also logged as warnings.

        A receiver too busy to take the call (RESOURCE_EXHAUSTED) or out of reach for a moment (UNAVAILABLE: a
        connection that is still being made or that broke mid-stream) is asked again, with a fresh request, until
        ``budget_s`` (default: the round's grace) has passed. A receiver that already holds the update answers the
        repeat ALREADY_EXISTS, so a retry never counts twice (and the update counts as taken).
        """
        deadline = time.monotonic() + (self.grace_s if budget_s is None else budget_s)
        pause_s, repeated = 0.2, False
        while True:
            try:
                reply = await method(make_request(), timeout=max(deadline - time.monotonic(), 0.1), wait_for_ready=True)
                break
            except grpc.RpcError as exc:
                if exc.code() in _BUSY_OR_AWAY and time.monotonic() + pause_s < deadline:
                    await asyncio.sleep(pause_s)
                    pause_s, repeated = min(2 * pause_s, 2.0), True
                    continue
                if repeated and exc.code() == grpc.StatusCode.ALREADY_EXISTS:
                    return None  # an earlier attempt arrived
                if exc.code() not in _TOO_LATE:
                    log.warning(
                        "vehicle %d: %s refused: %s %s",
                        self.vehicle_id,
                        getattr(method, "_method", "call"),
                        exc.code().name,
                        quoted(exc.details()),
                    )
                return refusal(exc)
        try:
            received(reply, self.limits, "the receiver")
        except CvflError as exc:  # a head's reply: its word on the update is not to be trusted, its members go on
            log.warning("vehicle %d: %s", self.vehicle_id, exc)
            return "the receiver's reply is out of bounds"
        return None
