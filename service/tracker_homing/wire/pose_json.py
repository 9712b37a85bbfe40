"""The homed-pose payload (contract §5), encoded on the per-sample path.

Hand-built for speed: a test checks that it equals the ``HomedPose`` model's serialisation
field for field, so the model stays the one source of truth of its shape.
"""

from __future__ import annotations

import orjson

from ..contract.payloads import quaternion_json, vector_json
from ..core.homing import OutputPose


def encode_pose(tracker: str, pose: OutputPose) -> bytes:
    """The ``homed`` JSON of one output pose (orientation as x, y, z, w)."""
    return orjson.dumps(
        {
            "tracker": tracker,
            "seq": pose.seq,
            "stamp": pose.stamp,
            "frame": pose.frame,
            "position": vector_json(pose.position),
            "orientation": quaternion_json(pose.orientation),
            "rotmat": pose.rotmat,
            "zyx_deg": pose.zyx_deg,
            "home_done": pose.home_done,
            "zero_done": pose.zero_done,
            "teach_point_order": pose.teach_point_order,
            "waiting_for_avg": pose.waiting_for_avg,
            "frame_valid": pose.frame_valid,
        }
    )
