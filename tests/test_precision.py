"""The forward's precision: bfloat16 autocast in the planner step stays within centimetres of float32."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from nuplan_te_planner.features import FeatureBuilder
from nuplan_te_planner.model import load_gameformer
from nuplan_te_planner.model import precision as precision_module
from nuplan_te_planner.model.checkpoint import SHIPPED_CHECKPOINT
from nuplan_te_planner.model.precision import (
    autocast,
    autocast_weights_copy,
    has_native_bf16,
    inference_autocast_dtype,
    training_autocast_dtype,
)
from nuplan_te_planner.planner import PlannerConfig, TEPlanner
from nuplan_te_planner.scenarios import traffic_scene

CPU = torch.device("cpu")


@pytest.fixture(scope="module")
def shipped():
    return load_gameformer(str(SHIPPED_CHECKPOINT)).eval()


def test_precision_settings_resolve_to_an_autocast_dtype():
    assert inference_autocast_dtype("32", CPU) is None
    assert inference_autocast_dtype("bf16", CPU) == torch.bfloat16
    expected_auto = torch.bfloat16 if has_native_bf16(CPU) else None
    assert inference_autocast_dtype("auto", CPU) == expected_auto
    assert training_autocast_dtype("auto", CPU) is None  # training on CPUs stays in float32
    assert training_autocast_dtype("fp16", CPU) == torch.float16
    with pytest.raises(ValueError, match="precision"):
        inference_autocast_dtype("fp16", CPU)  # no float16 planner step: CPUs emulate it
    with pytest.raises(ValueError, match="precision"):
        PlannerConfig(precision="16")


def test_auto_stays_in_float32_where_bfloat16_is_not_native(monkeypatch):
    monkeypatch.setattr(precision_module, "has_native_bf16", lambda device: False)
    assert inference_autocast_dtype("auto", CPU) is None
    assert inference_autocast_dtype("bf16", CPU) == torch.bfloat16  # asked for: honoured (and logged as slow)


def test_a_bf16_forward_is_within_centimetres_of_float32_with_float32_outputs(shipped):
    shipped.set_thresholds(None)
    scene = traffic_scene(20, seed=1)
    inputs = FeatureBuilder().build(scene).tensors()
    with torch.inference_mode():
        reference, reference_plan = shipped(inputs)
        with autocast(torch.bfloat16, CPU):
            reduced, reduced_plan = shipped(inputs)
    valid = reference["agent_valid"][0]
    assert torch.equal(valid, reduced["agent_valid"][0])
    for k in range(3):
        key = f"level_{k}_interactions"
        assert reduced[key].dtype == torch.float32 and reduced[f"level_{k}_entropy"].dtype == torch.float32
        error_m = (reduced[key][0, valid, ..., :2] - reference[key][0, valid, ..., :2]).norm(dim=-1)
        assert torch.isfinite(error_m).all()
        assert float(error_m.mean()) < 0.1 and float(error_m.max()) < 1.5, (k, float(error_m.mean()))
    assert reduced["plan_controls"].dtype == torch.float32  # the dynamics layer integrates float32 controls
    plan_error_m = (reduced_plan[0, :, :2] - reference_plan[0, :, :2]).norm(dim=-1)
    assert 0 < float(plan_error_m.max()) < 0.5  # bfloat16 rounding, no more


def test_the_planner_step_runs_its_forward_in_the_configured_precision(shipped):
    scene = traffic_scene(20, seed=1)
    config = PlannerConfig(thresholds=None, candidate_sources=("planner_plan", "centerline"))
    plans = {}
    for precision in ("32", "bf16"):
        result = TEPlanner(shipped, config=dataclasses.replace(config, precision=precision)).plan(scene)
        assert result.trajectory.is_finite() and result.report.decision == "scored"
        report = result.report
        plans[precision] = report.candidate_poses[report.candidate_sources.index("planner_plan")]
    difference_m = np.linalg.norm(plans["bf16"][:, :2] - plans["32"][:, :2], axis=-1)
    assert 0 < difference_m.max() < 0.5


def test_the_weights_copy_computes_exactly_what_autocast_does_and_leaves_the_model_as_it_was(shipped):
    shipped.set_thresholds((5.0, 4.0))  # a gate that freezes agents: the copy must take the same decisions
    scene = traffic_scene(20, seed=1)
    inputs = FeatureBuilder().build(scene).tensors()
    assert autocast_weights_copy(shipped, None, CPU) is shipped  # float32: the model itself
    reduced = autocast_weights_copy(shipped, torch.bfloat16, CPU)
    linear_weights = [m.weight for m in reduced.modules() if isinstance(m, torch.nn.Linear)]
    assert linear_weights and all(w.dtype == torch.bfloat16 for w in linear_weights)
    assert all(p.dtype == torch.float32 for p in shipped.parameters())  # the original keeps its float32 weights
    with torch.inference_mode(), autocast(torch.bfloat16, CPU):
        expected, expected_plan = shipped(inputs)
        got, got_plan = reduced(inputs)
    assert torch.equal(got_plan, expected_plan)
    for key, value in expected.items():
        assert torch.equal(got[key], value), key
    shipped.set_thresholds(None)


def test_the_planner_runs_the_weights_copy_and_sets_its_thresholds_on_both(shipped):
    planner = TEPlanner(shipped, config=PlannerConfig(precision="bf16"))
    assert planner._forward_model is not planner.model
    planner.set_thresholds((3.0, 2.0))
    assert planner._forward_model.gate.config.thresholds == planner.model.gate.config.thresholds == (3.0, 2.0)
    assert TEPlanner(shipped, config=PlannerConfig(precision="32"))._forward_model is shipped
    shipped.set_thresholds(None)
