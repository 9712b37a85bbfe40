"""Crash safety of the calibration save: SIGKILL a saving process at random moments.

A fork server (``support/calibration.py forkserver``, a fresh interpreter with the store
imported) forks one worker per round; the worker saves the numbered calibrations N, N+1, ...
to one file and prints ``saved K`` after each save returns. The test waits for a random
number of save lines (1-3), waits a random 0-2 ms more (the kill moment, not a
synchronisation), SIGKILLs the worker and, once the fork server has reaped it, checks that
the file loads and is exactly the last calibration reported saved or the one being saved
after it. The next round's worker must save over whatever the kill left behind. Forking
from a warm interpreter keeps 400 rounds to a few seconds on a 2-core box.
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
from tracker_homing.io.calibration_store import load_calibration, save_calibration

HELPER = Path(__file__).resolve().parents[1] / "support" / "calibration.py"
KILLS = 400
SEED = 20251214
LINE_TIMEOUT_S = 20.0
MAX_KILL_DELAY_S = 0.002


def test_sigkill_during_saves_leaves_the_old_or_the_new_file(tmp_path: Path) -> None:
    rng = random.Random(SEED)
    path = tmp_path / "calibration" / "vive1.json"
    started = time.monotonic()
    server = subprocess.Popen(
        [sys.executable, str(HELPER), "forkserver", str(path)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
    )
    assert server.stdin is not None and server.stdout is not None
    reader = LineReader(server.stdout.fileno())
    worker = 0
    kills = new_on_disk = temp_left = 0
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
            while True:  # save lines written before the kill, then the reaped status
                line = reader.readline()
                if line.startswith("saved "):
                    last_saved = int(line.split()[1])
                    continue
                break
            assert line.startswith(f"exited {worker} "), line
            status = int(line.split()[2])
            assert os.WIFSIGNALED(status) and os.WTERMSIG(status) == signal.SIGKILL, status
            worker = 0
            kills += 1

            loaded = load_calibration(path, TRACKER)
            assert loaded.zero is not None
            n = loaded.zero.samples - 1
            assert n in (last_saved, last_saved + 1), (n, last_saved)
            assert loaded == make_calibration(n)
            new_on_disk += n == last_saved + 1
            names = os.listdir(path.parent)
            assert not any(".invalid-" in name for name in names), names
            temp_left += any(name.endswith(".tmp") for name in names)
            next_n = last_saved + 2
    finally:
        if worker:
            os.kill(worker, signal.SIGKILL)
        server.stdin.close()
        server.wait(timeout=LINE_TIMEOUT_S)
    assert server.returncode == 0

    # The parent saves over whatever the last kill left; stale temp files go away.
    before = load_calibration(path, TRACKER)
    report = save_calibration(path, make_calibration(next_n))
    assert report.moved_aside is None
    assert load_calibration(path, TRACKER) == make_calibration(next_n)
    assert sorted(os.listdir(path.parent)) == ["vive1.json", "vive1.json.bak"]
    assert load_calibration(path.with_name("vive1.json.bak"), TRACKER) == before
    assert kills == KILLS
    # Kills landed inside saves (a temp file or the not-yet-reported file left behind).
    assert temp_left + new_on_disk > 0
    print(
        f"\n{kills} SIGKILLs in {time.monotonic() - started:.1f} s: "
        f"{temp_left} left a temp file, {new_on_disk} left the unreported new file"
    )
