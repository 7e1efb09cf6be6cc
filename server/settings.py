"""Console settings: defaults < a TOML file < ``ROBOSHIP_*`` environment < command line.

Built by the caller (``roboship serve`` or a test); nothing is read at import time.
:meth:`Settings.load` reports every problem (a bad ``ROBOSHIP_*`` value, a bad or
missing TOML file, a bad override) as one :class:`InvalidSettingsError` naming the
field and where its value came from.
"""

from __future__ import annotations

import logging
import os
import re
import secrets
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from pydantic import Field, ValidationError, field_validator, model_validator
from pydantic_settings import (
    BaseSettings,
    PydanticBaseSettingsSource,
    SettingsConfigDict,
    SettingsError,
    TomlConfigSettingsSource,
)

from controller.errors import RoboshipError
from server.paths import calibrated_hardware_file, default_data_dir

if TYPE_CHECKING:
    from controller.impedance import Gains

log = logging.getLogger(__name__)

ENV_PREFIX = "ROBOSHIP_"
#: The control-loop thread's SCHED_FIFO priority unless told otherwise: above every
#: normal thread, below the emulated bus (60, whose firmware answers whatever the host
#: does) and the kernel's own real-time threads (99).
DEFAULT_REALTIME_PRIORITY = 50
#: ``ROBOSHIP_*`` variables that are not settings: read by the CLI (the log level) or
#: by the tests (the browser binary).
OTHER_ENV_VARS = frozenset({"ROBOSHIP_LOG_LEVEL", "ROBOSHIP_CHROMIUM"})


class InvalidSettingsError(RoboshipError, ValueError):
    """A setting that cannot be used.

    Attributes:
        field: The setting, e.g. ``http_port`` or ``allowed_origins[0]``; empty when
            the whole file is the problem.
        source: Where the value came from: ``ROBOSHIP_HTTP_PORT='abc'``, the TOML
            file's path, ``command line``.
        reason: What is wrong.
    """

    def __init__(self, problems: list[tuple[str, str, str]]) -> None:
        self.problems = problems
        self.source, self.field, self.reason = problems[0]
        super().__init__("; ".join(_describe(*problem) for problem in problems))


def _describe(source: str, field: str, reason: str) -> str:
    # ``ROBOSHIP_HTTP_PORT='abc'`` already names the field.
    named = [part for part in (source, field) if part]
    if len(named) == 2 and source.upper().startswith(f"{ENV_PREFIX}{field}".upper()):
        named = [source]
    return ": ".join([*named, reason])


class Settings(BaseSettings):
    """Everything the console is configured with.

    Attributes:
        backend: ``sim`` (the embedded default) or ``dynamixel``.
        port: Serial device for ``dynamixel``.
        baud: Baud rate for ``dynamixel`` (``None``: the hardware file's).
        hardware_file: Hardware file (IDs, offsets); ``None``: ``arm.toml`` in
            ``data_dir`` if ``roboship calibrate --write`` put one there, else the
            packaged one.
        tank_file: Tank compartment; ``None``: the packaged one.
        carriage_m: Carriage position along the rail [m]; ``None``: the tank's default.
        mode: Controller gains, ``improved`` or ``seed``.
        seed: Seed of the simulated arm.
        period_s: Control period [s]; unless given, the mode's
            (:func:`controller.impedance.default_rate_hz`: the report's 16 Hz in
            ``seed``, 100 Hz in ``improved``). ``serve --rate HZ`` sets it as ``1/HZ``.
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
        data_dir: Missions database, recordings and the calibrated hardware file
            (``arm.toml``, written by ``roboship calibrate --write``); default
            ``$XDG_DATA_HOME/roboship`` or ``~/.local/share/roboship``
            (:func:`server.paths.default_data_dir`), never the working directory.
            ``~`` is expanded and a relative path made absolute when loaded.
        record: Record every run to MCAP.
        foxglove_port: Start Foxglove's WebSocket server (live 3D view) on this port
            beside the console; ``None``: off (``serve --foxglove [PORT]``).
        overrun_limit: Consecutive overruns that trigger a protective stop.
        comm_failure_limit: Consecutive failed bus reads that trigger a protective stop.
        avoidance: Obstacle avoidance (appendix C); ``None``: the mode's default.
        redundancy: Null-space task (joint limits, joint 2's load); ``None``: the mode's
            default.
        load_sharing: Let the wall carry part of the arm's weight once latched;
            ``None``: the mode's default.
        realtime_priority: SCHED_FIFO priority of the control-loop thread, asked for by
            default (needs root, CAP_SYS_NICE or an RLIMIT_RTPRIO grant; refused, the loop
            runs at normal priority and ``/api/health`` ``loop_realtime`` says how to grant
            it); 0: normal scheduling.
        planner: Global planning (:mod:`server.planning`): every setpoint is reached along
            a collision-free joint-space path, and only setpoints with one are accepted;
            ``None``: on in ``improved`` mode, off in ``seed`` mode (the report's direct
            approach).
        planner_j2_guard: The planner plans only paths one J2 servo could hold all the
            way (issue 18, :mod:`controller.j2guard`): a J2 servo lost anywhere on the
            transit or the last leg leaves a pose the other holds, directly or by a
            collision-free fold; points with no such path are refused. Off by default:
            it refuses most wall points of this arm (``docs/server.md``, "Joint 2 on one
            servo").
        loop_process: Run the control loop in a process of its own
            (:mod:`server.loop_process`: its tick then waits for no thread of the web
            server, the 3D view or the recorder); ``None``: as the caller chooses
            (``roboship serve``: yes, ``serve --loop-thread``: no; an app built in code,
            the tests': no).
    """

    model_config = SettingsConfigDict(env_prefix=ENV_PREFIX, extra="forbid")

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
    data_dir: Path = Field(default_factory=default_data_dir)
    record: bool = True
    foxglove_port: int | None = Field(default=None, ge=0, le=65535)
    overrun_limit: int = Field(default=5, ge=1)
    comm_failure_limit: int = Field(default=5, ge=1)
    avoidance: bool | None = None
    redundancy: bool | None = None
    load_sharing: bool | None = None
    realtime_priority: int = Field(default=DEFAULT_REALTIME_PRIORITY, ge=0, le=99)
    planner: bool | None = None
    planner_j2_guard: bool = False
    loop_process: bool | None = None

    @model_validator(mode="before")
    @classmethod
    def _the_modes_rate(cls, data: Any) -> Any:
        # Every source merged (arguments, environment, file): a period nobody gave is the
        # mode's. An unknown mode is left to the field's own error.
        if isinstance(data, dict) and data.get("period_s") is None:
            from controller.impedance import default_rate_hz

            mode = data.get("mode", "improved")
            if mode in ("seed", "improved"):
                data = {**data, "period_s": 1.0 / default_rate_hz(mode)}
        return data

    @field_validator("port")
    @classmethod
    def _port_not_blank(cls, value: str | None) -> str | None:
        if value is not None and not value.strip():
            raise ValueError("port must not be blank")
        return value

    @field_validator("data_dir", "hardware_file", "tank_file")
    @classmethod
    def _absolute(cls, value: Path | None) -> Path | None:
        # Resolved once, against the directory the console was started from, so that
        # what it prints and uses does not depend on later chdirs.
        return value.expanduser().absolute() if value is not None else None

    @model_validator(mode="after")
    def _calibrated_hardware_file(self) -> Settings:
        if self.hardware_file is None:
            calibrated = calibrated_hardware_file(self.data_dir)
            if calibrated.is_file():
                self.hardware_file = calibrated
        return self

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

    def planner_enabled(self) -> bool:
        """Whether the console plans (the setting, or the mode's default)."""
        from server.planning import default_enabled

        return default_enabled(self.mode) if self.planner is None else self.planner

    @classmethod
    def load(cls, file: str | Path | None = None, **overrides: object) -> Settings:
        """Settings from an optional TOML file, the environment and explicit overrides.

        Raises:
            InvalidSettingsError: A value (from the file, a ``ROBOSHIP_*`` variable or
                an override) is invalid or unknown, or the file is missing or not TOML;
                names the field and the source.
        """
        for name in sorted(os.environ):
            upper = name.upper()
            known = upper in OTHER_ENV_VARS or upper[len(ENV_PREFIX) :].lower() in cls.model_fields
            if upper.startswith(ENV_PREFIX) and not known:
                log.warning("%s is not a setting; ignored", name)
        try:
            if file is None:
                return cls(**overrides)  # type: ignore[arg-type]

            class _FromFile(cls):  # type: ignore[valid-type, misc]
                model_config = SettingsConfigDict(
                    env_prefix=ENV_PREFIX, extra="forbid", toml_file=str(file)
                )

            if not Path(file).is_file():
                raise InvalidSettingsError([(str(file), "", "settings file not found")])
            loaded = _FromFile(**overrides)
            return cls.model_validate(loaded.model_dump())
        except ValidationError as exc:
            raise InvalidSettingsError(
                [_problem(error, file, overrides) for error in exc.errors()]
            ) from None
        except SettingsError as exc:  # a ROBOSHIP_* value that is not valid JSON
            field = _quoted_field(str(exc))
            source = _env_source(field) or "environment"
            raise InvalidSettingsError(
                [(source, field, 'cannot parse it: lists are JSON, e.g. ["a", "b"]')]
            ) from None
        except tomllib.TOMLDecodeError as exc:
            raise InvalidSettingsError([(str(file), "", f"not valid TOML: {exc}")]) from None
        except OSError as exc:
            raise InvalidSettingsError(
                [(str(file), "", f"cannot read it: {exc.strerror or exc}")]
            ) from None


def _env_source(field: str) -> str | None:
    """``ROBOSHIP_FIELD='value'`` if that variable is set (any case), else ``None``."""
    wanted = f"{ENV_PREFIX}{field}".upper()
    for name, value in os.environ.items():
        if name.upper() == wanted:
            return f"{name}={value!r}"
    return None


def _quoted_field(message: str) -> str:
    match = re.search(r'field "([^"]+)"', message)
    return match.group(1) if match else ""


def _problem(
    error: Mapping[str, Any], file: str | Path | None, overrides: Mapping[str, object]
) -> tuple[str, str, str]:
    """(source, field, reason) of one pydantic error."""
    loc = [str(part) for part in error.get("loc", ())]
    name = loc[0] if loc else ""
    field = name + "".join(f"[{part}]" for part in loc[1:])
    reason = "not a setting" if error.get("type") == "extra_forbidden" else str(error["msg"])
    if name in overrides:
        return ("command line", field, f"{reason} (got {overrides[name]!r})")
    env = _env_source(name)
    if env is not None:
        return (env, field, reason)
    if file is not None:
        return (str(file), field, f"{reason} (got {error.get('input')!r})")
    return ("", field, reason)
