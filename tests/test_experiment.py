"""The main job at a minimal budget: every phase, the report's contents, caching and resume; and its statistics."""

import json
import os
from dataclasses import replace
from pathlib import Path

import pytest

from retovla.experiment import preset, run_experiment, train
from retovla.report import compare_arms, training_curves
from retovla.stats import mcnemar_exact


def test_mcnemar_exact():
    first = [True] * 10 + [False] * 10
    second = [True] * 10 + [True] * 8 + [False] * 2  # 8 discordant pairs, all for the second policy
    result = mcnemar_exact(first, second)
    assert (result["only_first"], result["only_second"]) == (0, 8)
    assert result["pvalue"] == pytest.approx(2 / 2**8)  # exact two-sided binomial
    assert mcnemar_exact(first, first)["pvalue"] == 1.0
    with pytest.raises(ValueError, match="equal lengths"):
        mcnemar_exact([True], [True, False])


def test_compare_pairs_by_seed_and_pools_over_training_seeds():
    def run(seed, k, wins):
        episodes = [{"task": "t", "start": 100 + i, "success": w} for i, w in enumerate(wins)]
        return {"seed": seed, "k": k, "eval": {"episodes": episodes}}

    runs = [run(0, 0, [1, 0, 0, 0]), run(0, 2, [1, 1, 1, 0]), run(1, 0, [0, 0, 0, 0]), run(1, 2, [0, 1, 0, 0])]
    cmp = compare_arms(runs, ["t"], 0, 2)
    row = cmp["rows"]["t"]
    assert (row["n"], row["base"], row["new"]) == (8, 1, 4)
    assert (row["mcnemar"]["only_first"], row["mcnemar"]["only_second"]) == (0, 3)
    assert cmp["per_seed"] == {0: {0: 0.25, 2: 0.75}, 1: {0: 0.0, 2: 0.25}}


@pytest.fixture(scope="module")
def minimal_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("main")
    settings = preset("minimal")
    report = run_experiment(settings, out, command="retovla run --preset minimal")
    return settings, out, report


def test_main_job_report_contents(minimal_run):
    settings, out, report = minimal_run
    text = report.read_text()
    for needed in (
        "| Task | SmolVLA (SR) [95% CI] | RetoVLA (K=2) (SR) [95% CI] | Change (Δ) | McNemar p |",
        "| button-press-topdown-v3 |",
        "**MSR** (mean ± SE over tasks, as the paper's Tables III-IV",
        "exact McNemar test",
        "Power: ",
        "What trains: the whole model",
        "## Distance to the paper's scale",
        "`retovla recipe --suite libero`",  # a Meta-World run: the paper benchmark's recipe
        "sigmoid(g) at the saved checkpoints",
        "retovla run --preset minimal",
        "## Checkpoints: last and best on validation",
        "### Best on validation: SmolVLA vs RetoVLA (K=2), test starts",
    ):
        assert needed in text, needed
    folder = report.parent
    for png in ("loss.png", "gate.png", "success_k2.png", "validation.png"):
        assert (folder / png).stat().st_size > 5000, png
    assert json.loads((folder / "config.json").read_text())["steps"] == settings.steps
    commands = (folder / "commands.txt").read_text()
    assert commands.count("retovla.frame_cache") == 2 and "--policy.num_register_tokens=2" in commands
    assert commands.count("OMP_NUM_THREADS=1 python") == 2  # pinned threads: the runs do not depend on the cores
    for k in (0, 2):
        record = json.loads((out / "train" / "seed0" / f"k{k}" / "done.json").read_text())
        assert record["env"] == {"OMP_NUM_THREADS": "1"} and record["concurrent"] == len(os.sched_getaffinity(0))
    for k in (0, 2):
        results = json.loads((out / "eval" / "seed0" / f"k{k}.json").read_text())
        assert [e["start"] for e in results["episodes"]] == [1_000_000, 1_000_001]
        assert results["suite"] == "metaworld:button-press-topdown-v3"


def test_every_checkpoint_is_validated_on_its_own_seeds(minimal_run):
    """Issue 16 part 4: each saved checkpoint on the validation seeds (never the test seeds), the best kept."""
    from retovla.checkpoints import best_step

    _, out, _ = minimal_run
    for k in (0, 2):
        files = sorted((out / "eval" / "seed0").glob(f"k{k}_validation_step*.json"))
        assert [f.name for f in files] == [f"k{k}_validation_step{n}.json" for n in (1, 2, 3, 4)]
        validation = {int(f.stem.rpartition("step")[2]): json.loads(f.read_text()) for f in files}
        assert all([e["start"] for e in v["episodes"]] == [500_000] for v in validation.values())
        assert {v["spec"]["split"] for v in validation.values()} == {"validation"}
        best = best_step(validation)
        assert (best == 4) != (out / "eval" / "seed0" / f"k{k}_best.json").is_file()


def test_best_step_prefers_success_then_the_later_step():
    from retovla.checkpoints import best_step

    def result(*wins):
        return {"episodes": [{"success": w} for w in wins]}

    assert best_step({1: result(0, 1), 2: result(1, 1), 3: result(1, 0)}) == 2
    assert best_step({1: result(1, 0), 2: result(0, 0), 3: result(0, 1)}) == 3
    with pytest.raises(ValueError, match="no checkpoint"):
        best_step({})


def test_gate_curve_is_logged(minimal_run):
    _, out, _ = minimal_run
    record = json.loads((out / "train" / "seed0" / "k2" / "done.json").read_text())
    curves = training_curves(record)
    assert sorted(curves["loss"]) and sorted(curves["register_gate"]) == sorted(curves["loss"])
    assert all(0 < g < 1 for g in curves["register_gate"].values())
    base = training_curves(json.loads((out / "train" / "seed0" / "k0" / "done.json").read_text()))
    assert "register_gate" not in base


def test_rerun_reuses_every_finished_phase(minimal_run, monkeypatch):
    """Also when the folder is named relative to the current one (a finished training was once wiped that way)."""
    settings, out, _ = minimal_run
    before = {p: p.stat().st_mtime_ns for p in (out / "train").rglob("model.safetensors")}
    evals = {p: p.stat().st_mtime_ns for p in (out / "eval").rglob("*.json")}
    run_experiment(settings, out)
    monkeypatch.chdir(out.parent)
    run_experiment(settings, Path(out.name))
    assert before and {p: p.stat().st_mtime_ns for p in (out / "train").rglob("model.safetensors")} == before
    assert {p: p.stat().st_mtime_ns for p in (out / "eval").rglob("*.json")} == evals


def test_recorded_commands_compare_folders_as_absolute_paths(tmp_path, monkeypatch):
    from retovla.experiment import same_command, same_spec

    monkeypatch.chdir(tmp_path)
    recorded = ["-m", "x", f"--dataset.root={tmp_path}/runs/d", f"--output_dir={tmp_path}/runs/t", "--steps=3"]
    relative = ["-m", "x", "--dataset.root=runs/d", "--output_dir=runs/./t", "--steps=3"]
    assert same_command(recorded, relative)
    assert not same_command(recorded, [*relative[:-1], "--steps=4"])  # a setting that changed is a new run
    assert not same_command(recorded, ["-m", "x", "--dataset.root=runs/e", *relative[3:]])
    spec = {"checkpoint": f"{tmp_path}/runs/t/last", "trained": recorded, "episodes": 2}
    assert same_spec(spec, {"checkpoint": "runs/t/last", "trained": relative, "episodes": 2})
    assert not same_spec(spec, {"checkpoint": "runs/t/last", "trained": relative, "episodes": 3})


def test_interrupted_training_resumes_from_its_last_checkpoint(minimal_run, tiny_vlm):
    """A run without its done marker (as after a kill) continues with lerobot-train --resume from the checkpoint."""
    settings, out, _ = minimal_run
    from retovla.experiment import build_data

    suite = settings.make_suite()
    data = build_data(settings, suite, out)
    run = out / "train" / "seed0" / "k2"
    first = json.loads((run / "done.json").read_text())
    (run / "done.json").unlink()  # what a kill after the last checkpoint leaves behind
    record = train(settings, suite, data, tiny_vlm, 0, 2, out)
    assert record["command"] == first["command"]
    assert any("resume" in log for log in record["logs"])
    resumed = Path(next(log for log in record["logs"] if "resume" in log))
    assert "resume=True" in resumed.read_text().replace("'resume': True", "resume=True")


def test_finished_results_outlive_their_checkpoints(minimal_run):
    """With the checkpoints gone (deleted to save disk, or a run's records carried to another machine) a rerun
    reuses every evaluation and writes the same comparisons and gate values; an evaluation not made yet names
    the missing checkpoint and the fix, and nothing saved is lost."""
    from dataclasses import replace

    settings, out, report = minimal_run
    done = out / "train" / "seed0" / "k2" / "done.json"
    record = json.loads(done.read_text())
    assert set(record["saved"]) == set(record["gates"]) == {"1", "2", "3", "4"}  # every saved checkpoint
    done.write_text(json.dumps({k: v for k, v in record.items() if k not in ("saved", "gates")}))
    run_experiment(settings, out)  # a record of before gets its checkpoints' steps and gates while they exist
    assert json.loads(done.read_text())["gates"] == record["gates"]
    summary, text = json.loads((report.parent / "summary.json").read_text()), report.read_text()
    gate_lines = [line for line in text.splitlines() if line.startswith("- RetoVLA (K=2), seed 0: step 1: ")]
    evals = {p: p.read_bytes() for p in (out / "eval").rglob("*.json")}
    hidden = [
        folder.rename(folder.with_name("hidden")) for folder in (out / "train").glob("seed0/*/lerobot/checkpoints")
    ]
    try:
        run_experiment(settings, out)
        again = json.loads((report.parent / "summary.json").read_text())
        assert again["comparisons"] == summary["comparisons"]
        assert again["comparisons_best_on_validation"] == summary["comparisons_best_on_validation"]
        assert len(gate_lines) == 1 and gate_lines[0] in report.read_text()
        with pytest.raises(FileNotFoundError, match=r"is gone and .* Restore the checkpoint, or pass --fresh"):
            run_experiment(replace(settings, eval_episodes=settings.eval_episodes + 1), out)
        assert {p: p.read_bytes() for p in (out / "eval").rglob("*.json")} == evals
    finally:
        for folder in hidden:
            folder.rename(folder.with_name("checkpoints"))


def test_records_carry_a_run_to_a_new_checkout_without_checkpoints(minimal_run, tmp_path, monkeypatch):
    """`retovla records`, then the run's train/, eval/ and data/ gone (a new checkout) and the records copied
    back: the main job regenerates the same data (checked), trains and evaluates nothing and gives the same
    comparisons and loss curves; data that differ from the records' are named."""
    import shutil

    from retovla import checkpoint_evaluation, experiment
    from retovla.cli import main

    settings, out, report = minimal_run
    run_experiment(settings, out)
    summary = json.loads((report.parent / "summary.json").read_text())
    done = out / "train" / "seed0" / "k2" / "done.json"
    curves = training_curves(json.loads(done.read_text()))
    records = tmp_path / "records"
    running = out / "train" / "seed9" / "k0"  # a training still running: no done.json, redone when continued
    running.mkdir(parents=True)
    (running / "command.json").write_text("{}")
    (running / "train.log").write_text("INFO step:100 loss:1.0\n")
    try:
        main(["records", str(out), str(records)])
    finally:
        shutil.rmtree(running.parent)
    assert not list(records.rglob("*.safetensors")) and len(list(records.glob("eval/seed0/*.json"))) >= 2
    assert not (records / "train" / "seed9").exists()
    assert (records / "train" / "seed0" / "k2" / "command.json").is_file()
    (listing,) = records.glob("data/*.sha256")
    hidden = tmp_path / "hidden"
    hidden.mkdir()
    for name in ("train", "eval", "data"):
        (out / name).rename(hidden / name)
    monkeypatch.setattr(experiment, "run_lerobot_train", lambda *a, **k: pytest.fail("trained again"))
    monkeypatch.setattr(checkpoint_evaluation, "evaluate_checkpoint", lambda *a, **k: pytest.fail("evaluated again"))
    try:
        shutil.copytree(records, out, dirs_exist_ok=True)
        run_experiment(settings, out)
        again = json.loads((report.parent / "summary.json").read_text())
        assert again["comparisons"] == summary["comparisons"]
        assert again["comparisons_best_on_validation"] == summary["comparisons_best_on_validation"]
        assert training_curves(json.loads(done.read_text())) == curves  # from the kept log lines
        data = out / "data" / listing.name.removesuffix(".sha256")
        lines = listing.read_text().splitlines()
        (out / "data" / listing.name).write_text("\n".join(["0" * 64 + lines[0][64:], *lines[1:]]) + "\n")
        shutil.rmtree(data)
        for _ in range(2):  # regenerated, then reused: refused both times
            with pytest.raises(ValueError, match=f"differ from those .*: {lines[0][66:]}. .* pass --fresh"):
                run_experiment(settings, out)
    finally:
        for name in ("train", "eval", "data"):
            shutil.rmtree(out / name, ignore_errors=True)
            (hidden / name).rename(out / name)


def test_register_count_ablation_table(tmp_path):
    """Several K: one comparison per K against K=0, and the appendix's ablation table and plot."""
    settings = preset("minimal", registers=(0, 2, 4), eval_episodes=1, val_episodes=0)
    report = run_experiment(settings, tmp_path)
    text = report.read_text()
    assert "## Register-count ablation" in text and "| SmolVLA (baseline) | 0 |" in text
    assert "| RetoVLA | 2 |" in text and "| RetoVLA | 4 |" in text
    assert (report.parent / "ablation.png").stat().st_size > 5000
    assert "SmolVLA vs RetoVLA (K=4)" in text


def test_cli_registers_flag_needs_the_baseline(capsys):
    from retovla.cli import main

    with pytest.raises(SystemExit):
        main(["run", "--preset", "minimal", "--registers", "2,4"])
    assert "--registers must list K=0" in capsys.readouterr().err


def test_analysis_of_the_main_jobs_checkpoints(minimal_run, tmp_path):
    """`retovla analyze` on the main job's two checkpoints: every analysis, plot and the report."""
    from retovla.cli import main
    from retovla.experiment import build_data

    settings, out, _ = minimal_run
    ckpt = out / "train" / "seed0" / "k{}" / "lerobot" / "checkpoints" / "last" / "pretrained_model"
    data = build_data(settings, settings.make_suite(), out)
    folder = tmp_path / "analysis"
    main(
        [
            "analyze",
            str(ckpt).format(2),
            "--dataset",
            str(data),
            "--baseline",
            str(ckpt).format(0),
            "--frames",
            "6",
            "--rollouts",
            "1",
            "--suite",
            "metaworld:button-press-topdown-v3",
            "--episode-length",
            "10",
            "--out",
            str(folder),
        ]
    )
    result = json.loads((folder / "analysis.json").read_text())
    pngs = ("masses.png", "gate_sweep.png", "outcome.png", "maps.png", "delta_m_img.png", "noise_success.png")
    for png in (*pngs, "gate_trace.png", "gate_vs_distance.png"):
        assert (folder / png).stat().st_size > 5000, png
    text = (folder / "report.md").read_text()
    for needed in ("## Attention mass", "A closed gate is not the baseline", "-> noise", "ΔM_img", "maps.png"):
        assert needed in text, needed
    assert result["frames"] == 6 and len(result["per_frame"]["M_img"]) == 6
    assert result["baseline"]["masses"]["M_reg"] == 0.0 and result["masses"]["M_reg"] > 0
    assert result["comparison"]["delta_M_img"] == pytest.approx(
        result["baseline"]["masses"]["M_img"] - result["masses"]["M_img"]
    )
    assert result["noise_rollouts"]["episodes"] == 1 and len(result["rollouts"]["paired_delta_M_img"]) == 1
    trace = result["rollouts"]["gate_trace"]  # 10 steps: the chunks, each with Meta-World's distance
    assert trace["distance_available"] and len(trace["episodes"][0]["chunks"]) >= 1
    assert "The scalar gate is constant per checkpoint" in text
    # the clean rollouts are the main job's held-out episodes: same seeds, same outcomes
    evaluated = json.loads((out / "eval" / "seed0" / "k2.json").read_text())["episodes"][:1]
    assert [(e["start"], e["success"]) for e in result["rollouts"]["episodes"]] == [
        (e["start"], e["success"]) for e in evaluated
    ]


def test_training_runs_share_the_cores_only_on_cpu():
    cores = len(os.sched_getaffinity(0))
    s = preset("minimal")
    assert s.concurrent_training() == cores and s.train_env() == {"OMP_NUM_THREADS": "1"}
    assert preset("minimal", train_threads=2).concurrent_training() == max(1, cores // 2)
    unpinned = preset("minimal", train_threads=0)  # torch's default threads: one run at a time
    assert unpinned.concurrent_training() == 1 and unpinned.train_env() == {}
    assert preset("minimal", device="cuda").concurrent_training() == 1
    assert preset("minimal", device="cuda").train_env() == {}


def test_shifts_evaluate_the_same_checkpoints_on_the_same_starts_off_distribution(minimal_run):
    """And an evaluation batch size other than 1 is an evaluation of its own (its spec names it)."""
    settings, out, _ = minimal_run
    trained = {p: p.stat().st_mtime_ns for p in (out / "train").rglob("model.safetensors")}
    report = run_experiment(replace(settings, shifts=("camera",), eval_batch_size=2), out)
    assert {p: p.stat().st_mtime_ns for p in (out / "train").rglob("model.safetensors")} == trained
    for arm in ("k0", "k2"):
        shifted = json.loads((out / "eval" / "seed0" / f"{arm}_camera.json").read_text())
        plain = json.loads((out / "eval" / "seed0" / f"{arm}.json").read_text())
        assert shifted["spec"]["shift"] == "camera" and shifted["protocol"]["shift"] == "camera"
        assert "shift" not in plain["spec"] and plain["protocol"]["shift"] is None
        assert shifted["spec"]["batch_size"] == plain["spec"]["batch_size"] == 2
        assert [(e["task"], e["start"]) for e in shifted["episodes"]] == [
            (e["task"], e["start"]) for e in plain["episodes"]
        ]
    text = report.read_text()
    assert "## Away from the training distribution: the `camera` shift" in text
    assert "### `camera`: SmolVLA vs RetoVLA (K=2), last checkpoints" in text
    assert "episodes run 2 envs at a time" in text
    summary = json.loads((out / "report" / "summary.json").read_text())
    assert summary["comparisons_shifted"]["camera"]["last"]["2"]["rows"]["overall"]["n"] == 2
    run_experiment(settings, out)  # the module's evaluations and report as the other tests read them
    assert "batch_size" not in json.loads((out / "eval" / "seed0" / "k0.json").read_text())["spec"]


def test_plan_pairs_takes_per_task_the_first_discordant_and_concordant_starts():
    """Issue 37: up to `limit` pairs of each kind per task, over the training seeds in order, paired on (task,
    start) with SmolVLA's episode of the same seed."""
    from retovla.arms import Arm
    from retovla.pairs import plan_pairs

    def run(seed, k, t, u=()):  # the outcomes of task t's starts 100, 101, ... and of task u's
        episodes = [{"task": "t", "start": 100 + i, "success": bool(w)} for i, w in enumerate(t)]
        episodes += [{"task": "u", "start": 100 + i, "success": bool(w)} for i, w in enumerate(u)]
        return {"seed": seed, "k": k, "eval": {"episodes": episodes}}

    runs = [
        run(0, 0, [1, 0, 1, 0], [1]),
        run(0, 2, [1, 1, 0, 0], [1]),
        run(1, 0, [0, 0, 0, 0]),
        run(1, 2, [1, 0, 0, 0]),
    ]
    chosen = plan_pairs(runs, Arm(2), 1)
    got = [(p["seed"], p["task"], p["start"], p["kind"], p["outcomes"]) for p in chosen]
    assert got == [
        (0, "t", 100, "concordant", [True, True]),
        (0, "t", 101, "discordant", [False, True]),
        (0, "u", 100, "concordant", [True, True]),
    ]

    def picked(limit, kind):
        return [
            (p["seed"], p["start"]) for p in plan_pairs(runs, Arm(2), limit) if (p["task"], p["kind"]) == ("t", kind)
        ]

    assert picked(2, "discordant") == [(0, 101), (0, 102)]
    assert picked(3, "discordant") == [(0, 101), (0, 102), (1, 100)]  # the next seed's where the first has too few
    assert picked(2, "concordant") == [(0, 100), (0, 103)]
    assert {p["arm"] for p in chosen} == {"k2"}


def test_main_job_records_the_paired_episodes_on_video(minimal_run):
    """Issue 37: the minimal run's test pairs re-run on video give the recorded episodes; report.md lists them
    with links that resolve, and report.html is report.md rendered (the same tables) with the two videos side by
    side."""
    import re

    from retovla.page import PAIRS_TITLE, render_markdown
    from retovla.pairs import video_frames

    settings, out, report = minimal_run
    folder = report.parent
    videos = json.loads((folder / "summary.json").read_text())["video_pairs"]
    episodes = {k: json.loads((out / "eval" / "seed0" / f"{k}.json").read_text())["episodes"] for k in ("k0", "k2")}
    # the minimal run has 2 test starts on its one task: each is a pair, discordant or concordant
    assert sorted(p["start"] for p in videos["pairs"]) == [e["start"] for e in episodes["k0"]]
    for pair in videos["pairs"]:
        recorded = [next(e for e in episodes[k] if e["start"] == pair["start"])["success"] for k in ("k0", "k2")]
        assert pair["outcomes"] == recorded and pair["kind"] == (
            "discordant" if len(set(recorded)) == 2 else "concordant"
        )
        for side, arm in zip(pair["sides"], ("k0", "k2"), strict=True):
            assert side["arm"] == arm and side["identical"] and side["success"] == side["recorded"]
            assert side["video"].startswith(f"videos/seed0/{arm}/")
            assert 0 < side["steps"] == video_frames(folder / side["video"]) <= settings.eval_episode_length
        assert pair["sides"][0]["gate"] is None and 0 < pair["sides"][1]["gate"] < 1
    assert (out / "eval" / "seed0" / "k2_videos.json").is_file()
    text = report.read_text()
    assert PAIRS_TITLE in text and "| Task | Training seed | Start | Pair | SmolVLA | RetoVLA (K=2) |" in text
    for link in re.findall(r"\(\[video\]\((.+?)\)\)", text):
        assert (folder / link).is_file(), link
    assert len(re.findall(r"\[video\]", text)) == 2 * len(videos["pairs"])
    page = (folder / "report.html").read_text()
    tables = re.findall(r"<table>.*?</table>", render_markdown(text), re.DOTALL)
    pairs_table = [t for t in tables if "<th>Training seed</th>" in t]
    assert len(pairs_table) == 1 and len(tables) > 3
    for table in tables:  # every table of report.md, as markdown renders it; the pairs as videos instead
        assert (table in page) != (table in pairs_table), table[:200]
    sources = re.findall(r'<video src="([^"]+)"', page)
    assert sorted(sources) == sorted(side["video"] for pair in videos["pairs"] for side in pair["sides"])
    assert "http" not in "".join(re.findall(r'(?:src|href)="([^"]+)"', page))


CHROMIUM = Path("/usr/bin/chromium")  # Debian's package (setup.sh installs it as root)
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]
#: the page's images, videos (duration from their metadata, or an error) and references
PAGE_STATE = """() => ({
  images: [...document.images].map(i => ({src: i.getAttribute("src"), width: i.naturalWidth, done: i.complete})),
  videos: [...document.querySelectorAll("video")].map(v => ({
    src: v.getAttribute("src"), duration: v.duration, error: v.error && v.error.code, ready: v.readyState})),
  links: [...document.querySelectorAll("[src], [href]")].map(e => e.src || e.href),
})"""
PAIRS_BOTTOM = """() => 16 + Math.max(...[...document.querySelectorAll(".pairs")].map(
  e => e.getBoundingClientRect().bottom + window.scrollY))"""
#: every <img> decoded, every <video> with its first frame (or an error)
LOADED = """() => [...document.images].every(i => i.complete)
  && [...document.querySelectorAll("video")].every(v => v.readyState >= 2 || v.error)"""


@pytest.mark.skipif(not CHROMIUM.is_file(), reason=f"no {CHROMIUM}: Debian's chromium (setup.sh installs it as root)")
def test_report_page_opens_in_a_browser_with_every_image_and_video(minimal_run, tmp_path):
    """Issue 37: report.html of the minimal run in headless Chromium: every plot decodes, every paired episode's
    video plays (duration > 0), every reference is a file beside the page, no network; a screenshot is saved
    (RETOVLA_PAGE_SCREENSHOT names where, else the test's folder)."""
    sync_api = pytest.importorskip("playwright.sync_api", reason="playwright (the dev extra) is not installed")
    report = minimal_run[2]
    page_file = report.parent / "report.html"
    videos = json.loads((report.parent / "summary.json").read_text())["video_pairs"]
    assert videos["pairs"] and all(side["video"] for pair in videos["pairs"] for side in pair["sides"])
    assert all(side["identical"] for pair in videos["pairs"] for side in pair["sides"])  # the recorded episodes
    screenshot = Path(os.environ.get("RETOVLA_PAGE_SCREENSHOT", tmp_path / "report_page.png"))
    with sync_api.sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport={"width": 1200, "height": 900})
            requests = []  # every URL the page asked for: none off its folder
            page.on("request", lambda request: requests.append(request.url))
            page.goto(page_file.as_uri())
            page.wait_for_function(LOADED, timeout=30_000)
            state = page.evaluate(PAGE_STATE)
            bottom = page.evaluate(PAIRS_BOTTOM)  # the page from its title to the last paired videos
            page.screenshot(
                path=str(screenshot), full_page=True, clip={"x": 0, "y": 0, "width": 1200, "height": bottom}
            )
        finally:
            browser.close()
    images = {i["src"] for i in state["images"]}
    assert {"loss.png", "gate.png", "success_k2.png", "validation.png"} <= images
    assert all(i["done"] and i["width"] > 0 for i in state["images"]), state["images"]
    assert len(state["videos"]) == 2 * len(videos["pairs"])
    assert all(v["error"] is None and v["duration"] > 0 for v in state["videos"]), state["videos"]
    assert all(link.startswith(report.parent.as_uri() + "/") for link in state["links"]), state["links"]
    assert requests and all(url.startswith(report.parent.as_uri() + "/") for url in requests), requests
    for link in state["links"]:
        assert (report.parent / link.removeprefix(report.parent.as_uri() + "/")).is_file(), link
    assert screenshot.stat().st_size > 10_000
