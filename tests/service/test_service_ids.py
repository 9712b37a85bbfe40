"""Tracker ids never reach the file system unchecked (issue 5): bad ids are refused first."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

from support.service import CLI, ServiceProcess
from support.sessions import get_json, get_json_when_ready, open_session

BAD_IDS = ["..", "a.b", "x" * 65, "a*b", "a$b"]


def _tree(folder: Path) -> list[Path]:
    return sorted(folder.rglob("*"))


@pytest.mark.parametrize("tracker", BAD_IDS)
def test_serve_refuses_a_bad_tracker_id_before_touching_files(tmp_path: Path, tracker: str) -> None:
    folder = tmp_path / "cal"
    done = subprocess.run(
        [*CLI, "serve", "--tracker", tracker, "--calibration-path", str(folder / "{id}.json")],
        capture_output=True,
        text=True,
        timeout=30,
        check=False,
    )
    assert done.returncode == 2, done.stderr
    assert "invalid tracker id" in done.stderr
    assert not folder.exists()


def test_queries_with_bad_ids_are_refused_and_touch_no_file(tmp_path: Path) -> None:
    folder = tmp_path / "cal"
    folder.mkdir()
    (folder / "keep.json").write_text("{}\n")
    before = _tree(folder)
    with (
        ServiceProcess(folder, ["--tracker", "vive1"]) as service,
        open_session("client", connect=[service.endpoint]) as session,
    ):
        assert get_json_when_ready(session, "tracker/vive1/status")[0][0]
        for tracker in ["..", "a.b", "x" * 65]:
            for leaf in ("cmd/load", "cmd/zero", "status", "calibration"):
                replies = get_json(session, f"tracker/{tracker}/{leaf}", timeout_s=10.0)
                assert len(replies) == 1, (tracker, leaf, replies)
                ok, doc = replies[0]
                assert not ok and doc["error"] == "bad_request", (tracker, leaf, doc)
                assert "invalid tracker id" in doc["message"]
        [(ok, status)] = get_json(session, "tracker/vive1/status", timeout_s=10.0)
        assert ok and status["samples"]["accepted"] == 0
    assert _tree(folder) == before
