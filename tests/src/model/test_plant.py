"""The model step: energy balance to round-off in every mode, clutch charging, feasibility."""

import numpy as np
import pytest

from mhems.cycles import load_cycle
from mhems.model import SIGNALS, State, step
from mhems.simulate import simulate
from mhems.strategies.rule_based import RuleBased


def mech_residual(s):
    lhs = s["p_engine_w"] - s["p_flywheel_w"]
    rhs = (s["p_wheel_w"] + s["p_final_drive_loss_w"] + s["p_cvt_loss_w"] + s["p_clutch_loss_w"]
           + s["p_spin_loss_w"] + s["p_brake_w"] + s["p_start_w"])
    return lhs - rhs


def heat_residual(s):
    return s["p_heat_w"] - (s["p_fuel_w"] - s["p_engine_w"] - s["p_exhaust_w"] + s["p_cvt_loss_w"]
                            + s["p_clutch_loss_w"] + s["p_start_w"] - s["p_ambient_w"])


@pytest.mark.parametrize("powertrain", ["hybrid", "conventional"])
@pytest.mark.parametrize("mode", [1, 2, 3])
def test_energy_balance_every_step_of_a_cycle(params, powertrain, mode):
    """Every feasible (state, mode) along a whole NEDC closes its balances to round-off."""
    p = params.with_powertrain(powertrain)
    c = load_cycle("nedc")
    ref = simulate(c, p, State(40e3 if powertrain == "hybrid" else 0.0, 3, 20.0), RuleBased(p))
    n = c.n_steps
    sig = np.linspace(0, 1, 5)
    E = np.repeat(ref.rotor_energy_j[:-1], sig.size)
    (E1, _, th1), cost, bad, s = step((E, np.repeat(ref.mode_prev[:-1], sig.size), np.repeat(ref.temp_powertrain_c[:-1], sig.size)),
                                      (mode, np.tile(sig, n)),
                                      (np.repeat(c.step_speed_m_s, sig.size), np.repeat(c.step_accel_m_s2, sig.size)), p)
    ok = ~bad
    if powertrain == "conventional" and mode != 3:
        assert bad.all()
        return
    assert ok.sum() > 0.3 * ok.size
    scale = np.abs(s["p_wheel_w"]).max()
    assert np.abs(mech_residual(s)[ok]).max() < 1e-9 * scale
    assert np.abs(heat_residual(s)[ok]).max() < 1e-9 * scale
    # state update follows the flows
    assert np.allclose((E1 - E)[ok], s["p_flywheel_w"][ok], atol=1e-9 * scale)
    for key in ("p_brake_w", "p_cvt_loss_w", "p_clutch_loss_w", "p_final_drive_loss_w", "p_exhaust_w",
                "p_spin_loss_w", "fuel_g"):
        assert s[key][ok].min() >= -1e-9, key
    assert np.all(cost[ok] == s["fuel_g"][ok] + s["penalty_g"][ok])


def test_rule_based_run_balances_and_no_infeasible_steps(params):
    c = load_cycle("nedc")
    tr = simulate(c, params, State(0.0, 3, 20.0), RuleBased(params))
    assert tr.infeasible_steps == []
    assert np.abs(mech_residual(tr.signals)).max() < 1e-8
    assert set(np.unique(tr.mode)) == {1, 2, 3}
    assert set(tr.signals) == set(SIGNALS)


def with_starter(params):
    import dataclasses

    return dataclasses.replace(params, engine=dataclasses.replace(params.engine, restart_source="starter"))


def without_engage_rule(params):
    """``params`` without the Fig. 7 rule (``modes.flywheel_engage_min_j`` 0): a test of another
    rule that leaves engine driving with little rotor energy, which the rule itself forbids."""
    import dataclasses

    return dataclasses.replace(params, modes=dataclasses.replace(params.modes, flywheel_engage_min_j=0.0))


def test_stationary_flywheel_charged_by_braking_through_slipping_clutch(params):
    J = params.flywheel.inertia_kg_m2 * params.flywheel.gear_ratio ** 2  # seen on the primary
    # mode 1 from an empty rotor needs a starter motor (an empty rotor cannot restart the engine)
    for mode, p in ((1, with_starter(params)), (3, params)):
        (E1, _, _), _, bad, s = step((0.0, mode, 80.0), (mode, 0.0), (10.0, -1.0), p)
        assert not bad and E1 > 0.0
        assert s["p_clutch_loss_w"] > 0.0 and s["p_brake_w"] > 0.0
        # closed form: constant clutch torque T from rest over dt = 1 s gains T^2 / (2 J), loses as much in slip
        w_in = 0.43 * 10.0 / 0.282 * 5.5
        torque = (s["p_clutch_loss_w"] + s["p_flywheel_w"] + s["p_spin_loss_w"]) / w_in
        assert E1 == pytest.approx(torque ** 2 / (2 * J), rel=1e-9)
        assert s["p_clutch_loss_w"] == pytest.approx(float(E1), rel=1e-9)
        assert abs(mech_residual(s)) < 1e-9


def test_infeasible_cases(params):
    # mode 1 with an empty rotor cannot drive; conventional has mode 3 only; sigma out of range
    assert step((0.0, 1, 80.0), (1, 0.0), (10.0, 0.5), params)[2]
    assert step((0.0, 3, 80.0), (1, 0.0), (0.0, 0.0), params.with_powertrain("conventional"))[2]
    assert step((75e3, 2, 80.0), (2, 1.5), (10.0, 0.5), params)[2]
    # mode 2 with a rotor below the engine's minimum on-load speed
    assert step((1e3, 2, 80.0), (2, 0.5), (10.0, 0.5), params)[2]
    # 80 kW at the wheels is beyond the engine
    assert step((0.0, 3, 80.0), (3, 0.0), (30.0, 3.0), params)[2]
    assert not step((75e3, 2, 80.0), (2, 0.5), (10.0, 0.5), params)[2]


def test_engine_start_from_rotor_or_starter(params):
    assert params.engine.restart_source == "flywheel"
    (Ea, _, _), _, bad_a, sa = step((75e3, 1, 80.0), (3, 0.0), (0.0, 0.0), params)
    (Eb, _, _), _, _, sb = step((75e3, 3, 80.0), (3, 0.0), (0.0, 0.0), params)
    assert not bad_a
    assert float(Eb - Ea) == pytest.approx(params.engine.start_energy_j)
    assert sa["fuel_g"] == pytest.approx(sb["fuel_g"])
    # the flywheel restarts the engine: a rotor that cannot pay the start makes the step infeasible
    assert step((500.0, 1, 80.0), (3, 0.0), (0.0, 0.0), params)[2]
    # a starter motor pays it with fuel, the rotor keeps its energy
    st = with_starter(params)
    (Ec, _, _), _, bad_c, sc = step((75e3, 1, 80.0), (3, 0.0), (0.0, 0.0), st)
    assert not bad_c and float(Ec) == pytest.approx(float(Eb))
    extra_j = (sc["p_fuel_w"] - sb["p_fuel_w"]) * 1.0
    assert extra_j == pytest.approx(params.engine.start_energy_j / params.engine.start_fuel_efficiency)
    assert abs(mech_residual(sc)) < 1e-9
    (_, _, _), _, bad_d, _ = step((0.0, 1, 80.0), (3, 0.0), (0.0, 0.0), st)
    assert not bad_d


@pytest.mark.parametrize("v_a", [(0.0, 0.0), (10.0, 0.3), (12.0, 0.0), (10.0, -0.5)],
                         ids=["standstill", "accelerating", "cruising", "coasting"])
def test_engine_off_needs_the_restart_energy(params, v_a):
    """Mode 1 is refused with the rotor below start work + margin, at standstill and moving;
    with a starter it is allowed (at standstill it costs nothing but the rotor's spin loss)."""
    e_min = params.engine.restart_energy_j
    assert e_min == pytest.approx(params.engine.start_energy_j + params.engine.restart_margin_j)
    below = 0.9 * e_min
    assert step((below, 3, 80.0), (1, 0.0), v_a, params)[2]
    assert step((below, 1, 80.0), (1, 0.0), v_a, params)[2]
    if v_a == (0.0, 0.0):
        assert not step((below, 3, 80.0), (1, 0.0), v_a, with_starter(without_engage_rule(params)))[2]
        assert step((below, 3, 80.0), (1, 0.0), v_a, with_starter(params))[2]  # the Fig. 7 rule (default)
        assert not step((50e3, 3, 80.0), (1, 0.0), v_a, params)[2]
    # a step that would end below the restart energy is refused too
    (e1, _, _), _, bad, _ = step((e_min + 1.0, 3, 80.0), (1, 0.0), (0.0, 0.0), params)
    assert bad and float(e1) < e_min


def test_switch_penalty_table(tmp_path, plant_yaml_text):
    from mhems.params import load_plant_params

    text = plant_yaml_text.replace("    - [0.0, 0.5, 0.5]\n", "    - [0.0, .inf, 0.5]\n", 1)
    (tmp_path / "p.yaml").write_text(text)
    p = load_plant_params(tmp_path / "p.yaml")
    _, cost, bad, s = step((75e3, 1, 80.0), (np.array([2, 3]), 0.0), (10.0, 0.2), p)
    assert bad[0] and not bad[1]
    assert cost[1] == pytest.approx(s["fuel_g"][1] + 0.5)


def test_scalar_and_grid_calls_agree(params):
    c = load_cycle("nedc")
    k = 60
    E = np.linspace(0, 150e3, 7)[:, None]
    th = np.array([20.0, 50.0, 80.0])[None, :]
    (E1, phi1, th1), cost, bad, _ = step((E, 1, th), (2, 0.4), (c.step_speed_m_s[k], c.step_accel_m_s2[k]), params)
    assert E1.shape == (7, 3) and phi1.shape == (7, 3)
    for i in range(7):
        for j in range(3):
            (e, _, t), cc, b, _ = step((E[i, 0], 1, th[0, j]), (2, 0.4), (c.step_speed_m_s[k], c.step_accel_m_s2[k]), params)
            assert (float(e), float(t), bool(b)) == (E1[i, j], th1[i, j], bad[i, j])


def test_nan_inputs_are_flagged_not_propagated(params):
    nan = float("nan")
    for x, u in (((75e3, 2, 80.0), (2, nan)), ((75e3, 2, 80.0), (nan, 0.0)), ((nan, 2, 80.0), (3, 0.0)),
                 ((75e3, nan, 80.0), (3, 0.0))):
        (E1, _, th1), cost, bad, s = step(x, u, (10.0, 0.5), params)
        assert bad, (x, u)
        assert np.isfinite(E1) and np.isfinite(th1) and np.isfinite(cost), (x, u)
    assert step((75e3, 2, 80.0), (3, 0.0), (nan, 0.5), params)[2]
    assert step((75e3, 2, nan), (3, 0.0), (10.0, 0.5), params)[2]


def _step_controls_grid(plant, cycle, ks, E, T, pres, controls):
    """``step_controls`` of every (stage, E, theta) as an array (stage, E, theta, pre, control, 3)."""
    from mhems.model.plant import control_table, grid_terms, kernel_args, stage_terms, step_controls

    kargs = kernel_args(plant)
    P, tq_w, tq_t, map_w, map_t, map_f, pen = kargs
    (e0, w_p0, spin), (mu_e, mu_t, p_a) = grid_terms(E, T, kargs)
    c_mode, c_sig, has_mode = control_table(controls, plant.powertrain == "hybrid")
    cls = np.array(pres, dtype=np.int64)
    op = np.zeros((T.size, 5))
    buf = np.empty((cls.size * c_mode.size, 3))
    out = np.empty((len(ks), E.size, T.size, cls.size, c_mode.size, 3))
    for a, k in enumerate(ks):
        p_w, w_out, p_out = stage_terms(cycle.step_speed_m_s[k], cycle.step_accel_m_s2[k], mu_t, P,
                                        tq_w, tq_t, map_w, map_t, map_f, op)
        for i in range(E.size):
            for j in range(T.size):
                step_controls(buf, e0[i], T[j], mu_e[j], mu_t[j], p_a[j], w_p0[i], spin[i],
                              cycle.step_speed_m_s[k], cycle.step_accel_m_s2[k], p_w, w_out, p_out,
                              op[j], cls, c_mode, c_sig, has_mode, P, tq_w, tq_t, map_w, map_t, map_f, pen)
                out[a, i, j] = buf.reshape(cls.size, c_mode.size, 3)
    return out


def with_modes(params, **kw):
    import dataclasses

    return dataclasses.replace(params, modes=dataclasses.replace(params.modes, **kw))


@pytest.mark.parametrize("powertrain", ["hybrid", "conventional"])
@pytest.mark.parametrize("penalties", ["none", "some forbidden", "comfort rules"])
def test_step_controls_equals_step_one(params, powertrain, penalties):
    """The DP's entry (all controls of a state at once) gives exactly what ``step`` gives.

    Bit for bit, over stages of two cycles (standstill, traction at every load, braking),
    rotor energies from empty to full, cold to warm, every phi_pre code (with the comfort
    rules: every dwell lock) and 23 controls.
    """
    from mhems.model.comfort import state_codes

    p = params.with_powertrain(powertrain)
    pres = [1, 2, 3]
    if penalties == "some forbidden":
        p = with_modes(p, switch_penalty_g=((0.0, 0.3, float("inf")), (0.0, 0.0, 0.2), (0.1, 0.0, 0.0)))
    elif penalties == "comfort rules":
        p = with_modes(p, switch_penalty_g=((0.0, 0.3, 0.3), (0.0, 0.0, 0.2), (0.1, 0.0, 0.0)),
                       engine_on_min_s=3.0, engine_off_min_s=2.0, mode1_speed_max_kmh=40.0,
                       switch_accel_max_m_s2=0.5)
        if powertrain == "hybrid":
            pres = list(state_codes(3, 2))
            assert pres == [1, 2, 3, 4, 5, 6, 8, 9]
    E = np.array([0.0, 500.0, 3000.0, 17_500.0, 40_000.0, 75_000.0, 120_000.0, 149_000.0, 150_000.0])
    T = np.array([20.0, 21.3, 35.0, 60.0, 79.0, 80.0])
    controls = [(1, 0.0)] + [(2, s / 20) for s in range(21)] + [(3, 0.0)]
    for cname, stride in (("nedc", 7), ("ftp75", 13)):
        c = load_cycle(cname)
        ks = np.arange(0, c.n_steps, stride)
        got = _step_controls_grid(p, c, ks, E, T, pres, controls)
        # the same with step, broadcast over (stage, E, theta, phi_pre, control)
        sh = (ks.size, E.size, T.size, len(pres), len(controls))
        kk, ee, tt, pp, jj = np.meshgrid(ks, E, T, pres, np.arange(len(controls)), indexing="ij")
        mode = np.array([m for m, _ in controls], dtype=float)[jj]
        sig = np.array([s for _, s in controls])[jj]
        (e1, _, t1), g, bad, _ = step((ee, pp, tt), (mode, sig), (c.step_speed_m_s[kk], c.step_accel_m_s2[kk]), p)
        assert e1.shape == sh
        np.testing.assert_array_equal(np.isinf(got[..., 2]), bad, err_msg=cname)
        assert bad.any() and (~bad).any()
        ok = ~bad
        np.testing.assert_array_equal(got[..., 0][ok], e1[ok], err_msg=cname)
        np.testing.assert_array_equal(got[..., 1][ok], t1[ok], err_msg=cname)
        np.testing.assert_array_equal(got[..., 2][ok], g[ok], err_msg=cname)
