"""The paper-scale GPU recipe (`retovla recipe --suite NAME`): its learning-rate schedule spans the run, its
horizon is the evaluation's, its fields are RetoVLA's and LeRobot's, its commands parse, each suite's data and
evaluation are its own, and the docs show what it prints (no training, no simulator)."""

from __future__ import annotations

import dataclasses
import shlex
from pathlib import Path

import pytest
import torch
from lerobot.configs.default import DatasetConfig

from lerobot_policy_retovla.configuration_retovla import RetoVLAConfig
from retovla.cli import build_parser, main
from retovla.recipe import GpuRecipe, gpu_target

ROOT = Path(__file__).resolve().parents[1]
LIBERO, SIM = gpu_target("libero"), gpu_target("sim")


def _learning_rate(decay_steps: int, steps: int):
    """step -> learning rate of LeRobot's SmolVLA scheduler preset for a run of `steps` steps."""
    config = RetoVLAConfig(scheduler_decay_steps=decay_steps)
    optimizer = torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=config.optimizer_lr)
    scheduler = config.get_scheduler_preset().build(optimizer, steps)
    return lambda step: config.optimizer_lr * scheduler.lr_lambdas[0](step)


def _commands(script: str) -> list[list[str]]:
    """The script's commands in order as argument lists (loop lines dropped, `$K`, `$SUITE`, `$STEP` kept; the
    command of `BEST=$(...)` taken out of it)."""
    lines = [line.strip() for line in script.replace(" \\\n", " ").splitlines()]
    lines = [line.removeprefix("BEST=$(").removesuffix(")") for line in lines]
    return [shlex.split(line) for line in lines if not line.startswith(("for ", "done"))]


def test_the_schedule_decays_over_the_whole_run():
    recipe, floor = GpuRecipe(LIBERO), RetoVLAConfig().scheduler_decay_lr
    args = recipe.train_args(2)
    assert f"--steps={recipe.steps}" in args and f"--policy.scheduler_decay_steps={recipe.steps}" in args
    lr = _learning_rate(recipe.scheduler_decay_steps, recipe.steps)
    assert lr(recipe.steps) == pytest.approx(floor) and lr(int(0.95 * recipe.steps)) > 1.2 * floor
    # SmolVLA's default decay would reach the floor at 30% of the run and stay there
    default = _learning_rate(RetoVLAConfig().scheduler_decay_steps, recipe.steps)
    assert default(int(0.3 * recipe.steps)) == pytest.approx(floor) == default(int(0.7 * recipe.steps))
    assert "--policy.scheduler_decay_steps=20000" in GpuRecipe(SIM, steps=20_000).train_args(0)
    assert "--policy.scheduler_decay_steps=30000" in GpuRecipe(LIBERO, decay_steps=30_000).train_args(0)  # stated
    with pytest.raises(ValueError, match="decay steps"):
        GpuRecipe(LIBERO, decay_steps=200_000)
    with pytest.raises(ValueError, match="start must be one of"):
        GpuRecipe(LIBERO, start="scratch")


def test_the_two_starts_share_the_horizon_and_use_retovlas_and_lerobots_fields():
    fields = {f.name for f in dataclasses.fields(RetoVLAConfig)}
    dataset_fields = {f.name for f in dataclasses.fields(DatasetConfig)}
    for target in (LIBERO, SIM):
        for start, line in (("vlm", "--policy.load_vlm_weights=true"), ("smolvla_base", "--policy.pretrained_path=")):
            recipe = GpuRecipe(target, start)
            assert set(recipe.policy_fields(2)) - {"type"} <= fields  # no typo LeRobot's parser would reject
            assert any(a.startswith(line) for a in recipe.train_args(2))
            n = f"={recipe.n_action_steps}"
            assert f"--policy.n_action_steps{n}" in recipe.train_args(2)
            assert f"--n-action-steps{n}" in recipe.eval_args(2)
        dataset = [a.removeprefix("--dataset.").partition("=")[0] for a in target.dataset]
        assert dataset and set(dataset) <= dataset_fields
    assert "--policy.pretrained_path" not in " ".join(GpuRecipe(LIBERO, "vlm").train_args(0))


def test_every_printed_retovla_command_parses_with_its_own_parser():
    for target in (LIBERO, SIM):
        for args in _commands(GpuRecipe(target, "smolvla_base").script()):
            if args[0] == "retovla":
                build_parser().parse_args(args[1:])  # exits on an unknown flag


def test_the_sim_recipe_makes_its_data_first_trains_on_it_and_evaluates_the_suite():
    recipe = GpuRecipe(SIM, n_action_steps=5)
    script = recipe.script()
    commands = _commands(script)
    assert [c[:2] for c in commands] == [
        ["retovla", "generate"],
        ["lerobot-train", "--policy.type=retovla"],
        ["retovla", "evaluate"],
        ["retovla", "evaluate"],  # each saved checkpoint on validation
        ["retovla", "best-checkpoint"],
        ["retovla", "evaluate"],  # the best on test
        ["retovla", "tables"],
        ["retovla", "tables"],
    ]
    generate = build_parser().parse_args(commands[0][1:])
    assert (generate.suite, generate.episodes, generate.image_size, generate.action_noise) == ("sim", 50, 256, 0.1)
    train, evaluate, tables = commands[1], build_parser().parse_args(commands[2][1:]), commands[6]
    assert f"--dataset.root={generate.out}" in train and "--dataset.repo_id=local/retovla_sim" in train
    assert "--dataset.video_backend=torchcodec" not in train  # the sim dataset holds images, not videos
    assert script.count("for K in 0 2; do") == 3 and "--policy.num_register_tokens=$K" in train
    assert (evaluate.suite, evaluate.episodes, evaluate.n_action_steps) == ("sim", 50, 5)
    assert "--policy.n_action_steps=5" in train and evaluate.option is None  # no LIBERO rendering option
    assert evaluate.checkpoint == f"{recipe.output_dir('$K')}/checkpoints/last/pretrained_model"
    assert evaluate.out == "eval/sim_vlm/k$K/sim.json"
    assert tables == shlex.split(
        "retovla tables --baseline eval/sim_vlm/k0/*.json --candidate eval/sim_vlm/k2/*.json "
        "--out eval/sim_vlm/tables.md"
    )
    validation, best = (build_parser().parse_args(commands[i][1:]) for i in (3, 5))
    assert validation.checkpoint == f"{recipe.output_dir('$K')}/checkpoints/$STEP/pretrained_model"
    assert (validation.split, validation.episodes, validation.n_action_steps) == ("validation", 10, 5)
    assert validation.out == "eval/sim_vlm/k$K/validation/$STEP/sim.json"
    assert commands[4] == ["retovla", "best-checkpoint", "eval/sim_vlm/k$K/validation/*/*.json"]
    assert (best.checkpoint, best.split, best.episodes, best.out) == (
        "$BEST",
        "test",
        50,
        "eval/sim_vlm/k$K/best/sim.json",
    )
    assert commands[7] == shlex.split(
        "retovla tables --baseline eval/sim_vlm/k0/best/*.json --candidate eval/sim_vlm/k2/best/*.json "
        "--out eval/sim_vlm/best/tables.md"
    )
    last_only = _commands(GpuRecipe(SIM, val_episodes=0).script())
    assert [c[:2] for c in last_only] == [c[:2] for c in commands[:3]] + [["retovla", "tables"]]
    with pytest.raises(ValueError, match="val_episodes must be 0"):
        GpuRecipe(SIM, val_episodes=-1)


def _result(checkpoint: str, successes: list[bool], split: str = "validation", task: str = "t") -> dict:
    episodes = [{"task": task, "start": i, "success": ok} for i, ok in enumerate(successes)]
    return {"checkpoint": checkpoint, "split": split, "episodes": episodes}


def test_the_best_checkpoint_pools_a_trainings_validation_files_and_refuses_test_ones(tmp_path, capsys):
    from retovla.checkpoint_evaluation import save_results
    from retovla.checkpoints import best_checkpoint

    def model(step: str, run: str = "k2") -> str:
        return f"outputs/{run}/checkpoints/{step}/pretrained_model"

    # two suites per checkpoint: step 20000 is best pooled (5 of 8) though 30000 wins the first suite
    files = {
        "010000": ([True, False, False, False], [False, False, True, False]),
        "020000": ([True, True, False, False], [True, True, True, False]),
        "030000": ([True, True, True, False], [False, False, False, False]),
    }
    paths = []
    for step, per_suite in files.items():
        for i, successes in enumerate(per_suite):
            result = _result(model(step), successes, task=f"suite{i}")
            paths.append(save_results(result, tmp_path / step / f"suite{i}.json"))
    main(["best-checkpoint", *map(str, paths)])
    assert capsys.readouterr().out.strip() == model("020000")
    tie = [_result(model("010000"), [True, False]), _result(model("040000"), [False, True])]
    assert best_checkpoint(tie) == model("040000")  # ties: the later step
    with pytest.raises(ValueError, match=r"on the test split: .* never on test starts"):
        best_checkpoint([*tie, _result(model("050000"), [True, True], split="test")])
    with pytest.raises(ValueError, match="never on test starts"):
        best_checkpoint([{k: v for k, v in tie[0].items() if k != "split"}])  # a file that predates the split
    with pytest.raises(ValueError, match="checkpoints of 2 trainings"):
        best_checkpoint([tie[0], _result(model("020000", run="k0"), [True])])
    with pytest.raises(ValueError, match="not a checkpoint lerobot-train saved by step"):
        best_checkpoint([_result(model("last"), [True])])


def test_the_printed_script_runs_validation_on_the_saved_steps_and_tests_the_best(tmp_path):
    """The script itself under bash, with `lerobot-train` and `retovla` as shell functions that log their
    arguments (best-checkpoint answers the 20k folder): every numbered checkpoint of each arm on validation
    (not `last`), then the best on test."""
    import subprocess

    recipe = GpuRecipe(SIM)
    for k in (0, 2):
        for step in ("010000", "020000", "last"):
            (tmp_path / recipe.output_dir(k) / "checkpoints" / step).mkdir(parents=True)
    fakes = (
        'lerobot-train() { echo "train $*" >> log; }\n'
        'retovla() { echo "$*" >> log; if [ "$1" = best-checkpoint ]; then echo "${2%%/validation/*}/20k"; fi; }\n'
    )
    script = fakes + recipe.script().replace("retovla generate", "true", 1)
    done = subprocess.run(["bash", "-euc", script], cwd=tmp_path, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    log = (tmp_path / "log").read_text().splitlines()
    for k in (0, 2):
        evaluated = [line.split()[1] for line in log if line.startswith("evaluate") and f"/k{k}/" in line]
        assert evaluated == [
            f"outputs/sim_vlm_k{k}/checkpoints/last/pretrained_model",
            f"outputs/sim_vlm_k{k}/checkpoints/010000/pretrained_model",
            f"outputs/sim_vlm_k{k}/checkpoints/020000/pretrained_model",
            f"eval/sim_vlm/k{k}/20k",
        ]
    assert sum(line.startswith("tables") for line in log) == 2


def test_the_libero_recipe_evaluates_its_four_suites_on_their_init_states():
    from retovla.suites.libero.env import SUITES

    script = GpuRecipe(LIBERO).script()
    assert f"for K in 0 2; do\n  for SUITE in {' '.join(SUITES)}; do" in script
    steps = "$(ls outputs/libero_vlm_k$K/checkpoints | grep -Ex '[0-9]+')"
    assert f"  for STEP in {steps}; do\n    for SUITE in " in script
    evaluate = build_parser().parse_args(_commands(script)[1][1:])
    assert (evaluate.suite, evaluate.episodes, evaluate.option) == ("libero:$SUITE", 50, ["fast_render=false"])
    assert LIBERO.specs == tuple(f"libero:{s}" for s in SUITES) and SIM.specs == ("sim",)
    assert _commands(script)[0][0] == "lerobot-train"  # nothing to prepare: the hub's dataset


def test_the_cli_prints_the_recipe_of_the_suite_it_names(capsys):
    main(["recipe", "--suite", "libero", "--start", "smolvla_base", "--steps", "2000"])
    assert capsys.readouterr().out == GpuRecipe(LIBERO, "smolvla_base", steps=2000).script()
    main(["recipe", "--suite", "sim", "--batch-size", "32", "--n-action-steps", "5"])
    assert capsys.readouterr().out == GpuRecipe(SIM, batch_size=32, n_action_steps=5).script()


@pytest.mark.parametrize(
    "suite, message",
    [
        ("metaworld", "the metaworld suite has no paper-scale GPU recipe; suites with one: libero, sim."),
        ("libero:libero_10", "the recipe covers a whole suite: give its name (libero)"),
        ("nope", "Unknown suite 'nope'"),
    ],
)
def test_a_suite_without_a_recipe_is_refused_naming_those_with_one(capsys, suite, message):
    with pytest.raises(SystemExit) as exit_:
        main(["recipe", "--suite", suite])
    assert exit_.value.code == 1 and message in capsys.readouterr().err


def test_the_libero_command_no_longer_prints_a_recipe(capsys):
    with pytest.raises(SystemExit):
        main(["libero", "recipe"])
    assert "invalid choice: 'recipe'" in capsys.readouterr().err


def test_the_docs_show_what_the_recipe_prints():
    assert GpuRecipe(LIBERO).script() in (ROOT / "README.md").read_text()
    assert GpuRecipe(LIBERO, "smolvla_base").script() in (ROOT / "docs" / "libero.md").read_text()
    assert GpuRecipe(SIM).script() in (ROOT / "docs" / "sim.md").read_text()


def test_the_reports_paper_scale_section_is_its_suites():
    from retovla.experiment import preset
    from retovla.report import _paper_scale_lines
    from retovla.suites import get_suite

    settings = preset("minimal")
    sim, toy = (_paper_scale_lines(settings, get_suite(spec))[0] for spec in ("sim", "toy"))
    assert "`retovla recipe --suite sim`" in sim and "docs/sim.md" in sim and "--suite libero`" not in sim
    assert "Unity's MuJoCo engine" in sim and "LIBERO Spatial, Object, Goal and 10" not in sim
    assert "Table III is a multiple of 2%" in sim and "init states" not in sim  # its own evaluation row
    # a suite without a recipe: the paper's benchmark's data and recipe
    assert "`retovla recipe --suite libero`" in toy and "LIBERO Spatial, Object, Goal and 10" in toy
    assert "`libero:libero_10`" in toy and "docs/libero.md" in toy
    assert "LIBERO has 50 fixed init states per task" in toy
