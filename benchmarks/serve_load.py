"""Load test of `retovla serve` (LeRobot 0.7's remote inference over Zenoh) with concurrent robots.

Starts `retovla serve` in its own process on 127.0.0.1 (a token always, TLS with --tls), then N robot
threads in this one (each LeRobot's `RemoteClient` on its own Zenoh session) do discovery, admission and
their requests; droppers vanish mid-request. Prints and writes p50/p95/p99 latency (observation sent ->
chunk received, waiting behind other robots' inference included), chunks per second, lost and misrouted
replies, admissions refused (a robot arriving while every session is taken), errors.

--serialisation: instead, the cost of one observation's encode + decode at the full shape (two 512 px
cameras, 6 joints, a task) and of one 50-action chunk's, with LeRobot's codec, and of this server's screen
(a second decode of each received message, for the refusals), median over --reps.

    .venv/bin/python benchmarks/serve_load.py --out runs/bench/serve_load.json
    .venv/bin/python benchmarks/serve_load.py --tls --camera 512 --out runs/bench/serve_load_tls.json
    .venv/bin/python benchmarks/serve_load.py --serialisation --out runs/bench/serve_wire.json
    .venv/bin/python benchmarks/serve_load.py --checkpoint <checkpoint folder>/pretrained_model
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from retovla import machine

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


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", default=None, help="checkpoint to serve (default: a random tiny RetoVLA)")
    parser.add_argument("--clients", type=int, default=8, help="concurrent robots (default: 8)")
    parser.add_argument("--requests", type=int, default=20, help="requests per robot (default: 20)")
    parser.add_argument("--droppers", type=int, default=1, help="robots that vanish mid-request (default: 1)")
    parser.add_argument("--drops", type=int, default=5, help="times each dropper vanishes (default: 5)")
    parser.add_argument("--max-clients", type=int, default=None, help="server sessions (default: robots + droppers)")
    parser.add_argument("--idle-timeout", type=float, default=3.0, help="server's --idle-timeout (default: 3)")
    parser.add_argument("--max-seconds", type=float, default=300, help="wall-clock bound (default: 300)")
    parser.add_argument("--camera", type=int, default=None, help="robots send square frames of this size (px)")
    parser.add_argument("--tls", action="store_true", help="TLS too (a self-signed certificate)")
    parser.add_argument("--serialisation", action="store_true", help="measure encode + decode instead (no server)")
    parser.add_argument("--reps", type=int, default=200, help="with --serialisation: repetitions (default: 200)")
    parser.add_argument("--out", default="runs/bench/serve_load.json", help="results JSON (+ .md beside)")
    return parser.parse_args()


def server_command(port: int, checkpoint: Path, args: argparse.Namespace, folder: Path) -> tuple[list[str], dict]:
    """The `retovla serve` command line, and the `Link` fields its robots need."""
    from lerobot.configs import PreTrainedConfig

    sessions = args.max_clients or args.clients + args.droppers
    cmd = [sys.executable, "-m", "retovla.cli", "serve", str(checkpoint), "--port", str(port)]
    cmd += ["--max-clients", str(sessions), "--idle-timeout", str(args.idle_timeout), "--device", "cpu"]
    if args.camera:
        from lerobot.utils.import_utils import register_third_party_plugins

        register_third_party_plugins()
        for key in PreTrainedConfig.from_pretrained(checkpoint).image_features:
            if "empty_camera" not in key:
                cmd += ["--camera", f"{key.removeprefix('observation.images.')}={args.camera}x{args.camera}"]
    token = secrets.token_hex(32)
    (folder / "token").write_text(token + "\n")
    cmd += ["--token-file", str(folder / "token")]
    link = {"token": token}
    if args.tls:
        from retovla.serving.security import make_self_signed_certificate

        cert, key = make_self_signed_certificate(folder)
        cmd += ["--tls-cert", str(cert), "--tls-key", str(key)]
        link["tls_ca"] = cert
    return cmd, link


def load_test(args: argparse.Namespace) -> dict:
    from retovla.serving.load import Link, run_load_test
    from retovla.serving.security import endpoint, free_port

    with tempfile.TemporaryDirectory() as tmp:
        checkpoint = Path(args.checkpoint) if args.checkpoint else tiny_checkpoint(Path(tmp))
        port = free_port()
        cmd, link = server_command(port, checkpoint, args, Path(tmp))
        log = Path(tmp) / "server.log"
        server = subprocess.Popen(cmd, stdout=log.open("w"), stderr=subprocess.STDOUT)
        try:
            for _ in range(1200):  # "retovla serve: deployment ..." once it listens
                if "Ctrl-C stops it" in log.read_text() or server.poll() is not None:
                    break
                time.sleep(0.1)
            if "Ctrl-C stops it" not in log.read_text():
                raise RuntimeError(f"the server did not start:\n{log.read_text()[-2000:]}")
            result = run_load_test(
                Link(endpoint("127.0.0.1", port, tls=args.tls), **link),
                clients=args.clients,
                requests=args.requests,
                droppers=args.droppers,
                drops=args.drops,
                max_seconds=args.max_seconds,
            )
            time.sleep(0.5)
            result["server_alive_after"] = server.poll() is None
        finally:
            server.terminate()
            server.wait(timeout=30)
    result["link"] = "token" + (" + TLS" * args.tls)
    result["checkpoint"] = str(args.checkpoint or "random tiny RetoVLA, 2 cameras 64 px")
    result["camera_px"] = args.camera or "the policy's"
    result["server_slots"] = args.max_clients or args.clients + args.droppers  # "sessions": the robots' own
    return result


def load_table(result: dict) -> str:
    lat = result["latency_ms"]
    if lat["p50"] is None:
        return f"nothing answered: {result['errors'][:3]}\n"
    return (
        f"Machine: {result['machine']}; checkpoint: {result['checkpoint']}; link: {result['link']}; "
        f"camera frames sent: {result['camera_px']} px; server slots: {result['server_slots']}, distinct "
        f"robot sessions served: {result['sessions']}.\n\n"
        "| robots | requests | answered | lost | wrong client | abandoned (droppers) | admissions refused | p50 ms "
        "| p95 ms | p99 ms | chunks/s | server alive after |\n|---|---|---|---|---|---|---|---|---|---|---|---|\n"
        f"| {result['clients']} | {result['sent']} | {result['answered']} | {result['lost']} | "
        f"{result['wrong_client']} | {result['abandoned_by_droppers']} | {result['admissions_refused']} | "
        f"{lat['p50']:.0f} | {lat['p95']:.0f} | {lat['p99']:.0f} | {result['chunks_per_s']:.2f} | "
        f"{result['server_alive_after']} |\n"
    )


def full_shape_messages():
    """(an OBSERVATION, an ACTION reply) as a 6-joint arm with two 512 px cameras and a 50-action chunk make."""
    import numpy as np
    from lerobot.remote_inference.codec import RGBImage
    from lerobot.remote_inference.protocol import Envelope, MessageType

    rng = np.random.default_rng(0)
    ids = ("i" * 32, "s" * 32, 0, "r" * 32)
    cameras = {f"observation.images.{n}": RGBImage(rng.integers(0, 256, (512, 512, 3), np.uint8)) for n in "ab"}
    body = {"sequence": 1, "task": "pick up the cube and place it in the bowl", "observation_id": "o", "delay": 0}
    body["features"] = {"observation.state": rng.normal(size=6).astype(np.float32), **cameras}
    chunk = {"canonical_actions": rng.normal(size=(50, 6)).astype(np.float32), "execution_steps": 50}
    return Envelope(MessageType.OBSERVATION, *ids, body=body), Envelope(MessageType.ACTION, *ids, body=chunk)


def median_ms(fn, reps: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(reps):
        start = time.perf_counter()
        fn()
        times.append(1000 * (time.perf_counter() - start))
    return statistics.median(times)


def serialisation_cost(reps: int) -> dict:
    """Median ms of LeRobot's encode + decode, per observation and per chunk, and of this server's screen."""
    from lerobot.remote_inference.codec import decode_message, encode_message

    from retovla.serving.screen import screen

    observation, chunk = full_shape_messages()
    encoded = encode_message(observation)
    return {
        "reps": reps,
        "observation": "2 cameras 512x512x3 uint8 (raw), 6 joints, task",
        "chunk": "50 actions x 6 float32",
        "observation_bytes": len(encoded),
        "observation_ms": median_ms(lambda: decode_message(encode_message(observation)), reps),
        "chunk_ms": median_ms(lambda: decode_message(encode_message(chunk)), reps),
        "screen_ms": median_ms(lambda: screen(encoded), reps),
    }


def serialisation_table(result: dict) -> str:
    return (
        f"Machine: {result['machine']}; median of {result['reps']} repetitions; observation = {result['observation']}; "
        f"chunk = {result['chunk']}.\n\n"
        "| observation encode + decode ms | observation bytes | chunk encode + decode ms | screen (decode) ms |\n"
        "|---|---|---|---|\n"
        f"| {result['observation_ms']:.2f} | {result['observation_bytes']} | {result['chunk_ms']:.2f} | "
        f"{result['screen_ms']:.2f} |\n"
    )


def main() -> None:
    args = parse_args()
    result = serialisation_cost(args.reps) if args.serialisation else load_test(args)
    result["machine"] = machine.describe()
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
