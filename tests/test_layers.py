"""The layers contract: mhems < (mhems_offline | mhems_ros, independent) < mhems_app, the ROS
package's plumbing below its nodes, and no import cycles.

``lint-imports`` (import-linter) reads the contracts in ``pyproject.toml``; grimp sees every
import statement, function-level ones included. Exec'd or spawned modules are no imports, so
a second check looks for the upper layers' names in the lower layers' code.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
LINT = Path(sys.executable).with_name("lint-imports")


def test_import_contracts_hold():
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(str(REPO / p) for p in ("src", "offline", "app", "ros2_ws/src/mhems_ros"))
    r = subprocess.run([str(LINT), "--config", str(REPO / "pyproject.toml"), "--no-cache"], cwd=REPO, env=env,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "0 broken" in r.stdout


def _code_lines(path: Path):
    """Lines of ``path`` outside comments and docstrings (a docstring may name an upper layer)."""
    text = path.read_text()
    text = re.sub(r'("""|\'\'\').*?\1', "", text, flags=re.S)
    for n, line in enumerate(text.splitlines(), 1):
        code = line.split("#", 1)[0]
        if code.strip():
            yield n, code


def test_no_lower_layer_names_an_upper_one():
    """No ``-m mhems_ros...`` command lines or string imports of an upper layer below it."""
    uppers = {"src": ("mhems_offline", "mhems_ros", "mhems_app"), "offline": ("mhems_ros", "mhems_app"),
              "ros2_ws/src/mhems_ros": ("mhems_offline", "mhems_app")}
    found = []
    for folder, names in uppers.items():
        for path in (REPO / folder).rglob("*.py"):
            if "build" in path.parts or "install" in path.parts:
                continue
            for n, code in _code_lines(path):
                if any(name in code for name in names):
                    found.append(f"{path.relative_to(REPO)}:{n}: {code.strip()}")
    assert not found, "\n".join(found)
