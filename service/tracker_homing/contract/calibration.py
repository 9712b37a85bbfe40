"""The calibration file model (SPEC 6): one JSON document per tracker.

Points are stored in F_b as averaged, so the frame can be recomputed and audited.
"""

from __future__ import annotations

from datetime import datetime
from typing import Final, Literal

from pydantic import BaseModel, ConfigDict, Field

from .params import HomingParams
from .payloads import Matrix3, Quaternion, Vector3

CALIBRATION_FORMAT: Final = "tracker-homing/calibration"
CALIBRATION_VERSION: Final = 1


class Window(BaseModel):
    """An averaged teach/zero window: mean pose and its spread."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    position: Vector3 = Field(description="mean position [m]")
    orientation: Quaternion = Field(description="chordal L2 mean orientation")
    samples: int = Field(ge=1)
    spread_mm: float = Field(ge=0.0, description="RMS distance to the mean [mm]")
    spread_deg: float = Field(ge=0.0, description="RMS angle to the mean [deg]")


class FrameQualityModel(BaseModel):
    """|P1P2|, |P1P3| [m] and the angle between P1→P2 and P1→P3 [deg]."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    p1_p2_m: float
    p1_p3_m: float
    angle_deg: float


class Homing(BaseModel):
    """The taught frame F_c: P1, P2, P3 in F_b and ``R_bc``."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    p1: Window
    p2: Window
    p3: Window
    r_bc: Matrix3 = Field(description="R_bc, columns = F_c axes in F_b, row-major")
    quality: FrameQualityModel


class ZeroOffset(BaseModel):
    """Zero offset (p0, R0), taken on the homed pose (``frame='homed'``) or the raw one."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    frame: Literal["raw", "homed"]
    position: Vector3 = Field(description="p0 [m]")
    orientation: Quaternion = Field(description="R0")
    samples: int = Field(ge=0, description="0 when set by zero_after_home from P1")
    spread_mm: float = Field(ge=0.0)
    spread_deg: float = Field(ge=0.0)


class CalibrationState(BaseModel):
    """Homing and zeroing in force; either may be absent."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    homing: Homing | None = None
    zero: ZeroOffset | None = None


class Calibration(CalibrationState):
    """The calibration file of one tracker."""

    format: Literal["tracker-homing/calibration"] = CALIBRATION_FORMAT
    version: Literal[1] = CALIBRATION_VERSION
    tracker: str
    saved_at: datetime | None = Field(
        description="when the file was written; null for a state in memory never saved"
    )
    parameters: HomingParams = Field(description="parameters in force when saved (for audit)")
