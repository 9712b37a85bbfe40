"""The README's "A worked homing session", regenerated from its own steps.

:data:`SECTION` is the whole section: its prose and its command blocks. :func:`run_session`
runs every command for real, as a person would type it into a shell in a fresh folder (the
service and the simulator as background jobs, each client command on a terminal, so that
``status`` prints its summary and ``watch`` its live line), checks each exit code, and
returns what each printed; :func:`render` makes the section's Markdown of it, and
``python -m support.worked_session README.md`` (``make worked-session``) writes it into the
README. The test of the README reads it back (:func:`shown_outputs`) and renders it again:
the README's prose, commands and comments are exactly this module's.

Two things differ from a hand-typed session, and only these: the service listens on a free
port instead of 7447 (so that a run never meets another service; outputs are written back
with 7447), and after starting the service or the simulator the runner waits until the
service answers, and until it receives samples, as a person would wait a moment.
"""

from __future__ import annotations

import contextlib
import json
import os
import pty
import re
import select
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

HEADING = "## A worked homing session"
ENDPOINT = "tcp/127.0.0.1:7447"
"""The endpoint the section prints; a run uses a free port in its place."""
COMMAND_TIMEOUT_S = 60.0
READY_TIMEOUT_S = 60.0
NOTE_COLUMN = 40
"""Comments start in this column of a command line (or two spaces after a longer one)."""

Show = Callable[[str], list[str]]
"""What a step's output shows in the README: the lines of the output as the terminal showed it."""


def everything(output: str) -> list[str]:
    """The whole output."""
    return output.splitlines()


def nothing(_output: str) -> list[str]:
    """No output (the prose says what it was)."""
    return []


def last_line(output: str) -> list[str]:
    """The last line (``watch``'s line as it stood when it stopped)."""
    lines = [line for line in output.splitlines() if line.strip()]
    return lines[-1:]


def fields(*names: str) -> Show:
    """These fields of the reply JSON, ``…`` for the others, then the lines after the JSON
    (a sentence on stderr)."""

    def show(output: str) -> list[str]:
        start = output.index("{")
        doc, end = json.JSONDecoder().raw_decode(output[start:])
        shown = json.dumps({name: doc[name] for name in names}, indent=2).splitlines()
        after = output[start + end :].strip("\n")
        return [*shown[:-2], shown[-2] + ",", "  …", "}", *(after.splitlines() if after else [])]

    return show


@dataclass(frozen=True)
class Step:
    """One command line: the ``command`` run, its ``note`` (a comment), how its output is
    shown, the exit code it must have and a text its output must contain."""

    command: str
    note: str = ""
    show: Show = everything
    rc: int = 0
    expect: str = ""
    wait_for: str = ""
    """After a background job: ``serving`` (the service answers) or ``samples`` (it has
    samples from the simulator)."""

    def line(self) -> str:
        """The command line as printed (without the prompt)."""
        if not self.note:
            return self.command
        return f"{self.command.ljust(NOTE_COLUMN - 2)}  # {self.note}"


@dataclass(frozen=True)
class Block:
    """A fenced block: ``sh`` (commands typed once, no outputs) or ``console`` (``$ `` and
    each command's output)."""

    lang: str
    steps: tuple[Step, ...]


Part = str | Block

# ---------------------------------------------------------------------- the section
SECTION: tuple[Part, ...] = (
    """Start the service and, for this walk-through, the simulator (a real tracker publishes its
raw samples on `tracker/vive1/raw` instead). Every client command finds the service at
`TRACKER_HOMING_CONNECT` (here the default, written out; another host or port goes there), the
simulator too. Every output below is what these steps printed (`make worked-session` runs them
again and rewrites this section; the simulator's hidden frame is fixed by its seed, 0 by
default; the noise makes the last digits differ from run to run).""",
    Block(
        "sh",
        (
            Step("alias th=.venv/bin/tracker-homing"),
            Step(
                f"export TRACKER_HOMING_CONNECT={ENDPOINT}",
                "every client command connects here",
            ),
            Step(
                f"th serve --listen {ENDPOINT} 2>serve.log &",
                "job 1: the service, a peer; its log in serve.log",
                wait_for="serving",
            ),
            Step(
                "th sim --tracker vive1 2>sim.log &",
                "job 2: 250 Hz, 0.3 mm / 0.05° noise, hidden F_b",
                wait_for="samples",
            ),
        ),
    ),
    Block(
        "console",
        (
            Step("th status", expect="homed no"),
            Step("th reset", show=nothing),
        ),
    ),
    """Put the tracker at P1 and teach. With the simulator, `th sim goto X Y Z [--rpy-deg R P Y]`
puts it at a pose in F_c (metres, degrees; see
[Simulated tracker](docs/cli.md#simulated-tracker)); it prints its reply (the pose and the
first `seq` there), `reset` prints its own; both are left out below.""",
    Block(
        "console",
        (
            Step("th sim goto 0 0 0", "P1: the origin of F_c", show=nothing),
            Step("th teach", expect="P1 stored; teach P2 next"),
        ),
    ),
    """A refusal exits 1, prints the error reply on stdout and its sentence on stderr; the point is
simply taught again:""",
    Block(
        "console",
        (
            Step("th sim goto 0.005 0 0", "5 mm from P1: too close for P2", show=nothing),
            Step("th teach", rc=1, expect="too_close"),
            Step("th sim goto 0.5 0 0", "P2, on +X", show=nothing),
            Step("th teach", '"P2 stored; teach P3 next"', show=nothing, expect="P2 stored"),
            Step("th sim goto 0.2 0.3 0", "P3, on the +Y side", show=nothing),
            Step(
                "th teach",
                "P3 completes the homing",
                show=fields("message", "quality", "uncertainty"),
                expect="P3 stored; homing done",
            ),
            Step(
                "th sim goto 0.1 0.2 0.05",
                "anywhere: the homed pose reads it back in F_c",
                show=nothing,
            ),
            Step("th watch --duration 1", show=last_line, expect="vive1 homed"),
            Step("th status", expect="homed yes"),
        ),
    ),
    """`|P1P2|` is 0.5 m and `|P1P3|` = √(0.2² + 0.3²) = 0.361 m at 56.3° (atan(0.3/0.2)) from the X
axis, as taught; the homed pose reads (100, 200, 50) mm within the 0.3 mm noise, and the
frame's 1σ uncertainty (see [Keeping the frame true](docs/trust.md)) is a few
hundredths of a millimetre at the origin and about a tenth at a point 1 m away. The homing is
saved at once to `calibration/tracker/vive1.json`, relative to the folder `serve` was started
in (see [Calibration files](docs/calibration.md)).

**Zero** makes the tool's current pose the origin of the output, position and orientation
(`p_out = p_c − p0`, `R_out = R_c,tr R0ᵀ`); the taught frame stays as it is, and the zero is
saved with it:""",
    Block(
        "console",
        (
            Step(
                "th sim goto 0.3 0.1 0 --rpy-deg 0 0 30",
                "the tool's reference pose",
                show=nothing,
            ),
            Step("th zero", show=fields("message", "p0", "r0"), expect="zeroed"),
            Step("th sim goto 0.3 0.15 0 --rpy-deg 0 0 30", "50 mm along +Y of F_c", show=nothing),
            Step("th watch --duration 1", show=last_line, expect="[HZ3-]"),
        ),
    ),
    """**Verify** averages a window and compares it with a taught point, or with a known point of
F_c [m]: exit 0 within `verify_tolerance_mm` (2 mm), 1 outside it. It changes nothing:""",
    Block(
        "console",
        (
            Step("th sim goto 0.5 0 0", "back at P2", show=nothing),
            Step(
                "th verify --point 2",
                show=fields("message", "deviation_mm", "within_tolerance"),
                expect='"within_tolerance": true',
            ),
            Step(
                "th verify --expected 0.5 0.01 0",
                "10 mm from where the tracker is",
                show=fields("message", "deviation_mm", "within_tolerance"),
                rc=1,
                expect='"within_tolerance": false',
            ),
        ),
    ),
    """**Reset** forgets the homing and the zero in memory (the pose is raw again); the file stays,
and **load** reads it again:""",
    Block(
        "console",
        (
            Step("th reset", show=fields("message")),
            Step("th status", expect="homed no"),
            Step("th load", show=fields("message")),
            Step("th status", expect="homed yes, zeroed yes"),
        ),
    ),
    """**A restart** of the service loads the file at start; while the service is down, the
commands say where they looked (`TRACKER_HOMING_CONNECT`):""",
    Block(
        "console",
        (
            Step("kill %1; wait %1", "stop the service (SIGTERM)"),
            Step("th status --timeout 1", rc=3, expect="TRACKER_HOMING_CONNECT"),
            Step(
                f"th serve --listen {ENDPOINT} 2>serve.log &",
                "job 3: the service again",
                wait_for="samples",
            ),
            Step("th status", expect="homed yes, zeroed yes"),
            Step("kill %2 %3", "the end: stop the simulator and the service"),
        ),
    ),
    """`make demo` runs the same kind of sequence through the Zenoh interface, on a port of its own
(`make demo DEMO_PORT=7500` to choose it), and prints the homed pose of three probe positions
next to the simulator's ground truth (errors about 0.5–0.8 mm and 0.1° for single samples with
the default noise).""",
)


# ---------------------------------------------------------------------- rendering
def steps_of(section: Sequence[Part]) -> list[Step]:
    """Every step, in order."""
    return [step for part in section if isinstance(part, Block) for step in part.steps]


def render(section: Sequence[Part], shown: Sequence[Sequence[str]]) -> str:
    """The section's Markdown, heading included, with ``shown[i]`` under console step i."""
    outputs = iter(shown)
    parts = [HEADING]
    for part in section:
        if isinstance(part, str):
            parts.append(part)
            continue
        lines = [f"```{part.lang}"]
        for step in part.steps:
            if part.lang == "sh":
                lines.append(step.line())
            else:
                lines.append(f"$ {step.line()}")
                lines.extend(next(outputs))
        lines.append("```")
        parts.append("\n".join(lines))
    return "\n\n".join(parts) + "\n"


def section_text(readme: str) -> str:
    """The section as it stands in ``readme``: from its heading to the blank line before the
    next ``## `` one."""
    start = readme.index(HEADING + "\n")
    end = readme.find("\n## ", start + len(HEADING))
    return readme[start : len(readme) if end < 0 else end]


def shown_outputs(text: str) -> list[list[str]]:
    """The output shown under each ``$ `` line of the console blocks of a section's ``text``."""
    outputs: list[list[str]] = []
    inside = False
    for line in text.splitlines():
        if line.startswith("```"):
            inside = not inside and line == "```console"
            continue
        if not inside:
            continue
        if line.startswith("$ "):
            outputs.append([])
        elif outputs:
            outputs[-1].append(line)
    return outputs


def replace_section(readme: str, section: str) -> str:
    """``readme`` with its worked session replaced by ``section``."""
    old = section_text(readme)
    start = readme.index(old)
    return readme[:start] + section + readme[start + len(old) :]


# ---------------------------------------------------------------------- running
_ANSI = re.compile(r"\x1b\[[0-9;?]*[A-Za-z]")
_KILL = re.compile(r"kill((?: %\d+)+)(?:; wait(?: %\d+)+)?")
"""``kill %N …`` and ``kill %N; wait %N``: the jobs are stopped and waited for either way."""


def as_shown(raw: str) -> str:
    """Terminal output as a person saw it: each line as it stood after its last ``\\r``."""
    lines = []
    for line in raw.replace("\r\n", "\n").split("\n"):
        lines.append(_ANSI.sub("", line.rsplit("\r", 1)[-1]).rstrip())
    while lines and not lines[-1]:
        lines.pop()
    return "\n".join(lines)


@dataclass
class Job:
    """A background job: its number (as bash would give it) and its process group."""

    number: int
    proc: subprocess.Popen[bytes]


@dataclass
class Shell:
    """A fresh folder with ``.venv`` (the running interpreter's), where the steps run."""

    folder: Path
    endpoint: str
    env: dict[str, str]
    prelude: list[str] = field(default_factory=list)
    jobs: dict[int, Job] = field(default_factory=dict)

    def script(self, command: str) -> str:
        """``command`` with the set-up typed so far, as ``bash -c`` runs it."""
        lines = ["shopt -s expand_aliases", *self.prelude, command]
        return "\n".join(line.replace(ENDPOINT, self.endpoint) for line in lines) + "\n"

    def on_a_terminal(self, command: str) -> tuple[int, str]:
        """Runs ``command`` with stdout and stderr on a terminal: (exit code, what it showed)."""
        master, slave = pty.openpty()
        proc = subprocess.Popen(
            ["bash", "-c", self.script(command)],
            cwd=self.folder,
            env=self.env,
            stdin=subprocess.DEVNULL,
            stdout=slave,
            stderr=slave,
            start_new_session=True,
        )
        os.close(slave)
        chunks: list[bytes] = []
        deadline = time.monotonic() + COMMAND_TIMEOUT_S
        try:
            while True:
                if time.monotonic() > deadline:
                    os.killpg(proc.pid, signal.SIGKILL)
                    raise AssertionError(f"{command!r} still running after {COMMAND_TIMEOUT_S} s")
                ready, _, _ = select.select([master], [], [], 0.2)
                if not ready:
                    continue
                try:
                    chunk = os.read(master, 65536)
                except OSError:  # EIO: every writer closed the terminal
                    break
                if not chunk:
                    break
                chunks.append(chunk)
            code = proc.wait(COMMAND_TIMEOUT_S)
        finally:
            os.close(master)
        shown = as_shown(b"".join(chunks).decode(errors="replace"))
        return code, shown.replace(self.endpoint, ENDPOINT)

    def start_job(self, command: str) -> Job:
        """``command &``: a job numbered as bash numbers them."""
        number = max(self.jobs, default=0) + 1
        proc = subprocess.Popen(
            ["bash", "-c", self.script(command.removesuffix("&").rstrip())],
            cwd=self.folder,
            env=self.env,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            start_new_session=True,
        )
        self.jobs[number] = job = Job(number, proc)
        return job

    def stop_job(self, number: int) -> None:
        """``kill %N; wait %N``: SIGTERM to the job, then until every process of it is gone."""
        job = self.jobs.pop(number)
        _signal_group(job.proc.pid, signal.SIGTERM)
        deadline = time.monotonic() + COMMAND_TIMEOUT_S
        while _group_alive(job.proc.pid):
            job.proc.poll()
            if time.monotonic() > deadline:
                _signal_group(job.proc.pid, signal.SIGKILL)
                raise AssertionError(f"job {number} still running {COMMAND_TIMEOUT_S} s after kill")
            time.sleep(0.05)
        job.proc.wait(5.0)

    def close(self) -> None:
        """Kills what is left (a failed run)."""
        for job in self.jobs.values():
            _signal_group(job.proc.pid, signal.SIGKILL)
            job.proc.wait(10.0)
        self.jobs.clear()

    def status(self) -> dict[str, Any] | None:
        """The service's status (JSON), or None while it does not answer."""
        done = subprocess.run(
            [str(self.folder / ".venv/bin/tracker-homing"), "status", "--json"],
            cwd=self.folder,
            env={**self.env, "TRACKER_HOMING_CONNECT": self.endpoint},
            capture_output=True,
            text=True,
            timeout=COMMAND_TIMEOUT_S,
            check=False,
        )
        if done.returncode != 0:
            return None
        doc: dict[str, Any] = json.loads(done.stdout)
        return doc

    def wait_for(self, what: str) -> None:
        """Until the service answers (``serving``) and has samples (``samples``)."""
        deadline = time.monotonic() + READY_TIMEOUT_S
        while True:
            doc = self.status()
            if doc is not None and (what == "serving" or doc["samples"]["accepted"] > 0):
                return
            if time.monotonic() > deadline:
                log = (self.folder / "serve.log").read_text(errors="replace")[-2000:]
                raise AssertionError(f"not {what} within {READY_TIMEOUT_S:g} s; serve.log:\n{log}")
            time.sleep(0.2)


def _signal_group(pgid: int, sig: int) -> None:
    with contextlib.suppress(ProcessLookupError):
        os.killpg(pgid, sig)


def _group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    return True


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port: int = probe.getsockname()[1]
        return port


def run_step(shell: Shell, step: Step) -> str:
    """Runs one step; its output as shown on the terminal ('' for jobs and kills)."""
    kill = _KILL.fullmatch(step.command)
    if kill:
        for number in kill.group(1).split():
            shell.stop_job(int(number.removeprefix("%")))
        return ""
    if step.command.endswith("&"):
        shell.start_job(step.command)
        if step.wait_for:
            shell.wait_for(step.wait_for)
        return ""
    code, output = shell.on_a_terminal(step.command)
    if code != step.rc or step.expect not in output:
        raise AssertionError(
            f"{step.command!r}: exit {code} (expected {step.rc}), "
            f"{'without' if step.expect not in output else 'with'} {step.expect!r}:\n{output}"
        )
    return output


def run_session(folder: Path, section: Sequence[Part] = SECTION) -> list[list[str]]:
    """Runs every step in ``folder`` (fresh); the shown output of each console step."""
    venv = Path(sys.prefix)
    if not (venv / "bin" / "tracker-homing").exists():
        raise AssertionError(f"no tracker-homing in {venv}: run this with the project's venv")
    (folder / ".venv").symlink_to(venv)
    env = {k: v for k, v in os.environ.items() if not k.startswith("TRACKER_HOMING_")}
    shell = Shell(folder, f"tcp/127.0.0.1:{_free_port()}", env)
    shown: list[list[str]] = []
    try:
        for part in section:
            if not isinstance(part, Block):
                continue
            for step in part.steps:
                print(f"$ {step.command}", file=sys.stderr, flush=True)
                if part.lang == "sh" and not step.command.endswith("&"):
                    shell.prelude.append(step.command)  # alias, export
                    continue
                output = run_step(shell, step)
                if part.lang == "console":
                    shown.append(step.show(output) if output else [])
    finally:
        shell.close()
    return shown


def main(argv: Sequence[str]) -> int:
    """``python -m support.worked_session README.md``: run the session, rewrite the section."""
    if len(argv) != 1:
        print("usage: python -m support.worked_session README.md", file=sys.stderr)
        return 2
    readme = Path(argv[0])
    with tempfile.TemporaryDirectory(prefix="worked-session-") as folder:
        shown = run_session(Path(folder))
    text = readme.read_text(encoding="utf-8")
    readme.write_text(replace_section(text, render(SECTION, shown)), encoding="utf-8")
    print(f"{readme}: {HEADING[3:]!r} rewritten", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
