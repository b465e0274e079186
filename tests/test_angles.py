"""Angle wrapping: the two conventions, for numpy and torch alike."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from nuplan_te_planner.angles import principal_value, wrap_angle


def test_both_conventions_wrap_into_one_turn_and_keep_the_direction():
    angles = np.linspace(-20.0, 20.0, 401)
    for wrapped in (wrap_angle(angles), principal_value(angles)):
        assert np.all(wrapped >= -math.pi) and np.all(wrapped <= math.pi)
        np.testing.assert_allclose(np.cos(wrapped), np.cos(angles), atol=1e-9)
        np.testing.assert_allclose(np.sin(wrapped), np.sin(angles), atol=1e-9)


def test_the_conventions_at_the_edge():
    assert wrap_angle(math.pi) == math.pi  # atan2 keeps +pi ...
    assert principal_value(math.pi) == -math.pi and principal_value(-math.pi) == -math.pi  # ... nuPlan's maps it to -pi
    assert principal_value(3 * math.pi / 2) == pytest.approx(-math.pi / 2)
    assert wrap_angle(3 * math.pi / 2) == pytest.approx(-math.pi / 2)


def test_tensors_stay_tensors_with_the_same_values():
    angles = np.array([-7.0, -3.0, 0.0, 2.0, 9.5])
    for wrap in (wrap_angle, principal_value):
        out = wrap(torch.tensor(angles))
        assert isinstance(out, torch.Tensor)
        np.testing.assert_allclose(out.numpy(), wrap(angles), atol=1e-12)
