"""GameFormer's decoder in GameFormer-Planner's order of work, one agent per call, with the TE gate.

GameFormer-Planner's ``predictor.py`` decodes agent by agent: at level 0 each agent's queries attend to the scene on
their own, and at each level ``k >= 1`` the call for agent ``i`` encodes every agent's level ``k-1`` futures, runs the
interaction encoder over them, projects the scene's keys and values and decodes agent ``i`` (official code recomputes
all of that per agent). This module does the same work in the same order, on the weights of a
:class:`~nuplan_te_planner.model.GameFormer` (written from the paper and the model's parameter layout, not copied),
and applies the model's own gate (:class:`~nuplan_te_planner.model.gate.TrajectoryEntropyGate`) between levels: a
frozen agent's call is skipped.

Two uses, neither on the planner's path:

* the benchmark (``model_bench --per-agent-loop``) measures what the gate saves when every agent-decode carries its
  own share of the per-level work, the structure the official implementation (and the paper's timing) has;
* the tests use it as an independent oracle for the batched gated decoder: same gate, same weights, no packing.

Loops run over the ``1 + neighbours`` decoded agents (11), each call batched over the scenes that decode that agent.
Padding agents are skipped, as in the batched decoder.
"""

from __future__ import annotations

from typing import Dict, Tuple

import torch

from nuplan_te_planner.model import GameFormer
from nuplan_te_planner.model.gameformer import Decoder
from nuplan_te_planner.model.modules import FUTURE_STEPS, GMMPredictor

Tensors = Dict[str, torch.Tensor]


Level = Tuple[torch.Tensor, torch.Tensor, torch.Tensor]  # content (B, N, M, D), trajectories (B, N, M, T, 4), scores


def _store(
    level: Level, head: GMMPredictor, decoded: torch.Tensor, scenes: torch.Tensor, agent: int, current_xy: torch.Tensor
) -> None:
    """Run the Gaussian head on agent ``agent``'s ``(b', M, D)`` decoded content in ``scenes`` and write content,
    trajectories (the head predicts offsets from the agent's current position) and scores into ``level``."""
    content, trajectories, scores = level
    traj, score = head(decoded)
    start = current_xy[scenes, agent, None, None]
    content[scenes, agent] = decoded
    trajectories[scenes, agent] = torch.cat([traj[..., :2] + start, traj[..., 2:]], dim=-1)
    scores[scenes, agent] = score


def _level_0(
    decoder: Decoder, current_xy: torch.Tensor, encoding: torch.Tensor, mask: torch.Tensor, decode: torch.Tensor
) -> Level:
    stage = decoder.initial_predictor
    b, n, m = decode.shape[0], decode.shape[1], decoder.modalities
    level = (
        encoding.new_zeros((b, n, m, encoding.shape[-1])),
        encoding.new_zeros((b, n, m, FUTURE_STEPS, 4)),
        encoding.new_zeros((b, n, m)),
    )
    mode_query = stage.multi_modal_query_embedding.weight  # (M, D)
    for i in range(n):
        scenes = decode[:, i].nonzero(as_tuple=True)[0]
        if scenes.numel() == 0:
            continue
        query = encoding[scenes, i, None] + mode_query[None] + stage.agent_query_embedding.weight[i]  # (b', M, D)
        scene_encoding = encoding[scenes]
        decoded = stage.query_encoder(query, scene_encoding, scene_encoding, mask[scenes])
        _store(level, stage.predictor, decoded, scenes, i, current_xy)
    return level


def _level_k(
    decoder: Decoder,
    k: int,
    current_xy: torch.Tensor,
    previous: Level,
    encoding: torch.Tensor,
    mask: torch.Tensor,
    decode: torch.Tensor,
) -> Level:
    stage = decoder.interaction_stage[k - 1]
    level = tuple(x.clone() for x in previous)  # frozen agents keep their level k-1 outputs
    n = decode.shape[1]
    for i in range(n):
        scenes = decode[:, i].nonzero(as_tuple=True)[0]
        if scenes.numel() == 0:
            continue
        last_content, last_trajectories, last_scores = (x[scenes] for x in previous)
        multi_futures = stage.future_encoder(last_trajectories[..., :2], current_xy[scenes])  # (b', N, M, D)
        futures = (multi_futures * last_scores.softmax(-1).unsqueeze(-1)).mean(dim=2)
        agent_mask = mask[scenes, :n]
        interaction = stage.interaction_encoder(futures, agent_mask)
        key_value = torch.cat([interaction, encoding[scenes]], dim=1)
        key_mask = torch.cat([agent_mask, mask[scenes]], dim=1).clone()
        key_mask[:, i] = True  # an agent does not see its own previous-level future
        decoded = stage.query_encoder(last_content[:, i] + multi_futures[:, i], key_value, key_value, key_mask)
        _store(level, stage.decoder, decoded, scenes, i, current_xy)
    return level


def decode_per_agent(decoder: Decoder, encoder_outputs: Tensors) -> Tuple[Tensors, torch.Tensor]:
    """:meth:`Decoder.forward`'s outputs (the same keys) computed agent by agent; the decoder's gate decides who is
    decoded at each level."""
    n = decoder.initial_predictor._agents
    current_xy = encoder_outputs["actors"][:, :n, -1, :2]
    encoding, mask = encoder_outputs["encoding"], encoder_outputs["mask"]
    valid = ~mask[:, :n]
    valid[:, 0] = True
    outputs: Tensors = {"agent_valid": valid}
    active = valid
    level = _level_0(decoder, current_xy, encoding, mask, active)
    decodes = active.sum(dim=1)
    for k in range(decoder.levels + 1):
        if k:  # the gate reads the TE of level k-1
            active = decoder.gate.next_active(active, outputs[f"level_{k - 1}_entropy"], k)
            level = _level_k(decoder, k, current_xy, level, encoding, mask, active)
            decodes = decodes + active.sum(dim=1)
        outputs[f"level_{k}_interactions"], outputs[f"level_{k}_scores"] = level[1], level[2]
        outputs[f"level_{k}_entropy"] = decoder.gate.entropy(level[1], level[2], current_xy, valid)
        outputs[f"level_{k}_active"] = active
    outputs["agent_decodes"] = decodes
    return outputs, level[0][:, 0]


def forward_per_agent(model: GameFormer, inputs: Tensors) -> Tuple[Tensors, torch.Tensor]:
    """:meth:`GameFormer.forward` with :func:`decode_per_agent` as the decoder: ``(decoder_outputs, ego_plan)``."""
    encoder_outputs = model.encoder(inputs)
    outputs, ego_content = decode_per_agent(model.decoder, encoder_outputs)
    controls = model.planner.controls(ego_content, encoder_outputs["route_lanes"])
    outputs["plan_controls"] = controls
    return outputs, model.planner.dynamics_layer(controls, encoder_outputs["actors"][:, 0, -1])
