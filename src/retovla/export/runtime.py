"""`OnnxPolicy`: runs an export folder (see the package docstring) with onnxruntime and numpy, without torch."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from safetensors.numpy import load_file

from .files import FORMAT, META_FILE, PREFIX_FILE, STEP_FILE, load_tokenizer, tokenize


class OnnxPolicy:
    """Runs an exported policy with onnxruntime: `predict_action_chunk(observation, task)` for raw observations
    (LeRobot's pre/post-processing from the saved statistics and tokenizer), `sample(inputs, noise)` in model
    space (the graphs and the Euler loop only)."""

    def __init__(self, directory: str | Path, providers: Sequence[str] | None = None, threads: int | None = None):
        import onnxruntime as ort  # optional (the `export` extra): needed once a policy runs

        self.directory = Path(directory)
        self.meta = json.loads((self.directory / META_FILE).read_text())
        if self.meta.get("format") != FORMAT:
            raise ValueError(f"{self.directory}: not a {FORMAT} export (format {self.meta.get('format')!r})")
        options = ort.SessionOptions()
        if threads:
            options.intra_op_num_threads = threads
        providers = list(providers or ["CPUExecutionProvider"])
        self.prefix = ort.InferenceSession(str(self.directory / PREFIX_FILE), options, providers=providers)
        self.step = ort.InferenceSession(str(self.directory / STEP_FILE), options, providers=providers)
        self.stats = {}
        if self.meta.get("statistics"):
            self.stats = load_file(str(self.directory / self.meta["statistics"]))
        info = self.meta.get("tokenizer")
        self._tokenizer = load_tokenizer(self.directory / info["file"]) if info else None

    # model space -------------------------------------------------------------------------------------------
    def prefix_pass(self, inputs: dict[str, np.ndarray]) -> list[np.ndarray]:
        """The prefix graph: [prefix_mask, k_i, v_i, ...] for inputs named as in policy.json's prefix_inputs."""
        feed = {name: np.ascontiguousarray(inputs[name]) for name in self.meta["prefix_inputs"]}
        return self.prefix.run(None, feed)

    def sample(
        self, inputs: dict[str, np.ndarray], noise: np.ndarray | None = None, num_steps: int | None = None, rng=None
    ) -> np.ndarray:
        """A chunk in model space (B x chunk x max_action_dim, normalised actions) by forward Euler from noise
        (t = 1) to t = 0, as LeRobot's euler_integrate; noise N(0, I) from `rng` when not given."""
        cache = self.prefix_pass(inputs)
        batch = cache[0].shape[0]
        if noise is None:
            rng = rng or np.random.default_rng()
            noise = rng.standard_normal((batch, self.meta["chunk_size"], self.meta["max_action_dim"]), dtype=np.float32)
        feed = {"prefix_mask": cache[0], **dict(zip(self.meta["kv_names"], cache[1:], strict=True))}
        steps = num_steps or self.meta["num_steps"]
        dt = -1.0 / steps
        x_t = np.asarray(noise, dtype=np.float32)
        for i in range(steps):
            t = np.full((batch,), 1.0 + i * dt, dtype=np.float32)
            (v_t,) = self.step.run(None, {**feed, "x_t": x_t, "time": t})
            x_t = x_t + np.float32(dt) * v_t
        return x_t

    # raw observations ---------------------------------------------------------------------------------------
    def tokenize(self, tasks: str | Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
        """Token ids and mask of task prompts, as LeRobot's preprocessor makes them (the task + "\\n")."""
        if self._tokenizer is None:
            raise ValueError("this export has no tokenizer (see policy.json); pass token ids: tokens=, token_mask=")
        tasks = [tasks] if isinstance(tasks, str) else list(tasks)
        if self.meta["processing"].get("newline", True):
            tasks = [t if t.endswith("\n") else t + "\n" for t in tasks]
        return tokenize(self._tokenizer, self.meta["tokenizer"], tasks)

    def _normalise(self, key: str, value: np.ndarray, section: str = "normalize") -> np.ndarray:
        mode = self.meta["processing"][section].get(key)
        if mode is None:
            return value
        s = {
            stat: self.stats[f"{section}/{key}/{stat}"]
            for stat in ("mean", "std", "min", "max", "q01", "q99", "q10", "q90")
            if f"{section}/{key}/{stat}" in self.stats
        }
        eps = np.float32(self.meta["processing"]["eps"])
        inverse = section == "unnormalize"
        if mode == "MEAN_STD":
            return value * s["std"] + s["mean"] if inverse else (value - s["mean"]) / (s["std"] + eps)
        low, high = {"MIN_MAX": ("min", "max"), "QUANTILES": ("q01", "q99"), "QUANTILE10": ("q10", "q90")}[mode]
        denom = s[high] - s[low]
        denom = np.where(denom == 0, eps, denom).astype(np.float32)
        if not inverse:
            return 2.0 * (value - s[low]) / denom - 1.0
        if mode == "MIN_MAX":  # LeRobot's order of operations, mode by mode
            return (value + 1) / 2 * denom + s[low]
        return (value + 1.0) * denom / 2.0 + s[low]

    def model_inputs(
        self, observation: dict, task: str | Sequence[str] | None = None, tokens=None, token_mask=None
    ) -> dict[str, np.ndarray]:
        """Prefix-graph inputs from a raw observation (policy key names, or the names the rename map takes):
        images float32 [0, 1] (3 x H x W or B x 3 x H x W), `<camera>_padding_mask` optional, state, and the task
        (or token ids)."""
        meta = self.meta
        rename = meta["processing"].get("rename_map", {})
        obs = {rename.get(k, k): v for k, v in observation.items()}
        state = np.asarray(obs[meta["state_key"]], dtype=np.float32)
        single = state.ndim == 1
        state = state[None] if single else state
        batch = state.shape[0]
        inputs = {}
        masks = np.ones((batch, len(meta["cameras"])), dtype=bool)
        if state.shape[-1] != meta["state_dim"]:
            raise ValueError(f"{meta['state_key']}: {state.shape[-1]} wide; this policy takes {meta['state_dim']}")
        for i, key in enumerate(meta["cameras"]):
            if key not in obs:
                raise ValueError(
                    f"missing camera {key!r}; pass it (a black image with {key}_padding_mask=False if absent)"
                )
            image = np.asarray(obs[key], dtype=np.float32)
            image = image[None] if image.ndim == 3 else image
            if list(image.shape[1:]) != meta["camera_shapes"][key] or image.shape[0] != batch:
                raise ValueError(
                    f"{key}: shape {list(image.shape)}; expected B x {meta['camera_shapes'][key]} with B = {batch}"
                )
            inputs[f"image_{i}"] = self._normalise(key, image)
            if f"{key}_padding_mask" in obs:
                masks[:, i] = np.asarray(obs[f"{key}_padding_mask"], dtype=bool).reshape(batch)
        inputs["image_masks"] = masks
        if tokens is None:
            if task is None:
                task = obs.get("task")
            if task is None:
                raise ValueError("give the task (a string, or one per sample) or token ids")
            tasks = [task] * batch if isinstance(task, str) else list(task)
            tokens, token_mask = self.tokenize(tasks)
        tokens = np.asarray(tokens, dtype=np.int64).reshape(batch, -1)
        token_mask = (
            np.ones_like(tokens, dtype=bool)
            if token_mask is None
            else np.asarray(token_mask, dtype=bool).reshape(batch, -1)
        )
        if meta["tokens_fixed"]:  # prefix_length set: the graph takes exactly tokenizer_max_length tokens
            length = meta["tokenizer_max_length"]
            tokens, token_mask = tokens[:, :length], token_mask[:, :length]
            extra = length - tokens.shape[1]
            tokens = np.pad(tokens, ((0, 0), (0, extra)))
            token_mask = np.pad(token_mask, ((0, 0), (0, extra)))
        inputs["tokens"], inputs["token_mask"] = tokens, token_mask
        inputs["state"] = self._normalise(meta["state_key"], state)
        return inputs

    def predict_action_chunk(
        self,
        observation: dict,
        task: str | Sequence[str] | None = None,
        noise=None,
        rng=None,
        tokens=None,
        token_mask=None,
    ) -> np.ndarray:
        """Actions (B x chunk x action_dim, unnormalised: the robot's units) for a raw observation."""
        inputs = self.model_inputs(observation, task, tokens, token_mask)
        chunk = self.sample(inputs, noise, rng=rng)[:, :, : self.meta["action_dim"]]
        return self._normalise("action", chunk, "unnormalize")
