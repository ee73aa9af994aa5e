"""The plant node's loop without ROS (``mhems_ros.core.plant_loop``): the fallback rule, the
deadline accounting and the counters of ``EmulationStats``, on the real plant and its guard.

No rclpy: the core is imported alone, in a subprocess, and must not pull rclpy in.
"""

from __future__ import annotations

import dataclasses
import math
import re
import subprocess
import sys
from pathlib import Path

import pytest

from mhems.cycles import load_cycle
from mhems.params import load_plant_params
from mhems.settings import get_setting
from mhems.simulate import simulate
from mhems.strategies import make_strategy
from mhems_ros.core.plant_loop import (
    PlantLoop, PlantStats, RealtimeSchedule, Reference, miss_worth_logging, valid_command,
)
from mhems_ros.core.node_config import ENGINE_COMMAND, FallbackRule

REPO = Path(__file__).resolve().parents[3]
MSG_DIR = REPO / "ros2_ws" / "src" / "mhems_interfaces" / "msg"
CYCLE = ("nedc", "0" * 64)


class FakeClock:
    """A clock the test sets: arrivals, publications and the run's wall time on known values."""

    def __init__(self, t: float = 0.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


@pytest.fixture(scope="module")
def plant():
    setting = get_setting("hybrid-cold")
    params = setting.plant(load_plant_params())
    return params, setting.initial_state(params)


@pytest.fixture(scope="module")
def nedc():
    return load_cycle("nedc")


def _loop(plant, nedc, n: int = 20, fallback: FallbackRule = FallbackRule.HOLD_LAST, clock=None) -> PlantLoop:
    """A plant loop that has received the references of the first ``n`` NEDC steps."""
    params, x0 = plant
    loop = PlantLoop(params, x0, fallback, clock=clock or FakeClock())
    for k in range(n):
        ref = Reference(k, n, float(nedc.time_s[k]), float(nedc.step_speed_m_s[k]), float(nedc.step_accel_m_s2[k]),
                        k == n - 1)
        assert loop.on_reference(*CYCLE, ref)
    loop.start()
    loop.start_clock()
    return loop


#: a hybrid command (mode 2, half the power from the rotor): feasible at the first NEDC
#: acceleration with 60 kJ in the rotor, infeasible with an empty one (the cold start's)
HYBRID = (2, 0.5)
CHARGED_J = 60_000.0


def _at_first_acceleration(plant, nedc, n_more: int = 2, **kw) -> tuple[PlantLoop, int]:
    """A loop driven by engine up to the first NEDC acceleration k (rotor empty)."""
    k = _moving_step(nedc)
    loop = _loop(plant, nedc, n=k + n_more, **kw)
    for j in range(k):
        loop.advance(ENGINE_COMMAND, loop.refs[j])
    ref = loop.refs[k]
    assert not loop.plant.feasible(loop.x, HYBRID, ref.speed_m_s, ref.accel_m_s2)
    assert loop.plant.feasible(loop.x._replace(rotor_energy_j=CHARGED_J), HYBRID, ref.speed_m_s, ref.accel_m_s2)
    return loop, k


def _moving_step(nedc) -> int:
    """The first NEDC step with a positive power demand (accelerating)."""
    return next(k for k in range(nedc.n_steps) if nedc.step_accel_m_s2[k] > 0.5)


def test_the_core_imports_no_rclpy():
    code = ("import sys, mhems_ros.core, mhems_ros.core.plant_loop, mhems_ros.core.ems_loop; "
            "bad = [m for m in ('rclpy', 'mhems_interfaces') if m in sys.modules]; "
            "assert not bad, bad")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr


# --- the fallback rule ---------------------------------------------------------------------------
def test_missing_command_applies_engine_driving_when_nothing_was_applied_yet(plant, nedc):
    loop = _loop(plant, nedc)
    assert loop.lockstep_command(0) is None  # nothing arrived: a deadline miss
    step = loop.advance(None, loop.refs[0])
    assert step.fallback and step.command == ENGINE_COMMAND == (3, 0.0)
    assert (loop.deadline_misses, loop.fallback_steps, loop.k) == (1, 1, 1)


def test_hold_last_repeats_the_last_command_while_it_is_feasible(plant, nedc):
    loop, k = _at_first_acceleration(plant, nedc, n_more=3)
    loop.x = loop.x._replace(rotor_energy_j=CHARGED_J)
    loop.on_command(k, *HYBRID, 0.0)
    assert loop.advance(loop.lockstep_command(k), loop.refs[k]).command == HYBRID
    ref = loop.refs[k + 1]
    assert loop.plant.feasible(loop.x, HYBRID, ref.speed_m_s, ref.accel_m_s2)  # still, one step on
    step = loop.advance(None, ref)
    assert step.fallback and step.command == HYBRID and not step.result.infeasible


def test_hold_last_falls_back_to_engine_when_the_last_command_is_infeasible_now(plant, nedc):
    loop, k = _at_first_acceleration(plant, nedc)
    loop.last_cmd = HYBRID  # as if the plant had applied it a step ago; the rotor is empty now
    assert loop.fallback_command(loop.refs[k]) == ENGINE_COMMAND
    step = loop.advance(None, loop.refs[k])
    assert step.fallback and step.command == ENGINE_COMMAND


def test_engine_rule_ignores_the_last_command(plant, nedc):
    loop, k = _at_first_acceleration(plant, nedc, fallback=FallbackRule.ENGINE)
    loop.x = loop.x._replace(rotor_energy_j=CHARGED_J)
    loop.last_cmd = HYBRID
    assert loop.fallback_command(loop.refs[k]) == ENGINE_COMMAND
    loop.fallback = FallbackRule.HOLD_LAST  # a parameter update takes effect at once
    assert loop.fallback_command(loop.refs[k]) == HYBRID


@pytest.mark.parametrize("cmd", [(0, 0.5), (4, 0.5), (2, -0.1), (2, 1.5), (2, math.nan)])
def test_malformed_command_is_counted_and_replaced_by_the_fallback(plant, nedc, cmd):
    loop = _loop(plant, nedc)
    loop.on_command(0, *cmd, 0.0)
    step = loop.advance(loop.lockstep_command(0), loop.refs[0])
    assert step.invalid is not None and step.invalid[0] == cmd[0]
    assert step.fallback and step.command == ENGINE_COMMAND
    assert (loop.invalid_commands, loop.fallback_steps, loop.deadline_misses) == (1, 1, 0)


def test_valid_command_bounds():
    assert valid_command(1, 0.0) and valid_command(3, 1.0) and valid_command(2, 0.5)
    assert not any(valid_command(m, s) for m, s in ((0, 0.0), (4, 0.0), (2, -1e-9), (2, 1.0 + 1e-9),
                                                     (2, math.nan)))


def test_stale_commands_are_counted_and_dropped(plant, nedc):
    clock = FakeClock(1.0)
    loop = _loop(plant, nedc, clock=clock)
    for k in range(3):
        loop.mark_published(k)
        if k != 1:  # step 1: no command in time (the fallback is applied)
            loop.on_command(k, 3, 0.0, clock.t + 0.002)
        loop.advance(loop.lockstep_command(k), loop.refs[k])
    loop.on_command(1, 2, 0.5, clock.t + 0.005)  # the late answer to x(1): stale, its latency counts
    assert loop.stale_commands == 1 and 1 not in loop.cmds
    loop.mark_published(3)
    loop.on_command(3, 1, 0.0, clock.t + 0.001)
    loop.on_command(3, 2, 0.5, clock.t + 0.003)  # a second one for the same step: the first stays
    assert loop.stale_commands == 2 and loop.cmds[3][:2] == (1, 0.0)
    # step 0 ends the start handshake: not counted; then 2, the late 1 and the first of 3
    assert loop.latency_ms == pytest.approx([2.0, 5.0, 1.0])
    assert (loop.deadline_misses, loop.fallback_steps) == (1, 1)


def test_reference_of_another_cycle_is_ignored(plant, nedc):
    loop = _loop(plant, nedc, n=5)
    other = Reference(3, 5, 3.0, 1.0, 0.0)
    assert not loop.on_reference("udds", "1" * 64, other)
    assert loop.refs[3] is not other
    assert loop.cycle == CYCLE and loop.n_steps == 5


# --- the deadline accounting -------------------------------------------------------------------------
def test_lockstep_misses_equal_fallback_steps(plant, nedc):
    loop = _loop(plant, nedc, n=20)
    missing = {2, 3, 7, 11, 19}
    for k in range(20):
        if k not in missing:
            loop.on_command(k, 3, 0.0, 0.0)
        cmd = loop.lockstep_command(k)
        assert (cmd is None) == (k in missing)
        loop.advance(cmd, loop.refs[k])
    s = loop.stats(True)
    assert s.deadline_misses == s.fallback_steps == len(missing)
    assert s.steps == s.n_steps == 20 and s.finished


def test_realtime_late_and_missing_commands(plant, nedc):
    loop = _loop(plant, nedc)
    loop.on_command(0, 2, 0.5, 1.0)
    assert loop.realtime_command(0, deadline=1.0) == ((2, 0.5), "")  # on the deadline: in time
    assert loop.realtime_command(0, deadline=0.999) == (None, "late")
    assert loop.realtime_command(1, deadline=5.0) == (None, "missing")
    assert loop.deadline_misses == 2


def test_latency_percentiles_and_achieved_rtf(plant, nedc):
    """Latencies 1..100 ms (step 0's not counted): nearest-rank p50 = 50, p99 = 99, max = 100;
    101 steps of 1 s in 10.1 wall s: rtf 10."""
    clock = FakeClock(5.0)
    n = 101
    loop = _loop(plant, nedc, n=n, clock=clock)
    assert loop.t_start == 5.0
    for k in range(n):
        clock.t = 5.0 + k * 0.1
        loop.mark_published(k)
        loop.on_command(k, 3, 0.0, clock.t + k * 1e-3)  # step k answered after k ms
        if k == n - 1:
            clock.t = 5.0 + 10.1
        loop.advance(loop.lockstep_command(k), loop.refs[k])
    s = loop.stats(True)
    assert (s.latency_ms_p50, s.latency_ms_p99, s.latency_ms_max) == pytest.approx((50.0, 99.0, 100.0))
    assert s.rtf == pytest.approx(10.0)
    assert s.time_s == pytest.approx(float(nedc.time_s[0]) + n)
    clock.t = 1000.0  # after the end: the rtf stays the run's
    assert loop.stats(True).rtf == pytest.approx(s.rtf)


def test_stats_before_the_first_step(plant, nedc):
    s = _loop(plant, nedc).stats(False)
    assert (s.steps, s.rtf, s.latency_ms_p50, s.latency_ms_max, s.fuel_g) == (0, 0.0, 0.0, 0.0, 0.0)
    assert math.isnan(s.min_engine_on_s) and not s.finished


def test_miss_logging_is_thinned():
    assert [n for n in range(1, 401) if miss_worth_logging(n)] == [1, 2, 3, 4, 5, 100, 200, 300, 400]


def test_swaps_are_counted(plant, nedc):
    loop = _loop(plant, nedc)
    loop.count_swap()
    loop.count_swap()
    assert loop.stats(False).policy_swaps == 2


def test_stats_fields_are_those_of_the_message():
    """PlantStats carries EmulationStats' fields by name (the node copies them over)."""
    text = (MSG_DIR / "EmulationStats.msg").read_text()
    fields = {m.group(1) for m in re.finditer(r"^\s*\w[\w/]*\s+(\w+)", text, flags=re.M)}
    ours = {f.name for f in dataclasses.fields(PlantStats)} - {"time_s"}
    assert ours <= fields, ours - fields
    assert fields - ours == {"header", "preview_fallbacks", "ems_decision_ms_p50", "ems_decision_ms_p99"}


# --- the step: the same run as offline ----------------------------------------------------------------
def test_lockstep_loop_reproduces_the_offline_simulation(plant, nedc):
    """Every command in time: the loop is ``mhems.simulate.simulate`` step for step (the same
    GuardedPlant), so lockstep fuel equals offline."""
    params, x0 = plant
    n = nedc.n_steps
    tr = simulate(nedc, params, x0, make_strategy("rule-based", params).controller())
    strategy = make_strategy("rule-based", params)  # a fresh one: a strategy may carry state
    loop = _loop(plant, nedc, n=n)
    modes = []
    for k in range(n):
        ref = loop.refs[k]
        c = strategy.command(k, loop.x, ref.speed_m_s, ref.accel_m_s2)
        loop.on_command(k, c[0], c[1], 0.0)
        modes.append(loop.advance(loop.lockstep_command(k), ref).result.mode)
    assert modes == [int(m) for m in tr.mode]
    assert loop.fuel_g == pytest.approx(tr.fuel_g, rel=1e-12)
    s = loop.stats(True)
    assert (s.deadline_misses, s.fallback_steps, s.infeasible_steps) == (0, 0, int(tr.infeasible.sum()))
    d = tr.drivability()
    assert (s.engine_starts, s.mode_switches) == (d["engine_starts"], d["mode_switches"])
    assert loop.t_end is not None and loop.k == n


# --- the real-time schedule -----------------------------------------------------------------------------
def test_realtime_schedule_ticks_deadlines_and_rebase():
    sched = RealtimeSchedule(1.0, 10.0, t_start=100.0)  # period 0.1 s
    assert sched.period == pytest.approx(0.1)
    assert sched.tick(0) == 100.0 and sched.tick(5) == pytest.approx(100.5)
    # the EMS gets its fraction from the later of the tick and x(k)'s publication
    assert sched.deadline(5, None, 0.5) == pytest.approx(100.55)
    assert sched.deadline(5, 100.52, 0.5) == pytest.approx(100.57)
    assert sched.deadline(5, 100.4, 0.5) == pytest.approx(100.55)
    # within a period behind: no re-base
    assert not sched.overran(100.65, tick_next=100.6, k_next=6, t_pub_next=100.65)
    assert sched.tick(6) == pytest.approx(100.6)
    # more than a period behind: re-based on x(k_next)'s publication
    assert sched.overran(100.75, tick_next=100.6, k_next=6, t_pub_next=100.74)
    assert sched.tick(6) == pytest.approx(100.74) and sched.tick(7) == pytest.approx(100.84)
    sched.set_rtf(20.0, 7, 101.0)
    assert sched.period == pytest.approx(0.05) and sched.tick(9) == pytest.approx(101.1)
