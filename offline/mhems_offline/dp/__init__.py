"""The DP core: the problem (``problem``), the solver (``solver``, its kernel; ``kernel_ref``,
the kernel before issue 25, kept for the equality tests and ``make bench``; the SDP's value
iteration runs it), its result and policy (``result``), the policy cache (``cache``) and the
comfort-constraint variants of a plant (``comfort``). Imports: ``mhems``, the executor and
``mhems_offline.errors`` only.
"""
