"""The route map's zones and rates (``mhems.route``) and the route preview's kept plan, speed
lattice and dwell expectation (``mhems.preview.route``), each on a known answer.

A trace made of constant-rate ramps and plateaus is its own map: the zones come out at its
plateaus' speeds, changing where its ramps start (up) or end (down); the rates at its ramps'.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal

from mhems.cycles import Cycle, load_cycle
from mhems.errors import CycleError, FileFormatError, StrategyError
from mhems.preview import make_provider, trace_window
from mhems.preview.rmse import preview_rmse_kmh
from mhems.route import Route, extract_route, load_route, save_route


def _cycle(speed_m_s, name="synthetic") -> Cycle:
    v = np.asarray(speed_m_s, dtype=np.float64)
    return Cycle(name, f"<{name}>", np.arange(v.size, dtype=np.float64), v * 3.6)


def _ramp(v0: float, v1: float, rate: float) -> list[float]:
    n = int(round(abs(v1 - v0) / rate))
    return [v0 + (v1 - v0) * i / n for i in range(1, n + 1)]


@pytest.fixture(scope="module")
def stepped() -> Cycle:
    """Stand 4 s; up to 10 m/s at 1 m/s2 (50 m), 10 m/s to 450 m; up to 20 m/s (to 600 m),
    20 m/s to 1200 m; down to 10 m/s (it is at 10 m/s at 1350 m), 10 m/s to 1550 m; brake to
    rest at 1600 m; stand 5 s."""
    v = ([0.0] * 4 + _ramp(0, 10, 1) + [10.0] * 40 + _ramp(10, 20, 1) + [20.0] * 30 + _ramp(20, 10, 1)
         + [10.0] * 20 + _ramp(10, 0, 1) + [0.0] * 5)
    return _cycle(v, "stepped")


# --- the map: zones at the speed's change points, rates per zone ---------------------------------
def test_changepoint_zones_at_the_real_change_points(stepped):
    r = extract_route(stepped)
    zs, zv = r.speed_zones()
    assert_allclose(r.stop_distance_m, [0.0, 1600.0], atol=1e-9)
    assert_allclose(zv, [10.0, 20.0, 10.0])  # the plateaus, not dragged by the ramps
    # up: where the car leaves 10 m/s (450 m); down: where it has reached 10 m/s (1350 m)
    assert zs[0] == 0.0 and abs(zs[1] - 450.0) < 10.0 and abs(zs[2] - 1350.0) < 10.0
    assert r.source["zones"] == "changepoint" and r.source["zone_length_m"] == 200.0
    # the map's kinematics then follow the trace to under 1 km/h at 15 s; fixed boxes of 500 m
    # put the changes elsewhere and miss it by more than twice that
    p = make_provider("route", stepped, 20, route=r, blend_s=0.0, lattice_m_s=0.0, dwell="stop")
    assert preview_rmse_kmh(p, stepped)["15"] < 1.0
    fixed = extract_route(stepped, zones="fixed", zone_length_m=500.0)
    assert preview_rmse_kmh(make_provider("route", stepped, 20, route=fixed, blend_s=0.0, lattice_m_s=0.0, dwell="stop"),
                            stepped)["15"] > 2.0


def test_changepoint_zones_respect_the_shortest_zone(stepped):
    # zones of at least 600 m: the last 10 m/s stretch (about 200 m) joins the 20 m/s one
    zs, zv = extract_route(stepped, zone_length_m=600.0).speed_zones()
    assert_allclose(zv, [10.0, 18.0])
    # a cruise shorter than two such zones (1500 m < 2 x 800 m) is one zone at its mean speed
    zs, zv = extract_route(stepped, zone_length_m=800.0).speed_zones()
    assert zv.size == 1 and zv[0] == pytest.approx(np.mean(stepped.speed_m_s[13:124]))  # the launch and final braking left out
    # a penalty above the whole error leaves one zone per segment
    assert extract_route(stepped, zone_penalty=1e9).speed_zones()[1].size == 1
    with pytest.raises(CycleError, match="speed zones must be one of changepoint, fixed, got 'boxes'"):
        extract_route(stepped, zones="boxes")
    with pytest.raises(CycleError, match="speed zone penalty must be finite and >= 0, got -1"):
        extract_route(stepped, zone_penalty=-1)


def test_zone_rates_are_each_zones_own(tmp_path):
    # launch at 2 m/s2 to 10 m/s, 10 m/s to 460 m, up at 0.5 m/s2 to 15 m/s, brake at 0.5 m/s2
    v = ([0.0] * 3 + _ramp(0, 10, 2) + [10.0] * 45 + _ramp(10, 15, 0.5) + [15.0] * 40 + _ramp(15, 0, 0.5)
         + [0.0] * 3)
    r = extract_route(_cycle(v))
    acc, dec = r.zone_rates()
    assert acc.size == 2 and acc[0] == pytest.approx(2.0) and acc[1] == pytest.approx(0.5)
    assert dec[-1] == pytest.approx(0.5)
    assert r.accel_m_s2 == pytest.approx(0.5)  # the route's median: what the launch was predicted with
    # the JSON keeps them per zone; a zone without them reads as the route's rates
    back = load_route(save_route(r, tmp_path / "r.json"))
    assert_array_equal(back.zone_rates()[0], acc)
    assert_array_equal(back.zone_rates()[1], dec)
    d = r.to_dict()
    assert d["segments"][0]["zones"][0]["accel_m_s2"] == pytest.approx(2.0)
    del d["segments"][0]["zones"][0]["accel_m_s2"]
    assert Route.from_dict(json.loads(json.dumps(d))).zone_rates()[0][0] == pytest.approx(r.accel_m_s2)
    d["segments"][0]["zones"][1]["decel_m_s2"] = -1.0
    with pytest.raises(FileFormatError, match=r"segments\[0\].zones\[1\].decel_m_s2: must be finite, > 0"):
        Route.from_dict(d)
    # a map without zone rates (format 1 as before) has none, and the route's everywhere
    plain = Route("m", np.array([0.0, 100.0]), np.array([0.0, 0.0]), np.array([10.0]), 1.0, 2.0)
    assert plain.zone_accel_m_s2 is None and plain.zone_rates()[1].tolist() == [2.0]


def test_the_launch_follows_the_zones_rate():
    # the launch at 2 m/s2 is predicted at 2 m/s2, not at the route's median 0.5
    v = ([0.0] * 3 + _ramp(0, 10, 2) + [10.0] * 45 + _ramp(10, 15, 0.5) + [15.0] * 40 + _ramp(15, 0, 0.5)
         + [0.0] * 3)
    c = _cycle(v)
    p = make_provider("route", c, 10, blend_s=0.0, lattice_m_s=0.0, dwell="stop")
    out = p.predict(1)  # standing at t_2, leaves after t_3
    assert_allclose(out[:8], trace_window(c, 1, 10)[:8], atol=1e-9)


# --- the kept plan ----------------------------------------------------------------------------
def test_kept_plan_is_shifted_while_the_car_follows_it(stepped):
    # the stepped trace's exact map: its kinematics are the trace
    exact = Route("stepped", np.array([0.0, 1600.0]), np.array([3.0, 0.0]), np.array([20.0]), 1.0, 1.0, {},
                  np.array([0.0, 450.0, 1350.0]), np.array([10.0, 20.0, 10.0]))
    p = make_provider("route", stepped, 15, route=exact, blend_s=0.0, lattice_m_s=0.0, replan_tol_m_s=0.5,
                      dwell="stop")
    for k in range(stepped.n_steps):
        assert_allclose(p.predict(k), trace_window(stepped, k, 15), atol=1e-9, err_msg=f"step {k}")
    # the car follows its map: a plan lasts until it runs out, 30 samples beyond the horizon
    assert p.replans == -(-stepped.n_steps // 31)
    # successive previews share their samples bit for bit: what the mpc's stage cache keys on
    assert_array_equal(p.predict(41)[1:-1], p.predict(40)[2:])
    # tolerance 0 (the default): a new plan every step (the profile from each step's state alone)
    q = make_provider("route", stepped, 15, route=exact, blend_s=0.0, lattice_m_s=0.0, replan_tol_m_s=0.0,
                      dwell="stop")
    for k in range(stepped.n_steps):
        q.predict(k)
    assert q.replans == stepped.n_steps


def test_a_car_off_the_plan_gets_a_new_one_and_the_order_of_calls_does_not_matter():
    c = load_cycle("cadc_urban")
    p = make_provider("route", c, 15, replan_tol_m_s=0.5)
    first = [p.predict(k) for k in range(300)]
    anchors = p._anchor[:300]
    assert 20 < p.replans < 150  # kept for most steps, re-planned where the driver left the plan
    for k in range(1, 300):
        if anchors[k] == k:  # a new plan: the speed at t_{k+1} was off the last plan's
            j = anchors[k - 1]
            kept = p._plan(j)
            plan_a = kept[0][k - j] - kept[0][k - j - 1] if k > j else 0.0
            off = (abs(kept[0][k - j] - c.speed_m_s[k + 1]) > 0.5 or abs(kept[1][k - j] - p._s[k + 1]) > 5.0
                   or abs(plan_a - (c.speed_m_s[k + 1] - c.speed_m_s[k])) > 0.25)
            assert off or k - j + 15 > p._plan_len, f"step {k}"
        elif k > 0:  # kept: the shifted plan, the present demand's speed first
            j = anchors[k]
            assert_array_equal(first[k][1:], p._plan(j)[0][k - j + 1:k - j + 15])
    q = make_provider("route", c, 15, replan_tol_m_s=0.5)
    for k in (250, 17, 299, 0, 123):  # out of order: the same previews
        assert_array_equal(q.predict(k), first[k])


def test_speeds_on_the_lattice_but_the_present_demand_exact():
    c = load_cycle("nedc")
    p = make_provider("route", c, 15, lattice_m_s=0.5)
    for k in (5, 330, 800):
        out = p.predict(k)
        assert out[0] == c.speed_m_s[k + 1]
        assert_allclose(out[1:], np.round(out[1:] / 0.5) * 0.5, atol=1e-12)
    with pytest.raises(StrategyError, match="speed lattice must be in 0 .. 5 m/s, got -1"):
        make_provider("route", c, 15, lattice_m_s=-1)
    with pytest.raises(StrategyError, match="re-plan speed tolerance must be finite and >= 0"):
        make_provider("route", c, 15, replan_tol_m_s=float("nan"))
    with pytest.raises(StrategyError, match="re-plan acceleration tolerance must be finite and >= 0, got -0.1"):
        make_provider("route", c, 15, replan_tol_m_s2=-0.1)


# --- a stop's dwell as an expectation --------------------------------------------------------------
def _three_stops() -> Route:
    """Start, stops at 100, 200 and 300 m that the map has waits of 10, 20 and 30 s at, the
    destination at 400 m; 10 m/s everywhere, a = b = 1 m/s2 (100 m: up 50 m, down 50 m)."""
    return Route("w", np.array([0.0, 100.0, 200.0, 300.0, 400.0]), np.array([0.0, 10.0, 20.0, 30.0, 0.0]),
                 np.full(4, 10.0), 1.0, 1.0)


def test_expected_dwell_given_the_time_stood():
    c = _cycle(np.zeros(5))
    p = make_provider("route", c, 40, route=_three_stops(), blend_s=0.0, lattice_m_s=0.0, dwell="expected")
    out = np.zeros(40)
    # standing 15 s at the stop at 100 m: E[D - 15 | D > 15] = (20 + 30) / 2 - 15 = 10 s more
    p.profile(0.0, 100.0, 15.0, out)
    assert_array_equal(out[:10], 0.0)
    assert_allclose(out[10:20], np.arange(1.0, 11.0))  # then up at 1 m/s2 ... (peak 10 m/s at 50 m)
    # ... to stand at the next stop the map's mean wait, 20 s: down by t = 20 s, up again after 40
    assert_allclose(out[20:23], [9.0, 8.0, 7.0])
    assert out[29] == 0.0 and out[39] == 0.0
    # the map's own dwell (a timetable): the stop at 100 m is 10 s, stood 15: it leaves now
    q = make_provider("route", c, 40, route=_three_stops(), blend_s=0.0, lattice_m_s=0.0, dwell="stop")
    q.profile(0.0, 100.0, 15.0, out)
    assert_allclose(out[:10], np.arange(1.0, 11.0))
    # stood longer than every wait of the map: about to leave
    p.profile(0.0, 100.0, 31.0, out)
    assert out[0] == 1.0


def test_mixture_dwell_is_the_mean_of_the_profiles():
    c = _cycle(np.zeros(60))
    kw = dict(route=_three_stops(), blend_s=0.0, lattice_m_s=0.0, replan_tol_m_s=0.0)
    p = make_provider("route", c, 40, dwell="mixture", **kw)
    out = np.zeros(40)
    p._mixture(100.0, 15.0, out)
    e = make_provider("route", c, 40, dwell="expected", **kw)
    parts = []
    for wait in (5.0, 15.0):  # the waits of 20 and 30 s, less the 15 stood
        e._wait_override = wait
        parts.append(e.profile(0.0, 100.0, 15.0, np.zeros(40)))
    assert_allclose(out, 0.5 * (parts[0] + parts[1]), atol=1e-12)
    assert out[5] == pytest.approx(0.5)  # half the mass has left 1 s before
    assert make_provider("route", c, 40, route=_three_stops()).dwell == "mixture"  # the default: no timetable
    with pytest.raises(StrategyError, match="dwell must be one of stop, expected, mixture, got 'exact'"):
        make_provider("route", c, 40, dwell="exact", **kw)
