"""Text inputs (cycle CSVs, the engine fuel map, parameter YAML): UTF-8 or a clear error
naming the file; a UTF-8 byte-order mark is accepted."""
from __future__ import annotations

from pathlib import Path

import pytest

from mhems_app.cli import main
from mhems.cycles import parse_cycle_csv
from mhems.errors import CycleError, ParameterError
from mhems.params import DEFAULT_PLANT_FILE, load_fuel_map, load_plant_params
from mhems.textfiles import read_text_file

BOM = b"\xef\xbb\xbf"
CSV = "time_s,speed_kmh\n0,0\n1,3.6\n2,7.2\n"
MAP = "speed_rpm,torque_nm,fuel_power_w\n1000,0,500\n1000,100,9000\n3000,0,1500\n3000,100,27000\n"


def test_read_text_file_strips_bom_and_keeps_line_ends(tmp_path: Path) -> None:
    p = tmp_path / "a.csv"
    p.write_bytes(BOM + b"a\r\nb\n")
    assert read_text_file(p, what="x", error=CycleError) == "a\r\nb\n"


def test_read_text_file_names_file_line_and_byte(tmp_path: Path) -> None:
    p = tmp_path / "a.csv"
    p.write_bytes(b"ok\nok\nbad \xe9 byte\n")
    with pytest.raises(CycleError, match=r"a\.csv:3: not UTF-8 text \(byte 0xe9 at offset 10\)"):
        read_text_file(p, what="cycle", error=CycleError)


def test_read_text_file_size_limit_and_directory(tmp_path: Path) -> None:
    p = tmp_path / "big.yaml"
    p.write_bytes(b"x" * 101)
    with pytest.raises(ParameterError, match=r"big\.yaml: parameter file is larger than 100 bytes"):
        read_text_file(p, what="parameter file", error=ParameterError, max_bytes=100)
    with pytest.raises(ParameterError, match="cannot read parameter file: Is a directory"):
        read_text_file(tmp_path, what="parameter file", error=ParameterError)


def test_cycle_csv_with_bom_is_accepted(tmp_path: Path) -> None:
    plain, bom = tmp_path / "plain.csv", tmp_path / "bom.csv"
    plain.write_text(CSV)
    bom.write_bytes(BOM + CSV.encode())
    assert parse_cycle_csv(bom).sha256 == parse_cycle_csv(plain).sha256


@pytest.mark.parametrize("data", [CSV.encode("latin-1").replace(b"3.6", b"3\xe96"), CSV.encode("utf-16")])
def test_cycle_csv_not_utf8_is_a_clear_error(tmp_path: Path, data: bytes) -> None:
    p = tmp_path / "c.csv"
    p.write_bytes(data)
    with pytest.raises(CycleError, match=r"c\.csv:\d+: not UTF-8 text"):
        parse_cycle_csv(p)


def test_cycle_csv_messages_are_capped(tmp_path: Path) -> None:
    p = tmp_path / "c.csv"
    p.write_text("time_s,speed_kmh\n0,0\n1," + "9" * 100_000 + "x\n")
    with pytest.raises(CycleError) as info:
        parse_cycle_csv(p)
    assert len(str(info.value)) < 200


def _map_params(tmp_path: Path, map_bytes: bytes) -> Path:
    (tmp_path / "map.csv").write_bytes(map_bytes)
    y = tmp_path / "plant.yaml"
    y.write_text(Path(DEFAULT_PLANT_FILE).read_text().replace("fuel_model: willans", "fuel_model: map")
                 .replace("fuel_map_csv: null", "fuel_map_csv: map.csv"))
    return y


def test_fuel_map_with_bom_is_accepted(tmp_path: Path) -> None:
    (tmp_path / "plain.csv").write_text(MAP)
    p = load_plant_params(_map_params(tmp_path, BOM + MAP.encode()))
    assert p.fuel_map == load_fuel_map(tmp_path / "plain.csv")


def test_fuel_map_not_utf8_and_duplicate_point(tmp_path: Path) -> None:
    with pytest.raises(ParameterError, match=r"map\.csv:\d+: not UTF-8 text"):
        load_plant_params(_map_params(tmp_path, MAP.encode() + b"3000,\xe9,1\n"))
    with pytest.raises(ParameterError, match=r"map\.csv:6: duplicate grid point speed_rpm=1000, torque_nm=0 "
                                             r"\(first on line 2\)"):
        load_plant_params(_map_params(tmp_path, (MAP + "1000,0,600\n").encode()))


@pytest.mark.parametrize("command", [["simulate", "--powertrain", "hybrid", "--start", "cold"],
                                     ["solve", "--setting", "hybrid-cold", "--grid", "50000,30,0.5"]])
def test_cli_non_utf8_cycle_and_params_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                              command: list[str]) -> None:
    """simulate and solve (emulate loads both through the same functions)."""
    bad_csv = tmp_path / "c.csv"
    bad_csv.write_bytes(CSV.encode() + b"3,\xff\n")
    good_csv = tmp_path / "good.csv"
    good_csv.write_text(CSV)
    bad_yaml = tmp_path / "p.yaml"
    bad_yaml.write_bytes(Path(DEFAULT_PLANT_FILE).read_bytes().replace(b"# mhems", b"# \xe9 mhems", 1))
    extra = ["--out", str(tmp_path / "p.npz")] if command[0] == "solve" else []
    for args, name in ((["--cycle", str(bad_csv)], "c.csv:5: not UTF-8"),
                       (["--cycle", str(good_csv), "--params", str(bad_yaml)], "p.yaml:1: not UTF-8")):
        assert main([*command, *args, *extra]) == 2
        err = capsys.readouterr().err
        assert name in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_open_input_refuses_a_fifo_without_blocking_and_names_a_directory(tmp_path: Path) -> None:
    import os

    from mhems.textfiles import NotRegularFileError, open_input

    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    with pytest.raises(NotRegularFileError, match="a FIFO, not a regular file; refused"):
        open_input(fifo)  # returns at once: opened without waiting for a writer
    with pytest.raises(CycleError, match="pipe: cannot read cycle: a FIFO, not a regular file"):
        read_text_file(fifo, what="cycle", error=CycleError)
    with pytest.raises(IsADirectoryError):
        open_input(tmp_path)
    with pytest.raises(NotRegularFileError, match="a device"):
        open_input("/dev/null")
    f = tmp_path / "ok.txt"
    f.write_bytes(b"abc")
    with open_input(f) as fh:
        assert fh.read() == b"abc"
