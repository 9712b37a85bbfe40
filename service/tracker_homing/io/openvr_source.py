"""Tracked-device poses from SteamVR through the ``openvr`` package (the ``[openvr]`` extra).

The feeder joins SteamVR as a background application (it never starts SteamVR, and fails at
once when SteamVR is not running). Devices are found by serial number; each poll is one
``getDeviceToAbsoluteTrackingPose`` in the standing universe (metres, Y up, the play area's
origin on the floor) with no prediction. A device gives no sample when it is not connected,
its pose is not valid, or its tracking result is anything but ``TrackingResult_Running_OK``
(calibrating, out of range, rotation only): the service's tracking-lost rule then applies.
"""

from __future__ import annotations

import os
import sys
import tempfile
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any, Protocol

from ..contract.exit_codes import ExitCode
from ..core.feeds import Up, hmd34_pose
from ..core.rotations import Quat, Vec3

MAX_DEVICES = 64
"""openvr.k_unMaxTrackedDeviceCount: device indices are 0 … 63."""


class OpenVRError(Exception):
    """SteamVR cannot be used: a sentence and the exit code it stands for."""

    def __init__(self, message: str, exit_code: ExitCode) -> None:
        super().__init__(message)
        self.exit_code = exit_code


class VRSystem(Protocol):
    """The part of openvr's ``IVRSystem`` the feeder uses (SteamVR, or a stand-in in tests)."""

    def getTrackedDeviceClass(self, index: int) -> int: ...

    def getStringTrackedDeviceProperty(self, index: int, prop: int) -> str: ...

    def getDeviceToAbsoluteTrackingPose(
        self, origin: int, predicted_s: float, poses: Any
    ) -> Any: ...


@dataclass(frozen=True)
class Device:
    """A device SteamVR knows: its index, class name (``GenericTracker``, …) and serial."""

    index: int
    kind: str
    serial: str


def have_openvr() -> bool:
    """Whether the ``openvr`` package is installed."""
    try:
        import openvr  # noqa: F401
    except ImportError:
        return False
    return True


def open_system() -> VRSystem:
    """SteamVR's IVRSystem, joined as a background application; OpenVRError (exit 3) if not.

    What the OpenVR library writes on stderr while it looks for SteamVR goes into the error's
    sentence, so that the failure stays one line.
    """
    import openvr

    with tempfile.TemporaryFile() as said:
        sys.stderr.flush()
        saved = os.dup(2)
        os.dup2(said.fileno(), 2)
        try:
            system: VRSystem = openvr.init(openvr.VRApplication_Background)
        except openvr.error_code.OpenVRError as exc:
            failure: str | None = type(exc).__name__
        else:
            failure = None
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        said.seek(0)
        words = " ".join(said.read().decode("utf-8", errors="replace").split())
    if failure is not None:
        detail = f"{failure}: {words}" if words else failure
        raise OpenVRError(
            f"cannot reach SteamVR ({detail}): is SteamVR running?", ExitCode.NO_REPLY
        )
    return system


def close_system() -> None:
    """Leaves SteamVR (after :func:`open_system`)."""
    import openvr

    openvr.shutdown()


def _class_names() -> dict[int, str]:
    import openvr

    prefix = "TrackedDeviceClass_"
    return {
        int(getattr(openvr, name)): name.removeprefix(prefix)
        for name in dir(openvr)
        if name.startswith(prefix) and name != prefix + "Max"
    }


def list_devices(system: VRSystem) -> list[Device]:
    """Every device index SteamVR has seen since the feeder joined, with class and serial."""
    import openvr

    names = _class_names()
    devices = []
    for index in range(MAX_DEVICES):
        kind = system.getTrackedDeviceClass(index)
        if kind == openvr.TrackedDeviceClass_Invalid:
            continue
        try:
            serial = system.getStringTrackedDeviceProperty(index, openvr.Prop_SerialNumber_String)
        except openvr.error_code.TrackedPropertyError:
            serial = ""
        devices.append(Device(index, names.get(int(kind), str(kind)), serial))
    return devices


class DevicePoller:
    """The poses of the devices with the given serials, one SteamVR call per :meth:`poll`.

    A serial not yet seen is looked for again at each poll (a tracker switched on later);
    once found its index is kept (OpenVR keeps a device's index for the session).
    """

    def __init__(self, system: VRSystem, serials: Iterable[str], up: Up = "y") -> None:
        import openvr

        self._openvr = openvr
        self.system = system
        self.up: Up = up
        self.indices: dict[str, int | None] = dict.fromkeys(serials)
        self._poses = (openvr.TrackedDevicePose_t * MAX_DEVICES)()

    def _find_missing(self) -> None:
        missing = [s for s, i in self.indices.items() if i is None]
        if missing:
            found = {d.serial: d.index for d in list_devices(self.system)}
            for serial in missing:
                self.indices[serial] = found.get(serial)

    def poll(self) -> dict[str, tuple[Vec3, Quat] | None]:
        """Per serial: the Z-up pose [m] now, or None (unknown, disconnected, not tracked)."""
        vr = self._openvr
        self._find_missing()
        poses = self.system.getDeviceToAbsoluteTrackingPose(
            vr.TrackingUniverseStanding, 0.0, self._poses
        )
        out: dict[str, tuple[Vec3, Quat] | None] = {}
        for serial, index in self.indices.items():
            if index is None:
                out[serial] = None
                continue
            pose = poses[index]
            usable = (
                pose.bDeviceIsConnected
                and pose.bPoseIsValid
                and pose.eTrackingResult == vr.TrackingResult_Running_OK
            )
            out[serial] = hmd34_pose(pose.mDeviceToAbsoluteTracking.m, self.up) if usable else None
        return out
