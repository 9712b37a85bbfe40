"""Homing parameters (contract §2): the one declaration of their names, defaults, bounds and units.

Settings, environment variables, the TOML file, ``serve`` flags and their help are derived
from these fields; every bound is a sane range for a real cell, so that no value can make
the service spin, overflow or accept nonsense.
"""

from __future__ import annotations

from typing import Final

from pydantic import BaseModel, ConfigDict, Field

MAX_WINDOW: Final = 100_000
"""Most samples one teach, zero or verify window may average (``avg_samples``, ``?samples=``)."""
MAX_PIVOT_WINDOW: Final = 20_000
"""Most samples one pivot window may hold (``pivot_samples``, ``?samples=``): its solution and
its rotation range are computed under the tracker's lock."""


class HomingParams(BaseModel):
    """The block's parameters plus the checks a real cell needs."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    avg_samples: int = Field(
        100, ge=1, le=MAX_WINDOW, description="samples averaged per teach, zero and verify"
    )
    zero_after_home: bool = Field(False, description="zero the orientation at P1 after homing")
    min_point_distance_m: float = Field(
        0.02, ge=0.001, le=100.0, description="P2 and P3 must be at least this far from P1 [m]"
    )
    min_axis_angle_deg: float = Field(
        5.0, ge=0.1, le=89.0, description="P3 must be at least this far from the X axis [deg]"
    )
    max_spread_mm: float = Field(
        5.0,
        ge=0.01,
        le=1000.0,
        description="a window with a position farther than this from its mean is refused [mm]",
    )
    max_spread_deg: float = Field(
        2.0,
        ge=0.01,
        le=180.0,
        description="a window with an orientation farther than this from its mean is refused [deg]",
    )
    avg_timeout_s: float = Field(
        10.0, ge=0.1, le=3600.0, description="a teach/zero/verify not complete after this fails [s]"
    )
    verify_tolerance_mm: float = Field(
        2.0,
        ge=0.01,
        le=1000.0,
        description="a verified point farther than this from its taught position is out of "
        "tolerance [mm]",
    )
    fit_outlier_mm: float = Field(
        2.0,
        ge=0.01,
        le=1000.0,
        description="a point of a fitted frame farther than this from the fit is an outlier [mm]",
    )
    reference_drift_mm: float = Field(
        3.0,
        ge=0.01,
        le=1000.0,
        description="a reference tracker moved more than this since homing: F_b moved [mm]",
    )
    reference_drift_deg: float = Field(
        0.5,
        ge=0.01,
        le=180.0,
        description="a reference tracker turned more than this since homing: F_b moved [deg]",
    )
    pivot_samples: int = Field(
        500,
        ge=10,
        le=MAX_PIVOT_WINDOW,
        description="samples collected per pivot calibration of the tool tip",
    )
    pivot_min_rotation_deg: float = Field(
        20.0,
        ge=1.0,
        le=180.0,
        description="a pivot window whose orientations span less than this is refused [deg]",
    )
    pivot_max_rms_mm: float = Field(
        1.0,
        ge=0.01,
        le=100.0,
        description="a pivot solution with a larger RMS residual is refused [mm]",
    )
