"""Strategy files: the trained data of a causal EMS (``sdp``, ``ecms``), versioned and hashed.

A causal strategy (``mhems.strategies.sdp``, ``mhems.strategies.ecms``) is trained offline
(``mhems train``, ``mhems_offline.causal``) on a set of cycles and then runs on any cycle.
What it runs from is one file, in the same spirit as the DP policy files
(``mhems.policy``): a ZIP archive in numpy ``.npz`` layout, read with the safe reader
``mhems.npz`` (no pickle, sizes checked before anything is inflated), with a JSON metadata
member that lets a loader refuse what it cannot run.

Format ``mhems-strategy``, version 1
------------------------------------
Members: ``metadata`` (0-d str, JSON) and the arrays of the kind (``ARRAYS[kind]``: name ->
(dtype kind, item size, rank)); every member is required, no other member is accepted.

Metadata keys (``REQUIRED_META``): ``format`` ("mhems-strategy"), ``format_version`` (1),
``kind`` ("sdp" or "ecms"), ``powertrain``, ``params_sha256`` (the plant parameters it was
trained for: ``PlantParams.sha256``), ``params_source``, ``with_theta``, ``training_cycles``
(``[{"name", "sha256", "n_steps"}, ...]``), ``setting`` (trained on), ``options`` (the
training options), ``created_utc``; the kind adds its own (``bins``, ``grids``,
``iterations``, ... for sdp; ``lambda`` for ecms).

A loader refuses, with a ``StrategyFileError`` naming the file and the mismatch: a missing,
truncated or corrupt file, another format or version, another kind than asked for, another
powertrain, another parameter hash, arrays of the wrong dtype or shape.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import io
import json
import os
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from mhems import strict_json
from mhems.errors import StrategyFileError
from mhems.npz import MemberSpec, read_file_bounded, read_member_bounded, read_npz_arrays, read_npz_headers

FORMAT = "mhems-strategy"
FORMAT_VERSION = 1
KINDS = ("sdp", "ecms")
REQUIRED_META = ("format", "format_version", "kind", "powertrain", "params_sha256", "with_theta",
                 "training_cycles", "setting", "options", "created_utc")
#: Largest strategy file accepted [bytes] (an sdp file at fine grids is a few MB).
MAX_BYTES = 256 << 20

#: name -> MemberSpec of each kind's arrays.
ARRAYS: dict[str, dict[str, MemberSpec]] = {
    "sdp": {
        "speed_edges_m_s": MemberSpec("f", (8,), (1,)),      # (n_v - 1,) cell edges of v
        "accel_edges_m_s2": MemberSpec("f", (8,), (1,)),     # (n_a - 1,) cell edges of a
        "cell_bin": MemberSpec("i", (8,), (2,)),             # (n_v, n_a) bin of each cell (nearest occupied)
        "bin_speed_m_s": MemberSpec("f", (8,), (1,)),        # (n_bins,) representative v of each bin
        "bin_accel_m_s2": MemberSpec("f", (8,), (1,)),       # (n_bins,) representative a
        "transition": MemberSpec("f", (8,), (2,)),           # (n_bins, n_bins) Markov chain P_ij
        "energy_axis_j": MemberSpec("f", (8,), (1,)),
        "temp_axis_c": MemberSpec("f", (8,), (1,)),
        "mode_prev_axis": MemberSpec("iu", (1, 2, 4, 8), (1,)),
        "mode_prev_class": MemberSpec("iu", (1, 2, 4, 8), (1,)),
        "control_mode": MemberSpec("iu", (1, 2, 4, 8), (1,)),
        "control_sigma": MemberSpec("f", (8,), (1,)),
        "cost_q": MemberSpec("u", (2,), (4,)),               # (n_bins, n_E, n_class, n_theta) gamma*Jexp_i
        "cost_offset_g": MemberSpec("f", (8,), (1,)),        # (n_bins,)
        "cost_scale_g": MemberSpec("f", (8,), (1,)),         # (n_bins,)
    },
    "ecms": {
        "band_edges_c": MemberSpec("f", (8,), (1,)),         # (n_band - 1,) temperature band edges
        "band_lambda_g_per_j": MemberSpec("f", (8,), (1,)),  # (n_band,) equivalence factor s0 per band
        "reserve_speed_edges_m_s": MemberSpec("f", (8,), (1,)),   # (n_rv - 1,) speed cells of the stop reserve
        "reserve_accel_edges_m_s2": MemberSpec("f", (8,), (1,)),  # (n_ra - 1,) acceleration cells
        "reserve_table_j": MemberSpec("f", (8,), (2,)),      # (n_rv, n_ra) rotor energy an engine stop needs
        "control_mode": MemberSpec("iu", (1, 2, 4, 8), (1,)),
        "control_sigma": MemberSpec("f", (8,), (1,)),
    },
}


class StrategyFile:
    """The metadata and arrays of one strategy file (validated on construction).

    Parameters
    ----------
    metadata : dict
        See the module docstring.
    arrays : dict of str to ndarray
        Exactly the members of ``ARRAYS[metadata["kind"]]``.
    sha256 : str, optional
        SHA-256 of the file's bytes (set by ``load`` and ``save``).
    where : str
        Named in error messages (the file path).

    Raises
    ------
    StrategyFileError
        Metadata or arrays that do not fit the format.
    """

    def __init__(self, metadata: dict[str, Any], arrays: dict[str, np.ndarray], sha256: str | None = None, *,
                 where: str = "strategy file"):
        self.metadata = dict(metadata)
        self.arrays = {k: np.asarray(v) for k, v in arrays.items()}
        self.sha256 = sha256
        self.where = where
        _validate(self, where)

    @property
    def kind(self) -> str:
        return str(self.metadata["kind"])

    @property
    def with_theta(self) -> bool:
        return bool(self.metadata["with_theta"])

    def check(self, *, kind: str | None = None, powertrain: str | None = None,
              params_sha256: str | None = None, where: str | None = None) -> None:
        """Refuse a file trained for another kind, powertrain or parameter set.

        Raises
        ------
        StrategyFileError
            Naming the file and both values.
        """
        w = where or self.where
        md = self.metadata
        if kind is not None and md["kind"] != kind:
            raise StrategyFileError(f"{w}: strategy file of kind {md['kind']!r}, expected {kind!r}")
        if powertrain is not None and md["powertrain"] != powertrain:
            raise StrategyFileError(f"{w}: trained for the {md['powertrain']} powertrain, the run is {powertrain}")
        if params_sha256 is not None and md["params_sha256"] != params_sha256:
            raise StrategyFileError(f"{w}: trained for parameters {str(md['params_sha256'])[:12]}, the run uses "
                                    f"{params_sha256[:12]} (train it again for these parameters)")

    def to_bytes(self) -> bytes:
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=6) as zf:
            for name, arr in [("metadata", np.array(json.dumps(self.metadata, sort_keys=True)))] + sorted(
                    self.arrays.items()):
                b = io.BytesIO()
                np.lib.format.write_array(b, arr if arr.ndim == 0 else np.ascontiguousarray(arr), allow_pickle=False)
                zf.writestr(f"{name}.npy", b.getvalue())
        return buf.getvalue()

    def save(self, path: str | os.PathLike) -> Path:
        """Write atomically (temp file + rename); sets ``sha256``.

        Raises
        ------
        StrategyFileError
            If the file cannot be written.
        """
        from mhems.atomic import atomic_path

        path = Path(path)
        data = self.to_bytes()
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            with atomic_path(path, fsync=False) as tmp:
                tmp.write_bytes(data)
        except OSError as exc:
            raise StrategyFileError(f"{path}: cannot write strategy file: {exc}") from None
        self.sha256 = hashlib.sha256(data).hexdigest()
        self.where = str(path)
        return path


def make_metadata(kind: str, **fields: Any) -> dict[str, Any]:
    """Metadata with the format keys and the creation time filled in."""
    md = {"format": FORMAT, "format_version": FORMAT_VERSION, "kind": kind,
          "created_utc": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")}
    md.update(fields)
    return md


def _validate(sf: StrategyFile, where: str) -> None:
    md = sf.metadata
    if md.get("format") != FORMAT:
        raise StrategyFileError(f"{where}: not an mhems strategy file (format {md.get('format')!r})")
    if md.get("format_version") != FORMAT_VERSION:
        raise StrategyFileError(f"{where}: strategy format version {md.get('format_version')!r}; this mhems reads "
                                f"version {FORMAT_VERSION} (train it again)")
    missing = [k for k in REQUIRED_META if k not in md]
    if missing:
        raise StrategyFileError(f"{where}: metadata lacks key {missing[0]!r}")
    if not isinstance(md["with_theta"], bool):  # bool(NaN) would pass as true
        raise StrategyFileError(f"{where}: metadata with_theta must be true or false, got {md['with_theta']!r:.40}")
    if md["kind"] not in KINDS:
        raise StrategyFileError(f"{where}: unknown strategy kind {md['kind']!r}; known: {', '.join(KINDS)}")
    spec = ARRAYS[md["kind"]]
    if set(sf.arrays) != set(spec):
        extra = sorted(set(sf.arrays) - set(spec))
        miss = sorted(set(spec) - set(sf.arrays))
        raise StrategyFileError(f"{where}: {'member ' + miss[0] + ' missing' if miss else 'unexpected member ' + extra[0]}")
    for name, ms in spec.items():
        a = sf.arrays[name]
        if a.dtype.kind not in ms.kinds or a.ndim not in ms.ndims or (ms.itemsizes and a.itemsize not in ms.itemsizes):
            raise StrategyFileError(f"{where}: member {name} is {a.dtype} with {a.ndim} axes")
        if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
            raise StrategyFileError(f"{where}: member {name} holds non-finite values")
    a = sf.arrays
    cm = a["control_mode"]
    if cm.size < 1 or not set(cm.tolist()) <= {1, 2, 3} or a["control_sigma"].shape != cm.shape:
        raise StrategyFileError(f"{where}: control table must be modes 1..3 with one sigma each")
    if not np.all((a["control_sigma"] >= 0) & (a["control_sigma"] <= 1)):
        raise StrategyFileError(f"{where}: control_sigma values must lie in [0, 1]")
    if md["kind"] == "sdp":
        nb = a["bin_speed_m_s"].size
        n_e, n_t = a["energy_axis_j"].size, a["temp_axis_c"].size
        n_cls = int(a["mode_prev_class"].max()) + 1 if a["mode_prev_class"].size else 0
        want = {"bin_accel_m_s2": (nb,), "transition": (nb, nb), "cost_offset_g": (nb,), "cost_scale_g": (nb,),
                "cost_q": (nb, n_e, n_cls, n_t), "cell_bin": (a["speed_edges_m_s"].size + 1,
                                                             a["accel_edges_m_s2"].size + 1),
                "mode_prev_class": a["mode_prev_axis"].shape}
        for name, shape in want.items():
            if a[name].shape != shape:
                raise StrategyFileError(f"{where}: member {name} has shape {a[name].shape}, expected {shape}")
        cb = a["cell_bin"]
        if nb < 1 or cb.min() < 0 or cb.max() >= nb:
            raise StrategyFileError(f"{where}: cell_bin must index the {nb} bins")
        for name in ("speed_edges_m_s", "accel_edges_m_s2", "energy_axis_j", "temp_axis_c"):
            if np.any(np.diff(a[name]) <= 0):
                raise StrategyFileError(f"{where}: {name} must be strictly increasing")
        if not md["with_theta"] and n_t != 1:
            raise StrategyFileError(f"{where}: with_theta false needs a one-point temperature axis, got {n_t}")
    else:
        nb = a["band_lambda_g_per_j"].size
        if nb < 1 or a["band_edges_c"].shape != (nb - 1,) or np.any(np.diff(a["band_edges_c"]) <= 0):
            raise StrategyFileError(f"{where}: band_edges_c must be {nb - 1} increasing edges of the {nb} bands")
        rv, ra, rt = a["reserve_speed_edges_m_s"], a["reserve_accel_edges_m_s2"], a["reserve_table_j"]
        if (rt.shape != (rv.size + 1, ra.size + 1) or np.any(np.diff(rv) <= 0) or np.any(np.diff(ra) <= 0)
                or np.any(rt < 0)):
            raise StrategyFileError(f"{where}: reserve_table_j must hold ({rv.size + 1}, {ra.size + 1}) values >= 0 "
                                    f"for the (v, a) cells of reserve_speed_edges_m_s, reserve_accel_edges_m_s2")


def strategy_from_bytes(data: bytes, *, where: str = "strategy file") -> StrategyFile:
    """Parse and validate strategy-file bytes (see ``load_strategy_file``)."""
    sha = hashlib.sha256(data).hexdigest()
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as zf:
            names = {n[:-4] for n in zf.namelist() if n.endswith(".npy")}
            if "metadata" not in names:
                raise StrategyFileError(f"{where}: not a strategy file (member 'metadata' missing)")
            info = zf.getinfo("metadata.npy")
            # bounded: a member that declares a small size may inflate to far more (zf.read
            # would inflate it whole before cutting it to the declared size)
            raw = read_member_bounded(zf, info, 1 << 20)
            if raw is None:
                raise StrategyFileError(f"{where}: metadata of {info.file_size} bytes is too large")
        md = strict_json.loads(str(np.load(io.BytesIO(raw), allow_pickle=False)[()]))  # no NaN / Infinity
    except StrategyFileError:
        raise
    except Exception as exc:  # noqa: BLE001 - zipfile, zlib, numpy and json each raise their own
        raise StrategyFileError(f"{where}: truncated or corrupt strategy file ({type(exc).__name__}: "
                                f"{str(exc)[:120]})") from None
    if not isinstance(md, dict):
        raise StrategyFileError(f"{where}: metadata must be a JSON object")
    if md.get("format") != FORMAT:
        raise StrategyFileError(f"{where}: not an mhems strategy file (format {md.get('format')!r})")
    if md.get("format_version") != FORMAT_VERSION:
        raise StrategyFileError(f"{where}: strategy format version {md.get('format_version')!r}; this mhems reads "
                                f"version {FORMAT_VERSION} (train it again)")
    kind = md.get("kind")
    if kind not in KINDS:
        raise StrategyFileError(f"{where}: unknown strategy kind {kind!r}; known: {', '.join(KINDS)}")
    spec = {"metadata": MemberSpec("U", None, (0,)), **ARRAYS[kind]}
    headers = read_npz_headers(data, spec, max_bytes=MAX_BYTES, where=where, error=StrategyFileError)
    arrays = read_npz_arrays(data, headers, where=where, error=StrategyFileError)
    arrays.pop("metadata")
    return StrategyFile(md, arrays, sha, where=where)


def load_strategy_file(path: str | os.PathLike, *, kind: str | None = None, powertrain: str | None = None,
                       params_sha256: str | None = None) -> StrategyFile:
    """Read, validate and match a strategy file.

    Parameters
    ----------
    path
        The ``.npz`` file of ``mhems train``.
    kind, powertrain, params_sha256
        When given, what the run needs (``check``).

    Raises
    ------
    StrategyFileError
        Naming the file and the problem (missing, truncated or corrupt, another version, kind,
        powertrain or parameter hash).
    """
    where = str(path)
    data = read_file_bounded(path, max_bytes=MAX_BYTES, what="strategy file", error=StrategyFileError)
    sf = strategy_from_bytes(data, where=where)
    sf.check(kind=kind, powertrain=powertrain, params_sha256=params_sha256, where=where)
    return sf


__all__ = ["ARRAYS", "FORMAT", "FORMAT_VERSION", "KINDS", "StrategyFile", "load_strategy_file", "make_metadata",
           "strategy_from_bytes"]
