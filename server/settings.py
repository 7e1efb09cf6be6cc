"""Console settings: defaults < a TOML file < ``ROBOSHIP_*`` environment < command line.

Built by the caller (``roboship serve`` or a test); nothing is read at import time.
"""

from __future__ import annotations

import secrets
from pathlib import Path
from typing import TYPE_CHECKING, Literal

from pydantic import Field, field_validator
from pydantic_settings import (
    BaseSettings,
    PydanticBaseSettingsSource,
    SettingsConfigDict,
    TomlConfigSettingsSource,
)

if TYPE_CHECKING:
    from controller.impedance import Gains


class Settings(BaseSettings):
    """Everything the console is configured with.

    Attributes:
        backend: ``sim`` (the embedded default) or ``dynamixel``.
        port: Serial device for ``dynamixel``.
        baud: Baud rate for ``dynamixel`` (``None``: the hardware file's).
        hardware_file: Hardware file (IDs, offsets); ``None``: the packaged one.
        tank_file: Tank compartment; ``None``: the packaged one.
        carriage_m: Carriage position along the rail [m]; ``None``: the tank's default.
        mode: Controller gains, ``improved`` or ``seed``.
        seed: Seed of the simulated arm.
        period_s: Control period [s].
        host: Address the HTTP server binds (localhost by default).
        http_port: HTTP port.
        viser_port: Port of the 3D view (bound to ``host`` too); the next free one if busy.
        scene: Serve the viser 3D view.
        token: Bearer token for commands; generated at start if not set.
        lease_ttl_s: A control lease expires this long after its last heartbeat [s]. 10 s:
            the page beats every 1 s from a worker, so nine beats in a row may be late or
            lost (a browser and the loop on one busy 2-core PC; measured gaps ≤ 1.03 s with
            the page's main thread blocked for 4 s) before control drops, while a holder
            that died lets go within 10 s. Stops never need the lease.
        ws_rate_hz: State frames per second per WebSocket client.
        allowed_origins: Extra WebSocket origins allowed besides this server's own.
        allowed_hosts: ``Host`` headers accepted (DNS-rebinding defence); the bind
            address is added when it is not a loopback one.
        data_dir: Missions database and recordings.
        record: Record every run to MCAP.
        overrun_limit: Consecutive overruns that trigger a protective stop.
        comm_failure_limit: Consecutive failed bus reads that trigger a protective stop.
        avoidance: Obstacle avoidance (appendix C); ``None``: the mode's default.
        redundancy: Null-space task (joint limits, joint 2's load); ``None``: the mode's
            default.
        load_sharing: Let the wall carry part of the arm's weight once latched;
            ``None``: the mode's default.
        realtime_priority: SCHED_FIFO priority of the control-loop thread; 0: normal
            scheduling (needs root, CAP_SYS_NICE or an RLIMIT_RTPRIO grant).
    """

    model_config = SettingsConfigDict(env_prefix="ROBOSHIP_", extra="forbid")

    backend: Literal["sim", "dynamixel"] = "sim"
    port: str | None = None
    baud: int | None = Field(default=None, gt=0)
    hardware_file: Path | None = None
    tank_file: Path | None = None
    carriage_m: float | None = None
    mode: Literal["improved", "seed"] = "improved"
    seed: int = 0
    period_s: float = Field(default=0.01, gt=0.001, le=0.1)
    host: str = "127.0.0.1"
    http_port: int = Field(default=8000, ge=0, le=65535)
    viser_port: int = Field(default=8080, ge=1, le=65535)
    scene: bool = True
    token: str = Field(default_factory=lambda: secrets.token_urlsafe(24), min_length=16)
    lease_ttl_s: float = Field(default=10.0, gt=0.5, le=60.0)
    ws_rate_hz: float = Field(default=30.0, gt=0.0, le=100.0)
    allowed_origins: list[str] = Field(default_factory=list)
    allowed_hosts: list[str] = Field(default_factory=lambda: ["localhost", "127.0.0.1", "::1"])
    data_dir: Path = Path("roboship-data")
    record: bool = True
    overrun_limit: int = Field(default=5, ge=1)
    comm_failure_limit: int = Field(default=5, ge=1)
    avoidance: bool | None = None
    redundancy: bool | None = None
    load_sharing: bool | None = None
    realtime_priority: int = Field(default=0, ge=0, le=99)

    @field_validator("port")
    @classmethod
    def _port_not_blank(cls, value: str | None) -> str | None:
        if value is not None and not value.strip():
            raise ValueError("port must not be blank")
        return value

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        return init_settings, env_settings, TomlConfigSettingsSource(settings_cls)

    def controller_gains(self) -> Gains:
        """The controller gains these settings ask for (mode and optional terms)."""
        from controller.impedance import gains_for

        return gains_for(
            self.mode,
            avoidance=self.avoidance,
            redundancy=self.redundancy,
            load_sharing=self.load_sharing,
        )

    @classmethod
    def load(cls, file: str | Path | None = None, **overrides: object) -> Settings:
        """Settings from an optional TOML file, the environment and explicit overrides."""
        if file is None:
            return cls(**overrides)  # type: ignore[arg-type]

        class _FromFile(cls):  # type: ignore[valid-type, misc]
            model_config = SettingsConfigDict(
                env_prefix="ROBOSHIP_", extra="forbid", toml_file=str(file)
            )

        if not Path(file).is_file():
            raise FileNotFoundError(f"settings file {file} not found")
        loaded = _FromFile(**overrides)
        return cls.model_validate(loaded.model_dump())
