"""`tracker-homing` commands as real processes for the CLI tests: both output streams
collected line by line, waits on them under deadlines, and signals timed from the send."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
import time
from typing import IO

from .processes import signal_and_time, started

CLI = [sys.executable, "-m", "tracker_homing.cli"]
STOP_WITHIN_S = 1.0
"""Every long-running command stops within this long of SIGINT/SIGTERM (the contract), counted
without the time it waited for a CPU (:meth:`CliProcess.signal_and_time`)."""


class CliProcess:
    """``tracker-homing ARGS`` running; ``stdout``/``stderr`` lines are collected by threads.

    ``stdout`` may be a file descriptor (a pty's slave end, say) instead of a pipe.
    """

    def __init__(
        self,
        *args: str,
        env: dict[str, str] | None = None,
        stdout: int | None = None,
    ) -> None:
        self.args = list(args)
        self._cond = threading.Condition()
        self.out: list[str] = []
        self.err: list[str] = []
        self._open_streams = 0
        self.proc = started(
            subprocess.Popen(
                [*CLI, *args],
                stdin=subprocess.DEVNULL,
                stdout=subprocess.PIPE if stdout is None else stdout,
                stderr=subprocess.PIPE,
                text=True,
                env={**os.environ, **(env or {})},
            )
        )
        for stream, lines in ((self.proc.stdout, self.out), (self.proc.stderr, self.err)):
            if stream is not None:
                self._open_streams += 1
                threading.Thread(target=self._read, args=(stream, lines), daemon=True).start()

    def _read(self, stream: IO[str], lines: list[str]) -> None:
        for line in stream:
            with self._cond:
                lines.append(line.rstrip("\n"))
                self._cond.notify_all()
        with self._cond:
            self._open_streams -= 1
            self._cond.notify_all()

    def _wait_line(self, lines: list[str], pattern: str, timeout_s: float, name: str) -> str:
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                for line in lines:
                    if re.search(pattern, line):
                        return line
                remaining = deadline - time.monotonic()
                if remaining <= 0 or self._open_streams == 0:
                    raise AssertionError(
                        f"tracker-homing {' '.join(self.args[:3])}: no {name} line matching "
                        f"{pattern!r} (exit {self.proc.poll()}); stdout:\n"
                        + "\n".join(self.out[-20:])
                        + "\nstderr:\n"
                        + "\n".join(self.err[-20:])
                    )
                self._cond.wait(min(remaining, 0.2))

    def wait_stderr(self, pattern: str, timeout_s: float = 20.0) -> str:
        """The first stderr line matching the regular expression ``pattern``."""
        return self._wait_line(self.err, pattern, timeout_s, "stderr")

    def wait_stdout(self, pattern: str, timeout_s: float = 20.0) -> str:
        """The first stdout line matching the regular expression ``pattern``."""
        return self._wait_line(self.out, pattern, timeout_s, "stdout")

    def signal_and_time(self, sig: int = signal.SIGINT, limit_s: float = 10.0) -> tuple[int, float]:
        """Send ``sig``: (exit code, seconds from the send to the exit less the time the
        command waited for a CPU, see :func:`support.processes.signal_and_time`); SIGKILL
        after ``limit_s``."""
        assert self.proc.poll() is None, f"already exited with {self.proc.returncode}"
        code, took = signal_and_time(self.proc, sig, limit_s)
        if code is None:
            self.proc.kill()
            self.proc.wait(5.0)
            raise AssertionError(f"still running {limit_s:g} s after {sig!r}")
        return code, took

    def stderr_tail(self, lines: int = 30) -> str:
        """The last ``lines`` of stderr of the exited process, once every line is read."""
        with self._cond:
            self._cond.wait_for(lambda: self._open_streams == 0, 5.0)
            return "\n".join(self.err[-lines:])

    def finish(self, timeout_s: float = 60.0) -> tuple[int, str, str]:
        """Wait for the exit: (code, stdout, stderr), every line read."""
        try:
            code = self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(5.0)
            raise AssertionError(f"still running after {timeout_s:g} s") from None
        with self._cond:
            self._cond.wait_for(lambda: self._open_streams == 0, 5.0)
            return code, "\n".join(self.out), "\n".join(self.err)

    def kill(self) -> None:
        """SIGKILL if still running (cleanup)."""
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(5.0)


def assert_clean_error(stderr: str) -> None:
    """One line on stderr, no traceback, no Rust source path, no pydantic internals."""
    lines = [line for line in stderr.splitlines() if line.strip()]
    assert len(lines) == 1, stderr
    for marker in ("Traceback", ".rs:", "cargo", "_FromFile", "_Sources", "errors.pydantic.dev"):
        assert marker not in stderr, stderr
    assert "Input should be" not in stderr, stderr


def run(*args: str, timeout_s: float = 60.0) -> tuple[int, str, str, float]:
    """Run a command to its end: (code, stdout, stderr, seconds it took)."""
    started = time.monotonic()
    done = subprocess.run(
        [*CLI, *args], capture_output=True, text=True, timeout=timeout_s, check=False
    )
    return done.returncode, done.stdout, done.stderr, time.monotonic() - started


def stopped_within(cli: CliProcess, sig: int, code: int) -> None:
    """``sig`` makes ``cli`` exit with ``code`` within :data:`STOP_WITHIN_S` (a failure shows
    the end of its stderr)."""
    got, seconds = cli.signal_and_time(sig)
    print(f"exited {got} {seconds * 1000:.0f} ms after the signal")
    if got != code or seconds >= STOP_WITHIN_S:
        tail = cli.stderr_tail()
        raise AssertionError(
            f"exit {got} after {seconds:.3f} s, expected {code} within {STOP_WITHIN_S} s; "
            f"stderr:\n{tail}"
        )
