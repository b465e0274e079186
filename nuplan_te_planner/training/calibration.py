"""Threshold calibration: TE thresholds that freeze a chosen share of the agents, for a given checkpoint.

The paper's thresholds ([30, 28] and so on) belong to the GameFormer checkpoint it was tuned with: TE divides the
modes' spread by the expected step length, so its scale follows how concentrated a model's modes are (a model trained
briefly on Synth14 gives level-0 TEs in the tens of thousands). ``te-planner calibrate`` picks the thresholds
level by level from a sample set: ``T^{k-1}`` is the ``fraction[k-1]`` quantile of the level ``k-1`` TE of the
agents still active before level ``k`` (neighbours only unless the gate may freeze the ego), given the thresholds
already chosen for the earlier levels. The threshold lies halfway between the largest TE frozen and the smallest kept
(above the largest by a relative :data:`SPLIT_MARGIN` when all are frozen), not on either: a forward in another batch
(another padding trim, other summation orders) gives the same agents TEs that differ in the last bits, and a
threshold on one of them would split them by chance.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import List, Sequence, Tuple

import torch

from nuplan_te_planner.features import INPUT_NAMES
from nuplan_te_planner.model import GameFormer
from nuplan_te_planner.training.samples import iterate_batches

#: Relative margin above the largest TE when every candidate is to be frozen.
SPLIT_MARGIN = 1e-3


@dataclass(frozen=True)
class Calibration:
    """Chosen thresholds, and per level k >= 1 the share of the candidate agents frozen before it."""

    thresholds: Tuple[float, ...]
    frozen_share: Tuple[float, ...]
    candidates: Tuple[int, ...]


def _forward(model: GameFormer, samples: torch.utils.data.Dataset, batch_size: int) -> List[dict]:
    outputs = []
    device = next(model.parameters()).device
    with torch.no_grad():
        for batch in iterate_batches(samples, batch_size):
            outputs.append(model({k: batch[k].to(device) for k in INPUT_NAMES})[0])
    return outputs


def calibrate_thresholds(
    model: GameFormer, samples: torch.utils.data.Dataset, fractions: Sequence[float], batch_size: int = 32
) -> Calibration:
    """Thresholds ``(T^0, ..., T^{K-1})`` for ``model`` (its other gate settings kept) from ``samples``.

    :param fractions: per level the share in [0, 1] of the still-active candidate agents to freeze.
    :raises ValueError: on a fraction outside [0, 1], a wrong number of them, or samples without a candidate agent.
    """
    levels = model.decoder.levels
    if len(fractions) != levels:
        raise ValueError(f"give one fraction per interaction level ({levels}), got {len(fractions)}")
    if any(not 0.0 <= f <= 1.0 for f in fractions):
        raise ValueError(f"fractions must lie in [0, 1], got {tuple(fractions)}")
    original = model.gate.config
    model.eval()
    chosen: List[float] = []
    shares: List[float] = []
    counts: List[int] = []
    try:
        for k in range(1, levels + 1):
            # earlier levels use the chosen thresholds; this and later ones freeze nobody (-inf)
            trial = tuple(chosen) + (-math.inf,) * (levels - len(chosen))
            model.set_gate(replace(original, thresholds=trial))
            entropies = []
            for out in _forward(model, samples, batch_size):
                candidate = out[f"level_{k - 1}_active"].clone()
                if not original.freeze_ego:
                    candidate[:, 0] = False
                entropies.append(out[f"level_{k - 1}_entropy"][candidate])
            ordered = torch.cat(entropies).sort().values  # in the dtype the gate compares in
            if ordered.numel() == 0:
                raise ValueError(f"no agent to freeze before level {k}: the samples hold no active neighbour there")
            cut = min(max(int(round(float(fractions[k - 1]) * len(ordered))), 0), len(ordered))
            if cut == 0:
                threshold = -math.inf
            elif cut == len(ordered):  # freeze = TE < T: above the largest, by a margin
                largest = float(ordered[-1])
                threshold = largest + max(abs(largest) * SPLIT_MARGIN, 1e-12)
            else:  # halfway between the largest frozen and the smallest kept
                threshold = 0.5 * (float(ordered[cut - 1]) + float(ordered[cut]))
            chosen.append(threshold)
            shares.append(float((ordered < threshold).double().mean()))
            counts.append(int(ordered.numel()))
    finally:
        model.set_gate(original)
    return Calibration(tuple(chosen), tuple(shares), tuple(counts))


def entropy_per_level(model: GameFormer, samples: torch.utils.data.Dataset, batch_size: int = 32) -> List[dict]:
    """Per game level, the TE of the real neighbours with the gate off (the paper's figure 1): ``median``, ``mean``
    and ``count``. ``model``'s own gate is left as it was."""
    original = model.gate.config
    model.eval()
    model.set_gate(replace(original, thresholds=None))
    try:
        outputs = _forward(model, samples, batch_size)
    finally:
        model.set_gate(original)
    rows = []
    for k in range(model.decoder.levels + 1):
        values = []
        for out in outputs:
            neighbors = out["agent_valid"].clone()
            neighbors[:, 0] = False
            values.append(out[f"level_{k}_entropy"][neighbors].double())
        te = torch.cat(values)
        rows.append(
            {
                "median": float(te.median()) if len(te) else math.nan,
                "mean": float(te.mean()) if len(te) else math.nan,
                "count": int(len(te)),
            }
        )
    return rows
