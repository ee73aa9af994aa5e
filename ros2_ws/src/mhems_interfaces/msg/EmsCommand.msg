# EMS command for one step, published by the EMS controller.
std_msgs/Header header        # stamp = sim time of the step it is for
uint32 step                   # step index k this command is for
uint8 mode                    # phi: 1 flywheel driving, 2 hybrid driving, 3 engine driving
float64 sigma                 # relative power split in mode 2 [-], 0..1
string policy_sha256          # policy that produced the command
float64 compute_time_ms       # time the lookup took [ms]
