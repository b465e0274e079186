"""Small array helpers for the planner step's inner loops."""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from threadpoolctl import ThreadpoolController


def clamp(values, low, high):
    """``np.clip(values, low, high)`` as two ufuncs (the same values; NaN stays NaN).

    On numpy 1.23, what nuPlan users run, ``np.clip`` costs about 8 us a call against 1.3 us for this, and the step's
    time loops (IDM proposals, tracker rollouts) call it hundreds of times per step.
    """
    return np.minimum(np.maximum(values, low), high)


@lru_cache(maxsize=1)
def _blas_controller() -> ThreadpoolController:
    return ThreadpoolController()


def single_threaded_blas():
    """A context in which numpy's BLAS and LAPACK run on one thread (torch's threads are not touched).

    The planner step, the tracker and the operators they cache run in it: their matrices are small (candidates x
    horizon), and multi-threaded OpenBLAS both costs more there (the curvature fit's 22 batched LU solves of 80 take
    2 ms on one thread, 100-130 ms on two under numpy 1.23's OpenBLAS, what nuPlan users run) and computes other bits
    at another thread count (the pseudo-inverse of the tracker's velocity fit differed by 1e-12 between one and two
    threads, and with it the scores of the candidates), so that two processes set up differently planned apart.
    """
    return _blas_controller().limit(limits=1, user_api="blas")
