"""The documentation is self-contained: every relative link resolves in the repository
(and every #anchor to a heading of its page), and nothing cites the team's private spec."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), *sorted(ROOT.glob("*/README.md"))]
LINK = re.compile(r"(?<!!)\[[^\]]*\]\(([^)\s]+)\)|!\[[^\]]*\]\(([^)\s]+)\)")


def slug(heading: str) -> str:
    """GitHub's anchor of a Markdown heading."""
    s = heading.strip().lower()
    s = re.sub(r"[^\w\- ]", "", s)
    return s.replace(" ", "-")


def anchors(page: Path) -> set[str]:
    text = re.sub(r"```.*?```", "", page.read_text(), flags=re.S)
    return {slug(m.group(1)) for m in re.finditer(r"^#+\s+(.+)$", text, flags=re.M)}


def links(page: Path) -> list[str]:
    text = re.sub(r"```.*?```", "", page.read_text(), flags=re.S)
    return [a or b for a, b in LINK.findall(text)]


@pytest.mark.parametrize("page", PAGES, ids=[str(p.relative_to(ROOT)) for p in PAGES])
def test_relative_links_resolve(page: Path) -> None:
    bad = []
    for target in links(page):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target):  # http:, https:, mailto:, rerun+http:
            continue
        path, _, frag = target.partition("#")
        dest = (page.parent / path).resolve() if path else page
        if not dest.exists():
            bad.append(target)
        elif frag and dest.suffix == ".md" and frag not in anchors(dest):
            bad.append(target)
    assert not bad, f"{page.name}: links that do not resolve: {bad}"


def test_pages_were_found() -> None:
    names = {p.name for p in PAGES}
    assert {"README.md", "ALGORITHM.md", "PROTOCOL.md"} <= names
    assert sum(len(links(p)) for p in PAGES) > 20


def test_nothing_cites_the_private_spec() -> None:
    out = subprocess.run(["git", "grep", "-n", "-E", r"(^|[^/])spec/ALGORITHM|spec sections?\b", "--",
                          "*.py", "*.md", "*.toml"], cwd=ROOT, capture_output=True, text=True)
    hits = [ln for ln in out.stdout.splitlines() if not ln.startswith("tests/test_docs.py")]
    assert not hits, hits
