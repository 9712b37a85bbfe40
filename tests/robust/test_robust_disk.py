"""A calibration folder that cannot be written.

At start, ``serve`` proves that it can create and replace a file in the folder and exits 2,
naming the folder, when it cannot (found before three physical placements, not at P3).
When the folder goes bad while the service runs, a ``zero`` or the ``teach`` of P3 completes
its averaging and cannot save: the service started on a valid calibration (homed and
zeroed) and streams at a fixed pose; the reply is an error ``save_failed`` whose message
names the file and the OS reason; the status flags, the calibration in force and the homed
poses stay as they were, and the old file is byte for byte the same with no temporary file
beside it. Three real failures, each made after the service started:

- permission denied (always runs): the folder's mode set to 0555, the service running
  without CAP_DAC_* when the tests run as root (root's capabilities ignore file modes);
  afterwards the folder is made writable and the same command succeeds (the state was
  intact);
- read-only file system: a bind mount of the folder, in the service's private mount
  namespace (``unshare``), remounted read-only from outside (``nsenter``);
- no space left on device: a 64 KiB tmpfs over the folder in such a namespace, filled by
  the test through ``/proc/PID/root``.

The last two are skipped, with the reason, where ``unshare`` cannot mount.
"""

from __future__ import annotations

import errno
import functools
import os
import shlex
import shutil
import stat
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from support.calibration import make_calibration
from support.mounts import unshare_prefix
from support.robust import (
    PoseChecker,
    RawStreamer,
    WrappedService,
    command,
    status,
)
from support.service import ServiceProcess
from support.sessions import Collector, get_json, get_json_when_ready, open_session
from tracker_homing.io.calibration_store import load_calibration, save_calibration

# Root ignores file modes through CAP_DAC_OVERRIDE (and CAP_DAC_READ_SEARCH, CAP_FOWNER).
# Dropped from the bounding set before exec, root's new program runs without them.
DROP_DAC_CAPS = (
    "import ctypes, os, sys\n"
    "libc = ctypes.CDLL(None, use_errno=True)\n"
    "for cap in (1, 2, 3):\n"
    "    if libc.prctl(24, cap, 0, 0, 0) != 0:\n"  # PR_CAPBSET_DROP
    "        sys.exit(f'prctl: {os.strerror(ctypes.get_errno())}')\n"
    "os.execv(sys.argv[1], sys.argv[1:])\n"
)
FLAGS = ("home_done", "zero_done", "teach_point_order", "frame", "waiting_for_avg", "pending")
# Teach points in F_b [m], well apart and not collinear; the streamed pose for each.
TEACH = [(0.2, 0.1, 0.0), (0.7, 0.1, 0.0), (0.4, 0.6, 0.0)]
HOLD = (0.3, 0.3, 0.1)


@functools.cache
def can_drop_dac_caps() -> bool:
    """True when a child may drop CAP_DAC_* from its bounding set (needs CAP_SETPCAP)."""
    done = subprocess.run(
        [sys.executable, "-c", DROP_DAC_CAPS, "/bin/true"], capture_output=True, timeout=30
    )
    return done.returncode == 0


@pytest.fixture
def writable_again(tmp_path: Path) -> Iterator[Path]:
    """``tmp_path``, with every folder made writable again before pytest removes it."""
    try:
        yield tmp_path
    finally:
        for dirpath, _dirs, _files in os.walk(tmp_path):
            os.chmod(dirpath, 0o755)


class Failing:
    """One failing-save scenario: the running service, the test's session, the stream."""

    def __init__(self, service: ServiceProcess, session: Any, file: Path) -> None:
        self.service = service
        self.session = session
        self.file = file  # as the service sees it
        self.checker = PoseChecker(session, "tracker/vive1/homed", keep_seqs=True)
        self.streamer = RawStreamer(session, rate_hz=200.0)

    def pose_at(self, position: tuple[float, float, float]) -> dict[str, Any]:
        """Stream ``position``; the homed pose of a sample of it (the latest one)."""
        first = self.streamer.set_pose(position)
        self.streamer.resume()
        self.checker.wait_seq_at_least(first + 1, "vive1", 10.0)
        replies = get_json(self.session, "tracker/vive1/status")
        assert replies and replies[0][0]
        return self.latest_pose(first + 1)

    def latest_pose(self, from_seq: int) -> dict[str, Any]:
        """A fresh homed pose of a sample ``seq >= from_seq`` (position and orientation)."""
        with Collector(self.session, "tracker/vive1/homed") as collector:
            item = collector.wait_for_match(
                lambda r: r.json()["seq"] >= from_seq, 10.0, what="a fresh homed pose"
            )
        doc: dict[str, Any] = item.json()
        return {"position": doc["position"], "orientation": doc["orientation"]}

    def close(self) -> None:
        self.streamer.close()
        self.checker.close()


def run_failing_save(scenario: Failing, which: str, reason: str) -> dict[str, Any]:
    """``zero`` or ``teach`` P3 fails to save; asserts nothing changed. Returns the reply."""
    session = scenario.session
    loaded = status(session)
    assert loaded["home_done"] and loaded["zero_done"], loaded  # the old file was loaded
    if which == "teach":
        for point in TEACH[:2]:
            scenario.pose_at(point)
            ok, reply = command(session, "teach")
            assert ok, reply
        hold = TEACH[2]
    else:
        hold = HOLD
    pose_before = scenario.pose_at(hold)
    before = status(session)
    calibration_before = get_json(session, "tracker/vive1/calibration")
    old_bytes = scenario.file.read_bytes()
    old_names = sorted(os.listdir(scenario.file.parent))

    ok, reply = command(session, which)
    assert not ok, reply
    assert reply["error"] == "save_failed", reply
    message = reply["message"]
    assert reason in message and str(scenario.service.folder / "vive1.json") in message, message
    assert "nothing changed" in message, message

    after = status(session)
    for flag in FLAGS:
        assert after[flag] == before[flag], (flag, before[flag], after[flag])
    assert after["last_error"]["error"] == "save_failed", after
    assert get_json(session, "tracker/vive1/calibration") == calibration_before
    pose_after = scenario.latest_pose(scenario.streamer.sent)
    assert pose_after == pose_before  # same raw pose, same output: the old calibration
    assert scenario.file.read_bytes() == old_bytes
    assert sorted(os.listdir(scenario.file.parent)) == old_names  # no temporary file left
    scenario.checker.assert_all_sound()
    return dict(reply)


SERVE_ARGS = ["--avg-samples", "5", "--loss-timeout-s", "5"]


@pytest.mark.parametrize("which", ["zero", "teach"])
def test_permission_denied(which: str, writable_again: Path) -> None:
    root = os.geteuid() == 0
    if root and not can_drop_dac_caps():
        pytest.skip("running as root without CAP_SETPCAP: cannot give up CAP_DAC_OVERRIDE")
    folder = writable_again / "calibration"
    path = folder / "vive1.json"
    save_calibration(path, make_calibration(1))
    # DROP_DAC_CAPS execs its first argument: the service's own command line
    prefix = [sys.executable, "-c", DROP_DAC_CAPS] if root else []
    service = WrappedService(folder, SERVE_ARGS, prefix=prefix)
    with service, open_session("client", connect=[service.endpoint]) as session:
        get_json_when_ready(session, "tracker/vive1/status")
        folder.chmod(0o555)
        scenario = Failing(service, session, path)
        try:
            run_failing_save(scenario, which, "permission denied")
            folder.chmod(0o755)  # writable again: the same command now succeeds
            ok, reply = command(session, which)
            assert ok, reply
            doc = status(session)
            assert doc["zero_done"] is (which == "zero") and doc["home_done"], doc
            saved = load_calibration(path, "vive1")
            assert saved != make_calibration(1)
            assert (saved.zero is not None) is (which == "zero")
        finally:
            scenario.close()


@pytest.mark.parametrize("which", ["zero", "teach"])
def test_folder_replaced_by_a_file(which: str, tmp_path: Path) -> None:
    """Always runs: the folder is moved away and a regular file put in its place while the
    service runs (ENOTDIR); the old file, where it went, is untouched."""
    folder = tmp_path / "calibration"
    path = folder / "vive1.json"
    save_calibration(path, make_calibration(1))
    moved = tmp_path / "moved"
    with (
        WrappedService(folder, SERVE_ARGS) as service,
        open_session("client", connect=[service.endpoint]) as session,
    ):
        get_json_when_ready(session, "tracker/vive1/status")
        folder.rename(moved)
        folder.write_bytes(b"not a folder")
        scenario = Failing(service, session, moved / "vive1.json")
        try:
            reply = run_failing_save(scenario, which, "not a directory")
            assert "while creating its folder" in reply["message"], reply
            assert folder.read_bytes() == b"not a folder"
            folder.unlink()
            moved.rename(folder)
            ok, reply = command(session, which)  # the folder is back: the same command succeeds
            assert ok, reply
        finally:
            scenario.close()
    saved = load_calibration(path, "vive1")
    assert saved != make_calibration(1) and (saved.zero is not None) is (which == "zero")


def _namespace_prefix() -> list[str]:
    prefix = unshare_prefix()
    if prefix is None:
        pytest.skip("cannot mount in a private mount namespace here (unshare unavailable)")
    return list(prefix)


def _in_namespace_of(service: WrappedService, *command: str) -> None:
    """Runs ``command`` in the service's mount (and user, if any) namespace."""
    exe = shutil.which("nsenter")
    if exe is None:
        pytest.skip("nsenter is not installed (util-linux)")
    assert service.proc is not None
    user = ["--user", "--preserve-credentials"] if "--user" in service.prefix else []
    subprocess.run(
        [exe, "--target", str(service.proc.pid), "--mount", *user, *command],
        check=True,
        capture_output=True,
        timeout=30,
    )


def test_read_only_file_system(tmp_path: Path) -> None:
    folder = tmp_path / "ro"
    path = folder / "vive1.json"
    save_calibration(path, make_calibration(1))
    script = 'mount --bind "$1" "$1" && shift && exec "$@"'
    service = WrappedService(folder, SERVE_ARGS, prefix=_namespace_prefix(), script=script)
    with service, open_session("client", connect=[service.endpoint]) as session:
        get_json_when_ready(session, "tracker/vive1/status")
        _in_namespace_of(service, "mount", "-o", "remount,bind,ro", str(folder))
        scenario = Failing(service, session, service.view(path))
        try:
            run_failing_save(scenario, "zero", "read-only file system")
        finally:
            scenario.close()
    assert load_calibration(path, "vive1") == make_calibration(1)


def test_no_space_left_on_device(tmp_path: Path) -> None:
    old = tmp_path / "old.json"
    save_calibration(old, make_calibration(1))
    folder = tmp_path / "full"
    folder.mkdir()
    script = (
        f'mount -t tmpfs -o size=64k tmpfs "$1" && cp {shlex.quote(str(old))} "$1/vive1.json" && '
        'shift && exec "$@"'
    )
    service = WrappedService(folder, SERVE_ARGS, prefix=_namespace_prefix(), script=script)
    with service, open_session("client", connect=[service.endpoint]) as session:
        get_json_when_ready(session, "tracker/vive1/status")
        _fill(service.view(folder / "filler"))
        file = service.view(folder / "vive1.json")
        assert stat.S_ISREG(file.stat().st_mode) and file.read_bytes() == old.read_bytes()
        scenario = Failing(service, session, file)
        try:
            run_failing_save(scenario, "zero", "no space left on device")
        finally:
            scenario.close()
    assert os.listdir(folder) == []  # the tmpfs went away with the namespace


def _fill(path: Path) -> None:
    """Writes ``path`` until its file system is full."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT, 0o600)
    try:
        while True:
            os.write(fd, b"\0" * 4096)
    except OSError as exc:
        assert exc.errno == errno.ENOSPC, exc
    finally:
        os.close(fd)


# --- at start -----------------------------------------------------------------------------


def _refused_at_start(service: WrappedService, reason: str) -> None:
    """``serve`` exits 2 within its start-up, naming the folder and the reason, no traceback."""
    process = service.launch()
    code = process.wait_exit(30.0)
    log = process.log()
    assert code == 2, log
    assert f"cannot save calibrations in {service.folder}" in log and reason in log, log
    assert "Traceback" not in log and " under " not in log, log


def test_an_unwritable_folder_is_refused_at_start(writable_again: Path) -> None:
    root = os.geteuid() == 0
    if root and not can_drop_dac_caps():
        pytest.skip("running as root without CAP_SETPCAP: cannot give up CAP_DAC_OVERRIDE")
    folder = writable_again / "calibration"
    folder.mkdir()
    folder.chmod(0o555)
    prefix = [sys.executable, "-c", DROP_DAC_CAPS] if root else []
    _refused_at_start(WrappedService(folder, SERVE_ARGS, prefix=prefix), "permission denied")


def test_a_read_only_or_full_folder_is_refused_at_start(tmp_path: Path) -> None:
    prefix = _namespace_prefix()
    read_only = tmp_path / "ro"
    read_only.mkdir()
    script = 'mount --bind "$1" "$1" && mount -o remount,bind,ro "$1" && shift && exec "$@"'
    service = WrappedService(read_only, SERVE_ARGS, prefix=prefix, script=script)
    _refused_at_start(service, "read-only file system")
    full = tmp_path / "full"
    full.mkdir()
    script = (
        'mount -t tmpfs -o size=64k tmpfs "$1" && '
        '{ head -c 1048576 /dev/zero > "$1/filler" 2>/dev/null; true; } && shift && exec "$@"'
    )
    _refused_at_start(
        WrappedService(full, SERVE_ARGS, prefix=prefix, script=script), "no space left on device"
    )
