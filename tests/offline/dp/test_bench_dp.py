"""DP benchmarks (``make bench``; print figures, assert nothing about time).

Reference problem: hybrid-cold NEDC at the default grids (301 x 3 x 31 states, 23 controls,
1180 stages). Ratios are against the kernel before the lookahead work (issue "A DP optimum
you can trust"): 5.6 ns per (state, control) pair on 2 threads, 9.1 ns on the 14 043-state
grid as measured here on the same day. Figures: solve seconds, evaluations per second, peak RSS, numba compile time
(fresh cache) vs cache load, growth with the E_r and theta grid sizes, and where the time
goes (model evaluation, interpolation, forward simulation). Each measurement that needs a
clean process (peak memory, compile) runs in a subprocess.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import time

import pytest

pytestmark = pytest.mark.bench

REFERENCE = textwrap.dedent(r"""
    import json, resource, sys, time
    t0 = time.perf_counter()
    import numba
    from mhems.cycles import load_cycle
    from mhems.params import load_plant_params
    from mhems.settings import get_setting
    from mhems_offline import DPProblem, load_dp_grids, solve
    from mhems_offline.dp.solver import FULL, MODEL_ONLY, run_backward
    import_s = time.perf_counter() - t0
    what = sys.argv[1]
    cycle = load_cycle("nedc")
    if what == "long":  # a 3-hour cycle: NEDC repeated to 10 800 steps
        import numpy as np
        from mhems.cycles import Cycle
        reps = int(np.ceil(10800 / cycle.n_steps))
        v = np.concatenate([cycle.speed_kmh[:-1]] * reps + [cycle.speed_kmh[-1:]])[:10801]
        cycle = Cycle("nedc-3h", "", np.arange(v.size, dtype=float), v)
    prob = DPProblem(cycle, get_setting("hybrid-cold"), load_plant_params(), load_dp_grids(), True)
    out = {"import_s": import_s, "threads": numba.get_num_threads()}
    if what == "compile":
        t = time.perf_counter()
        o = run_backward(DPProblem(load_cycle("nedc").window(0, 2), prob.setting, prob.params, prob.grids, True))
        out["first_call_s"] = time.perf_counter() - t
        out["compile_s"] = o["compile_s"]
    elif what == "solve":
        t = time.perf_counter()
        res = solve(prob)
        out["total_s"] = time.perf_counter() - t
        out.update(res.summary())
        out["compile_or_load_s"] = res.stats["compile_s"]
        import io
        out["policy_bytes"] = len(res.policy.to_bytes())
        out["map_bytes"] = int(res.policy.control_map.nbytes)
        out["cost_to_go_bytes"] = int(res.policy.cost_to_go.q.nbytes)
    elif what == "long":
        from mhems_offline.dp.memory import memory_estimate_bytes
        out["estimate_bytes"] = memory_estimate_bytes(prob)
        res = solve(prob)
        out.update(res.summary())
    elif what == "dwell":  # the same grid with and without the dwell state, interleaved, best of 2
        import dataclasses
        base = prob.params
        cfgs = {"no dwell": (0.0, 0.0), "default: on 3 s, off 3 s": (3.0, 3.0), "on 5 s, off 5 s": (5.0, 5.0),
                "on 10 s, off 10 s": (10.0, 10.0), "off 10 s only": (0.0, 10.0)}
        rows = {}
        for rep in range(2):
            for name, (on, off) in cfgs.items():
                p = dataclasses.replace(base, modes=dataclasses.replace(base.modes, engine_on_min_s=on,
                                                                        engine_off_min_s=off))
                q = DPProblem(cycle, prob.setting, p, prob.grids, True)
                o = run_backward(q)
                r = rows.setdefault(name, {"solve_s": [], "classes": len(q.mode_prev_classes),
                                           "codes": len(q.mode_prev_axis),
                                           "pairs_per_stage": q.evaluations_per_stage,
                                           "model_per_stage": q.model_evaluations_per_stage})
                r["solve_s"].append(o["solve_s"])
        out["dwell"] = rows
    elif what == "kernels":  # today's kernel and the new one, alternating, 2 threads then 1
        import os
        out["load_before"] = os.getloadavg()[0]
        rows = {}
        for threads in (numba.config.NUMBA_NUM_THREADS, 1):
            numba.set_num_threads(threads)
            for rep in range(2):
                for kern in ("ref", "fast"):
                    c0 = time.process_time()
                    o = run_backward(prob, kernel=kern)
                    cpu = time.process_time() - c0
                    r = rows.setdefault(f"{kern}/{threads}", {"solve_s": [], "cpu_s": []})
                    r["solve_s"].append(o["solve_s"])
                    r["cpu_s"].append(cpu)
        out["kernels"] = rows
        out["evaluations"] = o["evaluations"]
        out["load_after"] = os.getloadavg()[0]
    elif what == "breakdown":
        full = run_backward(prob)
        model = run_backward(prob, what=MODEL_ONLY)
        numba.set_num_threads(1)
        full1 = run_backward(prob)
        model1 = run_backward(prob, what=MODEL_ONLY)
        res = solve(prob)
        out.update(full_s=full["solve_s"], model_s=model["solve_s"], evaluations=full["evaluations"],
                   full1_s=full1["solve_s"], model1_s=model1["solve_s"], forward_s=res.forward_s)
    out["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    print(json.dumps(out))
""")


def _run(what: str, env: dict | None = None) -> dict:
    e = dict(os.environ)
    e.setdefault("PYTHONPATH", os.pathsep.join(p for p in sys.path if p))
    if env:
        e.update(env)
    r = subprocess.run([sys.executable, "-c", REFERENCE, what], env=e, capture_output=True, text=True, check=True)
    return json.loads(r.stdout.strip().splitlines()[-1])


def test_bench_compile_time(tmp_path):
    env = {"NUMBA_CACHE_DIR": str(tmp_path / "numba")}
    cold = _run("compile", env)  # empty cache: compiles the kernel and the plant
    warm = _run("compile", env)  # same cache: loads
    print(f"\nnumba kernel: first call with an empty cache {cold['compile_s']:.1f} s "
          f"(import {cold['import_s']:.1f} s); from the cache {warm['compile_s']:.2f} s "
          f"(import {warm['import_s']:.1f} s)")


def test_bench_reference_solve():
    d = _run("solve")
    nominal = d["stages"] * d["evaluations_per_stage"]
    print(f"\nhybrid-cold NEDC, default grids, {d['threads']} numba threads:\n"
          f"  solve_s {d['solve_s']:.2f} s = {d['solve_s'] / 3.0:.2f} x the 3 s goal "
          f"(+ {d['forward_s']:.2f} s forward simulation, kernel load "
          f"{d['compile_or_load_s']:.2f} s)\n"
          f"  states/stage {d['states_per_stage']}, controls {d['controls']}, evaluations/stage "
          f"{d['evaluations_per_stage']} (phi_pre 2 and 3 merged)\n"
          f"  evaluations/s: {nominal / d['solve_s'] / 1e6:.1f} M (state x control per s)\n"
          f"  {1e9 * d['solve_s'] / nominal:.2f} ns per (state, control) pair = "
          f"{1e9 * d['solve_s'] / nominal / 5.6:.2f} x the 5.6 ns of the kernel before\n"
          f"  peak RSS {d['peak_rss_mb']:.0f} MiB = {d['peak_rss_mb'] / 1024:.2f} x the 1 GB goal (quantised "
          f"cost-to-go {d['cost_to_go_bytes'] / 2**20:.0f} MiB, estimate checked before the solve "
          f"{d['memory_estimate_bytes'] / 2**20:.0f} MiB)\n"
          f"  DP {d['dp_fuel_g']:.3f} g, forward {d['fuel_g']:.3f} g ({d['forward_minus_dp_pct']:+.3f} %), "
          f"infeasible steps {d['infeasible_steps']}\n"
          f"  policy file {d['policy_bytes']:,} bytes (map {d['map_bytes']:,} bytes uncompressed)")


def test_bench_three_hour_cycle_memory():
    """A 10 800-step cycle at the default grids: peak memory against the 4 GB goal."""
    d = _run("long")
    print(f"\n3-hour cycle (10 800 steps, default grids): peak RSS {d['peak_rss_mb']:.0f} MiB = "
          f"{d['peak_rss_mb'] / 4096:.2f} x the 4 GB goal (estimate {d['estimate_bytes'] / 2**20:.0f} MiB), "
          f"solve {d['solve_s']:.1f} s, fuel {d['fuel_g']:.1f} g, infeasible steps {d['infeasible_steps']}")


def test_bench_dwell_state():
    """The DP with the dwell state against the same grid without it (goal: at most 2x)."""
    d = _run("dwell")["dwell"]
    t0 = min(d["no dwell"]["solve_s"])
    print("\nhybrid-cold NEDC, default grids, per-start penalty as in params/plant.yaml, best of 2 (interleaved):")
    print(f"  {'dwell times':<26} {'codes':>5} {'classes':>7} {'pairs/stage':>11} {'model/stage':>11} {'solve s':>8} "
          f"{'ratio':>6}")
    for name, r in d.items():
        t = min(r["solve_s"])
        print(f"  {name:<26} {r['codes']:>5} {r['classes']:>7} {r['pairs_per_stage']:>11} {r['model_per_stage']:>11} "
              f"{t:>8.2f} {t / t0:>5.2f}x")


#: The limit estimate of docs/DP.md sec. 6: ns per (state, control) pair per core this
#: machine could reach on the reference problem (2.45 GHz Zen 3, AVX2), and the goal of
#: the issue "A 4x faster DP kernel".
LIMIT_NS_PER_PAIR_CORE = 2.5
GOAL_NS_PER_PAIR_CORE = 4.5


@pytest.mark.timeout(1800)  # 8 reference solves
def test_bench_kernels_side_by_side():
    """Today's kernel (``kernel_ref``) and the new one on the reference problem, in one
    process, alternating (so that the load of the machine hits both alike): ns per pair per
    core (wall seconds x threads / pairs), the ratio, and the fraction of the limit."""
    d = _run("kernels")
    n = d["evaluations"]
    rows = d["kernels"]
    print(f"\nkernels side by side, hybrid-cold NEDC, default grids and comfort constraints, {n:,} pairs, "
          f"best of 2 alternating runs (load average {d['load_before']:.1f} before, {d['load_after']:.1f} after):")
    print(f"  {'kernel':<8} {'threads':>7} {'solve s':>8} {'ns/pair/core':>13} {'cpu ns/pair':>12} {'vs ref':>7} "
          f"{'limit/x':>8} {'goal/x':>7}")
    for threads in sorted({int(k.split('/')[1]) for k in rows}, reverse=True):
        ref = min(rows[f"ref/{threads}"]["solve_s"])
        for kern in ("ref", "fast"):
            r = rows[f"{kern}/{threads}"]
            t = min(r["solve_s"])
            ns = 1e9 * t * threads / n
            cpu = 1e9 * min(r["cpu_s"]) / n
            print(f"  {kern:<8} {threads:>7} {t:>8.2f} {ns:>13.2f} {cpu:>12.2f} {ref / t:>6.2f}x "
                  f"{LIMIT_NS_PER_PAIR_CORE / ns:>8.2f} {GOAL_NS_PER_PAIR_CORE / ns:>7.2f}")


def test_bench_breakdown():
    d = _run("breakdown")
    n = d["evaluations"]
    print(f"\nwhere the time goes (hybrid-cold NEDC, default grids, {n:,} (state, control) pairs):")
    for label, full, model in (("2 threads", d["full_s"], d["model_s"]), ("1 thread", d["full1_s"], d["model1_s"])):
        print(f"  {label}: model {model:.2f} s ({model / n * 1e9:.1f} ns a pair), interpolation + argmin "
              f"{full - model:.2f} s ({(full - model) / n * 1e9:.1f} ns), total backward {full:.2f} s")
    print(f"  threads speed-up {d['full1_s'] / d['full_s']:.2f}x; forward simulation {d['forward_s']:.2f} s")


def test_bench_grid_scaling(params, nedc, default_grids):
    """Time per stage vs grid size (NEDC[40:140])."""
    from mhems.settings import get_setting
    from mhems_offline.dp.problem import DPProblem
    from mhems_offline.dp.solver import run_backward

    cyc = nedc.window(40, 140)
    rows = []
    for de in (5000.0, 2000.0, 1000.0, 500.0):
        for dt in (10.0, 4.0, 2.0):
            g = default_grids.with_steps(de, dt)
            prob = DPProblem(cyc, get_setting("hybrid-cold"), params, g, True)
            o = run_backward(prob)
            rows.append((g.energy_j.size, g.temp_c.size, prob.states_per_stage, o["solve_s"] / cyc.n_steps,
                         o["solve_s"] / o["evaluations"]))
    print("\n  n_E  n_theta  states/stage  ms/stage  ns/evaluation   (NEDC[40:140], 23 controls)")
    for ne, nt, s, t, pe in rows:
        print(f"  {ne:4d}  {nt:7d}  {s:12d}  {t * 1e3:8.2f}  {pe * 1e9:13.0f}")
    ne, nt, s, t, _ = rows[-1]
    print(f"  reference grid at this rate: {t * nedc.n_steps:.1f} s for 1180 stages")
    old = next(r for r in rows if r[0] == 151 and r[1] == 31)
    print(f"  the old default grid (1000 J / 2 K) at this rate: {old[3] * nedc.n_steps:.1f} s; "
          f"per pair {old[4] * 1e9:.1f} ns")


def test_bench_paper(tmp_path):
    from mhems_offline.cli.dp import paper_main

    t = time.perf_counter()
    rc = paper_main(["--out", str(tmp_path), "--no-cache"])
    wall = time.perf_counter() - t
    assert rc == 0
    print(f"\nmhems paper (5 cycles x 4 settings + 5 without theta = 15 solves at the default grids, and "
          f"15 more at 2x coarser grids for the error bars): {wall:.1f} s = {wall / 60.0:.2f} x the 60 s goal")
    print((tmp_path / "results.md").read_text())
