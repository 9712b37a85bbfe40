"""Service configuration: command-line options over ``TRACKER_HOMING_*`` environment
variables over a TOML config file over the embedded defaults (pydantic-settings)."""

from __future__ import annotations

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
    reference_tracker: str | None = Field(
        None, description="a served tracker fixed to the cell: it watches the base frame"
    )
    reference_mode: Literal["watch", "compensate"] = Field(
        "watch", description="watch: report a moved base frame; compensate: correct for it"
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
            raise ValueError("calibration_path must contain {id} when serving several trackers")
        return self

    def homing_params(self) -> HomingParams:
        """The homing parameters (contract §2) of these settings."""
        return HomingParams(
            avg_samples=self.avg_samples,
            zero_after_home=self.zero_after_home,
            min_point_distance_m=self.min_point_distance_m,
            min_axis_angle_deg=self.min_axis_angle_deg,
            max_spread_mm=self.max_spread_mm,
            max_spread_deg=self.max_spread_deg,
            avg_timeout_s=self.avg_timeout_s,
        )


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
