"""The fenced code blocks of a Markdown section, for tests that run documentation verbatim.

A recipe is a fenced block right below a marker line ``<!-- recipe: NAME -->`` (GitHub does
not render the comment). A shell recipe is read as logical lines (a line ending in ``\\``
goes on on the next one; blank and comment-only lines are skipped): variable assignments
(``NAME=...``, ``export NAME=...``) set up, every other line is one command.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

MARKER = re.compile(r"^<!-- recipe: ([a-z0-9][a-z0-9-]*) -->$")
FENCE = re.compile(r"^(`{3,}|~{3,})\s*([\w+-]*)")
HEADING = re.compile(r"^(#{1,6}) ")
ASSIGNMENT = re.compile(r"^(export\s+)?[A-Za-z_][A-Za-z0-9_]*=")


@dataclass(frozen=True)
class Block:
    """A fenced block: where it starts, its info string, its text as in the file, its marker."""

    path: Path
    line: int
    """1-based line of the opening fence."""
    lang: str
    text: str
    """The lines between the fences, each with its newline."""
    recipe: str | None
    """The marker's NAME on the line above the fence, or None."""

    def where(self) -> str:
        """``README.md:123``."""
        return f"{self.path.name}:{self.line}"


def section_blocks(path: Path, heading: str) -> list[Block]:
    """The fenced blocks of the section titled ``heading`` (e.g. ``## Use from any language``)
    up to the next heading of the same or a higher level; [] when the file has no such section.
    """
    lines = path.read_text(encoding="utf-8").splitlines(keepends=True)
    level = len(heading) - len(heading.lstrip("#"))
    blocks: list[Block] = []
    inside = False
    fence: str | None = None
    start = 0
    body: list[str] = []
    lang = ""
    for number, line in enumerate(lines, start=1):
        bare = line.rstrip("\n")
        if fence is not None:  # within a block: only its closing fence matters
            if bare.strip() != fence:
                body.append(line)
                continue
            if inside:
                marker = MARKER.match(lines[start - 2].strip()) if start >= 2 else None
                recipe = marker.group(1) if marker else None
                blocks.append(Block(path, start, lang, "".join(body), recipe))
            fence = None
            continue
        heading_match = HEADING.match(bare)
        if heading_match:
            if inside and len(heading_match.group(1)) <= level:
                break
            inside = inside or bare == heading
            continue
        opening = FENCE.match(bare.strip())
        if opening:
            fence, lang, start, body = opening.group(1), opening.group(2), number, []
    return blocks


def logical_lines(text: str) -> list[str]:
    """Shell text as logical lines: continuations joined (the ``\\``-newline pairs removed, as
    the shell does), blank and comment-only lines dropped."""
    joined = re.sub(r"\\\n", "", text)
    return [
        line for line in joined.splitlines() if line.strip() and not line.lstrip().startswith("#")
    ]


@dataclass(frozen=True)
class ShellRecipe:
    """A shell recipe split into its setup (assignments) and its commands."""

    setup: tuple[str, ...]
    commands: tuple[str, ...]

    @classmethod
    def parse(cls, text: str) -> ShellRecipe:
        """Splits ``text`` (a block's text)."""
        lines = logical_lines(text)
        setup = tuple(line for line in lines if ASSIGNMENT.match(line))
        commands = tuple(line for line in lines if not ASSIGNMENT.match(line))
        return cls(setup, commands)

    def find(self, fragment: str) -> str:
        """The one command that contains ``fragment``."""
        found = [c for c in self.commands if fragment in c]
        if len(found) != 1:
            raise AssertionError(f"{len(found)} commands contain {fragment!r}: {self.commands}")
        return found[0]
