"""Progress a person can see: the live line of teach/zero/verify on a terminal (a real pty),
none in a pipe, and ``watch --jitter``'s noise figures against the simulator's known noise."""

from __future__ import annotations

import io
import math
import os
import pty
import re
import signal
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh
from scipy.spatial.transform import Rotation

from support.cli import CLI, STOP_WITHIN_S, CliProcess
from support.service import Cell, served
from support.sessions import SessionFactory, free_port, tcp_endpoint
from tracker_homing.cli.progress import (
    AveragingProgress,
    Spread,
    hold_still,
    progress_line,
    spread_of,
)
from tracker_homing.contract.keys import TrackerKeys

LINE = re.compile(r"(teach|zero|verify)( P\d)?: (\d+)/(\d+) samples, peak spread ([\d.]+) mm")


def test_spread_of_equals_numpy_and_scipy() -> None:
    """Peak and RMS distance to the mean position [mm], angle to the mean rotation [deg]."""
    rng = np.random.default_rng(3)
    points = rng.normal([0.1, 0.2, 0.3], 0.001, (50, 3))
    rotations = Rotation.from_rotvec(rng.normal(0.0, 0.01, (50, 3))) * Rotation.from_rotvec(
        [0.3, 0.0, 0.0]
    )
    poses = [
        (tuple(p), (float(q[3]), float(q[0]), float(q[1]), float(q[2])))
        for p, q in zip(points, rotations.as_quat(), strict=True)
    ]
    spread = spread_of(poses)
    assert spread is not None
    distances = np.linalg.norm(points - points.mean(axis=0), axis=1) * 1000.0
    angles = np.degrees((rotations.mean().inv() * rotations).magnitude())
    assert spread.samples == 50
    assert spread.peak_mm == pytest.approx(distances.max(), rel=1e-9)
    assert spread.rms_mm == pytest.approx(math.sqrt(np.mean(distances**2)), rel=1e-9)
    assert spread.peak_deg == pytest.approx(angles.max(), rel=1e-6)
    assert spread_of([]) is None


def test_hold_still_rule() -> None:
    """Over half the limit, or a rise by more than a tenth of it in one refresh."""
    quiet = Spread(10, 0.4, 0.1, 0.2, 0.05)
    assert not hold_still(quiet, None, 5.0, 2.0)
    assert hold_still(Spread(10, 2.6, 0.1, 1.0, 0.05), None, 5.0, 2.0)
    assert hold_still(Spread(10, 0.4, 1.1, 0.2, 0.5), None, 5.0, 2.0)
    assert hold_still(Spread(20, 1.0, 0.1, 0.3, 0.05), quiet, 5.0, 2.0)  # +0.6 mm > 0.5
    assert not hold_still(Spread(20, 0.8, 0.25, 0.3, 0.05), quiet, 5.0, 2.0)
    line = progress_line("teach P2", 37, 100, quiet, True)
    assert line == "teach P2: 37/100 samples, peak spread 0.40 mm 0.10 deg  hold still"


@pytest.fixture
def cell(tmp_path: Path) -> Iterator[Cell]:
    """A service and a simulated tracker at 200 Hz (0.3 mm, 0.05 deg noise per axis)."""
    with served(tmp_path, rate_hz=200.0) as running:
        yield running


class PtyTeach:
    """``teach`` with stderr on a pty (a terminal) and stdout a pipe; the pty's text kept."""

    def __init__(self, cell: Cell, *extra: str) -> None:
        self.master, slave = pty.openpty()
        self.proc = subprocess.Popen(
            [*CLI, *cell.cli_args("teach", *extra)],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=slave,
            text=True,
        )
        os.close(slave)
        self.text = ""
        self._cond = threading.Condition()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        while True:
            try:
                data = os.read(self.master, 4096)
            except OSError:  # the pty closed with the process
                return
            if not data:
                return
            with self._cond:
                self.text += data.decode(errors="replace")
                self._cond.notify_all()

    def lines(self) -> list[str]:
        """The progress lines drawn so far (split on the carriage returns that redraw them)."""
        with self._cond:
            parts = self.text.split("\r")
        return [p.replace("\x1b[K", "") for p in parts if LINE.search(p)]

    def counts(self) -> list[tuple[int, int]]:
        """(n, N) of every progress line so far."""
        found = [LINE.search(line) for line in self.lines()]
        return [(int(m.group(3)), int(m.group(4))) for m in found if m]

    def wait_count(self, at_least: int, timeout_s: float = 20.0) -> None:
        with self._cond:
            self._cond.wait_for(
                lambda: any(n >= at_least for n, _ in self.counts()), timeout=timeout_s
            )
        assert any(n >= at_least for n, _ in self.counts()), self.text

    def finish(self, timeout_s: float = 30.0) -> tuple[int, str]:
        try:
            stdout, _ = self.proc.communicate(timeout=timeout_s)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
            os.close(self.master)
        return self.proc.returncode, stdout


def test_teach_on_a_terminal_shows_the_window_filling_and_hold_still(cell: Cell) -> None:
    """n/N grows to N, the spread shows, a 4 mm jump mid-window shows "hold still", and the
    reply JSON still comes on stdout."""
    teach = PtyTeach(cell, "--samples", "600")
    teach.wait_count(150)
    quiet = teach.lines()
    cell.sim.move_to((0.004, 0.0, 0.0))  # 4 mm: within the moved limit of 5 mm
    code, stdout = teach.finish()
    assert code == 0, teach.text
    assert '"ok": true' in stdout
    counts = teach.counts()
    assert all(target == 600 for _, target in counts)
    assert [n for n, _ in counts] == sorted(n for n, _ in counts)
    assert not any("hold still" in line for line in quiet), quiet
    assert any("hold still" in line for line in teach.lines()), teach.text


def test_teach_in_a_pipe_prints_no_progress(cell: Cell) -> None:
    code, stdout, stderr = CliProcess(*cell.cli_args("teach", "--samples", "50")).finish(30.0)
    assert code == 0, stderr
    assert "samples," not in stderr and "\r" not in stderr and "\r" not in stdout
    assert '"ok": true' in stdout


def test_watch_jitter_shows_the_simulated_noise(cell: Cell) -> None:
    """The sim's noise is N(0, 0.3 mm) per axis and a rotation vector N(0, 0.05 deg) per axis:
    RMS distance to the mean 0.3·√3 = 0.52 mm, RMS angle 0.05·√3 = 0.087 deg."""
    watch = CliProcess(*cell.cli_args("watch", "--jitter", "400", "--duration", "4"))
    code, stdout, stderr = watch.finish(30.0)
    assert code == 0, stderr
    full = [line for line in stdout.splitlines() if "over 400" in line and "noise" in line]
    assert full, stdout
    figures = re.search(
        r"noise ([\d.]+) mm ([\d.]+) deg rms, peak ([\d.]+) mm ([\d.]+) deg over 400", full[-1]
    )
    assert figures, full[-1]
    rms_mm, rms_deg, peak_mm, peak_deg = map(float, figures.groups())
    assert rms_mm == pytest.approx(0.3 * math.sqrt(3.0), rel=0.2)
    assert rms_deg == pytest.approx(0.05 * math.sqrt(3.0), rel=0.2)
    assert rms_mm < peak_mm < 3.0
    assert rms_deg < peak_deg < 0.5


def test_ctrl_c_on_a_terminal_stops_within_a_second(cell: Cell) -> None:
    """SIGINT while the line is drawn: the cancelled reply, exit 1, within a second, and no
    traceback from the progress thread (it may be inside a status query then)."""
    teach = PtyTeach(cell, "--samples", "100000")
    teach.wait_count(20)
    sent = time.monotonic()
    teach.proc.send_signal(signal.SIGINT)
    code, stdout = teach.finish()
    took = time.monotonic() - sent
    assert code == 1, teach.text
    assert '"error": "cancelled"' in stdout
    assert took < STOP_WITHIN_S, f"{took:.2f} s"
    assert "Traceback" not in teach.text and "Exception" not in teach.text


def test_the_progress_thread_has_left_its_query_when_the_command_ends(
    zsession: SessionFactory,
) -> None:
    """The command closes its session right after: a status query of the progress thread still
    in flight then made close() fail ("Already borrowed") and the process abort (exit -6)."""
    endpoint = tcp_endpoint(free_port())
    service = zsession("peer", listen=[endpoint])
    held: list[zenoh.Query] = []
    asked = threading.Event()

    def on_status(query: zenoh.Query) -> None:  # never answered: the query stays in flight
        held.append(query)
        asked.set()

    service.declare_queryable("tracker/vive1/status", on_status)
    session = zsession("client", connect=[endpoint])
    progress = AveragingProgress(session, TrackerKeys("tracker", "vive1"), io.StringIO())
    with progress:
        assert asked.wait(10.0), "the progress thread never asked for the status"
    assert not progress._thread.is_alive()  # out of its query: the session may close now
