"""The numba cache of the model is invalidated by an edit to any model file.

numba keys a cached function on its own file only (numba issue #1833): without
``mhems.model.jit.ModelCacheLocator`` an edit to engine.py would leave ``step_one`` (in
plant.py) running the old engine from the cache.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

import mhems
from mhems.model.jit import ModelCacheLocator, model_source_sha256
from mhems.paths import PARAMS_DIR

PROBE = ("from mhems.model import step; from mhems.params import load_plant_params; "
         "p = load_plant_params(); print(float(step((50e3, 3, 40.0), (3, 0.0), (15.0, 0.5), p)[1]))")


def _fuel(pkg_root: Path) -> float:
    env = dict(os.environ, PYTHONPATH=str(pkg_root), MHEMS_PARAMS_DIR=str(PARAMS_DIR))
    env.pop("NUMBA_CACHE_DIR", None)  # numba's in-tree cache, inside the copy
    r = subprocess.run([sys.executable, "-c", PROBE], env=env, capture_output=True, text=True, check=True)
    return float(r.stdout.strip().splitlines()[-1])


@pytest.mark.slow
def test_editing_a_model_file_recompiles_its_callers(tmp_path):
    src = Path(mhems.__file__).resolve().parent
    dst = tmp_path / "mhems"
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("__pycache__"))
    before = _fuel(tmp_path)
    engine = dst / "model" / "engine.py"
    text = engine.read_text()
    assert "return (p_e_w + P[TFRIC] * w_rad_s) / P[WILLANS_EFF]" in text
    engine.write_text(text.replace("return (p_e_w + P[TFRIC] * w_rad_s) / P[WILLANS_EFF]",
                                   "return 2.0 * (p_e_w + P[TFRIC] * w_rad_s) / P[WILLANS_EFF]"))
    after = _fuel(tmp_path)  # plant.py is unchanged; step_one must not come from the cache
    assert after == 2.0 * before, (before, after)


def test_locator_covers_the_model_and_its_registered_callers():
    from mhems.model import plant
    from mhems_offline.dp import kernel_ref, solver

    loc = ModelCacheLocator.from_function(plant.step_one.py_func, plant.__file__)
    assert loc is not None and loc.get_source_stamp()[1] == model_source_sha256()
    assert ModelCacheLocator.from_function(solver._sweep.py_func, solver.__file__) is not None
    assert ModelCacheLocator.from_function(kernel_ref.backward_ref.py_func, kernel_ref.__file__) is not None
    assert ModelCacheLocator.from_function(_fuel, __file__) is None  # anything else: numba's own
