"""A run talks only to its own machine: no socket of any process of a run (launcher, player,
plant, EMS, recorder, the EMS's policy worker, a ``mhems policy load`` client) is bound to an
address other than the loopback, in lockstep and in real time (docs/EMULATION.md, "Network").

The sockets are read with ``ss`` (iproute2) while the run goes on, for the process tree of
the launcher and of the client; a run's processes that hold no socket at all would make the
check vacuous, so the test also asserts that it saw the sockets of every node.
"""
from __future__ import annotations

import ipaddress
import os
import shutil
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from emulation_helpers import REPO, child_env, descendants, finish, start_emulate, write_cycle_window

pytestmark = pytest.mark.ros

#: the modules of a run's node processes, as they appear in their command lines
NODE_MODULES = ("mhems_ros.nodes.recorder", "mhems_ros.nodes.ems", "mhems_ros.nodes.cycle_player",
                "mhems_ros.nodes.plant")


def local_address(field: str) -> str:
    """The address part of ``ss``'s "Local Address:Port" column (``[::1]:7400`` -> ``::1``,
    ``127.0.0.1%lo:7400`` -> ``127.0.0.1``, ``*:7400`` -> ``*``)."""
    addr = field.rsplit(":", 1)[0]
    addr = addr.strip("[]")
    return addr.split("%", 1)[0]


def is_loopback(addr: str) -> bool:
    """True for 127.0.0.0/8 and ::1 (also as ::ffff:127.x); False for 0.0.0.0, ::, ``*``, a
    multicast group or an interface's address."""
    try:
        ip = ipaddress.ip_address(addr)
    except ValueError:  # "*": every address
        return False
    if isinstance(ip, ipaddress.IPv6Address) and ip.ipv4_mapped is not None:
        ip = ip.ipv4_mapped
    return ip.is_loopback


def parse_ss(text: str, proto: str) -> list[tuple[str, str, list[int]]]:
    """``(proto, local address, pids)`` of each line of ``ss -H -apn``."""
    import re

    out = []
    for line in text.splitlines():
        fields = line.split()
        if len(fields) < 5:
            continue
        pids = [int(p) for p in re.findall(r"pid=(\d+)", line)]
        out.append((proto, local_address(fields[3]), pids))
    return out


def test_parse_ss_and_loopback():
    """The parser and the rule on lines as ``ss`` prints them: the check can fail."""
    text = ('UNCONN 0 0 0.0.0.0:7400 0.0.0.0:* users:(("python",pid=11,fd=9))\n'
            'UNCONN 0 0 127.0.0.1:7411 0.0.0.0:* users:(("python",pid=12,fd=11),("python",pid=13,fd=11))\n'
            'UNCONN 0 0 192.0.2.2:51234 0.0.0.0:* users:(("python",pid=11,fd=10))\n'
            'UNCONN 0 0 239.255.0.1:7400 0.0.0.0:* users:(("python",pid=11,fd=12))\n'
            'UNCONN 0 0 [::1]:7412 [::]:* users:(("python",pid=14,fd=3))\n'
            'UNCONN 0 0 *:7413 *:* users:(("python",pid=15,fd=3))\n')
    rows = parse_ss(text, "udp")
    assert [(a, p) for _, a, p in rows] == [("0.0.0.0", [11]), ("127.0.0.1", [12, 13]), ("192.0.2.2", [11]),
                                            ("239.255.0.1", [11]), ("::1", [14]), ("*", [15])]
    assert [is_loopback(a) for _, a, _ in rows] == [False, True, False, False, True, False]
    assert is_loopback("127.0.0.53") and is_loopback("::ffff:127.0.0.1") and not is_loopback("::")


def test_dds_env_binds_loopback_unless_any(monkeypatch):
    from mhems_ros.transport import network

    base = {"ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST", "ROS_LOCALHOST_ONLY": "1", "X": "y"}
    env = network.dds_env(base)
    profile = str(network.LOOPBACK_PROFILE)
    assert env["FASTRTPS_DEFAULT_PROFILES_FILE"] == env["FASTDDS_DEFAULT_PROFILES_FILE"] == profile
    assert env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "SYSTEM_DEFAULT" and "ROS_LOCALHOST_ONLY" not in env
    assert env["X"] == "y" and base["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"  # a copy
    udp = network.dds_env(base, shared_memory=False)
    assert udp["FASTRTPS_DEFAULT_PROFILES_FILE"] == str(network.UDP_LOOPBACK_PROFILE)
    for profile in network.PROFILES:  # shipped, and allowing 127.0.0.1 only
        text = profile.read_text()
        assert "<address>127.0.0.1</address>" in text and "<useBuiltinTransports>false" in text
        assert "<metatrafficUnicastLocatorList>" in text  # so Fast DDS adds no multicast locator
    assert network.dds_env({**base, "MHEMS_NETWORK": "any"}) == {**base, "MHEMS_NETWORK": "any"}
    from mhems_ros.errors import LaunchError

    with pytest.raises(LaunchError, match="MHEMS_NETWORK='wifi': expected one of loopback, any"):
        network.dds_env({"MHEMS_NETWORK": "wifi"})


def test_node_process_keeps_the_launchers_profile_and_takes_the_default_otherwise():
    from mhems_ros.transport import network

    rt = network.dds_env({}, shared_memory=False)
    env = dict(rt)
    assert network.use_in_this_process(env) is (not network.dds_started_in_this_process())
    if not network.dds_started_in_this_process():
        assert env == rt  # a real-time node keeps its UDP-only profile
        foreign = {"FASTRTPS_DEFAULT_PROFILES_FILE": "/tmp/mine.xml", "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}
        assert network.use_in_this_process(foreign)
        assert foreign["FASTRTPS_DEFAULT_PROFILES_FILE"] == str(network.LOOPBACK_PROFILE)
        opened = {"MHEMS_NETWORK": "any", "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}
        assert not network.use_in_this_process(opened) and opened["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"


def test_loopback_environ_is_restored(monkeypatch):
    from mhems_ros.transport import network

    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    monkeypatch.delenv("FASTRTPS_DEFAULT_PROFILES_FILE", raising=False)
    before = dict(os.environ)
    with network.loopback_environ() as applied:
        if applied:  # no participant in this process yet
            assert os.environ["FASTRTPS_DEFAULT_PROFILES_FILE"] == str(network.LOOPBACK_PROFILE)
            assert os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "SYSTEM_DEFAULT"
        else:  # a participant exists: Fast DDS has read its profiles, the range must stay
            assert os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
    assert dict(os.environ) == before


def test_bad_network_is_refused_before_anything_runs(monkeypatch, capsys):
    from mhems_ros.cli import main

    monkeypatch.setenv("MHEMS_NETWORK", "everywhere")
    assert main(["emulate", "--cycle", "nedc", "--setting", "hybrid-cold", "--strategy", "rule-based",
                 "--clock", "lockstep", "--no-record"]) == 2
    err = capsys.readouterr().err
    assert "MHEMS_NETWORK='everywhere': expected one of loopback, any" in err and "Traceback" not in err


def _cmdline(pid: int) -> str:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return f.read().replace(b"\0", b" ").decode(errors="replace").strip()
    except OSError:
        return "?"


class SocketWatch:
    """Samples, every ``period_s`` while running, the sockets bound by the process trees of
    the roots given to :meth:`add` (``ss -H -uapn`` and ``-tapn``)."""

    def __init__(self, period_s: float = 0.2) -> None:
        self.ss = shutil.which("ss") or "/usr/sbin/ss"
        self.period_s = period_s
        self.roots: list[int] = []
        self.seen: dict[int, str] = {}  # pid -> command line, every process seen with a socket
        self.bad: dict[tuple[int, str, str], str] = {}  # (pid, proto, address) -> command line
        self.good: set[tuple[int, str]] = set()  # (pid, proto) with a loopback socket
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)

    def add(self, pid: int) -> None:
        self.roots.append(pid)

    def __enter__(self) -> "SocketWatch":
        assert os.path.exists(self.ss), ("`ss` (iproute2) is needed to list the run's sockets: "
                                         "apt-get install iproute2")
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(timeout=10)

    def sample(self) -> None:
        pids = set().union(*(descendants(r) for r in self.roots)) if self.roots else set()
        for proto, flag in (("udp", "-Huapn"), ("tcp", "-Htapn")):
            text = subprocess.run([self.ss, flag], capture_output=True, text=True, check=True).stdout
            for _, addr, owners in parse_ss(text, proto):
                for pid in set(owners) & pids:
                    cmd = self.seen.setdefault(pid, _cmdline(pid))
                    if is_loopback(addr):
                        self.good.add((pid, proto))
                    else:
                        self.bad[(pid, proto, addr)] = cmd

    def _loop(self) -> None:
        while not self._stop.is_set():
            self.sample()
            self._stop.wait(self.period_s)

    def report(self) -> str:
        return "\n".join(f"  pid {pid} {proto} bound to {addr}: {cmd[:160]}"
                         for (pid, proto, addr), cmd in sorted(self.bad.items()))

    def node_modules_seen(self) -> set[str]:
        return {m for cmd in self.seen.values() for m in NODE_MODULES if m in cmd}


@pytest.fixture(scope="module")
def cycle(tmp_path_factory) -> Path:
    return write_cycle_window(tmp_path_factory.mktemp("loopback"), "nedc", 200, stem="nedc200")


def _check(watch: SocketWatch, launcher_pid: int) -> None:
    assert not watch.bad, "sockets of the run bound to a non-loopback address:\n" + watch.report()
    # not vacuous: the launcher and every node were seen holding (loopback) sockets
    assert launcher_pid in watch.seen, f"no socket of the launcher seen; seen: {watch.seen}"
    assert watch.node_modules_seen() == set(NODE_MODULES), f"sockets seen only for {watch.seen}"


def test_lockstep_run_binds_loopback_only(cycle, tmp_path, ros_domain_id):
    # 200 steps with a 15 ms EMS delay: a loop of ~3 s, several samples of every node
    args = ["--cycle", str(cycle), "--setting", "hybrid-cold", "--strategy", "rule-based", "--clock", "lockstep",
            "--record", str(tmp_path / "run.mcap"), "--set", "ems.delay_ms=15"]
    with SocketWatch() as watch:
        proc = start_emulate(args, ros_domain_id)
        watch.add(proc.pid)
        code, s, log = finish(proc, 120.0)
        watch.sample()
    assert code == 0, log
    assert s["record_complete"], s["record_problem"]
    _check(watch, proc.pid)


@pytest.mark.realtime
def test_realtime_run_and_policy_client_bind_loopback_only(cycle, tmp_path, ros_domain_id):
    # rtf 20: a loop of 10 s; a `mhems policy load` started with the run waits for its EMS and
    # swaps the strategy (its client's sockets are watched too)
    rid = "loopbackrt"
    args = ["--cycle", str(cycle), "--setting", "hybrid-cold", "--strategy", "rule-based", "--clock", "realtime",
            "--rtf", "20", "--max-misses", "1000", "--record", str(tmp_path / "run.mcap")]
    with SocketWatch() as watch:
        proc = start_emulate(args, ros_domain_id, run_id=rid)
        watch.add(proc.pid)
        client = subprocess.Popen([sys.executable, "-m", "mhems_ros.cli", "policy", "load", "--strategy",
                                   "rule-based", "--run-id", rid, "--domain-id", str(ros_domain_id),
                                   "--timeout", "60"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                  text=True, env=child_env(ros_domain_id), cwd=REPO)
        watch.add(client.pid)
        try:
            client_out, _ = client.communicate(timeout=90)
        finally:
            code, s, log = finish(proc, 120.0)
        watch.sample()
    assert client.returncode == 0, client_out
    assert code == 0, log
    assert s["policy_swaps"] == 1, s["policy_events"]
    _check(watch, proc.pid)
    assert client.pid in watch.seen, "no socket of the policy client seen"
