"""The paper's table at the default grids: feasible and closing its energy balance (a file of
its own: the longest test of the suite, which `make test` can then run beside the others)."""

from __future__ import annotations

import pytest


@pytest.mark.slow
@pytest.mark.timeout(1200)  # 15 solves at the default grids: about 1 min idle, longer beside other work
def test_every_paper_run_is_feasible_and_closes_its_energy_balance(tmp_path):
    """The paper's table at the default grids (15 solves): no infeasible step in any run, and
    each run's energy balance (engine work = wheel work + every loss + change of rotor
    energy) closes to 1e-6 of its fuel energy."""
    from mhems_offline.studies.paper import run_paper

    # the Fig. 7 toggle: studies/test_paper.py; the free (unconstrained) runs: test_cli.py::test_paper_coarse
    res = run_paper(tmp_path, jobs=2, store_cache=False, rule_toggle=False, free_runs=False)
    print(f"{len(res.runs)} runs")
    assert len(res.runs) >= 25
    for r in res.runs:
        key = (r["cycle"], r["setting"], r["with_theta"])
        assert r["infeasible_steps"] == 0 and r["feasible"], key
        assert abs(r["energy_balance_rel"]) < 1e-6, key
    assert res.infeasible_runs() == []
    nedc = next(r for r in res.per_cycle if r["cycle"] == "nedc")
    print(f"hybrid cold NEDC: first engine-off {nedc['first_engine_off_s']} s, first flywheel traction "
          f"{nedc['engine_only_s']} s; wall {res.wall_s:.1f} s")
    assert nedc["engine_only_s"] > 100.0  # the empty flywheel keeps the engine driving first
