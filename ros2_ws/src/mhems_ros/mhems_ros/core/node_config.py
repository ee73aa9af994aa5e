"""The node defaults of ``params/nodes.yaml`` (``NodeConfig``) and the plant's fallback rule.

One section loader (``mhems.config.load_sections``) checks the file: an unknown section or
key, a missing one or a bad value is an error naming the file and the dotted key.
"""

from __future__ import annotations

import enum
import os
from dataclasses import dataclass
from pathlib import Path

from mhems.config import field_spec, load_sections, read_yaml
from mhems.errors import ParameterError
from mhems.paths import PARAMS_DIR

DEFAULT_NODES_FILE = PARAMS_DIR / "nodes.yaml"
#: realtime.dds_transport: udp-loopback (the profile below for the run's nodes) or default
DDS_TRANSPORTS = ("udp-loopback", "default")
UDP_LOOPBACK_PROFILE = PARAMS_DIR / "fastdds_udp_loopback.xml"


class FallbackRule(str, enum.Enum):
    """What the plant applies when a command is late or missing (``fallback.rule``)."""

    #: the last applied command if ``step`` finds it feasible now, else engine driving
    HOLD_LAST = "hold-last"
    #: engine driving (mode 3, sigma 0) always
    ENGINE = "engine"


FALLBACK_RULES = tuple(r.value for r in FallbackRule)
ENGINE_COMMAND = (3, 0.0)


@dataclass(frozen=True)
class LockstepConfig:
    command_timeout_s: float = field_spec("s", gt=0.0, le=3600.0)


@dataclass(frozen=True)
class RealtimeConfig:
    rtf: float = field_spec("-", gt=0.0, le=1e6)
    deadline_fraction: float = field_spec("-", gt=0.0, le=1.0)
    max_deadline_misses: int = field_spec("-", ge=0, le=100000000)
    sched_priority: int = field_spec("-", ge=0, le=99)
    dds_transport: str = field_spec("-", choices=DDS_TRANSPORTS)


@dataclass(frozen=True)
class FallbackConfig:
    rule: str = field_spec("-", choices=FALLBACK_RULES)


@dataclass(frozen=True)
class StartConfig:
    timeout_s: float = field_spec("s", gt=0.0, le=3600.0)


@dataclass(frozen=True)
class QosConfig:
    reference_depth: int = field_spec("-", ge=2, le=100000)
    state_depth: int = field_spec("-", ge=1, le=100000)
    command_depth: int = field_spec("-", ge=1, le=100000)
    event_depth: int = field_spec("-", ge=1, le=100000)


@dataclass(frozen=True)
class PlayerConfig:
    lookahead_steps: int = field_spec("-", ge=1, le=100000)


@dataclass(frozen=True)
class StatsConfig:
    period_s: float = field_spec("s", gt=0.0, le=3600.0)


@dataclass(frozen=True)
class ClockConfig:
    lockstep_every_steps: int = field_spec("-", ge=1, le=1000000)
    realtime_every_steps: int = field_spec("-", ge=1, le=1000000)


@dataclass(frozen=True)
class EmsConfig:
    liveliness_lease_s: float = field_spec("s", gt=0.0, le=3600.0)


@dataclass(frozen=True)
class LauncherConfig:
    grace_s: float = field_spec("s", gt=0.0, le=600.0)
    recorder_grace_s: float = field_spec("s", gt=0.0, le=600.0)


#: section of params/nodes.yaml -> its dataclass
SECTIONS: dict[str, type] = {
    "lockstep": LockstepConfig, "realtime": RealtimeConfig, "fallback": FallbackConfig, "start": StartConfig,
    "qos": QosConfig, "player": PlayerConfig, "stats": StatsConfig, "clock": ClockConfig, "ems": EmsConfig,
    "launcher": LauncherConfig,
}


@dataclass(frozen=True)
class NodeConfig:
    """The validated contents of ``params/nodes.yaml``: ``cfg.<section>.<key>``."""

    lockstep: LockstepConfig
    realtime: RealtimeConfig
    fallback: FallbackConfig
    start: StartConfig
    qos: QosConfig
    player: PlayerConfig
    stats: StatsConfig
    clock: ClockConfig
    ems: EmsConfig
    launcher: LauncherConfig
    source: str = ""


def load_node_config(path: str | os.PathLike | None = None) -> NodeConfig:
    """Load and validate the node defaults (``params/nodes.yaml`` when ``path`` is empty).

    Raises
    ------
    ParameterError
        Naming the file and the dotted key of an unknown, missing or bad value.
    """
    path = Path(path) if path else DEFAULT_NODES_FILE
    cfg = NodeConfig(**load_sections(path, read_yaml(path), SECTIONS), source=str(path))
    if cfg.qos.reference_depth <= cfg.player.lookahead_steps:
        raise ParameterError(
            f"{path}: qos.reference_depth: must exceed player.lookahead_steps "
            f"({cfg.player.lookahead_steps}), got {cfg.qos.reference_depth}")
    for key in ("lockstep_every_steps", "realtime_every_steps"):
        every = getattr(cfg.clock, key)
        if every > max(1, cfg.player.lookahead_steps // 2):
            raise ParameterError(
                f"{path}: clock.{key}: must be <= player.lookahead_steps / 2 "
                f"({cfg.player.lookahead_steps // 2}): the player tops its references up on /clock, "
                f"got {every}")
    return cfg


__all__ = ["DEFAULT_NODES_FILE", "ENGINE_COMMAND", "FALLBACK_RULES", "SECTIONS", "FallbackRule", "NodeConfig",
           "load_node_config"]
