"""Policy file format, validation, and lookup (synthetic policies; no DP solve needed)."""

from __future__ import annotations

import hashlib
import io
import json
import time
import zipfile

import numpy as np
import pytest

from mhems.cycles import load_cycle
from mhems.errors import PolicyError
from mhems.params import load_plant_params
from mhems.policy import (FALLBACK_CONTROL, FORMAT_VERSION, NO_CONTROL, Policy, load_policy, make_metadata,
                          policy_from_bytes, read_metadata)
from mhems.settings import get_setting
from mhems.simulate import simulate

N_STEPS = 6
E_AXIS = np.arange(0.0, 150_001.0, 50_000.0)  # 0, 50, 100, 150 kJ
T_AXIS = np.array([20.0, 50.0, 80.0])
CONTROLS = [(1, 0.0), (2, 0.0), (2, 0.5), (2, 1.0), (3, 0.0)]


def _policy(with_theta: bool = True, cycle_sha: str = "a" * 64, params_sha: str = "b" * 64) -> Policy:
    shape = (N_STEPS, E_AXIS.size, 3) + ((T_AXIS.size,) if with_theta else ())
    # control index encodes (k, i_E, i_pre, i_T) so that each lookup can be checked
    k, ie, ip, *it = np.indices(shape)
    cmap = ((k + ie + ip + (it[0] if it else 0)) % len(CONTROLS)).astype(np.uint8)
    md = make_metadata(setting="hybrid-cold", powertrain="hybrid", with_theta=with_theta, cycle="nedc",
                       cycle_sha256=cycle_sha, cycle_n_steps=N_STEPS, params_sha256=params_sha,
                       params_source="params/plant.yaml", grids={"energy_j": {"n": 4}}, solver="test",
                       solver_version="0", dp_fuel_g=1.5)
    return Policy(cmap, np.array([m for m, _ in CONTROLS], dtype=np.uint8), np.array([s for _, s in CONTROLS]),
                  E_AXIS, np.array([1, 2, 3], dtype=np.uint8), T_AXIS, md)


def _expected(pol: Policy, k: int, ie: int, ip: int, it: int | None) -> tuple[int, float]:
    idx = pol.control_map[(k, ie, ip) + ((it,) if it is not None else ())]
    return CONTROLS[idx]


@pytest.mark.parametrize("with_theta", [True, False])
def test_round_trip(tmp_path, with_theta):
    pol = _policy(with_theta)
    path = pol.save(tmp_path / "p.npz")
    back = load_policy(path)
    assert back.metadata == pol.metadata
    np.testing.assert_array_equal(back.control_map, pol.control_map)
    np.testing.assert_array_equal(back.energy_axis_j, E_AXIS)
    np.testing.assert_array_equal(back.temp_axis_c, T_AXIS)
    assert back.controls == CONTROLS
    assert back.with_theta is with_theta
    assert back.sha256 == hashlib.sha256(path.read_bytes()).hexdigest() == pol.sha256
    assert read_metadata(path)["format_version"] == FORMAT_VERSION
    # plain numpy can read it too (documented format)
    with np.load(path, allow_pickle=False) as z:
        assert json.loads(str(z["metadata"][()]))["cycle"] == "nedc"


def test_lookup_nearest_exact_pre_and_clamped():
    pol = _policy(True)
    # nearest in E: 24 kJ -> 0, 26 kJ -> 50 kJ, exact half-way (25 kJ) -> upper
    assert pol.lookup(2, 24_000.0, 1, 20.0) == _expected(pol, 2, 0, 0, 0)
    assert pol.lookup(2, 26_000.0, 1, 20.0) == _expected(pol, 2, 1, 0, 0)
    assert pol.lookup(2, 25_000.0, 1, 20.0) == _expected(pol, 2, 1, 0, 0)
    # theta nearest; phi_pre exact
    assert pol.lookup(3, 100_000.0, 3, 64.0) == _expected(pol, 3, 2, 2, 1)
    assert pol.lookup(3, 100_000.0, 2, 66.0) == _expected(pol, 3, 2, 1, 2)
    # clamped beyond the grids
    assert pol.lookup(0, -5.0, 1, -40.0) == _expected(pol, 0, 0, 0, 0)
    assert pol.lookup(5, 1e9, 3, 500.0) == _expected(pol, 5, 3, 2, 2)
    # numpy scalars work as well
    assert pol.lookup(np.int64(1), np.float64(50_000.0), np.int64(2), np.float64(50.0)) == _expected(pol, 1, 1, 1, 1)


def test_lookup_without_theta_ignores_temperature():
    pol = _policy(False)
    assert pol.lookup(4, 150_000.0, 2, 20.0) == pol.lookup(4, 150_000.0, 2, 80.0) == _expected(pol, 4, 3, 1, None)


def test_lookup_errors():
    pol = _policy(True)
    with pytest.raises(PolicyError, match=r"step 6 is beyond the policy's map \(steps 0..5"):
        pol.lookup(6, 0.0, 3, 20.0)
    with pytest.raises(PolicyError, match="step -1 is beyond"):
        pol.lookup(-1, 0.0, 3, 20.0)
    with pytest.raises(PolicyError, match="previous mode 4 is not on the policy's phi_pre axis"):
        pol.lookup(0, 0.0, 4, 20.0)


def test_no_control_falls_back_to_engine_driving():
    pol = _policy(True)
    cmap = pol.control_map.copy()
    cmap[0, 0, 0, 0] = NO_CONTROL
    p2 = Policy(cmap, pol.control_mode, pol.control_sigma, E_AXIS, pol.mode_prev_axis, T_AXIS, pol.metadata)
    assert p2.lookup(0, 0.0, 1, 20.0) == FALLBACK_CONTROL == (3, 0.0)


def test_non_uniform_axis_nearest():
    pol = _policy(True)
    e = np.array([0.0, 1000.0, 5000.0, 150_000.0])
    p2 = Policy(pol.control_map, pol.control_mode, pol.control_sigma, e, pol.mode_prev_axis, T_AXIS, pol.metadata)
    assert p2.lookup(1, 2999.0, 1, 20.0) == _expected(p2, 1, 1, 0, 0)
    assert p2.lookup(1, 3001.0, 1, 20.0) == _expected(p2, 1, 2, 0, 0)
    assert p2.lookup(1, 3000.0, 1, 20.0) == _expected(p2, 1, 2, 0, 0)  # half-way: upper, as uniform


def test_lookup_is_fast():
    pol = _policy(True)
    lk = pol.lookup
    n = 50_000
    t0 = time.perf_counter()
    for i in range(n):
        lk(i % N_STEPS, 61_234.5, 2, 33.3)
    us = (time.perf_counter() - t0) / n * 1e6
    print(f"policy lookup: {us:.2f} us per call")
    assert us < 50.0  # generous: a few microseconds on the 2-core machine


def test_mismatch_messages(tmp_path):
    path = _policy(True, cycle_sha="ab12" * 16, params_sha="cd34" * 16).save(tmp_path / "p.npz")
    with pytest.raises(PolicyError, match=r"policy was solved for cycle 'nedc' \(sha256 ab12ab12ab12\) but the run "
                                          r"uses 'jc08' \(sha256 ef56ef56ef56\)"):
        load_policy(path, expect_cycle_sha256="ef56" * 16, cycle_name="jc08")
    with pytest.raises(PolicyError, match=r"but the run uses a cycle with sha256 ef56ef56ef56"):
        load_policy(path, expect_cycle_sha256="ef56" * 16)
    with pytest.raises(PolicyError, match=r"plant parameters sha256 cd34cd34cd34 \(params/plant.yaml\) but the run "
                                          r"uses parameters sha256 0000"):
        load_policy(path, expect_params_sha256="0" * 64)
    with pytest.raises(PolicyError, match="solved for the hybrid powertrain but the run uses the conventional"):
        load_policy(path, expect_powertrain="conventional")
    # matching expectations pass
    load_policy(path, "ab12" * 16, "cd34" * 16, expect_powertrain="hybrid")


def test_missing_truncated_corrupt(tmp_path):
    with pytest.raises(PolicyError, match="no such policy file"):
        load_policy(tmp_path / "none.npz")
    data = _policy(True).to_bytes()
    for cut in (len(data) // 2, 100, len(data) - 10):
        p = tmp_path / f"cut{cut}.npz"
        p.write_bytes(data[:cut])
        with pytest.raises(PolicyError, match="truncated or corrupt policy file"):
            load_policy(p)
    p = tmp_path / "text.npz"
    p.write_text("this is not a policy")
    with pytest.raises(PolicyError, match="truncated or corrupt policy file"):
        load_policy(p)
    # flipped bytes in the middle of the compressed map
    bad = bytearray(data)
    mid = len(bad) // 2
    bad[mid:mid + 16] = bytes(16)
    with pytest.raises(PolicyError, match="truncated or corrupt|control_map|: corrupt"):
        policy_from_bytes(bytes(bad), where="flipped")


def _rewrite(data: bytes, **replace) -> bytes:
    """Copy of a policy file with some members replaced (arrays) or metadata edited (dict)."""
    src = zipfile.ZipFile(io.BytesIO(data))
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for info in src.infolist():
            name = info.filename[:-4]
            if name in replace:
                arr = replace[name]
                if name == "metadata":
                    arr = np.array(json.dumps(arr))
                with zf.open(info.filename, "w") as f:
                    np.lib.format.write_array(f, np.asanyarray(arr), allow_pickle=False)
            else:
                zf.writestr(info.filename, src.read(info.filename))
    return out.getvalue()


def test_wrong_version_and_inconsistent_shapes(tmp_path):
    pol = _policy(True)
    data = pol.to_bytes()
    md = dict(pol.metadata, format_version=99)
    with pytest.raises(PolicyError, match=f"policy format version 99; this mhems reads version {FORMAT_VERSION}"):
        policy_from_bytes(_rewrite(data, metadata=md))
    with pytest.raises(PolicyError, match=r"control_map has shape \(6, 4, 3, 2\), but the axes .* need \(6, 4, 3, 3\)"):
        policy_from_bytes(_rewrite(data, control_map=pol.control_map[..., :2].copy()))
    with pytest.raises(PolicyError, match=r"need \(7, 4, 3, 3\)"):
        policy_from_bytes(_rewrite(data, metadata=dict(pol.metadata, cycle_n_steps=7)))
    with pytest.raises(PolicyError, match=r"control_map has 4 axes; with_theta=False needs 3|control_map has shape \(6, 4, 3, 3\), .* need \(6, 4, 3\)"):
        policy_from_bytes(_rewrite(data, metadata=dict(pol.metadata, with_theta=False)))
    with pytest.raises(PolicyError, match="control_mode and control_sigma must be 1-d of equal length"):
        policy_from_bytes(_rewrite(data, control_sigma=np.zeros(3)))
    with pytest.raises(PolicyError, match="holds index 7 beyond the 5 controls"):
        cm = pol.control_map.copy()
        cm[1, 1, 1, 1] = 7
        policy_from_bytes(_rewrite(data, control_map=cm))
    with pytest.raises(PolicyError, match="energy_axis_j must be a non-empty, finite, strictly increasing"):
        policy_from_bytes(_rewrite(data, energy_axis_j=E_AXIS[::-1].copy()))
    md = dict(pol.metadata)
    md.pop("cycle_sha256")
    with pytest.raises(PolicyError, match="metadata lacks key 'cycle_sha256'"):
        policy_from_bytes(_rewrite(data, metadata=md))


def test_controller_drives_simulate():
    """A policy's controller runs in ``simulate``; every step gets the looked-up control (the
    plant applies it, or overrides it where it is infeasible at the state: the synthetic map's
    controls are not the DP's)."""
    # without dwell times the synthetic map's phi_pre axis [1, 2, 3] covers every state
    params = load_plant_params(overrides={"modes.engine_on_min_s": 0.0, "modes.engine_off_min_s": 0.0})
    cycle = load_cycle("nedc").window(0, N_STEPS)
    pol = _policy(True, cycle_sha=cycle.sha256, params_sha=params.sha256)
    x0 = get_setting("hybrid-cold").initial_state(params)
    tr = simulate(cycle, params, x0, lambda k, x, v, a: pol.lookup(k, x[0], x[1], x[2]))  # the nearest-grid rule
    for k in range(N_STEPS):
        want = pol.lookup(k, tr.rotor_energy_j[k], int(tr.mode_prev[k]), tr.temp_powertrain_c[k])
        assert (tr.mode[k], tr.sigma[k]) == want if not tr.infeasible[k] else tr.override[k] > 0
    assert not tr.infeasible.all()


@pytest.mark.slow
def test_a_policy_declaring_a_huge_map_is_refused_before_decompressing(tmp_path):
    """A member that declares 1e14 elements, and a map that inflates to 2 GB: refused from
    the headers in well under a second, without allocating the data."""
    import resource

    pol = _policy(True)
    data = pol.to_bytes()
    # 1e14-element map: only the .npy header is replaced (the data is never reached)
    src = zipfile.ZipFile(io.BytesIO(data))
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for info in src.infolist():
            if info.filename == "control_map.npy":
                buf = io.BytesIO()
                np.lib.format.write_array_header_2_0(buf, {"descr": "|u1", "fortran_order": False,
                                                           "shape": (10 ** 8, 10 ** 6)})
                zf.writestr(info.filename, buf.getvalue() + bytes(64))
            else:
                zf.writestr(info.filename, src.read(info.filename))
    t = time.perf_counter()
    with pytest.raises(PolicyError, match="control_map"):
        policy_from_bytes(out.getvalue(), where="bomb")
    assert time.perf_counter() - t < 1.0
    # a 2 GB map of zeros deflated to about 2 MB, with metadata that agrees with it
    n = 2 * 10 ** 9 // (4 * 3 * 3)
    md = dict(pol.metadata, cycle_n_steps=n)
    hdr = io.BytesIO()
    np.lib.format.write_array_header_2_0(hdr, {"descr": "|u1", "fortran_order": False, "shape": (n, 4, 3, 3)})
    raw = hdr.getvalue()
    big = tmp_path / "bomb.npz"
    with zipfile.ZipFile(big, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for info in src.infolist():
            name = info.filename[:-4]
            if name == "control_map":
                zi = zipfile.ZipInfo(info.filename)
                zi.compress_type = zipfile.ZIP_DEFLATED
                with zf.open(zi, "w", force_zip64=True) as f:
                    f.write(raw)
                    chunk = bytes(1 << 24)
                    left = n * 36
                    while left > 0:
                        f.write(chunk[:min(left, len(chunk))])
                        left -= len(chunk)
            elif name == "metadata":
                b = io.BytesIO()
                np.lib.format.write_array(b, np.array(json.dumps(md)))
                zf.writestr(info.filename, b.getvalue())
            else:
                zf.writestr(info.filename, src.read(info.filename))
    assert big.stat().st_size < 10e6
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t = time.perf_counter()
    with pytest.raises(PolicyError, match="bytes|at most"):
        load_policy(big)
    assert time.perf_counter() - t < 1.0
    assert (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss0) / 1024 < 100  # MiB


def test_version_2_file_is_refused_with_its_version(tmp_path):
    """A v2 file (no mode_prev_class, a cost_class_of_mode member) is refused by its version,
    not as a file with a member missing."""
    assert FORMAT_VERSION == 3
    pol = _policy(True)
    buf = io.BytesIO()
    with zipfile.ZipFile(io.BytesIO(pol.to_bytes())) as src, zipfile.ZipFile(buf, "w") as dst:
        for info in src.infolist():
            if info.filename == "mode_prev_class.npy":
                continue
            if info.filename == "metadata.npy":
                b = io.BytesIO()
                np.save(b, np.array(json.dumps(dict(pol.metadata, format_version=2))))
                dst.writestr(info.filename, b.getvalue())
            else:
                dst.writestr(info.filename, src.read(info.filename))
        b = io.BytesIO()
        np.save(b, np.array([0, 1, 1], dtype=np.int8))
        dst.writestr("cost_class_of_mode.npy", b.getvalue())
    (tmp_path / "v2.npz").write_bytes(buf.getvalue())
    with pytest.raises(PolicyError, match=r"v2\.npz: policy format version 2; this mhems reads version 3 "
                                          r"\(solve the policy again\)"):
        load_policy(tmp_path / "v2.npz")


def test_phi_pre_codes_share_class_rows():
    """With dwell locks the map's third axis is the class: codes 2 and 3 share row 1, the
    locked code 5 (mode 2, 1 step left) has row 2; lookups follow the code's row."""
    shape = (N_STEPS, E_AXIS.size, 3, T_AXIS.size)
    cmap = np.zeros(shape, dtype=np.uint8)
    cmap[:, :, 0] = 0   # class 0 (code 1): flywheel driving
    cmap[:, :, 1] = 4   # class 1 (codes 2, 3): engine driving
    cmap[:, :, 2] = 3   # class 2 (code 5): hybrid, sigma 1
    base = _policy(True)
    pol = Policy(cmap, base.control_mode, base.control_sigma, E_AXIS, np.array([1, 2, 3, 5]), T_AXIS,
                 base.metadata, mode_prev_class=np.array([0, 1, 1, 2]))
    assert [pol.lookup(0, 60e3, c, 50.0) for c in (1, 2, 3, 5)] == [(1, 0.0), (3, 0.0), (3, 0.0), (2, 1.0)]
    back = policy_from_bytes(pol.to_bytes())
    np.testing.assert_array_equal(back.mode_prev_class, [0, 1, 1, 2])
    assert back.lookup(3, 60e3, 5, 50.0) == (2, 1.0)
    with pytest.raises(PolicyError, match="previous mode 4 is not on the policy's phi_pre axis"):
        pol.lookup(0, 60e3, 4, 50.0)
    with pytest.raises(PolicyError, match="mode_prev_class must give each of the 4 phi_pre codes a class row"):
        Policy(cmap, base.control_mode, base.control_sigma, E_AXIS, np.array([1, 2, 3, 5]), T_AXIS,
               base.metadata, mode_prev_class=np.array([0, 1, 1, 3]))
