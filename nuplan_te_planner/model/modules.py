"""Building blocks of GameFormer, with GameFormer-Planner's parameter names and shapes.

Every module here computes what the module of the same name in GameFormer-Planner computes, but batched: agents and
modes are flattened into one call instead of a Python loop over agents. Shapes use
``B`` batch, ``N`` decoded agents (ego first), ``M`` modes, ``T`` future steps, ``S`` scene tokens, ``D`` = 256.
"""

from __future__ import annotations

import math
from typing import Optional, Tuple

import torch
import torch.nn.functional as F
from torch import nn

from nuplan_te_planner.features.layout import AGENT_TYPE_NAMES
from nuplan_te_planner.model.precision import has_native_bf16

#: Future horizon of GameFormer-Planner's heads: 80 steps of 0.1 s.
FUTURE_STEPS = 80
#: Time step of the predicted trajectories [s].
FUTURE_DT_S = 0.1
#: Map polylines are pooled over segments of this many points.
MAP_SEGMENT_POINTS = 10
#: What the decoders' Gaussian means are offsets from (:func:`trajectory_anchor`): ``"none"``, the agent's current
#: position (GameFormer-Planner); ``"constant_velocity"``, the agent's constant-velocity path (every mode);
#: ``"kinematic_fan"``, one kinematic path per mode (:func:`kinematic_fan_anchor`); ``"kinematic_fan_by_type"``, the
#: same paths with mode scores from a prior per agent type (:data:`KINEMATIC_FAN_MODE_LOG_PRIOR_BY_TYPE`);
#: ``"kinematic_fan_by_type_ego_cv"``, the neighbours as ``"kinematic_fan_by_type"`` and the ego (agent 0) as
#: ``"constant_velocity"`` (every mode from its constant-velocity path, no score offset): the ego's modes stay free
#: offsets, so that a lane change, which no path of the fan is, can be one of them.
MOTION_PRIORS = ("none", "constant_velocity", "kinematic_fan", "kinematic_fan_by_type", "kinematic_fan_by_type_ego_cv")
#: The priors whose (neighbours') means are offsets from the kinematic fan's paths.
KINEMATIC_FAN_PRIORS = ("kinematic_fan", "kinematic_fan_by_type", "kinematic_fan_by_type_ego_cv")
#: The priors whose score offsets are per agent type (they need the agents' types).
BY_TYPE_PRIORS = ("kinematic_fan_by_type", "kinematic_fan_by_type_ego_cv")
#: The priors that anchor the ego (agent 0 of the decoder) on its constant-velocity path whatever the neighbours'.
EGO_CONSTANT_VELOCITY_PRIORS = ("constant_velocity", "kinematic_fan_by_type_ego_cv")
#: The modes of the ``"kinematic_fan"`` prior, one (longitudinal acceleration [m/s^2], yaw rate [rad/s]) pair per
#: mode, from the current speed along the direction of travel (speed never below 0): constant velocity, gentle
#: braking, gentle acceleration, a left and a right arc, hard braking. Chosen among six fans on training and
#: validation frames of recorded logs and Synth14 (docs/design.md). With :data:`KINEMATIC_FAN_STANDING_MODES` for
#: standing agents, the best of six on the validation frames is at 0.34 / 0.49 / 0.36x constant velocity's ADE
#: (NGSIM / nuScenes / Synth14; nuScenes' validation scene is parked cars whose measured speed jitters, which only
#: a braking mode keeps in place), the speed-scaled fan of ``training.trainer.kinematic_fan_paths`` at
#: 0.40 / 0.47 / 0.70x.
KINEMATIC_FAN_MODES = ((0.0, 0.0), (-0.7, 0.0), (0.7, 0.0), (0.0, 0.08), (0.0, -0.08), (-2.5, 0.0))
#: The modes of the ``"kinematic_fan"`` prior for a standing agent (slower than
#: :data:`KINEMATIC_FAN_STANDING_BELOW_MPS`): creeping on at the measured speed, stopping, and pulling away along
#: the heading at four rates [m/s^2]. The moving fan's braking modes and arcs would all stay on the spot there,
#: five paths on one point, so that the score heads would learn no single "stays" mode; the stopping mode keeps a
#: parked car whose measured speed jitters in place (the fan chosen among nine on the training frames' standing
#: neighbours, docs/design.md).
KINEMATIC_FAN_STANDING_MODES = ((0.0, 0.0), (-2.5, 0.0), (0.3, 0.0), (0.6, 0.0), (1.0, 0.0), (1.6, 0.0))
#: Below this speed [m/s] an agent stands: the kinematic fan is :data:`KINEMATIC_FAN_STANDING_MODES` and runs along
#: the agent's heading, not its (noisy) velocity direction.
KINEMATIC_FAN_STANDING_BELOW_MPS = 0.5


#: The ``"kinematic_fan"`` prior's mode scores start from these log-probabilities (added to the score heads'
#: logits): the log of how often each path of :data:`KINEMATIC_FAN_MODES` is the best of the six for a moving
#: neighbour (constant velocity 55%, gentle braking 13%, gentle acceleration 27%, the arcs 1.5% and 1.2%, hard
#: braking 1.8%) ...
KINEMATIC_FAN_MODE_LOG_PRIOR = (-0.60, -2.01, -1.31, -4.19, -4.42, -4.02)
#: ... and each path of :data:`KINEMATIC_FAN_STANDING_MODES` for a standing one (creeping on 62%, stopping 14%,
#: pulling away 11%, 6%, 5%, 1%). The score heads (one MLP shared by the six mode queries) cannot favour a mode by
#: a bias of their own, so without these the most likely mode of a fresh or converted model says nothing of how
#: agents drive. Measured on the neighbours of the 18,470 training frames of recorded logs and Synth14
#: (docs/design.md).
KINEMATIC_FAN_STANDING_MODE_LOG_PRIOR = (-0.47, -1.96, -2.19, -2.81, -2.96, -4.56)
#: The ``"kinematic_fan_by_type"`` prior: the same counts per agent type (rows: :data:`AGENT_TYPE_NAMES`), with one
#: added to every count (Laplace), on the neighbours of the same 18,470 training frames (87,956 / 2,895 / 811 moving
#: vehicles / pedestrians / cyclists). Pooled, the vehicles' frequencies (NGSIM's stop-and-go traffic: gentle
#: acceleration the best for 28% of moving vehicles) became every pedestrian's prior, where accelerating is the best
#: path for 2 of 2,895 walkers: the most likely mode of a walking pedestrian then was accelerating to a run.
KINEMATIC_FAN_MODE_LOG_PRIOR_BY_TYPE = (
    (-0.62, -1.97, -1.26, -4.33, -4.62, -3.97),
    (-0.17, -5.67, -6.87, -2.52, -2.64, -7.97),
    (-0.06, -3.61, -5.61, -5.10, -3.87, -6.71),
)
#: ... and for standing agents (6,921 / 655 / 120: a standing pedestrian stops or sets off rather than creeps on).
KINEMATIC_FAN_STANDING_MODE_LOG_PRIOR_BY_TYPE = (
    (-0.41, -2.20, -2.41, -2.73, -2.85, -4.42),
    (-1.66, -0.86, -1.01, -4.01, -6.49, -6.49),
    (-0.53, -0.97, -4.84, -4.84, -4.84, -4.84),
)


def is_standing(current_states: torch.Tensor) -> torch.Tensor:
    """``(..., >=5)`` current (x, y, heading, vx, vy) -> ``(...)`` bool: slower than
    :data:`KINEMATIC_FAN_STANDING_BELOW_MPS` (the kinematic fan's standing agents)."""
    return torch.linalg.norm(current_states[..., 3:5], dim=-1) <= KINEMATIC_FAN_STANDING_BELOW_MPS


def kinematic_fan_anchor(current_states: torch.Tensor, times_s: torch.Tensor) -> torch.Tensor:
    """The paths of :data:`KINEMATIC_FAN_MODES` (a standing agent: :data:`KINEMATIC_FAN_STANDING_MODES`) from each
    agent's current state.

    Each mode keeps a constant longitudinal acceleration (the speed stops at 0) and yaw rate from the current speed,
    along the velocity's direction (the heading below :data:`KINEMATIC_FAN_STANDING_BELOW_MPS`); the positions are
    the explicit Euler sums of 0.1 s steps, so mode 0 is the constant-velocity path.

    :param current_states: ``(..., >=5)`` (x, y, heading, vx, vy) [m, rad, m/s], any frame (ego frame here).
    :param times_s: ``(T,)`` times [s] of the equally spaced steps, the first one step after now.
    :return: ``(..., 6, T, 2)`` positions [m], same frame.
    """
    dtype, device = current_states.dtype, current_states.device
    velocity = current_states[..., 3:5]
    speed = torch.linalg.norm(velocity, dim=-1)
    standing = is_standing(current_states)
    moving_modes = torch.tensor(KINEMATIC_FAN_MODES, dtype=dtype, device=device)  # (6, 2)
    standing_modes = torch.tensor(KINEMATIC_FAN_STANDING_MODES, dtype=dtype, device=device)
    modes = torch.where(standing[..., None, None], standing_modes, moving_modes)  # (..., 6, 2)
    direction = torch.where(standing, current_states[..., 2], torch.atan2(velocity[..., 1], velocity[..., 0]))
    step_s = times_s[0]
    speeds = (speed[..., None, None] + modes[..., 0, None] * times_s).clamp(min=0.0)  # (..., 6, T)
    yaws = direction[..., None, None] + modes[..., 1, None] * times_s
    steps = torch.stack((speeds * torch.cos(yaws), speeds * torch.sin(yaws)), dim=-1) * step_s
    return current_states[..., None, None, :2] + torch.cumsum(steps, dim=-2)


def kinematic_fan_score_prior(current_states: torch.Tensor, agent_types: Optional[torch.Tensor] = None) -> torch.Tensor:
    """``(..., >=5)`` current (x, y, heading, vx, vy) -> ``(..., 6)`` the log-prior of each path of
    :func:`kinematic_fan_anchor` (:data:`KINEMATIC_FAN_MODE_LOG_PRIOR`, or
    :data:`KINEMATIC_FAN_STANDING_MODE_LOG_PRIOR` for an agent slower than :data:`KINEMATIC_FAN_STANDING_BELOW_MPS`).

    :param agent_types: ``(..., 3)`` type one-hot (:data:`AGENT_TYPE_NAMES`): the rows of
        :data:`KINEMATIC_FAN_MODE_LOG_PRIOR_BY_TYPE` / :data:`KINEMATIC_FAN_STANDING_MODE_LOG_PRIOR_BY_TYPE` instead
        (an agent without a type, padding, gets the vehicles')."""
    dtype, device = current_states.dtype, current_states.device
    standing = is_standing(current_states)
    if agent_types is None:
        moving_prior = torch.tensor(KINEMATIC_FAN_MODE_LOG_PRIOR, dtype=dtype, device=device)
        standing_prior = torch.tensor(KINEMATIC_FAN_STANDING_MODE_LOG_PRIOR, dtype=dtype, device=device)
        return torch.where(standing[..., None], standing_prior, moving_prior)
    if agent_types.shape[-1] != len(AGENT_TYPE_NAMES):
        raise ValueError(
            f"agent_types must end in a {len(AGENT_TYPE_NAMES)}-way one-hot, got {tuple(agent_types.shape)}"
        )
    kind = agent_types.argmax(-1)  # an all-zero row (padding) gives 0: the vehicles' row
    moving_prior = torch.tensor(KINEMATIC_FAN_MODE_LOG_PRIOR_BY_TYPE, dtype=dtype, device=device)[kind]
    standing_prior = torch.tensor(KINEMATIC_FAN_STANDING_MODE_LOG_PRIOR_BY_TYPE, dtype=dtype, device=device)[kind]
    return torch.where(standing[..., None], standing_prior, moving_prior)


def mode_score_prior(
    current_states: torch.Tensor, motion_prior: str, agent_types: Optional[torch.Tensor] = None
) -> Optional[torch.Tensor]:
    """What the decoders' mode logits are offsets from: ``(..., 6)`` :func:`kinematic_fan_score_prior` for
    ``"kinematic_fan"`` (pooled) and :data:`BY_TYPE_PRIORS` (per type of ``agent_types`` ``(..., 3)``, which they
    need), None (no offset) for the other :data:`MOTION_PRIORS`. Every agent alike: the ego's row of
    ``"kinematic_fan_by_type_ego_cv"`` is the decoder's (:func:`with_ego_on_constant_velocity`)."""
    if motion_prior not in MOTION_PRIORS:
        raise ValueError(f"motion_prior must be one of {MOTION_PRIORS}, not {motion_prior!r}")
    if motion_prior in BY_TYPE_PRIORS:
        if agent_types is None:
            raise ValueError(f"the {motion_prior} prior needs the agents' types")
        return kinematic_fan_score_prior(current_states, agent_types)
    return kinematic_fan_score_prior(current_states) if motion_prior == "kinematic_fan" else None


def trajectory_anchor(current_states: torch.Tensor, motion_prior: str) -> torch.Tensor:
    """The positions the decoders' predicted means are offsets from.

    :param current_states: ``(..., >=5)`` current (x, y, heading, vx, vy) [m, rad, m/s] of each agent, ego frame.
    :param motion_prior: one of :data:`MOTION_PRIORS`.
    :return: ``(..., 1, 1, 2)`` the current position for ``"none"``; ``(..., 1, 80, 2)`` the positions at 0.1 .. 8 s
        of an agent that keeps its current velocity for ``"constant_velocity"`` (the constant-velocity baseline),
        the same for every mode; ``(..., 6, 80, 2)`` one path per mode for :data:`KINEMATIC_FAN_PRIORS`
        (:func:`kinematic_fan_anchor`). The second-last but one axis broadcasts over the modes.
    """
    if motion_prior not in MOTION_PRIORS:
        raise ValueError(f"motion_prior must be one of {MOTION_PRIORS}, not {motion_prior!r}")
    current_xy = current_states[..., None, None, :2]
    if motion_prior == "none":
        return current_xy
    times_s = torch.arange(1, FUTURE_STEPS + 1, dtype=current_states.dtype, device=current_states.device) * FUTURE_DT_S
    if motion_prior in KINEMATIC_FAN_PRIORS:
        return kinematic_fan_anchor(current_states, times_s)
    return current_xy + current_states[..., None, None, 3:5] * times_s[:, None]


def with_ego_on_constant_velocity(
    anchor_xy: torch.Tensor, score_prior: Optional[torch.Tensor], current_states: torch.Tensor
) -> Tuple[torch.Tensor, Optional[torch.Tensor]]:
    """The ``"kinematic_fan_by_type_ego_cv"`` prior's ego row: ``anchor_xy`` ``(B, N, M, T, 2)`` and ``score_prior``
    ``(B, N, M)`` (the neighbours' fan, :func:`trajectory_anchor` / :func:`mode_score_prior`) with agent 0's
    replaced by its constant-velocity path for every mode and a zero score offset, from ``current_states``
    ``(B, N, >=5)`` (ego frame)."""
    ego_path = trajectory_anchor(current_states[:, :1], "constant_velocity")  # (B, 1, 1, T, 2)
    anchor_xy = torch.cat([ego_path.expand(-1, -1, anchor_xy.shape[2], -1, -1), anchor_xy[:, 1:]], dim=1)
    if score_prior is not None:
        score_prior = torch.cat([torch.zeros_like(score_prior[:, :1]), score_prior[:, 1:]], dim=1)
    return anchor_xy, score_prior


def multihead_attention(
    mha: nn.MultiheadAttention,
    query: torch.Tensor,
    key_value: Optional[torch.Tensor] = None,
    blocked: Optional[torch.Tensor] = None,
) -> torch.Tensor:
    """``nn.MultiheadAttention``'s arithmetic with its own weights, through ``scaled_dot_product_attention``.

    :param query: ``(B, L, D)``; ``key_value``: ``(B, S, D)``, or None for self-attention.
    :param blocked: bool, broadcastable to ``(B, L, S)``: True where a query may not attend to a key (padding keys are
        ``blocked[:, None, :]``). torch's own module takes a slow masked-softmax path for such masks on CPU.
    :return: ``(B, L, D)``.
    """
    d = query.shape[-1]
    heads = mha.num_heads
    if key_value is None:
        q, k, v = F.linear(query, mha.in_proj_weight, mha.in_proj_bias).chunk(3, dim=-1)
    else:
        q = F.linear(query, mha.in_proj_weight[:d], mha.in_proj_bias[:d])
        k, v = F.linear(key_value, mha.in_proj_weight[d:], mha.in_proj_bias[d:]).chunk(2, dim=-1)
    b, length = query.shape[:2]

    def split(x: torch.Tensor) -> torch.Tensor:
        return x.reshape(b, -1, heads, d // heads).transpose(1, 2)

    allowed = None if blocked is None else ~blocked.unsqueeze(1)
    out = F.scaled_dot_product_attention(
        split(q), split(k), split(v), attn_mask=allowed, dropout_p=mha.dropout if mha.training else 0.0
    )
    return mha.out_proj(out.transpose(1, 2).reshape(b, length, d))


def transformer_encoder_layer(
    layer: nn.TransformerEncoderLayer, x: torch.Tensor, padding: torch.Tensor
) -> torch.Tensor:
    """One post-norm ``nn.TransformerEncoderLayer`` step on ``(B, S, D)`` tokens with a ``(B, S)`` padding mask."""
    x = layer.norm1(x + layer.dropout1(multihead_attention(layer.self_attn, x, None, padding[:, None, :])))
    return layer.norm2(x + layer.dropout2(layer.linear2(layer.dropout(layer.activation(layer.linear1(x))))))


class PositionalEncoding(nn.Module):
    """Sinusoidal positional encoding added to each polyline point, buffer ``pe`` of shape ``(1, max_len, d_model)``."""

    def __init__(self, d_model: int = 256, dropout: float = 0.1, max_len: int = 100) -> None:
        super().__init__()
        position = torch.arange(max_len).unsqueeze(1)
        div_term = torch.exp(torch.arange(0, d_model, 2) * (-math.log(10000.0) / d_model))
        pe = torch.zeros(max_len, 1, d_model)
        pe[:, 0, 0::2] = torch.sin(position * div_term)
        pe[:, 0, 1::2] = torch.cos(position * div_term)
        self.register_buffer("pe", pe.permute(1, 0, 2))
        self.dropout = nn.Dropout(p=dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.dropout(x + self.pe)


class AgentEncoder(nn.Module):
    """Two-layer LSTM over an agent's history; returns the last hidden output. ``(B, T, F) -> (B, D)``."""

    def __init__(self, agent_dim: int) -> None:
        super().__init__()
        self.motion = nn.LSTM(agent_dim, 256, 2, batch_first=True)

    def forward(self, history: torch.Tensor) -> torch.Tensor:
        if history.device.type == "cpu" and _cpu_autocast_enabled() and not _cpu_lstm_in_autocast():
            # oneDNN has no reduced-precision LSTM on CPUs without bf16 instructions: this layer stays in float32
            with torch.autocast("cpu", enabled=False):
                encoded, _ = self.motion(history.float())
        else:
            encoded, _ = self.motion(history)
        return encoded[:, -1]


def _cpu_autocast_enabled() -> bool:
    try:
        return torch.is_autocast_enabled("cpu")
    except TypeError:  # torch < 2.4
        return torch.is_autocast_cpu_enabled()


def _cpu_lstm_in_autocast() -> bool:
    """Whether the CPU's autocast may run the LSTMs: in bfloat16, on a CPU with native bf16 kernels, without
    autograd (the planner step, validation); training steps keep them in float32, as every other CPU does."""
    try:
        dtype = torch.get_autocast_dtype("cpu")
    except AttributeError:  # torch < 2.4
        dtype = torch.get_autocast_cpu_dtype()
    return dtype == torch.bfloat16 and not torch.is_grad_enabled() and has_native_bf16(torch.device("cpu"))


class VectorMapEncoder(nn.Module):
    """Point-net over polyline points, max-pooled over segments of 10 points.

    ``(B, E, P, F) -> (B, E * P / 10, D)`` encodings and a ``(B, E * P / 10)`` padding mask. As in GameFormer-Planner, a
    segment is padding when *any* of its points has an x coordinate of exactly 0.
    """

    def __init__(self, map_dim: int, map_len: int) -> None:
        super().__init__()
        self.point_net = nn.Sequential(
            nn.Linear(map_dim, 64), nn.ReLU(), nn.Linear(64, 128), nn.ReLU(), nn.Linear(128, 256)
        )
        self.position_encode = PositionalEncoding(max_len=map_len)

    def forward(self, polylines: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        b, e, p, _ = polylines.shape
        encoded = self.position_encode(self.point_net(polylines))  # (B, E, P, D)
        segments = p // MAP_SEGMENT_POINTS
        encoded = encoded.reshape(b, e, segments, MAP_SEGMENT_POINTS, -1).amax(dim=3).reshape(b, e * segments, -1)
        return encoded, segment_padding(polylines).reshape(b, e * segments)


def segment_padding(polylines: torch.Tensor) -> torch.Tensor:
    """``(B, E, P, F)`` polylines -> ``(B, E, P / 10)`` bool: a segment is padding when any of its points has an x
    coordinate of exactly 0 (GameFormer-Planner's rule)."""
    b, e, p, _ = polylines.shape
    point_is_padding = torch.eq(polylines[..., 0], 0)
    return point_is_padding.reshape(b, e, p // MAP_SEGMENT_POINTS, MAP_SEGMENT_POINTS).any(dim=-1)


def actor_padding(actors: torch.Tensor) -> torch.Tensor:
    """``(B, A, T, >=5)`` histories -> ``(B, A)`` bool: an actor is padding when its current (x, y, heading, vx, vy)
    sums to exactly 0 (GameFormer-Planner's rule)."""
    return torch.eq(actors[:, :, -1, :5].sum(-1), 0)


class FutureEncoder(nn.Module):
    """Encodes each mode's future: ``(..., M, T, 2)`` positions and ``(..., 2)`` current position -> ``(..., M, D)``.

    Each point becomes (x, y, heading, vx, vy) from finite differences at 0.1 s, goes through an MLP, and is max-pooled
    over time.
    """

    def __init__(self) -> None:
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(5, 64), nn.ReLU(), nn.Linear(64, 256))

    @staticmethod
    def state_process(trajectories_xy: torch.Tensor, current_xy: torch.Tensor) -> torch.Tensor:
        start = current_xy[..., None, None, :2].expand(*trajectories_xy.shape[:-2], 1, 2)
        dxy = torch.diff(torch.cat([start, trajectories_xy], dim=-2), dim=-2)
        velocity = dxy / FUTURE_DT_S
        theta = torch.atan2(dxy[..., 1], dxy[..., 0].clamp(min=1e-6)).unsqueeze(-1)
        return torch.cat([trajectories_xy, theta, velocity], dim=-1)

    def forward(self, trajectories_xy: torch.Tensor, current_xy: torch.Tensor) -> torch.Tensor:
        states = self.state_process(trajectories_xy, current_xy).detach()
        hidden = self.mlp[1](self.mlp[0](states))  # (..., M, T, 64)
        output_layer = self.mlp[2]
        # max_t(W h_t + b) == max_t(W h_t) + b: adding the bias after the max pool skips broadcasting it over 80 steps
        return torch.matmul(hidden, output_layer.weight.T).amax(dim=-2) + output_layer.bias


class GMMPredictor(nn.Module):
    """Gaussian head: ``(..., D) -> (..., 80, 4)`` (mu_x, mu_y, log_sigma_x, log_sigma_y) and ``(...)`` score logits."""

    def __init__(self, modalities: int = 6) -> None:
        super().__init__()
        self.modalities = modalities
        self._future_len = FUTURE_STEPS
        self.gaussian = nn.Sequential(
            nn.Linear(256, 512), nn.ELU(), nn.Dropout(0.1), nn.Linear(512, self._future_len * 4)
        )
        self.score = nn.Sequential(nn.Linear(256, 64), nn.ELU(), nn.Linear(64, 1))

    def forward(self, content: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        trajectory = self.gaussian(content).reshape(*content.shape[:-1], self._future_len, 4)
        return trajectory, self.score(content).squeeze(-1)


class _AttentionBlock(nn.Module):
    """An attention layer named ``attention_name`` followed by ``norm_1``, ``norm_2`` and a GELU ``ffn`` (the
    parameter names of GameFormer-Planner's transformer blocks)."""

    def __init__(self, attention_name: str, heads: int, dim: int, dropout: float) -> None:
        super().__init__()
        self.add_module(attention_name, nn.MultiheadAttention(dim, heads, dropout, batch_first=True))
        self.norm_1 = nn.LayerNorm(dim)
        self.norm_2 = nn.LayerNorm(dim)
        self.ffn = nn.Sequential(
            nn.Linear(dim, dim * 4), nn.GELU(), nn.Dropout(dropout), nn.Linear(dim * 4, dim), nn.Dropout(dropout)
        )


class SelfTransformer(_AttentionBlock):
    """Post-norm self-attention block with residuals (GameFormer's interaction encoder)."""

    self_attention: nn.MultiheadAttention

    def __init__(self, heads: int = 8, dim: int = 256, dropout: float = 0.1) -> None:
        super().__init__("self_attention", heads, dim, dropout)

    def forward(self, inputs: torch.Tensor, mask: Optional[torch.Tensor] = None) -> torch.Tensor:
        blocked = None if mask is None else mask[:, None, :]
        attended = self.norm_1(multihead_attention(self.self_attention, inputs, None, blocked) + inputs)
        return self.norm_2(self.ffn(attended) + attended)


class CrossTransformer(_AttentionBlock):
    """GameFormer's cross-attention block: ``norm_2(ffn(x) + x)`` with ``x = norm_1(attention(query, key, value))``.

    Note that, as in GameFormer-Planner, the attention output has no residual connection to the query. The block is
    split in :meth:`attend` (needs the scene's keys) and :meth:`feed_forward` (per token), so that the gated decoder can
    run the per-token part on the active agents only.
    """

    cross_attention: nn.MultiheadAttention

    def __init__(self, heads: int = 8, dim: int = 256, dropout: float = 0.1) -> None:
        super().__init__("cross_attention", heads, dim, dropout)

    def attend(
        self, query: torch.Tensor, key_value: torch.Tensor, blocked: Optional[torch.Tensor] = None
    ) -> torch.Tensor:
        """``(B, L, D)`` queries over ``(B, S, D)`` keys; ``blocked`` broadcasts to ``(B, L, S)``, True = forbidden."""
        return multihead_attention(self.cross_attention, query, key_value, blocked)

    def feed_forward(self, attended: torch.Tensor) -> torch.Tensor:
        attended = self.norm_1(attended)
        return self.norm_2(self.ffn(attended) + attended)

    def forward(
        self, query: torch.Tensor, key: torch.Tensor, value: torch.Tensor, mask: Optional[torch.Tensor] = None
    ) -> torch.Tensor:
        if key is not value:
            raise ValueError("CrossTransformer attends with key == value, as every GameFormer call does")
        return self.feed_forward(self.attend(query, key, None if mask is None else mask[:, None, :]))
