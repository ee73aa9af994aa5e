"""The QoS profiles of a run's topics (depths from ``params/nodes.yaml``)."""

from __future__ import annotations

from rclpy.duration import Duration
from rclpy.qos import DurabilityPolicy, HistoryPolicy, LivelinessPolicy, QoSProfile, ReliabilityPolicy

from mhems_ros.core.node_config import NodeConfig


def reference_qos(cfg: NodeConfig, depth: int = 0) -> QoSProfile:
    """Reliable, transient local: a late subscriber still gets the references ahead
    (``depth``: at least that deep; the player keeps the whole cycle)."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=max(cfg.qos.reference_depth, depth),
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)


def state_qos(cfg: NodeConfig) -> QoSProfile:
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=cfg.qos.state_depth,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)


def command_qos(cfg: NodeConfig) -> QoSProfile:
    """Reliable, with an automatic liveliness lease so that the plant notices a killed EMS."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=cfg.qos.command_depth,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE,
                      liveliness=LivelinessPolicy.AUTOMATIC,
                      liveliness_lease_duration=Duration(seconds=cfg.ems.liveliness_lease_s))


def latched_qos(depth: int) -> QoSProfile:
    """Statistics and policy events: a late subscriber gets the last ``depth`` messages."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)


def clock_qos() -> QoSProfile:
    """What rclpy's TimeSource subscribes with, offered reliably (compatible with it)."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)


