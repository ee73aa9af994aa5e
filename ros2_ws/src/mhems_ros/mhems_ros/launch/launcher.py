"""``mhems emulate``: one closed-loop run (``ros2 launch`` is not available here).

The work is split by concern:

* ``mhems_ros.launch.run_config``: the request checked and turned into node parameters (pure);
* ``mhems_ros.launch.supervisor``: the node processes started, watched and stopped;
* ``mhems_ros.launch.report``: the summary and its table.

The offline forward simulation (``mhems.simulate.simulate``) of the same strategy on the
same reference runs here first, for ``offline_fuel_g``. Every run has an id and its nodes
live under ``/mhems/<run_id>`` (``mhems_ros.transport.run_id``), so runs in one ROS domain never mix.
"""

from __future__ import annotations

import shutil
from typing import Any

from mhems_ros.transport import network
from mhems_ros.errors import LaunchError
from mhems_ros.launch.report import EXIT_OK, format_summary, summarize
from mhems_ros.launch.run_config import EmulationRequest, RunConfig, default_record_path
from mhems_ros.launch.supervisor import Supervisor


class Launcher:
    """Check (at construction: ``MhemsError`` for a run that cannot start), then :meth:`run`."""

    def __init__(self, req: EmulationRequest) -> None:
        network.network()  # a bad MHEMS_NETWORK is refused before anything runs
        self.config = RunConfig(req)

    def run(self) -> dict[str, Any]:
        """Run the emulation; returns the summary dict (``exit_code`` inside)."""
        offline, offline_infeasible = self.config.offline_run()
        result = Supervisor(self.config).run()
        summary = summarize(self.config, result, offline, offline_infeasible)
        if not self.config.req.log_dir and summary["exit_code"] == EXIT_OK:
            shutil.rmtree(result.run_dir, ignore_errors=True)
            summary["log_dir"] = None
        return summary


def emulate(req: EmulationRequest) -> dict[str, Any]:
    """Run one emulation; returns the summary dict (``exit_code`` inside)."""
    return Launcher(req).run()


__all__ = ["EmulationRequest", "LaunchError", "Launcher", "default_record_path", "emulate", "format_summary"]
