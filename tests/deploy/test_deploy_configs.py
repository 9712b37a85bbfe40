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


PUBLISHED = re.compile(
    r"^\$\{(?P<var>[A-Z_]+):-(?P<host>[^:}]+):(?P<port>\d+)\}:(?P<target>\d+)/(?P<proto>tcp|udp)$"
)


def _published(ports: list[str]) -> dict[str, tuple[str, str, str]]:
    """``{variable: (default host address, default host port, target/proto)}`` of a port list."""
    out = {}
    for text in ports:
        match = PUBLISHED.match(text)
        assert match, f"{text!r}: publish as ${{VAR:-127.0.0.1:PORT}}:PORT/PROTO"
        out[match["var"]] = (match["host"], match["port"], f"{match['target']}/{match['proto']}")
    return out


def test_compose_services_ports_volumes() -> None:
    compose = _compose("compose.yaml")
    services = compose["services"]
    assert set(services) == {"router", "service", "sim"}

    routr = services["router"]
    assert routr["image"] == f"eclipse/zenoh:{ZENOH_VERSION}"
    # published on the loopback interface by default; a variable opens or moves each one
    assert _published(routr["ports"]) == {
        "ZENOH_PUBLISH": ("127.0.0.1", "7447", "7447/tcp"),
        "REST_PUBLISH": ("127.0.0.1", "8000", "8000/tcp"),
    }
    assert routr["command"] == ["-c", "/etc/zenoh/router.json5"]
    assert "./zenoh/router.json5:/etc/zenoh/router.json5:ro" in routr["volumes"]

    service = services["service"]
    assert service["build"] == {
        "context": "..",
        "dockerfile": "deploy/Dockerfile",
        "args": {"PYTHON_DIGEST": "${PYTHON_DIGEST:-}"},
    }
    assert "router" in service["depends_on"]
    assert _published(service["ports"]) == {"MAVLINK_PUBLISH": ("127.0.0.1", "14550", "14550/udp")}
    assert "calibration:/var/lib/tracker-homing" in service["volumes"]
    assert "healthcheck" not in service, "the image's health check is the one"
    command = service["command"]
    assert command[0] == "serve"
    assert command[command.index("--zenoh-config") + 1] == "/etc/tracker-homing/service.json5"
    assert command[command.index("--mavlink-in") + 1] == "udpin:0.0.0.0:14550"
    assert command[command.index("--calibration-path") + 1].startswith("/var/lib/tracker-homing/")
    assert "calibration" in compose["volumes"]

    sim = services["sim"]
    assert sim["profiles"] == ["sim"]
    assert sim["image"] == service["image"]
    assert "build" not in sim and sim["pull_policy"] == "never", "one image, built by service"
    assert "volumes" not in sim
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
    # the service gets its own credentials only; its health check needs none
    assert overlay["service"] == {
        "volumes": ["./zenoh/secure/service.json5:/etc/tracker-homing/service.json5:ro"]
    }


def _dockerfile() -> str:
    # join continuation lines so that each instruction is one line
    return re.sub(r"\\\n\s*", " ", (DEPLOY / "Dockerfile").read_text())


def test_dockerfile_shape() -> None:
    raw = (DEPLOY / "Dockerfile").read_text()
    # a "# syntax=" parser directive makes every build fetch a frontend: offline builds fail
    assert not re.search(r"^#\s*syntax\s*=", raw, re.MULTILINE | re.IGNORECASE)
    text = _dockerfile()
    instructions = [line.strip() for line in text.splitlines() if line.strip()]
    instructions = [line for line in instructions if not line.startswith("#")]
    froms = [line for line in instructions if line.startswith("FROM")]
    assert froms == [
        "FROM ${PYTHON_IMAGE}${PYTHON_DIGEST:+@}${PYTHON_DIGEST} AS base",
        "FROM base AS build",
        "FROM base",
    ]
    assert "ARG PYTHON_IMAGE=python:3.11-slim" in instructions
    assert "ARG PYTHON_DIGEST=" in instructions
    assert any("pip wheel --no-deps --no-build-isolation" in line for line in instructions)

    # the runtime stage: the locked dependencies in a layer that depends on the lock alone,
    # then the project from the wheel, offline
    runtime = instructions[instructions.index("FROM base") :]
    layers = [" ".join(line.split()) for line in runtime if line.startswith(("RUN", "COPY"))]
    assert layers[1] == "COPY deploy/requirements.lock /etc/tracker-homing/requirements.lock"
    assert layers[2] == (
        "RUN pip install --require-hashes --only-binary :all: --no-deps "
        "-r /etc/tracker-homing/requirements.lock"
    )
    assert layers[0].startswith("RUN groupadd"), "only the user comes before the dependencies"
    assert "--no-index --no-deps /wheels/tracker_homing-*.whl && pip check" in layers[-1]

    users = [line.split()[1] for line in instructions if line.startswith("USER")]
    assert users and users[-1] not in {"root", "0"}
    assert not [line for line in instructions if line.startswith("VOLUME")], "no anonymous volumes"

    [health] = [line for line in instructions if line.startswith("HEALTHCHECK")]
    command = json.loads(health.split(" CMD ", 1)[1])
    assert command == [
        "python",
        "-m",
        "tracker_homing.cli.health",
        "--file",
        "/run/tracker-homing/health.json",
    ]
    assert "ENV TRACKER_HOMING_HEALTH_FILE=/run/tracker-homing/health.json" in instructions
    assert "vive1" not in health

    [entrypoint] = [line for line in instructions if line.startswith("ENTRYPOINT")]
    assert json.loads(entrypoint.removeprefix("ENTRYPOINT")) == ["tracker-homing"]
    [cmd] = [line for line in instructions if line.startswith("CMD")]
    args = json.loads(cmd.removeprefix("CMD"))
    assert args[:3] == ["serve", "--zenoh-config", "/etc/tracker-homing/service.json5"]
    # the compose file runs the same command as the image
    assert _compose("compose.yaml")["services"]["service"]["command"] == args

    ignored = (DEPLOY / "Dockerfile.dockerignore").read_text().splitlines()
    for line in instructions:
        if line.startswith("COPY") and "--from" not in line:
            for source in line.split()[1:-1]:
                assert (REPO / source).exists(), f"COPY source {source} missing"
                assert any(
                    source.rstrip("/") == rule[1:].rstrip("/")
                    or source.startswith(rule[1:].rstrip("/") + "/")
                    for rule in ignored
                    if rule.startswith("!")
                ), f"{source} is not let into the build context"


def test_lock_targets_the_image_python() -> None:
    # deploy/lock.py compiles the locks for the interpreter of the Dockerfile's base image
    text = (DEPLOY / "lock.py").read_text()
    assert 'TARGET_PYTHON = "3.11"' in text
    assert "ARG PYTHON_IMAGE=python:3.11-slim" in _dockerfile()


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
