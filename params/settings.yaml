# Simulation settings of the paper's Table II (initial state and mode space).
# temp_initial: "ambient" | "operating" | a temperature in degC.
# hybrid-cold: the text of Sec. V says phi(0) = 3 (engine driving); Table II prints 1.
# We follow the text; change mode_initial here to follow the table.
conventional-cold: {powertrain: conventional, mode_initial: 3, rotor_energy_fraction_initial: 0.0, temp_initial: ambient}
conventional-warm: {powertrain: conventional, mode_initial: 3, rotor_energy_fraction_initial: 0.0, temp_initial: operating}
hybrid-cold: {powertrain: hybrid, mode_initial: 3, rotor_energy_fraction_initial: 0.0, temp_initial: ambient}
hybrid-warm: {powertrain: hybrid, mode_initial: 1, rotor_energy_fraction_initial: 0.5, temp_initial: operating}
