"""The calibration file model (contract §6): one JSON document per tracker.

Points are stored in F_b as averaged, so the frame can be recomputed and audited. Version 2
records the key prefix the file belongs to and both spread figures of each window (the
peak, which the ``moved`` rule checks, and the RMS); version 3 records, in the homing, the
parameters its points were taught under, which may differ from those in force when the file
was saved (a zero taken after a restart with other parameters). Version 1 and 2 files are
read and upgraded (:func:`upgrade_document`). A file of any version may carry the ``tool`` a
pivot calibration found (contract §10); a file without one has no tool.
"""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any, Final, Literal

from pydantic import BaseModel, ConfigDict, Discriminator, Field, Tag

from .keys import TRACKER_ID_PATTERN
from .params import HomingParams
from .payloads import (
    FitQuality,
    FrameQuality,
    FrameUncertainty,
    Matrix3,
    Quaternion,
    ToolOffset,
    Vector3,
)

CALIBRATION_FORMAT: Final = "tracker-homing/calibration"
CALIBRATION_VERSION: Final = 3
READABLE_VERSIONS: Final = (1, 2, 3)

_MODEL = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class Window(BaseModel):
    """An averaged teach/zero window: mean pose and its spread."""

    model_config = _MODEL

    position: Vector3 = Field(description="mean position [m]")
    orientation: Quaternion = Field(description="chordal L2 mean orientation")
    samples: int = Field(ge=1)
    spread_mm: float = Field(ge=0.0, description="largest distance to the mean [mm]")
    spread_deg: float = Field(ge=0.0, description="largest angle to the mean [deg]")
    rms_mm: float = Field(ge=0.0, description="RMS distance to the mean [mm]")
    rms_deg: float = Field(ge=0.0, description="RMS angle to the mean [deg]")
    mean_covariance_m2: Matrix3 | None = Field(
        None, description="covariance of the mean position [m²]; null for a single sample"
    )


class ReferencePose(BaseModel):
    """The reference tracker's averaged raw pose in F_b when the homing completed."""

    model_config = _MODEL

    tracker: str = Field(pattern=f"^{TRACKER_ID_PATTERN}$")
    position: Vector3 = Field(description="mean position [m]")
    orientation: Quaternion = Field(description="chordal L2 mean orientation")
    samples: int = Field(ge=1)


class Homing(BaseModel):
    """The taught frame F_c: P1, P2, P3 in F_b and ``R_bc``."""

    model_config = _MODEL

    method: Literal["three_point"] = Field(
        "three_point", description="taught with the three-point method (absent in older files)"
    )
    p1: Window
    p2: Window
    p3: Window
    r_bc: Matrix3 = Field(description="R_bc, columns = F_c axes in F_b, row-major")
    quality: FrameQuality
    uncertainty: FrameUncertainty | None = Field(
        None, description="1σ of the frame; null when a window had a single sample"
    )
    reference: ReferencePose | None = Field(
        None, description="the reference tracker's pose at homing; null without one"
    )
    parameters: HomingParams = Field(
        description="the parameters P1, P2 and P3 were taught under: the points, R_bc and "
        "the quality are checked against these, whatever the parameters in force"
    )

    @property
    def origin(self) -> Vector3:
        """O_c in F_b [m]: P1."""
        return self.p1.position


class FitPoint(BaseModel):
    """A point of a fitted frame: its known position in F_c and the window measured there."""

    model_config = _MODEL

    at_c: Vector3 = Field(description="the point's known position in F_c [m]")
    window: Window = Field(description="the averaged window measured at it, in F_b")


class FittedHoming(BaseModel):
    """The frame F_c fitted by rigid least squares to 3-32 points of known position in F_c."""

    model_config = _MODEL

    method: Literal["fitted"]
    points: list[FitPoint] = Field(description="the points it was fitted to, in the order taught")
    origin: Vector3 = Field(description="O_c in F_b [m]")
    r_bc: Matrix3 = Field(description="R_bc, columns = F_c axes in F_b, row-major")
    quality: FitQuality
    uncertainty: FrameUncertainty | None = Field(
        None, description="1σ of the frame; null when a window had a single sample"
    )
    reference: ReferencePose | None = Field(
        None, description="the reference tracker's pose at the first point; null without one"
    )
    parameters: HomingParams = Field(
        description="the parameters the points were taught and fitted under"
    )


def _method(value: Any) -> str:
    """Which model a homing is: ``method`` (absent in files older than it: three-point)."""
    method = value.get("method") if isinstance(value, dict) else getattr(value, "method", None)
    return "fitted" if method == "fitted" else "three_point"


AnyHoming = Annotated[
    Annotated[Homing, Tag("three_point")] | Annotated[FittedHoming, Tag("fitted")],
    Discriminator(_method),
]
"""A taught frame, by either method (``method`` tells which)."""


class ZeroOffset(BaseModel):
    """Zero offset (p0, R0), taken on the homed pose (``frame='homed'``) or the raw one."""

    model_config = _MODEL

    frame: Literal["raw", "homed"]
    position: Vector3 = Field(description="p0 [m]")
    orientation: Quaternion = Field(description="R0")
    samples: int = Field(ge=1, description="samples averaged (P1's with zero_after_home)")
    spread_mm: float = Field(ge=0.0, description="largest distance to the mean [mm]")
    spread_deg: float = Field(ge=0.0, description="largest angle to the mean [deg]")
    rms_mm: float = Field(ge=0.0, description="RMS distance to the mean [mm]")
    rms_deg: float = Field(ge=0.0, description="RMS angle to the mean [deg]")


class CalibrationState(BaseModel):
    """Homing, zeroing and the tool tip in force; each may be absent."""

    model_config = _MODEL

    homing: AnyHoming | None = None
    zero: ZeroOffset | None = None
    tool: ToolOffset | None = Field(
        None,
        description="the tool tip (pivot calibration): every position is the tip's; null: "
        "positions are the tracker origin's",
    )


class Calibration(CalibrationState):
    """The calibration file of one tracker."""

    format: Literal["tracker-homing/calibration"] = CALIBRATION_FORMAT
    version: Literal[3] = CALIBRATION_VERSION
    prefix: str = Field(description="the key prefix of the service that wrote it")
    tracker: str = Field(pattern=f"^{TRACKER_ID_PATTERN}$")
    saved_at: datetime | None = Field(
        description="when the file was written; null for a state in memory never saved"
    )
    parameters: HomingParams = Field(
        description="the parameters in force when saved: the zero offset is checked against "
        "these (the homing against its own)"
    )


def upgrade_document(doc: dict[str, Any], prefix: str) -> dict[str, Any]:
    """A version-1 or version-2 document as version 3 (unchanged when it is neither).

    Version 1 had no ``prefix`` (the file is taken to belong to ``prefix``, the one it is
    loaded for) and one spread figure per window, the RMS: it becomes ``rms_*`` and, the peak
    being unknown, also ``spread_*``. Versions 1 and 2 had one set of parameters, which the
    homing was taught under: it becomes the homing's ``parameters`` too.
    """
    version = doc.get("version")
    if isinstance(version, bool) or version not in (1, 2):
        return doc

    def window(w: Any) -> Any:
        if version != 1 or not isinstance(w, dict) or "rms_mm" in w or "rms_deg" in w:
            return w
        return {**w, "rms_mm": w.get("spread_mm"), "rms_deg": w.get("spread_deg")}

    upgraded = {**doc, "version": 3} | ({"prefix": prefix} if version == 1 else {})
    homing = doc.get("homing")
    if isinstance(homing, dict):
        upgraded["homing"] = {
            **homing,
            **{p: window(homing.get(p)) for p in ("p1", "p2", "p3") if p in homing},
            "parameters": homing.get("parameters", doc.get("parameters")),
        }
    if isinstance(doc.get("zero"), dict):
        upgraded["zero"] = window(doc["zero"])
    return upgraded


HISTORY_KEPT: Final = 100
"""Entries kept in ``{name}.history.jsonl``: the last ones."""


class HistoryEntry(BaseModel):
    """One line of ``{name}.history.jsonl``: a calibration as it was saved (contract §10)."""

    model_config = _MODEL

    revision: int = Field(
        ge=1, description="1, 2, 3, … with every save of the tracker, never reused"
    )
    saved_at: float = Field(description="when it was saved (UNIX time) [s]")
    kind: str = Field(description="the command whose save made it: teach, fit, zero, load, …")
    method: Literal["three_point", "fitted"] | None = Field(
        description="how its frame was taught; null: no homing"
    )
    quality: FrameQuality | FitQuality | None = Field(description="the homing's quality figures")
    uncertainty: FrameUncertainty | None = Field(description="the homing's 1σ uncertainty")
    tool: dict[str, Any] | None = Field(None, description="the tool tip saved with it; null: none")
    calibration: Calibration = Field(description="the calibration saved, as in the file")
