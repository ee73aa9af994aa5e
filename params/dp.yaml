# Grids of the offline dynamic programming (mhems_offline, docs/DP.md).
# Units are in the keys. The rotor-energy grid must lie in [0, flywheel.energy_max_j] and
# the temperature grid in [thermal.temp_ambient_c, thermal.temp_operating_c] of the plant
# parameters it is used with; (max - min) must be a whole number of steps.
# Defaults from the convergence study (docs/DP.md sec. 6, `mhems converge`): the forward fuel
# converges at first order in the E_r step and hardly depends on the theta step (NEDC
# hybrid-cold: 1000 J 347.08 g, 500 J 346.32 g, 250 J 345.86-345.98 g; theta 2 K -> 1 K
# -0.05 g). 500 J / 2 K is 0.2-0.3 % above the extrapolated fuel at a quarter of the cost of
# 250 J / 1 K; `mhems paper` prints each figure's discretisation error at these grids.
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
