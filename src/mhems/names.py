"""Names of an emulation run, shared by the ROS 2 package and the bag library (ROS-free):
topics, services, node names, and the type of every topic of a run.

The nodes use these canonical names; a run lives under ``/mhems/<run_id>``
(``mhems_ros.transport.run_id`` remaps them).
"""

from __future__ import annotations

TOPIC_REFERENCE = "/mhems/reference"
TOPIC_STATE = "/mhems/state"
TOPIC_COMMAND = "/mhems/command"
TOPIC_STATS = "/mhems/stats"
TOPIC_POLICY_EVENTS = "/mhems/policy_events"
#: route preview of each step (cycle player -> EMS), when the run has a preview provider
TOPIC_PREVIEW = "/mhems/preview"
#: the EMS's own statistics (preview fallbacks, decision time), latched, at start and at the end
TOPIC_EMS_STATS = "/mhems/ems_stats"
TOPIC_CLOCK = "/clock"
SERVICE_LOAD_POLICY = "/mhems/ems/load_policy"

#: Every topic of a run, with its type (the recorder's default topic list; the plant starts
#: once a recorder subscribes to each, so every node creates its publishers at start: the
#: player's preview writer too, which stays silent in a run without a preview).
RUN_TOPICS = {
    TOPIC_REFERENCE: "mhems_interfaces/msg/DriveReference",
    TOPIC_STATE: "mhems_interfaces/msg/PlantState",
    TOPIC_COMMAND: "mhems_interfaces/msg/EmsCommand",
    TOPIC_STATS: "mhems_interfaces/msg/EmulationStats",
    TOPIC_POLICY_EVENTS: "mhems_interfaces/msg/PolicyEvent",
    TOPIC_PREVIEW: "mhems_interfaces/msg/RoutePreview",
    TOPIC_EMS_STATS: "mhems_interfaces/msg/EmulationStats",
    TOPIC_CLOCK: "rosgraph_msgs/msg/Clock",
}

NODE_PLAYER = "mhems_player"
NODE_PLANT = "mhems_plant"
NODE_EMS = "mhems_ems"
NODE_RECORDER = "mhems_recorder"
#: role -> node name
NODES = {"recorder": NODE_RECORDER, "ems": NODE_EMS, "player": NODE_PLAYER, "plant": NODE_PLANT}

CLOCK_MODES = ("lockstep", "realtime")

__all__ = ["CLOCK_MODES", "NODES", "NODE_EMS", "NODE_PLANT", "NODE_PLAYER", "NODE_RECORDER", "RUN_TOPICS",
           "SERVICE_LOAD_POLICY", "TOPIC_CLOCK", "TOPIC_COMMAND", "TOPIC_EMS_STATS", "TOPIC_POLICY_EVENTS",
           "TOPIC_PREVIEW", "TOPIC_REFERENCE", "TOPIC_STATE", "TOPIC_STATS"]
