"""Service settings: options over TRACKER_HOMING_* over the TOML file over the defaults; one
declaration per setting, the same default and bounds in serve --help, the environment, the
TOML file and the documented table; Zenoh configs from the one builder."""

from __future__ import annotations

import json
import re
import subprocess
from pathlib import Path
from typing import Any, Literal, get_args, get_origin

import pytest
import zenoh
from annotated_types import Ge, Gt, Le, Lt
from pydantic.fields import FieldInfo

from support.recipes import find_section
from support.service import CLI, ServiceProcess
from support.sessions import get_json_when_ready, open_session
from tracker_homing.contract.params import HomingParams
from tracker_homing.io.client import client_config
from tracker_homing.io.settings import (
    ServiceSettings,
    SettingsError,
    default_of,
    describe_default,
    describe_range,
    env_name,
    load_settings,
    option_flag,
)
from tracker_homing.io.zenoh_config import (
    ZenohConfigError,
    build_config,
    service_config,
    zenoh_error_text,
)

FIELDS = ServiceSettings.model_fields


@pytest.fixture(autouse=True)
def _no_settings_in_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    for name in FIELDS:
        monkeypatch.delenv(env_name(name), raising=False)


def _toml(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "tracker-homing.toml"
    path.write_text(text)
    return path


def _refusal(config_file: Path | None = None, **overrides: Any) -> list[str]:
    with pytest.raises(SettingsError) as caught:
        load_settings(config_file, **overrides)
    return caught.value.lines


def test_defaults_are_the_embedded_ones() -> None:
    settings = load_settings()
    assert settings.trackers == ["vive1"]
    assert settings.prefix == "tracker"
    assert settings.calibration_path == "calibration/{prefix}/{id}.json"
    params = settings.homing_params()
    assert type(params) is HomingParams
    assert (params.avg_samples, params.zero_after_home) == (100, False)
    assert (params.min_point_distance_m, params.min_axis_angle_deg) == (0.02, 5.0)
    assert (params.max_spread_mm, params.max_spread_deg, params.avg_timeout_s) == (5.0, 2.0, 10.0)


def test_the_homing_parameters_are_inherited_not_retyped() -> None:
    assert issubclass(ServiceSettings, HomingParams)
    for name, field in HomingParams.model_fields.items():
        mine = FIELDS[name]
        assert (mine.default, mine.metadata, mine.annotation) == (
            field.default,
            field.metadata,
            field.annotation,
        ), name


def test_options_beat_environment_beat_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    config = _toml(
        tmp_path,
        'trackers = ["filetracker"]\navg_samples = 10\nmax_spread_mm = 3.0\nprefix = "cell"\n',
    )
    monkeypatch.setenv("TRACKER_HOMING_AVG_SAMPLES", "20")
    monkeypatch.setenv("TRACKER_HOMING_TRACKERS", '["envtracker"]')
    settings = load_settings(config, trackers=["clitracker"])
    assert settings.trackers == ["clitracker"]  # option over environment
    assert settings.avg_samples == 20  # environment over file
    assert settings.max_spread_mm == 3.0 and settings.prefix == "cell"  # file over defaults


@pytest.mark.parametrize(
    ("overrides", "line"),
    [
        ({"trackers": ["a.b"]}, "--tracker: invalid tracker id 'a.b'"),
        ({"trackers": ["a", "a"]}, "--tracker: a tracker id is given twice"),
        ({"avg_samples": 0}, "--avg-samples: must be >= 1 (got 0)"),
        ({"avg_samples": "200000"}, "--avg-samples: must be <= 100000 (got 200000)"),
        ({"avg_samples": "many"}, "--avg-samples: must be a whole number (got many)"),
        ({"loss_timeout_s": 1e-6}, "--loss-timeout-s: must be >= 0.05 (got 1e-06)"),
        ({"mavlink_out_rate": 0.0}, "--mavlink-out-rate: must be >= 0.1 (got 0.0)"),
        ({"prefix": "a/*"}, "--prefix: invalid key prefix 'a/*'"),
        ({"mode": "clent"}, "--mode: must be one of 'peer', 'client' or 'router' (got clent)"),
        ({"connect": ["127.0.0.1:7447"]}, "--connect: endpoint '127.0.0.1:7447' names no "),
        ({"trackers": ["a", "b"], "calibration_path": "same.json"}, "calibration_path must "),
        ({"unknown_option": 1}, "unknown_option: is not a setting"),
        ({"ros2_inputs": ["/a/b"]}, "--ros2-input: invalid ROS 2 input '/a/b': expected TOPIC=ID"),
        ({"ros2_inputs": ["/a/1b=vive1"]}, "--ros2-input: invalid ROS 2 topic '/a/1b'"),
        ({"ros2_inputs": ["a=vive1", "/a=vive1"]}, "--ros2-input: ROS 2 input topic /a is given"),
        ({"ros2_inputs": ["/a=vive1"]}, "ros2_inputs need ros2 (--ros2)"),
        ({"ros2": True, "ros2_inputs": ["/a=vive2"]}, "ros2 input /a feeds tracker 'vive2', which"),
    ],
)
def test_invalid_settings_are_refused_in_one_sentence(overrides: dict[str, Any], line: str) -> None:
    [got] = _refusal(**overrides)
    assert got.startswith(line), got
    assert "pydantic" not in got and "Input should" not in got and "_Sources" not in got


def test_refusals_name_the_environment_variable_or_the_file_key(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("TRACKER_HOMING_LOSS_TIMEOUT_S", "0.000001")
    assert _refusal() == ["TRACKER_HOMING_LOSS_TIMEOUT_S: must be >= 0.05 (got 0.000001)"]
    monkeypatch.delenv("TRACKER_HOMING_LOSS_TIMEOUT_S")
    monkeypatch.setenv("TRACKER_HOMING_TRACKERS", "vive1")  # not JSON
    assert _refusal() == [
        'TRACKER_HOMING_TRACKERS: must be JSON, e.g. ["vive1", "vive2"] for a list'
    ]
    monkeypatch.delenv("TRACKER_HOMING_TRACKERS")
    config = _toml(tmp_path, "avg_samples = 0\ncolour = 'red'\n")
    assert _refusal(config) == [
        f"avg_samples in {config}: must be >= 1 (got 0)",
        f"colour in {config}: is not a setting (see tracker-homing serve --help)",
    ]
    config.write_text("avg_samples = [\n")
    [line] = _refusal(config)
    assert line.startswith(f"--config {config}: not valid TOML (")
    assert _refusal(tmp_path / "nope.toml") == [f"--config {tmp_path / 'nope.toml'}: no such file"]
    assert _refusal(tmp_path) == [f"--config {tmp_path}: not a file"]


# ---------------------------------------------------------------------- one declaration
def _plain(field: FieldInfo) -> Any:
    args = [a for a in get_args(field.annotation) if a is not type(None)]
    return (
        args[0]
        if get_origin(field.annotation) is not None and len(args) == 1
        else (field.annotation)
    )


def _bounds(field: FieldInfo) -> tuple[float | None, float | None, bool, bool]:
    """(low, high, low inclusive, high inclusive) read from the field's metadata."""
    low = high = None
    low_in = high_in = True
    for meta in field.metadata:
        if isinstance(meta, Ge):
            low = float(meta.ge)  # type: ignore[arg-type]
        elif isinstance(meta, Gt):
            low, low_in = float(meta.gt), False  # type: ignore[arg-type]
        elif isinstance(meta, Le):
            high = float(meta.le)  # type: ignore[arg-type]
        elif isinstance(meta, Lt):
            high, high_in = float(meta.lt), False  # type: ignore[arg-type]
    return low, high, low_in, high_in


NUMERIC = [n for n, f in FIELDS.items() if _plain(f) in (int, float)]
CHOICES = [n for n, f in FIELDS.items() if get_origin(_plain(f)) is Literal]


def test_every_duration_and_rate_setting_is_bounded() -> None:
    for name in NUMERIC:
        low, high, _, _ = _bounds(FIELDS[name])
        assert low is not None and high is not None, f"{name} has no bounds"
        assert low > 0.0 or name.endswith("_bytes") or name == "ros2_domain", name  # 0: a domain


def _inside_and_outside(name: str) -> tuple[list[str], list[str]]:
    field = FIELDS[name]
    low, high, low_in, high_in = _bounds(field)
    assert low is not None and high is not None
    whole = _plain(field) is int
    inside = [low if low_in else low * 1.5, high if high_in else high * 0.99]
    outside = [low - 1 if whole else (low if not low_in else low / 2), high * 2]
    text = (lambda v: str(int(v))) if whole else repr
    return [text(v) for v in inside], [text(v) for v in outside]


@pytest.mark.parametrize("name", NUMERIC)
def test_bounds_hold_alike_in_the_environment_and_the_file(
    name: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    assert getattr(load_settings(), name) == FIELDS[name].default
    inside, outside = _inside_and_outside(name)
    for value in inside:
        monkeypatch.setenv(env_name(name), value)
        assert getattr(load_settings(), name) == pytest.approx(float(value))
        monkeypatch.delenv(env_name(name))
        config = _toml(tmp_path, f"{name} = {value}\n")
        assert getattr(load_settings(config), name) == pytest.approx(float(value))
    for value in outside:
        monkeypatch.setenv(env_name(name), value)
        [line] = _refusal()
        assert line.startswith(f"{env_name(name)}: must be "), line
        monkeypatch.delenv(env_name(name))
        config = _toml(tmp_path, f"{name} = {value}\n")
        [line] = _refusal(config)
        assert line.startswith(f"{name} in {config}: must be "), line


@pytest.mark.parametrize("name", CHOICES)
def test_choices_hold_alike_in_the_environment_and_the_file(
    name: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    for choice in get_args(_plain(FIELDS[name])):
        monkeypatch.setenv(env_name(name), choice)
        assert getattr(load_settings(), name) == choice
        monkeypatch.delenv(env_name(name))
        assert getattr(load_settings(_toml(tmp_path, f'{name} = "{choice}"\n')), name) == choice
    monkeypatch.setenv(env_name(name), "bogus")
    [line] = _refusal()
    assert line.startswith(f"{env_name(name)}: must be one of "), line


def _help_blocks() -> dict[str, str]:
    """serve --help: flag -> its help text, whitespace collapsed."""
    done = subprocess.run(
        [*CLI, "serve", "--help"], capture_output=True, text=True, timeout=60, check=True
    )
    blocks: dict[str, str] = {}
    flag = None
    for line in done.stdout.splitlines():
        match = re.match(r"\s{2}(--[a-z0-9-]+)", line)
        if match:
            flag = match.group(1)
            blocks[flag] = line[match.end() :]
        elif flag is not None:
            blocks[flag] += " " + line
    return {f: " ".join(text.split()) for f, text in blocks.items()}


def _documented_table() -> dict[str, tuple[str, str]]:
    """The settings table of the documented Configuration: name -> (default, range)."""
    page, _ = find_section("Configuration")
    rows: dict[str, tuple[str, str]] = {}
    in_table = False
    for line in page.read_text(encoding="utf-8").splitlines():
        if line.startswith("| setting | default | range |"):
            in_table = True
            continue
        if in_table and not line.startswith("|"):
            break
        if in_table and not line.startswith("|---"):
            name, default, bounds = (c.strip() for c in line.strip("|").split("|")[:3])
            rows[name.strip("`")] = (default.strip("`"), "" if bounds == "—" else bounds)
    return rows


def test_every_setting_has_one_default_and_range_in_help_env_toml_and_docs() -> None:
    help_blocks = _help_blocks()
    table = _documented_table()
    assert set(table) == set(FIELDS), set(table) ^ set(FIELDS)
    for name, field in FIELDS.items():
        default, bounds = describe_default(field), describe_range(field)
        assert table[name] == (default, bounds), name
        text = help_blocks[option_flag(name)]
        if default not in ("none", "[]"):
            assert f"default {default}" in text, (name, text)
        if bounds:
            assert f"range {bounds}" in text, (name, text)
    # The embedded defaults are what the environment and a file default to.
    settings = load_settings()
    for name, field in FIELDS.items():
        assert getattr(settings, name) == default_of(field), name


def test_serve_reports_invalid_settings_and_a_missing_config(tmp_path: Path) -> None:
    bad = subprocess.run(
        [*CLI, "serve", "--avg-samples", "0"], capture_output=True, text=True, timeout=30
    )
    assert bad.returncode == 2
    assert bad.stderr == "tracker-homing: --avg-samples: must be >= 1 (got 0)\n"
    missing = subprocess.run(
        [*CLI, "serve", "--config", str(tmp_path / "nope.toml")],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert missing.returncode == 2 and "nope.toml: no such file" in missing.stderr


def test_serve_takes_its_trackers_and_prefix_from_the_config_file(tmp_path: Path) -> None:
    config = _toml(tmp_path, 'trackers = ["fromfile"]\nprefix = "cell7"\navg_samples = 7\n')
    with (
        ServiceProcess(tmp_path, ["--config", str(config)]) as service,
        open_session("client", connect=[service.endpoint]) as session,
    ):
        [(ok, status)] = get_json_when_ready(session, "cell7/fromfile/status")
    assert ok and status["tracker"] == "fromfile"
    assert status["parameters"]["avg_samples"] == 7


# ---------------------------------------------------------------------- Zenoh configs
def test_service_config_file_then_options(tmp_path: Path) -> None:
    path = tmp_path / "z.json5"
    path.write_text('{ mode: "client", connect: { endpoints: ["tcp/10.9.9.9:7447"] } }\n')
    config = service_config(None, [], ["tcp/127.0.0.1:7999"], path)
    assert json.loads(config.get_json("mode")) == "client"
    assert json.loads(config.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7999"]
    assert json.loads(config.get_json("connect/timeout_ms")) == -1  # clients wait for a router
    assert json.loads(config.get_json("connect/exit_on_failure")) is False
    embedded = service_config(None, [], [])
    assert json.loads(embedded.get_json("mode")) == "peer"
    assert json.loads(embedded.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(embedded.get_json("scouting/multicast/enabled")) is False


def test_the_service_never_connects_to_where_it_listens() -> None:
    own, router = "tcp/127.0.0.1:7500", "tcp/10.9.9.9:7447"
    config = service_config(None, [own], [own, router])
    assert json.loads(config.get_json("connect/endpoints")) == [router]
    default = service_config(None, [], ["tcp/127.0.0.1:7447"])  # the default listen endpoint
    assert json.loads(default.get_json("connect/endpoints")) == []


def test_client_config_fails_fast_without_a_peer() -> None:
    config = client_config(["tcp/127.0.0.1:1"], 0.2)
    assert json.loads(config.get_json("mode")) == "client"
    assert json.loads(config.get_json("connect/timeout_ms")) == 200
    with pytest.raises(zenoh.ZError):
        zenoh.open(config)


def test_build_config_keeps_a_files_endpoints_unless_told(tmp_path: Path) -> None:
    path = tmp_path / "z.json5"
    path.write_text('{ listen: { endpoints: ["tcp/127.0.0.1:7001"] } }\n')
    kept = build_config("peer", (), (), path)
    assert json.loads(kept.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7001"]
    replaced = build_config("peer", ["tcp/127.0.0.1:7002"], (), path)
    assert json.loads(replaced.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7002"]
    exact = build_config("peer")  # no file: exactly the endpoints given, here none
    assert json.loads(exact.get_json("listen/endpoints")) == []


@pytest.mark.parametrize(
    ("endpoint", "words"),
    [
        ("127.0.0.1:7447", "names no protocol; use tcp/HOST:PORT"),
        ("tcpp/127.0.0.1:7447", "unknown protocol 'tcpp'"),
        ("tcp/127.0.0.1", "use tcp/HOST:PORT with a port 0 … 65535"),
        ("tcp/127.0.0.1:99999", "use tcp/HOST:PORT with a port 0 … 65535"),
        ("tcp/127.0.0.1:٧٤٤٧", "use tcp/HOST:PORT with a port 0 … 65535"),  # not ASCII
        ("tcp/127.0.0.1:²", "use tcp/HOST:PORT with a port 0 … 65535"),
    ],
)
def test_bad_endpoints_are_one_sentence(endpoint: str, words: str) -> None:
    with pytest.raises(ZenohConfigError) as caught:
        build_config("client", (), [endpoint])
    message = str(caught.value)
    assert message.startswith(f"--connect: endpoint {endpoint!r}") and words in message, message
    assert ".rs:" not in message
    for good in ("tcp/localhost:7447", "tcp/[::1]:7447", "udp/10.0.0.1:7447#iface=eth0"):
        build_config("client", (), [good])


def test_bad_config_files_are_one_sentence_without_rust_paths(tmp_path: Path) -> None:
    wrong = tmp_path / "z.json5"
    wrong.write_text('{ mode: "clent" }')
    cases = {
        tmp_path / "missing.json5": "no such file",
        tmp_path: "not a file",
        tmp_path / "z.txt": "name a Zenoh config file ending in .json, .json5, .yaml, .yml",
        wrong: "not a valid Zenoh config (JSON error: unknown variant `clent`",
    }
    (tmp_path / "z.txt").write_text("{}")
    for path, words in cases.items():
        with pytest.raises(ZenohConfigError) as caught:
            build_config("client", (), (), path)
        assert str(caught.value).startswith(f"--zenoh-config {path}: {words}"), caught.value
        assert ".rs:" not in str(caught.value) and "cargo" not in str(caught.value)


def test_zenoh_error_text_strips_rust_source_locations() -> None:
    raw = (
        "Unable to connect to any of [Single(tcp/127.0.0.1:1)]. Timeout! at /root/.cargo/git/"
        "checkouts/zenoh-9c599d5ef3e0480e/cc83980/zenoh/src/net/runtime/orchestrator.rs:388."
    )
    assert zenoh_error_text(RuntimeError(raw)) == (
        "Unable to connect to any of [Single(tcp/127.0.0.1:1)]. Timeout!"
    )
