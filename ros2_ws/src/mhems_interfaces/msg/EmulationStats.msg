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
uint32 infeasible_steps       # steps the model flagged infeasible (the demand was not met)
uint32 policy_swaps           # accepted policy swaps
float64 fuel_g                # fuel so far [g]
uint32 engine_starts          # steps that left mode 1 (mhems.drivability)
float64 engine_starts_per_km  # engine starts per km driven so far [1/km]
uint32 mode_switches          # steps whose mode differs from the previous one
float64 min_engine_on_s       # shortest complete engine-on interval [s]; NaN: none yet
float64 min_engine_off_s      # shortest complete engine-off interval [s]; NaN: none yet
bool finished                 # true when the cycle has finished
