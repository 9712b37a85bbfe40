"""Fuzzing a running service with hypothesis: raw payloads and command queries (contract §5).

One service per module (homed on a rotated frame and zeroed, so every raw sample goes
through the whole transform). Raw batches: every payload is counted (accepted or
rejected by reason), every accepted one gives exactly one homed pose, and every homed
pose is sound (finite, |q| = 1 within 1e-9, w >= 0, orthonormal rotmat agreeing with q
and zyx_deg). Command batches, issued at once while a raw stream flows: every concrete
key gets at least one reply, with the error code its routing implies
(``bad_request`` for a wildcard key, an invalid tracker id or an unknown command,
``unknown_tracker``), or an ok / command error; keys with a verbatim ``@`` chunk reach
no queryable and get no reply (documented). After each batch the process is alive,
answers ``status`` and has logged no exception.
"""

from __future__ import annotations

import json
from collections.abc import Iterator

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from support.fuzz import (
    ANY_JSON,
    ENCODINGS,
    MAX_PAYLOAD_BYTES,
    QUERY_BATCHES,
    TRACKER,
    FuzzQuery,
    FuzzRig,
    circling_pose,
    mutated_samples,
)
from support.robust import command, raw_payload, status
from support.service import ServiceProcess
from support.sessions import get_json, get_json_when_ready, open_session

FUZZ = settings(
    max_examples=150,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)

# The taught frame: R_bc = Rz(30°) Ry(20°) Rx(10°), P1 at (1, 2, 0.5) in F_b [m].
R_BC = Rotation.from_euler("ZYX", [30.0, 20.0, 10.0], degrees=True)
P1 = (1.0, 2.0, 0.5)


def _in_base(p_c: tuple[float, float, float]) -> tuple[float, float, float]:
    x, y, z = R_BC.apply(p_c) + P1
    return (float(x), float(y), float(z))


@pytest.fixture(scope="module")
def rig(tmp_path_factory: pytest.TempPathFactory) -> Iterator[FuzzRig]:
    """The fuzzed service, homed and zeroed, with the test's session and a rig on it."""
    folder = tmp_path_factory.mktemp("fuzz")
    args = [
        "--avg-samples",
        "3",
        "--avg-timeout-s",
        "2",
        "--loss-timeout-s",
        "5",
        "--max-payload-bytes",
        str(MAX_PAYLOAD_BYTES),
    ]
    service = ServiceProcess(folder, args)
    service.start()
    try:
        with open_session("client", connect=[service.endpoint]) as session:
            get_json_when_ready(session, f"tracker/{TRACKER}/status")
            rig = FuzzRig(service, session)
            try:
                rig.streamer.pose_fn = None  # fixed poses while homing
                rig.streamer.resume()
                q = R_BC.as_quat()  # x, y, z, w
                held = (float(q[3]), float(q[0]), float(q[1]), float(q[2]))
                for point in [(0.0, 0.0, 0.0), (0.5, 0.0, 0.0), (0.2, 0.4, 0.0), (0.1, 0.1, 0.1)]:
                    first = rig.streamer.set_pose(_in_base(point), held)
                    rig.checker.wait_seq(first + 1, TRACKER, 10.0)
                    name = "zero" if point == (0.1, 0.1, 0.1) else "teach"
                    ok, reply = command(session, name)
                    assert ok, (point, reply)
                doc = status(session)
                assert doc["home_done"] and doc["zero_done"], doc
                rig.streamer.pose_fn = circling_pose
                yield rig
                rig.check_alive()
            finally:
                rig.close()
    finally:
        code = service.stop()
    assert code == 0, "\n".join(service.lines[-40:])
    figures = rig.figures
    print(
        f"\nfuzz: {figures.raw_payloads} raw payloads ({figures.raw_accepted} accepted), "
        f"{figures.queries} command queries + {figures.puts} puts: {figures.replies_ok} ok, "
        f"errors {dict(sorted(figures.replies_err.items()))}, {figures.silent} silent "
        f"(verbatim @ keys), {figures.invalid_keys} keys zenoh refused"
    )


RAW_ENCODINGS = st.sampled_from(ENCODINGS)


@FUZZ
@given(
    st.lists(
        st.tuples(
            st.one_of(
                st.binary(max_size=600),
                st.binary(min_size=MAX_PAYLOAD_BYTES - 2, max_size=MAX_PAYLOAD_BYTES + 2),
            ),
            RAW_ENCODINGS,
        ),
        min_size=1,
        max_size=25,
    )
)
def test_any_bytes(rig: FuzzRig, batch: list[tuple[bytes, str | None]]) -> None:
    rig.raw_batch(batch)


@FUZZ
@given(st.lists(st.tuples(ANY_JSON, RAW_ENCODINGS), min_size=1, max_size=25))
def test_any_json(rig: FuzzRig, batch: list[tuple[object, str | None]]) -> None:
    rig.raw_batch([(json.dumps(doc).encode(), encoding) for doc, encoding in batch])


@FUZZ
@given(st.lists(st.tuples(mutated_samples(), RAW_ENCODINGS), min_size=1, max_size=25))
def test_mutated_samples(rig: FuzzRig, batch: list[tuple[bytes, str | None]]) -> None:
    rig.raw_batch(batch)


def test_huge_finite_positions_are_rejected(rig: FuzzRig) -> None:
    """Regression: 1e308 m used to overflow in the transform and be published as null."""
    before = status(rig.session)["samples"]["rejected_by_reason"].get("bad_position", 0)
    payloads = [
        raw_payload((1.7e308, 1.7e308, 0.0), seq=1),
        raw_payload((1e9 + 1.0, 0.0, 0.0), seq=2),
        raw_payload((0.0, 0.0, -1e300), seq=3),
    ]
    rig.raw_batch([(p, None) for p in payloads])
    after = status(rig.session)["samples"]["rejected_by_reason"]["bad_position"]
    assert after == before + 3


@settings(FUZZ, max_examples=100)
@given(QUERY_BATCHES)
def test_command_queries(rig: FuzzRig, batch: list[FuzzQuery]) -> None:
    rig.query_batch(batch)


@pytest.mark.parametrize(
    "key",
    [
        "tracker/*/cmd/reset",
        "tracker/**/cmd/reset",
        "tracker/vive1/cmd/*",
        "tracker/vive1/cmd/**",
        "tracker/vi$*/cmd/reset",
        "tracker/vive1/cmd/res$*",
        "tracker/**",
    ],
)
def test_wildcard_command_keys_are_refused_and_run_nothing(rig: FuzzRig, key: str) -> None:
    """A command query with a wildcard key gets one ``bad_request`` and runs no command
    (status and calibration queryables may answer it as well, e.g. ``tracker/**``)."""
    rig.streamer.pause()
    before = status(rig.session)
    replies = get_json(rig.session, key, timeout_s=5.0)
    commands = [(ok, doc) for ok, doc in replies if isinstance(doc, dict) and "command" in doc]
    assert len(commands) == 1, replies
    ok, doc = commands[0]
    assert not ok and doc["error"] == "bad_request" and "nothing was run" in doc["message"], doc
    after = status(rig.session)
    for flag in ("home_done", "zero_done", "teach_point_order", "pending", "last_result"):
        assert after[flag] == before[flag], (flag, before[flag], after[flag])
    rig.check_alive()


@pytest.mark.parametrize(
    "key",
    ["tracker/@vive1/cmd/reset", "tracker/vive1/cmd/@reset", "tracker/vive1/cmd/reset/extra"],
)
def test_keys_no_queryable_matches_get_no_reply(rig: FuzzRig, key: str) -> None:
    """Documented: a verbatim ``@`` chunk (never matched by ``*``) or an extra chunk after
    the command name reaches none of the service's queryables, so there is no reply."""
    rig.streamer.pause()
    before = status(rig.session)
    assert get_json(rig.session, key, timeout_s=5.0) == []
    after = status(rig.session)
    for flag in ("home_done", "zero_done", "teach_point_order", "pending", "last_result"):
        assert after[flag] == before[flag], (flag, before[flag], after[flag])
    rig.check_alive()


@pytest.mark.parametrize(
    ("selector", "code"),
    [
        ("tracker/vive1/cmd/teach?samples=0", "bad_request"),
        ("tracker/vive1/cmd/zero?timeout=nan", "bad_request"),
        ("tracker/vive1/cmd/reset?samples=1", "bad_request"),
        ("tracker/vive1/cmd/launch", "bad_request"),
        ("tracker/a.b/cmd/reset", "bad_request"),
        ("tracker/" + "x" * 65 + "/cmd/reset", "bad_request"),
        ("tracker/vive2/cmd/reset", "unknown_tracker"),
    ],
)
def test_bad_command_queries_get_one_error(rig: FuzzRig, selector: str, code: str) -> None:
    replies = get_json(rig.session, selector, timeout_s=5.0)
    assert len(replies) == 1, replies
    ok, doc = replies[0]
    assert not ok and doc["error"] == code and doc["message"], doc


@pytest.mark.parametrize("separator", [";", "&"])
def test_parameters_separated_by_semicolon_or_ampersand(rig: FuzzRig, separator: str) -> None:
    rig.streamer.resume()
    selector = f"tracker/vive1/cmd/zero?samples=2{separator}timeout=5"
    replies = get_json(rig.session, selector, timeout_s=10.0)
    assert len(replies) == 1, replies
    ok, doc = replies[0]
    assert ok and doc["samples"] == 2, doc
    rig.check_alive()
