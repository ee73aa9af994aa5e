"""The loops of the ROS nodes without ROS: pure Python (no rclpy, no message classes).

* :mod:`mhems_ros.core.plant_loop`: what the plant node does per step -- the fallback rule,
  the deadline accounting, the guarded step and the counters of ``EmulationStats``;
* :mod:`mhems_ros.core.ems_loop`: the EMS's decision path -- the active strategy (built by
  ``mhems.strategies.make_strategy``), swaps at a step boundary, the preview hand-over and
  the decision-time statistics.

The nodes (``mhems_ros.nodes.plant``, ``mhems_ros.nodes.ems``) are adapters: parameters, topics and messages in,
calls of these cores, messages out. A contract in ``pyproject.toml`` keeps rclpy out.
"""
