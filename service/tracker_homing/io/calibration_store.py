"""Atomic load/save of the calibration file (contract §6).

A save writes a temporary file in the target's folder, fsyncs it, keeps the previous file
as ``<name>.bak`` (one generation), renames the temporary file onto the target and fsyncs
the folder, so a crash at any moment leaves the old or the new file. A target that is a
symbolic link is written through: the file it points to is replaced (its ``.bak`` and
temporary files beside it) and the link stays. A target that is not a valid calibration is
never overwritten: it is kept under ``<name>.invalid-<UTC time>`` first; one that belongs to
another prefix or tracker is never touched (the save fails). Temporary files are named
``.<name>.<pid>.<start>.<token>.tmp`` (``start``: the process's start time in clock ticks
after boot), so a later save removes those of a process no longer running even when its PID
was given to another process since. Loading is strict (no duplicate keys, no numbers as
strings or booleans as counts, no NaN or Infinity) and then runs the one validator that
teach and zero obey
(:func:`tracker_homing.core.validation.check_state`); a save runs it too, so the store never
writes a file it would refuse to read. Every failure is a :class:`CalibrationError` whose
message names the file and what is wrong.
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

from ..contract.calibration import (
    CALIBRATION_FORMAT,
    HISTORY_KEPT,
    READABLE_VERSIONS,
    Calibration,
    HistoryEntry,
    upgrade_document,
)
from ..contract.keys import DEFAULT_PREFIX, check_prefix, check_tracker_id
from ..core.validation import check_state

CalibrationErrorCode = Literal["no_file", "invalid_file", "save_failed"]

MAX_FILE_BYTES = 1024 * 1024
"""Larger files are refused as invalid (a calibration is a few kB)."""

BACKUP_SUFFIX = ".bak"
HISTORY_SUFFIX = ".history.jsonl"
_TEMP_SUFFIX = ".tmp"
_PROBE = "write-probe"
_PROBE_RENAMED = "write-probe.renamed"
_MAX_PID = 2**22  # Linux's pid_max limit
_HEAD_FIELDS = ("format", "version", "prefix", "tracker", "saved_at", "parameters")
_HOMING_TAGS = ("three_point", "fitted")


class CalibrationError(Exception):
    """A calibration file could not be loaded or saved.

    ``code`` is ``'no_file'``, ``'invalid_file'`` or ``'save_failed'``; ``message`` is a
    sentence for a person naming the file and the problem.
    """

    def __init__(
        self, code: CalibrationErrorCode, message: str, path: Path, owner: str | None = None
    ) -> None:
        super().__init__(message)
        self.code: CalibrationErrorCode = code
        self.message = message
        self.path = path
        self.owner = owner
        """``prefix/tracker`` of a file that belongs to another prefix or tracker, else None."""


@dataclass(frozen=True)
class SaveReport:
    """What a successful save did, for the service's log."""

    path: Path
    """The file written: the target, or the file its symbolic link points to."""
    moved_aside: Path | None = None
    """Where an invalid previous file was kept, or None."""
    moved_aside_reason: str | None = None
    """Why that file was invalid (the load error message)."""
    backup: Path | None = None
    """Where the previous file was kept (``<name>.bak``), or None when there was none."""
    stale_temps_removed: int = 0
    """Temporary files of crashed earlier saves that were removed."""
    housekeeping_error: str | None = None
    """Why removing stale temporary files failed (the save itself succeeded)."""


def calibration_path(template: str, tracker_id: str, prefix: str = DEFAULT_PREFIX) -> Path:
    """The calibration file of ``tracker_id``: ``template`` with ``{prefix}`` and ``{id}``."""
    path = template.replace("{prefix}", check_prefix(prefix))
    return Path(path.replace("{id}", check_tracker_id(tracker_id)))


def load_calibration(
    path: str | os.PathLike[str], tracker_id: str, prefix: str = DEFAULT_PREFIX
) -> Calibration:
    """Read and validate the calibration file of ``tracker_id`` under ``prefix``.

    Raises CalibrationError ``no_file`` when it does not exist and ``invalid_file`` when it
    cannot be read, is not strict JSON (duplicate keys, NaN), fails the model (strict types)
    or the validator, has the wrong format/version, or belongs to another prefix or tracker.
    A version-1 file is read as version 2 (see :func:`upgrade_document`).
    """
    check_tracker_id(tracker_id)
    file = Path(path)
    text = _read_text(file)
    try:
        doc = json.loads(text, parse_constant=_reject_constant, object_pairs_hook=_unique_keys)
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
    owner_prefix, owner_tracker = doc.get("prefix", prefix), doc.get("tracker")
    if owner_prefix != prefix or owner_tracker != tracker_id:
        problem = (
            f"belongs to prefix {owner_prefix!r}, not {prefix!r}"
            if owner_prefix != prefix
            else f"belongs to tracker {owner_tracker!r}, not {tracker_id!r}"
        )
        error = _invalid(file, problem)
        error.owner = f"{str(owner_prefix)[:80]}/{str(owner_tracker)[:80]}"
        raise error
    upgraded = upgrade_document(doc, prefix)
    try:
        calibration = Calibration.model_validate_json(json.dumps(upgraded), strict=True)
    except ValidationError as exc:
        raise _invalid(file, _describe_validation(exc)) from None
    problem = check_state(calibration, calibration.parameters)
    if problem is not None:
        raise _invalid(file, f"is not one teach and zero could have made: {problem}")
    return calibration


def file_to_write(path: str | os.PathLike[str]) -> Path:
    """The file a save of ``path`` replaces: ``path`` itself, or, when it is a symbolic link,
    the file the link points to (through every link; it need not exist yet).

    Raises CalibrationError ``save_failed`` for a loop of links.
    """
    target = Path(path)
    if not target.is_symlink():
        return target
    real = Path(os.path.realpath(target))
    if real.is_symlink():
        raise CalibrationError(
            "save_failed",
            f"cannot save calibration file {target}: its symbolic links form a loop",
            target,
        )
    return real


def check_writable(folder: Path) -> None:
    """Proves that a calibration can be saved in ``folder``: creates it if needed, writes,
    fsyncs, renames and removes a probe file; removes the probes of processes killed while
    doing so. Raises CalibrationError ``save_failed``."""
    probe = _temp_name(folder, _PROBE)
    step = "creating it"
    try:
        _make_folder(folder)
        step = "writing a file in it"
        _write_synced(probe, b"{}\n")
        step = "renaming a file in it"
        renamed = folder / probe.name.replace(f".{_PROBE}.", f".{_PROBE_RENAMED}.", 1)
        os.replace(probe, renamed)
        probe = renamed
        step = "syncing it"
        _fsync_dir(folder)
    except OSError as exc:
        raise CalibrationError(
            "save_failed",
            f"cannot save calibrations in {folder}: {_os_reason(exc)} (while {step})",
            folder,
        ) from exc
    finally:
        _unlink_quietly(probe)
    _remove_stale_temps(folder, ())


def save_calibration(
    path: str | os.PathLike[str], calibration: Calibration, *, now: datetime | None = None
) -> SaveReport:
    """Atomically write ``calibration`` to ``path`` (JSON, indent 2, UTF-8, final newline).

    A symbolic link is written through (:func:`file_to_write`). The folder is created if
    needed. An existing file that is not a valid calibration of this tracker is kept under
    ``<name>.invalid-<YYYYmmddTHHMMSSZ>`` (``now``, default the current UTC time; a ``-N``
    suffix keeps the name unique); one of another prefix or tracker is left as it is and the
    save fails. Any failure raises CalibrationError ``save_failed`` and leaves the old file
    and no temporary file.
    """
    target = file_to_write(path)
    check_tracker_id(calibration.tracker)
    dumped = calibration.model_dump(mode="json")
    doc = {k: dumped[k] for k in _HEAD_FIELDS} | dumped  # identification first, for people
    problem = _check_document(doc)
    if problem is None:
        state_problem = check_state(calibration, calibration.parameters)
        problem = (
            None
            if state_problem is None
            else f"is not one teach and zero could have made: {state_problem}"
        )
    if problem is not None:
        raise CalibrationError(
            "save_failed", f"refusing to save calibration file {target}: it {problem}", target
        )
    data = (json.dumps(doc, indent=2, ensure_ascii=False, allow_nan=False) + "\n").encode()
    folder = target.parent
    temp = _temp_name(folder, target.name)
    aside: _Aside | None = None
    backup: Path | None = None
    replaced = False
    step = "creating its folder"
    try:
        _make_folder(folder)
        step = "writing the temporary file"
        _write_synced(temp, data)
        step = "keeping the invalid previous file"
        aside = _move_aside_if_invalid(target, calibration.tracker, calibration.prefix, now)
        if aside is None:
            step = "keeping the previous file as a backup"
            backup = _keep_backup(target, folder)
        step = "renaming the temporary file onto it"
        os.replace(temp, target)
        replaced = True
        step = "syncing its folder (the new file is in place but may not be durable)"
        _fsync_dir(folder)
    except (OSError, CalibrationError) as exc:
        if not replaced:
            _unlink_quietly(temp)
            if aside is not None:
                aside.undo(target)
        if isinstance(exc, CalibrationError):
            raise
        raise CalibrationError(
            "save_failed",
            f"cannot save calibration file {target}: {_os_reason(exc)} (while {step})",
            target,
        ) from exc
    removed, housekeeping_error = _remove_stale_temps(
        folder, (target.name + BACKUP_SUFFIX, target.name)
    )
    return SaveReport(
        path=target,
        moved_aside=aside.path if aside else None,
        moved_aside_reason=aside.reason if aside else None,
        backup=backup,
        stale_temps_removed=removed,
        housekeeping_error=housekeeping_error,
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


def _unique_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    doc: dict[str, Any] = {}
    for key, value in pairs:
        if key in doc:
            raise ValueError(f"the key {key[:40]!r} appears twice in one object")
        doc[key] = value
    return doc


def _check_document(doc: object) -> str | None:
    """Shape checks with clearer messages than the model's: object, format, version, finite."""
    if not isinstance(doc, dict):
        return "is not a JSON object"
    fmt = doc.get("format")
    if fmt != CALIBRATION_FORMAT:
        return f"has format {fmt!r}, expected {CALIBRATION_FORMAT!r}"
    version = doc.get("version")
    if version not in READABLE_VERSIONS or isinstance(version, bool):
        readable = " and ".join(str(v) for v in READABLE_VERSIONS)
        return f"has version {version!r}, this service reads versions {readable}"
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
        path = [p for p in error["loc"] if p not in _HOMING_TAGS]  # the union's member
        loc = "".join(f"[{p}]" if isinstance(p, int) else f".{p}" for p in path)
        got = error.get("input")
        shown = f" (got {got!r:.40})" if isinstance(got, (str, int, float, type(None))) else ""
        parts.append(f"field {loc.lstrip('.') or '(document)'}: {error['msg']}{shown}")
    more = f" (and {len(errors) - 3} more)" if len(errors) > 3 else ""
    return "fails validation: " + "; ".join(parts) + more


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


def _keep_backup(target: Path, folder: Path) -> Path | None:
    """Keep the current (valid) target as ``<name>.bak``, replacing the older backup
    atomically: a hard link to a temporary name, renamed onto the backup."""
    if not os.path.lexists(target):
        return None
    backup = target.with_name(target.name + BACKUP_SUFFIX)
    temp = _temp_name(folder, backup.name)
    try:
        os.link(target, temp, follow_symlinks=False)
    except OSError as exc:
        if exc.errno not in (errno.EPERM, errno.ENOTSUP, errno.EOPNOTSUPP, errno.EXDEV):
            raise
        _write_synced(temp, target.read_bytes())  # no hard links here: copy
    try:
        os.replace(temp, backup)
    except OSError:
        _unlink_quietly(temp)
        raise
    return backup


def _move_aside_if_invalid(
    target: Path, tracker_id: str, prefix: str, now: datetime | None
) -> _Aside | None:
    """Keep an existing invalid target under a unique ``.invalid-<UTC time>`` name; raise
    CalibrationError ``save_failed`` when it belongs to another prefix or tracker."""
    try:
        load_calibration(target, tracker_id, prefix)
        return None
    except CalibrationError as exc:
        if exc.code == "no_file":
            return None
        if exc.owner is not None:
            problem = exc.message.removeprefix(f"calibration file {target} ")
            raise CalibrationError(
                "save_failed",
                f"refusing to overwrite calibration file {target}: it {problem} (it is the "
                f"calibration of {exc.owner}); give each service its own file ({{prefix}} and "
                "{id} in --calibration-path)",
                target,
                exc.owner,
            ) from None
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


def _temp_name(folder: Path, owner: str) -> Path:
    """A fresh temporary file name of ``owner`` (a file name, or the write probe)."""
    pid = os.getpid()
    start = _start_ticks(pid) or 0
    return folder / f".{owner}.{pid}.{start}.{secrets.token_hex(4)}{_TEMP_SUFFIX}"


def _remove_stale_temps(folder: Path, names: tuple[str, ...]) -> tuple[int, str | None]:
    """Remove the temporary files of ``names`` and the write probes left in ``folder`` by
    processes no longer running: (how many, why it failed or None). Never raises:
    housekeeping must not fail a save that succeeded."""
    owners = sorted((*names, _PROBE, _PROBE_RENAMED), key=len, reverse=True)  # longest first
    removed = 0
    try:
        start_times = _start_ticks(os.getpid()) is not None  # /proc tells start times
        for entry in os.listdir(folder):
            creator = _temp_creator(entry, owners)
            if creator is None or _creator_running(*creator, start_times):
                continue
            if _unlink_quietly(folder / entry):
                removed += 1
    except Exception as exc:  # housekeeping: report, never fail the save
        return removed, f"{type(exc).__name__}: {exc}"
    return removed, None


def _temp_creator(entry: str, owners: list[str]) -> tuple[int, int] | None:
    """``(pid, start)`` of the process that named the temporary file ``entry`` of one of
    ``owners`` (``start`` 0 for names without it, made by earlier versions), else None."""
    if not entry.endswith(_TEMP_SUFFIX):
        return None
    owner = next((o for o in owners if entry.startswith(f".{o}.")), None)
    if owner is None:
        return None
    *numbers, _token = entry[len(owner) + 2 : -len(_TEMP_SUFFIX)].split(".")
    if len(numbers) not in (1, 2) or not all(
        n.isascii() and n.isdigit() and len(n) <= 20 for n in numbers
    ):
        return None
    pid, start = int(numbers[0]), int(numbers[1]) if len(numbers) == 2 else 0
    return (pid, start) if 0 < pid <= _MAX_PID else None


def _creator_running(pid: int, start: int, start_times: bool) -> bool:
    """Whether the process that named a temporary file (``pid``, its start time ``start``
    in clock ticks after boot, 0 when not known) still runs. Where /proc tells start times
    (``start_times``), a PID given to another process since does not count: its start time
    differs."""
    if start != 0 and start_times:
        return _start_ticks(pid) == start
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # EPERM: alive but not ours; anything else: keep the file
        return True
    return True


def _start_ticks(pid: int) -> int | None:
    """When process ``pid`` started, in clock ticks after boot (field 22 of /proc/PID/stat),
    or None when it is not running or /proc cannot tell."""
    try:
        stat_line = Path(f"/proc/{pid}/stat").read_bytes()
    except OSError:
        return None
    fields = stat_line.rpartition(b")")[2].split()  # the name in parentheses may hold spaces
    try:
        return int(fields[19])
    except (IndexError, ValueError):
        return None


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


# --- history ---------------------------------------------------------------------------


def history_path(path: str | os.PathLike[str]) -> Path:
    """``{name}.history.jsonl`` beside the file a save of ``path`` writes (through links)."""
    target = file_to_write(path)
    return target.with_name(target.name + HISTORY_SUFFIX)


def read_history(
    path: str | os.PathLike[str], tracker_id: str, prefix: str = DEFAULT_PREFIX
) -> list[HistoryEntry]:
    """The history of the calibration file ``path``, oldest first: every line that is an
    entry of this prefix and tracker (others, which no save of this store writes, are
    skipped). None yet: an empty list. Raises CalibrationError ``invalid_file`` when the
    history cannot be read."""
    file = history_path(path)
    try:
        raw = file.read_bytes()
    except FileNotFoundError:
        return []
    except OSError as exc:
        raise _invalid(file, f"cannot be read: {_os_reason(exc)}") from None
    entries: list[HistoryEntry] = []
    for line in raw.splitlines():
        try:
            entry = HistoryEntry.model_validate_json(line, strict=True)
        except ValidationError:
            continue
        owner = entry.calibration
        if owner.prefix == prefix and owner.tracker == tracker_id:
            entries.append(entry)
    return entries


def append_history(
    path: str | os.PathLike[str], calibration: Calibration, kind: str, saved_at: float
) -> HistoryEntry:
    """Appends ``calibration`` (saved at ``saved_at``, UNIX seconds, by command ``kind``) to
    the history of ``path`` as the next revision, keeping the last :data:`HISTORY_KEPT`.

    The history is replaced as the file is (temporary file, fsync, rename, folder fsync), so
    a crash leaves the old or the new history. Raises CalibrationError ``save_failed``.
    """
    file = history_path(path)
    earlier = read_history(path, calibration.tracker, calibration.prefix)
    revision = max((e.revision for e in earlier), default=0) + 1
    homing = calibration.homing
    entry = HistoryEntry(
        revision=revision,
        saved_at=saved_at,
        kind=kind,
        method=None if homing is None else homing.method,
        quality=None if homing is None else homing.quality,
        uncertainty=None if homing is None else homing.uncertainty,
        tool=calibration.model_dump(mode="json").get("tool"),
        calibration=calibration,
    )
    kept = [*earlier, entry][-HISTORY_KEPT:]
    data = b"".join(e.model_dump_json().encode() + b"\n" for e in kept)
    folder = file.parent
    temp = _temp_name(folder, file.name)
    try:
        _make_folder(folder)
        _write_synced(temp, data)
        os.replace(temp, file)
        _fsync_dir(folder)
    except OSError as exc:
        _unlink_quietly(temp)
        raise CalibrationError(
            "save_failed", f"cannot write calibration history {file}: {_os_reason(exc)}", file
        ) from exc
    _remove_stale_temps(folder, (file.name,))
    return entry


def history_revision(
    path: str | os.PathLike[str], tracker_id: str, revision: int, prefix: str = DEFAULT_PREFIX
) -> Calibration | None:
    """The calibration saved as ``revision``, or None when the history holds no such revision
    (never saved, or trimmed); CalibrationError ``invalid_file`` when it is one teach and zero
    could not have made."""
    for entry in read_history(path, tracker_id, prefix):
        if entry.revision != revision:
            continue
        calibration = entry.calibration
        problem = check_state(calibration, calibration.parameters)
        if problem is not None:
            raise _invalid(
                history_path(path),
                f"holds a revision {revision} that teach and zero could not have made: {problem}",
            )
        return calibration
    return None
