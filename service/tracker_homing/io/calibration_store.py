"""Atomic load/save of the calibration file (SPEC 6).

A save writes a temporary file in the target's folder, fsyncs it, renames it onto
the target and fsyncs the folder, so a crash at any moment leaves the old or the
new file. A target that is not a valid calibration is never overwritten: it is
kept under ``<name>.invalid-<UTC time>`` first. Every failure is a
:class:`CalibrationError` whose message names the file and what is wrong.
"""

from __future__ import annotations

import errno
import json
import math
import os
import secrets
import stat
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Literal

from pydantic import ValidationError

from ..contract.calibration import CALIBRATION_FORMAT, CALIBRATION_VERSION, Calibration
from ..contract.keys import check_tracker_id
from ..contract.payloads import Quaternion

CalibrationErrorCode = Literal["no_file", "invalid_file", "save_failed"]

MAX_FILE_BYTES = 1024 * 1024
"""Larger files are refused as invalid (a calibration is a few kB)."""

ROTATION_TOLERANCE = 1e-3
"""Max deviation of ``|q|`` from 1 and of ``R Rᵀ`` from I accepted in a file."""

_TEMP_SUFFIX = ".tmp"
_HEAD_FIELDS = ("format", "version", "tracker", "saved_at", "parameters")


class CalibrationError(Exception):
    """A calibration file could not be loaded or saved.

    ``code`` is ``'no_file'``, ``'invalid_file'`` or ``'save_failed'``; ``message`` is a
    sentence for a person naming the file and the problem.
    """

    def __init__(self, code: CalibrationErrorCode, message: str, path: Path) -> None:
        super().__init__(message)
        self.code: CalibrationErrorCode = code
        self.message = message
        self.path = path


@dataclass(frozen=True)
class SaveReport:
    """What a successful save did, for the service's log."""

    path: Path
    moved_aside: Path | None = None
    """Where an invalid previous file was kept, or None."""
    moved_aside_reason: str | None = None
    """Why that file was invalid (the load error message)."""
    stale_temps_removed: int = 0
    """Temporary files of crashed earlier saves that were removed."""


def calibration_path(template: str, tracker_id: str) -> Path:
    """The calibration file of ``tracker_id``: ``template`` with ``{id}`` substituted."""
    return Path(template.replace("{id}", check_tracker_id(tracker_id)))


def load_calibration(path: str | os.PathLike[str], tracker_id: str) -> Calibration:
    """Read and validate the calibration file of ``tracker_id``.

    Raises CalibrationError ``no_file`` when it does not exist and ``invalid_file`` when
    it cannot be read, is not JSON, fails the model or the rotation checks, has the wrong
    format/version, or belongs to another tracker.
    """
    check_tracker_id(tracker_id)
    file = Path(path)
    text = _read_text(file)
    try:
        doc = json.loads(text, parse_constant=_reject_constant)
    except json.JSONDecodeError as exc:
        where = f"line {exc.lineno}, column {exc.colno}"
        raise _invalid(file, f"is not JSON at {where}: {exc.msg}") from None
    except ValueError as exc:
        raise _invalid(file, f"is not JSON: {exc}") from None
    except RecursionError:
        raise _invalid(file, "is not a calibration: JSON nested too deeply") from None
    problem = _check_document(doc)
    if problem is not None:
        raise _invalid(file, problem)
    try:
        calibration = Calibration.model_validate(doc)
    except ValidationError as exc:
        raise _invalid(file, _describe_validation(exc)) from None
    problem = _check_rotations(calibration)
    if problem is not None:
        raise _invalid(file, problem)
    if calibration.tracker != tracker_id:
        raise _invalid(file, f"belongs to tracker {calibration.tracker!r}, not {tracker_id!r}")
    return calibration


def save_calibration(
    path: str | os.PathLike[str], calibration: Calibration, *, now: datetime | None = None
) -> SaveReport:
    """Atomically write ``calibration`` to ``path`` (JSON, indent 2, UTF-8, final newline).

    The folder is created if needed. An existing file that is not a valid calibration
    of this tracker is kept under ``<name>.invalid-<YYYYmmddTHHMMSSZ>`` (``now``, default
    the current UTC time; a ``-N`` suffix keeps the name unique). Any OS failure raises
    CalibrationError ``save_failed`` and leaves the old file and no temporary file.
    """
    target = Path(path)
    check_tracker_id(calibration.tracker)
    dumped = calibration.model_dump(mode="json")
    doc = {k: dumped[k] for k in _HEAD_FIELDS} | dumped  # identification first, for people
    problem = _check_document(doc) or _check_rotations(calibration)
    if problem is not None:
        raise CalibrationError(
            "save_failed", f"refusing to save calibration file {target}: it {problem}", target
        )
    data = (json.dumps(doc, indent=2, ensure_ascii=False, allow_nan=False) + "\n").encode()
    folder = target.parent
    temp = folder / f".{target.name}.{os.getpid()}.{secrets.token_hex(4)}{_TEMP_SUFFIX}"
    aside: _Aside | None = None
    replaced = False
    step = "creating its folder"
    try:
        _make_folder(folder)
        step = "writing the temporary file"
        _write_synced(temp, data)
        step = "keeping the invalid previous file"
        aside = _move_aside_if_invalid(target, calibration.tracker, now)
        step = "renaming the temporary file onto it"
        os.replace(temp, target)
        replaced = True
        step = "syncing its folder (the new file is in place but may not be durable)"
        _fsync_dir(folder)
    except OSError as exc:
        if not replaced:
            _unlink_quietly(temp)
            if aside is not None:
                aside.undo(target)
        raise CalibrationError(
            "save_failed",
            f"cannot save calibration file {target}: {_os_reason(exc)} (while {step})",
            target,
        ) from exc
    return SaveReport(
        path=target,
        moved_aside=aside.path if aside else None,
        moved_aside_reason=aside.reason if aside else None,
        stale_temps_removed=_remove_stale_temps(folder, target.name),
    )


# --- loading ---------------------------------------------------------------------------


def _invalid(file: Path, problem: str) -> CalibrationError:
    return CalibrationError("invalid_file", f"calibration file {file} {problem}", file)


def _read_text(file: Path) -> str:
    try:
        fd = os.open(file, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
    except FileNotFoundError:
        raise CalibrationError("no_file", f"calibration file {file} does not exist", file) from None
    except OSError as exc:
        raise _invalid(file, f"cannot be read: {_os_reason(exc)}") from None
    try:
        info = os.fstat(fd)
        if not stat.S_ISREG(info.st_mode):
            raise _invalid(file, "is not a regular file")
        if info.st_size > MAX_FILE_BYTES:
            raise _invalid(file, f"is larger than {MAX_FILE_BYTES} bytes ({info.st_size})")
        with os.fdopen(fd, "rb", closefd=False) as stream:
            raw = stream.read(MAX_FILE_BYTES + 1)
    except OSError as exc:
        raise _invalid(file, f"cannot be read: {_os_reason(exc)}") from None
    finally:
        os.close(fd)
    if len(raw) > MAX_FILE_BYTES:
        raise _invalid(file, f"is larger than {MAX_FILE_BYTES} bytes")
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise _invalid(file, f"is not UTF-8 text (bad byte at offset {exc.start})") from None


def _reject_constant(name: str) -> Any:
    raise ValueError(f"{name} is not allowed")


def _check_document(doc: object) -> str | None:
    """Shape checks with clearer messages than the model's: object, format, version, finite."""
    if not isinstance(doc, dict):
        return "is not a JSON object"
    fmt = doc.get("format")
    if fmt != CALIBRATION_FORMAT:
        return f"has format {fmt!r}, expected {CALIBRATION_FORMAT!r}"
    version = doc.get("version")
    if version != CALIBRATION_VERSION or isinstance(version, bool):
        return f"has version {version!r}, this service reads version {CALIBRATION_VERSION}"
    where = _first_non_finite(doc, "")
    if where is not None:
        return f"has a number that is not finite at {where}"
    return None


def _first_non_finite(value: object, where: str) -> str | None:
    if isinstance(value, float):
        return None if math.isfinite(value) else where
    if isinstance(value, dict):
        for key, item in value.items():
            found = _first_non_finite(item, f"{where}.{key}" if where else str(key))
            if found is not None:
                return found
    elif isinstance(value, list):
        for index, item in enumerate(value):
            found = _first_non_finite(item, f"{where}[{index}]")
            if found is not None:
                return found
    return None


def _describe_validation(exc: ValidationError) -> str:
    errors = exc.errors(include_url=False)
    parts = []
    for error in errors[:3]:
        loc = "".join(f"[{p}]" if isinstance(p, int) else f".{p}" for p in error["loc"])
        got = error.get("input")
        shown = f" (got {got!r:.40})" if isinstance(got, (str, int, float, type(None))) else ""
        parts.append(f"field {loc.lstrip('.') or '(document)'}: {error['msg']}{shown}")
    more = f" (and {len(errors) - 3} more)" if len(errors) > 3 else ""
    return "fails validation: " + "; ".join(parts) + more


def _check_rotations(calibration: Calibration) -> str | None:
    """Unit quaternions and a proper 3x3 rotation ``r_bc`` (within ROTATION_TOLERANCE)."""
    quats: list[tuple[str, Quaternion]] = []
    homing = calibration.homing
    if homing is not None:
        quats += [
            ("homing.p1.orientation", homing.p1.orientation),
            ("homing.p2.orientation", homing.p2.orientation),
            ("homing.p3.orientation", homing.p3.orientation),
        ]
        r = homing.r_bc
        if len(r) != 3 or any(len(row) != 3 for row in r):
            return "has homing.r_bc that is not a 3x3 matrix"
        for i in range(3):
            for j in range(3):
                dot = sum(r[i][k] * r[j][k] for k in range(3))
                if abs(dot - (1.0 if i == j else 0.0)) > ROTATION_TOLERANCE:
                    return "has homing.r_bc that is not a rotation matrix (not orthonormal)"
        det = (
            r[0][0] * (r[1][1] * r[2][2] - r[1][2] * r[2][1])
            - r[0][1] * (r[1][0] * r[2][2] - r[1][2] * r[2][0])
            + r[0][2] * (r[1][0] * r[2][1] - r[1][1] * r[2][0])
        )
        if det < 0.0:
            return "has homing.r_bc that is a reflection, not a rotation (det < 0)"
    if calibration.zero is not None:
        quats.append(("zero.orientation", calibration.zero.orientation))
    for name, q in quats:
        norm = math.sqrt(q.w * q.w + q.x * q.x + q.y * q.y + q.z * q.z)
        if abs(norm - 1.0) > ROTATION_TOLERANCE:
            return f"has {name} that is not a unit quaternion (norm {norm:.6g})"
    return None


# --- saving ----------------------------------------------------------------------------


@dataclass(frozen=True)
class _Aside:
    path: Path
    reason: str
    linked: bool  # True: a hard link (target still in place); False: target was renamed

    def undo(self, target: Path) -> None:
        try:
            if self.linked:
                os.unlink(self.path)
            else:
                os.rename(self.path, target)
        except OSError:
            pass


def _make_folder(folder: Path) -> None:
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except FileExistsError:  # it, or a parent, is a file: say so rather than "file exists"
        raise NotADirectoryError(errno.ENOTDIR, "not a directory", str(folder)) from None


def _write_synced(temp: Path, data: bytes) -> None:
    fd = os.open(temp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, 0o666)
    try:
        view = memoryview(data)
        while view:
            view = view[os.write(fd, view) :]
        os.fsync(fd)
    finally:
        os.close(fd)


def _move_aside_if_invalid(target: Path, tracker_id: str, now: datetime | None) -> _Aside | None:
    """Keep an existing invalid target under a unique ``.invalid-<UTC time>`` name."""
    try:
        load_calibration(target, tracker_id)
        return None
    except CalibrationError as exc:
        if exc.code == "no_file":
            return None
        reason = exc.message
    stamp = (now or datetime.now(timezone.utc)).astimezone(timezone.utc)
    base = f"{target.name}.invalid-{stamp:%Y%m%dT%H%M%SZ}"
    for n in range(10_000):
        aside = target.with_name(base if n == 0 else f"{base}-{n}")
        try:
            os.link(target, aside, follow_symlinks=False)
            return _Aside(aside, reason, linked=True)
        except FileExistsError:
            continue
        except OSError as exc:
            if exc.errno not in (errno.EPERM, errno.ENOTSUP, errno.EOPNOTSUPP, errno.EXDEV):
                raise
        # No hard links here (e.g. a directory or FAT): rename, never clobbering.
        if os.path.lexists(aside):
            continue
        os.rename(target, aside)
        return _Aside(aside, reason, linked=False)
    raise OSError(errno.EEXIST, "too many invalid files kept aside", str(target))


def _fsync_dir(folder: Path) -> None:
    fd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
    try:
        os.fsync(fd)
    except OSError as exc:
        if exc.errno != errno.EINVAL:  # some filesystems cannot sync folders
            raise
    finally:
        os.close(fd)


def _remove_stale_temps(folder: Path, name: str) -> int:
    """Remove temporary files of ``name`` left by saves of processes no longer running."""
    prefix = f".{name}."
    removed = 0
    try:
        entries = os.listdir(folder)
    except OSError:
        return 0
    for entry in entries:
        if not (entry.startswith(prefix) and entry.endswith(_TEMP_SUFFIX)):
            continue
        fields = entry[len(prefix) : -len(_TEMP_SUFFIX)].split(".")
        if len(fields) != 2 or not fields[0].isdigit():
            continue
        pid = int(fields[0])
        if pid <= 0 or pid == os.getpid() or _process_alive(pid):
            continue
        if _unlink_quietly(folder / entry):
            removed += 1
    return removed


def _process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _unlink_quietly(path: Path) -> bool:
    try:
        os.unlink(path)
    except OSError:
        return False
    return True


def _os_reason(exc: OSError) -> str:
    if exc.errno is not None:
        return os.strerror(exc.errno).lower()
    return str(exc)
