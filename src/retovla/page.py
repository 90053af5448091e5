"""report.html: the report as one page in its folder (relative links only, no network, no scripts from elsewhere).

The page is report.md rendered to HTML (markdown-it-py, CommonMark with tables): the same tables and numbers,
never computed twice, the same plots; in place of the paired episodes' table (`pairs_markdown`) it shows each
pair's two videos side by side (`pairs_html`), SmolVLA's and RetoVLA's episode from the same start.
"""

from __future__ import annotations

from html import escape
from pathlib import Path

from markdown_it import MarkdownIt

PAIRS_TITLE = "## Paired episodes on video"

STYLE = """
body { font-family: system-ui, sans-serif; max-width: 1100px; margin: 2em auto; padding: 0 1em; line-height: 1.45; }
table { border-collapse: collapse; margin: 1em 0; font-size: 0.9em; }
th, td { border: 1px solid #ccc; padding: 0.25em 0.6em; text-align: left; }
th { background: #f3f3f3; }
img { max-width: 100%; }
code { background: #f3f3f3; padding: 0 0.2em; }
.pairs { display: flex; flex-wrap: wrap; gap: 1em; }
.pair { border: 1px solid #ccc; border-radius: 6px; padding: 0.5em; }
.pair.discordant { border-color: #c60; }
.pair p { margin: 0 0 0.4em; font-size: 0.9em; }
.sides { display: flex; gap: 0.5em; }
figure { margin: 0; width: 240px; }
video { width: 240px; image-rendering: pixelated; background: #000; }
figcaption { font-size: 0.85em; }
.differs { color: #b00; font-weight: bold; }
"""

PAGE = """<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<title>{title}</title>
<style>{style}</style>
</head>
<body>
{body}
</body>
</html>
"""


def render_markdown(text: str) -> str:
    """HTML of markdown text (CommonMark and tables; raw HTML in the text is escaped, not passed through)."""
    return MarkdownIt("commonmark", {"html": False}).enable("table").render(text)


def write_page(path: Path, title: str, parts: list[str]) -> Path:
    """report.html at `path`: the HTML `parts` in order, under `title`."""
    path.write_text(PAGE.format(title=escape(title), style=STYLE, body="\n".join(parts)))
    return path


def outcome(side: dict, html: bool = False) -> str:
    """'success, 57 steps', with the re-run's outcome where it is not the recorded one."""
    text = "success" if side["recorded"] else "failure"
    if side["steps"] is not None:
        text += f", {side['steps']} steps"
    if side["success"] is not None and side["success"] != side["recorded"]:
        rerun = f"the video's re-run gave {'success' if side['success'] else 'failure'}"
        text += f" (<span class=differs>{rerun}</span>)" if html else f" ({rerun})"
    if side["gate"] is not None:
        text += f", sigmoid(g) {side['gate']:.5f}"
    return text


def pairs_intro(videos: dict, limit: int) -> list[str]:
    """What the pairs are, whether every re-run gave the recorded outcome, and what recording them took."""
    sides = [side for pair in videos["pairs"] for side in pair["sides"]]
    rerun = [side for side in sides if side["success"] is not None]  # none where the checkpoint was gone
    differ = [side for side in rerun if side["success"] != side["recorded"]]
    same = [side for side in rerun if side["identical"]]
    if not rerun:
        verdict = "None of them could be re-run."
    elif differ:
        verdict = f"{len(differ)} of {len(rerun)} re-runs did not give the recorded outcome (marked)."
    else:
        verdict = f"Every re-run ({len(rerun)}) gave the recorded outcome" + (
            " and the recorded episode record (summed reward too)." if len(same) == len(rerun) else "."
        )
    lines = [
        PAIRS_TITLE,
        "",
        f"Per task, up to {limit} discordant test pairs (one policy solved the start, the other did not) and up to "
        f"{limit} concordant ones, of the last checkpoints: each policy's episode from that start (same env seed, "
        "same policy noise: the batch of the test grid that holds it) re-run with LeRobot's video rendering after "
        "the evaluations (`--video-pairs N`; 0: none). A start is the env seed the episode began from (LIBERO: "
        "its init state); outcomes are the recorded ones; steps are the video's "
        "frames; sigmoid(g) is RetoVLA's checkpoint gate (for the query gate the mean over layers of sigmoid(b_l); "
        f"per-step traces are `retovla analyze --rollouts`'s). {verdict} Recording them took "
        f"{videos['seconds']:.1f} s when they ran.",
        "",
    ]
    if videos["errors"]:
        lines += [f"No videos of some pairs: {' '.join(videos['errors'])}", ""]
    if rerun and all(side["video"] is None for side in rerun):
        lines += ["This suite's evaluation renders no video; the pairs are listed without.", ""]
    return lines


def _comparisons(videos: dict) -> dict[str, list[dict]]:
    """The pairs grouped by the compared arm, in order."""
    groups: dict[str, list[dict]] = {}
    for pair in videos["pairs"]:
        groups.setdefault(pair["arm"], []).append(pair)
    return groups


def pairs_markdown(videos: dict) -> list[str]:
    """report.md's table of the pairs, per comparison, each side's outcome linking to its video."""
    lines = []
    for pairs in _comparisons(videos).values():
        base, new = (side["label"] for side in pairs[0]["sides"])
        lines += [f"### SmolVLA vs {new}", "", f"| Task | Training seed | Start | Pair | {base} | {new} |"]
        lines.append("|---|---|---|---|---|---|")
        for pair in pairs:
            cells = [pair["task"], pair["seed"], pair["start"], pair["kind"]]
            cells += [outcome(s) + (f" ([video]({s['video']}))" if s["video"] else "") for s in pair["sides"]]
            lines.append("| " + " | ".join(map(str, cells)) + " |")
        lines.append("")
    return lines


def pairs_html(videos: dict) -> str:
    """The pairs as the page shows them: per comparison and task, each pair's two videos side by side."""
    parts = []
    for pairs in _comparisons(videos).values():
        parts.append(f"<h3>SmolVLA vs {escape(pairs[0]['sides'][1]['label'])}</h3>")
        for task in dict.fromkeys(p["task"] for p in pairs):
            parts += [f"<h4>{escape(task)}</h4>", '<div class="pairs">']
            parts += [_pair_html(p) for p in pairs if p["task"] == task]
            parts.append("</div>")
    return "\n".join(parts)


def _pair_html(pair: dict) -> str:
    meta = f"training seed {pair['seed']}, start {pair['start']}: {pair['kind']}"
    sides = "".join(_side_html(side) for side in pair["sides"])
    return f'<div class="pair {pair["kind"]}"><p>{escape(meta)}</p><div class="sides">{sides}</div></div>'


def _side_html(side: dict) -> str:
    caption = f"<figcaption><b>{escape(side['label'])}</b>: {outcome(side, html=True)}</figcaption>"
    if side["video"] is None:
        return f"<figure><p>no video</p>{caption}</figure>"
    video = f'<video src="{escape(side["video"])}" controls muted loop autoplay playsinline preload="auto"></video>'
    return f"<figure>{video}{caption}</figure>"
