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


def test_train_bench_times_the_padded_loop_against_the_streaming_trainer(capsys):
    from nuplan_te_planner.benchmarks import train_bench

    train_bench.main(["--seeds", "1", "--steps", "1", "--rounds", "1", "--batch-size", "4"])
    out = capsys.readouterr().out
    rows = [line for line in out.splitlines() if line.startswith("| cpu |")]
    assert [row.split("|")[2].strip() for row in rows] == [
        "padded, in memory",
        "trimmed, streamed",
        "trimmed, streamed, bucketed",
    ]
    assert rows[0].split("|")[4].strip() == "1.00"
    assert all(float(row.split("|")[3]) > 0 for row in rows)


def test_planner_bench_times_every_stage_on_sparse_and_dense_scenes_and_the_trim(capsys):
    from nuplan_te_planner.benchmarks import planner_bench

    planner_bench.main(
        ["--runs", "1", "--warmup", "0", "--synth14-runs", "1", "--types", "changing_lane", "--thread-runs", "0"]
        + ["--precision-runs", "1", "--lane-change-runs", "1"]
    )
    out = capsys.readouterr().out
    stages, alternated = out.split("bfloat16 autocast against float32")
    precision_table, lane_change_table = alternated.split("lane-change proposals (ProposalConfig.lane_changes)")
    precision_rows = [line.split() for line in precision_table.splitlines()[2:] if line.strip()]
    precision_rows = [row for row in precision_rows if len(row) > 8 and row[-8] in ("32", "bf16")]
    assert len(precision_rows) == 8  # four scenes, float32 and bf16 each
    for row in precision_rows:
        model_ms, step_ms, model_x, step_x, candidates, _, gap_m = map(float, row[-7:])
        assert 0 < model_ms < step_ms and gap_m >= 0 and candidates >= 1
        if row[-8] == "32":
            assert model_x == 1.0 and step_x == 1.0 and gap_m == 0.0
        else:
            # rounding moves the plan by centimetres (tests/test_precision.py, gate off); with the preset's gate a
            # TE near a threshold may freeze another agent set, hence a looser bound here
            assert 0 < gap_m < 5.0
    # the preset's proposals (no lane changes) first, then with them: the same model, more candidates on the
    # three-lane road of the traffic scenes
    lane_rows = [line.split() for line in lane_change_table.splitlines() if line.strip()]
    lane_rows = [row for row in lane_rows if len(row) > 8 and row[-8] in ("off", "on")]
    assert [row[-8] for row in lane_rows] == ["off", "on"] * 4
    by_scene = {" ".join(row[:-8]): {} for row in lane_rows}
    for row in lane_rows:
        by_scene[" ".join(row[:-8])][row[-8]] = row
    for name, pair in by_scene.items():
        off, on = float(pair["off"][-3]), float(pair["on"][-3])
        assert on >= off, name
        assert float(pair["off"][-2]) == 0.0  # without them no step picks a lane change
        assert float(pair["on"][-1]) == 0.0  # the same forecasts and plan head either way
    traffic = [pair for name, pair in by_scene.items() if "traffic" in name]
    assert any(float(pair["on"][-3]) > float(pair["off"][-3]) for pair in traffic)
    assert "Synth14 model stage" in out and "trimmed / padded" in out
    rows = {line.split()[0] + " " + line.split()[1]: line for line in stages.splitlines() if line.strip()}
    assert "traffic 10" in rows and "traffic 40" in rows
    dense = [line for line in stages.splitlines() if line.strip().startswith("city grid") and "/ traffic" not in line]
    assert len(dense) == 2  # a stage row and a metric-group row
    agents, lanes = map(int, dense[0].split()[2].split("/"))
    assert agents == 45 and 50 <= lanes <= 75
    stage_cells = dense[0].split()[5:]  # features ... total, total p90
    assert len(stage_cells) == len(planner_bench.STAGE_COLUMNS) + 1 and all(float(c) >= 0 for c in stage_cells)
    assert "/ traffic 20 step median" in out


def test_planner_bench_adds_recorded_log_frames_with_the_recorded_log_gate(capsys):
    import pathlib

    from nuplan_te_planner.benchmarks import planner_bench
    from nuplan_te_planner.model.checkpoint import SHIPPED_CHECKPOINT_REALLOG_THRESHOLDS

    fixture = pathlib.Path(__file__).parent / "data" / "reallogs" / "ngsim" / "USA_Peach-4_8_T-1.xml"
    scenes = planner_bench.recorded_log_scenes([str(fixture)])
    assert len(scenes) == 4 and all("Peach-4_8_T-1 @" in name for name in scenes)
    steps = [int(name.split("@")[1]) for name in scenes]
    assert len(set(steps)) == 4 and steps == sorted(steps)  # four frames spread over the scenario
    planner_bench.main(
        ["--runs", "1", "--warmup", "0", "--synth14-runs", "1", "--types", "changing_lane", "--thread-runs", "0"]
        + ["--precision-runs", "0", "--lane-change-runs", "0", "--data", str(fixture)]
    )
    out = capsys.readouterr().out
    assert f"gate {tuple(SHIPPED_CHECKPOINT_REALLOG_THRESHOLDS)}" in out
    assert sum(1 for line in out.splitlines() if "Peach-4_8_T-1 @" in line) == 8  # stage and metric-group rows


def test_the_thread_table_times_each_arrangement_and_divides_by_the_step_alone():
    import threading
    import time

    from nuplan_te_planner.benchmarks import planner_bench

    calls = []

    def make_step():
        def step():
            calls.append(threading.get_ident())
            time.sleep(0.002)

        return step

    threads_before = threading.active_count()
    samples = planner_bench.bench_threads(make_step, runs=3)
    assert list(samples) == ["alone", "two planners, two threads", "beside a Python-busy thread"]
    assert [len(v) for v in samples.values()] == [3, 6, 3] and len(set(calls)) == 2  # the pair ran in two threads
    assert all(ms >= 2.0 for v in samples.values() for ms in v)
    assert threading.active_count() == threads_before  # the busy thread stopped
    table = planner_bench.format_threads({"in-process": samples, "step process": samples})
    assert table.splitlines()[1].count("( 1.00x)") == 2  # the step alone is the unit


def test_revision_ab_times_a_revision_against_the_working_tree_on_the_same_inputs(capsys):
    import shutil
    import subprocess

    import pytest

    from nuplan_te_planner.benchmarks import revision_ab

    if (
        shutil.which("git") is None
        or subprocess.run(["git", "rev-parse", "HEAD"], cwd=revision_ab.REPO, capture_output=True).returncode
    ):
        pytest.skip("not a git checkout of the project: revision_ab reads a revision's source with git")
    revision_ab.main(["--rev", "HEAD", "--rounds", "1", "--types", "near_multiple_vehicles", "--steps", "40"])
    lines = capsys.readouterr().out.splitlines()
    rows = {line.split("|")[1].strip(): line.split("|")[2:] for line in lines if line.startswith("| ")}
    for name in ("proposals", "rollouts", "reversing", "model forward"):
        calls, difference, revision_ms, tree_ms = (float(value) for value in rows[name][:4])
        assert calls >= 1, name  # the working tree's planner made these calls on the Synth14 steps
        assert 0.0 <= difference < float("inf"), name  # both versions ran on the same inputs
        assert revision_ms > 0 and tree_ms > 0, name


def test_the_yielding_benchmark_compares_with_pdm_closeds_grid_and_rules():
    from nuplan_te_planner.benchmarks.yielding_ab import without_additions
    from nuplan_te_planner.planner import SHIPPED_CHECKPOINT_OPTIONS, PlannerConfig
    from nuplan_te_planner.scoring import ProposalConfig, ScorerConfig

    config = PlannerConfig(**SHIPPED_CHECKPOINT_OPTIONS)
    base = without_additions(config)
    pdm_scorer = ScorerConfig(progress_reference="multipliers")
    assert (base.scorer.ttc_margin_s, base.scorer.comfort_history_s) == (0.0, 0.0)
    assert base.scorer.progress_reference == pdm_scorer.progress_reference
    assert base.proposals.stop_deceleration_mps2 is None and base.proposals.yield_horizon_s is None
    assert base.proposals.speed_fractions == ProposalConfig().speed_fractions
    assert base.crossings is None and config.crossings is not None
    assert base.pulling_away is None and config.pulling_away is not None
    assert not base.scorer.ttc_graded_when_none_keeps and config.scorer.ttc_graded_when_none_keeps
    assert config.scorer.ttc_margin_s > 0 and config.proposals.stop_deceleration_mps2 is not None
    assert base.thresholds == config.thresholds and base.candidate_sources == config.candidate_sources
