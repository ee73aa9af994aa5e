"""A runtime policy swap prepared off the EMS's process: the loop never waits for it.

At rtf 20 a valid swap cost 3 deadline misses and a 333 ms latency spike, although the file
was loaded and checked in the service thread, not in the loop: ``load_policy`` and the
``Policy`` constructor spend long stretches in C calls that hold the GIL (the map's
``np.bincount`` alone, 0.3-0.7 s on NEDC here; zlib and the cost-to-go's un-delta too), so
the loop thread of the same process could not run (gaps of 70-155 ms were measured with a
worker thread and any switch interval). Now:

1. the EMS's policy worker (``python -m mhems_ros.transport.policy_prep``, a child process started
   with the EMS, before the loop, under normal scheduling: the EMS itself may be SCHED_FIFO;
   :class:`PrepWorker`) runs the library's whole check --
   ``load_policy`` with the run's cycle and parameter hashes and powertrain, and
   ``mhems.strategies.dp_policy.lookahead_decider`` for the lookahead -- and writes the decoded arrays, uncompressed, to
   one file in ``/dev/shm``;
2. the EMS maps that file (``mmap``, read-only) and builds the ``Policy`` on the mapped
   arrays without checking them again (the child did, on the same bytes: see
   ``Policy(..., prevalidated=True)``), then the decision function, whose first call runs the already
   compiled kernel (same array types, so numba compiles nothing). Nothing of this holds the
   GIL for more than about a millisecond.

The EMS's service / parameter thread waits for the worker's answer with the GIL released; a
refused file comes back with the library's reason.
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
_SHM_PREFIX = "mhems-policy-"  # then the worker's pid: what a killed worker left is found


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
    n_steps: int | None = None  # the run's cycle's steps (None: not checked)


def _out_dir(directory: Path) -> Path:
    """Where the worker writes a policy's arrays: ``directory``, else the temporary folder."""
    return directory if directory.is_dir() else Path(tempfile.gettempdir())


# --- the worker -------------------------------------------------------------------------------
def _write_arrays(arrays: dict[str, np.ndarray], directory: Path) -> tuple[str, dict[str, list]]:
    fd, name = tempfile.mkstemp(prefix=f"{_SHM_PREFIX}{os.getpid()}-", suffix=".bin", dir=directory)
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
    from mhems.strategies.dp_policy import lookahead_decider

    try:
        pol = load_policy(req.path, expect_cycle_sha256=req.cycle_sha256,
                          expect_params_sha256=load_plant_params(req.params_file or None).sha256,
                          cycle_name=req.cycle_name, expect_powertrain=req.powertrain,
                          expect_n_steps=req.n_steps)
        if req.lookup == "lookahead":
            params = load_plant_params(req.params_file or None).with_powertrain(req.powertrain or pol.powertrain)
            lookahead_decider(pol, params)  # raises PolicyError: no cost-to-go, other parameters
    except PolicyError as exc:
        return {"ok": False, "reason": str(exc)}
    warning = None
    if req.setting and pol.setting != req.setting:
        warning = (f"{req.path}: policy solved for setting {pol.setting!r}, the run uses {req.setting!r} "
                   f"(same powertrain and cycle: allowed, e.g. a warm policy on a cold start)")
    arrays = {k: getattr(pol, k) for k in (*_POLICY_ARRAYS, *_EXTRA_ARRAYS)}
    if pol.cost_to_go is not None:
        arrays.update({f"ctg.{k}": getattr(pol.cost_to_go, k) for k in _COST_ARRAYS})
    name, layout = _write_arrays(arrays, _out_dir(directory))
    return {"ok": True, "file": name, "layout": layout, "sha256": pol.sha256, "metadata": pol.metadata,
            "warning": warning}


def serve() -> int:
    """``python -m mhems_ros.transport.policy_prep``: the EMS's policy worker.

    One :class:`PrepareRequest` (JSON) per line on stdin, one manifest (JSON) per line back,
    until stdin closes (the EMS has gone). The library is imported once, before the first
    request, so a swap pays only for its own file.
    """
    from mhems_ros.transport.process import die_with_parent

    die_with_parent()
    reply = os.fdopen(os.dup(1), "w")
    os.dup2(2, 1)  # a stray print of a library must not corrupt the replies
    import importlib

    for module in ("mhems.params", "mhems.policy"):  # imported now, not during the first swap
        importlib.import_module(module)

    try:
        for line in sys.stdin:
            req = PrepareRequest(**json.loads(line))
            try:
                out = prepare(req)
            except Exception as exc:  # noqa: BLE001 - reported to the EMS, which refuses the file
                out = {"ok": False, "reason": f"cannot prepare {req.path}: {type(exc).__name__}: {exc}"}
            reply.write(json.dumps(out) + "\n")
            reply.flush()
    except KeyboardInterrupt:  # the run's stop (SIGINT to the EMS's process group) or the EMS's death
        pass
    return 0


# --- the EMS ------------------------------------------------------------------------------
class PrepWorker:
    """The EMS's end of the policy worker: a child process started once, before the loop.

    Why a standing worker and not a child per swap: ``os.posix_spawn`` (Python 3.11) holds
    the GIL until the child has exec'd, and a child that waits for a CPU or a disk before
    its exec stalls every thread of the EMS, the loop's too: a FIFO that blocked the child's
    open for 300 ms stopped a 1 ms ticker thread for 304 ms. The worker is started when the
    EMS starts (``start``, before real time begins) and a swap only writes a line to it and
    waits for the answer in ``select`` (the GIL released). A worker that failed or timed out
    is killed, its /dev/shm file removed, and the next swap starts a new one (that swap pays
    the start).
    """

    def __init__(self) -> None:
        self._proc: dict[str, Any] | None = None
        self._lock = threading.Lock()

    @property
    def pid(self) -> int | None:
        return self._proc["pid"] if self._proc else None

    def start(self) -> "PrepWorker":
        """Start the worker (no-op if it runs); under normal scheduling, stdin and stdout piped."""
        with self._lock:
            if self._proc is None:
                self._spawn()
        return self

    def close(self, timeout_s: float = 5.0) -> None:
        """End the worker: its stdin closes and it exits (killed after ``timeout_s``)."""
        with self._lock:
            if self._proc is None:
                return
            os.close(self._proc.pop("out"))  # EOF: the worker exits
            deadline = time.monotonic() + timeout_s
            while time.monotonic() < deadline:
                status = _reap(self._proc["pid"], os.WNOHANG)
                if status is not None:
                    self._kill("", status)
                    return
                time.sleep(0.01)
            self._kill("")

    def _spawn(self) -> None:
        # no real-time request to inherit: the EMS took it from its environment at its start
        # (mhems_ros.transport.sched.take_request); the spawn itself sets SCHED_OTHER
        env = dict(os.environ, MHEMS_PARENT_PID=str(os.getpid()))
        req_r, req_w = os.pipe()
        rep_r, rep_w = os.pipe()
        try:
            pid = os.posix_spawn(sys.executable, [sys.executable, "-m", "mhems_ros.transport.policy_prep"], env,
                                 file_actions=[(os.POSIX_SPAWN_DUP2, req_r, 0), (os.POSIX_SPAWN_DUP2, rep_w, 1)],
                                 scheduler=(os.SCHED_OTHER, os.sched_param(0)))
        except BaseException:
            for fd in (req_r, req_w, rep_r, rep_w):
                os.close(fd)
            raise
        os.close(req_r)
        os.close(rep_w)
        self._proc = {"pid": pid, "out": req_w, "in": rep_r, "buf": b""}

    def _kill(self, why: str, status: int | None = None) -> str:
        """Stop a failed worker (SIGKILL; ``status``: it has exited already), remove what it
        left in /dev/shm; returns ``why`` with the worker's pid and wait status."""
        import glob
        import signal

        proc, self._proc = self._proc, None
        if status is None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(proc["pid"], signal.SIGKILL)
            status = _reap(proc["pid"], 0)
        for fd in (proc.get("out"), proc["in"]):
            if fd is not None:
                os.close(fd)
        for name in glob.glob(os.path.join(_out_dir(_SHM), f"{_SHM_PREFIX}{proc['pid']}-*")):
            with contextlib.suppress(OSError):
                os.unlink(name)
        return f"{why} (worker pid {proc['pid']}, wait status {status})"

    def request(self, req: PrepareRequest, timeout_s: float = 120.0) -> dict[str, Any]:
        """The manifest of :func:`prepare` for ``req``, from the worker.

        Raises PolicyError if the worker refuses the file, fails or takes over ``timeout_s``.
        """
        import dataclasses
        import select

        with self._lock:
            if self._proc is not None:
                status = _reap(self._proc["pid"], os.WNOHANG)
                if status is not None:  # it died between swaps: a new one serves this one
                    self._kill("", status)
            if self._proc is None:
                self._spawn()
            proc = self._proc
            try:
                os.write(proc["out"], (json.dumps(dataclasses.asdict(req)) + "\n").encode())
            except OSError as exc:
                raise PolicyError(f"{req.path}: " + self._kill(f"the policy worker is gone ({exc})")) from None
            deadline = time.monotonic() + timeout_s
            while b"\n" not in proc["buf"]:
                left = deadline - time.monotonic()
                if left <= 0 or not select.select([proc["in"]], [], [], left)[0]:
                    raise PolicyError(f"{req.path}: " + self._kill(f"not prepared within {timeout_s:g} s"))
                chunk = os.read(proc["in"], 1 << 16)
                if not chunk:
                    raise PolicyError(f"{req.path}: " + self._kill("the policy worker failed"))
                proc["buf"] += chunk
            line, proc["buf"] = proc["buf"].split(b"\n", 1)
        out = json.loads(line)
        if not out.get("ok"):
            raise PolicyError(out.get("reason") or f"{req.path}: refused")
        return out


def _reap(pid: int, flags: int) -> int | None:
    """The wait status of an exited child (-1: reaped by someone else); None: still running."""
    try:
        done, status = os.waitpid(pid, flags)
    except ChildProcessError:
        return -1
    return status if done else None


#: the EMS process's worker (``EmsNode`` starts it; :func:`prepare_decider` uses it)
WORKER = PrepWorker()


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
    # the child checked these arrays on the same bytes: the check (a bincount over the whole
    # map, the one GIL-bound cost) is not run again
    return Policy(*(arrays[k] for k in _POLICY_ARRAYS), manifest["metadata"], manifest["sha256"],
                  where=manifest.get("path", "policy"), cost_to_go=ctg, prevalidated=True,
                  **{k: arrays[k] for k in _EXTRA_ARRAYS if k in arrays})


def prepare_decider(req: PrepareRequest, params: Any, log_warning: Callable[[str], None] | None = None):
    """(policy, decide) for a swap: checked in a child, built here on mapped arrays.

    ``decide(k, E_r, phi_pre, theta_p) -> (mode, sigma, feasible)`` as the EMS uses it.
    Raises PolicyError with the reason of a refused file.
    """
    from mhems.strategies.dp_policy import lookahead_decider, nearest_decider

    manifest = WORKER.request(req)
    if manifest.get("warning") and log_warning is not None:
        log_warning(manifest["warning"])
    manifest["path"] = req.path
    pol = load_prepared(manifest)
    if req.lookup == "nearest":
        decide = nearest_decider(pol)
    else:
        decide = lookahead_decider(pol, params.with_powertrain(req.powertrain or pol.powertrain))
    decide(0, 0.0, int(pol.mode_prev_axis[-1]), float(pol.temp_axis_c[0]))  # the compiled kernel, loaded
    return pol, decide


if __name__ == "__main__":
    sys.exit(serve())
