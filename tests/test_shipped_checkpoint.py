"""The checkpoint shipped in checkpoints/: what a first run loads. It must load strictly into the float32 model,
match its sha256, stay small, and be a trained model: on held-out Synth14 frames (a validation seed) its plan beats
constant velocity, and so do its forecasts of the other agents."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from nuplan_te_planner.model.checkpoint import SHIPPED_CHECKPOINT, file_sha256, load_gameformer, resolve_checkpoint
from nuplan_te_planner.scenarios.families import generate
from nuplan_te_planner.training import SampleSet, evaluate, synth14_sample_steps, synth14_samples
from nuplan_te_planner.training.trainer import constant_velocity_metrics

pytestmark = pytest.mark.skipif(not SHIPPED_CHECKPOINT.is_file(), reason="no checkpoint shipped in checkpoints/")


def test_the_shipped_checkpoint_is_the_default_and_sound(monkeypatch):
    monkeypatch.delenv("TE_GAMEFORMER_CHECKPOINT", raising=False)
    assert resolve_checkpoint() == str(SHIPPED_CHECKPOINT)
    assert SHIPPED_CHECKPOINT.stat().st_size < 26 * 2**20
    sidecar = SHIPPED_CHECKPOINT.with_name(SHIPPED_CHECKPOINT.name + ".sha256")
    assert sidecar.read_text().split()[0] == file_sha256(SHIPPED_CHECKPOINT)
    stored = torch.load(SHIPPED_CHECKPOINT, weights_only=True)
    assert all(v.dtype == torch.float16 for v in stored.values() if v.is_floating_point())
    model = load_gameformer(SHIPPED_CHECKPOINT)  # strict, digest checked
    assert all(p.dtype == torch.float32 for p in model.parameters())


def test_the_shipped_model_plans_better_than_constant_velocity_on_held_out_frames(tmp_path):
    samples = []
    for name in ("following_lane_with_lead", "starting_left_turn", "stopping_with_lead", "high_lateral_acceleration"):
        scenario = generate(name, 900)  # a validation seed: neither trained on nor the suite's
        samples += synth14_samples(scenario, synth14_sample_steps(scenario, 20))
    arrays = {k: torch.from_numpy(np.stack([s.arrays[k] for s in samples])) for k in samples[0].arrays}
    arrays["neighbor_agents_future"] = arrays["neighbor_agents_future"][:, :10]
    held_out = SampleSet(arrays, [s.name for s in samples])
    model = load_gameformer(SHIPPED_CHECKPOINT)
    ours, baseline = evaluate(model, held_out), constant_velocity_metrics(held_out)
    assert ours["planner_ade"] < baseline["planner_ade"]
    assert ours["planner_fde"] < baseline["planner_fde"]
    # its best of six forecasts of the other agents beat constant velocity's one
    assert ours["predictor_ade"] < baseline["predictor_ade"]
    assert ours["predictor_fde"] < baseline["predictor_fde"]
