"""The main job's report built from synthetic runs (no training, no simulator): its sections and statistics."""

from __future__ import annotations

import itertools
import json

import numpy as np
import pytest

from retovla.experiment import preset
from retovla.report import write_report


def _log(path, k: int) -> str:
    gate = lambda i: f" register_gate:{0.5 + 0.01 * i:.3f}" if k else ""  # noqa: E731
    path.write_text("".join(f"INFO step:{i} smpl:{i} loss:{1 / (i + 1):.3f}{gate(i)}\n" for i in range(4)))
    return str(path)


@pytest.fixture(scope="module")
def synthetic_report(tmp_path_factory):
    """write_report on two training seeds, K = 0, 2, 4 and two tasks, with made-up episodes and logs."""
    out = tmp_path_factory.mktemp("report")
    s = preset("minimal", suite="metaworld:spatial-mini", registers=(0, 2, 4), seeds=(0, 1))
    suite = s.make_suite()
    rng = np.random.default_rng(0)
    runs = []
    for seed in s.seeds:
        for k in s.registers:
            episodes = [
                {"task": t, "start": 1_000_000 + i, "success": bool(rng.random() < 0.5 + 0.1 * k)}
                for t in suite.tasks()
                for i in range(20)
            ]
            train = {
                "seconds": 60.0,
                "log_freq": 1,
                "logs": [_log(out / f"log_s{seed}_k{k}.txt", k)],
                "command": ["-m", "lerobot.scripts.lerobot_train", f"--policy.num_register_tokens={k}"],
                "checkpoint": str(out / "no/checkpoints/last/pretrained_model"),
            }
            runs.append({"seed": seed, "k": k, "train": train, "eval": {"episodes": episodes, "seconds": 30.0}})
    (out / "data").mkdir()
    report = write_report(s, suite, runs, out / "report", 120.0, "retovla run --synthetic", out / "data")
    return report, runs


def test_report_sections_from_synthetic_runs(synthetic_report):
    report, _ = synthetic_report
    text = report.read_text()
    for needed in (
        "# SmolVLA vs RetoVLA on the offline Meta-World spatial-mini suite",  # the title names the selection
        "training 6.0 min, evaluation 3.0 min, checkpoint choice on validation 0.0 min (total 9.0 min); this "
        "invocation took 2.0 min",
        "## Success rates: SmolVLA vs RetoVLA (K=2)",
        "## Success rates: SmolVLA vs RetoVLA (K=4)",
        "| drawer-close-v3 |",
        "Over all 80 paired episodes",
        "Over 2 training seeds, mean success over tasks",
        "## Register-count ablation",
        "## Training",
        "sigmoid(g) at the saved checkpoints",
        "## Distance to the paper's scale",
        "Command: `retovla run --synthetic`",
    ):
        assert needed in text, needed
    folder = report.parent
    for png in ("loss.png", "gate.png", "success_k2.png", "success_k4.png", "ablation.png"):
        assert (folder / png).stat().st_size > 5000, png
    assert (folder / "commands.txt").read_text().count("lerobot.scripts.lerobot_train") == 6
    summary = json.loads((folder / "summary.json").read_text())
    assert set(summary["comparisons"]) == {"2", "4"}


def test_report_page_shows_each_pair_side_by_side_and_marks_a_rerun_that_differs(synthetic_report, tmp_path):
    """Issue 37: the pairs of `pairs.record_pair_videos` in report.md (a table linking the videos) and in
    report.html (the two videos side by side, in the order SmolVLA, RetoVLA); a re-run whose outcome is not the
    recorded one is said and marked, and the page is report.md's markdown rendered, every other table the same."""
    import re

    from retovla.page import render_markdown

    _, runs = synthetic_report
    s = preset("minimal", suite="metaworld:spatial-mini", seeds=(0,))
    side = {"arm": "k0", "label": "SmolVLA", "identical": True, "gate": None}
    pairs = [
        {"arm": "k2", "seed": 0, "task": "drawer-close-v3", "start": 1_000_003, "kind": "discordant"}
        | {
            "sides": [
                side | {"recorded": False, "success": False, "steps": 57, "video": "videos/a.mp4"},
                side
                | {"arm": "k2", "label": "RetoVLA (K=2)", "recorded": True, "success": False, "identical": False}
                | {"steps": 100, "video": "videos/b.mp4", "gate": 0.512341},
            ]
        },
        {"arm": "k2", "seed": 0, "task": "drawer-close-v3", "start": 1_000_004, "kind": "concordant"}
        | {"sides": [side | {"recorded": True, "success": None, "identical": None, "steps": None, "video": None}] * 2},
    ]
    videos = {"pairs": pairs, "seconds": 90.0, "errors": []}
    (tmp_path / "data").mkdir()
    chosen = [r for r in runs if r["seed"] == 0 and r["k"] in (0, 2)]
    report = write_report(s, s.make_suite(), chosen, tmp_path / "r", 120.0, "retovla run", tmp_path / "data", videos)
    text = report.read_text()
    assert "checkpoint choice on validation 0.0 min, the paired episodes on video 1.5 min (total 4.5 min)" in text
    assert "1 of 2 re-runs did not give the recorded outcome (marked). Recording them took 90.0 s" in text
    assert (
        "| drawer-close-v3 | 0 | 1000003 | discordant | failure, 57 steps ([video](videos/a.mp4)) | success, 100 "
        "steps (the video's re-run gave failure), sigmoid(g) 0.51234 ([video](videos/b.mp4)) |"
    ) in text
    assert "| drawer-close-v3 | 0 | 1000004 | concordant | success | success |" in text
    page = (report.parent / "report.html").read_text()
    discordant = page[page.index('<div class="pair discordant">') : page.index('<div class="pair concordant">')]
    assert re.findall(r'<video src="([^"]+)"', discordant) == ["videos/a.mp4", "videos/b.mp4"]
    assert "<span class=differs>the video's re-run gave failure</span>" in discordant
    assert page.count("<p>no video</p>") == 2 and page.count("<video ") == 2
    tables = re.findall(r"<table>.*?</table>", render_markdown(text), re.DOTALL)
    assert sum(table not in page for table in tables) == 1  # the pairs' table: videos on the page instead


def test_report_states_the_papers_se_and_the_detectable_difference(synthetic_report):
    text = synthetic_report[0].read_text()
    assert "| **MSR** (mean ± SE over tasks, as the paper's Tables III-IV; [95% CI] of all episodes) |" in text
    assert "standard error of the mean over the 2 tasks (sample SD / √2)" in text
    assert "Power: the smallest paired difference these 80 episodes detect with 80% power" in text
    assert "std over tasks" not in text and "50 trials per task" not in text


# The paper's per-task success rates (%): Table III (simulation) and Table IV (real world), SmolVLA and RetoVLA,
# with the MSR ± they print. The ± is the sample SD over tasks / sqrt(tasks): 25.87 / √5 = 11.57 (printed
# 11.56), 19.68 / √5 = 8.80, 29.27 / √7 = 11.06, 24.02 / √7 = 9.08 (printed 9.07); the paper truncates.
PAPER_TABLES = {
    "III SmolVLA": ([88, 86, 66, 28, 46], 62.8, 11.56),
    "III RetoVLA": ([96, 88, 82, 52, 56], 74.8, 8.8),
    "IV SmolVLA": ([86, 80, 60, 12, 38, 60, 16], 50.28, 11.06),
    "IV RetoVLA": ([92, 76, 78, 40, 52, 96, 38], 67.42, 9.07),
}


@pytest.mark.parametrize("table", sorted(PAPER_TABLES))
def test_msr_standard_error_reproduces_the_papers_tables(table):
    from retovla.stats import mean_and_standard_error

    rates, msr, printed = PAPER_TABLES[table]
    mean, se = mean_and_standard_error([r / 100 for r in rates])
    assert 100 * mean == pytest.approx(msr, abs=0.01)  # truncated too: 50.2857 -> 50.28
    assert 100 * se == pytest.approx(printed, abs=0.01)
    sd = float(np.std(rates, ddof=1))
    assert 100 * se == pytest.approx(sd / len(rates) ** 0.5)
    assert 100 * se > np.std(rates) / len(rates) ** 0.5  # not the population SD the project used before


def test_every_comparison_carries_the_papers_se():
    """Table IV's real-world rates as 50 episodes per task: compare(), its table, LIBERO's table, results_table."""
    from retovla.checkpoint_evaluation import results_table, summarize_tasks
    from retovla.compare import compare, outcomes
    from retovla.report import table_markdown
    from retovla.stats import mean_and_standard_error
    from retovla.suites.libero.tables import compare_suite, suite_table

    base_rates, _, _ = PAPER_TABLES["IV SmolVLA"]
    new_rates, _, _ = PAPER_TABLES["IV RetoVLA"]

    def results(rates, prefix):
        eps = [
            {"task": f"{prefix}{t}", "start": i, "success": i < r // 2} for t, r in enumerate(rates) for i in range(50)
        ]
        return {"episodes": eps}

    tasks = [f"t{t}" for t in range(7)]
    cmp = compare(outcomes([results(base_rates, "t")]), outcomes([results(new_rates, "t")]), tasks)
    m = cmp["msr"]
    assert (round(100 * m["base_se"], 2), round(100 * m["new_se"], 2), m["tasks"]) == (11.06, 9.08, 7)
    assert 100 * m["delta"] == pytest.approx(17.14, abs=0.005)  # the paper's +17.14%p
    text = "\n".join(table_markdown(cmp, tasks, 2))
    assert "| 50.3% ± 11.1 [" in text and "| 67.4% ± 9.1 [" in text
    libero = compare_suite(
        outcomes([results(base_rates, "libero_spatial/")]),
        outcomes([results(new_rates, "libero_spatial/")]),
        "libero_spatial",
    )
    assert libero["msr"]["base_se"] == pytest.approx(m["base_se"])
    assert "| **MSR** | 50.3% ± 11.1 [" in suite_table(libero)
    per_task = summarize_tasks(results(base_rates, "t")["episodes"], tasks)
    assert "| mean over tasks | 50.3% ± 11.1 (SE over tasks, as the paper's Tables III-IV) | |" in results_table(
        per_task
    )
    assert np.isnan(mean_and_standard_error([0.5])[1])  # one task: no SE


def test_minimum_detectable_difference():
    from scipy import stats

    from retovla.stats import mcnemar_minimum_detectable_difference as mdd
    from retovla.stats import mcnemar_sample_size

    # by hand: n = 100, psi = 0.3; 10 d = 1.95996 sqrt(0.3) + 0.84162 sqrt(0.3 - d^2), iterated from d = 0.15:
    # 0.15169, 0.15165, ... -> 0.1516
    assert mdd(100, 0.3) == pytest.approx(0.15165, abs=5e-5)
    assert mcnemar_sample_size(mdd(100, 0.3) + 1e-9, 0.3) == 100  # Connor's n formula, inverted
    assert mcnemar_sample_size(0.12, 0.36) == 194  # (1.95996 * 0.6 + 0.84162 * sqrt(0.3456))^2 / 0.0144 = 193.8
    ns = [10, 20, 40, 80, 200, 600, 1500]
    for psi in (0.0, 0.1, 0.36, 0.5):
        values = [mdd(n, psi) for n in ns]
        assert all(a > b for a, b in itertools.pairwise(values)), psi  # more episodes, smaller
    assert mdd(200, 0.1) < mdd(200, 0.3) < mdd(200, 0.5)  # more disagreement, more noise
    # no discordant pair: the floor where every disagreement favours one side, n d = (z_a + z_b sqrt(1 - d))^2
    d = mdd(40, 0.0)
    assert 40 * d == pytest.approx((1.959964 + 0.841621 * (1 - d) ** 0.5) ** 2, rel=1e-6)
    assert np.isnan(mdd(3, 0.5)) and np.isnan(mdd(0, 0.0))
    # the exact conditional McNemar test reaches nearly 80% power at that difference (it is a bit conservative)
    n, psi = 100, 0.2
    delta = mdd(n, psi)
    win = (psi + delta) / 2 / psi
    power = sum(
        stats.binom.pmf(m, n, psi)
        * sum(stats.binom.pmf(b, m, win) for b in range(m + 1) if stats.binomtest(b, m, 0.5).pvalue < 0.05)
        for m in range(1, n + 1)
    )
    assert 0.74 < power < 0.82


def test_one_task_and_tiny_runs_say_n_a_and_stay_json():
    """One task has no SE over tasks and 3 pairs detect nothing: the table says so, summary.json stays strict JSON."""
    from retovla.compare import compare, outcomes
    from retovla.report import table_markdown

    def results(wins):
        return {"episodes": [{"task": "t", "start": i, "success": w} for i, w in enumerate(wins)]}

    cmp = compare(outcomes([results([1, 0, 0])]), outcomes([results([1, 1, 0])]), ["t"])
    assert cmp["msr"]["base_se"] is None and cmp["rows"]["overall"]["detectable"] is None
    text = "\n".join(table_markdown(cmp, ["t"], 2))
    assert "| 33.3% ± n/a [" in text and "3 paired episodes are too few to detect any difference" in text
    json.dumps(cmp, allow_nan=False)


def test_detectable_sentence_follows_its_numbers():
    """'detected with at least 80% power at the discordance this run observed' (post hoc) only where the detectable
    difference is at most the paper's +12%p; the LIBERO changes 'all below' it only where it exceeds +1%p; 'a lower
    bound' only with too few discordant pairs."""
    from retovla.report import detectable_sentence

    def row(d: float, n: int = 80, k: int = 20) -> dict:
        return {"detectable": d, "n": n, "discordant": k}

    text = detectable_sentence(row(0.10))
    assert "would be detected with at least 80% power at the discordance this run observed" in text
    assert "a post-hoc figure" in text and "4 times in 5" not in text and "are all below that" in text
    assert "a lower bound" not in text and "(+12.0%p, Table III)" in text and "(0.0 to +1.0%p, Table II)" in text
    text = detectable_sentence(row(0.15))
    assert "would often go unseen" in text and "detected at least" not in text and "are all below that" in text
    text = detectable_sentence(row(0.008, n=200_000, k=1))  # 1 < 0.008 x 200000 discordant pairs
    assert "reach it at their largest" in text and "all below" not in text and "a lower bound" in text
    assert "too few to detect" in detectable_sentence(row(None, n=3, k=0))


def test_verdict_says_significant_only_below_alpha():
    from retovla.arms import Arm
    from retovla.report import _verdict_lines

    def cmp(p: float, seeds: int = 1) -> dict:
        mcnemar = {"pvalue": p, "only_first": 3, "only_second": 9}
        overall = {"n": 80, "base_rate": 0.5, "new_rate": 0.575, "mcnemar": mcnemar}
        per_seed = {s: {0: 0.5 + 0.01 * s, 2: 0.6} for s in range(seeds)}
        return {"rows": {"overall": overall}, "per_seed": per_seed}

    assert "it is significant at 0.05" in _verdict_lines(cmp(0.049), 0, Arm(2))[0]
    for p in (0.05, 0.146):
        assert "it is not significant at 0.05" in _verdict_lines(cmp(p), 0, Arm(2))[0]
    assert "difference is +7.5%p" in _verdict_lines(cmp(0.146), 0, Arm(2))[0]
    assert (
        len(_verdict_lines(cmp(0.1), 0, Arm(2))) == 1
        and "Over 2 training seeds" in _verdict_lines(cmp(0.1, seeds=2), 0, Arm(2))[1]
    )
