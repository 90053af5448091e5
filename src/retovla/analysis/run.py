"""`retovla analyze`: the register analyses of a checkpoint over a LeRobot dataset's frames and rollouts.

For N frames spread evenly over the dataset, along the policy's own sampling (LeRobot's Euler steps from
seeded noise x_1, the same noise for the baseline and every intervention; per flow step and averaged
over the steps): attention masses M_reg / M_img / rest per layer and overall, per frame (Fig. 4a-b), the
spatial attention map of every camera (Fig. 7a-b), the gate sweep's action delta for sigmoid(g) in [0, 1]
(Fig. 4c), and the action delta when R_scene is replaced by Gaussian noise of matched statistics
(Fig. 4d). With a baseline checkpoint: Delta M_img on the same frames, overall, per layer, per flow step
and per episode (Fig. 7f; its episode test also per layer), and the difference maps with the most
increased patches (Fig. 7c-e). With rollouts: masses per held-out episode split by outcome, paired Delta M_img per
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

from ..checkpoint_evaluation import load_checkpoint
from ..register_noise import register_noise
from ..suites import EvalRun, get_suite
from .analysis_report import write_analysis_report
from .attention import (
    MASSES,
    SIGN_TOL,
    action_delta,
    action_dims,
    attention_masses,
    capture_cross_attention,
    flow_steps,
    gate_override,
    patch_attention,
    sample_layer_masses,
    sample_masses,
    without_registers,
)
from .gate_trace import GateTracer
from .maps import difference_maps, mean_maps, model_view
from .plots import plot_analysis

# sigmoid(g) forced by the gate sweep; with register_gate="query" sigmoid(b_l), the tokens' gate offset
GATE_VALUES = (0.0, 0.1, 0.25, 0.5, 0.75, 0.9, 1.0)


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


def sample(policy, batch: dict, noise: Tensor, size: int) -> dict:
    """The policy's own sampling (`predict_action_chunk`) of `batch` from x_1 = `noise` (B x chunk x
    max_action_dim), `size` frames at a time, every flow step recorded (`flow_steps`).

    Returns {"steps": per flow step k {"time": t_k, "x_t": B x chunk x max_action_dim (the step's input),
    "v_t": the same, "parts": its attention records, one list per part of `size` frames}, "actions": the
    sampled chunk a_0, B x chunk x A}. batch["action"], if there, is not read.
    """
    parts, actions = [], []
    for i, part in zip(range(0, noise.shape[0], size), _chunks(batch, size), strict=True):
        with flow_steps(policy) as steps:
            actions.append(policy.predict_action_chunk(part, noise=noise[i : i + size]))
        parts.append(steps)
    steps = [
        {
            "time": by_part[0]["time"],
            "x_t": torch.cat([s["x_t"] for s in by_part]),
            "v_t": torch.cat([s["v_t"] for s in by_part]),
            "parts": [s["records"] for s in by_part],
        }
        for by_part in zip(*parts, strict=True)
    ]
    return {"steps": steps, "actions": torch.cat(actions)}


def _maps(parts: list[list[dict]], cameras: list[str]) -> dict:
    """{"maps", "maps_renorm"}: each camera's patch map (`patch_attention`, raw and renormalised), mean
    over the frames of all parts (each part's records from one batch)."""
    out = {}
    for key, renormalised in (("maps", False), ("maps_renorm", True)):
        per_part = [patch_attention(records, renormalised) for records in parts]  # part -> camera -> B x N_img
        out[key] = mean_maps({c: torch.cat([m[i] for m in per_part]) for i, c in enumerate(cameras)})
    return out


def trajectory_attention(trajectory: dict, cameras: list[str]) -> dict:
    """Masses and maps of a `sample` trajectory, averaged over its flow steps, and per step k (*_by_step).

    masses: M_reg, M_img, M_rest, M_img_renorm per layer and overall (`attention_masses`); per_frame: the
    same per frame (B lists, mean over layers and steps); per_frame_layers: {l: per_frame at layer l};
    maps, maps_renorm: per camera (`_maps`).
    """
    steps = trajectory["steps"]
    by_part = [[r for s in steps for r in s["parts"][j]] for j in range(len(steps[0]["parts"]))]
    per_frame: dict[str, list] = defaultdict(list)
    per_layer: dict[int, dict[str, list]] = defaultdict(lambda: defaultdict(list))
    for records in by_part:
        for name, values in sample_masses(records).items():
            per_frame[name] += values.tolist()
        for layer, masses in sample_layer_masses(records).items():
            for name, values in masses.items():
                per_layer[layer][name] += values.tolist()
    return {
        "masses": attention_masses([r for records in by_part for r in records]),
        "masses_by_step": [attention_masses([r for part in s["parts"] for r in part]) for s in steps],
        "per_frame": dict(per_frame),
        "per_frame_layers": {layer: dict(m) for layer, m in per_layer.items()},  # {l: {M_reg: [..], ...}}
        **_maps(by_part, cameras),
        "maps_by_step": [_maps(s["parts"], cameras) for s in steps],
    }


def _deltas(reference: Tensor, changed: dict[str, Tensor], sweep: dict[float, Tensor], norm: str = "velocity_norm"):
    """{norm: mean ||reference||, "gate_sweep": {sigmoid(g): Delta A}, name: Delta A}; tensors B x chunk x dims."""
    return {
        norm: reference.flatten(1).norm(dim=1).mean().item(),
        "gate_sweep": {g: action_delta(reference, v) for g, v in sweep.items()},
        **{name: action_delta(reference, v) for name, v in changed.items()},
    }


def _step_deltas(reference: dict, changed: dict[str, dict], sweep: dict[float, dict], dims: int | None) -> list:
    """`_deltas` of v_k at each flow step k over the first `dims` outputs (None: all); every v_k is taken
    on its own run's trajectory (`sample` results from the same noise)."""

    def v(run: dict, k: int) -> Tensor:  # B x chunk x dims
        return run["steps"][k]["v_t"][..., :dims]

    return [
        _deltas(v(reference, k), {n: v(r, k) for n, r in changed.items()}, {g: v(r, k) for g, r in sweep.items()})
        for k in range(len(reference["steps"]))
    ]


def mean_over_steps(rows: list[dict]) -> dict:
    """`_deltas` dicts of the flow steps averaged entry by entry (the same keys)."""
    mean = {k: sum(r[k] for r in rows) / len(rows) for k in ("velocity_norm", "noise", "no_registers")}
    mean["gate_sweep"] = {g: sum(r["gate_sweep"][g] for r in rows) / len(rows) for g in rows[0]["gate_sweep"]}
    return mean


def action_deltas(policy, batch: dict, noise: Tensor, size: int, seed: int = 0, reference: dict | None = None):
    """Delta A (eq. Delta A) of every intervention against the policy as it is, along the sampling: every run
    starts from the same x_1 = `noise` and follows its own Euler steps, and at step k Delta A = ||v_k - v̂_k||_2
    per frame (A action dimensions), mean over frames.

    Returns {"by_step": per step {"step": k, "time": t_k, "velocity_norm": mean ||v_k||, "gate_sweep":
    {sigmoid(g): Delta A}, "noise": R_scene -> noise, "no_registers": registers removed, "all_dims": the same
    over all max_action_dim outputs (the measure before issue 16; the padded rows are untrained)}, "mean": the
    same averaged over the steps, "final": ||a_0 - â_0|| of the sampled chunks, "closed_gate": {M_reg, M_img}
    of the sigmoid(g) = 0 run}. `reference`: the unchanged run (`sample`), if already made.
    """
    reference = sample(policy, batch, noise, size) if reference is None else reference
    sweep = {}
    for value in GATE_VALUES:
        with gate_override(policy, value):
            sweep[value] = sample(policy, batch, noise, size)
    with register_noise(policy, scale=1.0, seed=seed):
        changed = {"noise": sample(policy, batch, noise, size)}
    with without_registers(policy):
        changed["no_registers"] = sample(policy, batch, noise, size)
    a = action_dims(policy)
    on_a, on_all = _step_deltas(reference, changed, sweep, a), _step_deltas(reference, changed, sweep, None)
    by_step = [
        {"step": k, "time": s["time"], **d, "all_dims": e}
        for k, (s, d, e) in enumerate(zip(reference["steps"], on_a, on_all, strict=True))
    ]
    final = _deltas(
        reference["actions"],
        {n: r["actions"] for n, r in changed.items()},
        {g: r["actions"] for g, r in sweep.items()},
        norm="action_norm",
    )
    closed = attention_masses([r for s in sweep[0.0]["steps"] for part in s["parts"] for r in part])
    return {
        "by_step": by_step,
        "mean": mean_over_steps(on_a) | {"all_dims": mean_over_steps(on_all)},
        "final": final,
        "closed_gate": {"M_reg": closed["M_reg"], "M_img": closed["M_img"]},
    }


def analyze(policy, batch: dict, seed: int = 0, batch_size: int = 16) -> dict:
    """Masses, maps, gate sweep and noise replacement for one preprocessed observation batch, measured along
    the policy's own sampling (`sample`) from seeded noise x_1: the same x_1 for every checkpoint of the same
    chunk_size and max_action_dim, and for every intervention.

    Per flow step k (the *_by_step keys, in sampling order t = 1, 1 - 1/n, ..., 1/n) and averaged over
    the steps (masses, per_frame, maps, velocity_norm, action_delta); final_action_delta: of the sampled chunks.
    """
    b = batch["observation.state"].shape[0]
    g = torch.Generator().manual_seed(seed)
    noise = torch.randn(b, policy.config.chunk_size, policy.config.max_action_dim, generator=g)  # x_1
    reference = sample(policy, batch, noise, batch_size)
    a = action_dims(policy)
    norms = [s["v_t"][..., :a].flatten(1).norm(dim=1).mean().item() for s in reference["steps"]]  # ||v_k||
    result = {
        "frames": b,
        "num_steps": len(reference["steps"]),
        "flow_times": [s["time"] for s in reference["steps"]],
        "action_dims": a,
        **trajectory_attention(reference, list(policy.config.image_features)),
        "velocity_norm": sum(norms) / len(norms),  # the scale of Delta A
        "velocity_norm_by_step": norms,
    }
    if policy.model.register_injection is None:
        return result
    deltas = action_deltas(policy, batch, noise, batch_size, seed, reference)
    result["gate"] = policy.register_gate.item()
    result["gate_mode"] = policy.config.register_gate  # what "gate" and the sweep's values are (gate_override)
    result["action_delta"] = deltas["mean"]
    result["action_delta_by_step"] = deltas["by_step"]
    result["final_action_delta"] = deltas["final"]
    # eq. 2-3 with sigmoid(g) = 0: register logits 0, not -inf, so the registers keep mass (M_reg below)
    # and the other weights shrink; the actions differ from those without registers. With a logit-form
    # gate ("logit", "query") closed is exact: M_reg = 0 and its Delta A = action_delta["no_registers"].
    result["closed_gate"] = deltas["closed_gate"] | {"action_delta": deltas["mean"]["gate_sweep"][0.0]}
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


def step_mass_delta(reto: dict, baseline: dict) -> list[dict]:
    """Delta M_img and renormalised Delta M_img (layer average) at each flow step k, {"time": t_k, ...};
    [] unless both were sampled on the same flow times (masses_by_step)."""
    if "masses_by_step" not in reto or reto.get("flow_times") != baseline.get("flow_times"):
        return []
    pairs = zip(reto["flow_times"], baseline["masses_by_step"], reto["masses_by_step"], strict=True)
    return [
        {"time": t, "delta_M_img": b["M_img"] - r["M_img"], "delta_M_img_renorm": b["M_img_renorm"] - r["M_img_renorm"]}
        for t, b, r in pairs
    ]


def compare_with_baseline(reto: dict, baseline: dict, episode_index: list[int]) -> dict:
    """The paper's Delta M_img = M_img(baseline) - M_img(RetoVLA) (top-level keys, `image_mass_delta`),
    the same for M_img_renorm ("renorm"), both per flow step ("by_step", `step_mass_delta`), the
    softmax-only expectation of RetoVLA's M_img per layer, M_img(baseline) x (1 - M_reg(RetoVLA))
    ("softmax_only_M_img"), and the difference maps with their most increased patches (Fig. 7c-e), raw
    ("maps") and renormalised ("maps_renorm")."""
    base_layers = baseline["masses"]["layers"]
    return image_mass_delta(reto, baseline, episode_index) | {
        "renorm": image_mass_delta(reto, baseline, episode_index, "M_img_renorm"),
        "by_step": step_mass_delta(reto, baseline),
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
            for k in (
                *("masses", "masses_by_step", "per_frame", "per_frame_layers", "maps", "maps_renorm"),
                *("num_steps", "flow_times", "velocity_norm"),
            )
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
