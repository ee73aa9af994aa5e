"""The run configuration of ``mhems emulate``: what was asked (``EmulationRequest``), checked
and turned into every node's ROS parameters and the recording's metadata (``RunConfig``).

Pure: no process is started and rclpy is not imported, so a bad option, a policy or strategy
that does not fit the run, or an unwritable recording path is an error (``LaunchError``,
``PolicyError``, ... all ``MhemsError``: exit 2) before anything runs. The supervisor
(``mhems_ros.launch.supervisor``) runs what this describes; ``mhems_ros.launch.report`` summarises it.
"""

from __future__ import annotations

import datetime as _dt
import functools
import json
import math
import os
import re
import subprocess
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mhems.errors import MhemsError
from mhems.paths import REPO_ROOT
from mhems_ros.errors import LaunchError
from mhems_ros.core.previews import (DEFAULT_HORIZON_S, PREVIEW_STRATEGIES, PreviewedController, preview_strategy_options,
                                previews_from_bag, provider_options)
from mhems.names import CLOCK_MODES, NODE_RECORDER, RUN_TOPICS, TOPIC_PREVIEW
from mhems_ros.transport.live import NODE_LIVE

#: start order of the nodes (the plant last: it waits for the others)
ROLES = ("recorder", "live", "ems", "player", "plant")
MODULES = {
    "recorder": "mhems_ros.nodes.recorder",
    "live": "mhems_ros.nodes.live_bridge",
    "ems": "mhems_ros.nodes.ems",
    "player": "mhems_ros.nodes.cycle_player",
    "plant": "mhems_ros.nodes.plant",
}

@functools.lru_cache(maxsize=None)
def node_parameters(role: str) -> frozenset[str]:
    """The ROS parameters the node of ``role`` declares, plus rclpy's own ``use_sim_time``:
    the literal names of the ``declare_parameter("name", ...)`` calls in its module's source.

    Read from the source (about 20 ms for the four nodes) rather than by importing the node,
    which would import rclpy and the node's dependencies in the launcher (a second or more),
    and rather than from a copied table, which would fall behind the nodes. A node must
    therefore declare each parameter under a literal name (every node does).
    """
    import ast
    import importlib.util

    spec = importlib.util.find_spec(MODULES[role])
    if spec is None or not spec.origin:
        return frozenset()
    tree = ast.parse(Path(spec.origin).read_text(encoding="utf-8"))
    names = {n.args[0].value for n in ast.walk(tree)
             if isinstance(n, ast.Call) and getattr(n.func, "attr", None) == "declare_parameter" and n.args
             and isinstance(n.args[0], ast.Constant) and isinstance(n.args[0].value, str)}
    return frozenset(names | {"use_sim_time"})


#: What ``--log-dir DIR`` holds (an existing DIR may hold only these: the logs of an earlier run).
LOG_DIR_FILES = ("*.log", "*.params.yaml")


def _ros_value(value: Any) -> bool:
    """Whether ``value`` is a ROS parameter value: a bool, int, float or string, or a list of
    one of them (``--set ems.delay_ms=[1, {a: b}]`` is not)."""
    scalar = (bool, int, float, str)
    if isinstance(value, scalar):
        return True
    return isinstance(value, list) and bool(value) and all(isinstance(v, scalar) for v in value) \
        and len({bool if isinstance(v, bool) else float if isinstance(v, (int, float)) else str
                 for v in value}) == 1


def check_node_params(node_params: dict[str, dict[str, Any]]) -> None:
    """``--set`` names a node of the run, a parameter it declares and a ROS value.

    Raises
    ------
    LaunchError
        Naming the node, the parameter and the known parameters (or the value).
    """
    from mhems.errors import short_repr

    unknown = sorted(set(node_params) - set(ROLES))
    if unknown:
        raise LaunchError(f"--set: unknown node {unknown[0]!r}; expected one of {', '.join(ROLES)}")
    for role, values in node_params.items():
        known = node_parameters(role)
        for name, value in values.items():
            if known and name not in known:  # empty: the node is not installed, which the run reports
                raise LaunchError(f"--set {role}.{name}: the {role} node has no parameter {name!r} "
                                  f"(known: {', '.join(sorted(known))})")
            if not _ros_value(value):
                raise LaunchError(f"--set {role}.{name}: {short_repr(value)} is not a ROS parameter value "
                                  f"(a bool, number or string, or a list of one kind of them)")


#: double-typed ROS parameters of the nodes: ``--set plant.rtf=50`` passes 50.0, not the
#: integer ROS would refuse for a double parameter
DOUBLE_PARAMS = {
    "plant": {"rtf", "deadline_fraction", "command_timeout_s", "stats_period_s", "start_timeout_s"},
    "ems": {"delay_ms", "start_timeout_s", "horizon_s", "preview_wait_s"},
    "player": {"start_timeout_s", "speed_noise_m_s", "horizon_s", "preview_sigma_kmh"},
    "recorder": {"flush_period_s", "discovery_period_s"},
}


@dataclass
class EmulationRequest:
    """What ``mhems emulate`` was asked to run."""

    setting: str
    #: the strategy's file: a policy (dp-policy), a strategy file, a thresholds YAML (rule-based)
    policy: str | None = None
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
    #: the EMS strategy (``mhems.strategies`` registry name)
    strategy: str = "dp-policy"
    #: the driver's speed error (standard deviation [m/s], seeded): the player's reference
    #: deviates from the cycle (``mhems.cycles.perturb_speed``); 0: the cycle as it is
    speed_noise_m_s: float = 0.0
    speed_noise_seed: int = 0
    #: replace an existing --record file of another kind (``mhems.outputs``; never an input)
    force: bool = False
    #: the route preview provider (``mhems.preview`` registry name) the player publishes; None: none
    preview: str | None = None
    #: the preview horizon [s] (a whole number of steps); None: 15 s, or the replayed bag's
    horizon_s: float | None = None
    #: the provider's options (None: its default): noisy's seed and error at 15 s [km/h], the
    #: route's JSON file (markov takes --policy, the sdp strategy file, as its chain)
    preview_seed: int | None = None
    preview_sigma_kmh: float | None = None
    route_file: str | None = None
    #: ``--live [HOST:]PORT``: serve the run to Foxglove (``mhems_ros.transport.live``); None: no bridge
    live: str | None = None


def git_revision() -> str | None:
    """``git rev-parse HEAD`` of the checkout (``-dirty`` with local changes), or None."""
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


class RunConfig:
    """A checked ``EmulationRequest``: the setting, plant, reference, strategy, node config
    and recording path of one run."""

    def __init__(self, req: EmulationRequest) -> None:
        from mhems.cycles import load_cycle
        from mhems.params import load_plant_params
        from mhems.settings import get_setting
        from mhems.strategies import check_name, make_strategy
        from mhems_ros.core.node_config import load_node_config
        from mhems_ros.core.references import series_from_bag, series_from_cycle
        from mhems_ros.transport.run_id import check_run_id, new_run_id

        self.req = req
        if req.clock not in CLOCK_MODES:
            raise LaunchError(f"--clock: unknown mode {req.clock!r}; expected one of {', '.join(CLOCK_MODES)}")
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
        if not (req.speed_noise_m_s >= 0.0 and math.isfinite(req.speed_noise_m_s)):
            raise LaunchError(f"--speed-noise: must be >= 0 m/s, got {req.speed_noise_m_s}")
        if req.speed_noise_m_s and req.replay:
            raise LaunchError("--speed-noise applies to --cycle, not to a replayed reference")
        check_node_params(req.node_params)
        if req.timeout_s is not None and not (math.isfinite(req.timeout_s) and req.timeout_s > 0):
            raise LaunchError(f"--timeout: must be a positive number of seconds, got {req.timeout_s}")
        self.strategy_name = check_name(req.strategy)
        self.cfg = load_node_config(req.nodes_file)
        self.run_id = check_run_id(req.run_id) if req.run_id else new_run_id()
        if req.max_misses is not None and req.max_misses < 0:
            raise LaunchError(f"--max-misses: must be >= 0, got {req.max_misses}")
        self.max_misses = req.max_misses if req.max_misses is not None else self.cfg.realtime.max_deadline_misses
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
            if req.speed_noise_m_s:
                from mhems.cycles import perturb_speed

                cycle = perturb_speed(cycle, req.speed_noise_m_s, req.speed_noise_seed)
            self.series = series_from_cycle(cycle)
            self.cycle_arg = str(Path(cycle.path)) if Path(req.cycle).suffix or os.sep in req.cycle else req.cycle
            self.sim_cycle = cycle
        self._check_outputs()
        self.policy_path = str(Path(req.policy).expanduser().resolve()) if req.policy else ""
        if self.strategy_name == "dp-policy" and not self.policy_path:
            raise LaunchError("--policy: the dp-policy strategy needs a policy file (mhems solve --out FILE)")
        if self.strategy_name != "dp-policy" and req.lookup != "lookahead":
            raise LaunchError(f"--lookup applies to --strategy dp-policy, not {self.strategy_name}")
        self._configure_preview()
        self.live_host: str | None = None
        self.live_port: int | None = None
        if req.live is not None:
            from mhems_ros.transport.live import parse_live_address, resolve_port

            self.live_host, port = parse_live_address(req.live)
            self.live_port = resolve_port(self.live_host, port)  # 0: a free port, known before the start
        options = {"lookup": req.lookup, "cycle_sha256": self.series.cycle_sha256,
                   "cycle_name": self.series.cycle_name, "cycle_n_steps": self.series.n_steps} \
            if self.strategy_name == "dp-policy" else \
            preview_strategy_options(self.strategy_name, self.horizon_steps)
        self.strategy = make_strategy(self.strategy_name, self.params, policy=self.policy_path or None, **options)
        if self.strategy.cycle_sha256 is not None and self.strategy.cycle_sha256 != self.series.cycle_sha256:
            from mhems.errors import PolicyError

            raise PolicyError(f"{self.policy_path}: solved for cycle sha256 {self.strategy.cycle_sha256[:12]}, "
                              f"the run plays {self.series.cycle_name} ({self.series.cycle_sha256[:12]})")
        self.policy = getattr(self.strategy, "policy", None)  # dp-policy's Policy
        self.strategy_sha256 = self.strategy.sha256
        if self.params.simulation.time_step_s != self.series.dt_s:
            raise LaunchError(f"the reference steps by {self.series.dt_s} s but the plant's "
                              f"simulation.time_step_s is {self.params.simulation.time_step_s} s")
        self.record_path: Path | None = None
        if not req.no_record:
            import importlib.util

            if importlib.util.find_spec(MODULES["recorder"]) is None:
                raise LaunchError("the MCAP recorder (mhems_ros.nodes.recorder) is not installed; "
                                  "use --no-record")
            # checked by _check_outputs; not resolved: a link at --record is replaced, never followed
            self.record_path = Path(os.path.abspath(Path(req.record).expanduser())) if req.record else \
                default_record_path(self.series.cycle_name, self.setting.name)
            self.record_path.parent.mkdir(parents=True, exist_ok=True)
            if self.record_path.is_symlink():  # only with --force (_check_outputs): the recorder writes in
                self.record_path.unlink()      # place, so the link goes, its target stays as it was

    def _configure_preview(self) -> None:
        """The run's route preview, checked before any node starts: the provider (made once
        here, so an unknown name or option is an error now; also the offline run's), or the
        replayed bag's recorded previews; the horizon in steps; ``mpc`` needs one."""
        from mhems.preview import check_provider_name, horizon_steps_of, make_provider

        req = self.req
        dt = self.series.dt_s
        given = [f for f, v in (("--preview-seed", req.preview_seed), ("--preview-sigma-kmh", req.preview_sigma_kmh),
                                ("--route", req.route_file)) if v is not None]
        self.provider: Any = None
        self.provider_options: dict[str, Any] = {}
        if req.replay:
            if req.preview or given:
                raise LaunchError(f"{'--preview' if req.preview else given[0]}: a replay plays the previews recorded "
                                  f"in {req.replay}; leave the preview options out")
            self.provider = previews_from_bag(req.replay)
            if self.provider is None and self.strategy_name in PREVIEW_STRATEGIES:
                raise LaunchError(f"--strategy {self.strategy_name}: needs a route preview, and {req.replay} has no "
                                  f"{TOPIC_PREVIEW} (record the run with --preview NAME)")
            if self.provider is not None:
                if abs(self.provider.step_s - dt) > 1e-9:
                    raise LaunchError(f"{req.replay}: the recorded previews step by {self.provider.step_s} s, the "
                                      f"reference by {dt} s")
                bag_h = self.provider.horizon_steps
                if req.horizon_s is not None and horizon_steps_of(req.horizon_s, dt) != bag_h:
                    raise LaunchError(f"--horizon {req.horizon_s:g}: the previews of {req.replay} have "
                                      f"{bag_h} steps ({bag_h * dt:g} s)")
            self.horizon_steps = self.provider.horizon_steps if self.provider is not None else \
                horizon_steps_of(req.horizon_s if req.horizon_s is not None else DEFAULT_HORIZON_S, dt)
        else:
            if not req.preview:
                if self.strategy_name in PREVIEW_STRATEGIES:
                    raise LaunchError(f"--strategy {self.strategy_name}: needs a route preview: give --preview NAME "
                                      f"(e.g. perfect) and --horizon S")
                if req.horizon_s is not None or given:
                    raise LaunchError(f"{'--horizon' if req.horizon_s is not None else given[0]}: applies with "
                                      f"--preview NAME")
            self.horizon_steps = horizon_steps_of(req.horizon_s if req.horizon_s is not None else DEFAULT_HORIZON_S,
                                                  dt)
            if req.preview:
                check_provider_name(req.preview)
                strategy_file = self.policy_path if req.preview == "markov" else ""
                if req.preview == "markov" and not strategy_file:
                    raise LaunchError("--preview markov: forecasts with the Markov chain of an sdp strategy file: "
                                      "give it as --policy")
                self.provider_options = provider_options(req.preview_seed, req.preview_sigma_kmh,
                                                         req.route_file or "", strategy_file)
                self.provider = make_provider(req.preview, self.sim_cycle, self.horizon_steps,
                                              **self.provider_options)

    def _check_outputs(self) -> None:
        """The output rule (``mhems.outputs``) for --record and --log-dir, before any node
        starts: never an input (cycle, bag, policy, parameter files), never through a link,
        never an existing file of another kind (--force: replaced), never a folder for a file."""
        from mhems.outputs import check_outputs, plant_inputs

        req = self.req
        inputs = [getattr(self.sim_cycle, "path", None) if req.cycle else None, req.replay, req.policy,
                  req.nodes_file, self.cfg.source, *plant_inputs(req.params)]
        record = None if req.no_record or not req.record else Path(req.record).expanduser()
        check_outputs([(record, "bag", "--record"),
                       (req.log_dir, "dir", "--log-dir", {"members": LOG_DIR_FILES})], inputs=inputs, force=req.force)

    # --- offline reference ----------------------------------------------------------------
    def offline_run(self) -> tuple[float, int]:
        """(fuel [g], infeasible steps) of the offline forward simulation of the same
        strategy on the same reference (``mhems.simulate.simulate``)."""
        from mhems.simulate import simulate

        # a preview strategy gets each step's preview first, as in the EMS node
        controller = PreviewedController(self.strategy, self.provider) \
            if getattr(self.strategy, "needs_preview", False) else self.strategy.controller()
        tr = simulate(self.sim_cycle, self.params, self.setting.initial_state(self.params), controller)
        return tr.fuel_g, len(tr.infeasible_steps)

    # --- node configuration ---------------------------------------------------------------
    def run_metadata(self) -> dict[str, Any]:
        """The recording's metadata (``mhems bag info``)."""
        return {
            "tool": "mhems emulate",
            "run_id": self.run_id,
            "setting": self.setting.name,
            "powertrain": self.setting.powertrain,
            "clock": self.req.clock,
            "rtf": self.req.rtf if self.req.clock == "realtime" else None,
            "cycle": self.series.cycle_name,
            "cycle_sha256": self.series.cycle_sha256,
            "cycle_source": self.series.source,
            "speed_noise_m_s": self.req.speed_noise_m_s or None,
            "speed_noise_seed": self.req.speed_noise_seed if self.req.speed_noise_m_s else None,
            "n_steps": self.series.n_steps,
            "replay": self.req.replay,
            "strategy": self.strategy_name,
            "preview": self.provider.name if self.provider is not None else None,
            "preview_horizon_s": self.horizon_steps * self.series.dt_s if self.provider is not None else None,
            "preview_options": self.provider_options or None,
            "preview_source": "recorded" if self.req.replay and self.provider is not None else None,
            "policy_path": self.policy_path or None,
            "policy_sha256": self.strategy_sha256,
            "policy_metadata": {k: v for k, v in self.policy.metadata.items() if k != "summary"}
            if self.policy is not None else None,
            "params_sha256": self.params.sha256,
            "params_source": self.params.source,
            "nodes_file": self.cfg.source,
            "git_revision": git_revision(),
            "created_utc": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        }

    def node_parameters(self) -> dict[str, dict[str, Any]]:
        """role -> ROS parameters of its node."""
        r = self.req
        params_file = str(Path(self.params.source).resolve())  # the nodes may run elsewhere
        common = {"nodes_file": str(Path(self.cfg.source).resolve())}
        # the bridge too (it subscribes at its start): a viewer can see the run from step 0
        wait = ",".join(n for n, on in ((NODE_RECORDER, self.record_path), (NODE_LIVE, self.live_port is not None))
                        if on)
        noise = {"speed_noise_m_s": float(r.speed_noise_m_s), "speed_noise_seed": int(r.speed_noise_seed)} \
            if r.speed_noise_m_s else {}
        horizon_s = float(self.horizon_steps * self.series.dt_s)
        preview: dict[str, Any] = {}
        if r.preview:  # a replay plays the bag's previews without being told
            o = self.provider_options
            preview = {"preview": r.preview, "horizon_s": horizon_s, "route_file": o.get("route", ""),
                       "preview_strategy_file": o.get("strategy_file", ""),
                       **({"preview_seed": o["seed"]} if "seed" in o else {}),
                       **({"preview_sigma_kmh": o["sigma_kmh_at_15s"]} if "sigma_kmh_at_15s" in o else {})}
        # lockstep: the EMS may wait for a preview still on its way (deterministic from step 0);
        # real time never waits
        wait_s = self.cfg.lockstep.command_timeout_s / 2 \
            if self.provider is not None and r.clock == "lockstep" else 0.0
        out = {
            "ems": {**common, "strategy": self.strategy_name, "policy_path": self.policy_path,
                    "setting": self.setting.name, "lookup": r.lookup,
                    "params_file": params_file, "cycle_sha256": self.series.cycle_sha256,
                    "horizon_s": horizon_s, "preview_wait_s": float(wait_s),
                    # no ROS clock in the EMS and the player: rclpy's TimeSource would wake their
                    # executor thread on every /clock (~0.4 ms of Python holding the GIL the EMS
                    # loop needs); neither uses the node clock (stamps come from the data)
                    "use_sim_time": False},
            "player": {**common, "use_sim_time": False, **noise, **preview,
                       **({"replay_bag": str(Path(r.replay).resolve())} if r.replay else {"cycle": self.cycle_arg})},
            "plant": {**common, "setting": self.setting.name, "params_file": params_file,
                      "clock_mode": r.clock, "wait_for_nodes": wait,
                      **({"rtf": float(r.rtf)} if r.rtf is not None else {})},
        }
        if self.record_path:
            out["recorder"] = {"output": str(self.record_path), "topics": list(RUN_TOPICS),
                               "metadata_json": json.dumps(self.run_metadata(), sort_keys=True),
                               "use_sim_time": True}
        if self.live_port is not None:
            out["live"] = {"host": self.live_host, "port": self.live_port, "use_sim_time": False}
        for role, extra in r.node_params.items():
            if role in out:
                out[role].update({k: float(v) if k in DOUBLE_PARAMS.get(role, ()) and isinstance(v, int)
                                  and not isinstance(v, bool) else v for k, v in extra.items()})
        return out

    def timeout_s(self) -> float:
        """How long the run may take before the supervisor gives up."""
        if self.req.timeout_s:
            return self.req.timeout_s
        n = self.series.n_steps
        run = n * self.series.dt_s / (self.req.rtf or self.cfg.realtime.rtf) if self.req.clock == "realtime" \
            else n * 0.05
        return 2 * self.cfg.start.timeout_s + 1.5 * run + 30.0


__all__ = ["DOUBLE_PARAMS", "EmulationRequest", "LOG_DIR_FILES", "MODULES", "ROLES", "RunConfig",
           "check_node_params", "default_record_path", "git_revision",
           "node_parameters"]
