"""JSON Schemas (draft 2020-12) of every payload, generated from the pydantic models.

``python -m tracker_homing.schemas OUTDIR [OUTDIR ...]`` writes one file per payload
(see :data:`SCHEMAS`) into each OUTDIR; ``--check`` compares instead of writing. The
same files ship inside this package (``tracker_homing/schemas/*.schema.json``), read
them with :func:`load_schema`. Output is deterministic: keys sorted, indent 2, UTF-8,
one trailing newline.

Schemas of what the service sends (homed pose, status, replies, calibration) are
generated in pydantic's serialization mode with every field required (the service
always writes every field); the raw sample, which others send, in validation mode
(``stamp``/``seq`` optional, exactly one of ``orientation``/``rotmat``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any, Literal

from pydantic import TypeAdapter
from pydantic.json_schema import GenerateJsonSchema, JsonSchemaMode
from pydantic_core import core_schema

from ..calibration import Calibration
from ..payloads import CommandError, CommandReply, HomedPose, RawSample, Status

DIALECT = "https://json-schema.org/draft/2020-12/schema"
ID_PREFIX = "urn:tracker-homing:schema:"
SUFFIX = ".schema.json"


@dataclass(frozen=True)
class SchemaSpec:
    """One schema file: its name (without ``.schema.json``), the model and how to render it."""

    name: str
    model: Any
    mode: Literal["validation", "serialization"]
    title: str
    description: str

    @property
    def filename(self) -> str:
        return self.name + SUFFIX


SCHEMAS: tuple[SchemaSpec, ...] = (
    SchemaSpec(
        "raw-sample",
        RawSample,
        "validation",
        "RawSample",
        "Published by a tracker feed on {prefix}/{id}/raw.",
    ),
    SchemaSpec(
        "homed-pose",
        HomedPose,
        "serialization",
        "HomedPose",
        "Published by the service on {prefix}/{id}/homed.",
    ),
    SchemaSpec(
        "status",
        Status,
        "serialization",
        "Status",
        "Published by the service on {prefix}/{id}/status when it changes; also the reply to "
        "get on {prefix}/{id}/status.",
    ),
    SchemaSpec(
        "command-reply",
        CommandReply,
        "serialization",
        "CommandReply",
        "The ok reply to get on {prefix}/{id}/cmd/{teach,zero,reset,load}: teach P1/P2, "
        "teach P3 (homing done, with the frame quality), zero, reset or load.",
    ),
    SchemaSpec(
        "command-error",
        CommandError,
        "serialization",
        "CommandError",
        "Sent by the service with reply_err (JSON, like every payload). Codes: busy, too_close, "
        "collinear, moved, timeout, cancelled, shutting_down, no_file, invalid_file, save_failed, "
        "unknown_tracker, bad_request, internal.",
    ),
    SchemaSpec(
        "calibration",
        Calibration,
        "serialization",
        "Calibration",
        "The file calibration/{id}.json, and the reply to get on {prefix}/{id}/calibration "
        "(saved_at null for a state in memory never saved).",
    ),
)


class _Generator(GenerateJsonSchema):
    """pydantic's generator; in serialization mode every field is required (always written)."""

    def field_is_required(
        self,
        field: core_schema.ModelField | core_schema.DataclassField | core_schema.TypedDictField,
        total: bool,
    ) -> bool:
        if self.mode == "serialization":
            return True
        return super().field_is_required(field, total)


def build_schema(spec: SchemaSpec) -> dict[str, Any]:
    """The JSON Schema document of one payload."""
    mode: JsonSchemaMode = spec.mode
    body = TypeAdapter(spec.model).json_schema(mode=mode, schema_generator=_Generator)
    body.pop("title", None)
    model_description = body.pop("description", None)
    description = spec.description
    if model_description:
        description = f"{model_description}\n\n{description}"
    return {
        "$schema": DIALECT,
        "$id": ID_PREFIX + spec.name,
        "title": spec.title,
        "description": description,
        **body,
    }


def render(schema: dict[str, Any]) -> str:
    """Deterministic text: keys sorted, indent 2, non-ASCII kept, a trailing newline."""
    return json.dumps(schema, indent=2, sort_keys=True, ensure_ascii=False) + "\n"


def rendered() -> dict[str, str]:
    """File name -> file text, for every schema."""
    return {spec.filename: render(build_schema(spec)) for spec in SCHEMAS}


def write_schemas(outdir: Path) -> list[Path]:
    """Writes every schema into ``outdir`` (created) and removes stale ``*.schema.json``."""
    outdir.mkdir(parents=True, exist_ok=True)
    files = rendered()
    for stale in outdir.glob("*" + SUFFIX):
        if stale.name not in files:
            stale.unlink()
    written = []
    for name, text in files.items():
        path = outdir / name
        if not path.exists() or path.read_bytes() != text.encode():
            path.write_bytes(text.encode())
        written.append(path)
    return written


def differences(outdir: Path, files: dict[str, str] | None = None) -> list[str]:
    """What differs between ``outdir`` and freshly generated schemas (empty: up to date)."""
    expected = rendered() if files is None else files
    present = {p.name for p in outdir.glob("*" + SUFFIX)} if outdir.is_dir() else set()
    problems = [f"{outdir / name}: missing" for name in sorted(set(expected) - present)]
    problems += [f"{outdir / name}: not generated" for name in sorted(present - set(expected))]
    for name in sorted(set(expected) & present):
        if (outdir / name).read_bytes() != expected[name].encode():
            problems.append(f"{outdir / name}: differs from the models")
    return problems


def load_schema(name: str) -> dict[str, Any]:
    """The schema ``name`` (e.g. ``"status"``) as shipped inside this package."""
    text = resources.files(__name__).joinpath(name + SUFFIX).read_text(encoding="utf-8")
    schema: dict[str, Any] = json.loads(text)
    return schema
