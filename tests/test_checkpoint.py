"""Checkpoint reading without the reference files: round trip, wrapped dicts, clear errors."""

from __future__ import annotations

import pytest
import torch

from nuplan_te_planner.model import GameFormer, load_gameformer


def test_round_trip_of_a_saved_state_dict(tmp_path, model, inputs):
    path = tmp_path / "model.pth"
    torch.save(model.state_dict(), path)
    loaded = load_gameformer(path)
    with torch.no_grad():
        a, plan_a = model(inputs)
        b, plan_b = loaded(inputs)
    assert torch.equal(a["level_2_interactions"], b["level_2_interactions"]) and torch.equal(plan_a, plan_b)


def test_state_dict_wrapped_in_a_training_checkpoint_is_accepted(tmp_path, model):
    path = tmp_path / "wrapped.pth"
    torch.save({"state_dict": model.state_dict(), "epoch": torch.tensor(3)}, path)
    assert isinstance(load_gameformer(path), GameFormer)


def test_missing_file_and_wrong_content_give_clear_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_gameformer(tmp_path / "absent.pth")
    path = tmp_path / "other.pth"
    torch.save({"weight": torch.zeros(3)}, path)
    with pytest.raises(ValueError, match="not a GameFormer state dict"):
        load_gameformer(path)


def test_architecture_is_taken_from_the_checkpoint(tmp_path):
    torch.manual_seed(0)
    small = GameFormer(encoder_layers=1, decoder_levels=1)
    path = tmp_path / "small.pth"
    torch.save(small.state_dict(), path)
    loaded = load_gameformer(path)
    assert len(loaded.encoder.fusion_encoder.layers) == 1 and loaded.decoder.levels == 1
    with pytest.raises(ValueError, match="has 1 encoder layers, the config asks for 3"):
        load_gameformer(path, encoder_layers=3)
