"""Every query gets a reply within its timeout, whatever its parameters and payload (issue 19).

One real service, homed from a simulated tracker, answers hypothesis-drawn queries on
``cmd/{teach,zero,verify,cancel,load,export,pivot,tool}``, ``status`` and ``calibration``:
parameters with huge numbers, digits of other scripts (``²``, ``٣``), negative zero, NaN
spelled out, underscores; payloads with huge or odd numbers, wrong types, deep nesting. Each
query gets exactly one reply within its timeout; a window the service legitimately started and
still averages (``samples=5000``) answers ``cancelled`` to the ``cancel`` sent after it. No reply is
``internal``, and the service logs no traceback.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import orjson
import pytest
import zenoh
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from support.fuzz import ANY_JSON
from support.robust import assert_no_tracebacks
from support.service import Cell, run_cli, served

QUERY_TIMEOUT_S = 10.0
STARTED_S = 1.0
"""A query still unanswered after this long is checked for a window in progress."""
COMMANDS = [
    "teach",
    "zero",
    "verify",
    "verify",
    "verify",
    "cancel",
    "load",
    "export",
    "pivot",
    "tool",
]
DOCUMENTS = ["status", "calibration"]

ODD_VALUES = st.one_of(
    st.sampled_from(
        ["1", "2", "3", "5", "0.5", "1e306", "1e308", "-1e308", "1e-400", "1e400", "5e-324",
         "-0", "-0.0", "+0", "0", "nan", "NaN", "-nan", "inf", "-Infinity", "²", "٣", "３",
         "¹²", "1_0", " 5", "5 ", "0x10", "9" * 40, "1.", ".5", "-", "e5", "", "5000"]
    ),
    st.text(alphabet=st.characters(codec="utf-8", exclude_characters=";&=#"), max_size=6),
)  # fmt: skip
PARAMETERS = st.one_of(
    st.lists(
        st.tuples(
            st.sampled_from(["samples", "timeout", "point", "point", "format", "inverse", "x"]),
            ODD_VALUES,
        ),
        max_size=3,
    ).map(lambda pairs: ";".join(f"{k}={v}" for k, v in pairs)),
    st.sampled_from(
        [
            "",
            "samples=5000",
            "samples=3;timeout=0.001",
            "point=1",
            "point=3",
            "format=kuka",
            "format=json;inverse=true",
            "format=urdf;inverse=²",
        ]
    ),
)
NUMBERS: st.SearchStrategy[Any] = st.one_of(
    st.sampled_from([1e306, -1e306, 1e308, -1.7976931348623157e308, 5e-324, -0.0, 3.5e7, 3.4e7]),
    st.floats(allow_nan=False, allow_infinity=False),
    st.integers(-(2**70), 2**70),
    st.sampled_from(["NaN", "1e306", True, None, [], {}]),
)
EXPECTED = st.fixed_dictionaries({"x": NUMBERS, "y": NUMBERS, "z": NUMBERS}).map(
    lambda e: {"expected": e}
)
POINTS = st.one_of(st.integers(-(2**64), 2**64), NUMBERS).map(lambda p: {"point": p})
NESTED = st.integers(1, 3000).map(lambda depth: "[" * depth + "]" * depth)
PAYLOADS = st.one_of(
    st.none(),
    EXPECTED.map(json.dumps),
    EXPECTED.map(json.dumps),
    POINTS.map(json.dumps),
    ANY_JSON.map(json.dumps),
    NESTED,
    st.sampled_from(
        [
            '{"expected": {"x": NaN, "y": 0, "z": 0}}',
            '{"point": 1e999}',
            '{"expected": {"x": 0.1, "y": 0.2, "z": -0.0}}',
        ]
    ),
).map(lambda text: None if text is None else text.encode())


@dataclass
class Asked:
    """The replies to one query, collected on a thread of their own."""

    replies: list[tuple[bool, Any]] = field(default_factory=list)
    done: threading.Event = field(default_factory=threading.Event)


def ask(session: zenoh.Session, selector: str, payload: bytes | None) -> Asked:
    """Sends a get; its replies arrive in the result's ``replies``, ``done`` when it ends."""
    asked = Asked()
    kwargs: dict[str, Any] = {} if payload is None else {"payload": payload}

    def run() -> None:
        try:
            for reply in session.get(
                selector,
                timeout=QUERY_TIMEOUT_S,
                consolidation=zenoh.ConsolidationMode.NONE,
                **kwargs,
            ):
                sample = reply.ok if reply.ok is not None else reply.err
                assert sample is not None
                asked.replies.append(
                    (reply.ok is not None, orjson.loads(sample.payload.to_bytes()))
                )
        finally:
            asked.done.set()

    threading.Thread(target=run, daemon=True).start()
    return asked


@pytest.fixture(scope="module")
def cell(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Cell]:
    folder: Path = tmp_path_factory.mktemp("replies")
    args = [
        "--avg-samples",
        "5",
        "--pivot-samples",
        "10",
        "--avg-timeout-s",
        "2",
        "--loss-timeout-s",
        "5",
    ]
    with served(folder, args) as homed_cell:
        homed_cell.home()
        yield homed_cell
        assert_no_tracebacks(homed_cell.service)


def _answered(cell: Cell, name: str, parameters: str, payload: bytes | None) -> tuple[bool, Any]:
    """The one reply to ``name?parameters`` with ``payload``, within the query's timeout."""
    leaf = name if name in DOCUMENTS else f"cmd/{name}"
    selector = f"tracker/vive1/{leaf}" + (f"?{parameters}" if parameters else "")
    started = time.monotonic()
    asked = ask(cell.session, selector, payload)
    if not asked.done.wait(STARTED_S):
        # Legitimately long (e.g. samples=5000): the service shows it averaging; cancel ends it.
        pending = cell.status()["pending"]
        assert pending is not None, f"{selector!r}: no reply after {STARTED_S} s, nothing pending"
        event("cancelled a window in progress")
        ok, cancelled = cell.command("cancel")
        assert ok and cancelled["cancelled"], cancelled
    assert asked.done.wait(QUERY_TIMEOUT_S + 1.0), f"{selector!r}: no end to the query"
    assert time.monotonic() - started < QUERY_TIMEOUT_S, f"{selector!r}: reply too late"
    assert len(asked.replies) == 1, (selector, payload, asked.replies)
    return asked.replies[0]


@settings(
    max_examples=150,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
@given(st.sampled_from(COMMANDS + DOCUMENTS), PARAMETERS, PAYLOADS)
def test_every_query_gets_one_reply_whatever_its_payload(
    cell: Cell, name: str, parameters: str, payload: bytes | None
) -> None:
    ok, doc = _answered(cell, name, parameters, payload)
    event("ok" if ok else doc["error"])
    if name in DOCUMENTS:
        assert ok and isinstance(doc, dict) and doc["tracker"] == "vive1", doc
        return
    assert doc["command"] == name, doc
    if not ok:
        assert doc["error"] != "internal", (parameters, payload, doc)
        assert isinstance(doc["message"], str) and len(doc["message"]) > 10, doc


@pytest.mark.parametrize(
    ("name", "parameters", "payload", "says"),
    [
        ("verify", "", b'{"expected": {"x": 1e306, "y": 0, "z": 0}}', "no homed point is farther"),
        ("verify", "", b'{"expected": {"x": 0, "y": -1e308, "z": 0}}', "no homed point is farther"),
        ("verify", "point=²", None, "point must be 1, 2 or 3"),
        ("verify", "point=٣", None, "point must be 1, 2 or 3"),
        ("teach", "samples=٣", None, "ASCII digits"),
        ("zero", "timeout=nan", None, "ASCII digits"),
        ("zero", "timeout=1e400", None, "timeout must be > 0"),
        ("teach", "samples=-0", None, "samples must be 1"),
        ("verify", "", b"[" * 1500 + b"]" * 1500, "not JSON"),  # deeper than orjson's 1024
    ],
)
def test_odd_numbers_are_refused_with_a_sentence(
    cell: Cell, name: str, parameters: str, payload: bytes | None, says: str
) -> None:
    """Issue 19 defect 4: numbers that pass a finite check but overflow what is derived
    from them, and digits that ``str.isdigit`` takes, are ``bad_request`` at once."""
    ok, doc = _answered(cell, name, parameters, payload)
    assert not ok and doc["error"] == "bad_request" and says in doc["message"], doc


def test_the_cli_verify_of_a_huge_expected_point_is_refused_at_once(cell: Cell) -> None:
    """``verify --expected 1e306 0 0`` used to wait 12 s and exit 3 ("is a service
    running?"); it is refused (exit 1) with the service's sentence."""
    started = time.monotonic()
    code, _out, err = cell.cli("verify", "--expected", "1e306", "0", "0")
    assert code == 1, err
    assert "no homed point is farther from P1" in err and len(err.strip().splitlines()) == 1
    assert time.monotonic() - started < 8.0
    code, _out, err = run_cli(*cell.cli_args("verify", "--point", "2"))
    assert code in (0, 1) and "internal" not in err, err
