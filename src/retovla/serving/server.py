"""`retovla serve`: LeRobot 0.7's remote-inference policy server, for several robots at once.

LeRobot's server (`lerobot.remote_inference`: `load_deployment`, `SessionWorker`, `PolicyServer`, over
`lerobot.transport.ZenohTransport`) serves one operator-chosen checkpoint to ONE robot at a time: a
deployment has a single exclusive session, and a second robot is refused with a BUSY reply
(`AdmissionDeniedError`: "another client owns the deployment") until the first one closes or has been gone
for `idle_timeout_s`. Plugin policies (`retovla`) load through it as they are (it calls
`register_third_party_plugins` and LeRobot's policy factory).

`RetoVLAServer` keeps all of that and adds only what it lacks:

- several robots: `max_clients` session slots, each one LeRobot `SessionWorker` + `PolicyServer` (its own
  exclusive session, admission, deadlines, presence and cleanup, untouched), as instances of the same
  deployment on one Zenoh session and port. The checkpoint is loaded and warmed once (`load_deployment`);
  every slot has its own processors (LeRobot's runner treats them as session state) and shares the model,
  whose calls one lock serialises in arrival order (one model, one set of cores; a slot's deadline includes
  the wait).
  Discovery (`describe`) is answered by one free slot only, a different one for each robot that asks at
  the same time, so LeRobot's own client (`lerobot-rollout --inference.type=remote`) finds exactly one
  instance and is admitted to it. When every slot is taken, a robot is refused at admission with a BUSY
  reply saying so; it is never queued behind another robot's session. `max_clients=1` serves as LeRobot's
  server does.
- a refusal for every message LeRobot's codec refuses (pickles included), instead of silence (`screen`);
- a token and TLS as Zenoh configuration, and no bind off loopback without the token (`security`).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from copy import deepcopy
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from lerobot.inference import PolicyRunner
from lerobot.remote_inference import (
    ExecutionConfig,
    ModelConfig,
    PolicyServer,
    ServerConfig,
    SessionWorker,
    load_deployment,
)
from lerobot.remote_inference.codec import encode_message
from lerobot.remote_inference.protocol import ErrorCode, MessageType
from lerobot.transport import ZenohConfig, ZenohTransport
from lerobot.utils.import_utils import register_third_party_plugins

from .contract import deployment_features
from .screen import LEROBOT_LIMITS, limits_for, screen
from .security import endpoint, exposure_warnings, free_port, write_zenoh_security

logger = logging.getLogger(__name__)

#: Policy types whose chunk calls keep no state between calls (LeRobot's runner resets it per session), so
#: that one model can serve several sessions; other types are served by one session (`max_clients=1`).
SHAREABLE_TYPES = ("retovla", "smolvla")
#: How long a slot offered to one robot's discovery is kept from the next robot's (seconds).
OFFER_S = 3.0
#: Discovery queries a slot holds at once (LeRobot's server: 4, when one instance answers them all).
DESCRIBE_CAPACITY = 64
DROP = object()  # a query another slot answers: released without a reply of this one


class FairLock:
    """A lock granted in the order it was asked for, so that no robot's call waits behind more than one round."""

    def __init__(self) -> None:
        self._turn = threading.Condition()
        self._next = self._serving = 0

    def __enter__(self) -> FairLock:
        with self._turn:
            ticket, self._next = self._next, self._next + 1
            self._turn.wait_for(lambda: self._serving == ticket)
        return self

    def __exit__(self, *_: Any) -> None:
        with self._turn:
            self._serving += 1
            self._turn.notify_all()


class SharedPolicyRunner(PolicyRunner):
    """LeRobot's `PolicyRunner` for one session over a model other sessions share: its own processors, one lock.

    The processor pair is deep-copied together (a relative-action postprocessor keeps pointing at its own
    preprocessor step, as LeRobot copies its language pair); the policy module is the same object, and
    its calls (predict, query) hold `lock`. `reset` (LeRobot's, at admission, reset and close) does not
    wait for other sessions' calls: it resets this session's processors, and of the shared model only the
    action queue of `select_action`, which chunk calls of `SHAREABLE_TYPES` never read.
    """

    def __init__(self, base: PolicyRunner, lock: FairLock):
        preprocessor, postprocessor = deepcopy((base.preprocessor, base.postprocessor))
        caps = base.capabilities
        super().__init__(
            base.policy,
            preprocessor,
            postprocessor,
            action_interval=caps.action_interval,
            features=caps.features,
            action_feature=caps.action_feature,
            modes=caps.modes,
            robot_type=base.robot_type,
            max_text_input=base.max_text_input,
            max_text_output=base.max_text_output,
            language_enabled=caps.language,
        )
        self.lock = lock

    def predict(self, *args: Any, **kwargs: Any):
        with self.lock:
            return super().predict(*args, **kwargs)

    def query(self, *args: Any, **kwargs: Any) -> str:
        with self.lock:
            return super().query(*args, **kwargs)


class ScreenedChannel:
    """A LeRobot transport channel whose `get` first passes each item through `check`; the rest is the channel's.

    `check(item)` returns None (hand it to LeRobot's server), `DROP` (release a query unanswered), or
    bytes: for a query, its reply; for a subscription, published with `refuse`. Either way LeRobot's
    server never sees the item.
    """

    def __init__(self, inner: Any, check: Callable[[Any], Any], refuse: Callable[[bytes], None] | None = None):
        self.inner, self.check, self.refuse = inner, check, refuse

    def get(self, timeout: float | None = 0) -> Any:
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            remaining = None if deadline is None else max(0.0, deadline - time.monotonic())
            item = self.inner.get(remaining)  # raises queue.Empty as LeRobot's channel does
            payload = item.payload if self.refuse is None else item
            verdict = self.check(payload)
            if verdict is None:
                return item
            if self.refuse is not None:
                self.refuse(verdict)
            elif verdict is DROP:
                item.drop()
            else:
                item.reply(verdict)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)


class SlotTransport(ZenohTransport):
    """LeRobot's `ZenohTransport` for one slot: the server's shared Zenoh session, screened channels.

    `open` takes the server's session instead of opening one; `close` closes this slot's channels and
    presence token and leaves the session to the server.
    """

    def __init__(self, owner: RetoVLAServer, index: int):
        super().__init__(owner.transport.config)
        self.owner, self.index = owner, index
        self.ready = threading.Event()

    def open(self) -> SlotTransport:
        self._session = self.owner.transport.session
        return self

    def close(self) -> None:
        self._session = None  # the server closes the shared session after every slot has stopped
        super().close()

    def declare_queryable(self, key: str, capacity: int = 8, reply_timeout: float = 30.0) -> Any:
        surface = key.rsplit("/", 1)[-1]  # describe, open or control
        if surface == "describe":  # every slot hears every robot's discovery: room for a crowd arriving at once
            capacity = max(capacity, DESCRIBE_CAPACITY)
        inner = super().declare_queryable(key, capacity, reply_timeout)
        return ScreenedChannel(inner, lambda payload: self.owner.check_query(self.index, surface, payload))

    def subscribe(self, key: str, capacity: int = 2) -> Any:
        inner = super().subscribe(key, capacity)
        replies = {"/obs": "/act", "/language/request": "/language/result"}
        suffix = next((s for s in replies if key.endswith(s)), None)
        if suffix is None:
            return inner
        reply_key = key.removesuffix(suffix) + replies[suffix]
        return ScreenedChannel(
            inner,
            lambda payload: self.owner.check_data(self.index, key, payload),
            refuse=lambda refusal: self.publish(reply_key, refusal),
        )

    def declare_token(self, key: str):
        token = super().declare_token(key)
        self.ready.set()  # LeRobot's serve loop declares its presence last, after its endpoints
        return token


@dataclass
class Slot:
    """One robot session's place: LeRobot's worker and server, on this slot's transport."""

    index: int
    worker: SessionWorker
    server: PolicyServer
    transport: SlotTransport
    thread: threading.Thread | None = None
    error: BaseException | None = None


@dataclass
class ServerSettings:
    """What `RetoVLAServer` adds to LeRobot's `ServerConfig`."""

    max_clients: int = 4
    max_message_bytes: int = 16 * 1024 * 1024
    float32: bool = False
    on_stop: list[Callable[[], None]] = field(default_factory=list)


class RetoVLAServer:
    """LeRobot's remote-inference server with `max_clients` session slots (see the module docstring)."""

    def __init__(self, config: ServerConfig, settings: ServerSettings | None = None):
        settings = settings or ServerSettings()
        if settings.max_clients < 1:
            raise ValueError(f"--max-clients must be at least 1, not {settings.max_clients}")
        self.config, self.settings = config, settings
        self.limits = limits_for(settings.max_message_bytes)
        register_third_party_plugins()  # LeRobot's lerobot-policy-server does this too: `retovla` is a plugin
        runner, self.artifact_identity = load_deployment(config)  # loads, pins and warms the checkpoint once
        if settings.max_clients > 1 and runner.policy.config.type not in SHAREABLE_TYPES:
            raise ValueError(
                f"a {runner.policy.config.type!r} policy may keep state between calls within its session, so this "
                f"server shares only {', '.join(SHAREABLE_TYPES)} policies between robots: serve it with "
                "--max-clients 1 (LeRobot's exclusive session)"
            )
        if settings.float32:
            runner.policy.float()  # exact for bfloat16 weights (docs/performance.md); after LeRobot's warm-up
        self.capabilities = runner.capabilities
        self.model_lock = FairLock()
        self.transport = ZenohTransport(config.zenoh)  # the one network session all slots share
        self._offers: dict[int, float] = {}
        self._describes: OrderedDict[str, int] = OrderedDict()
        self._describe_lock = threading.Lock()
        self.refusals = 0
        self.slots = []
        for index in range(settings.max_clients):
            worker = SessionWorker(
                SharedPolicyRunner(runner, self.model_lock),
                deployment=config.deployment,
                artifact_identity=self.artifact_identity,
                semantics=config.semantics,
                action_deadline_s=config.execution.action_deadline_s,
                language_deadline_s=config.language.deadline_s,
                idle_timeout_s=config.execution.idle_timeout_s,
                max_input_chars=config.language.max_input_chars,
                max_output_chars=config.language.max_output_chars,
            )
            transport = SlotTransport(self, index)
            self.slots.append(Slot(index, worker, PolicyServer(worker, transport), transport))

    # ---- life -------------------------------------------------------------------------------------

    def start(self, timeout: float = 30.0) -> RetoVLAServer:
        """Open the Zenoh session, run every slot's LeRobot serve loop, return once all are listening."""
        self.transport.open()
        for slot in self.slots:
            slot.thread = threading.Thread(target=self._serve, args=(slot,), name=f"retovla-slot-{slot.index}")
            slot.thread.daemon = True
            slot.thread.start()
        deadline = time.monotonic() + timeout
        for slot in self.slots:
            if not slot.transport.ready.wait(max(0.0, deadline - time.monotonic())):
                self.stop()
                raise RuntimeError(f"session slot {slot.index} did not start: {slot.error!r}")
        logger.info(
            "retovla serve: deployment %r on %s, %d session slot(s)",
            self.config.deployment,
            self.endpoint,
            len(self.slots),
        )
        return self

    def _serve(self, slot: Slot) -> None:
        try:
            slot.server.serve()
        except BaseException as err:  # reported by `start`/`stop`, and logged
            slot.error = err
            logger.exception("session slot %d stopped", slot.index)

    def stop(self) -> None:
        """Stop every slot (LeRobot's bounded teardown), then the shared session; removes the security files."""
        for slot in self.slots:
            slot.server.stop(reason="retovla serve stopping")
        for slot in self.slots:
            if slot.thread is not None:
                slot.thread.join(timeout=10)
            else:  # never served: LeRobot's serve loop would have closed its worker
                slot.worker.close()
        self.transport.close()
        for callback in self.settings.on_stop:
            callback()

    def __enter__(self) -> RetoVLAServer:
        return self

    def __exit__(self, *_: Any) -> None:
        self.stop()

    @property
    def endpoint(self) -> str:
        return self.config.zenoh.listen_endpoints[0]

    @property
    def sessions(self) -> list[str]:
        """The admitted sessions (at most one a slot), closing ones included."""
        return [s for s in (slot.worker.session_id for slot in self.slots) if s is not None]

    # ---- what the slots' channels ask --------------------------------------------------------------

    def check_query(self, index: int, surface: str, payload: bytes) -> Any:
        """The verdict on a query to slot `index`'s describe/open/control endpoint (see `ScreenedChannel`)."""
        screened = screen(payload, self.limits)
        if screened.envelope is None:
            if surface == "describe" and index != 0:  # every slot hears discovery: one refusal is enough
                return DROP
            self._refused(index, surface, screened.reason)
            return screened.refusal
        envelope = screened.envelope
        if surface == "describe":
            if envelope.message_type is not MessageType.DESCRIBE:
                return None if index == 0 else DROP  # LeRobot's server answers "Wrong control surface"
            return None if self._answers_describe(index, envelope.request_id) else DROP
        taken = self.slots[index].worker.session_id is not None
        if surface == "open" and envelope.message_type is MessageType.OPEN and taken:
            return encode_message(self._busy(index, envelope))
        return None

    def check_data(self, index: int, key: str, payload: bytes) -> bytes | None:
        """None to hand an observation/language message to LeRobot's server, or the refusal to publish back."""
        screened = screen(payload, self.limits)
        if screened.envelope is None:
            self._refused(index, key.rsplit("/", 1)[-1], screened.reason)
        return screened.refusal

    def _refused(self, index: int, surface: str, reason: str) -> None:
        self.refusals += 1
        logger.warning("session slot %d, %s: %s", index, surface, reason)

    def _answers_describe(self, index: int, request_id: str) -> bool:
        """Whether slot `index` answers this discovery: one slot per request, free ones, not one just offered."""
        with self._describe_lock:
            chosen = self._describes.get(request_id)
            if chosen is None:
                now = time.monotonic()
                free = [slot.index for slot in self.slots if slot.worker.session_id is None]
                fresh = [i for i in free if self._offers.get(i, 0.0) <= now]
                if index in fresh:  # this slot has the query in hand: no wait for another slot's loop
                    chosen = index
                else:
                    chosen = fresh[0] if fresh else min(free, key=lambda i: self._offers[i]) if free else 0
                self._offers[chosen] = now + OFFER_S
                self._describes[request_id] = chosen
                while len(self._describes) > 256:
                    self._describes.popitem(last=False)
            return chosen == index

    def _busy(self, index: int, envelope):
        """LeRobot's BUSY admission refusal, saying whether the server is full or only this slot was taken."""
        used, total = len(self.sessions), len(self.slots)
        if used >= total:
            message = (
                f"server full: all {total} robot session(s) of deployment {self.config.deployment!r} are in use "
                f"(retovla serve --max-clients {total}); retry when a robot disconnects"
            )
            blocker = "server_full"
        else:
            message = (
                f"session slot {index} was taken by another robot first; connect again (discovery offers a "
                f"free slot: {total - used} of {total} free)"
            )
            blocker = "active_session"
        details = {"admission_blocker": blocker, "sessions_in_use": used, "max_clients": total}
        return envelope.error(ErrorCode.BUSY, message, details=details)


def server_config(
    checkpoint: str | Path,
    *,
    listen: str,
    deployment: str = "retovla",
    semantics: str = "retovla",
    device: str = "cpu",
    fps: float = 30.0,
    cameras: dict[str, tuple[int, int]] | None = None,
    state_names: tuple[str, ...] | None = None,
    action_names: tuple[str, ...] | None = None,
    n_action_steps: int | None = None,
    action_deadline_s: float = 5.0,
    idle_timeout_s: float = 10.0,
    warmup_calls: int = 1,
    zenoh_config_file: str | None = None,
) -> ServerConfig:
    """LeRobot's `ServerConfig` for a checkpoint, its features read from it (`contract.deployment_features`)."""
    features, action = deployment_features(checkpoint, semantics, cameras, state_names, action_names)
    return ServerConfig(
        deployment=deployment,
        model=ModelConfig(repo_or_path=str(checkpoint), device=device),
        execution=ExecutionConfig(
            action_fps=fps,
            action_deadline_s=action_deadline_s,
            idle_timeout_s=idle_timeout_s,
            warmup_calls=warmup_calls,
            n_action_steps=n_action_steps,
        ),
        zenoh=ZenohConfig(
            listen_endpoints=[listen],
            config_file=zenoh_config_file,
            max_payload_bytes=LEROBOT_LIMITS.max_payload_bytes,
        ),
        semantics=semantics,
        features=features,
        action_feature=action,
    )


def serve(
    checkpoint: str | Path,
    host: str = "127.0.0.1",
    port: int = 7447,
    *,
    max_clients: int = 4,
    token: str | None = None,
    tls: tuple[Path, Path] | None = None,
    max_message_bytes: int = 16 * 1024 * 1024,
    float32: bool = False,
    **config: Any,
) -> RetoVLAServer:
    """Load `checkpoint` and serve it on HOST:PORT (started; `.stop()` ends it). `port=0`: a free port.

    `token`: the shared secret every robot must hold; required unless `host` is loopback. `tls`: (PEM
    certificate, PEM key) paths; robots then connect to `tls/HOST:PORT` with the certificate's authority.
    `config`: `server_config`'s options (deployment, semantics, device, fps, cameras, names, deadlines).
    """
    warnings = exposure_warnings(host, token, tls is not None)
    limits_for(max_message_bytes)  # refuse a bad limit before loading anything
    port = port or free_port(host)
    cert, key = tls if tls is not None else (None, None)
    security = write_zenoh_security("server", token=token, tls_cert=cert, tls_key=key)
    try:
        settings = ServerSettings(max_clients, max_message_bytes, float32)
        if security is not None:
            settings.on_stop.append(security.close)
        listen = endpoint(host, port, tls=tls is not None)
        zenoh_file = None if security is None else str(security.config_file)
        server = RetoVLAServer(
            server_config(checkpoint, listen=listen, zenoh_config_file=zenoh_file, **config), settings
        )
    except BaseException:
        if security is not None:
            security.close()
        raise
    for warning in warnings:
        logger.warning(warning)
    return server.start()
