"""Regression tests of issue 26, items 3 and 4: physics that cannot be is refused at load
(by every command alike), JSON output is strict, and a run that cannot start says so at
once, before any node starts, with no traceback."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from mhems import strict_json
from mhems.cycles import MAX_ACCEL_M_S2, MAX_SPEED_KMH, available_cycles, load_cycle
from mhems.errors import ParameterError, PolicyError, StrategyError
from mhems.params import DEFAULT_PLANT_FILE, PLAUSIBLE, load_plant_params
from mhems_app.cli import main as mhems_main

SHORT = "time_s,speed_kmh\n0,0\n1,3.6\n2,7.2\n3,3.6\n4,0\n"


def _run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str, float]:
    t0 = time.monotonic()
    rc = mhems_main(argv)
    took = time.monotonic() - t0
    cap = capsys.readouterr()
    assert "Traceback" not in cap.err, cap.err
    return rc, cap.out, cap.err, took


def _overlay(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "overlay.yaml"
    p.write_text(text)
    return p


# --- cycles ------------------------------------------------------------------------------
def test_every_shipped_cycle_is_within_the_bounds() -> None:
    for name in available_cycles():
        c = load_cycle(name)
        assert c.speed_kmh.max() <= MAX_SPEED_KMH
        assert np.abs(np.diff(c.speed_kmh)).max() / 3.6 <= MAX_ACCEL_M_S2
    us06 = load_cycle("us06")  # the hardest accelerations of the shipped cycles: 3.8 m/s2
    assert 3.5 < np.abs(np.diff(us06.speed_kmh)).max() / 3.6 < MAX_ACCEL_M_S2


@pytest.mark.parametrize("rows,match", [
    ("0,0\n1,1000000\n", r"bad\.csv:3: speed_kmh 1e\+06 is above the 250 km/h"),
    ("0,0\n1,200\n2,200\n", r"bad\.csv:3: speed_kmh 0 -> 200 in 1 s is an acceleration of \+55\.6 m/s2"),
    ("0,300\n1,300\n", r"bad\.csv:2: speed_kmh 300 is above the 250 km/h"),
    ("0,100\n1,50\n", r"bad\.csv:3: .*-13\.9 m/s2"),
])
@pytest.mark.parametrize("command", ["simulate", "emulate"])
def test_impossible_cycle_is_exit_2_in_simulate_and_emulate(tmp_path, capsys, rows, match, command) -> None:
    p = tmp_path / "bad.csv"
    p.write_text("time_s,speed_kmh\n" + rows)
    argv = (["simulate", "--cycle", str(p), "--powertrain", "hybrid", "--start", "cold", "--json"]
            if command == "simulate" else
            ["emulate", "--cycle", str(p), "--setting", "hybrid-cold", "--strategy", "rule-based", "--clock",
             "lockstep", "--no-record"])
    rc, out, err, took = _run(argv, capsys)
    assert rc == 2 and out == "", err
    import re

    assert re.search(match, err), err
    assert took < 5.0  # emulate: refused before any node starts


# --- parameters --------------------------------------------------------------------------
@pytest.mark.parametrize("key,value,match", [
    ("thermal.temp_ambient_c", -300.0, r"thermal\.temp_ambient_c: -300\.0 degC is at or below absolute zero"),
    ("thermal.temp_ambient_c", -100.0, r"thermal\.temp_ambient_c: -100\.0 is outside the plausible range -60 \.\. 150"),
    ("vehicle.mass_hybrid_kg", 1e308, r"vehicle\.mass_hybrid_kg: 1e\+308 is outside the plausible range 100 \.\. 10000"),
    ("flywheel.energy_max_j", 1e308, r"flywheel\.energy_max_j: 1e\+308 is outside the plausible range 1000 \.\. 1e\+07"),
    ("thermal.temp_ambient_c", math.nan, r"thermal\.temp_ambient_c: must be finite, got nan"),
    ("vehicle.drag_area_m2", math.inf, r"vehicle\.drag_area_m2: must be finite, got inf"),
])
def test_implausible_parameters_name_file_key_and_value(key, value, match) -> None:
    with pytest.raises(ParameterError, match=match) as info:
        load_plant_params(overrides={key: value})
    assert str(DEFAULT_PLANT_FILE) in str(info.value)


def test_the_plausible_table_holds_the_shipped_parameters() -> None:
    p = load_plant_params()
    for dotted in PLAUSIBLE:
        section, _, key = dotted.partition(".")
        assert hasattr(getattr(p, section), key), dotted


@pytest.mark.parametrize("line,match", [
    ("thermal: {temp_ambient_c: -300.0}\n", "absolute zero"),
    ("vehicle: {mass_hybrid_kg: 1.0e308}\n", "plausible range"),
    ("flywheel: {energy_max_j: 1.0e308}\n", "plausible range"),
])
@pytest.mark.parametrize("command", ["simulate", "emulate"])
def test_implausible_parameter_file_is_exit_2_in_simulate_and_emulate(tmp_path, capsys, line, match,
                                                                      command) -> None:
    import yaml

    full = yaml.safe_load(DEFAULT_PLANT_FILE.read_text())
    section, body = line.split(":", 1)
    full[section].update(yaml.safe_load(body))
    p = tmp_path / "plant.yaml"
    p.write_text(yaml.safe_dump(full))
    c = tmp_path / "c.csv"
    c.write_text(SHORT)
    argv = (["simulate", "--cycle", str(c), "--powertrain", "hybrid", "--start", "cold", "--params", str(p)]
            if command == "simulate" else
            ["emulate", "--cycle", str(c), "--setting", "hybrid-cold", "--strategy", "rule-based", "--clock",
             "lockstep", "--no-record", "--params", str(p)])
    rc, _out, err, _took = _run(argv, capsys)
    assert rc == 2 and match in err and str(p) in err, err


def test_setting_temperature_must_be_plausible(tmp_path) -> None:
    from mhems.settings import load_settings

    p = tmp_path / "s.yaml"
    p.write_text("x: {powertrain: hybrid, mode_initial: 3, rotor_energy_fraction_initial: 0.0, temp_initial: -274}\n")
    with pytest.raises(ParameterError, match=r"x\.temp_initial: .*-60 \.\. 150"):
        load_settings(p)


# --- with_theta NaN, ECMS lambda ---------------------------------------------------------
def test_policy_metadata_with_theta_nan_is_refused() -> None:
    from mhems.policy.format import parse_metadata

    with pytest.raises(PolicyError, match="not valid JSON"):
        parse_metadata(np.array('{"with_theta": NaN}'), "p.npz")


def test_strategy_file_with_theta_must_be_a_bool() -> None:
    from mhems.errors import StrategyFileError
    from mhems.strategy_file import StrategyFile, make_metadata

    md = make_metadata("ecms", powertrain="hybrid", params_sha256="0" * 64, with_theta=True,
                       training_cycles=["nedc"], setting="hybrid-cold", options={})
    md["with_theta"] = 1.5
    with pytest.raises(StrategyFileError, match="with_theta must be true or false"):
        StrategyFile(md, {}, where="s.npz")


@pytest.mark.parametrize("options,match", [
    ({"lambda_g_per_j": -1e300}, r"lambda_g_per_j is -1e\+300"),
    ({"lambda_g_per_j": math.nan}, r"lambda_g_per_j is nan"),
    ({"lambda_scale": math.inf}, r"lambda_scale is inf"),
    ({"kp": -1.0}, r"kp is -1\.0"),
])
def test_ecms_options_out_of_range_are_refused(options, match) -> None:
    from mhems.strategies.ecms import EcmsStrategy

    class _Stub(EcmsStrategy):  # the file's arrays without training one
        def _bind(self, *args, **kwargs) -> None:
            pass

    class _File:
        metadata = {"lambda": {"kp": 0.0, "e_target_j": 0.0}}
        arrays = {"band_edges_c": np.array([50.0]), "band_lambda_g_per_j": np.array([1e-4, 8e-5]),
                  "control_mode": np.array([1, 2, 3]), "control_sigma": np.array([0.0, 0.5, 0.0]),
                  "reserve_speed_edges_m_s": np.array([5.0]), "reserve_accel_edges_m_s2": np.array([0.0]),
                  "reserve_table_j": np.zeros((2, 2))}
        with_theta = True

    with pytest.raises(StrategyError, match=match):
        _Stub(_File(), load_plant_params(), **options)


# --- strict JSON -------------------------------------------------------------------------
def test_strict_json_turns_non_finite_into_null() -> None:
    text = strict_json.dumps({"a": math.nan, "b": [1.0, -math.inf], "c": np.float64("inf"), "d": np.arange(2)})
    assert json.loads(text) == {"a": None, "b": [1.0, None], "c": None, "d": [0, 1]}
    with pytest.raises(ValueError):
        strict_json.loads('{"a": NaN}')


def test_simulate_json_is_strict_for_a_still_cycle(tmp_path, capsys) -> None:
    p = tmp_path / "still.csv"
    p.write_text("time_s,speed_kmh\n0,0\n1,0\n2,0\n")
    rc, out, err, _took = _run(["simulate", "--cycle", str(p), "--powertrain", "hybrid", "--start", "cold",
                                "--json"], capsys)
    assert rc == 0, err
    d = strict_json.loads(out)  # no NaN / Infinity anywhere
    assert d["fuel_l_per_100km"] is None


# --- start-up failures of emulate --------------------------------------------------------
@pytest.fixture
def cycle(tmp_path) -> Path:
    p = tmp_path / "c.csv"
    p.write_text(SHORT)
    return p


def _emulate(cycle: Path, *extra: str) -> list[str]:
    return ["emulate", "--cycle", str(cycle), "--setting", "hybrid-cold", "--strategy", "rule-based",
            "--clock", "lockstep", *extra]


@pytest.mark.parametrize("extra,match", [
    (["--no-record", "--set", "ems.nope=1"], r"--set ems\.nope: the ems node has no parameter 'nope' \(known: .*delay_ms"),
    (["--no-record", "--set", "ems.delay_ms=[1, {a: b}]"], r"--set ems\.delay_ms: .* is not a ROS parameter value"),
    (["--no-record", "--timeout", "nan"], r"argument --timeout: 'nan' is not a finite number"),
    (["--no-record", "--timeout", "-1"], r"argument --timeout: -1 is not above the lower limit 0 \(allowed > 0 \.\. 3600\)"),
    (["--no-record", "--timeout", "0"], r"argument --timeout: 0 is not above the lower limit 0"),
])
def test_emulate_refuses_before_any_node_starts(cycle, capsys, extra, match) -> None:
    import re

    rc, out, err, took = _run(_emulate(cycle, *extra), capsys)
    assert rc == 2 and re.search(match, err), err
    assert took < 5.0


def test_emulate_record_into_an_existing_folder_is_refused(cycle, tmp_path, capsys) -> None:
    d = tmp_path / "bags"
    d.mkdir()
    rc, _out, err, took = _run(_emulate(cycle, "--record", str(d)), capsys)
    assert rc == 2 and "is a directory, expected a file name" in err and took < 5.0, err
    assert not any(d.iterdir())


def test_emulate_log_dir_that_is_a_file_is_refused(cycle, tmp_path, capsys) -> None:
    f = tmp_path / "notes.txt"
    f.write_text("mine\n")
    rc, _out, err, took = _run(_emulate(cycle, "--no-record", "--log-dir", str(f)), capsys)
    assert rc == 2 and "is an existing file, not a folder" in err and took < 5.0, err
    assert f.read_text() == "mine\n"


def test_known_node_parameters_are_what_the_nodes_declare() -> None:
    """--set may name what a node declares (read from its source), and nothing else."""
    from mhems_ros.launch.run_config import ROLES, node_parameters

    for role in ROLES:
        assert "use_sim_time" in node_parameters(role) and len(node_parameters(role)) > 3, role
    assert {"delay_ms", "policy_path", "start_timeout_s"} <= node_parameters("ems")
    assert {"rtf", "command_timeout_s", "fallback"} <= node_parameters("plant")
    assert {"output", "topics", "flush_period_s"} <= node_parameters("recorder")
    assert "nope" not in node_parameters("ems")


def test_a_node_that_dies_at_start_ends_the_run_at_once(tmp_path) -> None:
    """Before the plant's first step, a node's exit (here: a parameter it cannot parse) ends
    the watch within a second, naming the node and its last message; the launcher does not
    wait for the 60 s start timeout."""
    from mhems_ros.launch.supervisor import Child, Supervisor

    log = tmp_path / "ems.log"
    with open(log, "wb") as f:
        proc = subprocess.Popen([sys.executable, "-c", "import sys; print('starting'); "
                                 "print('ValueError: delay_ms: expected a double, got [1, {a: b}]'); sys.exit(1)"],
                                stdout=f, stderr=subprocess.STDOUT)

    class _Config:
        def timeout_s(self) -> float:
            return 60.0

    class _Executor:
        def spin_once(self, timeout_sec: float) -> None:
            time.sleep(timeout_sec)

    sup = Supervisor.__new__(Supervisor)
    sup.config, sup.children, sup.stats, sup.events, sup._stop_signal = _Config(), {}, None, [], 0
    sup.children["ems"] = Child("ems", "mhems_ems", proc, log)
    t0 = time.monotonic()
    outcome = sup._watch(_Executor(), t0)
    assert time.monotonic() - t0 < 1.0 + 0.5  # the child's own start-up (a Python interpreter) included
    assert outcome == "ems node exited (exit code 1) at start: ValueError: delay_ms: expected a double, got [1, {a: b}]"


# --- outputs named in the issue ----------------------------------------------------------
def test_solve_out_in_an_unmakeable_folder_is_a_clear_error(cycle, capsys) -> None:
    rc, _out, err, took = _run(["solve", "--cycle", str(cycle), "--setting", "hybrid-cold",
                                "--out", "/proc/nope/p.npz"], capsys)
    assert rc == 2 and "cannot create the folder /proc/nope" in err and took < 5.0, err


def test_identify_synth_out_an_existing_file_is_a_clear_error(tmp_path, capsys) -> None:
    f = tmp_path / "existing.txt"
    f.write_text("mine\n")
    rc, _out, err, _took = _run(["identify", "synth", "--out", str(f)], capsys)
    assert rc == 2 and "is an existing file, not a folder" in err, err
    assert f.read_text() == "mine\n"


# --- inputs that are not regular files (item 2) -------------------------------------------
@pytest.fixture
def fifo(tmp_path) -> Path:
    import os

    p = tmp_path / "pipe"
    os.mkfifo(p)
    return p


@pytest.mark.parametrize("argv, what", [
    (["simulate", "--cycle", "{in}", "--powertrain", "hybrid", "--start", "cold"], "cycle"),
    (["solve", "--cycle", "nedc", "--setting", "hybrid-cold", "--params", "{in}", "--out", "{tmp}/p.npz"],
     "parameter file"),
    (["evaluate", "--strategy-file", "{in}", "--cycle", "nedc", "--setting", "hybrid-cold"], "strategy file"),
    (["emulate", "--cycle", "nedc", "--setting", "hybrid-cold", "--policy", "{in}", "--clock", "lockstep",
      "--no-record"], "policy file"),
    (["emulate", "--setting", "hybrid-cold", "--replay", "{in}", "--strategy", "rule-based", "--clock", "lockstep",
      "--no-record"], "not a regular file"),
    (["cycles", "import", "{in}", "--out", "{tmp}/c.csv"], "GPS log"),
    (["bag", "info", "{in}"], "not a regular file"),
    (["bag", "recover", "{in}", "--out", "{tmp}/r.mcap"], "not a regular file"),
])
@pytest.mark.slow  # a fresh process each (a regression would hang the test's own process)
def test_a_fifo_given_as_an_input_is_refused_at_once(fifo, tmp_path, argv, what) -> None:
    """A FIFO given as an input used to block the command forever (opening it waits for a
    writer). Exit 2 naming the file."""
    _refused_not_regular(str(fifo), tmp_path, argv, what)


@pytest.mark.parametrize("argv, what", [
    (["simulate", "--cycle", "{in}", "--powertrain", "hybrid", "--start", "cold"], "cycle"),
    (["bag", "info", "{in}"], "not a regular file"),
])
def test_a_device_given_as_an_input_is_refused(tmp_path, argv, what) -> None:
    """/dev/zero would feed a reader without end."""
    _refused_not_regular("/dev/zero", tmp_path, argv, what)


def _refused_not_regular(src: str, tmp_path: Path, argv: list[str], what: str) -> None:
    cmd = [a.replace("{in}", src).replace("{tmp}", str(tmp_path)) for a in argv]
    t0 = time.monotonic()
    p = subprocess.run([sys.executable, "-m", "mhems_app.cli", *cmd], capture_output=True, text=True, timeout=60)
    assert p.returncode == 2, (cmd, p.stdout, p.stderr)
    assert src in p.stderr and "not a regular file" in p.stderr and what in p.stderr, p.stderr
    assert "Traceback" not in p.stderr
    assert time.monotonic() - t0 < 30
