"""teach?at, fit?drop and load?revision as they arrive (contract §10)."""

from __future__ import annotations

import pytest

from tracker_homing.contract.payloads import CommandFailure
from tracker_homing.core.commands import Request
from tracker_homing.wire.requests import parse_get, parse_put


@pytest.mark.parametrize(
    ("parameters", "payload", "at"),
    [
        ({"at": "0.5,-0.25,1e-3"}, None, (0.5, -0.25, 0.001)),
        ({"at": "1,2,3"}, None, (1.0, 2.0, 3.0)),
        ({}, b'{"at": {"x": 0.1, "y": 0, "z": -2}}', (0.1, 0.0, -2.0)),
    ],
)
def test_teach_at_a_known_point(
    parameters: dict[str, str], payload: bytes | None, at: tuple[float, float, float]
) -> None:
    request = parse_get("teach", {**parameters, "samples": "20"}, payload)
    assert request == Request("teach", samples=20, at_c=at)


@pytest.mark.parametrize(
    ("parameters", "payload"),
    [
        ({"at": "1,2"}, None),
        ({"at": "1,2,3,4"}, None),
        ({"at": "1,2,nan"}, None),
        ({"at": "1,2,inf"}, None),
        ({"at": "1,2,٣"}, None),
        ({"at": "1,2,3"}, b'{"at": {"x": 1, "y": 2, "z": 3}}'),
        ({}, b'{"at": {"x": 1, "y": 2}}'),
        ({}, b'{"at": {"x": 1, "y": 2, "z": "3"}}'),
        ({}, b'{"at": {"x": 1, "y": 2, "z": true}}'),
        ({}, b'{"at": [1, 2, 3]}'),
        ({}, b'{"point": 1}'),
        ({}, b"not json"),
        ({}, b'{"at": {"x": 1e999, "y": 2, "z": 3}}'),
    ],
)
def test_a_bad_known_point_is_a_bad_request(
    parameters: dict[str, str], payload: bytes | None
) -> None:
    refused = parse_get("teach", parameters, payload)
    assert isinstance(refused, CommandFailure) and refused.error == "bad_request"
    assert refused.command == "teach" and refused.message.startswith("teach: ")


def test_a_plain_teach_has_no_known_point() -> None:
    assert parse_get("teach", {}, None) == Request("teach")
    assert parse_get("teach", {}, b"  ") == Request("teach")


def test_a_teach_put_may_carry_the_known_point() -> None:
    assert parse_put("teach", b'{"at": {"x": 1, "y": 2, "z": 3}}') == Request(
        "teach", at_c=(1.0, 2.0, 3.0)
    )
    assert parse_put("teach", b'{"at": {"x": 1}}') == "invalid"
    assert parse_put("fit", b"true") == Request("fit")


@pytest.mark.parametrize(
    ("name", "parameters", "expected"),
    [
        ("fit", {}, Request("fit")),
        ("fit", {"drop": "3"}, Request("fit", drop=3)),
        ("load", {}, Request("load")),
        ("load", {"revision": "12"}, Request("load", revision=12)),
    ],
)
def test_fit_drop_and_load_revision(
    name: str, parameters: dict[str, str], expected: Request
) -> None:
    assert parse_get(name, parameters, None) == expected  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("name", "parameters"),
    [
        ("fit", {"drop": "0"}),
        ("fit", {"drop": "x"}),
        ("fit", {"drop": "1.5"}),
        ("fit", {"samples": "3"}),
        ("load", {"revision": "-1"}),
        ("load", {"revision": ""}),
        ("load", {"drop": "1"}),
    ],
)
def test_bad_numbers_are_bad_requests(name: str, parameters: dict[str, str]) -> None:
    refused = parse_get(name, parameters, None)  # type: ignore[arg-type]
    assert isinstance(refused, CommandFailure) and refused.error == "bad_request", refused
