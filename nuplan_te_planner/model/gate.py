"""The Trajectory Entropy gate (section 3.3 of the paper).

Before every game level ``k >= 1`` the gate looks at each agent that is still active, computes the TE of its level
``k-1`` prediction and freezes it when ``TE < T^{k-1}``. A frozen agent stays frozen: its level ``k-1`` trajectories
and scores become its output at every later level, and the later levels do not decode it (the decoder gathers only the
active agents into its batch). Frozen agents remain visible to the active ones as interaction context.

Thresholds are given per level, ``[T^0, ..., T^{K-1}]`` for a decoder with ``K`` interaction levels; ``None`` switches
the gate off (every real agent is decoded at every level, which reproduces GameFormer exactly).

The ego is never frozen by default (``freeze_ego=False``): the ego's last-level modes are the planner's candidate
trajectories and the planner head reads the ego's last-level query content, so the ego must answer the other agents'
level ``K-1`` futures (the level-k game's best response). Freezing it saves 1/11 of a level's agent-decodes at the cost
of planning against stale predictions. ``freeze_ego=True`` treats the ego like any other agent, as the paper's
description of the gate literally reads.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional, Tuple

import torch

from nuplan_te_planner.entropy import DEFAULT_STEP_FLOOR_M, NORMALIZATIONS, trajectory_entropy


@dataclass(frozen=True)
class GateConfig:
    """Settings of the TE gate.

    :param thresholds: ``(T^0, ..., T^{K-1})``, or None for no gate. An agent is frozen before level k when its
        level k-1 TE is strictly below ``T^{k-1}``; use ``-inf`` (or 0, TE being non-negative) to freeze nobody
        at a level.
    :param freeze_ego: whether the ego may be frozen (see the module docstring for the default).
    :param normalization: TE normaliser, one of :data:`nuplan_te_planner.entropy.NORMALIZATIONS`.
    :param floor_m: floor of the TE normaliser [m per step].
    """

    thresholds: Optional[Tuple[float, ...]] = None
    freeze_ego: bool = False
    normalization: str = "step"
    floor_m: float = DEFAULT_STEP_FLOOR_M

    def __post_init__(self) -> None:
        if self.thresholds is not None:
            values = tuple(float(t) for t in self.thresholds)
            if any(math.isnan(t) for t in values):
                raise ValueError(f"gate thresholds must not be NaN: {self.thresholds}")
            object.__setattr__(self, "thresholds", values)
        if self.normalization not in NORMALIZATIONS:
            raise ValueError(f"normalization must be one of {NORMALIZATIONS}, got {self.normalization!r}")
        if not self.floor_m > 0:
            raise ValueError(f"floor_m must be positive, got {self.floor_m}")

    @property
    def enabled(self) -> bool:
        return self.thresholds is not None


class TrajectoryEntropyGate:
    """Holds the gate's settings for a decoder with ``levels`` interaction levels and applies them."""

    def __init__(self, levels: int, config: Optional[GateConfig] = None) -> None:
        self.levels = levels
        self.config = GateConfig()
        self.configure(config or GateConfig())

    def configure(self, config: GateConfig) -> None:
        """Replace the settings (thresholds may change between calls, e.g. per test split)."""
        if config.thresholds is not None and len(config.thresholds) != self.levels:
            raise ValueError(
                f"the gate got {len(config.thresholds)} thresholds but the decoder has {self.levels} interaction "
                f"levels: give one threshold T^0..T^{self.levels - 1} per level, or None to switch the gate off"
            )
        self.config = config

    def entropy(
        self,
        trajectories: torch.Tensor,
        scores: torch.Tensor,
        current_xy: torch.Tensor,
        agent_mask: Optional[torch.Tensor] = None,
    ) -> torch.Tensor:
        """TE ``(...)`` of ``(..., M, T, >=2)`` trajectories and ``(..., M)`` score logits (one level's ``(B, N)``
        agents, or the packed agents a level decoded); ``agent_mask`` (None: all real) gives padding 0."""
        return trajectory_entropy(
            trajectories,
            scores,
            current_xy,
            scores_are="logits",
            normalization=self.config.normalization,
            agent_mask=agent_mask,
            floor_m=self.config.floor_m,
        )

    def next_active(self, active: torch.Tensor, entropy: torch.Tensor, level: int) -> torch.Tensor:
        """Active agents ``(B, N)`` for level ``level`` (>= 1), given the TE of level ``level - 1``."""
        if not self.config.enabled:
            return active
        assert self.config.thresholds is not None
        threshold = self.config.thresholds[level - 1]
        freeze = entropy < threshold
        if not self.config.freeze_ego:
            freeze[:, 0] = False
        return active & ~freeze
