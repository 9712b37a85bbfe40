"""The "Use from any language" recipes (docs/any-language.md), run as printed against a real
zenohd.

Each recipe is read from its page, found by the section's title (:mod:`support.recipes`), never
retyped: a shell command
runs as ``bash -c`` of the ``endpoints`` recipe, its own recipe's assignments and the command
itself, with ``ZENOH`` and ``REST`` set to this test's router in the environment (the
``endpoints`` recipe keeps values it finds there). The Python recipe runs as a file with this
venv's interpreter. What each prints is checked against the simulator's hidden frame: the
expected positions come from ``sim/truth`` and the commanded ``sim/goto`` poses, not from the
service.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from support.interop import CARGO_BIN, FloatArray, RoutedCell, find_cargo, json_lines
from support.recipes import (
    COMMAND_TIMEOUT_S,
    Block,
    Shell,
    ShellRecipe,
    find_blocks,
    find_section,
    section_blocks,
)
from support.service import TEACH_POINTS
from support.sessions import wait_until
from support.zenohd import DIRECT, REPO, cache_dir

DEPLOY_README = REPO / "deploy" / "README.md"
TITLE = "Use from any language"
SECTION = f"## {TITLE}"
"""The section of the deploy README that points to the recipes' page."""
TESTED = {"endpoints", "curl", "zenoh-cli", "python", "rust"}
"""Every recipe name of the section; each has a test below."""

ZENOH_CLI_VERSION = "0.7.0"
POSITION_B_TOL_M = 1e-3
"""A teach window's mean (20+ samples of 0.3 mm noise: sigma of the mean < 0.07 mm) against
the simulator's noise-free pose."""
POSE_TOL_M = 3e-3
"""A single pose (0.3 mm noise per axis) against the commanded one."""
R_BC_TOL = 2e-3
"""Elements of the taught R_bc against the hidden one (tilt of X about 2e-4 rad at 1 sigma)."""


Vector = Sequence[float] | FloatArray


def recipes() -> dict[str, Block]:
    """The section's recipes by name."""
    return {b.recipe: b for b in find_blocks(TITLE) if b.recipe is not None}


def shell_recipe(name: str, env: Mapping[str, str]) -> Shell:
    """The shell recipe ``name``, after the ``endpoints`` recipe, run from the checkout."""
    blocks = recipes()
    return Shell(blocks[name], blocks["endpoints"], env, REPO)


# ---------------------------------------------------------------------- checks
def single(items: Any, what: str) -> Any:
    """The one element of the list ``items``."""
    assert isinstance(items, list) and len(items) == 1, f"expected one {what}, got {items!r}"
    return items[0]


def vector(doc: Mapping[str, float]) -> FloatArray:
    """``{"x", "y", "z"}`` as an array."""
    return np.array([doc["x"], doc["y"], doc["z"]], dtype=float)


def assert_near(doc: Mapping[str, float], expected: Vector, tol_m: float) -> None:
    """A position document within ``tol_m`` of ``expected`` [m]."""
    error = float(np.linalg.norm(vector(doc) - np.asarray(expected, dtype=float)))
    assert error <= tol_m, f"{doc} is {error * 1e3:.3f} mm from {list(expected)}"


def rotation_angle_deg(q_a: Mapping[str, float], q_b: Vector) -> float:
    """Angle between a quaternion document and (w, x, y, z) ``q_b`` [deg], blind to signs."""
    a = np.array([q_a["w"], q_a["x"], q_a["y"], q_a["z"]], dtype=float)
    dot = min(1.0, abs(float(a @ np.asarray(q_b, dtype=float))) / float(np.linalg.norm(a)))
    return float(np.degrees(2.0 * np.arccos(dot)))


def assert_taught(reply: Mapping[str, Any], point: int, samples: int, cell: RoutedCell) -> None:
    """An ok teach reply for ``point`` (1..3) taken at TEACH_POINTS[point - 1], identity
    orientation in F_c: its window mean is the simulator's pose there."""
    assert reply["ok"] is True and reply["command"] == "teach", reply
    assert reply["point"] == point and reply["samples"] == samples, reply
    assert_near(reply["position_b"], cell.expected_b(TEACH_POINTS[point - 1]), POSITION_B_TOL_M)
    assert rotation_angle_deg(reply["orientation_b"], cell.q_bc) < 0.2, reply


def assert_homed_at(pose: Mapping[str, Any], position_c: Sequence[float]) -> None:
    """A homed pose of the tracker at ``position_c``, aligned with F_c."""
    assert pose["tracker"] == "vive1" and pose["frame"] == "homed", pose
    assert pose["home_done"] is True, pose
    assert_near(pose["position"], position_c, POSE_TOL_M)
    assert rotation_angle_deg(pose["orientation"], (1.0, 0.0, 0.0, 0.0)) < 1.0, pose


def home_by(teach: Callable[[int], Mapping[str, Any]], cell: RoutedCell, samples: int) -> None:
    """Moves to each of TEACH_POINTS and teaches it with ``teach(point)``."""
    for point, position_c in enumerate(TEACH_POINTS, start=1):
        cell.goto(position_c)
        reply = teach(point)
        assert_taught(reply, point, samples, cell)
    assert reply["home_done"] is True and reply["teach_point_order"] == 3, reply
    p1, p2, p3 = (np.array(p) for p in TEACH_POINTS)
    assert abs(reply["quality"]["p1_p2_m"] - float(np.linalg.norm(p2 - p1))) < POSITION_B_TOL_M
    assert abs(reply["quality"]["p1_p3_m"] - float(np.linalg.norm(p3 - p1))) < POSITION_B_TOL_M


def rest_get(cell: RoutedCell, selector: str) -> Any:
    """A GET through the router's REST plugin, its body parsed as JSON."""
    url = f"{cell.router.rest_url}/{selector}"
    with DIRECT.open(url, timeout=COMMAND_TIMEOUT_S) as answer:
        return json.load(answer)


def wait_reset(cell: RoutedCell, start: int) -> None:
    """A published status (from ``start``) that shows a completed reset."""
    cell.wait_status(
        lambda d: (
            (d["last_result"] or {}).get("command") == "reset"
            and d["teach_point_order"] == 0
            and d["home_done"] is False
        ),
        start=start,
        what="the status of a reset",
    )


# ---------------------------------------------------------------------- fixtures
@pytest.fixture
def cell(routed_cell: RoutedCell) -> RoutedCell:
    """The module's cell, reset (no homing, no zero) with the tracker at P1."""
    routed_cell.command("reset")
    routed_cell.goto(TEACH_POINTS[0])
    return routed_cell


@pytest.fixture(scope="module")
def zenoh_cli_bin() -> Path:
    """The folder of zenoh-cli's ``zenoh`` command: ``$ZENOH_CLI_DIR`` (``make test-interop``
    installs zenoh-cli there, in a venv of its own in the cache)."""
    folder = Path(
        os.environ.get("ZENOH_CLI_DIR") or cache_dir() / f"zenoh-cli-{ZENOH_CLI_VERSION}" / "bin"
    )
    if not (folder / "zenoh").is_file():
        pytest.fail(f"no zenoh-cli in {folder}: make test-interop installs it (ZENOH_CLI_DIR)")
    return folder


@pytest.fixture(scope="module")
def curl() -> str:
    """curl's path (the curl recipe is skipped only where curl is not installed)."""
    path = shutil.which("curl")
    if path is None:
        pytest.skip("curl is not installed")
    return path


# ---------------------------------------------------------------------- the recipes
def test_parser_finds_marked_blocks_of_the_section_only(tmp_path: Path) -> None:
    """The extraction that the other tests rely on: blocks of that section only, each with the
    marker right above it, text exactly as in the file."""
    doc = tmp_path / "doc.md"
    doc.write_text(
        "# Title\n\n## Other\n\n<!-- recipe: before -->\n```sh\necho no\n```\n\n"
        "## Use from any language\n\ntext\n\n<!-- recipe: one -->\n```sh\nA=1\necho $A \\\n"
        "  two\n```\n\n```python\n# a comment\n```\n\n### Sub\n\n<!-- recipe: three -->\n"
        "````text\n```\n````\n\n## Next\n\n<!-- recipe: after -->\n```sh\necho no\n```\n"
    )
    blocks = section_blocks(doc, SECTION)
    assert [(b.recipe, b.lang, b.line) for b in blocks] == [
        ("one", "sh", 15),
        (None, "python", 21),
        ("three", "text", 28),
    ]
    assert blocks[0].text == "A=1\necho $A \\\n  two\n"
    assert blocks[2].text == "```\n"
    shell = ShellRecipe.parse(blocks[0].text)
    assert shell.setup == ("A=1",) and shell.commands == ("echo $A \\\n  two",)


def test_every_block_of_the_section_is_a_tested_recipe() -> None:
    """No untested recipe can slip in: every fenced block of the section carries a marker
    whose name has a test here, and the deploy README's section has no blocks of its own (it
    points to the recipes' page)."""
    page, _ = find_section(TITLE)
    blocks = find_blocks(TITLE)
    unmarked = [b.where() for b in blocks if b.recipe is None]
    assert not unmarked, f"fenced blocks without <!-- recipe: NAME --> above them: {unmarked}"
    names = [b.recipe for b in blocks]
    assert len(names) == len(set(names)), names
    assert set(names) == TESTED
    text = page.read_text(encoding="utf-8")
    for block in blocks:  # what runs is cut from the file, never rebuilt
        assert block.text in text
        if block.lang == "sh":
            parsed = ShellRecipe.parse(block.text)
            assert all(part in block.text for part in (*parsed.setup, *parsed.commands))
    assert section_blocks(DEPLOY_README, SECTION) == []
    assert f"(../{page.relative_to(REPO)})" in DEPLOY_README.read_text(encoding="utf-8")


def test_endpoints_default_to_the_ports_compose_publishes() -> None:
    """Without ZENOH and REST in the environment the recipes reach the router of
    ``deploy/compose.yaml`` on the host."""
    env = {k: v for k, v in os.environ.items() if k not in ("ZENOH", "REST")}
    script = recipes()["endpoints"].text + 'printf "%s\\n%s\\n" "$ZENOH" "$REST"\n'
    done = subprocess.run(
        ["bash", "-eu", "-c", script],
        env=env,
        capture_output=True,
        text=True,
        timeout=10,
        check=True,
    )
    compose = yaml.safe_load((REPO / "deploy" / "compose.yaml").read_text(encoding="utf-8"))
    published = {}
    for port in compose["services"]["router"]["ports"]:
        match = re.fullmatch(r"\$\{\w+:-([\d.]+:\d+)\}:(\d+)/tcp", port)
        assert match, port
        published[match.group(2)] = match.group(1)
    assert done.stdout.splitlines() == [f"tcp/{published['7447']}", f"http://{published['8000']}"]


def test_curl_recipe(cell: RoutedCell, curl: str) -> None:
    """Status, a raw sample put, three teaches and a refusal, the calibration, the SSE stream of
    homed poses and a reset put, all through the router's REST plugin."""
    del curl
    shell = shell_recipe("curl", cell.env())

    reply = single(json.loads(shell.run('"$REST/tracker/vive1/status"').stdout), "status reply")
    assert reply["key"] == "tracker/vive1/status" and reply["encoding"] == "application/json"
    assert reply["value"]["tracker"] == "vive1" and reply["value"]["teach_point_order"] == 0
    raw_status = json.loads(shell.run("status?_raw").stdout)
    assert raw_status["frame"] == "raw" and raw_status["tracking"] == "ok", raw_status
    # what the text around the recipe says: nothing answers a GET on homed, and a command
    # refuses the _raw parameter
    assert rest_get(cell, "tracker/vive1/homed") == []
    refused = rest_get(cell, "tracker/vive1/cmd/teach?_raw")
    assert refused["ok"] is False and refused["error"] == "bad_request", refused

    # a raw sample through REST, before homing: its pose comes out as it went in
    mark = cell.homed.mark()
    assert shell.run("/raw").stdout == ""
    sent = {"x": 0.1, "y": 0.2, "z": 0.3}
    pose = cell.wait_homed(lambda d: d["position"] == sent, start=mark, what="the curl sample")
    assert pose["frame"] == "raw" and pose["orientation"] == {"x": 0, "y": 0, "z": 0, "w": 1}

    def teach(point: int) -> Mapping[str, Any]:
        answer = single(json.loads(shell.run("cmd/teach").stdout), "teach reply")
        assert answer["key"] == "tracker/vive1/cmd/teach", answer
        if point == 1:  # the same command again at P1: P2 would be 0 mm from P1
            refusal = single(json.loads(shell.run("cmd/teach").stdout), "error reply")
            assert refusal["key"] == "ERROR", refusal
            assert refusal["value"]["error"] == "too_close", refusal
        value: Mapping[str, Any] = answer["value"]
        return value

    home_by(teach, cell, samples=20)
    calibration = json.loads(shell.run("calibration?_raw").stdout)
    assert calibration["format"] == "tracker-homing/calibration", calibration
    r_bc = np.array(calibration["homing"]["r_bc"], dtype=float)
    assert np.max(np.abs(r_bc - cell.r_bc)) < R_BC_TOL, (r_bc, cell.r_bc)

    with shell.stream("text/event-stream") as stream:
        events = stream.take(5, lambda line: line.startswith("data: "))
    for event in (json.loads(line.removeprefix("data: ")) for line in events):
        assert event["key"] == "tracker/vive1/homed", event
        assert_homed_at(event["value"], TEACH_POINTS[2])

    mark = cell.status.mark()
    assert shell.run("cmd/reset").stdout == ""
    wait_reset(cell, mark)
    shell.assert_all_ran()


def test_zenoh_cli_recipe(cell: RoutedCell, zenoh_cli_bin: Path) -> None:
    """Status, a teach and a refusal (on stderr), the liveliness token, the homed stream and a
    reset put, with zenoh-cli."""
    env = {**cell.env(), "PATH": f"{zenoh_cli_bin}{os.pathsep}{os.environ['PATH']}"}
    shell = shell_recipe("zenoh-cli", env)
    version = subprocess.run(
        [str(zenoh_cli_bin / "python"), "-m", "pip", "show", "zenoh-cli", "eclipse-zenoh"],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    ).stdout
    assert re.findall(r"^Version: (\S+)$", version, re.M) == [ZENOH_CLI_VERSION, "1.10.2"]

    status = single(json_lines(shell.run("tracker/vive1/status").stdout), "status")
    assert status["tracker"] == "vive1" and status["teach_point_order"] == 0, status

    reply = single(json_lines(shell.run("cmd/teach").stdout), "teach reply")
    assert_taught(reply, 1, 20, cell)
    refused = shell.run("cmd/teach")  # again at P1: the error reply is logged, not printed
    assert refused.stdout == "" and "too_close" in refused.stderr, refused

    alive = json_lines(shell.run("liveliness get").stdout)
    assert [(a["key"], a["status"]) for a in alive] == [("tracker/vive1/alive", "ALIVE")]

    with shell.stream("subscribe") as stream:
        lines = stream.take(5, lambda line: line.startswith("{"))
    for pose in map(json.loads, lines):  # P1 taught: still raw, the pose in F_b
        assert pose["frame"] == "raw" and pose["teach_point_order"] == 1, pose
        assert_near(pose["position"], cell.expected_b(TEACH_POINTS[0]), POSE_TOL_M)

    mark = cell.status.mark()
    assert shell.run("cmd/reset").stdout == ""
    wait_reset(cell, mark)
    shell.assert_all_ran()


def test_python_recipe(cell: RoutedCell, tmp_path: Path) -> None:
    """The snippet, run by this venv's Python: a teach at P1, then one pose."""
    script = tmp_path / "recipe.py"
    script.write_text(recipes()["python"].text, encoding="utf-8")
    done = subprocess.run(
        [sys.executable, str(script)],
        env=cell.env(),
        stdin=subprocess.DEVNULL,
        capture_output=True,
        text=True,
        timeout=COMMAND_TIMEOUT_S,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    assert [line.split(" ", 1)[0] for line in lines] == ["ok", "pose"], done.stdout
    assert_taught(json.loads(lines[0].split(" ", 1)[1]), 1, 50, cell)
    pose = json.loads(lines[1].split(" ", 1)[1])
    assert pose["frame"] == "raw" and pose["teach_point_order"] == 1, pose
    assert_near(pose["position"], cell.expected_b(TEACH_POINTS[0]), POSE_TOL_M)


@pytest.fixture(scope="module")
def cargo_env() -> dict[str, str]:
    """cargo on PATH, its target folder the one of ``tests/interop/build_rust.sh`` (outside
    the checkout; warm after ``make test-interop`` built it)."""
    if find_cargo() is None:
        pytest.skip("cargo is not installed")
    return {
        "PATH": f"{os.environ['PATH']}{os.pathsep}{CARGO_BIN}",
        "CARGO_TARGET_DIR": str(cache_dir() / "cargo-target"),
    }


def test_rust_recipe(cell: RoutedCell, cargo_env: dict[str, str]) -> None:
    """The Rust example: three teaches (exit 0), five homed poses, then a new P1 and a refused
    P2 (exit 1, the error reply on stdout)."""
    shell = shell_recipe("rust", {**cell.env(), **cargo_env})

    def teach(point: int) -> Mapping[str, Any]:
        del point
        reply = single(json_lines(shell.run(" teach ").stdout), "teach reply")
        assert isinstance(reply, dict)
        return reply

    home_by(teach, cell, samples=20)
    poses = json_lines(shell.run(" watch ").stdout)
    assert len(poses) == 5
    for pose in poses:
        assert_homed_at(pose, TEACH_POINTS[2])

    assert teach(1)["point"] == 1  # a new sequence; the homing stays in force meanwhile
    refusal = single(json_lines(shell.run(" teach ", expect_rc=1).stdout), "error reply")
    assert refusal["ok"] is False and refusal["error"] == "too_close", refusal
    shell.assert_all_ran()


def test_a_rest_delete_on_a_command_runs_nothing(cell: RoutedCell, curl: str) -> None:
    """``curl -X DELETE`` on ``cmd/reset``: the REST plugin sends a Zenoh DELETE, which is no
    command (contract §11): counted as ``not_put``, nothing runs."""
    cell.command("teach")  # P1 taught: a reset would undo it
    before = cell.status_now()
    url = f"{cell.router.rest_url}/tracker/vive1/cmd/reset"
    done = subprocess.run(
        [curl, "-sS", "--noproxy", "*", "-X", "DELETE", url],
        capture_output=True, text=True, timeout=COMMAND_TIMEOUT_S, check=False,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    wanted = before["puts"]["not_put"] + 1

    def counted() -> dict[str, Any] | None:
        doc = cell.status_now()
        return doc if doc["puts"]["not_put"] == wanted else None

    after = wait_until(counted, 10.0, 0.05, "the DELETE to be counted")
    assert after is not None
    assert after["puts"]["executed"] == before["puts"]["executed"], after["puts"]
    assert after["teach_point_order"] == 1 and after["last_result"] == before["last_result"]
