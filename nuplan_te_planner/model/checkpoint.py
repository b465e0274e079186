"""Loading GameFormer-Planner checkpoints (plain state dicts saved with ``torch.save``), and which one to load.

:func:`resolve_checkpoint` is the one place that says which weights a planner runs: an explicit path, the
``TE_GAMEFORMER_CHECKPOINT`` environment variable, the checkpoint shipped in ``checkpoints/`` (a Synth14 model,
see ``checkpoints/MODEL_CARD.md``), or, asked for by name (``"random"``), random weights for smoke runs.
A ``<checkpoint>.sha256`` file beside a checkpoint is verified before it is loaded.
"""

from __future__ import annotations

import hashlib
import logging
import os
import pickle
import re
from pathlib import Path
from typing import Dict, Mapping, Optional, Union

import torch

from nuplan_te_planner.model.gameformer import GameFormer
from nuplan_te_planner.model.gate import GateConfig

logger = logging.getLogger(__name__)

#: The checkpoint shipped with the repository (Synth14 training; not a nuPlan model).
SHIPPED_CHECKPOINT = Path(__file__).resolve().parents[2] / "checkpoints" / "synth14_gameformer.pth"
#: The TE gate calibrated for the shipped checkpoint (``te-planner calibrate --fractions 0.55 0.55``: 55% of the active
#: neighbours frozen before each level on the validation seeds; checkpoints/MODEL_CARD.md). The paper's thresholds are
#: for nuPlan models.
SHIPPED_CHECKPOINT_THRESHOLDS = (2959.606, 47484.2891)
#: The same checkpoint's gate calibrated on frames of recorded logs (``te-planner calibrate --fractions 0.4 0.4`` on
#: the real validation files; checkpoints/MODEL_CARD.md, "On recorded traffic"): the real frames' TE is ~70 times
#: Synth14's, so the Synth14 thresholds freeze almost no one there. ``--thresholds reallogs``, ``--preset reallogs``,
#: the ``te_gameformer_reallogs`` preset.
SHIPPED_CHECKPOINT_REALLOG_THRESHOLDS = (135070.5312, 127436.1367)
#: The checkpoint value that asks for random weights (smoke runs).
RANDOM_WEIGHTS = "random"
CHECKPOINT_ENV = "TE_GAMEFORMER_CHECKPOINT"


def resolve_checkpoint(checkpoint: Optional[Union[str, os.PathLike]] = None) -> Optional[str]:
    """The checkpoint to load: ``checkpoint`` when given, else ``$TE_GAMEFORMER_CHECKPOINT``, else the shipped one.

    :return: a path, or None for random weights (only when asked for with :data:`RANDOM_WEIGHTS`, logged as a
        warning).
    :raises FileNotFoundError: when nothing names a checkpoint and none is shipped (an installation without
        ``checkpoints/``): the error says how to choose one.
    """
    chosen = os.fspath(checkpoint) if checkpoint else os.environ.get(CHECKPOINT_ENV) or None
    if chosen is None:
        if not SHIPPED_CHECKPOINT.is_file():
            raise FileNotFoundError(
                f"no checkpoint given and none shipped at {SHIPPED_CHECKPOINT}: pass a GameFormer-Planner state dict "
                f"(--checkpoint PATH, ${CHECKPOINT_ENV}) or {RANDOM_WEIGHTS!r} for random weights"
            )
        return str(SHIPPED_CHECKPOINT)
    if chosen == RANDOM_WEIGHTS:
        logger.warning("GameFormer runs with RANDOM weights (asked for): its modes and forecasts are noise")
        return None
    return chosen


def file_sha256(path: Union[str, os.PathLike]) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def verify_sha256(path: Union[str, os.PathLike], expected: Optional[str] = None) -> None:
    """Check ``path`` against ``expected`` or, when not given, the ``<path>.sha256`` file beside it (if any).

    :raises ValueError: naming the file when the digest differs (a damaged or replaced checkpoint).
    """
    if expected is None:
        sidecar = Path(os.fspath(path) + ".sha256")
        if not sidecar.is_file():
            return
        expected = sidecar.read_text().split()[0] if sidecar.read_text().split() else ""
    actual = file_sha256(path)
    if actual != expected.strip().lower():
        raise ValueError(
            f"checkpoint {os.fspath(path)!r} is damaged or not the expected one: sha256 {actual}, expected {expected}"
        )


StateDict = Dict[str, torch.Tensor]

_ENCODER_LAYER = re.compile(r"^encoder\.fusion_encoder\.layers\.(\d+)\.")
_LEVEL = re.compile(r"^decoder\.interaction_stage\.(\d+)\.")


def write_half_checkpoint(source: Union[str, os.PathLike], target: Union[str, os.PathLike]) -> str:
    """Store a GameFormer state dict with its floating-point tensors in float16 (half the size; it loads into the
    float32 model) and its sha256 in ``<target>.sha256``; returns the digest."""
    state = read_state_dict(source)
    architecture_of(state)  # refuse anything that is not a GameFormer state dict
    half = {k: v.half() if v.is_floating_point() else v for k, v in state.items()}
    partial = os.fspath(target) + ".partial"
    torch.save(half, partial)
    os.replace(partial, target)
    digest = file_sha256(target)
    Path(os.fspath(target) + ".sha256").write_text(f"{digest}  {Path(target).name}\n")
    return digest


def read_state_dict(path: Union[str, os.PathLike], sha256: Optional[str] = None) -> StateDict:
    """Read a checkpoint file; accepts a plain state dict or a dict holding one under ``state_dict``/``model``.

    :param sha256: the expected digest; default: the ``<path>.sha256`` file beside it, if there is one.
    :raises FileNotFoundError: no such file; ``ValueError`` (naming the path): a digest that differs, a file that is
        empty, truncated or not a checkpoint, or one that holds no state dict of tensors.
    """
    if not os.path.isfile(path):
        raise FileNotFoundError(f"checkpoint {os.fspath(path)!r} does not exist (see checkpoints/README.md)")
    verify_sha256(path, sha256)
    try:
        loaded = torch.load(path, map_location="cpu", weights_only=True)
    except (RuntimeError, EOFError, ValueError, OSError, AttributeError, IndexError, pickle.UnpicklingError) as error:
        # torch.load's errors on damaged files vary (an EOF, a zip error, an unpickling error suggesting
        # weights_only=False): say what it means, with the path
        if isinstance(error, pickle.UnpicklingError):  # its message advises weights_only=False: not for a damaged file
            reason = "not a file of tensors that torch.load(weights_only=True) reads"
        else:
            reason = str(error).splitlines()[0] if str(error) else type(error).__name__
        raise ValueError(f"checkpoint {os.fspath(path)!r} is corrupt or not a checkpoint ({reason})") from error
    if isinstance(loaded, Mapping):
        for key in ("state_dict", "model_state_dict", "model"):
            inner = loaded.get(key)
            if isinstance(inner, Mapping):
                loaded = inner
                break
    if not isinstance(loaded, Mapping) or not all(isinstance(v, torch.Tensor) for v in loaded.values()):
        raise ValueError(f"checkpoint {os.fspath(path)!r} is not a state dict of tensors")
    return dict(loaded)


#: The buffer that marks a decoder trained with the constant-velocity motion prior (``GameFormer(motion_prior=...)``).
CONSTANT_VELOCITY_PRIOR_KEY = "decoder.constant_velocity_prior"
#: The buffer that marks a decoder trained with the kinematic-fan motion prior.
KINEMATIC_FAN_PRIOR_KEY = "decoder.kinematic_fan_prior"
#: The buffer that marks a decoder trained with the kinematic-fan motion prior and mode scores per agent type.
KINEMATIC_FAN_BY_TYPE_PRIOR_KEY = "decoder.kinematic_fan_by_type_prior"
#: The buffer that marks a decoder with the neighbours on the per-type kinematic fan and the ego on constant velocity.
KINEMATIC_FAN_BY_TYPE_EGO_CV_PRIOR_KEY = "decoder.kinematic_fan_by_type_ego_cv_prior"
#: Each motion prior but ``"none"`` and the state-dict key of the buffer that marks it.
MOTION_PRIOR_KEYS = {
    "constant_velocity": CONSTANT_VELOCITY_PRIOR_KEY,
    "kinematic_fan": KINEMATIC_FAN_PRIOR_KEY,
    "kinematic_fan_by_type": KINEMATIC_FAN_BY_TYPE_PRIOR_KEY,
    "kinematic_fan_by_type_ego_cv": KINEMATIC_FAN_BY_TYPE_EGO_CV_PRIOR_KEY,
}


def motion_prior_of(state_dict: Mapping[str, torch.Tensor]) -> str:
    """The motion prior a GameFormer state dict was trained with (``"none"`` without a prior's buffer)."""
    marked = [prior for prior, key in MOTION_PRIOR_KEYS.items() if key in state_dict]
    if len(marked) > 1:
        raise ValueError(f"a state dict marked with two motion priors: {marked}")
    return marked[0] if marked else "none"


def architecture_of(state_dict: Mapping[str, torch.Tensor]) -> Dict[str, Union[int, str]]:
    """Encoder layers, interaction levels, modes, neighbours and motion prior that a GameFormer state dict was
    trained with (the keyword arguments of :class:`GameFormer` that rebuild it)."""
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
        "motion_prior": motion_prior_of(state_dict),
    }


def load_gameformer(
    path: Union[str, os.PathLike],
    *,
    encoder_layers: Optional[int] = None,
    decoder_levels: Optional[int] = None,
    gate: Optional[GateConfig] = None,
    ego_always_valid: bool = True,
    device: Union[str, torch.device] = "cpu",
    sha256: Optional[str] = None,
) -> GameFormer:
    """Build a float32 :class:`GameFormer` matching a checkpoint (float32 or float16), load it strictly and put it
    in eval mode.

    ``encoder_layers`` / ``decoder_levels``, when given, must agree with the checkpoint (a clear error otherwise).
    ``sha256`` (or a ``<path>.sha256`` file) is verified first.
    """
    state_dict = read_state_dict(path, sha256)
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
