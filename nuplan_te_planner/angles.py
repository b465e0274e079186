"""Angle wrapping, the one place for it. Both functions take floats, numpy arrays or torch tensors [rad].

Two conventions, each matching the nuPlan code it mirrors; they differ only at the edge of the turn:

* :func:`wrap_angle` to ``[-pi, pi]`` through ``atan2(sin, cos)`` (``pi`` stays ``pi``; at an odd multiple of pi the
  rounding of ``sin`` picks the sign): the headings of nuPlan's feature transforms
  (``convert_absolute_to_relative_poses``), hence of the model's inputs and training targets.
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


def principal_value(angle: Angle) -> Angle:
    """Angles to ``[-pi, pi)``, as nuPlan's ``principal_value``: ``(angle + pi) mod 2 pi - pi``."""
    return (angle + math.pi) % (2 * math.pi) - math.pi
