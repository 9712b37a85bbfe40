"""The per-sample kernel: the native extension ``tracker_homing_native`` when it imports,
else the pure-Python path (the reference).

The native kernel (``native/`` in the repository, built with maturin: ``pip install ./native``)
does in one call what :func:`~tracker_homing.wire.raw_json.parse_raw`,
:meth:`TrackerHoming.feed <tracker_homing.core.homing.TrackerHoming.feed>` and
:func:`~tracker_homing.wire.pose_json.encode_pose` do for a sample while no window averages:
parse, every check, the transform, quaternion, matrix and Euler angles, the ``homed`` JSON.
Everything else (state machine, windows, commands, files, trust) stays in Python.

Chosen once, at import: ``TRACKER_HOMING_KERNEL=python`` forces the Python kernel,
``=native`` requires the native one (an ImportError when it is not installed); unset or
``auto``, the native one when it imports.
"""

from __future__ import annotations

import importlib
import os
from typing import Protocol, cast

from ..core.homing import OutputPose, OutputState
from ..core.rotations import Mat3, Quat, Vec3
from ..core.tracker import Kernel

KERNEL_ENV = "TRACKER_HOMING_KERNEL"
KERNEL_MODULE = "tracker_homing_native"


class HomedSample(Protocol):
    """The native kernel's result for one accepted sample (see ``native/src/lib.rs``)."""

    @property
    def json(self) -> bytes:
        """The ``homed`` JSON, byte for byte :func:`encode_pose`'s."""

    @property
    def seq(self) -> int: ...
    @property
    def stamp(self) -> float:
        """[s] the sample's, else the receive time."""

    @property
    def position(self) -> Vec3:
        """[m] output position."""

    @property
    def orientation(self) -> Quat:
        """Output quaternion (w, x, y, z), w >= 0."""

    @property
    def rotmat(self) -> Mat3: ...
    @property
    def zyx_deg(self) -> Vec3: ...
    @property
    def home_done(self) -> bool: ...
    @property
    def raw_seq(self) -> int | None: ...
    @property
    def raw_stamp(self) -> float | None: ...
    @property
    def raw_position(self) -> Vec3: ...
    @property
    def raw_orientation(self) -> Quat:
        """The accepted raw quaternion (w, x, y, z) as the checks normalised it."""


RawFields = tuple[Vec3, Quat, float | None, int | None]
"""A raw sample as the native reader gives it: position, orientation, stamp, seq."""


class _NativeModule(Protocol):
    def TransformState(
        self,
        tracker: str,
        a: Mat3,
        t: Vec3,
        q_left: Quat,
        q_right: Quat,
        home_done: bool,
        zero_done: bool,
        teach_point_order: int,
        frame_valid: bool,
    ) -> object: ...

    def parse(self, payload: bytes, max_bytes: int) -> RawFields | str: ...

    def home(
        self,
        payload: bytes,
        max_bytes: int,
        state: object,
        seq_default: int,
        stamp_default: float,
    ) -> HomedSample | str: ...


def _load() -> tuple[Kernel, _NativeModule | None, str]:
    """The kernel, its module, and why (for the log)."""
    choice = os.environ.get(KERNEL_ENV, "auto")
    if choice not in ("auto", "native", "python"):
        raise ValueError(f"{KERNEL_ENV} must be auto, native or python, not {choice!r}")
    if choice == "python":
        return "python", None, f"forced by {KERNEL_ENV}=python"
    try:
        module = importlib.import_module(KERNEL_MODULE)
    except ImportError as exc:
        if choice == "native":
            message = f"{KERNEL_ENV}=native but {KERNEL_MODULE} does not import: {exc}"
            raise ImportError(message) from exc
        return "python", None, f"{KERNEL_MODULE} is not installed (pip install ./native)"
    return "native", cast(_NativeModule, module), f"{KERNEL_MODULE} from {module.__file__}"


KERNEL, _NATIVE, KERNEL_ORIGIN = _load()
"""The kernel in use, and where it comes from or why the Python one is used."""


class NativeHoming:
    """The native kernel for one tracker: keeps the extension's transform state of the
    :class:`OutputState` in force, and builds a new one when it changes."""

    __slots__ = ("_module", "_output", "_state", "_tracker")

    def __init__(self, module: _NativeModule, tracker: str) -> None:
        self._module = module
        self._tracker = tracker
        self._output: OutputState | None = None
        self._state: object = None

    def parse(self, payload: bytes, max_bytes: int) -> RawFields | str:
        """The raw sample's fields, or the reject reason (for the Python core)."""
        return self._module.parse(payload, max_bytes)

    def home(
        self,
        payload: bytes,
        max_bytes: int,
        output: OutputState,
        seq_default: int,
        stamp_default: float,
    ) -> HomedSample | str:
        """The homed sample of ``payload`` under ``output``, or the reject reason."""
        if output != self._output:
            a, t, q_left, q_right = output.transform.parts()
            self._state = self._module.TransformState(
                self._tracker,
                a,
                t,
                q_left,
                q_right,
                output.home_done,
                output.zero_done,
                output.teach_point_order,
                output.frame_valid,
            )
            self._output = output
        return self._module.home(payload, max_bytes, self._state, seq_default, stamp_default)


def native_homing(tracker: str) -> NativeHoming | None:
    """The native kernel for ``tracker`` when it is the one in use, else None."""
    return None if _NATIVE is None else NativeHoming(_NATIVE, tracker)


def output_pose(homed: HomedSample, output: OutputState) -> OutputPose:
    """The :class:`OutputPose` of a natively homed sample (for a pose listener)."""
    return OutputPose(
        homed.seq,
        homed.stamp,
        "homed" if output.home_done else "raw",
        homed.position,
        homed.orientation,
        homed.rotmat,
        homed.zyx_deg,
        output.home_done,
        output.zero_done,
        output.teach_point_order,
        False,
        output.frame_valid,
    )
