"""The previous-mode classes of the DP's state axis: which phi_pre codes share a cost-to-go
row, which share a model evaluation, and where each control leads.

One place for the deterministic DP (``mhems_offline.problem.DPProblem``), the SDP's value
iteration and the predictive EMS's window DP (``mhems.strategies.mpc_window``), so that a
window solved at run time is laid out exactly as the DP that wrote its cost-to-go.

* ``eval_classes``: groups of previous modes (lock 0) for which ``step_one`` gives identical
  results: the model is evaluated once per group, state and control. phi_pre enters the plant
  only through the engine start (paid when leaving mode 1), the row phi_pre of the
  switch-penalty table, the comfort rules and the dwell lock. Without an acceleration rule
  and with the default table, modes 2 and 3 are one group.
* ``mode_prev_classes``: groups of codes with the same cost-to-go: the same evaluation group
  and the same dwell lock, hence the same stage costs, allowed controls and successors;
  ordered by evaluation group, then lock.
* ``successor_class[c, j]``: the class after control j from class c (``comfort.next_code``),
  -1 where the dwell lock forbids the control.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from mhems.errors import MhemsError
from mhems.model import comfort
from mhems.model.layout import packed


@dataclass(frozen=True, eq=False)
class ClassTables:
    """The class layout of a phi_pre axis for a control list (module docstring)."""

    mode_prev_axis: tuple[int, ...]
    eval_classes: tuple[tuple[int, ...], ...]
    mode_prev_classes: tuple[tuple[int, ...], ...]
    class_of_code: dict[int, int]
    class_eval: tuple[int, ...]
    successor_class: np.ndarray

    def kernel_arrays(self) -> dict[str, np.ndarray]:
        """The arrays the stage kernels take: ``ev_rep`` (each evaluation group's code, lock 0),
        ``ev_lo``/``ev_hi`` (its classes), ``succ``, ``ctl_ptr``/``ctl_j`` (the controls each
        class allows, ascending) and ``counts`` (codes per class)."""
        ev_of = np.array(self.class_eval, dtype=np.int64)  # classes are ordered by evaluation group
        assert np.all(np.diff(ev_of) >= 0)
        ev_rep = np.array([g[0] for g in self.eval_classes], dtype=np.int64)  # a plain mode: lock 0
        ev_lo = np.array([int(np.searchsorted(ev_of, v, "left")) for v in range(ev_rep.size)], dtype=np.int64)
        ev_hi = np.array([int(np.searchsorted(ev_of, v, "right")) for v in range(ev_rep.size)], dtype=np.int64)
        counts = np.array([len(c) for c in self.mode_prev_classes], dtype=np.int64)
        succ = np.ascontiguousarray(self.successor_class)
        # the kernels locate successors in each group's first class: it must allow every control
        assert all(np.all(succ[lo] >= 0) for lo in ev_lo), "the first class of a group must be its free one"
        allowed = [np.flatnonzero(row >= 0) for row in succ]
        ctl_ptr = np.concatenate([[0], np.cumsum([a.size for a in allowed])]).astype(np.int64)
        ctl_j = np.concatenate(allowed).astype(np.int64)
        return dict(ev_rep=ev_rep, ev_lo=ev_lo, ev_hi=ev_hi, succ=succ, ctl_ptr=ctl_ptr, ctl_j=ctl_j, counts=counts)


def _eval_key(plant, hybrid: bool, mode: int) -> tuple:
    """What a previous mode changes in ``step_one`` (lock 0): the engine start (leaving
    mode 1), its row of the switch-penalty table and, with the acceleration rule or the
    flywheel engagement rule (a switch from mode 3 only), which control is a switch."""
    if not hybrid:
        return ()
    md = plant.modes
    accel_rule = md.switch_accel_max_m_s2 is not None and math.isfinite(md.switch_accel_max_m_s2)
    engage_rule = md.flywheel_engage_min_j > 0.0
    return (mode == 1, tuple(md.switch_penalty_g[mode - 1]), mode if accel_rule or engage_rule else 0)


def class_tables(plant, hybrid: bool, mode_prev_axis: Sequence[int],
                 controls: Sequence[tuple[int, float]]) -> ClassTables:
    """The class layout of ``mode_prev_axis`` (codes) and ``controls`` [(mode, sigma), ...]
    for the plant parameters ``plant`` (with its powertrain).

    Raises
    ------
    MhemsError
        If two codes of one class had different successors (a bug in the grouping).
    """
    axis = tuple(int(c) for c in mode_prev_axis)
    groups: dict[tuple, list[int]] = {}
    for m in sorted({comfort.mode_of(c) for c in axis}):
        groups.setdefault(_eval_key(plant, hybrid, m), []).append(m)
    eval_classes = tuple(tuple(g) for g in groups.values())
    ev_of = {m: i for i, g in enumerate(eval_classes) for m in g}
    cgroups: dict[tuple, list[int]] = {}
    for c in sorted(axis, key=lambda c: (ev_of[comfort.mode_of(c)], comfort.lock_of(c), c)):
        cgroups.setdefault((ev_of[comfort.mode_of(c)], comfort.lock_of(c)), []).append(c)
    classes = tuple(tuple(g) for g in cgroups.values())
    class_of_code = {c: i for i, g in enumerate(classes) for c in g}
    class_eval = tuple(ev_of[comfort.mode_of(g[0])] for g in classes)
    P = packed(plant).scalars
    succ = np.full((len(classes), len(controls)), -1, dtype=np.int64)
    for c, group in enumerate(classes):
        for j, (m, _s) in enumerate(controls):
            got = set()
            for code in group:
                if hybrid and not comfort.lock_allows(code, m):
                    got.add(-1)
                else:
                    got.add(class_of_code[int(comfort.next_code(float(code), float(m), P))])
            if len(got) != 1:
                raise MhemsError(f"phi_pre class {group}: control {m} leads to classes {sorted(got)}")
            succ[c, j] = got.pop()
    succ.flags.writeable = False
    return ClassTables(axis, eval_classes, classes, class_of_code, class_eval, succ)


__all__ = ["ClassTables", "class_tables"]
