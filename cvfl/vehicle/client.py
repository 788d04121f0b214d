"""The ``cvfl-vehicle`` process: join the MEC, follow its instructions, train, upload.

The vehicle's data never leaves it: from the run's seed it derives which shards
of its *own copy* of the data set it holds (an emulation convenience, the same
assignment the server and ``cvfl simulate`` derive). Only updates travel.
"""

from __future__ import annotations

import asyncio
import json
import logging
import time
from collections.abc import Sequence

import grpc

from cvfl.core.config import loads_config
from cvfl.core.errors import CvflError, IdentityRefused, PeerUnreachable, ProtocolError
from cvfl.core.memory import memory_line
from cvfl.transport import aio
from cvfl.transport.bounds import Limits, quoted, run_limits
from cvfl.transport.guard import Gate, fleet_connections, in_fleet
from cvfl.transport.probes import NOT_SERVING, SERVING, V2V, Health, ProbeGate, probe_handlers
from cvfl.transport.telemetry import Telemetry
from cvfl.transport.tls import Tls, bind, open_aio_channel, refused_certificate
from cvfl.transport.wire import PROTOCOL_VERSION, channel_options, received, server_options
from cvfl.v1 import cvfl_pb2 as pb
from cvfl.v1 import cvfl_pb2_grpc as rpc
from cvfl.vehicle.allowed import check_code
from cvfl.vehicle.host import SharedData
from cvfl.vehicle.monitor import VehicleMonitor
from cvfl.vehicle.round_log import RoundLog
from cvfl.vehicle.session import MAX_BYTES, TRANSIENT, VehicleSession
from cvfl.vehicle.v2v import HeadService

log = logging.getLogger("cvfl.vehicle")

FIRST_PAUSE_S = 0.5
"""The pause after a first refused join; each next one doubles, up to 5 s (2 s while the server is not up yet)."""

V2V_CALLS = 64
"""Calls a head's V2V service admits at once (each member may hold one upload stream); its gate counts them."""

IDENTITY_REFUSALS = frozenset({grpc.StatusCode.PERMISSION_DENIED, grpc.StatusCode.UNAUTHENTICATED})
"""The server's refusals of who a vehicle is: its certificate names no vehicle of the run, or is revoked."""


def server_refusal(exc: grpc.RpcError, server: str) -> CvflError:
    """Return the one-line error of a vehicle whose server ended its part with ``exc``, of the class whose exit code
    says why (docs/exit-codes.md): its identity refused or revoked; the server away past every retry; else (another
    protocol version, a request the server calls invalid) the protocol."""
    code = exc.code()
    text = f"server {server}: {code.name} {quoted(exc.details())}"
    if code in IDENTITY_REFUSALS:
        return IdentityRefused(text)
    if code in TRANSIENT:
        return PeerUnreachable(text)
    return ProtocolError(text)


class VehicleProcess:
    """One vehicle: serve V2V, join the MEC, then follow its instructions as a :class:`VehicleSession`.

    It runs as a coroutine on its process's event loop (:mod:`cvfl.transport.aio`), with the
    other vehicles a host process carries (:mod:`cvfl.vehicle.host`); its calls are
    ``grpc.aio`` calls, so waiting for the server costs no thread. With ``tls`` both tiers
    are mutual TLS and ``vehicle_id`` must be the id its certificate names (−1: that id).
    ``allow_tasks`` / ``allow_algorithms`` are the plug-ins this vehicle agrees to run when
    the server's configuration names them. ``round_log`` tells the operator what the vehicle does
    (shared by the vehicles of a host).
    """

    def __init__(
        self,
        server: str,
        vehicle_id: int,
        v2v_listen: str,
        v2v_advertise: str | None = None,
        data_dir: str | None = None,
        join_timeout_s: float = 300.0,
        tls: Tls | None = None,
        allow_tasks: Sequence[str] = (),
        allow_algorithms: Sequence[str] = (),
        attack: tuple[str | None, float | None] = (None, None),
        shared: SharedData | None = None,
        report_memory: bool = True,
        round_log: RoundLog | None = None,
        revoked: frozenset[int] = frozenset(),
        telemetry: Telemetry | None = None,
        monitor: VehicleMonitor | None = None,
        health: Health | None = None,
    ) -> None:
        self.server_address = server
        self.vehicle_id = vehicle_id
        self.v2v_listen = v2v_listen
        self.v2v_advertise = v2v_advertise
        self.data_dir = data_dir
        self.join_timeout_s = join_timeout_s
        self.tls = tls
        self.allowed = (tuple(allow_tasks), tuple(allow_algorithms))
        self.attack = attack  # (kind, scale) of --attack: malicious whatever the config says
        self.shared = shared or SharedData()  # the data set and the compute thread, with the other vehicles here
        self.report_memory = report_memory  # a host reports its memory once, not per vehicle
        self.head_gate: Gate | None = None
        self.revoked = revoked  # the CA's revocation list as read so far (a head's gate refuses them)
        self.round_log = round_log or RoundLog()
        self.telemetry = telemetry  # the process's metrics (--metrics-listen): its V2V calls, its rounds
        self.monitor = monitor  # its rounds and updates, in that registry (one for a host's vehicles)
        # grpc.health.v1 of its V2V service: SERVING from the join to the run's end (also --health-listen's)
        self.health = health or Health([V2V])

    def run(self) -> None:
        """Serve until the server says SHUTDOWN, or raise CvflError (or the RpcError of :func:`server_refusal`) when it
        is gone for good (from any thread)."""
        aio.run(self.serve())

    async def serve(self) -> None:
        """:meth:`run`, on the process's event loop."""
        channel = open_aio_channel(self.server_address, self.tls, channel_options(MAX_BYTES))
        mec = rpc.MecStub(channel)
        # The V2V port is bound before joining (its address is announced at join) and serves once we know who we are.
        # sized before the run's configuration is known (it comes with the join): by the calls a head admits
        v2v = grpc.aio.server(
            options=server_options(MAX_BYTES, fleet_connections(V2V_CALLS)),
            interceptors=[self.telemetry.interceptor()] if self.telemetry is not None else None,
        )
        session: VehicleSession | None = None
        try:
            port = bind(v2v, self.v2v_listen, self.tls)
            host = self.v2v_listen.rsplit(":", 1)[0]
            address = self.v2v_advertise or f"{host}:0"
            if address.endswith(":0"):  # the port this vehicle bound (many vehicles of one host share its address)
                address = f"{address[:-2]}:{port}"
            reply = await self._join(
                mec,
                self.vehicle_id,
                address,
                self.join_timeout_s,
                f"did not let this vehicle join within {self.join_timeout_s:g} s",
                ready=False,
            )
            vehicle_id = reply.vehicle_id  # the server assigns it when we asked with −1 (with TLS: our certificate's)
            # Where the data set lies is this host's business, not the server's: its own --data-dir or the default lookup.
            config = loads_config(reply.config_toml, [f"run.data_dir={json.dumps(self.data_dir or '')}"])
            check_code(config, *self.allowed)
            num_parameters = int(reply.num_parameters)
            self.head_gate = Gate(
                tls=self.tls is not None,
                max_call_s=config.network.grace_s,
                revoked=self.revoked,
                admission=in_fleet(config.run.vehicles),
                max_calls=V2V_CALLS,
                first_message_s=config.network.first_message_s,
            )
            self.head_gate.revoke(self.revoked)  # what the watch read while the gate was being made
            head = HeadService(
                vehicle_id,
                num_parameters,
                MAX_BYTES,
                plan_wait_s=config.network.grace_s / 2,
                gate=self.head_gate,
                limits=run_limits(config, num_parameters),
            )
            probes = ProbeGate(self.tls is not None, lambda: self.head_gate.revoked if self.head_gate else frozenset())
            v2v.add_generic_rpc_handlers((*head.handlers(), *probe_handlers(self.health, [V2V], probes)))
            await v2v.start()
            # loading the data set and building the model take seconds: on the compute thread, not the loop
            session = await self.shared.compute.run(
                lambda: VehicleSession(
                    vehicle_id,
                    config,
                    mec,
                    head,
                    num_parameters,
                    self.tls,
                    self.attack,
                    self.shared,
                    reply.config_toml,
                    self.round_log,
                    self.monitor,
                )
            )
            self.health.set(SERVING)
            self.round_log.joined(vehicle_id, self.server_address, address, session.agent.num_samples)
            while not await session.follow():
                log.warning(
                    "vehicle %d: lost the server %s; rejoining for up to %.0f s",
                    vehicle_id,
                    self.server_address,
                    config.network.reconnect_s,
                )
                again = await self._join(
                    mec,
                    vehicle_id,
                    address,
                    config.network.reconnect_s,
                    f"did not come back within network.reconnect_s = {config.network.reconnect_s:g} s",
                )
                if again.config_toml != reply.config_toml:  # the run's identity: its whole resolved configuration
                    raise ProtocolError(
                        f"server {self.server_address} now runs another run (its configuration differs); "
                        f"start this vehicle again to join it"
                    )
                log.warning("vehicle %d rejoined the run", vehicle_id)
        finally:
            self.health.set(NOT_SERVING)
            if session is not None:
                self.round_log.finished(session.vehicle_id)
                await session.close()
            await v2v.stop(grace=1.0)
            await channel.close()
            if self.report_memory:
                log.info(memory_line(f"vehicle {self.vehicle_id}"))

    def revoke(self, revoked: frozenset[int]) -> None:
        """Refuse, as cluster-head, these certificates too (the CA's revocation list grew: any thread)."""
        self.revoked = self.revoked | revoked
        if self.head_gate is not None:
            self.head_gate.revoke(revoked)

    async def _join(
        self, mec: rpc.MecStub, vehicle_id: int, address: str, window_s: float, give_up: str, ready: bool = True
    ) -> pb.JoinReply:
        """Join the run, retrying for ``window_s`` while the server is away, busy or still holds our old session;
        then raise PeerUnreachable: the server ``give_up`` (IdentityRefused if another process holds this vehicle's
        session to the end). Until the channel has been ``ready``, tries do not wait for a connection (they fail at
        once, and are retried), so that a server certificate this vehicle refuses is said at once: it will not
        pass."""
        deadline, pause_s = time.monotonic() + window_s, FIRST_PAUSE_S
        while True:
            remaining_s = deadline - time.monotonic()
            try:
                # wait_for_ready waits for a connection; a call cut by a dying server fails anyway: retry it
                reply = await mec.Join(
                    pb.JoinRequest(protocol_version=PROTOCOL_VERSION, vehicle_id=vehicle_id, v2v_address=address),
                    wait_for_ready=ready,
                    timeout=max(remaining_s, 0.0),
                )
                return received(reply, Limits(), f"server {self.server_address}")  # any run's: ours is in it
            except grpc.RpcError as exc:
                refused = (
                    refused_certificate(exc.details() or "") if exc.code() == grpc.StatusCode.UNAVAILABLE else None
                )
                if refused:
                    raise IdentityRefused(
                        f"the server's certificate was refused: {refused} "
                        f"(server {self.server_address}; is --tls-dir this run's?)"
                    ) from None
                if not ready and exc.code() == grpc.StatusCode.UNAVAILABLE and pause_s == FIRST_PAUSE_S:
                    log.warning("waiting for server %s (up to %.0f s)", self.server_address, window_s)
                ready = ready or exc.code() != grpc.StatusCode.UNAVAILABLE  # not connected yet: keep asking
                if exc.code() not in (*TRANSIENT, grpc.StatusCode.ALREADY_EXISTS):
                    raise
                if time.monotonic() + pause_s >= deadline:
                    held = exc.code() == grpc.StatusCode.ALREADY_EXISTS  # a live session of this vehicle's, to the end
                    raise (IdentityRefused if held else PeerUnreachable)(
                        f"server {self.server_address} {give_up} ({exc.code().name})"
                    ) from None
                await asyncio.sleep(pause_s)
                pause_s = min(2 * pause_s, 5.0 if ready else 2.0)
