"""JSON Schemas (draft 2020-12) of every payload, generated from the pydantic models.

:func:`rendered` gives the text of one file per payload (see :data:`SCHEMAS`);
:mod:`tracker_homing.io.schema_files` writes them into ``schemas/`` and into this
package (``tracker_homing/contract/schemas/*.schema.json``). Output is deterministic:
keys sorted, indent 2, UTF-8, one trailing newline.

Schemas of what the service sends (homed pose, status, replies, calibration) are
generated in pydantic's serialization mode with every field required (the service
always writes every field); the raw sample, which others send, in validation mode
(``stamp``/``seq`` optional, exactly one of ``orientation``/``rotmat``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any, Literal

from pydantic import TypeAdapter
from pydantic.json_schema import GenerateJsonSchema, JsonSchemaMode
from pydantic_core import core_schema

from .calibration import Calibration, HistoryEntry
from .payloads import CommandError, CommandEvent, CommandReply, HomedPose, RawSample, Status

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
        "command-event",
        CommandEvent,
        "serialization",
        "CommandEvent",
        "Published by the service on {prefix}/{id}/commands when a command has finished "
        "(a get, a put or a ROS 2 Trigger call), with its reply.",
    ),
    SchemaSpec(
        "calibration",
        Calibration,
        "serialization",
        "Calibration",
        "The file calibration/{prefix}/{id}.json, and the reply to get on "
        "{prefix}/{id}/calibration (saved_at null for a state in memory never saved).",
    ),
    SchemaSpec(
        "calibration-history-entry",
        HistoryEntry,
        "serialization",
        "CalibrationHistoryEntry",
        "One line of {name}.history.jsonl beside the calibration file: a calibration as it "
        "was saved, with its revision (the last 100 are kept).",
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
