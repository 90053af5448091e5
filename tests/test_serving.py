"""Served inference over LeRobot's async-inference gRPC protocol (issue 8, part 4; safe wire: issue 18)."""

import shutil
import threading
import time

import grpc
import pytest
import torch

from conftest import ACTION_DIM, STATE_DIM, policy_fields
from lerobot_policy_retovla import RetoVLAConfig, make_retovla_pre_post_processors
from lerobot_policy_retovla.modeling_retovla import RetoVLAPolicy


@pytest.fixture(scope="module")
def checkpoint(tiny_vlm, tmp_path_factory):
    path = tmp_path_factory.mktemp("ckpt") / "pretrained_model"
    config = RetoVLAConfig(**policy_fields(tiny_vlm, cameras=2, num_steps=2))
    torch.manual_seed(0)
    RetoVLAPolicy(config).save_pretrained(path)
    stats = {
        "observation.state": {"mean": torch.zeros(STATE_DIM), "std": torch.ones(STATE_DIM)},
        "action": {"mean": torch.zeros(ACTION_DIM), "std": torch.ones(ACTION_DIM)},
    }
    pre, post = make_retovla_pre_post_processors(config, stats)
    pre.save_pretrained(path)
    post.save_pretrained(path)
    return path


@pytest.fixture
def server():
    from retovla.serving import serve

    grpc_server, servicer = serve(port=0, max_clients=12)
    yield servicer
    grpc_server.stop(0)


def test_lerobots_own_server_refuses_plugin_policies(checkpoint):
    """Why the project serves through its subclass: LeRobot 0.6.1's server has a fixed list of types."""
    from lerobot.async_inference.constants import SUPPORTED_POLICIES

    assert "retovla" not in SUPPORTED_POLICIES


def test_eight_concurrent_clients_get_their_own_replies_and_a_dropped_client_harms_nobody(server, checkpoint):
    from retovla.serving_load import run_load_test

    result = run_load_test(server.port, checkpoint, clients=8, requests=3, droppers=1, drops=2, max_seconds=240)
    assert result["errors"] == [] and result["alive_threads"] == 0
    assert result["answered"] == 24 and result["lost"] == 0 and result["wrong_client"] == 0
    assert result["abandoned_by_droppers"] == 2
    assert 0 < result["latency_ms"]["p50"] <= result["latency_ms"]["p95"] <= result["latency_ms"]["p99"]
    assert len(server.loaded) == 1  # one checkpoint, loaded once for all clients
    # the server still serves after the droppers left
    again = run_load_test(server.port, checkpoint, clients=1, requests=2, droppers=0)
    assert again["answered"] == 2 and again["wrong_client"] == 0


def test_handshake_errors_are_per_client(server, checkpoint, tmp_path):
    from lerobot.async_inference.helpers import RemotePolicyConfig
    from lerobot.transport import services_pb2, services_pb2_grpc

    from retovla.serving_load import lerobot_features, run_load_test
    from retovla.serving_wire import encode_policy_setup

    features, _ = lerobot_features(checkpoint)
    from retovla.serving_load import channel as connect

    with connect(server.port) as channel:
        stub = services_pb2_grpc.AsyncInferenceStub(channel)
        with pytest.raises(grpc.RpcError) as err:
            stub.GetActions(services_pb2.Empty(), timeout=10)
        assert err.value.code() == grpc.StatusCode.FAILED_PRECONDITION  # no Ready yet
        stub.Ready(services_pb2.Empty(), timeout=10)
        bad = RemotePolicyConfig("retovla", str(tmp_path / "missing"), features, actions_per_chunk=4)
        with pytest.raises(grpc.RpcError) as err:
            stub.SendPolicyInstructions(services_pb2.PolicySetup(data=encode_policy_setup(bad)), timeout=60)
        assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "cannot load" in err.value.details()
    ok = run_load_test(server.port, checkpoint, clients=1, requests=1, droppers=0)
    assert ok["answered"] == 1


def test_client_limit_and_idle_clients_making_room(checkpoint):
    from lerobot.transport import services_pb2, services_pb2_grpc

    from retovla.serving import serve
    from retovla.serving_load import channel as connect

    grpc_server, servicer = serve(port=0, max_clients=2, idle_timeout_s=0.5)
    channels = [connect(servicer.port) for _ in range(3)]
    try:
        for channel in channels[:2]:
            services_pb2_grpc.AsyncInferenceStub(channel).Ready(services_pb2.Empty(), timeout=10)
        with pytest.raises(grpc.RpcError) as err:
            services_pb2_grpc.AsyncInferenceStub(channels[2]).Ready(services_pb2.Empty(), timeout=10)
        assert err.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        time.sleep(0.7)  # both are silent now: a new client takes their room
        services_pb2_grpc.AsyncInferenceStub(channels[2]).Ready(services_pb2.Empty(), timeout=10)
        assert len(servicer.clients) == 1
    finally:
        for channel in channels:
            channel.close()
        grpc_server.stop(0)


# ---- issue 18: no remote code execution, a token, TLS ---------------------------------------------------

TOKEN = "f" * 64
RPC = "/transport.AsyncInference/"


class _Probe:
    """Unpickling this runs `touch <marker>` (what an attacker's payload would do instead)."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        import os
        import shlex

        return os.system, (f"touch {shlex.quote(str(self.marker))}",)


def _probe(marker) -> bytes:
    import pickle

    return pickle.dumps(_Probe(marker))


def _setup(checkpoint, **changes) -> bytes:
    from lerobot.async_inference.helpers import RemotePolicyConfig

    from retovla.serving_load import lerobot_features
    from retovla.serving_wire import encode_policy_setup

    features, _ = lerobot_features(checkpoint)
    features = {**features, **changes}
    return encode_policy_setup(RemotePolicyConfig("retovla", str(checkpoint), features, actions_per_chunk=4))


def _refused(call, code) -> str:
    with pytest.raises(grpc.RpcError) as err:
        call()
    assert err.value.code() == code, err.value.details()
    return err.value.details()


@pytest.fixture(scope="module")
def guarded(checkpoint):
    """A server with a token and a small payload limit (2 MiB), on loopback."""
    from retovla.serving import serve

    grpc_server, servicer = serve(port=0, max_clients=12, token=TOKEN, max_message_bytes=2 * 1024 * 1024)
    yield servicer
    grpc_server.stop(0)


def test_the_probe_is_live(tmp_path):
    """The payload of the tests below does run code when unpickled (so their 'not run' means something)."""
    import pickle

    marker = tmp_path / "ran"
    pickle.loads(_probe(marker))
    assert marker.exists()


def test_a_pickle_sent_to_every_rpc_runs_nothing_and_is_refused(guarded, checkpoint, tmp_path):
    from lerobot.transport import services_pb2

    from retovla.serving_load import Link, channel, run_load_test

    marker = tmp_path / "ran"
    probe = _probe(marker)
    as_field = services_pb2.PolicySetup(data=probe).SerializeToString()  # an Empty carrying the pickle
    chunks = [services_pb2.Observation(transfer_state=3, data=probe).SerializeToString()]

    def calls(conn):
        return {
            "Ready": lambda: conn.unary_unary(RPC + "Ready")(as_field, timeout=10),
            "SendPolicyInstructions": lambda: conn.unary_unary(RPC + "SendPolicyInstructions")(as_field, timeout=10),
            "SendObservations": lambda: conn.stream_unary(RPC + "SendObservations")(iter(chunks), timeout=10),
            "GetActions": lambda: conn.unary_unary(RPC + "GetActions")(as_field, timeout=10),
        }

    with channel(guarded.port) as conn:  # no token: refused before the payload is looked at
        for name, call in calls(conn).items():
            assert "no token" in _refused(call, grpc.StatusCode.UNAUTHENTICATED), name
    with channel(guarded.port, token=TOKEN) as conn:
        assert "takes an empty message" in _refused(calls(conn)["Ready"], grpc.StatusCode.INVALID_ARGUMENT)
        conn.unary_unary(RPC + "Ready")(b"", timeout=10)  # a proper Ready
        details = _refused(calls(conn)["SendPolicyInstructions"], grpc.StatusCode.INVALID_ARGUMENT)
        assert details.startswith("PolicySetup.data: this is a pickle") and "retovla robot-client" in details
        conn.unary_unary(RPC + "SendPolicyInstructions")(
            services_pb2.PolicySetup(data=_setup(checkpoint)).SerializeToString(), timeout=60
        )
        details = _refused(calls(conn)["SendObservations"], grpc.StatusCode.INVALID_ARGUMENT)
        assert details.startswith("Observation.data: this is a pickle")
        assert "takes an empty message" in _refused(calls(conn)["GetActions"], grpc.StatusCode.INVALID_ARGUMENT)
    assert not marker.exists()
    ok = run_load_test(Link(guarded.port, token=TOKEN), checkpoint, clients=1, requests=1, droppers=0)
    assert ok["answered"] == 1 and ok["errors"] == []  # the server goes on serving


def test_bad_payloads_are_refused_naming_the_field_and_only_for_their_client(guarded, checkpoint):
    import numpy as np
    from lerobot.async_inference.helpers import TimedObservation
    from lerobot.transport import services_pb2, services_pb2_grpc
    from lerobot.transport.utils import send_bytes_in_chunks

    from retovla.serving_load import Link, channel, lerobot_features, run_load_test
    from retovla.serving_wire import encode_observation

    features, raw = lerobot_features(checkpoint)
    state = features["observation.state"]
    with channel(guarded.port, token=TOKEN) as conn:
        stub = services_pb2_grpc.AsyncInferenceStub(conn)
        stub.Ready(services_pb2.Empty(), timeout=10)
        wide = {**state, "shape": (5,), "names": [*state["names"], "extra.pos"]}
        details = _refused(
            lambda: stub.SendPolicyInstructions(
                services_pb2.PolicySetup(data=_setup(checkpoint, **{"observation.state": wide})), timeout=60
            ),
            grpc.StatusCode.INVALID_ARGUMENT,
        )
        assert details.startswith("RemotePolicyConfig.lerobot_features['observation.state']: 5 joints")
        stub.SendPolicyInstructions(services_pb2.PolicySetup(data=_setup(checkpoint)), timeout=60)

        def send(observation):
            timed = TimedObservation(timestamp=time.time(), timestep=1, observation=observation, must_go=True)
            chunks = send_bytes_in_chunks(encode_observation(timed), services_pb2.Observation)
            return _refused(lambda: stub.SendObservations(chunks, timeout=10), grpc.StatusCode.INVALID_ARGUMENT)

        small = {**raw, "cam0": np.zeros((32, 32, 3), np.uint8)}
        assert send(small).startswith("TimedObservation safetensors['cam0']: shape (32, 32, 3)")
        missing = {k: v for k, v in raw.items() if k != "joint1.pos"}
        assert send(missing) == "TimedObservation.scalar_data['joint1.pos']: missing"
        big = [services_pb2.Observation(transfer_state=2, data=bytes(1024 * 1024)) for _ in range(3)]
        details = _refused(lambda: stub.SendObservations(iter(big), timeout=10), grpc.StatusCode.INVALID_ARGUMENT)
        assert details.startswith("Observation.data: stream over the limit")
        huge = services_pb2.PolicySetup(data=bytes(3 * 1024 * 1024))
        _refused(lambda: stub.SendPolicyInstructions(huge, timeout=10), grpc.StatusCode.RESOURCE_EXHAUSTED)
        ok = run_load_test(Link(guarded.port, token=TOKEN), checkpoint, clients=1, requests=1, droppers=0)
        assert ok["answered"] == 1  # another client, served while this one is refused
        timed = TimedObservation(timestamp=time.time(), timestep=7, observation=raw, must_go=True)
        stub.SendObservations(send_bytes_in_chunks(encode_observation(timed), services_pb2.Observation), timeout=10)
        assert stub.GetActions(services_pb2.Empty(), timeout=60).data  # and this client itself goes on


def test_a_wrong_or_missing_token_is_refused(guarded):
    from lerobot.transport import services_pb2, services_pb2_grpc

    from retovla.serving_load import channel

    for token, words in ((None, "no token"), ("g" * 64, "wrong token"), (TOKEN[:-1], "wrong token")):
        with channel(guarded.port, token=token) as conn:
            stub = services_pb2_grpc.AsyncInferenceStub(conn)
            details = _refused(
                lambda s=stub: s.Ready(services_pb2.Empty(), timeout=10), grpc.StatusCode.UNAUTHENTICATED
            )
            assert words in details and TOKEN not in details
    with channel(guarded.port, token=TOKEN) as conn:
        services_pb2_grpc.AsyncInferenceStub(conn).Ready(services_pb2.Empty(), timeout=10)


needs_openssl = pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl makes the test certificate")


@needs_openssl
def test_tls_server_refuses_plaintext_and_untrusted_clients(tmp_path):
    from lerobot.transport import services_pb2, services_pb2_grpc

    from retovla.serving import serve
    from retovla.serving_auth import make_self_signed_certificate
    from retovla.serving_load import channel

    cert, key = make_self_signed_certificate(tmp_path)
    (tmp_path / "other").mkdir()
    other, _ = make_self_signed_certificate(tmp_path / "other")
    grpc_server, servicer = serve(port=0, token=TOKEN, tls=(cert.read_bytes(), key.read_bytes()))
    try:
        for tls_ca in (None, other.read_bytes()):  # plaintext; TLS trusting another authority
            with channel(servicer.port, token=TOKEN, tls_ca=tls_ca) as conn:
                stub = services_pb2_grpc.AsyncInferenceStub(conn)
                _refused(lambda s=stub: s.Ready(services_pb2.Empty(), timeout=5), grpc.StatusCode.UNAVAILABLE)
        with channel(servicer.port, token=TOKEN, tls_ca=cert.read_bytes()) as conn:
            services_pb2_grpc.AsyncInferenceStub(conn).Ready(services_pb2.Empty(), timeout=10)
        with channel(servicer.port, tls_ca=cert.read_bytes()) as conn:  # TLS is no substitute for the token
            stub = services_pb2_grpc.AsyncInferenceStub(conn)
            _refused(lambda: stub.Ready(services_pb2.Empty(), timeout=5), grpc.StatusCode.UNAUTHENTICATED)
    finally:
        grpc_server.stop(0)


def test_leaving_loopback_needs_a_token_and_pickle_stays_on_loopback():
    from retovla.serving import serve

    with pytest.raises(ValueError, match=r"(?s)--token-file.*secrets\.token_hex\(32\)") as err:
        serve(host="0.0.0.0", port=0)
    assert "reachable from other machines" in str(err.value)
    with pytest.raises(ValueError, match="refused off loopback"):
        serve(host="0.0.0.0", port=0, token=TOKEN, insecure_pickle=True)
    with pytest.raises(ValueError, match="refused off loopback"):
        from retovla.serving_auth import exposure_warnings

        exposure_warnings("192.168.1.20", TOKEN, tls=True, insecure_pickle=True, side="client")


def test_insecure_pickle_on_loopback_still_speaks_lerobots_own_protocol(checkpoint):
    from retovla.serving import serve
    from retovla.serving_load import Link, run_load_test

    grpc_server, servicer = serve(port=0, insecure_pickle=True)
    try:
        assert servicer.codec.insecure
        ok = run_load_test(Link(servicer.port, wire="pickle"), checkpoint, clients=1, requests=1, droppers=0)
        assert ok["answered"] == 1 and ok["wrong_client"] == 0
        # and a safe-format client is told what is going on, not served garbage
        bad = run_load_test(Link(servicer.port), checkpoint, clients=1, requests=1, droppers=0)
        assert bad["errors"] == ["handshake: INVALID_ARGUMENT"]
    finally:
        grpc_server.stop(0)


class _FakeRobot:
    """What LeRobot's RobotClient uses of a robot: its features, connect/disconnect, observe, act."""

    def __init__(self):
        self.joints = [f"joint{i}.pos" for i in range(STATE_DIM)]
        self.observation_features = {j: float for j in self.joints} | {f"cam{i}": (64, 64, 3) for i in range(2)}
        self.action_features = {f"joint{i}.pos": float for i in range(ACTION_DIM)}

    def connect(self):
        pass

    def disconnect(self):
        pass

    def get_observation(self):
        import numpy as np

        return {j: 0.1 * i for i, j in enumerate(self.joints)} | {
            f"cam{i}": np.zeros((64, 64, 3), np.uint8) for i in (0, 1)
        }

    def send_action(self, action):
        return action


def _robot_client(monkeypatch, checkpoint, port, **options):
    from lerobot.async_inference import robot_client
    from lerobot.async_inference.configs import RobotClientConfig

    from retovla.serving_client import SafeRobotClient

    monkeypatch.setattr(robot_client, "make_robot_from_config", lambda config: _FakeRobot())
    config = RobotClientConfig(
        policy_type="retovla",
        pretrained_name_or_path=str(checkpoint),
        robot=None,
        actions_per_chunk=4,
        server_address=f"127.0.0.1:{port}",
    )
    client = SafeRobotClient(config, **options)
    client.start_barrier = threading.Barrier(1)  # LeRobot's receiver waits for its control loop otherwise
    return client


@needs_openssl
def test_robot_client_is_lerobots_with_only_the_wire_replaced(checkpoint, tmp_path, monkeypatch):
    from lerobot.async_inference.robot_client import RobotClient

    from retovla.serving import serve
    from retovla.serving_auth import make_self_signed_certificate
    from retovla.serving_client import WIRE_METHODS, pickling_methods

    cert, key = make_self_signed_certificate(tmp_path)
    grpc_server, servicer = serve(port=0, token=TOKEN, tls=(cert.read_bytes(), key.read_bytes()), obs_queue_timeout=0.5)
    client = _robot_client(monkeypatch, checkpoint, servicer.port, token=TOKEN, tls_ca=cert.read_bytes())
    receiver = threading.Thread(target=client.receive_actions, daemon=True)
    try:
        assert pickling_methods(RobotClient) == sorted(WIRE_METHODS)
        for name in WIRE_METHODS:  # LeRobot's own code objects, with `pickle` meaning the safe wire
            method = client._wire_methods[name].__func__
            assert method.__code__ is getattr(RobotClient, name).__code__
            assert method.__globals__["pickle"] is client.wire
        assert client.start()
        receiver.start()
        client.control_loop_observation(task="pick up the cube")  # LeRobot's: observe, send (must go)
        deadline = time.monotonic() + 60
        while not client.actions_available() and time.monotonic() < deadline:
            time.sleep(0.05)
        performed = client.control_loop_action()  # LeRobot's: pop an action, send it to the robot
        assert set(performed) == set(client.robot.action_features)
        assert all(isinstance(v, float) and v == v for v in performed.values())
    finally:
        client.stop()
        receiver.join(timeout=10)
        grpc_server.stop(0)


def test_robot_client_refuses_a_servers_pickle_and_stops(checkpoint, tmp_path, monkeypatch):
    from concurrent import futures

    from lerobot.transport import services_pb2, services_pb2_grpc

    marker = tmp_path / "ran"

    class Malicious(services_pb2_grpc.AsyncInferenceServicer):
        def Ready(self, request, context):  # noqa: N802
            return services_pb2.Empty()

        def SendPolicyInstructions(self, request, context):  # noqa: N802
            return services_pb2.Empty()

        def GetActions(self, request, context):  # noqa: N802
            return services_pb2.Actions(data=_probe(marker))

    server = grpc.server(futures.ThreadPoolExecutor(max_workers=2))
    services_pb2_grpc.add_AsyncInferenceServicer_to_server(Malicious(), server)
    port = server.add_insecure_port("127.0.0.1:0")
    server.start()
    client = _robot_client(monkeypatch, checkpoint, port)
    try:
        assert client.start()
        client.receive_actions()  # returns: the refused chunk stopped the client
        assert not client.running and not client.actions_available() and not marker.exists()
    finally:
        client.stop()
        server.stop(0)


def test_cli_refuses_unsafe_exposure_with_the_fix(capsys):
    from retovla.cli import main

    with pytest.raises(SystemExit):
        main(["serve", "--host", "0.0.0.0", "--port", "0"])
    assert "secrets.token_hex(32)" in capsys.readouterr().err
    robot = ["--robot.type=so100_follower", "--robot.port=/dev/null", "--policy_type=retovla"]
    robot += ["--pretrained_name_or_path=x", "--actions_per_chunk=4", "--server_address=10.0.0.5:8080"]
    with pytest.raises(SystemExit):
        main(["robot-client", "--insecure-pickle", "--", *robot])
    assert "refused off loopback" in capsys.readouterr().err
