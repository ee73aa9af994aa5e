"""RoutePreview through the ROS-free bag library: CDR from the independent rosbags serializer
with our schema text, written with BagWriter, read back field by field; the schema check,
the CSV export (one column per look-ahead step) and the preview plot."""
from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from mhems.bag import BagError, BagWriter, qos_profile_dict, read_messages, schema_text
from mhems.bag.export import export_csv
from mhems.bag.plot import plot_run
from mhems.bag.schema import KNOWN_TOPIC_TYPES, expected_fields
from mhems.names import RUN_TOPICS, TOPIC_PREVIEW, TOPIC_REFERENCE

PREVIEW = "mhems_interfaces/msg/RoutePreview"
REF = "mhems_interfaces/msg/DriveReference"
T0_NS = 1_700_000_000_000_000_000
N, H = 12, 5


def _store():
    store = get_typestore(Stores.EMPTY)
    for name in (PREVIEW, REF):
        store.register(get_types_from_msg(schema_text(name), name))
    return store


STORE = _store()


def _speeds(k: int) -> np.ndarray:
    return np.array([0.5 * k + 0.25 * i for i in range(1, H + 1)])  # exactly representable


def _header(k: int):
    t = STORE.types
    return t["std_msgs/msg/Header"](stamp=t["builtin_interfaces/msg/Time"](sec=k, nanosec=0), frame_id="")


def _write(path: Path) -> None:
    t = STORE.types
    with BagWriter(path, compression="none") as bag:
        ch_p = bag.add_topic(TOPIC_PREVIEW, PREVIEW, qos_profiles=[qos_profile_dict(depth=10)])
        ch_r = bag.add_topic(TOPIC_REFERENCE, REF, qos_profiles=[qos_profile_dict(depth=10)])
        for k in range(N):
            v = 0.5 * k + 0.25  # the step-mean speed; a = 0.5 m/s^2 (dt 1 s): v(k+1) = 0.5 k + 0.5
            ref = t[REF](header=_header(k), cycle_name="toy", cycle_sha256="ab" * 32, step=k, n_steps=N,
                         time_s=float(k), speed_m_s=v, accel_m_s2=0.5, last=k == N - 1)
            pv = t[PREVIEW](header=_header(k), step=k, step_s=1.0, speed_m_s=_speeds(k), provider="perfect")
            ns = T0_NS + k * 10**9
            bag.write(ch_p, STORE.serialize_cdr(pv, PREVIEW), log_time_ns=ns, publish_time_ns=ns)
            bag.write(ch_r, STORE.serialize_cdr(ref, REF), log_time_ns=ns + 1, publish_time_ns=ns + 1)


def test_the_preview_is_a_run_topic_with_our_fields():
    assert RUN_TOPICS[TOPIC_PREVIEW] == KNOWN_TOPIC_TYPES[TOPIC_PREVIEW] == PREVIEW
    assert expected_fields(PREVIEW) == ("header", "step", "step_s", "speed_m_s", "provider")


def test_route_preview_round_trip(tmp_path: Path):
    bag = tmp_path / "p.mcap"
    _write(bag)
    msgs = [m for _l, _p, m in read_messages(bag, TOPIC_PREVIEW)]
    assert [m.step for m in msgs] == list(range(N))
    for m in msgs:
        assert m.step_s == 1.0 and m.provider == "perfect" and m.header.stamp.sec == m.step
        np.testing.assert_array_equal(np.asarray(m.speed_m_s), _speeds(m.step))


def test_export_writes_one_column_per_lookahead_step(tmp_path: Path):
    bag, out = tmp_path / "p.mcap", tmp_path / "p.csv"
    _write(bag)
    assert export_csv(bag, TOPIC_PREVIEW, out) == N
    rows = list(csv.DictReader(out.open()))
    assert [c for c in rows[0] if c.startswith("speed_m_s")] == [f"speed_m_s_{i}" for i in range(1, H + 1)]
    assert rows[3]["step"] == "3" and rows[3]["provider"] == "perfect"
    assert [float(rows[3][f"speed_m_s_{i}"]) for i in range(1, H + 1)] == list(_speeds(3))


def test_plot_of_the_preview_against_the_reference(tmp_path: Path):
    bag, png = tmp_path / "p.mcap", tmp_path / "p.png"
    _write(bag)
    assert plot_run(bag, png, topic=TOPIC_PREVIEW) == N
    assert png.read_bytes()[:4] == b"\x89PNG"


def test_plot_without_previews_is_a_clear_error(tmp_path: Path):
    bag = tmp_path / "r.mcap"
    with BagWriter(bag, compression="none") as b:
        b.add_topic(TOPIC_PREVIEW, PREVIEW)
        ch = b.add_topic(TOPIC_REFERENCE, REF)
        t = STORE.types
        ref = t[REF](header=_header(0), cycle_name="toy", cycle_sha256="ab" * 32, step=0, n_steps=1, time_s=0.0,
                     speed_m_s=0.0, accel_m_s2=0.0, last=True)
        b.write(ch, STORE.serialize_cdr(ref, REF), log_time_ns=T0_NS, publish_time_ns=T0_NS)
    with pytest.raises(BagError, match="has no messages to plot"):
        plot_run(bag, tmp_path / "x.png", topic=TOPIC_PREVIEW)
