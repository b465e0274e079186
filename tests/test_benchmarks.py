"""``make bench`` runs: the model benchmark prints both decoder structures and the ratios (figures are not checked:
timing belongs to the benchmark, not to the tests)."""

from __future__ import annotations

from nuplan_te_planner.benchmarks import model_bench


def test_model_bench_prints_both_decoders_and_the_ratios(capsys):
    model_bench.main(["--batches", "1", "--runs", "1", "--warmup", "0"])
    out = capsys.readouterr().out
    for decoder in (model_bench.BATCHED, model_bench.PER_AGENT_LOOP):
        for setting in ("gate off", "gate [30, 28]", "half frozen"):
            assert any(decoder in line and setting in line for line in out.splitlines()), (decoder, setting)
        assert f"cpu batch 1 {decoder}: half frozen saves" in out
    assert "dec ms" in out.splitlines()[1] and "dec time x" in out.splitlines()[1]
    # the gate's FLOP saving is structural: the same in every run, whatever the host's speed
    assert "batched: half frozen saves 20.4% of the decoder FLOPs, " in out
    assert "per-agent loop: half frozen saves 40.0% of the decoder FLOPs, " in out
