"""The taught frame in the conventions of the systems people paste it into (contract §10).

The frame exported is F_c expressed in F_b: the rotation R_bc (columns: F_c's axes in F_b) and
the origin of F_c in F_b [m], so that x_b = R_bc x_c + t_bc. ``inverse`` gives F_b in F_c
(R_cb = R_bcᵀ, t_cb = −R_bcᵀ t_bc). Every number is written with ``repr`` (the shortest text
that reads back as the same double), so nothing is lost in the text.

Conventions (angles of a rotation R, each robot's own units):

- ``matrix``: the 4×4 homogeneous transform, row by row [m].
- ``xyz-quat``: ``x y z qx qy qz qw`` [m], unit quaternion with qw ≥ 0.
- ``kuka``: KUKA FRAME ``{X, Y, Z, A, B, C}`` [mm, deg]: R = Rz(A) Ry(B) Rx(C).
- ``abb``: ABB RAPID ``wobjdata`` whose user frame is the pose ``[[x, y, z], [q1, q2, q3, q4]]``
  [mm], q1 the scalar part (≥ 0).
- ``fanuc``: FANUC user frame ``X Y Z W P R`` [mm, deg]: W, P, R turn about the fixed X, Y, Z
  axes in that order, R = Rz(R) Ry(P) Rx(W).
- ``urdf``: ``<origin xyz="x y z" rpy="r p y"/>`` [m, rad], R = Rz(y) Ry(p) Rx(r).
- ``tf2``: the arguments of ROS 2's ``static_transform_publisher`` (``--x … --qw …
  --frame-id PARENT --child-frame-id CHILD``) [m].
- ``json``: parent, child, translation, rotation (quaternion x, y, z, w) and the 4×4 matrix.

At gimbal lock (middle angle ±90°) the last angle is 0 (:func:`matrix_to_zyx_deg`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final, get_args

import orjson

from ..contract.calibration import AnyHoming
from ..contract.payloads import CommandFailure, ExportFormat, ExportResult
from ..core.homing import failure
from ..core.rotations import Mat3, Quat, Vec3, matrix_to_quat, matrix_to_zyx_deg

EXPORT_FORMATS: Final[tuple[ExportFormat, ...]] = get_args(ExportFormat)


@dataclass(frozen=True)
class FramePose:
    """A frame ``child`` in a frame ``parent``: x_parent = rotation x_child + translation."""

    rotation: Mat3
    translation: Vec3
    """[m]"""
    parent: str
    child: str

    def inverse(self) -> FramePose:
        """``parent`` in ``child``: the transposed rotation and −Rᵀ t."""
        r = self.rotation
        transposed: Mat3 = (
            (r[0][0], r[1][0], r[2][0]),
            (r[0][1], r[1][1], r[2][1]),
            (r[0][2], r[1][2], r[2][2]),
        )
        t = self.translation
        moved = tuple(-(row[0] * t[0] + row[1] * t[1] + row[2] * t[2]) for row in transposed)
        return FramePose(transposed, moved, self.child, self.parent)  # type: ignore[arg-type]

    def matrix(self) -> list[list[float]]:
        """The 4×4 homogeneous transform, row by row."""
        rows = [[*row, t] for row, t in zip(self.rotation, self.translation, strict=True)]
        return [*rows, [0.0, 0.0, 0.0, 1.0]]

    def quaternion(self) -> Quat:
        """(w, x, y, z), unit, w ≥ 0."""
        w, x, y, z = matrix_to_quat(self.rotation)
        return (w, x, y, z) if w >= 0.0 else (-w, -x, -y, -z)


def taught_frame(homing: AnyHoming, parent: str, child: str) -> FramePose:
    """F_c in F_b of a homing: R_bc, and the origin of F_c (P1, or the fitted origin) as the
    translation."""
    r = homing.r_bc
    rotation: Mat3 = (
        (r[0][0], r[0][1], r[0][2]),
        (r[1][0], r[1][1], r[1][2]),
        (r[2][0], r[2][1], r[2][2]),
    )
    origin = homing.origin
    return FramePose(rotation, (origin.x, origin.y, origin.z), parent, child)


def _num(value: float) -> str:
    """Full double precision, with no negative zero."""
    return repr(value + 0.0)


def _nums(values: tuple[float, ...] | list[float]) -> str:
    return " ".join(_num(v) for v in values)


def export_frame(frame: FramePose, fmt: ExportFormat) -> str:
    """``frame`` as text in the convention ``fmt`` (one of :data:`EXPORT_FORMATS`)."""
    t = frame.translation
    mm = tuple(v * 1000.0 for v in t)
    w, x, y, z = frame.quaternion()
    gamma, beta, alpha = matrix_to_zyx_deg(frame.rotation)  # R = Rz(gamma) Ry(beta) Rx(alpha)
    if fmt == "matrix":
        return "\n".join(_nums(row) for row in frame.matrix())
    if fmt == "xyz-quat":
        return _nums((*t, x, y, z, w))
    if fmt == "kuka":
        values = (*mm, gamma, beta, alpha)
        return (
            "{" + ", ".join(f"{k} {_num(v)}" for k, v in zip("XYZABC", values, strict=True)) + "}"
        )
    if fmt == "abb":
        pose = f"[[{', '.join(_num(v) for v in mm)}], [{', '.join(_num(v) for v in (w, x, y, z))}]]"
        return f'[FALSE, TRUE, "", {pose}, [[0, 0, 0], [1, 0, 0, 0]]]'
    if fmt == "fanuc":
        values = (*mm, alpha, beta, gamma)
        return " ".join(f"{k} {_num(v)}" for k, v in zip("XYZWPR", values, strict=True))
    if fmt == "urdf":
        rpy = (math.radians(alpha), math.radians(beta), math.radians(gamma))
        return f'<origin xyz="{_nums(t)}" rpy="{_nums(rpy)}"/>'
    if fmt == "tf2":
        named = zip(("x", "y", "z", "qx", "qy", "qz", "qw"), (*t, x, y, z, w), strict=True)
        numbers = " ".join(f"--{k} {_num(v)}" for k, v in named)
        return f"{numbers} --frame-id {frame.parent} --child-frame-id {frame.child}"
    if fmt == "json":
        doc = {
            "parent": frame.parent,
            "child": frame.child,
            "translation": dict(zip("xyz", t, strict=True)),
            "rotation": {"x": x, "y": y, "z": z, "w": w},
            "matrix": frame.matrix(),
        }
        return orjson.dumps(doc).decode()
    raise ValueError(f"unknown export format {fmt!r}; known: {', '.join(EXPORT_FORMATS)}")


@dataclass(frozen=True)
class ExportRequest:
    """A parsed ``cmd/export``: the format, whether inverted, and the frames' names."""

    format: ExportFormat
    inverse: bool
    base_frame: str
    """F_b's name (the parent of F_c)"""
    cell_frame: str
    """F_c's name"""


def parse_export(
    parameters: dict[str, str], base_frame: str, cell_frame: str
) -> ExportRequest | CommandFailure:
    """The request of ``cmd/export?format=F[;inverse=true]``, or a ``bad_request``."""
    unknown = sorted(set(parameters) - {"format", "inverse"})
    if unknown:
        return failure(
            "export",
            "bad_request",
            f"unknown parameter(s) {', '.join(unknown)[:200]} for export; accepted: format, "
            "inverse",
        )
    fmt = parameters.get("format")
    if fmt not in EXPORT_FORMATS:
        given = "none" if fmt is None else repr(fmt[:80])
        return failure(
            "export",
            "bad_request",
            f"format must be one of {', '.join(EXPORT_FORMATS)}; got {given}",
        )
    inverse = parameters.get("inverse", "false")
    if inverse not in ("true", "false"):
        return failure(
            "export", "bad_request", f"inverse must be true or false, got {inverse[:80]!r}"
        )
    return ExportRequest(fmt, inverse == "true", base_frame, cell_frame)


def export_homing(
    homing: AnyHoming | None, request: ExportRequest
) -> ExportResult | CommandFailure:
    """The reply to ``request`` for the homing in force (``not_homed`` without one)."""
    if homing is None:
        return failure(
            "export", "not_homed", "there is no taught frame to export: teach P1, P2 and P3 first"
        )
    frame = taught_frame(homing, request.base_frame, request.cell_frame)
    if request.inverse:
        frame = frame.inverse()
    return ExportResult(
        ok=True,
        command="export",
        message=f"{frame.child} in {frame.parent} as {request.format}",
        format=request.format,
        inverse=request.inverse,
        parent=frame.parent,
        child=frame.child,
        text=export_frame(frame, request.format),
    )
