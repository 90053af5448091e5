"""Load test of `retovla serve` (LeRobot's async-inference protocol) with concurrent robot clients.

Starts the server in its own process on 127.0.0.1, then N client threads in this one (each its own
gRPC channel) run LeRobot's handshake and request loop; droppers abandon requests mid-way. Prints
and writes p50/p95/p99 latency (send observation -> actions received, queueing behind other
clients' inference included), chunks per second, lost and misrouted replies, errors.

--wire safe (default): JSON + safetensors with a token (and TLS with --tls), as `retovla robot-client`;
--wire pickle: LeRobot's pickled payloads, the server started with --insecure-pickle (the old figures).
--serialisation: instead, the cost of one observation's encode + decode at the full shape (two 512 px
cameras, 6 joints, a task) and of one 50-action chunk's, safe and pickled, median over --reps.

    .venv/bin/python benchmarks/serve_load.py --out runs/bench/serve_load.json
    .venv/bin/python benchmarks/serve_load.py --wire pickle --out runs/bench/serve_load_pickle.json
    .venv/bin/python benchmarks/serve_load.py --serialisation --out runs/bench/serve_wire.json
    .venv/bin/python benchmarks/serve_load.py --checkpoint <checkpoint folder>/pretrained_model
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import secrets
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")


def tiny_checkpoint(folder: Path) -> Path:
    """A random tiny RetoVLA (two 64 px cameras, state 6, action 6) with its processors."""
    import torch
    from lerobot.configs import FeatureType, PolicyFeature

    from lerobot_policy_retovla import RetoVLAConfig, make_retovla_pre_post_processors
    from lerobot_policy_retovla.modeling_retovla import RetoVLAPolicy
    from lerobot_policy_retovla.vlm_home import ensure_tiny_vlm

    inputs = {f"observation.images.cam{i}": PolicyFeature(FeatureType.VISUAL, (3, 64, 64)) for i in range(2)}
    inputs["observation.state"] = PolicyFeature(FeatureType.STATE, (6,))
    config = RetoVLAConfig(
        input_features=inputs,
        output_features={"action": PolicyFeature(FeatureType.ACTION, (6,))},
        vlm_model_name=str(ensure_tiny_vlm("tiny")),
        resize_imgs_with_padding=(64, 64),
        device="cpu",
        push_to_hub=False,
    )
    torch.manual_seed(0)
    path = folder / "pretrained_model"
    RetoVLAPolicy(config).save_pretrained(path)
    stats = {k: {"mean": torch.zeros(6), "std": torch.ones(6)} for k in ("observation.state", "action")}
    for pipeline in make_retovla_pre_post_processors(config, stats):
        pipeline.save_pretrained(path)
    return path


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", default=None, help="checkpoint to serve (default: a random tiny RetoVLA)")
    parser.add_argument("--clients", type=int, default=8, help="concurrent robot clients (default: 8)")
    parser.add_argument("--requests", type=int, default=20, help="requests per client (default: 20)")
    parser.add_argument("--droppers", type=int, default=1, help="clients that abandon requests (default: 1)")
    parser.add_argument("--drops", type=int, default=5, help="requests each dropper abandons (default: 5)")
    parser.add_argument("--max-seconds", type=float, default=300, help="wall-clock bound (default: 300)")
    parser.add_argument("--wire", choices=("safe", "pickle"), default="safe", help="payload format (default: safe)")
    parser.add_argument("--camera-px", type=int, default=None, help="clients send square frames of this size")
    parser.add_argument("--tls", action="store_true", help="with --wire safe: TLS too (a self-signed certificate)")
    parser.add_argument("--serialisation", action="store_true", help="measure encode + decode instead (no server)")
    parser.add_argument("--reps", type=int, default=200, help="with --serialisation: repetitions (default: 200)")
    parser.add_argument("--out", default="runs/bench/serve_load.json", help="results JSON (+ .md beside)")
    return parser.parse_args()


def server_command(port: int, args: argparse.Namespace, folder: Path) -> tuple[list[str], dict]:
    """The `retovla serve` command line, and the `Link` fields its clients need."""
    cmd = [sys.executable, "-m", "retovla.cli", "serve", "--port", str(port), "--max-clients", str(args.clients + 4)]
    if args.wire == "pickle":
        return [*cmd, "--insecure-pickle"], {"wire": "pickle"}
    token = secrets.token_hex(32)
    (folder / "token").write_text(token + "\n")
    cmd += ["--token-file", str(folder / "token")]
    link = {"token": token}
    if args.tls:
        from retovla.serving_auth import make_self_signed_certificate

        cert, key = make_self_signed_certificate(folder)
        cmd += ["--tls-cert", str(cert), "--tls-key", str(key)]
        link["tls_ca"] = cert.read_bytes()
    return cmd, link


def load_test(args: argparse.Namespace) -> dict:
    from retovla.serving_load import Link, run_load_test

    with tempfile.TemporaryDirectory() as tmp:
        checkpoint = Path(args.checkpoint) if args.checkpoint else tiny_checkpoint(Path(tmp))
        port = free_port()
        cmd, link = server_command(port, args, Path(tmp))
        log = Path(tmp) / "server.log"
        server = subprocess.Popen(cmd, stdout=log.open("w"), stderr=subprocess.STDOUT)
        try:
            for _ in range(600):  # "policy server on ..." once it listens
                if "policy server on" in log.read_text() or server.poll() is not None:
                    break
                time.sleep(0.1)
            if "policy server on" not in log.read_text():
                raise RuntimeError(f"the server did not start:\n{log.read_text()[-2000:]}")
            result = run_load_test(
                Link(port, **link),
                checkpoint,
                clients=args.clients,
                requests=args.requests,
                droppers=args.droppers,
                drops=args.drops,
                max_seconds=args.max_seconds,
                camera_px=args.camera_px,
            )
            time.sleep(0.5)
            result["server_alive_after"] = server.poll() is None
        finally:
            server.terminate()
            server.wait(timeout=30)
    result["wire"] = "pickle (--insecure-pickle)" if args.wire == "pickle" else "safe + token" + (" + TLS" * args.tls)
    result["checkpoint"] = str(args.checkpoint or "random tiny RetoVLA, 2 cameras 64 px")
    result["camera_px"] = args.camera_px or "the policy's"
    return result


def load_table(result: dict) -> str:
    lat = result["latency_ms"]
    return (
        f"Machine: {result['machine']}; checkpoint: {result['checkpoint']}; wire: {result['wire']}; "
        f"camera frames sent: {result['camera_px']} px.\n\n"
        "| wire | clients | requests | answered | lost | wrong client | abandoned (droppers) | p50 ms | p95 ms "
        "| p99 ms | chunks/s | server alive after |\n|---|---|---|---|---|---|---|---|---|---|---|---|\n"
        f"| {result['wire']} | {result['clients']} | {result['sent']} | {result['answered']} | {result['lost']} | "
        f"{result['wrong_client']} | {result['abandoned_by_droppers']} | {lat['p50']:.0f} | {lat['p95']:.0f} | "
        f"{lat['p99']:.0f} | {result['chunks_per_s']:.2f} | {result['server_alive_after']} |\n"
    )


def full_shape_observation():
    """(TimedObservation, ObservationSchema, 50-action chunk) as a 6-joint arm with two 512 px cameras sends."""
    import numpy as np
    import torch
    from lerobot.async_inference.helpers import TimedAction, TimedObservation

    from retovla.serving_wire import ObservationSchema

    rng = np.random.default_rng(0)
    joints = [f"joint{i}.pos" for i in range(6)]
    cameras = {"front": (512, 512, 3), "wrist": (512, 512, 3)}
    raw = {j: float(rng.normal()) for j in joints} | {"task": "pick up the cube and place it in the bowl"}
    raw |= {name: rng.integers(0, 256, shape, dtype=np.uint8) for name, shape in cameras.items()}
    obs = TimedObservation(timestamp=time.time(), timestep=1234, observation=raw, must_go=True)
    chunk = [
        TimedAction(timestamp=time.time() + i / 30, timestep=1234 + i, action=a)
        for i, a in enumerate(torch.randn(50, 6))
    ]
    return obs, ObservationSchema(tuple(joints), cameras), chunk


def median_ms(fn, reps: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(reps):
        start = time.perf_counter()
        fn()
        times.append(1000 * (time.perf_counter() - start))
    return statistics.median(times)


def serialisation_cost(reps: int) -> dict:
    """Median ms of encode + decode, per observation and per chunk, for the safe and the pickled format."""
    import pickle  # nosec: our own objects, measured

    from retovla.serving_wire import decode_actions, decode_observation, encode_actions, encode_observation

    obs, schema, chunk = full_shape_observation()
    rows = {
        "safe": (
            lambda: decode_observation(encode_observation(obs), schema),
            lambda: decode_actions(encode_actions(chunk), action_dim=6),
            len(encode_observation(obs)),
        ),
        "pickle": (
            lambda: pickle.loads(pickle.dumps(obs)),
            lambda: pickle.loads(pickle.dumps(chunk)),
            len(pickle.dumps(obs)),
        ),
    }
    return {
        "reps": reps,
        "observation": "2 cameras 512x512x3 uint8, 6 joints, task",
        "chunk": "50 actions x 6 float32",
        **{
            wire: {"observation_ms": median_ms(o, reps), "chunk_ms": median_ms(c, reps), "observation_bytes": size}
            for wire, (o, c, size) in rows.items()
        },
    }


def serialisation_table(result: dict) -> str:
    lines = [
        f"Machine: {result['machine']}; median of {result['reps']} repetitions; observation = {result['observation']}; "
        f"chunk = {result['chunk']}.\n",
        "| wire | observation encode + decode ms | observation bytes | chunk encode + decode ms |",
        "|---|---|---|---|",
    ]
    for wire in ("safe", "pickle"):
        r = result[wire]
        lines.append(f"| {wire} | {r['observation_ms']:.2f} | {r['observation_bytes']} | {r['chunk_ms']:.2f} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    args = parse_args()
    result = serialisation_cost(args.reps) if args.serialisation else load_test(args)
    result["machine"] = f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores"
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2))
    table = serialisation_table(result) if args.serialisation else load_table(result)
    out.with_suffix(".md").write_text(table)
    print(table)
    if result.get("errors"):
        print("errors:", result["errors"])


if __name__ == "__main__":
    main()
