"""Figures of a sweep from its table: a Markdown report and a PNG per swept parameter.

Both read only the consolidated rows (``DIR/results.parquet``), so a finished sweep's
report is refreshed without solving anything: ``mhems sweep SPEC --out DIR --report``
(every point is skipped) rewrites ``DIR/report.md``; ``--report-into docs/SWEEPS.md``
also replaces the block between ``<!-- sweep-report:<name>:begin -->`` and
``<!-- sweep-report:<name>:end -->`` in that file.

Definitions (the table's derived columns, ``mhems_offline.sweep.table``): saving =
(conventional - hybrid) / conventional for the same cycle and start; cold-start penalty =
cold - warm fuel of the same powertrain and values; share of the saving lost to the cold
start = (saving warm - saving cold) / saving warm.
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from mhems.atomic import atomic_path, atomic_write_bytes

LABELS = {"nedc": "NEDC", "ftp75": "FTP-75", "jc08": "JC08", "wltc_class3b_lmh": "WLTP l+m+h",
          "cadc_urban": "CADC urban"}


def _f(x: Any, nd: int = 1, unit: str = "") -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    return f"{x:.{nd}f}{unit}"


def param_header(key: str) -> str:
    """Column title of a swept key (energies in kJ)."""
    return f"{key} [kJ]" if key.endswith("_j") else key


def param_value(key: str, v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        return f"{v / 1000.0:g}" if key.endswith("_j") else f"{v:g}"
    return str(v)


def _num(v: Any) -> float | None:
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else None


def _combos(rows: list[dict], keys: list[str]) -> list[tuple]:
    """The swept-value combinations of the hybrid rows, in first-seen order."""
    out: list[tuple] = []
    for r in rows:
        if r.get("powertrain") == "hybrid":
            c = tuple(r.get(k) for k in keys)
            if c not in out:
                out.append(c)
    return out


def _index(rows: list[dict], keys: list[str]) -> dict[tuple, dict]:
    """(cycle, with_theta, setting, values...) -> row."""
    return {(r["cycle"], r["with_theta"], r["setting"], *(r.get(k) for k in keys)): r for r in rows}


def _settings(rows: list[dict], powertrain: str, cold: bool | None = None) -> list[str]:
    out: list[str] = []
    for r in rows:
        if r.get("powertrain") != powertrain or r.get("role") != "point":
            continue
        if (cold is None or (r["start"] == "cold") == cold) and r["setting"] not in out:
            out.append(r["setting"])
    return out


def _ok(r: dict | None) -> dict | None:
    return r if r is not None and r.get("success") else None


def _get(r: dict | None, k: str) -> Any:
    r = _ok(r)
    return None if r is None else r.get(k)


def _warmup(r: dict | None) -> str:
    w = _get(r, "warmup_s")
    return f"{w:.0f} s" if w is not None else ("not reached" if _ok(r) else "-")


def _cold_vs_warm(get: dict[str, dict | None], cold_h: list[str], warm_h: list[str], key: str, *,
                  warm_minus_cold: bool = False) -> Iterator[tuple[str, str, Any, Any]]:
    """``(cold, warm, difference, difference in % of the warm value)`` of ``key`` for every
    pair of a cold and a warm setting: cold - warm (the fuel penalty), or warm - cold with
    ``warm_minus_cold`` (the saving lost). None where a run is missing or failed, and the
    percentage None where the warm value is 0."""
    for c in cold_h:
        for w in warm_h:
            vc, vw = _get(get[c], key), _get(get[w], key)
            diff = None if vc is None or vw is None else (vw - vc if warm_minus_cold else vc - vw)
            yield c, w, diff, None if diff is None or not vw else 100.0 * diff / vw


def report_markdown(rows: list[dict[str, Any]], *, name: str, keys: list[str], source: str = "",
                    window_s: float = 300.0) -> str:
    """The sweep's report: per cycle, fuel and savings, then warm-up and buffer use, then trends.

    Parameters
    ----------
    rows
        The consolidated table (``sweep_table.read_rows(DIR/results.parquet)``).
    name
        The sweep's name (title and splice markers).
    keys
        The swept keys (table columns), in spec order.
    source
        Where the figures come from (shown under the title).
    window_s
        The window of the ``*_window`` figures [s].
    """
    L = [f"### Sweep `{name}`", ""]
    n_ok = sum(1 for r in rows if r.get("success"))
    L.append(f"{len(rows)} runs ({n_ok} successful){', ' + source if source else ''}. Fuel: forward simulation "
             f"of each DP policy on its plant. Saving: against the conventional car of the same cycle and start. "
             f"Cold-start penalty: cold minus warm start of the same car.")
    L.append("")
    failed = [r for r in rows if not r.get("success")]
    if failed:
        L += ["**Failed runs:** " + "; ".join(f"{r['cycle']} {r['setting']} (point {r['point']}): {r.get('error')}"
                                             for r in failed[:10]), ""]
    cold_h = _settings(rows, "hybrid", True)
    warm_h = _settings(rows, "hybrid", False)
    hyb = cold_h + warm_h
    idx = _index(rows, keys)
    combos = _combos(rows, keys)
    cycles = list(dict.fromkeys(r["cycle"] for r in rows))
    thetas = list(dict.fromkeys(r["with_theta"] for r in rows if r.get("powertrain") == "hybrid"))
    findings: list[str] = []
    for cyc in cycles:
        for wt in thetas:
            title = LABELS.get(cyc, cyc) + ("" if len(thetas) == 1 and wt else f", with_theta {wt}")
            base = {r["start"]: r for r in rows if r["cycle"] == cyc and r.get("powertrain") == "conventional"}
            conv_line = ", ".join(f"{s} {_f(_get(r, 'fuel_g'))} g (warm-up {_warmup(r)})"
                                  for s, r in sorted(base.items()))
            L += [f"#### {title}", ""]
            if conv_line:
                L += [f"Conventional car: {conv_line}.", ""]
            mine = [r for r in rows if r["cycle"] == cyc and r.get("success") and
                    (r.get("powertrain") != "hybrid" or r["with_theta"] == wt)]
            gaps = [r["forward_minus_dp_pct"] for r in mine if r.get("forward_minus_dp_pct") is not None]
            bad = [int(r.get("infeasible_steps") or 0) for r in mine]
            if mine:
                L += [f"Checks: forward simulation vs DP optimum {_f(min(gaps), 2) if gaps else '-'} .. "
                      f"{_f(max(gaps), 2) if gaps else '-'} %; infeasible forward steps {min(bad)} .. {max(bad)} per "
                      f"run ({sum(1 for b in bad if b)} of {len(bad)} runs have any; listed in results.csv).", ""]
            head = [param_header(k) for k in keys] + [f"{s} [g]" for s in hyb]
            head += [f"penalty {c} vs {w} [g / %]" for c in cold_h for w in warm_h]
            head += [f"saving {s} [%]" for s in hyb]
            head += [f"saving lost {c} vs {w} [pt / share %]" for c in cold_h for w in warm_h]
            L += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
            series: dict[str, list[tuple[Any, Any]]] = {}
            for combo in combos:
                get = {s: idx.get((cyc, wt, s, *combo)) for s in hyb}
                if not any(get.values()):
                    continue
                cells = [param_value(k, v) for k, v in zip(keys, combo)]
                cells += [_f(_get(get[s], "fuel_g")) for s in hyb]
                for c, w, pen, pct in _cold_vs_warm(get, cold_h, warm_h, "fuel_g"):
                    cells.append(f"{_f(pen)} / {_f(pct)}")
                    series.setdefault(f"cold-start penalty {c} vs {w}", []).append((combo, (pen, pct)))
                cells += [_f(_get(get[s], "saving_pct")) for s in hyb]
                for c, w, lost, share in _cold_vs_warm(get, cold_h, warm_h, "saving_pct", warm_minus_cold=True):
                    cells.append(f"{_f(lost)} / {_f(share, 0)}")
                    series.setdefault(f"share of the saving lost, {c} vs {w} [%]", []).append((combo, share))
                L.append("| " + " | ".join(cells) + " |")
            L.append("")
            head2 = [param_header(k) for k in keys]
            for c in cold_h:
                head2 += [f"{c}: warm-up to theta_op [s]", "to half-way [s]", "theta at the end [C]",
                          f"heat into the powertrain, first {window_s:g} s [kJ]",
                          f"mean E_r, first {window_s:g} s [kJ]", f"engine -> rotor, first {window_s:g} s [kJ]",
                          "mean E_r while cold [kJ]", "engine -> rotor while cold [kJ]",
                          "mean engine power while cold [kW]"]
            for w in warm_h:
                head2 += [f"{w}: mean E_r, first {window_s:g} s [kJ]", f"engine -> rotor, first {window_s:g} s [kJ]"]
            if cold_h or warm_h:
                L += ["| " + " | ".join(head2) + " |", "|" + "---|" * len(head2)]
                for combo in combos:
                    get = {s: idx.get((cyc, wt, s, *combo)) for s in hyb}
                    if not any(get.values()):
                        continue
                    cells = [param_value(k, v) for k, v in zip(keys, combo)]
                    for c in cold_h:
                        r = get[c]
                        w_s = _get(r, "warmup_s")
                        cells += [_f(w_s, 0) if w_s is not None else (f"not in {r.get('stages')} s" if _ok(r) else "-"),
                                  _f(_get(r, "half_warmup_s"), 0), _f(_get(r, "temp_end_c")),
                                  _f(_get(r, "heat_window_kj"), 0), _f(_get(r, "rotor_energy_mean_window_kj")),
                                  _f(_get(r, "engine_to_rotor_window_kj")), _f(_get(r, "rotor_energy_mean_cold_kj")),
                                  _f(_get(r, "engine_to_rotor_cold_kj"), 0),
                                  _f(_get(r, "engine_power_mean_cold_kw"), 2)]
                        series.setdefault(f"{c} warm-up to theta_op [s]", []).append((combo, w_s))
                        series.setdefault(f"{c} time to half-way [s]", []).append((combo, _get(r, "half_warmup_s")))
                        series.setdefault(f"{c} theta at the end [C]", []).append((combo, _get(r, "temp_end_c")))
                        series.setdefault(f"{c} heat, first {window_s:g} s [kJ]", []).append(
                            (combo, _get(r, "heat_window_kj")))
                        series.setdefault(f"{c} engine -> rotor, first {window_s:g} s [kJ]", []).append(
                            (combo, _get(r, "engine_to_rotor_window_kj")))
                    for w in warm_h:
                        r = get[w]
                        cells += [_f(_get(r, "rotor_energy_mean_window_kj")), _f(_get(r, "engine_to_rotor_window_kj"))]
                        series.setdefault(f"{w} engine -> rotor, first {window_s:g} s [kJ]", []).append(
                            (combo, _get(r, "engine_to_rotor_window_kj")))
                    L.append("| " + " | ".join(cells) + " |")
                L.append("")
            if len(keys) == 1 and combos:
                findings += _trends(title, keys[0], series)
    if findings:
        L += ["#### Trends (first -> last value of the swept parameter)", ""] + [f"* {s}" for s in findings] + [""]
    return "\n".join(L)


def _trends(title: str, key: str, series: dict[str, list[tuple[Any, Any]]]) -> list[str]:
    out = []
    for name, pts in series.items():
        pts = [(c[0], v) for c, v in pts if v is not None]
        if len(pts) < 2:
            continue
        (a, va), (b, vb) = pts[0], pts[-1]
        if isinstance(va, tuple):
            txt = f"{_f(va[0])} g ({_f(va[1])} %) -> {_f(vb[0])} g ({_f(vb[1])} %)"
        else:
            txt = f"{_f(va)} -> {_f(vb)}"
        out.append(f"{title}, {name}: {txt} ({param_header(key)} {param_value(key, a)} -> {param_value(key, b)})")
    return out


def write_report(out_dir: str | os.PathLike, rows: list[dict], **kw: Any) -> Path:
    """Write ``DIR/report.md`` (atomically); returns its path."""
    text = report_markdown(rows, **kw)
    return atomic_write_bytes(Path(out_dir) / "report.md", text.encode())


def splice_report(doc: str | os.PathLike, name: str, text: str) -> Path:
    """Replace the block between the sweep's markers in ``doc`` by ``text``.

    Raises
    ------
    SweepError
        If ``doc`` cannot be read or lacks the markers.
    """
    from mhems_offline.errors import SweepError

    p = Path(doc)
    begin, end = f"<!-- sweep-report:{name}:begin -->", f"<!-- sweep-report:{name}:end -->"
    try:
        src = p.read_text()
    except OSError as exc:
        raise SweepError(f"{p}: cannot read: {exc}") from exc
    pat = re.compile(re.escape(begin) + r".*?" + re.escape(end), re.S)
    if not pat.search(src):
        raise SweepError(f"{p}: no block {begin} ... {end} to replace")
    new = pat.sub(lambda m: f"{begin}\n{text.rstrip()}\n{end}", src, count=1)
    atomic_write_bytes(p, new.encode())
    return p


def plot_sweep(out_dir: str | os.PathLike, rows: list[dict[str, Any]], keys: list[str], *,
               mode: str = "product") -> list[Path]:
    """One PNG per swept parameter: fuel, saving, cold-start penalty and warm-up against its value.

    One line per cycle and setting (and per value of the other swept parameters in
    ``product`` mode), one colour per line in every panel; the cold-start penalty of a cold
    setting is drawn against each warm setting of its car. The conventional car, which the
    flywheel keys do not change, is a dotted horizontal line. Written atomically as
    ``DIR/sweep-<key>.png``.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = []
    ok = [r for r in rows if r.get("success")]
    nan = float("nan")
    for key in keys:
        others = [k for k in keys if k != key] if mode == "product" else []
        fig, axes = plt.subplots(2, 2, figsize=(12, 8.5), sharex=True)
        (ax_f, ax_s), (ax_p, ax_w) = axes
        lines: dict[tuple, list[dict]] = {}
        flat: dict[tuple, list[dict]] = {}
        for r in ok:
            tag = (r["cycle"], r["with_theta"], *(r.get(k) for k in others), r["setting"])
            (lines if r.get(key) is not None else flat).setdefault(tag, []).append(r)
        numeric = all(_num(r.get(key)) is not None for g in lines.values() for r in g)
        cats = list(dict.fromkeys(r.get(key) for g in lines.values() for r in g))

        def xv(v: Any) -> float:
            if numeric:
                return float(v) / 1000.0 if key.endswith("_j") else float(v)
            return float(cats.index(v))

        colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
        colour = {tag: colours[i % len(colours)] for i, tag in enumerate(lines)}

        def label(tag: tuple) -> str:
            cyc, wt, *ov, setting = tag
            return (f"{LABELS.get(cyc, cyc)} {setting}" + ("" if wt else " (no theta)")
                    + "".join(f", {k}={param_value(k, v)}" for k, v in zip(others, ov)))

        fuel_at: dict[tuple, dict[float, float]] = {}
        for tag, g in lines.items():
            g.sort(key=lambda r: xv(r[key]))
            x = [xv(r[key]) for r in g]
            cold = g[0]["start"] == "cold"
            kw = dict(color=colour[tag], ms=3, lw=1, label=label(tag))
            style = "-o" if cold else "--s"
            ax_f.plot(x, [r["fuel_g"] for r in g], style, **kw)
            fuel_at[tag] = {xv(r[key]): r["fuel_g"] for r in g}
            if g[0].get("powertrain") == "hybrid":
                ax_s.plot(x, [nan if r.get("saving_pct") is None else r["saving_pct"] for r in g], style, **kw)
            if cold:
                ax_w.plot(x, [nan if r.get("warmup_s") is None else r["warmup_s"] for r in g], "-o", **kw)
                ax_w.plot(x, [nan if r.get("half_warmup_s") is None else r["half_warmup_s"] for r in g], ":^",
                          color=colour[tag], ms=3, lw=1)
        for tag, g in lines.items():  # cold - warm, against each warm twin
            if g[0]["start"] != "cold":
                continue
            twins = [t for t, h in lines.items() if t[:-1] == tag[:-1] and h[0]["start"] == "warm"]
            for j, w in enumerate(twins):
                xs = sorted(set(fuel_at[tag]) & set(fuel_at[w]))
                ax_p.plot(xs, [100.0 * (fuel_at[tag][x] - fuel_at[w][x]) / fuel_at[w][x] for x in xs],
                          ("-o", "--s", "-.^", ":v")[j % 4], color=colour[tag], ms=3, lw=1,
                          label=f"{label(tag)} vs {w[-1]}")
        for tag, g in flat.items():  # runs the parameter does not apply to (the conventional car)
            r = g[0]
            lab = f"{LABELS.get(r['cycle'], r['cycle'])} {r['setting']}"
            marks = [(ax_f, r.get("fuel_g"))]
            if r["start"] == "cold":
                marks += [(ax_p, r.get("cold_penalty_pct")), (ax_w, r.get("warmup_s"))]
            for ax, y in marks:
                if y is None:
                    continue
                ax.axhline(y, ls=":", lw=1, color="grey")
                ax.annotate(lab, (0.99, y), xycoords=("axes fraction", "data"), fontsize=6.5, color="grey",
                            ha="right", va="bottom")
        ax_f.set_ylabel("fuel [g]")
        ax_s.set_ylabel("saving vs conventional, same start [%]")
        ax_p.set_ylabel("cold-start penalty: cold vs warm [%]")
        ax_w.set_ylabel("cold start: time to theta_op (o), half-way (^) [s]")
        for ax in (ax_p, ax_w):
            ax.set_xlabel(param_header(key))
            if not numeric:
                ax.set_xticks(range(len(cats)), [str(c) for c in cats])
        for ax in axes.flat:
            ax.grid(True, lw=0.3)
            if ax.get_legend_handles_labels()[0]:
                ax.legend(fontsize=6.5)
        fig.suptitle(f"sweep over {key} (dotted grey: conventional car, which it does not change)")
        fig.tight_layout()
        path = Path(out_dir) / f"sweep-{re.sub(r'[^A-Za-z0-9_.-]+', '_', key)}.png"
        try:
            with atomic_path(path, fsync=False) as tmp:  # the temporary name does not end in .png
                fig.savefig(tmp, dpi=110, format="png")
        finally:
            plt.close(fig)
        out.append(path)
    return out
