"""Shared fixtures of the offline DP tests: parameters, short cycles, coarse grids."""

from __future__ import annotations

import pytest

from mhems.cycles import load_cycle
from mhems.params import load_plant_params
from mhems_offline.dp.problem import DPGrids, load_dp_grids


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "dask: starts a local Dask cluster (worker processes, loopback only); "
                                       "runs in make test")


@pytest.fixture(scope="session")
def params():
    return load_plant_params()


@pytest.fixture(scope="session")
def nedc():
    return load_cycle("nedc")


@pytest.fixture(scope="session")
def default_grids() -> DPGrids:
    return load_dp_grids()


@pytest.fixture(scope="session")
def coarse_grids(default_grids) -> DPGrids:
    """5 kJ x 5 K x sigma 0.25: 31 x 13 states, 7 controls (fast, still non-trivial)."""
    return default_grids.with_steps(5000.0, 5.0, 0.25)
