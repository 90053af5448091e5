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

Each suite's own choices (data, episodes) are in its docs' "GPU recipe" section (`GpuTarget.docs`).
"""

from __future__ import annotations

from dataclasses import dataclass

STARTS = {
    "vlm": ("load_vlm_weights", "true"),
    "smolvla_base": ("pretrained_path", "lerobot/smolvla_base"),
}
REGISTERS = (0, 2)  # the baseline and the paper's two Register Tokens
#: the suite whose recipe a report names when its own suite has none: the paper's benchmark (Sec. IV-A)
PAPER_BENCHMARK = "libero"


@dataclass(frozen=True)
class GpuTarget:
    """Where a suite's paper-scale comparison gets its demonstrations and what it evaluates.

    suite: the registry name, `retovla evaluate --suite`'s and the output names' prefix (outputs/<suite>_...);
    dataset: lerobot-train's `--dataset.*` arguments; selections: evaluated one result file each as
    `<suite>:<selection>` (empty: the whole suite, one file); episodes: per task; prepare: shell commands
    run first (making the demonstrations); evaluate_options: more `retovla evaluate` arguments; docs: where
    the choices are stated."""

    suite: str
    dataset: tuple[str, ...]
    episodes: int
    docs: str
    selections: tuple[str, ...] = ()
    prepare: tuple[str, ...] = ()
    evaluate_options: tuple[str, ...] = ()

    @property
    def specs(self) -> tuple[str, ...]:
        """The `--suite` spellings evaluated."""
        return tuple(f"{self.suite}:{s}" for s in self.selections) or (self.suite,)


def gpu_target(name: str) -> GpuTarget:
    """The paper-scale target of the registry's suite `name`; a clear error for a suite without one."""
    from .suites import SUITES, suite_class

    if ":" in name:
        raise ValueError(f"the recipe covers a whole suite: give its name ({name.partition(':')[0]}); got {name!r}.")
    target = suite_class(name).gpu_target()
    if target is None:
        having = [n for n in SUITES if suite_class(n).gpu_target() is not None]
        raise ValueError(f"the {name} suite has no paper-scale GPU recipe; suites with one: {', '.join(having)}.")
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

    def __post_init__(self) -> None:
        if self.start not in STARTS:
            raise ValueError(f"start must be one of {', '.join(STARTS)}; got {self.start!r}.")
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

    def eval_args(self, k: int | str, selection: str | None = None) -> list[str]:
        """`retovla evaluate` of one arm's last checkpoint on one selection (None: the whole suite), at the
        recipe's horizon."""
        suite = self.target.suite
        return [
            "retovla",
            "evaluate",
            f"{self.output_dir(k)}/checkpoints/last/pretrained_model",
            "--device=cuda",
            *self.target.evaluate_options,
            f"--suite={suite}:{selection}" if selection else f"--suite={suite}",
            f"--episodes={self.target.episodes}",
            f"--n-action-steps={self.n_action_steps}",
            f"--out=eval/{self.name}/k{k}/{selection or suite}.json",
        ]

    def script(self) -> str:
        """The whole comparison as a shell script: prepare the data, train both arms, evaluate both, the tables."""
        ks, folder, selections = " ".join(map(str, REGISTERS)), f"eval/{self.name}", self.target.selections
        lines = [*self.target.prepare, f"for K in {ks}; do", _shell(self.train_args("$K"), 1), "done"]
        if selections:
            lines += [f"for K in {ks}; do for SUITE in {' '.join(selections)}; do"]
            lines += [_shell(self.eval_args("$K", "$SUITE"), 3), "done; done"]
        else:
            lines += [f"for K in {ks}; do", _shell(self.eval_args("$K"), 3), "done"]
        lines.append(
            f"retovla tables --baseline {folder}/k{REGISTERS[0]}/*.json --candidate {folder}/k{REGISTERS[1]}/*.json "
            f"--out {folder}/tables.md"
        )
        return "\n".join(lines) + "\n"


def _shell(args: list[str], head: int) -> str:
    """One indented command: its first `head` words on the first line, then one argument a line."""
    return "  " + " \\\n    ".join([" ".join(args[:head]), *args[head:]])
