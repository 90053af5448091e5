"""`retovla robot-client`: LeRobot's `RobotClient` speaking the safe wire format, with a token and TLS.

LeRobot 0.6.1's `RobotClient` pickles its policy setup and observations and unpickles the actions it
receives, inline in three methods (`start`, `send_observation`, `receive_actions`). `SafeRobotClient`
runs those very methods (LeRobot's code objects, not copies of their source) with the module name
`pickle` bound to a `ClientWire`, whose `dumps`/`loads` are the JSON + safetensors encoders and the
checked action decoder of `retovla.serving_wire`. Everything else (robot, control loop, action queue,
aggregation) is LeRobot's. It also swaps LeRobot's plaintext channel for one with the token and TLS.
If LeRobot's class gains another method that names `pickle`, construction fails instead of pickling.
"""

from __future__ import annotations

import logging
import types
from collections.abc import Callable
from typing import Any

from lerobot.async_inference.helpers import TimedObservation
from lerobot.async_inference.robot_client import RobotClient
from lerobot.transport import services_pb2_grpc
from lerobot.transport.utils import grpc_channel_options

from .serving_auth import client_channel, exposure_warnings, host_of
from .serving_wire import DEFAULT_MAX_MESSAGE_BYTES, ClientWire, WireError

#: The methods of LeRobot's RobotClient that (de)serialise, i.e. name `pickle`; checked at construction.
WIRE_METHODS = ("start", "send_observation", "receive_actions")
GRPC_FRAMING_BYTES = 64 * 1024


def rebound(function: Callable, **names: Any) -> Callable:
    """`function` (its own code object) with some of its module-level names bound to other objects."""
    scope = dict(function.__globals__, **names)
    copy = types.FunctionType(function.__code__, scope, function.__name__, function.__defaults__, function.__closure__)
    copy.__kwdefaults__ = function.__kwdefaults__
    return copy


def pickling_methods(cls: type) -> list[str]:
    """Names of the functions defined on `cls` whose code (nested code included) refers to `pickle`."""

    def uses(code: types.CodeType) -> bool:
        return "pickle" in code.co_names or any(isinstance(c, types.CodeType) and uses(c) for c in code.co_consts)

    return sorted(name for name, f in vars(cls).items() if isinstance(f, types.FunctionType) and uses(f.__code__))


class SafeRobotClient(RobotClient):
    """LeRobot's `RobotClient` with only its (de)serialisation replaced, plus a token and TLS.

    `token`: the server's shared secret, sent on every call. `tls_ca`: PEM of the authority that signed
    the server's certificate (a self-signed certificate itself); without it the channel is plaintext.
    `insecure_pickle`: LeRobot's pickled protocol (loopback servers only). A chunk of actions the
    decoder refuses stops the client (and so the robot), with the field at fault in the log.
    """

    def __init__(
        self,
        config: Any,
        token: str | None = None,
        tls_ca: bytes | None = None,
        max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
        insecure_pickle: bool = False,
    ):
        if sorted(WIRE_METHODS) != pickling_methods(RobotClient):
            raise RuntimeError(
                f"LeRobot's RobotClient pickles in {pickling_methods(RobotClient)}, not {list(WIRE_METHODS)}: "
                "retovla.serving_client must be updated for this LeRobot version"
            )
        host = host_of(config.server_address)
        for warning in exposure_warnings(host, token, tls_ca is not None, insecure_pickle, side="client"):
            self.logger.warning(warning)
        super().__init__(config)  # connects the robot; its plaintext channel is replaced before any call
        self.channel.close()
        limit = max_message_bytes + GRPC_FRAMING_BYTES
        options = grpc_channel_options(limit, limit, initial_backoff=f"{config.environment_dt:.4f}s")
        self.channel = client_channel(self.server_address, token=token, tls_ca=tls_ca, options=options)
        self.stub = services_pb2_grpc.AsyncInferenceStub(self.channel)
        self.wire = None if insecure_pickle else ClientWire(max_message_bytes, len(self.robot.action_features))
        self._wire_methods = {name: self._method(name) for name in WIRE_METHODS}

    def _method(self, name: str) -> Callable:
        function = getattr(RobotClient, name)
        if self.wire is not None:
            function = rebound(function, pickle=self.wire)
        return types.MethodType(function, self)

    def start(self) -> bool:
        return self._wire_methods["start"]()

    def send_observation(self, obs: TimedObservation) -> bool:
        return self._wire_methods["send_observation"](obs)

    def receive_actions(self, verbose: bool = False) -> None:
        try:
            self._wire_methods["receive_actions"](verbose)
        except WireError as err:
            self.logger.error(f"refused the server's actions ({err}); stopping the client")
            self.shutdown_event.set()


def run_robot_client(config: Any, **client_options: Any) -> None:
    """LeRobot's `async_client` loop (its own code) with `SafeRobotClient(config, **client_options)`."""
    from lerobot.async_inference import robot_client

    def make(cfg: Any) -> SafeRobotClient:
        return SafeRobotClient(cfg, **client_options)

    logging.getLogger(__name__).info("retovla robot-client: LeRobot's RobotClient with the safe wire format")
    rebound(robot_client.async_client.__wrapped__, RobotClient=make)(config)
