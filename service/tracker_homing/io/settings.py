"""Service configuration: command-line options over ``TRACKER_HOMING_*`` environment
variables over a TOML config file over the embedded defaults (pydantic-settings)."""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Any, Literal

from pydantic import Field, field_validator, model_validator
from pydantic_settings import (
    BaseSettings,
    PydanticBaseSettingsSource,
    SettingsConfigDict,
    TomlConfigSettingsSource,
)

from ..contract.keys import check_prefix, check_tracker_id
from ..contract.params import HomingParams

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
_ROS_TOKEN = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")  # a token of a ROS topic name
_FRAME_ID = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_./-]*")  # tf2 refuses a leading /


class ServiceSettings(BaseSettings):
    """Everything `tracker-homing serve` can be told."""

    model_config = SettingsConfigDict(env_prefix="TRACKER_HOMING_", extra="forbid")

    trackers: list[str] = Field(default_factory=lambda: ["vive1"], min_length=1)
    prefix: str = "tracker"
    mode: Literal["peer", "client", "router"] | None = Field(
        None, description="Zenoh mode; default peer (or the --zenoh-config file's)"
    )
    listen: list[str] = Field(default_factory=list)
    connect: list[str] = Field(default_factory=list)
    zenoh_config: Path | None = None
    calibration_path: str = "calibration/{prefix}/{id}.json"
    avg_samples: int = Field(100, ge=1, le=100_000)
    zero_after_home: bool = False
    min_point_distance_m: float = Field(0.02, gt=0.0)
    min_axis_angle_deg: float = Field(5.0, gt=0.0, lt=90.0)
    max_spread_mm: float = Field(5.0, gt=0.0)
    max_spread_deg: float = Field(2.0, gt=0.0)
    avg_timeout_s: float = Field(10.0, gt=0.0)
    loss_timeout_s: float = Field(0.5, gt=0.0, description="no sample for this long: lost")
    max_payload_bytes: int = Field(65_536, ge=256, le=16 * 1024 * 1024)
    homed_congestion: Literal["drop", "block"] = Field(
        "drop", description="congestion control of the homed publisher"
    )
    mavlink_in: str | None = None
    mavlink_convention: Literal["rexygen", "standard"] = "rexygen"
    mavlink_trackers: list[str] = Field(default_factory=list, description="SYSID:COMPID=ID")
    mavlink_out: str | None = None
    mavlink_out_frame: Literal["enu-to-ned", "none"] = "enu-to-ned"
    mavlink_out_rate: float = Field(30.0, gt=0.0)
    mavlink_out_tracker: str | None = None
    health_file: Path | None = Field(None, description="rewritten every second while serving")
    ros2: bool = Field(
        False, description="also serve the trackers as the ROS 2 node /tracker_homing"
    )
    ros2_domain: int | None = Field(
        None, ge=0, le=232, description="ROS domain id; default ROS_DOMAIN_ID, else 0"
    )
    ros2_frame: str = Field(
        "cell", max_length=128, description="ROS frame id of homed poses ({id}: the tracker id)"
    )
    ros2_base_frame: str = Field(
        "tracker_base",
        max_length=128,
        description="ROS frame id of raw poses, the taught frame's parent ({id}: the tracker id)",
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

    @model_validator(mode="after")
    def _one_file_per_tracker(self) -> ServiceSettings:
        if len(self.trackers) > 1 and "{id}" not in self.calibration_path:
            raise ValueError("calibration_path must contain {id} when serving several trackers")
        return self

    @model_validator(mode="after")
    def _ros2_names(self) -> ServiceSettings:
        if not self.ros2:
            return self
        if self.ros2_domain is None:
            self.ros2_domain = ros_domain_id(os.environ.get("ROS_DOMAIN_ID", ""))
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

    def homing_params(self) -> HomingParams:
        """The homing parameters (SPEC 2) of these settings."""
        return HomingParams(
            avg_samples=self.avg_samples,
            zero_after_home=self.zero_after_home,
            min_point_distance_m=self.min_point_distance_m,
            min_axis_angle_deg=self.min_axis_angle_deg,
            max_spread_mm=self.max_spread_mm,
            max_spread_deg=self.max_spread_deg,
            avg_timeout_s=self.avg_timeout_s,
        )


def ros_domain_id(text: str) -> int:
    """The domain id of a ``ROS_DOMAIN_ID`` value (0 when empty)."""
    text = text.strip()
    if not text:
        return 0
    if not text.isdecimal() or int(text) > 232:
        raise ValueError(f"ROS_DOMAIN_ID must be a whole number from 0 to 232, not {text[:20]!r}")
    return int(text)


def load_settings(config_file: Path | None = None, **overrides: Any) -> ServiceSettings:
    """Settings from ``overrides`` (the command line), the environment and ``config_file``."""

    class _FromFile(ServiceSettings):
        @classmethod
        def settings_customise_sources(
            cls,
            settings_cls: type[BaseSettings],
            init_settings: PydanticBaseSettingsSource,
            env_settings: PydanticBaseSettingsSource,
            dotenv_settings: PydanticBaseSettingsSource,
            file_secret_settings: PydanticBaseSettingsSource,
        ) -> tuple[PydanticBaseSettingsSource, ...]:
            sources: list[PydanticBaseSettingsSource] = [init_settings, env_settings]
            if config_file is not None:
                sources.append(TomlConfigSettingsSource(settings_cls, toml_file=config_file))
            return tuple(sources)

    if config_file is not None and not config_file.is_file():
        raise FileNotFoundError(f"config file {config_file} not found")
    return _FromFile(**overrides)
