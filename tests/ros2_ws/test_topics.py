"""mhems_ros.core.node_config (params/nodes.yaml), .cdr (the fast CDR codec), .timing; launcher options."""
from __future__ import annotations

from pathlib import Path

import pytest

pytestmark = pytest.mark.ros

REPO = Path(__file__).resolve().parents[2]


def test_default_node_config_loads():
    from mhems_ros.core.node_config import DEFAULT_NODES_FILE, FallbackRule, load_node_config

    cfg = load_node_config()
    assert cfg.source == str(DEFAULT_NODES_FILE)
    assert cfg.lockstep.command_timeout_s > 0 and cfg.realtime.rtf > 0
    assert FallbackRule(cfg.fallback.rule) is FallbackRule.HOLD_LAST
    assert cfg.qos.reference_depth > cfg.player.lookahead_steps


@pytest.mark.parametrize("edit, message", [
    (("rule: hold-last", "rule: guess"), r"fallback\.rule: unknown value 'guess'"),
    (("command_timeout_s: 2.0", "command_timeout_s: -1.0"), r"lockstep\.command_timeout_s: must be > 0"),
    (("rtf: 1.0", "rtf: fast"), r"realtime\.rtf: expected a number"),
    (("reference_depth: 128", "reference_depth: 16"), r"qos\.reference_depth: must exceed player\.lookahead_steps"),
    (("lookahead_steps: 64", "lookahead_steps: 64\n  extra_key: 1"), r"player\.extra_key: unknown key"),
    (("period_s: 0.5", "period_s: .nan"), r"stats\.period_s: must be finite"),
    (("  reference_depth: 128       # must exceed player.lookahead_steps\n", ""),
     r"qos\.reference_depth: missing key"),
    (("lockstep_every_steps: 8", "lockstep_every_steps: 33"), r"clock\.lockstep_every_steps: must be <="),
])
def test_bad_node_config_names_file_and_key(tmp_path, edit, message):
    from mhems.errors import ParameterError
    from mhems_ros.core.node_config import load_node_config

    text = (REPO / "params" / "nodes.yaml").read_text()
    assert edit[0] in text
    bad = tmp_path / "nodes.yaml"
    bad.write_text(text.replace(edit[0], edit[1]))
    with pytest.raises(ParameterError, match=message) as err:
        load_node_config(bad)
    assert str(bad) in str(err.value)


def test_missing_node_config_file(tmp_path):
    from mhems.errors import ParameterError
    from mhems_ros.core.node_config import load_node_config

    with pytest.raises(ParameterError, match="cannot read"):
        load_node_config(tmp_path / "absent.yaml")


def test_percentile_and_stamp():
    from builtin_interfaces.msg import Time

    from mhems_ros.core.timing import percentile, stamp

    v = sorted(float(i) for i in range(1, 101))
    assert percentile(v, 50) == 50.0 and percentile(v, 99) == 99.0 and percentile(v, 100) == 100.0
    assert percentile([], 50) == 0.0
    t = Time()
    stamp(t, 12.25)
    assert (t.sec, t.nanosec) == (12, 250_000_000)
    stamp(t, 0.9999999999)
    assert (t.sec, t.nanosec) == (1, 0)


def test_emulate_option_errors_exit_2(tmp_path, capsys):
    from mhems_ros.cli import main

    assert main(["emulate", "--cycle", "nedc", "--setting", "hybrid-cold", "--policy", str(tmp_path / "none.npz"),
                 "--clock", "lockstep", "--no-record"]) == 2
    assert "no such policy file" in capsys.readouterr().err
    assert main(["emulate", "--cycle", "nedc", "--setting", "hybrid-cold", "--policy", "x.npz",
                 "--clock", "lockstep", "--rtf", "10"]) == 2
    assert "--rtf applies to --clock realtime only" in capsys.readouterr().err
    # a usage error: exit 2 and one line (mhems.limits.document), no SystemExit out of main
    assert main(["emulate", "--setting", "hybrid-cold", "--policy", "x.npz", "--clock", "lockstep",
                 "--set", "nowhere.x=1"]) == 2
    err = capsys.readouterr().err
    assert "argument --set: expected NODE.NAME=VALUE" in err and err.count("\n") == 1, err


def test_default_record_path(monkeypatch, tmp_path):
    from mhems_ros.launch.launcher import default_record_path

    monkeypatch.setenv("MHEMS_BAGS_DIR", str(tmp_path))
    p = default_record_path("nedc[0:200]", "hybrid-cold")
    assert p.parent == tmp_path and p.name.endswith("_nedc_0_200_hybrid-cold.mcap")


@pytest.mark.parametrize("type_name", ["PlantState", "EmulationStats"])
def test_flat_codec_matches_rclpy_serialization(type_name):
    import mhems_interfaces.msg as msgs
    from rclpy.serialization import deserialize_message, serialize_message

    from mhems_ros.transport.cdr import FlatCodec

    cls = getattr(msgs, type_name)
    codec = FlatCodec(cls)
    assert codec.verify() is None
    msg = cls()
    msg.header.stamp.sec, msg.header.stamp.nanosec = 7, 500
    data = serialize_message(msg)
    assert len(data) == codec.size
    t = codec.decode(data)
    assert t[codec.slot("header.sec")] == 7 and t[codec.slot("header.nanosec")] == 500
    values = list(codec.values)
    values[codec.slot("header.sec")] = 3
    assert deserialize_message(codec.encode(values), cls).header.stamp.sec == 3


def test_flat_codec_declines_what_it_does_not_cover():
    from rclpy.serialization import serialize_message

    from mhems_interfaces.msg import DriveReference, PlantState
    from mhems_ros.transport.cdr import FlatCodec

    with pytest.raises(TypeError, match="cycle_name: type string is not flat"):
        FlatCodec(DriveReference)
    msg = PlantState()
    msg.header.frame_id = "vehicle"  # not the layout the codec packs: the caller deserializes
    assert FlatCodec(PlantState).decode(serialize_message(msg)) is None
