"""Trajectory Entropy, eq. (4)-(10) of the paper."""

from __future__ import annotations

import math

import pytest
import torch

from nuplan_te_planner.entropy import mode_probabilities, trajectory_entropy


def two_mode_example():
    # mode 0 drives along x, mode 1 along the diagonal; confidences 1/4 and 3/4; current position at the origin
    trajectories = torch.tensor([[[1.0, 0.0], [2.0, 0.0]], [[1.0, 1.0], [2.0, 2.0]]], dtype=torch.float64)
    return trajectories, torch.tensor([1.0, 3.0], dtype=torch.float64), torch.zeros(2, dtype=torch.float64)


def test_hand_computed_example_for_each_normalisation():
    traj, conf, p0 = two_mode_example()
    # E_P(1) = 2 * 1^2 * 1/4 * 3/4 = 0.375 and E_P(2) = 2 * 2^2 * 3/16 = 1.5 (ordered pairs)
    # step: N(t) = 1/4 * 1 + 3/4 * 2 = 1.75 at both steps
    te = trajectory_entropy(traj, conf, p0, scores_are="probabilities")
    assert te.item() == pytest.approx((0.375 + 1.5) / 1.75, rel=1e-12)
    disp = trajectory_entropy(traj, conf, p0, scores_are="probabilities", normalization="displacement")
    assert disp.item() == pytest.approx(0.375 / (0.25 + 0.75 * math.sqrt(2)) + 1.5 / (0.5 + 0.75 * math.sqrt(8)))
    final = trajectory_entropy(traj, conf, p0, scores_are="probabilities", normalization="final")
    assert final.item() == pytest.approx(1.875 / (0.5 + 0.75 * math.sqrt(8)))


def random_prediction(seed=0, batch=(3, 4), modes=6, steps=80):
    g = torch.Generator().manual_seed(seed)
    p0 = torch.randn(*batch, 2, generator=g, dtype=torch.float64) * 10
    steps_xy = torch.randn(*batch, modes, steps, 2, generator=g, dtype=torch.float64) * 0.3 + torch.tensor([1.0, 0.2])
    traj = p0[..., None, None, :] + steps_xy.cumsum(dim=-2)
    scores = torch.randn(*batch, modes, generator=g, dtype=torch.float64)
    return traj, scores, p0


def test_invariant_to_mode_order():
    traj, scores, p0 = random_prediction()
    perm = torch.tensor([3, 0, 5, 1, 4, 2])
    assert torch.allclose(
        trajectory_entropy(traj, scores, p0), trajectory_entropy(traj[..., perm, :, :], scores[..., perm], p0)
    )


def test_invariant_to_translating_and_rotating_the_scene():
    traj, scores, p0 = random_prediction()
    angle = 0.7
    rot = torch.tensor([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]], dtype=torch.float64)
    shift = torch.tensor([123.0, -45.0], dtype=torch.float64)
    for normalization in ("step", "displacement", "final"):
        base = trajectory_entropy(traj, scores, p0, normalization=normalization)
        moved = trajectory_entropy(traj @ rot.T + shift, scores, p0 @ rot.T + shift, normalization=normalization)
        assert torch.allclose(base, moved, rtol=1e-9)


def test_invariant_to_shifting_logits_and_scaling_probabilities():
    traj, scores, p0 = random_prediction()
    base = trajectory_entropy(traj, scores, p0)
    assert torch.allclose(base, trajectory_entropy(traj, scores + 17.0, p0))
    probs = scores.softmax(-1)
    assert torch.allclose(base, trajectory_entropy(traj, probs * 42.0, p0, scores_are="probabilities"))
    assert torch.allclose(mode_probabilities(probs * 3.0, "probabilities"), probs)


def test_zero_when_all_modes_coincide():
    traj, scores, p0 = random_prediction()
    same = traj[..., :1, :, :].expand_as(traj)
    assert torch.equal(trajectory_entropy(same, scores, p0), torch.zeros(3, 4, dtype=torch.float64))


def test_grows_with_the_spread_of_the_modes():
    traj, scores, p0 = random_prediction(batch=(1,))
    mean = traj.mean(dim=-3, keepdim=True)
    values = [trajectory_entropy(mean + s * (traj - mean), scores, p0).item() for s in (0.5, 1.0, 2.0, 4.0)]
    assert all(a < b for a, b in zip(values, values[1:]))


def test_finite_for_stationary_agents():
    p0 = torch.tensor([5.0, 5.0])
    parked = p0.expand(6, 80, 2).clone()
    scores = torch.zeros(6)
    assert trajectory_entropy(parked, scores, p0).item() == 0.0  # all modes at the current position
    jitter = parked + torch.randn(6, 80, 2, generator=torch.Generator().manual_seed(1)) * 1e-3
    te = trajectory_entropy(jitter, scores, p0)
    assert torch.isfinite(te) and te.item() > 0
    for normalization in ("displacement", "final"):
        assert torch.isfinite(trajectory_entropy(parked, scores, p0, normalization=normalization))


def test_padding_agents_are_ignored():
    traj, scores, p0 = random_prediction()
    mask = torch.ones(3, 4, dtype=torch.bool)
    mask[:, -1] = False
    garbage = traj.clone()
    garbage[:, -1] = float("nan")
    te = trajectory_entropy(garbage, scores, p0, agent_mask=mask)
    assert torch.equal(te[:, -1], torch.zeros(3, dtype=torch.float64))
    assert torch.allclose(te[:, :-1], trajectory_entropy(traj, scores, p0)[:, :-1])


def test_reads_only_xy_of_gaussian_outputs_and_checks_modes():
    traj, scores, p0 = random_prediction()
    gaussian = torch.cat([traj, torch.randn_like(traj)], dim=-1)
    assert torch.equal(trajectory_entropy(gaussian, scores, p0), trajectory_entropy(traj, scores, p0))
    with pytest.raises(ValueError, match="6 modes but scores have 5"):
        trajectory_entropy(traj, scores[..., :5], p0)
    with pytest.raises(ValueError, match="normalization"):
        trajectory_entropy(traj, scores, p0, normalization="speed")
