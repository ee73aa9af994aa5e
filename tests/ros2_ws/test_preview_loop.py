"""The route preview in the loop (``mhems emulate --strategy mpc --preview NAME --horizon S``):
the player publishes one RoutePreview per step, the recording holds every one, the lockstep
fuel equals the offline simulation with the same previews, a replay feeds the recorded
previews and gives the same fuel, and a missing or malformed preview is counted."""
from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from emulation_helpers import read_topic, run_emulate, write_cycle_window

pytestmark = pytest.mark.ros

REL_TOL = 1e-9
H = 15


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> dict:
    """A 200 s NEDC window and a very coarse sdp file trained on it (the loop is checked,
    not the figures: docs/CAUSAL.md has those)."""
    from mhems_offline.causal.train import train_sdp

    d = tmp_path_factory.mktemp("preview")
    cyc = write_cycle_window(d, "nedc", 200)
    sdp, _ = train_sdp([str(cyc)], "hybrid-cold", options={"energy_step_j": 15_000.0, "temp_step_k": 20.0,
                                                           "sigma_step": 0.5})
    return {"dir": d, "cycle": cyc, "sdp": sdp.save(d / "sdp.npz")}


def _plant():
    from mhems.params import load_plant_params
    from mhems.settings import get_setting

    return get_setting("hybrid-cold").plant(load_plant_params())


def offline_mpc(cycle, sdp_path, previews) -> tuple[float, int]:
    """(fuel [g], preview fallbacks) of the offline simulation of mpc, handed the preview of
    each step before it decides (``previews(k)``: speeds or None), as the EMS does."""
    from mhems.settings import get_setting
    from mhems.simulate import simulate
    from mhems.strategies import make_strategy

    p = _plant()
    s = make_strategy("mpc", p, policy=sdp_path, horizon_steps=H)

    def controller(k, x, v, a):
        speeds = previews(k)
        if speeds is not None:
            s.set_preview(k, speeds)
        c = s.command(k, x, v, a)
        return c[0], c[1]

    tr = simulate(cycle, p, get_setting("hybrid-cold").initial_state(p), controller)
    return tr.fuel_g, s.preview_fallbacks


def _args(work, *extra: str) -> list[str]:
    return ["--cycle", str(work["cycle"]), "--setting", "hybrid-cold", "--strategy", "mpc", "--policy",
            str(work["sdp"]), "--clock", "lockstep", *extra]


@pytest.fixture(scope="module")
def recorded(work, tmp_path_factory) -> dict:
    """One lockstep run, mpc with a perfect 15 s preview, recorded."""
    import os

    bag = work["dir"] / "mpc_perfect.mcap"
    # module scope (the ros_domain_id fixture is per test): runs are isolated by their run id
    # anyway, the domain only keeps this session's traffic apart from other sessions'
    domain = 80 + os.getpid() % 20
    code, s, log = run_emulate(_args(work, "--preview", "perfect", "--horizon", str(H), "--record", str(bag)),
                               domain, timeout_s=120)
    assert code == 0 and s is not None, log[-3000:]
    return {"bag": bag, "summary": s}


def test_every_preview_is_recorded_and_the_loop_equals_offline(work, recorded):
    from mhems.bag import read_metadata
    from mhems.cycles import load_cycle
    from mhems.preview import make_provider

    s, bag = recorded["summary"], recorded["bag"]
    cycle = load_cycle(work["cycle"])
    provider = make_provider("perfect", cycle, H)
    msgs = read_topic(bag, "/mhems/preview")
    assert len(msgs) == s["steps"] == cycle.n_steps == 200
    assert [m.step for m in msgs] == list(range(200))
    for m in msgs:
        assert m.provider == "perfect" and m.step_s == 1.0
        assert m.header.stamp.sec == m.step and m.header.stamp.nanosec == 0
        np.testing.assert_array_equal(np.asarray(m.speed_m_s), provider.predict(m.step))
    fuel, fallbacks = offline_mpc(cycle, work["sdp"], provider.predict)
    assert fallbacks == 0
    assert abs(s["fuel_g"] - fuel) / fuel < REL_TOL
    assert abs(s["offline_fuel_g"] - fuel) / fuel < REL_TOL
    assert s["preview"] == "perfect" and s["preview_horizon_s"] == H and s["preview_source"] == "provider"
    assert s["preview_fallbacks"] == 0
    assert s["record_complete"] and s["record_received"]["/mhems/preview"] == 200
    assert s["ems_decision_ms_p50"] is not None and s["ems_decision_ms_p99"] >= s["ems_decision_ms_p50"]
    meta = read_metadata(bag)
    assert meta["mhems_ems"]["preview_fallbacks"] == "0" and meta["mhems_ems"]["commands"] == "200"
    run = meta["mhems_run"]
    assert run["preview"] == "perfect" and json.loads(run["preview_horizon_s"]) == H


def test_bag_tools_know_the_preview(recorded, tmp_path):
    from mhems.bag.export import export_csv
    from mhems.bag.info import bag_info
    from mhems.bag.plot import plot_run

    bag = recorded["bag"]
    topics = {t["topic"]: t for t in bag_info(bag)["topics"]}
    assert topics["/mhems/preview"]["count"] == 200
    assert topics["/mhems/preview"]["type"] == "mhems_interfaces/msg/RoutePreview"
    out = tmp_path / "preview.csv"
    assert export_csv(bag, "/mhems/preview", out) == 200
    rows = list(csv.DictReader(out.open()))
    assert [f"speed_m_s_{i}" for i in range(1, H + 1)] == [c for c in rows[0] if c.startswith("speed_m_s_")]
    msgs = read_topic(bag, "/mhems/preview")
    assert [float(rows[7][f"speed_m_s_{i + 1}"]) for i in range(H)] == list(msgs[7].speed_m_s)
    png = tmp_path / "preview.png"
    assert plot_run(bag, png, topic="/mhems/preview") == 200
    assert png.read_bytes()[:4] == b"\x89PNG"


def test_a_replay_feeds_the_recorded_previews(work, recorded, tmp_path, ros_domain_id):
    s0 = recorded["summary"]
    bag2 = tmp_path / "replay.mcap"
    code, s, log = run_emulate(["--replay", str(recorded["bag"]), "--setting", "hybrid-cold", "--strategy", "mpc",
                                "--policy", str(work["sdp"]), "--clock", "lockstep", "--record", str(bag2)],
                               ros_domain_id, timeout_s=120)
    assert code == 0 and s is not None, log[-3000:]
    assert s["fuel_g"] == s0["fuel_g"]
    assert s["preview_source"] == "recorded" and s["preview_fallbacks"] == 0
    assert len(read_topic(bag2, "/mhems/preview")) == 200


def test_missing_and_malformed_previews_are_counted(work, recorded, tmp_path, ros_domain_id):
    from mhems.cycles import load_cycle
    from mhems.preview import make_provider

    # the player leaves out the preview of every 10th step (k = 9, 19, ..., 199)
    code, s, log = run_emulate(_args(work, "--preview", "perfect", "--horizon", str(H), "--record",
                                     str(tmp_path / "drop.mcap"), "--set", "player.preview_drop_every=10"),
                               ros_domain_id, timeout_s=120)
    assert code == 0 and s is not None, log[-3000:]
    assert s["preview_fallbacks"] == 20
    assert len(read_topic(tmp_path / "drop.mcap", "/mhems/preview")) == 180
    provider = make_provider("perfect", load_cycle(work["cycle"]), H)
    fuel, fallbacks = offline_mpc(load_cycle(work["cycle"]), work["sdp"],
                                  lambda k: None if (k + 1) % 10 == 0 else provider.predict(k))
    assert fallbacks == 20 and abs(s["fuel_g"] - fuel) / fuel < REL_TOL
    # previews of 15 steps for an EMS of a 10 s horizon: every step malformed
    code, s, log = run_emulate(_args(work, "--preview", "perfect", "--horizon", str(H), "--record",
                                     str(tmp_path / "short.mcap"), "--set", "ems.horizon_s=10"),
                               ros_domain_id, timeout_s=120)
    assert code == 0 and s is not None, log[-3000:]
    assert s["preview_fallbacks"] == 200


def test_without_a_recording_the_ems_figures_come_from_its_statistics(work, ros_domain_id):
    """--no-record: the preview fallbacks and the decision times are the EMS's final
    statistics (/mhems/ems_stats) as the launcher received them (no max there)."""
    code, s, log = run_emulate(_args(work, "--preview", "perfect", "--horizon", str(H), "--no-record",
                                     "--set", "player.preview_drop_every=10"), ros_domain_id, timeout_s=120)
    assert code == 0 and s is not None, log[-3000:]
    assert s["record"] is None and s["preview_fallbacks"] == 20
    assert 0 < s["ems_decision_ms_p50"] <= s["ems_decision_ms_p99"] and s["ems_decision_ms_max"] is None


@pytest.mark.parametrize("extra, message", [
    ((), "needs a route preview: give --preview NAME"),
    (("--preview", "psychic"), "unknown preview 'psychic'"),
    (("--preview", "perfect", "--horizon", "2.5"), "must be a whole number of 1 s steps"),
    (("--preview", "perfect", "--horizon", "121"), "must be a whole number of 1 s steps in 1 .. 120"),
    (("--preview", "perfect", "--preview-seed", "3"), "unknown option 'seed'"),
])
def test_a_bad_preview_request_is_refused_before_any_node_starts(work, extra, message):
    from mhems.errors import MhemsError
    from mhems_ros.launch.run_config import EmulationRequest, RunConfig

    o = {"--preview": "preview", "--horizon": "horizon_s", "--preview-seed": "preview_seed"}
    kw = {o[extra[i]]: (float(extra[i + 1]) if extra[i] == "--horizon" else int(extra[i + 1])
                        if extra[i] == "--preview-seed" else extra[i + 1]) for i in range(0, len(extra), 2)}
    with pytest.raises(MhemsError, match=message.replace("(", r"\(").replace(".", r"\.")):
        RunConfig(EmulationRequest(setting="hybrid-cold", cycle=str(work["cycle"]), strategy="mpc",
                                   policy=str(work["sdp"]), no_record=True, **kw))


def test_a_replay_takes_no_provider_and_mpc_needs_recorded_previews(work, recorded, tmp_path, ros_domain_id):
    from mhems.errors import MhemsError
    from mhems_ros.launch.run_config import EmulationRequest, RunConfig

    base = dict(setting="hybrid-cold", strategy="mpc", policy=str(work["sdp"]), no_record=True)
    with pytest.raises(MhemsError, match="a replay plays the previews recorded"):
        RunConfig(EmulationRequest(replay=str(recorded["bag"]), preview="perfect", **base))
    with pytest.raises(MhemsError, match="have 15 steps"):
        RunConfig(EmulationRequest(replay=str(recorded["bag"]), horizon_s=10.0, **base))
    # a bag of a run without a preview: its preview channel is empty
    code, s, log = run_emulate(["--cycle", str(work["cycle"]), "--setting", "hybrid-cold", "--strategy", "sdp",
                                "--policy", str(work["sdp"]), "--clock", "lockstep", "--record",
                                str(tmp_path / "sdp.mcap")], ros_domain_id, timeout_s=120)
    assert code == 0, log[-3000:]
    assert s["preview"] is None and s["preview_fallbacks"] == 0
    with pytest.raises(MhemsError, match="has no /mhems/preview"):
        RunConfig(EmulationRequest(replay=str(tmp_path / "sdp.mcap"), **base))


def test_preview_codec_matches_rclpy():
    from rclpy.serialization import deserialize_message, serialize_message

    from mhems_interfaces.msg import RoutePreview
    from mhems_ros.transport.cdr import PreviewCodec

    c = PreviewCodec()
    assert c.verify() is None
    speeds = np.linspace(0.0, 13.9, 20)
    data = c.encode(12, 500_000_000, 12, 1.0, speeds, "route")
    m = deserialize_message(data, RoutePreview)
    assert (m.step, m.step_s, m.provider, m.header.stamp.nanosec) == (12, 1.0, "route", 500_000_000)
    np.testing.assert_array_equal(np.asarray(m.speed_m_s), speeds)
    # (not byte for byte: Fast CDR leaves its padding bytes as they were in its buffer)
    assert c.decode(serialize_message(m))[5] == "route"
    t = c.decode(data)
    assert t[:4] == (12, 500_000_000, 12, 1.0) and t[5] == "route"
    np.testing.assert_array_equal(t[4], speeds)
    assert c.decode(data[:30]) is None
