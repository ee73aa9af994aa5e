"""Chunk CRCs on every read path, damaged files as one-line errors, recover around bad
chunks, and outputs that survive a failed export/plot/recover (mhems.bag.verify,
mhems.bag.recover)."""
from __future__ import annotations

import struct
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

from mhems.bag import (
    BagError,
    BagWriter,
    CorruptChunkError,
    iter_messages,
    read_messages,
    read_summary,
    recover,
    verify_bag,
)
from mhems.bag import cli
from mhems.bag.export import export_csv
from mhems.bag.info import bag_info
from mhems.bag.plot import plot_run
from test_roundtrip import COMPRESSIONS, _write_bag

N = 40  # messages per topic written by _write_bag (122 in all)


def _chunks(path: Path) -> list:
    with path.open("rb") as f:
        return sorted(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)


def _bag(tmp_path: Path, compression: str = "none", name: str = "run.mcap") -> Path:
    path = tmp_path / name
    _write_bag(path, compression, n=N, chunk_size_bytes=1024)
    return path


def _flip(path: Path, offset: int, bit: int = 4, out: Path | None = None) -> Path:
    data = bytearray(path.read_bytes())
    data[offset] ^= 1 << bit
    out = out or path.with_name("flipped.mcap")
    out.write_bytes(bytes(data))
    return out


def _flip_chunk(path: Path, k: int) -> tuple[Path, int]:
    """Flip a bit near the end of chunk k's payload (its compressed records)."""
    c = _chunks(path)[k]
    return _flip(path, c.chunk_start_offset + c.chunk_length - 30), c.chunk_start_offset


def _one_line_error(capsys: pytest.CaptureFixture[str], *needles: str) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    for needle in needles:
        assert needle in err, (needle, err)
    return err


@pytest.mark.parametrize("compression", COMPRESSIONS)
def test_export_of_a_flipped_chunk_is_an_error_naming_chunk_and_offset(
        tmp_path: Path, compression: str, capsys: pytest.CaptureFixture[str]) -> None:
    """Regression: one flipped bit gave 80 rows like 4.5e155 with exit 0."""
    bad, offset = _flip_chunk(_bag(tmp_path, compression), 5)
    with pytest.raises(CorruptChunkError, match=rf"flipped\.mcap: corrupt chunk 5 at offset {offset}: ") as info:
        export_csv(bad, "/mhems/state", tmp_path / "x.csv")
    assert info.value.record.index == 5 and info.value.record.offset == offset
    assert not (tmp_path / "x.csv").exists()
    assert cli.main(["export", str(bad), "--topic", "/mhems/state", "--csv", str(tmp_path / "x.csv")]) == 2
    _one_line_error(capsys, f"chunk 5 at offset {offset}", "mhems bag recover")


def test_every_read_path_checks_chunk_crcs(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    good = _bag(tmp_path)
    assert verify_bag(good).ok and verify_bag(good).messages == 3 * N + 2
    bad, offset = _flip_chunk(good, 3)
    where = f"chunk 3 at offset {offset}"
    with pytest.raises(CorruptChunkError, match=where):
        bag_info(bad)
    with pytest.raises(CorruptChunkError, match=where):
        verify_bag(bad)
    with pytest.raises(CorruptChunkError, match=where):  # the launcher's replay reads this way
        list(read_messages(bad, "/mhems/reference"))
    with pytest.raises(CorruptChunkError, match=where):  # the bag player reads this way
        list(iter_messages(bad, decode=False))
    with pytest.raises(CorruptChunkError, match=where):
        plot_run(bad, tmp_path / "x.png")
    report = verify_bag(bad, raise_on_error=False)
    assert [(p.index, p.offset) for p in report.problems] == [(3, offset)]
    from mhems_app.bag_cli import main as app_bag_main

    for run, argv in ((cli.main, ["info", str(bad)]), (cli.main, ["plot", str(bad), "--out", str(tmp_path / "x.png")]),
                      (app_bag_main, ["play", str(bad)])):  # play: checked before the ROS node starts
        assert run(argv) == 2
        _one_line_error(capsys, where)


@pytest.mark.ros
def test_replay_series_from_bag_refuses_a_flipped_chunk(tmp_path: Path) -> None:
    from mhems_ros.core.references import series_from_bag

    bad, offset = _flip_chunk(_bag(tmp_path), 2)
    with pytest.raises(BagError, match=f"chunk 2 at offset {offset}"):
        series_from_bag(bad)


def test_export_keeps_existing_csv_on_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Regression: the CSV was opened (truncated) before the bad message was met."""
    bad, _ = _flip_chunk(_bag(tmp_path), 9)
    out = tmp_path / "existing.csv"
    out.write_text("precious,data\n1,2\n")
    assert cli.main(["export", str(bad), "--topic", "/mhems/state", "--csv", str(out)]) == 2
    assert out.read_text() == "precious,data\n1,2\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["existing.csv", "flipped.mcap", "run.mcap"]


def test_plot_keeps_existing_png_on_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad, _ = _flip_chunk(_bag(tmp_path), 9)
    out = tmp_path / "run.png"
    out.write_bytes(b"\x89PNG precious")
    assert cli.main(["plot", str(bad), "--out", str(out)]) == 2
    assert out.read_bytes() == b"\x89PNG precious"
    assert cli.main(["plot", str(tmp_path / "run.mcap"), "--out", str(out)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


@pytest.mark.parametrize("compression", COMPRESSIONS)
def test_recover_keeps_good_chunks_before_and_after_a_bad_one(tmp_path: Path, compression: str,
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    good = _bag(tmp_path, compression)
    chunks = _chunks(good)
    k = len(chunks) // 2
    bad, offset = _flip_chunk(good, k)
    fixed = tmp_path / "fixed.mcap"
    report = recover(bad, fixed)
    assert [(r.kind, r.index, r.offset) for r in report.dropped] == [("chunk", k, offset)]
    assert report.chunks == len(chunks) - 1 and report.complete
    # every message of the other chunks survives: those before and after the bad one
    ref = {(t, m.log_time_ns) for t in ("/mhems/state", "/mhems/reference", "/clock", "/mhems/policy_events")
           for m in iter_messages(good, [t], decode=False)}
    got = {(m.topic, m.log_time_ns) for m in iter_messages(fixed, decode=False)}
    missing = ref - got
    assert got <= ref and missing and report.messages == len(got)
    window = (chunks[k].message_start_time, chunks[k].message_end_time)
    assert all(window[0] <= t <= window[1] for _, t in missing)  # only the bad chunk's messages
    assert any(t > window[1] for _, t in got) and any(t < window[0] for _, t in got)
    assert verify_bag(fixed).ok and read_summary(fixed).message_count == report.messages
    # the CLI says what it dropped
    assert cli.main(["recover", str(bad), "--out", str(tmp_path / "cli.mcap")]) == 0
    out = capsys.readouterr().out
    assert f"dropped chunk {k} at offset {offset}" in out and f"recovered {report.messages} messages" in out


def test_recover_resyncs_after_a_corrupt_length_field(tmp_path: Path) -> None:
    good = _bag(tmp_path)
    chunks = _chunks(good)
    k = 4
    # the top byte of the chunk record's 8-byte length: the record now "runs past the end"
    bad = _flip(good, chunks[k].chunk_start_offset + 1 + 7, bit=6)
    report = recover(bad, tmp_path / "fixed.mcap")
    assert report.dropped[0].kind == "chunk" and report.dropped[0].offset == chunks[k].chunk_start_offset
    assert "runs past the end" in report.dropped[0].reason
    assert report.chunks == len(chunks) - 1
    # a smaller wrong length (inside the file): the chunk fails its checks, the scan goes on
    bad2 = _flip(good, chunks[k].chunk_start_offset + 1, bit=2, out=tmp_path / "f2.mcap")
    report2 = recover(bad2, tmp_path / "fixed2.mcap")
    assert report2.chunks == len(chunks) - 1 and report2.dropped[0].offset == chunks[k].chunk_start_offset


def test_recover_that_finds_nothing_exits_2_and_writes_nothing(tmp_path: Path,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    """Regression: 'recovered 0 messages ... to X' with exit 0, and nothing written."""
    good = _bag(tmp_path)
    first = _chunks(good)[0]
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(good.read_bytes()[: first.chunk_start_offset + first.chunk_length // 2])
    out = tmp_path / "cut.recovered.mcap"
    with pytest.raises(BagError, match=r"cut\.mcap: nothing to recover: no good chunk holds a message"):
        recover(cut, out)
    assert not out.exists()
    assert cli.main(["recover", str(cut)]) == 2
    _one_line_error(capsys, "nothing to recover", "cut.mcap")
    assert not out.exists()
    out.write_bytes(b"older output")  # an existing output is not touched either
    assert cli.main(["recover", str(cut), "--out", str(out)]) == 2
    assert out.read_bytes() == b"older output"
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


def test_recover_of_a_directory_is_an_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Regression: IsADirectoryError traceback."""
    assert cli.main(["recover", str(tmp_path)]) == 2
    _one_line_error(capsys, "is a directory")
    good = _bag(tmp_path)
    assert cli.main(["recover", str(good), "--out", str(tmp_path)]) == 2
    _one_line_error(capsys, "is a directory")


def _footer_at(data: bytes) -> int:
    return len(data) - 8 - 29


@pytest.mark.parametrize("case", ["16-bytes", "footer-past-end", "footer-far-past-end", "summary-bitflip"])
def test_damaged_ends_are_one_line_errors(tmp_path: Path, case: str, capsys: pytest.CaptureFixture[str]) -> None:
    """Regression: OSError tracebacks in info, export, plot and replay."""
    data = bytearray(_bag(tmp_path).read_bytes())
    if case == "16-bytes":
        data = bytearray(b"\x89MCAP0\r\n" * 2)
    elif case == "footer-past-end":
        struct.pack_into("<Q", data, _footer_at(data) + 9, len(data) + 10_000)
    elif case == "footer-far-past-end":
        struct.pack_into("<Q", data, _footer_at(data) + 9, 2**62)
    else:  # a flipped bit in the summary section (a schema text, an index): its CRC
        data[_footer_at(data) - 200] ^= 0x08
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    for argv in (["info", str(bad)], ["export", str(bad), "--topic", "/mhems/state", "--csv", str(tmp_path / "x.csv")],
                 ["plot", str(bad), "--out", str(tmp_path / "x.png")], ["play", str(bad)]):
        from mhems_app.bag_cli import main as app_bag_main  # play is the application's (it starts a node)

        assert app_bag_main(argv) == 2, argv
        _one_line_error(capsys, "bad.mcap")
    with pytest.raises(BagError, match="bad.mcap"):
        list(read_messages(bad, "/mhems/reference"))


@pytest.mark.skipif("zstd" not in COMPRESSIONS, reason="zstandard not installed")
def test_corrupt_zstd_chunk_is_an_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Regression: ZstdError traceback."""
    good = _bag(tmp_path, "zstd")
    c = _chunks(good)[2]
    # break the zstd frame itself: its magic number, right after the chunk's fixed fields
    data = bytearray(good.read_bytes())
    start = c.chunk_start_offset + 9 + 8 + 8 + 8 + 4 + 4 + len("zstd") + 8
    assert data[start:start + 4] == b"\x28\xb5\x2f\xfd"
    data[start + 1] ^= 0xFF
    bad = tmp_path / "z.mcap"
    bad.write_bytes(bytes(data))
    with pytest.raises(CorruptChunkError, match=rf"chunk 2 at offset {c.chunk_start_offset}: zstd data is corrupt"):
        list(read_messages(bad, "/mhems/state"))
    assert cli.main(["export", str(bad), "--topic", "/mhems/state", "--csv", str(tmp_path / "x.csv")]) == 2
    _one_line_error(capsys, "zstd data is corrupt")


def test_a_huge_size_field_is_refused_not_allocated(tmp_path: Path) -> None:
    good = _bag(tmp_path, COMPRESSIONS[-1])
    c = _chunks(good)[1]
    data = bytearray(good.read_bytes())
    struct.pack_into("<Q", data, c.chunk_start_offset + 9 + 16, 2**50)  # uncompressed_size
    bad = tmp_path / "big.mcap"
    bad.write_bytes(bytes(data))
    t0 = time.perf_counter()
    with pytest.raises(CorruptChunkError, match=r"chunk 1 .*declares 1125899906842624 bytes uncompressed"):
        verify_bag(bad)
    assert time.perf_counter() - t0 < 1.0


def _foreign(path: Path) -> Path:
    with BagWriter(path, compression="none") as bag:
        for topic in ("/mhems/state", "/mhems/reference"):
            ch = bag.add_topic(topic, "std_msgs/msg/String", schema="string data\n")
            for k in range(3):
                s = b"hello"
                bag.write(ch, b"\x00\x01\x00\x00" + struct.pack("<I", len(s) + 1) + s + b"\x00", 10**18 + k, 10**18 + k)
    return path


def test_foreign_schema_on_state_topic_is_an_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Regression: AttributeError tracebacks in plot and replay."""
    bad = _foreign(tmp_path / "foreign.mcap")
    assert cli.main(["plot", str(bad), "--out", str(tmp_path / "x.png")]) == 2
    _one_line_error(capsys, "topic /mhems/state has type std_msgs/msg/String, expected mhems_interfaces/msg/PlantState")
    with pytest.raises(BagError, match="/mhems/reference has type std_msgs/msg/String"):
        list(read_messages(bad, "/mhems/reference"))
    # export writes whatever type a topic has; raw reads (the player) do not decode
    assert len(list(iter_messages(bad, decode=False))) == 6


def test_our_type_name_with_other_fields_is_an_error(tmp_path: Path) -> None:
    bad = tmp_path / "renamed.mcap"
    with BagWriter(bad, compression="none") as bag:
        ch = bag.add_topic("/mhems/state", "mhems_interfaces/msg/PlantState", schema="string data\n")
        bag.write(ch, b"\x00\x01\x00\x00\x02\x00\x00\x00x\x00", 1, 1)
    with pytest.raises(BagError, match=r"recorded mhems_interfaces/msg/PlantState schema lacks field\(s\) header, step"):
        plot_run(bad, tmp_path / "x.png")


@pytest.mark.ros
def test_replay_of_a_foreign_schema_is_an_error(tmp_path: Path) -> None:
    from mhems_ros.core.references import series_from_bag

    with pytest.raises(BagError, match="/mhems/reference has type std_msgs/msg/String"):
        series_from_bag(_foreign(tmp_path / "foreign.mcap"))


def test_data_section_crc_covers_the_metadata(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    good = _bag(tmp_path)
    data = good.read_bytes()
    pos = data.index(b"policies/a.npz")  # the mhems_run metadata record, outside any chunk
    bad = _flip(good, pos + 3, bit=0)
    assert cli.main(["info", str(bad)]) == 2
    _one_line_error(capsys, "data section CRC mismatch", "metadata")


def test_info_reports_the_verification(tmp_path: Path) -> None:
    info = bag_info(_bag(tmp_path))
    assert info["verified"] == {"chunks": info["chunk_count"], "messages": 3 * N + 2, "crc_ok": True}


@pytest.mark.ros
def test_replay_refuses_a_flipped_byte_in_a_metadata_record_as_bag_info_does(tmp_path: Path) -> None:
    """Regression (issue 26, item 7): the replay read only the messages (chunk CRCs), so a
    flipped byte in the run's metadata record went through; `bag info` caught it."""
    from mhems_ros.core.references import series_from_bag

    good = _bag(tmp_path)
    with good.open("rb") as f:
        index = next(m for m in make_reader(f).get_summary().metadata_indexes if m.name == "mhems_run")
    bad = _flip(good, index.offset + index.length - 12)  # inside its key/value map
    series_from_bag(good)  # the good bag replays
    with pytest.raises(BagError):
        bag_info(bad)
    with pytest.raises(BagError, match=r"replay: cannot take the reference from .*flipped\.mcap: .*"):
        series_from_bag(bad)
