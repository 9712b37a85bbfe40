"""Test calibrations built through the pydantic models, and child-process modes for the store tests.

``make_calibration(n)`` is a fully valid calibration whose content depends on ``n`` (the zero
offset has ``samples = n`` and ``p0 = (n mm, 0, 0)``), so a loaded file tells which save it
came from. The frame is a known exact rotation: 120° about (1, 1, 1)/√3, which maps
x→y, y→z, z→x, so ``R_bc`` has columns x_c = (0,1,0), y_c = (0,0,1), z_c = (1,0,0) in F_b
and the quaternion (w, x, y, z) = (0.5, 0.5, 0.5, 0.5).

Run as a script (the child side of the tests):

- ``save PATH N [--fsize-limit BYTES]``: save ``make_calibration(N)`` to PATH, print one JSON
  line ``{"ok": true}`` or ``{"ok": false, "code": ..., "message": ...}``.
- ``enospc FOLDER``: save calibration 1 in FOLDER, fill the filesystem, try to save
  calibration 2, print a JSON report (for a small tmpfs mounted by the test).
- ``forkserver PATH [--with-history]``: print ``ready``; for each ``run N`` line on stdin fork
  a worker that prints ``pid P`` then saves calibrations N, N+1, ... to PATH printing ``saved
  K`` after each, until killed; with ``--with-history`` each save also appends its history
  line, as the service's save does (the file, then its history); when the worker has ended
  print ``exited P STATUS`` (waitpid status).
"""

from __future__ import annotations

import argparse
import errno
import itertools
import json
import math
import os
import resource
import signal
import sys
from datetime import datetime, timedelta, timezone
from pathlib import Path
from typing import Literal

from tracker_homing.contract.calibration import (
    Calibration,
    Homing,
    Window,
    ZeroOffset,
)
from tracker_homing.contract.keys import DEFAULT_PREFIX
from tracker_homing.contract.params import HomingParams
from tracker_homing.contract.payloads import FrameQuality, Quaternion, Vector3
from tracker_homing.io.calibration_store import (
    CalibrationError,
    append_history,
    save_calibration,
)

TRACKER = "vive1"
BASE_TIME = datetime(2025, 12, 14, 9, 30, 0, tzinfo=timezone.utc)

#: R_bc: 120° about (1,1,1)/√3; columns are the F_c axes in F_b.
R_BC = [[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]
Q_BC = Quaternion(w=0.5, x=0.5, y=0.5, z=0.5)
P1 = (1.0, 2.0, 0.5)
X_C = (0.0, 1.0, 0.0)
Y_C = (0.0, 0.0, 1.0)
PARAMS = HomingParams(avg_samples=50, zero_after_home=False)
"""The parameters of ``make_calibration``: those in force and those the homing was taught under."""


def _point(a: float, b: float) -> Vector3:
    """P1 + a X_c + b Y_c [m] in F_b."""
    x, y, z = (P1[i] + a * X_C[i] + b * Y_C[i] for i in range(3))
    return Vector3(x=x, y=y, z=z)


def make_homing(params: HomingParams = PARAMS) -> Homing:
    """P1 at (1, 2, 0.5) m; P2 0.5 m along X_c; P3 at 0.2 X_c + 0.3 Y_c from P1, taught
    under ``params``."""
    half = math.sqrt(0.5)
    return Homing(
        p1=Window(
            position=Vector3(x=P1[0], y=P1[1], z=P1[2]),
            orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0),
            samples=100,
            spread_mm=0.25,
            spread_deg=0.03,
            rms_mm=0.200,
            rms_deg=0.024,
        ),
        p2=Window(
            position=_point(0.5, 0.0),
            orientation=Quaternion(x=0.0, y=0.0, z=half, w=half),
            samples=100,
            spread_mm=0.31,
            spread_deg=0.04,
            rms_mm=0.248,
            rms_deg=0.032,
        ),
        p3=Window(
            position=_point(0.2, 0.3),
            orientation=Q_BC,
            samples=100,
            spread_mm=0.28,
            spread_deg=0.05,
            rms_mm=0.224,
            rms_deg=0.040,
        ),
        r_bc=[list(row) for row in R_BC],
        quality=FrameQuality(
            p1_p2_m=0.5,
            p1_p3_m=math.hypot(0.2, 0.3),
            angle_deg=math.degrees(math.atan2(0.3, 0.2)),
        ),
        parameters=params,
    )


def make_zero(n: int, frame: Literal["raw", "homed"] = "homed") -> ZeroOffset:
    """Zero offset number ``n``: ``samples = n + 1``, p0 = (n mm, 0, 0), R0 = 90° about z."""
    half = math.sqrt(0.5)
    return ZeroOffset(
        frame=frame,
        position=Vector3(x=n * 1e-3, y=0.0, z=0.0),
        orientation=Quaternion(x=0.0, y=0.0, z=half, w=half),
        samples=n + 1,
        spread_mm=0.2,
        spread_deg=0.02,
        rms_mm=0.15,
        rms_deg=0.015,
    )


def make_calibration(
    n: int = 1,
    *,
    tracker: str = TRACKER,
    prefix: str = DEFAULT_PREFIX,
    homing: bool = True,
    zero: bool = True,
) -> Calibration:
    """A valid calibration; its zero offset (when present) and ``saved_at`` depend on ``n``."""
    return Calibration(
        prefix=prefix,
        tracker=tracker,
        saved_at=BASE_TIME + timedelta(seconds=n),
        parameters=PARAMS,
        homing=make_homing() if homing else None,
        zero=make_zero(n, "homed" if homing else "raw") if zero else None,
    )


def _save_once(path: Path, n: int) -> dict[str, object]:
    try:
        save_calibration(path, make_calibration(n))
    except CalibrationError as exc:
        return {"ok": False, "code": exc.code, "message": exc.message}
    return {"ok": True}


def _enospc(folder: Path) -> dict[str, object]:
    target = folder / "vive1.json"
    save_calibration(target, make_calibration(1))
    old = target.read_bytes()
    fd = os.open(folder / "filler", os.O_WRONLY | os.O_CREAT, 0o600)
    block = b"\0" * 4096
    try:
        while True:
            os.write(fd, block)
    except OSError as exc:
        if exc.errno != errno.ENOSPC:
            raise
    finally:
        os.close(fd)
    report = _save_once(target, 2)
    report["old_unchanged"] = target.read_bytes() == old
    report["entries"] = sorted(e for e in os.listdir(folder) if e != "filler")
    return report


def _forkserver(path: Path, with_history: bool) -> int:
    print("ready", flush=True)
    for line in sys.stdin:
        command, _, arg = line.strip().partition(" ")
        if command != "run":
            continue
        sys.stdout.flush()
        pid = os.fork()
        if pid == 0:  # the worker: save until killed
            try:
                os.write(1, f"pid {os.getpid()}\n".encode())
                for n in itertools.count(int(arg)):
                    calibration = make_calibration(n)
                    save_calibration(path, calibration)
                    if with_history:
                        append_history(path, calibration, "zero", float(n))
                    os.write(1, f"saved {n}\n".encode())
            finally:
                os._exit(3)
        _, status = os.waitpid(pid, 0)
        print(f"exited {pid} {status}", flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    """Child-process entry point (see the module docstring)."""
    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers(dest="mode", required=True)
    save = sub.add_parser("save")
    save.add_argument("path", type=Path)
    save.add_argument("n", type=int)
    save.add_argument("--fsize-limit", type=int)
    sub.add_parser("enospc").add_argument("folder", type=Path)
    forkserver = sub.add_parser("forkserver")
    forkserver.add_argument("path", type=Path)
    forkserver.add_argument("--with-history", action="store_true")
    args = parser.parse_args(argv)
    if args.mode == "forkserver":
        return _forkserver(args.path, args.with_history)
    if args.mode == "enospc":
        print(json.dumps(_enospc(args.folder)), flush=True)
        return 0
    if args.fsize_limit is not None:  # writes past the limit fail with EFBIG
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (args.fsize_limit, args.fsize_limit))
    print(json.dumps(_save_once(args.path, args.n)), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
