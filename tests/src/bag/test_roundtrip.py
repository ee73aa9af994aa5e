"""mhems.bag without ROS: write known messages (CDR from the independent rosbags
serializer, using our schema text), read them back with mcap_ros2 and with rosbags,
compare every field; recovery of a truncated file; CLI."""
from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from mhems.bag import (
    BagError,
    BagWriteError,
    BagWriter,
    available_compressions,
    qos_profile_dict,
    read_messages,
    read_metadata,
    read_summary,
    recover,
    schema_text,
)
from mhems.bag import cli
from mhems.bag.export import export_csv
from mhems.bag.info import bag_info

STATE = "mhems_interfaces/msg/PlantState"
REF = "mhems_interfaces/msg/DriveReference"
EVENT = "mhems_interfaces/msg/PolicyEvent"
CLOCK = "rosgraph_msgs/msg/Clock"
T0_NS = 1_700_000_000_000_000_000
COMPRESSIONS = available_compressions()


def _typestore():
    store = get_typestore(Stores.EMPTY)
    for name in (STATE, REF, EVENT, CLOCK):
        store.register(get_types_from_msg(schema_text(name), name))
    return store


STORE = _typestore()


def _state(k: int) -> dict:
    """Field values of a PlantState, all distinct and exactly representable."""
    floats = [f for f, t in _field_types(STATE).items() if t == "float64"]
    values = {f: k * 1.25 + i * 0.5 - 7.0 for i, f in enumerate(floats)}
    values.update(step=k, n_steps=1180, mode_prev=1 + k % 3, mode_applied=1 + (k + 1) % 3,
                  done=k == 9, fallback=k % 2 == 0, infeasible=k % 3 == 0, override=k % 5)
    return values


def _field_types(type_name: str) -> dict[str, str]:
    fields = STORE.fielddefs[type_name][1]
    out = {}
    for name, (kind, spec) in fields:
        out[name] = spec[0] if isinstance(spec, tuple) and isinstance(spec[0], str) else str(spec)
    return out


def _make(type_name: str, stamp_ns: int, **values):
    types = STORE.types
    time_cls = types["builtin_interfaces/msg/Time"]
    header = types["std_msgs/msg/Header"](
        stamp=time_cls(sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9), frame_id="vehicle"
    )
    cls = types[type_name]
    if type_name == CLOCK:
        return cls(clock=time_cls(sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9))
    return cls(header=header, **values)


def _write_bag(path: Path, compression: str, n: int = 10, chunk_size_bytes: int = 1024):
    expected: dict[str, list] = {"/mhems/state": [], "/mhems/reference": [], "/mhems/policy_events": [], "/clock": []}
    qos = [qos_profile_dict(depth=10)]
    with BagWriter(path, compression=compression, chunk_size_bytes=chunk_size_bytes,
                   run_config={"cycle": "nedc", "policy": "policies/a.npz"}) as bag:
        ch = {
            "/mhems/state": bag.add_topic("/mhems/state", STATE, qos_profiles=qos, type_hash="RIHS01_" + "0" * 64),
            "/mhems/reference": bag.add_topic("/mhems/reference", REF, qos_profiles=qos),
            "/mhems/policy_events": bag.add_topic("/mhems/policy_events", EVENT),
            "/clock": bag.add_topic("/clock", CLOCK),
        }
        for k in range(n):
            t = T0_NS + k * 100_000_000
            msgs = {
                "/clock": _make(CLOCK, k * 10**9),
                "/mhems/reference": _make(REF, k * 10**9, cycle_name="nedc", cycle_sha256="ab" * 32, step=k,
                                          n_steps=n, time_s=float(k), speed_m_s=k / 3, accel_m_s2=-k / 7,
                                          last=k == n - 1),
                "/mhems/state": _make(STATE, k * 10**9, **_state(k)),
            }
            if k in (3, 6):
                msgs["/mhems/policy_events"] = _make(EVENT, k * 10**9, step=k, path=f"p{k}.npz",
                                                     policy_sha256="cd" * 32, accepted=k == 3,
                                                     reason="ok" if k == 3 else "grid mismatch", strategy="dp-policy")
            for i, (topic, msg) in enumerate(msgs.items()):
                data = bytes(STORE.serialize_cdr(msg, msg.__msgtype__))
                bag.write(ch[topic], data, log_time_ns=t + i * 1000, publish_time_ns=t + i * 1000 - 500)
                expected[topic].append((t + i * 1000, t + i * 1000 - 500, msg))
    return expected


def _assert_same(decoded, reference, where: str) -> None:
    """Every field of an mcap_ros2 / rosbags message equals the rosbags reference."""
    for name in reference.__dataclass_fields__:
        if name == "__msgtype__":
            continue
        want = getattr(reference, name)
        got = getattr(decoded, name)
        if hasattr(want, "__dataclass_fields__"):
            _assert_same(got, want, f"{where}.{name}")
        elif isinstance(want, float):
            assert got == want or (math.isnan(got) and math.isnan(want)), f"{where}.{name}: {got} != {want}"
        else:
            assert got == want, f"{where}.{name}: {got!r} != {want!r}"


@pytest.mark.parametrize("compression", COMPRESSIONS)
def test_roundtrip_every_field(tmp_path: Path, compression: str) -> None:
    path = tmp_path / "run.mcap"
    expected = _write_bag(path, compression)
    for topic, items in expected.items():
        got = list(read_messages(path, topic))
        assert len(got) == len(items)
        for (log_ns, pub_ns, msg), (want_log, want_pub, want) in zip(got, items, strict=True):
            assert (log_ns, pub_ns) == (want_log, want_pub)
            _assert_same(msg, want, topic)
    summary = read_summary(path)
    assert summary.profile == "ros2"
    assert summary.message_count == sum(len(v) for v in expected.values())
    assert summary.chunk_count > 1  # chunk_size_bytes=1024 splits it
    assert summary.compression == [compression]
    assert summary.topics["/mhems/state"]["type"] == STATE
    assert summary.topics["/mhems/state"]["message_encoding"] == "cdr"
    assert summary.topics["/mhems/state"]["topic_type_hash"] == "RIHS01_" + "0" * 64
    assert "reliability: reliable" in summary.topics["/mhems/state"]["offered_qos_profiles"]
    assert summary.schemas[STATE]["encoding"] == "ros2msg"
    assert summary.schemas[STATE]["text"] == schema_text(STATE)


@pytest.mark.parametrize("compression", COMPRESSIONS)
def test_rosbags_reads_our_file(tmp_path: Path, compression: str) -> None:
    """The independent reader (rosbags AnyReader) opens the single .mcap file."""
    path = tmp_path / "run.mcap"
    expected = _write_bag(path, compression)
    with AnyReader([path]) as reader:
        seen: dict[str, list] = {}
        for conn, log_ns, raw in reader.messages():
            seen.setdefault(conn.topic, []).append((log_ns, reader.deserialize(raw, conn.msgtype)))
        qos = {c.topic: c.ext.offered_qos_profiles for c in reader.connections}
    assert qos["/mhems/state"][0].depth == 10
    for topic, items in expected.items():
        assert len(seen[topic]) == len(items)
        for (log_ns, msg), (want_log, _pub, want) in zip(seen[topic], items, strict=True):
            assert log_ns == want_log
            _assert_same(msg, want, topic)


def test_metadata_records(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    _write_bag(path, COMPRESSIONS[-1])
    meta = read_metadata(path)
    assert meta["mhems_run"] == {"cycle": "nedc", "policy": "policies/a.npz"}
    import yaml

    info = yaml.safe_load(meta["rosbag2"]["serialized_metadata"])
    assert info["version"] == 9
    assert info["message_count"] == 32
    topics = {t["topic_metadata"]["name"]: t for t in info["topics_with_message_count"]}
    assert topics["/mhems/policy_events"]["message_count"] == 2
    assert topics["/mhems/state"]["topic_metadata"]["offered_qos_profiles"][0]["durability"] == "volatile"


def test_info_and_policy_swaps(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    _write_bag(path, "none")
    info = bag_info(path)
    assert info["message_count"] == 32
    assert {t["topic"]: t["count"] for t in info["topics"]}["/mhems/state"] == 10
    assert [(s["step"], s["accepted"], s["reason"]) for s in info["policy_swaps"]] == [
        (3, True, "ok"), (6, False, "grid mismatch")
    ]
    assert info["duration_s"] == pytest.approx(0.9 + 2e-6)
    json.dumps(info)


def test_export_csv(tmp_path: Path) -> None:
    import csv

    path = tmp_path / "run.mcap"
    expected = _write_bag(path, "none")
    out = tmp_path / "state.csv"
    assert export_csv(path, "/mhems/state", out) == 10
    rows = list(csv.DictReader(out.open()))
    assert list(rows[0])[:5] == ["log_time_s", "publish_time_s", "header.stamp.sec", "header.stamp.nanosec",
                                 "header.frame_id"]
    for row, (log_ns, _pub, want) in zip(rows, expected["/mhems/state"], strict=True):
        assert float(row["log_time_s"]) == pytest.approx(log_ns / 1e9, abs=1e-6)
        assert float(row["rotor_energy_j"]) == want.rotor_energy_j
        assert int(row["fallback"]) == int(want.fallback)
        assert int(row["step"]) == want.step


def test_recover_truncated(tmp_path: Path) -> None:
    """Cut a file in the middle of a chunk: recover keeps every complete chunk."""
    path = tmp_path / "run.mcap"
    _write_bag(path, COMPRESSIONS[-1], n=40, chunk_size_bytes=2048)
    full = read_summary(path)
    report = recover(path)
    assert report.complete and report.messages == full.message_count
    # cut the file in the middle of a chunk, as a SIGKILL during its write would
    from mcap.reader import make_reader

    with path.open("rb") as f:
        chunks = sorted(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    victim = chunks[len(chunks) // 2]
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: victim.chunk_start_offset + victim.chunk_length // 2])
    with pytest.raises(BagError, match="truncated"):
        read_summary(cut)
    fixed = tmp_path / "fixed.mcap"
    report = recover(cut, fixed)
    assert not report.complete
    assert 0 < report.messages < full.message_count
    assert report.dropped_bytes > 0 and "incomplete record" in report.reason
    summary = read_summary(fixed)
    assert summary.message_count == report.messages
    assert read_metadata(fixed)["mhems_run"]["cycle"] == "nedc"
    # the salvaged messages are the first ones, intact
    states = list(read_messages(fixed, "/mhems/state"))
    assert [m.step for _, _, m in states] == list(range(len(states)))
    # exactly the chunks before the cut survive
    assert report.chunks == len(chunks) // 2
    assert report.end_ns < victim.message_start_time


def test_errors(tmp_path: Path) -> None:
    with pytest.raises(BagError, match="no such file"):
        read_summary(tmp_path / "missing.mcap")
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"this is not an mcap file at all")
    with pytest.raises(BagError, match="not an MCAP file"):
        read_summary(junk)
    path = tmp_path / "run.mcap"
    _write_bag(path, "none", n=2)
    with pytest.raises(BagError, match="/nope not in the bag"):
        read_messages(path, "/nope")
    with pytest.raises(BagWriteError, match="cannot create"):
        BagWriter(tmp_path / "no_dir" / "x.mcap")
    with pytest.raises(BagError, match="unknown compression"):
        BagWriter(tmp_path / "x.mcap", compression="gzip")


def test_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "run.mcap"
    _write_bag(path, "none")
    assert cli.main(["info", str(path)]) == 0
    assert "/mhems/state" in capsys.readouterr().out
    assert cli.main(["info", str(path), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["message_count"] == 32
    out = tmp_path / "ref.csv"
    assert cli.main(["export", str(path), "--topic", "/mhems/reference", "--csv", str(out)]) == 0
    assert len(out.read_text().splitlines()) == 11
    png = tmp_path / "run.png"
    assert cli.main(["plot", str(path), "--out", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    capsys.readouterr()
    # errors: exit 2, one message naming the culprit, no traceback
    assert cli.main(["info", str(tmp_path / "missing.mcap")]) == 2
    err = capsys.readouterr().err
    assert "missing.mcap" in err and "Traceback" not in err
    assert cli.main(["export", str(path), "--topic", "/nope", "--csv", str(out)]) == 2
    assert "/nope" in capsys.readouterr().err
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[:-100])
    assert cli.main(["info", str(cut)]) == 2
    assert "recover" in capsys.readouterr().err
    assert cli.main(["recover", str(cut)]) == 0
    assert (tmp_path / "cut.recovered.mcap").exists()
    assert cli.main(["bogus"]) == 2


def test_foxglove_layout_paths_exist() -> None:
    """Every plotted path of config/foxglove_layout.json is a field of our messages."""
    layout_file = Path(__file__).resolve().parents[3] / "config" / "foxglove_layout.json"
    layout = json.loads(layout_file.read_text())
    types = {"/mhems/state": STATE, "/mhems/reference": REF, "/mhems/policy_events": EVENT,
             "/mhems/command": "mhems_interfaces/msg/EmsCommand", "/mhems/stats": "mhems_interfaces/msg/EmulationStats"}
    store = get_typestore(Stores.EMPTY)
    for name in types.values():
        store.register(get_types_from_msg(schema_text(name), name))
    paths = [p["value"] for k, c in layout["configById"].items() if k.startswith("Plot!") for p in c["paths"]]
    assert len(paths) >= 6
    for path in paths:
        topic, field = path.split(".", 1)
        assert field in [f for f, _ in store.fielddefs[types[topic]][1]], path
    raw = [c["topicPath"] for k, c in layout["configById"].items() if k.startswith("RawMessages!")]
    assert raw and all(t in types for t in raw)
