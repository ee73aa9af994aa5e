"""mhems_interfaces: the generated types work in-process and across processes."""
from __future__ import annotations

import json
import math
import os
import queue
import signal
import sys
import threading
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.ros

PEER = Path(__file__).with_name("echo_peer.py")


def _plant_state():
    from mhems_interfaces.msg import PlantState

    msg = PlantState()
    msg.header.stamp.sec = 123
    msg.header.stamp.nanosec = 456_000_000
    msg.header.frame_id = "vehicle"
    msg.step = 42
    msg.n_steps = 1180
    msg.time_s = 42.0
    msg.rotor_energy_j = 123456.789
    msg.mode_prev = 2
    msg.temp_powertrain_c = 87.25
    msg.fuel_total_g = 12.5
    msg.done = False
    msg.mode_applied = 3
    msg.sigma_applied = 0.375
    msg.fallback = True
    msg.infeasible = False
    msg.fuel_step_g = 0.0123
    msg.speed_m_s = 13.8889
    msg.accel_m_s2 = -0.6
    msg.p_wheel_w = -15000.5
    msg.p_fuel_w = 41000.0
    msg.p_engine_w = 12000.0
    msg.p_cvt_loss_w = 550.0
    msg.p_clutch_loss_w = 12.5
    msg.p_final_drive_loss_w = 140.0
    msg.p_exhaust_w = 9000.0
    msg.p_ambient_w = 300.0
    msg.p_heat_w = 1234.5
    msg.p_spin_loss_w = 80.0
    msg.p_brake_w = -2000.0
    msg.p_flywheel_w = 5000.0
    msg.p_start_w = 0.0
    msg.engine_speed_rad_s = 230.0
    msg.engine_torque_nm = 52.2
    msg.flywheel_speed_rad_s = 2500.0
    msg.cvt_ratio = 1.7
    msg.mu_e = 1.05
    msg.mu_t = 0.98
    return msg


def _fields(msg) -> dict:
    """The message as the peer prints it (its own ``fields_of``, so both sides decode alike)."""
    from echo_peer import fields_of  # imported here: the peer module imports rclpy

    return fields_of(msg)


def _spin_until(executor, predicate, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        executor.spin_once(timeout_sec=0.05)


class _LineReader:
    """Collects a child's stdout lines in a background thread."""

    def __init__(self, stream):
        self.lines: queue.Queue[str] = queue.Queue()
        self._thread = threading.Thread(target=self._run, args=(stream,), daemon=True)
        self._thread.start()

    def _run(self, stream):
        for line in stream:
            self.lines.put(line.rstrip("\n"))

    def wait_for(self, prefix: str, executor, timeout_s: float) -> str:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                line = self.lines.get_nowait()
            except queue.Empty:
                executor.spin_once(timeout_sec=0.05)
                continue
            if line.startswith(prefix):
                return line[len(prefix):]
        raise AssertionError(f"peer printed no {prefix!r} line within {timeout_s} s")


ALL_TYPES = ["DriveReference", "EmsCommand", "PlantState", "EmulationStats", "PolicyEvent"]


@pytest.mark.parametrize("type_name", ALL_TYPES)
def test_message_serialization_round_trip(type_name):
    import mhems_interfaces.msg as msgs
    from rclpy.serialization import deserialize_message, serialize_message

    cls = getattr(msgs, type_name)
    msg = cls()
    msg.header.stamp.sec = 7
    msg.header.frame_id = "f"
    # give every scalar field a non-default value derived from its position
    for i, (name, typ) in enumerate(msg.get_fields_and_field_types().items()):
        if name == "header":
            continue
        if typ == "string":
            setattr(msg, name, f"{name}-{i}")
        elif typ == "boolean":
            setattr(msg, name, True)
        elif typ in ("double", "float"):
            setattr(msg, name, i + 0.25)
        elif typ.startswith(("uint", "int", "octet")):
            setattr(msg, name, i + 1)
        else:  # pragma: no cover - a new field type needs a case here
            raise AssertionError(f"unhandled field type {typ} of {type_name}.{name}")
    back = deserialize_message(serialize_message(msg), cls)
    assert back == msg
    assert _fields(back) == _fields(msg)


def test_load_policy_service_type_round_trip():
    from mhems_interfaces.srv import LoadPolicy
    from rclpy.serialization import deserialize_message, serialize_message

    request = LoadPolicy.Request(path="policies/nedc.npz", strategy="rule-based")
    back = deserialize_message(serialize_message(request), LoadPolicy.Request)
    assert (back.path, back.strategy) == ("policies/nedc.npz", "rule-based")

    response = LoadPolicy.Response(
        success=True, message="scheduled", policy_sha256="ab" * 32, effective_step=17
    )
    back = deserialize_message(serialize_message(response), LoadPolicy.Response)
    assert (back.success, back.message, back.policy_sha256, back.effective_step) == (
        True,
        "scheduled",
        "ab" * 32,
        17,
    )
    assert list(LoadPolicy.Request.get_fields_and_field_types()) == ["path", "strategy"]
    assert list(LoadPolicy.Response.get_fields_and_field_types()) == [
        "success",
        "message",
        "policy_sha256",
        "effective_step",
    ]


def test_field_types_match_the_msg_files():
    import mhems_interfaces.msg as msgs

    assert msgs.EmsCommand.get_fields_and_field_types()["mode"] == "uint8"
    assert msgs.PlantState.get_fields_and_field_types()["mode_prev"] == "uint8"
    assert msgs.DriveReference.get_fields_and_field_types()["step"] == "uint32"
    assert msgs.PlantState.get_fields_and_field_types()["header"] == "std_msgs/Header"
    # every field of the .msg files (in order) and nothing else
    msg_dir = Path(__file__).resolve().parents[2] / "ros2_ws" / "src" / "mhems_interfaces" / "msg"
    for type_name in ALL_TYPES:
        declared = []
        for line in (msg_dir / f"{type_name}.msg").read_text().splitlines():
            line = line.split("#", 1)[0].strip()
            if line:
                declared.append(line.split()[1])
        assert list(getattr(msgs, type_name).get_fields_and_field_types()) == declared, type_name


@pytest.mark.timeout(90)
def test_plant_state_and_load_policy_across_processes(ros_node, ros_domain_id, spawn_peer):
    import subprocess

    from mhems_interfaces.msg import PlantState
    from mhems_interfaces.srv import LoadPolicy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    in_topic, out_topic, service = "/mhems_test/state", "/mhems_test/state_echo", "/mhems_test/load_policy"
    node = ros_node("mhems_test_interfaces")
    executor = SingleThreadedExecutor(context=node.context)
    executor.add_node(node)
    qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    echoes: list[PlantState] = []
    pub = node.create_publisher(PlantState, in_topic, qos)
    sub = node.create_subscription(PlantState, out_topic, echoes.append, qos)
    client = node.create_client(LoadPolicy, service)

    # The peer is the same venv interpreter: it inherits LD_LIBRARY_PATH and the
    # bootstrap guard from this (already bootstrapped) process, plus ROS_DOMAIN_ID.
    peer = spawn_peer(
        [sys.executable, str(PEER), in_topic, out_topic, service],
        stdout=subprocess.PIPE,
        text=True,
    )
    reader = _LineReader(peer.stdout)
    try:
        _spin_until(
            executor,
            lambda: pub.get_subscription_count() > 0 and sub.get_publisher_count() > 0,
            60.0,
            "discovery of the peer's subscription and publisher",
        )
        reader.wait_for("READY", executor, 30.0)

        sent = _plant_state()
        pub.publish(sent)
        received = json.loads(reader.wait_for("RECV ", executor, 30.0))
        _spin_until(executor, lambda: len(echoes) >= 1, 30.0, "the echoed PlantState")

        expected = _fields(sent)
        assert received.keys() == expected.keys()
        for name, value in expected.items():
            if isinstance(value, float):
                assert math.isclose(received[name], value, rel_tol=0, abs_tol=0), name
            else:
                assert received[name] == value, name
        assert _fields(echoes[0]) == expected
        assert echoes[0] == sent

        assert client.wait_for_service(timeout_sec=30.0)
        future = client.call_async(LoadPolicy.Request(path="policies/x.npz"))
        _spin_until(executor, future.done, 30.0, "the LoadPolicy response")
        response = future.result()
        assert response.success is True
        assert response.message == "ok:policies/x.npz"
        assert response.policy_sha256 == "0" * 64
        assert response.effective_step == len("policies/x.npz")
        assert peer.poll() is None, "peer died"

        # SIGINT stops the peer cleanly (rclpy shuts down, shared memory is released)
        os.killpg(peer.pid, signal.SIGINT)
        assert peer.wait(timeout=20) == 0
    finally:
        executor.shutdown()
