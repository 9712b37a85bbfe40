"""The one-shot client commands: teach, zero, verify, cancel, reset, load, fit, history,
status, calibration, export, pivot, tool, and ``sim goto`` / ``sim base`` / ``sim pivot``.

Each reads the reply with the contract's models (a reply that does not match them, e.g. a
renamed field, is one line on stderr and exit 3), prints its JSON on stdout as it came
(``status`` on a terminal: a summary, and ``export``: the exported text, unless ``--json``)
and exits with
:class:`~tracker_homing.contract.exit_codes.ExitCode`: 0 ok, 1 an error reply, 2 a usage
error, 3 no reply / unreachable / more than one service answered.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from collections.abc import Callable
from contextlib import nullcontext
from typing import Any

from ..contract.exit_codes import CommandFailed, ExitCode
from ..contract.keys import check_prefix, check_tracker_id
from ..contract.payloads import ExportReply, Status, VerifyReply
from ..io.client import AmbiguousReply, Reply, TrackerClient, client_config, open_session
from ..io.zenoh_config import DEFAULT_ENDPOINT
from .progress import AveragingProgress
from .status_text import format_status

AVERAGING = frozenset({"teach", "zero", "verify"})
"""The commands that show a live line on a terminal while their window fills."""

Handler = Callable[[TrackerClient, argparse.Namespace, float], Reply[Any]]


def print_json(doc: Any) -> None:
    """``doc`` as indented JSON on stdout."""
    sys.stdout.write(json.dumps(doc, indent=2) + "\n")
    sys.stdout.flush()


def say(message: str) -> None:
    """One line on stderr."""
    print(f"tracker-homing: {message}", file=sys.stderr, flush=True)


def _verify(
    client: TrackerClient, args: argparse.Namespace, timeout_s: float
) -> Reply[VerifyReply]:
    return client.verify(
        point=args.point, expected=args.expected, samples=args.samples, timeout_s=timeout_s
    )


HANDLERS: dict[str, Handler] = {
    "teach": lambda c, a, t: c.teach(samples=a.samples, at=a.at, timeout_s=t),
    "zero": lambda c, a, t: c.zero(samples=a.samples, timeout_s=t),
    "verify": _verify,
    "cancel": lambda c, a, t: c.cancel(timeout_s=t),
    "reset": lambda c, a, t: c.command("reset", timeout_s=t),
    "load": lambda c, a, t: c.load(a.revision, timeout_s=t),
    "fit": lambda c, a, t: c.fit(a.drop, timeout_s=t),
    "history": lambda c, a, t: c.history(timeout_s=t),
    "status": lambda c, a, t: c.status(timeout_s=t),
    "calibration": lambda c, a, t: c.calibration(timeout_s=t),
    "export": lambda c, a, t: c.export(a.format, a.inverse, timeout_s=t),
    "pivot": lambda c, a, t: c.pivot(samples=a.samples, timeout_s=t),
    "tool": lambda c, a, t: c.clear_tool(timeout_s=t) if a.clear else c.tool(timeout_s=t),
    "goto": lambda c, a, t: c.sim_goto((a.x, a.y, a.z), a.rpy_deg, timeout_s=t),
    "base": lambda c, a, t: c.sim_base(a.translate_mm, a.rotate_deg, timeout_s=t),
    "sim pivot": lambda c, a, t: c.sim_pivot(a.tilt_deg, a.period_s, timeout_s=t),
}
"""The request of each command (``goto`` and ``base`` are ``sim goto`` and ``sim base``)."""


def where(args: argparse.Namespace) -> str:
    """The endpoints a client command connects to, for messages."""
    if args.connect:
        endpoints = ", ".join(args.connect)
        return (
            endpoints
            if args.connect_source == "--connect"
            else f"{endpoints} ({args.connect_source})"
        )
    if args.zenoh_config is not None:
        return f"the endpoints of {args.zenoh_config}"
    return DEFAULT_ENDPOINT


def check_target(args: argparse.Namespace) -> None:
    """``--tracker`` and ``--prefix`` are valid (else exit 2)."""
    try:
        check_tracker_id(args.tracker)
    except ValueError as exc:
        raise CommandFailed(f"--tracker: {exc}", ExitCode.USAGE) from None
    try:
        check_prefix(args.prefix)
    except ValueError as exc:
        raise CommandFailed(f"--prefix: {exc}", ExitCode.USAGE) from None


def run_client_command(args: argparse.Namespace, stop: threading.Event) -> ExitCode:
    """Run ``args.client_command`` against ``{prefix}/{tracker}``; print; the exit code."""
    check_target(args)
    deadline = time.monotonic() + args.timeout
    config = client_config(
        args.connect, args.timeout, args.zenoh_config, config_label=args.zenoh_config_source
    )
    session = open_session(config, timeout_s=args.timeout, stop=stop, where=where(args))
    with session:
        client = TrackerClient(session, args.tracker, args.prefix, stop=stop)
        remaining = max(0.05, deadline - time.monotonic())
        shown = args.client_command in AVERAGING and sys.stderr.isatty()
        progress = AveragingProgress(session, client.keys, sys.stderr) if shown else nullcontext()
        try:
            with progress:
                reply = HANDLERS[args.client_command](client, args, remaining)
        except AmbiguousReply as exc:
            print_json([{"ok": r.ok, "replier": r.replier, "reply": r.doc} for r in exc.replies])
            raise
    return report(reply, args)


def report(reply: Reply[Any], args: argparse.Namespace) -> ExitCode:
    """Print ``reply`` for ``args.client_command``; the exit code it stands for.

    The reply is read with its model first (UnreadableReply, exit 3, when it does not match).
    """
    value = reply.value if reply.ok else None
    failure = None if reply.ok else reply.failure
    if isinstance(value, Status) and not args.json and sys.stdout.isatty():
        sys.stdout.write(format_status(value) + "\n")
        sys.stdout.flush()
        return ExitCode.OK
    if isinstance(value, ExportReply) and not args.json:
        sys.stdout.write(f"{value.text}\n")  # the text to paste, as it is
        sys.stdout.flush()
        return ExitCode.OK
    print_json(reply.doc)
    if reply.interrupted:
        cancel = "no reply to cancel" if reply.cancel is None else reply.cancel.message
        say(f"interrupted: sent cancel ({cancel})")
    if failure is not None:
        say(failure.message)
        return ExitCode.REFUSED
    if isinstance(value, VerifyReply) and not value.within_tolerance:
        say(f"outside the tolerance: {value.message}")
        return ExitCode.REFUSED
    return ExitCode.OK
