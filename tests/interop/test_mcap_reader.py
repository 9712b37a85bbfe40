"""A recording read back by another implementation of MCAP: the MCAP project's Rust crate.

``tracker-homing record`` writes with the Python ``mcap`` package; ``mcap-reader``
(``tests/interop/mcap_reader``, the Rust ``mcap`` crate 0.26) reads the file, checking the
summary CRC, every chunk CRC and the data section's CRC, and reports what it found. The test
compares that with what the simulator sent and with Foxglove's own schemas (from foxglove-sdk),
and shows that the reader does refuse a damaged chunk, summary or data section CRC.

Run by ``make test-interop``; ``tests/interop/build_rust.sh`` builds the reader into the cache.
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path
from typing import Any

import pytest
from foxglove import messages as fox

from support.recordings import KEYS, record_homing_session

HERE = Path(__file__).resolve().parent
SCHEMAS = HERE.parents[1] / "schemas"


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[bytes]]:
    folder = tmp_path_factory.mktemp("recorded")
    path = folder / "session.mcap"
    _calibration, sent = record_homing_session(folder, path)
    return path, sent


def read(reader: Path, path: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [str(reader), str(path)], capture_output=True, text=True, timeout=120, check=False
    )


def test_the_rust_crate_reads_every_crc_summary_and_message(
    mcap_reader: Path, recorded: tuple[Path, list[bytes]]
) -> None:
    path, sent = recorded
    done = read(mcap_reader, path)
    assert done.returncode == 0, done.stderr
    doc: dict[str, Any] = json.loads(done.stdout)
    assert doc["footer"]["summary_crc"] != 0  # checked, with the others, by the linear reader
    assert doc["data_section_crc"] != 0
    assert doc["chunk_crcs"] and all(crc != 0 for crc in doc["chunk_crcs"])
    stats = doc["statistics"]
    assert doc["chunk_indexes"] == stats["chunk_count"] == len(doc["chunk_crcs"])
    messages = doc["messages"]
    assert stats["message_count"] == sum(len(m) for m in messages.values())
    assert stats["channel_count"] == len(doc["channels"]) == 7
    for topic, channel in doc["channels"].items():
        assert channel["message_count"] == len(messages[topic]), topic
        sequences = [m["sequence"] for m in messages[topic]]
        assert sequences == list(range(1, len(sequences) + 1)), topic
    raw = [m["data"].encode() for m in messages[f"{KEYS.base}/raw"]]
    start = sent.index(raw[0])
    assert sent[start : start + len(raw)] == raw  # bit for bit


def test_the_schemas_are_foxgloves_and_the_projects(
    mcap_reader: Path, recorded: tuple[Path, list[bytes]]
) -> None:
    path, _sent = recorded
    done = read(mcap_reader, path)
    assert done.returncode == 0, done.stderr
    channels = json.loads(done.stdout)["channels"]
    foxglove = {
        f"{KEYS.base}/raw/foxglove": fox.PoseInFrame.get_schema(),
        f"{KEYS.base}/homed/foxglove": fox.PoseInFrame.get_schema(),
        "/tf": fox.FrameTransform.get_schema(),
    }
    for topic, schema in foxglove.items():
        found = channels[topic]
        assert found["message_encoding"] == "protobuf"
        assert found["schema"] == {
            "name": schema.name,
            "encoding": schema.encoding,
            "data": bytes(schema.data).hex(),
        }, topic
    for stream, name in (
        ("raw", "raw-sample"),
        ("homed", "homed-pose"),
        ("status", "status"),
        ("commands", "command-event"),
    ):
        found = channels[f"{KEYS.base}/{stream}"]
        assert found["message_encoding"] == "json"
        assert found["metadata"] == {"tracker": "vive1", "stream": stream}
        assert found["schema"]["name"] == f"tracker_homing.{name}"
        assert found["schema"]["encoding"] == "jsonschema"
        committed = (SCHEMAS / f"{name}.schema.json").read_bytes()
        assert bytes.fromhex(found["schema"]["data"]) == committed


def test_a_byte_flipped_anywhere_in_the_data_is_refused_in_one_line(
    mcap_reader: Path, recorded: tuple[Path, list[bytes]], tmp_path: Path
) -> None:
    """40 places across the data section (chunks, their headers, message indexes): each is
    refused by a CRC or the decompressor, one line, exit 1, never a crash of the reader (a
    damaged length inside a chunk whose CRC is checked only at its end made the crate abort
    on an exabyte allocation, until chunks were checked before they are read)."""
    path, _sent = recorded
    summary_start = json.loads(read(mcap_reader, path).stdout)["footer"]["summary_start"]
    original = path.read_bytes()
    damaged = tmp_path / "damaged.mcap"
    for offset in range(20, summary_start - 20, (summary_start - 40) // 40):
        data = bytearray(original)
        data[offset] ^= 0xFF
        damaged.write_bytes(bytes(data))
        refused = read(mcap_reader, damaged)
        assert refused.returncode == 1, (offset, refused.returncode, refused.stderr[-300:])
        assert len(refused.stderr.splitlines()) == 1, (offset, refused.stderr[-300:])


def _flip_in_summary(data: bytearray, summary_start: int) -> str:
    at = data.index(b'"description"', summary_start)  # a JSON Schema in the summary
    data[at + 3] ^= 0x20
    return "Summary section CRC failed"


def _flip_data_crc(data: bytearray, _summary_start: int) -> str:
    at = data.rindex(b"\x0f\x04" + bytes(7), 0, _summary_start)  # the DataEnd record
    data[at + 9] ^= 0x01
    return "Data section CRC failed"


@pytest.mark.parametrize("damage", [_flip_in_summary, _flip_data_crc])
def test_a_damaged_file_is_refused(
    mcap_reader: Path, recorded: tuple[Path, list[bytes]], tmp_path: Path, damage: Any
) -> None:
    path, _sent = recorded
    done = read(mcap_reader, path)
    summary_start = json.loads(done.stdout)["footer"]["summary_start"]
    data = bytearray(path.read_bytes())
    expected = damage(data, summary_start)
    damaged = tmp_path / "damaged.mcap"
    damaged.write_bytes(bytes(data))
    refused = read(mcap_reader, damaged)
    assert refused.returncode == 1, refused.stdout[:200]
    assert refused.stderr.startswith("mcap-reader: ") and len(refused.stderr.splitlines()) == 1
    assert expected in refused.stderr, refused.stderr
