"""The policy file, format version 3: write, read the members, validate.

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

The reader checks the members and their ``.npy`` headers before it decompresses anything
large (``mhems.npz``); the policy itself (``Policy``, the nearest-grid lookup) is
``mhems.policy.map``.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import io
import json
import os
import zipfile
from pathlib import Path
from typing import Any, BinaryIO, Callable

import numpy as np

from mhems import strict_json
from mhems.atomic import atomic_path
from mhems.errors import PolicyError, short_repr
from mhems.npz import MemberSpec, read_file_bounded, read_member_bounded, read_npz_arrays, read_npz_headers

FORMAT = "mhems-policy"
FORMAT_VERSION = 3
#: uint8 control index that marks "no feasible control" in the optimal-control map
NO_CONTROL = 255
LOOKUPS = ("lookahead", "nearest")
_MEMBERS = ("metadata", "control_map", "control_mode", "control_sigma", "energy_axis_j",
            "mode_prev_axis", "mode_prev_class", "temp_axis_c")
_COST_MEMBERS = ("cost_to_go_delta", "cost_offset_g", "cost_scale_g", "step_speed_m_s", "step_accel_m_s2")
_REQUIRED_META = ("format", "format_version", "setting", "powertrain", "with_theta", "cycle",
                  "cycle_sha256", "cycle_n_steps", "params_sha256", "grids", "solver_version",
                  "created_utc")


def make_metadata(**fields: Any) -> dict[str, Any]:
    """Metadata with the format keys and the creation time filled in."""
    md = {"format": FORMAT, "format_version": FORMAT_VERSION, "lookup": "nearest",
          "created_utc": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")}
    md.update(fields)
    return md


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


def validate(p: Any, where: str) -> None:
    """Check a policy's arrays against each other and its metadata (``Policy`` calls it).

    Raises
    ------
    PolicyError
        Naming ``where`` and the first inconsistency: metadata keys, format version, dtypes,
        ranks, axes, the class and control tables, the map's shape and indices, the
        cost-to-go.
    """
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


def write(p: Any, f: BinaryIO) -> None:
    """Write the policy ``p`` (a ``Policy``) to the open binary file ``f`` in format version 3."""
    arrays = {
        "metadata": np.array(json.dumps(p.metadata, sort_keys=True)),
        "control_map": p.control_map, "control_mode": p.control_mode,
        "control_sigma": p.control_sigma, "energy_axis_j": p.energy_axis_j,
        "mode_prev_axis": p.mode_prev_axis, "mode_prev_class": p.mode_prev_class,
        "temp_axis_c": p.temp_axis_c,
    }
    names = list(_MEMBERS)
    if p.cost_to_go is not None:
        arrays.update(p.cost_to_go.arrays())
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
        if p.cost_to_go is not None:
            q = p.cost_to_go.q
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



def save(p: Any, path: str | os.PathLike) -> tuple[Path, str]:
    """Write the policy ``p`` to ``path`` atomically (``mhems.atomic``: an old policy at
    ``path`` survives a failed write); returns the path and the SHA-256 of the bytes written.

    Raises
    ------
    PolicyError
        If the file cannot be written (naming it).
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as f:
                write(p, f)
            h = hashlib.sha256()
            with open(tmp, "rb") as f:
                for chunk in iter(lambda: f.read(1 << 20), b""):
                    h.update(chunk)
    except OSError as exc:
        raise PolicyError(f"{path}: cannot write policy file: {exc}") from None
    return path, h.hexdigest()


#: Largest metadata member [bytes, declared uncompressed]: a real one is 2-3 kB of JSON
#: (4 bytes per character as a numpy str); a metadata bomb declares gigabytes.
MAX_METADATA_BYTES = 1 << 20
#: Largest small member (an axis, the control table, a per-step row) [bytes]: a grid axis
#: has at most 100 000 points, a cycle at most MAX_CYCLE_SAMPLES steps (1.4 MB as float64).
MAX_SMALL_MEMBER_BYTES = 16 << 20
#: Most steps a policy may declare (``cycle_n_steps``): a cycle's own limit.
MAX_POLICY_STEPS = 172_801  # = mhems.cycles.MAX_CYCLE_SAMPLES (a test holds them equal)
_S = MAX_SMALL_MEMBER_BYTES
#: What each member may hold (checked from the headers before any array data is read).
MEMBER_SPECS = {"metadata": MemberSpec("U", None, (0,), MAX_METADATA_BYTES),
                "control_map": MemberSpec("u", (1,), (3, 4)),
                "control_mode": MemberSpec("u", (1,), (1,), _S), "control_sigma": MemberSpec("f", (8,), (1,), _S),
                "energy_axis_j": MemberSpec("f", (8,), (1,), _S), "mode_prev_axis": MemberSpec("u", (1,), (1,), _S),
                "mode_prev_class": MemberSpec("u", (1,), (1,), _S), "temp_axis_c": MemberSpec("f", (8,), (1,), _S)}
_COST_SPECS = {"cost_to_go_delta": MemberSpec("u", (2,), (4,)), "cost_offset_g": MemberSpec("f", (8,), (1,), _S),
               "cost_scale_g": MemberSpec("f", (8,), (1,), _S), "step_speed_m_s": MemberSpec("f", (8,), (1,), _S),
               "step_accel_m_s2": MemberSpec("f", (8,), (1,), _S)}
_BIG = ("control_map", "cost_to_go_delta")


def max_policy_bytes() -> int:
    """Largest policy (file, and arrays once read) accepted: ``MHEMS_POLICY_MAX_BYTES`` or 1.5 GiB
    (a 3-hour cycle at the default grids is 0.7 GB; NEDC 77 MB)."""
    env = os.environ.get("MHEMS_POLICY_MAX_BYTES")
    try:
        return int(float(env)) if env else 3 << 29
    except ValueError:
        raise PolicyError(f"MHEMS_POLICY_MAX_BYTES: not a number: {env[:40]!r}") from None


def parse_metadata(arr: np.ndarray, where: str) -> dict[str, Any]:
    """The metadata member (a 0-d string array of JSON) as a dict; refuses another format version."""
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
            raw = read_member_bounded(zf, zf.getinfo("metadata.npy"), MAX_METADATA_BYTES)  # never zf.read: a bomb
            if raw is None:
                return
        md = json.loads(str(np.load(io.BytesIO(raw), allow_pickle=False)[()]))
    except Exception:  # noqa: BLE001 - a damaged member is reported by the strict read that follows
        return
    if isinstance(md, dict) and "format" in md and md.get("format_version", FORMAT_VERSION) != FORMAT_VERSION:
        raise PolicyError(f"{where}: policy format version {md['format_version']!r}; this mhems reads "
                          f"version {FORMAT_VERSION} (solve the policy again)")


def read_members(data: bytes, *, where: str = "policy",
                 check_metadata: Callable[[dict[str, Any]], None] | None = None,
                 ) -> tuple[dict[str, np.ndarray], dict[str, Any], str]:
    """The members of policy file bytes, the metadata and the bytes' SHA-256.

    Nothing large is decompressed before it is known to fit: the members and their ``.npy``
    headers are checked first (``mhems.npz``: no unknown or duplicate member, no pickle, the
    declared sizes within ``max_policy_bytes``), then the small members are read, and the
    declared shapes of the map and the cost-to-go are checked against the metadata and the
    axes before those two are read. ``cost_to_go_delta`` is returned decoded (``q``).

    ``check_metadata(md)``, when given, runs on the metadata before the map and the
    cost-to-go are inflated: a policy for another cycle or plant is refused in
    milliseconds, not after seconds of decompression (it raises ``PolicyError``).

    Raises
    ------
    PolicyError
        Naming ``where``: truncated or corrupt, not a policy, another format version, a
        member of another dtype, rank or size.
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
    spec = dict(MEMBER_SPECS, **(_COST_SPECS if names & set(_COST_SPECS) else {}))
    headers = read_npz_headers(data, spec, max_bytes=max_policy_bytes(), where=where, error=PolicyError)
    arrays = read_npz_arrays(data, {n: h for n, h in headers.items() if n not in _BIG}, where=where,
                             error=PolicyError)
    md = parse_metadata(arrays["metadata"], where)
    try:
        n_steps = int(md.get("cycle_n_steps"))
        with_theta = md.get("with_theta")
        if not isinstance(with_theta, bool):  # bool("NaN") / bool(2) would pass as true
            raise TypeError
    except (TypeError, ValueError, OverflowError):
        raise PolicyError(f"{where}: metadata lacks a valid cycle_n_steps / with_theta (true or false)") from None
    if not 1 <= n_steps <= MAX_POLICY_STEPS or isinstance(md.get("cycle_n_steps"), bool) \
            or md.get("cycle_n_steps") != n_steps:  # 8000.5, true, "8000": no step count
        raise PolicyError(f"{where}: metadata cycle_n_steps {short_repr(md.get('cycle_n_steps'))} is not a whole "
                          f"number of steps in 1 .. {MAX_POLICY_STEPS} (mhems.policy.format.MAX_POLICY_STEPS)")
    if check_metadata is not None:
        check_metadata(md)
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
    if "cost_to_go_delta" in arrays:
        arrays["cost_to_go_delta"] = _undelta(arrays["cost_to_go_delta"])  # J_{k+1} quantised, as solved
    return arrays, md, sha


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
    spec = dict(MEMBER_SPECS, **(_COST_SPECS if names & set(_COST_SPECS) else {}))
    headers = read_npz_headers(data, spec, max_bytes=max_policy_bytes(), where=where, error=PolicyError)
    arr = read_npz_arrays(data, {"metadata": headers["metadata"]}, where=where, error=PolicyError)
    return parse_metadata(arr["metadata"], where)


__all__ = ["FORMAT", "FORMAT_VERSION", "LOOKUPS", "MAX_METADATA_BYTES", "MAX_POLICY_STEPS",
           "MAX_SMALL_MEMBER_BYTES", "MEMBER_SPECS", "NO_CONTROL", "make_metadata", "max_policy_bytes",
           "parse_metadata", "read_members", "read_metadata", "save", "validate", "write"]
