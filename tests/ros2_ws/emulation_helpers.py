"""Helpers of the emulation tests (not a test module): short cycles, real DP policies,
running ``mhems emulate`` as a subprocess, watching a run from the test's own node."""
from __future__ import annotations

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


def finish(proc: subprocess.Popen, timeout_s: float = 120.0) -> tuple[int, dict | None, str]:
    out, err = proc.communicate(timeout=timeout_s)
    try:
        summary = json.loads(out) if out.strip() else None
    except json.JSONDecodeError:
        summary = None
    return proc.returncode, summary, err + out


class StatsWatcher:
    """The test's own subscription to the run's ``/mhems/<run_id>/stats`` (latched) on a test
    context (``run_id`` None: ``/mhems/stats``, nodes started without the launcher)."""

    def __init__(self, node: Any, run_id: str | None = None) -> None:
        from rclpy.executors import SingleThreadedExecutor

        from mhems_interfaces.msg import EmulationStats
        from mhems.names import TOPIC_STATS
        from mhems_ros.qos import latched_qos
        from mhems_ros.run_id import run_name

        self.last: Any = None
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
                raise AssertionError(f"emulation ended early (exit {proc.returncode}): "
                                     f"{proc.stderr.read() if proc.stderr else ''}")
        raise AssertionError(f"timed out after {timeout_s} s; last stats: {self.last}")


def read_topic(bag: Path, topic: str) -> list[Any]:
    from mhems.bag.reader import read_messages

    return [m for _log, _pub, m in read_messages(bag, topic)]
