"""The Fig. 7 rule ``modes.flywheel_engage_min_j`` (30 kJ by default, params/plant.yaml): no
switch from engine driving (mode 3) to mode 1 or 2 while the rotor holds less; off (0) it
changes nothing, not even the hash of files made before the key existed."""

from __future__ import annotations

import dataclasses
import hashlib
import json

import numpy as np
import pytest

from mhems.model import step
from mhems.model.classes import class_tables
from mhems.params import load_plant_params


def _with(params, reserve_j: float):
    return dataclasses.replace(params, modes=dataclasses.replace(params.modes, flywheel_engage_min_j=reserve_j))


def test_engage_rule_forbids_leaving_mode_3_below_the_energy(params):
    assert params.modes.flywheel_engage_min_j == 30_000.0  # the default: assumed, to match Fig. 7
    p = _with(params.with_powertrain("hybrid"), 30_000.0)
    params = _with(params, 0.0)  # the rule off, to compare with
    w = (10.0, 0.0)  # 36 km/h cruise
    for mode in (1, 2):
        # from engine driving below 30 kJ: infeasible; at or above: as without the rule
        assert step((29_000.0, 3, 80.0), (mode, 0.5), w, p)[2]
        assert not step((31_000.0, 3, 80.0), (mode, 0.5), w, p)[2]
        assert not step((31_000.0, 3, 80.0), (mode, 0.5), w, params)[2]
        assert not step((29_000.0, 3, 80.0), (mode, 0.5), w, params)[2]  # the rule off
    # a rotor already engaged (mode 1 or 2 before) may run below the energy
    assert not step((29_000.0, 2, 80.0), (1, 0.0), w, p)[2]
    assert not step((29_000.0, 1, 80.0), (2, 0.5), w, p)[2]
    # staying in mode 3 (braking recuperation included) is never touched: that is how the rotor fills
    for v_a in ((10.0, 0.0), (10.0, -1.0), (0.0, 0.0)):
        a = step((5_000.0, 3, 80.0), (3, 0.0), v_a, p)
        b = step((5_000.0, 3, 80.0), (3, 0.0), v_a, params)
        assert not a[2] and a[0][0] == b[0][0] and a[1] == b[1]


def test_engage_rule_off_changes_no_step(params):
    """With the rule at 0 every step is what it was: same next state, cost, feasibility."""
    p = _with(params, 0.0).with_powertrain("hybrid")
    rng = np.random.default_rng(3)
    n = 4000
    E = rng.uniform(0, 150e3, n)
    pre = rng.integers(1, 4, n)
    th = rng.uniform(20, 80, n)
    m = rng.integers(1, 4, n)
    sg = rng.uniform(0, 1, n)
    v = rng.uniform(0, 30, n)
    a = rng.uniform(-1.5, 1.5, n)
    x1, c1, b1, _ = step((E, pre, th), (m, sg), (v, a), p)
    x2, c2, b2, _ = step((E, pre, th), (m, sg), (v, a), _with(p, 1e-9))
    assert np.array_equal(b1, b2 | (b1 & ~b2))  # a tiny rule only ever removes steps from an empty rotor
    x3, c3, b3, _ = step((E, pre, th), (m, sg), (v, a), _with(p, 0.0))
    for u, w_ in zip(x1, x3):
        np.testing.assert_array_equal(u, w_)
    np.testing.assert_array_equal(c1, c3)
    np.testing.assert_array_equal(b1, b3)


def test_engage_rule_splits_the_engine_on_classes(params):
    """Without the rule phi_pre 2 and 3 step alike (one evaluation group); with it they do not."""
    p = _with(params, 0.0).with_powertrain("hybrid")
    p = dataclasses.replace(p, modes=dataclasses.replace(p.modes, engine_on_min_s=0.0, engine_off_min_s=0.0))
    ctl = [(1, 0.0), (2, 0.5), (3, 0.0)]
    codes = (1, 2, 3)
    assert (2, 3) in class_tables(p, True, codes, ctl).eval_classes
    assert (2, 3) not in class_tables(_with(p, 30_000.0), True, codes, ctl).eval_classes


def test_parameter_hash_is_unchanged_while_the_rule_is_off(params):
    """Files made before the rule existed (with the rule off) carry the hash of the rule-free
    parameters: the key is left out of the hash at its neutral value, and only there; with the
    default rule the hash differs, so such a file is refused for today's default plant."""
    off = _with(params, 0.0)
    d = dataclasses.asdict(off)
    for k in ("source", "powertrain"):
        d.pop(k)
    del d["modes"]["flywheel_engage_min_j"]  # the dict as it was hashed before the key existed
    before = hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()
    assert off.sha256 == before
    assert load_plant_params().sha256 == params.sha256 != before  # the default: the rule on


def test_the_key_is_validated(tmp_path, plant_yaml_text):
    from mhems.errors import ParameterError

    f = tmp_path / "plant.yaml"
    assert "flywheel_engage_min_j: 30000.0" in plant_yaml_text
    f.write_text(plant_yaml_text.replace("flywheel_engage_min_j: 30000.0", "flywheel_engage_min_j: -1.0"))
    with pytest.raises(ParameterError, match="modes.flywheel_engage_min_j"):
        load_plant_params(f)


def test_step_controls_equals_step_with_the_rule_on(params):
    """The DP's entry honours the rule exactly as ``step`` does (bit for bit)."""
    from test_plant import _step_controls_grid  # the same harness as the rule-free cases

    from mhems.cycles import load_cycle
    from mhems.model.comfort import state_codes

    p = _with(params.with_powertrain("hybrid"), 30_000.0)
    pres = list(state_codes(3, 3))
    E = np.array([0.0, 3000.0, 29_999.0, 30_000.0, 75_000.0, 150_000.0])
    T = np.array([20.0, 50.0, 80.0])
    controls = [(1, 0.0)] + [(2, s / 4) for s in range(5)] + [(3, 0.0)]
    c = load_cycle("nedc")
    ks = np.arange(0, c.n_steps, 29)
    got = _step_controls_grid(p, c, ks, E, T, pres, controls)
    kk, ee, tt, pp, jj = np.meshgrid(ks, E, T, pres, np.arange(len(controls)), indexing="ij")
    mode = np.array([m for m, _ in controls], dtype=float)[jj]
    sig = np.array([s for _, s in controls])[jj]
    (e1, _, t1), g, bad, _ = step((ee, pp, tt), (mode, sig), (c.step_speed_m_s[kk], c.step_accel_m_s2[kk]), p)
    np.testing.assert_array_equal(np.isinf(got[..., 2]), bad)
    ok = ~bad
    np.testing.assert_array_equal(got[..., 2][ok], g[ok])
    # the rule bites: from mode 3 below 30 kJ, modes 1 and 2 are never feasible
    low = (ee < 30_000.0) & (pp == 3) & (mode != 3)
    assert low.any() and bad[low].all()
