"""`tracker-homing serve` as a real subprocess for tests, and the CLI as a subprocess."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from types import TracebackType
from typing import Any

from zenoh_support import free_port

READY_LINE = "serving "
CLI = [sys.executable, "-m", "tracker_homing.cli"]


class ServiceProcess:
    """A running `tracker-homing serve`; stderr is collected, the ready line awaited.

    ``args`` are extra serve options; by default the service is a peer listening on
    a free loopback port, with its calibration under ``folder``.
    """

    def __init__(
        self,
        folder: Path,
        args: Sequence[str] = (),
        *,
        port: int | None = None,
        listen: bool = True,
        env: dict[str, str] | None = None,
    ) -> None:
        self.folder = folder
        self.port = port or free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.args = list(args)
        self.listen = listen
        self.env = env
        self.lines: list[str] = []
        self._cond = threading.Condition()
        self.proc: subprocess.Popen[str] | None = None

    def command_line(self) -> list[str]:
        """The serve command run."""
        cmd = [*CLI, "serve", "--calibration-path", str(self.folder / "{id}.json")]
        if self.listen:
            cmd += ["--listen", self.endpoint]
        return cmd + self.args

    def start(self, timeout_s: float = 20.0) -> ServiceProcess:
        """Starts the process and waits for its ready line."""
        env = {**os.environ, **(self.env or {})}
        self.lines = []
        self.proc = subprocess.Popen(
            self.command_line(),
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
        )
        threading.Thread(target=self._read, args=(self.proc,), daemon=True).start()
        self.wait_for_log(READY_LINE, timeout_s)
        return self

    def _read(self, proc: subprocess.Popen[str]) -> None:
        assert proc.stderr is not None
        for line in proc.stderr:
            with self._cond:
                self.lines.append(line.rstrip("\n"))
                self._cond.notify_all()
        with self._cond:
            self._cond.notify_all()

    def wait_for_log(self, text: str, timeout_s: float = 10.0, start: int = 0) -> str:
        """The first stderr line from index ``start`` on that contains ``text``."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                for line in self.lines[start:]:
                    if text in line:
                        return line
                remaining = deadline - time.monotonic()
                exited = self.proc is not None and self.proc.poll() is not None
                if remaining <= 0 or exited:
                    log = "\n".join(self.lines[-40:])
                    state = "exited" if exited else "still running"
                    raise AssertionError(f"no log line with {text!r} ({state}); stderr:\n{log}")
                self._cond.wait(min(remaining, 0.2))

    def log_mark(self) -> int:
        """Index of the next stderr line (for ``wait_for_log(start=...)``)."""
        with self._cond:
            return len(self.lines)

    def stop(self, sig: int = signal.SIGTERM, timeout_s: float = 10.0) -> int:
        """Sends ``sig`` and waits for the exit code (SIGKILL after the timeout)."""
        assert self.proc is not None
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        return self.proc.returncode

    def kill(self) -> None:
        """SIGKILL, as a crash."""
        self.stop(signal.SIGKILL)

    def __enter__(self) -> ServiceProcess:
        return self.start() if self.proc is None else self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if self.proc is not None:
            self.stop()


def run_cli(
    *args: str, timeout_s: float = 60.0, env: dict[str, str] | None = None
) -> tuple[int, Any, str]:
    """Runs a `tracker-homing` client command: (exit code, stdout JSON or text, stderr)."""
    done = subprocess.run(
        [*CLI, *args],
        capture_output=True,
        text=True,
        timeout=timeout_s,
        env={**os.environ, **(env or {})},
        check=False,
    )
    try:
        out: Any = json.loads(done.stdout) if done.stdout.strip() else None
    except json.JSONDecodeError:
        out = done.stdout
    return done.returncode, out, done.stderr
