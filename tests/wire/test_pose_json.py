"""The hand-built homed-pose encoder equals the HomedPose model, field for field (contract §5).

The per-sample path serialises poses without pydantic; the model stays the one source of
truth of the shape: every field the model has, no other, with the values it would write.
"""

from __future__ import annotations

import orjson
from hypothesis import given
from hypothesis import strategies as st

from support.cells import WORLD, Cell, still
from support.strategies import PROPERTY_SETTINGS, unit_quaternions
from tracker_homing.contract.payloads import HomedPose
from tracker_homing.core.samples import Sample
from tracker_homing.wire.pose_json import encode_pose

COORDINATES = st.floats(-1e3, 1e3, allow_nan=False)


def _round_trip(payload: bytes) -> None:
    doc = orjson.loads(payload)
    model = HomedPose.model_validate_json(payload, strict=True)
    assert list(doc) == list(HomedPose.model_fields)
    assert model.model_dump(mode="json") == doc


@PROPERTY_SETTINGS
@given(
    p=st.tuples(COORDINATES, COORDINATES, COORDINATES),
    q=unit_quaternions(),
    seq=st.integers(0, 2**63 - 1),
    stamp=st.floats(0.0, 4e9),
    homed=st.booleans(),
    valid=st.booleans(),
)
def test_every_encoded_pose_is_a_homed_pose_of_the_model(
    p: tuple[float, float, float],
    q: tuple[float, float, float, float],
    seq: int,
    stamp: float,
    homed: bool,
    valid: bool,
) -> None:
    cell = Cell()
    if homed:
        cell.home()
    cell.th.frame_valid = valid
    pose, _ = cell.feed(Sample(p, q, stamp, seq))
    _round_trip(encode_pose("vive1", pose))


def test_poses_while_averaging_and_zeroed_too() -> None:
    cell = Cell()
    cell.home()
    cell.ok(cell.zero(still(WORLD, (0.1, 0.2, 0.3), cell_rotation := WORLD.r_bc)))
    assert cell.th.start_teach(cell.now) is None
    pose, _ = cell.feed(WORLD.raw((0.2, 0.0, 0.0), cell_rotation))
    assert pose.waiting_for_avg and pose.zero_done
    _round_trip(encode_pose("vive1", pose))
