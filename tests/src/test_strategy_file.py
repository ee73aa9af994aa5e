"""Strategy files (mhems.strategy_file): round trip, and every refusal names the file and the mismatch."""

from __future__ import annotations

import io
import json
import zipfile

import numpy as np
import pytest

from mhems.errors import StrategyError, StrategyFileError
from mhems.params import load_plant_params
from mhems.settings import get_setting
from mhems.strategy_file import FORMAT_VERSION, StrategyFile, load_strategy_file, make_metadata


@pytest.fixture(scope="module")
def plant():
    return get_setting("hybrid-cold").plant(load_plant_params())


def ecms_file(plant, **md) -> StrategyFile:
    meta = make_metadata("ecms", powertrain="hybrid", params_sha256=plant.sha256, with_theta=True,
                         training_cycles=[{"name": "nedc", "sha256": "x", "n_steps": 1180}], setting="hybrid-cold",
                         options={}, **{"lambda": {"kp": 0.5, "e_target_j": 50_000.0}})
    meta.update(md)
    arrays = {"band_edges_c": np.array([50.0]), "band_lambda_g_per_j": np.array([8e-5, 7e-5]),
              "reserve_speed_edges_m_s": np.array([5.0]), "reserve_accel_edges_m_s2": np.array([0.0]),
              "reserve_table_j": np.array([[0.0, 500.0], [1000.0, 2000.0]]),
              "control_mode": np.array([1, 2, 2, 3], dtype=np.uint8),
              "control_sigma": np.array([0.0, 0.0, 1.0, 0.0])}
    return StrategyFile(meta, arrays)


def test_round_trip(plant, tmp_path):
    sf = ecms_file(plant)
    p = sf.save(tmp_path / "e.npz")
    back = load_strategy_file(p, kind="ecms", powertrain="hybrid", params_sha256=plant.sha256)
    assert back.sha256 == sf.sha256 and back.kind == "ecms" and back.with_theta
    assert back.metadata["format_version"] == FORMAT_VERSION and back.metadata["lambda"]["kp"] == 0.5
    np.testing.assert_array_equal(back.arrays["band_lambda_g_per_j"], [8e-5, 7e-5])
    # a plain numpy reader can open it, no pickle
    with np.load(p, allow_pickle=False) as z:
        assert json.loads(str(z["metadata"][()]))["kind"] == "ecms"


@pytest.mark.parametrize("what,kw,match", [
    ("kind", {"kind": "sdp"}, "of kind 'ecms', expected 'sdp'"),
    ("powertrain", {"powertrain": "conventional"}, "trained for the hybrid powertrain, the run is conventional"),
    ("params", {"params_sha256": "f" * 64}, "trained for parameters .*, the run uses ffffffffffff"),
])
def test_refuses_a_mismatch_naming_the_file(plant, tmp_path, what, kw, match):
    p = ecms_file(plant).save(tmp_path / f"{what}.npz")
    with pytest.raises(StrategyFileError, match=match) as e:
        load_strategy_file(p, **kw)
    assert str(p) in str(e.value)
    assert isinstance(e.value, StrategyError)  # what the strategy factories raise


def test_refuses_truncated_and_missing(plant, tmp_path):
    p = ecms_file(plant).save(tmp_path / "e.npz")
    data = p.read_bytes()
    cut = tmp_path / "cut.npz"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(StrategyFileError, match=f"{cut}: truncated or corrupt"):
        load_strategy_file(cut)
    with pytest.raises(StrategyFileError, match="no such strategy file"):
        load_strategy_file(tmp_path / "none.npz")
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip")
    with pytest.raises(StrategyFileError, match=f"{junk}: truncated or corrupt"):
        load_strategy_file(junk)


def _rewrite_metadata(src, dst, **changes):
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for info in zin.infolist():
            raw = zin.read(info)
            if info.filename == "metadata.npy":
                md = json.loads(str(np.load(io.BytesIO(raw))[()]))
                md.update(changes)
                b = io.BytesIO()
                np.lib.format.write_array(b, np.array(json.dumps(md)))
                raw = b.getvalue()
            zout.writestr(info.filename, raw)


@pytest.mark.parametrize("changes,match", [
    ({"format_version": 99}, "strategy format version 99; this mhems reads version 1"),
    ({"format": "mhems-policy"}, "not an mhems strategy file"),
    ({"kind": "mpc"}, "unknown strategy kind 'mpc'"),
])
def test_refuses_other_versions_and_formats(plant, tmp_path, changes, match):
    p = ecms_file(plant).save(tmp_path / "e.npz")
    bad = tmp_path / "bad.npz"
    _rewrite_metadata(p, bad, **changes)
    with pytest.raises(StrategyFileError, match=match) as e:
        load_strategy_file(bad)
    assert str(bad) in str(e.value)


def test_refuses_inconsistent_arrays(plant):
    sf = ecms_file(plant)
    arrays = dict(sf.arrays, band_edges_c=np.array([60.0, 50.0]))
    with pytest.raises(StrategyFileError, match="band_edges_c"):
        StrategyFile(sf.metadata, arrays)
    arrays = dict(sf.arrays, control_mode=np.array([1, 2, 4, 3], dtype=np.uint8))
    with pytest.raises(StrategyFileError, match="control table"):
        StrategyFile(sf.metadata, arrays)
    arrays = {k: v for k, v in sf.arrays.items() if k != "control_sigma"}
    with pytest.raises(StrategyFileError, match="member control_sigma missing"):
        StrategyFile(sf.metadata, arrays)
