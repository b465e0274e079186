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

Another (``score_temperature_m``, 0 = off, GameFormer-Planner's hard target): the score cross-entropy's target is
``softmax(-(d_k - min_j d_j) / temperature)`` over the modes' mean distances ``d_k`` to the logged future (metres)
instead of the best mode alone. With the hard target the top score goes to the mode that is most often the best; a
mode that is nearly as good as the best gets no credit, so where futures split (a pedestrian who may stop at the
kerb, a car that may brake) the top score can go to a mode that is far off whenever it is not the best. A soft target
credits every mode by how close it came, and as the temperature grows the top score tends to the mode of least
expected distance: what a single forecast (the scorer's most likely mode, the "most likely" metrics) needs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import torch
import torch.nn.functional as F

from nuplan_te_planner.model.gameformer import MAX_PLAN_ACCELERATION_MPS2, MAX_PLAN_CURVATURE_PER_M

LOG_SIGMA_RANGE = (-2.0, 2.0)
SCORE_LABEL_SMOOTHING = 0.2


@dataclass(frozen=True)
class MeanParts:
    """A mean kept as its sum and its count, so that the count can be pooled over data-parallel processes before
    dividing (each process then holds its share of the global batch's mean)."""

    total: torch.Tensor
    count: torch.Tensor

    def mean(self, count: Optional[torch.Tensor] = None) -> torch.Tensor:
        """``total / count`` (this batch's own count unless a pooled one is given; a count of 0 divides by 1)."""
        return self.total / (self.count if count is None else count).clamp(min=1.0)


@dataclass(frozen=True)
class CountPool:
    """How a batch's means are normalised. One process (the default): by the batch's own counts. ``P``
    data-parallel processes, each holding a share of the global batch: ``reduce`` sums a vector of counts over the
    processes and every share is multiplied by ``P``; DDP averages the gradients over the processes, so each
    gradient is then the global batch's, whatever the shares' sizes."""

    reduce: Optional[Callable[[torch.Tensor], torch.Tensor]] = None
    processes: int = 1


#: One process: every batch normalised by its own counts.
ONE_PROCESS = CountPool()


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


def mode_distances(trajectories: torch.Tensor, truth: torch.Tensor, observed: torch.Tensor) -> torch.Tensor:
    """``(B, N, M, T, >=2)`` predictions, ``(B, N, T, >=2)`` truth, ``(B, N, T)`` mask -> ``(B, N, M)`` each mode's
    mean distance to the truth over the observed steps, metres (0 for an agent with none observed)."""
    distance = torch.linalg.norm(trajectories[..., :2] - truth[:, :, None, :, :2], dim=-1)  # (B, N, M, T)
    weight = observed[:, :, None].to(distance.dtype)
    return (distance * weight).sum(-1) / weight.sum(-1).clamp(min=1.0)


def best_modes(trajectories: torch.Tensor, truth: torch.Tensor, observed: torch.Tensor) -> torch.Tensor:
    """``(B, N, M, T, >=2)`` predictions, ``(B, N, T, >=2)`` truth, ``(B, N, T)`` mask -> ``(B, N)`` best mode index."""
    return mode_distances(trajectories, truth, observed).argmin(dim=-1)


def score_targets(distances: torch.Tensor, temperature_m: float) -> torch.Tensor:
    """``(B, N, M)`` mean distances (m) -> ``(B, N, M)`` the score cross-entropy's target distribution: one-hot on the
    best mode for ``temperature_m`` 0 (GameFormer-Planner's), else ``softmax(-(d - min d) / temperature_m)``."""
    if temperature_m < 0 or not math.isfinite(temperature_m):
        raise ValueError(f"the score temperature must be finite and >= 0 m, got {temperature_m}")
    if temperature_m == 0:
        return F.one_hot(distances.argmin(-1), distances.shape[-1]).to(distances.dtype)
    return torch.softmax(-(distances - distances.amin(-1, keepdim=True)) / temperature_m, dim=-1)


def _imitation_parts(
    trajectories: torch.Tensor,
    scores: torch.Tensor,
    truth: torch.Tensor,
    observed: torch.Tensor,
    mask_unobserved: bool,
    score_temperature_m: float = 0.0,
) -> Tuple[MeanParts, MeanParts, torch.Tensor]:
    """One level's Gaussian NLL of the best mode and the score cross-entropy (towards :func:`score_targets`) as sums
    and counts, and the best modes."""
    b, n = trajectories.shape[:2]
    if not mask_unobserved:  # GameFormer-Planner: unobserved predictions are zeroed and still averaged
        trajectories = trajectories * observed[:, :, None, :, None].to(trajectories.dtype)
    distances = mode_distances(trajectories, truth, observed)
    best = distances.argmin(dim=-1)
    chosen = trajectories[torch.arange(b)[:, None], torch.arange(n)[None, :], best]  # (B, N, T, 4)
    log_sigma = chosen[..., 2:4].clamp(*LOG_SIGMA_RANGE)
    error = (truth[..., :2] - chosen[..., :2]) / torch.exp(log_sigma)
    nll = log_sigma.sum(-1) + 0.5 * error.square().sum(-1)  # (B, N, T)
    if score_temperature_m == 0:  # the class-index form: GameFormer-Planner's call, bit for bit
        target = best
    else:
        target = score_targets(distances.detach(), score_temperature_m).permute(0, 2, 1)
    ce = F.cross_entropy(scores.permute(0, 2, 1), target, label_smoothing=SCORE_LABEL_SMOOTHING, reduction="none")
    if mask_unobserved:
        weight = observed.to(nll.dtype)
        agent_observed = observed.any(-1).to(ce.dtype)  # (B, N)
        gaussian = MeanParts((nll * weight).sum(), weight.sum())
        score = MeanParts((ce * agent_observed).sum(), agent_observed.sum())
    else:
        gaussian = MeanParts(nll.sum(), nll.new_tensor(float(nll.numel())))
        score = MeanParts((ce * truth[:, :, 0, 0].ne(0)).sum(), ce.new_tensor(float(ce.numel())))
    return gaussian, score, best


def imitation_loss(
    trajectories: torch.Tensor,
    scores: torch.Tensor,
    truth: torch.Tensor,
    observed: torch.Tensor,
    mask_unobserved: bool = True,
    score_temperature_m: float = 0.0,
) -> Tuple[torch.Tensor, torch.Tensor]:
    """One level's Gaussian NLL of the best mode plus the score cross-entropy (towards :func:`score_targets`).

    :param trajectories: ``(B, N, M, T, 4)`` (mu_x, mu_y, log_sigma_x, log_sigma_y), ego frame.
    :param scores: ``(B, N, M)`` mode logits. :param truth: ``(B, N, T, >=2)``. :param observed: ``(B, N, T)``.
    :return: the loss and the ``(B, N)`` best modes.
    """
    gaussian, score, best = _imitation_parts(
        trajectories, scores, truth, observed, mask_unobserved, score_temperature_m
    )
    return gaussian.mean() + score.mean(), best


def last_valid_step(valid: torch.Tensor) -> torch.Tensor:
    """``(B, T)`` validity -> ``(B,)`` index of each row's last valid step (0 for a row without one)."""
    steps = torch.arange(valid.shape[-1], device=valid.device)
    return (valid.bool() * (steps + 1)).amax(-1).sub(1).clamp(min=0)


def _planning_parts(
    plan: torch.Tensor, ego_future: torch.Tensor, ego_future_valid: Optional[torch.Tensor]
) -> Tuple[MeanParts, MeanParts]:
    """The plan's smooth-L1 over the logged steps and at the last logged one, as sums and counts (the whole horizon,
    GameFormer-Planner's terms exactly, when every step is logged)."""
    if ego_future_valid is None or bool(ego_future_valid.bool().all()):
        final = plan[:, -1]
        return (
            MeanParts(F.smooth_l1_loss(plan, ego_future, reduction="sum"), plan.new_tensor(float(plan.numel()))),
            MeanParts(
                F.smooth_l1_loss(final, ego_future[:, -1], reduction="sum"), plan.new_tensor(float(final.numel()))
            ),
        )
    weight = ego_future_valid.to(plan.dtype)  # (B, T)
    steps = F.smooth_l1_loss(plan, ego_future, reduction="none") * weight[..., None]
    rows = torch.arange(len(plan), device=plan.device)
    last = last_valid_step(ego_future_valid)
    has_any = weight.amax(-1)  # (B,)
    final = F.smooth_l1_loss(plan[rows, last], ego_future[rows, last], reduction="none") * has_any[:, None]
    width = plan.shape[-1]
    return (
        MeanParts(steps.sum(), weight.sum() * width),
        MeanParts(final.sum(), has_any.sum() * width),
    )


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
    pool: CountPool = ONE_PROCESS,
    ego_future_valid: Optional[torch.Tensor] = None,
    score_temperature_m: float = 0.0,
    level_weights: Optional[Sequence[float]] = None,
) -> Tuple[LossTerms, torch.Tensor]:
    """Sum over game levels of :func:`imitation_loss` (weighted by ``level_weights``) plus :func:`planning_loss`,
    plus ``control_bound_weight`` times :func:`control_bound_loss` of ``outputs["plan_controls"]``. Computed in
    float32 whatever the outputs' dtype.

    :param outputs: the decoder outputs (``level_{k}_interactions`` / ``level_{k}_scores``, ``N = 1 + neighbours``;
        ``plan_controls`` when ``control_bound_weight`` > 0).
    :param neighbor_future: ``(B, >= N - 1, T, 3)``; rows beyond the decoded neighbours are ignored.
    :param pool: how the means are normalised (:class:`CountPool`; data-parallel training pools the counts).
    :param ego_future_valid: ``(B, T)`` 1 where the ego's future is logged (recorded logs end): the steps past it
        are left out of the ego's imitation terms and the planning loss, whose final-state term takes the last
        logged step. None: every step logged (GameFormer-Planner's terms).
    :param score_temperature_m: the score targets' temperature (:func:`score_targets`; 0: the best mode alone).
    :param level_weights: one weight per game level of its imitation terms (None: 1 each, GameFormer-Planner's sum);
        ``per_level`` in the terms stays unweighted.
    :return: the loss terms and the last level's ``(B, N)`` best modes.
    """
    levels = sorted(int(k.split("_")[1]) for k in outputs if k.startswith("level_") and k.endswith("_interactions"))
    if not levels:
        raise ValueError("the outputs hold no level_{k}_interactions")
    if level_weights is not None and len(level_weights) != len(levels):
        raise ValueError(f"give one level weight per game level ({len(levels)}), got {len(level_weights)}")
    if control_bound_weight and "plan_controls" not in outputs:
        raise ValueError("control_bound_weight > 0 needs the model's raw plan_controls among the outputs")
    plan = plan.float()
    n = outputs[f"level_{levels[0]}_interactions"].shape[1]
    truth = torch.cat([ego_future[:, None], neighbor_future[:, : n - 1]], dim=1).float()  # (B, N, T, 3)
    observed = observed_mask(truth)
    # the ego's logged future is there wherever the log holds it (it may stand at its own origin: not a padding test)
    observed[:, 0] = True if ego_future_valid is None else ego_future_valid.bool()
    parts: List[MeanParts] = []
    best = None
    for k in levels:
        gaussian, score, best = _imitation_parts(
            outputs[f"level_{k}_interactions"].float(),
            outputs[f"level_{k}_scores"].float(),
            truth,
            observed,
            mask_unobserved,
            score_temperature_m,
        )
        parts += [gaussian, score]
    parts.extend(_planning_parts(plan, ego_future.float(), ego_future_valid))
    if control_bound_weight:
        excess = F.relu(control_excess(outputs["plan_controls"].float())).sum(-1)  # (B, T)
        parts.append(MeanParts(excess.sum(), excess.new_tensor(float(excess.numel()))))
    counts = torch.stack([p.count for p in parts])
    if pool.reduce is not None:
        counts = pool.reduce(counts.detach())
    means = [p.mean(c) * pool.processes for p, c in zip(parts, counts)]
    per_level = tuple(means[2 * i] + means[2 * i + 1] for i in range(len(levels)))
    if level_weights is None:
        imitation = torch.stack(per_level).sum()
    else:
        imitation = (
            torch.stack(per_level) * torch.tensor(level_weights, dtype=torch.float32, device=plan.device)
        ).sum()
    planning = means[2 * len(levels)] + means[2 * len(levels) + 1]
    total = imitation + planning
    control_bound = plan.new_zeros(())
    if control_bound_weight:
        control_bound = means[-1]
        total = total + control_bound_weight * control_bound
    return LossTerms(total, imitation, planning, per_level, control_bound), best
