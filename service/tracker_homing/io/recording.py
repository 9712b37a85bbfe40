"""MCAP recordings of the key space: what ``tracker-homing record`` writes and ``replay`` reads.

A recording holds, per tracker, one channel per stream with the payloads exactly as they came
over Zenoh (bit for bit; JSON, each with the project's JSON Schema): ``{prefix}/{id}/raw``,
``…/homed``, ``…/status`` and ``…/commands`` (one :class:`~tracker_homing.contract.payloads.
CommandEvent` per finished command, which the service publishes because only it sees a query
with its reply). For Foxglove's 3-D view it also holds, in Foxglove's own schemas and encoding
(protobuf, from the ``foxglove-sdk`` package): ``…/raw/foxglove`` and ``…/homed/foxglove``
(``foxglove.PoseInFrame`` in frame ``tracker_base`` or ``cell``, as on ROS 2) and ``/tf``
(``foxglove.FrameTransform``: ``tracker_base`` → ``cell``, the taught frame, and the tracker
in the frame of its homed pose). ``log_time`` is the recorder's receive time (UNIX ns).

The file is written with the ``mcap`` package: zstd chunks, message indexes, statistics,
summary with offsets, and every CRC (chunks, data section, summary).
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, Literal

import orjson
import zenoh
from foxglove import messages as fox
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from .. import __version__
from ..contract.json_schemas import SCHEMAS, build_schema, render
from ..contract.keys import TrackerKeys, is_tracker_id, split_key
from ..core.rotations import matrix_to_quat
from ..core.samples import Sample
from ..wire.raw_json import parse_raw

Stream = Literal["raw", "homed", "status", "commands"]
STREAMS: tuple[Stream, ...] = ("raw", "homed", "status", "commands")
SCHEMA_FILES: dict[Stream, str] = {
    "raw": "raw-sample",
    "homed": "homed-pose",
    "status": "status",
    "commands": "command-event",
}
"""The JSON Schema (``schemas/NAME.schema.json``) of each recorded stream."""
SCHEMA_PREFIX = "tracker_homing."
BASE_FRAME = "tracker_base"
CELL_FRAME = "cell"
TF_TOPIC = "/tf"
FOXGLOVE_SUFFIX = "/foxglove"
_ASK_TIMEOUT_S = 2.0


def stream_topic(prefix: str, tracker: str, stream: Stream) -> str:
    """The topic of a recorded stream: its Zenoh key."""
    return f"{TrackerKeys(prefix, tracker).base}/{stream}"


def _timestamp(seconds: float) -> fox.Timestamp:
    whole = int(seconds // 1)
    return fox.Timestamp(sec=whole, nsec=min(999_999_999, round((seconds - whole) * 1e9)))


def _pose(position: Sequence[float], wxyz: Sequence[float]) -> tuple[fox.Vector3, fox.Quaternion]:
    """Foxglove's translation and rotation of a position [m] and a quaternion (w x y z)."""
    x, y, z = (float(v) for v in position)
    w, qx, qy, qz = (float(v) for v in wxyz)
    return fox.Vector3(x=x, y=y, z=z), fox.Quaternion(x=qx, y=qy, z=qz, w=w)


def _fox_pose(position: Sequence[float], wxyz: Sequence[float]) -> fox.Pose:
    translation, rotation = _pose(position, wxyz)
    return fox.Pose(position=translation, orientation=rotation)


@dataclass
class _Arrival:
    kind: Stream | Literal["calibration"]
    key: str
    payload: bytes
    log_time: int


class Recorder:
    """Writes what arrives on the streams of ``trackers`` (None: every tracker under
    ``prefix``) into an MCAP file, from Zenoh's threads through a queue to :meth:`pump`."""

    def __init__(
        self,
        output: IO[bytes],
        prefix: str,
        trackers: Sequence[str] | None,
        on_channel: Callable[[str], None] | None = None,
    ) -> None:
        """``on_channel`` is told each topic when its first message is written."""
        self.prefix = prefix
        self._on_channel = on_channel
        self.trackers = None if trackers is None else list(trackers)
        self._arrivals: queue.SimpleQueue[_Arrival] = queue.SimpleQueue()
        self._writer = Writer(output, compression=CompressionType.ZSTD, enable_data_crcs=True)
        self._writer.start(profile="", library=f"tracker-homing {__version__}")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._sequence: dict[int, int] = {}
        self._subscribers: list[zenoh.Subscriber[None]] = []
        self._session: zenoh.Session | None = None
        self._lock = threading.Lock()
        self.counts: dict[str, int] = {}

    # --- Zenoh side ---------------------------------------------------------------------
    def attach(self, session: zenoh.Session) -> None:
        """Subscribes to every stream (and asks each tracker's calibration when first seen)."""
        self._session = session
        chunks = ["*"] if self.trackers is None else self.trackers
        for tracker in chunks:
            keys = TrackerKeys(self.prefix, tracker)
            for stream in STREAMS:
                key = f"{keys.base}/{stream}"
                self._subscribers.append(session.declare_subscriber(key, self._on_sample(stream)))
            self._ask(tracker, "status")  # the state at the start
            self._ask(tracker, "calibration")

    def _on_sample(self, stream: Stream) -> Any:
        def callback(sample: zenoh.Sample) -> None:
            self._arrivals.put(
                _Arrival(stream, str(sample.key_expr), sample.payload.to_bytes(), time.time_ns())
            )

        return callback

    def _ask(self, tracker: str, leaf: Literal["status", "calibration"]) -> None:
        """Gets ``status`` (recorded on its channel) or ``calibration`` (its taught frame goes
        on ``/tf``) of ``tracker`` (``*``: every one that answers)."""
        session = self._session
        if session is None:
            return
        kind: Stream | Literal["calibration"] = leaf

        def on_reply(reply: zenoh.Reply) -> None:
            if reply.ok is not None:
                sample = reply.ok
                self._arrivals.put(
                    _Arrival(kind, str(sample.key_expr), sample.payload.to_bytes(), time.time_ns())
                )

        try:
            session.get(
                f"{TrackerKeys(self.prefix, tracker).base}/{leaf}", on_reply, timeout=_ASK_TIMEOUT_S
            )
        except zenoh.ZError:
            return  # the session is closing: that document is then simply not recorded

    def detach(self) -> None:
        """Undeclares the subscribers: nothing arrives after this."""
        for subscriber in self._subscribers:
            subscriber.undeclare()
        self._subscribers.clear()
        self._session = None

    # --- file side ----------------------------------------------------------------------
    def pump(self, timeout_s: float) -> None:
        """Writes what has arrived, waiting up to ``timeout_s`` for the first of it."""
        try:
            arrival = self._arrivals.get(timeout=timeout_s)
        except queue.Empty:
            return
        while True:
            self._write(arrival)
            try:
                arrival = self._arrivals.get_nowait()
            except queue.Empty:
                return

    def finish(self) -> None:
        """Writes what is left, then the summary, its index and the footer."""
        self.pump(0.0)
        self._writer.finish()  # type: ignore[no-untyped-call]  # mcap leaves it unannotated

    def _write(self, arrival: _Arrival) -> None:
        parts = split_key(self.prefix, arrival.key)
        if parts is None or not is_tracker_id(parts[0]):
            return
        tracker = parts[0]
        if arrival.kind == "calibration":
            self._write_frame(tracker, arrival)
            return
        stream: Stream = arrival.kind
        topic = stream_topic(self.prefix, tracker, stream)
        if topic not in self._channels and stream != "commands":
            self._ask(tracker, "calibration")  # a tracker seen for the first time
        self._add(topic, stream, tracker, arrival.payload, arrival.log_time)
        if stream == "raw":
            self._write_raw_view(tracker, topic, arrival)
        elif stream == "homed":
            self._write_homed_view(tracker, topic, arrival)
        elif stream == "commands":
            self._ask(tracker, "calibration")  # a command may have changed the taught frame

    def _add(
        self, topic: str, stream: Stream | None, tracker: str, data: bytes, log_time: int
    ) -> None:
        channel = self._channels.get(topic)
        if channel is None:
            channel = self._channels[topic] = self._channel(topic, stream, tracker)
            if self._on_channel is not None:
                self._on_channel(topic)
        sequence = self._sequence[channel] = self._sequence.get(channel, 0) + 1
        self._writer.add_message(channel, log_time, data, log_time, sequence)
        self.counts[topic] = self.counts.get(topic, 0) + 1

    def _channel(self, topic: str, stream: Stream | None, tracker: str) -> int:
        if stream is not None:
            schema = self._json_schema(stream)
            metadata = {"tracker": tracker, "stream": stream}
            return self._writer.register_channel(topic, "json", schema, metadata)
        kind = fox.FrameTransform if topic == TF_TOPIC else fox.PoseInFrame
        found = kind.get_schema()
        known = self._schemas.get(found.name)
        if known is None:
            known = self._schemas[found.name] = self._writer.register_schema(
                found.name, found.encoding, bytes(found.data)
            )
        return self._writer.register_channel(topic, found.encoding, known, {})

    def _json_schema(self, stream: Stream) -> int:
        name = SCHEMA_PREFIX + SCHEMA_FILES[stream]
        schema = self._schemas.get(name)
        if schema is None:
            spec = next(s for s in SCHEMAS if s.name == SCHEMA_FILES[stream])
            text = render(build_schema(spec)).encode()
            schema = self._schemas[name] = self._writer.register_schema(name, "jsonschema", text)
        return schema

    def _write_raw_view(self, tracker: str, topic: str, arrival: _Arrival) -> None:
        sample = parse_raw(arrival.payload)
        if not isinstance(sample, Sample):
            return  # a sample the service rejects has no pose to show
        stamp = sample.stamp if sample.stamp is not None else arrival.log_time / 1e9
        view = fox.PoseInFrame(
            timestamp=_timestamp(stamp),
            frame_id=BASE_FRAME,
            pose=_fox_pose(sample.position, sample.orientation),
        )
        self._add(topic + FOXGLOVE_SUFFIX, None, tracker, view.encode(), arrival.log_time)

    def _write_homed_view(self, tracker: str, topic: str, arrival: _Arrival) -> None:
        try:
            doc = orjson.loads(arrival.payload)
            p, q = doc["position"], doc["orientation"]
            position = (p["x"], p["y"], p["z"])
            wxyz = (q["w"], q["x"], q["y"], q["z"])
            frame = CELL_FRAME if doc["frame"] == "homed" else BASE_FRAME
            stamp = float(doc["stamp"])
            translation, rotation = _pose(position, wxyz)
        except (orjson.JSONDecodeError, KeyError, TypeError, ValueError):
            return
        pose = fox.Pose(position=translation, orientation=rotation)
        view = fox.PoseInFrame(timestamp=_timestamp(stamp), frame_id=frame, pose=pose)
        self._add(topic + FOXGLOVE_SUFFIX, None, tracker, view.encode(), arrival.log_time)
        transform = fox.FrameTransform(
            timestamp=_timestamp(stamp),
            parent_frame_id=frame,
            child_frame_id=tracker,
            translation=translation,
            rotation=rotation,
        )
        self._add(TF_TOPIC, None, tracker, transform.encode(), arrival.log_time)

    def _write_frame(self, tracker: str, arrival: _Arrival) -> None:
        """``tracker_base`` → ``cell``: p_b = R_bc p_c + P1 (nothing while not homed)."""
        try:
            homing = orjson.loads(arrival.payload)["homing"]
            if homing is None:
                return
            p1 = homing["p1"]["position"]
            wxyz = matrix_to_quat(homing["r_bc"])
            translation, rotation = _pose((p1["x"], p1["y"], p1["z"]), wxyz)
        except (orjson.JSONDecodeError, KeyError, TypeError, ValueError, IndexError):
            return
        transform = fox.FrameTransform(
            timestamp=_timestamp(arrival.log_time / 1e9),
            parent_frame_id=BASE_FRAME,
            child_frame_id=CELL_FRAME,
            translation=translation,
            rotation=rotation,
        )
        self._add(TF_TOPIC, None, tracker, transform.encode(), arrival.log_time)


# --- reading --------------------------------------------------------------------------


class RecordingError(Exception):
    """The file is not a recording this program can replay: a sentence (exit 2)."""


@dataclass(frozen=True)
class Recorded:
    """One recorded message of a tracker's stream: payload bytes as they came."""

    tracker: str
    stream: Stream
    log_time: int
    data: bytes


def read_streams(path: Path, trackers: Sequence[str] | None) -> Iterator[Recorded]:
    """The raw and command messages of ``trackers`` (None: all), in log-time order."""
    try:
        with path.open("rb") as file:
            reader = make_reader(file)
            summary = reader.get_summary()
            if summary is None:
                raise RecordingError(f"{path} has no summary: not a complete MCAP recording")
            wanted = {
                channel.topic
                for channel in summary.channels.values()
                if channel.metadata.get("stream") in ("raw", "commands")
                and (trackers is None or channel.metadata.get("tracker") in trackers)
            }
            if not wanted:
                raise RecordingError(f"{path} holds no raw samples of the trackers asked for")
            for _schema, channel, message in reader.iter_messages(
                topics=sorted(wanted), log_time_order=True
            ):
                yield Recorded(
                    channel.metadata["tracker"],
                    channel.metadata["stream"],  # type: ignore[arg-type]
                    message.log_time,
                    bytes(message.data),
                )
    except OSError as exc:
        raise RecordingError(f"cannot read {path}: {exc.strerror or exc}") from None
    except RecordingError:
        raise
    except Exception as exc:  # the mcap package's errors for a file that is not MCAP
        raise RecordingError(f"{path} is not a readable MCAP file: {exc}") from None
