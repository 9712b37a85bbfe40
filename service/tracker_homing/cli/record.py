"""``record`` (the key space into an MCAP file) and ``replay`` (its raw samples back out).

Both connect like every client command and stop within a second of SIGINT/SIGTERM; ``record``
then writes what it has, the summary and the footer, so the file is complete and indexed
whenever it stops. Exit codes: 0 done or stopped, 2 a usage error (a bad option, a file that
exists or cannot be written or read), 3 Zenoh unreachable, no service for a replayed tracker,
or a re-issued command that no service took.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING

from ..contract.exit_codes import CommandFailed, ExitCode
from ..contract.keys import TrackerKeys, check_prefix, check_tracker_id
from ..io.client import ClientError, Interrupted, client_config, open_session
from .arguments import add_connection_options, add_duration_option, number
from .commands import say, where

if TYPE_CHECKING:
    from ..io.recording import Recorder

EXTRA_HINT = "record and replay need the extra [record]: pip install 'tracker-homing[record]'"


def add_record_arguments(parser: argparse.ArgumentParser, timeout_s: float) -> None:
    """The options of ``record``."""
    parser.add_argument("-o", "--output", type=Path, required=True, metavar="FILE.mcap")
    _add_selection(parser, "record this tracker (repeatable; default: every one under --prefix)")
    add_connection_options(parser, timeout_s, "wait this long for Zenoh at the start")
    add_duration_option(parser)


def add_replay_arguments(parser: argparse.ArgumentParser, timeout_s: float) -> None:
    """The options of ``replay``."""
    parser.add_argument("recording", type=Path, metavar="FILE.mcap")
    parser.add_argument(
        "--speed",
        type=number(gt=0.0, le=1000.0),
        default=1.0,
        metavar="X",
        help="play X times as fast as recorded (default 1)",
    )
    parser.add_argument(
        "--with-commands",
        action="store_true",
        help="also issue the recorded commands again, each after the raw sample it followed",
    )
    _add_selection(parser, "replay this tracker (repeatable; default: every one recorded)")
    add_connection_options(
        parser, timeout_s, "wait this long for Zenoh and for a service of each tracker"
    )


def _add_selection(parser: argparse.ArgumentParser, text: str) -> None:
    parser.add_argument("--tracker", action="append", metavar="ID", help=text)
    parser.add_argument("--prefix", default="tracker", help="key prefix (tracker)")


def _check(args: argparse.Namespace) -> list[str] | None:
    """The trackers asked for (None: all), all valid, and a valid prefix (else exit 2)."""
    try:
        check_prefix(args.prefix)
        return None if not args.tracker else [check_tracker_id(t) for t in args.tracker]
    except ValueError as exc:
        raise CommandFailed(str(exc), ExitCode.USAGE) from None


def _missing_extra(exc: ImportError) -> CommandFailed:
    return CommandFailed(f"{EXTRA_HINT} ({exc})", ExitCode.USAGE)


def run_record(args: argparse.Namespace, stop: threading.Event) -> ExitCode:
    """Record raw, homed, status and command events until SIGINT/SIGTERM or ``--duration``."""
    trackers = _check(args)
    try:
        from ..io.recording import Recorder
    except ImportError as exc:
        raise _missing_extra(exc) from None
    ends = None if args.duration is None else time.monotonic() + args.duration
    path: Path = args.output
    try:
        file = path.open("xb")
    except FileExistsError:
        raise CommandFailed(f"{path} exists: record into a new file", ExitCode.USAGE) from None
    except OSError as exc:
        raise CommandFailed(f"cannot create {path}: {exc.strerror}", ExitCode.USAGE) from None
    recorder = Recorder(file, args.prefix, trackers, lambda topic: say(f"recording {topic}"))
    try:
        with file:
            _record(args, stop, recorder, path, trackers, ends)
    except OSError as exc:  # a full disk, a file size limit: what was written stays
        raise CommandFailed(
            f"cannot write {path} (the recording is incomplete): {exc.strerror or exc}",
            ExitCode.USAGE,
        ) from None
    if path.exists():
        counts = ", ".join(f"{topic} {n}" for topic, n in sorted(recorder.counts.items()))
        say(f"wrote {path}: {counts or 'no messages'}")
    return ExitCode.OK


def _record(
    args: argparse.Namespace,
    stop: threading.Event,
    recorder: Recorder,
    path: Path,
    trackers: list[str] | None,
    ends: float | None,
) -> None:
    """Connects, records until stopped, then writes the summary (also when stopped while
    connecting); removes the file when Zenoh cannot be reached."""
    timeout = args.timeout if ends is None else max(0.0, min(args.timeout, args.duration))
    config = client_config(args.connect, timeout, args.zenoh_config, reconnect=True)
    try:
        session = open_session(config, timeout_s=timeout, stop=stop, where=where(args))
    except Interrupted:
        recorder.finish()
        return
    except ClientError:
        path.unlink()  # nothing was recorded: leave no empty file behind
        raise
    with session:
        recorder.attach(session)
        what = ", ".join(trackers) if trackers else "every tracker"
        say(f"recording {what} under {args.prefix}/ into {path} (Ctrl-C to stop)")
        try:
            while not stop.is_set():
                remaining = None if ends is None else ends - time.monotonic()
                if remaining is not None and remaining <= 0.0:
                    break
                recorder.pump(0.1 if remaining is None else min(0.1, remaining))
        finally:
            recorder.detach()
    recorder.finish()


def run_replay(args: argparse.Namespace, stop: threading.Event) -> ExitCode:
    """Publish a recording's raw samples (and with ``--with-commands`` its commands) again."""
    trackers = _check(args)
    try:
        from ..io.recording import RecordingError, read_streams
        from ..io.replay import CONFIRM_TIMEOUT_S, REPLY_GRACE_S, Replayer, schedule
    except ImportError as exc:
        raise _missing_extra(exc) from None
    try:
        steps = schedule(read_streams(args.recording, trackers), args.with_commands)
    except RecordingError as exc:
        raise CommandFailed(str(exc), ExitCode.USAGE) from None
    replayed = sorted({step.tracker for step in steps if step.raw is not None})
    if not replayed:
        raise CommandFailed(f"{args.recording} holds no raw samples to replay", ExitCode.USAGE)
    config = client_config(args.connect, args.timeout, args.zenoh_config)
    try:
        session = open_session(config, timeout_s=args.timeout, stop=stop, where=where(args))
    except Interrupted:
        return ExitCode.OK
    with session:
        replayer = Replayer(session, args.prefix, replayed)
        try:
            if args.with_commands:
                replayer.watch_commands()
            missing = replayer.wait_for_subscribers(args.timeout, stop)
            if missing:
                keys = ", ".join(TrackerKeys(args.prefix, t).raw for t in missing)
                raise CommandFailed(
                    f"nobody subscribes to {keys} within {args.timeout:g} s: is a service for "
                    "it running and connected?",
                    ExitCode.NO_REPLY,
                )
            commands = sum(1 for step in steps if step.command is not None)
            extra = f" and {commands} commands" if args.with_commands else ""
            say(
                f"replaying {len(steps) - commands} raw samples{extra} of "
                f"{', '.join(replayed)} from {args.recording} at {args.speed:g}x"
            )
            if replayer.run(steps, args.speed, stop):
                replayer.finish(REPLY_GRACE_S, stop)
        finally:
            replayer.close()
    if replayer.unconfirmed:
        raise CommandFailed(
            f"no service took the re-issued {', '.join(replayer.unconfirmed)} within "
            f"{CONFIRM_TIMEOUT_S:g} s",
            ExitCode.NO_REPLY,
        )
    sys.stdout.flush()
    return ExitCode.OK
