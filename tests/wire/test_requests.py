"""Commands as they arrive: put trigger values, get parameters, verify payloads (contract §5)."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from support.cells import P1_C, R_P1, WORLD, Cell, still
from support.strategies import PROPERTY_SETTINGS
from tracker_homing.contract.calibration import CalibrationState
from tracker_homing.contract.params import HomingParams
from tracker_homing.contract.payloads import CommandFailure
from tracker_homing.core.commands import Request
from tracker_homing.core.homing import Proposal, TrackerHoming, VerifyTarget
from tracker_homing.wire.requests import (
    classify_put,
    command_name,
    parse_get,
    parse_put,
    query_parameters,
)

# The contract's table: what a put payload does. Everything not listed as a trigger or a
# falling edge is invalid and never runs.
TRIGGERS = [b"", b"  ", b"\n", b"true", b" true ", b"1", b"1\n"]
FALLING_EDGES = [b"false", b"0", b"null", b" false", b"-0"]
INVALID = [
    b"\x00",
    b"FALSE",
    b"False",
    b"True",
    b"TRUE",
    b"NULL",
    b"None",
    b'"true"',
    b'"1"',
    b"1.0",
    b"0.0",
    b"2",
    b"-1",
    b"[]",
    b"{}",
    b"[true]",
    b"yes",
    b"on",
    b"\xff\xfe",
    b"tru",
    b"1e0",
]


@pytest.mark.parametrize("payload", TRIGGERS)
def test_trigger_values_run_the_command(payload: bytes) -> None:
    assert classify_put(payload) == "executed"
    assert parse_put("reset", payload) == Request("reset")


@pytest.mark.parametrize("payload", FALLING_EDGES)
def test_falling_edges_are_ignored(payload: bytes) -> None:
    assert classify_put(payload) == "falling_edge"
    assert parse_put("teach", payload) == "falling_edge"


@pytest.mark.parametrize("payload", INVALID)
def test_anything_else_is_invalid_and_never_runs(payload: bytes) -> None:
    assert classify_put(payload) == "invalid"
    assert parse_put("reset", payload) == "invalid"


def test_a_verify_put_may_carry_its_target() -> None:
    assert parse_put("verify", b'{"point": 2}') == Request("verify", verify=VerifyTarget(point=2))
    expected = parse_put("verify", b'{"expected": {"x": 0.1, "y": -2, "z": 0}}')
    assert expected == Request("verify", verify=VerifyTarget(expected_c=(0.1, -2.0, 0.0)))
    assert parse_put("verify", b'{"point": 4}') == "invalid"
    assert parse_put("verify", b"true") == Request("verify", verify=VerifyTarget())


def test_query_parameters_split_on_semicolons_and_ampersands() -> None:
    assert query_parameters("samples=20;timeout=5") == {"samples": "20", "timeout": "5"}
    assert query_parameters("samples=20&timeout=5") == {"samples": "20", "timeout": "5"}
    assert query_parameters("") == {}
    assert query_parameters("flag") == {"flag": ""}


def test_command_names_are_the_contract_s() -> None:
    for name in ("teach", "zero", "reset", "load", "cancel", "verify"):
        assert command_name(name) == name
    for name in ("Teach", "home", "", "teach ", "status"):
        assert command_name(name) is None


def test_get_parameters() -> None:
    assert parse_get("teach", {"samples": "20", "timeout": "2.5"}, None) == Request(
        "teach", 20, 2.5
    )
    assert parse_get("cancel", {}, None) == Request("cancel")
    assert parse_get("verify", {"point": "3"}, None) == Request(
        "verify", verify=VerifyTarget(point=3)
    )
    assert parse_get("verify", {}, b'{"point": 1}') == Request(
        "verify", verify=VerifyTarget(point=1)
    )


@pytest.mark.parametrize(
    ("name", "parameters", "payload", "why"),
    [
        ("reset", {"samples": "3"}, None, "unknown parameter"),
        ("teach", {"point": "1"}, None, "unknown parameter"),
        ("teach", {"samples": "many"}, None, "whole number"),
        ("zero", {"timeout": "soon"}, None, "number of seconds"),
        ("verify", {}, None, "a point"),
        ("verify", {"point": "4"}, None, "1, 2 or 3"),
        ("verify", {"point": "x"}, None, "1, 2 or 3"),
        ("verify", {"point": "1"}, b'{"point": 1}', "once"),
        ("verify", {}, b'{"point": 1, "expected": {"x": 0, "y": 0, "z": 0}}', "not both"),
        ("verify", {}, b'{"point": true}', "1, 2 or 3"),
        ("verify", {}, b'{"expected": {"x": 0, "y": 0}}', "metres"),
        ("verify", {}, b'{"expected": {"x": "0", "y": 0, "z": 0}}', "finite numbers"),
        ("verify", {}, b'{"expected": {"x": 1e999, "y": 0, "z": 0}}', "not JSON"),
        ("verify", {}, b"[1]", '{"point": N}'),
        ("verify", {}, b"nope", "not JSON"),
        # Digits that str.isdigit() or int() take but the grammar is ASCII (issue 19).
        ("verify", {"point": "²"}, None, "1, 2 or 3"),
        ("verify", {"point": "٣"}, None, "1, 2 or 3"),
        ("verify", {"point": "1_0"}, None, "1, 2 or 3"),
        ("teach", {"samples": "٣"}, None, "ASCII digits"),
        ("teach", {"samples": "²"}, None, "ASCII digits"),
        ("teach", {"samples": "1_0"}, None, "ASCII digits"),
        ("teach", {"samples": " 5"}, None, "ASCII digits"),
        ("teach", {"samples": "9" * 40}, None, "ASCII digits"),
        ("zero", {"timeout": "١"}, None, "ASCII digits"),
        ("zero", {"timeout": "nan"}, None, "ASCII digits"),
        ("zero", {"timeout": "-inf"}, None, "ASCII digits"),
        ("zero", {"timeout": "1_0"}, None, "ASCII digits"),
        ("verify", {}, b'{"point": 1.0}', "1, 2 or 3"),
        ("verify", {}, b'{"expected": {"x": NaN, "y": 0, "z": 0}}', "not JSON"),
        ("verify", {}, b'{"expected": {"x": 1e400, "y": 0, "z": 0}}', "not JSON"),
        ("verify", {}, b'{"expected": {"x": true, "y": 0, "z": 0}}', "finite numbers"),
        ("verify", {}, b"[" * 2000 + b"]" * 2000, "not JSON"),
        ("verify", {}, b" " * 5000 + b"{}", "larger than"),
    ],
)
def test_bad_requests(
    name: str, parameters: dict[str, str], payload: bytes | None, why: str
) -> None:
    result = parse_get(name, parameters, payload)  # type: ignore[arg-type]
    assert isinstance(result, CommandFailure)
    assert result.error == "bad_request" and result.command == name
    assert why in result.message, result.message


def test_numbers_in_ascii_digits_are_taken() -> None:
    assert parse_get("teach", {"samples": "+7", "timeout": "1e1"}, None) == Request(
        "teach", 7, 10.0
    )
    assert parse_get("zero", {"timeout": ".5"}, None) == Request("zero", None, 0.5)
    assert parse_get("zero", {"timeout": "-0"}, None) == Request("zero", None, -0.0)
    assert parse_get("verify", {"point": "02"}, None) == Request(
        "verify", verify=VerifyTarget(point=2)
    )


def _homed_state() -> CalibrationState:
    cell = Cell()
    cell.home()
    return cell.th.state


HOMED = _homed_state()
ODD_TEXT = st.one_of(
    st.text(max_size=12),
    st.sampled_from(["²", "٣", "１", "-0", "+0", "0x10", "1e308", "1e-400", "NaN", "Infinity",
                     "9" * 30, "1.", ".", "-", "e5", "1e", "1__0", "\u0033"]),
)  # fmt: skip
JSON_ODDITIES = st.sampled_from(
    [
        b'{"expected": {"x": 1e306, "y": 0, "z": 0}}',
        b'{"expected": {"x": 1e308, "y": -1e308, "z": 1e308}}',
        b'{"expected": {"x": -0.0, "y": -0.0, "z": -0.0}}',
        b'{"expected": {"x": 5e-324, "y": 0, "z": 0}}',
        b'{"expected": {"x": 18446744073709551616, "y": 0, "z": 0}}',
        b'{"expected": {"x": "NaN", "y": 0, "z": 0}}',
        b'{"expected": [0, 0, 0]}',
        b'{"point": "2"}',
        b'{"point": -0}',
        b'{"point": 3.0}',
        b'{"point": 9223372036854775807}',
        b'{"point": {"point": 1}}',
        b'{"a": ' * 300 + b"1" + b"}" * 300,
    ]
)


QUERY_PARAMETERS = st.dictionaries(
    st.sampled_from(["samples", "timeout", "point", "point", "x"]), ODD_TEXT, max_size=3
)


@PROPERTY_SETTINGS
@given(
    st.sampled_from(["teach", "zero", "verify", "verify", "reset", "load", "cancel"]),
    QUERY_PARAMETERS,
    st.one_of(st.none(), st.binary(max_size=40), JSON_ODDITIES),
)
def test_any_query_gets_a_result_without_raising(
    name: str, parameters: dict[str, str], payload: bytes | None
) -> None:
    """Whatever the parameters and payload, a get parses to a request or a ``bad_request``;
    a started window ends with a result that is not ``internal``. Nothing raises, so the
    adapter always has something to reply."""
    request = parse_get(name, parameters, payload)  # type: ignore[arg-type]
    if isinstance(request, CommandFailure):
        assert request.error == "bad_request" and request.message
        return
    homing = TrackerHoming(HomingParams(avg_samples=4))
    assert homing.load(HOMED).ok
    if request.verify is not None:
        refusal = homing.start_verify(0.0, request.verify, request.samples, request.timeout_s)
    elif request.name in ("teach", "zero"):
        start = homing.start_teach if request.name == "teach" else homing.start_zero
        refusal = start(0.0, request.samples, request.timeout_s)
    else:
        return
    if refusal is not None:
        assert refusal.error == "bad_request" and refusal.message
        return
    pending = homing.pending
    assert pending is not None and pending.target >= 1
    assert request.timeout_s is None or (
        math.isfinite(request.timeout_s) and 0.0 < request.timeout_s <= 3600.0
    )
    if pending.target > 64:
        return
    finished = None
    for s in still(WORLD, P1_C, R_P1, n=pending.target):
        _pose, finished = homing.feed(s, 0.0)
    assert finished is not None
    if isinstance(finished, Proposal):
        return
    assert finished.ok or finished.error != "internal", finished


# --- the tool tip (contract §10) ---------------------------------------------------------------


@pytest.mark.parametrize("payload", TRIGGERS)
def test_a_pivot_put_is_a_trigger_like_the_others(payload: bytes) -> None:
    assert parse_put("pivot", payload) == Request("pivot")


def test_a_pivot_get_takes_samples_and_timeout_only() -> None:
    assert parse_get("pivot", {"samples": "50", "timeout": "30"}, None) == Request(
        "pivot", 50, 30.0
    )
    refused = parse_get("pivot", {"point": "1"}, None)
    assert isinstance(refused, CommandFailure) and refused.error == "bad_request"


@pytest.mark.parametrize(
    ("payload", "expected"),
    [
        (b'{"clear": true}', Request("tool", clear_tool=True)),
        (b' {"clear" : true} ', Request("tool", clear_tool=True)),
        (b"", "invalid"),  # a trigger would read the tool to nobody
        (b"true", "invalid"),
        (b'{"clear": 1}', "invalid"),
        (b'{"clear": false}', "invalid"),
        (b'{"clear": true, "x": 1}', "invalid"),
        (b"{not json", "invalid"),
    ],
)
def test_only_a_put_of_clear_true_clears_the_tool(payload: bytes, expected: object) -> None:
    assert parse_put("tool", payload) == expected


def test_a_tool_get_reads_and_refuses_a_payload() -> None:
    assert parse_get("tool", {}, None) == Request("tool")
    assert parse_get("tool", {}, b"  ") == Request("tool")
    refused = parse_get("tool", {}, b'{"clear": true}')
    assert isinstance(refused, CommandFailure) and refused.error == "bad_request"
    assert "put" in refused.message
