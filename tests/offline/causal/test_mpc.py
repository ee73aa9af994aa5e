"""The predictive EMS (mhems.strategies.mpc): its banded window DP against the solver's
full-grid stage kernel, and its fallbacks when the preview is missing or malformed."""

from __future__ import annotations

import numpy as np
import pytest

from mhems.errors import StrategyError
from mhems.preview import make_provider
from mhems.settings import get_setting
from mhems.simulate import simulate
from mhems.strategies import make_strategy
from mhems_offline.dp.problem import DPGrids, DPProblem
from mhems_offline.causal.sdp import StageKernel, quantise


@pytest.fixture(scope="module")
def plant(params):
    return get_setting("hybrid-cold").plant(params)


class FullGrid:
    """The reference: the window DP on the whole grid by the solver's own stage kernel (what
    ``mhems preview`` ran before the band), then the SDP's lookahead on its J_1."""

    def __init__(self, sdp_strategy, setting, plant, h: int):
        sf = sdp_strategy.file
        a = sf.arrays
        sig = [float(x) for m, x in zip(a["control_mode"], a["control_sigma"]) if int(m) == 2]
        grids = DPGrids(a["energy_axis_j"], a["temp_axis_c"], np.array(sig), "strategy file")
        problem = DPProblem(load_cycle_window(), setting, plant, grids, bool(sf.with_theta))
        self.kernel = StageKernel(problem, h + 1)
        self.kernel.load()
        self.sdp, self.h = sdp_strategy, h
        self.gamma = float(sf.metadata["options"]["gamma"])

    def J1(self, v, a):
        k, h = self.kernel, self.h
        k.v[:h + 1] = v
        k.a[:h + 1] = a
        J = self.sdp.cost_to_go(self.sdp.bin_of(float(v[h]), float(a[h])))
        for i in range(h, 0, -1):
            J = self.gamma * k.backup(i, J)
        return J

    def command(self, state, v, a):
        q, off, scale = quantise(self.J1(v, a))
        return self.sdp.choose(state, v, a, q, off, scale, self.h + 1 < 3)


def load_cycle_window():
    from mhems.cycles import load_cycle

    return load_cycle("nedc").window(0, 1)


def _with_preview(strat, provider):
    def ctl(k, state, v, a):
        strat.set_preview(k, provider.predict(k))
        c = strat.command(k, state, v, a)
        return c.mode, c.sigma
    return ctl


def test_the_band_gives_the_full_grid_window_cost_to_go(sdp, plant, nedc):
    """J_1 of the banded window equals the solver's full-grid stage kernel's J_1 at every grid
    point of the band, to round-off, at states along a run."""
    st = get_setting("hybrid-cold")
    cyc = nedc.window(0, 120)
    H = 8
    mpc = make_strategy("mpc", plant, policy=sdp, horizon_steps=H, theta_band=0)
    ref = FullGrid(make_strategy("sdp", plant, policy=sdp), st, plant, H - 1)
    tr = simulate(cyc, plant, st.initial_state(plant), _with_preview(mpc, make_provider("perfect", cyc, H)))
    checked = 0
    for k in range(10, cyc.n_steps - H, 7):
        state = (tr.rotor_energy_j[k], int(tr.mode_prev[k]), tr.temp_powertrain_c[k])
        v, a = mpc.window_demand(cyc.step_speed_m_s[k], cyc.step_accel_m_s2[k],
                                 make_provider("perfect", cyc, H).predict(k))
        assert np.array_equal(v, cyc.step_speed_m_s[k:k + H]) and np.allclose(a, cyc.step_accel_m_s2[k:k + H])
        mpc.decide_window(state, v[0], a[0], make_provider("perfect", cyc, H).predict(k))
        J = ref.J1(v, a)
        box = mpc._window.boxes[1]
        band = (slice(box[0], box[1] + 1), slice(None), slice(box[2], box[3] + 1))
        np.testing.assert_allclose(mpc._window.J[1][band], J[band], rtol=1e-12, atol=0.0)
        checked += 1
    assert checked >= 10


def test_a_perfect_preview_decides_as_the_full_grid_window(sdp, plant, nedc):
    """Command for command equal to the full-grid window DP's decision (at the states of a
    run of it), and never a fallback."""
    st = get_setting("hybrid-cold")
    cyc = nedc.window(0, 200)
    H = 6
    mpc = make_strategy("mpc", plant, policy=sdp, horizon_steps=H, theta_band=0)
    ctl = _with_preview(mpc, make_provider("perfect", cyc, H))
    ref = FullGrid(make_strategy("sdp", plant, policy=sdp), st, plant, H - 1)
    prov = make_provider("perfect", cyc, H)

    def full(k, state, v, a):
        vv, aa = mpc.window_demand(v, a, prov.predict(k))
        c = ref.command(state, vv.copy(), aa.copy())
        return c.mode, c.sigma

    n = cyc.n_steps - H
    tr = simulate(cyc.window(0, n), plant, st.initial_state(plant), full)
    same = sum(ctl(k, (tr.rotor_energy_j[k], int(tr.mode_prev[k]), tr.temp_powertrain_c[k]), cyc.step_speed_m_s[k],
                   cyc.step_accel_m_s2[k]) == (tr.mode[k], tr.sigma[k]) for k in range(n))
    assert same >= n - 2  # a tie within the quantisation step may break the other way
    assert mpc.preview_fallbacks == 0 and mpc.preview_steps == n


def test_the_theta_band_costs_next_to_no_fuel(sdp, plant, nedc):
    """The real-time window (theta kept to three grid temperatures from the one below the actual)
    against the exact dependency cone: within 0.5 % of fuel, with no fallback."""
    st = get_setting("hybrid-cold")
    cyc = nedc.window(0, 300)
    runs = {}
    for band in (0, 3):
        mpc = make_strategy("mpc", plant, policy=sdp, horizon_steps=10, theta_band=band)
        runs[band] = simulate(cyc, plant, st.initial_state(plant), _with_preview(mpc, make_provider("perfect", cyc, 10)))
        assert mpc.preview_fallbacks == 0
    assert abs(runs[3].fuel_g / runs[0].fuel_g - 1.0) < 0.005


@pytest.mark.parametrize("band", [0, 3])
def test_the_stage_cache_gives_the_reference_kernel_bit_for_bit(sdp, plant, nedc, band):
    """The cached kernel (default) against the kernel before the cache, decision after decision
    along a run: the same boxes and J_1 bit for bit (not to a tolerance), with a perfect
    preview (consecutive windows share stages: cache hits), a noisy one (every window new) and
    a stop (stages with one demand share a slot)."""
    st = get_setting("hybrid-cold")
    cyc = nedc.window(0, 160)
    H = 7
    new = make_strategy("mpc", plant, policy=sdp, horizon_steps=H, theta_band=band)
    ref = make_strategy("mpc", plant, policy=sdp, horizon_steps=H, theta_band=band, window_kernel="reference")
    tr = simulate(cyc, plant, st.initial_state(plant), _with_preview(new, make_provider("perfect", cyc, H)))
    providers = [make_provider("perfect", cyc, H), make_provider("noisy", cyc, H, sigma_kmh_at_15s=4.0, seed=3)]
    checked = hits = 0
    for k in range(cyc.n_steps - H):
        state = (tr.rotor_energy_j[k], int(tr.mode_prev[k]), tr.temp_powertrain_c[k])
        prov = providers[(k // 40) % 2]
        p = prov.predict(k)
        if k in (0, 120):
            p = np.zeros(H)  # a stop ahead: one demand for several stages
        for m in (new, ref):
            m.decide_window(state, float(cyc.step_speed_m_s[k]), float(cyc.step_accel_m_s2[k]), p)
        w, r = new._window, ref._window
        assert np.array_equal(w.boxes[1:H], r.boxes[1:H]), k
        assert np.array_equal(w.J[1], r.J[1]), k
        hits += w.evaluations < r.evaluations
        checked += 1
    assert checked == cyc.n_steps - H and hits > checked // 3  # the perfect preview's windows hit the cache


def test_a_perfect_preview_evaluates_only_the_new_stage(sdp, plant, nedc):
    """With a perfect preview the window of step k + 1 reuses the stages of step k: it evaluates
    fewer points than a window with nothing cached, and the same window again evaluates none."""
    cyc = nedc.window(0, 100)
    H = 8
    prov = make_provider("perfect", cyc, H)
    mpc = make_strategy("mpc", plant, policy=sdp, horizon_steps=H)
    x = (40000.0, 3, 30.0)
    k = 50  # accelerating: every stage of the window its own demand
    for kk in (k, k + 1):
        mpc.decide_window(x, float(cyc.step_speed_m_s[kk]), float(cyc.step_accel_m_s2[kk]), prov.predict(kk))
    after_shift = mpc._window.evaluations
    mpc.decide_window(x, float(cyc.step_speed_m_s[k + 1]), float(cyc.step_accel_m_s2[k + 1]), prov.predict(k + 1))
    assert mpc._window.evaluations == 0
    fresh = make_strategy("mpc", plant, policy=sdp, horizon_steps=H)
    fresh.decide_window(x, float(cyc.step_speed_m_s[k + 1]), float(cyc.step_accel_m_s2[k + 1]), prov.predict(k + 1))
    assert 0 < after_shift < fresh._window.evaluations / 2
    assert np.array_equal(mpc._window.J[1], fresh._window.J[1])


def test_bad_window_kernel(sdp, plant):
    with pytest.raises(StrategyError, match="window_kernel .*'fast'"):
        make_strategy("mpc", plant, policy=sdp, window_kernel="fast")


def test_one_sample_of_preview_is_the_sdp(sdp, plant, nedc):
    st = get_setting("hybrid-cold")
    cyc = nedc.window(40, 160)
    mpc = make_strategy("mpc", plant, policy=sdp, horizon_steps=1)
    sdp_s = make_strategy("sdp", plant, policy=sdp)
    a = simulate(cyc, plant, st.initial_state(plant), _with_preview(mpc, make_provider("perfect", cyc, 1)))
    b = simulate(cyc, plant, st.initial_state(plant), sdp_s.controller())
    assert (a.mode == b.mode).all() and (a.sigma == b.sigma).all() and a.fuel_g == b.fuel_g


@pytest.mark.parametrize("bad", ["missing", "nan", "short", "negative", "other_step"])
def test_a_bad_preview_decides_as_the_sdp_and_is_counted(sdp, plant, bad):
    mpc = make_strategy("mpc", plant, policy=sdp, horizon_steps=5)
    sdp_s = make_strategy("sdp", plant, policy=sdp)
    x = (40000.0, 3, 30.0)
    good = np.full(5, 10.0)
    preview = {"missing": None, "nan": np.array([10, 10, np.nan, 10, 10.0]), "short": good[:4],
               "negative": -good, "other_step": good}[bad]
    if preview is not None:
        assert mpc.set_preview(7 if bad == "other_step" else 3, preview) is (bad == "other_step")
    assert mpc.command(3, x, 10.0, 0.0) == sdp_s.command(3, x, 10.0, 0.0)
    assert mpc.preview_fallbacks == 1 and mpc.preview_steps == 0


def test_bad_horizon(sdp, plant):
    with pytest.raises(StrategyError, match="horizon"):
        make_strategy("mpc", plant, policy=sdp, horizon_steps=0)
