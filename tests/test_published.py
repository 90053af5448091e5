"""What the repository publishes links only to what it holds: README and docs links, committed report pages."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MARKDOWN_LINK = re.compile(r"\]\(([^)\s]+)\)")
PAGE_REFERENCE = re.compile(r'(?:src|href)="([^"#]+)"')
PAGES = sorted((ROOT / "docs" / "results").glob("**/report.html"))


def _local(target: str) -> bool:
    return not re.match(r"[a-z]+:", target) and not target.startswith("#")


def _broken(source: Path, targets: list[str]) -> list[str]:
    return [t for t in targets if _local(t) and not (source.parent / t.split("#")[0]).exists()]


@pytest.mark.parametrize(
    "doc", [ROOT / "README.md", *sorted((ROOT / "docs").glob("**/*.md"))], ids=lambda p: str(p.relative_to(ROOT))
)
def test_every_relative_link_of_the_docs_resolves(doc):
    assert _broken(doc, MARKDOWN_LINK.findall(doc.read_text())) == []


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_reference_of_a_committed_report_page_is_a_file_beside_it(page):
    references = PAGE_REFERENCE.findall(page.read_text())
    assert any(r.endswith(".mp4") for r in references)  # a page is published for its paired videos
    assert _broken(page, references) == []
    assert all(not r.startswith(("/", "..")) for r in references if _local(r)), "the page must stay in its folder"
