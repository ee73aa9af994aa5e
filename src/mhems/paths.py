"""The repository's folders, in one place: every module that needs one imports it from here.

``MHEMS_PARAMS_DIR`` and ``MHEMS_CYCLES_DIR`` override the parameter and cycle folders (read
once, at import).

Example
-------
>>> from mhems.paths import PARAMS_DIR
>>> (PARAMS_DIR / "plant.yaml").name
'plant.yaml'
"""

from __future__ import annotations

import os
from pathlib import Path

#: The repository (``src/mhems/paths.py`` -> two folders up from ``src``).
REPO_ROOT = Path(__file__).resolve().parents[2]
#: The parameter files (``params/*.yaml``); ``$MHEMS_PARAMS_DIR`` when set.
PARAMS_DIR = Path(os.environ.get("MHEMS_PARAMS_DIR", REPO_ROOT / "params"))
#: The drive cycles (``cycles/*.csv``); ``$MHEMS_CYCLES_DIR`` when set.
CYCLES_DIR = Path(os.environ.get("MHEMS_CYCLES_DIR", REPO_ROOT / "cycles"))
#: The ROS 2 workspace's packages (the ``.msg`` files of a checkout).
ROS_PACKAGES_DIR = REPO_ROOT / "ros2_ws" / "src"
