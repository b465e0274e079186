"""GameFormer (encoder, level-0 decoder, level-k interaction decoders, planner head) with the TE gate.

Parameter names and shapes are those of GameFormer-Planner's ``GameFormer/predictor.py``, so its published state dicts
load with ``strict=True``. With the gate off the outputs equal the official model's for every real agent.

Differences from the official implementation, none of which changes a real agent's output:

* Agents and modes go through one batched call per level instead of a Python loop over agents.
* Padding agents (among the first ``neighbors + 1`` actors) are never decoded; their outputs are zeros. In the official
  model their outputs are discarded anyway: they are masked out as keys everywhere.
* Trailing padding is cut off each batch before the encoder (:func:`trim_padding`, ``GameFormer.trim_padding``):
  neighbours, lanes, crosswalks and route lanes that are padding in every scene of the batch are masked keys
  everywhere, so dropping them changes no output beyond float rounding, and a scene with 3 lanes no longer pays
  for 40.
* With ``ego_always_valid=True`` (default) the ego is never treated as padding. The official rule marks an actor as
  padding when its current (x, y, heading, vx, vy) sums to 0, which is exactly the case of a standing ego at the origin
  of its own frame; with no other agent near, every key of the interaction self-attention is then masked and the
  official model returns NaN. ``ego_always_valid=False`` reproduces the official rule.

One option changes the outputs, and is off by default: ``motion_prior="constant_velocity"`` reads the heads' means
as offsets from each agent's constant-velocity path rather than from its current position, ``"kinematic_fan"`` as
offsets from one kinematic path per mode (a training choice that the checkpoint records; see :class:`Decoder`).
"""

from __future__ import annotations

from dataclasses import replace
from typing import Dict, Optional, Sequence, Tuple

import torch
from torch import nn

from nuplan_te_planner.features.layout import AGENT_TYPE_COLUMNS
from nuplan_te_planner.model.gate import GateConfig, TrajectoryEntropyGate
from nuplan_te_planner.model.modules import (
    FUTURE_DT_S,
    FUTURE_STEPS,
    KINEMATIC_FAN_MODES,
    KINEMATIC_FAN_PRIORS,
    MOTION_PRIORS,
    AgentEncoder,
    CrossTransformer,
    FutureEncoder,
    GMMPredictor,
    SelfTransformer,
    VectorMapEncoder,
    actor_padding,
    mode_score_prior,
    segment_padding,
    trajectory_anchor,
    transformer_encoder_layer,
    with_ego_on_constant_velocity,
)

Tensors = Dict[str, torch.Tensor]


class Encoder(nn.Module):
    """Scene encoder: LSTMs over agent histories, point-nets over map polylines, a transformer over all tokens.

    Tokens ``S = 1 + neighbours + 40 * 5 lane segments + 5 * 3 crosswalk segments`` (236 with nuPlan's layout).
    """

    def __init__(
        self, dim: int = 256, layers: int = 6, heads: int = 8, dropout: float = 0.1, ego_always_valid: bool = True
    ) -> None:
        super().__init__()
        self._lane_len = 50
        self._lane_feature = 7
        self._crosswalk_len = 30
        self._crosswalk_feature = 3
        self.ego_always_valid = ego_always_valid
        self.agent_encoder = AgentEncoder(agent_dim=11)
        self.ego_encoder = AgentEncoder(agent_dim=7)
        self.lane_encoder = VectorMapEncoder(self._lane_feature, self._lane_len)
        self.crosswalk_encoder = VectorMapEncoder(self._crosswalk_feature, self._crosswalk_len)
        attention_layer = nn.TransformerEncoderLayer(
            d_model=dim,
            nhead=heads,
            dim_feedforward=dim * 4,
            activation=torch.nn.functional.gelu,
            dropout=dropout,
            batch_first=True,
        )
        self.fusion_encoder = nn.TransformerEncoder(attention_layer, layers, enable_nested_tensor=False)

    def forward(self, inputs: Tensors) -> Tensors:
        ego = inputs["ego_agent_past"]  # (B, T, 7)
        neighbors = inputs["neighbor_agents_past"]  # (B, A, T, 11)
        b, a = neighbors.shape[:2]
        actors = torch.cat([ego[:, None, :, :5], neighbors[..., :5]], dim=1)  # (B, 1 + A, T, 5)

        actors_mask = actor_padding(actors)
        if self.ego_always_valid:
            actors_mask[:, 0] = False
        encoded_ego = self.ego_encoder(ego)
        # Padding neighbours are masked out of every attention, so their encodings are never read: skip their LSTM.
        real = ~actors_mask[:, 1:]
        encoded_neighbors = encoded_ego.new_zeros((b, a, encoded_ego.shape[-1]))
        if bool(real.any()):
            encoded_neighbors[real] = self.agent_encoder(neighbors[real])
        encoded_actors = torch.cat([encoded_ego[:, None], encoded_neighbors], dim=1)

        encoded_lanes, lanes_mask = self.lane_encoder(inputs["map_lanes"])
        encoded_crosswalks, crosswalks_mask = self.crosswalk_encoder(inputs["map_crosswalks"])

        tokens = torch.cat([encoded_actors, encoded_lanes, encoded_crosswalks], dim=1)
        mask = torch.cat([actors_mask, lanes_mask, crosswalks_mask], dim=1)
        encoding = tokens
        for layer in self.fusion_encoder.layers:
            encoding = transformer_encoder_layer(layer, encoding, mask)
        # the type one-hot of every actor (vehicle, pedestrian, bicycle): the ego is a vehicle
        neighbor_types = neighbors[:, :, -1, AGENT_TYPE_COLUMNS]  # (B, A, 3)
        ego_type = torch.zeros_like(neighbor_types[:, :1])
        ego_type[..., 0] = 1.0
        actor_types = torch.cat([ego_type, neighbor_types], dim=1)
        return {
            "actors": actors,
            "actor_types": actor_types,  # (B, 1 + A, 3)
            "encoding": encoding,
            "mask": mask,
            "route_lanes": inputs["route_lanes"],
        }


def _kept_prefix(real: torch.Tensor, minimum: int) -> int:
    """``(B, E)`` bool -> the length of the shortest prefix of the E elements that holds every real one in every
    scene, at least ``minimum`` (at most E)."""
    columns = torch.nonzero(real.any(dim=0))
    last = int(columns[-1]) + 1 if len(columns) else 0
    return min(max(last, minimum), real.shape[1])


def trim_padding(inputs: Tensors, min_neighbors: int) -> Tensors:
    """The model inputs without the trailing elements that are padding in every scene of the batch (views, no copy).

    Padding follows the encoder's rules (:func:`~nuplan_te_planner.model.modules.actor_padding`,
    :func:`~nuplan_te_planner.model.modules.segment_padding`; route lane 0 always counts). At least
    ``min_neighbors`` neighbours are kept (the decoder reads that many), and at least one lane, crosswalk and route
    lane. Padding in the middle stays: only a suffix that no scene uses can go.
    """
    neighbors = inputs["neighbor_agents_past"]
    kept = dict(inputs)
    kept["neighbor_agents_past"] = neighbors[:, : _kept_prefix(~actor_padding(neighbors), min_neighbors)]
    for name in ("map_lanes", "map_crosswalks"):
        polylines = inputs[name]
        kept[name] = polylines[:, : _kept_prefix(~segment_padding(polylines).all(dim=-1), 1)]
    route = inputs["route_lanes"]
    kept["route_lanes"] = route[:, : _kept_prefix(~segment_padding(route).all(dim=-1), 1)]
    return kept


class _Packing:
    """Gathers the decoded (scene, agent) pairs of a ``(B, N)`` mask.

    Per-token work runs on the packed ``(P, ...)`` pairs only; the attention runs per scene on a ``(B, A, ...)``
    layout with ``A`` = the largest number of decoded agents in one scene, so each scene attends to its own keys.
    """

    def __init__(self, decode: torch.Tensor) -> None:
        self.batch_index, self.agent_index = decode.nonzero(as_tuple=True)
        self.count = int(self.batch_index.numel())
        per_scene = decode.sum(dim=1)
        self.width = int(per_scene.max().item()) if self.count else 0
        self.slot = (decode.long().cumsum(dim=1) - 1)[self.batch_index, self.agent_index]
        self.batch = decode.shape[0]

    def gather(self, x: torch.Tensor) -> torch.Tensor:
        """``(B, N, ...) -> (P, ...)``."""
        return x[self.batch_index, self.agent_index]

    def to_slots(self, packed: torch.Tensor) -> torch.Tensor:
        """``(P, ...) -> (B, A, ...)``, empty slots zero."""
        out = packed.new_zeros((self.batch, self.width) + tuple(packed.shape[1:]))
        out[self.batch_index, self.slot] = packed
        return out

    def from_slots(self, slots: torch.Tensor) -> torch.Tensor:
        """``(B, A, ...) -> (P, ...)``."""
        return slots[self.batch_index, self.slot]

    def scatter(self, base: torch.Tensor, packed: torch.Tensor) -> torch.Tensor:
        """A copy of ``base (B, N, ...)`` with the decoded pairs replaced by ``packed (P, ...)``."""
        out = base.clone()
        out[self.batch_index, self.agent_index] = packed.to(out.dtype)
        return out


def _decode_queries(
    block: CrossTransformer,
    packing: _Packing,
    queries: torch.Tensor,
    key_value: torch.Tensor,
    key_mask: torch.Tensor,
    exclude_own_key: bool,
) -> torch.Tensor:
    """Cross-attend the packed ``(P, M, D)`` queries to their scene's keys and apply the feed-forward part.

    :param key_value: ``(B, S, D)``; ``key_mask`` ``(B, S)``, True = padding.
    :param exclude_own_key: mask key ``a`` for the queries of agent ``a`` (the level-k rule that an agent does not see
        its own previous-level future).
    """
    m = queries.shape[1]
    slots = packing.to_slots(queries)  # (B, A, M, D)
    b, a = slots.shape[:2]
    blocked = key_mask[:, None, :]  # (B, 1, S)
    if exclude_own_key:
        own = torch.zeros((b, a, key_value.shape[1]), dtype=torch.bool, device=queries.device)
        own[packing.batch_index, packing.slot, packing.agent_index] = True
        blocked = (own | blocked)[:, :, None, :].expand(b, a, m, -1).reshape(b, a * m, -1)
    attended = block.attend(slots.reshape(b, a * m, -1), key_value, blocked)
    return block.feed_forward(packing.from_slots(attended.reshape(b, a, m, -1)))


class InitialPredictionDecoder(nn.Module):
    """Level 0: every real agent's M modes from learned mode and agent queries."""

    def __init__(self, modalities: int, neighbors: int, dim: int = 256) -> None:
        super().__init__()
        self._modalities = modalities
        self._agents = neighbors + 1
        self.multi_modal_query_embedding = nn.Embedding(modalities, dim)
        self.agent_query_embedding = nn.Embedding(self._agents, dim)
        self.query_encoder = CrossTransformer()
        self.predictor = GMMPredictor()
        self.register_buffer("modal", torch.arange(modalities).long())
        self.register_buffer("agent", torch.arange(self._agents).long())

    def forward(
        self,
        anchor_xy: torch.Tensor,
        score_prior: Optional[torch.Tensor],
        encoding: torch.Tensor,
        mask: torch.Tensor,
        decode: torch.Tensor,
    ) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Content ``(B, N, M, D)``, trajectories ``(B, N, M, T, 4)``, scores ``(B, N, M)``; zeros where not decoded.

        :param anchor_xy: ``(B, N, 1 or M, 1 or T, 2)`` what the predicted means are offsets from
            (:func:`trajectory_anchor`).
        :param score_prior: ``(B, N, M)`` what the mode logits are offsets from (:func:`mode_score_prior`), or None.
        """
        n = self._agents
        b, _, d = encoding.shape
        packing = _Packing(decode)
        content = encoding.new_zeros((b, n, self._modalities, d))
        trajectories = encoding.new_zeros((b, n, self._modalities, FUTURE_STEPS, 4))
        scores = encoding.new_zeros((b, n, self._modalities))
        if packing.count == 0:
            return content, trajectories, scores
        mode_query = self.multi_modal_query_embedding(self.modal)  # (M, D)
        agent_query = self.agent_query_embedding(self.agent)  # (N, D)
        query = encoding[:, :n, None] + mode_query[None, None] + agent_query[None, :, None]  # (B, N, M, D)
        decoded = _decode_queries(self.query_encoder, packing, packing.gather(query), encoding, mask, False)
        traj, score = self.predictor(decoded)
        traj = torch.cat([traj[..., :2] + packing.gather(anchor_xy), traj[..., 2:]], dim=-1)
        if score_prior is not None:
            score = score + packing.gather(score_prior)
        return packing.scatter(content, decoded), packing.scatter(trajectories, traj), packing.scatter(scores, score)


class InteractionDecoder(nn.Module):
    """Level k >= 1: re-decodes the active agents given every agent's level k-1 futures."""

    def __init__(self, modalities: int, future_encoder: FutureEncoder) -> None:
        super().__init__()
        self.modalities = modalities
        self.interaction_encoder = SelfTransformer()
        self.query_encoder = CrossTransformer()
        self.future_encoder = future_encoder
        self.decoder = GMMPredictor()

    def forward(
        self,
        anchor_xy: torch.Tensor,
        score_prior: Optional[torch.Tensor],
        multi_futures: torch.Tensor,
        trajectories: torch.Tensor,
        scores: torch.Tensor,
        content: torch.Tensor,
        encoding: torch.Tensor,
        mask: torch.Tensor,
        decode: torch.Tensor,
    ) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """One game level.

        :param anchor_xy: ``(B, N, 1 or M, 1 or T, 2)`` what the predicted means are offsets from
            (:func:`trajectory_anchor`).
        :param score_prior: ``(B, N, M)`` what the mode logits are offsets from (:func:`mode_score_prior`), or None.
        :param multi_futures: ``(B, N, M, D)`` future encodings of the level k-1 trajectories.
        :param trajectories: ``(B, N, M, T, 4)``, ``scores`` ``(B, N, M)``, ``content`` ``(B, N, M, D)``: level k-1.
        :param decode: ``(B, N)`` agents to decode at this level; the others keep their level k-1 outputs.
        """
        n = trajectories.shape[1]
        futures = (multi_futures * scores.softmax(-1).unsqueeze(-1)).mean(dim=2)  # (B, N, D)
        interaction = self.interaction_encoder(futures, mask[:, :n])
        key_value = torch.cat([interaction, encoding], dim=1)
        key_mask = torch.cat([mask[:, :n], mask], dim=1)
        packing = _Packing(decode)
        if packing.count == 0:
            return content, trajectories, scores
        query = packing.gather(content + multi_futures)  # (P, M, D)
        decoded = _decode_queries(self.query_encoder, packing, query, key_value, key_mask, True)
        traj, score = self.decoder(decoded)
        traj = torch.cat([traj[..., :2] + packing.gather(anchor_xy), traj[..., 2:]], dim=-1)
        if score_prior is not None:
            score = score + packing.gather(score_prior)
        return packing.scatter(content, decoded), packing.scatter(trajectories, traj), packing.scatter(scores, score)


class Decoder(nn.Module):
    """Level-k game decoder with the TE gate.

    Output keys per level ``k``: ``level_{k}_interactions`` ``(B, N, M, 80, 4)``, ``level_{k}_scores`` ``(B, N, M)``
    (as GameFormer-Planner), plus ``level_{k}_entropy`` ``(B, N)`` (TE of that level's output) and
    ``level_{k}_active`` ``(B, N)`` (decoded at that level). ``agent_valid`` ``(B, N)`` marks real agents and
    ``agent_decodes`` ``(B,)`` counts the agent-decodes that ran, all levels together.

    ``motion_prior="constant_velocity"`` makes every level's means offsets from the agent's constant-velocity path
    instead of its current position (:func:`~nuplan_te_planner.model.modules.trajectory_anchor`);
    ``"kinematic_fan"`` makes mode m's means offsets from the m-th path of a fixed kinematic fan
    (:func:`~nuplan_te_planner.model.modules.kinematic_fan_anchor`; 6 modes) and its logits offsets from the
    fan's log-prior (:func:`~nuplan_te_planner.model.modules.kinematic_fan_score_prior`);
    ``"kinematic_fan_by_type"`` the same paths with the log-prior of each agent's type;
    ``"kinematic_fan_by_type_ego_cv"`` that for the neighbours and ``"constant_velocity"`` for the ego. Such a
    decoder holds a ``<prior>_prior`` buffer (``constant_velocity_prior``, ``kinematic_fan_prior``, ...), so that its
    state dict says so (and
    GameFormer-Planner's code refuses it rather than misreading it).
    """

    def __init__(
        self,
        neighbors: int = 10,
        modalities: int = 6,
        levels: int = 3,
        gate: Optional[GateConfig] = None,
        motion_prior: str = "none",
    ) -> None:
        super().__init__()
        if motion_prior not in MOTION_PRIORS:
            raise ValueError(f"motion_prior must be one of {MOTION_PRIORS}, not {motion_prior!r}")
        self.levels = levels
        self.modalities = modalities
        if motion_prior in KINEMATIC_FAN_PRIORS and modalities != len(KINEMATIC_FAN_MODES):
            raise ValueError(f"the {motion_prior} prior has {len(KINEMATIC_FAN_MODES)} modes, not {modalities}")
        self.motion_prior = motion_prior
        if motion_prior != "none":  # the state dict says which prior the heads' means are offsets from
            self.register_buffer(f"{motion_prior}_prior", torch.ones((), dtype=torch.bool))
        future_encoder = FutureEncoder()  # shared by all levels, as in GameFormer-Planner
        self.initial_predictor = InitialPredictionDecoder(modalities, neighbors)
        self.interaction_stage = nn.ModuleList([InteractionDecoder(modalities, future_encoder) for _ in range(levels)])
        self.gate = TrajectoryEntropyGate(levels, gate)

    def forward(self, encoder_outputs: Tensors) -> Tuple[Tensors, torch.Tensor]:
        n = self.initial_predictor._agents
        current_states = encoder_outputs["actors"][:, :n, -1]  # (B, N, 5)
        current_xy = current_states[..., :2]
        anchor_xy = trajectory_anchor(current_states, self.motion_prior)  # (B, N, 1 or M, 1 or T, 2)
        score_prior = mode_score_prior(current_states, self.motion_prior, encoder_outputs["actor_types"][:, :n])
        if self.motion_prior == "kinematic_fan_by_type_ego_cv":
            anchor_xy, score_prior = with_ego_on_constant_velocity(anchor_xy, score_prior, current_states)
        encoding, mask = encoder_outputs["encoding"], encoder_outputs["mask"]
        valid = ~mask[:, :n]
        valid[:, 0] = True  # the ego is always decoded: its plan is the product

        outputs: Tensors = {"agent_valid": valid}
        active = valid
        content, trajectories, scores = self.initial_predictor(anchor_xy, score_prior, encoding, mask, active)
        decodes = active.sum(dim=1)
        entropy = self._updated_entropy(current_xy.new_zeros(valid.shape), trajectories, scores, current_xy, active)
        self._record(outputs, 0, trajectories, scores, entropy, active)

        shared_future_encoder = self.interaction_stage[0].future_encoder if self.levels else None
        multi_futures = encoding.new_zeros(content.shape)
        encoded_last = active  # agents whose latest trajectories are not yet in ``multi_futures``
        for k in range(1, self.levels + 1):
            active = self.gate.next_active(active, entropy, k)
            if not bool(active.any()):  # everyone frozen: later levels carry the outputs, nothing to compute
                for level in range(k, self.levels + 1):
                    self._record(outputs, level, trajectories, scores, entropy, active)
                break
            # Future encodings are cached: the encoder is shared across levels and a frozen agent's trajectories do
            # not change, so only the agents decoded at level k-1 need encoding.
            packing = _Packing(encoded_last)
            if packing.count:
                encoded = shared_future_encoder(packing.gather(trajectories)[..., :2], packing.gather(current_xy))
                multi_futures = packing.scatter(multi_futures, encoded)
            stage = self.interaction_stage[k - 1]
            content, trajectories, scores = stage(
                anchor_xy, score_prior, multi_futures, trajectories, scores, content, encoding, mask, active
            )
            decodes = decodes + active.sum(dim=1)
            entropy = self._updated_entropy(entropy, trajectories, scores, current_xy, active)
            self._record(outputs, k, trajectories, scores, entropy, active)
            encoded_last = active
        outputs["agent_decodes"] = decodes
        return outputs, content[:, 0]

    def _updated_entropy(
        self,
        entropy: torch.Tensor,
        trajectories: torch.Tensor,
        scores: torch.Tensor,
        current_xy: torch.Tensor,
        decoded: torch.Tensor,
    ) -> torch.Tensor:
        """``(B, N)`` TE of a level's outputs: recomputed for the agents decoded at that level, ``entropy`` (the
        previous level's, zeros before level 0) for the others. A frozen agent's outputs are carried, hence its TE;
        padding agents, never decoded, keep 0."""
        packing = _Packing(decoded)
        if packing.count == 0:
            return entropy
        fresh = self.gate.entropy(
            packing.gather(trajectories), packing.gather(scores), packing.gather(current_xy), None
        )
        return packing.scatter(entropy, fresh)

    @staticmethod
    def _record(
        outputs: Tensors,
        k: int,
        trajectories: torch.Tensor,
        scores: torch.Tensor,
        entropy: torch.Tensor,
        active: torch.Tensor,
    ) -> None:
        outputs[f"level_{k}_interactions"] = trajectories
        outputs[f"level_{k}_scores"] = scores
        outputs[f"level_{k}_entropy"] = entropy
        outputs[f"level_{k}_active"] = active


#: Bounds the planner head's dynamics layer clamps its controls to (GameFormer-Planner's ``dynamics_layer``).
MAX_PLAN_ACCELERATION_MPS2 = 5.0
#: Curvature bound [1/m] (GameFormer-Planner calls it a steering limit in rad; it multiplies the speed into a yaw rate).
MAX_PLAN_CURVATURE_PER_M = 0.5


class NeuralPlanner(nn.Module):
    """Planner head: ego content fused with the route, decoded into 80 (acceleration, curvature) controls, rolled out
    with a unicycle model into an ego-frame ``(B, 80, 3)`` plan (x, y, heading).

    :meth:`controls` gives the raw controls (before the dynamics layer clamps them), :meth:`forward` the plan.
    """

    def __init__(self) -> None:
        super().__init__()
        self._future_len = FUTURE_STEPS
        self.route_fusion = CrossTransformer()
        self.plan_decoder = nn.Sequential(
            nn.Linear(512, 256), nn.ELU(), nn.Dropout(0.1), nn.Linear(256, self._future_len * 2)
        )
        self.route_encoder = VectorMapEncoder(3, 50)

    @staticmethod
    def dynamics_layer(controls: torch.Tensor, initial_state: torch.Tensor) -> torch.Tensor:
        """``(B, T, 2)`` controls (acceleration [m/s^2], curvature [1/m]) from the ``(B, >=5)`` initial state
        (x, y, heading, vx, vy; ego frame) -> ``(B, T, 3)`` plan."""
        dt = FUTURE_DT_S
        max_a = MAX_PLAN_ACCELERATION_MPS2
        max_d = MAX_PLAN_CURVATURE_PER_M
        vel_init = torch.hypot(initial_state[..., 3], initial_state[..., 4])
        vel = vel_init[:, None] + torch.cumsum(controls[..., 0].clamp(-max_a, max_a) * dt, dim=-1)
        vel = torch.clamp(vel, min=0)
        yaw_rate = controls[..., 1].clamp(-max_d, max_d) * vel
        yaw = initial_state[:, None, 2] + torch.cumsum(yaw_rate * dt, dim=-1)
        yaw = torch.fmod(yaw, 2 * torch.pi)
        x = initial_state[:, None, 0] + torch.cumsum(vel * torch.cos(yaw) * dt, dim=-1)
        y = initial_state[:, None, 1] + torch.cumsum(vel * torch.sin(yaw) * dt, dim=-1)
        return torch.stack((x, y, yaw), dim=-1)

    def controls(self, env_encoding: torch.Tensor, route_lanes: torch.Tensor) -> torch.Tensor:
        """The ego's ``(B, M, D)`` last-level content and the route -> raw ``(B, 80, 2)`` controls (unclamped)."""
        route_encoding, mask = self.route_encoder(route_lanes)
        mask[:, 0] = False
        route_encoding = self.route_fusion(env_encoding, route_encoding, route_encoding, mask)
        env_route_encoding = torch.cat([env_encoding, route_encoding], dim=-1).amax(dim=1)  # max over modes
        controls = self.plan_decoder(env_route_encoding).reshape(-1, self._future_len, 2)
        # under autocast the product is in reduced precision: the dynamics layer sums 80 steps of it in float32
        return controls.to(env_encoding.dtype)

    def forward(
        self, env_encoding: torch.Tensor, route_lanes: torch.Tensor, initial_state: torch.Tensor
    ) -> torch.Tensor:
        return self.dynamics_layer(self.controls(env_encoding, route_lanes), initial_state)


class GameFormer(nn.Module):
    """GameFormer with the TE gate. Defaults are GameFormer-Planner's nuPlan settings (3 encoder layers, levels 0..2).

    ``forward(inputs)`` takes the feature dict (see :mod:`nuplan_te_planner.features`) and returns
    ``(decoder_outputs, ego_plan)`` as GameFormer-Planner does; ``decoder_outputs`` holds the extra keys listed in
    :class:`Decoder` and ``plan_controls``, the planner head's raw ``(B, 80, 2)`` (acceleration [m/s^2], curvature
    [1/m]) before the dynamics layer clamps them (for a training penalty on controls beyond the clamp).

    ``motion_prior`` (:data:`~nuplan_te_planner.model.modules.MOTION_PRIORS`): ``"none"`` is GameFormer-Planner's
    decoder; ``"constant_velocity"`` predicts each agent's modes as offsets from its constant-velocity path,
    ``"kinematic_fan"`` mode m as offsets from the m-th path of a kinematic fan (see :class:`Decoder`; the same
    parameters, another meaning of the heads' outputs, so it is a training choice).
    """

    def __init__(
        self,
        encoder_layers: int = 3,
        decoder_levels: int = 2,
        modalities: int = 6,
        neighbors: int = 10,
        gate: Optional[GateConfig] = None,
        ego_always_valid: bool = True,
        trim_padding: bool = True,
        motion_prior: str = "none",
    ) -> None:
        super().__init__()
        #: Cut each batch's trailing padding before the encoder (:func:`trim_padding`; same outputs, less work).
        self.trim_padding = trim_padding
        self.encoder = Encoder(layers=encoder_layers, ego_always_valid=ego_always_valid)
        self.decoder = Decoder(neighbors, modalities, decoder_levels, gate, motion_prior)
        self.planner = NeuralPlanner()

    @property
    def neighbors(self) -> int:
        """Decoded neighbours (the agents after the ego in the decoder's outputs)."""
        return self.decoder.initial_predictor._agents - 1

    @property
    def motion_prior(self) -> str:
        """What the decoders' means are offsets from (:data:`~nuplan_te_planner.model.modules.MOTION_PRIORS`)."""
        return self.decoder.motion_prior

    @property
    def gate(self) -> TrajectoryEntropyGate:
        return self.decoder.gate

    def set_gate(self, gate: Optional[GateConfig]) -> None:
        """Replace the gate settings; None switches it off."""
        self.gate.configure(gate or GateConfig())

    def set_thresholds(self, thresholds: Optional[Sequence[float]]) -> None:
        """Change the TE thresholds ``[T^0, ..., T^{K-1}]`` (None: gate off), keeping the other gate settings."""
        self.gate.configure(replace(self.gate.config, thresholds=None if thresholds is None else tuple(thresholds)))

    def forward(self, inputs: Tensors) -> Tuple[Tensors, torch.Tensor]:
        if self.trim_padding:
            inputs = trim_padding(inputs, self.neighbors)
        encoder_outputs = self.encoder(inputs)
        initial_state = encoder_outputs["actors"][:, 0, -1]
        decoder_outputs, env_encoding = self.decoder(encoder_outputs)
        controls = self.planner.controls(env_encoding, encoder_outputs["route_lanes"])
        decoder_outputs["plan_controls"] = controls
        return decoder_outputs, self.planner.dynamics_layer(controls, initial_state)
