"""Service configuration: command-line options over ``TRACKER_HOMING_*`` environment
variables over a TOML config file over the defaults (pydantic-settings).

:class:`ServiceSettings` is the one declaration of every ``serve`` setting: the homing
parameters come from :class:`~tracker_homing.contract.params.HomingParams` (inherited, not
retyped), the service's own settings are declared here with their bounds. The ``serve``
flags, their help, the environment names and the TOML keys are all derived from these
fields; a bad value from any source becomes one sentence naming that source.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Annotated, Any, Literal, NamedTuple

from annotated_types import Ge, Gt, Le, Lt
from pydantic import Field, ValidationError, field_validator, model_validator
from pydantic.fields import FieldInfo
from pydantic_core import ErrorDetails, PydanticUndefined
from pydantic_settings import (
    BaseSettings,
    EnvSettingsSource,
    PydanticBaseSettingsSource,
    SettingsConfigDict,
    TomlConfigSettingsSource,
)
from pydantic_settings import SettingsError as PydanticSettingsError

from ..contract.keys import DEFAULT_PREFIX, DEFAULT_TRACKER, check_prefix, check_tracker_id
from ..contract.params import HomingParams
from ..wire.mavlink_codec import Convention, OutFrame
from .mavlink_udp import DEFAULT_OUT_RATE_HZ
from .zenoh_config import Mode, ZenohConfigError, check_endpoint

ENV_PREFIX = "TRACKER_HOMING_"
_ROS_TOKEN = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")  # a token of a ROS topic name
_FRAME_ID = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_./-]*")  # tf2 refuses a leading /


class CliOption(NamedTuple):
    """How a setting reads on the ``serve`` command line, where the default would not do:
    its ``metavar``, and its ``flag`` when that is not ``--`` + its name with dashes."""

    metavar: str
    flag: str | None = None


class ServiceSettings(HomingParams, BaseSettings):
    """Everything `tracker-homing serve` can be told: the homing parameters and these."""

    model_config = SettingsConfigDict(env_prefix=ENV_PREFIX, extra="forbid")

    trackers: Annotated[list[str], CliOption("ID", "--tracker")] = Field(
        default_factory=lambda: [DEFAULT_TRACKER],
        min_length=1,
        max_length=1000,
        description="tracker id served (repeatable: one process serves several trackers)",
    )
    prefix: str = Field(DEFAULT_PREFIX, description="key prefix: keys are {prefix}/{id}/...")
    mode: Mode | None = Field(None, description="Zenoh mode; peer unless --zenoh-config says")
    listen: Annotated[list[str], CliOption("ENDPOINT")] = Field(
        default_factory=list,
        description="endpoint to listen on (repeatable); peer and router default "
        "tcp/127.0.0.1:7447 without --zenoh-config",
    )
    connect: Annotated[list[str], CliOption("ENDPOINT")] = Field(
        default_factory=list, description="endpoint to connect to, e.g. a router (repeatable)"
    )
    zenoh_config: Path | None = Field(
        None, description="Zenoh JSON5 config file (e.g. credentials); options override it"
    )
    calibration_path: Annotated[str, CliOption("TEMPLATE")] = Field(
        "calibration/{prefix}/{id}.json",
        description="calibration file; {prefix} and {id} are substituted; a relative path "
        "is taken from the working folder (the log at start gives the absolute one)",
    )
    loss_timeout_s: float = Field(
        0.5, ge=0.05, le=3600.0, description="no sample for this long: tracking is lost [s]"
    )
    max_payload_bytes: int = Field(
        65_536, ge=256, le=16 * 1024 * 1024, description="larger raw payloads are refused [bytes]"
    )
    homed_congestion: Literal["drop", "block"] = Field(
        "drop", description="congestion control of the homed publisher"
    )
    mavlink_in: Annotated[str | None, CliOption("udpin:HOST:PORT")] = Field(
        None, description="receive VISION_POSITION_ESTIMATE on udpin:HOST:PORT"
    )
    mavlink_convention: Convention = Field(
        "rexygen", description="meaning of the MAVLink input fields"
    )
    mavlink_trackers: Annotated[list[str], CliOption("SYSID:COMPID=ID", "--mavlink-tracker")] = (
        Field(default_factory=list, description="MAVLink sender to tracker id (repeatable)")
    )
    mavlink_out: Annotated[str | None, CliOption("udpout:HOST:PORT")] = Field(
        None, description="send the homed pose to an autopilot at udpout:HOST:PORT"
    )
    mavlink_out_frame: OutFrame = Field("enu-to-ned", description="frame of the MAVLink output")
    mavlink_out_rate: float = Field(
        DEFAULT_OUT_RATE_HZ, ge=0.1, le=1000.0, description="MAVLink output at most this often [Hz]"
    )
    mavlink_out_tracker: Annotated[str | None, CliOption("ID")] = Field(
        None, description="the tracker sent over MAVLink; default the first --tracker"
    )
    health_file: Annotated[Path | None, CliOption("FILE")] = Field(
        None, description="a health file rewritten every second while serving"
    )
    reference_tracker: Annotated[str | None, CliOption("ID")] = Field(
        None, description="a served tracker fixed to the cell that watches the base frame"
    )
    reference_mode: Literal["watch", "compensate"] = Field(
        "watch", description="watch: report a moved base frame; compensate: correct for it"
    )
    ros2: bool = Field(
        False, description="also serve the trackers as the ROS 2 node /tracker_homing"
    )
    ros2_read_only: bool = Field(
        False, description="with ros2: publish the topics but offer no Trigger services"
    )
    ros2_domain: Annotated[int | None, CliOption("ID")] = Field(
        None, ge=0, le=232, description="ROS domain id; default ROS_DOMAIN_ID, else 0"
    )
    ros2_frame: Annotated[str, CliOption("FRAME")] = Field(
        "cell", max_length=128, description="ROS frame id of homed poses ({id}: the tracker id)"
    )
    ros2_base_frame: Annotated[str, CliOption("FRAME")] = Field(
        "tracker_base",
        max_length=128,
        description="ROS frame id of raw poses, the taught frame's parent ({id}: the tracker id)",
    )
    ros2_inputs: Annotated[list[str], CliOption("TOPIC=ID", "--ros2-input")] = Field(
        default_factory=list,
        description="a geometry_msgs/PoseStamped topic as the raw feed of tracker ID (repeatable)",
    )

    @field_validator("trackers")
    @classmethod
    def _valid_trackers(cls, trackers: list[str]) -> list[str]:
        for tracker in trackers:
            check_tracker_id(tracker)
        if len(set(trackers)) != len(trackers):
            raise ValueError("a tracker id is given twice")
        return trackers

    @field_validator("prefix")
    @classmethod
    def _valid_prefix(cls, prefix: str) -> str:
        return check_prefix(prefix)

    @field_validator("listen", "connect")
    @classmethod
    def _valid_endpoints(cls, endpoints: list[str]) -> list[str]:
        for endpoint in endpoints:
            try:
                check_endpoint(endpoint)
            except ZenohConfigError as exc:
                raise ValueError(str(exc)) from None
        return endpoints

    @field_validator("ros2_inputs")
    @classmethod
    def _valid_ros2_inputs(cls, specs: list[str]) -> list[str]:
        parse_ros2_inputs(specs)
        return specs

    @model_validator(mode="after")
    def _ros2_inputs_are_served(self) -> ServiceSettings:
        inputs = parse_ros2_inputs(self.ros2_inputs)
        if inputs and not self.ros2:
            raise ValueError(
                "ros2_inputs need ros2 (--ros2): the ROS 2 node subscribes to the input topics"
            )
        for topic, tracker in inputs.items():
            if tracker not in self.trackers:
                raise ValueError(
                    f"ros2 input {topic} feeds tracker {tracker!r}, which this service does not "
                    f"serve (it serves {', '.join(self.trackers)})"
                )
        if len(set(inputs.values())) != len(inputs):
            raise ValueError("a tracker is fed by two ROS 2 input topics")
        return self

    @model_validator(mode="after")
    def _reference_is_served(self) -> ServiceSettings:
        ref = self.reference_tracker
        if ref is not None and ref not in self.trackers:
            raise ValueError(
                f"reference_tracker {ref!r} must be one of the served trackers "
                f"({', '.join(self.trackers)}); serve it with --tracker {ref}"
            )
        if ref is not None and len(self.trackers) < 2:
            raise ValueError("a reference tracker watches other trackers: serve at least two")
        return self

    @model_validator(mode="after")
    def _one_file_per_tracker(self) -> ServiceSettings:
        if len(self.trackers) > 1 and "{id}" not in self.calibration_path:
            raise ValueError(
                "calibration_path must contain {id} when serving several trackers "
                f"(got {self.calibration_path!r})"
            )
        return self

    @model_validator(mode="after")
    def _ros2_names(self) -> ServiceSettings:
        if not self.ros2:
            if self.ros2_read_only:
                raise ValueError("ros2_read_only is a setting of the ROS 2 node: add ros2")
            return self
        self.ros_domain()  # a bad ROS_DOMAIN_ID is refused with the settings
        for tracker in self.trackers:
            if not _ROS_TOKEN.fullmatch(tracker):
                raise ValueError(
                    f"with ros2, tracker id {tracker!r} is part of ROS topic names: use only "
                    "A-Z a-z 0-9 _, not starting with a digit"
                )
            frames = (
                self.ros2_frame.replace("{id}", tracker),
                self.ros2_base_frame.replace("{id}", tracker),
            )
            for frame in frames:
                if not _FRAME_ID.fullmatch(frame):
                    raise ValueError(
                        f"invalid ROS frame id {frame[:80]!r}: use A-Z a-z 0-9 _ - . /, "
                        "not starting with /"
                    )
            if len({*frames, tracker}) < 3:
                raise ValueError(
                    f"ros2_frame, ros2_base_frame and the tracker id {tracker!r} must be three "
                    "different frame ids"
                )
        return self

    def ros_domain(self) -> int:
        """The ROS domain id: ``ros2_domain``, else ``ROS_DOMAIN_ID``, else 0."""
        if self.ros2_domain is not None:
            return self.ros2_domain
        return ros_domain_id(os.environ.get("ROS_DOMAIN_ID", ""))

    def homing_params(self) -> HomingParams:
        """The homing parameters (contract §2) of these settings."""
        return HomingParams.model_validate(self.model_dump(include=set(HomingParams.model_fields)))


# ---------------------------------------------------------------------- derived names
def option_flag(name: str) -> str:
    """The ``serve`` flag of setting ``name`` (``avg_samples`` -> ``--avg-samples``)."""
    for meta in ServiceSettings.model_fields[name].metadata:
        if isinstance(meta, CliOption) and meta.flag is not None:
            return meta.flag
    return "--" + name.replace("_", "-")


def env_name(name: str) -> str:
    """The environment variable of setting ``name`` (``TRACKER_HOMING_AVG_SAMPLES``)."""
    return ENV_PREFIX + name.upper()


ENDPOINT_LISTS = ("listen", "connect")
"""The settings whose environment variable may also be one endpoint rather than a JSON list."""


def endpoints_of_variable(text: str) -> Any:
    """The value of an endpoint-list variable (``TRACKER_HOMING_CONNECT``): a JSON list, or
    one endpoint (``tcp/127.0.0.1:7447``, which is not JSON). ValueError for bad JSON."""
    if text.lstrip().startswith("["):
        return json.loads(text)
    return [text.strip()]


class _EnvironmentSource(EnvSettingsSource):
    """``TRACKER_HOMING_*`` as pydantic-settings reads it, and one endpoint for a list."""

    def decode_complex_value(self, field_name: str, field: FieldInfo, value: Any) -> Any:
        if field_name in ENDPOINT_LISTS and isinstance(value, str):
            return endpoints_of_variable(value)
        return super().decode_complex_value(field_name, field, value)


def _number(value: object) -> str:
    return f"{value:g}" if isinstance(value, float) else str(value)


def default_of(field: FieldInfo) -> Any:
    """The default value of a settings field (its factory called)."""
    if field.default_factory is not None:
        return field.default_factory()  # type: ignore[call-arg]
    return None if field.default is PydanticUndefined else field.default


def describe_default(field: FieldInfo) -> str:
    """The default as ``serve --help`` and docs/configuration.md show it (TOML spelling)."""
    value = default_of(field)
    if value is None:
        return "none"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, list):
        return "[" + ", ".join(f'"{v}"' for v in value) + "]"
    return _number(value)


def describe_range(field: FieldInfo) -> str:
    """The numeric bounds, e.g. ``1 … 100000`` or ``> 0``; empty when there are none."""
    low = high = ""
    for meta in field.metadata:
        if isinstance(meta, Ge):
            low = _number(meta.ge)
        elif isinstance(meta, Gt):
            low = f"> {_number(meta.gt)}"
        elif isinstance(meta, Le):
            high = _number(meta.le)
        elif isinstance(meta, Lt):
            high = f"< {_number(meta.lt)}"
    if low and high and not low.startswith(">") and not high.startswith("<"):
        return f"{low} … {high}"
    return ", ".join(
        part
        for part in (
            low if low.startswith(">") or not low else f">= {low}",
            high if high.startswith("<") or not high else f"<= {high}",
        )
        if part
    )


# ---------------------------------------------------------------------- loading
class SettingsError(ValueError):
    """Settings that cannot be used; ``lines`` are sentences naming the bad inputs."""

    def __init__(self, lines: list[str]) -> None:
        super().__init__("; ".join(lines))
        self.lines = lines


_BOUND_WORDS = {
    "greater_than": ("gt", ">"),
    "greater_than_equal": ("ge", ">="),
    "less_than": ("lt", "<"),
    "less_than_equal": ("le", "<="),
}
_KIND_WORDS = {
    "int_parsing": "must be a whole number",
    "int_type": "must be a whole number",
    "int_from_float": "must be a whole number",
    "float_parsing": "must be a number",
    "float_type": "must be a number",
    "finite_number": "must be a finite number",
    "bool_parsing": "must be true or false",
    "bool_type": "must be true or false",
    "string_type": "must be text",
    "list_type": "must be a list",
    "path_type": "must be a file name",
    "extra_forbidden": "is not a setting (see tracker-homing serve --help)",
}


def _sentence(error: ErrorDetails) -> str:
    kind, ctx = error["type"], error.get("ctx") or {}
    if kind in _BOUND_WORDS:
        key, word = _BOUND_WORDS[kind]
        return f"must be {word} {_number(ctx[key])}"
    if kind == "literal_error":
        return f"must be one of {ctx['expected']}"
    if kind == "too_short":
        return f"needs at least {ctx['min_length']} value(s)"
    if kind == "too_long":
        return f"takes at most {ctx['max_length']} values"
    if kind == "value_error":
        return str(ctx.get("error", error["msg"]))
    return _KIND_WORDS.get(kind, error["msg"][:1].lower() + error["msg"][1:])


def _shown(value: object) -> str:
    text = value if isinstance(value, str) else repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _env_set(name: str) -> bool:
    wanted = env_name(name)
    return any(key.upper() == wanted for key in os.environ)


def source_of(name: str, overrides: Mapping[str, Any], config_file: Path | None) -> str:
    """Where setting ``name`` came from, as a message names it: its flag (in ``overrides``),
    its environment variable, or its key in ``config_file``."""
    if name in overrides:
        return option_flag(name)
    if _env_set(name):
        return env_name(name)
    return name if config_file is None else f"{name} in {config_file}"


def _describe(
    exc: ValidationError,
    overrides: Mapping[str, Any],
    config_file: Path | None,
    file_data: Mapping[str, Any],
) -> list[str]:
    lines: list[str] = []
    for error in exc.errors():
        name = str(error["loc"][0]) if error["loc"] else ""
        sentence = _sentence(error)
        if not name:
            lines.append(sentence)
            continue
        if name in overrides:
            where = option_flag(name) if name in ServiceSettings.model_fields else name
        elif name in ServiceSettings.model_fields and _env_set(name):
            where = env_name(name)
        elif name in file_data:
            where = f"{name} in {config_file}"
        else:
            where = name
        got = "" if error["type"] in ("value_error", "extra_forbidden") else error["input"]
        lines.append(f"{where}: {sentence}" + (f" (got {_shown(got)})" if got != "" else ""))
    return lines


def _file_source(config_file: Path) -> TomlConfigSettingsSource:
    if not config_file.exists():
        raise SettingsError([f"--config {config_file}: no such file"])
    if not config_file.is_file():
        raise SettingsError([f"--config {config_file}: not a file"])
    try:
        return TomlConfigSettingsSource(ServiceSettings, toml_file=config_file)
    except OSError as exc:
        raise SettingsError([f"--config {config_file}: cannot read it ({exc})"]) from None
    except ValueError as exc:  # tomllib.TOMLDecodeError, UnicodeDecodeError
        raise SettingsError([f"--config {config_file}: not valid TOML ({exc})"]) from None


def parse_ros2_inputs(specs: Iterable[str]) -> dict[str, str]:
    """``{fully qualified topic: tracker id}`` from ``TOPIC=ID`` strings.

    A topic is ``/``-separated tokens of A-Z a-z 0-9 _ (none starting with a digit); a relative
    one is resolved in the node's namespace ``/``. ValueError with a sentence otherwise.
    """
    inputs: dict[str, str] = {}
    for spec in specs:
        topic, eq, tracker = spec.rpartition("=")
        if not eq or not topic:
            raise ValueError(
                f"invalid ROS 2 input {spec[:80]!r}: expected TOPIC=ID, e.g. /mocap/rb1/pose=vive1"
            )
        name = topic if topic.startswith("/") else "/" + topic
        if not all(_ROS_TOKEN.fullmatch(token) for token in name[1:].split("/")):
            raise ValueError(
                f"invalid ROS 2 topic {topic[:80]!r}: use tokens of A-Z a-z 0-9 _ (not starting "
                "with a digit) joined by /"
            )
        if name in inputs:
            raise ValueError(f"ROS 2 input topic {name} is given twice")
        inputs[name] = check_tracker_id(tracker)
    return inputs


def ros_domain_id(text: str) -> int:
    """The domain id of a ``ROS_DOMAIN_ID`` value (0 when empty)."""
    text = text.strip()
    if not text:
        return 0
    if not text.isdecimal() or int(text) > 232:
        raise ValueError(f"ROS_DOMAIN_ID must be a whole number from 0 to 232, not {text[:20]!r}")
    return int(text)


def load_settings(config_file: Path | None = None, **overrides: Any) -> ServiceSettings:
    """Settings from ``overrides`` (the command line), the environment and ``config_file``.

    SettingsError with one sentence per bad input, each naming where it came from (the
    flag, the environment variable or the key in the file).
    """
    file_source = None if config_file is None else _file_source(config_file)
    file_data: dict[str, Any] = {} if file_source is None else dict(file_source.toml_data)

    class _Sources(ServiceSettings):
        @classmethod
        def settings_customise_sources(
            cls,
            settings_cls: type[BaseSettings],
            init_settings: PydanticBaseSettingsSource,
            env_settings: PydanticBaseSettingsSource,
            dotenv_settings: PydanticBaseSettingsSource,
            file_secret_settings: PydanticBaseSettingsSource,
        ) -> tuple[PydanticBaseSettingsSource, ...]:
            sources = (init_settings, _EnvironmentSource(settings_cls))
            return sources if file_source is None else (*sources, file_source)

    try:
        return _Sources(**overrides)
    except ValidationError as exc:
        raise SettingsError(_describe(exc, overrides, config_file, file_data)) from None
    except PydanticSettingsError as exc:
        match = re.search(r'field "(\w+)"', str(exc))
        name = match.group(1) if match else "a setting"
        raise SettingsError(
            [f'{env_name(name)}: must be JSON, e.g. ["vive1", "vive2"] for a list']
        ) from None
