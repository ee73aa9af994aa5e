# Plant state at the start of step `step`, and the power flows of the step just taken.
std_msgs/Header header        # stamp = sim time t_k
uint32 step                   # k: index of the next step to take (state x(k))
uint32 n_steps                # steps in the cycle
float64 time_s                # t_k [s]
float64 rotor_energy_j        # E_r, flywheel rotor kinetic energy [J]
uint8 mode_prev               # phi_pre, the state's previous-mode code: mode of the previous step (1..3)
                              # + 3 x steps left of a minimum engine-on/off time (mhems.model.comfort;
                              # = the mode when no dwell time is set)
float64 temp_powertrain_c     # theta_p, powertrain temperature [degC]
float64 fuel_total_g          # fuel used since the start [g]
bool done                     # true when the cycle is finished
float64 speed_actual_m_s      # the car's actual speed at t_k [m/s]: the trace's, below it while the car is
                              # behind the trace after a trace miss (mhems.model.override)
# The step k-1 -> k just taken (all zero in the initial state message)
uint8 mode_applied            # mode used [1..3]
float64 sigma_applied         # power split used [-]
bool fallback                 # true if the fallback command was applied
bool infeasible               # true if the COMMANDED control was infeasible at the state (then overridden)
uint8 override                # what the plant's guard applied instead: 0 none (the command), 1 sigma (another
                              # sigma in mode 2), 2 engine (mode 3), 3 starter (mode 3, comfort rules relaxed,
                              # starter motor), 4 trace_miss (full power, the car falls behind the trace)
float64 fuel_step_g           # fuel of the step [g]
float64 speed_m_s             # step-mean vehicle speed applied [m/s] (the reference's unless the car is behind
                              # the trace or misses it)
float64 accel_m_s2            # vehicle acceleration applied [m/s^2] (idem)
float64 p_wheel_w             # power demanded at the wheels [W]
float64 p_fuel_w              # fuel power P_f incl. mu_e [W]
float64 p_engine_w            # engine mechanical power P_e [W]
float64 p_cvt_loss_w          # CVT loss P_t incl. mu_t [W]
float64 p_clutch_loss_w       # clutch slip loss P_c [W]
float64 p_final_drive_loss_w  # final drive loss [W]
float64 p_exhaust_w           # exhaust heat P_x [W]
float64 p_ambient_w           # heat to ambient P_a [W]
float64 p_heat_w              # net heat into the powertrain [W]
float64 p_spin_loss_w         # flywheel spin loss [W]
float64 p_brake_w             # friction brake power [W]
float64 p_flywheel_w          # power into the rotor dE_r/dt [W]
float64 p_start_w             # engine start energy / dt [W]
float64 engine_speed_rad_s    # engine speed [rad/s]
float64 engine_torque_nm      # engine torque [N m]
float64 flywheel_speed_rad_s  # rotor speed [rad/s]
float64 cvt_ratio             # CVT reduction ratio w_in / w_out [-]
float64 mu_e                  # fuel multiplier [-]
float64 mu_t                  # CVT loss multiplier [-]
