"""LeRobot's async-inference policy server, for plugin policies and for several robot clients at once.

LeRobot 0.6.1's `PolicyServer` (gRPC, `lerobot.transport` protocol) refuses any policy type outside
its `SUPPORTED_POLICIES` list (so `retovla`), and it serves one client: one observation queue, one
policy, and `Ready` resets the server, so with two robots connected one can receive the actions
computed from the other's observation. `RetoVLAPolicyServer` subclasses it and overrides only the
RPC handlers: the same gRPC service and messages, carrying `RemotePolicyConfig` / `TimedObservation` /
`TimedAction` payloads (`retovla robot-client` is LeRobot's `RobotClient` with the safe wire format), with

- any policy type LeRobot's factory knows, plugins included (registered at start);
- per-client state keyed by the gRPC peer (the client's connection: robot processes have their own;
  several channels inside one process need `grpc.use_local_subchannel_pool`): its own observation
  queue, features, chunk length and last processed observation; a checkpoint is loaded once and
  shared by the clients that name it;
- inference serialised by one lock (one model, one set of cores), through LeRobot's own
  `_predict_action_chunk` (pre-processor, `predict_action_chunk`, post-processor, timestamps);
- at most `max_clients` clients (a further `Ready` is refused with RESOURCE_EXHAUSTED); a client
  that cancels or disconnects mid-request is forgotten at once (no inference is spent on it if it had
  not started) and costs its own reply only; clients idle for `idle_timeout_s` make room for new ones;
- payloads in the safe wire format (`retovla.serving_wire`: JSON + safetensors, checked against the
  features the client declared and the loaded policy; every refusal is an INVALID_ARGUMENT naming the
  field, to that client only); LeRobot's pickled payloads only with `insecure_pickle` on loopback;
- a shared-secret token and TLS (`retovla.serving_auth`); a non-loopback bind needs the token.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable, Iterator
from concurrent import futures
from dataclasses import dataclass, field
from queue import Empty, Queue
from typing import Any

import grpc
from lerobot.async_inference.configs import PolicyServerConfig
from lerobot.async_inference.helpers import RemotePolicyConfig, TimedObservation, observations_similar
from lerobot.async_inference.policy_server import PolicyServer
from lerobot.transport import services_pb2, services_pb2_grpc
from lerobot.transport.utils import receive_bytes_in_chunks

from .serving_auth import TokenInterceptor, exposure_warnings, server_credentials
from .serving_wire import DEFAULT_MAX_MESSAGE_BYTES, LegacyPickleCodec, ObservationSchema, SafeCodec, WireError

#: gRPC's own cap on one message, above the payload limit (protobuf framing); streams are capped in total.
GRPC_FRAMING_BYTES = 64 * 1024


@dataclass
class ClientState:
    """What LeRobot's server keeps on `self`, per robot client."""

    queue: Queue = field(default_factory=lambda: Queue(maxsize=1))
    spec: RemotePolicyConfig | None = None
    schema: ObservationSchema | None = None
    loaded: tuple | None = None  # (policy, preprocessor, postprocessor)
    predicted: set = field(default_factory=set)
    last_processed: TimedObservation | None = None
    last_seen: float = field(default_factory=time.monotonic)


class RetoVLAPolicyServer(PolicyServer):
    """LeRobot's `PolicyServer` with per-client state and plugin policies (see the module docstring)."""

    def __init__(
        self,
        config: PolicyServerConfig,
        max_clients: int = 16,
        idle_timeout_s: float = 30.0,
        codec: SafeCodec | None = None,
        float32: bool = False,
    ):
        super().__init__(config)
        self.float32 = float32  # cast every loaded policy to float32 (exact for bfloat16 weights)
        self.idle_timeout_s = idle_timeout_s
        from lerobot.utils.import_utils import register_third_party_plugins

        register_third_party_plugins()
        self.max_clients = max_clients
        self.codec = codec or SafeCodec()
        self.clients: dict[str, ClientState] = {}
        self.loaded: dict[tuple, tuple] = {}
        self._clients_lock = threading.Lock()
        self._inference_lock = threading.Lock()
        self._load_lock = threading.Lock()

    def _client(self, context) -> ClientState:
        state = self.clients.get(context.peer())
        if state is None:
            context.abort(grpc.StatusCode.FAILED_PRECONDITION, "call Ready first (LeRobot's client handshake)")
        state.last_seen = time.monotonic()
        return state

    def _decoded(self, context, decode: Callable, *args) -> Any:
        """`decode(*args)`; a `WireError` becomes that client's INVALID_ARGUMENT, naming the field."""
        try:
            return decode(*args)
        except WireError as err:
            self.logger.warning(f"Client {context.peer()}: refused {err}")
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, str(err))

    @staticmethod
    def _expect_empty(request, context, rpc: str) -> None:
        if request.ByteSize():  # unknown fields count: an Empty that carries bytes is not LeRobot's client
            context.abort(
                grpc.StatusCode.INVALID_ARGUMENT, f"{rpc}: takes an empty message; got {request.ByteSize()} bytes"
            )

    def Ready(self, request, context):  # noqa: N802
        self._expect_empty(request, context, "Ready")
        peer = context.peer()
        with self._clients_lock:
            if peer not in self.clients and len(self.clients) >= self.max_clients:
                # gRPC tells no one when a connection closes: make room from clients idle for a while
                idle = [p for p, c in self.clients.items() if time.monotonic() - c.last_seen > self.idle_timeout_s]
                for p in idle:
                    del self.clients[p]
            if peer not in self.clients and len(self.clients) >= self.max_clients:
                context.abort(grpc.StatusCode.RESOURCE_EXHAUSTED, f"server full ({self.max_clients} clients)")
            self.clients[peer] = ClientState()  # a reconnecting client starts afresh; others are untouched
        self.logger.info(f"Client {peer} ready ({len(self.clients)} connected)")
        return services_pb2.Empty()

    def SendPolicyInstructions(self, request, context):  # noqa: N802
        state = self._client(context)
        spec = self._decoded(context, self.codec.policy_setup, request.data)
        loaded = self._load(spec, context)
        state.schema = self._decoded(context, self.codec.schema, spec, loaded[0].config)
        state.spec, state.loaded = spec, loaded
        self.logger.info(f"Client {context.peer()}: {spec.policy_type} from {spec.pretrained_name_or_path}")
        return services_pb2.Empty()

    def _load(self, spec: RemotePolicyConfig, context) -> tuple:
        """(policy, preprocessor, postprocessor) for a spec, loaded once per checkpoint and device."""
        from lerobot.policies import get_policy_class, make_pre_post_processors

        key = (spec.policy_type, str(spec.pretrained_name_or_path), spec.device, tuple(sorted(spec.rename_map.items())))
        with self._load_lock:
            if key not in self.loaded:
                try:
                    policy = get_policy_class(spec.policy_type).from_pretrained(spec.pretrained_name_or_path)
                except Exception as err:  # unknown type, missing or broken checkpoint: that client's error only
                    context.abort(grpc.StatusCode.INVALID_ARGUMENT, f"cannot load {spec.policy_type!r} policy: {err}")
                if self.float32:
                    policy.float()  # bfloat16 weights on a CPU without bfloat16 instructions: cpu_bfloat16.py
                policy.to(spec.device)
                device = {"device": spec.device}
                pre, post = make_pre_post_processors(
                    policy.config,
                    pretrained_path=spec.pretrained_name_or_path,
                    preprocessor_overrides={
                        "device_processor": device,
                        "rename_observations_processor": {"rename_map": spec.rename_map},
                    },
                    postprocessor_overrides={"device_processor": device},
                )
                self.loaded[key] = (policy, pre, post)
        return self.loaded[key]

    def SendObservations(self, request_iterator, context):  # noqa: N802
        state = self._client(context)
        if state.spec is None:
            context.abort(grpc.StatusCode.FAILED_PRECONDITION, "send policy instructions before observations")
        obs = self._decoded(context, self._receive, request_iterator, state.schema)
        if obs is None:  # the client went away mid-stream
            return services_pb2.Empty()
        if self._accept(state, obs):
            if state.queue.full():
                with contextlib.suppress(Empty):
                    state.queue.get_nowait()  # only the latest observation is worth an inference
            state.queue.put(obs)
        return services_pb2.Empty()

    def _receive(self, request_iterator, schema: ObservationSchema | None) -> TimedObservation | None:
        """LeRobot's chunk reassembly, capped at the codec's size limit, then the codec's decoder."""
        try:
            received = receive_bytes_in_chunks(
                _capped(request_iterator, self.codec.max_bytes), None, threading.Event(), self.logger
            )
        except WireError:  # over the size limit
            raise
        except ValueError as err:  # LeRobot's reassembly refuses an unknown transfer_state
            raise WireError("Observation.transfer_state", str(err)) from None
        return None if received is None else self.codec.observation(received, schema)

    def _accept(self, state: ClientState, obs: TimedObservation) -> bool:
        """LeRobot's filter, per client: must_go, or new and not too similar to the last one processed."""
        if obs.must_go or state.last_processed is None:
            return True
        if obs.get_timestep() in state.predicted:
            return False
        return not observations_similar(obs, state.last_processed, lerobot_features=state.spec.lerobot_features)

    def GetActions(self, request, context):  # noqa: N802
        self._expect_empty(request, context, "GetActions")
        state = self._client(context)
        if state.loaded is None:
            context.abort(grpc.StatusCode.FAILED_PRECONDITION, "send policy instructions before asking for actions")
        peer, replied = context.peer(), threading.Event()

        def on_end():  # the RPC ended before our reply: the client cancelled or disconnected
            if not replied.is_set():
                with self._clients_lock:
                    if self.clients.get(peer) is state:
                        del self.clients[peer]  # it does Ready again when it comes back

        context.add_callback(on_end)
        try:
            obs = state.queue.get(timeout=self.config.obs_queue_timeout)
        except Empty:
            replied.set()
            return services_pb2.Empty()
        state.predicted.add(obs.get_timestep())
        with self._inference_lock:  # LeRobot's pipeline reads these off `self`
            if not context.is_active():  # gone while it waited: spend no inference on it
                return services_pb2.Empty()
            self.policy, self.preprocessor, self.postprocessor = state.loaded
            self.lerobot_features, self.actions_per_chunk = state.spec.lerobot_features, state.spec.actions_per_chunk
            chunk = self._predict_action_chunk(obs)
            state.last_processed = self.last_processed_obs
        replied.set()
        return services_pb2.Actions(data=self.codec.actions(chunk))


def _capped(chunks: Iterator, max_bytes: int) -> Iterator:
    """The observation stream's chunks, refused once they add up to more than `max_bytes`."""
    total = 0
    for chunk in chunks:
        total += len(chunk.data)
        if total > max_bytes:
            raise WireError("Observation.data", f"stream over the limit of {max_bytes} bytes (--max-message-mb)")
        yield chunk


def serve(
    host: str = "127.0.0.1",
    port: int = 8080,
    max_clients: int = 16,
    workers: int = 32,
    obs_queue_timeout: float = 2.0,
    idle_timeout_s: float = 30.0,
    token: str | None = None,
    tls: tuple[bytes, bytes] | None = None,
    insecure_pickle: bool = False,
    max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
    float32: bool = False,
) -> tuple[grpc.Server, RetoVLAPolicyServer]:
    """Start the server (non-blocking); returns (grpc server, servicer). `server.stop(0)` ends it.

    `token`: the shared secret every call must carry; required unless `host` is loopback. `tls`: (PEM
    certificate, PEM key). `insecure_pickle`: LeRobot's pickled payloads, refused unless `host` is
    loopback. `max_message_bytes`: the largest payload accepted (also gRPC's per-message cap). `float32`:
    cast every policy to float32 when it is loaded (exact; for bfloat16 checkpoints on CPUs without
    bfloat16 instructions, where it is several times faster: docs/performance.md).
    """
    warnings = exposure_warnings(host, token, tls is not None, insecure_pickle)
    # LeRobot's config refuses port 0 ("any free port"); it only describes the server, the bind is below
    config = PolicyServerConfig(host=host, port=port or 8080, obs_queue_timeout=obs_queue_timeout)
    codec = (LegacyPickleCodec if insecure_pickle else SafeCodec)(max_message_bytes)
    servicer = RetoVLAPolicyServer(
        config, max_clients=max_clients, idle_timeout_s=idle_timeout_s, codec=codec, float32=float32
    )
    for warning in warnings:
        servicer.logger.warning(warning)
    limit = max_message_bytes + GRPC_FRAMING_BYTES
    server = grpc.server(
        futures.ThreadPoolExecutor(max_workers=workers),
        interceptors=[TokenInterceptor(token)] if token is not None else None,
        options=[("grpc.max_receive_message_length", limit), ("grpc.max_send_message_length", limit)],
    )
    services_pb2_grpc.add_AsyncInferenceServicer_to_server(servicer, server)
    address = f"{host}:{port}"
    bound = server.add_secure_port(address, server_credentials(*tls)) if tls else server.add_insecure_port(address)
    if bound == 0:
        raise RuntimeError(f"cannot listen on {host}:{port} (in use?); pick another --port.")
    server.start()
    servicer.port = bound
    return server, servicer
