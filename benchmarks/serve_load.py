"""Load test of `retovla serve` (LeRobot's async-inference protocol) with concurrent robot clients.

Starts the server in its own process on 127.0.0.1, then N client threads in this one (each its own
gRPC channel) run LeRobot's handshake and request loop; droppers abandon requests mid-way. Prints
and writes p50/p95/p99 latency (send observation -> actions received, queueing behind other
clients' inference included), chunks per second, lost and misrouted replies, errors.

    .venv/bin/python benchmarks/serve_load.py --out runs/bench/serve_load.json
    .venv/bin/python benchmarks/serve_load.py --checkpoint <checkpoint folder>/pretrained_model
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import socket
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", default=None, help="checkpoint to serve (default: a random tiny RetoVLA)")
    parser.add_argument("--clients", type=int, default=8, help="concurrent robot clients (default: 8)")
    parser.add_argument("--requests", type=int, default=20, help="requests per client (default: 20)")
    parser.add_argument("--droppers", type=int, default=1, help="clients that abandon requests (default: 1)")
    parser.add_argument("--drops", type=int, default=5, help="requests each dropper abandons (default: 5)")
    parser.add_argument("--max-seconds", type=float, default=300, help="wall-clock bound (default: 300)")
    parser.add_argument("--out", default="runs/bench/serve_load.json", help="results JSON (+ .md beside)")
    args = parser.parse_args()

    from retovla.serving_load import run_load_test

    with tempfile.TemporaryDirectory() as tmp:
        checkpoint = Path(args.checkpoint) if args.checkpoint else tiny_checkpoint(Path(tmp))
        port = free_port()
        cmd = [
            sys.executable,
            "-m",
            "retovla.cli",
            "serve",
            "--port",
            str(port),
            "--max-clients",
            str(args.clients + 4),
        ]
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
                port,
                checkpoint,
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
    result["machine"] = f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores"
    result["checkpoint"] = str(args.checkpoint or "random tiny RetoVLA, 2 cameras 64 px")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2))
    lat = result["latency_ms"]
    table = (
        f"Machine: {result['machine']}; checkpoint: {result['checkpoint']}.\n\n"
        "| clients | requests | answered | lost | wrong client | abandoned (droppers) | p50 ms | p95 ms | p99 ms "
        "| chunks/s | server alive after |\n|---|---|---|---|---|---|---|---|---|---|---|\n"
        f"| {result['clients']} | {result['sent']} | {result['answered']} | {result['lost']} | "
        f"{result['wrong_client']} | {result['abandoned_by_droppers']} | {lat['p50']:.0f} | {lat['p95']:.0f} | "
        f"{lat['p99']:.0f} | {result['chunks_per_s']:.2f} | {result['server_alive_after']} |\n"
    )
    out.with_suffix(".md").write_text(table)
    print(table)
    if result["errors"]:
        print("errors:", result["errors"])


if __name__ == "__main__":
    main()
