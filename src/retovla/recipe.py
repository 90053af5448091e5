"""A suite's comparison at the paper's budget on a GPU machine: two starts, one schedule, one horizon.

`retovla recipe --suite NAME` prints it for a suite whose `Suite.gpu_target()` says where the demonstrations
come from and what is evaluated (`GpuTarget`); `GpuRecipe` holds what every suite shares.

The paper (Sec. IV-A, "Model and Training Setup"): "For efficiency, we retained only the first 16 layers
of SmolVLM2-500M. Training lasted 100k steps with a batch size of 64. RetoVLA used two Register Tokens
in its Action Expert; the baseline used none." Everything else here is our choice, stated:

- start "vlm": SmolVLM2-500M's first 16 layers (LeRobot's SmolVLA defaults `vlm_model_name`,
  `num_vlm_layers=16`, with `load_vlm_weights=true`) and a new action expert; the paper's text describes
  this. Start "smolvla_base": fine-tune the released SmolVLA (`lerobot/smolvla_base`: the same 16 layers
  and an action expert pretrained on community data); the paper does not mention it.
- schedule: LeRobot's SmolVLA preset decays the learning rate by a cosine from step 0 to
  `scheduler_decay_steps` (30k by default) and holds the floor (2.5e-6) after it; it rescales only runs
  shorter than that (lerobot/optim/schedulers.py). The decay is set to the run's length unless given.
- horizon: the paper does not state `n_action_steps` (for LIBERO or its simulation). Its baseline is SmolVLA,
  and LeRobot's LIBERO docs recommend 10 for SmolVLA ("the paper-aligned recipe", citing the SmolVLA paper's
  Table 13: executing 50 actions ~51.8% on average, 10 ~82.8%, 1 ~80.3%); we use 10 for every suite.
  Training records it in the checkpoint's config; the evaluation passes it explicitly and the result files
  and tables record it.
- checkpoints every 10k steps: the paper reports each LIBERO policy at its best checkpoint, 40k-50k for
  SmolVLA and 60k-70k for RetoVLA (Appendix, "Detailed LIBERO Benchmark Results"), without saying how chosen.
  Here, as in the main job (`checkpoints.py`): each saved checkpoint on `val_episodes` validation starts per
  task, each arm's best there (`retovla best-checkpoint`) on the test starts, tables for last and best.

Each suite's own choices (data, episodes) are in its docs' "GPU recipe" section (`GpuTarget.docs`).
"""

from __future__ import annotations

from dataclasses import dataclass

from .suites import GpuTarget, suite_class, suite_classes

STARTS = {
    "vlm": ("load_vlm_weights", "true"),
    "smolvla_base": ("pretrained_path", "lerobot/smolvla_base"),
}
REGISTERS = (0, 2)  # the baseline and the paper's two Register Tokens


def recipe_targets() -> dict[str, GpuTarget]:
    """{suite name: its paper-scale target} of the registry's suites that have one (`Suite.gpu_target`)."""
    targets = {name: cls.gpu_target() for name, cls in suite_classes().items()}
    return {name: target for name, target in targets.items() if target is not None}


def gpu_target(name: str) -> GpuTarget:
    """The paper-scale target of the registry's suite `name`; a clear error for a suite without one."""
    if ":" in name:
        raise ValueError(f"the recipe covers a whole suite: give its name ({name.partition(':')[0]}); got {name!r}.")
    target = suite_class(name).gpu_target()
    if target is None:
        having = ", ".join(recipe_targets())
        raise ValueError(f"the {name} suite has no paper-scale GPU recipe; suites with one: {having}.")
    return target


@dataclass(frozen=True)
class GpuRecipe:
    target: GpuTarget
    start: str = "vlm"
    steps: int = 100_000
    batch_size: int = 64
    decay_steps: int | None = None  # None: the run's length
    n_action_steps: int = 10
    save_freq: int = 10_000
    val_episodes: int = 10  # per task, on the validation starts, for each saved checkpoint (0: the last only)

    def __post_init__(self) -> None:
        if self.start not in STARTS:
            raise ValueError(f"start must be one of {', '.join(STARTS)}; got {self.start!r}.")
        if self.val_episodes < 0:
            raise ValueError(f"val_episodes must be 0 (the last checkpoints only) or more; got {self.val_episodes}.")
        if not 0 < self.scheduler_decay_steps <= self.steps:
            raise ValueError(f"decay steps must be in 1..{self.steps} (the run's length); got {self.decay_steps}.")

    @property
    def scheduler_decay_steps(self) -> int:
        return self.steps if self.decay_steps is None else self.decay_steps

    @property
    def name(self) -> str:
        """The run's name: outputs/<name>_k<K>, eval/<name>/."""
        return f"{self.target.suite}_{self.start}"

    def policy_fields(self, k: int | str) -> dict[str, object]:
        """The `--policy.*` fields of one arm (K register tokens)."""
        field, value = STARTS[self.start]
        return {
            "type": "retovla",
            "num_register_tokens": k,
            field: value,
            "scheduler_decay_steps": self.scheduler_decay_steps,
            "n_action_steps": self.n_action_steps,
            "push_to_hub": "false",
            "device": "cuda",
        }

    def output_dir(self, k: int | str) -> str:
        return f"outputs/{self.name}_k{k}"

    def train_args(self, k: int | str) -> list[str]:
        """lerobot-train's arguments for one arm."""
        policy = [f"--policy.{name}={value}" for name, value in self.policy_fields(k).items()]
        return [
            "lerobot-train",
            *policy,
            *self.target.dataset,
            f"--steps={self.steps}",
            f"--batch_size={self.batch_size}",
            f"--save_freq={self.save_freq}",
            "--seed=1000",
            f"--output_dir={self.output_dir(k)}",
        ]

    def eval_dir(self, k: int | str) -> str:
        return f"eval/{self.name}/k{k}"

    def _evaluate(self, model: str, selection: str | None, folder: str, split: str = "test") -> list[str]:
        """`retovla evaluate` of the checkpoint folder `model` on one selection (None: the whole suite) at the
        recipe's horizon, into `folder`/<selection>.json."""
        suite, validation = self.target.suite, split == "validation"
        return [
            "retovla",
            "evaluate",
            model,
            "--device=cuda",
            *self.target.evaluate_options,
            f"--suite={suite}:{selection}" if selection else f"--suite={suite}",
            *(["--split=validation"] if validation else []),
            f"--episodes={self.val_episodes if validation else self.target.episodes}",
            f"--n-action-steps={self.n_action_steps}",
            f"--out={folder}/{selection or suite}.json",
        ]

    def eval_args(self, k: int | str, selection: str | None = None) -> list[str]:
        """One arm's last checkpoint on the test starts."""
        return self._evaluate(f"{self.output_dir(k)}/checkpoints/last/pretrained_model", selection, self.eval_dir(k))

    def validation_args(self, k: int | str, selection: str | None = None) -> list[str]:
        """One arm's checkpoint of step `$STEP` on the validation starts (never a test or training start)."""
        model = f"{self.output_dir(k)}/checkpoints/$STEP/pretrained_model"
        return self._evaluate(model, selection, f"{self.eval_dir(k)}/validation/$STEP", "validation")

    def best_args(self, k: int | str, selection: str | None = None) -> list[str]:
        """One arm's best checkpoint on validation (`$BEST`, from `retovla best-checkpoint`) on the test starts."""
        return self._evaluate("$BEST", selection, f"{self.eval_dir(k)}/best")

    def script(self) -> str:
        """The whole comparison as a shell script: prepare the data, train both arms, evaluate each one's last
        checkpoint on the test starts; with `val_episodes`, every saved checkpoint on the validation starts and
        each arm's best there on the test starts; the tables of both."""
        ks = " ".join(map(str, REGISTERS))
        lines = [*self.target.prepare, f"for K in {ks}; do", _shell(self.train_args("$K"), 1), "done"]
        lines += [f"for K in {ks}; do", *self._per_selection(self.eval_args, 1), "done"]
        tables = [("", "")]
        if self.val_episodes:
            steps = f"$(ls {self.output_dir('$K')}/checkpoints | grep -Ex '[0-9]+')"
            lines += [f"for K in {ks}; do", f"  for STEP in {steps}; do"]
            lines += [*self._per_selection(self.validation_args, 2), "  done"]
            lines.append(f"  BEST=$(retovla best-checkpoint {self.eval_dir('$K')}/validation/*/*.json)")
            lines += [*self._per_selection(self.best_args, 1), "done"]
            tables.append(("/best", "/best"))
        for sub, out in tables:
            baseline, candidate = (f"{self.eval_dir(k)}{sub}/*.json" for k in REGISTERS)
            folder = f"eval/{self.name}{out}"
            lines.append(f"retovla tables --baseline {baseline} --candidate {candidate} --out {folder}/tables.md")
        return "\n".join(lines) + "\n"

    def _per_selection(self, args, depth: int) -> list[str]:
        """`args(k, selection)` once per selection of the suite (a loop over `$SUITE`), else once for the suite."""
        if not self.target.selections:
            return [_shell(args("$K"), 3, depth)]
        pad = "  " * depth
        return [
            f"{pad}for SUITE in {' '.join(self.target.selections)}; do",
            _shell(args("$K", "$SUITE"), 3, depth + 1),
            f"{pad}done",
        ]


def _shell(args: list[str], head: int, depth: int = 1) -> str:
    """One command indented `depth` levels: its first `head` words on the first line, then one argument a line."""
    pad = "  " * depth
    return pad + f" \\\n{pad}  ".join([" ".join(args[:head]), *args[head:]])
