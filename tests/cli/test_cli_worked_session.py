"""The README's "A worked homing session" comes from its own steps (``support.worked_session``):
its prose, commands and comments are exactly the module's, and the steps run as printed, for
real (the service and the simulator as jobs, each command on a terminal), with the exit codes
and the results the section shows. ``make worked-session`` rewrites the section from a run."""

from __future__ import annotations

from pathlib import Path

from support.recipes import logical_lines, section_blocks
from support.worked_session import (
    HEADING,
    SECTION,
    Block,
    as_shown,
    render,
    run_session,
    section_text,
    shown_outputs,
    steps_of,
)

README = Path(__file__).resolve().parents[2] / "README.md"


def _commands(lang: str, text: str) -> list[str]:
    if lang == "sh":
        return logical_lines(text)
    return [line.removeprefix("$ ") for line in text.splitlines() if line.startswith("$ ")]


def test_the_readme_shows_the_sessions_commands_in_its_order() -> None:
    printed = [(b.lang, _commands(b.lang, b.text)) for b in section_blocks(README, HEADING)]
    ours = [
        (part.lang, [step.line() for step in part.steps])
        for part in SECTION
        if isinstance(part, Block)
    ]
    assert printed == ours


def test_the_readme_section_is_the_sessions_rendering() -> None:
    text = section_text(README.read_text(encoding="utf-8"))
    assert render(SECTION, shown_outputs(text)) == text  # prose, commands and notes as written


def test_terminal_output_is_kept_as_it_was_last_shown() -> None:
    raw = "waiting ...\r\x1b[Kvive1 homed  x 1\r\x1b[Kvive1 homed  x 2\r\n\r\n"
    assert as_shown(raw) == "vive1 homed  x 2"
    assert as_shown("{\r\n}\r\ntracker-homing: no\r\n") == "{\n}\ntracker-homing: no"


def test_the_session_runs_as_printed(tmp_path: Path) -> None:
    shown = run_session(tmp_path)  # every exit code and expected result checked on the way
    console_steps = [
        s for p in SECTION if isinstance(p, Block) and p.lang == "console" for s in p.steps
    ]
    assert len(shown) == len(console_steps) and len(steps_of(SECTION)) > len(console_steps)
    rendered = render(SECTION, shown)
    assert "homed yes, zeroed yes" in rendered and "(TRACKER_HOMING_CONNECT)" in rendered
    assert (tmp_path / "calibration" / "tracker" / "vive1.json").is_file()
