"""Pydantic models of the JSON payloads on the wire (SPEC 5).

They are the contract and the source of the JSON Schemas in ``schemas/``. The
hot path does not validate through them: raw samples are checked by
:mod:`tracker_homing.samples` and poses are serialised directly.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

Matrix3 = list[list[float]]


class Vector3(BaseModel):
    """A position [m]."""

    model_config = ConfigDict(extra="forbid")

    x: float
    y: float
    z: float


class Quaternion(BaseModel):
    """A unit quaternion, Hamilton convention (ROS field order x, y, z, w)."""

    model_config = ConfigDict(extra="forbid")

    x: float
    y: float
    z: float
    w: float


class RawSample(BaseModel):
    """A raw tracker pose in the base-station frame F_b."""

    model_config = ConfigDict(extra="allow")

    position: Vector3 = Field(description="tracker origin in F_b [m]")
    orientation: Quaternion | None = Field(
        None, description="R_b,tr as a unit quaternion (|q| within 1e-3 of 1)"
    )
    rotmat: Matrix3 | None = Field(
        None, min_length=3, max_length=3, description="R_b,tr as a 3x3 row-major matrix"
    )
    stamp: float | None = Field(None, description="seconds (any epoch)")
    seq: int | None = Field(None, description="sequence number")


class HomedPose(BaseModel):
    """One output pose per accepted raw sample, in F_c (``frame='homed'``) or F_b (``'raw'``)."""

    tracker: str
    seq: int
    stamp: float
    frame: Literal["raw", "homed"]
    position: Vector3 = Field(description="[m]")
    orientation: Quaternion = Field(description="unit, w >= 0")
    rotmat: Matrix3
    zyx_deg: list[float] = Field(
        min_length=3, max_length=3, description="[gamma, beta, alpha] deg, R = Rz Ry Rx"
    )
    home_done: bool
    zero_done: bool
    teach_point_order: int = Field(ge=0, le=3)
    waiting_for_avg: bool
