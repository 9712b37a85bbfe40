"""`teach --at`, `fit`, `history` and `load --revision` on the command line: a mistake is one
line and exit 2; nobody answering is exit 3 (the replies themselves: tests/service)."""

from __future__ import annotations

import pytest

from support.cli import assert_clean_error, run
from support.sessions import free_port

USAGE_CASES: list[tuple[list[str], str]] = [
    (["teach", "--at", "1", "2"], "--at"),
    (["teach", "--at", "1", "2", "nan"], "must be finite"),
    (["fit", "--drop", "0"], "must be >= 1"),
    (["fit", "--drop", "33"], "must be <= 32"),
    (["fit", "--drop", "x"], "must be a whole number"),
    (["load", "--revision", "0"], "must be >= 1"),
    (["load", "--revision", "1.5"], "must be a whole number"),
    (["history", "--revision", "1"], "unrecognized arguments"),
]


@pytest.mark.parametrize(("argv", "words"), USAGE_CASES, ids=[" ".join(a) for a, _ in USAGE_CASES])
def test_mistakes_are_one_line_and_exit_2(argv: list[str], words: str) -> None:
    code, stdout, stderr, _ = run(*argv)
    assert code == 2, (code, stdout, stderr)
    assert stdout == ""
    assert_clean_error(stderr)
    assert words in stderr, stderr


@pytest.mark.parametrize("argv", [["history"], ["fit"], ["load", "--revision", "2"]])
def test_nobody_answering_is_exit_3(argv: list[str]) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    code, stdout, stderr, _ = run(*argv, "--connect", endpoint, "--timeout", "1")
    assert code == 3, (code, stdout, stderr)
    assert_clean_error(stderr)
