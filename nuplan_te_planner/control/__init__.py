"""Candidate simulation: nuPlan's LQR tracker and kinematic bicycle model, batched over candidate trajectories."""

from nuplan_te_planner.control.tracker import (
    BicycleConfig,
    EgoDynamicState,
    LQRConfig,
    Rollout,
    fit_velocity_curvature_profiles,
    simulate_tracking,
)
from nuplan_te_planner.control.vehicle import PACIFICA, VehicleParameters

__all__ = [
    "PACIFICA",
    "BicycleConfig",
    "EgoDynamicState",
    "LQRConfig",
    "Rollout",
    "VehicleParameters",
    "fit_velocity_curvature_profiles",
    "simulate_tracking",
]
