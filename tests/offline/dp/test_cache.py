"""mhems_offline.dp.cache: the key follows every input of a solve; a hit solves nothing; a
damaged entry is solved again."""

from __future__ import annotations

from pathlib import Path

import pytest

from mhems.cycles import load_cycle
from mhems.params import load_plant_params
from mhems.settings import get_setting
from mhems_offline.dp import cache
from mhems_offline.dp.problem import DPProblem, load_dp_grids

GRIDS = load_dp_grids().with_steps(10_000.0, 10.0, 0.25)


@pytest.fixture(scope="module")
def short_cycle(tmp_path_factory) -> Path:
    c = load_cycle("nedc").window(0, 60)
    p = tmp_path_factory.mktemp("cyc") / "nedc60.csv"
    p.write_text("time_s,speed_kmh\n" + "".join(f"{t:g},{v:g}\n" for t, v in zip(c.time_s, c.speed_kmh)))
    return p


def _problem(cycle, setting="hybrid-cold", params=None, grids=GRIDS, with_theta=True) -> DPProblem:
    return DPProblem(load_cycle(cycle), get_setting(setting), params or load_plant_params(), grids, with_theta)


def test_the_key_changes_with_every_input(short_cycle):
    base = cache.cache_key(_problem(short_cycle))
    assert base == cache.cache_key(_problem(short_cycle))  # deterministic
    others = {
        "setting": cache.cache_key(_problem(short_cycle, "hybrid-warm")),
        "theta": cache.cache_key(_problem(short_cycle, with_theta=False)),
        "grids": cache.cache_key(_problem(short_cycle, grids=GRIDS.with_steps(5_000.0))),
        "params": cache.cache_key(_problem(short_cycle, params=load_plant_params(
            overrides={"vehicle.mass_hybrid_kg": 1300.0}))),
        "cycle": cache.cache_key(_problem("nedc")),
    }
    assert base not in others.values() and len(set(others.values())) == len(others)


def test_a_hit_solves_nothing_and_a_damaged_entry_is_solved_again(short_cycle, tmp_path, monkeypatch):
    import mhems_offline.dp.solver as solver

    path, first = cache.get_or_solve(str(short_cycle), "hybrid-cold", grids=GRIDS, directory=tmp_path)
    assert not first["cached"] and path.parent == tmp_path and path.name.startswith("nedc60-hybrid-cold-theta-")
    assert path == cache.policy_path(_problem(short_cycle), tmp_path)

    def no_solve(*_a, **_k):
        raise AssertionError("solved although cached")

    monkeypatch.setattr(solver, "solve", no_solve)
    again_path, again = cache.get_or_solve(str(short_cycle), "hybrid-cold", grids=GRIDS, directory=tmp_path)
    assert again_path == path and again["cached"] and again["fuel_g"] == first["fuel_g"]
    assert again["policy_sha256"] == first["policy_sha256"]
    monkeypatch.undo()

    path.write_bytes(path.read_bytes()[:100])  # truncated: unusable, so not a hit
    assert cache.lookup(_problem(short_cycle), tmp_path) is None
    _p, redone = cache.get_or_solve(str(short_cycle), "hybrid-cold", grids=GRIDS, directory=tmp_path)
    assert not redone["cached"] and redone["fuel_g"] == first["fuel_g"]


def test_the_directory_follows_the_environment(tmp_path, monkeypatch):
    monkeypatch.setenv("MHEMS_CACHE_DIR", str(tmp_path / "elsewhere"))
    assert cache.cache_dir() == tmp_path / "elsewhere"
    monkeypatch.delenv("MHEMS_CACHE_DIR")
    assert cache.cache_dir().parts[-2:] == (".cache", "policies")
