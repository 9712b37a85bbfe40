"""A subprocess whose stderr lines a thread collects, with waits on them under deadlines."""

from __future__ import annotations

import contextlib
import os
import re
import select
import signal
import subprocess
import threading
import time
from collections.abc import Iterator, Sequence
from pathlib import Path

_STARTED: list[subprocess.Popen[str]] = []
_IN_TEST_BODY = threading.Event()
"""Set while a test function runs (conftest's ``pytest_runtest_call``), not while fixtures set
up: a process a module or session fixture starts lives as long as its fixture."""


@contextlib.contextmanager
def inside_test_body() -> Iterator[None]:
    """Marks the processes started inside the block as the test's own (:func:`started`)."""
    _IN_TEST_BODY.set()
    try:
        yield
    finally:
        _IN_TEST_BODY.clear()


def in_test_body() -> bool:
    """Whether a test function runs now (not a fixture's set-up)."""
    return _IN_TEST_BODY.is_set()


def started(proc: subprocess.Popen[str], owned: bool | None = None) -> subprocess.Popen[str]:
    """Registers a process a test body started, for :func:`kill_leftovers`; returns it.
    ``owned``: whether its test owns it, when that was decided earlier (a fixture's router that
    a test restarts stays the fixture's); default: whether a test body starts it now."""
    if in_test_body() if owned is None else owned:
        _STARTED[:] = [p for p in _STARTED if p.poll() is None]
        _STARTED.append(proc)
    return proc


def kill_leftovers() -> list[str]:
    """SIGKILLs every registered process that still runs (a test that failed before it stopped
    what it started); returns their command lines."""
    killed = []
    for proc in _STARTED:
        if proc.poll() is None:
            proc.kill()
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(5.0)
            args = proc.args
            killed.append(" ".join(map(str, args)) if isinstance(args, list) else str(args))
    _STARTED.clear()
    return killed


def cpu_wait_s(pid: int) -> float:
    """Seconds the main thread of process ``pid`` has spent runnable but waiting for a CPU,
    given to other processes (the second field of ``/proc/PID/schedstat``, in ns). An exited
    process that is not reaped yet keeps it; 0.0 once it is gone."""
    try:
        fields = Path(f"/proc/{pid}/schedstat").read_text().split()
    except OSError:
        return 0.0
    return int(fields[1]) / 1e9


def signal_and_time(
    proc: subprocess.Popen[str], sig: int, limit_s: float
) -> tuple[int | None, float]:
    """Sends ``sig`` and waits up to ``limit_s`` for the exit: (exit code, None when it is
    still running; seconds from the send to the exit that the process's own doing took).

    Those seconds leave out the time its main thread, the one that handles the signal, was
    ready to run but waited for a CPU (its run-queue delay, read before it is reaped): what a
    loaded machine adds to any process. Time it spends blocked (a join, a lock, a TCP linger)
    still counts, and on an idle machine the figure is the wall time.
    """
    pidfd = os.pidfd_open(proc.pid)
    try:
        waited_before = cpu_wait_s(proc.pid)
        sent = time.monotonic()
        proc.send_signal(sig)
        exited, _, _ = select.select([pidfd], [], [], limit_s)
        took = time.monotonic() - sent
    finally:
        os.close(pidfd)
    if not exited:
        return None, took
    took -= max(0.0, cpu_wait_s(proc.pid) - waited_before)
    with contextlib.suppress(subprocess.TimeoutExpired):
        proc.wait(5.0)
    return proc.returncode, took


class LoggedProcess:
    """Starts ``cmd`` (stdin and stdout closed off) and collects its stderr line by line."""

    def __init__(
        self, cmd: Sequence[str], *, env: dict[str, str] | None = None, cwd: Path | None = None
    ) -> None:
        self.cmd = list(cmd)
        self.lines: list[str] = []
        self._eof = False
        self._cond = threading.Condition()
        self.proc = started(
            subprocess.Popen(
                self.cmd,
                stdin=subprocess.DEVNULL,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.PIPE,
                text=True,
                env=env,
                cwd=cwd,
            )
        )
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            with self._cond:
                self.lines.append(line.rstrip("\n"))
                self._cond.notify_all()
        with self._cond:
            self._eof = True
            self._cond.notify_all()

    def wait_for_match(
        self, pattern: str, timeout_s: float = 10.0, start: int = 0, *, own_time: bool = False
    ) -> re.Match[str]:
        """The first match of ``pattern`` in a stderr line from index ``start`` on.

        ``own_time``: ``timeout_s`` counts the process's own time only, without the time its
        main thread waited for a CPU (:func:`cpu_wait_s`): a start-up that imports for 1 s of
        CPU takes ten on a loaded machine, yet a process that hangs still runs out of time.
        """
        deadline = time.monotonic() + timeout_s
        waited_before = cpu_wait_s(self.proc.pid) if own_time else 0.0
        with self._cond:
            while True:
                for line in self.lines[start:]:
                    if match := re.search(pattern, line):
                        return match
                remaining = deadline - time.monotonic()
                if own_time:
                    remaining += cpu_wait_s(self.proc.pid) - waited_before
                # stderr closed: the process exited and every line it wrote has been read
                if remaining <= 0 or self._eof:
                    state = "exited" if self._eof else "still running"
                    log = "\n".join(self.lines[-40:])
                    raise AssertionError(
                        f"{' '.join(self.cmd[:4])}: no stderr line matching {pattern!r} "
                        f"({state}); stderr:\n{log}"
                    )
                self._cond.wait(min(remaining, 0.2))

    def wait_for_log(
        self, text: str, timeout_s: float = 10.0, start: int = 0, *, own_time: bool = False
    ) -> str:
        """The first stderr line from index ``start`` on that contains ``text`` (``own_time``:
        see :meth:`wait_for_match`)."""
        return self.wait_for_match(re.escape(text), timeout_s, start, own_time=own_time).string

    def log_mark(self) -> int:
        """Index of the next stderr line (for ``start=``)."""
        with self._cond:
            return len(self.lines)

    def log(self) -> str:
        """Every stderr line so far."""
        with self._cond:
            return "\n".join(self.lines)

    def wait_exit(self, timeout_s: float) -> int | None:
        """The exit code once the process has exited and its last line is read; None when it
        is still running after ``timeout_s``."""
        try:
            self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            return None
        with self._cond:
            self._cond.wait_for(lambda: self._eof, timeout=5)
        return self.proc.returncode

    def stop(self, sig: int = signal.SIGTERM, timeout_s: float = 10.0) -> int:
        """Sends ``sig`` (SIGKILL after ``timeout_s``), waits for the exit and the last line."""
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        with self._cond:
            self._cond.wait_for(lambda: self._eof, timeout=5)
        return self.proc.returncode
