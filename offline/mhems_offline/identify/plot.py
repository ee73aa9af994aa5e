"""Figures of the coefficient fits in the style of the paper's Figs. 2-4 (files only, Agg).

Each shows the measurement against the fitted model: mu_e over the oil temperature
(Fig. 2), mu_t over the oil temperature for each rig speed (Fig. 3), and the oil
temperature over time with the fitted warm-up (Fig. 4). Rows the fit dropped are drawn
grey. Files are written atomically (a temporary name in the same directory, then renamed).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from mhems.atomic import atomic_path
from mhems_offline.errors import IdentificationError
from mhems_offline.identify.fit import FitResult
from mhems_offline.identify.rig import SYMBOLS, UNITS

#: Most markers drawn per group; denser data is thinned for the figure (the fit uses all).
MAX_SHOWN = 600
_TITLES = {
    "engine": "Fig. 2: excess fuel consumption of the engine",
    "transmission": "Fig. 3: excess power dissipation of the transmission",
    "thermal": "Fig. 4: powertrain (oil) temperature over the cycle",
}


def _label(fit: FitResult) -> str:
    rows = []
    for k, v in fit.coefficients.items():
        lo, hi = fit.ci95[k]
        unit = "" if UNITS[k] == "-" else " /kK"
        rows.append(f"{SYMBOLS[k]} = {v:.4g}{unit}  (95 % CI {lo:.4g} .. {hi:.4g})")
    unit = "K" if fit.residual_unit == "K" else "relative"
    rows.append(f"rms residual {fit.rms_residual:.3g} ({unit}), {fit.points_used} points used, "
                f"{fit.points_dropped} dropped")
    return "\n".join(rows)


def plot_fit(path: str | os.PathLike, fit: FitResult) -> Path:
    """Draw ``fit`` (any of the three) into the PNG ``path``; returns the path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 4.8))
    data, used = fit.data, fit.used
    kw_drop = dict(s=8, color="0.7", marker="x", zorder=1)
    many = fit.points_used > MAX_SHOWN
    kw_pt = dict(s=6 if many else 18, alpha=0.5 if many else 0.9, zorder=2)
    if fit.fit == "thermal":
        t, temp = data.columns["time_s"], data.columns["temp_c"]
        ax.axhspan(float(np.min(fit.model_y)), fit.temp_operating_c, color="0.94", zorder=0,
                   label="relevant temperature range")
        i, lab = _shown(used)
        ax.scatter(t[i], temp[i], color="tab:blue", label=f"oil (experiment){lab}", **kw_pt)
        i, lab = _shown(~used & np.isfinite(t) & np.isfinite(temp))
        if i.size:
            ax.scatter(t[i], temp[i], label=f"dropped: {fit.points_dropped}{lab}", **kw_drop)
        ax.plot(fit.model_x, fit.model_y, color="tab:red", lw=1.6, label="oil (simulation, fitted c_h)", zorder=3)
        ax.axhline(fit.temp_operating_c, color="k", lw=0.8, ls="--")
        ax.text(fit.model_x[-1], fit.temp_operating_c + 1.0, f"theta_op {fit.temp_operating_c:g} C", fontsize=8,
                ha="right")
        top = max(fit.temp_operating_c + 8.0, float(np.nanmax(temp[np.isfinite(temp)])) + 2.0)
        ax.set_ylim(float(np.min(fit.model_y)) - 5.0, top)
        ax.set_xlabel("time [s]")
        ax.set_ylabel("theta_p [C]")
        ax.set_title(f"{_TITLES['thermal']} ({fit.extra['cycle']}, {fit.extra['powertrain']})", fontsize=10)
    else:
        col = "mu_e" if fit.fit == "engine" else "mu_t"
        temp, mu = data.columns["temp_c"], data.columns[col]
        groups = _groups(fit)
        markers = "osD^v<>p"
        for j, (label, sel) in enumerate(groups):
            i, lab = _shown(sel & used, max(50, MAX_SHOWN // len(groups)))
            ax.scatter(temp[i], mu[i], marker=markers[j % len(markers)], label=f"{label} (experiment){lab}", **kw_pt)
        i, lab = _shown(~used & np.isfinite(temp) & np.isfinite(mu))
        if i.size:
            ax.scatter(temp[i], mu[i], label=f"dropped: {fit.points_dropped}{lab}", **kw_drop)
        ax.plot(fit.model_x, fit.model_y, color="k", lw=1.6, label=f"{col} (eq. {3 if col == 'mu_e' else 4}, fitted)",
                zorder=3)
        ax.axvline(fit.temp_operating_c, color="k", lw=0.8, ls="--")
        ax.set_xlabel("theta_p [C]")
        ax.set_ylabel(f"{col} [-]")
        ax.set_title(_TITLES[fit.fit], fontsize=10)
    ax.text(0.98 if fit.fit != "thermal" else 0.98, 0.97 if fit.fit != "thermal" else 0.05, _label(fit),
            transform=ax.transAxes, ha="right", va="top" if fit.fit != "thermal" else "bottom", fontsize=8,
            bbox=dict(boxstyle="round", fc="white", ec="0.6", alpha=0.9))
    ax.grid(True, lw=0.3)
    ax.legend(fontsize=8, loc="center right" if fit.fit != "thermal" else "upper left", markerscale=2 if many else 1)
    fig.tight_layout()

    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(path, fsync=False) as tmp:  # an old plot survives a failed write
            fig.savefig(tmp, dpi=110, format="png")
    except OSError as exc:
        raise IdentificationError(f"{path}: cannot write: {exc}") from None
    finally:
        plt.close(fig)
    return path


def _shown(mask: np.ndarray, limit: int | None = None) -> tuple[np.ndarray, str]:
    """Rows of ``mask`` to draw (every k-th beyond ``limit``) and the legend note saying so."""
    idx = np.flatnonzero(mask)
    limit = limit or MAX_SHOWN
    if idx.size <= limit:
        return idx, ""
    k = -(-idx.size // limit)
    return idx[::k], f", 1 in {k} shown"


def _groups(fit: FitResult) -> list[tuple[str, np.ndarray]]:
    """Rows grouped for the markers: by rig speed (CVT) or operating point (engine)."""
    cols = fit.data.columns
    n = len(fit.data)
    if fit.fit == "transmission" and "speed_kmh" in cols:
        keys = [(v,) for v in cols["speed_kmh"]]
        fmt = lambda k: "speed unknown" if not np.isfinite(k[0]) else f"{k[0]:g} km/h"  # noqa: E731
    elif fit.fit == "engine" and ("speed_rpm" in cols or "torque_nm" in cols):
        s = cols.get("speed_rpm", np.full(n, np.nan))
        q = cols.get("torque_nm", np.full(n, np.nan))
        keys = list(zip(s, q))
        fmt = lambda k: ", ".join(x for x in (f"{k[0]:g} rpm" if np.isfinite(k[0]) else "",  # noqa: E731
                                              f"{k[1]:g} N m" if np.isfinite(k[1]) else "") if x) or "unknown"
    else:
        return [("measurement", np.ones(n, dtype=bool))]
    # NaN != NaN: group non-finite values under one key
    norm = [tuple("nan" if not np.isfinite(x) else float(x) for x in k) for k in keys]
    uniq = sorted(set(norm), key=lambda k: tuple(np.inf if x == "nan" else x for x in k))
    if len(uniq) > 8:  # too many for a legend: one group
        return [("measurement", np.ones(n, dtype=bool))]
    return [(fmt(tuple(np.nan if x == "nan" else x for x in u)), np.array([k == u for k in norm])) for u in uniq]
