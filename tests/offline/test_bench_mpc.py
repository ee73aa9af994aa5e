"""Benchmark of the predictive EMS's decision (``make bench``; prints figures, asserts
nothing about time).

One decision of ``mpc`` is a window DP over the reachable band plus the SDP's lookahead.
Measured on cadc_urban hybrid-cold with a perfect preview and an SDP file trained on the
other four paper cycles at the training defaults, for H = 5, 15, 20 s: the decision time
p50 / p99 / max [ms], the model evaluations per decision, and the same window over the
exact dependency cone (``theta_band=0``, equal to the full grid's J_1), as a ratio.
The real-time goal: p99 <= 3 ms at H = 15 (rtf 100 leaves 10 ms per step).
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from mhems.cycles import load_cycle
from mhems.params import load_plant_params
from mhems.preview import make_provider
from mhems.settings import get_setting
from mhems.simulate import simulate
from mhems.strategies import make_strategy
from mhems_offline.causal import train_sdp

pytestmark = pytest.mark.bench


@pytest.fixture(scope="module")
def sdp_file(tmp_path_factory):
    sf, _ = train_sdp([load_cycle(c) for c in ("nedc", "ftp75", "jc08", "wltc_class3b_lmh")], "hybrid-cold")
    return sf.save(tmp_path_factory.mktemp("bench_mpc") / "sdp.npz")


def _pct(t_ns, q):
    return float(np.percentile(np.asarray(t_ns) / 1e6, q))


@pytest.mark.parametrize("horizon_s", [5, 15, 20])
def test_bench_mpc_decision(sdp_file, horizon_s):
    st = get_setting("hybrid-cold")
    plant = st.plant(load_plant_params())
    cyc = load_cycle("cadc_urban")
    H = int(horizon_s)
    mpc = make_strategy("mpc", plant, policy=sdp_file, horizon_steps=H)
    prov = make_provider("perfect", cyc, H)
    band_ns, evals = [], []

    def ctl(k, state, v, a):
        p = prov.predict(k)
        t = time.perf_counter_ns()
        mpc.set_preview(k, p)
        c = mpc.command(k, state, v, a)
        band_ns.append(time.perf_counter_ns() - t)
        evals.append(mpc._window.evaluations)
        return c.mode, c.sigma

    tr = simulate(cyc, plant, st.initial_state(plant), ctl)
    exact = make_strategy("mpc", plant, policy=sdp_file, horizon_steps=H, theta_band=0)
    full_ns = []
    for k in range(0, cyc.n_steps - H, 5):
        state = (tr.rotor_energy_j[k], int(tr.mode_prev[k]), tr.temp_powertrain_c[k])
        p = prov.predict(k)
        t = time.perf_counter_ns()
        exact.decide_window(state, float(cyc.step_speed_m_s[k]), float(cyc.step_accel_m_s2[k]), p)
        full_ns.append(time.perf_counter_ns() - t)
    print(f"\nmpc H={H} s on cadc_urban ({cyc.n_steps} decisions): band p50 {_pct(band_ns, 50):.3f} ms, "
          f"p99 {_pct(band_ns, 99):.3f} ms, max {max(band_ns) / 1e6:.3f} ms, "
          f"{np.mean(evals):.0f} model evaluations per decision (grid x groups); "
          f"exact cone p50 {_pct(full_ns, 50):.3f} ms, p99 {_pct(full_ns, 99):.3f} ms; "
          f"band / exact (p50) {_pct(band_ns, 50) / _pct(full_ns, 50):.2f}; fuel {tr.fuel_g:.2f} g, "
          f"fallbacks {mpc.preview_fallbacks}")
