"""`retovla serve` on LeRobot 0.7's remote inference (issue 8 part 4; safe wire: issue 18; LeRobot 0.7: issue 32)."""

import pickle
import shutil
import time
from contextlib import contextmanager

import msgpack
import numpy as np
import pytest
import torch

from conftest import ACTION_DIM, CHUNK, STATE_DIM, policy_fields
from lerobot_policy_retovla import RetoVLAConfig, make_retovla_pre_post_processors
from lerobot_policy_retovla.modeling_retovla import RetoVLAPolicy

TOKEN = "f" * 64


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


@contextmanager
def serving(checkpoint, **options):
    from retovla.serving.server import serve

    server = serve(checkpoint, port=0, **options)
    try:
        yield server
    finally:
        server.stop()


@pytest.fixture(scope="module")
def guarded(checkpoint):
    """Two sessions, a token and a small message limit (256 KiB), on loopback."""
    with serving(checkpoint, max_clients=2, token=TOKEN, max_message_bytes=256 * 1024, idle_timeout_s=1.0) as server:
        yield server


@contextmanager
def robot(server, token=TOKEN, tls_ca=None, handshake_timeout_s=10.0, endpoint=None):
    """LeRobot's RemoteClient, connected to `server` and admitted (the token/TLS files as robot-client writes them)."""
    from lerobot.remote_inference import RemoteClient

    from retovla.serving.load import Link
    from retovla.serving.security import write_zenoh_security

    security = write_zenoh_security("client", token=token, tls_ca=tls_ca)
    try:
        file = None if security is None else str(security.config_file)
        config = Link(endpoint or server.endpoint).config(file, handshake_timeout_s=handshake_timeout_s)
        client = RemoteClient.connect(config)
        try:
            caps = client.capabilities
            client.admit(
                features=caps.features,
                action_feature=caps.action_feature,
                semantics="retovla",
                action_interval=caps.action_interval,
                mode="chunk",
            )
            yield client
        finally:
            client.close()
    finally:
        if security is not None:
            security.close()


@contextmanager
def raw_peer(server, token=TOKEN):
    """A bare Zenoh peer of the server (LeRobot's transport), for sending what no LeRobot client sends."""
    from lerobot.transport import ZenohConfig, ZenohTransport

    from retovla.serving.security import write_zenoh_security

    security = write_zenoh_security("client", token=token)
    file = None if security is None else str(security.config_file)
    transport = ZenohTransport(ZenohConfig(connect_endpoints=[server.endpoint], config_file=file)).open()
    try:
        yield transport
    finally:
        transport.close()
        if security is not None:
            security.close()


def infer(client, observation_id="o-0", seed=0):
    from retovla.serving.load import request

    return client.infer(request(client, observation_id, np.random.default_rng(seed))[0])


def refusal_of(reply: bytes) -> dict:
    from lerobot.remote_inference.codec import decode_message
    from lerobot.remote_inference.protocol import MessageType

    envelope = decode_message(reply)
    assert envelope.message_type is MessageType.ERROR
    return {"code": envelope.body["code"], "message": envelope.body["message"], "request_id": envelope.request_id}


# ---- LeRobot's server, and why there are session slots ---------------------------------------------


def test_lerobots_own_server_serves_retovla_but_one_robot_at_a_time(checkpoint):
    """LeRobot 0.7.1's PolicyServer loads the `retovla` plugin itself, and admits one session per deployment."""
    import threading

    from lerobot.remote_inference import AdmissionDeniedError, PolicyServer, SessionWorker, load_deployment
    from lerobot.transport import ZenohTransport

    from retovla.serving.security import endpoint, free_port
    from retovla.serving.server import server_config

    config = server_config(checkpoint, listen=endpoint("127.0.0.1", free_port()))
    runner, identity = load_deployment(config)
    worker = SessionWorker(runner, deployment="retovla", artifact_identity=identity, semantics="retovla")
    server = PolicyServer(worker, ZenohTransport(config.zenoh))
    thread = threading.Thread(target=server.serve, daemon=True)
    thread.start()
    plain = type("Plain", (), {"endpoint": config.zenoh.listen_endpoints[0]})
    try:
        with robot(plain, token=None) as first:
            assert infer(first).canonical_actions.shape == (CHUNK, ACTION_DIM)
            with pytest.raises(AdmissionDeniedError, match="another client owns the deployment"), robot(plain, None):
                pass
    finally:
        server.stop()
        thread.join(timeout=10)


def test_twelve_robots_and_a_dropper_lose_nothing_and_misroute_nothing(checkpoint):
    from retovla.serving.load import run_load_test

    with serving(checkpoint, max_clients=13, idle_timeout_s=3.0) as server:
        assert len({id(slot.worker.runner.policy) for slot in server.slots}) == 1  # loaded once, shared
        assert len({id(slot.worker.runner.preprocessor) for slot in server.slots}) == 13  # per-session state
        result = run_load_test(server.endpoint, clients=12, requests=3, droppers=1, drops=2, max_seconds=120)
        assert result["errors"] == [] and result["alive_threads"] == 0
        assert result["answered"] == 36 and result["lost"] == 0 and result["wrong_client"] == 0
        assert result["abandoned_by_droppers"] == 2
        assert result["sessions"] == 12 and result["instances"] == 12  # each robot its own session and slot
        assert 0 < result["latency_ms"]["p50"] <= result["latency_ms"]["p95"] <= result["latency_ms"]["p99"]
        deadline = time.monotonic() + 20
        while server.sessions and time.monotonic() < deadline:  # the dropper's last session: freed when it is gone
            time.sleep(0.1)
        assert server.sessions == []
        again = run_load_test(server.endpoint, clients=2, requests=2, droppers=0)
        assert again["answered"] == 4 and again["wrong_client"] == 0 and again["errors"] == []


def test_a_full_server_refuses_a_robot_clearly_and_admits_it_once_a_session_ends(guarded):
    from lerobot.remote_inference import AdmissionDeniedError

    with robot(guarded) as first, robot(guarded) as second:
        assert first.instance_id != second.instance_id and len(guarded.sessions) == 2
        with pytest.raises(AdmissionDeniedError) as err, robot(guarded):
            pass
        assert err.value.diagnostic.startswith("server full: all 2 robot session(s) of deployment 'retovla'")
        assert "--max-clients 2" in err.value.diagnostic and err.value.details["admission_blocker"] == "server_full"
        assert infer(first, "first").provenance.observation_id == "first"  # the refusal cost nobody
    with robot(guarded) as third:
        assert infer(third, "third").provenance.session_id == third.session_id


# ---- refusals: pickles and malformed messages -----------------------------------------------------------


class _Probe:
    """Unpickling this runs `touch <marker>` (what an attacker's payload would do instead)."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        import os
        import shlex

        return os.system, (f"touch {shlex.quote(str(self.marker))}",)


def test_a_pickle_sent_to_every_endpoint_runs_nothing_and_is_refused(guarded, tmp_path):
    from lerobot.remote_inference.protocol import deployment_prefix, instance_prefix, session_prefix

    marker = tmp_path / "ran"
    probe = pickle.dumps(_Probe(marker))
    with robot(guarded) as client, raw_peer(guarded) as peer:
        session = session_prefix("retovla", client.instance_id, client.session_id)
        for key in (
            deployment_prefix("retovla") + "/describe",
            instance_prefix("retovla", client.instance_id) + "/open",
            session + "/control",
        ):
            replies = peer.query(key, probe, 10.0)
            assert len(replies) == 1, key  # one refusal, however many session slots heard it
            refused = refusal_of(replies[0])
            assert refused["code"] == "malformed" and refused["message"].startswith("refused: this is a Python pickle")
        actions = peer.subscribe(session + "/act", capacity=4)
        peer.wait_for_subscriber(session + "/obs", 5.0)
        peer.publish(session + "/obs", probe)
        refused = refusal_of(actions.get(timeout=10))
        assert (
            refused["message"].startswith("refused: this is a Python pickle")
            and "retovla robot-client" in refused["message"]
        )
        assert infer(client).canonical_actions.shape == (CHUNK, ACTION_DIM)  # and the session goes on
    assert not marker.exists() and guarded.refusals >= 4


def test_malformed_messages_are_refused_saying_why_and_only_for_their_sender(guarded):
    from lerobot.remote_inference import ProtocolError
    from lerobot.remote_inference.codec import encode_message
    from lerobot.remote_inference.protocol import Envelope, MessageType, instance_prefix, session_prefix

    from retovla.serving.load import request

    with robot(guarded) as client, raw_peer(guarded) as peer:
        opening = instance_prefix("retovla", client.instance_id) + "/open"
        (reply,) = peer.query(opening, msgpack.packb([1, 2, 3]), 10.0)
        assert refusal_of(reply)["message"] == (
            "refused: malformed message (Expected message envelope map); nothing in it was decoded as code or run"
        )
        describe = Envelope(MessageType.DESCRIBE, request_id="d" * 32)
        (reply,) = peer.query(opening, encode_message(describe), 10.0)
        assert refusal_of(reply)["message"] == "Wrong control surface"  # LeRobot's own refusal, passed through
        huge = Envelope(MessageType.OPEN, client.instance_id, request_id="h" * 32, body={"x": bytes(300 * 1024)})
        (reply,) = peer.query(opening, encode_message(huge), 10.0)
        refused = refusal_of(reply)
        assert "over this server's limit of 262144 bytes" in refused["message"] and refused["request_id"] == "h" * 32

        session = session_prefix("retovla", client.instance_id, client.session_id)
        actions = peer.subscribe(session + "/act", capacity=4)
        request_id = request(client, "nan", np.random.default_rng(0))[1]
        record = msgpack.unpackb(
            encode_message(
                Envelope(
                    MessageType.OBSERVATION, client.instance_id, client.session_id, 0, request_id, {"x": np.ones(3)}
                )
            ),
            raw=False,
        )
        record["body"]["x"]["data"] = np.array([1, np.nan, 1]).tobytes()  # NaN, which LeRobot's encoder never sends
        peer.wait_for_subscriber(session + "/obs", 5.0)
        peer.publish(session + "/obs", msgpack.packb(record, use_bin_type=True))
        refused = refusal_of(actions.get(timeout=10))
        assert refused["request_id"] == request_id and "Tensor contains non-finite values" in refused["message"]

        wrong = request(client, "wide", np.random.default_rng(1))[0]
        wide = dict(wrong.observation.features, **{"observation.state": np.zeros(STATE_DIM + 1, np.float32)})
        from dataclasses import replace

        wrong = replace(wrong, observation=replace(wrong.observation, features=wide))
        with pytest.raises(ProtocolError, match=r"Invalid feature observation\.state"):  # LeRobot's worker says so
            client.infer(wrong)
        assert infer(client, "after").provenance.observation_id == "after"  # the sender itself goes on


# ---- the token, TLS, loopback -------------------------------------------------------------------------


def test_a_wrong_or_missing_token_is_refused(guarded):
    for token in (None, "g" * 64, TOKEN[:-1]):
        with pytest.raises(ConnectionError, match="Zenoh security configuration"), robot(guarded, token, None, 1.5):
            pass
    with robot(guarded) as client:
        assert client.session_id


needs_openssl = pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl makes the test certificate")


@needs_openssl
def test_tls_server_refuses_plaintext_untrusted_and_tokenless_robots(checkpoint, tmp_path):
    from retovla.serving.security import make_self_signed_certificate

    cert, key = make_self_signed_certificate(tmp_path)
    (tmp_path / "other").mkdir()
    other, _ = make_self_signed_certificate(tmp_path / "other")
    with serving(checkpoint, max_clients=1, token=TOKEN, tls=(cert, key)) as server:
        assert server.endpoint.startswith("tls/127.0.0.1:")
        plaintext = server.endpoint.replace("tls/", "tcp/")
        for endpoint, tls_ca, token in ((plaintext, None, TOKEN), (None, other, TOKEN), (None, cert, None)):
            with pytest.raises(ConnectionError), robot(server, token, tls_ca, 1.5, endpoint):
                pass
        with robot(server, tls_ca=cert) as client:
            assert infer(client).canonical_actions.shape == (CHUNK, ACTION_DIM)


def test_leaving_loopback_needs_a_token(tmp_path):
    from retovla.serving.server import serve

    with pytest.raises(ValueError, match=r"(?s)reachable from other machines.*--token-file.*secrets\.token_hex\(32\)"):
        serve(tmp_path / "never-loaded", host="0.0.0.0", port=0)


# ---- robot-client, the CLI, the deployment's contract -------------------------------------------------


def test_robot_client_gives_lerobots_rollout_the_server_token_and_tls(guarded):
    import draccus
    from lerobot.remote_inference import RemoteClient
    from lerobot.rollout.configs import RolloutConfig
    from lerobot.scripts import lerobot_rollout  # noqa: F401 - registers LeRobot's robot types

    from retovla.serving.client import rollout_args
    from retovla.serving.security import write_zenoh_security

    robot_args = ["--robot.type=so100_follower", "--robot.port=/dev/null", "--strategy.type=base", "--task=pick"]
    security = write_zenoh_security("client", token=TOKEN)
    try:
        args = rollout_args(
            robot_args, server=guarded.endpoint.removeprefix("tcp/"), security_file=security.config_file
        )
        config = draccus.parse(RolloutConfig, args=args)  # what lerobot-rollout does with them
        assert (config.inference.type, config.inference.endpoint) == ("remote", guarded.endpoint)
        client = RemoteClient.connect(config.inference)  # what lerobot-rollout does first, before the robot
        try:
            assert client.descriptor["deployment"] == "retovla" and client.descriptor["ready"]
        finally:
            client.close()
    finally:
        security.close()
    assert rollout_args(["--inference.endpoint=tcp/10.0.0.5:7000", *robot_args])[0] == "--inference.type=remote"
    spaced = rollout_args(["--inference.endpoint", "tcp/10.0.0.5:7000", *robot_args])  # draccus takes both forms
    assert [a for a in spaced if a.startswith("--inference.endpoint")] == ["--inference.endpoint"]
    for wrong, words in (
        (["--inference.type=sync"], "remote inference only"),
        (["--policy.path=x"], "the policy runs on the server"),
        (["--inference.endpoint=tcp/10.0.0.5:7447"], "TLS needs a tls/HOST:PORT endpoint"),
    ):
        with pytest.raises(ValueError, match=words):
            rollout_args([*wrong, *robot_args], tls=True)


def test_cli_explains_itself_and_refuses_unsafe_exposure_with_the_fix(checkpoint, capsys):
    from retovla.cli import main

    with pytest.raises(SystemExit):
        main(["serve", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "LeRobot 0.7's remote inference" in text and "never unpickles" in text
    assert (
        "serves one robot at a time" in text
        and "--max-clients" in text
        and "basicConstraints=critical,CA:FALSE" in text
    )
    with pytest.raises(SystemExit):
        main(["robot-client", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "lerobot-rollout with --inference.type=remote" in text and "--token-file" in text
    with pytest.raises(SystemExit):
        main(["serve", str(checkpoint), "--host", "0.0.0.0", "--port", "0"])
    assert "secrets.token_hex(32)" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["robot-client"])
    assert "give LeRobot's lerobot-rollout options after --" in capsys.readouterr().err


def test_the_deployment_declares_the_checkpoints_features(checkpoint, tmp_path):
    import json

    from retovla.serving.contract import dataset_names, deployment_features, parse_camera

    features, action = deployment_features(checkpoint, "so100", action_names=tuple(f"m{i}" for i in range(ACTION_DIM)))
    assert [(f.name, f.shape, f.kind) for f in features] == [
        ("observation.images.cam0", (64, 64, 3), "rgb"),
        ("observation.images.cam1", (64, 64, 3), "rgb"),
        ("observation.state", (STATE_DIM,), "tensor"),
    ]
    assert action.shape == (ACTION_DIM,) and action.names == ("m0", "m1", "m2", "m3") and action.semantics == "so100"
    features, _ = deployment_features(checkpoint, "so100", cameras=dict([parse_camera("cam1=480x640")]))
    assert features[1].shape == (480, 640, 3)
    with pytest.raises(ValueError, match=r"no such camera \(it has \['cam0', 'cam1'\]\)"):
        deployment_features(checkpoint, "so100", cameras={"front": (480, 640)})
    with pytest.raises(ValueError, match="NAME=HEIGHTxWIDTH"):
        parse_camera("front=480")
    assert deployment_features(checkpoint, "so100")[1].names == ()  # no dataset beside it, no names given
    names = {"observation.state": {"names": ["a", "b"]}, "action": {"names": {"motors": ["x", "y"]}}}
    (tmp_path / "ds" / "meta").mkdir(parents=True)
    (tmp_path / "ds" / "meta" / "info.json").write_text(json.dumps({"features": names}))
    (tmp_path / "train_config.json").write_text(json.dumps({"dataset": {"root": str(tmp_path / "ds")}}))
    assert dataset_names(tmp_path) == {"observation.state": ("a", "b"), "action": ("x", "y")}
