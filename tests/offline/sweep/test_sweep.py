"""``mhems sweep``: spec validation, point expansion, the resumable table, the Dask executor.

Tests marked ``dask`` start a local Dask cluster of 2 worker processes (loopback only);
they run in ``make test``. Problems are short (an 80-300 s window of NEDC as a user CSV)
on coarse grids, so the file takes well under a minute on 2 cores.
"""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from mhems.params import load_plant_params
from mhems.settings import get_setting
from mhems_offline import DPProblem, solve
from mhems_offline.dp.cache import cache_key
from mhems_offline.errors import ExecutorError, SweepError
from mhems_offline.executor import dask_client, dashboard_link, describe, task_threads
from mhems_offline.sweep.run import run_sweep
from mhems_offline.sweep.spec import load_spec, point_grids, spec_from_dict
from mhems_offline.cli.sweep import sweep_main
from mhems_offline.sweep.table import ResultTable, read_rows
from mhems_offline.sweep.task import ROW_VERSION, run_group

COARSE = {"rotor_energy_step_j": 10000, "temp_step_k": 10, "sigma_step": 0.5}


def _csv(path: Path, cycle, a: int, b: int) -> Path:
    w = cycle.window(a, b)
    path.write_text("time_s,speed_kmh\n" + "".join(f"{int(t)},{v}\n" for t, v in zip(w.time_s, w.speed_kmh)))
    return path


@pytest.fixture(scope="module")
def short_csv(tmp_path_factory, nedc) -> Path:
    """NEDC 40..120 s (80 steps: a launch, a stop and a second launch)."""
    return _csv(tmp_path_factory.mktemp("cyc") / "short.csv", nedc, 40, 120)


def _spec(tmp_path: Path, **kw) -> Path:
    d = {"cycles": ["short.csv"], "settings": ["hybrid-cold", "hybrid-warm"],
         "params": {"flywheel.energy_max_j": [50000, 100000]}, "grids": dict(COARSE), "store_policies": False}
    d.update(kw)
    p = tmp_path / "spec.yaml"
    p.write_text(yaml.safe_dump(d))
    return p


@pytest.fixture
def spec_dir(tmp_path, short_csv) -> Path:
    (tmp_path / "short.csv").write_bytes(short_csv.read_bytes())
    return tmp_path


# --- spec and plan (no cluster) --------------------------------------------------------
def test_spec_product_zip_and_ranges(tmp_path):
    s = spec_from_dict({"cycles": ["nedc"], "settings": ["hybrid-cold"], "params": {
        "flywheel.energy_max_j": {"start": 50000, "stop": 600000, "step": 50000},
        "thermal.temp_ambient_c": {"start": -10, "stop": 20, "num": 4},
        "vehicle.mass_hybrid_kg": 1200}}, "s.yaml", tmp_path)
    assert s.params["flywheel.energy_max_j"] == tuple(range(50000, 600001, 50000))  # ints stay ints
    assert s.params["thermal.temp_ambient_c"] == (-10.0, 0.0, 10.0, 20.0)
    assert s.params["vehicle.mass_hybrid_kg"] == (1200,)  # one value: a fixed parameter
    assert s.n_points() == 12 * 4 and len(s.param_sets()) == 48
    z = spec_from_dict({"cycles": ["nedc"], "settings": ["hybrid-cold", "hybrid-warm"], "mode": "zip", "params": {
        "flywheel.energy_max_j": [100000, 200000], "vehicle.mass_hybrid_kg": [1120, 1140],
        "thermal.temp_ambient_c": 10}}, "z.yaml", tmp_path)
    assert z.param_sets() == [
        {"flywheel.energy_max_j": 100000, "vehicle.mass_hybrid_kg": 1120, "thermal.temp_ambient_c": 10},
        {"flywheel.energy_max_j": 200000, "vehicle.mass_hybrid_kg": 1140, "thermal.temp_ambient_c": 10}]
    assert z.n_points() == 4
    log = spec_from_dict({"cycles": ["nedc"], "settings": ["hybrid-cold"], "params": {
        "flywheel.energy_max_j": {"start": 1e4, "stop": 1e6, "num": 3, "scale": "log"}}}, "l.yaml", tmp_path)
    assert log.params["flywheel.energy_max_j"] == (1e4, 1e5, 1e6)


@pytest.mark.parametrize("change,match", [
    ({"paramz": {}}, r"spec.yaml: paramz: unknown key"),
    ({"params": {"flywheel.energy_maximum_j": [1]}}, r"params.flywheel.energy_maximum_j: unknown key"),
    ({"params": {"flywhee.energy_max_j": [1]}}, r"params.flywhee.energy_max_j: unknown section 'flywhee'"),
    ({"params": {"flywheel.energy_max_j": [100000, -5]}}, r"flywheel.energy_max_j=-5\).*flywheel.energy_max_j: "
                                                          r"must be > 0, got -5"),
    ({"params": {"thermal.heating_coefficient": [0.5, 1.5]}}, r"thermal.heating_coefficient: must be <= 1"),
    ({"params": {"flywheel.energy_max_j": []}}, r"params.flywheel.energy_max_j: empty list"),
    ({"settings": []}, r"settings: empty list"),
    ({"cycles": []}, r"cycles: empty list"),
    ({"params": {"flywheel.energy_max_j": [1e5, 1e5]}}, r"listed twice"),
    ({"params": {"flywheel.energy_max_j": {"start": 1, "stop": 2}}}, r"exactly one of 'num' and 'step'"),
    ({"params": {"grids.rotor_energy_max_j": [1]}}, r"unknown grid key 'rotor_energy_max_j'"),
    ({"mode": "zip", "params": {"flywheel.energy_max_j": [1e5, 2e5], "vehicle.mass_hybrid_kg": [1, 2, 3]}},
     r"mode zip needs lists of equal length"),
    ({"mode": "diagonal"}, r"mode: unknown value 'diagonal'"),
    ({"settings": ["hybrid-hot"]}, r"settings: unknown setting 'hybrid-hot'"),
    ({"cycles": ["nope"]}, r"cycles: unknown cycle 'nope'"),
    ({"grids": {"temp_step_k": 0}}, r"grids.temp_step_k: must be > 0"),
    ({"define_settings": {"x": {"powertrain": "hybrid"}}}, r"define_settings: x.mode_initial: missing key"),
])
def test_bad_spec_refused_before_anything_runs(spec_dir, capsys, change, match):
    """Exit 2 with one line naming the key; no output directory, no cluster (fast)."""
    spec = _spec(spec_dir, **change)
    out = spec_dir / "out"
    t0 = time.perf_counter()
    rc = sweep_main([str(spec), "--out", str(out), "--workers", "2"])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert err.startswith("mhems: error: ") and err.count("\n") == 1 and "Traceback" not in err
    import re

    assert re.search(match, err), err
    assert not out.exists()
    assert time.perf_counter() - t0 < 10.0


def test_bad_layout_and_scheduler(spec_dir, capsys):
    spec = _spec(spec_dir)
    assert sweep_main([str(spec), "--out", str(spec_dir / "o"), "--workers", "0"]) == 2
    assert "argument --workers: 0 is below the lower limit 1 (allowed 1 .. 64)" in capsys.readouterr().err
    assert sweep_main([str(spec), "--out", str(spec_dir / "o"), "--scheduler", "nowhere", "--workers", "2"]) == 2
    assert "with --scheduler" in capsys.readouterr().err
    assert sweep_main([str(spec), "--out", str(spec_dir / "o"), "--scheduler", "not an address"]) == 2
    assert "neither a Dask address" in capsys.readouterr().err
    with pytest.raises(ExecutorError, match="cannot connect to the Dask scheduler tcp://127.0.0.1:9"):
        with dask_client("tcp://127.0.0.1:9", timeout_s=1.0):
            pass


def test_dry_run_lists_the_points_and_needs_no_out(spec_dir, capsys):
    assert sweep_main([str(_spec(spec_dir)), "--dry-run", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert (d["points"], d["spec_points"], d["baselines"], d["solves"]) == (6, 4, 2, 3)
    assert [r["setting"] for r in d["runs"]][-2:] == ["conventional-cold", "conventional-warm"]
    assert sweep_main([str(_spec(spec_dir))]) == 2
    assert "required: --out" in capsys.readouterr().err


def test_dashboard_link_only_when_a_dashboard_runs():
    class Fake:
        dashboard_link = "http://127.0.0.1:8787/status"

        def __init__(self, running):
            self.running = running

        def run_on_scheduler(self, fn):
            if self.running is None:
                raise RuntimeError("run_on_scheduler is blocked")
            return self.running

    assert dashboard_link(Fake(True)) == "http://127.0.0.1:8787/status"
    assert dashboard_link(Fake(False)) is None  # Dask's plain HTTP routes without bokeh: no dashboard
    assert dashboard_link(Fake(None)) is None


def test_plan_grids_follow_the_flywheel_and_baselines_are_shared(spec_dir):
    spec = load_spec(_spec(spec_dir, params={"flywheel.energy_max_j": [50000, 150000, 600000]}, grids={}))
    plan = spec.plan()
    pts = [r for r in plan.runs if r.role == "point"]
    base = [r for r in plan.runs if r.role == "baseline"]
    assert len(pts) == 6 and plan.spec_points == 6
    assert [b.setting.name for b in base] == ["conventional-cold", "conventional-warm"]  # not 3 x 2
    assert all(b.values == {"flywheel.energy_max_j": None} for b in base)
    from mhems_offline.dp.problem import load_dp_grids

    step = float(load_dp_grids().energy_j[1])  # the E step of params/dp.yaml
    for r in pts:  # E grid 0..E_max in the step of params/dp.yaml: larger flywheels have more states
        e = r.problem.grids.energy_j
        assert e[-1] == r.values["flywheel.energy_max_j"] and e[1] - e[0] == step
        assert r.baseline_key == next(b.key for b in base if b.setting.temp_initial == r.setting.temp_initial)
    n_t = load_dp_grids().temp_c.size
    n_pre = len(pts[0].problem.mode_prev_axis)  # phi_pre codes (modes, and dwell locks when set)
    assert [r.problem.states_per_stage for r in pts[::2]] == [
        (int(round(c / step)) + 1) * n_pre * n_t for c in (50000, 150000, 600000)]
    cold, warm = pts[0], pts[1]
    assert cold.warm_key == warm.key and warm.warm_key is None and cold.solve_key == warm.solve_key
    # the default point has the policy cache key of `mhems solve` (cache shared with it)
    default = DPProblem(pts[2].problem.cycle, get_setting("hybrid-cold"), load_plant_params(), load_dp_grids(), True)
    assert pts[2].key == cache_key(default)
    # 3 hybrid solves (cold and warm share one) + 1 conventional solve (both starts)
    assert len(plan.groups()) == 4


def test_grid_step_that_does_not_fit_is_refined(params, default_grids):
    step = float(default_grids.energy_j[1])
    e_max = 105.5 * step  # not a whole number of the default step
    p = load_plant_params(overrides={"flywheel.energy_max_j": e_max, "thermal.temp_ambient_c": -7.0})
    g = point_grids(p, default_grids, {}, hybrid=True)
    assert g.energy_j[-1] == e_max and g.energy_j.size == 107  # 106 steps a bit shorter than the default
    assert g.temp_c[0] == -7.0 and g.temp_c[-1] == 80.0 and g.temp_c.size == 45  # 44 steps of 1.98 K
    conv = point_grids(p.with_powertrain("conventional"), default_grids, {"rotor_energy_step_j": 5e3}, hybrid=False)
    assert np.array_equal(conv.energy_j, default_grids.energy_j) and np.array_equal(conv.sigma, default_grids.sigma)


def test_conventional_car_does_not_depend_on_the_flywheel(short_csv, coarse_grids):
    """Why baselines drop flywheel.*: the same conventional fuel for any flywheel."""
    from mhems.cycles import load_cycle

    c = load_cycle(short_csv)
    fuel = []
    for e in (50000.0, 600000.0):
        p = load_plant_params(overrides={"flywheel.energy_max_j": e, "flywheel.speed_max_rpm": 15000.0})
        fuel.append(solve(DPProblem(c, get_setting("conventional-cold"), p, coarse_grids, True)).fuel_g)
    assert fuel[0] == fuel[1]


def test_task_rows_and_a_wrong_key_is_an_error_row(spec_dir):
    plan = load_spec(_spec(spec_dir)).plan()
    g = plan.groups()[0]
    rows = run_group([r.problem for r in g], [r.key for r in g], store_policies=False, window_s=30.0)
    assert [r["key"] for r in rows] == [r.key for r in g] and all(r["success"] for r in rows)
    assert rows[0]["solve_shared"] is False and rows[1]["solve_shared"] is True
    assert rows[1]["solve_s"] == rows[0]["solve_s"]  # one backward solve served both starts
    for k in ("fuel_g", "dp_fuel_g", "warmup_s", "infeasible_steps", "solve_s", "rotor_energy_mean_window_kj",
              "engine_to_rotor_cold_kj", "half_warmup_s", "temp_end_c", "row_version"):
        assert k in rows[0], k
    assert rows[1]["warmup_s"] == 0.0 and rows[0]["warmup_s"] is None  # 80 s never warm the cold car
    bad = run_group([g[0].problem], ["0" * 64], store_policies=False)
    assert bad[0]["success"] is False and "the worker runs other mhems code" in bad[0]["error"]


def test_table_parts_lock_and_derived_columns(spec_dir):
    plan = load_spec(_spec(spec_dir)).plan()
    out = spec_dir / "out"
    rows = []
    for g in plan.groups():
        for r, res in zip(g, run_group([r.problem for r in g], [r.key for r in g], store_policies=False)):
            rows.append({**r.meta(), **res})
    with ResultTable(out) as t:
        with pytest.raises(SweepError, match="another mhems sweep is writing here"):
            with ResultTable(out):
                pass
        (t.parts / ".part-x.parquet.tmp-1").write_bytes(b"half a file")  # a crash while writing
        for row in rows:
            t.append([row])
        files = t.consolidate(plan)
    with ResultTable(out) as t:  # the lock is free again; the temporary file is gone
        assert not list(t.parts.glob(".*"))
        assert len(t.latest_rows()) == len(plan.runs)
    table = read_rows(files["parquet"])
    by = {(r["setting"], r["flywheel.energy_max_j"]): r for r in table}
    cold, warm = by[("hybrid-cold", 50000)], by[("hybrid-warm", 50000)]
    cc, cw = by[("conventional-cold", None)], by[("conventional-warm", None)]
    assert cold["baseline_fuel_g"] == cc["fuel_g"] and warm["baseline_fuel_g"] == cw["fuel_g"]
    s_cold = 100 * (cc["fuel_g"] - cold["fuel_g"]) / cc["fuel_g"]
    s_warm = 100 * (cw["fuel_g"] - warm["fuel_g"]) / cw["fuel_g"]
    assert cold["saving_pct"] == pytest.approx(s_cold, abs=1e-3)
    assert cold["cold_penalty_g"] == pytest.approx(cold["fuel_g"] - warm["fuel_g"], abs=1e-3)
    assert cold["saving_lost_share_pct"] == pytest.approx(100 * (s_warm - s_cold) / s_warm, abs=1e-2)
    csv = (out / "results.csv").read_text().splitlines()
    assert len(csv) == len(plan.runs) + 1 and csv[0].startswith('"point","role","cycle","setting"')


# --- on a local Dask cluster -----------------------------------------------------------
@pytest.fixture(scope="module")
def cluster_client(tmp_path_factory):
    cache = tmp_path_factory.mktemp("policy-cache")
    with dask_client(workers=2, threads=1, dashboard_address="127.0.0.1:0",
                     env={"MHEMS_CACHE_DIR": str(cache)}) as client:
        yield client


def _no_cluster():
    raise AssertionError("a finished sweep must not start a cluster")


@pytest.mark.dask
def test_workers_run_this_code_with_one_thread(cluster_client):
    import mhems_offline

    where = cluster_client.run(lambda: (__import__("mhems_offline").__file__, os.environ.get("NUMBA_NUM_THREADS")))
    assert len(where) == 2 and {w[0] for w in where.values()} == {mhems_offline.__file__}
    assert cluster_client.submit(task_threads, pure=False).result() == 1
    info = describe(cluster_client)
    assert info["workers"] == 2 and info["dask_threads"] == [1] and info["scheduler"].startswith("tcp://127.0.0.1:")
    assert dashboard_link(cluster_client) is None or dashboard_link(cluster_client).startswith("http://127.0.0.1:")


@pytest.mark.dask
def test_small_sweep_then_rerun_solves_nothing(spec_dir, cluster_client):
    spec = load_spec(_spec(spec_dir, store_policies=True))
    plan = spec.plan()
    out = spec_dir / "out"
    seen = []
    o = run_sweep(plan, out, cluster_client, progress=lambda d, t, f: seen.append((d, t, f)))
    assert (o.points, o.done, o.failed, o.skipped, o.solves) == (6, 6, 0, 0, 3)
    assert seen[0] == (0, 6, 0) and seen[-1] == (6, 6, 0)
    rows = read_rows(out / "results.parquet")
    assert [r["point"] for r in rows] == list(range(6)) and all(r["success"] for r in rows)
    assert all(Path(r["policy_file"]).is_file() for r in rows)
    assert {r["worker"] for r in rows} and len(list((out / "parts").glob("part-*.parquet"))) == 3
    assert (out / "results.csv").read_text().count("\n") == 7
    again = run_sweep(plan, out, connect=_no_cluster)
    assert (again.done, again.failed, again.skipped, again.solves) == (0, 0, 6, 0)
    assert read_rows(out / "results.parquet") == rows
    # a spec with one more capacity solves only the new point's task
    more = load_spec(_spec(spec_dir, store_policies=True,
                           params={"flywheel.energy_max_j": [50000, 100000, 120000]})).plan()
    o3 = run_sweep(more, out, cluster_client)
    assert (o3.done, o3.skipped, o3.solves) == (2, 6, 1)


@pytest.mark.dask
def test_resume_after_a_crash_solves_only_what_is_missing(spec_dir, cluster_client):
    """Simulated kill: parts for some points were written, then the sweep is started again."""
    plan = load_spec(_spec(spec_dir, params={"flywheel.energy_max_j": [50000, 100000, 150000]})).plan()
    out = spec_dir / "out"
    g0 = plan.groups()[0]
    with ResultTable(out) as t:
        res = run_group([r.problem for r in g0], [r.key for r in g0], store_policies=False)
        t.append([{**r.meta(), **x} for r, x in zip(g0, res)])
        (t.parts / ".part-next.parquet.tmp-99").write_bytes(b"PAR1 trunc")
        stale = dict(res[0], row_version=ROW_VERSION - 1)  # an old row version counts as not done
    o = run_sweep(plan, out, cluster_client)
    assert o.skipped == 2 and o.done == len(plan.runs) - 2 and o.failed == 0
    assert len(read_rows(out / "results.parquet")) == len(plan.runs)
    assert stale["row_version"] != ROW_VERSION


@pytest.mark.dask
def test_failing_point_is_recorded_others_finish_exit_1(spec_dir, cluster_client, capsys, nedc):
    """An impossible cycle (0 -> 140 km/h in 4 s: 500 kW) fails; the good points still finish; rerun retries it."""
    (spec_dir / "bad.csv").write_text("time_s,speed_kmh\n0,0\n1,35\n2,70\n3,105\n4,140\n5,140\n")
    spec = _spec(spec_dir, cycles=["short.csv", "bad.csv"], params={"flywheel.energy_max_j": [50000]})
    addr = cluster_client.scheduler.address
    out = spec_dir / "out"
    rc = sweep_main([str(spec), "--out", str(out), "--scheduler", addr, "--json"])
    d = json.loads(capsys.readouterr().out)
    assert rc == 1
    assert d["failed"] >= 2 and d["done"] == 4 and d["points"] == 8
    assert {f["cycle"] for f in d["failures"]} == {"bad"}
    rows = {(r["cycle"], r["setting"]): r for r in read_rows(out / "results.parquet")}
    bad = rows[("bad", "hybrid-cold")]
    assert bad["success"] is False and bad["error"] and "finite cost" in bad["error"]
    rc = sweep_main([str(spec), "--out", str(out), "--scheduler", addr, "--json"])
    d2 = json.loads(capsys.readouterr().out)
    assert rc == 1 and d2["skipped"] == 4 and d2["done"] + d2["failed"] == d["failed"]
    rc = sweep_main([str(spec), "--out", str(out), "--scheduler", addr, "--json", "--keep-failed"])
    d3 = json.loads(capsys.readouterr().out)
    assert rc == 0 and d3["skipped"] == 8 and d3["solves"] == 0


@pytest.mark.dask
def test_cli_via_scheduler_file_plot_and_report(spec_dir, cluster_client, capsys):
    sched = spec_dir / "scheduler.json"
    # the file `dask scheduler --scheduler-file` writes (Client.write_scheduler_file fails here once tasks
    # ran: scheduler_info() then holds tuple keys that json refuses)
    sched.write_text(json.dumps({"type": "Scheduler", "address": cluster_client.scheduler.address}))
    doc = spec_dir / "DOC.md"
    doc.write_text("intro\n<!-- sweep-report:spec:begin -->\nold\n<!-- sweep-report:spec:end -->\nend\n")
    out = spec_dir / "out"
    rc = sweep_main([str(_spec(spec_dir)), "--out", str(out), "--scheduler", str(sched), "--json", "--plot",
                     "--report-into", str(doc)])
    d = json.loads(capsys.readouterr().out)
    assert rc == 0, d
    for k in ("points", "done", "failed", "skipped", "wall_s", "table"):
        assert k in d
    assert d["table"] == str(out / "results.parquet") and d["executor"]["workers"] == 2
    png = Path(d["files"]["plot"])
    assert png.name == "sweep-flywheel.energy_max_j.png" and png.read_bytes()[:4] == b"\x89PNG"
    report = (out / "report.md").read_text()
    assert "| flywheel.energy_max_j [kJ] | hybrid-cold [g] | hybrid-warm [g] |" in report
    text = doc.read_text()
    assert text.startswith("intro\n<!-- sweep-report:spec:begin -->\n### Sweep `spec`") and text.endswith("end\n")
    assert json.loads((out / "sweep.json").read_text())["done"] == 6


@pytest.mark.slow
@pytest.mark.dask
def test_paper_through_the_dask_client_equals_the_process_pool(tmp_path, cluster_client, coarse_grids):
    from mhems_offline.studies.paper import run_paper

    grids = coarse_grids.with_steps(10000.0, 10.0, 0.5)
    t0 = time.perf_counter()
    a = run_paper(tmp_path / "a", jobs=1, grids=grids, cycles=("nedc",), store_cache=False)
    t1 = time.perf_counter()
    b = run_paper(tmp_path / "b", client=cluster_client, grids=grids, cycles=("nedc",), store_cache=False)
    print(f"paper: {t1 - t0:.2f} s in-process, {time.perf_counter() - t1:.2f} s on the cluster")
    fa = {(r["setting"], r["with_theta"]): r["fuel_g"] for r in a.runs}
    fb = {(r["setting"], r["with_theta"]): r["fuel_g"] for r in b.runs}
    assert fa == fb and len(fa) == 6  # with the warm start on an empty rotor (the saving lost split)
    from mhems_offline.cli.dp import paper_main

    rc = paper_main(["--out", str(tmp_path / "c"), "--cycles", "nedc", "--grid", "10000,10,0.5", "--no-cache",
                     "--scheduler", cluster_client.scheduler.address, "--json"])
    assert rc == 0
    c = json.loads((tmp_path / "c" / "results.json").read_text())
    assert {(r["setting"], r["with_theta"]): r["fuel_g"] for r in c["runs"]} == fa


@pytest.mark.slow
@pytest.mark.dask
def test_worker_killed_mid_sweep_still_completes(spec_dir, cluster_client, nedc):
    """SIGKILL one worker while it solves: its nanny restarts it, the scheduler reschedules the task."""
    _csv(spec_dir / "long.csv", nedc, 0, 300)
    spec = _spec(spec_dir, cycles=["long.csv"], grids={}, params={"flywheel.energy_max_j": [100000, 150000, 200000]})
    plan = load_spec(spec).plan()
    client = cluster_client
    pids = client.run(os.getpid)
    killed: list[int] = []

    def killer() -> None:
        t_end = time.time() + 30
        while time.time() < t_end and not killed:
            busy = [w for w, tasks in client.processing().items() if tasks]
            if len(busy) == 2:  # both workers are solving: kill one mid-task
                time.sleep(0.3)
                pid = pids[busy[0]]
                os.kill(pid, signal.SIGKILL)
                killed.append(pid)
                return
            time.sleep(0.05)

    th = threading.Thread(target=killer)
    th.start()
    o = run_sweep(plan, spec_dir / "out", client)
    th.join()
    assert killed, "no moment with both workers busy"
    assert (o.done, o.failed) == (len(plan.runs), 0)
    rows = read_rows(spec_dir / "out" / "results.parquet")
    assert len(rows) == len(plan.runs) and all(r["success"] for r in rows)
    assert not any(r["worker"].endswith(f":{killed[0]}") for r in rows)  # its task was solved elsewhere
    client.wait_for_workers(2, timeout=30)  # the nanny brought it back
