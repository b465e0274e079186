"""Scene -> GameFormer-Planner's model inputs (ego frame)."""

from nuplan_te_planner.features.gameformer import (
    FeatureBuilder,
    FeatureConfig,
    GameFormerFeatures,
    build_features,
    collate,
)
from nuplan_te_planner.features.layout import INPUT_NAMES, EgoFeature, LaneFeature, NeighborFeature, PolylineFeature

__all__ = [
    "INPUT_NAMES",
    "EgoFeature",
    "FeatureBuilder",
    "FeatureConfig",
    "GameFormerFeatures",
    "LaneFeature",
    "NeighborFeature",
    "PolylineFeature",
    "build_features",
    "collate",
]
