"""States and demands shared by the tests of the causal strategies."""

CONTROLS = [(1, 0.0), (2, 0.0), (2, 0.25), (2, 0.5), (2, 1.0), (3, 0.0)]

#: (E_r [J], phi_pre code, theta [C], v [m/s], a [m/s2]): braking, standstill, launch, cruise, hard
#: acceleration, from an engine that runs, one that is off, and locked codes.
CASES = [(40_000.0, 3, 20.0, 8.0, -1.0), (40_000.0, 1, 45.0, 0.0, 0.0), (5_000.0, 3, 20.0, 0.0, 0.0),
         (80_000.0, 1, 80.0, 1.0, 1.0), (80_000.0, 3, 60.0, 12.0, 0.2), (1_000.0, 2, 30.0, 15.0, 0.0),
         (120_000.0, 3, 80.0, 20.0, 0.8), (60_000.0, 4, 80.0, 10.0, 0.3), (60_000.0, 6, 70.0, 10.0, -0.3),
         (150_000.0, 2, 80.0, 14.0, -0.6), (0.0, 3, 20.0, 5.0, 0.5)]
