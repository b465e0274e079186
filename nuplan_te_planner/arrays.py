"""Small array helpers for the planner step's inner loops."""

from __future__ import annotations

import numpy as np


def clamp(values, low, high):
    """``np.clip(values, low, high)`` as two ufuncs (the same values; NaN stays NaN).

    On numpy 1.23, what nuPlan users run, ``np.clip`` costs about 8 us a call against 1.3 us for this, and the step's
    time loops (IDM proposals, tracker rollouts) call it hundreds of times per step.
    """
    return np.minimum(np.maximum(values, low), high)
