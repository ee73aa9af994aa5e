"""mhems: cold-start-aware energy management of a flywheel (mechanical) hybrid car.

The library holds the plant model, the parameter sets, the drive cycles and the policy
file format. It never imports ROS; the nodes in ``ros2_ws`` are thin adapters over it.
"""

from mhems.errors import CycleError, MhemsError, ParameterError, PolicyError, SettingError

__all__ = ["CycleError", "MhemsError", "ParameterError", "PolicyError", "SettingError"]
__version__ = "0.1.0"
