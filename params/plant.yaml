# mhems plant parameters. Units are in the keys; every value names its source.
# "Table I" = the paper's Table I (exact). "DESIGN 3.2" = stand-ins for the paper's
# reference [24], which the paper cites but does not print: all of them are assumed.
vehicle:
  mass_hybrid_kg: 1120.0            # paper Sec. III: compact car incl. 2 passengers
  flywheel_system_mass_kg: 27.0     # paper Sec. V: the conventional car is 27 kg lighter
  rotating_mass_factor: 1.03        # assumed (DESIGN 3.2)
  drag_area_m2: 0.63                # c_d A, assumed (DESIGN 3.2)
  rolling_coefficient: 0.009        # c_r, assumed (DESIGN 3.2)
  air_density_kg_m3: 1.2            # assumed (DESIGN 3.2)
  wheel_radius_m: 0.282             # assumed (DESIGN 3.2)
  gravity_m_s2: 9.81
  final_drive_ratio: 5.5            # assumed (DESIGN 3.2)
  final_drive_efficiency: 0.97      # assumed (DESIGN 3.2)
cvt:
  ratio_min: 0.43                   # reduction ratio w_in / w_out, assumed (DESIGN 3.2)
  ratio_max: 2.33                   # assumed (DESIGN 3.2)
  drag_torque_nm: 3.5               # tau_0 of P_t = (tau_0 w_in + k_tau |P_out|)(1 + k_i |ln i|), assumed
  load_loss_fraction: 0.04          # k_tau, assumed (DESIGN 3.2)
  ratio_loss_factor: 0.25           # k_i, assumed (DESIGN 3.2)
engine:
  fuel_model: willans               # willans | map (map: engine.fuel_map_csv, relative to this file)
  fuel_map_csv: null
  displacement_m3: 1.5e-3           # 1.5 l SI, paper Sec. III
  willans_efficiency: 0.40          # e of P_f = (P_e + p_me0 V_d w / 4 pi) / e, assumed (DESIGN 3.2)
  friction_mean_pressure_pa: 1.6e5  # p_me0 = 1.6 bar, assumed (DESIGN 3.2)
  idle_speed_rpm: 800.0             # assumed (DESIGN 3.2)
  min_load_speed_rpm: 1000.0        # assumed (DESIGN 3.2)
  max_speed_rpm: 6000.0             # assumed (DESIGN 3.2)
  max_torque_speed_rpm: [1000.0, 2000.0, 4500.0, 6000.0]   # assumed (DESIGN 3.2)
  max_torque_nm: [110.0, 140.0, 140.0, 127.32]              # 127.32 N m at 6000 rpm = 80 kW
  lower_heating_value_j_kg: 42.6e6  # gasoline, assumed (DESIGN 3.2)
  fuel_density_kg_l: 0.749          # gasoline, assumed (DESIGN 3.2)
  inertia_kg_m2: 0.15               # J_e, for the start energy 0.5 J_e w_start^2, assumed (DESIGN 3.2)
  start_speed_rpm: 1000.0           # assumed (DESIGN 3.2)
  start_fuel_efficiency: 0.40       # fuel -> start work of a starter motor (restart_source: starter), assumed
  # Who restarts the engine when it leaves mode 1. flywheel: the rotor, through Ce (paper
  # Sec. VI.B: "the initially stationary flywheel restricts the hybrid powertrain with the
  # cold start conditions to engine driving"); mode 1 is then allowed only while the rotor
  # holds the start work plus restart_margin_j, at the start and at the end of the step.
  # starter: a starter motor, paid by fuel (start work / start_fuel_efficiency); mode 1 at any E_r.
  restart_source: flywheel          # flywheel | starter; DESIGN 3.2
  restart_margin_j: 1000.0          # reserve above the start work (0.82 kJ), assumed
  operating_point_candidates: 24    # engine speeds tried by the static operating-point search
flywheel:
  energy_max_j: 150000.0            # paper Sec. III: 150 kJ flywheel system
  speed_max_rpm: 20000.0            # assumed (DESIGN 3.2); inertia = 2 E_max / w_max^2
  spin_loss_linear_w_s_rad: 0.03    # c_1, assumed (DESIGN 3.2)
  spin_loss_quadratic_w_s2_rad2: 4.0e-5   # c_2, assumed (DESIGN 3.2): ~240 W at full speed
  gear_ratio: 3.33                  # i_f flywheel : primary, assumed (DESIGN 3.2)
thermal:
  temp_ambient_c: 20.0              # Table I
  temp_operating_c: 80.0            # Table I
  mass_kg: 180.0                    # m_p, Table I
  area_m2: 2.60                     # A_a, Table I
  heat_transfer_w_m2k: 10.0         # c_a, Table I
  specific_heat_j_kgk: 630.0        # c_p, Table I
  heating_coefficient: 0.62         # c_h, Table I
  fuel_coeff1_per_kk: 3.4           # c_e1 [1/kK], Table I
  fuel_coeff2_per_kk: 16.0          # c_e2 [1/kK], Table I
  cvt_coeff1_per_kk: 4.2            # c_t1 [1/kK], Table I
  cvt_coeff2_per_kk: 7.5            # c_t2 [1/kK], Table I
  exhaust_fraction_base: 0.42       # c_x1, Table I
  # c_x2: Table I prints "20 s/krad". Read literally (0.02 s/rad) the exhaust fraction
  # 0.42 - c_x2 w_e is negative above 21 rad/s (200 rpm), i.e. at every running speed.
  # We read it as 0.20 s/krad = 2e-4 s/rad: the fraction then falls from 0.40 at idle to
  # 0.29 at 6000 rpm, inside (0, 1) over the whole speed range. See docs/MODEL.md.
  exhaust_fraction_slope_s_rad: 2.0e-4
modes:
  # Comfort constraints (paper Sec. III: "comfort-related constraints apply to driving modes
  # and driving mode switches that are expected to be uncomfortable"). Those of [24] are
  # unknown: every value here is assumed, chosen with `mhems tradeoff` so that hybrid-cold
  # NEDC has about one engine start per stop plus a few (24 starts, 13 stops; 107 without
  # constraints) at +3 % fuel (docs/DP.md sec. 7 has the study and the cost per cycle).
  # Penalty in g of fuel per switch phi_pre -> phi (rows phi_pre = 1, 2, 3; columns phi =
  # 1, 2, 3), charged in the DP's objective, not in the fuel; .inf forbids the switch.
  # Assumed: 0.5 g per engine start (leaving mode 1), about 5 s of warm idling fuel.
  switch_penalty_g:
    - [0.0, 0.5, 0.5]
    - [0.0, 0.0, 0.0]
    - [0.0, 0.0, 0.0]
  # Minimum dwell: once started (left mode 1) the engine runs for at least engine_on_min_s,
  # once stopped (entered mode 1) it stays off for at least engine_off_min_s [s]; 0: none.
  # Rounded up to whole steps; at most 60 s. Assumed: 3 s each, no 1-2 s engine runs or
  # stops (their fuel cost is within the DP's discretisation error).
  engine_on_min_s: 3.0
  engine_off_min_s: 3.0
  # Forbidden by the driving condition (.inf or null: no rule). Assumed: none by default
  # (both cost several % of fuel for few engine starts: docs/DP.md sec. 7).
  mode1_speed_max_kmh: .inf         # no flywheel driving (engine off) above this step-mean speed [km/h]
  switch_accel_max_m_s2: .inf       # no mode switch while the car accelerates harder than this [m/s2]
  # The flywheel clutch Cf engages the rotor for driving (a switch from engine driving, mode 3,
  # to mode 1 or 2) only while the rotor holds at least this energy at the start of the step [J]
  # (a minimum rotor speed for Cf and the CVT to take the car: 30 kJ is 8 940 rpm of 20 000);
  # below it the rotor is charged by braking only. Source: assumed, to match the paper's Fig. 7
  # (the cold hybrid on NEDC "restricted to engine driving for the first 160 s"); [24] is not
  # public. On by default: the defaults reproduce the paper's start (0: no rule; docs/DP.md
  # sec. 5 has the figures with it on and off).
  flywheel_engage_min_j: 30000.0
simulation:
  time_step_s: 1.0                  # paper eq. (5): forward Euler, dt = 1 s
