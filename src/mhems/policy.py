"""DP policy files: format, save / load / validate, and the per-step lookup.

A policy is the optimal-control map u*(k, E_r, phi_pre[, theta_p]) of one DP solve
(``mhems_offline``), stored as indices into a small control table. The EMS node calls
``Policy.lookup`` on every step, so a lookup is pure Python arithmetic on precomputed
constants: no file I/O, no numpy call, no allocation beyond the returned tuple.

File format (version 3; docs/DP.md)
-----------------------------------
A ZIP archive in numpy ``.npz`` layout (members ``<name>.npy``; readable with
``numpy.load(path, allow_pickle=False)``). The map and the small members are
LZMA-compressed, the map and the cost-to-go deflated (LZMA would take longer than the solve):

==================  ========  =============================================================
member              dtype     content
==================  ========  =============================================================
``metadata``        str (0-d) JSON object, keys below
``control_map``     uint8     (n_steps, n_E, n_class, n_theta) with theta, (n_steps, n_E,
                              n_class) without; index into the control table, 255 = no
                              feasible control
``control_mode``    uint8     (n_ctrl,) mode phi of each control (1, 2, 3)
``control_sigma``   float64   (n_ctrl,) power split sigma of each control
``energy_axis_j``   float64   (n_E,) rotor-energy grid [J], strictly increasing
``mode_prev_axis``  uint8     (n_pre,) the phi_pre codes that are states (the previous mode,
                              + 3 x a dwell lock: ``mhems.model.comfort``)
``mode_prev_class`` uint8     (n_pre,) the row of each code on the class axis of the map and
                              of the cost-to-go (codes with the same cost-to-go share a row)
``temp_axis_c``     float64   (n_theta,) temperature grid [degC] (without theta: [theta_op])
==================  ========  =============================================================

With the cost-to-go (every policy ``mhems solve`` writes; ``lookup`` = "lookahead"):

=======================  =======  ========================================================
``cost_to_go_delta``     uint16   (n_steps, n_E, n_class, n_theta): row k is J_{k+1}
                                  quantised (``q``), stored as differences along the E
                                  axis modulo 2^16 (smooth in E, so it deflates 3-4x; the
                                  classes stay interleaved, so deflate matches a locked
                                  class's row against its free class's, 62 bytes before:
                                  subtracting them first makes the file larger)
``cost_offset_g``        float64  (n_steps,) J = offset + scale * q [g]; q = 65535 is +inf
``cost_scale_g``         float64  (n_steps,) the quantisation step of each row [g]
``step_speed_m_s``       float64  (n_steps,) the cycle's step-mean speed the DP used
``step_accel_m_s2``      float64  (n_steps,) the cycle's step acceleration
=======================  =======  ========================================================

Metadata keys: ``format`` ("mhems-policy"), ``format_version`` (3), ``setting``,
``powertrain``, ``with_theta``, ``cycle``, ``cycle_sha256``, ``cycle_n_steps``,
``params_sha256``, ``params_source``, ``grids``, ``comfort`` (the constraints solved with;
the parameter hash covers them), ``lookup`` ("nearest"), ``solver``, ``solver_version``,
``created_utc``, ``dp_fuel_g`` and, when the solver ran its forward simulation, ``summary``
(its figures).

Version 3 (comfort constraints) replaced v2's ``cost_class_of_mode`` by ``mode_prev_class``
and put the map on the class axis; a file of another version is refused, naming both.

Decision rules
--------------
``lookahead`` (the default, ``Policy.decider``): at the actual state, the feasible control
of least stage cost + interpolated J_{k+1}, evaluated with the plant's own ``step_one``
(``mhems.model.lookahead``; an engine stop whose minimum engine-off time the rotor cannot
hold over the cycle's next steps counts as infeasible); when no control is feasible, engine
driving (3, 0.0) and the step is reported infeasible.

``nearest`` (``Policy.lookup``, for comparison): nearest grid point in E_r and in theta_p (a
state half-way between two points takes the upper one), phi_pre exact, states beyond a grid
clamped to its end. A stored 255 ("no feasible control at this grid point") returns engine
driving (3, 0.0). The map's control was feasible at the grid point, not necessarily at the
actual state.

A step outside 0..n_steps-1 or a phi_pre that is not on the map's axis raises ``PolicyError``.

Example
-------
>>> from mhems.policy import load_policy                     # doctest: +SKIP
>>> pol = load_policy("nedc-hybrid-cold.npz", expect_cycle_sha256=cycle.sha256)
>>> pol.lookup(0, 0.0, 3, 20.0)
(3, 0.0)
>>> decide = pol.decider(plant_params)                        # doctest: +SKIP
>>> decide(0, 0.0, 3, 20.0)                                   # (mode, sigma, feasible)
(3, 0.0, True)
"""

from __future__ import annotations

import bisect
import datetime as _dt
import hashlib
import io
import json
import os
import zipfile
from pathlib import Path
from typing import Any, Callable

import numpy as np

from mhems import strict_json
from mhems.errors import PolicyError, short_repr
from mhems.npz import MemberSpec, read_file_bounded, read_npz_arrays, read_npz_headers

FORMAT = "mhems-policy"
FORMAT_VERSION = 3
#: uint8 control index that marks "no feasible control" in the optimal-control map
NO_CONTROL = 255
LOOKUPS = ("lookahead", "nearest")
#: Control returned where the map holds NO_CONTROL: engine driving.
FALLBACK_CONTROL = (3, 0.0)
_MEMBERS = ("metadata", "control_map", "control_mode", "control_sigma", "energy_axis_j",
            "mode_prev_axis", "mode_prev_class", "temp_axis_c")
_COST_MEMBERS = ("cost_to_go_delta", "cost_offset_g", "cost_scale_g", "step_speed_m_s", "step_accel_m_s2")
_REQUIRED_META = ("format", "format_version", "setting", "powertrain", "with_theta", "cycle",
                  "cycle_sha256", "cycle_n_steps", "params_sha256", "grids", "solver_version",
                  "created_utc")


def _short(h: str | None) -> str:
    return (h or "?")[:12]


class _Axis:
    """Nearest-index lookup on one grid axis (arithmetic when uniform, else bisection)."""

    __slots__ = ("values", "lo", "step", "imax", "uniform", "mids")

    def __init__(self, values: np.ndarray):
        v = [float(x) for x in values]
        self.values = v
        self.lo = v[0]
        self.imax = len(v) - 1
        d = np.diff(values) if len(v) > 1 else np.array([1.0])
        self.uniform = bool(np.allclose(d, d[0], rtol=1e-12, atol=0.0))
        self.step = float(d[0])
        self.mids = [0.5 * (a + b) for a, b in zip(v, v[1:])]

    def nearest(self, x: float) -> int:
        if self.uniform:
            r = (x - self.lo) / self.step + 0.5
            if not r > 0.0:  # also NaN -> 0
                return 0
            i = int(r)
            return i if i < self.imax else self.imax
        return bisect.bisect_right(self.mids, x)


class CostToGo:
    """The quantised cost-to-go J_{k+1} of every step, for the one-step lookahead.

    Parameters
    ----------
    q : ndarray of uint16
        (n_steps, n_E, n_class, n_theta); row k holds J_{k+1}; 65535 is +inf. The class axis
        is the policy's (``Policy.mode_prev_class``).
    offset_g, scale_g : ndarray of float64
        (n_steps,): J = offset + scale * q [g].
    step_speed_m_s, step_accel_m_s2 : ndarray of float64
        (n_steps,): the cycle's exogenous inputs the DP solved with.
    """

    __slots__ = ("q", "offset_g", "scale_g", "step_speed_m_s", "step_accel_m_s2")

    def __init__(self, q, offset_g, scale_g, step_speed_m_s, step_accel_m_s2):
        self.q = np.ascontiguousarray(q)
        self.offset_g = np.ascontiguousarray(offset_g, dtype=np.float64)
        self.scale_g = np.ascontiguousarray(scale_g, dtype=np.float64)
        self.step_speed_m_s = np.ascontiguousarray(step_speed_m_s, dtype=np.float64)
        self.step_accel_m_s2 = np.ascontiguousarray(step_accel_m_s2, dtype=np.float64)
        for a in (self.q, self.offset_g, self.scale_g, self.step_speed_m_s, self.step_accel_m_s2):
            a.flags.writeable = False

    def arrays(self) -> dict[str, np.ndarray]:
        """The file members (``cost_to_go_delta`` not yet delta-coded: see ``_delta``)."""
        return {"cost_offset_g": self.offset_g, "cost_scale_g": self.scale_g,
                "step_speed_m_s": self.step_speed_m_s, "step_accel_m_s2": self.step_accel_m_s2}

    def validate(self, where: str, n_steps: int, n_e: int, n_class: int, n_theta: int) -> None:
        q = self.q
        want = (n_steps, n_e, n_class, n_theta)
        if q.dtype != np.uint16 or q.shape != want:
            raise PolicyError(f"{where}: cost_to_go has shape {q.shape} ({q.dtype}); the map needs uint16 "
                              f"{want}")
        for name in ("offset_g", "scale_g", "step_speed_m_s", "step_accel_m_s2"):
            a = getattr(self, name)
            if a.shape != (n_steps,) or not np.all(np.isfinite(a)):
                raise PolicyError(f"{where}: {name} must hold {n_steps} finite values")
        if np.any(self.scale_g <= 0.0):
            raise PolicyError(f"{where}: cost_scale_g must be positive")


def _delta(q: np.ndarray, out: np.ndarray) -> np.ndarray:
    """Differences along the E axis modulo 2^16 (``_undelta`` inverts it exactly)."""
    out[:, :1] = q[:, :1]
    np.subtract(q[:, 1:], q[:, :-1], out=out[:, 1:])
    return out


def _undelta(d: np.ndarray) -> np.ndarray:
    """In place (row by row along E: 10x faster than a strided ``np.cumsum``)."""
    d = np.array(d, dtype=np.uint16, copy=False)
    if not d.flags.writeable:
        d = d.copy()
    for i in range(1, d.shape[1]):
        np.add(d[:, i], d[:, i - 1], out=d[:, i])  # uint16 wraps modulo 2^16, as _delta did
    return d


class Policy:
    """An optimal-control map with its control table, grid axes and metadata.

    Parameters
    ----------
    control_map : ndarray of uint8
        (n_steps, n_E, n_class, n_theta) with theta, (n_steps, n_E, n_class) without.
    control_mode, control_sigma : ndarray
        The control table: (mode, sigma) of each index.
    energy_axis_j, mode_prev_axis, temp_axis_c : ndarray
        Grid axes of the map (``temp_axis_c`` is informative when without theta);
        ``mode_prev_axis`` lists the phi_pre codes that are states.
    metadata : dict
        See the module docstring; ``with_theta`` must agree with the map's rank.
    sha256 : str, optional
        Hash of the file bytes (set by ``load_policy`` and ``save``).
    cost_to_go : CostToGo, optional
        For the lookahead (``decider``); a policy without it offers ``lookup`` only.
    mode_prev_class : ndarray, optional
        (n_pre,) the class row of each code of ``mode_prev_axis`` (default: one row per code).

    Raises
    ------
    PolicyError
        If the arrays are inconsistent with each other or with the metadata.
    """

    def __init__(self, control_map: np.ndarray, control_mode: np.ndarray, control_sigma: np.ndarray,
                 energy_axis_j: np.ndarray, mode_prev_axis: np.ndarray, temp_axis_c: np.ndarray,
                 metadata: dict[str, Any], sha256: str | None = None, *, where: str = "policy",
                 cost_to_go: CostToGo | None = None, mode_prev_class: np.ndarray | None = None):
        self.control_map = np.ascontiguousarray(control_map)
        self.control_mode = np.asarray(control_mode, dtype=np.uint8)
        self.control_sigma = np.asarray(control_sigma, dtype=np.float64)
        self.energy_axis_j = np.asarray(energy_axis_j, dtype=np.float64)
        self.mode_prev_axis = np.asarray(mode_prev_axis, dtype=np.uint8)
        self.mode_prev_class = (np.arange(self.mode_prev_axis.size, dtype=np.uint8) if mode_prev_class is None
                                else np.asarray(mode_prev_class, dtype=np.uint8))
        self.temp_axis_c = np.asarray(temp_axis_c, dtype=np.float64)
        self.metadata = dict(metadata)
        self._sha256 = sha256
        self.cost_to_go = cost_to_go
        _validate(self, where)
        self.control_map.flags.writeable = False
        m = self.control_map
        self._n_steps = int(m.shape[0])
        self._with_theta = m.ndim == 4
        st = [s // m.itemsize for s in m.strides]
        self._s_k, self._s_e, self._s_p = st[0], st[1], st[2]
        self._s_t = st[3] if self._with_theta else 0
        self._buf = memoryview(m.reshape(-1))
        self._e = _Axis(self.energy_axis_j)
        self._t = _Axis(self.temp_axis_c)
        pre = [-1] * 256
        cls = np.full(256, -1, dtype=np.int64)  # the class row of every code, -1: not a state
        for p, c in zip(self.mode_prev_axis, self.mode_prev_class):
            pre[int(p)] = int(c) * self._s_p
            cls[int(p)] = int(c)
        self._pre_off = tuple(pre)
        self._class_of_code = cls
        cls.flags.writeable = False
        table = [FALLBACK_CONTROL] * 256
        for i, (md, sg) in enumerate(zip(self.control_mode, self.control_sigma)):
            table[i] = (int(md), float(sg))
        self._table = tuple(table)

    # --- identity ------------------------------------------------------------------
    @property
    def sha256(self) -> str | None:
        """SHA-256 of the policy file's bytes (None for a policy never saved or loaded)."""
        return self._sha256

    @property
    def with_theta(self) -> bool:
        return self._with_theta

    @property
    def n_steps(self) -> int:
        return self._n_steps

    @property
    def cycle_name(self) -> str:
        return str(self.metadata["cycle"])

    @property
    def cycle_sha256(self) -> str:
        return str(self.metadata["cycle_sha256"])

    @property
    def params_sha256(self) -> str:
        return str(self.metadata["params_sha256"])

    @property
    def setting(self) -> str:
        return str(self.metadata["setting"])

    @property
    def powertrain(self) -> str:
        return str(self.metadata["powertrain"])

    @property
    def controls(self) -> list[tuple[int, float]]:
        return [(int(m), float(s)) for m, s in zip(self.control_mode, self.control_sigma)]

    def __repr__(self) -> str:
        return (f"Policy(setting={self.setting!r}, cycle={self.cycle_name!r}, with_theta={self.with_theta}, "
                f"map={self.control_map.shape}, sha256={_short(self._sha256)})")

    # --- the hot path ---------------------------------------------------------------
    def lookup(self, k: int, rotor_energy_j: float, mode_prev: int, temp_c: float) -> tuple[int, float]:
        """Optimal (mode, sigma) at step ``k`` for the state (E_r, phi_pre, theta_p).

        Nearest grid point in E_r and theta_p (clamped), phi_pre exact; ``temp_c`` is not
        used by a policy without theta.

        Raises
        ------
        PolicyError
            If ``k`` is outside the map or ``mode_prev`` is not on its phi_pre axis.
        """
        if not 0 <= k < self._n_steps:
            raise PolicyError(f"step {k} is beyond the policy's map (steps 0..{self._n_steps - 1} of cycle "
                              f"{self.metadata.get('cycle')!r})")
        try:
            off = self._pre_off[mode_prev]
        except (IndexError, TypeError):
            off = -1
        if off < 0:
            raise PolicyError(f"previous mode {mode_prev!r} is not on the policy's phi_pre axis "
                              f"{[int(p) for p in self.mode_prev_axis]}")
        # nearest grid index, inlined for the uniform axes (the common case)
        ea = self._e
        if ea.uniform:
            r = (rotor_energy_j - ea.lo) / ea.step + 0.5
            ie = 0 if not r > 0.0 else (int(r) if r < ea.imax else ea.imax)
        else:
            ie = ea.nearest(rotor_energy_j)
        i = k * self._s_k + ie * self._s_e + off
        if self._with_theta:
            ta = self._t
            if ta.uniform:
                r = (temp_c - ta.lo) / ta.step + 0.5
                i += (0 if not r > 0.0 else (int(r) if r < ta.imax else ta.imax)) * self._s_t
            else:
                i += ta.nearest(temp_c) * self._s_t
        return self._table[self._buf[i]]

    @property
    def has_cost_to_go(self) -> bool:
        return self.cost_to_go is not None

    def decider(self, params: Any) -> Callable[[int, float, int, float], tuple[int, float, bool]]:
        """The lookahead decision on the plant ``params`` (``PlantParams`` with the run's powertrain):
        ``decide(k, E_r, phi_pre, theta_p) -> (mode, sigma, feasible)``.

        ``feasible`` is False when no control of the table is feasible at that state; the
        command is then engine driving (3, 0.0), and the plant will flag the step.

        Raises
        ------
        PolicyError
            If the policy carries no cost-to-go, or ``params`` are not those it was solved for
            (parameter hash or powertrain).
        """
        from mhems.model.lookahead import best_control
        from mhems.model.layout import NSIG
        from mhems.model.plant import kernel_args

        where = f"policy {_short(self._sha256)}"
        ctg = self.cost_to_go
        if ctg is None:
            raise PolicyError(f"{where}: carries no cost-to-go, so only the nearest-grid lookup can run it "
                              f"(solve it again with this mhems)")
        self.check(expect_params_sha256=params.sha256, expect_powertrain=params.powertrain, where=where)
        kargs = kernel_args(params)
        q, off, scale, com = ctg.q, ctg.offset_g, ctg.scale_g, self._class_of_code
        v_arr, a_arr = ctg.step_speed_m_s, ctg.step_accel_m_s2
        c_mode = self.control_mode.astype(np.int64)
        c_sig = self.control_sigma
        E, T = self.energy_axis_j, self.temp_axis_c
        e_uni, de = self._e.uniform, self._e.step
        t_uni, dtk = self._t.uniform, self._t.step
        theta_fixed = None if self._with_theta else float(T[0])
        table = self._table
        pre_off = self._pre_off
        n = self._n_steps
        scratch = np.empty(NSIG)
        axis = [int(p) for p in self.mode_prev_axis]

        def decide(k: int, rotor_energy_j: float, mode_prev: int, temp_c: float) -> tuple[int, float, bool]:
            if not 0 <= k < n:
                raise PolicyError(f"step {k} is beyond the policy's map (steps 0..{n - 1} of cycle "
                                  f"{self.metadata.get('cycle')!r})")
            try:
                ok = pre_off[mode_prev] >= 0
            except (IndexError, TypeError):
                ok = False
            if not ok:
                raise PolicyError(f"previous mode {mode_prev!r} is not on the policy's phi_pre axis {axis}")
            theta = float(temp_c)
            j, _cost = best_control(float(rotor_energy_j), float(mode_prev), theta,
                                    theta if theta_fixed is None else theta_fixed, k, v_arr, a_arr, c_mode, c_sig,
                                    q[k], off[k], scale[k], com, E, e_uni, de, T, t_uni, dtk, *kargs, scratch)
            if j < 0:
                return FALLBACK_CONTROL[0], FALLBACK_CONTROL[1], False
            m, sg = table[j]
            return m, sg, True

        return decide

    def controller(self, params: Any = None, lookup: str = "lookahead") -> Callable[[int, Any, float, float], tuple[int, float]]:
        """A controller for ``mhems.simulate.simulate``: ``(k, state, v, a) -> (mode, sigma)``.

        ``lookup`` "lookahead" (needs the plant ``params``; see ``decider``) or "nearest"
        (``lookup``).
        """
        if lookup not in LOOKUPS:
            raise PolicyError(f"unknown lookup {lookup!r}; expected one of {LOOKUPS}")
        if lookup == "nearest":
            near = self.lookup

            def control(k: int, state: Any, speed_m_s: float, accel_m_s2: float) -> tuple[int, float]:
                return near(k, state[0], state[1], state[2])

            return control
        if params is None:
            raise PolicyError("the lookahead needs the plant parameters the policy runs on")
        decide = self.decider(params)

        def control_la(k: int, state: Any, speed_m_s: float, accel_m_s2: float) -> tuple[int, float]:
            m, sg, _ok = decide(k, state[0], state[1], state[2])
            return m, sg

        return control_la

    # --- checks and I/O ---------------------------------------------------------------
    def check(self, expect_cycle_sha256: str | None = None, expect_params_sha256: str | None = None, *,
              cycle_name: str | None = None, expect_powertrain: str | None = None,
              where: str = "policy") -> None:
        """Raise ``PolicyError`` naming the mismatch if the policy is for another problem."""
        md = self.metadata
        if expect_cycle_sha256 is not None and md["cycle_sha256"] != expect_cycle_sha256:
            run = f"{cycle_name!r} (sha256 {_short(expect_cycle_sha256)})" if cycle_name else \
                f"a cycle with sha256 {_short(expect_cycle_sha256)}"
            raise PolicyError(f"{where}: policy was solved for cycle {md['cycle']!r} (sha256 "
                              f"{_short(md['cycle_sha256'])}) but the run uses {run}")
        if expect_params_sha256 is not None and md["params_sha256"] != expect_params_sha256:
            raise PolicyError(f"{where}: policy was solved for plant parameters sha256 "
                              f"{_short(md['params_sha256'])} ({md.get('params_source') or 'unknown file'}) "
                              f"but the run uses parameters sha256 {_short(expect_params_sha256)}")
        if expect_powertrain is not None and md["powertrain"] != expect_powertrain:
            raise PolicyError(f"{where}: policy was solved for the {md['powertrain']} powertrain but the run "
                              f"uses the {expect_powertrain} powertrain")

    def _write(self, f) -> None:
        arrays = {
            "metadata": np.array(json.dumps(self.metadata, sort_keys=True)),
            "control_map": self.control_map, "control_mode": self.control_mode,
            "control_sigma": self.control_sigma, "energy_axis_j": self.energy_axis_j,
            "mode_prev_axis": self.mode_prev_axis, "mode_prev_class": self.mode_prev_class,
            "temp_axis_c": self.temp_axis_c,
        }
        names = list(_MEMBERS)
        if self.cost_to_go is not None:
            arrays.update(self.cost_to_go.arrays())
            names += [n for n in _COST_MEMBERS if n != "cost_to_go_delta"]
        with zipfile.ZipFile(f, "w", compression=zipfile.ZIP_LZMA, allowZip64=True) as zf:
            for name in names:
                info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
                # the map: deflate (0.2 s and 0.3 MB for NEDC at the default grids; LZMA halves the
                # size but takes 2.6 s); the small members: LZMA
                if name == "control_map":
                    info.compress_type = zipfile.ZIP_DEFLATED
                    info._compresslevel = 6
                else:
                    info.compress_type = zipfile.ZIP_LZMA
                with zf.open(info, "w", force_zip64=True) as out:
                    np.lib.format.write_array(out, np.asanyarray(arrays[name]), allow_pickle=False)
            if self.cost_to_go is not None:
                q = self.cost_to_go.q
                info = zipfile.ZipInfo("cost_to_go_delta.npy", date_time=(1980, 1, 1, 0, 0, 0))
                info.compress_type = zipfile.ZIP_DEFLATED
                info._compresslevel = 1  # LZMA or a higher level would take longer than the solve
                with zf.open(info, "w", force_zip64=True) as out:
                    np.lib.format.write_array_header_2_0(
                        out, {"descr": np.lib.format.dtype_to_descr(q.dtype), "fortran_order": False,
                              "shape": q.shape})
                    step = max(1, (8 << 20) // max(1, q[0].nbytes))  # delta-code 8 MB at a time
                    buf = np.empty((min(step, q.shape[0]),) + q.shape[1:], dtype=q.dtype)
                    for k in range(0, q.shape[0], step):
                        part = q[k:k + step]
                        out.write(_delta(part, buf[:part.shape[0]]).tobytes())

    def to_bytes(self) -> bytes:
        """The policy file's bytes (format version 3)."""
        buf = io.BytesIO()
        self._write(buf)
        return buf.getvalue()

    def save(self, path: str | os.PathLike) -> Path:
        """Write the policy file (atomically: temp file + rename); sets ``sha256``."""
        from mhems.atomic import atomic_path

        path = Path(path)
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            with atomic_path(path) as tmp:  # an old policy at path survives a failed write
                with open(tmp, "wb") as f:
                    self._write(f)
                h = hashlib.sha256()
                with open(tmp, "rb") as f:
                    for chunk in iter(lambda: f.read(1 << 20), b""):
                        h.update(chunk)
        except OSError as exc:
            raise PolicyError(f"{path}: cannot write policy file: {exc}") from None
        self._sha256 = h.hexdigest()
        return path


def make_metadata(**fields: Any) -> dict[str, Any]:
    """Metadata with the format keys and the creation time filled in."""
    md = {"format": FORMAT, "format_version": FORMAT_VERSION, "lookup": "nearest",
          "created_utc": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")}
    md.update(fields)
    return md


def _validate(p: Policy, where: str) -> None:
    md = p.metadata
    missing = [k for k in _REQUIRED_META if k not in md]
    if missing:
        raise PolicyError(f"{where}: metadata lacks key {missing[0]!r}")
    if md["format"] != FORMAT:
        raise PolicyError(f"{where}: not an mhems policy (format {md['format']!r})")
    if md["format_version"] != FORMAT_VERSION:
        raise PolicyError(f"{where}: policy format version {md['format_version']!r}; this mhems reads "
                          f"version {FORMAT_VERSION} (solve the policy again)")
    m = p.control_map
    if m.dtype != np.uint8:
        raise PolicyError(f"{where}: control_map must be uint8, got {m.dtype}")
    if not isinstance(md["with_theta"], bool):
        raise PolicyError(f"{where}: metadata with_theta must be true or false, got {short_repr(md['with_theta'])}")
    want_ndim = 4 if md["with_theta"] else 3
    if m.ndim != want_ndim:
        raise PolicyError(f"{where}: control_map has {m.ndim} axes; with_theta={md['with_theta']} needs {want_ndim}")
    for name, a in (("energy_axis_j", p.energy_axis_j), ("temp_axis_c", p.temp_axis_c)):
        if a.ndim != 1 or a.size < 1 or not np.all(np.isfinite(a)) or np.any(np.diff(a) <= 0):
            raise PolicyError(f"{where}: {name} must be a non-empty, finite, strictly increasing 1-d array")
    pre = p.mode_prev_axis
    if pre.ndim != 1 or pre.size < 1 or min(pre.tolist()) < 1 or len(set(pre.tolist())) != pre.size:
        raise PolicyError(f"{where}: mode_prev_axis must list distinct phi_pre codes >= 1, got {pre.tolist()[:12]}")
    pc = p.mode_prev_class
    n_class = int(pc.max()) + 1 if pc.size else 0
    if pc.shape != pre.shape or set(pc.tolist()) != set(range(n_class)):
        raise PolicyError(f"{where}: mode_prev_class must give each of the {pre.size} phi_pre codes a class row, "
                          f"using every row 0..n-1, got {pc.tolist()[:12]}")
    nc = p.control_mode.size
    if p.control_mode.ndim != 1 or p.control_sigma.shape != (nc,) or not 1 <= nc < NO_CONTROL:
        raise PolicyError(f"{where}: control_mode and control_sigma must be 1-d of equal length in 1..254, "
                          f"got {p.control_mode.shape} and {p.control_sigma.shape}")
    if not set(p.control_mode.tolist()) <= {1, 2, 3}:
        raise PolicyError(f"{where}: control_mode values must be 1, 2 or 3")
    if not (np.all(np.isfinite(p.control_sigma)) and np.all((p.control_sigma >= 0) & (p.control_sigma <= 1))):
        raise PolicyError(f"{where}: control_sigma values must lie in [0, 1]")
    shape = (int(md["cycle_n_steps"]), p.energy_axis_j.size, n_class)
    if md["with_theta"]:
        shape += (p.temp_axis_c.size,)
    if m.shape != shape:
        raise PolicyError(f"{where}: control_map has shape {m.shape}, but the axes and the cycle's "
                          f"{md['cycle_n_steps']} steps need {shape}")
    if m.size:
        flat = m.reshape(-1)
        counts = np.zeros(256, dtype=np.int64)
        step = 1 << 24  # bincount converts to intp: in chunks, not 8 bytes per element of the whole map
        for i in range(0, flat.size, step):
            counts += np.bincount(flat[i:i + step], minlength=256)
        bad = np.flatnonzero(counts[nc:NO_CONTROL])
        if bad.size:
            raise PolicyError(f"{where}: control_map holds index {int(bad[-1]) + nc} beyond the {nc} controls")
    lookup = md.get("lookup", "nearest")
    if lookup not in LOOKUPS:
        raise PolicyError(f"{where}: unknown lookup {lookup!r} in the metadata; expected one of {LOOKUPS}")
    if p.cost_to_go is not None:
        n_theta = p.temp_axis_c.size if md["with_theta"] else 1
        p.cost_to_go.validate(where, shape[0], p.energy_axis_j.size, n_class, n_theta)
    elif lookup == "lookahead":
        raise PolicyError(f"{where}: metadata says lookup 'lookahead' but the file carries no cost-to-go")


def load_policy(path: str | os.PathLike, expect_cycle_sha256: str | None = None,
                expect_params_sha256: str | None = None, *, cycle_name: str | None = None,
                expect_powertrain: str | None = None) -> Policy:
    """Read, validate and (optionally) match a policy file.

    Parameters
    ----------
    path
        The ``.npz`` policy file.
    expect_cycle_sha256, expect_params_sha256
        When given, the policy must have been solved for this cycle (``Cycle.sha256``) and
        these plant parameters (``PlantParams.sha256``).
    cycle_name
        Name of the run's cycle, used in the mismatch message.
    expect_powertrain
        When given, "hybrid" or "conventional".

    Returns
    -------
    Policy
        With ``sha256`` = the hash of the file's bytes.

    Raises
    ------
    PolicyError
        Naming the file and the problem: missing, unreadable, truncated or corrupt, another
        format version, inconsistent array shapes, another cycle, other parameters.
    """
    where = str(path)
    data = read_file_bounded(path, max_bytes=max_policy_bytes(), what="policy file", error=PolicyError,
                             limit_hint="; MHEMS_POLICY_MAX_BYTES")
    pol = policy_from_bytes(data, where=where)
    pol.check(expect_cycle_sha256, expect_params_sha256, cycle_name=cycle_name,
              expect_powertrain=expect_powertrain, where=where)
    return pol


#: What each member may hold (checked from the headers before any array data is read).
_SPECS = {"metadata": MemberSpec("U", None, (0,)), "control_map": MemberSpec("u", (1,), (3, 4)),
          "control_mode": MemberSpec("u", (1,), (1,)), "control_sigma": MemberSpec("f", (8,), (1,)),
          "energy_axis_j": MemberSpec("f", (8,), (1,)), "mode_prev_axis": MemberSpec("u", (1,), (1,)),
          "mode_prev_class": MemberSpec("u", (1,), (1,)), "temp_axis_c": MemberSpec("f", (8,), (1,))}
_COST_SPECS = {"cost_to_go_delta": MemberSpec("u", (2,), (4,)), "cost_offset_g": MemberSpec("f", (8,), (1,)),
               "cost_scale_g": MemberSpec("f", (8,), (1,)), "step_speed_m_s": MemberSpec("f", (8,), (1,)),
               "step_accel_m_s2": MemberSpec("f", (8,), (1,))}
_BIG = ("control_map", "cost_to_go_delta")


def max_policy_bytes() -> int:
    """Largest policy (file, and arrays once read) accepted: ``MHEMS_POLICY_MAX_BYTES`` or 1.5 GiB
    (a 3-hour cycle at the default grids is 0.7 GB; NEDC 77 MB)."""
    env = os.environ.get("MHEMS_POLICY_MAX_BYTES")
    try:
        return int(float(env)) if env else 3 << 29
    except ValueError:
        raise PolicyError(f"MHEMS_POLICY_MAX_BYTES: not a number: {env[:40]!r}") from None


def _parse_metadata(arr: np.ndarray, where: str) -> dict[str, Any]:
    try:
        md = strict_json.loads(str(arr[()]))  # NaN / Infinity refused: with_theta: NaN is no flag
    except (ValueError, TypeError, IndexError) as exc:
        raise PolicyError(f"{where}: metadata is not valid JSON: {str(exc)[:120]}") from None
    if not isinstance(md, dict):
        raise PolicyError(f"{where}: metadata must be a JSON object")
    if md.get("format_version", FORMAT_VERSION) != FORMAT_VERSION and "format" in md:
        raise PolicyError(f"{where}: policy format version {md['format_version']!r}; this mhems reads "
                          f"version {FORMAT_VERSION} (solve the policy again)")
    return md


def _peek_version(data: bytes, where: str) -> None:
    """Refuse a file of another format version by its metadata (read alone, at most 1 MB), before
    its members are checked against this version's layout; unreadable metadata: left to later."""
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as zf:
            info = zf.getinfo("metadata.npy")
            if info.file_size > 1 << 20:
                return
            raw = zf.read(info)
        md = json.loads(str(np.load(io.BytesIO(raw), allow_pickle=False)[()]))
    except Exception:  # noqa: BLE001 - a damaged member is reported by the strict read that follows
        return
    if isinstance(md, dict) and "format" in md and md.get("format_version", FORMAT_VERSION) != FORMAT_VERSION:
        raise PolicyError(f"{where}: policy format version {md['format_version']!r}; this mhems reads "
                          f"version {FORMAT_VERSION} (solve the policy again)")


def policy_from_bytes(data: bytes, *, where: str = "policy") -> Policy:
    """Parse and validate policy file bytes (see ``load_policy``).

    Nothing large is decompressed before it is known to fit: the members and their ``.npy``
    headers are checked first (``mhems.npz``: no unknown or duplicate member, no pickle, the
    declared sizes within ``max_policy_bytes``), then the small members are read, and the
    declared shapes of the map and the cost-to-go are checked against the metadata and the
    axes before those two are read.
    """
    sha = hashlib.sha256(data).hexdigest()
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as zf:
            names = {n[:-4] for n in zf.namelist() if n.endswith(".npy")}
    except (zipfile.BadZipFile, EOFError, ValueError, OSError, NotImplementedError) as exc:
        raise PolicyError(f"{where}: truncated or corrupt policy file ({type(exc).__name__}: "
                          f"{str(exc)[:120]})") from None
    if "control_map" not in names or "metadata" not in names:
        raise PolicyError(f"{where}: not a policy file (member "
                          f"{'metadata' if 'metadata' not in names else 'control_map'!r} missing)")
    _peek_version(data, where)  # another format version has other members: say so first
    spec = dict(_SPECS, **(_COST_SPECS if names & set(_COST_SPECS) else {}))
    headers = read_npz_headers(data, spec, max_bytes=max_policy_bytes(), where=where, error=PolicyError)
    arrays = read_npz_arrays(data, {n: h for n, h in headers.items() if n not in _BIG}, where=where,
                             error=PolicyError)
    md = _parse_metadata(arrays["metadata"], where)
    try:
        n_steps = int(md.get("cycle_n_steps"))
        with_theta = md.get("with_theta")
        if not isinstance(with_theta, bool):  # bool("NaN") / bool(2) would pass as true
            raise TypeError
    except (TypeError, ValueError, OverflowError):
        raise PolicyError(f"{where}: metadata lacks a valid cycle_n_steps / with_theta (true or false)") from None
    n_e, n_t = arrays["energy_axis_j"].size, arrays["temp_axis_c"].size
    pc = arrays["mode_prev_class"]
    n_pre = int(pc.max()) + 1 if pc.size and int(pc.max()) < 256 else 0  # rows of the class axis
    want = (n_steps, n_e, n_pre) + ((n_t,) if with_theta else ())
    if headers["control_map"].shape != want:
        raise PolicyError(f"{where}: control_map has shape {headers['control_map'].shape}, but the axes and the "
                          f"cycle's {n_steps} steps need {want}")
    if "cost_to_go_delta" in headers:
        q = headers["cost_to_go_delta"].shape
        if q != (n_steps, n_e, n_pre, n_t if with_theta else 1):
            raise PolicyError(f"{where}: cost_to_go has shape {q}; the map needs ({n_steps}, {n_e}, {n_pre}, "
                              f"{n_t if with_theta else 1})")
    arrays.update(read_npz_arrays(data, {n: headers[n] for n in _BIG if n in headers}, where=where,
                                  error=PolicyError))
    ctg = None
    if "cost_to_go_delta" in arrays:
        ctg = CostToGo(_undelta(arrays["cost_to_go_delta"]), arrays["cost_offset_g"], arrays["cost_scale_g"],
                       arrays["step_speed_m_s"], arrays["step_accel_m_s2"])
    return Policy(arrays["control_map"], arrays["control_mode"], arrays["control_sigma"],
                  arrays["energy_axis_j"], arrays["mode_prev_axis"], arrays["temp_axis_c"], md, sha,
                  where=where, cost_to_go=ctg, mode_prev_class=arrays["mode_prev_class"])


def read_metadata(path: str | os.PathLike) -> dict[str, Any]:
    """Only the metadata of a policy file (no map validation); raises ``PolicyError``."""
    where = str(path)
    data = read_file_bounded(path, max_bytes=max_policy_bytes(), what="policy file", error=PolicyError,
                             limit_hint="; MHEMS_POLICY_MAX_BYTES")
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as zf:
            names = {n[:-4] for n in zf.namelist() if n.endswith(".npy")}
    except (zipfile.BadZipFile, EOFError, ValueError, OSError, NotImplementedError) as exc:
        raise PolicyError(f"{where}: truncated or corrupt policy file ({type(exc).__name__})") from None
    spec = dict(_SPECS, **(_COST_SPECS if names & set(_COST_SPECS) else {}))
    headers = read_npz_headers(data, spec, max_bytes=max_policy_bytes(), where=where, error=PolicyError)
    arr = read_npz_arrays(data, {"metadata": headers["metadata"]}, where=where, error=PolicyError)
    return _parse_metadata(arr["metadata"], where)


def save_policy(policy: Policy, path: str | os.PathLike) -> Path:
    """Write ``policy`` to ``path``; see ``Policy.save``."""
    return policy.save(path)


__all__ = ["FALLBACK_CONTROL", "FORMAT", "FORMAT_VERSION", "LOOKUPS", "NO_CONTROL", "CostToGo", "Policy", "PolicyError",
           "load_policy", "make_metadata", "policy_from_bytes", "read_metadata", "save_policy"]

