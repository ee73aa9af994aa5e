"""PNG of a closed-loop run from the PlantState topic: speed v, mode phi, split sigma,
rotor energy E_r, powertrain temperature theta_p and cumulative fuel over sim time."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from mhems.atomic import atomic_path
from mhems.bag.errors import BagError
from mhems.bag.reader import iter_messages
from mhems.names import TOPIC_STATE

__all__ = ["STATE_TOPIC", "plot_run"]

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

    The x axis is the sim time ``time_s`` of each message.

    Raises
    ------
    BagError
        If the bag cannot be read (a corrupt chunk included), the topic is missing, empty
        or not a PlantState, or ``out`` cannot be written (an existing ``out`` is then left
        as it was).
    """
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
