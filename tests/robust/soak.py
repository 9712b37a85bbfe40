"""`make soak`: the robustness suite's loops run for minutes instead of seconds, with figures.

Three phases, each against real service processes over real Zenoh on loopback:

1. fuzz: hypothesis batches of raw payloads and command queries (random seeds, not the
   tests' fixed ones) against one service, homed and zeroed; every pose checked;
2. kill: SIGKILL of the service during calibration saves, round after round;
3. router: the router SIGKILLed and restarted under a 1 kHz stream, the client-mode
   service resuming on its own (5 s deadline per cycle).

Usage: ``make soak SOAK_ARGS='--minutes 10 --seed N'`` (time split 40/40/20 %).
Exits 1 on the first failed check (the assertion is printed).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from hypothesis import HealthCheck, given, settings
from hypothesis.strategies import SearchStrategy

from support.fuzz import QUERY_BATCHES, RAW_BATCHES, FuzzRig, circling_pose
from support.robust import KillLoop, command, status
from support.routed import RouterFigures, routed_stream, router_cycle
from support.service import ServiceProcess, rss_bytes
from support.sessions import RouterProcess, get_json_when_ready, open_session


def _figures(values: list[float]) -> str:
    if not values:
        return "-"
    ordered = sorted(values)
    return (
        f"min {ordered[0]:.3f}, median {statistics.median(ordered):.3f}, "
        f"max {ordered[-1]:.3f} s (n={len(ordered)})"
    )


def soak_fuzz(folder: Path, seconds: float) -> None:
    """Raw and command batches from hypothesis until ``seconds`` have passed."""
    args = ["--avg-samples", "3", "--avg-timeout-s", "2", "--loss-timeout-s", "5"]
    args += ["--max-payload-bytes", "4096"]
    started = time.monotonic()
    with (
        ServiceProcess(folder, args) as service,
        open_session("client", connect=[service.endpoint]) as session,
    ):
        get_json_when_ready(session, "tracker/vive1/status")
        assert service.proc is not None
        rss_start = rss_bytes(service.proc.pid)
        rig = FuzzRig(service, session)
        try:
            rig.streamer.pose_fn = None
            rig.streamer.resume()
            for point, name in [((1.0, 2.0, 0.5), "teach"), ((1.5, 2.0, 0.5), "teach")]:
                first = rig.streamer.set_pose(point)
                rig.checker.wait_seq(first + 1, "vive1", 10.0)
                ok, reply = command(session, name)
                assert ok, reply
            first = rig.streamer.set_pose((1.1, 2.4, 0.6))
            rig.checker.wait_seq(first + 1, "vive1", 10.0)
            for name in ("teach", "zero"):
                ok, reply = command(session, name)
                assert ok, reply
            rig.streamer.pose_fn = circling_pose
            deadline = started + seconds
            runs = 0
            rss_first = rss_start
            while time.monotonic() < deadline:
                for strategy, action in (
                    (RAW_BATCHES, rig.raw_batch),
                    (QUERY_BATCHES, rig.query_batch),
                ):
                    _hypothesis_run(strategy, action)
                    runs += 1
                if runs == 2:  # buffers have grown to their working size by now
                    rss_first = rss_bytes(service.proc.pid)
            rig.check_alive()
            rss_end = rss_bytes(service.proc.pid)
            accepted = status(session)["samples"]["accepted"]
        finally:
            rig.close()
        code = service.stop()
    assert code == 0, f"the fuzzed service exited with {code}"
    f = rig.figures
    print(
        f"fuzz: {time.monotonic() - started:.0f} s, {runs} hypothesis runs: "
        f"{f.raw_payloads} raw payloads ({f.raw_accepted} accepted of them; {accepted} "
        f"samples accepted in all), {f.queries} command queries + {f.puts} puts: "
        f"{f.replies_ok} ok, errors {dict(sorted(f.replies_err.items()))}, {f.silent} "
        f"silent by design (verbatim @ keys); {rig.checker.count()} homed poses checked, "
        f"{rig.checker.bad_count} bad; service RSS {rss_start / 2**20:.1f} MiB at start, "
        f"{rss_first / 2**20:.1f} after the first two runs, {rss_end / 2**20:.1f} at the end; "
        f"exit code {code}",
        flush=True,
    )


def _hypothesis_run(strategy: SearchStrategy[Any], action: Callable[[Any], None]) -> None:
    @settings(
        max_examples=200,
        deadline=None,
        database=None,
        suppress_health_check=list(HealthCheck),
    )
    @given(strategy)
    def run(batch: Any) -> None:
        action(batch)

    run()


def soak_kill(folder: Path, seconds: float, seed: int) -> None:
    """Kill rounds until ``seconds`` have passed."""
    started = time.monotonic()
    with RouterProcess() as router, open_session("client", connect=[router.endpoint]) as s:
        loop = KillLoop(s, router.endpoint, folder, seed=seed)
        try:
            while time.monotonic() < started + seconds:
                loop.round()
            loop.final_check()
        finally:
            loop.close()
    f = loop.figures
    elapsed = time.monotonic() - started
    print(
        f"kill: {f.kills} SIGKILLs in {elapsed:.0f} s ({elapsed / max(f.kills, 1):.2f} s each), "
        f"{f.saves_logged} saves logged; {f.mid_save} kills left a temp file (inside a save), "
        f"{f.unreported_new} a file newer than the last reported save; every file loaded, "
        f"old or new; restart to status reply {_figures(f.start_s)}",
        flush=True,
    )


def soak_router(folder: Path, seconds: float) -> None:
    """Router kill/restart cycles under a 1 kHz stream until ``seconds`` have passed."""
    started = time.monotonic()
    figures = RouterFigures()
    with RouterProcess() as router, routed_stream(folder, router) as run:
        while time.monotonic() < started + seconds:
            last = router_cycle(
                router, run.service, run.session, run.streamer, run.checker, figures
            )
    print(
        f"router: {figures.cycles} kill/restart cycles in {time.monotonic() - started:.0f} s; "
        f"router down {_figures(figures.down_s)}; service publishing again after the "
        f"router's return {_figures(figures.resume_s)} (after the kill "
        f"{_figures(figures.outage_s)}); reported gap "
        f"{_figures(figures.gaps_s)}; lost_count {last['lost_count'] if figures.cycles else 0}",
        flush=True,
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=10.0, help="total time (10)")
    parser.add_argument("--seed", type=int, default=int(time.time()), help="kill-moment seed")
    args = parser.parse_args(argv)
    total = args.minutes * 60.0
    print(f"soak: {args.minutes:g} min, seed {args.seed}", flush=True)
    with tempfile.TemporaryDirectory(prefix="th-soak-") as tmp:
        root = Path(tmp)
        try:
            soak_fuzz(root / "fuzz", 0.4 * total)
            soak_kill(root / "kill", 0.4 * total, args.seed)
            soak_router(root / "router", 0.2 * total)
        except AssertionError as exc:
            print(f"soak FAILED: {exc}", file=sys.stderr, flush=True)
            return 1
    print("soak passed", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
