"""Training: targets in the ego frame, the sample files, GameFormer's loss, and a training run that learns."""

from __future__ import annotations

import csv
import json
import math
import os
from dataclasses import replace

import numpy as np
import pytest
import torch

from nuplan_te_planner.cli import main
from nuplan_te_planner.features import INPUT_NAMES, FeatureBuilder, GameFormerFeatures
from nuplan_te_planner.model import GameFormer, load_gameformer
from nuplan_te_planner.scenarios.families import generate
from nuplan_te_planner.training import (
    FILE_KEYS,
    SampleSet,
    TrainConfig,
    control_bound_loss,
    evaluate,
    future_targets,
    gameformer_loss,
    imitation_loss,
    mirror_samples,
    score_targets,
    synth14_sample_steps,
    synth14_samples,
    train,
    write_samples,
)
from nuplan_te_planner.training.samples import MIRRORED_CHANNELS


def _features(tokens):
    index = np.full(20, -1)
    index[: len(tokens)] = np.arange(len(tokens))
    return GameFormerFeatures({}, index, tuple(tokens))


def test_targets_are_in_the_ego_frame_and_matched_by_token():
    anchor = np.array([10.0, 5.0, np.pi / 2])  # facing +y
    ego_future = np.tile([10.0, 7.0, np.pi / 2], (80, 1))  # 2 m ahead
    tokens = ["a", "b", "c"]
    pose = np.zeros((80, 3, 3))
    pose[:, 0] = [9.0, 5.0, np.pi]  # a: 1 m to the ego's left, facing -x
    pose[:, 1] = [10.0, 4.0, 0.0]  # b: 1 m behind
    observed = np.ones((80, 3), dtype=bool)
    observed[40:, 1] = False  # b leaves after 4 s
    out = future_targets(_features(["b", "a"]), anchor, ego_future, tokens, pose, observed)
    np.testing.assert_allclose(out["ego_agent_future"][0], [2.0, 0.0, 0.0], atol=1e-6)
    nb = out["neighbor_agents_future"]
    assert nb.shape == (20, 80, 3) and nb.dtype == np.float32
    np.testing.assert_allclose(nb[0, 0], [-1.0, 0.0, -np.pi / 2], atol=1e-6)  # row 0 is track "b"
    np.testing.assert_allclose(nb[1, 0], [0.0, 1.0, np.pi / 2], atol=1e-6)  # row 1 is track "a", on the left
    assert np.all(nb[0, 40:] == 0) and np.all(nb[2:] == 0)


def test_targets_refuse_a_short_future():
    with pytest.raises(ValueError, match="ego_future_pose"):
        future_targets(_features([]), np.zeros(3), np.zeros((79, 3)), [], np.zeros((80, 0, 3)), np.zeros((80, 0)))


def test_synth14_samples_follow_the_log():
    scenario = generate("following_lane_with_lead", 1000)
    steps = synth14_sample_steps(scenario, stride=40)
    assert steps[0] == 20 and steps[-1] + 80 < len(scenario.time_s)
    samples = synth14_samples(scenario, steps)
    assert len(samples) == len(steps)
    for step, sample in zip(steps, samples):
        anchor = scenario.ego.pose[step]
        final = sample.arrays["ego_agent_future"][-1]
        c, s = np.cos(anchor[2]), np.sin(anchor[2])
        recovered = anchor[:2] + np.array([c * final[0] - s * final[1], s * final[0] + c * final[1]])
        np.testing.assert_allclose(recovered, scenario.ego.pose[step + 80, :2], atol=1e-3)
        # a neighbour's first future position is one 0.1 s step from its current one
        past, future = sample.arrays["neighbor_agents_past"], sample.arrays["neighbor_agents_future"]
        rows = np.flatnonzero(np.any(past[:, -1, :2] != 0, axis=-1))
        assert rows.size
        jump = np.linalg.norm(future[rows, 0, :2] - past[rows, -1, :2], axis=-1)
        assert np.all(jump < 3.5)  # < 35 m/s


def test_sample_files_use_gameformer_planner_keys_and_load_back(tmp_path):
    scenario = generate("changing_lane", 1000)
    samples = synth14_samples(scenario, [20, 60])
    paths = write_samples(samples, str(tmp_path))
    with np.load(paths[0]) as data:
        assert set(data.files) == set(FILE_KEYS)
        assert data["lanes"].shape == (40, 50, 7) and data["neighbor_agents_future"].shape == (20, 80, 3)
    loaded = SampleSet.from_directory(str(tmp_path), neighbors=10)
    assert len(loaded) == 2 and loaded.names == sorted(s.name for s in samples)
    first = loaded[0]
    np.testing.assert_array_equal(first["map_lanes"].numpy(), samples[0].arrays["map_lanes"])
    assert first["neighbor_agents_future"].shape == (10, 80, 3)


def test_empty_directory_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="no training samples"):
        SampleSet.from_directory(str(tmp_path))


def _gmm(best_xy, other_xy, log_sigma=-2.0):
    """(1, 1, 2, 3, 4): mode 0 at ``other_xy``, mode 1 at ``best_xy``."""
    traj = torch.zeros(1, 1, 2, 3, 4)
    traj[0, 0, 0, :, :2] = torch.tensor(other_xy)
    traj[0, 0, 1, :, :2] = torch.tensor(best_xy)
    traj[..., 2:] = log_sigma
    return traj


def test_imitation_loss_by_hand():
    truth = torch.tensor([[[[1.0, 1.0]] * 3]])  # (1, 1, 3, 2)
    observed = torch.ones(1, 1, 3, dtype=torch.bool)
    traj = _gmm([1.0, 1.0], [5.0, 5.0])
    scores = torch.tensor([[[0.0, 0.0]]])
    loss, best = imitation_loss(traj, scores, truth, observed)
    assert best.item() == 1
    # exact mode: NLL = log sigma_x + log sigma_y = -4; CE of equal logits with smoothing = log 2
    assert loss.item() == pytest.approx(-4.0 + math.log(2.0), abs=1e-5)


def test_soft_score_targets_by_hand():
    distances = torch.tensor([[[0.5, 1.5, 3.5]]])  # (1, 1, 3) mean distances, m
    assert torch.equal(score_targets(distances, 0.0), torch.tensor([[[1.0, 0.0, 0.0]]]))
    soft = score_targets(distances, 2.0)
    weights = torch.tensor([1.0, math.exp(-0.5), math.exp(-1.5)])
    assert torch.allclose(soft[0, 0], weights / weights.sum())
    for bad in (-1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="temperature"):
            score_targets(distances, bad)
    with pytest.raises(ValueError, match="score_temperature_m"):
        TrainConfig(score_temperature_m=-1.0)
    # the loss's score term: cross-entropy towards the soft target (label smoothing 0.2 over the 2 modes)
    truth = torch.tensor([[[[1.0, 1.0]] * 3]])
    observed = torch.ones(1, 1, 3, dtype=torch.bool)
    traj = _gmm([1.0, 1.0], [1.0, 2.0])  # mode 1 exact, mode 0 one metre off at every step
    scores = torch.tensor([[[0.3, -0.2]]])
    hard, _ = imitation_loss(traj, scores, truth, observed)
    loss, best = imitation_loss(traj, scores, truth, observed, score_temperature_m=1.0)
    assert best.item() == 1
    target = torch.tensor([math.exp(-1.0), 1.0]) / (1.0 + math.exp(-1.0)) * 0.8 + 0.1
    log_p = torch.log_softmax(scores[0, 0], -1)
    nll = hard.item() - float(-(torch.tensor([0.1, 0.9]) * log_p).sum())  # the Gaussian term alone
    assert loss.item() == pytest.approx(nll + float(-(target * log_p).sum()), abs=1e-5)


def test_soft_score_targets_rank_first_the_mode_of_least_expected_distance():
    """Futures that split: 40% stop, 30% walk at 1 m/s, 30% at 1.25 m/s; modes: stop, 1 m/s, 1.25 m/s. Stopping is
    the most often best (hard targets rank it first) but walking at 1 m/s is the closest on average: soft targets
    of a temperature near the modes' spread rank it first."""
    t = torch.arange(1, 9, dtype=torch.float32)  # s
    modes = torch.stack([0.0 * t, 1.0 * t, 1.25 * t])  # (3, 8) x, m
    futures = torch.cat([modes[:1].expand(4, -1), modes[1:2].expand(3, -1), modes[2:].expand(3, -1)])  # (10, 8)
    xy = lambda x: torch.stack([x, torch.zeros_like(x)], -1)  # noqa: E731
    traj = torch.cat([xy(modes), torch.full((3, 8, 2), -2.0)], -1)[None, None].expand(10, 1, -1, -1, -1)
    truth = xy(futures)[:, None]  # (10, 1, 8, 2)
    observed = torch.ones(10, 1, 8, dtype=torch.bool)
    expected = torch.linalg.norm(traj[:, 0, :, :, :2] - truth[:, :, None, :, :2][:, 0], dim=-1).mean((0, 2))
    assert expected.argmin().item() == 1  # the closest on average: walking at 1 m/s

    def trained_logits(temperature_m):
        logits = torch.zeros(3, requires_grad=True)
        optimizer = torch.optim.SGD([logits], lr=1.0)
        for _ in range(300):
            optimizer.zero_grad()
            loss, _ = imitation_loss(traj, logits.expand(10, 1, 3), truth, observed, score_temperature_m=temperature_m)
            loss.backward()
            optimizer.step()
        return logits.detach()

    assert trained_logits(0.0).argmax().item() == 0  # hard targets: the most often best, stopping
    assert trained_logits(5.0).argmax().item() == 1


def test_unobserved_steps_do_not_count():
    truth = torch.tensor([[[[1.0, 1.0], [2.0, 1.0], [0.0, 0.0]]]])
    observed = torch.tensor([[[True, True, False]]])
    scores = torch.zeros(1, 1, 2)
    a = _gmm([[1.0, 1.0], [2.0, 1.0], [0.0, 0.0]], [[9.0, 9.0]] * 3)
    b = a.clone()
    b[0, 0, :, 2, :2] = 50.0  # wild predictions where nothing was observed
    la, _ = imitation_loss(a, scores, truth, observed)
    lb, _ = imitation_loss(b, scores, truth, observed)
    assert la.item() == pytest.approx(lb.item())
    lc, _ = imitation_loss(b, scores, truth, observed, mask_unobserved=False)  # GameFormer-Planner's averaging
    assert torch.isfinite(lc)


def test_loss_sums_the_levels_and_the_plan():
    torch.manual_seed(0)
    outputs = {}
    for k in range(3):
        outputs[f"level_{k}_interactions"] = torch.randn(2, 11, 6, 80, 4)
        outputs[f"level_{k}_scores"] = torch.randn(2, 11, 6)
    plan, ego_future, neighbors = torch.randn(2, 80, 3), torch.randn(2, 80, 3), torch.randn(2, 20, 80, 3)
    terms, best = gameformer_loss(outputs, plan, ego_future, neighbors)
    assert best.shape == (2, 11)
    assert terms.total.item() == pytest.approx(sum(t.item() for t in terms.per_level) + terms.planning.item(), 1e-5)
    ones, _ = gameformer_loss(outputs, plan, ego_future, neighbors, level_weights=(1.0, 1.0, 1.0))
    assert torch.equal(ones.per_level[0], terms.per_level[0]) and ones.total.item() == pytest.approx(terms.total.item())
    weighted, _ = gameformer_loss(outputs, plan, ego_future, neighbors, level_weights=(3.0, 1.0, 0.0))
    level = [t.item() for t in terms.per_level]
    assert [t.item() for t in weighted.per_level] == level  # the terms stay unweighted
    assert weighted.imitation.item() == pytest.approx(3 * level[0] + level[1], 1e-5)
    assert weighted.total.item() == pytest.approx(3 * level[0] + level[1] + terms.planning.item(), 1e-5)
    with pytest.raises(ValueError, match="one level weight per game level"):
        gameformer_loss(outputs, plan, ego_future, neighbors, level_weights=(1.0, 1.0))
    with pytest.raises(ValueError, match="one weight per game level"):
        TrainConfig(level_loss_weights=(3.0, 1.0))
    with pytest.raises(ValueError, match="finite and >= 0"):
        TrainConfig(level_loss_weights=(3.0, -1.0, 1.0))


def test_control_bound_penalty_is_zero_inside_the_clamp_and_pulls_outside_values_back():
    inside = torch.tensor([[[5.0, 0.5], [-4.0, -0.2]]])
    assert control_bound_loss(inside).item() == 0.0
    outside = torch.tensor([[[7.5, 0.0], [0.0, -1.0]]], requires_grad=True)  # 0.5 and 1.0 bounds beyond
    loss = control_bound_loss(outside)
    assert loss.item() == pytest.approx((0.5 + 1.0) / 2)  # excess in units of the bound, mean over steps
    loss.backward()
    assert outside.grad[0, 0, 0] > 0 and outside.grad[0, 1, 1] < 0  # descent moves both back towards the bounds
    assert outside.grad[0, 0, 1] == 0 and outside.grad[0, 1, 0] == 0


def test_loss_adds_the_control_penalty_only_when_asked():
    torch.manual_seed(0)
    outputs = {"level_0_interactions": torch.randn(2, 11, 6, 80, 4), "level_0_scores": torch.randn(2, 11, 6)}
    plan, ego_future, neighbors = torch.randn(2, 80, 3), torch.randn(2, 80, 3), torch.randn(2, 20, 80, 3)
    plain, _ = gameformer_loss(outputs, plan, ego_future, neighbors)
    with pytest.raises(ValueError, match="plan_controls"):
        gameformer_loss(outputs, plan, ego_future, neighbors, control_bound_weight=1.0)
    outputs["plan_controls"] = torch.full((2, 80, 2), 1.0)  # curvature 1.0: one bound beyond
    penalised, _ = gameformer_loss(outputs, plan, ego_future, neighbors, control_bound_weight=2.0)
    assert penalised.control_bound.item() == pytest.approx(1.0)
    assert penalised.total.item() == pytest.approx(plain.total.item() + 2.0, 1e-5)


def test_model_reports_the_raw_plan_controls_it_rolled_out(tiny_set):
    from nuplan_te_planner.model import GameFormer

    torch.manual_seed(0)
    model = GameFormer().eval()
    batch = {k: tiny_set.arrays[k][:2] for k in INPUT_NAMES}
    with torch.no_grad():
        outputs, plan = model(batch)
        replay = model.planner.dynamics_layer(outputs["plan_controls"], model.encoder(batch)["actors"][:, 0, -1])
    assert outputs["plan_controls"].shape == (2, 80, 2)
    torch.testing.assert_close(plan, replay, rtol=0, atol=0)
    metrics = evaluate(model, tiny_set, batch_size=4)
    assert 0.0 <= metrics["plan_clamped"] <= 1.0


def test_zero_initialised_plan_head_starts_at_constant_velocity_and_learns(tiny_set, tmp_path):
    from nuplan_te_planner.model import GameFormer
    from nuplan_te_planner.training.trainer import zero_plan_output

    torch.manual_seed(0)
    model = GameFormer().eval()
    zero_plan_output(model)
    batch = {k: tiny_set.arrays[k][:2] for k in INPUT_NAMES}
    with torch.no_grad():
        _, plan = model(batch)
    speed = torch.hypot(batch["ego_agent_past"][:, -1, 3], batch["ego_agent_past"][:, -1, 4])  # ego frame, heading 0
    t = torch.arange(1, 81) * 0.1
    torch.testing.assert_close(plan[..., 0], speed[:, None] * t, rtol=1e-5, atol=1e-4)
    assert plan[..., 1:].abs().max() == 0  # straight on along the current heading
    config = TrainConfig(epochs=1, batch_size=4, learning_rate=1e-3, seed=0, zero_init_plan_output=True)
    train(tiny_set, None, str(tmp_path), config, progress=False)
    state = torch.load(tmp_path / "epoch_1.pth")
    assert state["planner.plan_decoder.3.weight"].abs().max() > 0  # the zeroed layer learns


def test_fine_tuning_keeps_the_checkpoints_plan_head_and_says_so(tiny_set, tmp_path, caplog):
    import logging

    config = TrainConfig(epochs=1, batch_size=4, seed=0, max_steps_per_epoch=1)
    train(tiny_set, None, str(tmp_path / "a"), config, progress=False)
    init = str(tmp_path / "a" / "epoch_1.pth")
    zero = TrainConfig(epochs=1, batch_size=4, seed=0, max_steps_per_epoch=1, zero_init_plan_output=True)
    with caplog.at_level(logging.WARNING, logger="nuplan_te_planner.training.trainer"):
        train(tiny_set, None, str(tmp_path / "b"), zero, init_checkpoint=init, progress=False)
    assert "ignored when fine-tuning" in caplog.text
    assert torch.load(tmp_path / "b" / "epoch_1.pth")["planner.plan_decoder.3.weight"].abs().max() > 0


@pytest.fixture(scope="module")
def tiny_set(tmp_path_factory) -> SampleSet:
    directory = tmp_path_factory.mktemp("samples")
    scenario = generate("stopping_with_lead", 1000)
    write_samples(synth14_samples(scenario, [20, 50, 80, 110]), str(directory))
    return SampleSet.from_directory(str(directory), neighbors=10)


def test_training_learns_and_writes_loadable_checkpoints(tiny_set, tmp_path):
    config = TrainConfig(epochs=3, batch_size=4, learning_rate=1e-3, lr_milestones=(), seed=0)
    logs = train(tiny_set, tiny_set, str(tmp_path), config, progress=False).logs
    assert [log.epoch for log in logs] == [1, 2, 3]
    assert logs[-1].valid["loss"] < logs[0].train["loss"]
    best = min(logs, key=lambda log: log.valid["planner_ade"])
    after = evaluate(load_gameformer(str(tmp_path / "best.pth")), tiny_set, batch_size=4)
    assert after["planner_ade"] == pytest.approx(best.valid["planner_ade"], rel=1e-4)
    with open(tmp_path / "train_log.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 3 and {"valid_planner_ade", "train_loss", "lr"} <= set(rows[0])


@pytest.mark.parametrize("motion_prior", ["constant_velocity", "kinematic_fan"])
def test_fine_tuning_with_a_motion_prior_converts_the_checkpoint_and_resumes(tiny_set, tmp_path, motion_prior):
    config = TrainConfig(epochs=1, batch_size=4, seed=0, max_steps_per_epoch=1)
    train(tiny_set, None, str(tmp_path / "a"), config, progress=False)
    init = str(tmp_path / "a" / "epoch_1.pth")
    prior = TrainConfig(epochs=1, batch_size=4, seed=0, max_steps_per_epoch=1, motion_prior=motion_prior)
    train(tiny_set, None, str(tmp_path / "b"), prior, init_checkpoint=init, progress=False)
    assert load_gameformer(str(tmp_path / "b" / "epoch_1.pth")).motion_prior == motion_prior
    # a run from that checkpoint inherits its prior, and resumes with it
    inherit = TrainConfig(epochs=1, batch_size=4, seed=0, max_steps_per_epoch=1)
    cv_init = str(tmp_path / "b" / "epoch_1.pth")
    train(tiny_set, None, str(tmp_path / "c"), inherit, init_checkpoint=cv_init, progress=False)
    longer = TrainConfig(epochs=2, batch_size=4, seed=0, max_steps_per_epoch=1)
    train(tiny_set, None, str(tmp_path / "c"), longer, init_checkpoint=cv_init, progress=False, resume=True)
    assert load_gameformer(str(tmp_path / "c" / "epoch_2.pth")).motion_prior == motion_prior
    with pytest.raises(ValueError, match="cannot be fine-tuned"):
        back = TrainConfig(epochs=1, batch_size=4, seed=0, max_steps_per_epoch=1, motion_prior="none")
        train(tiny_set, None, str(tmp_path / "d"), back, init_checkpoint=cv_init, progress=False)


def test_training_from_a_checkpoint_continues(tiny_set, tmp_path):
    config = TrainConfig(epochs=1, batch_size=4, learning_rate=1e-3, seed=0, max_steps_per_epoch=1)
    train(tiny_set, None, str(tmp_path / "a"), config, progress=False)
    start = torch.load(tmp_path / "a" / "epoch_1.pth")
    init = str(tmp_path / "a" / "epoch_1.pth")
    train(tiny_set, None, str(tmp_path / "b"), config, init_checkpoint=init, progress=False)
    after = torch.load(tmp_path / "b" / "epoch_1.pth")
    assert start.keys() == after.keys()
    floats = [k for k in start if start[k].is_floating_point()]
    assert any(not torch.equal(start[k], after[k]) for k in floats)  # the step moved the weights ...
    assert max((start[k] - after[k]).abs().max().item() for k in floats) < 0.01  # ... by one small step from `init`


def test_cli_dataset_and_train(tmp_path, capsys):
    data, run = str(tmp_path / "data"), str(tmp_path / "run")
    export = ["dataset", "--out", data, "--types", "changing_lane", "--seeds", "1000", "1", "--stride", "80"]
    assert main(export) == 0
    assert "3 samples written" in capsys.readouterr().out
    assert sorted(os.listdir(data))[0].startswith("changing_lane_1000_")
    import nuplan_te_planner.scenarios.families as families

    with pytest.MonkeyPatch.context() as patch:  # all files there: the export checks them, generates nothing
        patch.setattr(families, "generate", lambda *a: pytest.fail("a scenario with all its files was generated"))
        assert main(export) == 0
    assert "0 samples written, 3 already there" in capsys.readouterr().out
    valid = str(tmp_path / "valid")  # a type the training samples lack, and one they have
    assert (
        main(
            [
                "dataset",
                "--out",
                valid,
                "--types",
                "changing_lane",
                "stopping_with_lead",
                "--seeds",
                "900",
                "1",
                "--stride",
                "120",
                "--quiet",
            ]
        )
        == 0
    )
    capsys.readouterr()
    args = ["train", "--train", data, "--valid", valid, "--out", run, "--epochs", "1", "--batch-size", "2", "--quiet"]
    assert main(args) == 0
    out = capsys.readouterr()
    assert os.path.isfile(os.path.join(run, "best.pth")) and "best epoch 1" in out.out
    assert "1 scenario types that no training sample has: stopping_with_lead" in out.err
    with open(os.path.join(run, "run.json")) as f:
        run_file = json.load(f)
    assert run_file["train_types"] == {"changing_lane": 3}
    assert run_file["valid_types"] == {"changing_lane": 2, "stopping_with_lead": 2}
    assert main(["train", "--train", str(tmp_path / "nothing"), "--out", run]) == 2


def test_scenario_types_come_from_synth14_file_names():
    from nuplan_te_planner.training import missing_scenario_types, scenario_type_counts, scenario_type_of

    assert scenario_type_of("/data/starting_left_turn_1000_0020.npz") == "starting_left_turn"
    assert scenario_type_of("changing_lane_7_0100.npz") == "changing_lane"
    assert scenario_type_of("2021.05.12.22.00.38_veh-35_01008_01518_a1b2c3_0040.npz") is None  # a nuPlan sample
    assert scenario_type_of("no_such_type_1000_0020.npz") is None and scenario_type_of("changing_lane_1000") is None
    train = ["changing_lane_1_0020.npz", "changing_lane_2_0020.npz", "log_token_0020.npz"]
    assert scenario_type_counts(train) == {"changing_lane": 2, "other": 1}
    valid = ["stopping_with_lead_9_0020.npz", "changing_lane_9_0020.npz", "other_log_0020.npz"]
    assert missing_scenario_types(train, valid) == ["stopping_with_lead"]
    assert missing_scenario_types(valid, train) == []


def test_inputs_of_a_sample_are_the_planner_features():
    scenario = generate("changing_lane", 1000)
    sample = synth14_samples(scenario, [60])[0]
    from nuplan_te_planner.features import FeatureBuilder

    features = FeatureBuilder().build(scenario.scene(60))
    for name in INPUT_NAMES:
        np.testing.assert_array_equal(sample.arrays[name], features.arrays[name])


def test_evaluate_counts_the_gates_agent_decodes(tiny_set):
    from nuplan_te_planner.model import GameFormer

    torch.manual_seed(0)
    model = GameFormer().eval()
    off = evaluate(model, tiny_set, batch_size=4)
    model.set_thresholds([math.inf, math.inf])  # every neighbour frozen after level 0; the ego is never frozen
    frozen = evaluate(model, tiny_set, batch_size=4)
    real_agents = frozen["agent_decodes"] - 2  # level 0 decodes every real agent, levels 1 and 2 only the ego
    assert real_agents >= 2
    assert off["agent_decodes"] == pytest.approx(3 * real_agents)
    assert frozen["planner_ade"] != off["planner_ade"]  # the ego answered different futures of the others


def test_calibrated_thresholds_freeze_the_asked_share(tiny_set):
    from nuplan_te_planner.model import GameFormer, GateConfig
    from nuplan_te_planner.training import calibrate_thresholds

    torch.manual_seed(0)
    model = GameFormer(gate=GateConfig(thresholds=(1.0, 2.0), normalization="final")).eval()
    half = calibrate_thresholds(model, tiny_set, [0.5, 0.5], batch_size=3)
    assert model.gate.config.thresholds == (1.0, 2.0)  # the model's own gate is left as it was
    assert half.candidates[0] >= 4 and half.candidates[1] < half.candidates[0]
    assert all(abs(s - 0.5) <= 0.5 / c + 1e-9 for s, c in zip(half.frozen_share, half.candidates))
    model.set_gate(GateConfig(thresholds=half.thresholds, normalization="final"))
    gated = evaluate(model, tiny_set)
    none = calibrate_thresholds(model, tiny_set, [0.0, 0.0])
    assert none.thresholds == (-math.inf, -math.inf) and none.frozen_share == (0.0, 0.0)
    with pytest.raises(ValueError, match="no agent to freeze before level 2"):
        calibrate_thresholds(model, tiny_set, [1.0, 0.0])  # everyone frozen before level 1
    everyone = calibrate_thresholds(model, tiny_set, [0.75, 1.0])
    assert everyone.frozen_share[1] == 1.0
    model.set_gate(GateConfig(thresholds=everyone.thresholds, normalization="final"))
    assert evaluate(model, tiny_set)["agent_decodes"] < gated["agent_decodes"]
    with pytest.raises(ValueError, match="one fraction per"):
        calibrate_thresholds(model, tiny_set, [0.5])
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        calibrate_thresholds(model, tiny_set, [0.5, 1.5])


def test_per_level_statistics_give_what_freezing_at_a_level_would_cost(tiny_set):
    from nuplan_te_planner.model import GameFormer, GateConfig
    from nuplan_te_planner.training.calibration import per_level_statistics

    torch.manual_seed(0)
    model = GameFormer(gate=GateConfig(thresholds=(1.0, 2.0), normalization="final")).eval()
    rows = per_level_statistics(model, tiny_set, batch_size=3)
    assert model.gate.config.thresholds == (1.0, 2.0)  # the model's own gate is left as it was
    assert len(rows) == 3 and rows[0]["count"] >= rows[0]["ade_count"] >= 4
    assert "te_cost_correlation" in rows[1] and "te_cost_correlation" not in rows[2]
    assert -1.0 <= rows[0]["te_cost_correlation"] <= 1.0
    model.set_thresholds(None)
    assert rows[2]["min_ade_m"] == pytest.approx(evaluate(model, tiny_set)["predictor_ade"], rel=1e-5)
    # every neighbour frozen before level 1: the gated model's neighbours answer with their level-0 modes
    model.set_thresholds([math.inf, math.inf])
    assert rows[0]["min_ade_m"] == pytest.approx(evaluate(model, tiny_set)["predictor_ade"], rel=1e-5)
    assert rows[0]["min_ade_m"] != pytest.approx(rows[2]["min_ade_m"], rel=1e-3)


def test_rank_correlation_by_hand():
    from nuplan_te_planner.training.calibration import rank_correlation

    # ranks 0 1 2 3 and 0 1 3 2: 1 - 6 * 2 / (4 * 15) = 0.8
    assert rank_correlation(torch.tensor([1.0, 2, 3, 4]), torch.tensor([10.0, 20, 40, 30])) == pytest.approx(0.8)
    assert rank_correlation(torch.tensor([1.0, 2, 3]), torch.tensor([3.0, 2, 1])) == pytest.approx(-1.0)
    assert math.isnan(rank_correlation(torch.tensor([1.0, 2]), torch.tensor([5.0, 5.0])))
    assert math.isnan(rank_correlation(torch.tensor([1.0]), torch.tensor([2.0])))
    with pytest.raises(ValueError, match="equal lengths"):
        rank_correlation(torch.tensor([1.0, 2]), torch.tensor([1.0]))


def test_cli_calibrate(tmp_path, capsys):
    directory = tmp_path / "samples"
    scenario = generate("stopping_with_lead", 1000)
    write_samples(synth14_samples(scenario, [20, 80]), str(directory))
    args = ["calibrate", "--checkpoint", "random", "--samples", str(directory), "--fractions", "0.5", "0.5"]
    assert main([*args, "--compare", "30,28"]) == 0
    out = capsys.readouterr().out
    assert "thresholds [" in out and "| calibrated |" in out and "| 30,28 |" in out
    assert "| constant velocity (one mode) |" in out
    levels = [line.split(" | ") for line in out.splitlines() if line.startswith(("| 0 |", "| 1 |", "| 2 |"))]
    assert len(levels) == 3 and levels[2][-1] == "(last level) |"
    assert all(float(row[3]) > 0 for row in levels)  # best-of-6 ADE m per level
    assert main([*args, "--by-type"]) == 0
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| stopping_with_lead |")]
    assert len(rows) == 1 and rows[0].split("|")[2].strip() == "2"  # one row per type, with its frames


def test_the_constant_velocity_baseline_by_hand():
    from nuplan_te_planner.training.trainer import constant_velocity_metrics

    t = torch.arange(1, 81) * 0.1
    arrays = {
        "ego_agent_past": torch.zeros(1, 21, 7),
        "neighbor_agents_past": torch.zeros(1, 20, 21, 11),
        "map_lanes": torch.zeros(1, 40, 50, 7),
        "map_crosswalks": torch.zeros(1, 5, 30, 3),
        "route_lanes": torch.zeros(1, 10, 50, 3),
        "ego_agent_future": torch.zeros(1, 80, 3),
        "neighbor_agents_future": torch.zeros(1, 10, 80, 3),
    }
    arrays["ego_agent_past"][0, -1, 3] = 3.0  # 3 m/s straight ahead
    arrays["ego_agent_future"][0, :, 0] = 3.0 * t
    arrays["neighbor_agents_past"][0, 0, -1, [0, 3]] = torch.tensor([5.0, 2.0])  # 5 m ahead at 2 m/s
    arrays["neighbor_agents_future"][0, 0, :, 0] = 5.0 + 2.0 * t
    arrays["neighbor_agents_future"][0, 0, :, 1] = 1.0  # but 1 m to the left all along
    m = constant_velocity_metrics(SampleSet(arrays, ["hand"]))
    assert m["planner_ade"] == pytest.approx(0.0, abs=1e-5) and m["planner_fde"] == pytest.approx(0.0, abs=1e-5)
    assert m["predictor_ade"] == pytest.approx(1.0, abs=1e-5) and m["predictor_fde"] == pytest.approx(1.0, abs=1e-5)
    assert m["predictor_miss_rate"] == 0.0  # 1 m final error is no miss (2 m)
    # a neighbour that brakes to a stop: the kinematic-fan prior's gentle braking mode (0.7 m/s^2) is its path
    arrays["neighbor_agents_future"][0, 0, :, 1] = 0.0
    arrays["neighbor_agents_future"][0, 0, :, 0] = 5.0 + torch.cumsum((2.0 - 0.7 * t).clamp(min=0) * 0.1, 0)
    braking = SampleSet(arrays, ["hand"])
    cv, fan = constant_velocity_metrics(braking), constant_velocity_metrics(braking, fan="kinematic_fan")
    assert fan["predictor_ade"] == pytest.approx(0.0, abs=1e-4) and cv["predictor_ade"] > 1.0
    assert constant_velocity_metrics(braking, fan="speed_scaled")["predictor_ade"] < cv["predictor_ade"]
    with pytest.raises(ValueError, match="fan must be one of"):
        constant_velocity_metrics(braking, fan="fan")
    # an ego that turns left onto the y axis at 3 m/s: the constant-velocity ego drives on along x; its error splits
    # into a part along the logged path and one across it (the logged heading at each step)
    arrays["ego_agent_future"][0, :, 0] = 0.0
    arrays["ego_agent_future"][0, :, 1] = 3.0 * t
    arrays["ego_agent_future"][0, :, 2] = math.pi / 2
    turning = constant_velocity_metrics(SampleSet(arrays, ["hand"]))
    mean_offset = float((3.0 * t).mean())  # CV is 3t ahead along x: across the logged path (+y) by 3t, behind by 3t
    assert turning["planner_across_ade"] == pytest.approx(mean_offset, rel=1e-5)
    assert turning["planner_along_ade"] == pytest.approx(mean_offset, rel=1e-5)
    assert turning["planner_ade"] == pytest.approx(math.sqrt(2) * mean_offset, rel=1e-5)
    arrays["ego_agent_future"][0, :, 0] = 2.0 * t  # straight ahead, slower than the plan: only along the path
    arrays["ego_agent_future"][0, :, 1:] = 0.0
    slower = constant_velocity_metrics(SampleSet(arrays, ["hand"]))
    assert slower["planner_along_ade"] == pytest.approx(float(t.mean()), rel=1e-5)
    assert slower["planner_across_ade"] == pytest.approx(0.0, abs=1e-6)


def test_parameter_groups_give_the_heads_and_the_score_heads_their_own_rates():
    from nuplan_te_planner.training.trainer import parameter_groups

    model = GameFormer(encoder_layers=1, decoder_levels=1)
    assert len(parameter_groups(model, 1.0, 1.0)) == 1  # GameFormer-Planner's single group
    groups = parameter_groups(model, 4.0, 10.0)
    by_scale = {g["lr_scale"]: {id(p) for p in g["params"]} for g in groups}
    names = {id(p): n for n, p in model.named_parameters()}
    assert sorted(by_scale) == [1.0, 4.0, 10.0]
    assert all(".gaussian.3." in names[i] for i in by_scale[4.0])
    assert all(".score." in names[i] for i in by_scale[10.0])
    assert not any(".score." in names[i] or ".gaussian.3." in names[i] for i in by_scale[1.0])
    assert sum(len(ids) for ids in by_scale.values()) == len(names)  # every parameter once
    planned = {g["lr_scale"]: {id(p) for p in g["params"]} for g in parameter_groups(model, 1.0, 1.0, 10.0)}
    assert sorted(planned) == [1.0, 10.0]
    assert {names[i] for i in planned[10.0]} == {n for n in names.values() if n.startswith("planner.")}


def _mirrored(array: np.ndarray, columns) -> np.ndarray:
    out = np.array(array, dtype=np.float64, copy=True)
    out[..., list(columns)] *= -1.0
    return out


def _mirrored_polylines(polylines):
    return replace(polylines, points_xy=_mirrored(polylines.points_xy, [1]))


def _mirrored_scene(scene):
    """The scene in a mirror about the global x axis (y -> -y): every pose, velocity and map point."""
    ego = replace(
        scene.ego,
        pose=_mirrored(scene.ego.pose, [1, 2]),
        velocity_body=_mirrored(scene.ego.velocity_body, [1]),
        acceleration_body=_mirrored(scene.ego.acceleration_body, [1]),
        steering_angle=None if scene.ego.steering_angle is None else -np.asarray(scene.ego.steering_angle),
    )
    agents = replace(
        scene.agents, pose=_mirrored(scene.agents.pose, [1, 2]), velocity=_mirrored(scene.agents.velocity, [1])
    )
    lanes = scene.map.lanes
    lanes = replace(
        lanes,
        centerlines=_mirrored_polylines(lanes.centerlines),
        polygons=None if lanes.polygons is None else _mirrored_polylines(lanes.polygons),
    )
    world = replace(
        scene.map,
        lanes=lanes,
        crosswalks=_mirrored_polylines(scene.map.crosswalks),
        drivable_area=_mirrored_polylines(scene.map.drivable_area),
        stop_lines=_mirrored_polylines(scene.map.stop_lines),
    )
    return replace(scene, ego=ego, agents=agents, map=world)


def test_a_mirrored_sample_is_the_sample_of_the_mirrored_scene():
    scenario = generate("starting_left_turn", 1000)  # a turn, lanes and crosswalks on both sides, moving agents
    step = 60
    scene = scenario.scene(step)
    # Synth14's agents drive straight and its ego has no lateral velocity: give every mirrored channel a value
    turning = scene.agents.pose.copy()
    turning[:, :, 2] += 0.02 * np.arange(len(turning))[:, None]  # every agent turns at 0.2 rad/s
    ego_lateral = np.linspace(0.1, 0.3, len(scene.ego.time_s))
    scene = replace(
        scene,
        agents=replace(scene.agents, pose=turning),
        ego=replace(
            scene.ego,
            velocity_body=np.stack([scene.ego.velocity_body[:, 0], ego_lateral], -1),
            acceleration_body=np.stack([scene.ego.acceleration_body[:, 0], -ego_lateral], -1),
        ),
    )
    builder = FeatureBuilder()
    features, mirrored_features = builder.build(scene), builder.build(_mirrored_scene(scene))
    assert mirrored_features.neighbor_tokens == features.neighbor_tokens  # the same agents in the same rows
    end = step + 1 + 80
    agents = scenario.agents
    futures = [
        future_targets(f, s.ego.current_pose, pose, agents.track_tokens, agent_pose, agents.observed[step + 1 : end])
        for f, s, pose, agent_pose in (
            (features, scene, scenario.ego.pose[step + 1 : end], agents.pose[step + 1 : end]),
            (
                mirrored_features,
                _mirrored_scene(scene),
                _mirrored(scenario.ego.pose[step + 1 : end], [1, 2]),
                _mirrored(agents.pose[step + 1 : end], [1, 2]),
            ),
        )
    ]
    batch = {k: torch.as_tensor(v)[None] for k, v in {**features.arrays, **futures[0]}.items()}
    expected = {**mirrored_features.arrays, **futures[1]}
    flipped = mirror_samples(batch, torch.tensor([True]))
    assert set(flipped) == set(expected)
    for key, values in flipped.items():
        for channel in MIRRORED_CHANNELS[key]:  # every channel that changes sign holds values that do
            assert float(batch[key][..., channel].abs().amax()) > 0.01, (key, channel)
        np.testing.assert_allclose(values[0].numpy(), expected[key], atol=2e-4, err_msg=key)
    kept = mirror_samples(batch, torch.tensor([False]))
    assert all(torch.equal(kept[k], batch[k]) for k in batch)
    twice = mirror_samples(flipped, torch.tensor([True]))
    assert all(torch.equal(twice[k], batch[k]) for k in batch)  # an involution, bit for bit
    with pytest.raises(KeyError, match="no mirroring rule"):
        mirror_samples({**batch, "speed_limits": batch["ego_agent_past"]}, torch.tensor([True]))


def test_evaluate_tables_the_plan_per_synth14_scenario_type(tmp_path, capsys):
    from nuplan_te_planner.training.evaluation import scenario_type_rows
    from nuplan_te_planner.training.samples import SampleFiles

    scenario = generate("changing_lane", 1000)
    write_samples(synth14_samples(scenario, [20, 60]), str(tmp_path))
    write_samples(synth14_samples(generate("stopping_with_lead", 1000), [20, 50, 80]), str(tmp_path))
    torch.manual_seed(0)
    model = GameFormer().eval()
    samples = SampleFiles.from_directories([str(tmp_path)], neighbors=model.neighbors)
    rows = scenario_type_rows(model, samples)
    assert [(row["scenario_type"], row["frames"]) for row in rows] == [("changing_lane", 2), ("stopping_with_lead", 3)]
    alone = SampleFiles(sorted(str(p) for p in tmp_path.glob("changing_lane_*.npz")), model.neighbors)
    assert rows[0]["model"]["planner_ade"] == pytest.approx(evaluate(model, alone)["planner_ade"])
    assert rows[0]["model"]["planner_ade"] != pytest.approx(rows[1]["model"]["planner_ade"])
    checkpoint = tmp_path / "random.pth"
    torch.save(model.state_dict(), checkpoint)
    assert main(["evaluate", "--checkpoint", str(checkpoint), "--samples", str(tmp_path), "--by-scenario-type"]) == 0
    table = capsys.readouterr().out.split("per Synth14 scenario type")[1]
    lines = [line for line in table.splitlines() if line.startswith("| ") and "---" not in line][1:]
    assert [line.split("|")[1:3] for line in lines] == [[" changing_lane ", " 2 "], [" stopping_with_lead ", " 3 "]]
    assert f"{rows[1]['model']['planner_ade']:.3f} (" in lines[1]


def test_the_ego_cv_prior_keeps_the_egos_modes_and_fans_the_neighbours(tiny_set):
    from nuplan_te_planner.model.modules import kinematic_fan_anchor, trajectory_anchor, with_ego_on_constant_velocity
    from nuplan_te_planner.training.samples import iterate_batches
    from nuplan_te_planner.training.trainer import with_motion_prior

    states = torch.tensor([[[0.0, 0.0, 0.0, 10.0, 0.0], [5.0, 3.0, 0.0, 4.0, 1.0]]])  # ego, one neighbour
    fan = trajectory_anchor(states, "kinematic_fan_by_type_ego_cv")
    prior = torch.ones(1, 2, 6)
    anchor, score_prior = with_ego_on_constant_velocity(fan, prior, states)
    times = torch.arange(1, 81) * 0.1
    assert torch.allclose(anchor[0, 0], trajectory_anchor(states, "constant_velocity")[0, 0].expand(6, -1, -1))
    assert torch.allclose(anchor[0, 1], kinematic_fan_anchor(states[0, 1], times))  # six different paths
    assert score_prior[0, 0].tolist() == [0.0] * 6 and score_prior[0, 1].tolist() == [1.0] * 6
    torch.manual_seed(0)
    shipped_like = GameFormer(motion_prior="constant_velocity").eval()
    converted = with_motion_prior(shipped_like, "kinematic_fan_by_type_ego_cv").eval()
    assert converted.motion_prior == "kinematic_fan_by_type_ego_cv"
    batch = next(iter(iterate_batches(tiny_set, 2)))
    inputs = {k: batch[k] for k in INPUT_NAMES}
    with torch.no_grad():
        before, plan_before = shipped_like(inputs)
        after, plan_after = converted(inputs)
    # the ego's modes and scores (agent 0) and its plan at level 0 are the checkpoint's; the neighbours' are not
    assert torch.allclose(after["level_0_interactions"][:, 0], before["level_0_interactions"][:, 0], atol=1e-5)
    assert torch.allclose(after["level_0_scores"][:, 0], before["level_0_scores"][:, 0], atol=1e-5)
    assert not torch.allclose(after["level_0_interactions"][:, 1], before["level_0_interactions"][:, 1], atol=1e-2)
    back = with_motion_prior(converted, "constant_velocity").eval()  # the ego's anchor again unchanged: kept
    with torch.no_grad():
        again = back(inputs)[0]
    assert torch.allclose(again["level_0_interactions"][:, 0], before["level_0_interactions"][:, 0], atol=1e-5)
    path = with_motion_prior(GameFormer(motion_prior="kinematic_fan_by_type").eval(), "kinematic_fan_by_type_ego_cv")
    with torch.no_grad():
        zeroed = path(inputs)[0]["level_0_interactions"]
    current = batch["ego_agent_past"][:, -1]
    cv_end = current[:, :2] + current[:, 3:5] * 8.0
    assert torch.allclose(zeroed[:, 0, :, -1, :2], cv_end[:, None].expand(-1, 6, -1), atol=1e-4)  # zeroed: ego on CV
