"""Commands as they arrive: put trigger values, get parameters, verify payloads (contract §5)."""

from __future__ import annotations

import pytest

from tracker_homing.contract.payloads import CommandFailure
from tracker_homing.core.homing import VerifyTarget
from tracker_homing.core.requests import (
    Request,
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
