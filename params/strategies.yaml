# Parameters of the EMS strategies of the registry (mhems.strategies, docs/EMULATION.md).
# Units are in the keys; every value is assumed (a simple baseline, not from the paper).
rule-based:
  rotor_min_j: 15000.0              # flywheel driving only above this rotor energy
  rotor_target_j: 90000.0           # hybrid driving charges the rotor below this energy
  flywheel_power_max_w: 12000.0     # flywheel driving only below this wheel power
  sigma_charge: 0.3                 # power split of hybrid driving while charging [-]
  drive_efficiency: 0.8             # rotor -> wheel efficiency assumed when reserving energy for a minimum engine-off time [-]
