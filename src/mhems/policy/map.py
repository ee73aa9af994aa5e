"""A DP policy in memory: ``Policy`` (the optimal-control map, its control table, grid axes
and metadata), its cost-to-go (``CostToGo``) and the nearest-grid lookup; loading a file
into one (``load_policy``; the file format is :mod:`mhems.policy.format`).

A policy is the optimal-control map u*(k, E_r, phi_pre[, theta_p]) of one DP solve
(``mhems_offline``), stored as indices into a small control table. ``Policy.lookup`` is
pure Python arithmetic on precomputed constants: no file I/O, no numpy call, no allocation
beyond the returned tuple.

Decision rules
--------------
``lookahead`` (the default; the control law is the ``dp-policy`` strategy's,
``mhems.strategies.dp_policy.lookahead_decider``): at the actual state, the feasible control
of least stage cost + interpolated J_{k+1} on the policy's ``CostToGo``.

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
"""

from __future__ import annotations

import bisect
import io
import os
from pathlib import Path
from typing import Any, Callable

import numpy as np

from mhems.errors import PolicyError
from mhems.npz import read_file_bounded
from mhems.policy import format as fmt

#: Control returned where the map holds NO_CONTROL: engine driving.
FALLBACK_CONTROL = (3, 0.0)


def _short(h: str | None) -> str:
    return (h or "?")[:12]


class Axis:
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
        """The file members (``cost_to_go_delta`` not yet delta-coded: ``mhems.policy.format``)."""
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
        For the lookahead (``mhems.strategies.dp_policy``); a policy without it offers ``lookup`` only.
    mode_prev_class : ndarray, optional
        (n_pre,) the class row of each code of ``mode_prev_axis`` (default: one row per code).
    prevalidated : bool
        The arrays were checked by ``mhems.policy.format.validate`` already (on the same
        bytes, in another process): skip the check (a bincount over the whole map).

    Raises
    ------
    PolicyError
        If the arrays are inconsistent with each other or with the metadata.
    """

    def __init__(self, control_map: np.ndarray, control_mode: np.ndarray, control_sigma: np.ndarray,
                 energy_axis_j: np.ndarray, mode_prev_axis: np.ndarray, temp_axis_c: np.ndarray,
                 metadata: dict[str, Any], sha256: str | None = None, *, where: str = "policy",
                 cost_to_go: CostToGo | None = None, mode_prev_class: np.ndarray | None = None,
                 prevalidated: bool = False):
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
        if not prevalidated:  # arrays a child process checked on the same bytes (mhems_ros.transport.policy_prep)
            fmt.validate(self, where)
        self.control_map.flags.writeable = False
        m = self.control_map
        self._n_steps = int(m.shape[0])
        self._with_theta = m.ndim == 4
        st = [s // m.itemsize for s in m.strides]
        self._s_k, self._s_e, self._s_p = st[0], st[1], st[2]
        self._s_t = st[3] if self._with_theta else 0
        self._buf = memoryview(m.reshape(-1))
        self._e = Axis(self.energy_axis_j)
        self._t = Axis(self.temp_axis_c)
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

    # --- what a control law reads (mhems.strategies.dp_policy) -----------------------
    @property
    def control_table(self) -> tuple[tuple[int, float], ...]:
        """(mode, sigma) of every control index 0..255 (``FALLBACK_CONTROL`` beyond the table)."""
        return self._table

    @property
    def class_of_code(self) -> np.ndarray:
        """(256,) the class row of every phi_pre code; -1: not a state of the map."""
        return self._class_of_code

    @property
    def prev_offsets(self) -> tuple[int, ...]:
        """(256,) the flat-index offset of every phi_pre code's class row; -1: not a state."""
        return self._pre_off

    @property
    def energy_grid(self) -> Axis:
        return self._e

    @property
    def temp_grid(self) -> Axis:
        return self._t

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

    # --- checks and I/O ---------------------------------------------------------------
    def check(self, expect_cycle_sha256: str | None = None, expect_params_sha256: str | None = None, *,
              cycle_name: str | None = None, expect_powertrain: str | None = None,
              expect_n_steps: int | None = None, where: str = "policy") -> None:
        """Raise ``PolicyError`` naming the mismatch if the policy is for another problem
        (:func:`check_metadata` on its metadata)."""
        check_metadata(self.metadata, expect_cycle_sha256, expect_params_sha256, cycle_name=cycle_name,
                       expect_powertrain=expect_powertrain, expect_n_steps=expect_n_steps, where=where)

    def to_bytes(self) -> bytes:
        """The policy file's bytes (format version 3)."""
        buf = io.BytesIO()
        fmt.write(self, buf)
        return buf.getvalue()

    def save(self, path: str | os.PathLike) -> Path:
        """Write the policy file (atomically: temp file + rename); sets ``sha256``."""
        path, self._sha256 = fmt.save(self, path)
        return path


def check_metadata(md: dict[str, Any], expect_cycle_sha256: str | None = None,
                   expect_params_sha256: str | None = None, *, cycle_name: str | None = None,
                   expect_powertrain: str | None = None, expect_n_steps: int | None = None,
                   where: str = "policy") -> None:
    """Raise ``PolicyError`` naming the mismatch if the policy metadata ``md`` is for another
    problem: another cycle (its hash), other plant parameters, another powertrain, or other
    steps than the run's cycle (``expect_n_steps``: a file that claims the cycle's hash with
    other steps is forged or damaged). Runs on the metadata alone, so ``load_policy`` refuses
    a wrong file before its map is inflated."""
    if expect_cycle_sha256 is not None and md["cycle_sha256"] != expect_cycle_sha256:
        run = f"{cycle_name!r} (sha256 {_short(expect_cycle_sha256)})" if cycle_name else \
            f"a cycle with sha256 {_short(expect_cycle_sha256)}"
        raise PolicyError(f"{where}: policy was solved for cycle {md['cycle']!r} (sha256 "
                          f"{_short(md['cycle_sha256'])}) but the run uses {run}")
    if expect_n_steps is not None and int(md["cycle_n_steps"]) != int(expect_n_steps):
        run = f"{cycle_name!r}" if cycle_name else "the run's cycle"
        raise PolicyError(f"{where}: policy declares {md['cycle_n_steps']} steps but {run} has "
                          f"{expect_n_steps}")
    if expect_params_sha256 is not None and md["params_sha256"] != expect_params_sha256:
        raise PolicyError(f"{where}: policy was solved for plant parameters sha256 "
                          f"{_short(md['params_sha256'])} ({md.get('params_source') or 'unknown file'}) "
                          f"but the run uses parameters sha256 {_short(expect_params_sha256)}")
    if expect_powertrain is not None and md["powertrain"] != expect_powertrain:
        raise PolicyError(f"{where}: policy was solved for the {md['powertrain']} powertrain but the run "
                          f"uses the {expect_powertrain} powertrain")


def load_policy(path: str | os.PathLike, expect_cycle_sha256: str | None = None,
                expect_params_sha256: str | None = None, *, cycle_name: str | None = None,
                expect_powertrain: str | None = None, expect_n_steps: int | None = None) -> Policy:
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
    expect_n_steps
        When given, the steps of the run's cycle: the policy must declare as many.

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
    data = read_file_bounded(path, max_bytes=fmt.max_policy_bytes(), what="policy file", error=PolicyError,
                             limit_hint="; MHEMS_POLICY_MAX_BYTES")
    return policy_from_bytes(data, where=where, check=lambda md: check_metadata(
        md, expect_cycle_sha256, expect_params_sha256, cycle_name=cycle_name, expect_powertrain=expect_powertrain,
        expect_n_steps=expect_n_steps, where=where))


def policy_from_bytes(data: bytes, *, where: str = "policy",
                      check: Callable[[dict[str, Any]], None] | None = None) -> Policy:
    """Parse and validate policy file bytes (see ``load_policy`` and
    :func:`mhems.policy.format.read_members`); ``check(metadata)`` runs before the map and the
    cost-to-go are inflated (e.g. :func:`check_metadata` against the run)."""
    arrays, md, sha = fmt.read_members(data, where=where, check_metadata=check)
    ctg = None
    if "cost_to_go_delta" in arrays:
        ctg = CostToGo(arrays["cost_to_go_delta"], arrays["cost_offset_g"], arrays["cost_scale_g"],
                       arrays["step_speed_m_s"], arrays["step_accel_m_s2"])
    return Policy(arrays["control_map"], arrays["control_mode"], arrays["control_sigma"],
                  arrays["energy_axis_j"], arrays["mode_prev_axis"], arrays["temp_axis_c"], md, sha,
                  where=where, cost_to_go=ctg, mode_prev_class=arrays["mode_prev_class"])


def save_policy(policy: Policy, path: str | os.PathLike) -> Path:
    """Write ``policy`` to ``path``; see ``Policy.save``."""
    return policy.save(path)


__all__ = ["FALLBACK_CONTROL", "Axis", "CostToGo", "Policy", "check_metadata", "load_policy", "policy_from_bytes", "save_policy"]
