"""Motion-capture frames from libmotioncapture (the ``motioncapture`` package), in a child process.

libmotioncapture's ``connect`` holds Python's GIL while it blocks (Vicon's and OptiTrack's wait
for their server as long as it takes), so no thread of the feeding process could answer a
signal meanwhile. The library therefore runs in a child process that sends each frame's bodies
through a pipe; the parent waits on the pipe with short timeouts, answers SIGINT at once and
ends the child (SIGTERM, then SIGKILL). The child dies with its parent (Linux: PDEATHSIG) and
when the pipe breaks.

motioncapture 1.1's Python binding gives each rigid body's name, position [m] and rotation
(Eigen quaternion, float32) per frame, and neither the system's latency nor its time stamp, so
a frame is stamped with the UNIX time at which ``waitForNextFrame`` returned.
"""

from __future__ import annotations

import contextlib
import ctypes
import multiprocessing
import signal
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from multiprocessing.connection import Connection
from multiprocessing.process import BaseProcess

from ..contract.exit_codes import ExitCode

BodyPose = tuple[tuple[float, float, float], tuple[float, float, float, float]]
"""A body's position (x, y, z) [m] and rotation (w, x, y, z), as the system gives them."""

STOP_GRACE_S = 0.5
"""How long the child gets to end after SIGTERM before SIGKILL [s]."""

_PR_SET_PDEATHSIG = 1


class MocapError(Exception):
    """The motion-capture source cannot be used: a sentence and the exit code it stands for."""

    def __init__(self, message: str, exit_code: ExitCode) -> None:
        super().__init__(message)
        self.exit_code = exit_code


@dataclass(frozen=True)
class MocapFrame:
    """One frame: when it arrived [UNIX s] and the asked-for bodies it holds (by name)."""

    received: float
    bodies: dict[str, BodyPose]


def have_motioncapture() -> bool:
    """Whether the ``motioncapture`` package (the ``[mocap]`` extra) is installed."""
    try:
        import motioncapture  # noqa: F401
    except ImportError:
        return False
    return True


def _die_with_parent() -> None:
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)


def read_frames(
    system: str, config: Mapping[str, str], names: Sequence[str], pipe: Connection
) -> None:
    """The child process: connect, then send ``("frame", received, bodies)`` per frame.

    Sends ``("connected",)`` once connected, ``("unsupported", version)`` when this build of
    the library has no such system, ``("bad_setting", sentence)`` for a setting it cannot
    read, ``("error", sentence)`` when it refuses otherwise or a frame fails (then ends);
    ends when the pipe breaks (the parent is gone).
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent answers Ctrl-C for both
    _die_with_parent()
    import motioncapture

    wanted = frozenset(names)
    try:
        mocap = motioncapture.connect(system, dict(config))
    except RuntimeError as exc:
        if "Unknown motion capture type" in str(exc):
            pipe.send(("unsupported", motioncapture.__version__))
        else:
            pipe.send(("error", str(exc)))
        return
    except ValueError as exc:  # a setting the library could not read, e.g. frequency=abc
        pipe.send(("bad_setting", f"{type(exc).__name__}: {exc}"))
        return
    pipe.send(("connected",))
    with contextlib.suppress(BrokenPipeError, EOFError, OSError):
        while True:
            try:
                mocap.waitForNextFrame()
            except RuntimeError as exc:  # the system went away: say so, end
                pipe.send(("error", str(exc)))
                return
            received = time.time()
            bodies: dict[str, BodyPose] = {}
            for name, body in mocap.rigidBodies.items():
                if name in wanted:
                    p, q = body.position, body.rotation
                    bodies[name] = ((float(p[0]), float(p[1]), float(p[2])), (q.w, q.x, q.y, q.z))
            pipe.send(("frame", received, bodies))


class MocapSource:
    """The child process reading ``system`` (libmotioncapture's name) with ``config``.

    ``config`` is libmotioncapture's own key/value configuration (``hostname``, and per
    system e.g. ``interface_ip``, ``port``, or the mock's ``rigid_bodies``); ``names`` the
    bodies whose poses are wanted. :meth:`start`, then :meth:`wait_connected` and
    :meth:`next_frame`; :meth:`stop` (or ``with``) ends the child.
    """

    def __init__(self, system: str, config: Mapping[str, str], names: Sequence[str]) -> None:
        self.system = system
        self.config = dict(config)
        self.names = list(names)
        self._pipe: Connection | None = None
        self._process: BaseProcess | None = None

    def start(self) -> None:
        """Starts the child (SIGINT stays blocked in it: the parent answers Ctrl-C)."""
        context = multiprocessing.get_context("spawn")
        receiver, sender = context.Pipe(duplex=False)
        process = context.Process(
            target=read_frames,
            args=(self.system, self.config, self.names, sender),
            name="motioncapture",
            daemon=True,
        )
        blocked = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
        try:
            process.start()
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, blocked)
        sender.close()
        self._pipe, self._process = receiver, process

    def _message(self, timeout_s: float) -> tuple[object, ...] | None:
        assert self._pipe is not None and self._process is not None
        try:
            if not self._pipe.poll(max(0.0, timeout_s)):
                return None
            message: tuple[object, ...] = self._pipe.recv()
        except (EOFError, OSError):
            self._process.join(STOP_GRACE_S)
            raise MocapError(
                f"the motioncapture reader for {self.system} ended "
                f"(exit code {self._process.exitcode})",
                ExitCode.NO_REPLY,
            ) from None
        if message[0] == "unsupported":
            raise MocapError(
                f"--system {self.system}: the installed motioncapture {message[1]} was built "
                f"without {self.system}",
                ExitCode.USAGE,
            )
        if message[0] == "bad_setting":
            raise MocapError(
                f"--option: libmotioncapture could not read a setting of {self.system} "
                f"({message[1]}): {self.config}",
                ExitCode.USAGE,
            )
        if message[0] == "error":
            raise MocapError(f"motioncapture ({self.system}): {message[1]}", ExitCode.NO_REPLY)
        return message

    def wait_connected(self, timeout_s: float) -> bool:
        """True once the library has connected; False when ``timeout_s`` [s] passed first."""
        message = self._message(timeout_s)
        return message is not None and message[0] == "connected"

    def next_frame(self, timeout_s: float) -> MocapFrame | None:
        """The next frame, or None when none came within ``timeout_s`` [s]."""
        message = self._message(timeout_s)
        if message is None:
            return None
        _, received, bodies = message
        assert isinstance(received, float) and isinstance(bodies, dict)
        return MocapFrame(received, bodies)

    def stop(self) -> None:
        """Ends the child: SIGTERM, SIGKILL after :data:`STOP_GRACE_S`."""
        if self._process is not None and self._process.is_alive():
            self._process.terminate()
            self._process.join(STOP_GRACE_S)
            if self._process.is_alive():
                self._process.kill()
                self._process.join(STOP_GRACE_S)
        if self._pipe is not None:
            self._pipe.close()

    def __enter__(self) -> MocapSource:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
