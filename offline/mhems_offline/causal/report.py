"""``mhems causal``: the leave-one-cycle-out table of the causal EMS.

For each cycle of the list: train on the others, evaluate on it, per setting, for SDP and
ECMS, with and without theta, beside the DP optimum of that cycle (deterministic, with
theta, the policy cache) and the rule-based baseline. Trainings are cached by content
(``causal.get_or_train``), the DP optima by the policy cache, so a rerun only simulates.

With ``unseen`` cycles, the strategies trained on ALL the cycles of the list are also
evaluated on each of them (cycles outside every training set: the test of a causal EMS on
a drive it has never seen), in a table of their own.

The SDP policy is stationary and does not depend on the setting (the initial state enters
only at run time): one SDP training per fold serves both settings (trained with the
setting ``hybrid-cold``, whose initial state is on its grid). The ECMS factor is read from
the DP of the setting it is evaluated in (the slopes of a cold and of a warm start differ).
"""

from __future__ import annotations

import csv
import io
import time
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from mhems import strict_json
from mhems.atomic import atomic_open, atomic_path
from mhems_offline.causal.train import evaluate, get_or_train

#: (label, kind, with_theta) of the strategies in the table's column order.
VARIANTS = (("sdp", "sdp", True), ("sdp-notheta", "sdp", False), ("ecms", "ecms", True),
            ("ecms-notheta", "ecms", False))
TRACE_CYCLE = "nedc"
#: (label, preview, horizon [s]) of the predictive EMS (``mpc`` on the fold's sdp file), in
#: the table's column order. The Markov forecast is worth only a few seconds (its error is
#: 5-8 km/h at 5 s, docs/PREDICTIVE.md): a longer window trusts it past that and loses.
MPC_VARIANTS = (("mpc-perfect", "perfect", 15.0), ("mpc-route", "route", 15.0), ("mpc-markov", "markov", 4.0))


def _write_text(path: Path, text: str) -> None:
    with atomic_open(path, "w") as f:  # an old report survives a failed run
        f.write(text)


def _f(x, n=2):
    return "-" if x is None else f"{x:.{n}f}"


def run_causal(out_dir: str, cycles: Sequence[str], settings: Sequence[str], params_path=None, *,
               sdp_options: dict[str, Any] | None = None, ecms_options: dict[str, Any] | None = None,
               unseen: Sequence[str] = (), plots: bool = True,
               progress: Callable[[int, int], None] | None = None) -> dict[str, Any]:
    """Run the table; write ``causal.md``, ``causal.csv``, ``causal.json`` and the PNGs in ``out_dir``.

    Rows of the leave-one-out folds have ``group`` "loo", those of the ``unseen`` cycles
    (strategies trained on all of ``cycles``) "unseen".
    """
    from mhems.cycles import load_cycle
    from mhems.errors import ParameterError

    t_wall = time.perf_counter()
    if len(cycles) < 2:
        raise ParameterError("--cycles: leave-one-out needs at least two cycles")
    names = {c: load_cycle(c).name for c in (*cycles, *unseen)}
    both = sorted({names[u] for u in unseen} & {names[c] for c in cycles})
    if both:
        raise ParameterError(f"--unseen: {', '.join(both)} is also a training cycle (--cycles)")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows: list[dict[str, Any]] = []
    trainings: list[dict[str, Any]] = []
    traces: dict[str, Any] = {}
    total = (len(cycles) + len(unseen)) * len(settings) * (len(VARIANTS) + len(MPC_VARIANTS) + 1)
    done = 0

    def trained(train: Sequence[str], held: str) -> dict[tuple[str, str], str]:
        files: dict[tuple[str, str], str] = {}
        for label, kind, theta in VARIANTS:
            for st in settings:
                tr_setting = "hybrid-cold" if kind == "sdp" else st
                key = (label, tr_setting)
                if key in files:
                    continue
                path, summ = get_or_train(kind, train, tr_setting, params_path, with_theta=theta,
                                          options=sdp_options if kind == "sdp" else ecms_options)
                files[key] = str(path)
                trainings.append({"held_out": held, "strategy": label, "setting": tr_setting,
                                  **{k: summ.get(k) for k in ("bins", "states", "iterations", "converged", "solve_s",
                                                              "train_s", "kp", "band_lambda_g_per_j", "cached")}})
        return files

    def evaluated(test: str, files: dict[tuple[str, str], str], group: str) -> None:
        nonlocal done
        for st in settings:
            keep = group == "loo" and names[test] == TRACE_CYCLE and st == "hybrid-cold"
            base = evaluate("rule-based", test, st, params_path, keep_trajectory=keep)
            dp = {"fuel_g": base["dp_fuel_g"], "warmup_s": base["dp_warmup_s"], "engine_starts": base["dp_engine_starts"]}
            rows.append({"cycle": names[test], "setting": st, "strategy": "dp", "fuel_g": dp["fuel_g"], "gap_pct": 0.0,
                         "warmup_s": dp["warmup_s"], "engine_starts": dp["engine_starts"], "infeasible_steps": 0,
                         "decision_us_median": None, "decision_us_p99": None, "final_rotor_energy_j": None,
                         "training_cycles": None, "group": group, **_DP_GUARD})
            if keep:
                traces["dp"] = _dp_trajectory(base["dp_policy_file"], test, st, params_path)
                traces["rule-based"] = base["trajectory"]
            rows.append(_row(base, "rule-based", group))
            done += 1
            if progress:
                progress(done, total)
            for label, kind, theta in VARIANTS:
                tr_setting = "hybrid-cold" if kind == "sdp" else st
                r = evaluate(kind, test, st, params_path, strategy_file=files[(label, tr_setting)], keep_trajectory=keep)
                if keep:
                    traces[label] = r["trajectory"]
                rows.append(_row(r, label, group))
                done += 1
                if progress:
                    progress(done, total)
            for label, preview, horizon_s in MPC_VARIANTS:
                r = evaluate("mpc", test, st, params_path, strategy_file=files[("sdp", "hybrid-cold")], preview=preview,
                             horizon_s=horizon_s)
                rows.append({**_row(r, label, group), "preview_rmse_kmh": r.get("preview_rmse_kmh"),
                             "preview_fallbacks": r.get("preview_fallbacks"), "horizon_s": horizon_s})
                done += 1
                if progress:
                    progress(done, total)

    for test in cycles:
        evaluated(test, trained([c for c in cycles if c != test], test), "loo")
    if unseen:
        files = trained(list(cycles), "none (all)")
        for test in unseen:
            evaluated(test, files, "unseen")
    # the table's keys are the cycles' names, as evaluate() reports them (a CSV path's is its stem)
    cycles, unseen = [names[c] for c in cycles], [names[u] for u in unseen]
    md = markdown(rows, cycles, settings, trainings, unseen)
    files_out = [str(out / "causal.md"), str(out / "causal.csv"), str(out / "causal.json")]
    _write_text(out / "causal.md", md)
    cols = ["group", "cycle", "setting", "strategy", "fuel_g", "gap_pct", "warmup_s", "engine_starts",
            "infeasible_steps", "decision_us_median", "decision_us_p99", "final_rotor_energy_j", "training_cycles",
            "overrides", "fuel_valid"]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols, extrasaction="ignore")
    w.writeheader()
    for r in rows:
        w.writerow({k: (";".join(r[k]) if isinstance(r.get(k), list) else r.get(k)) for k in cols})
    _write_text(out / "causal.csv", buf.getvalue())
    result = {"cycles": list(cycles), "unseen": list(unseen), "settings": list(settings), "rows": rows,
              "trainings": trainings, "infeasible_runs": sum(1 for r in rows if r["infeasible_steps"]),
              "override_runs": sum(1 for r in rows if r["overrides"]),
              "invalid_runs": sum(1 for r in rows if not r["fuel_valid"]),
              "wall_s": round(time.perf_counter() - t_wall, 1)}
    if plots:
        files_out.append(str(plot_gaps(out / "causal_gaps.png", rows, cycles, settings, unseen)))
        if traces:
            files_out.append(str(plot_traces(out / "causal_nedc_traces.png", traces)))
    result["files"] = files_out
    _write_text(out / "causal.json", strict_json.dumps(result, indent=2))
    result["markdown"] = md
    return result


#: The DP row's guard columns: the DP keeps its hard constraints (its forward simulation is
#: feasible or ``mhems solve`` fails), so nothing is overridden.
_DP_GUARD = {"overrides": 0, "overrides_by_kind": None, "trace_miss": None, "fuel_valid": True, "fuel_note": "valid"}


def _row(r: dict[str, Any], label: str, group: str) -> dict[str, Any]:
    """A table row from any strategy's ``evaluate`` result (``label``: its column)."""
    return {"group": group, "cycle": r["cycle"], "setting": r["setting"], "strategy": label, "fuel_g": r["fuel_g"],
            "gap_pct": r.get("gap_pct"), "warmup_s": r["warmup_s"], "engine_starts": r["engine_starts"],
            "infeasible_steps": r["infeasible_steps"], "decision_us_median": r["decision_us_median"],
            "decision_us_p99": r["decision_us_p99"], "final_rotor_energy_j": r["final_rotor_energy_j"],
            "training_cycles": r.get("training_cycles"),
            # the plant's guard (mhems.model.override): the total here, the kinds in the JSON
            "overrides": sum(r["overrides"].values()), "overrides_by_kind": r["overrides"],
            "trace_miss": r["trace_miss"], "fuel_valid": r["fuel_valid"], "fuel_note": r["fuel_note"]}


def _dp_trajectory(policy_file: str, cycle: str, setting_name: str, params_path):
    from mhems.cycles import load_cycle
    from mhems.params import load_plant_params
    from mhems.policy import load_policy
    from mhems.settings import get_setting
    from mhems.simulate import simulate
    from mhems.strategies import make_strategy

    st = get_setting(setting_name)
    plant = st.plant(load_plant_params(params_path))
    pol = load_policy(policy_file)
    return simulate(load_cycle(cycle), plant, st.initial_state(plant),
                    make_strategy("dp-policy", plant, policy=pol).controller())


def markdown(rows: list[dict[str, Any]], cycles: Sequence[str], settings: Sequence[str],
             trainings: list[dict[str, Any]], unseen: Sequence[str] = ()) -> str:
    """The tables of ``causal.md``."""
    by = {(r["cycle"], r["setting"], r["strategy"]): r for r in rows if r["group"] == "loo"}
    by_unseen = {(r["cycle"], r["setting"], r["strategy"]): r for r in rows if r["group"] == "unseen"}
    labels = ["dp", "rule-based"] + [v[0] for v in VARIANTS] + [v[0] for v in MPC_VARIANTS]
    lines = ["# Causal EMS: leave-one-cycle-out", "",
             "Each cycle is evaluated with strategies trained on the OTHER cycles of the list. Fuel [g], in "
             "brackets % above the DP optimum of that cycle (deterministic DP with theta, forward-simulated); "
             "`INVALID`: a trace miss beyond the tolerance of params/overrides.yaml (no valid figure). Overrides: "
             "the steps whose commanded control the plant's guard overrode (mhems.model.override), per strategy; "
             "their fuel is valid. Warm-up [s] of the powertrain (never: -).", ""]
    for st in settings:
        lines += [f"## {st}", "", "| cycle | " + " | ".join(labels) + " | overrides | warm-up DP / sdp / ecms [s] |",
                  "|---" * (len(labels) + 3) + "|"]
        lines += _fuel_rows(by, cycles, st, labels) + [""]
        lines += ["Without theta, extra fuel on this plant [% of the with-theta strategy's fuel]:", "",
                  "| cycle | sdp | ecms |", "|---|---|---|"]
        for c in cycles:
            ex = []
            for kind in ("sdp", "ecms"):
                a, b = by.get((c, st, kind)), by.get((c, st, f"{kind}-notheta"))
                ex.append(_f(100.0 * (b["fuel_g"] / a["fuel_g"] - 1.0), 2) if a and b else "-")
            lines.append(f"| {c} | {ex[0]} | {ex[1]} |")
        lines.append("")
    if unseen:
        lines += ["# Cycles outside every training set", "",
                  f"Strategies trained on all of: {', '.join(cycles)}; each cycle below is in none of their training "
                  "sets.", ""]
        for st in settings:
            lines += [f"## {st} (unseen cycles)", "",
                      "| cycle | " + " | ".join(labels) + " | overrides | warm-up DP / sdp / ecms [s] |",
                      "|---" * (len(labels) + 3) + "|"] + _fuel_rows(by_unseen, unseen, st, labels) + [""]
    dec = {}
    for r in rows:
        if r["decision_us_p99"] is not None:
            dec.setdefault(r["strategy"], []).append((r["decision_us_median"], r["decision_us_p99"]))
    lines += ["## Decision time per step of `command` [us] (median of the runs' medians / largest p99)", "",
              "| strategy | median | p99 |", "|---|---|---|"]
    for lb, v in dec.items():
        lines.append(f"| {lb} | {np.median([m for m, _ in v]):.1f} | {max(p for _, p in v):.1f} |")
    prev = [r for r in rows if r.get("preview_rmse_kmh")]
    if prev:
        lines += ["", "## The route previews of the mpc columns: forecast error [km/h] at 1 / 5 / 10 / 15 / 20 s "
                  "ahead (RMS over the cycle's steps), preview fallbacks", "",
                  "| cycle | setting | mpc | horizon [s] | 1 | 5 | 10 | 15 | 20 | fallbacks |",
                  "|---|---|---|---|---|---|---|---|---|---|"]
        for r in prev:
            e = r["preview_rmse_kmh"]
            lines.append(f"| {r['cycle']} | {r['setting']} | {r['strategy']} | {r['horizon_s']:g} | "
                         + " | ".join(_f(e.get(k), 1) for k in ("1", "5", "10", "15", "20"))
                         + f" | {r.get('preview_fallbacks')} |")
    lines += ["", "## Trainings", "", "| held out | strategy | setting | bins | states | iterations | seconds | cached |",
              "|---|---|---|---|---|---|---|---|"]
    for t in trainings:
        secs = t.get("solve_s") if t.get("solve_s") is not None else t.get("train_s")
        lines.append(f"| {t['held_out']} | {t['strategy']} | {t['setting']} | {t.get('bins') or '-'} | "
                     f"{t.get('states') or '-'} | {t.get('iterations') or '-'} | {_f(secs, 1)} | {t.get('cached')} |")
    return "\n".join(lines) + "\n"


def _fuel_rows(by: dict, cycles: Sequence[str], st: str, labels: Sequence[str]) -> list[str]:
    """One table row per cycle: fuel (% above the DP, INVALID for a trace miss beyond the
    tolerance) per strategy, the overrides (total, then per strategy), warm-ups."""
    lines = []
    for c in cycles:
        cells = []
        over = []
        for lb in labels:
            r = by.get((c, st, lb))
            if r is None:
                cells.append("-")
                continue
            bad = "" if r.get("fuel_valid", True) else " INVALID"
            cells.append(f"{_f(r['fuel_g'], 1)}" + ("" if lb == "dp" else f" ({_f(r['gap_pct'], 1)} %)") + bad)
            if r.get("overrides"):
                over.append(f"{lb} {r['overrides']}")
        n = sum(int((by.get((c, st, lb)) or {}).get("overrides") or 0) for lb in labels)
        ov = f"{n} ({', '.join(over)})" if over else "0"
        wu = " / ".join(_f((by.get((c, st, lb)) or {}).get("warmup_s"), 0) for lb in ("dp", "sdp", "ecms"))
        lines.append(f"| {c} | " + " | ".join(cells) + f" | {ov} | {wu} |")
    return lines


def plot_gaps(path: Path, rows, cycles, settings, unseen=()) -> Path:
    """Bars of the % above DP per cycle and strategy, one panel per setting; the unseen cycles
    (trained on all the others) right of a dashed line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = ["rule-based"] + [v[0] for v in VARIANTS]
    by = {(r["cycle"], r["setting"], r["strategy"]): r for r in rows}
    xs = [*cycles, *unseen]
    fig, axes = plt.subplots(len(settings), 1, figsize=(9 + 1.2 * len(unseen), 3.6 * len(settings)), squeeze=False)
    w = 0.8 / len(labels)
    for ax, st in zip(axes[:, 0], settings):
        for j, lb in enumerate(labels):
            ys = [(by.get((c, st, lb)) or {}).get("gap_pct") for c in xs]
            ax.bar(np.arange(len(xs)) + (j - (len(labels) - 1) / 2) * w,
                   [np.nan if y is None else y for y in ys], w, label=lb)
        ax.axhline(3.0, color="k", lw=0.8, ls="--")
        if unseen:
            ax.axvline(len(cycles) - 0.5, color="k", lw=0.8, ls=":")
        ax.set_xticks(np.arange(len(xs)), xs)
        ax.set_ylabel("fuel above DP [%]")
        ax.set_title(f"{st}: leave-one-cycle-out (trained on the other cycles)"
                     + ("; right of the dotted line: unseen cycles, trained on all" if unseen else ""))
        ax.grid(axis="y", alpha=0.3)
    axes[0, 0].legend(ncol=3, fontsize=8)
    return _save_png(fig, path)


def _save_png(fig: Any, path: Path) -> Path:
    """Write ``fig`` to ``path`` as PNG (atomically) and close it."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    try:
        with atomic_path(path, fsync=False) as tmp:  # the temporary name does not end in .png
            fig.savefig(tmp, dpi=110, format="png")
    finally:
        plt.close(fig)
    return path


def plot_traces(path: Path, traces: dict[str, Any]) -> Path:
    """E_r, theta_p and the mode over NEDC (hybrid-cold) for the DP and the causal strategies."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 1, figsize=(10, 8), sharex=True)
    for i, (lb, tr) in enumerate(traces.items()):
        t = tr.cycle.time_s
        lw = 1.6 if lb == "dp" else 0.9
        axes[0].plot(t, tr.rotor_energy_j / 1000.0, lw=lw, label=lb)
        axes[1].plot(t, tr.temp_powertrain_c, lw=lw, label=lb)
        axes[2].step(t[:-1], tr.mode + 0.08 * i, where="post", lw=0.8, label=lb)
    axes[0].set_ylabel("E_r [kJ]")
    axes[1].set_ylabel("theta_p [C]")
    axes[2].set_ylabel("mode (offset per strategy)")
    axes[2].set_xlabel("t [s]")
    axes[0].legend(ncol=3, fontsize=8)
    axes[0].set_title("NEDC hybrid-cold: DP optimum vs causal strategies trained without NEDC")
    for ax in axes:
        ax.grid(alpha=0.3)
    return _save_png(fig, path)
