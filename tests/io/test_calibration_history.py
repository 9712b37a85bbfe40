"""The calibration history beside the file (contract §10): ``{name}.history.jsonl``.

Every save appends one revision (1, 2, 3, … never reused, even after trimming to the last
100); a revision reads back exactly as it was saved; a SIGKILL at a random moment of a save
leaves a history whose every line is a valid entry, with consecutive revisions ending at the
last calibration reported saved or the one after it (as the file test in
``test_calibration_crash.py``, with the same fork server pattern).
"""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

from support.calibration import TRACKER, make_calibration
from support.pipes import LineReader
from tracker_homing.contract.calibration import HistoryEntry
from tracker_homing.io.calibration_store import (
    append_history,
    history_path,
    history_revision,
    load_calibration,
    read_history,
    save_calibration,
)

HELPER = Path(__file__).resolve().parents[1] / "support" / "calibration.py"
KILLS = 100
SEED = 20261225
MAX_KILL_DELAY_S = 0.02  # longer than one save and its history line


def save(path: Path, n: int, kind: str = "zero") -> HistoryEntry:
    """What the service does on a save: the file, then its history line."""
    calibration = make_calibration(n)
    save_calibration(path, calibration)
    return append_history(path, calibration, kind, 1_700_000_000.0 + n)


def test_history_sits_beside_the_file(tmp_path: Path) -> None:
    path = tmp_path / "calibration" / "vive1.json"
    assert read_history(path, TRACKER) == []
    entry = save(path, 1, "teach")
    assert history_path(path) == path.with_name("vive1.json.history.jsonl")
    assert entry.revision == 1 and entry.kind == "teach" and entry.method == "three_point"
    assert entry.saved_at == 1_700_000_001.0
    assert entry.quality == make_calibration(1).homing.quality  # type: ignore[union-attr]
    assert read_history(path, TRACKER) == [entry]


def test_200_saves_keep_the_last_100_and_never_reuse_a_revision(tmp_path: Path) -> None:
    path = tmp_path / "vive1.json"
    for n in range(1, 201):
        assert save(path, n).revision == n
    entries = read_history(path, TRACKER)
    assert [e.revision for e in entries] == list(range(101, 201))
    assert [e.calibration for e in entries] == [make_calibration(n) for n in range(101, 201)]
    assert len(history_path(path).read_text().splitlines()) == 100
    assert save(path, 201).revision == 201  # after trimming: the next number, not 101


def test_a_revision_reads_back_exactly_as_saved(tmp_path: Path) -> None:
    path = tmp_path / "vive1.json"
    for n in range(1, 6):
        save(path, n)
    assert history_revision(path, TRACKER, 2) == make_calibration(2)
    assert load_calibration(path, TRACKER) == make_calibration(5)
    assert history_revision(path, TRACKER, 9) is None


def test_lines_of_another_tracker_or_broken_ones_are_skipped(tmp_path: Path) -> None:
    path = tmp_path / "vive1.json"
    save(path, 1)
    other = make_calibration(2, tracker="vive2")
    stranger = HistoryEntry(
        revision=7,
        saved_at=0.0,
        kind="zero",
        method="three_point",
        quality=None,
        uncertainty=None,
        calibration=other,
    )
    with history_path(path).open("a") as stream:
        stream.write("{not json\n" + stranger.model_dump_json() + "\n")
    assert [e.revision for e in read_history(path, TRACKER)] == [1]
    assert save(path, 3).revision == 2


def test_sigkill_during_saves_leaves_a_valid_history(tmp_path: Path) -> None:
    rng = random.Random(SEED)
    path = tmp_path / "calibration" / "vive1.json"
    server = subprocess.Popen(
        [sys.executable, str(HELPER), "forkserver", str(path), "--with-history"],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        env={**os.environ, "PYTHONPATH": str(HELPER.parents[1])},
    )
    assert server.stdin is not None and server.stdout is not None
    reader = LineReader(server.stdout.fileno())
    worker = 0
    between = temps_left = 0
    started = time.monotonic()
    try:
        assert reader.readline() == "ready"
        next_n = 0
        for _ in range(KILLS):
            server.stdin.write(f"run {next_n}\n".encode())
            server.stdin.flush()
            kind, _, pid_text = reader.readline().partition(" ")
            assert kind == "pid", kind
            worker = int(pid_text)
            last_saved = next_n - 1
            for _ in range(rng.randint(1, 3)):
                line = reader.readline()
                assert line.startswith("saved "), line
                last_saved = int(line.split()[1])
            time.sleep(rng.uniform(0.0, MAX_KILL_DELAY_S))
            os.kill(worker, signal.SIGKILL)
            while True:
                line = reader.readline()
                if line.startswith("saved "):
                    last_saved = int(line.split()[1])
                    continue
                break
            assert line.startswith(f"exited {worker} "), line
            worker = 0

            lines = history_path(path).read_text().splitlines()
            entries = [HistoryEntry.model_validate_json(text) for text in lines]  # all valid
            revisions = [e.revision for e in entries]
            assert revisions == list(range(revisions[0], revisions[0] + len(revisions)))
            assert len(entries) <= 100
            last = entries[-1].calibration
            n = last.zero.samples - 1  # type: ignore[union-attr]
            assert n in (last_saved, last_saved + 1), (n, last_saved)
            assert last == make_calibration(n)
            on_disk = load_calibration(path, TRACKER).zero.samples - 1  # type: ignore[union-attr]
            assert on_disk in (n, n + 1)  # the file is written first, then its history line
            between += on_disk == n + 1
            temps_left += any(
                name.startswith(".vive1.json.history.jsonl.") for name in os.listdir(path.parent)
            )
            next_n = max(n, on_disk) + 1
    finally:
        if worker:
            os.kill(worker, signal.SIGKILL)
        server.stdin.close()
        server.wait(timeout=20.0)
    assert server.returncode == 0
    save(path, next_n)  # over whatever the last kill left: stale temporary histories go away
    names = os.listdir(path.parent)
    assert not any(name.startswith(".vive1.json.history.jsonl.") for name in names), names
    # Kills landed inside history writes (a temporary history left) or between the two.
    assert temps_left + between > 0
    print(
        f"\n{KILLS} SIGKILLs in {time.monotonic() - started:.1f} s: {temps_left} left a "
        f"temporary history, {between} came between the file and its history line"
    )
