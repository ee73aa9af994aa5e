# The paper's open question (Sec. VI.B): does the cold-start penalty, and the way the
# optimal EMS uses the flywheel while the powertrain is cold, change with the flywheel's
# capacity? Results and reading: docs/SWEEPS.md.
#
#   mhems sweep sweeps/flywheel_capacity.yaml --out /tmp/sweep --workers 2 --plot --report
#
# Capacity 50..600 kJ (the paper's car: 150 kJ). flywheel.speed_max_rpm stays at
# 20 000 rpm, so the rotor inertia scales with the capacity (J = 2 E_max / w_max^2); the
# flywheel system's mass (vehicle.flywheel_system_mass_kg, 27 kg) is kept: this is the
# value of capacity alone. The energy grid follows the capacity in the 500 J step of
# params/dp.yaml, so a 600 kJ point has 4x the states of a 150 kJ one.
name: flywheel_capacity
cycles: [nedc, jc08]
settings: [hybrid-cold, hybrid-warm, hybrid-warm-empty]
define_settings:
  # A warm start with an empty, idling rotor: its difference to hybrid-cold is the thermal
  # penalty alone. Table II's hybrid-warm starts with E_max / 2 in the rotor, energy that
  # grows with the capacity and that the DP (no final-state constraint) may spend.
  hybrid-warm-empty: {powertrain: hybrid, mode_initial: 3, rotor_energy_fraction_initial: 0.0,
                      temp_initial: operating}
with_theta: [true]
params:
  flywheel.energy_max_j: {start: 50000, stop: 600000, step: 50000}
mode: product
baseline: true          # conventional-cold and -warm per cycle, solved once (no flywheel)
store_policies: false   # true keeps the 72 policies in the policy cache (+3 s of LZMA each at 600 kJ)
window_s: 300           # "first 300 s" figures: the first two ECE-15 phases of NEDC
