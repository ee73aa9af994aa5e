"""``mhems bag`` of the application layer: the ROS-free commands pass through, ``play``
checks the bag before it starts a node (no ROS needed for these refusals)."""

from __future__ import annotations

from pathlib import Path

from mhems.bag.writer import BagWriter
from mhems_app.bag_cli import main


def test_play_refuses_a_missing_bag_and_an_unknown_topic(tmp_path: Path, capsys) -> None:
    assert main(["play", str(tmp_path / "missing.mcap")]) == 2
    assert "missing.mcap" in capsys.readouterr().err
    bag = tmp_path / "run.mcap"
    with BagWriter(bag, run_config={"cycle": "nedc"}) as w:
        w.add_topic("/clock", "rosgraph_msgs/msg/Clock")
    assert main(["play", str(bag), "--topics", "/nope"]) == 2
    assert "/nope" in capsys.readouterr().err


def test_pure_commands_pass_through(tmp_path: Path, capsys) -> None:
    assert main(["info", str(tmp_path / "missing.mcap")]) == 2
    assert "missing.mcap" in capsys.readouterr().err
    assert main(["bogus"]) == 2
