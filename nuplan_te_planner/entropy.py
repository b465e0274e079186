"""Trajectory Entropy (TE) of a multimodal trajectory prediction, section 3.2 of the paper.

For one agent with M modes ``p_j^t`` (t = 1..T) and confidences ``c_j`` (summing to one):

    E_P(t) = sum_{i != j} ||p_i^t - p_j^t||^2 * c_i * c_j          (eq. 5-8, ordered pairs)
    TE     = sum_t E_P(t) / N(t)                                     (eq. 9)

The normalisation ``N(t)`` is one of (section 4.4.2):

* ``"step"`` (the paper's choice, eq. 10): ``sum_j c_j * ||p_j^t - p_j^{t-1}||^2``, the expected squared distance
  travelled in one time step, with ``p_j^0`` the agent's current position. TE is then dimensionless.
* ``"displacement"``: ``sum_j c_j * ||p_j^t - p^0||``, the expected distance from the current position at step t.
* ``"final"``: ``sum_j c_j * ||p_j^T - p^0||``, the expected final displacement (the same for every t).

The last two are in metres (TE then has units of metres), as the paper writes them (not squared).

**Stationary agents.** When an agent's modes barely move, ``N(t)`` tends to 0. Every normaliser is floored at
``floor`` (
``DEFAULT_STEP_FLOOR_M ** 2`` = (0.01 m)^2 per 0.1 s step for ``"step"``, i.e. the squared step of an agent at
0.1 m/s; ``DEFAULT_STEP_FLOOR_M`` metres for the other two). So TE stays finite: a stationary agent whose modes all
coincide has TE = 0 (frozen by any positive threshold), while a stationary agent whose modes spread apart has a large
TE (it may start moving any way, so it stays active).

Shapes: ``trajectories_xy`` is ``(..., M, T, 2)`` in any frame (metres), ``current_xy`` is ``(..., 2)`` in the same
frame, ``scores`` is ``(..., M)``. The result is ``(...)``. Everything is batched torch; no loops.
"""

from __future__ import annotations

from typing import Optional

import torch

#: Normalisations accepted by :func:`trajectory_entropy`.
NORMALIZATIONS = ("step", "displacement", "final")

#: Minimum distance (metres per 0.1 s step) used to floor the normaliser, see the module docstring.
DEFAULT_STEP_FLOOR_M = 0.01


def mode_probabilities(scores: torch.Tensor, scores_are: str = "logits") -> torch.Tensor:
    """Turn mode scores ``(..., M)`` into probabilities that sum to one over the last axis.

    ``scores_are="logits"`` applies a softmax (GameFormer's decoder scores; invariant to adding a constant);
    ``"probabilities"`` renormalises non-negative confidences (invariant to scaling them by a positive constant).
    """
    if scores_are == "logits":
        return scores.softmax(dim=-1)
    if scores_are == "probabilities":
        if bool((scores < 0).any()):
            raise ValueError("mode probabilities must be non-negative; pass scores_are='logits' for raw scores")
        total = scores.sum(dim=-1, keepdim=True)
        uniform = torch.full_like(scores, 1.0 / scores.shape[-1])
        return torch.where(total > 0, scores / total.clamp_min(torch.finfo(scores.dtype).tiny), uniform)
    raise ValueError(f"scores_are must be 'logits' or 'probabilities', got {scores_are!r}")


def trajectory_entropy(
    trajectories_xy: torch.Tensor,
    scores: torch.Tensor,
    current_xy: torch.Tensor,
    *,
    scores_are: str = "logits",
    normalization: str = "step",
    agent_mask: Optional[torch.Tensor] = None,
    floor_m: float = DEFAULT_STEP_FLOOR_M,
) -> torch.Tensor:
    """Trajectory Entropy of each agent's multimodal prediction.

    :param trajectories_xy: ``(..., M, T, 2)`` predicted positions [m]; only the first two channels are read, so
        GameFormer's ``(..., M, T, 4)`` Gaussian outputs can be passed as they are.
    :param scores: ``(..., M)`` mode logits (or probabilities, see ``scores_are``).
    :param current_xy: ``(..., 2)`` each agent's current position ``p^0`` [m], same frame as the trajectories.
    :param scores_are: ``"logits"`` (softmax) or ``"probabilities"`` (renormalised).
    :param normalization: one of :data:`NORMALIZATIONS`.
    :param agent_mask: optional ``(...)`` bool, True for real agents; padding agents get TE = 0.
    :param floor_m: floor of the normaliser (see the module docstring), metres per step.
    :return: ``(...)`` TE, finite and non-negative, dtype of the trajectories.
    """
    if normalization not in NORMALIZATIONS:
        raise ValueError(f"normalization must be one of {NORMALIZATIONS}, got {normalization!r}")
    xy = trajectories_xy[..., :2]
    if xy.shape[-3] != scores.shape[-1]:
        raise ValueError(f"trajectories have {xy.shape[-3]} modes but scores have {scores.shape[-1]}")
    c = mode_probabilities(scores, scores_are).to(xy.dtype)  # (..., M)

    # E_P(t) = sum_{i != j} d_ij^2 c_i c_j. The i == j terms are zero (d_ii = 0), so summing over all pairs is exact:
    # sum_ij c_i c_j ||p_i - p_j||^2 = 2 * (sum_i c_i ||p_i||^2 - ||sum_i c_i p_i||^2)  (weighted variance identity),
    # but the direct pairwise form is kept: it is exact in floating point for coinciding modes (E_P = 0, not ~1e-7).
    diff = xy.unsqueeze(-3) - xy.unsqueeze(-4)  # (..., M, M, T, 2)
    d2 = diff.square().sum(-1)  # (..., M, M, T)
    cc = c.unsqueeze(-1) * c.unsqueeze(-2)  # (..., M, M)
    energy = (d2 * cc.unsqueeze(-1)).sum(dim=(-3, -2))  # (..., T)

    p0 = current_xy[..., None, None, :2].to(xy.dtype)  # (..., 1, 1, 2)
    if normalization == "step":
        previous = torch.cat([p0.expand(*xy.shape[:-2], 1, 2), xy[..., :-1, :]], dim=-2)
        per_mode = (xy - previous).square().sum(-1)  # (..., M, T)  l_j^t
        floor = floor_m**2
    elif normalization == "displacement":
        per_mode = (xy - p0).norm(dim=-1)  # (..., M, T)
        floor = floor_m
    else:  # final
        per_mode = (xy[..., -1:, :] - p0).norm(dim=-1).expand(*xy.shape[:-1])  # (..., M, T)
        floor = floor_m
    normaliser = (per_mode * c.unsqueeze(-1)).sum(-2).clamp_min(floor)  # (..., T)

    entropy = (energy / normaliser).sum(-1)  # finite for finite inputs; NaN inputs stay NaN (never frozen)
    if agent_mask is not None:
        entropy = torch.where(agent_mask, entropy, torch.zeros_like(entropy))
    return entropy
