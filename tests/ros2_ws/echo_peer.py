"""Peer process for test_interfaces.py (not a test module).

Run as: python echo_peer.py IN_TOPIC OUT_TOPIC SERVICE
  * subscribes to IN_TOPIC (mhems_interfaces/PlantState), and for each message writes
    its decoded fields as one JSON line to stdout ("RECV {...}") and re-publishes it
    unchanged on OUT_TOPIC;
  * serves SERVICE (mhems_interfaces/LoadPolicy): success=True, message "ok:<path>",
    policy_sha256 "0"*64, effective_step len(path);
  * prints "READY" once its publisher on OUT_TOPIC is matched and its subscription to
    IN_TOPIC sees a publisher, so the test knows both directions are discovered.
Uses ROS_DOMAIN_ID / ROS_AUTOMATIC_DISCOVERY_RANGE / ROS_LOG_DIR from the environment.
Stops on SIGINT.
"""
from __future__ import annotations

import json
import sys

import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.qos import QoSProfile, ReliabilityPolicy

from mhems_interfaces.msg import PlantState
from mhems_interfaces.srv import LoadPolicy


def fields_of(msg) -> dict:
    """Field name -> value, the header as a plain dict (JSON-able); test_interfaces.py
    compares its own messages by this same function."""
    out = {}
    for name in msg.get_fields_and_field_types():
        value = getattr(msg, name)
        if name == "header":
            value = {"frame_id": value.frame_id, "sec": value.stamp.sec, "nanosec": value.stamp.nanosec}
        out[name] = value
    return out


def main(argv: list[str]) -> int:
    in_topic, out_topic, service = argv[1:4]
    rclpy.init()
    node = rclpy.create_node("mhems_echo_peer")
    qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    pub = node.create_publisher(PlantState, out_topic, qos)

    def on_state(msg: PlantState) -> None:
        print("RECV " + json.dumps(fields_of(msg)), flush=True)
        pub.publish(msg)

    def on_load(request: LoadPolicy.Request, response: LoadPolicy.Response) -> LoadPolicy.Response:
        response.success = True
        response.message = "ok:" + request.path
        response.policy_sha256 = "0" * 64
        response.effective_step = len(request.path)
        return response

    sub = node.create_subscription(PlantState, in_topic, on_state, qos)
    node.create_service(LoadPolicy, service, on_load)
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    ready = False
    try:
        while rclpy.ok():
            executor.spin_once(timeout_sec=0.05)
            if not ready and pub.get_subscription_count() > 0 and sub.get_publisher_count() > 0:
                ready = True
                print("READY", flush=True)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception:
        if rclpy.ok():
            raise
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
