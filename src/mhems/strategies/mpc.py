"""The predictive EMS (registry name ``mpc``): a receding-horizon DP over a route preview,
closed by the SDP's stationary cost-to-go.

It runs an sdp strategy file (``mhems train --strategy sdp``) and, per step k, a preview of
H samples (``mhems.preview``: the predicted speed at t_{k+1} .. t_{k+H}), handed to it by
``set_preview(k, speeds_m_s)`` before ``command(k, ...)``. With the present step's demand
(v_k, a_k) the preview fixes the demand of the window's steps k .. k+H-1; the strategy
solves the deterministic DP over that window on the SDP's grids, with the SDP's gamma * Jexp
of the bin the window ends in as the terminal value, and applies the first decision by the
SDP's one-step lookahead (``SdpStrategy.choose``) on the window's J_1:

    J_H = gamma Jexp_{b(k+H-1)},   J_i = gamma min_u [g(x, u, v_{k+i}, a_{k+i}) + J_{i+1}]  (i = H-1 .. 1).

The window is solved only over the states the actual state can reach
(``mhems.strategies.mpc_window``), which is what makes a decision real time.

A preview that is missing for step k, of the wrong length, or not finite, makes the
strategy decide as the SDP for that step; each such step is counted
(``preview_fallbacks``). It never waits.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from mhems.preview import MAX_HORIZON_STEPS, check_preview
from mhems.strategies import Command
from mhems.strategies.causal import make_causal
from mhems.strategies.sdp import SdpStrategy
from mhems.strategies.stop_guard import PreviewTrust
from mhems.errors import StrategyError
from mhems.strategy_file import StrategyFile

#: The mpc's engine-stop checks (``stop_guard`` option; see ``MpcStrategy``).
STOP_GUARDS = ("window", "present", "chain")


class MpcStrategy(SdpStrategy):
    """An sdp strategy file run as a receding-horizon controller over a preview."""

    name = "mpc"
    #: the kind of strategy file it runs
    file_kind = "sdp"
    needs_preview = True

    def __init__(self, sf: StrategyFile, params: Any, *, horizon_steps: int = 15, theta_band: int = 3,
                 trust: float = 1.0, window_kernel: str = "cached", stop_guard: str = "window",
                 **sdp_options: Any):
        if isinstance(horizon_steps, bool) or not isinstance(horizon_steps, (int, np.integer)) \
                or not 1 <= int(horizon_steps) <= MAX_HORIZON_STEPS:
            raise StrategyError(f"mpc: horizon must be 1 .. {MAX_HORIZON_STEPS} steps, got {horizon_steps!r}")
        super().__init__(sf, params, **sdp_options)
        self.horizon_steps = int(horizon_steps)
        #: grid temperatures the window's theta is kept to, from the one below the actual
        #: temperature (``mhems.strategies.mpc_window``); 0: the exact dependency cone
        if isinstance(theta_band, bool) or not isinstance(theta_band, (int, np.integer)) or theta_band < 0:
            raise StrategyError(f"mpc: theta_band must be a whole number >= 0, got {theta_band!r}")
        self.theta_band = int(theta_band)
        #: weight of the window's cost-to-go against the SDP's (1: the preview is trusted whole)
        if isinstance(trust, bool) or not isinstance(trust, (int, float)) or not 0.0 <= trust <= 1.0:
            raise StrategyError(f"mpc: trust must be a number in 0 .. 1, got {trust!r}")
        self.trust = float(trust)
        #: the window DP's kernel (``mhems.strategies.mpc_window.KERNELS``): "cached" (default) or
        #: "reference" (the kernel before the stage cache: the same decisions, slower)
        self.window_kernel = window_kernel
        #: how an engine stop is checked (``STOP_GUARDS``): "window" (default) the window's own
        #: check of the engine-off lock on the preview (plus the SDP's present-demand reserve
        #: when the window is shorter than the lock); "present" the SDP's present-demand
        #: reserve always; "chain" that and the SDP's own cost-to-go of the present bin, unless
        #: the preview has lately been right at the lock's length ahead (``PreviewTrust``)
        if stop_guard not in STOP_GUARDS:
            raise StrategyError(f"mpc: stop_guard must be one of {', '.join(STOP_GUARDS)}, got {stop_guard!r}")
        self.stop_guard_mode = stop_guard
        #: steps decided without a valid preview (as the SDP)
        self.preview_fallbacks = 0
        #: steps decided with the preview
        self.preview_steps = 0
        self._preview_k = -1
        self._preview: np.ndarray | None = None
        self._build_window()
        #: whether the preview has lately been right at the lock's length ahead (the stop guard's chain check)
        self.preview_trust = PreviewTrust(self.lock, self.horizon_steps, self.dt_s)

    def _build_window(self) -> None:
        """The window DP's layout from the file: its grids, controls and phi_pre classes, checked
        against the classes the plant gives those codes (``mhems.model.classes``)."""
        from mhems.errors import StrategyFileError
        from mhems.model.classes import class_tables
        from mhems.model.comfort import dwell_steps
        from mhems.model.plant import control_table
        from mhems.strategies.mpc_window import Window

        sf, p = self.file, self.params
        a = sf.arrays
        controls = [(int(m), float(x)) for m, x in zip(a["control_mode"], a["control_sigma"])]
        axis = [int(c) for c in a["mode_prev_axis"]]
        tables = class_tables(p, self.hybrid, axis, controls)
        got = [tables.class_of_code[c] for c in axis]
        if got != [int(c) for c in a["mode_prev_class"]]:
            raise StrategyFileError(f"{sf.where}: its phi_pre classes {list(a['mode_prev_class'])} are not those "
                                    f"the plant gives its codes {axis}: {got}")
        c_mode, c_sig, has_mode = control_table(controls, self.hybrid)
        self.gamma = float(sf.metadata["options"]["gamma"])
        self.dt_s = float(p.simulation.time_step_s)
        self.lock = dwell_steps(p.modes.engine_off_min_s, self.dt_s)
        self._window = Window(a["energy_axis_j"], a["temp_axis_c"], int(self._q.shape[2]), tables.kernel_arrays(),
                              c_mode, c_sig, has_mode, self._kargs, self.horizon_steps - 1, self.window_kernel)
        self._wv = np.zeros(self.horizon_steps)
        self._wa = np.zeros(self.horizon_steps)
        self._terminal: dict[int, np.ndarray] = {}

    def set_preview(self, k: int, speeds_m_s: Any) -> bool:
        """Hand the strategy the preview of step ``k`` (H speeds [m/s] at t_{k+1} .. t_{k+H}).
        Returns False (and keeps none) for a preview that is not one: the step is then
        decided as the SDP and counted."""
        arr = check_preview(speeds_m_s, self.horizon_steps)
        if arr is None:
            self._preview_k, self._preview = -1, None
            return False
        self._preview_k, self._preview = int(k), arr
        return True

    def command(self, k: int, state: Any, speed_m_s: float, accel_m_s2: float) -> Command:
        if self._preview is None or self._preview_k != k or not self.hybrid:
            self.preview_fallbacks += int(self.hybrid)
            return super().command(k, state, speed_m_s, accel_m_s2)
        self.preview_steps += 1
        self.stop_guard.observe(k, speed_m_s, accel_m_s2)  # as the SDP's command does
        self.preview_trust.record(k, self._preview, speed_m_s, accel_m_s2)
        return self.decide_window(state, float(speed_m_s), float(accel_m_s2), self._preview)

    def window_demand(self, speed_m_s: float, accel_m_s2: float, preview_m_s: np.ndarray):
        """(v, a) of the window's steps 0 .. H-1: the present step's demand, then the steps between
        the previewed samples (step-mean speed and acceleration, as ``Cycle`` computes them)."""
        v, a, p = self._wv, self._wa, preview_m_s
        v[0], a[0] = speed_m_s, accel_m_s2
        if p.shape[0] > 1:
            v[1:] = 0.5 * (p[:-1] + p[1:])
            a[1:] = (p[1:] - p[:-1]) / self.dt_s
        return v, a

    def terminal(self, b: int) -> np.ndarray:
        """J_{h+1}: the SDP's gamma * Jexp of bin ``b``, dequantised once per bin."""
        J = self._terminal.get(b)
        if J is None:
            J = self._terminal[b] = np.ascontiguousarray(self.cost_to_go(b))
        return J

    def decide_window(self, state: Any, speed_m_s: float, accel_m_s2: float, preview_m_s: np.ndarray) -> Command:
        """The receding-horizon decision at ``state`` for the present demand and a preview."""
        h = self.horizon_steps - 1
        v, a = self.window_demand(speed_m_s, accel_m_s2, preview_m_s)
        J_term = self.terminal(self.bin_of(float(v[h]), float(a[h])))
        sdp = self.terminal(self.bin_of(float(v[0]), float(a[0]))) if self.trust < 1.0 else None
        q, off, scale = self._window.cost_to_go_1(h, v, a, state, self.gamma, J_term, self.theta_band,
                                                  self.trust, sdp)
        if self.stop_guard_mode == "window":
            return self.choose(state, v, a, q, off, scale, h + 1 < self.lock)
        if self.stop_guard_mode == "present":
            return self.choose(state, v, a, q, off, scale, True)
        # "chain": unless the preview has lately been right at the lock's length ahead (then the
        # window's own check of the lock on it decides), an engine stop must pass the SDP's guard
        # too: the present demand held and the SDP's cost-to-go of the present bin. A wrong
        # forecast never makes a stop allowed that the causal SDP refuses; it costs fuel where
        # the forecast was right (docs/PREDICTIVE.md sec. 3)
        if self.preview_trust.trusted():
            return self.choose(state, v, a, q, off, scale, h + 1 < self.lock)
        return self.choose(state, v, a, q, off, scale, True, self.bin_of(float(v[0]), float(a[0])))


def make(params: Any, *, policy: StrategyFile | str | os.PathLike | None = None, **options: Any) -> MpcStrategy:
    """``policy``: an sdp strategy file (or its path, required). Options: ``horizon_steps``
    (default 15), ``theta_band`` (default 3), ``trust`` (default 1), ``window_kernel``
    ("cached", the default, or "reference": the same decisions, slower), ``stop_guard``
    (``STOP_GUARDS``, default "window") and the SDP's ``reserve_power_w``,
    ``drive_efficiency``, ``accel_margin_m_s2``."""
    strategy = make_causal(MpcStrategy, "sdp", params, policy, options,
                           ("horizon_steps", "theta_band", "trust", "window_kernel", "stop_guard",
                            "drive_efficiency", "reserve_power_w", "accel_margin_m_s2"))
    if strategy.hybrid:  # the window kernel loaded now (from numba's cache), not in a real-time loop
        x = (0.5 * params.flywheel.energy_max_j, 2, params.thermal.temp_ambient_c)
        for v in (0.0, 10.0):
            strategy.decide_window(x, v, 0.0, np.full(strategy.horizon_steps, v))
    strategy.preview_fallbacks = strategy.preview_steps = 0  # the warm-up's steps are not the run's
    return strategy
