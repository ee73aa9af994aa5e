"""Synthetic strategy files for the causal strategies' tests (no training needed)."""

from __future__ import annotations

import numpy as np
import pytest

from mhems.model import comfort
from mhems.params import load_plant_params
from mhems.settings import get_setting
from mhems.strategy_file import StrategyFile, make_metadata

from causal_cases import CONTROLS



@pytest.fixture(scope="session")
def plant():
    return get_setting("hybrid-cold").plant(load_plant_params())


def _meta(kind, plant, with_theta, **extra):
    extra.setdefault("options", {})
    return make_metadata(kind, powertrain="hybrid", params_sha256=plant.sha256, params_source=plant.source,
                         with_theta=with_theta, training_cycles=[], setting="hybrid-cold", **extra)


def _table():
    return (np.array([m for m, _ in CONTROLS], dtype=np.uint8), np.array([s for _, s in CONTROLS]))


@pytest.fixture(scope="session")
def flat_sdp(plant):
    """An sdp file with two bins (standstill, moving) and a cost-to-go of 0 everywhere: its
    lookahead is the feasible control of least stage cost."""
    md_, dt = plant.modes, plant.simulation.time_step_s
    codes = comfort.state_codes(comfort.dwell_steps(md_.engine_on_min_s, dt), comfort.dwell_steps(md_.engine_off_min_s, dt))
    cm, cs = _table()
    n_cls = len(codes)
    arrays = {"speed_edges_m_s": np.array([0.05]), "accel_edges_m_s2": np.array([0.0]),
              "cell_bin": np.array([[0, 0], [1, 1]], dtype=np.int64), "bin_speed_m_s": np.array([0.0, 10.0]),
              "bin_accel_m_s2": np.array([0.0, 0.0]), "transition": np.array([[0.9, 0.1], [0.1, 0.9]]),
              "energy_axis_j": np.array([0.0, 150_000.0]), "temp_axis_c": np.array([20.0, 80.0]),
              "mode_prev_axis": np.array(codes, dtype=np.uint8), "mode_prev_class": np.arange(n_cls, dtype=np.uint8),
              "control_mode": cm, "control_sigma": cs, "cost_q": np.zeros((2, 2, n_cls, 2), dtype=np.uint16),
              "cost_offset_g": np.zeros(2), "cost_scale_g": np.ones(2)}
    return StrategyFile(_meta("sdp", plant, True, options={"reserve_power_w": 0.0}), arrays)


@pytest.fixture(scope="session")
def ecms_file(plant):
    cm, cs = _table()
    arrays = {"band_edges_c": np.array([50.0]), "band_lambda_g_per_j": np.array([9e-5, 7e-5]),
              "reserve_speed_edges_m_s": np.array([5.0]), "reserve_accel_edges_m_s2": np.array([0.0]),
              "reserve_table_j": np.zeros((2, 2)),
              "control_mode": cm, "control_sigma": cs}
    return StrategyFile(_meta("ecms", plant, True, **{"lambda": {"kp": 1.0, "e_target_j": 60_000.0}}), arrays)
