"""Every file under deploy/ parses, and the pieces agree with each other.

JSON5 configs are loaded by zenoh itself (it rejects unknown fields), compose files by PyYAML;
the open router/service/operator configs are then run as real sessions.
"""

from __future__ import annotations

import importlib.metadata
import json
import re
from pathlib import Path
from typing import Any

import pytest
import yaml
import zenoh

from support.deploy import (
    CREDENTIALS,
    DEPLOY,
    REPO,
    SECURE_DIR,
    ZENOH_DIR,
    Inbox,
    client_config,
    router,
)
from support.sessions import wait_until

JSON5_FILES = sorted(ZENOH_DIR.rglob("*.json5"))
ZENOH_VERSION = importlib.metadata.version("eclipse-zenoh")
CLIENT_ROLES = ("service", "operator", "viewer", "feed")


TOP_LEVEL_KEYS = (
    "mode",
    "connect",
    "listen",
    "scouting",
    "queries_default_timeout",
    "transport",
    "adminspace",
    "access_control",
    "low_pass_filter",
    "plugins",
)


def _load(path: Path) -> dict[str, Any]:
    """The config as zenoh sees it (defaults filled in) for the sections tested here."""
    config = zenoh.Config.from_file(str(path))
    return {key: json.loads(config.get_json(key)) for key in TOP_LEVEL_KEYS}


def _compose(name: str) -> dict[str, Any]:
    data: dict[str, Any] = yaml.safe_load((DEPLOY / name).read_text())
    return data


def test_every_json5_config_is_loaded_by_zenoh() -> None:
    names = {str(p.relative_to(ZENOH_DIR)) for p in JSON5_FILES}
    expected = {"router.json5", "service.json5", "operator.json5"}
    expected |= {"secure/router.json5"} | {f"secure/{r}.json5" for r in CLIENT_ROLES}
    assert expected <= names
    for path in JSON5_FILES:
        assert _load(path)["mode"] in {"router", "client"}, path


def test_zenoh_rejects_a_broken_config(tmp_path: Path) -> None:
    # the loading test above is meaningful: zenoh does refuse unknown fields
    bad = tmp_path / "bad.json5"
    bad.write_text('{ mode: "client", acces_control: { enabled: true } }')
    with pytest.raises(zenoh.ZError):
        zenoh.Config.from_file(str(bad))


def test_open_configs_shape() -> None:
    router_cfg = _load(ZENOH_DIR / "router.json5")
    assert router_cfg["mode"] == "router"
    assert router_cfg["listen"]["endpoints"] == ["tcp/0.0.0.0:7447"]
    assert router_cfg["scouting"]["multicast"]["enabled"] is False
    assert router_cfg["plugins"]["rest"]["http_port"] == 8000
    assert router_cfg["queries_default_timeout"] >= 10_000

    service_cfg = _load(ZENOH_DIR / "service.json5")
    assert service_cfg["mode"] == "client"
    assert service_cfg["connect"]["endpoints"] == ["tcp/router:7447"]
    assert service_cfg["connect"]["timeout_ms"] == -1
    assert service_cfg["scouting"]["multicast"]["enabled"] is False

    operator_cfg = _load(ZENOH_DIR / "operator.json5")
    assert operator_cfg["mode"] == "client"
    assert operator_cfg["connect"]["endpoints"] == ["tcp/127.0.0.1:7447"]


def _credentials() -> dict[str, str]:
    pairs = {}
    for line in CREDENTIALS.read_text().splitlines():
        if line.strip():
            user, _, password = line.partition(":")
            pairs[user] = password
    return pairs


def test_secure_configs_shape() -> None:
    secure = _load(SECURE_DIR / "router.json5")
    assert secure["mode"] == "router"
    assert secure["scouting"]["multicast"]["enabled"] is False
    assert "rest" not in (secure.get("plugins") or {}), "no unauthenticated HTTP door"
    acl = secure["access_control"]
    assert acl["enabled"] is True
    assert acl["default_permission"] == "deny"
    assert secure["transport"]["auth"]["usrpwd"]["dictionary_file"] == (
        "/etc/zenoh/credentials.txt"
    )
    subjects = {s["id"]: s["usernames"] for s in acl["subjects"]}
    assert subjects == {role: [role] for role in CLIENT_ROLES}

    credentials = _credentials()
    assert set(credentials) == set(CLIENT_ROLES)
    for role in CLIENT_ROLES:
        usrpwd = _load(SECURE_DIR / f"{role}.json5")["transport"]["auth"]["usrpwd"]
        assert usrpwd["user"] == role
        assert usrpwd["password"] == credentials[role]
        assert "EXAMPLE-ONLY" in usrpwd["password"], "example passwords must say so"


def test_compose_services_ports_volumes() -> None:
    compose = _compose("compose.yaml")
    services = compose["services"]
    assert set(services) == {"router", "service", "sim"}

    routr = services["router"]
    assert routr["image"] == f"eclipse/zenoh:{ZENOH_VERSION}"
    assert {"7447:7447/tcp", "8000:8000/tcp"} <= set(routr["ports"])
    assert routr["command"] == ["-c", "/etc/zenoh/router.json5"]
    assert "./zenoh/router.json5:/etc/zenoh/router.json5:ro" in routr["volumes"]

    service = services["service"]
    assert service["build"] == {"context": "..", "dockerfile": "deploy/Dockerfile"}
    assert "router" in service["depends_on"]
    assert "14550:14550/udp" in service["ports"]
    assert "calibration:/var/lib/tracker-homing" in service["volumes"]
    command = service["command"]
    assert command[0] == "serve"
    assert command[command.index("--zenoh-config") + 1] == "/etc/tracker-homing/service.json5"
    assert command[command.index("--mavlink-in") + 1] == "udpin:0.0.0.0:14550"
    assert command[command.index("--calibration-path") + 1].startswith("/var/lib/tracker-homing/")
    assert "calibration" in compose["volumes"]

    sim = services["sim"]
    assert sim["profiles"] == ["sim"]
    assert sim["image"] == service["image"]
    assert sim["command"][0] == "sim"
    assert "tcp/router:7447" in sim["command"]


def test_compose_bind_mounts_exist() -> None:
    for name in ("compose.yaml", "compose.secure.yaml"):
        for svc in _compose(name)["services"].values():
            for volume in svc.get("volumes", []):
                source = volume.split(":", 1)[0]
                if source.startswith("."):
                    assert (DEPLOY / source).is_file(), f"{name}: {source} missing"


def test_router_image_matches_pinned_python_package() -> None:
    pyproject = (REPO / "pyproject.toml").read_text()
    assert f'"eclipse-zenoh=={ZENOH_VERSION}"' in pyproject
    assert _compose("compose.yaml")["services"]["router"]["image"].endswith(f":{ZENOH_VERSION}")


def test_secure_overlay_points_at_secure_configs() -> None:
    overlay = _compose("compose.secure.yaml")["services"]
    assert "./zenoh/secure/router.json5:/etc/zenoh/router.json5:ro" in overlay["router"]["volumes"]
    assert any(
        v.startswith("./zenoh/secure/credentials.txt:") for v in overlay["router"]["volumes"]
    )
    assert (
        "./zenoh/secure/service.json5:/etc/tracker-homing/service.json5:ro"
        in overlay["service"]["volumes"]
    )


def _dockerfile() -> str:
    # join continuation lines so that each instruction is one line
    return re.sub(r"\\\n\s*", " ", (DEPLOY / "Dockerfile").read_text())


def test_dockerfile_shape() -> None:
    text = _dockerfile()
    instructions = [line.strip() for line in text.splitlines() if line.strip()]
    instructions = [line for line in instructions if not line.startswith("#")]
    froms = [line for line in instructions if line.startswith("FROM")]
    assert len(froms) == 2, "multi-stage: build stage + runtime stage"
    assert "ARG PYTHON_IMAGE=python:3.11-slim" in instructions
    assert any("pip wheel" in line for line in instructions)
    assert any("--no-index" in line and "tracker-homing" in line for line in instructions)

    users = [line.split()[1] for line in instructions if line.startswith("USER")]
    assert users and users[-1] not in {"root", "0"}
    assert 'VOLUME ["/var/lib/tracker-homing"]' in instructions

    [health] = [line for line in instructions if line.startswith("HEALTHCHECK")]
    assert "tracker-homing status" in health
    assert "--timeout 2" in health

    [entrypoint] = [line for line in instructions if line.startswith("ENTRYPOINT")]
    assert json.loads(entrypoint.removeprefix("ENTRYPOINT")) == ["tracker-homing"]
    [cmd] = [line for line in instructions if line.startswith("CMD")]
    args = json.loads(cmd.removeprefix("CMD"))
    assert args[:3] == ["serve", "--zenoh-config", "/etc/tracker-homing/service.json5"]
    # the compose file runs the same command as the image
    assert _compose("compose.yaml")["services"]["service"]["command"] == args

    for line in instructions:
        if line.startswith("COPY") and "--from" not in line:
            for source in line.split()[1:-1]:
                assert (REPO / source).exists(), f"COPY source {source} missing"


def test_open_router_and_client_configs_carry_data() -> None:
    """Run router.json5 as a router and service/operator.json5 as its clients (endpoints moved)."""
    with router(ZENOH_DIR / "router.json5") as proc:
        service_cfg = client_config(ZENOH_DIR / "service.json5", proc.endpoint)
        operator_cfg = client_config(ZENOH_DIR / "operator.json5", proc.endpoint)
        inbox = Inbox()
        with zenoh.open(service_cfg) as service, zenoh.open(operator_cfg) as operator:
            queryable = service.declare_queryable(
                "tracker/*/status", lambda q: q.reply(q.key_expr, '{"ok": true}')
            )
            sub = operator.declare_subscriber("tracker/**", inbox.on_sample)
            pub = service.declare_publisher("tracker/open/homed")
            try:
                assert wait_until(lambda: pub.matching_status.matching)
                pub.put("pose")
                assert inbox.wait_for("pose")
                replies = [r.ok.payload.to_string() for r in operator.get("tracker/open/status")]
                assert replies == ['{"ok": true}']
            finally:
                pub.undeclare()
                sub.undeclare()
                queryable.undeclare()
