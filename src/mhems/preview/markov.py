"""The ``markov`` preview: the expected speed ahead from the SDP's (v, a) Markov chain.

A causal forecaster with no route knowledge. It reads the chain that
``mhems train --strategy sdp`` estimates from its training cycles and stores in the
strategy file (``mhems.strategy_file``: ``speed_edges_m_s``, ``accel_edges_m_s2``,
``cell_bin``, ``bin_speed_m_s``, ``bin_accel_m_s2``, ``transition``): bins i of the step
demand (v, a) and P_ij, the probability that a step of bin i is followed by one of bin j.

At step k it knows what the causal EMS knows: the present sample speed v(t_k) and the
present step's demand (v_k, a_k) (step-mean speed and acceleration of step k). With b the
bin of (v_k, a_k) (``cell_bin``, as ``mhems.strategies.sdp.SdpStrategy.bin_of``)::

    v^(t_{k+1}) = v(t_k) + a_k dt                                   (exact: the demand)
    v^(t_{k+i}) = v^(t_{k+1}) + dt sum_{m=1}^{i-1} (P^m abar)_b      (i = 2 .. H)
    preview_k(i) = max(v^(t_{k+i}), 0)

where abar_j is bin j's mean acceleration (``bin_accel_m_s2``): (P^m abar)_b is the
expected acceleration m steps ahead given the present bin, so the forecast is the present
speed plus the expected speed increments. It starts from the car's exact speed (the bin's
mean speed would be off by up to half a bin's width) and levels off as P^m forgets the
present bin (the chain's mean acceleration is about 0). The cumulated table
dt sum_{m<i} P^m abar for every bin (n_bins x H) is computed at construction;
``predict`` is a bin look-up and one vector add. 0 beyond the drive's end.
"""

from __future__ import annotations

import bisect
import os
from typing import Any

import numpy as np

from mhems.errors import StrategyError, StrategyFileError

#: The chain's arrays, as the sdp strategy file stores them.
CHAIN_ARRAYS = ("speed_edges_m_s", "accel_edges_m_s2", "cell_bin", "bin_speed_m_s", "bin_accel_m_s2", "transition")


class MarkovPreview:
    """The chain forecast of the module docstring."""

    name = "markov"

    def __init__(self, cycle: Any, horizon_steps: int, chain: dict[str, np.ndarray], *, where: str = "chain"):
        self.cycle = cycle
        self.horizon_steps = h = int(horizon_steps)
        ve, ae, cell, _bv, ba, P = (chain[k] for k in CHAIN_ARRAYS)
        self._ve = [float(x) for x in ve]
        self._ae = [float(x) for x in ae]
        self._cell = cell.astype(np.int64)
        dt = np.diff(np.asarray(cycle.time_s, dtype=np.float64))
        self.time_step_s = float(np.median(dt)) if dt.size else 1.0
        # incr[b, i] = dt * sum_{m=1}^{i} (P^m abar)_b, i = 0 .. H-1
        incr = np.zeros((P.shape[0], h))
        x = np.asarray(ba, dtype=np.float64)
        for i in range(1, h):
            x = P @ x
            incr[:, i] = incr[:, i - 1] + self.time_step_s * x
        self._incr = incr
        self._v = np.asarray(cycle.speed_m_s, dtype=np.float64).tolist()
        self._vk = np.asarray(cycle.step_speed_m_s, dtype=np.float64).tolist()
        self._ak = np.asarray(cycle.step_accel_m_s2, dtype=np.float64).tolist()
        self._dts = dt.tolist()
        self._n = len(self._vk)  # steps with a demand
        self._buf = np.empty(h)

    def bin_of(self, speed_m_s: float, accel_m_s2: float) -> int:
        """The chain's bin of the demand (v, a) (as the SDP strategy's)."""
        return int(self._cell[bisect.bisect_right(self._ve, speed_m_s), bisect.bisect_right(self._ae, accel_m_s2)])

    def predict(self, k: int) -> np.ndarray:
        """float64 (H,): the expected speed [m/s] at t_{k+1} .. t_{k+H} (0 beyond the end)."""
        if k < 0:
            raise StrategyError(f"markov preview: step {k} < 0")
        if k >= self._n:
            return np.zeros(self.horizon_steps)
        v1 = self._v[k] + self._ak[k] * self._dts[k]
        out = np.add(self._incr[self.bin_of(self._vk[k], self._ak[k])], v1)
        np.maximum(out, 0.0, out=out)
        left = self._n - k  # samples t_{k+1} .. t_n exist
        if left < self.horizon_steps:
            out[left:] = 0.0
        return out


def chain_arrays(source: Any, *, where: str | None = None) -> tuple[dict[str, np.ndarray], str]:
    """The chain's arrays from a strategy file path, a ``StrategyFile``, a mapping or an
    object with the arrays as attributes (``mhems_offline.sdp.MarkovChain``), validated.

    Raises
    ------
    StrategyError
        No source, an array missing, of the wrong shape, or a transition matrix whose rows
        are not probabilities (naming the source and the array).
    StrategyFileError
        A strategy file that cannot be read or is not an sdp file.
    """
    if source is None:
        raise StrategyError("markov preview needs the sdp strategy file whose chain it runs "
                            "(strategy_file=PATH; mhems train --strategy sdp)")
    if isinstance(source, (str, os.PathLike)):
        from mhems.strategy_file import load_strategy_file

        sf = load_strategy_file(source, kind="sdp")
        arrays, where = sf.arrays, where or str(source)
    elif hasattr(source, "arrays") and hasattr(source, "metadata"):  # a StrategyFile
        if source.metadata.get("kind") != "sdp":
            raise StrategyFileError(f"{getattr(source, 'where', 'strategy file')}: strategy file of kind "
                                    f"{source.metadata.get('kind')!r}, the markov preview needs 'sdp'")
        arrays, where = source.arrays, where or str(getattr(source, "where", "strategy file"))
    elif isinstance(source, dict):
        arrays, where = source, where or "chain"
    else:
        arrays = {k: getattr(source, k) for k in CHAIN_ARRAYS if hasattr(source, k)}
        where = where or type(source).__name__
    missing = [k for k in CHAIN_ARRAYS if k not in arrays]
    if missing:
        raise StrategyError(f"{where}: the Markov chain lacks {missing[0]!r}")
    out = {k: np.asarray(arrays[k]) for k in CHAIN_ARRAYS}
    ve, ae, cell, bv, ba, P = (out[k] for k in CHAIN_ARRAYS)
    nb = bv.size
    P = np.asarray(P, dtype=np.float64)
    if (ve.ndim != 1 or ae.ndim != 1 or np.any(np.diff(ve) <= 0) or np.any(np.diff(ae) <= 0)
            or not np.all(np.isfinite(ve)) or not np.all(np.isfinite(ae))):
        raise StrategyError(f"{where}: speed_edges_m_s and accel_edges_m_s2 must be finite and strictly increasing")
    if cell.shape != (ve.size + 1, ae.size + 1) or cell.dtype.kind not in "iu" or nb < 1 \
            or cell.min() < 0 or cell.max() >= nb:
        raise StrategyError(f"{where}: cell_bin must be ({ve.size + 1}, {ae.size + 1}) integers indexing the {nb} bins")
    if ba.shape != (nb,) or bv.shape != (nb,) or not np.all(np.isfinite(ba)):
        raise StrategyError(f"{where}: bin_speed_m_s and bin_accel_m_s2 must be {nb} finite values")
    if P.shape != (nb, nb) or not np.all(np.isfinite(P)) or np.any(P < 0) or not np.allclose(P.sum(axis=1), 1.0,
                                                                                             atol=1e-9):
        raise StrategyError(f"{where}: transition must be ({nb}, {nb}) with rows of probabilities summing to 1")
    out["transition"] = P
    out["bin_accel_m_s2"] = np.asarray(ba, dtype=np.float64)
    return out, where


def make(cycle: Any, horizon_steps: int, *, strategy_file: Any = None, **options: Any) -> MarkovPreview:
    """The Markov-chain preview of ``cycle``.

    Parameters
    ----------
    cycle : mhems.cycles.Cycle
        The drive (its present demand at each step).
    horizon_steps : int
        H.
    strategy_file : path, StrategyFile, mapping or chain
        The sdp strategy file (``mhems train --strategy sdp``) whose chain it runs, or the
        chain's arrays (``CHAIN_ARRAYS``) directly.

    Raises
    ------
    StrategyError
        No ``strategy_file``, an unknown option, or a malformed chain.
    StrategyFileError
        A strategy file that cannot be read or is not of kind sdp.
    """
    if options:
        raise StrategyError(f"markov preview: unknown option {sorted(options)[0]!r} (it takes: strategy_file)")
    chain, where = chain_arrays(strategy_file)
    return MarkovPreview(cycle, horizon_steps, chain, where=where)


__all__ = ["CHAIN_ARRAYS", "MarkovPreview", "chain_arrays", "make"]
