"""The TE gate: who is frozen, what frozen agents output, and that frozen agents are really not decoded."""

from __future__ import annotations

import pytest
import torch
from torch.utils.flop_counter import FlopCounterMode

from nuplan_te_planner.benchmarks.inputs import random_inputs
from nuplan_te_planner.model import GameFormer, GateConfig

INF = float("inf")
LEVELS = (0, 1, 2)


def run(model: GameFormer, inputs, gate=None):
    model.set_gate(gate)
    try:
        with torch.no_grad():
            return model(inputs)
    finally:
        model.set_gate(None)


def test_thresholds_that_freeze_nobody_give_exactly_the_ungated_outputs(model, inputs):
    ungated, plan = run(model, inputs)
    gated, gated_plan = run(model, inputs, GateConfig(thresholds=(-INF, -INF), freeze_ego=True))
    for k in LEVELS:
        assert torch.equal(gated[f"level_{k}_interactions"], ungated[f"level_{k}_interactions"])
        assert torch.equal(gated[f"level_{k}_scores"], ungated[f"level_{k}_scores"])
    assert torch.equal(gated_plan, plan)
    assert torch.equal(gated["agent_decodes"], ungated["agent_decodes"])


def test_freezing_everyone_after_level_0_costs_one_level_of_work(model, inputs):
    out, _ = run(model, inputs, GateConfig(thresholds=(INF, INF), freeze_ego=True))
    valid = out["agent_valid"]
    for k in (1, 2):
        assert torch.equal(out[f"level_{k}_interactions"], out["level_0_interactions"])
        assert torch.equal(out[f"level_{k}_scores"], out["level_0_scores"])
        assert not out[f"level_{k}_active"].any()
    assert torch.equal(out["agent_decodes"], valid.sum(dim=1))


def test_ego_is_kept_active_unless_it_may_be_frozen(model, inputs):
    out, _ = run(model, inputs, GateConfig(thresholds=(INF, INF)))
    for k in (1, 2):
        active = out[f"level_{k}_active"]
        assert active[:, 0].all() and not active[:, 1:].any()
    assert torch.equal(out["agent_decodes"], out["agent_valid"].sum(dim=1) + 2)


def test_frozen_agents_keep_their_level_of_freezing_bit_for_bit(model, inputs):
    ungated, _ = run(model, inputs)
    # freeze at level 1 the neighbours whose level-0 TE is below the median, at level 2 nobody
    te0 = ungated["level_0_entropy"]
    valid = ungated["agent_valid"]
    threshold = te0[valid].median().item()
    out, _ = run(model, inputs, GateConfig(thresholds=(threshold, -INF)))
    frozen = valid & (te0 < threshold)
    frozen[:, 0] = False
    assert frozen.any() and (valid & ~frozen).any()
    assert torch.equal(out["level_1_active"], valid & ~frozen)
    for k in (1, 2):
        assert torch.equal(out[f"level_{k}_interactions"][frozen], ungated["level_0_interactions"][frozen])
        assert torch.equal(out[f"level_{k}_scores"][frozen], ungated["level_0_scores"][frozen])
        assert torch.equal(out[f"level_{k}_entropy"][frozen], te0[frozen])
    # active agents now see frozen level-0 futures instead of re-decoded ones, so their level 2 output changes
    still = valid & ~frozen
    assert not torch.allclose(out["level_2_interactions"][still], ungated["level_2_interactions"][still])
    # the decode count is exactly the number of active agents summed over levels
    active_total = sum(out[f"level_{k}_active"].sum(dim=1) for k in LEVELS)
    assert torch.equal(out["agent_decodes"], active_total)


def test_freezing_is_for_good_and_uses_each_levels_threshold(model, inputs):
    ungated, _ = run(model, inputs)
    valid = ungated["agent_valid"]
    # nobody at level 1, then everybody whose level-1 TE is below a finite threshold at level 2
    te1 = ungated["level_1_entropy"]
    threshold = te1[valid].median().item()
    out, _ = run(model, inputs, GateConfig(thresholds=(-INF, threshold)))
    assert torch.equal(out["level_1_active"], valid)
    expected = valid & ~(te1 < threshold)
    expected[:, 0] = True
    assert torch.equal(out["level_2_active"], expected)
    frozen = valid & ~expected
    assert torch.equal(out["level_2_interactions"][frozen], ungated["level_1_interactions"][frozen])


def test_padding_agents_are_never_decoded(model, inputs):
    out, _ = run(model, inputs)
    valid = out["agent_valid"]
    for k in LEVELS:
        assert not out[f"level_{k}_active"][~valid].any()
        assert torch.equal(
            out[f"level_{k}_interactions"][~valid], torch.zeros_like(out[f"level_{k}_interactions"][~valid])
        )
    assert out["agent_decodes"].tolist() == [3 * 11, 3 * 6]


def test_a_scenes_result_does_not_depend_on_its_batch(model):
    batch = random_inputs(batch=3, neighbors=(14, 2, 7), seed=11)
    gate = GateConfig(thresholds=(2.0, 1.5), freeze_ego=True)
    together, plan = run(model, batch, gate)
    for b in range(3):
        alone, plan_alone = run(model, {k: v[b : b + 1] for k, v in batch.items()}, gate)
        for k in LEVELS:
            assert torch.equal(alone[f"level_{k}_active"][0], together[f"level_{k}_active"][b])
            assert torch.allclose(
                alone[f"level_{k}_interactions"][0], together[f"level_{k}_interactions"][b], atol=1e-5
            )
        assert torch.allclose(plan_alone[0], plan[b], atol=1e-5)
        assert alone["agent_decodes"][0] == together["agent_decodes"][b]


def decoder_flops(model, inputs, gate):
    model.set_gate(gate)
    try:
        with torch.no_grad():
            encoded = model.encoder(inputs)
            counter = FlopCounterMode(display=False)
            with counter:
                model.decoder(encoded)
        return counter.get_total_flops()
    finally:
        model.set_gate(None)


def test_the_gate_really_skips_computation(model):
    batch = random_inputs(batch=1, neighbors=(20,), seed=5)
    ungated = decoder_flops(model, batch, None)
    everyone = decoder_flops(model, batch, GateConfig(thresholds=(INF, INF), freeze_ego=True))
    ego_only = decoder_flops(model, batch, GateConfig(thresholds=(INF, INF)))
    assert everyone < ego_only < ungated
    # with all 11 agents frozen after level 0, levels 1 and 2 run nothing at all
    assert everyone < 0.3 * ungated


def test_threshold_count_must_match_the_levels(model):
    with pytest.raises(ValueError, match="got 3 thresholds but the decoder has 2 interaction levels"):
        model.set_thresholds([30, 28, 20])
    with pytest.raises(ValueError, match="NaN"):
        GateConfig(thresholds=(float("nan"), 1.0))
    model.set_thresholds([30, 28])
    assert model.gate.config.thresholds == (30.0, 28.0) and model.gate.config.enabled
    model.set_thresholds(None)
    assert not model.gate.config.enabled


@pytest.mark.parametrize("freeze_ego", [False, True])
def test_the_batched_gated_decoder_equals_an_agent_by_agent_decoding(model, freeze_ego):
    """The oracle does each agent's decode in its own call (GameFormer-Planner's order of work, no packing), with the
    same gate: freezing at both levels must give the same outputs, who-is-active and decode counts."""
    from nuplan_te_planner.benchmarks.per_agent_loop import forward_per_agent

    batch = random_inputs(batch=3, neighbors=(20, 6, 0), seed=13)
    ungated, _ = run(model, batch)
    valid = ungated["agent_valid"]
    gate = GateConfig(
        thresholds=(
            ungated["level_0_entropy"][valid].quantile(0.4).item(),
            ungated["level_1_entropy"][valid].quantile(0.6).item(),
        ),
        freeze_ego=freeze_ego,
    )
    batched, plan = run(model, batch, gate)
    model.set_gate(gate)
    try:
        with torch.no_grad():
            looped, looped_plan = forward_per_agent(model, batch)
    finally:
        model.set_gate(None)
    assert 0 < int((valid & ~batched["level_2_active"]).sum()) < int(valid.sum()) - 1  # some frozen, some not
    for k in LEVELS:
        assert torch.equal(batched[f"level_{k}_active"], looped[f"level_{k}_active"])
        torch.testing.assert_close(
            batched[f"level_{k}_interactions"], looped[f"level_{k}_interactions"], atol=1e-4, rtol=1e-5
        )
        torch.testing.assert_close(batched[f"level_{k}_scores"], looped[f"level_{k}_scores"], atol=1e-5, rtol=1e-5)
    assert torch.equal(batched["agent_decodes"], looped["agent_decodes"])
    torch.testing.assert_close(plan, looped_plan, atol=1e-5, rtol=1e-5)
