"""``record`` and ``replay`` against real services: a recorded homing replayed into a fresh
service homes it the same, to the last bit, and gives the same homed poses.

The session is simulated (reset by a put, three teaches and a zero by gets); the recorder, the
replay and both services are real processes. The file is read back with the ``mcap`` package's
CRC-checking stream reader; the Foxglove channels are decoded with Google's protobuf runtime
from the schema stored in the file (the Rust ``mcap`` crate reads the same file in
``tests/interop/test_mcap_reader.py``).
"""

from __future__ import annotations

import resource
import signal
import subprocess
import time
import zlib
from pathlib import Path
from typing import Any

import orjson
import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.reader import make_reader
from mcap.records import DataEnd, Footer
from mcap.stream_reader import StreamReader

from support.cli import CliProcess, assert_clean_error, run, stopped_within
from support.recordings import record_homing_session
from support.service import CLI, ServiceProcess, served
from support.sessions import (
    Collector,
    SessionFactory,
    free_port,
    get_json,
    open_session,
    tcp_endpoint,
)
from tracker_homing.contract.keys import TrackerKeys

KEYS = TrackerKeys("tracker", "vive1")


def _messages(path: Path) -> dict[str, list[tuple[int, bytes]]]:
    """Every message by topic: (log_time, data), in file order."""
    out: dict[str, list[tuple[int, bytes]]] = {}
    with path.open("rb") as file:
        for _schema, channel, message in make_reader(file).iter_messages():
            out.setdefault(channel.topic, []).append((message.log_time, bytes(message.data)))
    return out


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any], list[bytes]]:
    """A recorded homing session: (the file, the calibration, the raw payloads sent)."""
    folder = tmp_path_factory.mktemp("recorded")
    path = folder / "session.mcap"
    calibration, sent = record_homing_session(folder, path)
    return path, calibration, sent


def test_the_file_is_complete_indexed_and_crc_checked(
    recording: tuple[Path, dict[str, Any], list[bytes]],
) -> None:
    path, _calibration, _sent = recording
    records = list(StreamReader(str(path), validate_crcs=True).records)  # raises on a bad CRC
    kinds = {type(record).__name__ for record in records}
    assert {
        "Header",
        "ChunkIndex",
        "MessageIndex",
        "Statistics",
        "SummaryOffset",
        "Footer",
    } <= kinds
    footer = records[-1]
    assert isinstance(footer, Footer) and footer.summary_crc != 0
    raw = path.read_bytes()  # the summary CRC, as the MCAP spec defines it: from the summary
    crc_end = len(raw) - 8 - 4  # start through the footer's field before it (magic: 8 bytes)
    assert zlib.crc32(raw[footer.summary_start : crc_end]) == footer.summary_crc
    data_end = next(r for r in records if isinstance(r, DataEnd))
    assert data_end.data_section_crc != 0  # 0 would mean "not computed"
    with path.open("rb") as file:
        summary = make_reader(file).get_summary()
    assert summary is not None and summary.statistics is not None
    by_topic = {c.topic: c for c in summary.channels.values()}
    expected = {
        f"{KEYS.base}/raw",
        f"{KEYS.base}/homed",
        f"{KEYS.base}/status",
        f"{KEYS.base}/commands",
        f"{KEYS.base}/raw/foxglove",
        f"{KEYS.base}/homed/foxglove",
        "/tf",
    }
    assert set(by_topic) == expected
    counted = summary.statistics.channel_message_counts
    messages = _messages(path)
    for topic, channel in by_topic.items():
        assert counted[channel.id] == len(messages[topic]), topic


def test_raw_samples_are_kept_bit_for_bit(
    recording: tuple[Path, dict[str, Any], list[bytes]],
) -> None:
    path, _calibration, sent = recording
    recorded = [data for _t, data in _messages(path)[f"{KEYS.base}/raw"]]
    assert len(recorded) > 400
    start = sent.index(recorded[0])
    assert sent[start : start + len(recorded)] == recorded


def test_commands_are_recorded_with_their_replies(
    recording: tuple[Path, dict[str, Any], list[bytes]],
) -> None:
    path, _calibration, _sent = recording
    events = [orjson.loads(d) for _t, d in _messages(path)[f"{KEYS.base}/commands"]]
    assert [(e["command"], e["via"]) for e in events] == [
        ("reset", "put"),
        ("teach", "query"),
        ("teach", "query"),
        ("teach", "query"),
        ("zero", "query"),
    ]
    assert all(e["ok"] and e["reply"]["ok"] for e in events)
    assert [e["reply"].get("point") for e in events[1:4]] == [1, 2, 3]
    assert all(e["received"] <= e["replied"] for e in events)
    seqs = [orjson.loads(d).get("seq") for _t, d in _messages(path)[f"{KEYS.base}/raw"]]
    assert all(e["after_seq"] in seqs for e in events)


def _descriptor_class(schema_data: bytes, name: str) -> Any:
    files = descriptor_pb2.FileDescriptorSet.FromString(schema_data)
    pool = descriptor_pool.DescriptorPool()
    for proto in files.file:
        pool.Add(proto)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(name))


def test_the_3d_views_use_foxglove_schemas_and_match_the_homed_poses(
    recording: tuple[Path, dict[str, Any], list[bytes]],
) -> None:
    path, calibration, _sent = recording
    with path.open("rb") as file:
        reader = make_reader(file)
        summary = reader.get_summary()
        assert summary is not None
        schemas = {c.topic: summary.schemas[c.schema_id] for c in summary.channels.values()}
        for topic in (f"{KEYS.base}/raw/foxglove", f"{KEYS.base}/homed/foxglove"):
            assert (schemas[topic].name, schemas[topic].encoding) == (
                "foxglove.PoseInFrame",
                "protobuf",
            )
        assert (schemas["/tf"].name, schemas["/tf"].encoding) == (
            "foxglove.FrameTransform",
            "protobuf",
        )
        json_schemas = {schemas[f"{KEYS.base}/{s}"].encoding for s in ("raw", "homed", "status")}
        assert json_schemas == {"jsonschema"}
    pose_class = _descriptor_class(
        schemas[f"{KEYS.base}/homed/foxglove"].data, "foxglove.PoseInFrame"
    )
    tf_class = _descriptor_class(schemas["/tf"].data, "foxglove.FrameTransform")
    messages = _messages(path)
    homed = [orjson.loads(d) for _t, d in messages[f"{KEYS.base}/homed"]]
    views = [pose_class.FromString(d) for _t, d in messages[f"{KEYS.base}/homed/foxglove"]]
    assert len(views) == len(homed)
    for doc, view in zip(homed, views, strict=True):
        assert view.frame_id == ("cell" if doc["frame"] == "homed" else "tracker_base")
        p = doc["position"]
        assert (view.pose.position.x, view.pose.position.y, view.pose.position.z) == (
            p["x"],
            p["y"],
            p["z"],
        )
        assert view.pose.orientation.w == doc["orientation"]["w"]
        assert view.timestamp.seconds + view.timestamp.nanos * 1e-9 == pytest.approx(
            doc["stamp"], abs=1e-6
        )
    frames = [tf_class.FromString(d) for _t, d in messages["/tf"]]
    taught = [f for f in frames if f.child_frame_id == "cell"]
    assert taught, "the taught frame tracker_base -> cell is on /tf"
    p1 = calibration["homing"]["p1"]["position"]
    last = taught[-1]
    assert last.parent_frame_id == "tracker_base"
    assert (last.translation.x, last.translation.y, last.translation.z) == (
        p1["x"],
        p1["y"],
        p1["z"],
    )


def test_a_replay_homes_a_fresh_service_the_same(
    recording: tuple[Path, dict[str, Any], list[bytes]], tmp_path: Path
) -> None:
    path, calibration, _sent = recording
    messages = _messages(path)
    recorded_raw = [data for _t, data in messages[f"{KEYS.base}/raw"]]
    recorded_homed = {
        doc["seq"]: doc for doc in (orjson.loads(d) for _t, d in messages[f"{KEYS.base}/homed"])
    }
    span_s = (messages[f"{KEYS.base}/raw"][-1][0] - messages[f"{KEYS.base}/raw"][0][0]) / 1e9
    with (
        ServiceProcess(tmp_path) as fresh,
        open_session("client", connect=[fresh.endpoint]) as session,
        Collector(session, KEYS.homed, capacity=100_000) as homed,
        Collector(session, KEYS.raw, capacity=100_000) as raw,
    ):
        started = time.monotonic()
        code, _out, err, _took = run(
            "replay", str(path), "--with-commands", "--speed", "2", "--connect", fresh.endpoint
        )
        took = time.monotonic() - started
        assert code == 0, err
        homed.wait_for(len(recorded_raw))
        [(ok, replayed)] = get_json(session, KEYS.calibration)
        assert ok, replayed
        assert [item.payload for item in raw.items()] == recorded_raw  # the recorded bytes
        poses = {doc["seq"]: doc for doc in homed.values()}
    assert took >= span_s / 2.0
    for name in ("p1", "p2", "p3"):
        for axis in "xyz":
            original = calibration["homing"][name]["position"][axis]
            assert abs(replayed["homing"][name]["position"][axis] - original) <= 1e-12
    for row_a, row_b in zip(replayed["homing"]["r_bc"], calibration["homing"]["r_bc"], strict=True):
        assert max(abs(a - b) for a, b in zip(row_a, row_b, strict=True)) <= 1e-12
    for axis in "xyz":
        original = calibration["zero"]["position"][axis]
        assert abs(replayed["zero"]["position"][axis] - original) <= 1e-12
    common = sorted(set(recorded_homed) & set(poses))
    assert len(common) >= len(recorded_homed) - 5  # all but those before the raw subscription
    for seq in common:
        a, b = recorded_homed[seq], poses[seq]
        for field in ("frame", "home_done", "zero_done", "teach_point_order", "stamp"):
            assert a[field] == b[field], (seq, field)
        for part in ("position", "orientation"):
            for axis, value in a[part].items():
                assert abs(b[part][axis] - value) <= 1e-12, (seq, part, axis)
    assert poses[common[-1]]["zero_done"] is True


def test_a_replay_without_commands_publishes_only_raw_samples(
    recording: tuple[Path, dict[str, Any], list[bytes]], tmp_path: Path
) -> None:
    path, _calibration, _sent = recording
    with (
        ServiceProcess(tmp_path) as fresh,
        open_session("client", connect=[fresh.endpoint]) as session,
        Collector(session, KEYS.homed, capacity=100_000) as homed,
    ):
        code, _out, err, _took = run(
            "replay", str(path), "--speed", "20", "--connect", fresh.endpoint
        )
        assert code == 0, err
        count = len(_messages(path)[f"{KEYS.base}/raw"])
        homed.wait_for(count)
        assert {doc["frame"] for doc in homed.values()} == {"raw"}
        [(ok, status)] = get_json(session, KEYS.status)
        assert ok and status["home_done"] is False and status["last_result"] is None


def test_usage_errors_and_unreachable(tmp_path: Path) -> None:
    existing = tmp_path / "exists.mcap"
    existing.write_bytes(b"keep me")
    code, _out, err, _took = run("record", "-o", str(existing), "--duration", "1")
    assert code == 2 and "exists" in err
    assert_clean_error(err)
    assert existing.read_bytes() == b"keep me"
    code, _out, err, _took = run("replay", str(existing))
    assert code == 2 and "MCAP" in err
    assert_clean_error(err)
    nowhere = tcp_endpoint(free_port())
    missing = tmp_path / "never.mcap"
    code, _out, err, _took = run(
        "record", "-o", str(missing), "--connect", nowhere, "--timeout", "0.5"
    )
    assert code == 3
    assert_clean_error(err)
    assert not missing.exists()


def test_a_replay_with_no_service_for_its_tracker_exits_3(
    recording: tuple[Path, dict[str, Any], list[bytes]], zsession: SessionFactory
) -> None:
    path, _calibration, _sent = recording
    endpoint = tcp_endpoint(free_port())
    zsession("peer", listen=[endpoint])  # Zenoh is there; no service subscribes to raw
    code, _out, err, _took = run("replay", str(path), "--connect", endpoint, "--timeout", "1")
    assert code == 3 and f"nobody subscribes to {KEYS.raw}" in err
    assert_clean_error(err)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_record_stops_within_a_second_while_opening(sig: int, tmp_path: Path) -> None:
    path = tmp_path / "opening.mcap"
    nowhere = tcp_endpoint(free_port())
    cli = CliProcess("-v", "record", "-o", str(path), "--connect", nowhere, "--timeout", "60")
    try:
        cli.wait_stderr("opening a Zenoh session")
        stopped_within(cli, sig, 0)
    finally:
        cli.kill()
    with path.open("rb") as file:  # what was written is a complete, empty recording
        summary = make_reader(file).get_summary()
    assert summary is not None and summary.statistics is not None
    assert summary.statistics.message_count == 0


def test_record_honours_duration_with_a_complete_file(
    tmp_path: Path, zsession: SessionFactory
) -> None:
    endpoint = tcp_endpoint(free_port())
    session = zsession("peer", listen=[endpoint])
    path = tmp_path / "timed.mcap"
    with Collector(session, KEYS.raw):  # something to connect to; nothing is published
        cli = CliProcess("-v", "record", "-o", str(path), "--connect", endpoint, "--duration", "1")
        try:
            cli.wait_stderr("opening a Zenoh session")
            opening = time.monotonic()
            code, _out, err = cli.finish(30.0)
            took = time.monotonic() - opening
        finally:
            cli.kill()
    assert code == 0, err
    assert took < 1.0 + 2.0  # the duration, then the interpreter's exit (as for watch)
    assert list(StreamReader(str(path), validate_crcs=True).records)[-1].__class__ is Footer


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_replay_stops_within_a_second_while_publishing(
    sig: int, recording: tuple[Path, dict[str, Any], list[bytes]], tmp_path: Path
) -> None:
    path, _calibration, _sent = recording
    with ServiceProcess(tmp_path) as fresh:
        cli = CliProcess("replay", str(path), "--speed", "0.1", "--connect", fresh.endpoint)
        try:
            cli.wait_stderr("replaying ")
            stopped_within(cli, sig, 0)
        finally:
            cli.kill()


def _file_size_limit(limit_bytes: int) -> Any:
    """A child's file size limit; writes beyond it fail with EFBIG instead of killing it."""

    def apply() -> None:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit_bytes, limit_bytes))

    return apply


def test_a_recording_that_cannot_be_written_is_one_line_exit_2(tmp_path: Path) -> None:
    path = tmp_path / "limited.mcap"
    with served(tmp_path / "cell") as cell:
        done = subprocess.run(
            [*CLI, "record", "-o", str(path), "--connect", cell.connect, "--duration", "3"],
            capture_output=True, text=True, timeout=60, check=False,
            preexec_fn=_file_size_limit(64 * 1024),
        )  # fmt: skip
    assert done.returncode == 2, done.stderr
    last = done.stderr.strip().splitlines()[-1]
    assert last.startswith(f"tracker-homing: cannot write {path} (the recording is incomplete)")
    assert "Traceback" not in done.stderr
