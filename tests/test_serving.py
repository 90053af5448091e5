"""Served inference over LeRobot's async-inference gRPC protocol (issue 8, part 4)."""

import pickle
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
            stub.SendPolicyInstructions(services_pb2.PolicySetup(data=pickle.dumps(bad)), timeout=60)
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
