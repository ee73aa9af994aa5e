# Defaults of the mhems ROS 2 nodes (ros2_ws/src/mhems_ros). Loaded and validated by
# mhems_ros.topics.load_node_config; a node reads it at start-up (ROS parameter
# `nodes_file`, default this file) and takes these values as the defaults of its ROS
# parameters, which --ros-args -p NAME:=VALUE overrides. Units are in the keys.
lockstep:
  # plant: wait this long for the command of a step while an EMS is alive, then apply the
  # fallback and count a deadline miss (a dead EMS must not hang the run).
  command_timeout_s: 2.0
realtime:
  rtf: 1.0                   # plant: real-time factor (cycle s per wall s); 1.0 = wall time
  # plant: a command must arrive within this fraction of the step period after the state
  # it answers was published (1.0 = by the next tick, when the plant takes the step).
  deadline_fraction: 1.0
  # launcher: a run with more deadline misses than this exits 1 (mhems emulate --max-misses N
  # overrides). 0: any miss fails the run, which reports the achieved rtf and the misses.
  max_deadline_misses: 0
  # launcher: SCHED_FIFO priority of the plant and EMS processes in real time (every thread,
  # DDS's included), so that the loop is not queued behind other work on a loaded machine;
  # 0 = normal scheduling. Refused by the OS (no CAP_SYS_NICE): a warning, normal scheduling.
  sched_priority: 10
  # launcher: the DDS transport of the run's nodes in real time.
  #   udp-loopback  UDPv4 on 127.0.0.1, no shared memory (params/fastdds_udp_loopback.xml)
  #                 [default]: with Fast DDS's shared memory, any participant joining the
  #                 domain mid-run (mhems policy load, ros2 topic echo) blocked a loop
  #                 node's publish for ~330 ms, deadline misses in about half of the joins
  #   default       shared memory and UDPv4 on 127.0.0.1, as in lockstep (params/fastdds_loopback.xml)
  dds_transport: udp-loopback
fallback:
  # command the plant applies when the EMS misses a deadline or times out:
  #   hold-last  the last applied command if `step` finds it feasible for the current
  #              state, else engine driving (mode 3, sigma 0)            [default]
  #   engine     always engine driving (mode 3, sigma 0)
  rule: hold-last
start:
  timeout_s: 60.0            # any node: give up waiting for its peers after this [s]
qos:                         # KEEP_LAST depths, RELIABLE (see docs/EMULATION.md)
  reference_depth: 128       # must exceed player.lookahead_steps
  state_depth: 8
  command_depth: 8
  event_depth: 32
player:
  lookahead_steps: 64        # references published ahead of the plant's step
stats:
  period_s: 0.5              # plant: EmulationStats every this many wall seconds (and at the end)
clock:
  # plant: /clock once per this many steps (and at the last one). Every /clock wakes each
  # node with use_sim_time (rclpy's TimeSource runs in the executor, ~0.4 ms per message):
  # in lockstep, at ~2500 steps/s, every step would halve the loop's speed.
  lockstep_every_steps: 8
  realtime_every_steps: 1
ems:
  liveliness_lease_s: 1.0    # EMS command liveliness lease: a killed EMS is noticed after this [s]
launcher:
  grace_s: 5.0               # SIGINT -> SIGTERM -> SIGKILL grace per stage for the nodes [s]
  recorder_grace_s: 15.0     # the recorder gets longer to close its file [s]
