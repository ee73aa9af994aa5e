"""Identification of the plant's thermal coefficients from rig data: reading, fitting,
overlays and synthetic rig data (``fit``) and the fit plots (``plot``). Imports: ``mhems``
and ``mhems_offline.errors`` only (no DP).
"""
