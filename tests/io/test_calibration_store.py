"""The calibration file adapter on real files: round trip, load errors, move-aside, OS failures.

OS failures are real: a folder path that is a regular file (ENOTDIR), a folder the saving
user may not write (EACCES; as root the test switches its effective uid/gid to 65534 for
the call, since root's capabilities ignore permission bits), a read-only bind mount (EROFS)
and a full 64 KiB tmpfs (ENOSPC) in a private mount namespace (skipped where ``unshare``
cannot mount), and RLIMIT_FSIZE (EFBIG) in a child process.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import shutil
import stat
import subprocess
import sys
import tempfile
from collections.abc import Callable, Iterator
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import pytest

from support.calibration import TRACKER, make_calibration, make_homing
from support.mounts import unshare_prefix
from tracker_homing.contract.payloads import Quaternion, ToolOffset, Vector3
from tracker_homing.io.calibration_store import (
    MAX_FILE_BYTES,
    CalibrationError,
    calibration_path,
    check_writable,
    file_to_write,
    load_calibration,
    save_calibration,
)

HELPER = Path(__file__).resolve().parents[1] / "support" / "calibration.py"
NOW = datetime(2025, 12, 14, 9, 45, 7, tzinfo=timezone.utc)
STAMP = "20251214T094507Z"
CHILD_TIMEOUT_S = 60.0

BAD_IDS = ["..", ".", "a.b", "a/b", "../x", "x" * 65, "", "a b", "vive1\n", "é", "a\\b"]


def temp_files(folder: Path) -> list[str]:
    """Names in ``folder`` that look like the store's temporary files."""
    return sorted(n for n in os.listdir(folder) if n.endswith(".tmp"))


def valid_doc(n: int = 1) -> dict[str, Any]:
    """The JSON document of ``make_calibration(n)`` (built by pydantic, not by the store)."""
    return make_calibration(n).model_dump(mode="json")


def write_json(path: Path, doc: object) -> bytes:
    data = json.dumps(doc, indent=2).encode()
    path.write_bytes(data)
    return data


def run_helper(*args: str, **kwargs: Any) -> dict[str, Any]:
    """Run ``support/calibration.py ARGS`` and return its JSON report (last stdout line)."""
    proc = subprocess.run(
        [sys.executable, str(HELPER), *args],
        capture_output=True,
        text=True,
        timeout=CHILD_TIMEOUT_S,
        check=False,
        **kwargs,
    )
    assert proc.returncode == 0, proc.stderr
    report: dict[str, Any] = json.loads(proc.stdout.strip().splitlines()[-1])
    return report


# --- ids and paths ---------------------------------------------------------------------


def test_calibration_path_substitutes_the_id() -> None:
    assert calibration_path("calibration/{id}.json", "vive1") == Path("calibration/vive1.json")
    assert calibration_path("/var/lib/th/{id}/cal-{id}.json", "A_b-9") == Path(
        "/var/lib/th/A_b-9/cal-A_b-9.json"
    )
    assert calibration_path("c/{id}.json", "x" * 64).name == "x" * 64 + ".json"


@pytest.mark.parametrize("bad", BAD_IDS)
def test_bad_tracker_ids_are_refused(bad: str, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="tracker id"):
        calibration_path(str(tmp_path / "{id}.json"), bad)
    with pytest.raises(ValueError, match="tracker id"):
        load_calibration(tmp_path / "x.json", bad)
    calibration = make_calibration().model_copy(update={"tracker": bad})
    with pytest.raises(ValueError, match="tracker id"):
        save_calibration(tmp_path / "x.json", calibration)
    assert os.listdir(tmp_path) == []


# --- round trip and file format --------------------------------------------------------


@pytest.mark.parametrize(
    ("homing", "zero"), [(True, True), (True, False), (False, True), (False, False)]
)
def test_round_trip(homing: bool, zero: bool, tmp_path: Path) -> None:
    original = make_calibration(7, homing=homing, zero=zero)
    path = tmp_path / "vive1.json"
    report = save_calibration(path, original)
    assert report.path == path
    assert report.moved_aside is None
    assert report.stale_temps_removed == 0
    loaded = load_calibration(path, TRACKER)
    assert loaded == original
    assert loaded.saved_at == datetime(2025, 12, 14, 9, 30, 7, tzinfo=timezone.utc)
    assert os.listdir(tmp_path) == ["vive1.json"]


TOOL = ToolOffset(
    tip_offset_m=Vector3(x=0.01, y=-0.02, z=0.16),
    pivot_b=Vector3(x=0.9, y=-0.4, z=1.3),
    rms_mm=0.55,
    rotation_range_deg=58.0,
    samples=500,
)


def test_a_tool_round_trips_and_a_file_without_one_has_none(tmp_path: Path) -> None:
    with_tool = make_calibration(7).model_copy(update={"tool": TOOL})
    path = tmp_path / "vive1.json"
    save_calibration(path, with_tool)
    assert json.loads(path.read_text())["tool"]["tip_offset_m"] == {
        "x": 0.01,
        "y": -0.02,
        "z": 0.16,
    }
    assert load_calibration(path, TRACKER) == with_tool
    doc = valid_doc(7)
    del doc["tool"]  # a file written before the tool existed
    write_json(path, doc)
    assert load_calibration(path, TRACKER).tool is None


def test_a_tool_farther_than_two_metres_is_an_invalid_file(tmp_path: Path) -> None:
    doc = valid_doc(7)
    doc["tool"] = TOOL.model_dump(mode="json") | {"tip_offset_m": {"x": 0.0, "y": 0.0, "z": 2.5}}
    path = tmp_path / "vive1.json"
    write_json(path, doc)
    with pytest.raises(CalibrationError) as info:
        load_calibration(path, TRACKER)
    assert info.value.code == "invalid_file" and "tool.tip_offset_m" in info.value.message


def test_file_is_indented_utf8_json_with_a_final_newline(tmp_path: Path) -> None:
    path = tmp_path / "vive1.json"
    save_calibration(path, make_calibration(3))
    text = path.read_bytes().decode("utf-8")
    assert text.endswith("}\n") and not text.endswith("\n\n")
    lines = text.splitlines()
    assert lines[0] == "{"
    assert lines[1] == '  "format": "tracker-homing/calibration",'
    assert '    "avg_samples": 50,' in lines
    assert json.loads(text) == valid_doc(3)
    assert json.loads(text)["homing"]["r_bc"] == [[0, 0, 1], [1, 0, 0], [0, 1, 0]]


def test_save_creates_the_folder(tmp_path: Path) -> None:
    path = tmp_path / "a" / "b" / "vive1.json"
    save_calibration(path, make_calibration(1))
    assert load_calibration(path, TRACKER) == make_calibration(1)


def test_saving_over_a_valid_file_replaces_it(tmp_path: Path) -> None:
    path = tmp_path / "vive1.json"
    save_calibration(path, make_calibration(1))
    report = save_calibration(path, make_calibration(2))
    assert report.moved_aside is None and report.moved_aside_reason is None
    assert load_calibration(path, TRACKER) == make_calibration(2)
    assert sorted(os.listdir(tmp_path)) == ["vive1.json", "vive1.json.bak"]
    assert report.backup == tmp_path / "vive1.json.bak"
    assert load_calibration(report.backup, TRACKER) == make_calibration(1)


def test_a_file_of_exactly_the_size_limit_loads(tmp_path: Path) -> None:
    path = tmp_path / "vive1.json"
    data = json.dumps(valid_doc()).encode()
    path.write_bytes(data + b" " * (MAX_FILE_BYTES - len(data)))
    assert path.stat().st_size == MAX_FILE_BYTES
    assert load_calibration(path, TRACKER) == make_calibration()


# --- load errors -----------------------------------------------------------------------


def test_missing_file_is_no_file(tmp_path: Path) -> None:
    path = tmp_path / "vive1.json"
    with pytest.raises(CalibrationError) as info:
        load_calibration(path, TRACKER)
    assert info.value.code == "no_file"
    assert info.value.path == path
    assert str(path) in info.value.message and "does not exist" in info.value.message
    assert str(info.value) == info.value.message


def _doc_with(change: Callable[[dict[str, Any]], None]) -> bytes:
    doc = valid_doc()
    change(doc)
    return json.dumps(doc, indent=2).encode()


def _set(path: str, value: object) -> Callable[[dict[str, Any]], None]:
    """A change that sets the dotted ``path`` of the document to ``value`` (None deletes)."""

    def change(doc: dict[str, Any]) -> None:
        *parents, last = path.split(".")
        node = doc
        for key in parents:
            node = node[key]
        if value is None:
            del node[last]
        else:
            node[last] = value

    return change


_VALID = json.dumps(valid_doc(), indent=2).encode()

INVALID_CASES: list[tuple[str, bytes, list[str]]] = [
    ("garbage bytes", b"\x89PNG\r\n\x1a\n\x00\xff\xfe\x00", ["not UTF-8 text", "offset 0"]),
    ("garbage text", b"hello world\n", ["not JSON at line 1, column 1"]),
    ("empty", b"", ["not JSON at line 1"]),
    ("truncated", _VALID[: len(_VALID) // 2], ["not JSON at line "]),
    ("bad line 3", b'{\n  "format": 1,\n  oops\n}\n', ["not JSON at line 3, column 3"]),
    ("NaN literal", _VALID.replace(b'"spread_mm": 0.25', b'"spread_mm": NaN'), ["NaN"]),
    ("array", b"[1, 2, 3]\n", ["is not a JSON object"]),
    ("too deep", b"[" * 100_000, ["nested too deeply"]),
    ("too large", _VALID + b" " * MAX_FILE_BYTES, ["larger than 1048576 bytes"]),
    (
        "wrong format",
        _doc_with(_set("format", "tracker-homing/other")),
        ["format 'tracker-homing/other'", "expected 'tracker-homing/calibration'"],
    ),
    ("no format", _doc_with(_set("format", None)), ["format None"]),
    ("wrong version", _doc_with(_set("version", 4)), ["version 4", "reads versions 1 and 2 and 3"]),
    ("bool version", _doc_with(_set("version", True)), ["version True"]),
    ("wrong tracker", _doc_with(_set("tracker", "vive2")), ["tracker 'vive2'", "not 'vive1'"]),
    (
        "samples wrong type",
        _doc_with(_set("homing.p1.samples", "many")),
        ["fails validation", "field homing.p1.samples", "integer", "'many'"],
    ),
    (
        "position wrong type",
        _doc_with(_set("homing.p2.position", [1, 2, 3])),
        ["field homing.p2.position"],
    ),
    ("negative spread", _doc_with(_set("zero.spread_mm", -1.0)), ["field zero.spread_mm"]),
    ("bad zero frame", _doc_with(_set("zero.frame", "base")), ["field zero.frame"]),
    ("extra field", _doc_with(_set("comment", "hi")), ["field comment", "Extra inputs"]),
    ("no saved_at", _doc_with(_set("saved_at", None)), ["field saved_at", "Field required"]),
    (
        "infinite number",
        _VALID.replace(b'"x": 0.001', b'"x": 1e999'),
        ["not finite at zero.position.x"],
    ),
    (
        "r_bc not orthonormal",
        _doc_with(_set("homing.r_bc", [[1, 0, 0], [0, 1, 0], [0, 0.1, 1]])),
        ["homing.r_bc", "not a rotation matrix"],
    ),
    (
        "r_bc reflection",
        _doc_with(_set("homing.r_bc", [[-1, 0, 0], [0, 1, 0], [0, 0, 1]])),
        ["homing.r_bc", "reflection"],
    ),
    ("r_bc 2x2", _doc_with(_set("homing.r_bc", [[1, 0], [0, 1]])), ["not a 3x3 matrix"]),
    (
        "quaternion not unit",
        _doc_with(_set("zero.orientation", {"x": 0, "y": 0, "z": 0, "w": 2})),
        ["zero.orientation", "not a unit quaternion", "norm 2"],
    ),
]


@pytest.mark.parametrize(
    ("data", "expected"), [c[1:] for c in INVALID_CASES], ids=[c[0] for c in INVALID_CASES]
)
def test_invalid_files_are_reported(data: bytes, expected: list[str], tmp_path: Path) -> None:
    path = tmp_path / "vive1.json"
    path.write_bytes(data)
    with pytest.raises(CalibrationError) as info:
        load_calibration(path, TRACKER)
    assert info.value.code == "invalid_file"
    assert info.value.message.startswith(f"calibration file {path} ")
    for part in expected:
        assert part in info.value.message
    assert path.read_bytes() == data  # loading never touches the file


def test_a_directory_is_invalid(tmp_path: Path) -> None:
    path = tmp_path / "vive1.json"
    path.mkdir()
    with pytest.raises(CalibrationError) as info:
        load_calibration(path, TRACKER)
    assert info.value.code == "invalid_file"
    assert "is not a regular file" in info.value.message


def test_an_unreadable_file_is_invalid(shared_folder: Path) -> None:
    path = shared_folder / "vive1.json"
    path.write_bytes(_VALID)
    path.chmod(0)
    with pytest.raises(CalibrationError) as info, unprivileged():
        load_calibration(path, TRACKER)
    assert info.value.code == "invalid_file"
    assert "cannot be read: permission denied" in info.value.message


# --- invalid files are moved aside, never overwritten ----------------------------------


@pytest.mark.parametrize(
    "name", ["garbage bytes", "truncated", "wrong version", "quaternion not unit", "too large"]
)
def test_an_invalid_file_is_moved_aside_on_save(name: str, tmp_path: Path) -> None:
    data, expected = next((c[1], c[2]) for c in INVALID_CASES if c[0] == name)
    path = tmp_path / "vive1.json"
    path.write_bytes(data)
    report = save_calibration(path, make_calibration(5), now=NOW)
    assert report.moved_aside == tmp_path / f"vive1.json.invalid-{STAMP}"
    assert report.moved_aside.read_bytes() == data
    assert report.moved_aside_reason is not None
    assert all(part in report.moved_aside_reason for part in expected)
    assert load_calibration(path, TRACKER) == make_calibration(5)
    assert sorted(os.listdir(tmp_path)) == ["vive1.json", f"vive1.json.invalid-{STAMP}"]


def test_moving_aside_never_clobbers_an_earlier_one(tmp_path: Path) -> None:
    path = tmp_path / "vive1.json"
    earlier = tmp_path / f"vive1.json.invalid-{STAMP}"
    earlier.write_bytes(b"earlier bad file")
    contents = [b"second bad file", b"{not json", b"\x00\x01"]
    for i, data in enumerate(contents, start=1):
        path.write_bytes(data)
        report = save_calibration(path, make_calibration(i), now=NOW)
        assert report.moved_aside == tmp_path / f"vive1.json.invalid-{STAMP}-{i}"
    assert earlier.read_bytes() == b"earlier bad file"
    for i, data in enumerate(contents, start=1):
        assert (tmp_path / f"vive1.json.invalid-{STAMP}-{i}").read_bytes() == data
    assert load_calibration(path, TRACKER) == make_calibration(3)
    assert temp_files(tmp_path) == []


def test_moved_aside_name_uses_the_current_utc_time(tmp_path: Path) -> None:
    path = tmp_path / "vive1.json"
    path.write_bytes(b"junk")
    before = datetime.now(timezone.utc).replace(microsecond=0)
    report = save_calibration(path, make_calibration())
    after = datetime.now(timezone.utc)
    assert report.moved_aside is not None
    match = re.fullmatch(r"vive1\.json\.invalid-(\d{8}T\d{6}Z)", report.moved_aside.name)
    assert match is not None
    stamp = datetime.strptime(match[1], "%Y%m%dT%H%M%SZ").replace(tzinfo=timezone.utc)
    assert before <= stamp <= after


def test_a_directory_in_the_way_is_moved_aside_with_its_content(tmp_path: Path) -> None:
    path = tmp_path / "vive1.json"
    path.mkdir()
    (path / "inside.txt").write_bytes(b"keep me")
    report = save_calibration(path, make_calibration(), now=NOW)
    assert report.moved_aside == tmp_path / f"vive1.json.invalid-{STAMP}"
    assert (report.moved_aside / "inside.txt").read_bytes() == b"keep me"
    assert load_calibration(path, TRACKER) == make_calibration()


# --- refusing to write what could not be loaded back -----------------------------------


def test_a_non_finite_calibration_is_not_saved(tmp_path: Path) -> None:
    base = make_calibration()
    assert base.zero is not None
    zero = base.zero.model_copy(update={"position": Vector3(x=math.nan, y=0.0, z=0.0)})
    with pytest.raises(CalibrationError) as info:
        save_calibration(tmp_path / "vive1.json", base.model_copy(update={"zero": zero}))
    assert info.value.code == "save_failed"
    assert "not finite at zero.position.x" in info.value.message
    assert os.listdir(tmp_path) == []


def test_a_calibration_with_a_bad_rotation_is_not_saved(tmp_path: Path) -> None:
    homing = make_homing()
    p3 = homing.p3.model_copy(update={"orientation": Quaternion(x=0.0, y=0.0, z=0.0, w=0.5)})
    bad = make_calibration().model_copy(update={"homing": homing.model_copy(update={"p3": p3})})
    with pytest.raises(CalibrationError) as info:
        save_calibration(tmp_path / "vive1.json", bad)
    assert info.value.code == "save_failed"
    assert "homing.p3.orientation" in info.value.message
    assert os.listdir(tmp_path) == []


# --- OS failures -----------------------------------------------------------------------


def assert_save_failed(report: dict[str, Any] | CalibrationError, path: Path, reason: str) -> None:
    if isinstance(report, CalibrationError):
        code, message = report.code, report.message
    else:
        assert report["ok"] is False, report
        code, message = report["code"], report["message"]
    assert code == "save_failed"
    assert f"cannot save calibration file {path}: {reason}" in message, message


@pytest.mark.parametrize("depth", ["folder", "folder/sub"])
def test_folder_path_that_is_a_file(depth: str, tmp_path: Path) -> None:
    blocker = tmp_path / "folder"
    blocker.write_bytes(b"a regular file")
    path = tmp_path / depth / "vive1.json"
    with pytest.raises(CalibrationError) as info:
        save_calibration(path, make_calibration())
    assert_save_failed(info.value, path, "not a directory")
    assert "creating its folder" in info.value.message
    assert blocker.read_bytes() == b"a regular file"
    assert os.listdir(tmp_path) == ["folder"]


@contextlib.contextmanager
def unprivileged() -> Iterator[None]:
    """As root, act as uid/gid 65534 (which drops the capabilities that ignore file modes)."""
    if os.geteuid() != 0:
        yield
        return
    os.setegid(65534)
    os.seteuid(65534)
    try:
        yield
    finally:
        os.seteuid(0)
        os.setegid(0)


@pytest.fixture
def shared_folder() -> Iterator[Path]:
    """A folder under the system temp dir that uid 65534 can reach (tmp_path's parents are 0700)."""
    root = Path(tempfile.mkdtemp(prefix="th-store-"))
    root.chmod(0o755)
    try:
        yield root
    finally:
        for dirpath, _dirs, _files in os.walk(root):
            os.chmod(dirpath, 0o755)
        shutil.rmtree(root)


def test_read_only_folder_permission_denied(shared_folder: Path) -> None:
    folder = shared_folder / "calibration"
    path = folder / "vive1.json"
    save_calibration(path, make_calibration(1))
    old = path.read_bytes()
    folder.chmod(0o555)
    with pytest.raises(CalibrationError) as info, unprivileged():
        save_calibration(path, make_calibration(2))
    assert_save_failed(info.value, path, "permission denied")
    assert path.read_bytes() == old
    assert os.listdir(folder) == ["vive1.json"]


def test_file_size_limit_fails_mid_write_and_leaves_no_temp(tmp_path: Path) -> None:
    path = tmp_path / "vive1.json"
    save_calibration(path, make_calibration(1))
    old = path.read_bytes()
    assert len(old) > 1000
    result = run_helper("save", str(path), "2", "--fsize-limit", "1000")
    assert_save_failed(result, path, "file too large")
    assert "writing the temporary file" in result["message"]
    assert path.read_bytes() == old
    assert os.listdir(tmp_path) == ["vive1.json"]


def test_failed_save_leaves_an_invalid_file_where_it_was(tmp_path: Path) -> None:
    path = tmp_path / "vive1.json"
    path.write_bytes(b"not a calibration")
    result = run_helper("save", str(path), "2", "--fsize-limit", "1000")
    assert_save_failed(result, path, "file too large")
    assert path.read_bytes() == b"not a calibration"
    assert os.listdir(tmp_path) == ["vive1.json"]


def in_mount_namespace(script: str, *args: str) -> dict[str, Any]:
    """Run ``sh -c script args`` in a private mount namespace; the JSON of its last line."""
    prefix = unshare_prefix()
    if prefix is None:
        pytest.skip("cannot mount in a private mount namespace here (unshare unavailable)")
    proc = subprocess.run(
        [*prefix, "sh", "-c", script, "sh", *args],
        capture_output=True,
        text=True,
        timeout=CHILD_TIMEOUT_S,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    report: dict[str, Any] = json.loads(proc.stdout.strip().splitlines()[-1])
    return report


def test_read_only_file_system(tmp_path: Path) -> None:
    folder = tmp_path / "ro"
    path = folder / "vive1.json"
    save_calibration(path, make_calibration(1))
    old = path.read_bytes()
    script = (
        'mount --bind "$1" "$1" && mount -o remount,bind,ro "$1" '
        '&& exec "$2" "$3" save "$1/vive1.json" 2'
    )
    result = in_mount_namespace(script, str(folder), sys.executable, str(HELPER))
    assert_save_failed(result, path, "read-only file system")
    assert path.read_bytes() == old
    assert os.listdir(folder) == ["vive1.json"]


def test_no_space_left_on_device(tmp_path: Path) -> None:
    folder = tmp_path / "full"
    folder.mkdir()
    script = 'mount -t tmpfs -o size=64k tmpfs "$1" && exec "$2" "$3" enospc "$1"'
    result = in_mount_namespace(script, str(folder), sys.executable, str(HELPER))
    assert_save_failed(result, folder / "vive1.json", "no space left on device")
    assert result["old_unchanged"] is True
    assert result["entries"] == ["vive1.json"]
    assert os.listdir(folder) == []  # the tmpfs went away with the namespace


# --- temporary files of crashed saves --------------------------------------------------


def test_stale_temp_files_of_dead_processes_are_removed(tmp_path: Path) -> None:
    dead = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"],
        check=True,
        capture_output=True,
        text=True,
        timeout=CHILD_TIMEOUT_S,
    )
    dead_pid = int(dead.stdout)
    with subprocess.Popen(
        [sys.executable, "-c", "import sys; sys.stdin.read()"], stdin=subprocess.PIPE
    ) as alive:
        try:
            stale = tmp_path / f".vive1.json.{dead_pid}.0badc0de.tmp"
            live = tmp_path / f".vive1.json.{alive.pid}.0badc0de.tmp"
            other = tmp_path / f".other.json.{dead_pid}.0badc0de.tmp"
            for p in (stale, live, other):
                p.write_bytes(b"{partial")
            report = save_calibration(tmp_path / "vive1.json", make_calibration())
            assert report.stale_temps_removed == 1
            assert not stale.exists() and live.exists() and other.exists()
            assert stat.S_ISREG((tmp_path / "vive1.json").stat().st_mode)
        finally:
            assert alive.stdin is not None
            alive.stdin.close()
            alive.wait(timeout=CHILD_TIMEOUT_S)


def _start_ticks(pid: int) -> int:
    """Field 22 of /proc/PID/stat (proc(5)), read here independently of the store."""
    text = Path(f"/proc/{pid}/stat").read_text()
    return int(text[text.rindex(")") + 2 :].split()[19])


def test_a_pid_given_to_another_process_keeps_no_stale_temp(tmp_path: Path) -> None:
    """A temp file of a killed save whose PID now runs another process (pid_max wraps):
    the start time in its name is not that process's, so the next save removes it."""
    with subprocess.Popen(
        [sys.executable, "-c", "import sys; sys.stdin.read()"], stdin=subprocess.PIPE
    ) as alive:
        try:
            start = _start_ticks(alive.pid)
            reused = [
                tmp_path / f".vive1.json.{alive.pid}.{start - 1}.0badc0de.tmp",
                tmp_path / f".vive1.json.bak.{alive.pid}.{start + 1}.0badc0de.tmp",
            ]
            live = tmp_path / f".vive1.json.{alive.pid}.{start}.0badc0de.tmp"
            for p in (*reused, live):
                p.write_bytes(b"{partial")
            report = save_calibration(tmp_path / "vive1.json", make_calibration())
            assert report.stale_temps_removed == 2
            assert not any(p.exists() for p in reused) and live.exists()
        finally:
            assert alive.stdin is not None
            alive.stdin.close()
            alive.wait(timeout=CHILD_TIMEOUT_S)


def test_the_store_names_its_temp_files_with_the_process_start_time(tmp_path: Path) -> None:
    """A save killed after writing its temp file leaves pid and start time in the name."""
    script = (
        "import os, sys\n"
        "from pathlib import Path\n"
        "from tracker_homing.io import calibration_store as store\n"
        "from support.calibration import make_calibration\n"
        "real = store.os.replace\n"
        "def kill_at_rename(src, dst):\n"
        "    if str(src).endswith('.tmp') and not str(src).startswith(str(Path(dst)) + '.'):\n"
        "        os._exit(9)\n"
        "    real(src, dst)\n"
        "store.os.replace = kill_at_rename\n"
        "print(os.getpid(), flush=True)\n"
        "store.save_calibration(Path(sys.argv[1]), make_calibration())\n"
    )
    child = subprocess.run(
        [sys.executable, "-c", script, str(tmp_path / "vive1.json")],
        capture_output=True,
        text=True,
        timeout=CHILD_TIMEOUT_S,
        env={**os.environ, "PYTHONPATH": str(HELPER.parents[1])},
        check=False,
    )
    assert child.returncode == 9, child.stderr
    (left,) = temp_files(tmp_path)
    pid = int(child.stdout)
    assert re.fullmatch(rf"\.vive1\.json\.{pid}\.\d+\.[0-9a-f]{{8}}\.tmp", left), left
    assert save_calibration(tmp_path / "vive1.json", make_calibration()).stale_temps_removed == 1
    assert temp_files(tmp_path) == []


def test_write_probes_of_killed_starts_are_removed(tmp_path: Path) -> None:
    """`serve` proves the folder writable with a probe file; one left by a kill at start is
    removed by the next check and by the next save; a running process's probe is kept."""
    dead = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"],
        check=True,
        capture_output=True,
        text=True,
        timeout=CHILD_TIMEOUT_S,
    )
    dead_pid = int(dead.stdout)
    own = f"{os.getpid()}.{_start_ticks(os.getpid())}"
    stale = [
        tmp_path / f".write-probe.{dead_pid}.12345.0badc0de.tmp",
        tmp_path / f".write-probe.renamed.{os.getpid()}.1.0badc0de.tmp",
    ]
    live = tmp_path / f".write-probe.{own}.0badc0de.tmp"
    for p in (*stale, live):
        p.write_bytes(b"{}\n")
    check_writable(tmp_path)
    assert not any(p.exists() for p in stale) and live.exists()
    stale[0].write_bytes(b"{}\n")
    assert save_calibration(tmp_path / "vive1.json", make_calibration()).stale_temps_removed == 1
    assert sorted(os.listdir(tmp_path)) == [live.name, "vive1.json"]


# --- symbolic links ----------------------------------------------------------------------


def test_a_symlinked_file_is_written_through(tmp_path: Path) -> None:
    """The link stays a link; the file it points to is replaced, its backup beside it."""
    storage, cells = tmp_path / "storage", tmp_path / "cells"
    storage.mkdir()
    cells.mkdir()
    target = storage / "vive1.json"
    link = cells / "vive1.json"
    save_calibration(target, make_calibration(1))
    link.symlink_to(target)
    stale = storage / ".vive1.json.999999.1.0badc0de.tmp"  # a crashed save beside the target
    stale.write_bytes(b"{partial")
    report = save_calibration(link, make_calibration(2))
    assert report.path == target and report.backup == storage / "vive1.json.bak"
    assert link.is_symlink() and os.readlink(link) == str(target)
    assert load_calibration(target, TRACKER) == make_calibration(2)
    assert load_calibration(storage / "vive1.json.bak", TRACKER) == make_calibration(1)
    assert os.listdir(cells) == ["vive1.json"]
    assert sorted(os.listdir(storage)) == ["vive1.json", "vive1.json.bak"]
    assert load_calibration(link, TRACKER) == make_calibration(2)


def test_a_chain_of_links_and_a_dangling_link_are_followed(tmp_path: Path) -> None:
    (tmp_path / "storage").mkdir()
    target = tmp_path / "storage" / "new" / "vive1.json"  # not there yet, nor its folder
    middle = tmp_path / "middle.json"
    link = tmp_path / "vive1.json"
    middle.symlink_to(target)
    link.symlink_to(middle)
    assert file_to_write(link) == target
    save_calibration(link, make_calibration(3))
    assert link.is_symlink() and middle.is_symlink()
    assert load_calibration(target, TRACKER) == make_calibration(3)


def test_a_loop_of_links_is_not_saved_over(tmp_path: Path) -> None:
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    a.symlink_to(b)
    b.symlink_to(a)
    with pytest.raises(CalibrationError) as info:
        save_calibration(a, make_calibration())
    assert info.value.code == "save_failed" and "loop" in info.value.message
    assert a.is_symlink() and b.is_symlink()
    assert sorted(os.listdir(tmp_path)) == ["a.json", "b.json"]


# --- files of another service ------------------------------------------------------------


@pytest.mark.parametrize(
    ("prefix", "tracker", "owner"),
    [("cellB", TRACKER, "prefix 'cellA', not 'cellB'"), ("cellA", "vive2", "tracker 'vive1'")],
)
def test_a_file_of_another_prefix_or_tracker_is_never_moved_aside(
    prefix: str, tracker: str, owner: str, tmp_path: Path
) -> None:
    path = tmp_path / "vive1.json"
    save_calibration(path, make_calibration(1, prefix="cellA"))
    theirs = path.read_bytes()
    with pytest.raises(CalibrationError) as info:
        save_calibration(path, make_calibration(2, prefix=prefix, tracker=tracker))
    assert info.value.code == "save_failed"
    assert str(path) in info.value.message and owner in info.value.message
    assert info.value.owner == f"cellA/{TRACKER}"
    assert path.read_bytes() == theirs
    assert sorted(os.listdir(tmp_path)) == ["vive1.json"]
