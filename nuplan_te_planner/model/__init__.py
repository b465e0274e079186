"""GameFormer with the Trajectory Entropy gate."""

from nuplan_te_planner.model.checkpoint import load_gameformer
from nuplan_te_planner.model.gameformer import GameFormer
from nuplan_te_planner.model.gate import GateConfig, TrajectoryEntropyGate

__all__ = ["GameFormer", "GateConfig", "TrajectoryEntropyGate", "load_gameformer"]
