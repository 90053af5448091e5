"""Why the register gate barely moves (issue 20, part 2): the gradient reaching g against the other
register parameters, and g's trajectory under LeRobot's optimiser for SmolVLA (the policy's AdamW
preset, its cosine-with-warmup schedule, lerobot-train's gradient clipping), per learning-rate scale
of the gate (`register_gate_lr_scale`).

Model: the tiny VLM (`retovla tiny-vlm`), K = 2, register_layers=last, the whole model trained, as in
the main job. Data: synthetic, where the actions depend on where a bright square sits in the image
(global spatial context, what the registers summarise), with the main job's learning rate and schedule
shape (optimizer_lr 5e-4, warmup steps // 20, decay over the run). About 1 minute per scale on 2
shared CPU cores (one thread), so 2 minutes for the default scales 1 and 100; findings in docs/gates.md:

    .venv/bin/python benchmarks/gate_gradients.py --scales 1,10,100 --out runs/bench/gate_gradients.json

Per parameter group it prints the mean gradient norm, the per-element RMS gradient (a scalar and a
matrix compared per coordinate) and the drift efficiency |theta_T - theta_0| / sum_t lr_t per element:
under Adam a coordinate moves at most about lr_t per step, so 1 means it moved the full budget in
one direction and 0 that its updates cancelled. For g it also prints the trajectory and the sign
consistency of its gradient (mean / std over steps).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")

import torch
from lerobot.configs import FeatureType, PolicyFeature

from lerobot_policy_retovla import RetoVLAConfig
from lerobot_policy_retovla.modeling_retovla import RetoVLAPolicy
from lerobot_policy_retovla.registers import GATES
from lerobot_policy_retovla.vlm_home import ensure_tiny_vlm

IMAGE, STATE, ACTION = 64, 4, 4
OFFSET = "gate offset (g, or b_l)"  # the parameters register_gate_lr_scale acts on
GROUPS = {  # name prefix -> group (first match); the rest is "other"
    "model.register_injection.gate.logit": OFFSET,
    "model.register_injection.gate.proj.": "query gate w_l",
    "model.spatial_aggregator.registers": "R_init",
    "model.spatial_aggregator.": "aggregator attention",
    "model.register_injection.": "register K/V projections",
    "model.vlm_with_expert.lm_expert.": "action expert",
    "model.vlm_with_expert.vlm.": "VLM",
}
ORDER = [*dict.fromkeys(GROUPS.values()), "other"]  # the printed tables' row order


def group_of(name: str) -> str:
    if name.startswith("model.register_injection.gate.proj.") and name.endswith(".bias"):
        return OFFSET
    return next((g for prefix, g in GROUPS.items() if name.startswith(prefix)), "other")


def synthetic_data(n: int, chunk: int, seed: int = 0) -> dict:
    """n preprocessed samples: a 10 px bright square at a random place on a noisy 64 px image; the
    action chunk moves the state's first two coordinates to the square's position (x, y in [-1, 1])."""
    g = torch.Generator().manual_seed(seed)
    images = torch.rand(n, 3, IMAGE, IMAGE, generator=g) * 0.3
    xy = torch.rand(n, 2, generator=g) * 2 - 1
    corner = ((xy + 1) / 2 * (IMAGE - 10)).long()
    for i, (cx, cy) in enumerate(corner.tolist()):
        images[i, :, cy : cy + 10, cx : cx + 10] = 1.0
    state = torch.randn(n, STATE, generator=g) * 0.5
    frac = torch.arange(1, chunk + 1).float()[None, :, None] / chunk  # 1/chunk .. 1
    to_target = state[:, None, :2] + frac * (xy[:, None] - state[:, None, :2])
    action = torch.cat(
        [to_target, (xy[:, :1] * xy[:, 1:])[:, None].expand(-1, chunk, -1), state[:, None, 2:3].expand(-1, chunk, -1)],
        -1,
    )
    tokens = torch.randint(5, 300, (1, 8), generator=g).expand(n, -1)
    return {
        "observation.images.cam0": images,
        "observation.state": state,
        "observation.language.tokens": tokens.clone(),
        "observation.language.attention_mask": torch.ones(n, 8, dtype=torch.bool),
        "action": action,
        "action_is_pad": torch.zeros(n, chunk, dtype=torch.bool),
    }


def make_policy(vlm: Path, args, scale: float) -> RetoVLAPolicy:
    torch.manual_seed(args.seed)  # the same initial weights for every scale
    config = RetoVLAConfig(
        input_features={
            "observation.images.cam0": PolicyFeature(FeatureType.VISUAL, (3, IMAGE, IMAGE)),
            "observation.state": PolicyFeature(FeatureType.STATE, (STATE,)),
        },
        output_features={"action": PolicyFeature(FeatureType.ACTION, (ACTION,))},
        vlm_model_name=str(vlm),
        resize_imgs_with_padding=(IMAGE, IMAGE),
        chunk_size=args.chunk,
        n_action_steps=args.chunk,
        num_register_tokens=2,
        register_gate=args.gate,
        register_gate_lr_scale=scale,
        optimizer_lr=args.lr,
        scheduler_warmup_steps=max(1, args.steps // 20),
        scheduler_decay_steps=args.steps,
        train_expert_only=False,
        freeze_vision_encoder=False,
        device="cpu",
        push_to_hub=False,
    )
    return RetoVLAPolicy(config)


def gate_value(policy) -> float:
    return policy.register_gate.item()


def offset(policy) -> float:
    """g, or the mean b_l for the query gate."""
    params = policy.gate_offset_parameters()
    return sum(p.detach().float().sum().item() for p in params) / sum(p.numel() for p in params)


def train(policy, data: dict, args) -> dict:
    """args.steps steps of lerobot-train's update: the preset optimiser and schedule, grad clipping."""
    config = policy.config
    optimizer = config.get_optimizer_preset().build(policy.get_optim_params())
    scheduler = config.get_scheduler_preset().build(optimizer, args.steps)
    clip = config.get_optimizer_preset().grad_clip_norm
    params = {n: p for n, p in policy.named_parameters() if p.requires_grad}
    start = {n: p.detach().clone() for n, p in params.items()}
    gate_params = {id(p) for p in policy.gate_offset_parameters()}
    sums = {g: {"norm": 0.0, "sq": 0.0, "n": 0} for g in {*GROUPS.values(), "other"}}
    g_grads, trajectory, lrs, clipped = [], [], [], 0
    rng = torch.Generator().manual_seed(args.seed + 1)
    n = data["action"].shape[0]
    policy.train()
    for step in range(args.steps):
        index = torch.randint(0, n, (args.batch_size,), generator=rng)
        loss, _ = policy.forward({k: v[index] for k, v in data.items()})
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        by_group: dict[str, float] = {}
        for name, p in params.items():
            if p.grad is not None:
                by_group[group_of(name)] = by_group.get(group_of(name), 0.0) + p.grad.pow(2).sum().item()
                sums[group_of(name)]["n"] += p.numel() if step == 0 else 0
        for group, sq in by_group.items():
            sums[group]["norm"] += math.sqrt(sq)
            sums[group]["sq"] += sq
        g_grads.append(sum(p.grad.sum().item() for p in policy.gate_offset_parameters()))
        total = torch.nn.utils.clip_grad_norm_(list(params.values()), clip)
        clipped += int(total > clip)
        lr_rest = optimizer.param_groups[0]["lr"]
        lr_gate = next(g["lr"] for g in optimizer.param_groups if any(id(p) in gate_params for p in g["params"]))
        lrs.append((lr_rest, lr_gate))
        optimizer.step()
        scheduler.step()
        trajectory.append(
            {
                "step": step + 1,
                "loss": loss.item(),
                "grad_g": g_grads[-1],
                "g": offset(policy),
                "gate": gate_value(policy),
            }
        )
    groups = {}
    lr_sum = sum(lr for lr, _ in lrs)
    for group, s in sums.items():
        if not s["n"]:
            continue
        moved = [(params[n].detach() - start[n]).abs() for n in params if group_of(n) == group]
        drift = torch.cat([m.flatten() for m in moved]).mean().item()
        lr_group = sum(lr for _, lr in lrs) if group == OFFSET else lr_sum
        groups[group] = {
            "elements": s["n"],
            "grad_norm_mean": s["norm"] / args.steps,
            "grad_rms_per_element": math.sqrt(s["sq"] / args.steps / s["n"]),
            "drift_per_element": drift,
            "drift_efficiency": drift / lr_group,
        }
    grads = torch.tensor(g_grads)
    tokens = token_gates(policy, {k: v[:32] for k, v in data.items()})
    return {
        "token_gates": tokens,
        "loss_vs_gate": loss_vs_gate(policy, {k: v[:64] for k, v in data.items()}, args.seed),
        "groups": groups,
        "trajectory": trajectory,
        "lr_sum": lr_sum,
        "gate_lr_sum": sum(lr for _, lr in lrs),
        "clipped_steps": clipped,
        "grad_g_mean": grads.mean().item(),
        "grad_g_std": grads.std().item(),
        "grad_g_positive_fraction": (grads > 0).float().mean().item(),
        "grad_g_abs_mean": grads.abs().mean().item(),
    }


def token_gates(policy, batch: dict) -> dict | None:
    """Query gate: the spread of the per-token gates sigmoid(w_l . x_i + b_l) over a batch's action tokens
    (training forward at a random flow time); None for the other modes."""
    if not GATES[policy.config.register_gate].per_token:
        return None
    from retovla.analysis.attention import capture_cross_attention

    with torch.no_grad(), capture_cross_attention(policy) as records:
        policy.forward(batch)
    gates = torch.cat([r["gate"].flatten() for r in records if "gate" in r])
    return {
        "min": gates.min().item(),
        "mean": gates.mean().item(),
        "max": gates.max().item(),
        "std": gates.std().item(),
    }


def loss_vs_gate(policy, batch: dict, seed: int) -> dict:
    """The trained model's flow-matching loss on 64 samples at fixed noise and flow time, with the gate
    forced to each value (the sweep's override) and as learned ("learned"): how much the loss cares."""
    from retovla.analysis.attention import gate_override

    g = torch.Generator().manual_seed(seed + 2)
    n, chunk = batch["action"].shape[:2]
    noise = torch.randn(n, chunk, policy.config.max_action_dim, generator=g)
    time = torch.rand(n, generator=g) * 0.9 + 0.05
    out = {}
    with torch.no_grad():
        for value in (None, 0.0, 0.25, 0.5, 0.75, 1.0):
            with gate_override(policy, value):
                out["learned" if value is None else str(value)] = policy.forward(batch, noise=noise, time=time)[
                    0
                ].item()
    return out


def schedule_lr_sum(lr: float, steps: int, warmup: int, decay: int, decay_lr: float = 2.5e-6) -> float:
    """sum_t lr_t of SmolVLA's cosine-with-warmup schedule over `steps` (LeRobot's own, auto-scaled as
    lerobot-train builds it when steps < decay)."""
    from lerobot.optim.schedulers import CosineDecayWithWarmupSchedulerConfig

    optimizer = torch.optim.SGD([torch.zeros(1, requires_grad=True)], lr=lr)
    config = CosineDecayWithWarmupSchedulerConfig(
        num_warmup_steps=warmup, num_decay_steps=decay, peak_lr=lr, decay_lr=decay_lr
    )
    factor = config.build(optimizer, steps).lr_lambdas[0]
    return sum(lr * factor(t) for t in range(steps))


def logit(p: float) -> float:
    return math.log(p / (1 - p))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--chunk", type=int, default=10)
    parser.add_argument("--lr", type=float, default=5e-4, help="optimizer_lr (the main job's)")
    parser.add_argument("--scales", default="1,100", help="register_gate_lr_scale values, comma-separated")
    parser.add_argument("--gate", default="scalar", choices=list(GATES))
    parser.add_argument("--samples", type=int, default=256)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1, help="1: on shared cores more threads only wait")
    parser.add_argument("--out", type=Path, default=None, help="write the numbers as JSON here")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    vlm = ensure_tiny_vlm("tiny")
    data = synthetic_data(args.samples, args.chunk, args.seed)
    print(
        f"# gate gradients: {args.gate} gate, {args.steps} steps, batch {args.batch_size}, lr {args.lr}, "
        f"{platform.machine()} {os.cpu_count()} cores, torch {torch.__version__}, {args.threads} threads\n"
    )
    results = {}
    for scale in [float(s) for s in args.scales.split(",")]:
        started = time.perf_counter()
        policy = make_policy(vlm, args, scale)
        g0, gate0 = offset(policy), gate_value(policy)
        r = train(policy, data, args)
        r["wall_s"] = time.perf_counter() - started
        r["g0"], r["gate0"] = g0, gate0
        results[scale] = r
        last = r["trajectory"][-1]
        print(f"## register_gate_lr_scale = {scale:g} ({r['wall_s']:.0f} s)\n")
        print("| group | elements | mean grad norm | RMS grad / element | mean |drift| / element | drift / sum lr |")
        print("|---|---|---|---|---|---|")
        for group, s in sorted(r["groups"].items(), key=lambda item: ORDER.index(item[0])):
            print(
                f"| {group} | {s['elements']} | {s['grad_norm_mean']:.3g} | {s['grad_rms_per_element']:.3g} | "
                f"{s['drift_per_element']:.3g} | {s['drift_efficiency']:.3f} |"
            )
        print(
            f"\nsum lr (rest) {r['lr_sum']:.4g}, sum lr (gate) {r['gate_lr_sum']:.4g}; clipped steps "
            f"{r['clipped_steps']}/{args.steps}"
        )
        print(
            f"grad g: mean {r['grad_g_mean']:.3g}, std {r['grad_g_std']:.3g}, mean/std "
            f"{r['grad_g_mean'] / r['grad_g_std']:.3f}, positive {r['grad_g_positive_fraction']:.0%}, "
            f"mean |grad| {r['grad_g_abs_mean']:.3g} (Adam eps 1e-8)"
        )
        print(
            f"g {g0:.5f} -> {last['g']:.5f} (sigmoid {gate0:.5f} -> {last['gate']:.5f}); |delta g| / sum lr "
            f"= {abs(last['g'] - g0) / r['gate_lr_sum']:.3f}; loss {r['trajectory'][0]['loss']:.3f} -> "
            f"{sum(t['loss'] for t in r['trajectory'][-10:]) / len(r['trajectory'][-10:]):.4f} (mean of the last 10)"
        )
        print(
            "loss at fixed noise and t, gate forced to: "
            + ", ".join(f"{k} {v:.5f}" for k, v in r["loss_vs_gate"].items())
        )
        if r["token_gates"]:
            t = r["token_gates"]
            print(
                f"token gates after training (32 samples x chunk): min {t['min']:.4f}, mean {t['mean']:.4f}, "
                f"max {t['max']:.4f}, std {t['std']:.4f}"
            )
        every = max(1, args.steps // 10)
        print(
            "\nstep: g (sigmoid) "
            + "  ".join(f"{t['step']}: {t['g']:+.4f} ({t['gate']:.4f})" for t in r["trajectory"][every - 1 :: every])
            + "\n"
        )
    # schedules without training: how far Adam (|step| <= lr, beta1 < sqrt(beta2)) can move a scalar at all
    job = schedule_lr_sum(5e-4, 2000, 100, 2000)
    observed = logit(0.50278)  # docs/results/main_default/report.md, step 2000
    print("## how far g can move: sum_t lr_t of the schedule\n")
    print(
        f"- the main job (2000 steps, optimizer_lr 5e-4, warmup 100, decay 2000): sum lr = {job:.4f}, so "
        f"sigmoid(g) <= {1 / (1 + math.exp(-job)):.4f}; observed 0.50278 at step 2000, g = {observed:.5f} = "
        f"{observed / job:.1%} of the budget"
    )
    for steps in (2000, 100_000):  # SmolVLA's preset: lr 1e-4, warmup 1000, decay 30000 (auto-scaled if shorter)
        budget = schedule_lr_sum(1e-4, steps, 1000, 30_000)
        print(
            f"- SmolVLA's preset, {steps} steps: sum lr = {budget:.4f}, sigmoid(g) <= {1 / (1 + math.exp(-budget)):.4f}"
        )
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        summary = {
            "args": {k: str(v) for k, v in vars(args).items()},
            "machine": platform.machine(),
            "cores": os.cpu_count(),
            "main_job_lr_sum": job,
            "results": results,
        }
        args.out.write_text(json.dumps(summary, indent=1))
        print(f"\nwrote {args.out}")


if __name__ == "__main__":
    main()
