"""Every YAML file mhems reads follows mhems.config.strict_yaml: no anchors/aliases, no duplicate
keys, string keys, bounded nesting; errors name the file and the line, on one line, and
never print an unbounded value."""
from __future__ import annotations

import re
import time
from pathlib import Path

import pytest

from mhems_app.cli import main
from mhems.errors import ParameterError
from mhems.config import read_yaml
from mhems.params import DEFAULT_PLANT_FILE, load_plant_params
from mhems.paths import PARAMS_DIR
from mhems.settings import load_settings
from mhems.config.strict_yaml import YamlRuleError, load_strict

REPO = Path(__file__).resolve().parents[2]
PLANT = Path(DEFAULT_PLANT_FILE).read_text()


def _bomb() -> str:
    """Nine nested aliases in one value: 9**9 = 387 million leaves once expanded."""
    parts = ["&a [x, x, x, x, x, x, x, x, x]"]
    for i in range(8):
        parts.append(f"&{chr(98 + i)} [" + ", ".join([f"*{chr(97 + i)}"] * 9) + "]")
    return "[" + ", ".join(parts) + "]"


def _load_dp(path: Path):
    from mhems_offline.dp.problem import load_dp_grids

    return load_dp_grids(path)


def _load_nodes(path: Path):
    from mhems_ros.core.node_config import load_node_config

    return load_node_config(path)


# (file, loader, a line to edit, its key): every YAML the project reads
LOADERS = [
    ("plant.yaml", load_plant_params, "  mass_hybrid_kg: 1120.0", "mass_hybrid_kg"),
    ("settings.yaml", load_settings,
     "hybrid-cold: {powertrain: hybrid, mode_initial: 3, rotor_energy_fraction_initial: 0.0, temp_initial: ambient}",
     "hybrid-cold"),
    ("dp.yaml", _load_dp, "  sigma_step: 0.05", "sigma_step"),
    ("nodes.yaml", _load_nodes, "  state_depth: 8", "state_depth"),
]


def _line(text: str, start: str) -> tuple[int, str]:
    """(1-based number, full text) of the line that starts with ``start``."""
    for i, line in enumerate(text.splitlines(), start=1):
        if line.startswith(start):
            return i, line
    raise AssertionError(f"no line starts with {start!r}")


def _write(tmp_path: Path, name: str, text: str) -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def test_yaml_alias_bomb_is_refused_quickly(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Regression: this took 6 GB and never returned (the message repr'ed the expansion)."""
    bad = _write(tmp_path, "bomb.yaml", PLANT.replace("  mass_hybrid_kg: 1120.0", "  mass_hybrid_kg: " + _bomb()))
    t0 = time.perf_counter()
    rc = main(["simulate", "--cycle", "nedc", "--powertrain", "hybrid", "--start", "cold", "--params", str(bad)])
    assert time.perf_counter() - t0 < 1.0
    err = capsys.readouterr().err
    assert rc == 2 and len(err.strip().splitlines()) == 1 and len(err) < 300
    assert re.search(r"bomb\.yaml:5:\d+: anchor &a: anchors and aliases are not allowed", err)


@pytest.mark.parametrize("name, loader, line, key", LOADERS, ids=[x[0] for x in LOADERS])
def test_aliases_and_anchors_refused_in_every_yaml(tmp_path: Path, name, loader, line, key) -> None:
    text = (PARAMS_DIR / name).read_text()
    indent = line[: len(line) - len(line.lstrip())]
    lineno, _full = _line(text, line)
    bad = _write(tmp_path, name, text.replace(line, f"{indent}{key}: &x {line.split(':', 1)[1].strip()}"))
    with pytest.raises(ParameterError, match=rf"{re.escape(name)}:{lineno}:\d+: anchor &x: anchors and aliases"):
        loader(bad)
    bomb = _write(tmp_path, "b-" + name, text.replace(line, f"{indent}{key}: {_bomb()}"))
    t0 = time.perf_counter()
    with pytest.raises(ParameterError, match="anchors and aliases are not allowed"):
        loader(bomb)
    assert time.perf_counter() - t0 < 1.0


@pytest.mark.parametrize("name, loader, line, key", LOADERS, ids=[x[0] for x in LOADERS])
def test_duplicate_keys_refused_naming_file_line_and_key(tmp_path: Path, name, loader, line, key) -> None:
    text = (PARAMS_DIR / name).read_text()
    lineno, full = _line(text, line)
    bad = _write(tmp_path, name, text.replace(full, f"{full}\n{full}"))
    with pytest.raises(ParameterError, match=rf"{re.escape(name)}:{lineno + 1}:\d+: duplicate key '{key}' "
                                             rf"\(first on line {lineno}\)"):
        loader(bad)


def test_duplicate_key_inside_a_flow_mapping_and_in_an_overlay(tmp_path: Path) -> None:
    s = _write(tmp_path, "s.yaml", "a: {powertrain: hybrid, powertrain: conventional, mode_initial: 3}\n")
    with pytest.raises(ParameterError, match=r"s\.yaml:1:\d+: duplicate key 'powertrain'"):
        load_settings(s)
    ov = _write(tmp_path, "ov.yaml", "flywheel:\n  energy_max_j: 1.0e5\n  energy_max_j: 2.0e5\n")
    with pytest.raises(ParameterError, match=r"ov\.yaml:3:3: duplicate key 'energy_max_j' \(first on line 2\)"):
        load_plant_params([DEFAULT_PLANT_FILE, ov])


@pytest.mark.parametrize("text, match", [
    ("a:\n  <<: {b: 1}\n", r":2:3: merge keys \(<<\) are not allowed"),
    ("12: x\n", r":1:1: key 12 is not a string"),
    ("on: x\n", r":1:1: key True is not a string \(quote it"),
    ("? [1, 2]\n: x\n", r":1:3: key \[1, 2\] is not a string"),
    ("k" * 201 + ": 1\n", r":1:1: key 'k+\.\.\. is longer than 200 characters"),
    ("a: " + "[" * 100 + "]" * 100 + "\n", r":1:\d+: nested more than 64 levels deep"),
    ("a: " + "9" * 5000 + "\n", r":1:4: integer of 5000 characters is too long"),
    ("a: [1, 2\n", r":2:1: not valid YAML: while parsing a flow sequence"),
    ("a: !!python/object:os.system x\n", r":1:4: not valid YAML: could not determine a constructor"),
    ("---\na: 1\n---\nb: 2\n", r":3:1: not valid YAML: expected a single document"),
])
def test_rules_and_syntax_errors_are_one_line_with_line_and_column(text: str, match: str) -> None:
    with pytest.raises(YamlRuleError, match=r"^f\.yaml" + match) as info:
        load_strict(text, "f.yaml")
    assert "\n" not in str(info.value)


def test_what_stays_allowed() -> None:
    assert load_strict("a: 1.6e5\nb: 1e5\nc: .nan\nd: [1, {e: x}]\n'on': 1\n", "f") == {
        "a": 160000.0, "b": 100000.0, "c": pytest.approx(float("nan"), nan_ok=True), "d": [1, {"e": "x"}],
        "on": 1}
    # the same key in two different mappings is not a duplicate
    assert load_strict("a: {x: 1}\nb: {x: 2}\n", "f") == {"a": {"x": 1}, "b": {"x": 2}}


def test_bom_yaml_is_accepted(tmp_path: Path) -> None:
    p = tmp_path / "plant.yaml"
    p.write_bytes(b"\xef\xbb\xbf" + PLANT.encode())
    assert load_plant_params(p).sha256 == load_plant_params().sha256


@pytest.mark.parametrize("value", ["x" * 100_000, "[" + ", ".join(["[1, 2, 3]"] * 2_000) + "]",
                                   "{" + ", ".join(f"k{i}: {i}" for i in range(2_000)) + "}"])
def test_error_messages_never_print_unbounded_values(tmp_path: Path, value: str) -> None:
    """check_value / load_section (plant, dp, nodes reuse them) and the settings loader."""
    for name, loader, line, key in LOADERS:
        text = (PARAMS_DIR / name).read_text()
        indent = line[: len(line) - len(line.lstrip())]
        bad = _write(tmp_path, name, text.replace(line, f"{indent}{key}: {value}"))
        try:
            with pytest.raises(ParameterError) as info:
                loader(bad)
        except pytest.skip.Exception:
            continue
        assert len(str(info.value)) < 400, (name, str(info.value)[:500])


def test_huge_integer_for_a_float_is_an_error_not_an_overflow(tmp_path: Path) -> None:
    bad = _write(tmp_path, "p.yaml", PLANT.replace("mass_hybrid_kg: 1120.0", "mass_hybrid_kg: " + "9" * 400))
    with pytest.raises(ParameterError, match=r"vehicle\.mass_hybrid_kg: must be finite, got an integer of 400 digits"):
        load_plant_params(bad)


def test_settings_temperature_must_be_finite(tmp_path: Path) -> None:
    s = _write(tmp_path, "s.yaml", "a: {powertrain: hybrid, mode_initial: 3, rotor_energy_fraction_initial: 0.0, "
                                   "temp_initial: .nan}\n")
    with pytest.raises(ParameterError, match=r"a\.temp_initial: 'ambient', 'operating' or degC"):
        load_settings(s)


# Reads of YAML that do not go through mhems.config.strict_yaml, each with its reason. Owned by
# the ROS-node work (ros2_ws is not changed here): listed so that a new one is noticed.
_OTHER_YAML_READS = {
    "ros2_ws/src/mhems_ros/mhems_ros/cli.py": "a --param value typed on the command line, not a file",
    "ros2_ws/src/mhems_ros/mhems_ros/nodes/bag_player.py": "the QoS YAML of a bag channel",
}


def test_every_yaml_read_goes_through_the_strict_loader() -> None:
    pattern = re.compile(r"\byaml\.(?:safe_load|load|full_load|unsafe_load|load_all|safe_load_all)\(")
    found = {}
    for root in ("src", "offline", "ros2_ws/src"):
        for path in (REPO / root).rglob("*.py"):
            rel = str(path.relative_to(REPO))
            if rel == "src/mhems/config/strict_yaml.py":
                continue
            if pattern.search(path.read_text(encoding="utf-8")):
                found[rel] = True
    assert sorted(found) == sorted(_OTHER_YAML_READS)
    # and the loaders of the project's files use read_yaml (which is load_strict)
    users = {str(p.relative_to(REPO)) for root in ("src", "offline", "ros2_ws/src")
             for p in (REPO / root).rglob("*.py") if "read_yaml(" in p.read_text(encoding="utf-8")}
    assert users >= {"offline/mhems_offline/dp/problem.py", "ros2_ws/src/mhems_ros/mhems_ros/core/node_config.py",
                     "src/mhems/params.py", "src/mhems/settings.py"}


def test_read_yaml_is_strict_and_bounded(tmp_path: Path) -> None:
    assert read_yaml(DEFAULT_PLANT_FILE)["simulation"] == {"time_step_s": 1.0}
    big = _write(tmp_path, "big.yaml", "a: [" + "1, " * 50_000 + "]\n")
    t0 = time.perf_counter()
    with pytest.raises(ParameterError, match=r"big\.yaml: parameter file is larger than 131072 bytes"):
        read_yaml(big)
    assert time.perf_counter() - t0 < 0.5
