"""The ``cvfl-vehicle`` process: join the MEC, follow its instructions, train, upload.

The vehicle's data never leaves it: from the run's seed it derives which shards
of its *own copy* of the data set it holds (an emulation convenience, the same
assignment the server and ``cvfl simulate`` derive). Only updates travel.
"""

from __future__ import annotations

import json
import logging
import time
from concurrent.futures import ThreadPoolExecutor

import grpc
import numpy as np
import torch

from cvfl.common.config import Config, loads_config
from cvfl.common.errors import CvflError
from cvfl.common.memory import memory_line
from cvfl.common.population import make_population
from cvfl.common.task import load_task
from cvfl.common.wire import PROTOCOL_VERSION, channel_options, read_tensor, update_chunks
from cvfl.rounds.algorithm import load_algorithm
from cvfl.v1 import cvfl_pb2 as pb
from cvfl.v1 import cvfl_pb2_grpc as rpc
from cvfl.vehicle.agent import VehicleAgent
from cvfl.vehicle.v2v import HeadService

log = logging.getLogger("cvfl.vehicle")


class VehicleProcess:
    """One vehicle process: serve V2V, join the MEC, then follow its instructions as a :class:`VehicleSession`."""

    def __init__(self, server: str, vehicle_id: int, v2v_listen: str, v2v_advertise: str | None = None,
                 data_dir: str | None = None, join_timeout_s: float = 300.0) -> None:
        self.server_address = server
        self.vehicle_id = vehicle_id
        self.v2v_listen = v2v_listen
        self.v2v_advertise = v2v_advertise
        self.data_dir = data_dir
        self.join_timeout_s = join_timeout_s

    def run(self) -> None:
        """Serve until the server says SHUTDOWN or goes away."""
        max_bytes = 4 * 1024 * 1024
        channel = grpc.insecure_channel(self.server_address, options=channel_options(max_bytes))
        mec = rpc.MecStub(channel)
        # The V2V port is bound before joining (its address is announced at join) and serves once we know who we are.
        v2v = grpc.server(ThreadPoolExecutor(max_workers=8), options=channel_options(max_bytes))
        try:
            port = v2v.add_insecure_port(self.v2v_listen)
            host = self.v2v_listen.rsplit(":", 1)[0]
            address = self.v2v_advertise or f"{host}:{port}"
            try:
                grpc.channel_ready_future(channel).result(timeout=2.0)
            except grpc.FutureTimeoutError:
                log.warning("waiting for server %s (up to %.0f s)", self.server_address, self.join_timeout_s)
            reply = mec.Join(pb.JoinRequest(protocol_version=PROTOCOL_VERSION, vehicle_id=self.vehicle_id,
                                            v2v_address=address), wait_for_ready=True, timeout=self.join_timeout_s)
            vehicle_id = reply.vehicle_id  # the server assigns it when we asked with −1
            # Where the data set lies is this host's business, not the server's: its own --data-dir or the default lookup.
            config = loads_config(reply.config_toml, [f"run.data_dir={json.dumps(self.data_dir or '')}"])
            num_parameters = int(reply.num_parameters)
            head = HeadService(vehicle_id, num_parameters, max_bytes, plan_wait_s=config.network.grace_s / 2)
            v2v.add_generic_rpc_handlers(head.handlers())
            v2v.start()
            session = VehicleSession(vehicle_id, config, mec, head, num_parameters)
            log.info("vehicle %d joined, V2V at %s, %d samples", vehicle_id, address, session.agent.num_samples)
            while not session.follow():
                self._rejoin(mec, vehicle_id, address, reply.config_toml, config.network.reconnect_s)
        finally:
            v2v.stop(grace=1.0)
            channel.close()
            log.warning(memory_line(f"vehicle {self.vehicle_id}"))


    def _rejoin(self, mec: rpc.MecStub, vehicle_id: int, address: str, config_toml: str, reconnect_s: float) -> None:
        """Join the same run again after the server went away; raise CvflError when it does not come back."""
        log.warning("vehicle %d: server %s went away; rejoining for up to %.0f s", vehicle_id, self.server_address,
                    reconnect_s)
        deadline, pause_s = time.monotonic() + reconnect_s, 0.5
        while True:
            remaining_s = deadline - time.monotonic()
            try:
                # wait_for_ready waits for a connection; a call cut by a dying server fails anyway: retry it
                reply = mec.Join(pb.JoinRequest(protocol_version=PROTOCOL_VERSION, vehicle_id=vehicle_id,
                                                v2v_address=address), wait_for_ready=True, timeout=max(remaining_s, 0.0))
                break
            except grpc.RpcError as exc:
                gone = exc.code() in (grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.DEADLINE_EXCEEDED)
                if not gone:
                    raise
                if time.monotonic() + pause_s >= deadline:
                    raise CvflError(f"server {self.server_address} did not come back within network.reconnect_s = "
                                    f"{reconnect_s:g} s") from None
                time.sleep(pause_s)
                pause_s = min(2 * pause_s, 5.0)
        if reply.config_toml != config_toml:  # the run's identity: its whole resolved configuration
            raise CvflError(f"server {self.server_address} now runs another run (its configuration differs); "
                            f"start this vehicle again to join it")
        log.warning("vehicle %d rejoined the run", vehicle_id)


class VehicleSession:
    """A joined vehicle: its agent, its head service and the instructions it follows."""

    def __init__(self, vehicle_id: int, config: Config, mec: rpc.MecStub, head: HeadService,
                 num_parameters: int) -> None:
        self.vehicle_id = vehicle_id
        self.mec = mec
        self.head = head
        self.num_parameters = num_parameters
        self.grace_s = config.network.grace_s
        self.time_scale = config.network.time_scale
        torch.set_num_threads(config.training.threads)
        self.algorithm = load_algorithm(config)  # its head tier is what this vehicle runs as cluster-head
        task = load_task(config)
        data = make_population(config, task).vehicles[vehicle_id]
        self.agent = VehicleAgent(data, task, config.training, config.run.seed)
        if hasattr(task, "release"):
            task.release()  # the agent holds its own samples; the whole data set need not stay in memory
        self.model = task.build_model()
        # torch loads its compiler stack when the first optimizer is built (~1 s): do it now, not in round 1
        torch.optim.SGD(self.model.parameters(), lr=0.1)

    def follow(self) -> bool:
        """Follow the server's instruction stream; return True at SHUTDOWN or its end, False if the server went away."""
        stream = self.mec.Subscribe(pb.SubscribeRequest(protocol_version=PROTOCOL_VERSION, vehicle_id=self.vehicle_id))
        try:
            for instruction in stream:
                if instruction.kind == pb.Instruction.EVALUATE:
                    self._evaluate(instruction)
                elif instruction.kind == pb.Instruction.TRAIN:
                    self._train(instruction)
                elif instruction.kind == pb.Instruction.SHUTDOWN:
                    log.info("vehicle %d: shutdown", self.vehicle_id)
                    break
        except grpc.RpcError as exc:
            if exc.code() != grpc.StatusCode.UNAVAILABLE:
                raise
            return False
        return True

    def _fetch(self, round_index: int, version: int) -> np.ndarray:
        chunks = self.mec.FetchModel(pb.FetchModelRequest(protocol_version=PROTOCOL_VERSION, round=round_index,
                                                          model_version=version), timeout=self.grace_s)
        return read_tensor(chunks, self.num_parameters)

    def _evaluate(self, instruction: pb.Instruction) -> None:
        versions = [self._fetch(instruction.round, v) for v in range(instruction.num_versions)]
        self.head.begin(instruction.round, None)
        preferences = self.agent.evaluate(self.model, versions)
        self._call(self.mec.ReportFeedback, pb.Feedback(
            protocol_version=PROTOCOL_VERSION, vehicle_id=self.vehicle_id, round=instruction.round,
            num_samples=self.agent.num_samples, label_histogram=[int(c) for c in self.agent.label_histogram],
            batch_seconds=self.agent.data.batch_seconds, preferences=[float(p) for p in preferences],
        ))

    def _wait_emulated(self, start: float, emulated_s: float) -> None:
        """With network.time_scale > 0, sleep until the scaled emulated time ``emulated_s`` of the round."""
        if self.time_scale > 0 and np.isfinite(emulated_s):
            time.sleep(max(0.0, start + self.time_scale * emulated_s - time.monotonic()))

    def _train(self, instruction: pb.Instruction) -> None:
        start = time.monotonic()
        plan, round_index = instruction.plan, instruction.round
        self.head.begin(round_index, plan)  # before training: members may be quicker than us
        params = self._fetch(round_index, plan.model_version)
        update, loss = self.agent.train(self.model, params, plan.model_version, round_index)
        header = pb.UpdateHeader(protocol_version=PROTOCOL_VERSION, vehicle_id=self.vehicle_id, round=round_index,
                                 model_version=plan.model_version, num_samples=update.num_samples, train_loss=loss)
        if plan.role == "member":
            self._wait_emulated(start, plan.arrival_s)
            with grpc.insecure_channel(plan.head_address, options=channel_options(4 * 1024 * 1024)) as channel:
                self._call(rpc.V2VStub(channel).Submit, update_chunks(header, update.delta))
            return
        if plan.role == "head":
            collect_wait_s = max(0.0, start + self.time_scale * plan.collect_deadline_s - time.monotonic())
            accepted, losses = self.head.collect(collect_wait_s + plan.member_wait_s)
            members = sorted(accepted)
            update = self.algorithm.aggregate_head([update] + [accepted[m] for m in members])
            header.num_samples = update.num_samples
            header.member_losses_ids.extend(sorted(losses))  # refused members trained too: train_loss counts them
            header.member_losses.extend(losses[m] for m in sorted(losses))
            header.contributors.extend([self.vehicle_id, *members])
        else:
            header.contributors.append(self.vehicle_id)
        self._wait_emulated(start, plan.arrival_s)
        self._call(self.mec.Upload, update_chunks(header, update.delta))

    def _call(self, method, request) -> None:
        """Send, and log (not raise) a refusal: a late update is the channel's verdict, not a crash."""
        try:
            method(request, timeout=self.grace_s)
        except grpc.RpcError as exc:
            log.warning("vehicle %d: %s refused: %s %s", self.vehicle_id, getattr(method, "_method", "call"),
                        exc.code().name, exc.details())
