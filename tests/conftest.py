"""Shared pytest setup of mhems (environment, markers, ROS 2 fixtures).

At import, before any test module can import rclpy:
  * ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST, so Fast DDS discovery never leaves the
    host, also when pytest is run by hand instead of through `make test`;
  * ROS_LOG_DIR = a fresh temporary directory (removed at exit; set
    MHEMS_KEEP_ROS_LOG=1 to keep it, its path is printed in the header).
Child processes inherit both through os.environ.

Markers: `ros` (needs rclpy + the built mhems_interfaces), `bench` (slow benchmark,
deselected by `make test`, run by `make bench`).

Fixtures:
  ros_domain_id  a ROS domain id in 0..101, distinct for each test of the session
                 (per pytest-xdist worker a disjoint block); also exported as
                 ROS_DOMAIN_ID for child processes started during the test.
  new_ros_domain_id  factory: new_ros_domain_id() -> one more id of that sequence (not
                 exported; any scope), for a run alone in its domain or shared by a module.
  ros_context    an initialised rclpy Context on that domain, without signal handlers;
                 try_shutdown in teardown.
  ros_node       factory: ros_node("name") -> rclpy Node on ros_context, destroyed in
                 teardown.
  spawn_peer     factory: spawn_peer([sys.executable, "-c", code], **popen_kwargs) ->
                 subprocess.Popen started with start_new_session=True and the test's
                 environment (incl. its ROS_DOMAIN_ID); the process group is stopped (SIGINT, then SIGTERM, then
                 SIGKILL) and reaped in teardown.
  fastdds_shm_cleaner  the cleaner below, as a function.
  (warning)      if ros2_ws/src changed after the last `make setup` (the venv holds a
                 copy of mhems_ros / mhems_interfaces, not the sources).
  (autouse)      after every test, stale Fast DDS shared-memory files in /dev/shm whose
                 lock is free are removed (never ones in use).
"""
from __future__ import annotations

import atexit
import itertools
import os
import shutil
import signal
import subprocess
import tempfile
from pathlib import Path

import pytest

# --- environment, set at import -----------------------------------------------------
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
ROS_LOG_DIR = tempfile.mkdtemp(prefix="mhems-roslog-")
os.environ["ROS_LOG_DIR"] = ROS_LOG_DIR
if not os.environ.get("MHEMS_KEEP_ROS_LOG"):
    atexit.register(shutil.rmtree, ROS_LOG_DIR, True)

ROS_DOMAIN_ID_MAX = 101  # 0..101 are safe on Linux (ports below the ephemeral range)
REPO_ROOT = Path(__file__).resolve().parents[1]


def _stale_ros2_ws_sources() -> list[str]:
    """ros2_ws/src files changed since the last `make setup` built the workspace.

    colcon installs mhems_ros (and mhems_interfaces) into .venv as a copy: an edited
    node is only seen after `make setup` (which `make test` runs first).
    """
    stamp = REPO_ROOT / ".stamps" / "ros2_ws"
    src = REPO_ROOT / "ros2_ws" / "src"
    if not stamp.exists() or not src.is_dir():
        return []
    built = stamp.stat().st_mtime
    return sorted(
        str(p.relative_to(REPO_ROOT))
        for p in src.rglob("*")
        if p.is_file() and "__pycache__" not in p.parts and p.stat().st_mtime > built
    )


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "ros: needs rclpy and the built mhems_interfaces")
    # Each of N xdist workers gets cores // N numba threads for its in-process solves: with
    # every worker running numba's default (one thread per core) the parallel sections of N
    # workers oversubscribe the cores and stall on each other at every DP stage (a whole-cycle
    # kernel test: 35.8 s of wall for 1.9 s of CPU). Subprocesses (CLI runs, nodes, pools)
    # keep their own settings; numba.config.NUMBA_NUM_THREADS is unchanged.
    n_workers = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1") or 1)
    if os.environ.get("PYTEST_XDIST_WORKER") and n_workers > 1:
        import numba

        numba.set_num_threads(max(1, min(numba.config.NUMBA_NUM_THREADS, (os.cpu_count() or 1) // n_workers)))
    config.addinivalue_line("markers", "bench: slow benchmark; skipped by make test, run by make bench")
    stale = _stale_ros2_ws_sources()
    if stale:
        config.issue_config_time_warning(
            pytest.PytestConfigWarning(
                "ros2_ws sources changed since the last `make setup`; the venv has the old "
                f"build ({len(stale)} file(s), e.g. {stale[0]}): run `make setup`"
            ),
            stacklevel=2,
        )


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo):
    """A failure that pytest-rerunfailures retries is reported as "rerun" and its traceback is
    dropped when the rerun passes (``-rR`` lists only the name): print it, so that a flaky
    test's reason (for the quick starts, the stacks of a hung run) reaches the log either
    way."""
    outcome = yield
    report = outcome.get_result()
    reruns = _reruns(item)
    if reruns and report.when == "call" and report.failed and getattr(item, "execution_count", 1) <= reruns:
        tr = item.config.pluginmanager.get_plugin("terminalreporter")
        if tr is not None:
            tr.write_line("")
            tr.write_sep("-", f"{item.nodeid}: failed, will be rerun", yellow=True)
            tr.write_line(report.longreprtext)


def _reruns(item: pytest.Item) -> int:
    mark = item.get_closest_marker("flaky")
    return int(mark.kwargs.get("reruns", 0)) if mark is not None else 0


def pytest_report_header(config: pytest.Config) -> list[str]:
    return [
        f"ROS_AUTOMATIC_DISCOVERY_RANGE={os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE']} "
        f"ROS_LOG_DIR={ROS_LOG_DIR}"
    ]


# --- domain ids ---------------------------------------------------------------------
#: ``LO-HI``: the domain ids this session may use (``make test`` gives its two concurrent
#: sessions, the parallel tier and the real-time lane, ranges of their own); default all.
DOMAINS_ENV = "MHEMS_TEST_DOMAINS"


def _domain_range() -> tuple[int, int]:
    text = os.environ.get(DOMAINS_ENV, "")
    if not text:
        return 0, ROS_DOMAIN_ID_MAX
    try:
        lo, hi = (int(x) for x in text.split("-"))
    except ValueError:
        raise pytest.UsageError(f"${DOMAINS_ENV}={text!r}: expected LO-HI, e.g. 0-79") from None
    if not 0 <= lo <= hi <= ROS_DOMAIN_ID_MAX:
        raise pytest.UsageError(f"${DOMAINS_ENV}={text!r}: need 0 <= LO <= HI <= {ROS_DOMAIN_ID_MAX}")
    return lo, hi


def _domain_block() -> tuple[int, int]:
    """(first id, size) of this process's block of domain ids: the session's range, split
    between the xdist workers."""
    lo, hi = _domain_range()
    worker = os.environ.get("PYTEST_XDIST_WORKER", "")
    try:
        n_workers = max(1, int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1")))
        index = int(worker[2:]) if worker.startswith("gw") else 0
    except ValueError:
        n_workers, index = 1, 0
    size = max(1, (hi - lo + 1) // n_workers)
    return lo + (index % n_workers) * size, size


_BLOCK_START, _BLOCK_SIZE = _domain_block()
# Start at a pid-dependent place in the block so that two pytest sessions run at the
# same time are unlikely to share a domain; within a session ids are distinct until
# the block wraps (after _BLOCK_SIZE tests, whose peers are all gone by then).
_DOMAIN_SEQ = itertools.count(os.getpid() % _BLOCK_SIZE)


def _next_domain_id() -> int:
    return _BLOCK_START + next(_DOMAIN_SEQ) % _BLOCK_SIZE


@pytest.fixture
def ros_domain_id(monkeypatch: pytest.MonkeyPatch) -> int:
    domain_id = _next_domain_id()
    monkeypatch.setenv("ROS_DOMAIN_ID", str(domain_id))
    return domain_id


@pytest.fixture(scope="session")
def new_ros_domain_id():
    """Factory: another domain id of the same sequence at each call (not exported), for a run
    that must be alone in its domain beside the test's own, or for a module-scoped run."""
    return _next_domain_id


@pytest.fixture
def ros_context(ros_domain_id: int):
    import rclpy
    from rclpy.signals import SignalHandlerOptions

    context = rclpy.Context()
    rclpy.init(
        context=context,
        domain_id=ros_domain_id,
        signal_handler_options=SignalHandlerOptions.NO,
    )
    try:
        yield context
    finally:
        # Destroyed, not only shut down: the DDS participant lives until then and maps the
        # ports of every node it talked to, which would count as held in /dev/shm.
        try:
            rclpy.try_shutdown(context=context)
            context.destroy()
        except Exception:  # noqa: BLE001 - a test may have destroyed it already
            pass


@pytest.fixture
def ros_node(ros_context):
    import rclpy

    nodes = []

    def make(name: str, **kwargs):
        node = rclpy.create_node(name, context=ros_context, **kwargs)
        nodes.append(node)
        return node

    yield make
    for node in reversed(nodes):
        try:
            node.destroy_node()
        except Exception:  # context may already be invalid
            pass


# --- peer processes -----------------------------------------------------------------
def stop_process_group(proc: subprocess.Popen, grace_s: float = 5.0) -> None:
    """Stop a process started with start_new_session=True and reap it.

    SIGINT first (lets rclpy shut down and release its shared memory), then SIGTERM,
    then SIGKILL, each to the whole process group.
    """
    for sig, wait_s in ((signal.SIGINT, grace_s), (signal.SIGTERM, 3.0), (signal.SIGKILL, 3.0)):
        if proc.poll() is not None:
            break
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            break
        try:
            proc.wait(timeout=wait_s)
        except subprocess.TimeoutExpired:
            continue
    # children of the peer that outlived it
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass
    if proc.poll() is None:
        proc.wait(timeout=5.0)
    for stream in (proc.stdin, proc.stdout, proc.stderr):
        if stream is not None:
            try:
                stream.close()
            except OSError:
                pass


@pytest.fixture
def spawn_peer(ros_domain_id):
    procs: list[subprocess.Popen] = []

    def spawn(args, **kwargs) -> subprocess.Popen:
        kwargs.setdefault("env", os.environ.copy())
        kwargs["start_new_session"] = True
        proc = subprocess.Popen(args, **kwargs)
        procs.append(proc)
        return proc

    yield spawn
    for proc in reversed(procs):
        stop_process_group(proc)


# --- Fast DDS shared memory hygiene (pitfall: SIGKILLed peers leave segments) --------
# One cleaner for the launcher and the tests: mhems_ros.transport.shm (installed with the workspace;
# without it no ROS test runs, so there is nothing to clean).
SHM_DIR = Path("/dev/shm")
_SHM_MIN_AGE_S = 5.0  # never touch files younger than this (owner may be starting up)


def clean_stale_fastdds_shm(shm_dir: Path = SHM_DIR, min_age_s: float = _SHM_MIN_AGE_S) -> list[str]:
    """Remove Fast DDS segments/ports in shm_dir whose lock files no process holds
    (``mhems_ros.transport.shm.clean_stale``); files younger than min_age_s are left alone."""
    try:
        from mhems_ros.transport.shm import clean_stale
    except ImportError:
        return []
    return clean_stale(None, shm_dir, min_age_s)


@pytest.fixture
def fastdds_shm_cleaner():
    """The cleaner function itself (for tests of it, or an explicit early clean)."""
    return clean_stale_fastdds_shm


@pytest.fixture(autouse=True)
def _clean_fastdds_shm():
    yield
    clean_stale_fastdds_shm()


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    clean_stale_fastdds_shm()
