"""The MCAP recorder node live: record PlantState / DriveReference published here, read
the file back with two independent readers (mcap + mcap_ros2, and rosbags), survive a
SIGKILL with at most one chunk lost, refuse an unwritable output; the bag player."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from mhems.bag import read_messages, read_metadata, read_summary, recover
from mhems.bag.errors import BagError
from mhems_ros.launch.commands import recorder_command

pytestmark = pytest.mark.ros

# the node sources, so the test runs the node code of this tree even before a re-build
NODE_SRC = Path(__file__).resolve().parents[2] / "ros2_ws" / "src" / "mhems_ros"
MESSAGE_RECORD_OVERHEAD_BYTES = 31  # MCAP Message record: opcode, length, ids, times
STATE_TOPIC, REF_TOPIC = "/mhems/state", "/mhems/reference"


def _env() -> dict[str, str]:
    env = os.environ.copy()
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(NODE_SRC), env.get("PYTHONPATH", "")) if p)
    return env


def _start_recorder(spawn_peer, tmp_path: Path, out: Path, **params):
    log = (tmp_path / f"{out.stem}.log").open("w")
    return spawn_peer(recorder_command(out, **params), env=_env(), stdout=log, stderr=subprocess.STDOUT)


def _log(tmp_path: Path, out: Path) -> str:
    return (tmp_path / f"{out.stem}.log").read_text()


def _stop(proc: subprocess.Popen, sig: int = signal.SIGINT, timeout_s: float = 20.0) -> int:
    os.killpg(proc.pid, sig)
    return proc.wait(timeout=timeout_s)


def _state(k: int):
    from mhems_interfaces.msg import PlantState

    m = PlantState()
    m.header.stamp.sec = k // 10
    m.header.stamp.nanosec = (k % 10) * 100_000_000
    m.header.frame_id = "vehicle"
    m.step, m.n_steps, m.time_s = k, 100_000, k * 0.1
    m.rotor_energy_j = 1e5 + k * 12.5
    m.mode_prev, m.mode_applied = 1 + k % 3, 1 + (k + 1) % 3
    m.temp_powertrain_c = 20.0 + k * 0.01
    m.fuel_total_g = k * 0.003
    m.sigma_applied = (k % 11) / 10
    m.fallback, m.infeasible, m.done = k % 2 == 0, k % 5 == 0, False
    m.speed_m_s, m.accel_m_s2 = k / 7.0, -k / 13.0
    m.p_wheel_w, m.mu_e, m.mu_t = -1234.5 + k, 1.0 + k * 1e-4, 0.99
    return m


def _reference(k: int):
    from mhems_interfaces.msg import DriveReference

    r = DriveReference()
    r.header.stamp.sec = k // 10
    r.cycle_name, r.cycle_sha256 = "nedc", "ab" * 32
    r.step, r.n_steps, r.time_s = k, 100_000, k * 0.1
    r.speed_m_s, r.accel_m_s2, r.last = k / 3.0, 0.25, False
    return r


def _fields(msg) -> dict:
    """Field values of an rclpy, mcap_ros2 or rosbags message (nested as dicts)."""
    if hasattr(msg, "get_fields_and_field_types"):
        names = list(msg.get_fields_and_field_types())
    elif hasattr(msg, "__dataclass_fields__"):
        names = [n for n in msg.__dataclass_fields__ if n != "__msgtype__"]
    else:
        names = list(msg.__slots__)
    out = {}
    for name in names:
        value = getattr(msg, name)
        out[name] = value if isinstance(value, (bool, int, float, str)) else _fields(value)
    return out


def _publishers(ros_node):
    from mhems_interfaces.msg import DriveReference, PlantState
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

    qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000, reliability=ReliabilityPolicy.RELIABLE)
    node = ros_node("bag_test_publisher")
    return node, node.create_publisher(PlantState, STATE_TOPIC, qos), node.create_publisher(
        DriveReference, REF_TOPIC, qos
    )


def _wait_matched(pubs, proc, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not all(p.get_subscription_count() > 0 for p in pubs):
        assert proc.poll() is None, f"recorder exited early with {proc.returncode}"
        assert time.monotonic() < deadline, "recorder did not subscribe in time"
        time.sleep(0.05)


def _publish(pub_state, pub_ref, n: int, period_s: float = 0.002) -> None:
    for k in range(n):
        pub_state.publish(_state(k))
        pub_ref.publish(_reference(k))
        time.sleep(period_s)
    from rclpy.duration import Duration

    assert pub_state.wait_for_all_acked(Duration(seconds=10))
    assert pub_ref.wait_for_all_acked(Duration(seconds=10))


def _rosbags_read(path: Path) -> dict[str, list]:
    from rosbags.highlevel import AnyReader

    seen: dict[str, list] = {}
    with AnyReader([path]) as reader:  # a single .mcap file is a ROS 2 bag for rosbags
        for conn, log_ns, raw in reader.messages():
            seen.setdefault(conn.topic, []).append((log_ns, reader.deserialize(raw, conn.msgtype)))
    return seen


def test_record_and_read_back_with_two_readers(ros_node, spawn_peer, tmp_path: Path) -> None:
    n = 300
    out = tmp_path / "live.mcap"
    node, pub_state, pub_ref = _publishers(ros_node)
    proc = _start_recorder(spawn_peer, tmp_path, out, metadata={"cycle": "nedc", "policy": "it's.npz", "n": 3})
    _wait_matched([pub_state, pub_ref], proc)
    t_publish_ns = time.time_ns()
    _publish(pub_state, pub_ref, n)
    assert _stop(proc) == 0, _log(tmp_path, out)

    expected = {STATE_TOPIC: [_fields(_state(k)) for k in range(n)],
                REF_TOPIC: [_fields(_reference(k)) for k in range(n)]}
    # reader 1: mcap + mcap_ros2 (through mhems.bag.reader)
    for topic, want in expected.items():
        got = list(read_messages(out, topic))
        assert [_fields(m) for _, _, m in got] == want
        for log_ns, pub_ns, _ in got:
            assert t_publish_ns - 1e9 < pub_ns <= log_ns  # sent before received, both wall ns
    # reader 2: rosbags AnyReader on the same single .mcap file
    seen = _rosbags_read(out)
    for topic, want in expected.items():
        assert [_fields(m) for _, m in seen[topic]] == want

    summary = read_summary(out)
    assert summary.profile == "ros2"
    for topic in expected:
        info = summary.topics[topic]
        assert info["message_encoding"] == "cdr"
        assert info["topic_type_hash"].startswith("RIHS01_")
        assert "reliability: reliable" in info["offered_qos_profiles"]
    meta = read_metadata(out)
    assert meta["mhems_run"] == {"cycle": "nedc", "policy": "it's.npz", "n": "3"}
    assert "serialized_metadata" in meta["rosbag2"]
    del node


def _lost_bytes(lost: list) -> int:
    from rclpy.serialization import serialize_message

    return sum(len(serialize_message(m)) + MESSAGE_RECORD_OVERHEAD_BYTES for m in lost)


def test_sigkill_loses_at_most_one_chunk(ros_node, spawn_peer, tmp_path: Path) -> None:
    n, chunk = 400, 8192
    out = tmp_path / "killed.mcap"
    node, pub_state, pub_ref = _publishers(ros_node)
    proc = _start_recorder(spawn_peer, tmp_path, out, chunk_size_bytes=chunk, flush_period_s=0.0)
    _wait_matched([pub_state, pub_ref], proc)
    _publish(pub_state, pub_ref, n)
    time.sleep(1.0)  # the recorder has taken every acked message by now
    assert _stop(proc, signal.SIGKILL) == -signal.SIGKILL

    with pytest.raises(BagError, match="truncated"):
        read_summary(out)
    fixed = tmp_path / "fixed.mcap"
    report = recover(out, fixed)
    assert not report.complete and report.chunks > 5
    states = [m for _, _, m in read_messages(fixed, STATE_TOPIC)]
    refs = [m for _, _, m in read_messages(fixed, REF_TOPIC)]
    # what survives is a prefix of what was sent, intact
    assert [_fields(m) for m in states] == [_fields(_state(k)) for k in range(len(states))]
    assert [_fields(m) for m in refs] == [_fields(_reference(k)) for k in range(len(refs))]
    lost = [_state(k) for k in range(len(states), n)] + [_reference(k) for k in range(len(refs), n)]
    assert _lost_bytes(lost) <= chunk, f"lost {len(lost)} messages, more than one chunk"
    assert len(_rosbags_read(fixed)[STATE_TOPIC]) == len(states)  # the repaired file is a clean bag
    print(f"\nSIGKILL: {2 * n} sent, {len(states) + len(refs)} recovered from {report.chunks} chunks, "
          f"{len(lost)} lost ({_lost_bytes(lost)} B <= chunk {chunk} B), {report.dropped_bytes} B dropped")
    del node


def test_sigkill_after_flush_period_loses_nothing(ros_node, spawn_peer, tmp_path: Path) -> None:
    n = 100
    out = tmp_path / "killed_idle.mcap"
    node, pub_state, pub_ref = _publishers(ros_node)
    proc = _start_recorder(spawn_peer, tmp_path, out, flush_period_s=0.2)
    _wait_matched([pub_state, pub_ref], proc)
    _publish(pub_state, pub_ref, n)
    time.sleep(1.0)  # > flush period: the last chunk is on disk
    assert _stop(proc, signal.SIGKILL) == -signal.SIGKILL
    report = recover(out, tmp_path / "fixed.mcap")
    assert report.topics == {STATE_TOPIC: n, REF_TOPIC: n}
    del node


def test_sigterm_closes_cleanly(spawn_peer, tmp_path: Path, ros_domain_id: int) -> None:
    out = tmp_path / "term.mcap"
    proc = _start_recorder(spawn_peer, tmp_path, out)
    deadline = time.monotonic() + 20
    while "recording" not in _log(tmp_path, out):
        assert proc.poll() is None and time.monotonic() < deadline, _log(tmp_path, out)
        time.sleep(0.05)
    assert _stop(proc, signal.SIGTERM) == 0
    assert read_summary(out).message_count == 0  # valid, indexed, empty


@pytest.mark.parametrize(
    ("output", "expect"),
    [
        ("missing_dir/x.mcap", "does not exist"),
        ("a_file/x.mcap", "does not exist"),
        ("", "is required"),
        ("/dev/full", "No space left"),
    ],
)
def test_unwritable_output_fails_at_start(spawn_peer, tmp_path: Path, ros_domain_id: int, output: str, expect: str) -> None:
    (tmp_path / "a_file").write_text("not a directory")
    if output == "/dev/full" and not Path("/dev/full").exists():
        pytest.skip("no /dev/full here")
    target = output if output.startswith("/") or not output else str(tmp_path / output)
    proc = spawn_peer(
        recorder_command(target) if output else [sys.executable, "-m", "mhems_ros.nodes.recorder"],
        env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    _stdout, stderr = proc.communicate(timeout=30)
    assert proc.returncode == 2
    assert "parameter 'output'" in stderr and expect in stderr, stderr
    assert "Traceback" not in stderr
    if output and not output.startswith("/"):
        assert not Path(target).exists()


def _spin_until(executor, cond, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        executor.spin_once(timeout_sec=0.02)


def _bag_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "mhems_app.bag_cli", *args], env=_env(),
                          stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, timeout=60)


def test_player_replays_a_bag(ros_node, ros_context, spawn_peer, tmp_path: Path) -> None:
    """Record, then play the bag back at 0.5x with /clock, pause and resume it on the way,
    and receive every message.

    The player starts paused and is resumed once our reader has matched its writer: a
    volatile reader drops what a writer sent before the reader's side of the discovery
    matched (the writer may see the reader first), which lost the first 43 messages once.
    """
    from mhems_interfaces.msg import PlantState
    from mhems_interfaces.srv import SetPaused
    from mhems_ros.nodes.bag_player import SET_PAUSED_SERVICE
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from rosgraph_msgs.msg import Clock

    n = 60
    out = tmp_path / "to_play.mcap"
    node, pub_state, pub_ref = _publishers(ros_node)
    proc = _start_recorder(spawn_peer, tmp_path, out)
    _wait_matched([pub_state, pub_ref], proc)
    _publish(pub_state, pub_ref, n, period_s=0.01)
    assert _stop(proc) == 0
    recorded = [log for log, _, _ in read_messages(out, STATE_TOPIC)]
    assert len(recorded) == n
    node.destroy_publisher(pub_state)
    node.destroy_publisher(pub_ref)

    listener = ros_node("bag_test_listener")
    got: list = []
    clocks: list = []
    sub = listener.create_subscription(PlantState, STATE_TOPIC, got.append,
                                       QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE))
    listener.create_subscription(Clock, "/clock", clocks.append, 100)
    player = spawn_peer(
        [sys.executable, "-m", "mhems_app.bag_cli", "play", str(out), "--rate", "0.5", "--topics", STATE_TOPIC, "--clock",
         "--start-paused"],
        env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(listener)
    _spin_until(executor, lambda: sub.get_publisher_count() >= 1 and clocks, 30, "the player's writer and /clock")
    stamp = lambda c: c.clock.sec * 10**9 + c.clock.nanosec  # noqa: E731

    def spin_for(s: float) -> None:
        t_end = time.monotonic() + s
        while time.monotonic() < t_end:
            executor.spin_once(timeout_sec=0.01)

    def hold_still() -> None:
        """While paused nothing is published and the bag time stands still."""
        spin_for(0.2)  # take what was sent before the pause
        n_got, n_clocks = len(got), len(clocks)
        spin_for(0.4)
        held = {stamp(c) for c in clocks[n_clocks:]}
        assert len(got) == n_got and len(held) == 1, (n_got, len(got), sorted(held)[:3])

    hold_still()  # started paused: /clock at the first message
    assert got == [] and stamp(clocks[-1]) == recorded[0]

    r = _bag_cli("resume", "--timeout", "20")
    assert r.returncode == 0 and "bag player playing, 0 messages published" in r.stdout, r.stdout + r.stderr

    # pause in the middle, from this process
    client = listener.create_client(SetPaused, SET_PAUSED_SERVICE)
    _spin_until(executor, lambda: len(got) >= 5, 30, "the first messages")

    def call(paused: bool):
        future = client.call_async(SetPaused.Request(paused=paused))
        _spin_until(executor, future.done, 10, f"set_paused({paused})")
        return future.result()

    r = call(True)
    assert r.paused and 5 <= r.published < n, r
    _spin_until(executor, lambda: len(got) >= r.published, 10, "the messages sent before the pause")
    hold_still()
    assert len(got) == r.published
    assert call(False).paused is False
    _spin_until(executor, lambda: len(got) >= n and player.poll() is not None, 30, f"{n} messages and the player's exit")
    for _ in range(10):
        executor.spin_once(timeout_sec=0.02)
    assert player.wait(timeout=10) == 0, player.stderr.read()
    assert [m.step for m in got] == list(range(n))
    stamps = [c.clock.sec * 10**9 + c.clock.nanosec for c in clocks]
    assert stamps == sorted(stamps) and recorded[0] == stamps[0] and stamps[-1] <= recorded[-1] + 1e9
    executor.shutdown()

    # with no player running, pause names what it looked for
    r = _bag_cli("pause", "--timeout", "1")
    assert r.returncode == 2 and "no bag player" in r.stderr and "set_paused" in r.stderr, r.stderr


def test_plant_metadata_carries_the_overrides_and_the_trace_miss():
    """The ``mhems_plant`` record the recorder writes at close, from the plant's last stats."""
    import json

    from rclpy.serialization import serialize_message

    from mhems_interfaces.msg import EmulationStats
    from mhems_ros.nodes.recorder import plant_metadata

    s = EmulationStats()
    s.steps, s.n_steps, s.finished, s.fuel_g, s.infeasible_steps = 38, 38, True, 65.5, 9
    s.overrides_sigma, s.overrides_starter, s.overrides_trace_miss = 1, 2, 6
    s.trace_miss_s, s.trace_miss_max_deficit_kmh, s.trace_miss_distance_short_m = 6.0, 56.5, 65.25
    md = plant_metadata(serialize_message(s))
    assert json.loads(md["overrides"]) == {"sigma": 1, "engine": 0, "starter": 2, "trace_miss": 6}
    assert json.loads(md["trace_miss"]) == {"seconds": 6.0, "max_speed_deficit_kmh": 56.5, "distance_short_m": 65.25}
    assert (md["steps"], md["finished"], md["infeasible_steps"], float(md["fuel_g"])) == ("38", "true", "9", 65.5)
    assert plant_metadata(None) is None and plant_metadata(b"\x00\x01\x00\x00junk") is None
