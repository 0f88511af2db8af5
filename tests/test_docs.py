"""The README and docs/ link to each other: every relative markdown link names a file that exists
and, with a #section, a heading of that file, so moving or renaming a page or a section cannot
leave a link that leads nowhere."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")  # [text](target)
FENCE = re.compile(r"^```.*?^```", re.MULTILINE | re.DOTALL)  # code blocks hold no links
CODE = re.compile(r"`[^`\n]*`")
EXTERNAL = re.compile(r"^[a-z][a-z0-9+.-]*:", re.IGNORECASE)  # https:, mailto:, ...


def _prose(text: str) -> str:
    return CODE.sub("", FENCE.sub("", text))


def anchor(heading: str) -> str:
    """A heading's #fragment as GitHub makes it: lower case, punctuation dropped, spaces to hyphens."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def anchors(page: Path) -> set[str]:
    headings = re.findall(r"^#{1,6}\s+(.+?)\s*#*$", FENCE.sub("", page.read_text()), re.MULTILINE)
    return {anchor(heading) for heading in headings}


def broken_links(page: Path) -> list[str]:
    """The relative links of `page` whose file, or whose #section in that file, does not exist."""
    broken = []
    for target in LINK.findall(_prose(page.read_text())):
        if EXTERNAL.match(target):
            continue
        path, _, fragment = target.partition("#")
        file = (page.parent / path).resolve() if path else page
        missing_section = file.exists() and fragment and file.suffix == ".md" and fragment not in anchors(file)
        if not file.exists() or missing_section:
            broken.append(target)
    return broken


def test_the_docs_are_there():
    assert (ROOT / "docs").is_dir() and len(PAGES) > 1


@pytest.mark.parametrize("page", PAGES, ids=lambda page: str(page.relative_to(ROOT)))
def test_every_relative_link_resolves(page):
    assert broken_links(page) == []


def test_a_broken_link_is_caught(tmp_path):
    (tmp_path / "other.md").write_text("# Other page\n\n## A section's title\n")
    page = tmp_path / "page.md"
    page.write_text("[ok](other.md) [ok](other.md#a-sections-title) [ok](#here) [web](https://example.com)\n"
                    "`[not a link](nowhere.md)`\n\n# Here\n\n[gone](missing.md) [no section](other.md#nothing)\n")
    assert broken_links(page) == ["missing.md", "other.md#nothing"]
