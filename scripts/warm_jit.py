"""Build every compiled kernel of mhems once into numba's on-disk cache (``make test`` runs
this before pytest).

In a fresh clone (CI) the cache is empty: without this step each pytest worker, each process
of a solve pool and each node process compiles the same kernels at the same time, minutes of
both cores (the DP sweep alone takes about a minute to compile under load). Here each is
compiled once, by the smallest problem that reaches it: the model (a short simulation), the
DP sweep (a coarse solve of a short cycle), which the SDP runs too, and the mpc's window DP (a
coarse SDP trained on the same cycle); beside them, in a second process on the other core, the
DP's reference kernel (the same solve). Prints what it did and how long it took; exits
non-zero if anything fails (the tests would fail the same way).
"""

from __future__ import annotations

import subprocess
import sys
import time


def _problem():
    from mhems.cycles import load_cycle
    from mhems.params import load_plant_params
    from mhems.settings import get_setting
    from mhems_offline import DPProblem, load_dp_grids

    cycle = load_cycle("nedc").window(0, 60)
    setting = get_setting("hybrid-cold")
    return cycle, setting, DPProblem(cycle, setting, load_plant_params(), load_dp_grids().with_steps(10000.0, 10.0, 0.5))


def reference_kernel() -> int:
    """``warm_jit.py --reference``: the DP's reference kernel alone (a second process)."""
    from mhems_offline import solve

    return 0 if solve(_problem()[2], kernel="ref").success else 1


def main() -> int:
    t0 = time.perf_counter()
    from mhems.params import load_plant_params
    from mhems.simulate import simulate
    from mhems.strategies import make_strategy
    from mhems_offline import solve
    from mhems_offline.causal.train import train_sdp

    cycle, setting, problem = _problem()
    plant = setting.plant(load_plant_params())
    simulate(cycle, plant, setting.initial_state(plant), make_strategy("rule-based", plant).controller())
    t_model = time.perf_counter()
    # the reference kernel in a second process (the other core), the fast one and what uses it here
    ref = subprocess.Popen([sys.executable, __file__, "--reference"])
    assert solve(problem, kernel="fast").success
    t_dp = time.perf_counter()
    sf, _ = train_sdp([cycle], "hybrid-cold", options={"energy_step_j": 10000.0, "temp_step_k": 20.0,
                                                      "sigma_step": 0.5, "max_iter": 5, "gamma": 0.95})
    make_strategy("mpc", plant, policy=sf, horizon_steps=5)  # loads (here: compiles) the window kernel
    t_sdp = time.perf_counter()
    if ref.wait() != 0:
        print("warm_jit: the DP's reference kernel failed", file=sys.stderr)
        return 1
    t_end = time.perf_counter()
    print(f"warm_jit: numba cache ready in {t_end - t0:.1f} s (model {t_model - t0:.1f} s, DP fast kernel "
          f"{t_dp - t_model:.1f} s, SDP + mpc window {t_sdp - t_dp:.1f} s; beside them the reference kernel, "
          f"done {t_end - t_model:.1f} s after the model)")
    return 0


if __name__ == "__main__":
    sys.exit(reference_kernel() if sys.argv[1:] == ["--reference"] else main())
