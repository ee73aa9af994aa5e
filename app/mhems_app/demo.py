"""``make demo``: the main job on built-in defaults, printed as small tables.

1. Baselines: NEDC forward simulation for both powertrains, cold and warm start
   (conventional: engine driving; hybrid: the rule-based strategy of ``mhems.strategies``).
2. The DP-optimal hybrid-cold policy (solved once, then cached by content hash under
   ``.cache/policies``), its fuel beside the baselines.
3. That policy run in lockstep through the three ROS 2 node processes (cycle player, plant,
   EMS), recorded to ``bags/``, its summary beside the offline optimum.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

from mhems.baseline import baseline


def baseline_table(cycle: str, params_file: str | None) -> dict[str, dict]:
    runs = {f"{pt}-{st}": baseline(cycle, pt, st, params_file)
            for pt in ("conventional", "hybrid") for st in ("cold", "warm")}
    print(f"\n== Baselines on {cycle} (forward simulation; hybrid = rule-based EMS)")
    print(f"{'powertrain':<14}{'start':<7}{'fuel_g':>9}{'l/100km':>9}{'warm-up_s':>11}{'cold increase':>15}")
    for pt in ("conventional", "hybrid"):
        warm = runs[f"{pt}-warm"]["fuel_g"]
        for st in ("cold", "warm"):
            r = runs[f"{pt}-{st}"]
            inc = f"{(r['fuel_g'] / warm - 1) * 100:+.1f} %" if st == "cold" else ""
            w = r["warmup_s"]
            print(f"{pt:<14}{st:<7}{r['fuel_g']:>9.1f}{r['fuel_l_per_100km']:>9.3f}"
                  f"{'never' if w is None else f'{w:.0f}':>11}{inc:>15}")
    return runs


def optimal_policy(cycle: str, params_file: str | None, runs: dict[str, dict]) -> tuple[str, dict]:
    from mhems_offline.dp.cache import get_or_solve

    path, dp = get_or_solve(cycle, "hybrid-cold", params_file, with_theta=True)
    conv = runs["conventional-cold"]["fuel_g"]
    rule = runs["hybrid-cold"]["fuel_g"]
    how = "from cache" if dp.get("cached") else f"solved in {dp['solve_s']:.1f} s"
    print(f"\n== DP-optimal EMS, hybrid cold start on {cycle} ({how}; policy {path})")
    print(f"{'strategy':<34}{'fuel_g':>9}{'l/100km':>9}{'vs conventional':>17}")
    for name, fuel, l100 in (("conventional, engine driving", conv, runs["conventional-cold"]["fuel_l_per_100km"]),
                             ("hybrid, rule-based", rule, runs["hybrid-cold"]["fuel_l_per_100km"]),
                             ("hybrid, DP policy (forward sim.)", dp["fuel_g"], dp["fuel_l_per_100km"])):
        print(f"{name:<34}{fuel:>9.1f}{l100:>9.3f}{(fuel / conv - 1) * 100:>+16.1f}%")
    inf = dp.get("infeasible_steps")
    for line in objective_lines(dp):
        print(line)
    print(f"infeasible steps {inf}" + (" - INFEASIBLE RUN" if inf else ""))
    return str(path), dp


def objective_lines(dp: dict) -> list[str]:
    """The DP run's fuel, its comfort penalties and J_0, one figure a line (a solve summary:
    ``fuel_g``, ``penalty_g``, ``objective_g``, ``dp_objective_g``, ``interpolation_gap_g``).

    The fuel excludes the penalties; J_0 is the DP's objective (fuel + penalties), so it is
    compared with the forward run's objective, never with its fuel.
    """
    dp = dict(dp)
    if dp.get("dp_objective_g") is None and dp.get("dp_fuel_g") is not None:  # a policy cached before the names
        dp["dp_objective_g"] = dp["dp_fuel_g"]
        gap = dp.get("forward_minus_dp_g")
        if gap is not None and dp.get("fuel_g") is not None:
            dp.update(interpolation_gap_g=gap, objective_g=dp["dp_objective_g"] + gap,
                      interpolation_gap_pct=dp.get("forward_minus_dp_pct"))
            dp["penalty_g"] = dp["objective_g"] - dp["fuel_g"]
    f = lambda x, nd=2: "-" if x is None else f"{x:.{nd}f}"  # noqa: E731
    starts = dp.get("engine_starts")
    return [
        f"{'fuel (forward simulation)':<34}{f(dp.get('fuel_g'))} g",
        f"{'comfort penalties':<34}{f(dp.get('penalty_g'))} g"
        + (f" ({starts} engine starts)" if starts is not None else ""),
        f"{'objective = fuel + penalties':<34}{f(dp.get('objective_g'))} g",
        f"{'DP optimum J_0 (objective)':<34}{f(dp.get('dp_objective_g'))} g: the objective "
        f"{f(dp.get('interpolation_gap_g'))} g ({f(dp.get('interpolation_gap_pct'))} %) from J_0, "
        f"which interpolates the cost-to-go between grid points (the EMS decides at the actual state)",
    ]


def closed_loop(cycle: str, params_file: str | None, policy: str, dp: dict) -> int:
    cmd = [sys.executable, "-m", "mhems_app.cli", "emulate", "--cycle", cycle, "--setting", "hybrid-cold",
           "--policy", policy, "--clock", "lockstep", "--json"]
    if params_file:
        cmd += ["--params", params_file]
    print(f"\n== Closed loop over ROS 2 (lockstep, 3 node processes): {' '.join(cmd[2:])}", flush=True)
    proc = subprocess.run(cmd, stdout=subprocess.PIPE, text=True)
    try:
        out = json.loads(proc.stdout)
    except json.JSONDecodeError:
        print(proc.stdout, file=sys.stderr)
        print(f"mhems demo: the emulation failed (exit {proc.returncode})", file=sys.stderr)
        return proc.returncode or 1
    rows = (("offline forward simulation, fuel", f"{out['offline_fuel_g']:.4f} g"),
            ("closed loop over ROS 2", f"{out['fuel_g']:.4f} g (rel. diff {out['fuel_rel_diff']:.1e})"),
            ("steps", f"{out['steps']} of {out['n_steps']}"),
            ("loop time / real-time factor", f"{out['loop_time_s']:.2f} s / {out['rtf']:.0f}x"),
            ("command latency p50 / p99", f"{out['latency_ms_p50']:.2f} / {out['latency_ms_p99']:.2f} ms"),
            ("deadline misses / fallback steps", f"{out['deadline_misses']} / {out['fallback_steps']}"),
            ("recording", str(out.get("record"))))
    for name, val in rows:
        print(f"{name:<34}{val}")
    print(f"{'(DP optimum J_0, an objective)':<34}{dp['dp_objective_g']:.4f} g (fuel + penalties; not a fuel)")
    if out.get("record"):
        print(f"(inspect it: .venv/bin/mhems bag info {out['record']}; "
              f".venv/bin/mhems bag plot {out['record']} --out run.png)")
    return proc.returncode


def run_demo(args: argparse.Namespace) -> int:
    runs = baseline_table(args.cycle, args.params)
    policy, dp = optimal_policy(args.cycle, args.params, runs)
    return closed_loop(args.cycle, args.params, policy, dp)
