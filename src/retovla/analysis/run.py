"""`retovla analyze`: the register analyses of a checkpoint over a LeRobot dataset's frames and rollouts.

For N frames spread evenly over the dataset, at fixed flow-matching noise and time (seeded):
attention masses M_reg / M_img / rest per layer and overall, per frame (Fig. 4a-b), the spatial
attention map of every camera (Fig. 7a-b), the gate sweep's action delta for sigmoid(g) in [0, 1]
(Fig. 4c), and the action delta when R_scene is replaced by Gaussian noise of matched statistics
(Fig. 4d). With a baseline checkpoint: Delta M_img on the same frames, overall, per layer and per
episode (Fig. 7f; its episode test also per layer), and the difference maps with the most increased
patches (Fig. 7c-e). With rollouts: masses per held-out episode split by outcome, paired Delta M_img per
episode, and the closed-loop success rate with R_scene replaced by noise against without (Fig. 4d), and
the register gate per executed chunk against the gripper's distance to the object (issue 20; gate_trace.py).
"""

from __future__ import annotations

import json
from collections import defaultdict
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from ..evaluation import load_checkpoint
from ..register_noise import register_noise
from ..suites import EvalRun, get_suite
from .attention import (
    MASSES,
    SIGN_TOL,
    action_delta,
    action_dims,
    attention_masses,
    capture_cross_attention,
    gate_override,
    patch_attention,
    sample_layer_masses,
    sample_masses,
    velocity,
    without_registers,
)
from .gate_trace import GateTracer
from .maps import difference_maps, mean_maps, model_view
from .plots import plot_analysis
from .report import write_analysis_report

# sigmoid(g) forced by the gate sweep; with register_gate="query" sigmoid(b_l), the tokens' gate offset
GATE_VALUES = (0.0, 0.1, 0.25, 0.5, 0.75, 0.9, 1.0)
FLOW_TIME = 0.5  # t of the masses, the maps and the t = 0.5 Delta A (a choice of ours; the paper gives no t)
# Delta A is also averaged over this grid of flow times (ours; t = 1 is pure noise in LeRobot's a_t):
FLOW_TIMES = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9)


def dataset_frames(dataset_root: str | Path, frames: int, repo_id: str = "local/retovla_metaworld") -> dict:
    """N raw frames spread evenly over a LeRobotDataset: observation.* tensors, task, episode_index."""
    from lerobot.datasets import LeRobotDataset  # heavy: loaded when frames are read

    if frames < 1:
        raise ValueError(f"--frames must be at least 1; got {frames}.")
    ds = LeRobotDataset(repo_id, root=dataset_root)
    index = sorted(set(torch.linspace(0, len(ds) - 1, frames).long().tolist()))
    items = [ds[i] for i in index]
    raw = {k: torch.stack([it[k] for it in items]) for k in items[0] if k.startswith("observation.")}
    raw["task"] = [it["task"] for it in items]
    raw["episode_index"] = [int(it["episode_index"]) for it in items]
    return raw


def _chunks(batch: dict, size: int) -> Iterator[dict]:
    n = batch["observation.state"].shape[0]
    for start in range(0, n, size):
        yield {k: v[start : start + size] if isinstance(v, Tensor | list) else v for k, v in batch.items()}


def _velocity(policy, batch: dict, noise: Tensor, time: Tensor, size: int, all_dims: bool = False) -> Tensor:
    """v_t of the whole batch (B x chunk x A, or x max_action_dim with `all_dims`), `size` frames at a time."""
    parts = [
        velocity(policy, part, noise[i : i + size], time[i : i + size], all_dims)
        for i, part in zip(range(0, noise.shape[0], size), _chunks(batch, size), strict=True)
    ]
    return torch.cat(parts)


def _deltas(reference: Tensor, changed: dict[str, Tensor], sweep: dict[float, Tensor]) -> dict:
    return {
        "velocity_norm": reference.flatten(1).norm(dim=1).mean().item(),
        "gate_sweep": {g: action_delta(reference, v) for g, v in sweep.items()},
        **{name: action_delta(reference, v) for name, v in changed.items()},
    }


def action_deltas(policy, batch: dict, noise: Tensor, t: float, size: int, seed: int = 0) -> dict:
    """Delta A (eq. Delta A) at flow time t of every intervention against the unchanged v_t, over the A
    action dimensions: {"velocity_norm": mean ||v_t||, "gate_sweep": {sigmoid(g): Delta A}, "noise":
    R_scene -> noise, "no_registers": registers removed, "all_dims": the same over all max_action_dim
    outputs (the measure before issue 16; the padded rows are untrained)}."""
    time = torch.full((noise.shape[0],), t)

    def run() -> Tensor:  # B x chunk x max_action_dim
        return _velocity(policy, batch, noise, time, size, all_dims=True)

    reference = run()
    sweep = {}
    for value in GATE_VALUES:
        with gate_override(policy, value):
            sweep[value] = run()
    with register_noise(policy, scale=1.0, seed=seed):
        changed = {"noise": run()}
    with without_registers(policy):
        changed["no_registers"] = run()
    a = action_dims(policy)
    out = _deltas(
        reference[..., :a], {k: v[..., :a] for k, v in changed.items()}, {g: v[..., :a] for g, v in sweep.items()}
    )
    return out | {"all_dims": _deltas(reference, changed, sweep)}


def mean_over_times(by_time: dict[float, dict]) -> dict:
    """The `action_deltas` dicts of several flow times averaged entry by entry (the same keys)."""
    n = len(by_time)
    rows = list(by_time.values())
    mean = {k: sum(r[k] for r in rows) / n for k in ("velocity_norm", "noise", "no_registers")}
    mean["gate_sweep"] = {g: sum(r["gate_sweep"][g] for r in rows) / n for g in rows[0]["gate_sweep"]}
    return mean


def _attention_pass(policy, batch: dict, noise: Tensor, batch_size: int) -> tuple[list, dict, dict, dict, Tensor]:
    """One forward per frame at FLOW_TIME with the attention captured: (records, per-frame masses (mean
    over layers), per-frame masses per layer, per-camera maps raw and renormalised, v_t B x chunk x A)."""
    b = noise.shape[0]
    time = torch.full((b,), FLOW_TIME)
    cameras = list(policy.config.image_features)
    records, per_frame, maps, reference = [], defaultdict(list), defaultdict(list), []
    per_layer: dict[int, dict[str, list]] = defaultdict(lambda: defaultdict(list))
    for i, part in zip(range(0, b, batch_size), _chunks(batch, batch_size), strict=True):
        with capture_cross_attention(policy) as part_records:
            reference.append(velocity(policy, part, noise[i : i + batch_size], time[i : i + batch_size]))
        records += part_records
        for name, values in sample_masses(part_records).items():
            per_frame[name] += values.tolist()
        for layer, masses in sample_layer_masses(part_records).items():
            for name, values in masses.items():
                per_layer[layer][name] += values.tolist()
        for renormalised in (False, True):
            for c, m in enumerate(patch_attention(part_records, renormalised)):
                maps[(cameras[c], renormalised)].append(m)
    layers = {layer: dict(m) for layer, m in per_layer.items()}
    return records, dict(per_frame), layers, maps, torch.cat(reference)


def analyze(policy, batch: dict, seed: int = 0, batch_size: int = 16, times: tuple[float, ...] = FLOW_TIMES) -> dict:
    """Masses, maps, gate sweep and noise replacement for one preprocessed observation batch.

    Masses and maps at t = FLOW_TIME; Delta A over the A action dimensions at FLOW_TIME (the
    *_action_delta keys) and averaged over `times` (action_delta_mean_over_times).
    """
    b = batch["observation.state"].shape[0]
    g = torch.Generator().manual_seed(seed)
    noise = torch.randn(b, policy.config.chunk_size, policy.config.max_action_dim, generator=g)
    # velocity() runs the training forward, which needs an action target; its value does not enter v_t
    batch = {**batch, "action": torch.zeros(b, policy.config.chunk_size, policy.config.action_feature.shape[0])}
    records, per_frame, per_frame_layers, maps, reference = _attention_pass(policy, batch, noise, batch_size)
    cameras = list(policy.config.image_features)
    result = {
        "frames": b,
        "time": FLOW_TIME,
        "action_dims": action_dims(policy),
        "masses": attention_masses(records),
        "per_frame": per_frame,
        "per_frame_layers": per_frame_layers,  # the same per layer l: {l: {M_reg: [..], ...}}
        "maps": mean_maps({c: torch.cat(maps[(c, False)]) for c in cameras}),
        "maps_renorm": mean_maps({c: torch.cat(maps[(c, True)]) for c in cameras}),
        "velocity_norm": reference.flatten(1).norm(dim=1).mean().item(),  # the scale of Delta A
    }
    if policy.model.register_injection is None:
        return result
    result["gate"] = policy.register_gate.item()
    result["gate_mode"] = policy.config.register_gate  # what "gate" and the sweep's values are (gate_override)
    with gate_override(policy, 0.0), capture_cross_attention(policy) as gate_records:
        _velocity(policy, batch, noise, torch.full((b,), FLOW_TIME), batch_size)
    closed = attention_masses(gate_records)
    by_time = {t: action_deltas(policy, batch, noise, t, batch_size, seed) for t in sorted({*times, FLOW_TIME})}
    at_t = by_time[FLOW_TIME]
    result["gate_sweep_action_delta"] = at_t["gate_sweep"]
    result["noise_action_delta"] = at_t["noise"]
    result["no_registers_action_delta"] = at_t["no_registers"]
    result["action_delta_by_time"] = by_time
    result["action_delta_mean_over_times"] = {"times": list(times)} | mean_over_times({t: by_time[t] for t in times})
    # eq. 2-3 with sigmoid(g) = 0: register logits 0, not -inf, so the registers keep mass (M_reg below)
    # and the other weights shrink; the actions differ from those without registers. With a logit-form
    # gate ("logit", "query") closed is exact: M_reg = 0 and action_delta = no_registers_action_delta.
    result["closed_gate"] = {
        "M_reg": closed["M_reg"],
        "M_img": closed["M_img"],
        "action_delta": at_t["gate_sweep"][0.0],
    }
    return result


def _episode_test(per_frame: list[float], episode_index: list[int]) -> dict:
    """Per episode the mean Delta over its frames (Fig. 7f), the episodes of each sign and a Wilcoxon
    signed-rank test over episodes (p None under 2 episodes or with every Delta 0)."""
    from scipy import stats  # scipy: loaded on use

    by_episode: dict[int, list[float]] = defaultdict(list)
    for episode, delta in zip(episode_index, per_frame, strict=True):
        by_episode[episode].append(delta)
    per_episode = [{"episode": e, "frames": len(d), "delta_M_img": sum(d) / len(d)} for e, d in by_episode.items()]
    deltas = [e["delta_M_img"] for e in per_episode]
    test = stats.wilcoxon(deltas) if len(deltas) >= 2 and any(deltas) else None
    return {
        "per_episode": per_episode,
        "episodes_positive": sum(d > SIGN_TOL for d in deltas),
        "episodes_negative": sum(d < -SIGN_TOL for d in deltas),
        "wilcoxon_p": None if test is None else float(test.pvalue),
    }


def image_mass_delta(reto: dict, baseline: dict, episode_index: list[int], key: str = "M_img") -> dict:
    """Delta of the image mass `key` (M_img or M_img_renorm), baseline minus RetoVLA, on the same frames:
    overall, per layer, per frame, per episode (mean over its frames; Fig. 7f) with a Wilcoxon
    signed-rank test over episodes; "layer_tests": that episode test per layer l on Delta at l alone (the
    layer average mixes the injected layers with those without registers)."""
    pairs = zip(baseline["per_frame"][key], reto["per_frame"][key], strict=True)
    per_frame = [bm - rm for bm, rm in pairs]
    base_layers = baseline["masses"]["layers"]
    layers = {
        layer: base_layers[layer][key] - m[key] for layer, m in reto["masses"]["layers"].items() if layer in base_layers
    }
    reto_frames, base_frames = reto.get("per_frame_layers", {}), baseline.get("per_frame_layers", {})
    layer_tests = {}
    for layer in layers:
        if layer in reto_frames and layer in base_frames:
            pairs = zip(base_frames[layer][key], reto_frames[layer][key], strict=True)
            layer_tests[layer] = {"delta_M_img": layers[layer]} | _episode_test(
                [bm - rm for bm, rm in pairs], episode_index
            )
    return {
        "delta_M_img": baseline["masses"][key] - reto["masses"][key],
        "layers": layers,
        "per_frame": per_frame,
        **_episode_test(per_frame, episode_index),
        "layer_tests": layer_tests,
    }


def compare_with_baseline(reto: dict, baseline: dict, episode_index: list[int]) -> dict:
    """The paper's Delta M_img = M_img(baseline) - M_img(RetoVLA) (top-level keys, `image_mass_delta`),
    the same for M_img_renorm ("renorm"), the softmax-only expectation of RetoVLA's M_img per layer,
    M_img(baseline) x (1 - M_reg(RetoVLA)) ("softmax_only_M_img"), and the difference maps with their
    most increased patches (Fig. 7c-e), raw ("maps") and renormalised ("maps_renorm")."""
    base_layers = baseline["masses"]["layers"]
    return image_mass_delta(reto, baseline, episode_index) | {
        "renorm": image_mass_delta(reto, baseline, episode_index, "M_img_renorm"),
        "softmax_only_M_img": {
            layer: base_layers[layer]["M_img"] * (1 - m["M_reg"])
            for layer, m in reto["masses"]["layers"].items()
            if layer in base_layers
        },
        "maps": difference_maps(reto["maps"], baseline["maps"]),
        "maps_renorm": difference_maps(reto["maps_renorm"], baseline["maps_renorm"]),
    }


def load_for_analysis(checkpoint: str | Path, device: str = "cpu"):
    """(policy, pre, post) of a RetoVLA checkpoint, or of a plain SmolVLA one as RetoVLA with K=0
    (bit-identical to SmolVLA, and it has the attention recorder the analysis needs)."""
    # heavy (LeRobot's SmolVLA, transformers): loaded with the checkpoint
    from lerobot_policy_retovla.modeling_retovla import RetoVLAPolicy, to_retovla_config

    policy, pre, post = load_checkpoint(checkpoint, device=device)
    if not isinstance(policy, RetoVLAPolicy):
        config = to_retovla_config(policy.config, num_register_tokens=0)
        policy = RetoVLAPolicy.from_pretrained(checkpoint, config=config)
    policy.eval()
    return policy, pre, post


def analyze_checkpoint(
    checkpoint: str | Path,
    dataset_root: str | Path,
    frames: int = 64,
    out: str | Path | None = None,
    baseline: str | Path | None = None,
    rollouts: int = 0,
    suite: str = "metaworld:spatial",
    episode_length: int | None = None,
) -> tuple[dict, dict]:
    """All analyses of `checkpoint` (and against `baseline`); returns (result, images for the maps).

    With `out` (a folder): analysis.json, the plots and report.md are written there. Rollouts run on
    `suite` (any suite of the registry, e.g. `libero:libero_spatial`) at its held-out starts.
    """
    policy, pre, post = load_for_analysis(checkpoint)
    raw = dataset_frames(dataset_root, frames)
    missing = [k for k in policy.config.image_features if k not in raw]
    if missing:
        raise ValueError(f"the dataset has no {missing}: analyse a checkpoint on the dataset it was trained on.")
    images = {k: model_view(raw[k][0], policy.config) for k in policy.config.image_features}
    result = {"checkpoint": str(checkpoint), "registers": policy.config.num_register_tokens}
    observations = {k: v for k, v in raw.items() if k != "episode_index"}
    result |= analyze(policy, pre(dict(observations)))
    result["episode_index"] = raw["episode_index"]
    base = None
    if baseline is not None:
        base, base_pre, base_post = load_for_analysis(baseline)
        base_result = analyze(base, base_pre(dict(observations)))
        result["baseline"] = {"checkpoint": str(baseline), "registers": base.config.num_register_tokens} | {
            k: base_result[k]
            for k in ("masses", "per_frame", "per_frame_layers", "maps", "maps_renorm", "velocity_norm")
        }
        result["comparison"] = compare_with_baseline(result, base_result, raw["episode_index"])
    if rollouts:
        bench, run = get_suite(suite), EvalRun(episodes=rollouts, episode_length=episode_length)
        result["rollouts"] = rollout_masses(policy, pre, post, bench, run)
        if base is not None:
            base_rollouts = rollout_masses(base, base_pre, base_post, bench, run)
            result["rollouts"]["baseline_episodes"] = base_rollouts["episodes"]
            result["rollouts"]["paired_delta_M_img"] = paired_episode_delta(
                base_rollouts["episodes"], result["rollouts"]["episodes"]
            )
        if policy.model.register_injection is not None:
            result["noise_rollouts"] = noise_success(policy, pre, post, bench, run, result["rollouts"])
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "analysis.json").write_text(json.dumps(result, indent=2))
        write_analysis_report(result, plot_analysis(result, out, images), out)
    return result, images


def rollout_masses(policy, preprocessor, postprocessor, suite, run) -> dict:
    """M_reg / M_img / M_rest / M_img_renorm per closed-loop episode (held-out seeds), and their mean ± std by
    outcome (Fig. 4a-b); with registers also "gate_trace": the gate per executed chunk against the gripper's
    distance to the object (`gate_trace.GateTracer`)."""
    starts: list[int] = []
    reset, tracer = policy.reset, None

    def marked_reset():  # LeRobot's rollout resets the policy once at the start of every episode
        starts.append(len(records))
        if tracer is not None:
            tracer.reset()
        reset()

    with capture_cross_attention(policy) as records:
        policy.reset = marked_reset
        if policy.model.register_injection is not None:  # the gate per executed chunk (gate_trace.py)
            tracer = GateTracer(policy, suite, records)
            policy.select_action = tracer.wrap(policy.select_action)
        try:
            results = suite.evaluate(policy, preprocessor, postprocessor, run)
        finally:
            del policy.reset  # back to the class's methods
            vars(policy).pop("select_action", None)
    if len(starts) != len(results["episodes"]):
        raise RuntimeError(f"expected one policy reset per episode; saw {len(starts)} for {len(results['episodes'])}")
    bounds = [*starts[1:], len(records)]
    per_episode = []
    for ep, start, end in zip(results["episodes"], starts, bounds, strict=True):
        masses = attention_masses(records[start:end])
        per_episode.append({**ep, **{m: masses[m] for m in MASSES}})
    by_outcome = {}
    for outcome, name in ((True, "success"), (False, "failure")):
        group = [e for e in per_episode if e["success"] is outcome]
        if group:
            by_outcome[name] = {
                "episodes": len(group),
                **{f"{m}_mean": float(np.mean([e[m] for e in group])) for m in ("M_reg", "M_img", "M_img_renorm")},
                **{f"{m}_std": float(np.std([e[m] for e in group])) for m in ("M_reg", "M_img", "M_img_renorm")},
            }
    out = {"episodes": per_episode, "by_outcome": by_outcome}
    if tracer is not None:
        out["gate_trace"] = tracer.result(results["episodes"])
    return out


def paired_episode_delta(baseline_episodes: list[dict], reto_episodes: list[dict]) -> list[dict]:
    """Delta M_img and Delta M_img_renorm per held-out episode, paired by (task, start): both policies start
    from the same scene, though their trajectories (and so their later observations) then differ."""
    base = {(e["task"], e["start"]): e for e in baseline_episodes}
    paired = []
    for e in reto_episodes:
        b = base.get((e["task"], e["start"]))
        if b is not None:
            renorm = b["M_img_renorm"] - e["M_img_renorm"]
            paired.append(
                {
                    "task": e["task"],
                    "start": e["start"],
                    "delta_M_img": b["M_img"] - e["M_img"],
                    "delta_M_img_renorm": renorm,
                }
            )
    return paired


def noise_success(policy, preprocessor, postprocessor, suite, run, clean: dict) -> dict:
    """Closed-loop success with R_scene replaced by matched Gaussian noise vs without, on the same
    held-out seeds: Wilson intervals, the paired difference interval and McNemar's exact test."""
    from ..stats import mcnemar_exact, paired_difference_interval, wilson_interval  # scipy: loaded on use

    with register_noise(policy, scale=1.0):
        noisy = suite.evaluate(policy, preprocessor, postprocessor, run)
    by_start = {(e["task"], e["start"]): e["success"] for e in noisy["episodes"]}
    pairs = [(e["success"], by_start[(e["task"], e["start"])]) for e in clean["episodes"]]
    first, second = [a for a, _ in pairs], [b for _, b in pairs]
    n = len(pairs)
    return {
        "episodes": n,
        "clean": {"successes": sum(first), "rate": sum(first) / n, "ci95": list(wilson_interval(sum(first), n))},
        "noise": {"successes": sum(second), "rate": sum(second) / n, "ci95": list(wilson_interval(sum(second), n))},
        "difference_ci95": list(paired_difference_interval(first, second)),
        "mcnemar": mcnemar_exact(first, second),
        "noise_episodes": noisy["episodes"],
    }
