"""GameFormer-Planner compatibility: the official state dict loads strictly and, gate off, the outputs match."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from nuplan_te_planner.model import GameFormer, GateConfig, load_gameformer
from nuplan_te_planner.model.checkpoint import architecture_of, read_state_dict


@pytest.fixture(scope="module")
def reference(reference_files):
    io = np.load(reference_files / "gameformer_reference_io.npz")
    inputs = {k[len("input.") :]: torch.from_numpy(io[k]) for k in io.files if k.startswith("input.")}
    outputs = {k[len("output.") :]: torch.from_numpy(io[k]) for k in io.files if k.startswith("output.")}
    return reference_files / "gameformer_reference_state_dict.pth", inputs, outputs


def test_parameter_names_and_shapes_match_the_listing(reference):
    path, _, _ = reference
    listing = {}
    for line in (path.parent / "gameformer_reference_state_dict.txt").read_text().splitlines():
        name, shape, _ = line.split("\t")
        listing[name] = tuple(int(x) for x in shape.strip("()").split(",") if x.strip())
    ours = {k: tuple(v.shape) for k, v in GameFormer(encoder_layers=3, decoder_levels=2).state_dict().items()}
    assert ours == listing


def test_state_dict_loads_strictly_and_architecture_is_read(reference):
    path, _, _ = reference
    state = read_state_dict(path)
    assert architecture_of(state) == {
        "encoder_layers": 3,
        "decoder_levels": 2,
        "modalities": 6,
        "neighbors": 10,
        "motion_prior": "none",
    }
    GameFormer(encoder_layers=3, decoder_levels=2).load_state_dict(state, strict=True)


@pytest.mark.parametrize("gate", [None, GateConfig(thresholds=(-float("inf"), -float("inf")))])
def test_gate_off_outputs_match_the_official_model(reference, gate):
    path, inputs, expected = reference
    model = load_gameformer(path, gate=gate)
    with torch.no_grad():
        outputs, plan = model(inputs)
    real = outputs["agent_valid"]
    # scene 0 has 12 neighbours (10 decoded), scene 1 has 5
    assert real.sum(dim=1).tolist() == [11, 6]
    for k in range(3):
        got = outputs[f"level_{k}_interactions"][real]
        want = expected[f"level_{k}_interactions"][real]
        assert torch.allclose(got, want, atol=1e-4, rtol=0), f"level {k} trajectories differ"
        assert torch.allclose(
            outputs[f"level_{k}_scores"][real], expected[f"level_{k}_scores"][real], atol=1e-4, rtol=0
        )
    assert torch.allclose(plan, expected["plan"], atol=1e-4, rtol=0)


def test_the_agent_by_agent_oracle_matches_the_official_model_too(reference):
    """The tests' oracle for the gated decoder (benchmarks/per_agent_loop.py) is itself GameFormer-Planner's model."""
    from nuplan_te_planner.benchmarks.per_agent_loop import forward_per_agent

    path, inputs, expected = reference
    model = load_gameformer(path)
    with torch.no_grad():
        outputs, plan = forward_per_agent(model, inputs)
    real = outputs["agent_valid"]
    for k in range(3):
        for name in ("interactions", "scores"):
            got, want = outputs[f"level_{k}_{name}"][real], expected[f"level_{k}_{name}"][real]
            assert torch.allclose(got, want, atol=1e-4, rtol=0), f"level {k} {name} differ"
    assert torch.allclose(plan, expected["plan"], atol=1e-4, rtol=0)


def test_checkpoint_that_disagrees_with_the_config_is_refused(reference):
    path, _, _ = reference
    with pytest.raises(ValueError, match="has 2 decoder levels, the config asks for 3"):
        load_gameformer(path, decoder_levels=3)
