"""Benchmark of the closed loop across three processes (player, plant, EMS), full NEDC.

* lockstep: real-time factor (cycle s per wall s of the stepping loop), loop time, command
  latency; goal >= 1000x (1180 s of cycle in < 1.2 s of loop time);
* real time at rtf 100, 200, 500: deadline misses (goal 0 up to 200), achieved rtf, fuel
  against offline, exit code, and the command latency p50/p99.

Prints the figures (``make bench`` runs pytest with ``-s``) with the CPU seconds each node
used and the machine's load average, which these figures depend on.
"""
from __future__ import annotations

import os

import pytest

from emulation_helpers import run_emulate, solve_policy

pytestmark = [pytest.mark.ros, pytest.mark.bench]

RUNS = int(os.environ.get("MHEMS_BENCH_RUNS", "3"))


@pytest.fixture(scope="module")
def nedc_policy(tmp_path_factory):
    d = tmp_path_factory.mktemp("bench")
    return solve_policy("nedc", "hybrid-cold", True, d / "nedc_hybrid_cold.npz")


def _line(s: dict) -> str:
    cpu = ", ".join(f"{k.replace('mhems_', '')} {v:.2f}" for k, v in s["cpu_s"].items() if v is not None)
    return (f"rtf {s['rtf']:8.1f}  loop {s['loop_time_s']:6.3f} s  latency p50/p99/max {s['latency_ms_p50']:.3f}/"
            f"{s['latency_ms_p99']:.3f}/{s['latency_ms_max']:.3f} ms  misses {s['deadline_misses']}  "
            f"cpu s [{cpu}]")


def test_bench_lockstep_nedc(nedc_policy, ros_domain_id):
    results = []
    for _ in range(RUNS):
        code, s, log = run_emulate(["--cycle", "nedc", "--setting", "hybrid-cold", "--policy", str(nedc_policy),
                                    "--clock", "lockstep", "--no-record"], ros_domain_id, timeout_s=300)
        assert code == 0, log
        assert s["steps"] == 1180 and s["fuel_rel_diff"] < 1e-9
        results.append(s)
    best = max(results, key=lambda s: s["rtf"])
    print(f"\n== lockstep NEDC, 3 processes, {RUNS} runs (load average {os.getloadavg()[0]:.2f}):")
    for s in results:
        print("   " + _line(s))
    print(f"   best: {best['rtf']:.0f}x real time, {best['loop_time_s']:.3f} s for 1180 steps "
          f"({1e3 * best['loop_time_s'] / 1180:.3f} ms/step); goal >= 1000x: "
          f"{'met' if best['rtf'] >= 1000 else 'NOT met'}")


def test_bench_lockstep_nedc_recorded(nedc_policy, ros_domain_id, tmp_path):
    code, s, log = run_emulate(["--cycle", "nedc", "--setting", "hybrid-cold", "--policy", str(nedc_policy),
                                "--clock", "lockstep", "--record", str(tmp_path / "b.mcap")], ros_domain_id,
                               timeout_s=300)
    assert code == 0, log
    print(f"\n== lockstep NEDC with the recorder (4 processes; load {os.getloadavg()[0]:.2f}):\n   " + _line(s))


@pytest.mark.parametrize("rtf", [100, 200, 500])
def test_bench_realtime_nedc(nedc_policy, ros_domain_id, rtf):
    """Real time at rtf 100 / 200 / 500 with the default miss bound (0): misses, achieved rtf,
    fuel against the offline simulation and the exit code (1 when there was a miss)."""
    code, s, log = run_emulate(["--cycle", "nedc", "--setting", "hybrid-cold", "--policy", str(nedc_policy),
                                "--clock", "realtime", "--rtf", str(rtf), "--no-record"], ros_domain_id,
                               timeout_s=300)
    assert s is not None and s["steps"] == 1180, log
    assert code == (0 if s["deadline_misses"] == 0 else 1), log  # the bound: realtime.max_deadline_misses = 0
    fuel = 100 * (s["fuel_g"] - s["offline_fuel_g"]) / s["offline_fuel_g"]
    print(f"\n== real time rtf {rtf}, NEDC (period {1000 / rtf:g} ms; load {os.getloadavg()[0]:.2f}):\n   "
          + _line(s) + f"\n   misses {s['deadline_misses']} of 1180 (goal 0), achieved rtf {s['rtf']:.1f}, "
          f"fuel {fuel:+.3f} % vs offline, exit {code}")


def test_bench_platform_jitter():
    """What the machine itself allows: a SCHED_FIFO thread sleeping 1 ms for 6 s, the overshoot.
    On this 2-core VM (loaded by other jobs, 1-3 % steal) it reached 23-28 ms a few times per
    6 s: a real-time period shorter than that cannot be met every time, whatever the loop does."""
    import subprocess
    import sys

    code = ("import os, time\n"
            "try:\n    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))\nexcept OSError:\n    pass\n"
            "w = []\nt_end = time.perf_counter() + 6\n"
            "while time.perf_counter() < t_end:\n"
            "    t = time.perf_counter(); time.sleep(0.001); w.append(time.perf_counter() - t - 0.001)\n"
            "w.sort()\n"
            "print(f'{len(w)} sleeps: overshoot p99 {w[int(len(w) * 0.99)] * 1e3:.3f} ms, max {w[-1] * 1e3:.2f} ms, '\n"
            "      f'> 2 ms {sum(x > 0.002 for x in w)}, > 5 ms {sum(x > 0.005 for x in w)}')\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60).stdout
    print(f"\n== platform: SCHED_FIFO 1 ms sleeps (load {os.getloadavg()[0]:.2f}): {out.strip()}")
