"""Reading the wire's JSON with the contract's models: the one typed reading of the wire.

The models of what the service sends are closed (``extra="forbid"``): the service cannot put
a field into a payload that its model lacks, and the schemas in ``schemas/`` say
``additionalProperties: false``. A *reader* (the client, the console, the command line) is
lenient instead: it ignores the fields it does not know, so that an older reader accepts a
newer service; a field it needs that is missing or malformed (a renamed field, say) raises
:class:`Unreadable`, which names it, rather than reading as absent.
"""

from __future__ import annotations

from typing import Any, TypeVar, overload

from pydantic import TypeAdapter, ValidationError

M = TypeVar("M")

_ADAPTERS: dict[Any, TypeAdapter[Any]] = {}


class Unreadable(ValueError):
    """A payload that does not match the contract; the message names its first problem."""


def _adapter(model: Any) -> TypeAdapter[Any]:
    adapter = _ADAPTERS.get(model)
    if adapter is None:
        adapter = _ADAPTERS[model] = TypeAdapter(model)
    return adapter


def _problem(what: str, exc: ValidationError) -> Unreadable:
    errors = exc.errors(include_url=False)
    first = errors[0] if errors else {"loc": (), "msg": str(exc)}
    where = ".".join(str(part) for part in first["loc"]) or "the document"
    more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
    return Unreadable(
        f"{what} does not match the contract this program reads: {where}: {first['msg']}{more}"
    )


@overload
def read(model: type[M], doc: object, what: str) -> M: ...
@overload
def read(model: Any, doc: object, what: str) -> Any: ...  # a union: annotate the result


def read(model: Any, doc: object, what: str) -> Any:
    """``doc`` (parsed JSON) as ``model`` (a model or a union of models), unknown fields
    ignored; :class:`Unreadable` naming ``what`` and the first problem otherwise."""
    try:
        value = _adapter(model).validate_python(doc, extra="ignore")
    except ValidationError as exc:
        raise _problem(what, exc) from None
    return value


@overload
def read_json(model: type[M], payload: bytes, what: str) -> M: ...
@overload
def read_json(model: Any, payload: bytes, what: str) -> Any: ...  # a union: annotate the result


def read_json(model: Any, payload: bytes, what: str) -> Any:
    """``payload`` (JSON text) as ``model``, as :func:`read` does."""
    try:
        value = _adapter(model).validate_json(payload, extra="ignore")
    except ValidationError as exc:
        raise _problem(what, exc) from None
    return value


__all__ = ["Unreadable", "read", "read_json"]
