"""Homing parameters (SPEC 2), validated once when the service starts."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field


class HomingParams(BaseModel):
    """The block's parameters plus the checks a real cell needs."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    avg_samples: int = Field(100, ge=1, le=100_000, description="samples averaged per teach/zero")
    zero_after_home: bool = Field(False, description="zero the orientation at P1 after homing")
    min_point_distance_m: float = Field(
        0.02, gt=0.0, description="P2 and P3 must be at least this far from P1 [m]"
    )
    min_axis_angle_deg: float = Field(
        5.0, gt=0.0, lt=90.0, description="P3 must be this far [deg] from the X axis"
    )
    max_spread_mm: float = Field(
        5.0, gt=0.0, description="max RMS position spread of a window [mm]"
    )
    max_spread_deg: float = Field(
        2.0, gt=0.0, description="max RMS orientation spread of a window [deg]"
    )
    avg_timeout_s: float = Field(
        10.0, gt=0.0, description="a teach/zero not complete after this fails [s]"
    )
