"""The decorators of the compiled model functions.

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
"""

from numba import njit

model_kernel = njit(cache=True, error_model="numpy", _nrt=False)
model_inline = njit(cache=True, error_model="numpy", _nrt=False, inline="always")
