"""The decorators of the compiled model functions, and a numba cache that knows the model.

``model_kernel`` = ``numba.njit`` with:

* ``cache=True``: compiled once per machine (numba's cache next to the sources);
* ``error_model="numpy"``: a division by zero gives inf/NaN like numpy, it does not raise
  (the model flags bad values itself, and the check costs time on every division);
* ``_nrt=False``: no reference counting. The model never allocates, but numba increments
  and decrements the reference count of every array it passes to another function,
  atomically; measured here, that made a call that passes the parameter arrays 40x slower
  than its arithmetic (43 ns against 1 ns).

``model_inline`` adds ``inline="always"`` (numba inlines the function into its callers
before LLVM sees them) for the small pieces evaluated once per control in the DP
(``plant.finish`` and what it calls): inlined, what does not depend on the control is
computed once and the unused signals are dropped, 3.5x faster per control.

**Cache invalidation.** numba keys a cached function on its own file only: a change to
``engine.py`` would leave ``plant.step_one`` (and the DP kernel) running the old engine
from the cache, silently (numba issue #1833). ``ModelCacheLocator`` keys every compiled
function of the model, and of the files that call into it (``register_dependent``), on the
contents of all the model's source files: edit any of them and everything that may have
inlined it is compiled again. ``model_source_sha256()`` is the same digest, for caches of
results (mhems_offline.cache).
"""

from __future__ import annotations

import functools
import hashlib
from pathlib import Path

from numba import njit
from numba.core import caching

_MODEL_DIR = Path(__file__).resolve().parent
_dependents: set[Path] = set()


@functools.lru_cache(maxsize=1)
def model_source_sha256() -> str:
    """SHA-256 of the model's source files (``mhems/model/*.py``), names and contents
    (read once per process: code already compiled in a process does not change)."""
    h = hashlib.sha256()
    for p in sorted(_MODEL_DIR.glob("*.py")):
        h.update(p.name.encode() + b"\0" + p.read_bytes() + b"\0")
    return h.hexdigest()


def register_dependent(path: str) -> None:
    """Key the numba cache of the compiled functions in ``path`` on the model sources too
    (for files outside ``mhems/model`` whose compiled functions call the model)."""
    _dependents.add(Path(path).resolve())


class ModelCacheLocator(caching._CacheLocator):
    """numba's own choice of cache directory, with a source stamp that covers the model."""

    def __init__(self, inner: caching._CacheLocator):
        self._inner = inner
        self._py_file = inner._py_file  # numba reads it in its error messages

    def ensure_cache_path(self):
        self._inner.ensure_cache_path()

    def get_cache_path(self):
        return self._inner.get_cache_path()

    def get_disambiguator(self):
        return self._inner.get_disambiguator()

    def get_source_stamp(self):
        return (self._inner.get_source_stamp(), model_source_sha256())

    @classmethod
    def from_function(cls, py_func, py_file):
        p = Path(py_file).resolve()
        if p.parent != _MODEL_DIR and p not in _dependents:
            return None
        for other in caching.CacheImpl._locator_classes:
            if other is not cls:
                inner = other.from_function(py_func, py_file)
                if inner is not None:
                    return cls(inner)
        return None


if ModelCacheLocator not in caching.CacheImpl._locator_classes:
    caching.CacheImpl._locator_classes.insert(0, ModelCacheLocator)

model_kernel = njit(cache=True, error_model="numpy", _nrt=False)
model_inline = njit(cache=True, error_model="numpy", _nrt=False, inline="always")
