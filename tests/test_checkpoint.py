"""Checkpoint reading without the reference files: round trip, wrapped dicts, clear errors."""

from __future__ import annotations

import copy

import pytest
import torch

from nuplan_te_planner.model import GameFormer, load_gameformer


def test_round_trip_of_a_saved_state_dict(tmp_path, model, inputs):
    path = tmp_path / "model.pth"
    torch.save(model.state_dict(), path)
    loaded = load_gameformer(path)
    loaded.set_gate(model.gate.config)  # the gate's settings are the planner's, not the state dict's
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


def test_damaged_files_name_the_path_and_say_what_they_are(tmp_path, model):
    empty = tmp_path / "empty.pth"
    empty.write_bytes(b"")
    noise = tmp_path / "noise.pth"
    noise.write_bytes(bytes(range(256)) * 64)
    good = tmp_path / "good.pth"
    torch.save(model.state_dict(), good)
    truncated = tmp_path / "truncated.pth"
    truncated.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    for path in (empty, noise, truncated):
        with pytest.raises(ValueError, match="corrupt or not a checkpoint") as error:
            load_gameformer(path)
        assert str(path) in str(error.value) and "weights_only=False" not in str(error.value)


def test_a_checkpoint_that_differs_from_its_sha256_is_refused(tmp_path, model):
    from nuplan_te_planner.model.checkpoint import file_sha256

    path = tmp_path / "model.pth"
    torch.save(model.state_dict(), path)
    (tmp_path / "model.pth.sha256").write_text(f"{file_sha256(path)}  model.pth\n")
    load_gameformer(path)  # matches
    data = bytearray(path.read_bytes())
    for i in range(64):  # flipped bytes inside the weights: torch.load alone would not notice
        data[len(data) // 2 + 997 * i] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(ValueError, match="damaged or not the expected one"):
        load_gameformer(path)
    with pytest.raises(ValueError, match="damaged"):
        load_gameformer(path, sha256="0" * 64)


def test_a_float16_state_dict_loads_into_the_float32_model(tmp_path, model, inputs):
    path = tmp_path / "half.pth"
    torch.save({k: v.half() if v.is_floating_point() else v for k, v in model.state_dict().items()}, path)
    loaded = load_gameformer(path)
    assert all(p.dtype == torch.float32 for p in loaded.parameters())
    rounded = {k: v.half().float() if v.is_floating_point() else v for k, v in model.state_dict().items()}
    assert all(torch.equal(loaded.state_dict()[k], rounded[k]) for k in rounded)


def test_which_checkpoint_runs(tmp_path, monkeypatch, caplog):
    import logging

    from nuplan_te_planner.model import checkpoint

    monkeypatch.delenv(checkpoint.CHECKPOINT_ENV, raising=False)
    assert checkpoint.resolve_checkpoint("given.pth") == "given.pth"
    monkeypatch.setenv(checkpoint.CHECKPOINT_ENV, "from_env.pth")
    assert checkpoint.resolve_checkpoint() == "from_env.pth"
    monkeypatch.delenv(checkpoint.CHECKPOINT_ENV)
    monkeypatch.setattr(checkpoint, "SHIPPED_CHECKPOINT", tmp_path / "shipped.pth")
    with pytest.raises(FileNotFoundError, match="none shipped"):
        checkpoint.resolve_checkpoint()
    (tmp_path / "shipped.pth").write_bytes(b"x")
    assert checkpoint.resolve_checkpoint() == str(tmp_path / "shipped.pth")
    with caplog.at_level(logging.WARNING, logger="nuplan_te_planner.model.checkpoint"):
        assert checkpoint.resolve_checkpoint("random") is None
    assert "RANDOM weights" in caplog.text


def test_export_checkpoint_writes_float16_and_its_digest(tmp_path, model, capsys):
    from nuplan_te_planner.cli import main

    source, target = tmp_path / "best.pth", tmp_path / "shipped.pth"
    torch.save(model.state_dict(), source)
    assert main(["export-checkpoint", str(source), str(target)]) == 0
    assert "sha256" in capsys.readouterr().out
    stored = torch.load(target, weights_only=True)
    assert all(v.dtype == torch.float16 for v in stored.values() if v.is_floating_point())
    assert target.stat().st_size < 0.6 * source.stat().st_size
    load_gameformer(target)  # verifies the digest beside it
    assert main(["export-checkpoint", str(tmp_path / "none.pth"), str(target)]) == 2


def test_a_constant_velocity_model_starts_every_mode_on_the_constant_velocity_path(model, inputs):
    from nuplan_te_planner.model.modules import FUTURE_DT_S
    from nuplan_te_planner.training.trainer import with_motion_prior

    converted = with_motion_prior(model, "constant_velocity").eval()
    assert converted.motion_prior == "constant_velocity" and model.motion_prior == "none"
    with torch.no_grad():
        outputs, _ = converted(inputs)
        original, _ = model(inputs)
    current = torch.cat([inputs["ego_agent_past"][:, None, -1, :5], inputs["neighbor_agents_past"][:, :10, -1, :5]], 1)
    times_s = torch.arange(1, 81) * FUTURE_DT_S
    expected = current[:, :, None, None, :2] + current[:, :, None, None, 3:5] * times_s[:, None]  # (B, N, 1, 80, 2)
    valid = outputs["agent_valid"]
    for level in range(3):
        means = outputs[f"level_{level}_interactions"][..., :2]
        assert torch.allclose(means[valid], expected.expand_as(means)[valid], atol=1e-4), level
        # the log-sigmas keep the weights they had: the level-0 ones are the original model's
    assert torch.equal(outputs["level_0_interactions"][..., 2:], original["level_0_interactions"][..., 2:])


def test_the_motion_prior_travels_with_the_checkpoint(tmp_path, model, inputs):
    from nuplan_te_planner.model.checkpoint import architecture_of, read_state_dict, write_half_checkpoint
    from nuplan_te_planner.training.trainer import with_motion_prior

    converted = with_motion_prior(model, "constant_velocity").eval()
    path = tmp_path / "cv.pth"
    torch.save(converted.state_dict(), path)
    assert architecture_of(read_state_dict(path))["motion_prior"] == "constant_velocity"
    half = tmp_path / "cv_half.pth"
    write_half_checkpoint(path, half)
    for saved in (path, half):
        loaded = load_gameformer(saved)
        assert loaded.motion_prior == "constant_velocity"
    with torch.no_grad():
        a, _ = converted(inputs)
        b, _ = load_gameformer(path)(inputs)
    assert torch.equal(a["level_2_interactions"], b["level_2_interactions"])
    # GameFormer-Planner's own model (no prior) refuses it rather than misreading its heads
    with pytest.raises(RuntimeError, match="constant_velocity_prior"):
        GameFormer().load_state_dict(read_state_dict(path), strict=True)
    with pytest.raises(ValueError, match="cannot be fine-tuned"):
        with_motion_prior(converted, "none")


def test_the_kinematic_fan_brakes_accelerates_turns_and_pulls_away_from_the_current_state():
    from nuplan_te_planner.model.modules import (
        KINEMATIC_FAN_MODES,
        KINEMATIC_FAN_STANDING_MODES,
        kinematic_fan_anchor,
        trajectory_anchor,
    )

    times_s = torch.arange(1, 81) * 0.1
    # a car at 10 m/s heading +x, and a standing car heading +y whose measured speed jitters at 0.3 m/s sideways
    # (its fan runs along its heading)
    states = torch.tensor([[0.0, 0.0, 0.0, 10.0, 0.0], [5.0, 5.0, torch.pi / 2, 0.3, 0.0]])
    fan = kinematic_fan_anchor(states, times_s)  # (2, 6, 80, 2)
    assert fan.shape == (2, len(KINEMATIC_FAN_MODES), 80, 2)
    cv = trajectory_anchor(states, "constant_velocity")[:, 0]
    assert torch.allclose(fan[0, 0], cv[0], atol=1e-4)  # mode 0: constant velocity
    step = torch.linalg.norm(torch.diff(fan, dim=-2), dim=-1)
    assert bool((step >= -1e-6).all())
    hard = fan[0, 5]  # braking at 2.5 m/s^2 from 10 m/s stops after 20 m (Euler steps: within a metre) and stays
    assert 19.0 < float(hard[-1, 0]) < 21.0 and torch.allclose(hard[-1], hard[-10], atol=1e-5)
    assert float(fan[0, 1, -1, 0]) < float(fan[0, 0, -1, 0]) < float(fan[0, 2, -1, 0])  # gentle brake < CV < gentle acc
    assert float(fan[0, 3, -1, 1]) > 1.0 and torch.allclose(fan[0, 3, :, 1], -fan[0, 4, :, 1])  # left / right arcs
    # the standing car creeps on at its speed (mode 0), stops (mode 1: within centimetres) or pulls away at four
    # rates, all along its heading: no two paths coincide
    standing = fan[1] - states[1, :2]
    assert bool((standing[..., 0].abs() < 1e-3).all())
    travelled = standing[:, -1, 1]
    assert abs(float(travelled[0]) - 0.3 * 8.0) < 1e-3 and 0.0 <= float(travelled[1]) < 0.05
    for (acceleration, _), distance in zip(KINEMATIC_FAN_STANDING_MODES[2:], travelled[2:]):
        assert abs(float(distance) - (0.3 * 8.0 + acceleration * 8.0 * 8.1 / 2)) < 1e-3  # Euler sums over 0.1 .. 8 s
    assert bool((torch.diff(travelled[[1, 0, 2, 3, 4, 5]]) > 0.5).all())


def test_a_kinematic_fan_model_starts_each_mode_on_its_path_and_says_so(tmp_path, model, inputs):
    from nuplan_te_planner.model.checkpoint import architecture_of, read_state_dict
    from nuplan_te_planner.model.modules import trajectory_anchor
    from nuplan_te_planner.training.trainer import with_motion_prior

    constant_velocity = with_motion_prior(model, "constant_velocity")
    converted = with_motion_prior(constant_velocity, "kinematic_fan").eval()  # from another prior as well
    assert converted.motion_prior == "kinematic_fan"
    with torch.no_grad():
        outputs, _ = converted(inputs)
    current = torch.cat([inputs["ego_agent_past"][:, None, -1, :5], inputs["neighbor_agents_past"][:, :10, -1, :5]], 1)
    expected = trajectory_anchor(current, "kinematic_fan")  # (B, N, 6, 80, 2)
    valid = outputs["agent_valid"]
    for level in range(3):
        means = outputs[f"level_{level}_interactions"][..., :2]
        assert torch.allclose(means[valid], expected[valid], atol=1e-4), level
    path = tmp_path / "fan.pth"
    torch.save(converted.state_dict(), path)
    assert architecture_of(read_state_dict(path))["motion_prior"] == "kinematic_fan"
    with torch.no_grad():
        again, _ = load_gameformer(path)(inputs)
    assert torch.equal(again["level_2_interactions"], outputs["level_2_interactions"])
    with pytest.raises(RuntimeError, match="kinematic_fan_prior"):
        GameFormer().load_state_dict(read_state_dict(path), strict=True)
    with pytest.raises(ValueError, match="6 modes"):
        GameFormer(modalities=4, motion_prior="kinematic_fan")


def test_a_kinematic_fan_model_scores_its_modes_from_how_often_each_path_is_the_best(model, inputs):
    from nuplan_te_planner.model.modules import (
        KINEMATIC_FAN_MODE_LOG_PRIOR,
        KINEMATIC_FAN_STANDING_BELOW_MPS,
        KINEMATIC_FAN_STANDING_MODE_LOG_PRIOR,
    )
    from nuplan_te_planner.training.trainer import with_motion_prior

    converted = with_motion_prior(model, "kinematic_fan").eval()
    plain = copy.deepcopy(model).eval()
    heads = lambda m: [m.decoder.initial_predictor.predictor] + [s.decoder for s in m.decoder.interaction_stage]  # noqa: E731
    with torch.no_grad():  # score heads that favour no mode: the logits are the prior's alone
        for head in heads(converted) + heads(plain):
            head.score[-1].weight.zero_()
            head.score[-1].bias.zero_()
        outputs, _ = converted(inputs)
        plain_outputs, _ = plain(inputs)
    current = torch.cat([inputs["ego_agent_past"][:, None, -1, :5], inputs["neighbor_agents_past"][:, :10, -1, :5]], 1)
    standing = torch.linalg.norm(current[..., 3:5], dim=-1) <= KINEMATIC_FAN_STANDING_BELOW_MPS
    valid = outputs["agent_valid"]
    assert bool((valid & standing).any()) and bool((valid & ~standing).any())
    moving_prior = torch.tensor(KINEMATIC_FAN_MODE_LOG_PRIOR)
    standing_prior = torch.tensor(KINEMATIC_FAN_STANDING_MODE_LOG_PRIOR)
    expected = torch.where(standing[..., None], standing_prior, moving_prior)
    for level in range(3):
        scores = outputs[f"level_{level}_scores"]
        assert torch.allclose(scores[valid], expected[valid], atol=1e-6), level
        assert bool((scores[valid].argmax(-1) == 0).all())  # keeping on as now is the most likely path
        # GameFormer-Planner's own heads (no prior): zero logits, no mode favoured
        assert torch.equal(plain_outputs[f"level_{level}_scores"][valid], torch.zeros_like(scores[valid]))
    # the prior is a distribution over the six paths of each kind of agent
    for prior in (KINEMATIC_FAN_MODE_LOG_PRIOR, KINEMATIC_FAN_STANDING_MODE_LOG_PRIOR):
        assert abs(float(torch.tensor(prior).exp().sum()) - 1.0) < 0.01


def test_a_kinematic_fan_by_type_model_scores_each_agent_from_its_own_type(tmp_path, model, inputs):
    from nuplan_te_planner.features.layout import AGENT_TYPE_COLUMNS, AGENT_TYPE_NAMES
    from nuplan_te_planner.model.checkpoint import architecture_of, read_state_dict
    from nuplan_te_planner.model.modules import (
        KINEMATIC_FAN_MODE_LOG_PRIOR_BY_TYPE,
        KINEMATIC_FAN_STANDING_BELOW_MPS,
        KINEMATIC_FAN_STANDING_MODE_LOG_PRIOR_BY_TYPE,
        mode_score_prior,
    )
    from nuplan_te_planner.training.trainer import with_motion_prior

    typed_inputs = {k: v.clone() for k, v in inputs.items()}
    neighbors = typed_inputs["neighbor_agents_past"]
    kinds = torch.arange(neighbors.shape[1]) % len(AGENT_TYPE_NAMES)  # every type, moving and standing
    one_hot = torch.nn.functional.one_hot(kinds, len(AGENT_TYPE_NAMES)).to(neighbors.dtype)
    real = neighbors[..., :5].abs().sum((-1, -2)) > 0  # (B, A) padding keeps no type
    typed = (one_hot[None] * real[..., None])[:, :, None]  # (B, A, 1, 3), every past step
    neighbors[..., AGENT_TYPE_COLUMNS] = typed
    converted = with_motion_prior(model, "kinematic_fan_by_type").eval()
    assert converted.motion_prior == "kinematic_fan_by_type"
    heads = [converted.decoder.initial_predictor.predictor] + [s.decoder for s in converted.decoder.interaction_stage]
    with torch.no_grad():  # score heads that favour no mode: the logits are the prior's alone
        for head in heads:
            head.score[-1].weight.zero_()
            head.score[-1].bias.zero_()
        outputs, _ = converted(typed_inputs)
    current = torch.cat([typed_inputs["ego_agent_past"][:, None, -1, :5], neighbors[:, :10, -1, :5]], 1)
    standing = torch.linalg.norm(current[..., 3:5], dim=-1) <= KINEMATIC_FAN_STANDING_BELOW_MPS
    kind = torch.cat([torch.zeros(2, 1, dtype=torch.long), kinds[None, :10].expand(2, -1)], 1)  # the ego: a vehicle
    moving_prior = torch.tensor(KINEMATIC_FAN_MODE_LOG_PRIOR_BY_TYPE)[kind]
    standing_prior = torch.tensor(KINEMATIC_FAN_STANDING_MODE_LOG_PRIOR_BY_TYPE)[kind]
    expected = torch.where(standing[..., None], standing_prior, moving_prior)
    valid = outputs["agent_valid"]
    assert bool((valid & (kind == 1) & ~standing).any())  # a walking pedestrian among them
    for level in range(3):
        assert torch.allclose(outputs[f"level_{level}_scores"][valid], expected[valid], atol=1e-6), level
    walking = valid & (kind == 1) & ~standing
    # a walker's least likely paths are the accelerating and the hard-braking ones, unlike a car's
    assert bool((outputs["level_2_scores"][walking].argsort(-1)[:, :2].sort(-1).values == torch.tensor([2, 5])).all())
    for table in (KINEMATIC_FAN_MODE_LOG_PRIOR_BY_TYPE, KINEMATIC_FAN_STANDING_MODE_LOG_PRIOR_BY_TYPE):
        assert torch.allclose(torch.tensor(table).exp().sum(-1), torch.ones(len(AGENT_TYPE_NAMES)), atol=0.01)
    with pytest.raises(ValueError, match="types"):
        mode_score_prior(current, "kinematic_fan_by_type")
    path = tmp_path / "typed.pth"
    torch.save(converted.state_dict(), path)
    assert architecture_of(read_state_dict(path))["motion_prior"] == "kinematic_fan_by_type"
    with torch.no_grad():
        again, _ = load_gameformer(path)(typed_inputs)
    assert torch.equal(again["level_2_scores"], outputs["level_2_scores"])
