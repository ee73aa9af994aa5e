"""Build every compiled kernel of mhems once into numba's on-disk cache (``make test`` runs
this before pytest).

In a fresh clone (CI) the cache is empty: without this step each pytest worker, each process
of a solve pool and each node process compiles the same kernels at the same time, minutes of
both cores (the DP sweep alone takes about a minute to compile under load). Here each is
compiled once, by the smallest problem that reaches it: the model (a short simulation), the
DP sweep and the reference kernel the SDP runs (a coarse solve of a short cycle with both),
and the mpc's window DP (a coarse SDP trained on the same cycle). Prints what it did and how
long it took; exits non-zero if anything fails (the tests would fail the same way).
"""

from __future__ import annotations

import sys
import time


def main() -> int:
    t0 = time.perf_counter()
    from mhems.cycles import load_cycle
    from mhems.params import load_plant_params
    from mhems.settings import get_setting
    from mhems.simulate import simulate
    from mhems.strategies import make_strategy
    from mhems_offline import DPProblem, load_dp_grids, solve
    from mhems_offline.causal.train import train_sdp

    cycle = load_cycle("nedc").window(0, 60)
    setting = get_setting("hybrid-cold")
    plant = setting.plant(load_plant_params())
    simulate(cycle, plant, setting.initial_state(plant), make_strategy("rule-based", plant).controller())
    t_model = time.perf_counter()
    grids = load_dp_grids().with_steps(10000.0, 10.0, 0.5)
    problem = DPProblem(cycle, setting, load_plant_params(), grids)
    for kernel in ("fast", "ref"):
        assert solve(problem, kernel=kernel).success
    t_dp = time.perf_counter()
    sf, _ = train_sdp([cycle], "hybrid-cold", options={"energy_step_j": 10000.0, "temp_step_k": 20.0,
                                                      "sigma_step": 0.5, "max_iter": 5, "gamma": 0.95})
    make_strategy("mpc", plant, policy=sf, horizon_steps=5)  # loads (here: compiles) the window kernel
    t_end = time.perf_counter()
    print(f"warm_jit: numba cache ready in {t_end - t0:.1f} s (model {t_model - t0:.1f} s, DP kernels "
          f"{t_dp - t_model:.1f} s, SDP + mpc window {t_end - t_dp:.1f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
