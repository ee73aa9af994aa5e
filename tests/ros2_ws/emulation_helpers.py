"""Helpers of the emulation tests (not a test module): short cycles, real DP policies,
running ``mhems emulate`` as a subprocess, watching a run from the test's own node."""
from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[2]
#: coarse DP grids: a 200-step hybrid policy solves in about a second
TEST_GRID_STEPS = dict(energy_step_j=5000.0, temp_step_k=5.0, sigma_step=0.25)


def write_cycle_window(directory: Path, name: str = "nedc", seconds: int = 200,
                       stem: str | None = None) -> Path:
    """The first ``seconds`` s of a shipped cycle as a CSV of its own (``<stem>.csv``)."""
    from mhems.cycles import load_cycle

    c = load_cycle(name)
    path = directory / f"{stem or f'{name}{seconds}'}.csv"
    rows = ["time_s,speed_kmh"] + [f"{int(t)},{float(v)!r}" for t, v in zip(c.time_s[:seconds + 1],
                                                                      c.speed_kmh[:seconds + 1])]
    path.write_text("\n".join(rows) + "\n")
    return path


def solve_policy(cycle: str | Path, setting: str, with_theta: bool, out: Path) -> Path:
    """A real DP policy (mhems_offline, coarse grids) saved to ``out``."""
    from mhems.cycles import load_cycle
    from mhems.params import load_plant_params
    from mhems.settings import get_setting
    from mhems_offline import DPProblem, load_dp_grids, solve

    grids = load_dp_grids().with_steps(**TEST_GRID_STEPS)
    res = solve(DPProblem(load_cycle(cycle), get_setting(setting), load_plant_params(), grids,
                          with_theta=with_theta), simulate_forward=False)
    assert res.success, res.message
    res.policy.save(out)
    return out


def child_env(domain_id: int) -> dict[str, str]:
    env = os.environ.copy()
    env["ROS_DOMAIN_ID"] = str(domain_id)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    return env


def emulate_cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "mhems_ros.cli", "emulate", *args]


def run_emulate(args: list[str], domain_id: int, timeout_s: float = 120.0) -> tuple[int, dict | None, str]:
    """Run ``mhems emulate ARGS --json``; returns (exit code, summary or None, stderr)."""
    p = subprocess.run(emulate_cmd(*args, "--json", "--domain-id", str(domain_id)), capture_output=True,
                       text=True, timeout=timeout_s, env=child_env(domain_id), cwd=REPO)
    try:
        summary = json.loads(p.stdout) if p.stdout.strip() else None
    except json.JSONDecodeError:
        summary = None
    return p.returncode, summary, p.stderr + p.stdout


def start_emulate(args: list[str], domain_id: int, run_id: str | None = None) -> subprocess.Popen:
    """``mhems emulate ARGS --json`` in the background (its own session); ``run_id``: the run's
    ``--run-id`` (its topics are then ``/mhems/<run_id>/...``, see :class:`StatsWatcher`)."""
    extra = ["--run-id", run_id] if run_id else []
    return subprocess.Popen(emulate_cmd(*args, *extra, "--json", "--domain-id", str(domain_id)), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=child_env(domain_id), cwd=REPO,
                            start_new_session=True)


def _children(pid: int) -> list[int]:
    try:
        with open(f"/proc/{pid}/task/{pid}/children") as f:
            return [int(x) for x in f.read().split()]
    except OSError:
        return []


def alive(pid: int) -> bool:
    """True while ``pid`` runs (a zombie is not alive)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False



def descendants(pid: int) -> set[int]:
    """``pid`` and every process below it, now (from /proc)."""
    out, todo = set(), [pid]
    while todo:
        p = todo.pop()
        out.add(p)
        todo += _children(p)
    return out


def hung_diagnosis(proc: subprocess.Popen, timeout_s: float) -> str:
    """For a run that did not end: every Python stack of the launcher and of its node
    processes (``kill -USR1``, ``mhems_ros.transport.process.dump_stacks_on_sigusr1``), the tails of the
    nodes' logs, then everything killed, so that a hang neither leaks processes into the
    next test nor fails without saying where it hung."""
    import signal

    kids = _children(proc.pid)
    logs = {}
    for c in kids:
        with contextlib.suppress(OSError):
            logs[c] = os.readlink(f"/proc/{c}/fd/1")
    for pid in (proc.pid, *kids):
        with contextlib.suppress(OSError):
            os.kill(pid, signal.SIGUSR1)
    time.sleep(2.0)
    for pid in (proc.pid, *kids):
        with contextlib.suppress(OSError):
            os.killpg(pid, signal.SIGKILL)
    for pid in kids:  # not the test's children: wait until the kernel has them gone (or a zombie)
        end = time.monotonic() + 10.0
        while time.monotonic() < end and alive(pid):
            time.sleep(0.05)
    try:
        out, err = proc.communicate(timeout=10)
    except subprocess.TimeoutExpired:
        out, err = "", "(no output)"
    parts = [f"mhems emulate did not end within {timeout_s:.0f} s; its stderr (stacks on SIGUSR1):", err[-20000:],
             out[-2000:]]
    for c, path in logs.items():
        try:
            text = Path(path).read_text(errors="replace")
        except OSError as exc:
            text = f"({exc})"
        parts += [f"--- node process {c}, {path} (tail):", text[-8000:]]
    return "\n".join(parts)


def finish(proc: subprocess.Popen, timeout_s: float = 120.0) -> tuple[int, dict | None, str]:
    """Wait for a run of :func:`start_emulate`; (exit code, summary or None, stderr + stdout).
    A run that does not end within ``timeout_s`` fails the test with its stacks
    (:func:`hung_diagnosis`)."""
    try:
        out, err = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        raise AssertionError(hung_diagnosis(proc, timeout_s)) from None
    try:
        summary = json.loads(out) if out.strip() else None
    except json.JSONDecodeError:
        summary = None
    if proc.returncode == 0 and summary is None:  # `--json` promises one JSON document on stdout
        raise AssertionError(f"exit 0 without a JSON summary on stdout: {out[-4000:]!r}\nstderr: {err[-4000:]}")
    return proc.returncode, summary, err + out


class StatsWatcher:
    """The test's own subscription to the run's ``/mhems/<run_id>/stats`` (latched) on a test
    context (``run_id`` None: ``/mhems/stats``, nodes started without the launcher)."""

    def __init__(self, node: Any, run_id: str | None = None) -> None:
        from rclpy.executors import SingleThreadedExecutor

        from mhems_interfaces.msg import EmulationStats
        from mhems.names import TOPIC_STATS
        from mhems_ros.transport.qos import latched_qos
        from mhems_ros.transport.run_id import run_name

        self.last: Any = None
        self.node = node
        node.create_subscription(EmulationStats, run_name(TOPIC_STATS, run_id), self._on, latched_qos(1))
        self.executor = SingleThreadedExecutor(context=node.context)
        self.executor.add_node(node)

    def _on(self, msg: Any) -> None:
        self.last = msg

    def wait_for(self, predicate, timeout_s: float, proc: subprocess.Popen | None = None) -> Any:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.executor.spin_once(timeout_sec=0.05)
            if self.last is not None and predicate(self.last):
                return self.last
            if proc is not None and proc.poll() is not None:
                err = proc.stderr.read() if proc.stderr else ""
                out = proc.stdout.read() if proc.stdout else ""  # the run's JSON: its `problems`
                raise AssertionError(f"emulation ended early (exit {proc.returncode}): {err}\n{out}")
        raise AssertionError(f"timed out after {timeout_s} s; last stats: {self.last}")


def set_ems_delay(watch: StatsWatcher, run_id: str | None, delay_ms: float, proc: subprocess.Popen,
                  timeout_s: float = 30.0) -> bool:
    """Set ``delay_ms`` of the EMS of run ``proc`` (``/mhems/<run_id>/mhems_ems``) through its
    parameter service, from the watcher's node. False if the run ended first (nothing left to
    speed up); fails the test if the live EMS refuses it or does not answer.

    A test slows a lockstep run (``--set ems.delay_ms=...``) so that it is still going while
    the test makes its service calls; once they are made, ``delay_ms=0`` lets the rest of the
    run go at full speed: the fuel of a lockstep run does not depend on its pace."""
    from rclpy.parameter import Parameter
    from rclpy.parameter_client import AsyncParameterClient

    from mhems_ros.transport.run_id import run_namespace

    client = AsyncParameterClient(watch.node, f"{run_namespace(run_id)}/mhems_ems" if run_id else "/mhems_ems")
    deadline = time.monotonic() + timeout_s
    while not client.wait_for_services(timeout_sec=0.5):
        if proc.poll() is not None:
            return False
        assert time.monotonic() < deadline, f"no parameter services of the live EMS of run {run_id}"
    fut = client.set_parameters([Parameter("delay_ms", value=float(delay_ms))])
    while not fut.done() and proc.poll() is None and time.monotonic() < deadline:
        watch.executor.spin_until_future_complete(fut, timeout_sec=0.5)
    if not fut.done():
        assert proc.poll() is not None, f"ems delay_ms={delay_ms} of run {run_id}: no answer in {timeout_s} s"
        return False
    res = fut.result().results[0]
    assert res.successful, f"ems delay_ms={delay_ms} of run {run_id} refused: {res.reason}"
    return True


def read_topic(bag: Path, topic: str) -> list[Any]:
    from mhems.bag.reader import read_messages

    return [m for _log, _pub, m in read_messages(bag, topic)]


_PROBE = r"""
import json, os, signal, sys, time
try:
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(sys.argv[2])))
    policy = "SCHED_FIFO %s" % sys.argv[2]
except OSError as exc:
    policy = "normal scheduling (%s)" % exc
gaps, stop = [], []
signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
print("ready", flush=True)
last = time.monotonic()
while not stop:
    time.sleep(0.001)
    now = time.monotonic()
    if now - last > float(sys.argv[3]):
        gaps.append([round(time.time() - (now - last), 3), round(1e3 * (now - last), 1)])
    last = now
json.dump({"policy": policy, "gaps": gaps}, open(sys.argv[1], "w"))
"""


def _steal_ticks() -> int:
    with open("/proc/stat") as f:
        fields = f.readline().split()
    return int(fields[8]) if len(fields) > 8 else 0


class StallProbe:
    """A real-time witness for a test that asserts a real-time figure (a deadline miss).

    A child process at SCHED_FIFO ``priority`` (below the loop processes' 10 of
    params/nodes.yaml, so it never delays them; above every normal process) sleeps 1 ms at
    a time and records each wake-up later than ``gap_s`` (wall time of its start, length in
    ms), and the machine's steal time (/proc/stat) is read around it. If the loop missed a
    deadline while the witness saw a gap at the same time, no process could run: the machine
    (here a VM) stalled, not the loop's code. ``report()`` says so for an assertion message.
    """

    def __init__(self, directory: Path, priority: int = 5, gap_s: float = 0.02):
        self.out = Path(directory) / "stall_probe.json"
        self.priority, self.gap_s = priority, gap_s

    def __enter__(self) -> "StallProbe":
        self.steal0 = _steal_ticks()
        self.proc = subprocess.Popen([sys.executable, "-c", _PROBE, str(self.out), str(self.priority),
                                      str(self.gap_s)], stdout=subprocess.PIPE, text=True)
        self.proc.stdout.readline()  # "ready": it watches from now on
        self.t0 = time.time()
        return self

    def __exit__(self, *exc) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self.steal = _steal_ticks() - self.steal0
        try:
            self.result = json.loads(self.out.read_text())
        except (OSError, ValueError):
            self.result = {"policy": "?", "gaps": []}

    def report(self) -> str:
        r = self.result
        gaps = ", ".join(f"{ms:.0f} ms at t0+{t - self.t0:.2f} s" for t, ms in r["gaps"][:20]) or "none"
        return (f"stall probe ({r['policy']}): wake-ups later than {1e3 * self.gap_s:.0f} ms: {gaps}; "
                f"steal time over the run {self.steal} ticks (wall t0 {self.t0:.3f})")
