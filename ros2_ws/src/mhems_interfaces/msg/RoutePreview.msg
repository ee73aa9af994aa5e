# Route preview of one step: the predicted speed of the next H steps, published by the
# cycle player (one per step, ahead of the plant like the reference; mhems.preview).
std_msgs/Header header        # stamp = sim time t_k of the step it belongs to
uint32 step                   # k: the step this preview is for (the EMS uses it to decide step k)
float64 step_s                # the step length dt [s]
float64[] speed_m_s           # predicted speed at t_{k+1} .. t_{k+H} [m/s] (H = its length)
string provider               # preview provider (mhems.preview registry name, e.g. perfect)
