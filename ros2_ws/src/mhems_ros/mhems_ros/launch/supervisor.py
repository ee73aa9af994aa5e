"""The process side of ``mhems emulate``: starts the nodes of a ``RunConfig`` as separate
processes, watches them and the plant's statistics, stops them, cleans up after them.

Each node runs in its own session with ``MHEMS_PARENT_PID`` (a node gets SIGINT if the
launcher dies, even by SIGKILL). The supervisor waits for the plant's final
``EmulationStats``, then stops the nodes (SIGINT, then SIGTERM and SIGKILL after a grace
period; the recorder last, with a longer grace, so that it closes its file) and removes the
Fast DDS shared-memory segments its killed children left (``mhems_ros.transport.shm``; stale segments
of earlier runs are removed at start as well).

Start order and gating: the plant does not take step 0 before the EMS and player are
matched and (when recording) the recorder has subscribed to every topic of the run
(plant parameter ``wait_for_nodes``), so the bag holds the run from step 0. A node that
exits on its own before the end is reported; the run goes on while the plant can still
finish the cycle (a dead EMS: the plant falls back).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from mhems.names import NODES, TOPIC_EMS_STATS, TOPIC_POLICY_EVENTS, TOPIC_REFERENCE, TOPIC_STATE, TOPIC_STATS
from mhems_ros.transport import network
from mhems_ros.errors import LaunchError
from mhems_ros.transport.live import NODE_LIVE
from mhems_ros.transport.process import EXIT_CONFIG, EXIT_PEERS, STOP_FLUSH_ENV, STOP_GRACE_ENV
from mhems_ros.transport.qos import latched_qos
from mhems_ros.launch.run_config import MODULES, ROLES, RunConfig
from mhems_ros.transport.run_id import remap_args, run_name, run_namespace
from mhems_ros.transport.sched import ENV as SCHED_ENV
from mhems_ros.transport.shm import DEFAULT_MIN_AGE_S, clean_stale, shm_names


@dataclass
class Child:
    """A node process."""

    role: str
    node_name: str
    proc: subprocess.Popen
    log_path: Path
    exited_early: bool = False
    forced: str = ""  # "SIGTERM" / "SIGKILL" when SIGINT was not enough

    @property
    def code(self) -> int | None:
        return self.proc.returncode


@dataclass
class RunResult:
    """What a supervised run left: the outcome, the plant's last statistics, the policy events,
    the node processes, their CPU seconds, the recording's account, the removed segments."""

    outcome: str
    stats: Any
    events: list[Any]
    children: dict[str, Child]
    cpu_s: dict[str, float | None]
    recording: dict[str, Any] | None
    run_dir: Path
    shm_removed: list[str] = field(default_factory=list)
    shm_removed_at_start: list[str] = field(default_factory=list)
    ems_stats: Any = None  # the EMS's final statistics (/mhems/ems_stats), None if it sent none


def describe_exit(code: int | None) -> str:
    """``running``, ``exit code N`` or ``killed by SIGNAME``."""
    if code is None:
        return "running"
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exit code {code}"


def last_message(log_path: Path, max_chars: int = 300) -> str:
    """The last non-blank line of a node's log (its exception or its error), cut to
    ``max_chars``; "" if there is none."""
    try:
        with open(log_path, "rb") as f:
            f.seek(0, os.SEEK_END)
            f.seek(max(0, f.tell() - 8192))
            tail = f.read().decode("utf-8", errors="replace")
    except OSError:
        return ""
    lines = [ln.strip() for ln in tail.splitlines() if ln.strip()]
    return lines[-1][:max_chars] if lines else ""

#: How long a finished run waits for the EMS's final statistics after the plant's [s].
EMS_STATS_WAIT_S = 1.0


class Supervisor:
    """Runs one ``RunConfig``: :meth:`run` (blocking) returns its ``RunResult``."""

    def __init__(self, config: RunConfig) -> None:
        self.config = config
        self.children: dict[str, Child] = {}
        self.stats: Any = None
        self.ems_stats: Any = None
        self.events: list[Any] = []
        self._stop_signal = 0

    def _shared_memory(self) -> bool:
        """Whether the run's participants keep Fast DDS's shared memory: all but those of a
        real-time run with ``realtime.dds_transport: udp-loopback`` (docs/EMULATION.md, "A
        participant joining mid-run")."""
        return not (self.config.req.clock == "realtime" and self.config.cfg.realtime.dds_transport == "udp-loopback")

    def _env(self) -> dict[str, str]:
        env = os.environ.copy()
        env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
        # every node binds to the loopback only (mhems_ros.transport.network; MHEMS_NETWORK=any: as is)
        env = network.dds_env(env, shared_memory=self._shared_memory())
        if self.config.req.domain_id is not None:
            env["ROS_DOMAIN_ID"] = str(self.config.req.domain_id)
        env["MHEMS_PARENT_PID"] = str(os.getpid())
        env["PYTHONUNBUFFERED"] = "1"
        return env

    def _start(self, role: str, params: dict[str, Any], run_dir: Path, env: dict[str, str]) -> None:
        name = NODES.get(role) or NODE_LIVE
        pfile = run_dir / f"{role}.params.yaml"
        # keyed by the fully qualified name: the node lives in the run's namespace
        pfile.write_text(yaml.safe_dump({f"{run_namespace(self.config.run_id)}/{name}": {"ros__parameters": params}},
                                        sort_keys=True))
        log_path = run_dir / f"{role}.log"
        rt = self.config.cfg.realtime
        launcher = self.config.cfg.launcher
        # the node bounds its own teardown within the grace it gets here (process.arm_teardown_watchdog)
        env = {**env, STOP_GRACE_ENV: str(launcher.recorder_grace_s if role == "recorder" else launcher.grace_s),
               # a stopping node's last samples matter only to a recorder or a live viewer
               STOP_FLUSH_ENV: "1" if self.config.record_path is not None or self.config.live_port is not None
               else "0"}
        if self.config.req.clock == "realtime":
            if role in ("plant", "ems") and rt.sched_priority > 0:
                env = {**env, SCHED_ENV: str(rt.sched_priority)}
        cmd = [sys.executable, "-m", MODULES[role], "--ros-args", "-r", f"__node:={name}",
               *remap_args(self.config.run_id), "--params-file", str(pfile)]
        if self.config.req.log_level:
            cmd += ["--log-level", self.config.req.log_level]
        with open(log_path, "wb") as log:
            proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                                    env=env, start_new_session=True)
        self.children[role] = Child(role, name, proc, log_path)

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
            if sig == signal.SIGKILL:  # their stacks first, into their logs: what hung (process.py)
                for c in alive:
                    try:
                        os.kill(c.proc.pid, signal.SIGUSR1)
                    except ProcessLookupError:
                        pass
                time.sleep(0.3)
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
    def run(self) -> RunResult:
        """Start the nodes, wait for the end of the cycle (or a failure, a signal, the
        timeout), stop them, and collect what happened."""
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.signals import SignalHandlerOptions

        from mhems_interfaces.msg import EmulationStats, PolicyEvent

        req, cfg, run_id = self.config.req, self.config.cfg, self.config.run_id
        run_dir = Path(req.log_dir) if req.log_dir else Path(tempfile.mkdtemp(prefix="mhems-emulate-"))
        run_dir.mkdir(parents=True, exist_ok=True)
        env = self._env()
        # Segments left by processes killed earlier (an EMS or a launcher SIGKILLed in another
        # run): only those no process holds and old enough that no owner is still starting.
        removed_at_start = clean_stale(None, min_age_s=DEFAULT_MIN_AGE_S)
        shm_before = shm_names()
        old = {s: signal.signal(s, self._signal) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
        ctx = rclpy.Context()
        outcome = "finished"
        t_launch = time.monotonic()
        try:
            domain = req.domain_id if req.domain_id is not None else int(env.get("ROS_DOMAIN_ID", "0") or 0)
            # the launcher's own participant binds to the loopback too, with its nodes' transports
            with network.loopback_environ(shared_memory=self._shared_memory()):
                rclpy.init(context=ctx, domain_id=domain, signal_handler_options=SignalHandlerOptions.NO)
                node = rclpy.create_node("mhems_launcher", context=ctx, start_parameter_services=False,
                                         namespace=run_namespace(run_id))
            node.create_subscription(EmulationStats, run_name(TOPIC_STATS, run_id), self._on_stats, latched_qos(1))
            node.create_subscription(EmulationStats, run_name(TOPIC_EMS_STATS, run_id), self._on_ems_stats,
                                     latched_qos(cfg.qos.event_depth))
            node.create_subscription(PolicyEvent, run_name(TOPIC_POLICY_EVENTS, run_id), self.events.append,
                                     latched_qos(cfg.qos.event_depth))
            executor = SingleThreadedExecutor(context=ctx)
            executor.add_node(node)
            if req.run_id:  # a chosen id may be taken: a fresh random one cannot be
                self._refuse_live_run_id(node, domain)
            params = self.config.node_parameters()
            if "live" in params:  # before the nodes start: a viewer can connect at once
                print(f"mhems emulate: live on ws://{self.config.live_host}:{self.config.live_port} "
                      f"(run {run_id}; Foxglove: Open connection > Foxglove WebSocket)", file=sys.stderr, flush=True)
            for role in ROLES:
                if role in params:
                    self._start(role, params[role], run_dir, env)
            outcome = self._watch(executor, t_launch)
            if outcome == "finished":
                self._await_ems_stats(executor)
        finally:
            cpu = self._cpu_times()
            self._stop(["plant", "ems", "player", "live"], cfg.launcher.grace_s)
            self._stop(["recorder"], cfg.launcher.recorder_grace_s)
            # The launcher's own participant goes before the clean: it maps the ports of the
            # nodes it talked to, and a file a live process maps is held, so the clean would
            # keep a killed node's ports. A participant lives until its context is destroyed,
            # not merely shut down.
            for close in (lambda: executor.shutdown(), lambda: node.destroy_node(),
                          lambda: rclpy.try_shutdown(context=ctx), ctx.destroy):
                try:
                    close()
                except Exception:  # noqa: BLE001 - shutting down anyway (or never made)
                    pass
            # the segments of this run's killed children (every child has exited by now)
            removed = clean_stale(shm_names() - shm_before, min_age_s=1.0)
            for s, h in old.items():
                signal.signal(s, h)
        return RunResult(outcome=outcome, stats=self.stats, events=list(self.events), children=dict(self.children),
                         cpu_s=cpu, recording=self._recording_result(), run_dir=run_dir,
                         shm_removed=removed, shm_removed_at_start=removed_at_start, ems_stats=self.ems_stats)

    def _recording_result(self) -> dict[str, Any] | None:
        """What the recorder received and lost per topic (from the bag it closed), and whether
        the recording is complete: nothing lost and every step of the reference and the state
        there. None when not recording."""
        if self.config.record_path is None:
            return None
        from mhems.bag.errors import BagError
        from mhems_ros.transport.recording import read_recording

        out: dict[str, Any] = {"received": {}, "lost": {}, "complete": False, "problem": None}
        rec = self.children.get("recorder")
        try:
            out.update(read_recording(self.config.record_path))
        except (BagError, KeyError, ValueError) as exc:
            out["problem"] = f"the recorder left no account of the recording ({type(exc).__name__}: {exc})"
            return out
        problems = []
        lost = {t: n for t, n in out["lost"].items() if n}
        if lost:
            problems.append("lost " + ", ".join(f"{n} on {t}" for t, n in sorted(lost.items())))
        s = self.stats
        steps = int(s.steps) if s is not None else 0
        expected = {TOPIC_REFERENCE: self.config.series.n_steps if s is not None and s.finished else 0,
                    TOPIC_STATE: steps + 1 if s is not None else 0}
        for topic, n in expected.items():
            got = int(out["received"].get(topic, 0))
            if got < n:
                problems.append(f"{topic} has {got} of {n} messages")
                out["lost"][topic] = max(int(out["lost"].get(topic, 0)), n - got)
        if rec is not None and rec.code not in (0, None):
            problems.append(f"the recorder exited with {describe_exit(rec.code)}")
        out["problem"] = "; ".join(problems) or None
        out["complete"] = not problems
        return out

    def _refuse_live_run_id(self, node: Any, domain: int, discovery_s: float = 5.0) -> None:
        """LaunchError if nodes of another run with this id are live in the domain (looked for
        during ``discovery_s``: DDS discovery of local participants takes about 1 s on an idle
        machine, several on a loaded one; only a chosen ``--run-id`` pays this wait)."""
        from mhems_ros.transport.run_id import live_nodes

        deadline = time.monotonic() + discovery_s
        while time.monotonic() < deadline:
            live = live_nodes(node, self.config.run_id)
            if live:
                raise LaunchError(
                    f"--run-id {self.config.run_id}: another run with this id is live on ROS domain {domain} "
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

    def _on_ems_stats(self, msg: Any) -> None:
        if msg.finished:
            self.ems_stats = msg

    def _await_ems_stats(self, executor: Any, wait_s: float = EMS_STATS_WAIT_S) -> None:
        """The EMS publishes its final statistics when it sees the plant's last state, just
        after the plant's: wait for them a moment (a run without a recording has no other
        source of the preview fallbacks and the decision times)."""
        ems = self.children.get("ems")
        deadline = time.monotonic() + wait_s
        while self.ems_stats is None and ems is not None and ems.proc.poll() is None and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)

    def _watch(self, executor: Any, t_launch: float) -> str:
        deadline = t_launch + self.config.timeout_s()
        while True:
            executor.spin_once(timeout_sec=0.05)
            if self.stats is not None and self.stats.finished:
                return "finished"
            if self._stop_signal:
                return f"interrupted by {signal.Signals(self._stop_signal).name}"
            if time.monotonic() > deadline:
                return f"timed out after {self.config.timeout_s():.0f} s"
            for c in self.children.values():
                if c.proc.poll() is None or c.exited_early:
                    continue
                c.exited_early = True
                refused = c.code in (EXIT_CONFIG, EXIT_PEERS)  # refused its configuration
                if self.stats is None:  # before the plant's first step: the run cannot start
                    return (f"{c.role} node exited ({describe_exit(c.code)}) at start"
                            + (f": {last_message(c.log_path)}" if last_message(c.log_path) else ""))
                if c.role in ("ems", "recorder", "live") and not refused:
                    # a crashed EMS: the plant goes on with the fallback; a crashed recorder:
                    # the run goes on with an incomplete bag. Both are reported at the end.
                    continue
                return f"{c.role} node exited ({describe_exit(c.code)}) before the end of the cycle"


__all__ = ["Child", "RunResult", "Supervisor", "describe_exit", "last_message"]
