"""Rig data of the identification (docs/IDENTIFY.md): the three CSV formats (units in the
column names), their reader (:func:`read_rig_csv`: every problem names the file, the line
and the column) and the fitted keys with their symbols and units.
"""

from __future__ import annotations

import hashlib
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mhems_offline.errors import IdentificationError


#: Columns of each CSV format: (required, optional). Units are in the names.
FORMATS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "engine": (("temp_c", "mu_e"), ("speed_rpm", "torque_nm")),
    "transmission": (("temp_c", "mu_t"), ("speed_kmh",)),
    "thermal": (("time_s", "temp_c"), ()),
}
#: Fitted keys of the ``thermal`` section per fit, and the paper's symbol of each.
KEYS: dict[str, tuple[str, ...]] = {
    "engine": ("fuel_coeff1_per_kk", "fuel_coeff2_per_kk"),
    "transmission": ("cvt_coeff1_per_kk", "cvt_coeff2_per_kk"),
    "thermal": ("heating_coefficient",),
}
SYMBOLS = {"fuel_coeff1_per_kk": "c_e1", "fuel_coeff2_per_kk": "c_e2", "cvt_coeff1_per_kk": "c_t1",
           "cvt_coeff2_per_kk": "c_t2", "heating_coefficient": "c_h"}
UNITS = {"fuel_coeff1_per_kk": "1/kK", "fuel_coeff2_per_kk": "1/kK", "cvt_coeff1_per_kk": "1/kK",
         "cvt_coeff2_per_kk": "1/kK", "heating_coefficient": "-"}
#: Bounds of the fits: c_1 >= 0 and 0 < c_h <= 1 as the parameter loader demands; |c_2| is
#: kept where exp(c_2 d) stays finite over any sensible temperature range.
COEFF2_BOUND_PER_KK = 500.0
HEATING_BOUNDS = (1e-3, 1.0)
#: Thermal fit: scan points (log-spaced over 0.05..1), finite-difference step in c_h, and the
#: half-width of the fine scan around the local fit (relative).
THERMAL_SCAN_POINTS = 25
THERMAL_DIFF_STEP = 0.01
THERMAL_REFINE_REL = 0.04
#: cond(J D^-1) (J with unit columns) above this: the coefficients cannot be told apart.
CONDITION_MAX = 1e6
#: Synthetic CVT rig speeds of the paper's Sec. II.D [km/h].
RIG_SPEEDS_KMH = (30.0, 50.0, 80.0, 120.0)
#: Synthetic engine rig operating points (speed [rpm], torque [N m]): plot labels only.
RIG_OPERATING_POINTS = ((1500.0, 40.0), (2000.0, 60.0), (2500.0, 80.0))


# --- rig data ---------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class RigData:
    """One rig CSV, parsed: every column as floats (NaN for an empty cell).

    Attributes
    ----------
    kind
        ``engine``, ``transmission`` or ``thermal`` (the format, ``FORMATS``).
    path
        The file.
    sha256
        SHA-256 of the file's bytes (recorded in the overlay's provenance).
    columns
        Column name -> values, one per data row.
    lines
        File line (1-based) of each data row, for messages.
    """

    kind: str
    path: Path
    sha256: str
    columns: dict[str, np.ndarray]
    lines: np.ndarray

    def __len__(self) -> int:
        return int(self.lines.size)


def read_rig_csv(path: str | os.PathLike, kind: str) -> RigData:
    """Read and check a rig CSV of format ``kind`` (``FORMATS``).

    The first line that is neither blank nor a ``#`` comment is the header: the required
    columns of the format, optionally its optional ones, in any order, nothing else.
    Every other non-blank, non-comment line is one row of numbers; an empty cell (or
    ``nan``) is a missing value, which the fit drops and reports as non-finite.

    Parameters
    ----------
    path
        The CSV file.
    kind
        ``engine``, ``transmission`` or ``thermal``.

    Returns
    -------
    RigData

    Raises
    ------
    IdentificationError
        Naming the file and the line: unreadable file, wrong or duplicate header columns,
        a row with the wrong number of fields or a cell that is not a number, no data rows,
        a multiplier <= 0, and (thermal) ``time_s`` not strictly increasing.
    """
    if kind not in FORMATS:
        raise IdentificationError(f"unknown rig data format {kind!r}; expected one of {tuple(FORMATS)}")
    path = Path(path)
    required, optional = FORMATS[kind]
    want = ",".join(required) + "".join(f"[,{c}]" for c in optional)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise IdentificationError(f"{path}: cannot read rig data: {exc}") from exc
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise IdentificationError(f"{path}: not UTF-8 text: {exc}") from None
    header: list[str] | None = None
    rows: list[list[float]] = []
    lines: list[int] = []
    for n, line in enumerate(text.splitlines(), start=1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = [p.strip() for p in s.split(",")]
        if header is None:
            header = parts
            dup = sorted({c for c in header if header.count(c) > 1})
            unknown = [c for c in header if c not in required + optional]
            missing = [c for c in required if c not in header]
            if dup or unknown or missing:
                why = (f"duplicate column {dup[0]!r}" if dup else f"unknown column {unknown[0]!r}" if unknown
                       else f"missing column {missing[0]!r}")
                raise IdentificationError(f"{path}:{n}: header must be '{want}' ({kind} rig data): {why}, "
                                          f"got {s!r}")
            continue
        if len(parts) != len(header):
            raise IdentificationError(f"{path}:{n}: expected {len(header)} fields ({','.join(header)}), "
                                      f"got {len(parts)}: {s!r}")
        vals = []
        for name, p in zip(header, parts):
            try:
                vals.append(float(p) if p else math.nan)
            except ValueError:
                raise IdentificationError(f"{path}:{n}: {name}: not a number: {p!r}") from None
        rows.append(vals)
        lines.append(n)
    if header is None:
        raise IdentificationError(f"{path}:1: empty file; header must be '{want}' ({kind} rig data)")
    if not rows:
        raise IdentificationError(f"{path}: no data rows after the header")
    table = np.array(rows, dtype=np.float64).reshape(len(rows), len(header))
    data = RigData(kind, path, hashlib.sha256(raw).hexdigest(),
                   {c: table[:, i].copy() for i, c in enumerate(header)}, np.array(lines))
    if kind in ("engine", "transmission"):
        col = required[1]
        mu = data.columns[col]
        bad = np.flatnonzero(np.isfinite(mu) & (mu <= 0.0))
        if bad.size:
            raise IdentificationError(f"{path}:{data.lines[bad[0]]}: {col}: a multiplier must be > 0, "
                                      f"got {mu[bad[0]]:g}")
    if kind == "thermal":
        t = data.columns["time_s"]
        ok = np.flatnonzero(np.isfinite(t))
        bad = np.flatnonzero(np.diff(t[ok]) <= 0.0)
        if bad.size:
            i = ok[bad[0] + 1]
            raise IdentificationError(f"{path}:{data.lines[i]}: time_s must be strictly increasing, "
                                      f"got {t[i]:g} after {t[ok[bad[0]]]:g}")
    return data
