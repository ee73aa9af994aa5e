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
binary search, the kernel's other path).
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


@pytest.mark.slow
def test_fast_kernel_equals_reference_on_the_reference_problem(params, nedc, default_grids):
    """NEDC hybrid-cold at the default grids and comfort constraints (the benchmark problem):
    the control map and quantised cost-to-go of every stage and J_0, bit for bit."""
    prob = DPProblem(nedc, get_setting("hybrid-cold"), params, default_grids, True)
    ref = run_backward(prob, kernel="ref")
    new = run_backward(prob, kernel="fast")
    np.testing.assert_array_equal(new["J0"], ref["J0"])
    np.testing.assert_array_equal(new["U"], ref["U"])
    np.testing.assert_array_equal(new["Q"], ref["Q"])
    np.testing.assert_array_equal(new["q_off"], ref["q_off"])
    np.testing.assert_array_equal(new["q_scale"], ref["q_scale"])
    np.testing.assert_array_equal(new["dead"], ref["dead"])
