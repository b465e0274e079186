"""Angle wrapping, the one place for it. The functions take floats, numpy arrays or torch tensors [rad]
(:func:`feature_heading`: floats and numpy arrays).

Two conventions, each matching the nuPlan code it mirrors (they differ only at the edge of the turn), and a variant
of the first for the model's features:

* :func:`wrap_angle` to ``[-pi, pi]`` through ``atan2(sin, cos)`` (``pi`` stays ``pi``; at an odd multiple of pi the
  rounding of ``sin`` picks the sign): the headings of nuPlan's feature transforms
  (``convert_absolute_to_relative_poses``), hence of the training targets.
* :func:`feature_heading`: :func:`wrap_angle` with its cut moved just below ``-pi`` (to ``-pi + 1e-6``), for the
  model's ego-frame heading features: a direction straight back (an opposite lane, oncoming traffic on an
  axis-aligned map) then does not flip between ``-pi`` and ``pi`` on rounding noise (e.g. of UTM coordinates).
* :func:`principal_value` to ``[-pi, pi)`` by a modulo: nuPlan's ``principal_value`` / ``angle_diff``, used by its
  LQR tracker and metrics, hence by the tracker and scorer here.
"""

from __future__ import annotations

import math
from typing import TypeVar, Union

import numpy as np
import torch

Angle = TypeVar("Angle", float, np.ndarray, torch.Tensor)
AngleLike = Union[float, np.ndarray, torch.Tensor]


def wrap_angle(angle: Angle) -> Angle:
    """Angles to ``[-pi, pi]``, as ``atan2(sin(angle), cos(angle))`` (torch for tensors, numpy otherwise)."""
    if isinstance(angle, torch.Tensor):
        return torch.atan2(torch.sin(angle), torch.cos(angle))
    return np.arctan2(np.sin(angle), np.cos(angle))


#: Headings this close above ``-pi`` [rad] are given as their equal just above ``pi`` (see :func:`feature_heading`).
BRANCH_CUT_MARGIN_RAD = 1e-6


def feature_heading(angle: Angle) -> Angle:
    """Angles to ``[-pi + 1e-6, pi + 1e-6)``: :func:`wrap_angle`, then those within :data:`BRANCH_CUT_MARGIN_RAD`
    above ``-pi`` moved up by ``2 pi`` (numpy arrays or floats)."""
    wrapped = wrap_angle(angle)
    return np.where(wrapped < -math.pi + BRANCH_CUT_MARGIN_RAD, wrapped + 2.0 * math.pi, wrapped)


def principal_value(angle: Angle) -> Angle:
    """Angles to ``[-pi, pi)``, as nuPlan's ``principal_value``: ``(angle + pi) mod 2 pi - pi``."""
    return (angle + math.pi) % (2 * math.pi) - math.pi
