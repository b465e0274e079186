"""Loading GameFormer-Planner checkpoints (plain state dicts saved with ``torch.save``)."""

from __future__ import annotations

import os
import re
from typing import Dict, Mapping, Optional, Union

import torch

from nuplan_te_planner.model.gameformer import GameFormer
from nuplan_te_planner.model.gate import GateConfig

StateDict = Dict[str, torch.Tensor]

_ENCODER_LAYER = re.compile(r"^encoder\.fusion_encoder\.layers\.(\d+)\.")
_LEVEL = re.compile(r"^decoder\.interaction_stage\.(\d+)\.")


def read_state_dict(path: Union[str, os.PathLike]) -> StateDict:
    """Read a checkpoint file; accepts a plain state dict or a dict holding one under ``state_dict``/``model``."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"checkpoint {os.fspath(path)!r} does not exist (see checkpoints/README.md)")
    loaded = torch.load(path, map_location="cpu", weights_only=True)
    if isinstance(loaded, Mapping):
        for key in ("state_dict", "model_state_dict", "model"):
            inner = loaded.get(key)
            if isinstance(inner, Mapping):
                loaded = inner
                break
    if not isinstance(loaded, Mapping) or not all(isinstance(v, torch.Tensor) for v in loaded.values()):
        raise ValueError(f"checkpoint {os.fspath(path)!r} is not a state dict of tensors")
    return dict(loaded)


def architecture_of(state_dict: Mapping[str, torch.Tensor]) -> Dict[str, int]:
    """Encoder layers, interaction levels, modes and neighbours that a GameFormer state dict was trained with."""
    layers = {int(m.group(1)) for k in state_dict for m in [_ENCODER_LAYER.match(k)] if m}
    levels = {int(m.group(1)) for k in state_dict for m in [_LEVEL.match(k)] if m}
    try:
        modes = state_dict["decoder.initial_predictor.multi_modal_query_embedding.weight"].shape[0]
        agents = state_dict["decoder.initial_predictor.agent_query_embedding.weight"].shape[0]
    except KeyError as missing:
        raise ValueError(f"not a GameFormer state dict: no {missing.args[0]!r}") from None
    return {
        "encoder_layers": len(layers),
        "decoder_levels": len(levels),
        "modalities": int(modes),
        "neighbors": int(agents) - 1,
    }


def load_gameformer(
    path: Union[str, os.PathLike],
    *,
    encoder_layers: Optional[int] = None,
    decoder_levels: Optional[int] = None,
    gate: Optional[GateConfig] = None,
    ego_always_valid: bool = True,
    device: Union[str, torch.device] = "cpu",
) -> GameFormer:
    """Build a :class:`GameFormer` matching a checkpoint, load it strictly and put it in eval mode.

    ``encoder_layers`` / ``decoder_levels``, when given, must agree with the checkpoint (a clear error otherwise).
    """
    state_dict = read_state_dict(path)
    arch = architecture_of(state_dict)
    for name, wanted in (("encoder_layers", encoder_layers), ("decoder_levels", decoder_levels)):
        if wanted is not None and wanted != arch[name]:
            raise ValueError(
                f"checkpoint {os.fspath(path)!r} has {arch[name]} {name.replace('_', ' ')}, "
                f"the config asks for {wanted}"
            )
    model = GameFormer(gate=gate, ego_always_valid=ego_always_valid, **arch)
    model.load_state_dict(state_dict, strict=True)
    return model.to(device).eval()
