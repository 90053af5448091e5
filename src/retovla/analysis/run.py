"""`retovla analyze`: the register metrics of a checkpoint over a LeRobot dataset's frames.

For N frames spread evenly over the dataset, at fixed flow-matching noise and time (seeded):
attention masses M_reg / M_img / rest per layer and overall (Fig. 4a-b), the gate sweep's action
delta for sigmoid(g) in [0, 1] (Fig. 4c), and the action delta when R_scene is replaced by Gaussian
noise of matched statistics (Fig. 4d). Results as JSON.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch

from .attention import (
    action_delta,
    attention_masses,
    capture_cross_attention,
    gate_override,
    register_noise,
    velocity,
    without_registers,
)

GATE_VALUES = (0.0, 0.1, 0.25, 0.5, 0.75, 0.9, 1.0)


def dataset_batch(dataset_root: str | Path, preprocessor, frames: int, repo_id: str = "local/retovla_metaworld"):
    """N frames spread over the dataset, preprocessed as in training (with their action chunks)."""
    from lerobot.datasets import LeRobotDataset

    ds = LeRobotDataset(repo_id, root=dataset_root)
    index = torch.linspace(0, len(ds) - 1, frames).long().tolist()
    items = [ds[i] for i in index]
    keys = [k for k in items[0] if k.startswith("observation.")]
    raw = {k: torch.stack([it[k] for it in items]) for k in keys}
    raw["task"] = [it["task"] for it in items]
    return preprocessor(raw)


def analyze(policy, batch: dict, seed: int = 0) -> dict:
    """Masses, gate sweep and noise replacement for one preprocessed observation batch."""
    b = batch["observation.state"].shape[0]
    g = torch.Generator().manual_seed(seed)
    noise = torch.randn(b, policy.config.chunk_size, policy.config.max_action_dim, generator=g)
    time = torch.full((b,), 0.5)
    # velocity() runs the training forward, which needs an action target; its value does not enter v_t
    batch = {**batch, "action": torch.zeros(b, policy.config.chunk_size, policy.config.action_feature.shape[0])}
    with capture_cross_attention(policy) as records:
        reference = velocity(policy, batch, noise, time)
    result = {"frames": b, "time": 0.5, "masses": attention_masses(records)}
    result["velocity_norm"] = reference.flatten(1).norm(dim=1).mean().item()  # the scale of Delta A
    if policy.model.register_injection is None:
        return result
    result["gate"] = policy.register_gate.item()
    sweep = {}
    for value in GATE_VALUES:
        with gate_override(policy, value):
            sweep[value] = action_delta(reference, velocity(policy, batch, noise, time))
    result["gate_sweep_action_delta"] = sweep
    with register_noise(policy, scale=1.0, seed=seed):
        result["noise_action_delta"] = action_delta(reference, velocity(policy, batch, noise, time))
    with without_registers(policy):
        result["no_registers_action_delta"] = action_delta(reference, velocity(policy, batch, noise, time))
    return result


def analyze_checkpoint(
    checkpoint: str | Path,
    dataset_root: str | Path,
    frames: int = 32,
    out: str | Path | None = None,
    rollouts: int = 0,
    suite: str = "spatial",
    episode_length: int = 150,
) -> dict:
    """`analyze` on dataset frames; with `rollouts` > 0 also `rollout_masses` (that many episodes per task)."""
    from ..evaluation import load_checkpoint, settings_for_policy
    from ..sim.metaworld import suite_tasks

    policy, pre, post = load_checkpoint(checkpoint)
    policy.eval()
    result = {"checkpoint": str(checkpoint), **analyze(policy, dataset_batch(dataset_root, pre, frames))}
    if rollouts:
        settings = settings_for_policy(policy, episode_length)
        result["rollouts"] = rollout_masses(policy, pre, post, suite_tasks(suite), rollouts, settings)
    if out is not None:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        Path(out).write_text(json.dumps(result, indent=2))
    return result


def rollout_masses(policy, preprocessor, postprocessor, tasks, episodes: int, settings) -> dict:
    """M_reg / M_img per closed-loop episode (held-out seeds), and their mean ± std by outcome (Fig. 4a-b)."""
    import numpy as np

    from ..evaluation import evaluate

    starts: list[int] = []
    reset = policy.reset

    def marked_reset():  # LeRobot's rollout resets the policy once at the start of every episode
        starts.append(len(records))
        reset()

    with capture_cross_attention(policy) as records:
        policy.reset = marked_reset
        try:
            results = evaluate(policy, preprocessor, postprocessor, tuple(tasks), episodes, settings)
        finally:
            del policy.reset  # back to the class's method
    if len(starts) != len(results["episodes"]):
        raise RuntimeError(f"expected one policy reset per episode; saw {len(starts)} for {len(results['episodes'])}")
    bounds = [*starts[1:], len(records)]
    per_episode = []
    for ep, start, end in zip(results["episodes"], starts, bounds, strict=True):
        masses = attention_masses(records[start:end])
        per_episode.append({**ep, "M_reg": masses["M_reg"], "M_img": masses["M_img"], "M_rest": masses["M_rest"]})
    by_outcome = {}
    for outcome, name in ((True, "success"), (False, "failure")):
        group = [e for e in per_episode if e["success"] is outcome]
        if group:
            by_outcome[name] = {
                "episodes": len(group),
                **{f"{m}_mean": float(np.mean([e[m] for e in group])) for m in ("M_reg", "M_img")},
                **{f"{m}_std": float(np.std([e[m] for e in group])) for m in ("M_reg", "M_img")},
            }
    return {"episodes": per_episode, "by_outcome": by_outcome}
