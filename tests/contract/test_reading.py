"""Reading the wire with the contract's models: unknown fields ignored, a missing one named."""

from __future__ import annotations

from typing import Any

import pytest

from support.mimic import ok_reply, status_document
from tracker_homing.contract.payloads import (
    CommandReply,
    ResetReply,
    Status,
    TeachPointReply,
    VerifyReply,
)
from tracker_homing.contract.reading import Unreadable, read, read_json


def test_fields_a_newer_service_adds_are_ignored_at_every_depth() -> None:
    doc = status_document("vive1")
    doc["samples"] = {**doc["samples"], "per_feed": {"a": 1}}  # nested, unknown here
    doc["tomorrow"] = [1, 2, 3]
    status = read(Status, doc, "the status")
    assert status.samples.accepted == doc["samples"]["accepted"]
    assert "tomorrow" not in status.model_dump() and status.model_extra is None


def test_a_missing_nested_field_is_named_by_its_path() -> None:
    doc = status_document("vive1")
    del doc["samples"]["accepted"]
    with pytest.raises(Unreadable, match=r"^the status does not match .*: samples\.accepted: "):
        read(Status, doc, "the status")


def test_a_reply_union_reads_as_the_model_its_command_names() -> None:
    replies: list[tuple[dict[str, Any], type[Any]]] = [
        (ok_reply("teach", "P1 stored", tracker="vive1"), TeachPointReply),
        (ok_reply("verify", "P1 verified", tracker="vive1"), VerifyReply),
        (ok_reply("reset", "reset", tracker="vive1"), ResetReply),
    ]
    for doc, model in replies:
        reply: CommandReply = read(CommandReply, doc, "the reply")
        assert type(reply) is model and reply.message == doc["message"]
    with pytest.raises(Unreadable, match="the reply does not match"):
        read_json(CommandReply, b'{"ok": true, "command": "teach"}', "the reply")
