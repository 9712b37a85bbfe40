"""The console's pure parts: payloads back into F_b and F_c (scipy as reference), and its words."""

from __future__ import annotations

from typing import Any

import numpy as np
import orjson
import pytest
import zenoh
from scipy.spatial.transform import Rotation

from support.mimic import ok_reply, status_document
from tracker_homing.console.link import GONE_KEPT, ServiceLink
from tracker_homing.console.poses import (
    NOT_TAUGHT,
    PoseSample,
    Taught,
    base_pose,
    frame_b_in_c,
    frame_c_in_b,
    pose_sample,
    taught_of,
    unzeroed,
)
from tracker_homing.console.words import (
    Result,
    describe_outcome,
    next_teach_point,
    outcome_tone,
    pose_numbers,
    state_sentence,
)
from tracker_homing.contract.calibration import Calibration
from tracker_homing.contract.payloads import CommandError, CommandReply, HomedPose, Status
from tracker_homing.contract.reading import Unreadable, read

RNG = np.random.default_rng(14)


def parse_pose(doc: Any) -> PoseSample:
    return pose_sample(read(HomedPose, doc, "the homed pose"))


def parse_calibration(doc: Any) -> Taught:
    return taught_of(read(Calibration, doc, "the calibration"))


def parse_status(doc: Any) -> Status:
    return read(Status, doc, "the status")


def _result(doc: dict[str, Any]) -> Result:
    """A reply as the console reads it: an ok reply, or an error reply."""
    reply: Result = read(CommandReply if doc["ok"] else CommandError, doc, "the reply")
    return reply


def _xyz(v: Any) -> dict[str, float]:
    return dict(zip("xyz", map(float, v), strict=True))


def _quat(r: Rotation) -> dict[str, float]:
    x, y, z, w = r.as_quat()
    return {"x": float(x), "y": float(y), "z": float(z), "w": float(w)}


def _pose_doc(frame: str, zero_done: bool, p: Any, r: Rotation) -> dict[str, Any]:
    return {
        "tracker": "vive1",
        "seq": 1,
        "stamp": 0.0,
        "frame": frame,
        "position": _xyz(p),
        "orientation": _quat(r),
        "rotmat": r.as_matrix().tolist(),
        "zyx_deg": r.as_euler("ZYX", degrees=True).tolist(),
        "home_done": frame == "homed",
        "zero_done": zero_done,
        "teach_point_order": 3 if frame == "homed" else 0,
        "waiting_for_avg": False,
        "frame_valid": True,
    }


WINDOW = {"samples": 50, "spread_mm": 0.3, "spread_deg": 0.05, "rms_mm": 0.1, "rms_deg": 0.02}


def _calibration_doc(r_bc: Rotation | None, points: list[Any], zero: Any = None) -> dict[str, Any]:
    homing = None
    if r_bc is not None:
        homing = {
            **{
                f"p{n}": {"position": _xyz(p), "orientation": _quat(r_bc), **WINDOW}
                for n, p in zip((1, 2, 3), points, strict=True)
            },
            "r_bc": r_bc.as_matrix().tolist(),
            "quality": {"p1_p2_m": 0.5, "p1_p3_m": 0.45, "angle_deg": 63.4},
            "parameters": {},
        }
    return {
        "prefix": "tracker",
        "tracker": "vive1",
        "saved_at": None,
        "parameters": {},
        "homing": homing,
        "zero": zero,
    }


@pytest.mark.parametrize("trial", range(20))
def test_a_zeroed_homed_pose_reads_back_in_f_b_and_f_c(trial: int) -> None:
    r_bc = Rotation.random(random_state=100 + trial)
    p1 = RNG.uniform(-3, 3, 3)
    points = [p1, p1 + r_bc.apply([0.5, 0, 0]), p1 + r_bc.apply([0.2, 0.4, 0])]
    p_b, r_b = RNG.uniform(-3, 3, 3), Rotation.random(random_state=200 + trial)
    p0, r0 = RNG.uniform(-1, 1, 3), Rotation.random(random_state=300 + trial)
    # SPEC 3, computed here with scipy: homed, then zeroed
    p_c, r_c = r_bc.inv().apply(p_b - p1), r_bc.inv() * r_b
    p_out, r_out = p_c - p0, r_c * r0.inv()
    zero = {
        "frame": "homed",
        "position": _xyz(p0),
        "orientation": _quat(r0),
        **WINDOW,
    }
    taught = parse_calibration(_calibration_doc(r_bc, points, zero))
    sample = parse_pose(_pose_doc("homed", True, p_out, r_out))
    assert sample is not None
    in_c = unzeroed(sample, taught)
    in_b = base_pose(sample, taught)
    assert in_c is not None and in_b is not None
    np.testing.assert_allclose(in_c.position, p_c, atol=1e-9)
    np.testing.assert_allclose(in_c.rotation, r_c.as_matrix(), atol=1e-9)
    np.testing.assert_allclose(in_b.position, p_b, atol=1e-9)
    np.testing.assert_allclose(in_b.rotation, r_b.as_matrix(), atol=1e-9)
    f_c, f_b = frame_c_in_b(taught), frame_b_in_c(taught)
    assert f_c is not None and f_b is not None
    np.testing.assert_allclose(f_b.rotation @ f_c.rotation, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(f_b.rotation @ f_c.position + f_b.position, 0.0, atol=1e-9)
    x, y, z, gamma, beta, alpha = pose_numbers(in_c)
    np.testing.assert_allclose([x, y, z], p_c * 1000.0, atol=1e-6)
    np.testing.assert_allclose([gamma, beta, alpha], r_c.as_euler("ZYX", degrees=True), atol=1e-7)


def test_a_raw_zeroed_pose_reads_back_in_f_b() -> None:
    p_b, r_b = np.array([1.0, 2.0, 0.5]), Rotation.from_euler("xyz", [10, 20, 30], degrees=True)
    p0, r0 = np.array([0.1, -0.2, 0.3]), Rotation.from_euler("z", 40, degrees=True)
    zero = {
        "frame": "raw",
        "position": _xyz(p0),
        "orientation": _quat(r0),
        **WINDOW,
    }
    sample = parse_pose(_pose_doc("raw", True, p_b - p0, r_b * r0.inv()))
    assert sample is not None
    in_b = base_pose(sample, parse_calibration(_calibration_doc(None, [], zero)))
    assert in_b is not None
    np.testing.assert_allclose(in_b.position, p_b, atol=1e-12)
    np.testing.assert_allclose(in_b.rotation, r_b.as_matrix(), atol=1e-12)


def test_a_pose_the_calibration_shown_cannot_explain_reads_as_none() -> None:
    homed = parse_pose(_pose_doc("homed", False, [0.1, 0.2, 0.3], Rotation.identity()))
    zeroed = parse_pose(_pose_doc("raw", True, [0.1, 0.2, 0.3], Rotation.identity()))
    assert homed is not None and zeroed is not None
    assert base_pose(homed, NOT_TAUGHT) is None  # homed, but no frame read yet
    assert base_pose(zeroed, NOT_TAUGHT) is None  # zeroed, but no zero read yet


@pytest.mark.parametrize(
    ("junk", "named"),
    [
        (None, "the homed pose"),
        ("x", "the homed pose"),
        ({"position": {"x": 0, "y": 0, "z": 0}}, "tracker"),
        ({**_pose_doc("raw", False, [0, 0, 0], Rotation.identity()), "frame": "moon"}, "frame"),
        (
            {**_pose_doc("raw", False, [0, 0, 0], Rotation.identity()), "rotmat": [[1, 0, 0]]},
            "rotmat",
        ),
        (
            {**_pose_doc("raw", False, [0, 0, 0], Rotation.identity()), "position": {"x": "a"}},
            "position",
        ),
        ({**_pose_doc("raw", False, [0, 0, 0], Rotation.identity()), "zyx_deg": [1, 2]}, "zyx_deg"),
    ],
)
def test_a_pose_that_is_not_the_contracts_is_refused_by_name(junk: Any, named: str) -> None:
    with pytest.raises(Unreadable, match=named):
        parse_pose(junk)


@pytest.mark.parametrize(
    "junk", [None, 1, "x", [], {}, {"tracker": "../etc"}, {"tracker": 5}, {"tracker": "a/b"}]
)
def test_a_status_that_is_not_the_contracts_is_refused(junk: Any) -> None:
    with pytest.raises(Unreadable, match="the status does not match the contract"):
        parse_status(junk)


def test_a_status_of_a_newer_service_reads_and_a_renamed_field_is_named() -> None:
    """Unknown fields are ignored (an older console, a newer service); a field the console
    needs under another name is named, never read as a default."""
    newer = parse_status({**_status(), "a_field_of_tomorrow": {"x": 1}})
    assert newer.tracker == "vive1" and newer.teach_point_order == 0
    renamed = _status()
    renamed["homed"] = renamed.pop("home_done")
    with pytest.raises(Unreadable, match="home_done: Field required"):
        parse_status(renamed)


def _status(**fields: Any) -> dict[str, Any]:
    quiet = {
        "teach_point_order": 0,
        "waiting_for_avg": False,
        "pending": None,
        "last_result": None,
        "last_error": None,
        "parameters": {"avg_timeout_s": 10.0},
    }
    fields = {**quiet, **fields}
    return status_document(fields.pop("tracker", "vive1"), **fields)


@pytest.mark.parametrize(
    ("fields", "sentence"),
    [
        ({}, "Move the tracker to P1, the origin of the frame, and press Teach P1."),
        (
            {"teach_point_order": 1},
            "Move the tracker to P2, a point on the +X axis, and press Teach P2.",
        ),
        (
            {"teach_point_order": 2},
            "Move the tracker to P3, any point on the +Y side of the X axis, and press Teach P3.",
        ),
        (
            {"teach_point_order": 3, "home_done": True},
            "Homing done: poses are in the taught "
            "frame F_c. Verify a point, Zero, or press Teach P1 to teach the frame again.",
        ),
        (
            {"teach_point_order": 1, "home_done": True},
            "Re-teaching (the previous homing stays in "
            "force until P3 is stored): move the tracker to P2, a point on the +X axis, and press "
            "Teach P2.",
        ),
        (
            {
                "pending": {
                    "command": "teach",
                    "point": 2,
                    "collected": 37,
                    "target": 100,
                    "source": "query",
                }
            },
            "Averaging P2: hold the tracker still (37 of 100 samples).",
        ),
        (
            {"tracking": "lost"},
            "Tracking lost: bring the tracker back into view of the base stations.",
        ),
    ],
)
def test_the_state_in_words(fields: dict[str, Any], sentence: str) -> None:
    status = parse_status(_status(**fields))
    assert state_sentence("vive1", status, alive=True) == sentence


def test_the_next_point_and_a_tracker_nobody_serves() -> None:
    orders = {0: 1, 1: 2, 2: 3, 3: 1}
    for order, point in orders.items():
        assert next_teach_point(parse_status(_status(teach_point_order=order))) == point
    assert state_sentence("vive1", None, alive=False).startswith("No service is serving vive1")


def test_results_in_words() -> None:
    homed = ok_reply(
        "teach",
        "P3 stored; homing done",
        tracker="vive1",
        point=3,
        samples=100,
        spread_mm=0.31,
        spread_deg=0.052,
        quality={"p1_p2_m": 0.5, "p1_p3_m": 0.4472, "angle_deg": 63.43},
        uncertainty=None,
    )
    assert describe_outcome(_result(homed)) == (
        "P3 stored; homing done (|P1P2| 500.0 mm, |P1P3| 447.2 mm, angle 63.4°; "
        "100 samples, spread 0.31 mm / 0.052°)"
    )
    refusal = {
        "ok": False,
        "command": "teach",
        "error": "too_close",
        "message": "P2 is 5.0 mm",
        "tracker": "vive1",
    }
    assert describe_outcome(_result(refusal)) == "Teach refused (too_close): P2 is 5.0 mm"
    lost = {**refusal, "error": "reference_lost", "message": "P3 refused: ref1 is not tracked"}
    assert describe_outcome(_result(lost)) == (
        "Teach refused (reference_lost): P3 refused: ref1 is not tracked"
    )
    verify = ok_reply(
        "verify",
        "P2 verified",
        tracker="vive1",
        point=2,
        deviation_mm=4.02,
        deviation_c_mm={"x": 4.0, "y": -0.3, "z": 0.25},
        tolerance_mm=2.0,
        within_tolerance=False,
    )
    assert describe_outcome(_result(verify)) == (
        "Verify P2: deviation 4.02 mm (x +4.00, y -0.30, z +0.25 mm along F_c): "
        "OUTSIDE the 2 mm tolerance"
    )


def test_a_status_reply_older_than_a_publication_is_dropped() -> None:
    """A query's reply (0 samples, tracking never) that lands after the publication it
    predates (1 sample, ok) must not bring the old state back."""
    link = ServiceLink(zenoh.Config(), "tracker", "nowhere")  # never started: no session
    try:
        link.served("vive1", True)  # its alive token
        counted = {"rejected": 0, "rejected_by_reason": {}}
        newer = _status(tracking="ok", samples={"accepted": 1, **counted})
        older = _status(tracking="never", samples={"accepted": 0, **counted})
        link._store_status("vive1", orjson.dumps(newer))
        link._store_status("vive1", orjson.dumps(older))
        status = link.snapshot("vive1").status
        assert status is not None and status.tracking == "ok"
        link._store_status("vive1", orjson.dumps({**newer, "tracking": "lost"}))
        status = link.snapshot("vive1").status
        assert status is not None and status.tracking == "lost"  # as many samples: newer
    finally:
        link.close()


def test_a_verify_outside_its_tolerance_reads_as_a_warning() -> None:
    outside = ok_reply("verify", "P2 verified", tracker="vive1", point=2, within_tolerance=False)
    assert outcome_tone(_result(outside)) == "warning"
    assert outcome_tone(_result({**outside, "within_tolerance": True})) == "ok"
    assert outcome_tone(_result(ok_reply("zero", "zeroed", tracker="vive1"))) == "ok"
    refused = {"ok": False, "command": "teach", "error": "too_close", "message": "too close"}
    assert outcome_tone(_result({**refused, "tracker": "vive1"})) == "error"


def test_the_tracker_list_follows_liveliness_and_keeps_the_newest_gone() -> None:
    link = ServiceLink(zenoh.Config(), "tracker", "nowhere")  # never started: no session
    try:
        ghosts = [f"ghost{n:03d}" for n in range(300)]
        for ghost in ghosts:
            link.served(ghost, True)
            link._store_status(ghost, orjson.dumps(_status(tracker=ghost)))
        assert link.trackers() == ghosts
        link._store_status("stranger", orjson.dumps(_status(tracker="stranger")))
        assert "stranger" not in link.trackers()  # a status alone announces nothing
        for ghost in ghosts:
            link.served(ghost, False)
        assert link.trackers() == []
        link.served("vive1", True)
        assert link.trackers() == ["vive1"]
        kept = [g for g in ghosts if link.snapshot(g).status is not None]
        assert kept == ghosts[-GONE_KEPT:]  # the oldest gone went first
        assert not link.snapshot(ghosts[-1]).alive
    finally:
        link.close()


def test_a_renamed_field_is_said_on_the_console_not_shown_blank() -> None:
    """A service whose model renamed ``home_done`` (to ``homed``): the console keeps no status
    built of defaults but says which field it misses, in the tracker's ``problem`` (the page
    shows it in the state line); a readable status clears it."""
    link = ServiceLink(zenoh.Config(), "tracker", "nowhere")  # never started: no session
    try:
        link.served("vive1", True)
        renamed = _status(teach_point_order=2)
        renamed["homed"] = renamed.pop("home_done")
        link._store_status("vive1", orjson.dumps(renamed))
        shown = link.snapshot("vive1")
        assert shown.status is None
        assert shown.problem is not None
        assert "the status of vive1 does not match the contract" in shown.problem
        assert "home_done: Field required" in shown.problem
        link._store_status("vive1", orjson.dumps(_status(teach_point_order=2)))
        shown = link.snapshot("vive1")
        assert shown.problem is None
        assert shown.status is not None and shown.status.teach_point_order == 2
    finally:
        link.close()
