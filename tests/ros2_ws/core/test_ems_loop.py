"""The EMS node's decision path without ROS (``mhems_ros.core.ems_loop``): a strategy answers
step k, a swap takes effect at its step, a missing or bad preview falls back and is counted,
and a DP policy built by ``make_strategy`` closes the loop with the plant's core as offline.

No rclpy (``test_plant_loop.test_the_core_imports_no_rclpy`` imports both cores alone).
"""

from __future__ import annotations

import numpy as np
import pytest

from mhems.strategies import Command, make_strategy
from mhems_ros.core.ems_loop import (
    PREVIEW_BUFFER_STEPS, ActiveStrategy, Decision, EmsLoop, Ready, Waiting, warm_up,
)


class Clock:
    """A clock the test moves."""

    def __init__(self, t: float = 100.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


class Ticks:
    """A clock that returns the given times one after the other."""

    def __init__(self, times: list[float]) -> None:
        self._it = iter(times)

    def __call__(self) -> float:
        return next(self._it)


class Fake:
    """A causal strategy that answers every step with ``answer`` and records its calls."""

    needs_preview = False
    source = None
    cycle_sha256 = None

    def __init__(self, name: str = "fake", answer: Command = Command(2, 0.5, True), needs_demand: bool = True,
                 sha256: str = "a" * 64) -> None:
        self.name, self.answer, self.needs_demand, self.sha256 = name, answer, needs_demand, sha256
        self.calls: list[tuple] = []

    def command(self, k, state, speed_m_s, accel_m_s2):
        self.calls.append((k, tuple(state), speed_m_s, accel_m_s2))
        return self.answer


class FakePreview(Fake):
    """The preview contract of ``mpc``: ``set_preview`` refuses one of another horizon; a step
    decided without a valid preview of its own is counted in ``preview_fallbacks``."""

    needs_preview = True

    def __init__(self, horizon_steps: int = 3, **kw) -> None:
        super().__init__(**kw)
        self.horizon_steps = horizon_steps
        self.preview_fallbacks = 0
        self._k, self.preview = -1, None

    def set_preview(self, k, speeds):
        if len(speeds) != self.horizon_steps:
            self._k, self.preview = -1, None
            return False
        self._k, self.preview = k, speeds
        return True

    def command(self, k, state, speed_m_s, accel_m_s2):
        if self.preview is None or self._k != k:
            self.preview_fallbacks += 1
        return super().command(k, state, speed_m_s, accel_m_s2)


def _loop(strategy, **kw) -> EmsLoop:
    return EmsLoop(ActiveStrategy(strategy, "/tmp/x"), 1.0, **kw)


def _answer(loop: EmsLoop, k: int, state=(1000.0, 2, 25.0)) -> Decision:
    """What the node does for the state of step k: swap boundary, inputs, decision."""
    loop.begin_step(k)
    ready = loop.inputs(k)
    assert isinstance(ready, Ready), ready
    d = loop.decide(k, *state, ready)
    loop.sent()
    return d


# --- the decision path -------------------------------------------------------------------------
def test_the_strategy_answers_the_state_and_demand_of_step_k():
    s = Fake(answer=Command(1, 0.0, True))
    loop = _loop(s)
    loop.add_demand(7, 12.5, -0.25)
    assert loop.begin_step(7) is None
    ready = loop.inputs(7)
    assert ready == Ready(12.5, -0.25, None, False)
    d = loop.decide(7, 50_000.0, 3, 40.0, ready)
    assert (d.mode, d.sigma, d.feasible, d.sha256) == (1, 0.0, True, "a" * 64)
    assert s.calls == [(7, (50_000.0, 3, 40.0), 12.5, -0.25)]
    assert 7 not in loop.demand and len(loop.decision_ms) == 1 and loop.infeasible_decisions == 0


def test_an_infeasible_answer_is_counted():
    loop = _loop(Fake(answer=Command(3, 0.0, False)))
    loop.add_demand(0, 0.0, 0.0)
    assert not _answer(loop, 0).feasible
    assert loop.infeasible_decisions == 1 and loop.commands == 1


def test_a_strategy_that_needs_the_demand_waits_for_it_and_says_so_once_a_second():
    mono = Clock()
    loop = _loop(Fake(), monotonic=mono)
    assert loop.inputs(3) == Waiting("demand", False)
    mono.t += 0.5
    assert loop.inputs(3) == Waiting("demand", False)
    mono.t += 0.6  # over a second since the wait began: log it
    assert loop.inputs(3) == Waiting("demand", True)
    mono.t += 0.5
    assert loop.inputs(3) == Waiting("demand", False)
    loop.add_demand(3, 4.0, 1.0)
    assert loop.inputs(3) == Ready(4.0, 1.0, None, False)


def test_a_strategy_that_carries_its_inputs_does_not_wait_for_the_demand():
    s = Fake(needs_demand=False)
    loop = _loop(s)
    _answer(loop, 0)
    assert s.calls[0][2:] == (0.0, 0.0)


def test_decision_time_statistics():
    """Decisions of 1..100 ms: nearest-rank p50 = 50, p99 = 99."""
    times = []
    for i in range(1, 101):
        times += [float(i), i + i * 1e-3]
    loop = _loop(Fake(needs_demand=False), clock=Ticks(times))
    for k in range(100):
        _answer(loop, k)
    st = loop.stats()
    assert (st.steps, st.policy_swaps, st.preview_fallbacks) == (100, 0, 0)
    assert (st.ems_decision_ms_p50, st.ems_decision_ms_p99) == pytest.approx((50.0, 99.0))


# --- swaps -------------------------------------------------------------------------------------------
def test_a_swap_takes_effect_at_the_step_it_names():
    old, new = Fake("old", needs_demand=False), Fake("new", needs_demand=False, sha256="b" * 64)
    loop = _loop(old)
    assert loop.next_step() == 0
    shas = []
    for k in range(10):
        if k == 4:  # scheduled while step 3 is answered (the service thread): effective at 4
            eff, superseded = loop.schedule(ActiveStrategy(new, "/tmp/new"))
            assert (eff, superseded) == (4, None)
        swapped = loop.begin_step(k)
        assert (swapped is not None) == (k == 4)
        shas.append(loop.decide(k, 0.0, 2, 20.0, loop.inputs(k)).sha256)
    assert [c[0] for c in old.calls] == [0, 1, 2, 3] and [c[0] for c in new.calls] == [4, 5, 6, 7, 8, 9]
    assert shas == ["a" * 64] * 4 + ["b" * 64] * 6
    assert loop.swaps == 1 and loop.active.name == "new" and loop.next_step() == 10


def test_the_later_of_two_swaps_before_a_boundary_wins():
    loop = _loop(Fake("run", needs_demand=False))
    loop.begin_step(5)
    a, b = ActiveStrategy(Fake("a"), "/a"), ActiveStrategy(Fake("b"), "/b")
    assert loop.schedule(a) == (6, None)
    assert loop.schedule(b) == (6, a)  # a is superseded (the node reports it)
    assert loop.begin_step(6) is b and loop.active is b and loop.swaps == 1


# --- previews ---------------------------------------------------------------------------------------
def test_a_preview_is_handed_over_before_the_decision():
    s = FakePreview(needs_demand=False)
    loop = _loop(s)
    p = np.array([1.0, 2.0, 3.0])
    loop.add_preview(0, 1.0, p)
    ready = loop.inputs(0)
    assert ready.speeds is p
    loop.decide(0, 0.0, 2, 20.0, ready)
    assert s.preview is p and loop.preview_fallbacks == 0 and 0 not in loop.previews


@pytest.mark.parametrize("case", ["missing", "other step length", "other horizon"])
def test_a_missing_or_bad_preview_falls_back_and_is_counted(case):
    s = FakePreview(needs_demand=False)
    loop = _loop(s)  # preview_wait_s 0 (real time): never waits
    if case == "other step length":
        loop.add_preview(0, 0.5, np.ones(3))  # kept as malformed: not handed over
    elif case == "other horizon":
        loop.add_preview(0, 1.0, np.ones(5))  # handed over, refused by the strategy
    d = _answer(loop, 0)
    assert d.mode == 2 and loop.preview_fallbacks == 1
    assert s.preview is None


def test_lockstep_waits_for_a_preview_that_may_still_come_then_decides_without_it():
    mono = Clock()
    s = FakePreview(needs_demand=False)
    loop = _loop(s, preview_wait_s=0.5, monotonic=mono)
    assert loop.inputs(0) == Waiting("preview")
    mono.t += 0.3
    assert loop.inputs(0) == Waiting("preview")
    mono.t += 0.3
    ready = loop.inputs(0)
    assert ready == Ready(0.0, 0.0, None, True)  # timed out: the node logs it
    loop.decide(0, 0.0, 2, 20.0, ready)
    assert loop.preview_fallbacks == 1
    # once a later step's preview is there, the one of step 1 will not come: no wait
    loop.add_preview(2, 1.0, np.ones(3))
    assert loop.inputs(1) == Ready(0.0, 0.0, None, False)


def test_preview_fallbacks_are_summed_over_swaps():
    first, second = FakePreview(needs_demand=False), FakePreview(needs_demand=False)
    loop = _loop(first)
    _answer(loop, 0)
    _answer(loop, 1)
    loop.schedule(ActiveStrategy(second, "/b"))
    _answer(loop, 2)
    assert (first.preview_fallbacks, second.preview_fallbacks, loop.preview_fallbacks) == (2, 1, 3)
    assert loop.stats().preview_fallbacks == 3


def test_the_preview_buffer_is_bounded():
    loop = _loop(FakePreview(needs_demand=False))
    for k in range(PREVIEW_BUFFER_STEPS + 2):
        loop.add_preview(k, 1.0, np.ones(3))
    _answer(loop, 0)
    assert sorted(loop.previews) == list(range(PREVIEW_BUFFER_STEPS + 2 - PREVIEW_BUFFER_STEPS // 2,
                                               PREVIEW_BUFFER_STEPS + 2))


# --- a DP policy, built by the registry like every strategy -----------------------------------------------
@pytest.fixture(scope="module")
def solved(tmp_path_factory):
    """A real DP policy of the first 40 s of NEDC (coarse grids: about a second)."""
    from mhems.cycles import load_cycle
    from mhems.params import load_plant_params
    from mhems.settings import get_setting
    from mhems_offline import DPProblem, load_dp_grids, solve

    c = load_cycle("nedc")
    path = tmp_path_factory.mktemp("cycle") / "nedc40.csv"
    path.write_text("time_s,speed_kmh\n" + "".join(f"{int(t)},{float(v)!r}\n" for t, v in
                                                 zip(c.time_s[:41], c.speed_kmh[:41])))
    cycle = load_cycle(path)
    grids = load_dp_grids().with_steps(energy_step_j=5000.0, temp_step_k=5.0, sigma_step=0.25)
    res = solve(DPProblem(cycle, get_setting("hybrid-cold"), load_plant_params(), grids, with_theta=True),
                simulate_forward=False)
    assert res.success, res.message
    return cycle, res


def test_dp_policy_is_made_by_the_registry_like_every_strategy(solved):
    cycle, res = solved
    plant, pol = res.problem.plant, res.policy
    active = ActiveStrategy(make_strategy("dp-policy", plant, policy=pol, cycle_sha256=cycle.sha256), "/p.npz")
    assert active.name == "dp-policy" and active.policy is pol and active.sha256 == pol.sha256
    assert not active.needs_demand and active.set_preview is None
    warm_up(active)  # the compiled kernel, loaded before the loop
    x0 = tuple(res.problem.initial_state)
    d = _answer(EmsLoop(active, 1.0), 0, x0)
    assert (d.mode, d.sigma, d.feasible) == tuple(make_strategy("dp-policy", plant, policy=pol).command(0, x0, 0, 0))
    assert d.feasible


def test_dp_policy_runs_a_decision_function_handed_to_it(solved):
    """The EMS's swap hands the strategy the decider prepared on its policy worker's arrays."""
    _cycle, res = solved
    calls = []

    def prepared(k, e, p, t):
        calls.append((k, e, p, t))
        return 2, 0.25, True

    s = make_strategy("dp-policy", res.problem.plant, policy=res.policy, decide=prepared)
    assert s.command(3, (1.0, 2, 20.0), 0.0, 0.0) == Command(2, 0.25, True)
    assert calls == [(3, 1.0, 2, 20.0)]


def test_lockstep_cores_reproduce_the_offline_simulation_of_a_policy(solved):
    """Both cores in closed loop, every command in time: the offline simulation of the policy
    (``mhems.simulate`` with the same strategy), step for step -- what a lockstep emulation
    must give."""
    from mhems.simulate import simulate
    from mhems_ros.core.plant_loop import PlantLoop, Reference
    from mhems_ros.core.node_config import FallbackRule

    cycle, res = solved
    plant, pol, x0 = res.problem.plant, res.policy, res.problem.initial_state
    tr = simulate(cycle, plant, x0, make_strategy("dp-policy", plant, policy=pol).controller())
    n = cycle.n_steps
    ploop = PlantLoop(plant, x0, FallbackRule.HOLD_LAST)
    for k in range(n):
        ploop.on_reference(cycle.name, cycle.sha256, Reference(k, n, float(cycle.time_s[k]),
                                                               float(cycle.step_speed_m_s[k]),
                                                               float(cycle.step_accel_m_s2[k])))
    ploop.start()
    ems = EmsLoop(ActiveStrategy(make_strategy("dp-policy", plant, policy=pol), "/p.npz"), 1.0)
    modes = []
    for k in range(n):
        ref = ploop.refs[k]
        ems.add_demand(k, ref.speed_m_s, ref.accel_m_s2)
        x = ploop.x
        d = _answer(ems, k, (x.rotor_energy_j, int(x.mode_prev), x.temp_powertrain_c))
        ploop.on_command(k, d.mode, d.sigma, 0.0)
        modes.append(ploop.advance(ploop.lockstep_command(k), ref).result.mode)
    assert modes == [int(m) for m in tr.mode]
    assert ploop.fuel_g == pytest.approx(tr.fuel_g, rel=1e-12) and ploop.fuel_g > 0.0
    assert (ploop.deadline_misses, ploop.fallback_steps, ems.commands) == (0, 0, n)
