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
    """The script's commands in order as argument lists (loop lines dropped, `$K` and `$SUITE` kept)."""
    lines = script.replace(" \\\n", " ").splitlines()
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
        ["retovla", "tables"],
    ]
    generate = build_parser().parse_args(commands[0][1:])
    assert (generate.suite, generate.episodes, generate.image_size, generate.action_noise) == ("sim", 50, 256, 0.1)
    train, evaluate, tables = commands[1], build_parser().parse_args(commands[2][1:]), commands[3]
    assert f"--dataset.root={generate.out}" in train and "--dataset.repo_id=local/retovla_sim" in train
    assert "--dataset.video_backend=torchcodec" not in train  # the sim dataset holds images, not videos
    assert script.count("for K in 0 2; do") == 2 and "--policy.num_register_tokens=$K" in train
    assert (evaluate.suite, evaluate.episodes, evaluate.n_action_steps) == ("sim", 50, 5)
    assert "--policy.n_action_steps=5" in train and evaluate.option is None  # no LIBERO rendering option
    assert evaluate.checkpoint == f"{recipe.output_dir('$K')}/checkpoints/last/pretrained_model"
    assert evaluate.out == "eval/sim_vlm/k$K/sim.json"
    assert tables == shlex.split(
        "retovla tables --baseline eval/sim_vlm/k0/*.json --candidate eval/sim_vlm/k2/*.json "
        "--out eval/sim_vlm/tables.md"
    )
    assert script.endswith("--out eval/sim_vlm/tables.md\n")


def test_the_libero_recipe_evaluates_its_four_suites_on_their_init_states():
    from retovla.suites.libero.env import SUITES

    script = GpuRecipe(LIBERO).script()
    assert f"for K in 0 2; do for SUITE in {' '.join(SUITES)}; do" in script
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
