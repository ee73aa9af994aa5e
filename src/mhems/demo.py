"""``make demo``: the main job on built-in defaults, printed as small tables.

1. Baselines: NEDC forward simulation for both powertrains, cold and warm start
   (conventional: engine driving; hybrid: the rule-based strategy of ``mhems.strategy``).
"""

from __future__ import annotations

import argparse

from mhems.cli import baseline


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


def run_demo(args: argparse.Namespace) -> int:
    baseline_table(args.cycle, args.params)
    return 0
