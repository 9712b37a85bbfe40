"""Commands as they arrive over the key space (contract §5), parsed into requests.

A ``get`` on ``{prefix}/{id}/cmd/<name>`` carries selector parameters (``samples``,
``timeout``, for verify ``point``, for teach ``at=X,Y,Z``, for fit ``drop``, for load
``revision``) and, for verify, may carry a JSON payload ``{"point": N}`` or
``{"expected": {"x", "y", "z"}}``, for teach ``{"at": {"x", "y", "z"}}`` (metres in F_c).
A ``put`` on the same key runs the command without a reply when its payload is a trigger:
empty, JSON ``true`` or ``1``; JSON ``false``, ``0`` or ``null`` is the falling edge of a
PLC-style boolean and is ignored; anything else is invalid and never executed. A verify put
may carry the point or expected payload itself, a teach put its ``at`` payload. Only puts
and gets are commands: any other sample kind (a Zenoh DELETE, a REST ``DELETE``) is ignored
and counted as ``not_put``.
"""

from __future__ import annotations

import math
import re
from typing import Any

import orjson

from ..contract.keys import COMMANDS
from ..contract.payloads import CommandFailure
from ..core.commands import CommandName, PutKind, Request
from ..core.homing import VerifyTarget, failure

_PARAMETERS: dict[str, frozenset[str]] = {
    "teach": frozenset({"samples", "timeout", "at"}),
    "zero": frozenset({"samples", "timeout"}),
    "verify": frozenset({"samples", "timeout", "point"}),
    "pivot": frozenset({"samples", "timeout"}),
    "fit": frozenset({"drop"}),
    "load": frozenset({"revision"}),
}
_MAX_REQUEST_PAYLOAD = 4096
_WHOLE_NUMBER = re.compile(r"[+-]?[0-9]{1,18}")
_DECIMAL_NUMBER = re.compile(
    r"[+-]?(?:[0-9]{1,40}(?:\.[0-9]{0,40})?|\.[0-9]{1,40})(?:[eE][+-]?[0-9]{1,4})?"
)
"""Parameter grammars: ASCII digits only. Python's ``int`` and ``float`` also take other
scripts' digits (``٣``), underscores, spaces, ``nan`` and ``inf``, and ``str.isdigit`` takes
``²``, which ``int`` then refuses: a parameter is a number only when it matches these."""


def query_parameters(text: str) -> dict[str, str]:
    """``key=value`` pairs of selector parameters, split on ``;`` (Zenoh) or ``&`` (URLs)."""
    pairs = (part.partition("=") for part in re.split(r"[;&]", text) if part)
    return {key: value for key, _, value in pairs}


def command_name(name: str) -> CommandName | None:
    """``name`` when it is a command of the contract, else None."""
    return name if name in COMMANDS else None  # type: ignore[return-value]


def parse_get(
    name: CommandName, parameters: dict[str, str], payload: bytes | None
) -> Request | CommandFailure:
    """The request of a ``get`` on ``cmd/<name>``, or a ``bad_request`` failure."""
    allowed = _PARAMETERS.get(name, frozenset())
    unknown = sorted(set(parameters) - allowed)
    if unknown:
        accepted = ", ".join(sorted(allowed)) or "none"
        return failure(
            name,
            "bad_request",
            f"unknown parameter(s) {', '.join(unknown)[:200]} for {name}; accepted: {accepted}",
        )
    samples_text, timeout_text = parameters.get("samples"), parameters.get("timeout")
    if samples_text is not None and not _WHOLE_NUMBER.fullmatch(samples_text):
        return failure(
            name,
            "bad_request",
            f"samples must be a whole number in ASCII digits, not {samples_text[:40]!r}",
        )
    if timeout_text is not None and not _DECIMAL_NUMBER.fullmatch(timeout_text):
        return failure(
            name,
            "bad_request",
            f"timeout must be a number of seconds in ASCII digits, not {timeout_text[:40]!r}",
        )
    samples = None if samples_text is None else int(samples_text)
    timeout = None if timeout_text is None else float(timeout_text)
    if name == "tool" and payload and payload.strip():
        return failure(
            "tool",
            "bad_request",
            'a get on cmd/tool only reads the tool; clear it with a put of {"clear": true} '
            "(a change, which read rights cannot make)",
        )
    if name in ("fit", "load"):
        return _numbered(name, parameters.get("drop" if name == "fit" else "revision"))
    if name == "teach" and ("at" in parameters or _has_payload(payload)):
        at_c = _teach_at(parameters.get("at"), payload)
        return (
            at_c if isinstance(at_c, CommandFailure) else Request(name, samples, timeout, at_c=at_c)
        )
    if name != "verify":
        return Request(name, samples, timeout)
    target = _verify_target(parameters.get("point"), payload)
    if isinstance(target, CommandFailure):
        return target
    return Request(name, samples, timeout, target)


def classify_put(payload: bytes) -> PutKind:
    """Whether a put's payload triggers its command (contract §5 trigger values)."""
    if not payload.strip():
        return "executed"
    try:
        value = orjson.loads(payload)
    except orjson.JSONDecodeError:
        return "invalid"
    if value is True or (type(value) is int and value == 1):
        return "executed"
    if value is False or value is None or (type(value) is int and value == 0):
        return "falling_edge"
    return "invalid"


def parse_put(name: CommandName, payload: bytes) -> Request | PutKind:
    """The request a put runs, or why it runs nothing (``falling_edge`` or ``invalid``).

    A verify put may carry ``{"point": N}`` or ``{"expected": {...}}`` instead of a trigger.
    """
    if name == "tool":  # only {"clear": true}: a trigger would read the tool to nobody
        return Request(name, clear_tool=True) if _is_clear(payload) else "invalid"
    if name == "verify" and payload.lstrip().startswith(b"{"):
        target = _verify_target(None, payload)
        return "invalid" if isinstance(target, CommandFailure) else Request(name, verify=target)
    if name == "teach" and payload.lstrip().startswith(b"{"):
        at_c = _teach_at(None, payload)
        return "invalid" if isinstance(at_c, CommandFailure) else Request(name, at_c=at_c)
    kind = classify_put(payload)
    if kind != "executed":
        return kind
    if name == "verify":
        return Request(name, verify=VerifyTarget())
    return Request(name)


def _is_clear(payload: bytes) -> bool:
    """True for the payload ``{"clear": true}``."""
    if len(payload) > _MAX_REQUEST_PAYLOAD:
        return False
    try:
        doc = orjson.loads(payload)
    except orjson.JSONDecodeError:
        return False
    return type(doc) is dict and doc == {"clear": True} and doc["clear"] is True


def _verify_target(point_text: str | None, payload: bytes | None) -> VerifyTarget | CommandFailure:
    """The point (parameter or payload) or the expected position (payload) of a verify."""
    doc: Any = None
    if payload and payload.strip():
        if len(payload) > _MAX_REQUEST_PAYLOAD:
            return _bad_verify(f"the payload is larger than {_MAX_REQUEST_PAYLOAD} bytes")
        try:
            doc = orjson.loads(payload)
        except orjson.JSONDecodeError:
            return _bad_verify("the payload is not JSON")
        if type(doc) is not dict or not set(doc) <= {"point", "expected"}:
            return _bad_verify('the payload must be {"point": N} or {"expected": {x, y, z}}')
    point: Any = doc.get("point") if doc else None
    if point_text is not None:
        if point is not None:
            return _bad_verify("give the point once, as a parameter or in the payload")
        point = int(point_text) if _WHOLE_NUMBER.fullmatch(point_text) else point_text
    expected = doc.get("expected") if doc else None
    if (point is None) == (expected is None):
        return _bad_verify("give a point (1, 2 or 3) or an expected position, not both")
    if point is not None:
        if type(point) is not int or point not in (1, 2, 3):
            return _bad_verify(f"point must be 1, 2 or 3, not {str(point)[:40]!r}")
        return VerifyTarget(point=point)  # type: ignore[arg-type]
    if type(expected) is not dict or set(expected) != {"x", "y", "z"}:
        return _bad_verify('expected must be {"x": .., "y": .., "z": ..} in metres')
    values = [expected[k] for k in ("x", "y", "z")]
    if not all(type(v) in (int, float) and math.isfinite(v) for v in values):
        return _bad_verify("expected must hold finite numbers [m]")
    x, y, z = (float(v) for v in values)
    return VerifyTarget(expected_c=(x, y, z))


def _bad_verify(why: str) -> CommandFailure:
    return failure("verify", "bad_request", f"verify: {why}")


def _has_payload(payload: bytes | None) -> bool:
    return payload is not None and bool(payload.strip())


def _numbered(name: CommandName, text: str | None) -> Request | CommandFailure:
    """fit (``drop``) or load (``revision``) with its number, when given: a whole number ≥ 1."""
    if text is None:
        return Request(name)
    what = "drop" if name == "fit" else "revision"
    if not _WHOLE_NUMBER.fullmatch(text) or int(text) < 1:
        return failure(
            name,
            "bad_request",
            f"{what} must be a whole number ≥ 1 in ASCII digits, not {text[:40]!r}",
        )
    number = int(text)
    return Request(name, drop=number) if name == "fit" else Request(name, revision=number)


def _teach_at(
    text: str | None, payload: bytes | None
) -> tuple[float, float, float] | CommandFailure:
    """The known position of a ``teach?at=X,Y,Z`` (or payload ``{"at": {x, y, z}}``) [m, F_c]."""
    values: list[Any]
    if text is not None:
        if _has_payload(payload):
            return _bad_teach("give the point once, as at=X,Y,Z or in the payload")
        parts = text.split(",")
        if len(parts) != 3 or not all(_DECIMAL_NUMBER.fullmatch(p) for p in parts):
            return _bad_teach(f"at must be X,Y,Z in metres (ASCII numbers), not {text[:60]!r}")
        values = [float(p) for p in parts]
    else:
        assert payload is not None
        if len(payload) > _MAX_REQUEST_PAYLOAD:
            return _bad_teach(f"the payload is larger than {_MAX_REQUEST_PAYLOAD} bytes")
        try:
            doc = orjson.loads(payload)
        except orjson.JSONDecodeError:
            return _bad_teach("the payload is not JSON")
        at = doc.get("at") if type(doc) is dict and set(doc) == {"at"} else None
        if type(at) is not dict or set(at) != {"x", "y", "z"}:
            return _bad_teach('the payload must be {"at": {"x": .., "y": .., "z": ..}} in metres')
        values = [at[k] for k in ("x", "y", "z")]
        if not all(type(v) in (int, float) for v in values):
            return _bad_teach("at must hold numbers [m]")
    if not all(math.isfinite(v) for v in values):
        return _bad_teach("at must hold finite numbers [m]")
    x, y, z = (float(v) for v in values)
    return (x, y, z)


def _bad_teach(why: str) -> CommandFailure:
    return failure("teach", "bad_request", f"teach: {why}")
