"""Training GameFormer by imitation (``te-planner train``), with GameFormer-Planner's recipe as the defaults.

AdamW (lr 1e-4), batch 32, gradient norm clipped at 5, the learning rate halved after epochs 10, 12, 14, 16 and 18
(optionally after a linear warm-up, :func:`learning_rate_at`), the model trained with the gate off (the TE gate is an
inference-time device). Every epoch writes a plain state dict (``epoch_<k>.pth``, loadable by
:func:`~nuplan_te_planner.model.load_gameformer` and by GameFormer-Planner), ``best.pth`` (lowest validation planner
ADE) and a row of ``train_log.csv``.

What a long run needs:

* any map-style dataset, read through torch's ``DataLoader`` (``workers`` processes, pinned memory on GPUs):
  :class:`~nuplan_te_planner.training.samples.SampleFiles` streams sample files, memory does not grow with them;
* the batch order of epoch ``e`` is a seeded permutation of ``(seed, e)`` (:func:`epoch_order`), so any step of any
  epoch can be found again; ``repeats`` (glob patterns on the sample names with a factor each, :func:`sample_repeats`)
  draw a source more or less often than its share of the files, e.g. a small recorded-log set beside a large
  generated one;
* ``train_state.pt``, written at every epoch end, every ``checkpoint_every_steps`` and when ``max_minutes`` is up:
  model, optimizer, schedule, gradient scaler, every process's RNG states, epoch, step and position in the epoch, the
  running sums of the epoch's metrics. ``train(..., resume=True)`` continues from it to the same weights as a run
  that never stopped;
* ``precision`` "bf16" / "fp16" (``torch.autocast``; fp16 with a gradient scaler), "auto" (bf16 where the GPU has
  it, else fp16; 32 on CPUs);
* several processes (``torchrun``, :mod:`~nuplan_te_planner.training.distributed`): DistributedDataParallel, each
  process a share of every global batch of ``batch_size``, loss means normalised by the global batch's counts (so
  the gradient is the one of a single process with the whole batch), logging, validation and files on rank 0;
* ``validate_every_steps``: the learning curve, a row of ``curve.csv`` every N steps.

Metrics, on the last game level's best modes: planner ADE / FDE [m] and heading errors AHE / FHE [rad] of the plan
head against the logged ego future; predictor ADE / FDE [m] of the neighbours' best modes over their observed steps.
"""

from __future__ import annotations

import csv
import fnmatch
import hashlib
import logging
import math
import os
import random
import signal
import threading
import time
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any, Dict, Iterator, List, Optional, Sequence, Tuple

import numpy as np
import torch
from torch import nn

from nuplan_te_planner.angles import wrap_angle
from nuplan_te_planner.features import INPUT_NAMES
from nuplan_te_planner.features.layout import AGENT_TYPE_COLUMNS, AGENT_TYPE_NAMES
from nuplan_te_planner.model import GameFormer, load_gameformer
from nuplan_te_planner.model.checkpoint import MOTION_PRIOR_KEYS, architecture_of, read_state_dict
from nuplan_te_planner.model.modules import (
    EGO_CONSTANT_VELOCITY_PRIORS,
    FUTURE_DT_S,
    MOTION_PRIORS,
    kinematic_fan_anchor,
)
from nuplan_te_planner.model.precision import TRAINING_PRECISIONS, autocast, training_autocast_dtype
from nuplan_te_planner.training.distributed import Processes
from nuplan_te_planner.training.loss import (
    ONE_PROCESS,
    CountPool,
    control_excess,
    gameformer_loss,
    last_valid_step,
    observed_mask,
)
from nuplan_te_planner.training.samples import EGO_VALID_KEY, iterate_batches, mirror_samples, sample_token_counts

logger = logging.getLogger(__name__)

#: Settings a resumed run may change (how the run is carried out, not what it computes).
RESUMABLE_CHANGES = ("epochs", "workers", "threads", "checkpoint_every_steps", "validate_every_steps", "trim_padding")
STATE_FILE = "train_state.pt"
#: A neighbour's best mode misses when its final error exceeds this [m] (the miss rate of motion forecasting).
MISS_THRESHOLD_M = 2.0
_STATE_FORMAT = 1
#: The last key of the mirror draws' seed sequence (the epoch orders use (seed, epoch) and (seed, epoch, window)).
_MIRROR_STREAM = 7919


@dataclass(frozen=True)
class TrainConfig:
    """Training settings (GameFormer-Planner's defaults)."""

    epochs: int = 20
    batch_size: int = 32  # the global batch: with P processes each takes batch_size / P samples of it
    learning_rate: float = 1e-4
    weight_decay: float = 0.01  # AdamW's default, as GameFormer-Planner leaves it
    grad_clip_norm: float = 5.0
    lr_milestones: Sequence[int] = (10, 12, 14, 16, 18)
    lr_gamma: float = 0.5
    warmup_steps: int = 0  # linear learning-rate warm-up over the first optimizer steps (0: none, as the original)
    head_lr_scale: float = 1.0  # learning-rate factor of the Gaussian heads' output layers (1: as the original)
    score_lr_scale: float = 1.0  # learning-rate factor of the mode-score heads (1: as the original)
    plan_lr_scale: float = 1.0  # learning-rate factor of the planner head (``planner.*``; 1: as the original)
    seed: int = 3407
    device: str = "cpu"
    encoder_layers: int = 3
    decoder_levels: int = 2
    neighbors: int = 10
    mask_unobserved: bool = True
    control_bound_weight: float = 0.0  # weight of the penalty on plan controls beyond their clamp (0: as the original)
    # the score cross-entropy's target: softmax(-distance / this) over the modes, metres (loss.score_targets); 0: the
    # best mode alone, as the original
    score_temperature_m: float = 0.0
    # one weight per game level (0 .. decoder_levels) of its imitation terms; (): 1 each, the original's sum
    level_loss_weights: Tuple[float, ...] = ()
    zero_init_plan_output: bool = False  # fresh models: plan head's last layer zero, i.e. start at constant velocity
    max_steps_per_epoch: Optional[int] = None  # cap (smoke runs); None = the whole training set each epoch
    precision: str = "32"  # one of TRAINING_PRECISIONS
    dropout: Optional[float] = None  # every dropout of the model set to this (None: the model's 0.1)
    workers: int = 0  # DataLoader worker processes (0: read in the training process)
    threads: Optional[int] = None  # torch intra-op threads (None: torch's default, the cores)
    checkpoint_every_steps: Optional[int] = None  # also save the training state every K steps
    validate_every_steps: Optional[int] = None  # a curve.csv row every N steps (validation set needed)
    bucket_batches: int = 0  # batches of similar-size samples, sorted within windows of this many (0: plain order)
    trim_padding: bool = True  # the model cuts each batch's trailing padding (same outputs; False: the padded model)
    # what the decoders' means are offsets from (MOTION_PRIORS); None: "none" for a fresh model, the --init
    # checkpoint's own otherwise. Another prior than the checkpoint's starts every mode at its anchor of that prior.
    motion_prior: Optional[str] = None
    # (glob, factor) pairs: samples whose name matches the glob are drawn factor times per epoch (the first matching
    # pattern counts; others once), :func:`sample_repeats`; () draws every sample once, GameFormer-Planner's epoch
    repeats: Tuple[Tuple[str, float], ...] = ()
    # (glob, probability) pairs: a drawn sample whose name matches the glob is mirrored about the ego's x axis
    # (:func:`mirror_samples`) with that probability (the first matching pattern counts; others never), seeded by
    # (seed, epoch, step) so that a resumed run mirrors the same samples; (): no augmentation, GameFormer-Planner's
    mirrors: Tuple[Tuple[str, float], ...] = ()

    def __post_init__(self) -> None:
        if self.precision not in TRAINING_PRECISIONS:
            raise ValueError(f"precision must be one of {TRAINING_PRECISIONS}, got {self.precision!r}")
        if self.batch_size < 1 or self.epochs < 1:
            raise ValueError(f"batch_size and epochs must be positive, got {self.batch_size} and {self.epochs}")
        object.__setattr__(self, "lr_milestones", tuple(int(m) for m in self.lr_milestones))
        if self.motion_prior is not None and self.motion_prior not in MOTION_PRIORS:
            raise ValueError(f"motion_prior must be one of {MOTION_PRIORS}, got {self.motion_prior!r}")
        repeats = tuple((str(pattern), float(factor)) for pattern, factor in self.repeats)  # a JSON list read back
        if any(not math.isfinite(factor) or factor < 0 for _, factor in repeats):
            raise ValueError(f"repeat factors must be finite and >= 0, got {repeats}")
        object.__setattr__(self, "repeats", repeats)
        mirrors = tuple((str(pattern), float(chance)) for pattern, chance in self.mirrors)
        if any(not 0.0 <= chance <= 1.0 for _, chance in mirrors):
            raise ValueError(f"mirror probabilities must lie in [0, 1], got {mirrors}")
        object.__setattr__(self, "mirrors", mirrors)
        if not math.isfinite(self.score_temperature_m) or self.score_temperature_m < 0:
            raise ValueError(f"score_temperature_m must be finite and >= 0, got {self.score_temperature_m}")
        weights = tuple(float(w) for w in self.level_loss_weights)
        if weights and len(weights) != self.decoder_levels + 1:
            raise ValueError(
                f"level_loss_weights needs one weight per game level ({self.decoder_levels + 1}), got {weights}"
            )
        if any(not math.isfinite(w) or w < 0 for w in weights):
            raise ValueError(f"level_loss_weights must be finite and >= 0, got {weights}")
        object.__setattr__(self, "level_loss_weights", weights)


@dataclass
class EpochLog:
    epoch: int
    learning_rate: float
    seconds: float
    train: Dict[str, float] = field(default_factory=dict)
    valid: Dict[str, float] = field(default_factory=dict)
    step: int = 0  # optimizer steps after this epoch, all epochs
    samples: int = 0  # training samples seen after this epoch, all epochs

    def row(self) -> Dict[str, float]:
        out: Dict[str, float] = {
            "epoch": self.epoch,
            "step": self.step,
            "samples": self.samples,
            "lr": self.learning_rate,
            "seconds": round(self.seconds, 1),
        }
        out.update({f"train_{k}": v for k, v in self.train.items()})
        out.update({f"valid_{k}": v for k, v in self.valid.items()})
        return out


@dataclass
class TrainResult:
    """What :func:`train` did: a log per finished epoch (earlier pieces of a resumed run included), and whether the
    run reached its last epoch (False: stopped by ``max_minutes``; resume it)."""

    logs: List[EpochLog]
    finished: bool
    step: int
    samples: int


@dataclass
class _Progress:
    """Where a run stands (saved in the training state)."""

    epoch: int = 1  # the epoch in progress
    step_in_epoch: int = 0  # its steps done
    step: int = 0  # optimizer steps, all epochs
    samples: int = 0
    best_ade: float = math.inf
    epoch_seconds: float = 0.0  # time spent in the epoch in progress, earlier pieces included
    totals: Dict[str, float] = field(default_factory=dict)  # the epoch's running metric sums (this process)


def zero_plan_output(model: GameFormer) -> None:
    """Zero the planner head's last layer, so that its controls start at 0: constant speed along the current heading
    (a constant-velocity plan) instead of random (acceleration, curvature) sequences. The layer still learns (its
    weights get gradients at once, the layers below from the first step on)."""
    output_layer = model.planner.plan_decoder[-1]
    with torch.no_grad():
        output_layer.weight.zero_()
        output_layer.bias.zero_()


def zero_trajectory_means(model: GameFormer) -> None:
    """Zero the rows of every level's Gaussian head that give the means (x, y of each step): each mode's means are
    then its anchor (:func:`~nuplan_te_planner.model.modules.trajectory_anchor`: the constant-velocity path, or the
    mode's path of the kinematic fan). The log-sigma rows, the
    scores and everything below keep their weights; the zeroed rows learn from the first step on."""
    heads = [model.decoder.initial_predictor.predictor] + [stage.decoder for stage in model.decoder.interaction_stage]
    with torch.no_grad():
        for head in heads:
            output_layer = head.gaussian[-1]
            means = output_layer.weight.new_zeros(output_layer.out_features, dtype=torch.bool)
            means.view(-1, 4)[:, :2] = True  # rows (t, 0) and (t, 1) of the (T, 4) output
            output_layer.weight[means] = 0.0
            output_layer.bias[means] = 0.0


def with_motion_prior(model: GameFormer, motion_prior: str) -> GameFormer:
    """``model`` with ``motion_prior``: itself when it has it already; otherwise a copy of its weights whose heads'
    means are zeroed (:func:`zero_trajectory_means`), so that every mode starts at its anchor of the new prior (the
    constant-velocity path, or its path of the kinematic fan). Everything else keeps its weights. Between two
    priors that both anchor the ego on its constant-velocity path (:data:`EGO_CONSTANT_VELOCITY_PRIORS`) the means
    are kept: the ego's anchor does not change, so its modes (and the planner head's input) start as the
    checkpoint's, and the neighbours' start at their new anchor plus the checkpoint's offsets (the heads are one MLP
    for every agent: zeroing them for the neighbours would zero the ego's too).

    :raises ValueError: for the way back to ``"none"`` (a prior's heads mean nothing without one).
    """
    if model.motion_prior == motion_prior:
        return model
    if motion_prior == "none":
        raise ValueError(f"a {model.motion_prior!r} checkpoint cannot be fine-tuned as {motion_prior!r}")
    converted = GameFormer(
        len(model.encoder.fusion_encoder.layers),
        model.decoder.levels,
        model.decoder.modalities,
        model.neighbors,
        motion_prior=motion_prior,
    ).to(next(model.parameters()).device)
    missing, unexpected = converted.load_state_dict(model.state_dict(), strict=False)
    old_key = MOTION_PRIOR_KEYS.get(model.motion_prior)
    if unexpected != ([old_key] if old_key else []) or missing != [MOTION_PRIOR_KEYS[motion_prior]]:
        raise ValueError(f"cannot convert the checkpoint: missing {missing}, unexpected {unexpected}")
    if not (model.motion_prior in EGO_CONSTANT_VELOCITY_PRIORS and motion_prior in EGO_CONSTANT_VELOCITY_PRIORS):
        zero_trajectory_means(converted)
    return converted


def set_dropout(model: nn.Module, p: float) -> None:
    """Every dropout of ``model`` (``nn.Dropout`` layers and the attention layers' own) set to probability ``p``."""
    for module in model.modules():
        if isinstance(module, nn.Dropout):
            module.p = p
        elif isinstance(module, nn.MultiheadAttention):
            module.dropout = p


def learning_rate_at(config: TrainConfig, epoch: int, step: int) -> float:
    """The learning rate of optimizer step ``step`` (0-based, all epochs) in ``epoch`` (1-based): the base rate,
    times ``lr_gamma`` for every milestone epoch already finished (GameFormer-Planner's MultiStepLR), times a linear
    warm-up ``(step + 1) / warmup_steps`` over the first ``warmup_steps`` steps. A function of the position alone,
    so a resumed run needs no scheduler state."""
    decays = sum(1 for milestone in config.lr_milestones if epoch > milestone)
    warmup = min(1.0, (step + 1) / config.warmup_steps) if config.warmup_steps else 1.0
    return config.learning_rate * config.lr_gamma**decays * warmup


def _generator(*key: int) -> torch.Generator:
    state = np.random.SeedSequence(list(key)).generate_state(2, dtype=np.uint32)
    return torch.Generator().manual_seed(int(state[0]) << 32 | int(state[1]))


def parameter_groups(
    model: nn.Module, head_lr_scale: float, score_lr_scale: float = 1.0, plan_lr_scale: float = 1.0
) -> List[Dict[str, Any]]:
    """AdamW's parameter groups: the output layers of the Gaussian heads (``*.gaussian.3``, which map a 256-d
    content to 80 positions of up to ~100 m) with ``lr_scale = head_lr_scale``, the mode-score heads (``*.score.*``)
    with ``score_lr_scale``, the planner head (``planner.*``: route encoder and fusion, plan decoder) with
    ``plan_lr_scale``, everything else with 1.

    Adam moves each weight by about the learning rate per step, so an output layer whose outputs must grow from
    PyTorch's initial O(0.1) to tens of metres needs many steps at GameFormer-Planner's rate; a larger rate for
    those layers alone lets them scale up sooner without speeding up the rest. Likewise the score heads, which must
    learn anew which mode is likely when a checkpoint changes its motion prior, and the planner head, which a
    fine-tune on another world's egos may have to move further than the shared encoder.
    """
    if head_lr_scale == 1.0 and score_lr_scale == 1.0 and plan_lr_scale == 1.0:  # one group, as the original's
        return [{"params": list(model.parameters()), "lr_scale": 1.0}]
    groups: Dict[float, List[nn.Parameter]] = {}
    for name, parameter in model.named_parameters():
        if name.startswith("planner."):
            scale = plan_lr_scale
        elif ".gaussian.3." in name:
            scale = head_lr_scale
        else:
            scale = score_lr_scale if ".score." in name else 1.0
        groups.setdefault(float(scale), []).append(parameter)
    rest = groups.pop(1.0, [])
    return [{"params": rest, "lr_scale": 1.0}] + [
        {"params": params, "lr_scale": scale} for scale, params in groups.items()
    ]


def pattern_groups(names: Sequence[str], patterns: Sequence[str], what: str) -> torch.Tensor:
    """Each name's group: the index of the first of ``patterns`` (:func:`fnmatch.fnmatchcase`) that it matches, or
    ``len(patterns)`` for a name that none matches.

    :raises ValueError: when a pattern matches no name (a typo would silently leave its samples alone); ``what`` names
        the patterns' option in the message.
    """
    group = torch.full((len(names),), len(patterns), dtype=torch.long)
    for index, name in enumerate(names):
        for g, pattern in enumerate(patterns):
            if fnmatch.fnmatchcase(name, pattern):
                group[index] = g
                break
    counts = torch.bincount(group, minlength=len(patterns) + 1)
    unmatched = [pattern for g, pattern in enumerate(patterns) if counts[g] == 0]
    if unmatched:
        raise ValueError(f"{what} patterns {unmatched} match no training sample (names look like {names[0]!r})")
    return group


def sample_repeats(names: Sequence[str], repeats: Sequence[Tuple[str, float]]) -> Tuple[torch.Tensor, List[float]]:
    """Each sample's repeat group under ``repeats`` ((glob, factor) pairs, matched with :func:`fnmatch.fnmatchcase`
    against the sample's name, the first matching pattern counting): the group of each sample (an index into the
    returned factors; the last group, factor 1, holds the samples that no pattern matches) and the groups' factors.

    :raises ValueError: when a pattern matches no sample (a typo would silently train on the plain mix) or when the
        factors leave no sample to draw.
    """
    factors = [float(factor) for _, factor in repeats] + [1.0]
    group = pattern_groups(names, [pattern for pattern, _ in repeats], "repeat")
    counts = torch.bincount(group, minlength=len(factors))
    if sum(round(f * int(n)) for f, n in zip(factors, counts)) == 0:
        raise ValueError(f"the repeat factors {list(repeats)} leave no training sample to draw")
    return group, factors


def epoch_draw(group: torch.Tensor, factors: Sequence[float], seed: int, epoch: int) -> torch.Tensor:
    """The samples of ``epoch`` under repeat groups (:func:`sample_repeats`), unordered: a group of n samples with
    factor r gives ``round(r * n)`` draws, every sample ``floor(r)`` times and a random subset of the group (seeded
    by ``(seed, epoch)``) for the fraction, so the epoch's length is the same in every epoch."""
    generator = _generator(seed, epoch, 0)
    draws = []
    for g, factor in enumerate(factors):
        members = torch.nonzero(group == g).flatten()
        count = round(factor * len(members))
        whole, rest = divmod(count, max(len(members), 1))
        draws += [members] * whole + [members[torch.randperm(len(members), generator=generator)[:rest]]]
    return torch.cat(draws)


def epoch_order(
    size: int,
    seed: int,
    epoch: int,
    sample_sizes: Optional[torch.Tensor] = None,
    batch_size: int = 32,
    bucket_batches: int = 0,
    draw: Optional[torch.Tensor] = None,
) -> torch.Tensor:
    """The sample order of ``epoch`` (1-based): a permutation of ``range(size)`` seeded by ``(seed, epoch)`` alone,
    or, given ``draw`` (the epoch's samples, :func:`epoch_draw`; ``size`` then is its length), of those samples.

    With ``bucket_batches`` B > 1 and ``sample_sizes`` (one number per sample, e.g. :func:`sample_token_counts`),
    batches hold samples of similar size, so that the model's padding trim cuts each batch to its own scenes: the
    permutation is cut into windows of ``B * batch_size`` samples, each window sorted by size and cut into batches,
    and the batches of a window shuffled (a partial last batch stays last).
    """
    if draw is not None and len(draw) != size:
        raise ValueError(f"size {size} is not the length of the draw ({len(draw)})")
    order = torch.randperm(size, generator=_generator(seed, epoch))
    if draw is not None:
        order = draw[order]
    if bucket_batches <= 1 or sample_sizes is None:
        return order
    window = bucket_batches * batch_size
    pieces = []
    for w, start in enumerate(range(0, size, window)):
        members = order[start : start + window]
        members = members[torch.argsort(sample_sizes[members], stable=True)]
        batches = list(torch.split(members, batch_size))
        full = len(batches) - (len(batches[-1]) < batch_size)
        shuffled = torch.randperm(full, generator=_generator(seed, epoch, w + 1)).tolist()
        pieces += [batches[i] for i in shuffled] + batches[full:]
    return torch.cat(pieces)


class EpochBatches(torch.utils.data.Sampler):
    """This process's batches of one epoch, from step ``start`` on: global batch ``s`` is
    ``order[s * batch_size : (s + 1) * batch_size]``, cut into ``world_size`` consecutive shares (this process takes
    share ``rank``). A last global batch smaller than ``world_size`` is dropped (a share would be empty)."""

    def __init__(
        self, order: torch.Tensor, batch_size: int, steps: int, start: int = 0, rank: int = 0, world_size: int = 1
    ) -> None:
        self.order, self.batch_size, self.rank, self.world_size = order, batch_size, rank, world_size
        self.stop = steps if len(order) - (steps - 1) * batch_size >= world_size else steps - 1
        self.start = min(start, self.stop)

    def global_batch(self, step: int) -> torch.Tensor:
        return self.order[step * self.batch_size : (step + 1) * self.batch_size]

    def __iter__(self) -> Iterator[List[int]]:
        for step in range(self.start, self.stop):
            share = torch.tensor_split(self.global_batch(step), self.world_size)[self.rank]
            yield share.tolist()

    def __len__(self) -> int:
        return self.stop - self.start


#: A neighbour "moves" when its last logged future position is at least this far from its current one [m].
MOVING_THRESHOLD_M = 2.0

#: What the logged ego does over its future (:func:`ego_behaviours`), for the plan head's metrics per behaviour.
EGO_BEHAVIOURS = ("speeding_up", "steady", "standing", "slowing")
#: The ego speeds up (slows) when its mean speed over the logged future exceeds (falls below) its current speed by
#: more than this [m/s]; else it is steady, or standing where both speeds are below :data:`EGO_STANDING_SPEED_MPS`.
EGO_SPEED_CHANGE_MPS = 1.0
#: An ego stands when its current speed and its mean speed over the logged future are both below this [m/s].
EGO_STANDING_SPEED_MPS = 0.5


def ego_behaviours(
    ego_current: torch.Tensor, ego_future: torch.Tensor, ego_future_valid: torch.Tensor
) -> Dict[str, torch.Tensor]:
    """Per frame, what the logged ego does (:data:`EGO_BEHAVIOURS`, disjoint masks ``(B,)``): its mean speed over
    the logged future, the length of the logged path from its current position (the ego frame's origin) over the
    logged time, against its current speed ``|v|`` of ``ego_current (B, >=5)`` (x, y, heading, vx, vy; m/s). A frame
    without a logged step is in none.

    :param ego_future: ``(B, T, >=2)`` logged positions (ego frame, m), ``ego_future_valid`` ``(B, T)`` bool.
    """
    xy = ego_future[..., :2].float()
    path = torch.cat([torch.zeros_like(xy[:, :1]), xy], dim=1)
    steps = torch.linalg.norm(path[:, 1:] - path[:, :-1], dim=-1) * ego_future_valid
    logged = ego_future_valid.sum(-1)
    mean_speed = steps.sum(-1) / (logged * FUTURE_DT_S).clamp(min=FUTURE_DT_S)
    current_speed = torch.linalg.norm(ego_current[:, 3:5].float(), dim=-1)
    change = mean_speed - current_speed
    any_logged = logged > 0
    standing = any_logged & (current_speed < EGO_STANDING_SPEED_MPS) & (mean_speed < EGO_STANDING_SPEED_MPS)
    return {
        "speeding_up": any_logged & ~standing & (change > EGO_SPEED_CHANGE_MPS),
        "steady": any_logged & ~standing & (change.abs() <= EGO_SPEED_CHANGE_MPS),
        "standing": standing,
        "slowing": any_logged & ~standing & (change < -EGO_SPEED_CHANGE_MPS),
    }


def _masked_errors(error: torch.Tensor, valid: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(..., T)`` errors and validity -> per row: the mean over valid steps, the error at the last valid step, and
    whether the row has a valid step."""
    weight = valid.to(error.dtype)
    count = weight.sum(-1)
    mean = (error * weight).sum(-1) / count.clamp(min=1.0)
    final = error.gather(-1, last_valid_step(valid)[..., None])[..., 0]
    return mean, final, count > 0


def motion_metrics(
    plan: torch.Tensor,
    last_level: torch.Tensor,
    best: torch.Tensor,
    ego_future: torch.Tensor,
    neighbor_future: torch.Tensor,
    controls: Optional[torch.Tensor] = None,
    ego_future_valid: Optional[torch.Tensor] = None,
    likely: Optional[torch.Tensor] = None,
    neighbor_current: Optional[torch.Tensor] = None,
    neighbor_types: Optional[torch.Tensor] = None,
    ego_current: Optional[torch.Tensor] = None,
) -> Dict[str, float]:
    """Planner ADE/FDE/AHE/FHE of ``plan (B, T, 3)`` and its mean error along / across the logged path
    (``planner_along_ade`` / ``planner_across_ade``: the components of the position error on the logged heading and
    its normal, absolute, m: a plan at the wrong speed errs along, one on the wrong path across); predictor ADE/FDE
    and misses of the neighbours' best modes; with the raw ``(B, T, 2)`` plan ``controls``, ``plan_clamped``: the
    share of control values beyond the dynamics layer's clamp.

    :param ego_future_valid: ``(B, T)`` where the ego's future is logged (default everywhere): the plan's errors
        are averaged over those steps, its final errors taken at the last of them.
    :param likely: ``(B, N)`` each agent's most likely mode (the highest score): ``likely_*`` metrics of it too.
    :param neighbor_current: ``(B, >= N - 1, 2)`` the neighbours' current positions: ``moving_*`` metrics of the
        neighbours whose last logged future position is at least :data:`MOVING_THRESHOLD_M` from it.
    :param neighbor_types: ``(B, >= N - 1, 3)`` the neighbours' type one-hot (vehicle, pedestrian, bicycle, the
        features' order): ``{type}_*`` metrics of each type of :data:`AGENT_TYPE_NAMES` too.
    :param ego_current: ``(B, >= 5)`` the ego's current state (x, y, heading, vx, vy; ego frame): the plan's ADE / FDE
        per logged ego behaviour too (``planner_{behaviour}_*``, :func:`ego_behaviours`).

    Sums and counts, so that batches can be pooled: the values are totals, ``*_n`` the counts.
    """
    plan, last_level = plan.float(), last_level.float()
    if ego_future_valid is None:
        ego_future_valid = torch.ones(ego_future.shape[:2], dtype=torch.bool, device=ego_future.device)
    plan_error = torch.linalg.norm(plan[..., :2] - ego_future[..., :2], dim=-1)  # (B, T)
    heading_error = wrap_angle(plan[..., 2] - ego_future[..., 2]).abs()
    plan_ade, plan_fde, planned = _masked_errors(plan_error, ego_future_valid)
    plan_ahe, plan_fhe, _ = _masked_errors(heading_error, ego_future_valid)
    # the position error split along and across the logged path: its components on the logged heading's unit
    # vector and normal at each step (speed vs path)
    logged_heading = ego_future[..., 2].float()
    offset = plan[..., :2] - ego_future[..., :2]
    along = (offset[..., 0] * torch.cos(logged_heading) + offset[..., 1] * torch.sin(logged_heading)).abs()
    across = (offset[..., 1] * torch.cos(logged_heading) - offset[..., 0] * torch.sin(logged_heading)).abs()
    plan_along, _, _ = _masked_errors(along, ego_future_valid)
    plan_across, _, _ = _masked_errors(across, ego_future_valid)
    b, n = best.shape
    truth = neighbor_future[:, : n - 1]
    observed = observed_mask(truth)
    final = observed.gather(-1, last_valid_step(observed)[..., None])[..., 0] & observed.any(-1)
    rows, agents = torch.arange(b)[:, None], torch.arange(n)[None, :]
    out = {
        "planner_ade": float((plan_ade * planned).sum()),
        "planner_fde": float((plan_fde * planned).sum()),
        "planner_ahe": float((plan_ahe * planned).sum()),
        "planner_fhe": float((plan_fhe * planned).sum()),
        "planner_along_ade": float((plan_along * planned).sum()),
        "planner_across_ade": float((plan_across * planned).sum()),
        "planner_split_n": float(planned.sum()),  # the split's own count: a run resumed from sums without it
        "planner_n": float(planned.sum()),
    }
    if ego_current is not None:
        for behaviour, member in ego_behaviours(ego_current, ego_future, ego_future_valid).items():
            frames = planned & member
            out[f"planner_{behaviour}_ade"] = float((plan_ade * frames).sum())
            out[f"planner_{behaviour}_fde"] = float((plan_fde * frames).sum())
            out[f"planner_{behaviour}_n"] = float(frames.sum())
    groups = {"": torch.ones_like(final)}
    if neighbor_current is not None:
        last_position = truth[..., :2].gather(-2, last_valid_step(observed)[..., None, None].expand(-1, -1, 1, 2))
        travel = torch.linalg.norm(last_position[:, :, 0] - neighbor_current[:, : n - 1, :2].float(), dim=-1)
        groups["moving_"] = travel >= MOVING_THRESHOLD_M
    if neighbor_types is not None:
        for column, kind in enumerate(AGENT_TYPE_NAMES):
            groups[f"{kind}_"] = neighbor_types[:, : n - 1, column] > 0.5
    modes = {"predictor_": best} if likely is None else {"predictor_": best, "predictor_likely_": likely}
    for prefix, mode in modes.items():
        chosen = last_level[rows, agents, mode][:, 1:, :, :2]  # (B, N-1, T, 2)
        error = torch.linalg.norm(chosen - truth[..., :2], dim=-1)
        fde = error.gather(-1, last_valid_step(observed)[..., None])[..., 0]
        for group, member in groups.items():
            steps = observed & member[..., None]
            ends = final & member
            name = prefix + group
            out[f"{name}ade"] = float((error * steps).sum())
            out[f"{name}ade_n"] = float(steps.sum())
            out[f"{name}fde"] = float((fde * ends).sum())
            out[f"{name}fde_n"] = float(ends.sum())
            out[f"{name}miss"] = float(((fde > MISS_THRESHOLD_M) & ends).sum())  # counted over *_fde_n
    if controls is not None:
        out["plan_clamped"] = float((control_excess(controls.float()) > 0).sum())
        out["plan_clamped_n"] = float(controls.numel())
    return out


def _add(totals: Dict[str, float], values: Dict[str, float]) -> None:
    for k, v in values.items():
        totals[k] = totals.get(k, 0.0) + v


#: The neighbour groups of :func:`motion_metrics` (best mode / most likely mode, all / moving neighbours / each type).
PREDICTOR_GROUPS = ("predictor_", "predictor_moving_", "predictor_likely_", "predictor_likely_moving_") + tuple(
    f"predictor_{likely}{kind}_" for likely in ("", "likely_") for kind in AGENT_TYPE_NAMES
)


def _pool(total: Dict[str, float]) -> Dict[str, float]:
    """Summed :func:`motion_metrics` (and ``loss`` / ``loss_n``) -> the means."""
    out = {"loss": total["loss"] / max(total["loss_n"], 1.0)} if "loss" in total else {}
    for name in ("planner_ade", "planner_fde", "planner_ahe", "planner_fhe"):
        out[name] = total[name] / max(total["planner_n"], 1.0)
    for name in ("planner_along_ade", "planner_across_ade"):
        if name in total:  # over the steps that summed it (a resumed run's saved sums may lack it)
            out[name] = total[name] / max(total["planner_split_n"], 1.0)
    for behaviour in EGO_BEHAVIOURS:
        name = f"planner_{behaviour}_"
        if f"{name}n" in total:
            out[f"{name}ade"] = total[f"{name}ade"] / max(total[f"{name}n"], 1.0)
            out[f"{name}fde"] = total[f"{name}fde"] / max(total[f"{name}n"], 1.0)
            out[f"{name}frames"] = total[f"{name}n"]
    for name in PREDICTOR_GROUPS:
        if f"{name}ade_n" not in total:
            continue
        out[f"{name}ade"] = total[f"{name}ade"] / max(total[f"{name}ade_n"], 1.0)
        out[f"{name}fde"] = total[f"{name}fde"] / max(total[f"{name}fde_n"], 1.0)
        if f"{name}miss" in total:
            out[f"{name}miss_rate"] = total[f"{name}miss"] / max(total[f"{name}fde_n"], 1.0)
        if any(name.endswith(f"_{kind}_") for kind in AGENT_TYPE_NAMES):
            out[f"{name}agents"] = total[f"{name}fde_n"]  # how many neighbours of the type (with a logged end)
    if "plan_clamped" in total:
        out["plan_clamped"] = total["plan_clamped"] / max(total["plan_clamped_n"], 1.0)
    if "agent_decodes" in total:  # evaluation: agent-decodes per scene, all game levels (the gate's work)
        out["agent_decodes"] = total["agent_decodes"] / max(total["planner_n"], 1.0)
    return {k: round(v, 5) for k, v in out.items()}


def _to_device(batch: Dict[str, torch.Tensor], device: torch.device) -> Dict[str, torch.Tensor]:
    return {k: v.to(device, non_blocking=True) for k, v in batch.items()}


def _step(
    model: nn.Module,
    levels: int,
    batch: Dict[str, torch.Tensor],
    mask_unobserved: bool,
    control_bound_weight: float,
    pool: CountPool = ONE_PROCESS,
    score_temperature_m: float = 0.0,
    level_weights: Sequence[float] = (),
):
    outputs, plan = model({k: batch[k] for k in INPUT_NAMES})
    terms, best = gameformer_loss(
        outputs,
        plan,
        batch["ego_agent_future"],
        batch["neighbor_agents_future"],
        mask_unobserved,
        control_bound_weight,
        pool,
        batch.get(EGO_VALID_KEY),
        score_temperature_m,
        tuple(level_weights) or None,
    )
    return terms, plan, outputs[f"level_{levels}_interactions"], best, outputs


def _neighbor_types(batch: Dict[str, torch.Tensor]) -> torch.Tensor:
    """``(B, N, 3)`` the neighbours' current type one-hot (vehicle, pedestrian, bicycle)."""
    return batch["neighbor_agents_past"][:, :, -1, AGENT_TYPE_COLUMNS]


def _batch_metrics(
    batch,
    plan,
    last,
    best,
    outputs,
    likely: Optional[torch.Tensor] = None,
    by_type: bool = False,
    by_behaviour: bool = False,
) -> Dict[str, float]:
    return motion_metrics(
        plan.detach(),
        last.detach(),
        best,
        batch["ego_agent_future"],
        batch["neighbor_agents_future"],
        outputs["plan_controls"].detach(),
        ego_future_valid=batch.get(EGO_VALID_KEY),
        likely=likely,
        neighbor_current=batch["neighbor_agents_past"][:, :, -1, :2],
        neighbor_types=_neighbor_types(batch) if by_type else None,
        ego_current=batch["ego_agent_past"][:, -1] if by_behaviour else None,
    )


def evaluate(
    model: GameFormer,
    samples: torch.utils.data.Dataset,
    batch_size: int = 32,
    mask_unobserved: bool = True,
    control_bound_weight: float = 0.0,
    workers: int = 0,
    score_temperature_m: float = 0.0,
    by_type: bool = False,
    by_behaviour: bool = False,
    level_weights: Sequence[float] = (),
) -> Dict[str, float]:
    """Loss (``level_weights``: :func:`~.loss.gameformer_loss`'s), motion metrics and agent-decodes per scene of
    ``model`` (eval mode, no gradients, its gate as configured) over ``samples`` (any dataset of sample dicts:
    :class:`SampleSet`, :class:`SampleFiles`); with ``by_type`` the neighbours' metrics per agent type too
    (:data:`AGENT_TYPE_NAMES`), with ``by_behaviour`` the plan's per logged ego behaviour (:data:`EGO_BEHAVIOURS`)."""
    device = next(model.parameters()).device
    was_training = model.training
    model.eval()
    totals: Dict[str, float] = {}
    with torch.no_grad():
        for batch in iterate_batches(samples, batch_size, workers, pin_memory=device.type == "cuda"):
            batch = _to_device(batch, device)
            terms, plan, last, best, outputs = _step(
                model,
                model.decoder.levels,
                batch,
                mask_unobserved,
                control_bound_weight,
                score_temperature_m=score_temperature_m,
                level_weights=level_weights,
            )
            likely = outputs[f"level_{model.decoder.levels}_scores"].argmax(-1)
            metrics = _batch_metrics(batch, plan, last, best, outputs, likely, by_type, by_behaviour)
            metrics["agent_decodes"] = float(outputs["agent_decodes"].sum())
            n = len(batch["ego_agent_future"])
            metrics.update(loss=float(terms.total) * n, loss_n=float(n))
            _add(totals, metrics)
    model.train(was_training)
    return _pool(totals)


#: The fixed fan of :func:`kinematic_fan_paths`: the current velocity scaled by these factors ...
FAN_SPEED_SCALES = (1.0, 0.6, 0.0, 1.25)
#: ... and the current speed turning at these yaw rates [rad/s].
FAN_YAW_RATES_RAD_S = (0.08, -0.08)


def kinematic_fan_paths(current: torch.Tensor, times_s: torch.Tensor) -> torch.Tensor:
    """Six kinematic modes of agents at ``current`` ``(..., >=5)`` (x, y, heading, vx, vy; ego frame): the current
    velocity scaled by :data:`FAN_SPEED_SCALES` and the current speed on arcs of :data:`FAN_YAW_RATES_RAD_S`, from
    the direction of travel. No learning: the yardstick a learned multimodal forecast has to beat.

    :return: ``(..., 6, T, 2)`` positions at ``times_s`` ``(T,)``.
    """
    xy, velocity = current[..., None, None, :2], current[..., None, None, 3:5]
    t = times_s[:, None]
    straight = [xy + scale * velocity * t for scale in FAN_SPEED_SCALES]
    speed = torch.linalg.norm(current[..., 3:5], dim=-1)[..., None, None]  # (..., 1, 1)
    direction = torch.atan2(current[..., 4], current[..., 3])[..., None, None]
    turns = []
    for rate in FAN_YAW_RATES_RAD_S:
        angle = direction + rate * t
        dx = speed / rate * (torch.sin(angle) - torch.sin(direction))
        dy = -speed / rate * (torch.cos(angle) - torch.cos(direction))
        turns.append(xy + torch.cat([dx, dy], dim=-1)[..., None, :, :])
    return torch.cat(straight + turns, dim=-3)


#: The fixed fans :func:`constant_velocity_metrics` can give the neighbours: the yardstick
#: (:func:`kinematic_fan_paths`) and the paths of the ``"kinematic_fan"`` motion prior
#: (:func:`~nuplan_te_planner.model.modules.kinematic_fan_anchor`).
FIXED_FANS = ("speed_scaled", "kinematic_fan")


def constant_velocity_metrics(
    samples: torch.utils.data.Dataset,
    batch_size: int = 256,
    fan: Optional[str] = None,
    by_type: bool = False,
    by_behaviour: bool = False,
) -> Dict[str, float]:
    """:func:`evaluate`'s motion metrics of the constant-velocity baseline on ``samples``: every agent keeps its
    current velocity (ego frame) for 8 s, the ego along its current heading; one mode each. ``fan`` (one of
    :data:`FIXED_FANS`): the neighbours get that fan's six modes instead (best of six; the most likely is mode 0).
    ``by_type``: the neighbours' metrics per agent type too (:data:`AGENT_TYPE_NAMES`); ``by_behaviour``: the
    plan's per logged ego behaviour (:data:`EGO_BEHAVIOURS`)."""
    if fan is not None and fan not in FIXED_FANS:
        raise ValueError(f"fan must be one of {FIXED_FANS} or None, not {fan!r}")
    totals: Dict[str, float] = {}
    t = torch.arange(1, 81, dtype=torch.float32) * 0.1  # s
    for batch in iterate_batches(samples, batch_size):
        ego, neighbors = batch["ego_agent_past"][:, -1], batch["neighbor_agents_past"][:, :, -1]
        n = batch["neighbor_agents_future"].shape[1]
        plan = torch.zeros(len(ego), 80, 3)
        plan[..., 0], plan[..., 1] = ego[:, None, 3] * t, ego[:, None, 4] * t  # body frame = ego frame now
        agents = torch.zeros(len(ego), 1 + n, 6 if fan else 1, 80, 2)
        if fan == "speed_scaled":
            agents[:, 1:] = kinematic_fan_paths(neighbors[:, :n], t)
        elif fan == "kinematic_fan":
            agents[:, 1:] = kinematic_fan_anchor(neighbors[:, :n, :5], t)
        else:
            agents[:, 1:, 0] = neighbors[:, :n, None, :2] + neighbors[:, :n, None, 3:5] * t[:, None]
        truth = batch["neighbor_agents_future"][:, :n]
        if fan:  # the best of the modes, as the model's (mean distance over the observed steps)
            observed = observed_mask(truth)
            distance = torch.linalg.norm(agents[:, 1:] - truth[:, :, None, :, :2], dim=-1)  # (B, n, 6, T)
            weight = observed[:, :, None].float()
            best_neighbors = ((distance * weight).sum(-1) / weight.sum(-1).clamp(min=1.0)).argmin(-1)
            best = torch.cat([torch.zeros(len(ego), 1, dtype=torch.long), best_neighbors], dim=1)
        else:
            best = torch.zeros(len(ego), 1 + n, dtype=torch.long)
        metrics = motion_metrics(
            plan,
            agents,
            best,
            batch["ego_agent_future"],
            batch["neighbor_agents_future"],
            ego_future_valid=batch.get(EGO_VALID_KEY),
            likely=torch.zeros_like(best),
            neighbor_current=neighbors[:, :, :2],
            neighbor_types=_neighbor_types(batch) if by_type else None,
            ego_current=ego if by_behaviour else None,
        )
        _add(totals, metrics)
    return _pool(totals)


def _grad_scaler(device: torch.device, enabled: bool):
    if hasattr(torch, "amp") and hasattr(torch.amp, "GradScaler"):
        return torch.amp.GradScaler(device.type, enabled=enabled)
    return torch.cuda.amp.GradScaler(enabled=enabled and device.type == "cuda")  # torch < 2.3


def _rng_state(device: torch.device) -> Dict[str, Any]:
    state = {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}
    if device.type == "cuda":
        state["cuda"] = torch.cuda.get_rng_state(device)
    return state


def _set_rng_state(state: Dict[str, Any], device: torch.device) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])
    if "cuda" in state and device.type == "cuda":
        torch.cuda.set_rng_state(state["cuda"], device)


def _dataset_digest(dataset: torch.utils.data.Dataset) -> str:
    names = getattr(dataset, "names", None)
    text = "\n".join(names) if names is not None else str(len(dataset))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


class _StopSignal:
    """SIGTERM / SIGINT during training (a cluster's pre-emption, Ctrl-C): finish the step, save the training state,
    return (resumable). Only the main thread can take signals; elsewhere nothing is installed."""

    def __init__(self) -> None:
        self.received = False
        self._previous: Dict[int, Any] = {}

    def _handle(self, signum, frame) -> None:
        if self.received:  # a second signal: do as before
            previous = self._previous.get(signum)
            if callable(previous):
                previous(signum, frame)
            raise KeyboardInterrupt
        logger.warning("signal %d: stopping after this step with the training state saved", signum)
        self.received = True

    def __enter__(self) -> _StopSignal:
        if threading.current_thread() is threading.main_thread():
            for signum in (signal.SIGTERM, signal.SIGINT):
                self._previous[signum] = signal.signal(signum, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        for signum, previous in self._previous.items():
            signal.signal(signum, previous)


def _sample_sizes(
    dataset: torch.utils.data.Dataset, digest: str, out_dir: str, workers: int, write: bool = True
) -> torch.Tensor:
    """:func:`sample_token_counts` of the training set, kept in the run directory (a resumed piece reads them).

    :param write: whether this process keeps them (the main one; every process computes the same sizes).
    """
    path = os.path.join(out_dir, "sample_sizes.pt")
    if os.path.isfile(path):
        saved = torch.load(path, weights_only=True)
        if saved["digest"] == digest:
            return saved["sizes"]
    sizes = sample_token_counts(dataset, workers)
    if write:
        _save_atomic({"digest": digest, "sizes": sizes}, path)
    return sizes


def _save_atomic(obj: Any, path: str) -> None:
    """``torch.save`` to a temporary name of this process, then renamed: readers never see a partial file, and two
    processes saving the same path never rename each other's file away."""
    partial = f"{path}.{os.getpid()}.partial"
    torch.save(obj, partial)
    os.replace(partial, path)


def _check_resumable(saved: Dict[str, Any], config: TrainConfig, digest: str, path: str) -> None:
    old = TrainConfig(**saved["config"])
    changed = [f.name for f in fields(TrainConfig) if getattr(old, f.name) != getattr(config, f.name)]
    refused = [name for name in changed if name not in RESUMABLE_CHANGES]
    if "lr_milestones" in refused:  # a new schedule for the epochs to come is fine; the steps taken keep theirs
        progress = saved["progress"]
        reached = int(progress["epoch"]) - (int(progress["step_in_epoch"]) == 0)  # epochs with steps taken
        if all(learning_rate_at(old, e, 10**9) == learning_rate_at(config, e, 10**9) for e in range(1, reached + 1)):
            refused.remove("lr_milestones")
    if refused:
        settings = ", ".join(f"{n}={getattr(old, n)!r}" for n in refused)
        allowed = ", ".join(RESUMABLE_CHANGES)
        raise ValueError(f"{path}: the run was started with {settings}; a resumed run may change only {allowed}")
    if saved["train_digest"] != digest:
        raise ValueError(f"{path}: the training set is not the one the run was started with")


class Trainer:
    """One training run, as its steps: :meth:`set_up` (a fresh model, a fine-tuned one or a resumed run), then
    :meth:`run_epochs`, which takes an epoch at a time (:meth:`train_epoch`: :meth:`train_step` per batch, a
    :meth:`record_curve` every ``validate_every_steps``, :meth:`save_state` every ``checkpoint_every_steps`` and at a
    stop) and closes each (:meth:`end_epoch`: its pooled metrics, :meth:`validate`, its state dicts and log row).

    :func:`train` builds one inside the processes' setup and the stop signal; use that.
    """

    def __init__(
        self,
        train_set: torch.utils.data.Dataset,
        valid_set: Optional[torch.utils.data.Dataset],
        out_dir: str,
        config: TrainConfig,
        processes: Processes,
        progress: bool,
        started: float,
    ) -> None:
        self.train_set, self.valid_set, self.out_dir, self.config = train_set, valid_set, out_dir, config
        self.processes, self.started = processes, started
        self.device = processes.device(config.device)
        self.main_process = processes.is_main
        self.progress = progress and self.main_process
        self.state_path = os.path.join(out_dir, STATE_FILE)
        self.digest = _dataset_digest(train_set)
        self.run = _Progress()  # where the run stands (saved in the training state)
        self.logs: List[EpochLog] = []
        self.steps_this_call = 0

    # ---------------------------------------------------------------------------------------------- set up / resume
    def set_up(self, init_checkpoint: Optional[str], resume: bool) -> None:
        """The model, the optimizer and the run's files; a resumed run's state (:meth:`_resume`)."""
        config, processes = self.config, self.processes
        if len(self.train_set) < processes.world_size:
            raise ValueError(
                f"{len(self.train_set)} training samples cannot be shared by {processes.world_size} processes"
            )
        if config.batch_size % processes.world_size:
            raise ValueError(
                f"batch_size {config.batch_size} is not a multiple of the {processes.world_size} processes"
            )
        if config.threads:
            torch.set_num_threads(config.threads)
        os.makedirs(self.out_dir, exist_ok=True)
        torch.manual_seed(config.seed)
        model = self._initial_model(init_checkpoint, resume)
        if processes.distributed:  # the same initial weights everywhere, then each process its own dropout stream
            torch.manual_seed(config.seed * 1000 + processes.rank + 1)
        if config.dropout is not None:
            set_dropout(model, config.dropout)
        model.trim_padding = config.trim_padding
        model.set_gate(None)
        model.train()
        self.raw_model = model
        self.optimizer = torch.optim.AdamW(
            parameter_groups(model, config.head_lr_scale, config.score_lr_scale, config.plan_lr_scale),
            lr=config.learning_rate,
            weight_decay=config.weight_decay,
        )
        self.dtype = training_autocast_dtype(config.precision, self.device)
        self.scaler = _grad_scaler(self.device, self.dtype == torch.float16)
        if resume:
            self._resume()
        elif self.main_process:
            self._start_files()
        self.model = model
        if processes.distributed:
            self.model = nn.parallel.DistributedDataParallel(
                model,
                device_ids=[self.device.index] if self.device.type == "cuda" else None,
                find_unused_parameters=True,  # a batch without neighbours leaves the agent LSTM unused
                broadcast_buffers=False,  # the model's buffers are constants
            )
        self.pool = CountPool(processes.sum, processes.world_size) if processes.distributed else ONE_PROCESS
        self.repeat_groups: Optional[Tuple[torch.Tensor, List[float]]] = None
        self.epoch_length = len(self.train_set)
        if config.repeats:
            names = getattr(self.train_set, "names", None)
            if names is None:
                raise ValueError("repeats need a training set with sample names (SampleFiles, SampleSet)")
            group, factors = sample_repeats(names, config.repeats)
            self.repeat_groups = group, factors
            self.epoch_length = len(epoch_draw(group, factors, config.seed, 1))
            if self.progress:
                counts = torch.bincount(group, minlength=len(factors)).tolist()
                labels = [pattern for pattern, _ in config.repeats] + ["others"]
                print(
                    "samples drawn per epoch: "
                    + ", ".join(f"{label} {n} x {f:g}" for label, n, f in zip(labels, counts, factors))
                    + f" = {self.epoch_length}",
                    flush=True,
                )
        self.mirror_chance: Optional[torch.Tensor] = None  # each training sample's mirror probability
        if config.mirrors:
            names = getattr(self.train_set, "names", None)
            if names is None:
                raise ValueError("mirrors need a training set with sample names (SampleFiles, SampleSet)")
            group = pattern_groups(names, [pattern for pattern, _ in config.mirrors], "mirror")
            self.mirror_chance = torch.tensor([chance for _, chance in config.mirrors] + [0.0])[group]
        self.steps_per_epoch = math.ceil(self.epoch_length / config.batch_size)
        if config.max_steps_per_epoch is not None:
            self.steps_per_epoch = min(self.steps_per_epoch, config.max_steps_per_epoch)
        self.sample_sizes = (
            _sample_sizes(self.train_set, self.digest, self.out_dir, config.workers, write=self.main_process)
            if config.bucket_batches > 1
            else None
        )

    def _initial_model(self, init_checkpoint: Optional[str], resume: bool) -> GameFormer:
        """The checkpoint to fine-tune (in the run's motion prior), else fresh weights from the seed."""
        config = self.config
        if init_checkpoint and not resume:
            model = load_gameformer(init_checkpoint, device=self.device)
            if config.motion_prior != model.motion_prior:  # resolved by train(): never None here
                logger.warning(
                    "fine-tuning %s (motion prior %r) with motion prior %r: every mode starts at that path",
                    init_checkpoint,
                    model.motion_prior,
                    config.motion_prior,
                )
                model = with_motion_prior(model, config.motion_prior)
            if config.zero_init_plan_output:
                logger.warning(
                    "zero_init_plan_output is for fresh models: ignored when fine-tuning %s", init_checkpoint
                )
            return model
        model = GameFormer(
            config.encoder_layers, config.decoder_levels, neighbors=config.neighbors, motion_prior=config.motion_prior
        ).to(self.device)
        if not resume:
            if config.zero_init_plan_output:
                zero_plan_output(model)
            if model.motion_prior != "none":
                zero_trajectory_means(model)
        return model

    def _resume(self) -> None:
        """Weights, optimizer, scaler, position, this process's RNG streams and running sums from the saved state."""
        if not os.path.isfile(self.state_path):
            raise FileNotFoundError(f"no training state to resume in {self.out_dir!r} (expected {STATE_FILE})")
        saved = torch.load(self.state_path, map_location=self.device, weights_only=False)
        _check_resumable(saved, self.config, self.digest, self.state_path)
        self.raw_model.load_state_dict(saved["model"])
        scales = [group["lr_scale"] for group in self.optimizer.param_groups]
        self.optimizer.load_state_dict(saved["optimizer"])
        for group, scale in zip(self.optimizer.param_groups, scales):  # the groups' factors come from the config
            group["lr_scale"] = scale
        self.scaler.load_state_dict(saved["scaler"])
        self.run = _Progress(**saved["progress"])
        world = self.processes.world_size
        if self.processes.rank < len(saved["processes"]) and len(saved["processes"]) == world:
            own = saved["processes"][self.processes.rank]
            _set_rng_state(own["rng"], self.device)
            self.run.totals = own["totals"]
        else:
            logger.warning(
                "resumed with %d processes, saved with %d: RNG streams start anew", world, len(saved["processes"])
            )
            self.run.totals = {}
        self.logs = [EpochLog(**log) for log in saved["logs"]]
        run = self.run
        if self.progress:
            print(
                f"resumed {self.out_dir} at epoch {run.epoch} step {run.step_in_epoch} ({run.step} steps)", flush=True
            )
        if self.main_process:  # rows a hard stop wrote after the saved state would come again
            _keep_rows(os.path.join(self.out_dir, "curve.csv"), lambda row: int(row["step"]) <= run.step)
            _keep_rows(os.path.join(self.out_dir, "train_log.csv"), lambda row: int(row["epoch"]) < run.epoch)

    def _start_files(self) -> None:
        """A new run: the logs of an earlier run in the directory removed, the settings written."""
        for name in ("curve.csv", "train_log.csv"):
            if os.path.isfile(os.path.join(self.out_dir, name)):
                os.remove(os.path.join(self.out_dir, name))
        with open(os.path.join(self.out_dir, "train_config.txt"), "w") as f:
            f.write(
                f"{asdict(self.config)}\ntrain samples {len(self.train_set)}, "
                f"valid samples {len(self.valid_set or [])}\nprocesses {self.processes.world_size}\n"
            )

    # ------------------------------------------------------------------------------------------------------ the run
    def run_epochs(self, should_stop) -> TrainResult:
        """Epochs up to the last; ``should_stop()`` is asked after every step (True: state saved, result returned
        with ``finished`` False)."""
        while self.run.epoch <= self.config.epochs:
            if not self.train_epoch(should_stop):
                return TrainResult(self.logs, False, self.run.step, self.run.samples)
            self.end_epoch()
        return TrainResult(self.logs, True, self.run.step, self.run.samples)

    def epoch_batches(self) -> EpochBatches:
        """This process's batches of the epoch in progress, from the step it stands at."""
        config, run = self.config, self.run
        draw = None if self.repeat_groups is None else epoch_draw(*self.repeat_groups, config.seed, run.epoch)
        order = epoch_order(
            self.epoch_length,
            config.seed,
            run.epoch,
            self.sample_sizes,
            config.batch_size,
            config.bucket_batches,
            draw,
        )
        return EpochBatches(
            order,
            config.batch_size,
            self.steps_per_epoch,
            run.step_in_epoch,
            self.processes.rank,
            self.processes.world_size,
        )

    def train_epoch(self, should_stop) -> bool:
        """The rest of the epoch in progress, a :meth:`train_step` per batch; False when stopped on the way."""
        config, run = self.config, self.run
        epoch_start = time.perf_counter() - run.epoch_seconds
        sampler = self.epoch_batches()
        loader = torch.utils.data.DataLoader(
            self.train_set,
            batch_sampler=sampler,
            num_workers=config.workers,
            pin_memory=self.device.type == "cuda",
            generator=torch.Generator().manual_seed(config.seed),  # leaves the global RNG (dropout) alone
        )
        recent: List[float] = []
        piece_start = time.perf_counter()
        for batch in loader:
            recent.append(self.train_step(batch, sampler))
            if self.progress and run.step_in_epoch % 20 == 0:
                rate = len(recent) * config.batch_size / max(time.perf_counter() - piece_start, 1e-9)
                print(
                    f"epoch {run.epoch} step {run.step_in_epoch}/{sampler.stop} loss "
                    f"{sum(recent[-20:]) / len(recent[-20:]):.4f} ({rate:.1f} samples/s)",
                    flush=True,
                )
            if (
                config.validate_every_steps
                and self.valid_set is not None
                and run.step % config.validate_every_steps == 0
            ):
                self.record_curve()
            self.steps_this_call += 1
            stop = should_stop()
            if self.processes.distributed:  # every process stops at the same step
                stop = self.processes.any(stop, self.device)
            if stop or (config.checkpoint_every_steps and run.step % config.checkpoint_every_steps == 0):
                run.epoch_seconds = time.perf_counter() - epoch_start
                self.save_state()
            if stop:
                if self.progress:
                    print(
                        f"stopped after {self.steps_this_call} steps at epoch {run.epoch} step {run.step_in_epoch} "
                        f"({run.step} steps); continue with --resume {self.out_dir}",
                        flush=True,
                    )
                return False
        run.epoch_seconds = time.perf_counter() - epoch_start
        return True

    def train_step(self, batch: Dict[str, torch.Tensor], sampler: EpochBatches) -> float:
        """One optimizer step on this process's share of the global batch; returns its loss."""
        config, run = self.config, self.run
        step = run.step_in_epoch
        global_size = len(sampler.global_batch(step))
        if self.mirror_chance is not None:
            batch = mirror_samples(batch, self.mirror_flags(run.epoch, step, sampler.global_batch(step)))
        batch = _to_device(batch, self.device)
        with autocast(self.dtype, self.device):
            terms, plan, last, best, outputs = _step(
                self.model,
                self.raw_model.decoder.levels,
                batch,
                config.mask_unobserved,
                config.control_bound_weight,
                self.pool,
                config.score_temperature_m,
                config.level_loss_weights,
            )
        if not torch.isfinite(terms.total) and self.dtype != torch.float16:  # fp16: the scaler skips such steps
            names = getattr(self.train_set, "names", None)
            index = sampler.global_batch(step).tolist()
            raise ValueError(
                f"non-finite loss at epoch {run.epoch} step {step} "
                f"(samples {[names[i] for i in index] if names is not None else index})"
            )
        for group in self.optimizer.param_groups:
            group["lr"] = learning_rate_at(config, run.epoch, run.step) * group["lr_scale"]
        self.optimizer.zero_grad(set_to_none=True)
        self.scaler.scale(terms.total).backward()
        self.scaler.unscale_(self.optimizer)
        nn.utils.clip_grad_norm_(self.model.parameters(), config.grad_clip_norm)
        self.scaler.step(self.optimizer)
        self.scaler.update()
        with torch.no_grad():
            metrics = _batch_metrics(batch, plan, last, best, outputs)
        # the process's loss is its share of the global mean times the processes (CountPool): weight it so that the
        # sums over processes give the global batch's loss
        share = global_size / self.processes.world_size
        loss = float(terms.total.detach())
        metrics.update(loss=loss * share, loss_n=share)
        _add(run.totals, metrics)
        run.step_in_epoch += 1
        run.step += 1
        run.samples += global_size
        return loss

    def mirror_flags(self, epoch: int, step: int, global_batch: torch.Tensor) -> torch.Tensor:
        """Which of this process's samples of ``global_batch`` (step ``step`` of ``epoch``, sample indices) are
        mirrored: a draw per sample of the global batch from ``(seed, epoch, step)`` alone (the same for any number of
        processes and after a resume) against each sample's probability (``mirrors``), this process's share of it."""
        draw = torch.rand(len(global_batch), generator=_generator(self.config.seed, epoch, step, _MIRROR_STREAM))
        flags = draw < self.mirror_chance[global_batch]
        return torch.tensor_split(flags, self.processes.world_size)[self.processes.rank]

    def end_epoch(self) -> None:
        """The finished epoch's pooled training metrics, its validation, ``epoch_<k>.pth`` / ``best.pth`` and its
        ``train_log.csv`` row; then the next epoch's start, saved."""
        run, processes = self.run, self.processes
        names = sorted(run.totals)
        pooled = processes.sum(torch.tensor([run.totals[k] for k in names], dtype=torch.float64, device=self.device))
        log = EpochLog(
            run.epoch,
            self.optimizer.param_groups[0]["lr"],
            0.0,
            train=_pool(dict(zip(names, pooled.tolist()))),
            step=run.step,
            samples=run.samples,
        )
        epoch_start = time.perf_counter() - run.epoch_seconds
        if self.main_process and self.valid_set is not None and len(self.valid_set):
            log.valid = self.validate()
        log.seconds = time.perf_counter() - epoch_start
        self.logs.append(log)
        if self.main_process:
            weights = {k: v.detach().cpu() for k, v in self.raw_model.state_dict().items()}
            torch.save(weights, os.path.join(self.out_dir, f"epoch_{run.epoch}.pth"))
            ade = (log.valid or log.train)["planner_ade"]
            if ade < run.best_ade:
                run.best_ade = ade
                torch.save(weights, os.path.join(self.out_dir, "best.pth"))
            _append_csv(os.path.join(self.out_dir, "train_log.csv"), log.row())
            if self.progress:
                print(f"epoch {run.epoch}: {log.row()}", flush=True)
        self.run = replace(run, epoch=run.epoch + 1, step_in_epoch=0, epoch_seconds=0.0, totals={})
        self.save_state()

    # ------------------------------------------------------------------------------------ validation and checkpoints
    def validate(self) -> Dict[str, float]:
        """:func:`evaluate` of the model on the validation set (this process)."""
        config = self.config
        return evaluate(
            self.raw_model,
            self.valid_set,
            config.batch_size,
            config.mask_unobserved,
            config.control_bound_weight,
            config.workers,
            config.score_temperature_m,
            level_weights=config.level_loss_weights,
        )

    def record_curve(self) -> None:
        """A ``curve.csv`` row (step, samples, epoch, rate, the validation metrics), on the main process."""
        run = self.run
        if self.main_process:
            row = {
                "step": run.step,
                "samples": run.samples,
                "epoch": run.epoch,
                "lr": self.optimizer.param_groups[0]["lr"],
                "seconds": round(time.perf_counter() - self.started, 1),
            }
            row.update({f"valid_{k}": v for k, v in self.validate().items()})
            _append_csv(os.path.join(self.out_dir, "curve.csv"), row)
            if self.progress:
                print(f"step {run.step}: {row}", flush=True)
        self.processes.barrier()

    def save_state(self) -> None:
        """``train_state.pt``: everything :meth:`_resume` needs to go on to the weights of a run that never stopped."""
        shares = self.processes.gather({"rng": _rng_state(self.device), "totals": dict(self.run.totals)})
        if self.main_process:
            _save_atomic(
                {
                    "format": _STATE_FORMAT,
                    "config": asdict(self.config),
                    "train_digest": self.digest,
                    "model": self.raw_model.state_dict(),
                    "optimizer": self.optimizer.state_dict(),
                    "scaler": self.scaler.state_dict(),
                    "progress": {**asdict(self.run), "totals": {}},
                    "processes": shares,
                    "logs": [asdict(log) for log in self.logs],
                },
                self.state_path,
            )
        self.processes.barrier()


def train(
    train_set: torch.utils.data.Dataset,
    valid_set: Optional[torch.utils.data.Dataset],
    out_dir: str,
    config: TrainConfig = TrainConfig(),
    init_checkpoint: Optional[str] = None,
    progress: bool = True,
    resume: bool = False,
    max_minutes: Optional[float] = None,
    stop_after_steps: Optional[int] = None,
) -> TrainResult:
    """Train and write checkpoints, the training state and the logs under ``out_dir`` (a :class:`Trainer`).

    :param train_set: any dataset of sample dicts (:class:`SampleFiles` streams files, :class:`SampleSet` holds
        them in memory).
    :param init_checkpoint: a state dict to start from (fine-tuning); default: fresh weights from ``config.seed``.
    :param resume: continue the run whose ``train_state.pt`` is in ``out_dir`` (its settings, but for
        :data:`RESUMABLE_CHANGES` and milestones that leave the epochs reached as they were, must be ``config``'s).
    :param max_minutes: stop at the first step boundary after this many minutes of this call, with the training
        state saved (``finished`` False in the result).
    :param stop_after_steps: stop the same way after this many steps of this call.
    :raises ValueError: on an empty training set, a non-finite loss (the step's samples are named), or a run that
        cannot be resumed with these settings; ``FileNotFoundError`` when there is no state to resume.
    """
    if len(train_set) == 0:
        raise ValueError("the training set is empty")
    if config.motion_prior is None:  # the run's own setting from here on (a resumed run rebuilds the model from it)
        inherited = architecture_of(read_state_dict(init_checkpoint))["motion_prior"] if init_checkpoint else "none"
        config = replace(config, motion_prior=inherited)
    started = time.perf_counter()
    budget_s = None if max_minutes is None else 60.0 * max_minutes
    processes = Processes.from_environment(config.device)
    try:
        with _StopSignal() as stop_signal:
            trainer = Trainer(train_set, valid_set, out_dir, config, processes, progress, started)
            trainer.set_up(init_checkpoint, resume)

            def should_stop() -> bool:
                return (
                    (stop_after_steps is not None and trainer.steps_this_call >= stop_after_steps)
                    or (budget_s is not None and time.perf_counter() - started >= budget_s)
                    or stop_signal.received
                )

            return trainer.run_epochs(should_stop)
    finally:
        processes.close()


def _keep_rows(path: str, keep) -> None:
    """Rewrite a CSV file with the rows for which ``keep(row)`` holds."""
    if not os.path.isfile(path):
        return
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        header, rows = reader.fieldnames, [row for row in reader if keep(row)]
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=header or [])
        writer.writeheader()
        writer.writerows(rows)


def _append_csv(path: str, row: Dict[str, float]) -> None:
    """Append ``row`` to a CSV file, with a header when the file is new; a row with columns the file lacks (a metric
    added by a later version of the trainer, in a resumed run) rewrites the file with the wider header."""
    header: List[str] = []
    if os.path.isfile(path):
        with open(path, newline="") as f:
            header = next(csv.reader(f), [])
    if header and not set(row) <= set(header):
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
        columns = header + [k for k in row if k not in header]
        with open(path, "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=columns)
            writer.writeheader()
            writer.writerows(rows)
        header = columns
    with open(path, "a", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=header or list(row))
        if not header:
            writer.writeheader()
        writer.writerow(row)
