"""The DP kernel (``solver._sweep``) against the kernel of solver version 3.0.0
(``kernel_ref.backward_ref``): the same bits.

The issue "A 4x faster DP kernel" allows ties within 1e-9 g in the control map and 1e-9
relative in J; the new kernel does the same floating-point operations in the same order
(docs/DP.md sec. 6), so these tests ask for more: every stage's float64 cost-to-go, the
control map, the dead-state counts and the quantised history equal bit for bit, and the
forward simulation of both gives the same fuel. Cases: the comfort constraints on (the
defaults of params/plant.yaml, dwell locks and penalties) and off, the hybrid and the
conventional car, a cold and a warm start, with and without theta, a tabulated-free
(Willans) plant on uniform axes (the fast paths) and non-uniform axes (``locate``'s
binary search, the kernel's other path), and 12 seeded random small problems (other
cycles, windows, grids, dwell times, penalties, rules). One whole cycle (NEDC, coarse grids)
is bit-equal in ``make test``; the default-grid NEDC (the benchmark problem, 48 s) in
``make bench``.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from mhems.settings import Setting, get_setting
from mhems_offline.dp.comfort import without_comfort
from mhems_offline.dp.problem import DPGrids, DPProblem
from mhems_offline.errors import SolverError
from mhems_offline.dp.solver import run_backward, solve


def _same(prob: DPProblem) -> None:
    ref = run_backward(prob, kernel="ref", keep_cost_to_go=True)
    new = run_backward(prob, kernel="fast", keep_cost_to_go=True)
    assert np.isfinite(ref["J"][0]).any()
    np.testing.assert_array_equal(new["J"], ref["J"])  # bit for bit (+inf where +inf)
    np.testing.assert_array_equal(new["U"], ref["U"])
    np.testing.assert_array_equal(new["dead"], ref["dead"])
    np.testing.assert_array_equal(new["Q"], ref["Q"])
    np.testing.assert_array_equal(new["q_off"], ref["q_off"])
    np.testing.assert_array_equal(new["q_scale"], ref["q_scale"])


def _modes(params, **modes):
    return dataclasses.replace(params, modes=dataclasses.replace(params.modes, **modes))


# (setting, comfort, with_theta, window of NEDC): launches, cruise, braking and standstill
CASES = [
    ("hybrid-cold", "default", True, (40, 70)),
    ("hybrid-cold", "none", True, (40, 70)),
    ("hybrid-warm", "default", True, (700, 730)),
    ("hybrid-cold", "default", False, (40, 70)),
    ("hybrid-cold", "every rule", True, (50, 80)),
    ("conventional-cold", "default", True, (40, 70)),
    ("conventional-warm", "default", True, (700, 730)),
]


@pytest.mark.parametrize("setting,comfort,with_theta,window", CASES,
                         ids=[f"{c[0]}-{c[1]}-{'theta' if c[2] else 'notheta'}" for c in CASES])
def test_fast_kernel_equals_reference(params, nedc, default_grids, setting, comfort, with_theta, window):
    plant = {"default": params, "none": without_comfort(params),
             "every rule": _modes(params, engine_on_min_s=4.0, engine_off_min_s=2.0, mode1_speed_max_kmh=40.0,
                                  switch_accel_max_m_s2=0.6)}[comfort]
    grids = default_grids.with_steps(5000.0, 5.0, 0.1)  # 31 x 13 states, 13 controls
    prob = DPProblem(nedc.window(*window), get_setting(setting), plant, grids, with_theta)
    _same(prob)


#: the comfort variants the random problems take in turn, so that each kind is covered
RANDOM_COMFORT = ("dwell", "rules", "forbidden switch", "none")
RANDOM_CYCLES = ("nedc", "wltc_class3b", "us06", "jc08", "ftp75", "hwfet")
N_RANDOM = 12


def _random_case(i: int) -> dict:
    """The ``i``-th random small problem (seeded: the same problems in every run)."""
    rng = np.random.default_rng(20261221 + i)
    steps = int(rng.integers(15, 46))
    case = {"cycle": RANDOM_CYCLES[int(rng.integers(len(RANDOM_CYCLES)))], "steps": steps,
            "start": float(rng.random()),
            "setting": ("hybrid-cold", "hybrid-warm", "conventional-cold", "conventional-warm")[int(rng.integers(4))],
            "with_theta": bool(rng.integers(2)), "comfort": RANDOM_COMFORT[i % len(RANDOM_COMFORT)],
            "non_uniform": i % 3 == 2,
            "energy_step_j": float(rng.choice([2500.0, 5000.0, 7500.0, 10000.0])),
            "temp_step_k": float(rng.choice([3.0, 4.0, 5.0, 6.0, 10.0])),
            "sigma_step": float(rng.choice([0.1, 0.125, 0.2, 0.25, 0.5])),
            "on_s": float(rng.integers(1, 7)), "off_s": float(rng.integers(0, 5)),
            "penalty_g": float(rng.choice([0.0, 0.3, 1.5])), "engage_j": float(rng.choice([0.0, 5000.0, 20000.0])),
            "speed_max_kmh": float(rng.choice([20.0, 40.0, 70.0])), "accel_max_m_s2": float(rng.choice([0.3, 0.6, 1.2])),
            "seed": 20261221 + i}
    return case


def _random_problem(case: dict, params, default_grids) -> DPProblem:
    from mhems.cycles import load_cycle

    md = params.modes
    pen = tuple(tuple(row) for row in md.switch_penalty_g)
    kind = case["comfort"]
    if kind == "none":
        plant = without_comfort(params)
    elif kind == "dwell":  # dwell locks (the classes beyond phi_pre) and a start penalty
        plant = _modes(params, engine_on_min_s=case["on_s"], engine_off_min_s=case["off_s"],
                       switch_penalty_g=((0.0, case["penalty_g"], case["penalty_g"]),) + pen[1:],
                       flywheel_engage_min_j=case["engage_j"])
    elif kind == "rules":  # the speed and acceleration rules, no dwell
        plant = _modes(params, engine_on_min_s=0.0, engine_off_min_s=0.0, mode1_speed_max_kmh=case["speed_max_kmh"],
                       switch_accel_max_m_s2=case["accel_max_m_s2"], flywheel_engage_min_j=case["engage_j"])
    else:  # a switch forbidden (+inf penalty: mode 3 -> 2), with a dwell lock
        plant = _modes(params, engine_on_min_s=case["on_s"], switch_penalty_g=pen[:2] + ((0.0, np.inf, 0.0),))
    grids = default_grids.with_steps(case["energy_step_j"], case["temp_step_k"], case["sigma_step"])
    if case["non_uniform"]:  # a random subset of the axes' points, ends kept: locate's binary search
        rng = np.random.default_rng(case["seed"])

        def subset(axis: np.ndarray) -> np.ndarray:
            inner = axis[1:-1][rng.random(axis.size - 2) < 0.6]
            return np.concatenate([axis[:1], inner, axis[-1:]])

        grids = DPGrids(subset(grids.energy_j), subset(grids.temp_c), grids.sigma)
    cyc = load_cycle(case["cycle"])
    start = int(case["start"] * (cyc.time_s.size - 1 - case["steps"]))
    return DPProblem(cyc.window(start, start + case["steps"]), get_setting(case["setting"]), plant, grids,
                     case["with_theta"])


@pytest.mark.parametrize("i", range(N_RANDOM), ids=[f"random{i}-{_random_case(i)['comfort']}" for i in range(N_RANDOM)])
def test_fast_kernel_equals_reference_on_random_small_problems(params, default_grids, i):
    _same(_random_problem(_random_case(i), params, default_grids))


def test_the_random_problems_cover_dwell_classes_and_both_axis_paths(params, default_grids):
    """Not vacuous: the random set has dwell-locked classes (more than the 3 phi_pre codes),
    problems without them, a forbidden switch, non-uniform axes and both powertrains."""
    from mhems_offline.dp.solver import kernel_inputs

    cases = [_random_case(i) for i in range(N_RANDOM)]
    n_classes = [kernel_inputs(_random_problem(c, params, default_grids))["succ"].shape[0] for c in cases]
    assert max(n_classes) > 3 and min(n_classes) <= 3, n_classes
    assert {c["comfort"] for c in cases} == set(RANDOM_COMFORT)
    assert {c["non_uniform"] for c in cases} == {True, False}
    assert {c["setting"].split("-")[0] for c in cases} == {"hybrid", "conventional"}
    assert {c["with_theta"] for c in cases} == {True, False}


def test_fast_kernel_equals_reference_on_non_uniform_axes(params, nedc):
    """Non-uniform E_r and theta axes take ``locate``'s binary search (the kernel's other path)."""
    e = np.concatenate([np.linspace(0.0, 20_000.0, 9), [26_000.0, 40_000.0, 90_000.0, 150_000.0]])
    t = np.array([20.0, 21.0, 23.0, 30.0, 45.0, 80.0])
    grids = DPGrids(e, t, np.array([0.0, 0.25, 0.5, 0.75, 1.0]))
    _same(DPProblem(nedc.window(40, 70), get_setting("hybrid-cold"), params, grids, True))


def test_forward_runs_of_both_kernels_are_identical(params, nedc, default_grids):
    prob = DPProblem(nedc.window(40, 160), Setting("k-a", "hybrid", 1, 0.1, "ambient"), params,
                     default_grids.with_steps(2500.0, 5.0, 0.1), True)
    ref = solve(prob, kernel="ref")
    new = solve(prob, kernel="fast")
    assert ref.success and new.success
    assert new.fuel_g == ref.fuel_g and new.forward_cost_g == ref.forward_cost_g
    assert new.dp_objective_g == ref.dp_objective_g
    np.testing.assert_array_equal(new.trajectory.mode, ref.trajectory.mode)


def test_an_unknown_kernel_is_refused(params, nedc, coarse_grids):
    prob = DPProblem(nedc.window(40, 42), get_setting("hybrid-cold"), params, coarse_grids, True)
    with pytest.raises(SolverError, match=r"kernel 'fastest': not one of fast, ref"):
        run_backward(prob, kernel="fastest")


def _same_without_history(prob: DPProblem) -> None:
    """J_0, the control map, the quantised cost-to-go of every stage and the dead counts, bit
    for bit (without every stage's float64 J, which a whole cycle would need memory for)."""
    ref = run_backward(prob, kernel="ref")
    new = run_backward(prob, kernel="fast")
    assert np.isfinite(ref["J0"]).any()
    np.testing.assert_array_equal(new["J0"], ref["J0"])
    np.testing.assert_array_equal(new["U"], ref["U"])
    np.testing.assert_array_equal(new["Q"], ref["Q"])
    np.testing.assert_array_equal(new["q_off"], ref["q_off"])
    np.testing.assert_array_equal(new["q_scale"], ref["q_scale"])
    np.testing.assert_array_equal(new["dead"], ref["dead"])


@pytest.mark.slow
def test_fast_kernel_equals_reference_on_a_whole_cycle(params, nedc, default_grids):
    """The whole of NEDC (1180 stages), hybrid-cold with the default comfort constraints (dwell
    locks: every class), on the coarse grids of the cases above."""
    _same_without_history(DPProblem(nedc, get_setting("hybrid-cold"), params,
                                    default_grids.with_steps(5000.0, 5.0, 0.1), True))


# 48 s on this machine (141 s under load): a benchmark-sized run, so `make bench`; the whole cycle
# above and the random problems keep the equality in `make test`.
@pytest.mark.bench
def test_fast_kernel_equals_reference_on_the_reference_problem(params, nedc, default_grids):
    """NEDC hybrid-cold at the default grids and comfort constraints (the benchmark problem):
    the control map and quantised cost-to-go of every stage and J_0, bit for bit."""
    _same_without_history(DPProblem(nedc, get_setting("hybrid-cold"), params, default_grids, True))
