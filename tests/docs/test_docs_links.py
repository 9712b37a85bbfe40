"""The documentation holds together: every relative link of the Markdown pages leads to a file
of the checkout and, when it names an anchor of a Markdown page, to a heading of that page (as
GitHub makes its anchors); every page of docs/ is reachable from the README, which stays short
enough to be read."""

from __future__ import annotations

import re
from collections import Counter
from pathlib import Path

import pytest

from support.recipes import README, REPO, Heading, doc_pages, outline

PAGES = sorted(
    [*doc_pages(), REPO / "deploy" / "README.md", REPO / "tests" / "interop" / "README.md"]
)
"""Every Markdown page of the checkout that a person reads."""
README_MAX_LINES = 450
"""What a newcomer reads to start and to look things up; the rest is in docs/."""

FENCE = re.compile(r"^\s*(`{3,}|~{3,})")
CODE_SPAN = re.compile(r"`[^`]*`")
LINK = re.compile(r"\]\(([^)\s]+)\)")
"""The target of an inline link or image, ``[text](target)``."""


def prose(path: Path) -> str:
    """The page without its fenced blocks and code spans (whose brackets are no links)."""
    kept: list[str] = []
    fence: str | None = None
    for line in path.read_text(encoding="utf-8").splitlines():
        opening = FENCE.match(line)
        if fence is None and opening:
            fence = opening.group(1)
        elif fence is not None and line.strip() == fence:
            fence = None
        elif fence is None:
            kept.append(line)
    return CODE_SPAN.sub("", "\n".join(kept))


def slug(title: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces to hyphens."""
    return re.sub(r"[^\w\- ]", "", title.lower()).replace(" ", "-")


def anchors(path: Path) -> set[str]:
    """The anchors of a page's headings; a repeated one gets ``-1``, ``-2``, … as on GitHub."""
    seen: Counter[str] = Counter()
    found: set[str] = set()
    for item in outline(path):
        if isinstance(item, Heading):
            base = CODE_SPAN.sub(lambda m: m.group(0).strip("`"), item.title)
            anchor = slug(base)
            found.add(anchor if seen[anchor] == 0 else f"{anchor}-{seen[anchor]}")
            seen[anchor] += 1
    return found


def relative_links(path: Path) -> list[str]:
    """The page's links that point into the checkout (no scheme, no ``mailto:``)."""
    return [t for t in LINK.findall(prose(path)) if not re.match(r"^[a-z][a-z0-9+.-]*:", t)]


def test_the_slugs_are_githubs() -> None:
    assert slug("5. The Zenoh interface") == "5-the-zenoh-interface"
    assert slug("systemd (hosts without Docker)") == "systemd-hosts-without-docker"
    assert slug("tracker-homing — the contract") == "tracker-homing--the-contract"
    assert slug("Secure setup, step by step") == "secure-setup-step-by-step"


def test_a_broken_link_is_found(tmp_path: Path) -> None:
    """The check below is not vacuous: a missing file and a missing anchor are both seen."""
    page = tmp_path / "page.md"
    page.write_text(
        "# Title\n\n## A `code` part\n\n[ok](#a-code-part) [no](#nothing) [gone](gone.md)\n"
        "`[not a link](x.md)`\n\n```sh\necho [no link](y.md)\n```\n",
        encoding="utf-8",
    )
    assert relative_links(page) == ["#a-code-part", "#nothing", "gone.md"]
    assert anchors(page) == {"title", "a-code-part"}


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(REPO)))
def test_every_relative_link_leads_to_a_file_and_heading(page: Path) -> None:
    broken: list[str] = []
    for target in relative_links(page):
        file_part, _, anchor = target.partition("#")
        destination = (page.parent / file_part).resolve() if file_part else page
        if not destination.exists():
            broken.append(f"{target}: no such file")
        elif anchor and destination.suffix == ".md" and anchor not in anchors(destination):
            broken.append(f"{target}: no heading with that anchor")
    assert not broken, f"{page.relative_to(REPO)}: {broken}"


def test_the_readme_links_every_page_of_docs() -> None:
    linked = {(README.parent / t.partition("#")[0]).resolve() for t in relative_links(README)}
    pages = sorted((REPO / "docs").glob("*.md"))
    assert pages, "no pages in docs/"
    unlinked = [p.name for p in pages if p.resolve() not in linked]
    assert not unlinked, f"docs pages the README does not link: {unlinked}"


def test_the_readme_stays_short() -> None:
    lines = README.read_text(encoding="utf-8").count("\n")
    assert lines <= README_MAX_LINES, f"README.md has {lines} lines: move sections to docs/"
