"""nuplan_te_planner: GameFormer with Trajectory Entropy gating as a nuPlan planner."""

__version__ = "0.1.0"
