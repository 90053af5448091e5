"""A bounded load test of `retovla serve`: robots on LeRobot 0.7's own `RemoteClient`, and droppers.

Each robot does what `lerobot-rollout --inference.type=remote` does over the network, with LeRobot's
client: discovery, admission (one exclusive session), then `requests` times an observation (random,
the deployment's features) for a chunk of actions, then close. A robot refused at admission because every
session is taken (LeRobot's BUSY, `AdmissionDeniedError`) connects again until `admission_wait_s`; the
refusals are counted (`admissions_refused`). Robot c names its k-th observation `c<c>-<k>`, and a chunk is
checked against its request: observation id, request id, session and instance (LeRobot's client also
refuses a reply whose context differs, counted as wrong too). A request with no reply within the deadline
is lost. Droppers are robots that vanish mid-request: admitted, they send an observation with a deadline
far below the inference time and close their connection without closing their session, as a robot whose
process dies; the server must finish that inference for nobody, notice the robot is gone and free its
session after its `idle_timeout_s`, while the others are served. Bounded: robots, requests each and a
wall-clock deadline.
"""

from __future__ import annotations

import threading
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .security import write_zenoh_security


@dataclass(frozen=True)
class Link:
    """How the test's robots reach the server: endpoint, deployment, semantics, token, TLS authority."""

    endpoint: str
    deployment: str = "retovla"
    semantics: str = "retovla"
    token: str | None = None
    tls_ca: Path | None = None

    def config(self, security_file: str | None, action_timeout_s: float = 60.0, handshake_timeout_s: float = 10.0):
        """LeRobot's `RemoteInferenceConfig` of one robot (plain chunks appended: no playback cursors)."""
        # heavy (LeRobot's remote inference: Zenoh, torch): loaded when a robot connects
        from lerobot.inference import RemoteInferenceConfig

        return RemoteInferenceConfig(
            endpoint=self.endpoint,
            deployment=self.deployment,
            semantics=self.semantics,
            chunk_merge="append",
            handshake_timeout_s=handshake_timeout_s,
            action_timeout_s=action_timeout_s,
            zenoh_config_path=security_file,
        )


def admitted_client(config, deadline: float, record: dict):
    """LeRobot's `RemoteClient`, connected and admitted; a BUSY refusal connects again until `deadline`."""
    # heavy (LeRobot's remote inference: Zenoh, torch): loaded when a robot connects
    from lerobot.remote_inference import AdmissionDeniedError, RemoteClient

    while True:
        client = RemoteClient.connect(config)
        caps = client.capabilities
        try:
            client.admit(
                features=caps.features,
                action_feature=caps.action_feature,
                semantics=config.semantics,
                action_interval=caps.action_interval,
                mode="chunk",
            )
            return client
        except AdmissionDeniedError as err:
            client.close()
            record["admissions_refused"] += 1
            if time.monotonic() > deadline:
                raise TimeoutError(f"not admitted before the deadline: {err.diagnostic}") from err
            time.sleep(0.25)


def request(client, observation_id: str, rng: np.random.Generator, timeout_s: float | None = None):
    """(LeRobot's `ChunkRequest` of a random observation of the deployment's features, its request id)."""
    # heavy (LeRobot's remote inference: Zenoh, torch): loaded when a robot connects
    from lerobot.inference import ChunkRequest, ExecutionMode, ObservationSnapshot
    from lerobot.policies.rtc.action_queue import QueueSnapshot

    features = {}
    for feature in client.capabilities.features:
        if feature.kind == "rgb":
            features[feature.name] = rng.integers(0, 256, feature.shape, dtype=np.uint8)
        else:
            features[feature.name] = rng.normal(size=feature.shape).astype(feature.dtype)
    observation = ObservationSnapshot(features, time.monotonic(), "pick up the cube", observation_id=observation_id)
    request_id = uuid.uuid4().hex
    nothing_queued = QueueSnapshot(client.generation, 0, 0, None, None, ())
    chunk_request = ChunkRequest(
        observation, nothing_queued, request_id, client.generation, ExecutionMode.CHUNK, 0, time.monotonic()
    )
    return chunk_request, request_id


def _robot(link, security_file, cid, requests, deadline, admission_deadline, timeout, out, barrier):
    # heavy (LeRobot's remote inference: Zenoh, torch): loaded when a robot connects
    from lerobot.remote_inference import ProtocolError

    rng = np.random.default_rng(cid)
    record = {"client": cid, "latency_ms": [], "lost": 0, "wrong": 0, "errors": [], "admissions_refused": 0}
    record["session"] = record["instance"] = None
    out.append(record)
    barrier.wait()
    try:
        client = admitted_client(link.config(security_file, timeout), admission_deadline, record)
    except Exception as err:  # the test reports it
        record["errors"].append(f"admission: {type(err).__name__}: {err}")
        return
    record["session"], record["instance"] = client.session_id, client.instance_id
    try:
        for k in range(requests):
            if time.monotonic() > deadline:
                break
            chunk_request, request_id = request(client, f"c{cid}-{k}", rng)
            start = time.perf_counter()
            try:
                chunk = client.infer(chunk_request)
            except TimeoutError:
                record["lost"] += 1
                continue
            except ProtocolError as err:
                if "context differs" in str(err):
                    record["wrong"] += 1
                else:
                    record["errors"].append(f"request {k}: {err.code}: {err}")
                continue
            elapsed = 1000 * (time.perf_counter() - start)
            got = chunk.provenance
            expected = (f"c{cid}-{k}", request_id, client.session_id, client.instance_id)
            if (got.observation_id, got.request_id, got.session_id, got.server_instance_id) != expected:
                record["wrong"] += 1
                continue
            record["latency_ms"].append(elapsed)
    finally:
        try:
            client.close()
        except Exception as err:  # the test reports it
            record["errors"].append(f"close: {type(err).__name__}: {err}")


def _dropper(link, security_file, cid, drops, admission_deadline, out, barrier):
    record = {"client": cid, "dropper": True, "abandoned": 0, "errors": [], "admissions_refused": 0}
    out.append(record)
    rng = np.random.default_rng(cid)
    barrier.wait()
    for k in range(drops):
        try:
            client = admitted_client(link.config(security_file, action_timeout_s=0.001), admission_deadline, record)
        except Exception as err:  # the test reports it
            record["errors"].append(f"admission: {type(err).__name__}: {err}")
            return
        try:
            client.infer(request(client, f"d{cid}-{k}", rng)[0])  # published, then a 1 ms deadline
            record["errors"].append("a dropper was answered within 1 ms")
        except TimeoutError:
            record["abandoned"] += 1
        except Exception as err:  # the test reports it
            record["errors"].append(f"drop {k}: {type(err).__name__}: {err}")
        finally:
            client.transport.close()  # gone without closing its session, as a robot whose process died


def run_load_test(
    link: str | Link,
    clients: int = 12,
    requests: int = 3,
    droppers: int = 1,
    drops: int = 2,
    max_seconds: float = 300.0,
    timeout: float = 60.0,
    admission_wait_s: float = 60.0,
) -> dict:
    """Run the load test against a server (an endpoint such as `tcp/127.0.0.1:7447`, or a `Link`).

    Returns counts (sent, answered, lost, wrong_client, abandoned_by_droppers, admissions_refused, the
    distinct sessions and instances the robots had), the errors, and latency percentiles (observation
    sent to chunk received, waiting behind other robots' inference included).
    """
    link = link if isinstance(link, Link) else Link(link)
    security = write_zenoh_security("client", token=link.token, tls_ca=link.tls_ca)
    security_file = None if security is None else str(security.config_file)
    deadline = time.monotonic() + max_seconds
    admission_deadline = time.monotonic() + admission_wait_s
    records: list[dict] = []
    barrier = threading.Barrier(clients + droppers)
    common = (link, security_file)
    threads = [
        threading.Thread(
            target=_robot, args=(*common, c, requests, deadline, admission_deadline, timeout, records, barrier)
        )
        for c in range(clients)
    ]
    threads += [
        threading.Thread(target=_dropper, args=(*common, clients + d, drops, admission_deadline, records, barrier))
        for d in range(droppers)
    ]
    started = time.perf_counter()
    try:
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=max_seconds + timeout + admission_wait_s)
    finally:
        if security is not None:
            security.close()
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
        "admissions_refused": sum(r["admissions_refused"] for r in records),
        "sessions": len({r["session"] for r in served if r["session"]}),
        "instances": len({r["instance"] for r in served if r["instance"]}),
        "latency_ms": {"p50": p50, "p95": p95, "p99": p99, "max": max(latencies) if latencies else None},
        "wall_s": wall,
        "chunks_per_s": len(latencies) / wall if wall else 0.0,
        "alive_threads": sum(t.is_alive() for t in threads),
    }
