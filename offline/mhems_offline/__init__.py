"""mhems_offline: globally optimal, cold-start-aware EMS by deterministic dynamic programming.

Problem -> Solver -> Result:

>>> from mhems.cycles import load_cycle
>>> from mhems.params import load_plant_params
>>> from mhems.settings import get_setting
>>> from mhems_offline import DPProblem, load_dp_grids, solve
>>> prob = DPProblem(load_cycle("nedc").window(0, 60), get_setting("hybrid-cold"),
...                  load_plant_params(), load_dp_grids(), with_theta=True)
>>> res = solve(prob)
>>> res.success, round(res.fuel_g, 1) > 0
(True, True)

See docs/DP.md for the method, the policy file format and the measured figures.
"""

from mhems_offline.errors import ProblemError, SolverError
from mhems_offline.dp.problem import DPGrids, DPProblem, load_dp_grids
from mhems_offline.dp.result import DPResult
from mhems_offline.dp.solver import SOLVER_VERSION, solve

__all__ = ["DPGrids", "DPProblem", "DPResult", "ProblemError", "SOLVER_VERSION", "SolverError",
           "load_dp_grids", "solve"]
