"""A real ``zenohd`` 1.10.2 router, REST plugin loaded, as a subprocess (the interop tests).

``tests/interop/zenohd.sh`` prints the folder holding ``zenohd`` and ``libzenoh_plugin_rest.so``
(it builds them into the cache when missing) and ``make test-interop`` hands it to pytest as
``ZENOHD_DIR``. :func:`find_zenohd_dir` looks there, then in the cache.
"""

from __future__ import annotations

import collections
import contextlib
import json
import os
import shutil
import signal
import subprocess
import threading
import time
import urllib.request
from collections.abc import Sequence
from pathlib import Path

from .sessions import free_port, tcp_endpoint

ZENOHD_VERSION = "1.10.2"
REPO = Path(__file__).resolve().parents[2]
ROUTER_CONFIG = REPO / "deploy" / "zenoh" / "router.json5"
"""The router of ``deploy/compose.yaml``: scouting off, REST plugin, payload limits."""
ZENOHD_SCRIPT = REPO / "tests" / "interop" / "zenohd.sh"
DIRECT = urllib.request.build_opener(urllib.request.ProxyHandler({}))
"""HTTP without the environment's proxies: the router is on this machine's loopback."""
PROXY_VARIABLES = (
    "http_proxy",
    "https_proxy",
    "all_proxy",
    "HTTP_PROXY",
    "HTTPS_PROXY",
    "ALL_PROXY",
)


def cache_dir() -> Path:
    """``${TRACKER_HOMING_CACHE:-$HOME/.cache/tracker-homing}``."""
    return Path(os.environ.get("TRACKER_HOMING_CACHE") or Path.home() / ".cache/tracker-homing")


def holds_zenohd(folder: Path) -> bool:
    """True when ``folder`` has an executable ``zenohd`` and ``libzenoh_plugin_rest.so``."""
    binary = folder / "zenohd"
    return (
        binary.is_file()
        and os.access(binary, os.X_OK)
        and (folder / "libzenoh_plugin_rest.so").is_file()
    )


def find_zenohd_dir() -> Path | None:
    """``$ZENOHD_DIR`` when it holds both files, else the cache's ``zenohd`` folder, else None."""
    for candidate in (os.environ.get("ZENOHD_DIR"), cache_dir() / "zenohd"):
        if candidate and holds_zenohd(Path(candidate)):
            return Path(candidate)
    return None


class Zenohd:
    """``zenohd`` from ``folder`` on free loopback ports: Zenoh TCP at :attr:`endpoint`, the
    REST plugin at :attr:`rest_url`.

    It runs ``config`` (default the compose stack's router) with only the listeners moved:
    ``-l`` replaces the config's endpoints, ``--rest-http-port`` the plugin's port, and
    multicast scouting is off whatever the config says. ``extra_args`` go last (``--cfg
    PATH:VALUE`` ...). Its log (zenohd writes it to stdout) is kept in :attr:`output`. The
    router gets SIGTERM if the test process dies (``setpriv --pdeathsig``, when installed).
    """

    def __init__(
        self,
        folder: Path,
        *,
        config: Path | None = ROUTER_CONFIG,
        extra_args: Sequence[str] = (),
        ready_timeout_s: float = 20.0,
        stop_timeout_s: float = 5.0,
    ) -> None:
        self.folder = folder
        self.config = config
        self.extra_args = list(extra_args)
        self.ready_timeout_s = ready_timeout_s
        self.stop_timeout_s = stop_timeout_s
        self.port = free_port()
        self.rest_port = free_port()
        self.endpoint = tcp_endpoint(self.port)
        self.rest_url = f"http://127.0.0.1:{self.rest_port}"
        self.output: collections.deque[str] = collections.deque(maxlen=2000)
        self._proc: subprocess.Popen[str] | None = None
        self._reader: threading.Thread | None = None

    def command(self) -> list[str]:
        """The command line run."""
        guard = ["setpriv", "--pdeathsig", "TERM"] if shutil.which("setpriv") else []
        cmd = [*guard, str(self.folder / "zenohd")]
        if self.config is not None:
            cmd += ["--config", str(self.config)]
        cmd += ["--listen", self.endpoint, "--rest-http-port", f"127.0.0.1:{self.rest_port}"]
        cmd += ["--plugin-search-dir", str(self.folder)]
        cmd += ["--cfg", "scouting/multicast/enabled:false"]
        return cmd + self.extra_args

    def start(self) -> Zenohd:
        """Starts zenohd; returns once its REST plugin answers an admin query that shows our
        listener (the router serves Zenoh sessions by then)."""
        if self._proc is not None:
            raise RuntimeError("zenohd already started")
        self._proc = proc = subprocess.Popen(
            self.command(),
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            errors="replace",
        )
        self._reader = threading.Thread(target=self._drain, args=(proc,), daemon=True)
        self._reader.start()
        deadline = time.monotonic() + self.ready_timeout_s
        while not self._answers():
            if proc.poll() is not None or time.monotonic() >= deadline:
                state = f"exited with {proc.returncode}" if proc.poll() is not None else "not ready"
                self.stop()
                raise RuntimeError(
                    f"zenohd {state} after {self.ready_timeout_s:g} s at most; "
                    f"{' '.join(self.command())}\n" + self.log()
                )
            time.sleep(0.05)
        return self

    def _answers(self) -> bool:
        """One admin-space query through REST: does the router list :attr:`endpoint`?"""
        try:
            with DIRECT.open(f"{self.rest_url}/@/*/router", timeout=1.0) as answer:
                replies = json.load(answer)
        except (OSError, ValueError):  # refused, reset, timed out, not JSON yet
            return False
        return any(self.endpoint in r.get("value", {}).get("locators", []) for r in replies)

    def _drain(self, proc: subprocess.Popen[str]) -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            self.output.append(line.rstrip("\n"))

    def log(self) -> str:
        """The last lines zenohd wrote."""
        return "\n".join(self.output)

    def is_running(self) -> bool:
        """True while the process lives."""
        return self._proc is not None and self._proc.poll() is None

    def stop(self) -> int | None:
        """SIGTERM, SIGKILL after ``stop_timeout_s``; the exit code (None if never started)."""
        proc, self._proc = self._proc, None
        if proc is None:
            return None
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(self.stop_timeout_s)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(self.stop_timeout_s)
        if self._reader is not None:
            self._reader.join(self.stop_timeout_s)
        if proc.stdout is not None:
            with contextlib.suppress(OSError):
                proc.stdout.close()
        return proc.returncode

    def __enter__(self) -> Zenohd:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
