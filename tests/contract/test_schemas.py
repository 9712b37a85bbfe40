"""The JSON Schemas in schemas/: no drift from the models, and real payloads validate.

The live part runs `tracker-homing serve` as a subprocess with a simulated tracker, provokes
every reply it can (teach P1/P2/P3, zero, reset, load, and the errors busy, cancelled,
timeout, too_close, collinear, moved, no_file, invalid_file, unknown_tracker, bad_request,
shutting_down), captures what goes over Zenoh (raw samples, homed poses, status published
and queried, replies, calibration) plus the calibration file on disk, and validates each
payload against its committed schema with jsonschema (draft 2020-12, format checking on,
``date-time`` checked as RFC 3339 with a time zone) and against its pydantic model.
"""

from __future__ import annotations

import copy
import functools
import json
import socket
import subprocess
import sys
import threading
from collections.abc import Callable, Iterator
from datetime import datetime
from importlib import resources
from pathlib import Path
from typing import Any

import jsonschema
import pytest
import zenoh
from pydantic import TypeAdapter

from support.service import ServiceProcess
from support.sessions import Collector, get_json, get_json_when_ready, open_session
from tracker_homing.contract.json_schemas import SCHEMAS
from tracker_homing.sim.simulator import SimulatedTracker

REPO = Path(__file__).resolve().parents[2]
SCHEMA_DIR = REPO / "schemas"
NAMES = [spec.name for spec in SCHEMAS]
SPECS = {spec.name: spec for spec in SCHEMAS}
REGENERATE = "run `make schemas` (python -m tracker_homing.io.schema_files schemas "
REGENERATE += "service/tracker_homing/contract/schemas) and commit both copies"
WAIT_S = 15.0
T = "tracker/vive1"


def _is_rfc3339(value: object) -> bool:
    """RFC 3339 date-time: ISO 8601 with a time zone (jsonschema's own needs an extra package)."""
    if not isinstance(value, str):
        return True
    if "T" not in value.upper() or datetime.fromisoformat(value).tzinfo is None:
        raise ValueError(f"{value!r} is not an RFC 3339 date-time")
    return True


FORMATS = jsonschema.FormatChecker()
FORMATS.checks("date-time", raises=ValueError)(_is_rfc3339)


def schema(name: str) -> dict[str, Any]:
    """The committed schema ``name`` (schemas/NAME.schema.json)."""
    loaded: dict[str, Any] = json.loads((SCHEMA_DIR / f"{name}.schema.json").read_text("utf-8"))
    return loaded


@functools.cache
def validator(name: str) -> jsonschema.Draft202012Validator:
    """A draft 2020-12 validator of the committed schema, with format checking."""
    return jsonschema.Draft202012Validator(schema(name), format_checker=FORMATS)


def schema_errors(name: str, doc: Any) -> list[str]:
    """The schema's complaints about ``doc`` (empty: valid)."""
    return sorted(
        f"{'/'.join(map(str, e.absolute_path)) or '<root>'}: {e.message}"
        for e in validator(name).iter_errors(doc)
    )


# --- drift ----------------------------------------------------------------------------


def _files(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.glob("*.schema.json"))}


@pytest.fixture(scope="module")
def regenerated(tmp_path_factory: pytest.TempPathFactory) -> dict[str, bytes]:
    """The schemas written by `python -m tracker_homing.contract.schemas` into an empty folder."""
    out = tmp_path_factory.mktemp("schemas")
    subprocess.run(
        [sys.executable, "-m", "tracker_homing.io.schema_files", str(out)],
        check=True,
        capture_output=True,
        timeout=60,
    )
    return _files(out)


def test_generator_writes_one_file_per_payload(regenerated: dict[str, bytes]) -> None:
    assert sorted(regenerated) == sorted(f"{n}.schema.json" for n in NAMES)
    expected_names = {
        "raw-sample",
        "homed-pose",
        "status",
        "command-reply",
        "command-error",
        "command-event",
        "calibration",
        "calibration-history-entry",
    }
    assert set(NAMES) == expected_names
    for name, data in regenerated.items():
        text = data.decode("utf-8")
        doc = json.loads(text)
        # deterministic rendering: sorted keys, indent 2, one trailing newline
        assert text == json.dumps(doc, indent=2, sort_keys=True, ensure_ascii=False) + "\n", name
        assert doc["$schema"] == "https://json-schema.org/draft/2020-12/schema"
        assert doc["$id"] == "urn:tracker-homing:schema:" + name.removesuffix(".schema.json")
        assert doc["title"] and doc["description"]
        jsonschema.Draft202012Validator.check_schema(doc)


def test_committed_schemas_match_the_models(regenerated: dict[str, bytes]) -> None:
    committed = _files(SCHEMA_DIR)
    assert sorted(committed) == sorted(regenerated), f"schemas/ has other files: {REGENERATE}"
    stale = [name for name in regenerated if committed[name] != regenerated[name]]
    assert not stale, f"schemas/{', '.join(stale)} drifted from the models: {REGENERATE}"


def test_packaged_schemas_match_the_models(regenerated: dict[str, bytes]) -> None:
    package = resources.files("tracker_homing.contract").joinpath("schemas")
    shipped = {
        entry.name: entry.read_bytes()
        for entry in package.iterdir()
        if entry.name.endswith(".schema.json")
    }
    assert sorted(shipped) == sorted(regenerated), f"package copy incomplete: {REGENERATE}"
    stale = [name for name in regenerated if shipped[name] != regenerated[name]]
    assert not stale, f"tracker_homing/schemas/{', '.join(stale)} drifted: {REGENERATE}"


def test_check_mode_reports_drift(tmp_path: Path) -> None:
    cmd = [sys.executable, "-m", "tracker_homing.io.schema_files"]
    subprocess.run([*cmd, str(tmp_path)], check=True, capture_output=True, timeout=60)
    ok = subprocess.run([*cmd, "--check", str(tmp_path)], capture_output=True, timeout=60)
    assert ok.returncode == 0, ok.stderr
    target = tmp_path / "status.schema.json"
    target.write_text(target.read_text("utf-8").replace('"ok"', '"okay"'), "utf-8")
    (tmp_path / "old.schema.json").write_text("{}\n", "utf-8")
    bad = subprocess.run(
        [*cmd, "--check", str(tmp_path)], capture_output=True, text=True, timeout=60
    )
    assert bad.returncode == 1
    assert "status.schema.json: differs" in bad.stderr
    assert "old.schema.json: not generated" in bad.stderr
    assert "make schemas" in bad.stderr


# --- capturing real payloads -----------------------------------------------------------


class Captured:
    """Payloads captured from the running service, by schema name, each with a label."""

    def __init__(self) -> None:
        self.items: dict[str, list[tuple[str, Any]]] = {name: [] for name in NAMES}

    def add(self, name: str, label: str, doc: Any) -> Any:
        self.items[name].append((label, doc))
        return doc

    def labels(self, name: str) -> set[str]:
        return {label for label, _ in self.items[name]}

    def first(self, name: str, label: str) -> Any:
        return next(doc for lab, doc in self.items[name] if lab == label)


class Scenario:
    """Drives the service through every command and captures each reply."""

    def __init__(
        self, session: zenoh.Session, sim: SimulatedTracker, homed: Collector, status: Collector
    ) -> None:
        self.session = session
        self.sim = sim
        self.homed = homed
        self.status = status
        self.captured = Captured()

    def ask(self, selector: str, label: str, expect_ok: bool) -> dict[str, Any]:
        """One get that must get exactly one reply of the expected kind; captured."""
        replies = get_json(self.session, selector, timeout_s=WAIT_S)
        assert len(replies) == 1, f"{selector}: {replies}"
        ok, doc = replies[0]
        assert ok is expect_ok, f"{selector}: {doc}"
        return self.record(selector, label, ok, doc)

    def record(self, selector: str, label: str, ok: bool, doc: dict[str, Any]) -> dict[str, Any]:
        if not ok:
            self.captured.add("command-error", label, doc)
        elif "/cmd/" in selector:
            self.captured.add("command-reply", label, doc)
        elif selector.endswith("/calibration"):
            self.captured.add("calibration", label, doc)
        else:
            self.captured.add("status", label, doc)
        return doc

    def held(self, selector: str, label: str, expect_ok: bool) -> Callable[[], dict[str, Any]]:
        """Starts a get that the service holds (averaging); returns a join for its reply."""
        out: list[list[tuple[bool, Any]]] = []
        thread = threading.Thread(
            target=lambda: out.append(get_json(self.session, selector, timeout_s=WAIT_S)),
            daemon=True,
        )
        mark = self.status.mark()
        thread.start()
        self.wait_pending(mark)

        def join() -> dict[str, Any]:
            thread.join(WAIT_S + 5)
            assert out and len(out[0]) == 1, f"{selector}: {out}"
            ok, doc = out[0][0]
            assert ok is expect_ok, f"{selector}: {doc}"
            return self.record(selector, label, ok, doc)

        return join

    def wait_pending(self, mark: int) -> None:
        self.status.wait_for_match(
            lambda r: json.loads(r.payload)["pending"] is not None,
            WAIT_S,
            start=mark,
            what="a pending command in the published status",
        )

    def wait_pose(self, predicate: Callable[[dict[str, Any]], bool], what: str) -> None:
        """Waits for a homed pose (from now on) that satisfies ``predicate``."""
        self.homed.wait_for_match(
            lambda r: predicate(json.loads(r.payload)), WAIT_S, start=self.homed.mark(), what=what
        )

    def settle(self, position: tuple[float, float, float], rotation: Any = (1, 0, 0, 0)) -> None:
        """Moves the simulated tracker and waits until the service has seen the new pose."""
        self.sim.move_to(position, rotation)
        after = self.sim.samples_sent
        self.homed.wait_for_match(
            lambda r: json.loads(r.payload)["seq"] > after,
            WAIT_S,
            what=f"a homed pose after moving to {position}",
        )


def _run_scenario(scenario: Scenario, svc: ServiceProcess, calibration_file: Path) -> None:
    s, sim = scenario, scenario.sim
    teach = f"{T}/cmd/teach?samples=20"
    held = f"{T}/cmd/teach?samples=100000"  # never completes: nothing to race with
    s.ask(f"{T}/cmd/load", "load no_file", expect_ok=False)

    # pending commands: from a put, then from a held get (busy for the others, reset cancels it)
    sim.pause()
    mark = s.status.mark()
    s.session.put(f"{T}/cmd/teach", "true")
    s.wait_pending(mark)
    s.ask(f"{T}/cmd/reset", "reset (cancels a put)", expect_ok=True)
    join = s.held(held, "teach cancelled", expect_ok=False)
    s.ask(teach, "teach busy", expect_ok=False)
    s.ask(f"{T}/cmd/zero", "zero busy", expect_ok=False)
    s.ask(f"{T}/cmd/load", "load busy", expect_ok=False)
    s.ask(f"{T}/cmd/reset", "reset (cancels a get)", expect_ok=True)
    join()
    s.ask(f"{T}/cmd/teach?samples=20;timeout=0.3", "teach timeout", expect_ok=False)
    sim.resume()

    # refused queries
    s.ask(f"{T}/cmd/teach?bogus=1", "bad_request parameter", expect_ok=False)
    s.ask(f"{T}/cmd/teach?samples=0", "bad_request samples", expect_ok=False)
    s.ask(f"{T}/cmd/fly", "bad_request command", expect_ok=False)
    s.ask("tracker/a.b/status", "bad_request id", expect_ok=False)
    s.ask("tracker/nobody/cmd/teach", "unknown_tracker command", expect_ok=False)
    s.ask("tracker/nobody/status", "unknown_tracker status", expect_ok=False)

    # the three points, with the rejections on the way
    s.settle((0.0, 0.0, 0.0))
    s.ask(teach, "teach P1", expect_ok=True)
    s.settle((0.001, 0.0, 0.0))
    s.ask(teach, "teach too_close", expect_ok=False)
    s.settle((0.5, 0.0, 0.0), (0.9238795325112867, 0.0, 0.0, 0.3826834323650898))
    s.ask(teach, "teach P2", expect_ok=True)
    s.settle((0.8, 0.001, 0.0))
    s.ask(teach, "teach collinear", expect_ok=False)
    sim.pause()
    join = s.held(teach, "teach moved", expect_ok=False)
    sim.send_samples(10)
    sim.jump((0.05, 0.0, 0.0))
    sim.send_samples(10)
    join()
    sim.resume()
    s.settle((0.2, 0.4, 0.0))
    s.ask(teach, "teach P3", expect_ok=True)
    s.ask(f"{T}/calibration", "calibration homed", expect_ok=True)
    s.captured.add("calibration", "file homed", json.loads(calibration_file.read_text("utf-8")))
    s.settle((0.1, 0.1, 0.1))
    s.ask(f"{T}/cmd/zero?samples=20", "zero homed", expect_ok=True)
    s.wait_pose(lambda d: d["frame"] == "homed" and d["zero_done"], "a zeroed homed pose")
    s.captured.add("calibration", "file zeroed", json.loads(calibration_file.read_text("utf-8")))
    # a frame fitted to points of known position, the history and a rollback (contract §10)
    for x, y, z in ((0.0, 0.0, 0.0), (0.5, 0.0, 0.0), (0.2, 0.4, 0.0)):
        s.settle((x, y, z))
        s.ask(f"{T}/cmd/teach?samples=20;at={x},{y},{z}", "teach at", expect_ok=True)
    s.ask(f"{T}/cmd/fit", "fit", expect_ok=True)
    s.captured.add("calibration", "file fitted", json.loads(calibration_file.read_text("utf-8")))
    s.ask(f"{T}/cmd/history", "history", expect_ok=True)
    s.ask(f"{T}/cmd/load?revision=1", "load revision", expect_ok=True)
    s.ask(f"{T}/cmd/load?revision=99", "load no_revision", expect_ok=False)
    history = calibration_file.with_name(calibration_file.name + ".history.jsonl")
    for line in history.read_text("utf-8").splitlines():
        s.captured.add("calibration-history-entry", "history line", json.loads(line))
    s.ask(f"{T}/cmd/reset", "reset", expect_ok=True)
    s.ask(f"{T}/calibration", "calibration never saved", expect_ok=True)
    s.ask(f"{T}/cmd/load", "load", expect_ok=True)
    s.ask(f"{T}/calibration", "calibration loaded", expect_ok=True)
    s.ask(f"{T}/cmd/reset", "reset after load", expect_ok=True)
    s.ask(f"{T}/cmd/zero?samples=20", "zero raw", expect_ok=True)
    s.wait_pose(lambda d: d["frame"] == "raw" and d["zero_done"], "a zeroed raw pose")
    s.captured.add("calibration", "file zero raw", json.loads(calibration_file.read_text("utf-8")))
    s.ask(f"{T}/status", "status queried", expect_ok=True)
    calibration_file.write_text('{"format": "tracker-homing/calibration", "version": 1', "utf-8")
    s.ask(f"{T}/cmd/load", "load invalid_file", expect_ok=False)
    s.ask(f"{T}/status", "status after errors", expect_ok=True)

    # a teach held while the service stops is answered shutting_down
    sim.pause()
    join = s.held(held, "teach shutting_down", expect_ok=False)
    assert svc.stop() == 0
    join()


@pytest.fixture(scope="module")
def captured(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Captured]:
    """Every payload kind, captured from a real service fed by the simulator."""
    folder = tmp_path_factory.mktemp("calibration")
    # avg-samples 100000: a put teach stays pending; every get says how many samples it wants
    args = ["--tracker", "vive1", "--avg-samples", "100000"]
    with (
        socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as mavlink_in,
        socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as mavlink_out,
    ):
        mavlink_in.bind(("127.0.0.1", 0))
        in_port = mavlink_in.getsockname()[1]
        mavlink_in.close()  # free again: the service binds it
        mavlink_out.bind(("127.0.0.1", 0))  # receives (never reads) the MAVLink output
        args += ["--mavlink-in", f"udpin:127.0.0.1:{in_port}"]
        args += ["--mavlink-out", f"udpout:127.0.0.1:{mavlink_out.getsockname()[1]}"]
        yield from _capture(folder, args)


def _capture(folder: Path, args: list[str]) -> Iterator[Captured]:
    with (
        ServiceProcess(folder, args) as svc,
        open_session("client", connect=[svc.endpoint]) as session,
        Collector(session, "tracker/*/raw") as raw,
        Collector(session, f"{T}/homed") as homed,
        Collector(session, f"{T}/status") as status,
        Collector(session, f"{T}/commands") as events,
    ):
        first = get_json_when_ready(session, f"{T}/status", timeout_s=WAIT_S)
        with SimulatedTracker(session, "vive1", seed=7) as sim:
            scenario = Scenario(session, sim, homed, status)
            scenario.record(f"{T}/status", "status queried at start", *first[0])
            homed.wait_for(5, WAIT_S)
            bad = [b'{"position": 1}', b"not json", b'{"position": {"x": 0, "y": 0, "z": 0}}']
            for payload in bad:
                session.put(f"{T}/raw", payload)
            with SimulatedTracker(session, "vive2", seed=8, rotmat=True, rate_hz=50) as sim2:
                sim2.send_samples(10)
            _run_scenario(scenario, svc, folder / "vive1.json")
        cap = scenario.captured
        for item in raw.items():
            if item.payload not in bad:
                doc = item.json()
                kind = "rotmat" if "rotmat" in doc else "orientation"
                cap.add("raw-sample", f"raw {kind}", doc)
        for item in homed.items():
            doc = item.json()
            cap.add("homed-pose", f"homed {doc['frame']} zero={doc['zero_done']}", doc)
        for item in status.items():
            cap.add("status", "status published", item.json())
        for item in events.items():
            doc = item.json()
            cap.add("command-event", f"event {doc['via']} {'ok' if doc['ok'] else 'error'}", doc)
        yield cap


EXPECTED_LABELS = {
    "raw-sample": {"raw orientation", "raw rotmat"},
    "homed-pose": {
        "homed raw zero=False",
        "homed homed zero=False",
        "homed homed zero=True",
        "homed raw zero=True",
    },
    "status": {"status queried at start", "status queried", "status after errors"},
    "command-reply": {
        "teach P1",
        "teach P2",
        "teach P3",
        "zero homed",
        "zero raw",
        "reset",
        "load",
        "teach at",
        "fit",
        "history",
        "load revision",
    },
    "command-error": {
        "load no_file",
        "teach cancelled",
        "teach busy",
        "teach timeout",
        "bad_request id",
        "unknown_tracker command",
        "teach too_close",
        "teach collinear",
        "teach moved",
        "load invalid_file",
        "teach shutting_down",
        "load no_revision",
    },
    "calibration": {
        "calibration homed",
        "calibration never saved",
        "file homed",
        "file zero raw",
        "file fitted",
    },
    "calibration-history-entry": {"history line"},
    "command-event": {"event query ok", "event query error", "event put error"},
}


def test_every_payload_kind_was_captured(captured: Captured) -> None:
    for name, labels in EXPECTED_LABELS.items():
        missing = labels - captured.labels(name)
        assert not missing, f"{name}: not captured {sorted(missing)}"
    codes = {doc["error"] for _, doc in captured.items["command-error"]}
    assert codes >= {
        "busy",
        "cancelled",
        "timeout",
        "too_close",
        "collinear",
        "moved",
        "no_file",
        "invalid_file",
        "unknown_tracker",
        "bad_request",
        "shutting_down",
        "no_revision",
    }
    published = [doc for label, doc in captured.items["status"] if label == "status published"]
    assert captured.first("status", "status queried at start")["tracking"] == "never"
    assert {doc["tracking"] for doc in published} == {"ok"}
    assert any(doc["pending"] and doc["pending"]["source"] == "put" for doc in published)
    assert any(doc["pending"] and doc["pending"]["source"] == "query" for doc in published)
    final = captured.first("status", "status after errors")
    assert final["last_error"]["error"] == "invalid_file"
    assert final["last_result"]["command"] == "zero"
    rejected = {"bad_orientation": 1, "bad_position": 1, "not_json": 1}
    assert final["samples"]["rejected_by_reason"] == rejected
    assert "mavlink_unrouted" in final and "mavlink_out" in final
    assert captured.first("command-error", "bad_request id")["tracker"] is None
    assert captured.first("calibration", "calibration never saved")["saved_at"] is None


def _sample(items: list[tuple[str, Any]], per_label: int = 25) -> list[tuple[str, Any]]:
    """At most ``per_label`` payloads per label (poses and raw samples number thousands)."""
    seen: dict[str, int] = {}
    out = []
    for label, doc in items:
        seen[label] = seen.get(label, 0) + 1
        if seen[label] <= per_label:
            out.append((label, doc))
    return out


@pytest.mark.parametrize("name", NAMES)
def test_captured_payloads_validate(captured: Captured, name: str) -> None:
    items = captured.items[name]
    if name in ("raw-sample", "homed-pose"):
        items = _sample(items)
    assert items, f"nothing captured for {name}"
    adapter: TypeAdapter[Any] = TypeAdapter(SPECS[name].model)
    for label, doc in items:
        errors = schema_errors(name, doc)
        assert not errors, f"{label}: {doc}\n" + "\n".join(errors)
        adapter.validate_python(doc)  # the pydantic model agrees with its schema


# --- the schemas are not vacuous ---------------------------------------------------------


def _without(doc: dict[str, Any], key: str) -> dict[str, Any]:
    out = copy.deepcopy(doc)
    del out[key]
    return out


def _with(doc: dict[str, Any], **changes: Any) -> dict[str, Any]:
    out = copy.deepcopy(doc)
    out.update(changes)
    return out


def test_schemas_reject_what_the_contract_forbids(captured: Captured) -> None:
    quat = next(doc for label, doc in captured.items["raw-sample"] if label == "raw orientation")
    mat = next(doc for label, doc in captured.items["raw-sample"] if label == "raw rotmat")
    assert not schema_errors("raw-sample", _with(quat, frame_id="extra fields are fine"))
    assert not schema_errors("raw-sample", _without(_without(quat, "stamp"), "seq"))
    assert schema_errors("raw-sample", _with(quat, rotmat=mat["rotmat"]))  # both
    assert schema_errors("raw-sample", _without(quat, "orientation"))  # neither
    assert schema_errors("raw-sample", _with(mat, rotmat=mat["rotmat"][:2]))  # 2x3
    assert schema_errors("raw-sample", _with(quat, orientation={"x": 0, "y": 0, "z": 0}))
    assert schema_errors("raw-sample", _with(quat, seq=-1))
    assert schema_errors("raw-sample", _with(quat, position=[0, 0, 0]))

    p1 = captured.first("command-reply", "teach P1")
    p3 = captured.first("command-reply", "teach P3")
    assert schema_errors("command-reply", _without(p3, "quality"))
    assert schema_errors("command-reply", _with(p1, point=3))
    assert schema_errors("command-reply", _with(p1, surprise=1))
    assert schema_errors("command-reply", _with(p1, ok=False))
    assert schema_errors("command-reply", _with(p1, tracker="../etc"))
    zero = captured.first("command-reply", "zero homed")
    assert schema_errors("command-reply", _without(zero, "p0"))

    err = captured.first("command-error", "teach busy")
    assert schema_errors("command-error", _with(err, error="oops"))
    assert schema_errors("command-error", _with(err, ok=True))

    status = captured.first("status", "status after errors")
    bare = _without(_without(status, "mavlink_out"), "mavlink_unrouted")
    assert not schema_errors("status", bare)
    assert schema_errors("status", _with(status, tracking="maybe"))
    assert schema_errors("status", _without(status, "samples"))
    assert schema_errors("status", _with(status, last_error={**status["last_error"], "at": "x"}))

    pose = captured.items["homed-pose"][-1][1]
    assert schema_errors("homed-pose", _with(pose, teach_point_order=4))
    assert schema_errors("homed-pose", _with(pose, zyx_deg=[0.0, 0.0]))

    calibration = captured.first("calibration", "file homed")
    assert schema_errors("calibration", _with(calibration, version=4))
    assert schema_errors("calibration", _without(calibration, "format"))

    fitted = captured.first("calibration", "file fitted")
    assert fitted["homing"]["method"] == "fitted"
    three_point = _with(fitted["homing"], method="three_point")
    assert schema_errors("calibration", _with(fitted, homing=three_point))
    fit = captured.first("command-reply", "fit")
    assert schema_errors("command-reply", _without(fit, "residuals_mm"))
    restored = captured.first("command-reply", "load revision")
    assert restored["revision"] == 1
    assert schema_errors("command-reply", _with(restored, revision=0))


def test_spec_examples_validate() -> None:
    """The JSON examples of contract §5 are valid (the homed pose with §9's frame_valid)."""
    raw = {
        "position": {"x": 0.1, "y": 0.2, "z": 0.3},
        "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
        "stamp": 1765700000.125,
        "seq": 17,
    }
    homed = {
        "tracker": "vive1",
        "seq": 17,
        "stamp": 1765700000.125,
        "frame": "homed",
        "position": {"x": 0.0, "y": 0.0, "z": 0.0},
        "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
        "rotmat": [[1, 0, 0], [0, 1, 0], [0, 0, 1]],
        "zyx_deg": [0.0, 0.0, 0.0],
        "home_done": True,
        "zero_done": False,
        "teach_point_order": 3,
        "waiting_for_avg": False,
        "frame_valid": True,
    }
    rotmat = {"position": raw["position"], "rotmat": [[1, 0, 0], [0, 1, 0], [0, 0, 1]]}
    assert not schema_errors("raw-sample", raw)
    assert not schema_errors("raw-sample", rotmat)
    assert not schema_errors("homed-pose", homed)
