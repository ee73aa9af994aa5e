# Grids of the offline dynamic programming (mhems_offline, docs/DP.md).
# Units are in the keys. The rotor-energy grid must lie in [0, flywheel.energy_max_j] and
# the temperature grid in [thermal.temp_ambient_c, thermal.temp_operating_c] of the plant
# parameters it is used with; (max - min) must be a whole number of steps.
# Defaults: DESIGN.md sec. 4 (E_r 0..150 kJ in 1 kJ, theta 20..80 C in 2 K, sigma in 0.05).
grids:
  rotor_energy_min_j: 0.0
  rotor_energy_max_j: 150000.0
  rotor_energy_step_j: 1000.0
  temp_min_c: 20.0
  temp_max_c: 80.0
  temp_step_k: 2.0
  sigma_min: 0.0
  sigma_max: 1.0
  sigma_step: 0.05
