"""What a precision setting means for GameFormer's arithmetic, in training and in the planner step.

Reduced precision is ``torch.autocast``: matrix products, the attention and (where the hardware computes them
natively) the LSTMs in bfloat16 or float16, layer norms, softmaxes and the decoders' outputs in float32. The weights
stay as they are (a float32 model; the checkpoint's float16 values are exact in float32).

* Training (:class:`~nuplan_te_planner.training.trainer.TrainConfig`): :data:`TRAINING_PRECISIONS`; ``"auto"`` is
  bf16 on a GPU that has it, else fp16, and float32 on CPUs.
* The planner step (:class:`~nuplan_te_planner.planner.PlannerConfig`): :data:`INFERENCE_PRECISIONS`; ``"bf16"``
  runs the forward under bfloat16 autocast, ``"auto"`` does so where the device computes bfloat16 natively
  (:func:`has_native_bf16`: a GPU with bf16, an x86 CPU with AVX512-BF16 or AMX) and stays in float32 elsewhere,
  where emulated bfloat16 would be slower than float32. The outputs differ from float32's by bfloat16's rounding
  (centimetres at 8 s; docs/benchmarks.md), so the exactness tests and the recorded steps run in float32.
"""

from __future__ import annotations

import contextlib
import copy
import functools
import logging
from typing import ContextManager, Optional

import torch
from torch import nn

logger = logging.getLogger(__name__)

#: Precision settings of training: float32, bfloat16 / float16 autocast, or the device's best (``"auto"``).
TRAINING_PRECISIONS = ("32", "bf16", "fp16", "auto")
#: Precision settings of the planner step: float32 (default), bfloat16 autocast, or bfloat16 where it is native.
INFERENCE_PRECISIONS = ("32", "bf16", "auto")


@functools.cache
def has_native_bf16(device: torch.device) -> bool:
    """Whether ``device`` computes bfloat16 matrix products in hardware (a CUDA GPU with bf16; on the CPU, oneDNN's
    bf16 kernels: AVX512-BF16 or AMX). Elsewhere bfloat16 is emulated and slower than float32."""
    if device.type == "cuda":
        return bool(torch.cuda.is_available() and torch.cuda.is_bf16_supported())
    if device.type != "cpu":
        return False
    mkldnn = getattr(torch.ops, "mkldnn", None)
    check = getattr(mkldnn, "_is_mkldnn_bf16_supported", None) if mkldnn is not None else None
    if check is None:  # an old torch without the query: no native kernels assumed
        return False
    return bool(torch.backends.mkldnn.is_available() and check())


def training_autocast_dtype(precision: str, device: torch.device) -> Optional[torch.dtype]:
    """The autocast dtype of a training precision (:data:`TRAINING_PRECISIONS`) on ``device`` (None: float32)."""
    if precision not in TRAINING_PRECISIONS:
        raise ValueError(f"precision must be one of {TRAINING_PRECISIONS}, got {precision!r}")
    if precision == "auto":
        if device.type != "cuda":
            return None
        return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
    return {"32": None, "bf16": torch.bfloat16, "fp16": torch.float16}[precision]


def inference_autocast_dtype(precision: str, device: torch.device) -> Optional[torch.dtype]:
    """The autocast dtype of a planner precision (:data:`INFERENCE_PRECISIONS`) on ``device`` (None: float32).

    ``"bf16"`` on a device without native bfloat16 is honoured (the outputs are what a native device gives) and
    logged as slower than float32."""
    if precision not in INFERENCE_PRECISIONS:
        raise ValueError(f"precision must be one of {INFERENCE_PRECISIONS}, got {precision!r}")
    if precision == "32":
        return None
    native = has_native_bf16(device)
    if precision == "auto":
        return torch.bfloat16 if native else None
    if not native:
        logger.warning("precision bf16 on %s without native bfloat16: emulated, slower than float32", device)
    return torch.bfloat16


def autocast(dtype: Optional[torch.dtype], device: torch.device) -> ContextManager:
    """``torch.autocast`` on ``device`` in ``dtype``; a no-op context for None (float32)."""
    if dtype is None:
        return contextlib.nullcontext()
    return torch.autocast(device.type, dtype=dtype)


def autocast_weights_copy(model: nn.Module, dtype: Optional[torch.dtype], device: torch.device) -> nn.Module:
    """``model`` itself for float32 (None); else a copy whose weights that autocast casts to ``dtype`` at every
    forward (the linear layers' and the attention projections', and the LSTMs' where they run in ``dtype``: a GPU,
    or a CPU with native bfloat16) are cast once. Under :func:`autocast` the copy computes exactly what ``model``
    does (autocast's casts round to nearest, as this one) without the per-forward weight casts (~0.5 ms of a
    ~17 ms bfloat16 forward on a dense recorded scene, docs/benchmarks.md); biases, layer norms and embeddings stay
    float32 (a product added to its bias outside a linear rounds as under autocast)."""
    if dtype is None:
        return model
    lstm_in_dtype = device.type == "cuda" or (dtype == torch.bfloat16 and has_native_bf16(device))
    reduced = copy.deepcopy(model)
    for module in reduced.modules():
        if isinstance(module, nn.Linear):
            names = ("weight",)  # biases stay: a weight's product may be added to its bias outside a linear
        elif isinstance(module, nn.MultiheadAttention):
            names = ("in_proj_weight",)
        elif lstm_in_dtype and isinstance(module, nn.LSTM):
            names = tuple(name for name, _ in module.named_parameters(recurse=False) if name.startswith("weight"))
        else:
            continue
        for name in names:
            parameter = getattr(module, name)
            if parameter is not None:
                parameter.data = parameter.data.to(dtype)
    return reduced
