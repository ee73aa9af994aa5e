"""Shared fixtures of the library tests (no ROS needed)."""

from pathlib import Path

import pytest

from mhems.params import DEFAULT_PLANT_FILE, load_plant_params


@pytest.fixture(scope="session")
def params():
    return load_plant_params()


@pytest.fixture
def plant_yaml_text() -> str:
    return Path(DEFAULT_PLANT_FILE).read_text()
