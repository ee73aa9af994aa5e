"""Benchmark of the predictive EMS's decision (``make bench``; prints figures, asserts
nothing about time).

One decision of ``mpc`` is a window DP over the reachable band plus the SDP's lookahead.
Measured on cadc_urban hybrid-cold with an SDP file trained on the other four paper cycles
at the training defaults, for H = 5, 15, 20 s and the perfect and route previews: the
decision time p50 / p99 / max [ms] of the default window kernel (``cached``: the stage cache
and the shared blends) and of the kernel before it (``reference``), side by side in one run
(both decide every step, in alternating order, so the machine's load hits both alike; their
commands must be equal), their ratio, and the model evaluations per decision. The
real-time goal: p99 <= 3 ms at H = 15 (rtf 100 leaves 10 ms per step). The load at the time
(``uptime``) is printed with the figures.
"""

from __future__ import annotations

import os
import time

import numpy as np
import pytest

from mhems.cycles import load_cycle
from mhems.params import load_plant_params
from mhems.preview import make_provider
from mhems.settings import get_setting
from mhems.simulate import simulate
from mhems.strategies import make_strategy
from mhems_offline.causal.train import train_sdp

pytestmark = pytest.mark.bench


@pytest.fixture(scope="module")
def sdp_file(tmp_path_factory):
    sf, _ = train_sdp([load_cycle(c) for c in ("nedc", "ftp75", "jc08", "wltc_class3b_lmh")], "hybrid-cold")
    return sf.save(tmp_path_factory.mktemp("bench_mpc") / "sdp.npz")


def _ms(t_ns, q):
    return float(np.percentile(np.asarray(t_ns) / 1e6, q))


@pytest.mark.parametrize("preview", ["perfect", "route"])
@pytest.mark.parametrize("horizon_s", [5, 15, 20])
def test_bench_mpc_decision(sdp_file, horizon_s, preview):
    st = get_setting("hybrid-cold")
    plant = st.plant(load_plant_params())
    cyc = load_cycle("cadc_urban")
    H = int(horizon_s)
    kernels = {k: make_strategy("mpc", plant, policy=sdp_file, horizon_steps=H, window_kernel=k)
               for k in ("cached", "reference")}
    prov = make_provider(preview, cyc, H)
    t_ns = {k: [] for k in kernels}
    cpu_ns = {k: [] for k in kernels}  # the thread's CPU time: what the load does not add
    evals = {k: [] for k in kernels}
    differ = 0

    def ctl(k, state, v, a):
        nonlocal differ
        p = prov.predict(k)
        order = ("cached", "reference") if k % 2 else ("reference", "cached")
        got = {}
        for name in order:
            mpc = kernels[name]
            t, tc = time.perf_counter_ns(), time.thread_time_ns()
            mpc.set_preview(k, p)
            got[name] = mpc.command(k, state, v, a)
            t_ns[name].append(time.perf_counter_ns() - t)
            cpu_ns[name].append(time.thread_time_ns() - tc)
            evals[name].append(mpc._window.evaluations)
        differ += got["cached"] != got["reference"]
        return got["cached"].mode, got["cached"].sigma

    tr = simulate(cyc, plant, st.initial_state(plant), ctl)
    c, r = t_ns["cached"], t_ns["reference"]
    cc, rc = cpu_ns["cached"], cpu_ns["reference"]
    print(f"\nmpc H={H} s, {preview} preview, cadc_urban ({cyc.n_steps} decisions; "
          f"{os.popen('uptime').read().strip()}):\n"
          f"  cached    wall p50 {_ms(c, 50):.3f} ms, p99 {_ms(c, 99):.3f} ms, max {max(c) / 1e6:.3f} ms; "
          f"cpu p50 {_ms(cc, 50):.3f} ms, p99 {_ms(cc, 99):.3f} ms; "
          f"{np.mean(evals['cached']):.0f} model evaluations per decision (grid x groups, afresh)\n"
          f"  reference wall p50 {_ms(r, 50):.3f} ms, p99 {_ms(r, 99):.3f} ms, max {max(r) / 1e6:.3f} ms; "
          f"cpu p50 {_ms(rc, 50):.3f} ms, p99 {_ms(rc, 99):.3f} ms; "
          f"{np.mean(evals['reference']):.0f} model evaluations per decision\n"
          f"  cached / reference: wall p50 {_ms(c, 50) / _ms(r, 50):.2f}, p99 {_ms(c, 99) / _ms(r, 99):.2f}; "
          f"cpu p50 {_ms(cc, 50) / _ms(rc, 50):.2f}, p99 {_ms(cc, 99) / _ms(rc, 99):.2f}; "
          f"commands that differ {differ}; fuel {tr.fuel_g:.2f} g, fallbacks {kernels['cached'].preview_fallbacks}")
