"""A cell behind a real zenohd: the service in client mode and the simulator, both processes.

The test's own client session moves the simulated tracker (``sim/goto``), reads its hidden
frame (``sim/truth``) and collects ``homed`` and ``status``: what a test needs to check what an
outside program (curl, zenoh-cli, a Rust client, a ROS 2 node) did through the router.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import zenoh
from numpy.typing import NDArray

from .processes import LoggedProcess
from .service import CLI, ServiceProcess, loads
from .sessions import Collector, get_json, get_json_when_ready, zenoh_config
from .zenohd import PROXY_VARIABLES, Zenohd

FloatArray = NDArray[np.float64]
WAIT_S = 15.0
"""Upper bound of the waits here (they take milliseconds on an idle machine)."""
CARGO_BIN = Path.home() / ".cargo" / "bin"
"""Where rustup installs cargo (a non-login shell may not have it on PATH)."""


def find_cargo() -> str | None:
    """``cargo`` on PATH or in :data:`CARGO_BIN`."""
    return shutil.which("cargo") or shutil.which("cargo", path=str(CARGO_BIN))


class RoutedCell:
    """``tracker-homing serve --mode client`` and ``tracker-homing sim --mode client`` on
    ``router``, one tracker (``vive1``), calibration files in ``folder``.

    ``service_args`` and ``sim_args`` are extra options. The service publishes ``homed`` with
    the production default, congestion control DROP, since outside readers may be slow.
    """

    def __init__(
        self,
        router: Zenohd,
        folder: Path,
        *,
        tracker: str = "vive1",
        service_args: Sequence[str] = (),
        sim_args: Sequence[str] = (),
    ) -> None:
        self.router = router
        self.tracker = tracker
        self.key = f"tracker/{tracker}"
        connect = ["--mode", "client", "--connect", router.endpoint]
        self.service = ServiceProcess(
            folder,
            ["--tracker", tracker, *connect, "--homed-congestion", "drop", *service_args],
            listen=False,
        )
        self.sim_command = [*CLI, "sim", "--tracker", tracker, *connect, *sim_args]
        self.sim: LoggedProcess | None = None
        self._session: zenoh.Session | None = None
        self._homed: Collector | None = None
        self._status: Collector | None = None
        self.r_bc: FloatArray = np.eye(3)
        self.p_bc: FloatArray = np.zeros(3)
        self.q_bc: FloatArray = np.array([1.0, 0.0, 0.0, 0.0])

    @property
    def session(self) -> zenoh.Session:
        """The test's client session on the router."""
        assert self._session is not None, "RoutedCell not started"
        return self._session

    @property
    def homed(self) -> Collector:
        """Every ``homed`` pose since the start."""
        assert self._homed is not None, "RoutedCell not started"
        return self._homed

    @property
    def status(self) -> Collector:
        """Every published ``status`` since the start."""
        assert self._status is not None, "RoutedCell not started"
        return self._status

    def env(self) -> dict[str, str]:
        """The environment of an outside program: ours without HTTP proxies (the router is on
        the loopback), with ``ZENOH`` and ``REST`` set to the router's endpoint and REST URL."""
        env = {k: v for k, v in os.environ.items() if k not in PROXY_VARIABLES}
        return {**env, "ZENOH": self.router.endpoint, "REST": self.router.rest_url}

    def start(self) -> RoutedCell:
        """Starts the service and the simulator; returns once a homed pose has arrived."""
        self.service.start()
        self._session = zenoh.open(zenoh_config("client", connect=[self.router.endpoint]))
        self._homed = Collector(self.session, f"{self.key}/homed")
        self._status = Collector(self.session, f"{self.key}/status")
        self.sim = LoggedProcess(self.sim_command)
        self.sim.wait_for_log("publishing", WAIT_S)
        self.homed.wait_for(1, WAIT_S)
        [(ok, truth)] = get_json_when_ready(self.session, f"{self.key}/sim/truth")
        assert ok, truth
        self.r_bc = np.array(truth["r_bc"], dtype=float)
        self.p_bc = np.array([truth["p_bc"][k] for k in "xyz"], dtype=float)
        self.q_bc = np.array([truth["q_bc"][k] for k in "wxyz"], dtype=float)
        return self

    def close(self) -> None:
        """Stops the simulator and the service, closes the session."""
        for collector in (self._homed, self._status):
            if collector is not None:
                collector.close()
        if self._session is not None:
            self._session.close()
            self._session = None
        if self.sim is not None:
            self.sim.stop()
        if self.service.proc is not None:
            self.service.stop()

    def __enter__(self) -> RoutedCell:
        try:
            return self.start()
        except BaseException:
            self.close()
            raise

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- the tracker and its truth -----------------------------------------------------

    def expected_b(self, position_c: Sequence[float]) -> FloatArray:
        """Where the simulator puts a tracker at ``position_c`` (F_c) in F_b, noise-free [m]:
        ``p_b = p_bc + R_bc p_c``."""
        p_b: FloatArray = self.p_bc + self.r_bc @ np.asarray(position_c, dtype=float)
        return p_b

    def goto(self, position_c: Sequence[float]) -> None:
        """Moves the tracker to ``position_c`` in F_c [m], orientation aligned with F_c, through
        a Zenoh get on ``sim/goto``; returns once the service has published the pose of a
        sample taken there, so that every later teach window sees only the new pose."""
        x, y, z = (float(c) for c in position_c)
        payload = {"position": {"x": x, "y": y, "z": z}}
        [(ok, reply)] = get_json(self.session, f"{self.key}/sim/goto", payload, timeout_s=WAIT_S)
        assert ok and reply["ok"], reply
        first_seq = reply["seq"]
        self.wait_homed(lambda d: d["seq"] >= first_seq, what=f"a pose from seq {first_seq}")

    # --- what the service published ----------------------------------------------------

    def wait_homed(
        self, predicate: Callable[[dict[str, Any]], bool], *, start: int = 0, what: str = "a pose"
    ) -> dict[str, Any]:
        """The first homed pose (numbered from ``start``) that ``predicate`` accepts."""
        item = self.homed.wait_for_match(
            lambda r: predicate(loads(r.payload)), WAIT_S, start=start, what=what
        )
        doc: dict[str, Any] = loads(item.payload)
        return doc

    def wait_status(
        self, predicate: Callable[[dict[str, Any]], bool], *, start: int, what: str
    ) -> dict[str, Any]:
        """The first published status (numbered from ``start``) that ``predicate`` accepts."""
        item = self.status.wait_for_match(
            lambda r: predicate(loads(r.payload)), WAIT_S, start=start, what=what
        )
        doc: dict[str, Any] = loads(item.payload)
        return doc

    def command(self, name: str) -> dict[str, Any]:
        """Runs ``cmd/<name>`` through the test's session; asserts one ok reply."""
        [(ok, reply)] = get_json(self.session, f"{self.key}/cmd/{name}", timeout_s=WAIT_S)
        assert ok, reply
        assert isinstance(reply, dict)
        return reply

    def status_now(self) -> dict[str, Any]:
        """The status, by a query."""
        [(ok, doc)] = get_json(self.session, f"{self.key}/status", timeout_s=WAIT_S)
        assert ok, doc
        assert isinstance(doc, dict)
        return doc


def json_lines(text: str) -> list[Any]:
    """Each non-empty line of ``text`` parsed as JSON."""
    return [json.loads(line) for line in text.splitlines() if line.strip()]
