"""`tracker-homing sim`: the simulated tracker as a process, driven over Zenoh.

Publishes at the chosen rate until SIGINT/SIGTERM and serves
``{prefix}/{id}/sim/goto`` (a pose in F_c to move to) and ``{prefix}/{id}/sim/truth``
(the hidden ``r_bc``/``p_bc``). With ``--mavlink-out`` the samples go out as MAVLink
``VISION_POSITION_ESTIMATE`` instead of Zenoh raw (unless ``--zenoh-raw``).
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import threading
from collections.abc import Callable, Sequence
from types import FrameType
from typing import Any

import orjson
import zenoh

from ..core.mavlink_codec import CONVENTIONS, DEFAULT_COMPID, DEFAULT_SYSID
from ..io.settings import DEFAULT_ENDPOINT
from .simulator import MavlinkSink, SampleSink, SimulatedTracker, parse_pose_json

log = logging.getLogger("tracker_homing.sim")


def add_sim_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the ``tracker-homing sim`` options to ``parser`` (also used by ``python -m``)."""
    parser.add_argument("--tracker", default="vive1", help="tracker id (default vive1)")
    parser.add_argument("--prefix", default="tracker", help="key prefix (default tracker)")
    parser.add_argument(
        "--mode", choices=("peer", "client"), default="peer", help="Zenoh mode (default peer)"
    )
    parser.add_argument(
        "--connect",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help=f"Zenoh endpoint to connect to (repeatable; default {DEFAULT_ENDPOINT} "
        "unless --listen is given)",
    )
    parser.add_argument(
        "--listen", action="append", default=None, metavar="ENDPOINT", help="endpoint to listen on"
    )
    parser.add_argument(
        "--zenoh-config", default=None, metavar="FILE", help="Zenoh JSON5 config (options win)"
    )
    parser.add_argument("--rate", type=float, default=250.0, help="samples per second [Hz]")
    parser.add_argument("--noise-mm", type=float, default=0.3, help="position sigma per axis [mm]")
    parser.add_argument(
        "--noise-deg", type=float, default=0.05, help="orientation sigma per axis [deg]"
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the hidden frame and noise")
    parser.add_argument(
        "--rotmat", action="store_true", help="send 'rotmat' instead of 'orientation'"
    )
    parser.add_argument(
        "--position",
        type=float,
        nargs=3,
        default=(0.0, 0.0, 0.0),
        metavar=("X", "Y", "Z"),
        help="initial position in F_c [m] (default 0 0 0)",
    )
    mavlink = parser.add_argument_group("MAVLink output (instead of Zenoh raw)")
    mavlink.add_argument(
        "--mavlink-out",
        default=None,
        metavar="udpout:HOST:PORT",
        help="send the samples as MAVLink VISION_POSITION_ESTIMATE to HOST:PORT",
    )
    mavlink.add_argument(
        "--convention",
        choices=CONVENTIONS,
        default="rexygen",
        help="rexygen: mm + rotation matrix in covariance[0..8]; standard: m + roll/pitch/yaw "
        "(default rexygen)",
    )
    mavlink.add_argument(
        "--mavlink-version", type=int, choices=(1, 2), default=2, help="framing (default 2)"
    )
    mavlink.add_argument(
        "--mavlink-sysid", type=int, default=DEFAULT_SYSID, help=f"default {DEFAULT_SYSID}"
    )
    mavlink.add_argument(
        "--mavlink-compid", type=int, default=DEFAULT_COMPID, help=f"default {DEFAULT_COMPID}"
    )
    mavlink.add_argument(
        "--zenoh-raw",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="also publish raw samples on Zenoh (default: on, off with --mavlink-out)",
    )
    return parser


def publishes_zenoh_raw(namespace: argparse.Namespace) -> bool:
    """Whether ``tracker-homing sim`` publishes on ``{prefix}/{id}/raw``: ``--zenoh-raw``,
    else only when there is no ``--mavlink-out``."""
    explicit: bool | None = getattr(namespace, "zenoh_raw", None)
    if explicit is not None:
        return explicit
    return getattr(namespace, "mavlink_out", None) is None


def sim_zenoh_config(namespace: argparse.Namespace) -> zenoh.Config:
    """The Zenoh config of ``tracker-homing sim``: the file (if any), then the options."""
    cfg: zenoh.Config = zenoh.Config()
    if namespace.zenoh_config:
        cfg = zenoh.Config.from_file(namespace.zenoh_config)
    listen: list[str] = list(namespace.listen or [])
    connect: list[str] = list(namespace.connect or [])
    if not connect and not listen and not namespace.zenoh_config:
        connect = [DEFAULT_ENDPOINT]
    cfg.insert_json5("mode", json.dumps(namespace.mode))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    if listen or not namespace.zenoh_config:
        cfg.insert_json5("listen/endpoints", json.dumps(listen))
    if connect or not namespace.zenoh_config:
        cfg.insert_json5("connect/endpoints", json.dumps(connect))
    if namespace.mode == "client":
        cfg.insert_json5("connect/timeout_ms", "-1")  # wait for the router instead of failing
    return cfg


def build_extra_sinks(namespace: argparse.Namespace) -> list[SampleSink]:
    """Sinks besides Zenoh raw, from the CLI options: a :class:`MavlinkSink` for ``--mavlink-out``.

    ValueError for a bad endpoint, convention or id.
    """
    endpoint: str | None = getattr(namespace, "mavlink_out", None)
    if endpoint is None:
        return []
    return [
        MavlinkSink(
            endpoint,
            namespace.convention,
            namespace.mavlink_version,
            sysid=namespace.mavlink_sysid,
            compid=namespace.mavlink_compid,
        )
    ]


def _reply_json(query: zenoh.Query, doc: dict[str, Any]) -> None:
    query.reply(query.key_expr, orjson.dumps(doc), encoding=zenoh.Encoding.APPLICATION_JSON)


def _reply_error(query: zenoh.Query, code: str, message: str) -> None:
    doc = {"ok": False, "error": code, "message": message}
    query.reply_err(orjson.dumps(doc), encoding=zenoh.Encoding.APPLICATION_JSON)


def _guarded(handler: Callable[[zenoh.Query], None]) -> Callable[[zenoh.Query], None]:
    """A queryable callback that always replies: any exception becomes a reply_err."""

    def callback(query: zenoh.Query) -> None:
        try:
            handler(query)
        except ValueError as exc:
            _reply_error(query, "bad_request", str(exc))
        except Exception as exc:
            log.exception("sim: query %s failed", query.key_expr)
            try:
                _reply_error(query, "internal", f"{type(exc).__name__}: {exc}")
            except Exception:
                log.exception("sim: reply_err failed")

    return callback


def declare_sim_queryables(
    session: zenoh.Session, sim: SimulatedTracker
) -> list[zenoh.Queryable[None]]:
    """Declare ``{prefix}/{id}/sim/goto`` and ``{prefix}/{id}/sim/truth`` for ``sim``."""
    base = f"{sim.prefix}/{sim.tracker_id}/sim"

    def goto(query: zenoh.Query) -> None:
        payload = query.payload
        if payload is None:
            raise ValueError("sim/goto needs a pose payload")
        position, q = parse_pose_json(payload.to_bytes())
        sim.move_to(position, q)
        w, x, y, z = q
        _reply_json(
            query,
            {
                "ok": True,
                "tracker": sim.tracker_id,
                "position": {"x": position[0], "y": position[1], "z": position[2]},
                "orientation": {"x": x, "y": y, "z": z, "w": w},
                "seq": sim.samples_sent,
            },
        )

    def truth(query: zenoh.Query) -> None:
        _reply_json(query, {"ok": True, "tracker": sim.tracker_id, **sim.truth.to_json()})

    return [
        session.declare_queryable(f"{base}/goto", _guarded(goto)),
        session.declare_queryable(f"{base}/truth", _guarded(truth)),
    ]


def run_sim(namespace: argparse.Namespace, stop_event: threading.Event | None = None) -> int:
    """Run ``tracker-homing sim`` until SIGINT/SIGTERM (or ``stop_event``). Returns the exit code.

    Signal handlers are installed only when called from the main thread.
    """
    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.INFO, stream=sys.stderr, format="%(message)s")
    stop = stop_event if stop_event is not None else threading.Event()
    if threading.current_thread() is threading.main_thread():

        def on_signal(_signum: int, _frame: FrameType | None) -> None:
            stop.set()

        signal.signal(signal.SIGINT, on_signal)
        signal.signal(signal.SIGTERM, on_signal)
    try:
        cfg = sim_zenoh_config(namespace)
        extra = build_extra_sinks(namespace)
    except (ValueError, OSError, zenoh.ZError) as exc:
        print(f"sim: {exc}", file=sys.stderr)
        return 2
    try:
        session = zenoh.open(cfg)
    except zenoh.ZError as exc:
        print(f"sim: cannot open the Zenoh session: {exc}", file=sys.stderr)
        for sink in extra:
            sink.close()
        return 1
    with session:
        zenoh_raw = publishes_zenoh_raw(namespace)
        sim = SimulatedTracker(
            session if zenoh_raw else None,
            namespace.tracker,
            prefix=namespace.prefix,
            rate_hz=namespace.rate,
            noise_mm=namespace.noise_mm,
            noise_deg=namespace.noise_deg,
            seed=namespace.seed,
            rotmat=namespace.rotmat,
            extra_sinks=extra,
        )
        sim.move_to(namespace.position)
        queryables = declare_sim_queryables(session, sim)
        with sim:
            targets = ([sim.key] if zenoh_raw else []) + [
                f"MAVLink {sink.endpoint} ({sink.convention}, v{sink.mavlink_version})"
                for sink in extra
                if isinstance(sink, MavlinkSink)
            ]
            log.info(
                "sim: tracker %s publishing %s at %g Hz (noise %g mm, %g deg, seed %d); "
                "control on %s/%s/sim/{goto,truth}",
                sim.tracker_id,
                " and ".join(targets) or "nowhere",
                sim.rate_hz,
                sim.noise_mm,
                sim.noise_deg,
                namespace.seed,
                sim.prefix,
                sim.tracker_id,
            )
            stop.wait()  # a signal handler (main thread) or the caller sets it
        for queryable in queryables:
            queryable.undeclare()
        log.info("sim: stopped after %d samples", sim.samples_sent)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m tracker_homing.sim_cli``: the same as ``tracker-homing sim``."""
    parser = add_sim_arguments(
        argparse.ArgumentParser(prog="tracker-homing sim", description="A simulated tracker.")
    )
    return run_sim(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
