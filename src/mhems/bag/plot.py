"""PNG of a closed-loop run from the PlantState topic: speed v, mode phi, split sigma,
rotor energy E_r, powertrain temperature theta_p and cumulative fuel over sim time; or, for
the route preview topic (``/mhems/preview``), the preview against the reference: the
prediction ``lookahead_s`` ahead beside the actual speed, and the whole preview of a few
steps (``plot_preview``)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from mhems.atomic import atomic_path
from mhems.bag.errors import BagError
from mhems.bag.reader import iter_messages
from mhems.names import TOPIC_PREVIEW, TOPIC_REFERENCE, TOPIC_STATE

__all__ = ["STATE_TOPIC", "plot_preview", "plot_run"]

STATE_TOPIC = TOPIC_STATE

_PANELS = (
    ("speed_m_s", "v [m/s]", 1.0),
    ("mode_applied", "phi [-]", 1.0),
    ("sigma_applied", "sigma [-]", 1.0),
    ("rotor_energy_j", "E_r [kJ]", 1e-3),
    ("temp_powertrain_c", "theta_p [degC]", 1.0),
    ("fuel_total_g", "fuel [g]", 1.0),
)


def plot_run(path: str | os.PathLike[str], out: str | os.PathLike[str], topic: str = STATE_TOPIC) -> int:
    """Plot the PlantState messages of a bag to ``out`` (PNG); returns the number plotted.

    The x axis is the sim time ``time_s`` of each message. The preview topic
    (``/mhems/preview``) is drawn by :func:`plot_preview` instead.

    Raises
    ------
    BagError
        If the bag cannot be read (a corrupt chunk included), the topic is missing, empty
        or not a PlantState, or ``out`` cannot be written (an existing ``out`` is then left
        as it was).
    """
    if topic == TOPIC_PREVIEW:
        return plot_preview(path, out)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = ["time_s"] + [p[0] for p in _PANELS]
    rows = []
    for m in iter_messages(path, [topic]):
        try:
            rows.append([float(getattr(m.msg, n)) for n in names])
        except (AttributeError, TypeError, ValueError) as exc:
            raise BagError(f"{path}: topic {topic} ({m.type_name or 'no schema'}) is not a PlantState: "
                           f"{type(exc).__name__}: {str(exc)[:120]}") from None
    if not rows:
        raise BagError(f"{path}: topic {topic} has no messages to plot")
    data = np.asarray(rows)
    t = data[:, 0]
    fig, axes = plt.subplots(len(_PANELS), 1, sharex=True, figsize=(9, 11), constrained_layout=True)
    for i, (ax, (_name, label, scale)) in enumerate(zip(axes, _PANELS, strict=True)):
        y = data[:, i + 1] * scale
        if _name in ("mode_applied", "sigma_applied") and len(t) > 1:
            # the first message is the initial state: no step has been applied yet
            tt, y = t[1:], y[1:]
        else:
            tt = t
        if _name == "mode_applied":
            ax.step(tt, y, where="pre", lw=1.0)
            ax.set_yticks([1, 2, 3])
        else:
            ax.plot(tt, y, lw=1.0)
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
    axes[-1].set_xlabel("sim time [s]")
    axes[0].set_title(f"{Path(path).name}: {topic} ({len(rows)} messages)")
    try:
        with atomic_path(out) as tmp:  # an existing PNG survives a failed write
            fig.savefig(tmp, dpi=110, format="png")  # the temporary name does not end in .png
    except OSError as exc:
        raise BagError(f"{out}: cannot write PNG: {exc.strerror or exc}") from None
    finally:
        plt.close(fig)
    return len(rows)


def _sample_speeds(path: str | os.PathLike[str]) -> tuple[np.ndarray, float]:
    """The trace's sample speeds v(t_0) .. v(t_n) [m/s] and dt [s] from the recorded reference
    (step-mean v_k = (v(k) + v(k+1)) / 2 and a_k = (v(k+1) - v(k)) / dt, so
    v(k+1) = v_k + a_k dt / 2 exactly)."""
    by_step: dict[int, tuple[float, float, float]] = {}
    for m in iter_messages(path, [TOPIC_REFERENCE]):
        r = m.msg
        by_step.setdefault(int(r.step), (float(r.time_s), float(r.speed_m_s), float(r.accel_m_s2)))
    if not by_step:
        raise BagError(f"{path}: {TOPIC_REFERENCE} has no messages: nothing to compare the preview with")
    n = max(by_step) + 1
    if len(by_step) != n:
        raise BagError(f"{path}: {TOPIC_REFERENCE} misses {n - len(by_step)} of {n} steps")
    ref = np.array([by_step[k] for k in range(n)])
    dt = float(ref[1, 0] - ref[0, 0]) if n > 1 else 1.0
    v = np.empty(n + 1)
    v[0] = ref[0, 1] - ref[0, 2] * dt / 2
    v[1:] = ref[:, 1] + ref[:, 2] * dt / 2
    return v, dt


def plot_preview(path: str | os.PathLike[str], out: str | os.PathLike[str], lookahead_s: float = 5.0,
                 fans: int = 8) -> int:
    """Plot the route previews of a bag against its reference to ``out`` (PNG); returns the
    number of previews.

    Top: the actual speed v(t) and the speed each step's preview predicted ``lookahead_s``
    ahead, drawn at the time it predicts (with the RMS error [km/h] in the legend). Bottom:
    the whole preview (t_{k+1} .. t_{k+H}) of ``fans`` steps spread over the run.

    Raises
    ------
    BagError
        If the bag cannot be read, has no previews or no complete reference, or ``out``
        cannot be written (an existing ``out`` is then left as it was).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    v, dt = _sample_speeds(path)
    previews: dict[int, np.ndarray] = {}
    provider = ""
    for m in iter_messages(path, [TOPIC_PREVIEW]):
        try:
            previews.setdefault(int(m.msg.step), np.asarray(m.msg.speed_m_s, dtype=float))
            provider = provider or str(m.msg.provider)
        except (AttributeError, TypeError, ValueError) as exc:
            raise BagError(f"{path}: topic {TOPIC_PREVIEW} ({m.type_name or 'no schema'}) is not a RoutePreview: "
                           f"{type(exc).__name__}: {str(exc)[:120]}") from None
    if not previews:
        raise BagError(f"{path}: topic {TOPIC_PREVIEW} has no messages to plot (a run without --preview)")
    n = v.shape[0] - 1
    horizon = min(p.shape[0] for p in previews.values())
    ahead = int(min(max(1, round(lookahead_s / dt)), max(horizon, 1)))
    steps = sorted(k for k, p in previews.items() if p.shape[0] >= ahead and k + ahead <= n)
    kmh = 3.6
    t_pred = np.array([(k + ahead) * dt for k in steps])
    pred = np.array([previews[k][ahead - 1] for k in steps])
    actual = np.array([v[k + ahead] for k in steps])
    rmse = float(np.sqrt(np.mean((pred - actual) ** 2)) * kmh) if steps else float("nan")
    t = np.arange(n + 1) * dt
    fig, axes = plt.subplots(2, 1, sharex=True, figsize=(10, 7), constrained_layout=True)
    ax = axes[0]
    ax.plot(t, v * kmh, lw=1.2, color="black", label="actual speed (reference)")
    ax.plot(t_pred, pred * kmh, lw=1.0, color="tab:red",
            label=f"predicted {ahead * dt:g} s ahead (RMSE {rmse:.2f} km/h)")
    ax.set_ylabel("v [km/h]")
    ax.legend(loc="upper right", fontsize=8)
    ax.grid(True, alpha=0.3)
    ax = axes[1]
    ax.plot(t, v * kmh, lw=1.2, color="black")
    keys = sorted(previews)
    for k in keys[::max(1, len(keys) // max(fans, 1))][:fans]:
        p = previews[k]
        ax.plot((k + 1 + np.arange(p.shape[0])) * dt, p * kmh, lw=1.0, marker=".", ms=3)
        ax.axvline(k * dt, color="grey", lw=0.5, alpha=0.5)
    ax.set_ylabel("v [km/h]")
    ax.set_xlabel("sim time [s]")
    ax.grid(True, alpha=0.3)
    axes[0].set_title(f"{Path(path).name}: {TOPIC_PREVIEW} ({len(previews)} previews, provider {provider or '?'}, "
                      f"H = {horizon} steps); below: the preview of {min(fans, len(keys))} steps")
    try:
        with atomic_path(out) as tmp:  # an existing PNG survives a failed write
            fig.savefig(tmp, dpi=110, format="png")
    except OSError as exc:
        raise BagError(f"{out}: cannot write PNG: {exc.strerror or exc}") from None
    finally:
        plt.close(fig)
    return len(previews)
