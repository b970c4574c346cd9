"""The docs' relative links resolve: every `[text](path#anchor)` in the README, docs/ and the model
cards names a file in the repo and, with an anchor, a heading of that file (GitHub's slugs)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = sorted([ROOT / "README.md", *ROOT.glob("docs/*.md"), *ROOT.glob("model/checkpoints/*/*.md")])
LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")
FENCE = re.compile(r"^(```|~~~)")


def slug(heading: str) -> str:
    """GitHub's anchor for a heading: lower case, markup and punctuation dropped, spaces to '-'."""
    text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", heading)  # a link in a heading keeps its text
    text = text.replace("`", "").strip().lower()
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def prose_lines(path: Path) -> list[str]:
    """The file's lines outside fenced code blocks (a '#' comment there is not a heading)."""
    out, fenced = [], False
    for line in path.read_text(encoding="utf-8").splitlines():
        if FENCE.match(line.strip()):
            fenced = not fenced
        elif not fenced:
            out.append(line)
    return out


def anchors(path: Path) -> set[str]:
    """Every heading's anchor in a markdown file; repeats get -1, -2, ... as on GitHub."""
    seen: dict[str, int] = {}
    for line in prose_lines(path):
        m = re.match(r"#{1,6}\s+(.*)", line)
        if m:
            base = slug(m.group(1))
            n = seen.get(base, 0)
            seen[base] = n + 1
            if n:
                seen[f"{base}-{n}"] = 1
    return set(seen)


def _shown(path: Path) -> str:
    return str(path.relative_to(ROOT)) if path.is_relative_to(ROOT) else str(path)


def broken_links(path: Path) -> list[str]:
    """The relative links of one file that name no file, or no heading of it."""
    bad = []
    for line in prose_lines(path):
        for target in LINK.findall(line):
            if re.match(r"[a-z]+:", target):  # http:, https:, mailto:
                continue
            file_part, _, anchor = target.partition("#")
            dest = (path.parent / file_part).resolve() if file_part else path
            if not dest.exists():
                bad.append(f"{target}: no file {_shown(dest)}")
            elif anchor and dest.suffix == ".md" and anchor not in anchors(dest):
                bad.append(f"{target}: no heading #{anchor} in {_shown(dest)}")
    return bad


def test_slug_follows_github():
    assert slug("Results: the paper's table") == "results-the-papers-table"
    assert slug("Is the plateau capacity? A policy twice as wide") == "is-the-plateau-capacity-a-policy-twice-as-wide"
    assert slug("`langtable demo`") == "langtable-demo"
    assert slug("Speed: where the rest of `small`'s step goes") == "speed-where-the-rest-of-smalls-step-goes"


def test_checker_finds_a_broken_link(tmp_path):
    doc = tmp_path / "a.md"
    doc.write_text("# Top\n## Top\n[ok](#top-1) [self](#top) [gone](#nowhere) [file](b.md)\n"
                   "```\n# not a heading\n[in code](#ignored)\n```\n")
    assert broken_links(doc) == [f"#nowhere: no heading #nowhere in {doc}", f"b.md: no file {tmp_path / 'b.md'}"]


@pytest.mark.parametrize("path", DOCS, ids=lambda p: str(p.relative_to(ROOT)))
def test_links_resolve(path):
    assert broken_links(path) == []
