"""DP policies: the file format (:mod:`mhems.policy.format`: write, read, validate) and the
policy in memory with its nearest-grid lookup (:mod:`mhems.policy.map`). Running a policy
(the one-step lookahead on its cost-to-go, or the nearest grid point) is the ``dp-policy``
strategy's: :mod:`mhems.strategies.dp_policy`.

>>> from mhems.policy import load_policy                     # doctest: +SKIP
>>> pol = load_policy("nedc-hybrid-cold.npz", expect_cycle_sha256=cycle.sha256)
>>> pol.lookup(0, 0.0, 3, 20.0)
(3, 0.0)
"""

from mhems.errors import PolicyError
from mhems.policy.format import (FORMAT, FORMAT_VERSION, LOOKUPS, NO_CONTROL, make_metadata, max_policy_bytes,
                                 read_metadata)
from mhems.policy.map import FALLBACK_CONTROL, CostToGo, Policy, load_policy, policy_from_bytes, save_policy

__all__ = ["FALLBACK_CONTROL", "FORMAT", "FORMAT_VERSION", "LOOKUPS", "NO_CONTROL", "CostToGo", "Policy", "PolicyError",
           "load_policy", "make_metadata", "max_policy_bytes", "policy_from_bytes", "read_metadata", "save_policy"]
