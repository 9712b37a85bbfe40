"""Hypothesis strategies and the fuzz rig of the robustness suite (tests and ``bench/soak.py``).

:class:`FuzzRig` drives one running service: raw payload batches (each one must be
counted as accepted or rejected, and every accepted one must give exactly one sound
homed pose) and command query batches (each concrete key gets at least one reply with a
code this service can give; keys with wildcards or verbatim ``@`` chunks get none).
"""

from __future__ import annotations

import contextlib
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import orjson
import zenoh
from hypothesis import strategies as st

from tracker_homing.contract.keys import COMMANDS, is_tracker_id

from .robust import PoseChecker, RawStreamer, assert_no_tracebacks, raw_payload, status
from .service import ServiceProcess
from .sessions import wait_until
from .strategies import unit_quaternions

TRACKER = "vive1"
BARRIER_SEQ = 2**62 + 12_345
MAX_PAYLOAD_BYTES = 4096
"""The fuzzed service's --max-payload-bytes (larger payloads are ``too_large``)."""

ENCODINGS = [
    None,
    "application/json",
    "text/plain",
    "application/octet-stream",
    "zenoh/bytes",
    "text/json;charset=latin1",
]

# --- raw payloads ------------------------------------------------------------------------

SCALARS = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(min_value=-(2**80), max_value=2**80),
    st.floats(),  # NaN and ±inf are written as literals by json.dumps
    st.sampled_from([1e308, -1e308, 1.7976931348623157e308, 5e-324, 1e9, 1e9 + 1, -0.0]),
    st.text(max_size=8),
)
SAMPLE_KEYS = st.sampled_from(
    ["position", "orientation", "rotmat", "stamp", "seq", "x", "y", "z", "w"]
)
ANY_JSON = st.recursive(
    SCALARS,
    lambda children: st.one_of(
        st.lists(children, max_size=5),
        st.dictionaries(st.one_of(SAMPLE_KEYS, st.text(max_size=4)), children, max_size=6),
    ),
    max_leaves=30,
)


def _matrix(q: tuple[float, float, float, float]) -> list[list[float]]:
    w, x, y, z = q
    return [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]


@st.composite
def valid_samples(draw: st.DrawFn) -> dict[str, Any]:
    """A valid raw sample document: quaternion or rotmat, optional stamp and seq."""
    position = draw(st.tuples(*[st.floats(-10.0, 10.0, allow_nan=False)] * 3))
    q = draw(unit_quaternions())
    doc: dict[str, Any] = {"position": dict(zip("xyz", position, strict=True))}
    if draw(st.booleans()):
        doc["orientation"] = dict(zip("wxyz", q, strict=True))
    else:
        doc["rotmat"] = _matrix(q)
    if draw(st.booleans()):
        doc["stamp"] = draw(st.floats(0.0, 2e9))
    if draw(st.booleans()):
        doc["seq"] = draw(st.integers(0, 2**63 - 1))
    return doc


def _scaled(doc: dict[str, Any], factor: float) -> dict[str, Any]:
    """The orientation (quaternion or matrix) scaled by ``factor`` where it is all numbers."""
    q = doc.get("orientation")
    if isinstance(q, dict) and all(type(v) is float for v in q.values()):
        doc["orientation"] = {k: v * factor for k, v in q.items()}
    r = doc.get("rotmat")
    if isinstance(r, list) and all(
        isinstance(row, list) and all(type(v) is float for v in row) for row in r
    ):
        doc["rotmat"] = [[v * factor for v in row] for row in r]
    return doc


FAR = st.sampled_from([1.7e308, -1.7e308, 1e308, 1e300, 1e9, -1e9, 1e9 + 1.0, 9.99e8, 3e8])

FIELD_PATHS = [
    ("position",),
    ("position", "x"),
    ("position", "y"),
    ("orientation",),
    ("orientation", "w"),
    ("orientation", "x"),
    ("rotmat",),
    ("rotmat", 0),
    ("rotmat", 1, 2),
    ("stamp",),
    ("seq",),
]


@st.composite
def mutated_samples(draw: st.DrawFn) -> bytes:
    """A valid sample with a few mutations: values replaced, keys dropped or added, the
    quaternion scaled off unit norm, extreme numbers, then maybe byte-level damage."""
    doc = draw(valid_samples())
    for _ in range(draw(st.integers(0, 2))):
        kind = draw(st.sampled_from(["set", "delete", "scale", "scale", "both", "extreme", "far"]))
        if kind == "far":  # every coordinate large: sums in the transform could overflow
            doc["position"] = {k: draw(FAR) for k in "xyz"}
        elif kind == "scale":
            factor = 1.0 + draw(st.floats(-3e-3, 3e-3))
            doc = _scaled(doc, factor)
        elif kind == "both":
            doc["rotmat"] = _matrix(draw(unit_quaternions()))
            doc["orientation"] = {"w": 1.0, "x": 0.0, "y": 0.0, "z": 0.0}
        else:
            path = draw(st.sampled_from(FIELD_PATHS))
            node: Any = doc
            for step in path[:-1]:
                in_dict = isinstance(node, dict) and step in node
                if in_dict or (
                    isinstance(node, list) and isinstance(step, int) and step < len(node)
                ):
                    node = node[step]
                else:
                    node = None
                    break
            last = path[-1]
            if node is None or not isinstance(node, dict | list):
                continue
            if isinstance(node, list) and not (isinstance(last, int) and last < len(node)):
                continue
            target: Any = node
            if kind == "delete" and isinstance(target, dict):
                target.pop(last, None)
            elif kind == "extreme":
                target[last] = draw(
                    st.sampled_from([1e308, -1e308, 1e9, 1e9 + 1, 2**63, -1, 2**64, 5e-324])
                )
            else:
                target[last] = draw(ANY_JSON)
    text = json.dumps(doc).encode()
    damage = draw(st.sampled_from(["none", "none", "none", "truncate", "flip", "insert"]))
    if damage == "truncate" and text:
        text = text[: draw(st.integers(0, len(text) - 1))]
    elif damage == "flip" and text:
        i = draw(st.integers(0, len(text) - 1))
        text = text[:i] + bytes([text[i] ^ draw(st.integers(1, 255))]) + text[i + 1 :]
    elif damage == "insert":
        i = draw(st.integers(0, len(text)))
        text = text[:i] + draw(st.binary(min_size=1, max_size=4)) + text[i:]
    return text


RAW_PAYLOADS = st.one_of(
    st.binary(max_size=600),
    st.binary(min_size=MAX_PAYLOAD_BYTES - 2, max_size=MAX_PAYLOAD_BYTES + 2),
    ANY_JSON.map(lambda d: json.dumps(d).encode()),
    valid_samples().map(lambda d: json.dumps(d).encode()),
    mutated_samples(),
)
RAW_BATCHES = st.lists(st.tuples(RAW_PAYLOADS, st.sampled_from(ENCODINGS)), min_size=1, max_size=25)


# --- command queries -----------------------------------------------------------------------

CHUNK_TEXT = st.text(
    alphabet=st.characters(codec="utf-8", exclude_characters="/*$?#@"),
    min_size=1,
    max_size=70,
)
TRACKER_CHUNKS = st.one_of(
    st.just(TRACKER),
    st.just(TRACKER),
    st.sampled_from(["vive2", "x" * 64, "x" * 65, "a.b", "..", "a b", "é", "vive1 "]),
    CHUNK_TEXT,
    st.sampled_from(["*", "**", "vi$*", "$*", "@vive1", "@x"]),
)
COMMAND_CHUNKS = st.one_of(
    st.sampled_from(COMMANDS),
    st.sampled_from(COMMANDS),
    st.sampled_from(["status", "teach2", "TEACH", "calibration"]),
    CHUNK_TEXT,
    st.sampled_from(["*", "**", "te$*", "@teach"]),
)
PARAM_VALUES = st.one_of(
    st.sampled_from(["1", "2", "3", "5"]),
    st.sampled_from(
        ["0", "-1", "100001", "1e3", "abc", "", "nan", "inf", "-inf", "1.5", "10" * 20]
    ),
    st.text(alphabet=st.characters(codec="utf-8", exclude_characters=";=#"), max_size=6),
)
TIMEOUT_VALUES = st.one_of(
    st.sampled_from(["0.5", "1", "0.001", "1e9"]),
    st.sampled_from(["0", "-1", "nan", "inf", "x", ""]),
)
PARAMETERS = st.one_of(
    st.just(""),
    st.just(""),
    st.just(""),
    st.sampled_from(["samples=1", "samples=2", "samples=4;timeout=1", "timeout=2"]),
    st.builds(lambda v: f"samples={v}", PARAM_VALUES),
    st.builds(lambda v: f"timeout={v}", TIMEOUT_VALUES),
    st.builds(lambda a, b: f"samples={a};timeout={b}", PARAM_VALUES, TIMEOUT_VALUES),
    st.builds(lambda a, b: f"samples={a}&timeout={b}", PARAM_VALUES, TIMEOUT_VALUES),
    st.text(alphabet=st.characters(codec="utf-8", exclude_characters="#"), max_size=12),
)


@dataclass(frozen=True)
class FuzzQuery:
    """One fuzzed command query (or put when ``put``)."""

    tracker: str
    name: str
    parameters: str
    payload: bytes | None
    encoding: str | None
    put: bool

    @property
    def key(self) -> str:
        return f"tracker/{self.tracker}/cmd/{self.name}"

    @property
    def selector(self) -> str:
        return self.key + (f"?{self.parameters}" if self.parameters else "")

    @property
    def silent(self) -> bool:
        """No reply is the documented behaviour for a verbatim ``@`` chunk: no ``*`` of the
        service's queryables matches it, so the query reaches no queryable at all."""
        return self.tracker.startswith("@") or self.name.startswith("@")

    @property
    def wildcard(self) -> bool:
        """A wildcard key: the service refuses it (``bad_request``) and runs nothing."""
        return "*" in self.tracker or "*" in self.name


QUERIES = st.builds(
    FuzzQuery,
    tracker=TRACKER_CHUNKS,
    name=COMMAND_CHUNKS,
    parameters=PARAMETERS,
    payload=st.one_of(
        st.none(), st.binary(max_size=64), ANY_JSON.map(lambda d: json.dumps(d).encode())
    ),
    encoding=st.sampled_from(ENCODINGS),
    put=st.sampled_from([False, False, False, True]),
)
QUERY_BATCHES = st.lists(QUERIES, min_size=1, max_size=8)

COMMAND_ERRORS = {
    "busy",
    "too_close",
    "collinear",
    "moved",
    "too_little_rotation",
    "pivot_residual",
    "timeout",
    "cancelled",
    "no_file",
    "invalid_file",
    "bad_request",
    "too_few_points",
    "too_many_points",
    "no_revision",
}
"""Error codes a command of the served tracker may give here (``internal`` never)."""


def expected_code(q: FuzzQuery) -> str | None:
    """The error code the routing alone decides (None: the command runs)."""
    if q.wildcard or not is_tracker_id(q.tracker):
        return "bad_request"
    if q.tracker != TRACKER:
        return "unknown_tracker"
    if q.name not in COMMANDS:
        return "bad_request"
    return None


# --- the rig -----------------------------------------------------------------------------


def circling_pose(
    _seq: int, t: float
) -> tuple[tuple[float, float, float], tuple[float, float, float, float]]:
    """A slow circle (radius 0.2 m, 4 s per turn) turning about z: teaches can succeed."""
    a = 2.0 * math.pi * t / 4.0
    position = (1.0 + 0.2 * math.cos(a), 2.0 + 0.2 * math.sin(a), 0.5 + 0.05 * math.sin(2 * a))
    return position, (math.cos(a / 4), 0.0, 0.0, math.sin(a / 4))


@dataclass
class FuzzFigures:
    """What the fuzzing did."""

    raw_payloads: int = 0
    raw_accepted: int = 0
    queries: int = 0
    puts: int = 0
    replies_ok: int = 0
    replies_err: dict[str, int] = field(default_factory=dict)
    silent: int = 0
    invalid_keys: int = 0


class FuzzRig:
    """A running service, the test's session on it, a pose checker and a raw streamer."""

    def __init__(self, service: ServiceProcess, session: zenoh.Session) -> None:
        self.service = service
        self.session = session
        self.checker = PoseChecker(session, f"tracker/{TRACKER}/homed", keep_seqs=True)
        self.streamer = RawStreamer(session, TRACKER, rate_hz=300.0, pose_fn=circling_pose)
        self.raw = session.declare_publisher(
            f"tracker/{TRACKER}/raw", congestion_control=zenoh.CongestionControl.BLOCK
        )
        self.figures = FuzzFigures()
        self._barriers = 0

    def counters(self) -> tuple[int, int]:
        """(accepted, rejected) raw samples, from a status query."""
        doc = status(self.session)
        return doc["samples"]["accepted"], doc["samples"]["rejected"]

    def check_alive(self) -> dict[str, Any]:
        """Process alive, a status reply, no pose fault, no exception logged."""
        assert self.service.proc is not None and self.service.proc.poll() is None, "\n".join(
            self.service.lines[-40:]
        )
        doc: dict[str, Any] = status(self.session)
        self.checker.assert_all_sound()
        assert_no_tracebacks(self.service)
        return doc

    def raw_batch(self, batch: Sequence[tuple[bytes, str | None]]) -> None:
        """Publish the payloads (streamer paused); each one is counted, each accepted one
        gives exactly one sound homed pose."""
        self.streamer.pause()
        self._barrier()
        accepted0, rejected0 = self.counters()
        homed0 = self.checker.count()
        for payload, encoding in batch:
            if encoding is None:
                self.raw.put(payload)
            else:
                self.raw.put(payload, encoding=zenoh.Encoding(encoding))
        total = accepted0 + rejected0 + len(batch)

        def counted() -> tuple[int, int] | None:
            now = self.counters()
            return now if sum(now) >= total else None

        done = wait_until(counted, 10.0, 0.002, f"{len(batch)} payloads counted")
        assert done is not None
        accepted, rejected = done
        assert accepted + rejected == total, (accepted, rejected, total)
        self.checker.wait_count(homed0 + accepted - accepted0, timeout_s=10.0)
        self.check_alive()
        assert self.checker.count() == homed0 + accepted - accepted0
        self.figures.raw_payloads += len(batch)
        self.figures.raw_accepted += accepted - accepted0

    def _barrier(self) -> None:
        """A valid sample with a unique seq after the streamer's last one; returns once its
        pose is back, so every earlier sample has been processed and its pose received."""
        self._barriers += 1
        seq = BARRIER_SEQ + self._barriers
        self.raw.put(raw_payload((0.5, 0.5, 0.5), seq=seq))
        self.checker.wait_seq(seq, TRACKER, 10.0)

    def query_batch(self, batch: Sequence[FuzzQuery]) -> None:
        """Issue the queries at once (streamer running), then collect every reply."""
        self.streamer.resume()
        pending: list[tuple[FuzzQuery, Any]] = []
        for q in batch:
            try:
                zenoh.KeyExpr(q.key)
            except zenoh.ZError:
                self.figures.invalid_keys += 1  # refused by zenoh itself, never sent
                continue
            kwargs: dict[str, Any] = {}
            if q.payload is not None:
                kwargs["payload"] = q.payload
                if q.encoding is not None:
                    kwargs["encoding"] = zenoh.Encoding(q.encoding)
            if q.put:
                payload = q.payload if q.payload is not None else b""
                encoding = kwargs.get("encoding")
                self.session.put(q.key, payload, encoding=encoding)
                self.figures.puts += 1
                continue
            handler = self.session.get(
                q.selector, timeout=20.0, consolidation=zenoh.ConsolidationMode.NONE, **kwargs
            )
            pending.append((q, handler))
        for q, handler in pending:
            replies = list(handler)
            self.figures.queries += 1
            if q.silent:
                assert replies == [], (q, replies)
                self.figures.silent += 1
                continue
            assert replies, f"no reply to {q.selector!r}"
            for reply in replies:
                self._check_reply(q, reply)
        self.check_alive()

    def _check_reply(self, q: FuzzQuery, reply: zenoh.Reply) -> None:
        if reply.ok is not None:
            doc = orjson.loads(reply.ok.payload.to_bytes())
            assert expected_code(q) is None, (q, doc)
            assert doc["ok"] is True and doc["command"] == q.name, doc
            self.figures.replies_ok += 1
            return
        assert reply.err is not None
        doc = orjson.loads(reply.err.payload.to_bytes())
        assert doc["ok"] is False and isinstance(doc["message"], str) and doc["message"], doc
        code = doc["error"]
        routed = expected_code(q)
        if routed is not None:
            assert code == routed, (q, doc)
        else:
            assert code in COMMAND_ERRORS, (q, doc)
            assert doc["command"] == q.name, (q, doc)
        self.figures.replies_err[code] = self.figures.replies_err.get(code, 0) + 1

    def close(self) -> None:
        """Stop the streamer; undeclare."""
        self.streamer.close()
        self.checker.close()
        with contextlib.suppress(zenoh.ZError):
            self.raw.undeclare()
