"""A bounded load test of a policy server speaking LeRobot's async-inference protocol.

N robot clients, each on its own gRPC channel, do LeRobot's handshake (Ready, SendPolicyInstructions
with a `RemotePolicyConfig`), then repeat: send a `TimedObservation` (must_go), ask for actions. Payloads
go in the safe wire format (`ClientWire`, as `retovla robot-client` sends them) or, against a server
started with `--insecure-pickle`, pickled as LeRobot's own client does; with a token and TLS if given.
Client c numbers its observations c * 1_000_000 + k, and LeRobot's server stamps the actions of a chunk
with the observation's timestep onwards, so a reply that went to the wrong client, or for another
request, is caught exactly; an Empty reply is a lost one. Optional "droppers" send an observation and
abandon the request (a client deadline far below the inference time, then closing the channel), as a
robot that disconnects mid-request. Bounded: clients, requests per client and a wall-clock deadline.
"""

from __future__ import annotations

import pickle  # nosec: only for wire="pickle", against a loopback server started with --insecure-pickle
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .serving_wire import DEFAULT_MAX_MESSAGE_BYTES

STRIDE = 1_000_000
#: Each client its own TCP connection (as separate robot processes have): the server tells clients apart
#: by their connection (gRPC peer), and channels in one process otherwise share one.
CHANNEL_OPTIONS = [
    ("grpc.use_local_subchannel_pool", 1),
    ("grpc.max_receive_message_length", DEFAULT_MAX_MESSAGE_BYTES),
    ("grpc.max_send_message_length", DEFAULT_MAX_MESSAGE_BYTES),
]


@dataclass(frozen=True)
class Link:
    """How the test's clients reach the server: port, token, TLS authority, payload format."""

    port: int
    token: str | None = None
    tls_ca: bytes | None = None
    wire: str = "safe"  # or "pickle" (LeRobot's, for a server started with --insecure-pickle)

    def codec(self):
        """An object with pickle's `dumps`/`loads`, as LeRobot's client calls them."""
        from .serving_wire import ClientWire

        return pickle if self.wire == "pickle" else ClientWire()


def channel(port: int, token: str | None = None, tls_ca: bytes | None = None):
    """A channel of its own to 127.0.0.1:port (with the token on every call, and TLS, when given)."""
    from .serving_auth import client_channel

    return client_channel(f"127.0.0.1:{port}", token=token, tls_ca=tls_ca, options=CHANNEL_OPTIONS)


def lerobot_features(checkpoint: str | Path, camera_px: int | None = None) -> tuple[dict, dict]:
    """(lerobot_features, a raw robot observation) for a checkpoint's input features, as a robot gives them.

    `camera_px`: square camera frames of that size instead of the policy's (LeRobot's server resizes them).
    """
    from lerobot.configs import PreTrainedConfig

    config = PreTrainedConfig.from_pretrained(checkpoint)
    features, raw = {}, {}
    state = config.robot_state_feature
    if state is not None:
        names = [f"joint{i}.pos" for i in range(state.shape[0])]
        features["observation.state"] = {"dtype": "float32", "shape": tuple(state.shape), "names": names}
        raw |= {name: 0.0 for name in names}
    for key, feature in config.image_features.items():
        if "empty_camera" in key:
            continue
        c, h, w = feature.shape
        h, w = (camera_px, camera_px) if camera_px else (h, w)
        features[key] = {"dtype": "image", "shape": (h, w, c), "names": ["height", "width", "channels"]}
        raw[key.removeprefix("observation.images.")] = np.zeros((h, w, c), dtype=np.uint8)
    raw["task"] = "pick up the cube"
    return features, raw


def _client(link, spec, raw, cid, requests, deadline, timeout, out, barrier):
    import grpc
    from lerobot.async_inference.helpers import TimedObservation
    from lerobot.transport import services_pb2, services_pb2_grpc
    from lerobot.transport.utils import send_bytes_in_chunks

    rng, wire = np.random.default_rng(cid), link.codec()
    record = {"client": cid, "latency_ms": [], "lost": 0, "wrong": 0, "errors": []}
    out.append(record)
    with channel(link.port, link.token, link.tls_ca) as conn:
        stub = services_pb2_grpc.AsyncInferenceStub(conn)
        try:
            stub.Ready(services_pb2.Empty(), timeout=timeout)
            stub.SendPolicyInstructions(services_pb2.PolicySetup(data=wire.dumps(spec)), timeout=timeout)
        except grpc.RpcError as err:
            record["errors"].append(f"handshake: {err.code().name}")
            return
        barrier.wait()
        for k in range(requests):
            if time.monotonic() > deadline:
                break
            obs = dict(raw)
            obs |= {n: float(rng.normal()) for n in raw if n.endswith(".pos")}
            for name, value in raw.items():
                if isinstance(value, np.ndarray):
                    obs[name] = rng.integers(0, 256, value.shape, dtype=np.uint8)
            step = cid * STRIDE + k
            timed = TimedObservation(timestamp=time.time(), timestep=step, observation=obs, must_go=True)
            start = time.perf_counter()
            try:
                chunks = send_bytes_in_chunks(wire.dumps(timed), services_pb2.Observation)
                stub.SendObservations(chunks, timeout=timeout)
                reply = stub.GetActions(services_pb2.Empty(), timeout=timeout)
            except grpc.RpcError as err:
                record["errors"].append(f"request {k}: {err.code().name}")
                continue
            elapsed = 1000 * (time.perf_counter() - start)
            if not reply.data:
                record["lost"] += 1
                continue
            actions = wire.loads(reply.data)  # nosec: pickle only with wire="pickle" (our own loopback server)
            steps = [a.get_timestep() for a in actions]
            if steps != list(range(step, step + spec.actions_per_chunk)):
                record["wrong"] += 1
            record["latency_ms"].append(elapsed)


def _dropper(link, spec, raw, cid, drops, timeout, out, barrier):
    """Sends an observation, abandons GetActions after 1 ms, closes the channel; `drops` times."""
    import grpc
    from lerobot.async_inference.helpers import TimedObservation
    from lerobot.transport import services_pb2, services_pb2_grpc
    from lerobot.transport.utils import send_bytes_in_chunks

    record, wire = {"client": cid, "dropper": True, "abandoned": 0, "errors": []}, link.codec()
    out.append(record)
    barrier.wait()
    for k in range(drops):
        conn = channel(link.port, link.token, link.tls_ca)
        stub = services_pb2_grpc.AsyncInferenceStub(conn)
        try:
            stub.Ready(services_pb2.Empty(), timeout=timeout)
            stub.SendPolicyInstructions(services_pb2.PolicySetup(data=wire.dumps(spec)), timeout=timeout)
            timed = TimedObservation(timestamp=time.time(), timestep=cid * STRIDE + k, observation=raw, must_go=True)
            stub.SendObservations(send_bytes_in_chunks(wire.dumps(timed), services_pb2.Observation), timeout=timeout)
            stub.GetActions(services_pb2.Empty(), timeout=0.001)
        except grpc.RpcError as err:
            if err.code() == grpc.StatusCode.DEADLINE_EXCEEDED:
                record["abandoned"] += 1
            else:
                record["errors"].append(err.code().name)
        finally:
            conn.close()


def run_load_test(
    port: int | Link,
    checkpoint: str | Path,
    policy_type: str = "retovla",
    clients: int = 8,
    requests: int = 10,
    droppers: int = 1,
    drops: int = 3,
    max_seconds: float = 300.0,
    timeout: float = 120.0,
    camera_px: int | None = None,
) -> dict:
    """Run the load test against a server on 127.0.0.1 (a port, or a `Link`); returns counts and percentiles."""
    from lerobot.async_inference.helpers import RemotePolicyConfig
    from lerobot.configs import PreTrainedConfig

    link = port if isinstance(port, Link) else Link(port)
    features, raw = lerobot_features(checkpoint, camera_px)
    chunk = PreTrainedConfig.from_pretrained(checkpoint).n_action_steps
    spec = RemotePolicyConfig(policy_type, str(checkpoint), features, actions_per_chunk=chunk, device="cpu")
    deadline = time.monotonic() + max_seconds
    records: list[dict] = []
    barrier = threading.Barrier(clients + droppers)
    threads = [
        threading.Thread(target=_client, args=(link, spec, raw, c, requests, deadline, timeout, records, barrier))
        for c in range(clients)
    ]
    threads += [
        threading.Thread(target=_dropper, args=(link, spec, raw, clients + d, drops, timeout, records, barrier))
        for d in range(droppers)
    ]
    started = time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=max_seconds + timeout)
    wall = time.perf_counter() - started
    served = [r for r in records if not r.get("dropper")]
    latencies = [x for r in served for x in r["latency_ms"]]
    p50, p95, p99 = (float(np.percentile(latencies, q)) for q in (50, 95, 99)) if latencies else (None,) * 3
    return {
        "clients": clients,
        "requests_per_client": requests,
        "sent": sum(len(r["latency_ms"]) + r["lost"] + r["wrong"] + len(r["errors"]) for r in served),
        "answered": len(latencies),
        "lost": sum(r["lost"] for r in served),
        "wrong_client": sum(r["wrong"] for r in served),
        "errors": [e for r in records for e in r["errors"]],
        "abandoned_by_droppers": sum(r.get("abandoned", 0) for r in records),
        "latency_ms": {"p50": p50, "p95": p95, "p99": p99, "max": max(latencies) if latencies else None},
        "wall_s": wall,
        "chunks_per_s": len(latencies) / wall if wall else 0.0,
        "alive_threads": sum(t.is_alive() for t in threads),
    }
