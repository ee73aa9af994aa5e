"""Benchmarks of MCAP recording (``make bench``; prints the figures).

* the writer alone: raw CDR messages per second and MB/s per compression;
* the recorder node live: a publisher here steps up its rate; the highest rate whose
  every message is in the file is the sustained rate without drops.
"""
from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path

import pytest

from mhems.bag import BagWriter, available_compressions, read_summary
from mhems.bag.reader import iter_messages
from mhems_ros.launch.commands import recorder_command

pytestmark = [pytest.mark.bench, pytest.mark.ros]

NODE_SRC = Path(__file__).resolve().parents[2] / "ros2_ws" / "src" / "mhems_ros"
TOPIC = "/mhems/command"
RATES_HZ = (1000, 2000, 4000, 8000, 16000, 32000)
STAGE_S = 2.0
STAGE_STRIDE = 1_000_000  # step = stage * STAGE_STRIDE + i


def _command(step: int):
    from mhems_interfaces.msg import EmsCommand

    m = EmsCommand()
    m.step, m.mode, m.sigma = step, 2, 0.5
    m.policy_sha256 = "ab" * 32
    m.compute_time_ms = 0.05
    return m


@pytest.mark.parametrize("compression", available_compressions())
def test_bench_writer_raw(tmp_path: Path, compression: str) -> None:
    from rclpy.serialization import serialize_message

    data = serialize_message(_command(1))
    n = 200_000
    out = tmp_path / "w.mcap"
    t0 = time.perf_counter()
    with BagWriter(out, compression=compression) as bag:
        ch = bag.add_topic(TOPIC, "mhems_interfaces/msg/EmsCommand")
        t = time.time_ns()
        for i in range(n):
            bag.write(ch, data, t + i, t + i)
    dt = time.perf_counter() - t0
    size = out.stat().st_size
    assert read_summary(out).message_count == n
    print(f"\nwriter {compression:>4}: {n / dt:,.0f} msg/s, {n * len(data) / dt / 1e6:.1f} MB/s of CDR "
          f"({len(data)} B messages), file {size / 1e6:.2f} MB ({size / n:.1f} B/msg)")


def test_bench_recorder_live(ros_node, spawn_peer, tmp_path: Path) -> None:
    from mhems_interfaces.msg import EmsCommand
    from rclpy.duration import Duration
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from rclpy.serialization import serialize_message

    out = tmp_path / "bench.mcap"
    env = os.environ.copy()
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(NODE_SRC), env.get("PYTHONPATH", "")) if p)
    proc = spawn_peer(recorder_command(out, topics=[TOPIC]), env=env,
                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    node = ros_node("bench_publisher")
    pub = node.create_publisher(
        EmsCommand, TOPIC, QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000, reliability=ReliabilityPolicy.RELIABLE)
    )
    deadline = time.monotonic() + 20
    while pub.get_subscription_count() == 0:
        assert proc.poll() is None and time.monotonic() < deadline
        time.sleep(0.05)
    msg = _command(0)
    sent: dict[int, int] = {}
    burst_s = 0.005
    for stage, rate in enumerate(RATES_HZ):
        per_burst = max(1, round(rate * burst_s))
        i = 0
        t0 = time.monotonic()
        next_t = t0
        while time.monotonic() - t0 < STAGE_S:
            for _ in range(per_burst):
                msg.step = stage * STAGE_STRIDE + i
                pub.publish(msg)
                i += 1
            next_t += burst_s
            delay = next_t - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        sent[stage] = i
        pub.wait_for_all_acked(Duration(seconds=10))
        time.sleep(0.5)  # let the recorder drain between stages
    os.killpg(proc.pid, signal.SIGINT)
    assert proc.wait(timeout=30) == 0

    got: dict[int, list[int]] = {s: [] for s in sent}
    for m in iter_messages(out, [TOPIC], decode=True):
        got[m.msg.step // STAGE_STRIDE].append(m.log_time_ns)
    size = len(serialize_message(msg))
    print()
    sustained = 0
    for stage, rate in enumerate(RATES_HZ):
        times = got[stage]
        span = (max(times) - min(times)) / 1e9 if len(times) > 1 else 0.0
        received_rate = (len(times) - 1) / span if span else 0.0
        drops = sent[stage] - len(times)
        if drops == 0:
            sustained = max(sustained, sent[stage] / STAGE_S)
        print(f"recorder @ {rate:>5} msg/s target ({sent[stage] / STAGE_S:,.0f} sent/s): sent {sent[stage]}, "
              f"recorded {len(times)} "
              f"({drops} dropped), recorded at {received_rate:,.0f} msg/s, "
              f"{received_rate * size / 1e6:.2f} MB/s of {size} B messages")
    print(f"recorder sustained without drops: {sustained:,.0f} msg/s "
          f"({sustained * size / 1e6:.2f} MB/s); file {out.stat().st_size / 1e6:.2f} MB")
    assert sustained >= RATES_HZ[0]
