"""The one-shot client commands: teach, zero, verify, cancel, reset, load, fit, history,
status, calibration, export, and ``sim goto`` / ``sim base``.

Each prints the reply JSON on stdout (``status`` on a terminal: a summary, and ``export``:
the exported text, unless ``--json``) and exits with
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
from ..io.client import AmbiguousReply, Reply, TrackerClient, client_config, open_session
from ..io.zenoh_config import DEFAULT_ENDPOINT
from .progress import AveragingProgress
from .status_text import format_status

AVERAGING = frozenset({"teach", "zero", "verify"})
"""The commands that show a live line on a terminal while their window fills."""

Handler = Callable[[TrackerClient, argparse.Namespace, float], Reply]


def print_json(doc: Any) -> None:
    """``doc`` as indented JSON on stdout."""
    sys.stdout.write(json.dumps(doc, indent=2) + "\n")
    sys.stdout.flush()


def say(message: str) -> None:
    """One line on stderr."""
    print(f"tracker-homing: {message}", file=sys.stderr, flush=True)


def _verify(client: TrackerClient, args: argparse.Namespace, timeout_s: float) -> Reply:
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
    "goto": lambda c, a, t: c.sim_goto((a.x, a.y, a.z), a.rpy_deg, timeout_s=t),
    "base": lambda c, a, t: c.sim_base(a.translate_mm, a.rotate_deg, timeout_s=t),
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


def report(reply: Reply, args: argparse.Namespace) -> ExitCode:
    """Print ``reply`` for ``args.client_command``; the exit code it stands for."""
    command = args.client_command
    summary = command == "status" and not args.json and sys.stdout.isatty()
    if summary and reply.ok and isinstance(reply.doc, dict):
        sys.stdout.write(format_status(reply.doc) + "\n")
        sys.stdout.flush()
        return ExitCode.OK
    if command == "export" and not args.json and reply.ok and isinstance(reply.doc, dict):
        sys.stdout.write(f"{reply.doc['text']}\n")  # the text to paste, as it is
        sys.stdout.flush()
        return ExitCode.OK
    print_json(reply.doc)
    if reply.interrupted:
        cancel = "no reply to cancel" if reply.cancel is None else reply.cancel.message
        say(f"interrupted: sent cancel ({cancel})")
    if not reply.ok:
        say(reply.message)
        return ExitCode.REFUSED
    within = isinstance(reply.doc, dict) and reply.doc.get("within_tolerance") is True
    if command == "verify" and not within:
        say(f"outside the tolerance: {reply.message}")
        return ExitCode.REFUSED
    return ExitCode.OK
