"""The front door (issue 51): a short README, one docs page per study, and links that resolve.

Every relative link in README.md and docs/*.md must name an existing file or folder, and a `#anchor` must name a
heading of the page it points into, slugged as GitHub slugs headings.
"""

import pathlib
import re
import unicodedata

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
STUDY_PAGES = [
    "table1.md",
    "table2.md",
    "sensitivity.md",
    "detection.md",
    "several_failures.md",
    "ant_study.md",
    "at_failure.md",
    "reproducibility.md",
    "install.md",
]
LINK = re.compile(r"!?\[(?:[^\[\]]|\[[^\[\]]*\])*\]\(([^()\s]+)(?:\s+\"[^\"]*\")?\)")
FENCE = re.compile(r"^\s*(```|~~~)")


def pages():
    return [README, *sorted((ROOT / "docs").glob("*.md"))]


def prose_lines(text):
    """The lines outside fenced code blocks."""
    inside = False
    for line in text.splitlines():
        if FENCE.match(line):
            inside = not inside
            continue
        if not inside:
            yield line


def slug(heading):
    """GitHub's anchor for a heading: lower case, inline markup and punctuation dropped, spaces to hyphens."""
    text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", heading.strip().lower())
    kept = []
    for char in text:
        if char in " -_" or unicodedata.category(char)[0] in "LNM":
            kept.append("-" if char == " " else char)
    return "".join(kept)


def anchors(path):
    seen = {}
    found = set()
    for line in prose_lines(path.read_text(encoding="utf-8")):
        match = re.match(r"^#{1,6}\s+(.*?)\s*#*\s*$", line)
        if match:
            base = slug(match.group(1))
            count = seen.get(base, 0)
            seen[base] = count + 1
            found.add(base if count == 0 else f"{base}-{count}")
    return found


def links(path):
    for line in prose_lines(path.read_text(encoding="utf-8")):
        line = re.sub(r"`[^`]*`", "", line)  # inline code is no link
        for match in LINK.finditer(line):
            yield match.group(1)


def test_slug_follows_github():
    assert slug("Grid-world sensitivity: when does Collaborative Adaptation help?") == (
        "grid-world-sensitivity-when-does-collaborative-adaptation-help"
    )
    assert slug("The Ant protocol with today's defaults (complete: 12 runs)") == (
        "the-ant-protocol-with-todays-defaults-complete-12-runs"
    )
    assert slug("Every seed in one process (`gridworld_seeds.py`)") == "every-seed-in-one-process-gridworld_seedspy"


def test_readme_is_a_front_page():
    text = README.read_text(encoding="utf-8")
    lines, words = len(text.splitlines()), len(text.split())
    assert lines <= 150, f"README.md has {lines} lines (at most 150)"
    assert words <= 1300, f"README.md has {words} words (at most 1,300)"


@pytest.mark.parametrize("name", STUDY_PAGES)
def test_each_study_has_its_page(name):
    page = ROOT / "docs" / name
    assert page.is_file(), f"docs/{name} is missing"
    assert page.read_text(encoding="utf-8").startswith("# "), f"docs/{name} opens without a title"


@pytest.mark.parametrize("page", pages(), ids=lambda p: str(p.relative_to(ROOT)))
def test_every_relative_link_resolves(page):
    broken = []
    for target in links(page):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target):  # https:, mailto: ...
            continue
        path_part, _, anchor = target.partition("#")
        dest = (page.parent / path_part).resolve() if path_part else page
        if not dest.exists():
            broken.append(f"{target}: no such file")
            continue
        if anchor and dest.suffix == ".md" and anchor not in anchors(dest):
            broken.append(f"{target}: no heading with that anchor")
    assert not broken, f"{page.relative_to(ROOT)}: " + "; ".join(broken)
