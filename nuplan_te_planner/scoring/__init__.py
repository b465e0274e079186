"""nuPlan's closed-loop metrics over simulated candidates, the PDM-style scorer, forecasts and proposals."""

from nuplan_te_planner.scoring.forecasts import (
    FORECAST_MODES,
    AgentForecasts,
    constant_velocity_forecasts,
    model_forecasts,
    present_agents,
)
from nuplan_te_planner.scoring.proposals import ProposalConfig, centerline_proposal_rows, centerline_proposals
from nuplan_te_planner.scoring.scene_map import MapConfig, MapGeometry, ReferencePath, ScoringMap, ScoringMapCache
from nuplan_te_planner.scoring.scorer import (
    METRIC_GROUPS,
    METRICS,
    MULTIPLICATIVE_METRICS,
    WEIGHTED_METRICS,
    CandidateScorer,
    CandidateScores,
    ComfortBounds,
    ScorerConfig,
)

__all__ = [
    "FORECAST_MODES",
    "METRIC_GROUPS",
    "METRICS",
    "MULTIPLICATIVE_METRICS",
    "WEIGHTED_METRICS",
    "AgentForecasts",
    "CandidateScorer",
    "CandidateScores",
    "ComfortBounds",
    "MapConfig",
    "ProposalConfig",
    "ReferencePath",
    "ScorerConfig",
    "ScoringMap",
    "ScoringMapCache",
    "MapGeometry",
    "centerline_proposal_rows",
    "centerline_proposals",
    "constant_velocity_forecasts",
    "model_forecasts",
    "present_agents",
]
