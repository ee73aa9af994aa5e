"""What the causal strategies (``sdp``, ``ecms``) share: the engine-stop reserve and the fallback.

**The minimum engine-off time, causally.** Once the engine stops (mode 1 entered from mode 2
or 3), the dwell lock (``mhems.model.comfort``) keeps it off for ``engine_off_min_s``: the
rotor alone must carry the car meanwhile. The DP's lookahead follows the known cycle to
check that (``lookahead.off_lock_holds``); a causal strategy cannot. It stops the engine only
when

1. the lock holds on a *predicted* demand: the present step at its (v, a), then the steps
   of the lock at a constant acceleration a_x (v_j = max(v + a_x j dt, 0)), followed with the
   plant's own ``step_one`` in mode 1 (``stop_holds``: energy, CVT ratio and restart limits
   exactly as the plant will check them). a_x is the present acceleration, raised by the
   margin ``accel_margin_m_s2`` unless the car is braking (a below the cruise band,
   ``CRUISE_ACCEL_M_S2``): a driver on the accelerator may press harder within the lock; and
2. the rotor holds a reserve for the rest of the lock, on top of what it must keep (the
   restart energy, or, at speed, the energy below which its speed on the primary shaft is
   under ``ratio_min`` x the CVT output speed at the lock's last speed, so that it cannot
   drive the car at all: 12.5 kJ at 78 km/h): the larger of (a) the wheel power at the present speed with the present acceleration plus
   the margin, the power that holds the present speed plus the margin (a deceleration that
   ends: a stop while braking at 80 km/h, followed by cruising, ran the rotor dry on FTP-75)
   or ``reserve_power_w``, held for the rest of the lock at ``drive_efficiency`` from rotor
   to wheel (the rule of ``rule_based.py``) and (b) a table over the present (v, a) cell of
   a quantile of such energy the training cycles asked for in the steps after a step in that
   cell (``reserve_table``; the ECMS file carries it): a stop at constant speed is followed
   by an acceleration often enough that (1) alone, which sees a = 0, lets the rotor run dry
   (measured on NEDC: 45 infeasible steps without (b)).

The margin (default 0.1 m/s2, ``mhems_offline.causal``) is the smallest of 0.05, 0.1, 0.15,
0.2, 0.3 with which no fold's SDP has an infeasible step on its own training cycles
(docs/CAUSAL.md sec. 3); 0 is the guard of strategy files trained before it.

``mhems.strategies.stop_guard.StopGuard`` asks these rules for every file strategy, with the
margin raised by the driver's own recent variability, and, for the predictive EMS, the SDP's
chain too.

The SDP adds its own, statistical guard (its expected cost-to-go is +inf where a demand
the chain can reach from this bin makes the stop a dead end).

**Fallback.** When no control passes, the first feasible of: the previous mode (staying is
never a switch), engine driving, hybrid driving with sigma 0, flywheel driving; (3, 0.0)
flagged infeasible when none is.
"""

from __future__ import annotations

from mhems.model.comfort import decode, dwell_steps, mode_of, next_code
from mhems.model.jit import model_kernel, register_dependent
from mhems.model.layout import DT, FLY_GEAR_RATIO, IFD, JFLY, RESTART_MIN, RMIN, RW, packed
from mhems.model.plant import kernel_args, step_one
from mhems.model.vehicle import wheel_power_w

register_dependent(__file__)  # the kernel inlines the model: recompile it when the model changes

#: Half-width of the cruise band of the step acceleration [m/s2] (the cruise cell of the SDP's
#: chain, ``mhems_offline.sdp.ACCEL_EDGES_M_S2``): below -CRUISE_ACCEL_M_S2 the car is braking.
CRUISE_ACCEL_M_S2 = 0.08
#: Largest acceleration margin of the stop guard [m/s2] (exclusive): far above any driver's.
ACCEL_MARGIN_MAX_M_S2 = 10.0


def check_accel_margin(value) -> float:
    """The stop guard's acceleration margin as a float in [0, ACCEL_MARGIN_MAX_M_S2).

    Raises
    ------
    StrategyError
        For anything else (a bool, a string, NaN, a negative or too large value).
    """
    from mhems.errors import StrategyError

    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and 0.0 <= value < ACCEL_MARGIN_MAX_M_S2
    if not ok:
        raise StrategyError(f"accel_margin_m_s2 must be a number in [0, {ACCEL_MARGIN_MAX_M_S2:g}) m/s2, "
                            f"got {value!r}")
    return float(value)


@model_kernel
def stop_holds(e0, pre, theta0, v, a, a_x, P, tq_w, tq_t, map_w, map_t, map_f, pen, s):
    """True when mode 1 from the state is feasible now, at the present demand (v, a), and
    through its engine-off lock on the extrapolation of the present speed at the constant
    acceleration ``a_x``."""
    e, t, _g, bad = step_one(e0, pre, theta0, 1.0, 0.0, v, a, P, tq_w, tq_t, map_w, map_t, map_f, pen, s)
    if bad:
        return False
    c = next_code(pre, 1.0, P)
    j = 1
    while decode(int(c + 0.5))[1] > 0:
        vj = v + a_x * j * P[DT]
        aj = a_x
        if vj <= 0.0:
            vj = 0.0
            aj = 0.0
        e, t, _g, bad = step_one(e, c, t, 1.0, 0.0, vj, aj, P, tq_w, tq_t, map_w, map_t, map_f, pen, s)
        if bad:
            return False
        c = next_code(c, 1.0, P)
        j += 1
    return True


class StopReserve:
    """``allows_stop(e_r, v, a)``: whether the rotor may carry an engine stop (the reserve,
    rule 2 of the module); ``holds(state, v, a)``: both rules."""

    __slots__ = ("n_rest", "p_floor", "eta", "margin", "e_min", "dt", "P", "kargs", "s", "t_v", "t_a", "t_j",
                 "k_ratio")

    def __init__(self, params, reserve_power_w: float, drive_efficiency: float, reserve_table=None, *,
                 accel_margin_m_s2: float = 0.0, kargs=None, scratch=None):
        import numpy as np

        from mhems.model.layout import NSIG

        # the model's arguments and a scratch signal vector: the strategy's own, when it hands them
        self.kargs = kargs if kargs is not None else kernel_args(params)
        self.s = scratch if scratch is not None else np.empty(NSIG)
        md, dt = params.modes, params.simulation.time_step_s
        self.n_rest = dwell_steps(md.engine_off_min_s, dt) - 1
        self.p_floor = float(reserve_power_w)
        self.eta = float(drive_efficiency)
        self.margin = check_accel_margin(float(accel_margin_m_s2))
        self.P = packed(params).scalars
        self.e_min = float(self.P[RESTART_MIN])
        self.dt = float(self.P[DT])
        # E_r below which the rotor cannot drive the car at speed v: k_ratio v^2 (its speed on the
        # primary shaft below ratio_min x the CVT output speed, cvt.drive)
        P = self.P
        self.k_ratio = 0.5 * float(P[JFLY]) * (float(P[FLY_GEAR_RATIO]) * float(P[RMIN]) * float(P[IFD])
                                               / float(P[RW])) ** 2
        ve, ae, vals = reserve_table if reserve_table is not None else ((), (), ((0.0,),))
        self.t_v = [float(x) for x in ve]
        self.t_a = [float(x) for x in ae]
        self.t_j = [[float(x) for x in row] for row in vals]

    def reserve_j(self, v: float, a: float, extra_m_s2: float = 0.0) -> float:
        """Rule 2's reserve [J]; ``extra_m_s2``: a margin on top of the file's (the driver's
        own variability, ``stop_guard.StopGuard``)."""
        if self.n_rest <= 0:
            return self.e_min
        import bisect

        # the present demand, or holding the present speed (a deceleration that ends), each
        # with the acceleration raised by the margin
        m = self.margin + extra_m_s2
        p_w = max(float(wheel_power_w(v, a + m, self.P)), float(wheel_power_w(v, m, self.P)), self.p_floor, 0.0)
        table = self.t_j[bisect.bisect_right(self.t_v, v)][bisect.bisect_right(self.t_a, a)]
        # what the rotor must keep: the restart energy, or, at speed, the energy below which it
        # cannot drive the car at the lock's last speed (HWFET: a stop at 77 km/h on 31 kJ left
        # 11 kJ, below the 12.5 kJ of 78 km/h, and the plant started the engine by the starter)
        v_end = v + max(self.lock_accel(a, extra_m_s2), 0.0) * self.n_rest * self.dt
        keep = max(self.e_min, self.k_ratio * v_end * v_end)
        return keep + max(self.n_rest * p_w * self.dt / self.eta, table)

    def allows_stop(self, e_r: float, v: float, a: float, extra_m_s2: float = 0.0) -> bool:
        return e_r >= self.reserve_j(v, a, extra_m_s2)

    def holds(self, state, v: float, a: float, extra_m_s2: float = 0.0) -> bool:
        """Both rules of the module for an engine stop at ``state`` with the demand (v, a)
        (``extra_m_s2``: as ``reserve_j``)."""
        e = float(state[0])
        return self.allows_stop(e, v, a, extra_m_s2) and bool(stop_holds(
            e, float(state[1]), float(state[2]), v, a, self.lock_accel(a, extra_m_s2), *self.kargs, self.s))

    def lock_accel(self, a: float, extra_m_s2: float = 0.0) -> float:
        """The acceleration the lock's later steps are followed at (rule 1): the present one,
        plus the margin unless the car is braking; plus ``extra_m_s2`` always (a driver whose
        acceleration jumps may let go of the brake and press the accelerator within the lock)."""
        return (a if a < -CRUISE_ACCEL_M_S2 else a + self.margin) + extra_m_s2


def reserve_table(cycles, params, speed_edges_m_s, accel_edges_m_s2, drive_efficiency: float,
                  quantile: float = 1.0):
    """(speed edges, acceleration edges, reserve [J] per (v, a) cell): per cell of the step's
    demand, the ``quantile`` over the training steps of the rotor energy the next steps of
    an engine-off lock would need (positive wheel power over the rest of the lock at
    ``drive_efficiency``); an empty cell takes the largest value of its speed row, an empty
    row the largest of the table (a demand the training never met)."""
    import numpy as np

    md, dt = params.modes, params.simulation.time_step_s
    n_rest = dwell_steps(md.engine_off_min_s, dt) - 1
    P = packed(params).scalars
    ve = np.asarray(speed_edges_m_s, dtype=np.float64)
    ae = np.asarray(accel_edges_m_s2, dtype=np.float64)
    per = [[[] for _ in range(ae.size + 1)] for _ in range(ve.size + 1)]
    for c in cycles:
        v, a = c.step_speed_m_s, c.step_accel_m_s2
        pw = np.array([max(float(wheel_power_w(float(x), float(y), P)), 0.0) for x, y in zip(v, a)])
        iv = np.searchsorted(ve, v, "right")
        ia = np.searchsorted(ae, a, "right")
        for k in range(v.size):
            per[iv[k]][ia[k]].append(float(pw[k + 1:k + 1 + n_rest].sum()) * dt / drive_efficiency)
    vals = np.array([[float(np.quantile(x, quantile)) if x else np.nan for x in row] for row in per])
    top = float(np.nanmax(vals)) if np.any(np.isfinite(vals)) else 0.0
    for row in vals:
        row[~np.isfinite(row)] = np.nanmax(row) if np.any(np.isfinite(row)) else top
    return ve, ae, vals


def fallback(state, v: float, a: float, params, kargs=None, scratch=None) -> tuple[int, float, bool]:
    """The first feasible of (previous mode, 3, (2, 0.0), 1), else (3, 0.0, False)."""
    import numpy as np

    from mhems.model.layout import NSIG

    kargs = kargs if kargs is not None else kernel_args(params)
    s = scratch if scratch is not None else np.empty(NSIG)
    e, pre, th = float(state[0]), int(state[1]), float(state[2])
    m_pre = mode_of(pre)
    for m, sg in ((m_pre, 0.0), (3, 0.0), (2, 0.0), (1, 0.0)):
        _e1, _t1, _g, bad = step_one(e, float(pre), th, float(m), sg, v, a, *kargs, s)
        if not bad:
            return m, sg, True
    return 3, 0.0, False


class FileStrategy:
    """What the causal strategies of a strategy file share: causal (the state and this step's
    demand), any cycle, bound to the file (``name`` is its kind) and to the plant."""

    name = ""
    needs_demand = True
    cycle_sha256 = None
    needs_preview = False

    def _bind(self, sf, params, reserve_power_w=None, drive_efficiency=None, reserve_table=None,
              accel_margin_m_s2=None) -> None:
        """Check the file against the plant; the model's arguments (``_kargs``, scratch ``_s``)
        and the stop guard (``reserve``: its options from the file unless given), once."""
        import numpy as np

        from mhems.model.layout import NSIG

        sf.check(kind=getattr(self, "file_kind", self.name), powertrain=params.powertrain,
                 params_sha256=params.sha256)
        self.file = sf
        self.source = sf.where
        self.sha256 = sf.sha256 or ""
        self.params = params
        self.hybrid = params.powertrain == "hybrid"
        self._kargs = kernel_args(params)
        self._s = np.empty(NSIG)
        opts = sf.metadata.get("options", {})

        def option(key: str, default: float, given) -> float:
            if given is not None:
                return float(given)
            value = opts.get(key, default) if isinstance(opts, dict) else default
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                from mhems.errors import StrategyFileError

                raise StrategyFileError(f"{sf.where}: option {key!r} is {value!r}, not a number")
            return float(value)

        # a file trained before the margin existed keeps the guard it was trained and measured with (0)
        self.reserve = StopReserve(params, option("reserve_power_w", 0.0, reserve_power_w),
                                   option("drive_efficiency", 0.8, drive_efficiency), reserve_table,
                                   accel_margin_m_s2=option("accel_margin_m_s2", 0.0, accel_margin_m_s2),
                                   kargs=self._kargs, scratch=self._s)

    def controller(self):
        from mhems.strategies import ControllerAdapter

        return ControllerAdapter(self.command)


def make_causal(cls, kind: str, params, policy, options: dict, known: tuple[str, ...]):
    """The factory of a causal strategy: ``cls(file, params, **options)`` for the strategy
    file ``policy`` (a ``StrategyFile`` or a path, checked for ``kind``, the powertrain and
    the parameter hash), its compiled model loaded (``warm_up``).

    Raises
    ------
    StrategyError
        For an option not in ``known`` or no file.
    StrategyFileError
        For a file that does not fit.
    """
    from mhems.errors import StrategyError
    from mhems.strategy_file import StrategyFile, load_strategy_file

    bad = sorted(set(options) - set(known))
    if bad:
        raise StrategyError(f"{kind}: unknown option {bad[0]!r} (known: policy, {', '.join(known)})")
    if policy is None:
        raise StrategyError(f"{kind} needs a strategy file (mhems train --strategy {kind} --out FILE)")
    sf = policy if isinstance(policy, StrategyFile) else load_strategy_file(
        policy, kind=kind, powertrain=params.powertrain, params_sha256=params.sha256)
    strategy = cls(sf, params, **options)
    warm_up(strategy.command, params)  # the compiled model loaded now, not in a real-time loop
    guard = getattr(strategy, "stop_guard", None)
    if guard is not None:
        guard.reset()  # the warm-up's demands are not the run's
    return strategy


def warm_up(command, params) -> None:
    """Call ``command`` over every previous-mode code and a few demands (standstill, braking,
    cruise, acceleration) so that each compiled function it may reach is loaded before a
    real-time loop needs it (the first engine stop of a run cost 9-10 ms, one deadline miss
    at rtf 100)."""
    from mhems.model.comfort import state_codes
    from mhems.model.layout import dwell_steps

    md, dt = params.modes, params.simulation.time_step_s
    codes = state_codes(dwell_steps(md.engine_on_min_s, dt), dwell_steps(md.engine_off_min_s, dt)) \
        if params.powertrain == "hybrid" else (3,)
    e_max = params.flywheel.energy_max_j if params.powertrain == "hybrid" else 0.0
    for code in codes:
        for e in (0.0, 0.5 * e_max, e_max):
            for v, a in ((0.0, 0.0), (10.0, -1.0), (10.0, 0.0), (20.0, 1.5)):
                command(0, (e, code, params.thermal.temp_ambient_c), v, a)


__all__ = ["ACCEL_MARGIN_MAX_M_S2", "CRUISE_ACCEL_M_S2", "FileStrategy", "check_accel_margin", "StopReserve", "fallback", "make_causal", "reserve_table", "stop_holds",
           "warm_up"]
