"""EMS for roads the DP has not seen: SDP (``sdp``) and ECMS (``ecms``) training on the DP's
policies, training and evaluation with their caches (``train``), the leave-one-out report
(``report``), the preview study (``preview``) and the cycle files a training names
(``cycle_files``). Imports: ``mhems_offline.dp`` and the solver.
"""
