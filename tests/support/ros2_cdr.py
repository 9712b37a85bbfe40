"""ROS 2 messages laid out by hand, as the CDR specification has them: test inputs that do not
come from the code under test (nor from rosbags, which it uses)."""

from __future__ import annotations

import struct


def pose_stamped_cdr(
    position: tuple[float, float, float],
    xyzw: tuple[float, float, float, float],
    sec: int,
    nanosec: int,
    frame: bytes = b"world",
    big_endian: bool = False,
) -> bytes:
    """A PoseStamped laid out by hand as the CDR spec has it (not by rosbags)."""
    order = ">" if big_endian else "<"
    name = frame + b"\x00"
    body = struct.pack(f"{order}iI", sec, nanosec) + struct.pack(f"{order}I", len(name)) + name
    body += b"\x00" * (-len(body) % 8)  # float64s align to 8 from the body's start
    body += struct.pack(f"{order}7d", *position, *xyzw)
    return (b"\x00\x00" if big_endian else b"\x00\x01") + b"\x00\x00" + body
