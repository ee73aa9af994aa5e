# Running statistics of a closed-loop emulation.
std_msgs/Header header
uint32 steps                  # steps taken so far
uint32 n_steps                # steps in the cycle
float64 rtf                   # achieved real-time factor (sim s per wall s) [-]
float64 latency_ms_p50        # command latency median [ms]
float64 latency_ms_p99        # command latency 99th percentile [ms]
float64 latency_ms_max        # command latency maximum [ms]
uint32 deadline_misses        # commands that arrived after their deadline
uint32 fallback_steps         # steps that applied the fallback command
uint32 infeasible_steps       # steps whose commanded control was infeasible (each overridden: overrides_*)
uint32 policy_swaps           # accepted policy swaps
float64 fuel_g                # fuel so far [g]
uint32 engine_starts          # steps that left mode 1 (mhems.drivability)
float64 engine_starts_per_km  # engine starts per km driven so far [1/km]
uint32 mode_switches          # steps whose mode differs from the previous one
float64 min_engine_on_s       # shortest complete engine-on interval [s]; NaN: none yet
float64 min_engine_off_s      # shortest complete engine-off interval [s]; NaN: none yet
# The plant's guard (mhems.model.override): steps overridden, by kind, and the trace miss
uint32 overrides_sigma        # another sigma in mode 2
uint32 overrides_engine       # engine driving (mode 3)
uint32 overrides_starter      # engine driving with the comfort rules relaxed, started by the starter motor
uint32 overrides_trace_miss   # full power, the car fell behind the trace
float64 trace_miss_s          # seconds behind the trace [s]
float64 trace_miss_max_deficit_kmh  # largest speed deficit to the trace [km/h]
float64 trace_miss_distance_short_m # distance short of the trace's so far [m]
# The EMS's own figures: filled in the EMS's statistics (/mhems/ems_stats), 0 in the plant's
uint32 preview_fallbacks      # steps a preview strategy (mpc) decided without a valid preview (as the SDP)
float64 ems_decision_ms_p50   # EMS decision time (preview hand-over + strategy) median [ms]
float64 ems_decision_ms_p99   # EMS decision time 99th percentile [ms]
bool finished                 # true when the cycle has finished
