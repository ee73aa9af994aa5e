"""Launcher of a closed-loop emulation: ``mhems emulate`` (``ros2 launch`` is not available).

Starts the nodes as separate processes -- recorder (unless ``--no-record``), EMS, cycle
player, plant -- each in its own session and with ``MHEMS_PARENT_PID`` (a node gets SIGINT
if the launcher dies, even by SIGKILL), waits for the plant's final ``EmulationStats``,
then stops the nodes (SIGINT, then SIGTERM and SIGKILL after a grace period; the recorder
last, with a longer grace, so that it closes its file), removes the Fast DDS shared-memory
segments its killed children left, and prints the summary. The offline forward simulation
(``mhems.simulate.simulate``) of the same policy on the same reference runs here, for
``offline_fuel_g``.

Start order and gating: the plant does not take step 0 before the EMS and player are
matched and (when recording) the recorder has subscribed to every topic of the run
(plant parameter ``wait_for_nodes``), so the bag holds the run from step 0.

A node that exits on its own before the end is reported; the run goes on while the plant
can still finish the cycle (a dead EMS: the plant falls back), and the launcher exits 1.

Every run has an id and its nodes live under ``/mhems/<run_id>`` (``mhems_ros.run_id``), so
runs in one ROS domain never mix. A finished run still fails (exit 1, ``problems``) on an
infeasible step, more deadline misses than ``--max-misses`` (default
``realtime.max_deadline_misses``), or an incomplete recording (``mhems_ros.recording``).
Stale Fast DDS segments are removed at start as well as at stop (``mhems_ros.shm``).
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from mhems.errors import MhemsError
from mhems.params import REPO_ROOT

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130
ROLES = ("recorder", "ems", "player", "plant")
MODULES = {
    "recorder": "mhems_ros.recorder_node",
    "ems": "mhems_ros.ems_node",
    "player": "mhems_ros.cycle_player_node",
    "plant": "mhems_ros.plant_node",
}


#: double-typed ROS parameters of the nodes: ``--set plant.rtf=50`` passes 50.0, not the
#: integer ROS would refuse for a double parameter
DOUBLE_PARAMS = {
    "plant": {"rtf", "deadline_fraction", "command_timeout_s", "stats_period_s", "start_timeout_s"},
    "ems": {"delay_ms", "start_timeout_s"},
    "player": {"start_timeout_s"},
    "recorder": {"flush_period_s", "discovery_period_s"},
}


class LaunchError(MhemsError):
    """The emulation cannot be started as asked (bad option, mismatched policy, ...)."""


@dataclass
class EmulationRequest:
    """What ``mhems emulate`` was asked to run."""

    setting: str
    policy: str
    clock: str = "lockstep"
    cycle: str | None = None
    replay: str | None = None
    rtf: float | None = None
    params: str | None = None
    nodes_file: str | None = None
    domain_id: int | None = None
    record: str | None = None
    no_record: bool = False
    timeout_s: float | None = None
    log_dir: str | None = None
    #: ROS log level of the nodes (``--ros-args --log-level``), e.g. "debug"
    log_level: str | None = None
    #: how the EMS picks its command: "lookahead" (cost-to-go at the actual state) or "nearest"
    lookup: str = "lookahead"
    #: extra ROS parameters per role, e.g. {"ems": {"delay_ms": 50.0}}
    node_params: dict[str, dict[str, Any]] = field(default_factory=dict)
    #: the run's id (its ROS namespace /mhems/<run_id>); None: a fresh random one
    run_id: str | None = None
    #: the run fails (exit 1) above this many deadline misses; None: realtime.max_deadline_misses
    max_misses: int | None = None


@dataclass
class _Child:
    role: str
    node_name: str
    proc: subprocess.Popen
    log_path: Path
    exited_early: bool = False
    forced: str = ""  # "SIGTERM" / "SIGKILL" when SIGINT was not enough

    @property
    def code(self) -> int | None:
        return self.proc.returncode


def _git_revision() -> str | None:
    try:
        out = subprocess.run(["git", "-C", str(REPO_ROOT), "rev-parse", "HEAD"], capture_output=True,
                             text=True, timeout=5)
    except (OSError, subprocess.SubprocessError):
        return None
    if out.returncode != 0:
        return None
    rev = out.stdout.strip()
    try:
        dirty = subprocess.run(["git", "-C", str(REPO_ROOT), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=5).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        dirty = ""
    return rev + ("-dirty" if dirty else "")


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", text).strip("_") or "run"


def default_record_path(cycle_name: str, setting: str) -> Path:
    """``bags/<timestamp>_<cycle>_<setting>.mcap`` (``MHEMS_BAGS_DIR`` overrides ``bags/``)."""
    base = Path(os.environ.get("MHEMS_BAGS_DIR", REPO_ROOT / "bags"))
    stamp = _dt.datetime.now().strftime("%Y%m%dT%H%M%S")
    return base / f"{stamp}_{_slug(cycle_name)}_{_slug(setting)}.mcap"


class _SeriesCycle:
    """The per-step reference as the cycle ``mhems.simulate.simulate`` reads (replay runs)."""

    def __init__(self, series: Any) -> None:
        import numpy as np

        self.name = series.cycle_name
        self.path = series.source
        self.n_steps = series.n_steps
        self.step_speed_m_s = np.array(series.speed_m_s)
        self.step_accel_m_s2 = np.array(series.accel_m_s2)
        self.time_s = np.array(series.time_s + (series.end_time_s,))
        self.distance_km = float(np.sum(self.step_speed_m_s) * series.dt_s / 1000.0)


# --- shared memory (mhems_ros.shm) ------------------------------------------------------
def _shm_names() -> set[str]:
    from mhems_ros.shm import shm_names

    return shm_names()


def stale_shm(created: set[str]) -> list[Path]:
    """The Fast DDS files among ``created`` (names in /dev/shm) that no process holds."""
    from mhems_ros.shm import stale_segments

    return stale_segments(created)


def clean_shm(created: set[str] | None, min_age_s: float = 0.0) -> list[str]:
    """Remove the stale Fast DDS files among ``created`` (None: all of /dev/shm)."""
    from mhems_ros.shm import clean_stale

    return clean_stale(created, min_age_s=min_age_s)


# --- the launcher ---------------------------------------------------------------------------
class Launcher:
    """Prepare (validate everything that can be validated here), start, watch, stop, report."""

    def __init__(self, req: EmulationRequest) -> None:
        from mhems.cycles import load_cycle
        from mhems.params import load_plant_params
        from mhems.policy import load_policy
        from mhems.settings import get_setting
        from mhems_ros import topics as T
        from mhems_ros.cycle_player_node import series_from_bag, series_from_cycle

        self.req = req
        if req.clock not in T.CLOCK_MODES:
            raise LaunchError(f"--clock: unknown mode {req.clock!r}; expected one of {', '.join(T.CLOCK_MODES)}")
        if (req.cycle is None) == (req.replay is None):
            raise LaunchError("give exactly one of --cycle NAME and --replay BAG")
        if req.rtf is not None and not (req.rtf > 0 and math.isfinite(req.rtf)):
            raise LaunchError(f"--rtf: must be a positive number, got {req.rtf}")
        if req.rtf is not None and req.clock != "realtime":
            raise LaunchError("--rtf applies to --clock realtime only")
        if req.domain_id is not None and not 0 <= req.domain_id <= 232:
            raise LaunchError(f"--domain-id: must be in 0..232, got {req.domain_id}")
        if req.lookup not in ("lookahead", "nearest"):
            raise LaunchError(f"--lookup: unknown rule {req.lookup!r}; expected lookahead or nearest")
        if req.record and req.no_record:
            raise LaunchError("--record and --no-record exclude each other")
        unknown = sorted(set(req.node_params) - set(ROLES))
        if unknown:
            raise LaunchError(f"--set: unknown node {unknown[0]!r}; expected one of {', '.join(ROLES)}")
        self.cfg = T.load_node_config(req.nodes_file)
        from mhems_ros.run_id import check_run_id, new_run_id

        self.run_id = check_run_id(req.run_id) if req.run_id else new_run_id()
        if req.max_misses is not None and req.max_misses < 0:
            raise LaunchError(f"--max-misses: must be >= 0, got {req.max_misses}")
        self.max_misses = req.max_misses if req.max_misses is not None else self.cfg.realtime_max_deadline_misses
        self.setting = get_setting(req.setting)
        self.params = self.setting.plant(load_plant_params(req.params))
        if req.replay:
            self.series = series_from_bag(req.replay)
            self.cycle_arg = None
            sim_cycle: Any = None
            try:
                c = load_cycle(self.series.cycle_name)
                if c.sha256 == self.series.cycle_sha256:
                    sim_cycle = c
            except MhemsError:
                pass
            self.sim_cycle = sim_cycle or _SeriesCycle(self.series)
        else:
            cycle = load_cycle(req.cycle)
            self.series = series_from_cycle(cycle)
            self.cycle_arg = str(Path(cycle.path)) if Path(req.cycle).suffix or os.sep in req.cycle else req.cycle
            self.sim_cycle = cycle
        self.policy_path = str(Path(req.policy).expanduser().resolve())
        self.policy = load_policy(self.policy_path, expect_cycle_sha256=self.series.cycle_sha256,
                                  expect_params_sha256=self.params.sha256, cycle_name=self.series.cycle_name,
                                  expect_powertrain=self.setting.powertrain)
        if self.params.simulation.time_step_s != self.series.dt_s:
            raise LaunchError(f"the reference steps by {self.series.dt_s} s but the plant's "
                              f"simulation.time_step_s is {self.params.simulation.time_step_s} s")
        self.record_path: Path | None = None
        if not req.no_record:
            import importlib.util

            if importlib.util.find_spec(MODULES["recorder"]) is None:
                raise LaunchError("the MCAP recorder (mhems_ros.recorder_node) is not installed; "
                                  "use --no-record")
            self.record_path = Path(req.record).expanduser().resolve() if req.record else \
                default_record_path(self.series.cycle_name, self.setting.name)
            self.record_path.parent.mkdir(parents=True, exist_ok=True)
        self.children: dict[str, _Child] = {}
        self.stats: Any = None
        self.events: list[Any] = []
        self._stop_signal = 0

    # --- offline reference ----------------------------------------------------------------
    def offline_fuel_g(self) -> float:
        from mhems.simulate import simulate

        tr = simulate(self.sim_cycle, self.params, self.setting.initial_state(self.params),
                      self.policy.controller(self.params, lookup=self.req.lookup))
        self.offline_infeasible_steps = len(tr.infeasible_steps)
        return tr.fuel_g

    # --- node configuration ---------------------------------------------------------------
    def run_metadata(self) -> dict[str, Any]:
        md = {
            "tool": "mhems emulate",
            "run_id": self.run_id,
            "setting": self.setting.name,
            "powertrain": self.setting.powertrain,
            "clock": self.req.clock,
            "rtf": self.req.rtf if self.req.clock == "realtime" else None,
            "cycle": self.series.cycle_name,
            "cycle_sha256": self.series.cycle_sha256,
            "cycle_source": self.series.source,
            "n_steps": self.series.n_steps,
            "replay": self.req.replay,
            "policy_path": self.policy_path,
            "policy_sha256": self.policy.sha256,
            "policy_metadata": {k: v for k, v in self.policy.metadata.items() if k != "summary"},
            "params_sha256": self.params.sha256,
            "params_source": self.params.source,
            "nodes_file": self.cfg.source,
            "git_revision": _git_revision(),
            "created_utc": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        }
        return md

    def node_parameters(self) -> dict[str, dict[str, Any]]:
        from mhems_ros import topics as T

        r = self.req
        params_file = str(Path(self.params.source).resolve())  # the nodes may run elsewhere
        common = {"nodes_file": str(Path(self.cfg.source).resolve())}
        wait = T.NODE_RECORDER if self.record_path else ""
        out = {
            "ems": {**common, "policy_path": self.policy_path, "setting": self.setting.name, "lookup": self.req.lookup,
                    "params_file": params_file, "cycle_sha256": self.series.cycle_sha256,
                    # no ROS clock in the EMS and the player: rclpy's TimeSource would wake their
                    # executor thread on every /clock (~0.4 ms of Python holding the GIL the EMS
                    # loop needs); neither uses the node clock (stamps come from the data)
                    "use_sim_time": False},
            "player": {**common, "use_sim_time": False,
                       **({"replay_bag": str(Path(r.replay).resolve())} if r.replay else {"cycle": self.cycle_arg})},
            "plant": {**common, "setting": self.setting.name, "params_file": params_file,
                      "clock_mode": r.clock, "wait_for_nodes": wait,
                      **({"rtf": float(r.rtf)} if r.rtf is not None else {})},
        }
        if self.record_path:
            out["recorder"] = {"output": str(self.record_path), "topics": list(T.RUN_TOPICS),
                               "metadata_json": json.dumps(self.run_metadata(), sort_keys=True),
                               "use_sim_time": True}
        for role, extra in r.node_params.items():
            if role in out:
                out[role].update({k: float(v) if k in DOUBLE_PARAMS.get(role, ()) and isinstance(v, int)
                                  and not isinstance(v, bool) else v for k, v in extra.items()})
        return out

    # --- processes ----------------------------------------------------------------------------
    def _env(self) -> dict[str, str]:
        env = os.environ.copy()
        env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
        if self.req.domain_id is not None:
            env["ROS_DOMAIN_ID"] = str(self.req.domain_id)
        env["MHEMS_PARENT_PID"] = str(os.getpid())
        env["PYTHONUNBUFFERED"] = "1"
        return env

    def _start(self, role: str, params: dict[str, Any], run_dir: Path, env: dict[str, str]) -> None:
        from mhems_ros import topics as T

        name = {"recorder": T.NODE_RECORDER, "ems": T.NODE_EMS, "player": T.NODE_PLAYER,
                "plant": T.NODE_PLANT}[role]
        pfile = run_dir / f"{role}.params.yaml"
        from mhems_ros.run_id import run_namespace

        # keyed by the fully qualified name: the node lives in the run's namespace
        pfile.write_text(yaml.safe_dump({f"{run_namespace(self.run_id)}/{name}": {"ros__parameters": params}},
                                        sort_keys=True))
        log_path = run_dir / f"{role}.log"
        if role in ("plant", "ems") and self.req.clock == "realtime" and self.cfg.realtime_sched_priority > 0:
            from mhems_ros.sched import ENV

            env = {**env, ENV: str(self.cfg.realtime_sched_priority)}
        from mhems_ros.run_id import remap_args

        cmd = [sys.executable, "-m", MODULES[role], "--ros-args", "-r", f"__node:={name}",
               *remap_args(self.run_id), "--params-file", str(pfile)]
        if self.req.log_level:
            cmd += ["--log-level", self.req.log_level]
        with open(log_path, "wb") as log:
            proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                                    env=env, start_new_session=True)
        self.children[role] = _Child(role, name, proc, log_path)

    def _signal(self, signum: int, _frame: Any) -> None:
        self._stop_signal = signum

    def _stop(self, roles: list[str], grace_s: float) -> None:
        """SIGINT, then SIGTERM, then SIGKILL (to each child's process group)."""
        kids = [self.children[r] for r in roles if r in self.children]
        for sig, wait_s, label in ((signal.SIGINT, grace_s, ""), (signal.SIGTERM, 3.0, "SIGTERM"),
                                   (signal.SIGKILL, 3.0, "SIGKILL")):
            alive = [c for c in kids if c.proc.poll() is None]
            if not alive:
                break
            for c in alive:
                if label:
                    c.forced = label
                try:
                    os.killpg(c.proc.pid, sig)
                except ProcessLookupError:
                    pass
            deadline = time.monotonic() + wait_s
            for c in alive:
                try:
                    c.proc.wait(timeout=max(0.0, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    pass
        for c in kids:  # anything the node itself started and left behind
            try:
                os.killpg(c.proc.pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass
            if c.proc.poll() is None:
                c.proc.wait(timeout=5.0)

    # --- run ------------------------------------------------------------------------------------
    def run(self) -> dict[str, Any]:
        """Start the nodes, wait for the end of the cycle, stop them; returns the summary."""
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.signals import SignalHandlerOptions

        from mhems_interfaces.msg import EmulationStats, PolicyEvent
        from mhems_ros import topics as T
        from mhems_ros.run_id import run_name, run_namespace

        offline = self.offline_fuel_g()
        run_dir = Path(self.req.log_dir) if self.req.log_dir else Path(tempfile.mkdtemp(prefix="mhems-emulate-"))
        run_dir.mkdir(parents=True, exist_ok=True)
        env = self._env()
        # Segments left by processes killed earlier (an EMS or a launcher SIGKILLed in another
        # run): only those no process holds and old enough that no owner is still starting.
        from mhems_ros.shm import DEFAULT_MIN_AGE_S

        self.shm_removed_at_start = clean_shm(None, min_age_s=DEFAULT_MIN_AGE_S)
        shm_before = _shm_names()
        old = {s: signal.signal(s, self._signal) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
        ctx = rclpy.Context()
        outcome = "finished"
        t_launch = time.monotonic()
        try:
            domain = self.req.domain_id if self.req.domain_id is not None else int(env.get("ROS_DOMAIN_ID", "0") or 0)
            rclpy.init(context=ctx, domain_id=domain, signal_handler_options=SignalHandlerOptions.NO)
            node = rclpy.create_node("mhems_launcher", context=ctx, start_parameter_services=False,
                                     namespace=run_namespace(self.run_id))
            node.create_subscription(EmulationStats, run_name(T.TOPIC_STATS, self.run_id), self._on_stats,
                                     T.latched_qos(1))
            node.create_subscription(PolicyEvent, run_name(T.TOPIC_POLICY_EVENTS, self.run_id), self.events.append,
                                     T.latched_qos(self.cfg.qos_event_depth))
            executor = SingleThreadedExecutor(context=ctx)
            executor.add_node(node)
            if self.req.run_id:  # a chosen id may be taken: a fresh random one cannot be
                self._refuse_live_run_id(node, domain)
            params = self.node_parameters()
            for role in ROLES:
                if role in params:
                    self._start(role, params[role], run_dir, env)
            outcome = self._watch(executor, t_launch)
        finally:
            self._cpu = self._cpu_times()
            stop_order = [["plant", "ems", "player"], ["recorder"]]
            self._stop(stop_order[0], self.cfg.launcher_grace_s)
            self._stop(stop_order[1], self.cfg.launcher_recorder_grace_s)
            try:
                rclpy.try_shutdown(context=ctx)
            except Exception:  # noqa: BLE001 - shutting down anyway
                pass
            # the segments of this run's killed children (every child has exited by now)
            removed = clean_shm(_shm_names() - shm_before, min_age_s=1.0)
            for s, h in old.items():
                signal.signal(s, h)
        self.recording = self._recording_result()
        summary = self._summary(outcome, offline, run_dir, removed)
        if not self.req.log_dir and summary["exit_code"] == EXIT_OK:
            shutil.rmtree(run_dir, ignore_errors=True)
            summary["log_dir"] = None
        return summary

    def _recording_result(self) -> dict[str, Any] | None:
        """What the recorder received and lost per topic (from the bag it closed), and whether
        the recording is complete: nothing lost and every step of the reference and the state
        there. None when not recording."""
        if self.record_path is None:
            return None
        from mhems.bag.errors import BagError
        from mhems_ros import topics as T
        from mhems_ros.recording import read_recording

        out: dict[str, Any] = {"received": {}, "lost": {}, "complete": False, "problem": None}
        rec = self.children.get("recorder")
        try:
            out.update(read_recording(self.record_path))
        except (BagError, KeyError, ValueError) as exc:
            out["problem"] = f"the recorder left no account of the recording ({type(exc).__name__}: {exc})"
            return out
        problems = []
        lost = {t: n for t, n in out["lost"].items() if n}
        if lost:
            problems.append("lost " + ", ".join(f"{n} on {t}" for t, n in sorted(lost.items())))
        s = self.stats
        steps = int(s.steps) if s is not None else 0
        expected = {T.TOPIC_REFERENCE: self.series.n_steps if s is not None and s.finished else 0,
                    T.TOPIC_STATE: steps + 1 if s is not None else 0}
        for topic, n in expected.items():
            got = int(out["received"].get(topic, 0))
            if got < n:
                problems.append(f"{topic} has {got} of {n} messages")
                out["lost"][topic] = max(int(out["lost"].get(topic, 0)), n - got)
        if rec is not None and rec.code not in (0, None):
            problems.append(f"the recorder exited with {_describe(rec.code)}")
        out["problem"] = "; ".join(problems) or None
        out["complete"] = not problems
        return out

    def _refuse_live_run_id(self, node: Any, domain: int, discovery_s: float = 5.0) -> None:
        """LaunchError if nodes of another run with this id are live in the domain (looked for
        during ``discovery_s``: DDS discovery of local participants takes about 1 s on an idle
        machine, several on a loaded one; only a chosen ``--run-id`` pays this wait)."""
        from mhems_ros.run_id import live_nodes

        deadline = time.monotonic() + discovery_s
        while time.monotonic() < deadline:
            live = live_nodes(node, self.run_id)
            if live:
                raise LaunchError(
                    f"--run-id {self.run_id}: another run with this id is live on ROS domain {domain} "
                    f"(nodes {', '.join(live[:4])}); choose another id or leave --run-id out for a fresh one")
            time.sleep(0.1)

    def _cpu_times(self) -> dict[str, float | None]:
        """CPU seconds (user + system) each node has used so far (psutil; None if gone)."""
        try:
            import psutil
        except ImportError:
            return {}
        out: dict[str, float | None] = {}
        for c in self.children.values():
            try:
                t = psutil.Process(c.proc.pid).cpu_times()
                out[c.node_name] = round(t.user + t.system, 3)
            except (psutil.Error, OSError):
                out[c.node_name] = None
        return out

    def _on_stats(self, msg: Any) -> None:
        self.stats = msg

    def _timeout_s(self) -> float:
        if self.req.timeout_s:
            return self.req.timeout_s
        n = self.series.n_steps
        run = n * self.series.dt_s / (self.req.rtf or self.cfg.realtime_rtf) if self.req.clock == "realtime" \
            else n * 0.05
        return 2 * self.cfg.start_timeout_s + 1.5 * run + 30.0

    def _watch(self, executor: Any, t_launch: float) -> str:
        from mhems_ros import topics as T

        deadline = t_launch + self._timeout_s()
        while True:
            executor.spin_once(timeout_sec=0.05)
            if self.stats is not None and self.stats.finished:
                return "finished"
            if self._stop_signal:
                return f"interrupted by {signal.Signals(self._stop_signal).name}"
            if time.monotonic() > deadline:
                return f"timed out after {self._timeout_s():.0f} s"
            for c in self.children.values():
                if c.proc.poll() is None or c.exited_early:
                    continue
                c.exited_early = True
                refused = c.code in (T.EXIT_CONFIG, T.EXIT_PEERS)  # refused its configuration
                if c.role in ("ems", "recorder") and not refused:
                    # a crashed EMS: the plant goes on with the fallback; a crashed recorder:
                    # the run goes on with an incomplete bag. Both are reported at the end.
                    continue
                return f"{c.role} node exited ({_describe(c.code)}) before the end of the cycle"

    def _summary(self, outcome: str, offline: float, run_dir: Path, shm_removed: list[str]) -> dict[str, Any]:
        s = self.stats
        dt = self.series.dt_s
        finished = bool(s is not None and s.finished)
        fuel = float(s.fuel_g) if s is not None else None
        status = {}
        failed = []
        for c in self.children.values():
            status[c.node_name] = c.code
            # crashed, refused to start, exited before the end, or had to be killed
            if c.code != 0 or c.exited_early or c.forced:
                failed.append(c.node_name)
        swaps_ok = [e for e in self.events if e.accepted]
        out: dict[str, Any] = {
            "outcome": outcome,
            "finished": finished,
            "run_id": self.run_id,
            "clock": self.req.clock,
            "rtf_requested": self.req.rtf if self.req.clock == "realtime" else None,
            "setting": self.setting.name,
            "cycle": self.series.cycle_name,
            "cycle_sha256": self.series.cycle_sha256,
            "replay": self.req.replay,
            "policy": self.policy_path,
            "policy_sha256": self.policy.sha256,
            "params_sha256": self.params.sha256,
            "fuel_g": fuel,
            "offline_fuel_g": offline,
            "fuel_rel_diff": (abs(fuel - offline) / abs(offline)) if fuel is not None and offline else None,
            "steps": int(s.steps) if s is not None else 0,
            "n_steps": self.series.n_steps,
            "rtf": float(s.rtf) if s is not None else None,
            "loop_time_s": (s.steps * dt / s.rtf) if s is not None and s.rtf > 0 else None,
            "latency_ms_p50": float(s.latency_ms_p50) if s is not None else None,
            "latency_ms_p99": float(s.latency_ms_p99) if s is not None else None,
            "latency_ms_max": float(s.latency_ms_max) if s is not None else None,
            "deadline_misses": int(s.deadline_misses) if s is not None else None,
            "fallback_steps": int(s.fallback_steps) if s is not None else None,
            "infeasible_steps": int(s.infeasible_steps) if s is not None else None,
            "feasible": (s is not None and int(s.infeasible_steps) == 0),
            **_drivability(s),
            "offline_infeasible_steps": getattr(self, "offline_infeasible_steps", None),
            "lookup": self.req.lookup,
            "policy_swaps": int(s.policy_swaps) if s is not None else len(swaps_ok),
            "policy_events": [{"step": int(e.step), "path": e.path, "policy_sha256": e.policy_sha256,
                               "accepted": bool(e.accepted), "reason": e.reason} for e in self.events],
            "record": str(self.record_path) if self.record_path else None,
            "record_complete": None if self.recording is None else self.recording["complete"],
            "record_received": None if self.recording is None else self.recording["received"],
            "record_lost": None if self.recording is None else self.recording["lost"],
            "record_problem": None if self.recording is None else self.recording["problem"],
            "max_misses": self.max_misses,
            "exit_status": status,
            "cpu_s": getattr(self, "_cpu", {}),
            "failed_nodes": failed,
            "forced_stop": {c.node_name: c.forced for c in self.children.values() if c.forced},
            "shm_segments_removed": len(shm_removed),
            "shm_segments_removed_at_start": len(getattr(self, "shm_removed_at_start", [])),
            "domain_id": self.req.domain_id,
            "log_dir": str(run_dir),
        }
        problems = []
        if s is not None and int(s.infeasible_steps) > 0:
            problems.append(f"{int(s.infeasible_steps)} infeasible steps")  # the demand was not met
        if s is not None and int(s.deadline_misses) > self.max_misses:
            problems.append(f"{int(s.deadline_misses)} deadline misses (more than --max-misses {self.max_misses}; "
                            f"achieved rtf {float(s.rtf):.1f})")
        if self.recording is not None and not self.recording["complete"]:
            problems.append(f"incomplete recording: {self.recording['problem']}")
        out["problems"] = problems
        if outcome.startswith("interrupted"):
            code = EXIT_INTERRUPTED
        elif not finished or failed or problems:
            code = EXIT_FAILED
        else:
            code = EXIT_OK
        out["exit_code"] = code
        out["log_tail"] = {c.node_name: _tail(c.log_path) for c in self.children.values()
                           if c.node_name in failed} if failed else {}
        return out


def _describe(code: int | None) -> str:
    if code is None:
        return "running"
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exit code {code}"


def _tail(path: Path, n: int = 15) -> list[str]:
    try:
        return path.read_text(errors="replace").splitlines()[-n:]
    except OSError:
        return []


def _drivability(s: Any) -> dict[str, Any]:
    """The drivability figures of the plant's ``EmulationStats`` (mhems.drivability; None: unknown)."""
    if s is None:
        return dict.fromkeys(("engine_starts", "engine_starts_per_km", "mode_switches", "min_engine_on_s",
                              "min_engine_off_s"))
    nan_none = lambda x: None if x != x else float(x)  # noqa: E731  (NaN: no complete interval)
    return {"engine_starts": int(s.engine_starts), "engine_starts_per_km": float(s.engine_starts_per_km),
            "mode_switches": int(s.mode_switches), "min_engine_on_s": nan_none(s.min_engine_on_s),
            "min_engine_off_s": nan_none(s.min_engine_off_s)}


def format_summary(s: dict[str, Any]) -> str:
    """The human-readable table of ``mhems emulate``."""
    def f(x: Any, fmt: str) -> str:
        return "-" if x is None else format(x, fmt)

    lines = [f"mhems emulate: {s['cycle']} | {s['setting']} | {s['clock']}"
             + (f" at rtf {s['rtf_requested']:g}" if s.get("rtf_requested") else "")
             + (f" | replay of {s['replay']}" if s.get("replay") else "") + f" | {s['outcome']}"]
    rows = [
        ("fuel", f"{f(s['fuel_g'], '.4f')} g   (offline forward simulation {f(s['offline_fuel_g'], '.4f')} g, "
                 f"rel. diff {f(s['fuel_rel_diff'], '.1e')})"),
        ("steps", f"{s['steps']} / {s['n_steps']}"),
        ("real-time factor", f"{f(s['rtf'], '.1f')}  (loop {f(s['loop_time_s'], '.3f')} s)"),
        ("latency p50/p99/max", f"{f(s['latency_ms_p50'], '.3f')} / {f(s['latency_ms_p99'], '.3f')} / "
                                f"{f(s['latency_ms_max'], '.3f')} ms"),
        ("deadline misses", f(s["deadline_misses"], "d")),
        ("fallback steps", f(s["fallback_steps"], "d")),
        ("infeasible steps", f(s["infeasible_steps"], "d") + ("" if not s["infeasible_steps"] else
                                                              "  INFEASIBLE: the demand was not met")),
        ("engine starts", f"{f(s['engine_starts'], 'd')}  ({f(s['engine_starts_per_km'], '.2f')} per km; mode "
                          f"switches {f(s['mode_switches'], 'd')}; shortest engine on / off "
                          f"{f(s['min_engine_on_s'], 'g')} / {f(s['min_engine_off_s'], 'g')} s)"),
        ("policy swaps", f(s["policy_swaps"], "d")),
        ("policy", f"{s['policy']} (sha256 {s['policy_sha256'][:12]})"),
        ("record", (s["record"] or "off") + ("" if s.get("record_complete") in (None, True) else
                                             f"  INCOMPLETE: {s['record_problem']}")),
        ("nodes", ", ".join(f"{k} {_describe(v)}" for k, v in s["exit_status"].items())),
    ]
    for e in s["policy_events"]:
        rows.append(("policy event", f"step {e['step']}: {'accepted' if e['accepted'] else 'refused'} "
                                     f"{e['path']}" + ("" if e["accepted"] else f" ({e['reason']})")))
    for p in s.get("problems", []):
        rows.append(("FAILED", p))
    if s["failed_nodes"]:
        rows.append(("FAILED", ", ".join(s["failed_nodes"]) + (f"; logs in {s['log_dir']}" if s["log_dir"] else "")))
    w = max(len(r[0]) for r in rows)
    lines += [f"  {k:<{w}}  {v}" for k, v in rows]
    for name, tail in s.get("log_tail", {}).items():
        lines.append(f"  --- last lines of {name}:")
        lines += [f"    {t}" for t in tail]
    return "\n".join(lines)


def emulate(req: EmulationRequest) -> dict[str, Any]:
    """Run one emulation; returns the summary dict (``exit_code`` inside)."""
    return Launcher(req).run()


__all__ = ["EmulationRequest", "LaunchError", "Launcher", "clean_shm", "default_record_path", "emulate",
           "format_summary", "stale_shm"]
