"""Random model inputs in GameFormer-Planner's layout, with a chosen number of real (non-padding) rows.

Used by the benchmarks and the tests to exercise the model on many shapes without a dataset. Like the reference
vectors in ``../shared/reference``, the values are random: they test arithmetic and bookkeeping, not behaviour.
"""

from __future__ import annotations

from typing import Dict, Optional, Sequence

import torch


def random_inputs(
    batch: int = 1,
    neighbors: Sequence[int] = (20,),
    lanes: int = 40,
    crosswalks: int = 3,
    route_lanes: int = 5,
    seed: int = 0,
    scale_m: Optional[float] = 20.0,
) -> Dict[str, torch.Tensor]:
    """A batch of inputs; scene ``b`` has ``neighbors[b % len(neighbors)]`` real neighbours, the rest zero rows.

    Positions are spread over ``scale_m`` metres so that the scene looks like a scene to the encoders.
    """
    g = torch.Generator().manual_seed(seed)

    def rand(*shape: int) -> torch.Tensor:
        return torch.randn(*shape, generator=g)

    ego = rand(batch, 21, 7)
    agents = rand(batch, 20, 21, 11)
    agents[..., :2] *= scale_m
    for b in range(batch):
        agents[b, neighbors[b % len(neighbors)] :] = 0.0
    map_lanes = rand(batch, 40, 50, 7)
    map_lanes[..., :2] *= scale_m
    map_lanes[:, lanes:] = 0.0
    map_crosswalks = rand(batch, 5, 30, 3)
    map_crosswalks[..., :2] *= scale_m
    map_crosswalks[:, crosswalks:] = 0.0
    route = rand(batch, 10, 50, 3)
    route[..., :2] *= scale_m
    route[:, route_lanes:] = 0.0
    return {
        "ego_agent_past": ego,
        "neighbor_agents_past": agents,
        "map_lanes": map_lanes,
        "map_crosswalks": map_crosswalks,
        "route_lanes": route,
    }
