"""Service settings: options over TRACKER_HOMING_* over the TOML file over the defaults."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest
import zenoh
from pydantic import ValidationError

from support.service import CLI, ServiceProcess
from support.sessions import get_json_when_ready, open_session
from tracker_homing.io.settings import ServiceSettings, load_settings
from tracker_homing.io.zenoh_config import client_config, service_config


def _toml(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "tracker-homing.toml"
    path.write_text(text)
    return path


def test_defaults_are_the_embedded_ones(monkeypatch: pytest.MonkeyPatch) -> None:
    for name in ServiceSettings.model_fields:
        monkeypatch.delenv(f"TRACKER_HOMING_{name.upper()}", raising=False)
    settings = load_settings()
    assert settings.trackers == ["vive1"]
    assert settings.prefix == "tracker"
    assert settings.calibration_path == "calibration/{prefix}/{id}.json"
    params = settings.homing_params()
    assert (params.avg_samples, params.zero_after_home) == (100, False)
    assert (params.min_point_distance_m, params.min_axis_angle_deg) == (0.02, 5.0)
    assert (params.max_spread_mm, params.max_spread_deg, params.avg_timeout_s) == (5.0, 2.0, 10.0)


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
    "overrides",
    [
        {"trackers": ["a.b"]},
        {"trackers": ["a", "a"]},
        {"avg_samples": 0},
        {"prefix": "a/*"},
        {"trackers": ["a", "b"], "calibration_path": "same.json"},
        {"unknown_option": 1},
    ],
)
def test_invalid_settings_are_refused(overrides: dict[str, object]) -> None:
    with pytest.raises(ValidationError):
        load_settings(None, **overrides)


def test_serve_reports_invalid_settings_and_a_missing_config(tmp_path: Path) -> None:
    bad = subprocess.run(
        [*CLI, "serve", "--avg-samples", "0"], capture_output=True, text=True, timeout=30
    )
    assert bad.returncode == 2 and "avg_samples" in bad.stderr
    missing = subprocess.run(
        [*CLI, "serve", "--config", str(tmp_path / "nope.toml")],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert missing.returncode == 2 and "nope.toml" in missing.stderr


def test_serve_takes_its_trackers_and_prefix_from_the_config_file(tmp_path: Path) -> None:
    config = _toml(tmp_path, 'trackers = ["fromfile"]\nprefix = "cell7"\navg_samples = 7\n')
    with (
        ServiceProcess(tmp_path, ["--config", str(config)]) as service,
        open_session("client", connect=[service.endpoint]) as session,
    ):
        [(ok, status)] = get_json_when_ready(session, "cell7/fromfile/status")
    assert ok and status["tracker"] == "fromfile"
    assert status["parameters"]["avg_samples"] == 7


def test_service_config_file_then_options(tmp_path: Path) -> None:
    path = tmp_path / "z.json5"
    path.write_text('{ mode: "client", connect: { endpoints: ["tcp/10.9.9.9:7447"] } }\n')
    config = service_config(None, [], ["tcp/127.0.0.1:7999"], path)
    assert json.loads(config.get_json("mode")) == "client"
    assert json.loads(config.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7999"]
    assert json.loads(config.get_json("connect/timeout_ms")) == -1  # clients wait for a router
    embedded = service_config(None, [], [])
    assert json.loads(embedded.get_json("mode")) == "peer"
    assert json.loads(embedded.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(embedded.get_json("scouting/multicast/enabled")) is False


def test_client_config_fails_fast_without_a_peer() -> None:
    config = client_config(["tcp/127.0.0.1:1"], 0.2)
    with pytest.raises(zenoh.ZError):
        zenoh.open(config)
