"""A runtime policy swap prepared off the EMS's process: the loop never waits for it.

At rtf 20 a valid swap cost 3 deadline misses and a 333 ms latency spike, although the file
was loaded and checked in the service thread, not in the loop: ``load_policy`` and the
``Policy`` constructor spend long stretches in C calls that hold the GIL (the map's
``np.bincount`` alone, 0.3-0.7 s on NEDC here; zlib and the cost-to-go's un-delta too), so
the loop thread of the same process could not run (gaps of 70-155 ms were measured with a
worker thread and any switch interval). Now:

1. a child process (``python -m mhems_ros.policy_prep``, started with ``posix_spawn`` under
   normal scheduling: the EMS itself may be SCHED_FIFO) runs the library's whole check --
   ``load_policy`` with the run's cycle and parameter hashes and powertrain, and
   ``Policy.decider`` for the lookahead -- and writes the decoded arrays, uncompressed, to
   one file in ``/dev/shm``;
2. the EMS maps that file (``mmap``, read-only) and builds the ``Policy`` on the mapped
   arrays without checking them again (the child did, on the same bytes: see
   :func:`_prevalidated`), then the decision function, whose first call runs the already
   compiled kernel (same array types, so numba compiles nothing). Nothing of this holds the
   GIL for more than about a millisecond.

The EMS's service / parameter thread waits for the child with the GIL released; a refused
file comes back with the library's reason.
"""

from __future__ import annotations

import contextlib
import json
import mmap
import os
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from mhems.errors import PolicyError

_ALIGN = 64
_POLICY_ARRAYS = ("control_map", "control_mode", "control_sigma", "energy_axis_j", "mode_prev_axis", "temp_axis_c")
_EXTRA_ARRAYS = ("mode_prev_class",)  # keyword arguments of Policy (format 3)
_COST_ARRAYS = ("q", "offset_g", "scale_g", "step_speed_m_s", "step_accel_m_s2")
_BIG = ("control_map", "q")  # mapped read-only; the small ones are copied (writeable, as load_policy's)
_SHM = Path("/dev/shm")


@dataclass(frozen=True)
class PrepareRequest:
    """What the child checks the policy against (the EMS's run)."""

    path: str
    cycle_sha256: str | None
    cycle_name: str | None
    params_file: str | None
    powertrain: str | None
    setting: str | None
    lookup: str


# --- the child ---------------------------------------------------------------------------
def _write_arrays(arrays: dict[str, np.ndarray], directory: Path) -> tuple[str, dict[str, list]]:
    fd, name = tempfile.mkstemp(prefix="mhems-policy-", suffix=".bin", dir=directory)
    layout: dict[str, list] = {}
    offset = 0
    with os.fdopen(fd, "wb") as f:
        for key, a in arrays.items():
            a = np.ascontiguousarray(a)
            pad = (-offset) % _ALIGN
            f.write(b"\0" * pad)
            offset += pad
            layout[key] = [a.dtype.str, list(a.shape), offset]
            f.write(a.tobytes())  # one copy of ~100 MB at most: the child has the time
            offset += a.nbytes
    return name, layout


def prepare(req: PrepareRequest, directory: Path = _SHM) -> dict[str, Any]:
    """Load and check the policy as the EMS would; write its arrays for :func:`load_prepared`.

    Returns the manifest (``ok``, ``file``, ``layout``, ``sha256``, ``metadata``,
    ``warning``), or ``{"ok": False, "reason": ...}`` for a refused file.
    """
    from mhems.params import load_plant_params
    from mhems.policy import load_policy

    try:
        pol = load_policy(req.path, expect_cycle_sha256=req.cycle_sha256,
                          expect_params_sha256=load_plant_params(req.params_file or None).sha256,
                          cycle_name=req.cycle_name, expect_powertrain=req.powertrain)
        if req.lookup == "lookahead":
            params = load_plant_params(req.params_file or None).with_powertrain(req.powertrain or pol.powertrain)
            pol.decider(params)  # raises PolicyError: no cost-to-go, other parameters
    except PolicyError as exc:
        return {"ok": False, "reason": str(exc)}
    warning = None
    if req.setting and pol.setting != req.setting:
        warning = (f"{req.path}: policy solved for setting {pol.setting!r}, the run uses {req.setting!r} "
                   f"(same powertrain and cycle: allowed, e.g. a warm policy on a cold start)")
    arrays = {k: getattr(pol, k) for k in (*_POLICY_ARRAYS, *_EXTRA_ARRAYS)}
    if pol.cost_to_go is not None:
        arrays.update({f"ctg.{k}": getattr(pol.cost_to_go, k) for k in _COST_ARRAYS})
    name, layout = _write_arrays(arrays, directory if directory.is_dir() else Path(tempfile.gettempdir()))
    return {"ok": True, "file": name, "layout": layout, "sha256": pol.sha256, "metadata": pol.metadata,
            "warning": warning}


def main(argv: list[str] | None = None) -> int:
    """``python -m mhems_ros.policy_prep REQUEST_JSON RESULT_PATH``."""
    from mhems_ros.sched import normal_scheduling
    from mhems_ros.process import die_with_parent

    normal_scheduling()
    die_with_parent()
    argv = sys.argv[1:] if argv is None else argv
    req = PrepareRequest(**json.loads(argv[0]))
    try:
        out = prepare(req)
    except Exception as exc:  # noqa: BLE001 - reported to the EMS, which refuses the file
        out = {"ok": False, "reason": f"cannot prepare {req.path}: {type(exc).__name__}: {exc}"}
    tmp = argv[1] + ".tmp"
    Path(tmp).write_text(json.dumps(out))
    os.replace(tmp, argv[1])
    return 0


# --- the EMS ------------------------------------------------------------------------------
def run_child(req: PrepareRequest, timeout_s: float = 120.0) -> dict[str, Any]:
    """Run :func:`prepare` in a child process under normal scheduling; its manifest.

    Raises PolicyError if the child fails or takes longer than ``timeout_s``.
    """
    import dataclasses
    import signal

    with tempfile.TemporaryDirectory(prefix="mhems-prep-") as d:
        result = os.path.join(d, "result.json")
        env = dict(os.environ, MHEMS_PARENT_PID=str(os.getpid()))
        env.pop("MHEMS_SCHED_FIFO_PRIORITY", None)
        devnull = os.open(os.devnull, os.O_RDWR)
        try:
            pid = os.posix_spawn(sys.executable, [sys.executable, "-m", "mhems_ros.policy_prep",
                                                  json.dumps(dataclasses.asdict(req)), result], env,
                                 file_actions=[(os.POSIX_SPAWN_DUP2, devnull, 0)],
                                 scheduler=(os.SCHED_OTHER, os.sched_param(0)))
        finally:
            os.close(devnull)
        deadline = time.monotonic() + timeout_s
        status = None
        while status is None:
            done, st = os.waitpid(pid, os.WNOHANG)
            if done:
                status = st
            elif time.monotonic() > deadline:
                os.kill(pid, signal.SIGKILL)
                os.waitpid(pid, 0)
                raise PolicyError(f"{req.path}: not prepared within {timeout_s:g} s")
            else:
                time.sleep(0.02)  # the GIL is free meanwhile
        try:
            out = json.loads(Path(result).read_text())
        except (OSError, ValueError):
            raise PolicyError(f"{req.path}: the policy worker failed (exit status {status})") from None
    if not out.get("ok"):
        raise PolicyError(out.get("reason") or f"{req.path}: refused")
    return out


_PATCH_LOCK = threading.Lock()


@contextlib.contextmanager
def _prevalidated():
    """``Policy(...)`` without ``mhems.policy._validate``, for arrays the child has checked.

    The check is the one GIL-bound cost (a bincount over the whole map); the rest of the
    constructor is kept as it is. TODO(policy.py): a constructor that takes validated arrays.
    """
    import mhems.policy as mp

    with _PATCH_LOCK:
        orig = mp._validate
        mp._validate = lambda _p, _where: None
        try:
            yield
        finally:
            mp._validate = orig


def load_prepared(manifest: dict[str, Any]) -> Any:
    """The ``Policy`` of a child's manifest, on the mapped arrays (the file is unlinked)."""
    from mhems.policy import CostToGo, Policy

    path = manifest["file"]
    try:
        with open(path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            buf = mmap.mmap(f.fileno(), size, access=mmap.ACCESS_READ) if size else b""
    finally:
        with contextlib.suppress(OSError):
            os.unlink(path)  # the mapping keeps the pages; nothing is left in /dev/shm
    arrays: dict[str, np.ndarray] = {}
    for key, (dtype, shape, offset) in manifest["layout"].items():
        count = int(np.prod(shape, dtype=np.int64))
        a = np.frombuffer(buf, dtype=np.dtype(dtype), count=count, offset=offset).reshape(shape)
        arrays[key] = a if key.split(".")[-1] in _BIG else a.copy()
    ctg = None
    if "ctg.q" in arrays:
        ctg = CostToGo(*(arrays[f"ctg.{k}"] for k in _COST_ARRAYS))
    with _prevalidated():
        return Policy(*(arrays[k] for k in _POLICY_ARRAYS), manifest["metadata"], manifest["sha256"],
                      where=manifest.get("path", "policy"), cost_to_go=ctg,
                      **{k: arrays[k] for k in _EXTRA_ARRAYS if k in arrays})


def prepare_decider(req: PrepareRequest, params: Any, log_warning: Callable[[str], None] | None = None):
    """(policy, decide) for a swap: checked in a child, built here on mapped arrays.

    ``decide(k, E_r, phi_pre, theta_p) -> (mode, sigma, feasible)`` as the EMS uses it.
    Raises PolicyError with the reason of a refused file.
    """
    manifest = run_child(req)
    if manifest.get("warning") and log_warning is not None:
        log_warning(manifest["warning"])
    manifest["path"] = req.path
    pol = load_prepared(manifest)
    if req.lookup == "nearest":
        near = pol.lookup
        decide = lambda k, e, p, t: (*near(k, e, p, t), True)  # noqa: E731
    else:
        decide = pol.decider(params.with_powertrain(req.powertrain or pol.powertrain))
    decide(0, 0.0, int(pol.mode_prev_axis[-1]), float(pol.temp_axis_c[0]))  # the compiled kernel, loaded
    return pol, decide


if __name__ == "__main__":
    sys.exit(main())
