"""`tracker-homing sim` with several trackers on one hidden base frame, driven by the
`sim goto` and `sim base` commands: real processes, samples checked against transforms
computed independently with scipy."""

from __future__ import annotations

import json
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np
import pytest
import zenoh
from scipy.spatial.transform import Rotation

from support.cli import CliProcess, run
from support.sessions import (
    Collector,
    SessionFactory,
    free_port,
    get_json,
    get_json_when_ready,
    tcp_endpoint,
)
from tracker_homing.contract.payloads import CommandError

REF_AT = (0.8, 0.1, 0.0)


@pytest.fixture
def cell(zsession: SessionFactory) -> Iterator[tuple[str, zenoh.Session]]:
    """A noise-free sim of vive1 and ref1 listening on a free port; (endpoint, a session)."""
    endpoint = tcp_endpoint(free_port())
    sim = CliProcess(
        *("sim", "--listen", endpoint, "--tracker", "vive1", "--tracker", "ref1"),
        *("--position-of", "ref1", *map(str, REF_AT), "--noise-mm", "0", "--noise-deg", "0"),
        *("--seed", "5", "--rate", "400"),
    )
    try:
        sim.wait_stderr("tracker ref1 publishing tracker/ref1/raw")
        yield endpoint, zsession("client", connect=[endpoint])
    finally:
        sim.signal_and_time()
        sim.kill()


def _truth(session: zenoh.Session, tracker: str) -> tuple[Rotation, np.ndarray, dict[str, Any]]:
    [(ok, doc)] = get_json_when_ready(session, f"tracker/{tracker}/sim/truth")
    assert ok, doc
    p = doc["p_bc"]
    return Rotation.from_matrix(np.array(doc["r_bc"])), np.array([p["x"], p["y"], p["z"]]), doc


def _raw_after(
    session: zenoh.Session, tracker: str, seq: int, count: int = 20
) -> list[dict[str, Any]]:
    with Collector(session, f"tracker/{tracker}/raw") as raw:
        raw.wait_for_match(lambda r: r.json()["seq"] >= seq + count, timeout_s=20.0)
        return [d for d in raw.values() if d["seq"] >= seq][:count]


def _assert_at(docs: Sequence[dict[str, Any]], p_b: np.ndarray, r_b: Rotation, what: str) -> None:
    assert docs
    for doc in docs:
        p, o = doc["position"], doc["orientation"]
        assert np.allclose([p["x"], p["y"], p["z"]], p_b, atol=1e-9), (what, p, p_b)
        got = Rotation.from_quat([o["x"], o["y"], o["z"], o["w"]])
        assert (got.inv() * r_b).magnitude() < 1e-9, what


def _rpy(roll: float, pitch: float, yaw: float) -> Rotation:
    return Rotation.from_euler("ZYX", [yaw, pitch, roll], degrees=True)


def test_one_sim_two_trackers_one_base_goto_and_a_bumped_base(
    cell: tuple[str, zenoh.Session],
) -> None:
    endpoint, session = cell
    r_bc, p_bc, vive_truth = _truth(session, "vive1")
    _, _, ref_truth = _truth(session, "ref1")
    assert vive_truth["r_bc"] == ref_truth["r_bc"] and vive_truth["p_bc"] == ref_truth["p_bc"]
    assert vive_truth["base_offset"]["translate_mm"] == {"x": 0.0, "y": 0.0, "z": 0.0}

    # ref1 starts where --position-of put it: p_b = p_bc + R_bc p_c.
    _assert_at(_raw_after(session, "ref1", 0), p_bc + r_bc.apply(REF_AT), r_bc, "ref1 start")

    # sim goto moves vive1 only, to a pose in F_c.
    code, stdout, stderr, _ = run(
        *("sim", "goto", "--connect", endpoint, "0.3", "-0.1", "0.05"),
        *("--rpy-deg", "10", "-20", "30"),
    )
    assert code == 0, stderr
    reply = json.loads(stdout)
    assert reply["ok"] is True and reply["tracker"] == "vive1"
    r_c = _rpy(10, -20, 30)
    p_b = p_bc + r_bc.apply([0.3, -0.1, 0.05])
    _assert_at(_raw_after(session, "vive1", reply["seq"]), p_b, r_bc * r_c, "vive1 at goto")

    # sim base on either tracker moves F_b for both: rotate about F_b's origin, then shift.
    code, stdout, stderr, _ = run(
        *("sim", "base", "--tracker", "ref1", "--connect", endpoint),
        *("--translate-mm", "20", "0", "0", "--rotate-deg", "0", "0", "2"),
    )
    assert code == 0, stderr
    moved = json.loads(stdout)
    assert set(moved["seq"]) == {"vive1", "ref1"}
    assert moved["translate_mm"] == {"x": 20.0, "y": 0.0, "z": 0.0}
    r_d, t_d = _rpy(0, 0, 2), np.array([0.02, 0.0, 0.0])
    _assert_at(
        _raw_after(session, "vive1", moved["seq"]["vive1"]),
        r_d.apply(p_b) + t_d,
        r_d * r_bc * r_c,
        "vive1 after the bump",
    )
    _assert_at(
        _raw_after(session, "ref1", moved["seq"]["ref1"]),
        r_d.apply(p_bc + r_bc.apply(REF_AT)) + t_d,
        r_d * r_bc,
        "ref1 after the bump",
    )
    # sim/truth reports the moved base: R_bc' = R_d R_bc, p_bc' = R_d p_bc + t_d.
    r_now, p_now, doc = _truth(session, "vive1")
    assert (r_now.inv() * r_d * r_bc).magnitude() < 1e-12
    assert np.allclose(p_now, r_d.apply(p_bc) + t_d, atol=1e-12)
    assert doc["base_offset"]["rotate_deg"] == {"roll": 0.0, "pitch": 0.0, "yaw": 2.0}

    # Not cumulative: zeros put F_b back where it began.
    code, stdout, _, _ = run("sim", "base", "--connect", endpoint)
    assert code == 0
    back = json.loads(stdout)["seq"]["ref1"]
    _assert_at(_raw_after(session, "ref1", back), p_bc + r_bc.apply(REF_AT), r_bc, "ref1 back")


def test_sim_controls_refuse_bad_payloads_and_unknown_trackers(
    cell: tuple[str, zenoh.Session],
) -> None:
    endpoint, session = cell
    [(ok, err)] = get_json(session, "tracker/vive1/sim/base", {"translate_mm": {"x": 1}})
    assert not ok and err["error"] == "bad_request" and err["tracker"] == "vive1"
    assert CommandError.model_validate(err).command == "sim base"  # the service's error shape
    [(ok, err)] = get_json(session, "tracker/ref1/sim/goto", b"{not json")
    assert not ok and err["error"] == "bad_request"
    assert CommandError.model_validate(err).command == "sim goto"
    code, _, stderr, _ = run(
        "sim", "goto", "--tracker", "nobody", "--connect", endpoint, "0", "0", "0", "--timeout", "1"
    )
    assert code == 3 and "no reply to sim goto of tracker/nobody" in stderr


TIP_MM = (12.0, -30.0, 150.0)


def test_a_sim_with_a_tool_moves_its_tip_and_sim_pivot_turns_about_it(
    zsession: SessionFactory,
) -> None:
    """--tip-offset-mm: the commanded point is the tip, p_b + R_b,tr t; sim pivot keeps that
    point still while the orientation turns by its tilt."""
    endpoint = tcp_endpoint(free_port())
    sim = CliProcess(
        *("sim", "--listen", endpoint, "--noise-mm", "0", "--noise-deg", "0", "--seed", "9"),
        *("--rate", "400", "--position", "0.2", "0.1", "0.0"),
        *("--tip-offset-mm", *map(str, TIP_MM)),
    )
    try:
        sim.wait_stderr("tracker vive1 publishing tracker/vive1/raw")
        session = zsession("client", connect=[endpoint])
        r_bc, p_bc, _ = _truth(session, "vive1")
        tip_b = p_bc + r_bc.apply([0.2, 0.1, 0.0])
        tip_tr = np.array(TIP_MM) / 1000.0
        # Still: the ORIGIN is the tip minus the rotated tip offset (R_b,tr = R_bc here).
        _assert_at(_raw_after(session, "vive1", 0), tip_b - r_bc.apply(tip_tr), r_bc, "start")

        code, stdout, stderr, _ = run(
            *("sim", "pivot", "--connect", endpoint, "--tilt-deg", "25", "--period-s", "0.25")
        )
        assert code == 0, stderr
        reply = json.loads(stdout)
        assert reply["ok"] is True and reply["tilt_deg"] == 25.0 and reply["period_s"] == 0.25
        docs = _raw_after(session, "vive1", reply["seq"] + 1, count=100)
        angles = []
        for doc in docs:
            p, o = doc["position"], doc["orientation"]
            r_b = Rotation.from_quat([o["x"], o["y"], o["z"], o["w"]])
            tip = np.array([p["x"], p["y"], p["z"]]) + r_b.apply(tip_tr)
            assert np.allclose(tip, tip_b, atol=1e-9), (tip, tip_b)
            angles.append(np.degrees((r_bc.inv() * r_b).magnitude()))
        assert np.allclose(angles, 25.0, atol=1e-6)  # tilted by 25° in every sample
    finally:
        sim.signal_and_time()
        sim.kill()
