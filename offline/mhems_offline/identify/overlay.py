"""A fit as a parameter overlay (``--params plant.yaml --params overlay.yaml``): the fitted
keys of ``thermal`` and a ``provenance`` block (tool, data files and their hashes, the
confidence intervals), written atomically.
"""

from __future__ import annotations

import datetime
import json
import os
from pathlib import Path
from typing import Any, Callable, Sequence

import yaml

from mhems import strict_json
from mhems.params import PROVENANCE_KEY, load_plant_params
from mhems_offline.errors import IdentificationError
from mhems_offline.identify.fit import FitResult
from mhems_offline.identify.rig import SYMBOLS


def replace_atomically(path: str | os.PathLike, write: Callable[[Path], None]) -> Path:
    """Call ``write(tmp)`` for a temporary name beside ``path``, then rename it to ``path``.

    A reader never sees a half-written file; on any error the temporary file is removed.

    Raises
    ------
    IdentificationError
        If the file cannot be written (naming it); errors of ``write`` itself pass through.
    """
    from mhems.atomic import atomic_path

    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(path, fsync=False) as tmp:
            write(tmp)
    except OSError as exc:
        raise IdentificationError(f"{path}: cannot write: {exc}") from None
    return path


def overlay_document(fit: FitResult, *, tool: str, params_files: Sequence[str] | None = None,
                     now: datetime.datetime | None = None) -> dict[str, Any]:
    """The overlay mapping: the fitted keys plus a ``provenance`` block (not a parameter)."""
    now = now or datetime.datetime.now(datetime.timezone.utc)
    fit_stats = {k: v for k, v in fit.to_json().items()
                 if k in ("coefficients", "ci95", "std_error", "rms_residual", "residual_unit", "points_used",
                          "points_dropped", "dropped_because", "temp_operating_c", "condition_number",
                          "cycle", "powertrain", "temp_initial_c")}
    return {**fit.overlay(), PROVENANCE_KEY: {
        "tool": tool, "data_file": str(Path(fit.data_file).resolve()), "data_sha256": fit.data_sha256,
        "params": [str(Path(p).resolve()) for p in (params_files or _default_files())],
        "fit": json.loads(strict_json.dumps(fit_stats)),
        "created_utc": now.strftime("%Y-%m-%dT%H:%M:%SZ"),
    }}


def write_overlay(path: str | os.PathLike, fit: FitResult, *, tool: str,
                  params_files: Sequence[str] | None = None) -> Path:
    """Write the parameter overlay of ``fit`` (atomically), checked by loading it.

    Parameters
    ----------
    path
        The overlay YAML to write.
    fit
        A fit of this module.
    tool
        The command that made it (``mhems identify engine``), for the provenance.
    params_files
        The parameter files of the fit; the overlay is loaded on top of them (or of
        ``params/plant.yaml``) before it replaces ``path``.

    Returns
    -------
    Path

    Raises
    ------
    ParameterError
        If the merged parameters would not load (the file is then not written).
    """
    doc = overlay_document(fit, tool=tool, params_files=params_files)
    head = (f"# mhems parameter overlay: {', '.join(SYMBOLS[k] for k in fit.coefficients)} identified from "
            f"{Path(fit.data_file).name} by `{tool}`.\n# Use it on top of a complete file: "
            f"--params plant.yaml --params {Path(path).name} (later wins).\n")

    def write(tmp: Path) -> None:
        body = yaml.safe_dump({k: doc[k] for k in doc if k != PROVENANCE_KEY}, sort_keys=False)
        prov = yaml.safe_dump({PROVENANCE_KEY: doc[PROVENANCE_KEY]}, sort_keys=False)
        tmp.write_text(head + body + prov)
        load_plant_params([*(params_files or _default_files()), tmp])

    return replace_atomically(path, write)


def _default_files() -> list[Path]:
    from mhems.params import DEFAULT_PLANT_FILE

    return [DEFAULT_PLANT_FILE]
