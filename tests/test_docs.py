"""The documentation holds what is current: every file under docs/ is reached from README.md by
relative links (a linked folder reaches its files), no relative link of README.md or docs/ points
to nothing, and docs/ stays small (superseded results leave the tree; git keeps them)."""

from __future__ import annotations

import os
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LINK = re.compile(r"\]\(([^)#\s]+)(?:#[^)]*)?\)")
#: the size budget of docs/ (issue: a user's clone, not a lab notebook)
DOCS_BUDGET_MB = 20


def relative_links(md: Path) -> list[str]:
    return [
        t for t in LINK.findall(md.read_text()) if "://" not in t and not t.startswith("mailto:")
    ]


def reached_from(start: Path) -> set[Path]:
    """Every file reached from ``start`` by relative Markdown links, folders by their files."""
    seen: set[Path] = set()
    todo = [start]
    while todo:
        f = todo.pop()
        if f in seen:
            continue
        seen.add(f)
        if f.is_dir():
            todo += [p for p in f.rglob("*") if p.is_file()]
        elif f.suffix == ".md":
            todo += [
                p for t in relative_links(f) if (p := Path(os.path.normpath(f.parent / t))).exists()
            ]
    return seen


def test_every_file_under_docs_is_reached_from_the_readme():
    reached = reached_from(ROOT / "README.md")
    orphans = sorted(str(p.relative_to(ROOT)) for p in (ROOT / "docs").rglob("*")
                     if p.is_file() and p not in reached)  # fmt: skip
    assert orphans == [], "link these from README.md or docs/experiments.md, or remove them"


def test_no_relative_link_points_to_nothing():
    broken = [
        f"{md.relative_to(ROOT)}: {t}"
        for md in [ROOT / "README.md", *(ROOT / "docs").rglob("*.md")]
        for t in relative_links(md)
        if not (md.parent / t).exists()
    ]
    assert broken == []


def test_docs_stay_small():
    size = sum(p.stat().st_size for p in (ROOT / "docs").rglob("*") if p.is_file())
    assert size < DOCS_BUDGET_MB * 2**20, f"docs/ holds {size / 2**20:.1f} MB"


def test_the_link_walk_sees_an_orphan(tmp_path):
    (tmp_path / "a.md").write_text("see [b](sub/b.md) and [folder](dir/)")
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "b.md").write_text("[up](../c.txt)")
    (tmp_path / "c.txt").write_text("")
    (tmp_path / "dir").mkdir()
    (tmp_path / "dir" / "x.png").write_text("")
    (tmp_path / "orphan.md").write_text("")
    reached = reached_from(tmp_path / "a.md")
    assert tmp_path / "c.txt" in reached and tmp_path / "dir" / "x.png" in reached
    assert tmp_path / "orphan.md" not in reached
