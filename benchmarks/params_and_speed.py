"""Parameter delta of the registers on the full SmolVLA shape, and tiny-model speed, K=0 vs K=2.

Prints a markdown table and writes JSON. Speed is measured side by side in one process: the two
policies alternate, `--reps` times, and medians are reported. Run on an otherwise idle machine:

    .venv/bin/python benchmarks/params_and_speed.py --out runs/bench/params_and_speed.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import torch
from lerobot.configs import FeatureType, PolicyFeature

from lerobot_policy_retovla import RetoVLAConfig
from lerobot_policy_retovla.modeling_retovla import RetoVLAPolicy
from lerobot_policy_retovla.vlm_home import ensure_tiny_vlm


def config(vlm: Path, image: int, k: int, layers="last", cameras: int = 1, **kw) -> RetoVLAConfig:
    inputs = {
        f"observation.images.cam{i}": PolicyFeature(FeatureType.VISUAL, (3, image, image)) for i in range(cameras)
    }
    inputs["observation.state"] = PolicyFeature(FeatureType.STATE, (4,))
    return RetoVLAConfig(
        input_features=inputs,
        output_features={"action": PolicyFeature(FeatureType.ACTION, (4,))},
        vlm_model_name=str(vlm),
        resize_imgs_with_padding=(image, image),
        num_register_tokens=k,
        register_layers=layers,
        device="cpu",
        push_to_hub=False,
        **kw,
    )


def count(policy: RetoVLAPolicy) -> dict:
    params = list(policy.named_parameters())
    return {
        "total": sum(p.numel() for _, p in params),
        "trainable": sum(p.numel() for _, p in params if p.requires_grad),
        "registers": sum(p.numel() for n, p in params if n in set(policy.register_parameter_names())),
    }


def batch(b: int, image: int, chunk: int, with_action: bool) -> dict:
    out = {
        "observation.images.cam0": torch.rand(b, 3, image, image),
        "observation.state": torch.randn(b, 4),
        "observation.language.tokens": torch.randint(5, 300, (b, 12)),
        "observation.language.attention_mask": torch.ones(b, 12, dtype=torch.bool),
    }
    if with_action:
        out["action"] = torch.randn(b, chunk, 4)
        out["action_is_pad"] = torch.zeros(b, chunk, dtype=torch.bool)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--reps", type=int, default=15, help="alternating repetitions per measurement")
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    parser.add_argument("--out", default="runs/bench/params_and_speed.json")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    result = {"machine": f"{platform.machine()} {platform.processor() or ''} {os.cpu_count()} cores".strip()}
    result["threads"] = args.threads

    # 1. parameters on the full SmolVLA shape (SmolVLM2-500M shape, random weights, 16 VLM layers)
    full = ensure_tiny_vlm("smolvlm2-500m-shape")
    params = {}
    for name, k, layers in [
        ("smolvla (K=0)", 0, "last"),
        ("retovla K=2 last", 2, "last"),
        ("retovla K=2 all", 2, "all"),
    ]:
        policy = RetoVLAPolicy(config(full, 512, k, layers))
        params[name] = count(policy)
        del policy
    result["params_full_shape"] = params

    # 2. tiny model speed, K=0 vs K=2, interleaved
    tiny = ensure_tiny_vlm("tiny")
    chunk = 50
    policies = {}
    for k in (0, 2):
        torch.manual_seed(0)
        policies[k] = RetoVLAPolicy(
            config(
                tiny,
                64,
                k,
                chunk_size=chunk,
                n_action_steps=chunk,
                train_expert_only=False,
                freeze_vision_encoder=False,
            )
        )
    optims = {
        k: torch.optim.AdamW([p for p in pol.parameters() if p.requires_grad], lr=1e-4) for k, pol in policies.items()
    }
    train_b, obs = batch(8, 64, chunk, True), batch(1, 64, chunk, False)
    times = {k: {"train_step_ms": [], "new_chunk_ms": []} for k in policies}
    for rep in range(args.reps + 2):  # first two are warm-up
        for k, policy in policies.items():
            policy.train()
            t0 = time.perf_counter()
            loss, _ = policy.forward(train_b)
            loss.backward()
            optims[k].step()
            optims[k].zero_grad()
            t1 = time.perf_counter()
            policy.eval()
            policy.reset()
            policy.select_action(obs)
            t2 = time.perf_counter()
            if rep >= 2:
                times[k]["train_step_ms"].append(1000 * (t1 - t0))
                times[k]["new_chunk_ms"].append(1000 * (t2 - t1))
    result["tiny_speed"] = {k: {m: statistics.median(v) for m, v in d.items()} for k, d in times.items()}
    r = result["tiny_speed"]
    result["tiny_ratio_k2_over_k0"] = {m: r[2][m] / r[0][m] for m in r[0]}

    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2))
    print(f"machine: {result['machine']}, torch threads: {args.threads}, reps: {args.reps}\n")
    print("| full SmolVLA shape | total params | trainable (SmolVLA defaults) | register params |\n|---|---|---|---|")
    base = params["smolvla (K=0)"]["total"]
    for name, c in params.items():
        delta = c["total"] - base
        share = f"+{delta:,}, +{100 * delta / base:.2f}%"
        print(f"| {name} | {c['total']:,} ({share}) | {c['trainable']:,} | {c['registers']:,} |")
    print("\n| tiny model, batch 8 train / batch 1 chunk 50 | K=0 | K=2 | K=2 / K=0 |\n|---|---|---|---|")
    for m in r[0]:
        print(f"| {m} (median) | {r[0][m]:.1f} | {r[2][m]:.1f} | {result['tiny_ratio_k2_over_k0'][m]:.3f} |")


if __name__ == "__main__":
    main()
