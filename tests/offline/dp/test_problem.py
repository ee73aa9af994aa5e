"""DP grids (params/dp.yaml), problem set-up and the phi_pre merge the solver relies on."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from mhems.errors import ParameterError
from mhems.model import step
from mhems.model.layout import packed
from mhems.settings import get_setting
from mhems_offline.errors import ProblemError
from mhems_offline.dp.problem import DPGrids, DPProblem, load_dp_grids

GOOD = """grids:
  rotor_energy_min_j: 0.0
  rotor_energy_max_j: 150000.0
  rotor_energy_step_j: 1000.0
  temp_min_c: 20.0
  temp_max_c: 80.0
  temp_step_k: 2.0
  sigma_min: 0.0
  sigma_max: 1.0
  sigma_step: 0.05
"""


def test_default_grids(default_grids):
    g = default_grids
    assert (g.energy_j.size, g.temp_c.size, g.sigma.size) == (301, 31, 21)
    assert g.energy_j[0] == 0.0 and g.energy_j[-1] == 150_000.0 and g.energy_j[1] == 500.0
    assert g.temp_c[0] == 20.0 and g.temp_c[-1] == 80.0 and g.sigma[-1] == 1.0
    assert g.to_dict()["energy_j"] == {"min": 0.0, "max": 150000.0, "step": 500.0, "n": 301}


@pytest.mark.parametrize("edit,match", [
    (("temp_step_k: 2.0", "temp_step_k: 7.0"), r"grids.temp_step_k: range 20.0..80.0 is not a whole number of steps"),
    (("sigma_step: 0.05", "sigma_step: -0.1"), r"grids.sigma_step: must be > 0.0"),
    (("sigma_max: 1.0", "sigma_max: 1.5"), r"grids.sigma_max: must be <= 1.0"),
    (("  temp_min_c: 20.0\n", ""), r"grids.temp_min_c: missing key"),
    (("sigma_step: 0.05", "sigma_step: 0.05\n  extra_key: 1"), r"grids.extra_key: unknown key"),
    (("rotor_energy_step_j: 1000.0", "rotor_energy_step_j: fast"), r"grids.rotor_energy_step_j: expected a number"),
    (("grids:", "grid:"), r"grid: unknown section \(known: grids\)"),
])
def test_grid_file_errors_name_file_and_key(tmp_path, edit, match):
    p = tmp_path / "dp.yaml"
    p.write_text(GOOD.replace(*edit))
    with pytest.raises(ParameterError, match=match) as ei:
        load_dp_grids(p)
    assert str(p) in str(ei.value)


def test_with_steps(default_grids):
    g = default_grids.with_steps(5000.0, None, 0.25)
    assert (g.energy_j.size, g.temp_c.size, g.sigma.size) == (31, 31, 5)
    with pytest.raises(ParameterError, match="not a whole number of steps"):
        default_grids.with_steps(7000.0)


@pytest.fixture
def params(params):
    """The default parameters without the Fig. 7 rule (``modes.flywheel_engage_min_j`` 0): the
    layouts below are the rule-free model's; the classes the rule adds are
    tests/src/model/test_engage_rule.py's."""
    return dataclasses.replace(params, modes=dataclasses.replace(params.modes, flywheel_engage_min_j=0.0))


def no_dwell(params):
    return dataclasses.replace(params, modes=dataclasses.replace(params.modes, engine_on_min_s=0.0,
                                                                 engine_off_min_s=0.0))


def test_problem_shapes(params, nedc, default_grids):
    hy = DPProblem(nedc, get_setting("hybrid-cold"), no_dwell(params), default_grids, True)
    assert hy.n_controls == 23 and hy.controls[0] == (1, 0.0) and hy.controls[-1] == (3, 0.0)
    assert hy.states_per_stage == 301 * 3 * 31 == 27993
    assert hy.mode_prev_axis == (1, 2, 3) and hy.mode_prev_classes == ((1,), (2, 3))
    assert hy.evaluations_per_stage == hy.model_evaluations_per_stage == 301 * 31 * 2 * 23
    nt = DPProblem(nedc, get_setting("hybrid-cold"), no_dwell(params), default_grids, False)
    assert nt.states_per_stage == 301 * 3 and list(nt.temp_axis_c) == [80.0]
    cv = DPProblem(nedc, get_setting("conventional-cold"), params, default_grids, True)
    assert cv.controls == ((3, 0.0),) and cv.mode_prev_axis == (3,) and list(cv.energy_axis_j) == [0.0]
    assert cv.states_per_stage == 31


def test_problem_errors(params, nedc, default_grids):
    with pytest.raises(ProblemError, match=r"energy grid 0..200000 J lies outside the rotor's range 0..150000 J"):
        DPProblem(nedc, get_setting("hybrid-cold"), params, DPGrids.from_steps(1000.0, 2.0, 0.05, energy_max_j=200_000.0, temp_min_c=20.0, temp_max_c=80.0), True)
    with pytest.raises(ProblemError, match=r"temperature grid 0..80 C lies outside 20..80 C"):
        DPProblem(nedc, get_setting("hybrid-cold"), params, DPGrids.from_steps(1000.0, 4.0, 0.05, energy_max_j=150_000.0, temp_min_c=0.0, temp_max_c=80.0), True)
    with pytest.raises(ProblemError, match=r"initial rotor energy 75000 J of setting 'hybrid-warm' is outside"):
        DPProblem(nedc, get_setting("hybrid-warm"), params, DPGrids.from_steps(1000.0, 2.0, 0.05, energy_max_j=50_000.0, temp_min_c=20.0, temp_max_c=80.0), True)
    with pytest.raises(ProblemError, match="DPProblem.cycle: expected Cycle"):
        DPProblem("nedc", get_setting("hybrid-cold"), params, default_grids, True)
    with pytest.raises(ProblemError, match="at most 254 fit the uint8 control map"):
        DPProblem(nedc, get_setting("hybrid-cold"), params, DPGrids.from_steps(1000.0, 2.0, 0.002, energy_max_j=150_000.0, temp_min_c=20.0, temp_max_c=80.0), True)


def test_penalty_rows_split_the_classes(params, nedc, default_grids):
    pen = ((0.0, 0.0, 0.0), (0.0, 0.0, 0.5), (0.0, 0.0, 0.0))
    p2 = dataclasses.replace(params, modes=dataclasses.replace(no_dwell(params).modes, switch_penalty_g=pen))
    prob = DPProblem(nedc, get_setting("hybrid-cold"), p2, default_grids, True)
    assert prob.mode_prev_classes == ((1,), (2,), (3,))


def test_dwell_codes_classes_and_successors(params, nedc, default_grids):
    """Minimum engine-on 3 s / engine-off 3 s: codes m + 3 lock (lock 0..2); codes of modes 2
    and 3 with the same lock share a class; a locked class allows only its engine state's
    controls, and every control leads to the class the model's next code is in."""
    from mhems.model.comfort import next_code

    p = dataclasses.replace(params, modes=dataclasses.replace(params.modes, engine_on_min_s=3.0,
                                                              engine_off_min_s=3.0))
    hy = DPProblem(nedc, get_setting("hybrid-cold"), p, default_grids, True)
    assert hy.mode_prev_axis == tuple(range(1, 10))
    assert hy.eval_classes == ((1,), (2, 3))
    assert hy.mode_prev_classes == ((1,), (4,), (7,), (2, 3), (5, 6), (8, 9))
    succ = hy.successor_class
    modes = np.array([m for m, _ in hy.controls])
    cls = hy.class_of_code
    for c, group in enumerate(hy.mode_prev_classes):
        code = group[0]
        locked = code > 3
        for j, m in enumerate(modes):
            if locked and (code % 3 == 1) != (m == 1):
                assert succ[c, j] == -1
            else:
                assert succ[c, j] == cls[int(next_code(float(code), float(m), packed(p).scalars))]
    assert cls[1] == 0 and succ[0, 1] == cls[2 + 3 * 2]  # a start from free mode 1 locks the engine on for 2 more steps
    # per grid point: 2 free classes x 23 controls, 2 locked-off x 1, 2 locked-on x 22
    assert hy.evaluations_per_stage == 301 * 31 * (2 * 23 + 2 * 1 + 2 * 22)
    assert hy.model_evaluations_per_stage == 301 * 31 * 2 * 23
    assert hy.states_per_stage == 301 * 9 * 31
    # the acceleration rule makes modes 2 and 3 differ (a switch between them is a switch)
    pa = dataclasses.replace(p, modes=dataclasses.replace(p.modes, switch_accel_max_m_s2=1.0))
    assert DPProblem(nedc, get_setting("hybrid-cold"), pa, default_grids, True).eval_classes == ((1,), (2,), (3,))


def test_mode_prev_merge_matches_the_kernel(params, nedc):
    """The solver evaluates phi_pre = 2 and 3 once: the plant must agree that they are equal.

    Guards against a model change that makes phi_pre matter beyond the engine start and
    the switch-penalty row (then DPProblem.mode_prev_classes must be revisited).
    """
    rng = np.random.default_rng(0)
    plant = params.with_powertrain("hybrid")
    n = 20_000
    k = rng.integers(0, nedc.n_steps, n)
    x = (rng.uniform(0, 150_000, n), np.full(n, 2.0), rng.uniform(20, 80, n))
    u = (rng.integers(1, 4, n).astype(float), rng.uniform(0, 1, n))
    w = (nedc.step_speed_m_s[k], nedc.step_accel_m_s2[k])
    a = step(x, u, w, plant)
    b = step((x[0], np.full(n, 3.0), x[2]), u, w, plant)
    for qa, qb in zip((*a[0], a[1], a[2]), (*b[0], b[1], b[2])):
        np.testing.assert_array_equal(qa, qb)
    for name in a[3]:
        np.testing.assert_array_equal(a[3][name], b[3][name])


def test_problem_refuses_a_time_step_other_than_the_cycle_step(tmp_path, nedc, default_grids):
    from pathlib import Path

    from mhems.params import DEFAULT_PLANT_FILE, load_plant_params

    bad = tmp_path / "p.yaml"
    bad.write_text(Path(DEFAULT_PLANT_FILE).read_text().replace("time_step_s: 1.0", "time_step_s: 2.0"))
    with pytest.raises(ParameterError, match=r"p\.yaml: simulation\.time_step_s is 2 s, but cycle 'nedc\[0:20\]'"):
        DPProblem(nedc.window(0, 20), get_setting("hybrid-cold"), load_plant_params(bad), default_grids)
