"""What a known horizon of the drive is worth: the predictive EMS (``mpc``) over a preview of
H seconds, beside the SDP it is closed by and the DP optimum.

A study of the predictive strategy of the registry (``mhems.strategies.mpc``: the DP over
the previewed window on the SDP's grids, closed by the SDP's stationary cost-to-go, applied
receding-horizon), run through ``causal.evaluate`` like any strategy:

* **horizons**: a perfect preview (the trace itself) of H = 0, 1, 3, ... s; H = 0 is the
  SDP itself, H = 1 decides as the SDP (the preview's one sample is the present demand's
  end), and as H grows the decision approaches the DP's on the SDP's grids: the curve of
  gap against H measures how much of the SDP's distance to the DP is the information it
  lacks (docs/CAUSAL.md sec. 8);
* **noise**: at one horizon, the ``noisy`` preview (the trace plus a seeded error whose
  standard deviation grows with the square root of the look-ahead, ``sigma`` at 15 s):
  the gap against the forecast's RMSE at 15 s (docs/PREDICTIVE.md), so the value of a
  route forecast can be read off its error.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

from mhems.errors import ParameterError
from mhems_offline.causal.train import evaluate
from mhems_offline.dp.problem import DPGrids

#: The look-ahead [s] whose forecast error the noise study reports against the gap.
NOISE_LOOKAHEAD_S = "15"


def _row(r: dict[str, Any]) -> dict[str, Any]:
    return {"fuel_g": r["fuel_g"], "gap_pct": r.get("gap_pct"), "infeasible_steps": r["infeasible_steps"],
            "overrides": r.get("overrides"), "fuel_valid": r.get("fuel_valid", True),
            "engine_starts": r.get("engine_starts"),
            "preview_fallbacks": r.get("preview_fallbacks"), "decision_us_median": r["decision_us_median"],
            "decision_us_p99": r["decision_us_p99"]}


def evaluate_preview(strategy_file, cycle_name: str, setting_name: str, params_path=None, *,
                     horizons_s: Sequence[float] = (0, 3, 5, 10, 20), noise_kmh: Sequence[float] = (),
                     noise_horizon_s: float = 15.0, seed: int = 1, grids: DPGrids | None = None) -> dict[str, Any]:
    """The mpc of ``strategy_file`` on a cycle with each perfect-preview horizon, and with a
    noisy preview of each ``noise_kmh`` (its error's standard deviation at 15 s ahead [km/h])
    at ``noise_horizon_s``, beside the DP optimum.

    Returns
    -------
    dict
        The run's identity, ``dp_fuel_g`` and ``rows``: per horizon ``horizon_s``, ``fuel_g``,
        ``gap_pct``, ``infeasible_steps`` (commanded controls the plant's guard overrode),
        ``overrides``, ``fuel_valid``, ``engine_starts``; ``noise_rows``: per noise level
        ``sigma_kmh_at_15s``, ``rmse_kmh_15s`` and the same figures; ``invalid_runs``.

    Raises
    ------
    ParameterError
        A horizon or noise level that is negative, not finite, or not a whole number of steps.
    """
    from mhems.errors import StrategyError

    kw = dict(strategy_file=strategy_file, grids=grids)
    base = evaluate("sdp", cycle_name, setting_name, params_path, **kw)
    rows = []
    for hs in horizons_s:
        try:
            h = float(hs)
        except (TypeError, ValueError):
            raise ParameterError(f"--horizons: {hs!r} is not a number of seconds") from None
        if h == 0.0:
            rows.append({"horizon_s": 0.0, **_row(base)})
            continue
        try:
            r = evaluate("mpc", cycle_name, setting_name, params_path, preview="perfect", horizon_s=h, **kw)
        except StrategyError as exc:
            raise ParameterError(f"--horizons: {exc}") from None
        rows.append({"horizon_s": h, **_row(r)})
    noise_rows = []
    for sig in noise_kmh:
        try:
            s = float(sig)
        except (TypeError, ValueError):
            s = float("nan")
        if not (s >= 0.0 and s < 100.0):
            raise ParameterError(f"--noise-kmh: {sig!r} must be a number of km/h in 0 .. 100")
        r = evaluate("mpc", cycle_name, setting_name, params_path, preview="noisy", horizon_s=noise_horizon_s,
                     preview_options={"sigma_kmh_at_15s": s, "seed": int(seed)}, **kw)
        noise_rows.append({"sigma_kmh_at_15s": s, "horizon_s": float(noise_horizon_s),
                           "rmse_kmh_15s": r["preview_rmse_kmh"][NOISE_LOOKAHEAD_S], **_row(r)})
    every = rows + noise_rows
    return {"strategy_file": str(strategy_file), "cycle": base["cycle"], "cycle_sha256": base["cycle_sha256"],
            "setting": base["setting"], "training_cycles": base.get("training_cycles"),
            "with_theta": base.get("with_theta"), "dp_fuel_g": base.get("dp_fuel_g"), "rows": rows,
            "noise_rows": noise_rows, "noise_seed": int(seed) if noise_rows else None,
            "invalid_runs": sum(1 for r in every if not r["fuel_valid"])}


def plot_noise(path: str | Path, result: dict[str, Any]) -> Path:
    """The gap to the DP against the noisy preview's RMSE at 15 s (PNG), with the perfect
    preview of the same horizon and the SDP as reference lines."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from mhems.atomic import atomic_path

    nr = result["noise_rows"]
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    ax.plot([r["rmse_kmh_15s"] for r in nr], [r["gap_pct"] for r in nr], "o-", label="mpc, noisy preview")
    sdp = next((r for r in result["rows"] if r["horizon_s"] == 0.0), None)
    if sdp is not None:
        ax.axhline(sdp["gap_pct"], color="C3", ls="--", label="sdp (no preview)")
    ax.set_xlabel("forecast RMSE at 15 s ahead [km/h]")
    ax.set_ylabel("fuel above the DP optimum [%]")
    h = nr[0]["horizon_s"] if nr else 0
    ax.set_title(f"{result['cycle']} {result['setting']}: mpc over {h:g} s of preview")
    ax.grid(True, alpha=0.3)
    ax.legend()
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path


__all__ = ["evaluate_preview", "plot_noise"]
