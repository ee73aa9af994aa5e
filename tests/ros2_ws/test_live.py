"""Watching a run live (``mhems emulate --live``, ``mhems_ros.nodes.live_bridge``): a real
WebSocket client (``websockets``, subprotocol ``foxglove.sdk.v1``) against the bridge of a
lockstep run; the advertised schemas against the bag's, the forwarded states against the
recorded ones, and bad or stalled clients against the run's fuel, recording and misses.

The pure parts (the address, the queue) are tested without ROS at the end.
"""
from __future__ import annotations

import asyncio
import json
import os
import statistics
import re
import struct
import subprocess
import threading
import time
from pathlib import Path
from typing import Any

import pytest

from emulation_helpers import REPO, child_env, emulate_cmd, hung_diagnosis, read_topic, write_cycle_window

SUBPROTOCOL = "foxglove.sdk.v1"
PORT_RE = re.compile(r"live on ws://([^:\s]+):(\d+)")
OP_MESSAGE_DATA = 0x01


class LiveRun:
    """``mhems emulate ARGS --live 127.0.0.1:0 --json`` in the background; :attr:`port` is
    read from the line it prints on stderr before the nodes start."""

    def __init__(self, args: list[str], domain_id: int) -> None:
        self.proc = subprocess.Popen(emulate_cmd(*args, "--live", "127.0.0.1:0", "--json", "--domain-id",
                                                 str(domain_id)), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     text=True, env=child_env(domain_id), cwd=REPO, start_new_session=True)
        self.err: list[str] = []
        self._port = threading.Event()
        self.port = 0
        self._out: list[str] = []
        self._reader = threading.Thread(target=self._read_err, daemon=True)
        self._reader.start()
        self._out_reader = threading.Thread(target=lambda: self._out.append(self.proc.stdout.read()), daemon=True)
        self._out_reader.start()

    def _read_err(self) -> None:
        for line in self.proc.stderr:
            self.err.append(line)
            m = PORT_RE.search(line)
            if m and not self.port:
                self.port = int(m.group(2))
                self._port.set()

    def wait_port(self, timeout_s: float = 60.0) -> int:
        if not self._port.wait(timeout_s):
            raise AssertionError("no 'live on ws://' line: " + "".join(self.err)[-3000:])
        return self.port

    def finish(self, timeout_s: float = 60.0) -> tuple[int, dict | None, str]:
        try:
            self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            raise AssertionError(hung_diagnosis(self.proc, timeout_s)) from None
        self._reader.join(timeout=5)
        self._out_reader.join(timeout=5)
        out = "".join(self._out)
        log = "".join(self.err) + out
        try:
            return self.proc.returncode, json.loads(out) if out.strip() else None, log
        except json.JSONDecodeError:
            return self.proc.returncode, None, log


async def _connect(port: int, timeout_s: float = 60.0, **kwargs: Any):
    import websockets

    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return await websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL], max_size=None,
                                            open_timeout=5, **kwargs)
        except (OSError, websockets.exceptions.InvalidHandshake, asyncio.TimeoutError):
            if time.monotonic() > deadline:
                raise
            await asyncio.sleep(0.02)


async def _watch_states(port: int, n_states: int, topics: list[str], timeout_s: float = 50.0) -> dict[str, Any]:
    """Connect, collect the advertisements until every topic is there, subscribe to the state
    topic and collect up to ``n_states`` CDR payloads (or until the server closes)."""
    from mhems.names import TOPIC_STATE

    ws = await _connect(port)
    channels: dict[str, dict] = {}
    payloads: list[bytes] = []
    deadline = time.monotonic() + timeout_s
    subscribed = False
    end = "complete"
    try:
        while time.monotonic() < deadline and len(payloads) < n_states:
            try:
                frame = await asyncio.wait_for(ws.recv(), timeout=max(0.1, deadline - time.monotonic()))
            except Exception as exc:  # noqa: BLE001 - closed at the end of the run, or timed out
                end = f"{type(exc).__name__} after {timeout_s - (deadline - time.monotonic()):.1f} s"
                break
            if isinstance(frame, str):
                msg = json.loads(frame)
                if msg.get("op") == "advertise":
                    channels.update({c["topic"]: c for c in msg["channels"]})
                if not subscribed and TOPIC_STATE in channels and all(t in channels for t in topics):
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                        {"id": 7, "channelId": channels[TOPIC_STATE]["id"]}]}))
                    subscribed = True
            elif frame[0] == OP_MESSAGE_DATA:
                sub_id, _log_time = struct.unpack_from("<IQ", frame, 1)
                assert sub_id == 7
                payloads.append(bytes(frame[13:]))
    finally:
        await ws.close()
    return {"channels": channels, "payloads": payloads, "end": end}


def _bag_schemas(bag: Path) -> dict[str, tuple[str, str, str]]:
    """topic -> (schema name, schema encoding, schema text) of the bag's channels."""
    from mcap.reader import make_reader

    with open(bag, "rb") as f:
        summary = make_reader(f).get_summary()
    return {c.topic: (summary.schemas[c.schema_id].name, summary.schemas[c.schema_id].encoding,
                      summary.schemas[c.schema_id].data.decode()) for c in summary.channels.values()}


@pytest.fixture(scope="module")
def cycle(tmp_path_factory):
    # 600 steps: a lockstep run of a few seconds at most, long enough to see >= 100 states
    return write_cycle_window(tmp_path_factory.mktemp("live"), "nedc", 600)


def _args(cycle: Path, bag: Path, *extra: str) -> list[str]:
    return ["--cycle", str(cycle), "--setting", "hybrid-cold", "--strategy", "rule-based", "--clock", "lockstep",
            "--record", str(bag), *extra]


@pytest.mark.ros
def test_live_states_equal_the_bag(cycle, tmp_path, ros_domain_id):
    from mhems.bag.schema import schema_text
    from mhems.names import RUN_TOPICS, TOPIC_STATE
    from mhems_interfaces.msg import PlantState
    from mhems_ros.transport.cdr import FlatCodec

    bag = tmp_path / "run.mcap"
    run = LiveRun(_args(cycle, bag), ros_domain_id)
    port = run.wait_port()
    got = asyncio.run(_watch_states(port, 10_000, list(RUN_TOPICS)))
    code, s, log = run.finish()
    assert code == 0, log
    assert s["live_port"] == port and s["fuel_rel_diff"] < 1e-9 and s["record_complete"]
    channels = got["channels"]
    # every topic of the run advertised, with the recorder's schema, and the bag's where it has one
    assert set(RUN_TOPICS) <= set(channels), sorted(channels)
    for topic, type_name in RUN_TOPICS.items():
        c = channels[topic]
        assert (c["encoding"], c["schemaName"], c["schemaEncoding"]) == ("cdr", type_name, "ros2msg")
        assert c["schema"] == schema_text(type_name)
    schemas = _bag_schemas(bag)
    assert TOPIC_STATE in schemas
    for topic, (name, encoding, text) in schemas.items():
        assert (channels[topic]["schemaName"], channels[topic]["schemaEncoding"], channels[topic]["schema"]) == \
            (name, encoding, text), topic
    # the states, decoded with the project's CDR codec: consecutive steps, the bag's fuel
    codec = FlatCodec(PlantState)
    step, fuel = codec.slot("step"), codec.slot("fuel_total_g")
    live = [codec.decode(p) for p in got["payloads"]]
    assert all(v is not None for v in live)
    steps = [v[step] for v in live]
    assert len(steps) >= 100, f"{len(steps)} states received"
    assert steps == list(range(steps[0], steps[0] + len(steps))), "not consecutive"
    recorded = {m.step: m.fuel_total_g for m in read_topic(bag, TOPIC_STATE)}
    assert [v[fuel] for v in live] == [recorded[k] for k in steps]


async def _stalled_client(port: int, stop: threading.Event) -> int:
    """Subscribe to every channel, then read nothing (1 frame queued at most: the TCP window
    fills, the server's backlog for this client overflows) until ``stop``."""
    ws = await _connect(port, max_queue=1)
    channels: dict[str, dict] = {}
    t_end = time.monotonic() + 30
    while len(channels) < 8 and time.monotonic() < t_end:
        msg = await asyncio.wait_for(ws.recv(), timeout=30)
        if isinstance(msg, str) and json.loads(msg).get("op") == "advertise":
            channels.update({c["topic"]: c for c in json.loads(msg)["channels"]})
    await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
        {"id": i, "channelId": c["id"]} for i, c in enumerate(channels.values())]}))
    while not stop.is_set():
        await asyncio.sleep(0.05)
    ws.transport.abort()
    return len(channels)


@pytest.mark.realtime
@pytest.mark.ros
def test_a_client_that_reads_nothing_costs_no_deadline(tmp_path, ros_domain_id):
    cycle = write_cycle_window(tmp_path, "nedc", 300)
    bag = tmp_path / "rt.mcap"
    args = ["--cycle", str(cycle), "--setting", "hybrid-cold", "--strategy", "rule-based", "--clock", "realtime",
            "--rtf", "100", "--record", str(bag), "--log-dir", str(tmp_path / "logs")]
    run = LiveRun(args, ros_domain_id)
    stop = threading.Event()
    result: list[int] = []
    t = threading.Thread(target=lambda: result.append(asyncio.run(_stalled_client(run.wait_port(), stop))))
    t.start()
    try:
        code, s, log = run.finish()
    finally:
        stop.set()
        t.join(timeout=10)
    assert result == [8], log
    assert code == 0, log
    assert s["deadline_misses"] == 0 and s["record_complete"] and s["fuel_rel_diff"] < 1e-9, log
    # the bridge handed every message to the server (which dropped them for the stalled client)
    m = re.search(r"\[mhems_live\] received (\d+), forwarded (\d+)", (tmp_path / "logs" / "live.log").read_text())
    assert m and int(m.group(1)) == int(m.group(2)) >= 3 * 300, m


async def _bad_clients(port: int) -> dict[str, int]:
    import websockets

    seen = {"refused": 0, "closed": 0}
    ws = await _connect(port)
    # garbage: a binary frame of an unknown opcode, text that is not JSON, JSON of no op
    for frame in (b"\xff\x00garbage", "not json {", json.dumps({"op": "nonsense"}),
                  json.dumps({"op": "subscribe", "subscriptions": [{"id": 1, "channelId": 999_999}]}),
                  json.dumps({"op": "unsubscribe", "subscriptionIds": [12345]})):
        try:
            await ws.send(frame)
        except websockets.exceptions.ConnectionClosed:
            seen["closed"] += 1
            ws = await _connect(port)
    await ws.close()
    for _ in range(100):  # connect and drop, 100 times in a row
        w = await _connect(port)
        w.transport.abort()
    many = await asyncio.gather(*(_connect(port) for _ in range(20)), return_exceptions=True)
    for w in many:
        if isinstance(w, BaseException):
            seen["refused"] += 1
        else:
            await w.close()
    # a plain HTTP client offering only the old subprotocol: refused (HTTP 400)
    try:
        w = await websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.websocket.v1"], open_timeout=5)
        await w.close()
    except websockets.exceptions.InvalidStatus as exc:
        seen["old_subprotocol_status"] = exc.response.status_code
    return seen


@pytest.mark.ros
def test_bad_clients_change_nothing(cycle, tmp_path, ros_domain_id):
    from mhems.names import TOPIC_STATE

    bag = tmp_path / "bad.mcap"
    run = LiveRun(_args(cycle, bag), ros_domain_id)
    seen = asyncio.run(_bad_clients(run.wait_port()))
    code, s, log = run.finish()
    assert code == 0, log
    assert s["fuel_rel_diff"] < 1e-9 and s["record_complete"] and s["steps"] == 600, log
    assert len(read_topic(bag, TOPIC_STATE)) == 601
    assert seen.get("old_subprotocol_status") == 400, seen


@pytest.mark.ros
@pytest.mark.bench
def test_bench_lockstep_rtf_with_a_reading_client(tmp_path, ros_domain_id):
    from emulation_helpers import run_emulate

    runs = int(os.environ.get("MHEMS_BENCH_RUNS", "5"))
    base = ["--cycle", "nedc", "--setting", "hybrid-cold", "--strategy", "rule-based", "--clock", "lockstep",
            "--no-record"]
    without, with_client, late = [], [], []
    for _ in range(runs):
        code, s, log = run_emulate(base, ros_domain_id, timeout_s=300)
        assert code == 0, log
        without.append(s["rtf"])
        run = LiveRun(base, ros_domain_id)
        got = asyncio.run(_watch_states(run.wait_port(), 10_000, []))
        code, s, log = run.finish(timeout_s=300)
        assert code == 0, log
        # a lockstep NEDC takes about 0.6 s: a client whose subscription came after most of the
        # loop read nothing, and that run says nothing about a reading client's cost
        (with_client if len(got["payloads"]) >= 0.9 * s["steps"] else late).append(s["rtf"])
        print(f"   client: {len(got['channels'])} channels advertised, {len(got['payloads'])} states received "
              f"({got['end']})")
    assert with_client, "no run had its client reading the states"
    med = statistics.median
    print(f"\n== lockstep NEDC rtf, {runs} runs (load average {os.getloadavg()[0]:.2f}):\n"
          f"   without the bridge: {', '.join(f'{r:.0f}' for r in without)}  (median {med(without):.0f})\n"
          f"   bridge + 1 client reading >= 90 % of the states: {', '.join(f'{r:.0f}' for r in with_client)}  "
          f"(median {med(with_client):.0f})\n"
          f"   runs whose client subscribed too late to read (not counted): {', '.join(f'{r:.0f}' for r in late) or '-'}\n"
          f"   ratio of the medians: {med(with_client) / med(without):.2f} (goal >= 0.8)")


# --- the pure parts ---------------------------------------------------------------------------
def test_live_address():
    from mhems_ros.errors import LaunchError
    from mhems_ros.transport.live import is_loopback, parse_live_address, resolve_port

    assert parse_live_address("8765") == ("127.0.0.1", 8765)
    assert parse_live_address("0.0.0.0:9000") == ("0.0.0.0", 9000)
    assert parse_live_address("[::1]:1") == ("::1", 1)
    assert is_loopback("127.0.0.1") and not is_loopback("0.0.0.0")
    assert 0 < resolve_port("127.0.0.1", 0) < 65536 and resolve_port("127.0.0.1", 8765) == 8765
    for bad, match in (("x", "not a number"), (":80", "empty host"), ("1:70000", "not in 0..65535")):
        with pytest.raises(LaunchError, match=match):
            parse_live_address(bad)


def test_latest_queue_keeps_the_latest_and_counts_drops():
    from mhems_ros.transport.live import LatestQueue

    q = LatestQueue(3)
    for i in range(5):
        q.push(i)
    assert q.pop_all() == [2, 3, 4] and q.dropped == 2 and q.pushed == 5 and len(q) == 0
    q.push(9)
    assert q.pop_all() == [9] and q.dropped == 2


@pytest.mark.realtime
@pytest.mark.ros
def test_mhems_live_attaches_to_a_running_run(tmp_path, ros_domain_id, ros_node):
    """``mhems live --run-id ID --port 0`` on a real-time run already going (rtf 20: 12 s of
    run): the states it forwards are consecutive steps of that run; Ctrl-C ends the bridge,
    not the run."""
    import signal
    import sys

    from mhems.names import TOPIC_STATE
    from mhems_interfaces.msg import PlantState
    from mhems_ros.transport.cdr import FlatCodec

    from emulation_helpers import StatsWatcher, finish, start_emulate

    cycle = write_cycle_window(tmp_path, "nedc", 240)
    run = start_emulate(["--cycle", str(cycle), "--setting", "hybrid-cold", "--strategy", "rule-based",
                         "--clock", "realtime", "--rtf", "20", "--no-record"], ros_domain_id, run_id="livetest")
    # attach once it runs (a bridge already there would hold the id: the run refuses it)
    StatsWatcher(ros_node("live_test_watcher"), "livetest").wait_for(lambda st: st.steps > 0, 90, run)
    live = subprocess.Popen([sys.executable, "-m", "mhems_ros.cli", "live", "--run-id", "livetest", "--port", "0",
                             "--domain-id", str(ros_domain_id)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=child_env(ros_domain_id), cwd=REPO, start_new_session=True)
    try:
        first = live.stderr.readline()
        m = PORT_RE.search(first.replace("mhems live: run livetest on", "live on"))
        assert m, first
        got = asyncio.run(_watch_states(int(m.group(2)), 100, [TOPIC_STATE], timeout_s=40))
    finally:
        os.killpg(live.pid, signal.SIGINT)
        live_out, live_err = live.communicate(timeout=20)
    code, s, log = finish(run, timeout_s=90)
    assert code == 0 and s["run_id"] == "livetest", log
    assert live.returncode == 0, live_err
    codec = FlatCodec(PlantState)
    steps = [codec.decode(p)[codec.slot("step")] for p in got["payloads"]]
    assert len(steps) == 100 and steps == list(range(steps[0], steps[0] + 100)), steps
