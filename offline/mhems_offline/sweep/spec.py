"""Design-space sweeps: a YAML spec expanded into DP points, run as Dask tasks, resumable.

A spec names cycles, settings, ``with_theta`` and plant parameters by their dotted keys
(``flywheel.energy_max_j``), each a list of values or a range; the sweep is their product
(or ``mode: zip`` over the parameters). ``load_spec`` reads and checks the file;
``SweepSpec.plan()`` expands and validates *every* point (its ``PlantParams`` and its
``DPProblem`` are built, so a bad value fails before anything runs) and adds the
conventional baselines; ``run_sweep`` submits one Dask task per DP solve and appends the
rows to the table in the output directory as they finish (``mhems_offline.sweep.run``,
``mhems_offline.sweep.table``).

Spec (every key but ``cycles`` and ``settings`` optional)::

    name: flywheel_capacity
    cycles: [nedc, jc08]                  # names (cycles/) or CSV paths, relative to the spec
    settings: [hybrid-cold, hybrid-warm]  # params/settings.yaml, settings_file or define_settings
    with_theta: [true]                    # default [true]
    params:                               # dotted plant.yaml keys (or grids.<step>) -> values
      flywheel.energy_max_j: [50000, 100000, 150000]
      thermal.temp_ambient_c: {start: -10, stop: 20, step: 10}   # or {start, stop, num[, scale: log]}
    mode: product                         # or zip (the parameter lists side by side)
    baseline: true                        # also the conventional car per cycle and start
    grids: {rotor_energy_step_j: 5000, temp_step_k: 10, sigma_step: 0.25}
    params_file: my_plant.yaml            # or [plant.yaml, overlay.yaml]; default params/plant.yaml
    dp_file: my_dp.yaml                   # grid steps; default params/dp.yaml
    settings_file: my_settings.yaml       # default params/settings.yaml
    define_settings:                      # extra settings, checked like the file's
      hybrid-warm-empty: {powertrain: hybrid, mode_initial: 3, rotor_energy_fraction_initial: 0.0,
                          temp_initial: operating}
    store_policies: true                  # each point's policy into the policy cache
    window_s: 300                         # length of the "first seconds" window of the figures

Grids follow the plant: the rotor-energy grid spans 0..``flywheel.energy_max_j`` of the
point and the temperature grid ``thermal.temp_ambient_c``..``thermal.temp_operating_c``,
with the steps of ``params/dp.yaml`` (or ``grids:``; a range that is not a whole number of
steps gets the next finer step that fits). A larger flywheel therefore has more states.

One DP solve serves every setting of one powertrain (the backward sweep does not depend on
x(0)): hybrid-cold and hybrid-warm of one point are one task. The conventional car has no
flywheel, so its points drop the ``flywheel.*`` keys (and the energy and sigma grid
steps) and are solved once per cycle, start and remaining values, however many
capacities are swept.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np

from mhems.cycles import Cycle, load_cycle
from mhems.errors import MhemsError
from mhems.config import read_yaml
from mhems.params import SECTIONS, load_plant_params, PlantParams
from mhems.settings import Setting, load_settings, parse_setting
from mhems_offline.errors import SweepError
from mhems_offline.dp.problem import DPGrids, DPProblem, load_dp_grids

SPEC_KEYS = ("name", "cycles", "settings", "with_theta", "params", "mode", "baseline", "grids", "params_file",
             "dp_file", "settings_file", "define_settings", "store_policies", "window_s")
MODES = ("product", "zip")
#: Grid steps a spec may set (``grids:``) or sweep (``grids.<key>``); the ranges follow the plant.
GRID_STEPS = ("rotor_energy_step_j", "temp_step_k", "sigma_step")
RANGE_KEYS = ("start", "stop", "num", "step", "scale")
#: Keys that do not change the conventional car (it has no flywheel; a one-point energy axis
#: and mode 3 only): dropped from its points, so its solves are shared across them.
CONVENTIONAL_IGNORES = ("flywheel.", "grids.rotor_energy_step_j", "grids.sigma_step")
MAX_POINTS = 100_000


# --- spec ------------------------------------------------------------------------------
@dataclass(frozen=True)
class SweepSpec:
    """A validated sweep spec (``load_spec``); ``plan()`` expands it into runs."""

    path: str
    name: str
    cycles: tuple[str, ...]
    settings: tuple[str, ...]
    with_theta: tuple[bool, ...]
    params: dict[str, tuple[Any, ...]]
    mode: str = "product"
    baseline: bool = True
    grids: dict[str, float] = field(default_factory=dict)
    params_file: tuple[str, ...] | None = None
    dp_file: str | None = None
    settings_file: str | None = None
    define_settings: dict[str, Setting] = field(default_factory=dict)
    store_policies: bool = True
    window_s: float = 300.0
    raw: dict[str, Any] = field(default_factory=dict, repr=False)

    @property
    def swept_keys(self) -> tuple[str, ...]:
        return tuple(self.params)

    def param_sets(self) -> list[dict[str, Any]]:
        """The parameter combinations: the product of the value lists, or them side by side (zip)."""
        keys = list(self.params)
        if not keys:
            return [{}]
        lists = [self.params[k] for k in keys]
        if self.mode == "zip":
            lengths = {len(v) for v in lists if len(v) != 1}
            n = lengths.pop() if lengths else 1
            return [{k: (v[0] if len(v) == 1 else v[i]) for k, v in zip(keys, lists)} for i in range(n)]
        return [dict(zip(keys, combo)) for combo in itertools.product(*lists)]

    def n_points(self) -> int:
        """Number of points of the spec (before baselines and de-duplication)."""
        lens = [len(v) for v in self.params.values()]
        n = max(lens, default=1) if self.mode == "zip" else math.prod(lens)
        return n * len(self.cycles) * len(self.settings) * len(self.with_theta)

    def plan(self, progress: Callable[[int, int], None] | None = None) -> "SweepPlan":
        """Expand and validate every point; see ``SweepPlan``.

        Raises
        ------
        SweepError
            Naming the spec and the point for a bad cycle, setting, value or grid.
        """
        return _plan(self, progress)


def _where(spec_path: str, key: str) -> str:
    return f"{spec_path}: {key}"


def _resolve(base_dir: Path, p: str) -> str:
    q = Path(p).expanduser()
    return str(q if q.is_absolute() else (base_dir / q))


def _is_path(s: str) -> bool:
    return s.lower().endswith(".csv") or "/" in s or os.sep in s


def _number(where: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise SweepError(f"{where}: expected a finite number, got {v!r}")
    return v


def _range_values(where: str, r: dict) -> list[Any]:
    """Values of ``{start, stop, num[, scale]}`` or ``{start, stop, step}`` (stop included)."""
    unknown = sorted(set(r) - set(RANGE_KEYS))
    if unknown:
        raise SweepError(f"{where}.{unknown[0]}: unknown key of a range (known: {', '.join(RANGE_KEYS)})")
    for k in ("start", "stop"):
        if k not in r:
            raise SweepError(f"{where}.{k}: missing key of a range")
    a, b = _number(f"{where}.start", r["start"]), _number(f"{where}.stop", r["stop"])
    if ("num" in r) == ("step" in r):
        raise SweepError(f"{where}: a range needs exactly one of 'num' and 'step'")
    scale = r.get("scale", "linear")
    if scale not in ("linear", "log"):
        raise SweepError(f"{where}.scale: unknown value {scale!r}; expected 'linear' or 'log'")
    if "num" in r:
        n = r["num"]
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise SweepError(f"{where}.num: must be an integer >= 1, got {n!r}")
        if scale == "log":
            if a <= 0 or b <= 0:
                raise SweepError(f"{where}: a log range needs start and stop > 0")
            vals = [a * (b / a) ** (i / (n - 1)) if n > 1 else a for i in range(n)]
        else:
            vals = [a + (b - a) * i / (n - 1) if n > 1 else a for i in range(n)]
    else:
        if scale != "linear":
            raise SweepError(f"{where}.scale: 'log' needs 'num', not 'step'")
        st = _number(f"{where}.step", r["step"])
        if st <= 0:
            raise SweepError(f"{where}.step: must be > 0, got {st!r}")
        if b < a:
            raise SweepError(f"{where}: stop {b!r} is below start {a!r}")
        n = int(math.floor((b - a) / st + 1e-9)) + 1
        if n > MAX_POINTS:
            raise SweepError(f"{where}: {n} values is more than {MAX_POINTS}")
        vals = [a + i * st for i in range(n)]
    vals = [float(f"{v:.12g}") for v in vals]  # 0.1 + 0.2 -> 0.3: values a user would type
    if all(isinstance(x, int) for x in (r["start"], r["stop"], r.get("step", 1))) and all(v == int(v) for v in vals):
        vals = [int(v) for v in vals]
    return vals


def _value_list(where: str, v: Any) -> tuple[Any, ...]:
    """A spec value: a list, a range mapping, or one value (a fixed parameter)."""
    if isinstance(v, dict):
        vals = _range_values(where, v)
    elif isinstance(v, list):
        vals = v
    else:
        vals = [v]
    if not vals:
        raise SweepError(f"{where}: empty list: the sweep would have no points")
    seen = set()
    for x in vals:
        k = json.dumps(x, sort_keys=True, default=str)
        if k in seen:
            raise SweepError(f"{where}: value {x!r} is listed twice")
        seen.add(k)
    return tuple(vals)


def _check_param_key(where: str, dotted: str) -> None:
    section, _, key = str(dotted).partition(".")
    if section == "grids":
        if key not in GRID_STEPS:
            raise SweepError(f"{where}: unknown grid key {key!r} (a sweep sets the steps: {', '.join(GRID_STEPS)}; "
                             f"the ranges follow the plant)")
        return
    if section not in SECTIONS:
        raise SweepError(f"{where}: unknown section {section!r} (known: {', '.join(SECTIONS)}, grids)")
    known = [f.name for f in dataclasses.fields(SECTIONS[section])]
    if key not in known:
        raise SweepError(f"{where}: unknown key (known in {section}: {', '.join(known)})")


def spec_from_dict(raw: Any, path: str = "<spec>", base_dir: str | os.PathLike | None = None) -> SweepSpec:
    """Check a parsed spec mapping (keys, types, value lists); paths are made relative to ``base_dir``.

    Raises
    ------
    SweepError
        Naming ``path`` and the key.
    """
    base = Path(base_dir) if base_dir is not None else Path.cwd()
    if not isinstance(raw, dict):
        raise SweepError(f"{path}: expected a mapping with keys {', '.join(SPEC_KEYS)}")
    unknown = sorted(set(raw) - set(SPEC_KEYS), key=str)
    if unknown:
        raise SweepError(f"{_where(path, str(unknown[0]))}: unknown key (known: {', '.join(SPEC_KEYS)})")
    for k in ("cycles", "settings"):
        if k not in raw:
            raise SweepError(f"{_where(path, k)}: missing key")

    def str_list(k: str) -> tuple[str, ...]:
        v = raw[k]
        if isinstance(v, str):
            v = [v]
        if not isinstance(v, list) or not all(isinstance(x, str) and x for x in v):
            raise SweepError(f"{_where(path, k)}: expected a list of names, got {v!r}")
        return _value_list(_where(path, k), v)

    cycles = tuple(_resolve(base, c) if _is_path(c) else c for c in str_list("cycles"))
    settings = str_list("settings")
    wt = raw.get("with_theta", [True])
    wt = [wt] if isinstance(wt, bool) else wt
    if not isinstance(wt, list) or not all(isinstance(x, bool) for x in wt):
        raise SweepError(f"{_where(path, 'with_theta')}: expected a list of true/false, got {raw.get('with_theta')!r}")
    with_theta = _value_list(_where(path, "with_theta"), wt)
    praw = raw.get("params") or {}
    if not isinstance(praw, dict):
        raise SweepError(f"{_where(path, 'params')}: expected a mapping of dotted keys to values, got {praw!r}")
    params = {}
    for k, v in praw.items():
        w = _where(path, f"params.{k}")
        _check_param_key(w, str(k))
        params[str(k)] = _value_list(w, v)
    mode = raw.get("mode", "product")
    if mode not in MODES:
        raise SweepError(f"{_where(path, 'mode')}: unknown value {mode!r}; expected one of {MODES}")
    if mode == "zip":
        lengths = {k: len(v) for k, v in params.items() if len(v) != 1}
        if len(set(lengths.values())) > 1:
            raise SweepError(f"{_where(path, 'params')}: mode zip needs lists of equal length, got "
                             + ", ".join(f"{k}: {n}" for k, n in lengths.items()))
    for k in ("baseline", "store_policies"):
        if k in raw and not isinstance(raw[k], bool):
            raise SweepError(f"{_where(path, k)}: expected true or false, got {raw[k]!r}")
    graw = raw.get("grids") or {}
    if not isinstance(graw, dict):
        raise SweepError(f"{_where(path, 'grids')}: expected a mapping of {', '.join(GRID_STEPS)}")
    grids = {}
    for k, v in graw.items():
        if k not in GRID_STEPS:
            raise SweepError(f"{_where(path, f'grids.{k}')}: unknown key (known: {', '.join(GRID_STEPS)}; the "
                             f"ranges follow the plant)")
        if _number(_where(path, f"grids.{k}"), v) <= 0:
            raise SweepError(f"{_where(path, f'grids.{k}')}: must be > 0, got {v!r}")
        grids[k] = float(v)
    pf = raw.get("params_file")
    if pf is not None:
        pf = [pf] if isinstance(pf, str) else pf
        if not isinstance(pf, list) or not pf or not all(isinstance(x, str) for x in pf):
            raise SweepError(f"{_where(path, 'params_file')}: expected a file or a list of files, got {pf!r}")
        pf = tuple(_resolve(base, x) for x in pf)
    files = {}
    for k in ("dp_file", "settings_file"):
        v = raw.get(k)
        if v is not None and not isinstance(v, str):
            raise SweepError(f"{_where(path, k)}: expected a file path, got {v!r}")
        files[k] = _resolve(base, v) if v else None
    draw = raw.get("define_settings") or {}
    if not isinstance(draw, dict):
        raise SweepError(f"{_where(path, 'define_settings')}: expected a mapping of setting names")
    try:
        defined = {str(n): parse_setting(str(n), row, f"{path}: define_settings") for n, row in draw.items()}
    except MhemsError as exc:
        raise SweepError(str(exc)) from exc
    window = _number(_where(path, "window_s"), raw.get("window_s", 300.0))
    if window <= 0:
        raise SweepError(f"{_where(path, 'window_s')}: must be > 0, got {window!r}")
    name = raw.get("name", Path(path).stem)
    if not isinstance(name, str) or not name:
        raise SweepError(f"{_where(path, 'name')}: expected a non-empty string, got {name!r}")
    spec = SweepSpec(path=str(path), name=name, cycles=cycles, settings=settings, with_theta=with_theta,
                     params=params, mode=mode, baseline=raw.get("baseline", True), grids=grids, params_file=pf,
                     dp_file=files["dp_file"], settings_file=files["settings_file"], define_settings=defined,
                     store_policies=raw.get("store_policies", True), window_s=float(window), raw=raw)
    if spec.n_points() > MAX_POINTS:
        raise SweepError(f"{path}: {spec.n_points()} points is more than {MAX_POINTS}")
    return spec


def load_spec(path: str | os.PathLike) -> SweepSpec:
    """Read a sweep spec YAML (with the project's YAML reader) and check it.

    Raises
    ------
    SweepError
        Unreadable file, not YAML, or a key or value that is wrong (file and key named).
    """
    p = Path(path)
    try:
        raw = read_yaml(p)
    except MhemsError as exc:
        raise SweepError(str(exc)) from exc
    return spec_from_dict(raw, str(p), p.parent)


# --- plan ------------------------------------------------------------------------------
@dataclass
class Run:
    """One row of the table: a DP problem with the spec values it stands for.

    ``values`` holds every swept key (None where it does not apply: ``flywheel.*`` of the
    conventional car). ``key`` is the policy cache key (``mhems_offline.dp.cache.cache_key``),
    ``solve_key`` identifies the backward solve it shares with the other settings of its
    powertrain. ``baseline_key`` / ``warm_key``: the conventional run of the same cycle and
    start, and the warm twin of a cold run (same powertrain and values), if in the plan.
    """

    index: int
    role: str
    problem: DPProblem
    cycle: str
    values: dict[str, Any]
    key: str
    solve_key: str
    baseline_key: str | None = None
    warm_key: str | None = None

    @property
    def setting(self) -> Setting:
        return self.problem.setting

    def meta(self) -> dict[str, Any]:
        """The row's identity columns."""
        p = self.problem
        g = p.grids
        return {"point": self.index, "role": self.role, "cycle": self.cycle, "setting": p.setting.name,
                "powertrain": p.setting.powertrain, "start": "cold" if p.setting.cold else "warm",
                "with_theta": p.with_theta, **{k: _cell(v) for k, v in self.values.items()},
                "energy_max_kj": p.plant.flywheel.energy_max_j / 1000.0 if p.hybrid else None,
                "grid_energy_step_j": DPGrids.axis_dict(g.energy_j).get("step") if p.hybrid else None,
                "grid_temp_step_k": DPGrids.axis_dict(g.temp_c).get("step"),
                "states_per_stage": p.states_per_stage, "stages": p.n_steps,
                "key": self.key, "solve_key": self.solve_key, "baseline_key": self.baseline_key,
                "warm_key": self.warm_key}


def _cell(v: Any) -> Any:
    """A spec value as a table cell: numbers and strings as they are, anything else as JSON."""
    if v is None or isinstance(v, (bool, int, float, str)):
        return v
    return json.dumps(v)


@dataclass
class SweepPlan:
    """Every run of a spec, validated, in order: points first, then added baselines."""

    spec: SweepSpec
    runs: list[Run]
    spec_points: int
    plan_s: float

    @property
    def by_key(self) -> dict[str, Run]:
        return {r.key: r for r in self.runs}

    def groups(self, keys: Iterable[str] | None = None) -> list[list[Run]]:
        """Runs (restricted to ``keys``) grouped by the backward solve they share."""
        want = None if keys is None else set(keys)
        out: dict[str, list[Run]] = {}
        for r in self.runs:
            if want is None or r.key in want:
                out.setdefault(r.solve_key, []).append(r)
        return list(out.values())


def _axis_step(a: np.ndarray) -> float:
    if a.size == 1:
        return 1.0  # a one-point axis: any step
    step = DPGrids.axis_dict(a).get("step")
    if step is None:
        raise SweepError(f"grid axis {a[0]:g}..{a[-1]:g} is not uniform; a sweep needs uniform grids")
    return float(step)


def _fit_step(span: float, step: float) -> float:
    """``step`` if ``span`` is a whole number of it, else the next finer step that fits."""
    if span <= 0:
        return step
    n = span / step
    if abs(n - round(n)) <= 1e-9 * max(1.0, n):
        return step
    return span / math.ceil(n)


def _same(a: np.ndarray, b: np.ndarray) -> bool:
    return a.shape == b.shape and bool(np.all(np.abs(a - b) <= 1e-9 * max(1.0, float(np.max(np.abs(b))))))


def point_grids(plant: PlantParams, base: DPGrids, steps: dict[str, float], hybrid: bool) -> DPGrids:
    """The DP grids of one point: ranges from the plant, steps from ``steps`` or ``base``.

    The energy grid spans ``base``'s minimum (0) .. ``flywheel.energy_max_j``, the
    temperature grid ``thermal.temp_ambient_c`` .. ``thermal.temp_operating_c``; the sigma
    axis keeps ``base``'s range. An axis equal to ``base``'s is ``base``'s own array, so the
    default point has the cache key of ``mhems solve``. The conventional car
    (``hybrid=False``) keeps ``base``'s energy and sigma axes (it uses neither), so its grids
    do not change with the flywheel.
    """
    th = plant.thermal
    t_lo, t_hi = th.temp_ambient_c, th.temp_operating_c
    e_lo = float(base.energy_j[0])
    e_hi = plant.flywheel.energy_max_j if hybrid else float(base.energy_j[-1])
    s_lo, s_hi = float(base.sigma[0]), float(base.sigma[-1])
    e_step = _axis_step(base.energy_j)
    s_step = _axis_step(base.sigma)
    if hybrid:
        e_step = steps.get("rotor_energy_step_j", e_step)
        s_step = steps.get("sigma_step", s_step)
    t_step = steps.get("temp_step_k", _axis_step(base.temp_c))
    g = DPGrids.from_steps(_fit_step(e_hi - e_lo, e_step), _fit_step(t_hi - t_lo, t_step),
                           _fit_step(s_hi - s_lo, s_step), energy_max_j=e_hi, energy_min_j=e_lo, temp_min_c=t_lo,
                           temp_max_c=t_hi, sigma_min=s_lo, sigma_max=s_hi, source=base.source)
    e = base.energy_j if not hybrid or _same(g.energy_j, base.energy_j) else g.energy_j
    t = base.temp_c if _same(g.temp_c, base.temp_c) else g.temp_c
    s = base.sigma if not hybrid or _same(g.sigma, base.sigma) else g.sigma
    return DPGrids(e, t, s, base.source)


def solve_key(problem: DPProblem) -> str:
    """Identity of the backward solve: everything of ``cache_key`` except the setting's x(0)."""
    from mhems.model.jit import model_source_sha256
    from mhems_offline.dp.solver import SOLVER_VERSION

    ident = {"cycle_sha256": problem.cycle.sha256, "params_sha256": problem.plant.sha256,
             "powertrain": problem.setting.powertrain, "modes": problem.setting.modes,
             "with_theta": problem.with_theta, "grids": problem.grids.to_dict(), "solver_version": SOLVER_VERSION,
             "model_sha256": model_source_sha256()}
    return hashlib.sha256(json.dumps(ident, sort_keys=True).encode()).hexdigest()


def _conventional_for(setting: Setting, known: dict[str, Setting]) -> Setting | None:
    """The conventional setting with the same start as ``setting`` (same name suffix first)."""
    suffix = setting.name.split("-", 1)[1] if "-" in setting.name else None
    if suffix:
        s = known.get(f"conventional-{suffix}")
        if s is not None and s.powertrain == "conventional" and s.temp_initial == setting.temp_initial:
            return s
    for s in known.values():
        if s.powertrain == "conventional" and s.temp_initial == setting.temp_initial:
            return s
    return None


def _twin_sig(r: Run) -> str:
    """Runs with equal signatures differ only in the setting's start (cold / warm twins)."""
    return json.dumps([r.problem.cycle.sha256, r.problem.with_theta, r.setting.powertrain, r.values],
                      sort_keys=True, default=str)


def _plan(spec: SweepSpec, progress: Callable[[int, int], None] | None) -> SweepPlan:
    from mhems_offline.dp.cache import cache_key

    t0 = time.perf_counter()
    where = spec.path
    try:
        known = dict(load_settings(spec.settings_file))
    except MhemsError as exc:
        raise SweepError(f"{where}: settings_file: {exc}") from exc
    for n, s in spec.define_settings.items():
        if n in known:
            raise SweepError(f"{where}: define_settings.{n}: already defined in "
                             f"{spec.settings_file or 'params/settings.yaml'}")
        known[n] = s
    settings = []
    for n in spec.settings:
        if n not in known:
            raise SweepError(f"{where}: settings: unknown setting {n!r}; known: {', '.join(known)}")
        settings.append(known[n])
    cycles: list[Cycle] = []
    for c in spec.cycles:
        try:
            cycles.append(load_cycle(c))
        except MhemsError as exc:
            raise SweepError(f"{where}: cycles: {exc}") from exc
    try:
        base_grids = load_dp_grids(spec.dp_file)
    except MhemsError as exc:
        raise SweepError(f"{where}: dp_file: {exc}") from exc
    params_cache: dict[str, PlantParams] = {}

    def plant_for(overrides: dict[str, Any], label: str) -> PlantParams:
        k = json.dumps(overrides, sort_keys=True, default=str)
        if k not in params_cache:
            try:
                params_cache[k] = load_plant_params(spec.params_file, overrides=overrides or None)
            except MhemsError as exc:
                raise SweepError(f"{where}: {label}: {exc}") from exc
        return params_cache[k]

    def build(cycle: Cycle, setting: Setting, values: dict[str, Any], with_theta: bool,
              label: str) -> tuple[DPProblem, dict[str, Any]]:
        hybrid = setting.powertrain == "hybrid"
        if not hybrid:
            values = {k: (None if k.startswith(CONVENTIONAL_IGNORES) else v) for k, v in values.items()}
        overrides = {k: v for k, v in values.items() if v is not None and not k.startswith("grids.")}
        steps = dict(spec.grids)
        steps.update({k.partition(".")[2]: float(v) for k, v in values.items()
                      if v is not None and k.startswith("grids.")})
        params = plant_for(overrides, label)
        try:
            grids = point_grids(setting.plant(params), base_grids, steps, hybrid)
            return DPProblem(cycle, setting, params, grids, with_theta), values
        except MhemsError as exc:
            raise SweepError(f"{where}: {label}: {exc}") from exc

    runs: list[Run] = []
    by_key: dict[str, Run] = {}
    twins: dict[str, list[Run]] = {}

    def add(problem: DPProblem, cycle_label: str, values: dict[str, Any], role: str) -> Run:
        key = cache_key(problem)
        if key in by_key:
            return by_key[key]
        r = Run(len(runs), role, problem, cycle_label, values, key, solve_key(problem))
        runs.append(r)
        by_key[key] = r
        twins.setdefault(_twin_sig(r), []).append(r)
        return r

    psets = spec.param_sets()
    total = len(cycles) * len(psets) * len(spec.with_theta) * len(settings)
    if total == 0:
        raise SweepError(f"{where}: the sweep has no points")
    n = 0
    points: list[Run] = []
    for cycle in cycles:
        for values in psets:
            for wt in spec.with_theta:
                for s in settings:
                    desc = ", ".join([f"cycle {cycle.name}", f"setting {s.name}", f"with_theta {wt}"]
                                     + [f"{k}={v!r}" for k, v in values.items()])
                    prob, vals = build(cycle, s, dict(values), wt, f"point {n} ({desc})")
                    points.append(add(prob, cycle.name, vals, "point"))
                    n += 1
                    if progress:
                        progress(n, total)
    if spec.baseline:
        for r in list(points):
            s = r.setting
            if s.powertrain != "hybrid":
                continue
            conv = _conventional_for(s, known)
            if conv is None:
                continue
            desc = f"baseline {conv.name} of point {r.index} ({r.cycle})"
            prob, vals = build(r.problem.cycle, conv, dict(r.values), True, desc)
            b = add(prob, r.cycle, vals, "baseline")
            r.baseline_key = b.key
    for r in runs:
        if r.setting.cold:
            warm = next((t for t in twins.get(_twin_sig(r), []) if not t.setting.cold), None)
            r.warm_key = warm.key if warm is not None else None
    return SweepPlan(spec, runs, total, time.perf_counter() - t0)
