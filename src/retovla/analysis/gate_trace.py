"""Where the register gate opens and closes along closed-loop episodes (issue 20, part 3).

Per executed action chunk of a rollout (`retovla analyze --rollouts`): the step t at which the chunk was
predicted, the gate the expert's query tokens applied at each injected layer l, and the gripper's
distance to the task's object when the chunk was predicted (`Suite.gripper_object_distances`, the
simulator's privileged state; None where a suite cannot say). Per mode (docs/gates.md):

  query   s_i^l = sigmoid(w_l . x_i + b_l), x_i the normed hidden state of action token i: per chunk and
          layer the mean, min and max over the chunk's action tokens i and its flow steps
  logit   s = sigmoid(g) for every token (read from the recorded logit bias; the same number)
  scalar  s = sigmoid(g), constant per checkpoint (the gate sits in K_reg, V_reg: nothing to record)

Then across all chunks: Spearman's rho of the gate (mean over tokens, averaged over layers) against the
distance, and the mean gate in equal-count distance bins. One env per batch (the analysis's rollouts).
"""

from __future__ import annotations

from collections import defaultdict

import numpy as np
import torch

from lerobot_policy_retovla.registers import GATES

STATS = ("mean", "min", "max")


def chunk_gates(records: list[dict], layers: list[int], constant: float | None) -> dict[int, dict]:
    """{layer l: {"mean", "min", "max"} of s_i^l} over one chunk's records (all flow steps and layers).

    A record's "gate" is B x Q (one value per query token i; row 0, the one env); records without it
    (scalar gate) give `constant` = sigmoid(g) for every injected layer in `layers`.
    """
    by_layer: dict[int, list] = defaultdict(list)
    for r in records:
        if "gate" in r:
            by_layer[r["layer"]].append(r["gate"][0].float())
    if not by_layer:
        return {layer: dict.fromkeys(STATS, constant) for layer in layers}
    out = {}
    for layer, gates in sorted(by_layer.items()):
        s = torch.stack(gates)  # flow steps x Q
        out[layer] = {"mean": s.mean().item(), "min": s.min().item(), "max": s.max().item()}
    return out


def over_layers(layers: dict[int, dict]) -> dict:
    """The chunk's gate over its injected layers: mean of the layer means, min of the mins, max of the maxes."""
    values = list(layers.values())
    return {
        "mean": sum(v["mean"] for v in values) / len(values),
        "min": min(v["min"] for v in values),
        "max": max(v["max"] for v in values),
    }


class GateTracer:
    """Records every executed chunk of a rollout whose cross-attention `records` are being captured.

    Install `reset` as the policy's episode marker and `wrap(policy.select_action)` as its select_action:
    a chunk is a select_action call during which the recorder saw the expert's attention.
    """

    def __init__(self, policy, suite, records: list[dict]):
        self.records, self.suite = records, suite
        self.mode = policy.config.register_gate
        self.layers = list(policy.model.register_injection.layers)
        # a gate inside K_reg, V_reg is not in the attention's logits: its one value is recorded as is
        self.constant = policy.register_gate.item() if GATES[self.mode].in_values else None
        self.episodes: list[list[dict]] = []
        self._step = 0

    def reset(self) -> None:
        """A new episode starts (LeRobot's rollout resets the policy once per episode)."""
        self.episodes.append([])
        self._step = 0

    def wrap(self, select_action):
        """select_action that also records (step t, gate, distance) when it predicts a new chunk."""

        def traced(batch, *args, **kwargs):
            distances = self.suite.gripper_object_distances()  # before acting: the observation's state
            before = len(self.records)
            action = select_action(batch, *args, **kwargs)
            if len(self.records) > before:
                self.episodes[-1].append(self._chunk(self.records[before:], distances))
            self._step += 1
            return action

        return traced

    def _chunk(self, records: list[dict], distances: list[float] | None) -> dict:
        layers = chunk_gates(records, self.layers, self.constant)
        distance = None if distances is None else float(distances[0])
        return {"step": self._step, "distance": distance, "gate": over_layers(layers), "layers": layers}

    def result(self, episodes: list[dict]) -> dict:
        """The trace of the evaluated `episodes` (the suite's records, in order) and its summary."""
        if len(episodes) != len(self.episodes):
            raise RuntimeError(f"traced {len(self.episodes)} episodes for {len(episodes)} evaluated.")
        traced = [
            {"task": e["task"], "start": e["start"], "success": e["success"], "chunks": chunks}
            for e, chunks in zip(episodes, self.episodes, strict=True)
        ]
        chunks = [c for e in traced for c in e["chunks"]]
        return {
            "mode": self.mode,
            "layers": self.layers,
            "constant": not GATES[self.mode].per_token,  # scalar, logit: one sigmoid(g) per checkpoint
            "distance_available": bool(chunks) and all(c["distance"] is not None for c in chunks),
            "episodes": traced,
            "vs_distance": gate_vs_distance(traced, self.layers),
        }


def _spearman(distance, gate) -> dict:
    """Spearman's rho and p of gate against distance; None for both when either is constant (undefined)."""
    from scipy import stats  # scipy: loaded on use

    if len(distance) < 3 or np.ptp(distance) == 0 or np.ptp(gate) == 0:
        return {"spearman_rho": None, "spearman_p": None}
    test = stats.spearmanr(distance, gate)
    return {"spearman_rho": float(test.statistic), "spearman_p": float(test.pvalue)}


def gate_vs_distance(episodes: list[dict], layers: list[int], bins: int = 6) -> dict:
    """Across all chunks with a distance: Spearman of the gate (mean over tokens, layers averaged; and per
    layer) against the gripper-object distance, and the mean gate in `bins` equal-count distance bins."""
    chunks = [c for e in episodes for c in e["chunks"] if c["distance"] is not None]
    distance = np.array([c["distance"] for c in chunks])
    gate = np.array([c["gate"]["mean"] for c in chunks])
    out = {"chunks": len(chunks), **_spearman(distance, gate)}
    out["layers"] = {
        layer: _spearman(distance, np.array([c["layers"][layer]["mean"] for c in chunks])) for layer in layers
    }
    out["bins"] = [
        {
            "chunks": len(part),
            "distance_min": float(distance[part].min()),
            "distance_max": float(distance[part].max()),
            "distance_mean": float(distance[part].mean()),
            "gate_mean": float(gate[part].mean()),
            "gate_std": float(gate[part].std()),
        }
        for part in np.array_split(np.argsort(distance, kind="stable"), max(1, min(bins, len(chunks))))
        if len(part)
    ]
    return out
