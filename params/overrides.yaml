# The plant's guard (mhems.model.override; docs/MODEL.md "The plant's guard: overrides").
# When the EMS commands a control that is infeasible at the plant's state, the plant applies
# the cheapest feasible action instead (another sigma, engine driving, a starter start,
# or full power with a trace miss). A run with overrides keeps a valid fuel figure; only a
# trace miss beyond this tolerance makes it invalid (mhems simulate / evaluate / emulate
# exit 1). Not a plant parameter: it is not part of the plant's sha256 (policy files and
# result caches carry that hash). Both values assumed.
trace_miss:
  behind_max_s: 5.0                 # seconds the car may spend behind the trace over a run [s]
  distance_short_max_m: 5.0         # distance the car may end short of the trace's, about a car length [m]
