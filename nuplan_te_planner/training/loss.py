"""GameFormer's training objective: the level-k imitation loss of every game level plus the planning loss.

Per level ``k`` and agent (the ego and the decoded neighbours) the mode closest to the logged future (mean distance
over the observed steps) is the *best mode*; the loss is the negative log-likelihood of the logged positions under that
mode's axis-aligned Gaussians (log sigma clamped to [-2, 2]) plus the cross-entropy of the mode scores towards the
best mode (label smoothing 0.2). The planner head's plan gets a smooth-L1 loss on (x, y, heading) plus one more on its
final state. These are the terms and constants of GameFormer-Planner's training.

One deliberate difference: GameFormer-Planner averages the Gaussian term over every (agent, step), including agents
and steps with no logged future (their predictions are zeroed, but the log-sigma terms still count). Here unobserved
(agent, step) pairs are left out of every term (``mask_unobserved=True``, default); ``False`` reproduces the original
averaging, for comparing with checkpoints trained by GameFormer-Planner's script.

An optional addition (``control_bound_weight``, 0 = off, GameFormer-Planner's objective): the planner head's dynamics
layer clamps its (acceleration, curvature) outputs to [-5, 5] m/s^2 and [-0.5, 0.5] 1/m, and no gradient flows through
a clamped output, so an output pushed beyond its bound stays there. :func:`control_bound_loss` (the mean excess of the
raw controls beyond the bounds, each divided by its bound) pulls such outputs back to where the planning loss reaches
them; it is zero for any controls within the bounds, so it leaves the optimum of the original objective unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, Tuple

import torch
import torch.nn.functional as F

from nuplan_te_planner.model.gameformer import MAX_PLAN_ACCELERATION_MPS2, MAX_PLAN_CURVATURE_PER_M

LOG_SIGMA_RANGE = (-2.0, 2.0)
SCORE_LABEL_SMOOTHING = 0.2


@dataclass(frozen=True)
class LossTerms:
    """The total (to minimise) and its parts, each a scalar tensor."""

    total: torch.Tensor
    imitation: torch.Tensor
    planning: torch.Tensor
    per_level: Tuple[torch.Tensor, ...]
    control_bound: torch.Tensor


def observed_mask(futures: torch.Tensor) -> torch.Tensor:
    """``(..., T, 3) -> (..., T)``: a step is observed unless its x and y are both exactly 0 (the padding rule)."""
    return futures[..., :2].ne(0).any(-1)


def best_modes(trajectories: torch.Tensor, truth: torch.Tensor, observed: torch.Tensor) -> torch.Tensor:
    """``(B, N, M, T, >=2)`` predictions, ``(B, N, T, >=2)`` truth, ``(B, N, T)`` mask -> ``(B, N)`` best mode index."""
    distance = torch.linalg.norm(trajectories[..., :2] - truth[:, :, None, :, :2], dim=-1)  # (B, N, M, T)
    weight = observed[:, :, None].float()
    mean = (distance * weight).sum(-1) / weight.sum(-1).clamp(min=1.0)
    return mean.argmin(dim=-1)


def imitation_loss(
    trajectories: torch.Tensor,
    scores: torch.Tensor,
    truth: torch.Tensor,
    observed: torch.Tensor,
    mask_unobserved: bool = True,
) -> Tuple[torch.Tensor, torch.Tensor]:
    """One level's Gaussian NLL of the best mode plus the score cross-entropy.

    :param trajectories: ``(B, N, M, T, 4)`` (mu_x, mu_y, log_sigma_x, log_sigma_y), ego frame.
    :param scores: ``(B, N, M)`` mode logits. :param truth: ``(B, N, T, >=2)``. :param observed: ``(B, N, T)``.
    :return: the loss and the ``(B, N)`` best modes.
    """
    b, n = trajectories.shape[:2]
    if not mask_unobserved:  # GameFormer-Planner: unobserved predictions are zeroed and still averaged
        trajectories = trajectories * observed[:, :, None, :, None].to(trajectories.dtype)
    best = best_modes(trajectories, truth, observed)
    chosen = trajectories[torch.arange(b)[:, None], torch.arange(n)[None, :], best]  # (B, N, T, 4)
    log_sigma = chosen[..., 2:4].clamp(*LOG_SIGMA_RANGE)
    error = (truth[..., :2] - chosen[..., :2]) / torch.exp(log_sigma)
    nll = log_sigma.sum(-1) + 0.5 * error.square().sum(-1)  # (B, N, T)
    agent_observed = observed.any(-1)  # (B, N)
    ce = F.cross_entropy(scores.permute(0, 2, 1), best, label_smoothing=SCORE_LABEL_SMOOTHING, reduction="none")
    if mask_unobserved:
        weight = observed.float()
        gaussian = (nll * weight).sum() / weight.sum().clamp(min=1.0)
        score = (ce * agent_observed).sum() / agent_observed.sum().clamp(min=1)
    else:
        gaussian = nll.mean()
        score = (ce * truth[:, :, 0, 0].ne(0)).mean()
    return gaussian + score, best


def planning_loss(plan: torch.Tensor, ego_future: torch.Tensor) -> torch.Tensor:
    """Smooth-L1 of the ``(B, T, 3)`` plan against the logged ``(B, T, 3)`` ego future, plus its final state."""
    return F.smooth_l1_loss(plan, ego_future) + F.smooth_l1_loss(plan[:, -1], ego_future[:, -1])


def control_excess(controls: torch.Tensor) -> torch.Tensor:
    """Raw ``(B, T, 2)`` (acceleration [m/s^2], curvature [1/m]) controls -> ``|u| / bound - 1`` per value: positive
    where the dynamics layer clamps the value."""
    return controls.abs() / controls.new_tensor([MAX_PLAN_ACCELERATION_MPS2, MAX_PLAN_CURVATURE_PER_M]) - 1.0


def control_bound_loss(controls: torch.Tensor) -> torch.Tensor:
    """Mean excess of raw ``(B, T, 2)`` controls beyond the dynamics layer's bounds, each in units of its bound:
    ``mean(relu(|a| / a_max - 1) + relu(|kappa| / kappa_max - 1))``."""
    return F.relu(control_excess(controls)).sum(-1).mean()


def gameformer_loss(
    outputs: Dict[str, torch.Tensor],
    plan: torch.Tensor,
    ego_future: torch.Tensor,
    neighbor_future: torch.Tensor,
    mask_unobserved: bool = True,
    control_bound_weight: float = 0.0,
) -> Tuple[LossTerms, torch.Tensor]:
    """Sum over game levels of :func:`imitation_loss` plus :func:`planning_loss`, plus ``control_bound_weight`` times
    :func:`control_bound_loss` of ``outputs["plan_controls"]``.

    :param outputs: the decoder outputs (``level_{k}_interactions`` / ``level_{k}_scores``, ``N = 1 + neighbours``;
        ``plan_controls`` when ``control_bound_weight`` > 0).
    :param neighbor_future: ``(B, >= N - 1, T, 3)``; rows beyond the decoded neighbours are ignored.
    :return: the loss terms and the last level's ``(B, N)`` best modes.
    """
    levels = sorted(int(k.split("_")[1]) for k in outputs if k.startswith("level_") and k.endswith("_interactions"))
    if not levels:
        raise ValueError("the outputs hold no level_{k}_interactions")
    n = outputs[f"level_{levels[0]}_interactions"].shape[1]
    truth = torch.cat([ego_future[:, None], neighbor_future[:, : n - 1]], dim=1)  # (B, N, T, 3)
    observed = observed_mask(truth)
    observed[:, 0] = True  # the ego's logged future is always there (it may stand at its own origin)
    per_level = []
    best = None
    for k in levels:
        loss, best = imitation_loss(
            outputs[f"level_{k}_interactions"], outputs[f"level_{k}_scores"], truth, observed, mask_unobserved
        )
        per_level.append(loss)
    imitation = torch.stack(per_level).sum()
    planning = planning_loss(plan, ego_future)
    total = imitation + planning
    control_bound = plan.new_zeros(())
    if control_bound_weight:
        if "plan_controls" not in outputs:
            raise ValueError("control_bound_weight > 0 needs the model's raw plan_controls among the outputs")
        control_bound = control_bound_loss(outputs["plan_controls"])
        total = total + control_bound_weight * control_bound
    return LossTerms(total, imitation, planning, tuple(per_level), control_bound), best
