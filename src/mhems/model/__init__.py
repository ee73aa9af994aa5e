"""Plant model: one component per file, one ``step`` shared by the DP and the plant node."""

from mhems.model.layout import SIGNALS
from mhems.model.plant import State, step

__all__ = ["SIGNALS", "State", "step"]
