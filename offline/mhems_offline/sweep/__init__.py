"""Design-space sweeps: the YAML spec and its plan (``spec``), running the plan on Dask
(``run``), one task's solve (``task``), the resumable result table (``table``) and the
report (``report``). Imports: ``mhems_offline.dp``, the solver, the executor.
"""
