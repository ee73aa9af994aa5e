"""The paper's figures (Section VI) and ours from the runs of ``mhems paper``: the paper's
values, fuel and objective figures tagged with their basis (:func:`pct_above` refuses a fuel
against an objective), the per-cycle and overall figures (:func:`derive`) and the
discretisation error (:func:`add_errors`). No solve and no file here: the runs are
``mhems_offline.studies.paper``'s, the tables and plots ``mhems_offline.studies.paper_report``'s.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mhems.settings import Setting, get_setting

#: The paper's Section VI figures (DESIGN.md sec. 4), shown beside ours.
PAPER = {
    "cold_increase_conventional_pct": "5.0 - 12.0 %",
    "cold_increase_hybrid_pct": "8.9 - 29.4 %",
    "saving_warm_pct": "20.2 - 40.6 % (urban EHV, JC08, CADC 32.6 - 40.6 %; NEDC, FTP-75, WLTP 20.2 - 24.8 %)",
    "saving_cold_pct": "14.7 - 31.4 %",
    "saving_lost_points": "3.5 - 9.2 points",
    "warmup_hybrid_vs_conventional": "about 30 % longer (NEDC)",
    "engine_only_s": "about 160 s (NEDC, hybrid cold)",
    "no_theta_extra_pct": "negligible",
}
#: The paper's end of "engine driving only" on the cold NEDC [s] (Sec. VI-B, Fig. 7).
PAPER_ENGINE_ONLY_S = 160.0
#: The Fig. 7 rule's value for the "rule on" runs when params/plant.yaml has it off
#: (``modes.flywheel_engage_min_j`` = 0): assumed, to match the paper's Fig. 7 (docs/DP.md sec. 5).
FIG7_ENGAGE_MIN_J = 30000.0
#: A warm start with an empty, idling rotor (as sweeps/flywheel_capacity.yaml defines it):
#: against hybrid-warm it prices the 75 kJ Table II puts in the rotor, against hybrid-cold the
#: temperature alone.
WARM_EMPTY = Setting("hybrid-warm-empty", "hybrid", 3, 0.0, "operating")


def setting_of(name: str) -> Setting:
    """A Table II setting, or :data:`WARM_EMPTY` by its name."""
    return WARM_EMPTY if name == WARM_EMPTY.name else get_setting(name)


@dataclass(frozen=True)
class Figure:
    """A figure in grams with its basis: ``"fuel"`` (the forward run's fuel) or
    ``"objective"`` (fuel + comfort penalties, or the DP's J_0)."""

    value: float | None
    basis: str


def fuel(x: float | None) -> Figure:
    """``x`` [g] as a fuel figure."""
    return Figure(x, "fuel")


def objective(x: float | None) -> Figure:
    """``x`` [g] as an objective figure (fuel + penalties, or J_0)."""
    return Figure(x, "objective")


def _same_basis(a: Figure, b: Figure, what: str) -> None:
    if not (isinstance(a, Figure) and isinstance(b, Figure)):
        raise TypeError(f"{what}: takes two Figure values (fuel(x) or objective(x)), got "
                        f"{type(a).__name__} and {type(b).__name__}")
    if a.basis != b.basis:
        raise TypeError(f"{what}: a {a.basis} figure compared with a {b.basis} figure: compare like with like")


def pct_above(a: Figure, b: Figure) -> float | None:
    """100 (a - b) / b for two figures of the same basis (None if either is unknown).

    Raises
    ------
    TypeError
        If ``a`` and ``b`` are not both :class:`Figure` of one basis (a fuel against an
        objective is a bug in the caller, not bad input).
    """
    _same_basis(a, b, "pct_above")
    return pct_change(a.value, b.value)


def saving_pct(conv: Figure, hyb: Figure) -> float | None:
    """The hybrid's saving 100 (conventional - hybrid) / conventional, same basis (fuel).

    Raises
    ------
    TypeError
        As :func:`pct_above`.
    """
    _same_basis(conv, hyb, "saving_pct")
    return _saving(conv.value, hyb.value)
PAPER_URBAN = ("jc08", "cadc_urban")  # with the missing EHV: the paper's urban cycles
LABELS = {"nedc": "NEDC", "ftp75": "FTP-75", "jc08": "JC08", "wltc_class3b_lmh": "WLTP l+m+h",
          "cadc_urban": "CADC urban", "ehv": "EHV"}
SETTINGS = ("conventional-cold", "conventional-warm", "hybrid-cold", "hybrid-warm")


@dataclass
class PaperResult:
    runs: list[dict[str, Any]]
    per_cycle: list[dict[str, Any]]
    overall: dict[str, Any]
    wall_s: float
    files: dict[str, str] = field(default_factory=dict)
    error_runs: list[dict[str, Any]] = field(default_factory=list)  # the coarser grids' runs
    grids_note: str = ""
    free_runs: list[dict[str, Any]] = field(default_factory=list)  # hybrid runs without comfort constraints
    comfort: dict[str, Any] = field(default_factory=dict)  # the constraints of the table's runs
    rule_runs: list[dict[str, Any]] = field(default_factory=list)  # hybrid runs with the Fig. 7 rule toggled
    rule: dict[str, Any] = field(default_factory=dict)  # the Fig. 7 rule of the table's runs and of rule_runs
    rule_per_cycle: list[dict[str, Any]] = field(default_factory=list)  # per_cycle of the toggled runs
    rule_overall: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return {"runs": self.runs, "per_cycle": self.per_cycle, "overall": self.overall,
                "paper": PAPER, "wall_s": round(self.wall_s, 3), "files": self.files,
                "comfort": self.comfort, "free_runs": self.free_runs, "fig7_rule": self.rule,
                "rule_runs": self.rule_runs, "rule_per_cycle": self.rule_per_cycle,
                "rule_overall": self.rule_overall,
                "infeasible_runs": self.infeasible_runs(), "feasible": not self.infeasible_runs()}

    def infeasible_runs(self) -> list[str]:
        """The table's runs (and the free runs) with a step where no control was feasible
        ("cycle setting[, no theta][, no comfort constraints]")."""
        return [f"{r['cycle']} {r['setting']}{'' if r['with_theta'] else ', no theta'}"
                f"{'' if r.get('comfort', 'default') == 'default' else ', no comfort constraints'}"
                f"{'' if r.get('rule') in (None, 'default') else ', Fig. 7 rule toggled'}"
                for r in [*self.runs, *self.free_runs, *self.rule_runs] if r.get("infeasible_steps")]


def pct_change(a: float | None, b: float | None) -> float | None:
    """100 (a - b) / b."""
    if a is None or b is None or not b:
        return None
    return 100.0 * (a - b) / b


def _saving(conv: float | None, hyb: float | None) -> float | None:
    """100 (conventional - hybrid) / conventional."""
    if conv is None or hyb is None or not conv:
        return None
    return 100.0 * (conv - hyb) / conv


DRIVABILITY = ("engine_starts", "engine_starts_per_km", "mode_switches", "min_engine_on_s", "min_engine_off_s")


def cycle_stops(cycle) -> int:
    """Stops of a cycle: standstill periods entered from motion (the initial one not counted)."""
    v = np.asarray(cycle.speed_kmh) < 0.1
    return int(np.count_nonzero(v[1:] & ~v[:-1]))


def derive(runs: list[dict], cycles: tuple[str, ...], n_steps: dict[str, int],
            free_runs: list[dict] | None = None, n_stops: dict[str, int] | None = None) -> tuple[list[dict], dict]:
    """Per-cycle figures (``cycles``: the cycles' names, as in the runs) and their ranges;
    with ``free_runs`` (the hybrid runs without comfort constraints) also the constraints'
    fuel cost, the drivability with and without them, and the savings without them."""
    by = {(r["cycle"], r["setting"], r["with_theta"]): r for r in runs}
    free = {(r["cycle"], r["setting"]): r for r in (free_runs or [])}
    rows = []
    for c in cycles:
        f = {s: fuel(by.get((c, s, True), {}).get("fuel_g")) for s in (*SETTINGS, WARM_EMPTY.name)}
        nt = by.get((c, "hybrid-cold", False), {})
        hc = by.get((c, "hybrid-cold", True), {})
        w = {s: by.get((c, s, True), {}).get("warmup_s") for s in SETTINGS}
        row = {
            "cycle": c, **{f"fuel_g[{s}]": f[s].value for s in (*SETTINGS, WARM_EMPTY.name)},
            **{f"l_per_100km[{s}]": by.get((c, s, True), {}).get("fuel_l_per_100km") for s in SETTINGS},
            # the hybrid-cold run's objective beside its fuel: penalties and J_0 on their own keys
            **{f"{k}[hybrid-cold]": hc.get(k) for k in ("penalty_g", "objective_g", "dp_objective_g",
                                                         "interpolation_gap_g")},
            "cold_increase_conventional_pct": pct_above(f["conventional-cold"], f["conventional-warm"]),
            "cold_increase_hybrid_pct": pct_above(f["hybrid-cold"], f["hybrid-warm"]),
            # fuel saving of the hybrid = (conventional - hybrid) / conventional
            "saving_warm_pct": saving_pct(f["conventional-warm"], f["hybrid-warm"]),
            "saving_cold_pct": saving_pct(f["conventional-cold"], f["hybrid-cold"]),
            # the warm start with an empty rotor: the saving without Table II's E_max / 2
            "saving_warm_empty_pct": saving_pct(f["conventional-warm"], f[WARM_EMPTY.name]),
            **{f"warmup_s[{s}]": w[s] for s in ("conventional-cold", "hybrid-cold")},
            "warmup_hybrid_vs_conventional_pct": pct_change(w["hybrid-cold"], w["conventional-cold"]),
            "engine_only_s": by.get((c, "hybrid-cold", True), {}).get("engine_only_s"),
            "first_engine_off_s": by.get((c, "hybrid-cold", True), {}).get("first_engine_off_s"),
            "engine_driving_until_s": by.get((c, "hybrid-cold", True), {}).get("engine_driving_until_s"),
            "infeasible_steps": sum(int(r.get("infeasible_steps") or 0) for r in runs if r["cycle"] == c),
            "e_mean_abs_diff_vs_warm_kj": by.get((c, "hybrid-cold", True), {}).get("e_mean_abs_diff_vs_warm_kj"),
            "n_steps": n_steps[c], "n_stops": (n_stops or {}).get(c),
            "fuel_g[hybrid-cold, no theta]": nt.get("fuel_g"),
            "objective_g[hybrid-cold, no theta]": nt.get("objective_g"),
            "engine_starts[hybrid-cold, no theta]": nt.get("engine_starts"),
            # the no-theta EMS's cost, in fuel (its fuel against the 3-state run's fuel) and in the
            # DP's objective (fuel + penalties against fuel + penalties, and against J_0)
            "no_theta_extra_pct": pct_above(fuel(nt.get("fuel_g")), f["hybrid-cold"]),
            "no_theta_extra_objective_pct": pct_above(objective(nt.get("objective_g")),
                                                      objective(hc.get("objective_g"))),
            "no_theta_extra_vs_dp_pct": pct_above(objective(nt.get("objective_g")),
                                                  objective(hc.get("dp_objective_g"))),
        }
        if row["saving_warm_pct"] is not None and row["saving_cold_pct"] is not None:
            row["saving_lost_points"] = row["saving_warm_pct"] - row["saving_cold_pct"]
        else:
            row["saving_lost_points"] = None
        # the saving lost, split: the rotor's initial energy (warm - warm with an empty rotor)
        # plus the temperature (warm with an empty rotor - cold); the two add up to the whole
        we = row["saving_warm_empty_pct"]
        row["saving_lost_rotor_points"] = (None if we is None or row["saving_warm_pct"] is None
                                           else row["saving_warm_pct"] - we)
        row["saving_lost_temperature_points"] = (None if we is None or row["saving_cold_pct"] is None
                                                 else we - row["saving_cold_pct"])
        row["first_traction_s"] = row["engine_only_s"]
        for s in ("hybrid-cold", "hybrid-warm"):
            run = by.get((c, s, True), {})
            fr = free.get((c, s)) or run  # no free runs: the constraints are none, the runs are free
            for k in DRIVABILITY:
                row[f"{k}[{s}]"] = run.get(k)
                row[f"{k}[{s}, free]"] = fr.get(k)
            row[f"fuel_g[{s}, free]"] = fr.get("fuel_g")
            row[f"comfort_cost_g[{s}]"] = (None if run.get("fuel_g") is None or fr.get("fuel_g") is None
                                           else run["fuel_g"] - fr["fuel_g"])
            row[f"comfort_cost_pct[{s}]"] = pct_change(run.get("fuel_g"), fr.get("fuel_g"))
        row["saving_warm_pct_free"] = saving_pct(f["conventional-warm"], fuel(row["fuel_g[hybrid-warm, free]"]))
        row["saving_cold_pct_free"] = saving_pct(f["conventional-cold"], fuel(row["fuel_g[hybrid-cold, free]"]))
        rows.append(row)

    def rng(key: str, sub: tuple[str, ...] | None = None) -> list[float] | None:
        v = [r[key] for r in rows if r.get(key) is not None and (sub is None or r["cycle"] in sub)]
        return [min(v), max(v)] if v else None

    overall = {k: rng(k) for k in FIGURES}
    overall["saving_warm_pct_urban"] = rng("saving_warm_pct", PAPER_URBAN)
    overall["saving_warm_pct_other"] = rng("saving_warm_pct", tuple(c for c in cycles if c not in PAPER_URBAN))
    for k in ("saving_warm_pct_free", "saving_cold_pct_free", "comfort_cost_pct[hybrid-cold]",
              "comfort_cost_pct[hybrid-warm]", "engine_starts_per_km[hybrid-cold]",
              "engine_starts_per_km[hybrid-cold, free]"):
        overall[k] = rng(k)
    overall["saving_warm_pct_free_urban"] = rng("saving_warm_pct_free", PAPER_URBAN)
    overall["saving_warm_pct_free_other"] = rng("saving_warm_pct_free",
                                                tuple(c for c in cycles if c not in PAPER_URBAN))
    return rows, overall


#: Per-cycle figures of the table (the ranges of ``overall``), each with a discretisation error.
FIGURES = ("cold_increase_conventional_pct", "cold_increase_hybrid_pct", "saving_warm_pct", "saving_cold_pct",
           "saving_lost_points", "no_theta_extra_pct", "no_theta_extra_objective_pct", "no_theta_extra_vs_dp_pct",
           "warmup_hybrid_vs_conventional_pct", "saving_warm_empty_pct", "saving_lost_rotor_points",
           "saving_lost_temperature_points")
ERROR_KEYS = (tuple(f"fuel_g[{s}]" for s in (*SETTINGS, WARM_EMPTY.name))
              + ("fuel_g[hybrid-cold, no theta]", "objective_g[hybrid-cold, no theta]", "objective_g[hybrid-cold]")
              + FIGURES)


def add_errors(rows: list[dict], *coarse: list[dict]) -> None:
    """``<key>_err`` and ``<key>_err_basis``: the discretisation error of each figure at the
    table's grids, from the same figure on grids with E and theta steps 2x (and 4x, ...)
    coarser (``coarse``: their rows, finest first), by the rule of ``mhems converge``
    (:func:`mhems_offline.studies.converge.error_estimate`): with one coarser level first order is
    assumed (|f_h - f_2h|); with two, the observed order from f_h, f_2h, f_4h gives
    |f_h - f_2h| / (2^p - 1) when it lies in [0.5, 4], else the sequence is not in the
    asymptotic range and the ± is the finest difference |f_h - f_2h|."""
    from mhems_offline.studies.converge import error_estimate

    by = [{r["cycle"]: r for r in c} for c in coarse]
    for r in rows:
        for k in ERROR_KEYS:
            seq = [r.get(k)] + [(b.get(r["cycle"]) or {}).get(k) for b in by]
            r[f"{k}_err"], r[f"{k}_err_basis"] = error_estimate(seq)
