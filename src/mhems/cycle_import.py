"""A drive cycle from a GPS log: ``mhems cycles import`` (pure; numpy only).

A GPS log is a CSV with a time column and a speed column among any others: irregular or
10 Hz timestamps, speeds in km/h, mph or m/s, dropouts, a trip that ends mid-road. A cycle
is what :func:`mhems.cycles.parse_cycle_csv` reads: ``time_s,speed_kmh`` at 1 Hz from
t = 0. :func:`import_log` turns one into the other and reports every change it made;
:func:`write_cycle_csv` writes the cycle atomically with its provenance in leading ``#``
comment lines (which the cycle parser skips; the cycle's sha256 hashes only the samples).

>>> from mhems.cycle_import import import_log, write_cycle_csv
>>> cycle, report = import_log("drive.csv")                     # doctest: +SKIP
>>> write_cycle_csv("my_drive.csv", cycle, report)             # doctest: +SKIP

The rules, in the order they apply
----------------------------------
1. **Reading.** UTF-8 text (a byte-order mark is accepted); blank lines and lines starting
   with ``#`` are skipped; the first other line is the header. The delimiter is ``,``, or
   ``;`` or a tab when the header holds no comma.
2. **Columns.** Given by name (``time_col``, ``speed_col``) or detected from the header:
   a name that, lower-cased with every run of non-alphanumerics turned into ``_``, is one of
   :data:`TIME_NAMES` (``time``, ``time_s``, ``timestamp``, ``t``, ``seconds``, ...) or
   ``<speed word>[_<unit>]`` with the speed words of :data:`SPEED_WORDS` (``speed``,
   ``velocity``, ``vel``, ``v``, ``gps_speed``, ``ground_speed``) and the units of
   :data:`UNIT_SUFFIXES` (``kmh``, ``km_h``, ``kph``, ``mph``, ``m_s``, ``mps``), or a bare
   unit (``kmh``, ``kph``, ``mph``, ``mps``). ``Speed (km/h)`` is ``speed_km_h``: km/h. Two
   candidates for one role is an error that lists them.
3. **Speed unit.** ``speed_unit`` (``kmh``, ``mph``, ``m/s``) or the column name's suffix;
   neither, or a suffix that contradicts ``speed_unit``, is an error. 1 mph = 1.609344 km/h
   exactly (international mile), 1 m/s = 3.6 km/h.
4. **Timestamps.** Either every one is a number of seconds (any origin: the log's first
   sample becomes t = 0), or every one is an ISO 8601 date-time as Python's
   ``datetime.fromisoformat`` reads it (``2026-05-01T08:00:00.1Z``,
   ``2026-05-01 08:00:00+02:00``; fractions beyond microseconds are cut). Date-times with an
   offset (``Z``, ``+02:00``) are compared on UTC; without one they are taken as one local
   clock (a daylight-saving jump inside the log would show as a gap or a backward step).
   Mixing the two, or offsets with none, is an error.
5. **Values.** A time or speed that is not a number, NaN or infinite, a negative speed or
   one above :data:`MAX_SPEED_KMH` is an error naming line and column. An empty speed cell
   is a missing sample (a logger without a fix): the row is skipped and counted, and the
   time it leaves empty is a gap like any other. An empty time cell is an error.
6. **Order.** A sample at the same time as the one before, with the same speed, is a
   duplicate: dropped and reported. At the same time with another speed, or at an earlier
   time, is an error naming both lines.
7. **Gaps.** A step between two samples longer than ``max_gap_s`` (default 5 s) is refused:
   the error lists every such gap with its start and length. Shorter dropouts are filled by
   the interpolation below; a step is reported as a filled gap when it is longer than 1 s
   and 1.5 times the log's median step.
8. **Resampling.** Linear interpolation of the speed at whole seconds from the first sample
   (0, 1, 2, ... s up to the last whole second the log covers).
9. **Accelerations.** One forward pass bounds each 1 s step to +``MAX_ACCEL_M_S2`` (4 m/s^2)
   and -``MAX_DECEL_M_S2`` (8 m/s^2): beyond what a car does (a hard emergency stop is ~1 g,
   a sports car's launch ~5 m/s^2 only briefly) and beyond a GPS glitch's worth of
   credibility. Each changed sample is reported (time, before, after).
10. **Ends.** The log's standstill at either end (speed <= :data:`STANDSTILL_KMH`, GPS noise
    at rest) is trimmed to one sample of exactly 0 km/h. A log that starts or ends while
    moving gets a ramp from / to standstill at :data:`RAMP_M_S2` = 1.5 m/s^2 (a comfortable
    start or stop), reported with its length.
11. **Output.** Speeds are rounded to 1e-6 km/h so the CSV is short and reads back to the
    very same samples (the same sha256).
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import math
import os
import re
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np

from mhems import __version__
from mhems.cycles import HEADER, Cycle, parse_cycle_csv
from mhems.errors import CycleError, short_repr
from mhems.textfiles import read_text_file

__all__ = ["DEFAULT_MAX_GAP_S", "MAX_ACCEL_M_S2", "MAX_DECEL_M_S2", "MAX_SPEED_KMH", "RAMP_M_S2",
           "SPEED_UNITS", "STANDSTILL_KMH", "check_output_path", "import_log", "read_provenance",
           "summary_lines", "write_cycle_csv"]

#: km/h per unit of each accepted speed unit (the mile is the international one, exact).
SPEED_UNITS = {"kmh": 1.0, "mph": 1.609344, "m/s": 3.6}
#: Default longest dropout that is interpolated [s].
DEFAULT_MAX_GAP_S = 5.0
#: Bounds of a 1 s step's acceleration [m/s^2]: beyond them a sample is clipped and reported.
MAX_ACCEL_M_S2 = 4.0
MAX_DECEL_M_S2 = 8.0
#: Above this speed a sample is an error, not a fix (no road car of this model goes there).
MAX_SPEED_KMH = 250.0
#: At or below this speed the car is taken as standing (GPS speed noise at rest) [km/h].
STANDSTILL_KMH = 0.5
#: Rate of the ramp added to a log that starts or ends while moving [m/s^2].
RAMP_M_S2 = 1.5
#: Output speeds are rounded to this many decimals of km/h.
SPEED_DECIMALS = 6

TIME_NAMES = ("time", "time_s", "time_sec", "time_secs", "time_seconds", "timestamp", "timestamp_s",
              "t", "t_s", "seconds", "secs", "sec", "elapsed", "elapsed_s", "elapsed_time",
              "datetime", "date_time", "utc", "utc_time", "gps_time")
SPEED_WORDS = ("speed", "velocity", "vel", "v", "gps_speed", "ground_speed")
UNIT_SUFFIXES = {"kmh": "kmh", "km_h": "kmh", "kph": "kmh", "mph": "mph", "m_s": "m/s", "mps": "m/s"}

_SPEED_RE = re.compile(rf"^(?:{'|'.join(SPEED_WORDS)})(?:_({'|'.join(UNIT_SUFFIXES)}))?$")
_BARE_UNITS = {"kmh": "kmh", "kph": "kmh", "mph": "mph", "mps": "m/s"}


def _norm(name: str) -> str:
    """``'Speed (km/h)'`` -> ``'speed_km_h'``: lower case, non-alphanumeric runs -> ``_``."""
    return re.sub(r"[^a-z0-9]+", "_", name.strip().lower()).strip("_")


def _speed_unit_of(name: str) -> tuple[bool, str | None]:
    """(is a speed column name, the unit its suffix says or None)."""
    n = _norm(name)
    if n in _BARE_UNITS:
        return True, _BARE_UNITS[n]
    m = _SPEED_RE.match(n)
    if not m:
        return False, None
    return True, UNIT_SUFFIXES[m.group(1)] if m.group(1) else None


def _pick_column(where: str, header: list[str], given: str | None, role: str, option: str,
                 is_candidate: Any) -> int:
    """Index of the ``role`` column: the one named ``given``, else the only candidate.
    ``where`` is ``"<file>:<header line>"``."""
    listing = ", ".join(repr(h) for h in header)
    if given is not None:
        hits = [i for i, h in enumerate(header) if h.strip() == given.strip()]
        if not hits:
            raise CycleError(f"{where}: no column {given!r} ({option}); the columns are {listing}")
        if len(hits) > 1:
            raise CycleError(f"{where}: {len(hits)} columns are named {given!r} (columns "
                             f"{', '.join(str(i + 1) for i in hits)}); rename one")
        return hits[0]
    hits = [i for i, h in enumerate(header) if is_candidate(h)]
    if len(hits) == 1:
        return hits[0]
    if not hits:
        raise CycleError(f"{where}: no {role} column found among {listing}; name it with {option}")
    found = ", ".join(f"{header[i]!r} (column {i + 1})" for i in hits)
    raise CycleError(f"{where}: {len(hits)} columns could be the {role}: {found}; choose one with {option}")


def _parse_time(text: str) -> tuple[str, float | datetime]:
    """('s', seconds) or ('iso', datetime); raises ValueError."""
    try:
        return "s", float(text)
    except ValueError:
        pass
    if not re.match(r"^\d{4}-?\d{2}-?\d{2}[T ]", text):  # fromisoformat also reads a bare date
        raise ValueError(text)
    return "iso", datetime.fromisoformat(text)


def _sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _r(x: float, nd: int = 4) -> float:
    return round(float(x), nd)


@dataclass(frozen=True)
class _Columns:
    """Where the time and the speed are in a log, and the speed's unit."""

    header_no: int        # line number of the header
    delim: str
    header: list[str]
    ti: int               # time column index
    si: int               # speed column index
    unit: str             # a key of SPEED_UNITS


@dataclass(frozen=True)
class _Samples:
    """The log's samples in file order, duplicates dropped."""

    t_log_s: np.ndarray   # seconds from the first sample
    v_kmh: np.ndarray
    line_of: list[int]    # file line of each sample
    rows: int             # data rows read (with duplicates and rows without a speed)
    no_speed: list[int]   # lines of rows with an empty speed cell
    duplicates: list[int]
    time_format: str      # "seconds" or "iso8601"


def _read_columns(path: Path, lines: list[str], time_col: str | None, speed_col: str | None,
                  speed_unit: str | None) -> _Columns:
    head_at = next((i for i, ln in enumerate(lines) if ln.strip() and not ln.lstrip().startswith("#")), None)
    if head_at is None:
        raise CycleError(f"{path}:1: empty GPS log: no header line")
    head_line = lines[head_at]
    delim = "," if "," in head_line else ";" if ";" in head_line else "\t" if "\t" in head_line else ","
    header = next(csv.reader([head_line], delimiter=delim))
    header_no = head_at + 1
    at = f"{path}:{header_no}"
    ti = _pick_column(at, header, time_col, "time", "--time-col", lambda h: _norm(h) in TIME_NAMES)
    si = _pick_column(at, header, speed_col, "speed", "--speed-col", lambda h: _speed_unit_of(h)[0])
    if ti == si:
        raise CycleError(f"{at}: time and speed are the same column {header[ti]!r}")
    suffix_unit = _speed_unit_of(header[si])[1]
    if speed_unit is None:
        if suffix_unit is None:
            raise CycleError(f"{at}: column {si + 1} {header[si]!r}: cannot tell the speed unit "
                             f"from the name; give --speed-unit {'|'.join(SPEED_UNITS)}")
        unit = suffix_unit
    else:
        if suffix_unit is not None and suffix_unit != speed_unit:
            raise CycleError(f"{at}: column {si + 1} {header[si]!r} says {suffix_unit}, but the "
                             f"speed unit given is {speed_unit}; fix the header or the option")
        unit = speed_unit
    return _Columns(header_no, delim, header, ti, si, unit)


def _read_samples(path: Path, lines: list[str], c: _Columns) -> _Samples:
    header, ti, si = c.header, c.ti, c.si
    to_kmh = SPEED_UNITS[c.unit]

    def where(line_no: int, col: int) -> str:
        return f"{path}:{line_no}: column {col + 1} {header[col]!r}"

    reader = csv.reader(io.StringIO("\n".join(lines[c.header_no:])), delimiter=c.delim)
    kind: str | None = None     # "s" or "iso", fixed by the first row
    aware: bool | None = None   # ISO: with an offset or without, fixed by the first row
    t_raw: list[Any] = []       # floats or datetimes
    v_kmh: list[float] = []
    line_of: list[int] = []
    rows = 0
    no_speed: list[int] = []
    duplicates: list[int] = []
    for row in reader:
        n = c.header_no + reader.line_num
        if not row or (len(row) == 1 and not row[0].strip()) or row[0].lstrip().startswith("#"):
            continue
        rows += 1
        if len(row) <= max(ti, si):
            raise CycleError(f"{path}:{n}: {len(row)} column(s), the header has {len(header)}: "
                             f"{short_repr(c.delim.join(row))}")
        ts, vs = row[ti].strip(), row[si].strip()
        if not ts:
            raise CycleError(f"{where(n, ti)}: empty time")
        try:
            k, t = _parse_time(ts)
        except ValueError:
            raise CycleError(f"{where(n, ti)}: not a time (seconds or ISO 8601 date-time): "
                             f"{short_repr(ts)}") from None
        if kind is None:
            kind = k
        elif k != kind:
            raise CycleError(f"{where(n, ti)}: {short_repr(ts)} is "
                             f"{'a number of seconds' if k == 's' else 'a date-time'}, but the log's first "
                             f"time is {'a number of seconds' if kind == 's' else 'a date-time'}")
        if isinstance(t, float):
            if not math.isfinite(t):
                raise CycleError(f"{where(n, ti)}: time must be finite, got {short_repr(ts)}")
        else:
            has_tz = t.tzinfo is not None
            if aware is None:
                aware = has_tz
            elif has_tz != aware:
                raise CycleError(f"{where(n, ti)}: {short_repr(ts)} {'has' if has_tz else 'has no'} UTC "
                                 f"offset, unlike the log's first time")
        if not vs:
            no_speed.append(n)
            continue
        try:
            v = float(vs)
        except ValueError:
            raise CycleError(f"{where(n, si)}: not a number: {short_repr(vs)}") from None
        if not math.isfinite(v):
            raise CycleError(f"{where(n, si)}: speed must be finite, got {short_repr(vs)}")
        if v < 0.0:
            raise CycleError(f"{where(n, si)}: speed must be >= 0, got {short_repr(vs)}")
        v *= to_kmh
        if v > MAX_SPEED_KMH:
            raise CycleError(f"{where(n, si)}: speed {v:.1f} km/h is above {MAX_SPEED_KMH:g} km/h: "
                             f"not a road drive (wrong --speed-unit?)")
        if t_raw:
            dt = t - t_raw[-1] if isinstance(t, float) else (t - t_raw[-1]).total_seconds()
            if dt < 0.0:
                raise CycleError(f"{where(n, ti)}: time goes backwards: {short_repr(ts)} after the time of "
                                 f"line {line_of[-1]}")
            if dt == 0.0:
                if v == v_kmh[-1]:
                    duplicates.append(n)
                    continue
                raise CycleError(f"{where(n, ti)}: two speeds at the same time {short_repr(ts)} (lines "
                                 f"{line_of[-1]} and {n}): {v_kmh[-1] / to_kmh:g} and {v / to_kmh:g}")
        t_raw.append(t)
        v_kmh.append(v)
        line_of.append(n)
    if rows == 0:
        raise CycleError(f"{path}:{c.header_no + 1}: GPS log has a header but no data rows")
    if len(t_raw) < 2:
        raise CycleError(f"{path}: GPS log has {len(t_raw)} sample(s) with a speed; at least 2 are needed")
    if kind == "s":
        t_abs = np.array(t_raw, dtype=np.float64)
        t_log = t_abs - t_abs[0]
    else:
        t_log = np.array([(t - t_raw[0]).total_seconds() for t in t_raw])
    return _Samples(t_log, np.array(v_kmh, dtype=np.float64), line_of, rows, no_speed, duplicates,
                    "seconds" if kind == "s" else "iso8601")


def _gaps(path: Path, s: _Samples, max_gap_s: float) -> list[dict[str, Any]]:
    """The filled gaps; every gap longer than ``max_gap_s`` refused in one error."""
    t = s.t_log_s
    dts = np.diff(t)
    too_long = np.flatnonzero(dts > max_gap_s)
    if too_long.size:
        listed = "; ".join(f"at {t[i]:.3f} s for {dts[i]:.3f} s (lines {s.line_of[i]}-{s.line_of[i + 1]})"
                           for i in too_long)
        raise CycleError(f"{path}: {too_long.size} gap(s) longer than {max_gap_s:g} s (--max-gap-s), "
                         f"seconds from the first sample: {listed}")
    if t[-1] < 1.0:
        raise CycleError(f"{path}: GPS log covers {t[-1]:g} s; at least 1 s is needed")
    # a step is a dropout when it is longer than the 1 s output step and than the logger's own
    # step with its jitter (1.5 x the median): a 10 Hz log's 0.15 s step is not a gap
    gap_floor_s = max(1.0, 1.5 * float(np.median(dts)))
    return [{"start_s": _r(t[i], 3), "length_s": _r(dts[i], 3), "line": s.line_of[i + 1]}
            for i in np.flatnonzero(dts > gap_floor_s)]


def _clip_accelerations(v: np.ndarray) -> list[tuple[int, float, float, float]]:
    """Bound each 1 s step of ``v`` [km/h] in place (one forward pass, so a clipped sample
    bounds the next); returns (index, before, after, the acceleration before [m/s^2])."""
    up_kmh, down_kmh = MAX_ACCEL_M_S2 * 3.6, MAX_DECEL_M_S2 * 3.6  # per 1 s step
    fixes: list[tuple[int, float, float, float]] = []
    for k in range(1, v.size):
        lo, hi = v[k - 1] - down_kmh, v[k - 1] + up_kmh
        if v[k] > hi or v[k] < lo:
            before = float(v[k])
            v[k] = min(max(v[k], lo), hi)
            fixes.append((k, before, float(v[k]), (before - float(v[k - 1])) / 3.6))
    return fixes


def _to_standstill(path: Path, v: np.ndarray) -> tuple[np.ndarray, dict[str, dict[str, Any]], int, int, int]:
    """Both ends brought to one standing sample (trimmed) or ramped to it.

    Returns the speeds, the trims report, and (first, last, shift): the indices of ``v``
    kept, and the offset that turns an index of ``v`` into a time of the result."""
    moving = np.flatnonzero(v > STANDSTILL_KMH)
    if moving.size == 0:
        raise CycleError(f"{path}: the speed never exceeds {STANDSTILL_KMH:g} km/h: no drive to import")
    first, last = int(moving[0]), int(moving[-1])
    ramp_kmh = RAMP_M_S2 * 3.6  # per 1 s step
    trims: dict[str, dict[str, Any]] = {}
    if first > 0:   # keep one standing sample before the move
        lead = np.zeros(1)
        trims["start"] = {"kind": "trimmed", "seconds": float(first - 1), "speed_kmh": 0.0}
    else:
        n_up = math.ceil(v[0] / ramp_kmh - 1e-9)
        lead = np.maximum(v[0] - ramp_kmh * np.arange(n_up, 0, -1), 0.0)
        trims["start"] = {"kind": "ramp", "seconds": float(n_up), "speed_kmh": _r(v[0])}
    if last < v.size - 1:
        tail = np.zeros(1)
        trims["end"] = {"kind": "trimmed", "seconds": float(v.size - 2 - last), "speed_kmh": 0.0}
    else:
        n_dn = math.ceil(v[-1] / ramp_kmh - 1e-9)
        tail = np.maximum(v[-1] - ramp_kmh * np.arange(1, n_dn + 1), 0.0)
        trims["end"] = {"kind": "ramp", "seconds": float(n_dn), "speed_kmh": _r(v[-1])}
    for end in ("start", "end"):
        if trims[end]["kind"] == "trimmed" and trims[end]["seconds"] == 0.0:
            trims[end] = {"kind": "none", "seconds": 0.0, "speed_kmh": 0.0}
    speed = np.round(np.concatenate([lead, v[first:last + 1], tail]), SPEED_DECIMALS)
    speed[0] = speed[-1] = 0.0  # the ends stand still exactly (a 0.3 km/h rest reads as 0)
    return speed, trims, max(first - 1, 0), last, lead.size - first


def import_log(path: str | os.PathLike[str], *, time_col: str | None = None, speed_col: str | None = None,
               speed_unit: str | None = None, max_gap_s: float = DEFAULT_MAX_GAP_S,
               name: str | None = None) -> tuple[Cycle, dict[str, Any]]:
    """Make a 1 Hz cycle from a GPS log (the rules are in the module's docstring).

    Parameters
    ----------
    path
        The log, a CSV file.
    time_col, speed_col
        Header names of the time and speed columns; detected when None.
    speed_unit
        ``"kmh"``, ``"mph"`` or ``"m/s"``; taken from the speed column's name when None.
    max_gap_s
        Longest step between two samples that is interpolated [s]; a longer one is refused.
    name
        The cycle's name (default: the log's file stem).

    Returns
    -------
    cycle : Cycle
        The cycle, speeds rounded to 1e-6 km/h; ``cycle.path`` is the log's path.
    report : dict
        ``source``, ``source_sha256``, ``options``, ``samples_in`` (data rows),
        ``samples_used``, ``samples_out``, ``duration_s``, ``distance_km``, ``sha256`` (the
        cycle's), ``rows_without_speed`` (lines), ``duplicates_dropped`` (lines),
        ``gaps_filled`` (``start_s``, ``length_s``, ``line`` of the sample after it), ``fixes`` (``time_s`` in the
        cycle, ``log_time_s``, ``before_kmh``, ``after_kmh``, ``accel_m_s2``) and ``trims``
        (``start``/``end``: ``kind`` "none"|"trimmed"|"ramp", ``seconds``, ``speed_kmh``).
        Every time is in seconds from the log's first sample unless named ``time_s``.

    Raises
    ------
    CycleError
        Naming the file and, where it applies, the line and column: unreadable, not UTF-8,
        empty, no or ambiguous column, unknown or contradicting unit, a bad value, time
        going backwards, gaps longer than ``max_gap_s`` (every one), a log too short or
        that never moves.
    """
    path = Path(path)
    if speed_unit is not None and speed_unit not in SPEED_UNITS:
        raise CycleError(f"speed unit must be one of {', '.join(SPEED_UNITS)}, got {short_repr(speed_unit)}")
    if not (isinstance(max_gap_s, (int, float)) and math.isfinite(max_gap_s) and max_gap_s >= 1.0):
        # below 1 s every 1 Hz log would be refused: the option would only ever break
        raise CycleError(f"max gap must be a finite number >= 1 s, got {short_repr(max_gap_s)}")
    lines = read_text_file(path, what="GPS log", error=CycleError).splitlines()
    cols = _read_columns(path, lines, time_col, speed_col, speed_unit)
    samples = _read_samples(path, lines, cols)
    gaps_filled = _gaps(path, samples, max_gap_s)
    t = samples.t_log_s
    grid = np.arange(0.0, math.floor(t[-1] + 1e-9) + 1.0)   # whole seconds from the first sample
    v = np.interp(grid, t, samples.v_kmh)
    raw_fixes = _clip_accelerations(v)
    speed, trims, kept_from, kept_to, shift = _to_standstill(path, v)
    # a fix inside a trimmed end (a clipped fall to standstill) has no time in the cycle: None
    fixes = [{"time_s": float(k + shift) if kept_from <= k <= kept_to else None, "log_time_s": float(k),
              "before_kmh": _r(b), "after_kmh": _r(a), "accel_m_s2": _r(acc, 3)} for k, b, a, acc in raw_fixes]

    cycle = Cycle(name or path.stem, str(path), np.arange(float(speed.size)), speed)
    report: dict[str, Any] = {
        "tool": f"mhems cycles import (mhems {__version__})",
        "source": path.name,
        "source_sha256": _sha256_file(path),
        "options": {"time_col": cols.header[cols.ti], "speed_col": cols.header[cols.si], "speed_unit": cols.unit,
                    "time_format": samples.time_format, "max_gap_s": float(max_gap_s),
                    "max_accel_m_s2": MAX_ACCEL_M_S2, "max_decel_m_s2": MAX_DECEL_M_S2,
                    "max_speed_kmh": MAX_SPEED_KMH, "standstill_kmh": STANDSTILL_KMH, "ramp_m_s2": RAMP_M_S2},
        "samples_in": samples.rows,
        "samples_used": int(t.size),
        "samples_out": int(speed.size),
        "duration_s": cycle.duration_s,
        "distance_km": round(cycle.distance_km, 4),
        "sha256": cycle.sha256,
        "rows_without_speed": samples.no_speed,
        "duplicates_dropped": samples.duplicates,
        "gaps_filled": gaps_filled,
        "fixes": fixes,
        "trims": trims,
    }
    return cycle, report


#: Keys of the report written as provenance comments, in this order.
_PROVENANCE_KEYS = ("tool", "source", "source_sha256", "options", "samples_in", "samples_used", "samples_out",
                    "duration_s", "distance_km", "sha256", "rows_without_speed", "duplicates_dropped",
                    "gaps_filled", "fixes", "trims")


def check_output_path(source: str | os.PathLike[str], out: str | os.PathLike[str], *, force: bool) -> None:
    """The project's output rule (``mhems.outputs.check_output``: never the input itself, by
    path or inode, never through a symbolic link, never a directory, a parent that can be
    made) and, stricter, an existing file is replaced only with ``force``: a cycle file is
    the user's data, even when it looks like one this command writes.

    Raises
    ------
    OutputError
        Naming ``out`` and why.
    """
    from mhems.errors import OutputError
    from mhems.outputs import check_output

    dst = check_output(out, kind="csv", inputs=(source,), force=force, header="time_s,speed_kmh")
    if dst.is_file() and not dst.is_symlink() and not force:
        raise OutputError(f"{dst}: exists; give --force to replace it")


def write_cycle_csv(path: str | os.PathLike[str], cycle: Cycle, provenance: dict[str, Any] | None = None) -> Cycle:
    """Write ``cycle`` as a cycle CSV atomically, ``provenance`` first as ``# key: <JSON>`` lines.

    The CSV is what :func:`mhems.cycles.parse_cycle_csv` reads; the file is read back and
    must give the same samples (sha256).

    Returns
    -------
    Cycle
        The cycle as read back from ``path`` (named by its stem).

    Raises
    ------
    CycleError
        If the directory is missing or not writable (nothing is written), or the speeds
        are not finite and >= 0 or the times not 0, 1, 2, ... s.
    RuntimeError
        If the file does not read back to the same samples (a bug, never bad input).
    """
    from mhems.atomic import atomic_open

    path = Path(path)
    t, v = np.asarray(cycle.time_s, dtype=np.float64), np.asarray(cycle.speed_kmh, dtype=np.float64)
    if t.size < 2 or not np.array_equal(t, np.arange(float(t.size))):
        raise CycleError(f"{path}: cycle {cycle.name!r} is not 1 Hz from t = 0 with at least 2 samples")
    if not (np.all(np.isfinite(v)) and np.all(v >= 0.0)):
        raise CycleError(f"{path}: cycle {cycle.name!r} has a non-finite or negative speed")
    out: list[str] = []
    for key in (_PROVENANCE_KEYS if provenance else ()):
        if key in provenance:  # type: ignore[operator]
            out.append(f"# {key}: {json.dumps(provenance[key], sort_keys=False)}")  # type: ignore[index]
    out.append(",".join(HEADER))
    # repr of a Python float reads back to the same float: the same sha256
    out.extend(f"{int(ti)},{vi!r}" for ti, vi in zip(t.tolist(), v.tolist()))
    try:
        with atomic_open(path, "w", newline="\n") as f:
            f.write("\n".join(out) + "\n")
    except OSError as exc:
        raise CycleError(f"{path}: cannot write the cycle: {exc.strerror or exc}") from None
    back = parse_cycle_csv(path)
    if back.sha256 != cycle.sha256:
        raise RuntimeError(f"{path}: the CSV round trip changed the samples of {cycle.name!r}")
    return back


def read_provenance(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The ``# key: <JSON>`` lines before a cycle CSV's header, as a dict (empty if none).

    Raises
    ------
    CycleError
        If the file is unreadable or a provenance line is not ``# key: <JSON>``.
    """
    path = Path(path)
    prov: dict[str, Any] = {}
    for n, line in enumerate(read_text_file(path, what="cycle", error=CycleError).splitlines(), start=1):
        if not line.startswith("#"):
            break
        m = re.match(r"^#\s*([A-Za-z0-9_]+):\s?(.*)$", line)
        try:
            if not m:
                raise ValueError(line)
            prov[m.group(1)] = json.loads(m.group(2))
        except ValueError:
            raise CycleError(f"{path}:{n}: not a provenance line '# key: <JSON>': {short_repr(line)}") from None
    return prov


def summary_lines(out: str | os.PathLike[str], report: dict[str, Any], *, max_listed: int = 10) -> list[str]:
    """The text summary ``mhems cycles import`` prints: one line per kind of change, each
    fix and gap listed up to ``max_listed`` (``--json`` lists all)."""
    o = report["options"]

    def listed(items: list[str]) -> str:
        more = len(items) - max_listed
        return "; ".join(items[:max_listed]) + (f"; ... {more} more (--json lists all)" if more > 0 else "")

    def end(which: str) -> str:
        tr = report["trims"][which]
        if tr["kind"] == "trimmed":
            return f"{tr['seconds']:g} s of standstill trimmed"
        if tr["kind"] == "ramp":
            return (f"ramp {'from' if which == 'start' else 'to'} standstill added, {tr['seconds']:g} s at "
                    f"{o['ramp_m_s2']:g} m/s2 ({'log starts' if which == 'start' else 'log ends'} at "
                    f"{tr['speed_kmh']:g} km/h)")
        return "at standstill"

    gaps = [f"at {g['start_s']:g} s for {g['length_s']:g} s" for g in report["gaps_filled"]]
    fixes = [f"{'t=%g s' % f['time_s'] if f['time_s'] is not None else 'trimmed end'} (log {f['log_time_s']:g} s) "
             f"{f['before_kmh']:g} -> {f['after_kmh']:g} km/h ({f['accel_m_s2']:+g} m/s2)"
             for f in report["fixes"]]
    lines = [
        f"imported {report['source']} -> {out}: {report['duration_s']:g} s, {report['distance_km']:.3f} km, "
        f"{report['samples_in']} samples in, {report['samples_out']} out (1 Hz)",
        f"  time {o['time_col']!r} ({o['time_format']}), speed {o['speed_col']!r} ({o['speed_unit']})",
        f"  gaps filled (<= {o['max_gap_s']:g} s): {len(gaps)}" + (f": {listed(gaps)}" if gaps else ""),
        f"  duplicates dropped: {len(report['duplicates_dropped'])}, rows without speed: "
        f"{len(report['rows_without_speed'])}",
        f"  accelerations clipped to +{o['max_accel_m_s2']:g}/-{o['max_decel_m_s2']:g} m/s2: {len(fixes)}"
        + (f": {listed(fixes)}" if fixes else ""),
        f"  start: {end('start')}; end: {end('end')}",
        f"  cycle sha256 {report['sha256'][:12]}, provenance in the file's '#' lines",
    ]
    return lines
