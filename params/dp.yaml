# Grids of the offline dynamic programming (mhems_offline, docs/DP.md).
# Units are in the keys. The rotor-energy grid must lie in [0, flywheel.energy_max_j] and
# the temperature grid in [thermal.temp_ambient_c, thermal.temp_operating_c] of the plant
# parameters it is used with; (max - min) must be a whole number of steps.
# Defaults from the convergence study (docs/DP.md sec. 3, `mhems converge`): the forward fuel
# depends mostly on the E_r step, hardly on the theta step (NEDC hybrid-cold: 1000 J 347.08 g,
# 500 J 346.32 g, 250 J 345.86 g, 125 J 345.81 g; extrapolated 345.81 g). 500 J / 2 K is
# 0.15 % above the extrapolated fuel (250 J would be within 0.1 % at twice the cost);
# `mhems paper` prints each figure's discretisation error at these grids.
grids:
  rotor_energy_min_j: 0.0
  rotor_energy_max_j: 150000.0
  rotor_energy_step_j: 500.0
  temp_min_c: 20.0
  temp_max_c: 80.0
  temp_step_k: 2.0
  sigma_min: 0.0
  sigma_max: 1.0
  sigma_step: 0.05
