"""Shared fixtures of the causal-EMS tests: one coarse SDP trained on the NEDC for the
mpc and the ``mhems preview`` tests alike."""

from __future__ import annotations

import pytest

from mhems_offline.causal.train import train_sdp

#: coarse grids and few iterations: the SDP trains in seconds, still non-trivial
COARSE = {"energy_step_j": 10000.0, "temp_step_k": 20.0, "sigma_step": 0.5, "max_iter": 60, "gamma": 0.95}


@pytest.fixture(scope="session")
def coarse_sdp_options():
    """The training options of :func:`sdp` (a copy), for a test that trains its own."""
    return dict(COARSE)


@pytest.fixture(scope="session")
def sdp(nedc, tmp_path_factory):
    """The path of an SDP strategy file (``hybrid-cold``) trained on the NEDC's first two
    200 s windows; read-only, so one training serves every module."""
    sf, _ = train_sdp([nedc.window(0, 200), nedc.window(200, 400)], "hybrid-cold", options=COARSE)
    return sf.save(tmp_path_factory.mktemp("sdp") / "sdp.npz")
