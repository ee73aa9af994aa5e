"""No module imports another module's private name (``from mhems_x.y import _z``): a helper
that two modules need is public in the module whose concern it is (``mhems.cli_support``,
``mhems.atomic``, ``mhems_offline.dp.comfort``), not borrowed from a sibling.

The check reads every ``from <our package> import ...`` of the code (function-level imports
included) with ``ast``; ``import_module`` / ``__import__`` are not used for dispatch either.
"""

from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
CODE = ("src", "offline", "app", "ros2_ws/src/mhems_ros")
OURS = ("mhems", "mhems_offline", "mhems_ros", "mhems_app")
#: Known exceptions, each with its reason; a new one fails the test.
ALLOWED: dict[tuple[str, str], str] = {}


def _sources():
    for folder in CODE:
        for path in sorted((REPO / folder).rglob("*.py")):
            if not {"build", "install", "__pycache__"} & set(path.parts):
                yield path


def _private_imports(path: Path):
    tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0 \
                and node.module.split(".")[0] in OURS:
            for alias in node.names:
                if alias.name.startswith("_") and not alias.name.startswith("__"):
                    yield node.lineno, node.module, alias.name


def test_no_module_imports_a_private_name_of_another():
    found = []
    for path in _sources():
        rel = str(path.relative_to(REPO))
        for line, module, name in _private_imports(path):
            if (rel, name) not in ALLOWED:
                found.append(f"{rel}:{line}: from {module} import {name}")
    assert not found, "\n".join(found)


def test_the_check_sees_a_private_import(tmp_path):
    bad = tmp_path / "m.py"
    bad.write_text("def f():\n    from mhems_offline.cli import _guard\n")
    assert list(_private_imports(bad)) == [(2, "mhems_offline.cli", "_guard")]


def test_command_dispatch_is_plain_imports():
    """The command modules name what they run: no ``import_module`` / ``__import__``."""
    found = []
    for path in [*(REPO / "app/mhems_app").rglob("*.py"), *(REPO / "offline/mhems_offline/cli").rglob("*.py")]:
        text = path.read_text(encoding="utf-8")
        if "import_module" in text or "__import__" in text:
            found.append(str(path.relative_to(REPO)))
    assert not found, found
