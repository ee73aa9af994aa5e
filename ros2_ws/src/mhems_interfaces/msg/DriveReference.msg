# One step of the drive cycle, published by the cycle player.
std_msgs/Header header        # stamp = sim time t_k
string cycle_name             # cycle file stem, e.g. nedc
string cycle_sha256           # sha256 of the cycle samples (hex)
uint32 step                   # k, 0-based step index
uint32 n_steps                # number of steps in the cycle (samples - 1)
float64 time_s                # t_k [s]
float64 speed_m_s             # step-mean speed (v(k) + v(k+1)) / 2 [m/s]
float64 accel_m_s2            # (v(k+1) - v(k)) / dt [m/s^2]
bool last                     # true on the last step of the cycle
