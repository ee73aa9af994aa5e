"""The studies built on the DP: the paper's Section VI (``paper``), grid convergence
(``converge``), fuel against drivability (``tradeoff``) and the generated blocks they write
into the docs (``docs_report``). Imports: ``mhems_offline.dp``, the solver, the executor.
"""
