"""Vehicle parameters of the ego (nuPlan's Chrysler Pacifica by default)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class VehicleParameters:
    """Ego geometry, as nuPlan's ``VehicleParameters``. The reference point is the rear axle centre.

    :param width_m: body width [m].
    :param front_length_m: rear axle to front bumper [m].
    :param rear_length_m: rear axle to rear bumper [m].
    :param wheel_base_m: rear axle to front axle [m].
    :param cog_position_from_rear_axle_m: centre of gravity ahead of the rear axle [m].
    :param height_m: height [m].
    """

    width_m: float = 1.1485 * 2.0
    front_length_m: float = 4.049
    rear_length_m: float = 1.127
    wheel_base_m: float = 3.089
    cog_position_from_rear_axle_m: float = 1.67
    height_m: float = 1.777

    @property
    def length_m(self) -> float:
        return self.front_length_m + self.rear_length_m

    @property
    def rear_axle_to_center_m(self) -> float:
        """Rear axle to the geometric centre of the box [m] (nuPlan: ``half_length - rear_length``)."""
        return self.length_m / 2.0 - self.rear_length_m

    def center_pose(self, rear_axle_pose: np.ndarray) -> np.ndarray:
        """Box-centre poses ``(..., 3)`` of rear-axle poses ``(..., 3)`` (same heading, global frame)."""
        pose = np.asarray(rear_axle_pose, dtype=np.float64)
        heading = pose[..., 2]
        d = self.rear_axle_to_center_m
        return np.stack([pose[..., 0] + d * np.cos(heading), pose[..., 1] + d * np.sin(heading), heading], axis=-1)


PACIFICA = VehicleParameters()
"""nuPlan's ``get_pacifica_parameters()``."""
