"""Running documentation verbatim: the fenced blocks of a Markdown section, and shell recipes.

A section is found by its title in the README or a page of docs/ (:func:`find_blocks`), so the
tests follow the text when it moves from one page to another.

A recipe is a fenced block right below a marker line ``<!-- recipe: NAME -->`` (GitHub does
not render the comment). A shell recipe is read as logical lines, each kept verbatim (a line
ending in ``\\`` goes on on the next one; blank and comment-only lines are skipped): variable
assignments (``NAME=...``, ``export NAME=...``) set up, every other line is one command. A
command runs as the text of a prelude recipe, the assignments and the command, as printed.
"""

from __future__ import annotations

import os
import queue
import re
import signal
import subprocess
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path

COMMAND_TIMEOUT_S = 60.0
"""A recipe command that has not finished by then has failed (they take < 2 s when warm)."""

MARKER = re.compile(r"^<!-- recipe: ([a-z0-9][a-z0-9-]*) -->$")
FENCE = re.compile(r"^(`{3,}|~{3,})\s*([\w+-]*)")
HEADING = re.compile(r"^(#{1,6}) ")
ASSIGNMENT = re.compile(r"^(export\s+)?[A-Za-z_][A-Za-z0-9_]*=")
REPO = Path(__file__).resolve().parents[2]
README = REPO / "README.md"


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


@dataclass(frozen=True)
class Heading:
    """A Markdown heading (a ``#`` line outside every fenced block)."""

    line: int
    level: int
    title: str
    """The text after the ``#``s: ``Use from any language``."""


def outline(path: Path) -> list[Heading | Block]:
    """The headings and fenced blocks of a Markdown file, in their order."""
    lines = path.read_text(encoding="utf-8").splitlines(keepends=True)
    items: list[Heading | Block] = []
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
            marker = MARKER.match(lines[start - 2].strip()) if start >= 2 else None
            recipe = marker.group(1) if marker else None
            items.append(Block(path, start, lang, "".join(body), recipe))
            fence = None
            continue
        heading_match = HEADING.match(bare)
        if heading_match:
            level = len(heading_match.group(1))
            items.append(Heading(number, level, bare[heading_match.end() :].strip()))
            continue
        opening = FENCE.match(bare.strip())
        if opening:
            fence, lang, start, body = opening.group(1), opening.group(2), number, []
    return items


def section_blocks(path: Path, heading: str) -> list[Block]:
    """The fenced blocks of the section titled ``heading`` (e.g. ``## Use from any language``)
    up to the next heading of the same or a higher level; [] when the file has no such section.
    """
    level = len(heading) - len(heading.lstrip("#"))
    title = heading[level:].strip()
    blocks: list[Block] = []
    inside = False
    for item in outline(path):
        if isinstance(item, Heading):
            if inside and item.level <= level:
                break
            inside = inside or (item.level == level and item.title == title)
        elif inside:
            blocks.append(item)
    return blocks


def doc_pages() -> list[Path]:
    """The user documentation: README.md and the pages of docs/."""
    return [README, *sorted((REPO / "docs").glob("*.md"))]


def find_section(title: str) -> tuple[Path, str]:
    """The page (of :func:`doc_pages`) and the heading line (``# Configuration``) of the one
    section titled ``title``, whatever its level: a test that reads documented text finds it
    wherever the text moves."""
    found = [
        (page, "#" * item.level + " " + item.title)
        for page in doc_pages()
        for item in outline(page)
        if isinstance(item, Heading) and item.title == title
    ]
    if len(found) != 1:
        raise AssertionError(f"{len(found)} sections titled {title!r} in the docs: {found}")
    return found[0]


def find_blocks(title: str) -> list[Block]:
    """The fenced blocks of the one documented section titled ``title``
    (:func:`find_section`)."""
    return section_blocks(*find_section(title))


def logical_lines(text: str) -> list[str]:
    """Shell text as logical lines, each verbatim: a line ending in ``\\`` and the lines it
    continues form one (newlines kept); blank and comment-only lines are dropped."""
    lines: list[str] = []
    pending: list[str] = []
    for line in text.splitlines():
        pending.append(line)
        if line.endswith("\\"):
            continue
        logical, pending = "\n".join(pending), []
        if logical.strip() and not logical.lstrip().startswith("#"):
            lines.append(logical)
    if pending:
        raise ValueError(f"the last line continues into nothing: {pending[-1]!r}")
    return lines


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


class Stream:
    """A streaming command (its process group), its stdout lines collected by a thread."""

    def __init__(self, script: str, env: Mapping[str, str], cwd: Path) -> None:
        self.proc = subprocess.Popen(
            ["bash", "-eu", "-o", "pipefail", "-c", script],
            cwd=cwd,
            env=dict(env),
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            start_new_session=True,
        )
        self.lines: queue.Queue[str | None] = queue.Queue()
        self.stderr: list[str] = []
        threading.Thread(target=self._read_stdout, daemon=True).start()
        threading.Thread(target=self._read_stderr, daemon=True).start()

    def _read_stdout(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.put(line.rstrip("\n"))
        self.lines.put(None)

    def _read_stderr(self) -> None:
        assert self.proc.stderr is not None
        self.stderr.extend(self.proc.stderr)

    def take(self, count: int, keep: Callable[[str], bool], timeout_s: float = 15.0) -> list[str]:
        """The first ``count`` stdout lines that ``keep`` accepts."""
        deadline = time.monotonic() + timeout_s
        kept: list[str] = []
        while len(kept) < count:
            remaining = deadline - time.monotonic()
            try:
                line = self.lines.get(timeout=max(remaining, 0.0))
            except queue.Empty:
                line = None
            if line is None:
                state = "still running" if self.proc.poll() is None else "exited"
                raise AssertionError(
                    f"{len(kept)} of {count} lines within {timeout_s:g} s ({state}); "
                    f"stderr: {''.join(self.stderr)[-2000:]}"
                )
            if keep(line):
                kept.append(line)
        return kept

    def close(self) -> None:
        """Ctrl-C to the process group, as a person would; SIGKILL if that is not enough."""
        for sig in (signal.SIGINT, signal.SIGKILL):
            if self.proc.poll() is not None:
                break
            os.killpg(self.proc.pid, sig)
            try:
                self.proc.wait(5.0)
            except subprocess.TimeoutExpired:
                continue
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(5.0)

    def __enter__(self) -> Stream:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class Shell:
    """Runs the commands of one shell recipe, each found by a fragment of its text, as
    ``bash -c`` of ``prelude`` (a recipe every shell recipe relies on), the recipe's assignments
    and the command, all as printed, in ``cwd``; remembers which ran (:meth:`assert_all_ran`)."""

    def __init__(self, block: Block, prelude: Block, env: Mapping[str, str], cwd: Path) -> None:
        self.name = block.recipe
        self.recipe = ShellRecipe.parse(block.text)
        self.prelude = prelude.text
        self.env = env
        self.cwd = cwd
        self.ran: set[str] = set()

    def script(self, fragment: str) -> str:
        """The endpoints recipe, this recipe's assignments and the command with ``fragment``."""
        command = self.recipe.find(fragment)
        self.ran.add(command)
        return "\n".join([self.prelude.rstrip("\n"), *self.recipe.setup, command]) + "\n"

    def run(
        self, fragment: str, expect_rc: int = 0, timeout_s: float = COMMAND_TIMEOUT_S
    ) -> subprocess.CompletedProcess[str]:
        """Runs the command; asserts its exit code."""
        script = self.script(fragment)
        try:
            done = subprocess.run(
                ["bash", "-eu", "-o", "pipefail", "-c", script],
                cwd=self.cwd,
                env=dict(self.env),
                stdin=subprocess.DEVNULL,
                capture_output=True,
                text=True,
                timeout=timeout_s,
                check=False,
            )
        except subprocess.TimeoutExpired as exc:
            stderr = exc.stderr.decode(errors="replace") if isinstance(exc.stderr, bytes) else ""
            raise AssertionError(
                f"{self.recipe.find(fragment)!r} still running after {timeout_s:g} s; "
                f"stderr:\n{stderr[-2000:]}"
            ) from None
        assert done.returncode == expect_rc, (
            f"{self.recipe.find(fragment)!r} exited {done.returncode}:\n"
            f"{done.stdout}\n{done.stderr}"
        )
        return done

    def stream(self, fragment: str) -> Stream:
        """Starts a command that runs until interrupted."""
        return Stream(self.script(fragment), self.env, self.cwd)

    def assert_all_ran(self) -> None:
        """Every command of the recipe has been run and checked."""
        missed = [c for c in self.recipe.commands if c not in self.ran]
        assert not missed, f"commands of recipe {self.name!r} that no test runs: {missed}"
