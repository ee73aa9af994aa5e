"""Route preview providers (``mhems.preview``): perfect, noisy, route, markov, and the RMSE.

Known answers: a trace of two identical trapezoid trips is its own route's profile; a
2-bin Markov chain gives hand-computed expected speeds; the RMSE of fixed errors.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal

from mhems.cycles import Cycle, load_cycle
from mhems.errors import FileFormatError, StrategyError, StrategyFileError
from mhems.preview import PROVIDERS, make_provider, trace_window
from mhems.preview.rmse import preview_rmse_kmh
from mhems.route import Route, extract_route, load_route, save_route


def _cycle(speed_m_s, name="synthetic") -> Cycle:
    v = np.asarray(speed_m_s, dtype=np.float64)
    return Cycle(name, f"<{name}>", np.arange(v.size, dtype=np.float64), v * 3.6)


def _trip(stand_s: int, accel_m_s2: float, top_m_s: float, cruise_s: int, brake_m_s2: float) -> list[float]:
    """Samples of: stand, accelerate to top, cruise, brake to rest (the rest sample included)."""
    up = [accel_m_s2 * i for i in range(1, int(round(top_m_s / accel_m_s2)))]
    down = [top_m_s - brake_m_s2 * i for i in range(1, int(round(top_m_s / brake_m_s2)))]
    return [0.0] * stand_s + up + [top_m_s] * (cruise_s + 1) + down


@pytest.fixture(scope="module")
def trapezoids() -> Cycle:
    """Stand 5 s, 0 -> 10 m/s at 1 m/s2, cruise 30 s, brake at 1 m/s2; stand 20 s, the same
    again; stand 10 s. Each trip is 50 + 300 + 50 = 400 m."""
    v = _trip(6, 1.0, 10.0, 30, 1.0) + _trip(21, 1.0, 10.0, 30, 1.0) + [0.0] * 11
    return _cycle(v, "trapezoids")


# --- registry and perfect ---------------------------------------------------------------
def test_registry_has_the_four_providers_and_refuses_unknown_options():
    c = _cycle([0.0, 1.0, 2.0, 1.0, 0.0])
    for name in ("perfect", "noisy", "route"):
        assert make_provider(name, c, 3).name == name
    assert set(PROVIDERS) == {"perfect", "noisy", "route", "markov"}
    for name in ("noisy", "route", "markov"):
        with pytest.raises(StrategyError, match="unknown option 'bogus'"):
            make_provider(name, c, 3, bogus=1)


def test_perfect_is_the_trace_window():
    c = load_cycle("nedc")
    p = make_provider("perfect", c, 20)
    for k in (0, 17, 500, c.n_steps - 5, c.n_steps):
        assert_array_equal(p.predict(k), trace_window(c, k, 20))
    assert_array_equal(p.predict(c.n_steps - 5)[5:], 0.0)


# --- noisy ------------------------------------------------------------------------------
def test_noisy_sigma_zero_is_perfect():
    c = load_cycle("nedc")
    p = make_provider("noisy", c, 15, sigma_kmh_at_15s=0.0, seed=3)
    for k in range(0, c.n_steps + 1, 7):
        assert_array_equal(p.predict(k), trace_window(c, k, 15))


def test_noisy_is_seeded_order_free_and_prefix_consistent():
    c = load_cycle("nedc")
    a = make_provider("noisy", c, 20, seed=1)
    b = make_provider("noisy", c, 20, seed=1)
    ks = list(range(0, 300, 13))
    fwd = [a.predict(k) for k in ks]
    rev = [b.predict(k) for k in reversed(ks)][::-1]
    for x, y in zip(fwd, rev):
        assert_array_equal(x, y)
    other = make_provider("noisy", c, 20, seed=2)
    assert not np.array_equal(other.predict(100), a.predict(100))
    # a shorter horizon is the first samples of the longer one; the cycle's length plays no part
    short = make_provider("noisy", c, 10, seed=1)
    cut = make_provider("noisy", c.window(0, 400), 20, seed=1)
    for k in (0, 100, 250, 379):
        assert_array_equal(short.predict(k), a.predict(k)[:10])
        assert_array_equal(cut.predict(k), a.predict(k))
    assert np.all(a.predict(60) >= 0.0)
    assert not np.array_equal(a.predict(60), trace_window(c, 60, 20))
    assert_array_equal(a.predict(c.n_steps - 3)[3:], 0.0)


def test_noisy_rmse_follows_sigma_sqrt_of_lookahead():
    # at a constant 50 km/h nothing is clipped: the RMSE is sigma * sqrt(t / 15 s)
    c = _cycle(np.full(6001, 50 / 3.6))
    r = preview_rmse_kmh(make_provider("noisy", c, 20, sigma_kmh_at_15s=4.0, seed=7), c)
    for key, t in (("1", 1), ("5", 5), ("10", 10), ("15", 15), ("20", 20)):
        assert r[key] == pytest.approx(4.0 * math.sqrt(t / 15.0), rel=0.05), key
    # on a real drive it still grows with the look-ahead and is near the set sigma at 15 s
    f = load_cycle("ftp75")
    r = preview_rmse_kmh(make_provider("noisy", f, 20, sigma_kmh_at_15s=4.0), f)
    vals = [r[k] for k in ("1", "5", "10", "15", "20")]
    assert vals == sorted(vals)
    assert 0.85 * 4.0 < r["15"] < 1.02 * 4.0  # the clip at 0 where the car stands shrinks it a little


@pytest.mark.parametrize("opts, match", [({"sigma_kmh_at_15s": -1.0}, "sigma_kmh_at_15s"),
                                         ({"sigma_kmh_at_15s": float("nan")}, "sigma_kmh_at_15s"),
                                         ({"rho": 1.0}, "rho"), ({"seed": -2}, "seed"), ({"seed": 1.5}, "seed")])
def test_noisy_refuses_bad_options(opts, match):
    with pytest.raises(StrategyError, match=match):
        make_provider("noisy", _cycle([0.0, 1.0, 0.0]), 2, **opts)


# --- route: extraction and JSON ---------------------------------------------------------
def test_route_of_trapezoids(trapezoids):
    r = extract_route(trapezoids)
    assert_allclose(r.stop_distance_m, [0.0, 400.0, 800.0], atol=1e-9)
    assert_allclose(r.dwell_s, [5.0, 20.0, 10.0])
    assert_allclose(r.cruise_speed_m_s, [10.0, 10.0], atol=1e-12)
    assert r.accel_m_s2 == pytest.approx(1.0) and r.decel_m_s2 == pytest.approx(1.0)


def test_route_of_a_drive_that_starts_and_ends_rolling():
    v = [5.0, 5.0, 5.0, 2.5, 0.0, 0.0, 0.0, 2.0, 4.0, 4.0]
    r = extract_route(_cycle(v))
    # start (no dwell), the standstill at 5+5+3.75+1.25 = 15 m for 2 s, the end at 15 + 1 + 3 + 4 = 23 m
    assert_allclose(r.stop_distance_m, [0.0, 15.0, 23.0])
    assert_allclose(r.dwell_s, [0.0, 2.0, 0.0])
    assert r.n_stops == 3 and r.cruise_speed_m_s.shape == (2,)


def test_route_json_round_trip(tmp_path):
    r = extract_route(load_cycle("nedc"))
    back = Route.from_dict(json.loads(json.dumps(r.to_dict())))
    for name in ("stop_distance_m", "dwell_s", "cruise_speed_m_s"):
        assert_array_equal(getattr(back, name), getattr(r, name))
    assert (back.accel_m_s2, back.decel_m_s2, back.name, back.source) == (r.accel_m_s2, r.decel_m_s2, r.name,
                                                                          r.source)
    path = save_route(r, tmp_path / "nedc_route.json")
    assert_array_equal(load_route(path).stop_distance_m, r.stop_distance_m)


def _good() -> dict:
    return Route("x", np.array([0.0, 100.0]), np.array([3.0, 0.0]), np.array([10.0]), 1.0, 1.0).to_dict()


@pytest.mark.parametrize("edit, match", [
    (lambda d: d.update(format="other"), "not an mhems route"),
    (lambda d: d.update(format_version=7), "version 7"),
    (lambda d: d.pop("decel_m_s2"), "key 'decel_m_s2' missing"),
    (lambda d: d.update(colour="red"), "unknown key 'colour'"),
    (lambda d: d.update(accel_m_s2=0.0), r"accel_m_s2: must be finite, > 0"),
    (lambda d: d.update(accel_m_s2="1"), "accel_m_s2: must be a number"),
    (lambda d: d["stops"][1].update(distance_m=-5.0), r"stops\[1\].distance_m"),
    (lambda d: d["stops"][0].update(distance_m=2.0), r"stops\[0\].distance_m: the first stop is the start"),
    (lambda d: d["stops"][1].pop("dwell_s"), r"stops\[1\]: key 'dwell_s' missing"),
    (lambda d: d["segments"][0].update(cruise_speed_m_s=-1.0), r"segments\[0\].cruise_speed_m_s"),
    (lambda d: d["segments"][0].update(to_m=90.0), r"segments\[0\].to_m: 90.0 m, but the stop it joins"),
    (lambda d: d.update(segments=[]), "segments must be a list of 1"),
])
def test_route_from_bad_dict(edit, match):
    d = _good()
    edit(d)
    with pytest.raises(FileFormatError, match=match):
        Route.from_dict(d, where="r.json")


def test_route_stops_must_increase():
    d = _good()
    d["stops"].append({"distance_m": 50.0, "dwell_s": 0.0})
    d["segments"].append({"from_m": 100.0, "to_m": 50.0, "cruise_speed_m_s": 5.0})
    with pytest.raises(FileFormatError, match=r"stops\[2\].distance_m: 50.0 m is not beyond the previous stop"):
        Route.from_dict(d)


def test_route_bad_json_file_names_file_line_and_column(tmp_path):
    p = tmp_path / "route.json"
    p.write_text('{\n  "format": "mhems-route",\n  "stops": [1, 2,,]\n}\n')
    with pytest.raises(FileFormatError, match=r"route.json:3:\d+: not JSON"):
        load_route(p)
    with pytest.raises(FileFormatError, match="cannot read route"):
        load_route(tmp_path / "missing.json")


# --- route: the provider ----------------------------------------------------------------
def test_route_preview_reproduces_trapezoid_trips(trapezoids):
    p = make_provider("route", trapezoids, 20, blend_s=0.0, dwell="stop")  # the map's kinematics alone, its dwells a timetable
    for k in range(trapezoids.n_steps + 1):
        assert_allclose(p.predict(k), trace_window(trapezoids, k, 20), atol=1e-9, err_msg=f"step {k}")
    r = preview_rmse_kmh(p, trapezoids)
    assert max(r.values()) < 1e-8


def test_route_preview_from_a_file_and_never_reads_ahead(tmp_path):
    c = load_cycle("nedc")
    path = save_route(extract_route(c), tmp_path / "r.json")
    p = make_provider("route", c, 20, route=str(path))
    k = 330  # accelerating: the speed at t_{k+1} is not the one at t_k
    assert c.speed_m_s[k + 1] > c.speed_m_s[k] > 0.0
    v = c.speed_m_s.copy()
    v[k + 2:] = 0.0  # another future beyond the present demand: the preview of step k must not change
    q = make_provider("route", _cycle(v), 20, route=path)
    assert_allclose(p.predict(k), q.predict(k), rtol=1e-14)  # km/h -> m/s of the other trace: round-off
    assert_allclose(p.predict(k), make_provider("route", c, 20).predict(k), rtol=1e-14)  # the JSON's round trip
    assert np.all(p.predict(k) >= 0.0) and p.predict(k).shape == (20,)
    with pytest.raises(StrategyError, match="route must be a Route"):
        make_provider("route", c, 20, route=42)
    with pytest.raises(FileFormatError, match="cannot read route"):
        make_provider("route", c, 20, route=tmp_path / "none.json")


def test_route_preview_physics_of_one_segment():
    # a map: stop at 0 (stand 2 s), 100 m to the destination at 10 m/s, a = 2, b = 1 m/s2
    route = Route("m", np.array([0.0, 100.0]), np.array([2.0, 0.0]), np.array([10.0]), 2.0, 1.0)
    p = make_provider("route", _cycle(np.zeros(40)), 30, route=route, blend_s=0.0, dwell="stop")
    out = np.zeros(30)
    p.profile(0.0, 0.0, 0.0, out)
    # stand 2 s, 5 s up to 10 m/s (25 m), brake 10 s (50 m), so cruise 25 m = 2.5 s in between
    t = np.arange(1, 31, dtype=float)
    want = np.clip(np.minimum.reduce([np.maximum(2.0 * (t - 2.0), 0.0), np.full(30, 10.0),
                                      10.0 - 1.0 * (t - 9.5)]), 0.0, None)
    assert_allclose(out, want, atol=1e-12)
    # already too fast to stop at b: brakes at v0^2 / (2 D), here 10^2 / (2 * 20) = 2.5 m/s2
    p.profile(10.0, 80.0, 0.0, out)
    assert_allclose(out[:4], [7.5, 5.0, 2.5, 0.0], atol=1e-12)
    assert_array_equal(out[4:], 0.0)


def _zoned_trip() -> tuple[Cycle, Route]:
    """Stand 3 s; 0 -> 10 m/s, cruise, at 150 m up to 20 m/s, cruise, brake to 10 m/s by
    650 m, cruise, brake to rest at 800 m (a = b = 1 m/s2); stand 5 s. And its map: zones
    10, 20, 10 m/s from 0, 150, 650 m."""
    knots = [(0, 0.0), (10, 10.0), (20, 10.0), (30, 20.0), (40, 20.0), (50, 10.0), (60, 10.0), (70, 0.0)]
    tk, vk = zip(*knots)
    v = [0.0] * 3 + np.interp(np.arange(71), tk, vk).tolist() + [0.0] * 5
    route = Route("zoned", np.array([0.0, 800.0]), np.array([3.0, 0.0]), np.array([15.0]), 1.0, 1.0, {},
                  np.array([0.0, 150.0, 650.0]), np.array([10.0, 20.0, 10.0]))
    return _cycle(v, "zoned"), route


def test_route_preview_follows_speed_zones():
    c, route = _zoned_trip()
    p = make_provider("route", c, 20, route=route, blend_s=0.0, dwell="stop")  # the map's kinematics alone
    for k in range(c.n_steps + 1):
        assert_allclose(p.predict(k), trace_window(c, k, 20), atol=1e-9, err_msg=f"step {k}")
    # without its zones the map is one segment at 15 m/s: the profile misses the trace
    flat = Route("flat", route.stop_distance_m, route.dwell_s, route.cruise_speed_m_s, 1.0, 1.0)
    assert preview_rmse_kmh(make_provider("route", c, 20, route=flat), c)["15"] > 5.0


def test_route_zones_json_round_trip_and_checks(tmp_path):
    _, route = _zoned_trip()
    d = route.to_dict()
    assert d["segments"][0]["zones"] == [{"from_m": 0.0, "speed_m_s": 10.0}, {"from_m": 150.0, "speed_m_s": 20.0},
                                         {"from_m": 650.0, "speed_m_s": 10.0}]
    back = load_route(save_route(route, tmp_path / "z.json"))
    assert_array_equal(back.zone_start_m, route.zone_start_m)
    assert_array_equal(back.zone_speed_m_s, route.zone_speed_m_s)
    d["segments"][0]["zones"][2]["from_m"] = 900.0
    with pytest.raises(FileFormatError, match=r"zones\[2\].from_m: 900.0 m must lie beyond the previous zone"):
        Route.from_dict(d)
    d["segments"][0]["zones"] = [{"from_m": 5.0, "speed_m_s": 10.0}]
    with pytest.raises(FileFormatError, match=r"zones\[0\].from_m: the first zone starts at the segment's start"):
        Route.from_dict(d)
    # drawn from a drive in fixed boxes: the NEDC's extra-urban segment gets its 70 .. 120 km/h
    n = extract_route(load_cycle("nedc"), zone_length_m=1000.0, zones="fixed")
    zs, zv = n.speed_zones()
    eudc = zv[zs >= n.stop_distance_m[-2]] * 3.6
    assert eudc[0] == pytest.approx(70.0) and eudc.max() == pytest.approx(120.0) and eudc.size >= 4
    assert_array_equal(extract_route(load_cycle("nedc"), zone_length_m=None).speed_zones()[1], extract_route(
        load_cycle("nedc"), zone_length_m=None).cruise_speed_m_s)
    with pytest.raises(StrategyError, match="zone_length_m is for a route drawn from the cycle"):
        make_provider("route", load_cycle("nedc"), 5, route=n, zone_length_m=500.0)


# --- markov -----------------------------------------------------------------------------
def _chain() -> dict:
    """Two bins by speed (below / above 5 m/s), abar = (+1, -1) m/s2."""
    return {"speed_edges_m_s": np.array([5.0]), "accel_edges_m_s2": np.array([0.0]),
            "cell_bin": np.array([[0, 0], [1, 1]]), "bin_speed_m_s": np.array([2.0, 8.0]),
            "bin_accel_m_s2": np.array([1.0, -1.0]), "transition": np.array([[0.5, 0.5], [0.25, 0.75]])}


def test_markov_two_bin_chain_known_values():
    # P abar = (0, -0.5), P^2 abar = (-0.25, -0.375), P^3 abar = (-0.3125, -0.34375)
    c = _cycle([2.0, 3.0, 6.0, 8.0, 8.0, 8.0, 0.0, 0.0])
    p = make_provider("markov", c, 4, strategy_file=_chain())
    # step 0: step-mean 2.5 -> bin 0; v(t1) = 2 + 1 = 3
    assert_allclose(p.predict(0), [3.0, 3.0, 2.75, 2.4375])
    # step 2: step-mean 7 -> bin 1; v(t3) = 6 + 2 = 8
    assert_allclose(p.predict(2), [8.0, 7.5, 7.125, 6.78125])
    # step 4: beyond the end (samples 5..7 exist, t8 does not) it is 0
    assert_allclose(p.predict(4), [8.0, 7.5, 7.125, 0.0])
    assert_array_equal(p.predict(7), 0.0)
    # step 5: v(t6) = 0, then clipped at 0
    assert_array_equal(p.predict(5), [0.0, 0.0, 0.0, 0.0][:4])


def test_markov_never_reads_beyond_the_present_demand():
    c = load_cycle("jc08")
    p = make_provider("markov", c, 20, strategy_file=_chain())
    v = c.speed_m_s.copy()
    k = 400
    v[k + 2:] = 3.0  # the present step k uses samples k and k+1 only
    q = make_provider("markov", _cycle(v), 20, strategy_file=_chain())
    assert_array_equal(p.predict(k), q.predict(k))


def test_markov_refuses_a_missing_or_bad_chain():
    c = _cycle([0.0, 1.0, 0.0])
    with pytest.raises(StrategyError, match="needs the sdp strategy file"):
        make_provider("markov", c, 2)
    bad = _chain()
    bad["transition"] = np.array([[0.5, 0.6], [0.25, 0.75]])
    with pytest.raises(StrategyError, match="rows of probabilities"):
        make_provider("markov", c, 2, strategy_file=bad)
    bad = _chain()
    del bad["cell_bin"]
    with pytest.raises(StrategyError, match="lacks 'cell_bin'"):
        make_provider("markov", c, 2, strategy_file=bad)
    with pytest.raises(StrategyFileError, match="sdp.npz: no such strategy file"):
        make_provider("markov", c, 2, strategy_file="/nonexistent/sdp.npz")


# --- rmse -------------------------------------------------------------------------------
class _Zero:
    name = "zero"

    def __init__(self, h):
        self.horizon_steps = h

    def predict(self, k):
        return np.zeros(self.horizon_steps)


def test_rmse_known_answers():
    c = _cycle([0.0, 1.0, 2.0, 3.0])
    with pytest.raises(StrategyError, match="horizon of 2 steps, the look-ahead needs 5"):
        preview_rmse_kmh(_Zero(2), c, lookaheads_s=(1, 2, 5))
    r = preview_rmse_kmh(_Zero(5), c, lookaheads_s=(1, 2, 5))
    # look-ahead 1: k = 0, 1, 2 against v = 1, 2, 3; look-ahead 2: k = 0, 1 against 2, 3
    assert r["1"] == pytest.approx(3.6 * math.sqrt(14 / 3))
    assert r["2"] == pytest.approx(3.6 * math.sqrt(13 / 2))
    assert r["5"] is None
    assert list(r) == ["1", "2", "5"]
    # a factory is called with the longest look-ahead; perfect is 0, an offset of 1 m/s is 3.6 km/h
    seen = []
    r = preview_rmse_kmh(lambda cyc, h: seen.append(h) or make_provider("perfect", cyc, h), load_cycle("nedc"))
    assert seen == [20] and all(x == 0.0 for x in r.values())

    class Offset(_Zero):
        def predict(self, k):
            return trace_window(c, k, self.horizon_steps) + 1.0

    assert preview_rmse_kmh(Offset(2), c, lookaheads_s=(1, 2)) == pytest.approx({"1": 3.6, "2": 3.6})
    with pytest.raises(StrategyError, match="look-ahead 1.5 s is not a whole number"):
        preview_rmse_kmh(_Zero(5), c, lookaheads_s=(1.5,))
