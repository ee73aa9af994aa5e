"""The files of ``mhems paper``: ``results.csv``, ``results.md`` (ours beside the paper's
figures), the generated blocks of the docs (:func:`report_blocks`, :data:`REPORT_BLOCKS`)
and the figures ``fig6.png`` / ``fig7.png``; every file written atomically.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any

import numpy as np

from mhems.atomic import atomic_open, atomic_path
from mhems.cycles import MISSING
from mhems_offline.studies.paper_figures import (DRIVABILITY, LABELS, PAPER, PAPER_ENGINE_ONLY_S, SETTINGS, WARM_EMPTY,
                                                  PaperResult)


def _pm(x: Any, err: Any, nd: int = 1, unit: str = "", basis: str = "") -> str:
    """``x ± err unit``; ``*`` after the error when it is a finest difference of a sequence not
    in the asymptotic range (``basis``, :func:`mhems_offline.studies.converge.error_estimate`)."""
    if err is None or x is None:
        return _fmt(x, nd, unit)
    star = "*" if basis.startswith("not in") else ""
    return f"{_fmt(x, nd)} ± {err:.{nd}f}{star}{unit}"


def _fmt(x: Any, nd: int = 1, unit: str = "") -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    return f"{x:.{nd}f}{unit}"


def _warm(x: float | None, row: dict) -> str:
    return f"not reached in {row['n_steps']} s" if x is None else f"{x:.0f} s"


def _fmt_rng(r: list[float] | None, nd: int = 1, unit: str = " %") -> str:
    return "-" if r is None else f"{r[0]:.{nd}f} - {r[1]:.{nd}f}{unit}"


def write_csv(path: Path, runs: list[dict]) -> None:
    cols = ["cycle", "setting", "powertrain", "with_theta", "comfort", "engage_min_j", "fuel_g", "fuel_l_per_100km",
            "penalty_g", "objective_g", "dp_model", "dp_objective_g", "interpolation_gap_g", "interpolation_gap_pct",
            "warmup_s", "engine_only_s", "first_engine_off_s", *DRIVABILITY, "solve_s",
            "states_per_stage", "controls", "feasible", "infeasible_steps", "infeasible_at", "dead_states",
            "energy_balance_rel", "lookup", "distance_km", "grid_level"]
    with atomic_open(path, "w", newline="") as f:  # an old results.csv survives a failure
        w = csv.writer(f)
        w.writerow(cols)
        for r in runs:
            w.writerow(["" if r.get(c) is None else r.get(c) for c in cols])
        for m in MISSING:
            w.writerow([m] + ["not public"] + [""] * (len(cols) - 2))


def _fuel_lines(res: PaperResult) -> list[str]:
    """The fuel of every run of the table (with its ±)."""
    rows = res.per_cycle
    L = ["", "## Fuel per run", "",
         "| cycle | conv. cold | conv. warm | hybrid cold | hybrid warm | hybrid cold, no theta |",
         "|---|---|---|---|---|---|"]
    inf = {(r["cycle"], r["setting"], r["with_theta"]): r.get("infeasible_steps") or 0 for r in res.runs}
    for r in rows:
        cells = []
        for s in SETTINGS:
            n_inf = inf.get((r["cycle"], s, True), 0)
            cells.append(f"{_pm(r[f'fuel_g[{s}]'], r.get(f'fuel_g[{s}]_err'), basis=r.get(f'fuel_g[{s}]_err_basis', ''))} g"
                         f" / {_fmt(r[f'l_per_100km[{s}]'], 2)} l"
                         + (f" **INFEASIBLE ({n_inf} steps)**" if n_inf else ""))
        nt = r["fuel_g[hybrid-cold, no theta]"]
        n_inf = inf.get((r["cycle"], "hybrid-cold", False), 0)
        nk = "fuel_g[hybrid-cold, no theta]"
        cells.append(f"{_pm(nt, r.get(f'{nk}_err'), basis=r.get(f'{nk}_err_basis', ''))} g"
                     + (f" **INFEASIBLE ({n_inf} steps)**" if n_inf else ""))
        L.append(f"| {LABELS.get(r['cycle'], r['cycle'])} | " + " | ".join(cells) + " |")
    for m in MISSING:
        L.append(f"| {LABELS.get(m, m)} | not public | not public | not public | not public | not public |")
    return L


def _per_cycle_lines(rows: list[dict]) -> list[str]:
    """The per-cycle figures beside the paper's."""
    L: list[str] = []
    L += ["", "## Figures beside the paper's", "",
          "| cycle | cold increase conv. | cold increase hybrid | saving warm | saving cold | saving lost "
          "| warm-up conv. cold | warm-up hybrid cold | hybrid vs conv. warm-up | first flywheel traction (hybrid cold) "
          "| no-theta extra fuel |",
          "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        e = lambda k, nd=1, u=" %": _pm(r[k], r.get(f"{k}_err"), nd, u, r.get(f"{k}_err_basis", ""))  # noqa: E731
        L.append(f"| {LABELS.get(r['cycle'], r['cycle'])} | {e('cold_increase_conventional_pct')} "
                 f"| {e('cold_increase_hybrid_pct')} | {e('saving_warm_pct')} "
                 f"| {e('saving_cold_pct')} | {e('saving_lost_points', 1, ' pt')} "
                 f"| {_warm(r['warmup_s[conventional-cold]'], r)} | {_warm(r['warmup_s[hybrid-cold]'], r)} "
                 f"| {_fmt(r['warmup_hybrid_vs_conventional_pct'], 0, ' %')} | {_fmt(r['engine_only_s'], 0, ' s')} "
                 f"| {e('no_theta_extra_pct', 2)} |")
    for m in MISSING:
        L.append(f"| {LABELS.get(m, m)} | " + " | ".join(["not public"] * 10) + " |")
    return L


def _overall_lines(res: PaperResult, rows: list[dict], ov: dict) -> list[str]:
    """The ranges over the cycles beside the paper's figures."""
    L: list[str] = []
    L += ["", "| figure | ours | paper |", "|---|---|---|",
          f"| cold-start fuel increase, conventional | {_fmt_rng(ov['cold_increase_conventional_pct'])} "
          f"| {PAPER['cold_increase_conventional_pct']} |",
          f"| cold-start fuel increase, hybrid | {_fmt_rng(ov['cold_increase_hybrid_pct'])} "
          f"| {PAPER['cold_increase_hybrid_pct']} |",
          f"| fuel saving, warm start | {_fmt_rng(ov['saving_warm_pct'])} (JC08, CADC "
          f"{_fmt_rng(ov['saving_warm_pct_urban'])}; others {_fmt_rng(ov['saving_warm_pct_other'])}) "
          f"| {PAPER['saving_warm_pct']} |",
          f"| fuel saving, cold start | {_fmt_rng(ov['saving_cold_pct'])} | {PAPER['saving_cold_pct']} |",
          f"| saving lost by the cold start | {_fmt_rng(ov['saving_lost_points'], 1, ' points')} "
          f"| {PAPER['saving_lost_points']} |",
          f"| warm-up time, hybrid vs conventional | {_fmt_rng(ov['warmup_hybrid_vs_conventional_pct'], 0)} "
          f"longer | {PAPER['warmup_hybrid_vs_conventional']} |"]
    nedc = next((r for r in rows if r["cycle"] == "nedc"), None)
    if nedc:
        L.append(f"| hybrid cold NEDC: engine driving only until (first flywheel traction) "
                 f"| {_fmt(nedc['engine_only_s'], 0, ' s')} | {PAPER['engine_only_s']} |")
        L.append(f"| hybrid cold NEDC: E_r joins the warm-start trajectory (mean abs. difference after 300 s) "
                 f"| {_fmt(nedc['e_mean_abs_diff_vs_warm_kj'], 1, ' kJ')} of 150 kJ | converges (Fig. 7) |")
    if nedc:
        L.append(f"| hybrid cold NEDC: first engine-off (mode 1, standstill included) "
                 f"| {_fmt(nedc['first_engine_off_s'], 0, ' s')} | - |")
    L += [f"| EMS without theta: extra fuel on the cold plant (fuel vs fuel) | {_fmt_rng(ov['no_theta_extra_pct'], 2)} "
          f"| {PAPER['no_theta_extra_pct']} |",
          f"| EMS without theta: extra objective (fuel + penalties vs fuel + penalties) "
          f"| {_fmt_rng(ov['no_theta_extra_objective_pct'], 2)} | {PAPER['no_theta_extra_pct']} |"]
    return L


def write_markdown(path: Path, res: PaperResult, cycles: tuple[str, ...]) -> None:
    rows, ov = res.per_cycle, res.overall
    bad = res.infeasible_runs()
    L = ["# Paper reproduction (Section VI)", "",
         "Fuel (`fuel_g`) from the forward simulation of each DP policy on its plant, comfort penalties "
         "excluded. The DP minimises an objective, fuel + comfort penalties: results.csv has per run the "
         "penalties (`penalty_g`), the objective (`objective_g`), the DP's J_0 (`dp_objective_g`) and "
         "their difference (`interpolation_gap_g`). Every percentage compares a fuel with a fuel or an "
         "objective with an objective. Our plant stands in for the paper's unpublished model [24], so the "
         "numbers differ; the directions are what must hold (docs/DP.md).", "",
         (f"**{len(bad)} run(s) have infeasible steps and do not meet the cycle's demand: {', '.join(bad)}.**"
          if bad else "Every run met the cycle's demand in every step (no infeasible step)."), "",
         (f"Grids: {res.grids_note}. ± is the discretisation error of each figure at these grids, "
          f"estimated from grids twice as coarse by the rule of `mhems converge`: first order assumed with "
          f"one coarser level; with two, the observed order, or the finest difference marked * when the "
          f"sequence is not in the asymptotic range." if res.grids_note else ""), "",
         f"Comfort constraints (hybrid): {_comfort_text(res.comfort)} (the runs without them: section "
         f"\"Comfort constraints and drivability\").", ""]
    L += _fuel_lines(res) + _per_cycle_lines(rows) + _comfort_markdown(res, rows, ov) + _overall_lines(res, rows, ov)
    L += _objective_markdown(rows) + _no_theta_markdown(rows) + _saving_lost_markdown(rows, ov)
    L += _fig7_markdown(res, rows, ov)
    L += ["", f"EHV ({MISSING.get('ehv', 'missing')}): not public, not reproduced.", "",
          f"Wall time of all solves: {res.wall_s:.1f} s.", ""]
    with atomic_open(path, "w") as f:
        f.write("\n".join(L))


def _objective_markdown(rows: list[dict]) -> list[str]:
    """Fuel, penalties, objective and J_0 of the hybrid-cold runs, each in its own column."""
    L = ["", "## Fuel and objective (hybrid cold)", "",
         "fuel: the forward run's fuel; penalties: the comfort penalties it incurred; objective = fuel + "
         "penalties, what the DP minimises; J_0: the DP's optimum of the objective, interpolated on the "
         "grid; gap = objective - J_0.", "",
         "| cycle | fuel | penalties | objective | J_0 | gap |", "|---|---|---|---|---|---|"]
    for r in rows:
        k = lambda key: r.get(f"{key}[hybrid-cold]")  # noqa: E731
        L.append(f"| {LABELS.get(r['cycle'], r['cycle'])} | {_fmt(r.get('fuel_g[hybrid-cold]'), 2, ' g')} "
                 f"| {_fmt(k('penalty_g'), 2, ' g')} | {_fmt(k('objective_g'), 2, ' g')} "
                 f"| {_fmt(k('dp_objective_g'), 2, ' g')} | {_fmt(k('interpolation_gap_g'), 2, ' g')} |")
    return L


def _no_theta_markdown(rows: list[dict]) -> list[str]:
    """The no-theta EMS's cost on the cold plant in fuel and in objective, each with its ±."""
    L = ["", "## EMS without theta on the cold plant: in fuel and in objective", "",
         "fuel: the no-theta run's fuel against the 3-state run's fuel; objective: its fuel + penalties "
         "against the 3-state run's fuel + penalties; vs J_0: its objective against the 3-state DP's J_0 "
         "(both objectives). The no-theta EMS makes more engine starts, so its objective cost exceeds its "
         "fuel cost.", "",
         "| cycle | extra fuel | extra objective | objective vs J_0 | engine starts, 3-state / no theta |",
         "|---|---|---|---|---|"]
    for r in rows:
        e = lambda k: _pm(r.get(k), r.get(f"{k}_err"), 2, " %", r.get(f"{k}_err_basis", ""))  # noqa: E731
        L.append(f"| {LABELS.get(r['cycle'], r['cycle'])} | {e('no_theta_extra_pct')} "
                 f"| {e('no_theta_extra_objective_pct')} | {e('no_theta_extra_vs_dp_pct')} "
                 f"| {_fmt(r.get('engine_starts[hybrid-cold]'), 0)} / "
                 f"{_fmt(r.get('engine_starts[hybrid-cold, no theta]'), 0)} |")
    return L


def _saving_lost_markdown(rows: list[dict], ov: dict) -> list[str]:
    """The saving lost by the cold start as rotor part + temperature part."""
    L = ["", "## The saving lost by the cold start, split", "",
         f"Table II's warm start has E_max / 2 in the rotor, the cold start an empty one. A warm start "
         f"with an empty rotor (`{WARM_EMPTY.name}`) splits the loss: rotor part = saving warm - saving "
         f"warm with an empty rotor; temperature part = saving warm with an empty rotor - saving cold.", "",
         "| cycle | saving warm | saving warm, empty rotor | saving cold | lost | rotor part | temperature part |",
         "|---|---|---|---|---|---|---|"]
    for r in rows:
        e = lambda k, u=" %": _pm(r.get(k), r.get(f"{k}_err"), 1, u, r.get(f"{k}_err_basis", ""))  # noqa: E731
        L.append(f"| {LABELS.get(r['cycle'], r['cycle'])} | {e('saving_warm_pct')} | {e('saving_warm_empty_pct')} "
                 f"| {e('saving_cold_pct')} | {e('saving_lost_points', ' pt')} | {e('saving_lost_rotor_points', ' pt')} "
                 f"| {e('saving_lost_temperature_points', ' pt')} |")
    L.append(f"| range | | {_fmt_rng(ov.get('saving_warm_empty_pct'))} | | "
             f"{_fmt_rng(ov.get('saving_lost_points'), 1, ' pt')} | {_fmt_rng(ov.get('saving_lost_rotor_points'), 1, ' pt')} "
             f"| {_fmt_rng(ov.get('saving_lost_temperature_points'), 1, ' pt')} |")
    return L


def _fig7_markdown(res: "PaperResult", rows: list[dict], ov: dict) -> list[str]:
    """The Fig. 7 start per cycle and the paper's figures with the Fig. 7 rule on and off."""
    rule = res.rule or {}
    if not res.rule_per_cycle:
        return []
    tab = rule.get("table_j", 0.0)
    on_rows, off_rows = (rows, res.rule_per_cycle) if tab else (res.rule_per_cycle, rows)
    on_ov, off_ov = (ov, res.rule_overall) if tab else (res.rule_overall, ov)
    on_j = tab if tab else rule.get("toggled_j")
    L = ["", "## The Fig. 7 start: the flywheel engagement rule on and off", "",
         f"The rule (`{rule.get('key')}`, {rule.get('source')}): the flywheel clutch engages the rotor "
         f"for driving (a switch from engine driving, mode 3, to mode 1 or 2) only while it holds at least "
         f"{on_j / 1000.0:g} kJ; below, the rotor is charged by braking only. Off: no such rule. The tables "
         f"above are with the rule {'on' if tab else 'off'}. First engine-off: the "
         f"first step in mode 1 (standstill included); first flywheel traction: the first step where the "
         f"rotor drives the car (mode 1 with traction, or mode 2). Paper: engine driving only for about "
         f"the first {PAPER_ENGINE_ONLY_S:.0f} s of the cold NEDC.", "",
         "| cycle | engine driving (mode 3) until, off / on | first engine-off, off / on "
         "| first flywheel traction, off / on | paper | warm-up hybrid vs conv., off / on "
         "| fuel hybrid cold, off / on | fuel hybrid warm, off / on |",
         "|---|---|---|---|---|---|---|---|"]
    on_by = {r["cycle"]: r for r in on_rows}
    for r in off_rows:
        o = on_by.get(r["cycle"], {})
        both = lambda k, nd=0, u=" s": f"{_fmt(r.get(k), nd, u)} / {_fmt(o.get(k), nd, u)}"  # noqa: E731
        L.append(f"| {LABELS.get(r['cycle'], r['cycle'])} | {both('engine_driving_until_s')} | {both('first_engine_off_s')} "
                 f"| {both('first_traction_s')} | {f'{PAPER_ENGINE_ONLY_S:.0f} s' if r['cycle'] == 'nedc' else '-'} "
                 f"| {both('warmup_hybrid_vs_conventional_pct', 0, ' %')} | {both('fuel_g[hybrid-cold]', 1, ' g')} "
                 f"| {both('fuel_g[hybrid-warm]', 1, ' g')} |")
    L += ["", "| figure | rule off | rule on | paper |", "|---|---|---|---|"]
    for key, label, nd, unit in (("cold_increase_hybrid_pct", "cold-start fuel increase, hybrid", 1, " %"),
                                 ("saving_warm_pct", "fuel saving, warm start", 1, " %"),
                                 ("saving_cold_pct", "fuel saving, cold start", 1, " %"),
                                 ("saving_lost_points", "saving lost by the cold start", 1, " points"),
                                 ("saving_lost_rotor_points", "... of it the rotor part", 1, " points"),
                                 ("saving_lost_temperature_points", "... of it the temperature part", 1, " points"),
                                 ("warmup_hybrid_vs_conventional_pct", "warm-up, hybrid vs conventional (longer by)",
                                  0, " %")):
        paper = PAPER.get(key, PAPER.get(key.replace("_pct", "_pct"), "-"))
        if key == "warmup_hybrid_vs_conventional_pct":
            paper = PAPER["warmup_hybrid_vs_conventional"]
        elif key.startswith("saving_lost_") and key != "saving_lost_points":
            paper = "-"
        L.append(f"| {label} | {_fmt_rng(off_ov.get(key), nd, unit)} | {_fmt_rng(on_ov.get(key), nd, unit)} "
                 f"| {paper} |")
    return L


#: The blocks ``mhems paper --report-into FILE`` writes (FILE has the markers of those it wants:
#: ``mhems_offline.studies.docs_report``), each a table of results.md.
REPORT_BLOCKS = ("paper-fuel", "paper-per-cycle", "paper-comfort", "paper-figures", "paper-objective",
                 "paper-no-theta", "paper-saving-lost", "paper-fig7", "readme-paper")


def _table_only(lines: list[str]) -> str:
    """``lines`` without their leading "## heading" (a doc has its own)."""
    out = list(lines)
    while out and (not out[0].strip() or out[0].startswith("## ")):
        out.pop(0)
    return "\n".join(out)


def report_blocks(res: PaperResult) -> dict[str, str]:
    """The tables of results.md by block name (:data:`REPORT_BLOCKS`), for the docs."""
    rows, ov = res.per_cycle, res.overall
    note = (f"Grids: {res.grids_note}; comfort constraints: {_comfort_text(res.comfort)}; Fig. 7 rule "
            f"`{(res.rule or {}).get('key', 'modes.flywheel_engage_min_j')}` = "
            f"{(res.rule or {}).get('table_j', 0.0) / 1000.0:g} kJ. Fuel: forward simulation, penalties excluded.")
    return {"paper-fuel": note + "\n\n" + _table_only(_fuel_lines(res)),
            "paper-per-cycle": _table_only(_per_cycle_lines(rows)),
            "paper-comfort": _table_only(_comfort_markdown(res, rows, ov)),
            "paper-figures": _table_only(_overall_lines(res, rows, ov)),
            "paper-objective": _table_only(_objective_markdown(rows)),
            "paper-no-theta": _table_only(_no_theta_markdown(rows)),
            "paper-saving-lost": _table_only(_saving_lost_markdown(rows, ov)),
            "paper-fig7": _table_only(_fig7_markdown(res, rows, ov)) or "(run without the Fig. 7 rule toggled)",
            "readme-paper": "\n".join(_readme_lines(res))}


def _readme_lines(res: PaperResult) -> list[str]:
    """README's "What you get": the NEDC figures of the table, the ranges of the no-theta
    cost and the paper run's wall time."""
    rows, ov = res.per_cycle, res.overall
    n = next((r for r in rows if r["cycle"] == "nedc"), None)
    L = ["| | |", "|---|---|"]
    if n:
        cc, cw = n["fuel_g[conventional-cold]"], n["fuel_g[conventional-warm]"]
        L.append(f"| conventional NEDC (engine driving) | {_fmt(cw, 1, ' g')} warm, {_fmt(cc, 1, ' g')} cold "
                 f"({_fmt(n['cold_increase_conventional_pct'], 1, ' %')} more), warm-up "
                 f"{_fmt(n['warmup_s[conventional-cold]'], 0, ' s')} |")
        L.append(f"| DP-optimal hybrid, NEDC ({res.grids_note}), default comfort constraints | "
                 f"{_pm(n['fuel_g[hybrid-warm]'], n.get('fuel_g[hybrid-warm]_err'))} g warm, "
                 f"{_pm(n['fuel_g[hybrid-cold]'], n.get('fuel_g[hybrid-cold]_err'))} g cold (fuel, penalties "
                 f"excluded): {_fmt(n['saving_warm_pct'], 1, ' %')} / {_fmt(n['saving_cold_pct'], 1, ' %')} saving; "
                 f"{_fmt(n.get('engine_starts[hybrid-cold]'), 0)} engine starts ({_fmt(n.get('n_stops'), 0)} stops); "
                 f"objective {_fmt(n.get('objective_g[hybrid-cold]'), 1, ' g')} (J_0 "
                 f"{_fmt(n.get('dp_objective_g[hybrid-cold]'), 1, ' g')}) |")
        if res.free_runs:
            L.append(f"| the same without comfort constraints | {_fmt(n.get('fuel_g[hybrid-warm, free]'), 1, ' g')} warm, "
                     f"{_fmt(n.get('fuel_g[hybrid-cold, free]'), 1, ' g')} cold: "
                     f"{_fmt(n.get('saving_warm_pct_free'), 1, ' %')} / {_fmt(n.get('saving_cold_pct_free'), 1, ' %')}; "
                     f"{_fmt(n.get('engine_starts[hybrid-cold, free]'), 0)} engine starts |")
        L.append(f"| saving lost by the cold start, NEDC | {_fmt(n['saving_lost_points'], 1, ' points')}: rotor "
                 f"{_fmt(n['saving_lost_rotor_points'], 1)} + temperature {_fmt(n['saving_lost_temperature_points'], 1)} |")
        L.append(f"| cold NEDC start: engine driving (mode 3) until / first flywheel traction | "
                 f"{_fmt(n.get('engine_driving_until_s'), 0, ' s')} / {_fmt(n.get('engine_only_s'), 0, ' s')} "
                 f"(paper: about {PAPER_ENGINE_ONLY_S:.0f} s; Fig. 7 rule "
                 f"{(res.rule or {}).get('table_j', 0.0) / 1000.0:g} kJ) |")
    L.append(f"| EMS without the temperature state, on the cold plant (five cycles) | "
             f"{_fmt_rng(ov.get('no_theta_extra_pct'), 2)} fuel, {_fmt_rng(ov.get('no_theta_extra_objective_pct'), 2)} "
             f"objective (fuel + penalties) |")
    L.append(f"| `mhems paper`: {len(res.runs) + len(res.free_runs) + len(res.rule_runs) + len(res.error_runs)} runs "
             f"| {res.wall_s:.0f} s of solves on this machine |")
    return L


def _comfort_text(c: dict[str, Any]) -> str:
    """The comfort constraints of ``comfort_dict`` in words."""
    if not c:
        return "none"
    pen = c["switch_penalty_g"]
    start = {pen[0][1], pen[0][2]}
    others = [(i, j, pen[i][j]) for i in range(3) for j in range(3) if i != j and not (i == 0 and j > 0)
              and pen[i][j] not in (0.0, None)]
    parts = []
    if start != {0.0}:
        parts.append("engine start (phi_pre 1 -> 2, 3) " + " / ".join(f"{x:g}" if x != "inf" else "forbidden"
                                                                      for x in sorted(start, key=str)) + " g")
    parts += [f"switch {i + 1} -> {j + 1} {x if x == 'inf' else f'{x:g} g'}" for i, j, x in others]
    if c["engine_on_min_s"]:
        parts.append(f"engine on >= {c['engine_on_min_s']:g} s")
    if c["engine_off_min_s"]:
        parts.append(f"engine off >= {c['engine_off_min_s']:g} s")
    if c["mode1_speed_max_kmh"] is not None:
        parts.append(f"no mode 1 above {c['mode1_speed_max_kmh']:g} km/h")
    if c["switch_accel_max_m_s2"] is not None:
        parts.append(f"no switch above {c['switch_accel_max_m_s2']:g} m/s2")
    return "; ".join(parts) or "none"


def _comfort_markdown(res: "PaperResult", rows: list[dict], ov: dict) -> list[str]:
    """The drivability table and the savings with and without the comfort constraints."""
    L = ["", "## Comfort constraints and drivability", "",
         f"Comfort constraints of the runs above (params/plant.yaml `modes`, assumed; docs/DP.md sec. 7): "
         f"**{_comfort_text(res.comfort)}**. \"free\": the same hybrid runs without any comfort constraint. "
         f"Engine start = a step that leaves mode 1; on / off = the shortest complete engine-on / engine-off "
         f"interval. Fuel cost = fuel with the constraints - fuel without (forward simulations).", "",
         "| cycle | stops | engine starts, hybrid cold (free) | per km (free) | mode switches (free) "
         "| shortest on / off [s] (free) | fuel cost, hybrid cold | fuel cost, hybrid warm |",
         "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        k = "hybrid-cold"
        d = lambda key, nd=0: (f"{_fmt(r.get(f'{key}[{k}]'), nd)} ({_fmt(r.get(f'{key}[{k}, free]'), nd)})")  # noqa: E731
        onoff = (f"{_fmt(r.get(f'min_engine_on_s[{k}]'), 0)} / {_fmt(r.get(f'min_engine_off_s[{k}]'), 0)} "
                 f"({_fmt(r.get(f'min_engine_on_s[{k}, free]'), 0)} / {_fmt(r.get(f'min_engine_off_s[{k}, free]'), 0)})")
        cost = lambda s: (f"{_fmt(r.get(f'comfort_cost_g[{s}]'), 1)} g ({_fmt(r.get(f'comfort_cost_pct[{s}]'), 1, ' %')})")  # noqa: E731
        L.append(f"| {LABELS.get(r['cycle'], r['cycle'])} | {_fmt(r.get('n_stops'), 0)} | {d('engine_starts')} "
                 f"| {d('engine_starts_per_km', 2)} | {d('mode_switches')} | {onoff} | {cost('hybrid-cold')} "
                 f"| {cost('hybrid-warm')} |")
    L += ["", "| figure | ours, with the comfort constraints | ours, free (none) | paper |", "|---|---|---|---|",
          f"| fuel saving, warm start | {_fmt_rng(ov['saving_warm_pct'])} (JC08, CADC "
          f"{_fmt_rng(ov['saving_warm_pct_urban'])}; others {_fmt_rng(ov['saving_warm_pct_other'])}) "
          f"| {_fmt_rng(ov.get('saving_warm_pct_free'))} (JC08, CADC {_fmt_rng(ov.get('saving_warm_pct_free_urban'))}; "
          f"others {_fmt_rng(ov.get('saving_warm_pct_free_other'))}) | {PAPER['saving_warm_pct']} |",
          f"| fuel saving, cold start | {_fmt_rng(ov['saving_cold_pct'])} | {_fmt_rng(ov.get('saving_cold_pct_free'))} "
          f"| {PAPER['saving_cold_pct']} |",
          f"| fuel cost of the comfort constraints, hybrid cold / warm "
          f"| {_fmt_rng(ov.get('comfort_cost_pct[hybrid-cold]'))} / {_fmt_rng(ov.get('comfort_cost_pct[hybrid-warm]'))} "
          f"| - | - (the paper's DP has constraints of [24], unpublished) |",
          f"| engine starts per km, hybrid cold | {_fmt_rng(ov.get('engine_starts_per_km[hybrid-cold]'), 2, '')} "
          f"| {_fmt_rng(ov.get('engine_starts_per_km[hybrid-cold, free]'), 2, '')} | - |"]
    return L


def plot_fig6(path: Path, rows: list[dict]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [r["cycle"] for r in rows] + list(MISSING)
    x = np.arange(len(names))
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(9, 7), sharex=True)
    wd = 0.2
    for i, s in enumerate(SETTINGS):
        vals = [r[f"l_per_100km[{s}]"] or 0.0 for r in rows] + [0.0] * len(MISSING)
        ax1.bar(x + (i - 1.5) * wd, vals, wd, label=s)
    ax1.set_ylabel("fuel [l/100 km]")
    ax1.legend(fontsize=8, ncol=2)
    for i, key, lab in ((0, "saving_warm_pct", "warm start"), (1, "saving_cold_pct", "cold start")):
        vals = [r[key] or 0.0 for r in rows] + [0.0] * len(MISSING)
        ax2.bar(x + (i - 0.5) * 0.35, vals, 0.35, label=lab)
    ax2.set_ylabel("fuel saving of the hybrid [%]")
    ax2.legend(fontsize=8)
    for j, m in enumerate(MISSING):
        for ax in (ax1, ax2):
            ax.text(len(rows) + j, 0.5 * (ax.get_ylim()[1]), "not public", ha="center", rotation=90, fontsize=8)
    ax2.set_xticks(x, [LABELS.get(n, n) for n in names])
    fig.suptitle("Fig. 6: cold-start impact on fuel (top) and on the fuel saving potential (bottom)")
    fig.tight_layout()
    try:
        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=110, format="png")  # the temporary name does not end in .png
    finally:
        plt.close(fig)


def plot_fig7(path: Path, traces: dict[str, dict]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(5, 1, figsize=(10, 10), sharex=True)
    keys = (("v_kmh", "v [km/h]"), ("mode", "phi [-]"), ("sigma", "sigma [-]"), ("e_kj", "E_r [kJ]"),
            ("theta_c", "theta_p [C]"))
    styles = {"hybrid-cold": "-", "hybrid-warm": "--", "conventional-cold": ":"}
    for name, tr in traces.items():
        for ax, (k, lab) in zip(axes, keys):
            if k == "v_kmh" and name != next(iter(traces)):
                continue
            if k in ("e_kj", "sigma", "mode") and name.startswith("conventional") and k != "mode":
                continue
            y = np.asarray(tr[k], dtype=float)
            if k == "sigma":
                y = np.where(np.asarray(tr["mode"]) == 2, y, np.nan)
            ax.plot(tr["t"], y, styles.get(name, "-"), lw=1, label=name, drawstyle="steps-post" if k == "mode" else None)
            ax.set_ylabel(lab)
    axes[1].legend(fontsize=8, loc="upper right")
    axes[-1].set_xlabel("t [s]")
    fig.suptitle("Fig. 7: NEDC, DP-optimal EMS (sigma shown in mode 2 only)")
    fig.tight_layout()
    try:
        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=110, format="png")
    finally:
        plt.close(fig)
