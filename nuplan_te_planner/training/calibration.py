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
from scipy.stats import spearmanr

from nuplan_te_planner.features import INPUT_NAMES
from nuplan_te_planner.model import GameFormer
from nuplan_te_planner.training.loss import mode_distances, observed_mask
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


def rank_correlation(a: torch.Tensor, b: torch.Tensor) -> float:
    """Spearman's rank correlation of two 1-D tensors of the same length (NaN for fewer than two values or a
    constant one)."""
    if len(a) != len(b):
        raise ValueError(f"rank_correlation needs equal lengths, got {len(a)} and {len(b)}")
    if len(a) < 2 or bool((a == a[0]).all()) or bool((b == b[0]).all()):
        return math.nan
    return float(spearmanr(a.double().numpy(), b.double().numpy())[0])  # [0]: scipy 1.9 returns a plain tuple


def per_level_statistics(model: GameFormer, samples: torch.utils.data.Dataset, batch_size: int = 32) -> List[dict]:
    """Per game level, with the gate off: the real neighbours' TE (the paper's figure 1: ``median``, ``mean``,
    ``count``); the best-of-6 ADE [m] of those with a logged future (``min_ade_m`` over their logged steps, as
    :func:`~nuplan_te_planner.training.trainer.evaluate` averages it; ``ade_count`` agents); and for every level but
    the last, ``te_cost_correlation``: Spearman's rank correlation between an agent's TE at that level and what
    freezing it there would cost, its best-of-6 ADE at that level minus the last level's. The gate freezes low TE
    first, so it is cheap where that correlation is high; near 0, TE ranks the agents no better than chance by what
    the later levels would have mended. ``model``'s own gate is left as it was."""
    original = model.gate.config
    model.eval()
    model.set_gate(replace(original, thresholds=None))
    levels = model.decoder.levels
    entropies: List[List[torch.Tensor]] = [[] for _ in range(levels + 1)]
    scored_entropies: List[List[torch.Tensor]] = [[] for _ in range(levels + 1)]
    min_ades: List[List[torch.Tensor]] = [[] for _ in range(levels + 1)]
    steps: List[torch.Tensor] = []
    device = next(model.parameters()).device
    try:
        with torch.no_grad():
            for batch in iterate_batches(samples, batch_size):
                out = model({k: batch[k].to(device) for k in INPUT_NAMES})[0]
                neighbors = out["agent_valid"][:, 1:].cpu()
                truth = batch["neighbor_agents_future"][:, : neighbors.shape[1]].float()
                observed = observed_mask(truth)
                logged = neighbors & observed.any(-1)
                steps.append(observed.sum(-1).double()[logged])
                for k in range(levels + 1):
                    entropy = out[f"level_{k}_entropy"][:, 1:].cpu().double()
                    entropies[k].append(entropy[neighbors])
                    scored_entropies[k].append(entropy[logged])
                    distances = mode_distances(out[f"level_{k}_interactions"][:, 1:].cpu().float(), truth, observed)
                    min_ades[k].append(distances.min(-1).values.double()[logged])
    finally:
        model.set_gate(original)
    last_ade, weight = torch.cat(min_ades[levels]), torch.cat(steps)
    rows = []
    for k in range(levels + 1):
        te, ade = torch.cat(entropies[k]), torch.cat(min_ades[k])
        row = {
            "median": float(te.median()) if len(te) else math.nan,
            "mean": float(te.mean()) if len(te) else math.nan,
            "count": int(len(te)),
            "min_ade_m": float((ade * weight).sum() / weight.sum()) if len(ade) else math.nan,
            "ade_count": int(len(ade)),
        }
        if k < levels:
            row["te_cost_correlation"] = rank_correlation(torch.cat(scored_entropies[k]), ade - last_ade)
        rows.append(row)
    return rows
