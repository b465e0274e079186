"""Training GameFormer by imitation (``te-planner train``), with GameFormer-Planner's recipe as the defaults.

AdamW (lr 1e-4), batch 32, gradient norm clipped at 5, the learning rate halved after epochs 10, 12, 14, 16 and 18,
the model trained with the gate off (the TE gate is an inference-time device). Every epoch writes a plain state dict
(``epoch_<k>.pth``, loadable by :func:`~nuplan_te_planner.model.load_gameformer` and by GameFormer-Planner),
``best.pth`` (lowest validation planner ADE) and a row of ``train_log.csv``.

Metrics, on the last game level's best modes: planner ADE / FDE [m] and heading errors AHE / FHE [rad] of the plan
head against the logged ego future; predictor ADE / FDE [m] of the neighbours' best modes over their observed steps.
"""

from __future__ import annotations

import csv
import logging
import math
import os
import time
from dataclasses import asdict, dataclass, field
from typing import Dict, List, Optional, Sequence

import torch
from torch import nn

from nuplan_te_planner.angles import wrap_angle
from nuplan_te_planner.features import INPUT_NAMES
from nuplan_te_planner.model import GameFormer, load_gameformer
from nuplan_te_planner.training.loss import control_excess, gameformer_loss, observed_mask
from nuplan_te_planner.training.samples import SampleSet

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class TrainConfig:
    """Training settings (GameFormer-Planner's defaults)."""

    epochs: int = 20
    batch_size: int = 32
    learning_rate: float = 1e-4
    weight_decay: float = 0.01  # AdamW's default, as GameFormer-Planner leaves it
    grad_clip_norm: float = 5.0
    lr_milestones: Sequence[int] = (10, 12, 14, 16, 18)
    lr_gamma: float = 0.5
    seed: int = 3407
    device: str = "cpu"
    encoder_layers: int = 3
    decoder_levels: int = 2
    neighbors: int = 10
    mask_unobserved: bool = True
    control_bound_weight: float = 0.0  # weight of the penalty on plan controls beyond their clamp (0: as the original)
    zero_init_plan_output: bool = False  # fresh models: plan head's last layer zero, i.e. start at constant velocity
    max_steps_per_epoch: Optional[int] = None  # cap (smoke runs); None = the whole training set each epoch


@dataclass
class EpochLog:
    epoch: int
    learning_rate: float
    seconds: float
    train: Dict[str, float] = field(default_factory=dict)
    valid: Dict[str, float] = field(default_factory=dict)

    def row(self) -> Dict[str, float]:
        out: Dict[str, float] = {"epoch": self.epoch, "lr": self.learning_rate, "seconds": round(self.seconds, 1)}
        out.update({f"train_{k}": v for k, v in self.train.items()})
        out.update({f"valid_{k}": v for k, v in self.valid.items()})
        return out


def zero_plan_output(model: GameFormer) -> None:
    """Zero the planner head's last layer, so that its controls start at 0: constant speed along the current heading
    (a constant-velocity plan) instead of random (acceleration, curvature) sequences. The layer still learns (its
    weights get gradients at once, the layers below from the first step on)."""
    output_layer = model.planner.plan_decoder[-1]
    with torch.no_grad():
        output_layer.weight.zero_()
        output_layer.bias.zero_()


def motion_metrics(
    plan: torch.Tensor,
    last_level: torch.Tensor,
    best: torch.Tensor,
    ego_future: torch.Tensor,
    neighbor_future: torch.Tensor,
    controls: Optional[torch.Tensor] = None,
) -> Dict[str, float]:
    """Planner ADE/FDE/AHE/FHE of ``plan (B, T, 3)``; predictor ADE/FDE of the neighbours' best modes; with the raw
    ``(B, T, 2)`` plan ``controls``, ``plan_clamped``: the share of control values beyond the dynamics layer's clamp.

    Sums and counts, so that batches can be pooled: the values are totals, ``*_n`` the counts.
    """
    plan_error = torch.linalg.norm(plan[..., :2] - ego_future[..., :2], dim=-1)  # (B, T)
    heading_error = wrap_angle(plan[..., 2] - ego_future[..., 2]).abs()
    b, n = best.shape
    chosen = last_level[torch.arange(b)[:, None], torch.arange(n)[None, :], best][:, 1:, :, :2]  # (B, N-1, T, 2)
    truth = neighbor_future[:, : n - 1]
    observed = observed_mask(truth)
    error = torch.linalg.norm(chosen - truth[..., :2], dim=-1)
    final = observed[..., -1]
    out = {
        "planner_ade": float(plan_error.mean(-1).sum()),
        "planner_fde": float(plan_error[:, -1].sum()),
        "planner_ahe": float(heading_error.mean(-1).sum()),
        "planner_fhe": float(heading_error[:, -1].sum()),
        "planner_n": float(b),
        "predictor_ade": float((error * observed).sum()),
        "predictor_ade_n": float(observed.sum()),
        "predictor_fde": float((error[..., -1] * final).sum()),
        "predictor_fde_n": float(final.sum()),
    }
    if controls is not None:
        out["plan_clamped"] = float((control_excess(controls) > 0).sum())
        out["plan_clamped_n"] = float(controls.numel())
    return out


def _pool(parts: List[Dict[str, float]], losses: List[float], weights: List[int]) -> Dict[str, float]:
    total = {k: sum(p[k] for p in parts) for k in parts[0]}
    out = {"loss": sum(loss * w for loss, w in zip(losses, weights)) / max(sum(weights), 1)}
    for name in ("planner_ade", "planner_fde", "planner_ahe", "planner_fhe"):
        out[name] = total[name] / max(total["planner_n"], 1.0)
    out["predictor_ade"] = total["predictor_ade"] / max(total["predictor_ade_n"], 1.0)
    out["predictor_fde"] = total["predictor_fde"] / max(total["predictor_fde_n"], 1.0)
    if "plan_clamped" in total:
        out["plan_clamped"] = total["plan_clamped"] / max(total["plan_clamped_n"], 1.0)
    if "agent_decodes" in total:  # evaluation: agent-decodes per scene, all game levels (the gate's work)
        out["agent_decodes"] = total["agent_decodes"] / max(total["planner_n"], 1.0)
    return {k: round(v, 5) for k, v in out.items()}


def _batch(samples: SampleSet, index: torch.Tensor, device: torch.device) -> Dict[str, torch.Tensor]:
    return {k: v[index].to(device) for k, v in samples.arrays.items()}


def _step(model: GameFormer, batch: Dict[str, torch.Tensor], mask_unobserved: bool, control_bound_weight: float):
    outputs, plan = model({k: batch[k] for k in INPUT_NAMES})
    terms, best = gameformer_loss(
        outputs,
        plan,
        batch["ego_agent_future"],
        batch["neighbor_agents_future"],
        mask_unobserved,
        control_bound_weight,
    )
    last = outputs[f"level_{model.decoder.levels}_interactions"]
    return terms, plan, last, best, outputs


def evaluate(
    model: GameFormer,
    samples: SampleSet,
    batch_size: int = 32,
    mask_unobserved: bool = True,
    control_bound_weight: float = 0.0,
):
    """Loss, motion metrics and agent-decodes per scene of ``model`` (eval mode, no gradients, its gate as
    configured) over ``samples``."""
    device = next(model.parameters()).device
    was_training = model.training
    model.eval()
    parts, losses, weights = [], [], []
    with torch.no_grad():
        for start in range(0, len(samples), batch_size):
            index = torch.arange(start, min(start + batch_size, len(samples)))
            batch = _batch(samples, index, device)
            terms, plan, last, best, outputs = _step(model, batch, mask_unobserved, control_bound_weight)
            metrics = motion_metrics(
                plan,
                last,
                best,
                batch["ego_agent_future"],
                batch["neighbor_agents_future"],
                outputs["plan_controls"],
            )
            metrics["agent_decodes"] = float(outputs["agent_decodes"].sum())
            parts.append(metrics)
            losses.append(float(terms.total))
            weights.append(len(index))
    model.train(was_training)
    return _pool(parts, losses, weights)


def train(
    train_set: SampleSet,
    valid_set: Optional[SampleSet],
    out_dir: str,
    config: TrainConfig = TrainConfig(),
    init_checkpoint: Optional[str] = None,
    progress: bool = True,
) -> List[EpochLog]:
    """Train and write checkpoints and the log under ``out_dir``; returns one :class:`EpochLog` per epoch.

    :param init_checkpoint: a state dict to start from (fine-tuning); default: fresh weights from ``config.seed``.
    :raises ValueError: on an empty training set or a non-finite loss (the step's inputs are logged first).
    """
    if len(train_set) == 0:
        raise ValueError("the training set is empty")
    os.makedirs(out_dir, exist_ok=True)
    torch.manual_seed(config.seed)
    device = torch.device(config.device)
    if init_checkpoint:
        model = load_gameformer(init_checkpoint, device=device)
        if config.zero_init_plan_output:
            logger.warning("zero_init_plan_output is for fresh models: ignored when fine-tuning %s", init_checkpoint)
    else:
        model = GameFormer(config.encoder_layers, config.decoder_levels, neighbors=config.neighbors).to(device)
        if config.zero_init_plan_output:
            zero_plan_output(model)
    model.set_gate(None)
    model.train()
    optimizer = torch.optim.AdamW(model.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay)
    scheduler = torch.optim.lr_scheduler.MultiStepLR(optimizer, list(config.lr_milestones), config.lr_gamma)
    generator = torch.Generator().manual_seed(config.seed)
    steps = math.ceil(len(train_set) / config.batch_size)
    if config.max_steps_per_epoch is not None:
        steps = min(steps, config.max_steps_per_epoch)
    logs: List[EpochLog] = []
    best_ade = math.inf
    with open(os.path.join(out_dir, "train_config.txt"), "w") as f:
        f.write(f"{asdict(config)}\ntrain samples {len(train_set)}, valid samples {len(valid_set or [])}\n")
    for epoch in range(1, config.epochs + 1):
        start_time = time.perf_counter()
        order = torch.randperm(len(train_set), generator=generator)
        parts, losses, weights = [], [], []
        for step in range(steps):
            index = order[step * config.batch_size : (step + 1) * config.batch_size]
            batch = _batch(train_set, index, device)
            terms, plan, last, best, outputs = _step(model, batch, config.mask_unobserved, config.control_bound_weight)
            if not torch.isfinite(terms.total):
                raise ValueError(
                    f"non-finite loss at epoch {epoch} step {step} (samples {[train_set.names[int(i)] for i in index]})"
                )
            optimizer.zero_grad(set_to_none=True)
            terms.total.backward()
            nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip_norm)
            optimizer.step()
            with torch.no_grad():
                parts.append(
                    motion_metrics(
                        plan.detach(),
                        last.detach(),
                        best,
                        batch["ego_agent_future"],
                        batch["neighbor_agents_future"],
                        outputs["plan_controls"].detach(),
                    )
                )
            losses.append(float(terms.total.detach()))
            weights.append(len(index))
            if progress and (step + 1) % 20 == 0:
                print(f"epoch {epoch} step {step + 1}/{steps} loss {sum(losses[-20:]) / 20:.4f}", flush=True)
        log = EpochLog(epoch, optimizer.param_groups[0]["lr"], 0.0, train=_pool(parts, losses, weights))
        if valid_set is not None and len(valid_set):
            log.valid = evaluate(
                model, valid_set, config.batch_size, config.mask_unobserved, config.control_bound_weight
            )
        scheduler.step()
        log.seconds = time.perf_counter() - start_time
        logs.append(log)
        state = {k: v.detach().cpu() for k, v in model.state_dict().items()}
        torch.save(state, os.path.join(out_dir, f"epoch_{epoch}.pth"))
        ade = (log.valid or log.train)["planner_ade"]
        if ade < best_ade:
            best_ade = ade
            torch.save(state, os.path.join(out_dir, "best.pth"))
        _append_csv(os.path.join(out_dir, "train_log.csv"), log.row(), first=epoch == 1)
        if progress:
            print(f"epoch {epoch}: {log.row()}", flush=True)
    return logs


def _append_csv(path: str, row: Dict[str, float], first: bool) -> None:
    with open(path, "w" if first else "a", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(row))
        if first:
            writer.writeheader()
        writer.writerow(row)
